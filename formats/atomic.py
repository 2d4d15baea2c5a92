"""Atomic, no-clobber output files: write to a temporary sibling, then move it into place.

Every statbody writer goes through ``atomic_path`` so that an interrupted or failed write never leaves a
half-written file, and an existing file is never replaced unless the caller asks for it. A write that
fails in the file system (full disk, read-only or vanished folder, no permission) is an ``OutputError``
naming the requested path, never the hidden temporary one. ``make_dir`` creates output folders with the
same kind of message. Temporary files are named ``.<stem>.partial-<12 hex digits><suffix>``
(``PARTIAL_NAME``), so a later run can recognise and remove the ones a killed run left behind.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import uuid
from pathlib import Path

PARTIAL_NAME = re.compile(r"^\..*\.partial-[0-9a-f]{12}(\.[A-Za-z0-9]+)?$")


class OutputError(OSError):
    """An output path that cannot be written (exists already, missing folder, no permission, disk full)."""


def os_error_text(exc: OSError) -> str:
    """The reason of an OSError in words, without the (possibly temporary) file name it carries."""
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return f"{exc.strerror or 'no space left on device'} (free some space or choose another output folder)"
    return exc.strerror or str(exc) or exc.__class__.__name__


def _existing_ancestor(path: Path) -> Path:
    for parent in path.absolute().parents:
        if parent.exists():
            return parent
    return Path("/")


def make_dir(path: str | os.PathLike, what: str = "output folder") -> Path:
    """Create the folder ``path`` (with its parents) unless it exists; OutputError naming it and the reason
    (a file in the way, a parent that refuses new entries or is not writable)."""
    path = Path(path)
    if path.is_dir():
        return path
    if path.exists() or path.is_symlink():
        raise OutputError(f"the {what} {path} is a file, expected a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        anc = _existing_ancestor(path)
        if not anc.is_dir():
            why = f"{anc} is a file, not a folder"
        elif not os.access(anc, os.W_OK | os.X_OK):
            why = f"folder {anc} is not writable"
        else:
            why = f"{anc} does not accept new folders ({os_error_text(exc)})"
        raise OutputError(f"cannot create the {what} {path}: {why}") from None
    return path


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
    On any exception the temporary file is removed and ``path`` is left as it was; a file-system error
    (disk full, no permission, ...) becomes an OutputError naming ``path``.
    """
    path = check_writable(path, overwrite)
    tmp = path.with_name(f".{path.stem}.partial-{uuid.uuid4().hex[:12]}{path.suffix}")
    try:
        try:
            yield tmp
            if not tmp.exists():
                raise OutputError(f"writer produced no data for {path}")
            _sync(tmp)
            _commit(tmp, path, overwrite)
        except OutputError:
            raise
        except OSError as exc:
            raise OutputError(f"cannot write {path}: {os_error_text(exc)}") from exc
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def _commit(tmp: Path, path: Path, overwrite: bool) -> None:
    """Move the finished ``tmp`` onto ``path`` (without ``overwrite`` only if ``path`` is still absent)."""
    if overwrite:
        os.replace(tmp, path)
        return
    try:
        os.link(tmp, path)  # atomic and fails if path exists
    except FileExistsError as exc:
        raise OutputError(f"{path} appeared while writing; refusing to overwrite it") from exc
    except OSError:  # filesystems without hard links
        if path.exists():
            raise OutputError(f"{path} appeared while writing; refusing to overwrite it") from None
        os.replace(tmp, path)


def _sync(path: Path) -> None:
    """Flush ``path`` to the disk (where a full disk shows at the latest)."""
    with open(path, "rb+") as fh:
        os.fsync(fh.fileno())


def write_bytes(path: str | os.PathLike, data: bytes, overwrite: bool = False) -> Path:
    """Atomically write ``data`` to ``path``."""
    with atomic_path(path, overwrite) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_json(path: str | os.PathLike, obj, overwrite: bool = False) -> Path:
    """Atomically write ``obj`` as indented JSON (NaN/inf rejected, keys kept in insertion order)."""
    return write_bytes(path, (json.dumps(obj, indent=1, allow_nan=False) + "\n").encode(), overwrite)
