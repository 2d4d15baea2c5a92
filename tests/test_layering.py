"""The package layering the module docstrings promise: formats at the bottom, shapemodel and tracking beside
each other on it, the statbody command line on top. Every import counts, also those inside functions."""

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("formats", "shapemodel", "tracking", "statbody")
ALLOWED = {
    "formats": set(),
    "shapemodel": {"formats"},
    "tracking": {"formats"},
    "statbody": {"formats", "shapemodel", "tracking"},
}


def imported_packages(path: Path) -> dict[str, int]:
    """{statbody package: first line} imported by the module at ``path`` (absolute imports only; relative
    ones stay inside the module's own package)."""
    found: dict[str, int] = {}
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        for name in names:
            top = name.split(".")[0]
            if top in PACKAGES:
                found.setdefault(top, node.lineno)
    return found


@pytest.mark.parametrize("package", PACKAGES)
def test_package_imports_only_the_layers_below(package):
    files = sorted((REPO / package).rglob("*.py"))
    assert files, f"no modules in {package}/"
    bad = [f"{f.relative_to(REPO)}:{line} imports {other}"
           for f in files for other, line in imported_packages(f).items()
           if other != package and other not in ALLOWED[package]]
    assert not bad, f"{package} may import only {sorted(ALLOWED[package]) or 'no other statbody package'}: " + "; ".join(bad)


def test_the_check_sees_imports_inside_functions(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("import numpy\n\ndef f():\n    from tracking.body import BodyModel\n    import shapemodel.io\n")
    assert imported_packages(src) == {"tracking": 4, "shapemodel": 5}
