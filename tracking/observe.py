"""One frame's observation: per camera the silhouette (background subtraction, shadow-like pixels checked
against the other cameras on the floor), its sampled contour and its signed distance field, with the time
each stage took."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from .cameras import Camera
from .config import TrackConfig
from .contour import rasterise
from .distance import distance_field
from .fit import Fitter, View
from .rig import Rig
from .silhouette import Silhouette, SilhouetteConfig, frame_statistics, segment


def contour_samples(sil: Silhouette, cam: Camera, border: float = 2.0) -> np.ndarray:
    """(n, 2) float points of the silhouette's contours, without those on the image border."""
    if not sil.contours:
        return np.zeros((0, 2))
    q = np.concatenate(sil.contours).astype(np.float64)
    ok = (q[:, 0] > border) & (q[:, 1] > border) & (q[:, 0] < cam.width - 1 - border) & (q[:, 1] < cam.height - 1 - border)
    return q[ok]


class PredictedBody:
    """The body predicted for a frame as each camera sees it: the fitter's proxy mesh at ``params`` (P,)
    rasterised at half resolution, (H/2, W/2) bool per camera (None where a vertex is behind the camera),
    drawn the first time a camera asks (only frames with a small blob to decide do)."""

    def __init__(self, fitter: Fitter, params: np.ndarray, cams: list[Camera]):
        self.fitter, self.params, self.cams = fitter, params, cams
        self._vertices: np.ndarray | None = None
        self._masks: dict[int, np.ndarray | None] = {}

    def mask(self, k: int) -> np.ndarray | None:
        if k not in self._masks:
            model = self.fitter.model
            if self._vertices is None:
                self._vertices = model.skin(model.kinematics(self.params), self.fitter.proxy).vertices
            cam = self.cams[k]
            uv, front = cam.project(self._vertices)
            self._masks[k] = rasterise(uv, self.fitter.topo.faces, (cam.height // 2, cam.width // 2), scale=0.5) > 0 \
                if front.all() else None
        return self._masks[k]

    def covers(self, k: int, xy: np.ndarray) -> np.ndarray:
        """(n,) bool: full-resolution pixels ``xy`` (n, 2) int (x, y) of camera ``k`` inside its mask."""
        m = self.mask(k)
        if m is None:
            return np.zeros(len(xy), bool)
        return m[np.minimum(xy[:, 1] // 2, m.shape[0] - 1), np.minimum(xy[:, 0] // 2, m.shape[1] - 1)]


def silhouettes(images: dict, rig: Rig, config: SilhouetteConfig, rois: dict | None = None,
                expected: PredictedBody | None = None) -> list[Silhouette | None]:
    """One frame's silhouette per camera of ``rig`` (None where the camera has no frame or one of the
    wrong size): the gain and threshold of every camera first, then each camera's segmentation with the
    cross-view floor test of its shadow-like pixels (``rig.floor``) against the other cameras' frames
    and, with ``expected``, the body predicted for the frame deciding small blobs (``clean_mask``).

    ``rois``: camera name -> box (x0, y0, x1, y1) where the person is expected (``segment``'s ``roi``).
    """
    cams = rig.cameras
    frames = [images.get(c.name) if images.get(c.name) is not None and images[c.name].shape[:2] == (c.height, c.width)
              else None for c in cams]
    bgs = [rig.backgrounds[c.name] for c in cams]
    stats = [frame_statistics(img, bg, config) if img is not None else None for img, bg in zip(frames, bgs)]
    check = rig.floor if rig.floor is not None and config.shadow and config.floor_check else None
    gains = [s.gain if s is not None else None for s in stats]
    limits = [0.5 * s.threshold if s is not None else 0.0 for s in stats]
    out = []
    for k, (cam, img) in enumerate(zip(cams, frames)):
        if img is None:
            out.append(None)
            continue
        not_shadow = (lambda xy, k=k: check.not_floor_shadow(k, xy, frames, bgs, gains, limits)) if check is not None else None
        inside = (lambda xy, k=k: expected.covers(k, xy)) if expected is not None else None
        out.append(segment(img, bgs[k], config, (rois or {}).get(cam.name), stats[k], not_shadow, inside))
    return out


def observe(images: dict, rig: Rig, config: TrackConfig, timings: dict, rois: dict | None = None,
            expected: PredictedBody | None = None) -> tuple[list[View], list[Silhouette | None], list[str]]:
    """Silhouettes (``silhouettes``) and distance fields of one frame (per camera); flags for skipped cameras.

    ``rois``: camera name -> box (x0, y0, x1, y1) where the person is expected (``segment``'s ``roi``);
    ``expected``: the body predicted for the frame (``silhouettes``).
    """
    views, flags = [], []
    scfg = config.silhouette if config.contour == "silhouette" else dataclasses.replace(config.silhouette, refine=True)
    t0 = clocks()
    sils = silhouettes(images, rig, scfg, rois, expected)
    t_sil = clocks() - t0
    t_dist = np.zeros(2)  # wall, CPU seconds
    for cam, sil in zip(rig.cameras, sils):
        img = images.get(cam.name)
        if sil is None:
            if img is not None:
                flags.append(f"{cam.name}: image is {img.shape[1]}x{img.shape[0]}, calibration is {cam.width}x{cam.height}; camera skipped")
            views.append(View(cam, None))
            continue
        t1 = clocks()
        fld = distance_field(sil.mask, sil.bbox, config.distance, config.margin_px) if not sil.empty else None
        t_dist += clocks() - t1
        if sil.empty:
            flags.append(f"{cam.name}: no person in view (empty silhouette)")
        elif sil.touches_border():
            flags.append(f"{cam.name}: the person is partly out of view")
        views.append(View(cam, fld, contour_samples(sil, cam) if not sil.empty else None))
    record_time(timings, "silhouette", t_sil)
    record_time(timings, "distance", t_dist)
    return views, sils, flags


def clocks() -> np.ndarray:
    """(wall, CPU of this thread) seconds: on a shared machine the CPU time is the cost, the wall time
    includes waiting for a core."""
    return np.array([time.perf_counter(), time.thread_time()])


def record_time(timings: dict, stage: str, seconds: np.ndarray) -> None:
    """``timings[stage]`` and ``timings[stage + "_cpu"]``: the (wall, CPU) ``seconds`` (2,) in ms."""
    timings[stage] = 1e3 * float(seconds[0])
    timings[stage + "_cpu"] = 1e3 * float(seconds[1])
