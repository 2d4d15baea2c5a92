"""Group-wise registration: a statistical shape prior from a first pass, fitted to each scan as its start.

A single reference scan is far from bodies of the other sex or build, and the spline + closest-point
refinement then lets vertices slide along smooth regions (chest, buttocks, thighs). A second pass starts
every scan from an instance of a shape model built from the first pass's registrations (as in SCAPE/SMPL
co-registration): the model's mean is closer to every scan than any one reference, and the instance
fitted to the scan's landmarks and surface is closer still, so the refinement has far less to slide.

- :func:`build_prior`: generalised Procrustes alignment (similarity) of the first-pass registrations
  (N, k, 3), then their mean and PCA (``shapemodel.pca``), at most ``max_components`` and at most N - 1
  components; N = 1 gives the mean alone.
- :func:`fit_prior`: shape coefficients ``b`` (in standard deviations, Gaussian prior ``|b|^2``) and a
  similarity transform fitted to a scan's landmarks and to closest-point (point-to-plane) surface
  correspondences, alternating a linear solve for ``b`` with a Procrustes step for the transform.

Canonical frame throughout (metres, +Z up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import geometry
from .geometry import similarity
from .pca import fit_pca


@dataclass(frozen=True, eq=False)
class ShapePrior:
    """Mean (k, 3) metres and basis (t, k, 3) = components scaled to one standard deviation (t may be 0)."""

    mean: np.ndarray
    basis: np.ndarray
    n_scans: int

    @property
    def n_components(self) -> int:
        return len(self.basis)

    def instance(self, b: np.ndarray) -> np.ndarray:
        """(k, 3) shape for coefficients ``b`` (t,) in standard deviations."""
        return self.mean + np.tensordot(b, self.basis, axes=1) if self.n_components else self.mean.copy()


def _apply(s: float, r: np.ndarray, t: np.ndarray, p: np.ndarray) -> np.ndarray:
    return s * p @ r.T + t


def align_group(meshes: np.ndarray, reference: np.ndarray, iterations: int = 5) -> np.ndarray:
    """Meshes (N, k, 3) similarity-aligned (generalised Procrustes) into the frame and size of ``reference``."""
    target = reference
    for _ in range(iterations):
        aligned = np.stack([_apply(*similarity(m, target), m) for m in meshes])
        mean = aligned.mean(axis=0)
        target = _apply(*similarity(mean, reference), mean)  # keep the mean in the reference's frame and size
    return aligned


def build_prior(meshes: np.ndarray, reference: np.ndarray, max_components: int = 10,
                variance: float = 0.98) -> ShapePrior:
    """Shape prior from registrations (N, k, 3) in one topology, in ``reference``'s (k, 3) frame.

    Components: as many as explain ``variance`` of the aligned set, at most ``max_components`` and N - 1.
    """
    meshes = np.asarray(meshes, dtype=np.float64)
    aligned = align_group(meshes, reference)
    n = len(aligned)
    if n < 3:
        return ShapePrior(aligned.mean(axis=0), np.zeros((0,) + reference.shape), n)
    pca = fit_pca(aligned, variance=variance)
    t = min(len(pca.variances), max_components, n - 1)
    return ShapePrior(pca.mean, pca.basis[:t], n)


@dataclass(frozen=True)
class PriorFit:
    """Outcome of :func:`fit_prior`: the instance (k, 3) in the scan's frame, coefficients (t,), transform."""

    vertices: np.ndarray
    coefficients: np.ndarray
    scale: float
    info: dict


def fit_prior(prior: ShapePrior, faces: np.ndarray, model_landmarks, scan_landmarks: np.ndarray,
              query: geometry.SurfaceQuery, samples: np.ndarray, iterations: int = 6, noise: float = 5e-3,
              landmark_weight: float = 4.0, max_distance: float = 0.05, normal_agreement: float = 0.5) -> PriorFit:
    """Fit ``prior`` to a scan: similarity transform + coefficients ``b`` (standard deviations).

    Args:
        faces: (m, 3) the topology. model_landmarks: ``f(vertices (k, 3)) -> (L, 3)`` landmark positions,
            linear in the vertices (barycentric combinations). scan_landmarks: (L, 3) metres.
        query: closest-point query of the scan. samples: vertex ids used for surface correspondences.
        noise: expected residual (m) of a correspondence; the prior ``|b|^2`` weighs against residuals
            ``/ noise^2``. landmark_weight: a landmark counts as this many surface correspondences.
        max_distance, normal_agreement: a surface correspondence farther, or with normals farther apart,
            is ignored.
    Minimises ``sum_lm w |L(x) - l|^2 + sum_p ((x_p - q_p) . n_p)^2 + noise^2 |b|^2`` over ``b`` in the
    model frame (targets mapped back through the current similarity), then re-fits the similarity.
    """
    t = prior.n_components
    mean_lm = model_landmarks(prior.mean)
    basis_lm = np.stack([model_landmarks(prior.basis[j]) for j in range(t)]) if t else np.zeros((0,) + mean_lm.shape)
    s, r, tr = similarity(mean_lm, scan_landmarks)
    b = np.zeros(t)
    x = prior.mean
    used = 0
    for _ in range(iterations):
        y = _apply(s, r, tr, x)
        vn = geometry.vertex_normals(y, faces)
        hits = query.closest(y[samples])
        ok = (hits.distance < max_distance) & (np.einsum("ij,ij->i", hits.normals, vn[samples]) > normal_agreement)
        idx, q, nq = samples[ok], hits.points[ok], hits.normals[ok]
        used = int(ok.sum())
        # targets into the model frame: p_model = R^T (p - t) / s; normals rotate only
        q_m = (q - tr) @ r / s
        n_m = nq @ r
        l_m = (scan_landmarks - tr) @ r / s
        if t:
            a_pts = np.einsum("tpj,pj->pt", prior.basis[:, idx], n_m)  # (P, t)
            r_pts = np.einsum("pj,pj->p", q_m - prior.mean[idx], n_m)
            a_lm = basis_lm.transpose(1, 2, 0).reshape(-1, t)  # (3L, t)
            r_lm = (l_m - mean_lm).reshape(-1)
            lhs = a_pts.T @ a_pts + landmark_weight * a_lm.T @ a_lm + (noise / s) ** 2 * np.eye(t)
            b = np.linalg.solve(lhs, a_pts.T @ r_pts + landmark_weight * a_lm.T @ r_lm)
            x = prior.instance(b)
        # similarity from landmarks + surface correspondences (point-to-point on the hits)
        src = np.vstack([model_landmarks(x), x[idx]])
        dst = np.vstack([scan_landmarks, q])
        w = np.concatenate([np.full(len(scan_landmarks), landmark_weight), np.ones(len(idx))])
        s, r, tr = similarity(src, dst, w)
    y = _apply(s, r, tr, x)
    return PriorFit(y, b, s, {"components": t, "coefficients": [round(float(v), 3) for v in b],
                              "scale": round(s, 5), "surface_correspondences": used})
