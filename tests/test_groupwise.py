"""The group-wise pass's shape prior: Procrustes alignment, prior building on small sets, and the prior fit
recovering a known shape and placement from landmarks and surface alone."""

from __future__ import annotations

import numpy as np
import trimesh

from shapemodel import geometry
from shapemodel.geometry import similarity
from shapemodel.groupwise import align_group, build_prior, fit_prior


def _rotation(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def _shapes(n: int, seed: int = 0):
    """n ellipsoid-like bodies (metres) from 3 known smooth modes, each placed with its own similarity."""
    sphere = trimesh.creation.icosphere(3, radius=0.3)
    v0, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    x, y, z = v0.T
    modes = np.stack([v0 * [1.0, 0.0, 0.0], v0 * [0.0, 0.0, 1.0] * (x[:, None] > 0), np.outer(z * y, [1.0, 0.0, 0.0])])
    modes *= np.array([0.2, 0.15, 0.4])[:, None, None]
    rng = np.random.default_rng(seed)
    coef = rng.normal(size=(n, 3))
    shapes = v0 + np.tensordot(coef, modes, axes=1)

    moved = np.stack([s * (1.0 + 0.05 * rng.normal()) @ _rotation(rng.uniform(-20, 20)).T + rng.normal(0, 0.2, 3)
                      for s in shapes])
    return v0, faces, shapes, moved


def test_similarity_recovers_a_known_transform():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(50, 3))
    dst = 1.3 * src @ _rotation(25.0).T + [0.1, -2.0, 0.5]
    s, r, t = similarity(src, dst)
    assert abs(s - 1.3) < 1e-9 and np.allclose(r, _rotation(25.0)) and np.allclose(t, [0.1, -2.0, 0.5])


def test_alignment_removes_placement_and_the_prior_spans_the_modes():
    v0, faces, shapes, moved = _shapes(12)
    aligned = align_group(moved, v0)
    # aligned copies differ only by shape: after alignment the same shape placed twice coincides
    again = align_group(np.stack([moved[0], moved[0] @ _rotation(30).T * 2.0 + 1.0]), v0)
    assert np.abs(again[0] - again[1]).max() < 1e-9
    prior = build_prior(moved, v0, max_components=10)
    assert prior.n_components == 3  # the 3 true modes explain 98 % of the aligned set
    resid = (aligned - prior.mean).reshape(len(aligned), -1).T
    basis = prior.basis.reshape(prior.n_components, -1).T
    coef, *_ = np.linalg.lstsq(basis, resid, rcond=None)
    rms = lambda a: np.sqrt(np.mean(a ** 2))  # noqa: E731
    assert rms(basis @ coef - resid) < 0.1 * rms(resid)  # the set lies (nearly) in the prior's span


def test_small_sets_fall_back_to_fewer_components_or_the_mean():
    v0, _, _, moved = _shapes(5)
    assert build_prior(moved[:2], v0).n_components == 0  # two scans: the mean alone
    assert build_prior(moved[:4], v0).n_components <= 3  # at most N - 1
    assert build_prior(moved[:1], v0).n_scans == 1


def test_fit_recovers_shape_and_placement_from_landmarks_and_surface():
    v0, faces, shapes, moved = _shapes(15, seed=3)
    prior = build_prior(moved[:-1], v0)  # the last body is not in the prior
    target = moved[-1]
    landmarks = np.arange(0, len(v0), 97)
    fit = fit_prior(prior, faces, lambda v: v[landmarks], target[landmarks] + np.random.default_rng(0).normal(0, 2e-3, (len(landmarks), 3)),
                    geometry.SurfaceQuery(target, faces), geometry.farthest_point_order(prior.mean, 400), noise=2e-3)
    err = np.linalg.norm(fit.vertices - target, axis=1)
    start = np.linalg.norm(similarity(prior.mean, target)[0] * prior.mean @ similarity(prior.mean, target)[1].T
                           + similarity(prior.mean, target)[2] - target, axis=1)
    # vertex-wise (not just on the surface), within the prior's 98 % truncation and the 2 mm landmark noise
    assert np.median(err) < 3e-3 and np.median(err) < 0.25 * np.median(start), (np.median(err), np.median(start))
    assert fit.info["components"] == prior.n_components
