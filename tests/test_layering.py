"""The dependency order of DESIGN sec. 2: a package imports only packages before it.

Every package is a subpackage of the one import name ``impep`` (``impep.models`` is the folder
``models/``); code imports them by that name only, never by the bare folder name.
"""

from __future__ import annotations

import ast
import importlib
import os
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


# ----------------------------------------------------------------------------- import cycles
def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(["impep", *parts])


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    """ids of the import nodes under ``if TYPE_CHECKING:`` (never executed: no run-time edge)."""
    skipped = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and ast.unparse(node.test) in {
                "TYPE_CHECKING", "typing.TYPE_CHECKING"}:
            skipped.update(id(child) for child in ast.walk(node))
    return skipped


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """impep module -> the impep modules it imports, at module level or inside functions."""
    paths = {_module_name(p, root): p for package in ORDER for p in (root / package).rglob("*.py")}

    def resolve(name: str) -> str | None:
        while name and name not in paths:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for module, path in paths.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        skipped = _type_checking_nodes(tree)
        package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
        edges = set()
        for node in ast.walk(tree):
            if id(node) in skipped:
                continue
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(package[: len(package) - node.level + 1]
                                    + ([node.module] if node.module else []))
                targets = [base, *(f"{base}.{alias.name}" for alias in node.names)]
            else:
                continue
            for target in targets:
                found = resolve(target)
                # importing impep.a.b runs impep.a's __init__ first: not an edge of impep.a.b
                if found and found != module and not module.startswith(found + "."):
                    edges.add(found)
        graph[module] = edges
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def test_no_module_imports_form_a_cycle_even_inside_functions():
    """A function-level import that closes a loop is still a loop (STYLE.md, "Modules")."""
    graph = import_graph()
    assert len(graph) > 100
    assert cycles(graph) == []


def test_the_cycle_check_finds_a_loop_closed_inside_a_function(tmp_path):
    (tmp_path / "analysis").mkdir()
    (tmp_path / "analysis" / "__init__.py").write_text("")
    (tmp_path / "analysis" / "fit.py").write_text("from impep.analysis.load import x\n")
    (tmp_path / "analysis" / "load.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from impep.analysis import a\n"
        "def f():\n    from impep.analysis.fit import y\n")
    (tmp_path / "analysis" / "a.py").write_text("from . import load\n")
    for package in set(ORDER) - {"analysis"}:
        (tmp_path / package).mkdir()
    graph = import_graph(tmp_path)
    assert graph["impep.analysis.load"] == {"impep.analysis.fit"}  # the TYPE_CHECKING one skipped
    assert graph["impep.analysis.a"] == {"impep.analysis.load"}  # relative import resolved
    assert cycles(graph) == [["impep.analysis.fit", "impep.analysis.load"]]


@pytest.mark.slow
def test_a_wheel_of_the_tree_installs_impep_alone_and_runs(tmp_path):
    """The wheel holds the one import name and its data; installed alone it runs the CLI."""
    import shutil
    import zipfile

    # built from a copy: setuptools writes build/ and impep.egg-info/ beside the sources
    source = tmp_path / "source"
    shutil.copytree(ROOT, source, symlinks=True, ignore=shutil.ignore_patterns(
        ".git", ".venv", ".lock-venv", "build", "*.egg-info", "__pycache__", "demo-output",
        "bench-output", ".hypothesis"))
    wheels = tmp_path / "wheels"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", str(source),
                            "-w", str(wheels)], capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = wheels.glob("impep-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert {n.split("/")[0] for n in names} == {"impep", wheel.name.split("-py3")[0] + ".dist-info"}
    for needed in ("impep/__init__.py", "impep/constraints.txt", "impep/models/bvm.py",
                   "impep/experiments/protocols/prerun-ambiguity.toml",
                   "impep/experiments/protocols/schemas/impep-psychophysics.schema.json",
                   "impep/experiments/presentation/static/index.html"):
        assert needed in names
    assert not any(n.startswith(("impep/tests/", "tests/")) for n in names)
    target = tmp_path / "site"
    install = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps",
                              "--target", str(target), str(wheel)],
                             capture_output=True, text=True, timeout=600)
    assert install.returncode == 0, install.stderr[-2000:]
    env = {**os.environ, "PYTHONPATH": str(target)}
    probe = ("import impep, impep.experiments.protocol as p; "
             "print(impep.__file__); print(len(p.shipped_protocols())); "
             "print(len(impep.locked_versions()) > 100)")
    out = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0] == str(target / "impep" / "__init__.py") and lines[1:] == ["12", "True"]
    cli = subprocess.run([sys.executable, "-m", "impep.experiments.cli", "protocol", "check",
                          "prerun-ambiguity"], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=300)
    assert cli.returncode == 0 and cli.stdout.startswith("prerun-ambiguity: ok"), cli.stderr
