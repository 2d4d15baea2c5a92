"""One frame's observation: per camera the silhouette (background subtraction), its sampled contour and its
signed distance field, with the time each stage took."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from .cameras import Camera
from .config import TrackConfig
from .distance import distance_field
from .fit import View
from .rig import Rig
from .silhouette import Silhouette, segment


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
        t0 = clocks()
        sil = segment(img, rig.backgrounds[cam.name], scfg, (rois or {}).get(cam.name))
        t1 = clocks()
        fld = distance_field(sil.mask, sil.bbox, config.distance, config.margin_px) if not sil.empty else None
        t2 = clocks()
        t_sil += t1 - t0
        t_dist += t2 - t1
        if sil.empty:
            flags.append(f"{cam.name}: no person in view (empty silhouette)")
        elif sil.touches_border():
            flags.append(f"{cam.name}: the person is partly out of view")
        views.append(View(cam, fld, contour_samples(sil, cam) if not sil.empty else None))
        sils.append(sil)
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
