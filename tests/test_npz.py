"""npz container: exact round trip, determinism, atomic no-clobber writes, and a table of corrupted inputs
that must each give a specific AssetError (never another exception)."""

import io
import json
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from formats import AssetError, OutputError, default_asset_path, load_asset
from formats.asset import asset_arrays
from formats.npz import read_npz, read_npz_arrays, write_npz


@pytest.fixture(scope="module")
def asset():
    return load_asset("default")


@pytest.fixture(scope="module")
def good_bytes():
    return default_asset_path().read_bytes()


def write_raw(path, arrays, metadata):
    """An npz written by plain numpy (may contain anything, as a hostile file could)."""
    payload = dict(arrays)
    if metadata is not None:
        payload["metadata"] = np.asarray(json.dumps(metadata) if isinstance(metadata, dict) else metadata)
    np.savez(path, **payload)


def test_round_trip_is_exact(asset, tmp_path):
    path = write_npz(asset, tmp_path / "a.npz")
    back = read_npz(path)
    for name, a in asset_arrays(asset).items():
        b = asset_arrays(back)[name]
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), name
    assert back.metadata["checksum"] == asset.metadata["checksum"]
    with np.load(path, allow_pickle=False) as z:  # plain numpy can read it without pickles
        assert z["mean_vertices"].shape == (asset.n_vertices, 3)
        assert json.loads(str(z["metadata"]))["format_version"] == "1.0"


def test_same_asset_gives_identical_bytes(asset, tmp_path):
    a = write_npz(asset, tmp_path / "a.npz").read_bytes()
    b = write_npz(asset, tmp_path / "b.npz").read_bytes()
    assert a == b


def test_refuses_to_overwrite_and_is_atomic(asset, tmp_path):
    path = tmp_path / "a.npz"
    write_npz(asset, path)
    before = path.read_bytes()
    with pytest.raises(OutputError, match="already exists"):
        write_npz(asset, path)
    assert path.read_bytes() == before
    write_npz(asset, path, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz"]  # no temporary files left


def test_unwritable_destinations(asset, tmp_path):
    with pytest.raises(OutputError, match="does not exist"):
        write_npz(asset, tmp_path / "missing" / "a.npz")
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="is a file, not a folder"):
        write_npz(asset, tmp_path / "file" / "a.npz")
    with pytest.raises(OutputError, match="is a directory"):
        write_npz(asset, tmp_path, overwrite=True)


def test_invalid_asset_is_never_written(asset, tmp_path):
    import dataclasses

    bad = dataclasses.replace(asset, skin_joint_weights=asset.skin_joint_weights * 0.8)
    with pytest.raises(AssetError, match="do not sum to 1"):
        write_npz(bad, tmp_path / "bad.npz")
    assert not list(tmp_path.iterdir())


def _mutations(arrays, meta):
    """(label, arrays, metadata, expected message fragment)."""
    J = arrays["joint_parents"].shape[0]
    k = arrays["mean_vertices"].shape[0]

    def with_(name, value, m=None):
        a = dict(arrays)
        a[name] = value
        return a, dict(meta) if m is None else m

    def drop(name):
        a = dict(arrays)
        del a[name]
        return a, dict(meta)

    parents_cycle = arrays["joint_parents"].copy()
    parents_cycle[1], parents_cycle[2] = 2, 1
    parents_range = arrays["joint_parents"].copy()
    parents_range[3] = J + 5
    faces_range = arrays["faces"].copy()
    faces_range[10, 1] = k
    skin_range = arrays["skin_joint_indices"].copy()
    skin_range[0, 0] = J
    reg_range = arrays["regressor_indices"].copy()
    reg_range[0] = k + 1
    nan_v = arrays["mean_vertices"].copy()
    nan_v[5, 2] = np.nan
    inf_c = arrays["components"].copy()
    inf_c[0, 0, 0] = np.inf
    dup_names = arrays["joint_names"].copy()
    dup_names[2] = dup_names[1]
    not_ortho = arrays["components"].copy()
    not_ortho[1] += 0.01 * not_ortho[0]
    moved = arrays["mean_vertices"].copy()
    moved[0, 0] += 1e-3
    neg_var = arrays["variances"].copy()
    neg_var[-1] = -1.0
    return [
        ("nan vertex", *with_("mean_vertices", nan_v), "non-finite"),
        ("inf component", *with_("components", inf_c), "non-finite"),
        ("float64 faces", *with_("faces", arrays["faces"].astype(np.float64)), "faces has dtype float64"),
        ("2-column faces", *with_("faces", arrays["faces"][:, :2]), "faces has shape"),
        ("components wrong k", *with_("components", arrays["components"][:, :-1]), "components has shape"),
        ("faces out of range", *with_("faces", faces_range), "faces index vertices outside"),
        ("parent cycle", *with_("joint_parents", parents_cycle), "before their parent"),
        ("parent out of range", *with_("joint_parents", parents_range), "out of range"),
        ("skin index out of range", *with_("skin_joint_indices", skin_range), "skin_joint_indices outside"),
        ("regressor index out of range", *with_("regressor_indices", reg_range), "regressor_indices outside"),
        ("weights sum 0.8", *with_("skin_joint_weights", arrays["skin_joint_weights"] * 0.8), "do not sum to 1"),
        ("regressor sum 2", *with_("regressor_weights", arrays["regressor_weights"] * 2), "joint_regressor rows"),
        ("duplicate joint names", *with_("joint_names", dup_names), "duplicate joint name"),
        ("components not orthonormal", *with_("components", not_ortho), "not orthonormal"),
        ("negative variance", *with_("variances", neg_var), "variances must be positive"),
        ("missing skin weights", *drop("skin_joint_weights"), "missing field(s): skin_joint_weights"),
        ("edited vertex, stale checksum", *with_("mean_vertices", moved), "checksum mismatch"),
        ("future major version", arrays, {**meta, "format_version": "2.0"}, "format version 2.0 is a newer major version than this statbody reads (1.1)"),
        ("not semver", arrays, {**meta, "asset_version": "one"}, "not a semantic version"),
        ("wrong units", arrays, {**meta, "units": "mm"}, "metadata.units is 'mm'"),
        ("wrong schema", arrays, {**meta, "schema": "smpl"}, "metadata.schema"),
        ("no checksum", arrays, {k_: v for k_, v in meta.items() if k_ != "checksum"}, "no checksum"),
    ]


def test_corruption_table(asset, tmp_path):
    arrays, meta = read_npz_arrays(default_asset_path())
    cases = _mutations(arrays, meta)
    for label, arr, m, expected in cases:
        path = tmp_path / f"{label.replace(' ', '_')}.npz"
        write_raw(path, arr, m)
        with pytest.raises(AssetError) as err:
            read_npz(path)
        assert expected in str(err.value), (label, str(err.value))
        assert str(path) in str(err.value)
    assert len(cases) >= 20


def test_container_level_corruptions(tmp_path, good_bytes):
    arrays, meta = read_npz_arrays(default_asset_path())
    cases = []
    p = tmp_path / "pickle.npz"
    write_raw(p, {**arrays, "joint_names": np.array(["a", 1, None], dtype=object)}, meta)
    cases.append((p, "pickled object array"))
    p = tmp_path / "meta_not_json.npz"
    write_raw(p, arrays, "{not json")
    cases.append((p, "not valid JSON"))
    p = tmp_path / "no_meta.npz"
    write_raw(p, arrays, None)
    cases.append((p, "missing 'metadata'"))
    p = tmp_path / "text.npz"
    p.write_text("hello")
    cases.append((p, "not a readable npz"))
    p = tmp_path / "empty.npz"
    p.write_bytes(b"")
    cases.append((p, "not a readable npz"))
    p = tmp_path / "extra_member.npz"
    buf = io.BytesIO(good_bytes)
    with zipfile.ZipFile(buf, "a") as zf:
        zf.writestr("evil.py", "print('hi')")
    p.write_bytes(buf.getvalue())
    cases.append((p, "unexpected member 'evil.py'"))
    cases.append((tmp_path / "nonexistent.npz", "file not found"))
    for path, expected in cases:
        with pytest.raises(AssetError, match=expected):
            read_npz(path)


GOOD = default_asset_path().read_bytes()


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.integers(min_value=0, max_value=10**9), flips=st.lists(st.integers(0, 10**9), min_size=1, max_size=4))
def test_truncated_or_bit_flipped_files_fail_cleanly(tmp_path, cut, flips):
    """Fuzz: random truncations and byte flips give an AssetError, or (a flip in unused bytes) the same asset."""
    data = bytearray(GOOD)
    for f in flips:
        data[f % len(data)] ^= 0x5A
    data = bytes(data[: cut % len(data)]) if cut % 3 == 0 else bytes(data)
    path = tmp_path / "fuzz.npz"
    path.write_bytes(data)
    try:
        read_npz(path)
    except AssetError:
        return
    # a flip inside zip padding can leave the content intact; then it must equal the original asset
    assert read_npz(path).metadata["checksum"] == read_npz(default_asset_path()).metadata["checksum"]
