"""The ``statbody`` command line: help texts, validate/info/export on good and bad assets."""

import subprocess
import sys

import numpy as np
import pytest

from statbody.cli import build_parser, main


def test_console_script_help_lists_every_subcommand():
    out = subprocess.run([sys.executable, "-m", "statbody.cli", "--help"], capture_output=True, text=True, check=True).stdout
    for name in build_parser()._subparsers._group_actions[0].choices:
        assert name in out
    for name in ("validate", "info", "export"):
        assert name in out


def test_every_subcommand_has_help(capsys):
    choices = build_parser()._subparsers._group_actions[0].choices
    for name, sub in choices.items():
        text = sub.format_help()
        assert sub.description, f"{name} has no description"
        for action in sub._actions:
            if action.dest != "help":
                assert action.help, f"{name} {action.dest} has no help"
        assert "usage" in text


def test_validate_and_info_default(capsys):
    assert main(["validate"]) == 0
    assert "OK" in capsys.readouterr().out
    assert main(["info", "default"]) == 0
    out = capsys.readouterr().out
    assert "vertices" in out and "pc00" in out


def test_validate_names_the_problem(tmp_path, capsys):
    from formats.npz import read_npz_arrays
    from formats import default_asset_path
    import json

    arrays, meta = read_npz_arrays(default_asset_path())
    arrays["skin_joint_weights"] = arrays["skin_joint_weights"] * 0.5
    bad = tmp_path / "bad.npz"
    np.savez(bad, metadata=np.asarray(json.dumps(meta)), **arrays)
    assert main(["validate", "default", str(bad)]) == 1
    out = capsys.readouterr().out
    assert f"FAIL  {bad}" in out and "do not sum to 1" in out


def test_export_npz_refuses_overwrite(tmp_path, capsys):
    out = tmp_path / "body.npz"
    assert main(["export", "default", "--format", "npz", "-o", str(out)]) == 0
    assert main(["export", "default", "--format", "npz", "-o", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["export", "default", "--format", "npz", "-o", str(out), "--overwrite"]) == 0


def test_export_rejects_wrong_suffix(tmp_path, capsys):
    assert main(["export", "default", "--format", "gltf", "-o", str(tmp_path / "x.npz")]) == 2
    assert "does not end in .glb" in capsys.readouterr().err


def test_missing_asset_file(tmp_path, capsys):
    assert main(["info", str(tmp_path / "nope.npz")]) == 2
    assert "file not found" in capsys.readouterr().err
