#!/usr/bin/env python
"""Benchmark ``statbody fit`` out of sample against the dev set's ground truth (a benchmark: reads gt/).

    python scripts/bench_fit.py [--data ../shared/bodyscans/dev] [--work build/bench_fit] [--workers 2]
                                [--train 0-19] [--test 20-29] [--skip invariance scaling bad synth landmarks]
                                [--synth 6] [--synth-seeds 11 ...] [--fit-options JSON] [--json F]

1. A model is built from the training scans with their landmark files (``shapemodel.build``, into
   WORK/model; reused when it is there).
2. The test scans are copied alone (no landmark files) into WORK/bare and fitted (``statbody fit``'s API,
   ``shapemodel.autofit.fit_scans``) with that model; as the baseline the same scans are registered with
   their true landmark files (``statbody register`` with the model's template, ``--template``).
3. Against ``gt/`` (which ``fit`` never reads): every scan fitted and not flagged; heading and left/right
   swaps (the fitted body's left-right axis vs the truth's, the left landmarks nearer the true right ones);
   predicted landmarks vs the true landmark vertices (median, p95); correspondence error as
   ``scripts/eval_correspondence.py`` measures it (the template's points mapped onto the reference scan's
   truth), for the fit and for the baseline; scan -> registration mean; the measurements of
   ``formats.measure`` on the fit vs the same definitions on the ground-truth mesh with its landmark
   vertices: mean error and the 95 % confidence interval of the mean (t distribution) against the
   ISO 20685-1 maximum allowable errors, beside the baseline's (measured like the fit's: on the scan's
   surface) and a perfect registration's (the truth resampled at the asset's vertices, with the scan's
   surface and alone: what the asset's resolution costs); CPU seconds per scan (loading included, one core each).
4. ``invariance``: the test scans turned by random headings about the vertical, written in metres and y-up,
   fitted again: the landmarks mapped back must agree within 2 mm.
   ``scaling``: wall time of 2, 4 and 8 scans with 1 and 2 workers (fresh folders, no cache).
   ``bad``: a cube, a sphere, two bodies side by side and a body cut at the waist must be flagged.
   ``synth``: ``statbody synth scans`` made from the model (other seeds, larger posture changes, any heading,
   the simulator's occlusion holes) fitted and compared with their ground truth (landmarks per name,
   heading, measurements against the true surface).
   ``landmarks``: the test scans fitted with ``--use-landmarks`` (their true landmark files), and
   ``register`` run with the landmark files ``fit`` wrote (how much of the gap to register is the landmarks).
   ``--fit-options`` sets FitConfig options for every fit (to measure an option against the default).

Prints the results and the issue's targets met or missed; ``--json`` writes everything.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import formats  # noqa: E402
from formats.atomic import write_json  # noqa: E402
from formats import measure  # noqa: E402
from shapemodel.geometry import SurfaceQuery, points_on_faces  # noqa: E402
from shapemodel.io import ScanFrame, load_mesh, mesh_bytes  # noqa: E402
from formats.sections import DenseSurface, MeshSections  # noqa: E402

TARGETS = {"landmark_median_mm": 8.0, "landmark_p95_mm": 20.0, "scan_to_registration_mm": 1.0, "cpu_s": 5.0,
           "invariance_mm": 2.0}


def ids_from(spec: str, prefix: str = "dev") -> list[str]:
    lo, hi = (int(x) for x in spec.split("-"))
    return [f"{prefix}{i:03d}" for i in range(lo, hi + 1)]


def link_set(data: Path, ids: list[str], root: Path, landmarks: bool) -> Path:
    """A scan folder with copies of the scans (and links to their landmark files when asked)."""
    if root.exists():
        shutil.rmtree(root)
    (root / "scans").mkdir(parents=True)
    if landmarks:
        (root / "landmarks").mkdir()
    for sid in ids:
        shutil.copy(data / "scans" / f"{sid}.ply", root / "scans" / f"{sid}.ply")
        if landmarks:
            (root / "landmarks" / f"{sid}.pp").symlink_to((data / "landmarks" / f"{sid}.pp").resolve())
    return root


def truth(data: Path, sid: str, frame: ScanFrame) -> dict:
    """Ground truth of one scan: vertices (scan units), faces, landmark positions and canonical vertices."""
    with np.load(data / "gt" / f"{sid}.npz", allow_pickle=False) as z:
        v, f = z["vertices"].astype(np.float64), z["faces"].astype(np.int64)
        lm_v, names = z["landmark_vertex"].astype(np.int64), [str(n) for n in z["landmark_names"]]
    return {"vertices": v, "faces": f, "landmarks": v[lm_v], "names": names, "canonical": frame.to_canonical(v),
            "landmarks_canonical": frame.to_canonical(v[lm_v])}


def truth_measurements(gt: dict) -> dict:
    """``formats.measure.measurements`` of a ``truth`` in canonical metres, with its landmark vertices."""
    return measure.measurements(gt["canonical"], dict(zip(gt["names"], gt["landmarks_canonical"])), MeshSections(gt["faces"]))


def split_arguments(ap: argparse.ArgumentParser, work: str) -> None:
    """The experiment's options shared by the benchmark scripts: data folder, work folder (default
    build/WORK), training and test scan ranges, worker processes."""
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "bodyscans" / "dev")
    ap.add_argument("--work", type=Path, default=REPO / "build" / work)
    ap.add_argument("--train", default="0-19")
    ap.add_argument("--test", default="20-29")
    ap.add_argument("--workers", type=int, default=2)


def left_axis(points: np.ndarray, names: list[str]) -> np.ndarray:
    left = sum(points[names.index(f"{n}_l")] - points[names.index(f"{n}_r")] for n in ("acromion", "asis", "trochanterion"))
    return left[:2] / np.linalg.norm(left[:2])


def swaps(pred: np.ndarray, true: np.ndarray, names: list[str]) -> tuple[float, bool]:
    """Heading difference (deg) of the left-right axes (canonical), and whether left and right are swapped
    (most left landmarks nearer the true right ones than the true left ones)."""
    a, b = left_axis(pred, names), left_axis(true, names)
    angle = float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))
    pairs = [n[:-2] for n in names if n.endswith("_l") and n[:-2] + "_r" in names]
    nearer_other = sum(np.linalg.norm(pred[names.index(p + "_l")] - true[names.index(p + "_r")])
                       < np.linalg.norm(pred[names.index(p + "_l")] - true[names.index(p + "_l")]) for p in pairs)
    return angle, bool(nearer_other > len(pairs) / 2)


def ci95(errors: np.ndarray) -> tuple[float, float, float, float]:
    """Mean, sd and the 95 % confidence interval of the mean (t distribution) of ``errors``."""
    from scipy import stats

    e = np.asarray(errors, np.float64)
    e = e[np.isfinite(e)]
    n = len(e)
    mean, sd = float(e.mean()), float(e.std(ddof=1)) if n > 1 else 0.0
    half = float(stats.t.ppf(0.975, n - 1) * sd / np.sqrt(n)) if n > 1 else float("inf")
    return mean, sd, mean - half, mean + half


def correspondence(data: Path, template_ply: Path, reference: str, registrations: dict[str, np.ndarray]) -> dict:
    """{id: (k,) error (gt units)}: each registration vs the template's points on that scan's truth."""
    import trimesh

    template = np.asarray(trimesh.load(template_ply, process=False).vertices, np.float64)
    with np.load(data / "gt" / f"{reference}.npz", allow_pickle=False) as z:
        hits = SurfaceQuery(z["vertices"].astype(np.float64), z["faces"].astype(np.int64), threads=0).closest(template)
    out = {}
    for sid, reg in registrations.items():
        with np.load(data / "gt" / f"{sid}.npz", allow_pickle=False) as z:
            gv, gf = z["vertices"].astype(np.float64), z["faces"].astype(np.int64)
        out[sid] = np.linalg.norm(reg - points_on_faces(gv, gf, hits.face_ids, hits.barycentrics), axis=1)
    return out


def topology_floor(data: Path, template_ply: Path, reference: str, ids: list[str], frame: ScanFrame, asset,
                   surfaces: dict | None = None) -> dict:
    """{measurement: [error per scan]} of a perfect registration: each scan's truth resampled at the asset's
    vertices (the template's points on it), measured (on the scan's surface ``surfaces[id]`` when given, as
    ``fit`` measures), minus the truth measured: what the asset's resolution costs (lengths in mm, volume in L)."""
    import trimesh

    template = np.asarray(trimesh.load(template_ply, process=False).vertices, np.float64)
    with np.load(data / "gt" / f"{reference}.npz", allow_pickle=False) as z:
        hits = SurfaceQuery(z["vertices"].astype(np.float64), z["faces"].astype(np.int64), threads=0).closest(template)
    sections = MeshSections(asset.faces)
    out: dict[str, list[float]] = {}
    for sid in ids:
        gt = truth(data, sid, frame)
        resampled = points_on_faces(gt["canonical"], gt["faces"], hits.face_ids, hits.barycentrics)
        marks = dict(zip(gt["names"], gt["landmarks_canonical"]))
        full = truth_measurements(gt)
        coarse = measure.measurements(resampled, marks, sections, surfaces[sid] if surfaces else None)
        for name in measure.DEFINITIONS:
            out.setdefault(name, []).append((1.0 if measure.GROUPS[name] == "volume" else 1000.0) * (coarse[name] - full[name]))
    return out


def scan_surface(path: Path, frame: ScanFrame) -> DenseSurface:
    """A scan cleaned as ``fit`` cleans it, canonical (metres, +Z up): the surface ``fit`` measures girths on."""
    from shapemodel.io import clean_mesh

    v, f = load_mesh(path)
    v, f, _ = clean_mesh(v, f, 0.01, source=str(path))
    return DenseSurface(frame.to_canonical(v), f)


def error_table(errs: dict) -> dict:
    """{measurement: mean, sd, 95 % CI of the mean error, ISO 20685-1 allowance and whether the CI is within}."""
    out = {}
    for name, e in errs.items():
        group = measure.GROUPS[name]
        mean, sd, lo, hi = ci95(np.array(e))
        tol = measure.ISO_20685_MAX_ERROR_MM.get(group)
        unit = "L" if group == "volume" else "mm"
        out[name] = {"group": group, "unit": unit, "mean": round(mean, 2), "sd": round(sd, 2),
                     "ci95": [round(lo, 2), round(hi, 2)], "iso_max_mm": tol,
                     "ci_within_iso": bool(-tol <= lo and hi <= tol) if tol is not None else None}
    return out


def body_frame_offsets(pred: np.ndarray, true: np.ndarray, names: list[str]) -> np.ndarray:
    """(L, 3) predicted minus true landmarks (canonical metres, (L, 3) each) in mm in the true body's frame
    (``measure.heading_transform``): x outwards (to the body's left for ``_l`` and unpaired landmarks, to its
    right for ``_r``), y backwards, z up -- so a bias shared by both sides shows as one sign."""
    rot, _ = measure.heading_transform(dict(zip(names, true)))
    d = (pred - true) @ rot.T * 1000.0
    d[[n.endswith("_r") for n in names], 0] *= -1.0
    return d


def stats(e: np.ndarray) -> dict:
    return {"median": round(float(np.median(e)), 3), "p95": round(float(np.percentile(e, 95)), 3),
            "mean": round(float(np.mean(e)), 3)}


# ------------------------------------------------------------------ parts
def build_model(data: Path, ids: list[str], work: Path, workers: int, log) -> Path:
    from shapemodel.build import BuildConfig, build_model as build
    from statbody.jobs import make_mapper

    out = work / "model"
    if (out / "body.npz").is_file():
        if formats.load_asset(out / "body.npz").landmark_offsets is None:
            log(f"model: reusing {out}; it has no landmark_offsets (built without the landmark correction: fit "
                "makes none; remove it to build one that has)")
        else:
            log(f"model: reusing {out}")
        return out
    train = link_set(data, ids, work / "train", landmarks=True)
    t0 = time.perf_counter()
    build(train, out, BuildConfig(report=False, usd="none"), make_mapper(workers), progress=False)
    log(f"model: built from {len(ids)} scans in {time.perf_counter() - t0:.0f} s")
    return out


def fit_set(scans, out: Path, asset, workers: int, config=None):
    from shapemodel.autofit import fit_scans
    from shapemodel.scanfit import FitConfig
    from statbody.jobs import make_mapper

    if out.exists():
        shutil.rmtree(out)
    return fit_scans(scans, out, asset, config or FitConfig(), make_mapper(workers), progress=False)


def evaluate(data: Path, model_dir: Path, test: list[str], work: Path, workers: int, log, config=None) -> dict:
    import trimesh

    from shapemodel.batch import TemplateChoice, register_dir
    from shapemodel.registration import RegistrationConfig
    from statbody.jobs import make_mapper

    asset = formats.load_asset(model_dir / "body.npz")
    names = [str(n) for n in asset.landmark_names]
    manifest = json.loads((data / "manifest.json").read_text()) if (data / "manifest.json").is_file() else {}
    frame = ScanFrame(manifest.get("units", "mm"), manifest.get("up", "z"))
    bare = link_set(data, test, work / "bare", landmarks=False)
    t0 = time.perf_counter()
    run = fit_set(bare, work / "fit", asset, workers, config)
    fit_wall = time.perf_counter() - t0
    log(f"fit: {len(run.results)} fitted, {len(run.flagged)} flagged, {len(run.errors)} errors, {fit_wall:.0f} s")
    labelled = link_set(data, test, work / "labelled", landmarks=True)
    reg = register_dir(labelled, work / "register", RegistrationConfig(), make_mapper(workers),
                       template_choice=TemplateChoice(mesh=model_dir / "template.ply",
                                                      landmarks=model_dir / "template_landmarks.json"),
                       overwrite=True, progress=False)
    log(f"register (true landmarks): {len(reg.results)} registered")
    reference = json.loads((model_dir / "metrics.json").read_text())["registration"]["template"]["chosen"]["id"]

    sections_asset = MeshSections(asset.faces)
    surfaces: dict[str, DenseSurface] = {}
    per_scan, lm_err, meas_fit, meas_reg, headings, swapped, reg_lm_err, offsets = {}, [], {}, {}, [], [], [], []
    fitted = {s: r for s, r in run.results.items()}
    for sid in test:
        surface = surfaces[sid] = scan_surface(data / "scans" / f"{sid}.ply", frame)
        r = fitted.get(sid)
        if r is None:
            per_scan[sid] = {"error": run.errors.get(sid)}
            continue
        gt = truth(data, sid, frame)
        err = np.linalg.norm(r.landmarks - gt["landmarks"], axis=1)
        lm_err.append(err)
        offsets.append(body_frame_offsets(r.landmarks_canonical, gt["landmarks_canonical"], names))
        angle, lr = swaps(r.landmarks_canonical, gt["landmarks_canonical"], names)
        headings.append(angle)
        swapped.append(lr)
        true_m = truth_measurements(gt)
        rr = reg.results.get(sid)
        if rr is not None:
            reg_lm_err.append(np.linalg.norm(asset.landmarks_of(rr.vertices) - gt["landmarks"], axis=1))
        reg_m = measure.measurements(rr.vertices_canonical, dict(zip(names, asset.landmarks_of(rr.vertices_canonical))),
                                     sections_asset, surface) if rr is not None else None
        for name in measure.DEFINITIONS:
            k = 1.0 if measure.GROUPS[name] == "volume" else 1000.0  # litres, mm
            meas_fit.setdefault(name, []).append(k * (r.measurements[name] - true_m[name]))
            if reg_m is not None:
                meas_reg.setdefault(name, []).append(k * (reg_m[name] - true_m[name]))
        per_scan[sid] = {
            "quality": r.quality, "problems": r.problems, "heading_error_deg": round(angle, 2), "left_right_swapped": lr,
            "landmark_median_mm": round(float(np.median(err)), 2), "landmark_max_mm": round(float(err.max()), 2),
            "worst_landmark": names[int(np.argmax(err))],
            "scan_to_registration_mm": r.qa["registration"]["scan_to_registration_mm"]["mean"],
            "cpu_time_s": r.qa["cpu_time_s"],
            "measurement_error": {n: round(e[-1], 2) for n, e in meas_fit.items()},
            "landmark_error_mm": {n: round(float(x), 2) for n, x in zip(names, err)},
        }
    lm_all = np.concatenate(lm_err) if lm_err else np.zeros(0)
    by_landmark = {n: round(float(np.median([e[i] for e in lm_err])), 2) for i, n in enumerate(names)} if lm_err else {}

    fit_regs = {s: r.vertices for s, r in fitted.items()}
    reg_regs = {s: np.asarray(trimesh.load(work / "register" / "registrations" / f"{s}.ply", process=False).vertices)
                for s in reg.results}
    ce_fit = correspondence(data, model_dir / "template.ply", reference, fit_regs)
    ce_reg = correspondence(data, model_dir / "template.ply", reference, reg_regs)
    common = sorted(set(ce_fit) & set(ce_reg))
    for sid in common:
        per_scan[sid]["correspondence_median_mm"] = round(float(np.median(ce_fit[sid])), 2)
        per_scan[sid]["register_correspondence_median_mm"] = round(float(np.median(ce_reg[sid])), 2)

    cpu = [r.qa["cpu_time_s"] for r in fitted.values()]
    return {
        "model": str(model_dir), "reference": reference, "test_scans": test,
        "fitted": len(fitted), "flagged": run.flagged, "errors": run.errors,
        "heading_error_deg_max": round(max(headings), 2) if headings else None,
        "heading_swaps": int(sum(h > 90 for h in headings)), "left_right_swaps": int(sum(swapped)),
        "landmarks_mm": stats(lm_all) if len(lm_all) else None, "landmark_median_by_name_mm": by_landmark,
        "landmark_mean_offset_body_frame_mm": {  # outwards, backwards, up (body_frame_offsets)
            n: [round(float(x), 2) for x in np.mean([o[i] for o in offsets], axis=0)] for i, n in enumerate(names)}
        if offsets else None,
        "register_landmarks_mm": stats(np.concatenate(reg_lm_err)) if reg_lm_err else None,
        "correspondence_fit_mm": stats(np.concatenate([ce_fit[s] for s in common])),
        "correspondence_register_mm": stats(np.concatenate([ce_reg[s] for s in common])),
        "scan_to_registration_mean_mm": round(float(np.mean([p["scan_to_registration_mm"] for p in per_scan.values()
                                                             if "scan_to_registration_mm" in p])), 4),
        "register_scan_to_registration_mean_mm": round(float(np.mean(
            [r.qa["scan_to_registration_mm"]["mean"] for r in reg.results.values()])), 4),
        "measurements_fit_minus_truth": error_table(meas_fit),
        "measurements_register_minus_truth": error_table(meas_reg),
        "measurements_perfect_registration_minus_truth": error_table(topology_floor(
            data, model_dir / "template.ply", reference, test, frame, asset, surfaces)),
        "measurements_perfect_registration_alone_minus_truth": error_table(topology_floor(
            data, model_dir / "template.ply", reference, test, frame, asset)),
        "cpu_time_per_scan_s": {"median": round(float(np.median(cpu)), 3), "max": round(float(np.max(cpu)), 3)},
        "fit_wall_time_s": round(fit_wall, 1), "workers": workers,
        "per_scan": per_scan,
    }


def landmark_parts(data: Path, model_dir: Path, test: list[str], work: Path, workers: int, options=None) -> dict:
    """``--use-landmarks`` fits of the labelled test scans, and ``register`` with the fit's landmark files."""
    import trimesh

    from shapemodel.batch import TemplateChoice, register_dir
    from shapemodel.registration import RegistrationConfig
    from shapemodel.scanfit import FitConfig
    from statbody.jobs import make_mapper

    asset = formats.load_asset(model_dir / "body.npz")
    run = fit_set(work / "labelled", work / "fit_with_landmarks", asset, workers, FitConfig(**{**(options or {}), "use_landmarks": True}))
    errs = [np.linalg.norm(r.landmarks - truth(data, sid, ScanFrame("mm", "z"))["landmarks"], axis=1)
            for sid, r in run.results.items()]
    mixed = work / "fitted_landmarks"
    if mixed.exists():
        shutil.rmtree(mixed)
    (mixed / "scans").mkdir(parents=True)
    for sid in test:
        (mixed / "scans" / f"{sid}.ply").symlink_to((data / "scans" / f"{sid}.ply").resolve())
    (mixed / "landmarks").symlink_to((work / "fit" / "landmarks").resolve())
    reg = register_dir(mixed, work / "register_fitted_landmarks", RegistrationConfig(), make_mapper(workers),
                       template_choice=TemplateChoice(mesh=model_dir / "template.ply",
                                                      landmarks=model_dir / "template_landmarks.json"),
                       overwrite=True, progress=False)
    reference = json.loads((model_dir / "metrics.json").read_text())["registration"]["template"]["chosen"]["id"]
    regs = {s: np.asarray(trimesh.load(work / "register_fitted_landmarks" / "registrations" / f"{s}.ply",
                                       process=False).vertices) for s in reg.results}
    ce = correspondence(data, model_dir / "template.ply", reference, regs)
    return {"use_landmarks": {"fitted": len(run.results), "flagged": run.flagged,
                              "landmarks_mm": stats(np.concatenate(errs))},
            "register_with_fitted_landmarks": {"registered": len(reg.results),
                                               "correspondence_mm": stats(np.concatenate(list(ce.values())))}}


def write_scan(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(mesh_bytes(vertices, faces))


def invariance(data: Path, model_dir: Path, test: list[str], work: Path, workers: int, fit_dir: Path, seed: int = 7,
               config=None) -> dict:
    """Fit the test scans turned by random headings, in metres and y-up; landmarks back in the original frame."""
    asset = formats.load_asset(model_dir / "body.npz")
    original = json.loads((fit_dir / "metrics.json").read_text())["scans"]
    rng = np.random.default_rng(seed)
    src = ScanFrame("mm", "z")
    dst = ScanFrame("m", "y")
    root = work / "turned" / "scans"
    if root.parent.exists():
        shutil.rmtree(root.parent)
    turns = {}
    for sid in test:
        v, f = load_mesh(data / "scans" / f"{sid}.ply")
        angle = float(rng.uniform(0, 2 * np.pi))
        c, s = np.cos(angle), np.sin(angle)
        rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        write_scan(root / f"{sid}.ply", dst.from_canonical(src.to_canonical(v) @ rz.T), f)
        turns[sid] = rz
    run = fit_set(root, work / "turned_fit", asset, workers, config)
    diffs, per, beyond = [], {}, []
    names = [str(n) for n in asset.landmark_names]
    for sid, r in run.results.items():
        back = src.from_canonical(dst.to_canonical(r.landmarks) @ turns[sid])  # -> original scan frame (mm)
        ref = np.loadtxt(fit_dir / "landmarks" / f"{sid}.csv", delimiter=",", skiprows=1, usecols=(1, 2, 3))
        d = np.linalg.norm(back - ref, axis=1)
        diffs.append(d)
        beyond += [f"{sid} {names[k]} {d[k]:.2f} mm" for k in np.flatnonzero(d > TARGETS["invariance_mm"])]
        per[sid] = {"heading_turned_deg": round(float(np.degrees(np.arctan2(turns[sid][1, 0], turns[sid][0, 0]))), 1),
                    "detected": f"{r.frame.units}, {r.frame.up}-up", "max_mm": round(float(d.max()), 3),
                    "median_mm": round(float(np.median(d)), 3), "quality": r.quality,
                    "quality_original": original.get(sid, {}).get("quality")}
    d = np.concatenate(diffs) if diffs else np.array([np.inf])
    return {"scans": len(run.results), "errors": run.errors, "max_mm": round(float(d.max()), 3),
            "p95_mm": round(float(np.percentile(d, 95)), 3), "median_mm": round(float(np.median(d)), 3), "landmarks": int(d.size),
            "beyond_target": beyond, "per_scan": per}


def scaling(data: Path, model_dir: Path, test: list[str], work: Path, sizes=(2, 4, 8), workers=(1, 2), config=None) -> dict:
    """Wall time of fitting n scans with w workers (fresh output folders, nothing cached)."""
    asset = formats.load_asset(model_dir / "body.npz")
    pool = (test * ((max(sizes) + len(test) - 1) // len(test)))[: max(sizes)]
    rows = []
    for n in sizes:
        scans = {f"s{i:02d}": data / "scans" / f"{sid}.ply" for i, sid in enumerate(pool[:n])}
        for w in workers:
            t0 = time.perf_counter()
            fit_set(scans, work / f"scale_{n}_{w}", asset, w, config)
            rows.append({"scans": n, "workers": w, "wall_s": round(time.perf_counter() - t0, 2)})
    base = {w: next(r["wall_s"] for r in rows if r["workers"] == w and r["scans"] == sizes[0]) for w in workers}
    for r in rows:
        r["growth"] = round(r["wall_s"] / base[r["workers"]], 3)
        r["linear_growth"] = r["scans"] / sizes[0]
    return {"rows": rows, "note": "wall time includes starting the worker processes (a few seconds each, spawn)"}


def bad_inputs(model_dir: Path, data: Path, work: Path, sid: str, config=None) -> dict:
    """A cube, a sphere, two bodies side by side and a body cut at the waist: each must be flagged."""
    import trimesh

    v, f = load_mesh(data / "scans" / f"{sid}.ply")
    root = work / "bad"
    if root.exists():
        shutil.rmtree(root)
    cube = trimesh.creation.box(extents=(600, 600, 600)).subdivide().subdivide().subdivide()
    sphere = trimesh.creation.icosphere(subdivisions=6, radius=850.0)
    two = (np.vstack([v, v + [700.0, 0, 0]]), np.vstack([f, f + len(v)]))
    keep = v[:, 2] > 0.55 * np.ptp(v[:, 2]) + v[:, 2].min()
    kept_faces = f[keep[f].all(axis=1)]
    used = np.unique(kept_faces)
    remap = -np.ones(len(v), np.int64)
    remap[used] = np.arange(len(used))
    upper = (v[used], remap[kept_faces])
    for name, (vv, ff) in {"cube": (cube.vertices, cube.faces), "sphere": (sphere.vertices, sphere.faces),
                           "two_people": two, "upper_half": upper}.items():
        write_scan(root / f"{name}.ply", np.asarray(vv), np.asarray(ff))
    run = fit_set(root, work / "bad_fit", formats.load_asset(model_dir / "body.npz"), 1, config)
    out = {}
    for name in ("cube", "sphere", "two_people", "upper_half"):
        r = run.results.get(name)
        out[name] = {"error": run.errors[name]} if r is None else {"quality": r.quality, "problems": r.problems}
    return out


def synthetic(model_dir: Path, work: Path, n: int, workers: int, seeds=(11,), posture_deg: float = 10.0,
              config=None) -> dict:
    """``statbody synth scans`` from the model (other seeds, larger posture changes, any heading, the
    simulator's occlusion holes), fitted and compared with their truth: landmarks (per name), heading, and
    the measurements against the same definitions on the true surface (the noiseless body refined as the
    simulator refines it, ``synthetic_scans.butterfly``) with the true landmarks."""
    from shapemodel.synthetic_scans import ScanSimConfig, butterfly, simulate_scans
    from statbody.jobs import make_mapper

    asset = formats.load_asset(model_dir / "body.npz")
    names = [str(x) for x in asset.landmark_names]
    scans, gts = {}, {}
    for seed in seeds:
        root = work / f"synth_{seed}"
        if root.exists():
            shutil.rmtree(root)
        simulate_scans(asset, root, ScanSimConfig(n=n, seed=seed, posture_deg=posture_deg, yaw_deg=180.0),
                       mapper=make_mapper(workers), progress=False)
        for p in sorted((root / "scans").glob("*.ply")):
            scans[f"s{seed}_{p.stem}"] = p  # the scan alone: fit_set reads no landmark file for a dict of paths
            gts[f"s{seed}_{p.stem}"] = root / "gt" / f"{p.stem}.npz"
    run = fit_set(scans, work / "synth_fit", asset, workers, config)
    frame = ScanFrame("mm", "z")
    errs, headings, swapped, meas, floor = [], [], [], {}, {}
    for sid, r in run.results.items():
        with np.load(gts[sid], allow_pickle=False) as z:
            true_lm = z["landmarks"].astype(np.float64)
            true_v, true_f = frame.to_canonical(z["vertices"].astype(np.float64)), z["faces"].astype(np.int64)
            dense_v, dense_f = butterfly(true_v, true_f)
        errs.append(np.linalg.norm(r.landmarks - true_lm, axis=1))
        angle, lr = swaps(frame.to_canonical(r.landmarks), frame.to_canonical(true_lm), names)
        headings.append(angle)
        swapped.append(lr)
        true_m = measure.measurements(dense_v, dict(zip(names, frame.to_canonical(true_lm))), MeshSections(dense_f))
        sv, sf = load_mesh(scans[sid])  # the truth itself measured on the simulated scan, as fit measures
        on_scan = measure.measurements(true_v, dict(zip(names, frame.to_canonical(true_lm))), MeshSections(true_f),
                                       DenseSurface(frame.to_canonical(sv), sf))
        for name in measure.DEFINITIONS:
            k = 1.0 if measure.GROUPS[name] == "volume" else 1000.0
            meas.setdefault(name, []).append(k * (r.measurements[name] - true_m[name]))
            floor.setdefault(name, []).append(k * (on_scan[name] - true_m[name]))
    e = np.concatenate(errs)
    return {"scans": len(scans), "seeds": list(seeds), "posture_deg": posture_deg, "yaw_deg": 180.0,
            "fitted": len(run.results), "flagged": run.flagged, "errors": run.errors, "landmarks_mm": stats(e),
            "landmark_median_by_name_mm": {n: round(float(np.median([x[i] for x in errs])), 2) for i, n in enumerate(names)},
            "measurements_fit_minus_truth": error_table(meas),
            "measurements_truth_on_scan_minus_truth": error_table(floor),
            "heading_swaps": int(sum(h > 90 for h in headings)), "left_right_swaps": int(sum(swapped)),
            "heading_error_deg_max": round(max(headings), 2)}


# ------------------------------------------------------------------ report
def targets(res: dict) -> dict:
    e = res["eval"]
    t = {
        "every scan fits (none flagged)": e["fitted"] == len(e["test_scans"]) and not e["flagged"],
        "no heading or left/right swap": e["heading_swaps"] == 0 and e["left_right_swaps"] == 0,
        "landmark median <= 8 mm": e["landmarks_mm"]["median"] <= TARGETS["landmark_median_mm"],
        "landmark p95 <= 20 mm": e["landmarks_mm"]["p95"] <= TARGETS["landmark_p95_mm"],
        "correspondence median no worse than register": e["correspondence_fit_mm"]["median"] <= e["correspondence_register_mm"]["median"],
        "correspondence p95 no worse than register": e["correspondence_fit_mm"]["p95"] <= e["correspondence_register_mm"]["p95"],
        "scan -> registration mean <= 1 mm": e["scan_to_registration_mean_mm"] <= TARGETS["scan_to_registration_mm"],
        "CPU <= 5 s per scan (max)": e["cpu_time_per_scan_s"]["max"] <= TARGETS["cpu_s"],
    }
    for name, m in e["measurements_fit_minus_truth"].items():
        if m["iso_max_mm"] is not None and name in ("stature", "biacromial_breadth", "arm_length", "trochanterion_height",
                                                    "chest_girth", "waist_girth", "hip_girth"):
            t[f"{name}: 95% CI of the mean error within +-{m['iso_max_mm']:g} mm"] = m["ci_within_iso"]
    if "invariance" in res:
        t["random heading + metres + y-up: landmarks within 2 mm"] = res["invariance"]["max_mm"] <= TARGETS["invariance_mm"]
    if "bad" in res:
        t["cube, sphere, two people, upper half: all flagged"] = all(v.get("quality") == "flagged" or "error" in v
                                                                      for v in res["bad"].values())
    return {k: bool(v) for k, v in t.items()}


def print_report(res: dict) -> None:
    e = res["eval"]
    print(f"\nout-of-sample fit: model from {res['train'][0]}..{res['train'][-1]}, test {e['test_scans'][0]}..{e['test_scans'][-1]}")
    print(f"fitted {e['fitted']}/{len(e['test_scans'])}, flagged {len(e['flagged'])} {list(e['flagged'])}, errors {len(e['errors'])}")
    print(f"heading error max {e['heading_error_deg_max']} deg; heading swaps {e['heading_swaps']}, left/right swaps {e['left_right_swaps']}")
    print(f"landmarks vs true landmark vertices: median {e['landmarks_mm']['median']} mm, p95 {e['landmarks_mm']['p95']} mm"
          f" (register with the true landmark files: {e['register_landmarks_mm']['median']} / {e['register_landmarks_mm']['p95']} mm)")
    print(f"correspondence error: fit median {e['correspondence_fit_mm']['median']} / p95 {e['correspondence_fit_mm']['p95']} mm;"
          f" register (true landmarks) median {e['correspondence_register_mm']['median']} / p95 {e['correspondence_register_mm']['p95']} mm")
    print(f"scan -> registration mean {e['scan_to_registration_mean_mm']} mm (register {e['register_scan_to_registration_mean_mm']} mm)")
    off = e.get("landmark_mean_offset_body_frame_mm") or {}
    big = {n: o for n, o in off.items() if max(map(abs, o)) >= 3.0}
    print("landmark mean offsets >= 3 mm (outwards, backwards, up): "
          + (", ".join(f"{n} ({o[0]:+.1f}, {o[1]:+.1f}, {o[2]:+.1f})" for n, o in big.items()) or "none"))
    print(f"CPU per scan: median {e['cpu_time_per_scan_s']['median']} s, max {e['cpu_time_per_scan_s']['max']} s "
          f"({e['workers']} workers, wall {e['fit_wall_time_s']} s)")
    print("\nmeasurement error (fit - truth, 10 scans): mean, sd, 95% CI of the mean | ISO max | register - truth"
          " | perfect registration in the asset topology - truth: measured as fit measures (scan surface), alone")
    for name, m in e["measurements_fit_minus_truth"].items():
        r = e["measurements_register_minus_truth"].get(name, {})
        f = e["measurements_perfect_registration_minus_truth"][name]
        a = e["measurements_perfect_registration_alone_minus_truth"][name]
        iso = f"+-{m['iso_max_mm']:g}" if m["iso_max_mm"] is not None else "  - "
        ok = {True: "ok", False: "MISS", None: ""}[m["ci_within_iso"]]
        print(f"  {name:22s} {m['mean']:7.2f} {m['sd']:6.2f} [{m['ci95'][0]:7.2f}, {m['ci95'][1]:7.2f}] {m['unit']:2s} {iso:>5s} {ok:4s}"
              f" | {r.get('mean', float('nan')):7.2f} [{r.get('ci95', [np.nan, np.nan])[0]:7.2f}, {r.get('ci95', [np.nan, np.nan])[1]:7.2f}]"
              f" | {f['mean']:7.2f} [{f['ci95'][0]:7.2f}, {f['ci95'][1]:7.2f}] | {a['mean']:7.2f} [{a['ci95'][0]:7.2f}, {a['ci95'][1]:7.2f}]")
    if "invariance" in res:
        i = res["invariance"]
        print(f"\ninvariance (random heading, metres, y-up): landmarks max {i['max_mm']} mm, p95 {i['p95_mm']} mm;"
              f" {len(i['beyond_target'])} of {i['landmarks']} beyond {TARGETS['invariance_mm']} mm: {', '.join(i['beyond_target'])}")
    if "scaling" in res:
        print("\nscaling (wall s):", ", ".join(f"{r['scans']} scans/{r['workers']} w {r['wall_s']} (x{r['growth']})" for r in res["scaling"]["rows"]))
    if "bad" in res:
        print("\nbad input:")
        for name, v in res["bad"].items():
            print(f"  {name}: {v.get('quality', 'error')}: {'; '.join(v.get('problems', [])) or v.get('error')}")
    if "synth" in res:
        s = res["synth"]
        print(f"\nsynthetic scans (seeds {s['seeds']}, posture +-{s['posture_deg']} deg, any heading): fitted {s['fitted']}/{s['scans']},"
              f" flagged {len(s['flagged'])}, landmarks median {s['landmarks_mm']['median']} / p95 {s['landmarks_mm']['p95']} mm,"
              f" heading swaps {s['heading_swaps']}, left/right swaps {s['left_right_swaps']}")
        print("  measurement error: fit - truth, mean, sd, 95% CI | the truth measured on the simulated scan - truth")
        for name, m in s["measurements_fit_minus_truth"].items():
            f = s["measurements_truth_on_scan_minus_truth"][name]
            print(f"  {name:22s} {m['mean']:7.2f} {m['sd']:6.2f} [{m['ci95'][0]:7.2f}, {m['ci95'][1]:7.2f}] {m['unit']:2s}"
                  f" | {f['mean']:7.2f} [{f['ci95'][0]:7.2f}, {f['ci95'][1]:7.2f}]")
    if "landmarks" in res:
        u, g = res["landmarks"]["use_landmarks"], res["landmarks"]["register_with_fitted_landmarks"]
        print(f"\n--use-landmarks (true landmark files): landmarks median {u['landmarks_mm']['median']} / p95 "
              f"{u['landmarks_mm']['p95']} mm, flagged {len(u['flagged'])}")
        print(f"register with the landmark files fit wrote: correspondence median {g['correspondence_mm']['median']}"
              f" / p95 {g['correspondence_mm']['p95']} mm")
    print("\ntargets:")
    for k, v in res["targets"].items():
        print(f"  [{'x' if v else ' '}] {k}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    split_arguments(ap, "bench_fit")
    ap.add_argument("--skip", nargs="*", default=[], choices=["invariance", "scaling", "bad", "synth", "landmarks"])
    ap.add_argument("--synth", type=int, default=6, help="synthetic scans per seed for the synth part")
    ap.add_argument("--synth-seeds", type=int, nargs="+", default=[11], help="simulator seeds of the synth part")
    ap.add_argument("--fit-options", type=json.loads, default={},
                    help='FitConfig options for every fit of the benchmark, as JSON (e.g. \'{"extremal_radius_mm": 0}\')')
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args(argv)
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    args.work.mkdir(parents=True, exist_ok=True)
    train, test = ids_from(args.train), ids_from(args.test)
    from shapemodel.scanfit import FitConfig

    config = FitConfig(**args.fit_options)
    model_dir = build_model(args.data, train, args.work, args.workers, log)
    res = {"train": train, "eval": evaluate(args.data, model_dir, test, args.work, args.workers, log, config)}
    if "invariance" not in args.skip:
        log("invariance ...")
        res["invariance"] = invariance(args.data, model_dir, test, args.work, args.workers, args.work / "fit", config=config)
    if "bad" not in args.skip:
        log("bad input ...")
        res["bad"] = bad_inputs(model_dir, args.data, args.work, test[0], config)
    if "synth" not in args.skip:
        log("synthetic scans ...")
        res["synth"] = synthetic(model_dir, args.work, args.synth, args.workers, args.synth_seeds, config=config)
    if "landmarks" not in args.skip:
        log("landmark files ...")
        res["landmarks"] = landmark_parts(args.data, model_dir, test, args.work, args.workers, args.fit_options)
    if "scaling" not in args.skip:
        log("scaling ...")
        res["scaling"] = scaling(args.data, model_dir, test, args.work, config=config)
    res["targets"] = targets(res)
    print_report(res)
    if args.json:
        write_json(args.json, res, overwrite=True)
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
