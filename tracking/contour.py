"""Contour generators of a posed mesh seen from a camera, and which of them lie on the outline.

A contour-generator edge joins a front-facing and a back-facing triangle (seen from the camera centre);
its end vertices project onto the mesh's image outline or onto an interior fold (a limb in front of the
torso). ``on_outline`` keeps the ones on the outer outline by splatting the model's projection into a coarse
grid and testing a point just outside each vertex along its projected normal.
Edge-face adjacency is precomputed once per topology (``EdgeTopology``); the per-frame loops are compiled
(``kernels``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .kernels import generator_flags, outline_points, paint_triangles


@dataclass(frozen=True)
class EdgeTopology:
    """Edges of a triangle mesh with their adjacent faces.

    faces: (m, 3) int64; edges: (E, 2) vertex indices (i < j); edge_faces: (E, 2) the two faces of each
    edge (second = first for a boundary edge); boundary: (E,) bool.
    """

    faces: np.ndarray
    edges: np.ndarray
    edge_faces: np.ndarray
    boundary: np.ndarray
    n_vertices: int


def edge_topology(faces: np.ndarray, n_vertices: int) -> EdgeTopology:
    """Edge-face adjacency of ``faces`` (m, 3); edges shared by more than two faces keep their first two."""
    faces = np.asarray(faces, dtype=np.int64)
    m = faces.shape[0]
    half = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    face_of = np.tile(np.arange(m), 3)
    key = np.sort(half, axis=1)
    code = key[:, 0] * n_vertices + key[:, 1]
    order = np.argsort(code, kind="stable")
    code_s = code[order]
    start = np.flatnonzero(np.r_[True, code_s[1:] != code_s[:-1]])
    count = np.diff(np.r_[start, code_s.size])
    first = face_of[order[start]]
    second = np.where(count >= 2, face_of[order[np.minimum(start + 1, code_s.size - 1)]], first)
    edges = key[order[start]]
    return EdgeTopology(faces, edges, np.stack([first, second], axis=1), count < 2, n_vertices)


def decimated_subset(vertices: np.ndarray, faces: np.ndarray, target_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """A coarser closed mesh on a subset of the original vertices (pymeshlab quadric edge collapse without
    vertex relocation): (sorted vertex ids (n,) into ``vertices``, faces (f, 3) indexing that id list).

    Posed with the original mesh's skinning, it stands in for it where only the outline matters.
    """
    import pymeshlab
    from scipy.spatial import cKDTree

    faces = np.asarray(faces, dtype=np.int64)
    if target_faces <= 0 or target_faces >= faces.shape[0]:
        return np.arange(vertices.shape[0]), faces
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(vertices, dtype=np.float64), faces))
    # every parameter spelled out: pymeshlab keeps the values of an earlier call of the same filter in
    # this process (e.g. the template's planarquadric=True) for the ones left out
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(target_faces), targetperc=0.0, qualitythr=0.3,
                                                preserveboundary=False, boundaryweight=1.0, preservenormal=True,
                                                preservetopology=True, optimalplacement=False, planarquadric=False,
                                                planarweight=0.001, qualityweight=False, autoclean=True, selected=False)
    m = ms.current_mesh()
    dist, ids = cKDTree(vertices).query(m.vertex_matrix())
    if dist.max() > 1e-9 or np.unique(ids).size != ids.size:  # vertices moved: fall back to the full mesh
        return np.arange(vertices.shape[0]), faces
    order = np.argsort(ids)
    remap = np.empty_like(order)
    remap[order] = np.arange(order.size)
    return ids[order].astype(np.int64), remap[m.face_matrix().astype(np.int64)]


def contour_generators(vertices: np.ndarray, topo: EdgeTopology, centre: np.ndarray) -> np.ndarray:
    """Indices (n,) of the vertices of ``vertices`` (k, 3) on contour-generator edges seen from camera
    ``centre`` (3,): edges between a front- and a back-facing triangle, and boundary edges of open meshes
    whose face is front-facing (``kernels.generator_flags``, which does many cameras at once)."""
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    flags = generator_flags(v, topo.faces, topo.edge_faces, topo.edges, topo.boundary,
                            np.asarray(centre, dtype=np.float64).reshape(1, 3))
    return np.flatnonzero(flags[0])


def rasterise(uv: np.ndarray, faces: np.ndarray, shape: tuple[int, int], origin=(0, 0), scale: float = 1.0,
              bits: np.ndarray | None = None) -> np.ndarray:
    """(h, w) uint8 mask (255 = covered) of the union of the triangles ``faces`` (m, 3) with vertex pixels
    ``uv`` (k, 2), in an image of ``shape`` whose pixel (0, 0) is image point ``origin``, at ``scale``:
    a pixel is covered when its centre lies in a triangle (compiled, ``kernels.paint_triangles``; ~0.3 ms
    for 6000 triangles over a person at 640 x 480). With ``bits`` (m,) uint8 a pixel holds the bitwise or
    of the bits of the faces that cover it (several face sets' coverage from one pass), not 255."""
    pts = (np.asarray(uv, dtype=np.float64) - np.asarray(origin, dtype=np.float64)) * scale
    bits = np.full(len(faces), 255, np.uint8) if bits is None else np.ascontiguousarray(bits, dtype=np.uint8)
    return paint_triangles(np.ascontiguousarray(pts), np.ascontiguousarray(faces, dtype=np.intp), bits, int(shape[0]), int(shape[1]))


def on_outline(uv_vertices: np.ndarray, faces: np.ndarray, cam: np.ndarray, uv: np.ndarray, outward: np.ndarray,
               cell: float = 4.0, probe: float = 2.0) -> np.ndarray:
    """(n,) bool: which contour points ``uv`` (n, 2), seen in cameras ``cam`` (n,), lie on the model's
    outer outline.

    A point is on the outline when the cell ``probe`` cells beyond it along its projected outward normal
    ``outward`` (n, 2, unit) is not covered by the projected model in its camera: all vertices
    ``uv_vertices`` (C, k, 2) and the centres of ``faces`` splatted into cells of ``cell`` pixels over the
    model's box plus a margin, then closed by one cell (``kernels.outline_points``). Folds shallower than
    about ``probe * cell`` pixels are not detected; this replaces exact rasterisation, which costs more.
    """
    return outline_points(np.ascontiguousarray(uv_vertices, dtype=np.float64), faces, np.ascontiguousarray(cam, dtype=np.intp),
                          np.ascontiguousarray(uv, dtype=np.float64), np.ascontiguousarray(outward, dtype=np.float64),
                          float(cell), float(probe))
