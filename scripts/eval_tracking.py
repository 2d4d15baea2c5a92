"""Accuracy of `statbody track` against ground truth (dev sequences or synthetic ones).

For each sequence: tracks it with and without shape estimation (or reads existing runs), then compares
with the sequence's evaluation-only files:
- contour error (px): symmetric mean distance between the outline of the fitted mesh (rasterised) and
  the outline of the true mask (masks/<cam>/*.png), per camera and frame; also the tracker's own
  metric (model outline -> observed silhouette);
- surface error (mm): mean distance from the true body surface (gt.npz vertices) to the fitted mesh;
- stature error (mm): final estimated stature vs gt.npz stature_m;
- lost: frames whose symmetric contour error exceeds 5 px after the shape has converged;
- joint error (mm; mean over frames, 95th percentile, worst) and swapped frames (``tracking.accuracy``):
  exactly for sequences rendered from the tracked asset by ``statbody synth sequence`` (gt.npz has the
  asset's joints: meta.json names the same asset checksum), else after removing each joint's mean offset
  in the true body frame (``../shared/sequences/README.md``); a frame is swapped when the shoulder or hip
  left -> right vector points against the truth's;
- silhouette IoU: the observed silhouettes (background subtraction as the tracker does it,
  ``scripts/eval_silhouettes.py``) and the fitted model's (rasterised mesh) against the true masks;
- re-initialisations: frames after the first that the tracker initialised again.

Usage:
    python scripts/eval_tracking.py [SEQ_DIR ...] [--out DIR] [--asset default] [--frames N] [--json FILE]
                                    [--modes shape,no_shape] [--set KEY=VALUE ...]
Default sequences: ../shared/sequences/dev-2cam, dev-4cam and dev-studio-2cam. ``--set`` overrides a TrackConfig field
(``recheck_every=0``, ``distance=chamfer``) or, prefixed ``fit.``, a FitConfig field (``fit.refresh=0``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from formats import load_asset  # noqa: E402
from tracking.accuracy import joint_accuracy  # noqa: E402
from tracking.cameras import load_calibration  # noqa: E402
from tracking.contour import rasterise  # noqa: E402
from tracking.fit import FitConfig  # noqa: E402
from tracking.config import TrackConfig  # noqa: E402
from tracking.sequence import track_sequence  # noqa: E402
from tracking.silhouette import SilhouetteConfig  # noqa: E402

sys.path.insert(0, str(REPO / "scripts"))
from eval_silhouettes import evaluate_sequence, iou  # noqa: E402


def surface_error_mm(true_vertices: np.ndarray, verts: np.ndarray, faces: np.ndarray) -> float:
    """Mean distance (mm) from the true vertices (n, 3) to the triangle mesh (verts, faces)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(true_vertices.astype(np.float32))).numpy()
    return float(d.mean() * 1000.0)


def outline_distance(mask_a: np.ndarray, mask_b: np.ndarray) -> float:
    """Symmetric mean distance (px) between the outlines (boundary pixels) of two masks (H, W) uint8."""
    k = np.ones((3, 3), np.uint8)
    ea = cv2.subtract(mask_a, cv2.erode(mask_a, k))
    eb = cv2.subtract(mask_b, cv2.erode(mask_b, k))
    if not ea.any() or not eb.any():
        return float("nan")
    da = cv2.distanceTransform(cv2.bitwise_not(ea), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    db = cv2.distanceTransform(cv2.bitwise_not(eb), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return float(0.5 * (db[ea > 0].mean() + da[eb > 0].mean()))


def joint_mode(seq: Path, metrics: dict, gt) -> str:
    """``exact`` when the sequence was rendered from the tracked asset (meta.json's asset checksum is the
    track's and gt.npz has the asset's pose), else ``offset`` (module doc)."""
    meta_path = seq / "meta.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    same = (meta.get("asset") or {}).get("checksum") not in (None, "") and \
        (meta.get("asset") or {}).get("checksum") == (metrics.get("asset") or {}).get("checksum")
    return "exact" if same and "poses" in gt.files else "offset"


def evaluate_run(seq: Path, run_dir: Path, silhouettes: bool = True) -> dict:
    """Every measure of the module doc for the track in ``run_dir`` of sequence ``seq``; with
    ``silhouettes`` the observed silhouettes are segmented again (with the run's silhouette settings)."""
    gt = np.load(seq / "gt.npz", allow_pickle=False)
    tr = np.load(run_dir / "track.npz", allow_pickle=False)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    cams = load_calibration(seq)
    names = [str(n) for n in tr["camera_names"]]
    F = tr["vertices"].shape[0]
    faces = tr["faces"]
    surf, cont, model_iou = [], [], []
    for f in range(F):
        surf.append(surface_error_mm(gt["vertices"][f], tr["vertices"][f], faces))
        row, row_iou = [], []
        for n in names:
            m = cv2.imread(str(seq / "masks" / n / f"{f:06d}.png"), cv2.IMREAD_GRAYSCALE)
            cam = cams[n]
            if m is None:
                row.append(np.nan)
                row_iou.append(np.nan)
                continue
            uv, front = cam.with_size(m.shape[1], m.shape[0]).project(tr["vertices"][f].astype(np.float64))
            model = rasterise(uv, faces, m.shape) if front.all() else np.zeros_like(m)
            truth = (m > 127).astype(np.uint8) * 255
            row.append(outline_distance(truth, model))
            row_iou.append(iou(truth > 0, model > 0))
        cont.append(row)
        model_iou.append(row_iou)
    cont = np.array(cont)
    model_iou = np.array(model_iou)
    frame_c = np.nanmean(cont, axis=1)
    conv = metrics.get("shape_converged_frame") or 0
    true_stature = float(gt["stature_m"])
    est = metrics["stature_m"]
    mode = joint_mode(seq, metrics, gt)
    acc = joint_accuracy(tr["joints"], tr["joint_names"], gt["joints"][:F], gt["joint_names"], mode)
    statuses = [p.get("status") for p in metrics.get("per_frame", [])]
    out = {
        "frames": F,
        "contour_error_px": float(np.nanmean(frame_c)),
        "contour_error_px_per_camera": {n: float(np.nanmean(cont[:, i])) for i, n in enumerate(names)},
        "contour_error_px_after_convergence": float(np.nanmean(frame_c[conv:])),
        "contour_error_px_max_after_convergence": float(np.nanmax(frame_c[conv:])),
        "tracker_contour_error_px": metrics["contour_error_px"]["mean"],
        "surface_error_mm": float(np.mean(surf)),
        "surface_error_mm_after_convergence": float(np.mean(surf[conv:])),
        "stature_true_m": true_stature,
        "stature_est_m": est,
        "stature_error_mm": None if est is None else 1000.0 * (est - true_stature),
        "shape_converged_frame": conv,
        "lost_frames_after_convergence": int(np.sum(frame_c[conv:] > 5.0)),
        "joint_error_mode": acc.mode,
        "joint_error_mm": acc.mean_mm,
        "joint_error_mm_p95": acc.p95_mm,
        "joint_error_mm_max": acc.max_mm,
        "joint_error_mm_per_joint": acc.per_joint_mm,
        "swapped_frames": acc.swapped_frames,
        "shoulder_swapped_frames": int(acc.shoulders_swapped.sum()),
        "hip_swapped_frames": int(acc.hips_swapped.sum()),
        "limb_swapped_frames": acc.limb_swapped_frames,
        "swing_mirrored_frames": acc.swing_mirrored_frames,
        "model_iou_mean": float(np.nanmean(model_iou)),
        "model_iou_min": float(np.nanmin(model_iou)),
        "reinitialisations": int(sum(s == "initialised" for s in statuses[1:])),
        "lost_frames": int(sum(s == "lost" for s in statuses)),
        "fps": metrics["fps"],
        "per_frame_contour_px": [float(v) for v in frame_c],
        "per_frame_surface_mm": [float(v) for v in surf],
        "per_frame_joint_mm": [float(v) for v in acc.per_frame_mm],
        "swapped": [int(f) for f in np.flatnonzero(acc.swapped)],
    }
    if "raw_joints" in tr.files:  # refined: the per-frame fits too
        raw = joint_accuracy(tr["raw_joints"], tr["joint_names"], gt["joints"][:F], gt["joint_names"], mode)
        last = metrics["refine"]["stature_m_last_frame"]
        out.update(raw_joint_error_mm=raw.mean_mm, raw_joint_error_mm_p95=raw.p95_mm, raw_swapped_frames=raw.swapped_frames,
                   raw_limb_swapped_frames=raw.limb_swapped_frames,
                   raw_stature_error_mm=None if last is None else 1000.0 * (last - true_stature),
                   refine_ms_per_frame=metrics["refine"]["ms_per_frame"])
    if silhouettes:
        config = TrackConfig(silhouette=SilhouetteConfig(**metrics["config"]["silhouette"]),
                             background=metrics["config"].get("background", "auto"),
                             roi_margin_px=metrics["config"].get("roi_margin_px", TrackConfig.roi_margin_px))
        seg = evaluate_sequence(seq, config, F)
        out.update(silhouette_iou_median=seg["iou_median"], silhouette_iou_min=seg["iou_min"],
                   silhouette_iou_mean=seg["iou_mean"])
    return out


def summary_line(name: str, label: str, r: dict) -> str:
    """One printed line of ``evaluate_run``'s results."""
    seg = (f" | silhouette IoU {r['silhouette_iou_median']:.3f} (worst {r['silhouette_iou_min']:.3f})"
           if "silhouette_iou_median" in r else "")
    return (f"{name:10s} {label:8s} contour {r['contour_error_px']:.2f} px (after conv. {r['contour_error_px_after_convergence']:.2f}, "
            f"max {r['contour_error_px_max_after_convergence']:.2f}; tracker's own {r['tracker_contour_error_px']:.2f}) | "
            f"surface {r['surface_error_mm']:.1f} mm (after conv. {r['surface_error_mm_after_convergence']:.1f}) | "
            f"stature {r['stature_est_m']:.3f} m vs {r['stature_true_m']:.3f} ({r['stature_error_mm']:+.0f} mm) | "
            f"joints ({r['joint_error_mode']}) {r['joint_error_mm']:.1f} mm, p95 {r['joint_error_mm_p95']:.1f} | "
            f"swapped frames {r['swapped_frames']} (limbs {r['limb_swapped_frames']}, mirrored swings {r['swing_mirrored_frames']}) | model IoU {r['model_iou_mean']:.3f}{seg} | "
            f"lost after conv. {r['lost_frames_after_convergence']} | re-inits {r['reinitialisations']} | "
            f"converged frame {r['shape_converged_frame']} | {r['fps']:.1f} fps")


def parse_overrides(items: list[str]) -> tuple[dict, dict]:
    """``KEY=VALUE`` strings -> (TrackConfig overrides, FitConfig overrides); values parsed as JSON when
    they look like numbers, booleans or null, else kept as strings."""
    track, fit = {}, {}
    for kv in items:
        k, sep, v = kv.partition("=")
        if not sep:
            raise SystemExit(f"--set expects KEY=VALUE, got {kv!r}")
        val = json.loads(v) if v[:1] in "0123456789-[{tfn" else v
        (fit if k.startswith("fit.") else track)[k.removeprefix("fit.")] = val
    return track, fit


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sequences", nargs="*", help="sequence folders with gt.npz and masks/")
    ap.add_argument("--out", default="/tmp/statbody-eval-tracking", help="folder for the tracking runs")
    ap.add_argument("--asset", default="default")
    ap.add_argument("--frames", type=int, default=None, help="only the first N frames")
    ap.add_argument("--dof", default="paper")
    ap.add_argument("--solver", default="lm")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--modes", default="shape,no_shape", help="which runs: shape, no_shape or both")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="TrackConfig / fit.FitConfig override")
    args = ap.parse_args(argv)
    track_over, fit_over = parse_overrides(args.set)
    seqs = [Path(s) for s in args.sequences] or [REPO.parent / "shared" / "sequences" / n for n in ("dev-2cam", "dev-4cam", "dev-studio-2cam")]
    asset = load_asset(args.asset)
    results = {}
    for seq in seqs:
        results[seq.name] = {}
        for label, shape in (("shape", True), ("no_shape", False)):
            if label not in args.modes.split(","):
                continue
            run = Path(args.out) / seq.name / label
            fit = dataclasses.replace(FitConfig(solver=args.solver), **fit_over)
            config = dataclasses.replace(TrackConfig(dof=args.dof, shape=shape, max_frames=args.frames, fit=fit), **track_over)
            track_sequence(seq, run, asset, config, overwrite=True, progress=False)
            r = evaluate_run(seq, run, silhouettes=label == "shape")
            results[seq.name][label] = r
            print(summary_line(seq.name, label, r), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
