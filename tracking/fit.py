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

import numpy as np

from .body import BodyModel, PosedBody
from .cameras import Camera
from .contour import EdgeTopology, contour_generators, edge_topology, face_normals, on_outline, rasterise, vertex_normals
from .distance import DistanceField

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
    max_points: model outline points per camera (evenly subsampled; 0 = all).
    image_points: observed contour samples per camera for the image -> model term (0 = off);
        image_weight: weight of those rows; match_px: matches farther than this are dropped.
    visibility: how outline points are told from interior folds: ``grid`` (coarse splatted coverage,
        fast), ``raster`` (exact rasterisation, slow), ``none``.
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
    max_points: int = 200
    image_points: int = 120
    image_weight: float = 1.0
    match_px: float = 40.0
    visibility: str = "grid"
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
    """Residuals r (N,), IRLS weights (N,) and 3D force directions (N, 3) of the rows of ``corr`` at
    ``params``; ``rows`` (N,) = each row's vertex position in ``body.vids``."""

    params: np.ndarray
    body: PosedBody
    corr: Correspondences
    rows: np.ndarray
    r: np.ndarray
    force: np.ndarray
    weight: np.ndarray
    cost: float


@dataclass
class FitResult:
    """Outcome of one frame: parameters (P,), per-camera contour error (mean |distance| px of the
    outline points; NaN = camera unused), outline points per camera, accepted steps, final cost, the
    frame's shape information (t, t) and the final posed body (all vertices)."""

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
        self.topo: EdgeTopology = edge_topology(model.faces, model.n_vertices)
        self.lower, self.upper = model.lower_upper()
        D = model.n_dof
        self.pose_cols = np.arange(6 + D)
        self.shape_cols = np.arange(6 + D, model.n_params)
        self.angle_cols = np.arange(3, 6 + D)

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
    def _outline(self, body: PosedBody, cam: Camera, normals: np.ndarray, vids: np.ndarray):
        """(keep (n,) bool, uv (n, 2), outward (n, 2)) for contour generators ``vids`` seen by ``cam``."""
        uv, jp, front = cam.project_jacobian(body.vertices[vids])
        vn = vertex_normals(self.topo, normals, vids)
        out2 = np.einsum("nij,nj->ni", jp, vn)
        out2 /= np.maximum(np.linalg.norm(out2, axis=1, keepdims=True), 1e-12)
        b = self.config.border_px
        keep = front & (uv[:, 0] >= b) & (uv[:, 1] >= b) & (uv[:, 0] <= cam.width - 1 - b) & (uv[:, 1] <= cam.height - 1 - b)
        vis = self.config.visibility
        if vis != "none" and keep.any():
            uv_all, front_all = cam.project(body.vertices)
            if not front_all.all():
                return np.zeros(vids.size, bool), uv, out2
            if vis == "grid":
                keep &= on_outline(uv_all, self.topo.faces, uv, out2)
            else:
                lo = np.floor(uv.min(axis=0)) - 8
                hi = np.ceil(uv.max(axis=0)) + 8
                shape = (int(hi[1] - lo[1]) + 1, int(hi[0] - lo[0]) + 1)
                m = rasterise(uv_all, self.topo.faces, shape, (lo[0], lo[1]))
                p = np.round(uv + 1.5 * out2 - lo).astype(int)
                p = np.clip(p, 0, [shape[1] - 1, shape[0] - 1])
                keep &= m[p[:, 1], p[:, 0]] == 0
        return keep, uv, out2

    def correspondences(self, body: PosedBody, views: list[View]) -> Correspondences:
        """Rows for the full evaluation ``body`` (all vertices)."""
        cfg = self.config
        normals = face_normals(body.vertices, self.topo.faces)
        cams, rv, kinds, tg, nm = [], [], [], [], []
        for c, view in enumerate(views):
            if view.field is None:
                continue
            gen = contour_generators(body.vertices, normals, self.topo, view.camera.centre)
            if gen.size == 0:
                continue
            keep, uv, out2 = self._outline(body, view.camera, normals, gen)
            sel = np.flatnonzero(keep)
            if cfg.max_points and sel.size > cfg.max_points:
                sel = sel[np.linspace(0, sel.size - 1, cfg.max_points).astype(int)]
            cams.append(np.full(sel.size, c))
            rv.append(gen[sel])
            kinds.append(np.zeros(sel.size, int))
            tg.append(np.zeros((sel.size, 2)))
            nm.append(np.zeros((sel.size, 2)))
            q = view.contour
            if cfg.image_points and q is not None and len(q):
                if len(q) > cfg.image_points:
                    q = q[np.linspace(0, len(q) - 1, cfg.image_points).astype(int)]
                # nearest projected contour generator (visible or not) of each observed contour point
                d2 = ((q[:, None, :] - uv[None, :, :]) ** 2).sum(axis=2)
                j = np.argmin(d2, axis=1)
                ok = d2[np.arange(len(q)), j] <= cfg.match_px ** 2
                cams.append(np.full(int(ok.sum()), c))
                rv.append(gen[j[ok]])
                kinds.append(np.ones(int(ok.sum()), int))
                tg.append(q[ok].astype(float))
                nm.append(out2[j[ok]])
        if not cams:
            z = np.zeros(0, int)
            return Correspondences(z, z, z, z, np.zeros((0, 2)), np.zeros((0, 2)))
        rows = np.concatenate(rv)
        vids, inv = np.unique(rows, return_inverse=True)
        return Correspondences(vids, np.concatenate(cams), inv, np.concatenate(kinds), np.concatenate(tg), np.concatenate(nm))

    # ------------------------------------------------------------- residuals
    def residuals(self, params: np.ndarray, body: PosedBody, corr: Correspondences, views: list[View], prior_cost) -> Evaluation:
        """Residuals of ``corr`` for ``body`` (evaluated at ``params`` for at least ``corr.vids``)."""
        cfg = self.config
        N = corr.cam.size
        r = np.zeros(N)
        force = np.zeros((N, 3))
        pos = np.searchsorted(body.vids, corr.vids) if body.vids.size != corr.vids.size else np.arange(corr.vids.size)
        rows_body = pos[corr.row_vertex]
        for c, view in enumerate(views):
            sel = np.flatnonzero(corr.cam == c)
            if sel.size == 0:
                continue
            uv, jp, _ = view.camera.project_jacobian(body.vertices[rows_body[sel]])
            k0 = corr.kind[sel] == 0
            g = np.empty((sel.size, 2))
            if k0.any():
                d, gd = view.field.sample(uv[k0])
                r[sel[k0]] = d
                g[k0] = gd
            k1 = ~k0
            if k1.any():
                n = corr.normal[sel[k1]]
                r[sel[k1]] = np.einsum("ni,ni->n", uv[k1] - corr.target[sel[k1]], n)
                g[k1] = n
            force[sel] = np.einsum("nij,ni->nj", jp, g)
        scale = np.where(corr.kind == 0, 1.0, cfg.image_weight)
        w = self.weights(r) * scale / max(N, 1)
        cost = float((self.rho(r) * scale).sum() / max(N, 1)) + prior_cost(params)
        return Evaluation(params, body, corr, rows_body, r, force, w, cost)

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

        def prior_cost(p):
            e = p - pred
            c = 0.5 * float((pose_w * e * e)[: 6 + m.n_dof].sum())
            if m.n_shape:
                b = p[sc]
                c += 0.5 * lam * float(b @ b)
                if memory is not None and do_shape:
                    eb = b - memory.mean
                    c += 0.5 * float(eb @ memory.info @ eb)
            return c

        body = m.evaluate(x)
        corr = self.correspondences(body, views)
        ev = self.residuals(x, body, corr, views, prior_cost)
        mu = cfg.damping
        steps = 0
        shape_info = None
        active = np.concatenate([self.pose_cols, sc]) if (do_shape and cfg.solver == "lm") else self.pose_cols
        for it in range(n_iter):
            if ev.r.size < 8:
                break
            Jr = m.jacobian(ev.body, ev.rows, ev.force, with_shape=do_shape, seed_shape=cfg.solver == "seed")
            step, info = self._step(ev, Jr, active, mu, do_shape, memory, pose_w, pred)
            x_new = np.clip(x + step, self.lower, self.upper)
            refresh = cfg.refresh and (it + 1) % cfg.refresh == 0 and it + 1 < n_iter
            body_new = m.evaluate(x_new, None if refresh else corr.vids)
            ev_new = self.residuals(x_new, body_new, corr, views, prior_cost)
            if ev_new.cost <= ev.cost:
                x, ev, body = x_new, ev_new, body_new
                mu = max(mu / 3.0, 1e-7)
                steps += 1
                shape_info = info
            else:
                mu *= 8.0
            if refresh:
                if body.vids.size != m.n_vertices:
                    body = m.evaluate(x)
                corr = self.correspondences(body, views)
                ev = self.residuals(x, body, corr, views, prior_cost)
        final = m.evaluate(x) if ev.body.vids.size != m.n_vertices else ev.body
        err = np.full(len(views), np.nan)
        pts = np.zeros(len(views), dtype=int)
        for c in range(len(views)):
            sel = (ev.corr.cam == c) & (ev.corr.kind == 0)
            pts[c] = int(sel.sum())
            if pts[c]:
                err[c] = float(np.abs(ev.r[sel]).mean())
        return FitResult(x, err, pts, steps, ev.cost, shape_info if do_shape else None, final)

    def _step(self, ev: Evaluation, Jr: np.ndarray, active: np.ndarray, mu: float, do_shape: bool,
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

        def solve(J, cols):
            Ja = J[:, cols]
            H = Ja.T @ (Ja * w[:, None])
            g = Ja.T @ (w * ev.r)
            pc = cols[cols < 6 + m.n_dof]
            H[np.arange(pc.size), np.arange(pc.size)] += pose_w[pc]
            g[: pc.size] += pose_w[pc] * (x[pc] - pred[pc])
            if cols.size > self.pose_cols.size:  # shape columns are being solved for
                s = np.arange(pc.size, cols.size)
                H[np.ix_(s, s)] += lam * np.eye(s.size)
                g[s] += lam * b
                if memory is not None:
                    H[np.ix_(s, s)] += memory.info
                    g[s] += memory.info @ (b - memory.mean)
            H[np.diag_indices_from(H)] *= 1.0 + mu
            H[np.diag_indices_from(H)] += 1e-9
            out = np.zeros(P)
            out[cols] = -np.linalg.solve(H, g)
            return out

        info = None
        if not do_shape:
            return solve(Jr, self.pose_cols), None
        # the pose correction with the shape held decides which rows may inform the shape (gating)
        pose_step = solve(Jr, self.pose_cols)
        rows = self.shape_row_mask(pose_step, ev.corr.vids[ev.corr.row_vertex])
        if rows is None or not rows.any():
            return pose_step, None
        if cfg.solver == "lm":
            Jg = Jr
            if not rows.all():
                Jg = Jr.copy()
                Jg[np.ix_(~rows, sc)] = 0.0
            step = solve(Jg, active)
            Jb = Jr[rows][:, sc]
            info = Jb.T @ (Jb * w[rows, None])
        else:
            step = pose_step
            Jb = Jr[rows][:, sc]
            wr = w[rows]
            force_proj = Jb.T @ (wr * ev.r[rows])  # sum_j F_j . e_j with F_j = -w_j r_j n_j
            curv = np.einsum("ni,ni,n->i", Jb, Jb, wr) + lam
            step[sc] = -(force_proj + lam * b) / curv
            info = Jb.T @ (Jb * wr[:, None])
        return step, info
