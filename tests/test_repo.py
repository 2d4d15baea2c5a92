"""Repository contracts: the README's commands and CI stay in step."""

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def readme_commands() -> list[str]:
    lines = (REPO / "README.md").read_text().splitlines()
    return [line.strip() for line in lines[2:4]]


def test_readme_starts_with_install_and_test_commands():
    install, tests = readme_commands()
    assert "pip install" in install and "statbody demo" in install
    assert "pytest" in tests


def test_ci_runs_the_readme_test_command_with_shared_data_required():
    ci = (REPO / ".ci" / "run").read_text()
    assert readme_commands()[1] in ci.splitlines()
    assert "STATBODY_REQUIRE_SHARED=1" in ci
    assert "setup-debian.sh" in ci
