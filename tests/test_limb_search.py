"""The limb search of the arm check (tracking/arms.py): both arms swung the wrong way and a stride with
the legs on the wrong sides are brought back, the truth is left alone."""

from __future__ import annotations

import numpy as np
import pytest

from formats import load_asset
from tracking.accuracy import joint_accuracy
from tracking.arms import half_masks, leg_variants, mirrored_swing, search_arms, silhouette_mismatch
from tracking.body import BodyModel
from tracking.config import TrackConfig
from tracking.fit import Fitter
from tracking.observe import observe
from tracking.orientation import exchange_legs, skeleton_mirror
from tracking.rig import open_rig
from tracking.synthetic import SynthConfig, synth_sequence


@pytest.fixture(scope="module")
def stride(tmp_path_factory):
    """The frame of the widest stride of a two-camera walk: (asset, model, fitter, views, cameras, masks,
    true parameters, the frame's true joints and names)."""
    asset = load_asset("default")
    seq = synth_sequence(asset, tmp_path_factory.mktemp("walk") / "seq",
                         SynthConfig(cams=2, frames=24, res=(320, 240), seed=7, motion="walk"))
    gt = np.load(seq / "gt.npz")
    names = [str(n) for n in gt["joint_names"]]
    j = gt["joints"]
    f = int(np.argmax(np.linalg.norm(j[:, names.index("ankle_l")] - j[:, names.index("ankle_r")], axis=1)))
    config = TrackConfig()
    rig = open_rig(seq, config)
    images, _ = rig.frames.read(f)
    views, sils, _ = observe(images, rig, config, {}, {})
    model = BodyModel(asset, "paper")
    true = np.clip(model.params_from_pose(gt["translations"][f], gt["poses"][f], gt["shape"]), *model.lower_upper())
    return asset, model, Fitter(model, config.fit), views, rig.cameras, half_masks(sils), true, j[f:f + 1], names


def _search(stride, start, legs):
    """The arm check's search (its settings) from a short fit of ``start``: (mismatch before, after,
    joint error mm before, after, whether the fit was kept)."""
    asset, model, fitter, views, cams, masks, _, joints, names = stride
    config = TrackConfig()
    res = fitter.fit(views, start, None, shape=False, iterations=config.recheck_iterations)
    before = silhouette_mismatch(fitter, res.params, cams, masks)
    best, after = search_arms(fitter, model, views, cams, masks, res, config.recheck_iterations, gain=0.85, score=before,
                              mirror=True, screen=config.recheck_screen, legs=legs)

    def error(p):
        return joint_accuracy(model.kinematics(p).pos[None], asset.joint_names, joints, names, "exact").mean_mm

    return before, after, error(res.params), error(best.params), best is res


def test_the_truth_is_kept(stride):
    *_, kept = _search(stride, stride[6], legs=True)
    assert kept


def test_both_arms_swung_the_wrong_way_come_back(stride):
    before, after, err0, err1, kept = _search(stride, mirrored_swing(stride[1], stride[6]), legs=True)
    assert not kept and after < 0.85 * before
    assert err0 > 50.0 and err1 < 25.0, (err0, err1)  # measured: 62.0 -> 15.3 mm


def test_legs_on_the_wrong_sides_of_a_stride_come_back_only_with_the_leg_search(stride):
    asset, model = stride[0], stride[1]
    start = exchange_legs(model, skeleton_mirror(asset), stride[6])
    *_, err0, err_arms, _ = _search(stride, start, legs=False)
    before, after, _, err1, kept = _search(stride, start, legs=True)
    assert err0 > 60.0 and err_arms > 60.0, (err0, err_arms)  # measured: 72.5, 72.0 mm (the arms cannot mend legs)
    assert not kept and after < 0.85 * before and err1 < 0.5 * err0, (err1, err0)  # measured: 0.253 -> 0.153, 28.4 mm


def test_leg_variants_bend_the_knee_within_its_limits(stride):
    asset, model, true = stride[0], stride[1], stride[6]
    L = model.layout
    lo, hi = model.lower_upper()
    knee = model.dofs.names.index("knee_l.x")
    for v in leg_variants(model, true, 0):
        assert np.all(v >= lo - 1e-12) and np.all(v <= hi + 1e-12)
        assert np.array_equal(v[L.angles][model.dofs.names.index("knee_r.x")], true[L.angles][model.dofs.names.index("knee_r.x")])
    bends = [v[L.angles][knee] for v in leg_variants(model, true, 0)]
    assert min(bends) < -1.0 and max(bends) == 0.0  # the shipped knee flexes negative about x: bent 1.2 rad, and straight
