"""Standard measures of a statistical shape model, and checks of its rig.

Shape model (Styner et al. 2003; Davies et al. 2008), all errors as the mean Euclidean vertex distance in mm:

- ``compactness``: cumulative share of the total variance explained by the first t components.
- ``generalisation``: leave-one-out reconstruction error: the PCA is refitted without one training
  shape, which is then projected onto the first t components and reconstructed; averaged over all
  shapes, for t = 1 ... t_max. With more than ``LOO_MAX`` shapes, k-fold cross-validation
  (``FOLDS`` folds) replaces leave-one-out.
- ``specificity``: random shapes b ~ N(0, I_t) from the model, each compared with its nearest training
  shape; averaged over ``n_samples`` samples, for t = 1 ... t_max.
- ``measurement_ranges``: the body measurements of ``formats.measure`` (heights, breadths, lengths,
  convex "tape measure" girths, volume) of the training shapes and of the shapes the model spans (each
  component at -3 / +3 sd, and random samples).

Rig: ``pose_inversions`` counts triangles that turn inside out when the mean body is posed
(``POSE_TESTS``: shoulder +-90 deg about both of its swing axes, elbow and knee flexed 120 deg, both sides).
"""

from __future__ import annotations

import numpy as np

from formats.measure import MEASUREMENTS, measurements
from formats.sections import MeshSections

from .pca import fit_pca, project

LOO_MAX = 200
FOLDS = 10
MM = 1000.0


# --------------------------------------------------------------------------------- shape model
def mean_vertex_error_mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean Euclidean vertex distance (...) in mm between meshes (..., k, 3)."""
    return MM * np.linalg.norm(np.asarray(a) - np.asarray(b), axis=-1).mean(axis=-1)


def generalisation(meshes: np.ndarray, t_max: int, method: str = "auto") -> dict:
    """Leave-one-out (or k-fold) reconstruction error for t = 1 ... t_max.

    Args:
        meshes: (N, k, 3) training shapes, metres.
        t_max: largest number of components (at most N - 2 for leave-one-out).
    Returns:
        ``{"t": [...], "mean_mm": [...], "std_mm": [...], "scheme": "leave-one-out" | "10-fold"}``.
    """
    X = np.asarray(meshes, np.float64)
    N = len(X)
    if N < 3:
        raise ValueError(f"generalisation needs at least 3 shapes, got {N}")
    if N <= LOO_MAX:
        folds = [np.array([i]) for i in range(N)]
        scheme = "leave-one-out"
    else:
        folds = np.array_split(np.random.default_rng(0).permutation(N), FOLDS)
        scheme = f"{FOLDS}-fold"
    t_max = min(t_max, N - max(len(f) for f in folds) - 1)
    errors = np.zeros((N, t_max))
    for test in folds:
        train = np.setdiff1d(np.arange(N), test)
        pca = fit_pca(X[train], n_components=t_max, method=method)
        d = (X[test] - pca.mean).reshape(len(test), -1)
        V = pca.components.reshape(t_max, -1)
        coeff = d @ V.T  # (n_test, t)
        recon = np.zeros_like(d)
        for t in range(t_max):  # add one component at a time
            recon += coeff[:, t:t + 1] * V[t]
            errors[test, t] = mean_vertex_error_mm((d - recon).reshape(len(test), -1, 3), 0.0)
    return {"t": list(range(1, t_max + 1)), "mean_mm": errors.mean(axis=0).tolist(),
            "std_mm": errors.std(axis=0).tolist(), "scheme": scheme}


def specificity(pca, meshes: np.ndarray, t_max: int, n_samples: int = 100, seed: int = 0) -> dict:
    """Mean distance (mm) of random model shapes to their nearest training shape, for t = 1 ... t_max.

    The nearest training shape is found by the RMS vertex distance (one matrix product), then the mean
    vertex distance is measured to the 3 nearest by RMS.
    """
    X = np.asarray(meshes, np.float64).reshape(len(meshes), -1)
    t_max = min(t_max, pca.components.shape[0])
    rng = np.random.default_rng(seed)
    b = rng.standard_normal((n_samples, t_max))
    basis = pca.basis.reshape(pca.components.shape[0], -1)
    x2 = np.einsum("ij,ij->i", X, X)
    out_mean, out_std = [], []
    for t in range(1, t_max + 1):
        Y = pca.mean.reshape(1, -1) + b[:, :t] @ basis[:t]
        d2 = np.einsum("ij,ij->i", Y, Y)[:, None] + x2[None] - 2.0 * Y @ X.T
        near = np.argsort(d2, axis=1)[:, :3]
        k3 = lambda a: a.reshape(a.shape[:-1] + (-1, 3))  # noqa: E731
        err = mean_vertex_error_mm(k3(Y)[:, None], k3(X[near])).min(axis=1)
        out_mean.append(float(err.mean()))
        out_std.append(float(err.std()))
    return {"t": list(range(1, t_max + 1)), "mean_mm": out_mean, "std_mm": out_std, "samples": n_samples}


# --------------------------------------------------------------------------------- measurements
def measurement_ranges(pca, meshes: np.ndarray, landmark_fn, sections: MeshSections, n_components: int | None = None,
                       n_samples: int = 200, seed: int = 0) -> dict:
    """What the training set and the model span, per measurement.

    Args:
        pca: the model; meshes: (N, k, 3) training shapes; landmark_fn: vertices -> {name: (3,)}.
    Returns:
        ``{"training": {name: {min, max, mean}}, "model_samples": {name: {p2.5, p97.5}},
        "per_component": {name: [[at -3 sd, at +3 sd] per component]}}``.
    """
    t = pca.components.shape[0] if n_components is None else n_components

    def table(shapes):
        rows = [measurements(x, landmark_fn(x), sections) for x in shapes]
        return {name: np.array([r[name] for r in rows]) for name in MEASUREMENTS}

    train = table(meshes)
    rng = np.random.default_rng(seed)
    b = rng.standard_normal((n_samples, t))
    samples = table(pca.mean[None] + np.einsum("st,tkx->skx", b, pca.basis[:t]))
    per = {name: [] for name in MEASUREMENTS}
    for i in range(t):
        ends = table(np.stack([pca.mean - 3.0 * pca.basis[i], pca.mean + 3.0 * pca.basis[i]]))
        for name in MEASUREMENTS:
            per[name].append([float(x) if np.isfinite(x) else None for x in ends[name]])
    return {
        "units": {name: ("L" if name == "volume" else "m") for name in MEASUREMENTS},
        "definitions": dict(MEASUREMENTS),
        "training": {n: {"min": _finite(np.nanmin, a), "max": _finite(np.nanmax, a), "mean": _finite(np.nanmean, a)}
                     for n, a in train.items()},
        "model_samples": {n: {"p2.5": _finite(np.nanpercentile, a, 2.5), "p97.5": _finite(np.nanpercentile, a, 97.5)}
                          for n, a in samples.items()},
        "per_component_minus3_plus3": per,
        "samples": n_samples,
    }


def _finite(fn, a: np.ndarray, *args) -> float | None:
    """``fn`` over the finite values of ``a`` (a measurement is NaN where its section misses), None if none."""
    return float(fn(a, *args)) if np.isfinite(a).any() else None


def training_parameters(pca, meshes: np.ndarray, n_components: int | None = None) -> np.ndarray:
    """(N, t) shape parameters (sd units) of the training shapes."""
    return project(pca, np.asarray(meshes, np.float64), n_components)


# --------------------------------------------------------------------------------- rig checks
LIMB_JOINTS = ("shoulder", "elbow", "wrist", "hip", "knee", "ankle")
# (label, joint without side, local axis, degrees); positive x flexes forward, the knee flexes with -x
POSE_TESTS = (
    ("shoulder flexion +90", "shoulder", 0, 90.0),
    ("shoulder extension -90", "shoulder", 0, -90.0),
    ("shoulder abduction +90", "shoulder", 2, 90.0),
    ("shoulder adduction -90", "shoulder", 2, -90.0),
    ("elbow flexion 120", "elbow", 0, 120.0),
    ("knee flexion 120", "knee", 0, -120.0),
)


def dense_skin_weights(asset) -> np.ndarray:
    """(k, J) dense skin weights of an asset."""
    import scipy.sparse

    w = asset.skin_weight_matrix
    return w.toarray() if scipy.sparse.issparse(w) else np.asarray(w)


def inverted_faces(asset, pose: np.ndarray, shape: np.ndarray | None = None) -> np.ndarray:
    """(m,) True for triangles of the posed body that turned inside out.

    A triangle is inverted when its posed normal points against its rest normal carried by the rotation
    its vertices are skinned with (the polar rotation of the blended joint rotations).
    """
    from .geometry import face_normals

    rest = asset.shaped_vertices(shape)
    posed, _ = asset.evaluate(shape=shape, pose=pose)
    joints = asset.joints_of(rest)
    g = asset.forward_kinematics(joints[None], np.asarray(pose, np.float64)[None])[0]
    w_face = dense_skin_weights(asset)[asset.faces].mean(axis=1)  # (m, J)
    blended = np.einsum("mj,jab->mab", w_face, g[:, :3, :3])
    u, _, vt = np.linalg.svd(blended)
    rot = u @ vt
    expected = np.einsum("mab,mb->ma", rot, face_normals(rest, asset.faces))
    return np.einsum("ma,ma->m", expected, face_normals(posed, asset.faces)) < 0.0


def pose_inversions(asset, tests=POSE_TESTS) -> dict:
    """Inverted triangles of the mean body at each test pose, both sides.

    Returns ``{label: {"side_l": {"limb": n, "all": n}, "side_r": {...}}}``; a "limb" triangle is one whose
    vertices are mostly skinned to an arm or leg joint (``LIMB_JOINTS``).
    """
    names = list(asset.joint_names)
    dominant = dense_skin_weights(asset).argmax(axis=1)
    limb_joint = np.array([n.rsplit("_", 1)[0] in LIMB_JOINTS for n in names])
    limb_face = limb_joint[dominant][asset.faces].sum(axis=1) >= 2
    out = {}
    for label, joint, axis, degrees in tests:
        out[label] = {}
        for side in "lr":
            pose = np.zeros((asset.n_joints, 3))
            pose[names.index(f"{joint}_{side}"), axis] = np.radians(degrees) * (1.0 if side == "l" or axis == 0 else -1.0)
            inv = inverted_faces(asset, pose)
            out[label][f"side_{side}"] = {"limb": int((inv & limb_face).sum()), "all": int(inv.sum())}
    return out
