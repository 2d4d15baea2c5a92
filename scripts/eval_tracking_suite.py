"""Aggregate accuracy of `statbody track` over many simulated sequences: the instrument for choosing defaults.

Generates (once; cached) N random sequences per camera count with ``statbody synth sequence``'s simulator,
each plain and with ``--studio`` (the studio twin has the same body, motion, cameras and room, plus the
light, floor shadow, exposure/colour drift, plate mismatch and noise), tracks each with one TrackConfig
and prints per set (camera count x plain/studio): joint error (exact: the sequences are rendered from the
tracked asset; mean over frames averaged over the sequences, the 95th percentile of all frames, the worst
sequence), surface error, stature error, swapped frames (front/back or left/right, by the shoulder and hip
left -> right vectors; limb swaps and mirrored swings apart, ``tracking.accuracy``), silhouette IoU (background subtraction vs the true masks; and the fitted model's),
re-initialisations and fps (``scripts/eval_tracking.py``'s ``evaluate_run`` per sequence).

Cases: sequence i of a camera count uses motion ``MOTIONS[i % len(MOTIONS)]`` (the procedural ones and the
two CC0 BVH walks of ../shared/motions, looped) and seed ``seed + 1000 * cams + i``; the second half of
each set (i >= N/2) starts with the back to the cameras (``--heading away``), the first half faces where
the motion's seed puts it. Sequences are cached in ``OUT/sequences/<name>/`` with ``spec.json`` (the
simulator settings, the asset's checksum and a hash of the simulator's source; a different one is
regenerated), so reruns only track. Tracking runs go to ``OUT/runs/<label>/<name>/`` and are redone.

Usage:
    python scripts/eval_tracking_suite.py [--out DIR] [--n 20] [--cams 2,3,4] [--studio both|plain|studio]
        [--frames 40] [--seed 0] [--motions walk,turn,...] [--modes shape[,no_shape]] [--workers N]
        [--generate-only] [--json FILE] [--label NAME] [KEY=VALUE ...]
``KEY=VALUE`` overrides a TrackConfig field (``fit.KEY`` a FitConfig one, ``silhouette.KEY`` a
SilhouetteConfig one), as in scripts/eval_tracking.py. The defaults are the shipped TrackConfig's.
Never tune on the unit tests' cases: they are not in this suite (other seeds, other motions).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import hashlib
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "scripts"))

from formats import load_asset  # noqa: E402
from tracking.config import TrackConfig  # noqa: E402
from tracking.fit import FitConfig  # noqa: E402
from tracking.sequence import track_sequence  # noqa: E402
from tracking.silhouette import SilhouetteConfig  # noqa: E402
from tracking.studio import StudioConfig  # noqa: E402
from tracking.synthetic import SynthConfig, synth_sequence  # noqa: E402

from eval_tracking import evaluate_run, parse_overrides  # noqa: E402

MOTIONS = ("walk", "turn", "circle", "hop", "kick", "cross", "makehuman-walk1.bvh", "squat", "wave", "makehuman-zombiewalk1.bvh")
MOTION_DIR = REPO.parent / "shared" / "motions"
SIMULATOR_SOURCES = ("tracking/synthetic.py", "tracking/motions.py", "tracking/studio.py", "tracking/retarget.py",
                     "tracking/cameras.py", "formats/bvh.py")


@dataclass(frozen=True)
class Case:
    """One simulated sequence of the suite: its name and simulator settings."""

    name: str
    cams: int
    index: int
    studio: bool
    synth: SynthConfig


def simulator_hash() -> str:
    """Hash of the simulator's code (its modules' syntax trees without docstrings: a cached sequence made
    by other code is made again, one whose code differs only in comments or docs is kept)."""
    h = hashlib.sha1()
    for rel in SIMULATOR_SOURCES:
        tree = ast.parse((REPO / rel).read_text())
        for node in ast.walk(tree):
            body = getattr(node, "body", None)
            if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef)) and body and isinstance(body[0], ast.Expr) \
                    and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]
        h.update(ast.dump(tree).encode())
    return h.hexdigest()[:12]


def make_cases(n: int, cams_list: list[int], studio: str, frames: int, seed: int, motions: tuple[str, ...]) -> list[Case]:
    """The suite's cases (module doc), in a fixed order."""
    cases = []
    for cams in cams_list:
        for i in range(n):
            motion = motions[i % len(motions)]
            path = str(MOTION_DIR / motion) if motion.endswith(".bvh") else motion
            heading = "away" if i >= n // 2 else None
            tag = Path(motion).stem.replace("makehuman-", "")
            for st in {"both": (False, True), "plain": (False,), "studio": (True,)}[studio]:
                cfg = SynthConfig(cams=cams, frames=frames, motion=path, seed=seed + 1000 * cams + i, heading=heading,
                                  studio=StudioConfig() if st else None)
                name = f"c{cams}-{i:02d}-{tag}{'-away' if heading else ''}-{'studio' if st else 'plain'}"
                cases.append(Case(name, cams, i, st, cfg))
    return cases


@functools.lru_cache(maxsize=2)
def _asset(ref: str):
    return load_asset(ref)


def ensure_sequence(case: Case, root: Path, asset_ref: str, sim_hash: str) -> tuple[Path, float | None]:
    """The case's sequence folder (generated when missing or stale) and the seconds its generation took
    (None when it was cached)."""
    asset = _asset(asset_ref)
    seq = root / "sequences" / case.name
    spec = {"synth": json.loads(json.dumps(dataclasses.asdict(case.synth))), "asset": asset.metadata.get("checksum"),
            "simulator": sim_hash}
    spec_file = seq / "spec.json"
    if spec_file.exists():
        try:
            old = json.loads(spec_file.read_text())
            if {k: old.get(k) for k in spec} == spec:
                return seq, None
        except (ValueError, OSError):
            pass
    tmp = seq.with_name(seq.name + f".tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    t0 = time.perf_counter()
    synth_sequence(asset, tmp, case.synth)
    seconds = time.perf_counter() - t0
    (tmp / "spec.json").write_text(json.dumps({**spec, "seconds": seconds}, indent=1))
    shutil.rmtree(seq, ignore_errors=True)
    tmp.rename(seq)  # a complete sequence or none
    return seq, seconds


@dataclass(frozen=True)
class Job:
    """One case to generate (if needed), track and evaluate (picklable)."""

    case: Case
    root: str
    asset: str
    sim_hash: str
    configs: tuple  # ((label, TrackConfig), ...)
    label: str
    generate_only: bool


def run_job(job: Job) -> dict:
    """Worker entry point: the case's results per tracking mode (``evaluate_run``'s dict each)."""
    root = Path(job.root)
    seq, seconds = ensure_sequence(job.case, root, job.asset, job.sim_hash)
    out = {"name": job.case.name, "cams": job.case.cams, "studio": job.case.studio, "motion": Path(job.case.synth.motion).stem,
           "heading": job.case.synth.heading, "seed": job.case.synth.seed, "synth_seconds": seconds, "runs": {}}
    if job.generate_only:
        return out
    for mode, config in job.configs:
        run = root / "runs" / job.label / mode / job.case.name
        t0 = time.perf_counter()
        track_sequence(seq, run, _asset(job.asset), config, overwrite=True, progress=False)
        r = evaluate_run(seq, run)
        r["track_seconds"] = time.perf_counter() - t0
        for k in [k for k in r if k.startswith("per_frame")]:
            del r[k]
        out["runs"][mode] = r
    return out


def aggregate(results: list[dict], mode: str) -> dict:
    """Per set (cameras, plain/studio): the aggregate measures of the module doc."""
    sets = {}
    for r in results:
        if mode not in r["runs"]:
            continue
        key = f"{r['cams']}cam-{'studio' if r['studio'] else 'plain'}"
        sets.setdefault(key, []).append(r)
    out = {}
    for key, rs in sorted(sets.items()):
        runs = [r["runs"][mode] for r in rs]
        joint = np.array([x["joint_error_mm"] for x in runs])
        p95 = np.array([x["joint_error_mm_p95"] for x in runs])
        stature = np.array([abs(x["stature_error_mm"]) if x["stature_error_mm"] is not None else np.nan for x in runs])
        surf = np.array([x["surface_error_mm"] for x in runs])
        worst = int(np.nanargmax(joint))
        out[key] = {
            "sequences": len(runs),
            "joint_error_mm_mean": float(np.nanmean(joint)),
            "joint_error_mm_median": float(np.nanmedian(joint)),
            "joint_error_mm_p95_mean": float(np.nanmean(p95)),
            "joint_error_mm_worst": float(joint[worst]), "joint_error_worst_sequence": rs[worst]["name"],
            "sequences_joint_error_over_50mm": int(np.sum(joint > 50)),
            "surface_error_mm_mean": float(np.nanmean(surf)), "surface_error_mm_worst": float(np.nanmax(surf)),
            "stature_error_mm_mean_abs": float(np.nanmean(stature)), "stature_error_mm_worst_abs": float(np.nanmax(stature)),
            "sequences_stature_within_15mm": int(np.sum(stature <= 15)),
            "swapped_frames": int(sum(x["swapped_frames"] for x in runs)),
            "frames": int(sum(x["frames"] for x in runs)),
            "sequences_with_swaps": int(sum(x["swapped_frames"] > 0 for x in runs)),
            "silhouette_iou_median": float(np.median([x["silhouette_iou_median"] for x in runs])),
            "silhouette_iou_worst": float(min(x["silhouette_iou_min"] for x in runs)),
            "model_iou_mean": float(np.mean([x["model_iou_mean"] for x in runs])),
            "reinitialisations": int(sum(x["reinitialisations"] for x in runs)),
            "sequences_reinitialised": int(sum(x["reinitialisations"] > 0 for x in runs)),
            "fps_median": float(np.median([x["fps"] for x in runs])),
            "limb_swapped_frames": int(sum(x["limb_swapped_frames"] for x in runs)),
            "swing_mirrored_frames": int(sum(x["swing_mirrored_frames"] for x in runs)),
            "p95_over_mean_worst": float(np.nanmax(p95 / joint)),
            "sequences_p95_over_2x_mean": int(np.sum(p95 > 2 * joint)),
        }
        if all("raw_joint_error_mm" in x for x in runs):  # the refinement on: its per-frame fits too
            raw = np.array([x["raw_joint_error_mm"] for x in runs])
            raw_stature = np.array([abs(x["raw_stature_error_mm"]) for x in runs])
            out[key].update(raw_joint_error_mm_mean=float(np.mean(raw)), raw_joint_error_mm_worst=float(np.max(raw)),
                            raw_joint_error_mm_p95_mean=float(np.mean([x["raw_joint_error_mm_p95"] for x in runs])),
                            raw_swapped_frames=int(sum(x["raw_swapped_frames"] for x in runs)),
                            raw_limb_swapped_frames=int(sum(x["raw_limb_swapped_frames"] for x in runs)),
                            raw_stature_error_mm_mean_abs=float(np.mean(raw_stature)),
                            refine_ms_per_frame_max=float(max(x["refine_ms_per_frame"] for x in runs)))
    return out


def print_sets(sets: dict, mode: str) -> None:
    print(f"\n[{mode}] set            n  joint mm: mean  med   p95  worst (>50) | surface mm mean worst | stature |mm| mean worst (<=15) | "
          "swapped frames (seqs) | sil. IoU med worst | model IoU | re-inits (seqs) | fps")
    for key, s in sets.items():
        print(f"[{mode}] {key:14s} {s['sequences']:2d}  {s['joint_error_mm_mean']:6.1f} {s['joint_error_mm_median']:5.1f} "
              f"{s['joint_error_mm_p95_mean']:5.1f} {s['joint_error_mm_worst']:6.1f} ({s['sequences_joint_error_over_50mm']:2d}) | "
              f"{s['surface_error_mm_mean']:6.1f} {s['surface_error_mm_worst']:6.1f} | {s['stature_error_mm_mean_abs']:6.1f} "
              f"{s['stature_error_mm_worst_abs']:6.1f} ({s['sequences_stature_within_15mm']:2d}) | {s['swapped_frames']:4d}/{s['frames']} "
              f"({s['sequences_with_swaps']:2d}) | {s['silhouette_iou_median']:.3f} {s['silhouette_iou_worst']:.3f} | "
              f"{s['model_iou_mean']:.3f} | {s['reinitialisations']:3d} ({s['sequences_reinitialised']:2d}) | {s['fps_median']:5.1f}",
              flush=True)
    for key, s in sets.items():
        line = (f"[{mode}] {key:14s} limb-swapped frames {s['limb_swapped_frames']}, mirrored swings {s['swing_mirrored_frames']} | "
                f"p95 / mean worst {s['p95_over_mean_worst']:.2f} "
                f"(sequences over 2x: {s['sequences_p95_over_2x_mean']})")
        if "raw_joint_error_mm_mean" in s:
            line += (f" | per-frame fits (before the refinement): joints {s['raw_joint_error_mm_mean']:.1f} mm mean, "
                     f"{s['raw_joint_error_mm_worst']:.1f} worst, p95 {s['raw_joint_error_mm_p95_mean']:.1f} | swapped "
                     f"{s['raw_swapped_frames']}, limb-swapped {s['raw_limb_swapped_frames']} | stature |mm| "
                     f"{s['raw_stature_error_mm_mean_abs']:.1f} | refinement <= {s['refine_ms_per_frame_max']:.2f} ms/frame")
        print(line, flush=True)


def track_configs(overrides: list[str], modes: list[str]) -> tuple:
    """((label, TrackConfig), ...) for the modes ``shape`` / ``no_shape`` with the KEY=VALUE overrides."""
    sil = [kv.removeprefix("silhouette.") for kv in overrides if kv.startswith("silhouette.")]
    track_over, fit_over = parse_overrides([kv for kv in overrides if not kv.startswith("silhouette.")])
    sil_over = {k: v for k, v in (parse_overrides(sil)[0]).items()}
    base = dataclasses.replace(TrackConfig(fit=dataclasses.replace(FitConfig(), **fit_over),
                                           silhouette=dataclasses.replace(SilhouetteConfig(), **sil_over)), **track_over)
    known = {"shape": True, "no_shape": False}
    bad = [m for m in modes if m not in known]
    if bad:
        raise SystemExit(f"unknown mode(s) {', '.join(bad)}; expected shape and/or no_shape")
    return tuple((m, dataclasses.replace(base, shape=known[m])) for m in modes)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="/tmp/statbody-suite", help="cache of sequences and runs (default: %(default)s)")
    ap.add_argument("--asset", default="default")
    ap.add_argument("--n", type=int, default=20, help="sequences per camera count (default: %(default)s)")
    ap.add_argument("--cams", default="2,3,4", help="camera counts (default: %(default)s)")
    ap.add_argument("--studio", choices=("both", "plain", "studio"), default="both")
    ap.add_argument("--frames", type=int, default=40, help="frames per sequence (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="base seed (default: %(default)s)")
    ap.add_argument("--motions", default=",".join(MOTIONS), help="motion cycle (default: %(default)s)")
    ap.add_argument("--modes", default="shape", help="shape and/or no_shape (default: %(default)s)")
    ap.add_argument("--label", default="default", help="name of this configuration's runs folder")
    ap.add_argument("--workers", type=int, default=1, help="parallel processes (statbody.jobs.make_mapper)")
    ap.add_argument("--generate-only", action="store_true", help="only make (or check) the cached sequences")
    ap.add_argument("--json", help="write every case and the aggregates here")
    ap.add_argument("overrides", nargs="*", help="TrackConfig / fit.FitConfig / silhouette.SilhouetteConfig overrides")
    args = ap.parse_args(argv)
    motions = tuple(m for m in args.motions.split(",") if m)
    missing = [m for m in motions if m.endswith(".bvh") and not (MOTION_DIR / m).exists()]
    if missing:
        raise SystemExit(f"motion files {', '.join(missing)} not found in {MOTION_DIR}")
    modes = [m for m in args.modes.split(",") if m]
    configs = track_configs(args.overrides, modes)
    cases = make_cases(args.n, [int(c) for c in args.cams.split(",")], args.studio, args.frames, args.seed, motions)
    root = Path(args.out)
    (root / "sequences").mkdir(parents=True, exist_ok=True)
    sim_hash = simulator_hash()
    jobs = [Job(c, str(root), args.asset, sim_hash, configs, args.label, args.generate_only) for c in cases]
    from statbody.jobs import make_mapper

    mapper = make_mapper(args.workers)
    results, failures = [None] * len(jobs), []
    t0 = time.perf_counter()
    for i, res in mapper(run_job, jobs):
        if isinstance(res, Exception):
            failures.append(f"{jobs[i].case.name}: {type(res).__name__}: {res}")
            print(f"FAILED {failures[-1]}", flush=True)
            continue
        results[i] = res
        line = f"{res['name']:32s}"
        if res["synth_seconds"] is not None:
            line += f" generated in {res['synth_seconds']:.1f} s"
        for mode, r in res["runs"].items():
            line += (f" | {mode}: joints {r['joint_error_mm']:.1f} mm (p95 {r['joint_error_mm_p95']:.1f}) surface "
                     f"{r['surface_error_mm']:.1f} mm stature {r['stature_error_mm']:+.0f} mm swapped {r['swapped_frames']} "
                     f"IoU {r['silhouette_iou_median']:.3f} re-inits {r['reinitialisations']} {r['fps']:.0f} fps")
        print(line, flush=True)
    results = [r for r in results if r is not None]
    wall = time.perf_counter() - t0
    generated = [r["synth_seconds"] for r in results if r["synth_seconds"] is not None]
    if generated:
        print(f"\ngenerated {len(generated)} sequences: {np.mean(generated):.1f} s each on average "
              f"({args.frames} frames, {args.workers} worker(s))")
    sets = {mode: aggregate(results, mode) for mode in modes}
    for mode in modes:
        print_sets(sets[mode], mode)
    print(f"\n{len(results)} cases in {wall / 60:.1f} min, {len(failures)} failed")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "n": args.n, "cams": args.cams, "studio": args.studio, "frames": args.frames, "seed": args.seed,
            "motions": motions, "label": args.label, "config": {m: dataclasses.asdict(c) for m, c in configs},
            "simulator": sim_hash, "sets": sets, "cases": results, "failures": failures}, indent=1, default=str))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
