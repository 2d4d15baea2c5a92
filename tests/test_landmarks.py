"""Landmark files (.pp / .csv / .json), schemes and the errors a user sees for bad ones."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import shared_path
from shapemodel.landmarks import (
    DEFAULT_SCHEME, LandmarkError, find_landmark_file, landmark_array, load_scan_landmarks, load_scheme, read_csv,
    read_json, read_landmarks, read_pp, write_landmarks_json,
)


@pytest.fixture(scope="module")
def dev_landmarks():
    root = shared_path("bodyscans", "dev")
    return root, read_pp(root / "landmarks" / "dev003.pp")


def test_dev_files_agree_across_formats_and_scheme_is_the_default(dev_landmarks, tmp_path):
    root, pp = dev_landmarks
    csv = read_csv(root / "landmarks" / "dev003.csv")
    assert list(pp) == list(DEFAULT_SCHEME.names) == list(csv)
    np.testing.assert_allclose(np.array(list(pp.values())), np.array(list(csv.values())), atol=1e-5)
    out = write_landmarks_json(tmp_path / "dev003.json", list(pp), np.array(list(pp.values())))
    back = read_json(out)
    np.testing.assert_allclose(landmark_array(back, DEFAULT_SCHEME, out), landmark_array(pp, DEFAULT_SCHEME, "pp"))


def test_landmark_file_is_found_beside_the_scan_or_in_landmarks_folders(tmp_path, dev_landmarks):
    root, _ = dev_landmarks
    assert find_landmark_file(root / "scans" / "dev003.ply") == root / "landmarks" / "dev003.pp"  # ../landmarks
    scan = tmp_path / "a.obj"
    (tmp_path / "landmarks").mkdir()
    (tmp_path / "landmarks" / "a.csv").write_text("name,x,y,z\n")
    assert find_landmark_file(scan) == tmp_path / "landmarks" / "a.csv"
    (tmp_path / "a.json").write_text("{}")
    assert find_landmark_file(scan) == tmp_path / "a.json"  # beside the scan wins
    with pytest.raises(LandmarkError, match=r"no landmark file for scan .*b\.ply.*b\{\.pp,\.csv,\.json\}"):
        find_landmark_file(tmp_path / "b.ply")


def _csv(tmp_path, rows, name="s.csv"):
    p = tmp_path / name
    p.write_text("name,x,y,z\n" + "".join(f"{r}\n" for r in rows))
    return p


def test_bad_files_name_file_and_landmark(tmp_path, dev_landmarks):
    _, pp = dev_landmarks
    rows = [f"{n},{x},{y},{z}" for n, (x, y, z) in pp.items()]
    with pytest.raises(LandmarkError, match=r"s\.csv: landmark 'vertex' appears more than once \(line 27\)"):
        read_csv(_csv(tmp_path, rows + ["vertex,1,2,3"]))
    missing = _csv(tmp_path, [r for r in rows if not r.startswith(("heel_l", "pronasale"))])
    with pytest.raises(LandmarkError, match=r"s\.csv: missing landmark\(s\) pronasale, heel_l"):
        landmark_array(read_csv(missing), DEFAULT_SCHEME, missing)
    nan = _csv(tmp_path, [r if not r.startswith("omphalion") else "omphalion,nan,1,2" for r in rows])
    with pytest.raises(LandmarkError, match=r"omphalion have non-finite coordinates"):
        landmark_array(read_csv(nan), DEFAULT_SCHEME, nan)
    with pytest.raises(LandmarkError, match=r"line 3: expected name,x,y,z, got 3 fields"):
        read_csv(_csv(tmp_path, rows[:1] + ["cervicale,1,2"]))
    with pytest.raises(LandmarkError, match=r"'acromion_l' \(line 2\): coordinates .* are not numbers"):
        read_csv(_csv(tmp_path, ["acromion_l,1,two,3"]))
    renamed = _csv(tmp_path, [r.replace("_l,", "_left,") for r in rows])
    with pytest.raises(LandmarkError, match="unknown names .*pass a --landmark-scheme"):
        landmark_array(read_csv(renamed), DEFAULT_SCHEME, renamed)

    dup_json = tmp_path / "d.json"
    dup_json.write_text('{"vertex": [1, 2, 3], "vertex": [1, 2, 4]}')
    with pytest.raises(LandmarkError, match=r"d\.json: landmark 'vertex' appears more than once"):
        read_json(dup_json)
    (tmp_path / "e.json").write_text('[1, 2]')
    with pytest.raises(LandmarkError, match="expected a JSON object"):
        read_json(tmp_path / "e.json")
    (tmp_path / "f.json").write_text('{"vertex": [1, 2]}')
    with pytest.raises(LandmarkError, match="'vertex'.*expected 3 coordinates"):
        read_json(tmp_path / "f.json")

    bomb = tmp_path / "bomb.pp"
    bomb.write_text('<?xml version="1.0"?><!DOCTYPE PickedPoints [<!ENTITY a "aaaa">]><PickedPoints>'
                    '<point name="&a;" x="1" y="2" z="3"/></PickedPoints>')
    with pytest.raises(LandmarkError, match="entity declarations are not allowed"):
        read_pp(bomb)
    (tmp_path / "broken.pp").write_text("<PickedPoints><point name='a' x='1'")
    with pytest.raises(LandmarkError, match=r"broken\.pp: not a valid PickedPoints XML"):
        read_pp(tmp_path / "broken.pp")
    with pytest.raises(LandmarkError, match="unknown landmark file type"):
        read_landmarks(tmp_path / "x.txt")
    with pytest.raises(LandmarkError, match="does not exist"):
        read_landmarks(tmp_path / "nope.csv")


def test_inactive_meshlab_points_are_ignored(tmp_path):
    p = tmp_path / "a.pp"
    p.write_text('<PickedPoints><point name="a" x="1" y="2" z="3" active="1"/>'
                 '<point name="b" x="4" y="5" z="6" active="0"/></PickedPoints>')
    assert read_pp(p) == {"a": (1.0, 2.0, 3.0)}


def test_user_scheme_toml_and_json(tmp_path, dev_landmarks):
    root, pp = dev_landmarks
    toml = tmp_path / "scheme.toml"
    toml.write_text('names = ["top", "hl", "hr", "tl", "tr", "navel"]\nhead_top = "top"\nheels = ["hl", "hr"]\n'
                    'toes = ["tl", "tr"]\n')
    scheme = load_scheme(toml)
    assert scheme.names == ("top", "hl", "hr", "tl", "tr", "navel") and scheme.heels == ("hl", "hr")
    js = tmp_path / "scheme.json"
    js.write_text(json.dumps(scheme.to_dict()))
    assert load_scheme(js) == scheme
    mapping = {"top": "vertex", "hl": "heel_l", "hr": "heel_r", "tl": "toe_tip_l", "tr": "toe_tip_r", "navel": "omphalion"}
    lm_file = tmp_path / "scan.csv"
    lm_file.write_text("".join(f"{k},{','.join(map(str, pp[v]))}\n" for k, v in mapping.items()))
    arr, path = load_scan_landmarks(tmp_path / "scan.ply", scheme)
    assert path == lm_file and arr.shape == (6, 3)
    np.testing.assert_allclose(arr[0], pp["vertex"])

    bad = tmp_path / "bad.toml"
    bad.write_text('names = ["a", "b", "c", "d"]\nhead_top = "z"\nheels = ["a", "b"]\ntoes = ["c", "d"]\n')
    with pytest.raises(LandmarkError, match=r"bad\.toml: .*head_top names z, which is not in its names"):
        load_scheme(bad)
    bad.write_text('names = ["a", "b"]\n')
    with pytest.raises(LandmarkError, match="lacks head_top, heels, toes"):
        load_scheme(bad)
    bad.write_text('names = ["a", "b", "c", "d"]\nhead_top = "a"\nheels = ["b"]\ntoes = ["c", "d"]\n')
    with pytest.raises(LandmarkError, match="heels and toes must each name two"):
        load_scheme(bad)
    bad.write_text("names = [")
    with pytest.raises(LandmarkError, match="not a valid TOML"):
        load_scheme(bad)
