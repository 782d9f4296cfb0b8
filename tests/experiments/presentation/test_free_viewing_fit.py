"""``impep fit hierarchy DATASET`` on a free-viewing session recorded with the window backend
under Xvfb (replayed gaze log): the recorded head trajectory is re-rendered, replayed through
models.perception and the hierarchy fitted."""

from __future__ import annotations

import json
import subprocess
import time

import numpy as np
import pandas as pd

from impep.analysis.gaze import load_sequences
from impep.experiments.cli import main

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


def test_fit_hierarchy_on_a_recorded_free_viewing_session(tmp_path, xvfb, helpers):
    """``impep run`` (window backend, replayed gaze log) writes the session; ``impep fit
    hierarchy DATASET`` re-renders it along the recorded head trajectory, replays it through
    models.perception and fits the hierarchy."""
    (tmp_path / "fv-fit.toml").write_text(FREE_VIEWING)
    _gaze_log(tmp_path / "gaze.tsv")
    data = tmp_path / "data"
    journal = data / "sub-01" / "ses-1" / "sub-01_ses-1_task-fvfit_journal.jsonl"
    log = open(tmp_path / "impep.log", "w")
    process = subprocess.Popen(helpers.impep_command(
        "run", str(tmp_path / "fv-fit.toml"), "--participant", "01", "--data", str(data),
        "--backend", "window"), env=xvfb.env, stdout=log, stderr=subprocess.STDOUT)

    def wait_for(event):
        def seen():
            assert process.poll() is None, (tmp_path / "impep.log").read_text()[-2000:]
            return any(r.get("event") == event for r in helpers.journal_records(journal))

        helpers.wait_for(seen, 90, f"{event} in the journal")

    def key():
        xvfb.xdotool("key", "space")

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
