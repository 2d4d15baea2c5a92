"""Atomic, no-clobber output files: write to a temporary sibling, then move it into place.

Every statbody writer goes through ``atomic_path`` so that an interrupted or failed write never leaves a
half-written file, and an existing file is never replaced unless the caller asks for it.
"""

from __future__ import annotations

import contextlib
import json
import os
import uuid
from pathlib import Path


class OutputError(OSError):
    """An output path that cannot be written (exists already, missing folder, no permission)."""


def check_writable(path: str | os.PathLike, overwrite: bool = False) -> Path:
    """Raise OutputError unless ``path`` can be created (or replaced, with ``overwrite``)."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputError(f"{path} already exists; refusing to overwrite it (pass overwrite / --overwrite to replace it)")
    if path.is_dir():
        raise OutputError(f"{path} is a directory, expected a file path")
    parent = path.parent if str(path.parent) else Path(".")
    if parent.exists() and not parent.is_dir():
        raise OutputError(f"cannot write {path}: {parent} is a file, not a folder")
    if not parent.is_dir():
        raise OutputError(f"cannot write {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"cannot write {path}: folder {parent} is not writable")
    return path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, overwrite: bool = False):
    """Yield a temporary path beside ``path`` (same suffix); move it onto ``path`` when the block succeeds.

    Without ``overwrite`` the final move fails with OutputError if ``path`` appeared meanwhile.
    On any exception the temporary file is removed and ``path`` is left as it was.
    """
    path = check_writable(path, overwrite)
    tmp = path.with_name(f".{path.stem}.partial-{uuid.uuid4().hex[:12]}{path.suffix}")
    try:
        yield tmp
        if not tmp.exists():
            raise OutputError(f"writer produced no data for {path}")
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        if overwrite:
            os.replace(tmp, path)
        else:
            try:
                os.link(tmp, path)  # atomic and fails if path exists
            except FileExistsError as exc:
                raise OutputError(f"{path} appeared while writing; refusing to overwrite it") from exc
            except OSError:  # filesystems without hard links
                if path.exists():
                    raise OutputError(f"{path} appeared while writing; refusing to overwrite it") from None
                os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def write_bytes(path: str | os.PathLike, data: bytes, overwrite: bool = False) -> Path:
    """Atomically write ``data`` to ``path``."""
    with atomic_path(path, overwrite) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_json(path: str | os.PathLike, obj, overwrite: bool = False) -> Path:
    """Atomically write ``obj`` as indented JSON (NaN/inf rejected, keys kept in insertion order)."""
    return write_bytes(path, (json.dumps(obj, indent=1, allow_nan=False) + "\n").encode(), overwrite)
