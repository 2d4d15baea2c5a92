"""The tracking loop: a calibrated multi-camera sequence -> per-frame pose and shape, metrics, exports.

Per frame (``Tracker.process``): the observation (``observe``: silhouettes by background subtraction, one
signed distance field per camera), a prediction from the previous frames (constant velocity), then
``Fitter.fit``, every few frames the arm check (``arms.recheck_arms``), then the front/back hypothesis test
(``orientation.Orientation``: the depth reflection of the fit, tested at every start and every few frames
and tracked beside the fit while the two explain the silhouettes about equally). The first frame (and
any frame after the person was lost) is found by ``initialise.initialise``. The shape converges over the sequence
(its information accumulates, ``ShapeMemory``) and can be frozen after N frames.

After the last frame, unless ``TrackConfig.refine`` is off, the offline refinement (``refine.refine``:
the per-frame fits smoothed over the sequence, one shape for all of it) gives what the files hold.
Outputs in ``out_dir`` (``outputs.write_outputs``): ``track.npz``, ``metrics.json``, ``motion.bvh``,
``motion.usda``, optional ``overlays/<cam>/*.jpg``, ``stature.png`` and, when the run without shape
estimation is done too, ``contour_error.png``. They are written into a hidden staging folder and moved into
``out_dir`` when complete, ``metrics.json`` last (``formats.outdir``), so a run that fails or is killed
leaves none of them half-written. ``out_dir`` is claimed by a run marker: outputs of another run are
replaced only with ``overwrite`` (files statbody did not write are kept), while the same command run again
after an interruption starts over from frame 0 without ``overwrite`` (the tracker runs at tens of frames
per second, so there is nothing worth checkpointing).
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

from formats import BodyAsset, load_asset
from formats.atomic import OutputError, write_json
from formats.jobs import Mapper, serial_map
from formats.outdir import claim, publish, staging_folder, unstaged

from .arms import half_masks, recheck_arms, silhouette_mismatch
from .body import BodyModel, dof_set, stature
from .cameras import CalibrationError, estimate_up
from .config import TrackConfig
from .fit import Fitter, FitResult, ShapeMemory
from .initialise import initialise
from .observe import PredictedBody, clocks, observe, record_time
from .orientation import Orientation, OrientationRecord
from .outputs import (OWNED_OUTPUTS, FrameRecord, NoShapeComparison, TrackFailure, TrackLog, TrackSummary, capture_fps,
                      num, plot_comparison, write_outputs, write_overlays)
from .refine import refine
from .rig import Rig, open_rig
from .silhouette import Silhouette
from .unseen import legs_unseen


@dataclass
class FrameResult:
    """One processed frame: status (tracked | initialised | poor | lost), parameters (P,) or None,
    the fit (None when lost), flags, stage timings (ms), the silhouettes (one per camera or None), the
    orientation record and earlier frames to rewrite (frame -> parameters (P,): a rival hypothesis
    that won, ``orientation.Orientation``)."""

    status: str
    params: np.ndarray | None
    fit: FitResult | None
    flags: list[str]
    timings: dict[str, float]
    silhouettes: list[Silhouette | None]
    orientation: OrientationRecord
    rewrite: dict[int, np.ndarray]


class Tracker:
    """The per-frame state machine: observe, predict, fit (or initialise), test the orientation, flag.

    Re-initialisation cannot loop: after ``reinit_after`` poor frames in a row the start search runs
    and competes with the frame's tracked fit (the one that explains the silhouettes better is kept),
    and each attempt that leaves the track still poor doubles the poor streak the next attempt needs
    (up to ``reinit_backoff_max``), so a sequence whose silhouettes stay hard to explain (a shadow
    segmented as person) costs a few searches, not one per frame."""

    def __init__(self, asset: BodyAsset, rig: Rig, config: TrackConfig):
        self.asset = asset
        self.rig = rig
        self.config = config
        self.cams = rig.cameras
        self.up = estimate_up(self.cams)
        self.model = BodyModel(asset, config.dof)
        self.fitter = Fitter(self.model, config.fit)
        self.orientation = Orientation(self.fitter, self.cams, self.up, config)
        self.memory = ShapeMemory.empty(self.model.n_shape, config.shape_memory)
        self.x = self.prev = self.shape_est = None
        self.bad_streak = 0
        self.reinit_streak = config.reinit_after  # poor frames in a row that trigger the next re-initialisation
        self.need_init = True
        self.lost = False  # the person was lost since the last fit (the next start does not compete)
        self.frame = 0
        self.rois: dict[str, tuple[int, int, int, int]] = {}  # camera -> where to look for the person next
        self.mismatch: collections.deque = collections.deque(maxlen=8)  # silhouette mismatch of recent rechecks
        self.unseen: dict[int, float] = {}  # cameras whose silhouette lacked the legs at the last frame (tracking.unseen)

    def process(self, images: dict, flags: list | None = None) -> FrameResult:
        """Track one frame from its images (camera name -> (H, W, 3) uint8 or None)."""
        config = self.config
        L = self.model.layout
        flags = list(flags or [])
        timings = {}
        t1 = clocks()
        expected = None if self.need_init or self.x is None else PredictedBody(self.fitter, self._prediction(), self.cams)
        views, sils, obs_flags = observe(images, self.rig, config, timings, self.rois, expected)
        flags += obs_flags
        m = config.roi_margin_px
        self.rois = {c.name: (s.bbox[0] - m, s.bbox[1] - m, s.bbox[2] + m, s.bbox[3] + m)
                     for c, s in zip(self.cams, sils) if m > 0 and s is not None and not s.empty}
        t2 = clocks()
        f = self.frame
        self.frame += 1
        shape_on = config.shape and (config.freeze_shape_after is None or f < config.freeze_shape_after)
        memory = self.memory if shape_on else None
        status, res, turn = "tracked", None, None
        if all(v.field is None for v in views):
            status = "lost"
            flags.append("no camera sees the person; frame marked lost")
        elif self.need_init or self.x is None:
            status, res, turn = self._start(f, views, sils, memory, shape_on, flags)
        else:
            res, turn = self._follow(f, views, sils, memory, shape_on, flags)
        if status == "lost":
            self.need_init = self.lost = True
            self.orientation.drop()
        t3 = clocks()
        record_time(timings, "fit", t3 - t2)
        record_time(timings, "total", t3 - t1)
        if res is not None:
            self.x = res.params
            self.need_init = self.lost = False
            if shape_on and res.shape_info is not None:
                self.memory.update(self.x[L.shape], res.shape_info)
            self.shape_est = self.x[L.shape].copy()
            mean_err = float(np.nanmean(res.contour_error)) if np.isfinite(res.contour_error).any() else math.inf
            if mean_err > config.lost_px:
                self.bad_streak += 1
                flags.append(f"contour error {mean_err:.2f} px exceeds {config.lost_px:g} px")
                status = "poor"
                if self.bad_streak >= self.reinit_streak:
                    self.need_init = True
                    flags.append("re-initialising at the next frame")
            else:
                self.bad_streak = 0
                self.reinit_streak = config.reinit_after
        return FrameResult(status, None if self.x is None else self.x.copy(), res, flags, timings, sils,
                           turn.record if turn is not None else OrientationRecord(), turn.rewrite if turn is not None else {})

    def _start(self, f: int, views, sils, memory, shape_on: bool, flags: list):
        """(status, fit, orientation turn) of a frame that (re-)initialises. A re-initialisation of a
        track that went poor competes with the frame's tracked fit and backs off (class docstring)."""
        config = self.config
        res = initialise(self.fitter, self.model, views, sils, self.cams, self.up, self.shape_est, config, memory)
        if res is None:
            flags.append("the silhouettes do not intersect in 3D (no visual hull); frame marked lost")
            return "lost", None, None
        if self.x is not None and not self.lost:  # the track went poor: the search must beat following it
            self.bad_streak = 0
            self.reinit_streak = min(2 * self.reinit_streak, config.reinit_backoff_max)
            masks = half_masks(sils)
            noted: list[str] = []  # the followed fit's flags, reported only if it is kept
            followed, turn = self._follow(f, views, sils, memory, shape_on, noted)
            if silhouette_mismatch(self.fitter, followed.params, self.cams, masks) <= \
                    silhouette_mismatch(self.fitter, res.params, self.cams, masks):
                flags += noted
                flags.append("the re-initialisation did not explain the silhouettes better; kept the track")
                return "tracked", followed, turn
        turn = self.orientation.start(f, views, sils, res)
        self.unseen = legs_unseen(self.fitter, turn.res.params, self.cams, sils) if shape_on and config.legs_unseen else {}
        self.mismatch.clear()
        self.mismatch.append(turn.score)
        self.prev = turn.res.params
        return "initialised", turn.res, turn

    def _prediction(self) -> np.ndarray:
        """(P,) the parameters predicted for the next frame: the last fit moved on by ``config.velocity`` x
        its last change of pose, within the fitter's bounds."""
        pred = self.x.copy()
        if self.prev is not None:
            L = self.model.layout
            pred[L.pose] += self.config.velocity * (self.x[L.pose] - self.prev[L.pose])
        return np.clip(pred, self.fitter.lower, self.fitter.upper)

    def _follow(self, f: int, views, sils, memory, shape_on: bool, flags: list):
        """(fit, orientation turn) of a tracked frame: predict, fit, every few frames the arm check, then
        the orientation step (which may switch the track to its depth reflection); ``flags`` gets a line per
        camera whose leg contours were left out (``tracking.unseen``)."""
        config, fitter = self.config, self.fitter
        pred = self._prediction()
        unseen = legs_unseen(fitter, pred, self.cams, sils) if shape_on and config.legs_unseen else {}
        # left out only when that camera lacked them at the previous frame too: a prediction a few cm off
        # for one frame is not a silhouette without legs
        left_out = {c: y for c, y in unseen.items() if c in self.unseen}
        res = fitter.fit(views, pred, memory, shape=shape_on, legs_unseen=left_out)
        self.unseen = unseen
        flags += [f"{self.cams[c].name}: the silhouette lacks the legs below row {y:.0f}; their contours there were "
                  "left out" for c, y in left_out.items()]
        checked = config.recheck_every and f % config.recheck_every == 0
        rose = False
        if checked:
            res, rose = recheck_arms(fitter, self.model, views, sils, self.cams, res, memory, shape_on, self.mismatch,
                               config.recheck_rise, config.recheck_iterations, config.recheck_screen, config.recheck_outside)
        turn = self.orientation.step(f, views, sils, res, self.mismatch[-1] if checked else None, self.x, rose)
        self.prev = self.x
        if turn.prev is not None:  # the track switched to its depth reflection
            self.prev = turn.prev
            self.mismatch.clear()
            self.mismatch.append(turn.score)
        return turn.res, turn


# ------------------------------------------------------------------ one sequence
def track_sequence(seq_dir: str | Path, out_dir: str | Path, asset: BodyAsset | str | Path | None = "default",
                   config: TrackConfig = TrackConfig(), *, rig_file: str | Path | None = None, overwrite: bool = False,
                   progress: bool = True, compare_no_shape: bool = False) -> TrackSummary:
    """Track one sequence folder; writes the outputs into ``out_dir`` and returns its summary.

    With ``compare_no_shape`` the sequence is tracked a second time without shape estimation into
    ``out_dir/no_shape`` and ``contour_error.png`` compares the two.
    """
    seq_dir, out_dir = Path(seq_dir), Path(out_dir)
    check_sequence_dir(seq_dir)
    asset = asset if isinstance(asset, BodyAsset) else load_asset(asset)
    dof_set(asset, config.dof)  # a bad --dof is refused before anything is written
    identity = {"sequence": str(seq_dir.absolute()), "asset": asset.metadata.get("checksum"),
                "rig": None if rig_file is None else str(Path(rig_file).absolute()),
                "config": json.loads(json.dumps(dataclasses.asdict(config), default=str)),
                "compare_no_shape": compare_no_shape}
    run = claim(out_dir, "track", identity, OWNED_OUTPUTS, overwrite)
    try:
        with threadpool_limits(limits=1):  # one core per sequence: BLAS threads only slow these small products down
            summary = _track(seq_dir, out_dir, asset, config, rig_file, True, progress)
            if compare_no_shape:
                other = _track(seq_dir, out_dir / "no_shape", asset,
                               dataclasses.replace(config, shape=False, overlays=False), rig_file, True, progress)
                plot_comparison(out_dir / "contour_error.png", summary, other, True)
                summary.no_shape = NoShapeComparison(other.fps, other.stature_m, other.contour_error_px)
                write_json(out_dir / "metrics.json", summary.to_json(), overwrite=True)
    except OutputError as exc:  # a disk that filled up, say: named as the output the user knows
        run.abandon()
        raise unstaged(exc) from None
    except BaseException:  # failed or interrupted: no staging folder or temporary file stays behind
        run.abandon()
        raise
    run.finish()
    if run.resumed:
        summary.warnings.append(f"{out_dir} held this same run, interrupted earlier; it was tracked again from frame 0"
                                + (f" (removed what it left: {', '.join(run.removed)})" if run.removed else ""))
    return summary


def check_sequence_dir(seq_dir: Path) -> None:
    """FileNotFoundError / NotADirectoryError naming a sequence folder that is missing or a file."""
    if seq_dir.is_file():
        raise NotADirectoryError(f"sequence folder {seq_dir} is a file, expected a folder")
    if not seq_dir.is_dir():
        raise FileNotFoundError(f"sequence folder {seq_dir} not found")


def _track(seq_dir: Path, out_dir: Path, asset: BodyAsset, config: TrackConfig, rig_file, overwrite: bool,
           progress: bool) -> TrackSummary:
    """The frame loop over one sequence, then its outputs."""
    cv2.setNumThreads(1)  # one core per sequence; run sequences in parallel for more
    stage = staging_folder(out_dir)  # the outputs are written here, then moved into out_dir
    rig = open_rig(seq_dir, config, rig_file)
    cams = rig.cameras
    tracker = Tracker(asset, rig, config)
    model = tracker.model
    n_frames = rig.frames.count if config.max_frames is None else min(rig.frames.count, config.max_frames)
    if n_frames == 0:
        raise ValueError(f"{seq_dir}: the cameras have no frames")
    log = TrackLog(np.full((n_frames, model.n_params), np.nan), np.full((n_frames, len(cams)), np.nan),
                   np.zeros(n_frames, dtype=bool), np.zeros((n_frames, model.n_shape, model.n_shape)))
    overlay_dir = stage / "overlays"
    iterator = range(n_frames)
    if progress and n_frames > 1:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc=f"track {seq_dir.name}", unit="frame")
    for f in iterator:
        t0 = time.perf_counter()
        images, flags = rig.frames.read(f)
        decode = 1e3 * (time.perf_counter() - t0)
        fr = tracker.process(images, flags)
        fr.timings["decode"] = decode
        res = fr.fit
        if res is not None:
            log.contour_error[f] = res.contour_error
            if res.shape_info is not None:  # the shape's information so far (this frame's and the memory's)
                log.shape_info[f] = tracker.memory.info
        log.lost[f] = fr.status == "lost"
        if fr.params is not None:
            log.params[f] = fr.params
        for k, p in fr.rewrite.items():  # a rival orientation won: its fits replace the earlier frames'
            log.params[k] = p
            log.frames[k].orientation["decision"] = "rewritten"
        if config.overlays and res is not None:
            verts = model.evaluate(res.params).vertices
            write_overlays(overlay_dir, f, images, cams, fr.silhouettes, verts, model, overwrite)
        err = log.contour_error[f]
        log.frames.append(FrameRecord(
            frame=f, status=fr.status,
            contour_error_px={c.name: num(err[i]) for i, c in enumerate(cams)},
            contour_error_mean_px=num(np.nanmean(err)) if np.isfinite(err).any() else None,
            points={c.name: int(res.points[i]) for i, c in enumerate(cams)} if res is not None else None,
            stature_m=num(stature(asset, fr.params[model.layout.shape])) if fr.params is not None else None,
            timings_ms={k: round(v, 3) for k, v in fr.timings.items()},
            flags=fr.flags,
            orientation=dataclasses.asdict(fr.orientation),
        ))
    rig.frames.close()
    refined = None
    if config.refine:
        refined = refine(model, log.params, [r.status for r in log.frames], log.shape_info, capture_fps(config, rig),
                         tracker.up, tracker.orientation.forward, config.refine_cutoff_hz, config.refine_outlier,
                         config.refine_iterations, config.refine_max_turn_dps, config.refine_excursion_s)
    summary = write_outputs(stage, seq_dir, asset, model, config, rig, log, overwrite, refined)
    publish(stage, out_dir, last=("metrics.json",), owned=OWNED_OUTPUTS)
    summary.out_dir = str(out_dir)
    return summary


# ------------------------------------------------------------------ many sequences
def is_sequence_dir(path: Path) -> bool:
    return any((path / n).exists() for n in ("intri.yml", "rig.json", "rig.toml"))


@dataclass(frozen=True)
class TrackJob:
    """One sequence of a folder of sequences, as a picklable job."""

    seq_dir: str
    out_dir: str
    asset: BodyAsset
    config: TrackConfig
    overwrite: bool
    compare_no_shape: bool


def run_track_job(job: TrackJob) -> TrackSummary:
    """Worker entry point (picklable): ``track_sequence`` on one job."""
    return track_sequence(job.seq_dir, job.out_dir, job.asset, job.config, overwrite=job.overwrite, progress=False,
                          compare_no_shape=job.compare_no_shape)


def track(seq_dir: str | Path, out_dir: str | Path, asset="default", config: TrackConfig = TrackConfig(), *,
          rig_file=None, overwrite: bool = False, compare_no_shape: bool = False, mapper: Mapper = serial_map,
          progress: bool = True) -> list[TrackSummary | TrackFailure]:
    """Track ``seq_dir`` (one sequence, or a folder of sequence folders run as parallel jobs through
    ``mapper``, e.g. ``statbody.jobs.make_mapper``); one ``TrackSummary`` or ``TrackFailure`` per sequence."""
    seq_dir, out_dir = Path(seq_dir), Path(out_dir)
    check_sequence_dir(seq_dir)
    if is_sequence_dir(seq_dir) or rig_file is not None:
        return [track_sequence(seq_dir, out_dir, asset, config, rig_file=rig_file, overwrite=overwrite, progress=progress,
                               compare_no_shape=compare_no_shape)]
    subs = sorted(p for p in seq_dir.iterdir() if p.is_dir() and is_sequence_dir(p))
    if not subs:
        raise CalibrationError(f"{seq_dir}: neither a sequence (intri.yml/extri.yml, rig.json or rig.toml) nor a folder of sequences")
    asset_obj = asset if isinstance(asset, BodyAsset) else load_asset(asset)
    jobs = [TrackJob(str(p), str(out_dir / p.name), asset_obj, config, overwrite, compare_no_shape) for p in subs]
    results: list[TrackSummary | TrackFailure] = [None] * len(jobs)
    for i, res in mapper(run_track_job, jobs):
        results[i] = TrackFailure(jobs[i].seq_dir, f"{type(res).__name__}: {res}") if isinstance(res, Exception) else res
    return results
