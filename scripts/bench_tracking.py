"""Per-frame cost of `statbody track` by stage, beside the bare distance transforms of the same frames.

Decodes every frame first (reported separately), then runs the tracker (`tracking.sequence.Tracker`, the
code `statbody track` runs) over the decoded frames and, in the same run, the bare distance transforms of
each frame's silhouettes: the exact EDT (OpenCV) of the full frame, the same on the tracker's crop, and
the Fast Marching Method (scikit-fmm) on the crop; also one plain (unsigned) OpenCV distanceTransform
call per full frame. Wall-clock and CPU (process) time are both reported:
on a shared machine wall time includes waiting for the CPU, so compare the ratios, which come from the
same run. OpenCV is limited to one thread and BLAS should be too (set OMP_NUM_THREADS=1 /
OPENBLAS_NUM_THREADS=1 before running; the script does when it starts).

Usage:
    python scripts/bench_tracking.py [--seq SEQ_DIR] [--frames 60] [--fmm-frames 10] [--json FILE] [key=value ...]
Default: ../shared/sequences/dev-2cam (2 cameras, 640x480). Extra ``key=value`` pairs override FitConfig.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from formats import load_asset  # noqa: E402
from tracking.distance import crop_box, signed_edt, signed_fmm  # noqa: E402
from tracking.fit import FitConfig  # noqa: E402
from tracking.sequence import TrackConfig, Tracker, open_rig  # noqa: E402


class Clock:
    """Wall and CPU time of a block, milliseconds."""

    def __enter__(self):
        self.w, self.c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall = 1e3 * (time.perf_counter() - self.w)
        self.cpu = 1e3 * (time.process_time() - self.c)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seq", default=str(REPO.parent / "shared" / "sequences" / "dev-2cam"), help="sequence folder")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--fmm-frames", type=int, default=10, help="frames on which the (slow) FMM is timed")
    ap.add_argument("--json", help="write the numbers here")
    ap.add_argument("overrides", nargs="*", help="FitConfig overrides, e.g. max_points=100")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    over = {}
    for kv in args.overrides:
        k, v = kv.split("=", 1)
        over[k] = json.loads(v) if v[:1] in "0123456789-[{tfn" else v
    config = TrackConfig(fit=dataclasses.replace(FitConfig(), **over))
    seq = Path(args.seq)
    rig = open_rig(seq, config)
    n = min(rig.frames.count, args.frames)
    decoded, decode_ms = [], []
    for f in range(n):
        with Clock() as c:
            images, _ = rig.frames.read(f)
        decoded.append(images)
        decode_ms.append(c.wall)
    tracker = Tracker(load_asset("default"), rig, config)
    stages = ("silhouette", "distance", "fit", "total")
    wall = {s: [] for s in stages}
    cpu_total, bare = [], {"edt_full": [], "edt_full_cpu": [], "raw_dt_full": [], "edt_crop": [], "fmm_crop": []}
    statuses = []
    for f, images in enumerate(decoded):
        with Clock() as c:
            fr = tracker.process(images)
        statuses.append(fr.status)
        if fr.status != "tracked":  # initialisation and lost frames are not steady-state tracking
            continue
        for s in stages:
            wall[s].append(fr.timings[s])
        cpu_total.append(c.cpu)
        # the bare distance transforms of the same silhouettes, same run
        sils = [s for s in fr.silhouettes if s is not None and not s.empty]
        with Clock() as c:
            for s in sils:
                signed_edt(s.mask)
        bare["edt_full"].append(c.wall)
        bare["edt_full_cpu"].append(c.cpu)
        with Clock() as c:  # one plain OpenCV call per camera, no signing
            for s in sils:
                cv2.distanceTransform(s.mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        bare["raw_dt_full"].append(c.wall)
        with Clock() as c:
            for s in sils:
                x0, y0, x1, y1 = crop_box(s.bbox, s.mask.shape, config.margin_px)
                signed_edt(s.mask[y0:y1, x0:x1])
        bare["edt_crop"].append(c.wall)
        if len(bare["fmm_crop"]) < args.fmm_frames:
            with Clock() as c:
                for s in sils:
                    x0, y0, x1, y1 = crop_box(s.bbox, s.mask.shape, config.margin_px)
                    signed_fmm(s.mask[y0:y1, x0:x1])
            bare["fmm_crop"].append(c.wall)
    med = {s: float(np.median(v)) for s, v in wall.items()}
    out = {
        "sequence": str(seq), "cameras": [c.name for c in rig.cameras], "resolution": [rig.cameras[0].width, rig.cameras[0].height],
        "frames_timed": len(wall["total"]), "fit_config": dataclasses.asdict(config.fit),
        "decode_ms_median": float(np.median(decode_ms)),
        "stage_ms_median": med,
        "total_cpu_ms_median": float(np.median(cpu_total)),
        "fps_median": 1000.0 / med["total"],
        "bare_edt_full_frame_ms_median": float(np.median(bare["edt_full"])),
        "bare_edt_full_frame_cpu_ms_median": float(np.median(bare["edt_full_cpu"])),
        "bare_raw_distance_transform_full_frame_ms_median": float(np.median(bare["raw_dt_full"])),
        "ratio_total_to_raw_distance_transform_full_frame": med["total"] / float(np.median(bare["raw_dt_full"])),
        "bare_edt_crop_ms_median": float(np.median(bare["edt_crop"])),
        "bare_fmm_crop_ms_median": float(np.median(bare["fmm_crop"])) if bare["fmm_crop"] else None,
        "ratio_total_to_bare_edt_full_frame": med["total"] / float(np.median(bare["edt_full"])),
        "ratio_total_to_bare_edt_full_frame_cpu": float(np.median(cpu_total)) / float(np.median(bare["edt_full_cpu"])),
        "ratio_total_to_bare_edt_crop": med["total"] / float(np.median(bare["edt_crop"])),
        "load_average": os.getloadavg(),
    }
    print(f"{seq.name}: {out['frames_timed']} tracked frames timed, {len(rig.cameras)} cameras at {out['resolution'][0]}x{out['resolution'][1]}")
    print(f"  decode (excluded)        {out['decode_ms_median']:7.2f} ms/frame")
    for s in stages:
        print(f"  {s:24s} {med[s]:7.2f} ms/frame (median, wall)")
    print(f"  total CPU time           {out['total_cpu_ms_median']:7.2f} ms/frame  ->  {out['fps_median']:.1f} fps (wall)")
    print(f"  bare EDT, full frames    {out['bare_edt_full_frame_ms_median']:7.2f} ms/frame (CPU {out['bare_edt_full_frame_cpu_ms_median']:.2f})"
          f"  ratio total/bare {out['ratio_total_to_bare_edt_full_frame']:.2f} (CPU {out['ratio_total_to_bare_edt_full_frame_cpu']:.2f})")
    print(f"  one raw cv2.distanceTransform per full frame (unsigned) {out['bare_raw_distance_transform_full_frame_ms_median']:.2f} ms/frame"
          f"  ratio total/raw {out['ratio_total_to_raw_distance_transform_full_frame']:.2f}")
    print(f"  bare EDT, person crops   {out['bare_edt_crop_ms_median']:7.2f} ms/frame  ratio total/bare {out['ratio_total_to_bare_edt_crop']:.2f}")
    if out["bare_fmm_crop_ms_median"] is not None:
        print(f"  bare FMM, person crops   {out['bare_fmm_crop_ms_median']:7.2f} ms/frame  (EDT/FMM speed ratio "
              f"{out['bare_fmm_crop_ms_median'] / out['bare_edt_crop_ms_median']:.1f}x)")
    print(f"  load average {out['load_average']}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
