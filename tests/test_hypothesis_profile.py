"""The hypothesis profile the suite runs under: derandomized whatever the environment."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import settings


def test_the_suite_runs_derandomized_with_blobs_and_no_database():
    if os.environ.get("IMPEP_HYPOTHESIS_PROFILE", "impep") != "impep":
        pytest.skip("a developer chose the random profile for this run")
    current = settings.default
    assert current.derandomize is True
    assert current.database is None
    assert current.print_blob is True
    assert current.deadline is None


def test_hypothesis_builtin_ci_profile_is_not_replaced():
    ci = settings.get_profile("ci")
    assert ci.derandomize is True and ci.database is None and ci.print_blob is True
    assert ci.max_examples == 100  # Hypothesis's own value, not ours


def test_the_dev_profile_searches_at_random():
    dev = settings.get_profile("impep-dev")
    assert dev.derandomize is False and dev.print_blob is True
    assert dev.database is not None  # past failures replayed first


def test_the_profile_does_not_depend_on_the_ci_variable(tmp_path):
    """With and without ``CI`` set, a test file under this conftest gets the derandomized
    profile."""
    probe = tmp_path / "test_probe.py"
    probe.write_text("from hypothesis import settings\n"
                     "def test_p():\n    assert settings.default.derandomize is True\n")
    for name in ("conftest.py", "_pulseaudio.py"):  # the conftest and what it loads
        here = Path(__file__).with_name(name)
        (tmp_path / name).write_text(here.read_text(encoding="utf-8"), encoding="utf-8")
    for ci in ("", "true"):
        env = {k: v for k, v in os.environ.items()
               if k not in {"CI", "IMPEP_HYPOTHESIS_PROFILE", "PYTEST_XDIST_WORKER"}}
        if ci:
            env["CI"] = ci
        out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:xdist",
                              "-p", "no:cacheprovider", str(probe)], cwd=tmp_path, env=env,
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stdout + out.stderr
