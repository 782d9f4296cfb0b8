"""Crash-safe BIDS session data: atomic files, journal commits, recovery, locking, and a dataset
of every shipped protocol that passes the official BIDS validator."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from impep.analysis.schema import BEH_COLUMNS, EVENTS_COLUMNS, read_table
from impep.experiments.backends import (
    BackendBase,
    SimulatedBackend,
    make_observer,
    register_backend,
)
from impep.experiments.data import (
    DatasetWriter,
    SessionRecorder,
    append_durable,
    atomic_write_text,
    plan_trial_line,
    read_journal,
    sha256_prefix,
)
from impep.experiments.protocol import load_protocol
from impep.experiments.runner import load_saved_plan, run_session, run_study
from impep.models.errors import ConfigError, DataError
from impep.models.observers import AudioVisualDirectionParams

ROOT = Path(__file__).resolve().parents[2]


def test_atomic_write_replaces_without_leftovers(tmp_path):
    path = tmp_path / "a" / "x.json"
    atomic_write_text(path, "one")
    atomic_write_text(path, "two")
    assert path.read_text() == "two"
    assert sorted(p.name for p in path.parent.iterdir()) == ["x.json"]
    assert append_durable(tmp_path / "log", "abc\n") == 4
    assert append_durable(tmp_path / "log", "de\n") == 7


def test_journal_ignores_a_line_cut_short(tmp_path):
    path = tmp_path / "j.jsonl"
    path.write_bytes(b'{"event":"start","trial":1}\n{"event":"done","tri')
    records, good = read_journal(path)
    assert records == [{"event": "start", "trial": 1}] and good == 28
    assert read_journal(tmp_path / "none.jsonl") == ([], 0)


@pytest.mark.parametrize("damaged, line", [
    (b'{"event":"start"}\nnot json\n{"event":"done"}\n', 2),   # a bad line before good ones
    (b'{"event":"start"}\n{"event":"do\n', 2),                  # terminated: not a torn write
    (b'{"event":"start"}\n[1, 2]\n', 2),                        # JSON, but not a record
])
def test_a_damaged_journal_line_is_an_error_naming_it(tmp_path, damaged, line):
    path = tmp_path / "j.jsonl"
    path.write_bytes(damaged)
    with pytest.raises(DataError, match=f"j.jsonl:{line}: the session journal is damaged"):
        read_journal(path)
    assert path.read_bytes() == damaged


def _recorder(tmp_path) -> SessionRecorder:
    dataset = DatasetWriter(tmp_path)
    dataset.ensure()
    recorder = SessionRecorder(dataset, "01", "1", "demo")
    plan = {"seed": 5, "protocol": {"hash": "h", "name": "demo"},
            "trials": [{"number": n} for n in (1, 2, 3)]}
    recorder.begin(plan, "# protocol\n", events_sidecar={"onset": {}},
                   beh_sidecar={"trial": {}})
    return recorder


def _rows(n, run=1):
    events = [{"onset": 31.0 * (n - 1), "duration": 1.0, "trial_type": "fixation", "trial": n},
              {"onset": 31.0 * (n - 1) + 1, "duration": 30.0, "trial_type": "response",
               "trial": n, "response": "A", "key": "q"}]
    beh = {"trial": n, "run": run, "block": 1, "trial_in_run": n, "attempt": 1,
           "trial_onset": 31.0 * (n - 1), "trial_duration": 31.0,
           "stimulus_onset": 31.0 * (n - 1) + 1, "stimulus_duration": 30.0, "condition": "c",
           "visual_direction": "left", "audio_motion": "none", "visual_stimulus": "none",
           "report": "visual_coherence", "percent_a": 100.0, "percent_b": 0.0,
           "percent_both": 0.0, "percent_none": 0.0, "switches": 0, "backend": "test",
           "trial_seed": n}
    return events, beh


def test_begin_writes_plan_protocol_and_sidecars_first(tmp_path):
    recorder = _recorder(tmp_path)
    assert recorder.exists() and recorder.load_plan()["seed"] == 5
    assert recorder.protocol_path.read_text() == "# protocol\n"
    assert (recorder.beh_folder / "sub-01_ses-1_task-demo_events.json").is_file()
    records, _ = read_journal(recorder.journal_path)
    assert records[0]["event"] == "begin" and records[0]["n_trials"] == 3


def test_recovery_after_a_crash_between_rows_and_commit(tmp_path):
    recorder = _recorder(tmp_path)
    recorder.start_trial(1, 1)
    recorder.write_trial(1, 1, 1, *_rows(1))
    committed = {p.name: p.read_bytes() for p in recorder.beh_folder.glob("*.tsv")}
    # trial 2: its rows reach the files (one fully, one cut short), then the process dies
    recorder.start_trial(2, 1)
    events, beh = _rows(2)
    from impep.analysis.schema import format_row

    append_durable(recorder.run_path(1, "events"), format_row(EVENTS_COLUMNS, events[0]))
    append_durable(recorder.run_path(1, "beh"), format_row(BEH_COLUMNS, beh)[:40])
    with open(recorder.journal_path, "a") as handle:
        handle.write('{"event":"done","trial":2,"att')  # the commit itself cut short
    state = recorder.recover()
    assert state.done == {1: 1} and state.attempts == {1: 1, 2: 1}
    assert state.interrupted == [{"trial": 2, "attempt": 1, "reason": state.interrupted[0][
        "reason"]}] and "crash" in state.interrupted[0]["reason"]
    assert state.next_attempt(2) == 2 and state.discarded_bytes > 0
    assert {p.name: p.read_bytes() for p in recorder.beh_folder.glob("*.tsv")} == committed
    records, good = read_journal(recorder.journal_path)
    assert good == recorder.journal_path.stat().st_size  # the torn line is gone
    recovered = next(r for r in records if r["event"] == "recovered")
    assert any("fixation" in text for text in recovered["discarded"].values())
    # a second recovery changes nothing and marks nothing twice
    again = recorder.recover()
    assert again.interrupted == state.interrupted and again.discarded_bytes == 0
    # attempt 2 of trial 2 commits normally
    recorder.start_trial(2, 2)
    recorder.write_trial(2, 2, 1, *_rows(2))
    assert recorder.recover().done == {1: 1, 2: 2}
    assert [r["trial"] for r in recorder.beh_rows()] == [1, 2]
    read_table(recorder.run_path(1, "events"), EVENTS_COLUMNS)


def test_recovery_removes_files_of_uncommitted_runs_and_detects_lost_data(tmp_path):
    recorder = _recorder(tmp_path)
    recorder.start_trial(1, 1)
    recorder.write_trial(1, 1, 1, *_rows(1))
    recorder.start_trial(2, 1, run=2)  # the first trial of run 2 dies in its first write
    stray = recorder.run_path(2, "events")
    append_durable(stray, "onset\tdur")  # run 2's header, cut short
    recorder.recover()
    assert not stray.exists() and recorder.run_path(1, "events").exists()
    recovered = [r for r in read_journal(recorder.journal_path)[0] if r["event"] == "recovered"]
    assert recovered[-1]["discarded"] == {recorder.relative(stray): "onset\tdur"}
    # a file of a run that no journalled attempt wrote is not impep's: refused, kept
    other = recorder.run_path(3, "beh")
    other.write_text("trial\n1\n")
    with pytest.raises(DataError, match="no committed trial of this session wrote this file"):
        recorder.recover()
    assert other.read_text() == "trial\n1\n"
    other.unlink()
    path = recorder.run_path(1, "beh")
    path.write_bytes(path.read_bytes()[:-10])
    with pytest.raises(DataError, match="data were lost outside impep"):
        recorder.recover()


def test_one_process_at_a_time(tmp_path):
    recorder = _recorder(tmp_path)
    with recorder.lock():
        with pytest.raises(DataError, match="another impep process"):
            with SessionRecorder(recorder.dataset, "01", "1", "demo").lock():
                pass
    with recorder.lock():  # released
        pass


def test_participants_are_pseudonymous_and_never_reassigned(tmp_path):
    dataset = DatasetWriter(tmp_path)
    dataset.add_participant("01", observer="human")
    dataset.add_participant("02", observer="bistable-coherence", observer_seed=3,
                            observer_parameters={"mean_dwell_s": 4.0})
    dataset.add_participant("01", observer="human", age=31, sex="F")  # fills in
    rows = dataset.participants()
    assert [r["participant_id"] for r in rows] == ["sub-01", "sub-02"]
    assert rows[0]["age"] == 31 and rows[0]["sex"] == "F"
    assert json.loads(rows[1]["observer_parameters"]) == {"mean_dwell_s": 4.0}
    with pytest.raises(DataError, match="already recorded with observer=human"):
        dataset.add_participant("01", observer="bistable-coherence")
    with pytest.raises(DataError, match="observer_parameters"):
        dataset.add_participant("02", observer="bistable-coherence", observer_seed=3,
                                observer_parameters={"mean_dwell_s": 5.0})
    with pytest.raises(ConfigError, match="participant label"):
        dataset.add_participant("Jane Doe")


def test_ensure_keeps_user_files_and_merges_bidsignore(tmp_path):
    (tmp_path / "README").write_text("our lab\n")
    (tmp_path / ".bidsignore").write_text("notes/\n")
    dataset = DatasetWriter(tmp_path)
    dataset.ensure()
    dataset.ensure()
    assert (tmp_path / "README").read_text() == "our lab\n"
    ignore = (tmp_path / ".bidsignore").read_text().splitlines()
    assert ignore[0] == "notes/" and "*_trials.json" in ignore and len(ignore) == len(set(ignore))
    description = json.loads((tmp_path / "dataset_description.json").read_text())
    assert description["BIDSVersion"] and description["GeneratedBy"][0]["Name"] == "impep"


# ------------------------------------------------------------------------------------------
# files changed outside impep: refused with a DataError that names the file, nothing changed

PRERUN = "prerun-ambiguity"  # 8 trials, one run


class _CrashAt(SimulatedBackend):
    name = "crash-data"

    def __init__(self, trial: int):
        super().__init__(make_observer("bistable-coherence"))
        self.crash_trial = trial

    def present(self, trial, stimulus):
        if trial.number == self.crash_trial:
            raise RuntimeError("simulated failure")
        return super().present(trial, stimulus)


def _interrupted(root: Path, trial: int = 5) -> SessionRecorder:
    """A pre-run session whose backend died in trial ``trial`` (trials before it committed)."""
    register_backend("crash-data", lambda context, options: _CrashAt(trial),
                     observer="bistable-coherence", replace=True)
    with pytest.raises(RuntimeError):
        run_session(PRERUN, dataset_root=root, participant="01", backend="crash-data")
    return _session(root)


def _session(root: Path) -> SessionRecorder:
    return SessionRecorder(DatasetWriter(root), "01", "1", load_protocol(PRERUN).task)


def _resume(root: Path, **kwargs):
    return run_session(PRERUN, dataset_root=root, participant="01", resume=True, **kwargs)


def _files(root: Path) -> dict[str, bytes]:
    """Every file of the dataset (the lock files hold a pid: not data)."""
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.suffix != ".lock"}


def _crlf(data: bytes) -> bytes:
    return data.replace(b"\n", b"\r\n")


def _edit_a_value(data: bytes) -> bytes:  # the same length: only the digest can tell
    lines = data.split(b"\n")
    lines[2] = lines[2].replace(b"\t1\t", b"\t2\t", 1)
    assert lines[2] != data.split(b"\n")[2]
    return b"\n".join(lines)


@pytest.mark.parametrize("change", [_crlf, _edit_a_value], ids=["crlf", "edited"])
def test_resume_refuses_a_committed_file_changed_outside_impep(tmp_path, change):
    recorder = _interrupted(tmp_path)
    beh = recorder.run_path(1, "beh")
    original = beh.read_bytes()
    beh.write_bytes(change(original))  # opened and saved in an editor or a spreadsheet
    before = _files(tmp_path)
    with pytest.raises(DataError, match="no longer what impep committed") as error:
        _resume(tmp_path)
    assert str(beh) in str(error.value)
    assert _files(tmp_path) == before  # nothing truncated, nothing appended
    beh.write_bytes(original)  # restored from a backup: the session goes on
    result = _resume(tmp_path)
    assert result.recorded_now == 4
    assert [r["trial"] for r in recorder.beh_rows()] == list(range(1, 9))
    read_table(beh, BEH_COLUMNS)


def test_a_deleted_file_of_committed_trials_is_refused(tmp_path):
    recorder = _interrupted(tmp_path)
    events = recorder.run_path(1, "events")
    kept = events.read_bytes()
    events.unlink()  # removed outside impep: trials 1-4's events
    before = _files(tmp_path)
    with pytest.raises(DataError, match="but it is missing") as error:
        _resume(tmp_path)
    assert str(events) in str(error.value)
    assert _files(tmp_path) == before
    events.write_bytes(kept)  # restored: the session goes on
    assert _resume(tmp_path).recorded_now == 4


def test_files_impep_does_not_write_are_left_alone_by_recovery(tmp_path):
    recorder = _interrupted(tmp_path)
    beh = recorder.run_path(1, "beh")
    backup = beh.with_name(beh.name.replace("_beh.tsv", "_beh-backup.tsv"))
    odd = beh.with_name(beh.name.replace("_run-1_", "_run-1-old_"))
    backup.write_bytes(beh.read_bytes())  # the user's copies beside the run files
    odd.write_bytes(b"notes\n")
    assert recorder.run_files("*.tsv") == sorted([beh, recorder.run_path(1, "events")])
    assert _resume(tmp_path).recorded_now == 4
    assert backup.exists() and odd.read_bytes() == b"notes\n"
    assert [r["trial"] for r in recorder.beh_rows()] == list(range(1, 9))


def test_done_records_carry_the_digest_of_each_committed_prefix(tmp_path):
    recorder = _interrupted(tmp_path)
    done = [r for r in read_journal(recorder.journal_path)[0] if r["event"] == "done"]
    assert len(done) == 4
    for record in done:
        assert record["sha256"].keys() == record["sizes"].keys()
        for name, size in record["sizes"].items():
            assert sha256_prefix(tmp_path / name, size) == record["sha256"][name]


def test_old_journals_without_digests_still_resume(tmp_path):
    recorder = _interrupted(tmp_path)
    records, _ = read_journal(recorder.journal_path)
    old = "".join(json.dumps({k: v for k, v in r.items() if k != "sha256"}) + "\n"
                  for r in records)
    recorder.journal_path.write_text(old)
    assert _resume(tmp_path).recorded_now == 4
    assert [r["trial"] for r in recorder.beh_rows()] == list(range(1, 9))
    # without digests a committed size that no longer ends a line is still caught
    other = _interrupted(tmp_path / "b")
    records, _ = read_journal(other.journal_path)
    other.journal_path.write_text("".join(
        json.dumps({k: v for k, v in r.items() if k != "sha256"}) + "\n" for r in records))
    beh = other.run_path(1, "beh")
    beh.write_bytes(b"x" + beh.read_bytes())
    with pytest.raises(DataError, match="do not end at a line end"):
        _resume(tmp_path / "b")


def test_a_missing_journal_is_refused_and_nothing_is_deleted(tmp_path):
    run_session(PRERUN, dataset_root=tmp_path, participant="01")
    recorder = _session(tmp_path)
    recorder.journal_path.unlink()
    before = _files(tmp_path)
    with pytest.raises(DataError, match="already exists: pass --resume"):
        run_session(PRERUN, dataset_root=tmp_path, participant="01")
    with pytest.raises(DataError, match="journal .* is missing, but the session has recorded "
                                        "files"):
        _resume(tmp_path)
    assert _files(tmp_path) == before
    assert len(recorder.beh_rows()) == 8  # no journal: the whole files are the data


def test_a_damaged_line_in_the_middle_of_the_journal_stops_resume(tmp_path):
    run_session(PRERUN, dataset_root=tmp_path, participant="01")
    recorder = _session(tmp_path)
    lines = recorder.journal_path.read_bytes().split(b"\n")
    lines[5] = lines[5][:20]  # line 6 damaged, the later records (done, finished) intact
    recorder.journal_path.write_bytes(b"\n".join(lines))
    before = _files(tmp_path)
    with pytest.raises(DataError, match="journal.jsonl:6: the session journal is damaged"):
        _resume(tmp_path)
    assert _files(tmp_path) == before


def test_a_missing_plan_beside_recorded_trials_is_refused(tmp_path):
    recorder = _interrupted(tmp_path)
    recorder.plan_path.unlink()
    assert recorder.exists()  # its journal and trials are there: not a new session
    before = _files(tmp_path)
    with pytest.raises(DataError, match="already exists: pass --resume"):
        run_session(PRERUN, dataset_root=tmp_path, participant="01")
    with pytest.raises(DataError, match="session plan .* is missing, but the session's journal"):
        _resume(tmp_path)
    with pytest.raises(DataError, match="already has a plan, a journal or recorded trials"):
        recorder.begin({"seed": 1, "protocol": {"hash": "h"}, "trials": []}, "",
                       events_sidecar={}, beh_sidecar={})
    assert _files(tmp_path) == before


def test_resume_leaves_a_finished_session_untouched_even_with_bytes_added(tmp_path):
    run_session(PRERUN, dataset_root=tmp_path, participant="01")
    recorder = _session(tmp_path)
    with open(recorder.run_path(1, "beh"), "ab") as handle:
        handle.write(b"a note typed by the experimenter\n")
    before = _files(tmp_path)
    result = _resume(tmp_path)
    assert result.already_finished and result.recorded_now == 0
    assert result.summary.n_trials == 8  # the committed rows only
    assert _files(tmp_path) == before


def test_bytes_after_the_last_commit_that_no_attempt_wrote_are_refused(tmp_path):
    recorder = _recorder(tmp_path)
    recorder.start_trial(1, 1, run=1)
    recorder.write_trial(1, 1, 1, *_rows(1))
    beh = recorder.run_path(1, "beh")
    with open(beh, "ab") as handle:  # no trial was running: not impep's bytes
        handle.write(b"note\n")
    before = beh.read_bytes()
    with pytest.raises(DataError, match="5 bytes follow the last committed trial"):
        recorder.recover()
    assert beh.read_bytes() == before


def test_a_failed_backend_start_records_nothing(tmp_path):
    class FailsToStart(BackendBase):
        name = "fails-to-start"

        def start(self, context):
            raise DataError("no display")

    register_backend("fails-to-start", lambda context, options: FailsToStart(), replace=True)
    dataset = DatasetWriter(tmp_path)
    for backend, options, error in [
            ("nosuch", {}, ConfigError),                            # a typo
            ("simulated", {"time_scale": "abc"}, ConfigError),      # a bad option
            ("simulated", {"time_scale": "-1"}, ConfigError),
            ("simulated", {"colour": "red"}, ConfigError),
            ("fails-to-start", {}, DataError)]:                     # a window that cannot open
        with pytest.raises(error):
            run_session(PRERUN, dataset_root=tmp_path, participant="01", backend=backend,
                        backend_options=options)
        assert dataset.participant("01") is None
        assert not _session(tmp_path).exists()
    # another backend then starts the session as new, and a study draws sub-01 afresh
    result = run_study(PRERUN, dataset_root=tmp_path, n_participants=1, seed=11)
    assert result[0].recorded_now == 8 and not result[0].resumed
    assert dataset.participant("01")["observer_seed"] is not None


def test_participants_tsv_keeps_the_columns_impep_does_not_write(tmp_path):
    dataset = DatasetWriter(tmp_path)
    dataset.ensure()
    dataset.add_participant("01", observer="human")
    # the lab adds columns BIDS allows (in a spreadsheet), and drops one impep does not need
    dataset.participants_tsv.write_text(
        "participant_id\tage\thandedness\tsex\tobserver\tgroup\n"
        "sub-01\tn/a\tleft\tF\thuman\tA\n")
    dataset.add_participant("02", observer="human", age=25)
    dataset.add_participant("01", observer="human", age=31)  # fills in the age
    lines = [line.split("\t") for line in dataset.participants_tsv.read_text().splitlines()]
    assert lines[0] == ["participant_id", "age", "handedness", "sex", "observer", "group",
                        "observer_seed", "observer_parameters"]
    assert lines[1] == ["sub-01", "31", "left", "F", "human", "A", "n/a", "n/a"]
    assert lines[2] == ["sub-02", "25", "n/a", "n/a", "human", "n/a", "n/a", "n/a"]
    assert dataset.participant("01")["handedness"] == "left"


@pytest.mark.parametrize("age", [-5, 300, 12.5])
def test_an_impossible_age_is_refused_before_it_reaches_the_file(tmp_path, age):
    dataset = DatasetWriter(tmp_path)
    with pytest.raises(ConfigError, match="age"):
        dataset.add_participant("01", age=age)
    assert dataset.participant("01") is None
    dataset.add_participant("01", age=0)
    dataset.add_participant("02", age=120)


_ADD_MANY = """
import sys
from impep.experiments.data import DatasetWriter
dataset = DatasetWriter(sys.argv[1])
for i in range(int(sys.argv[3])):
    dataset.add_participant(f"{sys.argv[2]}{i:02d}", observer="human")
"""


def test_participants_of_concurrent_sessions_are_all_kept(tmp_path):
    DatasetWriter(tmp_path).ensure()
    processes = [subprocess.Popen([sys.executable, "-c", _ADD_MANY, str(tmp_path), booth, "40"],
                                  cwd=ROOT, stderr=subprocess.PIPE, text=True)
                 for booth in ("a", "b")]
    for process in processes:
        assert process.wait(timeout=120) == 0, process.stderr.read()
    labels = [row["participant_id"] for row in DatasetWriter(tmp_path).participants()]
    assert sorted(labels) == sorted(f"sub-{b}{i:02d}" for b in "ab" for i in range(40))
    ignore = (tmp_path / ".bidsignore").read_text().splitlines()
    assert len(ignore) == len(set(ignore))


def _validator() -> str | None:
    for candidate in (ROOT / ".venv" / "bin" / "bids-validator-deno",
                      shutil.which("bids-validator-deno")):
        if candidate and Path(candidate).is_file():
            return str(candidate)
    return None


THESIS_PROTOCOLS = ["exp1-aperture-coherence", "exp2-aperture-coherence", "exp3-plaid-coherence",
                    "prerun-ambiguity", "context-visual-on-auditory",
                    "context-auditory-on-visual"]


@pytest.fixture(scope="module")
def thesis_dataset(tmp_path_factory):
    """Every shipped protocol, simulated, into one dataset (plus a resumed session)."""
    root = tmp_path_factory.mktemp("bids")
    timings = {}
    # the context experiments first: sub-01 becomes an audio-visual observer, which also
    # answers the visual-coherence experiments
    for name in THESIS_PROTOCOLS[::-1]:
        start = time.perf_counter()
        result = run_session(name, dataset_root=root, participant="01", run_dependencies=True,
                             resume=True)  # the pre-run already ran as a dependency
        timings[name] = time.perf_counter() - start
        assert result.summary.n_trials == result.n_trials
    return root, timings


def test_every_shipped_protocol_runs_in_seconds(thesis_dataset):
    root, timings = thesis_dataset
    # time-compressed: 30 s trials are simulated, never waited for (fsync per trial included)
    for name, seconds in timings.items():
        assert seconds < 20, (name, seconds)
    counts = {name: len(list((root / "sub-01" / "ses-1" / "beh").glob(f"*{name.replace('-', '')}"
                                                                      "*_beh.tsv")))
              for name in THESIS_PROTOCOLS}
    assert counts == {"exp1-aperture-coherence": 2, "exp2-aperture-coherence": 2,
                      "exp3-plaid-coherence": 2, "prerun-ambiguity": 1,
                      "context-visual-on-auditory": 2, "context-auditory-on-visual": 2}


def test_the_dataset_passes_the_official_bids_validator(thesis_dataset):
    validator = _validator()
    if validator is None:
        pytest.skip("bids-validator-deno is not installed (pip install bids-validator-deno)")
    root, _ = thesis_dataset
    # include an interrupted and resumed session: its journal and attempts must not upset BIDS
    from impep.experiments.backends import SimulatedBackend, register_backend

    class Crashing(SimulatedBackend):
        name = "crash-once"
        crashed = False

        def present(self, trial, stimulus):
            if trial.number == 3 and not Crashing.crashed:
                Crashing.crashed = True
                raise RuntimeError("simulated crash")
            return super().present(trial, stimulus)

    from impep.experiments.backends import make_observer

    register_backend("crash-once", lambda context, options: Crashing(
        make_observer("bistable-coherence")), observer="human", replace=True)
    with pytest.raises(RuntimeError):
        run_session("prerun-ambiguity", dataset_root=root, participant="02",
                    backend="crash-once")
    run_session("prerun-ambiguity", dataset_root=root, participant="02", backend="crash-once",
                resume=True)
    result = subprocess.run([validator, "--format", "json", str(root)], capture_output=True,
                            text=True, timeout=300)
    report = json.loads(result.stdout)
    issues = report["issues"]["issues"]
    errors = [(i["code"], i.get("location")) for i in issues if i["severity"] == "error"]
    assert errors == [], errors
    codes = {i["code"] for i in issues}
    for unwanted in ("TSV_ADDITIONAL_COLUMNS_UNDEFINED", "SIDECAR_WITHOUT_DATAFILE",
                     "BEH_ONSET_DURATION", "NOT_INCLUDED", "TSV_COLUMN_MISSING"):
        assert unwanted not in codes, [i for i in issues if i["code"] == unwanted][:2]
    assert sorted(report["summary"]["subjects"]) == ["01", "02"]
    assert sorted(report["summary"]["tasks"]) == sorted(
        name.replace("-", "") for name in THESIS_PROTOCOLS)
    assert result.returncode == 0


def test_written_files_read_back_through_the_schema(thesis_dataset):
    root, _ = thesis_dataset
    beh = sorted((root / "sub-01" / "ses-1" / "beh").glob("*_beh.tsv"))
    for path in beh:
        table = read_table(path, BEH_COLUMNS)
        events = read_table(Path(str(path).replace("_beh.tsv", "_events.tsv")), EVENTS_COLUMNS)
        assert table["attempt"].eq(1).all()
        total = table[["percent_a", "percent_b", "percent_both", "percent_none"]].sum(axis=1)
        assert (abs(total - 100) < 1e-3).all()
        responses = events[events["trial_type"] == "response"]
        per_trial = responses.groupby("trial")["duration"].sum()
        assert (abs(per_trial - 30.0) < 1e-4).all()
        assert set(per_trial.index) == set(table["trial"])
        assert (events["onset"].diff().dropna() >= -1e-9).all()  # onsets increase in a run
    participants = DatasetWriter(root).participants()
    assert participants[0]["observer"] == "audio-visual-direction"
    assert os.path.getsize(root / "participants.json") > 0


def test_a_participants_tsv_saved_in_latin_1_is_a_data_error(tmp_path):
    dataset = DatasetWriter(tmp_path)
    dataset.add_participant("01", observer="human")
    path = dataset.participants_tsv
    path.write_bytes(path.read_bytes().rstrip(b"\n") + "\tgar\xe7on\n".encode("latin-1"))
    with pytest.raises(DataError, match="not UTF-8") as error:
        dataset.add_participant("02", observer="human")
    assert str(path) in str(error.value)


# ------------------------------------------------------------------------------------------
# the saved plan and protocol copy are checked against the journal's begin record on resume


def _file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_the_begin_record_digests_the_plan_and_the_protocol_copy(tmp_path):
    recorder = _recorder(tmp_path)
    begin = read_journal(recorder.journal_path)[0][0]
    assert begin["event"] == "begin"
    assert begin["plan_sha256"] == _file_sha256(recorder.plan_path)
    assert begin["protocol_sha256"] == _file_sha256(recorder.protocol_path)
    assert begin["n_trials"] == 3 and begin["seed"] == 5


def _edit_plan(recorder: SessionRecorder, change) -> None:
    plan = json.loads(recorder.plan_path.read_text())
    change(plan)
    recorder.plan_path.write_text(json.dumps(plan, indent=1) + "\n")


def _set_trial(number: int, key: str, value):
    def change(plan):
        plan["trials"][number - 1][key] = value
    return change


def _cut_to(n: int):
    def change(plan):
        plan["trials"] = plan["trials"][:n]
        plan["n_trials"] = n
    return change


def _new_seed(plan):
    plan["seed"] += 1


@pytest.mark.parametrize("change, message", [
    (_set_trial(6, "condition", "orientation=+90/-90"), "SHA-256 differs"),  # a later trial
    (_set_trial(6, "seed", 12345), "SHA-256 differs"),
    (_cut_to(4), "holds 4 trials but the session began with 8"),    # 4 done: "finished"?
    (_new_seed, "differs from the seed"),
], ids=["condition", "trial-seed", "cut", "plan-seed"])
def test_resume_refuses_an_edited_trial_list_and_changes_nothing(tmp_path, change, message):
    recorder = _interrupted(tmp_path)  # trials 1-4 committed
    original = recorder.plan_path.read_bytes()
    _edit_plan(recorder, change)
    before = _files(tmp_path)
    with pytest.raises(DataError, match=message) as error:
        _resume(tmp_path)
    assert str(error.value).startswith(f"{recorder.plan_path}: ")
    assert "\n" not in str(error.value)
    assert _files(tmp_path) == before
    recorder.plan_path.write_bytes(original)  # restored from a backup: the session goes on
    result = _resume(tmp_path)
    assert result.recorded_now == 4 and result.plan_checked
    assert [r["trial"] for r in recorder.beh_rows()] == list(range(1, 9))


def test_resume_refuses_an_edited_protocol_copy(tmp_path):
    recorder = _interrupted(tmp_path)
    original = recorder.protocol_path.read_bytes()
    recorder.protocol_path.write_bytes(original.replace(b"repetitions", b"repetitions", 1)
                                       + b"# edited\n")
    before = _files(tmp_path)
    with pytest.raises(DataError, match="protocol copy .* SHA-256 differs") as error:
        _resume(tmp_path)
    assert str(error.value).startswith(f"{recorder.protocol_path}: ")
    assert _files(tmp_path) == before
    recorder.protocol_path.unlink()
    with pytest.raises(DataError, match="protocol copy is missing"):
        _resume(tmp_path)
    recorder.protocol_path.write_bytes(original)
    assert _resume(tmp_path).recorded_now == 4


def _same_length_edit(data: bytes) -> bytes:
    """Trial 3's percentage of A time, one digit changed (the file keeps its length)."""
    lines = data.split(b"\n")
    fields = lines[3].split(b"\t")
    index = BEH_COLUMNS.index(next(c for c in BEH_COLUMNS if c.name == "percent_a"))
    fields[index] = fields[index][:-1] + (b"1" if fields[index][-1:] != b"1" else b"2")
    lines[3] = b"\t".join(fields)
    return b"\n".join(lines)


def test_a_finished_session_whose_files_were_edited_is_refused(tmp_path):
    run_session(PRERUN, dataset_root=tmp_path, participant="01")
    recorder = _session(tmp_path)
    beh = recorder.run_path(1, "beh")
    original = beh.read_bytes()
    beh.write_bytes(_same_length_edit(original))
    before = _files(tmp_path)
    with pytest.raises(DataError, match="no longer what impep committed") as error:
        _resume(tmp_path)
    assert str(error.value).startswith(f"{beh}: ")
    assert _files(tmp_path) == before
    beh.write_bytes(original)
    plan = recorder.plan_path.read_bytes()
    _edit_plan(recorder, _set_trial(2, "condition", "orientation=+90/-90"))
    with pytest.raises(DataError, match="SHA-256 differs"):
        _resume(tmp_path)
    recorder.plan_path.write_bytes(plan)
    result = _resume(tmp_path)
    assert result.already_finished and result.summary.n_trials == 8


def _strip_begin(recorder: SessionRecorder, *keys: str) -> None:
    records, _ = read_journal(recorder.journal_path)
    recorder.journal_path.write_text("".join(
        json.dumps({k: v for k, v in r.items() if not (r["event"] == "begin" and k in keys)})
        + "\n" for r in records))


def test_journals_without_plan_digests_resume_unchecked_and_say_so(tmp_path):
    recorder = _interrupted(tmp_path)
    _strip_begin(recorder, "plan_sha256", "protocol_sha256")  # a journal of an older impep
    original = recorder.plan_path.read_bytes()
    _edit_plan(recorder, _cut_to(4))
    with pytest.raises(DataError, match="holds 4 trials but the session began with 8"):
        _resume(tmp_path)  # what the old begin record holds is still compared
    recorder.plan_path.write_bytes(original)
    result = _resume(tmp_path)
    assert result.recorded_now == 4 and not result.plan_checked


# ------------------------------------------------------------------------------------------
# journal records and trial lists of the wrong shape: a DataError naming the file and line

_JSON_LEAF = (st.none() | st.booleans() | st.integers(-10**20, 10**20)
              | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12))


@pytest.mark.parametrize("record, field", [
    ({"event": "start", "trial": "x", "attempt": 1}, "trial"),
    ({"event": "start", "attempt": 1}, "trial"),                      # a start without a trial
    ({"event": "start", "trial": True, "attempt": 1}, "trial"),
    ({"event": "start", "trial": 5, "attempt": 0}, "attempt"),
    ({"event": "start", "trial": 5, "attempt": 1, "run": "one"}, "run"),
    ({"event": "done", "trial": 5, "attempt": 1, "run": 1, "sizes": [1, 2]}, "sizes"),
    ({"event": "done", "trial": 5, "attempt": 1, "run": 1, "sizes": {"a.tsv": -1}}, "sizes"),
    ({"event": "done", "trial": 5, "attempt": 1, "run": 1, "sizes": {"/etc/passwd": 1}},
     "sizes"),
    ({"event": "done", "trial": 5, "attempt": 1, "run": 1, "sizes": {"a\u0000.tsv": 1}},
     "sizes"),
    ({"event": "done", "trial": 5, "attempt": 1, "run": 1, "sizes": {}, "sha256": "ab"},
     "sha256"),
    ({"event": "done", "trial": 5, "attempt": 1, "run": 1, "sizes": {"a.tsv": 1},
      "sha256": {"a.tsv": "not hex"}}, "sha256"),
    ({"event": "interrupted", "trial": 5, "attempt": 1}, "reason"),
    ({"event": "interrupted", "trial": 5.5, "attempt": 1, "reason": "r"}, "trial"),
])
def test_a_journal_record_with_wrong_fields_is_an_error_naming_the_line(tmp_path, record,
                                                                        field):
    recorder = _interrupted(tmp_path)
    lines = recorder.journal_path.read_bytes().count(b"\n")
    with open(recorder.journal_path, "a") as handle:
        handle.write(json.dumps(record) + "\n")
    before = _files(tmp_path)
    with pytest.raises(DataError, match=f"field '{field}'") as error:
        _resume(tmp_path)
    assert str(error.value).startswith(f"{recorder.journal_path}:{lines + 1}: ")
    assert "\n" not in str(error.value)
    assert _files(tmp_path) == before
    with pytest.raises(DataError, match=f"field '{field}'"):
        recorder.read_state()


def _plan_change(path: list, value=None, *, delete: bool = False):
    def change(plan):
        target = plan
        for key in path[:-1]:
            target = target[key]
        if delete:
            del target[path[-1]]
        else:
            target[path[-1]] = value
    return change


def _entry_line(text: str, entry: int, indent: int = 1) -> int:
    """The line where trial ``entry`` (1-based) of a plan written with ``indent`` begins."""
    lines = text.splitlines()
    starts, inside = [], False
    for number, line in enumerate(lines, start=1):
        if line == " " * indent + '"trials": [':
            inside = True
        elif inside and line.startswith(" " * indent + "]"):
            break
        elif inside and line.startswith(" " * 2 * indent) and line[2 * indent] not in " }]":
            starts.append(number)  # an entry's first line, not a field or a closing brace
    return starts[entry - 1]


@pytest.mark.parametrize("change, what, entry", [
    (_plan_change(["trials"], {}), "'trials' must be a list", None),
    (_plan_change(["trials", 2], "trial"), "trial entry 3 must be an object", 3),
    (_plan_change(["trials", 2, "seed"], delete=True), "trial entry 3: field 'seed' is missing",
     3),
    (_plan_change(["trials", 2, "number"], "x"), "trial entry 3: field 'number' must be", 3),
    (_plan_change(["trials", 2, "onset_s"], "soon"), "trial entry 3: field 'onset_s' must be",
     3),
    (_plan_change(["trials", 2, "condition"], 7), "trial entry 3: field 'condition' must be", 3),
    (_plan_change(["trials", 2, "number"], 2), "trial numbers must be 1 to 8 in order, entry 3",
     3),
    (_plan_change(["seed"], "123"), "'seed' must be", None),
    (_plan_change(["protocol"], "prerun"), "'protocol' must be", None),
    (_plan_change(["observer"], [1]), "'observer' must be", None),
    (_plan_change(["observer"], {"kind": "bistable-coherence", "parameters": {"p": "high"}}),
     "'observer' must be", None),
], ids=["trials-object", "entry-string", "no-seed", "number", "onset", "condition",
        "numbering", "seed", "protocol", "observer", "observer-parameters"])
def test_a_trial_list_of_the_wrong_shape_is_an_error_naming_the_file(tmp_path, change, what,
                                                                     entry):
    recorder = _interrupted(tmp_path)
    _strip_begin(recorder, "plan_sha256")  # else the digest refuses any edit first
    _edit_plan(recorder, change)
    before = _files(tmp_path)
    with pytest.raises(DataError, match=what) as error:
        _resume(tmp_path)
    where = (f"{recorder.plan_path}: " if entry is None else
             f"{recorder.plan_path}:{_entry_line(recorder.plan_path.read_text(), entry)}: ")
    assert str(error.value).startswith(where)
    assert "\n" not in str(error.value)
    assert _files(tmp_path) == before


@settings(max_examples=100)
@given(entries=st.lists(st.dictionaries(st.text(max_size=5), _JSON_LEAF, max_size=3),
                        min_size=1, max_size=5),
       before=st.dictionaries(st.sampled_from(["seed", "protocol", "n"]), _JSON_LEAF),
       indent=st.sampled_from([None, 1, 2, 4]), data=st.data())
def test_plan_trial_line_finds_each_entry_whatever_the_layout(entries, before, indent, data):
    plan = {**before, "trials": entries, "after": [{"x": [1, {"y": 2}]}]}
    text = json.dumps(plan, indent=indent)
    entry = data.draw(st.integers(1, len(entries)))
    with tempfile.TemporaryDirectory() as root:
        path = Path(root) / "x_trials.json"
        path.write_text(text)
        expected = 1 if indent is None else _entry_line(text, entry, indent)
        assert plan_trial_line(path, entry) == expected
        assert plan_trial_line(path, len(entries) + 1) is None


def test_a_trial_list_that_is_not_json_names_the_line(tmp_path):
    recorder = _interrupted(tmp_path)
    text = recorder.plan_path.read_text().splitlines()
    text.insert(5, " stray text")  # a line typed into the file: line 6
    recorder.plan_path.write_text("\n".join(text) + "\n")
    before = _files(tmp_path)
    with pytest.raises(DataError, match="unreadable session plan") as error:
        _resume(tmp_path)
    assert re.match(rf"{re.escape(str(recorder.plan_path))}:6: unreadable session plan: "
                    r".+ \(column 2\)$", str(error.value))
    assert _files(tmp_path) == before


def test_json_nested_past_the_stack_is_a_data_error_not_a_recursion_error(tmp_path):
    recorder = _interrupted(tmp_path)
    deep = "[" * 100_000 + "]" * 100_000
    plan = recorder.plan_path.read_bytes()
    recorder.plan_path.write_text(deep)
    with pytest.raises(DataError, match="unreadable session plan: nested too deeply"):
        _resume(tmp_path)
    recorder.plan_path.write_bytes(plan)
    lines = recorder.journal_path.read_bytes().count(b"\n")
    with open(recorder.journal_path, "a") as handle:
        handle.write(deep + "\n")
    with pytest.raises(DataError, match=f"journal.jsonl:{lines + 1}: the session journal is "
                                        "damaged"):
        _resume(tmp_path)


# ------------------------------------------------------------------------------------------
# fuzzing: the journal and trial-list readers give a parse or a DataError, nothing else

_JSON = st.recursive(
    _JSON_LEAF,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                               max_size=4),
    max_leaves=12)
_FIELDS = ("event", "trial", "attempt", "run", "sizes", "sha256", "reason", "n_trials", "seed",
           "protocol_hash", "plan_sha256", "protocol_sha256")
_EVENTS = st.sampled_from(["begin", "start", "done", "interrupted", "finished", "recovered"])


@st.composite
def _journal_record(draw):
    """A record impep writes, with fields replaced by arbitrary JSON or removed."""
    event = draw(_EVENTS)
    record = {"event": event, "trial": 1, "attempt": 1, "run": 1, "reason": "r",
              "sizes": {"sub-01/x.tsv": 10}, "sha256": {"sub-01/x.tsv": "0" * 64},
              "n_trials": 3, "seed": 5}
    for name in draw(st.lists(st.sampled_from(_FIELDS), max_size=3)):
        if draw(st.booleans()):
            record[name] = draw(_JSON)
        else:
            record.pop(name, None)
    return record


_LINES = st.lists(
    st.one_of(_journal_record().map(lambda r: json.dumps(r).encode()),
              _JSON.map(lambda v: json.dumps(v).encode()),
              st.binary(max_size=30).filter(lambda b: b"\n" not in b)),
    max_size=6)


@settings(max_examples=300)
@given(lines=_LINES, torn=st.binary(max_size=10).filter(lambda b: b"\n" not in b))
def test_fuzz_the_journal_reader_parses_or_raises_a_data_error(lines, torn):
    with tempfile.TemporaryDirectory() as root:
        dataset = DatasetWriter(root)
        recorder = SessionRecorder(dataset, "01", "1", "demo")
        recorder.folder.mkdir(parents=True)
        data = b"".join(line + b"\n" for line in lines) + torn
        recorder.journal_path.write_bytes(data)
        try:
            state = recorder.read_state()
        except DataError as error:
            assert str(error).startswith(str(recorder.journal_path))
            assert "\n" not in str(error)
        else:
            assert all(isinstance(k, int) and isinstance(v, int) for k, v in state.done.items())
            assert all(isinstance(v, int) and v >= 0 for v in state.sizes.values())
        assert recorder.journal_path.read_bytes() == data  # reading changes nothing


def _valid_plan() -> dict:
    trial = {"number": 1, "run": 1, "block": 1, "trial_in_run": 1, "orientation": "-45/+45",
             "visual_direction": "left", "audio_motion": "none",
             "condition": "orientation=-45/+45", "onset_s": 0.0, "seed": 7}
    return {"protocol": {"name": "demo", "hash": "h", "file": "x"}, "seed": 5, "n_trials": 2,
            "observer": None, "dependency": None,
            "trials": [trial, {**trial, "number": 2, "trial_in_run": 2, "onset_s": 31.0}]}


@st.composite
def _plan(draw):
    """impep's plan with parts replaced by arbitrary JSON or removed; or any JSON at all."""
    if draw(st.integers(0, 9)) == 0:
        return draw(_JSON)
    plan = _valid_plan()
    for _ in range(draw(st.integers(1, 3))):
        target = plan
        if draw(st.booleans()) and isinstance(plan.get("trials"), list) and plan["trials"]:
            target = plan["trials"][draw(st.integers(0, len(plan["trials"]) - 1))]
            if not isinstance(target, dict):
                continue
        key = draw(st.sampled_from(sorted(target) + ["extra"]))
        if draw(st.booleans()):
            target[key] = draw(_JSON)
        else:
            target.pop(key, None)
    return plan


@settings(max_examples=300)
@given(plan=_plan())
def test_fuzz_the_trial_list_reader_parses_or_raises_a_data_error(plan):
    with tempfile.TemporaryDirectory() as root:
        recorder = SessionRecorder(DatasetWriter(root), "01", "1", "demo")
        recorder.beh_folder.mkdir(parents=True)
        recorder.protocol_path.write_text("# protocol\n")
        text = json.dumps(plan, indent=1) + "\n"
        recorder.plan_path.write_text(text)
        recorder.journal_path.write_text(json.dumps(
            {"event": "begin", "n_trials": 2, "seed": 5, "protocol_hash": "h"}) + "\n")
        try:
            saved, trials = load_saved_plan(recorder)
        except DataError as error:
            assert str(error).startswith(str(recorder.plan_path))
            assert "\n" not in str(error)
        else:
            assert [t.number for t in trials] == [1, 2] and saved["seed"] == 5
            assert all(isinstance(t.seed, int) and isinstance(t.condition, str) for t in trials)
        assert recorder.plan_path.read_text() == text


def test_a_context_experiment_refuses_a_prerun_edited_after_it_finished(tmp_path):
    observer = {"kind": "audio-visual-direction",
                "parameters": AudioVisualDirectionParams().flat(), "seed": None}
    run_session(PRERUN, dataset_root=tmp_path, participant="01", observer=observer)
    beh = _session(tmp_path).run_path(1, "beh")
    original = beh.read_bytes()
    beh.write_bytes(_same_length_edit(original))  # another orientation made to look ambiguous
    before = _files(tmp_path)
    with pytest.raises(DataError, match="no longer what impep committed") as error:
        run_session("context-visual-on-auditory", dataset_root=tmp_path, participant="01")
    assert str(error.value).startswith(f"{beh}: ")
    assert _files(tmp_path) == before
    beh.write_bytes(original)
    result = run_session("context-visual-on-auditory", dataset_root=tmp_path, participant="01")
    assert result.dependency is not None and result.recorded_now == result.n_trials
