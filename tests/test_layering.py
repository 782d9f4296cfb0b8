"""The dependency order of DESIGN sec. 2: a package imports only packages before it."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ORDER = ["models", "stimuli", "hardware", "analysis", "reports", "experiments"]


def _imported_top_levels(path: Path) -> set[tuple[str, int]]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                found.add((alias.name.split(".")[0], node.lineno))
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add((node.module.split(".")[0], node.lineno))
    return found


def _violations(package: str, root: Path = ROOT) -> list[str]:
    allowed = set(ORDER[: ORDER.index(package) + 1])
    forbidden = set(ORDER) - allowed
    problems = []
    for path in sorted((root / package).rglob("*.py")):
        for name, line in _imported_top_levels(path):
            if name in forbidden:
                problems.append(f"{path.relative_to(root)}:{line} imports {name}")
    return sorted(problems)


@pytest.mark.parametrize("package", ORDER)
def test_package_imports_only_packages_below_it(package):
    assert _violations(package) == []


def test_checker_detects_an_upward_import(tmp_path):
    fake = tmp_path / "models"
    fake.mkdir()
    (fake / "bad.py").write_text(
        "import experiments.cli\nfrom reports import bench\nimport numpy\n")
    problems = _violations("models", tmp_path)
    assert {p.split(" imports ")[1] for p in problems} == {"experiments", "reports"}


def test_installed_top_level_packages_are_the_six_code_folders():
    from importlib.metadata import distribution

    top = distribution("impep").read_text("top_level.txt")
    if top is None:  # editable installs may not record it; fall back to pyproject's rule
        import tomllib

        include = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
            "packages"]["find"]["include"]
        assert sorted(p.rstrip("*") for p in include) == sorted(ORDER)
    else:
        assert sorted(top.split()) == sorted(ORDER)
    for package in ORDER:
        doc = __import__(package).__doc__
        assert doc and len(doc.split()) > 20, f"{package} needs a module docstring"
