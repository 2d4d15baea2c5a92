"""The body model fitted to a raw scan without landmarks (``statbody fit``), then refined like a registration.

API::

    asset = formats.load_asset("default")
    result = fit_scan(asset, "scans/a.ply", FitConfig())            # -> FitResult
    result.vertices              # (k, 3) registration in the asset's topology, the scan's frame and units
    result.landmarks             # (L, 3) the asset's landmarks read from it, same frame
    result.shape, result.pose    # b (t,) in sigma, pose (J, 3) axis-angle per joint in its rest frame
    result.quality, result.problems, result.qa

Method (docs/fit.md), canonical frame (metres, +Z up) throughout:

1. **Load and clean** as ``register`` does; the up axis and units come from the surface
   (``io.surface_frames``: the longest axis, both signs, the unit that makes it a plausible stature),
   or from the landmark file with ``use_landmarks``.
2. **Heading search**: the mean body, scaled to the scan's height and put on its floor and centre, is
   fitted by a robust similarity ICP (rotation about any axis, translation, scale) from ``headings``
   headings about the vertical (relative to the scan's horizontal principal axis) for every up-axis
   candidate; every start runs a few steps, the best ones to the end, ranked by a robust two-way cost.
3. **Shape and pose**: the best distinct starts get the first components and the limbs' pose, from a few
   arm pose starts; the best of them then all components and every joint's degrees of freedom, coarse
   to fine (Geman-McClure scale ``robust_mm`` shrinking, more model vertices). Each step is a damped
   Gauss-Newton step on point-to-plane residuals in both directions (model vertices -> closest scan
   vertex, scan samples -> closest model vertex; pairs whose normals disagree are dropped), with a
   Gaussian prior on ``b`` (sigma units), on the joint angles and on the scale, and the joint limits
   (``limit_margin_deg`` beyond the asset's: its rest posture is the training mean); the derivatives of
   linear blend skinning are exact (``formats.jacobian``).
4. **Refinement** with the registration's own stages (``shapemodel.registration``): a spline with control
   points from the model fit, holding the fitted landmarks (projected onto the scan) where the model
   explains the scan around them, adding scan samples where the scan is still far (parts the model
   leaves short), normal projection with hole filling and the least-squares surface fit; then a second
   spline from the model fit through all landmarks where that first registration put them (it stretches
   a foot the model left short evenly, and the landmarks it found are better than the model fit's), and
   the projection and surface fit again.
5. **QA and quality flag**: two-way distances of the model fit and of the registration, the share of the
   scan the fitted body explains, per-region residuals and coverage, shape parameters inside the model's
   range. A fit outside any limit is flagged with the reasons (``problems``), the model fit's first.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from formats.asset import BodyAsset, rodrigues
from formats.jacobian import PosedJacobians
from formats.measure import measurements
from formats.sections import MeshSections, DenseSurface

from . import geometry
from .io import ScanFrame, clean_mesh, load_mesh, surface_frames
from .extremal import extremal_landmarks
from .landmark_bias import apply_offsets
from .registration import MM, RegistrationConfig, Scan, fit_warp, project_and_fit, qa_metrics, qa_problems
from .template import Template

# body regions by the joint that dominates a vertex's skin weights (for per-region residuals)
REGIONS = {
    "head": ("neck", "head"), "torso": ("pelvis", "spine", "chest"),
    "left arm": ("shoulder_l", "elbow_l", "wrist_l"), "right arm": ("shoulder_r", "elbow_r", "wrist_r"),
    "left leg": ("hip_l", "knee_l", "ankle_l"), "right leg": ("hip_r", "knee_r", "ankle_r"),
}
# pose starts (degrees about the joints' local axes): (name, {joint: (x, y, z)})
POSE_STARTS = (
    ("rest", {}),
    ("arms raised", {"shoulder_l": (0.0, 0.0, 45.0), "shoulder_r": (0.0, 0.0, -45.0)}),
    ("arms lowered", {"shoulder_l": (0.0, 0.0, -15.0), "shoulder_r": (0.0, 0.0, 15.0)}),
)


@dataclass(frozen=True)
class FitConfig:
    """Every option of the model-to-scan fit (lengths in mm, angles in degrees)."""

    units: str = "auto"
    up: str = "auto"
    use_landmarks: bool = False  # use the scan's landmark file (when there is one) as extra constraints
    min_component_fraction: float = 0.01
    # heading search (similarity only, mean body)
    headings: int = 8
    heading_screen_iterations: int = 3  # every start (up-axis candidate x heading) ...
    heading_finalists: int = 4  # ... and the best ones further
    heading_iterations: int = 6
    heading_keep: int = 2  # starts carried into the shape-and-pose stage
    heading_model_samples: int = 400
    heading_scan_samples: int = 1000
    scan_samples: int = 2500  # scan points pulling the model (random, area-uniform)
    # shape and pose
    model_samples: int = 900  # model vertices in the coarse stages (farthest-point spread); all at the end
    coarse_components: int = 4
    coarse_iterations: int = 6
    fine_iterations: int = 16
    robust_mm: tuple[float, ...] = (80.0, 50.0, 30.0, 20.0)  # Geman-McClure scale per stage
    normal_agreement: float = 0.3
    shape_noise_mm: float = 6.0  # residual scale weighing the shape prior |b|^2 against the data
    pose_prior_deg: float = 30.0
    twist_prior_deg: float = 5.0  # prior of the rotations about the bone (local y) of shoulders, elbows and
    #   hips: a near-cylindrical limb barely constrains them, and with pose_prior_deg the fit used them to
    #   absorb misfit elsewhere (arms twisted 3-5 deg, docs/fit.md); 5 chosen on the in-sample fits of dev000-019
    limit_margin_deg: float = 10.0  # the fit may turn a joint this far beyond the asset's limits
    scale_prior: float = 0.01  # sigma of log(scale): the shape explains size (PC1 sigma is ~5 % of stature)
    data_weight: float = 400.0  # the data terms count as this many independent residuals
    landmark_weight: float = 0.2  # with use_landmarks: share of the data weight given to the landmarks
    damping: float = 1e-3
    # refinement (shapemodel.registration stages)
    refine: bool = True
    refine_start_mm: float = 60.0
    refine_iterations: int = 5
    pin_max_mm: float = 6.0  # the refinement holds a fitted landmark (projected onto the scan) only where the
    #   model fit explains the scan around it this well (mean distance within pin_radius_mm, both ways)
    pin_radius_mm: float = 40.0
    second_warp: bool = True
    second_warp_start_mm: float = 20.0
    second_warp_iterations: int = 5
    extremal_radius_mm: float = 50.0  # hand and toe tips: the scan's extreme point within this (0 = off)
    extremal_softness_mm: float = 1.0  # ... its soft maximum along the axis at this scale (0 = the farthest vertex):
    #   the same tips from a slightly different fit (a scan turned, in other units); docs/fit.md, issue 12d
    landmark_correction: bool = True  # add the asset's landmark_offsets (shapemodel.landmark_bias) to the landmarks
    #   the second warp holds (without a second warp: to those read from the registration); not with a landmark file
    # quality flags
    explained_mm: float = 20.0  # a scan point within this of the model fit counts as explained
    qa_min_explained: float = 0.93
    qa_max_fit_mean_mm: float = 8.0  # mean scan -> model fit distance
    qa_max_region_mm: float = 20.0  # a body region's mean distance (the larger way, _model_fit_qa)
    qa_min_region_coverage: float = 0.5  # share of a region's vertices with scan surface around them
    qa_shape_quantile: float = 0.999  # |b| beyond this quantile of the model's population (chi, t dof) is flagged
    threads: int = 1
    seed: int = 0

    def to_dict(self) -> dict:
        return asdict(self)

    def registration(self) -> RegistrationConfig:
        """The registration options used for the refinement and its QA."""
        return RegistrationConfig(units=self.units, up=self.up, min_component_fraction=self.min_component_fraction,
                                  start_distance_mm=self.refine_start_mm, max_iterations=self.refine_iterations,
                                  crotch_landmark=False, add_scan_controls=30, qa_max_landmark_mm=float("inf"),
                                  threads=self.threads, seed=self.seed)


@dataclass(eq=False)
class FitResult:
    """One scan fitted (k = asset vertices, L = asset landmarks, J = joints, t = components).

    vertices / vertices_canonical: (k, 3) the registration, scan frame and units / metres +Z up.
    model_vertices_canonical: (k, 3) the model fit before the free-form refinement.
    landmarks / landmarks_canonical: (L, 3) the asset's landmarks on the registration.
    shape (t,) sigma; pose (J, 3) axis-angle per joint in its rest frame (the root's is 0: the
    placement is ``rotation`` (3, 3), ``scale`` and ``translation`` (3,), canonical frame:
    ``x = scale * rotation @ lbs(shape, pose) + translation``); heading_deg: the subject's left
    (asset +X) turned this far about +Z in the canonical frame.
    qa: metrics (docs/fit.md); quality: "ok" or "flagged"; problems: why it is flagged.
    measurements: ``formats.measure`` of the registration (metres, volume in litres).
    """

    scan_id: str
    scan_path: str
    vertices: np.ndarray
    vertices_canonical: np.ndarray
    model_vertices_canonical: np.ndarray
    landmarks: np.ndarray
    landmarks_canonical: np.ndarray
    frame: ScanFrame
    shape: np.ndarray
    pose: np.ndarray
    rotation: np.ndarray
    scale: float
    translation: np.ndarray
    heading_deg: float
    qa: dict
    quality: str
    problems: list[str] = field(default_factory=list)
    measurements: dict = field(default_factory=dict)
    landmark_path: str | None = None


# ------------------------------------------------------------------ the scan
@dataclass(frozen=True, eq=False)
class BareScan:
    """A cleaned scan without landmarks, in its raw coordinates, with what every frame candidate needs."""

    raw_vertices: np.ndarray  # (n, 3) as stored
    faces: np.ndarray
    normals_raw: np.ndarray  # (n, 3)
    boundary: np.ndarray  # (n,) bool
    area_weights: np.ndarray  # (n,) vertex areas, scan units^2
    cleaning: dict
    path: Path


def load_bare_scan(path: str | Path, config: FitConfig) -> BareScan:
    """Load and clean a scan (ScanError naming the file for unusable input)."""
    path = Path(path)
    v, f = load_mesh(path)
    v, f, report = clean_mesh(v, f, config.min_component_fraction, source=str(path))
    area = geometry.face_areas(v, f)
    weights = np.bincount(f.ravel(), weights=np.repeat(area / 3.0, 3), minlength=len(v))
    return BareScan(v, f, geometry.vertex_normals(v, f), geometry.boundary_vertex_mask(f, len(v)), weights,
                    report.to_dict(), path)


@dataclass(frozen=True, eq=False)
class _Target:
    """A scan in one candidate frame: canonical points, normals, KD-tree, and random surface samples."""

    frame: ScanFrame
    vertices: np.ndarray
    normals: np.ndarray
    tree: cKDTree  # of all vertices
    samples: np.ndarray  # (s,) vertex ids, area-uniform
    sample_tree: cKDTree  # of the samples (the coarse stages)


def _target(scan: BareScan, frame: ScanFrame, samples: np.ndarray) -> _Target:
    v = frame.to_canonical(scan.raw_vertices)
    n = scan.normals_raw @ frame.rotation.T
    return _Target(frame, v, n, cKDTree(v), samples, cKDTree(v[samples]))


# ------------------------------------------------------------------ the model side
class _Model:
    """The asset prepared for fitting: posing with derivatives, rest normals, vertex samples, regions."""

    def __init__(self, asset: BodyAsset, config: FitConfig):
        self.asset = asset
        self.jac = PosedJacobians(asset)
        self.faces = asset.faces.astype(np.int64)
        mean = asset.mean_vertices.astype(np.float64)
        self.mean = mean
        self.mean_normals = geometry.vertex_normals(mean, self.faces)
        self.stature = float(np.ptp(mean[:, 2]))
        area = geometry.face_areas(mean, self.faces)
        self.area = np.bincount(self.faces.ravel(), weights=np.repeat(area / 3.0, 3), minlength=len(mean))
        order = geometry.farthest_point_order(mean, max(config.model_samples, config.heading_model_samples))
        self.heading_ids = np.sort(order[: config.heading_model_samples])
        # stature change per +1 sigma of each component (central difference over +-1 sigma), metres
        basis_z = asset.shape_basis.reshape(asset.n_components, -1, 3)[:, :, 2]
        self.stature_gradient = np.array([(np.ptp(mean[:, 2] + bz) - np.ptp(mean[:, 2] - bz)) / 2.0 for bz in basis_z])
        self.coarse_ids = np.sort(order[: config.model_samples])
        names = [str(n) for n in asset.joint_names]
        limits = asset.joint_dof_limits.astype(np.float64)
        free = limits[:, :, 1] > limits[:, :, 0]
        free[0] = False  # the root's rotation is the placement's
        # the rest posture is the training scans' mean, so a limit at 0 (a knee that only flexes) is the mean
        # subject's angle, not an anatomical stop: the fit may go limit_margin_deg beyond every limit
        margin = np.radians(config.limit_margin_deg)
        self.limits = np.where(free[:, :, None], limits + np.array([-margin, margin]), 0.0)
        self.free = free
        limb = np.zeros_like(free)
        for j, n in enumerate(names):
            if n.rsplit("_", 1)[0] in ("shoulder", "elbow", "hip", "knee"):
                limb[j] = free[j]
        self.limb = limb
        self.twist = np.zeros_like(free)  # (J, 3) the rotations about the bone (local y) of the long-bone joints
        for j, n in enumerate(names):
            if n.rsplit("_", 1)[0] in ("shoulder", "elbow", "hip"):
                self.twist[j, 1] = free[j, 1]
        dominant = asset.skin_joint_indices[np.arange(len(mean)), np.argmax(asset.skin_joint_weights, axis=1)]
        self.region = np.full(len(mean), -1)
        for r, joints in enumerate(REGIONS.values()):
            self.region[np.isin(dominant, [names.index(j) for j in joints if j in names])] = r
        self.joint_names = names
        self.sections = MeshSections(self.faces)


@dataclass
class _State:
    """Fit parameters: placement (rotation (3, 3), log scale, translation (3,)), shape (t,), pose (J, 3)."""

    rotation: np.ndarray
    log_scale: float
    translation: np.ndarray
    shape: np.ndarray
    pose: np.ndarray

    def copy(self) -> _State:
        return _State(self.rotation.copy(), self.log_scale, self.translation.copy(), self.shape.copy(), self.pose.copy())

    @property
    def scale(self) -> float:
        return float(np.exp(self.log_scale))

    def place(self, x: np.ndarray) -> np.ndarray:
        return self.scale * x @ self.rotation.T + self.translation


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _gm_weights(d: np.ndarray, c: float) -> np.ndarray:
    """Geman-McClure IRLS weights for distances ``d`` at scale ``c``."""
    return (c * c / (c * c + d * d)) ** 2


def _pairs(model_v: np.ndarray, model_n: np.ndarray, target: _Target, c: float, cos_min: float, fine: bool,
           n_scan: int | None = None):
    """Both-way correspondences of posed model points (m, 3) with normals and the scan (its samples only
    unless ``fine``; the first ``n_scan`` samples pull the model).

    Returns (vertex index into model_v (p,), plane normal (p, 3), target point (p, 3), weight (p,), distance
    (p,), direction label (p,) 0 = model -> scan, 1 = scan -> model).
    """
    bound = min(4.0 * c, 0.15)  # farther pairs weigh < 5 %; bounded queries stay fast (KD-trees are slow far away)
    if fine:
        d1, j1 = target.tree.query(model_v, k=1, distance_upper_bound=bound)
    else:
        d1, j1 = target.sample_tree.query(model_v, k=1, distance_upper_bound=bound)
        j1 = np.append(target.samples, 0)[j1]  # the miss index len(samples) -> any vertex (dropped below)
    ok1 = np.isfinite(d1)
    ok1[ok1] = np.einsum("ij,ij->i", target.normals[j1[ok1]], model_n[ok1]) > cos_min
    n1 = target.normals[np.where(ok1, j1, 0)]
    samples = target.samples[:n_scan]
    p = target.vertices[samples]
    d2, i2 = cKDTree(model_v).query(p, k=1, distance_upper_bound=bound)
    ok2 = np.isfinite(d2)
    ok2[ok2] = np.einsum("ij,ij->i", model_n[i2[ok2]], target.normals[samples[ok2]]) > cos_min
    idx = np.concatenate([np.flatnonzero(ok1), i2[ok2]])
    normal = np.vstack([n1[ok1], model_n[i2[ok2]]])
    point = np.vstack([target.vertices[j1[ok1]], p[ok2]])
    dist = np.concatenate([d1[ok1], d2[ok2]])
    label = np.concatenate([np.zeros(ok1.sum(), np.int8), np.ones(ok2.sum(), np.int8)])
    w = _gm_weights(dist, c)
    # each direction weighs as much as the other, whatever the counts
    for k, count in ((0, len(model_v)), (1, len(p))):
        w[label == k] /= max(count, 1)
    return idx, normal, point, w, dist, label


def _robust_cost(model_v: np.ndarray, target: _Target, c: float) -> float:
    """Mean Geman-McClure cost of point distances, both ways (0 = perfect, 1 = nothing near)."""
    d1, _ = target.sample_tree.query(model_v, k=1, distance_upper_bound=10.0 * c)
    d2, _ = cKDTree(model_v).query(target.vertices[target.samples], k=1, distance_upper_bound=10.0 * c)
    rho = lambda d: 1.0 - c * c / (np.minimum(d, 1e3) ** 2 + c * c)  # noqa: E731 - misses (inf) cost 1
    return float(0.5 * (rho(d1).mean() + rho(d2).mean()))


# ------------------------------------------------------------------ similarity-only ICP (heading search)
def _similarity_icp(model: _Model, target: _Target, state: _State, config: FitConfig, iterations: int,
                    robust_mm: tuple[float, float]) -> _State:
    """Rotation, translation and scale of the fixed mean body (rest pose) onto the scan, robust ICP."""
    ids = model.heading_ids
    x, nx = model.mean[ids], model.mean_normals[ids]
    state = state.copy()
    for it in range(iterations):
        c = robust_mm[0] * (robust_mm[1] / robust_mm[0]) ** (it / max(iterations - 1, 1)) * MM
        y = state.place(x)
        ny = nx @ state.rotation.T
        idx, nrm, pt, w, _, _ = _pairs(y, ny, target, c, config.normal_agreement, fine=False,
                                       n_scan=config.heading_scan_samples)
        a = y[idx] - state.translation
        r = np.einsum("ij,ij->i", nrm, y[idx] - pt)
        jac = np.hstack([nrm, np.cross(a, nrm), np.einsum("ij,ij->i", a, nrm)[:, None]])  # t, omega, log s
        lhs = (jac * w[:, None]).T @ jac
        lhs += config.damping * np.diag(np.diag(lhs)) + 1e-12 * np.eye(7)
        step = -np.linalg.solve(lhs, (jac * w[:, None]).T @ r)
        _apply_placement(state, step[:3], step[3:6], step[6])
    return state


def _apply_placement(state: _State, dt: np.ndarray, omega: np.ndarray, dlog_s: float, max_angle: float = 0.3) -> None:
    angle = np.linalg.norm(omega)
    if angle > max_angle:
        omega = omega * (max_angle / angle)
    turn = rodrigues(omega)
    # the step turns about the current translation: y' = turn (y - t) + t + dt
    state.rotation = turn @ state.rotation
    state.translation = state.translation + dt
    state.log_scale = float(state.log_scale + np.clip(dlog_s, -0.1, 0.1))


def _principal_heading(target: _Target) -> float:
    """Angle (rad) about +Z of the scan's longest horizontal principal axis: the heading starts are taken
    relative to it, so a scan turned about the vertical gets the same starts relative to the body."""
    xy = target.vertices[target.samples, :2]
    xy = xy - xy.mean(axis=0)
    w, v = np.linalg.eigh(xy.T @ xy)
    major = v[:, np.argmax(w)]
    return float(np.arctan2(major[1], major[0]))  # the sign does not matter: the starts repeat every 45 deg


def _initial_state(model: _Model, target: _Target, heading: float, t: int) -> _State:
    """The mean body turned by ``heading`` about +Z, scaled to the scan's height, on its floor and centre."""
    v = target.vertices
    scale = float(np.ptp(v[:, 2])) / model.stature
    rot = _rot_z(heading)
    placed = scale * model.mean @ rot.T
    w_m = model.area / model.area.sum()
    w_s = np.ones(len(target.samples)) / len(target.samples)
    centre = w_s @ v[target.samples] - w_m @ placed
    trans = np.array([centre[0], centre[1], v[:, 2].min() - placed[:, 2].min()])
    return _State(rot, float(np.log(scale)), trans, np.zeros(t), np.zeros((model.asset.n_joints, 3)))


# ------------------------------------------------------------------ the full fit (placement, shape, pose)
def _fit_stage(model: _Model, target: _Target, state: _State, config: FitConfig, *, ids: np.ndarray | None,
               n_shape: int, dof_mask: np.ndarray, iterations: int, robust: tuple[float, float],
               landmarks: np.ndarray | None = None) -> _State:
    """Damped Gauss-Newton over placement, the first ``n_shape`` components and the DOFs in ``dof_mask``
    (J, 3), ``iterations`` steps with the robust scale going from ``robust[0]`` to ``robust[1]`` mm."""
    asset = model.asset
    state = state.copy()
    dof_j, dof_c = np.nonzero(dof_mask)
    n_dof = len(dof_j)
    n_p = 7 + n_shape + n_dof
    surface_ids = np.arange(asset.n_vertices) if ids is None else np.asarray(ids)
    vid = surface_ids
    if landmarks is not None:
        lm_faces = model.faces[asset.landmark_faces]  # (L, 3) vertex ids
        lm_bary = asset.landmark_barycentrics.astype(np.float64)
        vid = np.union1d(surface_ids, lm_faces.ravel())
    surf = np.searchsorted(vid, surface_ids)  # rows of the posed set that carry surface terms
    prior = np.zeros(n_p)
    prior[6] = 1.0 / config.scale_prior ** 2
    prior[7:7 + n_shape] = 1.0  # |b|^2, b in sigma
    prior[7 + n_shape:] = 1.0 / np.radians(config.pose_prior_deg) ** 2
    prior[7 + n_shape:][model.twist[dof_j, dof_c]] = 1.0 / np.radians(config.twist_prior_deg) ** 2
    data = config.data_weight / (config.shape_noise_mm * MM) ** 2
    for it in range(iterations):
        c = robust[0] * (robust[1] / robust[0]) ** (it / max(iterations - 1, 1)) * MM
        b = state.shape[:n_shape] if n_shape else None
        ps = model.jac.pose(b, state.pose, vid)
        rest_normals = geometry.vertex_normals(asset.shaped_vertices(b) if n_shape else model.mean, model.faces)
        nx = np.einsum("nab,nb->na", ps.blended_rot, rest_normals[vid])
        nx /= np.linalg.norm(nx, axis=1, keepdims=True)
        y = state.place(ps.vertices)
        ny = nx @ state.rotation.T
        idx_s, nrm, pt, w, _, _ = _pairs(y[surf], ny[surf], target, c, config.normal_agreement, fine=ids is None)
        idx = surf[idx_s]
        r = np.einsum("ij,ij->i", nrm, y[idx] - pt)
        # per vertex: H_i = sum w f f^T, h_i = sum w f r (one 3x3 block per vertex used)
        used, inv = np.unique(idx, return_inverse=True)
        h_mat = np.zeros((len(used), 3, 3))
        np.add.at(h_mat, inv, w[:, None, None] * nrm[:, :, None] * nrm[:, None, :])
        h_vec = np.zeros((len(used), 3))
        np.add.at(h_vec, inv, (w * r)[:, None] * nrm)
        g = _vertex_jacobian(ps, state, used, n_shape, dof_j, dof_c, y)  # (u, 3, P)
        hg = h_mat @ g
        lhs = data * np.einsum("uap,uaq->pq", g, hg)
        rhs = data * np.einsum("uap,ua->p", g, h_vec)
        if landmarks is not None:
            pos = np.searchsorted(vid, lm_faces)  # (L, 3) rows of the posed set
            g_lm = np.einsum("lc,lcap->lap", lm_bary, _vertex_jacobian(ps, state, pos.ravel(), n_shape, dof_j, dof_c, y)
                             .reshape(len(lm_bary), 3, 3, n_p))
            r_lm = np.einsum("lc,lca->la", lm_bary, y[pos]) - landmarks
            w_lm = config.landmark_weight * data / len(landmarks)
            lhs += w_lm * np.einsum("lap,laq->pq", g_lm, g_lm)
            rhs += w_lm * np.einsum("lap,la->p", g_lm, r_lm)
        x_now = np.concatenate([np.zeros(6), [state.log_scale], state.shape[:n_shape], state.pose[dof_j, dof_c]])
        lhs += np.diag(prior)
        rhs += prior * x_now
        lhs += config.damping * np.diag(np.diag(lhs)) + 1e-9 * np.eye(n_p)
        step = -np.linalg.solve(lhs, rhs)
        _apply_placement(state, step[:3], step[3:6], step[6])
        if n_shape:
            state.shape[:n_shape] += step[7:7 + n_shape]
        if n_dof:
            d = np.clip(step[7 + n_shape:], -0.3, 0.3)
            state.pose[dof_j, dof_c] = np.clip(state.pose[dof_j, dof_c] + d, model.limits[dof_j, dof_c, 0],
                                               model.limits[dof_j, dof_c, 1])
    return state


def _vertex_jacobian(ps, state: _State, rows: np.ndarray, n_shape: int, dof_j: np.ndarray, dof_c: np.ndarray,
                     y: np.ndarray) -> np.ndarray:
    """(u, 3, P) d y / d params of posed-set rows ``rows``: translation, rotation increment, log scale,
    shape, DOFs."""
    s, rot = state.scale, state.rotation
    a = y[rows] - state.translation
    n = len(rows)
    out = np.zeros((n, 3, 7 + n_shape + len(dof_j)))
    out[:, :, :3] = np.eye(3)
    # d(turn(omega) a)/d omega = -[a]x
    out[:, 0, 4], out[:, 0, 5] = a[:, 2], -a[:, 1]
    out[:, 1, 3], out[:, 1, 5] = -a[:, 2], a[:, 0]
    out[:, 2, 3], out[:, 2, 4] = a[:, 1], -a[:, 0]
    out[:, :, 6] = a
    if n_shape:
        out[:, :, 7:7 + n_shape] = s * np.einsum("ab,nbt->nat", rot, ps.d_shape[rows][:, :, :n_shape])
    if len(dof_j):
        axes = ps.axes[dof_j, :, dof_c]  # (D, 3) world axis of each DOF
        u = np.swapaxes(ps.u[rows][:, :, dof_j], 1, 2)  # (n, D, 3)
        dv = np.cross(axes[None], u)  # (n, D, 3)
        out[:, :, 7 + n_shape:] = s * np.einsum("ab,ndb->nad", rot, dv)
    return out


# ------------------------------------------------------------------ one scan
def _heading_deg(rotation: np.ndarray) -> float:
    left = rotation[:, 0]
    return float(np.degrees(np.arctan2(left[1], left[0])))


def _start_pose(model: _Model, start: dict) -> np.ndarray:
    pose = np.zeros((model.asset.n_joints, 3))
    for name, angles in start.items():
        if name in model.joint_names:
            j = model.joint_names.index(name)
            pose[j] = np.clip(np.radians(angles), model.limits[j, :, 0], model.limits[j, :, 1])
    return pose


def _search(model: _Model, targets: list[_Target], config: FitConfig, landmarks: np.ndarray | None,
            log: dict) -> tuple[_Target, _State]:
    """Heading search, then shape + limb pose from the pose starts; the best (target, state)."""
    asset = model.asset
    t = asset.n_components
    starts = []
    for ti, target in enumerate(targets):
        if landmarks is not None:  # one start: the mean body's landmarks onto the scan's
            s, r, tr = geometry.similarity(asset.landmarks_of(model.mean), landmarks)
            starts.append((ti, _State(r, float(np.log(s)), tr, np.zeros(t), np.zeros((asset.n_joints, 3)))))
        else:
            base = _principal_heading(target)
            starts += [(ti, _initial_state(model, target, base + 2 * np.pi * h / config.headings, t))
                       for h in range(config.headings)]
    # every start a few steps, the best few to the end (most starts of a scan converge to the same placement)
    ranked = []
    for ti, state in starts:
        state = _similarity_icp(model, targets[ti], state, config, config.heading_screen_iterations,
                                (config.robust_mm[0],) * 2)
        ranked.append((_robust_cost(state.place(model.mean[model.heading_ids]), targets[ti], config.robust_mm[1] * MM), ti, state))
    ranked.sort(key=lambda s: s[0])
    starts = []
    for _, ti, state in ranked[: config.heading_finalists]:
        state = _similarity_icp(model, targets[ti], state, config, config.heading_iterations, config.robust_mm[:2])
        starts.append((_robust_cost(state.place(model.mean[model.heading_ids]), targets[ti], config.robust_mm[1] * MM),
                       ti, state))
    starts.sort(key=lambda s: s[0])
    starts = _distinct(starts, targets)
    log["heading_search"] = [{"up": targets[ti].frame.up, "heading_deg": round(_heading_deg(st.rotation), 1),
                              "cost": round(c, 4)} for c, ti, st in starts]
    best = None
    n_shape = min(config.coarse_components, t)
    tried = []
    for rank, (_, ti, state) in enumerate(starts[: config.heading_keep]):
        pose_starts = POSE_STARTS if rank == 0 else POSE_STARTS[:1]
        for name, start in pose_starts:
            st = _size_to_shape(model, state, n_shape)
            st.pose = _start_pose(model, start)
            st = _fit_stage(model, targets[ti], st, config, ids=model.coarse_ids, n_shape=n_shape, dof_mask=model.limb,
                            iterations=config.coarse_iterations, robust=config.robust_mm[:2], landmarks=landmarks)
            v = st.place(model.jac.pose(st.shape[:n_shape], st.pose, model.coarse_ids).vertices)
            cost = _robust_cost(v, targets[ti], config.robust_mm[2] * MM)
            tried.append({"up": targets[ti].frame.up, "heading_deg": round(_heading_deg(st.rotation), 1),
                          "pose_start": name, "cost": round(cost, 4)})
            if best is None or cost < best[0]:
                best = (cost, ti, st)
    log["pose_starts"] = tried
    return targets[best[1]], best[2]


def _distinct(starts: list, targets: list[_Target], min_deg: float = 30.0) -> list:
    """``starts`` (cost, target index, state), best first, without those that ended where a better one did
    (same up axis, heading within ``min_deg``)."""
    kept = []
    for c, ti, st in starts:
        h = _heading_deg(st.rotation)
        if not any(targets[tj].frame.up == targets[ti].frame.up and abs((h - _heading_deg(sk.rotation) + 180) % 360 - 180)
                   < min_deg for _, tj, sk in kept):
            kept.append((c, ti, st))
    return kept


def _size_to_shape(model: _Model, state: _State, n_shape: int) -> _State:
    """The placement's scale turned into shape: the smallest ``b`` (first ``n_shape``) giving the same
    stature at scale 1 (a linear estimate), so that size comes from the model, not from scaling it."""
    g = model.stature_gradient[:n_shape]
    state = state.copy()
    if n_shape and g @ g > 0:
        state.shape[:n_shape] = g * (model.stature * (state.scale - 1.0)) / (g @ g)
        state.log_scale = 0.0
    return state


class _Clock:
    """Wall and CPU seconds per stage of one fit."""

    def __init__(self):
        self.t0, self.c0 = time.perf_counter(), time.process_time()
        self.last = self.c0
        self.cpu: dict[str, float] = {}

    def lap(self, stage: str) -> None:
        now = time.process_time()
        self.cpu[stage] = round(now - self.last, 4)
        self.last = now

    def totals(self) -> dict:
        return {"time_s": round(time.perf_counter() - self.t0, 4), "cpu_time_s": round(time.process_time() - self.c0, 4),
                "cpu_time_per_stage_s": self.cpu}


def fit_scan(asset: BodyAsset, scan_path: str | Path, config: FitConfig = FitConfig(),
             landmark_path: str | Path | None = None, model: _Model | None = None, scan_id: str | None = None
             ) -> FitResult:
    """Fit ``asset`` to one scan file and refine it (module docstring). ScanError for unusable input.

    ``model``: the asset prepared once for many scans (``_Model``); ``scan_id``: default the file stem."""
    clock = _Clock()
    scan_path = Path(scan_path)
    scan = load_bare_scan(scan_path, config)
    model = model or _Model(asset, config)
    landmarks_raw, lm_path = _scan_landmarks(asset, scan_path, landmark_path) if config.use_landmarks else (None, None)
    if landmarks_raw is not None:
        from .io import detect_frame

        frames = [detect_frame(scan.raw_vertices, landmarks_raw, _scheme(asset), config.units, config.up, str(scan_path))]
    else:
        frames = surface_frames(scan.raw_vertices, config.units, config.up, str(scan_path))
    rng = np.random.default_rng(config.seed)
    n = len(scan.raw_vertices)
    samples = rng.choice(n, size=min(n, config.scan_samples), replace=False, p=scan.area_weights / scan.area_weights.sum())
    targets = [_target(scan, f, samples) for f in frames]
    landmarks = frames[0].to_canonical(landmarks_raw) if landmarks_raw is not None else None
    clock.lap("load")

    log: dict = {}
    target, state = _search(model, targets, config, landmarks, log)
    clock.lap("search")
    half = config.fine_iterations // 2
    for ids, iterations, robust in ((model.coarse_ids, half, config.robust_mm[1:3]),
                                    (None, config.fine_iterations - half, config.robust_mm[2:4])):
        state = _fit_stage(model, target, state, config, ids=ids, n_shape=asset.n_components, dof_mask=model.free,
                           iterations=iterations, robust=robust, landmarks=landmarks)
    model_v = state.place(asset.evaluate(state.shape, state.pose)[0])
    clock.lap("shape_pose")

    frame, faces = target.frame, model.faces
    query = geometry.SurfaceQuery(target.vertices, scan.faces, config.threads)
    template = Template(model_v, faces, tuple(str(x) for x in asset.landmark_names), asset.landmark_faces.astype(np.int64),
                        asset.landmark_barycentrics.astype(np.float64), frame, {"fit": scan_path.stem})
    model_lm = template.landmark_positions
    hits = query.closest(model_lm if landmarks is None else landmarks)
    pin = hits.points if landmarks is None else landmarks
    bare = Scan(target.vertices, scan.faces, target.normals, scan.boundary, pin, hits.distance, frame,
                query, scan.cleaning, Path(lm_path) if lm_path else Path("(fitted)"))
    reg_config = config.registration()
    model_qa = _model_fit_qa(model, model_v, target, bare, config)
    correct = None  # the asset's landmark correction (shapemodel.landmark_bias): landmarks (L, 3) on vertices (k, 3)
    if config.landmark_correction and landmarks is None and np.any(asset.landmark_offset_array):
        correct = lambda lm, v: apply_offsets(asset, model.jac, state.shape, state.pose, state.rotation,  # noqa: E731
                                              state.scale, lm, geometry.SurfaceQuery(v, faces, config.threads))
    if config.refine:
        vertices, warped, filled, refinement, corrected = _refine(model, template, bare, target, reg_config, config,
                                                                  landmarks is not None, correct)
    else:
        vertices, warped, filled, refinement, corrected = model_v, model_v, np.zeros(len(model_v), bool), {}, False
    clock.lap("refine")
    reg_qa, _ = qa_metrics(template, vertices, warped, bare, filled, config.threads)
    landmarks_reg = landmarks_fit = template.landmarks_of(vertices)
    if correct is not None and not corrected:  # no second warp held the corrected landmarks: correct the output
        landmarks_fit = correct(landmarks_reg, vertices)
    problems = _problems(model_qa, reg_qa, state, reg_config, config)
    values = measurements(vertices, dict(zip(template.landmark_names, landmarks_fit)), model.sections,
                          DenseSurface(target.vertices, scan.faces))
    clock.lap("qa")
    qa = {
        "model_fit": model_qa, "registration": reg_qa, "search": log, "refinement": refinement,
        "frame": frame.to_dict(), "cleaning": scan.cleaning, "scan_vertices": n,
        "landmark_refinement_shift_mm": {str(nm): round(float(d / MM), 2) for nm, d in
                                         zip(asset.landmark_names, np.linalg.norm(landmarks_fit - model_lm, axis=1))},
        "landmark_correction_mm": refinement.get("warp", {}).get("second", {}).get("landmark_correction_mm") or {
            str(nm): round(float(d / MM), 2)
            for nm, d in zip(asset.landmark_names, np.linalg.norm(landmarks_fit - landmarks_reg, axis=1))},
        **clock.totals(),
    }
    return FitResult(
        scan_id=scan_id or scan_path.stem, scan_path=str(scan_path), vertices=frame.from_canonical(vertices),
        vertices_canonical=vertices, model_vertices_canonical=model_v, landmarks=frame.from_canonical(landmarks_fit),
        landmarks_canonical=landmarks_fit, frame=frame, shape=state.shape.copy(), pose=state.pose.copy(),
        rotation=state.rotation, scale=state.scale, translation=state.translation, heading_deg=_heading_deg(state.rotation),
        qa=qa, quality="flagged" if problems else "ok", problems=problems, measurements=values,
        landmark_path=str(lm_path) if lm_path else None)


def _refine(model: _Model, template: Template, scan: Scan, target: _Target, reg_config: RegistrationConfig,
            config: FitConfig, given_landmarks: bool, correct=None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict, bool]:
    """The registration's stages from the model fit: spline + control points holding the landmarks the fit
    explains (all of a landmark file's) and the hand and toe tips found on the scan (``extremal``), normal
    projection and the surface fit; then -- with every landmark of that first registration held -- a second
    warp from the model fit, normal projection and the surface fit again.
    ``correct(landmarks, vertices)``: the asset's landmark correction, applied to the landmarks the second warp
    holds. Returns (vertices, warped, filled (k,), info, whether the correction was applied)."""
    model_v, faces = template.vertices, template.faces
    model_lm = template.landmark_positions
    held = np.ones(len(model_lm), bool) if given_landmarks else _reliable(model_v, faces, model_lm, target, config)
    pins, moved = scan.landmarks, {}
    if not given_landmarks and config.extremal_radius_mm > 0:
        # the hand and toe tips at the scan's end of the hand / foot (shapemodel.extremal), held
        nearest, regions = cKDTree(model_v), np.array(list(REGIONS) + [""])
        pins, moved = extremal_landmarks(list(template.landmark_names), pins, target.vertices, target.tree,
                                         lambda pts: regions[model.region[nearest.query(pts, k=1)[1]]],
                                         config.extremal_radius_mm * MM, config.extremal_softness_mm * MM)
        held = held | np.isin(template.landmark_names, [n for n, d in moved.items() if d > 0])
    warped, warp_info = fit_warp(template, scan, reg_config, (model_lm[held], pins[held]))
    warp_info["held_landmarks"] = [n for n, h in zip(template.landmark_names, held) if h]
    warp_info["extremal_shift_mm"] = {n: round(d / MM, 2) for n, d in moved.items()}
    vertices, filled, proj_info = project_and_fit(template, warped, scan, reg_config)
    corrected = False
    if config.second_warp and not given_landmarks:  # a landmark file's landmarks are held by the first warp
        # the landmarks of that first registration (on the scan), all held, in a fresh spline from the model
        # fit: it stretches what the model left short (a foot) evenly, where the first warp's control points
        # stretch it unevenly, and it holds every landmark where the first registration found it (median
        # 4.4 mm from the truth out of sample, the model fit's 6.4 mm), so the registration between them
        # follows them (docs/fit.md, *Measured*)
        second = found = template.landmarks_of(vertices)
        if correct is not None:  # the fit's systematic landmark error, removed (shapemodel.landmark_bias)
            second, corrected = correct(found, vertices), True
        second = scan.query.closest(second).points
        warped, warp_info["second"] = fit_warp(template, scan, replace(
            reg_config, start_distance_mm=config.second_warp_start_mm, max_iterations=config.second_warp_iterations),
            (model_lm, second))
        vertices, filled, proj_info = project_and_fit(template, warped, scan, reg_config)
        if corrected:
            shift = np.linalg.norm(second - found, axis=1) / MM
            warp_info["second"]["landmark_correction_mm"] = {str(n): round(float(d), 2)
                                                              for n, d in zip(template.landmark_names, shift)}
    return vertices, warped, filled, {"warp": warp_info, "projection": proj_info}, corrected


def _reliable(model_v: np.ndarray, faces: np.ndarray, model_lm: np.ndarray, target: _Target, config: FitConfig,
              min_held: int = 8) -> np.ndarray:
    """(L,) True for landmarks around which the model fit explains the scan: the mean distance, both ways,
    over the model vertices and scan points within ``pin_radius_mm`` of the landmark is below
    ``pin_max_mm``. Fewer than ``min_held`` such landmarks (a poor fit): all are held, as fitted."""
    rng = np.random.default_rng(config.seed)
    pts = target.vertices[rng.choice(len(target.vertices), min(len(target.vertices), 10_000), replace=False)]
    d_scan = geometry.SurfaceQuery(model_v, faces, config.threads).closest(pts).distance
    d_model, _ = target.tree.query(model_v, k=1, distance_upper_bound=0.1)
    d_model = np.minimum(d_model, 0.1)
    _, nearest = cKDTree(model_v).query(pts, k=1)
    around = np.linalg.norm(model_lm[:, None, :] - model_v[None], axis=2) < config.pin_radius_mm * MM  # (L, k)
    mean = lambda d, m: (m * d).sum(axis=1) / np.maximum(m.sum(axis=1), 1)  # noqa: E731
    residual = np.maximum(mean(d_model[None], around), mean(d_scan[None], around[:, nearest]))
    held = residual < config.pin_max_mm * MM
    return held if held.sum() >= min_held else np.ones(len(model_lm), bool)


def _model_fit_qa(model: _Model, model_v: np.ndarray, target: _Target, scan: Scan, config: FitConfig) -> dict:
    """Distances of the model fit both ways (mm), the share of the scan it explains, and per body region:
    the mean distance each way (model vertices with scan surface around them -> scan; scan samples whose
    nearest model vertex is in the region -> model), the larger of the two, and the region's coverage."""
    samples = target.vertices[target.samples]
    to_model = geometry.SurfaceQuery(model_v, model.faces, config.threads).closest(samples).distance
    _, nearest = cKDTree(model_v).query(samples, k=1)
    hits = scan.query.closest(model_v)
    rim_face = scan.boundary[scan.faces].any(axis=1)
    covered = ~rim_face[hits.face_ids]  # the closest scan point is not on the rim of a hole: surface is there
    regions = {}
    for r, name in enumerate(REGIONS):
        mask = model.region == r
        cov = covered & mask
        mine = model.region[nearest] == r
        fit_to_scan = float(hits.distance[cov].mean() / MM) if cov.any() else None
        scan_to_fit = float(to_model[mine].mean() / MM) if mine.any() else None
        worst = max((x for x in (fit_to_scan, scan_to_fit) if x is not None), default=None)
        regions[name] = {"mean_mm": round(worst, 2) if worst is not None else None,
                         "fit_to_scan_mm": round(fit_to_scan, 2) if fit_to_scan is not None else None,
                         "scan_to_fit_mm": round(scan_to_fit, 2) if scan_to_fit is not None else None,
                         "coverage": round(float(cov.sum() / max(mask.sum(), 1)), 3)}
    return {
        "scan_to_fit_mm": _stats_mm(to_model), "fit_to_scan_mm": _stats_mm(hits.distance[covered]) if covered.any() else None,
        "explained_fraction": round(float((to_model < config.explained_mm * MM).mean()), 4),
        "covered_fraction": round(float(covered.mean()), 4), "regions": regions,
    }


def _stats_mm(d: np.ndarray) -> dict:
    d = np.asarray(d) / MM
    return {"mean": round(float(d.mean()), 3), "p95": round(float(np.percentile(d, 95)), 3), "max": round(float(d.max()), 3)}


def _problems(model_qa: dict, reg_qa: dict, state: _State, reg_config: RegistrationConfig, config: FitConfig) -> list[str]:
    """Why a fit is doubtful, each as a sentence (empty: the fit is good)."""
    out = []
    if model_qa["explained_fraction"] < config.qa_min_explained:
        out.append(f"the body explains only {model_qa['explained_fraction']:.0%} of the scan (points within "
                   f"{config.explained_mm:g} mm; at least {config.qa_min_explained:.0%} expected): not one standing person?")
    mean = model_qa["scan_to_fit_mm"]["mean"]
    if mean > config.qa_max_fit_mean_mm:
        out.append(f"mean scan-to-body distance {mean:.1f} mm > {config.qa_max_fit_mean_mm:g} mm")
    for name, r in model_qa["regions"].items():
        if r["coverage"] < config.qa_min_region_coverage:
            out.append(f"{name}: no scan surface for {1 - r['coverage']:.0%} of it")
        elif r["mean_mm"] is not None and r["mean_mm"] > config.qa_max_region_mm:
            out.append(f"{name}: {r['mean_mm']:.0f} mm")
    if len(state.shape):
        from scipy.stats import chi2

        norm, limit = float(np.linalg.norm(state.shape)), float(np.sqrt(chi2.ppf(config.qa_shape_quantile, len(state.shape))))
        if norm > limit:
            worst = int(np.argmax(np.abs(state.shape)))
            out.append(f"shape |b| = {norm:.1f} sigma (component {worst + 1} at {state.shape[worst]:+.1f}), outside the "
                       f"model's population (|b| <= {limit:.1f}, its {config.qa_shape_quantile:.1%})")
    out += [f"registration: {p}" for p in qa_problems(reg_qa, reg_config)]
    return out


def _scheme(asset: BodyAsset):
    """The landmark scheme of an asset's landmarks (the dev roles for head top, heels and toes)."""
    from .landmarks import DEFAULT_SCHEME, LandmarkScheme

    names = tuple(str(n) for n in asset.landmark_names)
    return LandmarkScheme(names, DEFAULT_SCHEME.head_top, DEFAULT_SCHEME.heels, DEFAULT_SCHEME.toes)


def _scan_landmarks(asset: BodyAsset, scan_path: Path, landmark_path) -> tuple[np.ndarray | None, Path | None]:
    """The scan's landmarks (L, 3) in the asset's landmark order, or (None, None) without a landmark file."""
    from .landmarks import LandmarkError, find_landmark_file, load_scan_landmarks

    try:
        path = Path(landmark_path) if landmark_path is not None else find_landmark_file(scan_path)
    except LandmarkError:
        return None, None
    points, path = load_scan_landmarks(scan_path, _scheme(asset), path)
    return points, path
