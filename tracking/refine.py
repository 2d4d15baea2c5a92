"""The offline refinement pass (``TrackConfig.refine``, on by default for files; ``--no-refine`` for the
per-frame results as a live tracker has them): the per-frame solutions smoothed over the whole sequence,
and one shape for all of it.

Pose (translation, global rotation, joint angles): per parameter the trajectory ``s`` (F,) minimising

    sum_f w_f (s_f - z_f)^2 + lambda sum_f (s_{f-1} - 2 s_f + s_{f+1})^2

over the per-frame fits ``z`` (a constant-acceleration prior: the second difference penalised), i.e.
a zero-phase low-pass filter whose half-power frequency is ``refine_cutoff_hz``:
``lambda = (sqrt(2) - 1) / (2 - 2 cos(2 pi f_c / fps))^2`` (the gain is ``1 / (1 + lambda (2 - 2 cos w)^2)``). The weights are robust (iteratively reweighted, Cauchy
with scale ``refine_outlier`` robust standard deviations of each parameter's residuals), so one bad
frame (an arm swung the wrong way, a leg on the wrong side) is pulled to its neighbours instead of
bending the trajectory; frames without a fit (lost) have weight 0 and are interpolated, poor frames count a
quarter. All parameters are solved at once: one banded symmetric solve (LAPACK ``pbsv`` through
``scipy.linalg.solveh_banded``) of the stacked pentadiagonal systems, O(F P). Joint angles are then
projected onto the joint limits.

Heading excursions (``heading_excursions``): a run of at most ``max_excursion_s`` of poor or
re-initialised frames whose
heading jumped away by more than a person turns (``max_turn_dps``: between two consecutive fits) and
jumped back, its first and last frames both that far from the heading interpolated between the fits
before and after it (these less than 90 degrees apart), is a wrong start the tracker took and left again (a re-initialisation on poor silhouettes that came out 110-120
degrees off and the next one back: c2-03-hop-studio of ``scripts/eval_tracking_suite.py``, frames 3-8
facing backwards). Its frames are treated as frames without a fit (weight 0, interpolated from both
sides): the sequence's other frames outvote them, where the per-frame tracker could only follow them.
Longer runs are kept (interpolating every parameter over 20 frames of a hop lost the limbs' motion:
184 mm joint error against the per-frame fits' 83 mm), and so are runs the tracker fitted well: frames
20-27 of c2-11-turn-away-studio, tracked, between a legs correction and a won rival window in a fast
turn, were taken for one and interpolated (the interpolation went the short way round, which the turn
had not: 1 -> 5 swapped frames).
A single jump (a wrong start the tracker corrected, or the reverse) is not one: which side is right
is then the orientation test's call.

The global rotation is smoothed in a chart without wrap-around: the heading about the up axis
(unwrapped, so a turn through 180 degrees or several full turns stays continuous) and the remaining
tilt as a rotation vector relative to the first tracked frame's.

Shape: one shape for the whole sequence, the tracker's final estimate (that of the last frame that
informed the shape, which the shape memory has built from the information of the frames before it),
for every frame; the translation is corrected so that each frame's root joint stays where the fit put
it. (Pooling the per-frame estimates instead, weighted by each frame's own information or by the
information accumulated up to it, was measured over the simulated suite
(``scripts/eval_tracking_suite.py``) and gave statures 0-0.8 mm worse on average than the final estimate
in 5 of 6 sets: the estimate keeps converging over the sequence, so an average lags behind it.)
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solveh_banded
from scipy.spatial.transform import Rotation

from formats import rodrigues

from .body import BodyModel
from .cameras import horizontal_basis

STATUS_WEIGHT = {"tracked": 1.0, "initialised": 1.0, "poor": 0.25, "lost": 0.0}


@dataclass(frozen=True)
class Refined:
    """The refined sequence: parameters (F, P); the robust weight of each frame's fit per pose parameter
    (F, n_pose) (1 = it agreed with the smooth trajectory, 0 = ignored); the sequence's shape (t,) (None =
    no frame informed the shape, the per-frame shapes are kept); CPU seconds of the pass; the frames of
    heading excursions (``heading_excursions``), replaced by their neighbours' motion."""

    params: np.ndarray
    weights: np.ndarray
    shape: np.ndarray | None
    seconds: float
    excursions: tuple[int, ...] = ()

    def overridden_frames(self, below: float = 0.5) -> list[int]:
        """Frames where the fit of some pose parameter got a weight below ``below``."""
        return [int(f) for f in np.flatnonzero((self.weights < below).any(axis=1))]


def smoothing_weight(cutoff_hz: float, fps: float) -> float:
    """``lambda`` of a second-difference smoother with half-power frequency ``cutoff_hz`` at ``fps``."""
    w = 2.0 * np.pi * min(cutoff_hz / fps, 0.5)
    return float((np.sqrt(2.0) - 1.0) / (2.0 - 2.0 * np.cos(w)) ** 2)


def smooth(z: np.ndarray, w: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Columns ``s`` (F, C) minimising ``sum w (s - z)^2 + lam sum (second difference of s)^2`` per
    column, for data ``z`` (F, C), weights ``w`` (F, C) >= 0 and ``lam`` (C,), in one banded solve."""
    F, C = z.shape
    if F < 3:
        return z.copy()
    i = np.arange(F)
    rows = lambda k: (k >= 0) & (k <= F - 3)  # noqa: E731  second-difference rows touching a frame
    main = 1.0 * rows(i - 2) + 4.0 * rows(i - 1) + 1.0 * rows(i)
    first = -2.0 * rows(i) - 2.0 * rows(i - 1)  # (i, i+1); last entry unused
    second = 1.0 * rows(i)  # (i, i+2); last two unused
    lam = np.asarray(lam, dtype=np.float64)
    ab = np.zeros((3, C, F))  # upper banded form of the block-diagonal (column after column) system
    ab[2] = lam[:, None] * main + np.maximum(w.T, 1e-9)
    ab[1, :, 1:] = lam[:, None] * first[:-1]
    ab[0, :, 2:] = lam[:, None] * second[:-2]
    rhs = (np.where(w > 0, w * np.nan_to_num(z), 0.0)).T.reshape(-1)
    return solveh_banded(ab.reshape(3, C * F), rhs, check_finite=False).reshape(C, F).T


def robust_smooth(z: np.ndarray, w0: np.ndarray, lam: np.ndarray, k: float, floor: np.ndarray,
                  iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """``smooth`` with Cauchy weights ``1 / (1 + (r / (k sigma))^2)`` (``sigma``: each column's robust
    standard deviation of the residuals, at least ``floor`` (C,)), reweighted ``iterations`` times:
    (smoothed (F, C), weights (F, C)). The Cauchy weight lets a gross outlier go almost entirely."""
    w = w0.copy()
    s = smooth(z, w, lam)
    for _ in range(iterations):
        r = np.abs(np.nan_to_num(z) - s)
        used = w0 > 0
        mad = np.array([np.median(r[used[:, c], c]) if used[:, c].any() else 0.0 for c in range(z.shape[1])])
        sigma = np.maximum(1.4826 * mad, floor)
        w = w0 / (1.0 + (r / (k * sigma)) ** 2)
        s = smooth(z, w, lam)
    return s, np.where(w0 > 0, w / np.maximum(w0, 1e-12), 0.0)


def headings(R: np.ndarray, forward: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(F,) heading about ``up`` (rad, in (-pi, pi]) of rotations ``R`` (F, 3, 3): where the rest body's
    facing ``forward`` (3,) turns to."""
    e1, e2 = horizontal_basis(up)
    f = R @ forward
    return np.arctan2(f @ e2, f @ e1)


def rotation_chart(rot: np.ndarray, forward: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World axis-angles (F, 3) -> (unwrapped heading about ``up`` (F,) rad, tilt rotation vectors (F, 3)
    relative to the first frame's, the first frame's heading-free rotation (3, 3)); ``forward`` (3,) is
    the rest body's facing. Inverse: ``from_chart``."""
    R = rodrigues(rot)
    heading = np.unwrap(headings(R, forward, up))
    Q = rodrigues(-heading[:, None] * up) @ R
    tilt = Rotation.from_matrix(Q @ Q[0].T).as_rotvec()
    return heading, tilt, Q[0]


def from_chart(heading: np.ndarray, tilt: np.ndarray, q0: np.ndarray, up: np.ndarray) -> np.ndarray:
    """World axis-angles (F, 3) of a ``rotation_chart``."""
    R = rodrigues(heading[:, None] * up) @ rodrigues(tilt) @ q0
    return Rotation.from_matrix(R).as_rotvec()


def heading_excursions(heading: np.ndarray, have: np.ndarray, poor: np.ndarray, jump: float, max_len: int) -> np.ndarray:
    """(F,) bool: the frames of heading excursions (module doc) in ``heading`` (F,) rad of the frames
    with a fit (``have`` (F,) bool): runs of at most ``max_len`` fitted frames, all ``poor`` (F,) bool (the
    tracker's poor fits and its re-initialisations),
    entered and left by a heading change above ``jump`` rad between consecutive fits, whose first and
    last frames both lie more than ``jump`` from the heading interpolated between the fits just before
    and after the run, these two less than 90 degrees apart (else which way the body turned in between
    is open)."""
    idx = np.flatnonzero(have)
    out = np.zeros(len(heading), dtype=bool)
    if idx.size < 3:
        return out
    h = heading[idx]
    wrap = lambda a: (a + np.pi) % (2.0 * np.pi) - np.pi  # noqa: E731
    jumps = np.flatnonzero(np.abs(wrap(np.diff(h))) > jump)  # k: between fits k and k + 1
    k = 0
    while k < len(jumps) - 1:
        a, b = jumps[k], jumps[k + 1]  # the run is fits a+1 .. b
        across = wrap(h[b + 1] - h[a])
        t = (np.array([a + 1, b]) - a) / (b + 1 - a)
        dev = np.abs(wrap(h[[a + 1, b]] - (h[a] + t * across)))
        if b - a <= max_len and (dev > jump).all() and abs(across) < np.pi / 2 and poor[idx[a + 1:b + 1]].all():
            out[idx[a + 1:b + 1]] = True
            k += 2
        else:
            k += 1
    return out


def final_shape(shapes: np.ndarray, informed: np.ndarray) -> np.ndarray | None:
    """The shape (t,) of the last frame that ``informed`` (F,) bool the shape, from ``shapes`` (F, t);
    None when none did."""
    idx = np.flatnonzero(informed)
    return shapes[idx[-1]].copy() if idx.size else None


def refine(model: BodyModel, params: np.ndarray, status: list[str], shape_info: np.ndarray, fps: float,
           up: np.ndarray, forward: np.ndarray, cutoff_hz: float, outlier: float, iterations: int,
           max_turn_dps: float = 1200.0, max_excursion_s: float = 0.3) -> Refined:
    """Refine the per-frame parameters ``params`` (F, P) (NaN rows: no fit) with the frames' ``status``,
    their shape information ``shape_info`` (F, t, t) (zero = the frame did not inform the shape), at ``fps``; ``up`` (3,) world up,
    ``forward`` (3,) the rest body's facing (``orientation.rest_forward``); heading excursions by
    ``max_turn_dps`` (deg/s) lasting at most ``max_excursion_s`` are left out. See the module docstring."""
    t0 = time.thread_time()
    L = model.layout
    F = params.shape[0]
    have = np.isfinite(params).all(axis=1)
    out = params.copy()
    excursions: tuple[int, ...] = ()
    if have.sum() >= 3:
        rot = rodrigues(np.where(have[:, None], params, 0.0)[:, L.rotation])
        exc = heading_excursions(headings(rot, forward, up), have, np.isin(status, ("poor", "initialised")), np.radians(max_turn_dps) / fps,
                                 max(int(round(max_excursion_s * fps)), 1))
        excursions = tuple(int(i) for i in np.flatnonzero(exc))
        have &= ~exc
    w0 = np.array([STATUS_WEIGHT.get(s, 1.0) for s in status]) * have
    if have.sum() < 3:
        return Refined(out, np.tile(w0[:, None], (1, L.n_pose)), None, time.thread_time() - t0, excursions)
    last = np.maximum.accumulate(np.where(have, np.arange(F), -1))  # frames without a fit: the last fit's
    z = params[np.where(last >= 0, last, int(np.flatnonzero(have)[0]))]  # (continuous heading for the chart)
    # one shape for the sequence; the root joint stays where each frame's fit put it
    shape = final_shape(z[:, L.shape], have & (np.abs(shape_info).sum(axis=(1, 2)) > 0)) if model.n_shape else None
    if shape is not None:
        root_shift = (model.joint_basis[:, model.root].T @ (z[:, L.shape] - shape).T).T  # (F, 3)
        z[:, L.translation] += root_shift
        z[:, L.shape] = shape
    heading, tilt, q0 = rotation_chart(z[:, L.rotation], forward, up)
    cols = np.concatenate([z[:, L.translation], heading[:, None], tilt, z[:, L.angles]], axis=1)
    n_t, n_a = 3, L.n_dof
    # floors of the robust scale: 2 mm, 0.5 degree
    floor = np.concatenate([np.full(n_t, 0.002), np.full(4 + n_a, np.radians(0.5))])
    lam = np.full(cols.shape[1], smoothing_weight(cutoff_hz, fps))
    s, w = robust_smooth(cols, np.repeat(w0[:, None], cols.shape[1], axis=1), lam, outlier, floor, iterations)
    out[:, L.translation] = s[:, :n_t]
    out[:, L.rotation] = from_chart(s[:, n_t], s[:, n_t + 1:n_t + 4], q0, up)
    out[:, L.angles] = np.clip(s[:, n_t + 4:], model.dofs.lower, model.dofs.upper)
    out[:, L.shape] = z[:, L.shape]
    # per pose parameter weights: translation, rotation (the heading's and tilt's smallest), angles
    weights = np.concatenate([w[:, :n_t], w[:, n_t:n_t + 4].min(axis=1, keepdims=True).repeat(3, axis=1), w[:, n_t + 4:]], axis=1)
    return Refined(out, weights, shape, time.thread_time() - t0, excursions)
