"""Bad inputs, as a new user would give them, through the ``statbody`` command line (issue 14).

One table, ``CASES``: each row makes one bad input in a fresh folder (from a small synthetic sequence and
scan set shared by the module), runs one command (in this process, or as a subprocess where a real signal
matters) and checks what the user sees and what is left on disk:

- the exit status the command's --help documents (0 ok, 1 some items failed, 2 unusable input, 130
  interrupted; argparse usage errors are 2 as well);
- no Python traceback on stderr;
- the message names the file or option and the problem (regular expressions);
- the watched output folder: every file that was there before is still there, unchanged, unless the row
  allows it to be replaced; nothing new appears but what the row allows; no temporary or staging file of
  statbody's is left anywhere in it;
- row-specific checks afterwards (the corrected or repeated command finishes, a rerun resumes, ...).

Rows marked ``passing`` held before issue 14 and stay as they are; the others failed on the code before it.
"""

from __future__ import annotations

import contextlib
import errno
import fnmatch
import hashlib
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import psutil
import pytest
import trimesh

from formats import default_asset_path
from formats.asset import content_checksum
from formats.atomic import PARTIAL_NAME
from formats.npz import read_npz_arrays
from formats.outdir import STAGE_NAME
from statbody.cli import main

SCAN_IDS = ("syn000", "syn001", "syn002", "syn003", "syn004")
REGISTER = ["--no-progress", "--workers", "1", "--template-vertices", "800"]
TRACK = ["--no-progress"]


# ----------------------------------------------------------------------------------------- shared data
@dataclass(frozen=True)
class Data:
    """The module's inputs: a 2-camera, 3-frame 160x120 sequence and 5 scans of ~15k vertices (mm, z up)."""

    seq: Path
    scans: Path


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Data:
    from formats import load_asset
    from shapemodel.synthetic_scans import ScanSimConfig, simulate_scans
    from tracking.synthetic import SynthConfig, synth_sequence

    root = tmp_path_factory.mktemp("bad-inputs")
    seq = synth_sequence(load_asset("default"), root / "seq", SynthConfig(cams=2, frames=3, res=(160, 120), seed=0))
    simulate_scans("default", root / "scans", ScanSimConfig(n=len(SCAN_IDS), vertices=15_000, seed=0), progress=False)
    return Data(seq, root / "scans")


def copy_seq(data: Data, dst: Path) -> Path:
    shutil.copytree(data.seq, dst, ignore=shutil.ignore_patterns("masks", "gt.npz", "meta.json"))
    return dst


def copy_scans(data: Data, dst: Path, ids=SCAN_IDS) -> Path:
    for sub in ("scans", "landmarks"):
        (dst / sub).mkdir(parents=True)
    for sid in ids:
        shutil.copy(data.scans / "scans" / f"{sid}.ply", dst / "scans")
        for suffix in (".pp", ".csv"):
            shutil.copy(data.scans / "landmarks" / f"{sid}{suffix}", dst / "landmarks")
    return dst


def reference_of(scans: Path) -> str:
    """The scan the template would be made from (closest to the Procrustes mean landmark configuration)."""
    from shapemodel.landmarks import DEFAULT_SCHEME, load_scan_landmarks
    from shapemodel.template import choose_reference

    sets = {p.stem: load_scan_landmarks(p, DEFAULT_SCHEME)[0] for p in sorted((scans / "scans").glob("*.ply"))}
    return choose_reference(sets)[0]


def truncate(path: Path, keep: float = 0.4) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def as_videos(seq: Path) -> None:
    """Replace images/<cam>/ by <cam>.mp4."""
    for cam_dir in sorted((seq / "images").iterdir()):
        files = sorted(cam_dir.iterdir())
        h, w = cv2.imread(str(files[0])).shape[:2]
        writer = cv2.VideoWriter(str(seq / f"{cam_dir.name}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (w, h))
        for f in files:
            writer.write(cv2.imread(str(f)))
        writer.release()
    shutil.rmtree(seq / "images")


def write_asset(path: Path, arrays: dict, meta: dict, restamp: bool = True) -> Path:
    """An asset npz from raw arrays and metadata, its checksum re-stamped (as a careful forger would)."""
    meta = dict(meta)
    if restamp:
        meta["checksum"] = content_checksum(arrays, meta)
    np.savez(path, metadata=np.asarray(json.dumps(meta)), **arrays)
    return path


def default_arrays() -> tuple[dict, dict]:
    return read_npz_arrays(default_asset_path())


class FullDisk:
    """A full disk for the atomic writer: flushing a temporary file whose name matches ``pattern`` fails
    with ENOSPC (as the kernel reports a full disk at write or fsync time)."""

    def __init__(self, pattern: str):
        self.pattern = pattern
        self.hits: list[str] = []

    def install(self, monkeypatch) -> None:
        import formats.atomic as atomic

        real = atomic._sync

        def sync(path: Path) -> None:
            if fnmatch.fnmatch(path.name, self.pattern):
                self.hits.append(path.name)
                raise OSError(errno.ENOSPC, "No space left on device", str(path))
            real(path)

        monkeypatch.setattr(atomic, "_sync", sync)


# ----------------------------------------------------------------------------------------- one row
@dataclass
class Expect:
    """What one row runs and what it expects (see the module docstring).

    argv: the command line after ``statbody``. code: the exit status. says: regular expressions the output
    (stdout + stderr) must match. out: the folder to watch; replaced: glob patterns (relative paths) of
    files in it that the run may create or replace. then: checks afterwards. fault: installs a fault
    (full disk) with the monkeypatch. interrupt: (signal, trigger) to run the command as a subprocess and
    send it the signal once ``trigger()`` is true (to its process group with ``group``).
    """

    argv: list[str]
    code: int
    says: tuple[str, ...] = ()
    out: Path | None = None
    replaced: tuple[str, ...] = ()
    then: Callable[[], None] | None = None
    fault: FullDisk | None = None
    interrupt: tuple[int, Callable[[], bool]] | None = None
    group: bool = False  # send the signal to the whole process group, as Ctrl-C in a terminal does


def listing(folder: Path | None) -> dict[str, str]:
    """{relative path: sha256 (files) or 'dir'} of everything under ``folder``."""
    if folder is None or not folder.exists():
        return {}
    out = {}
    for p in sorted(folder.rglob("*")):
        rel = str(p.relative_to(folder))
        out[rel] = "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def leftovers(folder: Path | None) -> list[str]:
    """statbody's temporary files and staging folders under ``folder``."""
    if folder is None or not folder.exists():
        return []
    return [str(p) for p in folder.rglob("*") if PARTIAL_NAME.match(p.name) or p.name == STAGE_NAME
            or p.name.endswith(".partial") or ".old-" in p.name]


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """``statbody ARGV`` in this process: exit status, stdout, stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main([str(a) for a in argv])
        except SystemExit as exc:  # argparse usage errors
            code = exc.code if isinstance(exc.code, int) else 2
    return code, out.getvalue(), err.getvalue()


def run_interrupted(argv: list[str], sig: int, trigger: Callable[[], bool], group: bool = False,
                    timeout: float = 120.0) -> tuple[int, str, str]:
    """``statbody ARGV`` as a subprocess, sent ``sig`` as soon as ``trigger()`` holds."""
    proc = subprocess.Popen([sys.executable, "-m", "statbody.cli", *map(str, argv)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=group)
    t0 = time.monotonic()
    while proc.poll() is None and not trigger():
        assert time.monotonic() - t0 < timeout, "the trigger never fired"
        time.sleep(0.005)
    assert proc.poll() is None, "the command ended before the signal could be sent"
    if group:
        os.killpg(proc.pid, sig)
    else:
        proc.send_signal(sig)
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


CASES: list = []
PASSING: set[str] = set()  # rows that held before issue 14 (kept so that they stay so)


def case(passing: bool = False):
    """Register a row: a function (tmp_path, data) -> Expect."""

    def register(fn):
        CASES.append(pytest.param(fn, id=fn.__name__))
        if passing:
            PASSING.add(fn.__name__)
        return fn

    return register


# ----------------------------------------------------------------------------------------- track
def _broken_calibration(tmp, data, name, content: bytes) -> Expect:
    seq = copy_seq(data, tmp / "seq")
    (seq / name).write_bytes(content)
    return Expect(["track", seq, "--out", tmp / "out", *TRACK], 2,
                  (rf"{name}: (not a readable OpenCV YAML/XML file|the calibration file is empty)",),
                  out=tmp, replaced=("seq", "seq/*"), then=lambda: _assert_absent(tmp / "out"))


def _assert_absent(path: Path) -> None:
    assert not path.exists(), sorted(p.name for p in path.iterdir())


@case()
def track_calibration_broken_yaml(tmp, data):
    return _broken_calibration(tmp, data, "intri.yml", b"%YAML:1.0\nnames: [cam0, cam1\nK_cam0: !!opencv-matrix\n")


@case()
def track_calibration_empty_intri(tmp, data):
    return _broken_calibration(tmp, data, "intri.yml", b"")


@case()
def track_calibration_random_bytes_extri(tmp, data):
    return _broken_calibration(tmp, data, "extri.yml", np.random.default_rng(1).bytes(700))


@case(passing=True)
def track_calibration_nan_focal_length(tmp, data):
    seq = copy_seq(data, tmp / "seq")
    text = (seq / "intri.yml").read_text()
    start = text.index("data: [", text.index("K_cam1")) + len("data: [")
    (seq / "intri.yml").write_text(text[:start] + " .Nan," + text[text.index(",", start) + 1:])
    return Expect(["track", seq, "--out", tmp / "out", *TRACK], 2, (r"cam1.*non-finite",))


@case()
def track_out_under_a_regular_file(tmp, data):
    (tmp / "afile").write_text("x")
    return Expect(["track", data.seq, "--out", tmp / "afile" / "out", *TRACK], 2,
                  (r"cannot create the output folder .*afile/out: .*afile is a file, not a folder",), out=tmp)


@case()
def track_out_is_a_regular_file(tmp, data):
    (tmp / "afile").write_text("x")
    return Expect(["track", data.seq, "--out", tmp / "afile", *TRACK], 2,
                  (r"output folder .*afile is a file, expected a folder",), out=tmp)


@case()
def track_out_parent_refuses_new_folders(tmp, data):
    return Expect(["track", data.seq, "--out", "/sys/statbody-out", *TRACK], 2,
                  (r"cannot create the output folder /sys/statbody-out: ",))


@case()
def track_unknown_dof_joint(tmp, data):
    return Expect(["track", data.seq, "--out", tmp / "out", "--dof", "elbow_l,tail", *TRACK], 2,
                  (r"DOF list 'elbow_l,tail': no joint\(s\) 'tail'.*elbow_l",), out=tmp)


@case()
def track_max_frames_zero(tmp, data):
    return Expect(["track", data.seq, "--out", tmp / "out", "--max-frames", "0", *TRACK], 2,
                  (r"usage: statbody track", r"argument --max-frames: must be at least 1, got 0"), out=tmp)


@case()
def track_seq_dir_is_a_file(tmp, data):
    (tmp / "seq.zip").write_bytes(b"PK")
    return Expect(["track", tmp / "seq.zip", "--out", tmp / "out", *TRACK], 2,
                  (r"sequence folder .*seq\.zip is a file, expected a folder",), out=tmp)


@case()
def track_unreadable_video_is_a_bad_camera(tmp, data):
    seq = copy_seq(data, tmp / "seq")
    as_videos(seq)
    (seq / "cam1.mp4").write_bytes(np.random.default_rng(2).bytes(4000))
    out = tmp / "out"

    def then():
        tr = np.load(out / "track.npz")
        assert list(tr["camera_names"]) == ["cam0"] and bool(tr["tracked"].all())

    return Expect(["track", seq, "--out", out, *TRACK], 0,
                  (r"tracked  .*seq: 3 frames", r"warning: camera cam1: cannot open the video .*cam1\.mp4.*ignored"),
                  then=then)


@case()
def track_every_frame_unreadable_is_a_failure(tmp, data):
    seq = copy_seq(data, tmp / "seq")
    for p in (seq / "images").rglob("*.jpg"):
        p.write_bytes(b"not a jpeg")
    out = tmp / "out"

    def then():
        m = json.loads((out / "metrics.json").read_text())
        assert m["lost_frames"] == [0, 1, 2] and not (out / "track.npz").exists()

    return Expect(["track", seq, "--out", out, *TRACK], 1,
                  (r"FAILED   .*seq: the person was not found in any of its 3 frames.*000000\.jpg is not a decodable image",),
                  then=then)


@case(passing=True)
def track_corrupt_frame_is_flagged_and_the_rest_tracks(tmp, data):
    seq = copy_seq(data, tmp / "seq")
    (seq / "images" / "cam0" / "000001.jpg").write_bytes(b"")
    out = tmp / "out"

    def then():
        m = json.loads((out / "metrics.json").read_text())
        assert any("000001.jpg is not a decodable image" in f for f in m["per_frame"][1]["flags"])
        assert m["lost_frames"] == []

    return Expect(["track", seq, "--out", out, *TRACK], 0, (r"tracked  .*3 frames",), then=then)


@case()
def track_full_disk_writes_metrics_last_or_nothing(tmp, data):
    out = tmp / "out"
    out.mkdir()
    (out / "thesis.docx").write_bytes(b"the user's own file")
    disk = FullDisk(".motion.partial-*.usda")

    def then():
        assert disk.hits, "the fault never fired"
        assert sorted(p.name for p in out.iterdir()) == ["thesis.docx"]  # nothing, not a part of the outputs
        disk.pattern = "no file"  # space freed: the same command now finishes
        code, _, err = run_cli(["track", data.seq, "--out", out, *TRACK])
        assert code == 0 and (out / "metrics.json").is_file() and (out / "motion.usda").is_file(), err

    return Expect(["track", data.seq, "--out", out, *TRACK], 2,
                  (r"cannot write .*out/motion\.usda: No space left on device",), out=out, fault=disk, then=then)


@case(passing=True)
def track_refuses_another_runs_outputs_without_overwrite(tmp, data):
    out = tmp / "out"
    assert run_cli(["track", data.seq, "--out", out, "--max-frames", "2", *TRACK])[0] == 0
    return Expect(["track", data.seq, "--out", out, *TRACK], 2, (r"(already exists|already holds).*--overwrite",), out=out)


@case(passing=True)
def track_overwrite_keeps_foreign_files(tmp, data):
    out = tmp / "out"
    assert run_cli(["track", data.seq, "--out", out, "--max-frames", "2", "--overlays", *TRACK])[0] == 0
    (out / "thesis.docx").write_bytes(b"keep me")

    def then():
        assert np.load(out / "track.npz")["tracked"].shape == (3,)

    return Expect(["track", data.seq, "--out", out, "--overwrite", *TRACK], 0, (r"tracked  .*3 frames",), out=out,
                  replaced=("track.npz", "metrics.json", "motion.*", "stature.png", ".statbody-track.json", "overlays*"),
                  then=then)


def _resume_after(tmp, data, sig: int, moment: str) -> Expect:
    """Interrupt ``track --overlays`` with ``sig`` in the frame loop (once the first overlay image exists) or
    while it writes its outputs (once track.npz, or its temporary file, exists), wherever the version under
    test puts them; the same command run again must finish without --overwrite and leave nothing behind."""
    out = tmp / "out"
    out.mkdir()
    (out / "notes.txt").write_text("the user's own file")
    first = "000000.jpg" if moment == "frames" else "track"

    def trigger() -> bool:
        return any(p.name.startswith(first) or p.name.startswith(f".{first}.partial-") for p in out.rglob("*"))

    argv = ["track", data.seq, "--out", out, "--overlays", *TRACK]

    def then():
        code, stdout, err = run_cli(argv)
        assert code == 0, err
        assert "tracked  " in stdout
        names = {p.name for p in out.iterdir()}
        assert {"track.npz", "metrics.json", "motion.bvh", "motion.usda", "stature.png", "overlays", "notes.txt"} <= names
        assert len(list((out / "overlays").rglob("*.jpg"))) == 6
        assert json.loads((out / ".statbody-track.json").read_text())["state"] == "finished"
        assert not leftovers(out)
        assert bool(np.load(out / "track.npz")["tracked"].all())

    says = (r"interrupted; .*run the same command again",) if sig == signal.SIGINT else ()
    return Expect(argv, 130 if sig == signal.SIGINT else -signal.SIGKILL, says, then=then, interrupt=(sig, trigger))


@case()
def track_killed_while_writing_resumes(tmp, data):
    return _resume_after(tmp, data, signal.SIGKILL, "writing")


@case()
def track_interrupted_in_the_frame_loop_resumes(tmp, data):
    return _resume_after(tmp, data, signal.SIGINT, "frames")


# ----------------------------------------------------------------------------------------- assets
def _bad_asset(tmp, data, arrays, meta, *says) -> Expect:
    path = write_asset(tmp / "bad.npz", arrays, meta)

    def then():  # the same file is refused by every command that reads an asset
        for argv in (["info", path], ["track", data.seq, "--out", tmp / "o", "--asset", path, *TRACK]):
            code, _, err = run_cli(argv)
            assert code == 2 and "bad.npz" in err and "Traceback" not in err, (argv, err)

    return Expect(["validate", path], 1, (rf"FAIL  .*bad\.npz",) + says, then=then)


@case()
def asset_in_millimetres(tmp, data):
    a, m = default_arrays()
    a = {**a, "mean_vertices": a["mean_vertices"] * 1000, "variances": a["variances"] * 1e6,
         "total_variance": a["total_variance"] * 1e6}
    return _bad_asset(tmp, data, a, m, r"1644 m tall .*look like millimetres \(1\.64 m\)")


@case()
def asset_variances_in_square_millimetres(tmp, data):
    a, m = default_arrays()
    a = {**a, "variances": a["variances"] * 1e6, "total_variance": a["total_variance"] * 1e6}
    return _bad_asset(tmp, data, a, m, r"variances are not in m\^2")


@case()
def asset_lying_along_y(tmp, data):
    a, m = default_arrays()
    a = {**a, "mean_vertices": np.ascontiguousarray(a["mean_vertices"][:, [0, 2, 1]])}
    return _bad_asset(tmp, data, a, m, r"0\.314\d* m tall along \+Z.*longest along Y \(1\.64 m\): is its up axis not \+Z")


@case()
def asset_license_is_a_number(tmp, data):
    a, m = default_arrays()
    return _bad_asset(tmp, data, a, {**m, "license": 42}, r"metadata\.license must be a string, got int 42")


@case()
def asset_sources_is_a_string(tmp, data):
    a, m = default_arrays()
    return _bad_asset(tmp, data, a, {**m, "sources": "scans/"}, r"metadata\.sources must be a list")


@case()
def asset_unknown_extra_array(tmp, data):
    a, m = default_arrays()
    return _bad_asset(tmp, data, {**a, "payload": np.arange(10)}, m, r"unknown array\(s\) 'payload'")


@case()
def asset_foreign_npz(tmp, data):
    path = tmp / "weights.npz"
    np.savez(path, W=np.zeros((4, 4)), b=np.ones(4))
    return Expect(["validate", path], 1, (r"weights\.npz", r"not a statbody asset: the npz holds array\(s\) W, b"))


@case(passing=True)
def asset_weights_edited_checksum_restamped(tmp, data):
    a, m = default_arrays()
    return _bad_asset(tmp, data, {**a, "skin_joint_weights": a["skin_joint_weights"] * 0.5}, m, r"do not sum to 1")


@case(passing=True)
def asset_truncated_npz(tmp, data):
    path = tmp / "cut.npz"
    path.write_bytes(default_asset_path().read_bytes()[:50_000])
    return Expect(["validate", path], 1, (r"cut\.npz", r"not a readable npz archive"))


@case(passing=True)
def asset_usd_with_a_sublayer(tmp, data):
    path = tmp / "body.usda"
    assert run_cli(["export", "default", "-o", path])[0] == 0
    text = path.read_text()
    path.write_text(text.replace("(\n", '(\n    subLayers = [@/etc/passwd@]\n', 1))
    return Expect(["validate", path], 1, (r"body\.usda", r"sublayer"))


@case()
def export_to_a_folder_that_refuses_files(tmp, data):
    return Expect(["export", "default", "--format", "gltf", "-o", "/proc/statbody.glb"], 2,
                  (r"cannot write /proc/statbody\.glb: ",))


@case()
def export_on_a_full_disk(tmp, data):
    out = tmp / "out"
    out.mkdir()
    (out / "old.glb").write_bytes(b"an earlier export")
    disk = FullDisk("*.glb")
    return Expect(["export", "default", "--format", "gltf", "-o", out / "body.glb"], 2,
                  (r"cannot write .*out/body\.glb: No space left on device",), out=out, fault=disk)


@case(passing=True)
def export_never_replaces_a_file_silently(tmp, data):
    out = tmp / "out"
    out.mkdir()
    (out / "body.npz").write_bytes(b"someone's asset")
    return Expect(["export", "default", "--format", "npz", "-o", out / "body.npz"], 2, (r"body\.npz already exists",),
                  out=out)


# ----------------------------------------------------------------------------------------- register / build
@case()
def register_out_in_a_folder_that_refuses_folders(tmp, data):
    scans = copy_scans(data, tmp / "scans", SCAN_IDS[:3])
    return Expect(["register", scans, "--out", "/proc/statbody-out", *REGISTER], 2,
                  (r"cannot create the output folder /proc/statbody-out: .*/proc",))


@case()
def register_out_under_a_regular_file(tmp, data):
    scans = copy_scans(data, tmp / "scans", SCAN_IDS[:3])
    (tmp / "afile").write_text("x")
    return Expect(["register", scans, "--out", tmp / "afile" / "out", *REGISTER], 2,
                  (r"afile/out: .*afile is a file, not a folder",), out=tmp)


@case()
def register_scan_dir_is_a_file(tmp, data):
    (tmp / "scans.zip").write_bytes(b"PK")
    return Expect(["register", tmp / "scans.zip", "--out", tmp / "out", *REGISTER], 2,
                  (r"scan folder .*scans\.zip is a file, expected a folder",), out=tmp)


@case()
def register_truncated_reference_scan_does_not_sink_the_set(tmp, data):
    scans = copy_scans(data, tmp / "scans", SCAN_IDS[:4])
    ref = reference_of(scans)
    truncate(scans / "scans" / f"{ref}.ply")
    out = tmp / "out"

    def then():
        m = json.loads((out / "metrics.json").read_text())
        assert m["summary"]["registered"] == 3 and m["template"]["chosen"]["id"] != ref
        assert ref in m["template"]["chosen"]["rejected"]
        assert len(list((out / "registrations").glob("*.ply"))) == 3

    return Expect(["register", scans, "--out", out, *REGISTER], 1,
                  (rf"registered 3 of 4 scans", rf"ERROR    {ref}: .*{ref}\.ply: cannot read the mesh",
                   rf"warning: scan {ref} could not be made into the template"), then=then)


@case()
def register_failed_run_does_not_block_its_corrected_rerun(tmp, data):
    scans = copy_scans(data, tmp / "scans", SCAN_IDS[:3])
    truncate(scans / "scans" / "syn000.ply")
    out = tmp / "out"
    argv = ["register", scans, "--out", out, "--reference", "syn000", *REGISTER]

    def then():
        shutil.copy(data.scans / "scans" / "syn000.ply", scans / "scans")  # the user fixes the scan
        code, stdout, err = run_cli(argv)
        assert code in (0, 1) and "registered 3 of 3 scans" in stdout, err

    return Expect(argv, 2, (r"syn000\.ply: cannot read the mesh",), then=then)


@case()
def register_nan_vertices_are_dropped_with_a_warning(tmp, data):
    scans = copy_scans(data, tmp / "scans", SCAN_IDS[:3])
    path = scans / "scans" / "syn001.ply"
    mesh = trimesh.load(path, process=False)
    v = np.asarray(mesh.vertices).copy()
    v[[10, 500, 900]] = np.nan
    trimesh.Trimesh(v, mesh.faces, process=False).export(path)
    out = tmp / "out"

    def then():
        m = json.loads((out / "metrics.json").read_text())
        assert m["scans"]["syn001"]["qa"]["cleaning"]["nonfinite_vertices"] == 3
        assert any("syn001.ply: 3 vertex/vertices with non-finite" in w for w in m["warnings"])

    return Expect(["register", scans, "--out", out, *REGISTER], None,
                  (r"registered 3 of 3 scans",
                   r"warning: .*syn001\.ply: 3 vertex/vertices with non-finite coordinates \(NaN or inf\) were dropped, "
                   r"with the \d+ face\(s\) using them"), then=then)


@case()
def register_conflicting_pp_and_csv(tmp, data):
    scans = copy_scans(data, tmp / "scans", SCAN_IDS[:3])
    csv = scans / "landmarks" / "syn002.csv"
    rows = csv.read_text().splitlines()
    name, x, y, z = rows[5].split(",")
    rows[5] = ",".join([name, f"{float(x) + 25.0:.6f}", y, z])  # one landmark 25 mm off in the .csv only
    csv.write_text("\n".join(rows) + "\n")
    return Expect(["register", scans, "--out", tmp / "out", *REGISTER], 1,
                  (rf"ERROR    syn002: .*landmark files .*syn002\.pp and .*syn002\.csv disagree: {name} differs by 25",
                   r"2 scan\(s\) have several landmark files that agree; used: \.pp over \.csv"))


@case()
def register_full_disk_then_resumes(tmp, data):
    scans = copy_scans(data, tmp / "scans", SCAN_IDS[:3])
    out = tmp / "out"
    disk = FullDisk(".syn001.partial-*.ply")  # registrations/syn000.ply is written, syn001.ply fails
    argv = ["register", scans, "--out", out, *REGISTER]

    def then():
        assert disk.hits and not (out / "metrics.json").exists()
        assert json.loads((out / "run.json").read_text())["state"] == "running"
        assert [p.name for p in (out / "registrations").iterdir()] == ["syn000.ply"]
        trimesh.load(out / "registrations" / "syn000.ply")  # complete, not half-written
        disk.pattern = "no file"  # space freed: the same command resumes from the cache
        t0 = time.perf_counter()
        code, stdout, err = run_cli(argv)
        assert code in (0, 1) and "registered 3 of 3 scans" in stdout and "3 scan(s) already registered" in err, err
        assert time.perf_counter() - t0 < 30.0

    return Expect(argv, 2, (r"cannot write .*registrations/syn001\.ply: No space left on device",), out=out,
                  replaced=("*",), fault=disk, then=then)


@case(passing=True)
def register_refuses_a_foreign_folder(tmp, data):
    scans = copy_scans(data, tmp / "scans", SCAN_IDS[:3])
    out = tmp / "out"
    out.mkdir()
    (out / "thesis.docx").write_bytes(b"keep me")
    return Expect(["register", scans, "--out", out, *REGISTER], 2,
                  (r"is not empty and is not a statbody registration folder",), out=out)


@case()
def build_out_under_a_regular_file(tmp, data):
    (tmp / "afile").write_text("x")
    return Expect(["build", data.scans, "--out", tmp / "afile" / "b" / "c", *REGISTER], 2,
                  (r"cannot create the output folder .*afile/b/c: .*afile is a file, not a folder",), out=tmp)


@case()
def build_overwrite_keeps_the_users_files(tmp, data):
    scans = copy_scans(data, tmp / "scans", SCAN_IDS[:4])
    out = tmp / "model"
    first = ["build", scans, "--out", out, "--components", "2", "--no-report", "--usd", "usdc", *REGISTER]
    code, _, err = run_cli(first)
    assert code == 0, err
    (out / "thesis.docx").write_bytes(b"chapter 1")
    (out / "notes").mkdir()
    (out / "notes" / "todo.txt").write_text("cite Tarumi et al.")

    def then():
        assert (out / "thesis.docx").read_bytes() == b"chapter 1" and (out / "notes" / "todo.txt").is_file()
        assert (out / "body.usda").is_file() and not (out / "body.usdc").exists()  # the earlier build's output went

    return Expect(["build", scans, "--out", out, "--components", "2", "--no-report", "--overwrite", *REGISTER], 0,
                  (r"built .*body\.npz: 3 scans",), out=out,
                  replaced=("body.*", "metrics.json", "build.log", "run.json", "template*", "registrations*", "cache*"),
                  then=then)


@case(passing=True)
def build_refuses_an_existing_folder(tmp, data):
    out = tmp / "model"
    out.mkdir()
    (out / "thesis.docx").write_bytes(b"chapter 1")
    return Expect(["build", data.scans, "--out", out, *REGISTER], 2, (r"already exists; refusing to overwrite it",),
                  out=tmp)


@case()
def build_stopped_counts_registrations_not_the_template(tmp, data):
    scans = copy_scans(data, tmp / "scans", SCAN_IDS[:4])
    bad = next(s for s in SCAN_IDS[:4] if s != reference_of(scans))
    truncate(scans / "scans" / f"{bad}.ply")
    return Expect(["build", scans, "--out", tmp / "model", "--components", "3", *REGISTER], 2,
                  (r"asked for 3 components but 3 usable scans .*allow at most 2",
                   r"build stopped; 3 cached registration\(s\) and the template kept"))


def _build_with_workers_interrupted(tmp, data, sig: int, group: bool) -> Expect:
    """``build --workers 2`` sent ``sig`` once both workers run: no worker (nor multiprocessing's resource
    tracker) may survive the command."""
    scans = copy_scans(data, tmp / "scans", SCAN_IDS[:4])
    procs: dict[str, list] = {}

    def workers_running() -> bool:
        kids = [k for c in psutil.Process().children() for k in c.children(recursive=True)]
        procs["kids"] = kids
        with contextlib.suppress(psutil.Error):
            return sum("multiprocessing" in " ".join(k.cmdline()) and "resource_tracker" not in " ".join(k.cmdline())
                       for k in kids) >= 2
        return False

    def then():
        deadline = time.monotonic() + 10.0
        alive = procs["kids"]
        while alive and time.monotonic() < deadline:
            alive = [k for k in alive if k.is_running() and k.status() != psutil.STATUS_ZOMBIE]
            time.sleep(0.1)
        for k in alive:
            k.kill()
        assert not alive, [" ".join(k.cmdline())[-80:] for k in alive]

    argv = ["build", scans, "--out", tmp / "model", "--components", "2", "--no-progress", "--workers", "2",
            "--template-vertices", "800"]
    says = (r"interrupted; .*run the same command again",) if sig == signal.SIGINT else ()
    return Expect(argv, 130 if sig == signal.SIGINT else -sig, says, then=then, interrupt=(sig, workers_running),
                  group=group)


@case()
def build_workers_exit_when_the_command_is_killed(tmp, data):
    return _build_with_workers_interrupted(tmp, data, signal.SIGKILL, group=False)


@case()
def build_ctrl_c_with_workers_stops_them_without_tracebacks(tmp, data):
    return _build_with_workers_interrupted(tmp, data, signal.SIGINT, group=True)


# ----------------------------------------------------------------------------------------- synth
@case()
def synth_sequence_out_under_a_regular_file(tmp, data):
    (tmp / "afile").write_text("x")
    return Expect(["synth", "sequence", "--out", tmp / "afile" / "seq", "--frames", "2", "--res", "64x48"], 2,
                  (r"cannot create the output folder .*afile/seq: .*afile is a file, not a folder",), out=tmp)


@case()
def synth_scans_out_in_a_folder_that_refuses_folders(tmp, data):
    return Expect(["synth", "scans", "--out", "/proc/statbody-scans", "--n", "1", "--vertices", "3000", "--no-progress"],
                  2, (r"cannot create the output folder /proc/statbody-scans: .*/proc",))


# ----------------------------------------------------------------------------------------- the runner
def test_table_size():
    """The table covers every class of issue 14 and the cases that already held."""
    assert len(CASES) >= 40 and len(PASSING) >= 10, (len(CASES), len(PASSING))


@pytest.mark.parametrize("row", CASES)
def test_bad_input(row, data, tmp_path, monkeypatch):
    expect = row(tmp_path, data)
    before = listing(expect.out)
    if expect.fault is not None:
        expect.fault.install(monkeypatch)
    if expect.interrupt is not None:
        code, out, err = run_interrupted(expect.argv, *expect.interrupt, group=expect.group)
    else:
        code, out, err = run_cli(expect.argv)
    text = out + err
    assert "Traceback" not in err, err
    if expect.code is not None:
        assert code == expect.code, (code, text)
    else:
        assert code in (0, 1), (code, text)
    for pattern in expect.says:
        assert re.search(pattern, text), (pattern, text)
    if expect.out is not None:
        after = listing(expect.out)
        allowed = lambda rel: any(fnmatch.fnmatch(rel, g) or fnmatch.fnmatch(rel.split("/")[0], g) for g in expect.replaced)  # noqa: E731
        lost = [r for r in before if r not in after and not allowed(r)]
        changed = [r for r in before if r in after and after[r] != before[r] and before[r] != "dir" and not allowed(r)]
        new = [r for r in after if r not in before and not allowed(r)]
        assert not lost and not changed and not new, (lost, changed, new)
    assert not leftovers(expect.out), leftovers(expect.out)
    if expect.then is not None:
        expect.then()
