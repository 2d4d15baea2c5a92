"""Body scans in: load (PLY/OBJ/STL, binary or ASCII), clean, detect units and up axis; meshes out (PLY).

- :func:`load_mesh` reads a triangle mesh with trimesh (no processing) and refuses empty meshes, point
  clouds and out-of-range face indices with a :class:`ScanError` naming the file.
- :func:`clean_mesh` drops vertices with non-finite coordinates (NaN or inf, as some scanners write for
  missed points) together with the faces that use them, merges duplicate vertices, drops degenerate and
  duplicate faces, drops small disconnected components ("floaters") and makes the orientation consistent
  and outward. It counts what it removed (:class:`CleanReport`); registration turns a non-zero count of
  non-finite vertices into a warning naming the scan and the count (``shapemodel.batch``), since such a
  scan is usable but its file is suspect.
- :class:`ScanFrame` is a scan's units and up axis; ``to_canonical`` maps its coordinates into the
  canonical frame used inside the pipeline: **metres, right-handed, +Z up** (origin and heading as
  scanned), ``from_canonical`` maps back. :func:`detect_frame` finds the up axis from the head-top and
  heel landmarks and the units from the stature, with optional overrides, and refuses bodies no unit
  makes plausible.
- :func:`write_ply` writes a binary PLY atomically (``formats.atomic``), never replacing a file unless
  asked.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from . import geometry
from .landmarks import LandmarkScheme

MESH_SUFFIXES = (".ply", ".obj", ".stl")
UNITS_PER_METRE = {"mm": 1000.0, "cm": 100.0, "m": 1.0}
# plausible standing statures, metres (children to very tall adults); the unit ranges do not overlap
STATURE_RANGE_M = (0.5, 2.6)

# rotation taking each possible scan up axis to +Z (canonical = R @ x), all proper rotations
_UP_ROTATIONS = {
    "z": np.eye(3),
    "-z": np.diag([1.0, -1.0, -1.0]),
    "y": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),  # y-up, facing +Z  ->  z-up, facing -Y
    "-y": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),
    "x": np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]]),
    "-x": np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]),
}
UP_AXES = tuple(_UP_ROTATIONS)


class ScanError(ValueError):
    """A scan file that cannot be used (the message names the file and the problem)."""


# ------------------------------------------------------------------ loading
def load_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (n, 3) float64 and faces (m, 3) int64 of a PLY/OBJ/STL triangle mesh, as stored."""
    path = Path(path)
    if not path.is_file():
        raise ScanError(f"scan {path} does not exist")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise ScanError(f"{path}: unsupported mesh type {path.suffix!r}; expected {', '.join(MESH_SUFFIXES)}")
    try:
        loaded = trimesh.load(path, process=False)
    except Exception as exc:  # trimesh raises many types for malformed files
        raise ScanError(f"{path}: cannot read the mesh ({exc.__class__.__name__}: {exc})") from None
    if isinstance(loaded, trimesh.Scene):
        meshes = [g for g in loaded.geometry.values() if isinstance(g, trimesh.Trimesh)]
        if not meshes:
            raise ScanError(f"{path}: the file holds no triangle mesh (empty, or only points/lines)")
        loaded = trimesh.util.concatenate(meshes)
    if isinstance(loaded, trimesh.PointCloud) or not hasattr(loaded, "faces"):
        raise ScanError(f"{path}: the file is a point cloud ({len(loaded.vertices)} points, no faces); "
                        "registration needs a triangle mesh (reconstruct a surface first)")
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    faces = np.asarray(loaded.faces, dtype=np.int64)
    if len(faces) == 0:
        raise ScanError(f"{path}: the mesh has {len(vertices)} vertices and no triangles")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ScanError(f"{path}: faces have shape {faces.shape}, expected triangles (m, 3)")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ScanError(f"{path}: face indices outside 0..{len(vertices) - 1}")
    return vertices, faces


# ------------------------------------------------------------------ cleaning
@dataclass(frozen=True)
class CleanReport:
    """What :func:`clean_mesh` removed or changed (counts)."""

    input_vertices: int
    input_faces: int
    nonfinite_vertices: int
    nonfinite_faces: int
    merged_vertices: int
    degenerate_faces: int
    duplicate_faces: int
    dropped_components: int
    dropped_component_faces: int
    reoriented_faces: int
    vertices: int
    faces: int

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def _unique_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First index of each distinct row of ``a`` (n, 3), in order of appearance, and the (n,) inverse."""
    a = np.ascontiguousarray(a)
    if a.dtype.kind == "i" and len(a) and int(a.max()) < 2_000_000 and int(a.min()) >= 0:
        n = int(a.max()) + 1
        keys = (a[:, 0] * n + a[:, 1]) * n + a[:, 2]  # exact for n < 2e6
    else:
        keys = a.view(np.dtype((np.void, a.dtype.itemsize * a.shape[1]))).ravel()
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(first)  # distinct rows in order of first appearance (keeps a mesh's vertex order)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return first[order], rank[inverse.reshape(-1)]


def clean_mesh(vertices: np.ndarray, faces: np.ndarray, min_component_fraction: float = 0.01,
               source: str = "mesh") -> tuple[np.ndarray, np.ndarray, CleanReport]:
    """Clean a scan mesh; returns vertices (n', 3), faces (m', 3) and a :class:`CleanReport`.

    Components whose area is below ``min_component_fraction`` of the largest component's are dropped
    (floaters); exact duplicate vertices are merged (STL stores each triangle's corners separately);
    faces with repeated corners or zero area and repeated faces are dropped; orientation is made
    consistent (libigl BFS) and outward (positive volume) where it was not.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n_in, m_in = len(v), len(f)

    finite = np.isfinite(v).all(axis=1)
    finite_faces = finite[f].all(axis=1)
    f = f[finite_faces]
    f = (np.cumsum(finite) - 1)[f]
    v = v[finite]

    first, inverse = _unique_rows(v)
    merged = len(v) - len(first)
    f = inverse[f]
    v = v[first]

    area = geometry.face_areas(v, f)
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    degenerate = repeated | ~(area > 0)
    f, area = f[~degenerate], area[~degenerate]
    keep, _ = _unique_rows(np.sort(f, axis=1))
    duplicates = len(f) - len(keep)
    f, area = f[keep], area[keep]
    if len(f) == 0:
        raise ScanError(f"{source}: no valid triangles left after removing degenerate faces")

    n_comp, labels = geometry.vertex_components(f, len(v))
    face_label = labels[f[:, 0]]
    comp_area = np.bincount(face_label, weights=area, minlength=n_comp)
    keep_comp = comp_area >= min_component_fraction * comp_area.max()
    keep_face = keep_comp[face_label]
    dropped_components = int((~keep_comp & (np.bincount(face_label, minlength=n_comp) > 0)).sum())
    dropped_faces = int((~keep_face).sum())
    f = f[keep_face]

    used = np.zeros(len(v), dtype=bool)
    used[f.ravel()] = True
    remap = np.cumsum(used) - 1
    v, f = v[used], remap[f]

    reoriented = 0
    if geometry.manifold_report(f).inconsistent_edges:
        import igl

        f_new, _ = igl.bfs_orient(f)
        reoriented = int((f_new != f).any(axis=1).sum())
        f = np.asarray(f_new, dtype=np.int64)
    if geometry.signed_volume(v, f) < 0:
        f = f[:, ::-1].copy()
        reoriented = len(f)

    report = CleanReport(
        input_vertices=n_in, input_faces=m_in, nonfinite_vertices=int((~finite).sum()),
        nonfinite_faces=int((~finite_faces).sum()), merged_vertices=int(merged),
        degenerate_faces=int(degenerate.sum()), duplicate_faces=int(duplicates), dropped_components=dropped_components,
        dropped_component_faces=dropped_faces, reoriented_faces=reoriented, vertices=len(v), faces=len(f),
    )
    return v, f, report


# ------------------------------------------------------------------ frames
@dataclass(frozen=True)
class ScanFrame:
    """A scan's units and up axis. Canonical coordinates = ``R @ x / units_per_metre`` (metres, +Z up)."""

    units: str  # "mm" | "cm" | "m"
    up: str  # the scan's up axis: "x", "y", "z", "-x", "-y", "-z"
    detected: dict = field(default_factory=dict, compare=False)  # evidence: stature, axis agreement

    @property
    def scale(self) -> float:
        """Metres per scan unit."""
        return 1.0 / UNITS_PER_METRE[self.units]

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) rotation from scan axes to canonical axes."""
        return _UP_ROTATIONS[self.up]

    def to_canonical(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) scan coordinates -> canonical metres, +Z up."""
        return (np.asarray(points, dtype=np.float64) @ self.rotation.T) * self.scale

    def from_canonical(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) canonical metres -> the scan's own coordinates and units."""
        return (np.asarray(points, dtype=np.float64) / self.scale) @ self.rotation

    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous scan -> canonical transform."""
        m = np.eye(4)
        m[:3, :3] = self.rotation * self.scale
        return m

    def to_dict(self) -> dict:
        return {"units": self.units, "up": self.up, "to_canonical": self.matrix().tolist(), **self.detected}


def detect_up(landmarks: np.ndarray, scheme: LandmarkScheme, source: str = "scan", min_cos: float = 0.9) -> tuple[str, float]:
    """The scan axis closest to heels -> head top, and the cosine between them (ScanError if ambiguous)."""
    heels = landmarks[[scheme.index(n) for n in scheme.heels]].mean(axis=0)
    up = landmarks[scheme.index(scheme.head_top)] - heels
    norm = np.linalg.norm(up)
    if norm == 0:
        raise ScanError(f"{source}: head top {scheme.head_top!r} coincides with the heels; cannot find the up axis")
    u = up / norm
    axis = int(np.argmax(np.abs(u)))
    cos = float(abs(u[axis]))
    if cos < min_cos:
        raise ScanError(
            f"{source}: the heels -> {scheme.head_top} direction {np.round(u, 2).tolist()} is {np.degrees(np.arccos(cos)):.0f} deg "
            "off every axis; the body is not standing along an axis (pass --up x|y|z if it is)"
        )
    return ("-" if u[axis] < 0 else "") + "xyz"[axis], cos


def detect_frame(vertices: np.ndarray, landmarks: np.ndarray, scheme: LandmarkScheme, units: str = "auto",
                 up: str = "auto", source: str = "scan") -> ScanFrame:
    """Units and up axis of a scan (cleaned vertices (n, 3), landmarks (L, 3), both in scan coordinates).

    ``up="auto"``: the axis along heels -> head top. ``units="auto"``: the unit that makes the stature
    (extent along up) a plausible 0.5-2.6 m. Explicit values are checked the same way; a body standing
    on its head in the given up axis, or of implausible stature in every unit, is a ScanError.
    """
    if up == "auto":
        up_axis, cos = detect_up(landmarks, scheme, source)
    else:
        if up not in _UP_ROTATIONS:
            raise ValueError(f"unknown up axis {up!r}; expected auto or one of {', '.join(UP_AXES)}")
        up_axis, cos = up, None
    rot = _UP_ROTATIONS[up_axis]
    height = (vertices @ rot.T)[:, 2]
    lm_height = (landmarks @ rot.T)[:, 2]
    heels = lm_height[[scheme.index(n) for n in scheme.heels]].mean()
    if lm_height[scheme.index(scheme.head_top)] <= heels:
        raise ScanError(f"{source}: with up = {up_axis}, the head top {scheme.head_top!r} is not above the heels "
                        "(wrong --up, or not a standing body)")
    stature = float(height.max() - height.min())
    lo, hi = STATURE_RANGE_M
    if units == "auto":
        fits = [u for u, k in UNITS_PER_METRE.items() if lo <= stature / k <= hi]
        if not fits:
            raise ScanError(
                f"{source}: the body is {stature:.4g} units tall along {up_axis}, which is {stature / 1000:.3g} m in mm, "
                f"{stature / 100:.3g} m in cm or {stature:.3g} m in m; none is a plausible stature "
                f"({lo}-{hi} m). Is this a whole standing body?"
            )
        unit = fits[0]
    else:
        if units not in UNITS_PER_METRE:
            raise ValueError(f"unknown units {units!r}; expected auto, mm, cm or m")
        unit = units
        metres = stature / UNITS_PER_METRE[unit]
        if not lo <= metres <= hi:
            raise ScanError(f"{source}: in {unit} the body is {metres:.3g} m tall, not a plausible stature ({lo}-{hi} m); "
                            "check --units")
    detected = {"stature_m": round(stature / UNITS_PER_METRE[unit], 4)}
    if cos is not None:
        detected["up_axis_cos"] = round(cos, 4)
    return ScanFrame(units=unit, up=up_axis, detected=detected)


def surface_frames(vertices: np.ndarray, units: str = "auto", up: str = "auto", source: str = "scan",
                   axis_share: float = 0.85) -> list[ScanFrame]:
    """Candidate frames of a scan without landmarks (cleaned vertices (n, 3), scan coordinates).

    ``up="auto"``: every axis whose extent is at least ``axis_share`` of the longest one, in both signs
    (a standing body is longest along up; arms spread as wide as the body is tall leave two axes); which
    sign and axis is right is for the model fit to decide. Units: as :func:`detect_frame`, from the extent
    along the axis. A mesh no unit makes a plausible stature along any candidate is a ScanError.
    """
    v = np.asarray(vertices, dtype=np.float64)
    extent = np.ptp(v, axis=0)
    if up == "auto":
        axes = [a for a in range(3) if extent[a] >= axis_share * extent.max()]
        ups = [s + "xyz"[a] for a in axes for s in ("", "-")]
    elif up in _UP_ROTATIONS:
        ups = [up]
    else:
        raise ValueError(f"unknown up axis {up!r}; expected auto or one of {', '.join(UP_AXES)}")
    if units != "auto" and units not in UNITS_PER_METRE:
        raise ValueError(f"unknown units {units!r}; expected auto, mm, cm or m")
    lo, hi = STATURE_RANGE_M
    frames, tried = [], []
    for axis in ups:
        stature = float(extent["xyz".index(axis[-1])])
        fits = [u for u, k in UNITS_PER_METRE.items() if lo <= stature / k <= hi] if units == "auto" else \
            ([units] if lo <= stature / UNITS_PER_METRE[units] <= hi else [])
        tried.append(f"{stature:.4g} units along {axis[-1]}")
        if fits:
            frames.append(ScanFrame(units=fits[0], up=axis, detected={
                "stature_m": round(stature / UNITS_PER_METRE[fits[0]], 4), "up_from": "surface extent"}))
    if not frames:
        unit_text = "any unit (mm, cm, m)" if units == "auto" else units
        raise ScanError(f"{source}: the mesh is {', '.join(dict.fromkeys(tried))}; in {unit_text} none is a plausible "
                        f"stature ({lo}-{hi} m). Is this a whole standing body? (check --units/--up)")
    return frames


# ------------------------------------------------------------------ writing
def mesh_bytes(vertices: np.ndarray, faces: np.ndarray, file_type: str = "ply") -> bytes:
    """A mesh encoded as binary PLY (float32 coordinates) or another trimesh export type."""
    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float32), np.asarray(faces, dtype=np.int64), process=False)
    return mesh.export(file_type=file_type)


def write_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray, overwrite: bool = False) -> Path:
    """Atomically write a binary PLY (vertices (n, 3), faces (m, 3))."""
    from formats.atomic import write_bytes

    return write_bytes(path, mesh_bytes(vertices, faces), overwrite)
