"""The scan simulator (``statbody synth scans``): scanner-like output with exact ground truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

import formats
from formats.atomic import OutputError
from shapemodel import geometry, io, landmarks
from shapemodel import synthetic_scans as ss

VERTICES = 40_000  # smaller than the 120k default to keep the suite fast; the method is the same


@pytest.fixture(scope="module")
def asset():
    return formats.load_asset("default")


@pytest.fixture(scope="module")
def scan_set(tmp_path_factory, asset):
    out = tmp_path_factory.mktemp("synth") / "set"
    ss.simulate_scans(asset, out, ss.ScanSimConfig(n=2, seed=7, vertices=VERTICES), progress=False)
    return out


def _true_surface(gt_vertices, asset):
    """The smooth surface that was scanned (butterfly of the ground truth), as a SurfaceQuery."""
    v, f = ss.butterfly(np.asarray(gt_vertices, np.float64), asset.faces)
    return geometry.SurfaceQuery(v, f)


def _body_component(vertices, faces):
    n, labels = geometry.vertex_components(faces, len(vertices))
    sizes = np.bincount(labels)
    return labels == int(np.argmax(sizes)), labels, sizes


def test_layout_and_manifest_match_the_dev_set(scan_set):
    manifest = json.loads((scan_set / "manifest.json").read_text())
    for key in ("units", "up", "noise_mm", "landmark_noise_mm", "pose_deg", "edge_mm", "seed", "subjects"):
        assert key in manifest
    assert [s["id"] for s in manifest["subjects"]] == ["syn000", "syn001"]
    scheme = landmarks.load_scheme(None)  # the dev scheme: every name must be there
    for s in manifest["subjects"]:
        for key in ("file", "landmarks", "stature_mm", "n_vertices", "n_faces", "yaw_deg", "params"):
            assert key in s
        v, f = io.load_mesh(scan_set / s["file"])
        assert (len(v), len(f)) == (s["n_vertices"], s["n_faces"])
        assert (scan_set / s["file"]).read_bytes().startswith(b"ply\nformat binary_little_endian")
        pp = landmarks.read_landmarks(scan_set / s["landmarks"])
        csv = landmarks.read_landmarks((scan_set / s["landmarks"]).with_suffix(".csv"))
        assert set(pp) == set(scheme.names) == set(csv)
        np.testing.assert_allclose([pp[n] for n in scheme.names], [csv[n] for n in scheme.names], atol=1e-5)
        gt = np.load(scan_set / "gt" / f"{s['id']}.npz", allow_pickle=False)
        for key in ("vertices", "faces", "landmark_vertex", "landmark_names", "stature_mm", "landmarks", "shape", "pose"):
            assert key in gt.files
        assert float(gt["stature_mm"]) == pytest.approx(s["stature_mm"], abs=0.05)
        assert not list(scan_set.rglob(".*partial*"))  # atomic writes leave no temporaries


def test_new_dense_topology(scan_set, asset):
    v, f = io.load_mesh(scan_set / "scans" / "syn000.ply")
    gt = np.load(scan_set / "gt" / "syn000.npz", allow_pickle=False)
    assert abs(len(v) - VERTICES) < 0.15 * VERTICES  # about the requested size
    assert len(v) > 10 * asset.n_vertices
    # not the template's vertices: almost no ground-truth vertex coincides with a scan vertex
    from scipy.spatial import cKDTree

    d, _ = cKDTree(v).query(gt["vertices"].astype(np.float64))
    assert np.mean(d < 1e-3) < 0.01  # mm units: less than 1% within a micrometre
    np.testing.assert_array_equal(gt["faces"], asset.faces)  # the ground truth keeps the asset topology
    assert gt["vertices"].shape == (asset.n_vertices, 3)


def test_ground_truth_is_the_posed_asset_in_the_scan_frame(scan_set, asset):
    gt = np.load(scan_set / "gt" / "syn001.npz", allow_pickle=False)
    v, _ = asset.evaluate(shape=gt["shape"], pose=gt["pose"])
    m = gt["to_scan"]
    np.testing.assert_allclose(v @ m[:3, :3].T + m[:3, 3], gt["vertices"], atol=0.01)  # mm, float32 storage
    assert gt["stature_mm"] == pytest.approx(np.ptp(gt["vertices"][:, 2]), abs=0.01)
    lm = asset.landmarks_of(gt["vertices"].astype(np.float64))
    assert np.linalg.norm(lm - gt["landmarks"], axis=1).max() < 8.0  # true landmarks on the smooth surface
    nearest = gt["vertices"][gt["landmark_vertex"]]
    assert np.linalg.norm(nearest - gt["landmarks"], axis=1).max() < 40.0  # a vertex of the landmark's face
    assert np.abs(np.degrees(gt["pose"])).max() <= 4.0 + 1e-9


def test_holes_where_a_scanner_leaves_them(scan_set, asset):
    v, f = io.load_mesh(scan_set / "scans" / "syn000.ply")
    gt = np.load(scan_set / "gt" / "syn000.npz", allow_pickle=False)
    gv = gt["vertices"].astype(np.float64)
    gn = geometry.vertex_normals(gv, asset.faces)
    missing = geometry.SurfaceQuery(v, f).closest(gv).distance > 4.0  # mm; noise is 0.7 mm
    names = list(gt["joint_names"])
    joints = gt["joints"]
    z = gv[:, 2]

    def near(point, radius_mm):
        return np.linalg.norm(gv - point, axis=1) < radius_mm

    sole = (z < z.min() + 10) & (gn[:, 2] < -0.7)
    crown = near(gv[np.argmax(z)], 25)
    armpits = near(joints[names.index("shoulder_l")] - [0, 0, 60], 60) | near(joints[names.index("shoulder_r")] - [0, 0, 60], 60)
    crotch = near(0.5 * (joints[names.index("hip_l")] + joints[names.index("hip_r")]) - [0, 0, 80], 60)
    chest = (gn[:, 1] < -0.8) & (z > 1100) & (z < 1400) & (np.abs(gv[:, 0] - joints[0, 0]) < 120)
    assert sole.sum() > 5 and crown.sum() >= 3 and armpits.sum() > 10 and crotch.sum() > 5 and chest.sum() > 10
    assert missing[sole].mean() > 0.3
    assert missing[crown].mean() > 0.5
    assert missing[armpits].mean() > 0.05
    assert missing[crotch].mean() > 0.05
    assert missing[chest].mean() == 0.0  # open, front-facing surface is measured
    assert 0.03 < missing.mean() < 0.25
    assert geometry.manifold_report(f).boundary_edges > 100  # the scan is open


def test_noise_level_matches_the_request(tmp_path, asset):
    for noise in (0.7, 2.0):
        scan = ss.simulate_scan(asset, ss.ScanSimConfig(noise_mm=noise, vertices=VERTICES, seed=3), 0)
        body, labels, sizes = _body_component(scan.vertices, scan.faces)
        d = _true_surface(scan.gt["vertices"], asset).closest(scan.vertices[body]).distance  # mm
        rms = float(np.sqrt(np.mean(d**2)))
        assert rms == pytest.approx(noise, rel=0.1), f"requested {noise} mm, measured RMS {rms:.3f} mm"


def test_floating_blobs_are_separate_and_off_the_body(scan_set, asset):
    v, f = io.load_mesh(scan_set / "scans" / "syn000.ply")
    gt = np.load(scan_set / "gt" / "syn000.npz", allow_pickle=False)
    body, labels, sizes = _body_component(v, f)
    manifest = json.loads((scan_set / "manifest.json").read_text())
    expected = manifest["subjects"][0]["params"]["floaters"]
    small = [c for c in range(len(sizes)) if c != labels[body][0] and sizes[c] < 0.01 * sizes.max()]
    assert 2 <= expected <= 5
    assert len(small) >= expected
    centres = np.array([v[labels == c].mean(axis=0) for c in small])
    d = _true_surface(gt["vertices"], asset).closest(centres).distance
    assert (d > 20).sum() >= expected  # the blobs float 3-15 cm off the body (mm)


def test_landmarks_have_the_requested_annotation_noise(asset):
    errors = {}
    for sigma in (0.0, 2.5):
        e = []
        for i in range(2):
            scan = ss.simulate_scan(asset, ss.ScanSimConfig(landmark_noise_mm=sigma, vertices=VERTICES, seed=11), i)
            body, _, _ = _body_component(scan.vertices, scan.faces)
            q = geometry.SurfaceQuery(scan.vertices, scan.faces)
            assert q.closest(scan.landmarks).distance.max() < 1e-3  # snapped onto the scan (mm)
            e.append(np.linalg.norm(scan.landmarks - scan.gt["landmarks"], axis=1))
        errors[sigma] = np.concatenate(e)
    # sigma = 0: only scan noise and holes move them; sigma = 2.5 per axis, snapped: ~3 mm typical error
    assert np.median(errors[0.0]) < 1.5
    assert 2.0 < np.median(errors[2.5]) < 4.5
    assert np.median(errors[2.5]) > np.median(errors[0.0]) + 1.0


def test_units_and_axes_round_trip(tmp_path, asset):
    scheme = landmarks.load_scheme(None)
    base = ss.simulate_scan(asset, ss.ScanSimConfig(vertices=20_000, seed=5, units="mm", up="z"), 0)
    for units, up in (("m", "y"), ("cm", "z"), ("mm", "y")):
        out = tmp_path / f"{units}-{up}"
        ss.simulate_scans(asset, out, ss.ScanSimConfig(n=1, vertices=20_000, seed=5, units=units, up=up), progress=False)
        v, _ = io.load_mesh(out / "scans" / "syn000.ply")
        lm, _ = landmarks.load_scan_landmarks(out / "scans" / "syn000.ply", scheme)
        frame = io.detect_frame(v, lm, scheme)  # what a user's pipeline would detect
        assert (frame.units, frame.up) == (units, up)
        np.testing.assert_allclose(frame.to_canonical(v) * 1000, base.vertices, atol=0.05)  # mm (float32 files)
        np.testing.assert_allclose(frame.to_canonical(lm) * 1000, base.landmarks, atol=0.01)
        gt = np.load(out / "gt" / "syn000.npz", allow_pickle=False)
        np.testing.assert_allclose(frame.to_canonical(gt["vertices"]) * 1000, base.gt["vertices"], atol=0.05)
        assert float(gt["stature_mm"]) == pytest.approx(float(base.gt["stature_mm"]))
        if up == "y":  # +Y up, subject facing +Z: the toes are in front of the heels along +Z
            idx = [list(gt["landmark_names"]).index(n) for n in ("toe_tip_l", "heel_l")]
            assert gt["landmarks"][idx[0], 2] > gt["landmarks"][idx[1], 2]
            assert np.ptp(v[:, 1]) > 3 * np.ptp(v[:, 2])


def test_deterministic_for_a_seed(tmp_path, asset):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    config = ss.ScanSimConfig(n=2, seed=21, vertices=15_000)
    ss.simulate_scans(asset, a, config, progress=False)
    ss.simulate_scans(asset, b, config, progress=False)
    ss.simulate_scans(asset, c, ss.ScanSimConfig(n=1, seed=21, vertices=15_000), progress=False)
    for rel in ("scans/syn000.ply", "scans/syn001.ply", "landmarks/syn001.pp", "landmarks/syn000.csv"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    assert (a / "scans/syn000.ply").read_bytes() == (c / "scans/syn000.ply").read_bytes()  # independent of n
    assert (a / "scans/syn000.ply").read_bytes() != (a / "scans/syn001.ply").read_bytes()
    other = ss.simulate_scan(asset, ss.ScanSimConfig(seed=22, vertices=15_000), 0)
    v, _ = io.load_mesh(a / "scans/syn000.ply")
    assert len(v) != len(other.vertices) or not np.allclose(v, other.vertices)


def test_existing_output_is_never_overwritten_silently(tmp_path, asset):
    out = tmp_path / "set"
    config = ss.ScanSimConfig(n=1, vertices=8_000)
    ss.simulate_scans(asset, out, config, progress=False)
    before = (out / "manifest.json").read_bytes()
    with pytest.raises(OutputError, match="already holds a scan set"):
        ss.simulate_scans(asset, out, config, progress=False)
    assert (out / "manifest.json").read_bytes() == before
    ss.simulate_scans(asset, out, ss.ScanSimConfig(n=1, vertices=8_000, seed=1), overwrite=True, progress=False)
    assert (out / "manifest.json").read_bytes() != before


@pytest.mark.parametrize("bad, match", [
    (dict(units="inch"), "units"), (dict(up="x"), "up"), (dict(n=0), "n must"), (dict(vertices=10), "vertices"),
    (dict(noise_mm=-1.0), "noise_mm"), (dict(landmark_noise_mm=float("nan")), "landmark_noise_mm"),
])
def test_bad_options_are_named(bad, match):
    with pytest.raises(ValueError, match=match):
        ss.ScanSimConfig(**bad)


def test_cli_synth_scans(tmp_path):
    from statbody.cli import main

    out = tmp_path / "cli"
    rc = main(["synth", "scans", "--n", "1", "--out", str(out), "--vertices", "8000", "--units", "m", "--up", "y",
               "--workers", "1", "--no-progress"])
    assert rc == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert (manifest["units"], manifest["up"], len(manifest["subjects"])) == ("m", "y", 1)
    assert main(["synth", "scans", "--n", "1", "--out", str(out), "--workers", "1", "--no-progress"]) == 2  # exists
