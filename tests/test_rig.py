"""The rig: skeleton table, joint rules and sections, the joint regressor, posture normalisation, skin weights."""

from __future__ import annotations

import dataclasses

import igl
import numpy as np
import pytest
import trimesh

from formats import load_asset
from formats.sections import MeshSections
from shapemodel import evaluation, posture as ps, skeleton as sk
from shapemodel.joints import fit_regressor, regressor_matrix, rule_joints
from shapemodel.pca import fit_pca
from shapemodel.skinning import heat_weights

REQUIRED = ("pelvis", "spine", "neck", "head", "shoulder_l", "shoulder_r", "elbow_l", "elbow_r", "wrist_l",
            "wrist_r", "hip_l", "hip_r", "knee_l", "knee_r", "ankle_l", "ankle_r")


@pytest.fixture(scope="module")
def asset():
    return load_asset("default")


def asset_marks(asset) -> ps.SurfacePoints:
    return ps.SurfacePoints(tuple(str(n) for n in asset.landmark_names), asset.faces.astype(np.int64),
                            asset.landmark_faces.astype(np.int64), asset.landmark_barycentrics.astype(np.float64))


def dense(idx, w, J):
    out = np.zeros((len(idx), J))
    np.add.at(out, (np.arange(len(idx))[:, None], idx), w)
    return out


# ----------------------------------------------------------------------------- skeleton
def test_skeleton_table():
    assert set(REQUIRED) <= set(sk.JOINT_NAMES)
    assert sk.JOINT_PARENTS[0] == -1 and all(0 <= p < j for j, p in enumerate(sk.JOINT_PARENTS) if j)
    assert np.array_equal(sk.MIRROR[sk.MIRROR], np.arange(len(sk.JOINT_NAMES)))
    assert all(sk.JOINT_NAMES[sk.MIRROR[sk.JOINT_NAMES.index("elbow_l")]] == "elbow_r" for _ in [0])
    limits = sk.dof_limits()
    assert limits.shape == (len(sk.JOINT_NAMES), 3, 2) and (limits[..., 0] <= limits[..., 1]).all()
    frame = sk.bone_frame(np.array([0.6, -0.1, -0.79]))
    assert np.allclose(frame.T @ frame, np.eye(3)) and np.linalg.det(frame) == pytest.approx(1.0)
    assert frame[:, 1] @ np.array([0.6, -0.1, -0.79]) / np.linalg.norm([0.6, -0.1, -0.79]) == pytest.approx(1.0)
    assert frame[:, 2] @ sk.FORWARD > 0.9  # local z as close to the subject's forward as the bone allows


# ----------------------------------------------------------------------------- sections
def test_section_of_a_cylinder_gives_its_centre_area_and_girth():
    r = 0.05
    cyl = trimesh.creation.cylinder(radius=r, height=0.4, sections=128)
    cyl.apply_translation([0.1, -0.2, 0.3])
    cut = MeshSections(cyl.faces)
    for normal in ([0, 0, 1.0], [0.2, 0.1, 1.0]):
        loop = cut.loop(cyl.vertices, np.array([0.1, -0.2, 0.3]), np.array(normal), np.array([0.1, -0.2, 0.3]))
        assert np.linalg.norm(loop.centroid - [0.1, -0.2, 0.3]) < 1e-6
        if normal[0] == 0:
            assert loop.area == pytest.approx(np.pi * r * r, rel=1e-3)
            assert loop.girth == pytest.approx(2 * np.pi * r, rel=1e-3)
    with pytest.raises(ValueError, match="misses"):
        cut.centroid(cyl.vertices, np.array([0.0, 0.0, 5.0]), np.array([0, 0, 1.0]), np.zeros(3))


def test_section_picks_the_outer_loop_around_the_hint_not_an_inner_cavity_or_a_neighbour():
    outer = trimesh.creation.cylinder(radius=0.10, height=0.4, sections=96)
    inner = trimesh.creation.cylinder(radius=0.03, height=0.3, sections=48)
    inner.apply_translation([0.02, 0.0, 0.0])
    inner.invert()  # a cavity: its faces point inwards
    arm = trimesh.creation.cylinder(radius=0.04, height=0.4, sections=48)
    arm.apply_translation([0.3, 0.0, 0.0])
    body = trimesh.util.concatenate([outer, inner, arm])
    cut = MeshSections(body.faces)
    origin, up = np.zeros(3), np.array([0.0, 0.0, 1.0])
    torso = cut.loop(body.vertices, origin, up, np.array([0.0, 0.05, 0.0]))
    assert torso.area == pytest.approx(np.pi * 0.1**2, rel=1e-2) and np.linalg.norm(torso.centroid) < 1e-4
    limb = cut.loop(body.vertices, origin, up, np.array([0.31, 0.0, 0.0]))
    assert np.linalg.norm(limb.centroid - [0.3, 0.0, 0.0]) < 1e-4


def test_rule_joints_lie_inside_a_real_body_in_anatomical_order(dev_scans):
    with np.load(dev_scans / "gt" / "dev003.npz", allow_pickle=False) as gt:
        v = gt["vertices"].astype(np.float64) / 1000.0
        f = gt["faces"].astype(np.int64)
        marks = {str(n): v[i] for n, i in zip(gt["landmark_names"], gt["landmark_vertex"])}
    joints, ends = rule_joints(v, f, marks)
    winding = igl.winding_number(v, f, joints)
    # (the ground-truth head has a nasal cavity around the centre of its nose-tip section: checked below)
    inside = {n: w > 0.5 for n, w in zip(sk.JOINT_NAMES, winding) if n != "head"}
    assert all(inside.values()), f"joints outside the body: {[n for n, i in inside.items() if not i]}"
    head = joints[sk.JOINT_NAMES.index("head")]
    assert marks["pronasale"][1] + 0.03 < head[1] < marks["cervicale"][1] - 0.03  # between face and nape
    assert abs(head[0] - (marks["pronasale"][0] + marks["cervicale"][0]) / 2) < 0.02
    z = dict(zip(sk.JOINT_NAMES, joints[:, 2]))
    x = dict(zip(sk.JOINT_NAMES, joints[:, 0]))
    assert z["head"] > z["neck"] > z["chest"] > z["spine"] > z["pelvis"]
    for s in "lr":
        assert z[f"shoulder_{s}"] > z[f"elbow_{s}"] > z[f"wrist_{s}"]
        assert z[f"hip_{s}"] > z[f"knee_{s}"] > z[f"ankle_{s}"]
    for name in ("shoulder", "elbow", "wrist", "hip", "knee", "ankle"):
        assert x[f"{name}_l"] > x[f"{name}_r"]  # the subject's left is +X
    assert ends["head"][2] > z["head"] and ends["ankle_l"][1] < joints[sk.JOINT_NAMES.index("ankle_l"), 1]


# ----------------------------------------------------------------------------- regressor
def test_regressor_reproduces_the_rule_joints_on_unseen_shapes(asset):
    marks = asset_marks(asset)
    rules = ps.RuleJoints(marks)
    rng = np.random.default_rng(4)
    shapes = asset.shaped_vertices(rng.standard_normal((26, asset.n_components)))
    targets = np.stack([rules(v)[0] for v in shapes])
    indptr, indices, weights = fit_regressor(shapes[:20], targets[:20])
    R = regressor_matrix(indptr, indices, weights, asset.n_vertices)
    assert (weights >= 0).all() and np.allclose(np.add.reduceat(weights, indptr[:-1]), 1.0, atol=1e-5)
    assert np.diff(indptr).max() <= 200  # sparse: a few dozen vertices per joint
    err_mm = 1000.0 * np.linalg.norm(np.stack([R @ v for v in shapes[20:]]) - targets[20:], axis=-1)
    assert err_mm.mean() < 3.0 and err_mm.max() < 15.0


# ----------------------------------------------------------------------------- posture
def test_unpose_is_the_exact_inverse_of_linear_blend_skinning(asset):
    rng = np.random.default_rng(0)
    v = asset.mean_vertices.astype(np.float64)
    rest_joints = asset.joints_of(v)
    W = evaluation.dense_skin_weights(asset)
    q = np.stack([ps.rodrigues(rng.normal(scale=0.3, size=3)) for _ in sk.JOINT_NAMES])
    posed_joints = np.empty_like(rest_joints)
    for j, p in enumerate(sk.JOINT_PARENTS):
        posed_joints[j] = rest_joints[j] if p < 0 else posed_joints[p] + q[p] @ (rest_joints[j] - rest_joints[p])
    blended = np.einsum("kj,jxy->kxy", W, q)
    offset = W @ (posed_joints - np.einsum("jxy,jy->jx", q, rest_joints))
    x = np.einsum("kxy,ky->kx", blended, v) + offset
    back, back_joints = ps.unpose(x, posed_joints, q, W)
    assert np.abs(back - v).max() < 1e-9 and np.abs(back_joints - rest_joints).max() < 1e-12


def rest_of(asset, shape: np.ndarray) -> ps.RestPosture:
    """The asset's own rest posture, with its skin weights, around the shape (k, 3)."""
    reg = ps.RegressorJoints(asset.joint_regressor, asset_marks(asset))
    j, t = reg(shape)
    config = ps.PostureConfig(straighten=(), symmetric=False)
    return ps.rest_posture(shape, asset.faces, j, t, sk.bone_directions(j, t)[None], config,
                           weights=evaluation.dense_skin_weights(asset))


def test_normalise_posture_recovers_the_rest_shape_of_a_posed_body(asset):
    rng = np.random.default_rng(2)
    b = rng.standard_normal(asset.n_components)
    rest_shape = asset.shaped_vertices(b)
    pose = rng.normal(scale=np.radians(6.0), size=(asset.n_joints, 3))
    pose[sk.JOINT_NAMES.index("elbow_l"), 0] = np.radians(35.0)
    pose[sk.JOINT_NAMES.index("shoulder_r"), 2] = np.radians(-15.0)
    posed, _ = asset.evaluate(shape=b, pose=pose)
    before = 1000 * np.linalg.norm(posed - rest_shape, axis=1).mean()
    reg = ps.RegressorJoints(asset.joint_regressor, asset_marks(asset))
    rest = rest_of(asset, rest_shape)
    config = ps.PostureConfig(max_iterations=8, tolerance_deg=0.01)
    coupling = ps.coupling_matrix(rest_shape, reg, rest, config)
    fit = ps.normalise_posture(posed, reg, rest, config, coupling=coupling)
    err = 1000 * np.linalg.norm(fit.vertices - rest_shape, axis=1)
    assert before > 20.0
    # what remains is the twist estimate of blended segments (no vertex moves rigidly with one joint)
    assert err.mean() < 2.5 and np.percentile(err, 99) < 10.0, (err.mean(), np.percentile(err, 99))
    assert fit.residual_deg < 0.1
    # the fitted rotations are the pose that was applied (elbow flexion within 1.5 degrees)
    fitted = ps.local_pose(fit.rotations, asset.joint_orientations.astype(np.float64))
    e = sk.JOINT_NAMES.index("elbow_l")
    assert np.degrees(np.linalg.norm(fitted[e] - pose[e])) < 1.5


def test_posture_normalisation_keeps_bone_directions_fixed_along_every_component(asset):
    """Shapes in varied postures: PCA of the raw shapes turns bones by many degrees along its components,
    PCA after normalise_set keeps every bone direction within 2 degrees from b = -3 to +3."""
    rng = np.random.default_rng(7)
    n = 24
    b = rng.standard_normal((n, asset.n_components))
    pose = np.zeros((n, asset.n_joints, 3))
    for name, axis, sd in (("shoulder_l", 2, 8), ("shoulder_r", 2, 8), ("elbow_l", 0, 10), ("elbow_r", 0, 10),
                           ("neck", 0, 6), ("head", 1, 6), ("spine", 0, 4), ("hip_l", 2, 4), ("hip_r", 2, 4)):
        pose[:, sk.JOINT_NAMES.index(name), axis] = np.radians(sd) * rng.standard_normal(n)
    posed, _ = asset.evaluate(shape=b, pose=pose)
    marks = asset_marks(asset)
    raw = fit_pca(posed, n_components=8)
    reg = ps.RegressorJoints(asset.joint_regressor, marks)
    raw_drift = ps.bone_direction_drift(raw.mean, raw.basis, reg).max()
    pset = ps.normalise_set(posed, marks, ps.PostureConfig(straighten=()))
    assert not pset.failed and len(pset.shapes) == n
    model = fit_pca(pset.shapes, n_components=8)
    drift = ps.bone_direction_drift(model.mean, model.basis, pset.regressor_fn)
    assert raw_drift > 5.0
    assert drift.max() <= 2.0, drift.max(axis=1)


def test_drift_measures_a_component_that_turns_a_bone(asset):
    marks = asset_marks(asset)
    reg = ps.RegressorJoints(asset.joint_regressor, marks)
    mean = asset.mean_vertices.astype(np.float64)
    bent = np.zeros((asset.n_joints, 3))
    bent[sk.JOINT_NAMES.index("elbow_l"), 0] = np.radians(5.0)  # 5 degrees per "standard deviation"
    v, _ = asset.evaluate(pose=bent)
    drift = ps.bone_direction_drift(mean, (v - mean)[None], reg)
    e = sk.JOINT_NAMES.index("elbow_l")
    # a linear component extrapolates the 5 degree turn: each end at atan(3 sin 5 / (1 + 3 (cos 5 - 1))),
    # 29.6 degrees apart; the regressed joints, made of skinned vertices, follow the bone a little less
    assert 22.0 < drift[0, e] < 31.0
    # bones away from the left elbow do not move at all (the upper arm turns a little: its far end, the
    # regressed elbow centre, is made of vertices that partly follow the forearm)
    near = [e, sk.JOINT_NAMES.index("wrist_l"), sk.JOINT_NAMES.index("shoulder_l")]
    assert np.delete(drift[0], near).max() < 0.01 and drift[0, near[2]] < 5.0


# ----------------------------------------------------------------------------- skin weights
def test_skin_weights_are_smooth_and_keep_the_limbs_free_of_inverted_triangles(asset):
    v = asset.mean_vertices.astype(np.float64)
    marks = asset_marks(asset)
    joints, tips = ps.RegressorJoints(asset.joint_regressor, marks)(v)
    ends = {j: tips[j] for j in range(asset.n_joints) if sk.BONE_CHILD[j] < 0}
    counts, slopes = {}, {}
    e = np.unique(np.sort(asset.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    for length in (0.0, 1.0):
        idx, w = heat_weights(v, asset.faces, joints, sk.JOINT_PARENTS, ends, max_influences=4, smoothing=length)
        assert idx.shape == (asset.n_vertices, 4) and np.allclose(w.sum(axis=1), 1.0, atol=1e-6) and (w >= 0).all()
        assert not ((w > 0) & (w < 1e-4)).any()  # no influence too small for Blender to keep
        rigged = dataclasses.replace(asset, skin_joint_indices=idx, skin_joint_weights=w)
        result = evaluation.pose_inversions(rigged)
        counts[length] = sum(s["limb"] for p in result.values() for s in p.values())
        W = dense(idx, w, asset.n_joints)
        slope = np.abs(W[e[:, 0]] - W[e[:, 1]]).max(axis=1) / np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
        slopes[length] = np.percentile(slope, 99)  # weight change per metre along the surface
        # every limb segment is still driven by its own joint somewhere (the weights are not smeared away)
        for name in ("elbow_l", "knee_r", "shoulder_l", "hip_r"):
            assert W[:, sk.JOINT_NAMES.index(name)].max() > 0.85
    assert counts[1.0] == 0, counts
    assert counts[0.0] > 0, "the pose check should see the folds that unsmoothed bone heat makes"
    assert slopes[1.0] < 0.8 * slopes[0.0] and slopes[1.0] < 10.0, slopes
