"""Registration end to end on real dev scans: accuracy against the ground truth, robustness to units, axes,
placement, holes and floaters, bad input per scan, the cached/resumable folder run and the CLI.

One template (from dev000) is prepared for the whole module; a handful of scans are registered.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import trimesh

from conftest import shared_path
from formats.atomic import OutputError
from formats.jobs import serial_map
from shapemodel import geometry
from shapemodel.batch import TemplateChoice, find_scans, register_dir
from shapemodel.io import ScanError, load_mesh
from shapemodel.landmarks import DEFAULT_SCHEME, read_landmarks
from shapemodel.registration import RegistrationConfig, qa_problems, register_scan
from shapemodel.template import choose_reference
from shapemodel.tps import fit_tps

CONFIG = RegistrationConfig()


def _gt(dev, sid):
    with np.load(dev / "gt" / f"{sid}.npz", allow_pickle=False) as z:
        return z["vertices"].astype(np.float64), z["faces"].astype(np.int64)


@pytest.fixture(scope="module")
def dev():
    return shared_path("bodyscans", "dev")


@pytest.fixture(scope="module")
def subset(dev, tmp_path_factory):
    """3 good scans, one without a landmark file, one with a NaN landmark (scans/ + landmarks/ layout)."""
    root = tmp_path_factory.mktemp("scans")
    (root / "scans").mkdir()
    (root / "landmarks").mkdir()
    for sid in ("dev000", "dev001", "dev002", "dev003", "dev004"):
        (root / "scans" / f"{sid}.ply").symlink_to(dev / "scans" / f"{sid}.ply")
    for sid in ("dev000", "dev001", "dev002"):
        shutil.copy(dev / "landmarks" / f"{sid}.pp", root / "landmarks")
    text = (dev / "landmarks" / "dev004.csv").read_text().replace("\nomphalion,", "\nomphalion,nan,0,0,#")
    (root / "landmarks" / "dev004.csv").write_text("\n".join(",".join(r.split(",")[:4]) for r in text.splitlines()) + "\n")
    return root


@pytest.fixture(scope="module")
def run(subset, tmp_path_factory):
    out = tmp_path_factory.mktemp("reg") / "out"
    return register_dir(subset, out, CONFIG, serial_map, template_choice=TemplateChoice("dev000"), progress=False)


@pytest.fixture(scope="module")
def truth_map(dev, run):
    """Template vertices -> ground-truth body points (closest point on the reference's gt surface)."""
    ref_v, faces = _gt(dev, "dev000")
    hits = geometry.SurfaceQuery(ref_v, faces).closest(run.template.vertices * 1000.0)

    def truth(sid):
        return geometry.points_on_faces(_gt(dev, sid)[0], faces, hits.face_ids, hits.barycentrics)

    return truth


# ------------------------------------------------------------------ the folder run
def test_outputs_template_topology_in_scan_frame(run):
    out = run.out_dir
    t = run.template
    assert 2800 <= t.n_vertices <= 3000
    info = t.info()
    assert info["watertight"] and info["oriented"] and len(info["landmarks"]) == 25
    assert sorted(run.results) == ["dev000", "dev001", "dev002"]
    tv, tf = load_mesh(out / "template.ply")
    np.testing.assert_allclose(tv, t.vertices * 1000.0, atol=1e-3)  # the reference scan's frame: mm
    lm = read_landmarks(out / "template_landmarks.json")
    np.testing.assert_allclose(np.array([lm[n] for n in t.landmark_names]), t.landmark_positions * 1000.0, atol=1e-6)
    for sid, r in run.results.items():
        v, f = load_mesh(out / "registrations" / f"{sid}.ply")
        np.testing.assert_array_equal(f, t.faces)
        np.testing.assert_allclose(v, r.vertices, atol=1e-3)
        np.testing.assert_allclose(r.vertices, r.vertices_canonical * 1000.0)
        assert (r.frame.units, r.frame.up) == ("mm", "z")
    assert run.stack().shape == (3, t.n_vertices, 3)
    assert not [p for p in out.rglob("*") if p.name.startswith(".")]  # no temporary files left


def test_bad_scans_are_named_and_the_rest_registers(run):
    assert set(run.errors) == {"dev003", "dev004"}
    assert "no landmark file for scan" in run.errors["dev003"] and "dev003" in run.errors["dev003"]
    assert "dev004.csv" in run.errors["dev004"] and "omphalion" in run.errors["dev004"]
    m = json.loads((run.out_dir / "metrics.json").read_text())
    assert m["scans"]["dev003"]["status"] == "error" and m["scans"]["dev001"]["status"] == "ok"
    assert m["summary"]["registered"] == 3 and m["summary"]["written"] == 3
    assert m["template"]["chosen"] == {"kind": "reference scan", "id": "dev000", "chosen_by": "user", "procrustes_distance": {}}


def test_accuracy_against_ground_truth(run, truth_map, subset):
    # the reference registers onto its own template almost exactly
    assert np.median(np.linalg.norm(run.results["dev000"].vertices - truth_map("dev000"), axis=1)) < 2.0
    t = run.template
    for sid in ("dev001", "dev002"):
        r = run.results[sid]
        err = np.linalg.norm(r.vertices - truth_map(sid), axis=1)
        tps_only = fit_tps(t.landmark_positions, r.landmarks_canonical, CONFIG.landmark_smoothing)(t.vertices)
        err_tps = np.linalg.norm(tps_only * 1000.0 - truth_map(sid), axis=1)
        # dev001 is a man registered onto a woman's template: 10 mm median is what this data allows
        assert np.median(err) < 11.0 and np.median(err) < 0.8 * np.median(err_tps), sid
        qa = r.qa
        assert qa["scan_to_registration_mm"]["mean"] < 1.0 and qa["registration_to_scan_mm"]["mean"] < 1.0
        assert qa["flipped_triangles"] == 0 and qa["degenerate_triangles"] == 0
        assert qa["filled_fraction"] < 0.05 and qa["landmark_residual_max_mm"] < 10.0
        assert r.passed and not r.problems
        assert np.all(r.vertex_distance_mm >= 0) and np.median(r.vertex_distance_mm) < 1.0


def test_crotch_is_found_consistently_and_used(run, dev, truth_map):
    from shapemodel.features import find_crotch

    t = run.template
    assert "crotch" in t.derived_landmarks
    crotch = t.derived_positions()["crotch"] * 1000.0
    # dev001's scan has a hole right at the saddle: said so, and registered without it
    assert "hole" in run.results["dev001"].qa["warp"]["derived_landmarks"]["crotch"]
    for sid in ("dev002",):
        r = run.results[sid]
        assert r.qa["warp"]["derived_landmarks"] == {"crotch": "used"}
        # where the registration puts the template's crotch vs the saddle found on the scan: same body point
        on_reg = t.derived_positions(r.vertices)["crotch"]
        found, why = find_crotch(geometry.SurfaceQuery(r.vertices_canonical, t.faces), r.landmarks_canonical, DEFAULT_SCHEME)
        assert found is not None and np.linalg.norm(found * 1000.0 - on_reg) < 15.0, why
    # a body with the legs together has no saddle between them: reported, not guessed
    v = t.vertices.copy()
    legs = v[:, 2] < crotch[2] / 1000.0 - 0.02
    mid_x = crotch[0] / 1000.0
    v[legs, 0] = mid_x + (v[legs, 0] - mid_x) * 0.2  # squeeze the legs into one column
    point, why = find_crotch(geometry.SurfaceQuery(v, t.faces), t.landmark_positions, DEFAULT_SCHEME)
    assert point is None and why


def test_reference_choice_on_the_whole_dev_set(dev):
    from shapemodel.landmarks import load_scan_landmarks

    sets = {p.stem: load_scan_landmarks(p, DEFAULT_SCHEME)[0] for p in find_scans(dev).values()}
    scaled = {k: (v * (1e-3 if k < "dev015" else 1.0))[:, [0, 2, 1]] for k, v in sets.items()}  # units/axes vary
    ref, dist = choose_reference(sets)
    assert ref in sets and dist[ref] == min(dist.values()) and len(dist) == 30
    assert choose_reference(scaled)[0] == ref  # Procrustes: units, axes and placement do not matter


# ------------------------------------------------------------------ robustness of one scan
def test_units_axes_and_placement_do_not_change_the_result(run, dev, tmp_path):
    v, f = load_mesh(dev / "scans" / "dev001.ply")
    lm = read_landmarks(dev / "landmarks" / "dev001.pp")
    names = list(lm)
    pts = np.array([lm[n] for n in names])
    yaw = np.radians(10.0)
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    to_yup = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # z-up -> y-up (a y-up scanner's frame)

    def convert(p):
        return ((p @ rz.T + [250.0, -400.0, 30.0]) @ to_yup.T) / 1000.0  # metres, y-up, moved and turned

    trimesh.Trimesh(convert(v), f, process=False).export(tmp_path / "moved.obj")
    (tmp_path / "moved.json").write_text(json.dumps({n: convert(p).tolist() for n, p in zip(names, pts)}))
    r = register_scan(run.template, tmp_path / "moved.obj", CONFIG)
    assert (r.frame.units, r.frame.up) == ("m", "y")
    assert r.landmark_path.endswith("moved.json")
    back = ((r.vertices * 1000.0) @ to_yup - [250.0, -400.0, 30.0]) @ rz  # undo: into dev001's own frame
    diff = np.linalg.norm(back - run.results["dev001"].vertices, axis=1)
    assert np.median(diff) < 1.5 and r.qa["flipped_triangles"] == 0
    np.testing.assert_allclose(r.vertices, r.frame.from_canonical(r.vertices_canonical))


def test_holes_floaters_and_noise_leave_no_holes_or_spikes(run, dev, truth_map, tmp_path):
    v, f = load_mesh(dev / "scans" / "dev002.ply")
    lm = read_landmarks(dev / "landmarks" / "dev002.pp")
    rng = np.random.default_rng(7)
    # a 70 mm hole in the lower back and one on the thigh (occlusions), extra floating blobs, more noise
    centre_back = np.array(lm["omphalion"]) + [0.0, 190.0, 40.0]
    centre_back = v[np.argmin(np.linalg.norm(v - centre_back, axis=1))]
    centre_leg = v[np.argmin(np.linalg.norm(v - (np.array(lm["trochanterion_l"]) - [0, 0, 150.0]), axis=1))]
    in_hole = lambda c: (np.linalg.norm(v[f] - c, axis=2) < 70.0).any(axis=1)  # noqa: E731
    keep = ~(in_hole(centre_back) | in_hole(centre_leg))
    blob = trimesh.creation.icosphere(2, radius=15.0)
    blobs = [blob.vertices + v.mean(0) + rng.uniform(-400, 400, 3) for _ in range(4)]
    noisy = v + rng.normal(0, 0.4, v.shape)
    all_v = np.vstack([noisy] + blobs)
    all_f = np.vstack([f[keep]] + [blob.faces + len(v) + i * len(blob.vertices) for i in range(4)])
    trimesh.Trimesh(all_v, all_f, process=False).export(tmp_path / "holey.ply")
    shutil.copy(dev / "landmarks" / "dev002.pp", tmp_path / "holey.pp")
    r = register_scan(run.template, tmp_path / "holey.ply", CONFIG)
    assert r.qa["cleaning"]["dropped_components"] >= 7  # the scan's own 3 floaters and our 4
    assert r.qa["flipped_triangles"] == 0 and r.qa["degenerate_triangles"] == 0
    truth = truth_map("dev002")
    region = (np.linalg.norm(r.vertices - centre_back, axis=1) < 45) | (np.linalg.norm(r.vertices - centre_leg, axis=1) < 45)
    assert region.sum() > 10 and r.filled[region].mean() > 0.8  # no scan surface there: filled, not projected
    gv, gf = _gt(dev, "dev002")
    off_surface = geometry.SurfaceQuery(gv, gf).closest(r.vertices[region]).distance
    assert off_surface.mean() < 4.5 and off_surface.max() < 10.0  # 14 cm holes: the fill follows the body, no dent or spike
    err_holes = np.linalg.norm(r.vertices - truth, axis=1)
    err_clean = np.linalg.norm(run.results["dev002"].vertices - truth, axis=1)
    assert np.median(err_holes) < np.median(err_clean) + 1.0


def test_unusable_scans_raise_specific_errors(run, dev, tmp_path):
    lm = read_landmarks(dev / "landmarks" / "dev001.pp")
    lm["radiale_r"] = tuple(np.array(lm["radiale_r"]) + [0.0, -60.0, 0.0])
    (tmp_path / "far.ply").symlink_to(dev / "scans" / "dev001.ply")
    (tmp_path / "far.json").write_text(json.dumps(lm))
    with pytest.raises(ScanError, match=r"far\.json: landmark\(s\) off the scan surface by more than 10 mm: radiale_r \d+\.\d mm"):
        register_scan(run.template, tmp_path / "far.ply", CONFIG)
    lm = read_landmarks(dev / "landmarks" / "dev001.pp")
    lm["acromion_l"], lm["acromion_r"] = lm["acromion_r"], lm["acromion_l"]  # a classic annotation slip
    (tmp_path / "far.json").write_text(json.dumps(lm))
    with pytest.raises(ScanError, match=r"far\.json: landmark\(s\) far from where .* acromion_\w \d+ mm, "
                                        r"acromion_\w \d+ mm .*swapped left/right"):
        register_scan(run.template, tmp_path / "far.ply", CONFIG)
    pillar = trimesh.creation.box(extents=[500.0, 300.0, 1660.0]).subdivide().subdivide().subdivide()
    pillar.apply_translation([80.0, -150.0, 830.0])  # of human size, landmarks snapped onto it
    pillar.export(tmp_path / "pillar.ply")
    snapped = geometry.SurfaceQuery(pillar.vertices, pillar.faces).closest(np.array(list(lm.values()))).points
    (tmp_path / "pillar.json").write_text(json.dumps({n: p.tolist() for n, p in zip(lm, snapped)}))
    with pytest.raises(ScanError, match=r"pillar\.json: .*hand_tip_r \d+ mm.*not a standing body"):
        register_scan(run.template, tmp_path / "pillar.ply", CONFIG)
    box = trimesh.creation.box(extents=[400.0, 300.0, 17000.0])  # a 17 m tall 'body'
    box.export(tmp_path / "tower.stl")
    corners = box.vertices
    fake = {n: corners[i % 8].tolist() for i, n in enumerate(DEFAULT_SCHEME.names)}
    fake["vertex"], fake["heel_l"], fake["heel_r"] = [0, 0, 8500.0], [0, 0, -8500.0], [10, 0, -8500.0]
    (tmp_path / "tower.json").write_text(json.dumps(fake))
    with pytest.raises(ScanError, match=r"tower\.stl: the body is 1\.7e\+04 units tall.*Is this a whole standing body"):
        register_scan(run.template, tmp_path / "tower.stl", CONFIG)
    with pytest.raises(ValueError, match="landmark scheme differ"):
        register_scan(run.template, tmp_path / "far.ply", replace(CONFIG, scheme=replace(DEFAULT_SCHEME, names=DEFAULT_SCHEME.names[::-1])))


def test_qa_limits_name_what_failed(run):
    qa = run.results["dev001"].qa
    strict = replace(CONFIG, qa_max_mean_mm=0.1, qa_max_landmark_mm=0.5, qa_max_filled_fraction=0.0)
    problems = qa_problems(qa, strict)
    assert any(p.startswith("mean scan to registration distance") and "> 0.1 mm" in p for p in problems)
    assert any(p.startswith("landmark ") and "> 0.5 mm" in p for p in problems)
    assert any("of vertices filled" in p for p in problems)
    assert qa_problems(qa, CONFIG) == []


# ------------------------------------------------------------------ cache, interruption, CLI
def test_resume_uses_the_cache(run, subset):
    def no_jobs(fn, items):
        assert list(items) == [], "finished scans must come from the cache"
        return iter(())

    again = register_dir(subset, run.out_dir, CONFIG, no_jobs, template_choice=TemplateChoice("dev000"), progress=False)
    for sid, r in run.results.items():
        np.testing.assert_array_equal(again.results[sid].vertices_canonical, r.vertices_canonical)
    with pytest.raises(OutputError, match="other scans, template or options"):
        register_dir(subset, run.out_dir, replace(CONFIG, template_vertices=2000), no_jobs,
                     template_choice=TemplateChoice("dev000"))


def test_interrupted_run_leaves_no_partial_files_and_resumes(run, subset, tmp_path):
    from statbody.jobs import make_mapper

    out = tmp_path / "out"
    user_template = dict(template_choice=TemplateChoice(mesh=run.out_dir / "template.ply",
                                                        landmarks=run.out_dir / "template_landmarks.json"))
    calls = []

    def interrupted(fn, items):
        calls.append(len(items))
        yield 0, fn(items[0])
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        register_dir(subset, out, CONFIG, interrupted, exclude=["dev000"], progress=False, **user_template)
    assert calls == [2]
    assert not (out / "metrics.json").exists()
    assert not [p for p in out.rglob("*") if p.name.startswith(".")]
    assert len(list((out / "cache").glob("dev*.npz"))) == 1
    resumed = register_dir(subset, out, CONFIG, make_mapper(workers=2), exclude=["dev000"], progress=False,
                           **user_template)  # the remaining scan runs in a worker process
    assert sorted(resumed.results) == ["dev001", "dev002"] and resumed.excluded == {"dev000": "excluded by the user"}
    assert resumed.template.source["kind"] == "user template"
    np.testing.assert_allclose(resumed.template.vertices, run.template.vertices, atol=1e-6)
    for sid in ("dev001", "dev002"):  # a user template equal to ours (up to float32 in the PLY): same result
        diff = np.linalg.norm(resumed.results[sid].vertices - run.results[sid].vertices, axis=1)
        assert np.median(diff) < 0.1 and diff.max() < 2.0
    m = json.loads((out / "metrics.json").read_text())
    assert m["scans"]["dev000"] == {"status": "excluded", "reason": "excluded by the user"}


def test_qa_strict_leaves_failing_scans_out(run, subset, tmp_path):
    strict = replace(CONFIG, qa_max_p95_mm=0.5)
    out = tmp_path / "strict"
    res = register_dir(subset, out, strict, serial_map, exclude=["dev000", "dev002"], qa_strict=True, progress=False,
                       template_choice=TemplateChoice(mesh=run.out_dir / "template.ply",
                                                      landmarks=run.out_dir / "template_landmarks.json"))
    assert res.used_ids() == [] and "failed QA (--qa-strict): 95th percentile" in res.excluded["dev001"]
    assert not list((out / "registrations").glob("*.ply"))
    assert json.loads((out / "metrics.json").read_text())["scans"]["dev001"]["status"] == "excluded"


def test_cli_register(run, subset, capsys):
    from statbody.cli import main

    code = main(["register", str(subset), "--out", str(run.out_dir), "--reference", "dev000", "--workers", "1",
                 "--no-progress"])
    out = capsys.readouterr().out
    assert code == 1  # two scans could not be registered, and they are named
    assert "registered 3 of 5 scans; 3 passed QA" in out
    assert "ERROR    dev003: no landmark file" in out and "ERROR    dev004:" in out
    assert main(["register", str(subset / "nowhere"), "--out", str(run.out_dir / "x")]) == 2
    assert "scan folder" in capsys.readouterr().err


def test_mixed_units_in_one_set_are_reported(run):
    from shapemodel.batch import _unit_warnings
    from shapemodel.io import ScanFrame

    results = dict(run.results)
    results["dev002"] = replace(results["dev002"], frame=ScanFrame("cm", "y"))
    (warning,) = _unit_warnings(results)
    assert "mixed units/axes" in warning and "mm, z-up: 2 (dev000, dev001)" in warning and "cm, y-up: 1 (dev002)" in warning
    assert _unit_warnings(run.results) == []


def test_second_pass_starts_from_the_shape_prior(run, subset, truth_map, tmp_path):
    template = dict(template_choice=TemplateChoice(mesh=run.out_dir / "template.ply",
                                                   landmarks=run.out_dir / "template_landmarks.json"))
    said = []
    two = register_dir(subset, tmp_path / "two", replace(CONFIG, passes=2), serial_map, progress=False,
                       log=said.append, **template)
    assert two.summary.shape_prior == {"pass": 2, "scans": 3, "components": 2}
    assert any("pass 2: shape prior from 3 registrations" in s for s in said)
    for sid in ("dev001", "dev002"):
        r, first = two.results[sid], run.results[sid]
        assert r.qa["pass"] == 2 and r.qa["warp"]["prior"]["components"] == 2
        assert r.qa["cpu_time_all_passes_s"] > r.qa["cpu_time_s"]
        assert r.passed and r.qa["flipped_triangles"] == 0 and r.qa["scan_to_registration_mm"]["mean"] < 1.0
        truth = truth_map(sid)  # body points from the template (dev000's own registration moves < 2 mm)
        err, err1 = (np.median(np.linalg.norm(x.vertices - truth, axis=1)) for x in (r, first))
        assert err < err1 + 1.0, (sid, err, err1)
    # a single usable scan cannot make a prior: the second pass is skipped and said so
    said.clear()
    one = register_dir(subset, tmp_path / "one", replace(CONFIG, passes=2), serial_map, progress=False,
                       exclude=["dev000", "dev002"], log=said.append, **template)
    assert one.summary.shape_prior is None and one.results["dev001"].qa["pass"] == 1
    assert any("pass 2 skipped: a shape prior needs at least 2" in s for s in said)


def test_small_simulated_scans_register_without_flipped_triangles(tmp_path):
    """The projection re-fills until no triangle flips (docs/registration.md, step 5): on coarse simulated
    scans (12 000 vertices, the demo test's size) the five plain re-fill rounds left 1-9 flipped triangles
    on half of them (``scripts/bench_registration_qa.py``), which strict QA dropped."""
    from formats import load_asset
    from shapemodel.synthetic_scans import ScanSimConfig, simulate_scans

    asset = load_asset("default")
    flipped, passed = [], 0
    for seed in (1, 2):
        folder = tmp_path / f"s{seed}"
        simulate_scans(asset, folder, ScanSimConfig(n=3, seed=seed, vertices=12_000), progress=False)
        result = register_dir(folder / "scans", folder / "out", CONFIG, serial_map, progress=False)
        assert not result.errors
        for r in result.results.values():
            flipped.append(r.qa["flipped_triangles"])
            passed += r.passed
    assert flipped == [0] * 6
    assert passed >= 5  # QA's other limits (distances, landmarks) still apply
