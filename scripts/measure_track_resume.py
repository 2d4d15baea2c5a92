"""What an interrupted ``statbody track`` leaves behind, and what the same command run again does.

For each signal (SIGKILL, SIGINT) and each moment (in the frame loop, while writing the outputs) this runs
``statbody track SEQ --out OUT`` as a subprocess, sends the signal, lists OUT (visible outputs, statbody's
temporary files and staging folder, the run marker), then runs the same command again and checks: its exit
status, that it needed no --overwrite, that every output is there and complete, and that ``track.npz`` equals
the one of an uninterrupted run (array by array). Times are wall-clock seconds of whole commands (start-up
included), uninterrupted and rerun side by side on the same machine.

    python scripts/measure_track_resume.py [--frames 60] [--res 320x240] [--trials 2] [--out report.json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

OUTPUTS = ("track.npz", "metrics.json", "motion.bvh", "motion.usda", "stature.png")
STAGE = ".statbody-partial"


def run(argv: list[str]) -> tuple[int, str, str, float]:
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "statbody.cli", *argv], capture_output=True, text=True)
    return p.returncode, p.stdout, p.stderr, time.perf_counter() - t0


def interrupt(argv: list[str], sig: int, out: Path, moment: str, loop_delay_s: float) -> tuple[int, str, bool]:
    """Start the command, wait for ``moment`` (frames: the staging folder exists, plus ``loop_delay_s``;
    writing: the staging folder holds track.npz), send ``sig``. Returns (exit status, stderr, whether the
    signal arrived while the command was still running)."""
    proc = subprocess.Popen([sys.executable, "-m", "statbody.cli", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    stage = out / STAGE
    while proc.poll() is None:
        if moment == "frames" and stage.is_dir():
            time.sleep(loop_delay_s)
            break
        if moment == "writing" and (stage / "track.npz").is_file():
            break
        time.sleep(0.002)
    running = proc.poll() is None
    if running:
        proc.send_signal(sig)
    _, err = proc.communicate()
    return proc.returncode, err, running


def leftovers(out: Path) -> dict:
    names = sorted(p.name for p in out.iterdir()) if out.exists() else []
    partial = [str(p.relative_to(out)) for p in out.rglob("*") if ".partial-" in p.name or p.name == STAGE] if out.exists() else []
    marker = out / ".statbody-track.json"
    return {"visible_outputs": [n for n in names if n in OUTPUTS], "statbody_temporary": partial,
            "marker": json.loads(marker.read_text())["state"] if marker.is_file() else None}


def same_npz(a: Path, b: Path) -> bool:
    with np.load(a) as za, np.load(b) as zb:
        return set(za.files) == set(zb.files) and all(np.array_equal(za[k], zb[k]) for k in za.files)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--res", default="320x240")
    ap.add_argument("--trials", type=int, default=2)
    ap.add_argument("--loop-delay", type=float, default=0.5, help="seconds after the staging folder appears")
    ap.add_argument("--out", help="write the report as JSON here")
    args = ap.parse_args()

    root = Path(tempfile.mkdtemp(prefix="statbody-resume-"))
    seq = root / "seq"
    code, _, err, _ = run(["synth", "sequence", "--out", str(seq), "--frames", str(args.frames), "--res", args.res,
                           "--seed", "4"])
    assert code == 0, err
    reference = root / "reference"
    code, stdout, err, t_ref = run(["track", str(seq), "--out", str(reference), "--no-progress"])
    assert code == 0, err
    fps = json.loads((reference / "metrics.json").read_text())["fps"]
    print(f"uninterrupted: {t_ref:.1f} s for the whole command ({args.frames} frames, tracker {fps:.0f} fps)")
    trials = []
    for sig in (signal.SIGKILL, signal.SIGINT):
        for moment in ("frames", "writing"):
            for trial in range(args.trials):
                out = root / f"{sig.name}-{moment}-{trial}"
                argv = ["track", str(seq), "--out", str(out), "--no-progress"]
                code, err, running = interrupt(argv, sig, out, moment, args.loop_delay)
                left = leftovers(out)
                code2, stdout2, err2, t2 = run(argv)
                complete = all((out / n).is_file() for n in OUTPUTS)
                row = {
                    "signal": sig.name, "moment": moment, "trial": trial, "signal_arrived_while_running": running,
                    "exit_status": code, "traceback": "Traceback" in err, "left_behind": left,
                    "rerun_exit_status": code2, "rerun_needed_overwrite": "--overwrite" in err2,
                    "rerun_said_resumed": "interrupted earlier" in stdout2,
                    "rerun_outputs_complete": complete,
                    "rerun_track_npz_equals_uninterrupted": complete and same_npz(out / "track.npz", reference / "track.npz"),
                    "rerun_temporary_left": leftovers(out)["statbody_temporary"],
                    "rerun_marker": leftovers(out)["marker"],
                    "rerun_s": round(t2, 2), "rerun_over_uninterrupted": round(t2 / t_ref, 2),
                }
                trials.append(row)
                print(f"{sig.name:7s} {moment:7s} #{trial}: exit {code}{' (traceback!)' if row['traceback'] else ''}, "
                      f"left {left['visible_outputs'] or 'no outputs'}, temporary {left['statbody_temporary'] or 'none'}, "
                      f"marker {left['marker']}; rerun exit {code2}, complete {complete}, same track.npz "
                      f"{row['rerun_track_npz_equals_uninterrupted']}, said resumed {row['rerun_said_resumed']}, "
                      f"{t2:.1f} s ({row['rerun_over_uninterrupted']:.2f}x uninterrupted)")
    again = root / "reference-again"  # the uninterrupted command once more, to show the machine's noise
    code, _, err, t_again = run(["track", str(seq), "--out", str(again), "--no-progress"])
    assert code == 0, err
    print(f"uninterrupted again: {t_again:.1f} s; same track.npz {same_npz(again / 'track.npz', reference / 'track.npz')}")
    report = {"frames": args.frames, "res": args.res, "uninterrupted_s": round(t_ref, 2),
              "uninterrupted_again_s": round(t_again, 2), "tracker_fps": fps,
              "frame_loop_share_of_command": round(args.frames / fps / t_ref, 3), "trials": trials}
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=1))
    shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
