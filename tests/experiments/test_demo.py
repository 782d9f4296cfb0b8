"""``impep demo`` run twice into the same folder (``make demo`` twice): the stages that write
recorded or simulated data reuse or replace them explicitly, never mix two runs."""

from __future__ import annotations

import json

from impep.experiments import demo
from impep.experiments.data import DatasetWriter, SessionRecorder, read_journal
from impep.experiments.protocol import load_protocol


def _journals(data):
    return {p.relative_to(data).as_posix(): p.read_bytes()
            for p in sorted(data.rglob("*_journal.jsonl"))}


def test_the_study_stage_runs_twice_and_reuses_the_finished_study(tmp_path):
    folder = tmp_path / "01-study"
    folder.mkdir()
    first = demo._study(folder, True, {})
    data = folder / "data"
    assert "6 simulated participants" in first[0] and "reused" not in first[0]
    task = load_protocol(demo.STUDY_PROTOCOL).task
    rows = {label: SessionRecorder(DatasetWriter(data), label, "1", task).beh_rows()
            for label in ("01", "06")}
    journals = _journals(data)
    context: dict = {}
    second = demo._study(folder, True, context)  # a second `make demo`: no error
    assert context["dataset"] == data
    assert "6 simulated participants" in second[0]
    assert "6 finished session(s) of an earlier demo reused" in second[0]
    assert _journals(data) == journals  # the finished sessions were left alone
    for label, before in rows.items():
        recorder = SessionRecorder(DatasetWriter(data), label, "1", task)
        assert recorder.beh_rows() == before and len(before) == 60
        records, _ = read_journal(recorder.journal_path)
        assert sum(r["event"] == "finished" for r in records) == 1
    assert len(DatasetWriter(data).participants()) == 6


def test_an_interrupted_study_is_completed_by_the_next_demo(tmp_path):
    folder = tmp_path / "01-study"
    folder.mkdir()
    demo._study(folder, True, {})
    data = folder / "data"
    task = load_protocol(demo.STUDY_PROTOCOL).task
    # as if the first demo had been stopped before the last participant's session began
    # (after the pre-run): the context session's files are not there
    for path in (data / "sub-06" / "ses-1").rglob(f"*task-{task}_*"):
        path.unlink()
    lines = demo._study(folder, True, {})
    assert "5 finished session(s) of an earlier demo reused" in lines[0]
    assert len(SessionRecorder(DatasetWriter(data), "06", "1", task).beh_rows()) == 60


def test_the_simulation_stage_replaces_its_run_folder_on_a_second_demo(tmp_path, monkeypatch):
    """The stage's own ``impep simulate`` command line, parsed by the real parser, checked
    against the run folder by the real check (the simulation itself is left out: minutes)."""
    from impep.experiments.active_perception import check_run_folder
    from impep.experiments.cli import build_parser

    calls = []

    def fake_cli(*argv):
        calls.append(argv)
        args = build_parser().parse_args(list(argv))
        if args.command != "simulate":
            return
        check_run_folder(args.out, overwrite=args.overwrite)
        args.out.mkdir(parents=True, exist_ok=True)
        summary = {"first_fixation_s": {"talker": 1.0}, "people_fixated": ["talker"],
                   "simulated_s": float(args.seconds), "fixations": 3, "loop_rate_hz": 4.0,
                   "stage_ms": {"total": 100.0}}
        (args.out / "run.json").write_text(json.dumps({"summary": summary}))

    monkeypatch.setattr(demo, "_cli", fake_cli)
    folder = tmp_path / "03-active-perception"
    folder.mkdir()
    demo._simulation(folder, True, {})
    lines = demo._simulation(folder, True, {})
    assert "speakers fixated: 1 of 1" in lines[0]
    assert [c[0] for c in calls] == ["simulate", "report"] * 2
