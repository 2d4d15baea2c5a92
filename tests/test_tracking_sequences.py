"""Tracking synthetic sequences with known parameters (2 and 4 cameras), the outputs, and bad inputs."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from formats import load_asset
from tracking.cameras import CalibrationError
from tracking.config import TrackConfig
from tracking.sequence import track_sequence
from tracking.synthetic import SynthConfig, angle_deg, recovery_errors, synth_sequence


@pytest.fixture(scope="module")
def asset():
    return load_asset("default")


def _track(asset, seq, out, **kw):
    summary = track_sequence(seq, out, asset, TrackConfig(**kw), overwrite=True, progress=False)
    return summary, np.load(out / "track.npz", allow_pickle=False)


@pytest.mark.slow
@pytest.mark.parametrize("cams, frames, seed, max_vertex_mm", [(2, 36, 31, 15.0), (2, 36, 7, 15.0), (4, 30, 22, 12.0),
                                                               (4, 30, 9, 12.0)])
def test_recovers_known_pose_and_shape(asset, tmp_path, cams, frames, seed, max_vertex_mm):
    """Joint angles within a few degrees and the size-carrying shape components within 0.3 sigma.

    Measured with ``python scripts/eval_tracking_walks.py`` (the shipped asset, the default TrackConfig):
    on the seven walks of the docs (2 cameras: seeds 7, 13, 31, 44; 4 cameras: 5, 9, 22) the mean bone
    direction error is 1.1-3.7 deg, the worst bone 2.4-12.8 deg (seed 44: an arm over the torso in both
    views for ten frames), the worst elbow/knee flexion 1.5-6.5 deg; these four seeds: worst bone 2.5-5.7,
    flexion 2.5-6.5. Over 14 random 2-camera walks 5 have an arm off by more than 8 deg (docs/tracking.md,
    known limits): this test checks recovery where the silhouettes show the limbs, not that limit.
    """
    seq = synth_sequence(asset, tmp_path / "seq", SynthConfig(cams=cams, frames=frames, seed=seed, motion="walk"))
    summary, tr = _track(asset, seq, tmp_path / "out")
    bones, flex, dof_err, b_err, v_err, stature_err = recovery_errors(asset, seq, tr)
    assert np.mean(list(bones.values())) < 3.0, bones
    assert max(bones.values()) < 8.0, bones
    assert max(flex.values()) < 8.5, flex
    assert max(dof_err[n] for n in ("hip_l.x", "hip_r.x", "knee_l.x", "knee_r.x")) < 3.0, dof_err
    big = asset.explained_variance_ratio >= (0.03 if cams >= 4 else 0.5)
    assert (b_err[big] < 0.3).all(), b_err
    assert v_err < max_vertex_mm
    assert stature_err < 15.0
    assert summary.lost_frames == [] and summary.contour_error_px.max_after_convergence < 5.0
    for key in ("fps", "stature_m"):
        assert getattr(summary, key) > 0
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert {"fps", "stature_m", "contour_error_px", "timings_ms_median", "per_frame"} <= set(metrics)
    for name in ("motion.bvh", "motion.usda", "stature.png"):
        assert (tmp_path / "out" / name).stat().st_size > 0
    assert tr["vertices"].shape == (frames, asset.n_vertices, 3) and tr["joints"].shape == (frames, asset.n_joints, 3)
    assert list(tr["joint_names"]) == list(asset.joint_names)


@pytest.fixture(scope="module")
def small_seq(asset, tmp_path_factory):
    """A short 2-camera sequence (320x240) that the bad-input tests copy and damage."""
    root = tmp_path_factory.mktemp("small")
    return synth_sequence(asset, root / "seq", SynthConfig(cams=2, frames=14, res=(320, 240), seed=5, motion="wave"))


def _copy(small_seq, tmp_path):
    dst = tmp_path / "seq"
    shutil.copytree(small_seq, dst, ignore=shutil.ignore_patterns("masks", "gt.npz", "meta.json"))
    return dst


def test_shape_estimation_beats_no_shape_and_paper_solver_runs(asset, small_seq, tmp_path):
    with_shape, tr = _track(asset, small_seq, tmp_path / "a")
    no_shape, tr0 = _track(asset, small_seq, tmp_path / "b", shape=False)
    assert np.allclose(tr0["shape"], 0.0)
    gt = np.load(small_seq / "gt.npz")
    err = lambda t: np.linalg.norm(t["vertices"] - gt["vertices"], axis=2).mean()  # noqa: E731
    assert err(tr) < err(tr0)
    from tracking.fit import FitConfig

    paper, _ = _track(asset, small_seq, tmp_path / "c", fit=FitConfig(solver="paper"))
    assert paper.contour_error_px.mean < 3.0


def test_camera_without_calibration_and_calibration_without_images(asset, small_seq, tmp_path):
    seq = _copy(small_seq, tmp_path)
    shutil.copytree(seq / "images" / "cam1", seq / "images" / "cam9")  # images, no calibration
    shutil.rmtree(seq / "images" / "cam1")  # calibration, no images
    summary, tr = _track(asset, seq, tmp_path / "out")
    text = " ".join(summary.warnings)
    assert "camera cam9 has images but no calibration" in text
    assert "camera cam1 is calibrated but has no images" in text
    assert list(tr["camera_names"]) == ["cam0"]


def test_unusable_calibration_is_an_error(asset, small_seq, tmp_path):
    seq = _copy(small_seq, tmp_path)
    text = (seq / "intri.yml").read_text()
    start = text.index("K_cam1")
    data = text.index("data: [", start) + len("data: [")
    (seq / "intri.yml").write_text(text[:data] + " .Nan," + text[text.index(",", data) + 1:])
    with pytest.raises(CalibrationError, match="cam1.*non-finite"):
        track_sequence(seq, tmp_path / "out", asset, TrackConfig(), progress=False)
    assert not (tmp_path / "out" / "track.npz").exists()


def test_person_absent_wrong_size_and_corrupt_frames(asset, small_seq, tmp_path):
    seq = _copy(small_seq, tmp_path)
    for cam in ("cam0", "cam1"):
        bg = cv2.imread(str(seq / "background" / f"{cam}.jpg"))
        for f in (6, 7):  # the person leaves the scene for two frames
            cv2.imwrite(str(seq / "images" / cam / f"{f:06d}.jpg"), bg)
    (seq / "images" / "cam0" / "000003.jpg").write_bytes(b"not a jpeg at all")
    cv2.imwrite(str(seq / "images" / "cam1" / "000004.jpg"), np.zeros((100, 120, 3), np.uint8))
    summary, tr = _track(asset, seq, tmp_path / "out")
    frames = summary.per_frame
    assert summary.lost_frames == [6, 7]
    assert any("000003.jpg is not a decodable image" in f for f in frames[3].flags)
    assert any("image is 120x100" in f for f in frames[4].flags)
    assert frames[3].status != "lost" and frames[4].status != "lost"  # the other camera still tracks
    assert frames[8].status == "initialised" and frames[-1].status == "tracked"  # resumes when back
    assert frames[-1].contour_error_mean_px < 2.5
    assert tr["lost"].tolist() == [f in (6, 7) for f in range(14)]


def test_partly_out_of_view_and_video_that_ends_early(asset, small_seq, tmp_path):
    seq = _copy(small_seq, tmp_path)
    # cam1: shift the image content and the principal point together, so the person leaves the frame
    from tracking.cameras import load_easymocap, write_easymocap

    cams = load_easymocap(seq / "intri.yml", seq / "extri.yml")
    c = cams["cam1"]
    uv = c.project(np.load(small_seq / "gt.npz")["vertices"][0].astype(float))[0]
    dx = int(uv[:, 0].min() + 30)  # moves the left 30 px of the person out of the image
    K = c.K.copy()
    K[0, 2] -= dx
    cams["cam1"] = type(c)(c.name, K, c.dist, c.R, c.T, c.width, c.height)
    (seq / "intri.yml").unlink()
    (seq / "extri.yml").unlink()
    write_easymocap(cams, seq)
    M = np.float32([[1, 0, -dx], [0, 1, 0]])
    for p in sorted((seq / "images" / "cam1").iterdir()) + [seq / "background" / "cam1.jpg"]:
        img = cv2.imread(str(p))
        cv2.imwrite(str(p), cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), borderMode=cv2.BORDER_REPLICATE))
    # cam0 as a video with only 10 of the 14 frames
    files = sorted((seq / "images" / "cam0").iterdir())
    first = cv2.imread(str(files[0]))
    writer = cv2.VideoWriter(str(seq / "cam0.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (first.shape[1], first.shape[0]))
    for p in files[:10]:
        writer.write(cv2.imread(str(p)))
    writer.release()
    shutil.rmtree(seq / "images" / "cam0")
    summary, tr = _track(asset, seq, tmp_path / "out")
    frames = summary.per_frame
    assert any("cam1: the person is partly out of view" in f for f in frames[0].flags), [f.flags for f in frames[:3]]
    assert any("cam0: the video cam0.mp4 ended before frame 10" in f for f in frames[10].flags)
    assert summary.lost_frames == []
    assert tr["vertices"].shape[0] == 14
    assert np.nanmean(tr["contour_error_px"][:10]) < 2.5


def test_cli_synth_and_track(tmp_path):
    from statbody.cli import main

    seq, out = tmp_path / "seq", tmp_path / "out"
    assert main(["synth", "sequence", "--out", str(seq), "--frames", "5", "--res", "320x240", "--seed", "3", "--motion", "squat"]) == 0
    assert (seq / "intri.yml").exists() and len(list((seq / "images" / "cam0").iterdir())) == 5
    assert main(["track", str(seq), "--out", str(out), "--no-progress", "--overlays", "--dof", "full", "--workers", "1"]) == 0
    assert (out / "track.npz").exists() and len(list((out / "overlays" / "cam1").iterdir())) == 5
    assert main(["track", str(seq), "--out", str(out), "--no-progress"]) == 2  # no silent overwrite
    assert main(["synth", "sequence", "--out", str(seq), "--frames", "2"]) == 2  # nor into a non-empty folder


def test_synthetic_sequences_are_deterministic(asset, tmp_path):
    cfg = SynthConfig(cams=2, frames=3, res=(160, 120), seed=9)
    a = np.load(synth_sequence(asset, tmp_path / "a", cfg) / "gt.npz")
    b = np.load(synth_sequence(asset, tmp_path / "b", cfg) / "gt.npz")
    assert np.array_equal(a["vertices"], b["vertices"]) and np.array_equal(a["shape"], b["shape"])
    assert cv2.imread(str(tmp_path / "a" / "images" / "cam1" / "000002.jpg")).tobytes() == \
        cv2.imread(str(tmp_path / "b" / "images" / "cam1" / "000002.jpg")).tobytes()


def test_bvh_motion_is_retargeted_onto_the_asset(asset, tmp_path):
    """A BVH (here written from a procedural walk, in cm) drives the synthetic body: bone directions match."""
    from formats.bvh import write_bvh
    from formats.bvh import read_bvh
    from tracking.retarget import retarget_bvh
    from tracking.synthetic import procedural_motion

    b = np.zeros(asset.n_components)
    poses, trans = procedural_motion(asset, "walk", 20, 30.0, b, np.random.default_rng(0))
    write_bvh(asset, tmp_path / "walk.bvh", poses, trans, b, 30.0, units="cm")
    p2, t2 = retarget_bvh(asset, tmp_path / "walk.bvh", 20, 30.0, b)
    _, j1 = asset.evaluate(np.zeros((20, b.size)), poses, trans)
    _, j2 = asset.evaluate(np.zeros((20, b.size)), p2, t2)
    par = asset.joint_parents
    assert angle_deg(j1[:, 1:] - j1[:, par[1:]], j2[:, 1:] - j2[:, par[1:]]).mean(axis=0).max() < 3.0
    seq = synth_sequence(asset, tmp_path / "seq", SynthConfig(cams=2, frames=4, res=(160, 120), motion=str(tmp_path / "walk.bvh")))
    assert np.load(seq / "gt.npz")["poses"].shape == (4, asset.n_joints, 3)
    (tmp_path / "bad.bvh").write_text("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0\n")
    with pytest.raises(ValueError, match="bad.bvh:4: OFFSET"):
        read_bvh(tmp_path / "bad.bvh")
