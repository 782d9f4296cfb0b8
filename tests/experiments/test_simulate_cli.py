"""Tests of ``impep simulate SCENARIO`` (issue 7)."""

from __future__ import annotations

import json

import pytest

from impep.experiments.cli import main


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


# ------------------------------------------------------------------------------------------
# one run per run folder (an earlier run is replaced only on request, never mixed in)

FAST = {"grid": {"n_distance": 6, "rho_min": 1.0, "rho_max": 2.5, "d_theta_deg": 4.0,
                 "d_phi_deg": 6.0, "epsilon": 0.002},
        "camera": {"rate_hz": 7.5}, "stages": {"audition": False, "saliency": []}}


def _run(out, seconds, **kwargs):
    from impep.experiments.active_perception import (
        load_session,
        perception_config,
        run_active_session,
        simulated_rig,
    )

    protocol = load_session("5", scenario="session-1", seconds=seconds, **FAST)
    return run_active_session(protocol, simulated_rig(protocol), perception_config(protocol), out,
                       seconds=seconds, **kwargs)


def _files(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def test_a_run_folder_holds_one_run(tmp_path):
    from impep.experiments.active_perception import recorded_measurements
    from impep.models.errors import DataError

    out = tmp_path / "run"
    first = _run(out, 0.3, record=True)
    record = json.loads((out / "run.json").read_text())
    assert record["measurement_files"] == [f"measurements/step-{i:05d}.npz"
                                           for i in range(first.summary["steps"])]
    assert len(list(recorded_measurements(out))) == first.summary["steps"]
    before = _files(out)
    with pytest.raises(DataError, match="not empty .*--overwrite"):
        _run(out, 0.1)
    assert _files(out) == before
    # an interrupted overwrite keeps the earlier run whole; the partial one stays beside it
    def interrupt(done, total):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _run(out, 0.1, overwrite=True, progress=interrupt)
    assert _files(out) == before
    partial = [p for p in tmp_path.iterdir() if p.name.startswith("run.partial-")]
    assert len(partial) == 1 and (partial[0] / "task-impepsession5_gaze.tsv").exists()
    # a finished overwrite replaces the whole run: no step file of the earlier one is left
    second = _run(out, 0.1, overwrite=True)
    record = json.loads((out / "run.json").read_text())
    assert record["measurements_recorded"] is False and record["measurement_files"] == []
    assert not (out / "measurements").exists()
    assert (out / "task-impepsession5_gaze.tsv").read_text().count("\n") == \
        1 + second.summary["steps"]
    with pytest.raises(DataError, match="recorded no measurements"):
        list(recorded_measurements(out))
    assert second.folder == out
    # a folder that holds anything else is never replaced
    (out / "notes.txt").write_text("mine")
    with pytest.raises(DataError, match="not a file an active-perception run writes"):
        _run(out, 0.1, overwrite=True)
    assert (out / "notes.txt").read_text() == "mine" and (out / "run.json").exists()


def test_simulate_refuses_a_used_run_folder_before_the_calibration(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "run.json").write_text("{}")
    assert main(["simulate", "walker", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "not empty" in err and "--overwrite" in err and len(err.splitlines()) == 1
    (tmp_path / "file").write_text("x")
    assert main(["simulate", "walker", "--out", str(tmp_path / "file")]) == 2
    assert "is a file" in capsys.readouterr().err


def test_a_session_protocol_that_is_not_text_is_one_line(tmp_path, capsys):
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00kind")
    assert main(["simulate", "walker", "--protocol", str(binary)]) == 2
    err = capsys.readouterr().err.strip()
    assert "bin.toml: not UTF-8 text" in err and len(err.splitlines()) == 1
