"""Geometric test of shadow-like pixels: the person's shadow lies on the floor of the capture area, and a
cast shadow darkens a place on the floor, so every camera that sees that place sees it darker. A pixel
that the brightness/chromaticity test calls shadow (``silhouette.background_difference``) is the person
after all (``FloorCheck.not_floor_shadow``) when its ray does not meet the floor inside the capture area
(the disc about the cameras' common target out to the farthest camera: a dark shirt in front of a wall
of its hue), or when another camera sees its floor point as the plain background (dark trousers over a
floor of the same colour; the photometric test alone cannot tell either from a shadow). A real floor
shadow passes: the other cameras see its floor points darkened, or hidden behind the person. Shadows
on walls or a backdrop are not modelled (``SilhouetteConfig.floor_check=False`` leaves them to the
photometric test alone).

The floor is the plane through the world origin perpendicular to the cameras' up (``estimate_up``):
the convention of calibrating with a board on the floor (EasyMocap; ``../shared/sequences`` and
``statbody synth sequence``: Z = 0). The check is used only when every camera is at least 0.5 m above
that plane; with another convention (a floor elsewhere) the points compared are unrelated, the check
then finds background for most shadow pixels and the shadow test is in effect switched off, the
behaviour without it. Floor points of each camera's pixels are computed once (lazily), per frame only
the shadow-like pixels are projected into the other cameras.
"""

from __future__ import annotations

import numpy as np

from . import kernels
from .cameras import Camera, CameraStack, estimate_up

MIN_HEIGHT_M = 0.5


def floor_usable(cameras: list[Camera], up: np.ndarray) -> bool:
    """Whether the floor convention (the plane through the origin perpendicular to ``up`` (3,)) can hold for
    these cameras: every one at least ``MIN_HEIGHT_M`` above it."""
    return min(float(c.centre @ up) for c in cameras) >= MIN_HEIGHT_M


class FloorCheck:
    """Floor points of the cameras' pixels and the cross-view background test (module doc)."""

    def __init__(self, cameras: list[Camera], max_range_m: float = 25.0):
        self.cameras = list(cameras)
        self.up = estimate_up(self.cameras)
        self.usable = floor_usable(self.cameras, self.up)
        self.stack = CameraStack(self.cameras)
        self.max_range = max_range_m
        self._floor: dict[int, np.ndarray] = {}
        # the capture area: the point nearest to every optical axis, on the floor, out to the farthest camera
        A, b = np.zeros((3, 3)), np.zeros(3)
        for c in self.cameras:
            P = np.eye(3) - np.outer(c.R[2], c.R[2])
            A += P
            b += P @ c.centre
        target = np.linalg.lstsq(A, b, rcond=None)[0]
        self.centre = target - (target @ self.up) * self.up
        flat = [c.centre - (c.centre @ self.up) * self.up for c in self.cameras]
        self.radius = max(float(np.linalg.norm(f - self.centre)) for f in flat)

    def floor_points(self, k: int) -> np.ndarray:
        """(H * W, 3) float64 floor point of every pixel of camera ``k`` (row-major), NaN where its ray
        does not meet the floor in front of the camera within ``max_range_m``."""
        if k not in self._floor:
            c = self.cameras[k]
            uu, vv = np.meshgrid(np.arange(c.width, dtype=np.float64), np.arange(c.height, dtype=np.float64))
            d = c.pixel_rays(np.stack([uu.ravel(), vv.ravel()], axis=1))
            o = c.centre
            down = d @ self.up
            with np.errstate(divide="ignore", invalid="ignore"):
                t = -(o @ self.up) / down
            ok = (down < -1e-6) & (t > 0) & (t < self.max_range)
            pts = np.full(d.shape, np.nan)
            pts[ok] = o + t[ok, None] * d[ok]
            self._floor[k] = pts
        return self._floor[k]

    def not_floor_shadow(self, k: int, xy: np.ndarray, images: list, backgrounds: list, gains: list,
                         limits: list, radius: int = 2) -> np.ndarray:
        """(n,) bool: pixel ``xy`` (n, 2) int (x, y) of camera ``k`` cannot be a shadow on the floor of the
        capture area: its ray misses that floor, or another camera sees its floor point as plain
        background (that camera's pixel there and the four at +-``radius`` px differ from its gained
        background by less than ``limits[j]`` in every channel). ``images``, ``backgrounds`` (H, W, 3)
        uint8 per camera (None: no frame), ``gains`` (3,) per camera."""
        if not self.usable or len(xy) == 0:
            return np.zeros(len(xy), bool)
        c = self.cameras[k]
        P = self.floor_points(k)[xy[:, 1] * c.width + xy[:, 0]]
        valid = np.isfinite(P[:, 0])
        valid[valid] = np.linalg.norm(P[valid] - self.centre, axis=1) <= self.radius
        out = ~valid
        if not valid.any():
            return out
        P = np.where(valid[:, None], P, 0.0)
        others = [j for j in range(len(self.cameras)) if j != k and images[j] is not None and backgrounds[j] is not None]
        if not others:
            return out
        uv, front = self.stack.project_all(P, np.array(others))
        for row, j in enumerate(others):
            out |= kernels.background_at(images[j], backgrounds[j], np.asarray(gains[j], np.float64), uv[row],
                                         valid & front[row], float(limits[j]), radius)
        return out
