"""The tracking loop: a calibrated multi-camera sequence -> per-frame pose and shape, metrics, exports.

Per frame: silhouettes by background subtraction, one signed distance field per camera, a prediction
from the previous frames (constant velocity), then ``Fitter.fit``. The first frame (and any frame after
the person was lost) starts from a standing pose placed at the silhouettes' visual-hull centre, sized to
the hull's height, trying several headings. The shape converges over the sequence (its information
accumulates, ``ShapeMemory``) and can be frozen after N frames.

Outputs in ``out_dir`` (written atomically, never over existing files unless ``overwrite``):
``track.npz``, ``metrics.json``, ``motion.bvh``, ``motion.usda``, optional ``overlays/<cam>/*.jpg``,
``stature.png`` and, when the run without shape estimation is done too, ``contour_error.png``.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

from formats import BodyAsset, load_asset, rodrigues
from formats.atomic import atomic_path, check_writable, write_bytes, write_json
from formats.jobs import Mapper, serial_map

from .body import BodyModel, lowering_sign, skeleton_roles, standing_pose, stature
from .cameras import Camera, CalibrationError, estimate_up, load_calibration
from .contour import rasterise
from .distance import METHODS as DISTANCE_METHODS
from .distance import distance_field
from .fit import FitConfig, Fitter, ShapeMemory, View
from .frames import SequenceFrames, find_background, list_camera_sources, read_image
from .silhouette import Silhouette, SilhouetteConfig, median_background, mog2_background, segment

CONTOURS = ("silhouette", "levelset")
BACKGROUNDS = ("auto", "median", "mog2")
OUTPUT_FILES = ("track.npz", "metrics.json", "motion.bvh", "motion.usda")


@dataclass(frozen=True)
class TrackConfig:
    """Settings of ``track_sequence``.

    dof: DOF preset (``paper`` | ``full`` | comma list of joints); shape: estimate the shape;
    distance: ``chamfer`` (OpenCV 5x5 chamfer EDT, the fastest; within 0.1 px of the exact distance near the
    contour) | ``edt`` (exact, OpenCV) | ``fmm`` (scikit-fmm); contour: ``silhouette`` | ``levelset`` (level-set refined silhouettes);
    cameras: names to use (None = all calibrated cameras with images); background: ``auto`` (the
    sequence's ``background/`` images, else a temporal median), ``median`` or ``mog2`` (estimated from
    ``background_frames`` sampled frames); freeze_shape_after: stop updating the shape after this many
    frames; init_iterations / init_headings: first-frame search; recheck_every: every this many frames
    the fit's silhouette overlap is checked and, when it is worse than ``recheck_rise`` times the best
    of the last 8 checks, the arms are re-searched (``recheck_arms``: each variant fitted for
    ``recheck_screen`` steps, the best per arm for the rest of ``recheck_iterations``; 0 = never);
    lost_px: a frame whose mean contour
    error exceeds this is flagged (and ``reinit_after`` such frames in a row re-initialise);
    velocity: constant-velocity prediction factor (0 = previous frame); shape_memory: per-frame decay of
    the accumulated shape information; margin_px: distance-field margin around the person;
    roi_margin_px: each camera's silhouette is looked for first in the previous frame's box grown by
    this (the motion to expect between frames; the whole image when the person is not found well
    inside it; 0 = always the whole image);
    max_frames: stop after this many frames; fps: capture frame rate for the BVH/USD exports (default:
    the videos' rate, else 30); overlays: write overlay images.
    """

    dof: str = "paper"
    shape: bool = True
    distance: str = "chamfer"
    contour: str = "silhouette"
    cameras: tuple[str, ...] | None = None
    background: str = "auto"
    background_frames: int = 30
    freeze_shape_after: int | None = None
    init_iterations: int = 30
    init_headings: int = 8
    lost_px: float = 5.0
    reinit_after: int = 3
    recheck_every: int = 4
    recheck_rise: float = 1.1
    recheck_iterations: int = 5
    recheck_screen: int = 2
    velocity: float = 0.8
    shape_memory: float = 0.9
    margin_px: int = 32
    roi_margin_px: int = 32
    max_frames: int | None = None
    fps: float | None = None
    overlays: bool = False
    fit: FitConfig = field(default_factory=FitConfig)
    silhouette: SilhouetteConfig = field(default_factory=SilhouetteConfig)

    def __post_init__(self):
        if self.contour not in CONTOURS:
            raise ValueError(f"unknown contour mode {self.contour!r}; expected one of {', '.join(CONTOURS)}")
        if self.background not in BACKGROUNDS:
            raise ValueError(f"unknown background mode {self.background!r}; expected one of {', '.join(BACKGROUNDS)}")
        if self.recheck_rise < 1.0:
            raise ValueError(f"recheck_rise must be >= 1 (1 = search at every check), not {self.recheck_rise}")
        if self.recheck_every < 0:
            raise ValueError(f"recheck_every must be >= 0 (0 = never), not {self.recheck_every}")
        if self.distance not in DISTANCE_METHODS:
            raise ValueError(f"unknown distance method {self.distance!r}; expected one of {', '.join(DISTANCE_METHODS)}")


# ------------------------------------------------------------------ inputs
@dataclass
class Rig:
    """Cameras to track with, their frames and backgrounds, and the problems found while matching them."""

    cameras: list[Camera]
    frames: SequenceFrames
    backgrounds: dict[str, np.ndarray | None]
    warnings: list[str]


def open_rig(seq_dir: Path, config: TrackConfig, rig_file: str | Path | None = None) -> Rig:
    """Calibration + frame sources of ``seq_dir`` matched by camera name (mismatches become warnings;
    no usable camera is an error)."""
    calib = load_calibration(seq_dir, rig_file)
    sources = list_camera_sources(seq_dir)
    warnings = []
    if not sources:
        raise ValueError(f"{seq_dir}: no camera images (expected images/<cam>/*.jpg|png or <cam>.mp4)")
    for name in sorted(set(sources) - set(calib)):
        warnings.append(f"camera {name} has images but no calibration; it is ignored")
    for name in [n for n in calib if n not in sources]:
        warnings.append(f"camera {name} is calibrated but has no images; it is ignored")
    names = [n for n in calib if n in sources]
    if config.cameras:
        unknown = [n for n in config.cameras if n not in calib]
        if unknown:
            raise ValueError(f"{seq_dir}: --cameras names unknown cameras {', '.join(unknown)}; calibrated: {', '.join(calib)}")
        missing = [n for n in config.cameras if n not in sources]
        if missing:
            raise ValueError(f"{seq_dir}: cameras {', '.join(missing)} have no images")
        names = [n for n in config.cameras]
    if not names:
        raise ValueError(f"{seq_dir}: no camera has both calibration and images (calibrated: {', '.join(calib)}; "
                         f"with images: {', '.join(sources)})")
    cams = []
    for n in names:
        cam = calib[n]
        first, msg = sources[n].read(0)
        sources[n].rewind()
        if first is not None:
            h, w = first.shape[:2]
            if cam.width == 0 or cam.height == 0:
                cam = cam.with_size(w, h)
            elif (w, h) != (cam.width, cam.height):
                warnings.append(f"camera {n}: images are {w}x{h} but the calibration says {cam.width}x{cam.height}; "
                                "frames of the wrong size are skipped")
        elif cam.width == 0:
            raise ValueError(f"{seq_dir}: camera {n} has no image size in its calibration and its first frame is unreadable ({msg})")
        cams.append(cam)
    frames = SequenceFrames({c.name: sources[c.name] for c in cams})
    backgrounds = {}
    for c in cams:
        path = find_background(seq_dir, c.name) if config.background == "auto" else None
        if path is not None:
            try:
                bg = read_image(path)
            except ValueError as exc:
                warnings.append(f"camera {c.name}: {exc}; estimating the background instead")
                bg = None
            if bg is not None and bg.shape[:2] != (c.height, c.width):
                warnings.append(f"camera {c.name}: background {path.name} is {bg.shape[1]}x{bg.shape[0]}, "
                                f"not {c.width}x{c.height}; estimating the background instead")
                bg = None
            backgrounds[c.name] = bg
        else:
            backgrounds[c.name] = None
    for c in cams:
        if backgrounds[c.name] is None:
            backgrounds[c.name] = estimate_background(frames.cameras[c.name], c, config)
            warnings.append(f"camera {c.name}: no background image; estimated one ({'mog2' if config.background == 'mog2' else 'temporal median'})")
    return Rig(cams, frames, backgrounds, warnings)


def estimate_background(source, cam: Camera, config: TrackConfig) -> np.ndarray:
    """Background of one camera from ``config.background_frames`` frames spread over the sequence."""
    n = len(source)
    idx = np.unique(np.linspace(0, max(n - 1, 0), min(config.background_frames, max(n, 1))).astype(int))
    frames = []
    for i in idx:
        img, _ = source.read(int(i))
        if img is not None and img.shape[:2] == (cam.height, cam.width):
            frames.append(img)
    source.rewind()
    if not frames:
        raise ValueError(f"camera {cam.name}: no readable frame to estimate a background from")
    return mog2_background(frames) if config.background == "mog2" else median_background(frames)


# ------------------------------------------------------------------ per-frame observation
def contour_samples(sil: Silhouette, cam: Camera, border: float = 2.0) -> np.ndarray:
    """(n, 2) float points of the silhouette's contours, without those on the image border."""
    if not sil.contours:
        return np.zeros((0, 2))
    q = np.concatenate(sil.contours).astype(np.float64)
    ok = (q[:, 0] > border) & (q[:, 1] > border) & (q[:, 0] < cam.width - 1 - border) & (q[:, 1] < cam.height - 1 - border)
    return q[ok]


def observe(images: dict, rig: Rig, config: TrackConfig, timings: dict, rois: dict | None = None
            ) -> tuple[list[View], list[Silhouette | None], list[str]]:
    """Silhouettes and distance fields of one frame (per camera); flags for skipped cameras.

    ``rois``: camera name -> box (x0, y0, x1, y1) where the person is expected (``segment``'s ``roi``).
    """
    views, sils, flags = [], [], []
    scfg = config.silhouette if config.contour == "silhouette" else dataclasses.replace(config.silhouette, refine=True)
    t_sil = np.zeros(2)  # wall, CPU seconds
    t_dist = np.zeros(2)
    for cam in rig.cameras:
        img = images.get(cam.name)
        if img is None:
            views.append(View(cam, None))
            sils.append(None)
            continue
        if img.shape[:2] != (cam.height, cam.width):
            flags.append(f"{cam.name}: image is {img.shape[1]}x{img.shape[0]}, calibration is {cam.width}x{cam.height}; camera skipped")
            views.append(View(cam, None))
            sils.append(None)
            continue
        t0 = _clocks()
        sil = segment(img, rig.backgrounds[cam.name], scfg, (rois or {}).get(cam.name))
        t1 = _clocks()
        fld = distance_field(sil.mask, sil.bbox, config.distance, config.margin_px) if not sil.empty else None
        t2 = _clocks()
        t_sil += t1 - t0
        t_dist += t2 - t1
        if sil.empty:
            flags.append(f"{cam.name}: no person in view (empty silhouette)")
        elif sil.touches_border():
            flags.append(f"{cam.name}: the person is partly out of view")
        views.append(View(cam, fld, contour_samples(sil, cam) if not sil.empty else None))
        sils.append(sil)
    _record(timings, "silhouette", t_sil)
    _record(timings, "distance", t_dist)
    return views, sils, flags


def _clocks() -> np.ndarray:
    """(wall, CPU of this thread) seconds: on a shared machine the CPU time is the cost, the wall time
    includes waiting for a core."""
    return np.array([time.perf_counter(), time.thread_time()])


def _record(timings: dict, stage: str, seconds: np.ndarray) -> None:
    timings[stage] = 1e3 * float(seconds[0])
    timings[stage + "_cpu"] = 1e3 * float(seconds[1])


# ------------------------------------------------------------------ initialisation
def visual_hull(cams: list[Camera], sils: list[Silhouette | None], up: np.ndarray, cell: float = 0.03) -> dict | None:
    """The person's position from the silhouettes, or None: ``centre`` (3,) of the carved visual hull,
    ``top`` (head top along ``up``, m) and an estimate of the ``height`` (m; the feet are less certain:
    a two-camera hull reaches below the floor, rays through the lowest pixel pass off-axis feet)."""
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
    e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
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
    return {"centre": centre, "top": top, "height": top - bottom}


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


def shape_for_height(model: BodyModel, height: float, limit: float = 2.5) -> np.ndarray:
    """Least-norm shape (t,) (sigma) whose rest height is ``height`` (the visual hull's, m)."""
    b = np.zeros(model.n_shape)
    if model.n_shape == 0:
        return b
    z = model.mean[:, 2]
    top, bot = int(np.argmax(z)), int(np.argmin(z))
    g = model.basis_vt[top, 2] - model.basis_vt[bot, 2]  # d(height)/db
    s0 = z[top] - z[bot]
    if g @ g < 1e-12:
        return b
    return np.clip(g * (height - s0) / (g @ g), -limit, limit)


def initial_guesses(model: BodyModel, hull: dict, up: np.ndarray, shape: np.ndarray, headings: int) -> list[np.ndarray]:
    """Standing poses over the hull centre with the head top at the hull's top, one per heading about ``up``."""
    centre = hull["centre"]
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
        vertical = hull["top"] - float((v @ up).max())
        guesses.append(model.params_from_pose(horiz + vertical * up, full, shape))
    return guesses


def initialise(fitter: Fitter, model: BodyModel, views, sils, cams, up, shape, config: TrackConfig, memory):
    """Best fitted standing-pose start (params, FitResult) for this frame, or None without silhouettes:
    the best heading by silhouette overlap, fitted with the shape, then each arm's variants."""
    hull = visual_hull(cams, sils, up)
    if hull is None:
        return None
    if shape is None:  # sized to the hull's height; without shape estimation the asset's mean body
        shape = shape_for_height(model, hull["height"]) if config.shape else np.zeros(model.n_shape)
    masks = half_masks(cams, sils)
    n_it = max(config.init_iterations // 2, 1)
    best = min((fitter.fit(views, x0, None, shape=False, iterations=n_it)
                for x0 in initial_guesses(model, hull, up, shape, config.init_headings)),
               key=lambda r: silhouette_mismatch(fitter, r.params, cams, masks))
    best = fitter.fit(views, best.params, None, shape=config.shape, iterations=config.init_iterations)
    best, _ = search_arms(fitter, model, views, cams, masks, best, n_it)
    return fitter.fit(views, best.params, memory, shape=config.shape, iterations=config.init_iterations)


def recheck_arms(fitter: Fitter, model: BodyModel, views, sils, cams, res, memory, shape_on: bool,
                 history: collections.deque, rise: float, iterations: int, screen: int):
    """``res``, or a refit from one arm placed another way (``search_arms``) when that explains the
    silhouettes clearly better: brings back an arm the fit has left hidden in front of or behind the body,
    where the contour terms no longer see it. The search runs only when the ``silhouette_mismatch`` of
    ``res`` exceeds ``rise`` times the lowest of the recent checks in ``history`` (which gets this
    check's outcome), so a frame that is explained as well as the recent ones costs one rasterisation;
    each variant is fitted for ``screen`` steps, the best per arm for the rest of ``iterations``."""
    masks = half_masks(cams, sils)
    score = silhouette_mismatch(fitter, res.params, cams, masks)
    if history and score > rise * min(history):
        best, best_score = search_arms(fitter, model, views, cams, masks, res, iterations, gain=0.85, score=score,
                                       mirror=False, screen=screen)
        if best is not res:
            res, score = fitter.fit(views, best.params, memory, shape=shape_on), best_score
    history.append(score)
    return res


def search_arms(fitter: Fitter, model: BodyModel, views, cams, masks, res, iterations: int | None, gain: float = 1.0,
                score: float | None = None, mirror: bool = True, screen: int = 0):
    """With ``mirror``, both arms swung the other way (``mirrored_swing``), then each arm in turn: fit
    (pose only, ``iterations``; None = the fitter's) from each of its ``arm_variants`` and keep the first
    result whose ``silhouette_mismatch`` is below ``gain`` times the best so far (``score``: that of
    ``res``, when known). With ``screen`` > 0 every variant is fitted for ``screen`` steps and only the
    best-overlapping one for the rest. Returns the best FitResult and its mismatch. An arm swung the wrong
    way (forward for backward) or hidden in front of the torso is a local minimum of the contour terms,
    not of the overlap."""
    best = res
    best_score = silhouette_mismatch(fitter, res.params, cams, masks) if score is None else score
    if mirror:
        r = fitter.fit(views, mirrored_swing(model, res.params), None, shape=False, iterations=iterations)
        sc = silhouette_mismatch(fitter, r.params, cams, masks)
        if sc < gain * best_score:
            best, best_score = r, sc
    rest = max((iterations or fitter.config.iterations) - screen, 1) if screen else iterations
    for arm in range(len(skeleton_roles(model.asset).arms)):
        trials = arm_variants(model, best.params, arm)
        if screen:  # a few steps from every variant, the rest only from the one that overlaps best
            fits = [fitter.fit(views, t, None, shape=False, iterations=screen) for t in trials]
            scores = [silhouette_mismatch(fitter, r.params, cams, masks) for r in fits]
            trials = [fits[int(np.argmin(scores))].params]
        for trial in trials:
            r = fitter.fit(views, trial, None, shape=False, iterations=rest)
            sc = silhouette_mismatch(fitter, r.params, cams, masks)
            if sc < gain * best_score:
                best, best_score = r, sc
    return best, best_score


def half_masks(cams: list[Camera], sils: list) -> list:
    """Each camera's observed silhouette at half resolution, (h/2, w/2) bool, or None where empty."""
    return [None if s is None or s.empty else
            cv2.resize(s.mask, (c.width // 2, c.height // 2), interpolation=cv2.INTER_AREA) > 127
            for c, s in zip(cams, sils)]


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


def _arm_start(model: BodyModel, params: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The asset pose (J, 3) of ``params``, its shape (t,) and the standing pose (J, 3) of that shape."""
    asset = model.asset
    shape = params[6 + model.n_dof:]
    pose = model.asset_pose(params[3:6], params[6:6 + model.n_dof])
    return pose, shape, standing_pose(asset, np.pad(shape, (0, asset.n_components - shape.size)))


def _clipped_params(model: BodyModel, params: np.ndarray, pose: np.ndarray, shape: np.ndarray) -> np.ndarray:
    """Parameters with ``params``' translation, the asset pose ``pose`` and ``shape``, within the limits."""
    lo, hi = model.lower_upper()
    return np.clip(model.params_from_pose(params[:3], pose, shape), lo, hi)


def mirrored_swing(model: BodyModel, params: np.ndarray) -> np.ndarray:
    """``params`` with both upper arms swung the other way about the standing pose (shoulder local x):
    the forward/backward ambiguity of a walk's arm swing seen by cameras in front or behind, where
    mending one arm at a time does not pay while the other is wrong too."""
    pose, shape, rest = _arm_start(model, params)
    for chain in skeleton_roles(model.asset).arms:
        pose[chain[0], 0] = 2.0 * rest[chain[0], 0] - pose[chain[0], 0]
    return _clipped_params(model, params, pose, shape)


def arm_variants(model: BodyModel, params: np.ndarray, arm: int) -> list[np.ndarray]:
    """Copies of ``params`` with arm ``arm`` (index into ``skeleton_roles(asset).arms``) hanging as in the
    standing pose, or its upper arm turned forward, backward, sideways and forward-sideways (radians about
    the shoulder's local x / z)."""
    asset = model.asset
    chain = skeleton_roles(asset).arms[arm]
    s, elbow = chain[:2]
    pose, shape, rest = _arm_start(model, params)
    lowers = lowering_sign(asset, None, pose, s, elbow, asset.evaluate(None, pose)[1])
    hanging = pose.copy()
    hanging[list(chain)] = rest[list(chain)]
    out = [hanging]
    for fwd, side in ((0.8, 0.0), (-0.7, 0.0), (0.0, -0.9), (0.8, -0.6)):
        p = pose.copy()
        p[s, 0] += fwd
        p[s, 2] += lowers * side  # negative: raise the arm sideways
        out.append(p)
    return [_clipped_params(model, params, p, shape) for p in out]


# ------------------------------------------------------------------ the loop
def track_sequence(seq_dir: str | Path, out_dir: str | Path, asset: BodyAsset | str | Path | None = "default",
                   config: TrackConfig = TrackConfig(), rig_file: str | Path | None = None, overwrite: bool = False,
                   progress: bool = True, compare_no_shape: bool = False) -> dict:
    """Track one sequence folder; writes the outputs into ``out_dir`` and returns the metrics summary.

    With ``compare_no_shape`` the sequence is tracked a second time without shape estimation into
    ``out_dir/no_shape`` and ``contour_error.png`` compares the two.
    """
    seq_dir, out_dir = Path(seq_dir), Path(out_dir)
    if not seq_dir.is_dir():
        raise FileNotFoundError(f"sequence folder {seq_dir} not found")
    asset = asset if isinstance(asset, BodyAsset) else load_asset(asset)
    with threadpool_limits(limits=1):  # one core per sequence: BLAS threads only slow these small products down
        summary = _track(seq_dir, out_dir, asset, config, rig_file, overwrite, progress)
        if compare_no_shape:
            other = _track(seq_dir, out_dir / "no_shape", asset, dataclasses.replace(config, shape=False, overlays=False),
                           rig_file, overwrite, progress)
            plot_comparison(out_dir / "contour_error.png", summary, other, overwrite)
            summary["no_shape"] = {k: other[k] for k in ("fps", "stature_m", "contour_error_px")}
            write_json(out_dir / "metrics.json", _metrics_json(summary), overwrite=True)
    return summary


@dataclass
class FrameResult:
    """One processed frame: status (tracked | initialised | poor | lost), parameters (P,) or None,
    the fit (None when lost), flags and stage timings (ms)."""

    status: str
    params: np.ndarray | None
    fit: object
    flags: list
    timings: dict
    silhouettes: list


class Tracker:
    """The per-frame state machine: observe, predict, fit (or initialise), flag."""

    def __init__(self, asset: BodyAsset, rig: Rig, config: TrackConfig):
        self.asset = asset
        self.rig = rig
        self.config = config
        self.cams = rig.cameras
        self.up = estimate_up(self.cams)
        self.model = BodyModel(asset, config.dof)
        self.fitter = Fitter(self.model, dataclasses.replace(config.fit, shape=config.shape))
        self.memory = ShapeMemory.empty(self.model.n_shape, config.shape_memory)
        self.x = self.prev = self.shape_est = None
        self.bad_streak = 0
        self.need_init = True
        self.frame = 0
        self.rois: dict[str, tuple[int, int, int, int]] = {}  # camera -> where to look for the person next
        self.mismatch: collections.deque = collections.deque(maxlen=8)  # silhouette mismatch of recent rechecks

    def process(self, images: dict, flags: list | None = None) -> FrameResult:
        """Track one frame from its images (camera name -> (H, W, 3) uint8 or None)."""
        config, model, fitter = self.config, self.model, self.fitter
        D = model.n_dof
        flags = list(flags or [])
        timings = {}
        t1 = _clocks()
        views, sils, obs_flags = observe(images, self.rig, config, timings, self.rois)
        flags += obs_flags
        m = config.roi_margin_px
        self.rois = {c.name: (s.bbox[0] - m, s.bbox[1] - m, s.bbox[2] + m, s.bbox[3] + m)
                     for c, s in zip(self.cams, sils) if m > 0 and s is not None and not s.empty}
        t2 = _clocks()
        f = self.frame
        self.frame += 1
        shape_on = config.shape and (config.freeze_shape_after is None or f < config.freeze_shape_after)
        memory = self.memory if shape_on else None
        status, res = "tracked", None
        if all(v.field is None for v in views):
            status = "lost"
            flags.append("no camera sees the person; frame marked lost")
            self.need_init = True
        elif self.need_init or self.x is None:
            res = initialise(fitter, model, views, sils, self.cams, self.up, self.shape_est, config, memory)
            if res is None:
                status = "lost"
                flags.append("the silhouettes do not intersect in 3D (no visual hull); frame marked lost")
            else:
                status = "initialised"
                self.mismatch.clear()
                self.mismatch.append(silhouette_mismatch(fitter, res.params, self.cams, half_masks(self.cams, sils)))
                self.prev = res.params
        else:
            pred = self.x.copy()
            if self.prev is not None:
                pred[: 6 + D] += config.velocity * (self.x[: 6 + D] - self.prev[: 6 + D])
            pred = np.clip(pred, fitter.lower, fitter.upper)
            res = fitter.fit(views, pred, memory, shape=shape_on)
            if config.recheck_every and f % config.recheck_every == 0:
                res = recheck_arms(fitter, model, views, sils, self.cams, res, memory, shape_on, self.mismatch, config.recheck_rise,
                                   config.recheck_iterations, config.recheck_screen)
            self.prev = self.x
        t3 = _clocks()
        _record(timings, "fit", t3 - t2)
        _record(timings, "total", t3 - t1)
        if res is not None:
            self.x = res.params
            self.need_init = False
            if shape_on and res.shape_info is not None:
                self.memory.update(self.x[6 + D:], res.shape_info)
            self.shape_est = self.x[6 + D:].copy()
            mean_err = float(np.nanmean(res.contour_error)) if np.isfinite(res.contour_error).any() else math.inf
            if mean_err > config.lost_px:
                self.bad_streak += 1
                flags.append(f"contour error {mean_err:.2f} px exceeds {config.lost_px:g} px")
                status = "poor"
                if self.bad_streak >= config.reinit_after:
                    self.need_init = True
                    flags.append("re-initialising at the next frame")
            else:
                self.bad_streak = 0
        return FrameResult(status, None if self.x is None else self.x.copy(), res, flags, timings, sils)


def _track(seq_dir: Path, out_dir: Path, asset: BodyAsset, config: TrackConfig, rig_file, overwrite: bool, progress: bool) -> dict:
    cv2.setNumThreads(1)  # one core per sequence; run sequences in parallel for more
    out_dir.mkdir(parents=True, exist_ok=True)
    for name in OUTPUT_FILES:
        check_writable(out_dir / name, overwrite)
    rig = open_rig(seq_dir, config, rig_file)
    cams = rig.cameras
    tracker = Tracker(asset, rig, config)
    model = tracker.model
    n_frames = rig.frames.count if config.max_frames is None else min(rig.frames.count, config.max_frames)
    if n_frames == 0:
        raise ValueError(f"{seq_dir}: the cameras have no frames")
    D = model.n_dof
    params = np.full((n_frames, model.n_params), np.nan)
    contour_err = np.full((n_frames, len(cams)), np.nan)
    lost = np.zeros(n_frames, dtype=bool)
    per_frame = []
    overlay_dir = out_dir / "overlays"
    iterator = range(n_frames)
    if progress and n_frames > 1:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc=f"track {seq_dir.name}", unit="frame")
    for f in iterator:
        t0 = time.perf_counter()
        images, flags = rig.frames.read(f)
        decode = 1e3 * (time.perf_counter() - t0)
        fr = tracker.process(images, flags)
        fr.timings["decode"] = decode
        res = fr.fit
        if res is not None:
            contour_err[f] = res.contour_error
        lost[f] = fr.status == "lost"
        if fr.params is not None:
            params[f] = fr.params
        if config.overlays and res is not None:
            verts = model.evaluate(res.params).vertices
            write_overlays(overlay_dir, f, images, cams, fr.silhouettes, verts, model, overwrite)
        per_frame.append({
            "frame": f, "status": fr.status,
            "contour_error_px": {c.name: _num(contour_err[f, i]) for i, c in enumerate(cams)},
            "contour_error_mean_px": _num(np.nanmean(contour_err[f])) if np.isfinite(contour_err[f]).any() else None,
            "points": {c.name: int(res.points[i]) for i, c in enumerate(cams)} if res is not None else None,
            "stature_m": _num(stature(asset, fr.params[6 + D:])) if fr.params is not None else None,
            "timings_ms": {k: round(v, 3) for k, v in fr.timings.items()},
            "flags": fr.flags,
        })
    rig.frames.close()
    return _write_outputs(out_dir, seq_dir, asset, model, config, rig, params, contour_err, lost, per_frame, overwrite)


def _num(v) -> float | None:
    v = float(v)
    return round(v, 6) if math.isfinite(v) else None


def _fill_missing(params: np.ndarray) -> np.ndarray:
    """Frames before the first tracked one take its parameters (for the exports)."""
    out = params.copy()
    ok = np.flatnonzero(np.isfinite(out).all(axis=1))
    if ok.size == 0:
        return out
    for f in range(out.shape[0]):
        if not np.isfinite(out[f]).all():
            prev = ok[ok < f]
            out[f] = out[prev[-1] if prev.size else ok[0]]
    return out


def _write_outputs(out_dir: Path, seq_dir: Path, asset: BodyAsset, model: BodyModel, config: TrackConfig, rig: Rig,
                   params: np.ndarray, contour_err: np.ndarray, lost: np.ndarray, per_frame: list, overwrite: bool) -> dict:
    D = model.n_dof
    tracked = np.isfinite(params).all(axis=1)
    filled = _fill_missing(params)
    fps = config.fps or _video_fps(rig) or 30.0
    summary = _summary(seq_dir, asset, model, config, rig, filled, tracked, contour_err, lost, per_frame)
    if tracked.any():
        translation = filled[:, :3]
        rotation = filled[:, 3:6]
        angles = filled[:, 6:6 + D]
        shapes = filled[:, 6 + D:]
        poses = np.stack([model.asset_pose(r, a) for r, a in zip(rotation, angles)])
        verts, joints = asset.evaluate(shapes, poses, translation)
        with atomic_path(out_dir / "track.npz", overwrite) as tmp:
            np.savez_compressed(
                tmp, translation=translation, rotation=rotation, joint_angles=angles,
                dof_names=np.asarray(model.dofs.names, dtype=str), shape=shapes, pose=poses,
                joints=joints, joint_names=np.asarray(asset.joint_names, dtype=str),
                vertices=verts.astype(np.float32), faces=asset.faces.astype(np.int32), tracked=tracked, lost=lost,
                contour_error_px=contour_err, camera_names=np.asarray([c.name for c in rig.cameras], dtype=str),
                capture_fps=np.float64(fps),
            )
        from formats.bvh import write_bvh
        from formats.usd import write_usd_animation

        write_bvh(asset, out_dir / "motion.bvh", poses, translation, shapes[-1], fps, overwrite=overwrite)
        write_usd_animation(asset, out_dir / "motion.usda", translation, poses, shapes, fps, overwrite=overwrite)
        summary["outputs"] = list(OUTPUT_FILES)
        plot_stature(out_dir / "stature.png", summary, overwrite)
    else:
        summary["outputs"] = ["metrics.json"]
        summary["warnings"].append("the person was never found; only metrics.json was written")
    write_json(out_dir / "metrics.json", _metrics_json(summary), overwrite)
    summary["out_dir"] = str(out_dir)
    return summary


def _video_fps(rig: Rig) -> float:
    cap = rig.frames.cameras[rig.cameras[0].name]
    if cap.video is None:
        return 0.0
    v = cv2.VideoCapture(str(cap.video))
    fps = float(v.get(cv2.CAP_PROP_FPS) or 0.0)
    v.release()
    return fps if math.isfinite(fps) and fps > 0 else 0.0


def _summary(seq_dir, asset, model, config, rig, params, tracked, contour_err, lost, per_frame) -> dict:
    D = model.n_dof
    totals = np.array([p["timings_ms"].get("total", np.nan) for p in per_frame])
    ok = np.array([p["status"] == "tracked" for p in per_frame])
    stages = ("silhouette", "distance", "fit", "total", "decode", "silhouette_cpu", "distance_cpu", "fit_cpu", "total_cpu")
    med = {s: _num(np.median([p["timings_ms"][s] for p in per_frame if p["status"] == "tracked" and s in p["timings_ms"]]))
           if ok.any() else None for s in stages}
    statures = [p["stature_m"] for p in per_frame]
    final_stature = next((s for s in reversed(statures) if s is not None), None)
    valid = np.isfinite(contour_err)
    per_cam = {c.name: _num(np.nanmean(contour_err[:, i])) if valid[:, i].any() else None for i, c in enumerate(rig.cameras)}
    frame_mean = np.array([np.nanmean(r) if np.isfinite(r).any() else np.nan for r in contour_err])
    conv = _converged_from(statures)
    after = frame_mean[conv:] if conv is not None else frame_mean[:0]
    median_total = float(np.median(totals[ok])) if ok.any() else float(np.nanmedian(totals)) if np.isfinite(totals).any() else math.nan
    return {
        "sequence": str(seq_dir),
        "asset": {"name": asset.metadata.get("name"), "version": asset.asset_version, "checksum": asset.metadata.get("checksum")},
        "cameras": [c.name for c in rig.cameras],
        "frames": len(per_frame),
        "fps": _num(1000.0 / median_total) if median_total and math.isfinite(median_total) else 0.0,
        "stature_m": final_stature,
        "stature_m_per_frame": statures,
        "shape_converged_frame": conv,
        "shape": [float(v) for v in params[-1, 6 + D:]] if tracked.any() else None,
        "contour_error_px": {
            "mean": _num(np.nanmean(frame_mean)) if np.isfinite(frame_mean).any() else None,
            "per_camera": per_cam,
            "max": _num(np.nanmax(frame_mean)) if np.isfinite(frame_mean).any() else None,
            "mean_after_convergence": _num(np.nanmean(after)) if np.isfinite(after).any() else None,
            "max_after_convergence": _num(np.nanmax(after)) if np.isfinite(after).any() else None,
            "per_frame": [_num(v) if np.isfinite(v) else None for v in frame_mean],
        },
        "lost_frames": [int(i) for i in np.flatnonzero(lost)],
        "poor_frames": [p["frame"] for p in per_frame if p["status"] == "poor"],
        "timings_ms_median": med,
        "decode_ms_median": med["decode"],
        "warnings": list(rig.warnings),
        "config": _config_json(config),
        "dof_names": list(model.dofs.names),
        "per_frame": per_frame,
    }


def _converged_from(statures: list, tol_m: float = 0.005) -> int | None:
    """First frame from which the stature estimate stays within ``tol_m`` of its final value."""
    s = np.array([np.nan if v is None else v for v in statures], dtype=float)
    ok = np.flatnonzero(np.isfinite(s))
    if ok.size == 0:
        return None
    final = s[ok[-1]]
    bad = np.flatnonzero(~(np.abs(s - final) <= tol_m))
    bad = bad[bad < ok[-1]]
    return int(bad[-1] + 1) if bad.size else int(ok[0])


def _config_json(config: TrackConfig) -> dict:
    d = dataclasses.asdict(config)
    return json.loads(json.dumps(d, default=lambda o: list(o) if isinstance(o, tuple) else str(o)))


def _metrics_json(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k != "out_dir"}


# ------------------------------------------------------------------ overlays and plots
def write_overlays(folder: Path, frame: int, images: dict, cams: list[Camera], sils, vertices: np.ndarray,
                   model: BodyModel, overwrite: bool) -> None:
    """``folder/<cam>/NNNNNN.jpg``: the model's outline (red) and the observed silhouette (green)."""
    from .contour import rasterise

    for cam, sil in zip(cams, sils):
        img = images.get(cam.name)
        if img is None or img.shape[:2] != (cam.height, cam.width):
            continue
        out = img.copy()
        if sil is not None and sil.contours:
            cv2.polylines(out, [c.reshape(-1, 1, 2).astype(np.int32) for c in sil.contours], True, (0, 200, 0), 1)
        uv, front = cam.project(vertices)
        if front.all():
            mask = rasterise(uv, model.faces, (cam.height, cam.width))
            cs, _ = cv2.findContours(mask, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(out, cs, -1, (0, 0, 255), 1)
        d = folder / cam.name
        d.mkdir(parents=True, exist_ok=True)
        write_bytes(d / f"{frame:06d}.jpg", cv2.imencode(".jpg", out, [int(cv2.IMWRITE_JPEG_QUALITY), 90])[1].tobytes(), overwrite)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_stature(path: Path, summary: dict, overwrite: bool) -> None:
    """Estimated stature over frames (Tarumi et al., Fig. 15)."""
    plt = _pyplot()
    s = [np.nan if v is None else v for v in summary["stature_m_per_frame"]]
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.plot(np.arange(len(s)), s)
    ax.set_xlabel("frame")
    ax.set_ylabel("estimated stature (m)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path, overwrite) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def plot_comparison(path: Path, with_shape: dict, no_shape: dict, overwrite: bool) -> None:
    """Mean contour error per frame with and without shape estimation (Tarumi et al., Fig. 14)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.2))
    for s, label in ((with_shape, "with shape estimation"), (no_shape, "without (--no-shape)")):
        e = [np.nan if v is None else v for v in s["contour_error_px"]["per_frame"]]
        m = s["contour_error_px"]["mean"]
        ax.plot(np.arange(len(e)), e, label=f"{label}: mean {m:.2f} px" if m is not None else label)
    ax.set_xlabel("frame")
    ax.set_ylabel("mean contour error (px)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path, overwrite) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


# ------------------------------------------------------------------ many sequences
def is_sequence_dir(path: Path) -> bool:
    return any((path / n).exists() for n in ("intri.yml", "rig.json", "rig.toml"))


def _track_job(job: dict) -> dict:
    return track_sequence(job["seq"], job["out"], job["asset"], job["config"], job.get("rig"), job["overwrite"], False,
                          job["compare"])


def track(seq_dir: str | Path, out_dir: str | Path, asset="default", config: TrackConfig = TrackConfig(),
          rig_file=None, overwrite: bool = False, compare_no_shape: bool = False, mapper: Mapper = serial_map, progress: bool = True) -> list[dict]:
    """Track ``seq_dir`` (one sequence, or a folder of sequence folders run as parallel jobs through
    ``mapper`` from ``statbody.jobs.make_mapper``); returns one summary (or error) per sequence."""
    seq_dir, out_dir = Path(seq_dir), Path(out_dir)
    if not seq_dir.is_dir():
        raise FileNotFoundError(f"sequence folder {seq_dir} not found")
    if is_sequence_dir(seq_dir) or rig_file is not None:
        return [track_sequence(seq_dir, out_dir, asset, config, rig_file, overwrite, progress, compare_no_shape)]
    subs = sorted(p for p in seq_dir.iterdir() if p.is_dir() and is_sequence_dir(p))
    if not subs:
        raise CalibrationError(f"{seq_dir}: neither a sequence (intri.yml/extri.yml, rig.json or rig.toml) nor a folder of sequences")
    asset_obj = asset if isinstance(asset, BodyAsset) else load_asset(asset)
    jobs = [{"seq": str(p), "out": str(out_dir / p.name), "asset": asset_obj, "config": config, "rig": None,
             "overwrite": overwrite, "compare": compare_no_shape} for p in subs]
    results: list[dict] = [None] * len(jobs)
    for i, res in mapper(_track_job, jobs):
        if isinstance(res, Exception):
            results[i] = {"sequence": jobs[i]["seq"], "error": f"{type(res).__name__}: {res}"}
        else:
            results[i] = res
    return results
