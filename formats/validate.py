"""The checks every asset reader runs, each reporting a specific, human-readable problem.

``asset_problems(arrays, metadata)`` works on the raw contents of any container (npz, USD), before a
``BodyAsset`` is built, so a corrupt file is described precisely instead of failing somewhere later.
"""

from __future__ import annotations

import re

import numpy as np

from .asset import ARRAY_FIELDS, FORMAT_VERSION, OPTIONAL_FIELDS, SCHEMA, UNITS, UP_AXIS, content_checksum

SEMVER = re.compile(r"^(0|[1-9]\d*)\.(0|[1-9]\d*)\.(0|[1-9]\d*)(?:[-+][0-9A-Za-z.+-]+)?$")
JOINT_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
ORTHONORMALITY_TOL = 1e-5
WEIGHT_SUM_TOL = 1e-4
MAX_INFLUENCES = 8
MAX_LANDMARK_OFFSET_M = 0.05  # a landmark correction (landmark_offsets) beyond this is not a small bias
# a body model's mean stature (its +Z extent), metres: from a newborn to far beyond the tallest adult
PLAUSIBLE_STATURE_M = (0.45, 3.0)
# one standard deviation of a component moves the vertices by at most this share of the stature (RMS)
MAX_COMPONENT_RMS_SHARE = 0.25
# the length units a body model is often stored in by mistake, as units per metre
LIKELY_UNITS = {"millimetres": 1000.0, "centimetres": 100.0, "inches": 1.0 / 0.0254}
STRING_METADATA = ("schema", "format_version", "asset_version", "name", "description", "license", "units", "up_axis",
                   "forward_axis", "handedness", "created", "creator", "checksum")
OBJECT_METADATA = ("build_parameters", "training", "quality")


class AssetError(ValueError):
    """An asset file that cannot be used; the message names the file and every problem found."""

    def __init__(self, source: str, problems: list[str]):
        self.source = str(source)
        self.problems = list(problems)
        super().__init__(f"{self.source}: " + "; ".join(self.problems))


def parse_format_version(text: str) -> tuple[int, int]:
    """'1.0' -> (1, 0); raises ValueError for anything else."""
    m = re.fullmatch(r"(\d+)\.(\d+)", str(text))
    if not m:
        raise ValueError(f"format_version {text!r} is not of the form MAJOR.MINOR")
    return int(m.group(1)), int(m.group(2))


def version_problems(metadata: dict) -> list[str]:
    """Schema and format-version problems (a newer major version is refused, naming both versions)."""
    if metadata.get("schema") != SCHEMA:
        return [f"metadata.schema is {metadata.get('schema')!r}, expected {SCHEMA!r}"]
    try:
        major, minor = parse_format_version(metadata.get("format_version"))
    except ValueError as exc:
        return [str(exc)]
    ours = parse_format_version(FORMAT_VERSION)
    if major != ours[0]:
        newer = "newer" if major > ours[0] else "older"
        return [
            f"format version {major}.{minor} is a {newer} major version than this statbody reads "
            f"({FORMAT_VERSION}); {'upgrade statbody' if major > ours[0] else 'convert the file with the statbody release that wrote it'}"
        ]
    return []


def asset_problems(arrays: dict, metadata: dict, verify_checksum: bool = True) -> list[str]:
    """Every problem with an asset's contents, as messages; empty when the asset is valid.

    ``arrays`` maps the names of ``ARRAY_FIELDS`` (plus ``total_variance``) to numpy arrays. The checks run
    in stages (versions; metadata and fields; finite values; shapes; contents; checksum); a stage runs only
    when the ones before it found nothing, since its checks need what those establish.
    """
    problems = version_problems(metadata)
    if problems:
        return problems
    problems = metadata_problems(metadata) + metadata_type_problems(metadata) + extra_field_problems(arrays, metadata)
    missing = [n for n in list(ARRAY_FIELDS) + ["total_variance"] if n not in arrays]
    if missing:
        return problems + [f"missing field(s): {', '.join(missing)}"]
    present = list(ARRAY_FIELDS) + ["total_variance"] + [n for n in OPTIONAL_FIELDS if n in arrays]
    a = {n: np.asarray(arrays[n]) for n in present}
    for check in (dtype_problems, finite_problems, shape_problems):
        problems += check(a)
        if problems:
            return problems
    for check in (pca_problems, skeleton_problems, regressor_problems, skinning_problems, landmark_problems,
                  plausibility_problems):
        problems += check(a)
    if problems or not verify_checksum:
        return problems
    return checksum_problems(a, metadata)


def metadata_problems(metadata: dict) -> list[str]:
    """Required metadata keys, the asset version (semver), units and up axis."""
    problems = [f"metadata is missing {key!r}" for key in ("asset_version", "name", "units", "up_axis") if key not in metadata]
    if "asset_version" in metadata and not SEMVER.match(str(metadata["asset_version"])):
        problems.append(f"metadata.asset_version {metadata['asset_version']!r} is not a semantic version X.Y.Z")
    if metadata.get("units", UNITS) != UNITS:
        problems.append(f"metadata.units is {metadata['units']!r}, expected {UNITS!r}")
    if metadata.get("up_axis", UP_AXIS) != UP_AXIS:
        problems.append(f"metadata.up_axis is {metadata['up_axis']!r}, expected {UP_AXIS!r}")
    return problems


def metadata_type_problems(metadata: dict) -> list[str]:
    """The documented metadata keys with the wrong JSON type: text keys must be strings, ``sources`` a list
    of ``{id, file, sha256, ...}`` objects with string values, ``build_parameters``/``training``/``quality``
    objects. Keys the format does not document are free (a newer minor version may add some)."""
    problems = [f"metadata.{key} must be a string, got {type(metadata[key]).__name__} {metadata[key]!r:.60}"
                for key in STRING_METADATA if key in metadata and not isinstance(metadata[key], str)]
    problems += [f"metadata.{key} must be a JSON object, got {type(metadata[key]).__name__}"
                 for key in OBJECT_METADATA if key in metadata and not isinstance(metadata[key], dict)]
    if "sources" in metadata:
        sources = metadata["sources"]
        if not isinstance(sources, list):
            problems.append(f"metadata.sources must be a list of {{id, file, sha256}} objects, got "
                            f"{type(sources).__name__} {sources!r:.60}")
        else:
            for i, src in enumerate(sources):
                if not isinstance(src, dict):
                    problems.append(f"metadata.sources[{i}] must be an {{id, file, sha256}} object, got {type(src).__name__}")
                    break
                bad = [k for k in ("id", "file", "sha256") if not isinstance(src.get(k), str)]
                bad += [k for k, v in src.items() if k not in bad and not isinstance(v, str)]
                if bad:
                    problems.append(f"metadata.sources[{i}] lacks or mistypes {', '.join(bad)} (strings expected)")
                    break
    return problems


def extra_field_problems(arrays: dict, metadata: dict) -> list[str]:
    """Arrays the format does not define. A file of a newer minor version may carry optional fields this
    reader does not know (they are ignored, docs/asset-format.md: Versioning); in a file of this reader's
    version or older, an unknown array is a problem (a foreign or edited file)."""
    extra = sorted(set(arrays) - set(ARRAY_FIELDS) - set(OPTIONAL_FIELDS) - {"total_variance"})
    if not extra:
        return []
    try:
        minor = parse_format_version(metadata.get("format_version"))[1]
    except ValueError:
        minor = None
    if minor is not None and minor > parse_format_version(FORMAT_VERSION)[1]:
        return []
    return [f"unknown array(s) {', '.join(map(repr, extra[:8]))}{' ...' if len(extra) > 8 else ''}: not fields of "
            f"format {metadata.get('format_version')} (a statbody asset holds only the documented fields)"]


def dtype_problems(a: dict) -> list[str]:
    """Each field's dtype kind against ``ARRAY_FIELDS`` (and ``OPTIONAL_FIELDS`` present); ``total_variance``
    a float scalar."""
    problems = []
    for name, dtype in {**ARRAY_FIELDS, **{n: d for n, d in OPTIONAL_FIELDS.items() if n in a}}.items():
        kind = np.dtype(dtype).kind
        got = a[name].dtype.kind
        ok = (got == kind) or (kind == "i" and got in "iu") or (kind == "U" and got == "U")
        if not ok:
            problems.append(f"{name} has dtype {a[name].dtype}, expected {np.dtype(dtype).name}")
    if a["total_variance"].dtype.kind != "f" or a["total_variance"].shape != ():
        problems.append(f"total_variance must be a float scalar, got dtype {a['total_variance'].dtype} shape {a['total_variance'].shape}")
    return problems


def finite_problems(a: dict) -> list[str]:
    """Float fields holding NaN or inf."""
    problems = []
    for name, x in a.items():
        if x.dtype.kind == "f" and not np.isfinite(x).all():
            problems.append(f"{name} has {int((~np.isfinite(x)).sum())} non-finite value(s) (NaN or inf)")
    return problems


def shape_problems(a: dict) -> list[str]:
    """Every field's shape, consistent in the vertex (k), component (t), joint (J) and landmark counts."""
    problems = []

    def shape_is(name, expected):
        got = a[name].shape
        if len(got) != len(expected) or any(e is not None and g != e for g, e in zip(got, expected)):
            want = "(" + ", ".join("?" if e is None else str(e) for e in expected) + ")"
            problems.append(f"{name} has shape {got}, expected {want}")
            return False
        return True

    if not shape_is("mean_vertices", (None, 3)):
        return problems
    k = a["mean_vertices"].shape[0]
    if k < 4:
        return problems + [f"mean_vertices has only {k} vertices"]
    shape_is("faces", (None, 3))
    ok_pca = shape_is("components", (None, k, 3))
    t = a["components"].shape[0] if ok_pca else None
    shape_is("variances", (t,))
    shape_is("explained_variance_ratio", (t,))
    shape_is("joint_names", (None,))
    J = a["joint_names"].shape[0] if a["joint_names"].ndim == 1 else None
    shape_is("joint_parents", (J,))
    shape_is("joint_orientations", (J, 3, 3))
    shape_is("joint_dof_limits", (J, 3, 2))
    shape_is("regressor_indptr", ((J or 0) + 1,))
    shape_is("regressor_indices", (None,))
    shape_is("regressor_weights", (a["regressor_indices"].shape[0] if a["regressor_indices"].ndim == 1 else None,))
    if shape_is("skin_joint_indices", (k, None)):
        n = a["skin_joint_indices"].shape[1]
        if not 1 <= n <= MAX_INFLUENCES:
            problems.append(f"skin_joint_indices has {n} influences per vertex, expected 1 to {MAX_INFLUENCES}")
        shape_is("skin_joint_weights", (k, n))
    shape_is("landmark_names", (None,))
    L = a["landmark_names"].shape[0] if a["landmark_names"].ndim == 1 else None
    shape_is("landmark_faces", (L,))
    shape_is("landmark_barycentrics", (L, 3))
    if "landmark_offsets" in a:
        shape_is("landmark_offsets", (L, 3))
    return problems


def pca_problems(a: dict) -> list[str]:
    """Face indices in range; orthonormal components; positive, sorted variances consistent with the total."""
    problems = []
    k, faces, t = a["mean_vertices"].shape[0], a["faces"], a["components"].shape[0]
    if faces.size and (faces.min() < 0 or faces.max() >= k):
        problems.append(f"faces index vertices outside 0..{k - 1} (min {faces.min()}, max {faces.max()})")
    if t:
        c = a["components"].reshape(t, -1).astype(np.float64)
        err = np.abs(c @ c.T - np.eye(t)).max()
        if err > ORTHONORMALITY_TOL:
            problems.append(f"components are not orthonormal (max |C C^T - I| = {err:.2e} > {ORTHONORMALITY_TOL:g})")
    var = a["variances"]
    if (var <= 0).any():
        problems.append(f"variances must be positive; component(s) {np.flatnonzero(var <= 0).tolist()} are not")
    elif (np.diff(var) > 1e-12 * max(var.max(), 1e-30)).any():
        problems.append("variances are not sorted in decreasing order")
    tv = float(a["total_variance"])
    if tv <= 0 or tv < var.sum() * (1 - 1e-6):
        problems.append(f"total_variance {tv:.6g} is smaller than the sum of the variances {var.sum():.6g}")
    elif t and np.abs(a["explained_variance_ratio"] - var / tv).max() > 1e-4:
        problems.append("explained_variance_ratio does not equal variances / total_variance")
    return problems


def skeleton_problems(a: dict) -> list[str]:
    """Joint names (identifiers, unique), one root first, parents before children, rotation-matrix rest
    frames, rotation limits within +-pi."""
    problems = []
    names = [str(x) for x in a["joint_names"]]
    J = len(names)
    bad_names = [x for x in names if not JOINT_NAME.match(x)]
    if bad_names:
        problems.append(f"joint name(s) {bad_names} are not identifiers (letters, digits, underscore)")
    dup = sorted({x for x in names if names.count(x) > 1})
    if dup:
        problems.append(f"duplicate joint name(s) {dup} (joint names must be unique leaf names)")
    if not J:
        return problems
    parents = a["joint_parents"].astype(np.int64)
    if parents[0] != -1:
        problems.append(f"joint 0 ({names[0]}) must be the root (parent -1), has parent {parents[0]}")
    out = [j for j in range(J) if not (-1 <= parents[j] < J)]
    if out:
        problems.append(f"joint_parents out of range for joint(s) {[names[j] for j in out]}")
    roots = [names[j] for j in range(1, J) if parents[j] == -1]
    if roots:
        problems.append(f"more than one root joint: {[names[0]] + roots}")
    order = [names[j] for j in range(1, J) if parents[j] >= j]
    if order:
        problems.append(
            f"joint(s) {order} come before their parent (parents must precede children; a cycle is impossible then)"
        )
    o = a["joint_orientations"].astype(np.float64)
    ortho = np.abs(o @ np.swapaxes(o, 1, 2) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(o)
    badj = [names[j] for j in range(J) if ortho[j] > 1e-4 or det[j] < 0]
    if badj:
        problems.append(f"joint_orientations of {badj} are not rotation matrices")
    lim = a["joint_dof_limits"]
    if (lim[..., 0] > lim[..., 1]).any() or (np.abs(lim) > np.pi + 1e-6).any():
        badl = sorted({names[j] for j in np.argwhere((lim[..., 0] > lim[..., 1]) | (np.abs(lim).max(-1) > np.pi + 1e-6))[:, 0]})
        problems.append(f"joint_dof_limits of {badl} have min > max or exceed +-pi")
    return problems


def regressor_problems(a: dict) -> list[str]:
    """The joint regressor: a valid CSR structure over the vertices, each joint's row summing to 1."""
    k, names = a["mean_vertices"].shape[0], [str(x) for x in a["joint_names"]]
    J = len(names)
    ip, ix, w = a["regressor_indptr"].astype(np.int64), a["regressor_indices"].astype(np.int64), a["regressor_weights"]
    if ip[0] != 0 or ip[-1] != ix.size or (np.diff(ip) < 0).any():
        return [f"regressor_indptr is not a valid CSR index pointer for {ix.size} entries"]
    problems = []
    if ix.size and (ix.min() < 0 or ix.max() >= k):
        problems.append(f"regressor_indices outside 0..{k - 1}")
    sums = np.add.reduceat(w.astype(np.float64), ip[:-1]) if ix.size else np.zeros(J)
    sums[np.diff(ip) == 0] = 0.0
    badr = [names[j] for j in range(J) if abs(sums[j] - 1.0) > WEIGHT_SUM_TOL]
    if badr:
        problems.append(f"joint_regressor rows of {badr} do not sum to 1 (sums {[round(float(sums[names.index(x)]), 6) for x in badr]})")
    return problems


def skinning_problems(a: dict) -> list[str]:
    """Skin influences index joints; weights non-negative, summing to 1 per vertex."""
    problems = []
    J = a["joint_names"].shape[0]
    si, sw = a["skin_joint_indices"], a["skin_joint_weights"].astype(np.float64)
    if si.min() < 0 or si.max() >= J:
        problems.append(f"skin_joint_indices outside 0..{J - 1} (min {si.min()}, max {si.max()})")
    if (sw < -1e-6).any():
        problems.append(f"skin_joint_weights has {int((sw < -1e-6).sum())} negative weight(s)")
    rs = sw.sum(axis=1)
    bad = np.flatnonzero(np.abs(rs - 1.0) > WEIGHT_SUM_TOL)
    if bad.size:
        problems.append(
            f"skin weights of {bad.size} vertex/vertices do not sum to 1 (first: vertex {bad[0]} sums to {rs[bad[0]]:.6f})"
        )
    return problems


def landmark_problems(a: dict) -> list[str]:
    """Unique landmark names on existing faces with valid barycentric coordinates."""
    problems = []
    lnames = [str(x) for x in a["landmark_names"]]
    dupl = sorted({x for x in lnames if lnames.count(x) > 1})
    if dupl:
        problems.append(f"duplicate landmark name(s) {dupl}")
    lf, m = a["landmark_faces"], a["faces"].shape[0]
    if lf.size and (lf.min() < 0 or lf.max() >= m):
        problems.append(f"landmark_faces outside 0..{m - 1}")
    lb = a["landmark_barycentrics"].astype(np.float64)
    if lb.size and ((lb < -1e-5).any() or np.abs(lb.sum(axis=1) - 1).max() > 1e-4):
        problems.append("landmark_barycentrics must be non-negative and sum to 1")
    if "landmark_offsets" in a and a["landmark_offsets"].size:
        worst = int(np.argmax(np.linalg.norm(a["landmark_offsets"].astype(np.float64), axis=1)))
        size = float(np.linalg.norm(a["landmark_offsets"][worst]))
        if size > MAX_LANDMARK_OFFSET_M:
            problems.append(f"landmark_offsets of {lnames[worst]!r} is {size:.3g} m, more than {MAX_LANDMARK_OFFSET_M:g} m "
                            "(a correction of the fitted landmarks, metres: millimetres stored by mistake?)")
    return problems


def plausibility_problems(a: dict) -> list[str]:
    """Lengths in metres with +Z up: the mean body's +Z extent (its stature) within ``PLAUSIBLE_STATURE_M``,
    and one standard deviation of the first component moving the vertices by less than
    ``MAX_COMPONENT_RMS_SHARE`` of it. A body stored in millimetres, centimetres or inches (or lying along
    another axis) is named as such."""
    lo, hi = PLAUSIBLE_STATURE_M
    extent = np.ptp(a["mean_vertices"].astype(np.float64), axis=0)
    stature = float(extent[2])
    if not lo <= stature <= hi:
        msg = (f"the mean body is {stature:.4g} m tall along +Z, not a plausible stature ({lo:g}-{hi:g} m; the "
               "format's lengths are metres)")
        fits = [f"{name} ({stature / k:.3g} m)" for name, k in LIKELY_UNITS.items() if lo <= stature / k <= hi]
        longest = int(np.argmax(extent))
        if fits:
            msg += f": the lengths look like {' or '.join(fits)}; convert every length to metres"
        elif longest < 2 and lo <= extent[longest] <= hi:
            msg += f"; the body is longest along {'XY'[longest]} ({extent[longest]:.3g} m): is its up axis not +Z?"
        return [msg]
    var = a["variances"].astype(np.float64)
    if var.size and var.max() > 0:
        rms = float(np.sqrt(var.max() / a["mean_vertices"].shape[0]))
        if rms > MAX_COMPONENT_RMS_SHARE * stature:
            return [f"one standard deviation of the first shape component moves the vertices by {rms:.3g} m (RMS), more "
                    f"than {MAX_COMPONENT_RMS_SHARE:g} of the {stature:.3g} m stature: the variances are not in m^2 "
                    f"(in mm^2 it would be {rms / 1000:.3g} m)"]
    return []


def checksum_problems(a: dict, metadata: dict) -> list[str]:
    """The stored content checksum against the one the contents give."""
    stored = metadata.get("checksum")
    if stored is None:
        return ["metadata has no checksum"]
    actual = content_checksum(a, metadata)
    if stored != actual:
        return [f"content checksum mismatch (stored {stored[:16]}…, contents give {actual[:16]}…): the file was modified or corrupted"]
    return []
