"""Cameras whose silhouette lacks the legs in a frame: shoes over a floor of their hue taken for shadow,
trousers of the floor's hue. Their leg contours below where that silhouette ends would shorten the shape
(the fit pulls the feet up to it), so they are left out of that frame's fit (``Fitter.fit(legs_unseen=)``)."""

from __future__ import annotations

import numpy as np

from .cameras import Camera
from .fit import Fitter

# a camera lacks the legs when the body drawn at the frame's expected pose reaches more than this fraction
# of its drawn height below the silhouette's lowest pixel, while another camera's silhouette ends no more
# than AGREE_FRACTION above the body's lowest point (so the body is not simply too long), or below it (a
# body drawn too short: that camera shows the legs all the more)
GAP_FRACTION = 0.02
AGREE_FRACTION = 0.01


def legs_unseen(fitter: Fitter, params: np.ndarray, cams: list[Camera], sils: list) -> dict[int, float]:
    """The cameras whose silhouette ends above the feet of the body at ``params`` (P,) (the fitter's proxy
    mesh; the frame's prediction or the start's pose) while another camera's reaches them (or lower):
    camera index -> the image row (px) below which that camera does not show the legs (its silhouette's
    lowest row, less ``AGREE_FRACTION`` of the body's drawn height)."""
    model = fitter.model
    v = model.skin(model.kinematics(params), fitter.proxy).vertices
    gaps, cutoffs = {}, {}
    for i, (c, s) in enumerate(zip(cams, sils)):
        if s is None or s.empty:
            continue
        uv, front = c.project(v)
        if not front.all():
            continue
        top, bottom = float(uv[:, 1].min()), float(uv[:, 1].max())
        height = max(bottom - top, 1.0)
        gaps[i] = (bottom - (s.bbox[3] - 1)) / height
        cutoffs[i] = s.bbox[3] - 1 - AGREE_FRACTION * height
    if len(gaps) < 2 or min(gaps.values()) > AGREE_FRACTION:
        return {}
    return {i: cutoffs[i] for i, g in gaps.items() if g > GAP_FRACTION}
