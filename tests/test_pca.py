"""The shape model's PCA solvers and the standard model measures (compactness, generalisation, specificity)."""

from __future__ import annotations

import numpy as np
import pytest

from formats import load_asset
from shapemodel import evaluation
from shapemodel.pca import fit_pca, project, reconstruct


def body_shapes(n: int, seed: int = 0, noise_m: float = 0.0005) -> np.ndarray:
    """n realistic bodies (n, k, 3): random shapes of the shipped model plus 0.5 mm vertex noise."""
    asset = load_asset("default")
    rng = np.random.default_rng(seed)
    b = rng.standard_normal((n, asset.n_components))
    shapes = asset.shaped_vertices(b)
    return shapes + noise_m * rng.standard_normal(shapes.shape)


def subspace_cosines(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|cos| of the principal angles between the row spaces of a and b (t, d)."""
    qa, _ = np.linalg.qr(a.reshape(len(a), -1).T)
    qb, _ = np.linalg.qr(b.reshape(len(b), -1).T)
    return np.linalg.svd(qa.T @ qb, compute_uv=False)


@pytest.fixture(scope="module")
def shapes():
    return body_shapes(60)


def test_exact_pca_matches_the_covariance_eigenproblem(shapes):
    pca = fit_pca(shapes, n_components=8, method="exact")
    X = shapes.reshape(len(shapes), -1)
    D = X - X.mean(axis=0)
    gram = D @ D.T / (len(D) - 1)  # same non-zero eigenvalues as the covariance
    eig = np.sort(np.linalg.eigvalsh(gram))[::-1]
    np.testing.assert_allclose(pca.variances, eig[:8], rtol=1e-9)
    assert pca.total_variance == pytest.approx(eig.sum(), rel=1e-9)
    c = pca.components.reshape(8, -1)
    assert np.abs(c @ c.T - np.eye(8)).max() < 1e-10
    # deterministic sign: the largest-magnitude entry of every component is positive
    assert (c[np.arange(8), np.abs(c).argmax(axis=1)] > 0).all()
    # projection / reconstruction round trip of a training shape within the kept subspace
    b = project(pca, shapes[:3])
    approx = reconstruct(pca, b)
    full = fit_pca(shapes, n_components=len(shapes) - 1, method="exact")
    assert np.abs(reconstruct(full, project(full, shapes[:3])) - shapes[:3]).max() < 1e-9
    assert np.linalg.norm(approx - shapes[:3], axis=-1).mean() < 0.01


@pytest.mark.parametrize("method", ["randomized", "incremental"])
def test_large_n_solvers_agree_with_the_exact_svd(shapes, method):
    exact = fit_pca(shapes, n_components=6, method="exact")
    other = fit_pca(shapes, n_components=6, method=method, batch=16)
    np.testing.assert_allclose(other.variances, exact.variances, rtol=1e-4)
    assert other.total_variance == pytest.approx(exact.total_variance, rel=1e-12)  # always exact
    assert subspace_cosines(other.components, exact.components).min() > 1 - 1e-6
    np.testing.assert_allclose(other.mean, exact.mean, atol=1e-12)


def test_incremental_solver_streams_a_memmap(tmp_path, shapes):
    mm = np.lib.format.open_memmap(tmp_path / "shapes.npy", mode="w+", dtype=np.float32, shape=shapes.shape)
    mm[:] = shapes
    mm.flush()
    streamed = fit_pca(np.load(tmp_path / "shapes.npy", mmap_mode="r"), n_components=5, method="incremental", batch=8)
    exact = fit_pca(shapes.astype(np.float32), n_components=5, method="exact")
    np.testing.assert_allclose(streamed.variances, exact.variances, rtol=1e-3)


def test_randomized_solver_is_deterministic(shapes):
    a = fit_pca(shapes, n_components=5, method="randomized", seed=3)
    b = fit_pca(shapes, n_components=5, method="randomized", seed=3)
    assert np.array_equal(a.components, b.components) and np.array_equal(a.variances, b.variances)


def test_components_chosen_by_variance(shapes):
    pca = fit_pca(shapes, variance=0.95)
    t = pca.components.shape[0]
    cum = pca.cumulative_ratio
    assert cum[t - 1] >= 0.95 and (t == 1 or cum[t - 2] < 0.95)


def test_too_many_components_names_the_maximum():
    with pytest.raises(ValueError, match="at most 4"):
        fit_pca(body_shapes(5), n_components=11)
    with pytest.raises(ValueError, match="at least 2"):
        fit_pca(body_shapes(1), n_components=1)
    with pytest.raises(ValueError, match="exactly one"):
        fit_pca(body_shapes(5), n_components=2, variance=0.9)


def test_generalisation_falls_to_the_noise_once_the_model_spans_the_shapes():
    asset = load_asset("default")
    rank = 4
    rng = np.random.default_rng(1)
    b = np.zeros((25, asset.n_components))
    b[:, :rank] = rng.standard_normal((25, rank))
    shapes = asset.shaped_vertices(b) + 0.0002 * rng.standard_normal((25, asset.n_vertices, 3))
    gen = evaluation.generalisation(shapes, t_max=8)
    err = np.array(gen["mean_mm"])
    assert gen["scheme"] == "leave-one-out" and gen["t"] == list(range(1, 9))
    assert err[0] > 3 * err[rank - 1]  # one component cannot reconstruct 4-D variation
    assert err[rank - 1] < 0.5  # 0.2 mm noise per coordinate -> ~0.3 mm mean vertex error
    assert np.all(np.diff(err) <= 1e-9)  # never worse with more components


def test_specificity_of_a_model_is_near_its_training_shapes(shapes):
    pca = fit_pca(shapes, n_components=10)
    spec = evaluation.specificity(pca, shapes, t_max=10, n_samples=30)
    m = np.array(spec["mean_mm"])
    assert len(m) == 10 and np.all(m > 0)
    # random samples of a model of these shapes are closer to them than a different population's shapes are
    other = body_shapes(10, seed=9) * 1.1
    far = np.mean([evaluation.mean_vertex_error_mm(o, shapes).min() for o in other])
    assert m[-1] < far
