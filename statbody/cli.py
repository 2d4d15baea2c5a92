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


# ---------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="statbody",
        description="Body scans to a statistical, riggable body model (npz + USD + glTF), and multi-camera "
        "silhouette tracking of motion and body shape.",
    )
    parser.add_argument("--version", action="version", version=f"statbody {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in (add_validate, add_info, add_export, add_register):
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
