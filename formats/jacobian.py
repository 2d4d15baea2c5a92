"""Posed vertices of a ``BodyAsset`` with their analytic derivatives by shape and pose (batched numpy).

``PosedJacobians(asset).pose(shape, pose)`` evaluates linear blend skinning exactly as
``BodyAsset.evaluate`` does and gives, for the chosen vertices (``PosedState``),

- ``d_shape`` (n, 3, t'): d v_i / d b, shape parameters in standard deviations. The posed vertex
  ``v_i = sum_k w_ik (G_k v_rest_i + p_k - G_k j_k)`` depends on ``b`` through its rest position and
  through the joints ``j = R v_rest`` (which move the posed joint centres ``p`` down the chain), so
  ``d v_i / d b = M_i E_i + sum_k w_ik (d p_k / d b - G_k d j_k / d b)``, ``M_i = sum_k w_ik G_k``,
  ``E_i`` the vertex's PCA directions (3, t').
- ``d_pose`` (n, 3, J, 3): d v_i / d theta_j, theta_j the axis-angle of joint j in its rest frame
  ``O_j``. A change of theta_j turns the subtree below joint j about its posed centre ``p_j`` by the
  world axis ``omega = G_j J_r(O_j theta_j) O_j d theta_j`` (``J_r``: the right Jacobian of SO(3)),
  so ``d v_i = omega x u_ij`` with ``u_ij = sum_{k below j} w_ik (A_k v_i - p_j)``.

Both are exact (tested against finite differences of ``BodyAsset.evaluate``). Metres and radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .asset import BodyAsset, skinning_transforms


@dataclass(frozen=True)
class PosedState:
    """Vertices (n, 3) and joints (J, 3) of a posed body with what their derivatives need.

    ``u`` (n, 3, J): sum over the influences below joint j of ``w_ik (A_k v_i - p_j)``; ``axes`` (J, 3, 3):
    column c = world axis turned by local pose component c of joint j; ``blended_rot`` (n, 3, 3);
    ``basis`` (n, 3, t') PCA directions per sigma; ``joint_shape`` (n, 3, t') the joints' part of d v / d b.
    """

    vertices: np.ndarray
    joints: np.ndarray
    u: np.ndarray
    axes: np.ndarray
    blended_rot: np.ndarray
    basis: np.ndarray
    joint_shape: np.ndarray

    @property
    def d_shape(self) -> np.ndarray:
        """(n, 3, t') d v_i / d b."""
        return self.blended_rot @ self.basis + self.joint_shape

    @property
    def d_pose(self) -> np.ndarray:
        """(n, 3, J, 3) d v_i / d theta_jc."""
        cross = np.cross(np.swapaxes(self.axes, 1, 2)[None], np.swapaxes(self.u, 1, 2)[:, :, None, :])  # (n, J, c, 3)
        return np.ascontiguousarray(np.moveaxis(cross, -1, 1))

    def rows(self, force: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``force_i . d v_i / d b`` (n, t') and ``force_i . d v_i / d theta`` (n, J, 3) for ``force`` (n, 3):
        the Jacobian rows of residuals ``force_i . v_i`` (e.g. point-to-plane), without the full tensors."""
        shape_rows = np.einsum("na,nat->nt", force, self.d_shape)
        g = np.cross(np.swapaxes(self.u, 1, 2), force[:, None, :])  # (n, J, 3): u_ij x f_i
        return shape_rows, np.einsum("njx,jxc->njc", g, self.axes)  # f . (axis x u) = axis . (u x f)


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3, 3) cross-product matrices of (..., 3) vectors."""
    out = np.zeros(v.shape + (3,))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def right_jacobian(phi: np.ndarray) -> np.ndarray:
    """(..., 3, 3) right Jacobian of SO(3) at axis-angle vectors ``phi`` (..., 3):
    ``exp(phi + d) = exp(phi) exp(J_r(phi) d)`` to first order."""
    phi = np.asarray(phi, np.float64)
    a = np.linalg.norm(phi, axis=-1)[..., None, None]
    k = _skew(phi)
    small = a < 1e-6
    safe = np.where(small, 1.0, a)
    c1 = np.where(small, 0.5, (1.0 - np.cos(safe)) / safe ** 2)
    c2 = np.where(small, 1.0 / 6.0, (safe - np.sin(safe)) / safe ** 3)
    return np.eye(3) - c1 * k + c2 * (k @ k)


def subtree_matrix(parents: np.ndarray) -> np.ndarray:
    """(J, J) float: ``[k, j] = 1`` when joint k is j or below it (parents listed before children)."""
    n = len(parents)
    below = np.eye(n)
    for k in range(n):
        p = parents[k]
        while p >= 0:
            below[k, p] = 1.0
            p = parents[p]
    return below


class PosedJacobians:
    """Posing with derivatives for one asset; the per-asset pieces (dense skin weights (k, J), PCA
    directions (k, 3, t), joint shape directions (J, 3, t), the subtree matrix) are computed once."""

    def __init__(self, asset: BodyAsset):
        self.asset = asset
        t, k = asset.n_components, asset.n_vertices
        self.parents = asset.joint_parents.astype(np.intp)
        self.below = subtree_matrix(self.parents)
        self.weights = asset.skin_weight_matrix.toarray()  # (k, J)
        basis = asset.shape_basis.reshape(t, k, 3)
        self.basis = np.ascontiguousarray(np.moveaxis(basis, 0, -1))  # (k, 3, t)
        self.joint_basis = np.stack([np.asarray(asset.joint_regressor @ basis[i]) for i in range(t)], axis=-1) \
            if t else np.zeros((asset.n_joints, 3, 0))  # (J, 3, t)

    def pose(self, shape: np.ndarray | None = None, pose: np.ndarray | None = None,
             vertex_ids: np.ndarray | None = None) -> PosedState:
        """Pose vertices ``vertex_ids`` (n,) (default all) for ``shape`` (t',) in standard deviations and
        ``pose`` (J, 3) axis-angle per joint in its rest frame (None: mean / rest). No translation."""
        asset = self.asset
        b = np.zeros(0) if shape is None else np.asarray(shape, np.float64).reshape(-1)
        t = len(b)
        theta = np.zeros((asset.n_joints, 3)) if pose is None else np.asarray(pose, np.float64).reshape(asset.n_joints, 3)
        ids = slice(None) if vertex_ids is None else np.asarray(vertex_ids, np.intp)
        rest = asset.shaped_vertices(b) if t else asset.mean_vertices.astype(np.float64)
        j_rest = asset.joints_of(rest)  # (J, 3)
        g = asset.forward_kinematics(j_rest[None], theta[None])[0]  # (J, 4, 4)
        rot, pos = g[:, :3, :3], g[:, :3, 3]
        a = skinning_transforms(g[None], j_rest[None])[0]  # (J, 3, 4)
        w = self.weights[ids]  # (n, J)
        x = rest[ids]
        n_joints = len(rot)
        weighted = w[:, :, None] * ((x @ a[:, :, :3].reshape(-1, 3).T).reshape(len(x), n_joints, 3) + a[:, :, 3])
        # u_ij = sum over the influences k below j of w_ik (A_k x_i - p_j)
        u = np.swapaxes(weighted, 1, 2) @ self.below - (w @ self.below)[:, None, :] * pos.T[None]  # (n, 3, J)
        frames = asset.rest_frames
        axes = rot @ right_jacobian(np.einsum("jab,jb->ja", frames, theta)) @ frames
        blended_rot = (w @ rot.reshape(-1, 9)).reshape(-1, 3, 3)
        if t:
            parents = self.parents
            dj = self.joint_basis[:, :, :t]
            parent_rot = np.where(parents[:, None, None] >= 0, rot[np.maximum(parents, 0)], np.eye(3))
            offset = dj - np.where(parents[:, None, None] >= 0, dj[np.maximum(parents, 0)], 0.0)
            dpos = np.tensordot(self.below, parent_rot @ offset, axes=(1, 0))  # summed over each joint's ancestors
            joint_shape = (w @ (dpos - rot @ dj).reshape(n_joints, -1)).reshape(-1, 3, t)
        else:
            joint_shape = np.zeros((len(x), 3, 0))
        return PosedState(weighted.sum(axis=1), pos, u, axes, blended_rot, self.basis[ids, :, :t], joint_shape)


def posed_jacobian(asset: BodyAsset, shape: np.ndarray | None = None, pose: np.ndarray | None = None,
                   vertex_ids: np.ndarray | None = None) -> PosedState:
    """:meth:`PosedJacobians.pose` for a single call (build :class:`PosedJacobians` once for many)."""
    return PosedJacobians(asset).pose(shape, pose, vertex_ids)
