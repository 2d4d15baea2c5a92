"""Write the asset as binary glTF 2.0 (``.glb``) for the web and game engines, and read such a file back.

Contents: one skinned mesh (POSITION, NORMAL, JOINTS_0/WEIGHTS_0, and JOINTS_1/WEIGHTS_1 for more
than 4 influences), a skin whose joints are one node per asset joint (rest transforms including the
joint orientations, so bones point along the bone) with inverse bind matrices, and one morph target
per PCA component (POSITION displacement = sqrt(lambda_i) e_i, i.e. +1 sigma at weight 1), named
pc00, pc01, ... in ``mesh.extras.targetNames`` (read by Blender, three.js, Babylon.js).

Axes: glTF is +Y up with the front of the asset facing +Z (glTF 2.0 specification, 3.4). Every
position, direction and transform is converted from the asset frame (+Z up, facing -Y) by the rotation
(x, y, z) -> (x, z, -y) (``axes.Y_UP_FROM_ASSET``); units stay metres. ``read_glb`` converts back.
"""

from __future__ import annotations

import struct
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np
import pygltflib
from scipy.spatial.transform import Rotation

from .asset import BodyAsset, asset_arrays, with_checksum
from .atomic import write_bytes
from .axes import Y_UP_FROM_ASSET as C
from .validate import AssetError, asset_problems

COMPONENT_DTYPES = {
    pygltflib.BYTE: np.int8, pygltflib.UNSIGNED_BYTE: np.uint8, pygltflib.SHORT: np.int16,
    pygltflib.UNSIGNED_SHORT: np.uint16, pygltflib.UNSIGNED_INT: np.uint32, pygltflib.FLOAT: np.float32,
}
TYPE_SIZES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


class _Blob:
    """Accumulates the binary buffer and its buffer views / accessors."""

    def __init__(self, gltf: pygltflib.GLTF2):
        self.gltf, self.data = gltf, bytearray()

    def add(self, array: np.ndarray, kind: str, component: int, target: int | None = None, bounds: bool = False) -> int:
        array = np.ascontiguousarray(array, dtype=COMPONENT_DTYPES[component])
        self.data += b"\x00" * (-len(self.data) % 4)
        view = pygltflib.BufferView(buffer=0, byteOffset=len(self.data), byteLength=array.nbytes, target=target)
        self.data += array.tobytes()
        self.gltf.bufferViews.append(view)
        flat = array.reshape(len(array), -1)
        acc = pygltflib.Accessor(
            bufferView=len(self.gltf.bufferViews) - 1, componentType=component, count=len(array), type=kind,
            min=flat.min(axis=0).tolist() if bounds else None, max=flat.max(axis=0).tolist() if bounds else None,
        )
        self.gltf.accessors.append(acc)
        return len(self.gltf.accessors) - 1


def _generator() -> str:
    try:
        return f"statbody {version('statbody')}"
    except PackageNotFoundError:  # running from a source tree that is not installed
        return "statbody"


def joint_world_frames(asset: BodyAsset) -> np.ndarray:
    """Rest world transforms (J, 4, 4) of the joints in glTF axes: orientation and centre, column convention."""
    w = np.zeros((asset.n_joints, 4, 4))
    w[:, :3, :3] = C @ asset.rest_frames
    w[:, :3, 3] = asset.joints_of(asset.mean_vertices) @ C.T
    w[:, 3, 3] = 1.0
    return w


def gltf_document(asset: BodyAsset) -> pygltflib.GLTF2:
    """The glTF document (with its binary blob set) for ``asset``; see the module docstring."""
    import trimesh

    asset = with_checksum(asset)
    problems = asset_problems(asset_arrays(asset), asset.metadata)
    if problems:
        raise AssetError("asset to write", problems)
    t, k, J = asset.n_components, asset.n_vertices, asset.n_joints
    names = [f"pc{i:02d}" for i in range(t)]
    gltf = pygltflib.GLTF2(
        asset=pygltflib.Asset(version="2.0", generator=_generator(), copyright=asset.metadata.get("license")),
        scene=0,
    )
    blob = _Blob(gltf)
    mean = asset.mean_vertices.astype(np.float64)
    positions = (mean @ C.T).astype(np.float32)
    normals = trimesh.Trimesh(mean, asset.faces, process=False).vertex_normals @ C.T
    attributes = pygltflib.Attributes(
        POSITION=blob.add(positions, "VEC3", pygltflib.FLOAT, pygltflib.ARRAY_BUFFER, bounds=True),
        NORMAL=blob.add(normals, "VEC3", pygltflib.FLOAT, pygltflib.ARRAY_BUFFER),
    )
    n = asset.skin_joint_indices.shape[1]
    slots = 4 * -(-n // 4)
    idx = np.zeros((k, slots), dtype=np.uint16)
    wts = np.zeros((k, slots), dtype=np.float32)
    idx[:, :n], wts[:, :n] = asset.skin_joint_indices, asset.skin_joint_weights
    idx[wts == 0] = 0  # glTF: unused influences have joint 0 and weight 0
    for s in range(slots // 4):
        setattr(attributes, f"JOINTS_{s}", blob.add(idx[:, 4 * s: 4 * s + 4], "VEC4", pygltflib.UNSIGNED_SHORT, pygltflib.ARRAY_BUFFER))
        setattr(attributes, f"WEIGHTS_{s}", blob.add(wts[:, 4 * s: 4 * s + 4], "VEC4", pygltflib.FLOAT, pygltflib.ARRAY_BUFFER))
    offsets = np.sqrt(asset.variances)[:, None, None] * asset.components.astype(np.float64) @ C.T
    targets = [{"POSITION": blob.add(offsets[i].astype(np.float32), "VEC3", pygltflib.FLOAT, pygltflib.ARRAY_BUFFER, bounds=True)}
               for i in range(t)]
    indices = blob.add(asset.faces.reshape(-1).astype(np.uint32), "SCALAR", pygltflib.UNSIGNED_INT, pygltflib.ELEMENT_ARRAY_BUFFER)
    gltf.meshes.append(pygltflib.Mesh(
        name=str(asset.metadata.get("name", "body")),
        primitives=[pygltflib.Primitive(attributes=attributes, indices=indices, mode=pygltflib.TRIANGLES, targets=targets)],
        weights=[0.0] * t,
        extras={"targetNames": names, "eigenvalues_m2": asset.variances.tolist(),
                "explained_variance_ratio": asset.explained_variance_ratio.tolist()},
    ))

    world = joint_world_frames(asset)
    par = np.where(asset.joint_parents < 0, 0, asset.joint_parents)
    local = np.linalg.inv(world[par]) @ world
    local[asset.joint_parents < 0] = world[asset.joint_parents < 0]
    quats = Rotation.from_matrix(local[:, :3, :3]).as_quat()  # x, y, z, w as glTF wants
    for j in range(J):
        gltf.nodes.append(pygltflib.Node(
            name=str(asset.joint_names[j]), translation=local[j, :3, 3].tolist(), rotation=quats[j].tolist(),
            children=[int(c) for c in np.flatnonzero(asset.joint_parents == j)] or None,
        ))
    ibm = np.linalg.inv(world).transpose(0, 2, 1)  # glTF matrices are column-major
    gltf.skins.append(pygltflib.Skin(
        name="skeleton", joints=list(range(J)), skeleton=0,
        inverseBindMatrices=blob.add(ibm.reshape(J, 16).astype(np.float32), "MAT4", pygltflib.FLOAT),
    ))
    gltf.nodes.append(pygltflib.Node(name=str(asset.metadata.get("name", "body")), mesh=0, skin=0))
    gltf.scenes.append(pygltflib.Scene(name="statbody", nodes=[J, 0]))
    gltf.asset.extras = {
        "statbody": {key: asset.metadata.get(key) for key in ("schema", "format_version", "asset_version", "name", "checksum")},
        "axes": "glTF +Y up, front +Z; converted from the statbody asset frame (+Z up, facing -Y) by (x, y, z) -> (x, z, -y); metres",
    }
    gltf.buffers.append(pygltflib.Buffer(byteLength=len(blob.data)))
    gltf.set_binary_blob(bytes(blob.data))
    return gltf


def write_gltf(asset: BodyAsset, path: str | Path, overwrite: bool = False) -> Path:
    """Write ``asset`` as a binary glTF 2.0 file (``.glb``), atomically; never replaces a file unless ``overwrite``."""
    if Path(path).suffix.lower() != ".glb":
        raise ValueError(f"cannot write {path} as glTF: the name must end in .glb (binary glTF)")
    return write_bytes(path, b"".join(gltf_document(asset).save_to_bytes()), overwrite)


# ------------------------------------------------------------------ reading
def _accessor(gltf: pygltflib.GLTF2, blob: bytes, index: int, path) -> np.ndarray:
    acc = gltf.accessors[index]
    if acc.bufferView is None or acc.sparse is not None:
        raise AssetError(path, [f"accessor {index} has no buffer view or is sparse (not written by statbody)"])
    view = gltf.bufferViews[acc.bufferView]
    dtype = np.dtype(COMPONENT_DTYPES[acc.componentType])
    width = TYPE_SIZES[acc.type]
    stride = view.byteStride or dtype.itemsize * width
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    end = start + stride * (acc.count - 1) + dtype.itemsize * width
    if acc.count < 1 or end > (view.byteOffset or 0) + view.byteLength or end > len(blob):
        raise AssetError(path, [f"accessor {index} reads past the end of its buffer"])
    raw = np.ndarray((acc.count, width), dtype=dtype.newbyteorder("<"), buffer=blob, offset=start, strides=(stride, dtype.itemsize))
    return raw.astype(dtype)


def read_glb(path: str | Path) -> dict:
    """Arrays of a ``write_gltf`` file, converted back to the asset frame (+Z up, facing -Y, metres).

    Returns ``vertices`` (k, 3), ``faces`` (m, 3), ``normals`` (k, 3), ``joint_indices``/``joint_weights``
    (k, 4s), ``targets`` (t, k, 3) displacements, ``target_names``, ``joint_names``, ``joint_parents``
    (J,), ``joint_world`` (J, 4, 4) rest joint frames from the node hierarchy (local axes and centre in
    asset coordinates) and ``inverse_bind`` (J, 4, 4) mapping asset coordinates into those frames, both
    column convention, and ``extras`` (the file's ``asset.extras``).
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise AssetError(path, [f"cannot read: {exc}"]) from None
    if len(data) < 20 or data[:4] != b"glTF":
        raise AssetError(path, ["not a binary glTF file (no 'glTF' header)"])
    version, length = struct.unpack("<II", data[4:12])
    if version != 2 or length != len(data):
        raise AssetError(path, [f"binary glTF header says version {version}, {length} bytes; the file has {len(data)} bytes "
                                "(truncated, or not glTF 2.0)"])
    try:
        gltf = pygltflib.GLTF2.load_from_bytes(data)
        blob = gltf.binary_blob()
    except (ValueError, KeyError, TypeError, AttributeError, struct.error, UnicodeDecodeError) as exc:
        raise AssetError(path, [f"not a readable binary glTF file: {exc}"]) from None
    if gltf is None or blob is None or not gltf.meshes or not gltf.skins:
        raise AssetError(path, ["binary glTF without a mesh, a skin or a binary buffer"])
    prim = gltf.meshes[0].primitives[0]
    get = lambda i: _accessor(gltf, blob, i, path)  # noqa: E731
    back = C.T  # glTF -> asset
    a = prim.attributes
    slots = [s for s in range(2) if getattr(a, f"JOINTS_{s}", None) is not None]
    out = {
        "vertices": get(a.POSITION).astype(np.float64) @ back.T,
        "normals": get(a.NORMAL).astype(np.float64) @ back.T,
        "faces": get(prim.indices).reshape(-1, 3).astype(np.int64),
        "joint_indices": np.concatenate([get(getattr(a, f"JOINTS_{s}")) for s in slots], axis=1).astype(np.int64),
        "joint_weights": np.concatenate([get(getattr(a, f"WEIGHTS_{s}")) for s in slots], axis=1).astype(np.float64),
        "targets": np.array([get(tg["POSITION"]).astype(np.float64) @ back.T for tg in (prim.targets or [])]),
        "target_names": list((gltf.meshes[0].extras or {}).get("targetNames", [])),
        "extras": gltf.asset.extras or {},
    }
    skin = gltf.skins[0]
    joints = list(skin.joints)
    node_of = {n: j for j, n in enumerate(joints)}
    parents = np.full(len(joints), -1)
    for j, n in enumerate(joints):
        for child in gltf.nodes[n].children or []:
            if child in node_of:
                parents[node_of[child]] = j
    local = np.zeros((len(joints), 4, 4))
    for j, n in enumerate(joints):
        node = gltf.nodes[n]
        local[j, :3, :3] = Rotation.from_quat(node.rotation or [0, 0, 0, 1]).as_matrix()
        local[j, :3, 3] = node.translation or [0, 0, 0]
        local[j, 3, 3] = 1.0
    world = local.copy()
    for j in range(len(joints)):  # parents come first in statbody files
        if parents[j] >= 0:
            world[j] = world[parents[j]] @ local[j]
    to_asset = np.eye(4)
    to_asset[:3, :3] = back
    out["joint_names"] = [gltf.nodes[n].name for n in joints]
    out["joint_parents"] = parents
    out["joint_world"] = to_asset @ world  # joint frames (local axes, centre) in asset coordinates
    ibm = get(skin.inverseBindMatrices).astype(np.float64).reshape(-1, 4, 4).transpose(0, 2, 1)
    out["inverse_bind"] = ibm @ to_asset.T  # maps asset coordinates into each joint frame
    return out
