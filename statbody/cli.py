"""The ``statbody`` command line: argument parsing only; each subcommand calls one API function."""

from __future__ import annotations

import argparse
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
    p.add_argument("--reference", metavar="ID", help="scan id to build the template from (default: the scan closest to the Procrustes mean landmark configuration)")
    p.add_argument("--template", metavar="MESH", help="use this template mesh instead of building one (needs --template-landmarks)")
    p.add_argument("--template-landmarks", metavar="FILE", help="landmark file of --template")
    p.add_argument("--template-vertices", type=int, default=3000, metavar="N", help="template size when built from a reference scan (default: %(default)s)")
    p.add_argument("--units", choices=["auto", "mm", "cm", "m"], default="auto", help="scan units (default: detected from the stature)")
    p.add_argument("--up", choices=["auto", "x", "y", "z", "-x", "-y", "-z"], default="auto", help="scan up axis (default: detected from the head-top and heel landmarks)")
    p.add_argument("--landmark-scheme", metavar="FILE", help="TOML/JSON listing the landmark names and which are head top, heels and toes (default: the 25 statbody dev landmarks)")
    p.add_argument("--exclude", nargs="+", default=[], metavar="ID", help="scan ids to leave out")
    p.add_argument("--qa-strict", action="store_true", help="leave out (do not write) scans that miss a QA limit")
    p.add_argument("--workers", type=int, default=None, metavar="N", help="local worker processes (default: one per core; 1 = in this process)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run on a Dask cluster (tcp://HOST:PORT) instead of local processes")
    p.add_argument("--overwrite", action="store_true", help="replace the outputs of a different earlier run in OUT_DIR")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_register)


def run_register(args) -> int:
    from shapemodel.batch import register_dir
    from shapemodel.landmarks import load_scheme
    from shapemodel.registration import RegistrationConfig

    from .jobs import make_mapper

    if args.template and args.reference:
        raise ValueError("give either --reference or --template, not both")
    config = RegistrationConfig(scheme=load_scheme(args.landmark_scheme), units=args.units, up=args.up,
                                template_vertices=args.template_vertices)
    try:
        mapper = make_mapper(args.workers, args.scheduler)
    except ConnectionError as exc:
        raise ValueError(str(exc)) from None
    run = register_dir(args.scans_dir, args.out, config, mapper, reference=args.reference,
                       template_mesh=args.template, template_landmarks=args.template_landmarks,
                       exclude=args.exclude, qa_strict=args.qa_strict, overwrite=args.overwrite,
                       progress=not args.no_progress, log=lambda msg: print(msg, file=sys.stderr))
    s = run.metrics["summary"]
    print(f"registered {s['registered']} of {s['scans']} scans; {s['passed_qa']} passed QA; "
          f"{s['written']} written to {run.out_dir / 'registrations'}; template {run.template.n_vertices} vertices")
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
    p.add_argument("--reference", metavar="ID", help="scan id to build the template from (default: the scan closest to the Procrustes mean landmark configuration)")
    p.add_argument("--template", metavar="MESH", help="use this template mesh instead of building one (needs --template-landmarks)")
    p.add_argument("--template-landmarks", metavar="FILE", help="landmark file of --template")
    p.add_argument("--template-vertices", type=int, default=3000, metavar="N", help="template size when built from a reference scan (default: %(default)s)")
    p.add_argument("--units", choices=["auto", "mm", "cm", "m"], default="auto", help="scan units (default: detected from the stature)")
    p.add_argument("--up", choices=["auto", "x", "y", "z", "-x", "-y", "-z"], default="auto", help="scan up axis (default: detected from the head-top and heel landmarks)")
    p.add_argument("--landmark-scheme", metavar="FILE", help="TOML/JSON landmark scheme; it must include the landmarks the joint rules use (default: the 25 statbody dev landmarks)")
    p.add_argument("--exclude", nargs="+", default=[], metavar="ID", help="scan ids to leave out")
    p.add_argument("--pca", choices=["auto", "exact", "randomized", "incremental"], default="auto",
                   help="PCA solver (default: exact SVD up to 2000 scans, then randomized, incremental when the data exceed 2 GB)")
    p.add_argument("--max-influences", type=int, default=4, metavar="N", help="skin influences per vertex, 1-8 (default: %(default)s)")
    p.add_argument("--usd", choices=["usda", "usdc", "none"], default="usda", help="USD file written beside body.npz (default: %(default)s)")
    p.add_argument("--no-report", action="store_true", help="skip report/ (the figures take a few seconds)")
    p.add_argument("--workers", type=int, default=None, metavar="N", help="local worker processes (default: one per core; 1 = in this process)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run the per-scan jobs on a Dask cluster (tcp://HOST:PORT) instead of local processes")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT_DIR (its registration cache is reused)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_build)


def run_build(args) -> int:
    from shapemodel.build import BuildConfig, build_model
    from shapemodel.landmarks import load_scheme
    from shapemodel.registration import RegistrationConfig

    from .jobs import make_mapper

    if args.template and args.reference:
        raise ValueError("give either --reference or --template, not both")
    registration = RegistrationConfig(scheme=load_scheme(args.landmark_scheme), units=args.units, up=args.up,
                                      template_vertices=args.template_vertices)
    config = BuildConfig(registration=registration, components=args.components, variance=args.variance,
                         name=args.name, asset_version=args.asset_version, license=args.license,
                         reference=args.reference, template_mesh=args.template, template_landmarks=args.template_landmarks,
                         exclude=tuple(args.exclude), pca_method=args.pca, max_influences=args.max_influences,
                         usd=args.usd, report=not args.no_report)
    try:
        mapper = make_mapper(args.workers, args.scheduler)
    except ConnectionError as exc:
        raise ValueError(str(exc)) from None
    try:
        result = build_model(args.scans_dir, args.out, config, mapper, overwrite=args.overwrite,
                             progress=not args.no_progress, log=lambda msg: print(msg, file=sys.stderr))
    finally:
        client = getattr(mapper, "client", None)
        if client is not None:
            client.close()
    q = result.metrics["quality"]
    s = result.metrics["summary"]
    print(f"built {result.files['npz']}: {s['scans_used']} scans, {q['components']} components "
          f"({100 * q['explained_variance']:.2f}% of the variance), max posture drift {q['max_bone_direction_drift_deg']:.2f} deg")
    for sid, reason in sorted(result.excluded.items()):
        print(f"LEFT OUT {sid}: {reason}")
    for key in ("usd", "report", "metrics"):
        if key in result.files:
            print(f"{key}: {result.files[key]}")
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
    for add in (add_validate, add_info, add_export, add_register, add_build):
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from formats import AssetError, OutputError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (AssetError, OutputError, FileNotFoundError, ValueError) as exc:
        print(f"statbody {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"statbody {args.command}: interrupted; finished outputs were kept, nothing was left half-written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
