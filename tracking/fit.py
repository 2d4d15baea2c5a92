"""Per-frame fit of pose and shape to the silhouettes (seed steps 4-7).

Two kinds of residual rows, both in pixels, both with analytic Jacobians
``n^T J_proj(v) dv/dparams`` (``BodyModel.jacobian``):

- model -> image (the seed's term): at every contour-generator vertex on the model's outer outline,
  the signed distance field of the observed silhouette (``n = grad D``);
- image -> model: every sampled point of the observed contour pulls the nearest projected contour
  generator of the model along that vertex's outward image normal (point-to-line). This term brings back
  a limb that the model has hidden in front of the body, which the first term alone cannot see.

Correspondences (which vertices, which matches, which are on the outline) are chosen from a full
evaluation of the mesh and kept for ``refresh`` iterations; in between only the selected vertices are
skinned, so an iteration costs a few hundred vertices, not the whole mesh.

Solvers (``FitConfig.solver``):
- ``lm``: Levenberg-Marquardt over translation, global rotation, joint angles and shape together, with a
  robust loss (IRLS weights), joint limits (projected steps), a Gaussian prior on the shape (sigma units),
  a weak temporal prior on the pose (towards the frame's prediction) and the shape information gathered
  in earlier frames (``ShapeMemory``).
- ``seed``: Levenberg-Marquardt on the pose only, and the shape moved by the seed's
  ``delta b = sum_j F_j . e_j`` (eq. 18): the contour "forces" ``F_j`` (residual x direction, lifted to
  3D, rotated into the rest frame) projected on the PCA directions ``e_j`` at each vertex, scaled per
  component by the inverse of its diagonal curvature (a Jacobi step).
Hierarchical shape gating (seed section 3.1.2): no shape update while the global step exceeds
``gate_translation_m`` / ``gate_rotation_deg``; otherwise rows of body parts whose joint (or an ancestor)
moves by more than ``gate_joint_deg`` in this step do not inform the shape.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .body import BodyModel, PosedBody
from .cameras import Camera, CameraStack
from .contour import EdgeTopology, decimated_subset, edge_topology, face_normals, rasterise, vertex_normals
from .distance import DistanceField, FieldStack

_CLOSE3 = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))

SOLVERS = ("lm", "seed")
LOSSES = ("huber", "cauchy", "l2")
VISIBILITY = ("grid", "raster", "none")


@dataclass(frozen=True)
class FitConfig:
    """Settings of the per-frame optimisation.

    iterations: solver steps per frame (seed: 5); refresh: re-select correspondences every this many
        iterations (0 = once per frame); solver: ``lm`` or ``seed``; shape: estimate the shape.
    loss / loss_scale_px: robust loss on the residuals and its scale (pixels).
    damping: initial Levenberg-Marquardt damping (relative to the diagonal).
    shape_prior: weight of ``|b|^2`` (b in sigma) against the mean squared residual (px^2).
    pose_prior: weight of the squared pose change from the frame's prediction (rad^2, m^2 x 100).
    twist_prior: weight of the squared twist of each joint (rotation about its bone, local y), which
        silhouettes of a nearly straight limb barely show, pulling it towards the rest posture's 0.
    seed_step: step factor of the seed solver's shape update (the Jacobi step times this).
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
    shape: bool = True
    loss: str = "huber"
    loss_scale_px: float = 2.0
    damping: float = 1e-3
    shape_prior: float = 0.02
    pose_prior: float = 0.5
    twist_prior: float = 2.0
    end_prior: float = 1.0
    seed_step: float = 0.3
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
    """Residual rows chosen from one full evaluation. Per row: camera index, vertex (position in
    ``vids``), kind (0 = distance field, 1 = matched image point), target image point and unit normal
    (kind 1). ``vids`` (n,) are the vertices to skin."""

    vids: np.ndarray
    cam: np.ndarray
    row_vertex: np.ndarray
    kind: np.ndarray
    target: np.ndarray
    normal: np.ndarray


@dataclass
class Evaluation:
    """Residuals r (N,), IRLS weights (N,), 3D force directions (N, 3) and image points uv (N, 2) of the
    rows of ``corr`` at ``params``; ``rows`` (N,) = each row's vertex position in ``body.vids``."""

    params: np.ndarray
    body: PosedBody
    corr: Correspondences
    rows: np.ndarray
    r: np.ndarray
    force: np.ndarray
    weight: np.ndarray
    cost: float
    uv: np.ndarray


@dataclass
class FitResult:
    """Outcome of one frame: parameters (P,), per-camera contour error (mean |distance| px of the
    outline points; NaN = camera unused), outline points per camera, accepted steps, final cost, the
    frame's shape information (t, t) and the last evaluation (a subset of the vertices)."""

    params: np.ndarray
    contour_error: np.ndarray
    points: np.ndarray
    steps: int
    cost: float
    shape_info: np.ndarray | None
    body: PosedBody = field(repr=False, default=None)


class Fitter:
    """Fits a ``BodyModel`` to per-camera silhouettes; topology precomputed once."""

    def __init__(self, model: BodyModel, config: FitConfig = FitConfig()):
        self.model = model
        self.config = config
        self.proxy_vids, proxy_faces = decimated_subset(model.mean, model.faces, config.proxy_faces)
        self.topo: EdgeTopology = edge_topology(proxy_faces, self.proxy_vids.size)
        rest = model.mean[self.proxy_vids]
        self.proxy_rest_normals = vertex_normals(self.topo, face_normals(rest, self.topo.faces), np.arange(rest.shape[0]))
        self.lower, self.upper = model.lower_upper()
        D = model.n_dof
        self.pose_cols = np.arange(6 + D)
        self.shape_cols = np.arange(6 + D, model.n_params)
        self.angle_cols = np.arange(3, 6 + D)
        has_child = np.zeros(model.n_joints, dtype=bool)
        has_child[model.parents[model.parents >= 0]] = True
        self.rest_prior = np.zeros(model.n_params)  # per-column weight of the pull towards the rest posture
        self.rest_prior[6 + np.flatnonzero(model.dofs.axes == 1)] = config.twist_prior
        self.rest_prior[6 + np.flatnonzero(~has_child[model.dofs.joints])] += config.end_prior
        self.twist_cols = np.flatnonzero(self.rest_prior)

    # ------------------------------------------------------------- robust loss
    def weights(self, r: np.ndarray) -> np.ndarray:
        """IRLS weights (N,) of the robust loss."""
        s = self.config.loss_scale_px
        a = np.abs(r)
        if self.config.loss == "huber":
            return np.where(a <= s, 1.0, s / np.maximum(a, 1e-12))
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
    def correspondences(self, body: PosedBody, views: list[View], stack: CameraStack) -> Correspondences:
        """Rows chosen on ``body``, an evaluation on the proxy vertices (``self.proxy_vids``), for all
        cameras at once (vectorised over cameras)."""
        cfg = self.config
        topo = self.topo
        active = np.array([c for c, view in enumerate(views) if view.field is not None], dtype=int)
        if active.size == 0:
            z = np.zeros(0, int)
            return Correspondences(z, z, z, z, np.zeros((0, 2)), np.zeros((0, 2)))
        v = body.vertices
        normals = face_normals(v, topo.faces)
        # front-facing triangles per camera, then contour-generator edges and their vertices
        facing = (np.einsum("ij,ij->i", v[topo.faces[:, 0]], normals)[None, :] - stack.centres[active] @ normals.T) < 0.0
        fa = facing[:, topo.edge_faces[:, 0]]
        on = (fa != facing[:, topo.edge_faces[:, 1]]) | (topo.boundary[None, :] & fa)
        ce, ee = np.nonzero(on)
        flags = np.zeros((active.size, v.shape[0]), dtype=bool)
        flags[ce, topo.edges[ee, 0]] = True
        flags[ce, topo.edges[ee, 1]] = True
        gc, gv = np.nonzero(flags)  # rows sorted by camera
        cam = active[gc]
        uv, jp, front = stack.project_rows(v[gv], cam)
        vn = (body.blended_rot[gv] @ self.proxy_rest_normals[gv][:, :, None])[:, :, 0]  # skinned rest normals
        out2 = (jp @ vn[:, :, None])[:, :, 0]
        out2 /= np.maximum(np.sqrt((out2 * out2).sum(axis=1, keepdims=True)), 1e-12)
        bpx = cfg.border_px
        size = stack.sizes[cam]
        keep = front & (uv >= bpx).all(axis=1) & (uv <= size - 1.0 - bpx).all(axis=1)
        if cfg.visibility == "grid":
            keep &= self._outline_grid(v, active, gc, uv, out2, stack)
        elif cfg.visibility == "raster":
            keep &= self._outline_raster(v, active, gc, uv, out2, stack)
        cams, rv, kinds, tg, nm = [], [], [], [], []
        bounds = np.searchsorted(gc, np.arange(active.size + 1))
        for i, c in enumerate(active):
            lo, hi = bounds[i], bounds[i + 1]
            sel = lo + np.flatnonzero(keep[lo:hi])
            if cfg.max_points and sel.size > cfg.max_points:
                sel = sel[np.linspace(0, sel.size - 1, cfg.max_points).astype(int)]
            cams.append(np.full(sel.size, c))
            rv.append(self.proxy_vids[gv[sel]])
            kinds.append(np.zeros(sel.size, int))
            tg.append(np.zeros((sel.size, 2)))
            nm.append(out2[sel])
            q = views[c].contour
            if cfg.image_points and q is not None and len(q) and hi > lo:
                if len(q) > cfg.image_points:
                    q = q[np.linspace(0, len(q) - 1, cfg.image_points).astype(int)]
                # nearest projected contour generator (visible or not) of each observed contour point
                u = uv[lo:hi]
                d2 = (q * q).sum(axis=1)[:, None] - 2.0 * (q @ u.T) + (u * u).sum(axis=1)[None, :]
                j = np.argmin(d2, axis=1)
                ok = d2[np.arange(len(q)), j] <= cfg.match_px ** 2
                cams.append(np.full(int(ok.sum()), c))
                rv.append(self.proxy_vids[gv[lo + j[ok]]])
                kinds.append(np.ones(int(ok.sum()), int))
                tg.append(q[ok].astype(float))
                nm.append(out2[lo + j[ok]])
        rows = np.concatenate(rv)
        vids, inv = np.unique(rows, return_inverse=True)
        return Correspondences(vids, np.concatenate(cams), inv, np.concatenate(kinds), np.concatenate(tg), np.concatenate(nm))

    def _outline_grid(self, v, active, gc, uv, out2, stack, cell: float = 4.0, probe: float = 2.0) -> np.ndarray:
        """(n,) bool: contour rows on the outer outline: the cell ``probe`` cells beyond each point along
        its projected normal must not be covered by the model's vertices and face centres splatted into
        ``cell``-pixel cells (closed by one cell; ``contour.on_outline``; folds shallower than ~8 px are
        missed)."""
        covered = np.zeros(uv.shape[0], dtype=bool)
        bounds = np.searchsorted(gc, np.arange(active.size + 1))
        margin = 2.0 * probe * cell
        for i, c in enumerate(active):
            lo_r, hi_r = bounds[i], bounds[i + 1]
            if hi_r == lo_r:
                continue
            u, _ = stack.cameras[c].project(v)
            f = self.topo.faces
            u = np.concatenate([u, (u[f[:, 0]] + u[f[:, 1]] + u[f[:, 2]]) * (1.0 / 3.0)])  # + face centres
            lo = u.min(axis=0) - margin
            w, h = (np.ceil((u.max(axis=0) + margin - lo) / cell).astype(int) + 1)
            cells = ((u - lo) * (1.0 / cell)).astype(np.intp)
            grid = np.zeros((h, w), dtype=np.uint8)
            grid[cells[:, 1], cells[:, 0]] = 255
            grid = cv2.morphologyEx(grid, cv2.MORPH_CLOSE, _CLOSE3)
            p = ((uv[lo_r:hi_r] + (probe * cell) * out2[lo_r:hi_r] - lo) * (1.0 / cell)).astype(np.intp)
            inside = (p[:, 0] >= 0) & (p[:, 1] >= 0) & (p[:, 0] < w) & (p[:, 1] < h)
            cov = np.zeros(hi_r - lo_r, dtype=bool)
            cov[inside] = grid[p[inside, 1], p[inside, 0]] > 0
            covered[lo_r:hi_r] = cov
        return ~covered

    def _outline_raster(self, v, active, gc, uv, out2, stack) -> np.ndarray:
        """(n,) bool: contour rows on the outer outline by exact rasterisation (slow reference)."""
        keep = np.ones(uv.shape[0], dtype=bool)
        for i, c in enumerate(active):
            sel = np.flatnonzero(gc == i)
            uv_all, _, _ = stack.project_rows(v, np.full(v.shape[0], c), jacobian=False)
            lo = np.floor(uv[sel].min(axis=0)) - 8
            hi = np.ceil(uv[sel].max(axis=0)) + 8
            shape = (int(hi[1] - lo[1]) + 1, int(hi[0] - lo[0]) + 1)
            m = rasterise(uv_all, self.topo.faces, shape, (lo[0], lo[1]))
            p = np.clip(np.round(uv[sel] + 1.5 * out2[sel] - lo).astype(int), 0, [shape[1] - 1, shape[0] - 1])
            keep[sel] = m[p[:, 1], p[:, 0]] == 0
        return keep

    # ------------------------------------------------------------- residuals
    def residuals(self, params: np.ndarray, body: PosedBody, corr: Correspondences, stack: CameraStack,
                  fields: FieldStack, prior_cost) -> Evaluation:
        """Residuals of ``corr`` for ``body`` (evaluated at ``params`` for at least ``corr.vids``)."""
        cfg = self.config
        N = corr.cam.size
        pos = np.searchsorted(body.vids, corr.vids) if body.vids.size != corr.vids.size else np.arange(corr.vids.size)
        rows_body = pos[corr.row_vertex]
        uv, jp, _ = stack.project_rows(body.vertices[rows_body], corr.cam)
        r = np.empty(N)
        g = np.empty((N, 2))
        k0 = corr.kind == 0
        d, gd = fields.sample(uv[k0], corr.cam[k0])
        r[k0] = d
        g[k0] = gd
        k1 = ~k0
        n = corr.normal[k1]
        r[k1] = ((uv[k1] - corr.target[k1]) * n).sum(axis=1)
        g[k1] = n
        force = (jp * g[:, :, None]).sum(axis=1)
        scale = np.where(k0, 1.0, cfg.image_weight)
        w = self.weights(r) * scale / max(N, 1)
        cost = float((self.rho(r) * scale).sum() / max(N, 1)) + prior_cost(params)
        return Evaluation(params, body, corr, rows_body, r, force, w, cost, uv)

    # ------------------------------------------------------------- gating
    def shape_row_mask(self, step: np.ndarray, vids: np.ndarray) -> np.ndarray | None:
        """(N,) bool rows allowed to inform the shape for a pose ``step`` (P,), or None for no shape update."""
        cfg = self.config
        m = self.model
        if cfg.gate_translation_m is not None and np.linalg.norm(step[:3]) > cfg.gate_translation_m:
            return None
        if cfg.gate_rotation_deg is not None and np.degrees(np.linalg.norm(step[3:6])) > cfg.gate_rotation_deg:
            return None
        if cfg.gate_joint_deg is None or m.n_dof == 0:
            return np.ones(vids.size, dtype=bool)
        moved = np.zeros(m.n_joints, dtype=bool)
        big = np.abs(step[6:6 + m.n_dof]) > np.radians(cfg.gate_joint_deg)
        moved[m.dofs.joints[big]] = True
        disabled = m.descendants[moved].any(axis=0)  # a moved joint disables itself and its children
        return ~disabled[m.dominant_joint[vids]]

    # ------------------------------------------------------------- the fit
    def fit(self, views: list[View], params0: np.ndarray, memory: ShapeMemory | None = None,
            shape: bool | None = None, iterations: int | None = None, prediction: np.ndarray | None = None) -> FitResult:
        """Fit one frame from ``params0`` (P,). ``shape`` overrides ``config.shape`` (frozen shape);
        ``prediction`` (P,) is the pose the temporal prior pulls towards (default ``params0``)."""
        cfg = self.config
        m = self.model
        do_shape = (cfg.shape if shape is None else shape) and m.n_shape > 0
        n_iter = cfg.iterations if iterations is None else iterations
        sc = self.shape_cols
        ac = self.angle_cols
        lam = cfg.shape_prior
        x = np.clip(np.asarray(params0, float), self.lower, self.upper)
        pred = x.copy() if prediction is None else np.asarray(prediction, float)
        pose_w = np.zeros(m.n_params)
        pose_w[ac] = cfg.pose_prior
        pose_w[:3] = cfg.pose_prior * 100.0  # 10 cm ~ 1 rad

        tw = self.twist_cols

        def prior_cost(p):
            e = p - pred
            c = 0.5 * float((pose_w * e * e)[: 6 + m.n_dof].sum()) + 0.5 * float((self.rest_prior[tw] * p[tw] * p[tw]).sum())
            if m.n_shape:
                b = p[sc]
                c += 0.5 * lam * float(b @ b)
                if memory is not None and do_shape:
                    eb = b - memory.mean
                    c += 0.5 * float(eb @ memory.info @ eb)
            return c

        proxy = self.proxy_vids
        stack = CameraStack([v.camera for v in views])
        fields = FieldStack([v.field for v in views])
        body = m.evaluate(x, proxy)
        corr = self.correspondences(body, views, stack)
        ev = self.residuals(x, body, corr, stack, fields, prior_cost)
        mu = cfg.damping
        steps = 0
        shape_info = None
        for it in range(n_iter):
            if ev.r.size < 8:
                break
            Jr = m.jacobian(ev.body, ev.rows, ev.force, with_shape=do_shape, seed_shape=cfg.solver == "seed")
            step, info = self._step(ev, Jr, mu, do_shape, memory, pose_w, pred)
            x_new = np.clip(x + step, self.lower, self.upper)
            refresh = cfg.refresh and (it + 1) % cfg.refresh == 0 and it + 1 < n_iter
            body_new = m.evaluate(x_new, proxy if refresh else corr.vids)
            ev_new = self.residuals(x_new, body_new, corr, stack, fields, prior_cost)
            if ev_new.cost <= ev.cost:
                x, ev, body = x_new, ev_new, body_new
                mu = max(mu / 3.0, 1e-7)
                steps += 1
                shape_info = info
            else:
                mu *= 8.0
            if refresh:
                if body.vids.size != proxy.size:
                    body = m.evaluate(x, proxy)
                corr = self.correspondences(body, views, stack)
                ev = self.residuals(x, body, corr, stack, fields, prior_cost)
        err, pts = self.contour_error(ev, views)
        return FitResult(x, err, pts, steps, ev.cost, shape_info if do_shape else None, ev.body)

    def contour_error(self, ev: Evaluation, views: list[View]) -> tuple[np.ndarray, np.ndarray]:
        """Per camera the symmetric contour error (px; NaN = camera unused) and the outline points used:
        the mean of |distance field| at the model's outline points and of each observed contour sample's
        distance to the model outline (along the nearest outline point's normal, no cut-off)."""
        err = np.full(len(views), np.nan)
        pts = np.zeros(len(views), dtype=int)
        for c, view in enumerate(views):
            sel = np.flatnonzero((ev.corr.cam == c) & (ev.corr.kind == 0))
            pts[c] = sel.size
            if sel.size == 0:
                continue
            to_image = float(np.abs(ev.r[sel]).mean())
            q = view.contour
            if q is None or len(q) == 0:
                err[c] = to_image
                continue
            if len(q) > 200:
                q = q[np.linspace(0, len(q) - 1, 200).astype(int)]
            u = ev.uv[sel]
            d2 = (q * q).sum(axis=1)[:, None] - 2.0 * (q @ u.T) + (u * u).sum(axis=1)[None, :]
            j = np.argmin(d2, axis=1)
            along = np.abs(((q - u[j]) * ev.corr.normal[sel][j]).sum(axis=1))
            to_model = float(np.minimum(along, np.sqrt(np.maximum(d2[np.arange(len(q)), j], 0.0))).mean())
            err[c] = 0.5 * (to_image + to_model)
        return err, pts

    def _step(self, ev: Evaluation, Jr: np.ndarray, mu: float, do_shape: bool,
              memory: ShapeMemory | None, pose_w: np.ndarray, pred: np.ndarray):
        """One damped Gauss-Newton step (P,) and this frame's shape information (t, t) (or None)."""
        cfg = self.config
        m = self.model
        P = m.n_params
        sc = self.shape_cols
        lam = cfg.shape_prior
        x = ev.params
        b = x[sc]
        w = ev.weight

        # normal equations of all columns once; pose-only and gated systems are derived from them
        Jw = Jr * w[:, None]
        H_all = Jr.T @ Jw
        g_all = Jw.T @ ev.r
        n_pose = self.pose_cols.size

        def solve(H_data, g_data, with_shape):
            n = P if with_shape else n_pose
            H = H_data[:n, :n].copy()
            g = g_data[:n].copy()
            H[np.arange(n_pose), np.arange(n_pose)] += pose_w[:n_pose]
            g[:n_pose] += pose_w[:n_pose] * (x[:n_pose] - pred[:n_pose])
            tw = self.twist_cols
            H[tw, tw] += self.rest_prior[tw]
            g[tw] += self.rest_prior[tw] * x[tw]
            if with_shape:
                H[n_pose:, n_pose:] += lam * np.eye(P - n_pose) + (memory.info if memory is not None else 0.0)
                g[n_pose:] += lam * b + (memory.info @ (b - memory.mean) if memory is not None else 0.0)
            H[np.diag_indices_from(H)] *= 1.0 + mu
            H[np.diag_indices_from(H)] += 1e-9
            out = np.zeros(P)
            out[:n] = -np.linalg.solve(H, g)
            return out

        info = None
        if not do_shape:
            return solve(H_all, g_all, False), None
        # the pose correction with the shape held decides which rows may inform the shape (gating)
        pose_step = solve(H_all, g_all, False)
        rows = self.shape_row_mask(pose_step, ev.corr.vids[ev.corr.row_vertex])
        if rows is None or not rows.any():
            return pose_step, None
        H, g = H_all, g_all
        if not rows.all():  # remove the shape columns' share of the gated rows
            off = ~rows
            Jo, Jwo = Jr[off], Jw[off]
            Ho = Jo[:, sc].T @ Jwo
            H = H_all.copy()
            H[sc, :] -= Ho
            H[:, sc] -= Ho.T
            H[np.ix_(sc, sc)] += Jo[:, sc].T @ Jwo[:, sc]
            g = g_all.copy()
            g[sc] -= Jwo[:, sc].T @ ev.r[off]
        info = H[np.ix_(sc, sc)].copy()
        if cfg.solver == "lm":
            step = solve(H, g, True)
        else:
            step = pose_step
            curv = np.diag(info) + lam
            step[sc] = -cfg.seed_step * (g[sc] + lam * b) / curv  # sum_j F_j . e_j, F_j = -w_j r_j n_j (Jacobi step)
        return step, info
