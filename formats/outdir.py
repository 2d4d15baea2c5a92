"""Output folders the commands write several files into: who owns what, resuming, moving outputs in.

A command that fills a folder the user names (``statbody track --out OUT``, ``build --out OUT``) must never
lose a file it did not write, never leave a half-written file, and let the same command, run again after an
interruption, finish the job without ``--overwrite``. The pieces, used by ``tracking.sequence`` and
``shapemodel.build``:

- :func:`claim`: ``OUT/.statbody-<command>.json`` (the run marker) records which run owns the folder (a
  digest of its inputs and options) and whether it finished. A folder holding statbody outputs of another
  run, or the finished outputs of this one, is refused unless ``overwrite``; the same run interrupted
  earlier (marker present, not finished) takes the folder over. The staging folder and the temporary files
  (``formats.atomic.PARTIAL_NAME``) a killed run left are removed.
- :func:`staging_folder` / :func:`publish`: outputs are written into a hidden folder and moved into OUT by
  renames (each one atomic), the summary file last; an entry of OUT is replaced only by the entry of the
  same name, or removed when it is one of the command's own outputs that this run did not produce. Every
  other file in OUT stays.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import re
import shutil
import uuid
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from .atomic import PARTIAL_NAME, OutputError, make_dir, write_json

STAGE_NAME = ".statbody-partial"


def run_digest(identity: dict) -> str:
    """A short, stable digest of a run's identity (JSON-serialisable: inputs and options)."""
    return hashlib.sha256(json.dumps(identity, sort_keys=True, default=str).encode()).hexdigest()[:24]


def marker_path(out_dir: Path, command: str) -> Path:
    return Path(out_dir) / f".statbody-{command}.json"


def read_marker(out_dir: Path, command: str) -> dict | None:
    """The run marker of ``command`` in ``out_dir`` (None when absent or unreadable)."""
    try:
        data = json.loads(marker_path(out_dir, command).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


@dataclass(frozen=True)
class Claim:
    """A folder claimed by one run: ``resumed`` when it takes over the same run interrupted earlier;
    ``removed`` lists the leftovers of killed runs (staging folders, temporary files) that were deleted;
    ``created``: the folder did not exist before; ``owned``: the command's output names."""

    out_dir: Path
    command: str
    run: str
    resumed: bool
    removed: tuple[str, ...]
    created: bool
    owned: tuple[str, ...]

    def finish(self) -> None:
        """Mark the run finished (its outputs are complete)."""
        previous = read_marker(self.out_dir, self.command) or {}
        write_json(marker_path(self.out_dir, self.command),
                   {**previous, "state": "finished", "finished": _now()}, overwrite=True)

    def abandon(self) -> None:
        """After a failure or an interruption: remove the staging folder and temporary files; when no
        output of the command is in the folder, the marker too (and the folder, when this run created it and
        it is empty), so a run that wrote nothing leaves nothing. Otherwise the marker stays ``running`` and
        the same command run again takes the folder over."""
        remove_leftovers(self.out_dir, self.owned)
        if any((self.out_dir / n).exists() for n in self.owned):
            return
        marker_path(self.out_dir, self.command).unlink(missing_ok=True)
        if self.created and not any(self.out_dir.iterdir()):
            self.out_dir.rmdir()


def claim(out_dir: str | Path, command: str, identity: dict, owned: Iterable[str], overwrite: bool) -> Claim:
    """Take ``out_dir`` for a run of ``command`` identified by ``identity`` (see the module docstring).

    ``owned``: the names (files and folders) the command writes into ``out_dir``. Raises OutputError when
    the folder cannot be created, or holds such outputs of a different or finished run and not ``overwrite``.
    """
    created = not Path(out_dir).is_dir()
    out_dir = make_dir(out_dir)
    owned = tuple(owned)
    run = run_digest(identity)
    previous = read_marker(out_dir, command)
    present = sorted(n for n in owned if (out_dir / n).exists() or (out_dir / n).is_symlink())
    same = previous is not None and previous.get("run") == run
    resumed = same and previous.get("state") != "finished"
    if present and not overwrite and not resumed:
        shown = ", ".join(present[:6]) + (", ..." if len(present) > 6 else "")
        if same:
            raise OutputError(f"{out_dir} already holds the finished outputs of this same {command} run ({shown}); "
                              "pass --overwrite to run it again")
        kind = f"the outputs of a different {command} run" if previous is not None else "statbody outputs"
        raise OutputError(f"{out_dir} already holds {kind} ({shown}); refusing to overwrite them: choose another "
                          "--out or pass --overwrite (files statbody did not write are kept)")
    removed = remove_leftovers(out_dir, owned)
    write_json(marker_path(out_dir, command), {
        "command": command, "run": run, "state": "running", "started": _now(), "identity": identity,
    }, overwrite=True)
    return Claim(out_dir, command, run, resumed, tuple(removed), created, owned)


def remove_leftovers(out_dir: Path, owned: Iterable[str] = ()) -> list[str]:
    """Delete what killed runs leave in ``out_dir``: staging folders and statbody's temporary files, at the
    top level and inside the ``owned`` folders. Returns the paths removed (relative to ``out_dir``)."""
    out_dir = Path(out_dir)
    removed = []
    folders = [out_dir] + [out_dir / n for n in owned if (out_dir / n).is_dir() and not (out_dir / n).is_symlink()]
    for folder in folders:
        entries = folder.iterdir() if folder == out_dir else folder.rglob("*")
        for p in list(entries):
            if p.name == STAGE_NAME and p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            elif PARTIAL_NAME.match(p.name) and (p.is_file() or p.is_symlink()):
                p.unlink(missing_ok=True)
            else:
                continue
            removed.append(str(p.relative_to(out_dir)))
    return removed


def unstaged(exc: OutputError) -> OutputError:
    """``exc`` with the paths in its message moved out of the staging folder (the file the user will look
    for is ``OUT/motion.usda``, not ``OUT/.statbody-partial/motion.usda``)."""
    return OutputError(re.sub(rf"[/\\]{re.escape(STAGE_NAME)}(?=[/\\])", "", str(exc)))


def staging_folder(out_dir: str | Path) -> Path:
    """A fresh, empty hidden folder ``out_dir/.statbody-partial`` to write outputs into."""
    stage = make_dir(out_dir) / STAGE_NAME
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir()
    return stage


def publish(stage: Path, out_dir: Path, last: Iterable[str] = (), owned: Iterable[str] = ()) -> list[str]:
    """Move every entry of ``stage`` into ``out_dir`` (the names in ``last`` at the end), replacing entries
    of the same name; remove the ``owned`` entries of ``out_dir`` that ``stage`` does not have (stale
    outputs of an earlier run); then remove ``stage``. Other entries of ``out_dir`` are kept.

    Each file is moved with one atomic rename; a folder replaces its namesake by a rename too (the old one
    is moved aside first, then deleted). Returns the names moved.
    """
    stage, out_dir = Path(stage), Path(out_dir)
    last = tuple(last)
    names = sorted(p.name for p in stage.iterdir())
    order = [n for n in names if n not in last] + [n for n in last if n in names]
    for name in sorted(set(owned) - set(names)):
        _remove(out_dir / name)
    for name in order:
        src, dst = stage / name, out_dir / name
        if src.is_dir() or dst.is_dir():
            aside = None
            if dst.exists() or dst.is_symlink():
                aside = out_dir / f".{name}.old-{uuid.uuid4().hex[:8]}"
                dst.rename(aside)
            src.rename(dst)
            if aside is not None:
                _remove(aside)
        else:
            src.replace(dst)
    shutil.rmtree(stage, ignore_errors=True)
    return order


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists() or path.is_symlink():
        path.unlink(missing_ok=True)


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
