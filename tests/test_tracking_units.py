"""Unit tests of the tracking building blocks: cameras, posable body, silhouettes, distance fields, contours."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from formats import load_asset
from formats.mesh import vertex_normals
from tracking.body import BodyModel, dof_set, skeleton_roles, standing_pose, stature
from tracking.cameras import (Camera, CameraStack, CalibrationError, estimate_up, load_easymocap, load_rig, look_at,
                              rig_dict, write_easymocap)
from tracking.contour import contour_generators, decimated_subset, edge_topology, on_outline
from tracking.distance import DistanceField, FieldStack, distance_field, signed_edt, signed_fmm
from tracking.silhouette import SilhouetteConfig, median_background, segment


@pytest.fixture(scope="module")
def asset():
    return load_asset("default")


def _camera(dist=(-0.15, 0.05, 0.001, -0.0008, 0.01)):
    R, T = look_at(np.array([3.5, -2.0, 1.6]), np.array([0.0, 0.0, 0.9]))
    K = np.array([[700.0, 0.0, 322.0], [0.0, 702.0, 241.0], [0.0, 0.0, 1.0]])
    return Camera("c", K, np.array(dist, float), R, T, 640, 480)


# ------------------------------------------------------------------ cameras
def test_projection_matches_opencv_and_jacobian_matches_finite_differences():
    cam = _camera()
    X = np.random.default_rng(0).uniform([-0.5, -0.5, 0.0], [0.5, 0.5, 1.8], (200, 3))
    uv, J, front = cam.project_jacobian(X)
    ref = cv2.projectPoints(X, cv2.Rodrigues(cam.R)[0], cam.T, cam.K, cam.dist)[0].reshape(-1, 2)
    assert front.all()
    assert np.abs(uv - ref).max() < 1e-9
    eps = 1e-6
    num = np.stack([(cam.project(X + eps * e)[0] - cam.project(X - eps * e)[0]) / (2 * eps) for e in np.eye(3)], axis=-1)
    assert np.abs(num - J).max() < 1e-4 * np.abs(J).max()
    # several cameras in one call give the same numbers
    other = _camera((0.0,) * 5)
    stack = CameraStack([cam, other])
    which = np.arange(200) % 2
    uv2, J2, _ = stack.project_rows(X, which)
    assert np.allclose(uv2[which == 0], uv[which == 0]) and np.allclose(J2[which == 0], J[which == 0])
    assert np.allclose(uv2[which == 1], other.project(X[which == 1])[0])
    every, front_all = stack.project_all(X, np.array([1, 0]))  # every point in each camera
    assert np.allclose(every[0], other.project(X)[0]) and np.allclose(every[1], uv) and front_all.all()
    # rays through the projections point back at the points
    d = X - cam.centre
    assert np.allclose(cam.pixel_rays(uv), d / np.linalg.norm(d, axis=1, keepdims=True), atol=1e-7)


def test_easymocap_round_trip_and_rig_files(tmp_path):
    cams = [_camera(), _camera((0.0,) * 5)]
    cams[1] = Camera("side", cams[1].K, cams[1].dist, cams[1].R, cams[1].T, 640, 480)
    cams[0] = Camera("front", cams[0].K, cams[0].dist, cams[0].R, cams[0].T, 640, 480)
    write_easymocap(cams, tmp_path)
    back = load_easymocap(tmp_path / "intri.yml", tmp_path / "extri.yml")
    assert list(back) == ["front", "side"]
    for c in cams:
        b = back[c.name]
        assert np.allclose(b.K, c.K) and np.allclose(b.dist, c.dist) and np.allclose(b.R, c.R, atol=1e-12)
        assert np.allclose(b.T, c.T) and (b.width, b.height) == (640, 480)
    with pytest.raises(Exception):
        write_easymocap(cams, tmp_path)  # never overwrites silently
    (tmp_path / "rig.json").write_text(json.dumps(rig_dict(cams)))
    rig = load_rig(tmp_path / "rig.json")
    assert np.allclose(rig["front"].project(np.zeros((1, 3)))[0], cams[0].project(np.zeros((1, 3)))[0])
    c = cams[0]
    toml = (f'units = "mm"\n[[cameras]]\nname = "a"\nfx = {c.K[0, 0]}\nfy = {c.K[1, 1]}\ncx = {c.K[0, 2]}\ncy = {c.K[1, 2]}\n'
            f'rvec = {cv2.Rodrigues(c.R)[0].ravel().tolist()}\ncentre = {(c.centre * 1000).tolist()}\n')
    (tmp_path / "rig.toml").write_text(toml)
    a = load_rig(tmp_path / "rig.toml")["a"]
    assert np.allclose(a.T, c.T, atol=1e-9) and np.allclose(a.R, c.R, atol=1e-12)
    assert np.allclose(estimate_up(cams), [0.0, 0.0, 1.0])


def _yml(path, body):
    path.write_text("%YAML:1.0\n---\n" + body)


def _mat(name, rows, cols, data):
    return f"{name}: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: d\n   data: [ {', '.join(data)} ]\n"


GOOD_K = ["700.", "0.", "320.", "0.", "700.", "240.", "0.", "0.", "1."]


@pytest.mark.parametrize("names_i, K, names_e, message", [
    (["cam0"], [".Nan"] + GOOD_K[1:], ["cam0"], "non-finite"),
    (["cam0"], ["abc"] + GOOD_K[1:], ["cam0"], "plain numbers|non-finite|readable"),
    (["cam0"], ["0."] * 8 + ["1."], ["cam0"], "singular"),
    (["cam0", "cam1"], GOOD_K, ["cam0"], "list different cameras; only in intri: cam1"),
])
def test_bad_calibrations_are_named(tmp_path, names_i, K, names_e, message):
    intri = "names:\n" + "".join(f"   - {n}\n" for n in names_i)
    for n in names_i:
        intri += _mat(f"K_{n}", 3, 3, K) + _mat(f"dist_{n}", 1, 5, ["0."] * 5)
    extri = "names:\n" + "".join(f"   - {n}\n" for n in names_e)
    for n in names_e:
        extri += _mat(f"Rot_{n}", 3, 3, ["1.", "0.", "0.", "0.", "1.", "0.", "0.", "0.", "1."]) + _mat(f"T_{n}", 3, 1, ["0.", "0.", "4."])
    _yml(tmp_path / "intri.yml", intri)
    _yml(tmp_path / "extri.yml", extri)
    with pytest.raises(CalibrationError, match=message):
        load_easymocap(tmp_path / "intri.yml", tmp_path / "extri.yml")


def test_missing_calibration_file_is_named(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        load_easymocap(tmp_path / "intri.yml", tmp_path / "extri.yml")


# ------------------------------------------------------------------ body
def test_body_model_matches_asset_and_jacobian_is_exact(asset):
    roles = skeleton_roles(asset)
    assert len(roles.arms) == 2 and len(roles.legs) == 2
    assert dof_set(asset, "paper").size == 22  # shoulder 3 + elbow 2 + wrist 2, hip 3 + knee 1, per side
    assert dof_set(asset, "full").size > 22
    rng = np.random.default_rng(1)
    for preset in ("paper", "full"):
        m = BodyModel(asset, preset)
        x = np.zeros(m.n_params)
        t, w, ang, b = m.layout.split(x)
        t[:] = [0.3, -0.2, 0.1]
        w[:] = [0.2, -0.3, 1.0]
        ang[:] = np.clip(rng.normal(0, 0.4, m.n_dof), m.dofs.lower, m.dofs.upper)
        b[:] = rng.normal(0, 1, m.n_shape)
        body = m.evaluate(x)
        v, j = asset.evaluate(b, m.asset_pose(w, ang), t)
        assert np.abs(v - body.vertices).max() < 1e-6 and np.abs(j - m.joints(body)).max() < 1e-6
        vids = np.sort(rng.choice(asset.n_vertices, 150, replace=False))
        f = rng.normal(size=(150, 3))
        sub = m.evaluate(x, vids)
        assert np.allclose(sub.vertices, body.vertices[vids])
        Jm = m.jacobian(sub, f)
        eps = 1e-6
        for k in range(m.n_params):
            xp, xm = x.copy(), x.copy()
            xp[k] += eps
            xm[k] -= eps
            num = ((m.evaluate(xp, vids).vertices - m.evaluate(xm, vids).vertices) * f).sum(axis=1) / (2 * eps)
            assert np.abs(num - Jm[:, k]).max() < 1e-5, (preset, k)


def test_standing_pose_lowers_the_arms(asset):
    pose = standing_pose(asset, None, arm_deg=20.0)
    _, j = asset.evaluate(None, pose)
    for chain in skeleton_roles(asset).arms:
        d = j[chain[1]] - j[chain[0]]
        assert abs(np.degrees(np.arccos(-d[2] / np.linalg.norm(d))) - 20.0) < 2.0
    assert 1.4 < stature(asset) < 2.1


# ------------------------------------------------------------------ silhouettes and distance fields
def test_signed_distance_fields_are_accurate_and_sampled_with_gradients():
    H, W = 200, 220
    yy, xx = np.mgrid[:H, :W]
    cx, cy, R = 110.3, 95.7, 50.2
    mask = ((xx - cx) ** 2 + (yy - cy) ** 2 <= R * R).astype(np.uint8) * 255
    true = np.hypot(xx - cx, yy - cy) - R
    band = np.abs(true) < 10
    for values in (signed_edt(mask), signed_edt(mask, exact=False), signed_fmm(mask)):
        assert np.abs(values - true)[band].mean() < 0.3
    near = np.abs(true) < 5  # the chamfer approximation departs from the exact EDT by < 0.1 px near the contour
    assert np.abs(signed_edt(mask, exact=False) - signed_edt(mask))[near].max() < 0.1
    f = distance_field(mask, (40, 30, 180, 160), "edt", margin=8)
    uv = np.stack([cx + (R + 3) * np.cos(np.linspace(0, 6, 40)), cy + (R + 3) * np.sin(np.linspace(0, 6, 40))], axis=1)
    d, g = f.sample(uv)
    assert np.abs(d - 3).mean() < 0.4
    radial = (uv - [cx, cy]) / np.linalg.norm(uv - [cx, cy], axis=1, keepdims=True)
    assert np.mean((g * radial).sum(axis=1)) > 0.95
    far = np.array([[0.0, 95.7]])  # outside the crop: clamped plus the Euclidean offset
    assert abs(f.sample(far)[0][0] - (cx - R)) < 1.5
    stack = FieldStack([None, f])
    d2, g2 = stack.sample(uv, np.ones(len(uv), int))
    assert np.allclose(d2, d) and np.allclose(g2, g)
    assert isinstance(f, DistanceField)


def test_silhouette_of_a_rendered_person_and_an_empty_scene():
    rng = np.random.default_rng(0)
    bg = np.clip(rng.normal(120, 25, (240, 320, 3)), 0, 255).astype(np.uint8)
    bg = cv2.GaussianBlur(bg, (0, 0), 2)
    truth = np.zeros((240, 320), np.uint8)
    cv2.ellipse(truth, (160, 120), (30, 90), 0, 0, 360, 255, -1)
    cv2.ellipse(truth, (200, 100), (45, 8), 20, 0, 360, 255, -1)  # an arm
    img = bg.copy()
    img[truth > 0] = (40, 60, 200)
    img = np.clip(cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.6) + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)
    noisy_bg = np.clip(bg + rng.normal(0, 2, bg.shape), 0, 255).astype(np.uint8)
    sil = segment(img, noisy_bg, SilhouetteConfig())
    m, t = sil.mask > 0, truth > 0
    assert (m & t).sum() / (m | t).sum() > 0.97
    assert not sil.touches_border()
    # looking in a box around the person gives the same silhouette; a box that cuts the person falls
    # back to the whole image
    x0, y0, x1, y1 = sil.bbox
    for roi in ((x0 - 20, y0 - 20, x1 + 20, y1 + 20), (x0 + 10, y0 + 10, x1 - 10, y1 - 10)):
        boxed = segment(img, noisy_bg, SilhouetteConfig(), roi=roi)
        assert np.array_equal(boxed.mask, sil.mask) and boxed.bbox == sil.bbox and boxed.area == sil.area
        assert [c.tolist() for c in boxed.contours] == [c.tolist() for c in sil.contours]
    assert segment(noisy_bg, bg).empty
    est = median_background([img, noisy_bg, noisy_bg])
    assert np.abs(est.astype(int) - bg.astype(int)).mean() < 4


# ------------------------------------------------------------------ contours
def test_proxy_mesh_does_not_depend_on_earlier_pymeshlab_calls(asset):
    """pymeshlab reuses left-out filter parameters from an earlier call in the process (the template's
    decimation sets planarquadric); the tracker's proxy must be the same whatever ran before it."""
    import pymeshlab

    v = asset.mean_vertices.astype(np.float64)
    ids0, faces0 = decimated_subset(v, asset.faces, 2000)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(v, asset.faces.astype(np.int64)))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=3000, planarquadric=True, optimalplacement=True, qualitythr=0.5)
    ids1, faces1 = decimated_subset(v, asset.faces, 2000)
    assert np.array_equal(ids0, ids1) and np.array_equal(faces0, faces1)


def test_contour_generators_lie_on_the_rim(asset):
    v = asset.mean_vertices.astype(np.float64)
    ids, faces = decimated_subset(v, asset.faces, 2000)
    assert 900 < ids.size < 1200 and faces.shape[0] <= 2100
    topo = edge_topology(faces, ids.size)
    assert topo.edges.shape[0] == 3 * faces.shape[0] // 2 and not topo.boundary.any()  # closed surface
    vp = v[ids]
    centre = np.array([0.0, -4.0, 0.9])
    gen = contour_generators(vp, topo, centre)
    vn = vertex_normals(vp, faces)[gen]
    view = vp[gen] - centre
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    cosines = np.abs((vn * view).sum(axis=1))
    assert np.median(cosines) < 0.3  # normals nearly perpendicular to the view rays
    # outline test: the probes of the outline points of a front view are uncovered, probes pointing
    # into the body are covered; several cameras in one call give the same answers as one at a time
    cams = [Camera("f", np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]]), np.zeros(5), *look_at(c, np.array([0.0, 0, 0.9])), 640, 480)
            for c in (centre, np.array([4.0, 0.0, 0.9]))]
    stack = CameraStack(cams)
    uv_all, _ = stack.project_all(vp, np.arange(2))
    rows_c, rows_v = np.repeat([0, 1], gen.size), np.tile(gen, 2)
    uv = uv_all[rows_c, rows_v]
    mid = uv_all.mean(axis=1)[rows_c]
    out = (uv - mid) / np.linalg.norm(uv - mid, axis=1, keepdims=True)  # roughly outward from the body's centre
    both = on_outline(uv_all, faces, rows_c, uv, out)
    for c in range(2):
        sel = rows_c == c
        assert np.array_equal(both[sel], on_outline(uv_all[c:c + 1], faces, np.zeros(sel.sum(), int), uv[sel], out[sel]))
    assert both.mean() > 0.3 and not on_outline(uv_all, faces, rows_c, uv, -out).mean() > 0.3
