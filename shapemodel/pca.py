"""The Active Shape Model: PCA over registered meshes by SVD of the centred data matrix (N x 3k)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ShapePCA:
    """Mean (k, 3), components (t, k, 3) orthonormal, variances (t,) m^2, the full eigen-spectrum."""

    mean: np.ndarray
    components: np.ndarray
    variances: np.ndarray
    all_variances: np.ndarray  # every non-zero eigenvalue, for the cumulative curve

    @property
    def total_variance(self) -> float:
        return float(self.all_variances.sum())

    @property
    def explained_variance_ratio(self) -> np.ndarray:
        return self.variances / self.total_variance


def fit_pca(meshes: np.ndarray, n_components: int | None = None, variance: float | None = None) -> ShapePCA:
    """PCA of N meshes (N, k, 3) in one topology.

    Exactly one of ``n_components`` (t) or ``variance`` (cumulative explained share, e.g. 0.95) picks t.
    Eigenvalues are ``s^2 / (N - 1)`` of the singular values of the centred (N, 3k) data matrix.
    Components get a deterministic sign (largest-magnitude entry positive).
    """
    X = np.asarray(meshes, np.float64)
    N, k, _ = X.shape
    if N < 2:
        raise ValueError(f"PCA needs at least 2 meshes, got {N}")
    mean = X.mean(axis=0)
    D = (X - mean).reshape(N, -1)
    _, s, vt = np.linalg.svd(D, full_matrices=False)
    var = s**2 / (N - 1)
    nonzero = var > var[0] * 1e-12
    var, vt = var[nonzero], vt[nonzero]
    if (n_components is None) == (variance is None):
        raise ValueError("give exactly one of n_components or variance")
    if n_components is not None:
        if not 1 <= n_components <= len(var):
            raise ValueError(f"asked for {n_components} components but {N} meshes allow at most {len(var)}")
        t = n_components
    else:
        if not 0 < variance <= 1:
            raise ValueError(f"variance must be in (0, 1], got {variance}")
        t = int(np.searchsorted(np.cumsum(var) / var.sum(), variance - 1e-12) + 1)
    comps = vt[:t]
    flip = np.sign(comps[np.arange(t), np.abs(comps).argmax(axis=1)])
    comps = comps * flip[:, None]
    return ShapePCA(mean=mean, components=comps.reshape(t, k, 3), variances=var[:t], all_variances=var)
