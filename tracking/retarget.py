"""Retarget a BVH motion onto a statbody asset's skeleton (for ``statbody synth sequence``); the file is
read by ``formats.bvh.read_bvh``, whose rotation channels are intrinsic Euler angles in the listed order.

Axes and units: the BVH's up axis is the one along which its pelvis -> neck points in the first frame:
+Y (the usual convention, the subject facing +Z: asset (x, y, z) = BVH (x, -z, y)) or another axis
(MakeHuman writes +Z up), turned onto +Z; the skeleton is scaled so that its leg length matches the
asset's. Where the subject faces is the file's own (``synth sequence --heading`` turns it).

Time: the file's frames are interpolated linearly to the sequence's rate; a clip whose last frame is
close to its first (a walk-cycle loop, such as MakeHuman's) is looped for longer sequences. A cycle
recorded in place stays in place, as authored.

Retargeting: BVH joints are matched to the asset's roles (root, spine, arm and leg chains from
``skeleton_roles``) by common names (Hips/pelvis, LeftUpLeg/thigh/hip_l, LeftLeg/shin/knee_l,
LeftArm/upperarm/shoulder_l, LeftForeArm/elbow_l, LeftHand/wrist_l, ...). Each frame, the asset's root
takes the orientation of the BVH pelvis (up and left-right axes) and each matched limb bone is swung,
parent to child, to point where the BVH bone points; twist is not transferred. Joint limits apply.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from formats import BodyAsset
from formats.axes import Y_UP_FROM_ASSET
from formats.bvh import bvh_positions, read_bvh

from .body import skeleton_roles


ROLE_PATTERNS = {
    "shoulder": ("upperarm", "uparm", "humerus", "shldr", r"(^|[^e])arm$", "shoulder"),
    "elbow": ("forearm", "lowerarm", "loarm", "elbow", "radius"),
    "wrist": ("hand", "wrist"),
    "hip": ("upleg", "upperleg", "thigh", "femur", r"hip(?!s)"),
    "knee": ("lowerleg", "shin", "knee", "calf", "tibia", r"(^|[^p])leg$"),
    "ankle": ("foot", "ankle"),
}


def _side(name: str) -> str | None:
    """'l', 'r' or None: a ``_L`` / ``.l`` suffix, else "left"/"right" in the name, else an ``l_`` / ``lShldr``
    prefix (a lower-case word such as "lowerarm" is no side)."""
    n = name.lower()
    m = re.search(r"[_.]([lr])$", n)
    if m:
        return m.group(1)
    if "left" in n:
        return "l"
    if "right" in n:
        return "r"
    m = re.match(r"^([lr])([_.]|[A-Z])", name)
    return m.group(1) if m else None


def _strip_side(name: str) -> str:
    n = name.lower()
    if "left" in n or "right" in n:
        return n.replace("left", "").replace("right", "").strip("_.")
    if re.search(r"[_.][lr]$", n):  # UpArm_L, upperarm.l
        return n[:-2]
    if re.match(r"^[lr]([_.]|[A-Z])", name):  # l_shoulder, lShldr (not "LoArm")
        return re.sub(r"^[lr][_.]?", "", n)
    return n


def match_joints(names: list[str]) -> dict[str, int]:
    """BVH joint index for each role key ('root', 'spine_top', 'shoulder_l', 'elbow_l', ... )."""
    found: dict[str, int] = {}
    order = sorted(range(len(names)), key=lambda j: names[j].startswith("_"))  # helper joints (MakeHuman's "__UpLeg_L") last
    for role, pats in ROLE_PATTERNS.items():
        for pat in pats:  # patterns in priority order
            for j in order:
                nm = names[j]
                side = _side(nm)
                if side is None:
                    continue
                key = f"{role}_{side}"
                if key not in found and re.search(pat, _strip_side(nm)):
                    found[key] = j
    lower = [n.lower() for n in names]
    for pat in ("hips", "pelvis", "root"):
        hits = [j for j, n in enumerate(lower) if pat in n and _side(names[j]) is None]
        if hits:
            found["root"] = hits[0]
            break
    found.setdefault("root", 0)
    for pat in ("neck", "head"):
        hits = [j for j, n in enumerate(lower) if pat in n and _side(names[j]) is None]
        if hits:
            found["spine_top"] = hits[0]
            break
    return found


def retarget_bvh(asset: BodyAsset, path: str | Path, frames: int, fps: float, shape: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses (F, J, 3) and translations (F, 3) of the asset following the BVH motion in ``path``,
    resampled to ``fps`` and cut to ``frames`` (fewer when the file is shorter and not a cycle); feet on
    the floor."""
    bvh = read_bvh(path)
    found = match_joints(bvh.names)
    needed = [f"{r}_{s}" for r in ("hip", "knee", "shoulder", "elbow") for s in "lr"] + ["spine_top"]
    missing = [k for k in needed if k not in found]
    if missing:
        raise ValueError(f"{path}: cannot match BVH joints for {', '.join(missing)} (joints: {', '.join(bvh.names)})")
    raw = bvh_positions(bvh)
    src = resample(raw @ up_to_z(raw[0, found["spine_top"]] - raw[0, found["root"]]).T, found, bvh.frame_time, frames, fps)
    F = src.shape[0]
    roles = skeleton_roles(asset)
    v_rest = asset.shaped_vertices(shape)
    rest = asset.joints_of(v_rest)
    frames_o = asset.rest_frames
    names = {"l": 0, "r": 1}
    # which asset chain is left: the one with larger x (the subject's left is +X)
    arms = sorted(roles.arms, key=lambda c: -rest[c[0], 0])
    legs = sorted(roles.legs, key=lambda c: -rest[c[0], 0])
    # scale: leg length
    leg_src = np.linalg.norm(src[0, found["knee_l"]] - src[0, found["hip_l"]])
    leg_dst = np.linalg.norm(rest[legs[0][1]] - rest[legs[0][0]])
    scale = leg_dst / max(leg_src, 1e-9)
    src = src * scale
    root = roles.spine[0]
    limits = asset.joint_dof_limits.astype(np.float64)
    poses = np.zeros((F, asset.n_joints, 3))
    trans = np.zeros((F, 3))
    top = roles.spine[-2] if "neck" in bvh.names[found["spine_top"]].lower() and len(roles.spine) > 2 else roles.spine[-1]
    up_rest = rest[top] - rest[root]
    lat_rest = rest[legs[0][0]] - rest[legs[1][0]]
    # bones to swing, parent first: (asset joint, asset child, BVH from, BVH to)
    bones = []
    for side in "lr":
        arm, leg = arms[names[side]], legs[names[side]]
        bones.append((arm[0], arm[1], found[f"shoulder_{side}"], found[f"elbow_{side}"]))
        if len(arm) > 2 and f"wrist_{side}" in found:
            bones.append((arm[1], arm[2], found[f"elbow_{side}"], found[f"wrist_{side}"]))
        bones.append((leg[0], leg[1], found[f"hip_{side}"], found[f"knee_{side}"]))
        if len(leg) > 2 and f"ankle_{side}" in found:
            bones.append((leg[1], leg[2], found[f"knee_{side}"], found[f"ankle_{side}"]))
    for f in range(F):
        s = src[f]
        up = s[found["spine_top"]] - s[found["root"]]
        lat = s[found["hip_l"]] - s[found["hip_r"]]
        R = _frame(up, lat) @ _frame(up_rest, lat_rest).T
        pose = np.zeros((asset.n_joints, 3))
        pose[root] = frames_o[root].T @ Rotation.from_matrix(R).as_rotvec()
        for j, c, a, b in bones:
            g = _world_rotations(asset, shape, pose)
            cur = g[j] @ (rest[c] - rest[j])
            target = s[b] - s[a]
            swing = _swing(cur, target)
            gj = swing @ g[j]
            par = asset.joint_parents[j]
            local = g[par].T @ gj
            pose[j] = frames_o[j].T @ Rotation.from_matrix(local).as_rotvec()
            pose[j] = np.clip(pose[j], limits[j, :, 0], limits[j, :, 1])
        poses[f] = pose
        trans[f] = s[found["root"]] - rest[root]
    verts, _ = asset.evaluate(np.broadcast_to(shape, (F, shape.size)), poses, trans)
    trans[:, 2] -= verts[..., 2].min()  # the lowest foot point of the clip on the floor
    return poses, trans


def up_to_z(up: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of BVH coordinates onto the asset's, given the BVH's pelvis -> neck vector ``up``:
    for +Y up the usual (x, y, z) -> (x, -z, y), otherwise the smallest rotation taking the dominant axis
    of ``up`` (with its sign) onto +Z (the identity for +Z up)."""
    axis = int(np.argmax(np.abs(up)))
    a = np.zeros(3)
    a[axis] = np.sign(up[axis])
    if axis == 1 and a[1] > 0:
        return Y_UP_FROM_ASSET.T
    return _swing(a, np.array([0.0, 0.0, 1.0])) if a[2] < 0.5 else np.eye(3)


def resample(src: np.ndarray, found: dict, frame_time: float, frames: int, fps: float) -> np.ndarray:
    """BVH joint positions (n, B, 3) at ``frames`` frames of ``fps``, linearly interpolated between the
    file's frames. A cycle (the last frame's pose within a quarter of the thigh length of the first's,
    relative to the root) is looped, its root carried on by one lap per cycle; any other clip ends with
    the file (fewer frames)."""
    n = src.shape[0]
    leg = np.linalg.norm(src[0, found["knee_l"]] - src[0, found["hip_l"]])
    rel = src - src[:, found["root"]][:, None]
    cyclic = n > 2 and np.abs(rel[-1] - rel[0]).max() < 0.25 * leg
    t = np.arange(frames) / fps / frame_time  # in file frames
    if not cyclic:
        t = np.minimum(t[t <= n - 1 + 0.01], n - 1)  # the file's frame time is rounded
        i = np.minimum(np.floor(t).astype(int), n - 2) if n > 1 else np.zeros(len(t), int)
        w = (t - i)[:, None, None] if n > 1 else np.zeros((len(t), 1, 1))
        return src[i] * (1 - w) + src[np.minimum(i + 1, n - 1)] * w
    lap = (src[-1, found["root"]] - src[0, found["root"]]) * n / (n - 1)
    lap[2] = 0.0
    k = np.floor(t).astype(int)
    w = (t - k)[:, None, None]
    a = src[k % n] + (k // n)[:, None, None] * lap
    b = src[(k + 1) % n] + ((k + 1) // n)[:, None, None] * lap
    return a * (1 - w) + b * w


def _frame(up: np.ndarray, lateral: np.ndarray) -> np.ndarray:
    """Orthonormal (3, 3) frame with columns (lateral, forward, up) from an up and a lateral vector."""
    z = up / np.linalg.norm(up)
    x = lateral - z * (lateral @ z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _swing(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation (3, 3) taking direction ``a`` to direction ``b``."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    s = np.linalg.norm(v)
    if s < 1e-9:
        return np.eye(3)
    return Rotation.from_rotvec(v / s * np.arctan2(s, a @ b)).as_matrix()


def _world_rotations(asset: BodyAsset, shape: np.ndarray, pose: np.ndarray) -> np.ndarray:
    rest = asset.joints_of(asset.shaped_vertices(shape))
    return asset.forward_kinematics(rest[None], pose[None])[0, :, :3, :3]
