#!/usr/bin/env python3
"""Which landmarks are extreme points of the body surface in a fixed direction (a benchmark: reads gt/)?

    python scripts/extreme_landmarks.py [--data ../shared/bodyscans/dev] [--radius-mm 40]

For each landmark and each direction ``cos(t) * outwards + sin(t) * up`` (t = 0..90 deg, in the true body's
frame, ``formats.measure.heading_transform``), the ground-truth surface's farthest vertex along it within
``radius`` of the true landmark; printed: the median and 95th percentile of its distance to the landmark over
all scans and sides, for the best t. A landmark that is such an extreme point (hand tip, toe tip:
``shapemodel.extremal``) gives a few millimetres at some t; one that is not gives a large part of the radius
at every t, even starting from the true position.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_fit import truth  # noqa: E402
from formats import measure  # noqa: E402
from shapemodel.io import ScanFrame  # noqa: E402

LANDMARKS = ("acromion", "trochanterion", "tibiale_laterale", "malleolus_lateral")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[1] / ".." / "shared" / "bodyscans" / "dev")
    ap.add_argument("--radius-mm", type=float, default=40.0)
    args = ap.parse_args(argv)
    frame = ScanFrame("mm", "z")
    angles = np.radians(np.arange(0, 91, 10))
    dist: dict[str, list] = {n: [] for n in LANDMARKS}
    ids = sorted(p.stem for p in (args.data / "gt").glob("*.npz"))
    for sid in ids:
        gt = truth(args.data, sid, frame)
        marks = dict(zip(gt["names"], gt["landmarks_canonical"]))
        rot, shift = measure.heading_transform(marks)
        v = gt["canonical"] @ rot.T + shift
        for name in LANDMARKS:
            for side, sign in (("l", 1.0), ("r", -1.0)):
                o = marks[f"{name}_{side}"] @ rot.T + shift
                near = v[np.linalg.norm(v - o, axis=1) < args.radius_mm / 1000.0]
                dirs = np.stack([sign * np.cos(angles), np.zeros_like(angles), np.sin(angles)], axis=1)
                dist[name].append(1000.0 * np.linalg.norm(near[np.argmax(near @ dirs.T, axis=0)] - o, axis=1))
    print(f"{len(ids)} scans, both sides; farthest true-surface vertex within {args.radius_mm:g} mm of the true landmark")
    for name, d in dist.items():
        d = np.array(d)  # (scans * 2, angles)
        med = np.median(d, axis=0)
        k = int(np.argmin(med))
        print(f"  {name:18s} best t = {np.degrees(angles[k]):3.0f} deg: median {med[k]:5.1f} mm, p95 "
              f"{np.percentile(d[:, k], 95):5.1f} mm (every t: median {med.min():.1f}-{med.max():.1f} mm)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
