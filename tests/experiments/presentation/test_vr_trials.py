"""The free-viewing VR protocol of thesis sec. 6.2.1 (Figs 6.1-6.2): protocol files, trial
order, the gaze-following viewpoint, and a whole session under Xvfb with a replayed gaze log
-- rooms ended by key and by the time limit, the viewpoint turning after the gaze, BIDS
eye-tracking files that pass the official validator."""

from __future__ import annotations

import gzip
import json
import math
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from impep.experiments.presentation.vr_trials import (
    follow_gaze,
    is_free_viewing_protocol,
    load_free_viewing_protocol,
    make_vr_trials,
    resolve_scene,
)
from impep.models.errors import ConfigError, ProtocolError

ROOT = Path(__file__).resolve().parents[3]

PROTOCOL = """\
schema_version = 1
kind = "free-viewing-vr"
name = "vr-test"
task = "vrtest"
title = "two small rooms"
seed = 3
[timing]
fixation_s = 0.3
min_trial_s = 0.5
max_trial_s = {max_trial_s}
[design]
randomisation = "none"
[display]
preset = "crt-62.5hz"
render_width_px = 128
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
scene = "room-a"
[[trials]]
scene = "room-b"
task_text = "Count the objects."
[scenes.room-a]
name = "room-a"
[[scenes.room-a.objects]]
name = "ball"
shape = "sphere"
position = [0.5, 1.2, 2.0]
radius = 0.3
[scenes.room-b]
name = "room-b"
[[scenes.room-b.people]]
name = "talker"
position = [-0.5, 0.0, 2.5]
"""


def _gaze_log(path: Path, duration_s: float = 120.0) -> Path:
    """250 Hz: 1 s at the centre, a 30 ms saccade, 1 s near the right edge, and so on."""
    t = np.arange(0.0, duration_s, 0.004)
    phase = t % 2.06
    x = np.where(phase < 1.0, 511.5, 1000.0)
    ramp = (phase >= 1.0) & (phase < 1.03)
    x[ramp] = 511.5 + (phase[ramp] - 1.0) / 0.03 * (1000.0 - 511.5)
    back = phase >= 2.03
    x[back] = 1000.0 - (phase[back] - 2.03) / 0.03 * (1000.0 - 511.5)
    rows = "\n".join(f"{a:.3f}\t{b:.2f}\t383.5" for a, b in zip(t, x, strict=True))
    path.write_text("t\tx\ty\n" + rows + "\n")
    return path


def _protocol(tmp_path: Path, max_trial_s: float = 2.0) -> Path:
    _gaze_log(tmp_path / "gaze.tsv")
    path = tmp_path / "vr-test.toml"
    path.write_text(PROTOCOL.format(max_trial_s=max_trial_s))
    return path


# ------------------------------------------------------------------------------- units


@given(pan=st.floats(-2.5, 2.5), azimuth=st.floats(-1.2, 1.2), dt=st.floats(0.0, 0.2))
def test_the_head_follows_gaze_beyond_the_dead_zone(pan, azimuth, dt):
    dead, gain, speed = math.radians(10), 2.0, math.radians(90)
    new_pan, new_tilt = follow_gaze(pan, 0.0, gaze_azimuth=azimuth, gaze_elevation=0.0, dt=dt,
                                    dead_zone=dead, gain_per_s=gain, max_speed=speed,
                                    pan_limit=math.radians(150))
    step = new_pan - pan
    assert new_tilt == 0.0
    assert abs(new_pan) <= math.radians(150) + 1e-12
    assert abs(step) <= speed * dt + 1e-9                    # never faster than the cap
    if abs(azimuth) <= dead:
        assert step == pytest.approx(0.0, abs=1e-12)          # inside the dead zone: still
    elif abs(pan) <= math.radians(150) and dt > 1e-6:
        expected = min(gain * (abs(azimuth) - dead), speed) * dt   # toward the gaze ...
        limit = math.radians(150)                                  # ... up to the pan limit
        target = min(max(pan + math.copysign(expected, azimuth), -limit), limit)
        assert step == pytest.approx(target - pan, abs=1e-12)


def test_no_valid_gaze_leaves_the_head_alone():
    assert follow_gaze(0.3, -0.1, gaze_azimuth=math.nan, gaze_elevation=math.nan, dt=0.1,
                       dead_zone=0.1, gain_per_s=2.0, max_speed=1.0) == (0.3, -0.1)


def test_the_shipped_protocol_and_trial_order():
    protocol = load_free_viewing_protocol("free-viewing-vr")
    assert is_free_viewing_protocol("free-viewing-vr")
    assert not is_free_viewing_protocol("prerun-ambiguity")
    assert protocol.timing.min_trial_s <= protocol.timing.max_trial_s
    scenes = [t.scene for t in protocol.trials]
    assert len(scenes) == 4 and "office" in protocol.scenes
    office = resolve_scene(protocol, "office")
    assert {o.name for o in office.objects} >= {"desk", "dog"}
    assert resolve_scene(protocol, "walker").people                      # a stimuli.vr scenario
    first, again = make_vr_trials(protocol, 11), make_vr_trials(protocol, 11)
    assert first == again and sorted(t.scene for t in first) == sorted(scenes)
    orders = {tuple(t.scene for t in make_vr_trials(protocol, s)) for s in range(12)}
    assert len(orders) > 3                                            # seeded shuffles differ
    office_trial = next(t for t in first if t.scene == "office")
    assert office_trial.task_text.startswith("Count the number")      # the trial's own task
    assert len({t.seed for t in first}) == 4


@pytest.mark.parametrize("change, field", [
    ("[timing]\nfixation_s = 0.3", "timing"),
    ('kind = "free-viewing-vr"\ncolour = 1', "colour: unknown field"),
    ('scene = "room-b"\ntask_text = "Count the objects."', None),
])
def test_bad_protocol_files_name_the_field(tmp_path, change, field):
    text = PROTOCOL.format(max_trial_s=2.0)
    path = tmp_path / "bad.toml"
    (tmp_path / "gaze.tsv").write_text("t\tx\ty\n0\t1\t1\n0.01\t1\t1\n")
    if field == "timing":
        path.write_text(text.replace("min_trial_s = 0.5", "min_trial_s = 5.0"))
        with pytest.raises(ProtocolError, match="bad.toml: timing.min_trial_s"):
            load_free_viewing_protocol(path)
    elif field is not None:
        path.write_text(text.replace('kind = "free-viewing-vr"', change))
        with pytest.raises(ProtocolError, match="bad.toml: colour: unknown field"):
            load_free_viewing_protocol(path)
    else:
        path.write_text(text.replace('scene = "room-b"', 'scene = "no-such-room"'))
        with pytest.raises(ProtocolError, match=r"trials\[1\].scene: 'no-such-room'"):
            load_free_viewing_protocol(path)
    path.write_text(text.replace('file = "gaze.tsv"', 'file = "missing.tsv"'))
    with pytest.raises(ProtocolError, match="eye_tracker.file: missing.tsv not found"):
        load_free_viewing_protocol(path)
    path.write_text(text.replace("[instructions]", '[response]\nend_key = "escape"\n'
                                                   "[instructions]"))
    with pytest.raises(ProtocolError, match="response.end_key"):
        load_free_viewing_protocol(path)
    path.write_text(text.replace("radius = 0.3", "radius = -0.3"))
    with pytest.raises(ProtocolError, match="radius"):
        load_free_viewing_protocol(path)
    with pytest.raises(ConfigError, match="not a scene"):
        resolve_scene(load_free_viewing_protocol("free-viewing-vr"), "nowhere")


@pytest.mark.parametrize("old, new, field", [
    ('task_text = "Count the objects."', 'task_text = "Count\\u000Bthe objects."',
     r"trials\[1\].task_text may not contain U\+000B \(character 6 of 'Count\\x0bthe"),
    ('title = "two small rooms"', 'title = "two"\ntask_text = "Look\\u2028now"',
     r"bad.toml: task_text may not contain U\+2028"),
])
def test_protocol_text_no_tsv_cell_can_hold_is_refused_when_it_loads(tmp_path, old, new, field):
    """Text that a trial writes into a TSV cell is checked when the protocol loads: line
    breaks and tabs are fine (escaped when written), other control characters are refused."""
    _gaze_log(tmp_path / "gaze.tsv", duration_s=1.0)
    path = tmp_path / "bad.toml"
    text = PROTOCOL.format(max_trial_s=2.0)
    path.write_text(text.replace('task_text = "Count the objects."',
                                 'task_text = """Count\n\tthe objects\\\\."""'))
    assert load_free_viewing_protocol(path).trials[1].task_text == "Count\n\tthe objects\\."
    assert old in text
    path.write_text(text.replace(old, new))
    with pytest.raises(ProtocolError, match=field):
        load_free_viewing_protocol(path)


# -------------------------------------------------------------------------- a session


def test_a_free_viewing_session_under_xvfb(tmp_path, xvfb, helpers):
    protocol = _protocol(tmp_path)
    data = tmp_path / "data"
    journal = data / "sub-01" / "ses-1" / "sub-01_ses-1_task-vrtest_journal.jsonl"
    log = open(tmp_path / "impep.log", "w")
    process = subprocess.Popen(helpers.impep_command(
        "run", str(protocol), "--participant", "01", "--data", str(data), "--backend",
        "window"), env=xvfb.env, stdout=log, stderr=subprocess.STDOUT)

    def record(predicate, what, timeout=60.0):
        def found():
            assert process.poll() is None, (tmp_path / "impep.log").read_text()[-3000:]
            return next((r for r in helpers.journal_records(journal) if predicate(r)), None)

        return helpers.wait_for(found, timeout, what)

    try:
        record(lambda r: r.get("event") == "calibration", "calibration")
        time.sleep(0.3)
        xvfb.xdotool("key", "space")                               # instructions
        time.sleep(0.5)
        xvfb.xdotool("key", "space")                               # trial 1's task text
        record(lambda r: r.get("event") == "fixation-onset" and r["trial"] == 1, "trial 1")
        time.sleep(1.6)
        xvfb.xdotool("key", "space")                               # "ready to describe it"
        record(lambda r: r.get("event") == "done" and r["trial"] == 1, "trial 1 written")
        time.sleep(0.5)
        xvfb.xdotool("key", "space")                               # trial 2's task text
        record(lambda r: r.get("event") == "done" and r["trial"] == 2, "trial 2 written")
        time.sleep(0.5)                                            # (no key: the time limit)
        xvfb.xdotool("key", "space")                               # the end screen
        assert process.wait(30) == 0, (tmp_path / "impep.log").read_text()[-3000:]
    finally:
        if process.poll() is None:
            process.kill()

    beh_dir = data / "sub-01" / "ses-1" / "beh"
    stem = "sub-01_ses-1_task-vrtest"
    behs = [(beh_dir / f"{stem}_run-{n}_beh.tsv").read_text().splitlines() for n in (1, 2)]
    rows = [dict(zip(b[0].split("\t"), b[1].split("\t"), strict=True)) for b in behs]
    assert [r["ended_by"] for r in rows] == ["key", "time-limit"]
    assert [r["scene"] for r in rows] == ["room-a", "room-b"]
    assert float(rows[1]["scene_duration"]) == pytest.approx(2.0, abs=0.15)
    assert float(rows[0]["scene_duration"]) > 0.5                 # not before min_trial_s
    assert rows[1]["task_text"] == "Count the objects."
    for n, row in zip((1, 2), rows, strict=True):
        assert (data / "stimuli" / row["stim_file"]).exists()
        scene = json.loads((data / "stimuli" / row["stim_file"]).read_text())
        assert scene["name"] == row["scene"]
        with gzip.open(beh_dir / f"{stem}_run-{n}_recording-eye1_physio.tsv.gz", "rt") as f:
            gaze = np.array([[float(v) for v in line.split("\t")[:3]]
                             for line in f.read().splitlines()])
        # the replayed samples, re-timed on the run clock (0 at the fixation point)
        assert gaze[0, 0] >= 0.0 and np.all(np.diff(gaze[:, 0]) > 0)
        assert np.median(np.diff(gaze[:, 0])) == pytest.approx(0.004, rel=0.05)
        assert set(np.round(gaze[:, 2], 1)) == {383.5}
        assert int(row["gaze_samples"]) > 0.9 * float(row["scene_duration"]) / 0.004
        with gzip.open(beh_dir / f"{stem}_run-{n}_recording-eye1_physioevents.tsv.gz",
                       "rt") as f:
            events = [line.split("\t") for line in f.read().splitlines()]
        assert events[0][2] == "trial" and events[-1][2] == "trial"
        fixations = [e for e in events if e[2] == "fixation"]
        assert len(fixations) == int(row["fixations"]) >= 1
        xs = [float(e[3].split()[0][2:]) for e in fixations]
        assert all(min(abs(x - 511.5), abs(x - 1000.0)) < 5 for x in xs)
        # the viewpoint turned right (pan < 0) only while the gaze was beyond the dead zone
        with gzip.open(beh_dir / f"{stem}_run-{n}_recording-head_physio.tsv.gz", "rt") as f:
            head = np.array([[float("nan") if v == "n/a" else float(v)
                              for v in line.split("\t")] for line in f.read().splitlines()])
        pan, azimuth = head[:, 3], head[:, 9]
        steps = np.diff(pan)
        outside = np.abs(azimuth[1:]) > math.radians(8.0)
        assert np.all(np.abs(steps[~outside]) < 1e-9)
        assert np.all(steps[outside] <= 1e-12)                   # gaze right -> turn right
        if n == 2:
            assert pan.min() < -math.radians(3)                   # it did turn
        assert np.all(np.diff(head[:, 1]) > 0)                    # scene time advances
    records = helpers.journal_records(journal)
    assert [r["trial"] for r in records if r.get("event") == "done"] == [1, 2]
    assert any(r.get("event") == "finished" for r in records)

    validator = shutil.which("bids-validator-deno") or str(ROOT / ".venv" / "bin" /
                                                           "bids-validator-deno")
    if not Path(validator).exists():
        pytest.skip("bids-validator-deno is not installed (pip install -e .[dev])")
    out = subprocess.run([validator, "--format", "json", str(data)], capture_output=True,
                         text=True, timeout=300)
    issues = json.loads(out.stdout)["issues"]["issues"]
    errors = [(i["code"], i.get("location")) for i in issues if i["severity"] == "error"]
    assert errors == [], errors


# ------------------------------------------------------------ the shipped protocol file


def _shipped_copy(folder: Path) -> Path:
    """``protocols/free-viewing-vr.toml`` with only the room durations shortened (``[timing]``
    ``min_trial_s`` 5 -> 0.5 s and ``max_trial_s`` 180 -> 1.5 s: free viewing has no option
    that scales time); everything else -- the two-line task texts, the four rooms, the mouse
    as the eye tracker -- is the shipped file's."""
    text = (ROOT / "protocols" / "free-viewing-vr.toml").read_text()
    short = text.replace("min_trial_s = 5.0", "min_trial_s = 0.5").replace(
        "max_trial_s = 180.0", "max_trial_s = 1.5")
    assert short.count("_trial_s = ") == 2 and short != text
    path = folder / "free-viewing-vr.toml"
    path.write_text(short)
    return path


def _drive_session(process, journal, xvfb, helpers, log: Path, trials: list[int]) -> None:
    """Press SPACE at the instructions, before each of ``trials`` (their rooms end at the time
    limit) and at the end screen."""
    def record(predicate, what, timeout=90.0):
        def found():
            assert process.poll() is None, log.read_text()[-3000:]
            return next((r for r in helpers.journal_records(journal) if predicate(r)), None)

        return helpers.wait_for(found, timeout, what)

    record(lambda r: r.get("event") == "calibration", "calibration")
    time.sleep(0.3)
    xvfb.xdotool("key", "space")                                   # instructions
    for trial in trials:
        time.sleep(0.4)
        xvfb.xdotool("key", "space")                               # the trial's task text
        record(lambda r, n=trial: r.get("event") in ("done", "interrupted")
               and r.get("trial") == n, f"trial {trial} written")
    time.sleep(0.4)
    xvfb.xdotool("key", "space")                                   # the end screen


def test_the_shipped_free_viewing_protocol_runs_end_to_end_under_xvfb(tmp_path, xvfb, helpers):
    """The README's command (``impep run free-viewing-vr --participant 01 --data data``, the
    window backend, the mouse as the tracker) on the shipped file, durations shortened: every
    room is written, with its two-line task text read back exactly."""
    from impep.analysis.load import load_dataset

    protocol = _shipped_copy(tmp_path)
    shipped = load_free_viewing_protocol(protocol)
    data = tmp_path / "data"
    journal = data / "sub-01" / "ses-1" / "sub-01_ses-1_task-freeviewingvr_journal.jsonl"
    log = tmp_path / "impep.log"
    xvfb.xdotool("mousemove", "700", "300")                        # gaze right of centre
    with open(log, "w") as out:
        process = subprocess.Popen(helpers.impep_command(
            "run", str(protocol), "--participant", "01", "--data", str(data)), env=xvfb.env,
            stdout=out, stderr=subprocess.STDOUT)
        try:
            _drive_session(process, journal, xvfb, helpers, log, [1, 2, 3, 4])
            assert process.wait(60) == 0, log.read_text()[-3000:]
        finally:
            if process.poll() is None:
                process.kill()
    records = helpers.journal_records(journal)
    assert sorted(r["trial"] for r in records if r.get("event") == "done") == [1, 2, 3, 4]
    assert not any(r.get("event") == "interrupted" for r in records)
    assert records[-1]["event"] == "finished"
    viewing = load_dataset(data).viewing.sort_values("trial")
    expected = {t.scene: t.task_text for t in make_vr_trials(shipped, 0)}
    assert "\n" in expected["office"] and "\n" in expected["walker"]
    assert dict(zip(viewing["scene"], viewing["task_text"], strict=True)) == expected
    assert viewing["ended_by"].tolist() == ["time-limit"] * 4
    begin = next(r for r in records if r.get("event") == "begin")
    assert len(begin["plan_sha256"]) == len(begin["protocol_sha256"]) == 64
    # the finished session's files are checked on --resume: an edited trial list is refused
    plan_path = journal.with_name("sub-01_ses-1_task-freeviewingvr_trials.json")
    plan_path.write_text(plan_path.read_text().replace('"office"', '"walker"', 1))
    def recorded() -> dict:  # every file but the lock files (they hold the holder's pid)
        return {p: p.read_bytes() for p in data.rglob("*") if p.is_file() and p.suffix != ".lock"}

    before = recorded()
    again = subprocess.run(helpers.impep_command(
        "run", str(protocol), "--participant", "01", "--data", str(data), "--resume"),
        env=xvfb.env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 2, again.stdout + again.stderr
    assert "trials.json" in again.stderr and "Traceback" not in again.stderr
    assert recorded() == before
    beh = data / "sub-01" / "ses-1" / "beh"
    for run in (1, 2, 3, 4):
        for suffix in ("recording-eye1_physio", "recording-eye1_physioevents",
                       "recording-head_physio"):
            assert (beh / f"sub-01_ses-1_task-freeviewingvr_run-{run}_{suffix}.tsv.gz").exists()
