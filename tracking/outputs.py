"""What tracking one sequence leaves behind: the result records and the files written from them.

``TrackLog`` is what the frame loop gathers; ``summarise`` turns it into a ``TrackSummary`` (the record the
API returns), and ``write_outputs`` writes ``track.npz``, ``motion.bvh``, ``motion.usda``, ``stature.png``
and ``metrics.json`` (the summary as JSON, ``TrackSummary.to_json``) atomically. ``write_overlays`` and the
plots are the pictures.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from formats import BodyAsset
from formats.atomic import atomic_path, write_bytes, write_json

from .body import BodyModel, stature
from .cameras import Camera
from .config import TrackConfig
from .contour import rasterise
from .refine import Refined
from .rig import Rig

OUTPUT_FILES = ("track.npz", "metrics.json", "motion.bvh", "motion.usda")
# everything tracking may write into its output folder (what --overwrite replaces; nothing else is touched)
OWNED_OUTPUTS = OUTPUT_FILES + ("stature.png", "overlays", "contour_error.png", "no_shape")


# ------------------------------------------------------------------ records
@dataclass
class FrameRecord:
    """One frame in ``metrics.json``: status (tracked | initialised | poor | lost), the contour error per
    camera and its mean (px; None = camera unused), outline points per camera, the stature estimate (m),
    stage timings (ms), the frame's flags and its orientation decision (``orientation.OrientationRecord``
    as a dict)."""

    frame: int
    status: str
    contour_error_px: dict[str, float | None]
    contour_error_mean_px: float | None
    points: dict[str, int] | None
    stature_m: float | None
    timings_ms: dict[str, float]
    flags: list[str]
    orientation: dict = field(default_factory=dict)


@dataclass
class TrackLog:
    """What the frame loop gathers over F frames and C cameras: parameters (F, P) (NaN rows = never
    tracked), contour error (F, C) px, lost (F,) bool, the shape information after each frame (F, t, t)
    (``ShapeMemory.info``: the decayed information of the earlier frames plus this frame's; zero = the
    frame did not inform the shape) and one ``FrameRecord`` per frame."""

    params: np.ndarray
    contour_error: np.ndarray
    lost: np.ndarray
    shape_info: np.ndarray
    frames: list[FrameRecord] = field(default_factory=list)

    @property
    def tracked(self) -> np.ndarray:
        """(F,) bool: frames with parameters."""
        return np.isfinite(self.params).all(axis=1)

    def filled(self) -> np.ndarray:
        """(F, P) parameters where a frame without any takes the last tracked one's (before the first
        tracked frame: the first one's), for the exports."""
        out = self.params.copy()
        ok = np.flatnonzero(self.tracked)
        if ok.size == 0:
            return out
        for f in range(out.shape[0]):
            if not np.isfinite(out[f]).all():
                prev = ok[ok < f]
                out[f] = out[prev[-1] if prev.size else ok[0]]
        return out


@dataclass
class ContourErrors:
    """Mean contour error per frame (px) and its aggregates: mean and max over frames, mean per camera,
    mean and max from the frame the shape converged on (None where undefined)."""

    mean: float | None
    per_camera: dict[str, float | None]
    max: float | None
    mean_after_convergence: float | None
    max_after_convergence: float | None
    per_frame: list[float | None]


@dataclass
class NoShapeComparison:
    """The same sequence tracked without shape estimation (``--compare-no-shape``)."""

    fps: float
    stature_m: float | None
    contour_error_px: ContourErrors


@dataclass
class RefineEffect:
    """What the refinement pass (``tracking.refine``) changed: its CPU ms per frame, the smoother's
    cut-off (Hz), the frames where some pose parameter's fit was overridden (robust weight < 0.5), how
    far it moved the joints (mm; mean and max over frames of each frame's largest joint move, and per
    frame), the stature of the sequence's shape against the last frame's (m) and the frames of heading
    excursions it left out (``refine.heading_excursions``)."""

    ms_per_frame: float
    cutoff_hz: float
    overridden_frames: list[int]
    joint_change_mm_mean: float
    joint_change_mm_max: float
    joint_change_mm_per_frame: list[float]
    stature_m_sequence: float | None
    stature_m_last_frame: float | None
    heading_excursion_frames: list[int] = field(default_factory=list)


@dataclass
class TrackSummary:
    """The outcome of tracking one sequence, as ``metrics.json`` holds it (``to_json``; ``out_dir`` is not
    written). fps: tracker frames per second (median frame time); stature_m: the last estimate (m; with
    the refinement, that of the sequence's shape); shape: the final shape (sigma) or None when never
    tracked; outputs: files written to ``out_dir``; refine: the refinement's effect (None = off)."""

    sequence: str
    asset: dict
    cameras: list[str]
    frames: int
    fps: float
    stature_m: float | None
    stature_m_per_frame: list[float | None]
    shape_converged_frame: int | None
    shape: list[float] | None
    contour_error_px: ContourErrors
    lost_frames: list[int]
    poor_frames: list[int]
    timings_ms_median: dict[str, float | None]
    decode_ms_median: float | None
    warnings: list[str]
    config: dict
    dof_names: list[str]
    per_frame: list[FrameRecord]
    outputs: list[str] = field(default_factory=list)
    refine: RefineEffect | None = None
    no_shape: NoShapeComparison | None = None
    out_dir: str | None = None

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        del d["out_dir"]
        for key in ("no_shape", "refine"):
            if d[key] is None:
                del d[key]
        return d


@dataclass
class TrackFailure:
    """A sequence that could not be tracked, and why."""

    sequence: str
    error: str


# ------------------------------------------------------------------ summary and files
def num(v) -> float | None:
    """``v`` as a float rounded to 1e-6, or None when not finite (JSON has no NaN)."""
    v = float(v)
    return round(v, 6) if math.isfinite(v) else None


def capture_fps(config: TrackConfig, rig: Rig) -> float:
    """The capture frame rate for the exports and the refinement: ``config.fps``, else the videos', else 30."""
    return config.fps or _video_fps(rig) or 30.0


def write_outputs(out_dir: Path, seq_dir: Path, asset: BodyAsset, model: BodyModel, config: TrackConfig, rig: Rig,
                  log: TrackLog, overwrite: bool, refined: Refined | None = None) -> TrackSummary:
    """Write the outputs of one tracked sequence into ``out_dir`` and return its summary. With
    ``refined`` the files hold the refined motion and shape, and ``track.npz`` the per-frame fits too
    (``raw_`` keys)."""
    L = model.layout
    tracked = log.tracked
    raw = log.filled()
    final = raw if refined is None else refined.params
    fps = capture_fps(config, rig)
    summary = summarise(seq_dir, asset, model, config, rig, log)
    if tracked.any():
        poses, verts, joints = _posed(asset, model, final)
        extra = {}
        if refined is not None:
            raw_poses, _, raw_joints = _posed(asset, model, raw, vertices=False)
            extra = {"raw_translation": raw[:, L.translation], "raw_rotation": raw[:, L.rotation],
                     "raw_joint_angles": raw[:, L.angles], "raw_shape": raw[:, L.shape], "raw_pose": raw_poses,
                     "raw_joints": raw_joints}
            summary.refine = _refine_effect(asset, model, config, refined, joints, raw_joints, raw)
            summary.stature_m = summary.refine.stature_m_sequence or summary.stature_m
            summary.shape = [float(v) for v in final[-1, L.shape]]
        translation, shapes = final[:, L.translation], final[:, L.shape]
        with atomic_path(out_dir / "track.npz", overwrite) as tmp:
            np.savez_compressed(
                tmp, translation=translation, rotation=final[:, L.rotation], joint_angles=final[:, L.angles],
                dof_names=np.asarray(model.dofs.names, dtype=str), shape=shapes, pose=poses,
                joints=joints, joint_names=np.asarray(asset.joint_names, dtype=str),
                vertices=verts.astype(np.float32), faces=asset.faces.astype(np.int32), tracked=tracked, lost=log.lost,
                contour_error_px=log.contour_error, camera_names=np.asarray([c.name for c in rig.cameras], dtype=str),
                capture_fps=np.float64(fps), refined=np.bool_(refined is not None), **extra,
            )
        from formats.bvh import write_bvh
        from formats.usd import write_usd_animation

        write_bvh(asset, out_dir / "motion.bvh", poses, translation, shapes[-1], fps, overwrite=overwrite)
        write_usd_animation(asset, out_dir / "motion.usda", translation, poses, shapes, fps, overwrite=overwrite)
        summary.outputs = list(OUTPUT_FILES)
        plot_stature(out_dir / "stature.png", summary, overwrite)
    else:
        summary.outputs = ["metrics.json"]
        summary.warnings.append("the person was never found; only metrics.json was written")
    write_json(out_dir / "metrics.json", summary.to_json(), overwrite)
    summary.out_dir = str(out_dir)
    return summary


def _posed(asset: BodyAsset, model: BodyModel, params: np.ndarray, vertices: bool = True):
    """Asset poses (F, J, 3), vertices (F, k, 3) (None unless ``vertices``) and joints (F, J, 3) of ``params`` (F, P)."""
    L = model.layout
    poses = np.stack([model.asset_pose(r, a) for r, a in zip(params[:, L.rotation], params[:, L.angles])])
    if not vertices:
        joints = np.stack([model.kinematics(p).pos for p in params])
        return poses, None, joints
    verts, joints = asset.evaluate(params[:, L.shape], poses, params[:, L.translation])
    return poses, verts, joints


def _refine_effect(asset: BodyAsset, model: BodyModel, config: TrackConfig, refined: Refined, joints: np.ndarray,
                   raw_joints: np.ndarray, raw: np.ndarray) -> RefineEffect:
    move = 1000.0 * np.linalg.norm(joints - raw_joints, axis=2).max(axis=1)
    L = model.layout
    return RefineEffect(
        ms_per_frame=num(1000.0 * refined.seconds / max(len(raw), 1)), cutoff_hz=config.refine_cutoff_hz,
        overridden_frames=refined.overridden_frames(), joint_change_mm_mean=num(move.mean()),
        joint_change_mm_max=num(move.max()), joint_change_mm_per_frame=[num(v) for v in move],
        stature_m_sequence=num(stature(asset, refined.shape)) if refined.shape is not None else None,
        stature_m_last_frame=num(stature(asset, raw[-1, L.shape])), heading_excursion_frames=list(refined.excursions))


def _video_fps(rig: Rig) -> float:
    cap = rig.frames.cameras[rig.cameras[0].name]
    if cap.video is None:
        return 0.0
    v = cv2.VideoCapture(str(cap.video))
    fps = float(v.get(cv2.CAP_PROP_FPS) or 0.0)
    v.release()
    return fps if math.isfinite(fps) and fps > 0 else 0.0


def summarise(seq_dir: Path, asset: BodyAsset, model: BodyModel, config: TrackConfig, rig: Rig,
              log: TrackLog) -> TrackSummary:
    """The ``TrackSummary`` of a sequence from its log (outputs and warnings are added by the writer)."""
    per_frame = log.frames
    contour_err = log.contour_error
    totals = np.array([p.timings_ms.get("total", np.nan) for p in per_frame])
    ok = np.array([p.status == "tracked" for p in per_frame])
    stages = ("silhouette", "distance", "fit", "total", "decode", "silhouette_cpu", "distance_cpu", "fit_cpu", "total_cpu")
    med = {s: num(np.median([p.timings_ms[s] for p in per_frame if p.status == "tracked" and s in p.timings_ms]))
           if ok.any() else None for s in stages}
    statures = [p.stature_m for p in per_frame]
    final_stature = next((s for s in reversed(statures) if s is not None), None)
    valid = np.isfinite(contour_err)
    per_cam = {c.name: num(np.nanmean(contour_err[:, i])) if valid[:, i].any() else None for i, c in enumerate(rig.cameras)}
    frame_mean = np.array([np.nanmean(r) if np.isfinite(r).any() else np.nan for r in contour_err])
    conv = _converged_from(statures)
    after = frame_mean[conv:] if conv is not None else frame_mean[:0]
    median_total = float(np.median(totals[ok])) if ok.any() else float(np.nanmedian(totals)) if np.isfinite(totals).any() else math.nan
    any_mean = np.isfinite(frame_mean).any()
    any_after = np.isfinite(after).any()
    return TrackSummary(
        sequence=str(seq_dir),
        asset={"name": asset.metadata.get("name"), "version": asset.asset_version, "checksum": asset.metadata.get("checksum")},
        cameras=[c.name for c in rig.cameras],
        frames=len(per_frame),
        fps=num(1000.0 / median_total) if median_total and math.isfinite(median_total) else 0.0,
        stature_m=final_stature,
        stature_m_per_frame=statures,
        shape_converged_frame=conv,
        shape=[float(v) for v in log.filled()[-1, model.layout.shape]] if log.tracked.any() else None,
        contour_error_px=ContourErrors(
            mean=num(np.nanmean(frame_mean)) if any_mean else None,
            per_camera=per_cam,
            max=num(np.nanmax(frame_mean)) if any_mean else None,
            mean_after_convergence=num(np.nanmean(after)) if any_after else None,
            max_after_convergence=num(np.nanmax(after)) if any_after else None,
            per_frame=[num(v) if np.isfinite(v) else None for v in frame_mean],
        ),
        lost_frames=[int(i) for i in np.flatnonzero(log.lost)],
        poor_frames=[p.frame for p in per_frame if p.status == "poor"],
        timings_ms_median=med,
        decode_ms_median=med["decode"],
        warnings=list(rig.warnings),
        config=_config_json(config),
        dof_names=list(model.dofs.names),
        per_frame=per_frame,
    )


def _converged_from(statures: list, tol_m: float = 0.005) -> int | None:
    """First frame from which the stature estimate stays within ``tol_m`` of its final value."""
    s = np.array([np.nan if v is None else v for v in statures], dtype=float)
    ok = np.flatnonzero(np.isfinite(s))
    if ok.size == 0:
        return None
    final = s[ok[-1]]
    bad = np.flatnonzero(~(np.abs(s - final) <= tol_m))
    bad = bad[bad < ok[-1]]
    return int(bad[-1] + 1) if bad.size else int(ok[0])


def _config_json(config: TrackConfig) -> dict:
    d = dataclasses.asdict(config)
    return json.loads(json.dumps(d, default=lambda o: list(o) if isinstance(o, tuple) else str(o)))


# ------------------------------------------------------------------ overlays and plots
def write_overlays(folder: Path, frame: int, images: dict, cams: list[Camera], sils, vertices: np.ndarray,
                   model: BodyModel, overwrite: bool) -> None:
    """``folder/<cam>/NNNNNN.jpg``: the model's outline (red) and the observed silhouette (green)."""
    for cam, sil in zip(cams, sils):
        img = images.get(cam.name)
        if img is None or img.shape[:2] != (cam.height, cam.width):
            continue
        out = img.copy()
        if sil is not None and sil.contours:
            cv2.polylines(out, [c.reshape(-1, 1, 2).astype(np.int32) for c in sil.contours], True, (0, 200, 0), 1)
        uv, front = cam.project(vertices)
        if front.all():
            mask = rasterise(uv, model.faces, (cam.height, cam.width))
            cs, _ = cv2.findContours(mask, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(out, cs, -1, (0, 0, 255), 1)
        d = folder / cam.name
        d.mkdir(parents=True, exist_ok=True)
        write_bytes(d / f"{frame:06d}.jpg", cv2.imencode(".jpg", out, [int(cv2.IMWRITE_JPEG_QUALITY), 90])[1].tobytes(), overwrite)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_stature(path: Path, summary: TrackSummary, overwrite: bool) -> None:
    """Estimated stature over frames (Tarumi et al., Fig. 15)."""
    plt = _pyplot()
    s = [np.nan if v is None else v for v in summary.stature_m_per_frame]
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.plot(np.arange(len(s)), s)
    ax.set_xlabel("frame")
    ax.set_ylabel("estimated stature (m)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path, overwrite) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def plot_comparison(path: Path, with_shape: TrackSummary, no_shape: TrackSummary, overwrite: bool) -> None:
    """Mean contour error per frame with and without shape estimation (Tarumi et al., Fig. 14)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.2))
    for s, label in ((with_shape, "with shape estimation"), (no_shape, "without (--no-shape)")):
        e = [np.nan if v is None else v for v in s.contour_error_px.per_frame]
        m = s.contour_error_px.mean
        ax.plot(np.arange(len(e)), e, label=f"{label}: mean {m:.2f} px" if m is not None else label)
    ax.set_xlabel("frame")
    ax.set_ylabel("mean contour error (px)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path, overwrite) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
