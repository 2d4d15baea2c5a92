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


# ---------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="statbody",
        description="Body scans to a statistical, riggable body model (npz + USD + glTF), and multi-camera "
        "silhouette tracking of motion and body shape.",
    )
    parser.add_argument("--version", action="version", version=f"statbody {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in (add_validate, add_info, add_export):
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
