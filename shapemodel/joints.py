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
- head (the head's pivot on the neck, near the atlanto-occipital joint): centroid of the horizontal section
  of the head through the nose tip (pronasale).
- bone ends of the leaf joints: head -> vertex, wrist -> hand tip, ankle -> toe tip.
"""

from __future__ import annotations


import numpy as np
import scipy.optimize

from formats.sections import MeshSections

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


def rule_joints(vertices: np.ndarray, faces: np.ndarray | MeshSections, landmarks: dict[str, np.ndarray]) -> tuple[np.ndarray, dict]:
    """Joint centres (J, 3) in ``JOINT_NAMES`` order and the bone ends of leaf joints, by the module's rules.

    ``vertices`` (k, 3) metres, canonical frame; ``faces`` (m, 3) or a prepared :class:`MeshSections`
    of the topology; ``landmarks`` name -> (3,) on the surface.
    """
    missing = [n for n in REQUIRED_LANDMARKS if n not in landmarks]
    if missing:
        raise ValueError(f"joint rules need landmark(s) {missing}")
    L = {k: np.asarray(v, float) for k, v in landmarks.items()}
    cut = faces if isinstance(faces, MeshSections) else MeshSections(faces)
    v = np.asarray(vertices, np.float64)
    j: dict[str, np.ndarray] = {}
    width = np.linalg.norm(L["acromion_l"] - L["acromion_r"])
    for s in "lr":
        j[f"elbow_{s}"] = cut.centroid(v, L[f"radiale_{s}"], L[f"stylion_{s}"] - L[f"acromion_{s}"], L[f"radiale_{s}"])
        j[f"wrist_{s}"] = cut.centroid(v, L[f"stylion_{s}"], L[f"stylion_{s}"] - L[f"radiale_{s}"], L[f"stylion_{s}"])
        j[f"knee_{s}"] = cut.centroid(
            v, L[f"tibiale_laterale_{s}"], L[f"malleolus_lateral_{s}"] - L[f"trochanterion_{s}"], L[f"tibiale_laterale_{s}"]
        )
        shank = _unit(L[f"tibiale_laterale_{s}"] - L[f"malleolus_lateral_{s}"])
        above = L[f"malleolus_lateral_{s}"] + 0.02 * shank
        j[f"ankle_{s}"] = cut.centroid(v, above, shank, above) - 0.02 * shank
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
    j["spine"] = cut.centroid(v, np.array([0, 0, z_omph]), UP, torso_hint(z_omph))
    z_chest = z_omph + 0.6 * (z_sup - z_omph)
    chest_hint = np.array([(L["cervicale"][0] + L["suprasternale"][0]) / 2, (L["cervicale"][1] + L["suprasternale"][1]) / 2, z_chest])
    j["chest"] = cut.centroid(v, np.array([0, 0, z_chest]), UP, chest_hint)
    j["neck"] = (L["cervicale"] + L["suprasternale"]) / 2.0
    # the plane through the nose tip always cuts the skull (a plane lower down may pass under the chin
    # and cut the neck alone); the hint lies behind the nose tip, inside the head
    z_head = L["pronasale"][2]
    head_hint = L["pronasale"] + 0.5 * (L["cervicale"] - L["pronasale"]) * np.array([1.0, 1.0, 0.0])
    j["head"] = cut.centroid(v, np.array([0, 0, z_head]), UP, head_hint)
    ends = {name: L[lm] for name, lm in LEAF_ENDS.items()}
    return np.stack([j[n] for n in JOINT_NAMES]), ends


def fit_regressor(
    vertices: np.ndarray, joints: np.ndarray, n_candidates: int = 384, ridge: float = 1e-4, prune: float = 1e-3
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sparse non-negative joint regressor with rows summing to 1, fitted over N training shapes.

    Each joint is a convex combination of template vertices (the same weights for x, y and z, so it
    moves with the surface around it): non-negative least squares over the ``n_candidates`` vertices
    nearest to the joint on the mean shape, with the sum-to-one constraint as a heavily weighted row and
    a small Tikhonov term (``ridge``) that keeps the weights sparse and stable when N is small.

    Args:
        vertices: (N, k, 3) training meshes in one topology (metres).
        joints: (N, J, 3) rule-based joint centres of those meshes.
        n_candidates: surface vertices nearest (on the mean shape) to each joint that may carry weight.
        ridge: Tikhonov weight on the regressor weights.
        prune: weights below this are dropped and the row renormalised.
    Returns:
        CSR arrays (indptr (J+1,), indices (nnz,), weights (nnz,)) of the (J, k) regressor.
    """
    N, k, _ = vertices.shape
    J = joints.shape[1]
    mean = vertices.mean(axis=0)
    n_candidates = min(n_candidates, k)
    scale = 10.0 * np.sqrt(3 * N)  # weight of the sum-to-one row
    indptr, indices, weights = [0], [], []
    for j in range(J):
        cand = np.sort(np.argsort(np.linalg.norm(mean - joints[:, j].mean(axis=0), axis=1), kind="stable")[:n_candidates])
        A = vertices[:, cand, :].transpose(0, 2, 1).reshape(3 * N, n_candidates)  # rows: subject x coord
        b = joints[:, j, :].reshape(3 * N)
        A_aug = np.vstack([A, scale * np.ones((1, n_candidates)), np.sqrt(ridge) * np.eye(n_candidates)])
        b_aug = np.concatenate([b, [scale], np.zeros(n_candidates)])
        w, _ = scipy.optimize.nnls(A_aug, b_aug, maxiter=50 * n_candidates)
        keep = w > prune
        if not keep.any():
            keep = w >= w.max()
        w = w[keep] / w[keep].sum()
        indices.extend(cand[keep].tolist())
        weights.extend(w.tolist())
        indptr.append(len(indices))
    return np.asarray(indptr, np.int32), np.asarray(indices, np.int32), np.asarray(weights, np.float32)


def regressor_matrix(indptr: np.ndarray, indices: np.ndarray, weights: np.ndarray, n_vertices: int):
    """The (J, k) scipy CSR matrix of a regressor given as CSR arrays."""
    import scipy.sparse

    return scipy.sparse.csr_matrix((weights.astype(np.float64), indices, indptr), shape=(len(indptr) - 1, n_vertices))
