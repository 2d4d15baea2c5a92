"""Registering one scan: the template brought onto a scan, in the template's topology.

API::

    config = RegistrationConfig()                       # every option, with defaults
    template = prepare_template(ref_scan, config.scheme, config.template_vertices)   # shapemodel.template
    result = register_scan(template, "scans/a.ply", config)                          # -> ScanResult
    result.vertices            # (k, 3) in the scan's own frame and units (template.faces)
    result.vertices_canonical  # (k, 3) metres, +Z up
    result.qa, result.passed, result.problems

Method (docs/registration.md): (1) load and clean the scan, detect units/up axis, validate the
landmarks; (2) thin-plate spline from the template's landmarks to the scan's (smoothed); (3) iterate:
control points spread over the template (farthest-point order) are moved to their closest scan points
and scan samples pull the closest template points, the spline is re-solved with all of them, and new
control points are added where the warp is still far from the scan (kept well spread); stop when the
mean distance no longer improves or the iteration budget is spent; a step that flips triangles is
retried smoother, then rejected; (4) each vertex moves along its normal (both directions) onto the scan;
hits too far, facing the wrong way, at a hole's rim or much farther than the closest point are rejected
and those vertices get the displacement of their neighbours by biharmonic interpolation; (5) a sparse
least-squares step fits the triangles to the scan points around them; (6) QA. With ``prior`` (the
group-wise passes of ``shapemodel.batch``, ``config.passes`` > 1) the start is not the template but a
shape prior's instance fitted to the scan (``shapemodel.groupwise``), same faces and landmarks.

All computation happens in the canonical frame (metres, +Z up); options are in millimetres.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from . import geometry
from .groupwise import ShapePrior, fit_prior
from .io import ScanError, ScanFrame, clean_mesh, detect_frame, load_mesh
from .landmarks import DEFAULT_SCHEME, LandmarkScheme, load_scan_landmarks
from .template import Template, check_landmarks_on_surface, layout_residuals
from .tps import fit_tps

MM = 1e-3  # metres per millimetre


@dataclass(frozen=True)
class RegistrationConfig:
    """Every registration option (lengths in mm; smoothing values for the canonical metre frame)."""

    scheme: LandmarkScheme = DEFAULT_SCHEME
    units: str = "auto"  # "auto" | "mm" | "cm" | "m"
    up: str = "auto"  # "auto" | "x" | "y" | "z" | "-x" | "-y" | "-z"
    template_vertices: int = 3000
    min_component_fraction: float = 0.01  # floaters: components below this share of the largest's area
    landmark_tolerance_mm: float = 10.0  # landmarks farther than this from the scan surface are an error
    max_layout_deviation: float = 0.12  # a landmark farther than this share of the stature from where the
    #   template's layout (similarity-aligned) puts it is an error: swapped, misnamed, or not a body
    # thin-plate spline and iterative control points
    landmark_smoothing: float = 3e-3
    control_smoothing: float = 1e-2
    control_points: int = 300  # template control points (farthest-point spread)
    scan_samples: int = 300  # scan points pulling the template (farthest-point spread)
    start_distance_mm: float = 80.0  # correspondences farther than this are ignored at first ...
    min_distance_mm: float = 10.0  # ... shrinking to this
    distance_shrink: float = 0.7
    max_iterations: int = 30
    tolerance_mm: float = 0.02  # stop when the mean distance improves by less than this
    crotch_landmark: bool = True  # use the surface-derived crotch point as an extra landmark (features.py)
    normal_agreement: float = 0.5  # cos of the largest normal angle for a correspondence
    add_control_points: int = 30  # per iteration, where the warp is farther than add_distance_mm ...
    add_distance_mm: float = 3.0
    add_scan_controls: int = 0  # per iteration, scan samples added where the scan is farther than add_distance_mm
    #   from the warp (parts the start lacks, e.g. toes a model fit leaves short; 0 = off, as register)
    control_spacing_mm: float = 20.0  # ... and at least this far from every other control point
    # group-wise passes (shapemodel.groupwise, run by shapemodel.batch): each pass after the first starts
    # every scan from a shape prior (mean + PCA of the previous pass) fitted to it; 1 = single reference
    passes: int = 1
    prior_components: int = 10  # at most (and at most scans - 1)
    prior_samples: int = 600  # template vertices used as surface correspondences for the prior fit
    prior_noise_mm: float = 5.0  # residual scale weighing the Gaussian prior against the fit
    # normal projection
    projection_max_mm: float = 10.0
    projection_normal_agreement: float = 0.5
    surface_fit_weight: float = 20.0  # least-squares fit to the scan points (0 = off), see fit_surface
    surface_fit_max_mm: float = 5.0
    # quality assurance (a scan beyond any limit fails QA)
    qa_max_mean_mm: float = 2.0
    qa_max_p95_mm: float = 8.0
    qa_max_landmark_mm: float = 20.0
    qa_max_filled_fraction: float = 0.25
    qa_max_flipped: int = 0
    threads: int = 1  # open3d query threads per scan (0 = all cores)
    seed: int = 0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["scheme"] = self.scheme.to_dict()
        return d


@dataclass(eq=False)
class ScanResult:
    """One registered scan (k = template vertices, L = landmarks).

    Attributes:
        scan_id: file stem; scan_path, landmark_path: the inputs.
        vertices: (k, 3) registration in the scan's own frame and units (faces = the template's).
        vertices_canonical: (k, 3) the same in metres, +Z up.
        frame: the scan's units and up axis.
        landmarks_canonical: (L, 3) the scan's landmarks, metres, +Z up.
        vertex_distance_mm: (k,) distance of each registered vertex to the scan surface, mm.
        filled: (k,) True where the vertex was interpolated, not projected onto the scan.
        qa: metrics (see docs/registration.md); passed: all QA limits met; problems: the limits missed.
    """

    scan_id: str
    scan_path: str
    landmark_path: str
    vertices: np.ndarray
    vertices_canonical: np.ndarray
    frame: ScanFrame
    landmarks_canonical: np.ndarray
    vertex_distance_mm: np.ndarray
    filled: np.ndarray
    qa: dict
    passed: bool
    problems: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class Scan:
    """A loaded, cleaned scan in the canonical frame with its query structure."""

    vertices: np.ndarray  # (n, 3) metres
    faces: np.ndarray  # (m, 3)
    normals: np.ndarray  # (n, 3) vertex normals
    boundary: np.ndarray  # (n,) bool, vertices on a hole's rim
    landmarks: np.ndarray  # (L, 3) metres
    landmark_distance: np.ndarray  # (L,) landmark to surface, metres
    frame: ScanFrame
    query: geometry.SurfaceQuery
    cleaning: dict
    landmark_path: Path


def load_scan(scan_path: str | Path, config: RegistrationConfig, landmark_path: str | Path | None = None) -> Scan:
    """Load, clean, orient and validate a scan and its landmarks (ScanError/LandmarkError on bad input)."""
    scan_path = Path(scan_path)
    v, f = load_mesh(scan_path)
    v, f, report = clean_mesh(v, f, config.min_component_fraction, source=str(scan_path))
    lm, lm_path = load_scan_landmarks(scan_path, config.scheme, landmark_path)
    frame = detect_frame(v, lm, config.scheme, config.units, config.up, source=str(scan_path))
    v, lm = frame.to_canonical(v), frame.to_canonical(lm)
    query = geometry.SurfaceQuery(v, f, config.threads)
    d = check_landmarks_on_surface(v, f, lm, config.scheme, config.landmark_tolerance_mm * MM, str(lm_path), query)
    return Scan(v, f, geometry.vertex_normals(v, f), geometry.boundary_vertex_mask(f, len(v)), lm, d, frame, query,
                report.to_dict(), lm_path)


def check_landmark_layout(template: Template, scan: Scan, config: RegistrationConfig) -> None:
    """ScanError naming landmarks far from where the template's layout puts them (swapped left/right,
    misnamed, or a scan that is not a standing body); natural variation stays below ~7 % of the stature."""
    residual = layout_residuals(scan.landmarks, template.landmark_positions)
    stature = scan.frame.detected.get("stature_m") or float(np.ptp(scan.vertices[:, 2]))
    limit = config.max_layout_deviation * stature
    bad = np.flatnonzero(residual > limit)
    if bad.size:
        listing = ", ".join(f"{config.scheme.names[i]} {residual[i] / MM:.0f} mm" for i in bad[np.argsort(-residual[bad])])
        raise ScanError(
            f"{scan.landmark_path}: landmark(s) far from where the body's landmark layout puts them: {listing} "
            f"(limit {limit / MM:.0f} mm = {config.max_layout_deviation:.0%} of the stature); swapped left/right, "
            "misnamed, or not a standing body?")


# ------------------------------------------------------------------ TPS refinement
def _spread_sample(points: np.ndarray, k: int, rng: np.random.Generator, pool: int = 8) -> np.ndarray:
    """Indices of ``k`` well-spread points (farthest-point order over a random pool of ``pool * k``)."""
    candidates = rng.choice(len(points), size=min(len(points), pool * k), replace=False)
    return candidates[geometry.farthest_point_order(points[candidates], k)]


def _add_controls(points: np.ndarray, controls: np.ndarray, dist: np.ndarray, min_dist: float, spacing: float,
                  k: int) -> np.ndarray:
    """``controls`` plus up to ``k`` of the vertices farthest from the scan (beyond ``min_dist``), worst
    first, each at least ``spacing`` from every control point (so the set stays well spread)."""
    far = np.flatnonzero(dist > min_dist)
    far = far[np.argsort(-dist[far])][: 20 * k]
    if far.size == 0:
        return controls
    gap = np.linalg.norm(points[far, None, :] - points[None, controls, :], axis=2).min(axis=1)
    added: list[int] = []
    for i in far[gap > spacing]:  # greedy, at most k picks among at most 20 k candidates
        if len(added) == k:
            break
        if not added or np.linalg.norm(points[added] - points[i], axis=1).min() > spacing:
            added.append(int(i))
    return np.concatenate([controls, np.asarray(added, dtype=np.int64)])


def template_landmarks(template: Template, config: RegistrationConfig, n: int, vertices: np.ndarray | None = None
                       ) -> np.ndarray:
    """The first ``n`` of the template's landmarks plus its derived ones (crotch, when used) (n, 3), on
    ``vertices`` (k, 3) of its topology (default: the template's own)."""
    v = template.vertices if vertices is None else vertices
    derived = template.derived_positions(v)
    extra = [derived[name][None] for name in ("crotch",) if config.crotch_landmark and name in derived]
    return np.vstack([template.landmarks_of(v), *extra])[:n]


def landmark_pairs(template: Template, scan: Scan, config: RegistrationConfig, scan_landmarks: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, dict]:
    """Template and scan landmark positions (L', 3) each: the scheme's, plus the derived ones (crotch)
    found on both; and what happened to each derived landmark. ``scan_landmarks``: the scan side found
    before (L', 3), so only the template side is computed (for another template of the same topology)."""
    if scan_landmarks is not None:
        return template_landmarks(template, config, len(scan_landmarks)), scan_landmarks, {}
    t_lm, s_lm, notes = [template.landmark_positions], [scan.landmarks], {}
    if config.crotch_landmark:
        from .features import find_crotch

        derived = template.derived_positions()
        if "crotch" not in derived:
            notes["crotch"] = "not found on the template"
        else:
            point, why = find_crotch(scan.query, scan.landmarks, config.scheme)
            notes["crotch"] = "used" if point is not None else why
            if point is not None:
                t_lm.append(derived["crotch"][None])
                s_lm.append(point[None])
    return np.vstack(t_lm), np.vstack(s_lm), notes


def fit_warp(template: Template, scan: Scan, config: RegistrationConfig,
             landmarks: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, dict]:
    """Landmark TPS, then iterative control points (module docstring). Returns warped vertices (k, 3).

    ``landmarks``: (template, scan) landmark positions, default the scheme's (``landmark_pairs``).
    """
    rng = np.random.default_rng(config.seed)
    tv, tf = template.vertices, template.faces
    t_lm, s_lm = landmarks if landmarks is not None else (template.landmark_positions, scan.landmarks)
    t_ctrl = geometry.farthest_point_order(tv, config.control_points)
    s_ctrl = _spread_sample(scan.vertices, config.scan_samples, rng)
    if config.add_scan_controls:  # candidates for added scan samples (s_ctrl among them)
        pool = np.union1d(s_ctrl, rng.choice(len(scan.vertices), min(len(scan.vertices), 5 * config.scan_samples),
                                              replace=False))
    spacing = config.control_spacing_mm * MM
    n_lm = len(t_lm)

    warped = fit_tps(t_lm, s_lm, config.landmark_smoothing)(tv)
    normals = geometry.face_normals(warped, tf)
    dmax = config.start_distance_mm * MM
    history = [float(scan.query.closest(warped).distance.mean())]
    rejected_steps = 0
    iterations = 0
    warped_query = None  # the query of the current warp, when already built
    for iterations in range(1, config.max_iterations + 1):
        vn = geometry.vertex_normals(warped, tf)
        hits = scan.query.closest(warped[t_ctrl])
        ok = (hits.distance < dmax) & (np.einsum("ij,ij->i", hits.normals, vn[t_ctrl]) > config.normal_agreement)
        back = (warped_query or geometry.SurfaceQuery(warped, tf, config.threads)).closest(scan.vertices[s_ctrl])
        ok2 = (back.distance < dmax) & (
            np.einsum("ij,ij->i", normals[back.face_ids], scan.normals[s_ctrl]) > config.normal_agreement)
        src = np.vstack([t_lm, tv[t_ctrl[ok]],
                         geometry.points_on_faces(tv, tf, back.face_ids[ok2], back.barycentrics[ok2])])
        dst = np.vstack([s_lm, hits.points[ok], scan.vertices[s_ctrl[ok2]]])
        smoothing = np.full(len(src), config.control_smoothing)
        smoothing[:n_lm] = config.landmark_smoothing
        accepted = None
        for attempt in range(3):  # fold-over guard: smoother retries, then reject the step
            candidate = fit_tps(src, dst, smoothing * (10.0 ** attempt))(tv)
            cand_normals = geometry.face_normals(candidate, tf)
            if not geometry.flipped_faces(normals, cand_normals).any():
                accepted = candidate, cand_normals
                break
        if accepted is None:
            rejected_steps += 1
            break
        warped, normals = accepted
        dist = scan.query.closest(warped).distance
        history.append(float(dist.mean()))
        if config.add_control_points:  # Tarumi et al. step 6: new controls where the warp is still far from the scan
            t_ctrl = _add_controls(tv, t_ctrl, dist, config.add_distance_mm * MM, spacing, config.add_control_points)
        if config.add_scan_controls:  # and scan samples where the scan is still far from the warp
            warped_query = geometry.SurfaceQuery(warped, tf, config.threads)
            far = warped_query.closest(scan.vertices[pool]).distance
            kept = _add_controls(scan.vertices[pool], np.searchsorted(pool, s_ctrl), far, config.add_distance_mm * MM,
                                 spacing, config.add_scan_controls)
            s_ctrl = pool[kept]
        dmax = max(dmax * config.distance_shrink, config.min_distance_mm * MM)
        if dmax <= config.min_distance_mm * MM and history[-2] - history[-1] < config.tolerance_mm * MM:
            break
    info = {"iterations": iterations, "rejected_steps": rejected_steps,
            "mean_distance_mm_per_iteration": [round(h / MM, 3) for h in history]}
    return warped, info


def start_from_prior(template: Template, prior: ShapePrior, scan: Scan, scan_landmarks: np.ndarray,
                     config: RegistrationConfig) -> tuple[Template, dict]:
    """The template with its vertices replaced by ``prior``'s instance fitted to ``scan`` (its landmarks
    (L', 3) as from :func:`landmark_pairs`, and its surface); same faces and landmark barycentrics."""
    def model_landmarks(v: np.ndarray) -> np.ndarray:
        return template_landmarks(template, config, len(scan_landmarks), v)

    samples = geometry.farthest_point_order(prior.mean, min(config.prior_samples, template.n_vertices))
    fit = fit_prior(prior, template.faces, model_landmarks, scan_landmarks, scan.query, samples,
                    noise=config.prior_noise_mm * MM, normal_agreement=config.normal_agreement)
    return replace(template, vertices=fit.vertices), fit.info


# ------------------------------------------------------------------ normal projection
def project_onto_scan(template: Template, warped: np.ndarray, scan: Scan, config: RegistrationConfig
                      ) -> tuple[np.ndarray, np.ndarray, dict]:
    """Move each vertex along its normal onto the scan; fill rejected ones from their neighbours.

    Returns vertices (k, 3), the (k,) filled mask and rejection counts.
    """
    tf = template.faces
    vn = geometry.vertex_normals(warped, tf)
    closest = scan.query.closest(warped).distance
    rim_face = scan.boundary[scan.faces].any(axis=1)
    max_t = np.minimum(config.projection_max_mm * MM, 3.0 * closest + 2 * MM)
    best_t = np.full(len(warped), np.inf)
    best_pt = np.zeros_like(warped)
    nearest_t = np.full(len(warped), np.inf)  # nearest hit in either direction, accepted or not ...
    nearest_reason = np.zeros(len(warped), dtype=np.int8)  # ... and why it was rejected (0 = accepted)
    for sign in (1.0, -1.0):
        hits = scan.query.cast(warped, sign * vn)
        hit = hits.hit
        fid = np.where(hit, hits.face_ids, 0)
        reason = np.select(
            [rim_face[fid], np.einsum("ij,ij->i", hits.normals, vn) <= config.projection_normal_agreement,
             hits.distance > max_t], [1, 2, 3], 0).astype(np.int8)
        good = hit & (reason == 0) & (hits.distance < best_t)
        best_t[good] = hits.distance[good]
        best_pt[good] = hits.points[good]
        nearer = hit & (hits.distance < nearest_t)
        nearest_t[nearer] = hits.distance[nearer]
        nearest_reason[nearer] = reason[nearer]
    projected = np.isfinite(best_t)
    rejected = ~projected
    reasons = {"no_hit": int((rejected & ~np.isfinite(nearest_t)).sum())}
    for code, name in ((1, "hole_rim"), (2, "wrong_facing"), (3, "too_far")):
        reasons[name] = int((rejected & np.isfinite(nearest_t) & (nearest_reason == code)).sum())
    displacement = np.where(projected[:, None], best_pt - warped, 0.0)
    result, projected, rings = _refill_flips(template, warped, displacement, projected)
    info = {"rejected": reasons, "refilled_for_flips": int((~projected).sum() - rejected.sum()), "refill_rings": rings}
    return result, ~projected, info


def _refill_flips(template: Template, warped: np.ndarray, displacement: np.ndarray, projected: np.ndarray,
                  plain_rounds: int = 5) -> tuple[np.ndarray, np.ndarray, int]:
    """``warped + displacement`` (k, 3) with no triangle flipped against ``warped``: the vertices of flipped
    triangles are refilled from their neighbours (``projected`` (k,) False, the displacement filled
    biharmonically). After ``plain_rounds`` such rounds (or as soon as one changes nothing) a region grows
    around the flips, one ring of neighbours per round, and all of it is refilled (a thin part, a finger,
    whose vertices were projected onto different surfaces needs a wider fill); the region only grows, so
    this ends at the latest with nothing projected, the warp itself. Returns (vertices, projected, rings)."""
    tf = template.faces
    before = geometry.face_normals(warped, tf)
    projected = projected.copy()
    neighbours = template.laplacian != 0
    region = np.zeros(len(warped), bool)
    rings = 0
    while True:
        result = warped + geometry.harmonic_fill(template.laplacian, projected, displacement, order=2)
        flipped = geometry.flipped_faces(before, geometry.face_normals(result, tf))
        if not flipped.any() or not projected.any():  # nothing projected: the warp itself, which flips nothing
            return result, projected, rings
        bad = np.zeros(len(warped), bool)
        bad[tf[flipped].ravel()] = True
        if plain_rounds > 0 and (bad & projected).any():
            plain_rounds -= 1
        else:
            region = (neighbours @ (region | bad).astype(np.float64)) > 0
            bad = region
            rings += 1
        projected &= ~bad


def fit_surface(template: Template, vertices: np.ndarray, scan: Scan, reference_normals: np.ndarray,
                config: RegistrationConfig) -> tuple[np.ndarray, dict]:
    """Least-squares fit of the registration's triangles to the scan points around them.

    Projected vertices sit on single noisy scan points and the flat triangles between them cut through
    curved surface. Here each vertex moves along its normal by ``t`` minimising
    ``sum_p ((sum_k b_pk (v_k + t_k n_k) - p) . n_p)^2 + w sum_k t_k^2`` over the scan points ``p`` within
    ``surface_fit_max_mm`` of the registration (``b_pk`` = barycentrics of ``p``'s closest point,
    ``n_p`` = that face's normal, ``w`` = ``surface_fit_weight``, which keeps vertices near the scan).
    Moves that would flip a triangle relative to ``reference_normals`` (m, 3) are dropped for that
    triangle's vertices (repeatedly, until nothing flips).
    """
    import scipy.sparse
    import scipy.sparse.linalg

    tf = template.faces
    if config.surface_fit_weight <= 0:
        return vertices, {"max_move_mm": 0.0}
    hits = geometry.SurfaceQuery(vertices, tf, config.threads).closest(scan.vertices)
    ok = hits.distance < config.surface_fit_max_mm * MM
    vn = geometry.vertex_normals(vertices, tf)
    nf = hits.normals[ok]
    corners = tf[hits.face_ids[ok]]
    residual = np.einsum("ij,ij->i", scan.vertices[ok] - hits.points[ok], nf)
    coef = hits.barycentrics[ok] * np.einsum("pkj,pj->pk", vn[corners], nf)
    rows = np.repeat(np.arange(len(residual)), 3)
    a = scipy.sparse.csr_matrix((coef.ravel(), (rows, corners.ravel())), shape=(len(residual), len(vertices)))
    normal_matrix = (a.T @ a + config.surface_fit_weight * scipy.sparse.identity(len(vertices))).tocsc()
    t = scipy.sparse.linalg.splu(normal_matrix).solve(a.T @ residual)
    keep = np.ones(len(vertices), dtype=bool)
    for _ in range(10):
        fitted = np.where(keep[:, None], vertices + t[:, None] * vn, vertices)
        flipped = geometry.flipped_faces(reference_normals, geometry.face_normals(fitted, tf))
        if not flipped.any():
            break
        keep[tf[flipped].ravel()] = False
    else:
        fitted = vertices
    return fitted, {"max_move_mm": round(float(np.abs(t[keep]).max(initial=0.0) / MM), 3),
                    "reverted_vertices": int((~keep).sum())}


# ------------------------------------------------------------------ QA
def _stats_mm(d: np.ndarray) -> dict:
    d = np.asarray(d) / MM
    return {"mean": round(float(d.mean()), 4), "p95": round(float(np.percentile(d, 95)), 4),
            "max": round(float(d.max()), 4)}


def qa_metrics(template: Template, vertices: np.ndarray, warped: np.ndarray, scan: Scan, filled: np.ndarray,
               threads: int = 1) -> tuple[dict, np.ndarray]:
    """QA of one registration (canonical frame): distances both ways (mm), landmark residuals (mm),
    flipped / degenerate triangles, filled fraction. Returns (metrics, per-vertex distance to scan in mm)."""
    tf = template.faces
    to_scan = scan.query.closest(vertices).distance
    reg_query = geometry.SurfaceQuery(vertices, tf, threads)
    from_scan = reg_query.closest(scan.vertices).distance
    residual = np.linalg.norm(template.landmarks_of(vertices) - scan.landmarks, axis=1)
    flipped = geometry.flipped_faces(geometry.face_normals(warped, tf), geometry.face_normals(vertices, tf))
    metrics = {
        "registration_to_scan_mm": _stats_mm(to_scan),
        "scan_to_registration_mm": _stats_mm(from_scan),
        "landmark_residual_mm": {str(n): round(float(r / MM), 3) for n, r in zip(template.landmark_names, residual)},
        "landmark_residual_max_mm": round(float(residual.max() / MM), 3),
        "landmark_residual_mean_mm": round(float(residual.mean() / MM), 3),
        "landmark_surface_distance_max_mm": round(float(scan.landmark_distance.max() / MM), 3),
        "flipped_triangles": int(flipped.sum()),
        "degenerate_triangles": int(geometry.degenerate_faces(vertices, tf).sum()),
        "filled_fraction": round(float(filled.mean()), 5),
    }
    return metrics, to_scan / MM


def qa_problems(qa: dict, config: RegistrationConfig) -> list[str]:
    """The QA limits a registration misses, each as a sentence."""
    problems = []
    for key in ("registration_to_scan_mm", "scan_to_registration_mm"):
        if qa[key]["mean"] > config.qa_max_mean_mm:
            problems.append(f"mean {key.replace('_mm', '').replace('_', ' ')} distance {qa[key]['mean']:.2f} mm > {config.qa_max_mean_mm:g} mm")
        if qa[key]["p95"] > config.qa_max_p95_mm:
            problems.append(f"95th percentile {key.replace('_mm', '').replace('_', ' ')} distance {qa[key]['p95']:.2f} mm > {config.qa_max_p95_mm:g} mm")
    if qa["landmark_residual_max_mm"] > config.qa_max_landmark_mm:
        worst = max(qa["landmark_residual_mm"], key=qa["landmark_residual_mm"].get)
        problems.append(f"landmark {worst} is {qa['landmark_residual_max_mm']:.1f} mm from the registration > {config.qa_max_landmark_mm:g} mm")
    if qa["filled_fraction"] > config.qa_max_filled_fraction:
        problems.append(f"{qa['filled_fraction']:.0%} of vertices filled (no usable scan surface) > {config.qa_max_filled_fraction:.0%}")
    if qa["flipped_triangles"] > config.qa_max_flipped:
        problems.append(f"{qa['flipped_triangles']} flipped triangles > {config.qa_max_flipped}")
    return problems


# ------------------------------------------------------------------ one scan
def project_and_fit(template: Template, warped: np.ndarray, scan: Scan, config: RegistrationConfig
                    ) -> tuple[np.ndarray, np.ndarray, dict]:
    """The last stages after a warp (k, 3): normal projection with hole filling, then the least-squares
    surface fit. Returns (vertices (k, 3), filled (k,) bool, info: the projection's with ``surface_fit``)."""
    projected, filled, info = project_onto_scan(template, warped, scan, config)
    vertices, surface_info = fit_surface(template, projected, scan, geometry.face_normals(warped, template.faces), config)
    return vertices, filled, {**info, "surface_fit": surface_info}


def register_scan(template: Template, scan_path: str | Path, config: RegistrationConfig = RegistrationConfig(),
                  landmark_path: str | Path | None = None, prior: ShapePrior | None = None) -> ScanResult:
    """Register one scan file onto ``template`` (see module docstring).

    Raises ScanError / LandmarkError (ValueError subclasses naming the file) for unusable input; a scan
    that registers but misses a QA limit comes back with ``passed=False`` and its ``problems``.
    """
    if tuple(template.landmark_names) != tuple(config.scheme.names):
        raise ValueError("the template's landmarks and the configured landmark scheme differ; "
                         "prepare the template with the same scheme")
    t0, c0 = time.perf_counter(), time.process_time()
    scan = load_scan(scan_path, config, landmark_path)
    check_landmark_layout(template, scan, config)
    t1 = time.perf_counter()
    t_lm, s_lm, derived_notes = landmark_pairs(template, scan, config)
    prior_info = None
    if prior is not None:  # group-wise pass: start from the prior's instance fitted to this scan
        template, prior_info = start_from_prior(template, prior, scan, s_lm, config)
        t_lm = landmark_pairs(template, scan, config, s_lm)[0]
    warped, fit_info = fit_warp(template, scan, config, (t_lm, s_lm))
    fit_info["derived_landmarks"] = derived_notes
    if prior_info is not None:
        fit_info["prior"] = prior_info
    t2 = time.perf_counter()
    vertices, filled, proj_info = project_and_fit(template, warped, scan, config)
    t3 = time.perf_counter()
    qa, distance_mm = qa_metrics(template, vertices, warped, scan, filled, config.threads)
    t4 = time.perf_counter()
    qa.update({
        "time_s": round(t4 - t0, 4), "cpu_time_s": round(time.process_time() - c0, 4),
        "time_load_s": round(t1 - t0, 4), "time_warp_s": round(t2 - t1, 4), "time_project_s": round(t3 - t2, 4),
        "time_qa_s": round(t4 - t3, 4),
        "warp": fit_info, "projection": proj_info, "frame": scan.frame.to_dict(),
        "cleaning": scan.cleaning,
        "scan_vertices": len(scan.vertices),
    })
    problems = qa_problems(qa, config)
    return ScanResult(
        scan_id=Path(scan_path).stem, scan_path=str(scan_path), landmark_path=str(scan.landmark_path),
        vertices=scan.frame.from_canonical(vertices), vertices_canonical=vertices, frame=scan.frame,
        landmarks_canonical=scan.landmarks, vertex_distance_mm=distance_mm, filled=filled, qa=qa,
        passed=not problems, problems=problems,
    )
