"""The registration template: choosing the reference scan and preparing a clean, small mesh from it.

- :func:`choose_reference`: the scan whose landmark configuration is closest (Procrustes distance) to
  the generalised-Procrustes mean of all configurations. Similarity-invariant, so units, up axis and
  placement do not matter.
- :func:`prepare_template`: hole closing, quadric-error decimation to about ``n_vertices`` (curvature
  adaptive, quality-preserving; pymeshlab), a watertight, manifold, outward-oriented check, and the
  landmarks placed on the result as face ids + barycentric coordinates (as the asset stores them).
- :func:`template_from_mesh`: a user-supplied template mesh with its own landmark file, used as given.

A :class:`Template` lives in the canonical frame (metres, +Z up) and remembers the frame of the scan or
mesh it came from, so it can be written back in that frame (:func:`write_template`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from . import geometry
from .io import ScanError, ScanFrame, clean_mesh, detect_frame, load_mesh, write_ply
from .landmarks import LandmarkScheme, load_scan_landmarks, write_landmarks_json


@dataclass(frozen=True, eq=False)
class Template:
    """A template mesh with landmarks, canonical frame (metres, +Z up).

    Attributes:
        vertices: (k, 3) float64 metres.
        faces: (m, 3) int64, counter-clockwise from outside.
        landmark_names: (L,) landmark names (the scheme's order).
        landmark_faces: (L,) int64 face holding each landmark.
        landmark_barycentrics: (L, 3) float64 barycentric coordinates in that face.
        source_frame: frame of the mesh the template came from (for writing it back).
        source: provenance (reference scan id/path, or the user's template file).
        derived_landmarks: landmarks found from the surface itself (``shapemodel.features``), as
            ``{name: {"face": int, "barycentric": [b0, b1, b2]}}``; empty when none was found.
    """

    vertices: np.ndarray
    faces: np.ndarray
    landmark_names: tuple[str, ...]
    landmark_faces: np.ndarray
    landmark_barycentrics: np.ndarray
    source_frame: ScanFrame
    source: dict = field(default_factory=dict)
    derived_landmarks: dict = field(default_factory=dict)

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    def landmarks_of(self, vertices: np.ndarray) -> np.ndarray:
        """(L, 3) landmark positions on vertices (k, 3) in this template's topology."""
        return geometry.points_on_faces(vertices, self.faces, self.landmark_faces, self.landmark_barycentrics)

    @cached_property
    def landmark_positions(self) -> np.ndarray:
        """(L, 3) template landmarks, metres."""
        return self.landmarks_of(self.vertices)

    def derived_positions(self, vertices: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """{name: (3,) position} of the derived landmarks on ``vertices`` (default: the template's)."""
        v = self.vertices if vertices is None else vertices
        return {name: np.asarray(d["barycentric"]) @ v[self.faces[d["face"]]] for name, d in self.derived_landmarks.items()}

    @cached_property
    def laplacian(self):
        """(k, k) sparse uniform graph Laplacian of the template."""
        return geometry.graph_laplacian(self.faces, self.n_vertices)

    @cached_property
    def digest(self) -> str:
        """Content hash (vertices, faces, landmarks) identifying this template in caches."""
        h = hashlib.sha256()
        for a in (self.vertices, self.faces, self.landmark_faces, self.landmark_barycentrics):
            h.update(np.ascontiguousarray(a).tobytes())
        h.update("\0".join(self.landmark_names).encode())
        h.update(json.dumps(self.derived_landmarks, sort_keys=True).encode())
        return h.hexdigest()[:16]

    def info(self) -> dict:
        """JSON-ready description: counts, landmarks (face + barycentrics + position), frame, quality."""
        rep = geometry.manifold_report(self.faces)
        return {
            "n_vertices": self.n_vertices,
            "n_faces": len(self.faces),
            "watertight": rep.watertight,
            "oriented": rep.oriented,
            "digest": self.digest,
            "source": self.source,
            "source_frame": self.source_frame.to_dict(),
            "derived_landmarks": self.derived_landmarks,
            "landmarks": {
                str(n): {"face": int(f), "barycentric": [float(x) for x in b], "position_m": [float(x) for x in p]}
                for n, f, b, p in zip(self.landmark_names, self.landmark_faces, self.landmark_barycentrics,
                                      self.landmark_positions)
            },
        }


# ------------------------------------------------------------------ reference choice
def _normalise(config: np.ndarray) -> np.ndarray:
    c = config - config.mean(axis=0)
    return c / np.linalg.norm(c)


def _rotate_onto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a`` (centred, unit size) rotated to best fit ``b`` (the rotation of ``geometry.similarity``)."""
    return a @ geometry.similarity(a, b)[1].T


def procrustes_mean(configs: np.ndarray, iterations: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Generalised Procrustes analysis of landmark configurations (N, L, 3).

    Returns the mean shape (L, 3) (centred, unit size) and each configuration's Procrustes distance to
    it (N,) after optimal similarity alignment.
    """
    shapes = np.stack([_normalise(c) for c in np.asarray(configs, dtype=np.float64)])
    mean = shapes[0]
    for _ in range(iterations):
        aligned = np.stack([_rotate_onto(s, mean) for s in shapes])
        new_mean = _normalise(aligned.mean(axis=0))
        if np.linalg.norm(new_mean - mean) < 1e-10:
            break
        mean = new_mean
    aligned = np.stack([_rotate_onto(s, mean) for s in shapes])
    return mean, np.linalg.norm(aligned - mean, axis=(1, 2))


def layout_residuals(points: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(L,) distances between ``points`` (L, 3) similarity-aligned onto ``reference`` (L, 3) and it, in
    ``reference``'s units: how far each landmark is from where the reference layout puts it."""
    a = points - points.mean(axis=0)
    b = reference - reference.mean(axis=0)
    size_b = np.linalg.norm(b)
    return np.linalg.norm(_rotate_onto(a / np.linalg.norm(a), b / size_b) * size_b - b, axis=1)


def choose_reference(landmark_sets: dict[str, np.ndarray]) -> tuple[str, dict[str, float]]:
    """The scan id whose landmarks (L, 3), any units/frame) are closest to the Procrustes mean.

    Returns the id and every scan's Procrustes distance (unitless, for the report).
    """
    if not landmark_sets:
        raise ValueError("no scans with landmarks to choose a reference from")
    ids = sorted(landmark_sets)
    _, dist = procrustes_mean(np.stack([landmark_sets[i] for i in ids]))
    return ids[int(np.argmin(dist))], {i: float(d) for i, d in zip(ids, dist)}


# ------------------------------------------------------------------ preparation
def place_landmarks(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, threads: int = 1
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest surface points of ``points`` (L, 3): face ids (L,), barycentrics (L, 3), distances (L,)."""
    hits = geometry.SurfaceQuery(vertices, faces, threads).closest(points)
    return hits.face_ids, hits.barycentrics, hits.distance


def decimate_closed(vertices: np.ndarray, faces: np.ndarray, n_vertices: int, source: str = "template") -> tuple[np.ndarray, np.ndarray]:
    """Close every hole, then quadric-decimate to about ``n_vertices`` (pymeshlab); watertight result.

    Raises ScanError when the result is not a watertight, manifold, single-component mesh.
    """
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int32)))
    ms.meshing_repair_non_manifold_edges()
    ms.meshing_repair_non_manifold_vertices()
    ms.meshing_close_holes(maxholesize=len(faces), selfintersection=False, newfaceselected=False)
    if len(ms.current_mesh().face_matrix()) > 2 * n_vertices:
        ms.meshing_decimation_quadric_edge_collapse(  # every parameter given: pymeshlab reuses left-out ones
            targetfacenum=max(2 * n_vertices - 4, 8), targetperc=0.0, qualitythr=0.5, preserveboundary=False,
            boundaryweight=1.0, preservenormal=True, preservetopology=True, optimalplacement=True,
            planarquadric=True, planarweight=0.001, qualityweight=False, autoclean=True, selected=False,
        )
    ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    v, f = np.asarray(m.vertex_matrix(), dtype=np.float64), np.asarray(m.face_matrix(), dtype=np.int64)
    rep = geometry.manifold_report(f)
    n_comp, _ = geometry.vertex_components(f, len(v))
    if not rep.watertight or n_comp != 1:
        raise ScanError(
            f"{source}: template preparation left {rep.boundary_edges} boundary and {rep.nonmanifold_edges} non-manifold "
            f"edges in {n_comp} component(s); the reference scan may have holes too large to close (choose another --reference)"
        )
    if not rep.oriented:
        import igl

        f = np.asarray(igl.bfs_orient(f)[0], dtype=np.int64)
    if geometry.signed_volume(v, f) < 0:
        f = f[:, ::-1].copy()
    return v, f


def prepare_template(scan_path: str | Path, scheme: LandmarkScheme, n_vertices: int = 3000, units: str = "auto",
                     up: str = "auto", landmark_path: str | Path | None = None, min_component_fraction: float = 0.01,
                     landmark_tolerance_mm: float = 10.0) -> Template:
    """A watertight ~``n_vertices`` template from a reference scan and its landmark file.

    The scan is cleaned, converted to the canonical frame, closed and decimated; its landmarks are
    checked against the surface (ScanError naming those farther than ``landmark_tolerance_mm``) and
    placed on the template.
    """
    scan_path = Path(scan_path)
    v, f = load_mesh(scan_path)
    v, f, _ = clean_mesh(v, f, min_component_fraction, source=str(scan_path))
    lm, lm_path = load_scan_landmarks(scan_path, scheme, landmark_path)
    frame = detect_frame(v, lm, scheme, units, up, source=str(scan_path))
    v, lm = frame.to_canonical(v), frame.to_canonical(lm)
    check_landmarks_on_surface(v, f, lm, scheme, landmark_tolerance_mm / 1000.0, str(lm_path))
    tv, tf = decimate_closed(v, f, n_vertices, source=str(scan_path))
    lf, lb, _ = place_landmarks(tv, tf, lm)
    derived, notes = derive_landmarks(tv, tf, lm, scheme)
    return Template(tv, tf, scheme.names, lf, lb, frame,
                    source={"kind": "reference scan", "id": scan_path.stem, "path": str(scan_path),
                            "landmarks": str(lm_path), "requested_vertices": int(n_vertices), **notes},
                    derived_landmarks=derived)


def template_from_mesh(mesh_path: str | Path, landmark_path: str | Path, scheme: LandmarkScheme, units: str = "auto",
                       up: str = "auto", landmark_tolerance_mm: float = 10.0) -> Template:
    """A user-supplied template mesh (any frame/units, detected or given) with its own landmark file.

    The mesh is used as given (only exact duplicates and degenerate faces are removed); it must be a
    single connected surface.
    """
    mesh_path = Path(mesh_path)
    v, f = load_mesh(mesh_path)
    v, f, report = clean_mesh(v, f, min_component_fraction=0.0, source=str(mesh_path))
    n_comp, _ = geometry.vertex_components(f, len(v))
    if n_comp != 1:
        raise ScanError(f"{mesh_path}: a template must be one connected surface, this one has {n_comp} parts")
    lm, lm_path = load_scan_landmarks(mesh_path, scheme, landmark_path)
    frame = detect_frame(v, lm, scheme, units, up, source=str(mesh_path))
    v, lm = frame.to_canonical(v), frame.to_canonical(lm)
    check_landmarks_on_surface(v, f, lm, scheme, landmark_tolerance_mm / 1000.0, str(lm_path))
    lf, lb, _ = place_landmarks(v, f, lm)
    derived, notes = derive_landmarks(v, f, lm, scheme)
    return Template(v, f, scheme.names, lf, lb, frame,
                    source={"kind": "user template", "path": str(mesh_path), "landmarks": str(lm_path),
                            "cleaning": report.to_dict(), **notes},
                    derived_landmarks=derived)


def derive_landmarks(vertices: np.ndarray, faces: np.ndarray, landmarks: np.ndarray, scheme: LandmarkScheme
                     ) -> tuple[dict, dict]:
    """Surface-derived landmarks of a template (``shapemodel.features``) as face + barycentrics, and notes
    on the ones not found."""
    from .features import find_crotch

    point, why = find_crotch(geometry.SurfaceQuery(vertices, faces), landmarks, scheme)
    if point is None:
        return {}, {"derived_landmarks_missing": {"crotch": why}}
    face, bary, _ = place_landmarks(vertices, faces, point[None])
    return {"crotch": {"face": int(face[0]), "barycentric": [float(b) for b in bary[0]]}}, {}


def check_landmarks_on_surface(vertices: np.ndarray, faces: np.ndarray, landmarks: np.ndarray, scheme: LandmarkScheme,
                               tolerance: float, source: str, query: geometry.SurfaceQuery | None = None) -> np.ndarray:
    """Distances (L,) of landmarks to the surface; ScanError naming each one farther than ``tolerance``.

    Lengths in the vertices' units (canonical: metres; the message reports mm).
    """
    query = query or geometry.SurfaceQuery(vertices, faces)
    d = query.closest(landmarks).distance
    far = np.flatnonzero(d > tolerance)
    if far.size:
        listing = ", ".join(f"{scheme.names[i]} {d[i] * 1000:.1f} mm" for i in far)
        raise ScanError(f"{source}: landmark(s) off the scan surface by more than {tolerance * 1000:g} mm: {listing}")
    return d


# ------------------------------------------------------------------ files
def write_template(template: Template, out_dir: str | Path, overwrite: bool = False) -> dict[str, Path]:
    """``template.ply`` and ``template_landmarks.json`` ({name: [x, y, z]}) in the source frame and units."""
    out_dir = Path(out_dir)
    frame = template.source_frame
    paths = {
        "mesh": write_ply(out_dir / "template.ply", frame.from_canonical(template.vertices), template.faces, overwrite),
        "landmarks": write_landmarks_json(out_dir / "template_landmarks.json", template.landmark_names,
                                          frame.from_canonical(template.landmark_positions), overwrite),
    }
    return paths
