"""The arm check's search (tracking/arms.py): both arms swung the wrong way are brought back (the gain is
asked of the whole search, not of each arm), the truth is left alone."""

from __future__ import annotations

import numpy as np
import pytest

from formats import load_asset
from tracking.accuracy import joint_accuracy
from tracking.arms import half_masks, mirrored_swing, search_arms, silhouette_mismatch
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


def _search(stride, start):
    """The arm check's search (its settings) from a short fit of ``start``: (mismatch before, after,
    joint error mm before, after, whether the fit was kept)."""
    asset, model, fitter, views, cams, masks, _, joints, names = stride
    config = TrackConfig()
    res = fitter.fit(views, start, None, shape=False, iterations=config.recheck_iterations)
    before = silhouette_mismatch(fitter, res.params, cams, masks)
    best, after = search_arms(fitter, model, views, cams, masks, res, config.recheck_iterations, gain=0.85, score=before,
                              mirror=True, screen=config.recheck_screen)

    def error(p):
        return joint_accuracy(model.kinematics(p).pos[None], asset.joint_names, joints, names, "exact").mean_mm

    return before, after, error(res.params), error(best.params), best is res


def test_the_truth_is_kept(stride):
    *_, kept = _search(stride, stride[6])
    assert kept


def test_both_arms_swung_the_wrong_way_come_back(stride):
    before, after, err0, err1, kept = _search(stride, mirrored_swing(stride[1], stride[6]))
    assert not kept and after < 0.85 * before
    assert err0 > 50.0 and err1 < 25.0, (err0, err1)  # measured: 62.0 -> 15.3 mm

