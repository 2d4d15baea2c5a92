#!/usr/bin/env python
"""How the landmark correction's estimate was chosen (docs/fit.md, *Landmark correction*; a benchmark: reads gt/).

    python scripts/landmark_correction_variants.py --work build/bench_kf [--data ../shared/bodyscans/dev]
                                                   [--train 0-19] [--test 20-29] [--workers 2]

WORK/model is a model that ``scripts/bench_fit.py`` built (with the landmark correction: its metrics.json holds
every training scan's held-out offsets, ``landmark_offsets.per_scan_mm``). The test scans are fitted with it
*without* the correction (WORK/variants/test_fit), the training scans by the model itself (WORK/variants/
train_fit, the in-sample estimate), and each estimate of the offsets is applied to the test fits' output
landmarks (``landmark_bias.apply_offsets``, onto the registration): landmark error against the true landmark
vertices (median, p95, mean mm) and the issue's measurements (mean error, 95 % CI) for

- none; in sample (the model fitting its own training scans); the 5-fold mean (what the build stores);
- the 5-fold mean averaged over left and right (mirrored); only the components beyond 2 standard errors;
- the 5-fold offsets regressed on the shape (ridge, ``b`` of each training scan's in-sample fit -> its held-out
  offsets; the ridge weight chosen by leave-one-out over the training scans), each test scan corrected by
  the prediction from its own fitted ``b``: whether the per-scan spread (not only the mean) is predictable;
- the test scans' own mean error (an oracle: what a perfect bias estimate could give, not usable).

(The adopted way, the correction applied to the landmarks the second warp holds, is ``fit``'s default:
``scripts/bench_fit.py`` measures it.) Prints a table; ``--json`` writes it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "scripts"))

import bench_fit as bf  # noqa: E402
import formats  # noqa: E402
from formats import measure  # noqa: E402
from formats.atomic import write_json  # noqa: E402
from formats.jacobian import PosedJacobians  # noqa: E402
from formats.sections import MeshSections  # noqa: E402
from shapemodel.geometry import SurfaceQuery  # noqa: E402
from shapemodel.landmark_bias import SCAN_FOUND, apply_offsets, mean_offsets, scan_offsets  # noqa: E402
from shapemodel.landmarks import load_scan_landmarks  # noqa: E402
from shapemodel.autofit import fit_scans  # noqa: E402
from shapemodel.scanfit import FitConfig, _scheme  # noqa: E402
from statbody.jobs import make_mapper  # noqa: E402

SEVEN = ("stature", "biacromial_breadth", "arm_length", "trochanterion_height", "chest_girth", "waist_girth",
         "hip_girth")


def evaluate(asset, offsets, fits: dict, data: Path, frame) -> dict:
    """Landmark error and measurement error of the test fits with ``offsets`` (L, 3) m applied to their output
    (or {scan id: (L, 3)}, one per scan)."""
    jac = PosedJacobians(asset)
    faces = asset.faces.astype(np.int64)
    names = [str(n) for n in asset.landmark_names]
    errs, meas = [], {}
    for sid, r in sorted(fits.items()):
        off = offsets[sid] if isinstance(offsets, dict) else offsets
        with_offsets = dataclasses.replace(asset, landmark_offsets=off.astype(np.float32))
        gt = bf.truth(data, sid, frame)
        lm = apply_offsets(with_offsets, jac, r.shape, r.pose, r.rotation, r.scale, r.landmarks_canonical,
                           SurfaceQuery(r.vertices_canonical, faces, 1))
        errs.append(np.linalg.norm(lm - gt["landmarks_canonical"], axis=1) * 1000)
        m = measure.measurements(r.vertices_canonical, dict(zip(names, lm)), MeshSections(faces),
                                 bf.scan_surface(data / "scans" / f"{sid}.ply", frame))
        t = bf.truth_measurements(gt)
        for k in SEVEN:
            meas.setdefault(k, []).append(1000 * (m[k] - t[k]))
    e = np.concatenate(errs)
    return {"landmarks_mm": bf.stats(e), "measurements": bf.error_table(meas)}


def shape_regressed(names: list[str], folds: np.ndarray, b_train: np.ndarray, b_test: dict,
                    ridge=(0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0)) -> dict:
    """{scan id: (L, 3) offsets} predicted from each test scan's shape: a ridge regression of the training
    scans' held-out offsets ``folds`` (n, L, 3) on their shapes ``b_train`` (n, t) (sigma), the weight of
    ``ridge`` with the lowest leave-one-out error; missing (NaN) offsets take the landmark's mean."""
    n = len(folds)
    mean, b_mean = mean_offsets(names, folds), b_train.mean(axis=0)
    y = np.where(np.isfinite(folds), folds, mean[None]).reshape(n, -1)
    x = b_train - b_mean
    yc = y - y.mean(axis=0)
    best = None
    for lam in ridge:
        hat = x @ np.linalg.solve(x.T @ x + lam * np.eye(x.shape[1]), x.T)
        loo = ((yc - hat @ yc) / (1.0 - np.diag(hat))[:, None]) ** 2
        if best is None or loo.mean() < best[0]:
            best = (loo.mean(), lam)
    lam = best[1]
    w = np.linalg.solve(x.T @ x + lam * np.eye(x.shape[1]), x.T @ yc)
    print(f"shape regression: ridge {lam} (leave-one-out mean square {best[0] * 1e6:.2f} mm^2, "
          f"the mean alone {(yc ** 2).mean() * 1e6 * n / (n - 1):.2f} mm^2)")
    tips = np.isin(names, SCAN_FOUND)
    out = {}
    for sid, b in b_test.items():
        pred = mean + ((b - b_mean) @ w).reshape(len(names), 3)
        pred[tips] = 0.0
        out[sid] = pred
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    bf.split_arguments(ap, "bench_kf")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    asset = formats.load_asset(args.work / "model" / "body.npz")
    info = json.loads((args.work / "model" / "metrics.json").read_text()).get("landmark_offsets", {})
    if "per_scan_mm" not in info:
        raise SystemExit(f"{args.work / 'model'} has no landmark_offsets.per_scan_mm: build it with this statbody")
    names = [str(n) for n in asset.landmark_names]
    tips = np.isin(names, SCAN_FOUND)
    frame = bf.ScanFrame("mm", "z")
    plain = FitConfig(landmark_correction=False)
    test_ids, train_ids = bf.ids_from(args.test), bf.ids_from(args.train)
    bare = {s: args.data / "scans" / f"{s}.ply" for s in test_ids}  # a dict of paths: no landmark file is read
    mapper = make_mapper(args.workers)  # the fits resume from their caches when the script runs again
    test = fit_scans(bare, args.work / "variants" / "test_fit", asset, plain, mapper, overwrite=True, progress=False).results
    train = fit_scans({s: args.data / "scans" / f"{s}.ply" for s in train_ids}, args.work / "variants" / "train_fit",
                      asset, plain, mapper, overwrite=True, progress=False).results
    jac = PosedJacobians(asset)

    def hand_placed(sid, r):
        pts, _ = load_scan_landmarks(args.data / "scans" / f"{sid}.ply", _scheme(asset), args.data / "landmarks" / f"{sid}.pp")
        return r.frame.to_canonical(pts)

    folds = np.array([[info["per_scan_mm"][s][n] for n in names] for s in sorted(info["per_scan_mm"])], np.float64) / 1000
    kfold = mean_offsets(names, folds)
    in_sample = mean_offsets(names, np.stack([scan_offsets(asset, jac, r, hand_placed(s, r)) for s, r in train.items()]))
    mirrored = kfold.copy()
    for i, n in enumerate(names):
        if n.endswith("_l") and n[:-2] + "_r" in names:
            j, flip = names.index(n[:-2] + "_r"), np.array([-1.0, 1.0, 1.0])
            mirrored[i] = 0.5 * (kfold[i] + kfold[j] * flip)
            mirrored[j] = mirrored[i] * flip
    se = np.nanstd(folds, axis=0, ddof=1) / np.sqrt(len(folds))
    significant = np.where(np.abs(kfold) > 2 * se, kfold, 0.0)
    regressed = shape_regressed(names, folds, np.stack([train[s].shape for s in sorted(info["per_scan_mm"])]),
                                {s: r.shape for s, r in test.items()})
    oracle = mean_offsets(names, np.stack([scan_offsets(asset, jac, r, bf.truth(args.data, s, frame)["landmarks_canonical"])
                                           for s, r in test.items()]))
    variants = {"none": np.zeros_like(kfold), "in sample": in_sample, "5-fold mean (stored)": kfold,
                "5-fold, left/right averaged": mirrored, "5-fold, beyond 2 standard errors only": significant,
                "5-fold, regressed on the shape (ridge)": regressed,
                "oracle: the test scans' own mean error": oracle}
    out = {}
    corr = {k: [round(float(np.corrcoef(v[~tips, c], oracle[~tips, c])[0, 1]), 2) for c in range(3)]
            for k, v in variants.items() if k not in ("none",) and not isinstance(v, dict)}
    print(f"{'offsets':40s} {'|offset| mm':>11s} {'corr x,y,z with the test error':>32s}   landmarks median/p95/mean  "
          + "  ".join(SEVEN))
    for label, off in variants.items():
        res = evaluate(asset, off, test, args.data, frame)
        stack = np.stack(list(off.values())) if isinstance(off, dict) else off[None]
        size = float(np.linalg.norm(stack[:, ~tips], axis=2).mean() * 1000)
        out[label] = {**res, "mean_offset_mm": round(size, 2), "correlation_with_test_error": corr.get(label)}
        lm, m = res["landmarks_mm"], res["measurements"]
        print(f"{label:40s} {size:11.2f} {str(corr.get(label, '')):>32s}   {lm['median']:.2f}/{lm['p95']:.2f}/{lm['mean']:.2f}  "
              + "  ".join(f"{m[k]['mean']:+.2f} [{m[k]['ci95'][0]:.2f}, {m[k]['ci95'][1]:.2f}]" for k in SEVEN))
    if args.json:
        write_json(args.json, out, overwrite=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
