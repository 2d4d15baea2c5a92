#!/usr/bin/env python
"""Side-by-side benchmark: statbody registration vs ``trimesh.registration.nricp_amberg``.

Same template (prepared once from the reference scan), same scans, same landmarks, one process, one core
(BLAS/OpenMP and open3d limited to one thread). For each scan, both methods are timed including loading
and cleaning the scan; nricp_amberg runs with its default steps after a landmark Procrustes (similarity)
alignment of the template, with the landmarks as its landmark constraints, in the canonical metre frame
its default distance threshold is made for. Correspondence error uses the dev ground truth exactly as
``scripts/eval_correspondence.py`` (a benchmark may read gt/; the registration never does).

    python scripts/bench_registration.py ../shared/bodyscans/dev --reference dev000 --scans dev001 dev002 dev003

Prints a table and the ratios (nricp time / ours, our median error / nricp's) and writes ``--json``.
Run it on a quiet machine or compare only the ratios: both methods run interleaved in one process.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import trimesh  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from formats.atomic import write_json  # noqa: E402
from shapemodel import geometry  # noqa: E402
from shapemodel.landmarks import DEFAULT_SCHEME  # noqa: E402
from shapemodel.registration import RegistrationConfig, load_scan, register_scan  # noqa: E402
from shapemodel.template import prepare_template  # noqa: E402


def gt_mapping(data: Path, reference: str, template_vertices_mm: np.ndarray):
    with np.load(data / "gt" / f"{reference}.npz", allow_pickle=False) as z:
        ref_v, faces = z["vertices"].astype(np.float64), z["faces"].astype(np.int64)
    hits = geometry.SurfaceQuery(ref_v, faces).closest(template_vertices_mm)

    def error(sid: str, registered_mm: np.ndarray) -> np.ndarray:
        with np.load(data / "gt" / f"{sid}.npz", allow_pickle=False) as z:
            truth = geometry.points_on_faces(z["vertices"].astype(np.float64), faces, hits.face_ids, hits.barycentrics)
        return np.linalg.norm(registered_mm - truth, axis=1)

    return error


def run_nricp(template, scan_path: Path, config: RegistrationConfig):
    """nricp_amberg with default steps after landmark Procrustes; canonical vertices (m) and the scan."""
    scan = load_scan(scan_path, config)
    target = trimesh.Trimesh(scan.vertices, scan.faces, process=False)
    matrix, _, _ = trimesh.registration.procrustes(template.landmark_positions, scan.landmarks, reflection=False,
                                                   scale=True, return_cost=True)
    source = trimesh.Trimesh(trimesh.transform_points(template.vertices, matrix), template.faces, process=False)
    return np.asarray(trimesh.registration.nricp_amberg(
        source, target, source_landmarks=(template.landmark_faces, template.landmark_barycentrics),
        target_positions=scan.landmarks)), scan


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", type=Path, help="dataset folder with scans/, landmarks/ and gt/")
    ap.add_argument("--reference", default="dev000", help="reference scan id for the template (default: %(default)s)")
    ap.add_argument("--scans", nargs="+", default=["dev001", "dev002", "dev003"], help="scan ids to register")
    ap.add_argument("--template-vertices", type=int, default=3000)
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args(argv)

    config = RegistrationConfig(template_vertices=args.template_vertices, threads=1)
    scans = {s: args.data / "scans" / f"{s}.ply" for s in args.scans}
    t = time.perf_counter()
    template = prepare_template(args.data / "scans" / f"{args.reference}.ply", DEFAULT_SCHEME, args.template_vertices)
    prep_s = time.perf_counter() - t
    error = gt_mapping(args.data, args.reference, template.vertices * 1000.0)  # dev scans: mm, z-up
    register_scan(template, scans[args.scans[0]], config)  # warm-up: imports, allocator

    rows = []
    for sid, path in scans.items():
        t, c = time.perf_counter(), time.process_time()
        ours = register_scan(template, path, config)
        ours_s, ours_cpu = time.perf_counter() - t, time.process_time() - c
        t, c = time.perf_counter(), time.process_time()
        theirs, scan = run_nricp(template, path, config)
        nricp_s, nricp_cpu = time.perf_counter() - t, time.process_time() - c
        e_ours = error(sid, ours.vertices_canonical * 1000.0)
        e_nricp = error(sid, theirs * 1000.0)
        d_nricp = scan.query.closest(theirs).distance * 1000.0
        rows.append({
            "scan": sid, "scan_vertices": ours.qa["scan_vertices"],
            "ours_s": round(ours_s, 3), "ours_cpu_s": round(ours_cpu, 3),
            "nricp_s": round(nricp_s, 3), "nricp_cpu_s": round(nricp_cpu, 3),
            "time_ratio": round(nricp_s / ours_s, 2), "cpu_ratio": round(nricp_cpu / ours_cpu, 2),
            "ours_median_mm": round(float(np.median(e_ours)), 2), "ours_p95_mm": round(float(np.percentile(e_ours, 95)), 2),
            "nricp_median_mm": round(float(np.median(e_nricp)), 2), "nricp_p95_mm": round(float(np.percentile(e_nricp, 95)), 2),
            "ours_scan_to_registration_mm": ours.qa["scan_to_registration_mm"]["mean"],
            "nricp_registration_to_scan_mm": round(float(d_nricp.mean()), 3),
            "ours_registration_to_scan_mm": ours.qa["registration_to_scan_mm"]["mean"],
            "ours_flipped": ours.qa["flipped_triangles"],
        })
        r = rows[-1]
        print(f"{sid}: ours {r['ours_s']:.2f} s (cpu {r['ours_cpu_s']:.2f}) median {r['ours_median_mm']:.1f} p95 {r['ours_p95_mm']:.1f} mm"
              f" | nricp {r['nricp_s']:.2f} s (cpu {r['nricp_cpu_s']:.2f}) median {r['nricp_median_mm']:.1f} p95 {r['nricp_p95_mm']:.1f} mm"
              f" | time ratio {r['time_ratio']:.1f}x", flush=True)

    def med(key):
        return float(np.median([r[key] for r in rows]))

    summary = {
        "reference": args.reference, "template_vertices": template.n_vertices, "template_prep_s": round(prep_s, 2),
        "scans": args.scans,
        "median_ours_s": med("ours_s"), "median_ours_cpu_s": med("ours_cpu_s"),
        "median_nricp_s": med("nricp_s"), "median_nricp_cpu_s": med("nricp_cpu_s"),
        "median_time_ratio": med("time_ratio"), "median_cpu_ratio": med("cpu_ratio"),
        "median_error_ours_mm": med("ours_median_mm"), "median_error_nricp_mm": med("nricp_median_mm"),
        "error_ratio_ours_over_nricp": round(med("ours_median_mm") / med("nricp_median_mm"), 3),
        "targets": {"time_ratio>=5": med("time_ratio") >= 5, "error_ratio<=1/3": med("ours_median_mm") <= med("nricp_median_mm") / 3,
                    "median_ours_s<=3": med("ours_s") <= 3},
        "note": "one process, one thread each, run interleaved; wall times depend on machine load, ratios less so",
        "rows": rows,
    }
    print(json.dumps({k: v for k, v in summary.items() if k != "rows"}, indent=1))
    if args.json:
        write_json(args.json, summary, overwrite=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
