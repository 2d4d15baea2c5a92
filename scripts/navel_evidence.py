#!/usr/bin/env python
"""Is the omphalion (navel) marked on the dev bodies' surface? (a benchmark: reads gt/)

    python scripts/navel_evidence.py [--data ../shared/bodyscans/dev] [--ids 0-19] [--radius-mm 50]

For each ground-truth mesh: a quadric height field fitted (least squares) to the vertices within
``radius`` of the true omphalion, along their mean normal; prints the residual at the omphalion and the
deepest residual with its distance from the omphalion. A navel would be a clear pit (several mm deep) at the
omphalion; without one there is no local evidence on a scan to place the landmark by (docs/fit.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shapemodel import geometry  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "bodyscans" / "dev")
    ap.add_argument("--ids", default="0-19")
    ap.add_argument("--radius-mm", type=float, default=50.0)
    args = ap.parse_args(argv)
    lo, hi = (int(x) for x in args.ids.split("-"))
    at, deepest, where = [], [], []
    for i in range(lo, hi + 1):
        with np.load(args.data / "gt" / f"dev{i:03d}.npz", allow_pickle=False) as z:
            v, f = z["vertices"].astype(np.float64), z["faces"].astype(np.int64)
            names = [str(n) for n in z["landmark_names"]]
            vid = int(z["landmark_vertex"][names.index("omphalion")])
        ids = np.asarray(cKDTree(v).query_ball_point(v[vid], args.radius_mm))
        n = geometry.vertex_normals(v, f)[ids].mean(axis=0)
        n /= np.linalg.norm(n)
        a = np.cross(n, [0.0, 0.0, 1.0])
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        p = v[ids] - v[ids].mean(axis=0)
        x, y, h = p @ a, p @ b, p @ n
        design = np.c_[np.ones_like(x), x, y, x * x, x * y, y * y]
        r = h - design @ np.linalg.lstsq(design, h, rcond=None)[0]
        k = int(np.argmin(r))
        at.append(r[int(np.flatnonzero(ids == vid)[0])])
        deepest.append(r[k])
        where.append(np.linalg.norm(v[ids[k]] - v[vid]))
        print(f"dev{i:03d}: residual at the omphalion {at[-1]:+.2f} mm; deepest {deepest[-1]:+.2f} mm, {where[-1]:.1f} mm from it")
    print(f"residual at the omphalion {min(at):+.2f} .. {max(at):+.2f} mm; deepest point {min(where):.1f} .. {max(where):.1f} mm away"
          f" ({min(deepest):+.2f} .. {max(deepest):+.2f} mm)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
