"""``statbody build`` end to end on a few dev scans: outputs, resume, determinism, Dask, bad input.

One build (5 dev scans and one scan made noisy, so that it fails registration QA, on a Dask LocalCluster)
is shared by the tests; the others reuse its registration cache so that they run in seconds.
"""

from __future__ import annotations

import json
import shutil
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh

from conftest import shared_path
from formats import load_asset
from formats.atomic import OutputError
from shapemodel import build as build_mod
from shapemodel.runfolder import file_digest
from shapemodel.build import BuildConfig, build_model, staging_dir
from shapemodel.landmarks import LandmarkError
from shapemodel.io import ScanError
from statbody.cli import main
from statbody.jobs import make_mapper

SCANS = ("dev000", "dev002", "dev005", "dev011", "dev017")
NOISY = "noisy001"
CONFIG = BuildConfig(components=3, name="test-body", asset_version="2.1.0", specificity_samples=20,
                     measurement_samples=10, max_eval_components=3)


@pytest.fixture(scope="module")
def scan_set(tmp_path_factory) -> Path:
    """A scan folder: 5 dev scans (linked) and one dev scan with 6 mm normal noise (fails registration QA)."""
    dev_scans = shared_path("bodyscans", "dev")
    root = tmp_path_factory.mktemp("scanset")
    (root / "scans").mkdir()
    (root / "landmarks").mkdir()
    for sid in SCANS:
        (root / "scans" / f"{sid}.ply").symlink_to(dev_scans / "scans" / f"{sid}.ply")
        (root / "landmarks" / f"{sid}.pp").symlink_to(dev_scans / "landmarks" / f"{sid}.pp")
    mesh = trimesh.load(dev_scans / "scans" / "dev001.ply", process=False)
    noise = np.random.default_rng(0).normal(scale=6.0, size=(len(mesh.vertices), 1))
    trimesh.Trimesh(mesh.vertices + mesh.vertex_normals * noise, mesh.faces, process=False).export(root / "scans" / f"{NOISY}.ply")
    shutil.copy(dev_scans / "landmarks" / "dev001.pp", root / "landmarks" / f"{NOISY}.pp")
    return root


@pytest.fixture(scope="module")
def built(scan_set, tmp_path_factory):
    """The shared build, run on a Dask LocalCluster (two worker threads)."""
    from distributed import LocalCluster

    out = tmp_path_factory.mktemp("build") / "model"
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster:
        mapper = make_mapper(scheduler=cluster.scheduler_address)
        try:
            result = build_model(scan_set, out, CONFIG, mapper, progress=False)
        finally:
            mapper.client.close()
    return result


def png_is_a_picture(path: Path) -> bool:
    from PIL import Image

    img = np.asarray(Image.open(path).convert("L"), dtype=float)
    return img.shape[0] > 100 and img.shape[1] > 100 and img.std() > 10.0


def npz_contents(path: Path) -> tuple[dict, dict]:
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != "metadata"}
        meta = json.loads(str(z["metadata"]))
    return arrays, meta


def seed_staging(built, out: Path, scans: tuple[str, ...]) -> Path:
    """A staging folder for ``out`` holding the shared build's template and the cached registrations of
    ``scans`` (as an interrupted build would leave it)."""
    cache = staging_dir(out) / "cache"
    cache.mkdir(parents=True)
    shutil.copy(built.out_dir / "cache" / "template.npz", cache)
    for sid in scans:
        shutil.copy(built.out_dir / "cache" / f"{sid}.npz", cache)
    return cache


# ----------------------------------------------------------------------------- the build
def test_build_writes_a_valid_asset_registrations_metrics_and_report(built, scan_set):
    out = built.out_dir
    for name in ("body.npz", "body.usda", "metrics.json", "build.log", "report/index.html", "template.ply"):
        assert (out / name).is_file(), name
    assert not staging_dir(out).exists()
    assert main(["validate", str(out / "body.npz"), str(out / "body.usda")]) == 0
    asset = load_asset(out / "body.npz")
    usd = load_asset(out / "body.usda")
    assert np.abs(usd.mean_vertices - asset.mean_vertices).max() < 1e-6
    assert asset.n_components == 3 and asset.n_joints == 17 and 2500 <= asset.n_vertices <= 3500
    meta = asset.metadata
    assert meta["asset_version"] == "2.1.0" and meta["name"] == "test-body" and meta["creator"].startswith("statbody")
    assert [s["id"] for s in meta["sources"]] == list(SCANS)
    for s in meta["sources"]:
        assert s["sha256"] == file_digest(scan_set / s["file"])
    assert sorted(p.stem for p in (out / "registrations").glob("*.ply")) == list(SCANS)
    # the noisy scan failed registration QA: left out, named, and the build went on
    metrics = json.loads((out / "metrics.json").read_text())
    assert NOISY in metrics["summary"]["left_out"] and "QA" in metrics["summary"]["left_out"][NOISY]
    assert NOISY in built.excluded and metrics["summary"]["scans_used"] == len(SCANS)
    assert NOISY in (out / "build.log").read_text()
    html = (out / "report" / "index.html").read_text()
    assert NOISY in html
    pictures = [line.split('"')[1] for line in html.split("<img src=")[1:]]
    assert len(pictures) >= 6
    for name in pictures:
        assert png_is_a_picture(out / "report" / name), name


def test_model_measures_on_five_scans(built):
    m = built.evaluation
    q = built.quality
    assert q.max_bone_direction_drift_deg <= 2.0
    assert q.inverted_limb_triangles == 0
    assert q.regressor_vs_rules_mm["mean"] < 6.0
    gen = m["generalisation"]
    assert gen["scheme"] == "leave-one-out" and len(gen["mean_mm"]) == 3
    assert gen["mean_mm"][0] > gen["mean_mm"][-1] > 0  # more components generalise better
    assert np.all(np.diff(m["compactness"]["cumulative_variance"]) >= 0)
    stature = m["measurements"]["training"]["stature"]
    assert 1.4 < stature["min"] <= stature["max"] < 2.1


def test_build_learns_the_fit_landmark_correction(built):
    """The five training scans fitted without their landmarks: the asset carries the mean landmark error of
    those fits (format 1.1, npz and USD alike), zero for the hand and toe tips that fit finds on the scan."""
    from shapemodel.landmark_bias import SCAN_FOUND

    asset = load_asset(built.out_dir / "body.npz")
    names = [str(n) for n in asset.landmark_names]
    info = built.evaluation["landmark_offsets"]
    assert info["folds"] == 5 and sorted(info["scans"] + list(info["left_out"])) == list(SCANS), info["left_out"]
    assert len(info["scans"]) >= 4 and all("fit" in why for why in info["left_out"].values())
    off = asset.landmark_offsets
    assert off is not None and off.shape == (len(names), 3) and asset.metadata["format_version"] == "1.1"
    assert np.array_equal(load_asset(built.out_dir / "body.usda").landmark_offsets, off)
    size_mm = np.linalg.norm(off, axis=1) * 1000
    tips = np.isin(names, SCAN_FOUND)
    assert (size_mm[tips] == 0).all()
    assert 0.3 < np.median(size_mm[~tips]) < 8.0 and size_mm.max() < 25.0, dict(zip(names, size_mm.round(1)))
    assert np.allclose([info["offset_mm"][n] for n in names], off * 1000, atol=0.01)
    fitted = sorted(p.stem for p in (built.out_dir / "landmark_bias").glob("fold*/landmarks/*.csv"))
    assert fitted == list(SCANS)  # each scan fitted once, by the model of the other four
    assert set(info["per_scan_mm"]) == set(info["scans"])


# ----------------------------------------------------------------------------- resume, determinism
def test_interrupted_build_resumes_and_gives_a_bit_identical_asset(built, scan_set, tmp_path):
    out = tmp_path / "again"
    seed_staging(built, out, SCANS[:3])  # a build killed after three registrations
    lines: list[str] = []
    again = build_model(scan_set, out, CONFIG, progress=False, log=lines.append)
    assert any("3 scan(s) already registered" in line for line in lines)
    a, meta_a = npz_contents(built.out_dir / "body.npz")
    b, meta_b = npz_contents(out / "body.npz")
    assert a.keys() == b.keys()
    for name in a:
        assert a[name].dtype == b[name].dtype and np.array_equal(a[name], b[name]), name
    meta_a.pop("created"), meta_b.pop("created")
    assert meta_a == meta_b
    # the archives differ only in the creation time inside the metadata member
    with zipfile.ZipFile(built.out_dir / "body.npz") as za, zipfile.ZipFile(out / "body.npz") as zb:
        differ = [i.filename for i, j in zip(za.infolist(), zb.infolist()) if za.read(i) != zb.read(j)]
    assert differ in ([], ["metadata.npy"])
    assert again.asset.metadata["checksum"] == load_asset(built.out_dir / "body.npz").metadata["checksum"]


def test_a_failing_build_leaves_no_half_written_asset_and_keeps_its_cache(built, scan_set, tmp_path, monkeypatch):
    out = tmp_path / "broken"
    seed_staging(built, out, SCANS)

    def fail(*args, **kwargs):
        raise MemoryError("simulated failure in the PCA")

    monkeypatch.setattr(build_mod, "fit_pca", fail)
    with pytest.raises(MemoryError):
        build_model(scan_set, out, CONFIG, progress=False)
    assert not out.exists()
    assert len(list((staging_dir(out) / "cache").glob("dev*.npz"))) == len(SCANS)  # resumable


def test_overwrite_replaces_an_existing_build_only_when_asked(built, scan_set, tmp_path, capsys):
    out = tmp_path / "existing"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    with pytest.raises(OutputError, match="already exists"):
        build_model(scan_set, out, CONFIG, progress=False)
    assert main(["build", str(scan_set), "--out", str(out), "--components", "3", "--no-progress"]) == 2
    assert (out / "precious.txt").read_text() == "keep me" and not staging_dir(out).exists()
    # --overwrite: statbody's outputs are replaced by a complete build (its registration cache reused); the
    # user's own file stays
    shutil.copytree(built.out_dir / "cache", out / "cache")
    code = main(["build", str(scan_set), "--out", str(out), "--components", "4", "--name", "cli-body", "--no-report",
                 "--usd", "usdc", "--workers", "1", "--overwrite", "--no-progress"])
    assert code == 0
    assert (out / "precious.txt").read_text() == "keep me" and (out / "body.usdc").is_file()
    asset = load_asset(out / "body.npz")
    assert asset.n_components == 4 and asset.metadata["name"] == "cli-body"
    assert NOISY in capsys.readouterr().out  # the left-out scan is named on the console too


# ----------------------------------------------------------------------------- bad input
def test_empty_folder_and_scans_without_landmarks_are_clear_errors(tmp_path, dev_scans):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ScanError, match="no scans"):
        build_model(empty, tmp_path / "out1", CONFIG, progress=False)
    bare = tmp_path / "bare"
    bare.mkdir()
    for sid in SCANS[:4]:
        (bare / f"{sid}.ply").symlink_to(dev_scans / "scans" / f"{sid}.ply")
    with pytest.raises(LandmarkError, match="landmark") as err:
        build_model(bare, tmp_path / "out2", CONFIG, progress=False)
    assert SCANS[0] in str(err.value)
    for name in ("out1", "out2"):
        assert not (tmp_path / name).exists() and not staging_dir(tmp_path / name).exists()


def test_more_components_than_scans_allow_names_the_maximum(scan_set, tmp_path):
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match="at most 5"):
        build_model(scan_set, tmp_path / "out", BuildConfig(components=11), progress=False)
    assert time.perf_counter() - t0 < 5.0  # refused before any registration
    assert not staging_dir(tmp_path / "out").exists()


def test_unreachable_dask_scheduler_is_a_clear_error_within_seconds(scan_set, tmp_path, capsys):
    t0 = time.perf_counter()
    code = main(["build", str(scan_set), "--out", str(tmp_path / "out"), "--scheduler", "tcp://127.0.0.1:9",
                 "--no-progress"])
    elapsed = time.perf_counter() - t0
    assert code == 2 and elapsed < 20.0
    err = capsys.readouterr().err
    assert "tcp://127.0.0.1:9" in err and "scheduler" in err.lower()
    assert not (tmp_path / "out").exists()
