"""Measure the statbody Blender add-on in headless Blender (the ``bpy`` module): how exactly the live body
reproduces ``BodyAsset.evaluate`` after random shape and pose changes, how exactly an imported
``track.npz`` plays back, BVH, FBX round trip, and what a slider change costs.

    python scripts/measure_blender_addon.py [--cases 20] [--seed 11] [--sequence ../shared/sequences/dev-2cam]
                                            [--track DIR] [--timing 20]

Builds the add-on zip, tracks the sequence (or uses ``DIR/track.npz`` and ``DIR/motion.bvh``), installs
and drives the add-on through ``tests/blender_addon_check.py`` (in a subprocess, scipy and the statbody
packages blocked), and prints one JSON report (metres, seconds).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from formats import default_asset_path, load_asset
from formats.usd import write_usd
from statbody.blender.package import write_addon_zip

REPO = Path(__file__).resolve().parents[1]


def cases(asset, n: int, seed: int) -> list[dict]:
    """n random (b, pose, translation): b ~ U[-3, 3], joint angles ~ N(0, 0.5 rad) within the DOF limits,
    the whole body turned by N(0, 0.8 rad); shape first or pose first, alternating."""
    rng = np.random.default_rng(seed)
    lim = asset.joint_dof_limits.astype(np.float64)
    out = []
    for i in range(n):
        pose = np.clip(rng.normal(0, 0.5, (asset.n_joints, 3)), lim[..., 0], lim[..., 1])
        pose[0] = rng.normal(0, 0.8, 3)
        out.append({"shape": rng.uniform(-3, 3, asset.n_components).tolist(), "pose": pose.tolist(),
                    "translation": rng.normal(0, 0.5, 3).tolist(), "shape_first": bool(i % 2)})
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", type=int, default=20)
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--sequence", default=str(REPO.parent / "shared" / "sequences" / "dev-2cam"))
    p.add_argument("--track", help="folder with track.npz and motion.bvh (default: track --sequence)")
    p.add_argument("--timing", type=int, default=20, help="slider changes to time (default: %(default)s)")
    args = p.parse_args()
    asset = load_asset()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        zip_path = write_addon_zip(d / "statbody_blender.zip")
        track_dir = Path(args.track) if args.track else d / "track"
        if not args.track:
            from tracking.sequence import TrackConfig, track_sequence

            track_sequence(args.sequence, track_dir, asset, TrackConfig(), progress=False)
        body = d / "body.npz"
        body.write_bytes(default_asset_path().read_bytes())
        write_usd(asset, d / "body.usda")
        with np.load(track_dir / "track.npz") as z:
            track = {k: z[k] for k in ("pose", "translation", "shape", "vertices", "joints", "capture_fps")}
        cs = cases(asset, args.cases, args.seed)
        request = {"phase": "main", "zip": str(zip_path), "asset": str(body), "out": str(d / "main.npz"), "cases": cs,
                   "bad_files": [], "fbx": str(d / "body.fbx"), "blend": str(d / "body.blend"),
                   "track": str(track_dir / "track.npz"), "bvh": str(track_dir / "motion.bvh"),
                   "bvh_shape": track["shape"][-1].tolist(), "usd": str(d / "body.usda"), "timing": args.timing}
        (d / "request.json").write_text(json.dumps(request))
        env = dict(os.environ, BLENDER_USER_RESOURCES=str(d / "blender-user"))
        subprocess.run([sys.executable, str(REPO / "tests" / "blender_addon_check.py"), str(d / "request.json")],
                       check=True, env=env, capture_output=True)
        with np.load(d / "main.npz") as z:
            m = {k: z[k] for k in z.files}

    b = m["case_shapes"]
    verts, joints = asset.evaluate(b, np.array([c["pose"] for c in cs]), np.array([c["translation"] for c in cs]))
    rest = asset.joints_of(asset.shaped_vertices(b))
    F = track["pose"].shape[0]
    frame_err = np.linalg.norm(m["track_vertices"] - track["vertices"], axis=-1).max(axis=1)
    bone_offset = np.linalg.norm(m["track_joints"] - track["joints"], axis=-1).max(axis=1)
    _, bvh_joints = asset.evaluate(np.broadcast_to(track["shape"][-1], track["shape"].shape), track["pose"], track["translation"])
    report = {
        "asset": {"name": asset.metadata["name"], "version": asset.asset_version},
        "random_cases": {
            "n": len(cs),
            "max_vertex_error_m": float(np.abs(m["case_vertices"] - verts).max()),
            "per_case_max_vertex_error_m": np.abs(m["case_vertices"] - verts).max(axis=(1, 2)).round(9).tolist(),
            "max_rest_joint_error_m": float(np.abs(m["case_rest_joints"] - rest).max()),
            "max_posed_joint_error_m": float(np.abs(m["case_joints"] - joints).max()),
            "max_joint_shift_by_shape_m": float(np.linalg.norm(rest - asset.joints_of(asset.mean_vertices), axis=-1).max()),
        },
        "track_npz": {
            "frames": F, "scene_frames": m["scene_range"].tolist(), "capture_fps": float(track["capture_fps"]),
            "scene_fps": float(m["scene_fps"]),
            "max_vertex_error_m": float(frame_err.max()),
            "per_frame_max_vertex_error_m": frame_err.round(9).tolist(),
            "bone_head_offset_from_tracked_joints_m": {"max": float(bone_offset.max()), "last_frame": float(bone_offset[-1])},
        },
        "bvh": {"max_joint_error_m": float(np.abs(m["bvh_joints"] - bvh_joints).max()), "scene_fps": float(m["bvh_fps"])},
        "fbx_round_trip": {
            "bones": int(len(m["fbx_bone_names"])), "shape_keys": int(len(m["fbx_shape_key_names"])) - 1,
            "shape_key_values_after_import": m["fbx_shape_values"].round(4).tolist(),
            "shape_values_exported": m["final_case_shape"].round(4).tolist(),
            "max_rest_joint_error_m": float(np.abs(m["fbx_rest_joints"] - asset.joints_of(asset.shaped_vertices(m["final_case_shape"]))).max()),
            "max_vertex_error_with_values_reset_m": float(np.abs(m["fbx_vertices"] - m["body_vertices_at_export"]).max()),
        },
        "slider_change_s": {"with_joint_update": float(m["timing_s"][0]), "without_joint_update": float(m["timing_s"][1]),
                            "ratio": float(m["timing_s"][0] / m["timing_s"][1])},
    }
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
