"""Silhouette accuracy of background subtraction against the true masks, and its per-frame cost.

For each sequence (``images/``, ``masks/``, a background plate or none) every frame of every camera is
segmented as ``statbody track`` does it (``tracking.observe.silhouettes``: every camera's gain and
threshold, the cross-view floor test of shadow-like pixels, the previous frame's box grown by
``roi_margin_px`` as the region to look in first), and compared with ``masks/<cam>/NNNNNN.png``:
intersection over union per camera and frame; the median, mean and worst per sequence; and the CPU time
of the segmentation per frame (all cameras, one core, decoding excluded).

Usage:
    python scripts/eval_silhouettes.py [SEQ_DIR ...] [--background auto|median|mog2] [--frames N]
                                       [--json FILE] [--quiet] [--set KEY=VALUE ...]
Default sequences: ../shared/sequences/dev-2cam, dev-4cam and dev-studio-2cam. A SEQ_DIR that is a folder of
sequences (e.g. ``scripts/eval_tracking_suite.py``'s ``OUT/sequences``) stands for all of them; then the
results are also aggregated per set (camera count, studio or plain by meta.json): median of the
sequences' medians, the worst frame, the share of camera frames below 0.9. ``--set KEY=VALUE`` overrides
a ``SilhouetteConfig`` field (``shadow=false``, ``shadow_min_brightness=0.5``, ``gain=false``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tracking.config import TrackConfig  # noqa: E402
from tracking.rig import open_rig  # noqa: E402
from tracking.observe import silhouettes  # noqa: E402
from tracking.silhouette import SilhouetteConfig  # noqa: E402

DEFAULT_SEQUENCES = ("dev-2cam", "dev-4cam", "dev-studio-2cam")


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1.0 when both are empty)."""
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else np.count_nonzero(a & b) / union


def evaluate_sequence(seq: Path, config: TrackConfig, frames: int | None = None) -> dict:
    """IoU per camera and frame and segmentation CPU ms per frame of one sequence (see the module doc)."""
    cv2.setNumThreads(1)
    rig = open_rig(seq, config)
    n = rig.frames.count if frames is None else min(frames, rig.frames.count)
    rois: dict = {}
    ious, cpu_ms = [], []
    m = config.roi_margin_px
    for f in range(n):
        images, _ = rig.frames.read(f)
        t0 = time.thread_time()
        sils = silhouettes(images, rig, config.silhouette, rois)
        cpu_ms.append(1e3 * (time.thread_time() - t0))
        row = []
        for cam, sil in zip(rig.cameras, sils):
            truth = cv2.imread(str(seq / "masks" / cam.name / f"{f:06d}.png"), cv2.IMREAD_GRAYSCALE)
            if sil is None or truth is None:
                row.append(np.nan)
                continue
            if not sil.empty and m > 0:
                rois[cam.name] = (sil.bbox[0] - m, sil.bbox[1] - m, sil.bbox[2] + m, sil.bbox[3] + m)
            else:
                rois.pop(cam.name, None)
            row.append(iou(sil.mask > 0, truth > 127))
        ious.append(row)
    rig.frames.close()
    ious = np.array(ious)
    per_frame = np.nanmean(ious, axis=1)
    return {
        "frames": n, "cameras": [c.name for c in rig.cameras],
        "iou_median": float(np.nanmedian(ious)), "iou_mean": float(np.nanmean(ious)), "iou_min": float(np.nanmin(ious)),
        "iou_p05": float(np.nanpercentile(ious, 5)),
        "worst": {"frame": int(np.nanargmin(ious) // ious.shape[1]), "camera": rig.cameras[int(np.nanargmin(ious) % ious.shape[1])].name},
        "segment_cpu_ms_median": float(np.median(cpu_ms)), "segment_cpu_ms_mean": float(np.mean(cpu_ms)),
        "per_frame_iou": [float(v) for v in per_frame],
        "iou_all": [float(v) for v in ious[np.isfinite(ious)]],
    }


def aggregate(results: dict) -> dict:
    """Per set (camera count, plain/studio): the sequences' IoU medians, the worst frame, the share of
    camera frames below 0.9 and the median segmentation cost."""
    sets: dict = {}
    for name, r in results.items():
        sets.setdefault(r["set"], []).append((name, r))
    out = {}
    for key, items in sorted(sets.items()):
        worst = min(items, key=lambda it: it[1]["iou_min"])
        below = np.concatenate([np.asarray(r["iou_all"]) < 0.9 for _, r in items])
        out[key] = {"sequences": len(items), "iou_median": float(np.median([r["iou_median"] for _, r in items])),
                    "iou_median_lowest": float(min(r["iou_median"] for _, r in items)),
                    "iou_min": float(worst[1]["iou_min"]), "worst": f"{worst[0]} frame {worst[1]['worst']['frame']} {worst[1]['worst']['camera']}",
                    "below_0.9": float(below.mean()),
                    "segment_cpu_ms_median": float(np.median([r["segment_cpu_ms_median"] for _, r in items]))}
    return out


def silhouette_overrides(items: list[str]) -> dict:
    """``KEY=VALUE`` strings -> SilhouetteConfig overrides (values parsed as JSON when they look like it)."""
    out = {}
    names = {f.name for f in dataclasses.fields(SilhouetteConfig)}
    for kv in items:
        k, sep, v = kv.partition("=")
        if not sep or k not in names:
            raise SystemExit(f"expected KEY=VALUE with KEY a SilhouetteConfig field ({', '.join(sorted(names))}), got {kv!r}")
        out[k] = json.loads(v) if v[:1] in "0123456789-[{tfn" else v
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sequences", nargs="*", help="sequence folders with masks/")
    ap.add_argument("--background", default="auto", choices=("auto", "median", "mog2"))
    ap.add_argument("--frames", type=int, default=None, help="only the first N frames")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--quiet", action="store_true", help="print the aggregates only")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="SilhouetteConfig override")
    args = ap.parse_args(argv)
    seqs = []
    for s in [Path(s) for s in args.sequences] or [REPO.parent / "shared" / "sequences" / n for n in DEFAULT_SEQUENCES]:
        seqs += [s] if (s / "masks").is_dir() else sorted(p for p in s.iterdir() if (p / "masks").is_dir() and ".tmp" not in p.name)
    config = TrackConfig(background=args.background,
                         silhouette=dataclasses.replace(SilhouetteConfig(), **silhouette_overrides(args.set)))
    results = {}
    for seq in seqs:
        r = evaluate_sequence(seq, config, args.frames)
        results[seq.name] = r
        meta = json.loads((seq / "meta.json").read_text()) if (seq / "meta.json").exists() else {}
        r["set"] = f"{len(r['cameras'])}cam-{'studio' if meta.get('studio') else 'plain'}"
        if args.quiet:
            continue
        print(f"{seq.name:24s} IoU median {r['iou_median']:.4f} mean {r['iou_mean']:.4f} p5 {r['iou_p05']:.4f} "
              f"worst {r['iou_min']:.4f} (frame {r['worst']['frame']}, {r['worst']['camera']}) | segmentation "
              f"{r['segment_cpu_ms_median']:.2f} ms CPU per frame (median, {len(r['cameras'])} cameras; mean "
              f"{r['segment_cpu_ms_mean']:.2f})", flush=True)
    sets = aggregate(results) if len(results) > 3 else {}
    for key, a in sets.items():
        print(f"{key:14s} {a['sequences']:3d} sequences: IoU median {a['iou_median']:.4f} (of the sequences' medians; "
              f"lowest {a['iou_median_lowest']:.4f}), worst frame {a['iou_min']:.4f} ({a['worst']}), camera frames below "
              f"0.9: {a['below_0.9']:.1%} | {a['segment_cpu_ms_median']:.2f} ms CPU per frame", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"background": args.background, "silhouette": dataclasses.asdict(config.silhouette),
                                               "sets": sets, "sequences": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
