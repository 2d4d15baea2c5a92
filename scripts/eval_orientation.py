"""Joint error and front/back / left/right swaps of `statbody track` over many random simulated sequences
and the dev sequences (the measurement behind the orientation and refinement defaults, issue 11).

Simulated sequences (``tracking.synthetic``; rendered once into ``--cache`` and reused): for each camera
count and seed, the motion ``MOTIONS[seed % len(MOTIONS)]`` (``--motions``: built-in names or BVH files,
a BVH clip looped to the length asked for) with a random shape and random cameras around it, so the
heading relative to the cameras is random too (some start with the back to the cameras). Joints are compared exactly (same asset
skeleton); on ``../shared`` dev sequences (``--dev``) after removing each joint's mean offset in the true
body frame (``tracking.accuracy``). Per sequence: joint error mean / p95 (mm), swapped frames (facing and
limb), posed-vertex error (mm, simulated only), stature error (mm), re-initialisations, the facing at
frame 0 relative to the cameras (deg; 180 = back to every camera), and the tracker's median / mean CPU
ms per frame. With refinement on (the default) the raw per-frame fit (``raw_`` keys of ``track.npz``)
is evaluated too.

Usage:
    python scripts/eval_orientation.py [--cams 2,4] [--seeds 0-19] [--frames 60] [--motions walk,wave,squat]
                                       [--cache DIR] [--dev] [--no-sim] [--json FILE] [KEY=VALUE ...]
KEY=VALUE pairs override TrackConfig fields (``fit.NAME`` for FitConfig), as in ``scripts/eval_tracking.py``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from formats import load_asset  # noqa: E402
from tracking.accuracy import body_frames, joint_accuracy  # noqa: E402
from tracking.body import stature  # noqa: E402
from tracking.cameras import load_calibration  # noqa: E402
from tracking.config import TrackConfig  # noqa: E402
from tracking.fit import FitConfig  # noqa: E402
from tracking.sequence import track_sequence  # noqa: E402
from tracking.synthetic import SynthConfig, synth_sequence  # noqa: E402

sys.path.insert(0, str(REPO / "scripts"))
from eval_tracking import parse_overrides  # noqa: E402

MOTIONS = ("walk", "wave", "squat")
DEV = ("dev-2cam", "dev-4cam", "dev-studio-2cam")


def parse_seeds(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return out


def looped_bvh(path: Path, frames: int, fps: float, out: Path) -> Path:
    """``out``: the BVH clip ``path`` repeated to last at least ``frames`` frames at ``fps``."""
    lines = path.read_text().splitlines()
    m = next(i for i, t in enumerate(lines) if t.strip() == "MOTION")
    n = int(lines[m + 1].split(":")[1])
    dt = float(lines[m + 2].split(":")[1])
    rows = [t for t in lines[m + 3:] if t.strip()][:n]
    reps = int(np.ceil(frames / fps / dt / n)) + 1
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines[:m + 1] + [f"Frames: {n * reps}", lines[m + 2]] + rows * reps) + "\n")
    return out


def facing_to_cameras_deg(seq: Path, joints: np.ndarray, names) -> float:
    """Angle (deg) at frame 0 between the body's forward direction and the mean direction to the cameras
    (horizontal; 0 = facing them, 180 = the back to them)."""
    idx = {str(n): i for i, n in enumerate(names)}
    fwd = body_frames(joints[:1], idx)[0][:, 1]
    cams = load_calibration(seq)
    pelvis = joints[0, idx["pelvis"]]
    to = np.mean([(c.centre - pelvis) / np.linalg.norm(c.centre - pelvis) for c in cams.values()], axis=0)
    a, b = fwd[:2], to[:2]
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def evaluate(seq: Path, out: Path, summary, asset, exact: bool) -> dict:
    gt = np.load(seq / "gt.npz", allow_pickle=False)
    tr = np.load(out / "track.npz", allow_pickle=False)
    metrics = json.loads((out / "metrics.json").read_text())
    frames = [p for p in metrics["per_frame"]]
    cpu = np.array([p["timings_ms"].get("total_cpu", np.nan) for p in frames if p["status"] == "tracked"])
    r = {"sequence": seq.name, "frames": len(frames),
         "initialisations": sum(p["status"] == "initialised" for p in frames),
         "lost": len(metrics["lost_frames"]), "poor": len(metrics["poor_frames"]),
         "facing_deg_frame0": facing_to_cameras_deg(seq, gt["joints"], gt["joint_names"]),
         "cpu_ms_median": float(np.nanmedian(cpu)) if cpu.size else None,
         "cpu_ms_mean": float(np.nanmean(cpu)) if cpu.size else None,
         "stature_error_mm": 1000.0 * (metrics["stature_m"] - float(gt["stature_m"])) if metrics["stature_m"] else None}
    if "refine" in metrics:
        r["refine_ms_per_frame"] = metrics["refine"]["ms_per_frame"]
        r["refine_overridden_frames"] = len(metrics["refine"]["overridden_frames"])
    for prefix in ("", "raw_"):
        if prefix + "joints" not in tr:
            continue
        acc = joint_accuracy(gt["joints"], gt["joint_names"], tr[prefix + "joints"], tr["joint_names"], remove_offset=not exact)
        r[prefix + "joints"] = acc.summary()
        r[prefix + "swapped_frame_list"] = [int(f) for f in np.flatnonzero(acc.swapped)]
        verts = tr["vertices"] if not prefix else asset.evaluate(tr["raw_shape"], tr["raw_pose"], tr["raw_translation"])[0]
        if exact and gt["vertices"].shape == verts.shape:
            r[prefix + "vertex_error_mm"] = float(np.linalg.norm(verts - gt["vertices"], axis=2).mean() * 1000)
        if prefix:
            r["raw_stature_error_mm"] = 1000.0 * (stature(asset, tr["raw_shape"][-1]) - float(gt["stature_m"]))
    return r


def line(r: dict) -> str:
    j = r["joints"]
    s = (f"{r['sequence']:28s} joints {j['joint_error_mm']:6.1f} mm (p95 {j['joint_error_mm_p95']:6.1f}) swapped "
         f"{j['swapped_frames']:2d} (facing {j['facing_swap_frames']}, limb {j['limb_swap_frames']})")
    if "raw_joints" in r:
        rj = r["raw_joints"]
        s += f" | raw {rj['joint_error_mm']:6.1f} (p95 {rj['joint_error_mm_p95']:6.1f}) swapped {rj['swapped_frames']:2d}"
    if "vertex_error_mm" in r:
        s += f" | vertices {r['vertex_error_mm']:5.1f} mm"
    st = r["stature_error_mm"]
    s += (f" | stature {st:+6.1f} mm" if st is not None else "") + f" | init {r['initialisations']} | facing0 {r['facing_deg_frame0']:5.1f} deg"
    if r["cpu_ms_median"] is not None:
        s += f" | cpu {r['cpu_ms_median']:.1f}/{r['cpu_ms_mean']:.1f} ms"
    return s


def aggregate(rows: list[dict], key: str = "joints") -> dict:
    e = np.array([r[key]["joint_error_mm"] for r in rows])
    p95 = np.array([r[key]["joint_error_mm_p95"] for r in rows])
    sw = np.array([r[key]["swapped_frames"] for r in rows])
    out = {"sequences": len(rows), "joint_error_mm_mean": float(e.mean()), "joint_error_mm_median": float(np.median(e)),
           "joint_error_mm_worst": float(e.max()), "p95_over_mean_worst": float(np.max(p95 / e)),
           "swapped_frames_total": int(sw.sum()), "sequences_with_swaps": int((sw > 0).sum())}
    v = [r["vertex_error_mm" if key == "joints" else "raw_vertex_error_mm"] for r in rows
         if ("vertex_error_mm" if key == "joints" else "raw_vertex_error_mm") in r]
    if v:
        out["vertex_error_mm_mean"] = float(np.mean(v))
    st = [abs(r["stature_error_mm"]) for r in rows if r["stature_error_mm"] is not None]
    if st and key == "joints":
        out["stature_error_mm_abs_mean"] = float(np.mean(st))
        out["stature_error_mm_abs_worst"] = float(np.max(st))
    out["initialisations_worst"] = int(max(r["initialisations"] for r in rows))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cams", default="2,4")
    ap.add_argument("--seeds", default="0-19", help="e.g. 0-19 or 3,5,8")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--motions", default=",".join(MOTIONS))
    ap.add_argument("--cache", default="/tmp/statbody-eval-orientation", help="rendered sequences are kept here")
    ap.add_argument("--dev", action="store_true", help="also the ../shared dev sequences")
    ap.add_argument("--no-sim", action="store_true", help="only the dev sequences")
    ap.add_argument("--asset", default="default")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("overrides", nargs="*", help="TrackConfig / fit.FitConfig overrides")
    args = ap.parse_args(argv)
    track_over, fit_over = parse_overrides(args.overrides)
    config = dataclasses.replace(TrackConfig(fit=dataclasses.replace(FitConfig(), **fit_over)), **track_over)
    asset = load_asset(args.asset)
    motions = args.motions.split(",")
    cache = Path(args.cache)
    results: dict[str, list] = {}
    with tempfile.TemporaryDirectory() as tmp:
        jobs = []
        if not args.no_sim:
            for cams in (int(c) for c in args.cams.split(",")):
                for seed in parse_seeds(args.seeds):
                    motion = motions[seed % len(motions)]
                    name = Path(motion).stem
                    if motion.endswith(".bvh"):
                        motion = str(looped_bvh(Path(motion), args.frames, 30.0, cache / "motions" / f"{name}-looped.bvh"))
                    jobs.append((f"sim-{cams}cam", cache / f"c{cams}_s{seed}_{name}_f{args.frames}", True,
                                 SynthConfig(cams=cams, frames=args.frames, seed=seed, motion=motion)))
        if args.dev or args.no_sim:
            jobs += [(name, REPO.parent / "shared" / "sequences" / name, False, None) for name in DEV]
        for group, seq, exact, synth in jobs:
            if synth is not None and not (seq / "gt.npz").exists():
                synth_sequence(asset, seq, synth, overwrite=True)
            out = Path(tmp) / seq.name
            summary = track_sequence(seq, out, asset, config, overwrite=True, progress=False)
            r = evaluate(seq, out, summary, asset, exact)
            results.setdefault(group, []).append(r)
            print(line(r), flush=True)
    agg = {}
    for group, rows in results.items():
        agg[group] = aggregate(rows)
        if all("raw_joints" in r for r in rows):
            agg[group + " (raw)"] = aggregate(rows, "raw_joints")
    for group, a in agg.items():
        print(f"{group}: " + ", ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}" for k, v in a.items()))
    if args.json:
        Path(args.json).write_text(json.dumps({"config": dataclasses.asdict(config), "aggregate": agg, "sequences": results},
                                              indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
