"""The limb search (tracking/arms.py): both arms swung the wrong way are brought back (the gain is asked of
the whole search, not of each arm), a leg on the wrong side of the stride too (the start's leg search),
the truth is left alone."""

from __future__ import annotations

import numpy as np
import pytest

from formats import load_asset
from tracking.accuracy import joint_accuracy
from tracking.arms import SEARCH_GAIN, half_masks, leg_variants, mirrored_swing, search_arms, search_legs, silhouette_mismatch
from tracking.body import BodyModel
from tracking.config import TrackConfig
from tracking.fit import Fitter
from tracking.observe import observe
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


def _error(stride, params) -> float:
    """Mean joint error (mm) of ``params`` against the stride frame's true joints."""
    asset, model, *_, joints, names = stride
    return joint_accuracy(model.kinematics(params).pos[None], asset.joint_names, joints, names, "exact").mean_mm


def _search(stride, start):
    """The arm check's search (its settings) from a short fit of ``start``: (mismatch before, after,
    joint error mm before, after, whether the fit was kept)."""
    asset, model, fitter, views, cams, masks, _, joints, names = stride
    config = TrackConfig()
    res = fitter.fit(views, start, None, shape=False, iterations=config.recheck_iterations)
    before = silhouette_mismatch(fitter, res.params, cams, masks)
    best, after = search_arms(fitter, model, views, cams, masks, res, config.recheck_iterations, gain=SEARCH_GAIN,
                              score=before, mirror=True, screen=config.recheck_screen)
    return before, after, _error(stride, res.params), _error(stride, best.params), best is res


def _search_legs(stride, start):
    """The start's leg search (its settings) from a short fit of ``start``: as ``_search``."""
    asset, model, fitter, views, cams, masks, *_ = stride
    n_it = TrackConfig().init_iterations // 2
    res = fitter.fit(views, start, None, shape=False, iterations=n_it)
    best, after = search_legs(fitter, model, views, cams, masks, res, n_it)
    return (silhouette_mismatch(fitter, res.params, cams, masks), after, _error(stride, res.params),
            _error(stride, best.params), best is res)


def test_the_truth_is_kept(stride):
    *_, kept = _search(stride, stride[6])
    assert kept


def test_both_arms_swung_the_wrong_way_come_back(stride):
    before, after, err0, err1, kept = _search(stride, mirrored_swing(stride[1], stride[6]))
    assert not kept and after < SEARCH_GAIN * before
    assert err0 > 50.0 and err1 < 25.0, (err0, err1)  # measured: 62.0 -> 15.3 mm


def test_the_start_leg_search_keeps_the_truth(stride):
    *_, kept = _search_legs(stride, stride[6])
    assert kept


def test_a_leg_on_the_wrong_side_of_the_stride_comes_back(stride):
    model, true = stride[1], stride[6]
    # the worst of each leg placed as the front or the rear leg of a stride: the wrong side for one of them
    start = max((leg_variants(model, true, leg)[k] for leg in range(2) for k in (1, 2)), key=lambda p: _error(stride, p))
    before, after, err0, err1, kept = _search_legs(stride, start)
    assert not kept and after < SEARCH_GAIN * before
    assert err0 > 20.0 and err1 < 12.0, (err0, err1)  # mean over the 17 joints, one leg wrong: measured 28.6 -> 8.0 mm
