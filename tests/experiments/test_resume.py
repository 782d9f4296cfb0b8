"""``kill -9`` at random points of ``impep run``, then ``--resume``: every trial exactly once.

A real subprocess runs a simulated session paced at a few milliseconds per trial (so that kills
land before, between and inside trials, and sometimes inside a write); it is killed with
SIGKILL after a random delay, again and again, and resumed each time until it finishes. The
finished session must hold each trial of the saved list exactly once, with the answers of an
uninterrupted session (each trial's randomness is its own), readable through the schema, and
with every interrupted attempt marked in the journal and in the ``attempt`` column.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from impep.analysis.schema import BEH_COLUMNS, EVENTS_COLUMNS, read_table
from impep.experiments.data import DatasetWriter, SessionRecorder, read_journal
from impep.experiments.protocol import load_protocol
from impep.experiments.runner import run_session

ROOT = Path(__file__).resolve().parents[2]
PROTOCOL = "exp3-plaid-coherence"  # 24 trials in 2 runs
TIME_SCALE = "0.002"  # 62 ms of wall clock per 31 s trial


def _command(data: Path) -> list[str]:
    return [sys.executable, "-m", "impep.experiments.cli", "run", PROTOCOL, "--participant", "01",
            "--backend", "simulated", "--data", str(data), "--seed", "123", "--resume",
            "--no-progress", "--time-scale", TIME_SCALE, "--fsync"]


def _run_to_completion(data: Path) -> subprocess.CompletedProcess:
    return subprocess.run(_command(data), capture_output=True, text=True, timeout=120, cwd=ROOT)


def _session(data: Path) -> SessionRecorder:
    return SessionRecorder(DatasetWriter(data), "01", "1", load_protocol(PROTOCOL).task)


def _answers(data: Path) -> list[tuple]:
    return [(r["trial"], r["condition"], r["percent_a"], r["percent_b"], r["percent_none"],
             r["switches"]) for r in _session(data).beh_rows()]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The same session, never interrupted (in-process: same seed, same answers)."""
    data = tmp_path_factory.mktemp("reference")
    run_session(PROTOCOL, dataset_root=data, participant="01", seed=123)
    return _answers(data)


def _journal_size(data: Path) -> int:
    path = _session(data).journal_path
    return path.stat().st_size if path.exists() else -1


def _kill_and_resume(data: Path, rng: np.random.Generator, kills: int) -> int:
    """Start ``impep run --resume``; SIGKILL it at a random moment; repeat ``kills`` times.

    The first kill comes at a random time from the start (it may land while Python is still
    importing, before the session began); later ones at a random time after the process has
    started writing, i.e. inside the session. Then the session is finished. Returns how many
    processes were actually killed (a process may finish before its kill is due).
    """
    killed = 0
    for number in range(kills):
        size = _journal_size(data)
        process = subprocess.Popen(_command(data), stdout=subprocess.DEVNULL,
                                   stderr=subprocess.PIPE, text=True, cwd=ROOT)
        if number > 0:  # wait until this process writes, then kill within the session
            deadline = time.monotonic() + 30
            while _journal_size(data) == size and process.poll() is None:
                assert time.monotonic() < deadline, "the run never started writing"
                time.sleep(0.005)
        try:
            process.wait(timeout=rng.uniform(0.0, 0.6) if number else rng.uniform(0.2, 2.0))
        except subprocess.TimeoutExpired:
            os.kill(process.pid, signal.SIGKILL)
            process.wait()
            killed += 1
            continue
        assert process.returncode == 0, process.stderr.read()
        break
    result = _run_to_completion(data)  # the command a user types again
    assert result.returncode == 0, result.stderr
    return killed


def test_kill_minus_9_then_resume_records_each_trial_exactly_once(tmp_path, reference):
    rng = np.random.default_rng(20100322)
    interrupted_total = 0
    for repetition in range(3):
        data = tmp_path / f"run{repetition}"
        kills = _kill_and_resume(data, rng, kills=3)
        recorder = _session(data)
        plan = recorder.load_plan()
        rows = recorder.beh_rows()
        numbers = [r["trial"] for r in rows]
        assert sorted(numbers) == list(range(1, 25)), (repetition, Counter(numbers))
        assert numbers == [t["number"] for t in plan["trials"]]  # in the saved order
        assert [r["condition"] for r in rows] == [t["condition"] for t in plan["trials"]]
        got = [(r["trial"], r["condition"], r["percent_a"], r["percent_b"], r["percent_none"],
                r["switches"]) for r in rows]
        assert got == reference  # the answers of an uninterrupted session
        for run in (1, 2):
            table = read_table(recorder.run_path(run, "beh"), BEH_COLUMNS)
            events = read_table(recorder.run_path(run, "events"), EVENTS_COLUMNS)
            stimulus_rows = events[events["trial_type"] == "stimulus"]
            assert sorted(stimulus_rows["trial"]) == sorted(table["trial"])  # no duplicates
            responses = events[events["trial_type"] == "response"]
            assert (abs(responses.groupby("trial")["duration"].sum() - 30) < 1e-4).all()
        records, good = read_journal(recorder.journal_path)
        assert good == recorder.journal_path.stat().st_size
        interrupted = [r for r in records if r["event"] == "interrupted"]
        attempts = {r["trial"]: r["attempt"] for r in rows}
        for record in interrupted:
            assert attempts[record["trial"]] > record["attempt"]
        assert sum(a - 1 for a in attempts.values()) == len(interrupted)
        assert sum(r["event"] == "finished" for r in records) == 1
        interrupted_total += len(interrupted)
        assert kills >= 1 or len(interrupted) == 0
    # at random times most kills land inside a trial: their attempts were marked and re-run
    assert interrupted_total >= 1


def test_resume_of_a_finished_session_exits_0_and_changes_nothing(tmp_path):
    data = tmp_path / "done"
    run_session(PROTOCOL, dataset_root=data, participant="01", seed=123)
    def stamps():  # the lock file records the pid of whoever holds it: not session data
        return {p: p.stat().st_mtime_ns for p in data.rglob("*")
                if p.is_file() and p.suffix != ".lock"}

    before = stamps()
    time.sleep(0.01)
    result = _run_to_completion(data)
    assert result.returncode == 0 and "already finished" in result.stdout
    after = stamps()
    assert before == after


def test_resume_with_another_seed_is_refused(tmp_path):
    data = tmp_path / "seeded"
    run_session(PROTOCOL, dataset_root=data, participant="01", seed=123)
    command = _command(data)
    command[command.index("--seed") + 1] = "124"
    result = subprocess.run(command, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode == 2
    assert "refusing to resume: --seed 124 differs from the seed 123" in result.stderr
    assert result.stderr.count("\n") == 1  # one line, no traceback


def _stamps(data: Path) -> dict[Path, bytes]:
    """Every file's content (the lock files hold a pid: not session data)."""
    return {p: p.read_bytes() for p in data.rglob("*") if p.is_file() and p.suffix != ".lock"}


def _edit_trial_20(plan: dict) -> None:
    trial = plan["trials"][19]
    trial["condition"] = next(t["condition"] for t in plan["trials"]
                              if t["condition"] != trial["condition"])


def _cut_to_12(plan: dict) -> None:
    plan["trials"] = plan["trials"][:12]
    plan["n_trials"] = 12


def _other_seed(plan: dict) -> None:
    plan["seed"] = 124


@pytest.mark.parametrize("change, message", [
    (_edit_trial_20, "no longer the one the session began with"),
    (_cut_to_12, "holds 12 trials but the session began with 24"),
    (_other_seed, "seed 124 differs from the seed 123"),
], ids=["trial-20-condition", "cut-to-12", "plan-seed"])
def test_resume_with_an_edited_trial_list_exits_2_with_one_line(tmp_path, change, message):
    data = tmp_path / "edited"
    run_session(PROTOCOL, dataset_root=data, participant="01", seed=123)
    recorder = _session(data)
    plan = json.loads(recorder.plan_path.read_text())
    change(plan)
    recorder.plan_path.write_text(json.dumps(plan, indent=1) + "\n")
    before = _stamps(data)
    result = _run_to_completion(data)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert message in result.stderr and recorder.plan_path.name in result.stderr
    assert "already finished" not in result.stdout
    assert _stamps(data) == before


def test_resume_with_a_journal_record_of_the_wrong_type_exits_2_with_one_line(tmp_path):
    data = tmp_path / "journal"
    run_session(PROTOCOL, dataset_root=data, participant="01", seed=123)
    recorder = _session(data)
    lines = recorder.journal_path.read_text().splitlines(keepends=True)
    number = next(i for i, line in enumerate(lines) if '"event":"start"' in line)
    record = json.loads(lines[number])
    record["trial"] = "x"
    lines[number] = json.dumps(record) + "\n"
    recorder.journal_path.write_text("".join(lines))
    before = _stamps(data)
    result = _run_to_completion(data)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert f"{recorder.journal_path.name}:{number + 1}: journal record field 'trial'" \
        in result.stderr
    assert _stamps(data) == before


def test_a_session_begun_without_plan_digests_resumes_with_a_note(tmp_path):
    data = tmp_path / "old"
    run_session(PROTOCOL, dataset_root=data, participant="01", seed=123)
    recorder = _session(data)
    records, _ = read_journal(recorder.journal_path)
    for record in records:  # the begin record of an impep from before the digests
        if record["event"] == "begin":
            del record["plan_sha256"], record["protocol_sha256"]
    recorder.journal_path.write_text("".join(json.dumps(r) + "\n" for r in records))
    result = _run_to_completion(data)
    assert result.returncode == 0 and "already finished" in result.stdout
    assert "did not digest its trial list and protocol copy" in " ".join(result.stdout.split())
    fresh = _run_to_completion(tmp_path / "new")  # a session begun now has no such note
    assert fresh.returncode == 0 and "did not digest" not in fresh.stdout
