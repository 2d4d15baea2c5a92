"""Registering a folder of scans: template, parallel per-scan jobs, per-scan cache, outputs and QA report.

API::

    from statbody.jobs import make_mapper          # the application picks the executor
    run = register_dir("scans/", "out/", RegistrationConfig(), mapper=make_mapper(2))
    run.template                 # shapemodel.template.Template (canonical frame, landmarks as face + barycentrics)
    run.results                  # {scan id: ScanResult} for every scan that registered (QA passed or not)
    run.used_ids()               # ids to build a model from (registered, QA passed unless kept on purpose)
    run.stack()                  # (N, k, 3) canonical vertices (metres, +Z up) of those scans
    run.errors, run.excluded     # {scan id: reason} for scans that could not be registered / were left out
    run.metrics                  # the content of OUT_DIR/metrics.json

``mapper(fn, items)`` yields ``(index, result_or_exception)`` as jobs finish (``statbody.jobs``); this
module never imports ``statbody``. The job function :func:`register_job` is a picklable top-level function.

Output folder::

    OUT_DIR/template.ply, template_landmarks.json    the template in the reference scan's frame and units
    OUT_DIR/registrations/<id>.ply                   template topology, each in its scan's frame and units
    OUT_DIR/metrics.json                             configuration, template, per-scan QA, failures
    OUT_DIR/run.json                                 what identifies the run (for resuming)
    OUT_DIR/cache/<id>.npz, template.npz             finished work; an interrupted run resumes from it

Every file is written atomically. An existing OUT_DIR from a run with other inputs or options is refused
unless ``overwrite=True``.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from formats.atomic import OutputError, atomic_path, write_json

from .groupwise import ShapePrior, build_prior
from .io import MESH_SUFFIXES, ScanError, ScanFrame, write_ply
from .landmarks import LandmarkError, find_landmark_file, landmark_array, read_landmarks
from .registration import RegistrationConfig, ScanResult, register_scan
from .template import Template, choose_reference, prepare_template, template_from_mesh, write_template

Mapper = Callable[[Callable, Sequence], Iterator[tuple[int, object]]]
CACHE_VERSION = 2


def serial_mapper(fn: Callable, items: Sequence) -> Iterator[tuple[int, object]]:
    """The default mapper: jobs one after the other in this process, exceptions returned per job."""
    for i, item in enumerate(items):
        try:
            yield i, fn(item)
        except Exception as exc:
            yield i, exc


# ------------------------------------------------------------------ scans
def find_scans(scans_dir: str | Path) -> dict[str, Path]:
    """{id: path} of the mesh files in ``scans_dir`` (or in its ``scans/`` folder when it has none)."""
    scans_dir = Path(scans_dir)
    if not scans_dir.is_dir():
        raise ScanError(f"scan folder {scans_dir} does not exist")

    def meshes(d: Path) -> list[Path]:
        return sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES and not p.name.startswith("."))

    found = meshes(scans_dir)
    if not found and (scans_dir / "scans").is_dir():
        found = meshes(scans_dir / "scans")
    if not found:
        raise ScanError(f"no scans ({', '.join(MESH_SUFFIXES)}) in {scans_dir}")
    scans: dict[str, Path] = {}
    for p in found:
        if p.stem in scans:
            raise ScanError(f"two scans share the id {p.stem!r}: {scans[p.stem].name} and {p.name}; rename one")
        scans[p.stem] = p
    return scans


def file_digest(path: Path) -> str:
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


def _key(*parts) -> str:
    return hashlib.sha256(json.dumps([_code_version(), *parts], sort_keys=True, default=str).encode()).hexdigest()[:24]


# ------------------------------------------------------------------ jobs
@dataclass(frozen=True)
class RegistrationJob:
    """Everything one worker needs to register one scan."""

    template: Template
    scan_path: str
    landmark_path: str
    config: RegistrationConfig
    prior: ShapePrior | None = None  # passes after the first: start from this prior fitted to the scan


def register_job(job: RegistrationJob) -> ScanResult:
    """Worker entry point (picklable): :func:`shapemodel.registration.register_scan` on one job."""
    return register_scan(job.template, job.scan_path, job.config, job.landmark_path, job.prior)


def _prior_digest(prior: ShapePrior) -> str:
    h = hashlib.sha256(np.ascontiguousarray(prior.mean).tobytes())
    h.update(np.ascontiguousarray(prior.basis).tobytes())
    return h.hexdigest()[:16]


# ------------------------------------------------------------------ cache
def _save_result(path: Path, result: ScanResult, key: str) -> None:
    meta = {"scan_id": result.scan_id, "scan_path": result.scan_path, "landmark_path": result.landmark_path,
            "units": result.frame.units, "up": result.frame.up, "detected": result.frame.detected,
            "qa": result.qa, "passed": result.passed, "problems": result.problems}
    with atomic_path(path, overwrite=True) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, key=np.array(key), meta=np.array(json.dumps(meta)),
                     vertices_canonical=result.vertices_canonical, landmarks_canonical=result.landmarks_canonical,
                     vertex_distance_mm=result.vertex_distance_mm, filled=result.filled)


def _load_result(path: Path, key: str) -> ScanResult | None:
    """The cached result at ``path`` if it was made with ``key``; None otherwise (missing, stale, corrupt)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key:
                return None
            meta = json.loads(str(z["meta"]))
            frame = ScanFrame(meta["units"], meta["up"], meta["detected"])
            v = z["vertices_canonical"].astype(np.float64)
            return ScanResult(
                scan_id=meta["scan_id"], scan_path=meta["scan_path"], landmark_path=meta["landmark_path"],
                vertices=frame.from_canonical(v), vertices_canonical=v, frame=frame,
                landmarks_canonical=z["landmarks_canonical"].astype(np.float64),
                vertex_distance_mm=z["vertex_distance_mm"].astype(np.float64), filled=z["filled"].astype(bool),
                qa=meta["qa"], passed=bool(meta["passed"]), problems=list(meta["problems"]),
            )
    except (OSError, KeyError, ValueError, json.JSONDecodeError):
        return None


def _save_template(path: Path, t: Template, key: str) -> None:
    meta = {"names": list(t.landmark_names), "units": t.source_frame.units, "up": t.source_frame.up,
            "detected": t.source_frame.detected, "source": t.source, "derived": t.derived_landmarks}
    with atomic_path(path, overwrite=True) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, key=np.array(key), meta=np.array(json.dumps(meta)), vertices=t.vertices, faces=t.faces,
                     landmark_faces=t.landmark_faces, landmark_barycentrics=t.landmark_barycentrics)


def _load_template(path: Path, key: str) -> Template | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key:
                return None
            meta = json.loads(str(z["meta"]))
            return Template(z["vertices"].astype(np.float64), z["faces"].astype(np.int64), tuple(meta["names"]),
                            z["landmark_faces"].astype(np.int64), z["landmark_barycentrics"].astype(np.float64),
                            ScanFrame(meta["units"], meta["up"], meta["detected"]), meta["source"],
                            meta["derived"])
    except (OSError, KeyError, ValueError, json.JSONDecodeError):
        return None


# ------------------------------------------------------------------ the run
@dataclass(eq=False)
class RegistrationRun:
    """The outcome of :func:`register_dir` (see module docstring)."""

    template: Template
    results: dict[str, ScanResult]
    errors: dict[str, str]
    excluded: dict[str, str]
    metrics: dict
    out_dir: Path
    warnings: list[str] = field(default_factory=list)

    @property
    def qa_failures(self) -> dict[str, list[str]]:
        """{id: problems} of registered scans that missed a QA limit."""
        return {i: r.problems for i, r in self.results.items() if not r.passed}

    def used_ids(self) -> list[str]:
        """Ids of the registrations written to ``registrations/`` (sorted)."""
        return sorted(i for i in self.results if i not in self.excluded)

    def stack(self, ids: Sequence[str] | None = None) -> np.ndarray:
        """(N, k, 3) canonical vertices (metres, +Z up) of ``ids`` (default :meth:`used_ids`)."""
        ids = self.used_ids() if ids is None else ids
        return np.stack([self.results[i].vertices_canonical for i in ids]) if ids else np.zeros((0, self.template.n_vertices, 3))


def _check_out_dir(out_dir: Path, run_key: str, overwrite: bool) -> None:
    run_file = out_dir / "run.json"
    if not out_dir.exists():
        out_dir.mkdir(parents=True)
        return
    if not out_dir.is_dir():
        raise OutputError(f"{out_dir} exists and is not a folder")
    if not any(out_dir.iterdir()) or overwrite:
        return
    if not run_file.is_file():
        raise OutputError(f"{out_dir} exists, is not empty and is not a statbody registration folder; "
                          "choose another --out or pass --overwrite")
    try:
        previous = json.loads(run_file.read_text()).get("run_key")
    except (OSError, json.JSONDecodeError):
        previous = None
    if previous != run_key:
        raise OutputError(f"{out_dir} holds a registration run with other scans, template or options; "
                          "choose another --out or pass --overwrite to replace it")


def _forget_previous_run(out_dir: Path, run_key: str) -> None:
    """Before replacing a different run (overwrite): drop its report so it never describes our files."""
    try:
        previous = json.loads((out_dir / "run.json").read_text()).get("run_key")
    except (OSError, json.JSONDecodeError):
        previous = None
    if previous != run_key:
        (out_dir / "metrics.json").unlink(missing_ok=True)


def _landmark_sets(scans: dict[str, Path], config: RegistrationConfig, errors: dict[str, str],
                   given: dict[str, Path] | None = None) -> dict[str, Path]:
    """{id: landmark file} for scans whose landmark file (``given`` or beside the scan) exists and is valid;
    problems go to ``errors``."""
    found = {}
    for sid, path in scans.items():
        try:
            lm_path = Path(given[sid]) if given and sid in given else find_landmark_file(path)
            landmark_array(read_landmarks(lm_path), config.scheme, lm_path)
            found[sid] = lm_path
        except (LandmarkError, OSError) as exc:
            errors[sid] = str(exc)
    return found


def register_dir(scans_dir: str | Path, out_dir: str | Path, config: RegistrationConfig = RegistrationConfig(),
                 mapper: Mapper = serial_mapper, reference: str | None = None,
                 template_mesh: str | Path | None = None, template_landmarks: str | Path | None = None,
                 exclude: Sequence[str] = (), qa_strict: bool = False, overwrite: bool = False,
                 progress: bool = True, log: Callable[[str], None] | None = None,
                 landmark_files: dict[str, Path] | None = None) -> RegistrationRun:
    """Register every scan in ``scans_dir`` onto one template and write the outputs to ``out_dir``.

    Args:
        config: registration options (shared by all scans).
        mapper: how jobs run (``statbody.jobs.make_mapper``); default: serially in this process.
        reference: id of the scan to build the template from (default: closest to the Procrustes mean
            of all landmark configurations). Ignored with ``template_mesh``.
        template_mesh, template_landmarks: a user template and its landmark file (used as given).
        exclude: scan ids to leave out (named in the report).
        qa_strict: leave out every scan that misses a QA limit (otherwise it is written and flagged).
        overwrite: replace the outputs of a different earlier run in ``out_dir``.
        progress: show a progress bar over scans (stderr). log: where status lines go (default: none).
        landmark_files: {id: landmark file} used instead of the file beside those scans (``build --landmarks
            auto`` passes the ones ``statbody fit`` made).
    Returns a :class:`RegistrationRun`. Scans with unusable input are reported in ``errors`` while the
    rest registers; no usable scan at all, or an unusable reference/template, raises.
    """
    say = log or (lambda msg: None)
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    scans = find_scans(scans_dir)
    unknown = sorted(set(exclude) - set(scans))
    if unknown:
        raise ValueError(f"--exclude names scan(s) {', '.join(unknown)} not found in {scans_dir}")
    if reference is not None and template_mesh is None and reference not in scans:
        raise ValueError(f"reference scan {reference!r} is not in {scans_dir} (scans: {', '.join(list(scans)[:10])}...)")
    if (template_mesh is None) != (template_landmarks is None):
        raise ValueError("a user template needs both the mesh and its landmark file (--template and --template-landmarks)")

    errors: dict[str, str] = {}
    excluded: dict[str, str] = {sid: "excluded by the user" for sid in exclude}
    given = landmark_files
    landmark_files = _landmark_sets({s: p for s, p in scans.items() if s not in excluded}, config, errors, given)
    if not landmark_files:
        raise LandmarkError(f"no scan in {scans_dir} has a usable landmark file: " + "; ".join(errors.values())[:2000])

    # ---- reference and template
    procrustes = {}
    if template_mesh is not None:
        template_inputs = {"mesh": file_digest(Path(template_mesh)), "landmarks": file_digest(Path(template_landmarks))}
        chosen = {"kind": "user template", "path": str(template_mesh)}
    else:
        if reference is None:
            sets = {s: landmark_array(read_landmarks(p), config.scheme, p) for s, p in landmark_files.items()}
            reference, procrustes = choose_reference(sets)
        elif reference not in landmark_files:
            raise LandmarkError(f"reference scan {reference}: {errors.get(reference, 'excluded')}")
        template_inputs = {"scan": file_digest(scans[reference]), "landmarks": file_digest(landmark_files[reference])}
        chosen = {"kind": "reference scan", "id": reference,
                  "chosen_by": "user" if procrustes == {} else "closest to the Procrustes mean landmark configuration",
                  "procrustes_distance": {k: round(v, 5) for k, v in procrustes.items()}}
    digests = {s: file_digest(p) for s, p in scans.items()}
    template_key = _key(CACHE_VERSION, template_inputs, config.template_vertices, config.units, config.up,
                        config.min_component_fraction, config.scheme.to_dict())
    config_dict = config.to_dict()
    run_key = _key(CACHE_VERSION, template_key, config_dict, qa_strict,
                   digests)
    _check_out_dir(out_dir, run_key, overwrite)
    _forget_previous_run(out_dir, run_key)
    write_json(out_dir / "run.json", {"run_key": run_key, "scans_dir": str(scans_dir), "config": config_dict,
                                      "template": chosen}, overwrite=True)
    cache = out_dir / "cache"
    cache.mkdir(exist_ok=True)
    (out_dir / "registrations").mkdir(exist_ok=True)

    template = _load_template(cache / "template.npz", template_key)
    if template is None:
        say(f"preparing the template from {'the user mesh ' + str(template_mesh) if template_mesh else 'scan ' + reference}")
        if template_mesh is not None:
            template = template_from_mesh(template_mesh, template_landmarks, config.scheme, config.units, config.up,
                                          config.landmark_tolerance_mm)
        else:
            template = prepare_template(scans[reference], config.scheme, config.template_vertices, config.units,
                                        config.up, landmark_files[reference], config.min_component_fraction,
                                        config.landmark_tolerance_mm)
        _save_template(cache / "template.npz", template, template_key)
    write_template(template, out_dir, overwrite=True)

    # ---- per-scan jobs, pass by pass (cached ones are reused)
    results: dict[str, ScanResult] = {}
    prior, prior_info, cpu_before = None, None, {}
    for pass_no in range(1, max(config.passes, 1) + 1):
        if pass_no > 1:
            basis_ids = sorted(i for i, r in results.items() if r.passed)
            if len(basis_ids) < 2:
                say(f"pass {pass_no} skipped: a shape prior needs at least 2 registrations that passed QA, "
                    f"got {len(basis_ids)}")
                break
            prior = build_prior(np.stack([results[i].vertices_canonical for i in basis_ids]), template.vertices,
                                config.prior_components)
            prior_info = {"pass": pass_no, "scans": len(basis_ids), "components": prior.n_components}
            say(f"pass {pass_no}: shape prior from {len(basis_ids)} registrations, {prior.n_components} components")
            cpu_before = {i: r.qa.get("cpu_time_all_passes_s", r.qa["cpu_time_s"]) for i, r in results.items()}
        results = _register_pass(template, scans, landmark_files, digests, config, config_dict, cache, mapper,
                                 errors, prior, pass_no, progress, say)
        for sid, r in results.items():
            r.qa["pass"] = pass_no
            r.qa["cpu_time_all_passes_s"] = round(r.qa["cpu_time_s"] + cpu_before.get(sid, 0.0), 4)

    # ---- outputs
    for sid, r in sorted(results.items()):
        if not r.passed and qa_strict:
            excluded[sid] = "failed QA (--qa-strict): " + "; ".join(r.problems)
            continue
        path = out_dir / "registrations" / f"{sid}.ply"
        write_ply(path, r.vertices, template.faces, overwrite=True)
    written = {i for i in results if i not in excluded}
    for stale in (out_dir / "registrations").glob("*.ply"):  # from an earlier run replaced with overwrite
        if stale.stem not in written:
            stale.unlink()
    warnings = _unit_warnings(results)
    run = RegistrationRun(template, results, errors, excluded, {}, out_dir, warnings)
    run.metrics = _metrics(run, scans_dir, config_dict, chosen, qa_strict, time.perf_counter() - t_start)
    run.metrics["summary"]["shape_prior"] = prior_info
    write_json(out_dir / "metrics.json", run.metrics, overwrite=True)
    return run


def _register_pass(template: Template, scans: dict[str, Path], landmark_files: dict[str, Path], digests: dict[str, str],
                   config: RegistrationConfig, config_dict: dict, cache: Path, mapper: Mapper, errors: dict[str, str],
                   prior: ShapePrior | None, pass_no: int, progress: bool, say: Callable[[str], None]
                   ) -> dict[str, ScanResult]:
    """One registration pass over the scans (from ``prior`` when given); finished scans from the cache."""
    results: dict[str, ScanResult] = {}
    jobs: list[RegistrationJob] = []
    job_keys: dict[str, str] = {}
    prior_key = _prior_digest(prior) if prior is not None else None
    suffix = "" if pass_no == 1 else f".pass{pass_no}"
    for sid, lm_path in landmark_files.items():
        if sid in errors:  # unusable in an earlier pass: unusable now
            continue
        key = _key(CACHE_VERSION, template.digest, config_dict, digests[sid], file_digest(lm_path), prior_key)
        job_keys[sid] = key
        cached = _load_result(cache / f"{sid}{suffix}.npz", key)
        if cached is not None:
            results[sid] = cached
        else:
            jobs.append(RegistrationJob(template, str(scans[sid]), str(lm_path), config, prior))
    if results:
        say(f"{len(results)} scan(s) already registered (pass {pass_no}) in {cache}, {len(jobs)} to go")

    from tqdm import tqdm

    desc = "registering" if config.passes <= 1 else f"registering, pass {pass_no}/{config.passes}"
    with tqdm(total=len(jobs), desc=desc, unit="scan", disable=not progress or not jobs) as bar:
        for i, outcome in mapper(register_job, jobs):
            sid = Path(jobs[i].scan_path).stem
            if isinstance(outcome, BaseException):
                errors[sid] = f"{outcome.__class__.__name__}: {outcome}" if not isinstance(outcome, ValueError) else str(outcome)
            else:
                results[sid] = outcome
                _save_result(cache / f"{sid}{suffix}.npz", outcome, job_keys[sid])
            bar.update(1)
    return results


def _unit_warnings(results: dict[str, ScanResult]) -> list[str]:
    by_frame: dict[str, list[str]] = {}
    for sid, r in sorted(results.items()):
        by_frame.setdefault(f"{r.frame.units}, {r.frame.up}-up", []).append(sid)
    if len(by_frame) <= 1:
        return []
    parts = [f"{k}: {len(v)} ({', '.join(v[:6])}{'...' if len(v) > 6 else ''})" for k, v in by_frame.items()]
    return ["the scans are in mixed units/axes (each was converted and written back in its own): " + "; ".join(parts)]


def _metrics(run: RegistrationRun, scans_dir, config_dict: dict, chosen: dict, qa_strict: bool, seconds: float) -> dict:
    per_scan = {}
    for sid in sorted(set(run.results) | set(run.errors) | set(run.excluded)):
        r = run.results.get(sid)
        if r is None:
            per_scan[sid] = {"status": "excluded" if sid in run.excluded else "error",
                             "reason": run.excluded.get(sid) or run.errors.get(sid)}
            continue
        status = "ok" if r.passed else "failed_qa"
        if sid in run.excluded:
            status = "excluded"
        per_scan[sid] = {"status": status, "problems": r.problems, "registration": f"registrations/{sid}.ply"
                         if sid not in run.excluded else None, "qa": r.qa}
    ok = [r for r in run.results.values() if r.passed]
    times = [r.qa["time_s"] for r in run.results.values()]
    summary = {
        "scans": len(per_scan), "registered": len(run.results), "passed_qa": len(ok),
        "failed_qa": {i: p for i, p in run.qa_failures.items()}, "errors": dict(run.errors),
        "excluded": dict(run.excluded), "written": len(run.used_ids()),
        "median_time_per_scan_s": round(float(np.median(times)), 3) if times else None,
        "wall_time_s": round(seconds, 2),
    }
    if run.results:
        for key in ("registration_to_scan_mm", "scan_to_registration_mm"):
            summary[f"mean_{key}"] = round(float(np.mean([r.qa[key]["mean"] for r in run.results.values()])), 4)
        summary["flipped_triangles_total"] = int(sum(r.qa["flipped_triangles"] for r in run.results.values()))
    return {
        "scans_dir": str(scans_dir), "qa_strict": qa_strict, "config": config_dict,
        "template": {**run.template.info(), "chosen": chosen}, "summary": summary, "warnings": run.warnings,
        "scans": per_scan,
    }
