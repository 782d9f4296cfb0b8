"""Eye trackers (hardware.eyetrackers: mouse, log replay) and the BIDS eye-tracking writer
(experiments.presentation.eyetracking): samples, timing, invalid samples, file round trips,
crash recovery and the official validator (thesis sec. 6.2.1, Fig. 6.2)."""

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

from impep.experiments.data import DatasetWriter
from impep.experiments.presentation.eyetracking import (
    EYE_COLUMNS,
    FreeViewingRecorder,
    ScreenInfo,
    TrialRecord,
    detect_trial_fixations,
)
from impep.hardware.eyetrackers import (
    MouseEyeTracker,
    ReplayEyeTracker,
    load_gaze_log,
    x11_pointer,
)
from impep.hardware.interfaces import EyeTracker
from impep.models.errors import DataError, DeviceError
from impep.stimuli.display import Display

ROOT = Path(__file__).resolve().parents[3]


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def _write_log(path: Path, t, x, y, valid=None) -> Path:
    lines = ["timestamp\tx\ty\tpupil\tvalid"]
    for i, (a, b, c) in enumerate(zip(t, x, y, strict=True)):
        v = 1 if valid is None else int(valid[i])
        lines.append(f"{a:.6f}\t{b}\t{c}\t3.5\t{v}")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_mouse_tracker_samples_the_pointer_at_its_rate():
    positions = iter([(10.0, 20.0)] * 3 + [None] + [(2000.0, 5.0)] + [(30.0, 40.0)] * 1000)
    tracker = MouseEyeTracker(lambda: next(positions), rate_hz=200.0, screen_px=(1024, 768))
    assert isinstance(tracker, EyeTracker)
    with pytest.raises(DeviceError, match="not open"):
        tracker.read(0.0)
    tracker.open()
    time.sleep(0.25)
    samples = tracker.read(0.1)
    tracker.close()
    assert len(samples) >= 20
    assert [(s.x, s.y, s.valid) for s in samples[:3]] == [(10.0, 20.0, True)] * 3
    assert not samples[3].valid and math.isnan(samples[3].x)   # position unknown
    assert not samples[4].valid                                 # off the screen
    assert (samples[5].x, samples[5].y) == (30.0, 40.0)
    intervals = np.diff([s.t for s in samples])
    assert np.median(intervals) == pytest.approx(1 / 200.0, rel=0.3)
    assert tracker.stats.samples >= len(samples)


def test_mouse_tracker_reports_a_failing_pointer():
    def broken():
        raise DeviceError("no pointer", device="mouse")

    with pytest.raises(DeviceError, match="no pointer"):
        MouseEyeTracker(broken).open()


def test_mouse_tracker_reads_the_x11_pointer(xvfb):
    xvfb.xdotool("mousemove", "300", "200")
    tracker = MouseEyeTracker(x11_pointer(xvfb.name), rate_hz=100.0, screen_px=(1024, 768))
    tracker.open()
    try:
        time.sleep(0.1)
        first = tracker.read(0.5)
        xvfb.xdotool("mousemove", "700", "500")
        time.sleep(0.15)
        later = tracker.read(0.5)
    finally:
        tracker.close()
    assert (first[0].x, first[0].y) == (300.0, 200.0)
    assert (later[-1].x, later[-1].y) == (700.0, 500.0)


def test_replay_is_real_time_on_the_clock(tmp_path):
    t = np.arange(0.0, 1.0, 0.004)
    path = _write_log(tmp_path / "g.tsv", t + 55.0, np.full(t.size, 100.0), t * 10,
                      valid=t < 0.5)
    clock = FakeClock()
    tracker = ReplayEyeTracker(path, clock=clock)
    assert tracker.rate_hz == pytest.approx(250.0)
    tracker.open()
    first = tracker.read(0.0)
    assert len(first) == 1 and first[0].t == 100.0 and first[0].pupil == 3.5
    clock.t += 0.1 + 1e-9                                   # 100 ms later: 25 more samples
    batch = tracker.read(0.0)
    assert len(batch) == 25 and batch[-1].t == pytest.approx(100.1)
    clock.t += 0.6
    rest = tracker.read(0.0)
    assert all(s.valid for s in rest if s.t < 100.5 - 1e-9)
    assert not any(s.valid for s in rest if s.t >= 100.5 - 1e-9)  # invalid stays invalid
    clock.t += 5.0
    tracker.read(0.0)
    assert tracker.exhausted and tracker.read(0.0) == []


def test_replay_loops_and_reads_bids_recordings(tmp_path):
    # a BIDS physio file as the free-viewing writer makes it (header-less, with its sidecar)
    t = np.arange(0.0, 0.1, 0.01)
    rows = "".join(f"{a:.6f}\t{b:.1f}\tn/a\tn/a\n" for a, b in zip(t, t * 100, strict=True))
    physio = tmp_path / "sub-01_task-x_recording-eye1_physio.tsv.gz"
    physio.write_bytes(gzip.compress(rows.encode()))
    physio.with_name(physio.name.replace(".tsv.gz", ".json")).write_text(json.dumps(
        {"Columns": [c.name for c in EYE_COLUMNS], "SamplingFrequency": 100.0,
         "RecordedEye": "left"}))
    log = load_gaze_log(physio)
    assert log.recorded_eye == "left" and log.sampling_hz == 100.0 and not log.valid.any()
    tracker = ReplayEyeTracker(log, realtime=False, loop=True, chunk=15)
    tracker.open()
    samples = tracker.read(0.0)
    assert len(samples) == 15 and samples[10].t == pytest.approx(samples[0].t + 0.1)


def test_gaze_logs_with_problems_name_the_file_and_line(tmp_path):
    with pytest.raises(DataError, match="not found"):
        load_gaze_log(tmp_path / "missing.tsv")
    (tmp_path / "a.csv").write_text("time,x\n0,1\n")
    with pytest.raises(DataError, match="y_coordinate"):
        load_gaze_log(tmp_path / "a.csv")
    (tmp_path / "b.csv").write_text("t,x,y\n0,1,2\n0.1,oops,2\n")
    with pytest.raises(DataError, match=r"b\.csv:3: .*oops"):
        load_gaze_log(tmp_path / "b.csv")
    (tmp_path / "c.csv").write_text("t,x,y\n1,1,2\n0.5,1,2\n")
    with pytest.raises(DataError, match="non-decreasing"):
        load_gaze_log(tmp_path / "c.csv")


# -------------------------------------------------------------------------- the writer


def _record(trial: int, run: int, start: float, *, x_right: bool,
            stim_file: str = "free-viewing-vr/office-f97af0fb6c.json") -> TrialRecord:
    t = start + np.arange(0.0, 2.0, 0.01)
    x = np.where(t - start < 1.0, 512.0, 900.0 if x_right else 100.0)
    y = np.full(t.size, 384.0)
    x[50:53] = np.nan                                          # a blink
    gaze = np.column_stack([t, x, y, np.full(t.size, np.nan)])
    frames = start + np.arange(0.0, 2.0, 1 / 30)
    head = np.column_stack([frames, frames - start, np.full(frames.size, trial),
                            np.linspace(0, -0.2, frames.size), np.zeros((frames.size, 2)),
                            np.tile([0.0, 1.45, 0.0], (frames.size, 1)),
                            np.zeros((frames.size, 2))])
    screen = ScreenInfo.from_display(Display.preset("thesis-crt"))
    return TrialRecord(trial=trial, attempt=1, run=run, scene="office",
                       stim_file=stim_file, fixation_onset=start - 0.5,
                       scene_onset=start, scene_end=start + 2.0, ended_by="key", key="space",
                       gaze=gaze, head=head,
                       fixations=detect_trial_fixations(gaze, screen.pixels_per_degree),
                       frame_stats={"frames": frames.size, "frame_interval_mean": 1 / 30,
                                    "frame_interval_sd": 0.0, "dropped_frames": 0},
                       task_text="Look", seed=7)


def _recorder(root: Path) -> FreeViewingRecorder:
    dataset = DatasetWriter(root)
    dataset.ensure()
    dataset.add_participant("01")
    recorder = FreeViewingRecorder(dataset, "01", "1", "freeview")
    recorder.session.folder.mkdir(parents=True, exist_ok=True)
    recorder.session.plan_path.write_text("{}")
    recorder.session.note({"event": "begin", "n_trials": 2})  # as run_free_viewing journals it
    recorder.write_sidecars(screen=ScreenInfo.from_display(Display.preset("thesis-crt")),
                            tracker={"rate_hz": 100.0, "recorded_eye": "cyclopean"},
                            render_rate_hz=30.0, task={"task": "freeview", "title": "t"})
    scene = recorder.save_scene("office", {"name": "office"})
    assert (root / "stimuli" / scene).exists()
    assert scene == "free-viewing-vr/office-f97af0fb6c.json"   # named by its content
    return recorder


def test_fixations_of_a_trial():
    record = _record(1, 1, 10.0, x_right=True)
    fixations = record.fixations
    assert len(fixations) >= 2                         # centre, then the right (blink splits)
    assert fixations[0]["x"] == pytest.approx(512.0) and fixations[-1]["x"] == pytest.approx(900)
    assert all(10.0 <= f["onset"] < 12.0 for f in fixations)


def test_trials_round_trip_and_an_interrupted_one_is_removed(tmp_path):
    recorder = _recorder(tmp_path)
    first = _record(1, 1, 0.5, x_right=True)
    recorder.write_trial(first)
    # trial 2 dies while its files are written: one of them exists, nothing is committed
    partial = recorder.run_file(2, "recording-eye1_physio.tsv.gz")
    partial.write_bytes(gzip.compress(b"0.1\t1\t1\tn/a\n"))
    (recorder.run_file(2, "events.tsv")).write_text("onset\tduration\n")
    recorder.session.start_trial(2, 1, run=2)
    state = recorder.recover()
    assert state.done == {1: 1} and [r["trial"] for r in state.interrupted] == [2]
    assert not partial.exists() and not recorder.run_file(2, "events.tsv").exists()
    recorder.write_trial(_record(2, 2, 0.5, x_right=False))   # its next attempt
    eye = recorder.run_file(1, "recording-eye1_physio.tsv.gz")
    with gzip.open(eye, "rt") as handle:
        rows = [line.split("\t") for line in handle.read().splitlines()]
    assert len(rows) == first.gaze.shape[0] and len(rows[0]) == 4
    assert rows[50][1] == "n/a" and rows[0][3] == "n/a"        # blink, no pupil
    assert float(rows[0][0]) == pytest.approx(0.5)
    events = gzip.open(recorder.run_file(1, "recording-eye1_physioevents.tsv.gz"),
                       "rt").read().splitlines()
    kinds = [line.split("\t")[2] for line in events]
    assert kinds[0] == "trial" and kinds[-1] == "trial" and "fixation" in kinds
    beh = (recorder.run_file(2, "beh.tsv")).read_text().splitlines()
    assert beh[0].startswith("trial\trun\tattempt") and len(beh) == 2
    # a committed file changed behind impep's back is refused: longer, or the same length
    committed = eye.read_bytes()
    with open(eye, "ab") as handle:
        handle.write(b"x")
    with pytest.raises(DataError, match="changed outside impep"):
        recorder.recover()
    eye.write_bytes(committed[:-1] + bytes([committed[-1] ^ 1]))
    with pytest.raises(DataError, match="content is not what impep committed"):
        recorder.recover()
    eye.write_bytes(committed)
    recorder.recover()


def test_gaze_files_beside_a_missing_journal_are_never_deleted(tmp_path):
    recorder = _recorder(tmp_path)
    recorder.write_trial(_record(1, 1, 0.5, x_right=True))
    recorder.session.journal_path.unlink()
    files = {p: p.read_bytes() for p in recorder.beh_folder.glob("*_run-*")}
    assert any(p.name.endswith(".tsv.gz") for p in files)
    with pytest.raises(DataError, match="journal"):
        recorder.recover()
    assert {p: p.read_bytes() for p in recorder.beh_folder.glob("*_run-*")} == files
    # a gaze file of a run no journalled attempt wrote is not deleted either
    other = _recorder(tmp_path / "other")
    other.write_trial(_record(1, 1, 0.5, x_right=True))
    stray = other.run_file(3, "recording-eye1_physio.tsv.gz")
    stray.write_bytes(gzip.compress(b"0.1\t1\t1\tn/a\n"))
    with pytest.raises(DataError, match="no committed trial of this session wrote this file"):
        other.recover()
    assert stray.exists()


@pytest.mark.skipif(not (ROOT / ".venv" / "bin" / "bids-validator-deno").exists()
                    and shutil.which("bids-validator-deno") is None,
                    reason="bids-validator-deno is not installed (pip install -e .[dev])")
def test_the_files_pass_the_official_bids_validator(tmp_path):
    recorder = _recorder(tmp_path)
    recorder.write_trial(_record(1, 1, 0.5, x_right=True))
    recorder.write_trial(_record(2, 2, 0.5, x_right=False))
    validator = shutil.which("bids-validator-deno") or str(ROOT / ".venv" / "bin" /
                                                           "bids-validator-deno")
    out = subprocess.run([validator, "--format", "json", str(tmp_path)], capture_output=True,
                         text=True, timeout=300)
    report = json.loads(out.stdout)
    issues = report["issues"]["issues"]
    errors = [(i["code"], i.get("location"), i.get("issue_message")) for i in issues
              if i["severity"] == "error"]
    assert errors == [], errors
    codes = {i["code"] for i in issues}
    assert "SIDECAR_KEY_REQUIRED" not in codes and "TSV_ADDITIONAL_COLUMNS_UNDEFINED" not in codes
