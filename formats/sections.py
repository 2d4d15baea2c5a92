"""Planar cross-sections of a triangle mesh and the convex "tape measure" perimeter of a section loop, numpy
only (the joint rules, the body measurements and the Blender add-on, which has no scipy, all cut bodies
with this one implementation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .mesh import cross_rows


def unit(v: np.ndarray) -> np.ndarray:
    """``v`` (3,) scaled to length 1."""
    return v / np.linalg.norm(v)


def plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The in-plane axes (e1, e2) (3,) the sections use for a unit ``normal`` (3,)."""
    e1 = unit(np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0]))
    return e1, np.cross(normal, e1)


def hull_perimeter(points_2d: np.ndarray) -> float:
    """Perimeter of the convex hull of 2-D points (s, 2) (Andrew's monotone chain); NaN for fewer than 3."""
    pts = np.asarray(points_2d, np.float64)
    if len(pts) > 64:  # drop the points strictly inside the octagon of the 8 extreme points (Akl-Toussaint)
        d = np.array([[1, 0], [1, 1], [0, 1], [-1, 1], [-1, 0], [-1, -1], [0, -1], [1, -1]], np.float64)
        ext = pts[np.argmax(pts @ d.T, axis=0)]  # (8, 2) counter-clockwise
        edge = np.roll(ext, -1, axis=0) - ext
        side = edge[:, 0] * (pts[:, None, 1] - ext[:, 1]) - edge[:, 1] * (pts[:, None, 0] - ext[:, 0])  # (s, 8)
        deg = np.abs(edge).sum(axis=1) == 0  # repeated extreme points
        pts = pts[~((side > 0) | deg).all(axis=1)]
    pts = np.unique(pts, axis=0)  # sorted by x, then y
    if len(pts) < 3:
        return float("nan")

    def chain(seq: np.ndarray) -> list:
        out: list = []
        for p in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(p)
        return out[:-1]

    hull = np.array(chain(pts) + chain(pts[::-1]))
    return float(np.linalg.norm(hull - np.roll(hull, 1, axis=0), axis=1).sum())


class MeshSections:
    """Planar cross-sections of meshes of one (closed, consistently oriented) topology, vectorised.

    Build once per topology (``faces`` (m, 3)); ``centroid`` then cuts any vertex set of that topology.
    The section is not chained into polylines: loops are the connected components of the crossed faces,
    and areas, centroids and point-in-loop tests are sums over the loops' segments (Green's theorem and a
    ray-crossing count), which needs no ordering.
    """

    def __init__(self, faces: np.ndarray):
        self.faces = np.asarray(faces, np.int64)
        e = np.sort(self.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        self.edges, inverse = np.unique(e, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        self.face_edges = inverse.reshape(-1, 3)  # edge ids of (v0v1, v1v2, v2v0)
        # the (up to two) faces of every edge, -1 where an edge has only one (open boundary)
        order = np.argsort(inverse, kind="stable")
        first = np.searchsorted(inverse[order], np.arange(len(self.edges)))
        count = np.bincount(inverse, minlength=len(self.edges))
        face_of = order // 3
        self.edge_faces = np.stack([face_of[first], np.where(count > 1, face_of[np.minimum(first + 1, len(order) - 1)], -1)], axis=1)

    def loops(self, vertices: np.ndarray, origin: np.ndarray, normal: np.ndarray):
        """Segments of the section and their loop labels.

        Returns (p, q, label): (s, 3) segment start/end points oriented consistently around each loop
        (counter-clockwise seen from +normal for outer boundaries of an outward-oriented mesh) and (s,)
        loop index per segment; empty arrays when the plane misses the mesh.
        """
        v = np.asarray(vertices, np.float64)
        d = (v - origin) @ normal
        d[d == 0.0] = 1e-12  # no vertex exactly on the plane
        pos = d > 0
        ev = self.edges
        crossed = pos[ev[:, 0]] != pos[ev[:, 1]]
        cut = np.flatnonzero(crossed)
        if cut.size == 0:
            return np.empty((0, 3)), np.empty((0, 3)), np.empty(0, np.int64)
        faces_hit = np.unique(self.edge_faces[cut])
        faces_hit = faces_hit[faces_hit >= 0]
        fe = self.face_edges[faces_hit]
        pair = fe[crossed[fe]].reshape(-1, 2)  # the two crossed edges of each crossed face
        a, b = ev[cut, 0], ev[cut, 1]
        t = d[a] / (d[a] - d[b])
        points = v[a] + t[:, None] * (v[b] - v[a])  # one point per crossed edge
        local = np.searchsorted(cut, pair)
        p, q = points[local[:, 0]], points[local[:, 1]]
        tri = v[self.faces[faces_hit]]
        fn = cross_rows(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        flip = np.einsum("sx,sx->s", q - p, cross_rows(np.ascontiguousarray(np.broadcast_to(normal, fn.shape)), fn)) < 0
        p, q = np.where(flip[:, None], q, p), np.where(flip[:, None], p, q)
        src = np.where(flip, local[:, 1], local[:, 0])
        dst = np.where(flip, local[:, 0], local[:, 1])
        return p, q, _cycle_labels(src, dst, len(cut))

    def loop(self, vertices: np.ndarray, origin: np.ndarray, normal: np.ndarray, hint: np.ndarray) -> SectionLoop:
        """The cross-section loop in the plane (origin, normal) that ``hint`` selects.

        The largest loop whose polygon contains ``hint`` (projected into the plane) is used, so inner loops
        (a mouth cavity, a fold) never replace the outer contour; if no loop contains it, the loop passing
        closest to ``hint``. Raises ValueError when the plane misses the mesh.
        """
        origin = np.asarray(origin, np.float64)
        normal = unit(np.asarray(normal, np.float64))
        p, q, label = self.loops(vertices, origin, normal)
        if len(p) == 0:
            raise ValueError(f"the plane through {np.round(origin, 3)} misses the body surface")
        n_loops = int(label.max()) + 1
        e1, e2 = plane_basis(normal)
        h = np.asarray(hint, np.float64) - origin
        h2 = np.array([h @ e1, h @ e2])
        p2 = np.stack([(p - origin) @ e1, (p - origin) @ e2], axis=1)
        q2 = np.stack([(q - origin) @ e1, (q - origin) @ e2], axis=1)
        cross = p2[:, 0] * q2[:, 1] - q2[:, 0] * p2[:, 1]
        area = np.bincount(label, cross, n_loops) / 2.0
        cx = np.bincount(label, (p2[:, 0] + q2[:, 0]) * cross, n_loops)
        cy = np.bincount(label, (p2[:, 1] + q2[:, 1]) * cross, n_loops)
        # ray from the hint along +e1: count the segments it crosses, per loop
        straddle = (p2[:, 1] > h2[1]) != (q2[:, 1] > h2[1])
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = p2[:, 0] + (h2[1] - p2[:, 1]) * (q2[:, 0] - p2[:, 0]) / (q2[:, 1] - p2[:, 1])
        hits = np.bincount(label, (straddle & (x_at > h2[0])).astype(float), n_loops)
        inside = (hits % 2) == 1
        mid = (p2 + q2) / 2.0
        dist = np.full(n_loops, np.inf)
        np.minimum.at(dist, label, np.linalg.norm(mid - h2, axis=1))
        big = np.abs(area) > 1e-12
        if (inside & big).any():
            best = int(np.argmax(np.where(inside & big, np.abs(area), -1.0)))
        else:
            best = int(np.argmin(np.where(big, dist, np.inf))) if big.any() else int(np.argmin(dist))
        mine = label == best
        if abs(area[best]) > 1e-12:
            c = np.array([cx[best], cy[best]]) / (6.0 * area[best])
        else:
            c = mid[mine].mean(axis=0)
        return SectionLoop(centroid=origin + c[0] * e1 + c[1] * e2, area=float(abs(area[best])),
                           points_2d=p2[mine], perimeter=float(np.linalg.norm(q2[mine] - p2[mine], axis=1).sum()),
                           ends_2d=q2[mine])

    def centroid(self, vertices: np.ndarray, origin: np.ndarray, normal: np.ndarray, hint: np.ndarray) -> np.ndarray:
        """Area centroid (3,) of the cross-section loop that ``hint`` selects (see :meth:`loop`)."""
        return self.loop(vertices, origin, normal, hint).centroid


class DenseSurface:
    """A dense, possibly open triangle mesh (a scan, with holes): where its edges cross a plane (points only,
    no loops) -- the surface a section of a closed mesh of the same body is measured on
    (``formats.measure``). ``vertices`` (n, 3), ``faces`` (m, 3). Each edge is taken once, from the face
    that runs it in increasing vertex order (every interior edge of a consistently oriented mesh has one;
    a rim edge may be left out, which only drops one crossing point at a hole's rim)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.vertices = np.asarray(vertices, np.float64)
        self.faces = np.asarray(faces, np.int64)
        e = self.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
        once = e[e[:, 0] < e[:, 1]]
        self._a, self._b = (np.ascontiguousarray(once[:, k], dtype=np.intp) for k in (0, 1))
        # the longest horizontal extent of an edge: a triangle over a point has all its corners this near it
        self.reach_xy = float(np.abs(self.vertices[e[:, 0], :2] - self.vertices[e[:, 1], :2]).max()) if len(e) else 0.0

    def faces_over(self, xy: np.ndarray) -> np.ndarray:
        """(f, 3) the faces that may lie over (or under) the point ``xy`` (2,): all corners within reach."""
        near = (np.abs(self.vertices[:, :2] - xy) <= self.reach_xy).all(axis=1)
        return self.faces[near[self.faces].all(axis=1)]

    def points(self, origin: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """(p, 3) the crossings of the plane (origin (3,), unit normal (3,)) with the mesh's edges."""
        d = self.vertices @ normal - origin @ normal
        d[d == 0.0] = 1e-12
        side = d > 0
        cut = np.flatnonzero(np.take(side, self._a) ^ np.take(side, self._b))
        a, b = self._a[cut], self._b[cut]
        t = (d[a] / (d[a] - d[b]))[:, None]
        return self.vertices[a] + t * (self.vertices[b] - self.vertices[a])


def segment_distance(points: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """(p,) distance of each 2-D point (p, 2) to the nearest of the segments starts (s, 2) -> ends (s, 2)."""
    d = ends - starts
    rel = points[:, None, :] - starts[None]  # (p, s, 2)
    t = np.clip(np.einsum("psx,sx->ps", rel, d) / np.maximum(np.einsum("sx,sx->s", d, d), 1e-30), 0.0, 1.0)
    return np.sqrt(((rel - t[:, :, None] * d[None]) ** 2).sum(axis=2)).min(axis=1)


def _cycle_labels(src: np.ndarray, dst: np.ndarray, n: int) -> np.ndarray:
    """Loop label (s,) of each directed segment src -> dst (node ids < n) by pointer jumping.

    Around a closed section every node starts one segment and ends one, so the segments form directed
    cycles; after ceil(log2 n) doublings every node holds the smallest node id of its cycle (an open chain
    at a mesh boundary stops at its end).
    """
    succ = np.arange(n)
    succ[src] = dst
    label = np.arange(n)
    for _ in range(max(1, int(np.ceil(np.log2(n))))):
        label = np.minimum(label, label[succ])
        succ = succ[succ]
    _, compact = np.unique(label, return_inverse=True)
    return compact[src]


@dataclass(frozen=True)
class SectionLoop:
    """One closed cross-section loop: area centroid (3,), area (m^2), perimeter (m) and its segments in the
    plane's 2-D coordinates, start points (s, 2) (for a convex-hull "tape measure" girth) and end points
    ``ends_2d`` (s, 2)."""

    centroid: np.ndarray
    area: float
    perimeter: float
    points_2d: np.ndarray
    ends_2d: np.ndarray

    @property
    def girth(self) -> float:
        """Perimeter of the loop's convex hull: what a tape measure around the body reads (m)."""
        return hull_perimeter(self.points_2d)
