"""Calibrated cameras: EasyMocap / OpenCV ``intri.yml`` + ``extri.yml``, a JSON/TOML rig file, projection
with lens distortion and its analytic Jacobian.

Camera model (OpenCV): ``x_cam = R @ X + T`` (metres), ``x' = x_cam[:2] / x_cam[2]``, radial-tangential
distortion with ``dist = (k1, k2, p1, p2, k3)``, then ``uv = K @ [x'', 1]``. Pixel centres sit at integer
coordinates (OpenCV convention). World units are metres.

Rig file (``.json`` or ``.toml``), one table per camera::

    {"units": "m",                      # unit of T / centre: "m" (default), "cm" or "mm"
     "cameras": [
       {"name": "cam0", "width": 640, "height": 480,
        "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],      # or "fx", "fy", "cx", "cy" (and optional "skew")
        "dist": [k1, k2, p1, p2, k3],                     # optional, 0..5 (or 8, extra ignored) values
        "R": [[...], [...], [...]],                       # world -> camera rotation, or "rvec": [3] (Rodrigues)
        "T": [tx, ty, tz]}                                # x_cam = R X + T; or "centre": [3] (camera position)
     ]}
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from formats.atomic import atomic_path

from .kernels import project_rows


class CalibrationError(ValueError):
    """A calibration file that cannot be used; the message names the file, the camera and the problem."""


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated pinhole camera with OpenCV radial-tangential distortion.

    Attributes:
        name: camera name (as in the calibration and the image folders).
        K: (3, 3) float64 intrinsic matrix, pixels (no skew: K[0, 1] = 0).
        dist: (5,) float64 distortion (k1, k2, p1, p2, k3).
        R: (3, 3) float64 world-to-camera rotation.
        T: (3,) float64 world-to-camera translation, metres (``x_cam = R X + T``).
        width, height: image size in pixels.
    """

    name: str
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    T: np.ndarray
    width: int
    height: int

    @property
    def centre(self) -> np.ndarray:
        """(3,) camera position in world coordinates, metres."""
        return -self.R.T @ self.T

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width, self.height

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) of world points (N, 3) and a (N,) bool mask of points in front."""
        uv, _, valid = self._project(points, jacobian=False)
        return uv, valid

    def project_jacobian(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixels (N, 2), d(uv)/d(X) (N, 2, 3) in px/m, and a (N,) bool mask of points in front."""
        return self._project(points, jacobian=True)

    def _project(self, points, jacobian):
        X = np.asarray(points, dtype=np.float64)
        flat = np.ascontiguousarray(X.reshape(-1, 3))
        uv, J, valid = project_rows(flat, np.zeros(flat.shape[0], np.intp), *_lens(self.K[None], self.dist[None]),
                                    self.R[None], self.T[None], jacobian)
        lead = X.shape[:-1]
        return uv.reshape(lead + (2,)), J.reshape(lead + (2, 3)), valid.reshape(lead)

    def pixel_rays(self, uv: np.ndarray) -> np.ndarray:
        """Unit world-space ray directions (N, 3) through pixels (N, 2), distortion removed."""
        pts = cv2.undistortPoints(np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2), self.K, self.dist)
        d = np.concatenate([pts.reshape(-1, 2), np.ones((pts.shape[0], 1))], axis=1) @ self.R  # R^T d_cam
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def with_size(self, width: int, height: int) -> Camera:
        return Camera(self.name, self.K, self.dist, self.R, self.T, int(width), int(height))


class CameraStack:
    """Several cameras' parameters stacked, to project many points in any of them with one call.

    Arrays: K (C, 3, 3), dist (C, 5), R (C, 3, 3), T (C, 3), centres (C, 3), sizes (C, 2) (width, height).
    """

    def __init__(self, cameras: list[Camera]):
        self.cameras = list(cameras)
        self.K = np.stack([c.K for c in cameras])
        self.dist = np.stack([c.dist for c in cameras])
        self.R = np.stack([c.R for c in cameras])
        self.T = np.stack([c.T for c in cameras])
        self.centres = np.stack([c.centre for c in cameras])
        self.sizes = np.array([[c.width, c.height] for c in cameras], dtype=np.float64)
        self.lens = _lens(self.K, self.dist)

    def project_all(self, points: np.ndarray, cams: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (C, N, 2) and in-front mask (C, N) of every point (N, 3) in each of the cameras ``cams`` (C,)."""
        cams = np.asarray(cams, dtype=np.intp)
        X = np.ascontiguousarray(points, dtype=np.float64)
        n = X.shape[0]
        uv, _, valid = project_rows(np.tile(X, (cams.size, 1)), np.repeat(cams, n), *self.lens, self.R, self.T, False)
        return uv.reshape(cams.size, n, 2), valid.reshape(cams.size, n)

    def rows(self, cam: np.ndarray) -> RowCameras:
        """The cameras ``cam[i]`` (N,) of rows i, for repeated projections of N points."""
        return RowCameras(self, np.ascontiguousarray(cam, dtype=np.intp))

    def project_rows(self, points: np.ndarray, cam: np.ndarray, jacobian: bool = True):
        """Pixels (N, 2), d(uv)/dX (N, 2, 3) (None without ``jacobian``) and in-front mask (N,) of world
        points ``points`` (N, 3), row i seen by camera ``cam[i]``."""
        return self.rows(cam).project(points, jacobian)


@dataclass(frozen=True, eq=False)
class RowCameras:
    """The camera of each of N rows: the ``stack`` and the row's index into it, cam (N,)."""

    stack: CameraStack
    cam: np.ndarray

    def project(self, points: np.ndarray, jacobian: bool = True):
        """Pixels (N, 2), d(uv)/dX (N, 2, 3) (None without ``jacobian``) and in-front mask (N,) of
        ``points`` (N, 3), row i by its own camera."""
        s = self.stack
        uv, J, valid = project_rows(np.ascontiguousarray(points, dtype=np.float64), self.cam, *s.lens, s.R, s.T, jacobian)
        return uv, (J if jacobian else None), valid


def _lens(K: np.ndarray, dist: np.ndarray) -> tuple:
    """The intrinsics of camera matrices K (C, 3, 3) and distortions dist (C, 5) as ``project_rows``
    takes them: focal lengths (C, 2), principal points (C, 2), radial k1, k2, k3 (C, 3), tangential
    p1, p2 (C, 2)."""
    return (np.ascontiguousarray(np.stack([K[:, 0, 0], K[:, 1, 1]], axis=-1)),
            np.ascontiguousarray(np.stack([K[:, 0, 2], K[:, 1, 2]], axis=-1)),
            np.ascontiguousarray(dist[:, [0, 1, 4]]), np.ascontiguousarray(dist[:, 2:4]))


# ------------------------------------------------------------------ checks
def _check_camera(source: str, name: str, K, dist, R, T, width, height) -> Camera:
    where = f"{source}: camera {name!r}"
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise CalibrationError(f"{where}: K has shape {K.shape}, expected 3x3")
    if not np.isfinite(K).all():
        raise CalibrationError(f"{where}: K has non-finite entries {K.tolist()}")
    if abs(np.linalg.det(K)) < 1e-9 or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CalibrationError(f"{where}: K is singular or has non-positive focal lengths (fx={K[0, 0]:g}, fy={K[1, 1]:g})")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or abs(K[1, 0]) > 1e-9:
        raise CalibrationError(f"{where}: K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    if abs(K[0, 1]) > 1e-6 * K[0, 0]:
        raise CalibrationError(f"{where}: K has skew {K[0, 1]:g}; the OpenCV camera model (and statbody) has none")
    K = K.copy()
    K[0, 1] = 0.0
    dist = np.asarray(dist if dist is not None else [], dtype=np.float64).reshape(-1)
    if dist.size > 5 and np.any(dist[5:] != 0):
        raise CalibrationError(f"{where}: rational/thin-prism distortion (coefficients beyond k3) is not supported")
    dist = np.concatenate([dist[:5], np.zeros(max(0, 5 - dist.size))])
    if not np.isfinite(dist).all():
        raise CalibrationError(f"{where}: distortion has non-finite values {dist.tolist()}")
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.isfinite(R).all():
        raise CalibrationError(f"{where}: rotation must be a finite 3x3 matrix, got shape {R.shape}")
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > 1e-4 or np.linalg.det(R) < 0:
        raise CalibrationError(f"{where}: R is not a rotation matrix (|R R^T - I| = {err:.2g}, det = {np.linalg.det(R):.3g})")
    u, _, vt = np.linalg.svd(R)
    R = u @ vt
    T = np.asarray(T, dtype=np.float64).reshape(-1)
    if T.shape != (3,) or not np.isfinite(T).all():
        raise CalibrationError(f"{where}: T must be 3 finite numbers, got {T.tolist()}")
    width, height = int(width or 0), int(height or 0)
    if width < 0 or height < 0:
        raise CalibrationError(f"{where}: negative image size {width}x{height}")
    return Camera(name, K, dist, R, T, width, height)


# ------------------------------------------------------------------ EasyMocap
def _read_matrix(fs: cv2.FileStorage, key: str, path: Path | None = None):
    node = fs.getNode(key)
    if node.empty():
        return None
    try:
        if node.isMap():
            m = node.mat()
            if m is None:
                raise CalibrationError(f"{path}: {key} is not a readable matrix")
            return m
        if node.isSeq():
            return np.array([node.at(i).real() for i in range(node.size())])
        return node.real()
    except cv2.error:
        raise CalibrationError(f"{path}: {key} is not a matrix of plain numbers") from None


def _read_names(fs: cv2.FileStorage, path: Path) -> list[str]:
    node = fs.getNode("names")
    if node.empty() or not node.isSeq():
        raise CalibrationError(f"{path}: no 'names' list of cameras")
    return [node.at(i).string() for i in range(node.size())]


def _open_storage(path: Path) -> cv2.FileStorage:
    if not path.is_file():
        raise CalibrationError(f"calibration file {path} not found")
    if path.stat().st_size == 0:
        raise CalibrationError(f"{path}: the calibration file is empty")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # a parse error surfaces as cv2.error, or as a SystemError wrapping it
        text = str(exc.__cause__ or exc.__context__ or exc) if isinstance(exc, SystemError) else str(exc)
        m = re.search(r"error: \(-?\d+:([^)]*)\) (.*?)(?: in function|$)", text)
        why = f"{m.group(1)}: {m.group(2)}" if m else (text.strip().splitlines() or ["parse error"])[-1]
        raise CalibrationError(f"{path}: not a readable OpenCV YAML/XML file ({why})") from None
    if not fs.isOpened():
        raise CalibrationError(f"{path}: not a readable OpenCV YAML file")
    return fs


def load_easymocap(intri: str | Path, extri: str | Path) -> dict[str, Camera]:
    """Cameras from EasyMocap ``intri.yml`` (names, K_<cam>, dist_<cam>, H_, W_) and ``extri.yml``
    (R_<cam> Rodrigues or Rot_<cam> 3x3, T_<cam>). Returns name -> Camera in the file's order.

    Raises CalibrationError naming the file and camera for a missing entry, a camera present in one
    file but not the other, or non-finite / singular matrices.
    """
    intri, extri = Path(intri), Path(extri)
    fi, fe = _open_storage(intri), _open_storage(extri)
    names = _read_names(fi, intri)
    names_e = _read_names(fe, extri) if not fe.getNode("names").empty() else names
    if set(names) != set(names_e):
        only_i = sorted(set(names) - set(names_e))
        only_e = sorted(set(names_e) - set(names))
        raise CalibrationError(
            f"{intri} and {extri} list different cameras"
            + (f"; only in intri: {', '.join(only_i)}" if only_i else "")
            + (f"; only in extri: {', '.join(only_e)}" if only_e else "")
        )
    cams = {}
    for name in names:
        K = _read_matrix(fi, f"K_{name}", intri)
        if K is None:
            raise CalibrationError(f"{intri}: camera {name!r} has no K_{name}")
        dist = _read_matrix(fi, f"dist_{name}", intri)
        if dist is None:
            dist = _read_matrix(fi, f"D_{name}", intri)
        h = _read_matrix(fi, f"H_{name}", intri)
        w = _read_matrix(fi, f"W_{name}", intri)
        rot = _read_matrix(fe, f"Rot_{name}", extri)
        if rot is None:
            rvec = _read_matrix(fe, f"R_{name}", extri)
            if rvec is None:
                raise CalibrationError(f"{extri}: camera {name!r} has neither Rot_{name} nor R_{name}")
            rvec = np.asarray(rvec, dtype=np.float64).reshape(-1)
            if rvec.size == 9:
                rot = rvec.reshape(3, 3)
            elif rvec.size == 3 and np.isfinite(rvec).all():
                rot = cv2.Rodrigues(rvec)[0]
            else:
                raise CalibrationError(f"{extri}: R_{name} must be a Rodrigues 3-vector, got {rvec.tolist()}")
        T = _read_matrix(fe, f"T_{name}", extri)
        if T is None:
            raise CalibrationError(f"{extri}: camera {name!r} has no T_{name}")
        cams[name] = _check_camera(f"{intri.name}/{extri.name}", name, K, dist, rot, T,
                                   0 if w is None else w, 0 if h is None else h)
    fi.release()
    fe.release()
    return cams


def write_easymocap(cameras: dict[str, Camera] | list[Camera], folder: str | Path, overwrite: bool = False) -> tuple[Path, Path]:
    """Write ``intri.yml`` and ``extri.yml`` (EasyMocap layout) into ``folder``, atomically."""
    cams = list(cameras.values()) if isinstance(cameras, dict) else list(cameras)
    folder = Path(folder)
    paths = folder / "intri.yml", folder / "extri.yml"
    with atomic_path(paths[0], overwrite) as tmp:
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        fs.write("names", [c.name for c in cams])
        for c in cams:
            fs.write(f"K_{c.name}", c.K)
            fs.write(f"dist_{c.name}", c.dist.reshape(1, 5))
            fs.write(f"H_{c.name}", int(c.height))
            fs.write(f"W_{c.name}", int(c.width))
        fs.release()
    with atomic_path(paths[1], overwrite) as tmp:
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        fs.write("names", [c.name for c in cams])
        for c in cams:
            fs.write(f"R_{c.name}", cv2.Rodrigues(c.R)[0])
            fs.write(f"Rot_{c.name}", c.R)
            fs.write(f"T_{c.name}", c.T.reshape(3, 1))
        fs.release()
    return paths


# ------------------------------------------------------------------ rig file
UNIT_SCALE = {"m": 1.0, "cm": 0.01, "mm": 0.001}


def load_rig(path: str | Path) -> dict[str, Camera]:
    """Cameras from a JSON or TOML rig file (format in the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"rig file {path} not found")
    text = path.read_bytes()
    try:
        if path.suffix.lower() == ".toml":
            try:
                import tomllib
            except ModuleNotFoundError:  # Python 3.10
                import tomli as tomllib
            data = tomllib.loads(text.decode("utf-8"))
        else:
            data = json.loads(text)
    except (ValueError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot parse rig file ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("cameras"), list) or not data["cameras"]:
        raise CalibrationError(f"{path}: expected a top-level 'cameras' list")
    units = str(data.get("units", "m"))
    if units not in UNIT_SCALE:
        raise CalibrationError(f"{path}: unknown units {units!r}; expected one of {', '.join(UNIT_SCALE)}")
    scale = UNIT_SCALE[units]
    cams = {}
    for i, entry in enumerate(data["cameras"]):
        if not isinstance(entry, dict):
            raise CalibrationError(f"{path}: cameras[{i}] is not a table")
        name = str(entry.get("name", f"cam{i}"))
        if name in cams:
            raise CalibrationError(f"{path}: camera name {name!r} appears twice")
        try:
            if "K" in entry:
                K = np.asarray(entry["K"], dtype=np.float64)
            else:
                K = np.array([[entry["fx"], entry.get("skew", 0.0), entry["cx"]], [0.0, entry["fy"], entry["cy"]], [0.0, 0.0, 1.0]], dtype=np.float64)
            if "R" in entry:
                R = np.asarray(entry["R"], dtype=np.float64)
            elif "rvec" in entry:
                rvec = np.asarray(entry["rvec"], dtype=np.float64).reshape(3)
                R = cv2.Rodrigues(rvec)[0] if np.isfinite(rvec).all() else np.full((3, 3), np.nan)
            else:
                raise KeyError("R (or rvec)")
            if "T" in entry:
                T = np.asarray(entry["T"], dtype=np.float64).reshape(-1) * scale
            elif "centre" in entry or "center" in entry:
                c = np.asarray(entry.get("centre", entry.get("center")), dtype=np.float64).reshape(-1) * scale
                T = -R @ c if c.shape == (3,) else c
            else:
                raise KeyError("T (or centre)")
        except KeyError as exc:
            raise CalibrationError(f"{path}: camera {name!r} lacks {exc.args[0]}") from None
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"{path}: camera {name!r}: {exc}") from None
        cams[name] = _check_camera(path.name, name, K, entry.get("dist"), R, T, entry.get("width", 0), entry.get("height", 0))
    return cams


def rig_dict(cameras: dict[str, Camera] | list[Camera]) -> dict:
    """The rig-file representation (JSON-serialisable) of ``cameras``."""
    cams = list(cameras.values()) if isinstance(cameras, dict) else list(cameras)
    return {"units": "m", "cameras": [
        {"name": c.name, "width": c.width, "height": c.height, "K": c.K.tolist(), "dist": c.dist.tolist(),
         "R": c.R.tolist(), "T": c.T.tolist()} for c in cams]}


def load_calibration(seq_dir: str | Path, rig: str | Path | None = None) -> dict[str, Camera]:
    """Cameras of a sequence folder: ``rig`` if given, else ``intri.yml``/``extri.yml``, else ``rig.json``/``rig.toml``."""
    seq_dir = Path(seq_dir)
    if rig is not None:
        return load_rig(rig)
    if (seq_dir / "intri.yml").exists() or (seq_dir / "extri.yml").exists():
        return load_easymocap(seq_dir / "intri.yml", seq_dir / "extri.yml")
    for name in ("rig.json", "rig.toml"):
        if (seq_dir / name).exists():
            return load_rig(seq_dir / name)
    raise CalibrationError(f"{seq_dir}: no calibration found (expected intri.yml + extri.yml, rig.json or rig.toml)")


def horizontal_basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (3,) spanning the plane perpendicular to ``up`` (3,): e1 (world x made horizontal, or
    world y when up lies along x) and e2 = up x e1; headings about ``up`` are measured from e1 towards e2."""
    e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1)


def estimate_up(cameras: dict[str, Camera] | list[Camera], snap_deg: float = 20.0) -> np.ndarray:
    """World up direction (3,) from the cameras' image-up vectors (cameras are mounted roughly upright).

    Snapped to the nearest world axis when it lies within ``snap_deg`` of it.
    """
    cams = list(cameras.values()) if isinstance(cameras, dict) else list(cameras)
    up = -np.sum([c.R[1] for c in cams], axis=0)  # image -y axis in world coordinates
    up /= np.linalg.norm(up)
    axis = np.zeros(3)
    k = int(np.argmax(np.abs(up)))
    axis[k] = math.copysign(1.0, up[k])
    if np.degrees(np.arccos(np.clip(up @ axis, -1.0, 1.0))) <= snap_deg:
        return axis
    return up


def look_at(centre: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R, T) of a camera at ``centre`` (3,) looking at ``target`` (3,), image up ~ ``up``."""
    z = np.asarray(target, float) - np.asarray(centre, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ np.asarray(centre, float)
