"""Person silhouettes by background subtraction: colour difference, shadows, morphology, largest blobs.

Each frame is compared with the background as the camera sees it now: a per-channel gain (exposure and
white-balance drift, a plate shot at another exposure) is fitted robustly on sampled pixels of the whole
image (``frame_statistics``), and a pixel that is a darker copy of the background with its chromaticity is
a cast shadow, not the person (``background_difference``: the brightness/chromaticity distortion test of
Horprasert, Harwood and Davis, "A statistical approach for real-time robust background subtraction and
shadow detection", ICCV FRAME-RATE workshop 1999, as in OpenCV's MOG2 ``detectShadows``), unless the
cameras' geometry says it cannot be a shadow on the floor (``segment``'s ``not_shadow``,
``tracking.floorcheck``).
Without a background image the background is estimated from the sequence itself (temporal median of
sampled frames, or OpenCV's MOG2 model). An optional level-set refinement (scikit-image morphological
Chan-Vese on the colour-difference image) moves the outline onto the strongest difference boundary.
Images are (H, W, 3) uint8 BGR as OpenCV reads them; masks are (H, W) uint8 with 255 = person.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import cv2
import numpy as np

from . import kernels


@dataclass(frozen=True)
class SilhouetteConfig:
    """Background-subtraction settings.

    threshold: colour difference (max over B, G, R; 0-255) above which a pixel is foreground;
        None = automatic, ``max(min_threshold, noise_factor * median difference)`` per image.
    open_px, close_px: sizes of the elliptic opening (removes specks) and closing (fills gaps), pixels.
    blob_ratio: blobs at least this fraction of the largest blob's area are kept (a person split by an
        occluder); min_area: smallest blob kept, as a fraction of the image area.
    min_hole: holes (e.g. between arm and body) smaller than this fraction of the image are filled.
    edge_fraction: boundary pixels whose colour difference is below this fraction of the nearby interior's
        (the largest 3x3 mean difference 2 px or more inside, within 5x5) are dropped: a pixel counts as the person when it is mostly covered, which removes
        the outward bias (~0.4 px) of a low threshold on blurred edges; None keeps the thresholded edge.
    levelset_iterations: iterations of the optional Chan-Vese refinement (``refine=True``).
    gain: compare each frame with the background times a per-channel gain fitted on the frame
        (``frame_statistics``: exposure and white-balance drift, a plate shot at another exposure);
        gain_inliers: samples whose difference to the gained background is within this multiple of the
        median difference refine the gain (the person and its shadow are left out).
    shadow: drop pixels that are a darker copy of the background (``background_difference``): brightness
        ratio ``alpha = I.E / E.E`` within [shadow_min_brightness, shadow_max_brightness] and chromaticity
        distortion ``|I - alpha E|`` within ``shadow_max_chroma * alpha |E|`` (added in quadrature to
        ``shadow_noise`` x the image's median difference: the sensor noise on dark floors).
    floor_check: with the cameras' geometry (``observe``), a shadow-like pixel whose ray misses the floor
        of the capture area, or whose floor point another camera sees as plain background, is the person,
        not a shadow (``tracking.floorcheck``; shadows on walls are then not suppressed).
    model_blobs: while tracking, a blob smaller than ``blob_ratio`` of the largest (but at least ``min_area``)
        is kept when at least this fraction of its pixels lie inside the body predicted for the frame (the
        model's silhouette at the constant-velocity prediction, ``observe.PredictedBody``): legs cut off
        the torso by a band of shadow-like or camouflaged pixels (dark trousers over a floor of their hue)
        are small blobs of a small, distant person; a separate floor shadow lies mostly outside the body.
        The decision is per blob, so the prediction's error of a few pixels does not move the outline.
        None keeps the blobs by their size alone.
    hole_fraction: a hole in the person whose median colour difference is at least this fraction of the
        threshold is filled (clothing close to the background's colour, shading taken for a shadow); a gap
        that shows the background (e.g. between arm and body) has the difference of the noise. None keeps
        every hole of at least ``min_hole``.
    """

    threshold: float | None = None
    min_threshold: float = 18.0
    noise_factor: float = 5.0
    open_px: int = 3
    close_px: int = 5
    blob_ratio: float = 0.15
    min_area: float = 2e-4
    min_hole: float = 5e-5
    edge_fraction: float | None = 0.5
    refine: bool = False
    levelset_iterations: int = 4
    gain: bool = True
    gain_inliers: float = 3.0
    shadow: bool = True
    shadow_min_brightness: float = 0.4
    shadow_max_brightness: float = 0.95
    shadow_max_chroma: float = 0.08
    shadow_noise: float = 1.0
    floor_check: bool = True
    model_blobs: float | None = 0.5
    hole_fraction: float | None = 0.75


@dataclass
class Silhouette:
    """One camera's silhouette.

    mask: (H, W) uint8, 255 = person; contours: outer boundaries and kept holes, each (n, 2) int32 pixel
    coordinates (x, y); bbox: (x0, y0, x1, y1) inclusive-exclusive pixel box of the person, None when
    empty; area: pixels; threshold: the colour-difference threshold used; gain: (3,) B, G, R gain applied
    to the background (ones without ``SilhouetteConfig.gain``).
    """

    mask: np.ndarray
    contours: list
    bbox: tuple[int, int, int, int] | None
    area: int
    threshold: float
    gain: tuple[float, float, float] = (1.0, 1.0, 1.0)

    @property
    def empty(self) -> bool:
        return self.bbox is None

    @functools.cached_property
    def half_mask(self) -> np.ndarray:
        """(H/2, W/2) bool: the mask at half resolution (area-averaged, more than half covered); made once
        per silhouette (the arm check, the orientation test and a re-initialisation all compare with it)."""
        h, w = self.mask.shape
        return cv2.resize(self.mask, (w // 2, h // 2), interpolation=cv2.INTER_AREA) > 127

    def touches_border(self) -> bool:
        """True when the person reaches the image border (partly out of view)."""
        if self.bbox is None:
            return False
        h, w = self.mask.shape
        x0, y0, x1, y1 = self.bbox
        return x0 <= 0 or y0 <= 0 or x1 >= w or y1 >= h


SAMPLE_STEP = 8  # the image statistics (gain, noise) use every 8th pixel of every 8th row: 4800 at 640 x 480


@dataclass(frozen=True)
class FrameStatistics:
    """What the whole image says about its background: gain (3,) float64 B, G, R to apply to the background;
    noise: median colour difference (0-255) of the sampled pixels to the gained background;
    threshold: the colour-difference threshold for this frame."""

    gain: np.ndarray
    noise: float
    threshold: float


def frame_statistics(image: np.ndarray, background: np.ndarray, config: SilhouetteConfig) -> FrameStatistics:
    """Gain, noise and threshold of one frame (H, W, 3) uint8 against its background from every
    ``SAMPLE_STEP``-th pixel of every ``SAMPLE_STEP``-th row of the whole image, most of which are
    background (``kernels.background_statistics``: a robust per-channel gain, then the median colour
    difference); the threshold is ``max(min_threshold, noise_factor * noise)`` unless ``config.threshold``
    fixes it."""
    image, background = _three_channels(image), _three_channels(background)
    gain, noise = kernels.background_statistics(image, background, SAMPLE_STEP, config.gain, config.gain_inliers)
    thr = float(config.threshold) if config.threshold is not None else max(config.min_threshold, config.noise_factor * noise)
    return FrameStatistics(gain, float(noise), thr)


def _three_channels(image: np.ndarray) -> np.ndarray:
    return cv2.merge([image] * 3) if image.ndim == 2 else image


def background_difference(image: np.ndarray, background: np.ndarray, stats: FrameStatistics,
                          config: SilhouetteConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(diff, raw, shadow), each (H, W) uint8, of ``image`` against ``background`` (H, W, 3) uint8 gained by
    ``stats.gain``: the largest per-channel colour difference, the foreground above
    ``stats.threshold`` (255) and the shadow pixels taken out of it (255; none without ``config.shadow``).

    A shadow pixel darkens the background without changing its colour (Horprasert et al. 1999): brightness
    distortion ``alpha = I.E / E.E`` in [shadow_min_brightness, shadow_max_brightness] and chromaticity
    distortion ``|I - alpha E|`` within ``shadow_max_chroma * alpha |E|`` in quadrature with
    ``shadow_noise * stats.noise``. One compiled pass (``kernels.background_difference``).
    """
    if image.shape != background.shape:
        raise ValueError(f"image {image.shape} and background {background.shape} differ in size")
    shadow = config.shadow and image.ndim == 3  # a grey image cannot tell a shadow from a dark person
    image, background = _three_channels(image), _three_channels(background)
    t = int(np.clip(np.floor(stats.threshold), 0, 254))
    return kernels.background_difference(image, background, stats.gain, t, shadow,
                                         config.shadow_min_brightness, config.shadow_max_brightness,
                                         config.shadow_max_chroma ** 2, (config.shadow_noise * stats.noise) ** 2)


def _kernel(px: int) -> np.ndarray | None:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (px, px)) if px > 1 else None


def clean_mask(raw: np.ndarray, config: SilhouetteConfig, image_area: int | None = None,
               diff: np.ndarray | None = None, threshold: float = 0.0, expected=None,
               origin: tuple[int, int] = (0, 0)) -> tuple[np.ndarray, list, tuple | None, int]:
    """Morphology, then keep the largest blob(s) with their large holes; (mask, contours, bbox, area).

    ``image_area``: pixels of the whole image when ``raw`` is a part of it (``min_area``, ``min_hole``
    are fractions of it; default ``raw.size``). With the colour difference ``diff`` (H, W), a hole whose
    median difference is at least ``config.hole_fraction`` x ``threshold`` is filled: the background does
    not show there, the person's clothing is close to its colour (or its own shading looked like a shadow).
    ``expected``: a test (n, 2) int image pixels (x, y) -> (n,) bool, True inside the body predicted for
    the frame; a smaller blob mostly inside it is kept too (``config.model_blobs``); ``origin``: the image
    pixel of ``raw``'s (0, 0).
    """
    area_ref = raw.size if image_area is None else image_area
    k = _kernel(config.open_px)
    m = cv2.morphologyEx(raw, cv2.MORPH_OPEN, k) if k is not None else raw
    k = _kernel(config.close_px)
    if k is not None:
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, k)
    contours, hierarchy = cv2.findContours(m, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    out = np.zeros_like(raw)
    if not contours:
        return out, [], None, 0
    hierarchy = hierarchy[0]
    areas = np.array([cv2.contourArea(c) for c in contours])
    outer = np.flatnonzero(hierarchy[:, 3] < 0)
    best = areas[outer].max()
    keep = [i for i in outer if areas[i] >= max(config.blob_ratio * best, config.min_area * area_ref)]
    if expected is not None and config.model_blobs is not None:
        small = [i for i in outer if config.min_area * area_ref <= areas[i] < config.blob_ratio * best]
        keep += [i for i in small if _fraction_inside(contours[i], expected, origin) >= config.model_blobs]
    if not keep:
        return out, [], None, 0
    keep_set = set(keep)
    holes = [i for i in range(len(contours)) if hierarchy[i, 3] in keep_set and areas[i] >= config.min_hole * area_ref]
    if diff is not None and config.hole_fraction is not None:
        holes = [i for i in holes if _median_inside(diff, contours[i]) < config.hole_fraction * threshold]
    cv2.drawContours(out, [contours[i] for i in keep], -1, 255, thickness=cv2.FILLED)
    if holes:
        cv2.drawContours(out, [contours[i] for i in holes], -1, 0, thickness=cv2.FILLED)
    x, y, bw, bh = cv2.boundingRect(np.concatenate([contours[i] for i in keep]))
    area = int(cv2.countNonZero(out))
    return out, [contours[i].reshape(-1, 2) for i in keep + holes], (int(x), int(y), int(x + bw), int(y + bh)), area


def _filled(contour: np.ndarray) -> tuple[int, int, np.ndarray]:
    """(x, y, inside): ``contour`` (an OpenCV contour) filled in its bounding box, whose corner is pixel
    (x, y); inside (h, w) uint8, 255 inside."""
    x, y, w, h = cv2.boundingRect(contour)
    inside = np.zeros((h, w), np.uint8)
    cv2.drawContours(inside, [contour], -1, 255, thickness=cv2.FILLED, offset=(-x, -y))
    return x, y, inside


def _fraction_inside(contour: np.ndarray, expected, origin: tuple[int, int]) -> float:
    """Fraction of the pixels inside ``contour`` (an OpenCV contour, offset by ``origin`` in the image) for
    which ``expected`` (n, 2) int (x, y) -> (n,) bool is True."""
    x, y, inside = _filled(contour)
    xy = cv2.findNonZero(inside)
    if xy is None:
        return 0.0
    xy = xy.reshape(-1, 2) + np.array([x + origin[0], y + origin[1]], dtype=xy.dtype)
    return float(np.count_nonzero(expected(xy))) / len(xy)


def _median_inside(image: np.ndarray, contour: np.ndarray) -> float:
    """Median of ``image`` (H, W) over the pixels inside ``contour`` (an OpenCV contour)."""
    x, y, inside = _filled(contour)
    h, w = inside.shape
    return float(np.median(image[y:y + h, x:x + w][inside > 0]))


def outline(mask: np.ndarray) -> tuple[list, tuple | None, int]:
    """(contours, bbox, area) of a cleaned mask: its outer boundaries and holes as (n, 2) int32 arrays."""
    contours, _ = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return [], None, 0
    x, y, w, h = cv2.boundingRect(np.concatenate(contours))
    return [c.reshape(-1, 2) for c in contours], (int(x), int(y), int(x + w), int(y + h)), int(cv2.countNonZero(mask))


def segment(image: np.ndarray, background: np.ndarray, config: SilhouetteConfig = SilhouetteConfig(),
            roi: tuple[int, int, int, int] | None = None, stats: FrameStatistics | None = None,
            not_shadow=None, expected=None) -> Silhouette:
    """Silhouette of the person in ``image`` (H, W, 3) against ``background`` (H, W, 3), both uint8.

    The background's gain and the threshold come from the whole image (``frame_statistics``, or
    ``stats`` when given); ``roi`` (x0, y0, x1, y1): where to look first (e.g. the previous frame's box
    grown by the motion to expect). When the person found there comes within a few pixels of a side of
    the box that is not the image border, or nothing is found, the whole image is segmented instead, so
    the guess changes the cost, not the result. ``not_shadow``: a test of shadow-like pixels, (n, 2) int
    (x, y) -> (n,) bool True where the pixel is the person after all (``FloorCheck``, via ``observe``).
    ``expected``: the same kind of test, True inside the body predicted for the frame (``clean_mask``).
    """
    if image.shape != background.shape:
        raise ValueError(f"image {image.shape} and background {background.shape} differ in size")
    stats = frame_statistics(image, background, config) if stats is None else stats
    h, w = image.shape[:2]
    if roi is not None:
        x0, y0, x1, y1 = max(0, roi[0]), max(0, roi[1]), min(w, roi[2]), min(h, roi[3])
        if x1 > x0 and y1 > y0 and (x1 - x0) * (y1 - y0) < h * w:
            sil = _segment_box(image, background, stats, config, (x0, y0, x1, y1), not_shadow, expected)
            if sil is not None:
                return sil
    return _segment_box(image, background, stats, config, (0, 0, w, h), not_shadow, expected)


def _segment_box(image, background, stats: FrameStatistics, config: SilhouetteConfig, box, not_shadow=None,
                 expected=None) -> Silhouette | None:
    """``segment`` inside ``box`` (x0, y0, x1, y1); None when the box is a part of the image and the
    person is not found well inside it."""
    h, w = image.shape[:2]
    x0, y0, x1, y1 = box
    thr = stats.threshold
    diff, raw, shadow = background_difference(image[y0:y1, x0:x1], background[y0:y1, x0:x1], stats, config)
    shadows = config.shadow and cv2.countNonZero(shadow) > 0
    if shadows and not_shadow is not None:
        xy = cv2.findNonZero(shadow).reshape(-1, 2)  # (x, y) in the box
        person = not_shadow(xy + np.array([x0, y0], dtype=xy.dtype))
        if person.any():
            xs, ys = xy[person, 0], xy[person, 1]
            shadow[ys, xs] = 0
            raw[ys, xs] = 255
            shadows = not person.all()
    mask, contours, bbox, area = clean_mask(raw, config, h * w, diff, thr, expected, (x0, y0))
    if shadows and bbox is not None:
        # the person's blurred rim over the background looks like a shadow (a darker background): shadow-like
        # pixels next to the person go back to it, and the edge rule below decides them by their difference
        mask = cv2.bitwise_or(mask, cv2.bitwise_and(cv2.dilate(mask, _SQUARE3), shadow))
        if not config.edge_fraction:
            contours, bbox, area = outline(mask)
    if config.edge_fraction and bbox is not None:
        mask = sharpen_edges(diff, mask, bbox, config.edge_fraction)
        contours, bbox, area = outline(mask)
    if config.refine and bbox is not None:
        mask = refine_levelset(diff, mask, bbox, thr, config.levelset_iterations)
        mask, contours, bbox, area = clean_mask(mask, dataclasses.replace(config, open_px=0, close_px=0), h * w)
    if (x1 - x0, y1 - y0) != (w, h):
        guard = max(config.open_px, config.close_px, 2)  # morphology near a cut edge would differ
        if bbox is None or (x0 > 0 and bbox[0] < guard) or (y0 > 0 and bbox[1] < guard) or \
                (x1 < w and bbox[2] > x1 - x0 - guard) or (y1 < h and bbox[3] > y1 - y0 - guard):
            return None
        full = np.zeros((h, w), dtype=np.uint8)
        full[y0:y1, x0:x1] = mask
        mask = full
        contours = [c + np.array([x0, y0], dtype=c.dtype) for c in contours]
        bbox = (bbox[0] + x0, bbox[1] + y0, bbox[2] + x0, bbox[3] + y0)
    return Silhouette(mask, contours, bbox, area, thr, tuple(float(v) for v in stats.gain))


def sharpen_edges(diff: np.ndarray, mask: np.ndarray, bbox, fraction: float, margin: int = 4) -> np.ndarray:
    """``mask`` without the boundary pixels whose colour difference ``diff`` (H, W) is below ``fraction``
    of the interior's around them (the largest 3x3 mean difference of the pixels at least 2 px inside,
    within 5x5; the mean keeps the sensor noise from raising the reference), inside ``bbox`` grown by
    ``margin``."""
    h, w = mask.shape
    x0, y0, x1, y1 = bbox
    x0, y0, x1, y1 = max(0, x0 - margin), max(0, y0 - margin), min(w, x1 + margin), min(h, y1 + margin)
    m = mask[y0:y1, x0:x1]
    d = diff[y0:y1, x0:x1]
    inner = cv2.erode(m, _SQUARE3)
    band = cv2.subtract(m, inner)
    local = cv2.dilate(cv2.bitwise_and(cv2.blur(d, (3, 3)), cv2.erode(inner, _SQUARE3)), _SQUARE5)
    weak = cv2.compare(d.astype(np.float32), cv2.multiply(local, fraction, dtype=cv2.CV_32F), cv2.CMP_LT)
    out = mask.copy()
    out[y0:y1, x0:x1] = cv2.subtract(m, cv2.bitwise_and(band, weak))
    return out


_SQUARE3 = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))
_SQUARE5 = cv2.getStructuringElement(cv2.MORPH_RECT, (5, 5))


def refine_levelset(diff: np.ndarray, mask: np.ndarray, bbox, threshold: float, iterations: int, margin: int = 8) -> np.ndarray:
    """Level-set refinement of ``mask`` (morphological Chan-Vese on the colour difference ``diff`` (H, W),
    inside the person's box plus ``margin``); returns a new (H, W) uint8 mask."""
    from skimage.segmentation import morphological_chan_vese

    h, w = mask.shape
    x0, y0, x1, y1 = bbox
    x0, y0 = max(0, x0 - margin), max(0, y0 - margin)
    x1, y1 = min(w, x1 + margin), min(h, y1 + margin)
    d = diff[y0:y1, x0:x1]
    roi = np.minimum(d.astype(np.float64), 3.0 * threshold) / (3.0 * threshold)
    ls = morphological_chan_vese(roi, iterations, init_level_set=(mask[y0:y1, x0:x1] > 0).astype(np.int8), smoothing=1)
    out = np.zeros_like(mask)
    out[y0:y1, x0:x1] = ls.astype(np.uint8) * 255
    return out


# ------------------------------------------------------------------ backgrounds without an empty-scene image
def median_background(frames: list[np.ndarray]) -> np.ndarray:
    """Temporal median (H, W, 3) uint8 of a list of frames (the person must move across them)."""
    if not frames:
        raise ValueError("no frames to estimate a background from")
    stack = np.stack(frames)
    return np.median(stack, axis=0).astype(np.uint8)


def mog2_background(frames: list[np.ndarray], history: int = 200, var_threshold: float = 16.0) -> np.ndarray:
    """Background image (H, W, 3) uint8 learnt by OpenCV's MOG2 model from ``frames``."""
    if not frames:
        raise ValueError("no frames to estimate a background from")
    sub = cv2.createBackgroundSubtractorMOG2(history=history, varThreshold=var_threshold, detectShadows=False)
    for _ in range(2):  # two passes so that every pixel sees the scene without the person
        for f in frames:
            sub.apply(f)
    bg = sub.getBackgroundImage()
    if bg is None:
        raise ValueError("MOG2 could not build a background image")
    return bg
