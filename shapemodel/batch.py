"""Registering a folder of scans: template, parallel per-scan jobs, per-scan cache, outputs and QA report.

API::

    from statbody.jobs import make_mapper          # the application picks the executor
    run = register_dir("scans/", "out/", RegistrationConfig(), mapper=make_mapper(2))
    run.template                 # shapemodel.template.Template (canonical frame, landmarks as face + barycentrics)
    run.results                  # {scan id: ScanResult} for every scan that registered (QA passed or not)
    run.used_ids()               # ids to build a model from (registered, QA passed unless kept on purpose)
    run.stack()                  # (N, k, 3) canonical vertices (metres, +Z up) of those scans
    run.errors, run.excluded     # {scan id: reason} for scans that could not be registered / were left out
    run.summary                  # RegistrationSummary: counts, times, mean QA distances
    run.to_json()                # the content of OUT_DIR/metrics.json

``mapper(fn, items)`` yields ``(index, result_or_exception)`` as jobs finish (``formats.jobs``); this
module never imports ``statbody``. The job function :func:`register_job` is a picklable top-level function.

Output folder::

    OUT_DIR/template.ply, template_landmarks.json    the template in the reference scan's frame and units
    OUT_DIR/registrations/<id>.ply                   template topology, each in its scan's frame and units
    OUT_DIR/metrics.json                             configuration, template, per-scan QA, failures
    OUT_DIR/run.json                                 what identifies the run (for resuming), and whether it finished
    OUT_DIR/cache/<id>.npz, template.npz             finished work; an interrupted run resumes from it

Every file is written atomically. An existing OUT_DIR holding the finished outputs of a run with other inputs
or options is refused unless ``overwrite=True``; a run that failed or was interrupted (its ``run.json`` says
``running``) is replaced by the next one, whatever its options (its cache entries are keyed by content,
so nothing it finished is lost). Files statbody did not write are never touched.

The template's reference scan, when not given, is the scan closest to the Procrustes mean landmark
configuration whose mesh makes a template: the scans are tried in order of Procrustes distance, a scan that
cannot be loaded, cleaned or closed is recorded (``metrics.json``: ``template.chosen.rejected``, and a
warning) and the next one is tried, so one broken scan never stops the set.
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from formats.atomic import write_json
from formats.jobs import Mapper, serial_map

from .groupwise import ShapePrior, build_prior
from .io import MESH_SUFFIXES, ScanError, ScanFrame, write_ply
from .landmarks import LandmarkError, landmark_array, read_landmarks, resolve_landmark_file
from .registration import RegistrationConfig, ScanResult, register_scan
from .runfolder import cache_key, check_run_folder, file_digest, read_cache, write_cache
from .template import Template, choose_reference, prepare_template, template_from_mesh, write_template

CACHE_VERSION = 2


# ------------------------------------------------------------------ scans
def find_scans(scans_dir: str | Path) -> dict[str, Path]:
    """{id: path} of the mesh files in ``scans_dir`` (or in its ``scans/`` folder when it has none)."""
    scans_dir = Path(scans_dir)
    if scans_dir.is_file():
        raise ScanError(f"scan folder {scans_dir} is a file, expected a folder (of scans, or with scans/ and landmarks/)")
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
    write_cache(path, key, meta, vertices_canonical=result.vertices_canonical,
                 landmarks_canonical=result.landmarks_canonical, vertex_distance_mm=result.vertex_distance_mm,
                 filled=result.filled)


def _load_result(path: Path, key: str) -> ScanResult | None:
    """The cached result at ``path`` if it was made with ``key``; None otherwise."""
    entry = read_cache(path, key)
    if entry is None:
        return None
    meta, z = entry
    try:
        frame = ScanFrame(meta["units"], meta["up"], meta["detected"])
        v = z["vertices_canonical"].astype(np.float64)
        return ScanResult(
            scan_id=meta["scan_id"], scan_path=meta["scan_path"], landmark_path=meta["landmark_path"],
            vertices=frame.from_canonical(v), vertices_canonical=v, frame=frame,
            landmarks_canonical=z["landmarks_canonical"].astype(np.float64),
            vertex_distance_mm=z["vertex_distance_mm"].astype(np.float64), filled=z["filled"].astype(bool),
            qa=meta["qa"], passed=bool(meta["passed"]), problems=list(meta["problems"]),
        )
    except (KeyError, ValueError, TypeError):
        return None


def _save_template(path: Path, t: Template, key: str) -> None:
    meta = {"names": list(t.landmark_names), "units": t.source_frame.units, "up": t.source_frame.up,
            "detected": t.source_frame.detected, "source": t.source, "derived": t.derived_landmarks}
    write_cache(path, key, meta, vertices=t.vertices, faces=t.faces, landmark_faces=t.landmark_faces,
                 landmark_barycentrics=t.landmark_barycentrics)


def _load_template(path: Path, key: str) -> Template | None:
    entry = read_cache(path, key)
    if entry is None:
        return None
    meta, z = entry
    try:
        return Template(z["vertices"].astype(np.float64), z["faces"].astype(np.int64), tuple(meta["names"]),
                        z["landmark_faces"].astype(np.int64), z["landmark_barycentrics"].astype(np.float64),
                        ScanFrame(meta["units"], meta["up"], meta["detected"]), meta["source"], meta["derived"])
    except (KeyError, ValueError, TypeError):
        return None


# ------------------------------------------------------------------ the run
@dataclass(frozen=True)
class TemplateChoice:
    """Which template the scans are registered onto: built from the scan ``reference`` (an id; None = the
    scan closest to the Procrustes mean landmark configuration), or a user template ``mesh`` with its
    ``landmarks`` file (both, and then no reference). Checked here, once, for every caller."""

    reference: str | None = None
    mesh: str | Path | None = None
    landmarks: str | Path | None = None

    def __post_init__(self):
        if self.mesh is not None and self.reference is not None:
            raise ValueError("give either a reference scan (--reference) or a user template (--template), not both")
        if (self.mesh is None) != (self.landmarks is None):
            raise ValueError("a user template needs both the mesh and its landmark file (--template and --template-landmarks)")


@dataclass
class RegistrationSummary:
    """The counts and aggregates of a registration run (``metrics.json``'s ``summary``).

    scans: scans seen; registered; passed_qa; written (to ``registrations/``); failed_qa / errors / excluded:
    {id: problems or reason}; median_time_per_scan_s; wall_time_s; mean_registration_to_scan_mm,
    mean_scan_to_registration_mm and flipped_triangles_total over the registered scans (None without any);
    shape_prior: the group-wise prior of the last pass (None with one pass).
    """

    scans: int
    registered: int
    passed_qa: int
    failed_qa: dict[str, list[str]]
    errors: dict[str, str]
    excluded: dict[str, str]
    written: int
    median_time_per_scan_s: float | None
    wall_time_s: float
    mean_registration_to_scan_mm: float | None = None
    mean_scan_to_registration_mm: float | None = None
    flipped_triangles_total: int | None = None
    shape_prior: dict | None = None

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        for key in ("mean_registration_to_scan_mm", "mean_scan_to_registration_mm", "flipped_triangles_total"):
            if d[key] is None:  # no scan registered: the aggregates are absent
                del d[key]
        return d


@dataclass(eq=False)
class RegistrationRun:
    """The outcome of :func:`register_dir` (see module docstring)."""

    template: Template
    results: dict[str, ScanResult]
    errors: dict[str, str]
    excluded: dict[str, str]
    out_dir: Path
    scans_dir: str
    config: dict
    chosen: dict
    qa_strict: bool
    summary: RegistrationSummary | None = None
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

    def per_scan(self) -> dict[str, dict]:
        """{id: status ('ok', 'failed_qa', 'excluded', 'error'), problems or reason, registration file, QA}."""
        out = {}
        for sid in sorted(set(self.results) | set(self.errors) | set(self.excluded)):
            r = self.results.get(sid)
            if r is None:
                out[sid] = {"status": "excluded" if sid in self.excluded else "error",
                            "reason": self.excluded.get(sid) or self.errors.get(sid)}
                continue
            status = "excluded" if sid in self.excluded else "ok" if r.passed else "failed_qa"
            out[sid] = {"status": status, "problems": r.problems,
                        "registration": f"registrations/{sid}.ply" if sid not in self.excluded else None, "qa": r.qa}
        return out

    def to_json(self) -> dict:
        """The content of ``metrics.json``: configuration, template, summary, warnings, per-scan QA."""
        return {
            "scans_dir": self.scans_dir, "qa_strict": self.qa_strict, "config": self.config,
            "template": {**self.template.info(), "chosen": self.chosen}, "summary": self.summary.to_json(),
            "warnings": self.warnings, "scans": self.per_scan(),
        }


def _landmark_sets(scans: dict[str, Path], config: RegistrationConfig, errors: dict[str, str],
                   say: Callable[[str], None], given: dict[str, Path] | None = None) -> dict[str, Path]:
    """{id: landmark file} for scans whose landmark file (``given``, else the one beside the scan) exists and is
    valid; problems go to ``errors``. Scans with several agreeing landmark files (e.g. ``.pp`` and ``.csv``)
    are summed up in one ``say`` line."""
    found, agreeing = {}, {}
    for sid, path in scans.items():
        try:
            lm_path, others = (Path(given[sid]), []) if given and sid in given else resolve_landmark_file(path)
            landmark_array(read_landmarks(lm_path), config.scheme, lm_path)
            found[sid] = lm_path
            if others:
                agreeing[sid] = (lm_path, others)
        except (LandmarkError, OSError) as exc:
            errors[sid] = str(exc)
    if agreeing:
        kinds = sorted({f"{u.suffix} over {', '.join(o.suffix for o in others)}" for u, others in agreeing.values()})
        say(f"{len(agreeing)} scan(s) have several landmark files that agree; used: {'; '.join(kinds)} "
            f"(e.g. {next(iter(agreeing.values()))[0]})")
    return found


def register_dir(scans_dir: str | Path, out_dir: str | Path, config: RegistrationConfig = RegistrationConfig(),
                 mapper: Mapper = serial_map, *, template_choice: TemplateChoice = TemplateChoice(),
                 exclude: Sequence[str] = (), qa_strict: bool = False, overwrite: bool = False,
                 progress: bool = True, log: Callable[[str], None] | None = None,
                 landmark_files: dict[str, Path] | None = None) -> RegistrationRun:
    """Register every scan in ``scans_dir`` onto one template and write the outputs to ``out_dir``.

    Args:
        config: registration options (shared by all scans).
        mapper: how jobs run (``statbody.jobs.make_mapper``); default: serially in this process.
        template_choice: the reference scan or the user template (``TemplateChoice``; default: the scan
            closest to the Procrustes mean of all landmark configurations).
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
    reference, template_mesh, template_landmarks = template_choice.reference, template_choice.mesh, template_choice.landmarks
    if reference is not None and reference not in scans:
        raise ValueError(f"reference scan {reference!r} is not in {scans_dir} (scans: {', '.join(list(scans)[:10])}...)")

    errors: dict[str, str] = {}
    excluded: dict[str, str] = {sid: "excluded by the user" for sid in exclude}
    landmark_files = _landmark_sets({s: p for s, p in scans.items() if s not in excluded}, config, errors, say,
                                    given=landmark_files)
    if not landmark_files:
        raise LandmarkError(f"no scan in {scans_dir} has a usable landmark file: " + "; ".join(errors.values())[:2000])
    if reference is not None and reference not in landmark_files:
        raise LandmarkError(f"reference scan {reference}: {errors.get(reference, 'excluded')}")

    # ---- the run's identity and folder
    if template_mesh is not None:
        template_inputs = {"mesh": file_digest(Path(template_mesh)), "landmarks": file_digest(Path(template_landmarks))}
    else:
        template_inputs = {"reference": reference}  # None: chosen from the scans, whose digests are below
    digests = {s: file_digest(p) for s, p in scans.items()}
    config_dict = config.to_dict()
    run_key = cache_key(CACHE_VERSION, template_inputs, config_dict, qa_strict, digests,
                   {s: file_digest(p) for s, p in landmark_files.items()})
    replaced = check_run_folder(out_dir, run_key, overwrite, "registration", "other scans, template or options")
    if replaced:
        say(replaced)
    run_info = {"run_key": run_key, "state": "running", "scans_dir": str(scans_dir), "config": config_dict}
    write_json(out_dir / "run.json", run_info, overwrite=True)
    cache = out_dir / "cache"
    cache.mkdir(exist_ok=True)
    (out_dir / "registrations").mkdir(exist_ok=True)

    # ---- reference and template
    template, chosen = _make_template(scans, landmark_files, config, template_choice, cache, say)
    write_template(template, out_dir, overwrite=True)
    warnings = [f"scan {sid} could not be made into the template ({why}); the template was made from scan "
                f"{chosen['id']} instead" for sid, why in chosen.get("rejected", {}).items()]

    # ---- per-scan jobs, pass by pass (cached ones are reused)
    inputs = _PassInputs(scans, landmark_files, digests, config, config_dict, cache, mapper, errors, progress, say)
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
        results = _register_pass(inputs, template, prior, pass_no)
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
    run = RegistrationRun(template, results, errors, excluded, out_dir, str(scans_dir), config_dict, chosen, qa_strict,
                          warnings=warnings + _cleaning_warnings(results) + _unit_warnings(results))
    run.summary = _summary(run, time.perf_counter() - t_start, prior_info)
    write_json(out_dir / "metrics.json", run.to_json(), overwrite=True)
    write_json(out_dir / "run.json", {**run_info, "state": "finished", "template": chosen}, overwrite=True)
    return run


def _make_template(scans: dict[str, Path], landmark_files: dict[str, Path], config: RegistrationConfig,
                   choice: TemplateChoice, cache: Path, say: Callable[[str], None]) -> tuple[Template, dict]:
    """The run's template (from the cache when it was made before) and how it was chosen (``metrics.json``).

    Without a user template or reference, the scans are tried in order of Procrustes distance to the mean
    landmark configuration; one whose mesh cannot be made into a template is recorded in
    ``chosen["rejected"]`` and the next is tried. A reference scan given by the user must work.
    """
    def key(inputs: dict) -> str:
        return cache_key(CACHE_VERSION, inputs, config.template_vertices, config.units, config.up,
                    config.min_component_fraction, config.scheme.to_dict())

    if choice.mesh is not None:
        inputs = {"mesh": file_digest(Path(choice.mesh)), "landmarks": file_digest(Path(choice.landmarks))}
        template = _load_template(cache / "template.npz", key(inputs))
        if template is None:
            say(f"preparing the template from the user mesh {choice.mesh}")
            template = template_from_mesh(choice.mesh, choice.landmarks, config.scheme, config.units, config.up,
                                          config.landmark_tolerance_mm)
            _save_template(cache / "template.npz", template, key(inputs))
        return template, {"kind": "user template", "path": str(choice.mesh)}
    procrustes: dict[str, float] = {}
    if choice.reference is not None:
        candidates = [choice.reference]
    else:
        sets = {s: landmark_array(read_landmarks(p), config.scheme, p) for s, p in landmark_files.items()}
        procrustes = choose_reference(sets)[1]
        candidates = sorted(procrustes, key=lambda s: (procrustes[s], s))
    rejected: dict[str, str] = {}
    for sid in candidates:
        inputs = {"scan": file_digest(scans[sid]), "landmarks": file_digest(landmark_files[sid])}
        template = _load_template(cache / "template.npz", key(inputs))
        if template is None:
            say(f"preparing the template from scan {sid}")
            try:
                template = prepare_template(scans[sid], config.scheme, config.template_vertices, config.units,
                                            config.up, landmark_files[sid], config.min_component_fraction,
                                            config.landmark_tolerance_mm)
            except (ScanError, LandmarkError) as exc:
                if choice.reference is not None:
                    raise
                rejected[sid] = str(exc)
                say(f"scan {sid} cannot be the template's reference: {exc}; trying the next closest scan")
                continue
            _save_template(cache / "template.npz", template, key(inputs))
        by = "closest to the Procrustes mean landmark configuration" + (" among the scans that make a template" if rejected else "")
        chosen = {"kind": "reference scan", "id": sid, "chosen_by": "user" if choice.reference is not None else by,
                  "procrustes_distance": {k: round(v, 5) for k, v in procrustes.items()}}
        if rejected:
            chosen["rejected"] = rejected
        return template, chosen
    raise ScanError("no scan could be made into the template: " + "; ".join(f"{s}: {r}" for s, r in rejected.items())[:3000])


def _cleaning_warnings(results: dict[str, ScanResult]) -> list[str]:
    """One warning per scan whose mesh had vertices with non-finite coordinates (they were dropped)."""
    out = []
    for sid, r in sorted(results.items()):
        n = r.qa.get("cleaning", {}).get("nonfinite_vertices", 0)
        if n:
            faces = r.qa["cleaning"].get("nonfinite_faces")
            out.append(f"{r.scan_path}: {n} vertex/vertices with non-finite coordinates (NaN or inf) were dropped"
                       + (f", with the {faces} face(s) using them" if faces is not None else ""))
    return out


@dataclass(frozen=True)
class _PassInputs:
    """What every registration pass of one run shares: the scans and their landmark files and digests, the
    options, the cache folder, the mapper, the error dict the passes fill, the progress bar and log."""

    scans: dict[str, Path]
    landmark_files: dict[str, Path]
    digests: dict[str, str]
    config: RegistrationConfig
    config_dict: dict
    cache: Path
    mapper: Mapper
    errors: dict[str, str]
    progress: bool
    say: Callable[[str], None]


def _register_pass(inputs: _PassInputs, template: Template, prior: ShapePrior | None, pass_no: int) -> dict[str, ScanResult]:
    """One registration pass over the scans (from ``prior`` when given); finished scans from the cache."""
    scans, landmark_files, digests, config = inputs.scans, inputs.landmark_files, inputs.digests, inputs.config
    cache, errors, say = inputs.cache, inputs.errors, inputs.say
    results: dict[str, ScanResult] = {}
    jobs: list[RegistrationJob] = []
    job_keys: dict[str, str] = {}
    prior_key = _prior_digest(prior) if prior is not None else None
    suffix = "" if pass_no == 1 else f".pass{pass_no}"
    for sid, lm_path in landmark_files.items():
        if sid in errors:  # unusable in an earlier pass: unusable now
            continue
        key = cache_key(CACHE_VERSION, template.digest, inputs.config_dict, digests[sid], file_digest(lm_path), prior_key)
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
    with tqdm(total=len(jobs), desc=desc, unit="scan", disable=not inputs.progress or not jobs) as bar:
        for i, outcome in inputs.mapper(register_job, jobs):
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


def _summary(run: RegistrationRun, seconds: float, shape_prior: dict | None) -> RegistrationSummary:
    results = list(run.results.values())
    times = [r.qa["time_s"] for r in results]

    def mean(key: str) -> float | None:
        return round(float(np.mean([r.qa[key]["mean"] for r in results])), 4) if results else None

    return RegistrationSummary(
        scans=len(set(run.results) | set(run.errors) | set(run.excluded)), registered=len(results),
        passed_qa=sum(r.passed for r in results), failed_qa=dict(run.qa_failures), errors=dict(run.errors),
        excluded=dict(run.excluded), written=len(run.used_ids()),
        median_time_per_scan_s=round(float(np.median(times)), 3) if times else None, wall_time_s=round(seconds, 2),
        mean_registration_to_scan_mm=mean("registration_to_scan_mm"), mean_scan_to_registration_mm=mean("scan_to_registration_mm"),
        flipped_triangles_total=int(sum(r.qa["flipped_triangles"] for r in results)) if results else None,
        shape_prior=shape_prior,
    )
