"""Shared test fixtures: locating ../shared data (fail, not skip, when STATBODY_REQUIRE_SHARED=1)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_path(*parts: str) -> Path:
    """Path under the read-only ``../shared`` data folder; skips the test when it is absent, fails instead
    when ``STATBODY_REQUIRE_SHARED=1`` (as in CI)."""
    root = Path(os.environ.get("STATBODY_SHARED", REPO.parent / "shared"))
    path = root.joinpath(*parts)
    if not path.exists():
        msg = f"shared data {path} not found"
        if os.environ.get("STATBODY_REQUIRE_SHARED") == "1":
            pytest.fail(msg + " (STATBODY_REQUIRE_SHARED=1)")
        pytest.skip(msg)
    return path


@pytest.fixture
def dev_scans() -> Path:
    """``../shared/bodyscans/dev``."""
    return shared_path("bodyscans", "dev")


@pytest.fixture
def dev_2cam() -> Path:
    return shared_path("sequences", "dev-2cam")


@pytest.fixture
def dev_4cam() -> Path:
    return shared_path("sequences", "dev-4cam")
