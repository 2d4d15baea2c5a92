"""The statbody asset made fast to pose and differentiate: LBS with analytic vertex Jacobians.

Parameters of a tracked body (one frame):
    translation (3,) metres: the asset's ``translation`` (added after posing);
    rotation (3,) world-frame axis-angle of the whole body about the root joint (``pose[0] = O_0^T rotation``);
    angles (D,) radians: the free axis-angle components of the tracked joints (``DofSet``), each in its
        joint's rest frame exactly as in ``BodyAsset.evaluate`` (other components stay 0);
    shape (t,) standard deviations.
``BodyModel.evaluate`` reproduces ``asset.evaluate(shape, pose, translation)`` to float precision.
The Jacobian of a posed vertex uses the SO(3) left Jacobian of each joint's axis-angle, so it is exact at
any pose, not only near the rest pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from formats import BodyAsset, rodrigues

AXES = "xyz"


# ------------------------------------------------------------------ skeleton roles and DOF presets
@dataclass(frozen=True)
class SkeletonRoles:
    """Joints of an asset grouped by their role, found from the skeleton's topology and rest geometry.

    spine: root ... head (the path from the root to the highest joint); arms / legs: one chain per limb,
    from the joint attached to the spine outwards (shoulder, elbow, wrist, ... / hip, knee, ankle, ...).
    """

    spine: tuple[int, ...]
    arms: tuple[tuple[int, ...], ...]
    legs: tuple[tuple[int, ...], ...]


def skeleton_roles(asset: BodyAsset) -> SkeletonRoles:
    """Spine, arm and leg chains of ``asset`` from its joint tree and rest joint heights (+Z up)."""
    parents = asset.joint_parents
    J = asset.n_joints
    rest = asset.joints_of(asset.mean_vertices.astype(np.float64))
    children = [[] for _ in range(J)]
    for j in range(J):
        if parents[j] >= 0:
            children[parents[j]].append(j)
    root = int(np.flatnonzero(parents < 0)[0])
    top = int(np.argmax(rest[:, 2]))
    spine = [top]
    while parents[spine[-1]] >= 0:
        spine.append(int(parents[spine[-1]]))
    spine = spine[::-1]
    on_spine = set(spine)

    def subtree_size(j):
        return 1 + sum(subtree_size(c) for c in children[j])

    arms, legs = [], []
    for j in range(J):
        if j in on_spine or parents[j] not in on_spine:
            continue
        chain = [j]
        while children[chain[-1]]:
            chain.append(max(children[chain[-1]], key=subtree_size))
        (legs if rest[chain[-1], 2] < rest[root, 2] else arms).append(tuple(chain))
    return SkeletonRoles(tuple(spine), tuple(arms), tuple(legs))


@dataclass(frozen=True)
class DofSet:
    """The tracked degrees of freedom: one axis-angle component of one joint each.

    joints, axes: (D,) int joint index and local axis (0=x, 1=y, 2=z); lower, upper: (D,) limits, radians;
    names: "<joint>.<axis>" per DOF.
    """

    joints: np.ndarray
    axes: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    names: tuple[str, ...]

    @property
    def size(self) -> int:
        return int(self.joints.size)


DOF_PRESETS = ("paper", "full")


def dof_set(asset: BodyAsset, preset: str = "paper") -> DofSet:
    """DOFs of preset ``paper`` (each arm: 3 first chain joints, e.g. shoulder 3 + elbow 2 + wrist 2; each
    leg: 2, hip 3 + knee 1) or ``full`` (every non-root joint), or a comma list of joint names.

    A joint contributes its unlocked axes (``joint_dof_limits`` not [0, 0]) with the asset's limits.
    """
    roles = skeleton_roles(asset)
    root = roles.spine[0]
    if preset == "paper":
        joints = [j for c in roles.arms for j in c[:3]] + [j for c in roles.legs for j in c[:2]]
    elif preset == "full":
        joints = [j for j in range(asset.n_joints) if j != root]
    else:
        names = [n.strip() for n in preset.split(",") if n.strip()]
        joints = [asset.joint_index(n) for n in names]
        if root in joints:
            raise ValueError(f"joint {asset.joint_names[root]!r} is the root; its rotation is always tracked globally")
    limits = asset.joint_dof_limits.astype(np.float64)
    rows = [(j, a) for j in sorted(set(joints)) for a in range(3) if not (limits[j, a, 0] == 0 and limits[j, a, 1] == 0)]
    if not rows:
        raise ValueError(f"DOF preset {preset!r} selects no unlocked joint axes in this asset")
    js = np.array([r[0] for r in rows], dtype=int)
    ax = np.array([r[1] for r in rows], dtype=int)
    return DofSet(js, ax, limits[js, ax, 0], limits[js, ax, 1],
                  tuple(f"{asset.joint_names[j]}.{AXES[a]}" for j, a in rows))


def stature(asset: BodyAsset, shape: np.ndarray | None = None) -> float:
    """Standing height (m) of shape ``shape``: the vertical (+Z) extent of the rest-posture body."""
    v = asset.shaped_vertices(None if shape is None else np.asarray(shape, dtype=np.float64))
    return float(v[:, 2].max() - v[:, 2].min())


def standing_pose(asset: BodyAsset, shape: np.ndarray | None = None, arm_deg: float = 20.0) -> np.ndarray:
    """(J, 3) a neutral standing pose: the rest posture with each upper arm turned (about its local z)
    to ``arm_deg`` from vertical; legs and trunk as in the rest posture."""
    roles = skeleton_roles(asset)
    pose = np.zeros((asset.n_joints, 3))
    _, j0 = asset.evaluate(shape)
    for chain in roles.arms:
        if len(chain) < 2:
            continue
        s, e = chain[0], chain[1]
        d = j0[e] - j0[s]
        ang = np.arccos(np.clip(-d[2] / np.linalg.norm(d), -1.0, 1.0)) - np.radians(arm_deg)
        trial = np.zeros_like(pose)
        trial[s, 2] = 0.1
        _, j1 = asset.evaluate(shape, trial)
        sign = 1.0 if j1[e, 2] < j0[e, 2] else -1.0  # the direction that lowers the arm
        lo, hi = asset.joint_dof_limits[s, 2]
        pose[s, 2] = np.clip(sign * ang, lo, hi)
    return pose


# ------------------------------------------------------------------ small vector helpers
def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (..., 3) arrays (faster than np.cross for small batches)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def left_jacobian(aa: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobians (..., 3, 3) of axis-angle vectors (..., 3): R(a + d) ~ exp([J_l d]x) R(a)."""
    a = np.asarray(aa, dtype=np.float64)
    phi = np.linalg.norm(a, axis=-1)[..., None, None]
    x, y, z = a[..., 0], a[..., 1], a[..., 2]
    zero = np.zeros_like(x)
    k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(a.shape[:-1] + (3, 3))
    small = phi < 1e-6
    p = np.where(small, 1.0, phi)
    c1 = np.where(small, 0.5, (1.0 - np.cos(p)) / p**2)
    c2 = np.where(small, 1.0 / 6.0, (p - np.sin(p)) / p**3)
    return np.eye(3) + c1 * k + c2 * (k @ k)


# ------------------------------------------------------------------ the model
@dataclass
class PosedBody:
    """One evaluation of ``BodyModel``: everything the Jacobian needs.

    vids (n,): the vertices evaluated (all, or a subset); vertices (n, 3) posed, world metres; rest_vertices (n, 3); rest_joints (J, 3); rot (J, 3, 3) world
    rotation of each joint; pos (J, 3) posed joint centres; transforms (J, 3, 4) skinning transforms;
    dof_axes (D, 3) world rotation axis of each DOF; rot_axes (3, 3) rows = world axes of the global
    rotation parameters; blended_rot (n, 3, 3) skin-weighted joint rotations per vertex;
    joint_shape_term (J, 3 t): d P_j/d b - R_j d J_j/d b (posed joint centres and rest joints by shape).
    """

    vids: np.ndarray
    vertices: np.ndarray
    rest_vertices: np.ndarray
    rest_joints: np.ndarray
    rot: np.ndarray
    pos: np.ndarray
    transforms: np.ndarray
    dof_axes: np.ndarray
    rot_axes: np.ndarray
    blended_rot: np.ndarray
    joint_shape_term: np.ndarray | None


class BodyModel:
    """A ``BodyAsset`` prepared for tracking with the DOFs ``dofs`` and the first ``n_shape`` components.

    Parameter vector layout: ``[translation (3), rotation (3), angles (D), shape (n_shape)]``.
    """

    def __init__(self, asset: BodyAsset, dofs: DofSet | str = "paper", n_shape: int | None = None):
        self.asset = asset
        self.dofs = dof_set(asset, dofs) if isinstance(dofs, str) else dofs
        self.n_shape = asset.n_components if n_shape is None else int(min(n_shape, asset.n_components))
        self.n_joints = J = asset.n_joints
        self.n_vertices = k = asset.n_vertices
        u, _, vt = np.linalg.svd(asset.joint_orientations.astype(np.float64))
        self.frames = u @ vt  # (J, 3, 3) orthonormal rest frames
        self.parents = asset.joint_parents.astype(int)
        self.root = int(np.flatnonzero(self.parents < 0)[0])
        self.levels = [lv for lv in asset.joint_depth_levels]
        self.mean = asset.mean_vertices.astype(np.float64)
        self.basis = asset.shape_basis[: self.n_shape].reshape(self.n_shape, k, 3)  # (t, k, 3) per sigma
        reg = asset.joint_regressor
        self.joint_mean = np.asarray(reg @ self.mean)
        self.joint_basis = np.stack([np.asarray(reg @ self.basis[i]) for i in range(self.n_shape)]) if self.n_shape else np.zeros((0, J, 3))
        self.basis_flat = self.basis.reshape(self.n_shape, -1)
        self.joint_basis_flat = self.joint_basis.reshape(self.n_shape, -1)
        # basis per vertex as (k, 3, t) and joint basis as (J, 3, t) for Jacobian gathers
        self.basis_vt = np.ascontiguousarray(np.moveaxis(self.basis, 0, -1))
        self.joint_basis_jt = np.ascontiguousarray(np.moveaxis(self.joint_basis, 0, -1))
        self.skin_idx = asset.skin_joint_indices.astype(int)
        self.skin_w = asset.skin_joint_weights.astype(np.float64)
        self.weights = np.zeros((k, J))  # (k, J) dense skin weights
        np.add.at(self.weights, (np.arange(k)[:, None], self.skin_idx), self.skin_w)
        self.dominant_joint = self.skin_idx[np.arange(k), np.argmax(self.skin_w, axis=1)]
        # descendant mask: desc[a, j] = j is a or below a
        desc = np.eye(J, dtype=bool)
        for j in range(J):
            p = self.parents[j]
            while p >= 0:
                desc[p, j] = True
                p = self.parents[p]
        self.descendants = desc
        self.dof_membership = desc[self.dofs.joints].T.astype(np.float64)  # (J, D): joint j moves with DOF d
        self.faces = asset.faces.astype(np.int64)
        # precomputed pieces of the kinematics
        self._all_ids = np.arange(k)
        self.frames_t = np.ascontiguousarray(np.swapaxes(self.frames, -1, -2))
        self.level_parents = [(lv, self.parents[lv]) for lv in self.levels[1:]]
        self.dof_unit = np.eye(3)[self.dofs.axes]
        self.dof_parents = self.parents[self.dofs.joints]
        self.dof_frames = self.frames[self.dofs.joints]
        jb = self.joint_basis_jt
        self.joint_basis_offsets = jb - jb[np.maximum(self.parents, 0)]

    # ------------------------------------------------------------- layout
    @property
    def n_dof(self) -> int:
        return self.dofs.size

    @property
    def n_params(self) -> int:
        return 6 + self.n_dof + self.n_shape

    def split(self, params: np.ndarray):
        """(translation (3,), rotation (3,), angles (D,), shape (t,)) views of a parameter vector."""
        D = self.n_dof
        return params[:3], params[3:6], params[6:6 + D], params[6 + D:]

    def pack(self, translation, rotation, angles, shape) -> np.ndarray:
        return np.concatenate([np.asarray(translation, float).reshape(3), np.asarray(rotation, float).reshape(3),
                               np.asarray(angles, float).reshape(self.n_dof), np.asarray(shape, float).reshape(self.n_shape)])

    def lower_upper(self) -> tuple[np.ndarray, np.ndarray]:
        """(P,) parameter limits (infinite for translation, rotation and shape)."""
        lo = np.full(self.n_params, -np.inf)
        hi = np.full(self.n_params, np.inf)
        lo[6:6 + self.n_dof] = self.dofs.lower
        hi[6:6 + self.n_dof] = self.dofs.upper
        return lo, hi

    def asset_pose(self, rotation: np.ndarray, angles: np.ndarray) -> np.ndarray:
        """(J, 3) asset pose (per-joint axis-angle in rest frames) for world ``rotation`` and DOF ``angles``."""
        pose = np.zeros((self.n_joints, 3))
        pose[self.root] = self.frames[self.root].T @ np.asarray(rotation, float)
        pose[self.dofs.joints, self.dofs.axes] = angles
        return pose

    def params_from_pose(self, translation, pose, shape) -> np.ndarray:
        """Parameter vector from an asset pose (J, 3) (components outside the DOF set are dropped)."""
        pose = np.asarray(pose, float)
        rotation = self.frames[self.root] @ pose[self.root]
        return self.pack(translation, rotation, pose[self.dofs.joints, self.dofs.axes], np.asarray(shape, float)[: self.n_shape])

    # ------------------------------------------------------------- forward
    def evaluate(self, params: np.ndarray, vids: np.ndarray | None = None, shape_jacobian: bool = True) -> PosedBody:
        """Pose the body for ``params`` (P,); vertices only for ``vids`` (n,) when given (else all).

        See ``PosedBody`` for what is returned; its vertex arrays follow ``PosedBody.vids``.
        """
        params = np.asarray(params, dtype=np.float64)
        D = self.n_dof
        t, w, angles, b = params[:3], params[3:6], params[6:6 + D], params[6 + D:]
        J = self.n_joints
        ids = self._all_ids if vids is None else np.asarray(vids)
        if self.n_shape:
            if vids is None:
                v_rest = self.mean + (b @ self.basis_flat).reshape(-1, 3)
            else:
                v_rest = self.mean[ids] + self.basis_vt[ids] @ b
            j_rest = self.joint_mean + (b @ self.joint_basis_flat).reshape(J, 3)
        else:
            v_rest, j_rest = self.mean[ids], self.joint_mean
        pose = np.zeros((J, 3))
        pose[self.root] = self.frames[self.root].T @ w
        pose[self.dofs.joints, self.dofs.axes] = angles
        local = self.frames @ rodrigues(pose) @ self.frames_t
        rot = np.empty((J, 3, 3))
        pos = np.empty((J, 3))
        par = self.parents
        r = self.root
        rot[r] = local[r]
        pos[r] = j_rest[r] + t
        off = (j_rest - j_rest[np.maximum(par, 0)])[:, :, None]
        for level, p in self.level_parents:
            rp = rot[p]
            rot[level] = rp @ local[level]
            pos[level] = (rp @ off[level])[:, :, 0] + pos[p]
        A = np.empty((J, 3, 4))
        A[:, :, :3] = rot
        A[:, :, 3] = pos - (rot @ j_rest[:, :, None])[:, :, 0]
        weights = self.weights if vids is None else self.weights[ids]
        blended = (weights @ A.reshape(J, 12)).reshape(-1, 3, 4)
        v = (blended[:, :, :3] @ v_rest[:, :, None])[:, :, 0] + blended[:, :, 3]
        # world axes of the DOFs: rot[parent] @ frame @ J_l(theta) e_axis, with
        # J_l(theta) e = e + c1 theta x e + c2 theta x (theta x e)
        th = pose[self.dofs.joints]
        phi = np.sqrt((th * th).sum(axis=1))[:, None]
        small = phi < 1e-6
        ps = np.where(small, 1.0, phi)
        c1 = np.where(small, 0.5, (1.0 - np.cos(ps)) / ps**2)
        c2 = np.where(small, 1.0 / 6.0, (ps - np.sin(ps)) / ps**3)
        e = self.dof_unit
        te = cross(th, e)
        col = e + c1 * te + c2 * cross(th, te)
        dof_axes = ((rot[self.dof_parents] @ self.dof_frames) @ col[:, :, None])[:, :, 0]
        rot_axes = left_jacobian(w).T  # rows: world axis for each rotation parameter
        term = None
        if shape_jacobian and self.n_shape:
            dpos = np.empty((J, 3, self.n_shape))
            dpos[r] = self.joint_basis_jt[r]
            doff = self.joint_basis_offsets
            for level, p in self.level_parents:
                dpos[level] = rot[p] @ doff[level] + dpos[p]
            term = (dpos - rot @ self.joint_basis_jt).reshape(J, -1)
        return PosedBody(ids, v, v_rest, j_rest, rot, pos, A, dof_axes, rot_axes, blended[:, :, :3], term)

    def joints(self, body: PosedBody) -> np.ndarray:
        """(J, 3) posed joint centres."""
        return body.pos

    # ------------------------------------------------------------- Jacobian
    def jacobian(self, body: PosedBody, rows: np.ndarray, force: np.ndarray, with_shape: bool = True,
                 seed_shape: bool = False) -> np.ndarray:
        """Rows ``force_i . d v_i / d params`` (N, P) for body vertices ``rows`` (N,) (positions in
        ``body.vids``) and 3-vectors ``force`` (N, 3).

        With ``force = J_proj^T grad(distance)`` these are the Jacobian rows of the distance residuals.
        Shape columns are zero when ``with_shape`` is False; ``seed_shape`` gives the seed's shape rows
        ``(R_i^T force_i) . e_i`` (PCA directions at the vertex, rotated, joints' shape motion ignored).
        """
        N = rows.size
        D = self.n_dof
        out = np.zeros((N, self.n_params))
        f = force
        vids = body.vids[rows]
        out[:, 0:3] = f
        out[:, 3:6] = cross(body.vertices[rows] - body.pos[self.root], f) @ body.rot_axes.T
        if D:
            # d v_i / d theta = u x sum_{s in subtree} w_s (y_s - P_k), y_s = A_s v_rest: the influence's position
            idx = self.skin_idx[vids]  # (N, n)
            A = body.transforms[idx]  # (N, n, 3, 4)
            vr = body.rest_vertices[rows][:, None, :]
            y = A[..., 0] * vr[..., 0:1] + A[..., 1] * vr[..., 1:2] + A[..., 2] * vr[..., 2:3] + A[..., 3]
            g = cross(y, f[:, None, :])  # (N, n, 3)
            mw = self.dof_membership[idx] * self.skin_w[vids][:, :, None]  # (N, n, D)
            t1 = ((g.reshape(-1, 3) @ body.dof_axes.T).reshape(N, -1, D) * mw).sum(axis=1)
            c = cross(body.dof_axes, body.pos[self.dofs.joints])  # u x P_k  (D, 3)
            out[:, 6:6 + D] = t1 - mw.sum(axis=1) * (f @ c.T)
        if with_shape and self.n_shape:
            # d v_i / d b = sum_s w_s (R_s (B_i - dJ_s) + dP_s) = Rb_i B_i + W_i (dP - R dJ)
            t = self.n_shape
            rbf = np.einsum("nyx,ny->nx", body.blended_rot[rows], f)  # Rb^T f
            rows_b = rbf[:, :, None] * self.basis_vt[vids]
            if not seed_shape:
                rows_b = rows_b + f[:, :, None] * (self.weights[vids] @ body.joint_shape_term).reshape(N, 3, t)
            out[:, 6 + D:] = rows_b.sum(axis=1)
        return out
