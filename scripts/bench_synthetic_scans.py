#!/usr/bin/env python
"""Time the scan simulator (``statbody synth scans``) per scan and per stage, at several scan sizes.

    python scripts/bench_synthetic_scans.py [--sizes 30000 60000 120000] [--scans 3] [--asset default]

Runs in this process (one core's worth of threads), sizes side by side in one run; prints wall and CPU
seconds per scan (median over ``--scans`` scans) and the share of each stage, and the measured noise
and vertex counts, as JSON on the last line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import formats  # noqa: E402
from shapemodel import geometry  # noqa: E402
from shapemodel import synthetic_scans as ss  # noqa: E402

STAGES = ("butterfly", "marching_cubes_remesh", "measured_vertices", "keep_faces", "floating_blobs", "snap_landmarks")


def timed(module, names: tuple[str, ...], sink: dict):
    """Wrap module functions to add their wall time to ``sink[name]``."""
    originals = {n: getattr(module, n) for n in names}

    def wrap(name, fn):
        def inner(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                sink[name] = sink.get(name, 0.0) + time.perf_counter() - t
        return inner

    for n, fn in originals.items():
        setattr(module, n, wrap(n, fn))
    return originals


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[30_000, 60_000, 120_000])
    ap.add_argument("--scans", type=int, default=3)
    ap.add_argument("--asset", default="default")
    args = ap.parse_args(argv)
    asset = formats.load_asset(args.asset)
    ss.simulate_scan(asset, ss.ScanSimConfig(vertices=10_000), 0)  # warm-up: imports, caches
    results = {}
    for size in args.sizes:
        wall, cpu, counts, noise, stages = [], [], [], [], {}
        for i in range(args.scans):
            sink: dict = {}
            originals = timed(ss, STAGES, sink)
            t, c = time.perf_counter(), time.process_time()
            scan = ss.simulate_scan(asset, ss.ScanSimConfig(vertices=size, seed=0), i)
            wall.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
            for n, fn in originals.items():
                setattr(ss, n, fn)
            for k, v in sink.items():
                stages[k] = stages.get(k, 0.0) + v / wall[-1] / args.scans
            counts.append(len(scan.vertices))
            n_comp, labels = geometry.vertex_components(scan.faces, len(scan.vertices))
            body = labels == np.argmax(np.bincount(labels))
            tv, tf = ss.butterfly(scan.gt["vertices"].astype(np.float64), asset.faces)
            d = geometry.SurfaceQuery(tv, tf).closest(scan.vertices[body]).distance
            noise.append(float(np.sqrt(np.mean(d**2))))
        results[size] = {
            "wall_s_median": round(float(np.median(wall)), 2), "cpu_s_median": round(float(np.median(cpu)), 2),
            "vertices_median": int(np.median(counts)), "noise_rms_mm": round(float(np.mean(noise)), 3),
            "stage_share_of_wall": {k: round(v, 3) for k, v in stages.items()},
        }
        r = results[size]
        print(f"{size:>7} requested: {r['vertices_median']:>7} vertices, {r['wall_s_median']:.2f} s wall, "
              f"{r['cpu_s_median']:.2f} s CPU per scan; noise RMS {r['noise_rms_mm']:.3f} mm (asked 0.7); stages "
              + ", ".join(f"{k} {100 * v:.0f}%" for k, v in r["stage_share_of_wall"].items()))
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
