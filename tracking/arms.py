"""The limb search: an arm swung the wrong way (forward for backward) or hidden in front of the torso, or a
leg on the wrong side of a stride, is a local minimum of the contour terms, not of the silhouette overlap.
``search_arms`` fits each arm from a few placements and keeps what overlaps the observed silhouettes clearly
better; ``recheck_arms`` runs it during tracking when the overlap has become worse than in recent frames
(then both arms swung the other way too, and every arm) or an arm lies outside the silhouettes (that arm).
``search_legs`` does the same for the legs, at the start only (``initialise``): during tracking it made
hops and a zombie walk worse (docs/tracking.md)."""

from __future__ import annotations

import collections
import math

import numpy as np

from .body import BodyModel, lowering_sign, posed_joints, standing_pose
from .cameras import Camera
from .contour import rasterise
from .fit import Fitter

SEARCH_GAIN = 0.85  # a search's outcome is kept when its mismatch is below this times the fit's


def recheck_arms(fitter: Fitter, model: BodyModel, views, sils, cams, res, memory, shape_on: bool,
                 history: collections.deque, rise: float, iterations: int, screen: int, outside: float = 1.0):
    """``res``, or a refit from one arm placed another way (``search_arms``) when that explains the
    silhouettes clearly better: brings back an arm the fit has left hidden in front of or behind the body,
    where the contour terms no longer see it. Both arms swung the other way, then every arm, are searched
    when the ``silhouette_mismatch`` of ``res`` exceeds ``rise`` times the lowest of the recent checks in
    ``history`` (which gets this check's outcome); otherwise an arm is searched alone when more than ``outside`` of its drawn pixels
    lie outside the observed silhouettes (``arms_outside``: an arm that has been wrong since the start
    never makes the mismatch rise; both from one rasterisation per camera). A frame that is explained as
    well as the recent ones costs no more; each variant is fitted for ``screen`` steps, the best per arm for the rest
    of ``iterations``. Returns the fit and whether the mismatch rose."""
    masks = half_masks(sils)
    score, arms_out = arms_outside(fitter, res.params, cams, masks)
    arms = None
    rose = bool(history) and score > rise * min(history)
    if not rose:
        arms = [a for a, v in enumerate(arms_out) if v > outside]
    if arms is None or arms:
        best, best_score = search_arms(fitter, model, views, cams, masks, res, iterations, gain=SEARCH_GAIN, score=score,
                                       mirror=rose, screen=screen, arms=arms)
        if best is not res:
            res, score = fitter.fit(views, best.params, memory, shape=shape_on), best_score
    history.append(score)
    return res, rose


def search_arms(fitter: Fitter, model: BodyModel, views, cams, masks, res, iterations: int | None, gain: float = 1.0,
                score: float | None = None, mirror: bool = True, screen: int = 0, arms: list[int] | None = None):
    """With ``mirror``, both arms swung the other way (``mirrored_swing``), then each arm in turn (those in
    ``arms``; None = all): fit (pose only, ``iterations``; None = the fitter's) from each of its
    ``arm_variants``, keep each result whose ``silhouette_mismatch`` is lower than the best so far, and
    return the outcome only when its mismatch is below ``gain`` times that of ``res`` (``score``, when
    known), else ``res``: the gain is asked of the whole search, not of each arm, since with both arms
    swung the wrong way (a walk seen from behind) mending one arm alone gains little while the other is
    still wrong (c4-10-walk-away-plain of ``scripts/eval_tracking_suite.py``, frame 8: 0.114 -> 0.072
    with both arms mended, no arm alone 15 % better). With ``screen`` > 0 every variant is fitted for
    ``screen`` steps and only the best-overlapping one for the rest. Returns the best FitResult and its
    mismatch. An arm swung the wrong way (forward for backward) or hidden in front of the torso is a
    local minimum of the contour terms, not of the overlap."""
    best = res
    best_score = start_score = silhouette_mismatch(fitter, res.params, cams, masks) if score is None else score
    if mirror:
        r = fitter.fit(views, mirrored_swing(model, res.params), None, shape=False, iterations=iterations)
        sc = silhouette_mismatch(fitter, r.params, cams, masks)
        if sc < best_score:
            best, best_score = r, sc
    for arm in range(len(model.roles.arms)) if arms is None else arms:
        best, best_score = _fit_variants(fitter, views, cams, masks, best, best_score,
                                         arm_variants(model, best.params, arm), iterations, screen)
    if best_score >= gain * start_score:
        return res, start_score
    return best, best_score


def search_legs(fitter: Fitter, model: BodyModel, views, cams, masks, res, iterations: int | None,
                gain: float = SEARCH_GAIN, score: float | None = None):
    """Each leg in turn fitted (pose only, ``iterations``) from each of its ``leg_variants``; the outcome
    (FitResult, ``silhouette_mismatch``) when its mismatch is below ``gain`` times that of ``res``
    (``score``, when known), else ``res``. For the start: a leg on the wrong side of the stride there stays wrong for frames
    (c2-06-walk1-studio of ``scripts/eval_tracking_suite.py``: frames 1-7, ankle 0.6 m off)."""
    best = res
    best_score = start_score = silhouette_mismatch(fitter, res.params, cams, masks) if score is None else score
    for leg in range(len(model.roles.legs)):
        best, best_score = _fit_variants(fitter, views, cams, masks, best, best_score,
                                         leg_variants(model, best.params, leg), iterations)
    if best_score >= gain * start_score:
        return res, start_score
    return best, best_score


def _fit_variants(fitter: Fitter, views, cams, masks, best, best_score: float, trials: list[np.ndarray],
                  iterations: int | None, screen: int = 0):
    """The lowest-mismatch of ``best`` (its ``best_score``) and the pose-only fits from ``trials`` (each
    (P,)): each fitted for ``iterations`` (None = the fitter's), or with ``screen`` > 0 each for
    ``screen`` steps and only the best-overlapping one for the rest. Returns (FitResult, mismatch)."""
    if screen:  # a few steps from every variant, the rest only from the one that overlaps best
        fits = [fitter.fit(views, t, None, shape=False, iterations=screen) for t in trials]
        scores = [silhouette_mismatch(fitter, r.params, cams, masks) for r in fits]
        trials = [fits[int(np.argmin(scores))].params]
        iterations = max((iterations or fitter.config.iterations) - screen, 1)
    for trial in trials:
        r = fitter.fit(views, trial, None, shape=False, iterations=iterations)
        sc = silhouette_mismatch(fitter, r.params, cams, masks)
        if sc < best_score:
            best, best_score = r, sc
    return best, best_score


def half_masks(sils: list) -> list:
    """Each camera's observed silhouette at half resolution (``Silhouette.half_mask``), (h/2, w/2) bool, or
    None where empty."""
    return [None if s is None or s.empty else s.half_mask for s in sils]


def silhouette_mismatch(fitter: Fitter, params: np.ndarray, cams: list[Camera], masks: list, scale: float = 0.5) -> float:
    """Pixels where the model's silhouette (the fitter's proxy mesh at ``params`` (P,), rasterised) and the
    observed ``masks`` (per camera (h, w) bool at ``scale`` of the image, None = unused) disagree, over the
    observed pixels. Unlike the contour error it sees an arm swung the wrong way inside the body's outline."""
    model = fitter.model
    v = model.skin(model.kinematics(params), fitter.proxy).vertices
    wrong = seen = 0
    for cam, mask in zip(cams, masks):
        if mask is None:
            continue
        uv, front = cam.project(v)
        if not front.all():
            return math.inf
        drawn = rasterise(uv, fitter.topo.faces, mask.shape, scale=scale) > 0
        wrong += int(np.count_nonzero(drawn != mask))
        seen += int(np.count_nonzero(mask))
    return wrong / seen if seen else math.inf


def arms_outside(fitter: Fitter, params: np.ndarray, cams: list[Camera], masks: list, scale: float = 0.5
                 ) -> tuple[float, np.ndarray]:
    """(``silhouette_mismatch`` of ``params``, (n_arms,) per arm of ``model.roles.arms`` the fraction of
    its drawn pixels that lie outside the observed ``masks``), from one skinning and one rasterisation
    per camera with a mask: an arm's pixels are those of the proxy mesh's triangles skinned mostly to the
    arm's joints (one bit per arm, ``rasterise(bits=)``); an arm drawn nowhere gives 0, a camera with a
    vertex behind it makes the mismatch infinite and is left out of the arms' fractions."""
    model = fitter.model
    v = model.skin(model.kinematics(params), fitter.proxy).vertices
    bits = _arm_bits(fitter)
    n_arms = len(model.roles.arms)
    out, drawn = np.zeros(n_arms), np.zeros(n_arms)
    wrong = seen = 0
    behind = False
    for cam, mask in zip(cams, masks):
        if mask is None:
            continue
        uv, front = cam.project(v)
        if not front.all():
            behind = True
            continue
        painted = rasterise(uv, fitter.topo.faces, mask.shape, scale=scale, bits=bits)
        wrong += int(np.count_nonzero((painted > 0) != mask))
        seen += int(np.count_nonzero(mask))
        for a in range(n_arms):
            d = (painted & (2 << a)) > 0
            drawn[a] += np.count_nonzero(d)
            out[a] += np.count_nonzero(d & ~mask)
    score = math.inf if behind or not seen else wrong / seen
    return score, np.where(drawn > 0, out / np.maximum(drawn, 1), 0.0)


def _arm_bits(fitter: Fitter) -> np.ndarray:
    """(n_faces,) uint8 per face of the fitter's proxy mesh: 1, plus ``2 << a`` when its three vertices are
    skinned mostly to the joints of arm ``a`` (``model.roles.arms``, at most 7)."""
    chains = fitter.model.roles.arms
    if len(chains) > 7:
        raise ValueError(f"the skeleton has {len(chains)} arms; the arm check handles up to 7")
    arm_bit = np.zeros(fitter.model.n_joints, np.uint8)  # the chains are disjoint: one bit per joint at most
    for a, chain in enumerate(chains):
        arm_bit[list(chain)] = 2 << a
    b = arm_bit[fitter.proxy.dominant_joint[fitter.topo.faces]]  # (n_faces, 3)
    return np.uint8(1) | (b[:, 0] & b[:, 1] & b[:, 2])


def _limb_start(model: BodyModel, params: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The asset pose (J, 3) of ``params``, its shape (t,) and the standing pose (J, 3) of that shape."""
    asset = model.asset
    L = model.layout
    shape = params[L.shape]
    pose = model.asset_pose(params[L.rotation], params[L.angles])
    return pose, shape, standing_pose(asset, np.pad(shape, (0, asset.n_components - shape.size)))


def _clipped_params(model: BodyModel, params: np.ndarray, pose: np.ndarray, shape: np.ndarray) -> np.ndarray:
    """Parameters with ``params``' translation, the asset pose ``pose`` and ``shape``, within the limits."""
    lo, hi = model.lower_upper()
    return np.clip(model.params_from_pose(params[model.layout.translation], pose, shape), lo, hi)


def mirrored_swing(model: BodyModel, params: np.ndarray) -> np.ndarray:
    """``params`` with both upper arms swung the other way about the standing pose (shoulder local x):
    the forward/backward ambiguity of a walk's arm swing seen by cameras in front or behind, where
    mending one arm at a time does not pay while the other is wrong too."""
    pose, shape, rest = _limb_start(model, params)
    for chain in model.roles.arms:
        pose[chain[0], 0] = 2.0 * rest[chain[0], 0] - pose[chain[0], 0]
    return _clipped_params(model, params, pose, shape)


def arm_variants(model: BodyModel, params: np.ndarray, arm: int) -> list[np.ndarray]:
    """Copies of ``params`` with arm ``arm`` (index into ``skeleton_roles(asset).arms``) hanging as in the
    standing pose, reaching forward from it (upper arm about horizontal), or its upper arm turned from
    where it is forward, backward, sideways and forward-sideways (radians about the shoulder's local x /
    z). The reaching placement is absolute: an arm held forward that the fit has also turned sideways
    is not reached by turning it further."""
    asset = model.asset
    chain = model.roles.arms[arm]
    s, elbow = chain[:2]
    pose, shape, rest = _limb_start(model, params)
    lowers = lowering_sign(asset, None, pose, s, elbow, posed_joints(asset, None, pose))
    hanging = pose.copy()
    hanging[list(chain)] = rest[list(chain)]
    reaching = hanging.copy()
    reaching[s, 0] += 1.4
    out = [hanging, reaching]
    for fwd, side in ((0.8, 0.0), (-0.7, 0.0), (0.0, -0.9), (0.8, -0.6)):
        p = pose.copy()
        p[s, 0] += fwd
        p[s, 2] += lowers * side  # negative: raise the arm sideways
        out.append(p)
    return [_clipped_params(model, params, p, shape) for p in out]


def leg_variants(model: BodyModel, params: np.ndarray, leg: int) -> list[np.ndarray]:
    """Copies of ``params`` with leg ``leg`` (index into ``model.roles.legs``) placed another way, the hip's
    spread and turn kept: straight, as the front leg of a stride (hip flexed 0.5 rad, knee bent 0.3), the
    rear leg (hip extended 0.4, knee bent 0.6), the swing leg (hip flexed 0.4, knee bent 1.2), and from
    where it is with the knee straight and bent 0.8 rad more. Flexion is about the knee's widest
    joint-limit axis, in the sense of its larger limit (the knee's and the hip's), so no axis convention is
    assumed."""
    asset = model.asset
    hip, knee = model.roles.legs[leg][:2]
    lim = asset.joint_dof_limits
    axis = int(np.argmax(lim[knee, :, 1] - lim[knee, :, 0]))
    kbend = 1.0 if abs(lim[knee, axis, 1]) > abs(lim[knee, axis, 0]) else -1.0
    hflex = 1.0 if abs(lim[hip, axis, 1]) > abs(lim[hip, axis, 0]) else -1.0
    pose, shape, _ = _limb_start(model, params)
    out = []
    for h, k in ((0.0, 0.0), (0.5, 0.3), (-0.4, 0.6), (0.4, 1.2)):
        p = pose.copy()
        p[knee] = 0.0
        p[hip, axis] = hflex * h
        p[knee, axis] = kbend * k
        out.append(p)
    for k in (0.0, pose[knee, axis] + kbend * 0.8):
        p = pose.copy()
        p[knee, axis] = k
        out.append(p)
    return [_clipped_params(model, params, p, shape) for p in out]
