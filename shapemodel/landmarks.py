"""Landmark files and landmark schemes.

A scan's landmarks are named 3D points in the scan's own frame and units, read from MeshLab PickedPoints
(``.pp``), CSV (``name,x,y,z``, header optional) or JSON (``{"name": [x, y, z], ...}``). The file has the
scan's stem and lies beside the scan or in a ``landmarks/`` folder beside the scan or beside the scan's
folder (``dev/scans/a.ply`` -> ``dev/landmarks/a.pp``).

A :class:`LandmarkScheme` lists the landmark names every scan must have and names the ones used to find
the up direction and the facing (head top, heels, toes). The default scheme is the 25 landmarks of the
statbody dev scans; users supply their own as TOML or JSON::

    names = ["head", "heel_left", "heel_right", "toe_left", "toe_right", ...]
    head_top = "head"
    heels = ["heel_left", "heel_right"]
    toes = ["toe_left", "toe_right"]

Every problem raises :class:`LandmarkError` naming the file and the landmark.
"""

from __future__ import annotations

import csv
import io
import json
import math
import tomllib
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from xml.sax.saxutils import quoteattr
from pathlib import Path

import numpy as np

LANDMARK_SUFFIXES = (".pp", ".csv", ".json")
MAX_LANDMARK_FILE_BYTES = 10_000_000


class LandmarkError(ValueError):
    """A landmark file or scheme that cannot be used (the message names the file and landmark)."""


@dataclass(frozen=True)
class LandmarkScheme:
    """Required landmark names and the roles used for orientation.

    ``names``: every landmark a scan must have (order = array order everywhere).
    ``head_top``: highest point of the head; ``heels`` and ``toes``: (left, right) pairs. The up
    direction is heels -> head top; the facing direction is heels -> toes.
    """

    names: tuple[str, ...]
    head_top: str
    heels: tuple[str, str]
    toes: tuple[str, str]

    def __post_init__(self):
        if len(set(self.names)) != len(self.names):
            dup = sorted({n for n in self.names if self.names.count(n) > 1})
            raise LandmarkError(f"landmark scheme lists {', '.join(dup)} more than once")
        for role, value in (("head_top", (self.head_top,)), ("heels", self.heels), ("toes", self.toes)):
            missing = [v for v in value if v not in self.names]
            if missing:
                raise LandmarkError(f"landmark scheme: {role} names {', '.join(missing)}, which is not in its names")
        if len(self.names) < 4:
            raise LandmarkError(f"landmark scheme has {len(self.names)} names; a 3D warp needs at least 4")

    def index(self, name: str) -> int:
        return self.names.index(name)

    def to_dict(self) -> dict:
        return {"names": list(self.names), "head_top": self.head_top, "heels": list(self.heels), "toes": list(self.toes)}


DEFAULT_SCHEME = LandmarkScheme(
    names=(
        "cervicale", "suprasternale", "omphalion", "acromion_l", "acromion_r", "radiale_l", "radiale_r",
        "stylion_l", "stylion_r", "asis_l", "asis_r", "trochanterion_l", "trochanterion_r",
        "tibiale_laterale_l", "tibiale_laterale_r", "malleolus_lateral_l", "malleolus_lateral_r",
        "vertex", "pronasale", "toe_tip_l", "toe_tip_r", "heel_l", "heel_r", "hand_tip_l", "hand_tip_r",
    ),
    head_top="vertex",
    heels=("heel_l", "heel_r"),
    toes=("toe_tip_l", "toe_tip_r"),
)


def load_scheme(path: str | Path | None) -> LandmarkScheme:
    """The scheme in a TOML or JSON file (see module docstring); ``None`` -> :data:`DEFAULT_SCHEME`."""
    if path is None:
        return DEFAULT_SCHEME
    path = Path(path)
    text = _read_text(path)
    try:
        data = tomllib.loads(text) if path.suffix.lower() == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise LandmarkError(f"{path}: not a valid {path.suffix.lstrip('.').upper() or 'JSON'} landmark scheme: {exc}") from None
    if not isinstance(data, dict):
        raise LandmarkError(f"{path}: a landmark scheme is a table with names, head_top, heels and toes")
    missing = [k for k in ("names", "head_top", "heels", "toes") if k not in data]
    if missing:
        raise LandmarkError(f"{path}: landmark scheme lacks {', '.join(missing)}")
    try:
        names = tuple(str(n) for n in data["names"])
        heels = tuple(str(n) for n in data["heels"])
        toes = tuple(str(n) for n in data["toes"])
    except TypeError:
        raise LandmarkError(f"{path}: names, heels and toes must be lists of strings") from None
    if len(heels) != 2 or len(toes) != 2:
        raise LandmarkError(f"{path}: heels and toes must each name two landmarks (left, right)")
    try:
        return LandmarkScheme(names=names, head_top=str(data["head_top"]), heels=heels, toes=toes)
    except LandmarkError as exc:
        raise LandmarkError(f"{path}: {exc}") from None


# ------------------------------------------------------------------ readers
def _read_text(path: Path) -> str:
    if not path.is_file():
        raise LandmarkError(f"landmark file {path} does not exist")
    if path.stat().st_size > MAX_LANDMARK_FILE_BYTES:
        raise LandmarkError(f"{path}: {path.stat().st_size} bytes is far too large for a landmark file")
    try:
        return path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise LandmarkError(f"{path}: not a UTF-8 text file") from None


def _add(points: dict, path: Path, name: str, xyz, where: str) -> None:
    name = name.strip()
    if not name:
        raise LandmarkError(f"{path}: {where}: landmark without a name")
    if name in points:
        raise LandmarkError(f"{path}: landmark {name!r} appears more than once ({where})")
    try:
        p = tuple(float(c) for c in xyz)
    except (TypeError, ValueError):
        raise LandmarkError(f"{path}: landmark {name!r} ({where}): coordinates {xyz!r} are not numbers") from None
    if len(p) != 3:
        raise LandmarkError(f"{path}: landmark {name!r} ({where}): expected 3 coordinates, got {len(p)}")
    points[name] = p


def read_pp(path: str | Path) -> dict[str, tuple[float, float, float]]:
    """MeshLab PickedPoints: ``<point name=".." x=".." y=".." z=".." active="1"/>``; inactive points skipped."""
    path = Path(path)
    text = _read_text(path)
    if "<!ENTITY" in text:
        raise LandmarkError(f"{path}: XML entity declarations are not allowed in a landmark file")
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise LandmarkError(f"{path}: not a valid PickedPoints XML file: {exc}") from None
    points: dict = {}
    for i, el in enumerate(root.iter("point")):
        if el.get("active", "1").strip() == "0":
            continue
        _add(points, path, el.get("name", ""), (el.get("x"), el.get("y"), el.get("z")), f"point {i + 1}")
    return points


def read_csv(path: str | Path) -> dict[str, tuple[float, float, float]]:
    """CSV rows ``name,x,y,z`` (an optional header row starting with ``name``; ``#`` comments skipped)."""
    path = Path(path)
    points: dict = {}
    for line_no, row in enumerate(csv.reader(io.StringIO(_read_text(path))), start=1):
        if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
            continue
        if line_no == 1 and row[0].strip().lower() in ("name", "label", "landmark"):
            continue
        if len(row) != 4:
            raise LandmarkError(f"{path}: line {line_no}: expected name,x,y,z, got {len(row)} fields")
        _add(points, path, row[0], row[1:], f"line {line_no}")
    return points


def read_json(path: str | Path) -> dict[str, tuple[float, float, float]]:
    """JSON object ``{"name": [x, y, z], ...}``; duplicate keys are an error."""
    path = Path(path)

    def pairs_hook(pairs):
        seen = [k for k, _ in pairs]
        dup = sorted({k for k in seen if seen.count(k) > 1})
        if dup:
            raise LandmarkError(f"{path}: landmark {dup[0]!r} appears more than once")
        return dict(pairs)

    try:
        data = json.loads(_read_text(path), object_pairs_hook=pairs_hook)
    except json.JSONDecodeError as exc:
        raise LandmarkError(f"{path}: not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise LandmarkError(f'{path}: expected a JSON object {{"name": [x, y, z], ...}}')
    points: dict = {}
    for name, xyz in data.items():
        if not isinstance(xyz, list | tuple):
            raise LandmarkError(f"{path}: landmark {name!r}: expected [x, y, z], got {xyz!r}")
        _add(points, path, name, xyz, "JSON")
    return points


READERS = {".pp": read_pp, ".csv": read_csv, ".json": read_json}


def read_landmarks(path: str | Path) -> dict[str, tuple[float, float, float]]:
    """Named points from a ``.pp``, ``.csv`` or ``.json`` landmark file (chosen by suffix)."""
    path = Path(path)
    reader = READERS.get(path.suffix.lower())
    if reader is None:
        raise LandmarkError(f"{path}: unknown landmark file type {path.suffix!r}; expected {', '.join(LANDMARK_SUFFIXES)}")
    return reader(path)


def pp_text(names: Sequence[str], points: np.ndarray, mesh_name: str = "scan") -> str:
    """MeshLab PickedPoints XML for named points (L, 3)."""
    rows = "".join(f' <point x="{p[0]:.6f}" y="{p[1]:.6f}" z="{p[2]:.6f}" active="1" name={quoteattr(str(n))}/>\n'
                   for n, p in zip(names, np.asarray(points, np.float64)))
    return ("<!DOCTYPE PickedPoints>\n<PickedPoints>\n <DocumentData>\n"
            f"  <DataFileName name={quoteattr(mesh_name)}/>\n  <templateName name=\"\"/>\n </DocumentData>\n"
            f"{rows}</PickedPoints>\n")


def csv_text(names: Sequence[str], points: np.ndarray) -> str:
    """``name,x,y,z`` CSV with a header row."""
    return "name,x,y,z\n" + "".join(f"{n},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f}\n"
                                    for n, p in zip(names, np.asarray(points, np.float64)))


def write_landmarks_json(path: str | Path, names, points: np.ndarray, overwrite: bool = False) -> Path:
    """Write named points (L, 3) as ``{"name": [x, y, z]}`` JSON, atomically."""
    from formats.atomic import write_json

    return write_json(path, {str(n): [float(c) for c in p] for n, p in zip(names, np.asarray(points))}, overwrite)


# landmark files of one scan agree when no landmark differs by more than this share of the landmarks' extent
AGREEMENT_TOLERANCE = 5e-4


def find_landmark_file(scan_path: str | Path) -> Path:
    """The landmark file of a scan: same stem, beside it or in a ``landmarks/`` folder (module docstring).

    Several candidates: the first in the order beside, ``landmarks/`` beside, ``../landmarks/``, and per
    folder ``.pp``, ``.csv``, ``.json``; the others must agree with it (:func:`resolve_landmark_file`).
    """
    return resolve_landmark_file(scan_path)[0]


def resolve_landmark_file(scan_path: str | Path) -> tuple[Path, list[Path]]:
    """The landmark file used for a scan (:func:`find_landmark_file`'s order) and the other files of the same
    stem that agree with it. Files that disagree (a landmark moved by more than ``AGREEMENT_TOLERANCE`` of
    the landmarks' extent, or different names) or that cannot be read are a LandmarkError naming both, since
    statbody cannot tell which one is right."""
    scan_path = Path(scan_path)
    folders = [scan_path.parent, scan_path.parent / "landmarks", scan_path.parent.parent / "landmarks"]
    candidates = list(dict.fromkeys(d / f"{scan_path.stem}{s}" for d in folders for s in LANDMARK_SUFFIXES))
    found = [c for c in candidates if c.is_file()]
    if not found:
        raise LandmarkError(
            f"no landmark file for scan {scan_path}: looked for {scan_path.stem}{{{','.join(LANDMARK_SUFFIXES)}}} in "
            + ", ".join(str(d) for d in dict.fromkeys(folders))
        )
    used, others = found[0], found[1:]
    if not others:
        return used, []
    first = read_landmarks(used)
    pts = np.array(list(first.values()), dtype=np.float64).reshape(-1, 3)
    finite = pts[np.isfinite(pts).all(axis=1)]
    extent = float(np.ptp(finite, axis=0).max()) if len(finite) else 0.0
    tol = AGREEMENT_TOLERANCE * extent
    for other in others:
        try:
            points = read_landmarks(other)
        except LandmarkError as exc:
            raise LandmarkError(f"{scan_path}: two landmark files, {used} and {other}, and the second cannot be read "
                                f"({exc}); remove or fix one of them") from None
        if set(points) != set(first):
            diff = sorted(set(points) ^ set(first))
            raise LandmarkError(f"{scan_path}: landmark files {used} and {other} disagree: landmark(s) "
                                f"{', '.join(diff[:6])} are in only one of them; remove or fix one of them")
        d = {n: _gap(points[n], first[n]) for n in first}
        worst = max(d, key=d.get, default=None)
        if worst is not None and d[worst] > tol:
            raise LandmarkError(f"{scan_path}: landmark files {used} and {other} disagree: {worst} differs by "
                                f"{d[worst]:.4g} (in the files' units; tolerance {tol:.2g}); remove or fix one of them")
    return used, others


def _gap(a, b) -> float:
    """Distance between two landmark positions; inf when only one of them has non-finite coordinates."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    ok = np.isfinite(a)
    if (ok != np.isfinite(b)).any():
        return math.inf
    return float(np.linalg.norm((a - b)[ok]))


def landmark_array(points: dict, scheme: LandmarkScheme, source: str | Path) -> np.ndarray:
    """(L, 3) float64 array in scheme order; LandmarkError naming missing or non-finite landmarks."""
    missing = [n for n in scheme.names if n not in points]
    if missing:
        extra = sorted(set(points) - set(scheme.names))
        hint = f" (the file has unknown names {', '.join(extra[:8])}; pass a --landmark-scheme?)" if extra else ""
        raise LandmarkError(f"{source}: missing landmark(s) {', '.join(missing)}{hint}")
    arr = np.array([points[n] for n in scheme.names], dtype=np.float64)
    bad = [n for n, p in zip(scheme.names, arr) if not all(math.isfinite(c) for c in p)]
    if bad:
        raise LandmarkError(f"{source}: landmark(s) {', '.join(bad)} have non-finite coordinates")
    return arr


def load_scan_landmarks(scan_path: str | Path, scheme: LandmarkScheme, landmark_path: str | Path | None = None
                        ) -> tuple[np.ndarray, Path]:
    """(L, 3) landmarks of a scan in scheme order (its own frame and units) and the file they came from."""
    path = Path(landmark_path) if landmark_path is not None else find_landmark_file(scan_path)
    return landmark_array(read_landmarks(path), scheme, path), path
