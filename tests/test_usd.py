"""USD (UsdSkel) asset: exact round trip, USD's own validation and skinning, Blender-importer rules in
the written file, and a table of bad files that must each give a specific error (never another one)."""

from __future__ import annotations

import re

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom, UsdSkel, Vt

from formats import AssetError, OutputError, load_asset, save_asset
from formats.asset import asset_arrays
from formats.summary import validate_files
from formats.usd import read_usd, usd_validation_errors, usd_validation_warnings, write_usd, write_usd_animation
from statbody.cli import main as cli


@pytest.fixture(scope="module")
def asset():
    return load_asset("default")


@pytest.fixture(scope="module")
def usda(asset, tmp_path_factory):
    return write_usd(asset, tmp_path_factory.mktemp("usd") / "body.usda")


def edited(src, dst, edit):
    """Copy of the USD file ``src`` at ``dst`` after ``edit(layer)`` (Sdf API, as a hostile file could be)."""
    layer = Sdf.Layer.OpenAsAnonymous(str(src))
    edit(layer)
    assert layer.Export(str(dst))
    return dst


@pytest.mark.parametrize("suffix", [".usda", ".usdc", ".usd"])
def test_round_trip_is_exact(asset, tmp_path, suffix):
    back = load_asset(save_asset(asset, tmp_path / f"body{suffix}"))
    assert np.abs(back.mean_vertices - asset.mean_vertices).max() <= 1e-6  # measured: 0 (float32 stored as float32)
    for name, a in asset_arrays(asset).items():
        b = asset_arrays(back)[name]
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), name
    assert back.metadata == asset.metadata


def test_usd_validators_report_nothing(usda):
    assert usd_validation_errors(usda) == []
    assert usd_validation_warnings(usda) == []
    assert validate_files([str(usda)]) == [{"path": str(usda), "ok": True, "problems": []}]


def test_usd_validators_do_run(usda, tmp_path):
    """A stage without upAxis / metersPerUnit must be flagged: the validators are really applied."""
    def drop_stage_metadata(layer):
        layer.pseudoRoot.ClearInfo("upAxis")
        layer.pseudoRoot.ClearInfo("metersPerUnit")

    bad = edited(usda, tmp_path / "no_units.usda", drop_stage_metadata)
    errors = usd_validation_errors(bad)
    assert any("upAxis" in e or "metersPerUnit" in e for e in errors), errors


def test_file_follows_the_blender_importer_rules(asset, usda):
    stage = Usd.Stage.Open(str(usda))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    root = stage.GetDefaultPrim()
    assert root.IsA(UsdSkel.Root)
    skel = UsdSkel.Skeleton(stage.GetPrimAtPath("/Body/Skeleton"))
    assert not UsdGeom.Xformable(skel).GetOrderedXformOps()  # no transform on the Skeleton
    leaves = [str(p).rsplit("/", 1)[-1] for p in skel.GetJointsAttr().Get()]
    assert leaves == [str(n) for n in asset.joint_names] and len(set(leaves)) == len(leaves)
    mesh = stage.GetPrimAtPath("/Body/Mesh")
    binding = UsdSkel.BindingAPI(mesh)
    assert mesh.HasAPI(UsdSkel.BindingAPI)
    ji, jw = binding.GetJointIndicesPrimvar(), binding.GetJointWeightsPrimvar()
    assert ji.GetInterpolation() == jw.GetInterpolation() == "vertex"
    assert ji.GetElementSize() == jw.GetElementSize() == asset.skin_joint_indices.shape[1]
    sums = np.asarray(jw.Get()).reshape(asset.n_vertices, -1).sum(axis=1)
    assert np.abs(sums - 1).max() < 1e-6  # normalised: Blender renormalises, UsdSkel does not
    assert binding.GetGeomBindTransformAttr().Get() == np.eye(4).tolist() or np.allclose(
        np.array(binding.GetGeomBindTransformAttr().Get()), np.eye(4))
    names = list(binding.GetBlendShapesAttr().Get())
    assert names == [f"pc{i:02d}" for i in range(asset.n_components)]
    assert len(binding.GetBlendShapeTargetsRel().GetTargets()) == len(names)
    # world-space bind transforms carry the joint rest orientations; rest transforms are local
    bind = np.swapaxes(np.array(skel.GetBindTransformsAttr().Get()), 1, 2)
    rest = np.swapaxes(np.array(skel.GetRestTransformsAttr().Get()), 1, 2)
    assert np.abs(bind[:, :3, :3] - asset.joint_orientations).max() < 1e-7
    assert np.abs(bind[:, :3, 3] - asset.joints_of(asset.mean_vertices)).max() < 1e-9
    for j in range(1, asset.n_joints):
        assert np.abs(bind[asset.joint_parents[j]] @ rest[j] - bind[j]).max() < 1e-9
    for i, target in enumerate(binding.GetBlendShapeTargetsRel().GetTargets()):
        offsets = np.asarray(UsdSkel.BlendShape(stage.GetPrimAtPath(target)).GetOffsetsAttr().Get())
        assert np.abs(offsets - np.sqrt(asset.variances[i]) * asset.components[i]).max() < 1e-6
    # eigenvalues as scalar properties (the only custom data Blender keeps)
    assert mesh.GetAttribute("userProperties:pc00_eigenvalue_m2").Get() == asset.variances[0]


def test_usdskel_animation_reproduces_evaluate(asset, tmp_path):
    """UsdSkel's own blend shapes + skinning of write_usd_animation frames equal BodyAsset.evaluate."""
    rng = np.random.default_rng(3)
    F = 5
    poses = rng.normal(0, 0.3, (F, asset.n_joints, 3))
    trans = rng.normal(0, 0.5, (F, 3))
    shapes = rng.normal(0, 1, (F, asset.n_components))
    path = write_usd_animation(asset, tmp_path / "motion.usda", trans, poses, shapes, fps=25)
    assert usd_validation_errors(path) == []
    assert read_usd(path).metadata["checksum"] == asset.metadata["checksum"]  # also a full asset
    stage = Usd.Stage.Open(str(path))
    assert stage.GetTimeCodesPerSecond() == 25 and stage.GetEndTimeCode() == F - 1
    cache = UsdSkel.Cache()
    cache.Populate(UsdSkel.Root(stage.GetPrimAtPath("/Body")), Usd.PrimDefaultPredicate)
    skel_query = cache.GetSkelQuery(UsdSkel.Skeleton(stage.GetPrimAtPath("/Body/Skeleton")))
    mesh = stage.GetPrimAtPath("/Body/Mesh")
    skin_query = cache.GetSkinningQuery(mesh)
    points = np.asarray(mesh.GetAttribute("points").Get(), dtype=np.float64)
    offsets = np.array([np.asarray(UsdSkel.BlendShape(stage.GetPrimAtPath(f"/Body/Mesh/pc{i:02d}")).GetOffsetsAttr().Get())
                        for i in range(asset.n_components)])
    expected, _ = asset.evaluate(shapes, poses, trans)
    for f in range(F):
        weights = np.asarray(skel_query.GetAnimQuery().ComputeBlendShapeWeights(f))
        assert np.abs(weights - shapes[f]).max() < 1e-6  # sigma units
        shaped = Vt.Vec3fArray.FromNumpy((points + np.tensordot(weights, offsets, 1)).astype(np.float32))
        assert skin_query.ComputeSkinnedPoints(skel_query.ComputeSkinningTransforms(f), shaped, f)
        assert np.abs(np.asarray(shaped) - expected[f]).max() < 5e-6  # measured ~4e-7 m (float32)


def test_animation_rejects_bad_arrays(asset, tmp_path):
    F = 3
    good = dict(translations=np.zeros((F, 3)), poses=np.zeros((F, asset.n_joints, 3)), shapes=np.zeros((F, 2)), fps=30)
    for change, message in [
        ({"poses": np.zeros((F, asset.n_joints + 1, 3))}, "poses must have shape"),
        ({"translations": np.zeros((F + 1, 3))}, "translations must have shape"),
        ({"shapes": np.zeros((F, asset.n_components + 1))}, "components"),
        ({"poses": np.full((F, asset.n_joints, 3), np.nan)}, "NaN"),
        ({"fps": 0}, "fps"),
    ]:
        with pytest.raises(ValueError, match=message):
            write_usd_animation(asset, tmp_path / "m.usda", **(good | change))
    assert not list(tmp_path.iterdir())


def _remove_skeleton(layer):
    del layer.GetPrimAtPath("/Body").nameChildren["Skeleton"]
    layer.GetRelationshipAtPath("/Body/Mesh.skel:skeleton").targetPathList.ClearEdits()


def _remove_blend_shapes(layer):
    mesh = layer.GetPrimAtPath("/Body/Mesh")
    mesh.RemoveProperty(layer.GetAttributeAtPath("/Body/Mesh.skel:blendShapes"))
    mesh.RemoveProperty(layer.GetRelationshipAtPath("/Body/Mesh.skel:blendShapeTargets"))


def _set(path, value, type_name=None):
    def edit(layer):
        spec = layer.GetAttributeAtPath(path)
        if type_name is not None:  # re-create with another type
            prim = layer.GetPrimAtPath(spec.path.GetPrimPath())
            name = spec.name
            prim.RemoveProperty(spec)
            spec = Sdf.AttributeSpec(prim, name, type_name)
        spec.default = value
    return edit


def _edit_offsets(layer):
    spec = layer.GetAttributeAtPath("/Body/Mesh/pc03.offsets")
    off = np.asarray(spec.default).copy()
    off[100] += 0.01
    spec.default = Vt.Vec3fArray.FromNumpy(off)


def _edit_points(layer):
    spec = layer.GetAttributeAtPath("/Body/Mesh.points")
    p = np.asarray(spec.default).copy()
    p[5, 2] += 1e-4
    spec.default = Vt.Vec3fArray.FromNumpy(p)


def _future_version(layer):
    import json

    spec = layer.GetAttributeAtPath("/Body.statbody:metadata")
    meta = json.loads(spec.default)
    meta["format_version"] = "2.0"
    spec.default = json.dumps(meta)


def _no_statbody_data(layer):
    root = layer.GetPrimAtPath("/Body")
    for prop in [p for p in root.properties if p.name.startswith("statbody:")]:
        root.RemoveProperty(prop)


def _faceted(layer):
    counts = np.asarray(layer.GetAttributeAtPath("/Body/Mesh.faceVertexCounts").default).copy()
    counts[:2] = (4, 2)
    layer.GetAttributeAtPath("/Body/Mesh.faceVertexCounts").default = Vt.IntArray.FromNumpy(counts)


def _face_varying_weights(layer):
    layer.GetAttributeAtPath("/Body/Mesh.primvars:skel:jointWeights").SetInfo("interpolation", "faceVarying")


BAD_EDITS = [
    ("missing skeleton", _remove_skeleton, "Skeleton"),
    ("missing blend shapes", _remove_blend_shapes, "no blend shapes"),
    ("edited blend shape", _edit_offsets, "blend shape pc03 offsets differ"),
    ("edited points", _edit_points, "checksum mismatch"),
    ("newer major version", _future_version, "format version 2.0 is a newer major version"),
    ("plain UsdSkel file", _no_statbody_data, "not a statbody asset"),
    ("variances as text", _set("/Body.statbody:variances", "big", Sdf.ValueTypeNames.String), "has type string, expected double[]"),
    ("too few dof limits", _set("/Body.statbody:jointDofLimits", Vt.FloatArray([0.0] * 6)), "jointDofLimits has 6 values"),
    ("NaN eigenvalue", _set("/Body.statbody:totalVariance", float("nan")), "non-finite"),
    ("quads", _faceted, "non-triangle"),
    ("faceVarying weights", _face_varying_weights, "vertex interpolation"),
]


@pytest.mark.parametrize("what,edit,message", BAD_EDITS, ids=[b[0] for b in BAD_EDITS])
def test_bad_usd_gives_a_specific_error(usda, tmp_path, what, edit, message):
    bad = edited(usda, tmp_path / "bad.usda", edit)
    with pytest.raises(AssetError, match=re.escape(message)) as info:
        load_asset(bad)
    assert str(bad) in str(info.value)
    report = validate_files([str(bad)])[0]
    assert not report["ok"] and any(message in p for p in report["problems"])


COMPOSING = [
    ("sublayer", lambda layer, other: layer.subLayerPaths.append(str(other)), "sublayer"),
    ("reference", lambda layer, other: Sdf.CreatePrimInLayer(layer, "/Body/Extra").referenceList.Prepend(Sdf.Reference(str(other))), "references on </Body/Extra>"),
    ("payload", lambda layer, other: Sdf.CreatePrimInLayer(layer, "/Body/Extra").payloadList.Prepend(Sdf.Payload(str(other))), "payloads on </Body/Extra>"),
    ("internal inherit", lambda layer, other: layer.GetPrimAtPath("/Body/Mesh").inheritPathList.Prepend("/Body/Skeleton"), "inherits on </Body/Mesh>"),
    ("value clips", lambda layer, other: layer.GetPrimAtPath("/Body/Mesh").SetInfo(
        "clips", {"default": {"assetPaths": Sdf.AssetPathArray([str(other)]), "primPath": "/Thing"}}), "value clips"),
    ("asset attribute", lambda layer, other: Sdf.AttributeSpec(layer.GetPrimAtPath("/Body"), "texture", Sdf.ValueTypeNames.Asset), "asset-path attribute"),
]


@pytest.mark.parametrize("what,edit,message", COMPOSING, ids=[c[0] for c in COMPOSING])
def test_usd_that_points_to_other_files_is_refused_without_opening_them(usda, tmp_path, what, edit, message):
    other = tmp_path / "other.usda"
    other.write_text('#usda 1.0\ndef Xform "Thing"\n{\n}\n')
    bad = edited(usda, tmp_path / "composing.usda", lambda layer: edit(layer, other))
    for check in (load_asset, usd_validation_errors):
        with pytest.raises(AssetError, match="refusing a USD file that composes or points to other files") as info:
            check(bad)
        assert message in str(info.value)
    assert Sdf.Layer.Find(str(other)) is None  # never opened


@pytest.mark.parametrize("what,data", [
    ("garbage text", b"#usda 1.0\n(\n  this is { not usd\n"),
    ("binary noise", bytes(range(256)) * 40),
    ("empty", b""),
])
def test_unreadable_files(tmp_path, what, data):
    bad = tmp_path / "bad.usda"
    bad.write_bytes(data)
    with pytest.raises(AssetError, match="not a readable USD file|no SkelRoot"):
        read_usd(bad)


def test_truncated_and_corrupted_files_give_asset_errors_only(asset, tmp_path):
    """Truncations and byte corruptions of .usda and .usdc: each loads unchanged or raises AssetError."""
    rng = np.random.default_rng(11)
    tried = 0
    for suffix in (".usda", ".usdc"):
        data = write_usd(asset, tmp_path / f"good{suffix}").read_bytes()
        for i in range(30):
            b = bytearray(data)
            if i % 3 == 0:
                b = b[: int(rng.integers(1, len(b)))]
            elif i % 3 == 1:
                for p in rng.integers(0, len(b), 5):
                    b[p] = int(rng.integers(0, 256))
            else:
                p = int(rng.integers(0, len(b) - 64))
                b[p: p + 64] = rng.integers(0, 256, 64).astype(np.uint8).tobytes()
            path = tmp_path / f"corrupt{i}{suffix}"
            path.write_bytes(bytes(b))
            tried += 1
            try:
                back = read_usd(path)
            except AssetError:
                continue
            assert back.metadata["checksum"] == asset.metadata["checksum"]
    assert tried == 60


def test_missing_file_and_wrong_suffix(tmp_path):
    with pytest.raises(AssetError, match="file not found"):
        read_usd(tmp_path / "nothing.usda")
    (tmp_path / "body.usdz").write_bytes(b"PK")
    with pytest.raises(AssetError, match="not a USD layer file"):
        read_usd(tmp_path / "body.usdz")


def test_existing_output_is_kept_and_unwritable_path_refused(asset, usda, tmp_path):
    before = usda.read_bytes()
    with pytest.raises(OutputError, match="already exists"):
        write_usd(asset, usda)
    assert usda.read_bytes() == before
    with pytest.raises(OutputError, match="does not exist"):
        write_usd(asset, tmp_path / "no" / "such" / "folder" / "body.usda")
    with pytest.raises(ValueError, match="must end in .usda"):
        write_usd(asset, tmp_path / "body.txt")
    write_usd(asset, usda, overwrite=True)
    assert read_usd(usda).metadata["checksum"] == asset.metadata["checksum"]
    assert not [p for p in usda.parent.iterdir() if ".partial-" in p.name]


def test_invalid_asset_is_never_written(asset, tmp_path):
    import dataclasses

    broken = dataclasses.replace(asset, skin_joint_weights=asset.skin_joint_weights * 0.5)
    with pytest.raises(AssetError, match="do not sum to 1"):
        write_usd(broken, tmp_path / "broken.usda")
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("fmt,suffix", [("usd", ".usda"), ("usda", ".usda"), ("usdc", ".usdc")])
def test_cli_export_and_validate(tmp_path, fmt, suffix, capsys):
    out = tmp_path / f"body{suffix}"
    assert cli(["export", "default", "--format", fmt, "-o", str(out)]) == 0
    assert cli(["validate", str(out)]) == 0
    assert f"OK    {out}" in capsys.readouterr().out
    assert cli(["export", "default", "--format", fmt, "-o", str(out)]) == 2  # exists: refused
    assert "already exists" in capsys.readouterr().err
