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

from dataclasses import dataclass, fields

import numpy as np

from formats import BodyAsset

from . import kernels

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
        unknown = [n for n in names if n not in set(asset.joint_names)]
        if unknown:
            raise ValueError(f"DOF list {preset!r}: no joint(s) {', '.join(map(repr, unknown))} in the asset; expected "
                             f"paper, full or a comma list of {', '.join(asset.joint_names)}")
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
    j0 = posed_joints(asset, shape, pose)
    for chain in roles.arms:
        if len(chain) < 2:
            continue
        s, e = chain[0], chain[1]
        d = j0[e] - j0[s]
        ang = np.arccos(np.clip(-d[2] / np.linalg.norm(d), -1.0, 1.0)) - np.radians(arm_deg)
        sign = lowering_sign(asset, shape, np.zeros_like(pose), s, e, j0)
        lo, hi = asset.joint_dof_limits[s, 2]
        pose[s, 2] = np.clip(sign * ang, lo, hi)
    return pose


def lowering_sign(asset: BodyAsset, shape: np.ndarray | None, pose: np.ndarray, shoulder: int, elbow: int,
                  joints: np.ndarray) -> float:
    """+1 or -1: the sense of a turn of ``shoulder`` about its local z that lowers ``elbow`` from the asset
    pose ``pose`` (J, 3) of shape ``shape``, whose posed joints are ``joints`` (J, 3)."""
    trial = pose.copy()
    trial[shoulder, 2] += 0.1
    return 1.0 if posed_joints(asset, shape, trial)[elbow, 2] < joints[elbow, 2] else -1.0


def posed_joints(asset: BodyAsset, shape: np.ndarray | None, pose: np.ndarray) -> np.ndarray:
    """(J, 3) the joints of ``asset.evaluate(shape, pose)`` (shape (t',) or None, pose (J, 3)), the same
    numbers, without skinning the mesh."""
    v_rest = (asset.mean_vertices.astype(np.float64)[None] if shape is None
              else asset.shaped_vertices(np.asarray(shape, dtype=np.float64).reshape(1, -1)))
    theta = np.asarray(pose, dtype=np.float64).reshape(1, asset.n_joints, 3)
    return asset.forward_kinematics(asset.joints_of(v_rest), theta)[0, :, :3, 3]


# ------------------------------------------------------------------ the model
@dataclass(frozen=True)
class ParamLayout:
    """Where the parts of a tracked body's parameter vector (P,) lie: ``[translation (3), rotation (3),
    angles (D), shape (t)]``. Index a vector ``x`` (or a stack (..., P)) as ``x[..., layout.shape]``;
    ``pose`` is everything before the shape."""

    n_dof: int
    n_shape: int

    translation = slice(0, 3)
    rotation = slice(3, 6)

    @property
    def angles(self) -> slice:
        return slice(6, 6 + self.n_dof)

    @property
    def pose(self) -> slice:
        return slice(0, 6 + self.n_dof)

    @property
    def shape(self) -> slice:
        return slice(6 + self.n_dof, self.size)

    @property
    def n_pose(self) -> int:
        return 6 + self.n_dof

    @property
    def size(self) -> int:
        return 6 + self.n_dof + self.n_shape

    def split(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(translation, rotation, angles, shape) views of ``params`` (..., P)."""
        return (params[..., self.translation], params[..., self.rotation], params[..., self.angles],
                params[..., self.shape])


@dataclass
class Kinematics:
    """The skeleton posed for one parameter vector: everything skinning and the Jacobians need.

    params (P,); rest_joints (J, 3); rot (J, 3, 3) world rotation of each joint; pos (J, 3) posed joint
    centres; transforms (J, 3, 4) skinning transforms; dof_axes (D, 3) world rotation axis of each DOF;
    rot_axes (3, 3) rows = world axes of the global rotation parameters.
    """

    params: np.ndarray
    rest_joints: np.ndarray
    rot: np.ndarray
    pos: np.ndarray
    transforms: np.ndarray
    dof_axes: np.ndarray
    rot_axes: np.ndarray


@dataclass(frozen=True)
class VertexSet:
    """Vertices ``vids`` (n,) of the model (repeats allowed) with their skinning data gathered once, so
    that posing and differentiating them costs no index lookups into the whole mesh.

    mean (n, 3) and basis (n, 3, t): rest positions and PCA directions; influences (n, s) and
    influence_weights (n, s): the joints of the skin weights and the weights; dof_weights (n, s, D): the
    weight of each influence where it moves with DOF d, else 0; dof_weight_sums (n, D); dominant_joint (n,).
    """

    vids: np.ndarray
    mean: np.ndarray
    basis: np.ndarray
    influences: np.ndarray
    influence_weights: np.ndarray
    dof_weights: np.ndarray
    dof_weight_sums: np.ndarray
    dominant_joint: np.ndarray

    @property
    def size(self) -> int:
        return int(self.vids.size)

    def take(self, positions: np.ndarray) -> VertexSet:
        """The vertices at ``positions`` (m,) of this set (a gather of every array)."""
        p = np.asarray(positions, dtype=np.intp)
        return VertexSet(*(np.ascontiguousarray(np.take(getattr(self, f.name), p, axis=0)) for f in fields(self)))


@dataclass
class PosedBody:
    """Vertices of a ``VertexSet`` posed by a ``Kinematics``: vertices (n, 3) world metres, rest_vertices
    (n, 3) (shaped, before posing), blended_rot (n, 3, 3) skin-weighted joint rotations per vertex."""

    vset: VertexSet
    kin: Kinematics
    vertices: np.ndarray
    rest_vertices: np.ndarray
    blended_rot: np.ndarray

    @property
    def vids(self) -> np.ndarray:
        return self.vset.vids


class BodyModel:
    """A ``BodyAsset`` prepared for tracking with the DOFs ``dofs`` and the first ``n_shape`` components.

    Parameter vector layout: ``layout`` (``[translation (3), rotation (3), angles (D), shape (n_shape)]``).
    Posing is split in two: ``kinematics`` (the skeleton, once per parameter vector) and ``skin`` (any
    ``VertexSet``, e.g. only the vertices whose residuals are needed); ``evaluate`` does both.
    """

    def __init__(self, asset: BodyAsset, dofs: DofSet | str = "paper", n_shape: int | None = None):
        self.asset = asset
        self.dofs = dof_set(asset, dofs) if isinstance(dofs, str) else dofs
        self.n_shape = asset.n_components if n_shape is None else int(min(n_shape, asset.n_components))
        self.n_joints = J = asset.n_joints
        self.n_vertices = k = asset.n_vertices
        self.layout = ParamLayout(self.dofs.size, self.n_shape)
        self.roles = skeleton_roles(asset)
        self.frames = asset.rest_frames  # (J, 3, 3) orthonormal rest frames
        self.parents = asset.joint_parents.astype(np.intp)
        self.root = int(np.flatnonzero(self.parents < 0)[0])
        self.order = np.concatenate(asset.joint_depth_levels).astype(np.intp)  # parents before children
        self.mean = asset.mean_vertices.astype(np.float64)
        self.basis = asset.shape_basis[: self.n_shape].reshape(self.n_shape, k, 3)  # (t, k, 3) per sigma
        self.basis_vt = np.ascontiguousarray(np.moveaxis(self.basis, 0, -1))  # (k, 3, t)
        reg = asset.joint_regressor
        self.joint_mean = np.asarray(reg @ self.mean)
        self.joint_basis = (np.stack([np.asarray(reg @ self.basis[i]) for i in range(self.n_shape)]) if self.n_shape
                            else np.zeros((0, J, 3)))
        self.joint_basis_flat = np.ascontiguousarray(self.joint_basis.reshape(self.n_shape, 3 * J))
        self.joint_basis_jt = np.ascontiguousarray(np.moveaxis(self.joint_basis, 0, -1))  # (J, 3, t)
        # per joint the shape motion of its offset from the parent (the root: of its position)
        self.joint_basis_offsets = self.joint_basis_jt - np.where(self.parents[:, None, None] >= 0,
                                                                  self.joint_basis_jt[self.parents], 0.0)
        self.skin_idx = asset.skin_joint_indices.astype(np.intp)
        self.skin_w = asset.skin_joint_weights.astype(np.float64)
        self.dominant_joint = self.skin_idx[np.arange(k), np.argmax(self.skin_w, axis=1)]
        desc = np.eye(J, dtype=bool)  # desc[a, j]: j is a or below a
        for j in range(J):
            p = self.parents[j]
            while p >= 0:
                desc[p, j] = True
                p = self.parents[p]
        self.descendants = desc
        self.ancestors = desc.T.astype(np.float64)  # ancestors[j, a] = 1: a is j or above it
        self.dof_membership = desc[self.dofs.joints].T.astype(np.float64)  # (J, D): joint j moves with DOF d
        self.faces = asset.faces.astype(np.int64)
        self.dof_joints = np.ascontiguousarray(self.dofs.joints, dtype=np.intp)
        self.dof_axes_idx = np.ascontiguousarray(self.dofs.axes, dtype=np.intp)
        self.all_vertices = self.vertex_set()

    # ------------------------------------------------------------- layout
    @property
    def n_dof(self) -> int:
        return self.dofs.size

    @property
    def n_params(self) -> int:
        return self.layout.size

    def pack(self, translation, rotation, angles, shape) -> np.ndarray:
        return np.concatenate([np.asarray(translation, float).reshape(3), np.asarray(rotation, float).reshape(3),
                               np.asarray(angles, float).reshape(self.n_dof), np.asarray(shape, float).reshape(self.n_shape)])

    def lower_upper(self) -> tuple[np.ndarray, np.ndarray]:
        """(P,) parameter limits (infinite for translation, rotation and shape)."""
        lo = np.full(self.n_params, -np.inf)
        hi = np.full(self.n_params, np.inf)
        lo[self.layout.angles] = self.dofs.lower
        hi[self.layout.angles] = self.dofs.upper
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

    def vertex_set(self, vids: np.ndarray | None = None) -> VertexSet:
        """The skinning data of vertices ``vids`` (n,) (default: all), gathered once."""
        ids = np.arange(self.n_vertices) if vids is None else np.asarray(vids, dtype=np.intp)
        idx = self.skin_idx[ids]
        w = self.skin_w[ids]
        dof_w = self.dof_membership[idx] * w[:, :, None]
        return VertexSet(ids, self.mean[ids], self.basis_vt[ids], idx, w, dof_w, dof_w.sum(axis=1), self.dominant_joint[ids])

    # ------------------------------------------------------------- forward
    def kinematics(self, params: np.ndarray) -> Kinematics:
        """The skeleton posed for ``params`` (P,)."""
        params = np.ascontiguousarray(params, dtype=np.float64)
        out = kernels.kinematics(params, self.n_dof, self.joint_mean, self.joint_basis_flat,
                                 self.frames, self.parents, self.order, self.root, self.dof_joints, self.dof_axes_idx)
        return Kinematics(params, *out)

    def joint_shape_term(self, kin: Kinematics) -> np.ndarray:
        """(J, 3, t): d P_j/d b - R_j d J_j/d b, how shape moves each posed joint beyond its rotation."""
        parent_rot = np.concatenate([kin.rot, np.eye(3)[None]])[self.parents]
        J, t = self.n_joints, self.n_shape
        dpos = (self.ancestors @ (parent_rot @ self.joint_basis_offsets).reshape(J, -1)).reshape(J, 3, t)
        return np.ascontiguousarray(dpos - kin.rot @ self.joint_basis_jt)

    def skin(self, kin: Kinematics, vset: VertexSet) -> PosedBody:
        """Linear blend skinning of the vertices of ``vset`` by ``kin``."""
        v, rest, rot = kernels.skin(kin.transforms, vset.influences, vset.influence_weights, vset.mean, vset.basis,
                                    kin.params[self.layout.shape])
        return PosedBody(vset, kin, v, rest, rot)

    def evaluate(self, params: np.ndarray, vids: np.ndarray | None = None) -> PosedBody:
        """Pose the body for ``params`` (P,); vertices only for ``vids`` (n,) when given (else all)."""
        vset = self.all_vertices if vids is None else self.vertex_set(vids)
        return self.skin(self.kinematics(params), vset)

    def joints(self, body: PosedBody) -> np.ndarray:
        """(J, 3) posed joint centres."""
        return body.kin.pos

    # ------------------------------------------------------------- Jacobian
    def jacobian(self, body: PosedBody, force: np.ndarray, with_shape: bool = True, paper_shape: bool = False) -> np.ndarray:
        """Rows ``force_i . d v_i / d params`` (n, P), one per vertex of ``body``, for 3-vectors ``force`` (n, 3).

        With ``force = J_proj^T grad(distance)`` these are the Jacobian rows of the distance residuals.
        Shape columns are zero when ``with_shape`` is False; ``paper_shape`` gives Tarumi et al.'s shape rows
        ``(R_i^T force_i) . e_i`` (PCA directions at the vertex, rotated, joints' shape motion ignored).
        """
        kin, vs = body.kin, body.vset
        shape_rows = with_shape and self.n_shape > 0
        joint_shape = self.joint_shape_term(kin) if shape_rows and not paper_shape else np.zeros((1, 3, max(self.n_shape, 1)))
        return kernels.jacobian_rows(np.ascontiguousarray(force, dtype=np.float64), body.vertices, body.rest_vertices,
                                     body.blended_rot, kin.transforms, kin.pos, self.root, kin.rot_axes, kin.dof_axes,
                                     self.dof_joints, vs.influences, vs.influence_weights, vs.dof_weights,
                                     vs.dof_weight_sums, vs.basis, joint_shape, self.n_params, shape_rows, paper_shape)
