"""``impep fit observer|hierarchy``: fits from the command line, tables, plots, seeds."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analysis.gaze import load_sequences
from experiments.cli import main


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    from experiments.runner import run_study

    root = tmp_path_factory.mktemp("study")
    run_study("prerun-ambiguity", dataset_root=root, n_participants=3, seed=8)
    return root


def test_fit_observer_writes_tables_plots_and_recovery(study, tmp_path):
    out = tmp_path / "fit"
    status = main(["fit", "observer", str(study), "--model", "bistable", "--out", str(out),
                   "--params", "coherence_bias,rightward_bias", "--walkers", "6", "--steps",
                   "80", "--population-steps", "200", "--predictive", "2", "--seed", "4",
                   "--scheduler", "serial"])
    assert status == 0
    record = json.loads((out / "fit.json").read_text())
    assert record["seed"] == 4 and record["scheduler"] == "serial"
    subjects = pd.read_csv(out / "subjects.csv")
    assert set(subjects.subject.astype(str).str.zfill(2)) == {"01", "02", "03"}
    assert {"mean", "lower", "upper", "r_hat", "true", "covered"} <= set(subjects.columns)
    assert (out / "recovery.csv").exists() and (out / "population.csv").exists()
    for name in ("population_trace.png", "population_corner.png", "sub-01_trace.png",
                 "sub-01_corner.png"):
        assert (out / name).stat().st_size > 1000
    assert len(pd.read_csv(out / "posterior_predictive.csv")) == 3 * 8
    assert sorted(record["files"]) == sorted(
        p.name for p in out.iterdir() if p.name != "fit.json")  # what this fit wrote

    # a refit into the same folder, without posterior predictive draws and per subject only:
    # the report shows this fit's files, not the earlier population table or predictive plot
    assert main(["fit", "observer", str(study), "--model", "bistable", "--out", str(out),
                 "--params", "coherence_bias", "--walkers", "6", "--steps", "60",
                 "--predictive", "0", "--no-hierarchical", "--seed", "4",
                 "--scheduler", "serial"]) == 0
    record = json.loads((out / "fit.json").read_text())
    assert "posterior_predictive.csv" not in record["files"]
    assert "population.csv" not in record["files"]
    report = tmp_path / "report"
    assert main(["report", "study", str(study), "--fit", str(out), "--out", str(report)]) == 0
    text = (report / "report.md").read_text()
    assert "No posterior predictive draws" in text and "Population posterior" not in text


def test_fit_hierarchy_on_simulated_fixations(tmp_path):
    out = tmp_path / "h"
    status = main(["fit", "hierarchy", "--simulate", "baseline", "--fixations", "60",
                   "--levels", "auditory", "--steps", "60", "--walkers", "6", "--out",
                   str(out)])
    assert status == 0
    table = pd.read_csv(out / "hierarchy.csv")
    assert list(table.parameter) == ["alpha[auditory]", "beta[auditory]"]
    assert {"true", "covered"} <= set(table.columns)
    assert (out / "sequences.npz").exists() and (out / "hierarchy_corner.png").exists()


def test_fit_errors_exit_2(tmp_path, capsys):
    assert main(["fit", "hierarchy", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "replay" in capsys.readouterr().err
    assert main(["fit", "hierarchy", str(tmp_path / "none.npz"), "--out",
                 str(tmp_path / "o")]) == 2


def test_fit_observer_audiovisual_writes_the_recovery_report(tmp_path):
    from analysis.fit import read_recovery, recovery_population
    from analysis.load import load_dataset
    from experiments.runner import run_study

    data = tmp_path / "study"
    run_study("context-visual-on-auditory", dataset_root=data, n_participants=3, seed=2,
              population=recovery_population("audiovisual"))
    out = tmp_path / "fit"
    status = main(["fit", "observer", str(data), "--model", "audiovisual", "--out", str(out),
                   "--walkers", "12", "--steps", "40", "--population-steps", "100",
                   "--predictive", "1", "--seed", "1", "--scheduler", "serial"])
    assert status == 0
    report = read_recovery(out)
    assert report.honest and report.prob == 0.9
    assert list(report.table["parameter"]) == ["visual_weight", "ild_rate_sensitivity_s_per_db",
                                               "leftward_bias", "uncertain_max",
                                               "redecision_rate_hz", "reaction_s"]
    assert report.totals()["subjects"][1] == 5 * 3
    assert json.loads((out / "fit.json").read_text())["recovery_honest"] is True
    # the participants' true parameters are what the report compares with
    truth = load_dataset(data).observer_parameters()
    assert {p["visual.coherence_bias"] for p in truth.values()} == {
        recovery_population("audiovisual").mean.visual.coherence_bias}


# ------------------------------------------------- a free-viewing session, then its fit
FREE_VIEWING = """\
schema_version = 1
kind = "free-viewing-vr"
name = "fv-fit"
task = "fvfit"
title = "one room for the hierarchy fit"
seed = 3
[timing]
fixation_s = 0.3
min_trial_s = 0.5
max_trial_s = 2.5
[design]
randomisation = "none"
[display]
preset = "crt-62.5hz"
render_width_px = 64
render_rate_hz = 20.0
[eye_tracker]
kind = "replay"
file = "gaze.tsv"
[head]
dead_zone_deg = 8.0
gain_per_s = 3.0
max_speed_deg_s = 120.0
[instructions]
text = "Look around."
[[trials]]
scene = "room"
[scenes.room]
name = "room"
[[scenes.room.objects]]
name = "ball"
shape = "sphere"
position = [0.5, 1.2, 2.0]
radius = 0.3
[[scenes.room.people]]
name = "talker"
position = [-0.5, 0.0, 2.5]
"""


def _gaze_log(path, duration_s=30.0):
    """250 Hz: 400 ms fixations on five screen points joined by 30 ms saccades."""
    points = [(511.5, 383.5), (700.0, 300.0), (300.0, 450.0), (900.0, 383.5), (511.5, 200.0)]
    t = np.arange(0.0, duration_s, 0.004)
    k = (t // 0.43).astype(int)
    phase = t - k * 0.43
    a = np.array([points[i % 5] for i in k])
    b = np.array([points[(i + 1) % 5] for i in k])
    f = np.clip((phase - 0.40) / 0.03, 0.0, 1.0)[:, None]
    xy = a + f * (b - a)
    path.write_text("t\tx\ty\n" + "\n".join(f"{u:.3f}\t{x:.2f}\t{y:.2f}"
                                            for u, (x, y) in zip(t, xy, strict=True)) + "\n")


@pytest.fixture(scope="module")
def xvfb_display():
    """A private Xvfb display for the window backend (the presentation tests' setup)."""
    for tool in ("Xvfb", "xdotool"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} is not installed (`make system-deps` installs xvfb and "
                        "xdotool with apt-get)")
    number = next(n for n in range(140, 200) if not Path(f"/tmp/.X11-unix/X{n}").exists()
                  and not Path(f"/tmp/.X{n}-lock").exists())
    process = subprocess.Popen(["Xvfb", f":{number}", "-screen", "0", "1024x768x24",
                                "-nolisten", "tcp", "-noreset"], stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    try:
        end = time.monotonic() + 20
        while not Path(f"/tmp/.X11-unix/X{number}").exists():
            assert process.poll() is None and time.monotonic() < end, "Xvfb did not start"
            time.sleep(0.05)
        yield {**os.environ, "DISPLAY": f":{number}"}
    finally:
        process.terminate()
        process.wait(10)


def _journal(path):
    if not path.exists():
        return []
    out = []
    for line in path.read_text().split("\n")[:-1]:
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return out


def test_fit_hierarchy_on_a_recorded_free_viewing_session(tmp_path, xvfb_display):
    """``impep run`` (window backend, replayed gaze log) writes the session; ``impep fit
    hierarchy DATASET`` re-renders it along the recorded head trajectory, replays it through
    models.perception and fits the hierarchy."""
    (tmp_path / "fv-fit.toml").write_text(FREE_VIEWING)
    _gaze_log(tmp_path / "gaze.tsv")
    data = tmp_path / "data"
    journal = data / "sub-01" / "ses-1" / "sub-01_ses-1_task-fvfit_journal.jsonl"
    log = open(tmp_path / "impep.log", "w")
    process = subprocess.Popen([sys.executable, "-m", "experiments.cli", "run",
                                str(tmp_path / "fv-fit.toml"), "--participant", "01", "--data",
                                str(data), "--backend", "window"], env=xvfb_display,
                               stdout=log, stderr=subprocess.STDOUT)

    def wait_for(event):
        end = time.monotonic() + 90
        while not any(r.get("event") == event for r in _journal(journal)):
            assert process.poll() is None, (tmp_path / "impep.log").read_text()[-2000:]
            assert time.monotonic() < end, f"no {event} in the journal"
            time.sleep(0.05)

    def key():
        subprocess.run(["xdotool", "key", "space"], env=xvfb_display, check=True, timeout=10)

    try:
        wait_for("calibration")
        time.sleep(0.3)
        key()                                   # the instructions
        time.sleep(0.5)
        key()                                   # the trial's task text
        wait_for("done")                        # the room ends at its time limit
        time.sleep(0.5)
        key()                                   # the end screen
        assert process.wait(30) == 0, (tmp_path / "impep.log").read_text()[-2000:]
    finally:
        if process.poll() is None:
            process.kill()
        log.close()
    out = tmp_path / "fit"
    status = main(["fit", "hierarchy", str(data), "--out", str(out), "--render-width", "48",
                   "--n-distance", "3", "--d-theta-deg", "15", "--d-phi-deg", "15",
                   "--steps", "40", "--seed", "2"])
    assert status == 0
    sequences, metadata = load_sequences(out / "sequences.npz")
    (run,) = metadata["runs"]
    assert run["label"] == "sub-01 ses-1 task-fvfit run-1" and run["used"] >= 3
    assert len(sequences) == 1 and sequences[0].n_fixations == run["used"]
    assert sequences[0].grid == (3, 24, 12) and metadata["replay"]["render_width_px"] == 48
    table = pd.read_csv(out / "hierarchy.csv")
    assert {"alpha[exploration]", "beta[exploration]"} <= set(table.parameter)
    assert json.loads((out / "fit.json").read_text())["source"] == str(out / "sequences.npz")


def test_an_unfinished_refit_leaves_no_fit_json_behind(study, tmp_path, monkeypatch, capsys):
    import analysis.fit

    out = tmp_path / "fit"
    out.mkdir()
    (out / "fit.json").write_text('{"command": "fit observer", "files": ["subjects.csv"]}\n')

    def crash(*args, **kwargs):
        raise RuntimeError("power cut")

    monkeypatch.setattr(analysis.fit, "fit_observer", crash)
    with pytest.raises(RuntimeError):
        main(["fit", "observer", str(study), "--model", "bistable", "--out", str(out),
              "--params", "coherence_bias", "--scheduler", "serial"])
    assert not (out / "fit.json").exists()  # the study report refuses the folder now
    assert main(["report", "study", str(study), "--fit", str(out), "--out",
                 str(tmp_path / "r")]) == 2
    assert "no fit.json" in capsys.readouterr().err
