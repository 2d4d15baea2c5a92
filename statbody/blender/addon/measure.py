"""Body measurements of a rest-posture body, numpy only (Blender bundles numpy but not scipy).

The definitions are those of ``shapemodel.evaluation.MEASUREMENTS`` (stature, breadths, lengths, convex
"tape measure" girths of horizontal torso sections, volume); ``tests/test_blender_addon.py`` checks that
these functions give the same numbers as ``shapemodel.evaluation.measurements`` on random bodies. The
section code follows ``shapemodel.joints.MeshSections`` for the one case measurements need (a horizontal
plane); the convex hull is Andrew's monotone chain instead of scipy's Qhull.
"""

from __future__ import annotations

import numpy as np

# name -> (label, unit); the order is the panel's
MEASUREMENTS = {
    "stature": ("Stature", "m"),
    "biacromial_breadth": ("Biacromial breadth", "m"),
    "arm_length": ("Arm length", "m"),
    "trochanterion_height": ("Trochanterion height", "m"),
    "chest_girth": ("Chest girth", "m"),
    "waist_girth": ("Waist girth", "m"),
    "hip_girth": ("Hip girth", "m"),
    "volume": ("Volume", "L"),
}
UP = np.array([0.0, 0.0, 1.0])
REQUIRED_LANDMARKS = (
    "acromion_l", "acromion_r", "radiale_l", "radiale_r", "stylion_l", "stylion_r", "trochanterion_l",
    "trochanterion_r", "asis_l", "asis_r", "omphalion", "suprasternale", "cervicale",
)


class Sections:
    """Horizontal cross-sections of meshes of one closed topology ``faces`` (m, 3)."""

    def __init__(self, faces: np.ndarray):
        self.faces = np.asarray(faces, np.int64)
        e = np.sort(self.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        self.edges, inverse = np.unique(e, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        self.face_edges = inverse.reshape(-1, 3)
        order = np.argsort(inverse, kind="stable")
        first = np.searchsorted(inverse[order], np.arange(len(self.edges)))
        count = np.bincount(inverse, minlength=len(self.edges))
        face_of = order // 3
        self.edge_faces = np.stack([face_of[first], np.where(count > 1, face_of[np.minimum(first + 1, len(order) - 1)], -1)], axis=1)

    def loop_points(self, vertices: np.ndarray, z: float, hint_xy: np.ndarray) -> np.ndarray:
        """In-plane points (s, 2) of the section loop at height ``z`` (m) that ``hint_xy`` selects: the largest
        loop containing the hint, else the loop passing closest to it. ValueError when the plane misses."""
        v = np.asarray(vertices, np.float64)
        origin = np.array([0.0, 0.0, z])
        d = v[:, 2] - z
        d[d == 0.0] = 1e-12
        pos = d > 0
        ev = self.edges
        crossed = pos[ev[:, 0]] != pos[ev[:, 1]]
        cut = np.flatnonzero(crossed)
        if cut.size == 0:
            raise ValueError(f"the plane at height {z:.3f} m misses the body surface")
        faces_hit = np.unique(self.edge_faces[cut])
        faces_hit = faces_hit[faces_hit >= 0]
        fe = self.face_edges[faces_hit]
        pair = fe[crossed[fe]].reshape(-1, 2)
        a, b = ev[cut, 0], ev[cut, 1]
        t = d[a] / (d[a] - d[b])
        points = v[a] + t[:, None] * (v[b] - v[a])
        local = np.searchsorted(cut, pair)
        p, q = points[local[:, 0]], points[local[:, 1]]
        tri = v[self.faces[faces_hit]]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        flip = np.einsum("sx,sx->s", q - p, np.cross(np.broadcast_to(UP, fn.shape), fn)) < 0
        p, q = np.where(flip[:, None], q, p), np.where(flip[:, None], p, q)
        src = np.where(flip, local[:, 1], local[:, 0])
        dst = np.where(flip, local[:, 0], local[:, 1])
        label = _cycle_labels(src, dst, len(cut))
        n_loops = int(label.max()) + 1
        e1 = np.cross(UP, [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(UP, e1)
        h = np.array([hint_xy[0], hint_xy[1], z]) - origin
        h2 = np.array([h @ e1, h @ e2])
        p2 = np.stack([(p - origin) @ e1, (p - origin) @ e2], axis=1)
        q2 = np.stack([(q - origin) @ e1, (q - origin) @ e2], axis=1)
        area = np.bincount(label, p2[:, 0] * q2[:, 1] - q2[:, 0] * p2[:, 1], n_loops) / 2.0
        straddle = (p2[:, 1] > h2[1]) != (q2[:, 1] > h2[1])
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = p2[:, 0] + (h2[1] - p2[:, 1]) * (q2[:, 0] - p2[:, 0]) / (q2[:, 1] - p2[:, 1])
        inside = (np.bincount(label, (straddle & (x_at > h2[0])).astype(float), n_loops) % 2) == 1
        dist = np.full(n_loops, np.inf)
        np.minimum.at(dist, label, np.linalg.norm((p2 + q2) / 2.0 - h2, axis=1))
        big = np.abs(area) > 1e-12
        if (inside & big).any():
            best = int(np.argmax(np.where(inside & big, np.abs(area), -1.0)))
        else:
            best = int(np.argmin(np.where(big, dist, np.inf))) if big.any() else int(np.argmin(dist))
        return p2[label == best]


def _cycle_labels(src: np.ndarray, dst: np.ndarray, n: int) -> np.ndarray:
    """Loop label (s,) of each directed segment src -> dst by pointer jumping (see shapemodel.joints)."""
    succ = np.arange(n)
    succ[src] = dst
    label = np.arange(n)
    for _ in range(max(1, int(np.ceil(np.log2(n))))):
        label = np.minimum(label, label[succ])
        succ = succ[succ]
    _, compact = np.unique(label, return_inverse=True)
    return compact.reshape(-1)[src]


def hull_perimeter(points: np.ndarray) -> float:
    """Perimeter (m) of the convex hull of 2-D points (s, 2): what a tape measure around them reads."""
    pts = np.unique(np.asarray(points, np.float64), axis=0)  # sorted by x, then y
    if len(pts) < 3:
        return float(2.0 * np.linalg.norm(pts[-1] - pts[0]))

    def chain(seq):
        out: list = []
        for pt in seq:
            while len(out) >= 2 and np.cross(out[-1] - out[-2], pt - out[-2]) <= 0:
                out.pop()
            out.append(pt)
        return out[:-1]

    hull = np.array(chain(pts) + chain(pts[::-1]))
    return float(np.linalg.norm(hull - np.roll(hull, 1, axis=0), axis=1).sum())


def measurements(vertices: np.ndarray, landmarks: dict[str, np.ndarray], sections: Sections) -> dict[str, float]:
    """Measurements (``MEASUREMENTS``) of rest-posture vertices (k, 3), metres (volume in litres);
    ``landmarks`` name -> (3,) on that surface."""
    missing = [n for n in REQUIRED_LANDMARKS if n not in landmarks]
    if missing:
        raise ValueError(f"measurements need the landmark(s) {missing}")
    v = np.asarray(vertices, np.float64)
    L = {k: np.asarray(x, np.float64) for k, x in landmarks.items()}
    mid_asis = (L["asis_l"] + L["asis_r"]) / 2.0
    back = mid_asis[:2] + np.array([0.0, 0.08])  # inside the torso, behind the navel
    z_omph, z_sup = L["omphalion"][2], L["suprasternale"][2]
    chest_xy = ((L["cervicale"] + L["suprasternale"]) / 2.0)[:2]
    troch_z = np.mean([L[f"trochanterion_{s}"][2] for s in "lr"])
    tri = v[sections.faces]
    floor = v[:, 2].min()
    return {
        "stature": float(v[:, 2].max() - floor),
        "biacromial_breadth": float(np.linalg.norm(L["acromion_l"] - L["acromion_r"])),
        "arm_length": float(np.mean([np.linalg.norm(L[f"acromion_{s}"] - L[f"radiale_{s}"])
                                     + np.linalg.norm(L[f"radiale_{s}"] - L[f"stylion_{s}"]) for s in "lr"])),
        "trochanterion_height": float(troch_z - floor),
        "chest_girth": hull_perimeter(sections.loop_points(v, z_omph + 0.6 * (z_sup - z_omph), chest_xy)),
        "waist_girth": hull_perimeter(sections.loop_points(v, z_omph, back)),
        "hip_girth": hull_perimeter(sections.loop_points(v, (mid_asis[2] + troch_z) / 2.0, back)),
        "volume": float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0) * 1000.0,
    }
