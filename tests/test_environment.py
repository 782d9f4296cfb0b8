"""The lock file and the provenance of the environment (reliability item 7)."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import impep

ROOT = Path(__file__).resolve().parents[1]


def _requirement_name(requirement: str) -> str:
    name = re.match(r"[A-Za-z0-9._-]+", requirement).group(0)
    return re.sub(r"[-_.]+", "-", name).lower()


def test_the_lock_pins_every_declared_dependency_exactly():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    declared = [*project["dependencies"], *project["optional-dependencies"]["dev"]]
    pins = impep.locked_versions()
    missing = sorted({_requirement_name(r) for r in declared} - set(pins))
    assert missing == []
    for line in (ROOT / impep.LOCK_FILE).read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            assert re.fullmatch(r"[A-Za-z0-9._-]+==[A-Za-z0-9.+!_-]+", line), line


def test_the_suite_runs_in_the_locked_environment():
    """``make test`` installs from the lock: every pinned version is the one installed."""
    assert impep.lock_mismatches() == []


def test_lock_file_parsing_normalises_names_and_drops_markers(tmp_path, monkeypatch):
    assert impep._normalised("Opencv_Python.Headless") == "opencv-python-headless"
    lock = tmp_path / impep.LOCK_FILE
    lock.write_text("# comment\nNumPy==2.4.6 ; python_version >= '3.11'\nsix==1.0  # old\n\n")
    monkeypatch.setattr(impep.resources, "files", lambda name: tmp_path)
    assert impep.locked_versions() == {"numpy": "2.4.6", "six": "1.0"}
    off = dict((name, (locked, installed)) for name, locked, installed
               in impep.lock_mismatches())
    assert off["six"][0] == "1.0" and off["six"][1] != "1.0"
    assert "numpy" not in off or off["numpy"][1] != "2.4.6"


def test_environment_lists_python_impep_and_each_key_distribution():
    env = impep.environment()
    assert list(env)[:3] == ["python", "platform", "impep"]
    assert list(env)[3:] == list(impep.KEY_DISTRIBUTIONS)
    assert env["numpy"] == impep.locked_versions()["numpy"]


def test_doctor_prints_the_environment_and_the_lock_check():
    out = subprocess.run([sys.executable, "-m", "impep.experiments.cli", "doctor"],
                         capture_output=True, text=True, timeout=300)
    lines = out.stdout.splitlines()
    env = impep.environment()
    assert f"numpy {env['numpy']}" in lines[1] and f"jax {env['jax']}" in lines[1]
    lock = [line for line in lines if re.match(r"(OK|--)\s+lock\s", line)]
    n = len(impep.locked_versions())
    assert len(lock) == 1 and lock[0].startswith("OK"), lines
    assert f"{n} of {n} pinned versions installed" in lock[0]
