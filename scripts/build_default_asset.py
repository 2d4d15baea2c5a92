"""Build the body asset shipped with statbody from the dev scans, with the project's own pipeline.

    python scripts/build_default_asset.py [--scans ../shared/bodyscans/dev] [--out build/default-body]
                                          [--workers 2] [--overwrite]

Runs ``statbody build`` (``shapemodel.build.build_model``) on the raw dev scans (only ``scans/`` and
``landmarks/`` are read, never the ground truth), checks the result (the readers' full validation, size at
most 5 MB), and installs ``body.npz`` as ``formats/data/default_body.npz``, which
``formats.default_asset_path()`` returns. The full build (report, metrics, registrations) stays in --out.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # install into this checkout, not another statbody on the path
MAX_BYTES = 5 * 1024 * 1024


def main() -> int:
    from formats import default_asset_path, load_asset
    from shapemodel.build import BuildConfig, build_model
    from statbody.jobs import make_mapper

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scans", default=str(REPO.parent / "shared" / "bodyscans" / "dev"), help="scan folder (default: %(default)s)")
    ap.add_argument("--out", default=str(REPO / "build" / "default-body"), help="build folder (default: %(default)s)")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (default: %(default)s)")
    ap.add_argument("--components", type=int, default=11, help="shape components (default: %(default)s)")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    args = ap.parse_args()

    config = BuildConfig(components=args.components, name="statbody-default-body", asset_version="1.1.0",
                         license="CC-BY-4.0",
                         description="statbody default body: built with `statbody build` from the 30 statbody dev scans "
                                     "(synthetic MakeHuman-based subjects with scanner holes, noise and posture variation)")
    result = build_model(args.scans, args.out, config, make_mapper(args.workers), overwrite=args.overwrite,
                         log=lambda msg: print(msg, file=sys.stderr))
    npz = result.files["npz"]
    size = npz.stat().st_size
    if size > MAX_BYTES:
        raise SystemExit(f"{npz} is {size / 1e6:.2f} MB, more than the 5 MB a shipped asset may take")
    asset = load_asset(npz)
    target = default_asset_path()
    with tempfile.NamedTemporaryFile(dir=target.parent, suffix=".npz", delete=False) as tmp:
        shutil.copyfile(npz, tmp.name)
    load_asset(tmp.name)  # the copy reads back
    os.chmod(tmp.name, 0o644)
    Path(tmp.name).replace(target)
    print(f"installed {target} ({size / 1e6:.2f} MB): {asset.metadata['name']} {asset.asset_version}, "
          f"{asset.n_vertices} vertices, {asset.n_components} components ({100 * result.quality.explained_variance:.2f}% of "
          f"the variance), {asset.n_joints} joints, from {len(asset.metadata['sources'])} scans; "
          f"report: {result.files.get('report')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
