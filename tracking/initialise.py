"""Finding the person at the first frame (and after the track was lost): the visual hull of the
silhouettes places and sizes a standing body, several headings are fitted and the one whose silhouette
overlaps best is kept, then each arm's placements are searched (``arms.search_arms``)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from formats import rodrigues

from .arms import half_masks, search_arms, search_legs, silhouette_mismatch
from .body import BodyModel, standing_pose
from .cameras import Camera, horizontal_basis
from .config import TrackConfig
from .fit import Fitter
from .floorcheck import floor_usable
from .silhouette import Silhouette
from .unseen import legs_unseen


# the floor: the plane through the world origin perpendicular to up (the calibration convention of
# ``tracking.floorcheck``), used where ``floorcheck.floor_usable``; a
# camera sees the feet on it when its foot estimate lies within this band about it (m), and a camera whose
# estimate lies more than MISSED_LEGS_M above it then misses the legs
FEET_ON_FLOOR_M = (-0.25, 0.05)
MISSED_LEGS_M = 0.1
# when a camera misses the legs, the hull's height joins the shape memory with this weight per m^2 of rest
# height (the memory's cost units, a frame's mean robust residual, px^2: a 5 cm change costs about what a
# frame's whole residual does); 300 / 1000 / 3000 measured, docs/tracking.md
HULL_HEIGHT_WEIGHT = 1000.0


@dataclass(frozen=True)
class Hull:
    """Where the silhouettes put the person: ``centre`` (3,) of the carved visual hull (m, world), ``top``
    (head top along the up axis, m) and an estimate of the ``height`` (m; the feet are less certain: a
    two-camera hull reaches below the floor, rays through the lowest pixel pass off-axis feet, and legs
    one camera misses lift its estimate: ``visual_hull`` then puts them on the floor and sets
    ``legs_missed``)."""

    centre: np.ndarray
    top: float
    height: float
    legs_missed: bool = False


def visual_hull(cams: list[Camera], sils: list[Silhouette | None], up: np.ndarray, cell: float = 0.03) -> Hull | None:
    """The person's ``Hull`` from the silhouettes seen along ``up`` (3,), or None when they do not meet.

    The feet: each camera's ray through its silhouette's lowest pixel, where it passes the vertical line
    through the hull centre, estimates them; the highest estimate (at least the hull's lowest voxel) is the
    bottom, except when, with a usable floor, one camera sees the feet on it (``FEET_ON_FLOOR_M``) and the
    bottom lies more than ``MISSED_LEGS_M`` above it: that camera's silhouette lacks the legs (trousers of
    the floor's hue taken for shadow, or below the colour threshold), and the feet are put on the floor.
    That is 4 of the 180 sequences of ``scripts/eval_tracking_suite.py`` (seeds 0 and 9000), whose starts
    were 0.13-0.72 m short (the shape then started that much short and the track never recovered it), and
    no other."""
    used = [(c, s) for c, s in zip(cams, sils) if s is not None and not s.empty]
    if not used:
        return None
    # centre from the silhouette centroids' rays (closest point), one camera: depth from a 1.7 m person
    A = np.zeros((3, 3))
    rhs = np.zeros(3)
    rays = []
    for c, s in used:
        m = cv2.moments(s.mask, binaryImage=True)
        uv = np.array([[m["m10"] / m["m00"], m["m01"] / m["m00"]]])
        d = c.pixel_rays(uv)[0]
        rays.append((c, d, s))
        P = np.eye(3) - np.outer(d, d)
        A += P
        rhs += P @ c.centre
    if len(used) >= 2 and np.linalg.cond(A) < 1e6:
        centre = np.linalg.solve(A, rhs)
    else:
        c, d, s = rays[0]
        h_px = max(s.bbox[3] - s.bbox[1], 1)
        centre = c.centre + d * (c.K[1, 1] * 1.7 / h_px)
    # carve a voxel grid around it
    e1, e2 = horizontal_basis(up)
    r = np.arange(-1.2, 1.2 + 1e-9, cell)
    zr = np.arange(-1.4, 1.4 + 1e-9, cell)
    gx, gy, gz = np.meshgrid(r, r, zr, indexing="ij")
    pts = centre + gx.reshape(-1, 1) * e1 + gy.reshape(-1, 1) * e2 + gz.reshape(-1, 1) * up
    inside = np.ones(len(pts), dtype=bool)
    seen = np.zeros(len(pts), dtype=int)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))
    for c, s in used:
        uv, front = c.project(pts)
        ix = np.round(uv[:, 0]).astype(np.intp)
        iy = np.round(uv[:, 1]).astype(np.intp)
        vis = front & (ix >= 0) & (iy >= 0) & (ix < c.width) & (iy < c.height)
        m = cv2.dilate(s.mask, k)
        hit = np.zeros(len(pts), dtype=bool)
        hit[vis] = m[iy[vis], ix[vis]] > 0
        inside &= hit | ~vis
        seen += vis
    inside &= seen >= min(2, len(used))
    if inside.sum() < 10:
        return None
    occ = pts[inside]
    h = occ @ up
    centre = occ.mean(axis=0)
    # head top and lowest foot point along each camera's ray through the silhouette's top / bottom pixel,
    # taken where that ray passes the vertical line through the hull centre (the top is accurate to mm)
    tops, bottoms = [], []
    for c, s in used:
        ys, xs = np.nonzero(s.mask)
        for sel, out in ((ys == ys.min(), tops), (ys == ys.max(), bottoms)):
            d = c.pixel_rays(np.array([[xs[sel].mean(), ys[sel].mean()]]))[0]
            w0 = c.centre - centre
            b_, d_, e_ = d @ up, d @ w0, up @ w0
            den = 1.0 - b_ * b_
            if den > 1e-6:
                out.append(float((c.centre + (b_ * e_ - d_) / den * d) @ up))
    top = float(np.median(tops)) if tops else float(h.max())
    bottom = max(float(h.min()), float(np.max(bottoms)) if bottoms else float(h.min()))
    feet_on_floor = floor_usable(cams, up) and bool(bottoms) and FEET_ON_FLOOR_M[0] <= min(bottoms) <= FEET_ON_FLOOR_M[1]
    missed = feet_on_floor and bottom > MISSED_LEGS_M
    if missed:
        bottom = 0.0  # the floor's height
    return Hull(centre, top, top - bottom, missed)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) the smallest rotation taking unit vector ``a`` to ``b``."""
    v = np.cross(a, b)
    c = float(a @ b)
    if np.linalg.norm(v) < 1e-9:
        if c > 0:
            return np.eye(3)
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return rodrigues(np.pi * axis / np.linalg.norm(axis))
    return rodrigues(v / np.linalg.norm(v) * math.atan2(np.linalg.norm(v), c))


def height_gradient(model: BodyModel) -> tuple[np.ndarray, float]:
    """(d(rest height)/db (t,) in m per sigma, the mean body's rest height (m))."""
    z = model.mean[:, 2]
    top, bot = int(np.argmax(z)), int(np.argmin(z))
    return model.basis_vt[top, 2] - model.basis_vt[bot, 2], float(z[top] - z[bot])


def shape_for_height(model: BodyModel, height: float, limit: float = 2.5) -> np.ndarray:
    """Least-norm shape (t,) (sigma) whose rest height is ``height`` (the visual hull's, m)."""
    b = np.zeros(model.n_shape)
    if model.n_shape == 0:
        return b
    g, s0 = height_gradient(model)
    if g @ g < 1e-12:
        return b
    return np.clip(g * (height - s0) / (g @ g), -limit, limit)


def initial_guesses(model: BodyModel, hull: Hull, up: np.ndarray, shape: np.ndarray, headings: int) -> list[np.ndarray]:
    """Standing poses over the hull centre with the head top at the hull's top, one per heading about ``up``."""
    centre = hull.centre
    asset = model.asset
    pose = standing_pose(asset, shape)
    j_rest = asset.joints_of(asset.shaped_vertices(shape))
    root = model.root
    r_up = rotation_between(np.array([0.0, 0.0, 1.0]), up)
    guesses = []
    for k in range(max(headings, 1)):
        R = rodrigues(up * (2 * np.pi * k / max(headings, 1))) @ r_up
        w = cv2.Rodrigues(R)[0].ravel()
        full = pose.copy()
        full[root] = model.frames[root].T @ w
        v, _ = asset.evaluate(shape, full)
        # translation putting the root over the hull centre and the highest point at the hull's top
        horiz = centre - (centre @ up) * up - (j_rest[root] - (j_rest[root] @ up) * up)
        vertical = hull.top - float((v @ up).max())
        guesses.append(model.params_from_pose(horiz + vertical * up, full, shape))
    return guesses


def initialise(fitter: Fitter, model: BodyModel, views, sils, cams, up, shape, config: TrackConfig, memory):
    """Best fitted standing-pose start (params, FitResult) for this frame, or None without silhouettes:
    every heading fitted briefly (pose only), then the ``init_candidates`` best of distinct headings each
    fitted with the shape, its arms searched (``arms.search_arms``), then its legs (``arms.search_legs``;
    not when a camera misses the legs: those silhouettes do not show where they are) and refined; the
    best of those by silhouette overlap. When a camera misses the legs (``Hull.legs_missed``) this
    frame's silhouettes do not inform the shape: it stays the one of the hull's height (fitted, those
    silhouettes shrank the body again, 1.618 -> 1.438 m on c2-03-hop-studio of
    ``scripts/eval_tracking_suite.py``), and the start's height (the hull's; a re-initialisation's, the
    track's) joins the shape ``memory`` (``HULL_HEIGHT_WEIGHT``, along the height's gradient only), so the
    first tracked frames do not shrink it at once (1.618 -> 1.548 m at frame 2 with an empty memory). A
    brief fit's overlap ranks the headings poorly while an arm is raised or swung (the standing start has
    it hanging), the two best are often each other's front/back reflection, and before the last
    refinement two candidates can still tie (dev-studio-2cam: 0.263 / 0.265 after the
    arm search, 0.271 / 0.214 after it, the second one right)."""
    hull = visual_hull(cams, sils, up)
    if hull is None:
        return None
    if shape is None:  # sized to the hull's height; without shape estimation the asset's mean body
        shape = shape_for_height(model, hull.height) if config.shape else np.zeros(model.n_shape)
    masks = half_masks(sils)
    n_it = max(config.init_iterations // 2, 1)
    score = lambda r: silhouette_mismatch(fitter, r.params, cams, masks)  # noqa: E731
    brief = sorted(((score(r), i, r) for i, r in enumerate(fitter.fit(views, x0, None, shape=False, iterations=n_it)
                                                        for x0 in initial_guesses(model, hull, up, shape, config.init_headings))),
                   key=lambda t: t[:2])
    kept: list = []
    for _, _, r in brief:  # the best few whose headings differ by more than 30 degrees
        if len(kept) < config.init_candidates and all(_turn_deg(model, r.params, k.params, up) > 30.0 for k in kept):
            kept.append(r)
    finished = []
    fit_shape = config.shape and not hull.legs_missed
    if hull.legs_missed and config.shape and memory is not None and model.n_shape:
        g, _ = height_gradient(model)
        memory.update(shape, HULL_HEIGHT_WEIGHT * np.outer(g, g))
    for r in kept:
        r = fitter.fit(views, r.params, None, shape=fit_shape, iterations=config.init_iterations)
        r, mismatch = search_arms(fitter, model, views, cams, masks, r, n_it)
        if config.init_leg_search and not hull.legs_missed:
            r, _ = search_legs(fitter, model, views, cams, masks, r, n_it, score=mismatch)
        unseen = legs_unseen(fitter, r.params, cams, sils) if fit_shape and config.legs_unseen else {}
        finished.append(fitter.fit(views, r.params, memory, shape=fit_shape, iterations=config.init_iterations,
                                   legs_unseen=unseen))
    return min(finished, key=score)


def _turn_deg(model: BodyModel, a: np.ndarray, b: np.ndarray, up: np.ndarray) -> float:
    """Angle (deg) between the headings about ``up`` of the bodies of parameters ``a`` and ``b`` (P,)."""
    e = horizontal_basis(up)[0]
    h = rodrigues(a[model.layout.rotation]) @ rodrigues(b[model.layout.rotation]).T @ e
    h -= (h @ up) * up
    return float(np.degrees(np.arccos(np.clip(h @ e / max(np.linalg.norm(h), 1e-12), -1.0, 1.0))))
