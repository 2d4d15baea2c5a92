"""Scan loading, cleaning and frame detection on a real dev scan and realistic corruptions of it."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from conftest import shared_path
from formats.atomic import OutputError
from shapemodel import geometry
from shapemodel.io import ScanError, ScanFrame, clean_mesh, detect_frame, load_mesh, write_ply
from shapemodel.landmarks import DEFAULT_SCHEME, load_scan_landmarks


@pytest.fixture(scope="module")
def dev000():
    path = shared_path("bodyscans", "dev", "scans", "dev000.ply")
    v, f = load_mesh(path)
    lm, _ = load_scan_landmarks(path, DEFAULT_SCHEME)
    return path, v, f, lm


@pytest.fixture(scope="module")
def dev000_clean(dev000):
    _, v, f, lm = dev000
    cv, cf, report = clean_mesh(v, f)
    return cv, cf, lm, report


def test_load_formats_round_trip(dev000, tmp_path):
    _, v, f, _ = dev000
    head = f[(v[f][:, :, 2] > 1400).all(axis=1)]  # the head and neck of the scan (~15k faces, with its holes)
    used = np.unique(head)
    mesh = trimesh.Trimesh(v[used], np.searchsorted(used, head), process=False)
    for name, kind in [("a.ply", "ply"), ("b.stl", "stl"), ("c.stl", "stl_ascii"), ("d.obj", "obj")]:
        data = mesh.export(file_type=kind)
        (tmp_path / name).write_bytes(data.encode() if isinstance(data, str) else data)
    (tmp_path / "e.ply").write_bytes(trimesh.exchange.ply.export_ply(mesh, encoding="ascii"))
    ref_area = geometry.face_areas(mesh.vertices, mesh.faces).sum()
    for name in ("a.ply", "b.stl", "c.stl", "d.obj", "e.ply"):
        lv, lf = load_mesh(tmp_path / name)
        cv, cf, report = clean_mesh(lv, lf, source=name)
        assert abs(geometry.face_areas(cv, cf).sum() - ref_area) / ref_area < 1e-3, name
        # STL stores three corners per triangle; cleaning merges them back into shared vertices
        assert len(cv) == len(mesh.vertices), name
        if name.endswith(".stl"):
            assert report.merged_vertices == 3 * len(mesh.faces) - len(mesh.vertices)


def test_clean_removes_floaters_duplicates_degenerates_and_fixes_orientation(dev000, dev000_clean):
    _, v, f, _ = dev000
    base_v, base_f, _, base = dev000_clean
    assert base.dropped_components == 3 and base.vertices < len(v)  # the dev scan's three floating blobs
    rng = np.random.default_rng(1)
    # corruptions a scanner export really has: a repeated vertex block, zero-area and repeated faces,
    # and a patch of faces wound the other way
    dup = np.arange(0, 500)
    v2 = np.vstack([base_v, base_v[dup]])
    f2 = base_f.copy()
    swap = rng.choice(len(f2), 300, replace=False)
    f2[swap] = np.where(np.isin(f2[swap], dup), f2[swap] - dup[0] + len(base_v), f2[swap])
    degenerate = np.column_stack([f2[:50, 0], f2[:50, 0], f2[:50, 1]])
    flipped_patch = f2[1000:1200][:, ::-1]
    f2 = np.vstack([f2[:1000], flipped_patch, f2[1200:], degenerate, f2[5000:5020]])
    cv, cf, rep = clean_mesh(v2, f2)
    assert rep.merged_vertices >= 1  # the copied vertices that faces refer to are merged back
    assert rep.degenerate_faces == 50 and rep.duplicate_faces == 20
    assert rep.reoriented_faces > 0
    assert geometry.manifold_report(cf).inconsistent_edges == 0
    assert len(cf) == len(base_f) and len(cv) == len(base_v)
    assert geometry.signed_volume(cv, cf) > 0


def test_whole_scan_inside_out_is_turned_outward(dev000_clean):
    v, f, _, _ = dev000_clean
    cv, cf, rep = clean_mesh(v, f[:, ::-1])
    assert rep.reoriented_faces == len(cf) and geometry.signed_volume(cv, cf) > 0


@pytest.mark.parametrize("units,scale", [("mm", 1.0), ("cm", 0.1), ("m", 0.001)])
@pytest.mark.parametrize("up", ["z", "y", "-y", "x"])
def test_frame_detection_and_round_trip(dev000_clean, units, scale, up):
    cv, _, lm, _ = dev000_clean
    to_scan = ScanFrame("m", up).rotation.T  # canonical axes -> this scanner's axes
    sv, slm = (cv @ to_scan.T) * scale, (lm @ to_scan.T) * scale
    frame = detect_frame(sv, slm, DEFAULT_SCHEME)
    assert (frame.units, frame.up) == (units, up)
    assert frame.detected["stature_m"] == pytest.approx(1.629, abs=0.01)
    np.testing.assert_allclose(frame.to_canonical(sv), cv / 1000.0, atol=1e-9)
    np.testing.assert_allclose(frame.from_canonical(frame.to_canonical(sv)), sv, atol=1e-9)


def test_implausible_sizes_and_wrong_overrides_are_refused(dev000):
    _, v, f, lm = dev000
    with pytest.raises(ScanError, match="plausible stature"):
        detect_frame(v * 10.0, lm * 10.0, DEFAULT_SCHEME, source="giant.ply")  # a 16 m tall 'body'
    with pytest.raises(ScanError, match="check --units"):
        detect_frame(v, lm, DEFAULT_SCHEME, units="m")
    with pytest.raises(ScanError, match="not above the heels"):
        detect_frame(v, lm, DEFAULT_SCHEME, up="-z")
    a = np.radians(35)  # a body tilted 35 deg: no axis is clearly up
    tilt = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    with pytest.raises(ScanError, match="not standing along an axis"):
        detect_frame(v @ tilt.T, lm @ tilt.T, DEFAULT_SCHEME)


def test_unusable_files_name_the_problem(tmp_path):
    pc = tmp_path / "cloud.ply"
    pc.write_bytes(trimesh.PointCloud(np.random.default_rng(0).random((50, 3))).export(file_type="ply"))
    with pytest.raises(ScanError, match="cloud.ply.*point cloud"):
        load_mesh(pc)
    empty = tmp_path / "empty.ply"
    empty.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
                     "element face 0\nproperty list uchar int vertex_indices\nend_header\n")
    with pytest.raises(ScanError, match="empty.ply"):
        load_mesh(empty)
    lines = tmp_path / "lines.obj"
    lines.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nl 1 2\nl 2 3\n")
    with pytest.raises(ScanError, match="lines.obj"):
        load_mesh(lines)
    truncated = tmp_path / "cut.ply"
    truncated.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\nend_header\n\x00")
    with pytest.raises(ScanError, match="cut.ply: cannot read"):
        load_mesh(truncated)
    with pytest.raises(ScanError, match="does not exist"):
        load_mesh(tmp_path / "missing.ply")
    (tmp_path / "scan.xyz").write_text("0 0 0\n")
    with pytest.raises(ScanError, match="unsupported mesh type"):
        load_mesh(tmp_path / "scan.xyz")
    nan = tmp_path / "nan.obj"
    nan.write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    with pytest.raises(ScanError, match="no valid triangles"):
        clean_mesh(*load_mesh(nan), source="nan.obj")


def test_write_ply_is_atomic_and_never_clobbers(tmp_path):
    box = trimesh.creation.box()
    path = write_ply(tmp_path / "box.ply", box.vertices, box.faces)
    v, f = load_mesh(path)
    np.testing.assert_allclose(v, box.vertices, atol=1e-6)
    np.testing.assert_array_equal(f, box.faces)
    with pytest.raises(OutputError, match="already exists"):
        write_ply(path, box.vertices * 2, box.faces)
    np.testing.assert_allclose(load_mesh(path)[0], box.vertices, atol=1e-6)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["box.ply"]
