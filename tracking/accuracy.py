"""Joint accuracy and orientation of a track against the truth: joint error and swapped frames.

Joints are compared by name (statbody's ``pelvis``, ``neck``, ``head``, ``shoulder_l`` ... ``ankle_r``, the
names of ``../shared/sequences`` too). Two ways, as ``../shared/sequences/README.md`` prescribes:

- ``exact``: the truth comes from the same skeleton (statbody's simulator renders the asset), so the
  error is the plain distance between estimated and true joint positions;
- ``offset``: the truth comes from another skeleton whose joints sit elsewhere inside the body, so each
  joint's mean offset is removed first, expressed in the true body frame of each frame (lateral =
  hip_l - hip_r, up = pelvis -> neck of the true joints): error = ``|d_f - mean_f(d_f)|`` with
  ``d_f = B_f^T (est_f - true_f)``.

A frame is **swapped** when the estimated shoulder or hip left -> right vector points against the
truth's (more than 90 degrees apart): the body is tracked facing backwards (front/back) or with its
sides exchanged (left/right, a mirror image), which the outline and the surface error barely show.
A frame has a **limb swap** when, for a left/right pair of limb joints (elbows, wrists, knees,
ankles), the crossed assignment (the estimated left one at the true right one and vice versa) is closer
than the straight one by more than ``LIMB_MARGIN_M`` summed over the pair, on the compared (offset-free)
positions: an arm swung forward for backward, or the legs crossed, with the body facing the right way.
It is not a swap by the definition above (the shoulders and hips are right), and is counted apart.
A frame has a **mirrored swing** when, for the wrists or the ankles, the left one is ahead of the right
one (relative to its shoulder / hip, along each body's own forward axis) where the truth has it behind,
both by at least ``SWING_MARGIN_M``: the arms or legs swung in the opposite phase, each on its own side
(a front and a side camera see nearly the same silhouettes); the limb swap's crossed assignment sees only
some of those frames, as the two sides stay apart (an arm's wrist 0.3-0.4 m from the other's).
Arrays: joints (F, J, 3) metres; frames where the estimate is missing (NaN) are left out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MODES = ("exact", "offset")
LIMB_PAIRS = (("elbow_l", "elbow_r"), ("wrist_l", "wrist_r"), ("knee_l", "knee_r"), ("ankle_l", "ankle_r"))
LIMB_MARGIN_M = 0.1
SWING_PAIRS = (("wrist_l", "wrist_r", "shoulder_l", "shoulder_r"), ("ankle_l", "ankle_r", "hip_l", "hip_r"))
SWING_MARGIN_M = 0.1


@dataclass(frozen=True)
class JointAccuracy:
    """Joint error of a track (millimetres) and its swapped frames.

    mode: ``exact`` | ``offset`` (module doc); joints: the names compared; per_frame_mm (F,): mean over
    the joints per frame (NaN where the estimate is missing); mean_mm, p95_mm, max_mm: over the frames;
    per_joint_mm: mean over the frames per joint; shoulders_swapped, hips_swapped (F,) bool per frame;
    swapped (F,) bool (either); swapped_frames: their count; limbs_swapped (F,) bool: a limb swap (module
    doc); limb_swapped_frames: their count; swings_mirrored (F,) bool: a mirrored swing (module doc);
    swing_mirrored_frames: their count.
    """

    mode: str
    joints: tuple[str, ...]
    per_frame_mm: np.ndarray
    mean_mm: float
    p95_mm: float
    max_mm: float
    per_joint_mm: dict
    shoulders_swapped: np.ndarray
    hips_swapped: np.ndarray
    swapped: np.ndarray
    swapped_frames: int
    limbs_swapped: np.ndarray
    limb_swapped_frames: int
    swings_mirrored: np.ndarray
    swing_mirrored_frames: int

    def to_json(self) -> dict:
        return {"mode": self.mode, "joints": list(self.joints), "mean_mm": self.mean_mm, "p95_mm": self.p95_mm,
                "max_mm": self.max_mm, "per_joint_mm": self.per_joint_mm, "swapped_frames": self.swapped_frames,
                "shoulder_swapped_frames": int(self.shoulders_swapped.sum()), "hip_swapped_frames": int(self.hips_swapped.sum()),
                "swapped": [int(f) for f in np.flatnonzero(self.swapped)],
                "limb_swapped_frames": self.limb_swapped_frames, "limbs_swapped": [int(f) for f in np.flatnonzero(self.limbs_swapped)],
                "swing_mirrored_frames": self.swing_mirrored_frames,
                "swings_mirrored": [int(f) for f in np.flatnonzero(self.swings_mirrored)],
                "per_frame_mm": [None if not np.isfinite(v) else round(float(v), 2) for v in self.per_frame_mm]}


def body_frames(joints: np.ndarray, index: dict) -> np.ndarray:
    """(F, 3, 3) body frames, columns (lateral, forward, up): up = pelvis -> neck, lateral = hip_l - hip_r
    made orthogonal to it, forward = up x lateral (the subject faces it)."""
    up = joints[:, index["neck"]] - joints[:, index["pelvis"]]
    up /= np.linalg.norm(up, axis=1, keepdims=True)
    lat = joints[:, index["hip_l"]] - joints[:, index["hip_r"]]
    lat -= up * (lat * up).sum(axis=1, keepdims=True)
    lat /= np.linalg.norm(lat, axis=1, keepdims=True)
    return np.stack([lat, np.cross(up, lat), up], axis=2)


def _reversed(est: np.ndarray, true: np.ndarray, index_e: dict, index_t: dict, left: str, right: str) -> np.ndarray:
    a = est[:, index_e[left]] - est[:, index_e[right]]
    b = true[:, index_t[left]] - true[:, index_t[right]]
    return (a * b).sum(axis=1) < 0.0


def joint_accuracy(est: np.ndarray, est_names, true: np.ndarray, true_names, mode: str) -> JointAccuracy:
    """Joint error and swapped frames of estimated joints ``est`` (F, J, 3) named ``est_names`` against
    the truth ``true`` (F, K, 3) named ``true_names`` (``mode``: module doc). Needs pelvis, neck and both
    shoulders and hips among the common names."""
    if mode not in MODES:
        raise ValueError(f"unknown joint comparison {mode!r}; expected one of {', '.join(MODES)}")
    est_names, true_names = [str(n) for n in est_names], [str(n) for n in true_names]
    if est.shape[0] != true.shape[0]:
        raise ValueError(f"the track has {est.shape[0]} frames, the truth {true.shape[0]}")
    common = [n for n in true_names if n in est_names]
    needed = {"pelvis", "neck", "shoulder_l", "shoulder_r", "hip_l", "hip_r"}
    if not needed <= set(common):
        raise ValueError(f"joints {', '.join(sorted(needed - set(common)))} are not in both the track and the truth")
    ie, it = {n: i for i, n in enumerate(est_names)}, {n: i for i, n in enumerate(true_names)}
    e = np.asarray(est, dtype=np.float64)[:, [ie[n] for n in common]]
    t = np.asarray(true, dtype=np.float64)[:, [it[n] for n in common]]
    ok = np.isfinite(e).all(axis=(1, 2))
    d = e - t
    index = {n: i for i, n in enumerate(common)}
    B = body_frames(t, index)  # the true body frames, (F, 3, 3)
    if mode == "offset":
        local = np.einsum("fki,fjk->fji", B, d)  # B^T d per joint
        local -= np.nanmean(np.where(ok[:, None, None], local, np.nan), axis=0)
        d = local
    err = np.linalg.norm(d, axis=2) * 1000.0  # (F, J) mm
    err[~ok] = np.nan
    per_frame = np.full(len(ok), np.nan)
    per_frame[ok] = err[ok].mean(axis=1)
    good = per_frame[ok]
    sh = _reversed(np.asarray(est, float), np.asarray(true, float), ie, it, "shoulder_l", "shoulder_r") & ok
    hp = _reversed(np.asarray(est, float), np.asarray(true, float), ie, it, "hip_l", "hip_r") & ok
    swapped = sh | hp
    compared = t + (np.einsum("fij,fkj->fki", B, d) if mode == "offset" else d)
    limbs = np.zeros(len(ok), dtype=bool)
    for a, b in LIMB_PAIRS:
        if a in index and b in index:
            ea, eb, ta, tb = compared[:, index[a]], compared[:, index[b]], t[:, index[a]], t[:, index[b]]
            straight = np.linalg.norm(ea - ta, axis=1) + np.linalg.norm(eb - tb, axis=1)
            crossed = np.linalg.norm(ea - tb, axis=1) + np.linalg.norm(eb - ta, axis=1)
            limbs |= crossed < straight - LIMB_MARGIN_M
    limbs &= ok
    swings = _mirrored_swings(compared, t, B, index) & ok
    return JointAccuracy(
        mode=mode, joints=tuple(common), per_frame_mm=per_frame,
        mean_mm=float(good.mean()) if good.size else float("nan"),
        p95_mm=float(np.percentile(good, 95)) if good.size else float("nan"),
        max_mm=float(good.max()) if good.size else float("nan"),
        per_joint_mm={n: float(err[ok, j].mean()) if ok.any() else float("nan") for j, n in enumerate(common)},
        shoulders_swapped=sh, hips_swapped=hp, swapped=swapped, swapped_frames=int(swapped.sum()),
        limbs_swapped=limbs, limb_swapped_frames=int(limbs.sum()),
        swings_mirrored=swings, swing_mirrored_frames=int(swings.sum()))


def _mirrored_swings(est: np.ndarray, true: np.ndarray, true_frames: np.ndarray, index: dict) -> np.ndarray:
    """(F,) bool: a mirrored swing (module doc) of ``est`` against ``true`` (F, J, 3, joints by ``index``; its
    body frames ``true_frames`` (F, 3, 3))."""
    out = np.zeros(len(est), dtype=bool)
    forward_e, forward_t = body_frames(est, index)[:, :, 1], true_frames[:, :, 1]
    for a, b, ra, rb in SWING_PAIRS:
        if not {a, b, ra, rb} <= set(index):
            continue
        ahead = lambda j, fwd: np.einsum("fk,fk->f", (j[:, index[a]] - j[:, index[ra]]) - (j[:, index[b]] - j[:, index[rb]]), fwd)  # noqa: E731
        e, t = ahead(est, forward_e), ahead(true, forward_t)
        out |= (e * t < 0) & (np.abs(e) >= SWING_MARGIN_M) & (np.abs(t) >= SWING_MARGIN_M)
    return out
