"""Tests of ``impep simulate SCENARIO`` (issue 7)."""

from __future__ import annotations

import json

import pytest

from experiments.cli import main


@pytest.fixture(scope="module", autouse=True)
def cache(tmp_path_factory):
    # the simulator's binaural calibration is computed once per test session
    mp = pytest.MonkeyPatch()
    mp.setenv("IMPEP_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "impep-cache"))
    yield
    mp.undo()


@pytest.mark.slow
def test_simulate_runs_a_session_and_prints_the_summary(tmp_path, capsys):
    out = tmp_path / "run"
    status = main(["simulate", "two-speakers", "--seconds", "1.5", "--coarse", "--out",
                   str(out), "--seed", "3", "--rerun", str(tmp_path / "run.rrd")])
    printed = capsys.readouterr().out
    assert status == 0
    assert f"run folder: {out}" in printed
    assert "30 BVM steps at 20 Hz, seed 3" in printed
    assert "of 2 people" in printed and "steps per wall second" in printed
    assert "stage ms per step:" in printed and "bvm" in printed
    run = json.loads((out / "run.json").read_text())
    assert run["seed"] == 3 and run["scenario"] == "two-speakers"
    assert run["protocol"]["name"] == "impep-session-1"
    assert (out / "task-impepsession1_gaze.tsv").read_text().count("\n") == 31
    assert (tmp_path / "run.rrd").stat().st_size > 0


@pytest.mark.parametrize("argv, message", [
    (["simulate", "nowhere"], "unknown scenario 'nowhere'"),
    (["simulate", "walker", "--protocol", "impep-session-9"], "no such session protocol"),
    (["simulate", "walker", "--seconds", "0"], "--seconds must be > 0"),
    (["simulate", "walker", "--seed", "-1"], "--seed must be >= 0"),
])
def test_bad_arguments_exit_2_with_one_line(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
