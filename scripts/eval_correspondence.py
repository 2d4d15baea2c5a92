#!/usr/bin/env python
"""Correspondence error of a registration run against the dev set's ground truth (a benchmark: reads gt/).

Correspondence error = distance between a registered vertex and the true position of the same body
point on that subject. The template's vertices are mapped onto the reference scan's ground-truth surface
(closest point -> barycentric coordinates in the shared ground-truth topology); for every other scan the
registered vertex is compared with the same barycentric point on that scan's ground truth. In a group-wise
run (``--passes 2``+, every scan's final registration started from a shape prior, not from the template)
the reference scan's own registration takes the template's place in that mapping.

    python scripts/eval_correspondence.py ../shared/bodyscans/dev --out /tmp/reg-dev --workers 2

registers the set into ``--out`` first when it holds no finished run (or with ``--register``; a finished
run is resumed from its cache), then prints and writes ``<out>/correspondence.json``: median / p95 / mean
correspondence error over all vertices of all non-reference scans, per-scan medians, surface distances,
flipped triangles and per-scan times from ``metrics.json``, and the issue's targets met or not.

``--diagnose`` adds where the error is (``diagnosis`` in the JSON): its component along the true surface
normal vs tangential (sliding on the surface), medians by height band, the triangle distortion of the
registration and of the truth relative to the template, and -- from the ground truth alone -- how far the
true thigh points move along the thigh between the knee and trochanter landmarks from scan to scan, which
no surface-based registration can observe on a smooth thigh.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import trimesh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from formats.atomic import write_json  # noqa: E402
from shapemodel.geometry import SurfaceQuery, points_on_faces  # noqa: E402
from shapemodel.tps import fit_tps  # noqa: E402

TARGETS = {"median_mm": 4.0, "p95_mm": 12.0, "mean_scan_to_registration_mm": 1.0, "flipped_triangles": 0,
           "median_time_per_scan_s": 3.0}


def load_gt(data: Path, sid: str) -> tuple[np.ndarray, np.ndarray]:
    with np.load(data / "gt" / f"{sid}.npz", allow_pickle=False) as z:
        return z["vertices"].astype(np.float64), z["faces"].astype(np.int64)


def read_ply(path: Path) -> np.ndarray:
    return np.asarray(trimesh.load(path, process=False).vertices, dtype=np.float64)


def correspondence_errors(data: Path, out: Path, reference: str, ids: list[str], bound: bool = False,
                          from_registration: bool = False
                          ) -> dict[str, np.ndarray] | tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """{scan id: (k,) error in the ground truth's units (mm)} for every registered scan in ``ids``.

    ``from_registration``: the body points are defined by the reference scan's own registration instead of
    the template (for runs whose final pass did not start from the template itself).

    With ``bound``, also the error of an *oracle* warp: a thin-plate spline through the exact (noise-free)
    ground-truth landmark positions, reference -> scan, applied to the template. It shows how much of the
    error no landmark-driven smooth warp can avoid on this data.
    """
    template = read_ply(out / "template.ply")  # the reference scan's frame and units = its gt frame
    ref_v, gt_faces = load_gt(data, reference)
    with np.load(data / "gt" / f"{reference}.npz", allow_pickle=False) as z:
        lm_vertex = z["landmark_vertex"].astype(np.int64)
    source = read_ply(out / "registrations" / f"{reference}.ply") if from_registration else template
    hits = SurfaceQuery(ref_v, gt_faces, threads=0).closest(source)
    errors, oracle = {}, {}
    for sid in ids:
        gv, _ = load_gt(data, sid)
        truth = points_on_faces(gv, gt_faces, hits.face_ids, hits.barycentrics)
        errors[sid] = np.linalg.norm(read_ply(out / "registrations" / f"{sid}.ply") - truth, axis=1)
        if bound:
            warp = fit_tps(ref_v[lm_vertex] / 1000.0, gv[lm_vertex] / 1000.0)  # metres, as the pipeline
            oracle[sid] = np.linalg.norm(warp(template / 1000.0) * 1000.0 - truth, axis=1)
    return (errors, oracle) if bound else errors


BANDS = ((0.0, 0.1, "feet, ankles"), (0.1, 0.25, "shins"), (0.25, 0.4, "knees, lower thighs"),
         (0.4, 0.5, "upper thighs, crotch"), (0.5, 0.6, "hips, hands"), (0.6, 0.7, "waist, forearms"),
         (0.7, 0.8, "chest, elbows"), (0.8, 0.9, "shoulders, neck"), (0.9, 1.01, "head"))


def diagnose(data: Path, out: Path, reference: str, ids: list[str]) -> dict:
    """Where the correspondence error is (see the module docstring); lengths in mm."""
    mesh = trimesh.load(out / "template.ply", process=False)
    template, faces = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)
    ref_v, gt_faces = load_gt(data, reference)
    with np.load(data / "gt" / f"{reference}.npz", allow_pickle=False) as z:
        lm_vertex, lm_names = z["landmark_vertex"].astype(np.int64), [str(n) for n in z["landmark_names"]]
    hits = SurfaceQuery(ref_v, gt_faces, threads=0).closest(template)
    h = (template[:, 2] - template[:, 2].min()) / np.ptp(template[:, 2])
    edges = np.unique(np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)

    def edge_log_ratio(v):
        return np.log(np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
                      / np.linalg.norm(template[edges[:, 0]] - template[edges[:, 1]], axis=1))

    normal_part, tangential, err_all, dist_reg, dist_truth = [], [], [], [], []
    for sid in ids:
        gv, _ = load_gt(data, sid)
        truth = points_on_faces(gv, gt_faces, hits.face_ids, hits.barycentrics)
        d = read_ply(out / "registrations" / f"{sid}.ply") - truth
        n = trimesh.Trimesh(truth, faces, process=False).vertex_normals
        along = np.einsum("ij,ij->i", d, n)
        normal_part.append(np.abs(along))
        tangential.append(np.linalg.norm(d - along[:, None] * n, axis=1))
        err_all.append(np.linalg.norm(d, axis=1))
        dist_reg.append(edge_log_ratio(truth + d).std())
        dist_truth.append(edge_log_ratio(truth).std())
    err = np.stack(err_all)
    bands = {f"{lo:.2f}-{min(hi, 1):.2f} {name}": round(float(np.median(err[:, (h >= lo) & (h < hi)])), 2)
             for lo, hi, name in BANDS}
    # ground truth only: where the reference's mid-thigh points lie between knee and trochanter, per scan
    knee, troch = (lm_vertex[lm_names.index(n)] for n in ("tibiale_laterale_l", "trochanterion_l"))
    thigh = (ref_v[:, 2] > ref_v[knee, 2] + 0.3 * (ref_v[troch, 2] - ref_v[knee, 2])) & \
            (ref_v[:, 2] < ref_v[knee, 2] + 0.4 * (ref_v[troch, 2] - ref_v[knee, 2])) & (ref_v[:, 0] > ref_v[knee, 0] - 60)
    position = {}
    for sid in [reference, *ids]:
        gv, _ = load_gt(data, sid)
        position[sid] = float(np.median((gv[thigh, 2] - gv[knee, 2]) / (gv[troch, 2] - gv[knee, 2])))
    pos = np.array([position[s] for s in ids])
    return {
        "normal_component_median_mm": round(float(np.median(np.concatenate(normal_part))), 3),
        "tangential_component_median_mm": round(float(np.median(np.concatenate(tangential))), 3),
        "median_by_height_band_mm": bands,
        "edge_length_log_ratio_std_vs_template": {"registration": round(float(np.mean(dist_reg)), 4),
                                                  "truth": round(float(np.mean(dist_truth)), 4)},
        "truth_mid_thigh_position_between_knee_and_trochanter": {
            "reference": round(position[reference], 3), "others_min": round(float(pos.min()), 3),
            "others_max": round(float(pos.max()), 3),
            "spread_mm_for_a_400mm_thigh": round(float(np.ptp(pos) * 400.0), 1),
            "note": "ground truth only: the same body points sit at different heights along the smooth thigh "
                    "from scan to scan; a tangential shift the scan surface does not show"},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", type=Path, help="dataset folder with scans/, landmarks/ and gt/")
    ap.add_argument("--out", type=Path, required=True, help="registration output folder")
    ap.add_argument("--register", action="store_true", help="(re)run the registration into --out first (resumes)")
    ap.add_argument("--workers", type=int, default=None, help="worker processes for the registration")
    ap.add_argument("--reference", help="reference scan id for the registration (default: automatic)")
    ap.add_argument("--passes", type=int, default=1, help="registration passes (RegistrationConfig.passes)")
    ap.add_argument("--diagnose", action="store_true", help="also report where the error is (slow-ish: ~1 s per scan)")
    args = ap.parse_args(argv)

    if args.register or not (args.out / "metrics.json").is_file():
        from shapemodel.batch import TemplateChoice, register_dir
        from shapemodel.registration import RegistrationConfig
        from statbody.jobs import make_mapper

        register_dir(args.data, args.out, RegistrationConfig(passes=args.passes), make_mapper(args.workers),
                     template_choice=TemplateChoice(args.reference), log=lambda m: print(m, file=sys.stderr))
    metrics = json.loads((args.out / "metrics.json").read_text())
    reference = metrics["template"]["chosen"]["id"]
    registered = sorted(s for s, e in metrics["scans"].items() if e.get("registration"))
    others = [s for s in registered if s != reference]
    passes = metrics["config"].get("passes", 1)
    group_wise = metrics["summary"].get("shape_prior") is not None
    errors, oracle = correspondence_errors(args.data, args.out, reference, registered, bound=True,
                                           from_registration=group_wise)
    all_err = np.concatenate([errors[s] for s in others])
    all_oracle = np.concatenate([oracle[s] for s in others])
    gender = {}
    if (args.data / "manifest.json").is_file():
        gender = {s["id"]: s.get("gender") for s in json.loads((args.data / "manifest.json").read_text())["subjects"]}
    same = [s for s in others if gender.get(s) is not None and gender.get(s) == gender.get(reference)]
    cross = [s for s in others if gender.get(s) is not None and gender.get(s) != gender.get(reference)]

    def stats(ids, table=errors):
        if not ids:
            return None
        e = np.concatenate([table[s] for s in ids])
        return {"scans": len(ids), "median": round(float(np.median(e)), 3), "p95": round(float(np.percentile(e, 95)), 3)}
    qa = {s: metrics["scans"][s]["qa"] for s in registered}
    s2r = [qa[s]["scan_to_registration_mm"]["mean"] for s in registered]
    r2s = [qa[s]["registration_to_scan_mm"]["mean"] for s in registered]
    times = [qa[s]["time_s"] for s in registered]
    cpu_times = [qa[s].get("cpu_time_all_passes_s", qa[s]["cpu_time_s"]) for s in registered]
    result = {
        "reference": reference,
        "scans_evaluated": len(others),
        "vertices_per_scan": int(len(all_err) // max(len(others), 1)),
        "correspondence_error_mm": {
            "median": round(float(np.median(all_err)), 3), "p95": round(float(np.percentile(all_err, 95)), 3),
            "mean": round(float(all_err.mean()), 3), "max": round(float(all_err.max()), 3),
        },
        "reference_self_error_median_mm": round(float(np.median(errors[reference])), 3) if reference in errors else None,
        "same_sex_as_reference_mm": stats(same), "other_sex_than_reference_mm": stats(cross),
        "oracle_exact_landmark_tps_mm": {
            "median": round(float(np.median(all_oracle)), 3), "p95": round(float(np.percentile(all_oracle, 95)), 3),
            "note": "thin-plate spline through the exact ground-truth landmarks (no noise), no refinement: "
                    "the error a landmark-driven smooth warp cannot avoid",
            "same_sex": stats(same, oracle), "other_sex": stats(cross, oracle)},
        "per_scan_median_mm": {s: round(float(np.median(errors[s])), 3) for s in others},
        "per_scan_p95_mm": {s: round(float(np.percentile(errors[s], 95)), 3) for s in others},
        "mean_scan_to_registration_mm": round(float(np.mean(s2r)), 4),
        "max_scan_to_registration_mean_mm": round(float(np.max(s2r)), 4),
        "mean_registration_to_scan_mm": round(float(np.mean(r2s)), 4),
        "flipped_triangles": int(sum(qa[s]["flipped_triangles"] for s in registered)),
        "degenerate_triangles": int(sum(qa[s]["degenerate_triangles"] for s in registered)),
        "median_time_per_scan_s": round(float(np.median(times)), 3),
        "median_cpu_time_per_scan_s": round(float(np.median(cpu_times)), 3),
        "passes": passes, "shape_prior": metrics["summary"].get("shape_prior"),
        "body_points_defined_by": "the reference scan's own registration" if group_wise else "the template",
        "time_note": "per scan inside its single-threaded worker: load + clean + warp + projection + QA; wall time "
                     "(last pass) depends on how busy the machine is, CPU time is the time on one core, summed "
                     "over all passes",
        "qa_failures": metrics["summary"]["failed_qa"],
        "errors": metrics["summary"]["errors"],
    }
    result["targets"] = {
        "median_mm<=4": result["correspondence_error_mm"]["median"] <= TARGETS["median_mm"],
        "p95_mm<=12": result["correspondence_error_mm"]["p95"] <= TARGETS["p95_mm"],
        "mean_scan_to_registration_mm<=1.0": result["mean_scan_to_registration_mm"] <= TARGETS["mean_scan_to_registration_mm"],
        "flipped_triangles==0": result["flipped_triangles"] == 0,
        "median_cpu_time_per_scan_s<=3": result["median_cpu_time_per_scan_s"] <= TARGETS["median_time_per_scan_s"],
    }
    if args.diagnose:
        result["diagnosis"] = diagnose(args.data, args.out, reference, others)
    write_json(args.out / "correspondence.json", result, overwrite=True)
    print(json.dumps({k: v for k, v in result.items() if not k.startswith("per_scan")}, indent=1))
    worst = sorted(result["per_scan_median_mm"].items(), key=lambda kv: -kv[1])[:5]
    print("worst per-scan medians (mm):", ", ".join(f"{s} {m:.1f}" for s, m in worst))
    return 0


if __name__ == "__main__":
    sys.exit(main())
