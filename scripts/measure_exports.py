"""Measure the asset exports: npz -> USD -> load round trip, USD validation, UsdSkel and Blender playback
against ``BodyAsset.evaluate``, glTF morph targets and skin, and how corrupted USD files are handled.

    python scripts/measure_exports.py [ASSET] [--corruptions N]

Prints one JSON report (metres). The Blender numbers need the ``bpy`` module (run in a subprocess by
``tests/blender_check.py``); the glTF validator numbers need node + the npm package gltf-validator.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from formats import AssetError, load_asset
from formats.asset import asset_arrays
from formats.bvh import write_bvh
from formats.gltf import read_glb, write_gltf
from formats.usd import read_usd, usd_validation_errors, usd_validation_warnings, write_usd, write_usd_animation

REPO = Path(__file__).resolve().parents[1]
POSES = [{"elbow_l": [np.pi / 2, 0.0, 0.0]},
         {"pelvis": [0.0, 0.0, 0.6], "shoulder_r": [0.3, -0.5, 0.8], "knee_l": [1.2, 0.0, 0.0], "neck": [0.2, 0.1, -0.3]}]


def pose_array(asset, pose: dict) -> np.ndarray:
    theta = np.zeros((asset.n_joints, 3))
    for name, aa in pose.items():
        theta[asset.joint_index(name)] = aa
    return theta


def usd_round_trip(asset, d: Path) -> dict:
    out = {}
    for suffix in (".usda", ".usdc"):
        path = write_usd(asset, d / f"body{suffix}")
        back = read_usd(path)
        a, b = asset_arrays(asset), asset_arrays(back)
        out[suffix] = {
            "bytes": path.stat().st_size,
            "max_vertex_diff_m": float(np.abs(back.mean_vertices - asset.mean_vertices).max()),
            "fields_bit_identical": sum(np.array_equal(a[k], b[k]) and a[k].dtype == b[k].dtype for k in a),
            "fields": len(a),
            "checksum_matches": back.metadata["checksum"] == asset.metadata["checksum"],
            "usd_validation_errors": len(usd_validation_errors(path)),
            "usd_validation_warnings": len(usd_validation_warnings(path)),
        }
    return out


def motion(asset, F: int = 6, seed: int = 7):
    rng = np.random.default_rng(seed)
    limits = asset.joint_dof_limits.astype(np.float64)
    poses = np.clip(rng.normal(0.0, 0.35, (F, asset.n_joints, 3)), limits[..., 0], limits[..., 1])
    translations = np.cumsum(rng.normal(0.0, 0.05, (F, 3)), axis=0)
    shapes = rng.normal(0.0, 1.0, (F, asset.n_components))
    return poses, translations, shapes


def usdskel_playback(asset, path: Path, poses, translations, shapes) -> float:
    """Max distance (m) between UsdSkel's blend shapes + skinning of each frame and evaluate."""
    from pxr import Usd, UsdSkel, Vt

    stage = Usd.Stage.Open(str(path))
    cache = UsdSkel.Cache()
    cache.Populate(UsdSkel.Root(stage.GetPrimAtPath("/Body")), Usd.PrimDefaultPredicate)
    skel_query = cache.GetSkelQuery(UsdSkel.Skeleton(stage.GetPrimAtPath("/Body/Skeleton")))
    mesh = stage.GetPrimAtPath("/Body/Mesh")
    skin_query = cache.GetSkinningQuery(mesh)
    points = np.asarray(mesh.GetAttribute("points").Get(), dtype=np.float64)
    offsets = np.array([np.asarray(UsdSkel.BlendShape(stage.GetPrimAtPath(f"/Body/Mesh/pc{i:02d}")).GetOffsetsAttr().Get())
                        for i in range(asset.n_components)])
    expected, _ = asset.evaluate(shapes, poses, translations)
    err = 0.0
    for f in range(len(poses)):
        w = np.asarray(skel_query.GetAnimQuery().ComputeBlendShapeWeights(f))
        p = Vt.Vec3fArray.FromNumpy((points + np.tensordot(w, offsets, 1)).astype(np.float32))
        skin_query.ComputeSkinnedPoints(skel_query.ComputeSkinningTransforms(f), p, f)
        err = max(err, float(np.abs(np.asarray(p) - expected[f]).max()))
    return err


def gltf_numbers(asset, path: Path) -> dict:
    g = read_glb(path)
    sigma = np.sqrt(asset.variances)[:, None, None]
    out = {
        "bytes": path.stat().st_size,
        "max_vertex_diff_m": float(np.abs(g["vertices"] - asset.mean_vertices).max()),
        "max_morph_target_diff_m": float(np.abs(g["targets"] - sigma * asset.components).max()),
        "max_bind_identity_error": float(np.abs(g["joint_world"] @ g["inverse_bind"] - np.eye(4)).max()),
    }
    node = shutil.which("node")
    if node and not subprocess.run([node, "-e", "require.resolve('gltf-validator')"], capture_output=True).returncode:
        script = ("const v=require('gltf-validator');const fs=require('fs');"
                  "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1]))).then(r=>console.log(JSON.stringify(r.issues)))")
        issues = json.loads(subprocess.run([node, "-e", script, str(path)], capture_output=True, text=True, check=True).stdout)
        out["khronos_validator"] = {k: issues[k] for k in ("numErrors", "numWarnings", "numInfos", "numHints")}
    return out


def blender_numbers(asset, d: Path, poses, translations, shapes) -> dict:
    request = {"out": str(d / "dump.npz"), "usd": str(d / "body.usda"), "poses": POSES,
               "usd_animation": str(d / "motion.usda"), "bvh": str(d / "motion.bvh"), "gltf": str(d / "body.glb"),
               "frames": len(poses)}
    (d / "request.json").write_text(json.dumps(request))
    subprocess.run([sys.executable, str(REPO / "tests" / "blender_check.py"), str(d / "request.json")],
                   check=True, capture_output=True, timeout=900)
    with np.load(d / "dump.npz", allow_pickle=False) as z:
        b = {k: z[k] for k in z.files}
    expected_keys = asset.mean_vertices[None] + np.sqrt(asset.variances)[:, None, None] * asset.components
    posed = []
    for pose, got in zip(POSES, b["posed_vertices"]):
        ref, _ = asset.evaluate(pose=pose_array(asset, pose))
        posed.append({"pose": {k: [round(x, 4) for x in v] for k, v in pose.items()},
                      "max_vertex_moved_m": float(np.linalg.norm(ref - asset.mean_vertices, axis=1).max()),
                      "max_diff_m": float(np.abs(got - ref).max())})
    verts, _ = asset.evaluate(shapes, poses, translations)
    names = [str(x) for x in b["bvh_bone_names"]]
    _, bvh_joints = asset.evaluate(np.broadcast_to(shapes[0], shapes.shape), poses, translations)
    groups = [str(x) for x in b["group_names"]]
    w = b["group_weights"][:, [groups.index(str(n)) for n in asset.joint_names]]
    dense = asset.skin_weight_matrix.toarray()
    return {
        "usd": {
            "meshes": int(b["usd_n_meshes"]), "armatures": int(b["usd_n_armatures"]),
            "vertices": int(b["n_vertices"]), "faces": int(b["n_faces"]), "bones": len(b["bone_names"]),
            "vertex_groups": len(groups), "shape_keys": len(b["shape_key_names"]) - 1,
            "max_rest_vertex_diff_m": float(np.abs(b["rest_vertices"] - asset.mean_vertices).max()),
            "max_shape_key_diff_m": float(np.abs(b["shape_key_vertices"] - expected_keys).max()),
            "max_weight_diff_kept": float(np.abs(w - dense)[dense >= 1e-5].max()),
            "weights_below_1e-5_dropped": int(((dense > 0) & (dense < 1e-5)).sum()),
            "posed_bones": posed,
        },
        "usd_animation_max_vertex_diff_m": float(np.abs(b["anim_vertices"] - verts).max()),
        "bvh_max_joint_diff_m": float(np.abs(b["bvh_heads"][:, [names.index(str(n)) for n in asset.joint_names]] - bvh_joints).max()),
        "gltf_max_shape_key_diff_m": float(np.abs(b["gltf_shape_key_vertices"] - expected_keys).max()),
    }


def corruption_numbers(asset, d: Path, n: int) -> dict:
    """Truncations, byte flips and overwritten blocks of .usda and .usdc files, fed to read_usd."""
    rng = np.random.default_rng(0)
    out = {}
    for suffix in (".usda", ".usdc"):
        data = write_usd(asset, d / f"fuzz{suffix}").read_bytes()
        counts = {"tried": 0, "loaded_unchanged": 0, "asset_error": 0, "other_exception": 0}
        for i in range(n):
            b = bytearray(data)
            if i % 3 == 0:
                b = b[: int(rng.integers(1, len(b)))]
            elif i % 3 == 1:
                for p in rng.integers(0, len(b), 5):
                    b[p] = int(rng.integers(0, 256))
            else:
                p = int(rng.integers(0, len(b) - 64))
                b[p: p + 64] = rng.integers(0, 256, 64).astype(np.uint8).tobytes()
            path = d / f"corrupt{suffix}"
            path.write_bytes(bytes(b))
            counts["tried"] += 1
            try:
                back = read_usd(path)
                counts["loaded_unchanged" if back.metadata["checksum"] == asset.metadata["checksum"] else "other_exception"] += 1
            except AssetError:
                counts["asset_error"] += 1
            except Exception:  # noqa: BLE001 - this is what the measurement counts
                counts["other_exception"] += 1
        out[suffix] = counts
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("asset", nargs="?", default="default")
    parser.add_argument("--corruptions", type=int, default=150, help="corrupted files per USD flavour (default: %(default)s)")
    args = parser.parse_args()
    asset = load_asset(args.asset)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        poses, translations, shapes = motion(asset)
        report = {"asset": args.asset, "vertices": asset.n_vertices, "components": asset.n_components, "joints": asset.n_joints,
                  "usd_round_trip": usd_round_trip(asset, d)}
        anim = write_usd_animation(asset, d / "motion.usda", translations, poses, shapes, fps=30)
        report["usdskel_animation_max_vertex_diff_m"] = usdskel_playback(asset, anim, poses, translations, shapes)
        write_bvh(asset, d / "motion.bvh", poses, translations, shapes[0], fps=30)
        report["gltf"] = gltf_numbers(asset, write_gltf(asset, d / "body.glb"))
        if importlib.util.find_spec("bpy") is not None:
            report["blender"] = blender_numbers(asset, d, poses, translations, shapes)
        report["corrupted_usd"] = corruption_numbers(asset, d, args.corruptions)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
