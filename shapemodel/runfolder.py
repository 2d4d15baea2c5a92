"""The output folder of a per-scan run (``statbody register``, ``statbody fit``): its identity, its state and
its cache of finished scans, so that an interrupted run resumes and a folder of another run is never
silently mixed with this one.

``OUT_DIR/run.json`` records the run's key (a digest of the statbody version, inputs and options) and its
``state`` (``running`` until the outputs are complete, then ``finished``). A rerun with the same key
resumes; a folder holding a *finished* run with another key is refused unless ``overwrite``; an unfinished
one is taken over (its cached scans stay reusable, since each cache entry carries its own key).
``OUT_DIR/cache/<id>.npz`` entries are plain npz files (no pickles) with their key and JSON metadata.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
import zlib
from pathlib import Path

import numpy as np

from formats.atomic import OutputError, atomic_path, make_dir
from formats.outdir import run_digest


def file_digest(path: Path) -> str:
    """SHA-256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _code_version() -> str:
    """The installed statbody distribution's version (cache entries of other versions are not reused)."""
    from importlib import metadata

    try:
        return metadata.version("statbody")
    except metadata.PackageNotFoundError:
        return "unknown"


def cache_key(*parts) -> str:
    """A short digest of the statbody version and ``parts`` (JSON-serialisable inputs and options): the key
    of a run or of one cache entry."""
    return run_digest([_code_version(), *parts])


# ------------------------------------------------------------------ cache entries
def write_cache(path: Path, key: str, meta: dict, **arrays: np.ndarray) -> None:
    """Cache entry ``path``: ``arrays`` with the ``key`` they were made for and JSON ``meta`` (atomic)."""
    with atomic_path(path, overwrite=True) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, key=np.array(key), meta=np.array(json.dumps(meta)), **arrays)


def read_cache(path: Path, key: str) -> tuple[dict, dict[str, np.ndarray]] | None:
    """(meta, arrays) of the cache entry at ``path`` if it was made with ``key``; None otherwise (missing,
    stale, corrupt). No pickles are loaded."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key:
                return None
            return json.loads(str(z["meta"])), {n: z[n] for n in z.files if n not in ("key", "meta")}
    except (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile, zlib.error):  # JSONDecodeError is a ValueError
        return None


# ------------------------------------------------------------------ the folder
def previous_run(out_dir: Path) -> dict | None:
    """The content of ``out_dir/run.json`` (None when absent or unreadable)."""
    try:
        data = json.loads((out_dir / "run.json").read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def check_run_folder(out_dir: Path, key: str, overwrite: bool, what: str, differs: str) -> str | None:
    """Create ``out_dir`` or check that the run ``key`` may write into it (module docstring); ``what`` names
    the kind of run ("registration"), ``differs`` what another key means ("other scans, template or
    options"). Returns a note when it takes over an unfinished run with another key; drops that run's
    ``metrics.json`` so it never describes this run's files."""
    make_dir(out_dir)
    if not any(out_dir.iterdir()) or overwrite:
        note = None
    else:
        previous = previous_run(out_dir)
        if previous is None:
            raise OutputError(f"{out_dir} exists, is not empty and is not a statbody {what} folder; "
                              "choose another --out or pass --overwrite")
        if previous.get("run_key") == key:
            return None
        finished = previous.get("state", "finished" if (out_dir / "metrics.json").is_file() else "running") == "finished"
        if finished:
            raise OutputError(f"{out_dir} holds a finished {what} run with {differs}; "
                              "choose another --out or pass --overwrite to replace it")
        note = (f"{out_dir} held an unfinished {what} run with {differs}; this run replaces it (its cached "
                "scans stay reusable)")
    if (previous_run(out_dir) or {}).get("run_key") != key:
        (out_dir / "metrics.json").unlink(missing_ok=True)
    return note
