"""The BIDS column schema shared by the writer (experiments.data) and the reader (analysis)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from impep.analysis.schema import (
    BEH_COLUMNS,
    BIDSIGNORE,
    EVENTS_COLUMNS,
    NA,
    PARTICIPANTS_COLUMNS,
    Column,
    check_label,
    column,
    decode_text,
    encode_text,
    format_row,
    header,
    names,
    parse_row,
    read_table,
    run_file,
    session_file,
    sidecar,
    task_sidecar,
)
from impep.models.errors import ConfigError, DataError


def test_events_start_with_onset_and_duration_and_every_column_is_described():
    assert names(EVENTS_COLUMNS)[:3] == ("onset", "duration", "trial_type")
    for columns in (EVENTS_COLUMNS, BEH_COLUMNS, PARTICIPANTS_COLUMNS):
        assert len(set(names(columns))) == len(columns)
        document = sidecar(columns)
        for c in columns:
            assert document[c.name]["Description"]
            if c.dtype == "float" and c.name not in ("observer_parameters",):
                assert c.unit or c.name.startswith("orientation"), c.name
    assert sidecar(EVENTS_COLUMNS)["onset"]["Units"] == "s"
    assert set(sidecar(EVENTS_COLUMNS)["response"]["Levels"]) == {"A", "B", "both", "none"}
    assert column(BEH_COLUMNS, "percent_a").unit == "%"
    # onset/duration belong to _events.tsv in BIDS; the trial table uses its own names
    assert "onset" not in names(BEH_COLUMNS) and "duration" not in names(BEH_COLUMNS)


def test_sidecar_levels_override_and_extra_keys():
    document = sidecar(EVENTS_COLUMNS, levels={"response": {"A": "coherent"}},
                       extra={"TaskName": "x"})
    assert list(document)[0] == "TaskName"
    assert document["response"]["Levels"] == {"A": "coherent"}


def test_format_and_parse_round_trip_with_na():
    row = {"onset": 1.25, "duration": 0.5, "trial_type": "response", "trial": 3,
           "response": "both", "key": "q+p"}
    line = format_row(EVENTS_COLUMNS, row)
    assert line.endswith("\n") and line.count("\t") == len(EVENTS_COLUMNS) - 1
    back = parse_row(EVENTS_COLUMNS, line.rstrip("\n").split("\t"), names(EVENTS_COLUMNS))
    assert back == row
    partial = format_row(EVENTS_COLUMNS, {"onset": 0, "duration": 1, "trial_type": "stimulus",
                                          "trial": 1})
    assert partial.rstrip("\n").split("\t")[-2:] == [NA, NA]


@pytest.mark.parametrize("row, message", [
    ({"onset": 0, "duration": 1, "trial_type": "pause", "trial": 1}, "must be one of"),
    ({"onset": 0, "duration": 1, "trial_type": "stimulus", "trial": 1.5}, "integer"),
    ({"onset": math.inf, "duration": 1, "trial_type": "stimulus", "trial": 1}, "finite"),
    ({"duration": 1, "trial_type": "stimulus", "trial": 1}, "must have a value"),
    ({"onset": 0, "duration": 1, "trial_type": "stimulus", "trial": 1, "extra": 2}, "not columns"),
    ({"onset": 0, "duration": 1, "trial_type": "stimulus", "trial": 1, "key": "a\x0bb"},
     r"column 'key' may not contain U\+000B \(character 2 of 'a\\x0bb'\)"),
    ({"onset": 0, "duration": 1, "trial_type": "stimulus", "trial": 1, "key": "a\u2028b"},
     r"U\+2028"),
])
def test_format_rejects_values_the_schema_refuses(row, message):
    with pytest.raises(ConfigError, match=message):
        format_row(EVENTS_COLUMNS, row)


@given(st.floats(-1e6, 1e6), st.integers(-10**9, 10**9),
       st.text(alphabet=st.characters(blacklist_categories=("Cc", "Cs")), max_size=20))
def test_values_survive_the_tsv(number, integer, text):
    columns = (Column("x", "float", "x", unit="s"), Column("k", "int", "k"),
               Column("t", "str", "t"))
    if text == NA:
        text = "x"
    line = format_row(columns, {"x": number, "k": integer, "t": text})
    back = parse_row(columns, line.rstrip("\n").split("\t"), names(columns))
    assert back["x"] == pytest.approx(number, abs=1e-6) and back["k"] == integer
    assert back["t"] == text


_CELL_TEXT = st.text(alphabet=st.one_of(
    st.sampled_from("\t\n\r\\nrt"), st.characters(blacklist_categories=("Cc", "Cs", "Zl",
                                                                       "Zp"))), max_size=30)


@given(_CELL_TEXT)
def test_tabs_newlines_and_backslashes_round_trip_through_one_cell(text):
    """Text with tabs, newlines, carriage returns and backslashes is written as one cell of
    one line (two-character escapes) and read back exactly."""
    if text == NA:
        text = "x"
    columns = (Column("trial", "int", "t", nullable=False), Column("t", "str", "t"))
    line = format_row(columns, {"trial": 1, "t": text})
    assert line.count("\n") == 1 and line.count("\t") == 1 and "\r" not in line
    assert parse_row(columns, line.rstrip("\n").split("\t"), names(columns))["t"] == text
    assert decode_text(encode_text(text)) == text


def test_escapes_are_the_documented_two_characters(tmp_path):
    text = "Look at it;\nthen press\tSPACE (C:\\new\\ \\n\r)"
    assert encode_text(text) == "Look at it;\\nthen press\\tSPACE (C:\\\\new\\\\ \\\\n\\r)"
    assert decode_text("C:\\data") == "C:\\data"        # a backslash before another letter
    path = tmp_path / "x_beh.tsv"
    columns = (Column("trial", "int", "t", nullable=False), Column("t", "str", "t"))
    path.write_text(header(columns) + format_row(columns, {"trial": 1, "t": text}))
    assert read_table(path, columns)["t"].tolist() == [text]


def test_read_table_types_and_errors(tmp_path):
    path = tmp_path / "x_events.tsv"
    path.write_text(header(EVENTS_COLUMNS)
                    + format_row(EVENTS_COLUMNS, {"onset": 0, "duration": 1,
                                                  "trial_type": "fixation", "trial": 1})
                    + format_row(EVENTS_COLUMNS, {"onset": 1, "duration": 30,
                                                  "trial_type": "response", "trial": 1,
                                                  "response": "A", "key": "q"}))
    frame = read_table(path, EVENTS_COLUMNS)
    assert list(frame.columns) == list(names(EVENTS_COLUMNS))
    assert str(frame["trial"].dtype) == "Int64" and str(frame["onset"].dtype) == "float64"
    assert frame["response"].isna().tolist() == [True, False]
    with open(path, "a") as handle:
        handle.write("2.0\t1.0\tresponse\t1\tB")  # a write cut short by a crash
    with pytest.raises(DataError, match=r"x_events.tsv:4: .*no newline"):
        read_table(path, EVENTS_COLUMNS)
    path.write_text(header(EVENTS_COLUMNS) + "0.0\t1.0\tresponse\tone\tA\tq\n")
    with pytest.raises(DataError, match=r":2: "):
        read_table(path, EVENTS_COLUMNS)
    path.write_text("onset\ttrial\n0\t1\n")
    with pytest.raises(DataError, match="missing columns"):
        read_table(path, EVENTS_COLUMNS)
    with pytest.raises(DataError, match="not found"):
        read_table(tmp_path / "nothing.tsv", EVENTS_COLUMNS)


@pytest.mark.parametrize("label", ["01", "P07", "abc123"])
def test_good_labels(label):
    assert check_label("participant", label) == label


@pytest.mark.parametrize("label", ["Jane Doe", "sub-01", "p_07", "", "é1", "01\n"])
def test_bad_labels_are_refused(label):
    with pytest.raises(ConfigError, match="participant label"):
        check_label("participant", label)


def test_layout():
    assert run_file("/d", "01", "2", "prerun", 3, "events").as_posix() == \
        "/d/sub-01/ses-2/beh/sub-01_ses-2_task-prerun_run-3_events.tsv"
    sidecar_path = task_sidecar("/d", "01", "2", "prerun", "beh")
    assert sidecar_path.name == "sub-01_ses-2_task-prerun_beh.json"
    path = session_file("/d", "01", "2", "prerun", "trials.json")
    assert path.parent.name == "ses-2"
    assert any(path.match(pattern) for pattern in BIDSIGNORE)


def test_rows_rebuild_exactly_what_the_simulated_observer_saw(tmp_path):
    """The fit path: BIDS rows -> ObserverTrial + time line -> loglik, as in the session."""
    import tomllib

    import numpy as np

    from impep.analysis.schema import observer_trial_from_row, response_intervals
    from impep.experiments.data import DatasetWriter, SessionRecorder
    from impep.experiments.protocol import load_protocol
    from impep.experiments.runner import Trial, build_stimulus, run_session
    from impep.models.observers import AudioVisualDirectionObserver, AudioVisualDirectionParams

    protocol = load_protocol("context-visual-on-auditory")
    result = run_session(protocol, dataset_root=tmp_path, participant="01",
                         run_dependencies=True)
    recorder = SessionRecorder(DatasetWriter(tmp_path), "01", "1", protocol.task)
    audio = tomllib.loads(recorder.protocol_path.read_text())["stimulus"]["audio"]["params"]
    rows = recorder.beh_rows()
    events = recorder.events_rows(1) + recorder.events_rows(2)
    trials = [observer_trial_from_row(r, audio) for r in rows]
    responses = [response_intervals(events, r["trial"], r["stimulus_onset"],
                                    r["stimulus_duration"]) for r in rows]
    plan = [Trial.from_dict(t) for t in recorder.load_plan()["trials"]]
    params = AudioVisualDirectionParams.from_flat(result.observer["parameters"])
    observer = AudioVisualDirectionObserver(params)
    for trial, row, got, timeline in zip(plan, rows, trials, responses, strict=True):
        assert row["trial"] == trial.number and row["condition"] == trial.condition
        seen = build_stimulus(protocol, trial).observer_trial()
        assert got.visual_direction == seen.visual_direction
        assert got.orientation_deg == seen.orientation_deg and got.report == seen.report
        np.testing.assert_array_equal(got.audio_ild_db, seen.audio_ild_db)
        again = observer.simulate(seen, np.random.default_rng(trial.seed))
        assert [s for _, _, s in timeline] == [i.state for i in again]
        np.testing.assert_allclose([e for _, e, _ in timeline], [i.end_s for i in again],
                                   atol=2e-6)
    from_rows = observer.loglik(params, trials, responses)
    in_memory = observer.loglik(params, [build_stimulus(protocol, t).observer_trial()
                                         for t in plan],
                                [observer.simulate(build_stimulus(protocol, t).observer_trial(),
                                                   np.random.default_rng(t.seed)) for t in plan])
    assert from_rows == pytest.approx(in_memory, abs=1e-3)
