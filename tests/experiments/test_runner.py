"""The trial runner: trial lists, stimuli, the pre-run choice, sessions, resume rules, backends,
simulated studies and the ``impep run`` command."""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from impep.experiments import cli
from impep.experiments.backends import (
    BackendBase,
    SimulatedBackend,
    available_backends,
    create_backend,
    make_observer,
    register_backend,
)
from impep.experiments.data import DatasetWriter, SessionRecorder, read_journal
from impep.experiments.protocol import load_protocol, parse_protocol, resolve_protocol_path
from impep.experiments.responses import ResponseTimeline
from impep.experiments.runner import (
    build_stimulus,
    derive_seed,
    make_trial_list,
    resolve_dependency,
    run_session,
    run_study,
    select_most_balanced,
    study_labels,
)
from impep.models.errors import ConfigError, DataError, ProtocolError
from impep.models.observers import AudioVisualDirectionParams

PRERUN = load_protocol("prerun-ambiguity")
CONTEXT = load_protocol("context-visual-on-auditory")


# ------------------------------------------------------------------------------------------
# trial lists


def test_trial_list_blocks_are_random_sequences_of_all_conditions():
    trials = make_trial_list(CONTEXT, seed=7, dependency={"orientation": "-45/+45"})
    assert [t.number for t in trials] == list(range(1, 61))
    assert {t.orientation for t in trials if t.visual_direction != "none"} == {"-45/+45"}
    assert {t.orientation for t in trials if t.visual_direction == "none"} == {None}
    blocks = Counter((t.run, t.block) for t in trials)
    assert blocks == {(r, b): 6 for r in (1, 2) for b in range(1, 6)}
    for (run, block) in blocks:
        conditions = [t.condition for t in trials if (t.run, t.block) == (run, block)]
        assert sorted(conditions) == sorted(
            ";".join(f"{k}={v}" for k, v in c.items()) for c in CONTEXT.conditions)
    orders = {tuple(t.condition for t in trials if (t.run, t.block) == key) for key in blocks}
    assert len(orders) > 5  # the sequences differ
    run2 = [t for t in trials if t.run == 2]
    assert [t.trial_in_run for t in run2] == list(range(1, 31))
    assert [t.onset_s for t in run2[:3]] == [0.0, 31.0, 62.0]  # each run's clock starts at 0
    assert len({t.seed for t in trials}) == 60
    same = make_trial_list(CONTEXT, seed=7, dependency={"orientation": "-45/+45"})
    other = make_trial_list(CONTEXT, seed=8, dependency={"orientation": "-45/+45"})
    assert same == trials and [t.condition for t in other] != [t.condition for t in trials]
    with pytest.raises(ProtocolError, match="depends_on"):
        make_trial_list(CONTEXT, seed=7)


def test_randomisation_modes():
    text = resolve_protocol_path("exp3-plaid-coherence").read_text()
    ordered = parse_protocol(text.replace('randomisation = "block"', 'randomisation = "none"'))
    trials = make_trial_list(ordered, seed=1)
    assert [t.visual_direction for t in trials[:6]] == ["left"] * 3 + ["right"] * 3
    whole = parse_protocol(text.replace('randomisation = "block"', 'randomisation = "run"'))
    trials = make_trial_list(whole, seed=1)
    assert Counter(t.visual_direction for t in trials if t.run == 1) == {
        d: 3 for d in ("left", "right", "up", "down")}
    blocked = parse_protocol(text.replace("rest_between_runs_s = 60.0",
                                          "rest_between_runs_s = 60.0\nrest_between_blocks_s"
                                          " = 10.0").replace("blocks_per_run = 1",
                                                             "blocks_per_run = 2").replace(
        "expected_total_min = 13.4", "expected_total_min = 26.0"))
    trials = make_trial_list(blocked, seed=1)
    first_of_block_2 = next(t for t in trials if t.block == 2)
    assert first_of_block_2.onset_s == pytest.approx(12 * 31.0 + 10.0)


def test_derived_seeds_depend_on_every_label():
    seeds = {derive_seed(1, task, p, s) for task in ("a", "b") for p in ("01", "02")
             for s in ("1", "2")}
    assert len(seeds) == 8 and all(0 <= s < 2**63 for s in seeds)


# ------------------------------------------------------------------------------------------
# stimuli


def test_stimulus_is_built_lazily_through_the_stimuli_api():
    trials = make_trial_list(CONTEXT, seed=3, dependency={"orientation": "-23/+45"})
    trial = next(t for t in trials if t.visual_direction == "left"
                 and t.audio_motion == "alternating-lr")
    stimulus = build_stimulus(CONTEXT, trial)
    assert stimulus.orientation_deg == (-23.0, 45.0)
    assert stimulus.visual_params["direction"] == "left"
    assert stimulus.visual_params["duration_s"] == 30.0
    t = np.array([0.0, 2.5, 5.0, 7.5])
    np.testing.assert_allclose(np.degrees(stimulus.audio_azimuth(t)), [5, 0, -5, 0], atol=1e-9)
    ild = stimulus.audio_ild_db(np.linspace(0, 5, 11))
    assert ild[0] > 0 > ild[-1] and np.all(np.diff(ild) < 0)  # left-to-right: ILD falls
    observed = stimulus.observer_trial()
    assert observed.report == "audio_direction" and observed.visual_direction == "left"
    assert observed.audio_times_s[-1] == pytest.approx(30.0)
    movie = stimulus.visual_frames()
    assert movie.frame(0).shape == (768, 1024)
    sound = stimulus.audio_signal()
    assert sound.signal.shape == (30 * 44100, 2) and sound.seed == trial.seed
    silent = build_stimulus(CONTEXT, next(t for t in trials if t.visual_direction == "none"))
    assert not silent.has_visual and silent.observer_trial().orientation_deg is None
    with pytest.raises(ConfigError, match="no visual stimulus"):
        silent.visual_frames()


# ------------------------------------------------------------------------------------------
# the pre-run choice


def test_select_most_balanced_by_hand():
    rows = [{"orientation": o, "percent_a": a, "percent_b": b}
            for o, a, b in [("-23/+23", 70, 20), ("-23/+23", 60, 30), ("-45/+45", 40, 45),
                            ("-45/+45", 50, 35), ("-68/+68", 20, 20), ("-23/+45", 45, 47)]]
    level, table = select_most_balanced(rows)
    # imbalances: 40, 0 (45.0 vs 40.0 -> 5?), ...: -45/+45 means 45/40 -> 5; -68/+68 -> 0
    assert [(r["level"], r["imbalance"]) for r in table] == [
        ("-23/+23", 40.0), ("-45/+45", 5.0), ("-68/+68", 0.0), ("-23/+45", 2.0)]
    assert level == "-68/+68"
    tie = [{"orientation": "a", "percent_a": 10, "percent_b": 10},
           {"orientation": "b", "percent_a": 40, "percent_b": 40}]
    assert select_most_balanced(tie)[0] == "b"  # more answered time wins a tie
    with pytest.raises(DataError):
        select_most_balanced([{"percent_a": 1, "percent_b": 2}])


def test_the_prerun_selects_each_subjects_most_balanced_orientation(tmp_path):
    # a subject whose +-68 condition is ambiguous (eta about 0) and the others are not
    visual = AudioVisualDirectionParams().visual.replace(coherence_bias=3.2, rightward_bias=0.0)
    params = AudioVisualDirectionParams(visual=visual)
    observer = {"kind": "audio-visual-direction", "parameters": params.flat(), "seed": None}
    result = run_session(CONTEXT, dataset_root=tmp_path, participant="07", observer=observer,
                         run_dependencies=True)
    recorder = SessionRecorder(DatasetWriter(tmp_path), "07", "1", PRERUN.task)
    rows = recorder.beh_rows()
    expected, table = select_most_balanced(rows)
    assert result.dependency.level == expected == "-68/+68"
    assert result.dependency.table == table
    context_rows = SessionRecorder(DatasetWriter(tmp_path), "07", "1", CONTEXT.task).beh_rows()
    assert {r["orientation"] for r in context_rows if r["visual_direction"] != "none"} == {
        "-68/+68"}
    plan = SessionRecorder(DatasetWriter(tmp_path), "07", "1", CONTEXT.task).load_plan()
    assert plan["dependency"]["level"] == "-68/+68"
    assert resolve_dependency(CONTEXT, tmp_path, "07", "1").level == "-68/+68"


def test_a_missing_or_unfinished_prerun_is_reported_with_the_command(tmp_path):
    with pytest.raises(DataError, match="run `impep run prerun-ambiguity --participant 01"):
        run_session(CONTEXT, dataset_root=tmp_path, participant="01")
    _crash_at(tmp_path, PRERUN, "01", trial=4)
    with pytest.raises(DataError, match="is not finished.*--resume"):
        run_session(CONTEXT, dataset_root=tmp_path, participant="01")


# ------------------------------------------------------------------------------------------
# sessions and resume


class _CrashAt(SimulatedBackend):
    name = "crash-at"

    def __init__(self, trial: int, error: type[BaseException]):
        super().__init__(make_observer("audio-visual-direction"))
        self.crash_trial, self.error = trial, error

    def present(self, trial, stimulus):
        if trial.number == self.crash_trial:
            raise self.error("simulated failure")
        return super().present(trial, stimulus)


def _crash_at(root, protocol, participant, trial, error=RuntimeError, **kwargs):
    register_backend("crash-at", lambda context, options: _CrashAt(trial, error),
                     observer="audio-visual-direction", replace=True)
    with pytest.raises(error):
        run_session(protocol, dataset_root=root, participant=participant, backend="crash-at",
                    **kwargs)


def _measures(rows):
    keys = ("trial", "condition", "percent_a", "percent_b", "percent_none", "switches")
    return [tuple(r[k] for k in keys) for r in rows]


def _digest(folder: Path) -> str:
    h = hashlib.sha256()
    for path in sorted(folder.rglob("*")):
        if path.is_file() and not path.name.endswith(".lock"):
            h.update(path.name.encode() + path.read_bytes())
    return h.hexdigest()


def test_resume_continues_the_same_trial_list_and_marks_the_interrupted_attempt(tmp_path):
    reference = run_session(PRERUN, dataset_root=tmp_path / "ref", participant="01",
                            backend="simulated",
                            observer={"kind": "audio-visual-direction", "parameters": {}})
    _crash_at(tmp_path / "x", PRERUN, "01", trial=5)
    dataset = DatasetWriter(tmp_path / "x")
    recorder = SessionRecorder(dataset, "01", "1", PRERUN.task)
    assert [r["trial"] for r in recorder.beh_rows()] == [1, 2, 3, 4]
    records, _ = read_journal(recorder.journal_path)
    assert records[-1]["event"] == "interrupted" and "RuntimeError" in records[-1]["reason"]
    resumed = run_session(PRERUN, dataset_root=tmp_path / "x", participant="01",
                          backend="simulated", resume=True,
                          observer={"kind": "audio-visual-direction", "parameters": {}})
    assert resumed.resumed and resumed.recorded_now == 4
    rows = recorder.beh_rows()
    assert [r["trial"] for r in rows] == list(range(1, 9))
    assert [r["attempt"] for r in rows] == [1, 1, 1, 1, 2, 1, 1, 1]
    assert [r["backend"] for r in rows] == ["crash-at"] * 4 + ["simulated"] * 4
    # the same trials and answers as a session that was never interrupted
    ref_rows = SessionRecorder(DatasetWriter(tmp_path / "ref"), "01", "1", PRERUN.task).beh_rows()
    assert _measures(rows) == _measures(ref_rows)
    assert resumed.interrupted[0]["trial"] == 5
    assert reference.summary.overall == pytest.approx(resumed.summary.overall)


def test_ctrl_c_is_recorded_as_such(tmp_path):
    _crash_at(tmp_path, PRERUN, "01", trial=2, error=KeyboardInterrupt)
    recorder = SessionRecorder(DatasetWriter(tmp_path), "01", "1", PRERUN.task)
    records, _ = read_journal(recorder.journal_path)
    assert "Ctrl-C" in records[-1]["reason"] and len(recorder.beh_rows()) == 1


def test_resume_rules(tmp_path):
    run_session(PRERUN, dataset_root=tmp_path, participant="01")
    folder = tmp_path / "sub-01"
    with pytest.raises(DataError, match="already exists: pass --resume"):
        run_session(PRERUN, dataset_root=tmp_path, participant="01")
    before = _digest(folder)
    finished = run_session(PRERUN, dataset_root=tmp_path, participant="01", resume=True)
    assert finished.already_finished and finished.recorded_now == 0
    assert _digest(folder) == before  # a finished session is left alone
    with pytest.raises(DataError, match="--seed 5 differs from the seed"):
        run_session(PRERUN, dataset_root=tmp_path, participant="01", resume=True, seed=5)
    changed = parse_protocol(resolve_protocol_path("prerun-ambiguity").read_text().replace(
        "fixation_s = 1.0", "fixation_s = 0.5").replace("expected_total_min = 4.0",
                                                        "expected_total_min = 4.1"))
    with pytest.raises(DataError, match="protocol differs.*changed: timing.expected_total_min, "
                                        "timing.fixation_s"):
        run_session(changed, dataset_root=tmp_path, participant="01", resume=True)
    other = {"kind": "audio-visual-direction",
             "parameters": {"visual.mean_dwell_s": 9.0}}
    with pytest.raises(DataError, match="observer"):
        run_session(PRERUN, dataset_root=tmp_path, participant="01", resume=True,
                    observer=other)
    assert _digest(folder) == before


def test_resume_of_a_session_that_never_reached_its_first_trial_starts_it(tmp_path):
    class FailsToCalibrate(BackendBase):
        name = "fails-to-calibrate"

        def calibrate(self):
            raise DataError("no refresh interval measured")

        def present(self, trial, stimulus):
            raise AssertionError("never presented")

    register_backend("fails-to-calibrate", lambda context, options: FailsToCalibrate(),
                     replace=True, observer="bistable-coherence")
    with pytest.raises(DataError, match="no refresh interval"):
        run_session(PRERUN, dataset_root=tmp_path, participant="01",
                    backend="fails-to-calibrate")
    recorder = SessionRecorder(DatasetWriter(tmp_path), "01", "1", PRERUN.task)
    assert recorder.exists() and recorder.beh_rows() == []
    plan_trials = recorder.load_plan()["trials"]
    result = run_session(PRERUN, dataset_root=tmp_path, participant="01", resume=True,
                         observer=None, backend="simulated")
    assert result.recorded_now == 8
    assert [r["condition"] for r in recorder.beh_rows()] == [t["condition"] for t in plan_trials]
    # resume also starts a session that does not exist at all
    fresh = run_session(PRERUN, dataset_root=tmp_path, participant="02", resume=True)
    assert fresh.recorded_now == 8 and not fresh.resumed


def test_resume_without_seed_uses_the_saved_one(tmp_path):
    _crash_at(tmp_path, PRERUN, "01", trial=3, seed=5)  # started with --seed 5
    recorder = SessionRecorder(DatasetWriter(tmp_path), "01", "1", PRERUN.task)
    resumed = run_session(PRERUN, dataset_root=tmp_path, participant="01", resume=True,
                          observer={"kind": "audio-visual-direction", "parameters": {}})
    assert resumed.seed == 5 and resumed.recorded_now == 6
    assert [r["trial"] for r in recorder.beh_rows()] == list(range(1, 9))
    with pytest.raises(DataError, match="--seed 6 differs from the seed 5 this session was "
                                        "started with .*omit --seed to use it"):
        run_session(PRERUN, dataset_root=tmp_path, participant="01", resume=True, seed=6)
    with pytest.raises(DataError, match="the study seed 9 gives this session the seed"):
        run_session(PRERUN, dataset_root=tmp_path, participant="01", resume=True, seed_base=9)


def test_the_dependency_comes_from_the_session_that_finished_last(tmp_path):
    observer = {"kind": "audio-visual-direction", "parameters": {}, "seed": None}
    for label in ("10", "2"):  # session 2 finishes last; "10" < "2" as text
        run_session(PRERUN, dataset_root=tmp_path, participant="01", session=label,
                    observer=observer)
    assert resolve_dependency(CONTEXT, tmp_path, "01", "3").source == "sub-01/ses-2"
    assert resolve_dependency(CONTEXT, tmp_path, "01", "10").source == "sub-01/ses-10"
    run_session(PRERUN, dataset_root=tmp_path, participant="01", session="11",
                observer=observer)
    assert resolve_dependency(CONTEXT, tmp_path, "01", "3").source == "sub-01/ses-11"
    _crash_at(tmp_path, PRERUN, "01", trial=2, session="12")  # unfinished: never used
    assert resolve_dependency(CONTEXT, tmp_path, "01", "3").source == "sub-01/ses-11"


# ------------------------------------------------------------------------------------------
# backends


def test_backend_registry_and_a_custom_backend(tmp_path):
    class Scripted(BackendBase):
        name = "scripted"

        def present(self, trial, stimulus):
            return ResponseTimeline.from_intervals([(1.0, 11.0, "A"), (11.0, 12.0, "both"),
                                                    (12.0, 30.0, "B")], stimulus.duration_s,
                                                   meta={"dropped_frames": 2})

    register_backend("scripted", lambda context, options: Scripted(), replace=True,
                     description="test")
    assert {"simulated", "replay", "scripted"} <= set(available_backends())
    result = run_session(PRERUN, dataset_root=tmp_path, participant="01", backend="scripted",
                         participant_info={"age": 30, "sex": "M"})
    rows = SessionRecorder(DatasetWriter(tmp_path), "01", "1", PRERUN.task).beh_rows()
    assert all(r["percent_a"] == pytest.approx(100 * 10 / 30) for r in rows)
    assert {r["dropped_frames"] for r in rows} == {2} and result.recorded_now == 8
    events = SessionRecorder(DatasetWriter(tmp_path), "01", "1", PRERUN.task).events_rows(1)
    keys = [e["key"] for e in events if e["trial"] == 1 and e["trial_type"] == "response"]
    assert keys == [None, "q", "q+p", "p"]
    participant = DatasetWriter(tmp_path).participant("01")
    assert participant["observer"] == "human" and participant["age"] == 30
    with pytest.raises(ConfigError, match="already registered"):
        register_backend("scripted", lambda c, o: Scripted())
    with pytest.raises(ConfigError, match="unknown backend 'window3d'.*simulated"):
        create_backend("window3d", None)
    with pytest.raises(ConfigError, match="simulated observer was given"):
        run_session(PRERUN, dataset_root=tmp_path, participant="02", backend="scripted",
                    observer={"kind": "bistable-coherence"})


def test_replay_reproduces_a_recorded_session(tmp_path):
    run_session(CONTEXT, dataset_root=tmp_path / "a", participant="03", run_dependencies=True)
    run_session(PRERUN, dataset_root=tmp_path / "b", participant="03", backend="replay",
                backend_options={"replay_from": tmp_path / "a"},
                seed=SessionRecorder(DatasetWriter(tmp_path / "a"), "03", "1",
                                     PRERUN.task).load_plan()["seed"])
    a = SessionRecorder(DatasetWriter(tmp_path / "a"), "03", "1", PRERUN.task)
    b = SessionRecorder(DatasetWriter(tmp_path / "b"), "03", "1", PRERUN.task)
    # the same answers, to the microsecond resolution of the TSV times
    for got, want in zip(_measures(b.beh_rows()), _measures(a.beh_rows()), strict=True):
        assert got[:2] == want[:2] and got[-1] == want[-1]
        assert got[2:5] == pytest.approx(want[2:5], abs=1e-4)
    assert [(e["trial_type"], e["response"]) for e in b.events_rows(1)] == \
        [(e["trial_type"], e["response"]) for e in a.events_rows(1)]
    assert DatasetWriter(tmp_path / "b").participant("03")["observer"] == "audio-visual-direction"
    with pytest.raises(DataError, match="recorded condition"):
        run_session(PRERUN, dataset_root=tmp_path / "c", participant="03", backend="replay",
                    backend_options={"replay_from": tmp_path / "a"}, seed=1)
    with pytest.raises(ConfigError, match="needs replay_from"):
        run_session(PRERUN, dataset_root=tmp_path / "d", participant="03", backend="replay")


# ------------------------------------------------------------------------------------------
# studies


def test_simulated_study_draws_each_subject_from_the_population(tmp_path):
    results = run_study(CONTEXT, dataset_root=tmp_path / "s", n_participants=3, seed=11)
    assert [r.participant for r in results] == ["01", "02", "03"]
    participants = DatasetWriter(tmp_path / "s").participants()
    parameters = [json.loads(p["observer_parameters"]) for p in participants]
    assert len({p["visual_weight"] for p in parameters}) == 3
    assert all(p["observer"] == "audio-visual-direction" for p in participants)
    assert all(r.dependency is not None for r in results)  # each ran its own pre-run
    again = run_study(CONTEXT, dataset_root=tmp_path / "t", n_participants=3, seed=11)
    assert [r.summary.overall for r in again] == [r.summary.overall for r in results]
    assert [r.dependency.level for r in again] == [r.dependency.level for r in results]
    # the same simulated subjects can go on to another experiment (the visual-coherence one)
    more = run_study("context-auditory-on-visual", dataset_root=tmp_path / "s",
                     n_participants=3, seed=11)
    assert [r.observer["parameters"] for r in more] == parameters
    assert study_labels(12)[-1] == "12" and study_labels(3, first=99) == ["099", "100", "101"]


# ------------------------------------------------------------------------------------------
# the command line


def test_cli_session_study_and_errors(tmp_path, capsys):
    data = str(tmp_path / "data")
    assert cli.main(["run", "prerun-ambiguity", "--participant", "01", "--backend",
                     "simulated", "--data", data, "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "8 trial(s) recorded now" in out and "per condition" in out
    assert cli.main(["run", "prerun-ambiguity", "--participant", "01", "--backend",
                     "simulated", "--data", data, "--resume", "--no-progress"]) == 0
    assert "already finished" in capsys.readouterr().out
    assert cli.main(["run", "prerun-ambiguity", "--participant", "01", "--backend",
                     "simulated", "--data", data, "--no-progress"]) == 2
    assert "--resume" in capsys.readouterr().err
    assert cli.main(["run", "exp3-plaid-coherence", "--participants", "2", "--backend",
                     "simulated", "--data", data, "--no-progress", "--seed", "4"]) == 0
    out = capsys.readouterr().out
    assert "2 simulated participants" in out and "group means" in out
    for argv, message in [
        (["--participant", "Jane Doe", "--backend", "simulated"], "participant label"),
        (["--participants", "2", "--backend", "replay"], "needs --backend simulated"),
        (["--backend", "simulated"], "either --participant"),
        (["--participant", "09", "--backend", "nope"], "unknown backend 'nope'"),
    ]:
        assert cli.main(["run", "prerun-ambiguity", "--data", data, "--no-progress",
                         *argv]) == 2
        assert message in capsys.readouterr().err
    assert cli.main(["run", "--list-protocols"]) == 0
    assert "context-visual-on-auditory" in capsys.readouterr().out
    assert cli.main(["run", "--list-backends"]) == 0
    assert "simulated" in capsys.readouterr().out


def test_without_a_backend_for_people_the_cli_says_how_to_simulate(monkeypatch, tmp_path, capsys):
    import impep.experiments.backends as backends

    registry = {k: v for k, v in backends._REGISTRY.items() if k not in ("window", "browser")}
    monkeypatch.setattr(backends, "_REGISTRY", registry)
    monkeypatch.setattr(backends, "_PLUGINS_LOADED", True)
    assert cli.main(["run", "prerun-ambiguity", "--participant", "01", "--data",
                     str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "no presentation backend for people" in err and "--backend simulated" in err


def test_a_broken_plugin_does_not_stop_the_simulated_backend(monkeypatch):
    """A backend entry point that fails to load is recorded and named; the others still work."""
    import importlib.metadata

    import impep.experiments.backends as backends

    broken = importlib.metadata.EntryPoint(
        name="window", value="impep.experiments.presentation:no_such_factory",
        group="impep.backends")
    monkeypatch.setattr(importlib.metadata, "entry_points", lambda group: [broken])
    registry = {k: v for k, v in backends._REGISTRY.items() if k not in ("window", "browser")}
    monkeypatch.setattr(backends, "_REGISTRY", registry)
    monkeypatch.setattr(backends, "_PLUGINS_LOADED", False)
    monkeypatch.setattr(backends, "PLUGIN_ERRORS", {})
    assert "simulated" in available_backends() and "window" not in available_backends()
    key = "impep.experiments.presentation:no_such_factory"
    assert backends.PLUGIN_ERRORS[key].startswith("AttributeError: ")
    with pytest.raises(ConfigError, match=f"{key} failed to load"):
        create_backend("window", None)


def test_the_presentation_backends_arrive_through_the_entry_points():
    from importlib.metadata import entry_points

    points = {p.name: p.value for p in entry_points(group="impep.backends")}
    assert points == {"window": "impep.experiments.presentation:window_backend",
                      "browser": "impep.experiments.presentation:browser_backend"}
    listed = available_backends()
    assert {"window", "browser", "simulated", "replay"} <= set(listed)
    assert listed["window"].startswith("native vsync'ed full-screen window")
