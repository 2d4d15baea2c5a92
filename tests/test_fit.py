"""``statbody fit``: the body model fitted to scans without landmarks (shapemodel.scanfit / autofit).

Real numbers on realistic data: a synthetic scan of a known body (``shapemodel.synthetic_scans``, from the
shipped asset, turned to face backwards) fitted with the shipped asset; a dev scan with its landmarks
hidden; meshes that are no standing person; the CLI's outputs, resume and exit codes; the same scan in
other units, axes and heading; the exact LBS derivatives the fit uses.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import trimesh

import formats
from conftest import shared_path
from formats import measure
from formats.jacobian import PosedJacobians
from formats.sections import MeshSections
from shapemodel import synthetic_scans as ss
from shapemodel.autofit import fit_scans
from shapemodel.io import ScanFrame, load_mesh, write_ply
from shapemodel.landmarks import read_landmarks
from shapemodel.scanfit import FitConfig, _Model, fit_scan
from statbody.cli import main

TURN_DEG = 155.0  # the synthetic subject faces (almost) backwards


@pytest.fixture(scope="module")
def asset():
    return formats.load_asset("default")


@pytest.fixture(scope="module")
def model(asset):
    return _Model(asset, FitConfig())


def _turn(vertices: np.ndarray, degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return vertices @ rz.T


@pytest.fixture(scope="module")
def synthetic(asset, tmp_path_factory):
    """One simulated scan (50k vertices, posture +-8 deg, mm, z up) turned by TURN_DEG, and its truth."""
    scan = ss.simulate_scan(asset, ss.ScanSimConfig(n=1, seed=5, vertices=50_000, posture_deg=8.0), 0)
    root = tmp_path_factory.mktemp("synthetic")
    path = root / "scans" / "syn000.ply"
    path.parent.mkdir()
    write_ply(path, _turn(scan.vertices, TURN_DEG), scan.faces)
    truth = {"landmarks": _turn(scan.gt["landmarks"], TURN_DEG), "vertices": _turn(scan.gt["vertices"].astype(float), TURN_DEG),
             "shape": scan.gt["shape"], "yaw_deg": scan.info["yaw_deg"] + TURN_DEG}
    return path, truth


@pytest.fixture(scope="module")
def synthetic_fit(asset, model, synthetic):
    return fit_scan(asset, synthetic[0], FitConfig(), model=model)


# ------------------------------------------------------------------ the derivatives
def test_lbs_jacobian_matches_finite_differences(asset):
    rng = np.random.default_rng(1)
    b, theta = rng.normal(size=asset.n_components), rng.normal(size=(asset.n_joints, 3)) * 0.3
    state = PosedJacobians(asset).pose(b, theta)
    v, _ = asset.evaluate(b, theta)
    assert np.abs(state.vertices - v).max() < 1e-12
    eps = 1e-6
    for i in (0, 5, asset.n_components - 1):
        db = np.zeros_like(b)
        db[i] = eps
        fd = (asset.evaluate(b + db, theta)[0] - v) / eps
        assert np.abs(fd - state.d_shape[:, :, i]).max() < 1e-6 * max(1.0, np.abs(fd).max())
    d_pose = state.d_pose
    for j, c in ((0, 0), (2, 1), (5, 2), (7, 0), (13, 0), (16, 2)):
        dt = np.zeros_like(theta)
        dt[j, c] = eps
        fd = (asset.evaluate(b, theta + dt)[0] - v) / eps
        assert np.abs(fd - d_pose[:, :, j, c]).max() < 1e-5, (j, c)
    force = rng.normal(size=(asset.n_vertices, 3))
    rows_b, rows_p = state.rows(force)
    assert np.allclose(rows_b, np.einsum("na,nat->nt", force, state.d_shape))
    assert np.allclose(rows_p, np.einsum("na,najc->njc", force, d_pose))


# ------------------------------------------------------------------ a known body
def test_fit_finds_a_backwards_facing_known_body(synthetic, synthetic_fit, asset):
    _, truth = synthetic
    r = synthetic_fit
    assert r.quality == "ok", r.problems
    assert (r.frame.units, r.frame.up) == ("mm", "z")
    heading_error = (r.heading_deg - truth["yaw_deg"] + 180.0) % 360.0 - 180.0
    assert abs(heading_error) < 3.0
    err = np.linalg.norm(r.landmarks - truth["landmarks"], axis=1)  # mm, the scan's units
    assert np.median(err) < 4.0 and np.percentile(err, 95) < 15.0, np.round(err, 1)
    # in-sample model: the first components are recovered (sigma units)
    assert np.abs(r.shape[:3] - truth["shape"][:3]).max() < 0.4, (r.shape[:3], truth["shape"][:3])
    qa = r.qa["model_fit"]
    assert qa["explained_fraction"] > 0.97 and qa["scan_to_fit_mm"]["mean"] < 4.0
    assert r.qa["registration"]["scan_to_registration_mm"]["mean"] < 1.2
    assert r.vertices.shape == (asset.n_vertices, 3)


def test_fit_measurements_match_the_truth(synthetic, synthetic_fit, asset):
    """Against the same definitions on the true surface (the body refined as the simulator refines it), with
    the true landmarks: the girths, measured on the scan's own surface, within ISO 20685-1's 9 mm."""
    _, truth = synthetic
    frame = ScanFrame("mm", "z")
    v = frame.to_canonical(truth["vertices"])
    names = [str(n) for n in asset.landmark_names]
    dense_v, dense_f = ss.butterfly(v, asset.faces)
    true = measure.measurements(dense_v, dict(zip(names, asset.landmarks_of(v))), MeshSections(dense_f))
    fit = synthetic_fit.measurements
    assert set(fit) == set(measure.DEFINITIONS)
    for name, tol_mm in {"stature": 4, "crotch_height": 4, "biacromial_breadth": 6, "arm_length": 8,
                         "trochanterion_height": 6, "neck_girth": 9, "chest_girth": 9, "waist_girth": 9, "hip_girth": 9,
                         "thigh_girth": 9, "upper_arm_girth": 9}.items():
        assert abs(fit[name] - true[name]) * 1000 < tol_mm, (name, fit[name], true[name])
    assert abs(fit["volume"] - true["volume"]) < 1.5  # litres


@pytest.fixture(scope="module")
def dev_fit(asset, model, tmp_path_factory):
    """A dev scan (fingers and toes scanned) fitted with its landmarks hidden, and its true landmarks."""
    dev = shared_path("bodyscans", "dev")
    bare = tmp_path_factory.mktemp("dev") / "dev007.ply"
    shutil.copy(dev / "scans" / "dev007.ply", bare)  # alone: no landmark file beside it
    with np.load(dev / "gt" / "dev007.npz", allow_pickle=False) as z:
        true = z["vertices"][z["landmark_vertex"]].astype(np.float64)
    return bare, fit_scan(asset, bare, FitConfig(), model=model), true


def test_fit_dev_scan_with_its_landmarks_hidden(asset, dev_fit):
    dev = shared_path("bodyscans", "dev")
    _, r, true = dev_fit
    assert r.quality == "ok", r.problems
    err = np.linalg.norm(r.landmarks - true, axis=1)
    assert np.median(err) < 6.0 and np.percentile(err, 95) < 20.0, np.round(err, 1)
    names = [str(n) for n in asset.landmark_names]
    tips = [err[names.index(f"hand_tip_{s}")] for s in "lr"]  # the fingertips: the ends of the scanned hands
    assert max(tips) < 5.0, tips
    assert abs(r.measurements["stature"] * 1000 - json.loads((dev / "manifest.json").read_text())["subjects"][7]["stature_mm"]) < 6.0


def test_second_warp_and_twist_prior(dev_fit, model):
    """The second warp runs on every scan (through the first registration's landmarks), and the twist prior
    covers exactly the turns about the bone (local y) of the shoulders, elbows and hips."""
    _, r, true = dev_fit
    warp = r.qa["refinement"]["warp"]
    assert warp["second"]["iterations"] >= 1, warp
    twist = {(model.joint_names[j], int(c)) for j, c in zip(*np.nonzero(model.twist))}
    assert twist == {(f"{j}_{s}", 1) for j in ("shoulder", "elbow", "hip") for s in "lr"}, twist
    # the registration's landmarks are where the second warp held them: on the scan, near the truth
    err = np.linalg.norm(r.landmarks - true, axis=1)
    assert np.median(err) < 6.0, np.round(err, 1)


def test_hand_tips_are_the_ends_of_the_hands(dev_fit, model):
    """The hand tips are the scan's farthest points along the hand near the fitted tip (shapemodel.extremal):
    a prediction 20 mm sideways, on a neighbouring finger, finds the same fingertip; the registration holds it;
    the soft maximum finds the same end and barely moves when the hand's axis tilts."""
    from scipy.spatial import cKDTree

    from shapemodel.extremal import extremal_landmarks
    from shapemodel.scanfit import REGIONS

    path, r, _ = dev_fit
    names = [str(n) for n in model.asset.landmark_names]
    v, _ = load_mesh(path)
    scan = r.frame.to_canonical(v)
    tree, nearest, regions = cKDTree(scan), cKDTree(r.vertices_canonical), np.array(list(REGIONS) + [""])
    region_of = lambda pts: regions[model.region[nearest.query(pts)[1]]]  # noqa: E731
    found, shift = extremal_landmarks(names, r.landmarks_canonical, scan, tree, region_of, 0.05)
    assert set(shift) == {"hand_tip_l", "hand_tip_r", "toe_tip_l", "toe_tip_r"}
    for side in "lr":
        i = names.index(f"hand_tip_{side}")
        assert np.linalg.norm(r.landmarks_canonical[i] - found[i]) < 3e-3, side  # held by the registration
        aside = np.cross(found[i] - found[names.index(f"stylion_{side}")], [0.0, 0.0, 1.0])
        moved = r.landmarks_canonical.copy()
        moved[i] += 0.02 * aside / np.linalg.norm(aside)
        again, _ = extremal_landmarks(names, moved, scan, tree, region_of, 0.05)
        assert np.linalg.norm(again[i] - found[i]) < 2e-3, side
    # the soft maximum (fit's default, 1 mm): the same end of the hand, and a continuous function of the axis --
    # the stylion moved by up to 3 mm (the axis tilted by ~1 deg) moves the soft tip by well under a millimetre
    soft, _ = extremal_landmarks(names, r.landmarks_canonical, scan, tree, region_of, 0.05, softness=1e-3)
    rng = np.random.default_rng(0)
    for side in "lr":
        i, j = names.index(f"hand_tip_{side}"), names.index(f"stylion_{side}")
        assert np.linalg.norm(soft[i] - found[i]) < 3e-3, side
        tilted = []
        for _ in range(6):
            moved = r.landmarks_canonical.copy()
            moved[j] += rng.uniform(-3e-3, 3e-3, 3)
            tilted.append(extremal_landmarks(names, moved, scan, tree, region_of, 0.05, softness=1e-3)[0][i])
        assert np.linalg.norm(np.array(tilted) - soft[i], axis=1).max() < 1e-3, side


def test_fit_same_scan_in_metres_y_up_other_heading_gives_the_same_landmarks(asset, model, synthetic, synthetic_fit, tmp_path):
    path, _ = synthetic
    v, f = load_mesh(path)
    src, dst = ScanFrame("mm", "z"), ScanFrame("m", "y")
    moved = tmp_path / "moved.ply"
    write_ply(moved, dst.from_canonical(_turn(src.to_canonical(v), -100.0)), f)
    r = fit_scan(asset, moved, FitConfig(), model=model)
    assert (r.frame.units, r.frame.up) == ("m", "y")
    back = src.from_canonical(_turn(dst.to_canonical(r.landmarks), 100.0))
    assert np.linalg.norm(back - synthetic_fit.landmarks, axis=1).max() < 2.0


# ------------------------------------------------------------------ bad input
def _upper_half(v: np.ndarray, f: np.ndarray):
    keep = v[:, 2] > v[:, 2].min() + 0.55 * np.ptp(v[:, 2])
    faces = f[keep[f].all(axis=1)]
    used = np.unique(faces)
    remap = -np.ones(len(v), np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[faces]


def test_not_a_standing_person_is_flagged_with_the_reason(asset, model, synthetic, tmp_path):
    v, f = load_mesh(synthetic[0])
    cube = trimesh.creation.box(extents=(600.0, 600.0, 600.0)).subdivide().subdivide().subdivide()
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=850.0)
    meshes = {"cube": (cube.vertices, cube.faces), "sphere": (sphere.vertices, sphere.faces),
              "two_people": (np.vstack([v, v + [700.0, 0.0, 0.0]]), np.vstack([f, f + len(v)])),
              "upper_half": _upper_half(v, f)}
    for name, (vv, ff) in meshes.items():
        write_ply(tmp_path / f"{name}.ply", np.asarray(vv), np.asarray(ff))
        r = fit_scan(asset, tmp_path / f"{name}.ply", FitConfig(), model=model)
        assert r.quality == "flagged", name
        assert "explains only" in r.problems[0], (name, r.problems)
        assert r.qa["model_fit"]["explained_fraction"] < 0.7, name
        if name == "upper_half":
            regions = r.qa["model_fit"]["regions"]
            assert any(p.startswith(("left leg", "right leg")) for p in r.problems), r.problems
            assert min(regions["left leg"]["coverage"], regions["right leg"]["coverage"]) < 0.9 or \
                max(regions["left leg"]["mean_mm"], regions["right leg"]["mean_mm"]) > 20


def test_a_region_that_fits_poorly_is_named(asset, model, synthetic, synthetic_fit, tmp_path):
    """The scan's left arm swollen by 50 mm (a thick sleeve): no shape or pose of the model explains one arm
    alone, and the flag names the region with its residual in mm."""
    from scipy.spatial import cKDTree

    from shapemodel.geometry import vertex_normals
    from shapemodel.scanfit import REGIONS

    v, f = load_mesh(synthetic[0])
    _, nearest = cKDTree(synthetic_fit.vertices).query(v)
    arm = model.region[nearest] == list(REGIONS).index("left arm")
    swollen = v + 50.0 * arm[:, None] * vertex_normals(v, f)
    write_ply(tmp_path / "swollen.ply", swollen, f)
    r = fit_scan(asset, tmp_path / "swollen.ply", FitConfig(), model=model)
    assert r.quality == "flagged"
    named = [p for p in r.problems if p.startswith("left arm: ")]
    assert named and named[0].endswith(" mm") and float(named[0].split()[2]) > 20, r.problems
    assert not any(p.startswith(("head", "torso", "right arm", "left leg", "right leg")) for p in r.problems), r.problems


# ------------------------------------------------------------------ the command
def test_cli_fit_outputs_resume_and_exit_codes(synthetic, tmp_path, capsys, asset):
    scans = tmp_path / "scans"
    scans.mkdir()
    shutil.copy(synthetic[0], scans / "good.ply")
    (scans / "broken.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    out = tmp_path / "out"
    assert main(["fit", str(scans), "--out", str(out), "--workers", "1", "--no-progress"]) == 1  # one scan unusable
    printed = capsys.readouterr().out
    assert "ERROR    broken" in printed
    reg = trimesh.load(out / "registrations" / "good.ply", process=False)
    assert len(reg.vertices) == asset.n_vertices and np.array_equal(reg.faces, asset.faces)
    lm_csv, lm_pp = read_landmarks(out / "landmarks" / "good.csv"), read_landmarks(out / "landmarks" / "good.pp")
    assert list(lm_csv) == [str(n) for n in asset.landmark_names]
    assert max(np.abs(np.subtract(lm_csv[n], lm_pp[n])).max() for n in lm_csv) < 1e-3
    rows = (out / "measurements.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert header[0] == "id" and "stature_mm" in header and "volume_l" in header and header[-1] == "quality"
    assert len(rows) == 2 and rows[1].startswith("good,")
    metrics = json.loads((out / "metrics.json").read_text())
    entry = metrics["scans"]["good"]
    assert entry["quality"] == "ok" and entry["units"] == "mm" and entry["up"] == "z"
    assert len(entry["shape_sigma"]) == asset.n_components and "fit_to_scan_mm" in entry["qa"]["model_fit"]
    assert metrics["scans"]["broken"]["status"] == "error" and "broken.ply" in metrics["scans"]["broken"]["reason"]
    # a rerun resumes: nothing is fitted again
    stamp = (out / "cache" / "good.npz").stat().st_mtime_ns
    (scans / "broken.ply").unlink()
    assert main(["fit", str(scans), "--out", str(out), "--workers", "1", "--no-progress"]) == 2  # other scans: refused
    assert main(["fit", str(scans), "--out", str(out), "--workers", "1", "--no-progress", "--overwrite"]) == 0
    assert (out / "cache" / "good.npz").stat().st_mtime_ns == stamp
    assert not (out / "landmarks" / "broken.csv").exists()
    # the landmark files feed straight back into register
    (scans / "landmarks").mkdir()
    shutil.copy(out / "landmarks" / "good.pp", scans / "landmarks" / "good.pp")
    assert main(["register", str(scans), "--out", str(tmp_path / "reg"), "--workers", "1", "--no-progress"]) == 0


def test_fit_scans_api_names_errors_and_keeps_the_rest(synthetic, tmp_path, asset):
    with pytest.raises(Exception, match="no scans"):
        fit_scans(tmp_path, tmp_path / "out", asset)
    run = fit_scans({"a": synthetic[0], "gone": tmp_path / "missing.ply"}, tmp_path / "out2", asset, progress=False)
    assert set(run.results) == {"a"} and "does not exist" in run.errors["gone"] and run.exit_code == 1


# ------------------------------------------------------------------ build --landmarks auto
def test_build_with_automatic_landmarks(asset, tmp_path):
    """Three simulated scans, two of them without landmark files: fitted first, then built as usual."""
    from shapemodel.build import BuildConfig, build_model

    data = tmp_path / "data"
    ss.simulate_scans(asset, data, ss.ScanSimConfig(n=3, seed=3, vertices=30_000), progress=False)
    bare = ["syn001", "syn002"]
    for sid in bare:
        for suffix in (".pp", ".csv"):
            (data / "landmarks" / f"{sid}{suffix}").unlink()
    out = tmp_path / "model"
    result = build_model(data, out, BuildConfig(components=2, landmarks="auto", usd="none", specificity_samples=10,
                                                measurement_samples=5, max_eval_components=2), progress=False)
    summary = result.summary
    assert summary.auto_landmarked == bare and summary.scans_used == 3
    assert {s["id"]: s.get("landmarks_by") for s in result.asset.metadata["sources"]} == \
        {"syn000": None, "syn001": "statbody fit", "syn002": "statbody fit"}
    names = [str(n) for n in asset.landmark_names]
    for sid in bare:
        found = read_landmarks(out / "autofit" / "landmarks" / f"{sid}.pp")
        with np.load(data / "gt" / f"{sid}.npz", allow_pickle=False) as z:
            true = z["landmarks"].astype(np.float64)
        err = np.linalg.norm(np.array([found[n] for n in names]) - true, axis=1)
        assert np.median(err) < 5.0, (sid, np.round(err, 1))
        assert (out / "registrations" / f"{sid}.ply").is_file()
    page = (out / "report" / "index.html").read_text()
    assert "Automatic landmarks" in page and "syn001, syn002" in page


def test_use_landmarks_constrains_the_fit(asset, model, synthetic, tmp_path):
    """With --use-landmarks a landmark file beside the scan gives the frame and joins the fit."""
    from shapemodel.landmarks import csv_text

    path, truth = synthetic
    scan = tmp_path / "syn000.ply"
    shutil.copy(path, scan)
    names = [str(n) for n in asset.landmark_names]
    (tmp_path / "syn000.csv").write_text(csv_text(names, truth["landmarks"]))
    r = fit_scan(asset, scan, FitConfig(use_landmarks=True), model=model)
    assert r.landmark_path == str(tmp_path / "syn000.csv") and r.quality == "ok", r.problems
    assert r.frame.detected.get("up_axis_cos", 0) > 0.9  # the frame came from the landmarks (register's rule)
    err = np.linalg.norm(r.landmarks - truth["landmarks"], axis=1)
    assert np.median(err) < 3.0 and err.max() < 10.0, np.round(err, 1)
    assert r.qa["refinement"]["warp"]["held_landmarks"] == names
