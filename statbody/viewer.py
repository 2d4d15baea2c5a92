"""A self-contained HTML viewer for a body asset (``statbody view``): one file, plain WebGL, no server.

``write_viewer(asset, path)`` embeds the asset (mean shape, components scaled to one standard deviation,
faces, skeleton, joint regressor, skin weights, landmarks) as base64 little-endian arrays into the page
template ``statbody/viewer/viewer.html`` together with ``viewer/viewer.js`` (written for statbody; no
third-party code). The page evaluates the model in JavaScript with the same math as
``formats.BodyAsset.evaluate`` (shape blend, sparse joint regressor, axis-angle per joint in its rest
frame, forward kinematics, linear blend skinning), so it opens from ``file://`` anywhere.

Pose presets are computed here from the asset's own skeleton (:func:`pose_presets`): each preset names
world-space directions for a few bones, and the joint rotations that turn the rest bones onto them are
solved root to leaves, so the presets work for any asset with the statbody joint names.
"""

from __future__ import annotations

import base64
import html
import json
from importlib import resources
from pathlib import Path

import numpy as np

from formats.asset import BodyAsset

DATA_MARK = "/*__STATBODY_DATA__*/"
SCRIPT_MARK = "/*__STATBODY_SCRIPT__*/"
TITLE_MARK = "__STATBODY_TITLE__"

# Bone directions per preset in the asset frame (+Z up, subject facing -Y, subject's left = +X); each
# vector is where the bone from that joint to its child (or end point) should point.
PRESET_DIRECTIONS: dict[str, dict[str, tuple[float, float, float]]] = {
    "T-pose": {"shoulder_l": (1, 0, 0), "shoulder_r": (-1, 0, 0), "elbow_l": (1, 0, 0), "elbow_r": (-1, 0, 0)},
    "arms down": {"shoulder_l": (0.18, 0, -1), "shoulder_r": (-0.18, 0, -1), "elbow_l": (0.12, -0.12, -1),
                  "elbow_r": (-0.12, -0.12, -1), "hip_l": (0.06, 0, -1), "hip_r": (-0.06, 0, -1),
                  "knee_l": (0.02, 0, -1), "knee_r": (-0.02, 0, -1)},
    "walk": {"shoulder_l": (0.15, 0.35, -1), "shoulder_r": (-0.15, -0.4, -1), "elbow_l": (0.1, 0.2, -1),
             "elbow_r": (-0.1, -0.9, -1), "hip_l": (0.05, -0.45, -1), "hip_r": (-0.05, 0.3, -1),
             "knee_l": (0.03, -0.1, -1), "knee_r": (-0.03, 0.75, -1)},
    "wave": {"shoulder_l": (0.18, 0, -1), "shoulder_r": (-1, -0.1, 0.35), "elbow_l": (0.12, -0.12, -1),
             "elbow_r": (-0.25, -0.15, 1), "hip_l": (0.06, 0, -1), "hip_r": (-0.06, 0, -1),
             "knee_l": (0.02, 0, -1), "knee_r": (-0.02, 0, -1)},
    "squat": {"spine": (0, -0.45, 1), "shoulder_l": (0.2, -1, -0.1), "shoulder_r": (-0.2, -1, -0.1),
              "elbow_l": (0.15, -1, 0), "elbow_r": (-0.15, -1, 0), "hip_l": (0.3, -1, -0.25),
              "hip_r": (-0.3, -1, -0.25), "knee_l": (0.05, 0.3, -1), "knee_r": (-0.05, 0.3, -1)},
}


def _b64(a: np.ndarray, dtype) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=np.dtype(dtype).newbyteorder("<")).tobytes()).decode("ascii")


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Axis-angle (3,) of the smallest rotation turning unit vector ``a`` onto unit vector ``b``."""
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-12:
        if c > 0:
            return np.zeros(3)
        perp = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])  # 180 deg about any perpendicular
        return np.pi * perp / np.linalg.norm(perp)
    return axis / s * np.arctan2(s, c)


def _log(r: np.ndarray) -> np.ndarray:
    """Axis-angle (3,) of a rotation matrix (3, 3) (angles below 180 deg)."""
    angle = np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))
    if angle < 1e-12:
        return np.zeros(3)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return w / (2 * np.sin(angle)) * angle


def pose_from_directions(asset: BodyAsset, directions: dict[str, tuple[float, float, float]]) -> np.ndarray:
    """Pose (J, 3) turning the named joints' bones (local +y) onto the given asset-frame directions.

    Joints not named keep their rest orientation relative to their parent; unknown names are ignored.
    """
    from formats.asset import rodrigues

    frames = asset.rest_frames
    parents = asset.joint_parents
    world = np.zeros((asset.n_joints, 3, 3))
    pose = np.zeros((asset.n_joints, 3))
    names = [str(n) for n in asset.joint_names]
    for j in range(asset.n_joints):  # parents come before children
        parent_rot = world[parents[j]] if parents[j] >= 0 else np.eye(3)
        target = directions.get(names[j])
        if target is None:
            world[j] = parent_rot
            continue
        current = parent_rot @ frames[j][:, 1]
        t = np.asarray(target, np.float64)
        delta = rodrigues(_align(current, t / np.linalg.norm(t)))
        world[j] = delta @ parent_rot
        local = parent_rot.T @ world[j]
        pose[j] = frames[j].T @ _log(local)  # local = rodrigues(O theta)  =>  theta = O^T log(local)
    return pose


def pose_presets(asset: BodyAsset) -> dict[str, np.ndarray]:
    """Named poses (J, 3) for the viewer: the rest (scanning) posture and :data:`PRESET_DIRECTIONS`."""
    presets = {"scan posture": np.zeros((asset.n_joints, 3))}
    for name, directions in PRESET_DIRECTIONS.items():
        presets[name] = pose_from_directions(asset, directions)
    return presets


def viewer_data(asset: BodyAsset) -> dict:
    """The JSON payload the page reads: sizes, names, and base64 little-endian arrays."""
    k, t = asset.n_vertices, asset.n_components
    meta = asset.metadata
    return {
        "name": str(meta.get("name", "body")),
        "asset_version": asset.asset_version,
        "description": str(meta.get("description", "")),
        "license": str(meta.get("license", "")),
        "n_vertices": k,
        "n_faces": int(len(asset.faces)),
        "n_components": t,
        "explained_variance_ratio": [float(x) for x in asset.explained_variance_ratio],
        "mean": _b64(asset.mean_vertices, np.float32),
        "basis": _b64(asset.shape_basis, np.float32),  # (t, 3k): sqrt(lambda_i) e_i
        "faces": _b64(asset.faces, np.uint32),
        "joint_names": [str(n) for n in asset.joint_names],
        "joint_parents": [int(p) for p in asset.joint_parents],
        "joint_frames": _b64(asset.rest_frames, np.float32),  # (J, 3, 3) row-major, columns = local axes
        "joint_limits": _b64(asset.joint_dof_limits, np.float32),  # (J, 3, 2) radians
        "regressor_indptr": [int(x) for x in asset.regressor_indptr],
        "regressor_indices": _b64(asset.regressor_indices, np.uint32),
        "regressor_weights": _b64(asset.regressor_weights, np.float32),
        "skin_influences": int(asset.skin_joint_indices.shape[1]),
        "skin_indices": _b64(asset.skin_joint_indices, np.uint32),
        "skin_weights": _b64(asset.skin_joint_weights, np.float32),
        "landmark_names": [str(n) for n in asset.landmark_names],
        "landmark_faces": _b64(asset.landmark_faces, np.uint32),
        "landmark_barycentrics": _b64(asset.landmark_barycentrics, np.float32),
        "presets": {name: [float(x) for x in p.ravel()] for name, p in pose_presets(asset).items()},
        "measure": measure_data(),
    }


def measure_data() -> dict:
    """The measurement definitions the page implements (``formats.measure``): parameters, and per
    measurement [name, label, unit] in the order of ``measurements.csv``."""
    from formats import measure

    names = [[n, n.replace("_", " ").capitalize(), "L" if measure.GROUPS[n] == "volume" else "m"]
             for n in measure.DEFINITIONS]
    return {"parameters": dict(measure.PARAMETERS), "names": names}


def _template(name: str) -> str:
    return resources.files("statbody").joinpath(f"viewer/{name}").read_text(encoding="utf-8")


def viewer_html(asset: BodyAsset, title: str | None = None) -> str:
    """The complete page as a string."""
    page = _template("viewer.html")
    script = _template("viewer.js")
    if "</script" in script.lower():
        raise ValueError("viewer.js must not contain a closing script tag")
    # "<" escaped everywhere: no text from the asset can close or re-open a script element
    data = json.dumps(viewer_data(asset), separators=(",", ":"), allow_nan=False).replace("<", "\\u003c")
    title = title or f"statbody viewer: {asset.metadata.get('name', 'body')} {asset.asset_version}"
    head, rest = page.split(TITLE_MARK, 1)
    page = head + html.escape(title) + rest
    before_data, after_data = page.split(DATA_MARK, 1)
    before_script, after_script = after_data.split(SCRIPT_MARK, 1)
    return before_data + data + before_script + script + after_script


def write_viewer(asset: BodyAsset, path: str | Path, overwrite: bool = False, title: str | None = None) -> Path:
    """Write the self-contained viewer page for ``asset`` to ``path`` atomically; returns the path."""
    from formats.atomic import write_bytes

    return write_bytes(path, viewer_html(asset, title).encode("utf-8"), overwrite)
