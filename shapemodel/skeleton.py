"""The statbody skeleton: joint names, hierarchy, rest frames and anatomical rotation limits.

Joint local frames (``rest_orientations``): +y along the bone towards the joint's child, +z as close to
the subject's forward direction (asset -Y) as the bone allows, +x = y cross z. With this frame, positive
rotation about local +x swings the bone forwards for every joint (shoulder/hip flexion, elbow flexion,
spine forward bend) and the knee flexes with negative x. Limits are radians about the local axes; an axis
whose limits are both 0 is not a degree of freedom.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FORWARD = np.array([0.0, -1.0, 0.0])  # subject faces -Y in the asset frame
UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class JointSpec:
    """One joint: its name, parent, the joint its bone points to, and limits (deg) about local x, y, z."""

    name: str
    parent: str | None
    child: str | None  # the bone's far end; None: the end point is given by the joint rules (e.g. head top)
    limits_deg: tuple[tuple[float, float], tuple[float, float], tuple[float, float]]


FREE = ((-180.0, 180.0),) * 3
SKELETON: tuple[JointSpec, ...] = (
    JointSpec("pelvis", None, "spine", FREE),
    JointSpec("spine", "pelvis", "chest", ((-30, 60), (-35, 35), (-30, 30))),
    JointSpec("chest", "spine", "neck", ((-20, 30), (-25, 25), (-20, 20))),
    JointSpec("neck", "chest", "head", ((-45, 60), (-70, 70), (-40, 40))),
    JointSpec("head", "neck", None, ((-30, 30), (-30, 30), (-20, 20))),
    JointSpec("shoulder_l", "chest", "elbow_l", ((-90, 180), (-90, 90), (-100, 100))),
    JointSpec("shoulder_r", "chest", "elbow_r", ((-90, 180), (-90, 90), (-100, 100))),
    JointSpec("elbow_l", "shoulder_l", "wrist_l", ((0, 150), (-90, 90), (0, 0))),
    JointSpec("elbow_r", "shoulder_r", "wrist_r", ((0, 150), (-90, 90), (0, 0))),
    JointSpec("wrist_l", "elbow_l", None, ((-70, 70), (0, 0), (-35, 35))),
    JointSpec("wrist_r", "elbow_r", None, ((-70, 70), (0, 0), (-35, 35))),
    JointSpec("hip_l", "pelvis", "knee_l", ((-30, 120), (-45, 45), (-45, 45))),
    JointSpec("hip_r", "pelvis", "knee_r", ((-30, 120), (-45, 45), (-45, 45))),
    JointSpec("knee_l", "hip_l", "ankle_l", ((-150, 0), (0, 0), (0, 0))),
    JointSpec("knee_r", "hip_r", "ankle_r", ((-150, 0), (0, 0), (0, 0))),
    JointSpec("ankle_l", "knee_l", None, ((-45, 30), (-20, 20), (-25, 25))),
    JointSpec("ankle_r", "knee_r", None, ((-45, 30), (-20, 20), (-25, 25))),
)
JOINT_NAMES: tuple[str, ...] = tuple(j.name for j in SKELETON)
JOINT_PARENTS: np.ndarray = np.array(
    [-1 if j.parent is None else JOINT_NAMES.index(j.parent) for j in SKELETON], dtype=np.int32
)
# Each joint's bone runs from it to BONE_CHILD[j], or (-1) to a surface end point (leaf joints).
BONE_CHILD: np.ndarray = np.array(
    [-1 if j.child is None else JOINT_NAMES.index(j.child) for j in SKELETON], dtype=np.int64
)
LEAF_JOINTS: tuple[str, ...] = tuple(j.name for j in SKELETON if j.child is None)
# index of each joint's mirror image (left <-> right; centre joints map to themselves)
MIRROR: np.ndarray = np.array(
    [JOINT_NAMES.index(n[:-1] + {"l": "r", "r": "l"}[n[-1]]) if n[-2:] in ("_l", "_r") else i
     for i, n in enumerate(JOINT_NAMES)], dtype=np.int64
)


def dof_limits() -> np.ndarray:
    """(J, 3, 2) float32 rotation limits in radians about each joint's local x, y, z."""
    return np.deg2rad(np.array([j.limits_deg for j in SKELETON], dtype=np.float64)).astype(np.float32)


def bone_frame(direction: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose columns are local x, y, z for a bone pointing along ``direction`` (3,)."""
    y = direction / np.linalg.norm(direction)
    z = FORWARD - y * (FORWARD @ y)
    if np.linalg.norm(z) < 1e-6:  # bone along the forward axis: use up instead
        z = UP - y * (UP @ y)
    z /= np.linalg.norm(z)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=1)


def bone_tips(joints: np.ndarray, end_points: dict[str, np.ndarray]) -> np.ndarray:
    """(..., J, 3) far end of every joint's bone: its child joint, or ``end_points[name]`` for leaf joints.

    ``joints`` (..., J, 3); ``end_points`` leaf joint name -> (..., 3).
    """
    tips = np.array(joints, dtype=np.float64, copy=True)
    has_child = BONE_CHILD >= 0
    tips[..., has_child, :] = joints[..., BONE_CHILD[has_child], :]
    for name in LEAF_JOINTS:
        tips[..., JOINT_NAMES.index(name), :] = end_points[name]
    return tips


def bone_directions(joints: np.ndarray, tips: np.ndarray) -> np.ndarray:
    """(..., J, 3) unit direction of every bone, from joint centres and bone tips (..., J, 3)."""
    d = np.asarray(tips, np.float64) - np.asarray(joints, np.float64)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def rest_orientations(joints: np.ndarray, end_points: dict[str, np.ndarray]) -> np.ndarray:
    """(J, 3, 3) rest frames from joint centres (J, 3) and the bone end of leaf joints (name -> (3,))."""
    tips = bone_tips(joints, end_points)
    return np.stack([bone_frame(tips[j] - joints[j]) for j in range(len(SKELETON))])
