"""The USD, USD animation, BVH and glTF exports, imported into real Blender (the ``bpy`` module).

Blender runs in a subprocess (``tests/blender_check.py``: importing open3d before bpy in one process
breaks bpy); it dumps what it imported and the assertions here compare that with ``BodyAsset``.
Skipped only when ``bpy`` is not installed.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from formats import load_asset
from formats.bvh import write_bvh
from formats.gltf import write_gltf
from formats.usd import bind_matrices, write_usd, write_usd_animation

pytestmark = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy (Blender as a Python module) is not installed")

SCRIPT = Path(__file__).with_name("blender_check.py")
FPS = 30
BLENDER_MIN_WEIGHT = 1e-5
# elbow flexion 90 deg (local x), then a whole-body pose: root turn, shoulder, knee, neck
POSES = [
    {"elbow_l": [np.pi / 2, 0.0, 0.0]},
    {"pelvis": [0.0, 0.0, 0.6], "shoulder_r": [0.3, -0.5, 0.8], "knee_l": [1.2, 0.0, 0.0], "neck": [0.2, 0.1, -0.3]},
]


def pose_array(asset, pose: dict) -> np.ndarray:
    theta = np.zeros((asset.n_joints, 3))
    for name, aa in pose.items():
        theta[asset.joint_index(name)] = aa
    return theta


@pytest.fixture(scope="module")
def blender(tmp_path_factory):
    asset = load_asset()
    d = tmp_path_factory.mktemp("blender")
    rng = np.random.default_rng(7)
    F = 6
    limits = asset.joint_dof_limits.astype(np.float64)
    poses = np.clip(rng.normal(0.0, 0.35, (F, asset.n_joints, 3)), limits[..., 0], limits[..., 1])
    translations = np.cumsum(rng.normal(0.0, 0.05, (F, 3)), axis=0)
    shapes = rng.normal(0.0, 1.0, (F, asset.n_components))
    bvh_shape = shapes[0]
    write_usd(asset, d / "body.usda")
    write_usd_animation(asset, d / "motion.usda", translations, poses, shapes, FPS)
    write_bvh(asset, d / "motion.bvh", poses, translations, bvh_shape, FPS)
    write_gltf(asset, d / "body.glb")
    request = {
        "out": str(d / "dump.npz"), "usd": str(d / "body.usda"), "poses": POSES,
        "usd_animation": str(d / "motion.usda"), "bvh": str(d / "motion.bvh"), "gltf": str(d / "body.glb"), "frames": F,
    }
    (d / "request.json").write_text(json.dumps(request))
    proc = subprocess.run([sys.executable, str(SCRIPT), str(d / "request.json")], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"Blender check failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    with np.load(d / "dump.npz", allow_pickle=False) as z:
        dump = {k: z[k] for k in z.files}
    motion = {"poses": poses, "translations": translations, "shapes": shapes, "bvh_shape": bvh_shape}
    return asset, dump, motion


def canonical_faces(faces: np.ndarray) -> set:
    """Triangles as tuples rotated to start at their smallest index (orientation kept)."""
    f = np.asarray(faces)
    shift = f.argmin(axis=1)
    rolled = np.stack([f[np.arange(len(f)), (shift + i) % 3] for i in range(3)], axis=1)
    return set(map(tuple, rolled.tolist()))


def test_one_mesh_with_the_asset_topology(blender):
    asset, d, _ = blender
    assert int(d["usd_n_meshes"]) == 1 and int(d["usd_n_armatures"]) == 1
    assert int(d["n_vertices"]) == asset.n_vertices and int(d["n_faces"]) == len(asset.faces)
    assert (d["face_sizes"] == 3).all()
    assert canonical_faces(d["face_loops"].reshape(-1, 3)) == canonical_faces(asset.faces)
    assert np.abs(d["rest_vertices"] - asset.mean_vertices).max() < 1e-6
    assert "ARMATURE" in list(d["modifiers"])


def test_armature_has_every_joint_with_its_parent_and_rest_frame(blender):
    asset, d, _ = blender
    names = [str(x) for x in d["bone_names"]]
    assert sorted(names) == sorted(str(x) for x in asset.joint_names)
    parent_of = dict(zip(names, (str(x) for x in d["bone_parents"])))
    for j, name in enumerate(asset.joint_names):
        p = asset.joint_parents[j]
        assert parent_of[str(name)] == ("" if p < 0 else str(asset.joint_names[p])), name
    bind = bind_matrices(asset.joint_orientations.astype(np.float64), asset.joints_of(asset.mean_vertices))
    rest = d["bone_rest"][[names.index(str(n)) for n in asset.joint_names]]
    assert np.abs(rest - bind).max() < 1e-5  # bones along the joint's local +Y, at the joint centre


def test_vertex_groups_carry_the_skin_weights(blender):
    asset, d, _ = blender
    groups = [str(x) for x in d["group_names"]]
    assert sorted(groups) == sorted(str(x) for x in asset.joint_names)
    w = d["group_weights"][:, [groups.index(str(n)) for n in asset.joint_names]]
    expected = asset.skin_weight_matrix.toarray()
    kept = expected >= BLENDER_MIN_WEIGHT  # Blender's importer drops smaller weights
    assert np.abs(w - expected)[kept].max() < 1e-6
    assert (w[~kept] == 0).all()


def test_shape_keys_are_plus_one_sigma_of_each_component(blender):
    asset, d, _ = blender
    assert [str(x) for x in d["shape_key_names"]] == ["Basis"] + [f"pc{i:02d}" for i in range(asset.n_components)]
    expected = asset.mean_vertices[None].astype(np.float64) + np.sqrt(asset.variances)[:, None, None] * asset.components
    err = np.abs(d["shape_key_vertices"] - expected).max()
    assert err < 1e-4, f"shape key at weight 1 is {err:.2e} m from mean + sqrt(lambda) e"
    assert err < 1e-6  # measured: float32 round-off


def test_eigenvalues_are_blender_properties(blender):
    asset, d, _ = blender
    props = json.loads(str(d["mesh_properties"]))
    for i in range(asset.n_components):
        assert props[f"pc{i:02d}_eigenvalue_m2"] == pytest.approx(asset.variances[i], rel=1e-12)
        assert props[f"pc{i:02d}_explained_variance_ratio"] == pytest.approx(asset.explained_variance_ratio[i], rel=1e-12)
    assert props["statbody_asset_version"] == asset.asset_version


def test_posing_bones_moves_vertices_like_evaluate(blender):
    asset, d, _ = blender
    for pose, blender_vertices in zip(POSES, d["posed_vertices"]):
        expected, _ = asset.evaluate(pose=pose_array(asset, pose))
        moved = np.linalg.norm(expected - asset.mean_vertices, axis=1).max()
        assert moved > 0.1, f"pose {pose} should move vertices (moved {moved:.3f} m)"
        err = np.abs(blender_vertices - expected).max()
        assert err < 1e-5, f"pose {pose}: Blender vertices are up to {err:.2e} m from BodyAsset.evaluate"


def test_usd_animation_plays_like_evaluate(blender):
    asset, d, m = blender
    verts, joints = asset.evaluate(m["shapes"], m["poses"], m["translations"])
    err = np.abs(d["anim_vertices"] - verts).max()
    assert err < 1e-5, f"animated mesh is up to {err:.2e} m from BodyAsset.evaluate"
    # the skeleton is bound at the last frame's shape: there the bones sit exactly on the joints
    names = [str(x) for x in d["anim_bone_names"]]
    heads = d["anim_heads"][-1][[names.index(str(n)) for n in asset.joint_names]]
    assert np.abs(heads - joints[-1]).max() < 1e-5


def test_bvh_imports_with_the_joint_motion_of_evaluate(blender):
    asset, d, m = blender
    names = [str(x) for x in d["bvh_bone_names"]]
    assert sorted(names) == sorted(str(x) for x in asset.joint_names)
    parent_of = dict(zip(names, (str(x) for x in d["bvh_bone_parents"])))
    for j, name in enumerate(asset.joint_names):
        p = asset.joint_parents[j]
        assert parent_of[str(name)] == ("" if p < 0 else str(asset.joint_names[p]))
    assert float(d["bvh_fps"]) == pytest.approx(FPS)
    order = [names.index(str(n)) for n in asset.joint_names]
    shapes = np.broadcast_to(m["bvh_shape"], m["shapes"].shape)
    _, joints = asset.evaluate(shapes, m["poses"], m["translations"])
    err = np.abs(d["bvh_heads"][:, order] - joints).max()
    assert err < 1e-5, f"BVH joints in Blender are up to {err:.2e} m from BodyAsset.evaluate"
    rest = asset.joints_of(asset.shaped_vertices(shapes))
    rot = asset.forward_kinematics(rest, m["poses"])[..., :3, :3]
    assert np.abs(d["bvh_rotations"][:, order] - rot).max() < 1e-5


def test_gltf_imports_with_mesh_skin_and_morph_targets(blender):
    asset, d, _ = blender
    assert int(d["gltf_n_vertices"]) == asset.n_vertices and int(d["gltf_n_faces"]) == len(asset.faces)
    # Blender's glTF importer converts glTF's +Y up back to +Z up: the body lands in the asset frame
    assert np.abs(d["gltf_rest_vertices"] - asset.mean_vertices).max() < 1e-6
    assert [str(x) for x in d["gltf_shape_key_names"]] == ["Basis"] + [f"pc{i:02d}" for i in range(asset.n_components)]
    expected = asset.mean_vertices[None].astype(np.float64) + np.sqrt(asset.variances)[:, None, None] * asset.components
    assert np.abs(d["gltf_shape_key_vertices"] - expected).max() < 1e-6
    names = [str(x) for x in d["gltf_bone_names"]]
    assert sorted(names) == sorted(str(x) for x in asset.joint_names)
    parent_of = dict(zip(names, (str(x) for x in d["gltf_bone_parents"])))
    for j, name in enumerate(asset.joint_names):
        p = asset.joint_parents[j]
        assert parent_of[str(name)] == ("" if p < 0 else str(asset.joint_names[p]))
    groups = [str(x) for x in d["gltf_group_names"]]
    w = d["gltf_group_weights"][:, [groups.index(str(n)) for n in asset.joint_names]]
    assert np.abs(w - asset.skin_weight_matrix.toarray()).max() < 1e-6
