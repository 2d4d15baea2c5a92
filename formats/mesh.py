"""Triangle-mesh normals and areas, the one implementation every layer uses (shapemodel re-exports them
through ``shapemodel.geometry``; tracking uses them for its proxy mesh).

Meshes are plain arrays: ``vertices`` (n, 3) float and ``faces`` (m, 3) int, counter-clockwise seen from
outside; lengths in whatever unit the vertices are in.
"""

from __future__ import annotations

import numpy as np


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (k, 3) arrays (faster than np.cross for many short rows)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def face_cross(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m, 3) un-normalised face normals (length = twice the triangle area)."""
    v0 = vertices[faces[:, 0]]
    return cross_rows(vertices[faces[:, 1]] - v0, vertices[faces[:, 2]] - v0)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m, 3) unit face normals (zero for degenerate faces)."""
    n = face_cross(vertices, faces)
    length = np.sqrt(np.einsum("ij,ij->i", n, n))[:, None]
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) triangle areas."""
    n = face_cross(vertices, faces)
    return 0.5 * np.sqrt(np.einsum("ij,ij->i", n, n))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n, 3) unit area-weighted vertex normals (zero for isolated vertices)."""
    weighted = face_cross(vertices, faces)  # |.| = 2 * area
    corners = faces.ravel()
    n = np.column_stack([np.bincount(corners, weights=np.repeat(weighted[:, k], 3), minlength=len(vertices))
                         for k in range(3)])
    length = np.sqrt(np.einsum("ij,ij->i", n, n))[:, None]
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)
