"""INTEGRATION TEST: ``statbody demo`` end to end (scans -> build -> exports -> viewer -> sequence -> tracking
-> report), at small sizes so it takes about a minute. The full-size demo is the README's main job."""

from __future__ import annotations

import json
import re

import pytest

import formats
from statbody.cli import main


@pytest.mark.slow
def test_demo_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), "--scans", "4", "--scan-vertices", "12000", "--frames", "6",
               "--workers", "1", "--no-progress"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err[-3000:]
    printed = captured.out
    for phrase in ("registration error median", "95% of the variance in", "fps; contour error", "stature", "report/index.html"):
        assert phrase in printed, printed

    summary = json.loads((out / "report" / "summary.json").read_text())
    r, m, t = summary["registration"], summary["model"], summary["tracking"]
    assert summary["scans"]["count"] == 4
    assert r["scans_used"] >= 3
    assert r["correspondence_median_mm"] is not None and 0 < r["correspondence_median_mm"] < 15
    assert 0 < r["scan_to_registration_mean_mm"] < 3
    assert 1 <= m["components_for_95_percent"] <= m["components"] <= r["scans_used"] - 1
    assert t["frames"] == 6 and t["fps"] > 0
    assert t["contour_error_px"] is not None and t["contour_error_px"] < 3.0
    assert t["contour_error_px_no_shape"] is not None
    assert t["stature_error_mm"] is not None and t["stature_error_mm"] < 40

    built = formats.load_asset(out / "model" / "body.npz")  # a valid asset
    assert built.n_components == m["components"]
    assert formats.load_asset(out / "model" / "body.usda").n_vertices == built.n_vertices
    assert (out / "model" / "body.glb").stat().st_size > 10_000
    assert (out / "report" / "viewer.html").stat().st_size > 100_000

    page = (out / "report" / "index.html").read_text()
    targets = re.findall(r'(?:href|src)="([^"]+)"', page)
    assert len(targets) >= 10
    for target in targets:  # every link and figure of the report resolves inside DIR
        assert not target.startswith(("http:", "https:", "/")), target
        assert (out / "report" / target).resolve().exists(), target
    assert "not written" not in page

    assert main(["demo", "--out", str(out), "--scans", "4"]) == 2  # an existing DIR is refused
