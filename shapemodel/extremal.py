"""Landmarks defined as extreme points of the body surface, found on the scan near a predicted position.

A hand tip (dactylion, ISO 7250-1: the tip of the middle finger, the hand's farthest point from the wrist)
and a toe tip (acropodion: the foot's farthest point forward) are where the surface ends along a limb's
axis. A model fit puts them on the right finger or toe only as well as it fits the fingers; the scan says
exactly where the hand ends. For each such landmark (:data:`RULES`), among the scan points within
``radius`` of the predicted landmark whose body region (as the caller labels them: the region of their
nearest registration vertex) is the landmark's, the one farthest along the axis is taken (``softness``: a soft
maximum of them, which moves continuously with the axis):

- ``hand_tip_<s>``: the axis is the hand, ``stylion_<s>`` -> the predicted tip (the forearm's axis,
  radiale -> stylion, misses a hand bent at the wrist: on the asset's own coarse hands, whose tip is not
  their farthest point along the forearm, it lands 35 mm from it);
- ``toe_tip_<s>``: the axis is the foot, ``heel_<s>`` -> the predicted tip, horizontal.

Other landmarks are not extreme points of the surface in a fixed direction: on the dev set's truth the
farthest vertex in any direction between outwards and up, within 40 mm of the *true* acromion, trochanterion,
tibiale laterale or lateral malleolus, lies a median 25-33 mm from it (``scripts/extreme_landmarks.py``).
They stay where the fit puts them.

API::

    moved, shift = extremal_landmarks(names, landmarks, scan_vertices, scan_tree, region_of, radius=0.05)
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

# landmark -> (axis from, axis to, horizontal axis, body region), sides l/r in {s}
RULES = {
    "hand_tip_{s}": ("stylion_{s}", "hand_tip_{s}", False, "{side} arm"),
    "toe_tip_{s}": ("heel_{s}", "toe_tip_{s}", True, "{side} leg"),
}
SIDES = {"l": "left", "r": "right"}


def extremal_landmarks(names: list[str], landmarks: np.ndarray, scan_vertices: np.ndarray, scan_tree: cKDTree,
                       region_of: Callable[[np.ndarray], np.ndarray], radius: float, softness: float = 0.0
                       ) -> tuple[np.ndarray, dict[str, float]]:
    """The landmarks (L, 3) (canonical metres, +Z up) with those of :data:`RULES` moved to the scan's extreme
    point near them; ``region_of(points (p, 3)) -> (p,)`` region names (``scanfit.REGIONS``). ``softness``
    (m, 0 = the single farthest vertex): a soft maximum instead, the scan points weighted by
    ``exp((projection - max) / softness)``, their weighted mean moved along the axis to the farthest
    projection -- a continuous function of the axis, so a slightly different fit does not jump the tip to
    another vertex of a flat fingertip. Returns the new landmarks and {name: shift (m)} of the ones the rules apply to (a
    landmark whose axis landmarks are missing, or with no scan point of its region within ``radius``,
    stays: shift 0)."""
    out = np.array(landmarks, np.float64, copy=True)
    index = {n: i for i, n in enumerate(names)}
    shifts: dict[str, float] = {}
    for pattern, (start, end, horizontal, region) in RULES.items():
        for s, side in SIDES.items():
            name, a, b = pattern.format(s=s), start.format(s=s), end.format(s=s)
            if not {name, a, b} <= index.keys():
                continue
            axis = landmarks[index[b]] - landmarks[index[a]]
            if horizontal:
                axis = axis * np.array([1.0, 1.0, 0.0])
            length = np.linalg.norm(axis)
            near = np.asarray(scan_tree.query_ball_point(landmarks[index[name]], radius), np.int64)
            shifts[name] = 0.0
            if length == 0 or near.size == 0:
                continue
            pts = scan_vertices[near]
            pts = pts[region_of(pts) == region.format(side=side)]
            if len(pts):
                along = pts @ (axis / length)
                if softness > 0:
                    w = np.exp((along - along.max()) / softness)
                    centre = (w @ pts) / w.sum()
                    out[index[name]] = centre + (along.max() - centre @ (axis / length)) * (axis / length)
                else:
                    out[index[name]] = pts[np.argmax(along)]
                shifts[name] = float(np.linalg.norm(out[index[name]] - landmarks[index[name]]))
    return out, shifts
