"""Benchmark ``BodyAsset.evaluate`` (shape blend + joint regression + forward kinematics + LBS).

    python scripts/bench_evaluate.py [ASSET] [--repeats 2000]

Prints the median time of one body and per body in batches, and the share of each stage, measured in
the same run (ratios are stable on a noisy machine; absolute times are not).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from formats import load_asset
from formats.asset import skin_vertices, skinning_transforms


def median_time(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("asset", nargs="?", default="default")
    ap.add_argument("--repeats", type=int, default=2000)
    args = ap.parse_args()
    a = load_asset(args.asset)
    rng = np.random.default_rng(0)
    b = rng.normal(size=a.n_components)
    pose = rng.normal(scale=0.3, size=(a.n_joints, 3))
    t = np.array([0.1, 0.2, 0.0])
    a.evaluate(b, pose, t)  # build cached matrices

    full = median_time(lambda: a.evaluate(b, pose, t), args.repeats)
    v_rest = a.shaped_vertices(b[None])
    j_rest = a.joints_of(v_rest)
    g = a.forward_kinematics(j_rest, pose[None])
    A = skinning_transforms(g, j_rest)
    stages = {
        "shape blend": median_time(lambda: a.shaped_vertices(b[None]), args.repeats),
        "joint regression": median_time(lambda: a.joints_of(v_rest), args.repeats),
        "forward kinematics": median_time(lambda: a.forward_kinematics(j_rest, pose[None]), args.repeats),
        "skinning": median_time(lambda: skin_vertices(v_rest, A, a.skin_weight_matrix), args.repeats),
    }
    print(f"asset: {a.n_vertices} vertices, {a.n_joints} joints, {a.n_components} components")
    print(f"evaluate, one body: {full * 1e6:.0f} us (median of {args.repeats})")
    for name, s in stages.items():
        print(f"  {name:<20} {s * 1e6:6.0f} us  ({s / full:5.1%} of one evaluate)")
    for B in (16, 64):
        bb = rng.normal(size=(B, a.n_components))
        pp = rng.normal(scale=0.3, size=(B, a.n_joints, 3))
        tb = median_time(lambda: a.evaluate(bb, pp), max(20, args.repeats // B))
        print(f"evaluate, batch of {B}: {tb * 1e6 / B:.0f} us per body ({full / (tb / B):.1f}x the single-body rate)")


if __name__ == "__main__":
    main()
