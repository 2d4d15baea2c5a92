"""The statbody Blender add-on (statbody/blender): its zip, its numpy-only parts, and the add-on itself
installed and driven in headless Blender (the ``bpy`` module, in subprocesses run by
``tests/blender_addon_check.py``, which blocks scipy and the statbody packages as a real Blender would).

The Blender tests track ``../shared/sequences/dev-2cam`` (all 60 frames) for a real ``track.npz`` and
``motion.bvh``; they fail instead of skipping when ``STATBODY_REQUIRE_SHARED=1``.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import os
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import numpy as np
import pytest

import statbody
from formats import default_asset_path, load_asset
from formats.summary import validate_files
from formats.usd import write_usd
from statbody.blender.package import FORMATS_DIR, VENDORED, addon_members, write_addon_zip

from conftest import shared_path

HAS_BPY = importlib.util.find_spec("bpy") is not None
needs_bpy = pytest.mark.skipif(not HAS_BPY, reason="bpy (Blender as a Python module) is not installed")
CHECK = Path(__file__).with_name("blender_addon_check.py")
N_CASES = 20


@pytest.fixture(scope="module")
def asset():
    return load_asset()


@pytest.fixture(scope="module")
def addon_zip(tmp_path_factory) -> Path:
    return write_addon_zip(tmp_path_factory.mktemp("addon") / "statbody_blender.zip")


@pytest.fixture(scope="module")
def addon(addon_zip, tmp_path_factory):
    """The add-on package as unpacked from the zip, imported in this process (its numpy-only modules)."""
    root = tmp_path_factory.mktemp("unpacked")
    with zipfile.ZipFile(addon_zip) as zf:
        zf.extractall(root / "statbody_blender")
    sys.path.insert(0, str(root))
    try:
        yield importlib.import_module("statbody_blender")
    finally:
        sys.path.remove(str(root))


# ------------------------------------------------------------------------------------------ the zip
def test_zip_is_a_blender_extension_with_the_statbody_version(addon_zip):
    with zipfile.ZipFile(addon_zip) as zf:
        names = zf.namelist()
        manifest = tomllib.loads(zf.read("blender_manifest.toml").decode())
        for name in VENDORED:  # the bundled reader is formats itself, byte for byte
            assert zf.read(f"vendor/formats/{name}") == (FORMATS_DIR / name).read_bytes()
    assert manifest["schema_version"] == "1.0.0" and manifest["type"] == "add-on"
    assert manifest["id"] == "statbody_blender" and manifest["version"] == statbody.__version__
    assert manifest["blender_version_min"] == "4.2.0"
    assert {"__init__.py", "rig.py", "ui.py", "motion.py", "vendor/formats/measure.py"} <= set(names)
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")]


def test_zip_is_reproducible_and_never_overwritten(tmp_path):
    from statbody.cli import main

    out = tmp_path / "addon.zip"
    assert main(["blender-addon", "-o", str(out)]) == 0
    first = out.read_bytes()
    assert main(["blender-addon", "-o", str(out)]) == 2  # exists: refused
    assert main(["blender-addon", "-o", str(out), "--overwrite"]) == 0
    assert out.read_bytes() == first
    assert set(zipfile.ZipFile(out).namelist()) == set(addon_members())


def test_formats_reads_and_evaluates_without_scipy(asset, tmp_path):
    """Blender has numpy but no scipy: formats' npz reader, validation and BodyAsset run without it and
    give the same numbers as with scipy's sparse matrices."""
    rng = np.random.default_rng(0)
    shape, pose = rng.uniform(-3, 3, (4, asset.n_components)), rng.normal(0, 0.4, (4, asset.n_joints, 3))
    np.savez(tmp_path / "in.npz", shape=shape, pose=pose)
    code = f"""
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] == 'scipy':
            raise ImportError('no scipy')
sys.meta_path.insert(0, Block())
import numpy as np
from formats.npz import read_npz
a = read_npz({str(default_asset_path())!r})
assert isinstance(a.joint_regressor, np.ndarray) and 'scipy' not in sys.modules
z = np.load({str(tmp_path / 'in.npz')!r})
v, j = a.evaluate(z['shape'], z['pose'])
np.savez({str(tmp_path / 'out.npz')!r}, v=v, j=j)
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    v, j = asset.evaluate(shape, pose)
    with np.load(tmp_path / "out.npz") as z:
        assert np.abs(z["v"] - v).max() < 1e-12 and np.abs(z["j"] - j).max() < 1e-12


# ----------------------------------------------------------------------------- numpy-only add-on parts
def blender_pose(asset, locations, quaternions, bind_shape, shapes):
    """Vertices (F, k, 3) as Blender's armature deforms them (pose matrices from the bone channels, rest
    matrices at the bind shape, linear blend skinning of the shaped rest mesh)."""
    motion = importlib.import_module("statbody_blender.motion")
    rot = _quat_matrix(quaternions)
    basis = np.zeros(quaternions.shape[:2] + (4, 4))
    basis[..., :3, :3], basis[..., :3, 3], basis[..., 3, 3] = rot, locations, 1.0
    m = motion.rest_matrices(asset, asset.joints_of(asset.shaped_vertices(bind_shape)))
    P = np.zeros_like(basis)
    for j in range(asset.n_joints):
        p = asset.joint_parents[j]
        parent = np.eye(4) if p < 0 else P[:, p] @ np.linalg.inv(m[p])
        P[:, j] = parent @ m[j] @ basis[:, j]
    deform = P @ np.linalg.inv(m)
    w = asset.skin_weight_matrix.toarray()
    v = asset.shaped_vertices(shapes)
    vh = np.concatenate([v, np.ones(v.shape[:2] + (1,))], axis=-1)
    per_joint = np.einsum("fjab,fkb->fkja", deform[..., :3, :], vh)
    return np.einsum("kj,fkja->fka", w, per_joint)


def _quat_matrix(q):
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def test_bone_channels_reproduce_evaluate_with_per_frame_shapes(addon, asset):
    """The keyframes of an imported motion: Blender's pose formula with them gives BodyAsset.evaluate, also
    when every frame has its own shape (the bones rest on the bind shape's joints)."""
    motion = importlib.import_module("statbody_blender.motion")
    rng = np.random.default_rng(2)
    F = 6
    pose = rng.normal(0, 0.5, (F, asset.n_joints, 3))
    translation = rng.normal(0, 0.3, (F, 3))
    shapes = rng.uniform(-3, 3, (F, asset.n_components))
    m = motion.Motion(translation, pose, shapes, 30.0, "test")
    for bind in (shapes[-1], np.zeros(asset.n_components)):
        q, loc = motion.bone_channels(asset, m, shapes, bind)
        expected, _ = asset.evaluate(shapes, pose, translation)
        # 3e-8: evaluate adds the translation after skinning, Blender's bones carry it (float32 weights
        # sum to 1 within 1e-7)
        assert np.abs(blender_pose(asset, loc, q, bind, shapes) - expected).max() < 1e-6
    q, loc = motion.bone_channels(asset, m, np.broadcast_to(shapes[-1], shapes.shape), shapes[-1])
    assert np.abs(loc[:, 1:]).max() < 1e-12  # one shape: only the root moves (the translation)
    assert (np.einsum("fjc,fjc->fj", q[1:], q[:-1]) >= 0).all()  # continuous quaternions


def test_quaternion_conversions_round_trip(addon):
    motion = importlib.import_module("statbody_blender.motion")
    rng = np.random.default_rng(3)
    aa = rng.normal(0, 1.5, (500, 3))
    aa[:5] = [[np.pi, 0, 0], [0, -np.pi + 1e-9, 0], [0, 0, 0], [1e-13, 0, 0], [0, 2.9, 1.2]]
    q = motion.axis_angle_to_quaternion(aa)
    r1, r2 = _quat_matrix(q), _quat_matrix(motion.matrix_to_quaternion(_quat_matrix(q)))
    assert np.abs(r1 - r2).max() < 1e-9
    back = motion.quaternion_to_axis_angle(q)
    assert np.abs(_quat_matrix(motion.axis_angle_to_quaternion(back)) - r1).max() < 1e-9
    assert motion.frame_rate(0.03333333, "0.03333333") == 30.0 and motion.frame_rate(1 / 29.97, "0.033366700") != 30.0
    assert motion.frame_rate(0.03336667, "0.03336667") == pytest.approx(30000 / 1001, rel=1e-15)
    assert motion.frame_rate(0.04, "0.04") == 25.0 and motion.frame_rate(0.0123, "0.012300000") == pytest.approx(1 / 0.0123)
    assert motion.scene_rate(30.0) == (30, 1.0)
    fps, base = motion.scene_rate(29.97)
    assert fps / base == pytest.approx(29.97, rel=1e-12)


def test_bad_track_files_are_named(addon, asset, tmp_path):
    motion = importlib.import_module("statbody_blender.motion")
    AssetError = importlib.import_module("statbody_blender.vendor.formats.validate").AssetError
    F, J = 3, asset.n_joints
    good = dict(pose=np.zeros((F, J, 3)), translation=np.zeros((F, 3)), shape=np.zeros((F, 4)), capture_fps=np.float64(25))
    cases = {
        "wrong_joints": (dict(good, pose=np.zeros((F, 5, 3))), f"pose has shape (3, 5, 3), expected (frames, {J}, 3)"),
        "nan": (dict(good, translation=np.full((F, 3), np.nan)), "translation has 9 NaN or inf value(s)"),
        "too_many_components": (dict(good, shape=np.zeros((F, 99))), "shape has shape (3, 99)"),
        "names": (dict(good, joint_names=np.array(["a"] * J)), "joint_names"),
        "fps": (dict(good, capture_fps=np.float64(-1)), "capture_fps must be one positive number"),
        "foreign": ({"a": np.zeros(2)}, "missing field(s) pose, translation, shape, capture_fps"),
    }
    for name, (arrays, text) in cases.items():
        np.savez(tmp_path / f"{name}.npz", **arrays)
        with pytest.raises(AssetError, match=None) as info:
            motion.read_track(tmp_path / f"{name}.npz", asset)
        assert text in str(info.value) and f"{name}.npz" in str(info.value), (name, str(info.value))
    np.savez(tmp_path / "ok.npz", **good)
    m = motion.read_track(tmp_path / "ok.npz", asset)
    assert m.frames == F and m.fps == 25 and m.shape.shape == (F, asset.n_components)
    obj = tmp_path / "pickle.npz"
    np.savez(obj, pose=np.array([{"x": 1}], dtype=object), translation=np.zeros((1, 3)), shape=np.zeros((1, 1)), capture_fps=np.float64(1))
    with pytest.raises(AssetError, match="pickle"):
        motion.read_track(obj, asset)


# --------------------------------------------------------------------------------- Blender itself
@pytest.fixture(scope="module")
def dev_track(tmp_path_factory) -> Path:
    """track.npz and motion.bvh of ../shared/sequences/dev-2cam, every frame."""
    from tracking.sequence import TrackConfig, track_sequence

    seq = shared_path("sequences", "dev-2cam")
    out = tmp_path_factory.mktemp("track")
    track_sequence(seq, out, "default", TrackConfig(), overwrite=True, progress=False)
    return out


def run_check(request: dict, path: Path, user: Path) -> dict:
    path.write_text(json.dumps(request))
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(user))
    proc = subprocess.run([sys.executable, str(CHECK), str(path)], capture_output=True, text=True, timeout=900, env=env)
    assert proc.returncode == 0, f"Blender check failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    assert "Traceback" not in proc.stdout + proc.stderr, proc.stdout[-4000:] + proc.stderr[-4000:]
    with np.load(request["out"], allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def random_cases(asset, n: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    lim = asset.joint_dof_limits.astype(np.float64)
    cases = []
    for i in range(n):
        pose = np.clip(rng.normal(0, 0.5, (asset.n_joints, 3)), lim[..., 0], lim[..., 1])
        pose[0] = rng.normal(0, 0.8, 3)  # the whole body turned any way
        cases.append({"shape": rng.uniform(-3, 3, asset.n_components).tolist(), "pose": pose.tolist(),
                      "translation": rng.normal(0, 0.5, 3).tolist(), "shape_first": bool(i % 2)})
    return cases


def bad_files(d: Path, asset) -> tuple[list[str], list[str]]:
    raw = default_asset_path().read_bytes()
    (d / "truncated.npz").write_bytes(raw[: len(raw) // 2])
    (d / "not_a_zip.npz").write_bytes(b"statbody? no: just text\n" * 10)
    np.savez(d / "foreign.npz", weights=np.zeros((3, 3)))
    with np.load(default_asset_path()) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["mean_vertices"] = arrays["mean_vertices"] + np.float32(0.001)
    np.savez(d / "tampered.npz", **arrays)
    meta = json.loads(str(arrays["metadata"]))
    meta["format_version"] = "2.0"
    np.savez(d / "newer.npz", **dict(arrays, metadata=np.asarray(json.dumps(meta))))
    np.savez(d / "motion_wrong_joints.npz", pose=np.zeros((4, 5, 3)), translation=np.zeros((4, 3)), shape=np.zeros((4, 2)),
             capture_fps=np.float64(30))
    bodies = [str(d / n) for n in ("truncated.npz", "not_a_zip.npz", "foreign.npz", "tampered.npz", "newer.npz")]
    return bodies, [str(d / "motion_wrong_joints.npz"), str(default_asset_path())]


@pytest.fixture(scope="module")
def blender(asset, addon_zip, dev_track, tmp_path_factory):
    d = tmp_path_factory.mktemp("blender_addon")
    user = d / "blender-user"
    body_file = d / "body.npz"
    body_file.write_bytes(default_asset_path().read_bytes())
    cases = random_cases(asset, N_CASES, seed=11)
    bodies, motions = bad_files(d, asset)
    with np.load(dev_track / "track.npz") as z:
        bvh_shape = z["shape"][-1].tolist()
    write_usd(asset, d / "body.usda")
    main = run_check({"phase": "main", "usd": str(d / "body.usda"), "zip": str(addon_zip), "asset": str(body_file), "out": str(d / "main.npz"),
                      "cases": cases, "bad_files": bodies, "bad_motions": motions, "fbx": str(d / "body.fbx"),
                      "blend": str(d / "body.blend"), "track": str(dev_track / "track.npz"),
                      "bvh": str(dev_track / "motion.bvh"), "bvh_shape": bvh_shape}, d / "main.json", user)
    body_file.unlink()  # the saved .blend must not need the asset file
    reopen_shape = np.random.default_rng(5).uniform(-3, 3, asset.n_components).tolist()
    reopen = run_check({"phase": "reopen", "blend": str(d / "body.blend"), "shape": reopen_shape,
                        "out": str(d / "reopen.npz")}, d / "reopen.json", user)
    return {"main": main, "reopen": reopen, "cases": cases, "bodies": bodies, "motions": motions, "dir": d,
            "track": dev_track}


@needs_bpy
def test_zip_installs_and_registers_without_scipy(blender):
    m = blender["main"]
    assert str(m["install_result"]) == "FINISHED" and bool(m["addon_enabled"])
    assert bool(m["blocked_ok"])  # neither scipy nor statbody's own formats were imported
    assert str(m["import_result"]) == "FINISHED", str(m["import_error"])


@needs_bpy
def test_imported_body_is_the_asset(blender, asset):
    m = blender["main"]
    assert int(m["n_vertices"]) == asset.n_vertices and int(m["n_faces"]) == len(asset.faces)
    assert np.abs(m["rest_vertices"] - asset.mean_vertices).max() < 1e-6
    names = [str(x) for x in m["bone_names"]]
    parent_of = dict(zip(names, (str(x) for x in m["bone_parents"])))
    assert sorted(names) == sorted(str(x) for x in asset.joint_names)
    for j, name in enumerate(asset.joint_names):
        p = asset.joint_parents[j]
        assert parent_of[str(name)] == ("" if p < 0 else str(asset.joint_names[p]))
    assert np.abs(m["rest_joints_mean"] - asset.joints_of(asset.mean_vertices)).max() < 1e-6  # dumps are in asset order
    assert [str(x) for x in m["shape_key_names"]] == ["Basis"] + [f"pc{i:02d}" for i in range(asset.n_components)]
    assert (m["slider_ranges"] == [-5.0, 5.0]).all()
    groups = [str(x) for x in m["group_names"]]
    w = m["group_weights"][:, [groups.index(str(n)) for n in asset.joint_names]]
    assert np.abs(w - asset.skin_weight_matrix.toarray()).max() < 1e-6  # every weight, none dropped
    props = json.loads(str(m["properties"]))
    assert props["statbody_name"] == asset.metadata["name"] and props["statbody_asset_version"] == asset.asset_version
    assert props["statbody_format_version"] == asset.metadata["format_version"]
    assert props["statbody_checksum"] == asset.metadata["checksum"]
    for i in range(asset.n_components):
        assert props[f"pc{i:02d}_eigenvalue_m2"] == pytest.approx(asset.variances[i], rel=1e-12)
        assert props[f"pc{i:02d}_explained_variance_ratio"] == pytest.approx(asset.explained_variance_ratio[i], rel=1e-12)


@needs_bpy
def test_shape_and_pose_in_any_order_give_evaluate(blender, asset):
    """20 random (b, pose) with b in [-3, 3], each changed from the previous case's body, shape first or
    pose first: the evaluated mesh is BodyAsset.evaluate's, the rest joints are the regressor's."""
    m, cases = blender["main"], blender["cases"]
    b = m["case_shapes"]  # the slider values as Blender holds them (float32)
    assert np.abs(b - np.array([c["shape"] for c in cases])).max() < 1e-6
    pose = np.array([c["pose"] for c in cases])
    verts, joints = asset.evaluate(b, pose, np.array([c["translation"] for c in cases]))
    vertex_err = np.abs(m["case_vertices"] - verts).max(axis=(1, 2))
    assert vertex_err.max() <= 1e-4, f"vertices up to {vertex_err.max():.2e} m from BodyAsset.evaluate"
    rest = asset.joints_of(asset.shaped_vertices(b))
    assert np.abs(m["case_rest_joints"] - rest).max() <= 1e-5  # joints_of order: the dump is in asset order
    assert np.abs(m["case_joints"] - joints).max() <= 1e-5
    assert str(m["case_status"]) == "joints follow the shape"
    moved = np.abs(rest - asset.joints_of(asset.mean_vertices)).max()
    assert moved > 0.02  # the shapes really move the joints


@needs_bpy
def test_joints_follow_in_pose_mode_hidden_and_after_edit_mode(blender):
    (pose_mode, e1), (hidden, e2), (deferred, e3), (back, e4) = blender["main"]["mode_checks"]
    assert pose_mode and e1 < 1e-5  # still in pose mode, with the armature active
    assert hidden and e2 < 1e-5  # a hidden armature is updated and stays hidden
    assert deferred and e3 > 0.01  # in mesh edit mode the joints wait ...
    assert back and e4 < 1e-5  # ... and follow once it is left
    # back at the last case's shape, the body is the last case's again (the pose survived all of it)
    assert np.abs(blender["main"]["case_vertices_again"] - blender["main"]["case_vertices"][-1]).max() < 1e-5


@needs_bpy
def test_usd_asset_imports_as_the_same_body(blender, asset):
    m = blender["main"]
    assert str(m["usd_result"]) == "FINISHED", str(m["usd_error"])
    assert str(m["usd_checksum"]) == asset.metadata["checksum"]
    assert np.abs(m["usd_rest_vertices"] - asset.mean_vertices).max() < 1e-6
    assert list(m["usd_shape_key_names"]) == list(m["shape_key_names"])


@needs_bpy
def test_live_measurements_are_shapemodels(blender, asset):
    from shapemodel.evaluation import measurements
    from shapemodel.joints import MeshSections

    m = blender["main"]
    v = asset.shaped_vertices(m["case_shapes"][-1])
    lm = dict(zip((str(n) for n in asset.landmark_names), asset.landmarks_of(v)))
    expected = measurements(v, lm, MeshSections(asset.faces))
    got = json.loads(str(m["measurements"]))
    for name, value in expected.items():
        assert got[name] == pytest.approx(value, abs=1e-9), name


@needs_bpy
def test_panels_show_sliders_measurements_and_status(blender, asset):
    m = blender["main"]
    text, sliders = [str(x) for x in m["panel_text"]], [str(x) for x in m["panel_sliders"]]
    shape_sliders = [s for s in sliders if s.startswith("pc")]
    assert len(shape_sliders) == asset.n_components and "Seed=0" in sliders
    assert shape_sliders[0].startswith(f"pc00  {100 * asset.explained_variance_ratio[0]:.1f}%")
    stature = json.loads(str(m["measurements"]))["stature"]
    assert "Stature" in text and f"{1000 * stature:.0f} mm" in text and "Volume" in text
    assert "joints follow the shape" in text and "[Reset]" in text and "[Random]" in text
    assert "[statbody Body (.npz, .usd)]" in text and "[statbody Motion (track.npz, .bvh)]" in text


@needs_bpy
def test_random_and_reset(blender, asset):
    m = blender["main"]
    expected = np.clip(np.random.default_rng(3).standard_normal(asset.n_components), -3, 3)
    assert np.abs(m["random_shape"] - expected).max() < 1e-6
    assert np.abs(m["random_rest_joints"] - asset.joints_of(asset.shaped_vertices(m["random_shape"]))).max() < 1e-5
    assert (m["reset_shape"] == 0).all()
    assert np.abs(m["reset_rest_joints"] - asset.joints_of(asset.mean_vertices)).max() < 1e-5


@needs_bpy
def test_broken_and_foreign_files_are_reported_like_validate(blender):
    results = blender["main"]["bad_file_results"]
    for path, (result, error) in zip(blender["bodies"], results[: len(blender["bodies"])]):
        assert result == "CANCELLED", path
        problems = validate_files([path])[0]["problems"]
        assert problems, path
        for problem in problems:  # the same text as `statbody validate`
            assert problem in error, (path, problem, error)
        assert "Traceback" not in error
    (r1, e1), (r2, e2) = results[len(blender["bodies"]):]
    assert r1 == "CANCELLED" and "pose has shape (4, 5, 3), expected (frames, 17, 3)" in e1
    assert r2 == "CANCELLED" and "not a statbody track.npz" in e2


@needs_bpy
def test_fbx_round_trip_keeps_bones_and_shape_keys(blender, asset):
    m = blender["main"]
    assert str(m["fbx_export"]) == "FINISHED" and str(m["fbx_import"]) == "FINISHED"
    assert sorted(str(x) for x in m["fbx_bone_names"]) == sorted(str(x) for x in asset.joint_names)
    assert [str(x) for x in m["fbx_shape_key_names"]] == ["Basis"] + [f"pc{i:02d}" for i in range(asset.n_components)]
    b = m["final_case_shape"]
    # the exported rest pose is the shaped body's: bones on its regressed joints
    assert np.abs(m["fbx_rest_joints"] - asset.joints_of(asset.shaped_vertices(b))).max() < 1e-4
    # with the shape keys at the body's values (FBX drops the slider range) the re-imported body is the same
    assert np.abs(m["fbx_vertices"] - m["body_vertices_at_export"]).max() < 1e-4


@needs_bpy
def test_baking_the_shape_for_export_keeps_body_and_joints(blender):
    vertex_change, joint_change = blender["main"]["baked_changes"]
    assert vertex_change < 1e-5 and joint_change < 1e-7


@needs_bpy
def test_track_npz_plays_every_frame_like_the_tracker(blender, asset):
    m = blender["main"]
    assert str(m["track_result"]) == "FINISHED", str(m["track_error"])
    with np.load(blender["track"] / "track.npz") as z:
        F, fps = z["pose"].shape[0], float(z["capture_fps"])
        expected_v, expected_j = z["vertices"], z["joints"]
    assert F == 60
    assert float(m["scene_fps"]) == pytest.approx(fps, rel=1e-9)
    assert m["scene_range"].tolist() == [0, F - 1]
    err = np.linalg.norm(m["track_vertices"] - expected_v, axis=-1).max(axis=1)
    assert len(err) == F and err.max() <= 1e-3, f"frame errors up to {1000 * err.max():.3f} mm"
    assert err.max() < 1e-5  # measured: float32 round-off
    # the bones rest on the final (converged) shape's joints: there they are the tracker's joints; in
    # frames with another shape they are shifted by -rot_j (rest_j(b_f) - rest_j(b_final)), the offset
    # the bone locations carry so that the skinned mesh is exact
    assert np.abs(m["track_joints"][-1] - expected_j[-1]).max() < 1e-5
    with np.load(blender["track"] / "track.npz") as z:
        pose, translation, shapes = z["pose"], z["translation"], z["shape"]
    rest = asset.joints_of(asset.shaped_vertices(shapes))
    g = asset.forward_kinematics(rest, pose)
    shifted = g[..., :3, 3] + translation[:, None] - (g[..., :3, :3] @ (rest - rest[-1])[..., None])[..., 0]
    assert np.abs(m["track_joints"] - shifted).max() < 1e-5


@needs_bpy
def test_motion_bvh_drives_the_rig_like_evaluate(blender, asset):
    m = blender["main"]
    assert str(m["bvh_result"]) == "FINISHED", str(m["bvh_error"])
    with np.load(blender["track"] / "track.npz") as z:
        pose, translation, shape, fps = z["pose"], z["translation"], z["shape"], float(z["capture_fps"])
    assert float(m["bvh_fps"]) == fps
    _, joints = asset.evaluate(np.broadcast_to(shape[-1], shape.shape), pose, translation)
    err = np.abs(m["bvh_joints"] - joints).max()
    assert err < 1e-4, f"BVH-driven joints up to {err:.2e} m from BodyAsset.evaluate"


@needs_bpy
def test_reopened_blend_has_working_sliders(blender, asset):
    """A fresh Blender process, the add-on enabled there, the asset file deleted: the saved body still
    reshapes, its joints still follow, and the pose it was saved with is kept."""
    r, cases = blender["reopen"], blender["cases"]
    assert (r["reopen_slider_ranges"] == [-5.0, 5.0]).all()
    last = cases[-1]
    b = r["reopen_shape"]
    assert np.abs(b - np.array(blender["main"]["final_case_shape"])).max() > 0.5  # the sliders really moved
    verts, joints = asset.evaluate(b, np.array(last["pose"]), np.array(last["translation"]))
    assert np.abs(r["reopen_vertices"] - verts).max() <= 1e-4
    assert np.abs(r["reopen_rest_joints"] - asset.joints_of(asset.shaped_vertices(b))).max() <= 1e-5
    assert np.abs(r["reopen_joints"] - joints).max() <= 1e-5
    assert json.loads(str(r["reopen_measurements"]))["stature"] > 1.0
