"""Cameras whose silhouette lacks the legs (tracking/unseen.py): found from the body at the frame's pose,
and their leg contours kept out of the fit, so the shape does not shorten to where that silhouette ends."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from formats import load_asset
from tracking.body import BodyModel, stature
from tracking.cameras import load_calibration
from tracking.config import TrackConfig
from tracking.distance import distance_field
from tracking.fit import Fitter, View
from tracking.observe import contour_samples
from tracking.silhouette import Silhouette, outline
from tracking.synthetic import SynthConfig, synth_sequence
from tracking.unseen import legs_unseen


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    """A two-camera walk's first frame: (asset, model, fitter, cameras, true masks, true parameters)."""
    asset = load_asset("default")
    seq = synth_sequence(asset, tmp_path_factory.mktemp("walk") / "seq",
                         SynthConfig(cams=2, frames=1, res=(320, 240), seed=5, motion="walk"))
    gt = np.load(seq / "gt.npz")
    cams = list(load_calibration(seq).values())
    masks = [np.where(cv2.imread(str(sorted((seq / "masks" / c.name).iterdir())[0]), cv2.IMREAD_GRAYSCALE) > 127, 255, 0)
             .astype(np.uint8) for c in cams]
    model = BodyModel(asset, "paper")
    true = np.clip(model.params_from_pose(gt["translations"][0], gt["poses"][0], gt["shape"]), *model.lower_upper())
    return asset, model, Fitter(model, TrackConfig().fit), cams, masks, true


def _observe(cams, masks, feet_lost_in: int | None = None, fraction: float = 0.08):
    """Silhouettes and views of ``masks``; with ``feet_lost_in`` that camera's mask loses its lowest
    ``fraction`` of the person's height (shoes taken for shadow)."""
    config = TrackConfig()
    sils, views = [], []
    for k, (cam, mask) in enumerate(zip(cams, masks)):
        mask = mask.copy()
        if k == feet_lost_in:
            ys = np.nonzero(mask)[0]
            mask[int(ys.max() - fraction * (ys.max() - ys.min())):] = 0
        sil = Silhouette(mask, *outline(mask), 20.0)
        sils.append(sil)
        views.append(View(cam, distance_field(sil.mask, sil.bbox, config.distance, config.margin_px), contour_samples(sil, cam)))
    return sils, views


def test_the_camera_that_lost_the_feet_is_found(frame):
    _, _, fitter, cams, masks, true = frame
    assert legs_unseen(fitter, true, cams, _observe(cams, masks)[0]) == {}
    for k in (0, 1):
        sils = _observe(cams, masks, feet_lost_in=k)[0]
        unseen = legs_unseen(fitter, true, cams, sils)
        assert list(unseen) == [k] and unseen[k] < sils[k].bbox[3] - 1  # the row where that silhouette ends


def test_the_shape_does_not_shorten_to_a_silhouette_without_feet(frame):
    """Fitted with shape from the true pose, the silhouettes of one camera lacking the feet shorten the
    body (against the same fit to the whole silhouettes) unless that camera's leg contours are left out."""
    asset, model, fitter, cams, masks, true = frame
    sils, views = _observe(cams, masks, feet_lost_in=0)
    unseen = legs_unseen(fitter, true, cams, sils)

    def height(views, **kw):
        b = fitter.fit(views, true, None, shape=True, iterations=30, **kw).params[model.layout.shape]
        return stature(asset, np.pad(b, (0, asset.n_components - b.size)))

    whole, naive, kept = height(_observe(cams, masks)[1]), height(views), height(views, legs_unseen=unseen)
    assert list(unseen) == [0]
    assert naive < whole - 0.02 and abs(kept - whole) < 0.01, (naive, kept, whole)  # measured 1.544 / 1.574 / 1.575 m


def test_a_body_drawn_short_still_finds_the_camera_without_feet(frame):
    """The other camera's silhouette reaching below the body drawn at the frame's pose (here 5 cm too high:
    a prediction or start too short) shows the legs all the more: the camera without its feet is found."""
    _, model, fitter, cams, masks, true = frame
    raised = true.copy()
    raised[model.layout.translation.start + 2] += 0.05  # z up
    assert legs_unseen(fitter, raised, cams, _observe(cams, masks)[0]) == {}
    for k in (0, 1):
        sils = _observe(cams, masks, feet_lost_in=k)[0]
        assert list(legs_unseen(fitter, raised, cams, sils)) == [k]
