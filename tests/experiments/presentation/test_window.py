"""The ``window`` backend under Xvfb with keys injected by xdotool: the recorded time line
matches the injected presses within one frame; frame schedule, key repeat, focus loss, Escape
pause/quit and resume (thesis Fig. 3.3, sec. 3.2.2)."""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pandas as pd
import pytest

from analysis.schema import BEH_COLUMNS, EVENTS_COLUMNS, read_table
from experiments.presentation.timing import frame_statistics
from experiments.responses import ResponseTimeline


@pytest.fixture(autouse=True)
def _helpers(helpers):
    global impep_command, journal_records, wait_for, write_protocol
    impep_command, journal_records = helpers.impep_command, helpers.journal_records
    wait_for, write_protocol = helpers.wait_for, helpers.write_protocol


def _session(tmp_path, protocol, x11, *extra):
    log = open(tmp_path / "impep.log", "a")
    process = subprocess.Popen(impep_command("run", str(protocol), "--backend", "window",
                                             "--participant", "01", "--data",
                                             str(tmp_path / "data"), "--no-progress", *extra),
                               env=x11.env, stdout=log, stderr=subprocess.STDOUT)
    return process


def _journal(tmp_path, task):
    return tmp_path / "data" / "sub-01" / "ses-1" / f"sub-01_ses-1_task-{task}_journal.jsonl"


def _wait_record(journal, predicate, what, timeout=60.0, process=None):
    def found():
        if process is not None and process.poll() is not None:
            raise AssertionError(f"impep exited ({process.returncode}) while waiting for {what}")
        return next((r for r in journal_records(journal) if predicate(r)), None)

    return wait_for(found, timeout, what)


class Injector:
    """Key presses through xdotool, each bracketed by monotonic times."""

    def __init__(self, x11):
        self.x11 = x11
        self.events: list[tuple[float, float, str, bool]] = []

    def key(self, key: str, down: bool) -> None:
        before, after = self.x11.xdotool("keydown" if down else "keyup", key)
        self.events.append((before, after, key, down))

    def focus(self, window: int) -> tuple[float, float]:
        return self.x11.focus(window)


def _recorded_timeline(tmp_path, task, trial):
    beh_path = tmp_path / "data" / "sub-01" / "ses-1" / "beh" / \
        f"sub-01_ses-1_task-{task}_run-1_beh.tsv"
    events_path = beh_path.with_name(beh_path.name.replace("_beh", "_events"))
    beh = read_table(beh_path, BEH_COLUMNS)
    events = read_table(events_path, EVENTS_COLUMNS)
    row = beh[beh.trial == trial].iloc[0]
    onset = float(row.stimulus_onset)
    responses = events[(events.trial == trial) & (events.trial_type == "response")]
    intervals = [(float(r.onset) - onset, float(r.onset) - onset + float(r.duration),
                  str(r.response)) for r in responses.itertuples()]
    return ResponseTimeline.from_intervals(intervals, float(row.stimulus_duration)), row


def _compare(recorded: ResponseTimeline, expected: ResponseTimeline, tolerance: float) -> None:
    assert [i.state for i in recorded.intervals] == [i.state for i in expected.intervals], (
        recorded.intervals, expected.intervals)
    for got, want in zip(recorded.intervals, expected.intervals, strict=True):
        assert abs(got.start_s - want.start_s) <= tolerance, (got, want)
        assert abs(got.end_s - want.end_s) <= tolerance, (got, want)


def test_time_line_matches_injected_keys_within_one_frame(tmp_path, xvfb):
    protocol = write_protocol(tmp_path, name="window-keys", display="crt-62.5hz",
                              fixation_s=0.5, stimulus_s=4.0)
    task = "windowkeys"
    journal = _journal(tmp_path, task)
    process = _session(tmp_path, protocol, xvfb)
    try:
        calibration = _wait_record(journal, lambda r: r.get("event") == "calibration",
                                   "calibration", process=process)
        window = xvfb.window_id()
        time.sleep(0.3)
        xvfb.xdotool("key", "space")                       # past the instructions
        inject = {1: Injector(xvfb), 2: Injector(xvfb)}
        focus_lost: tuple[float, float] | None = None
        for trial in (1, 2):
            _wait_record(journal, lambda r, n=trial: r.get("event") == "fixation-onset"
                         and r.get("trial") == n, f"trial {trial}", process=process)
            time.sleep(0.7)                                # the 0.5 s fixation
            keys = inject[trial]
            if trial == 1:
                keys.key("q", True)
                time.sleep(0.9)                            # longer than the repeat delay
                keys.key("q", False)
                time.sleep(0.3)
                keys.key("p", True)
                time.sleep(0.3)
                keys.key("q", True)                        # both keys held
                time.sleep(0.4)
                keys.key("p", False)
                time.sleep(0.3)
                keys.key("q", False)
            else:
                keys.key("p", True)
                time.sleep(0.4)
                focus_lost = keys.focus(0)                 # nobody has the focus
                time.sleep(0.3)
                keys.key("p", False)                       # never reaches the window
                time.sleep(0.2)
                keys.focus(window)
                time.sleep(0.3)
                keys.key("q", True)
                time.sleep(0.5)
                keys.key("q", False)
            _wait_record(journal, lambda r, n=trial: r.get("event") == "done"
                         and r.get("trial") == n, f"trial {trial} written", process=process)
        time.sleep(0.3)
        xvfb.xdotool("key", "space")                       # the end screen
        assert process.wait(30) == 0, (tmp_path / "impep.log").read_text()[-3000:]
    finally:
        if process.poll() is None:
            process.kill()
    measured = calibration["result"]["measured"]
    assert measured["key_clock"] == "x-server"
    assert measured["grey_levels_exact"] is True          # all 256 levels reach the screen
    assert measured["pacing"] == "software" and measured["vsync_effective"] is False
    notes = {r["trial"]: r for r in journal_records(journal) if r.get("event") == "presentation"}
    period = 1.0 / 62.5
    for trial in (1, 2):
        note = notes[trial]
        # 31.25 frames/s on 62.5 Hz: each frame held 2 refreshes; 4 s = 250 refreshes; a late
        # flip skips the refreshes it missed, so the stimulus ends on time
        assert note["refreshes_per_frame"] == 2 and note["n_refreshes"] == 250
        flips = note["stimulus_onset"] + np.asarray(note["flips_us"]) * 1e-6
        stats = frame_statistics(flips, period)
        # (timings are those of a shared, busy machine under Xvfb: only coarse bounds here;
        # impep bench presentation reports them)
        assert 125 <= len(flips) <= 251
        assert flips[-1] - flips[0] == pytest.approx(4.0, abs=0.1)
        recorded, row = _recorded_timeline(tmp_path, task, trial)
        # the trial row: measured refresh intervals, dropped frames and their flag
        assert row.dropped_frames == stats.dropped
        assert row.frame_interval_mean == pytest.approx(stats.mean_s, abs=3e-6)
        assert row.frame_interval_sd == pytest.approx(stats.sd_s, abs=3e-6)
        assert row.frame_interval_max == pytest.approx(stats.max_s, abs=3e-6)
        assert row.frame_timing == ("flagged" if stats.dropped > 0 else "ok")
        assert row.focus_losses == (1 if trial == 2 else 0)
        assert pd.isna(row.audio_onset_offset)                 # no sound in this protocol
        # the expected time line from the injected presses (bracket midpoints) on the
        # recorded stimulus onset; the keys released by the focus loss end at the loss
        events = [((a + b) / 2, key, down) for a, b, key, down in inject[trial].events]
        slack = max(b - a for a, b, _, _ in inject[trial].events) / 2
        if trial == 2:
            events = [e for e in events if not (e[1] == "p" and not e[2])]
            events.append(((focus_lost[0] + focus_lost[1]) / 2, "p", False))
            events.sort()
        expected = ResponseTimeline.from_key_events(events, 4.0, onset_s=note["stimulus_onset"])
        _compare(recorded, expected, tolerance=period + slack + 0.002)
        assert recorded.intervals[0].state == "none"      # the presses fell in the stimulus
    keys_1 = notes[1]["keys"]
    q_downs = [k for k in keys_1 if k[1] == "q" and k[2] == 1]
    assert len(q_downs) > 2                               # auto-repeat arrived and was kept
    assert _recorded_timeline(tmp_path, task, 1)[1].key_repeats == len(q_downs) - 2
    assert any(i.state == "both" for i in _recorded_timeline(tmp_path, task, 1)[0].intervals)
    assert [f[1] for f in notes[2]["focus"]] == [0, 1]    # lost, then regained


def test_escape_pauses_repeats_quits_and_the_session_resumes(tmp_path, xvfb):
    # the thesis CRT: 125 Hz, each 31.25 frames/s frame held 4 refreshes
    protocol = write_protocol(tmp_path, name="window-escape", display="thesis-crt",
                              fixation_s=0.5, stimulus_s=2.0)
    task = "windowescape"
    journal = _journal(tmp_path, task)
    process = _session(tmp_path, protocol, xvfb)
    try:
        _wait_record(journal, lambda r: r.get("event") == "calibration", "calibration",
                     process=process)
        time.sleep(0.3)
        xvfb.xdotool("key", "space")
        _wait_record(journal, lambda r: r.get("event") == "fixation-onset", "trial 1",
                     process=process)
        time.sleep(1.0)
        xvfb.xdotool("key", "Escape")                      # pause ...
        _wait_record(journal, lambda r: r.get("event") == "presentation-aborted",
                     "the abandoned trial", process=process)
        time.sleep(0.3)
        xvfb.xdotool("key", "space")                       # ... and repeat the trial
        time.sleep(1.0)
        xvfb.xdotool("key", "Escape")                      # pause again ...
        wait_for(lambda: sum(r.get("event") == "presentation-aborted"
                             for r in journal_records(journal)) == 2, 20, "second pause")
        time.sleep(0.3)
        xvfb.xdotool("key", "Escape")                      # ... and confirm quitting
        assert process.wait(30) == 2
    finally:
        if process.poll() is None:
            process.kill()
    assert "quit with Escape" in (tmp_path / "impep.log").read_text()
    records = journal_records(journal)
    assert [r["trial"] for r in records if r.get("event") == "interrupted"] == [1]
    assert not any(r.get("event") == "done" for r in records)
    process = _session(tmp_path, protocol, xvfb, "--resume")
    try:
        wait_for(lambda: sum(r.get("event") == "calibration"
                             for r in journal_records(journal)) == 2, 60, "calibration")
        time.sleep(0.3)
        xvfb.xdotool("key", "space")
        _wait_record(journal, lambda r: r.get("event") == "done" and r.get("trial") == 2,
                     "trial 2 written", process=process)
        time.sleep(0.3)
        xvfb.xdotool("key", "space")
        assert process.wait(30) == 0, (tmp_path / "impep.log").read_text()[-3000:]
    finally:
        if process.poll() is None:
            process.kill()
    beh = read_table(tmp_path / "data" / "sub-01" / "ses-1" / "beh" /
                     f"sub-01_ses-1_task-{task}_run-1_beh.tsv", BEH_COLUMNS)
    assert beh.trial.tolist() == [1, 2] and beh.attempt.tolist() == [2, 1]
    assert (beh.percent_none == 100.0).all()              # nobody pressed anything
    notes = [r for r in journal_records(journal) if r.get("event") == "presentation"]
    assert [n["refreshes_per_frame"] for n in notes] == [4, 4]
    assert [n["n_refreshes"] for n in notes] == [250, 250]
