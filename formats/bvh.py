"""Biovision BVH: write a body motion (the skeleton's joint motion; no mesh, no shape) and read one.

Conventions of the written file (see ``docs/asset-format.md``):

- Axes: the conventional BVH frame, +Y up, the subject facing +Z (asset (x, y, z) -> BVH (x, z, -y)).
  Blender's BVH importer with its defaults (forward -Z, up Y) maps this back onto the asset frame.
- Units: metres by default (Blender imports BVH numbers as scene units); ``units="cm"`` for tools
  that read BVH as centimetres (MotionBuilder, Maya).
- Hierarchy: one JOINT per asset joint in depth-first order, OFFSET = rest joint centre of the given
  shape relative to the parent (ROOT OFFSET 0: its position channels carry the absolute root position).
  Leaf joints end in an End Site along the joint's local +Y axis, as long as the body part it moves.
- Rotations: BVH joints have no rest orientation (every rest frame is the world frame), so the asset's
  local-frame axis-angle ``pose[j]`` (about ``joint_orientations[j]``) is written as the same
  rotation expressed in world axes, ``O_j R(pose_j) O_j^T``, as Euler angles in degrees, channel
  order Zrotation Xrotation Yrotation (matrix Rz @ Rx @ Ry), unwrapped over time.
With these, BVH forward kinematics gives exactly the joints of ``BodyAsset.evaluate``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .asset import BodyAsset, rodrigues
from .atomic import atomic_path
from .axes import Y_UP_FROM_ASSET
from .motion import motion_arrays

TO_BVH = Y_UP_FROM_ASSET  # asset (Z up, facing -Y) -> BVH (Y up, facing +Z)
UNIT_SCALE = {"m": 1.0, "cm": 100.0, "mm": 1000.0}
ROTATION_CHANNELS = "Zrotation Xrotation Yrotation"
EULER_ORDER = "ZXY"  # intrinsic: R = Rz @ Rx @ Ry, the order of ROTATION_CHANNELS


def depth_first(parents: np.ndarray) -> list[int]:
    """Joint indices in depth-first order (children in index order), the order BVH lists channels."""
    children: dict[int, list[int]] = {j: [] for j in range(-1, len(parents))}
    for j, p in enumerate(parents):
        children[int(p)].append(j)
    order, stack = [], list(reversed(children[-1]))
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children[j]))
    return order


def end_site_lengths(asset: BodyAsset, rest_vertices: np.ndarray, rest_joints: np.ndarray) -> np.ndarray:
    """(J,) length (m) of an End Site along each joint's local +Y: how far the vertices the joint
    mainly moves (skin weight >= 0.5) reach beyond it; half the parent bone where there are none."""
    w = asset.skin_weight_matrix.toarray()
    y = asset.rest_frames[:, :, 1]
    lengths = np.zeros(asset.n_joints)
    for j in range(asset.n_joints):
        mine = w[:, j] >= 0.5
        reach = (rest_vertices[mine] - rest_joints[j]) @ y[j] if mine.any() else np.zeros(1)
        parent = asset.joint_parents[j]
        fallback = 0.5 * np.linalg.norm(rest_joints[j] - rest_joints[parent]) if parent >= 0 else 0.1
        lengths[j] = reach.max() if reach.max() > 1e-3 else fallback
    return lengths


def bvh_text(asset: BodyAsset, translations, poses, shape, fps: float, units: str = "m") -> str:
    """The BVH file contents (see the module docstring for axes, units and rotation conventions)."""
    if units not in UNIT_SCALE:
        raise ValueError(f"units must be one of {', '.join(UNIT_SCALE)}, got {units!r}")
    translations, poses, shapes = motion_arrays(asset, translations, poses, shape, fps)
    if not np.allclose(shapes, shapes[0]):
        raise ValueError("a BVH skeleton has one set of bone lengths: pass a single shape (t,)")
    scale = UNIT_SCALE[units]
    parents = asset.joint_parents
    v_rest = asset.shaped_vertices(shapes[0])
    rest = asset.joints_of(v_rest)
    ends = end_site_lengths(asset, v_rest, rest)
    orient = asset.rest_frames
    world_local = rodrigues(np.einsum("jxy,fjy->fjx", orient, poses))  # O R(pose) O^T, (F, J, 3, 3) asset axes
    with warnings.catch_warnings():  # at +-90 deg about X the angles are not unique but still exact
        warnings.filterwarnings("ignore", message="Gimbal lock detected")
        euler = Rotation.from_matrix((TO_BVH @ world_local @ TO_BVH.T).reshape(-1, 3, 3)).as_euler(EULER_ORDER)
    euler = np.degrees(np.unwrap(euler.reshape(len(poses), asset.n_joints, 3), axis=0))
    root_pos = (rest[0] + translations) @ TO_BVH.T * scale

    order = depth_first(parents)
    children = {j: [c for c in order if parents[c] == j] for j in order}
    lines = ["HIERARCHY"]

    def fmt(v) -> str:
        return " ".join(f"{x:.6f}" for x in v)

    def write_joint(j: int, depth: int) -> None:
        pad = "\t" * depth
        if parents[j] < 0:
            lines.append(f"{pad}ROOT {asset.joint_names[j]}")
            offset = np.zeros(3)
            channels = f"CHANNELS 6 Xposition Yposition Zposition {ROTATION_CHANNELS}"
        else:
            lines.append(f"{pad}JOINT {asset.joint_names[j]}")
            offset = TO_BVH @ (rest[j] - rest[parents[j]]) * scale
            channels = f"CHANNELS 3 {ROTATION_CHANNELS}"
        lines.extend([f"{pad}{{", f"{pad}\tOFFSET {fmt(offset)}", f"{pad}\t{channels}"])
        for c in children[j]:
            write_joint(c, depth + 1)
        if not children[j]:
            end = TO_BVH @ orient[j][:, 1] * ends[j] * scale
            lines.extend([f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET {fmt(end)}", f"{pad}\t}}"])
        lines.append(f"{pad}}}")

    write_joint(order[0], 0)  # the one root (validated assets have exactly one)
    # BVH lists a joint's Euler angles in channel order (Z, X, Y), i.e. as returned by as_euler("ZXY")
    cols = [root_pos] + [euler[:, j] for j in order]
    motion = np.concatenate(cols, axis=1)
    lines += ["MOTION", f"Frames: {len(poses)}", f"Frame Time: {1.0 / fps:.8f}"]
    lines += [fmt(row) for row in motion]
    return "\n".join(lines) + "\n"


def write_bvh(asset: BodyAsset, path: str | Path, poses, translations, shape, fps: float,
              overwrite: bool = False, units: str = "m") -> Path:
    """Write a motion of ``asset``'s skeleton as BVH, atomically.

    Args:
        poses: (F, J, 3) axis-angle per joint in its rest frame, radians (as ``BodyAsset.evaluate``).
        translations: (F, 3) metres added to the whole body (as ``evaluate(translation=...)``).
        shape: (t',) shape parameters in sigma that set the bone lengths.
        fps: frames per second.
        units: "m" (default), "cm" or "mm" for offsets and root positions.
    """
    if Path(path).suffix.lower() != ".bvh":
        raise ValueError(f"cannot write {path} as BVH: the name must end in .bvh")
    text = bvh_text(asset, translations, poses, shape, fps, units)
    with atomic_path(path, overwrite) as tmp:
        tmp.write_text(text)
    return Path(path)

# ------------------------------------------------------------------ reading
MAX_BVH_BYTES = 200 * 1024 * 1024


@dataclass(frozen=True)
class BvhMotion:
    """A BVH file's content: joint ``names`` and ``parents`` (J,) (-1 = root; End Sites skipped), ``offsets``
    (J, 3) and ``channels`` (per joint the lower-case channel names in file order), the ``motion`` table
    (F, C) and ``frame_time`` (s). Numbers in the file's own axes and units."""

    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[list[str]]
    motion: np.ndarray
    frame_time: float


def read_bvh(path: str | Path) -> BvhMotion:
    """The skeleton and motion table of the BVH file ``path`` (untrusted: sizes and numbers are checked, a
    malformed file is a ValueError naming the line)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"BVH file {path} not found")
    if path.stat().st_size > MAX_BVH_BYTES:
        raise ValueError(f"{path}: larger than {MAX_BVH_BYTES >> 20} MiB; not read")
    tokens = path.read_text(errors="replace").split("\n")
    names, parents, offsets, channels = [], [], [], []
    stack: list[int] = []
    i = 0
    in_end = False

    def bad(msg):
        return ValueError(f"{path}:{i + 1}: {msg}")

    while i < len(tokens):
        line = tokens[i].strip()
        words = line.split()
        if not words:
            i += 1
            continue
        key = words[0].upper()
        if key == "HIERARCHY":
            pass
        elif key in ("ROOT", "JOINT"):
            if len(words) < 2:
                raise bad("joint without a name")
            names.append(" ".join(words[1:]))
            parents.append(stack[-1] if stack else -1)
            offsets.append(np.zeros(3))
            channels.append([])
        elif key == "END":
            in_end = True
        elif key == "{":
            if in_end:
                stack.append(-2)
            else:
                if not names:
                    raise bad("'{' before any joint")
                stack.append(len(names) - 1)
        elif key == "}":
            if not stack:
                raise bad("unbalanced '}'")
            if stack.pop() == -2:
                in_end = False
        elif key == "OFFSET":
            try:
                vals = np.array([float(v) for v in words[1:4]])
            except ValueError:
                raise bad("OFFSET needs three numbers") from None
            if vals.size != 3 or not np.isfinite(vals).all():
                raise bad("OFFSET needs three finite numbers")
            if not in_end:
                offsets[-1] = vals
        elif key == "CHANNELS":
            try:
                n = int(words[1])
            except (IndexError, ValueError):
                raise bad("CHANNELS needs a count") from None
            if n != len(words) - 2 or n > 6:
                raise bad(f"CHANNELS says {n} but lists {len(words) - 2}")
            channels[-1] = [w.lower() for w in words[2:]]
        elif key == "MOTION":
            break
        else:
            raise bad(f"unexpected {words[0]!r} in HIERARCHY")
        i += 1
    if not names or stack:
        raise ValueError(f"{path}: no complete HIERARCHY")
    try:
        n_frames = int(tokens[i + 1].split(":")[1])
        frame_time = float(tokens[i + 2].split(":")[1])
    except (IndexError, ValueError):
        raise ValueError(f"{path}:{i + 2}: expected 'Frames: N' and 'Frame Time: T' after MOTION") from None
    if n_frames < 1 or not (np.isfinite(frame_time) and frame_time > 0):
        raise ValueError(f"{path}: needs at least one frame and a positive frame time")
    n_ch = sum(len(c) for c in channels)
    rows = [r for r in tokens[i + 3:i + 3 + n_frames] if r.strip()]
    try:
        motion = np.array([[float(v) for v in r.split()] for r in rows])
    except ValueError:
        raise ValueError(f"{path}: the MOTION table holds something that is not a number") from None
    if motion.shape != (n_frames, n_ch) or not np.isfinite(motion).all():
        raise ValueError(f"{path}: MOTION must be {n_frames} rows of {n_ch} finite numbers, got {motion.shape}")
    return BvhMotion(names, np.array(parents), np.array(offsets), channels, motion, frame_time)


def bvh_positions(bvh: BvhMotion) -> np.ndarray:
    """World joint positions (F, J, 3) in the file's axes and units (forward kinematics)."""
    F = bvh.motion.shape[0]
    J = len(bvh.names)
    rot = np.zeros((F, J, 3, 3))
    pos = np.zeros((F, J, 3))
    col = 0
    for j in range(J):
        ch = bvh.channels[j]
        vals = bvh.motion[:, col:col + len(ch)]
        col += len(ch)
        local_t = np.tile(bvh.offsets[j], (F, 1))
        order, angles = "", []
        for k, c in enumerate(ch):
            if c.endswith("position"):
                local_t[:, "xyz".index(c[0])] = vals[:, k] + bvh.offsets[j]["xyz".index(c[0])]
            elif c.endswith("rotation"):
                order += c[0].upper()
                angles.append(vals[:, k])
        local_r = Rotation.from_euler(order, np.stack(angles, axis=1), degrees=True).as_matrix() if order else np.tile(np.eye(3), (F, 1, 1))
        p = bvh.parents[j]
        if p < 0:
            rot[:, j] = local_r
            pos[:, j] = local_t
        else:
            rot[:, j] = rot[:, p] @ local_r
            pos[:, j] = pos[:, p] + (rot[:, p] @ local_t[:, :, None])[:, :, 0]
    return pos
