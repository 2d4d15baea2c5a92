"""Shared triangle-mesh helpers: normals, adjacency and Laplacians, closest points and ray casts, checks.

Meshes are plain arrays: ``vertices`` (n, 3) float and ``faces`` (m, 3) int, counter-clockwise seen
from outside. Functions are pure and vectorised; lengths are in whatever unit the vertices are in.
Closest-point and ray queries go through open3d's ``RaycastingScene`` (embree BVH), wrapped by
:class:`SurfaceQuery`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.sparse.linalg
import open3d as o3d

from formats.mesh import cross_rows, face_areas, face_cross, face_normals, vertex_normals  # noqa: F401 (part of this module's API)


# ------------------------------------------------------------------ normals and areas
def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed enclosed volume (positive for a closed, outward-oriented mesh)."""
    v0 = vertices[faces[:, 0]]
    return float(np.einsum("ij,ij->", v0, cross_rows(vertices[faces[:, 1]], vertices[faces[:, 2]])) / 6.0)


def points_on_faces(vertices: np.ndarray, faces: np.ndarray, face_ids: np.ndarray, barycentrics: np.ndarray) -> np.ndarray:
    """(k, 3) points given by face ids (k,) and barycentric coordinates (k, 3) on a mesh."""
    return np.einsum("kcx,kc->kx", vertices[faces[face_ids]], barycentrics)


# ------------------------------------------------------------------ connectivity
def edges(faces: np.ndarray) -> np.ndarray:
    """(3m, 2) directed half-edges of every face, in face order."""
    return faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)


def _edge_keys(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Undirected int64 key per half-edge (lo * n + hi), whether it runs hi -> lo, and n."""
    e = edges(faces).astype(np.int64)
    n = int(e.max()) + 1 if len(e) else 1
    lo, hi = np.minimum(e[:, 0], e[:, 1]), np.maximum(e[:, 0], e[:, 1])
    return lo * n + hi, e[:, 0] > e[:, 1], n


def unique_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges (e, 2) sorted per row, and how many faces use each (e,)."""
    keys, _, n = _edge_keys(faces)
    keys, counts = np.unique(keys, return_counts=True)
    return np.column_stack([keys // n, keys % n]), counts


def vertex_adjacency(faces: np.ndarray, n_vertices: int) -> scipy.sparse.csr_matrix:
    """(n, n) symmetric 0/1 CSR adjacency of the mesh graph."""
    e = edges(faces)
    a = scipy.sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices)).tocsr()
    a = a + a.T
    a.data[:] = 1.0
    return a


def graph_laplacian(faces: np.ndarray, n_vertices: int) -> scipy.sparse.csr_matrix:
    """(n, n) uniform graph Laplacian ``L = D - A`` (positive semi-definite)."""
    a = vertex_adjacency(faces, n_vertices)
    return (scipy.sparse.diags(np.asarray(a.sum(axis=1)).ravel()) - a).tocsr()


def vertex_components(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Connected components over faces: count and (n,) label per vertex."""
    f = np.asarray(faces)
    rows = np.concatenate([f[:, 0], f[:, 1]])
    cols = np.concatenate([f[:, 1], f[:, 2]])  # two edges per face connect all three corners
    graph = scipy.sparse.coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n_vertices, n_vertices))
    return scipy.sparse.csgraph.connected_components(graph.tocsr(), directed=False)


def boundary_vertex_mask(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(n,) True for vertices on an open boundary (an edge used by exactly one face)."""
    e, counts = unique_edges(faces)
    mask = np.zeros(n_vertices, dtype=bool)
    mask[e[counts == 1].ravel()] = True
    return mask


@dataclass(frozen=True)
class ManifoldReport:
    """Edge statistics of a triangle mesh."""

    boundary_edges: int  # edges with one face (holes)
    nonmanifold_edges: int  # edges with three or more faces
    inconsistent_edges: int  # interior edges both faces traverse the same way (orientation flips)

    @property
    def watertight(self) -> bool:
        return self.boundary_edges == 0 and self.nonmanifold_edges == 0

    @property
    def oriented(self) -> bool:
        return self.inconsistent_edges == 0


def manifold_report(faces: np.ndarray) -> ManifoldReport:
    """Count boundary, non-manifold and inconsistently oriented edges (one sort of the half-edges)."""
    keys, reverse, _ = _edge_keys(faces)
    directed = np.sort(keys * 2 + reverse)
    starts = np.flatnonzero(np.r_[True, directed[1:] != directed[:-1]])
    directed_counts = np.diff(np.r_[starts, len(directed)])
    undirected = directed // 2
    u_starts = np.flatnonzero(np.r_[True, undirected[1:] != undirected[:-1]])
    counts = np.diff(np.r_[u_starts, len(undirected)])
    return ManifoldReport(
        boundary_edges=int((counts == 1).sum()),
        nonmanifold_edges=int((counts > 2).sum()),
        inconsistent_edges=int((directed_counts > 1).sum()),
    )


# ------------------------------------------------------------------ checks
def flipped_faces(normals_before: np.ndarray, normals_after: np.ndarray, max_angle_deg: float = 90.0) -> np.ndarray:
    """(m,) True where a face normal turned by more than ``max_angle_deg`` between two states of a mesh."""
    return np.einsum("ij,ij->i", normals_before, normals_after) < np.cos(np.radians(max_angle_deg))


def degenerate_faces(vertices: np.ndarray, faces: np.ndarray, min_angle_deg: float = 1.0) -> np.ndarray:
    """(m,) True for triangles with repeated indices, zero area or an angle below ``min_angle_deg``."""
    tri = vertices[faces]
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])
    a = np.linalg.norm(tri[:, 1] - tri[:, 2], axis=1)
    b = np.linalg.norm(tri[:, 2] - tri[:, 0], axis=1)
    c = np.linalg.norm(tri[:, 0] - tri[:, 1], axis=1)
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    # sin(smallest angle) = 2A / (product of the two longest sides)
    sides = np.sort(np.stack([a, b, c], axis=1), axis=1)
    denom = sides[:, 1] * sides[:, 2]
    sin_min = np.divide(area2, denom, out=np.zeros_like(area2), where=denom > 0)
    return repeated | (area2 <= 0) | (sin_min < np.sin(np.radians(min_angle_deg)))


# ------------------------------------------------------------------ sampling and interpolation
def farthest_point_order(points: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """Indices of ``k`` well-spread points by farthest-point sampling (Euclidean), starting at ``start``."""
    k = min(k, len(points))
    order = np.empty(k, dtype=np.int64)
    if k == 0:
        return order
    order[0] = start
    d = np.linalg.norm(points - points[start], axis=1)
    for i in range(1, k):  # k iterations of an O(n) vectorised update
        order[i] = int(np.argmax(d))
        np.minimum(d, np.linalg.norm(points - points[order[i]], axis=1), out=d)
    return order


def harmonic_fill(laplacian: scipy.sparse.spmatrix, known: np.ndarray, values: np.ndarray, order: int = 2) -> np.ndarray:
    """Fill unknown rows of a per-vertex field by (bi)harmonic interpolation of the known rows.

    Args:
        laplacian: (n, n) mesh Laplacian (e.g. :func:`graph_laplacian`).
        known: (n,) bool, rows whose ``values`` are kept.
        values: (n, d) field; unknown rows are ignored on input.
        order: 1 = harmonic (L x = 0), 2 = biharmonic (L^2 x = 0, smooth across the filled region).
    Returns:
        (n, d) field equal to ``values`` on known rows and interpolated elsewhere. Unknown vertices in a
        component without any known vertex get zero.
    """
    values = np.asarray(values, dtype=np.float64)
    out = values.copy()
    unknown = ~np.asarray(known, dtype=bool)
    if not unknown.any():
        return out
    op = laplacian if order == 1 else (laplacian @ laplacian)
    op = op.tocsr()
    a_uu = op[unknown][:, unknown].tocsc()
    rhs = -(op[unknown][:, ~unknown] @ values[~unknown])
    # a tiny diagonal keeps components without known vertices solvable (they decay to zero)
    a_uu = a_uu + scipy.sparse.identity(a_uu.shape[0], format="csc") * 1e-9
    solved = scipy.sparse.linalg.splu(a_uu).solve(np.asarray(rhs).reshape(a_uu.shape[0], -1))
    out[unknown] = solved.reshape(out[unknown].shape)
    return out


# ------------------------------------------------------------------ spatial queries
@dataclass(frozen=True)
class SurfaceHits:
    """Results of closest-point or ray queries against a mesh (k queries).

    ``points`` (k, 3) hit or closest points; ``distance`` (k,) distance to them (ray parameter for rays,
    inf where a ray missed); ``face_ids`` (k,) int (-1 for a miss); ``barycentrics`` (k, 3) weights of the
    face's three vertices; ``normals`` (k, 3) unit normal of the hit face.
    """

    points: np.ndarray
    distance: np.ndarray
    face_ids: np.ndarray
    barycentrics: np.ndarray
    normals: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.face_ids >= 0


class SurfaceQuery:
    """Closest points and ray casts against one triangle mesh (open3d ``RaycastingScene``).

    Build once per mesh; queries are vectorised. ``threads`` = 0 lets open3d choose (all cores); keep 1
    inside worker processes that already run one job per core.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, threads: int = 1):
        self._o3d = o3d
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces)
        self._scene = o3d.t.geometry.RaycastingScene(nthreads=int(threads))
        self._scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(self.vertices, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(self.faces, dtype=np.uint32)),
        )

    def _tensor(self, a: np.ndarray):
        return self._o3d.core.Tensor(np.ascontiguousarray(a, dtype=np.float32))

    @staticmethod
    def _bary(uv: np.ndarray) -> np.ndarray:
        return np.column_stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]])

    def closest(self, points: np.ndarray) -> SurfaceHits:
        """Closest surface point for each query point (k, 3)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        r = self._scene.compute_closest_points(self._tensor(points))
        face_ids = r["primitive_ids"].numpy().astype(np.int64)
        bary = self._bary(r["primitive_uvs"].numpy().astype(np.float64))
        closest = points_on_faces(self.vertices, self.faces, face_ids, bary)
        return SurfaceHits(
            points=closest,
            distance=np.linalg.norm(closest - points, axis=1),
            face_ids=face_ids,
            barycentrics=bary,
            normals=r["primitive_normals"].numpy().astype(np.float64),
        )

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> SurfaceHits:
        """First hit of rays ``origins + t * directions`` (t > 0, directions unit), (k, 3) each."""
        origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        r = self._scene.cast_rays(self._tensor(np.hstack([origins, directions])))
        t = r["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(t)
        face_ids = np.where(hit, r["primitive_ids"].numpy().astype(np.int64), -1)
        bary = self._bary(r["primitive_uvs"].numpy().astype(np.float64))
        pts = np.where(hit[:, None], origins + np.where(hit, t, 0.0)[:, None] * directions, np.nan)
        return SurfaceHits(points=pts, distance=np.where(hit, t, np.inf), face_ids=face_ids, barycentrics=bary,
                           normals=r["primitive_normals"].numpy().astype(np.float64))


def similarity(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> tuple[float, np.ndarray, np.ndarray]:
    """Scale s, rotation R (3, 3) and translation t (3,) minimising ``sum w |s R src + t - dst|^2`` (Umeyama)."""
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    ms, md = w @ src, w @ dst
    a, b = src - ms, dst - md
    cov = (b * w[:, None]).T @ a
    u, sig, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    dm = np.array([1.0, 1.0, d])
    rot = (u * dm) @ vt
    scale = float((sig * dm).sum() / (w @ (a * a).sum(axis=1)))
    return scale, rot, md - scale * rot @ ms
