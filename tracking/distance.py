"""Signed 2D distance fields to a silhouette's contour, and their bilinear sampling with gradients.

Values are pixels, negative inside the silhouette and positive outside; the zero level lies half-way
between the last person pixel and the first background pixel. Three methods:

- ``edt``: exact Euclidean distance transform (OpenCV ``distanceTransform``, ``DIST_MASK_PRECISE``) to
  the silhouette's boundary pixels, signed by the mask (one transform per camera);
- ``chamfer``: the same with OpenCV's 5x5 chamfer approximation of the Euclidean distance
  (``DIST_MASK_5``), ~3x faster; it departs from the exact distance by under 0.1 px within 5 px of the
  contour, where the fit's points end up, and by ~2 % of the distance farther out;
- ``fmm``: the Fast Marching Method (scikit-fmm), Tarumi et al.'s choice, with sub-pixel interpolation of the
  zero level; optionally limited to a narrow band.

The field is computed inside the person's box plus ``margin`` pixels (a crop); beyond the crop a sample
is clamped to it and the remaining Euclidean offset added, which is exact for distances growing away
from the person and keeps the cost proportional to the person's size, not the image's.
A silhouette reaching the image border gets no contour along that border (the body continues outside).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .kernels import bilinear

METHODS = ("edt", "chamfer", "fmm")
_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


@dataclass
class DistanceField:
    """A signed distance field (h, w) float32 in pixels covering image pixels [x0, x0 + w) x [y0, y0 + h)."""

    values: np.ndarray
    x0: int = 0
    y0: int = 0

    def __post_init__(self):
        if self.values.ndim != 2 or min(self.values.shape) < 2:
            raise ValueError(f"a distance field needs at least 2 x 2 pixels, got shape {self.values.shape}")

    def sample(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bilinear distance (N,) and its gradient (N, 2) (d/du, d/dv) at image points ``uv`` (N, 2)."""
        h, w = self.values.shape
        one = np.zeros(1, np.intp)
        return bilinear(np.ascontiguousarray(self.values, dtype=np.float32).reshape(-1), one, one + w, one + h, np.array([self.x0], float), np.array([self.y0], float),
                        np.zeros(len(uv), np.intp), np.ascontiguousarray(uv, dtype=np.float64))


class FieldStack:
    """Several cameras' distance fields in one flat buffer, sampled for many (point, camera) rows at once.

    ``fields`` (C,) DistanceField or None (a camera without a silhouette; its rows must not be sampled).
    """

    def __init__(self, fields: list[DistanceField | None]):
        vals, meta, start = [], [], 0
        for f in fields:
            if f is None:  # a 2 x 2 stand-in keeps every offset valid
                meta.append((start, 2, 2, 0, 0))
                vals.append(np.zeros(4, np.float32))
                start += 4
                continue
            h, w = f.values.shape
            meta.append((start, w, h, f.x0, f.y0))
            vals.append(f.values.reshape(-1))
            start += w * h
        self.flat = np.ascontiguousarray(np.concatenate(vals) if vals else np.zeros(4, np.float32), dtype=np.float32)
        m = np.array(meta, dtype=np.float64).reshape(-1, 5)
        self.start, self.w, self.h = (m[:, i].astype(np.intp) for i in range(3))
        self.x0, self.y0 = m[:, 3].copy(), m[:, 4].copy()

    def sample(self, uv: np.ndarray, cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bilinear distance (N,) and gradient (N, 2) at points ``uv`` (N, 2) of cameras ``cam`` (N,)."""
        return bilinear(self.flat, self.start, self.w, self.h, self.x0, self.y0, np.ascontiguousarray(cam, dtype=np.intp),
                        np.ascontiguousarray(uv, dtype=np.float64))


def crop_box(bbox, shape, margin: int) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) of ``bbox`` grown by ``margin`` and clipped to an image of ``shape`` (H, W)."""
    h, w = shape[:2]
    x0, y0, x1, y1 = bbox
    return max(0, x0 - margin), max(0, y0 - margin), min(w, x1 + margin), min(h, y1 + margin)


def signed_edt(mask: np.ndarray, exact: bool = True) -> np.ndarray:
    """Signed Euclidean distance (H, W) float32 to the boundary of ``mask`` (uint8, 255 = inside): exact,
    or (``exact=False``) by the 5x5 chamfer approximation."""
    inner = cv2.erode(mask, _CROSS, borderType=cv2.BORDER_REPLICATE)
    seeds = cv2.bitwise_not(cv2.subtract(mask, inner))  # 0 on the boundary pixels, 255 elsewhere
    d = cv2.distanceTransform(seeds, cv2.DIST_L2, cv2.DIST_MASK_PRECISE if exact else cv2.DIST_MASK_5)
    out = d - 0.5
    np.subtract(-0.5, d, out=out, where=mask > 0)
    return out


def signed_fmm(mask: np.ndarray, narrow: float | None = None) -> np.ndarray:
    """Signed distance (H, W) float32 by the Fast Marching Method (scikit-fmm); ``narrow`` limits it to a
    band of that many pixels (values beyond are set to +-(narrow + 1))."""
    import skfmm

    phi = np.where(mask > 0, -0.5, 0.5)
    if not narrow:
        return np.asarray(skfmm.distance(phi, dx=1.0), dtype=np.float32)
    d = skfmm.distance(phi, dx=1.0, narrow=float(narrow))
    beyond = np.where(mask > 0, -(narrow + 1.0), narrow + 1.0)
    return np.where(np.ma.getmaskarray(d), beyond, np.ma.getdata(d)).astype(np.float32)


def distance_field(mask: np.ndarray, bbox, method: str = "edt", margin: int = 48, narrow: float | None = None) -> DistanceField | None:
    """Signed distance field of ``mask`` (H, W) uint8 around ``bbox`` (x0, y0, x1, y1); None when empty.

    ``method`` is ``edt``, ``chamfer`` or ``fmm``; ``margin`` pixels of background are kept around the
    person; ``narrow``: the FMM's band (pixels).
    """
    if method not in METHODS:
        raise ValueError(f"unknown distance method {method!r}; expected one of {', '.join(METHODS)}")
    if bbox is None:
        return None
    x0, y0, x1, y1 = crop_box(bbox, mask.shape, margin)
    crop = mask[y0:y1, x0:x1]
    values = signed_fmm(crop, narrow) if method == "fmm" else signed_edt(crop, exact=method == "edt")
    return DistanceField(values, x0, y0)
