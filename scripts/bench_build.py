"""Benchmark ``statbody build``: whole-build time for 10, 20 and 30 dev scans with 1 and 2 workers.

    python scripts/bench_build.py [--sizes 10 20 30] [--workers 1 2] [--no-report] [--json build/bench_build.json]

Every run is a complete build from the raw scans into a fresh folder (no cache reused): registration,
posture normalisation, PCA, rig, evaluation, npz + USD, report. The runs of one size are done side by
side (1 worker, then 2) so that the machine's load affects both alike; results are reported as ratios:
cost growth with N (time(N) / time(smallest N), against N / smallest N for linear growth) and the speed-up
of 2 workers over 1. Stage times come from each build's metrics.json. Every build keeps
min(11, smallest N - 1) components (9 for the default sizes), so the model stages do the same work.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def scan_subset(dev: Path, ids: list[str], root: Path) -> Path:
    """A scan folder holding links to the first scans of the dev set (scans/ + landmarks/)."""
    (root / "scans").mkdir(parents=True)
    (root / "landmarks").mkdir()
    for sid in ids:
        (root / "scans" / f"{sid}.ply").symlink_to(dev / "scans" / f"{sid}.ply")
        (root / "landmarks" / f"{sid}.pp").symlink_to(dev / "landmarks" / f"{sid}.pp")
    return root


def main() -> int:
    from shapemodel.build import BuildConfig, build_model
    from statbody.jobs import make_mapper

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scans", default=str(REPO.parent / "shared" / "bodyscans" / "dev"))
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 20, 30])
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--no-report", action="store_true", help="time the builds without report/")
    ap.add_argument("--json", default=str(REPO / "build" / "bench_build.json"), help="where the results go")
    args = ap.parse_args()

    dev = Path(args.scans)
    all_ids = sorted(p.stem for p in (dev / "scans").glob("*.ply"))
    # the same model size for every N (10 scans allow at most 9 components)
    config = BuildConfig(components=min(11, min(args.sizes) - 1), report=not args.no_report)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_build_") as tmp:
        tmp = Path(tmp)
        for n in args.sizes:
            scans = scan_subset(dev, all_ids[:n], tmp / f"scans{n}")
            for w in args.workers:
                out = tmp / f"out{n}_w{w}"
                t0 = time.perf_counter()
                result = build_model(scans, out, config, make_mapper(w), progress=False)
                wall = time.perf_counter() - t0
                stages = result.summary.timings_s
                rows.append({"scans": n, "workers": w, "wall_s": round(wall, 2), "stages_s": stages,
                             "per_scan_registration_s": result.registration.summary.median_time_per_scan_s})
                print(f"N={n:3d} workers={w}: {wall:7.1f} s  (registration {stages['registration']:.1f} s, "
                      f"posture {stages['posture']:.1f} s, evaluation {stages['evaluation']:.1f} s, "
                      f"report {stages.get('report', 0.0):.1f} s)", flush=True)

    def t(n, w):
        return next(r["wall_s"] for r in rows if r["scans"] == n and r["workers"] == w)

    n0 = args.sizes[0]
    print("\ncost growth with N (linear growth = N / N0):")
    for w in args.workers:
        print(f"  workers={w}: " + ", ".join(f"N={n}: {t(n, w) / t(n0, w):.2f} (linear {n / n0:.2f})" for n in args.sizes))
    if len(args.workers) > 1:
        w0, w1 = args.workers[0], args.workers[-1]
        print(f"speed-up of {w1} workers over {w0}: " + ", ".join(f"N={n}: {t(n, w0) / t(n, w1):.2f}x" for n in args.sizes))
    big = max(args.sizes)
    print(f"whole build, {big} scans, {max(args.workers)} workers: {t(big, max(args.workers)):.1f} s (target <= 180 s)")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"runs": rows, "report": not args.no_report}, indent=1))
    print(f"results: {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
