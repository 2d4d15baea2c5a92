"""The Active Shape Model: PCA over registered meshes from the SVD of the centred data matrix (N x 3k).

Three solvers give the same model (to round-off for ``exact``, to a small relative error for the others):

- ``exact``: LAPACK SVD of the centred (N, 3k) data matrix (never the 3k x 3k covariance); time
  O(N^2 k), memory about two copies of the data. Used up to ``EXACT_MAX_N`` meshes.
- ``randomized``: randomized range finder with power iterations (Halko, Martinsson & Tropp 2011),
  time O(N k q) for q = t + oversampling components; the data must fit in memory once.
- ``incremental``: streams the rows in batches (two passes: the exact mean and total variance, then an
  incremental SVD that keeps q singular vectors, as in Ross et al. 2008). Works on a ``numpy.memmap``, so
  memory is O((q + batch) k) whatever N is.

Eigenvalues are ``s^2 / (N - 1)``; the total variance (the trace of the covariance, i.e. the sum of all
eigenvalues) is always computed exactly, so explained-variance ratios are exact for every solver.
Components get a deterministic sign (their largest-magnitude entry is positive).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EXACT_MAX_N = 2000  # above this many meshes 'auto' uses the randomized solver ...
IN_MEMORY_MAX_BYTES = 2 << 30  # ... or the incremental one when the float64 data exceed this
METHODS = ("auto", "exact", "randomized", "incremental")


@dataclass
class ShapePCA:
    """The PCA model.

    mean: (k, 3) metres; components: (t, k, 3) orthonormal (flattened rows); variances: (t,) m^2.
    spectrum: (q,) the leading eigenvalues known (all non-zero ones for the exact solver), q >= t.
    total_variance: sum of all eigenvalues, m^2 (exact). method: the solver used.
    """

    mean: np.ndarray
    components: np.ndarray
    variances: np.ndarray
    spectrum: np.ndarray
    total_variance: float
    n_samples: int
    method: str

    @property
    def explained_variance_ratio(self) -> np.ndarray:
        return self.variances / self.total_variance

    @property
    def cumulative_ratio(self) -> np.ndarray:
        """(q,) cumulative explained variance of the known spectrum."""
        return np.cumsum(self.spectrum) / self.total_variance

    @property
    def basis(self) -> np.ndarray:
        """(t, k, 3) components scaled to one standard deviation, ``sqrt(lambda_i) e_i``."""
        return np.sqrt(self.variances)[:, None, None] * self.components


def choose_method(n: int, k: int) -> str:
    """The solver ``auto`` picks for N = ``n`` meshes of ``k`` vertices."""
    if n <= EXACT_MAX_N:
        return "exact"
    return "randomized" if n * 3 * k * 8 <= IN_MEMORY_MAX_BYTES else "incremental"


def fit_pca(meshes: np.ndarray, n_components: int | None = None, variance: float | None = None,
            method: str = "auto", max_rank: int = 200, batch: int = 256, seed: int = 0) -> ShapePCA:
    """PCA of N meshes (N, k, 3) in one topology (an array or a ``numpy.memmap``).

    Exactly one of ``n_components`` (t) or ``variance`` (cumulative explained share, e.g. 0.95) picks t.
    ``max_rank``: components the randomized/incremental solvers compute when t is chosen by variance.
    ``seed`` fixes the randomized solver's test matrix, so results are deterministic.
    Raises ValueError for fewer than 2 meshes, or a t that the data cannot support (naming the maximum).
    """
    if (n_components is None) == (variance is None):
        raise ValueError("give exactly one of n_components or variance")
    if variance is not None and not 0 < variance <= 1:
        raise ValueError(f"variance must be in (0, 1], got {variance}")
    N, k = int(meshes.shape[0]), int(meshes.shape[1])
    if N < 2:
        raise ValueError(f"PCA needs at least 2 meshes, got {N}")
    if method not in METHODS:
        raise ValueError(f"unknown PCA method {method!r}; expected one of {', '.join(METHODS)}")
    max_possible = min(N - 1, 3 * k)
    if n_components is not None and not 1 <= n_components <= max_possible:
        raise ValueError(f"asked for {n_components} components but {N} meshes allow at most {max_possible}")
    if method == "auto":
        method = choose_method(N, k)
    want = n_components if n_components is not None else max_rank
    q = min(max_possible, want)
    if method == "exact":
        mean, s, vt, total = _exact(meshes)
    elif method == "randomized":
        mean, s, vt, total = _randomized(meshes, q, seed)
    else:
        mean, s, vt, total = _incremental(meshes, q, batch)
    var = s**2 / (N - 1)
    nonzero = var > max(var[0], 1e-300) * 1e-12
    var, vt = var[nonzero], vt[nonzero]
    if n_components is not None:
        if n_components > len(var):
            raise ValueError(f"asked for {n_components} components but the {N} meshes span only {len(var)} dimensions")
        t = n_components
    else:
        cum = np.cumsum(var) / total
        if cum[-1] < variance - 1e-12:
            raise ValueError(f"the first {len(var)} components explain {cum[-1]:.4f} of the variance, less than "
                             f"the {variance} asked for; ask for a number of components instead")
        t = int(np.searchsorted(cum, variance - 1e-12) + 1)
    comps = vt[:t]
    flip = np.sign(comps[np.arange(t), np.abs(comps).argmax(axis=1)])
    comps = comps * flip[:, None]
    return ShapePCA(mean=mean.reshape(k, 3), components=comps.reshape(t, k, 3), variances=var[:t], spectrum=var,
                    total_variance=float(total), n_samples=N, method=method)


def _centred(meshes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    X = np.asarray(meshes, np.float64).reshape(meshes.shape[0], -1)
    mean = X.mean(axis=0)
    return X - mean, mean


def _exact(meshes):
    D, mean = _centred(meshes)
    _, s, vt = np.linalg.svd(D, full_matrices=False)
    return mean, s, vt, float(np.einsum("ij,ij->", D, D) / (len(D) - 1))


def _randomized(meshes, q: int, seed: int, oversample: int = 10, power_iterations: int = 4):
    D, mean = _centred(meshes)
    n, d = D.shape
    width = min(q + oversample, n, d)
    rng = np.random.default_rng(seed)
    Y = D @ rng.standard_normal((d, width))
    for _ in range(power_iterations):  # power iterations with re-orthonormalisation
        Y, _ = np.linalg.qr(Y)
        Z, _ = np.linalg.qr(D.T @ Y)
        Y = D @ Z
    Q, _ = np.linalg.qr(Y)
    _, s, vt = np.linalg.svd(Q.T @ D, full_matrices=False)
    return mean, s[:q], vt[:q], float(np.einsum("ij,ij->", D, D) / (n - 1))


def _incremental(meshes, q: int, batch: int, oversample: int = 20):
    N = meshes.shape[0]
    keep = q + oversample  # extra singular vectors kept between batches make the leading ones accurate
    d = int(np.prod(meshes.shape[1:]))
    batch = max(batch, keep + 1)
    total_sum = np.zeros(d)
    for start in range(0, N, batch):
        total_sum += np.asarray(meshes[start:start + batch], np.float64).reshape(-1, d).sum(axis=0)
    mean = total_sum / N
    s = np.zeros(0)
    vt = np.zeros((0, d))
    sq = 0.0
    for start in range(0, N, batch):
        B = np.asarray(meshes[start:start + batch], np.float64).reshape(-1, d) - mean
        sq += float(np.einsum("ij,ij->", B, B))
        _, s, vt = np.linalg.svd(np.vstack([s[:, None] * vt, B]), full_matrices=False)
        s, vt = s[:keep], vt[:keep]
    return mean, s[:q], vt[:q], sq / (N - 1)


def project(pca: ShapePCA, meshes: np.ndarray, n_components: int | None = None) -> np.ndarray:
    """Shape parameters (..., t) in standard deviations of meshes (..., k, 3)."""
    t = pca.components.shape[0] if n_components is None else n_components
    d = (np.asarray(meshes, np.float64) - pca.mean).reshape(meshes.shape[:-2] + (-1,))
    return (d @ pca.components[:t].reshape(t, -1).T) / np.sqrt(pca.variances[:t])


def reconstruct(pca: ShapePCA, b: np.ndarray) -> np.ndarray:
    """Meshes (..., k, 3) from shape parameters (..., t') in standard deviations (t' <= t)."""
    b = np.asarray(b, np.float64)
    t = b.shape[-1]
    flat = pca.mean.reshape(-1) + b @ pca.basis[:t].reshape(t, -1)
    return flat.reshape(b.shape[:-1] + pca.mean.shape)
