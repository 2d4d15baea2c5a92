"""The fit's landmark correction (shapemodel.landmark_bias) and the asset's optional landmark_offsets field."""

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from formats import AssetError, load_asset, save_asset
from formats.asset import asset_arrays
from formats.jacobian import PosedJacobians
from formats.npz import read_npz_arrays, write_npz
from shapemodel.geometry import SurfaceQuery
from shapemodel.landmark_bias import (SCAN_FOUND, apply_offsets, folds, landmark_frames, mean_offsets, scan_offsets,
                                      training_choice)


@pytest.fixture(scope="module")
def asset():
    return load_asset("default")


def _rot_z(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _posed(asset, rng, heading_deg, scale):
    """A body of the asset: random shape, elbows and knees bent, turned and scaled (a fit's placement)."""
    shape = rng.normal(size=asset.n_components)
    pose = np.zeros((asset.n_joints, 3))
    for name, angle in (("elbow_l", 35.0), ("elbow_r", 30.0), ("knee_l", 10.0), ("shoulder_r", -20.0)):
        pose[asset.joint_index(name), 0] = np.radians(angle)
    rot = _rot_z(heading_deg)
    v = scale * asset.evaluate(shape, pose)[0] @ rot.T + np.array([0.3, -1.2, 0.02])
    return SimpleNamespace(shape=shape, pose=pose, rotation=rot, scale=scale, vertices=v,
                           landmarks_canonical=asset.landmarks_of(v))


def test_offsets_follow_the_body_part(asset):
    """A rest-frame offset from each landmark to a surface point 6-12 mm away, applied to the body bent at the
    elbows and knees, turned by 140 deg and scaled by 1.08, lands on that point of the posed body."""
    rng = np.random.default_rng(3)
    rest = asset.mean_vertices.astype(np.float64)
    lm_rest = asset.landmarks_of(rest)
    dist = np.linalg.norm(rest[None] - lm_rest[:, None], axis=2)  # (L, k)
    target_ids = np.argmin(np.where((dist > 0.006) & (dist < 0.012), 0.0, 1.0) + dist, axis=1)
    names = [str(n) for n in asset.landmark_names]
    offsets = (rest[target_ids] - lm_rest).astype(np.float32)
    offsets[np.isin(names, SCAN_FOUND)] = 0.0
    corrected_asset = dataclasses.replace(asset, landmark_offsets=offsets)
    body = _posed(asset, rng, heading_deg=140.0, scale=1.08)
    body.shape = np.zeros(asset.n_components)  # the mean shape: the offsets were taken on it
    body.vertices = 1.08 * asset.evaluate(None, body.pose)[0] @ body.rotation.T + np.array([0.3, -1.2, 0.02])
    body.landmarks_canonical = asset.landmarks_of(body.vertices)
    jac = PosedJacobians(asset)
    moved = apply_offsets(corrected_asset, jac, body.shape, body.pose, body.rotation, body.scale, body.landmarks_canonical,
                          SurfaceQuery(body.vertices, asset.faces.astype(np.int64), 1))
    err = np.linalg.norm(moved - body.vertices[target_ids], axis=1)
    corrected = ~np.isin(names, SCAN_FOUND)
    assert np.median(err[corrected]) < 0.0005 and err[corrected].max() < 0.0015, err  # within 1.5 mm of 6-12 mm moves
    assert np.allclose(moved[~corrected], body.landmarks_canonical[~corrected], atol=1e-4)  # tips stay (on the surface)
    assert np.median(np.linalg.norm(moved - body.landmarks_canonical, axis=1)[corrected]) > 0.006


def test_mean_offsets_recovers_a_bias_shared_by_differently_placed_bodies(asset):
    """Hand-placed = fitted + the same rest-frame bias on three bodies of other shapes, poses, headings and
    sizes: the mean offset is that bias (tips zero), whatever the placement; a missing landmark is skipped."""
    rng = np.random.default_rng(5)
    names = [str(n) for n in asset.landmark_names]
    bias = rng.normal(scale=0.004, size=(len(names), 3))
    jac = PosedJacobians(asset)
    pairs = []
    for heading, scale in ((0.0, 1.0), (-75.0, 0.93), (181.0, 1.1)):
        body = _posed(asset, rng, heading, scale)
        frames = landmark_frames(asset, jac, body.shape, body.pose, body.rotation)
        hand = body.landmarks_canonical + scale * np.einsum("lab,lb->la", frames, bias)
        pairs.append((body, hand))
    pairs[1][1][names.index("omphalion")] = np.nan  # a landmark missing on one scan
    per_scan = np.stack([scan_offsets(asset, jac, body, hand) for body, hand in pairs])
    mean = mean_offsets(names, per_scan)
    expected = np.where(np.isin(names, SCAN_FOUND)[:, None], 0.0, bias)
    assert np.abs(mean - expected).max() < 1e-9
    assert per_scan.shape == (3, len(names), 3) and np.isnan(per_scan[1, names.index("omphalion")]).all()
    # the frames really turn with the body: in canonical axes the three offsets differ by centimetres' worth
    world = [hand - body.landmarks_canonical for body, hand in pairs]
    assert np.abs(world[0] - world[2]).max() > 0.002


def test_no_offsets_leave_the_landmarks_alone(asset):
    body = _posed(asset, np.random.default_rng(1), 30.0, 1.0)
    out = apply_offsets(asset, PosedJacobians(asset), body.shape, body.pose, body.rotation, 1.0, body.landmarks_canonical,
                        SurfaceQuery(body.vertices, asset.faces.astype(np.int64), 1))
    assert asset.landmark_offsets is None and np.array_equal(out, body.landmarks_canonical)
    assert np.array_equal(asset.landmark_offset_array, np.zeros((len(asset.landmark_names), 3)))


def test_training_choice_spreads_evenly():
    ids = [f"s{i:03d}" for i in range(100)]
    chosen = training_choice(ids, 10)
    assert len(chosen) == 10 and chosen[0] == "s000" and chosen[-1] == "s099"
    assert training_choice(ids[:5], 40) == ids[:5] and training_choice(ids, 0) == []
    split = folds(chosen, 3)
    assert [len(f) for f in split] == [4, 3, 3] and sorted(sum(split, [])) == chosen
    assert folds(ids[:2], 5) == [["s000"], ["s001"]] and folds(ids[:4], 1) == [ids[:4]]


@pytest.mark.parametrize("suffix", ["npz", "usda", "usdc"])
def test_offsets_round_trip_and_version(asset, tmp_path, suffix):
    offsets = np.random.default_rng(0).normal(scale=0.003, size=(len(asset.landmark_names), 3)).astype(np.float32)
    with_offsets = dataclasses.replace(asset, landmark_offsets=offsets)
    back = load_asset(save_asset(with_offsets, tmp_path / f"b.{suffix}"))
    assert back.landmark_offsets.dtype == np.float32 and np.array_equal(back.landmark_offsets, offsets)
    assert back.metadata["format_version"] == "1.1"
    plain = load_asset(save_asset(asset, tmp_path / f"a.{suffix}"))  # without the field: format 1.0, unchanged
    assert plain.landmark_offsets is None and plain.metadata["format_version"] == "1.0"
    assert plain.metadata["checksum"] == asset.metadata["checksum"]
    assert back.metadata["checksum"] != plain.metadata["checksum"]  # the offsets are part of the content


def test_bad_offsets_are_refused(asset, tmp_path):
    L = len(asset.landmark_names)
    with pytest.raises(AssetError, match=r"landmark_offsets has shape \(24, 3\), expected \(25, 3\)"):
        write_npz(dataclasses.replace(asset, landmark_offsets=np.zeros((L - 1, 3), np.float32)), tmp_path / "a.npz")
    big = np.zeros((L, 3), np.float32)
    big[2] = (0.0, 0.0, 12.0)  # millimetres by mistake
    with pytest.raises(AssetError, match="landmark_offsets of 'omphalion' is 12 m"):
        write_npz(dataclasses.replace(asset, landmark_offsets=big), tmp_path / "b.npz")
    nan = np.zeros((L, 3), np.float32)
    nan[0, 0] = np.nan
    with pytest.raises(AssetError, match="landmark_offsets has 1 non-finite"):
        write_npz(dataclasses.replace(asset, landmark_offsets=nan), tmp_path / "c.npz")
    assert not any(tmp_path.iterdir())  # nothing written
    # an edited offset in a written file is a checksum mismatch
    path = write_npz(dataclasses.replace(asset, landmark_offsets=np.zeros((L, 3), np.float32)), tmp_path / "d.npz")
    arrays, meta = read_npz_arrays(path)
    arrays["landmark_offsets"] = arrays["landmark_offsets"] + np.float32(0.001)
    arrays["metadata"] = np.asarray(__import__("json").dumps(meta))
    np.savez(tmp_path / "e.npz", **arrays)
    with pytest.raises(AssetError, match="checksum mismatch"):
        load_asset(tmp_path / "e.npz")
    assert set(asset_arrays(asset)) == set(asset_arrays(load_asset(path))) - {"landmark_offsets"}
