"""Synthetic body scans with ground truth, sampled from a statbody asset (``statbody synth scans``).

Each scan imitates the output of a multi-head line-laser body scanner and is written in the layout of
the statbody dev scans (``scans/<id>.ply``, ``landmarks/<id>.pp|.csv``, ``gt/<id>.npz``,
``manifest.json``). Per scan, in metres and the asset frame (+Z up, facing -Y) until the last step:

1. **Subject**: shape ``b ~ N(0, I)`` over all components, and a posture with every degree of freedom of
   the neck, shoulders, elbows and wrists turned by ``U(-d, d)`` degrees (``d = posture_deg``, cut to
   the joint's limits, so an elbow only flexes). Posed with the asset's LBS (``BodyAsset.evaluate``),
   then placed: rotated about +Z by ``U(-yaw_deg, yaw_deg)``, shifted by ``U(-offset_mm, offset_mm)``
   in x and y and lifted by ``U(0, lift_mm)``.
2. **True surface**: the posed mesh refined by two modified-butterfly subdivisions (interpolating, so
   the ground-truth vertices lie exactly on the smooth surface that is scanned).
3. **New dense topology**: marching cubes of the signed distance to the true surface, sampled on a
   narrow band of a voxel grid aligned with the scanner; the voxel size is chosen so that the final
   scan has about ``vertices`` vertices.
4. **Occlusion holes**: ``columns`` scanner columns stand on a circle of radius ``column_radius_m``
   around the scanner origin (the first at 45 deg, i.e. front-left of a subject facing -Y). Each column
   sweeps a horizontal laser line with one camera ``camera_offset_m`` above and one below it. A vertex
   is measured when, for some column, the laser and at least one camera see it unoccluded and at an
   incidence below ``max_incidence_deg``; faces with an unmeasured corner are removed. This opens the
   soles and crown (grazing light) and parts of the armpits and crotch (occlusion), as on real scanners.
   Faces around non-manifold ("bow-tie") vertices and components smaller than ``min_patch_faces`` faces
   are dropped, so the scan is a manifold surface with boundaries.
5. **Noise and clutter**: every vertex moves along its normal by ``N(0, noise_mm)``; a few small noisy
   blobs float 3-15 cm away from the body.
6. **Landmarks**: the asset's landmarks on the posed body, moved by ``N(0, landmark_noise_mm)`` per
   axis (annotation error) and snapped to the closest point of the scan (blobs excluded).
7. **Units and axes**: converted to ``units`` (mm, cm or m) and ``up`` (``z``: as above; ``y``: +Y up
   with the subject facing +Z, via :class:`shapemodel.io.ScanFrame`).

Everything is deterministic for ``(seed, scan index)``: scan ``i`` is the same whatever ``n`` is.
``gt/<id>.npz`` holds the noiseless body in the asset's topology in the scan's frame and units
(``vertices``, ``faces``), the landmark definition (``landmark_faces``, ``landmark_barycentrics``,
``landmark_vertex`` = the landmark's nearest vertex, ``landmark_names``), the true landmark positions
(``landmarks``), ``stature_mm`` (height extent of the noiseless body), the parameters (``shape`` in
sigma units, ``pose`` axis-angle (J, 3) in the asset's joint frames, ``joint_names``, ``joints``) and
``to_scan`` (4, 4): asset metres -> scan coordinates (placement, units and axes).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from formats.asset import BodyAsset, rodrigues
from formats.jobs import Mapper, serial_map

from . import geometry
from .io import UNITS_PER_METRE, ScanFrame, mesh_bytes
from .landmarks import csv_text, pp_text

POSTURE_JOINTS = ("neck", "shoulder_l", "shoulder_r", "elbow_l", "elbow_r", "wrist_l", "wrist_r")
# marching-cubes vertices per (area / voxel^2) on a smooth body surface (measured)
_MC_VERTEX_DENSITY = 1.45
# share of the surface the scanner sees, to size the voxels before the holes are cut (measured)
_SEEN_FRACTION = 0.93


@dataclass(frozen=True)
class ScanSimConfig:
    """Options of the scan simulator (lengths as named; see the module docstring for the method)."""

    n: int = 10
    seed: int = 0
    units: str = "mm"  # mm | cm | m
    up: str = "z"  # z | y
    vertices: int = 120_000  # about this many vertices per scan
    noise_mm: float = 0.7  # sigma of the noise along the normals
    posture_deg: float = 4.0  # posture variation per degree of freedom (uniform +-)
    landmark_noise_mm: float = 2.5  # annotation noise sigma per axis, before snapping
    shape_sigma: float = 1.0  # sigma of the sampled shape parameters (in the asset's sigma units)
    yaw_deg: float = 12.0
    offset_mm: float = 120.0
    lift_mm: float = 30.0
    floaters: tuple[int, int] = (2, 5)  # number of floating blobs, inclusive range
    columns: int = 4
    column_radius_m: float = 1.0
    camera_offset_m: float = 0.3
    max_incidence_deg: float = 76.0
    min_patch_faces: int = 30
    prefix: str = "syn"

    def __post_init__(self):
        if self.units not in UNITS_PER_METRE:
            raise ValueError(f"units must be one of {', '.join(UNITS_PER_METRE)}, got {self.units!r}")
        if self.up not in ("z", "y"):
            raise ValueError(f"up must be 'z' or 'y', got {self.up!r}")
        if self.n < 1:
            raise ValueError(f"n must be at least 1, got {self.n}")
        if not 1_000 <= self.vertices <= 2_000_000:
            raise ValueError(f"vertices must be between 1000 and 2000000, got {self.vertices}")
        for name in ("noise_mm", "posture_deg", "landmark_noise_mm", "shape_sigma", "yaw_deg", "offset_mm", "lift_mm"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value}")
        if self.columns < 1:
            raise ValueError(f"columns must be at least 1, got {self.columns}")

    def scan_id(self, index: int) -> str:
        return f"{self.prefix}{index:03d}"


@dataclass
class SyntheticScan:
    """One simulated scan, in its output frame and units (see the module docstring).

    ``vertices`` (n, 3) / ``faces`` (m, 3): the scan; ``landmarks`` (L, 3) annotated (noisy, snapped);
    ``gt`` the ground-truth arrays of ``gt/<id>.npz``; ``info`` the manifest entry.
    """

    scan_id: str
    vertices: np.ndarray
    faces: np.ndarray
    landmark_names: np.ndarray
    landmarks: np.ndarray
    gt: dict
    info: dict = field(default_factory=dict)


# ------------------------------------------------------------------ subject
def sample_subject(asset: BodyAsset, config: ScanSimConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Shape parameters (t,) and a posture (J, 3) axis-angle, radians, for one subject."""
    shape = rng.standard_normal(asset.n_components) * config.shape_sigma
    pose = np.zeros((asset.n_joints, 3))
    d = math.radians(config.posture_deg)
    limits = asset.joint_dof_limits.astype(np.float64)
    for name in POSTURE_JOINTS:
        hits = np.flatnonzero(asset.joint_names == name)
        if hits.size == 0:
            continue
        j = int(hits[0])
        lo = np.maximum(-d, limits[j, :, 0])
        hi = np.minimum(d, limits[j, :, 1])
        u = rng.random(3)
        pose[j] = np.where(hi > lo, lo + u * (hi - lo), 0.0)
    return shape, pose


def placement(config: ScanSimConfig, rng: np.random.Generator) -> tuple[float, np.ndarray]:
    """Yaw (degrees) and offset (3,) in metres of the subject on the scanner floor."""
    yaw = float(rng.uniform(-config.yaw_deg, config.yaw_deg))
    off = config.offset_mm / 1000.0
    offset = np.array([rng.uniform(-off, off), rng.uniform(-off, off), rng.uniform(0.0, config.lift_mm / 1000.0)])
    return yaw, offset


def butterfly(vertices: np.ndarray, faces: np.ndarray, iterations: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Modified-butterfly subdivision (pymeshlab); the input vertices stay first and unchanged."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int32)))
    ms.apply_filter("meshing_surface_subdivision_butterfly", iterations=iterations,
                    threshold=pymeshlab.PercentageValue(0.0))
    m = ms.current_mesh()
    return m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)


# ------------------------------------------------------------------ new topology
def _raycasting_scene(vertices: np.ndarray, faces: np.ndarray):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene(nthreads=1)
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)))
    return scene


def marching_cubes_remesh(vertices: np.ndarray, faces: np.ndarray, voxel: float, scene=None) -> tuple[np.ndarray, np.ndarray]:
    """A new watertight triangulation of a closed, smooth surface: marching cubes of its signed distance.

    The signed distance is evaluated on the corners of every grid cell that holds one of dense oriented
    surface samples (4 per voxel face, normals interpolated from the vertex normals) as the distance to
    the tangent plane of the nearest sample (Hoppe et al. 1992; a k-d tree query). The rest of the grid
    gets the sign of its connected region: outside for the region touching the grid border, one
    inside/outside ray-parity query (open3d) for every enclosed region. Returns vertices (n, 3) and
    outward faces (m, 3), lengths as the input.
    """
    import itertools

    import open3d as o3d
    import scipy.ndimage as ndi
    from scipy.spatial import cKDTree
    from skimage import measure

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    scene = scene if scene is not None else _raycasting_scene(v, f)
    vn = geometry.vertex_normals(v, f)
    lo = v.min(axis=0) - 3 * voxel
    shape = tuple(np.ceil((v.max(axis=0) + 3 * voxel - lo) / voxel).astype(int) + 2)

    area = geometry.face_areas(v, f)
    rng = np.random.default_rng(0)  # fixed: the samples only discretise the surface
    n_samples = int(4 * area.sum() / voxel**2)
    fid = np.minimum(np.searchsorted(np.cumsum(area) / area.sum(), rng.random(n_samples)), len(f) - 1)
    uv = rng.random((n_samples, 2))
    flip = uv.sum(axis=1) > 1
    uv[flip] = 1 - uv[flip]
    bary = np.column_stack([1 - uv.sum(axis=1), uv])
    points = np.vstack([v, np.einsum("kcx,kc->kx", v[f[fid]], bary)])
    normals = np.vstack([vn, np.einsum("kcx,kc->kx", vn[f[fid]], bary)])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)

    cell = np.floor((points - lo) / voxel).astype(np.int64)
    band = np.zeros(shape, dtype=bool)
    for corner in itertools.product((0, 1), repeat=3):
        band[tuple((cell + np.array(corner)).T)] = True
    idx = np.argwhere(band)
    q = idx * voxel + lo
    _, nearest = cKDTree(points).query(q)
    sdf = np.einsum("ij,ij->i", q - points[nearest], normals[nearest]).astype(np.float32)

    labels, n_labels = ndi.label(~band)
    border = np.unique(np.concatenate([labels[0].ravel(), labels[-1].ravel(), labels[:, 0].ravel(),
                                       labels[:, -1].ravel(), labels[:, :, 0].ravel(), labels[:, :, -1].ravel()]))
    region_sign = np.ones(n_labels + 1, dtype=np.float32)
    enclosed = np.setdiff1d(np.arange(1, n_labels + 1), border)
    if enclosed.size:  # one voxel per enclosed region (the body interior, air pockets) decides its sign
        boxes = ndi.find_objects(labels)
        probe = []
        for lab in enclosed:
            box = boxes[lab - 1]
            first = np.unravel_index(int(np.argmax(labels[box] == lab)), labels[box].shape)
            probe.append([sl.start + k for sl, k in zip(box, first)])
        probe = (np.asarray(probe) * voxel + lo).astype(np.float32)
        inside = scene.compute_occupancy(o3d.core.Tensor(probe)).numpy() > 0.5
        region_sign[enclosed] = np.where(inside, -1.0, 1.0)
    volume = region_sign[labels] * np.float32(3 * voxel)
    volume[tuple(idx.T)] = sdf
    mv, mf, _, _ = measure.marching_cubes(volume, 0.0, spacing=(voxel,) * 3, allow_degenerate=False)
    mv = mv.astype(np.float64) + lo
    mf = mf.astype(np.int64)
    if geometry.signed_volume(mv, mf) < 0:
        mf = mf[:, ::-1].copy()
    return mv, mf


# ------------------------------------------------------------------ scanner
def scanner_columns(config: ScanSimConfig) -> np.ndarray:
    """(C, 2) x, y of the scanner columns (scanner frame, metres)."""
    az = np.radians(45.0) + 2 * np.pi * np.arange(config.columns) / config.columns
    return config.column_radius_m * np.column_stack([np.cos(az), np.sin(az)])


def measured_vertices(vertices: np.ndarray, normals: np.ndarray, scene, config: ScanSimConfig) -> np.ndarray:
    """(n,) True where the virtual line-laser scanner measures the surface point (module docstring)."""
    import open3d as o3d

    n = len(vertices)
    cos_max = math.cos(math.radians(config.max_incidence_deg))
    origins = vertices + normals * 1.5e-3  # off the surface, so the ray does not hit its own face
    z = vertices[:, 2]
    measured = np.zeros(n, dtype=bool)
    for cx, cy in scanner_columns(config):
        seen = {}
        for name, dz in (("laser", 0.0), ("up", config.camera_offset_m), ("down", -config.camera_offset_m)):
            target = np.column_stack([np.full(n, cx), np.full(n, cy), np.clip(z + dz, 0.0, 2.3)])
            ray = target - vertices
            dist = np.linalg.norm(ray, axis=1)
            facing = np.einsum("ij,ij->i", ray, normals) > cos_max * dist
            ok = np.zeros(n, dtype=bool)
            cand = np.flatnonzero(facing & ~measured)
            if cand.size:
                rays = np.hstack([origins[cand], ray[cand]]).astype(np.float32)
                occluded = scene.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=1.0).numpy().astype(bool)
                ok[cand[~occluded]] = True
            seen[name] = ok
        measured |= seen["laser"] & (seen["up"] | seen["down"])
    return measured


def keep_faces(vertices: np.ndarray, faces: np.ndarray, face_mask: np.ndarray, min_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """The manifold sub-mesh of the faces in ``face_mask``, as scanner software delivers it.

    Cutting holes leaves "bow-tie" vertices where two fans of faces meet in one vertex; the faces around
    them are removed (twice, for bow-ties that the first pass creates). Components of fewer than
    ``min_faces`` faces are dropped last.
    """
    f = faces[face_mask]
    for _ in range(2):
        e = geometry.edges(f)
        key = np.sort(e, axis=1) @ np.array([len(vertices), 1], dtype=np.int64)
        _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
        boundary = e[counts[inverse.reshape(-1)] == 1]
        per_vertex = np.bincount(boundary.ravel(), minlength=len(vertices)) // 2  # boundary fans at a vertex
        bowtie = per_vertex > 1
        if not bowtie.any():
            break
        f = f[~bowtie[f].any(axis=1)]
    if len(f) == 0:
        raise ValueError("the virtual scanner measured no part of the body")
    n_comp, labels = geometry.vertex_components(f, len(vertices))
    counts = np.bincount(labels[f[:, 0]], minlength=n_comp)
    f = f[counts[labels[f[:, 0]]] >= min_faces]
    used = np.zeros(len(vertices), dtype=bool)
    used[f.ravel()] = True
    return vertices[used], (np.cumsum(used) - 1)[f]


def floating_blobs(body_vertices: np.ndarray, body_normals: np.ndarray, count: int, noise: float,
                   rng: np.random.Generator, scene) -> tuple[np.ndarray, np.ndarray, int]:
    """Up to ``count`` small noisy spheres (radius 3-12 mm) 3-15 cm off the body: vertices, faces, count."""
    import open3d as o3d
    import trimesh

    parts_v, parts_f, offset = [], [], 0
    tries = 0
    while len(parts_v) < count and tries < 50 * count:
        tries += 1
        k = int(rng.integers(len(body_vertices)))
        centre = body_vertices[k] + body_normals[k] * rng.uniform(0.03, 0.15)
        radius = rng.uniform(0.003, 0.012)
        if centre[2] < radius:
            continue
        clearance = scene.compute_distance(o3d.core.Tensor(centre[None].astype(np.float32))).numpy()[0]
        if clearance < radius + 0.02:
            continue
        sphere = trimesh.creation.icosphere(subdivisions=int(rng.integers(1, 3)))
        sv = np.asarray(sphere.vertices, np.float64)
        sv = centre + sv * radius * (1.0 + 0.25 * rng.standard_normal((len(sv), 1))) + rng.normal(0, noise, sv.shape)
        parts_v.append(sv)
        parts_f.append(np.asarray(sphere.faces, np.int64) + offset)
        offset += len(sv)
    if not parts_v:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), 0
    return np.vstack(parts_v), np.vstack(parts_f), len(parts_v)


def snap_landmarks(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Closest points (L, 3) on the mesh to ``points`` (L, 3)."""
    return geometry.SurfaceQuery(vertices, faces).closest(points).points


def output_frame(config: ScanSimConfig) -> ScanFrame:
    """The scan frame of the output files ('y' up = +Y up with the subject facing +Z)."""
    return ScanFrame(units=config.units, up=config.up)


def voxel_size(area_m2: float, target_vertices: int) -> float:
    """Marching-cubes voxel edge (m) that gives about ``target_vertices`` scan vertices for a surface area."""
    return math.sqrt(_MC_VERTEX_DENSITY * _SEEN_FRACTION * area_m2 / target_vertices)


# ------------------------------------------------------------------ one scan
def simulate_scan(asset: BodyAsset, config: ScanSimConfig, index: int) -> SyntheticScan:
    """Simulate scan number ``index`` (deterministic for ``(config.seed, index)``)."""
    t0 = time.perf_counter()
    rng = np.random.default_rng([int(config.seed), int(index)])
    shape, pose = sample_subject(asset, config, rng)
    yaw, offset = placement(config, rng)
    rot = rodrigues(np.array([0.0, 0.0, math.radians(yaw)]))
    posed, joints = asset.evaluate(shape=shape, pose=pose)
    place = lambda x: x @ rot.T + offset  # noqa: E731 - asset frame -> scanner frame, metres
    gt_v, gt_j = place(posed), place(joints)

    # true smooth surface, new dense topology, what the scanner measures
    true_v, true_f = butterfly(gt_v, asset.faces)
    scene = _raycasting_scene(true_v, true_f)
    voxel = voxel_size(float(geometry.face_areas(true_v, true_f).sum()), config.vertices)
    mc_v, mc_f = marching_cubes_remesh(true_v, true_f, voxel, scene)
    normals = geometry.vertex_normals(mc_v, mc_f)
    seen = measured_vertices(mc_v, normals, scene, config)
    scan_v, scan_f = keep_faces(mc_v, mc_f, seen[mc_f].all(axis=1), config.min_patch_faces)
    scan_n = geometry.vertex_normals(scan_v, scan_f)
    scan_v = scan_v + scan_n * rng.normal(0.0, config.noise_mm / 1000.0, (len(scan_v), 1))

    # landmarks: true on the smooth body, annotated with noise, snapped to the scan (before the blobs)
    true_query = geometry.SurfaceQuery(true_v, true_f)
    true_lm = true_query.closest(asset.landmarks_of(gt_v)).points
    noisy = true_lm + rng.normal(0.0, config.landmark_noise_mm / 1000.0, true_lm.shape)
    annotated = snap_landmarks(noisy, scan_v, scan_f)

    lo, hi = config.floaters
    blob_v, blob_f, n_blobs = floating_blobs(scan_v, scan_n, int(rng.integers(lo, hi + 1)), config.noise_mm / 1000.0,
                                             rng, scene)
    all_v = np.vstack([scan_v, blob_v])
    all_f = np.vstack([scan_f, blob_f + len(scan_v)])

    frame = output_frame(config)
    to_scan = np.eye(4)
    to_scan[:3, :3] = frame.rotation.T / frame.scale @ rot
    to_scan[:3, 3] = frame.from_canonical(offset)
    lm_names = np.asarray(asset.landmark_names)
    lm_faces = asset.landmark_faces.astype(np.int32)
    lm_bary = asset.landmark_barycentrics.astype(np.float32)
    gt = {
        "vertices": frame.from_canonical(gt_v).astype(np.float32),
        "faces": asset.faces.astype(np.int32),
        "landmark_names": lm_names,
        "landmark_faces": lm_faces,
        "landmark_barycentrics": lm_bary,
        "landmark_vertex": asset.faces[lm_faces, np.argmax(lm_bary, axis=1)].astype(np.int64),
        "landmarks": frame.from_canonical(true_lm),
        "stature_mm": np.float64(1000.0 * (gt_v[:, 2].max() - gt_v[:, 2].min())),
        "shape": shape,
        "pose": pose,
        "joint_names": np.asarray(asset.joint_names),
        "joints": frame.from_canonical(gt_j),
        "to_scan": to_scan,
        "units": np.str_(config.units),
        "up": np.str_(config.up),
    }
    scan_id = config.scan_id(index)
    edges, _ = geometry.unique_edges(scan_f)
    info = {
        "id": scan_id,
        "file": f"scans/{scan_id}.ply",
        "landmarks": f"landmarks/{scan_id}.pp",
        "stature_mm": round(float(gt["stature_mm"]), 1),
        "n_vertices": int(len(all_v)),
        "n_faces": int(len(all_f)),
        "yaw_deg": round(yaw, 2),
        "params": {
            "shape": [round(float(x), 4) for x in shape],
            "pose_deg": {str(asset.joint_names[j]): [round(float(x), 3) for x in np.degrees(pose[j])]
                         for j in np.flatnonzero(np.abs(pose).sum(axis=1) > 0)},
            "offset_mm": [round(float(x), 2) for x in 1000 * offset],
            "floaters": n_blobs,
            "voxel_mm": round(1000 * voxel, 3),
            "measured_fraction": round(float(seen.mean()), 4),
        },
        "edge_mm": round(float(1000 * np.linalg.norm(scan_v[edges[:, 0]] - scan_v[edges[:, 1]], axis=1).mean()), 3),
        "seconds": round(time.perf_counter() - t0, 2),
    }
    return SyntheticScan(scan_id=scan_id, vertices=frame.from_canonical(all_v), faces=all_f, landmark_names=lm_names,
                         landmarks=frame.from_canonical(annotated), gt=gt, info=info)


# ------------------------------------------------------------------ files
def npz_bytes(arrays: dict) -> bytes:
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def write_scan(scan: SyntheticScan, out_dir: str | Path, overwrite: bool = False) -> dict:
    """Write one scan's ``scans/``, ``landmarks/`` and ``gt/`` files atomically; returns its manifest entry."""
    from formats.atomic import write_bytes

    out = Path(out_dir)
    sid = scan.scan_id
    write_bytes(out / "scans" / f"{sid}.ply", mesh_bytes(scan.vertices, scan.faces), overwrite)
    write_bytes(out / "landmarks" / f"{sid}.pp", pp_text(scan.landmark_names, scan.landmarks, f"{sid}.ply").encode(), overwrite)
    write_bytes(out / "landmarks" / f"{sid}.csv", csv_text(scan.landmark_names, scan.landmarks).encode(), overwrite)
    write_bytes(out / "gt" / f"{sid}.npz", npz_bytes(scan.gt), overwrite)
    return scan.info


@dataclass(frozen=True)
class _ScanJob:
    asset_path: str | None
    asset: BodyAsset | None
    config: ScanSimConfig
    index: int
    out_dir: str
    overwrite: bool

    def __call__(self) -> dict:
        return write_scan(simulate_scan(self._asset(), self.config, self.index), self.out_dir, self.overwrite)

    def _asset(self) -> BodyAsset:
        if self.asset is not None:
            return self.asset
        from formats import load_asset

        return load_asset(self.asset_path)


def _run_job(job: _ScanJob) -> dict:
    return job()


def simulate_scans(asset: BodyAsset | str | Path, out_dir: str | Path, config: ScanSimConfig = ScanSimConfig(),
                   mapper: Mapper = serial_map, overwrite: bool = False,
                   progress: bool = True) -> Path:
    """Simulate ``config.n`` scans into ``out_dir`` (dev-set layout) and write ``manifest.json`` last.

    ``asset``: a BodyAsset, or a path / 'default' (then each worker loads it). ``mapper``: a job mapper
    (``formats.jobs``: ``mapper(fn, items)`` yields ``(index, result or exception)``); default: in
    this process. Refuses an ``out_dir`` holding a manifest or scans unless ``overwrite``. Returns the
    manifest path. A failed scan raises after the others are written (no manifest then).
    """
    from formats.atomic import OutputError, make_dir, write_json

    out = Path(out_dir)
    manifest_path = out / "manifest.json"
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out} is a file, expected an output folder")
    if not overwrite and (manifest_path.exists() or any((out / sub).is_dir() and any((out / sub).iterdir())
                                                       for sub in ("scans", "landmarks", "gt"))):
        raise OutputError(f"{out} already holds a scan set; refusing to overwrite it (pass --overwrite to replace it)")
    make_dir(out)
    for sub in ("scans", "landmarks", "gt"):
        (out / sub).mkdir(exist_ok=True)
    if isinstance(asset, BodyAsset):
        asset_obj, asset_path, loaded = asset, None, asset
    else:
        from formats import load_asset

        loaded = load_asset(asset)
        asset_obj, asset_path = None, str(asset)
    jobs = [_ScanJob(asset_path, asset_obj, config, i, str(out), overwrite) for i in range(config.n)]
    entries: list[dict | None] = [None] * config.n
    failures = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=config.n, desc="synth scans", unit="scan")
    t0 = time.perf_counter()
    for i, result in mapper(_run_job, jobs):
        if isinstance(result, BaseException):
            failures.append(f"{config.scan_id(i)}: {result.__class__.__name__}: {result}")
        else:
            entries[i] = result
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    if failures:
        raise RuntimeError("scan simulation failed for " + "; ".join(failures))
    settings = asdict(config)
    manifest = {
        "units": config.units,
        "up": config.up,
        "noise_mm": config.noise_mm,
        "landmark_noise_mm": config.landmark_noise_mm,
        "pose_deg": config.posture_deg,
        "edge_mm": round(float(np.mean([e["edge_mm"] for e in entries])), 3),
        "seed": config.seed,
        "generator": "statbody synth scans",
        "asset": {"name": loaded.metadata.get("name"), "asset_version": loaded.asset_version,
                  "checksum": loaded.metadata.get("checksum")},
        "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in settings.items()},
        "seconds": round(time.perf_counter() - t0, 2),
        "subjects": entries,
    }
    write_json(manifest_path, manifest, overwrite)
    return manifest_path
