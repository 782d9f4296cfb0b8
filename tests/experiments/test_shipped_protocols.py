"""Every shipped protocol (``protocols/*.toml``) runs end to end from the shipped file with the
simulated participant it can have: the psychophysics protocols through ``impep run ...
--backend simulated`` (a simulated observer), the active-perception sessions through ``impep
simulate`` (the simulated IMPEP head). ``free-viewing-vr`` has no simulated observer: it runs
from the shipped file in the window backend under Xvfb
(``tests/experiments/presentation/test_vr_trials.py``)."""

from __future__ import annotations

import json

import pytest

from impep.analysis.load import load_dataset
from impep.experiments.active_perception import load_session
from impep.experiments.cli import main
from impep.experiments.protocol import load_protocol, protocol_kind, shipped_protocols

PSYCHOPHYSICS = shipped_protocols(kind="psychophysics")
ACTIVE_PERCEPTION = shipped_protocols(kind="active-perception")


@pytest.fixture(scope="module", autouse=True)
def cache(tmp_path_factory):
    # the simulator's binaural calibration is computed once per test session
    mp = pytest.MonkeyPatch()
    mp.setenv("IMPEP_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "impep-cache"))
    yield
    mp.undo()


def test_every_shipped_protocol_is_run_here_or_under_xvfb():
    """A protocol of a new kind fails here until a test runs it from its shipped file."""
    covered = set(PSYCHOPHYSICS) | set(ACTIVE_PERCEPTION) | {"free-viewing-vr"}
    assert set(shipped_protocols()) == covered
    assert len(PSYCHOPHYSICS) == 6 and len(ACTIVE_PERCEPTION) == 5
    assert protocol_kind("free-viewing-vr") == "free-viewing-vr"


@pytest.mark.parametrize("name", PSYCHOPHYSICS)
def test_a_shipped_psychophysics_protocol_runs_with_a_simulated_observer(name, tmp_path,
                                                                         capsys):
    data = tmp_path / "data"
    status = main(["run", name, "--participant", "01", "--backend", "simulated", "--data",
                   str(data), "--no-progress"])
    captured = capsys.readouterr()
    assert status == 0, captured.err
    protocol = load_protocol(name)
    session = data / "sub-01" / "ses-1"
    plan = json.loads((session / f"sub-01_ses-1_task-{protocol.task}_trials.json").read_text())
    journal = (session / f"sub-01_ses-1_task-{protocol.task}_journal.jsonl").read_text()
    assert json.loads(journal.splitlines()[-1])["event"] == "finished"
    trials = load_dataset(data).trials
    mine = trials[trials["task"] == protocol.task]
    assert len(mine) == len(plan["trials"]) > 0
    assert set(mine["backend"]) == {"simulated"}
    assert sorted(mine["trial"]) == list(range(1, len(plan["trials"]) + 1))
    total = mine[["percent_a", "percent_b", "percent_both", "percent_none"]].sum(axis=1)
    assert ((total - 100.0).abs() < 1e-3).all()          # every trial's time line is whole
    if protocol.depends_on is not None:                  # its pre-run was run first
        assert len(set(trials["task"])) == 2


@pytest.mark.slow
@pytest.mark.parametrize("name", ACTIVE_PERCEPTION)
def test_a_shipped_session_protocol_runs_on_the_simulated_head(name, tmp_path, capsys):
    session = load_session(name)
    out = tmp_path / "run"
    status = main(["simulate", session.scenario, "--protocol", name, "--seconds", "0.5",
                   "--coarse", "--out", str(out), "--seed", "1"])
    captured = capsys.readouterr()
    assert status == 0, captured.err
    run = json.loads((out / "run.json").read_text())
    assert run["protocol"]["name"] == name and run["scenario"] == session.scenario
    gaze = out / f"task-{name.replace('-', '')}_gaze.tsv"
    assert len(gaze.read_text().splitlines()) > 2        # a header and the loop's steps
