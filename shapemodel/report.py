"""The build report: ``report/index.html`` with PNG figures, rendered offscreen.

Figures: cumulative variance (compactness), generalisation and specificity curves, the first components
at -3 / 0 / +3 sd from the front and the side, per-scan registration error heat maps (distance of each
registered vertex to its scan), the skeleton on the mean body, the mean body at the rig's test poses with
inverted triangles marked; tables of the targets, per-scan QA and posture, and measurement ranges.

3-D figures use VTK through pyvista with an offscreen render window and no X server: EGL (Debian:
``libegl1 libegl-mesa0 libgl1-mesa-dri``) or, without it, OSMesa (``libosmesa6``); set
``VTK_DEFAULT_OPENGL_WINDOW`` to choose the VTK window class yourself. Plots use matplotlib's Agg canvas.
Every file is written atomically.
"""

from __future__ import annotations

import html
import io
import os
from pathlib import Path

import numpy as np

from formats.atomic import write_bytes
from formats.measure import heading_transform

from . import posture as ps
from . import skeleton as sk

SKIN = (0.87, 0.72, 0.60)
HEAT_MAX_MM = 5.0


# ----------------------------------------------------------------------------- rendering helpers
def offscreen_window_class() -> str | None:
    """The VTK render window for offscreen rendering without an X server: EGL when an EGL vendor library
    (Mesa or NVIDIA) is installed, else OSMesa, else None (VTK's default). ``VTK_DEFAULT_OPENGL_WINDOW``
    set by the user wins."""
    from ctypes.util import find_library

    if os.environ.get("VTK_DEFAULT_OPENGL_WINDOW"):
        return os.environ["VTK_DEFAULT_OPENGL_WINDOW"]
    if find_library("EGL") and (find_library("EGL_mesa") or find_library("EGL_nvidia")):
        return "vtkEGLRenderWindow"
    if find_library("OSMesa"):
        return "vtkOSOpenGLRenderWindow"
    return None


def _pyvista():
    window = offscreen_window_class()
    if window:
        os.environ["VTK_DEFAULT_OPENGL_WINDOW"] = window
    import pyvista as pv

    pv.OFF_SCREEN = True
    return pv


def _plotter(pv, shape: tuple[int, int], size: tuple[int, int]):
    """An offscreen plotter with a grid of viewports; no multisampling (software rendering is slow)."""
    theme = pv.themes.Theme()
    theme.multi_samples = 1
    theme.background = "white"
    theme.font.color = "black"
    return pv.Plotter(off_screen=True, shape=shape, window_size=size, border=False, lighting="three lights",
                      theme=theme)


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def _polydata(pv, vertices: np.ndarray, faces: np.ndarray):
    cells = np.hstack([np.full((len(faces), 1), 3, dtype=np.int64), faces.astype(np.int64)]).ravel()
    return pv.PolyData(np.asarray(vertices, np.float64), cells)


def _view(plotter, vertices: np.ndarray, side: bool, zoom: float = 1.0, direction: np.ndarray | None = None) -> None:
    """Parallel-projection camera looking at the front (from -Y), the subject's left side (from +X) or
    from ``direction`` (unit vector from the centre towards the camera)."""
    centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2.0
    if direction is None:
        direction = np.array([1.0, 0.0, 0.0]) if side else np.array([0.0, -1.0, 0.0])
    up = np.array([0.0, 0.0, 1.0]) if abs(direction[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    plotter.camera_position = [tuple(centre + 4.0 * direction), tuple(centre), tuple(up)]
    plotter.enable_parallel_projection()
    plotter.reset_camera()
    plotter.camera.parallel_scale = 0.55 * float(np.ptp(vertices[:, 2])) / zoom


def _plot_png(fig) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    buf = io.BytesIO()
    canvas.print_png(buf)
    return buf.getvalue()


# ----------------------------------------------------------------------------- figures
def figure_variance(evaluation: dict, t: int) -> bytes:
    """Cumulative explained variance against the number of components (Tarumi et al., Fig. 7)."""
    from matplotlib.figure import Figure

    c = evaluation["compactness"]
    fig = Figure(figsize=(6.4, 3.6), dpi=110)
    ax = fig.add_subplot()
    x = np.array(c["t"][:40])
    y = 100.0 * np.array(c["cumulative_variance"][:40])
    ax.plot(x, y, "o-", color="#3465a4", ms=4)
    ax.axhline(95.0, color="#999", lw=1, ls="--")
    ax.axvline(t, color="#c4a000", lw=1)
    ax.text(t + 0.3, y.min(), f" t = {t}", color="#8f6c00", va="bottom")
    ax.set_xlabel("number of components t")
    ax.set_ylabel("cumulative variance (%)")
    ax.set_ylim(min(y.min(), 90.0) - 1.0, 100.5)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _plot_png(fig)


def figure_curves(evaluation: dict) -> bytes:
    """Generalisation (leave-one-out) and specificity in mm against t."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 3.6), dpi=110)
    ax = fig.add_subplot()
    g, s = evaluation["generalisation"], evaluation["specificity"]
    ax.errorbar(g["t"], g["mean_mm"], yerr=g["std_mm"], fmt="o-", ms=4, capsize=2, label=f"generalisation ({g['scheme']})")
    ax.errorbar(s["t"], s["mean_mm"], yerr=s["std_mm"], fmt="s-", ms=4, capsize=2, label="specificity")
    ax.set_xlabel("number of components t")
    ax.set_ylabel("mean vertex distance (mm)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return _plot_png(fig)


def figure_components(asset, n: int) -> bytes:
    """Rows: the first ``n`` components; columns: -3 / 0 / +3 sd from the front, then from the side.

    Every tile has the same scale, so size differences between shapes are real."""
    pv = _pyvista()
    n = min(n, asset.n_components)
    tile = (190, 330)
    pl = _plotter(pv, (n, 6), (6 * tile[0], n * tile[1]))
    eye = np.eye(asset.n_components)
    shapes = {(i, b): asset.shaped_vertices(eye[i] * b) for i in range(n) for b in (-3, 0, 3)}
    height = max(float(np.ptp(v[:, 2])) for v in shapes.values())
    for i in range(n):
        for c, (b, side) in enumerate([(-3, False), (0, False), (3, False), (-3, True), (0, True), (3, True)]):
            v = shapes[(i, b)]
            pl.subplot(i, c)
            pl.add_mesh(_polydata(pv, v, asset.faces), color=SKIN, smooth_shading=True)
            pl.add_text(f"PC{i + 1} {b:+d} sd" if b else f"PC{i + 1} mean", font_size=8, position="upper_left")
            _view(pl, v, side)
            pl.camera.parallel_scale = 0.55 * height
    img = pl.screenshot(return_img=True)
    pl.close()
    return _png(img)


HEATMAP_MAX_SCANS = 40


def heatmap_scans(run, ids: list[str]) -> list[str]:
    """The scans shown as heat maps: all of them, or the ``HEATMAP_MAX_SCANS`` with the largest mean error."""
    if len(ids) <= HEATMAP_MAX_SCANS:
        return list(ids)
    worst = sorted(ids, key=lambda s: -float(np.mean(run.results[s].vertex_distance_mm)))[:HEATMAP_MAX_SCANS]
    return sorted(worst)


def figure_heatmaps(run, ids: list[str], marks: ps.SurfacePoints, faces: np.ndarray) -> bytes:
    """Registration error (distance of each registered vertex to its scan, mm) per scan, front view."""
    pv = _pyvista()
    ids = heatmap_scans(run, ids)
    n = len(ids)
    cols = min(10, n)
    rows = int(np.ceil(n / cols))
    tile = (150, 300)
    pl = _plotter(pv, (rows, cols), (cols * tile[0], rows * tile[1]))
    for k, sid in enumerate(ids):
        r = run.results[sid]
        rot, shift = heading_transform(marks.as_dict(r.vertices_canonical))
        v = r.vertices_canonical @ rot.T + shift
        mesh = _polydata(pv, v, faces)
        mesh.point_data["error (mm)"] = np.asarray(r.vertex_distance_mm, np.float64)
        pl.subplot(k // cols, k % cols)
        pl.add_mesh(mesh, scalars="error (mm)", cmap="inferno", clim=(0.0, HEAT_MAX_MM), smooth_shading=True,
                    show_scalar_bar=False)
        pl.add_text(sid, font_size=8, position="upper_left")
        _view(pl, v, side=False)
    img = pl.screenshot(return_img=True)
    pl.close()
    return _png(np.vstack([img, _colorbar(img.shape[1], "inferno", HEAT_MAX_MM, "registration error (mm)")]))


def _colorbar(width: int, cmap: str, vmax: float, label: str) -> np.ndarray:
    """(h, width, 3) uint8 image of a horizontal colour bar from 0 to ``vmax``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    dpi = 100
    fig = Figure(figsize=(width / dpi, 0.75), dpi=dpi)
    ax = fig.add_axes([0.3, 0.55, 0.4, 0.3])
    fig.colorbar(ScalarMappable(Normalize(0.0, vmax), cmap), cax=ax, orientation="horizontal", label=label)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def figure_skeleton(asset) -> bytes:
    """The skeleton (joints, bones to their tips) inside the translucent mean body, front and side."""
    pv = _pyvista()
    v = asset.mean_vertices.astype(np.float64)
    joints = asset.joints_of(v)
    marks = ps.SurfacePoints(tuple(str(x) for x in asset.landmark_names), asset.faces, asset.landmark_faces,
                             asset.landmark_barycentrics.astype(np.float64))
    tips = sk.bone_tips(joints, marks.leaf_ends(v))
    pl = _plotter(pv, (1, 2), (900, 820))
    for c, side in enumerate((False, True)):
        pl.subplot(0, c)
        pl.add_mesh(_polydata(pv, v, asset.faces), color=SKIN, opacity=0.25, smooth_shading=True)
        for j in range(asset.n_joints):
            pl.add_mesh(pv.Line(joints[j], tips[j]), color="#204a87", line_width=4)
            p = asset.joint_parents[j]
            if p >= 0 and sk.BONE_CHILD[p] != j:
                pl.add_mesh(pv.Line(joints[p], joints[j]), color="#729fcf", line_width=2)
        pl.add_mesh(pv.PolyData(joints), color="#cc0000", point_size=11, render_points_as_spheres=True)
        pl.add_text("front" if not side else "left side", font_size=9, position="upper_left")
        _view(pl, v, side)
    img = pl.screenshot(return_img=True)
    pl.close()
    return _png(img)


def figure_poses(asset) -> bytes:
    """The mean body at the rig's test poses (left side), inverted triangles in red."""
    from matplotlib.colors import ListedColormap

    from .evaluation import POSE_TESTS, inverted_faces

    pv = _pyvista()
    names = list(asset.joint_names)
    n = len(POSE_TESTS)
    pl = _plotter(pv, (1, n), (n * 230, 420))
    for c, (label, joint, axis, degrees) in enumerate(POSE_TESTS):
        pose = np.zeros((asset.n_joints, 3))
        pose[names.index(f"{joint}_l"), axis] = np.radians(degrees)
        v, _ = asset.evaluate(pose=pose)
        inv = inverted_faces(asset, pose)
        mesh = _polydata(pv, v, asset.faces)
        mesh.cell_data["inverted"] = inv.astype(np.float64)
        pl.subplot(0, c)
        pl.add_mesh(mesh, scalars="inverted", cmap=ListedColormap([SKIN, (0.9, 0.0, 0.0)]), clim=(0, 1),
                    show_scalar_bar=False)
        pl.add_text(f"{label}\n{int(inv.sum())} inverted", font_size=7, position="upper_left")
        if joint in ("elbow", "knee"):  # seen along the joint's flexion axis, from the subject's left
            axis_x = asset.joint_orientations[names.index(f"{joint}_l")][:, 0].astype(np.float64)
            _view(pl, v, side=True, direction=axis_x if axis_x[0] > 0 else -axis_x)
        else:
            _view(pl, v, side=False)
    img = pl.screenshot(return_img=True)
    pl.close()
    return _png(img)


# ----------------------------------------------------------------------------- html
def _table(header: list[str], rows: list[list], cls: str = "") -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _auto_landmarks_html(summary) -> str:
    """The scans ``build --landmarks auto`` landmarked with ``statbody fit`` (a ``BuildSummary``; empty when none)."""
    auto = summary.auto_landmarked
    if not auto:
        return ""
    return (f"<h2>Automatic landmarks</h2><p>{len(auto)} scan(s) had no landmark file and were landmarked by "
            f"<code>statbody fit</code> (files in <code>autofit/landmarks/</code>, QA in <code>autofit/metrics.json</code>): "
            f"{html.escape(', '.join(auto))}.</p>")


def _fmt(x, digits: int = 2) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


CSS = """body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1500px;color:#222;padding:0 1em}
h1{font-size:1.6em}h2{margin-top:2em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;font-size:.85em;margin:.5em 0}td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}
th{background:#f2f2f2}td:first-child{text-align:left}img{max-width:100%;border:1px solid #eee}
.fail td{background:#fde8e8}.note{color:#555;font-size:.9em}"""


def write_report(report_dir: Path, build, pca, train: np.ndarray, marks: ps.SurfacePoints) -> Path:
    """Render the figures of ``build`` (a ``shapemodel.build.BuildResult``; its PCA ``pca``, training shapes
    ``train`` (N, k, 3) and landmarks ``marks``) and write ``report_dir/index.html``; returns its path."""
    report_dir = Path(report_dir)
    report_dir.mkdir(parents=True, exist_ok=True)
    asset, run, ids, ev = build.asset, build.registration, build.summary.used, build.evaluation
    t = asset.n_components
    figures = {
        "variance.png": figure_variance(ev, t),
        "curves.png": figure_curves(ev),
        "components.png": figure_components(asset, min(5, t)),
        "registration_error.png": figure_heatmaps(run, ids, marks, np.asarray(asset.faces)),
        "skeleton.png": figure_skeleton(asset),
        "poses.png": figure_poses(asset),
    }
    for name, data in figures.items():
        write_bytes(report_dir / name, data, overwrite=True)
    index = report_dir / "index.html"
    write_bytes(index, _html(build).encode("utf-8"), overwrite=True)
    return index


def _html(build) -> str:
    asset, q, s, ev, ids = build.asset, build.quality, build.summary, build.evaluation, build.summary.used
    meta = asset.metadata
    t = asset.n_components
    gen = ev["generalisation"]
    gen_t = dict(zip(gen["t"], gen["mean_mm"]))
    targets = [
        ["95% of the variance within", "≤ 15 components", str(q.components_for_95_percent)],
        ["leave-one-out generalisation at t = 11", "≤ 12 mm", _fmt(gen_t.get(11)) + " mm"],
        ["largest bone-direction change, b = −3 → +3, any component", "≤ 2°", _fmt(q.max_bone_direction_drift_deg, 3) + "°"],
        ["inverted limb triangles at the test poses", "0", str(q.inverted_limb_triangles)],
        ["regressor vs rule joints over the training shapes (mean / max)", "reported",
         f"{_fmt(q.regressor_vs_rules_mm['mean'])} / {_fmt(q.regressor_vs_rules_mm['max'])} mm"],
    ]
    qa_rows, cls = [], []
    posture = ev["posture"]["per_scan"]
    for sid, entry in sorted(build.registration.per_scan().items()):
        qa = entry.get("qa") or {}
        used = sid in ids
        p = posture.get(sid, {})
        b = p.get("shape_parameters", [])
        qa_rows.append([
            sid, "used" if used else "left out",
            _fmt(qa.get("registration_to_scan_mm", {}).get("mean")), _fmt(qa.get("registration_to_scan_mm", {}).get("p95")),
            _fmt(qa.get("scan_to_registration_mm", {}).get("mean")), _fmt(qa.get("landmark_residual_max_mm"), 1),
            _fmt(100 * qa["filled_fraction"], 1) if "filled_fraction" in qa else "–", qa.get("flipped_triangles", "–"),
            _fmt(qa.get("time_s"), 1), _fmt(p.get("initial_max_deg"), 1), p.get("initial_worst_bone", "–"),
            *[_fmt(x) for x in b[:3]], "; ".join(entry.get("problems") or []) or (s.left_out.get(sid) or ""),
        ])
    per_joint = ev["joints"]["regressor_vs_rules_mm"]
    joint_rows = [[n, _fmt(v["mean"]), _fmt(v["max"])] for n, v in per_joint.items()]
    drift_rows = [[f"PC{i + 1}", _fmt(max(row.values()), 3), max(row, key=row.get)]
                  for i, row in enumerate(ev["posture"]["drift_deg_per_component"])]
    m = ev["measurements"]
    meas_rows = []
    for name, unit in m["units"].items():
        tr, sm = m["training"][name], m["model_samples"][name]
        pc1 = m["per_component_minus3_plus3"][name][0]
        meas_rows.append([name, unit, _fmt(tr["min"], 3), _fmt(tr["max"], 3), _fmt(sm["p2.5"], 3), _fmt(sm["p97.5"], 3),
                          f"{_fmt(pc1[0], 3)} → {_fmt(pc1[1], 3)}", m["definitions"].get(name, "")])
    inv = ev["skinning"]["pose_inversions"]
    inv_rows = [[label, v["side_l"]["limb"], v["side_r"]["limb"], v["side_l"]["all"], v["side_r"]["all"]] for label, v in inv.items()]
    left_out = "".join(f"<li><b>{html.escape(k)}</b>: {html.escape(v)}</li>" for k, v in sorted(s.left_out.items()))
    timing = ", ".join(f"{k} {v:.1f} s" for k, v in s.timings_s.items())
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(meta.get('name', 'body'))} build report</title>
<style>{CSS}</style></head><body>
<h1>{html.escape(meta.get('name', 'body'))} {html.escape(meta.get('asset_version', ''))} — build report</h1>
<p>{s.scans_used} scans used ({len(s.left_out)} left out), {asset.n_vertices} vertices, {t} components
explaining {100 * q.explained_variance:.2f}% of the shape variance, {asset.n_joints} joints, up to
{asset.skin_joint_indices.shape[1]} skin influences per vertex. Created {html.escape(meta.get('created', ''))} by
{html.escape(meta.get('creator', ''))}. Stage times: {html.escape(timing)}.</p>
{'<h2>Left out</h2><ul>' + left_out + '</ul>' if left_out else ''}{_auto_landmarks_html(s)}
<h2>Targets</h2>{_table(['measure', 'target', 'this build'], targets)}
<h2>Compactness</h2><img src="variance.png" alt="cumulative variance against the number of components">
<h2>Generalisation and specificity</h2><img src="curves.png" alt="generalisation and specificity in mm against t">
<h2>Principal components (−3 / 0 / +3 sd, front and side)</h2><img src="components.png" alt="first components at -3, 0 and +3 standard deviations">
<h2>Registration error per scan</h2><p class="note">Distance of every registered vertex to its scan surface, 0–{HEAT_MAX_MM:g} mm{'' if len(ids) <= HEATMAP_MAX_SCANS else f'; the {HEATMAP_MAX_SCANS} scans with the largest mean error of {len(ids)}'}.</p>
<img src="registration_error.png" alt="registration error heat maps per scan">
<h2>Skeleton on the mean body</h2><img src="skeleton.png" alt="skeleton inside the mean body, front and side">
<h2>Rig test poses</h2><p class="note">The mean body with the left joint posed; inverted triangles in red.</p>
<img src="poses.png" alt="the mean body at the test poses">{_table(['pose', 'limb, left', 'limb, right', 'all, left', 'all, right'], inv_rows)}
<h2>Posture drift per component</h2><p class="note">Largest change of any bone direction between b = −3 and b = +3.</p>
{_table(['component', 'max change (°)', 'bone'], drift_rows)}
<h2>Joint regressor vs anatomical rules</h2>{_table(['joint', 'mean (mm)', 'max (mm)'], joint_rows)}
<h2>Measurements</h2><p class="note">The definitions of <code>formats.measure</code> (docs/measurements.md), the same as in <code>statbody fit</code>'s measurements.csv and the viewer.</p>
{_table(['measure', 'unit', 'training min', 'training max', 'model 2.5%', 'model 97.5%', 'PC1 −3 → +3 sd', 'definition'], meas_rows)}
<h2>QA per scan</h2>{_table(['scan', 'status', 'reg→scan mean (mm)', 'reg→scan p95 (mm)', 'scan→reg mean (mm)', 'landmark max (mm)', 'filled (%)', 'flipped', 'time (s)', 'posture fix (°)', 'largest at', 'b1', 'b2', 'b3', 'problems'], qa_rows)}
</body></html>
"""
