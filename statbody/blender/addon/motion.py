"""Tracked motion for the rig, numpy only: reading ``track.npz`` and ``motion.bvh`` (untrusted files), and
the Blender bone channels that reproduce ``BodyAsset.evaluate`` for a motion.

Bone channels (``bone_channels``). A Blender bone's pose matrix (armature space) is
``P_j = P_parent M_parent^-1 M_j T(location_j) R(quaternion_j)``, with the rest (edit-bone) matrices
``M_j = [O_j | rest_j]`` (``O_j`` the asset's rest frame, ``rest_j`` the regressed joint of the rig's bind
shape). The Armature modifier deforms by ``P_j M_j^-1``. ``BodyAsset.evaluate`` skins about the joints of
each frame's own shape ``b_f``: ``A_j = [rot_j | pos_j - rot_j rest_j(b_f)]``. So the targets are
``P_j = A_j M_j = [rot_j O_j | pos_j - rot_j (rest_j(b_f) - rest_j(b_bind))]``, solved for each bone's
local quaternion (always ``R(pose_j)``: the pose is in the rest frame) and location (the root's is the
translation in its rest frame; the others are zero wherever ``b_f = b_bind``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .vendor.formats.asset import BodyAsset
from .vendor.formats.npz import read_npz_members
from .vendor.formats.validate import AssetError

MAX_BVH_BYTES = 1 << 30
Y_UP_FROM_ASSET = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # formats.axes: BVH axes


@dataclass
class Motion:
    """One body motion in asset terms. ``translation`` (F, 3) m; ``pose`` (F, J, 3) axis-angle per joint
    in its rest frame, radians; ``shape`` (F, t) sigma or None (BVH has no shape); ``fps`` frames per
    second; ``notes`` what the user should know about the file (lost frames, joints left at rest)."""

    translation: np.ndarray
    pose: np.ndarray
    shape: np.ndarray | None
    fps: float
    source: str
    notes: list[str] = field(default_factory=list)

    @property
    def frames(self) -> int:
        return int(self.pose.shape[0])


def _problem(path, text: str) -> AssetError:
    return AssetError(path, [text])


def read_track(path: str | Path, asset: BodyAsset) -> Motion:
    """``track.npz`` (``statbody track``) as a Motion for ``asset``; AssetError naming each problem.

    Needs ``pose`` (F, J, 3), ``translation`` (F, 3), ``shape`` (F, t' <= t) and ``capture_fps``; when the
    file has ``joint_names`` they must be the rig's, in its order.
    """
    path = Path(path)
    z = read_npz_members(path)
    J, t = asset.n_joints, asset.n_components
    missing = [n for n in ("pose", "translation", "shape", "capture_fps") if n not in z]
    if missing:
        raise _problem(path, f"missing field(s) {', '.join(missing)}: not a statbody track.npz (have: {', '.join(sorted(z)) or 'nothing'})")
    problems = []
    for name in ("pose", "translation", "shape", "capture_fps"):
        if z[name].dtype.kind not in "fiu":
            problems.append(f"{name} has dtype {z[name].dtype}, expected a number type")
    if problems:
        raise AssetError(path, problems)
    pose = z["pose"].astype(np.float64)
    F = pose.shape[0] if pose.ndim == 3 else 0
    if pose.ndim != 3 or pose.shape[1:] != (J, 3) or F < 1:
        problems.append(f"pose has shape {pose.shape}, expected (frames, {J}, 3) for the rig's {J} joints")
    translation = z["translation"].astype(np.float64)
    if translation.shape != (F, 3):
        problems.append(f"translation has shape {translation.shape}, expected ({F}, 3)")
    shape = z["shape"].astype(np.float64)
    if shape.ndim != 2 or shape.shape[0] != F or shape.shape[1] > t:
        problems.append(f"shape has shape {shape.shape}, expected ({F}, t) with t <= the rig's {t} components")
    fps = z["capture_fps"]
    if fps.shape != () or not np.isfinite(fps) or float(fps) <= 0:
        problems.append(f"capture_fps must be one positive number, got {fps!r}")
    if "joint_names" in z:
        names = z["joint_names"]
        ours = [str(n) for n in asset.joint_names]
        if names.dtype.kind != "U" or names.shape != (J,) or [str(n) for n in names] != ours:
            problems.append(f"joint_names {names.tolist() if names.size <= 64 else names.shape} are not the rig's joints {ours}")
    for name, a in (("pose", pose), ("translation", translation), ("shape", shape)):
        if a.size and not np.isfinite(a).all():
            problems.append(f"{name} has {int((~np.isfinite(a)).sum())} NaN or inf value(s)")
    if problems:
        raise AssetError(path, problems)
    full = np.zeros((F, t))
    full[:, : shape.shape[1]] = shape
    notes = []
    if "vertices" in z:  # the tracker's own evaluation: tells whether the file was made with this asset
        v = z["vertices"]
        if v.ndim != 3 or v.shape[1:] != (asset.n_vertices, 3) or v.shape[0] != F:
            notes.append(f"vertices have shape {v.shape}, not ({F}, {asset.n_vertices}, 3): tracked with another body asset")
        else:
            ends = [0, F - 1]
            mesh, _ = asset.evaluate(full[ends], pose[ends], translation[ends])
            off = float(np.abs(mesh - v[ends]).max())
            if not off <= 1e-3:
                notes.append(f"the rig's body is {1000 * off:.1f} mm from the file's vertices: tracked with another body asset")
    if "tracked" in z and z["tracked"].shape == (F,) and not z["tracked"].astype(bool).all():
        lost = np.flatnonzero(~z["tracked"].astype(bool))
        notes.append(f"{lost.size} frame(s) were not tracked and hold their neighbours' values (first: {int(lost[0])})")
    return Motion(translation, pose, full, float(fps), str(path), notes)


# ------------------------------------------------------------------------------------------------ BVH
_AXES = {"X": 0, "Y": 1, "Z": 2}


def _axis_rotation(axis: int, degrees: np.ndarray) -> np.ndarray:
    """(F, 3, 3) rotations about coordinate axis ``axis`` by ``degrees`` (F,)."""
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    r = np.zeros(a.shape + (3, 3))
    i, j = (axis + 1) % 3, (axis + 2) % 3  # cyclic, so that r rotates i towards j (right-handed)
    r[..., axis, axis] = 1.0
    r[..., i, i], r[..., i, j], r[..., j, i], r[..., j, j] = c, -s, s, c
    return r


def read_bvh(path: str | Path, asset: BodyAsset, shape: np.ndarray, scale: float = 1.0) -> Motion:
    """A BVH motion (``statbody`` ``motion.bvh`` or any BVH with the rig's joint names and parents) as a
    Motion for ``asset`` at body shape ``shape`` (t,) sigma (BVH carries no shape: the root's absolute
    position becomes the translation relative to that body's root joint). ``scale`` converts the file's
    units to metres (1 for statbody's metres, 0.01 for centimetres). AssetError naming each problem.
    """
    path = Path(path)
    if not path.is_file():
        raise _problem(path, "file not found")
    if path.stat().st_size > MAX_BVH_BYTES:
        raise _problem(path, f"file is {path.stat().st_size} bytes, more than a BVH motion should be")
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except (UnicodeDecodeError, OSError) as exc:
        raise _problem(path, f"not a readable text file: {exc}") from None
    head, sep, body = text.partition("MOTION")
    if not text.lstrip().startswith("HIERARCHY") or not sep:
        raise _problem(path, "not a BVH file (expected HIERARCHY ... MOTION)")
    tokens = re.findall(r"[{}]|[^\s{}]+", head)
    names, parents, channels, offsets = [], [], [], []
    stack: list[int] = []  # open blocks: joint index, or -2 for an End Site
    pending = -1
    i = 1
    try:
        while i < len(tokens):
            tok = tokens[i]
            if tok in ("ROOT", "JOINT"):
                names.append(tokens[i + 1])
                parents.append(stack[-1] if stack else -1)
                channels.append([])
                pending = len(names) - 1
                i += 2
            elif tok == "End":  # End Site { OFFSET x y z }
                pending = -2
                i += 2
            elif tok == "{":
                stack.append(pending)
                i += 1
            elif tok == "}":
                stack.pop()
                i += 1
            elif tok == "OFFSET":
                if stack[-1] >= 0:
                    offsets.append([float(x) for x in tokens[i + 1:i + 4]])
                i += 4
            elif tok == "CHANNELS":
                if stack[-1] < 0:
                    raise ValueError("CHANNELS outside a joint")
                n = int(tokens[i + 1])
                channels[stack[-1]] = tokens[i + 2:i + 2 + n]
                i += 2 + n
            else:
                raise ValueError(f"unexpected token {tok!r}")
        if stack or not names or len(offsets) != len(names):
            raise ValueError("unbalanced braces, no joints, or a joint without OFFSET")
    except (IndexError, ValueError) as exc:
        raise _problem(path, f"malformed HIERARCHY: {exc}") from None
    if len(set(names)) != len(names):
        raise _problem(path, f"duplicate joint names in {names}")
    ours = [str(n) for n in asset.joint_names]
    unknown = [n for n in names if n not in ours]
    if unknown:
        raise _problem(path, f"joint(s) {unknown} are not joints of the rig ({', '.join(ours)}); this BVH uses another skeleton")
    for j, n in enumerate(names):
        p = parents[j]
        want = asset.joint_parents[ours.index(n)]
        if (names[p] if p >= 0 else None) != (ours[want] if want >= 0 else None):
            raise _problem(path, f"joint {n!r} has parent {names[p] if p >= 0 else None!r} in the BVH but {ours[want] if want >= 0 else None!r} in the rig")
    valid = {f"{a}{kind}" for a in "XYZ" for kind in ("position", "rotation")}
    for n, ch in zip(names, channels):
        bad = [c for c in ch if c not in valid]
        if bad:
            raise _problem(path, f"joint {n!r} has unknown channel(s) {bad}")
    m = re.match(r"\s*Frames:\s*(\d+)\s*Frame Time:\s*(\S+)\s*", body)
    if not m:
        raise _problem(path, "MOTION section must start with 'Frames: N' and 'Frame Time: T'")
    F, frame_time = int(m.group(1)), float(m.group(2))
    if F < 1 or not np.isfinite(frame_time) or frame_time <= 0:
        raise _problem(path, f"Frames {F} and Frame Time {frame_time} must be positive")
    fps = frame_rate(frame_time, m.group(2))
    rows = body[m.end():].split("\n")
    rows = [r for r in rows if r.strip()]
    n_channels = sum(len(c) for c in channels)
    if len(rows) != F:
        raise _problem(path, f"{len(rows)} frame line(s) but the header says Frames: {F}")
    try:
        data = np.array([[float(x) for x in r.split()] for r in rows])
    except ValueError as exc:
        raise _problem(path, f"frame data are not numbers: {exc}") from None
    if data.shape != (F, n_channels):
        raise _problem(path, f"each frame line must hold {n_channels} numbers (the channels), got {data.shape[1:] or 'ragged lines'}")
    if not np.isfinite(data).all():
        raise _problem(path, "frame data hold NaN or inf values")

    C = Y_UP_FROM_ASSET
    J = asset.n_joints
    rest_root = asset.joints_of(asset.shaped_vertices(np.asarray(shape, np.float64)))[0]
    pose = np.zeros((F, J, 3))
    translation = np.zeros((F, 3))
    col = 0
    root = ours.index(names[0])
    for n, ch in zip(names, channels):
        j = ours.index(n)
        rot = np.broadcast_to(np.eye(3), (F, 3, 3)).copy()
        position = np.zeros((F, 3))
        has_position = False
        for c in ch:
            axis = _AXES[c[0]]
            if c.endswith("rotation"):
                rot = rot @ _axis_rotation(axis, data[:, col])
            else:
                position[:, axis] = data[:, col] * scale
                has_position = True
            col += 1
        world = C.T @ rot @ C  # the joint's rotation in asset axes (BVH joints rest in world axes)
        O = asset.rest_frames[j]
        pose[:, j] = quaternion_to_axis_angle(matrix_to_quaternion(O.T @ world @ O))
        if j == root and has_position:  # absolute root position: OFFSET + channels, BVH (x, y, z) -> asset C^T v
            translation = (position + np.asarray(offsets[0]) * scale) @ C - rest_root
    notes = []
    absent = [n for n in ours if n not in names]
    if absent:
        notes.append(f"joint(s) {absent} are not in the BVH and stay at rest")
    return Motion(translation, pose, None, fps, str(path), notes)


def frame_rate(frame_time: float, text: str) -> float:
    """Frames per second of a BVH ``Frame Time``: a whole or NTSC (N * 1000 / 1001) rate when the printed
    frame time is that rate's to the digits given (0.03333333 -> 30), else 1 / frame_time."""
    digits = len(text.split(".")[1]) if "." in text and "e" not in text.lower() else 12
    tolerance = 0.5 * 10.0 ** -digits
    fps = 1.0 / frame_time
    for rate in (float(round(fps)), round(fps * 1.001) / 1.001):
        if rate > 0 and abs(1.0 / rate - frame_time) <= tolerance:
            return rate
    return fps


# ---------------------------------------------------------------------------------------- rotations
def axis_angle_to_quaternion(aa: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4), (w, x, y, z), of axis-angle vectors (..., 3) in radians."""
    aa = np.asarray(aa, np.float64)
    angle = np.linalg.norm(aa, axis=-1)
    half = angle / 2.0
    scale = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    return np.concatenate([np.cos(half)[..., None], aa * scale[..., None]], axis=-1)


def quaternion_to_axis_angle(q: np.ndarray) -> np.ndarray:
    """Axis-angle vectors (..., 3) of unit quaternions (..., 4), (w, x, y, z); angles in [0, pi]."""
    q = np.asarray(q, np.float64)
    q = np.where(q[..., :1] < 0, -q, q)
    s = np.linalg.norm(q[..., 1:], axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 0])
    scale = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)
    return q[..., 1:] * scale[..., None]


def matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4), (w, x, y, z), of rotation matrices (..., 3, 3) (Shepperd's method)."""
    r = np.asarray(r, np.float64)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    cands = np.stack([
        np.stack([1 + m00 + m11 + m22, r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1),
        np.stack([r[..., 2, 1] - r[..., 1, 2], 1 + m00 - m11 - m22, r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0]], -1),
        np.stack([r[..., 0, 2] - r[..., 2, 0], r[..., 0, 1] + r[..., 1, 0], 1 - m00 + m11 - m22, r[..., 1, 2] + r[..., 2, 1]], -1),
        np.stack([r[..., 1, 0] - r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1], 1 - m00 - m11 + m22], -1),
    ], -2)  # (..., 4, 4): row i is 4 q_i q, best conditioned where q_i is largest
    best = np.argmax(np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1), axis=-1)
    q = np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def continuous(q: np.ndarray) -> np.ndarray:
    """Quaternions (F, ..., 4) with signs flipped so that consecutive frames are in the same hemisphere
    (keyframe interpolation then takes the short way)."""
    q = np.array(q, np.float64)
    for f in range(1, q.shape[0]):
        flip = (q[f] * q[f - 1]).sum(axis=-1) < 0
        q[f][flip] *= -1.0
    return q


# ------------------------------------------------------------------------------------- bone channels
def rest_matrices(asset: BodyAsset, rest_joints: np.ndarray) -> np.ndarray:
    """Edit-bone matrices (..., J, 4, 4) ``[O_j | rest_j]`` for rest joints (..., J, 3)."""
    rest_joints = np.asarray(rest_joints, np.float64)
    m = np.zeros(rest_joints.shape[:-1] + (4, 4))
    m[..., :3, :3] = asset.rest_frames
    m[..., :3, 3] = rest_joints
    m[..., 3, 3] = 1.0
    return m


def _rigid_inverse(m: np.ndarray) -> np.ndarray:
    out = np.zeros_like(m)
    rt = np.swapaxes(m[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -(rt @ m[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def bone_channels(asset: BodyAsset, motion: Motion, shapes: np.ndarray, bind_shape: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Blender pose channels that reproduce ``asset.evaluate(shapes, motion.pose, motion.translation)`` on
    a rig whose rest joints are those of ``bind_shape`` (t,) (see the module docstring).

    ``shapes`` (F, t) sigma, the shape of each frame. Returns quaternions (F, J, 4) (w, x, y, z),
    continuous over frames, and locations (F, J, 3) in metres in each bone's rest frame.
    """
    shapes = np.asarray(shapes, np.float64)
    rest = asset.joints_of(asset.shaped_vertices(shapes))  # (F, J, 3)
    bind = asset.joints_of(asset.shaped_vertices(np.asarray(bind_shape, np.float64)))  # (J, 3)
    g = asset.forward_kinematics(rest, motion.pose)  # (F, J, 4, 4)
    target = g.copy()
    target[..., :3, :3] = g[..., :3, :3] @ asset.rest_frames
    target[..., :3, 3] += motion.translation[:, None, :] - (g[..., :3, :3] @ (rest - bind)[..., None])[..., 0]
    m_rest = rest_matrices(asset, bind)
    parent_space = np.broadcast_to(np.eye(4), target.shape).copy()  # P_p M_p^-1 (identity for the root)
    parents = asset.joint_parents
    parent_space[:, 1:] = target[:, parents[1:]] @ _rigid_inverse(m_rest[parents[1:]])
    local = _rigid_inverse(m_rest) @ _rigid_inverse(parent_space) @ target
    quaternions = continuous(axis_angle_to_quaternion(motion.pose))
    return quaternions, local[..., :3, 3]


def scene_rate(fps: float) -> tuple[int, float]:
    """Blender's (fps, fps_base) for a frame rate: fps / fps_base == the rate (30 -> (30, 1.0))."""
    n = max(1, int(round(fps)))
    return n, n / float(fps)
