"""Joint centres from landmarks and the body surface (documented anthropometric rules), and the sparse
joint regressor that reproduces them from template vertices so that joints follow any shape.

All inputs are in the canonical frame: metres, +Z up, subject facing -Y (subject's left = +X).

Rules (``rule_joints``):
- elbow, wrist, knee: area centroid of the limb's cross-section through the landmark (radiale, stylion,
  tibiale laterale) perpendicular to the limb axis (acromion->stylion, radiale->stylion,
  trochanterion->lateral malleolus).
- ankle: limb cross-section centroid 2 cm above the lateral malleolus (perpendicular to the shank), moved
  down 2 cm along the shank axis (the section through the malleolus itself would cut into the foot).
- shoulder (gleno-humeral centre): 17 % of the bi-acromial width below the acromion (Rab et al. 2002).
- hip: lateral position by Bell et al. (1990) from the two ASIS (36 % of the inter-ASIS width from their
  midpoint, i.e. 14 % medial of each ASIS); height and front-back position of the greater trochanter
  (trochanterion), which lies level with and lateral to the hip joint centre (skin ASIS landmarks are too
  far forward to give the depth).
- pelvis: midpoint of the two hip joint centres.
- spine: centroid of the horizontal torso section at the omphalion.
- chest: centroid of the horizontal torso section at 60 % of the way from omphalion to suprasternale height.
- neck: midpoint of cervicale and suprasternale.
- head: centroid of the horizontal section 40 % of the way from the neck joint to the vertex (head top).
- bone ends of the leaf joints: head -> vertex, wrist -> hand tip, ankle -> toe tip.
"""

from __future__ import annotations

import numpy as np
import scipy.optimize
import trimesh
from matplotlib.path import Path as PolygonPath

from .skeleton import JOINT_NAMES, UP

LEAF_ENDS = {"head": "vertex", "wrist_l": "hand_tip_l", "wrist_r": "hand_tip_r", "ankle_l": "toe_tip_l", "ankle_r": "toe_tip_r"}
REQUIRED_LANDMARKS = (
    "cervicale", "suprasternale", "omphalion", "acromion_l", "acromion_r", "radiale_l", "radiale_r",
    "stylion_l", "stylion_r", "asis_l", "asis_r", "trochanterion_l", "trochanterion_r",
    "tibiale_laterale_l", "tibiale_laterale_r", "malleolus_lateral_l", "malleolus_lateral_r",
    "vertex", "pronasale", "toe_tip_l", "toe_tip_r", "hand_tip_l", "hand_tip_r",
)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def section_centroid(mesh: trimesh.Trimesh, origin: np.ndarray, normal: np.ndarray, hint: np.ndarray) -> np.ndarray:
    """Area centroid (3,) of the closed cross-section loop of ``mesh`` in the plane (origin, normal).

    The loop whose polygon contains ``hint`` (projected into the plane) is used; if none does, the loop
    passing closest to ``hint``. Raises ValueError when the plane misses the mesh.
    """
    normal = _unit(np.asarray(normal, float))
    section = mesh.section(plane_origin=origin, plane_normal=normal)
    if section is None:
        raise ValueError(f"the plane through {np.round(origin, 3)} misses the body surface")
    e1 = _unit(np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0]))
    e2 = np.cross(normal, e1)
    to2d = lambda p: np.stack([(p - origin) @ e1, (p - origin) @ e2], axis=-1)  # noqa: E731
    h2 = to2d(np.asarray(hint, float))
    best, best_key = None, None
    for loop in section.discrete:
        if len(loop) < 4:
            continue
        xy = to2d(loop)
        inside = PolygonPath(xy).contains_point(h2)
        dist = np.linalg.norm(xy - h2, axis=1).min()
        key = (not inside, dist)
        if best_key is None or key < best_key:
            best, best_key = xy, key
    if best is None:
        raise ValueError(f"no closed cross-section loop through {np.round(origin, 3)}")
    x, y = best[:, 0], best[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = cross.sum() / 2.0
    if abs(area) < 1e-12:
        c = best.mean(axis=0)
    else:
        c = np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6.0 * area)
    return origin + c[0] * e1 + c[1] * e2


def rule_joints(vertices: np.ndarray, faces: np.ndarray, landmarks: dict[str, np.ndarray]) -> tuple[np.ndarray, dict]:
    """Joint centres (J, 3) in ``JOINT_NAMES`` order and the bone ends of leaf joints, by the module's rules.

    ``vertices`` (k, 3) metres, canonical frame; ``landmarks`` name -> (3,) on the surface.
    """
    missing = [n for n in REQUIRED_LANDMARKS if n not in landmarks]
    if missing:
        raise ValueError(f"joint rules need landmark(s) {missing}")
    L = {k: np.asarray(v, float) for k, v in landmarks.items()}
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    j: dict[str, np.ndarray] = {}
    width = np.linalg.norm(L["acromion_l"] - L["acromion_r"])
    for s in "lr":
        j[f"elbow_{s}"] = section_centroid(mesh, L[f"radiale_{s}"], L[f"stylion_{s}"] - L[f"acromion_{s}"], L[f"radiale_{s}"])
        j[f"wrist_{s}"] = section_centroid(mesh, L[f"stylion_{s}"], L[f"stylion_{s}"] - L[f"radiale_{s}"], L[f"stylion_{s}"])
        j[f"knee_{s}"] = section_centroid(
            mesh, L[f"tibiale_laterale_{s}"], L[f"malleolus_lateral_{s}"] - L[f"trochanterion_{s}"], L[f"tibiale_laterale_{s}"]
        )
        shank = _unit(L[f"tibiale_laterale_{s}"] - L[f"malleolus_lateral_{s}"])
        above = L[f"malleolus_lateral_{s}"] + 0.02 * shank
        j[f"ankle_{s}"] = section_centroid(mesh, above, shank, above) - 0.02 * shank
        j[f"shoulder_{s}"] = L[f"acromion_{s}"] - 0.17 * width * UP
    pw = np.linalg.norm(L["asis_l"] - L["asis_r"])
    mid = (L["asis_l"] + L["asis_r"]) / 2.0
    left = L["asis_l"] - L["asis_r"]
    left = _unit(left - UP * (left @ UP))
    for s, sign in (("l", 1.0), ("r", -1.0)):
        troch = L[f"trochanterion_{s}"]
        lateral = mid + sign * 0.36 * pw * left
        j[f"hip_{s}"] = troch + left * ((lateral - troch) @ left)
    j["pelvis"] = (j["hip_l"] + j["hip_r"]) / 2.0
    torso_hint = lambda z: np.array([mid[0], mid[1] + 0.08, z])  # noqa: E731  (inside the torso, behind the navel)
    z_omph, z_sup = L["omphalion"][2], L["suprasternale"][2]
    j["spine"] = section_centroid(mesh, np.array([0, 0, z_omph]), UP, torso_hint(z_omph))
    z_chest = z_omph + 0.6 * (z_sup - z_omph)
    chest_hint = np.array([(L["cervicale"][0] + L["suprasternale"][0]) / 2, (L["cervicale"][1] + L["suprasternale"][1]) / 2, z_chest])
    j["chest"] = section_centroid(mesh, np.array([0, 0, z_chest]), UP, chest_hint)
    j["neck"] = (L["cervicale"] + L["suprasternale"]) / 2.0
    z_head = j["neck"][2] + 0.4 * (L["vertex"][2] - j["neck"][2])
    head_hint = (L["cervicale"] + L["pronasale"]) / 2.0
    head_hint[2] = z_head
    j["head"] = section_centroid(mesh, np.array([0, 0, z_head]), UP, head_hint)
    ends = {name: L[lm] for name, lm in LEAF_ENDS.items()}
    return np.stack([j[n] for n in JOINT_NAMES]), ends


def fit_regressor(
    vertices: np.ndarray, joints: np.ndarray, n_candidates: int = 128, ridge: float = 1e-3, prune: float = 1e-3
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sparse non-negative joint regressor with rows summing to 1, fitted over N training shapes.

    Args:
        vertices: (N, k, 3) training meshes in one topology (metres).
        joints: (N, J, 3) rule-based joint centres of those meshes.
        n_candidates: surface vertices nearest (on the mean shape) to each joint that may carry weight.
        ridge: Tikhonov weight pulling each row towards uniform weights (keeps it stable for small N).
        prune: weights below this are dropped and the row renormalised.
    Returns:
        CSR arrays (indptr (J+1,), indices (nnz,), weights (nnz,)) of the (J, k) regressor.
    """
    N, k, _ = vertices.shape
    J = joints.shape[1]
    mean = vertices.mean(axis=0)
    indptr, indices, weights = [0], [], []
    for j in range(J):
        cand = np.argsort(np.linalg.norm(mean - joints[:, j].mean(axis=0), axis=1))[:n_candidates]
        A = vertices[:, cand, :].transpose(0, 2, 1).reshape(3 * N, n_candidates)  # rows: subject x coord
        b = joints[:, j, :].reshape(3 * N)
        scale = np.sqrt(3 * N)
        A_aug = np.vstack([A, 10.0 * scale * np.ones((1, n_candidates)), np.sqrt(ridge) * np.eye(n_candidates)])
        b_aug = np.concatenate([b, [10.0 * scale], np.sqrt(ridge) * np.full(n_candidates, 1.0 / n_candidates)])
        w, _ = scipy.optimize.nnls(A_aug, b_aug, maxiter=50 * n_candidates)
        keep = w > prune
        w = w[keep] / w[keep].sum()
        order = np.argsort(cand[keep])
        indices.extend(cand[keep][order].tolist())
        weights.extend(w[order].tolist())
        indptr.append(len(indices))
    return np.asarray(indptr, np.int32), np.asarray(indices, np.int32), np.asarray(weights, np.float32)
