"""Landmarks derived from the surface itself (no annotation): the crotch point.

The crotch (ISO 7250 "crotch height") is the saddle of the body surface between the legs: highest point
of the gap between the thighs from the front, lowest point of the trunk's underside from the side. Found
on any standing body with the legs apart, it pins the hip and inner-thigh region that the annotated
landmarks leave free.

:func:`find_crotch` casts a grid of vertical rays upwards from between the shins, keeps hits on
downward-facing surface (a ray through a hole in the scan reaches inside the body and is dropped),
fits a quadric height field ``z(x, y)`` to them and takes the surface point at its saddle; the search is
re-centred on the estimate once. No saddle (legs together, a hole over the crotch) -> ``None``. Canonical frame
(metres, +Z up).
"""

from __future__ import annotations

import numpy as np

from .geometry import SurfaceQuery
from .landmarks import LandmarkScheme


def _saddle(query: SurfaceQuery, centre: np.ndarray, start_z: float, top_z: float, half: float, n: int
            ) -> tuple[np.ndarray | None, str]:
    g = np.linspace(-half, half, n)
    gx, gy = (a.ravel() for a in np.meshgrid(g, g))
    origins = np.column_stack([centre[0] + gx, centre[1] + gy, np.full(gx.size, start_z)])
    up = np.tile([0.0, 0.0, 1.0], (len(origins), 1))
    hits = query.cast(origins, up)
    ok = hits.hit & (hits.normals[:, 2] < -0.3) & (hits.points[:, 2] < top_z)
    if ok.sum() < 12:
        return None, f"only {int(ok.sum())} rays between the legs met downward-facing surface"
    x, y, z = gx[ok], gy[ok], hits.points[ok, 2]
    design = np.column_stack([np.ones_like(x), x, y, x * x, x * y, y * y])
    coef, *_ = np.linalg.lstsq(design, z, rcond=None)
    _, b, c, d, e, f = coef
    hessian = np.array([[2 * d, e], [e, 2 * f]])
    if np.linalg.det(hessian) >= 0:
        return None, "the surface between the legs is not saddle-shaped"
    sx, sy = np.linalg.solve(hessian, [-b, -c])
    if max(abs(sx), abs(sy)) > half:
        return None, "the saddle lies outside the searched region"
    hit = query.cast(np.array([[centre[0] + sx, centre[1] + sy, start_z]]), up[:1])
    if not hit.hit[0] or hit.normals[0, 2] >= -0.3 or hit.points[0, 2] >= top_z:
        return None, "no downward-facing surface at the saddle (a hole there?)"
    return hit.points[0], ""  # the surface itself at the saddle (the quadric only locates it)


def find_crotch(query: SurfaceQuery, landmarks: np.ndarray, scheme: LandmarkScheme) -> tuple[np.ndarray | None, str]:
    """Crotch point (3,) of a body (canonical frame) and '' -- or None and why it was not found.

    ``landmarks`` (L, 3) in ``scheme`` order supply the feet (search start) and the stature.
    """
    feet = landmarks[[scheme.index(n) for n in (*scheme.heels, *scheme.toes)]]
    base = feet.mean(axis=0)
    height = landmarks[scheme.index(scheme.head_top), 2] - base[2]
    start_z, top_z = base[2] + 0.15 * height, base[2] + 0.65 * height
    first, why = _saddle(query, base, start_z, top_z, half=0.05 * height, n=17)
    if first is None:
        return None, why
    return _saddle(query, first, start_z, top_z, half=0.03 * height, n=13)
