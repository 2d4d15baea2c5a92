"""glTF export: counts, morph targets = components, the +Y-up conversion, a skin that reproduces
``BodyAsset.evaluate``, and the usual no-clobber / bad-input behaviour."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from formats import AssetError, OutputError, load_asset
from formats.axes import Y_UP_FROM_ASSET
from formats.gltf import read_glb, write_gltf
from statbody.cli import main as cli


@pytest.fixture(scope="module")
def asset():
    return load_asset("default")


@pytest.fixture(scope="module")
def glb(asset, tmp_path_factory):
    return write_gltf(asset, tmp_path_factory.mktemp("gltf") / "body.glb")


def test_counts_and_names(asset, glb):
    g = read_glb(glb)
    assert g["vertices"].shape == (asset.n_vertices, 3) and g["faces"].shape == asset.faces.shape
    assert np.array_equal(g["faces"], asset.faces)
    assert g["targets"].shape == (asset.n_components, asset.n_vertices, 3)
    assert g["target_names"] == [f"pc{i:02d}" for i in range(asset.n_components)]
    assert g["joint_names"] == [str(n) for n in asset.joint_names]
    assert np.array_equal(g["joint_parents"], asset.joint_parents)
    assert g["extras"]["statbody"]["checksum"] == asset.metadata["checksum"]
    # an independent reader agrees on the mesh
    scene = trimesh.load(glb, process=False)
    (mesh,) = scene.geometry.values()
    assert mesh.vertices.shape == (asset.n_vertices, 3) and mesh.faces.shape == asset.faces.shape


def test_mesh_and_morph_targets_reproduce_the_model(asset, glb):
    g = read_glb(glb)
    assert np.abs(g["vertices"] - asset.mean_vertices).max() < 1e-7
    sigma = np.sqrt(asset.variances)[:, None, None]
    assert np.abs(g["targets"] - sigma * asset.components).max() < 1e-6  # +1 sigma per target
    assert np.abs(g["targets"] / sigma - asset.components).max() < 1e-5
    b = np.array([1.5, -2.0, 0.7])
    v = g["vertices"] + np.tensordot(b, g["targets"][:3], 1)
    assert np.abs(v - asset.shaped_vertices(b)).max() < 1e-6


def test_file_is_y_up_facing_plus_z(asset, glb):
    import pygltflib

    doc = pygltflib.GLTF2().load_binary(str(glb))
    acc = doc.accessors[doc.meshes[0].primitives[0].attributes.POSITION]
    lo, hi = np.array(acc.min), np.array(acc.max)
    stature = asset.mean_vertices[:, 2].max() - asset.mean_vertices[:, 2].min()
    assert hi[1] - lo[1] == pytest.approx(stature, abs=1e-6)  # height along +Y
    raw = asset.mean_vertices.astype(np.float64) @ Y_UP_FROM_ASSET.T
    lm = dict(zip(asset.landmark_names, asset.landmarks_of(raw)))
    assert lm["toe_tip_l"][2] > lm["heel_l"][2] + 0.1  # the front faces +Z
    assert lm["vertex"][1] > lm["heel_l"][1] + 1.0  # the head is up
    assert lm["acromion_l"][0] > lm["acromion_r"][0]  # subject's left is +X


def test_skin_reproduces_evaluate(asset, glb):
    """Animate the glTF joint nodes as an engine would (rotate each node in its own frame) and skin."""
    g = read_glb(glb)
    assert np.abs(g["joint_world"] @ g["inverse_bind"] - np.eye(4)).max() < 1e-5
    rng = np.random.default_rng(5)
    pose = rng.normal(0, 0.4, (asset.n_joints, 3))
    local = np.linalg.inv(g["joint_world"][np.maximum(asset.joint_parents, 0)]) @ g["joint_world"]
    local[0] = g["joint_world"][0]
    rot = np.tile(np.eye(4), (asset.n_joints, 1, 1))
    rot[:, :3, :3] = Rotation.from_rotvec(pose).as_matrix()
    world = np.empty_like(local)
    for j in range(asset.n_joints):
        m = local[j] @ rot[j]
        world[j] = m if asset.joint_parents[j] < 0 else world[asset.joint_parents[j]] @ m
    skin = world @ g["inverse_bind"]  # (J, 4, 4)
    w = np.zeros((asset.n_vertices, asset.n_joints))
    np.add.at(w, (np.arange(asset.n_vertices)[:, None], g["joint_indices"]), g["joint_weights"])
    assert np.abs(w.sum(axis=1) - 1).max() < 1e-6
    blended = np.einsum("kj,jxy->kxy", w, skin)
    v = np.einsum("kxy,ky->kx", blended[:, :3, :3], g["vertices"]) + blended[:, :3, 3]
    expected, _ = asset.evaluate(pose=pose)
    assert np.abs(v - expected).max() < 1e-5


def test_khronos_validator_finds_nothing(glb):
    """The reference glTF validator (npm package gltf-validator), when it is installed."""
    node = shutil.which("node")
    if node is None or subprocess.run([node, "-e", "require.resolve('gltf-validator')"], capture_output=True).returncode:
        pytest.skip("node with the npm package gltf-validator is not installed")
    script = ("const v=require('gltf-validator');const fs=require('fs');"
              "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1])))"
              ".then(r=>console.log(JSON.stringify(r.issues)))")
    out = subprocess.run([node, "-e", script, str(glb)], capture_output=True, text=True, check=True, timeout=120)
    issues = json.loads(out.stdout)
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]


def test_no_clobber_bad_suffix_and_corrupt_input(asset, glb, tmp_path):
    before = glb.read_bytes()
    with pytest.raises(OutputError, match="already exists"):
        write_gltf(asset, glb)
    assert glb.read_bytes() == before
    with pytest.raises(ValueError, match=r"must end in \.glb"):
        write_gltf(asset, tmp_path / "body.gltf")
    with pytest.raises(OutputError, match="does not exist"):
        write_gltf(asset, tmp_path / "missing" / "body.glb")
    for i, data in enumerate([b"", b"glTF" + bytes(20), before[: len(before) // 2]]):
        bad = tmp_path / f"bad{i}.glb"
        bad.write_bytes(data)
        with pytest.raises(AssetError):
            read_glb(bad)


def test_cli_export_gltf(tmp_path):
    out = tmp_path / "body.glb"
    assert cli(["export", "default", "--format", "gltf", "-o", str(out)]) == 0
    assert read_glb(Path(out))["vertices"].shape[1] == 3
