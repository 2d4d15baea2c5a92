"""Per-frame fit of pose and shape to the silhouettes (Tarumi et al., steps 4-7).

Two kinds of residual rows, both in pixels, both with analytic Jacobians
``n^T J_proj(v) dv/dparams`` (``BodyModel.jacobian``):

- model -> image (Tarumi et al.'s term): at every contour-generator vertex on the model's outer outline,
  the signed distance field of the observed silhouette (``n = grad D``);
- image -> model: every sampled point of the observed contour pulls the nearest projected contour
  generator of the model along that vertex's outward image normal (point-to-line). This term brings back
  a limb that the model has hidden in front of the body, which the first term alone cannot see.

Correspondences (which vertices, which matches, which are on the outline) are chosen on the decimated
proxy mesh and kept for ``refresh`` iterations; in between only the few hundred vertices of the residual
rows are skinned (their skinning data gathered once per selection, ``VertexSet``), one compiled kernel
gives their residuals and forces (``kernels.contour_residuals``), and one symmetric product (BLAS ``syrk``)
the normal equations.

Solvers (``FitConfig.solver``):
- ``lm``: Levenberg-Marquardt over translation, global rotation, joint angles and shape together, with a
  robust loss (IRLS weights), joint limits (projected steps), a Gaussian prior on the shape (sigma units),
  a weak temporal prior on the pose (towards the frame's prediction) and the shape information gathered
  in earlier frames (``ShapeMemory``).
- ``paper``: Levenberg-Marquardt on the pose only, and the shape moved by Tarumi et al.'s
  ``delta b = sum_j F_j . e_j`` (eq. 18): the contour "forces" ``F_j`` (residual x direction, lifted to
  3D, rotated into the rest frame) projected on the PCA directions ``e_j`` at each vertex, scaled per
  component by the inverse of its diagonal curvature (a Jacobi step).
Hierarchical shape gating (Tarumi et al., section 3.1.2): no shape update while the global step exceeds
``gate_translation_m`` / ``gate_rotation_deg``; otherwise rows of body parts whose joint (or an ancestor)
moves by more than ``gate_joint_deg`` in this step do not inform the shape.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.linalg.blas import dsyrk

from formats.mesh import vertex_normals

from .body import BodyModel, Kinematics, PosedBody, VertexSet
from .cameras import Camera, CameraStack, RowCameras
from .contour import EdgeTopology, decimated_subset, edge_topology, on_outline, rasterise
from .distance import DistanceField, FieldStack
from .kernels import contour_residuals, generator_flags, generator_rows, nearest_points


SOLVERS = ("lm", "paper")
LOSSES = ("huber", "cauchy", "l2")
VISIBILITY = ("grid", "raster", "none")


@dataclass(frozen=True)
class FitConfig:
    """Settings of the per-frame optimisation.

    Whether the shape is estimated is not a setting of the fit: ``TrackConfig.shape`` owns it and the
    tracker passes it to every ``Fitter.fit`` call (``shape=``), since it changes within a sequence
    (pose-only starts, a frozen shape).

    iterations: solver steps per frame (Tarumi et al.: 5); refresh: re-select correspondences every this many
        iterations (0 = once per frame); solver: ``lm`` or ``paper``.
    loss / loss_scale_px: robust loss on the residuals and its scale (pixels).
    damping: initial Levenberg-Marquardt damping (relative to the diagonal).
    shape_prior: weight of ``|b|^2`` (b in sigma) against the mean squared residual (px^2).
    pose_prior: weight of the squared pose change from the frame's prediction (rad^2, m^2 x 100).
    twist_prior: weight of the squared twist of each joint (rotation about its bone, local y), which
        silhouettes of a nearly straight limb barely show, pulling it towards the rest posture's 0.
    paper_step: step factor of the paper solver's shape update (the Jacobi step times this).
    end_prior: the same for the DOFs of end joints (no child: wrists, ankles, head), whose small body
        parts give few contour points.
    max_points: model outline points per camera (evenly subsampled; 0 = all).
    image_points: observed contour samples per camera for the image -> model term (0 = off);
        image_weight: weight of those rows; match_px: matches farther than this are dropped.
    visibility: how outline points are told from interior folds: ``grid`` (coarse splatted coverage,
        fast), ``raster`` (exact rasterisation, slow), ``none``.
    proxy_faces: contour generators and visibility come from a decimated copy of the mesh with about this
        many faces on a subset of its own vertices (0 = the full mesh); residual rows stay exact.
    border_px: points projecting closer than this to the image border are left out.
    gate_*: hierarchical shape gating thresholds (metres, degrees); None disables that gate.
    """

    iterations: int = 5
    refresh: int = 2
    solver: str = "lm"
    loss: str = "huber"
    loss_scale_px: float = 2.0
    damping: float = 1e-3
    shape_prior: float = 0.02
    pose_prior: float = 0.5
    twist_prior: float = 2.0
    end_prior: float = 1.0
    paper_step: float = 0.3
    max_points: int = 100
    image_points: int = 60
    image_weight: float = 1.0
    match_px: float = 80.0
    visibility: str = "grid"
    proxy_faces: int = 2000
    border_px: float = 2.0
    gate_translation_m: float | None = 0.02
    gate_rotation_deg: float | None = 4.0
    gate_joint_deg: float | None = 4.0

    def __post_init__(self):
        if self.solver not in SOLVERS:
            raise ValueError(f"unknown solver {self.solver!r}; expected one of {', '.join(SOLVERS)}")
        if self.loss not in LOSSES:
            raise ValueError(f"unknown loss {self.loss!r}; expected one of {', '.join(LOSSES)}")
        if self.visibility not in VISIBILITY:
            raise ValueError(f"unknown visibility {self.visibility!r}; expected one of {', '.join(VISIBILITY)}")
        if self.iterations < 0 or self.refresh < 0:
            raise ValueError("iterations and refresh must be >= 0")


def evenly(n: int, k: int) -> np.ndarray:
    """k indices (k,) spread evenly over range(n), first and last included (k <= n, k >= 2)."""
    return np.arange(k) * (n - 1) // (k - 1)


@dataclass
class View:
    """One camera's observation in a frame: the camera, the silhouette's distance field and sampled
    contour points (n, 2) (None / empty = no silhouette in this camera)."""

    camera: Camera
    field: DistanceField | None
    contour: np.ndarray | None = None


@dataclass
class ShapeMemory:
    """Shape information carried across frames: ``(b - mean)^T info (b - mean) / 2`` joins each fit.

    decay: factor applied to ``info`` per frame (forgetting); 0 keeps no memory.
    """

    mean: np.ndarray
    info: np.ndarray
    decay: float = 0.9

    @classmethod
    def empty(cls, n: int, decay: float = 0.9) -> ShapeMemory:
        return cls(np.zeros(n), np.zeros((n, n)), decay)

    def update(self, b: np.ndarray, info: np.ndarray | None) -> None:
        self.info = self.decay * self.info + (0.0 if info is None else info)
        self.mean = np.asarray(b, float).copy()


@dataclass
class Correspondences:
    """Residual rows chosen on one evaluation of the proxy mesh, ordered by kind: rows ``[0, n_field)``
    read the distance field at a model outline vertex, the others pull the model vertex matched to an
    observed contour point along its image normal (point to line).

    vertices: the model vertex of each row (N,); cam (N,) camera index; target (N, 2) observed point
    (image rows; zero for field rows); normal (N, 2) the vertex's unit outward image normal;
    row_weight (N,) 1 (field rows) or ``image_weight``, over N; cameras: the cameras of the rows.
    """

    vertices: VertexSet
    cam: np.ndarray
    n_field: int
    target: np.ndarray
    normal: np.ndarray
    row_weight: np.ndarray
    cameras: RowCameras

    @property
    def size(self) -> int:
        return int(self.cam.size)


@dataclass
class Evaluation:
    """Residuals r (N,), IRLS weights (N,), 3D force directions (N, 3) (``J_proj^T`` of each row's image
    direction) and image points uv (N, 2) of the rows of ``corr`` at ``params``; ``body`` holds the
    rows' posed vertices."""

    params: np.ndarray
    body: PosedBody
    corr: Correspondences
    r: np.ndarray
    force: np.ndarray
    weight: np.ndarray
    cost: float
    uv: np.ndarray


@dataclass
class NormalEquations:
    """Jacobian (N, P), the IRLS weights (N,), and ``J^T W J`` (P, P), ``J^T W r`` (P,)."""

    J: np.ndarray
    w: np.ndarray
    H: np.ndarray
    g: np.ndarray


@dataclass
class Priors:
    """The quadratic terms joining the data cost of one frame: the pose's pull towards the frame's
    prediction ``pred`` (``pose_w`` per column), twists and end joints towards the rest posture
    (``rest_w``), the Gaussian prior on the shape (``shape_w``, sigma units) and the shape information
    of earlier frames (``memory``, None = unused). Columns ``[n_pose, P)`` are the shape."""

    pred: np.ndarray
    pose_w: np.ndarray
    rest_w: np.ndarray
    shape_w: float
    memory: ShapeMemory | None
    n_pose: int

    def cost(self, x: np.ndarray) -> float:
        e = x - self.pred
        b = x[self.n_pose:]
        c = float(self.pose_w @ (e * e) + self.rest_w @ (x * x) + self.shape_w * (b @ b))
        if self.memory is not None:
            eb = b - self.memory.mean
            c += float(eb @ self.memory.info @ eb)
        return 0.5 * c

    def add(self, H: np.ndarray, g: np.ndarray, x: np.ndarray) -> None:
        """Add the priors to the first n columns' system ``H`` (n, n), ``g`` (n,) in place (n = n_pose
        or P)."""
        n = H.shape[0]
        H.flat[:: n + 1] += self.pose_w[:n] + self.rest_w[:n]
        g += self.pose_w[:n] * (x[:n] - self.pred[:n]) + self.rest_w[:n] * x[:n]
        if n > self.n_pose:
            b = x[self.n_pose:]
            Hs = H[self.n_pose:, self.n_pose:]
            Hs.flat[:: Hs.shape[0] + 1] += self.shape_w
            g[self.n_pose:] += self.shape_w * b
            if self.memory is not None:
                Hs += self.memory.info
                g[self.n_pose:] += self.memory.info @ (b - self.memory.mean)


@dataclass
class FitResult:
    """Outcome of one frame: parameters (P,), per-camera contour error (mean |distance| px of the
    outline points; NaN = camera unused), outline points per camera, accepted steps, iterations run,
    final cost and the frame's shape information (t, t) (or None)."""

    params: np.ndarray
    contour_error: np.ndarray
    points: np.ndarray
    steps: int
    iterations: int
    cost: float
    shape_info: np.ndarray | None


def _same(cached: tuple | None, objects: list) -> bool:
    """Whether ``cached[0]`` holds the very objects of ``objects``, in order."""
    return cached is not None and len(cached[0]) == len(objects) and all(a is b for a, b in zip(cached[0], objects))


class Fitter:
    """Fits a ``BodyModel`` to per-camera silhouettes; topology and skinning data precomputed once."""

    def __init__(self, model: BodyModel, config: FitConfig = FitConfig()):
        self.model = model
        self.config = config
        self.proxy_vids, proxy_faces = decimated_subset(model.mean, model.faces, config.proxy_faces)
        self.proxy = model.vertex_set(self.proxy_vids)
        self.topo: EdgeTopology = edge_topology(proxy_faces, self.proxy_vids.size)
        self.proxy_rest_normals = vertex_normals(model.mean[self.proxy_vids], self.topo.faces)
        self.lower, self.upper = model.lower_upper()
        legs = [c[0] for c in model.roles.legs]
        self.leg_joint = model.descendants[legs].any(axis=0) if legs else np.zeros(model.n_joints, bool)  # (J,)
        L = model.layout
        self.n_pose = L.n_pose
        has_child = np.zeros(model.n_joints, dtype=bool)
        has_child[model.parents[model.parents >= 0]] = True
        self.rest_prior = np.zeros(L.size)  # per-column weight of the pull towards the rest posture
        angles = self.rest_prior[L.angles]
        angles[model.dofs.axes == 1] = config.twist_prior
        angles[~has_child[model.dofs.joints]] += config.end_prior
        self.pose_prior = np.zeros(L.size)  # per-column weight of the pull towards the prediction
        self.pose_prior[L.pose] = config.pose_prior
        self.pose_prior[L.translation] = config.pose_prior * 100.0  # 10 cm ~ 1 rad
        self._cameras: tuple | None = None  # (cameras, CameraStack) of the last views fitted
        self._fields: tuple | None = None  # (fields, FieldStack) of the last views fitted

    def stacks(self, views: list[View]) -> tuple[CameraStack, FieldStack]:
        """The ``CameraStack`` and ``FieldStack`` of ``views``, each reused while the same camera (field)
        objects are fitted again: the same cameras every frame; one frame's fields many times in the arm
        search and the orientation test (a field is never changed in place)."""
        cams = [v.camera for v in views]
        flds = [v.field for v in views]
        if not _same(self._cameras, cams):
            self._cameras = (cams, CameraStack(cams))
        if not _same(self._fields, flds):
            self._fields = (flds, FieldStack(flds))
        return self._cameras[1], self._fields[1]

    # ------------------------------------------------------------- robust loss
    def weights(self, r: np.ndarray) -> np.ndarray:
        """IRLS weights (N,) of the robust loss."""
        s = self.config.loss_scale_px
        a = np.abs(r)
        if self.config.loss == "huber":
            return np.minimum(1.0, s / np.maximum(a, 1e-12))
        if self.config.loss == "cauchy":
            return 1.0 / (1.0 + (a / s) ** 2)
        return np.ones_like(r)

    def rho(self, r: np.ndarray) -> np.ndarray:
        s = self.config.loss_scale_px
        a = np.abs(r)
        if self.config.loss == "huber":
            return np.where(a <= s, 0.5 * a * a, s * (a - 0.5 * s))
        if self.config.loss == "cauchy":
            return 0.5 * s * s * np.log1p((a / s) ** 2)
        return 0.5 * a * a

    # ------------------------------------------------------------- correspondences
    def correspondences(self, proxy: PosedBody, views: list[View], stack: CameraStack) -> Correspondences:
        """Residual rows chosen on ``proxy``, the posed proxy mesh (``self.proxy``), for all cameras at once."""
        cfg = self.config
        topo = self.topo
        v = proxy.vertices
        active = np.array([c for c, view in enumerate(views) if view.field is not None], dtype=np.intp)
        if active.size == 0:
            z = np.zeros(0, np.intp)
            return Correspondences(self.proxy.take(z), z, 0, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), stack.rows(z))
        flags = generator_flags(v, topo.faces, topo.edge_faces, topo.edges, topo.boundary, stack.centres[active])
        gc, gv = np.nonzero(flags)  # generator rows, camera by camera: position in ``active``, proxy vertex
        uv_all, front = stack.project_all(v, active)
        # pixels, outward image normals (the image direction of each skinned normal, a 1 cm step along it)
        # and which lie in front, inside the image
        uv, out, keep = generator_rows(v, proxy.blended_rot, self.proxy_rest_normals, gc, gv, active[gc], uv_all, front,
                                       *stack.lens, stack.R, stack.T, stack.sizes, float(cfg.border_px))
        if cfg.visibility == "grid":
            keep &= on_outline(uv_all, topo.faces, gc, uv, out)
        elif cfg.visibility == "raster":
            keep &= self._outline_raster(uv_all, gc, uv, out)
        # per camera: evenly spaced outline points, and its observed contour samples, each matched to the
        # nearest projected contour generator (visible or not)
        bounds = np.searchsorted(gc, np.arange(active.size + 1))
        field, image, targets = [], [], []
        for i, c in enumerate(active):
            lo, hi = bounds[i], bounds[i + 1]
            sel = lo + np.flatnonzero(keep[lo:hi])
            if cfg.max_points and sel.size > cfg.max_points:
                sel = sel[evenly(sel.size, cfg.max_points)]
            field.append(sel)
            q = views[c].contour
            if cfg.image_points and q is not None and len(q) and hi > lo:
                if len(q) > cfg.image_points:
                    q = q[evenly(len(q), cfg.image_points)]
                j, d2 = nearest_points(np.ascontiguousarray(q, dtype=np.float64), uv[lo:hi])
                ok = d2 <= cfg.match_px ** 2
                image.append(lo + j[ok])
                targets.append(q[ok])
        rows = np.concatenate(field + image) if field else np.zeros(0, np.intp)
        n_field = int(sum(f.size for f in field))
        target = np.concatenate([np.zeros((n_field, 2))] + targets).astype(np.float64)
        N = rows.size
        row_weight = np.full(N, cfg.image_weight / max(N, 1))
        row_weight[:n_field] = 1.0 / max(N, 1)
        cam = active[gc[rows]]
        return Correspondences(self.proxy.take(gv[rows]), cam, n_field, target, out[rows], row_weight, stack.rows(cam))

    def _outline_raster(self, uv_all: np.ndarray, cam: np.ndarray, uv: np.ndarray, out: np.ndarray) -> np.ndarray:
        """(n,) bool: contour points on the outer outline by exact rasterisation (slow reference)."""
        keep = np.ones(uv.shape[0], dtype=bool)
        for i in range(uv_all.shape[0]):
            sel = np.flatnonzero(cam == i)
            if sel.size == 0:
                continue
            lo = np.floor(uv[sel].min(axis=0)) - 8
            hi = np.ceil(uv[sel].max(axis=0)) + 8
            shape = (int(hi[1] - lo[1]) + 1, int(hi[0] - lo[0]) + 1)
            m = rasterise(uv_all[i], self.topo.faces, shape, (lo[0], lo[1]))
            p = np.clip(np.round(uv[sel] + 1.5 * out[sel] - lo).astype(int), 0, [shape[1] - 1, shape[0] - 1])
            keep[sel] = m[p[:, 1], p[:, 0]] == 0
        return keep

    # ------------------------------------------------------------- residuals
    def residuals(self, kin: Kinematics, corr: Correspondences, fields: FieldStack, priors: Priors) -> Evaluation:
        """Residuals of the rows ``corr`` for the skeleton ``kin``."""
        body = self.model.skin(kin, corr.vertices)
        st, rc = fields, corr.cameras.stack
        uv, r, force = contour_residuals(body.vertices, corr.cameras.cam, *rc.lens, rc.R, rc.T, st.flat, st.start, st.w, st.h,
                                         st.x0, st.y0, corr.n_field, corr.target, corr.normal)
        w = self.weights(r) * corr.row_weight
        cost = float(self.rho(r) @ corr.row_weight) + priors.cost(kin.params)
        return Evaluation(kin.params, body, corr, r, force, w, cost, uv)

    def normal_equations(self, ev: Evaluation, shape: bool) -> NormalEquations:
        """The weighted normal equations of ``ev``'s rows, by one symmetric product (BLAS ``syrk``) of
        ``W^1/2 [J r]`` with itself."""
        P = self.model.n_params
        Jr = np.empty((ev.r.size, P + 1))
        Jr[:, :P] = self.model.jacobian(ev.body, ev.force, with_shape=shape, paper_shape=self.config.solver == "paper")
        Jr[:, P] = ev.r
        M = dsyrk(1.0, (Jr * np.sqrt(ev.weight)[:, None]).T)  # upper triangle of [J r]^T W [J r], zeros below
        M += M.T
        M.flat[:: P + 2] *= 0.5
        return NormalEquations(Jr[:, :P], ev.weight, M[:P, :P], M[:P, P])

    # ------------------------------------------------------------- gating
    def shape_row_mask(self, step: np.ndarray, joints: np.ndarray) -> np.ndarray | None:
        """(N,) bool rows allowed to inform the shape for a pose ``step`` (P,), given each row's dominant
        skinning joint ``joints`` (N,), or None for no shape update."""
        cfg = self.config
        m = self.model
        L = m.layout
        if cfg.gate_translation_m is not None and np.linalg.norm(step[L.translation]) > cfg.gate_translation_m:
            return None
        if cfg.gate_rotation_deg is not None and np.degrees(np.linalg.norm(step[L.rotation])) > cfg.gate_rotation_deg:
            return None
        if cfg.gate_joint_deg is None or m.n_dof == 0:
            return np.ones(joints.size, dtype=bool)
        big = np.abs(step[L.angles]) > np.radians(cfg.gate_joint_deg)
        if not big.any():
            return np.ones(joints.size, dtype=bool)
        disabled = m.descendants[m.dofs.joints[big]].any(axis=0)  # a moved joint disables itself and its children
        return ~disabled[joints]

    # ------------------------------------------------------------- the fit
    def fit(self, views: list[View], params0: np.ndarray, memory: ShapeMemory | None = None, *, shape: bool,
            iterations: int | None = None, prediction: np.ndarray | None = None,
            legs_unseen: dict[int, float] | None = None) -> FitResult:
        """Fit one frame from ``params0`` (P,), the shape too when ``shape``; ``iterations`` (default
        ``config.iterations``); ``prediction`` (P,) is the pose the temporal prior pulls towards (default
        ``params0``); ``legs_unseen`` (view index -> image row, ``tracking.unseen``): leg contour rows of those
        views below that row are left out."""
        cfg = self.config
        m = self.model
        do_shape = shape and m.n_shape > 0
        n_iter = cfg.iterations if iterations is None else iterations
        x = np.clip(np.asarray(params0, float), self.lower, self.upper)
        priors = Priors(x.copy() if prediction is None else np.asarray(prediction, float), self.pose_prior,
                        self.rest_prior, cfg.shape_prior, memory if do_shape else None, self.n_pose)
        stack, fields = self.stacks(views)
        kin = m.kinematics(x)
        corr = self._without_legs(self.correspondences(m.skin(kin, self.proxy), views, stack), kin, views, legs_unseen)
        ev = self.residuals(kin, corr, fields, priors)
        mu = cfg.damping
        steps = it = 0
        shape_info = ne = None
        while it < n_iter and ev.r.size >= 8:
            it += 1
            if ne is None:
                ne = self.normal_equations(ev, do_shape)
            step, info = self._step(ne, ev, mu, do_shape, priors)
            x_new = np.clip(x + step, self.lower, self.upper)
            kin_new = m.kinematics(x_new)
            ev_new = self.residuals(kin_new, corr, fields, priors)
            if ev_new.cost <= ev.cost:
                x, kin, ev = x_new, kin_new, ev_new
                mu = max(mu / 3.0, 1e-7)
                steps += 1
                shape_info = info
                ne = None
            else:
                mu *= 8.0
            if cfg.refresh and it % cfg.refresh == 0 and it < n_iter:
                corr = self._without_legs(self.correspondences(m.skin(kin, self.proxy), views, stack), kin, views, legs_unseen)
                ev = self.residuals(kin, corr, fields, priors)
                ne = None
        err, pts = self.contour_error(ev, views)
        return FitResult(x, err, pts, steps, it, ev.cost, shape_info if do_shape else None)

    def contour_error(self, ev: Evaluation, views: list[View]) -> tuple[np.ndarray, np.ndarray]:
        """Per camera the symmetric contour error (px; NaN = camera unused) and the outline points used:
        the mean of |distance field| at the model's outline points and of each observed contour sample's
        distance to the model outline (along the nearest outline point's normal, no cut-off)."""
        err = np.full(len(views), np.nan)
        pts = np.zeros(len(views), dtype=int)
        n0 = ev.corr.n_field
        cams = ev.corr.cam[:n0]
        for c, view in enumerate(views):
            sel = np.flatnonzero(cams == c)
            pts[c] = sel.size
            if sel.size == 0:
                continue
            to_image = float(np.abs(ev.r[sel]).mean())
            q = view.contour
            if q is None or len(q) == 0:
                err[c] = to_image
                continue
            if len(q) > 200:
                q = q[evenly(len(q), 200)]
            u = ev.uv[sel]
            j, d2 = nearest_points(np.ascontiguousarray(q, dtype=np.float64), u)
            along = np.abs(((q - u[j]) * ev.corr.normal[sel][j]).sum(axis=1))
            to_model = float(np.minimum(along, np.sqrt(d2)).mean())
            err[c] = 0.5 * (to_image + to_model)
        return err, pts

    def _without_legs(self, corr: Correspondences, kin: Kinematics, views: list[View],
                      unseen: dict[int, float] | None) -> Correspondences:
        """``corr`` with the rows of the views in ``unseen`` whose vertex lies on a leg (skinned mostly to a
        leg joint) and is drawn below that view's row weighted 0: that silhouette lacks the legs there."""
        if not unseen:
            return corr
        rows = np.flatnonzero(np.isin(corr.cam, list(unseen)) & self.leg_joint[corr.vertices.dominant_joint])
        if rows.size == 0:
            return corr
        v = self.model.skin(kin, corr.vertices.take(rows)).vertices
        off = np.zeros(corr.size, dtype=bool)
        for c, cutoff in unseen.items():
            sel = corr.cam[rows] == c
            off[rows[sel]] = views[c].camera.project(v[sel])[0][:, 1] > cutoff
        return dataclasses.replace(corr, row_weight=np.where(off, 0.0, corr.row_weight))

    def _step(self, ne: NormalEquations, ev: Evaluation, mu: float, do_shape: bool, priors: Priors):
        """One damped Gauss-Newton step (P,) and this frame's shape information (t, t) (or None)."""
        cfg = self.config
        P = self.model.n_params
        n_pose = self.n_pose
        x = ev.params

        def solve(H_data, g_data, n):
            H = H_data[:n, :n].copy()
            g = g_data[:n].copy()
            priors.add(H, g, x)
            H.flat[:: n + 1] *= 1.0 + mu
            H.flat[:: n + 1] += 1e-9
            out = np.zeros(P)
            out[:n] = -np.linalg.solve(H, g)
            return out

        # the pose correction with the shape held decides which rows may inform the shape (gating)
        pose_step = solve(ne.H, ne.g, n_pose)
        if not do_shape:
            return pose_step, None
        rows = self.shape_row_mask(pose_step, ev.corr.vertices.dominant_joint)
        if rows is None or not rows.any():
            return pose_step, None
        H, g = ne.H, ne.g
        if not rows.all():  # remove the shape columns' share of the gated rows
            off = ~rows
            Jo = ne.J[off]
            Jwo = Jo * ne.w[off, None]
            Ho = Jo[:, n_pose:].T @ Jwo
            H = H.copy()
            H[n_pose:, :] -= Ho
            H[:, n_pose:] -= Ho.T
            H[n_pose:, n_pose:] += Jo[:, n_pose:].T @ Jwo[:, n_pose:]
            g = g.copy()
            g[n_pose:] -= Jwo[:, n_pose:].T @ ev.r[off]
        info = H[n_pose:, n_pose:].copy()
        if cfg.solver == "lm":
            return solve(H, g, P), info
        step = pose_step
        b = x[n_pose:]
        curv = np.diag(info) + cfg.shape_prior
        step[n_pose:] = -cfg.paper_step * (g[n_pose:] + cfg.shape_prior * b) / curv  # sum_j F_j . e_j, F_j = -w_j r_j n_j (Jacobi step)
        return step, info
