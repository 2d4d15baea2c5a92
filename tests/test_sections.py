"""formats.sections and formats.measure: the one section/measurement implementation, numpy only (the
Blender add-on bundles it; Blender has no scipy)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from formats import load_asset
from formats.measure import DEFINITIONS, measurements
from formats.sections import DenseSurface, MeshSections, hull_perimeter

REPO = Path(__file__).resolve().parents[1]


def scipy_perimeter(points: np.ndarray) -> float:
    hull = points[ConvexHull(points).vertices]
    return float(np.linalg.norm(hull - np.roll(hull, 1, axis=0), axis=1).sum())


def test_hull_perimeter_equals_qhull():
    rng = np.random.default_rng(3)
    for n in (3, 4, 10, 200, 2000):
        pts = rng.normal(size=(n, 2)) * rng.uniform(0.01, 1.0, 2)
        assert hull_perimeter(pts) == pytest.approx(scipy_perimeter(pts), rel=1e-12)
    # dense loops (a scan's section: every point near the hull) and grids (repeated extreme points)
    ring = np.c_[np.cos(np.linspace(0, 6.2, 500)), 0.6 * np.sin(np.linspace(0, 6.2, 500))] + rng.normal(0, 1e-3, (500, 2))
    grid = np.c_[rng.integers(0, 4, 300), rng.integers(0, 3, 300)].astype(float)
    for pts in (ring, grid):
        assert hull_perimeter(pts) == pytest.approx(scipy_perimeter(pts), rel=1e-12)
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0], [0.5, 0.5], [1, 1]], float)  # collinear, inner, repeated
    assert hull_perimeter(square) == pytest.approx(4.0, rel=1e-12)
    assert np.isnan(hull_perimeter(square[:2]))


def test_torso_section_girth_of_the_default_body():
    asset = load_asset()
    v = asset.mean_vertices.astype(np.float64)
    lm = dict(zip((str(n) for n in asset.landmark_names), asset.landmarks_of(v)))
    z = lm["omphalion"][2]
    loop = MeshSections(asset.faces).loop(v, np.array([0.0, 0.0, z]), np.array([0.0, 0.0, 1.0]),
                                          (lm["asis_l"] + lm["asis_r"]) / 2 + np.array([0.0, 0.08, 0.0]))
    assert loop.girth == pytest.approx(scipy_perimeter(loop.points_2d), rel=1e-12)
    assert 0.6 < loop.girth < 1.2 and loop.girth <= loop.perimeter + 1e-12  # a waist; the hull is never longer


@pytest.fixture(scope="module")
def dense_body():
    """The default body (3000 vertices) and the same body refined to ~48k vertices (two Loop subdivisions:
    the smooth surface a scanner would see), with the coarse body's landmarks."""
    import trimesh

    asset = load_asset()
    v, f = asset.mean_vertices.astype(np.float64), asset.faces.astype(np.int64)
    dv, df = trimesh.remesh.subdivide_loop(v, f, iterations=2)
    lm = dict(zip((str(n) for n in asset.landmark_names), asset.landmarks_of(v)))
    return v, f, dv, df, lm


def test_girths_on_a_dense_surface_lose_nothing_to_the_coarse_mesh(dense_body):
    """Measured on the dense surface (the coarse mesh selecting the loops), the girths and the crotch equal
    the dense mesh's own; the coarse mesh alone misses them by millimetres (its resolution). Landmark
    lengths, stature and volume stay the coarse mesh's."""
    v, f, dv, df, lm = dense_body
    dense = measurements(dv, lm, MeshSections(df))
    coarse = measurements(v, lm, MeshSections(f))
    both = measurements(v, lm, MeshSections(f), DenseSurface(dv, df))
    girths = [n for n in DEFINITIONS if n.endswith("_girth")]
    for name in girths:
        assert both[name] == pytest.approx(dense[name], abs=1e-4), name  # 0.1 mm
    assert max(abs(coarse[n] - dense[n]) for n in girths) > 3e-3  # the coarse mesh alone is millimetres off
    floor_shift = dv[:, 2].min() - v[:, 2].min()  # heights are measured from the coarse mesh's floor
    assert both["crotch_height"] == pytest.approx(dense["crotch_height"] + floor_shift, abs=1e-6)
    for name in ("stature", "trochanterion_height", "biacromial_breadth", "arm_length", "volume"):
        assert both[name] == coarse[name], name


def test_girths_bridge_the_holes_of_the_dense_surface(dense_body, monkeypatch):
    """Holes in the scan where sections pass (the side of the waist, the front of the chest, the crotch): the
    coarse mesh's own section points fill the gaps, so the girths stay within 1.5 mm of the complete
    surface's (without them the hull cuts across the holes: 9-14 mm short); the crotch falls back to the
    coarse mesh's when the ray goes through the hole."""
    from formats import measure

    v, f, dv, df, lm = dense_body
    full = measurements(v, lm, MeshSections(f), DenseSurface(dv, df))
    z_waist = lm["omphalion"][2]
    z_chest = z_waist + measure.PARAMETERS["chest_fraction"] * (lm["suprasternale"][2] - z_waist)
    waist = dv[(np.abs(dv[:, 2] - z_waist) < 0.005) & (np.abs(dv[:, 0] - lm["omphalion"][0]) < 0.25)]
    chest = dv[(np.abs(dv[:, 2] - z_chest) < 0.005) & (dv[:, 1] < lm["suprasternale"][1])]
    crotch = np.append((lm["trochanterion_l"][:2] + lm["trochanterion_r"][:2]) / 2, full["crotch_height"] + v[:, 2].min())
    centre = dv[df].mean(axis=1)
    holes = [(waist[np.argmax(waist[:, 0])], 0.06), (chest[np.argmin(chest[:, 1])], 0.06), (crotch, 0.05)]
    holed = DenseSurface(dv, df[np.all([np.linalg.norm(centre - c, axis=1) > r for c, r in holes], axis=0)])
    got = measurements(v, lm, MeshSections(f), holed)
    for name in DEFINITIONS:
        if name.endswith("_girth"):
            assert got[name] == pytest.approx(full[name], abs=1.5e-3), name
    assert got["crotch_height"] == measurements(v, lm, MeshSections(f))["crotch_height"]  # the coarse mesh's
    monkeypatch.setitem(measure.SURFACE, "gap_m", 10.0)  # the coarse mesh's points never fill a gap
    unbridged = measurements(v, lm, MeshSections(f), holed)
    assert full["waist_girth"] - unbridged["waist_girth"] > 5e-3 and full["chest_girth"] - unbridged["chest_girth"] > 5e-3


def test_measurements_need_no_scipy(tmp_path):
    """The measurement module imports and measures with scipy unavailable, and gives the same numbers."""
    asset = load_asset()
    v = asset.shaped_vertices(np.linspace(-1.0, 1.0, asset.n_components))
    lm = dict(zip((str(n) for n in asset.landmark_names), asset.landmarks_of(v)))
    expected = measurements(v, lm, MeshSections(asset.faces))
    code = (
        "import sys, json, numpy as np\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] == 'scipy':\n"
        "            raise ImportError('scipy blocked')\n"
        "sys.meta_path.insert(0, Block())\n"
        "from formats.measure import measurements\n"
        "from formats.sections import DenseSurface, MeshSections\n"
        "d = np.load(sys.argv[1])\n"
        "lm = dict(zip(json.loads(sys.argv[2]), d['lm']))\n"
        "print(json.dumps([measurements(d['v'], lm, MeshSections(d['f'])),\n"
        "                  measurements(d['v'], lm, MeshSections(d['f']), DenseSurface(d['v'], d['f']))]))\n"
    )
    path = tmp_path / "measure_input.npz"
    np.savez(path, v=v, lm=np.stack(list(lm.values())), f=asset.faces)
    out = subprocess.run([sys.executable, "-c", code, str(path), json.dumps(list(lm))], capture_output=True,
                         text=True, cwd=REPO, check=True)
    got, on_itself = json.loads(out.stdout)
    assert set(got) == set(on_itself) == set(DEFINITIONS)
    for name, value in expected.items():
        assert got[name] == pytest.approx(value, abs=1e-12, nan_ok=True), name
        assert on_itself[name] == pytest.approx(value, abs=1e-9, nan_ok=True), name  # a mesh as its own surface
