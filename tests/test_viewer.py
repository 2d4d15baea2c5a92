"""The self-contained HTML viewer (``statbody view``), checked in a real headless Chromium via Playwright.

The browser is the system Chromium (Debian package ``chromium``; ``STATBODY_CHROMIUM`` overrides the
path); no browser is ever downloaded. Software WebGL in headless Chromium without a GPU needs
``--use-angle=swiftshader --enable-unsafe-swiftshader`` (SwiftShader through ANGLE). The browser tests
skip when Chromium is missing, except in CI (``CI`` or ``STATBODY_REQUIRE_SHARED=1`` set), where they fail.
"""

from __future__ import annotations

import base64
import io
import json
import os
import re
import shutil

import numpy as np
import pytest

import formats
from statbody.viewer import PRESET_DIRECTIONS, pose_presets, viewer_html, write_viewer

CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
]


@pytest.fixture(scope="module")
def asset():
    return formats.load_asset("default")


@pytest.fixture(scope="module")
def page_path(tmp_path_factory, asset):
    return write_viewer(asset, tmp_path_factory.mktemp("viewer") / "viewer.html")


def _embedded_data(text: str) -> dict:
    m = re.search(r'<script type="application/json" id="statbody-data">(.*?)</script>', text, re.S)
    return json.loads(m.group(1))


def _decode(s: str, dtype) -> np.ndarray:
    return np.frombuffer(base64.b64decode(s), dtype=np.dtype(dtype).newbyteorder("<"))


# ------------------------------------------------------------------ without a browser
def test_page_is_self_contained_and_small(page_path, asset):
    text = page_path.read_text(encoding="utf-8")
    assert page_path.stat().st_size < 2_000_000
    external = re.search(r'<script[^>]+src=|<link[^>]+href=|https?://', text)
    assert external is None  # nothing is fetched from anywhere
    assert text.count("<script") == 2  # the data block and our own script
    data = _embedded_data(text)
    np.testing.assert_array_equal(_decode(data["mean"], np.float32).reshape(-1, 3), asset.mean_vertices)
    np.testing.assert_array_equal(_decode(data["faces"], np.uint32).reshape(-1, 3), asset.faces)
    basis = _decode(data["basis"], np.float32).reshape(asset.n_components, -1, 3)
    np.testing.assert_allclose(basis, asset.shape_basis.reshape(basis.shape), rtol=1e-6, atol=1e-9)  # 1 sigma
    assert data["joint_names"] == [str(n) for n in asset.joint_names]
    assert set(data["presets"]) == {"scan posture", *PRESET_DIRECTIONS}


def test_untrusted_names_cannot_break_out_of_the_page(asset):
    import dataclasses

    meta = dict(asset.metadata, name="</script><script>alert(1)</script>", description="<b>x</b>")
    text = viewer_html(dataclasses.replace(asset, metadata=meta))
    injected = "<script>alert(1)" in text or "</script><script>" in text
    assert not injected  # (a bool: pytest would otherwise diff the whole page)
    assert _embedded_data(text)["name"] == meta["name"]


def test_pose_presets_point_the_bones_where_asked(asset):
    presets = pose_presets(asset)
    names = [str(n) for n in asset.joint_names]
    child = {"shoulder_l": "elbow_l", "shoulder_r": "elbow_r", "elbow_l": "wrist_l", "elbow_r": "wrist_r",
             "hip_l": "knee_l", "hip_r": "knee_r", "knee_l": "ankle_l", "knee_r": "ankle_r", "spine": "chest"}
    for name, directions in PRESET_DIRECTIONS.items():
        _, joints = asset.evaluate(pose=presets[name])
        for joint, target in directions.items():
            bone = joints[names.index(child[joint])] - joints[names.index(joint)]
            t = np.asarray(target, float)
            angle = np.degrees(np.arccos(np.clip(bone @ t / np.linalg.norm(bone) / np.linalg.norm(t), -1, 1)))
            assert angle < 1.0, (name, joint, angle)


def test_cli_view_writes_and_refuses_to_overwrite(tmp_path):
    from statbody.cli import main

    out = tmp_path / "v.html"
    assert main(["view", "default", "-o", str(out)]) == 0
    size = out.stat().st_size
    assert main(["view", "default", "-o", str(out)]) == 2
    assert out.stat().st_size == size


# ------------------------------------------------------------------ in Chromium
def _chromium() -> str:
    path = os.environ.get("STATBODY_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
    if not os.path.exists(path):
        msg = f"Chromium not found at {path} (apt-get install chromium)"
        if os.environ.get("CI") or os.environ.get("STATBODY_REQUIRE_SHARED") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    return path


@pytest.fixture(scope="module")
def browser_page(page_path, tmp_path_factory):
    sync_api = pytest.importorskip("playwright.sync_api")
    executable = _chromium()
    profile = tmp_path_factory.mktemp("chromium-profile")
    with sync_api.sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(profile), executable_path=executable, args=CHROMIUM_ARGS, headless=True,
            viewport={"width": 1100, "height": 760}, offline=True)
        page = context.new_page()
        problems = []
        page.on("console", lambda m: problems.append(f"console.{m.type}: {m.text}") if m.type == "error" else None)
        page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
        page.on("request", lambda r: problems.append(f"network request {r.url}") if not r.url.startswith(("file:", "data:")) else None)
        page.goto(page_path.as_uri())
        page.wait_for_function("window.statbody && window.statbody.ready && window.statbody.frames() > 0", timeout=30_000)
        yield page, problems
        context.close()


def _canvas_pixels(page) -> np.ndarray:
    from PIL import Image

    png = page.locator("#view").screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


def _wait_frame(page, before: int) -> None:
    page.wait_for_function(f"window.statbody.frames() > {before}", timeout=10_000)


def test_viewer_renders_and_a_slider_changes_body_and_stature(browser_page, asset, tmp_path):
    page, problems = browser_page
    page.evaluate("window.statbody.setShape([]); window.statbody.setPreset('scan posture')")
    page.wait_for_timeout(200)
    before = _canvas_pixels(page)
    background = np.array([28, 31, 36])  # the clear colour (0.11, 0.12, 0.14)
    body_pixels = (np.abs(before - background).sum(axis=2) > 40).mean()
    assert body_pixels > 0.02, "nothing was drawn on the canvas"
    stature_before = page.text_content("#stature")
    assert stature_before == f"{1000 * np.ptp(asset.mean_vertices[:, 2]):.0f} mm"

    frames = page.evaluate("window.statbody.frames()")
    page.fill("#pc0", "2.5")  # moves the slider and fires its input event
    _wait_frame(page, frames)
    after = _canvas_pixels(page)
    changed = (np.abs(after - before).sum(axis=2) > 30).mean()
    assert changed > 0.005, f"only {changed:.2%} of the canvas changed"
    expected = 1000 * np.ptp(asset.shaped_vertices(np.array([2.5]))[:, 2])
    assert page.text_content("#stature") == f"{expected:.0f} mm" != stature_before
    assert page.text_content("#pc0-value") == "2.50"
    page.screenshot(path=str(tmp_path / "viewer.png"))
    assert not problems, problems


def test_viewer_skinning_matches_the_python_model(browser_page, asset):
    page, problems = browser_page
    rng = np.random.default_rng(0)
    b = np.clip(rng.standard_normal(asset.n_components), -3, 3)
    for preset, pose in pose_presets(asset).items():
        page.evaluate(f"window.statbody.setShape({json.dumps(b.tolist())}); window.statbody.setPreset({json.dumps(preset)})")
        js = np.array(page.evaluate("window.statbody.posedVertices()")).reshape(-1, 3)
        js_joints = np.array(page.evaluate("window.statbody.posedJoints()")).reshape(-1, 3)
        v, j = asset.evaluate(shape=b, pose=pose)
        assert np.abs(js - v).max() < 1e-5, preset  # metres; float32 storage of the data
        assert np.abs(js_joints - j).max() < 1e-5, preset
    assert not problems, problems


def test_viewer_measurements_are_the_python_definitions(browser_page, asset):
    """One definition (formats.measure): the page's numbers equal the Python ones for several shapes, and
    the sections themselves check out against trimesh's plane section (an independent implementation)."""
    import trimesh

    from formats import measure
    from formats.sections import MeshSections

    page, problems = browser_page
    sections = MeshSections(asset.faces)
    names = [str(n) for n in asset.landmark_names]
    rng = np.random.default_rng(3)
    for b in (np.zeros(asset.n_components), np.array([-1.5, 1.0, 0.8]), np.clip(rng.standard_normal(asset.n_components), -2.5, 2.5)):
        page.evaluate(f"window.statbody.setShape({json.dumps(b.tolist())})")
        js = page.evaluate("window.statbody.measurements()")
        v = asset.shaped_vertices(b)
        py = measure.measurements(v, dict(zip(names, asset.landmarks_of(v))), sections)
        assert set(js) == set(py) == set(measure.DEFINITIONS)
        for name, value in py.items():
            assert np.isfinite(value), name
            assert js[name] == pytest.approx(value, abs=2e-5 if name != "volume" else 1e-3), (name, js[name], value)
    # the waist section against trimesh (the heading of the mean body is ~0, so x, y are nearly the asset's)
    v = asset.shaped_vertices(np.array([-1.5, 1.0, 0.8]))
    lm = dict(zip(names, asset.landmarks_of(v)))
    rot, shift = measure.heading_transform(lm)
    w = v @ rot.T + shift
    z = (lm["omphalion"] @ rot.T + shift)[2]
    loops = trimesh.Trimesh(w, asset.faces, process=False).section(plane_origin=[0, 0, z], plane_normal=[0, 0, 1]).discrete
    torso = max(loops, key=lambda p: -np.linalg.norm(p[:, :2].mean(axis=0)))  # the loop around x = y = 0
    from scipy.spatial import ConvexHull

    assert measure.measurements(v, lm, sections)["waist_girth"] == pytest.approx(ConvexHull(torso[:, :2]).area, abs=1e-3)
    for key, (lo, hi) in {"chest_girth": (0.6, 1.6), "waist_girth": (0.5, 1.5), "hip_girth": (0.7, 1.6),
                          "arm_length": (0.4, 0.75), "neck_girth": (0.25, 0.5), "thigh_girth": (0.35, 0.8),
                          "upper_arm_girth": (0.18, 0.45), "crotch_height": (0.6, 0.95)}.items():
        assert lo < py[key] < hi, (key, py[key])
    assert not problems, problems
