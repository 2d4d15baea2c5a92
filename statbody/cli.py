"""The ``statbody`` command line: argument parsing only; each subcommand calls one API function."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys

from . import __version__


def _asset_arg(p: argparse.ArgumentParser, required: bool = False) -> None:
    p.add_argument(
        "asset",
        nargs=None if required else "?",
        default="default",
        help="asset file (.npz, .usda, .usdc) or 'default' for the body shipped with statbody (default: %(default)s)",
    )


def _registration_args(p: argparse.ArgumentParser, scheme_help: str) -> None:
    """The options that choose the template and read the scans (shared by register and build)."""
    p.add_argument("--reference", metavar="ID", help="scan id to build the template from (default: the scan closest to the Procrustes mean landmark configuration)")
    p.add_argument("--template", metavar="MESH", help="use this template mesh instead of building one (needs --template-landmarks)")
    p.add_argument("--template-landmarks", metavar="FILE", help="landmark file of --template")
    p.add_argument("--template-vertices", type=int, default=3000, metavar="N", help="template size when built from a reference scan (default: %(default)s)")
    p.add_argument("--units", choices=["auto", "mm", "cm", "m"], default="auto", help="scan units (default: detected from the stature)")
    p.add_argument("--up", choices=["auto", "x", "y", "z", "-x", "-y", "-z"], default="auto", help="scan up axis (default: detected from the head-top and heel landmarks)")
    p.add_argument("--landmark-scheme", metavar="FILE", help=scheme_help)
    p.add_argument("--exclude", nargs="+", default=[], metavar="ID", help="scan ids to leave out")
    p.add_argument("--passes", type=int, default=1, metavar="N", help="registration passes: each after the first starts every scan from a shape prior (mean + PCA) of the previous pass fitted to it; each pass costs about as much as the first (default: %(default)s)")


def _registration_config(args):
    from shapemodel.landmarks import load_scheme
    from shapemodel.registration import RegistrationConfig

    if args.passes < 1:
        raise ValueError(f"--passes must be at least 1, got {args.passes}")
    return RegistrationConfig(scheme=load_scheme(args.landmark_scheme), units=args.units, up=args.up,
                              template_vertices=args.template_vertices, passes=args.passes)


def _template_choice(args):
    from shapemodel.batch import TemplateChoice

    return TemplateChoice(args.reference, args.template, args.template_landmarks)


def _at_least(minimum: int):
    """An argparse type: an integer >= ``minimum`` (anything else is a usage error naming the option)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {value}")
        return value

    return parse


def _jobs_args(p: argparse.ArgumentParser, jobs: str) -> None:
    """--workers / --scheduler: where the independent ``jobs`` run."""
    p.add_argument("--workers", type=int, default=None, metavar="N", help=f"local worker processes for the {jobs} (default: one per core; 1 = in this process)")
    p.add_argument("--scheduler", metavar="ADDRESS", help=f"run the {jobs} on a Dask cluster (tcp://HOST:PORT) instead of local processes")


@contextlib.contextmanager
def _mapper(args, workers: int | None = None):
    """The job mapper for --workers/--scheduler; a Dask client is closed afterwards."""
    from .jobs import make_mapper

    try:
        mapper = make_mapper(args.workers if workers is None else workers, args.scheduler)
    except ConnectionError as exc:
        raise ValueError(str(exc)) from None
    try:
        yield mapper
    finally:
        client = getattr(mapper, "client", None)
        if client is not None:
            client.close()


# ------------------------------------------------------------------ validate
def add_validate(sub) -> None:
    p = sub.add_parser(
        "validate",
        help="check asset files (npz or USD) and name every problem found",
        description="Validate statbody assets: schema, format version, shapes, dtypes, finite values, index "
        "ranges, weight sums, orthonormal components and the content checksum. For USD files also runs "
        "USD's own validators. Exit status 0 when every file is valid, 1 otherwise.",
    )
    p.add_argument("assets", nargs="*", default=["default"], help="asset files, or 'default' (default: default)")
    p.add_argument("--json", action="store_true", help="print a JSON report instead of text")
    p.set_defaults(func=run_validate)


def run_validate(args) -> int:
    from formats.summary import validate_files

    report = validate_files(args.assets)
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        for entry in report:
            if entry["ok"]:
                print(f"OK    {entry['path']}")
            else:
                print(f"FAIL  {entry['path']}")
                for problem in entry["problems"]:
                    print(f"      - {problem}")
    return 0 if all(e["ok"] for e in report) else 1


# ---------------------------------------------------------------------- info
def add_info(sub) -> None:
    p = sub.add_parser(
        "info",
        help="print an asset's summary (counts, version, variance, joints, provenance)",
        description="Print a summary of a statbody asset: versions, vertex/face/component/joint counts, "
        "explained variance, stature range, skeleton and provenance.",
    )
    _asset_arg(p)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run_info)


def run_info(args) -> int:
    from formats.summary import asset_summary, format_summary
    from formats import load_asset

    summary = asset_summary(load_asset(args.asset))
    print(json.dumps(summary, indent=1) if args.json else format_summary(summary))
    return 0


# -------------------------------------------------------------------- export
def add_export(sub) -> None:
    p = sub.add_parser(
        "export",
        help="write an asset as USD (.usda/.usdc), glTF (.glb) or npz",
        description="Export a statbody asset for DCC tools (USD with UsdSkel skeleton, skinning and one blend "
        "shape per PCA component), the web and game engines (glTF 2.0 binary, +Y up per the glTF "
        "specification) or as npz. The output is written atomically and never replaces an existing file "
        "unless --overwrite is given.",
    )
    _asset_arg(p)
    p.add_argument("--format", choices=["usd", "usda", "usdc", "gltf", "npz"], default="usd",
                   help="output format; 'usd' means text .usda (default: %(default)s)")
    p.add_argument("-o", "--out", help="output path (default: the asset's name with the format's suffix, in the current folder)")
    p.add_argument("--overwrite", action="store_true", help="replace the output file if it exists")
    p.set_defaults(func=run_export)


def run_export(args) -> int:
    from formats import load_asset
    from formats.io import export_asset

    path = export_asset(load_asset(args.asset), args.format, args.out, overwrite=args.overwrite)
    print(f"wrote {path}")
    return 0


# ------------------------------------------------------------------ register
def add_register(sub) -> None:
    p = sub.add_parser(
        "register",
        help="bring a folder of body scans into one template topology (with QA)",
        description="Register body scans (PLY/OBJ/STL with landmark files .pp/.csv/.json of the same stem, beside "
        "the scan or in a landmarks/ folder) onto one template: landmark thin-plate spline, iterative control "
        "points, normal projection with hole filling. Writes OUT_DIR/template.ply (+ template_landmarks.json), "
        "OUT_DIR/registrations/<id>.ply (template topology, each in its scan's frame and units) and "
        "OUT_DIR/metrics.json (per-scan QA). An interrupted run resumes from OUT_DIR/cache. Exit status 0 when "
        "every scan registered and passed QA, 1 when some did not (they are named), 2 on unusable input.",
    )
    p.add_argument("scans_dir", metavar="SCANS_DIR", help="folder of scans (or a folder with scans/ and landmarks/)")
    p.add_argument("--out", required=True, metavar="OUT_DIR", help="output folder")
    _registration_args(p, "TOML/JSON listing the landmark names and which are head top, heels and toes (default: the 25 statbody dev landmarks)")
    p.add_argument("--qa-strict", action="store_true", help="leave out (do not write) scans that miss a QA limit")
    _jobs_args(p, "per-scan jobs")
    p.add_argument("--overwrite", action="store_true", help="replace the outputs of a different earlier run in OUT_DIR")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_register)


def run_register(args) -> int:
    from shapemodel.batch import register_dir

    config = _registration_config(args)
    with _mapper(args) as mapper:
        run = register_dir(args.scans_dir, args.out, config, mapper, template_choice=_template_choice(args),
                           exclude=args.exclude, qa_strict=args.qa_strict, overwrite=args.overwrite,
                           progress=not args.no_progress, log=lambda msg: print(msg, file=sys.stderr))
    s = run.summary
    print(f"registered {s.registered} of {s.scans} scans; {s.passed_qa} passed QA; "
          f"{s.written} written to {run.out_dir / 'registrations'}; template {run.template.n_vertices} vertices")
    for sid, problems in run.qa_failures.items():
        print(f"QA FAIL  {sid}: {'; '.join(problems)}" + ("  (left out)" if sid in run.excluded else "  (written, flagged in metrics.json)"))
    for sid, reason in sorted(run.errors.items()):
        print(f"ERROR    {sid}: {reason}")
    for sid, reason in sorted(run.excluded.items()):
        if sid not in run.qa_failures:
            print(f"EXCLUDED {sid}: {reason}")
    for warning in run.warnings:
        print(f"warning: {warning}")
    print(f"metrics: {run.out_dir / 'metrics.json'}")
    return 0 if not run.errors and not run.qa_failures else 1


# ----------------------------------------------------------------------- fit
def add_fit(sub) -> None:
    p = sub.add_parser(
        "fit",
        help="fit the body model to scans without landmarks: registrations, landmarks, measurements",
        description="Fit a statbody asset to raw body scans (PLY/OBJ/STL; no landmark files needed): up axis and units "
        "from the surface, heading searched (any direction about the vertical, backwards too), similarity + pose + "
        "shape by robust two-way closest-point terms, then refined like `register`. Writes OUT_DIR/registrations/<id>.ply "
        "(the asset's topology, each in its scan's frame and units), landmarks/<id>.csv and .pp (the asset's landmarks "
        "read from the fit: open them in MeshLab, or feed them to register/build), measurements.csv and metrics.json "
        "(shape in sigma, pose, frame, heading, QA, a quality flag with reasons). A rerun resumes from OUT_DIR/cache. "
        "Exit status 0 when every scan fitted well, 1 when some were flagged or could not be fitted (they are named), "
        "2 on unusable input.",
    )
    p.add_argument("scans", metavar="SCANS", help="a scan file, or a folder of scans (or a folder with scans/)")
    p.add_argument("--out", required=True, metavar="OUT_DIR", help="output folder")
    p.add_argument("--asset", default="default", help="body asset (.npz/.usda/.usdc) or 'default' (default: %(default)s)")
    p.add_argument("--use-landmarks", action="store_true",
                   help="use the landmark files that exist (same discovery as register) as extra constraints, and their "
                   "heels -> head top for the up axis")
    p.add_argument("--units", choices=["auto", "mm", "cm", "m"], default="auto", help="scan units (default: detected from the stature)")
    p.add_argument("--up", choices=["auto", "x", "y", "z", "-x", "-y", "-z"], default="auto",
                   help="scan up axis (default: the longest axis, the sign chosen by the fit)")
    _jobs_args(p, "per-scan jobs")
    p.add_argument("--overwrite", action="store_true", help="replace the outputs of a different earlier run in OUT_DIR")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_fit)


def run_fit(args) -> int:
    from shapemodel.autofit import fit_scans
    from shapemodel.scanfit import FitConfig

    config = FitConfig(units=args.units, up=args.up, use_landmarks=args.use_landmarks)
    with _mapper(args) as mapper:
        run = fit_scans(args.scans, args.out, args.asset, config, mapper, overwrite=args.overwrite,
                        progress=not args.no_progress, log=lambda msg: print(msg, file=sys.stderr))
    s = run.summary
    print(f"fitted {s.fitted} of {s.scans} scans with {run.asset.metadata.get('name', args.asset)}; {s.ok} fitted "
          f"well; outputs in {run.out_dir} (registrations/, landmarks/, measurements.csv)")
    for sid, r in sorted(run.results.items()):
        if r.quality != "ok":
            print(f"FLAGGED  {sid}: {'; '.join(r.problems)}")
    for sid, reason in sorted(run.errors.items()):
        print(f"ERROR    {sid}: {reason}")
    print(f"metrics: {run.files['metrics']}")
    return run.exit_code


# --------------------------------------------------------------------- track
def add_track(sub) -> None:
    p = sub.add_parser(
        "track",
        help="track motion and body shape from calibrated multi-camera silhouettes",
        description="Fit a statbody asset to the person's silhouettes in every camera, frame by frame: background "
        "subtraction (with exposure gain and a shadow test), signed distance fields, contour-generator vertices, "
        "Levenberg-Marquardt over pose and shape with hierarchical shape gating, a front/back and legs hypothesis "
        "test, then (unless --no-refine) a smoothing pass over the whole sequence. SEQ_DIR holds intri.yml/extri.yml (EasyMocap) or a rig.json/"
        "rig.toml, images/<cam>/*.jpg|png or <cam>.mp4 and optionally background/<cam>.jpg; a folder of such "
        "sequences runs them as parallel jobs (OUT_DIR/<name>). Writes OUT_DIR/track.npz, metrics.json, "
        "motion.bvh, motion.usda, stature.png (and overlays/, contour_error.png on request). Exit status 0 "
        "when every sequence was tracked, 1 when some failed, 2 on unusable input.",
    )
    p.add_argument("seq_dir", metavar="SEQ_DIR", help="sequence folder, or a folder of sequence folders")
    p.add_argument("--out", required=True, metavar="OUT_DIR", help="output folder")
    p.add_argument("--asset", default="default", help="body asset (.npz/.usda/.usdc) or 'default' (default: %(default)s)")
    p.add_argument("--rig", metavar="FILE", help="JSON/TOML rig file instead of the sequence's intri.yml/extri.yml")
    p.add_argument("--iterations", type=int, default=5, help="solver iterations per frame (default: %(default)s)")
    p.add_argument("--dof", default="paper", help="DOF preset: paper (22 joint DOF + 6 global), full (adds spine, "
                   "neck, head, ankles) or a comma list of joint names (default: %(default)s)")
    p.add_argument("--no-shape", action="store_true", help="keep the shape at its initial estimate (pose only)")
    p.add_argument("--freeze-shape-after", type=int, metavar="N", help="stop updating the shape after N frames")
    p.add_argument("--recheck-every", type=int, default=4, metavar="N",
                   help="every N frames check the silhouette overlap and, when it got worse, re-search the arms "
                   "(0 = never; 2 recovers 2-camera arms more often at a higher cost per frame, docs/tracking.md; default: %(default)s)")
    p.add_argument("--refine", action=argparse.BooleanOptionalAction, default=True,
                   help="after the last frame, smooth the per-frame fits over the sequence (robust to single bad frames, "
                   "joint limits kept) and pool one shape over it; the files then hold the refined motion and track.npz "
                   "the per-frame fits as raw_*. --no-refine: the per-frame results as a live tracker has them (default: on)")
    p.add_argument("--solver", choices=["lm", "paper"], default="lm",
                   help="lm: Levenberg-Marquardt over pose and shape; paper: LM on pose + Tarumi et al.'s delta b = sum F_j e_j (default: %(default)s)")
    p.add_argument("--distance", choices=["edt", "chamfer", "fmm"], default="chamfer", help="distance transform: exact EDT (OpenCV), its 5x5 chamfer approximation (~2.5x faster, within 0.1 px near the contour) or fast marching (scikit-fmm) (default: %(default)s)")
    p.add_argument("--contour", choices=["silhouette", "levelset"], default="silhouette", help="silhouette outline, or refined by a level set (default: %(default)s)")
    p.add_argument("--background", choices=["auto", "median", "mog2"], default="auto",
                   help="auto: background/<cam>.* images if present, else temporal median; or force an estimate (default: %(default)s)")
    p.add_argument("--cameras", metavar="CAMS", help="comma-separated camera names to use (default: all)")
    p.add_argument("--refresh", type=int, default=2, help="re-select contour vertices every N iterations, 0 = once per frame (default: %(default)s)")
    p.add_argument("--gate-translation-m", type=float, default=0.02, help="no shape update while the global step exceeds this (m) (default: %(default)s)")
    p.add_argument("--gate-rotation-deg", type=float, default=4.0, help="... or the global rotation step this (deg) (default: %(default)s)")
    p.add_argument("--gate-joint-deg", type=float, default=4.0, help="body parts whose joint moves more than this (deg) do not inform the shape (default: %(default)s)")
    p.add_argument("--max-frames", type=_at_least(1), metavar="N", help="track only the first N frames")
    p.add_argument("--fps", type=float, help="capture frame rate for the BVH/USD exports (default: the videos' rate, else 30)")
    p.add_argument("--overlays", action="store_true", help="write OUT_DIR/overlays/<cam>/*.jpg with the model's outline")
    p.add_argument("--compare-no-shape", action="store_true", help="also track without shape estimation (OUT_DIR/no_shape) and plot both contour errors")
    _jobs_args(p, "sequences (when SEQ_DIR holds several)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs in OUT_DIR")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_track)


def run_track(args) -> int:
    from tracking.config import TrackConfig
    from tracking.fit import FitConfig
    from tracking.outputs import TrackFailure
    from tracking.sequence import track

    fit = FitConfig(iterations=args.iterations, solver=args.solver, refresh=args.refresh,
                    gate_translation_m=args.gate_translation_m, gate_rotation_deg=args.gate_rotation_deg,
                    gate_joint_deg=args.gate_joint_deg)
    cams = tuple(c.strip() for c in args.cameras.split(",") if c.strip()) if args.cameras else None
    config = TrackConfig(dof=args.dof, shape=not args.no_shape, distance=args.distance, contour=args.contour,
                         cameras=cams, background=args.background, freeze_shape_after=args.freeze_shape_after,
                         recheck_every=args.recheck_every, refine=args.refine,
                         max_frames=args.max_frames, fps=args.fps, overlays=args.overlays, fit=fit)
    with _mapper(args) as mapper:
        results = track(args.seq_dir, args.out, args.asset, config, rig_file=args.rig, overwrite=args.overwrite,
                        compare_no_shape=args.compare_no_shape, mapper=mapper, progress=not args.no_progress)
    failed = 0
    nan = float("nan")
    for r in results:
        if isinstance(r, TrackFailure):
            failed += 1
            print(f"FAILED   {r.sequence}: {r.error}")
            continue
        if r.shape is None:  # not one frame tracked: the sequence failed, metrics.json says why per frame
            failed += 1
            flags = next((p.flags for p in r.per_frame if p.flags), [])
            print(f"FAILED   {r.sequence}: the person was not found in any of its {r.frames} frames"
                  + (f" (frame 0: {'; '.join(flags[:3])})" if flags else "") + f"; see {r.out_dir}/metrics.json")
            for w in r.warnings:
                print(f"warning: {w}")
            continue
        ce = r.contour_error_px.mean
        line = (f"tracked  {r.sequence}: {r.frames} frames, {r.fps:.1f} fps, contour error "
                f"{ce if ce is not None else nan:.2f} px, stature {r.stature_m if r.stature_m is not None else nan:.3f} m")
        if r.lost_frames:
            line += f", lost frames {len(r.lost_frames)}"
        if r.no_shape is not None:
            ns = r.no_shape.contour_error_px.mean
            line += f"; without shape estimation {ns if ns is not None else nan:.2f} px"
        print(line + f" -> {r.out_dir}")
        for w in r.warnings:
            print(f"warning: {w}")
    return 1 if failed else 0


# --------------------------------------------------------------------- synth
def add_synth(sub) -> None:
    p = sub.add_parser(
        "synth",
        help="simulate test data with ground truth (camera sequences, ...)",
        description="Simulators that make realistic test data with known ground truth from a statbody asset.",
    )
    what = p.add_subparsers(dest="synth_command", metavar="WHAT", required=True, help="what to simulate: scans or sequence")
    for add in (add_synth_sequence, add_synth_scans):
        add(what)
    p.set_defaults(func=run_synth)


def run_synth(args) -> int:
    return int(args.synth_func(args) or 0)


def add_synth_sequence(what) -> None:
    p = what.add_parser(
        "sequence",
        help="render a calibrated multi-camera sequence of the body with known motion and shape",
        description="Render a statbody asset with a random shape (b ~ N(0, I)) and a motion (walk, wave, squat, turn, "
        "circle, hop, kick, cross or a BVH file retargeted onto the asset's skeleton) into calibrated cameras around "
        "it: ray-cast images over a cluttered background with lens distortion, sensor noise and JPEG, empty-scene "
        "backgrounds, true masks, EasyMocap intri.yml/extri.yml, gt.npz and meta.json. --studio adds a placed light "
        "with the body's soft shadow on the floor, exposure and colour drift per camera and frame, a background plate "
        "at another exposure and stronger noise. Deterministic for a seed.",
    )
    p.add_argument("--asset", default="default", help="body asset or 'default' (default: %(default)s)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (new or empty)")
    p.add_argument("--cams", type=int, default=2, help="number of cameras (default: %(default)s)")
    p.add_argument("--frames", type=int, default=60, help="number of frames (default: %(default)s)")
    p.add_argument("--res", default="640x480", help="image size WxH (default: %(default)s)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate (default: %(default)s)")
    p.add_argument("--motion", default="walk", help="walk, wave, squat, turn, circle, hop, kick, cross or a .bvh file "
                   "(default: %(default)s)")
    p.add_argument("--heading", default=None, metavar="DEG|away|towards",
                   help="where the first frame faces: degrees about +Z (0 = -Y), away (the back to the cameras) or towards "
                   "(default: the motion's own)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    p.add_argument("--no-distortion", action="store_true", help="ideal lenses (no distortion)")
    p.add_argument("--studio", action="store_true", help="studio light: a placed light casting the body's shadow on the "
                   "floor, exposure/colour drift per camera and frame, a plate at another exposure, stronger noise")
    p.add_argument("--light", default=None, metavar="X,Y,Z", help="with --studio: the light's position in metres "
                   "(default: random, 2.4-3.2 m up)")
    p.add_argument("--overwrite", action="store_true", help="write into a non-empty DIR, replacing files")
    p.set_defaults(synth_func=run_synth_sequence)


def run_synth_sequence(args) -> int:
    from formats import load_asset
    from tracking.synthetic import SynthConfig, synth_sequence

    try:
        w, h = (int(v) for v in args.res.lower().split("x"))
    except ValueError:
        raise ValueError(f"--res must look like 640x480, got {args.res!r}") from None
    heading = args.heading
    if heading is not None and heading not in ("away", "towards"):
        try:
            heading = float(heading)
        except ValueError:
            raise ValueError(f"--heading must be degrees, away or towards, got {args.heading!r}") from None
    studio = None
    if args.studio or args.light:
        from tracking.studio import StudioConfig

        light = None
        if args.light:
            try:
                light = tuple(float(v) for v in args.light.split(","))
            except ValueError:
                raise ValueError(f"--light must look like 1.5,-2,2.8 (metres), got {args.light!r}") from None
        studio = StudioConfig(light=light)
    config = SynthConfig(cams=args.cams, frames=args.frames, res=(w, h), fps=args.fps, motion=args.motion,
                         seed=args.seed, distortion=not args.no_distortion, heading=heading, studio=studio)
    out = synth_sequence(load_asset(args.asset), args.out, config, overwrite=args.overwrite, progress=True)
    print(f"wrote {out} ({args.cams} cameras, {args.frames} frames)")
    return 0


def add_synth_scans(what) -> None:
    p = what.add_parser(
        "scans",
        help="simulate raw body scans (new dense topology, holes, noise, floaters) with landmarks and ground truth",
        description="Sample bodies from a statbody asset (shape b ~ N(0, I), small posture changes of the neck, "
        "shoulders, elbows and wrists) and make them look like multi-head line-laser scanner output: a new dense "
        "marching-cubes topology, occlusion and grazing-angle holes (soles, crown, armpits, crotch), noise along "
        "the normals, a few floating blobs, a random placement (offset, rotation about the vertical), in the "
        "requested units and up axis. Writes the layout of the statbody dev scans: scans/<id>.ply (binary PLY), "
        "landmarks/<id>.pp and .csv (the asset's landmarks with annotation noise, snapped to the scan), "
        "gt/<id>.npz (the noiseless body in the asset's topology, landmarks, parameters, stature) and "
        "manifest.json. Deterministic for a seed (scan i is the same whatever --n is).",
    )
    p.add_argument("--asset", default="default", help="body asset or 'default' (default: %(default)s)")
    p.add_argument("--n", type=int, default=10, help="number of scans (default: %(default)s)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (new, or without an earlier scan set)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    p.add_argument("--units", choices=["mm", "cm", "m"], default="mm", help="units of the written files (default: %(default)s)")
    p.add_argument("--up", choices=["z", "y"], default="z",
                   help="up axis of the written files; y = +Y up with the subject facing +Z (default: %(default)s)")
    p.add_argument("--vertices", type=int, default=120_000, help="about this many vertices per scan (default: %(default)s)")
    p.add_argument("--noise-mm", type=float, default=0.7, help="sigma of the noise along the normals, mm (default: %(default)s)")
    p.add_argument("--posture-deg", type=float, default=4.0,
                   help="posture variation of each neck/shoulder/elbow/wrist degree of freedom, +- degrees (default: %(default)s)")
    p.add_argument("--landmark-noise-mm", type=float, default=2.5,
                   help="annotation noise sigma per axis before snapping to the scan, mm (default: %(default)s)")
    p.add_argument("--prefix", default="syn", help="scan id prefix: <prefix>000, <prefix>001, ... (default: %(default)s)")
    _jobs_args(p, "scans")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier scan set in DIR")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(synth_func=run_synth_scans)


def run_synth_scans(args) -> int:
    import json as _json
    import os

    from shapemodel.synthetic_scans import ScanSimConfig, simulate_scans

    config = ScanSimConfig(n=args.n, seed=args.seed, units=args.units, up=args.up, vertices=args.vertices,
                           noise_mm=args.noise_mm, posture_deg=args.posture_deg,
                           landmark_noise_mm=args.landmark_noise_mm, prefix=args.prefix)
    workers = args.workers if args.workers is not None else min(os.cpu_count() or 1, config.n)
    with _mapper(args, workers) as mapper:
        path = simulate_scans(args.asset, args.out, config, mapper=mapper, overwrite=args.overwrite,
                              progress=not args.no_progress)
    manifest = _json.loads(path.read_text())
    subjects = manifest["subjects"]
    print(f"wrote {len(subjects)} scans to {path.parent} ({args.units}, {args.up} up): "
          f"{min(s['n_vertices'] for s in subjects)}-{max(s['n_vertices'] for s in subjects)} vertices, statures "
          f"{min(s['stature_mm'] for s in subjects):.0f}-{max(s['stature_mm'] for s in subjects):.0f} mm, "
          f"{sum(s['seconds'] for s in subjects) / len(subjects):.1f} s per scan")
    return 0


# ---------------------------------------------------------------------- view
def add_view(sub) -> None:
    p = sub.add_parser(
        "view",
        help="write a self-contained interactive HTML viewer of an asset (WebGL, opens from file://)",
        description="Write one HTML file that shows the body model in any browser without a server or network: "
        "one slider per shape component (+-3 sigma), pose presets and joint sliders (linear blend skinning in "
        "the page, the same math as the Python model), the skeleton and landmarks, and stature, girths and arm "
        "length updating live.",
    )
    _asset_arg(p)
    p.add_argument("-o", "--out", metavar="OUT", help="output .html (default: <asset name>-viewer.html in the current folder)")
    p.add_argument("--overwrite", action="store_true", help="replace the output file if it exists")
    p.set_defaults(func=run_view)


def run_view(args) -> int:
    from formats import load_asset

    from .viewer import write_viewer

    asset = load_asset(args.asset)
    out = args.out or f"{asset.metadata.get('name', 'body')}-viewer.html"
    path = write_viewer(asset, out, overwrite=args.overwrite)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB); open it in a browser")
    return 0


# --------------------------------------------------------------------- build
def add_build(sub) -> None:
    p = sub.add_parser(
        "build",
        help="build a riggable statistical body asset from a folder of scans (locally or on Dask)",
        description="Register the scans (as `statbody register` does), bring every registration into one rest "
        "posture, fit the shape model (PCA), the joint regressor and the skin weights, evaluate the model and "
        "write OUT_DIR/body.npz and body.usda (asset format v1), registrations/, metrics.json, report/index.html "
        "and build.log. Scans with unusable input or failing registration QA are left out and named. OUT_DIR "
        "appears only when the build has succeeded; an interrupted build resumes from its cache when run again. "
        "Exit status 0 when the asset was built, 2 on unusable input.",
    )
    p.add_argument("scans_dir", metavar="SCANS_DIR", help="folder of scans (or a folder with scans/ and landmarks/)")
    p.add_argument("--out", required=True, metavar="OUT_DIR", help="output folder (refused if it exists, unless --overwrite)")
    n = p.add_mutually_exclusive_group()
    n.add_argument("--components", type=int, metavar="T", help="number of shape components to keep (default: 11)")
    n.add_argument("--variance", type=float, metavar="F", help="keep the fewest components explaining this share of the variance, e.g. 0.95")
    p.add_argument("--name", default="statbody-body", help="asset name (default: %(default)s)")
    p.add_argument("--asset-version", default="1.0.0", metavar="X.Y.Z", help="semantic version of the model (default: %(default)s)")
    p.add_argument("--license", default="CC-BY-4.0", help="license recorded in the asset (default: %(default)s)")
    _registration_args(p, "TOML/JSON landmark scheme; it must include the landmarks the joint rules use (default: the 25 statbody dev landmarks)")
    p.add_argument("--pca", choices=["auto", "exact", "randomized", "incremental"], default="auto",
                   help="PCA solver (default: exact SVD up to 2000 scans, then randomized, incremental when the data exceed 2 GB)")
    p.add_argument("--max-influences", type=int, default=4, metavar="N", help="skin influences per vertex, 1-8 (default: %(default)s)")
    p.add_argument("--usd", choices=["usda", "usdc", "none"], default="usda", help="USD file written beside body.npz (default: %(default)s)")
    p.add_argument("--no-report", action="store_true", help="skip report/ (the figures take a few seconds)")
    p.add_argument("--landmarks", choices=["files", "auto"], default="files",
                   help="files: every scan needs a landmark file; auto: scans without one are landmarked by `statbody fit` "
                   "with --asset (OUT_DIR/autofit/), flagged fits are left out (default: %(default)s)")
    p.add_argument("--asset", default="default", help="with --landmarks auto: the body asset that fits the bare scans (default: %(default)s)")
    p.add_argument("--landmark-correction-scans", type=int, default=40, metavar="N",
                   help="training scans (hand-placed landmarks) fitted by `statbody fit` without them to learn the fit's "
                   "landmark correction, stored in the asset (OUT_DIR/landmark_bias/; 0 = none; default: %(default)s)")
    _jobs_args(p, "per-scan jobs")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT_DIR (its registration cache is reused)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_build)


def run_build(args) -> int:
    from shapemodel.build import BuildConfig, build_model

    config = BuildConfig(registration=_registration_config(args), components=args.components, variance=args.variance,
                         name=args.name, asset_version=args.asset_version, license=args.license,
                         template=_template_choice(args), exclude=tuple(args.exclude), pca_method=args.pca,
                         max_influences=args.max_influences, usd=args.usd, report=not args.no_report,
                         landmarks=args.landmarks, fit_asset=args.asset,
                         landmark_offset_scans=args.landmark_correction_scans)
    with _mapper(args) as mapper:
        result = build_model(args.scans_dir, args.out, config, mapper, overwrite=args.overwrite,
                             progress=not args.no_progress, log=lambda msg: print(msg, file=sys.stderr))
    q = result.quality
    print(f"built {result.files['npz']}: {result.summary.scans_used} scans, {q.components} components "
          f"({100 * q.explained_variance:.2f}% of the variance), max posture drift {q.max_bone_direction_drift_deg:.2f} deg")
    if result.summary.auto_landmarked:
        print(f"auto-landmarked by statbody fit: {', '.join(result.summary.auto_landmarked)}")
    for sid, reason in sorted(result.excluded.items()):
        print(f"LEFT OUT {sid}: {reason}")
    for key in ("usd", "report", "metrics"):
        if key in result.files:
            print(f"{key}: {result.files[key]}")
    return 0


# ---------------------------------------------------------------------- demo
def add_demo(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="run the whole system end to end on simulated data (no data or network needed)",
        description="From the body asset shipped with statbody: simulate raw body scans, build a new body model "
        "from them (registration, PCA, rig, report), export it as npz, USD and glTF, write the interactive "
        "viewer, simulate a calibrated multi-camera sequence, track it with and without shape estimation, and "
        "write OUT_DIR/report/index.html linking everything. Prints a short summary (registration error, "
        "components for 95%% of the variance, tracking speed, contour error, stature error).",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (new or empty)")
    p.add_argument("--scans", type=int, default=12, help="number of simulated scans (default: %(default)s)")
    p.add_argument("--scan-vertices", type=int, default=60_000, metavar="N", help="about this many vertices per scan (default: %(default)s)")
    p.add_argument("--frames", type=int, default=60, help="frames of the simulated sequence (default: %(default)s)")
    p.add_argument("--cams", type=int, default=2, help="cameras of the simulated sequence (default: %(default)s)")
    p.add_argument("--motion", default="walk", help="walk, wave, squat or a .bvh file (default: %(default)s)")
    p.add_argument("--track-asset", choices=["built", "default"], default="built",
                   help="track with the model the demo builds, or with the shipped body (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    p.add_argument("--workers", type=int, default=None, metavar="N", help="local worker processes (default: one per core)")
    p.add_argument("--overwrite", action="store_true", help="write into a non-empty DIR, replacing its files")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (the step lines stay)")
    p.set_defaults(func=run_demo)


def run_demo(args) -> int:
    from .demo import DemoConfig, run_demo as demo, summary_lines

    config = DemoConfig(scans=args.scans, scan_vertices=args.scan_vertices, frames=args.frames, cams=args.cams,
                        motion=args.motion, track_asset=args.track_asset, workers=args.workers, seed=args.seed)
    summary = demo(args.out, config, overwrite=args.overwrite, progress=not args.no_progress)
    print("\n".join(summary_lines(summary)))
    return 0


# ------------------------------------------------------------------ blender-addon
def add_blender_addon(sub) -> None:
    p = sub.add_parser(
        "blender-addon",
        help="write the Blender add-on (extension zip for Blender 4.2+)",
        description="Write the statbody Blender add-on as an extension zip: import a body asset (.npz/.usd) as a mesh "
        "with one shape key per component (-5..+5 sigma) and an armature whose rest joints follow the shape, a "
        "body-shape panel with live measurements, and tracked motion (track.npz, motion.bvh) as keyframes. Install it "
        "in Blender with Edit > Preferences > Get Extensions > Install from Disk (docs/blender.md).",
    )
    p.add_argument("-o", "--out", default="statbody_blender.zip", help="output zip (default: %(default)s)")
    p.add_argument("--overwrite", action="store_true", help="replace the output file if it exists")
    p.set_defaults(func=run_blender_addon)


def run_blender_addon(args) -> int:
    from .blender.package import write_addon_zip

    path = write_addon_zip(args.out, overwrite=args.overwrite)
    print(f"wrote {path}; install it in Blender 4.2+: Edit > Preferences > Get Extensions > Install from Disk")
    return 0


# ---------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="statbody",
        description="Body scans to a statistical, riggable body model (npz + USD + glTF), and multi-camera "
        "silhouette tracking of motion and body shape.",
    )
    parser.add_argument("--version", action="version", version=f"statbody {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in (add_validate, add_info, add_export, add_register, add_fit, add_build, add_track, add_synth, add_view, add_demo,
                add_blender_addon):
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from formats import AssetError, OutputError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (AssetError, OutputError, OSError, ValueError) as exc:  # OSError: files that cannot be read or written
        print(f"statbody {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"statbody {args.command}: interrupted; finished outputs were kept, nothing was left half-written; "
              "run the same command again to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
