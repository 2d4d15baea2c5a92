"""Joint accuracy and orientation of a track against ground truth joints (evaluation only; the tracker
never reads ground truth).

``joint_accuracy`` compares estimated joints with true ones, joint by joint where the names agree:

- joint error (m): per frame the mean distance over the common joints. For the same skeleton (our
  simulator's sequences) the distances are exact; with ``remove_offset`` (the ``../shared/sequences``
  truth, another skeleton's joint definitions) each joint's mean offset, expressed in the true body
  frame, is removed first, as ``../shared/sequences/README.md`` prescribes (body frame per frame:
  lateral = hip_r - hip_l (the subject's right), up = pelvis -> neck, forward = up x right);
- front/back or left/right swap per frame: the estimated shoulder_l -> shoulder_r or hip_l -> hip_r
  vector points against the truth's (negative dot product);
- limb swap per frame: for a left/right pair of limb joints (elbows, wrists, knees, ankles) the crossed
  assignment (estimated left at the true right and vice versa) is closer than the straight one by more
  than ``limb_margin_m`` (summed over the pair): a leg or arm tracked on the wrong side.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LIMB_PAIRS = (("elbow_l", "elbow_r"), ("wrist_l", "wrist_r"), ("knee_l", "knee_r"), ("ankle_l", "ankle_r"))
LATERAL_PAIRS = (("shoulder_l", "shoulder_r"), ("hip_l", "hip_r"))


@dataclass(frozen=True)
class JointAccuracy:
    """Per frame (F,): ``error_m`` mean joint distance (m), ``facing_swap`` (shoulder or hip left -> right
    against the truth's), ``limb_swap`` (a limb pair crossed); ``joint_error_m`` (F, J) each joint's
    distance; ``joints``: the names compared (J)."""

    error_m: np.ndarray
    joint_error_m: np.ndarray
    facing_swap: np.ndarray
    limb_swap: np.ndarray
    joints: tuple[str, ...]

    @property
    def swapped(self) -> np.ndarray:
        """(F,) bool: frames with any swap."""
        return self.facing_swap | self.limb_swap

    def summary(self) -> dict:
        """Mean, median, 95th percentile and max joint error (mm) and the swapped-frame counts."""
        e = 1000.0 * self.error_m
        return {"joint_error_mm": float(e.mean()), "joint_error_mm_median": float(np.median(e)),
                "joint_error_mm_p95": float(np.percentile(e, 95)), "joint_error_mm_max": float(e.max()),
                "swapped_frames": int(self.swapped.sum()), "facing_swap_frames": int(self.facing_swap.sum()),
                "limb_swap_frames": int(self.limb_swap.sum()),
                "per_joint_mm": {n: round(float(v), 1) for n, v in zip(self.joints, 1000.0 * self.joint_error_m.mean(axis=0))}}


def body_frames(joints: np.ndarray, index: dict[str, int]) -> np.ndarray:
    """(F, 3, 3) right-handed orthonormal body frames of joints (F, J, 3): columns the subject's right,
    forward and up."""
    lat = joints[:, index["hip_r"]] - joints[:, index["hip_l"]]
    up = joints[:, index["neck"]] - joints[:, index["pelvis"]]
    z = up / np.linalg.norm(up, axis=1, keepdims=True)
    x = lat - z * (lat * z).sum(axis=1, keepdims=True)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return np.stack([x, np.cross(z, x), z], axis=2)


def joint_accuracy(true: np.ndarray, true_names, est: np.ndarray, est_names, remove_offset: bool = False,
                   limb_margin_m: float = 0.1) -> JointAccuracy:
    """Compare estimated joints ``est`` (F, J', 3) with ``true`` (F, J, 3) (metres) over the joint names
    both have (see the module docstring)."""
    ti = {str(n): i for i, n in enumerate(true_names)}
    ei = {str(n): i for i, n in enumerate(est_names)}
    common = tuple(n for n in ti if n in ei)
    if not common:
        raise ValueError("the estimated and true joints have no joint names in common")
    T = np.asarray(true, dtype=np.float64)[:, [ti[n] for n in common]]
    E = np.asarray(est, dtype=np.float64)[:, [ei[n] for n in common]]
    if T.shape[0] != E.shape[0]:
        raise ValueError(f"{E.shape[0]} estimated frames for {T.shape[0]} true ones")
    idx = {n: i for i, n in enumerate(common)}
    E_cmp = E
    if remove_offset:
        R = body_frames(T, idx)  # (F, 3, 3)
        local = np.einsum("fji,fkj->fki", R, E - T)  # R^T (e - t) per joint
        E_cmp = E - np.einsum("fij,kj->fki", R, local.mean(axis=0))
    per_joint = np.linalg.norm(E_cmp - T, axis=2)
    facing = np.zeros(T.shape[0], dtype=bool)
    for a, b in LATERAL_PAIRS:
        if a in idx and b in idx:
            facing |= ((E[:, idx[b]] - E[:, idx[a]]) * (T[:, idx[b]] - T[:, idx[a]])).sum(axis=1) < 0
    limb = np.zeros(T.shape[0], dtype=bool)
    for a, b in LIMB_PAIRS:
        if a in idx and b in idx:
            ea, eb, ta, tb = E_cmp[:, idx[a]], E_cmp[:, idx[b]], T[:, idx[a]], T[:, idx[b]]
            straight = np.linalg.norm(ea - ta, axis=1) + np.linalg.norm(eb - tb, axis=1)
            crossed = np.linalg.norm(ea - tb, axis=1) + np.linalg.norm(eb - ta, axis=1)
            limb |= crossed < straight - limb_margin_m
    return JointAccuracy(per_joint.mean(axis=1), per_joint, facing, limb, common)
