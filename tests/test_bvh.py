"""BVH export: parsed back by an independent reader here, its forward kinematics must give the joints of
``BodyAsset.evaluate`` (the axis and rotation conventions are in ``formats/bvh.py``)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from formats import OutputError, load_asset
from formats.axes import Y_UP_FROM_ASSET
from formats.bvh import write_bvh


@pytest.fixture(scope="module")
def asset():
    return load_asset("default")


def parse_bvh(text: str) -> dict:
    """Minimal BVH reader: joints (name, parent, offset, channels), end sites, frames, frame time."""
    tokens = text.split()
    i, joints, ends, stack = 0, [], {}, []
    assert tokens[0] == "HIERARCHY"
    i = 1
    while tokens[i] != "MOTION":
        tok = tokens[i]
        if tok in ("ROOT", "JOINT"):
            joints.append({"name": tokens[i + 1], "parent": stack[-1] if stack else -1})
            i += 2
        elif tok == "End":
            assert tokens[i + 1] == "Site" and tokens[i + 2] == "{" and tokens[i + 3] == "OFFSET"
            ends[stack[-1]] = np.array(tokens[i + 4: i + 7], dtype=float)
            assert tokens[i + 7] == "}"
            i += 8
        elif tok == "{":
            stack.append(len(joints) - 1)
            i += 1
        elif tok == "}":
            stack.pop()
            i += 1
        elif tok == "OFFSET":
            joints[stack[-1]]["offset"] = np.array(tokens[i + 1: i + 4], dtype=float)
            i += 4
        elif tok == "CHANNELS":
            n = int(tokens[i + 1])
            joints[stack[-1]]["channels"] = tokens[i + 2: i + 2 + n]
            i += 2 + n
        else:
            raise AssertionError(f"unexpected token {tok!r}")
    assert tokens[i + 1] == "Frames:" and tokens[i + 3] == "Frame" and tokens[i + 4] == "Time:"
    frames, frame_time = int(tokens[i + 2]), float(tokens[i + 5])
    values = np.array(tokens[i + 6:], dtype=float).reshape(frames, -1)
    return {"joints": joints, "ends": ends, "frames": frames, "frame_time": frame_time, "values": values}


def bvh_forward_kinematics(bvh: dict) -> tuple[np.ndarray, np.ndarray]:
    """World joint positions (F, J, 3) and rotations (F, J, 3, 3) in BVH axes: the channels in listed
    order multiply as matrices (Zrotation Xrotation Yrotation -> Rz @ Rx @ Ry)."""
    joints, values = bvh["joints"], bvh["values"]
    F, J = bvh["frames"], len(joints)
    pos, rot = np.zeros((F, J, 3)), np.zeros((F, J, 3, 3))
    col = 0
    for j, joint in enumerate(joints):
        local = np.tile(np.eye(3), (F, 1, 1))
        translation = np.tile(joint["offset"], (F, 1))
        for ch in joint["channels"]:
            v = values[:, col]
            col += 1
            if ch.endswith("position"):
                translation[:, "XYZ".index(ch[0])] += v
            else:
                local = local @ Rotation.from_euler(ch[0].lower(), v[:, None], degrees=True).as_matrix()
        p = joint["parent"]
        if p < 0:
            rot[:, j], pos[:, j] = local, translation
        else:
            rot[:, j] = rot[:, p] @ local
            pos[:, j] = pos[:, p] + np.einsum("fxy,fy->fx", rot[:, p], translation)
    assert col == values.shape[1]
    return pos, rot


@pytest.fixture(scope="module")
def motion(asset):
    rng = np.random.default_rng(2)
    F = 8
    poses = rng.normal(0, 0.5, (F, asset.n_joints, 3))
    poses[:, asset.joint_index("elbow_l")] = [np.pi / 2, 0, 0]  # 90 deg flexion
    poses[:, 0] = np.linspace([0, 0, 0], [0, 0, 2.5 * np.pi], F)  # a turn past 360 deg about the vertical
    translations = np.cumsum(rng.normal(0, 0.1, (F, 3)), axis=0)
    shape = rng.normal(0, 1, 5)
    return poses, translations, shape


def test_bvh_forward_kinematics_equals_evaluate(asset, motion, tmp_path):
    poses, translations, shape = motion
    path = write_bvh(asset, tmp_path / "m.bvh", poses, translations, shape, fps=50)
    bvh = parse_bvh(path.read_text())
    assert sorted(j["name"] for j in bvh["joints"]) == sorted(str(n) for n in asset.joint_names)
    assert bvh["frames"] == len(poses) and bvh["frame_time"] == pytest.approx(1 / 50)
    names = [j["name"] for j in bvh["joints"]]
    for j in bvh["joints"]:  # parents as in the asset
        p = asset.joint_parents[asset.joint_index(j["name"])]
        assert (names[j["parent"]] if j["parent"] >= 0 else None) == (str(asset.joint_names[p]) if p >= 0 else None)
    pos, rot = bvh_forward_kinematics(bvh)
    order = [names.index(str(n)) for n in asset.joint_names]
    C = Y_UP_FROM_ASSET
    _, joints = asset.evaluate(np.broadcast_to(shape, (len(poses), 5)), poses, translations)
    err = np.abs(pos[:, order] @ C - joints).max()  # BVH axes -> asset axes
    assert err < 1e-5, f"BVH joints are {err:.2e} m from evaluate"
    rest = asset.joints_of(asset.shaped_vertices(np.broadcast_to(shape, (len(poses), 5))))
    expected_rot = asset.forward_kinematics(rest, poses)[..., :3, :3]
    assert np.abs(C.T @ rot[:, order] @ C - expected_rot).max() < 1e-6


def test_offsets_units_and_end_sites(asset, motion, tmp_path):
    poses, translations, shape = motion
    m = parse_bvh(write_bvh(asset, tmp_path / "m.bvh", poses, translations, shape, 30).read_text())
    cm = parse_bvh(write_bvh(asset, tmp_path / "cm.bvh", poses, translations, shape, 30, units="cm").read_text())
    for a, b in zip(m["joints"], cm["joints"]):
        assert np.allclose(b["offset"], 100 * a["offset"], atol=1e-4)
    assert np.allclose(cm["values"][:, :3], 100 * m["values"][:, :3], atol=1e-4)
    assert np.allclose(cm["values"][:, 3:], m["values"][:, 3:])
    names = [j["name"] for j in m["joints"]]
    leaves = {str(asset.joint_names[j]) for j in range(asset.n_joints) if j not in asset.joint_parents}
    assert {names[j] for j in m["ends"]} == leaves
    head = np.linalg.norm(m["ends"][names.index("head")])
    assert 0.1 < head < 0.35, head  # the head's End Site reaches about the crown
    # metres, Y up: the head sits about 1.5 m above the ankles in the rest pose
    rest = {j["name"]: j for j in m["joints"]}
    assert m["joints"][0]["channels"][:3] == ["Xposition", "Yposition", "Zposition"]
    assert abs(rest["spine"]["offset"][1]) > abs(rest["spine"]["offset"][0])


def test_euler_angles_are_continuous(asset, motion, tmp_path):
    poses, translations, shape = motion
    m = parse_bvh(write_bvh(asset, tmp_path / "m.bvh", poses, translations, shape, 30).read_text())
    jumps = np.abs(np.diff(m["values"][:, 3:], axis=0))
    assert jumps.max() < 180.0  # unwrapped: a 450 deg turn never jumps by 360


def test_bad_input(asset, motion, tmp_path):
    poses, translations, shape = motion
    path = tmp_path / "m.bvh"
    with pytest.raises(ValueError, match="poses must have shape"):
        write_bvh(asset, path, poses[:, :3], translations, shape, 30)
    with pytest.raises(ValueError, match="translations must have shape"):
        write_bvh(asset, path, poses, translations[:2], shape, 30)
    with pytest.raises(ValueError, match="single shape"):
        write_bvh(asset, path, poses, translations, np.random.default_rng(0).normal(size=(len(poses), 3)), 30)
    with pytest.raises(ValueError, match="NaN"):
        write_bvh(asset, path, np.full_like(poses, np.nan), translations, shape, 30)
    with pytest.raises(ValueError, match="units"):
        write_bvh(asset, path, poses, translations, shape, 30, units="inch")
    with pytest.raises(ValueError, match=r"\.bvh"):
        write_bvh(asset, tmp_path / "m.txt", poses, translations, shape, 30)
    assert not list(tmp_path.iterdir())
    write_bvh(asset, path, poses, translations, shape, 30)
    before = path.read_bytes()
    with pytest.raises(OutputError, match="already exists"):
        write_bvh(asset, path, poses, translations, shape, 30)
    assert path.read_bytes() == before
