"""Body measurements: one definition of each, used everywhere statbody measures a body.

``measurements.csv`` of ``statbody fit``, the build report (``shapemodel.evaluation.measurement_ranges``),
the Blender add-on's live panel (this module is bundled with it: numpy only), the viewer (``statbody view``:
``statbody/viewer/viewer.js`` implements the same definitions with the parameters of :data:`PARAMETERS`,
tested to agree) and ``scripts/bench_fit.py`` all call :func:`measurements`. Each definition is written out
in ``docs/measurements.md`` (with a figure, ``scripts/measurement_figure.py``).

Input: a closed mesh (vertices (k, 3), metres, +Z up; any heading and placement) and its landmarks by
name. The body is first turned about +Z so that its left (the sum of the left-minus-right acromion, ASIS
and trochanterion vectors) is +X, facing -Y (:func:`heading_transform`); the floor is its lowest vertex.
Girths are convex ("tape measure") perimeters of a plane section of the mesh: the loop that a hint point
selects (``sections.MeshSections.loop``: the largest loop containing the hint, else the nearest).

Measurement groups and the ISO 20685-1 maximum allowable errors of each (``ISO_20685_MAX_ERROR_MM``):
heights and breadths 4 mm, segment lengths 5 mm, girths 9 mm.
"""

from __future__ import annotations

import numpy as np

from .sections import DenseSurface, MeshSections, hull_perimeter, plane_basis, segment_distance, unit

# name -> (group, definition); metres except volume (litres). The order is the column order of measurements.csv.
DEFINITIONS: dict[str, tuple[str, str]] = {
    "stature": ("height", "highest minus lowest vertex"),
    "crotch_height": ("height", "lowest point of the body's underside straight above the point midway between the "
                                "trochanteria (a vertical ray from below), above the floor"),
    "trochanterion_height": ("height", "greater trochanter above the floor, mean of both sides"),
    "biacromial_breadth": ("breadth", "distance between the acromia"),
    "arm_length": ("length", "acromion-radiale-stylion, mean of both sides"),
    "neck_girth": ("girth", "convex girth of the neck section perpendicular to the line from the midpoint of "
                            "cervicale and suprasternale to the vertex, 25 % of the way up that line"),
    "chest_girth": ("girth", "convex girth of the horizontal torso section 60 % of the way from omphalion to "
                             "suprasternale height"),
    "waist_girth": ("girth", "convex girth of the horizontal torso section at the omphalion"),
    "hip_girth": ("girth", "convex girth of the horizontal section midway between ASIS and trochanterion heights"),
    "thigh_girth": ("girth", "convex girth of the horizontal section of one thigh 3 cm below the crotch point, the "
                             "thigh's half of the section (touching thighs are split at the crotch), mean of both sides"),
    "upper_arm_girth": ("girth", "convex girth of the upper-arm section perpendicular to acromion -> radiale through "
                                 "their midpoint, mean of both sides"),
    "volume": ("volume", "enclosed volume"),
}
MEASUREMENTS = {name: f"{text}, {'litres' if group == 'volume' else 'm'}" for name, (group, text) in DEFINITIONS.items()}
GROUPS = {name: group for name, (group, _) in DEFINITIONS.items()}
ISO_20685_MAX_ERROR_MM = {"height": 4.0, "breadth": 4.0, "length": 5.0, "girth": 9.0}
# the numbers in the definitions (the viewer reads them from here)
PARAMETERS = {
    "chest_fraction": 0.6,  # of the way from omphalion to suprasternale height
    "torso_hint_back_m": 0.08,  # the waist/hip hint lies this far behind the ASIS midpoint (inside the torso)
    "neck_fraction": 0.25,  # of the way from the neck base midpoint to the vertex
    "thigh_below_crotch_m": 0.03,
}
# measuring on a dense scan (measurements(..., surface=)): a girth takes the scan's section points within
# tolerance_m of the closed mesh's loop, and the loop's own points where no scan point lies within gap_m (a
# hole in the scan); the crotch is the scan's where its hit lies within crotch_m of the closed mesh's
SURFACE = {"tolerance_m": 0.006, "gap_m": 0.01, "crotch_m": 0.02}
REQUIRED_LANDMARKS = ("cervicale", "suprasternale", "omphalion", "acromion_l", "acromion_r", "radiale_l",
                      "radiale_r", "stylion_l", "stylion_r", "asis_l", "asis_r", "trochanterion_l", "trochanterion_r",
                      "vertex")


def crotch_point(vertices: np.ndarray, faces: np.ndarray, xy: np.ndarray) -> np.ndarray | None:
    """(3,) the lowest downward-facing surface point straight above ``xy`` (2,), or None."""
    tri = vertices[faces]  # (m, 3, 3)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    normal_z = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])  # 2x area, signed
    down = normal_z < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        w1 = ((xy[0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (xy[1] - a[:, 1]) * (c[:, 0] - a[:, 0])) / normal_z
        w2 = ((b[:, 0] - a[:, 0]) * (xy[1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (xy[0] - a[:, 0])) / normal_z
        inside = down & (w1 >= 0) & (w2 >= 0) & (w1 + w2 <= 1)
    if not inside.any():
        return None
    z = a[inside, 2] + w1[inside] * (b[inside, 2] - a[inside, 2]) + w2[inside] * (c[inside, 2] - a[inside, 2])
    return np.array([xy[0], xy[1], float(z.min())])


def heading_transform(landmarks: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Rotation about +Z (3, 3) and translation (3,) putting a body (canonical metres, +Z up) so that its
    left (the sum of the left-minus-right landmark pairs acromion, ASIS, trochanterion) is +X, the ASIS
    midpoint at x = y = 0 (z untouched): apply as ``x @ R.T + t``."""
    left = sum(landmarks[f"{n}_l"] - landmarks[f"{n}_r"] for n in ("acromion", "asis", "trochanterion"))
    a = np.arctan2(left[1], left[0])
    c, s = np.cos(-a), np.sin(-a)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    mid = rot @ ((landmarks["asis_l"] + landmarks["asis_r"]) / 2.0)
    return rot, np.array([-mid[0], -mid[1], 0.0])


def _girth(sections: MeshSections, v: np.ndarray, origin: np.ndarray, normal: np.ndarray, hint: np.ndarray,
           keep_x: tuple[float, float] | None = None, surface: _Surface | None = None) -> float:
    """Convex girth (m) of the section loop ``hint`` selects; ``keep_x`` (sign, x0): only its points with
    ``sign * (x - x0) >= 0`` (one thigh of two that touch). With ``surface`` (a dense scan of the same body)
    the loop's points are replaced by the scan's section points within ``SURFACE["tolerance_m"]`` of the
    loop, except where the scan has none within ``SURFACE["gap_m"]`` (its holes)."""
    normal = unit(np.asarray(normal, np.float64))
    try:
        loop = sections.loop(v, origin, normal, hint)
    except ValueError:
        return float("nan")
    e1, e2 = plane_basis(normal)
    pts = loop.points_2d
    if surface is not None:
        cut = surface.points(origin, normal) - origin
        cut = np.stack([cut @ e1, cut @ e2], axis=1)
        tol = SURFACE["tolerance_m"]
        cut = cut[((cut >= pts.min(axis=0) - tol) & (cut <= pts.max(axis=0) + tol)).all(axis=1)]  # the loop's box
        near = cut[segment_distance(cut, loop.points_2d, loop.ends_2d) < tol]
        if len(near):
            gap = np.sqrt(((pts[:, None, :] - near[None]) ** 2).sum(axis=2)).min(axis=1) > SURFACE["gap_m"]
            pts = np.vstack([near, pts[gap]])
    if keep_x is not None:
        x = origin[0] + pts[:, 0] * e1[0] + pts[:, 1] * e2[0]
        pts = pts[keep_x[0] * (x - keep_x[1]) >= 0]
    return hull_perimeter(pts)


class _Surface:
    """A dense surface (``DenseSurface``, in the measured mesh's input frame) seen in the measurement frame
    ``x @ rot.T + shift`` (a turn about +Z and a horizontal shift): planes and vertical rays are turned back
    into its frame, what they find forward."""

    def __init__(self, surface: DenseSurface, rot: np.ndarray, shift: np.ndarray):
        self.surface, self.rot, self.shift = surface, rot, shift

    def points(self, origin: np.ndarray, normal: np.ndarray) -> np.ndarray:
        return self.surface.points((origin - self.shift) @ self.rot, normal @ self.rot) @ self.rot.T + self.shift

    def crotch(self, xy: np.ndarray) -> np.ndarray | None:
        back = (np.append(xy, 0.0) - self.shift) @ self.rot
        hit = crotch_point(self.surface.vertices, self.surface.faces_over(back[:2]), back[:2])
        return None if hit is None else np.array([xy[0], xy[1], hit[2]])


def measurements(vertices: np.ndarray, landmarks: dict[str, np.ndarray], sections: MeshSections,
                 surface: DenseSurface | None = None) -> dict[str, float]:
    """Every measurement of :data:`DEFINITIONS` of one closed mesh (k, 3) (metres, +Z up, any heading) with
    its landmarks {name: (3,)}; metres, volume in litres; NaN where a section misses the body.

    ``surface``: the dense scan the closed mesh was fitted to (same frame), where the girths and the crotch
    point are taken (``_girth``; the closed mesh selects the loop and bridges the scan's holes; the crotch is
    the closed mesh's where the scan's ray misses or hits more than ``SURFACE["crotch_m"]`` away from it);
    the landmarks, the floor, stature and volume stay the closed mesh's. None measures the mesh alone."""
    rot, shift = heading_transform(landmarks)
    dense = _Surface(surface, rot, shift) if surface is not None else None
    v = np.asarray(vertices, np.float64) @ rot.T + shift
    L = {n: np.asarray(p, np.float64) @ rot.T + shift for n, p in landmarks.items()}
    P = PARAMETERS
    up = np.array([0.0, 0.0, 1.0])
    floor = float(v[:, 2].min())
    mid_asis = (L["asis_l"] + L["asis_r"]) / 2.0
    back = mid_asis + np.array([0.0, P["torso_hint_back_m"], 0.0])

    def torso(z: float, hint: np.ndarray) -> float:
        return _girth(sections, v, np.array([0.0, 0.0, z]), up, np.array([hint[0], hint[1], z]), surface=dense)

    z_omph, z_sup = L["omphalion"][2], L["suprasternale"][2]
    troch_z = np.mean([L[f"trochanterion_{s}"][2] for s in "lr"])
    neck_base = (L["cervicale"] + L["suprasternale"]) / 2.0
    neck_axis = L["vertex"] - neck_base
    neck_origin = neck_base + P["neck_fraction"] * neck_axis
    below = (L["trochanterion_l"][:2] + L["trochanterion_r"][:2]) / 2.0
    crotch = crotch_point(v, sections.faces, below)
    if dense is not None and crotch is not None:  # the scan's crotch, unless a hole there lets the ray through
        on_scan = dense.crotch(below)
        if on_scan is not None and abs(on_scan[2] - crotch[2]) < SURFACE["crotch_m"]:
            crotch = on_scan
    thighs, arms = [], []
    for side, sign in (("l", 1.0), ("r", -1.0)):
        mid = (L[f"acromion_{side}"] + L[f"radiale_{side}"]) / 2.0
        arms.append(_girth(sections, v, mid, L[f"radiale_{side}"] - L[f"acromion_{side}"], mid, surface=dense))
        if crotch is not None:
            z = crotch[2] - P["thigh_below_crotch_m"]
            hint = np.append((crotch[:2] + L[f"trochanterion_{side}"][:2]) / 2.0, z)
            thighs.append(_girth(sections, v, np.array([0.0, 0.0, z]), up, hint, (sign, crotch[0]), dense))
    tri = v[sections.faces]
    volume = float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)
    return {
        "stature": float(v[:, 2].max() - floor),
        "crotch_height": float(crotch[2] - floor) if crotch is not None else float("nan"),
        "trochanterion_height": float(troch_z - floor),
        "biacromial_breadth": float(np.linalg.norm(L["acromion_l"] - L["acromion_r"])),
        "arm_length": float(np.mean([np.linalg.norm(L[f"acromion_{s}"] - L[f"radiale_{s}"])
                                     + np.linalg.norm(L[f"radiale_{s}"] - L[f"stylion_{s}"]) for s in "lr"])),
        "neck_girth": _girth(sections, v, neck_origin, neck_axis, neck_origin, surface=dense),
        "chest_girth": torso(z_omph + P["chest_fraction"] * (z_sup - z_omph), neck_base[:2]),
        "waist_girth": torso(z_omph, back),
        "hip_girth": torso((mid_asis[2] + troch_z) / 2.0, back),
        "thigh_girth": float(np.mean(thighs)) if thighs else float("nan"),
        "upper_arm_girth": float(np.mean(arms)),
        "volume": volume * 1000.0,
    }


def measurements_mm(values: dict[str, float]) -> dict[str, float]:
    """The same values as table columns: ``<name>_mm`` (lengths in mm) and ``volume_l``."""
    return {(f"{n}_l" if GROUPS[n] == "volume" else f"{n}_mm"): (v if GROUPS[n] == "volume" else 1000.0 * v)
            for n, v in values.items()}
