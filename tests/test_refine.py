"""The offline refinement pass (tracking/refine.py): smoothing with outliers, joint limits, turns through
180 degrees, lost frames, and one shape for the sequence."""

from __future__ import annotations

import numpy as np
import pytest

from formats import load_asset, rodrigues
from tracking.body import BodyModel
from tracking.orientation import rest_forward
from tracking.refine import refine, smooth, smoothing_weight

UP = np.array([0.0, 0.0, 1.0])


@pytest.fixture(scope="module")
def model():
    return BodyModel(load_asset("default"), "paper")


def _rotation_error_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    R = rodrigues(a) @ np.swapaxes(rodrigues(b), -1, -2)
    return np.degrees(np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))


def _true_motion(model, F=90, fps=30.0):
    """A smooth motion: walking round, turning 1.5 times (the axis-angle wraps at 180 degrees), every joint
    swinging at about 1 Hz between its limits; the elbows and knees reach theirs."""
    L = model.layout
    t = np.arange(F) / fps
    x = np.zeros((F, L.size))
    heading = 3 * np.pi * t / t[-1]
    x[:, L.translation] = np.stack([np.cos(heading), np.sin(heading), 0.9 + 0.02 * np.sin(4 * t)], axis=1)
    tilt = 0.1 * np.sin(2 * t)
    x[:, L.rotation] = np.stack([np.array(_rotvec(rodrigues(h * UP) @ rodrigues([a, 0.0, 0.0]))) for h, a in zip(heading, tilt)])
    lo, hi = model.dofs.lower, model.dofs.upper
    lo_f, hi_f = np.maximum(lo, -1.2), np.minimum(hi, 1.2)
    phase = np.linspace(0, 2 * np.pi, model.n_dof, endpoint=False)
    x[:, L.angles] = lo_f + (hi_f - lo_f) * (0.5 + 0.55 * np.sin(2 * np.pi * 1.0 * t[:, None] + phase))
    x[:, L.angles] = np.clip(x[:, L.angles], lo, hi)  # the 0.55 amplitude holds each joint at a limit for a while
    x[:, L.shape] = 0.5
    return x


def _rotvec(R):
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


def test_refinement_removes_noise_and_outliers_within_joint_limits(model):
    L = model.layout
    rng = np.random.default_rng(3)
    true = _true_motion(model)
    F = true.shape[0]
    z = true.copy()
    z[:, L.angles] += rng.normal(0, np.radians(2.0), (F, model.n_dof))
    z[:, L.angles] = np.clip(z[:, L.angles], model.dofs.lower, model.dofs.upper)  # as the fit clips
    z[:, L.translation] += rng.normal(0, 0.004, (F, 3))
    z[:, L.rotation] = np.stack([_rotvec(rodrigues(rng.normal(0, np.radians(1.0), 3)) @ rodrigues(r)) for r in true[:, L.rotation]])
    shoulder = model.dofs.names.index("shoulder_l.x")
    z[30, L.angles.start + shoulder] += 1.0  # one frame's arm swung the wrong way
    hip = model.dofs.names.index("hip_r.x")
    z[50:52, L.angles.start + hip] -= 0.8  # two frames with a leg out of place
    z[70] = np.nan  # a lost frame
    status = ["tracked"] * F
    status[70] = "lost"
    out = refine(model, z, status, np.zeros((F, model.n_shape, model.n_shape)), 30.0, UP, rest_forward(model),
                 cutoff_hz=4.0, outlier=2.5, iterations=3)
    ok = np.isfinite(z).all(axis=1)
    err_raw = np.degrees(np.abs(z[ok][:, L.angles] - true[ok][:, L.angles]))
    err = np.degrees(np.abs(out.params[:, L.angles] - true[:, L.angles]))
    assert err[ok].mean() < 0.7 * err_raw.mean(), (err[ok].mean(), err_raw.mean())  # measured 0.61x
    assert err[30, shoulder] < 5.0 and err_raw[30, shoulder] > 50.0
    assert err[50:52, hip].max() < 6.0
    assert err[70].mean() < 3.0  # the lost frame interpolated
    assert {30, 50, 51} <= set(out.overridden_frames())
    assert (out.params[:, L.angles] >= model.dofs.lower - 1e-12).all() and (out.params[:, L.angles] <= model.dofs.upper + 1e-12).all()
    rot_err = _rotation_error_deg(out.params[:, L.rotation], true[:, L.rotation])
    rot_raw = _rotation_error_deg(z[ok][:, L.rotation], true[ok][:, L.rotation])
    assert rot_err.max() < 2.0 and rot_err[ok].mean() < 0.8 * rot_raw.mean()  # no spin where the axis-angle wraps
    t_err = np.linalg.norm(out.params[:, L.translation] - true[:, L.translation], axis=1)
    assert t_err[ok].mean() < 0.8 * np.linalg.norm(z[ok][:, L.translation] - true[ok][:, L.translation], axis=1).mean()


def test_smoother_is_a_low_pass_filter_and_keeps_linear_motion():
    F = 200
    t = np.arange(F)
    lam = smoothing_weight(4.0, 30.0)
    line = np.stack([0.3 + 0.01 * t, -0.02 * t], axis=1)
    assert np.abs(smooth(line, np.ones_like(line), np.full(2, lam)) - line).max() < 1e-9  # no lag on steady motion
    gain = []
    for hz in (1.0, 4.0, 10.0):
        s = np.sin(2 * np.pi * hz / 30.0 * t)[:, None]
        out = smooth(s, np.ones_like(s), np.array([lam]))
        gain.append(np.abs(out[50:150]).max() / np.abs(s[50:150]).max())
    assert gain[0] > 0.97 and abs(gain[1] - 0.5 ** 0.5) < 0.01 and gain[2] < 0.15, gain  # half power at the cut-off


def test_one_shape_for_the_sequence_with_the_root_joints_kept(model):
    """Every frame gets the final shape estimate; each frame's root joint stays where its fit put it."""
    L = model.layout
    true = _true_motion(model, F=30)
    rng = np.random.default_rng(1)
    z = true.copy()
    z[:, L.shape] = np.linspace(0.0, 1.0, 30)[:, None] * rng.normal(size=model.n_shape)  # converging over the frames
    info = np.zeros((30, model.n_shape, model.n_shape))
    info[:25] = np.eye(model.n_shape)  # the last five frames did not inform the shape
    out = refine(model, z, ["tracked"] * 30, info, 30.0, UP, rest_forward(model), cutoff_hz=8.0, outlier=2.5, iterations=3)
    assert np.allclose(out.shape, z[24, L.shape]) and np.allclose(out.params[:, L.shape], z[24, L.shape])
    none = refine(model, z, ["tracked"] * 30, np.zeros_like(info), 30.0, UP, rest_forward(model), 8.0, 2.5, 3)
    assert none.shape is None and np.allclose(none.params[:, L.shape], z[:, L.shape])
    root = np.stack([model.kinematics(p).pos[model.root] for p in out.params])
    root_per_frame_shapes = np.stack([model.kinematics(p).pos[model.root] for p in none.params])
    assert np.abs(root - root_per_frame_shapes).max() < 1e-4  # the same root joints, whatever the shape


def _turned(model, x: np.ndarray, deg: float) -> np.ndarray:
    """Copies of the rows ``x`` (n, P) turned by ``deg`` about the up axis (the global rotation only)."""
    L = model.layout
    out = x.copy()
    out[:, L.rotation] = np.stack([_rotvec(rodrigues(np.radians(deg) * UP) @ rodrigues(r)) for r in x[:, L.rotation]])
    return out


def test_a_heading_excursion_is_left_out_and_a_single_jump_kept(model):
    """Six frames that a re-initialisation started 115 degrees off and the next one brought back are
    replaced by their neighbours' motion; the same frames fitted well (not poor), a jump that stays (a
    corrected start), a fast turn and a jump within ``max_turn_dps`` are not excursions. (Here, with exact neighbours, the robust smoother alone
    would pull the six frames back too; on c2-03-hop-studio of the suite, every frame poor, it kept
    them facing backwards.)"""
    L = model.layout
    true = _true_motion(model)  # turning 6 degrees per frame
    F = true.shape[0]
    z = true.copy()
    z[40:46] = _turned(model, true[40:46], 115.0)
    status = ["tracked"] * F
    status[40:46] = ["initialised"] + ["poor"] * 5
    info = np.zeros((F, model.n_shape, model.n_shape))
    out = refine(model, z, status, info, 30.0, UP, rest_forward(model), cutoff_hz=8.0, outlier=2.5, iterations=3)
    assert out.excursions == tuple(range(40, 46))
    err = _rotation_error_deg(out.params[:, L.rotation], true[:, L.rotation])
    assert err[40:46].max() < 2.0 and err.max() < 2.0, err.max()  # 115 degrees before
    assert refine(model, z, status, info, 30.0, UP, rest_forward(model), 8.0, 2.5, 3, max_turn_dps=4000.0).excursions == ()
    assert refine(model, z, ["tracked"] * F, info, 30.0, UP, rest_forward(model), 8.0, 2.5, 3).excursions == ()  # fitted well
    stays = true.copy()
    stays[:40] = _turned(model, true[:40], 115.0)  # wrong until frame 40, right after
    assert refine(model, stays, ["poor"] * F, info, 30.0, UP, rest_forward(model), 8.0, 2.5, 3).excursions == ()
    fast = true.copy()
    fast[:, L.rotation] = _turned(model, true, 0.0)[:, L.rotation]
    fast[40:46] = np.stack([_turned(model, true[f:f + 1], 25.0 * (f - 39))[0] for f in range(40, 46)])  # 750 deg/s
    fast[46:] = _turned(model, true[46:], 150.0)  # and on from there: a fast turn, no jump back
    assert refine(model, fast, ["poor"] * F, info, 30.0, UP, rest_forward(model), 8.0, 2.5, 3).excursions == ()
