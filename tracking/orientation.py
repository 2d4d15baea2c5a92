"""Orientation that cannot silently flip: the front/back and left/right limb hypothesis test.

Why silhouettes leave it open: a camera that looks at the body along its front-back axis sees the same
outline of the body and of its depth reflection (the body mirrored through its own coronal plane: facing
the other way, left and right limbs exchanged, every joint still within its limits). Only views from
the side tell them apart, and only while the pose is not front/back symmetric: a bent knee (knees bend
one way, so the reflected body must bend its knee the other way relative to the image), feet pointing
forward, an arm swung forward, the trunk leaning. A standing start facing (or backing onto) two cameras
is the worst case. Likewise, at the same facing, a stride seen from the front or back leaves open which
leg is forward: the legs exchanged (``exchange_legs``) is the second hypothesis.

So the tracker keeps the alternatives (``Orientation``, ``HYPOTHESES``):

- at every (re-)initialisation both alternatives of the fitted start are fitted too and the better one
  is compared with it by the silhouette overlap (``arms.silhouette_mismatch``); unless one is clearly
  better, a reflection is kept alive as a rival track for up to ``orientation_window`` frames, each frame
  fitted from its own prediction, and the evidence (the difference of the two mismatches, summed over
  the frames) decides (an undecided legs exchange is dropped: in a short stride, where it is undecided,
  the two are nearly the same body, and tracking it beside the fit doubled the cost of most frames of a
  walk). When the rival wins, the frames of the window are rewritten with its track (offline outputs
  are then right from the window's first frame; live use gets the right track from the decision on).
- later (every ``orientation_check_every`` frames, and on every frame whose overlap got worse) the same
  test runs on the current fit: clearly better -> the track switches (a swap the tracker had introduced
  is undone), about equal -> a rival window opens again.

Every decision is logged per frame (``OrientationRecord``) and lands in ``metrics.json``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from formats import BodyAsset, rodrigues

from .arms import half_masks, silhouette_mismatch
from .body import BodyModel, skeleton_roles
from .cameras import horizontal_basis
from .fit import Fitter, FitResult


@dataclass(frozen=True)
class SkeletonMirror:
    """The left/right mirror of an asset's skeleton, in rest coordinates.

    partner (J,): each joint's mirror joint (itself on the spine); maps (J, 3, 3): the joint's local
    axis-angle -> its partner's (an axial vector mirrored through the sagittal plane, ``-S w`` in world
    rest coordinates); lateral, up (3,): the rest body's left-right and up axes.
    """

    partner: np.ndarray
    maps: np.ndarray
    lateral: np.ndarray
    up: np.ndarray


def skeleton_mirror(asset: BodyAsset) -> SkeletonMirror:
    """The ``SkeletonMirror`` of ``asset``: the sagittal plane through the root, normal to the line
    between the two legs' first joints; each joint's partner the joint nearest its mirrored rest position."""
    roles = skeleton_roles(asset)
    rest = asset.joints_of(asset.mean_vertices.astype(np.float64))
    if len(roles.legs) != 2:
        raise ValueError(f"the skeleton has {len(roles.legs)} legs; the left/right mirror needs two")
    lat = rest[roles.legs[0][0]] - rest[roles.legs[1][0]]
    up = np.array([0.0, 0.0, 1.0])
    lat = lat - (lat @ up) * up
    lat /= np.linalg.norm(lat)
    S = np.eye(3) - 2.0 * np.outer(lat, lat)
    root = roles.spine[0]
    mirrored = rest[root] + (rest - rest[root]) @ S
    d = np.linalg.norm(mirrored[:, None] - rest[None], axis=2)
    partner = np.argmin(d, axis=1)
    if not (partner[partner] == np.arange(asset.n_joints)).all():
        raise ValueError("the skeleton is not left/right symmetric (no one-to-one mirror joints)")
    O = asset.rest_frames
    maps = -np.einsum("kji,jl,klm->kim", O[partner], S, O)  # O_partner^T (-S) O_j
    snapped = np.round(maps)
    if np.abs(maps - snapped).max() < 0.05:  # mirrored rest frames: each axis maps to one axis (up to sign)
        maps = snapped
    return SkeletonMirror(partner, maps, lat, up)


def reflect(model: BodyModel, mirror: SkeletonMirror, params: np.ndarray) -> np.ndarray:
    """``params`` (P,) of the depth reflection of the body: mirrored through its own coronal plane
    through the root joint, i.e. turned by 180 degrees about its up axis with the left and right joint
    angles exchanged (mirrored). From a camera on the body's front-back axis its outline is the same."""
    L = model.layout
    pose = model.asset_pose(params[L.rotation], params[L.angles])
    out = np.einsum("jab,jb->ja", mirror.maps, pose)[np.argsort(mirror.partner)]  # out[partner[j]] = maps[j] pose[j]
    W = rodrigues(params[L.rotation]) @ rodrigues(np.pi * mirror.up)
    out[model.root] = model.frames[model.root].T @ _rotvec(W)
    lo, hi = model.lower_upper()
    return np.clip(model.params_from_pose(params[L.translation], out, params[L.shape]), lo, hi)


def exchange_legs(model: BodyModel, mirror: SkeletonMirror, params: np.ndarray) -> np.ndarray:
    """``params`` (P,) with the two legs' joint angles exchanged (each leg takes its partner's mirrored
    angles): the left leg forward for the right one, at the same facing."""
    L = model.layout
    pose = model.asset_pose(params[L.rotation], params[L.angles])
    out = pose.copy()
    for chain in model.roles.legs:
        for j in chain:
            out[mirror.partner[j]] = mirror.maps[j] @ pose[j]
    lo, hi = model.lower_upper()
    return np.clip(model.params_from_pose(params[L.translation], out, params[L.shape]), lo, hi)


HYPOTHESES = {"reflect": reflect, "legs": exchange_legs}  # the alternatives tested against a fit
WINDOWED = ("reflect",)  # the alternatives an undecided test keeps alive as a rival (the others: decided at once)
DISTINCT_M = 0.1  # an alternative is tested only when it moves some joint farther than this (m)


def _rotvec(R: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.ascontiguousarray(R))[0].ravel()


def rest_forward(model: BodyModel) -> np.ndarray:
    """(3,) unit horizontal direction the rest body faces: where the feet point (the mean of the vertices
    skinned mostly to the last joint of each leg, from that joint), as no axis convention is assumed."""
    d = np.zeros(3)
    for chain in model.roles.legs:
        foot = model.dominant_joint == chain[-1]
        d += model.mean[foot].mean(axis=0) - model.joint_mean[chain[-1]]
    d[2] = 0.0
    return d / np.linalg.norm(d)


def facing(model: BodyModel, params: np.ndarray, forward: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(3,) unit horizontal direction (world, normal to ``up``) the body of ``params`` faces, for the rest
    body's ``forward`` (``rest_forward``)."""
    f = rodrigues(params[model.layout.rotation]) @ forward
    f = f - (f @ up) * up
    return f / max(np.linalg.norm(f), 1e-12)


# ------------------------------------------------------------------ the decision over frames
@dataclass
class OrientationRecord:
    """One frame's orientation, as ``metrics.json`` holds it: ``facing_deg`` the heading of the output
    body about the up axis (deg, world); ``test``: the hypothesis test run on this frame (None, or
    ``{"kind": "reflect" | "legs", "kept": mismatch of the track, "rival": mismatch of the better
    hypothesis, its depth reflection or its legs exchanged}``, or ``"rival reflect"`` for a frame of a
    rival window); ``rival_evidence``: while a rival is tracked, the summed
    difference of the mismatches so far (rival minus track, in observed silhouette areas; > 0: the track
    explains the silhouettes better); ``decision``: None, ``kept`` (the track won), ``switched``
    (the rival won: from this frame on it is the track), ``rewritten`` (this frame was rewritten with
    the winning rival's fit), ``corrected`` (a later test found the reflection clearly better)."""

    facing_deg: float | None = None
    test: dict | None = None
    rival_evidence: float | None = None
    decision: str | None = None


@dataclass
class Rival:
    """A hypothesis tracked beside the track: its ``kind`` (a key of ``HYPOTHESES``), its parameters now
    and one frame before, the frame its window started, the summed evidence and its fitted parameters per
    frame (to rewrite the window when it wins)."""

    kind: str
    x: np.ndarray
    prev: np.ndarray
    start: int
    evidence: float = 0.0
    history: dict[int, np.ndarray] = field(default_factory=dict)


@dataclass
class Turn:
    """What ``Orientation`` did to one frame: the (possibly switched) fit ``res`` with its mismatch
    ``score`` (None = not computed), the previous-frame parameters to predict from when the track
    switched (else None), frames to rewrite (frame -> params) and the frame's record."""

    res: FitResult
    score: float | None
    prev: np.ndarray | None
    rewrite: dict[int, np.ndarray]
    record: OrientationRecord


class Orientation:
    """The front/back hypothesis test of a tracker (see the module docstring): ``start`` after every
    (re-)initialisation, ``step`` after every tracked frame's fit."""

    def __init__(self, fitter: Fitter, cams, up: np.ndarray, config):
        self.fitter = fitter
        self.model = fitter.model
        self.cams = cams
        self.up = up
        self.config = config
        self.mirror = skeleton_mirror(self.model.asset)
        self.forward = rest_forward(self.model)
        self.rival: Rival | None = None

    # ------------------------------------------------------------- tests
    def _test(self, frame: int, views, sils, res: FitResult, score: float | None, prev: np.ndarray | None,
              record: OrientationRecord, at_start: bool) -> Turn:
        """Fit the hypotheses (``HYPOTHESES``: the reflection of ``res`` and its legs exchanged) for
        ``orientation_screen`` steps each, the better one for the rest of the test's steps; switch to it
        when clearly better, open a rival window when the two are about equal (and none is open), else
        keep ``res``."""
        cfg = self.config
        fitter = self.fitter
        masks = half_masks(sils)
        if score is None:
            score = silhouette_mismatch(fitter, res.params, self.cams, masks)
        n = cfg.init_iterations if at_start else cfg.orientation_iterations
        screen = min(cfg.orientation_screen, n)
        here = self.model.kinematics(res.params).pos
        starts = [(kind, make(self.model, self.mirror, res.params)) for kind, make in HYPOTHESES.items()]
        starts = [(kind, x) for kind, x in starts  # an alternative that barely moves a joint is none (legs side by side)
                  if np.linalg.norm(self.model.kinematics(x).pos - here, axis=1).max() > DISTINCT_M]
        tried = [(kind, fitter.fit(views, x, None, shape=False, iterations=screen)) for kind, x in starts]
        kind, r = min(tried, key=lambda t: silhouette_mismatch(fitter, t[1].params, self.cams, masks))
        if n > screen:
            r = fitter.fit(views, r.params, None, shape=False, iterations=n - screen)
        rscore = silhouette_mismatch(fitter, r.params, self.cams, masks)
        record.test = {"kind": kind, "kept": _num(score), "rival": _num(rscore)}
        gain = rscore - score  # > 0: the track explains the silhouettes better
        margin = cfg.orientation_margin if kind in WINDOWED else cfg.orientation_legs_margin
        if gain < -margin:  # the hypothesis is clearly better
            self.rival = None
            record.decision = "switched" if at_start else "corrected"
            return Turn(r, rscore, r.params, {}, record)
        if gain <= cfg.orientation_margin and kind in WINDOWED and cfg.orientation_window > 0 and self.rival is None:
            rival_prev = r.params if prev is None else HYPOTHESES[kind](self.model, self.mirror, prev)
            self.rival = Rival(kind, r.params, rival_prev, frame, gain, {frame: r.params})
            record.rival_evidence = gain
        elif at_start:
            record.decision = "kept"
        return Turn(res, score, None, {}, record)

    # ------------------------------------------------------------- per frame
    def start(self, frame: int, views, sils, res: FitResult) -> Turn:
        """After an initialisation that gave ``res``: test its reflection (a new rival window replaces
        any open one)."""
        self.rival = None
        turn = self._test(frame, views, sils, res, None, None, OrientationRecord(), at_start=True)
        turn.record.facing_deg = self.heading_deg(turn.res.params)
        return turn

    def step(self, frame: int, views, sils, res: FitResult, score: float | None, prev: np.ndarray, rose: bool = False) -> Turn:
        """After the fit ``res`` of a tracked frame (``score``: its mismatch when already computed,
        ``prev``: the previous frame's parameters, ``rose``: the arm check found the overlap worse than
        in the recent checks): advance the rival and decide, or run the test (every
        ``orientation_check_every`` frames and when the overlap rose)."""
        cfg = self.config
        record = OrientationRecord()
        if self.rival is not None:
            turn = self._advance(frame, views, sils, res, score, record)
        elif rose or (cfg.orientation_check_every and frame % cfg.orientation_check_every == 0):
            turn = self._test(frame, views, sils, res, score, prev, record, at_start=False)
        else:
            turn = Turn(res, score, None, {}, record)
        turn.record.facing_deg = self.heading_deg(turn.res.params)
        return turn

    def drop(self) -> None:
        """Forget the rival (the person was lost)."""
        self.rival = None

    def _advance(self, frame: int, views, sils, res: FitResult, score: float | None, record: OrientationRecord) -> Turn:
        cfg = self.config
        rv = self.rival
        L = self.model.layout
        masks = half_masks(sils)
        if score is None:
            score = silhouette_mismatch(self.fitter, res.params, self.cams, masks)
        pred = rv.x.copy()
        pred[L.pose] += cfg.velocity * (rv.x[L.pose] - rv.prev[L.pose])
        pred[L.shape] = res.params[L.shape]
        r = self.fitter.fit(views, pred, None, shape=False)
        rscore = silhouette_mismatch(self.fitter, r.params, self.cams, masks)
        rv.prev, rv.x = rv.x, r.params
        rv.history[frame] = r.params
        rv.evidence += rscore - score
        record.rival_evidence = rv.evidence
        record.test = {"kind": "rival " + rv.kind, "kept": _num(score), "rival": _num(rscore)}
        over = frame - rv.start + 1 >= cfg.orientation_window
        if rv.evidence > cfg.orientation_evidence or (over and rv.evidence >= 0):
            self.rival = None
            record.decision = "kept"
            return Turn(res, score, None, {}, record)
        if rv.evidence < -cfg.orientation_evidence or over:
            self.rival = None
            record.decision = "switched"
            rewrite = {f: p for f, p in rv.history.items() if f != frame}
            return Turn(r, rscore, rv.prev, rewrite, record)
        return Turn(res, score, None, {}, record)

    def heading_deg(self, params: np.ndarray) -> float:
        """The heading (deg) of the body's facing about the up axis, from a fixed horizontal axis."""
        f = facing(self.model, params, self.forward, self.up)
        e1, e2 = horizontal_basis(self.up)
        return round(float(np.degrees(np.arctan2(f @ e2, f @ e1))), 2)


def _num(v: float) -> float | None:
    return round(float(v), 5) if math.isfinite(v) else None
