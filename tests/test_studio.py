"""Studio light: shadow suppression, exposure compensation, the studio simulator, the new motions and
the joint-accuracy / swap metrics."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from conftest import shared_path
from formats import load_asset
from tracking.accuracy import body_frames, joint_accuracy
from tracking.body import skeleton_roles
from tracking.cameras import load_calibration
from tracking.motions import facing_heading, left_right_hips, procedural_motion
from tracking.silhouette import SilhouetteConfig, frame_statistics, median_background, segment
from tracking.studio import StudioConfig
from tracking.synthetic import SynthConfig, heading_towards_cameras, synth_sequence


@pytest.fixture(scope="module")
def asset():
    return load_asset("default")


def _iou(a, b):
    return np.count_nonzero(a & b) / np.count_nonzero(a | b)


def _scene(rng, size=(240, 320)):
    """A textured room (wall and a floor from row 150), a person (body and arm) standing on the floor, and
    the person's soft shadow on the floor beside the feet: (background, person mask, shadow mask,
    shadow attenuation map) with the attenuation 1 outside the shadow and 0.5 in its core."""
    h, w = size
    bg = np.empty((h, w, 3), np.float32)
    bg[:150] = (150, 140, 120)
    bg[150:] = (110, 120, 125)
    for _ in range(12):
        x, y = int(rng.integers(0, w - 40)), int(rng.integers(0, h - 30))
        cv2.rectangle(bg, (x, y), (x + int(rng.integers(15, 40)), y + int(rng.integers(10, 30))), rng.uniform(40, 220, 3).tolist(), -1)
    bg += cv2.GaussianBlur(rng.normal(0, 6, (h, w)).astype(np.float32), (0, 0), 1.5)[..., None]
    person = np.zeros((h, w), np.uint8)
    cv2.ellipse(person, (150, 120), (22, 80), 0, 0, 360, 255, -1)
    cv2.ellipse(person, (185, 95), (35, 7), 25, 0, 360, 255, -1)
    shadow = np.zeros((h, w), np.uint8)
    cv2.ellipse(shadow, (205, 200), (60, 14), -10, 0, 360, 255, -1)
    shadow[person > 0] = 0
    att = 1.0 - 0.5 * cv2.GaussianBlur(shadow.astype(np.float32) / 255.0, (0, 0), 2.0)
    return np.clip(bg, 0, 255), person > 0, shadow > 0, att


def _frame(bg, person, att, rng, gain=(1.0, 1.0, 1.0), colour=(60, 70, 170), noise=3.0):
    img = bg * att[..., None]
    img[person] = colour
    img = cv2.GaussianBlur(img, (0, 0), 0.6) * np.float32(gain)
    return np.clip(img + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)


def _plate(bg, rng, gain=(1.0, 1.0, 1.0), noise=3.0):
    return np.clip(bg * np.float32(gain) + rng.normal(0, noise, bg.shape), 0, 255).astype(np.uint8)


# ------------------------------------------------------------------ silhouettes
def test_cast_shadow_is_not_person():
    """A person's shadow on the floor (half the light, soft edge) is segmented as person by plain
    subtraction and left out by the brightness/chromaticity test; the person's own pixels stay."""
    rng = np.random.default_rng(1)
    bg, person, shadow, att = _scene(rng)
    img, plate = _frame(bg, person, att, rng), _plate(bg, rng)
    plain = segment(img, plate, SilhouetteConfig(shadow=False)).mask > 0
    with_test = segment(img, plate, SilhouetteConfig()).mask > 0
    assert np.count_nonzero(plain & shadow) > 0.8 * np.count_nonzero(shadow)  # the shadow would be person
    assert _iou(plain, person) < 0.8
    assert np.count_nonzero(with_test & shadow) < 0.03 * np.count_nonzero(shadow)
    assert _iou(with_test, person) > 0.97


def test_small_blob_inside_the_predicted_body_is_kept():
    """A leg cut off the torso (a gap of background colour, as dark trousers over a floor of their hue
    leave) is a blob below ``blob_ratio`` of the torso: dropped by size alone, kept when the body predicted
    for the frame covers it (``clean_mask``'s ``expected``), while a stray blob of the same size outside the
    prediction is still dropped."""
    rng = np.random.default_rng(3)
    bg, person, _, _ = _scene(rng)
    leg = np.zeros(person.shape, np.uint8)
    cv2.ellipse(leg, (150, 222), (6, 12), 0, 0, 360, 255, -1)  # below the torso (which ends at row 200)
    stray = np.zeros(person.shape, np.uint8)
    cv2.ellipse(stray, (40, 210), (6, 12), 0, 0, 360, 255, -1)
    leg, stray = leg > 0, stray > 0
    att = np.ones(person.shape, np.float32)
    img, plate = _frame(bg, person | leg | stray, att, rng), _plate(bg, rng)
    predicted = cv2.dilate((person | leg).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0  # a few px off is fine

    def inside(xy):
        return predicted[xy[:, 1], xy[:, 0]]

    alone = segment(img, plate, SilhouetteConfig()).mask > 0
    guided = segment(img, plate, SilhouetteConfig(), expected=inside).mask > 0
    off = segment(img, plate, SilhouetteConfig(model_blobs=None), expected=inside).mask > 0
    n_leg = np.count_nonzero(leg)
    assert np.count_nonzero(alone & leg) == 0 and np.count_nonzero(off & leg) == 0
    assert np.count_nonzero(guided & leg) > 0.85 * n_leg
    assert np.count_nonzero(guided & stray) == 0 and np.count_nonzero(alone & stray) == 0
    assert _iou(guided, person | leg) > _iou(alone, person | leg) + 0.5 * n_leg / np.count_nonzero(person | leg)


def test_exposure_and_white_balance_change_against_the_plate():
    """The frame is 25 % darker than its plate with a blue cast: plain subtraction makes the whole room
    foreground; the fitted per-channel gain recovers the change within 1 % and the silhouette."""
    rng = np.random.default_rng(2)
    bg, person, _, att = _scene(rng)
    att[:] = 1.0
    gain = np.array([0.82, 0.75, 0.7])  # B, G, R
    img, plate = _frame(bg, person, att, rng, gain=gain), _plate(bg, rng)
    stats = frame_statistics(img, plate, SilhouetteConfig())
    assert np.abs(stats.gain / gain - 1).max() < 0.01
    plain = segment(img, plate, SilhouetteConfig(gain=False, shadow=False)).mask > 0
    assert _iou(plain, person) < 0.5
    sil = segment(img, plate, SilhouetteConfig())
    assert _iou(sil.mask > 0, person) > 0.97
    assert np.allclose(sil.gain, stats.gain)


def test_estimated_background_with_drifting_exposure():
    """Without a plate: the temporal median of frames whose exposure drifts by +-15 % (the person moving
    across), then each frame against it with its own gain."""
    rng = np.random.default_rng(3)
    bg, _, _, att = _scene(rng)
    att[:] = 1.0
    frames, masks = [], []
    for k, g in enumerate(np.linspace(0.85, 1.15, 7)):
        person = np.zeros(bg.shape[:2], np.uint8)
        cv2.ellipse(person, (40 + 40 * k, 120), (18, 70), 0, 0, 360, 255, -1)
        frames.append(_frame(bg, person > 0, att, rng, gain=(g, g * 1.02, g * 0.98)))
        masks.append(person > 0)
    est = median_background(frames)
    ious = [_iou(segment(f, est, SilhouetteConfig()).mask > 0, m) for f, m in zip(frames, masks)]
    plain = [_iou(segment(f, est, SilhouetteConfig(gain=False)).mask > 0, m) for f, m in zip(frames, masks)]
    assert min(ious) > 0.95, ious
    assert min(plain) < 0.5, plain


def test_dev_studio_sequence_silhouettes():
    """dev-studio-2cam (floor shadows, exposure drift, plate at another exposure): IoU against the true
    masks on every 6th frame; measured over all 60 frames with scripts/eval_silhouettes.py: median
    0.974, worst 0.934 (plain subtraction: 0.763 / 0.353)."""
    seq = shared_path("sequences", "dev-studio-2cam")
    ious = []
    for cam in ("cam0", "cam1"):
        plate = cv2.imread(str(seq / "background" / f"{cam}.jpg"))
        for f in range(0, 60, 6):
            img = cv2.imread(str(seq / "images" / cam / f"{f:06d}.jpg"))
            truth = cv2.imread(str(seq / "masks" / cam / f"{f:06d}.png"), cv2.IMREAD_GRAYSCALE) > 127
            ious.append(_iou(segment(img, plate).mask > 0, truth))
    assert np.median(ious) > 0.965 and min(ious) > 0.92, ious


# ------------------------------------------------------------------ the studio simulator
@pytest.fixture(scope="module")
def studio_twins(asset, tmp_path_factory):
    root = tmp_path_factory.mktemp("studio")
    cfg = SynthConfig(cams=2, frames=6, res=(320, 240), seed=4, motion="walk", heading="away")
    plain = synth_sequence(asset, root / "plain", cfg)
    studio = synth_sequence(asset, root / "studio", dataclasses.replace(cfg, studio=StudioConfig(light=(1.5, -1.0, 2.6))))
    return plain, studio


def _read(seq, sub, cam, f, flag=cv2.IMREAD_COLOR):
    return cv2.imread(str(seq / sub / cam / f"{f:06d}.{'jpg' if sub == 'images' else 'png'}"), flag)


def test_studio_sequence_has_the_shadow_drift_and_plate_it_records(studio_twins):
    plain, studio = studio_twins
    gt = np.load(studio / "gt.npz")
    assert np.allclose(gt["light_position"], (1.5, -1.0, 2.6))
    gains, plates, darkness = gt["exposure_gain"], gt["plate_gain"], float(gt["shadow_darkness"])
    assert gains.shape == (6, 2, 3) and plates.shape == (2, 3) and 0.3 <= darkness <= 0.6
    for k, cam in enumerate(("cam0", "cam1")):
        plate = cv2.imread(str(studio / "background" / f"{cam}.jpg")).astype(np.float64)
        plain_plate = cv2.imread(str(plain / "background" / f"{cam}.jpg")).astype(np.float64)
        # the plate is the plain twin's room at its own exposure, at least 10 % off in log gain
        bright = plain_plate.min(axis=2) > 40
        assert np.allclose(np.median(plate[bright] / plain_plate[bright], axis=0), plates[k], atol=0.02)
        assert abs(np.log(plates[k]).mean()) > 0.09
        for f in range(6):
            img = _read(studio, "images", cam, f).astype(np.float64)
            mask = _read(studio, "masks", cam, f, cv2.IMREAD_GRAYSCALE) > 0
            shade = _read(studio, "shadows", cam, f, cv2.IMREAD_GRAYSCALE) > 0
            assert np.array_equal(mask, _read(plain, "masks", cam, f, cv2.IMREAD_GRAYSCALE) > 0)  # same body, same cameras
            assert shade.sum() > 200 and not (shade & mask).any()  # a cast shadow, never on the person
            lit = ~mask & ~cv2.dilate(shade.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool) & bright
            ratio = img / np.maximum(plain_plate, 1.0)
            assert np.allclose(np.median(ratio[lit], axis=0), gains[f, k], atol=0.03)  # the recorded exposure
            # in the shadow the floor is darker, down to the recorded darkness in its core
            dark = (ratio[shade & bright] / gains[f, k]).mean(axis=1)
            assert np.median(dark) < 1 - 0.3 * darkness and abs(np.percentile(dark, 5) - (1 - darkness)) < 0.1, (np.percentile(dark, [5, 50]), darkness)
    # stronger noise than the plain twin: the frame-to-frame difference of the static room
    a, b = (_read(studio, "images", "cam0", f).astype(np.float64) for f in (0, 1))
    pa, pb = (_read(plain, "images", "cam0", f).astype(np.float64) for f in (0, 1))
    still = ~(_read(studio, "masks", "cam0", 0, 0) > 0) & ~(_read(studio, "masks", "cam0", 1, 0) > 0)
    assert np.std((a / gains[0, 0] - b / gains[1, 0])[still]) > 1.5 * np.std((pa - pb)[still])


def test_heading_away_puts_the_back_to_the_cameras(asset, studio_twins):
    plain, _ = studio_twins
    gt = np.load(plain / "gt.npz")
    cams = list(load_calibration(plain).values())
    h = facing_heading(gt["joints"][:1], *left_right_hips(asset))[0]
    towards = heading_towards_cameras(cams, gt["joints"][0, 0, :2])
    assert abs(np.angle(np.exp(1j * (h - towards - np.pi)))) < np.radians(5)


# ------------------------------------------------------------------ motions
def _motion(asset, name, seed, frames=60):
    b = np.zeros(asset.n_components)
    poses, trans = procedural_motion(asset, name, frames, 30.0, b, np.random.default_rng(seed))
    verts, joints = asset.evaluate(np.zeros((frames, b.size)), poses, trans)
    return poses, trans, verts, joints


@pytest.mark.parametrize("name", ["turn", "circle", "hop", "kick", "cross"])
def test_new_motions_are_smooth_within_limits_and_do_what_they_say(asset, name):
    left, right = left_right_hips(asset)
    roles = skeleton_roles(asset)
    lim = asset.joint_dof_limits
    for seed in (0, 1):
        poses, trans, verts, joints = _motion(asset, name, seed)
        nonroot = np.arange(asset.n_joints) != np.flatnonzero(asset.joint_parents < 0)[0]
        lo, hi = lim[nonroot][None, ..., 0], lim[nonroot][None, ..., 1]
        assert (poses[:, nonroot] >= lo - 1e-9).all() and (poses[:, nonroot] <= hi + 1e-9).all()
        speed = np.linalg.norm(np.diff(joints, axis=0), axis=2) * 30.0
        jerk = np.linalg.norm(np.diff(joints, 2, axis=0), axis=2)  # m per frame^2
        assert speed.max() < 7.0 and jerk.max() < (0.16 if name == "hop" else 0.08), (speed.max(), jerk.max())
        floor = verts[..., 2].min(axis=1)
        heading = np.unwrap(facing_heading(joints, left, right))
        if name != "hop":
            assert np.abs(floor).max() < 1e-6  # feet on the floor
        if name == "turn":  # a full turn in place
            assert abs(abs(heading[-1] - heading[0]) - 2 * np.pi) < np.radians(3)
            assert np.ptp(trans[:, :2], axis=0).max() < 1e-9
        elif name == "circle":  # the root on a circle, facing along it
            p = trans[:, :2]
            A = np.c_[2 * p, np.ones(len(p))]
            c = np.linalg.lstsq(A, (p ** 2).sum(axis=1), rcond=None)[0]
            r = np.linalg.norm(p - c[:2], axis=1)
            assert 0.55 < r.mean() < 1.25 and np.ptp(r) < 0.01
            v = np.gradient(p, axis=0)
            fwd = np.stack([np.sin(heading), -np.cos(heading)], axis=1)
            assert ((v * fwd).sum(axis=1) / np.linalg.norm(v, axis=1)).min() > 0.99
        elif name == "hop":  # feet leave the floor (by 8-20 cm) and land again
            assert 0.07 < floor.max() < 0.21 and (floor < 1e-6).sum() >= 10
        elif name == "kick":  # one foot up in front, the other on the floor
            ankles = joints[:, [c[-1] for c in roles.legs], 2]
            assert ankles.max() > 0.3 and ankles.min(axis=1)[np.argmax(ankles.max(axis=1))] < 0.15
        else:  # cross: the wrists change sides in front of the chest
            lat = joints[:, left] - joints[:, right]
            rest = asset.joints_of(asset.mean_vertices.astype(np.float64))
            wl, wr = (max(roles.arms, key=lambda c: s * rest[c[0], 0])[-1] for s in (1.0, -1.0))
            side = ((joints[:, wl] - joints[:, wr]) * lat).sum(axis=1) / np.linalg.norm(lat, axis=1)
            assert side.max() > 0.3 and side.min() < -0.05


def test_three_cameras_surround_the_area_and_keep_a_circle_walk_in_view(asset, tmp_path):
    seq = synth_sequence(asset, tmp_path / "c3", SynthConfig(cams=3, frames=30, res=(160, 120), seed=9, motion="circle"))
    cams = list(load_calibration(seq).values())
    centre = np.load(seq / "gt.npz")["translations"][:, :2].mean(axis=0)
    az = np.sort([np.arctan2(*(c.centre[:2] - centre)[::-1]) for c in cams])
    gaps = np.degrees(np.diff(np.r_[az, az[0] + 2 * np.pi]))
    assert gaps.min() > 95 and gaps.max() < 145, gaps
    for c in cams:  # the person never touches the image border
        for f in range(30):
            m = cv2.imread(str(seq / "masks" / c.name / f"{f:06d}.png"), cv2.IMREAD_GRAYSCALE)
            assert m[0].max() == m[-1].max() == m[:, 0].max() == m[:, -1].max() == 0


def test_makehuman_walk_is_retargeted_upright_looped_and_turned(asset, tmp_path):
    """The CC0 MakeHuman walk (+Z up, 14 frames at 24 fps, MakeHuman's joint names) becomes 45 frames at
    30 fps of an upright body facing the requested heading."""
    from tracking.retarget import retarget_bvh

    bvh = shared_path("motions", "makehuman-walk1.bvh")
    b = np.zeros(asset.n_components)
    poses, trans = retarget_bvh(asset, bvh, 45, 30.0, b)
    assert poses.shape[0] == 45
    _, joints = asset.evaluate(np.zeros((45, b.size)), poses, trans)
    roles = skeleton_roles(asset)
    head, pelvis = roles.spine[-1], roles.spine[0]
    assert (joints[:, head, 2] - joints[:, pelvis, 2] > 0.45).all()  # upright
    assert (joints[:, [c[-1] for c in roles.legs], 2].min(axis=1) < 0.15).all()  # a foot near the floor
    seq = synth_sequence(asset, tmp_path / "bvh", SynthConfig(cams=2, frames=10, res=(160, 120), motion=str(bvh), heading=90.0))
    h = facing_heading(np.load(seq / "gt.npz")["joints"][:1], *left_right_hips(asset))[0]
    assert abs(np.degrees(np.angle(np.exp(1j * (h - np.pi / 2))))) < 1.0


# ------------------------------------------------------------------ joint accuracy and swaps
def _walking_joints(asset, frames=20):
    poses, trans, _, joints = _motion(asset, "walk", 3, frames)
    return joints, [str(n) for n in asset.joint_names]


def test_joint_error_exact_and_with_body_frame_offsets_removed(asset):
    true, names = _walking_joints(asset)
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 0.01, true.shape)
    acc = joint_accuracy(true + noise, names, true, names, "exact")
    assert abs(acc.mean_mm - 1000 * np.linalg.norm(noise, axis=2).mean()) < 1e-6 and acc.swapped_frames == 0
    # a skeleton whose joints sit 3 cm elsewhere in the body frame (turning with the body): exact sees it,
    # the offset comparison removes it and keeps the noise
    B = body_frames(true, {n: i for i, n in enumerate(names)})
    offset = rng.normal(0, 0.03, (len(names), 3))
    other = true + np.einsum("fij,kj->fki", B, offset)
    assert joint_accuracy(other, names, true, names, "exact").mean_mm > 30
    acc = joint_accuracy(other + noise, names, true, names, "offset")
    assert acc.mean_mm < 1000 * np.linalg.norm(noise, axis=2).mean() + 1.0
    assert acc.p95_mm >= acc.mean_mm and acc.swapped_frames == 0
    # a truth with only some of the joints, in another order, named as in ../shared/sequences
    sub = ["shoulder_l", "shoulder_r", "hip_l", "hip_r", "neck", "pelvis", "knee_l"]
    idx = [names.index(n) for n in sub]
    acc = joint_accuracy(true + noise, names, true[:, idx], sub, "exact")
    assert acc.joints == tuple(sub) and set(acc.per_joint_mm) == set(sub)


def test_mirrored_and_backwards_bodies_count_as_swapped(asset):
    true, names = _walking_joints(asset)
    # left and right exchanged: the mirror image through the body's sagittal plane
    swap = [names.index(n.replace("_l", "_R").replace("_r", "_l").replace("_R", "_r")) for n in names]
    mirrored = true[:, swap]
    acc = joint_accuracy(mirrored, names, true, names, "exact")
    assert acc.swapped_frames == len(true) and acc.shoulders_swapped.all() and acc.hips_swapped.all()
    # the whole body turned 180 degrees about the vertical through the pelvis: facing backwards
    c = true[:, :1] * [1, 1, 0]
    backwards = (true - c) * [-1, -1, 1] + c
    assert joint_accuracy(backwards, names, true, names, "offset").swapped_frames == len(true)
    # turned by 60 degrees only, in the middle third of the frames: not a swap; a lost frame is skipped
    R = np.array([[0.5, -np.sqrt(0.75), 0], [np.sqrt(0.75), 0.5, 0], [0, 0, 1]])
    turned = true.copy()
    turned[7:14] = (true[7:14] - c[7:14]) @ R.T + c[7:14]
    turned[0] = np.nan
    acc = joint_accuracy(turned, names, true, names, "exact")
    assert acc.swapped_frames == 0 and np.isnan(acc.per_frame_mm[0]) and np.isfinite(acc.mean_mm)
    half = true.copy()
    half[5:10] = backwards[5:10]
    assert list(np.flatnonzero(joint_accuracy(half, names, true, names, "exact").swapped)) == [5, 6, 7, 8, 9]


def test_opposite_swing_phase_counts_as_mirrored_swing(asset):
    """Arms and legs swung in the opposite phase, each on its own side: not a swap, a limb swap only in some
    frames (the sides stay apart), a mirrored swing wherever the true swing is at least 10 cm."""
    true, names = _walking_joints(asset)
    ix = {n: i for i, n in enumerate(names)}
    B = body_frames(true, ix)
    est = true.copy()
    for chain, root in ((("elbow", "wrist"), "shoulder"), (("knee", "ankle"), "hip")):
        for j in chain:  # exchange the left and right forward offsets from the shoulders / hips
            off = {s: np.einsum("fki,fk->fi", B, true[:, ix[f"{j}_{s}"]] - true[:, ix[f"{root}_{s}"]]) for s in "lr"}
            for s, o in (("l", "r"), ("r", "l")):
                local = off[s].copy()
                local[:, 1] = off[o][:, 1]
                est[:, ix[f"{j}_{s}"]] = true[:, ix[f"{root}_{s}"]] + np.einsum("fki,fi->fk", B, local)
    fwd = lambda j, r: np.einsum("fk,fk->f", (true[:, ix[f"{j}_l"]] - true[:, ix[f"{r}_l"]]) - (true[:, ix[f"{j}_r"]] - true[:, ix[f"{r}_r"]]), B[:, :, 1])  # noqa: E731
    expected = (np.abs(fwd("wrist", "shoulder")) >= 0.1) | (np.abs(fwd("ankle", "hip")) >= 0.1)
    acc = joint_accuracy(est, names, true, names, "exact")
    assert expected.sum() >= 5 and list(np.flatnonzero(acc.swings_mirrored)) == list(np.flatnonzero(expected))
    assert acc.swapped_frames == 0 and acc.limb_swapped_frames < acc.swing_mirrored_frames  # the crossed assignment
    assert joint_accuracy(true, names, true, names, "offset").swing_mirrored_frames == 0   # sees only some of them


def _hull_of(seq, erase_legs_in: int | None = None):
    """The first frame's visual hull of ``seq`` from its true masks; with ``erase_legs_in`` that camera's
    mask loses everything below the middle of its person's box (legs that camera misses)."""
    from tracking.initialise import visual_hull
    from tracking.silhouette import Silhouette, outline

    cams = list(load_calibration(seq).values())
    sils = []
    for k, cam in enumerate(cams):
        mask = cv2.imread(str(sorted((seq / "masks" / cam.name).iterdir())[0]), cv2.IMREAD_GRAYSCALE)
        mask = np.where(mask > 127, 255, 0).astype(np.uint8)
        if k == erase_legs_in:
            ys = np.nonzero(mask)[0]
            mask[(ys.min() + ys.max()) // 2:] = 0
        contours, bbox, area = outline(mask)
        sils.append(Silhouette(mask, contours, bbox, area, 20.0))
    return visual_hull(cams, sils, np.array([0.0, 0.0, 1.0]))


def test_legs_one_camera_misses_do_not_shorten_the_start(tmp_path):
    """A camera whose silhouette lacks the legs (trousers of the floor's hue taken for shadow) lifted the
    first frame's foot estimate (the highest of the cameras') and the start's height with it; with the other
    camera seeing the feet on the floor they are put there (``initialise.visual_hull``)."""
    seq = synth_sequence(load_asset("default"), tmp_path / "seq", SynthConfig(cams=2, frames=1, res=(320, 240), seed=3,
                                                                                motion="walk"))
    gt = np.load(seq / "gt.npz")
    true = float(gt["vertices"][0][:, 2].max() - gt["vertices"][0][:, 2].min())
    whole, missing = _hull_of(seq), _hull_of(seq, erase_legs_in=0)
    assert abs(missing.height - true) < 0.03, (missing.height, true)
    assert abs(missing.top - whole.top) < 0.01  # the head top is the same
    assert missing.legs_missed and not whole.legs_missed  # the start then takes the shape of the hull's height
