"""The refinement pass's smoothing against the truth, for several settings, on finished tracking runs (the
measurement behind ``TrackConfig.refine_cutoff_hz`` / ``refine_outlier``).

Reads the runs of ``scripts/eval_tracking_suite.py`` (``OUT/runs/<label>/<mode>/<case>/``: the per-frame
fits ``raw_*`` of ``track.npz`` and the frames' status in ``metrics.json``) with their sequences'
``gt.npz``, refines the per-frame fits again with each setting (cut-off, outlier scale, the heading
excursions' turn rate) (``tracking.refine.refine``; the shape is
left per frame here, so only the smoothing is compared) and prints per set (camera count x plain/studio)
the exact joint error (mean over frames, averaged over the sequences; the worst sequence; the mean 95th
percentile, and how many sequences have a 95th percentile above twice their own mean), swapped, limb-swapped
and mirrored-swing frames, and the refinement's CPU ms per frame (mean, max).

Usage:
    python scripts/eval_refine.py [--out /tmp/statbody-suite] [--label default] [--mode shape]
                                  [--cutoffs 2,3,4,6,8] [--outliers 2.5] [--max-turn-dps 1200,inf] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from formats import load_asset  # noqa: E402
from tracking.accuracy import joint_accuracy  # noqa: E402
from tracking.body import BodyModel  # noqa: E402
from tracking.cameras import estimate_up, load_calibration  # noqa: E402
from tracking.config import TrackConfig  # noqa: E402
from tracking.orientation import rest_forward  # noqa: E402
from tracking.refine import refine  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="/tmp/statbody-suite", help="the suite's folder")
    ap.add_argument("--label", default="default")
    ap.add_argument("--mode", default="shape")
    ap.add_argument("--cutoffs", default="2,3,4,6,8", help="refine_cutoff_hz values (Hz)")
    ap.add_argument("--outliers", default="2.5", help="refine_outlier values")
    ap.add_argument("--max-turn-dps", default=str(TrackConfig.refine_max_turn_dps),
                    help="refine_max_turn_dps values (deg/s; inf = no heading excursions left out)")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    root = Path(args.out)
    runs = sorted((root / "runs" / args.label / args.mode).iterdir())
    settings = [(c, o, t) for c in (float(v) for v in args.cutoffs.split(",")) for o in (float(v) for v in args.outliers.split(","))
                for t in (float(v) for v in args.max_turn_dps.split(","))]
    asset = load_asset("default")
    models = {}
    rows = {}
    for run in runs:
        seq = root / "sequences" / run.name
        tr = np.load(run / "track.npz", allow_pickle=False)
        if "raw_joints" not in tr.files:
            continue
        metrics = json.loads((run / "metrics.json").read_text())
        gt = np.load(seq / "gt.npz", allow_pickle=False)
        dof = metrics["config"]["dof"]
        model = models.setdefault(dof, BodyModel(asset, dof))
        L = model.layout
        raw = np.concatenate([tr["raw_translation"], tr["raw_rotation"], tr["raw_joint_angles"], tr["raw_shape"]], axis=1)
        raw[~tr["tracked"]] = np.nan
        status = [p["status"] for p in metrics["per_frame"]]
        up = estimate_up(list(load_calibration(seq).values()))
        fps = float(tr["capture_fps"])
        key = f"{run.name.split('-')[0][1:]}cam-{run.name.rsplit('-', 1)[1]}"

        def measure(params):
            joints = np.stack([model.kinematics(p).pos for p in np.nan_to_num(params)])
            acc = joint_accuracy(joints, asset.joint_names, gt["joints"], gt["joint_names"], "exact")
            return acc.mean_mm, acc.p95_mm, acc.swapped_frames, acc.limb_swapped_frames, acc.swing_mirrored_frames

        row = {"per_frame_fits": measure(raw)}
        for c, o, t in settings:
            out = refine(model, raw, status, np.zeros((len(status), L.n_shape, L.n_shape)), fps, up, rest_forward(model),
                         cutoff_hz=c, outlier=o, iterations=3, max_turn_dps=t, max_excursion_s=TrackConfig.refine_excursion_s)
            row[f"{c:g} Hz / {o:g} / {t:g}"] = measure(out.params) + (1000.0 * out.seconds / len(status),)
        rows.setdefault(key, []).append(row)
    report = {}
    for key, rs in sorted(rows.items()):
        report[key] = {}
        for name in rs[0]:
            v = np.array([r[name][:5] for r in rs])
            entry = {"sequences": len(rs), "joint_error_mm_mean": float(v[:, 0].mean()), "joint_error_mm_worst": float(v[:, 0].max()),
                     "joint_error_mm_p95_mean": float(v[:, 1].mean()), "swapped_frames": int(v[:, 2].sum()),
                     "limb_swapped_frames": int(v[:, 3].sum()), "swing_mirrored_frames": int(v[:, 4].sum()),
                     "sequences_p95_over_2x_mean": int(np.sum(v[:, 1] > 2.0 * v[:, 0]))}
            if len(rs[0][name]) > 5:
                ms = np.array([r[name][5] for r in rs])
                entry.update(ms_per_frame_mean=float(ms.mean()), ms_per_frame_max=float(ms.max()))
            report[key][name] = entry
            print(f"{key:14s} {name:16s} joints {entry['joint_error_mm_mean']:6.2f} mm (worst {entry['joint_error_mm_worst']:6.1f}, "
                  f"p95 {entry['joint_error_mm_p95_mean']:6.1f}, over 2x mean {entry['sequences_p95_over_2x_mean']:2d}) swapped {entry['swapped_frames']:3d} "
                  f"limb {entry['limb_swapped_frames']:3d} mirrored {entry['swing_mirrored_frames']:3d}"
                  + (f" | {entry['ms_per_frame_mean']:.3f} ms/frame (max {entry['ms_per_frame_max']:.3f})" if "ms_per_frame_mean" in entry else ""),
                  flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
