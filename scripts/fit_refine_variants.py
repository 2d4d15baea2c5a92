#!/usr/bin/env python
"""Refinement variants of ``statbody fit`` measured side by side (a benchmark: reads gt/).

    python scripts/fit_refine_variants.py [IDS] [VARIANTS] [OUT_JSON] [FIT_OPTIONS_JSON]
    e.g. python scripts/fit_refine_variants.py 20-29 C,E build/bench/variants.json '{}'

Needs a ``scripts/bench_fit.py --work build/bench`` folder (``WORK=DIR`` for another; its model, and ``register``'s registrations of the
scans, REGDIR relative to it, default register/registrations; model/registrations for the training scans).
Each scan is fitted once (``FitConfig(**FIT_OPTIONS)``, the scan alone); after fit's own refinement ("A")
the variants start from the same model fit: C = ``register``'s warp from the asset's mean body through A's
landmarks (on the scan), E = the same from the posed model fit, F / G = E with the second warp's settings
(20 mm start, 5 iterations; with / without scan controls); then normal projection and the surface fit.
Prints, per variant, the correspondence error (as ``eval_correspondence.py``) and the landmark error against
the true landmark vertices, median and p95 over all scans, and the per-scan medians. SRC: the source tree
to import (to measure another version side by side).
"""
import json
import sys
import time
import os
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SRC = Path(os.environ.get("SRC", REPO))
sys.path[:0] = [str(SRC), str(SRC / "scripts")]
import bench_fit as bf  # noqa: E402
import formats  # noqa: E402
from shapemodel import geometry, scanfit  # noqa: E402
from shapemodel.io import ScanFrame  # noqa: E402
from shapemodel.registration import RegistrationConfig, fit_surface, fit_warp, project_onto_scan  # noqa: E402

data = REPO.parent / "shared/bodyscans/dev"
if len(sys.argv) > 1 and sys.argv[1] in ("-h", "--help"):
    print(__doc__)
    sys.exit(0)
work = Path(os.environ.get("WORK", REPO / "build/bench"))
if not (work / "model/body.npz").is_file():
    sys.exit(f"{work}: no benchmark folder (model/body.npz); run `python scripts/bench_fit.py --work {work}` first "
             "or point WORK at one")
asset = formats.load_asset(work / "model/body.npz")
names = [str(n) for n in asset.landmark_names]
test = bf.ids_from(sys.argv[1] if len(sys.argv) > 1 else "20-29")
variants = [v for v in sys.argv[2].split(",") if v] if len(sys.argv) > 2 else ["C", "E"]
opts = json.loads(sys.argv[4]) if len(sys.argv) > 4 else {}
store = {}
orig_refine = scanfit._refine


def finish(template, warped, scan, cfg):
    p, filled, _ = project_onto_scan(template, warped, scan, cfg)
    v, _ = fit_surface(template, p, scan, geometry.face_normals(warped, template.faces), cfg)
    return v


def patched(model, template, scan, target, reg_config, config, given, correct=None):
    out = orig_refine(model, template, scan, target, reg_config, config, given, correct)
    res = {"A": out[0], "model": template.vertices}
    lmA = scan.query.closest(template.landmarks_of(out[0])).points
    base = RegistrationConfig(crotch_landmark=False, threads=1)
    for var in variants:
        c0 = time.process_time()
        if var in ("C", "C5"):  # the mean body as template, register's warp through A's landmarks (on the scan)
            t = replace(template, vertices=asset.mean_vertices.astype(np.float64))
        else:
            t = template
        cfg = base if not var.endswith("5") else replace(base, add_scan_controls=30)
        if var == "F":
            cfg = replace(reg_config, start_distance_mm=config.second_warp_start_mm, max_iterations=config.second_warp_iterations)
        if var == "G":
            cfg = replace(base, start_distance_mm=20.0, max_iterations=5)
        w, info = fit_warp(t, scan, cfg, (t.landmark_positions, lmA))
        res[var] = finish(t, w, scan, cfg)
        res[var + "_cpu"] = time.process_time() - c0
        res[var + "_it"] = info["iterations"]
    store["last"] = res  # the scan being fitted (one at a time)
    return out


scanfit._refine = patched
frame = ScanFrame("mm", "z")
model_dir = work / "model"
reference = json.loads((model_dir / "metrics.json").read_text())["registration"]["template"]["chosen"]["id"]
import trimesh
regs = {}
lm = {}
cpu = {}
for sid in test:
    c0 = time.process_time()
    r = scanfit.fit_scan(asset, data / "scans" / f"{sid}.ply", scanfit.FitConfig(**opts))
    cpu[sid] = time.process_time() - c0
    res = store["last"]
    fr = r.frame
    for k, v in res.items():
        if isinstance(v, np.ndarray):
            regs.setdefault(k, {})[sid] = fr.from_canonical(v)
            lm.setdefault(k, {})[sid] = fr.from_canonical(asset.landmarks_of(v))
        else:
            regs.setdefault(k, {})[sid] = v
    regs.setdefault("register", {})[sid] = np.asarray(trimesh.load(work / os.environ.get("REGDIR", "register/registrations") / f"{sid}.ply", process=False).vertices)
    lm.setdefault("register", {})[sid] = asset.landmarks_of(regs["register"][sid])
    print(sid, f"fit cpu {cpu[sid]:.2f}", {k: round(v, 2) for k, v in res.items() if not isinstance(v, np.ndarray)}, flush=True)

gts = {sid: bf.truth(data, sid, frame) for sid in test}
summary = {}
for k in regs:
    if not isinstance(next(iter(regs[k].values())), np.ndarray):
        continue
    ce = bf.correspondence(data, model_dir / "template.ply", reference, regs[k])
    le = np.concatenate([np.linalg.norm(lm[k][s] - gts[s]["landmarks"], axis=1) for s in test])
    allce = np.concatenate([ce[s] for s in test])
    per = {s: round(float(np.median(ce[s])), 2) for s in test}
    byname = {n: round(float(np.median([np.linalg.norm(lm[k][s][i] - gts[s]["landmarks"][i]) for s in test])), 2)
              for i, n in enumerate(names)}
    summary[k] = {"corr": bf.stats(allce), "lm": bf.stats(le), "per_scan": per, "lm_by_name": byname}
    print(f"{k:10s} corr median {np.median(allce):.2f} p95 {np.percentile(allce,95):.2f} | lm median {np.median(le):.2f} p95 {np.percentile(le,95):.2f} | {per}")
np.savez_compressed(work / f"regs_{os.environ.get('TAG','x')}.npz", **{f"{k}__{s}": v for k in regs for s, v in regs[k].items() if isinstance(v, np.ndarray)})
out = Path(sys.argv[3]) if len(sys.argv) > 3 else work / "exp.json"
out.write_text(json.dumps(summary, indent=1))
