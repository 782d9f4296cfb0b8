"""The dependency order of DESIGN sec. 2: a package imports only packages before it.

Every package is a subpackage of the one import name ``impep`` (``impep.models`` is the folder
``models/``); code imports them by that name only, never by the bare folder name.
"""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ORDER = ["models", "stimuli", "hardware", "analysis", "reports", "experiments"]


def _package_of(module: str) -> str:
    """``impep.models.bvm`` -> ``models``; a bare ``models.bvm`` -> ``bare models``."""
    parts = module.split(".")
    if parts[0] == "impep" and len(parts) > 1:
        return parts[1]
    return f"bare {parts[0]}" if parts[0] in ORDER else parts[0]


def _imported_top_levels(path: Path) -> set[tuple[str, int]]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                found.add((_package_of(alias.name), node.lineno))
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module == "impep":  # from impep import models, version
                found.update((_package_of(f"impep.{a.name}"), node.lineno) for a in node.names)
            else:
                found.add((_package_of(node.module), node.lineno))
    return found


def _violations(package: str, root: Path = ROOT) -> list[str]:
    allowed = set(ORDER[: ORDER.index(package) + 1])
    forbidden = (set(ORDER) - allowed) | {f"bare {name}" for name in ORDER}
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
        "import impep.experiments.cli\nfrom impep.reports import bench\nimport numpy\n"
        "from impep import analysis, version\nimport models.bvm\nfrom impep.models import bvm\n")
    problems = _violations("models", tmp_path)
    assert {p.split(" imports ")[1] for p in problems} == {
        "experiments", "reports", "analysis", "bare models"}


def test_the_distribution_installs_the_one_import_name_impep():
    """One top-level name, ``impep``, whose subpackages are every code folder of the tree."""
    import tomllib

    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert setuptools["package-dir"] == {"impep": "."}
    listed = set(setuptools["packages"])
    assert {name.split(".")[0] for name in listed} == {"impep"}
    on_disk = {"impep"} | {
        "impep." + ".".join(init.parent.relative_to(ROOT).parts)
        for package in ORDER for init in (ROOT / package).rglob("__init__.py")}
    assert on_disk <= listed, f"packages missing from pyproject.toml: {sorted(on_disk - listed)}"
    assert listed - on_disk == {"impep.experiments.protocols"}  # the data package of TOML files
    import impep

    assert Path(impep.__file__).resolve() == ROOT / "__init__.py"
    for package in ORDER:
        module = importlib.import_module(f"impep.{package}")
        assert Path(module.__file__).resolve() == ROOT / package / "__init__.py"
        assert module.__doc__ and len(module.__doc__.split()) > 20, f"{package} needs a docstring"


def test_no_bare_folder_name_is_importable_from_outside_the_tree(tmp_path):
    """``import models`` from a user's folder finds no copy of impep's models."""
    code = ("import importlib.util, sys\n"
            f"names = {ORDER!r}\n"
            "print(sorted(n for n in names if importlib.util.find_spec(n) is not None))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, timeout=120, check=True)
    assert out.stdout.strip() == "[]"
