"""``statbody fit``: scans without landmarks fitted with a body asset, in parallel, with outputs and a cache.

API::

    from statbody.jobs import make_mapper
    run = fit_scans("scans/", "out/", "default", FitConfig(), mapper=make_mapper(2))
    run.results          # {scan id: scanfit.FitResult} (quality "ok" or "flagged")
    run.errors           # {scan id: reason} for scans that could not be fitted at all
    run.exit_code        # 0 every scan fitted well, 1 some flagged or failed
    run.summary          # FitSummary: counts, CPU time, mean scan-to-registration distance
    run.to_json()        # the content of OUT_DIR/metrics.json

Output folder (scan frame and units, like ``register``)::

    OUT_DIR/registrations/<id>.ply       the registration in the asset's topology
    OUT_DIR/landmarks/<id>.csv, <id>.pp  the asset's landmarks read from it (name,x,y,z / MeshLab PickedPoints)
    OUT_DIR/measurements.csv             id, <name>_mm for every formats.measure measurement, volume_l, quality
    OUT_DIR/metrics.json                 per scan: b (sigma), pose, frame, heading, QA, quality and problems
    OUT_DIR/run.json, cache/<id>.npz     the run's identity and state, finished scans: a rerun resumes

Every file is written atomically; the folder rules are ``shapemodel.runfolder``'s (a finished run with other
scans, asset or options is refused unless ``overwrite``, an unfinished one is taken over). The job
function :func:`fit_job` is a picklable top-level function; this module never imports ``statbody``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from formats.asset import BodyAsset
from formats.atomic import write_bytes, write_json
from formats.jobs import Mapper, serial_map
from formats.measure import DEFINITIONS, measurements_mm

from .batch import find_scans
from .io import MESH_SUFFIXES, ScanError, ScanFrame, write_ply
from .landmarks import LandmarkError, csv_text, find_landmark_file, pp_text
from .runfolder import cache_key, check_run_folder, file_digest, read_cache, write_cache
from .scanfit import FitConfig, FitResult, _Model, fit_scan

CACHE_VERSION = 1
_MODELS: dict[tuple, _Model] = {}  # per worker process: the prepared asset, reused across its jobs


def scan_files(scans: str | Path | dict) -> dict[str, Path]:
    """{id: path}: a scan file, a folder of scans (``batch.find_scans``), or such a dict already."""
    if isinstance(scans, dict):
        return {str(k): Path(v) for k, v in scans.items()}
    path = Path(scans)
    if path.is_file():
        if path.suffix.lower() not in MESH_SUFFIXES:
            raise ScanError(f"{path}: unsupported mesh type {path.suffix!r}; expected {', '.join(MESH_SUFFIXES)}")
        return {path.stem: path}
    return find_scans(path)


@dataclass(frozen=True)
class FitJob:
    """Everything one worker needs to fit one scan."""

    asset: BodyAsset
    scan_id: str
    scan_path: str
    config: FitConfig
    landmark_path: str | None = None


def asset_digest(asset: BodyAsset) -> str:
    """The asset's content checksum (computed when its metadata lacks one)."""
    from formats.asset import asset_arrays, content_checksum

    return asset.metadata.get("checksum") or content_checksum(asset_arrays(asset), asset.metadata)


def fit_job(job: FitJob) -> FitResult:
    """Worker entry point (picklable): :func:`scanfit.fit_scan` with the worker's prepared asset."""
    key = (asset_digest(job.asset), job.config.model_samples, job.config.heading_model_samples)
    model = _MODELS.get(key)
    if model is None:
        model = _MODELS[key] = _Model(job.asset, job.config)
    return fit_scan(job.asset, job.scan_path, job.config, job.landmark_path, model, job.scan_id)


# ------------------------------------------------------------------ cache
def _save(path: Path, r: FitResult, key: str) -> None:
    meta = {"scan_id": r.scan_id, "scan_path": r.scan_path, "units": r.frame.units, "up": r.frame.up,
            "detected": r.frame.detected, "scale": r.scale, "heading_deg": r.heading_deg, "qa": r.qa,
            "quality": r.quality, "problems": r.problems, "measurements": r.measurements,
            "landmark_path": r.landmark_path}
    write_cache(path, key, meta, vertices_canonical=r.vertices_canonical,
                model_vertices_canonical=r.model_vertices_canonical, landmarks_canonical=r.landmarks_canonical,
                shape=r.shape, pose=r.pose, rotation=r.rotation, translation=r.translation)


def _load(path: Path, key: str) -> FitResult | None:
    """The cached result at ``path`` if it was made with ``key``; None otherwise (missing, stale, corrupt)."""
    entry = read_cache(path, key)
    if entry is None:
        return None
    m, z = entry
    try:
        frame = ScanFrame(m["units"], m["up"], m["detected"])
        v, lm = z["vertices_canonical"].astype(np.float64), z["landmarks_canonical"].astype(np.float64)
        return FitResult(
            scan_id=m["scan_id"], scan_path=m["scan_path"], vertices=frame.from_canonical(v), vertices_canonical=v,
            model_vertices_canonical=z["model_vertices_canonical"].astype(np.float64),
            landmarks=frame.from_canonical(lm), landmarks_canonical=lm, frame=frame,
            shape=z["shape"].astype(np.float64), pose=z["pose"].astype(np.float64),
            rotation=z["rotation"].astype(np.float64), scale=float(m["scale"]),
            translation=z["translation"].astype(np.float64), heading_deg=float(m["heading_deg"]), qa=m["qa"],
            quality=m["quality"], problems=list(m["problems"]), measurements=m["measurements"],
            landmark_path=m["landmark_path"])
    except (KeyError, ValueError, TypeError):
        return None


# ------------------------------------------------------------------ the run
@dataclass
class FitSummary:
    """Counts and aggregates of a fit run (``metrics.json``'s ``summary``): scans seen, fitted, fitted well
    (``ok``), {id: problems} flagged, {id: reason} errors, median CPU s per scan, wall time, exit code, mean
    scan-to-registration distance (mm; None without a fitted scan)."""

    scans: int
    fitted: int
    ok: int
    flagged: dict[str, list[str]]
    errors: dict[str, str]
    median_cpu_time_per_scan_s: float | None
    wall_time_s: float
    exit_code: int
    mean_scan_to_registration_mm: float | None = None

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        if d["mean_scan_to_registration_mm"] is None:
            del d["mean_scan_to_registration_mm"]
        return d


@dataclass(eq=False)
class FitRun:
    """The outcome of :func:`fit_scans` (see module docstring)."""

    results: dict[str, FitResult]
    errors: dict[str, str]
    out_dir: Path
    asset: BodyAsset
    asset_key: str
    config: dict
    summary: FitSummary | None = None
    files: dict[str, Path] = field(default_factory=dict)

    @property
    def flagged(self) -> dict[str, list[str]]:
        """{id: problems} of the fits whose quality is doubtful."""
        return {i: r.problems for i, r in sorted(self.results.items()) if r.quality != "ok"}

    @property
    def exit_code(self) -> int:
        """0 when every scan fitted well, 1 when some were flagged or could not be fitted."""
        return 0 if not self.errors and not self.flagged else 1

    def per_scan(self) -> dict[str, dict]:
        """{id: status ('fitted' / 'error'), quality and problems, output files, b, pose, placement, frame,
        heading, measurements (mm), QA} as ``metrics.json`` holds them."""
        joints = [str(n) for n in self.asset.joint_names]
        out = {}
        for sid in sorted(set(self.results) | set(self.errors)):
            r = self.results.get(sid)
            if r is None:
                out[sid] = {"status": "error", "reason": self.errors[sid]}
                continue
            out[sid] = {
                "status": "fitted", "quality": r.quality, "problems": r.problems,
                "registration": f"registrations/{sid}.ply", "landmarks": [f"landmarks/{sid}.csv", f"landmarks/{sid}.pp"],
                "shape_sigma": [round(float(x), 4) for x in r.shape],
                "pose_axis_angle_rad": {n: [round(float(x), 5) for x in p] for n, p in zip(joints, r.pose) if np.any(p)},
                "placement": {"rotation": np.round(r.rotation, 6).tolist(), "scale": round(r.scale, 5),
                              "translation_m": [round(float(x), 5) for x in r.translation],
                              "note": "canonical frame (metres, +Z up): x = scale * rotation @ lbs(shape, pose) + translation"},
                "units": r.frame.units, "up": r.frame.up, "frame": r.frame.to_dict(), "heading_deg": round(r.heading_deg, 2),
                "measurements": {k: (round(v, 2) if np.isfinite(v) else None) for k, v in measurements_mm(r.measurements).items()},
                "landmark_file_used": r.landmark_path, "qa": r.qa,
            }
        return out

    def to_json(self) -> dict:
        """The content of ``metrics.json``: asset, options, measurement definitions, summary, per scan."""
        a = self.asset
        return {
            "asset": {"name": a.metadata.get("name"), "asset_version": a.asset_version, "checksum": self.asset_key,
                      "vertices": a.n_vertices, "components": a.n_components},
            "config": self.config, "measurement_definitions": {n: d for n, (_, d) in DEFINITIONS.items()},
            "summary": self.summary.to_json(), "scans": self.per_scan(),
        }


def fit_scans(scans: str | Path | dict, out_dir: str | Path, asset: BodyAsset | str | Path = "default",
              config: FitConfig = FitConfig(), mapper: Mapper = serial_map, overwrite: bool = False,
              progress: bool = True, log: Callable[[str], None] | None = None) -> FitRun:
    """Fit every scan (a file, a folder, or {id: path}) and write the outputs to ``out_dir`` (module docstring).

    Unusable scans are named in ``errors`` while the rest is fitted; no scan at all raises ScanError, an
    OUT_DIR holding another run raises OutputError (both before anything is written).
    """
    import formats

    say = log or (lambda msg: None)
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    scans = scan_files(scans)
    if not scans:
        raise ScanError("no scans to fit")
    if not isinstance(asset, BodyAsset):
        asset = formats.load_asset(asset)
    asset_key = asset_digest(asset)
    landmark_files: dict[str, Path] = {}
    if config.use_landmarks:
        for sid, path in scans.items():
            try:
                landmark_files[sid] = find_landmark_file(path)
            except LandmarkError:
                pass
    errors: dict[str, str] = {}
    digests = {}
    for sid, p in scans.items():
        try:
            digests[sid] = file_digest(p)
        except OSError as exc:
            errors[sid] = f"scan {p} cannot be read: {exc.strerror or exc}" if p.exists() else f"scan {p} does not exist"
    scans = {sid: p for sid, p in scans.items() if sid in digests}
    lm_digests = {sid: file_digest(p) for sid, p in landmark_files.items()}
    config_dict = config.to_dict()
    run_key = cache_key(CACHE_VERSION, asset_key, config_dict, digests, lm_digests)
    replaced = check_run_folder(out_dir, run_key, overwrite, "fit", "other scans, asset or options")
    if replaced:
        say(replaced)
    run_info = {"run_key": run_key, "state": "running", "asset": asset_key, "config": config_dict,
                "scans": {s: str(p) for s, p in scans.items()}}
    write_json(out_dir / "run.json", run_info, overwrite=True)
    cache = out_dir / "cache"
    cache.mkdir(exist_ok=True)

    results: dict[str, FitResult] = {}
    jobs, keys = [], {}
    for sid, path in scans.items():
        keys[sid] = cache_key(CACHE_VERSION, asset_key, config_dict, digests[sid], lm_digests.get(sid))
        cached = _load(cache / f"{sid}.npz", keys[sid])
        if cached is not None:
            results[sid] = cached
        else:
            lm = landmark_files.get(sid)
            jobs.append(FitJob(asset, sid, str(path), config, str(lm) if lm else None))
    if results:
        say(f"{len(results)} scan(s) already fitted in {cache}, {len(jobs)} to go")

    from tqdm import tqdm

    with tqdm(total=len(jobs), desc="fitting", unit="scan", disable=not progress or not jobs) as bar:
        for i, outcome in mapper(fit_job, jobs):
            sid = jobs[i].scan_id
            if isinstance(outcome, BaseException):
                errors[sid] = str(outcome) if isinstance(outcome, ValueError) else f"{outcome.__class__.__name__}: {outcome}"
            else:
                results[sid] = outcome
                _save(cache / f"{sid}.npz", outcome, keys[sid])
            bar.update(1)

    run = FitRun(results, errors, out_dir, asset, asset_key, config_dict)
    run.files = _write_outputs(run, asset)
    run.summary = _summary(run, time.perf_counter() - t_start)
    run.files["metrics"] = write_json(out_dir / "metrics.json", run.to_json(), overwrite=True)
    write_json(out_dir / "run.json", {**run_info, "state": "finished"}, overwrite=True)
    return run


def _write_outputs(run: FitRun, asset: BodyAsset) -> dict[str, Path]:
    out = run.out_dir
    names = [str(n) for n in asset.landmark_names]
    for sub in ("registrations", "landmarks"):
        (out / sub).mkdir(exist_ok=True)
    for sid, r in sorted(run.results.items()):
        write_ply(out / "registrations" / f"{sid}.ply", r.vertices, asset.faces, overwrite=True)
        write_bytes(out / "landmarks" / f"{sid}.csv", csv_text(names, r.landmarks).encode(), overwrite=True)
        write_bytes(out / "landmarks" / f"{sid}.pp", pp_text(names, r.landmarks, Path(r.scan_path).name).encode(),
                    overwrite=True)
    for stale in [*(out / "registrations").glob("*.ply"), *(out / "landmarks").glob("*.*")]:
        if stale.stem not in run.results:  # from an earlier run replaced with overwrite
            stale.unlink()
    return {"measurements": write_bytes(out / "measurements.csv", measurements_csv(run.results).encode(), overwrite=True)}


def measurements_csv(results: dict[str, FitResult]) -> str:
    """One row per fitted scan: ``id``, ``<name>_mm`` per measurement (``formats.measure``), ``volume_l``,
    ``quality`` (``ok`` / ``flagged``; why is in metrics.json). Lengths to 0.1 mm, empty where undefined."""
    columns = list(measurements_mm(dict.fromkeys(DEFINITIONS, 0.0)))
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["id", *columns, "quality"])
    for sid, r in sorted(results.items()):
        row = measurements_mm({n: r.measurements.get(n, float("nan")) for n in DEFINITIONS})
        w.writerow([sid, *(f"{row[c]:.1f}" if np.isfinite(row[c]) else "" for c in columns), r.quality])
    return buf.getvalue()


def _summary(run: FitRun, seconds: float) -> FitSummary:
    fitted = list(run.results.values())
    return FitSummary(
        scans=len(set(run.results) | set(run.errors)), fitted=len(fitted), ok=sum(r.quality == "ok" for r in fitted),
        flagged=run.flagged, errors=dict(run.errors),
        median_cpu_time_per_scan_s=round(float(np.median([r.qa["cpu_time_s"] for r in fitted])), 3) if fitted else None,
        wall_time_s=round(seconds, 2), exit_code=run.exit_code,
        mean_scan_to_registration_mm=round(float(np.mean([r.qa["registration"]["scan_to_registration_mm"]["mean"]
                                                          for r in fitted])), 4) if fitted else None,
    )
