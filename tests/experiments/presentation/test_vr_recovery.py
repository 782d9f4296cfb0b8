"""A failure while a finished free-viewing trial is written never loses what it recorded: the raw
recording is kept (atomically, named in the journal) before anything is formatted, and
``recover`` (``impep run ... --resume``) writes it byte for byte as the trial would have."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

import impep.experiments.presentation.eyetracking as eyetracking
from impep.analysis.schema import VIEWING_BEH_COLUMNS, read_table
from impep.experiments.data import DatasetWriter, read_journal
from impep.experiments.presentation.eyetracking import (
    FreeViewingRecorder,
    ScreenInfo,
    TrialRecord,
    format_trial,
    load_raw_recording,
    raw_recording_bytes,
)
from impep.models.errors import DataError
from impep.stimuli.display import Display

TASK_TEXT = ("Look at the following scene; you must be able to describe it in detail when "
             "you're\nfinished.\tPress SPACE (C:\\rooms\\new) when you are ready.")


def _record(trial: int = 1, attempt: int = 1) -> TrialRecord:
    """A trial's recording with awkward values: NaN gaze, a NumPy int, multi-line task text."""
    rng = np.random.default_rng(trial)
    t = np.sort(rng.uniform(0.0, 2.5, 300))
    gaze = np.column_stack([t, rng.uniform(0, 1024, t.size), rng.uniform(0, 768, t.size),
                            np.full(t.size, np.nan)])
    gaze[40:45, 1:3] = np.nan                                  # a blink
    frames = 0.5 + np.arange(0.0, 2.0, 1 / 30)
    head = np.column_stack([frames, frames - 0.5, np.full(frames.size, trial),
                            rng.normal(0, 0.1, (frames.size, 3)),
                            np.tile([0.0, 1.2, 0.0], (frames.size, 1)),
                            rng.normal(0, 0.2, (frames.size, 2))])
    fixations = [{"onset": 0.6 + 0.3 * k + 1e-7 * k, "duration": 0.25, "x": 512.0 / 3 + k,
                  "y": 384.0, "dispersion_deg": 0.123456789} for k in range(4)]
    return TrialRecord(trial=trial, attempt=attempt, run=trial, scene="office",
                       stim_file="free-viewing-vr/office-f97af0fb6c.json", fixation_onset=0.0,
                       scene_onset=0.5, scene_end=2.5, ended_by="key", key="space", gaze=gaze,
                       head=head, fixations=fixations,
                       frame_stats={"frames": np.int64(frames.size),
                                    "frame_interval_mean": 1 / 30,
                                    "frame_interval_sd": None, "dropped_frames": np.int64(1)},
                       task_text=TASK_TEXT, seed=2**40 + trial)


def _recorder(root) -> FreeViewingRecorder:
    dataset = DatasetWriter(root)
    dataset.ensure()
    recorder = FreeViewingRecorder(dataset, "01", "1", "freeview")
    recorder.session.folder.mkdir(parents=True, exist_ok=True)
    recorder.session.plan_path.write_text("{}")
    recorder.session.note({"event": "begin", "n_trials": 2})
    recorder.write_sidecars(screen=ScreenInfo.from_display(Display.preset("thesis-crt")),
                            tracker={"rate_hz": 100.0, "recorded_eye": "cyclopean"},
                            render_rate_hz=30.0, task={"task": "freeview", "title": "t"})
    return recorder


def _fail_once(monkeypatch) -> list[int]:
    """Make the TSV row formatter of the free-viewing writer raise on its first call."""
    calls: list[int] = []
    real = eyetracking.format_row

    def flaky(columns, row):
        calls.append(1)
        if len(calls) == 1:
            raise OSError("simulated failure while formatting")
        return real(columns, row)

    monkeypatch.setattr(eyetracking, "format_row", flaky)
    return calls


def _run_files(recorder: FreeViewingRecorder, run: int) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(recorder.beh_folder.glob(f"*_run-{run}_*"))}


def test_a_multi_line_task_text_is_written_and_read_back_exactly(tmp_path):
    recorder = _recorder(tmp_path)
    recorder.session.start_trial(1, 1, run=1)
    recorder.write_trial(_record())                      # refused before: "tabs or newlines"
    beh = recorder.run_file(1, "beh.tsv")
    assert len(beh.read_text().splitlines()) == 2        # one header, one row
    assert read_table(beh, VIEWING_BEH_COLUMNS)["task_text"].tolist() == [TASK_TEXT]
    from impep.analysis.load import load_dataset

    viewing = load_dataset(tmp_path, strict=False).viewing
    assert viewing["task_text"].tolist() == [TASK_TEXT]
    assert not list(recorder.session.folder.glob("*_rawrecording.npz"))  # removed once done


def test_the_raw_recording_round_trips_exactly(tmp_path):
    record = _record()
    path = tmp_path / "x_rawrecording.npz"
    path.write_bytes(raw_recording_bytes(record))
    back = load_raw_recording(path)
    assert np.array_equal(back.gaze, record.gaze, equal_nan=True)
    assert np.array_equal(back.head, record.head)
    assert back.fixations == record.fixations and back.task_text == TASK_TEXT
    assert format_trial(back) == format_trial(record)


def test_a_failed_write_keeps_the_recording_and_recover_writes_it_byte_for_byte(
        tmp_path, monkeypatch):
    record = _record()
    expected = _recorder(tmp_path / "expected")              # the same trial written normally
    expected.session.start_trial(1, 1, run=1)
    expected.write_trial(record)
    recorder = _recorder(tmp_path / "data")
    recorder.session.start_trial(1, 1, run=1)
    calls = _fail_once(monkeypatch)
    with pytest.raises(DataError, match=r"writing trial 1 failed \(OSError: simulated .*kept in "
                                        r"sub-01_ses-1_task-freeview_trial-1_attempt-1_raw"):
        recorder.write_trial(record)
    assert calls == [1]
    recorder.session.mark_interrupted(1, 1, "DataError: writing trial 1 failed")  # as the runner
    assert _run_files(recorder, 1) == {}                     # nothing formatted was written
    raw = recorder.raw_recording_path(1, 1)
    records = read_journal(recorder.session.journal_path)[0]
    kept = [r for r in records if r.get("event") == "recorded"]
    assert kept == [{**kept[0], "trial": 1, "attempt": 1, "run": 1,
                     "file": recorder.session.relative(raw),
                     "sha256": hashlib.sha256(raw.read_bytes()).hexdigest()}]
    back = load_raw_recording(raw)
    assert np.array_equal(back.gaze, record.gaze, equal_nan=True)
    assert np.array_equal(back.head, record.head)

    state = FreeViewingRecorder(recorder.dataset, "01", "1", "freeview").recover()  # --resume
    assert state.done == {1: 1}
    written = _run_files(recorder, 1)
    assert written == _run_files(expected, 1) and len(written) == 5  # byte for byte
    assert not raw.exists()
    done = [r for r in read_journal(recorder.session.journal_path)[0]
            if r.get("event") == "done"]
    assert [(d["trial"], d["attempt"], d["from"]) for d in done] == \
        [(1, 1, recorder.session.relative(raw))]
    # a second recovery finds nothing left to write
    assert FreeViewingRecorder(recorder.dataset, "01", "1", "freeview").recover().done == {1: 1}
    assert len([r for r in read_journal(recorder.session.journal_path)[0]
                if r.get("event") == "done"]) == 1


def test_a_process_killed_after_the_trial_ended_loses_nothing(tmp_path, monkeypatch):
    """The raw recording is kept and journalled, then the process dies before the run files
    exist (here: the write of the first one never returns)."""
    recorder = _recorder(tmp_path)
    recorder.session.start_trial(1, 1, run=1)

    def killed(*args, **kwargs):
        raise SystemExit("killed")                           # not an Exception: not wrapped

    monkeypatch.setattr(eyetracking, "_atomic_write_bytes", killed)
    with pytest.raises(SystemExit):
        recorder.write_trial(_record())
    monkeypatch.undo()
    state = FreeViewingRecorder(recorder.dataset, "01", "1", "freeview").recover()
    assert state.done == {1: 1} and [i["trial"] for i in state.interrupted] == [1]
    assert read_table(recorder.run_file(1, "beh.tsv"), VIEWING_BEH_COLUMNS)["task_text"][0] \
        == TASK_TEXT


def test_a_changed_or_missing_kept_recording_is_refused_and_nothing_changes(tmp_path,
                                                                            monkeypatch):
    recorder = _recorder(tmp_path)
    recorder.session.start_trial(1, 1, run=1)
    _fail_once(monkeypatch)
    with pytest.raises(DataError):
        recorder.write_trial(_record())
    monkeypatch.undo()
    raw = recorder.raw_recording_path(1, 1)
    kept = raw.read_bytes()
    journal = recorder.session.journal_path.read_bytes()
    raw.write_bytes(kept[:-1] + bytes([kept[-1] ^ 1]))
    with pytest.raises(DataError, match="not what impep kept"):
        recorder.recover()
    raw.unlink()
    with pytest.raises(DataError, match="was recorded and kept in this file, but it is missing"):
        recorder.recover()
    assert recorder.session.journal_path.read_bytes() == journal
    assert _run_files(recorder, 1) == {}
    raw.write_bytes(kept)
    assert recorder.recover().done == {1: 1}
    last = read_journal(recorder.session.journal_path)[0][-1]
    assert last["event"] == "done" and last["trial"] == 1


# ------------------------------------------------- the same through `impep run ... --resume`

#: ``impep run`` with the free-viewing writer's row formatter failing once; before the error
#: leaves, the files the trial would have written are saved to ``argv[1]`` for comparison.
_FAILING_RUN = """\
import sys, pathlib
import impep.experiments.presentation.eyetracking as et
from impep.experiments.cli import main

expected, real_format_row, real_write = pathlib.Path(sys.argv[1]), et.format_row, \\
    et.FreeViewingRecorder.write_trial
calls = []

def flaky(columns, row):
    calls.append(1)
    if len(calls) == 1:
        raise OSError("simulated failure while formatting")
    return real_format_row(columns, row)

def write_trial(self, record):
    try:
        return real_write(self, record)
    except Exception:
        for key, data in et.format_trial(record).items():
            (expected / key).write_bytes(data)
        raise

et.format_row, et.FreeViewingRecorder.write_trial = flaky, write_trial
sys.exit(main(sys.argv[2:]))
"""


def test_resume_writes_the_room_whose_write_failed(tmp_path, xvfb, helpers):
    """The shipped protocol reduced to its office room (durations shortened): the write at the
    room's end fails once; the run stops with one line, the journal says ``interrupted`` and
    names the kept recording, and ``impep run ... --resume`` writes the room's five files byte
    for byte as the trial would have, then finishes the session."""
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parents[3]
    text = (root / "protocols" / "free-viewing-vr.toml").read_text()
    for scene in ("cocktail-party", "walker", "session-1"):
        text = text.replace(f'[[trials]]\nscene = "{scene}"\n\n', "")
    text = text.replace("min_trial_s = 5.0", "min_trial_s = 0.5").replace(
        "max_trial_s = 180.0", "max_trial_s = 1.0")
    assert text.count("[[trials]]") == 1
    protocol = tmp_path / "free-viewing-vr.toml"
    protocol.write_text(text)
    expected = tmp_path / "expected"
    expected.mkdir()
    data = tmp_path / "data"
    args = ["run", str(protocol), "--participant", "01", "--data", str(data)]
    session = data / "sub-01" / "ses-1"
    journal = session / "sub-01_ses-1_task-freeviewingvr_journal.jsonl"
    log = tmp_path / "impep.log"
    with open(log, "w") as out:
        process = subprocess.Popen([sys.executable, "-c", _FAILING_RUN, str(expected), *args],
                                   env=xvfb.env, stdout=out, stderr=subprocess.STDOUT)
        try:
            helpers.wait_for(lambda: any(r.get("event") == "calibration"
                                         for r in helpers.journal_records(journal))
                             or process.poll() is not None, 90, "calibration")
            time.sleep(0.3)
            xvfb.xdotool("key", "space")                           # instructions
            time.sleep(0.4)
            xvfb.xdotool("key", "space")                           # the room's task text
            status = process.wait(90)
        finally:
            if process.poll() is None:
                process.kill()
    output = log.read_text()
    assert status == 2, output[-3000:]
    assert "Traceback" not in output and "writing trial 1 failed" in output
    records = helpers.journal_records(journal)
    interrupted = [r for r in records if r.get("event") == "interrupted"]
    assert len(interrupted) == 1 and "rawrecording.npz" in interrupted[0]["reason"]
    raw = [r["file"] for r in records if r.get("event") == "recorded"]
    assert len(raw) == 1 and (data / raw[0]).exists()
    assert not list((session / "beh").glob("*_run-1_*"))
    assert {p.name for p in expected.iterdir()} == {"beh", "eye", "eyeevents", "events",
                                                     "head"}

    resumed = subprocess.run(helpers.impep_command(*args, "--resume"), env=xvfb.env,
                             capture_output=True, text=True, timeout=120)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    beh = session / "beh"
    names = {"events": "events.tsv", "beh": "beh.tsv", "eye": "recording-eye1_physio.tsv.gz",
             "eyeevents": "recording-eye1_physioevents.tsv.gz",
             "head": "recording-head_physio.tsv.gz"}
    for key, suffix in names.items():
        written = (beh / f"sub-01_ses-1_task-freeviewingvr_run-1_{suffix}").read_bytes()
        assert written == (expected / key).read_bytes(), key
    assert not (data / raw[0]).exists()
    records = helpers.journal_records(journal)
    assert [(r["trial"], r["attempt"], r["from"]) for r in records
            if r.get("event") == "done"] == [(1, 1, raw[0])]
    assert records[-1]["event"] == "finished"
    assert (session / "sub-01_ses-1_task-freeviewingvr_summary.json").exists()
    office = read_table(beh / "sub-01_ses-1_task-freeviewingvr_run-1_beh.tsv",
                        VIEWING_BEH_COLUMNS)
    assert office["task_text"][0].startswith("Count the number of different individual "
                                             "objects, people and animals that you find\nin")
