"""Read and write the asset as a numpy ``.npz`` archive (never pickles).

Layout: one ``.npy`` member per field of ``asset.ARRAY_FIELDS``, ``total_variance`` (0-d float64) and
``metadata`` (0-d unicode string holding JSON). Members are written in sorted order with a fixed zip
timestamp, so the same asset gives a bit-identical file (apart from ``metadata.created``).
"""

from __future__ import annotations

import json
import zipfile
import zlib
from pathlib import Path

import numpy as np

from .asset import ARRAY_FIELDS, BodyAsset, asset_arrays, asset_from_arrays, with_checksum
from .atomic import atomic_path
from .validate import AssetError, asset_problems

MAX_MEMBER_BYTES = 2 << 30  # refuse members that would decompress to more than 2 GiB
ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


def read_npz_members(path: str | Path) -> dict[str, np.ndarray]:
    """Every array of an untrusted npz archive (asset, track, ...), with container-level errors as AssetError.

    Refuses members that are not ``.npy`` arrays, would decompress to more than 2 GiB, fail their CRC or
    hold pickled objects; never loads pickles.
    """
    path = Path(path)
    if not path.is_file():
        raise AssetError(path, ["file not found"])
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                if not info.filename.endswith(".npy"):
                    raise AssetError(path, [f"unexpected member {info.filename!r} (a statbody npz holds only .npy arrays)"])
                if info.file_size > MAX_MEMBER_BYTES:
                    raise AssetError(path, [f"member {info.filename!r} would decompress to {info.file_size} bytes"])
            bad = zf.testzip()
            if bad is not None:
                raise AssetError(path, [f"member {bad!r} is corrupt (CRC mismatch)"])
        arrays = {}
        with np.load(path, allow_pickle=False) as z:
            for name in z.files:
                try:
                    arrays[name] = z[name]
                except ValueError as exc:
                    if "pickle" in str(exc).lower():
                        raise AssetError(path, [f"array {name!r} is a pickled object array; statbody never loads pickles"]) from None
                    raise AssetError(path, [f"array {name!r} cannot be read: {exc}"]) from None
    except AssetError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, zlib.error, EOFError, OSError, ValueError, KeyError) as exc:
        raise AssetError(path, [f"not a readable npz archive (truncated or corrupt): {exc}"]) from None
    return arrays


def read_npz_arrays(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """Raw arrays and metadata of an asset npz, with container-level errors turned into AssetError."""
    path = Path(path)
    arrays = read_npz_members(path)
    if "metadata" not in arrays:
        if not set(arrays) & set(ARRAY_FIELDS):
            shown = ", ".join(sorted(arrays)[:8]) + (" ..." if len(arrays) > 8 else "")
            raise AssetError(path, [f"not a statbody asset: the npz holds array(s) {shown or '(none)'} but no 'metadata' "
                                    "and none of the asset's fields (mean_vertices, faces, components, ...)"])
        raise AssetError(path, ["missing 'metadata' (a JSON string)"])
    meta_raw = arrays.pop("metadata")
    if meta_raw.dtype.kind != "U" or meta_raw.shape != ():
        raise AssetError(path, [f"'metadata' must be a 0-d unicode string, got dtype {meta_raw.dtype} shape {meta_raw.shape}"])
    try:
        metadata = json.loads(str(meta_raw))
    except json.JSONDecodeError as exc:
        raise AssetError(path, [f"'metadata' is not valid JSON: {exc}"]) from None
    if not isinstance(metadata, dict):
        raise AssetError(path, ["'metadata' JSON must be an object"])
    return arrays, metadata


def read_npz(path: str | Path) -> BodyAsset:
    """Load and fully validate an asset npz. Raises AssetError naming the file and each problem."""
    arrays, metadata = read_npz_arrays(path)
    problems = asset_problems(arrays, metadata)
    if problems:
        raise AssetError(path, problems)
    return asset_from_arrays(arrays, metadata)


def write_npz(asset: BodyAsset, path: str | Path, overwrite: bool = False) -> Path:
    """Validate ``asset``, stamp its checksum and write it atomically to ``path``.

    Refuses to replace an existing file unless ``overwrite``; never writes an invalid asset.
    """
    asset = with_checksum(asset)
    arrays = asset_arrays(asset)
    problems = asset_problems(arrays, asset.metadata)
    if problems:
        raise AssetError(path, problems)
    arrays["metadata"] = np.asarray(json.dumps(asset.metadata, sort_keys=True, allow_nan=False))
    with atomic_path(path, overwrite) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for name in sorted(arrays):
                info = zipfile.ZipInfo(name + ".npy", date_time=ZIP_EPOCH)
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                with zf.open(info, "w", force_zip64=True) as fh:
                    np.lib.format.write_array(fh, np.asarray(arrays[name]), allow_pickle=False)
    return Path(path)
