"""BodyAsset: shape blending, joint regression and linear blend skinning against independent references."""

import numpy as np
import pytest

from formats import load_asset, rodrigues


@pytest.fixture(scope="module")
def asset():
    return load_asset("default")


def test_default_asset_is_a_plausible_adult(asset):
    v = asset.mean_vertices
    stature = v[:, 2].max() - v[:, 2].min()
    assert 1.45 < stature < 1.95, stature
    assert abs(v[:, 2].min()) < 0.02  # stands on z = 0
    assert 2000 <= asset.n_vertices <= 8000
    # subject faces -Y: the nose (pronasale) is the front-most landmark region
    lm = dict(zip(asset.landmark_names, asset.landmarks_of(v)))
    assert lm["pronasale"][1] < lm["cervicale"][1] - 0.05
    assert lm["acromion_l"][0] > lm["acromion_r"][0] + 0.2  # subject's left is +X


def test_rodrigues_matches_closed_form():
    rng = np.random.default_rng(0)
    aa = rng.normal(size=(50, 3))
    R = rodrigues(aa)
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    # R rotates vectors orthogonal to the axis by the angle and fixes the axis
    axis = aa / np.linalg.norm(aa, axis=1, keepdims=True)
    assert np.allclose(np.einsum("nij,nj->ni", R, axis), axis, atol=1e-12)
    ortho = np.cross(axis, rng.normal(size=(50, 3)))
    ortho /= np.linalg.norm(ortho, axis=1, keepdims=True)
    cosang = np.einsum("ni,ni->n", np.einsum("nij,nj->ni", R, ortho), ortho)
    assert np.allclose(cosang, np.cos(np.linalg.norm(aa, axis=1)), atol=1e-12)
    assert np.allclose(rodrigues(np.zeros(3)), np.eye(3))


def test_shape_blend_is_mean_plus_sigma_components(asset):
    b = np.zeros(asset.n_components)
    b[2] = 1.5
    v = asset.shaped_vertices(b)
    expected = asset.mean_vertices + 1.5 * np.sqrt(asset.variances[2]) * asset.components[2]
    assert np.abs(v - expected).max() < 1e-6
    c = asset.components.reshape(asset.n_components, -1).astype(np.float64)
    assert np.abs(c @ c.T - np.eye(asset.n_components)).max() <= 1e-5


def test_rest_evaluation_returns_mean_and_regressed_joints(asset):
    v, j = asset.evaluate()
    assert np.abs(v - asset.mean_vertices).max() < 1e-6
    dense = asset.joint_regressor.toarray()
    assert np.allclose(j, dense @ asset.mean_vertices.astype(np.float64), atol=1e-9)


def test_batched_evaluation_equals_single(asset):
    rng = np.random.default_rng(1)
    B = 5
    shape = rng.normal(size=(B, asset.n_components))
    pose = rng.normal(scale=0.3, size=(B, asset.n_joints, 3))
    trans = rng.normal(size=(B, 3))
    vb, jb = asset.evaluate(shape, pose, trans)
    assert vb.shape == (B, asset.n_vertices, 3) and jb.shape == (B, asset.n_joints, 3)
    for i in range(B):
        v, j = asset.evaluate(shape[i], pose[i], trans[i])
        assert np.abs(v - vb[i]).max() < 1e-12
        assert np.abs(j - jb[i]).max() < 1e-12


def test_root_rotation_moves_body_rigidly(asset):
    pose = np.zeros((asset.n_joints, 3))
    pose[0] = [0.2, -0.4, 0.9]
    t = np.array([0.5, -1.0, 0.1])
    v, j = asset.evaluate(pose=pose, translation=t)
    v0, j0 = asset.evaluate()
    O = asset.rest_frames[0]
    R = O @ rodrigues(pose[0]) @ O.T
    expected = (v0 - j0[0]) @ R.T + j0[0] + t
    assert np.abs(v - expected).max() < 1e-6  # float32 skin weights sum to 1 within ~1e-7
    assert np.abs(j - ((j0 - j0[0]) @ R.T + j0[0] + t)).max() < 1e-9


def test_lbs_matches_per_vertex_reference(asset):
    """Independent reference: explicit chain of 4x4 transforms per joint, per vertex weighted sum."""
    rng = np.random.default_rng(2)
    pose = rng.normal(scale=0.4, size=(asset.n_joints, 3))
    shape = rng.normal(size=asset.n_components)
    v, j = asset.evaluate(shape, pose)
    rest = asset.shaped_vertices(shape)
    jr = asset.joint_regressor.toarray() @ rest
    G = []
    for k in range(asset.n_joints):
        O = asset.rest_frames[k]
        local = np.eye(4)
        local[:3, :3] = O @ rodrigues(pose[k]) @ O.T
        p = asset.joint_parents[k]
        local[:3, 3] = jr[k] - (jr[p] if p >= 0 else 0)
        G.append(local if p < 0 else G[p] @ local)
    A = []
    for k in range(asset.n_joints):
        back = np.eye(4)
        back[:3, 3] = -jr[k]
        A.append(G[k] @ back)
    for vid in rng.choice(asset.n_vertices, 25, replace=False):
        T = sum(w * A[i] for i, w in zip(asset.skin_joint_indices[vid], asset.skin_joint_weights[vid]))
        ref = (T @ np.append(rest[vid], 1.0))[:3]
        assert np.abs(ref - v[vid]).max() < 1e-9
    assert np.abs(np.stack([g[:3, 3] for g in G]) - j).max() < 1e-9


def test_elbow_flexion_moves_only_the_arm(asset):
    e = asset.joint_index("elbow_l")
    pose = np.zeros((asset.n_joints, 3))
    pose[e, 0] = np.deg2rad(90)
    v, j = asset.evaluate(pose=pose)
    v0, j0 = asset.evaluate()
    moved = np.linalg.norm(v - v0, axis=1) > 1e-3
    w = asset.skin_weight_matrix.toarray()
    # vertices that depend on the elbow or its children move; vertices with no weight there do not
    chain = [e] + [k for k in range(asset.n_joints) if asset.joint_parents[k] == e]
    chain += [k for k in range(asset.n_joints) if asset.joint_parents[k] in chain[1:]]
    influenced = w[:, chain].sum(axis=1)
    assert not moved[influenced < 1e-6].any()
    assert moved[influenced > 0.5].all()
    # the forearm turns by 90 degrees onto the elbow's local +z, which points forward (-Y)
    wr = asset.joint_index("wrist_l")
    before, after = j0[wr] - j0[e], j[wr] - j[e]
    assert abs(np.linalg.norm(after) - np.linalg.norm(before)) < 1e-9
    assert abs(before @ after) < 1e-6 * (before @ before)
    z = asset.rest_frames[e][:, 2]
    assert np.allclose(after / np.linalg.norm(after), z, atol=1e-5)
    assert z[1] < -0.3
