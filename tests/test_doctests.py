"""Every docstring example of the package runs as a doctest, imported as ``impep.<module>``.

The doctests are collected here rather than by ``--doctest-modules`` over the folders: pytest
would import ``models/bvm.py`` from its path as a second copy of the module (``models.bvm`` or
``main.models.bvm``), whose error classes and registries differ from ``impep.models.bvm``'s. Here
each module is imported by its one name, and each docstring example is one test.
"""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import impep

#: Modules whose import needs what a test machine may lack (a display for pyglet's window).
_OPTIONAL = {"impep.experiments.presentation.window", "impep.experiments.presentation.measure"}


def _module_names() -> list[str]:
    names = ["impep"]
    for info in pkgutil.walk_packages(impep.__path__, prefix="impep."):
        if info.name.split(".")[1] in {"tests", "protocols"}:
            continue
        names.append(info.name)
    return sorted(names)


def _examples() -> list[pytest.param]:
    finder = doctest.DocTestFinder(exclude_empty=True)
    params = []
    for name in _module_names():
        try:
            module = importlib.import_module(name)
        except Exception as exc:  # noqa: BLE001 - reported as a failing/skipped test below
            params.append(pytest.param(name, None, exc, id=f"{name}:import"))
            continue
        for test in finder.find(module, name):
            if test.examples:
                params.append(pytest.param(name, test, None, id=test.name))
    return params


EXAMPLES = _examples()


def test_the_package_has_doctests_to_run():
    assert sum(test is not None for _, test, _ in (p.values for p in EXAMPLES)) >= 20


@pytest.mark.parametrize(("module", "test", "error"), EXAMPLES)
def test_docstring_example(module, test, error):
    if error is not None:
        if module in _OPTIONAL:
            pytest.skip(f"{module} cannot be imported here: {error}")
        raise error
    report: list[str] = []
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    result = runner.run(test, out=report.append)
    if result.failed:
        pytest.fail("".join(report), pytrace=False)
