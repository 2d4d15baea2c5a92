"""The statbody body asset: a statistical shape model with a skeleton, in one dataclass.

Conventions (format ``statbody-asset`` 1.x, documented field by field in ``docs/asset-format.md``):
metres, right-handed, +Z up, the subject faces -Y in the rest pose (so the subject's left is +X).

Shape: ``v(b) = mean + sum_i b_i * sqrt(variances_i) * components_i`` with ``b`` in standard deviations.
Joints follow the shape through the sparse regressor: ``joints = R @ v(b)``.
Pose: one axis-angle vector per joint (J, 3), radians, expressed in that joint's rest frame
``joint_orientations[j]`` (columns = the joint's local x, y, z axes in asset coordinates; y points
along the bone towards the joint's child). ``pose[0]`` rotates the whole body about the root joint;
``translation`` (3,) is added last. Vertices are posed by linear blend skinning.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

try:
    import scipy.sparse as _sparse
except ImportError:  # Blender bundles numpy but not scipy: dense matrices instead (statbody/blender)
    _sparse = None

SCHEMA = "statbody-asset"
FORMAT_VERSION = "1.1"  # the newest version this code reads and writes
UNITS = "m"
UP_AXIS = "Z"
FORWARD_AXIS = "-Y"

# Array fields in storage order, with their dtype kind. Shapes are checked in validate.py.
ARRAY_FIELDS = {
    "mean_vertices": np.float32,
    "faces": np.int32,
    "components": np.float32,
    "variances": np.float64,
    "explained_variance_ratio": np.float64,
    "joint_names": np.str_,
    "joint_parents": np.int32,
    "joint_orientations": np.float32,
    "joint_dof_limits": np.float32,
    "regressor_indptr": np.int32,
    "regressor_indices": np.int32,
    "regressor_weights": np.float32,
    "skin_joint_indices": np.int32,
    "skin_joint_weights": np.float32,
    "landmark_names": np.str_,
    "landmark_faces": np.int32,
    "landmark_barycentrics": np.float32,
}
# Optional array fields: a file without one is read with its default (named here), an older reader ignores
# them (docs/asset-format.md, Versioning). Shapes are checked in validate.py. FIELD_VERSIONS: the format version
# that added each; a writer stamps the lowest version holding the fields an asset has (1.0 without any).
OPTIONAL_FIELDS = {
    "landmark_offsets": np.float32,  # (L, 3) default zeros: no landmark correction (BodyAsset.landmark_offsets)
}
FIELD_VERSIONS = {"landmark_offsets": "1.1"}
BASE_FORMAT_VERSION = "1.0"


@dataclass(eq=False)
class BodyAsset:
    """A statistical, riggable body model. All lengths in metres (see module docstring).

    Attributes:
        mean_vertices: (k, 3) float32 mean shape in the rest posture.
        faces: (m, 3) int32 triangles, counter-clockwise seen from outside.
        components: (t, k, 3) float32 orthonormal PCA directions (flattened rows orthonormal).
        variances: (t,) float64 PCA eigenvalues, m^2 (variance of the vertex vector along each component).
        explained_variance_ratio: (t,) float64 share of the total variance of each component.
        total_variance: total variance of the training data, m^2 (sum of all eigenvalues).
        joint_names: (J,) leaf-unique joint names; the root first, parents before children.
        joint_parents: (J,) int32 parent index, -1 for the root.
        joint_orientations: (J, 3, 3) float32 rest frame of each joint (columns = local axes).
        joint_dof_limits: (J, 3, 2) float32 [min, max] rotation about each local axis, radians;
            an axis with min == max == 0 is locked.
        regressor_indptr, regressor_indices, regressor_weights: the (J, k) joint regressor in CSR form;
            each row's weights sum to 1.
        skin_joint_indices: (k, n) int32 joint influences per vertex (n <= 8; unused slots weight 0).
        skin_joint_weights: (k, n) float32 skin weights, rows summing to 1.
        landmark_names: (L,) names of the model's landmarks.
        landmark_faces: (L,) int32 face holding each landmark.
        landmark_barycentrics: (L, 3) float32 barycentric coordinates of each landmark in its face.
        landmark_offsets: (L, 3) float32 or None (optional, format 1.1): the landmark correction of
            ``statbody fit``, metres in the rest frame of the body at each landmark -- the mean of (hand-placed
            minus fitted) over the training scans fitted without their landmarks (``shapemodel.landmark_bias``);
            None (an asset without it, or of format 1.0) means zeros.
        metadata: JSON-serialisable dict (asset_version, format_version, name, license, units,
            up_axis, forward_axis, created, creator, sources, build_parameters, checksum, ...).
    """

    mean_vertices: np.ndarray
    faces: np.ndarray
    components: np.ndarray
    variances: np.ndarray
    explained_variance_ratio: np.ndarray
    total_variance: float
    joint_names: np.ndarray
    joint_parents: np.ndarray
    joint_orientations: np.ndarray
    joint_dof_limits: np.ndarray
    regressor_indptr: np.ndarray
    regressor_indices: np.ndarray
    regressor_weights: np.ndarray
    skin_joint_indices: np.ndarray
    skin_joint_weights: np.ndarray
    landmark_names: np.ndarray
    landmark_faces: np.ndarray
    landmark_barycentrics: np.ndarray
    metadata: dict = field(default_factory=dict)
    landmark_offsets: np.ndarray | None = None

    # ----------------------------------------------------------------- sizes
    @property
    def n_vertices(self) -> int:
        return int(self.mean_vertices.shape[0])

    @property
    def n_components(self) -> int:
        return int(self.components.shape[0])

    @property
    def n_joints(self) -> int:
        return int(self.joint_parents.shape[0])

    @property
    def asset_version(self) -> str:
        return str(self.metadata.get("asset_version", "0.0.0"))

    def joint_index(self, name: str) -> int:
        """Index of the joint called ``name`` (KeyError naming the known joints otherwise)."""
        hits = np.flatnonzero(self.joint_names == name)
        if hits.size == 0:
            raise KeyError(f"no joint {name!r}; the asset has {', '.join(self.joint_names)}")
        return int(hits[0])

    # ------------------------------------------------------- derived matrices
    @cached_property
    def joint_regressor(self) -> _sparse.csr_matrix | np.ndarray:
        """(J, k) sparse joint regressor (a dense float64 array where scipy is not installed)."""
        data = (self.regressor_weights.astype(np.float64), self.regressor_indices, self.regressor_indptr)
        return _csr(data, (self.n_joints, self.n_vertices))

    @cached_property
    def skin_weight_matrix(self) -> _sparse.csr_matrix | np.ndarray:
        """(k, J) sparse float64 skin weights (``.toarray()`` for the dense matrix; a dense array where
        scipy is not installed)."""
        k, n = self.skin_joint_indices.shape
        data = (self.skin_joint_weights.astype(np.float64).ravel(), self.skin_joint_indices.ravel(), np.arange(0, k * n + 1, n))
        return _csr(data, (k, self.n_joints))

    @cached_property
    def shape_basis(self) -> np.ndarray:
        """(t, 3k) float64 components scaled to one standard deviation: row i = sqrt(lambda_i) e_i."""
        return (np.sqrt(self.variances)[:, None] * self.components.reshape(self.n_components, -1)).astype(np.float64)

    @cached_property
    def rest_frames(self) -> np.ndarray:
        """(J, 3, 3) float64 joint rest frames, re-orthonormalised (float32 storage is off by ~1e-7)."""
        u, _, vt = np.linalg.svd(self.joint_orientations.astype(np.float64))
        return u @ vt

    @cached_property
    def joint_depth_levels(self) -> list[np.ndarray]:
        """Joint indices grouped by depth in the tree (root level first), for vectorised kinematics."""
        depth = np.zeros(self.n_joints, dtype=int)
        for j in range(1, self.n_joints):
            depth[j] = depth[self.joint_parents[j]] + 1 if self.joint_parents[j] >= 0 else 0
        return [np.flatnonzero(depth == d) for d in range(depth.max() + 1)]

    # -------------------------------------------------------------- the model
    def shaped_vertices(self, shape: np.ndarray | None = None) -> np.ndarray:
        """Rest-posture vertices for shape parameters ``shape`` ((t',) or (B, t'), sigma units, t' <= t).

        Returns (k, 3) for a single parameter set, (B, k, 3) for a batch; float64 metres.
        """
        mean = self.mean_vertices.astype(np.float64)
        if shape is None:
            return mean
        b = np.asarray(shape, dtype=np.float64)
        single = b.ndim == 1
        b = np.atleast_2d(b)
        if b.shape[1] > self.n_components:
            raise ValueError(f"shape has {b.shape[1]} parameters but the asset has {self.n_components} components")
        v = mean.reshape(1, -1) + b @ self.shape_basis[: b.shape[1]]
        v = v.reshape(-1, self.n_vertices, 3)
        return v[0] if single else v

    def joints_of(self, vertices: np.ndarray) -> np.ndarray:
        """Joint centres (..., J, 3) regressed from rest-posture vertices (..., k, 3)."""
        v = np.asarray(vertices, dtype=np.float64)
        flat = np.moveaxis(v, -2, 0).reshape(self.n_vertices, -1)
        j = self.joint_regressor @ flat
        return np.moveaxis(j.reshape((self.n_joints,) + v.shape[:-2] + (3,)), 0, -2)

    @property
    def landmark_offset_array(self) -> np.ndarray:
        """(L, 3) float64 ``landmark_offsets``, zeros for an asset without them."""
        if self.landmark_offsets is None:
            return np.zeros((len(self.landmark_names), 3))
        return np.asarray(self.landmark_offsets, np.float64)

    def landmarks_of(self, vertices: np.ndarray) -> np.ndarray:
        """Landmark positions (..., L, 3) on vertices (..., k, 3)."""
        v = np.asarray(vertices, dtype=np.float64)
        tri = v[..., self.faces[self.landmark_faces], :]  # (..., L, 3, 3)
        return np.einsum("...lcx,lc->...lx", tri, self.landmark_barycentrics.astype(np.float64))

    def evaluate(self, shape=None, pose=None, translation=None) -> tuple[np.ndarray, np.ndarray]:
        """Posed vertices and joints by linear blend skinning.

        Args:
            shape: (t',) or (B, t') shape parameters in standard deviations (t' <= t); None = mean.
            pose: (J, 3) or (B, J, 3) axis-angle per joint in its rest frame, radians; None = rest.
            translation: (3,) or (B, 3) metres, added after posing; None = 0.
        Returns:
            vertices (k, 3) and joints (J, 3), or (B, k, 3) and (B, J, 3) when any input is batched;
            float64 metres.
        """
        inputs = [(shape, 1), (pose, 2), (translation, 1)]
        batch_sizes = {np.shape(x)[0] for x, single_ndim in inputs if x is not None and np.ndim(x) > single_ndim}
        if len(batch_sizes) > 1:
            raise ValueError(f"shape, pose and translation have different batch sizes {sorted(batch_sizes)}")
        batched = bool(batch_sizes)
        B = batch_sizes.pop() if batched else 1
        if shape is None:
            v_rest = np.broadcast_to(self.mean_vertices.astype(np.float64), (B, self.n_vertices, 3))
        else:
            b = np.asarray(shape, dtype=np.float64)
            v_rest = self.shaped_vertices(np.broadcast_to(b.reshape(-1, b.shape[-1]), (B, b.shape[-1])))
        j_rest = self.joints_of(v_rest)
        if pose is None:
            theta = np.zeros((B, self.n_joints, 3))
        else:
            theta = np.broadcast_to(np.asarray(pose, dtype=np.float64).reshape(-1, self.n_joints, 3), (B, self.n_joints, 3))
        g = self.forward_kinematics(j_rest, theta)
        verts = skin_vertices(v_rest, skinning_transforms(g, j_rest), self.skin_weight_matrix)
        joints = g[..., :3, 3]
        if translation is not None:
            t = np.broadcast_to(np.asarray(translation, dtype=np.float64).reshape(-1, 3), (B, 3))[:, None, :]
            verts = verts + t
            joints = joints + t
        return (verts, joints) if batched else (verts[0], joints[0])

    def forward_kinematics(self, rest_joints: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """World transforms of every joint (B, J, 4, 4): rotation of the joint, translation = posed centre.

        ``rest_joints`` (B, J, 3) rest-posture joint centres; ``pose`` (B, J, 3) local axis-angle.
        The skinning transform of joint j is ``A_j = G_j @ [I | -rest_joints_j]``.
        """
        B = pose.shape[0]
        # O R(theta) O^T = R(O theta): a rotation in the joint's rest frame, expressed in asset axes
        local = rodrigues(np.einsum("jxy,bjy->bjx", self.rest_frames, pose))  # (B, J, 3, 3)
        parents = self.joint_parents
        offsets = rest_joints.copy()
        offsets[:, 1:] -= rest_joints[:, parents[1:]]  # validation guarantees the single root is joint 0
        rot = np.empty_like(local)
        pos = np.empty_like(offsets)
        rot[:, 0], pos[:, 0] = local[:, 0], rest_joints[:, 0]
        for level in self.joint_depth_levels[1:]:
            p = parents[level]
            rot[:, level] = rot[:, p] @ local[:, level]
            pos[:, level] = (rot[:, p] @ offsets[:, level, :, None])[..., 0] + pos[:, p]
        g = np.zeros((B, self.n_joints, 4, 4))
        g[..., :3, :3] = rot
        g[..., :3, 3] = pos
        g[..., 3, 3] = 1.0
        return g


def _csr(data: tuple[np.ndarray, np.ndarray, np.ndarray], shape: tuple[int, int]):
    """CSR matrix from (values, column indices, row pointers): scipy's, or the same as a dense array
    when scipy is absent (duplicate entries are summed in both)."""
    if _sparse is not None:
        return _sparse.csr_matrix(data, shape=shape)
    values, columns, indptr = data
    dense = np.zeros(shape)
    rows = np.repeat(np.arange(shape[0]), np.diff(indptr))
    np.add.at(dense, (rows, columns), values)
    return dense


def rodrigues(axis_angle: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from axis-angle vectors (..., 3) in radians."""
    aa = np.asarray(axis_angle, dtype=np.float64)
    angle = np.sqrt((aa * aa).sum(axis=-1))
    safe = np.where(angle < 1e-12, 1.0, angle)
    x, y, z = (aa / safe[..., None]).transpose((aa.ndim - 1,) + tuple(range(aa.ndim - 1)))
    s, c = np.sin(angle), np.cos(angle)
    t = 1.0 - c
    xs, ys, zs = x * s, y * s, z * s
    xt, yt = x * t, y * t
    xyt, xzt, yzt = xt * y, xt * z, yt * z
    r = np.empty(aa.shape[:-1] + (3, 3))
    r[..., 0, 0] = c + xt * x
    r[..., 0, 1] = xyt - zs
    r[..., 0, 2] = xzt + ys
    r[..., 1, 0] = xyt + zs
    r[..., 1, 1] = c + yt * y
    r[..., 1, 2] = yzt - xs
    r[..., 2, 0] = xzt - ys
    r[..., 2, 1] = yzt + xs
    r[..., 2, 2] = c + z * z * t
    return r


def skinning_transforms(joint_transforms: np.ndarray, rest_joints: np.ndarray) -> np.ndarray:
    """Per-joint skinning transforms (B, J, 3, 4) ``A_j = G_j @ [I | -rest_j]``.

    ``joint_transforms`` (B, J, 4, 4) from ``BodyAsset.forward_kinematics``; ``rest_joints`` (B, J, 3).
    """
    rot = joint_transforms[..., :3, :3]
    a = joint_transforms[..., :3, :].copy()
    a[..., :, 3] -= np.einsum("...xy,...y->...x", rot, rest_joints)
    return a


def skin_vertices(rest_vertices: np.ndarray, transforms: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Linear blend skinning.

    Args:
        rest_vertices: (B, k, 3) rest-posture vertices.
        transforms: (B, J, 3, 4) skinning transforms from ``skinning_transforms``.
        weights: (k, J) skin weights (dense or scipy sparse), rows summing to 1.
    Returns:
        (B, k, 3) posed vertices.
    """
    B, J = transforms.shape[:2]
    m = weights @ transforms.reshape(B, J, 12).transpose(1, 0, 2).reshape(J, B * 12)  # blended 3x4 per vertex
    m = np.asarray(m).reshape(-1, B, 12).transpose(1, 0, 2)  # (B, k, 12), row-major 3x4
    x, y, z = rest_vertices[..., 0], rest_vertices[..., 1], rest_vertices[..., 2]
    return np.stack(
        [m[..., 4 * r] * x + m[..., 4 * r + 1] * y + m[..., 4 * r + 2] * z + m[..., 4 * r + 3] for r in range(3)], axis=-1
    )


# ----------------------------------------------------------------- containers
CHECKSUM_EXCLUDED = ("checksum", "created")


def asset_arrays(asset: BodyAsset) -> dict[str, np.ndarray]:
    """The asset's arrays in their canonical dtypes, plus ``total_variance`` as a 0-d float64 array and the
    optional fields (``OPTIONAL_FIELDS``) the asset has (not None)."""
    out = {name: np.ascontiguousarray(getattr(asset, name), dtype=dtype) for name, dtype in ARRAY_FIELDS.items()}
    out["total_variance"] = np.asarray(float(asset.total_variance), dtype=np.float64)
    for name, dtype in OPTIONAL_FIELDS.items():
        if getattr(asset, name) is not None:
            out[name] = np.ascontiguousarray(getattr(asset, name), dtype=dtype)
    return out


def asset_from_arrays(arrays: dict[str, np.ndarray], metadata: dict) -> BodyAsset:
    """Build a BodyAsset from already validated arrays (see ``validate.asset_problems``)."""
    kwargs = {name: np.ascontiguousarray(arrays[name], dtype=dtype) for name, dtype in ARRAY_FIELDS.items()}
    kwargs.update({name: np.ascontiguousarray(arrays[name], dtype=dtype) for name, dtype in OPTIONAL_FIELDS.items()
                   if name in arrays})
    return BodyAsset(total_variance=float(arrays["total_variance"]), metadata=dict(metadata), **kwargs)


def content_checksum(arrays: dict[str, np.ndarray], metadata: dict) -> str:
    """SHA-256 (hex) over every array (canonical dtype, shape, little-endian bytes) and the metadata.

    The optional fields count where ``arrays`` holds them (so a file without one keeps its checksum); the
    ``checksum`` and ``created`` metadata fields are left out, so rebuilding the same model gives the same
    checksum.
    """
    import hashlib
    import json

    h = hashlib.sha256()
    dtypes = {**ARRAY_FIELDS, **OPTIONAL_FIELDS}
    for name in sorted(list(ARRAY_FIELDS) + ["total_variance"] + [n for n in OPTIONAL_FIELDS if n in arrays]):
        a = np.asarray(arrays[name])
        if name in ARRAY_FIELDS and np.dtype(ARRAY_FIELDS[name]).kind == "U":
            data = "\x00".join(str(x) for x in a.reshape(-1)).encode("utf-8")
        else:
            dtype = np.dtype(dtypes.get(name, np.float64)).newbyteorder("<")
            data = np.ascontiguousarray(a, dtype=dtype).tobytes()
        h.update(f"{name}:{a.shape}:{len(data)}:".encode())
        h.update(data)
    meta = {k: v for k, v in metadata.items() if k not in CHECKSUM_EXCLUDED}
    h.update(json.dumps(meta, sort_keys=True, separators=(",", ":"), allow_nan=False).encode())
    return h.hexdigest()


def format_version_of(asset: BodyAsset) -> str:
    """The lowest format version that holds ``asset``'s fields: ``BASE_FORMAT_VERSION`` without optional
    fields, else the newest of theirs (``FIELD_VERSIONS``), so a reader of an older minor version reads what it can."""
    present = [FIELD_VERSIONS[n] for n in OPTIONAL_FIELDS if getattr(asset, n) is not None]
    return max([BASE_FORMAT_VERSION, *present], key=lambda v: tuple(int(x) for x in v.split(".")))


def with_checksum(asset: BodyAsset) -> BodyAsset:
    """A copy of ``asset`` whose metadata carries schema, format version and a fresh content checksum."""
    meta = dict(asset.metadata)
    meta["schema"] = SCHEMA
    meta["format_version"] = format_version_of(asset)
    meta.setdefault("units", UNITS)
    meta.setdefault("up_axis", UP_AXIS)
    meta.setdefault("forward_axis", FORWARD_AXIS)
    meta.setdefault("handedness", "right")
    meta.pop("checksum", None)
    meta["checksum"] = content_checksum(asset_arrays(asset), meta)
    return dataclasses.replace(asset, metadata=meta)
