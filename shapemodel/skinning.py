"""Skin weights by heat diffusion from the bones (Baran & Popovic 2007, "bone heat").

For each joint j the weights w_j solve ``(-L + M H) w_j = M H p_j`` on the template surface, where L is
the cotangent Laplacian, M the mass matrix, H_vv = 1 / d_v^2 with d_v the distance of vertex v to its
nearest bone, and p_j(v) = 1 where joint j's bone is the nearest one. The diffusion makes the weights
smooth across joints. The weights are then diffused once more along the surface, implicitly,
``(M - diag(l_v^2) L) w' = M w`` with a diffusion length ``l_v = smoothing * d_v`` proportional to the local
limb radius (d_v): linear blend skinning folds the inside of an elbow or knee bent by an angle a when the
weight changes faster than ``cot(a / 2) / (2 r)`` per metre along the limb (r: its radius; 0.29 / r at
120 degrees), and bone heat alone changes from one bone to the next within about one radius. Scaling
the diffusion with the radius widens the transitions exactly where that matters, and keeps the middle of
every limb segment on its own joint (measured by ``shapemodel.evaluation.pose_inversions``; a constant
length either leaves folds in the thick knee or smears the thin forearm). The result is cut to the
strongest ``max_influences`` per vertex, weights below ``MIN_WEIGHT`` are dropped (Blender's importer
ignores weights under 1e-5, so every tool then deforms identically) and the rest renormalised. A joint's
bone runs from the joint to each of its children (or to its bone end for leaf joints).
"""

from __future__ import annotations

import igl
import numpy as np
import scipy.sparse
import scipy.sparse.linalg

MIN_BONE_DISTANCE = 0.005  # m; keeps H finite for vertices that lie on a bone
MIN_WEIGHT = 1e-4  # influences below this are dropped (their slot keeps weight 0)


def point_segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances (n,) from points (n, 3) to the segment a-b (3,)."""
    ab = b - a
    t = np.clip(((points - a) @ ab) / max(ab @ ab, 1e-18), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def bone_distances(vertices: np.ndarray, joints: np.ndarray, parents: np.ndarray, ends: dict[int, np.ndarray]) -> np.ndarray:
    """(k, J) distance from every vertex to every joint's bone(s) (metres)."""
    J = joints.shape[0]
    d = np.full((vertices.shape[0], J), np.inf)
    for c in range(J):
        p = parents[c]
        if p >= 0:
            d[:, p] = np.minimum(d[:, p], point_segment_distance(vertices, joints[p], joints[c]))
    for j, tip in ends.items():
        d[:, j] = np.minimum(d[:, j], point_segment_distance(vertices, joints[j], tip))
    return d


def heat_weights(
    vertices: np.ndarray, faces: np.ndarray, joints: np.ndarray, parents: np.ndarray, ends: dict[int, np.ndarray],
    max_influences: int = 4, smoothing: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Skin weights of a rest-posture mesh.

    Args:
        vertices: (k, 3) metres; faces: (m, 3).
        joints: (J, 3) joint centres; parents: (J,) with -1 for the root.
        ends: joint index -> (3,) bone end for joints without children.
        max_influences: influences kept per vertex.
        smoothing: diffusion length of the final smoothing as a multiple of each vertex's distance to its
            nearest bone (0: none).
    Returns:
        (k, n) int32 joint indices and (k, n) float32 weights (rows sum to 1), n = max_influences.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    dist = bone_distances(v, joints, parents, ends)
    nearest = dist.argmin(axis=1)
    d_near = np.maximum(dist[np.arange(len(v)), nearest], MIN_BONE_DISTANCE)
    L = igl.cotmatrix(v, f)
    M = igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI)
    mh = M.diagonal() / d_near**2
    A = (-L + scipy.sparse.diags(mh)).tocsc()
    J = joints.shape[0]
    P = np.zeros((len(v), J))
    P[np.arange(len(v)), nearest] = 1.0
    W = scipy.sparse.linalg.splu(A).solve(mh[:, None] * P)
    if smoothing > 0:
        lengths2 = (smoothing * d_near) ** 2
        W = scipy.sparse.linalg.splu((M - scipy.sparse.diags(lengths2) @ L).tocsc()).solve(M @ W)
    W = np.clip(W, 0.0, None)
    order = np.argsort(-W, axis=1)[:, :max_influences]
    top = np.take_along_axis(W, order, axis=1)
    top /= top.sum(axis=1, keepdims=True)
    top[top < MIN_WEIGHT] = 0.0
    top /= top.sum(axis=1, keepdims=True)
    return order.astype(np.int32), top.astype(np.float32)
