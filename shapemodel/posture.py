"""Posture normalisation: fit each registration's joint rotations and un-pose it to one common rest posture.

Scans differ slightly in posture (arm abduction, elbow bend, head tilt). A PCA over the raw registrations
would mix that into the shape components, so before the PCA every registration is brought into the same
rest posture:

1. **Rest posture** (``rest_posture``): the rest direction of every bone is the mean of the registrations'
   bone directions, made left/right symmetric, with the flexion of the elbows and knees removed (the
   forearm and the shank keep their carrying angle but lie in the plane of the upper arm / thigh and the
   sideways axis), so that pose angles and the skeleton's rotation limits are anatomical angles.
2. **Fit** (``world_rotations``): the rotation of each joint's segment relative to that rest posture is
   the smallest rotation taking the rest bone direction onto the registration's bone direction (swing),
   followed by the rotation about the bone (twist) that best aligns the segment's vertices with the
   reference mesh (weighted 2-D Procrustes about the bone axis, closed form).
3. **Un-pose** (``unpose``): inverse linear blend skinning with the reference's skin weights: the
   registration's rest skeleton keeps its own bone lengths, every vertex is mapped back by the inverse
   of its blended joint transform.

Fit and un-pose repeat until every bone direction is within ``tolerance_deg`` of its rest direction
(``normalise_posture``). Joints come from a *joint function* ``fn(vertices (k, 3)) -> (joints (J, 3),
tips (J, 3))``: the anatomical rules first (:class:`RuleJoints`), then the fitted regressor
(:class:`RegressorJoints`) so that the model's own joints have exactly the rest directions in every
training shape, and therefore along every PCA component (``bone_direction_drift`` measures that).

All positions in metres in the canonical frame (+Z up, subject facing -Y).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse
from scipy.spatial.transform import Rotation

from formats.asset import rodrigues
from formats.jobs import Mapper, serial_map

from . import skeleton as sk
from .joints import LEAF_ENDS, MeshSections, rule_joints


@dataclass(frozen=True)
class PostureConfig:
    """Options of the posture normalisation.

    straighten: joints whose flexion is removed in the rest posture (their bone is turned into the plane
        spanned by the parent bone and the parent frame's sideways axis).
    symmetric: make the rest posture left/right symmetric.
    twist: also fit the rotation about each bone (from the segment's vertices).
    max_twist_deg: bound on the fitted twist per pass.
    twist_min_weight: vertices whose largest skin weight is below this are left out of the twist fit.
    tolerance_deg: stop when every bone direction (and twist) is within this of the rest posture.
    max_iterations: fit/un-pose passes per registration and joint function.
    """

    straighten: tuple[str, ...] = ("elbow_l", "elbow_r", "knee_l", "knee_r")
    symmetric: bool = True
    twist: bool = True
    max_twist_deg: float = 45.0
    twist_min_weight: float = 0.5
    tolerance_deg: float = 0.1
    max_iterations: int = 3


# ----------------------------------------------------------------------------- joint functions
@dataclass(frozen=True)
class SurfacePoints:
    """Named points on a mesh of the template topology, as face ids and barycentric coordinates."""

    names: tuple[str, ...]
    faces: np.ndarray  # (m, 3) template faces
    face_ids: np.ndarray  # (L,)
    barycentrics: np.ndarray  # (L, 3)

    def points(self, vertices: np.ndarray) -> np.ndarray:
        """(..., L, 3) positions on ``vertices`` (..., k, 3)."""
        tri = np.asarray(vertices, np.float64)[..., self.faces[self.face_ids], :]
        return np.einsum("...lcx,lc->...lx", tri, self.barycentrics)

    def as_dict(self, vertices: np.ndarray) -> dict[str, np.ndarray]:
        return dict(zip(self.names, self.points(vertices)))

    def leaf_ends(self, vertices: np.ndarray) -> dict[str, np.ndarray]:
        """Bone end of every leaf joint (``joints.LEAF_ENDS``), (..., 3) each."""
        pts = self.points(vertices)
        missing = [lm for lm in LEAF_ENDS.values() if lm not in self.names]
        if missing:
            raise ValueError(f"the template has no landmark(s) {missing} needed as bone ends")
        return {joint: pts[..., self.names.index(lm), :] for joint, lm in LEAF_ENDS.items()}


@dataclass(frozen=True)
class RuleJoints:
    """Joint function: the anatomical rules of ``shapemodel.joints.rule_joints`` on one mesh."""

    landmarks: SurfacePoints

    @cached_property
    def sections(self) -> MeshSections:
        return MeshSections(self.landmarks.faces)

    def __call__(self, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        joints, ends = rule_joints(vertices, self.sections, self.landmarks.as_dict(vertices))
        return joints, sk.bone_tips(joints, ends)


@dataclass(frozen=True)
class RegressorJoints:
    """Joint function: the sparse regressor (J, k) for joints, template landmarks for leaf bone ends."""

    regressor: scipy.sparse.csr_matrix
    landmarks: SurfacePoints

    def __call__(self, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v = np.asarray(vertices, np.float64)
        if v.ndim == 2:
            joints = self.regressor @ v
        else:  # (..., k, 3): regress every mesh of the batch
            flat = np.moveaxis(v, -2, 0).reshape(v.shape[-2], -1)
            joints = np.moveaxis((self.regressor @ flat).reshape((-1,) + v.shape[:-2] + (3,)), 0, -2)
        return joints, sk.bone_tips(joints, self.landmarks.leaf_ends(v))


# ----------------------------------------------------------------------------- rotations
def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 3, 3) smallest rotation taking unit vectors ``a`` onto ``b`` (..., 3)."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    v = np.cross(a, b)
    c = np.einsum("...x,...x->...", a, b)
    opposite = c < -1.0 + 1e-9
    if np.any(opposite):  # half turn about any axis perpendicular to a
        alt = np.where(np.abs(a[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
        axis = np.cross(a, alt)
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        v = np.where(opposite[..., None], axis * 1e-9, v)
    k = _skew(v)
    factor = np.where(opposite, 0.0, 1.0 / np.maximum(1.0 + c, 1e-12))[..., None, None]
    r = np.eye(3) + k + (k @ k) * factor
    if np.any(opposite):
        half = 2.0 * np.einsum("...i,...j->...ij", axis, axis) - np.eye(3)
        r = np.where(opposite[..., None, None], half, r)
    return r


def _skew(v: np.ndarray) -> np.ndarray:
    x, y, z = np.moveaxis(v, -1, 0)
    zero = np.zeros_like(x)
    return np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(v.shape[:-1] + (3, 3))


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles (...) in degrees between unit vectors (..., 3), robust near 0 and 180."""
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    dot = np.einsum("...x,...x->...", a, b)
    return np.degrees(np.arctan2(cross, dot))


# ----------------------------------------------------------------------------- rest posture
@dataclass
class RestPosture:
    """The common rest posture and what un-posing needs.

    directions: (J, 3) unit rest bone directions.
    weights: (k, J) skin weights of the reference mesh, used for inverse skinning.
    labels: (k,) the segment (joint) each vertex belongs to (its largest skin weight).
    segment_weight: (k,) the square of that largest weight where it exceeds ``config.twist_min_weight`` (else
        0: left out of the twist fit), so blend zones moved by neighbouring segments count little.
    offsets: (k, 3) each vertex of the reference relative to its segment's joint, turned into the rest
        posture by the reference's own swing (the twist reference).
    """

    directions: np.ndarray
    weights: np.ndarray
    labels: np.ndarray
    segment_weight: np.ndarray
    offsets: np.ndarray


def rest_directions(directions: np.ndarray, config: PostureConfig) -> np.ndarray:
    """(J, 3) rest bone directions from the bone directions of N registrations (N, J, 3)."""
    m = np.asarray(directions, np.float64).mean(axis=0)
    m /= np.linalg.norm(m, axis=1, keepdims=True)
    if config.symmetric:
        m = m + m[sk.MIRROR] * np.array([-1.0, 1.0, 1.0])
        m /= np.linalg.norm(m, axis=1, keepdims=True)
    for name in config.straighten:
        j = sk.JOINT_NAMES.index(name)
        frame = sk.bone_frame(m[sk.JOINT_PARENTS[j]])
        local = frame.T @ m[j]
        local[2] = 0.0  # no component along the parent frame's forward axis: no flexion
        m[j] = frame @ (local / np.linalg.norm(local))
    return m


def rest_posture(reference: np.ndarray, faces: np.ndarray, reference_joints: np.ndarray, reference_tips: np.ndarray,
                 directions: np.ndarray, config: PostureConfig, weights: np.ndarray | None = None) -> RestPosture:
    """The rest posture around a reference mesh (e.g. the mean registration).

    Args:
        reference: (k, 3) reference mesh; faces (m, 3).
        reference_joints, reference_tips: (J, 3) its joints and bone tips.
        directions: (N, J, 3) bone directions of the training registrations (for ``rest_directions``).
        weights: (k, J) skin weights of the reference; None computes bone-heat weights.
    """
    from .skinning import heat_weights

    rest = rest_directions(directions, config)
    if weights is None:
        ends = {j: reference_tips[j] for j in range(len(sk.JOINT_NAMES)) if sk.BONE_CHILD[j] < 0}
        idx, w = heat_weights(reference, faces, reference_joints, sk.JOINT_PARENTS, ends, max_influences=4, smoothing=0.0)
        weights = np.zeros((len(reference), len(sk.JOINT_NAMES)))
        np.add.at(weights, (np.arange(len(reference))[:, None], idx), w)
    labels = weights.argmax(axis=1)
    top = weights[np.arange(len(reference)), labels]
    swing = rotation_between(rest, sk.bone_directions(reference_joints, reference_tips))  # rest -> reference
    offsets = np.einsum("kyx,ky->kx", swing[labels], reference - reference_joints[labels])  # S^T (m - J)
    return RestPosture(directions=rest, weights=np.asarray(weights, np.float64), labels=labels,
                       segment_weight=np.where(top > config.twist_min_weight, top**2, 0.0), offsets=offsets)


# ----------------------------------------------------------------------------- fit and un-pose
def swing_vectors(directions: np.ndarray, rest_directions: np.ndarray) -> np.ndarray:
    """(..., J, 3) axis-angle (radians) of the smallest rotation from each rest direction to ``directions``."""
    axis = np.cross(rest_directions, directions)
    s = np.linalg.norm(axis, axis=-1, keepdims=True)
    c = np.einsum("...x,...x->...", rest_directions, directions)[..., None]
    return axis / np.maximum(s, 1e-15) * np.arctan2(s, c)


def posture_error(vertices: np.ndarray, joints: np.ndarray, tips: np.ndarray, rest: RestPosture,
                  config: PostureConfig) -> tuple[np.ndarray, np.ndarray]:
    """How far a registration is from the rest posture, per segment.

    Args:
        vertices: (k, 3) registration; joints, tips: (J, 3) its joints and bone tips.
    Returns:
        swing (J, 3): axis-angle (radians) of the smallest rotation taking each rest bone direction onto the
        registration's; twist (J,): rotation about the rest bone (radians) that best aligns the segment's
        un-swung vertices with the reference (weighted 2-D Procrustes; 0 when ``config.twist`` is off).
    """
    d_rest = rest.directions
    swing = swing_vectors(sk.bone_directions(joints, tips), d_rest)
    J = len(d_rest)
    twist = np.zeros(J)
    if config.twist:
        lab = rest.labels
        rot = rodrigues(swing)
        b = np.einsum("kyx,ky->kx", rot[lab], vertices - joints[lab])  # S^T (x - J): un-swung registration
        a = rest.offsets
        axis = d_rest[lab]
        a_p = a - np.einsum("kx,kx->k", a, axis)[:, None] * axis
        b_p = b - np.einsum("kx,kx->k", b, axis)[:, None] * axis
        w = rest.segment_weight
        sin = np.bincount(lab, w * np.einsum("kx,kx->k", np.cross(a_p, b_p), axis), minlength=J)
        cos = np.bincount(lab, w * np.einsum("kx,kx->k", a_p, b_p), minlength=J)
        limit = np.radians(config.max_twist_deg)
        twist = np.where(cos > 0, np.clip(np.arctan2(sin, cos), -limit, limit), 0.0)
    return swing, twist


def world_rotations(vertices: np.ndarray, joints: np.ndarray, tips: np.ndarray, rest: RestPosture,
                    config: PostureConfig, coupling: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rotation of every segment from the rest posture to this registration's posture.

    Without ``coupling``: Q_j = swing_j @ twist_j (``posture_error``), so ``Q_j @ rest.directions[j]`` is the
    registration's bone direction. With ``coupling`` (3J, 3J) from :func:`coupling_matrix`: the rotation
    vectors ``coupling @ e`` for the posture errors e = swing + twist * direction, which cancel the errors
    of all segments together.
    Returns (J, 3, 3) world rotations and (J,) the fitted twist angles in degrees.
    """
    swing, twist = posture_error(vertices, joints, tips, rest, config)
    d_rest = rest.directions
    if coupling is None:
        q = rodrigues(swing) @ rodrigues(d_rest * twist[:, None])
    else:
        e = swing + d_rest * twist[:, None]
        q = rodrigues((coupling @ e.reshape(-1)).reshape(e.shape))
    return q, np.degrees(twist)


def coupling_matrix(vertices: np.ndarray, joint_fn, rest: RestPosture, config: PostureConfig,
                    step_deg: float = 0.5, damping: float = 0.1) -> np.ndarray:
    """(3J, 3J) map from posture errors to the segment rotations that remove them, at ``vertices``.

    Joints are not exactly carried by their own segment under inverse skinning (a joint regressed from
    vertices skinned to the neighbouring segments moves with those; a segment's twist turns its children's
    bones), so turning segment j back by its own error also changes its neighbours' errors, and the plain
    fit/un-pose iteration converges slowly along such coupled modes. This measures the response A (the
    change of every error e = swing + twist * direction per small rotation of every segment, by finite
    differences of ``step_deg``) on one mesh near the rest posture; its damped pseudo-inverse
    ``(A^T A + damping^2 I)^-1 A^T`` turns the errors into rotations that cancel them together (a damped
    chord-Newton step). The damping keeps weakly observed rotations (the twist of a nearly round waist)
    from amplifying noise into large turns; twists of segments with no vertices of their own to observe
    them (a torso whose skin weights are all blends) are not unknowns at all.
    """
    n = len(rest.directions)

    def error(v: np.ndarray) -> np.ndarray:
        j, t = joint_fn(v)
        swing, twist = posture_error(v, j, t, rest, config)
        return (swing + rest.directions * twist[:, None]).reshape(-1)

    # unknowns: two swing axes per joint, and the twist axis where the segment's vertices observe twist
    frames = np.stack([sk.bone_frame(d) for d in rest.directions])  # columns x, y (= bone), z
    observed = np.bincount(rest.labels, rest.segment_weight, minlength=n) > 0 if config.twist else np.zeros(n, bool)
    basis = []
    for j in range(n):
        for axis in (0, 2) + ((1,) if observed[j] else ()):
            col = np.zeros((n, 3))
            col[j] = frames[j][:, axis]
            basis.append(col.reshape(-1))
    basis = np.stack(basis, axis=1)  # (3J, m)
    joints, _ = joint_fn(vertices)
    e0 = error(vertices)
    h = np.radians(step_deg)
    response = np.zeros((3 * n, basis.shape[1]))
    for col in range(basis.shape[1]):
        v, _ = unpose(vertices, joints, rodrigues(h * basis[:, col].reshape(n, 3)), rest.weights)
        response[:, col] = (e0 - error(v)) / h
    m = basis.shape[1]
    return basis @ np.linalg.solve(response.T @ response + damping**2 * np.eye(m), response.T)


def unpose(vertices: np.ndarray, joints: np.ndarray, rotations: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse linear blend skinning: the registration in the rest posture, keeping its bone lengths.

    Args:
        vertices: (k, 3) posed registration; joints: (J, 3) its joint centres.
        rotations: (J, 3, 3) world rotations of the segments (rest -> posed); weights: (k, J) skin weights.
    Returns:
        rest vertices (k, 3) and rest joints (J, 3). The rest skeleton keeps the root where it is and every
        parent-to-child offset of the posed skeleton, turned back by the parent's rotation.
    """
    parents = sk.JOINT_PARENTS
    rest_joints = np.empty_like(joints, dtype=np.float64)
    for j, p in enumerate(parents):  # parents come before children
        rest_joints[j] = joints[j] if p < 0 else rest_joints[p] + rotations[p].T @ (joints[j] - joints[p])
    # posed x = sum_j w_j (Q_j (v - R_j) + J_j) = M v + t
    m = (weights @ rotations.reshape(-1, 9)).reshape(-1, 3, 3)
    t = weights @ (joints - np.einsum("jxy,jy->jx", rotations, rest_joints))
    v = np.linalg.solve(m, (vertices - t)[..., None])[..., 0]
    return v, rest_joints


@dataclass
class PostureFit:
    """One registration brought into the rest posture.

    vertices: (k, 3) rest-posture vertices; rotations: (J, 3, 3) accumulated world rotations (rest ->
    the registration's posture); residual_deg: largest remaining bone-direction (or twist) deviation;
    initial_deg: (J,) each bone's deviation from the rest direction before un-posing; iterations: passes.
    """

    vertices: np.ndarray
    rotations: np.ndarray
    residual_deg: float
    initial_deg: np.ndarray
    iterations: int
    joints: np.ndarray = field(default=None)


def normalise_posture(vertices: np.ndarray, joint_fn, rest: RestPosture, config: PostureConfig,
                      rotations: np.ndarray | None = None, coupling: np.ndarray | None = None) -> PostureFit:
    """Fit and un-pose ``vertices`` (k, 3) until its bones (by ``joint_fn``) point along the rest directions.

    Stops when the largest bone-direction deviation and twist are below ``config.tolerance_deg`` or after
    ``config.max_iterations`` passes. ``rotations`` (J, 3, 3): rotations already removed by an earlier
    call, accumulated into the result. ``coupling``: see :func:`coupling_matrix` (None: plain iteration).
    """
    x = np.asarray(vertices, np.float64)
    n_joints = len(rest.directions)
    total = np.broadcast_to(np.eye(3), (n_joints, 3, 3)).copy() if rotations is None else rotations.copy()
    joints, tips = joint_fn(x)
    initial = angle_between_deg(sk.bone_directions(joints, tips), rest.directions)
    it = 0
    while True:
        q, twist = world_rotations(x, joints, tips, rest, config, coupling)
        swing = angle_between_deg(sk.bone_directions(joints, tips), rest.directions)
        residual = max(float(swing.max()), float(np.abs(twist).max()))
        if residual <= config.tolerance_deg or it >= config.max_iterations:
            break
        x, _ = unpose(x, joints, q, rest.weights)
        total = total @ q
        joints, tips = joint_fn(x)
        it += 1
    return PostureFit(vertices=x, rotations=total, residual_deg=residual, initial_deg=initial, iterations=it, joints=joints)


def _posture_job(args):
    """Worker entry point: :func:`normalise_posture` on one registration (picklable)."""
    vertices, joint_fn, rest, config, coupling = args
    return normalise_posture(vertices, joint_fn, rest, config, coupling=coupling)


@dataclass
class PostureSet:
    """A training set brought into the common rest posture (``normalise_set``).

    shapes: (N', k, 3) rest-posture shapes, root at x = y = 0, lowest vertex at z = 0.
    kept: (N',) indices of the input shapes they come from; failed: {input index: reason}.
    fits: the per-shape :class:`PostureFit` (rotations: rest -> the scan's posture).
    rest: the rest posture; regressor: CSR arrays (indptr, indices, weights) of the joint regressor fitted
    on the rule joints of the rest-posture shapes; rule_fn / regressor_fn: the two joint functions.
    """

    shapes: np.ndarray
    kept: np.ndarray
    failed: dict
    fits: list
    rest: RestPosture
    regressor: tuple
    rule_fn: RuleJoints
    regressor_fn: RegressorJoints


def normalise_set(shapes: np.ndarray, landmarks: SurfacePoints, config: PostureConfig = PostureConfig(),
                  regressor_config: PostureConfig = PostureConfig(max_iterations=6, tolerance_deg=0.02),
                  mapper: Mapper = serial_map) -> PostureSet:
    """Bring N registrations (N, k, 3) (canonical frame, heading-aligned) into one rest posture.

    1. rule joints of every shape (a shape whose rules fail, e.g. a plane missing a limb, is reported in
       ``failed`` and left out); rest posture around their mean (``rest_posture``);
    2. per shape, fit/un-pose with the rule joints (``mapper(fn, items)`` may run this in parallel), plain
       iteration (the rules' section centroids are not smooth enough for finite-difference coupling);
    3. the joint regressor fitted on the rest-posture shapes and their rule joints;
    4. per shape, fit/un-pose again with the regressor's joints and their measured coupling
       (:func:`coupling_matrix`), so the model's own bones have the rest directions in every training
       shape; then root at x = y = 0 and the floor at z = 0.
    """
    from .joints import fit_regressor, regressor_matrix

    rule_fn = RuleJoints(landmarks)
    first, kept, failed = [], [], {}
    for i, v in enumerate(shapes):
        try:
            first.append(rule_fn(v))
            kept.append(i)
        except ValueError as exc:
            failed[i] = f"joint rules failed on the registration: {exc}"
    if len(kept) < 2:
        raise ValueError(f"posture normalisation needs at least 2 shapes whose joint rules work; {len(kept)} remain")
    shapes = np.asarray(shapes, np.float64)[kept]
    directions = np.stack([sk.bone_directions(j, t) for j, t in first])
    reference = shapes.mean(axis=0)
    ref_joints, ref_tips = rule_fn(reference)
    rest = rest_posture(reference, landmarks.faces, ref_joints, ref_tips, directions, config)
    fits: list = [None] * len(shapes)
    jobs = [(v, rule_fn, rest, config, None) for v in shapes]
    for i, out in mapper(_posture_job, jobs):
        if isinstance(out, BaseException):
            raise RuntimeError(f"posture normalisation of shape {kept[i]} failed: {out}") from out
        fits[i] = out
    regressor = fit_regressor(np.stack([f.vertices for f in fits]), np.stack([f.joints for f in fits]))
    reg_fn = RegressorJoints(regressor_matrix(*regressor, shapes.shape[1]), landmarks)
    reg_coupling = coupling_matrix(np.mean([f.vertices for f in fits], axis=0), reg_fn, rest, regressor_config)
    fits = [normalise_posture(f.vertices, reg_fn, rest, regressor_config, f.rotations, reg_coupling) for f in fits]
    rest_shapes = np.stack([place_on_floor(f.vertices, f.joints[0]) for f in fits])
    return PostureSet(shapes=rest_shapes, kept=np.asarray(kept), failed=failed, fits=fits, rest=rest,
                      regressor=regressor, rule_fn=rule_fn, regressor_fn=reg_fn)


def place_on_floor(vertices: np.ndarray, root: np.ndarray) -> np.ndarray:
    """Translate (k, 3) vertices so the root joint (3,) is at x = y = 0 and the lowest vertex at z = 0."""
    return vertices - np.array([root[0], root[1], vertices[:, 2].min()])


def local_pose(rotations: np.ndarray, orientations: np.ndarray) -> np.ndarray:
    """(J, 3) axis-angle pose in the asset's convention (each joint's rest frame) from world rotations.

    ``rotations`` (J, 3, 3) world rotations rest -> posed; ``orientations`` (J, 3, 3) rest joint frames.
    """
    parents = sk.JOINT_PARENTS
    parent_rot = np.where((parents < 0)[:, None, None], np.eye(3), rotations[np.maximum(parents, 0)])
    local = np.swapaxes(parent_rot, -1, -2) @ rotations
    in_frame = np.swapaxes(orientations, -1, -2) @ local @ orientations
    return Rotation.from_matrix(in_frame).as_rotvec()


# ----------------------------------------------------------------------------- the measurement
def bone_direction_drift(mean: np.ndarray, basis: np.ndarray, joint_fn, sigma: float = 3.0) -> np.ndarray:
    """(t, J) change in degrees of every bone direction between b_i = -sigma and b_i = +sigma.

    Args:
        mean: (k, 3) model mean; basis: (t, k, 3) components scaled to one standard deviation
            (``sqrt(lambda_i) e_i``); joint_fn: the model's joints (e.g. :class:`RegressorJoints`).
    """
    lo = mean[None] - sigma * basis
    hi = mean[None] + sigma * basis
    d_lo = sk.bone_directions(*joint_fn(lo))
    d_hi = sk.bone_directions(*joint_fn(hi))
    return angle_between_deg(d_lo, d_hi)
