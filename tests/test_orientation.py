"""Orientation that cannot silently flip (tracking/orientation.py): the depth reflection, its rejection by
the silhouettes through the joint limits, and sequences that start with the back to the cameras."""

from __future__ import annotations

import json

import numpy as np
import pytest

from formats import load_asset, rodrigues
from tracking.accuracy import joint_accuracy
from tracking.body import BodyModel
from tracking.cameras import estimate_up
from tracking.config import TrackConfig
from tracking.fit import Fitter
from tracking.observe import observe
from tracking.orientation import Orientation, exchange_legs, reflect, rest_forward, skeleton_mirror
from tracking.rig import open_rig
from tracking.sequence import track_sequence
from tracking.synthetic import SynthConfig, synth_sequence


@pytest.fixture(scope="module")
def asset():
    return load_asset("default")


def test_reflection_is_the_body_mirrored_through_its_coronal_plane(asset):
    model = BodyModel(asset, "paper")
    mirror = skeleton_mirror(asset)
    L = model.layout
    rng = np.random.default_rng(0)
    lo, hi = model.lower_upper()
    x = np.zeros(L.size)
    x[L.translation] = [0.3, -0.2, 0.05]
    x[L.rotation] = [0.1, -0.05, 2.0]
    x[L.angles] = np.clip(rng.uniform(-0.6, 0.6, model.n_dof), lo[L.angles], hi[L.angles])
    body = model.evaluate(x)
    fwd = rodrigues(x[L.rotation]) @ rest_forward(model)  # the coronal plane's normal, through the root
    root = body.kin.pos[model.root]
    expected = root + (body.vertices - root) @ (np.eye(3) - 2 * np.outer(fwd, fwd))
    xr = reflect(model, mirror, x)
    got = model.evaluate(xr).vertices
    from scipy.spatial import cKDTree

    d = cKDTree(got).query(expected)[0]
    assert d.mean() < 0.012 and d.max() < 0.04  # the shipped body is left/right symmetric to about 1 cm
    assert np.abs(model.evaluate(reflect(model, mirror, xr)).vertices - body.vertices).max() < 1e-4  # an involution (0.1 mm)
    xl = exchange_legs(model, mirror, x)
    assert np.allclose(exchange_legs(model, mirror, xl), x, atol=1e-12)
    names = model.dofs.names
    assert xl[L.angles][names.index("hip_l.x")] == pytest.approx(x[L.angles][names.index("hip_r.x")])
    assert xl[L.angles][names.index("shoulder_l.x")] == x[L.angles][names.index("shoulder_l.x")]  # arms untouched


def _frame_of_deepest_squat(seq):
    gt = np.load(seq / "gt.npz")
    j = gt["joints"]
    names = list(gt["joint_names"])
    hip, knee, ankle = (names.index(n) for n in ("hip_l", "knee_l", "ankle_l"))
    a, b = j[:, hip] - j[:, knee], j[:, ankle] - j[:, knee]
    bend = np.arccos((a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1))
    return int(np.argmin(bend)), gt


def test_mirrored_hypothesis_is_rejected_by_the_silhouettes(asset, tmp_path):
    """A squat seen by two cameras: from the true pose the reflection test keeps it, from the reflected
    pose it switches back to the truth. (Measured on this case: the reflection of the truth overlaps
    the silhouettes 0.48 worse; with the knee limits opened to bend both ways it is still 0.48 worse, so
    it is the trunk's lean and the legs in the side view that decide here, not the knee limits.)"""
    seq = synth_sequence(asset, tmp_path / "seq", SynthConfig(cams=2, frames=40, res=(320, 240), seed=3, motion="squat"))
    f, gt = _frame_of_deepest_squat(seq)
    config = TrackConfig()
    rig = open_rig(seq, config)
    images, _ = rig.frames.read(f)
    views, sils, _ = observe(images, rig, config, {}, {})
    model = BodyModel(asset, "paper")
    fitter = Fitter(model, config.fit)
    orientation = Orientation(fitter, rig.cameras, estimate_up(rig.cameras), config)

    def test_from(start):
        return orientation.start(f, views, sils, fitter.fit(views, start, None, shape=False, iterations=config.init_iterations))

    def accuracy(params):
        return joint_accuracy(model.kinematics(params).pos[None], asset.joint_names, gt["joints"][f:f + 1], gt["joint_names"], "exact")

    true = model.params_from_pose(gt["translations"][f], gt["poses"][f], gt["shape"])
    mirror = skeleton_mirror(asset)
    kept = test_from(true)
    assert kept.record.decision == "kept", kept.record
    assert kept.record.test["rival"] - kept.record.test["kept"] > config.orientation_margin
    back = test_from(reflect(model, mirror, true))
    assert back.record.decision == "switched", back.record
    before, after = accuracy(reflect(model, mirror, true)), accuracy(back.res.params)
    assert before.swapped[0] and not after.swapped[0]
    assert after.mean_mm < 0.5 * before.mean_mm, (after.mean_mm, before.mean_mm)


def test_rival_window_rejects_a_mirrored_start_over_time(asset, tmp_path, monkeypatch):
    """A walk whose start is handed to the tracker facing backwards (the reflection of the first
    frame's fit) with a margin that leaves every single-frame test undecided: the rival (the right
    facing) is tracked beside it, wins on the summed evidence, and the frames of the window are
    rewritten, so the output faces the right way from frame 0."""
    import tracking.sequence as sequence

    seq = synth_sequence(asset, tmp_path / "seq", SynthConfig(cams=2, frames=24, res=(320, 240), seed=11, motion="walk"))
    real = sequence.initialise
    calls = []

    def backwards_start(fitter, model, *args):
        res = real(fitter, model, *args)
        if not calls:
            res = fitter.fit(args[0], reflect(model, skeleton_mirror(model.asset), res.params), None, shape=False, iterations=30)
        calls.append(1)
        return res

    monkeypatch.setattr(sequence, "initialise", backwards_start)
    config = TrackConfig(orientation_margin=1.0)  # no single-frame test may decide
    track_sequence(seq, tmp_path / "out", asset, config, overwrite=True, progress=False)
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    decisions = [p["orientation"]["decision"] for p in metrics["per_frame"]]
    switched = decisions.index("switched")
    assert 0 < switched < config.orientation_window and decisions[:switched] == ["rewritten"] * switched, decisions
    gt = np.load(seq / "gt.npz")
    tr = np.load(tmp_path / "out" / "track.npz")
    acc = joint_accuracy(tr["raw_joints"], tr["joint_names"], gt["joints"], gt["joint_names"], "exact")
    assert acc.swapped_frames == 0, np.flatnonzero(acc.swapped)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1004, 1019])
def test_walk_that_starts_with_the_back_to_the_cameras(asset, tmp_path, seed):
    """Two cameras, the body facing away from both at frame 0 (157 and 175 degrees from the direction to
    the cameras; seeds found by scanning 1000-1029 for starts beyond 150 degrees, not used to choose
    any default): tracked facing the right way from frame 0, no swapped frame, joints within 40 mm."""
    seq = synth_sequence(asset, tmp_path / "seq", SynthConfig(cams=2, frames=40, seed=seed, motion="walk"))
    track_sequence(seq, tmp_path / "out", asset, TrackConfig(), overwrite=True, progress=False)
    gt = np.load(seq / "gt.npz")
    tr = np.load(tmp_path / "out" / "track.npz")
    acc = joint_accuracy(tr["joints"], tr["joint_names"], gt["joints"], gt["joint_names"], "exact")
    assert acc.swapped_frames == 0 and acc.limb_swapped_frames == 0, (np.flatnonzero(acc.swapped), np.flatnonzero(acc.limbs_swapped))
    assert acc.mean_mm < 40.0, acc.to_json()
    raw = joint_accuracy(tr["raw_joints"], tr["joint_names"], gt["joints"], gt["joint_names"], "exact")
    assert raw.swapped_frames == 0
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    first = metrics["per_frame"][0]["orientation"]
    assert first["test"]["kind"] in ("reflect", "legs") and first["facing_deg"] is not None  # frame 0 is tested
    assert set(metrics["refine"]) >= {"ms_per_frame", "overridden_frames", "joint_change_mm_mean", "stature_m_sequence"}
