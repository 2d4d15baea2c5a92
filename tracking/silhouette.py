"""Person silhouettes by background subtraction: colour difference, morphology, largest blobs.

Without a background image the background is estimated from the sequence itself (temporal median of
sampled frames, or OpenCV's MOG2 model). An optional level-set refinement (scikit-image morphological
Chan-Vese on the colour-difference image) moves the outline onto the strongest difference boundary.
Images are (H, W, 3) uint8 BGR as OpenCV reads them; masks are (H, W) uint8 with 255 = person.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np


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
        (5x5 maximum) are dropped: a pixel counts as the person when it is mostly covered, which removes
        the outward bias (~0.4 px) of a low threshold on blurred edges; None keeps the thresholded edge.
    levelset_iterations: iterations of the optional Chan-Vese refinement (``refine=True``).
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


@dataclass
class Silhouette:
    """One camera's silhouette.

    mask: (H, W) uint8, 255 = person; contours: outer boundaries and kept holes, each (n, 2) int32 pixel
    coordinates (x, y); bbox: (x0, y0, x1, y1) inclusive-exclusive pixel box of the person, None when
    empty; area: pixels; threshold: the colour-difference threshold used.
    """

    mask: np.ndarray
    contours: list
    bbox: tuple[int, int, int, int] | None
    area: int
    threshold: float

    @property
    def empty(self) -> bool:
        return self.bbox is None

    def touches_border(self) -> bool:
        """True when the person reaches the image border (partly out of view)."""
        if self.bbox is None:
            return False
        h, w = self.mask.shape
        x0, y0, x1, y1 = self.bbox
        return x0 <= 0 or y0 <= 0 or x1 >= w or y1 >= h


def colour_difference(image: np.ndarray, background: np.ndarray) -> np.ndarray:
    """(H, W, C) uint8 per-channel |image - background|."""
    if image.shape != background.shape:
        raise ValueError(f"image {image.shape} and background {background.shape} differ in size")
    return cv2.absdiff(image, background)


def auto_threshold(diff: np.ndarray, config: SilhouetteConfig) -> float:
    """Threshold from the image's own noise: ``noise_factor`` x the median channel difference over a
    subsampled image (most pixels are background)."""
    if config.threshold is not None:
        return float(config.threshold)
    h, w = diff.shape[:2]
    small = cv2.resize(diff, (max(1, w // 4), max(1, h // 4)), interpolation=cv2.INTER_NEAREST)
    hist = np.bincount(small.ravel(), minlength=256)
    median = float(np.searchsorted(np.cumsum(hist), 0.5 * small.size))
    return max(config.min_threshold, config.noise_factor * median)


def foreground(diff: np.ndarray, threshold: float) -> np.ndarray:
    """(H, W) uint8 mask, 255 where any channel of ``diff`` exceeds ``threshold``."""
    t = int(np.clip(np.floor(threshold), 0, 254))
    if diff.ndim == 2:
        return cv2.threshold(diff, t, 255, cv2.THRESH_BINARY)[1]
    return cv2.bitwise_not(cv2.inRange(diff, (0,) * diff.shape[2], (t,) * diff.shape[2]))


def _kernel(px: int) -> np.ndarray | None:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (px, px)) if px > 1 else None


def clean_mask(raw: np.ndarray, config: SilhouetteConfig) -> tuple[np.ndarray, list, tuple | None, int]:
    """Morphology, then keep the largest blob(s) with their large holes; (mask, contours, bbox, area)."""
    h, w = raw.shape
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
    keep = [i for i in outer if areas[i] >= max(config.blob_ratio * best, config.min_area * h * w)]
    if not keep:
        return out, [], None, 0
    keep_set = set(keep)
    holes = [i for i in range(len(contours)) if hierarchy[i, 3] in keep_set and areas[i] >= config.min_hole * h * w]
    cv2.drawContours(out, [contours[i] for i in keep], -1, 255, thickness=cv2.FILLED)
    if holes:
        cv2.drawContours(out, [contours[i] for i in holes], -1, 0, thickness=cv2.FILLED)
    pts = np.concatenate([contours[i].reshape(-1, 2) for i in keep])
    x0, y0 = pts.min(axis=0)
    x1, y1 = pts.max(axis=0) + 1
    area = int(cv2.countNonZero(out))
    return out, [contours[i].reshape(-1, 2) for i in keep + holes], (int(x0), int(y0), int(x1), int(y1)), area


def outline(mask: np.ndarray) -> tuple[list, tuple | None, int]:
    """(contours, bbox, area) of a cleaned mask: its outer boundaries and holes as (n, 2) int32 arrays."""
    contours, _ = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return [], None, 0
    x, y, w, h = cv2.boundingRect(np.concatenate(contours))
    return [c.reshape(-1, 2) for c in contours], (int(x), int(y), int(x + w), int(y + h)), int(cv2.countNonZero(mask))


def segment(image: np.ndarray, background: np.ndarray, config: SilhouetteConfig = SilhouetteConfig()) -> Silhouette:
    """Silhouette of the person in ``image`` (H, W, 3) against ``background`` (H, W, 3), both uint8."""
    diff = colour_difference(image, background)
    thr = auto_threshold(diff, config)
    mask, contours, bbox, area = clean_mask(foreground(diff, thr), config)
    if config.edge_fraction and bbox is not None:
        mask = sharpen_edges(diff, mask, bbox, config.edge_fraction)
        contours, bbox, area = outline(mask)
    if config.refine and bbox is not None:
        mask = refine_levelset(diff, mask, bbox, thr, config.levelset_iterations)
        mask, contours, bbox, area = clean_mask(mask, dataclasses.replace(config, open_px=0, close_px=0))
    return Silhouette(mask, contours, bbox, area, thr)


def sharpen_edges(diff: np.ndarray, mask: np.ndarray, bbox, fraction: float, margin: int = 4) -> np.ndarray:
    """``mask`` without the boundary pixels whose max-channel difference is below ``fraction`` of the
    largest difference of the interior pixels around them (5x5), inside ``bbox`` grown by ``margin``."""
    h, w = mask.shape
    x0, y0, x1, y1 = bbox
    x0, y0, x1, y1 = max(0, x0 - margin), max(0, y0 - margin), min(w, x1 + margin), min(h, y1 + margin)
    m = mask[y0:y1, x0:x1]
    d = diff[y0:y1, x0:x1]
    if d.ndim == 3:
        d = cv2.max(cv2.max(d[:, :, 0], d[:, :, 1]), d[:, :, 2])
    inner = cv2.erode(m, _SQUARE3)
    band = cv2.subtract(m, inner)
    local = cv2.dilate(cv2.bitwise_and(d, inner), _SQUARE5)
    weak = (band > 0) & (d.astype(np.float32) < fraction * local.astype(np.float32))
    out = mask.copy()
    out[y0:y1, x0:x1][weak] = 0
    return out


_SQUARE3 = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))
_SQUARE5 = cv2.getStructuringElement(cv2.MORPH_RECT, (5, 5))


def refine_levelset(diff: np.ndarray, mask: np.ndarray, bbox, threshold: float, iterations: int, margin: int = 8) -> np.ndarray:
    """Level-set refinement of ``mask`` (morphological Chan-Vese on the difference image, inside the
    person's box plus ``margin``); returns a new (H, W) uint8 mask."""
    from skimage.segmentation import morphological_chan_vese

    h, w = mask.shape
    x0, y0, x1, y1 = bbox
    x0, y0 = max(0, x0 - margin), max(0, y0 - margin)
    x1, y1 = min(w, x1 + margin), min(h, y1 + margin)
    d = diff[y0:y1, x0:x1]
    d = d.max(axis=2) if d.ndim == 3 else d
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
