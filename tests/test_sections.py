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
from formats.sections import MeshSections, hull_perimeter

REPO = Path(__file__).resolve().parents[1]


def scipy_perimeter(points: np.ndarray) -> float:
    hull = points[ConvexHull(points).vertices]
    return float(np.linalg.norm(hull - np.roll(hull, 1, axis=0), axis=1).sum())


def test_hull_perimeter_equals_qhull():
    rng = np.random.default_rng(3)
    for n in (3, 4, 10, 200, 2000):
        pts = rng.normal(size=(n, 2)) * rng.uniform(0.01, 1.0, 2)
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
        "from formats.sections import MeshSections\n"
        "d = np.load(sys.argv[1])\n"
        "lm = dict(zip(json.loads(sys.argv[2]), d['lm']))\n"
        "print(json.dumps(measurements(d['v'], lm, MeshSections(d['f']))))\n"
    )
    path = tmp_path / "measure_input.npz"
    np.savez(path, v=v, lm=np.stack(list(lm.values())), f=asset.faces)
    out = subprocess.run([sys.executable, "-c", code, str(path), json.dumps(list(lm))], capture_output=True,
                         text=True, cwd=REPO, check=True)
    got = json.loads(out.stdout)
    assert set(got) == set(DEFINITIONS)
    for name, value in expected.items():
        assert got[name] == pytest.approx(value, abs=1e-12, nan_ok=True), name
