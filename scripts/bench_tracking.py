"""Per-frame cost of `statbody track` by stage, beside the bare distance transforms of the same frames.

Decodes every frame first (reported separately), then runs the tracker (`tracking.sequence.Tracker`, the
code `statbody track` runs, with its defaults: 5 iterations) over the decoded frames and, in the same
run, the bare distance transforms of each frame's silhouettes: the signed exact EDT (OpenCV,
``DIST_MASK_PRECISE``) of the full frame per camera (the reference of the speed target), one plain
unsigned OpenCV ``distanceTransform`` per full frame, and on the tracker's crops the exact EDT, the 5x5
chamfer EDT and the Fast Marching Method (scikit-fmm); and the segmentation of the same frames in the
same boxes without the studio model (no gain, no shadow test: plain subtraction), beside the tracker's. The
first frame's start (the initialisation's search) is timed apart: it is not steady-state tracking.

The frames are tracked ``--repeat`` times (a fresh tracker each time) and the repeat with the lowest
median total is reported, with every repeat's median beside it. Everything runs on one core (OpenCV and BLAS limited to one thread). Both wall-clock and CPU time
(``time.thread_time``) are reported; on a shared machine the wall time includes waiting for a core, so
the CPU times and the ratios, which come from the same run, are the figures to compare.

Usage:
    python scripts/bench_tracking.py [--seq SEQ_DIR] [--frames 60] [--fmm-frames 10] [--repeat 3] [--distance chamfer]
                                     [--json FILE] [key=value ...]
Default: ../shared/sequences/dev-2cam (2 cameras, 640x480). Extra ``KEY=VALUE`` pairs override TrackConfig
fields, ``fit.KEY=VALUE`` FitConfig fields (as in ``scripts/eval_tracking.py --set``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from formats import load_asset  # noqa: E402
from tracking.distance import METHODS, crop_box, signed_edt, signed_fmm  # noqa: E402
from tracking.fit import FitConfig  # noqa: E402
from tracking.config import TrackConfig  # noqa: E402
from tracking.rig import open_rig  # noqa: E402
from tracking.sequence import Tracker  # noqa: E402
from tracking.silhouette import segment  # noqa: E402

sys.path.insert(0, str(REPO / "scripts"))
from eval_tracking import parse_overrides  # noqa: E402

STAGES = ("silhouette", "distance", "fit", "total")


class Clock:
    """Wall and CPU (this thread) time of a block, milliseconds."""

    def __enter__(self):
        self.w, self.c = time.perf_counter(), time.thread_time()
        return self

    def __exit__(self, *exc):
        self.wall = 1e3 * (time.perf_counter() - self.w)
        self.cpu = 1e3 * (time.thread_time() - self.c)


def bare_transforms(sils, margin: int, fmm: bool) -> dict:
    """CPU ms of the bare distance transforms of one frame's silhouettes (all cameras)."""
    out = {}
    crops = [s.mask[y0:y1, x0:x1] for s in sils for x0, y0, x1, y1 in [crop_box(s.bbox, s.mask.shape, margin)]]
    with Clock() as c:
        for s in sils:
            signed_edt(s.mask)
    out["edt_full"] = c.cpu
    with Clock() as c:  # one plain OpenCV call per camera, no signing
        for s in sils:
            cv2.distanceTransform(s.mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    out["raw_dt_full"] = c.cpu
    with Clock() as c:
        for m in crops:
            signed_edt(m)
    out["edt_crop"] = c.cpu
    with Clock() as c:
        for m in crops:
            signed_edt(m, exact=False)
    out["chamfer_crop"] = c.cpu
    if fmm:
        with Clock() as c:
            for m in crops:
                signed_fmm(m)
        out["fmm_crop"] = c.cpu
    return out


def plain_segmentation_ms(tracker: Tracker, images: dict, rois: dict) -> float:
    """CPU ms of segmenting one frame's images without gain and shadow test, in the tracker's boxes."""
    cfg = dataclasses.replace(tracker.config.silhouette, gain=False, shadow=False)
    with Clock() as c:
        for cam in tracker.cams:
            if images.get(cam.name) is not None:
                segment(images[cam.name], tracker.rig.backgrounds[cam.name], cfg, rois.get(cam.name))
    return c.cpu


def run_once(tracker: Tracker, decoded: list, margin: int, fmm_frames: int) -> tuple[dict, dict, dict, list]:
    """Track the decoded frames once: per stage the wall and CPU ms of every tracked frame, the bare
    distance transforms and plain segmentation of the same frames, and the total CPU ms of each start."""
    wall = {s: [] for s in STAGES}
    cpu = {s: [] for s in STAGES}
    bare = {}
    starts = []
    with threadpool_limits(limits=1):
        for images in decoded:
            rois = dict(tracker.rois)
            fr = tracker.process(images)
            if fr.status == "initialised":
                starts.append(fr.timings["total_cpu"])
            if fr.status != "tracked":  # initialisation and lost frames are not steady-state tracking
                continue
            for s in STAGES:
                wall[s].append(fr.timings[s])
                cpu[s].append(fr.timings[s + "_cpu"])
            sils = [s for s in fr.silhouettes if s is not None and not s.empty]
            for k, v in bare_transforms(sils, margin, len(cpu["total"]) <= fmm_frames).items():
                bare.setdefault(k, []).append(v)
            bare.setdefault("plain_segmentation", []).append(plain_segmentation_ms(tracker, images, rois))
    return wall, cpu, bare, starts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seq", default=str(REPO.parent / "shared" / "sequences" / "dev-2cam"), help="sequence folder")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--fmm-frames", type=int, default=10, help="frames on which the (slow) FMM is timed")
    ap.add_argument("--repeat", type=int, default=3, help="track the frames this many times; the repeat with the "
                    "lowest median total is reported (the machine's other load only ever adds time)")
    ap.add_argument("--distance", choices=METHODS, default=TrackConfig.distance, help="the tracker's distance method")
    ap.add_argument("--json", help="write the numbers here")
    ap.add_argument("overrides", nargs="*", help="TrackConfig overrides (recheck_every=2) or, prefixed fit., FitConfig ones (fit.refresh=3)")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    track_over, fit_over = parse_overrides(args.overrides)
    config = dataclasses.replace(TrackConfig(distance=args.distance, fit=dataclasses.replace(FitConfig(), **fit_over)), **track_over)
    seq = Path(args.seq)
    rig = open_rig(seq, config)
    n = min(rig.frames.count, args.frames)
    decoded, decode_ms = [], []
    for f in range(n):
        with Clock() as c:
            images, _ = rig.frames.read(f)
        decoded.append(images)
        decode_ms.append(c.wall)
    asset = load_asset("default")
    runs = [run_once(Tracker(asset, rig, config), decoded, config.margin_px, args.fmm_frames) for _ in range(args.repeat)]
    totals = [float(np.median(r[1]["total"])) for r in runs]
    wall, cpu, bare, _ = runs[int(np.argmin(totals))]  # the least disturbed repeat
    first_start = min(r[3][0] for r in runs) if all(r[3] for r in runs) else None  # the least disturbed
    med_wall = {s: float(np.median(v)) for s, v in wall.items()}
    med_cpu = {s: float(np.median(v)) for s, v in cpu.items()}
    med_bare = {k: float(np.median(v)) for k, v in bare.items()}
    out = {
        "sequence": str(seq), "cameras": [c.name for c in rig.cameras], "resolution": [rig.cameras[0].width, rig.cameras[0].height],
        "frames_timed": len(cpu["total"]), "distance": config.distance, "fit_config": dataclasses.asdict(config.fit),
        "decode_ms_median": float(np.median(decode_ms)),
        "stage_ms_median_wall": med_wall,
        "stage_ms_median_cpu": med_cpu,
        "total_ms_cpu_mean": float(np.mean(cpu["total"])),
        "total_ms_cpu_p95": float(np.percentile(cpu["total"], 95)),
        "total_ms_cpu_max": float(np.max(cpu["total"])),
        "first_start_ms_cpu": first_start,
        "fps_median_cpu": 1000.0 / med_cpu["total"],
        "fps_median_wall": 1000.0 / med_wall["total"],
        "bare_cpu_ms_median": med_bare,
        "ratio_total_to_bare_edt_full_frame_cpu": med_cpu["total"] / med_bare["edt_full"],
        "ratio_total_to_raw_distance_transform_full_frame_cpu": med_cpu["total"] / med_bare["raw_dt_full"],
        "ratio_total_to_bare_edt_crop_cpu": med_cpu["total"] / med_bare["edt_crop"],
        "ratio_silhouette_to_plain_segmentation_cpu": med_cpu["silhouette"] / med_bare["plain_segmentation"],
        "repeat_total_ms_median_cpu": totals,
        "load_average": os.getloadavg(),
    }
    print(f"{seq.name}: {out['frames_timed']} tracked frames timed, {len(rig.cameras)} cameras at "
          f"{out['resolution'][0]}x{out['resolution'][1]}, distance {config.distance}, one core")
    print(f"  decode (excluded)            {out['decode_ms_median']:7.2f} ms/frame (wall)")
    print("  stage                      CPU ms    wall ms   (median per frame)")
    for s in STAGES:
        print(f"  {s:24s} {med_cpu[s]:8.2f}  {med_wall[s]:8.2f}")
    print(f"  -> {out['fps_median_cpu']:.1f} fps by CPU time, {out['fps_median_wall']:.1f} fps by wall time")
    print(f"  median total CPU ms of each repeat: {', '.join(f'{t:.2f}' for t in totals)} (the lowest reported)")
    print(f"  total CPU ms per frame: mean {out['total_ms_cpu_mean']:.2f}, 95th percentile {out['total_ms_cpu_p95']:.2f}, "
          f"max {out['total_ms_cpu_max']:.2f} (frames with an arm re-search cost more)")
    if first_start is not None:
        print(f"  the first frame's start (initialisation, not in the figures above): {first_start:.0f} ms CPU (lowest of the repeats)")
    print(f"  plain subtraction (no gain, no shadow test) of the same frames in the same boxes {med_bare['plain_segmentation']:7.2f}"
          f"   silhouettes / this = {med_cpu['silhouette'] / med_bare['plain_segmentation']:.2f}")
    print("  bare distance transforms of the same silhouettes (CPU ms per frame, all cameras):")
    print(f"    signed exact EDT, full frames  {med_bare['edt_full']:7.2f}   total / this = {out['ratio_total_to_bare_edt_full_frame_cpu']:.2f}")
    print(f"    raw cv2.distanceTransform, full frames (unsigned) {med_bare['raw_dt_full']:7.2f}   total / this = "
          f"{out['ratio_total_to_raw_distance_transform_full_frame_cpu']:.2f}")
    print(f"    signed exact EDT, crops        {med_bare['edt_crop']:7.2f}")
    print(f"    signed chamfer EDT, crops      {med_bare['chamfer_crop']:7.2f}   (exact / chamfer {med_bare['edt_crop'] / med_bare['chamfer_crop']:.1f}x)")
    if "fmm_crop" in med_bare:
        print(f"    FMM, crops ({len(bare['fmm_crop'])} frames)        {med_bare['fmm_crop']:7.2f}   (FMM / exact EDT {med_bare['fmm_crop'] / med_bare['edt_crop']:.1f}x)")
    print(f"  load average {out['load_average']}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
