"""Retarget a BVH motion onto a statbody asset's skeleton (for ``statbody synth sequence``); the file is
read by ``formats.bvh.read_bvh``, whose rotation channels are intrinsic Euler angles in the listed order.

Axes and units: BVH is +Y up with the subject facing +Z (asset (x, y, z) = BVH (x, -z, y)); a file whose
spine (root -> neck in the first frame) runs along another axis (Z-up exporters, such as MakeHuman's) is
turned so that this axis is up. The skeleton is scaled so that its leg length matches the asset's.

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
    n = name.lower()
    if "left" in n or re.search(r"(^l[_.]?[a-z])|([_.][lL]$)|(^l(?=[A-Z]))", name) or re.match(r"^l[A-Z]", name):
        return "l"
    if "right" in n or re.search(r"(^r[_.]?[a-z])|([_.][rR]$)", name) or re.match(r"^r[A-Z]", name):
        return "r"
    return None


def _strip_side(name: str) -> str:
    n = name.lower()
    if "left" in n or "right" in n:
        return n.replace("left", "").replace("right", "").strip("_.")
    if re.search(r"[_.][lr]$", n):  # a side suffix (UpArm_L): the name's first letter is not a side
        return n[:-2]
    return re.sub(r"^[lr][_.]?", "", n)


def match_joints(names: list[str]) -> dict[str, int]:
    """BVH joint index for each role key ('root', 'spine_top', 'shoulder_l', 'elbow_l', ... )."""
    found: dict[str, int] = {}
    order = sorted(range(len(names)), key=lambda j: names[j].startswith("_"))  # helper joints (__UpLeg_L) last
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
    resampled to ``fps`` and cut to ``frames`` (fewer when the file is shorter); feet on the floor."""
    bvh = read_bvh(path)
    found = match_joints(bvh.names)
    needed = [f"{r}_{s}" for r in ("hip", "knee", "shoulder", "elbow") for s in "lr"] + ["spine_top"]
    missing = [k for k in needed if k not in found]
    if missing:
        raise ValueError(f"{path}: cannot match BVH joints for {', '.join(missing)} (joints: {', '.join(bvh.names)})")
    src = bvh_positions(bvh)
    spine = src[0, found["spine_top"]] - src[0, found["root"]]
    k = int(np.argmax(np.abs(spine)))
    if k == 1 and spine[1] > 0:  # the BVH convention: +Y up
        src = src @ Y_UP_FROM_ASSET  # BVH (x, y, z) -> asset (x, -z, y), the inverse rotation
    else:  # another up axis: the smallest rotation taking it to +Z
        axis = np.zeros(3)
        axis[k] = np.sign(spine[k])
        R = Rotation.align_vectors([[0.0, 0.0, 1.0]], [axis])[0].as_matrix()
        src = src @ R.T
    n_src = src.shape[0]
    at = np.arange(frames) / fps / bvh.frame_time  # BVH frame of each output frame, interpolated (nearest
    at = np.minimum(at[at <= n_src - 1 + 1e-3], n_src - 1)  # frames would repeat one in four from 24 to 30 fps)
    i0 = np.minimum(np.floor(at).astype(int), n_src - 1)
    i1 = np.minimum(i0 + 1, n_src - 1)
    a = (at - i0)[:, None, None]
    src = (1.0 - a) * src[i0] + a * src[i1]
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
