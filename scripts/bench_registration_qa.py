#!/usr/bin/env python
"""How many simulated scans pass the registration's QA: flipped triangles, the other limits, over many seeds.

    python scripts/bench_registration_qa.py [--seeds 0-7] [--scans 4] [--vertices 12000 60000]
                                            [--asset default] [--work DIR] [--workers 2] [--json FILE]

For every seed and scan size, ``statbody synth scans`` (``shapemodel.synthetic_scans``) makes ``--scans``
scans from the asset (the simulator's holes, noise, floaters and posture changes), and ``register``
(``shapemodel.batch.register_dir``, default options, the template made from the chosen reference scan as
``build`` makes it) registers them. Reported per size: scans registered, scans passing every QA limit,
scans with flipped triangles (``qa_max_flipped`` is 0: ``build``'s strict QA leaves them out), the
largest count, the other problems by kind, and the vertices refilled because the projection would have
flipped a triangle. ``statbody demo`` at its test size (4 scans of 12000 vertices) is the first row.
"""

from __future__ import annotations

import argparse
import collections
import json
import re
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from formats import load_asset  # noqa: E402
from shapemodel.batch import register_dir  # noqa: E402
from shapemodel.registration import RegistrationConfig  # noqa: E402
from shapemodel.synthetic_scans import ScanSimConfig, simulate_scans  # noqa: E402
from statbody.jobs import make_mapper  # noqa: E402


def seed_range(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0-7", help="simulator seeds, e.g. 0-7")
    ap.add_argument("--scans", type=int, default=4, help="scans per seed")
    ap.add_argument("--vertices", type=int, nargs="+", default=[12000, 60000], help="scan sizes (vertices)")
    ap.add_argument("--asset", default="default")
    ap.add_argument("--work", help="working folder (default: a temporary one)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    asset = load_asset(args.asset)
    mapper = make_mapper(args.workers)
    tmp = None if args.work else tempfile.TemporaryDirectory()
    work = Path(args.work or tmp.name)
    out = {"asset": f"{asset.metadata.get('name')} {asset.asset_version}", "seeds": seed_range(args.seeds),
           "scans_per_seed": args.scans, "sizes": {}}
    for size in args.vertices:
        row = collections.Counter()
        problems = collections.Counter()
        worst = 0
        for seed in out["seeds"]:
            folder = work / f"v{size}-s{seed}"
            simulate_scans(asset, folder, ScanSimConfig(n=args.scans, seed=seed, vertices=size), mapper=mapper,
                           overwrite=True, progress=False)
            run = register_dir(folder / "scans", folder / "registered", RegistrationConfig(), mapper, overwrite=True,
                               progress=False)
            for r in run.results.values():
                flips = int(r.qa["flipped_triangles"])
                row["registered"] += 1
                row["passed"] += bool(r.passed)
                row["with_flips"] += flips > 0
                row["refilled_for_flips"] += int(r.qa["projection"]["refilled_for_flips"])
                worst = max(worst, flips)
                for p in r.problems:  # by kind: the numbers left out
                    problems[re.sub(r"[-+]?\d[\d.]*", "#", p)] += 1
            row["failed"] += len(run.errors)
        out["sizes"][size] = {**row, "max_flipped": worst, "problems": dict(problems)}
        print(f"{size:7d} vertices: {row['registered']} registered ({row['failed']} failed), {row['passed']} passed QA, "
              f"{row['with_flips']} with flipped triangles (max {worst}), {row['refilled_for_flips']} vertices refilled for flips; "
              f"problems {dict(problems)}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
