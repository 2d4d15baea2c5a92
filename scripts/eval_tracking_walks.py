"""Recovery of known pose and shape on simulated walks (the measurement behind the bounds of
``tests/test_tracking_sequences.py::test_recovers_known_pose_and_shape``).

Renders the shipped (or given) asset walking with a random shape (``tracking.synthetic``), tracks it with
``statbody track``'s defaults, and prints per walk the errors of ``tracking.synthetic.recovery_errors``
over the second half: mean and worst limb-bone direction (deg), worst elbow/knee flexion (deg), worst
hip/knee DOF (deg), posed vertices (mm), stature (mm), and the tracker's fps.

Usage:
    python scripts/eval_tracking_walks.py [--asset default] [--walks 2:31,2:7,2:13,2:44,4:22,4:9,4:5]
                                          [--frames 36] [--json FILE] [KEY=VALUE ...]
``--walks`` lists camera-count:seed pairs; 4-camera walks use 30 frames (as the test). Extra KEY=VALUE
pairs override TrackConfig fields (``fit.NAME`` for FitConfig), as in ``scripts/eval_tracking.py``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from formats import load_asset  # noqa: E402
from tracking.fit import FitConfig  # noqa: E402
from tracking.config import TrackConfig  # noqa: E402
from tracking.sequence import track_sequence  # noqa: E402
from tracking.synthetic import SynthConfig, recovery_errors, synth_sequence  # noqa: E402

sys.path.insert(0, str(REPO / "scripts"))
from eval_tracking import parse_overrides  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--asset", default="default")
    ap.add_argument("--walks", default="2:31,2:7,2:13,2:44,4:22,4:9,4:5", help="camera-count:seed pairs")
    ap.add_argument("--frames", type=int, default=36, help="frames of the 2-camera walks (4 cameras: 30)")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("overrides", nargs="*", help="TrackConfig / fit.FitConfig overrides")
    args = ap.parse_args(argv)
    track_over, fit_over = parse_overrides(args.overrides)
    asset = load_asset(args.asset)
    config = dataclasses.replace(TrackConfig(fit=dataclasses.replace(FitConfig(), **fit_over)), **track_over)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for item in args.walks.split(","):
            cams, seed = (int(v) for v in item.split(":"))
            frames = args.frames if cams < 4 else 30
            seq = synth_sequence(asset, Path(tmp) / f"seq{cams}_{seed}", SynthConfig(cams=cams, frames=frames, seed=seed, motion="walk"))
            out = Path(tmp) / f"out{cams}_{seed}"
            summary = track_sequence(seq, out, asset, config, overwrite=True, progress=False)
            tr = np.load(out / "track.npz", allow_pickle=False)
            bones, flex, dof_err, b_err, v_err, st = recovery_errors(asset, seq, tr)
            r = {"cams": cams, "seed": seed, "bone_mean_deg": float(np.mean(list(bones.values()))),
                 "bone_max_deg": float(max(bones.values())), "flex_max_deg": float(max(flex.values())),
                 "hip_knee_max_deg": float(max(dof_err[n] for n in ("hip_l.x", "hip_r.x", "knee_l.x", "knee_r.x"))),
                 "vertex_mm": float(v_err), "stature_mm": float(st), "shape_err_sigma": [float(v) for v in b_err],
                 "fps": summary.fps}
            results.append(r)
            print(f"{cams} cameras, seed {seed:3d}: bone mean {r['bone_mean_deg']:.2f} deg, worst {r['bone_max_deg']:.2f} | "
                  f"flexion worst {r['flex_max_deg']:.2f} | hip/knee worst {r['hip_knee_max_deg']:.2f} | vertices "
                  f"{v_err:.1f} mm | stature {st:.1f} mm | {r['fps']:.1f} fps", flush=True)
    for key in ("bone_mean_deg", "bone_max_deg", "flex_max_deg"):
        v = [r[key] for r in results]
        print(f"{key}: {min(v):.2f} - {max(v):.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
