"""``statbody build``: body scans -> a riggable statistical body asset, in one call.

    from statbody.jobs import make_mapper
    result = build_model("scans/", "out/", BuildConfig(components=11), mapper=make_mapper(2))

Stages (``docs/model.md``):

1. **Registration** (``shapemodel.batch.register_dir``): every scan onto one template, in parallel through
   ``mapper``, with a per-scan cache. Scans with unusable input or failing registration QA are left out and
   named; the build goes on with the rest.
2. **Heading**: each registration is turned about +Z so that the subject's left is +X (it faces -Y),
   centred on the pelvis and put on the floor.
3. **Posture normalisation** (``shapemodel.posture``): joint rotations fitted against the rest skeleton and
   removed by inverse skinning, first with the anatomical joint rules, then with the fitted regressor.
4. **PCA** (``shapemodel.pca``) on the rest-posture shapes; t from ``components`` or ``variance``.
5. **Rig**: joint regressor (``shapemodel.joints``), rest frames and rotation limits
   (``shapemodel.skeleton``), bone-heat skin weights (``shapemodel.skinning``) on the mean.
6. **Evaluation** (``shapemodel.evaluation``, ``posture.bone_direction_drift``) -> ``metrics.json``.
   **Landmark correction** (``shapemodel.landmark_bias``): up to ``landmark_offset_scans`` training scans with
   hand-placed landmarks fitted by ``statbody fit`` without them; the mean error of the fitted landmarks is the
   asset's ``landmark_offsets``, which ``fit`` then removes (``landmark_bias/``).
7. **Outputs**: ``body.npz`` (+ ``body.usda``/``.usdc``), ``registrations/``, ``metrics.json``, ``report/``,
   ``build.log``, ``cache/``.

Everything is written into a hidden sibling folder ``.<OUT_DIR name>.partial`` that becomes ``OUT_DIR``
only when the build has succeeded, so OUT_DIR never holds a half-written asset. A build that is
interrupted keeps that folder (its registration cache), and the next run with the same OUT_DIR resumes
from it. An existing, non-empty OUT_DIR is refused unless ``overwrite``; its registration cache (and the landmark correction's fits) is then
reused, and only statbody's own outputs in it (``BUILD_OUTPUTS``) are replaced: each is moved in from the
staging folder by a rename (``body.npz`` and ``metrics.json`` last), stale ones of the earlier build are
removed, and every other file in OUT_DIR (a user's notes, say) is kept.
The same inputs and options give a bit-identical ``body.npz`` apart from ``metadata.created``.
"""

from __future__ import annotations

import dataclasses
import datetime
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from formats.asset import BodyAsset
from formats.atomic import OutputError, make_dir, write_json
from formats.jobs import Mapper, serial_map
from formats.measure import heading_transform
from formats.outdir import publish
from formats.sections import MeshSections

from . import evaluation, joints as jr, landmark_bias, posture as ps, skeleton as sk
from .batch import RegistrationRun, TemplateChoice, find_scans, register_dir
from .pca import METHODS, fit_pca
from .registration import RegistrationConfig
from .runfolder import file_digest
from .skinning import heat_weights

DEFAULT_COMPONENTS = 11
POSTURE_PARALLEL_MIN = 64  # posture fitting goes through the mapper from this many scans on
# what a build writes into OUT_DIR; --overwrite replaces these and nothing else
BUILD_OUTPUTS = ("body.npz", "body.usda", "body.usdc", "registrations", "metrics.json", "report", "build.log", "cache",
                 "landmark_bias",
                 "template.ply", "template_landmarks.json", "run.json")


@dataclass(frozen=True)
class BuildConfig:
    """Every option of a model build.

    registration: registration options (template size, units, up axis, landmark scheme, QA limits).
    components / variance: how many PCA components to keep (exactly one, or neither for 11).
    name, asset_version, license, description: asset metadata.
    template: the reference scan or user template (``shapemodel.batch.TemplateChoice``).
    exclude: scan ids to leave out.
    posture: posture-normalisation options; pca_method: ``auto|exact|randomized|incremental``.
    max_influences: skin weights kept per vertex (1..8); skin_smoothing: skin-weight diffusion length in
        units of the local limb radius (``shapemodel.skinning``).
    max_eval_components: largest t for the generalisation / specificity curves.
    specificity_samples, measurement_samples: random model shapes for those measures.
    usd: also write ``body.usda`` or ``body.usdc`` (or ``none``). report: write ``report/``.
    seed: seed of every random choice (the builds are deterministic).
    landmarks: ``files`` (every scan has a landmark file) or ``auto``: scans without one are landmarked by
        ``statbody fit`` with ``fit_asset`` (``shapemodel.autofit``; OUT_DIR/autofit/), flagged fits are left out.
    landmark_offset_scans: how many training scans with hand-placed landmarks are fitted without them to learn
        the asset's ``landmark_offsets`` (``shapemodel.landmark_bias``; OUT_DIR/landmark_bias/; 0 = none);
        landmark_offset_folds: in how many folds, each fitted by a model built from the other training scans
        (held out; 1 = every scan by the model itself, in sample).
    """

    registration: RegistrationConfig = RegistrationConfig()
    components: int | None = None
    variance: float | None = None
    name: str = "statbody-body"
    asset_version: str = "1.0.0"
    license: str = "CC-BY-4.0"
    description: str = "statistical body model built with statbody"
    template: TemplateChoice = TemplateChoice()
    exclude: tuple[str, ...] = ()
    posture: ps.PostureConfig = ps.PostureConfig()
    regressor_posture: ps.PostureConfig = ps.PostureConfig(max_iterations=6, tolerance_deg=0.02)
    pca_method: str = "auto"
    max_influences: int = 4
    skin_smoothing: float = 1.0
    max_eval_components: int = 20
    specificity_samples: int = 100
    measurement_samples: int = 50
    usd: str = "usda"
    report: bool = True
    seed: int = 0
    landmarks: str = "files"  # "files": every scan needs a landmark file; "auto": scans without one are fitted
    fit_asset: str = "default"  # the body asset that landmarks the scans without a file (landmarks="auto")
    landmark_offset_scans: int = 40  # training scans (hand-placed landmarks) fitted to learn the fit's landmark
    #   correction (shapemodel.landmark_bias; evenly chosen; 0 = none: the asset then has no landmark_offsets)
    landmark_offset_folds: int = 5  # ... each by a model of the other training scans (1 = by the model itself)

    def __post_init__(self):
        if self.components is not None and self.variance is not None:
            raise ValueError("give either components or variance, not both")
        if self.components is not None and self.components < 1:
            raise ValueError(f"components must be at least 1, got {self.components}")
        if self.variance is not None and not 0 < self.variance <= 1:
            raise ValueError(f"variance must be in (0, 1], got {self.variance}")
        if self.usd not in ("usda", "usdc", "none"):
            raise ValueError(f"usd must be usda, usdc or none, got {self.usd!r}")
        if self.pca_method not in METHODS:
            raise ValueError(f"pca_method must be one of {', '.join(METHODS)}, got {self.pca_method!r}")
        if not 1 <= self.max_influences <= 8:
            raise ValueError(f"max_influences must be 1..8, got {self.max_influences}")
        if self.landmarks not in ("files", "auto"):
            raise ValueError(f"landmarks must be files or auto, got {self.landmarks!r}")

    @property
    def n_components(self) -> int | None:
        """t asked for (None when chosen by variance)."""
        if self.variance is not None:
            return None
        return DEFAULT_COMPONENTS if self.components is None else self.components

    def to_dict(self) -> dict:
        """JSON-ready options that shape the model (what the asset records as its build parameters; the
        output-only options ``usd`` and ``report`` are left out, so they never change the asset)."""
        t = self.template
        d = {}
        for key, value in dataclasses.asdict(self).items():
            if key == "template":  # recorded as three fields, template files by name only
                d["reference"] = t.reference
                d["template_mesh"] = None if t.mesh is None else Path(t.mesh).name
                d["template_landmarks"] = None if t.landmarks is None else Path(t.landmarks).name
            elif key not in ("usd", "report"):
                d[key] = value
        d["registration"] = self.registration.to_dict()
        d["exclude"] = list(self.exclude)
        d["n_components"] = self.n_components
        d["fit_asset"] = Path(self.fit_asset).name  # a file by name only, like the template files
        return d


@dataclass
class ModelQuality:
    """The headline numbers of a built model (``metrics.json``'s ``quality``; the asset's metadata too):
    components kept and their explained variance; components for 95 % of the variance (None: not reached);
    leave-one-out generalisation (mm) at t = components and t = 11; largest bone-direction drift over
    b = -3..+3 (deg); regressor vs rule joints (mean/max mm); inverted limb triangles at the test poses."""

    components: int
    explained_variance: float
    components_for_95_percent: int | None
    generalisation_mm: dict[str, float]
    max_bone_direction_drift_deg: float
    regressor_vs_rules_mm: dict[str, float]
    inverted_limb_triangles: int


@dataclass
class BuildSummary:
    """What went into the model: scans found and used (their ids), the ones left out and why, the scans
    landmarked by ``statbody fit`` (``landmarks="auto"``) and that step's per-scan outcome (None when not
    run), and the seconds per stage (``metrics.json``'s ``summary``)."""

    scans_found: int
    scans_used: int
    used: list[str]
    left_out: dict[str, str]
    auto_landmarked: list[str]
    auto_landmarks: dict | None
    timings_s: dict[str, float]


@dataclass
class BuildResult:
    """What a build produced: the output folder and its files, the asset, the summary and quality records,
    the registration run, and the evaluation curves and tables (``evaluation``: compactness,
    generalisation, specificity, posture, joints, skinning, measurements). ``to_json`` is ``metrics.json``."""

    out_dir: Path
    files: dict[str, Path]
    asset: BodyAsset
    summary: BuildSummary
    quality: ModelQuality
    registration: RegistrationRun
    evaluation: dict

    @property
    def excluded(self) -> dict[str, str]:
        """{scan id: reason} of the scans left out."""
        return self.summary.left_out

    def to_json(self) -> dict:
        return {"summary": dataclasses.asdict(self.summary), "quality": dataclasses.asdict(self.quality),
                **self.evaluation, "registration": self.registration.to_json()}


class BuildLog:
    """Status lines to ``build.log`` in the staging folder and to an optional callback (e.g. stderr)."""

    def __init__(self, path: Path, echo: Callable[[str], None] | None = None):
        self.path = path
        self.echo = echo
        self.t0 = time.perf_counter()
        self.lines: list[str] = []

    def __call__(self, msg: str) -> None:
        line = f"[{time.perf_counter() - self.t0:7.1f} s] {msg}"
        self.lines.append(line)
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(line + "\n")
        if self.echo:
            self.echo(msg)


# ------------------------------------------------------------------------------------ folders
def staging_dir(out_dir: Path) -> Path:
    """The hidden folder a build of ``out_dir`` works in: ``<parent>/.<name>.partial``."""
    return out_dir.parent / f".{out_dir.name}.partial"


def check_out_dir(out_dir: Path, overwrite: bool) -> None:
    """Refuse an existing, non-empty OUT_DIR unless ``overwrite``; create its parent folder if needed and
    check that it is writable."""
    if out_dir.exists() or out_dir.is_symlink():
        if not out_dir.is_dir():
            raise OutputError(f"the output folder {out_dir} is a file, expected a folder")
        if any(out_dir.iterdir()) and not overwrite:
            raise OutputError(f"{out_dir} already exists; refusing to overwrite it (pass --overwrite to replace "
                              "statbody's outputs in it; other files are kept)")
    if not out_dir.parent.is_dir():  # create the parents, with make_dir's messages naming OUT_DIR
        make_dir(out_dir).rmdir()
    parent = out_dir.parent
    import os

    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"cannot write {out_dir}: folder {parent} is not writable")


def _publish(stage: Path, out_dir: Path) -> None:
    """Move the finished staging folder onto ``out_dir``: one rename when ``out_dir`` does not exist, else
    statbody's outputs only, replacing the earlier build's and keeping every other file (module docstring)."""
    if not out_dir.exists():
        stage.rename(out_dir)
        return
    publish(stage, out_dir, last=("body.npz", "metrics.json"), owned=BUILD_OUTPUTS)


# ------------------------------------------------------------------------------------ stages
def _required_landmarks(names) -> None:
    missing = [n for n in jr.REQUIRED_LANDMARKS if n not in names]
    if missing:
        raise ValueError(
            f"the landmark scheme lacks {', '.join(missing)}, which the joint rules of statbody build need "
            f"(a scheme for building a model must include {', '.join(jr.REQUIRED_LANDMARKS)})"
        )


def build_model(scans_dir: str | Path, out_dir: str | Path, config: BuildConfig = BuildConfig(),
                mapper: Mapper = serial_map, overwrite: bool = False, progress: bool = True,
                log: Callable[[str], None] | None = None) -> BuildResult:
    """Build the body asset from the scans in ``scans_dir`` into ``out_dir`` (see the module docstring).

    Raises (before anything is written) OutputError for an existing OUT_DIR without ``overwrite``,
    ScanError / LandmarkError for a folder without usable scans, ValueError when fewer scans remain than
    the components asked for need (naming the maximum).
    """
    scans_dir, out_dir = Path(scans_dir), Path(out_dir).absolute()
    check_out_dir(out_dir, overwrite)
    _required_landmarks(config.registration.scheme.names)
    scans = find_scans(scans_dir)
    usable = [s for s in scans if s not in set(config.exclude)]
    _check_count(len(usable), config, "scans found")

    stage = staging_dir(out_dir)
    resumed = stage.is_dir()
    stage.mkdir(exist_ok=True)
    if overwrite and (out_dir / "cache").is_dir() and not (stage / "cache").exists():
        shutil.copytree(out_dir / "cache", stage / "cache")  # reuse the earlier build's registrations
    if overwrite and (out_dir / "autofit").is_dir() and not (stage / "autofit").exists():
        shutil.copytree(out_dir / "autofit", stage / "autofit")  # and its automatic landmarks
    if overwrite and (out_dir / "landmark_bias").is_dir() and not (stage / "landmark_bias").exists():
        shutil.copytree(out_dir / "landmark_bias", stage / "landmark_bias")  # and its landmark-correction fits
    (stage / "build.log").unlink(missing_ok=True)
    say = BuildLog(stage / "build.log", log)
    say(f"statbody build {scans_dir} -> {out_dir}" + (" (resuming)" if resumed else ""))
    try:
        result = _build(scans_dir, out_dir, stage, config, mapper, progress, say)
    except BaseException:
        cached = [p for p in (stage / "cache").glob("*.npz") if p.name != "template.npz"]  # glob of a missing folder: []
        has_template = (stage / "cache" / "template.npz").is_file()
        if cached or has_template:
            template = " and the template" if has_template else ""
            say(f"build stopped; {len(cached)} cached registration(s){template} kept in {stage} for resuming")
        else:
            shutil.rmtree(stage, ignore_errors=True)
        raise
    _publish(stage, out_dir)
    result.out_dir = out_dir
    result.files = {k: out_dir / p.relative_to(stage) for k, p in result.files.items()}
    return result


def _check_count(n: int, config: BuildConfig, what: str) -> None:
    t = config.n_components
    if n < 3:
        raise ValueError(f"a model needs at least 3 scans ({what}: {n})")
    if t is not None and t > n - 1:
        raise ValueError(f"asked for {t} components but {n} {what} allow at most {n - 1} "
                         f"(use --components {n - 1} or fewer, or add scans)")


def _build(scans_dir: Path, out_dir: Path, stage: Path, config: BuildConfig, mapper: Mapper, progress: bool,
           say: BuildLog) -> BuildResult:
    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[name] = round(now - clock, 3)
        clock = now

    # ---- 0. automatic landmarks (landmarks="auto"), 1. registration
    auto, auto_files, auto_left_out = _auto_landmarks(scans_dir, stage, config, mapper, progress, say)
    if auto is not None:
        lap("auto_landmarks")
    run = register_dir(scans_dir, stage, config.registration, mapper, template_choice=config.template,
                       exclude=config.exclude, qa_strict=True, overwrite=True, progress=progress, log=say,
                       landmark_files=auto_files)
    lap("registration")
    excluded = {**{sid: f"not registered: {msg}" for sid, msg in run.errors.items()}, **dict(run.excluded), **auto_left_out}
    for warning in run.warnings:
        say(f"warning: {warning}")
    for sid, reason in sorted(excluded.items()):
        say(f"left out {sid}: {reason}")
    template = run.template
    ids = run.used_ids()
    say(f"registered {len(run.results)} scan(s); {len(ids)} used for the model, {len(excluded)} left out")
    _check_count(len(ids), config, "usable scans (after leaving out the ones named above)")
    faces = np.asarray(template.faces, np.int64)
    marks = ps.SurfacePoints(tuple(template.landmark_names), faces, np.asarray(template.landmark_faces, np.int64),
                             np.asarray(template.landmark_barycentrics, np.float64))
    sections = MeshSections(faces)

    # ---- 2. heading, 3. posture normalisation, 4. PCA, 5. rig on the mean
    asset, pca, pset, ids = _shape_model(run, ids, marks, config, mapper, excluded, say, lap)
    sources = _sources(run, ids, scans_dir, set(auto_files))
    created = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")

    # ---- 6. evaluation, the fit's landmark correction
    quality, evaluation = _evaluate(asset, pca, pset, ids, marks, sections, config, say)
    lap("evaluation")
    hand_placed = [sid for sid in ids if sid not in auto_files]  # auto-landmarked scans would measure fit by fit
    chosen = landmark_bias.training_choice(hand_placed, config.landmark_offset_scans)
    if 0 < len(chosen) < landmark_bias.MIN_SCANS:
        say(f"landmark correction: skipped ({len(chosen)} training scan(s) with hand-placed landmarks; a mean error "
            f"needs at least {landmark_bias.MIN_SCANS})")
        chosen = []
    if chosen:
        asset.landmark_offsets, evaluation["landmark_offsets"] = _landmark_correction(
            asset, run, ids, chosen, marks, stage, config, mapper, progress, say)
        lap("landmark_correction")
    asset.metadata.update(_metadata(config, sources, created, quality, pca))

    # ---- 7. outputs
    from formats.io import load_asset, save_asset

    files = {"npz": stage / "body.npz"}
    save_asset(asset, files["npz"], overwrite=True)
    if config.usd != "none":
        files["usd"] = stage / f"body.{config.usd}"
        save_asset(asset, files["usd"], overwrite=True)
    for path in files.values():
        load_asset(path)  # the reader's full validation, on what was written
    written = load_asset(files["npz"])
    lap("asset")
    summary = BuildSummary(len(find_scans(scans_dir)), len(ids), ids, excluded, sorted(auto_files), auto, timings)
    result = BuildResult(out_dir, files, written, summary, quality, run, evaluation)
    if config.report:
        from .report import write_report

        files["report"] = write_report(stage / "report", result, pca, pset.shapes, marks)
        lap("report")
    timings["total"] = round(sum(v for k, v in timings.items()), 3)
    files["metrics"] = write_json(stage / "metrics.json", result.to_json(), overwrite=True)
    say(f"wrote {', '.join(sorted(p.name for p in files.values()))}; total {timings['total']:.1f} s")
    files["log"] = stage / "build.log"
    return result


def _shape_model(run: RegistrationRun, ids: list[str], marks: ps.SurfacePoints, config: BuildConfig, mapper: Mapper,
                 excluded: dict[str, str], say: Callable[[str], None], lap: Callable[[str], None]
                 ) -> tuple[BodyAsset, object, ps.PostureSet, list[str]]:
    """Stages 2-5 on the registrations ``ids`` of ``run``: heading, posture normalisation (scans it cannot
    normalise go into ``excluded``), PCA and the rig on the mean. Returns (the asset without metadata, the PCA,
    the posture set, the ids kept)."""
    faces = marks.faces
    # ---- 2. heading, 3. posture normalisation
    shapes = []
    for sid in ids:
        v = run.results[sid].vertices_canonical
        rot, shift = heading_transform(marks.as_dict(v))
        v = v @ rot.T + shift
        shapes.append(v - np.array([0.0, 0.0, v[:, 2].min()]))
    shapes = np.stack(shapes)
    pset = ps.normalise_set(shapes, marks, config.posture, config.regressor_posture,
                            mapper if len(ids) >= POSTURE_PARALLEL_MIN else serial_map)
    for i, reason in pset.failed.items():
        excluded[ids[i]] = reason
        say(f"left out {ids[i]}: {reason}")
    ids = [ids[i] for i in pset.kept]
    _check_count(len(ids), config, "usable scans")
    indptr, indices, weights = pset.regressor
    lap("posture")
    say(f"posture: initial bone deviation up to {max(f.initial_deg.max() for f in pset.fits):.1f} deg; after "
        f"un-posing up to {max(f.residual_deg for f in pset.fits):.3f} deg (by the regressor's joints)")

    # ---- 4. PCA
    pca = fit_pca(pset.shapes, n_components=config.n_components, variance=config.variance, method=config.pca_method,
                  seed=config.seed)
    t = pca.components.shape[0]
    lap("pca")
    say(f"PCA ({pca.method}): {t} components explain {pca.explained_variance_ratio.sum():.4f} of the variance")

    # ---- 5. rig on the mean
    mean = pca.mean
    mean_joints, mean_tips = pset.regressor_fn(mean)
    ends = {sk.JOINT_NAMES[j]: mean_tips[j] for j in range(len(sk.JOINT_NAMES)) if sk.BONE_CHILD[j] < 0}
    orientations = sk.rest_orientations(mean_joints, ends)
    skin_idx, skin_w = heat_weights(mean, faces, mean_joints, sk.JOINT_PARENTS,
                                    {sk.JOINT_NAMES.index(n): p for n, p in ends.items()},
                                    max_influences=config.max_influences, smoothing=config.skin_smoothing)
    lap("rig")

    asset = BodyAsset(
        mean_vertices=mean.astype(np.float32), faces=faces.astype(np.int32),
        components=pca.components.astype(np.float32), variances=pca.variances.astype(np.float64),
        explained_variance_ratio=pca.explained_variance_ratio.astype(np.float64), total_variance=pca.total_variance,
        joint_names=np.array(sk.JOINT_NAMES), joint_parents=sk.JOINT_PARENTS,
        joint_orientations=orientations.astype(np.float32), joint_dof_limits=sk.dof_limits(),
        regressor_indptr=indptr, regressor_indices=indices, regressor_weights=weights,
        skin_joint_indices=skin_idx, skin_joint_weights=skin_w,
        landmark_names=np.array(marks.names), landmark_faces=marks.face_ids.astype(np.int32),
        landmark_barycentrics=marks.barycentrics.astype(np.float32),
        metadata={},
    )
    return asset, pca, pset, ids


def _landmark_correction(asset: BodyAsset, run: RegistrationRun, ids: list[str], chosen: list[str],
                         marks: ps.SurfacePoints, stage: Path, config: BuildConfig, mapper: Mapper, progress: bool,
                         say: BuildLog) -> tuple[np.ndarray, dict]:
    """The asset's ``landmark_offsets`` (``shapemodel.landmark_bias``): the ``chosen`` training scans split into
    ``landmark_offset_folds`` folds, each fitted (without its landmarks) by a model built as this one from the
    other training scans (stages 2-5; one fold: the asset itself, in sample), so the error is the one of
    scans the model has not seen. Returns (offsets (L, 3) float32, metrics.json's ``landmark_offsets``)."""
    from .scanfit import FitConfig

    t = config.n_components or 1
    k = config.landmark_offset_folds
    while k > 1 and len(ids) - -(-len(chosen) // k) < max(3, t + 1):  # a fold model needs its scans
        k -= 1
    folds = landmark_bias.folds(chosen, k)
    say(f"landmark correction: {len(chosen)} training scan(s) fitted without their landmarks, "
        + (f"each by a model of the other scans ({len(folds)} folds)" if len(folds) > 1 else "by this model (in sample)"))
    groups = []
    for held in folds:
        if len(folds) == 1:
            groups.append((asset, {sid: run.results[sid] for sid in held}))
            continue
        rest = [sid for sid in ids if sid not in held]
        fold_config = config if config.n_components is None or config.n_components <= len(rest) - 1 \
            else dataclasses.replace(config, components=len(rest) - 1)
        fold_asset = _shape_model(run, rest, marks, fold_config, mapper, {}, lambda msg: None, lambda name: None)[0]
        groups.append((fold_asset, {sid: run.results[sid] for sid in held}))
    reg = config.registration
    offsets, info = landmark_bias.learn_offsets(groups, stage / "landmark_bias", FitConfig(units=reg.units, up=reg.up),
                                                mapper, progress, say)
    names = [str(n) for n in asset.landmark_names]
    worst = int(np.argmax(np.linalg.norm(offsets, axis=1)))
    say(f"landmark correction from {len(info['scans'])} fit(s): largest {names[worst]} "
        f"{np.linalg.norm(offsets[worst]) * 1000:.1f} mm")
    return offsets, info


def _sources(run, ids, scans_dir: Path, auto: set[str] = frozenset()) -> list[dict]:
    out = []
    for sid in ids:
        r = run.results[sid]
        scan, marks = Path(r.scan_path), Path(r.landmark_path)
        out.append({"id": sid, "file": _relative(scan, scans_dir), "sha256": file_digest(scan),
                    "landmarks": f"autofit/landmarks/{marks.name}" if sid in auto else _relative(marks, scans_dir),
                    "landmarks_sha256": file_digest(marks), **({"landmarks_by": "statbody fit"} if sid in auto else {})})
    return out


def _auto_landmarks(scans_dir: Path, stage: Path, config: BuildConfig, mapper: Mapper, progress: bool, say
                    ) -> tuple[dict | None, dict[str, Path], dict[str, str]]:
    """With ``landmarks="auto"``: the scans without a landmark file fitted by ``statbody fit`` into
    ``stage/autofit``. Returns (per-scan summary or None, {id: landmark file} of the good fits,
    {id: why left out} of the flagged and failed ones)."""
    if config.landmarks != "auto":
        return None, {}, {}
    from .autofit import fit_scans
    from .landmarks import LandmarkError, find_landmark_file
    from .scanfit import FitConfig

    bare = {}
    for sid, path in find_scans(scans_dir).items():
        if sid in config.exclude:
            continue
        try:
            find_landmark_file(path)
        except LandmarkError:
            bare[sid] = path
    if not bare:
        say("--landmarks auto: every scan has a landmark file")
        return {}, {}, {}
    from formats.io import load_asset

    asset = load_asset(config.fit_asset)
    names = tuple(str(n) for n in asset.landmark_names)
    missing = [n for n in config.registration.scheme.names if n not in names]
    if missing:
        raise ValueError(f"--landmarks auto: the fit asset {config.fit_asset} has no landmark(s) {', '.join(missing)} "
                         "of the landmark scheme; use an asset whose landmarks include the scheme's")
    say(f"--landmarks auto: fitting {asset.metadata.get('name', config.fit_asset)} to {len(bare)} scan(s) without a "
        "landmark file")
    reg = config.registration
    fit = fit_scans(bare, stage / "autofit", asset, FitConfig(units=reg.units, up=reg.up), mapper, progress=progress,
                    log=say)
    files, left_out, summary = {}, {}, {}
    for sid, reason in fit.errors.items():
        left_out[sid] = f"automatic landmarks failed: {reason}"
        summary[sid] = {"quality": "error", "reason": reason}
    for sid, r in fit.results.items():
        summary[sid] = {"quality": r.quality, "problems": r.problems, "landmarks": f"autofit/landmarks/{sid}.pp"}
        if r.quality == "ok":
            files[sid] = stage / "autofit" / "landmarks" / f"{sid}.pp"
        else:
            left_out[sid] = "automatic landmarks flagged: " + "; ".join(r.problems)
    say(f"--landmarks auto: {len(files)} scan(s) landmarked, {len(left_out)} left out")
    return summary, files, left_out


def _relative(path: Path, root: Path) -> str:
    """``path`` relative to the scan folder (links are not followed), else its file name."""
    import os

    try:
        return Path(os.path.abspath(path)).relative_to(os.path.abspath(root)).as_posix()
    except ValueError:
        return path.name


def _metadata(config: BuildConfig, sources: list[dict], created: str, quality: ModelQuality, pca) -> dict:
    from importlib import metadata as im

    try:
        version = im.version("statbody")
    except im.PackageNotFoundError:
        version = "0+unknown"
    return {
        "name": config.name, "asset_version": config.asset_version, "license": config.license,
        "description": config.description, "created": created, "creator": f"statbody {version}",
        "sources": sources, "build_parameters": config.to_dict(),
        "training": {"n_scans": len(sources), "pca_method": pca.method},
        "quality": dataclasses.asdict(quality),
    }


def _evaluate(asset: BodyAsset, pca, pset: ps.PostureSet, ids: list[str], marks: ps.SurfacePoints,
              sections: MeshSections, config: BuildConfig, say: BuildLog) -> tuple[ModelQuality, dict]:
    """The model's quality record and its evaluation curves and tables, over the training set ``pset``."""
    train, fits, rest, reg_fn, rule_fn = pset.shapes, pset.fits, pset.rest, pset.regressor_fn, pset.rule_fn
    N, t = len(train), pca.components.shape[0]
    t_max = min(config.max_eval_components, N - 2)
    comp = pca.cumulative_ratio
    gen = evaluation.generalisation(train, t_max, method=config.pca_method)
    spec_pca = fit_pca(train, n_components=min(t_max, N - 1), method=config.pca_method, seed=config.seed)
    spec = evaluation.specificity(spec_pca, train, t_max, config.specificity_samples, config.seed)
    drift = ps.bone_direction_drift(pca.mean, pca.basis, reg_fn)
    rule_final = np.stack([rule_fn(x)[0] for x in train])
    reg_final = reg_fn(train)[0]
    dist = 1000.0 * np.linalg.norm(reg_final - rule_final, axis=-1)  # (N, J) mm
    inversions = evaluation.pose_inversions(asset)
    ranges = evaluation.measurement_ranges(pca, train, marks.as_dict, sections, min(t, 5), config.measurement_samples,
                                           config.seed)
    names = sk.JOINT_NAMES
    worst = np.unravel_index(np.argmax(drift), drift.shape)
    limb_total = sum(s["limb"] for p in inversions.values() for s in p.values())
    n95 = int(np.searchsorted(comp, 0.95 - 1e-12) + 1) if comp[-1] >= 0.95 - 1e-12 else None
    gen_at = {str(tt): round(m, 3) for tt, m in zip(gen["t"], gen["mean_mm"])}
    quality = ModelQuality(
        components=t, explained_variance=round(float(pca.explained_variance_ratio.sum()), 6),
        components_for_95_percent=n95,
        generalisation_mm={k: gen_at[k] for k in (str(t), "11") if k in gen_at},
        max_bone_direction_drift_deg=round(float(drift.max()), 4),
        regressor_vs_rules_mm={"mean": round(float(dist.mean()), 3), "max": round(float(dist.max()), 3)},
        inverted_limb_triangles=int(limb_total),
    )
    say(f"evaluation: 95% variance in {n95} components; LOO generalisation at t={t}: "
        f"{gen['mean_mm'][min(t, t_max) - 1]:.2f} mm; max bone drift {drift.max():.3f} deg "
        f"({names[worst[1]]}, component {worst[0]}); regressor vs rules mean {dist.mean():.2f} mm, max "
        f"{dist.max():.2f} mm; inverted limb triangles at the test poses {limb_total}")
    orient = asset.joint_orientations.astype(np.float64)
    per_scan = {}
    for sid, f, b in zip(ids, fits, evaluation.training_parameters(pca, train)):
        local = np.degrees(np.linalg.norm(ps.local_pose(f.rotations, orient), axis=1))
        per_scan[sid] = {
            "initial_max_deg": round(float(f.initial_deg.max()), 3),
            "initial_worst_bone": names[int(np.argmax(f.initial_deg))],
            "residual_deg": round(float(f.residual_deg), 4),
            "correction_deg": {n: round(float(a), 2) for n, a in zip(names, local)},
            "shape_parameters": [round(float(x), 4) for x in b],
        }
    return quality, {
        "compactness": {"t": list(range(1, len(comp) + 1)), "cumulative_variance": [float(c) for c in comp],
                        "eigenvalues_m2": [float(v) for v in pca.spectrum], "total_variance_m2": pca.total_variance},
        "generalisation": gen,
        "specificity": spec,
        "posture": {
            "rest_bone_directions": {n: [round(float(c), 6) for c in d] for n, d in zip(names, rest.directions)},
            "drift_deg_per_component": [{n: round(float(a), 4) for n, a in zip(names, row)} for row in drift],
            "max_drift_deg": float(drift.max()),
            "max_drift_at": {"component": int(worst[0]), "bone": names[worst[1]]},
            "per_scan": per_scan,
        },
        "joints": {
            "regressor_vs_rules_mm": {n: {"mean": round(float(dist[:, j].mean()), 3), "max": round(float(dist[:, j].max()), 3)}
                                      for j, n in enumerate(names)},
            "regressor_vs_rules_mean_mm": float(dist.mean()), "regressor_vs_rules_max_mm": float(dist.max()),
            "regressor_nonzeros": int(len(asset.regressor_indices)),
        },
        "skinning": {"max_influences": int(asset.skin_joint_indices.shape[1]), "pose_inversions": inversions,
                     "inverted_limb_triangles_total": int(limb_total)},
        "measurements": ranges,
    }
