"""Silhouette accuracy of background subtraction against the true masks, and its per-frame cost.

For each sequence (``images/``, ``masks/``, a background plate or none) every frame of every camera is
segmented as ``statbody track`` does it (``tracking.observe``'s call of ``tracking.silhouette.segment``
with the previous frame's box grown by ``roi_margin_px`` as the region to look in first), and compared with ``masks/<cam>/NNNNNN.png``:
intersection over union per camera and frame; the median, mean and worst per sequence; and the CPU time
of the segmentation per frame (all cameras, one core, decoding excluded).

Usage:
    python scripts/eval_silhouettes.py [SEQ_DIR ...] [--background auto|median|mog2] [--frames N]
                                       [--json FILE] [KEY=VALUE ...]
Default sequences: ../shared/sequences/dev-2cam, dev-4cam and dev-studio-2cam. ``KEY=VALUE`` overrides a
``SilhouetteConfig`` field (``shadow=false``, ``shadow_alpha_min=0.4``, ``gain=false``).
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
from tracking.silhouette import SilhouetteConfig, segment  # noqa: E402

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
        row, t = [], 0.0
        for cam in rig.cameras:
            img = images.get(cam.name)
            truth = cv2.imread(str(seq / "masks" / cam.name / f"{f:06d}.png"), cv2.IMREAD_GRAYSCALE)
            if img is None or truth is None:
                row.append(np.nan)
                continue
            t0 = time.thread_time()
            sil = segment(img, rig.backgrounds[cam.name], config.silhouette, rois.get(cam.name))
            t += time.thread_time() - t0
            if not sil.empty and m > 0:
                rois[cam.name] = (sil.bbox[0] - m, sil.bbox[1] - m, sil.bbox[2] + m, sil.bbox[3] + m)
            else:
                rois.pop(cam.name, None)
            row.append(iou(sil.mask > 0, truth > 127))
        ious.append(row)
        cpu_ms.append(1e3 * t)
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
    }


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
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="SilhouetteConfig override")
    args = ap.parse_args(argv)
    seqs = [Path(s) for s in args.sequences] or [REPO.parent / "shared" / "sequences" / n for n in DEFAULT_SEQUENCES]
    config = TrackConfig(background=args.background,
                         silhouette=dataclasses.replace(SilhouetteConfig(), **silhouette_overrides(args.set)))
    results = {}
    for seq in seqs:
        r = evaluate_sequence(seq, config, args.frames)
        results[seq.name] = r
        print(f"{seq.name:24s} IoU median {r['iou_median']:.4f} mean {r['iou_mean']:.4f} p5 {r['iou_p05']:.4f} "
              f"worst {r['iou_min']:.4f} (frame {r['worst']['frame']}, {r['worst']['camera']}) | segmentation "
              f"{r['segment_cpu_ms_median']:.2f} ms CPU per frame (median, {len(r['cameras'])} cameras; mean "
              f"{r['segment_cpu_ms_mean']:.2f})", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"background": args.background, "silhouette": dataclasses.asdict(config.silhouette),
                                               "sequences": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
