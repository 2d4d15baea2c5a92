"""``statbody demo``: the whole system on one machine, from the shipped body asset alone (no data, no network).

Steps, each writing into ``OUT_DIR``:

1. ``scans/``: simulated raw body scans with ground truth (``shapemodel.synthetic_scans``), sampled from
   the shipped asset;
2. ``model/``: a new body model built from those scans (``shapemodel.build``: registration, posture
   normalisation, PCA, rig, evaluation, ``body.npz`` + ``body.usda``, ``report/``) and its glTF export
   ``body.glb``; the registrations are scored against the simulator's ground truth (correspondence error);
3. ``sequence/``: a simulated calibrated multi-camera sequence of another body (``tracking.synthetic``);
4. ``tracking/``: that sequence tracked with and without shape estimation (``tracking.sequence``) with the
   model built in step 2 (or the shipped body);
5. ``report/index.html``: the summary, linking the build report, the tracking plots and overlays, and
   ``report/viewer.html`` (the interactive viewer of the new model, ``statbody.viewer``).

The numbers printed at the end are also written to ``report/summary.json``.
"""

from __future__ import annotations

import html
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

STEPS = 6


@dataclass(frozen=True)
class DemoConfig:
    """Sizes and seeds of the demo (the defaults finish within a few minutes on two cores).

    scans / scan_vertices: simulated scans and their size; variance: share of the shape variance the
    built model keeps (the component count follows from it and the scans used); frames / cams / res /
    motion: the simulated sequence; track_asset: ``built`` (the model built in step 2: the whole chain) or
    ``default`` (the shipped body, which also made the sequence); workers: local processes (None = one per core);
    seed: every random choice.
    """

    scans: int = 12
    scan_vertices: int = 60_000
    variance: float = 0.995
    frames: int = 60
    cams: int = 2
    res: tuple[int, int] = (640, 480)
    motion: str = "walk"
    track_asset: str = "built"
    workers: int | None = None
    seed: int = 0

    def __post_init__(self):
        if self.scans < 4:
            raise ValueError(f"the demo needs at least 4 scans to build a model, got {self.scans}")
        if self.frames < 2:
            raise ValueError(f"the demo needs at least 2 frames, got {self.frames}")
        if self.track_asset not in ("default", "built"):
            raise ValueError(f"track_asset must be 'default' or 'built', got {self.track_asset!r}")


def check_out_dir(out: Path, overwrite: bool) -> None:
    from formats.atomic import OutputError

    if out.exists() and not out.is_dir():
        raise OutputError(f"{out} exists and is not a folder")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise OutputError(f"{out} already exists and is not empty; refusing to overwrite it (pass --overwrite)")
    if out.parent.exists() and not out.parent.is_dir():
        raise OutputError(f"cannot write {out}: {out.parent} is a file, not a folder")
    if not out.parent.is_dir():
        raise OutputError(f"cannot write {out}: folder {out.parent} does not exist")


def correspondence_error_mm(scans_dir: Path, model_dir: Path, reference: str, ids: list[str]) -> np.ndarray:
    """Registration correspondence error (mm) over all vertices of the non-reference registered scans.

    The template's vertices are mapped to the reference scan's ground-truth surface (closest point ->
    barycentric coordinates in the asset topology every ground truth shares); each registered vertex of
    another scan is compared with the same barycentric point on that scan's ground truth.
    """
    from shapemodel.geometry import SurfaceQuery, points_on_faces
    from shapemodel.io import load_mesh

    def gt(sid: str):
        with np.load(scans_dir / "gt" / f"{sid}.npz", allow_pickle=False) as z:
            return z["vertices"].astype(np.float64), z["faces"].astype(np.int64)

    template, _ = load_mesh(model_dir / "template.ply")  # in the reference scan's frame and units
    ref_v, faces = gt(reference)
    hits = SurfaceQuery(ref_v, faces).closest(template)
    errors = []
    for sid in ids:
        if sid == reference:
            continue
        v, _ = gt(sid)
        reg, _ = load_mesh(model_dir / "registrations" / f"{sid}.ply")
        errors.append(np.linalg.norm(reg - points_on_faces(v, faces, hits.face_ids, hits.barycentrics), axis=1))
    return np.concatenate(errors) if errors else np.zeros(0)


def run_demo(out_dir: str | Path, config: DemoConfig = DemoConfig(), overwrite: bool = False, progress: bool = True,
             log: Callable[[str], None] | None = None) -> dict:
    """Run every step into ``out_dir``; returns the summary (also ``report/summary.json``)."""
    import formats
    from formats.atomic import make_dir, write_json
    from formats.io import export_asset
    from shapemodel.build import BuildConfig, build_model
    from shapemodel.synthetic_scans import ScanSimConfig, simulate_scans
    from tracking.config import TrackConfig
    from tracking.sequence import track_sequence
    from tracking.synthetic import SynthConfig, synth_sequence

    from .jobs import make_mapper, serial_map
    from .viewer import write_viewer

    say = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    out = Path(out_dir).absolute()
    check_out_dir(out, overwrite)
    make_dir(out)
    workers = config.workers if config.workers is not None else (os.cpu_count() or 1)
    mapper = make_mapper(workers)
    t_start = time.perf_counter()
    timings: dict[str, float] = {}

    def step(i: int, text: str) -> float:
        say(f"[{i}/{STEPS}] {text}")
        return time.perf_counter()

    shipped = formats.load_asset("default")

    t = step(1, f"simulating {config.scans} body scans (~{config.scan_vertices} vertices, holes, noise, floaters) "
                f"from the shipped body {shipped.metadata.get('name')} {shipped.asset_version}")
    scans_dir = out / "scans"
    simulate_scans(shipped, scans_dir, ScanSimConfig(n=config.scans, seed=config.seed, vertices=config.scan_vertices),
                   mapper=mapper if config.scans > 1 else serial_map, overwrite=overwrite, progress=progress)
    manifest = json.loads((scans_dir / "manifest.json").read_text())
    timings["scans"] = time.perf_counter() - t

    t = step(2, "building a body model from the scans (registration, posture normalisation, PCA, rig, report)")
    model_dir = out / "model"
    build = build_model(scans_dir, model_dir,
                        BuildConfig(variance=config.variance, name="statbody-demo", asset_version="0.1.0",
                                    description=f"demo model built by statbody demo from {config.scans} simulated scans",
                                    license="CC0-1.0", seed=config.seed),
                        mapper=mapper, overwrite=overwrite, progress=progress, log=lambda m: say("      " + m))
    timings["build"] = time.perf_counter() - t

    t = step(3, "exporting glTF, writing the viewer, scoring the registrations against the ground truth")
    model = build.asset
    glb = export_asset(model, "gltf", model_dir / "body.glb", overwrite=overwrite)
    report_dir = out / "report"
    report_dir.mkdir(exist_ok=True)
    viewer = write_viewer(model, report_dir / "viewer.html", overwrite=overwrite)
    used = list(build.summary.used)
    reference = build.registration.template.source.get("id")
    corr = correspondence_error_mm(scans_dir, model_dir, reference, used) if reference else np.zeros(0)
    timings["export_and_scoring"] = time.perf_counter() - t

    t = step(4, f"simulating a {config.cams}-camera sequence ({config.frames} frames, {config.motion}, "
                f"{config.res[0]}x{config.res[1]})")
    seq_dir = out / "sequence"
    synth_sequence(shipped, seq_dir, SynthConfig(cams=config.cams, frames=config.frames, res=tuple(config.res),
                                                 motion=config.motion, seed=config.seed + 1000),
                   overwrite=overwrite, progress=progress)
    timings["sequence"] = time.perf_counter() - t

    t = step(5, "tracking the sequence with and without shape estimation, with the "
                + ("model built in step 2" if config.track_asset == "built" else "shipped body"))
    track_dir = out / "tracking"
    tracker_asset = shipped if config.track_asset == "default" else model
    tracked = track_sequence(seq_dir, track_dir, tracker_asset, TrackConfig(overlays=True), overwrite=overwrite,
                             progress=progress, compare_no_shape=True)
    with np.load(seq_dir / "gt.npz", allow_pickle=False) as z:
        true_stature = float(z["stature_m"])
    timings["tracking"] = time.perf_counter() - t

    step(6, "writing the report")
    q = build.quality
    reg = build.registration.summary
    subjects = manifest["subjects"]
    stature = tracked.stature_m
    summary = {
        "out_dir": str(out),
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()},
        "scans": {"count": len(subjects), "vertices_mean": int(np.mean([s["n_vertices"] for s in subjects])),
                  "seconds_per_scan": round(float(np.mean([s["seconds"] for s in subjects])), 2)},
        "registration": {
            "scans_used": len(used), "left_out": build.excluded,
            "correspondence_median_mm": _round(np.median(corr)) if corr.size else None,
            "correspondence_p95_mm": _round(np.percentile(corr, 95)) if corr.size else None,
            "scan_to_registration_mean_mm": reg.mean_scan_to_registration_mm,
        },
        "model": {"components": q.components, "components_for_95_percent": q.components_for_95_percent,
                  "explained_variance": q.explained_variance,
                  "max_bone_direction_drift_deg": q.max_bone_direction_drift_deg,
                  "generalisation_mm": q.generalisation_mm},
        "tracking": {
            "asset": config.track_asset, "frames": tracked.frames, "fps": tracked.fps,
            "contour_error_px": tracked.contour_error_px.mean,
            "contour_error_px_no_shape": tracked.no_shape.contour_error_px.mean if tracked.no_shape else None,
            "stature_m": stature, "true_stature_m": true_stature,
            "stature_error_mm": _round(1000 * abs(stature - true_stature)) if stature is not None else None,
            "lost_frames": len(tracked.lost_frames),
        },
        "files": {"scans": "scans/", "model": "model/body.npz", "usd": _rel(build.files.get("usd"), out),
                  "gltf": _rel(glb, out), "build_report": "model/report/index.html",
                  "tracking_metrics": "tracking/metrics.json", "viewer": "report/viewer.html"},
        "timings_s": {k: round(v, 1) for k, v in timings.items()},
    }
    summary["timings_s"]["total"] = round(time.perf_counter() - t_start, 1)
    write_json(report_dir / "summary.json", summary, overwrite=overwrite)
    from formats.atomic import write_bytes

    write_bytes(report_dir / "index.html", report_html(summary, out).encode("utf-8"), overwrite=overwrite)
    client = getattr(mapper, "client", None)
    if client is not None:
        client.close()
    return summary


def _round(x, digits: int = 2):
    return None if x is None else round(float(x), digits)


def _rel(path, root: Path) -> str | None:
    return None if path is None else os.path.relpath(Path(path), root)


def _fmt(x, unit: str = "", digits: int = 2) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}{unit}"


def summary_lines(s: dict) -> list[str]:
    """The short printed summary."""
    r, m, t = s["registration"], s["model"], s["tracking"]
    left = f", {len(r['left_out'])} left out by QA" if r["left_out"] else ""
    return [
        f"statbody demo finished in {s['timings_s']['total']:.0f} s -> {Path(s['out_dir']) / 'report' / 'index.html'}",
        f"  scans              {s['scans']['count']} simulated, ~{s['scans']['vertices_mean']} vertices, "
        f"{s['scans']['seconds_per_scan']:.1f} s per scan",
        f"  registration error median {_fmt(r['correspondence_median_mm'], ' mm', 1)}, p95 "
        f"{_fmt(r['correspondence_p95_mm'], ' mm', 1)} vs ground truth; scan-to-registration mean "
        f"{_fmt(r['scan_to_registration_mean_mm'], ' mm')} ({r['scans_used']} scans used{left})",
        f"  model              {m['components']} components; 95% of the variance in {m['components_for_95_percent']} "
        f"component(s); posture drift <= {_fmt(m['max_bone_direction_drift_deg'], ' deg')}",
        f"  tracking           {t['frames']} frames, {_fmt(t['fps'], ' fps', 1)}; contour error "
        f"{_fmt(t['contour_error_px'], ' px')} with shape estimation, {_fmt(t['contour_error_px_no_shape'], ' px')} without",
        f"  stature            estimated {_fmt(t['stature_m'], ' m', 3)}, true {_fmt(t['true_stature_m'], ' m', 3)}: "
        f"error {_fmt(t['stature_error_mm'], ' mm', 0)}",
    ]


def report_html(s: dict, out: Path) -> str:
    """``report/index.html``: the summary and links (all paths relative, so the folder can be moved)."""
    esc = html.escape
    r, m, t = s["registration"], s["model"], s["tracking"]

    def link(rel: str | None, text: str) -> str:
        if rel is None or not (out / rel).exists():
            return esc(text) + " (not written)"
        return f'<a href="{esc(os.path.relpath(out / rel, out / "report"))}">{esc(text)}</a>'

    def img(rel: str, alt: str) -> str:
        if not (out / rel).exists():
            return ""
        return f'<figure><img src="{esc(os.path.relpath(out / rel, out / "report"))}" alt="{esc(alt)}"><figcaption>{esc(alt)}</figcaption></figure>'

    overlays = []
    for cam_dir in sorted((out / "tracking" / "overlays").glob("*")) if (out / "tracking" / "overlays").is_dir() else []:
        frames = sorted(cam_dir.glob("*.jpg"))
        if frames:
            overlays.append(img(os.path.relpath(frames[-1], out), f"tracked contour, camera {cam_dir.name}, last frame"))
    rows = [
        ("Scans simulated", f"{s['scans']['count']} (~{s['scans']['vertices_mean']} vertices, {s['scans']['seconds_per_scan']:.1f} s each)"),
        ("Registration correspondence error vs ground truth", f"median {_fmt(r['correspondence_median_mm'], ' mm', 1)}, 95th percentile {_fmt(r['correspondence_p95_mm'], ' mm', 1)}"),
        ("Scan-to-registration distance (mean)", _fmt(r["scan_to_registration_mean_mm"], " mm")),
        ("Scans used / left out by QA", f"{r['scans_used']} / {len(r['left_out'])}" + "".join(f"<br><small>{esc(k)}: {esc(v)}</small>" for k, v in r["left_out"].items())),
        ("Model components (95% of the variance in)", f"{m['components']} ({m['components_for_95_percent']})"),
        ("Largest posture drift over components (b = -3..+3)", _fmt(m["max_bone_direction_drift_deg"], " deg")),
        ("Tracking speed", f"{_fmt(t['fps'], ' fps', 1)} ({t['frames']} frames, "
                           + ("the model built here)" if t["asset"] == "built" else "the shipped body)")),
        ("Contour error with / without shape estimation", f"{_fmt(t['contour_error_px'], ' px')} / {_fmt(t['contour_error_px_no_shape'], ' px')}"),
        ("Stature estimated / true (error)", f"{_fmt(t['stature_m'], ' m', 3)} / {_fmt(t['true_stature_m'], ' m', 3)} ({_fmt(t['stature_error_mm'], ' mm', 0)})"),
        ("Lost frames", str(t["lost_frames"])),
        ("Total time", f"{s['timings_s']['total']:.0f} s (" + ", ".join(f"{k} {v:.0f} s" for k, v in s["timings_s"].items() if k != "total") + ")"),
    ]
    table = "".join(f"<tr><th>{esc(a)}</th><td>{b if a.startswith('Scans used') else esc(b)}</td></tr>" for a, b in rows)
    f = s["files"]
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>statbody demo report</title>
<style>
body {{ font: 14px/1.45 system-ui, sans-serif; margin: 24px auto; max-width: 1100px; color: #222; padding: 0 16px; }}
table {{ border-collapse: collapse; margin: 8px 0 16px; }} th, td {{ border-bottom: 1px solid #ddd; padding: 5px 10px; text-align: left; vertical-align: top; }}
th {{ font-weight: normal; color: #555; }} figure {{ display: inline-block; margin: 6px; vertical-align: top; }} img {{ max-width: 520px; border: 1px solid #ccc; }}
figcaption {{ font-size: 12px; color: #666; }} code {{ background: #f3f3f3; padding: 1px 4px; }}
</style></head><body>
<h1>statbody demo</h1>
<p>Everything below was made on this machine from the body asset shipped with statbody: simulated scans,
a model built from them, its exports, a simulated camera sequence and its tracking.</p>
<h2>Summary</h2>
<table>{table}</table>
<h2>Outputs</h2>
<ul>
<li>{link(f['viewer'], 'Interactive viewer of the new model')} (opens from disk; sliders for every shape component, poses, measurements)</li>
<li>{link(f['build_report'], 'Model build report')} (variance, components, registration errors, skeleton, QA per scan)</li>
<li>Asset: {link(f['model'], 'body.npz')}, {link(f['usd'], 'USD')}, {link(f['gltf'], 'glTF (.glb)')}</li>
<li>{link('scans/manifest.json', 'Simulated scans')} (<code>scans/</code>: PLY, landmarks, ground truth)</li>
<li>{link(f['tracking_metrics'], 'Tracking metrics')}, {link('tracking/motion.bvh', 'motion.bvh')}, {link('tracking/motion.usda', 'motion.usda')}</li>
</ul>
<h2>Tracking</h2>
{img('tracking/contour_error.png', 'contour error per frame, with and without shape estimation')}
{img('tracking/stature.png', 'estimated stature over the sequence')}
{''.join(overlays)}
<h2>Model</h2>
{img('model/report/variance.png', 'cumulative explained variance')}
{img('model/report/components.png', 'shape components at -3, 0, +3 sigma')}
</body></html>
"""
