"""Shared mesh helpers (shapemodel.geometry, shapemodel.tps) on meshes with known answers."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from shapemodel import geometry
from shapemodel.template import procrustes_mean
from shapemodel.tps import fit_tps


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=4, radius=0.5)  # 2562 vertices
    return np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64)


def test_normals_areas_volume_match_the_sphere(sphere):
    v, f = sphere
    n = geometry.vertex_normals(v, f)
    np.testing.assert_allclose(n, v / np.linalg.norm(v, axis=1, keepdims=True), atol=1e-2)
    assert geometry.face_areas(v, f).sum() == pytest.approx(4 * np.pi * 0.25, rel=5e-3)
    assert geometry.signed_volume(v, f) == pytest.approx(4 / 3 * np.pi * 0.125, rel=1e-2)
    rep = geometry.manifold_report(f)
    assert rep.watertight and rep.oriented
    open_f = f[5:]
    assert geometry.manifold_report(open_f).boundary_edges > 0
    assert geometry.boundary_vertex_mask(open_f, len(v)).sum() == len(np.unique(f[:5]))
    flipped = f.copy()
    flipped[:10] = flipped[:10, ::-1]
    assert geometry.manifold_report(flipped).inconsistent_edges > 0
    assert geometry.vertex_components(np.vstack([f, f + len(v)]), 2 * len(v))[0] == 2


def test_closest_points_and_rays_on_the_sphere(sphere):
    v, f = sphere
    q = geometry.SurfaceQuery(v, f)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    hits = q.closest(0.8 * d)
    assert np.all(np.abs(hits.distance - 0.3) < 2e-3)
    np.testing.assert_allclose(geometry.points_on_faces(v, f, hits.face_ids, hits.barycentrics), hits.points, atol=1e-6)
    assert np.all(np.einsum("ij,ij->i", hits.normals, d) > 0.99)  # outward normals
    rays = q.cast(np.zeros((500, 3)), d)
    assert rays.hit.all() and np.all(np.abs(rays.distance - 0.5) < 2e-3)
    miss = q.cast(np.full((2, 3), 2.0), np.array([[1.0, 0, 0], [0, 1.0, 0]]))
    assert not miss.hit.any() and np.isinf(miss.distance).all()


def test_harmonic_fill_reproduces_smooth_fields(sphere):
    v, f = sphere
    lap = geometry.graph_laplacian(f, len(v))
    field = np.column_stack([v[:, 0], v[:, 1] * 2 + 1])
    known = np.ones(len(v), dtype=bool)
    known[(v[:, 2] > 0.3)] = False  # a cap of unknowns, like a hole in a scan
    spread = np.abs(field[~known] - field[~known].mean(axis=0)).max(axis=0)  # what a constant fill would miss
    errors = {}
    for order in (1, 2):
        filled = geometry.harmonic_fill(lap, known, np.where(known[:, None], field, 99.0), order=order)
        np.testing.assert_array_equal(filled[known], field[known])
        errors[order] = np.abs(filled[~known] - field[~known]).max(axis=0)
    assert np.all(errors[1] < 0.15 * spread)
    assert np.all(errors[2] < 0.05 * spread)  # biharmonic: smooth across the rim, much closer


def test_flip_and_degenerate_checks():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [2, 0, 0]], float)
    f = np.array([[0, 1, 2], [1, 3, 2], [1, 4, 3]])
    before = geometry.face_normals(v, f)
    moved = v.copy()
    moved[3] = [0.2, 0.2, 0.0]  # folds face 1 over face 0
    after = geometry.face_normals(moved, f)
    assert geometry.flipped_faces(before, after).tolist() == [False, True, False]
    sliver = np.vstack([v, [[0.5, 1e-4, 0]]])
    faces = np.array([[0, 1, 5], [0, 0, 1], [0, 1, 2]])
    assert geometry.degenerate_faces(sliver, faces).tolist() == [True, True, False]


def test_farthest_points_are_spread(sphere):
    v, _ = sphere
    idx = geometry.farthest_point_order(v, 50)
    assert len(set(idx.tolist())) == 50
    pts = v[idx]
    gaps = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(50) * 9
    assert gaps.min() > 0.12  # 50 points on a r=0.5 sphere: mean spacing ~0.25
    assert len(geometry.farthest_point_order(v, 0)) == 0


def test_tps_interpolates_smooths_and_is_exact_on_affine_maps():
    rng = np.random.default_rng(3)
    src = rng.uniform(-1, 1, (40, 3))
    a = np.array([[1.1, 0.1, 0], [0, 0.9, 0.2], [0.05, 0, 1.0]])
    tps = fit_tps(src, src @ a.T + [0.1, 0.2, 0.3])
    x = rng.uniform(-1, 1, (100, 3))
    np.testing.assert_allclose(tps(x), x @ a.T + [0.1, 0.2, 0.3], atol=1e-8)  # affine part exact
    bumpy = src + rng.normal(0, 0.05, src.shape)
    exact = fit_tps(src, bumpy)(src)
    smooth = fit_tps(src, bumpy, smoothing=1.0)(src)
    np.testing.assert_allclose(exact, bumpy, atol=1e-8)
    assert np.abs(smooth - src).mean() < np.abs(bumpy - src).mean()  # smoothing follows noise less
    with pytest.raises(ValueError, match="at least 4"):
        fit_tps(src[:3], src[:3])


def test_procrustes_mean_is_similarity_invariant():
    rng = np.random.default_rng(5)
    base = rng.normal(size=(25, 3))
    configs = []
    for k in range(6):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        q *= np.sign(np.linalg.det(q))
        configs.append((base + rng.normal(0, 0.02 * (k + 1), base.shape)) @ q.T * (k + 1) * 10 + k)
    _, dist = procrustes_mean(np.stack(configs))
    assert np.argmin(dist) == 0 and np.all(np.diff(dist) > 0)  # least noisy = closest to the mean
