"""Tests of analysis.load on datasets the real runner writes, damaged copies and eye tracking."""

from __future__ import annotations

import gzip
import json
import shutil

import numpy as np
import pytest

from impep.analysis.load import load_dataset, observer_data
from impep.analysis.metrics import timeline_measures
from impep.analysis.schema import observer_trial_from_row, protocol_audio_params
from impep.models.errors import DataError
from impep.models.observers import AudioVisualDirectionObserver


def test_loads_trials_intervals_and_participants(context_study):
    data = load_dataset(context_study)
    assert data.errors == []
    assert set(data.tasks) == {"contextvisualonauditory", "prerunambiguity"}
    context = data.trials[data.trials.task == "contextvisualonauditory"]
    assert len(context) == 3 * 60  # 2 runs x 5 sequences x 6 conditions (sec. 3.2.2)
    assert set(data.trials["participant_id"]) == {"sub-01", "sub-02", "sub-03"}
    assert data.protocol_name("contextvisualonauditory") == "context-visual-on-auditory"
    truth = data.observer_parameters()
    assert set(truth) == {"sub-01", "sub-02", "sub-03"} and "visual_weight" in truth["sub-01"]
    # the intervals rebuild each trial's recorded percentages exactly
    first = context.iloc[0]
    lines = data.intervals[(data.intervals.participant_id == first.participant_id)
                           & (data.intervals.task == first.task)
                           & (data.intervals.trial == first.trial)]
    assert lines["start_s"].min() == pytest.approx(0.0, abs=1e-6)
    m = timeline_measures(zip(lines.start_s, lines.end_s, lines.state, strict=True),
                          first.stimulus_duration)
    for key in ("percent_a", "percent_b", "percent_none"):
        assert m[key] == pytest.approx(first[key], abs=1e-4)


def test_observer_trials_equal_the_runner_stimuli(context_study):
    from impep.experiments.protocol import load_protocol
    from impep.experiments.runner import Trial, build_stimulus

    data = load_dataset(context_study)
    folder = context_study / "sub-02" / "ses-1"
    plan = json.loads((folder / "sub-02_ses-1_task-contextvisualonauditory_trials.json")
                      .read_text())
    protocol = load_protocol(folder / "sub-02_ses-1_task-contextvisualonauditory_protocol.toml")
    rows = data.trials[(data.trials.participant_id == "sub-02")
                       & (data.trials.task == "contextvisualonauditory")].set_index("trial")
    copy = data.protocols[("02", "1", "contextvisualonauditory")]
    for item in plan["trials"][:8]:
        reference = build_stimulus(protocol, Trial.from_dict(item)).observer_trial()
        ours = observer_trial_from_row(
            rows.loc[item["number"]].to_dict() | {"trial": item["number"]},
            protocol_audio_params(copy))
        assert ours.report == reference.report
        assert ours.orientation_deg == reference.orientation_deg
        assert ours.visual_direction == reference.visual_direction
        np.testing.assert_array_equal(ours.audio_ild_db, reference.audio_ild_db)
    subjects = observer_data(data, AudioVisualDirectionObserver)
    assert [s.subject for s in subjects] == ["01", "02", "03"]
    assert all(len(s.trials) == len(s.responses) == 68 for s in subjects)  # 8 pre-run + 60


def test_malformed_row_names_file_and_line_and_lenient_loads_the_rest(context_study, tmp_path):
    root = tmp_path / "damaged"
    shutil.copytree(context_study, root)
    beh = root / "sub-02/ses-1/beh/sub-02_ses-1_task-contextvisualonauditory_run-1_beh.tsv"
    lines = beh.read_text().split("\n")
    fields = lines[3].split("\t")
    fields[17] = "lots"  # percent_a
    lines[3] = "\t".join(fields)
    beh.write_text("\n".join(lines))
    with pytest.raises(DataError) as info:
        load_dataset(root)
    assert "sub-02_ses-1_task-contextvisualonauditory_run-1_beh.tsv:4" in str(info.value)
    data = load_dataset(root, strict=False)
    assert len(data.errors) == 1 and data.errors[0].line == 4
    assert len(data.trials) == 3 * 68 - 30  # only the damaged run is missing


def test_missing_events_file_is_named(context_study, tmp_path):
    root = tmp_path / "missing"
    shutil.copytree(context_study, root)
    events = root / "sub-01/ses-1/beh/sub-01_ses-1_task-prerunambiguity_run-1_events.tsv"
    events.unlink()
    with pytest.raises(DataError, match="run-1_events.tsv: file not found"):
        load_dataset(root)
    with pytest.raises(DataError, match="not a directory"):
        load_dataset(tmp_path / "nowhere")


@pytest.mark.parametrize("name", [
    "sub-02/ses-1/beh/sub-02_ses-1_task-contextvisualonauditory_run-1_beh.tsv",
    "sub-02/ses-1/beh/sub-02_ses-1_task-contextvisualonauditory_run-1_events.tsv",
    "participants.tsv",
    "dataset_description.json",
    "sub-02/ses-1/sub-02_ses-1_task-contextvisualonauditory_protocol.toml",
])
def test_a_non_utf8_byte_is_a_data_error_naming_file_and_line(context_study, tmp_path, name):
    """A stray non-UTF-8 byte raised UnicodeDecodeError (traceback, rc 1)."""
    root = tmp_path / "latin1"
    shutil.copytree(context_study, root)
    path = root / name
    data = path.read_bytes()
    cut = data.index(b"\n") + 1  # the first byte of line 2
    path.write_bytes(data[:cut] + b"\xe9" + data[cut:])  # a Latin-1 e-acute
    with pytest.raises(DataError, match="not UTF-8 text: byte 0xe9") as info:
        load_dataset(root)
    assert f"{path.name}:2:" in str(info.value)
    lenient = load_dataset(root, strict=False)  # the rest still loads (the protocol copy is
    assert {e.path for e in lenient.errors} == {str(path)}  # reported for each of its runs)
    assert len(lenient.trials) >= 3 * 68 - 60


def test_unreadable_paths_are_data_errors(context_study, tmp_path):
    root = tmp_path / "folder"
    shutil.copytree(context_study, root)
    events = root / "sub-01/ses-1/beh/sub-01_ses-1_task-prerunambiguity_run-1_events.tsv"
    events.unlink()
    events.mkdir()  # a folder where the file should be
    with pytest.raises(DataError, match="run-1_events.tsv: cannot read"):
        load_dataset(root)
    assert len(load_dataset(root, strict=False).errors) == 1


def _eyetracking_dataset(root, *, with_events: bool):
    """A BIDS dataset with one eye-tracking recording: 2 s at 500 Hz, three fixations."""
    (root / "dataset_description.json").write_text('{"Name": "eye", "BIDSVersion": "1.10.0"}')
    (root / "participants.tsv").write_text("participant_id\nsub-07\n")
    beh = root / "sub-07" / "ses-1" / "beh"
    beh.mkdir(parents=True)
    t_ms = 1000.0 + np.arange(1000) * 2.0  # device clock in ms
    x = np.select([t_ms < 1600, t_ms < 2400], [300.0, 700.0], 500.0)
    y = np.full_like(x, 384.0)
    x[(t_ms >= 1300) & (t_ms < 1320)] = np.nan  # 20 ms track loss inside the first fixation
    stem = "sub-07_ses-1_task-freeviewing_run-1_recording-eye1"
    with gzip.open(beh / f"{stem}_physio.tsv.gz", "wt") as handle:
        for row in zip(t_ms, x, y, np.full_like(x, 3.1), strict=True):
            handle.write("\t".join("n/a" if np.isnan(v) else f"{v:.3f}" for v in row) + "\n")
    (beh / f"{stem}_physio.json").write_text(json.dumps({
        "PhysioType": "eyetrack", "SamplingFrequency": 500, "StartTime": 0.5,
        "Columns": ["timestamp", "x_coordinate", "y_coordinate", "pupil_size"],
        "timestamp": {"Units": "ms"}, "RecordedEye": "right",
        "SampleCoordinateSystem": "gaze-on-screen", "SampleCoordinateUnits": "pixel",
        "ScreenSize": [0.4, 0.3], "ScreenResolution": [1024, 768], "ScreenDistance": 0.6}))
    if with_events:
        with gzip.open(beh / f"{stem}_physioevents.tsv.gz", "wt") as handle:
            handle.write("1000\t600\tfixation\tn/a\tn/a\n1600\t800\tfixation\tn/a\tn/a\n")
        (beh / f"{stem}_physioevents.json").write_text(json.dumps(
            {"Columns": ["onset", "duration", "trial_type", "blink", "message"]}))


def test_eye_tracking_samples_and_detected_fixations(tmp_path):
    _eyetracking_dataset(tmp_path, with_events=False)
    data = load_dataset(tmp_path)
    assert len(data.recordings) == 1 and data.recordings[0].recording == "eye1"
    ppd = data.recordings[0].pixels_per_degree
    assert ppd == pytest.approx(1024 / 0.4 * 0.6 * np.tan(np.radians(1)))
    assert len(data.gaze) == 1000
    assert data.gaze["time_s"].iloc[0] == pytest.approx(0.5)  # StartTime; ms -> s
    assert data.gaze["time_s"].iloc[-1] == pytest.approx(0.5 + 1.998)
    fixations = data.fixations
    assert list(fixations["source"].unique()) == ["ivt"]
    assert len(fixations) == 3  # the 20 ms gap is bridged, the saccades split
    np.testing.assert_allclose(fixations["x"], [300, 700, 500], atol=1e-6)
    assert fixations["onset"].iloc[1] == pytest.approx(0.5 + 0.6, abs=0.01)


def test_tracker_fixation_events_are_used_when_present(tmp_path):
    _eyetracking_dataset(tmp_path, with_events=True)
    fixations = load_dataset(tmp_path).fixations
    assert list(fixations["source"].unique()) == ["physioevents"]
    np.testing.assert_allclose(fixations["onset"], [0.5, 1.1])
    np.testing.assert_allclose(fixations["duration"], [0.6, 0.8])


def test_bad_eye_tracking_file_is_reported(tmp_path):
    _eyetracking_dataset(tmp_path, with_events=False)
    physio = next(tmp_path.glob("sub-07/ses-1/beh/*_physio.tsv.gz"))
    with gzip.open(physio, "at") as handle:
        handle.write("2999\t1\n")
    with pytest.raises(DataError, match=r"physio.tsv.gz:1001: expected 4 fields"):
        load_dataset(tmp_path)
    assert len(load_dataset(tmp_path, strict=False).errors) == 1


@pytest.mark.parametrize("suffix", ["physioevents", "physio"])
def test_truncated_gzip_recordings_are_data_errors(tmp_path, suffix):
    """Half a .tsv.gz (a crash while recording) raised EOFError from
    load_dataset, even with strict=False."""
    _eyetracking_dataset(tmp_path, with_events=True)
    path = next(tmp_path.glob(f"sub-07/ses-1/beh/*_{suffix}.tsv.gz"))
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])
    with pytest.raises(DataError, match="truncated or corrupt gzip") as info:
        load_dataset(tmp_path)
    assert path.name in str(info.value)
    lenient = load_dataset(tmp_path, strict=False)
    assert len(lenient.errors) == 1 and lenient.errors[0].path == str(path)
    if suffix == "physioevents":  # the samples are intact: fixations detected from them
        assert list(lenient.fixations["source"].unique()) == ["ivt"]
    else:
        assert lenient.gaze.empty


def test_free_viewing_layout_with_inherited_sidecars(tmp_path):
    """The free-viewing writer's layout (sec. 6.2.1): one run per room, task-level sidecars,
    tracker fixations without positions, a head trajectory, beh rows without ch. 3 columns."""
    (tmp_path / "dataset_description.json").write_text('{"Name": "vr", "BIDSVersion": "1.11"}')
    (tmp_path / "participants.tsv").write_text("participant_id\nsub-01\n")
    beh = tmp_path / "sub-01" / "ses-1" / "beh"
    beh.mkdir(parents=True)
    task = "sub-01_ses-1_task-freeviewingvr"
    run = f"{task}_run-1"
    t = np.arange(0.0, 1.0, 0.002)
    x = np.where(t < 0.5, 200.0, 600.0)
    with gzip.open(beh / f"{run}_recording-eye1_physio.tsv.gz", "wt") as handle:
        handle.writelines(f"{a:.3f}\t{b:.1f}\t384.0\tn/a\n" for a, b in zip(t, x, strict=True))
    with gzip.open(beh / f"{run}_recording-eye1_physioevents.tsv.gz", "wt") as handle:
        handle.write("0.000\tn/a\ttrial\ttrial 1 start scene office\n"
                     "0.000\t0.480\tfixation\tx=200.0 y=384.0\n"
                     "0.520\t0.478\tfixation\tx=600.0 y=384.0\n")
    with gzip.open(beh / f"{run}_recording-head_physio.tsv.gz", "wt") as handle:
        handle.write("0.0\t0.0\t1\t0.1\t0.0\t0.0\t0.0\t1.45\t0.0\tn/a\tn/a\n"
                     "0.5\t0.5\t1\t0.2\t0.0\t0.0\t0.0\t1.45\t0.0\t0.01\t0.0\n")
    (beh / f"{task}_recording-eye1_physio.json").write_text(json.dumps({
        "PhysioType": "eyetrack", "SamplingFrequency": 500.0, "StartTime": 0.0,
        "Columns": ["timestamp", "x_coordinate", "y_coordinate", "pupil_size"],
        "timestamp": {"Units": "s"}, "SampleCoordinateSystem": "gaze-on-screen",
        "SampleCoordinateUnits": "pixel", "ScreenSize": [0.4, 0.3],
        "ScreenResolution": [1024, 768], "ScreenDistance": 0.6}))
    (beh / f"{task}_recording-eye1_physioevents.json").write_text(json.dumps(
        {"Columns": ["onset", "duration", "trial_type", "message"], "OnsetSource": "timestamp"}))
    (beh / f"{task}_recording-head_physio.json").write_text(json.dumps({
        "PhysioType": "generic", "StartTime": 0.0, "timestamp": {"Units": "s"},
        "Columns": ["timestamp", "scene_time", "trial", "head_pan", "head_tilt", "head_roll",
                    "head_x", "head_y", "head_z", "gaze_azimuth", "gaze_elevation"]}))
    (beh / f"{run}_beh.tsv").write_text("trial\trun\tattempt\tscene\tended_by\n"
                                        "1\t1\t1\toffice\tkey\n")
    data = load_dataset(tmp_path)
    assert data.trials.empty and data.viewing.loc[0, "scene"] == "office"
    fixations = data.fixations
    assert list(fixations["source"]) == ["physioevents", "physioevents"]
    np.testing.assert_allclose(fixations["x"], [200.0, 600.0])
    assert list(data.head["head_pan"]) == [0.1, 0.2] and np.isnan(data.head["gaze_azimuth"][0])


@pytest.mark.parametrize("cell, message", [
    ('{"visual_weight": 2.0, "leftward_b', "is not JSON"),
    ("[1, 2]", "JSON object"),
    ('{"visual_weight": "two"}', "visual_weight must be a number"),
])
def test_a_broken_observer_parameters_cell_fails_at_load_time(context_study, tmp_path, cell,
                                                               message):
    """A truncated JSON cell raised JSONDecodeError from
    Dataset.observer_parameters, which impep fit observer called after the whole fit."""
    root = tmp_path / "cells"
    shutil.copytree(context_study, root)
    path = root / "participants.tsv"
    lines = path.read_text().split("\n")
    header = lines[0].split("\t")
    fields = lines[2].split("\t")
    fields[header.index("observer_parameters")] = cell
    lines[2] = "\t".join(fields)
    path.write_text("\n".join(lines))
    with pytest.raises(DataError, match=f"participants.tsv: observer_parameters of sub-02.*"
                                        f"{message}"):
        load_dataset(root)
    lenient = load_dataset(root, strict=False)
    assert len(lenient.errors) == 1
    assert set(lenient.observer_parameters()) == {"sub-01", "sub-03"}  # the cell is emptied


def test_a_trial_without_response_rows_is_named(context_study, tmp_path):
    """A trial with no response rows got an empty time line and the fit
    failed inside its job with a message naming no subject, trial or file."""
    root = tmp_path / "no-responses"
    shutil.copytree(context_study, root)
    events = root / "sub-03/ses-1/beh/sub-03_ses-1_task-contextvisualonauditory_run-2_events.tsv"
    lines = events.read_text().split("\n")
    header = lines[0].split("\t")
    trial_at, kind_at = header.index("trial"), header.index("trial_type")
    rows = [line.split("\t") for line in lines[1:] if line]
    first = rows[0][trial_at]
    kept = [r for r in rows if not (r[trial_at] == first and r[kind_at] == "response")]
    events.write_text("\n".join([lines[0], *("\t".join(r) for r in kept)]) + "\n")
    data = load_dataset(root)
    with pytest.raises(DataError, match=f"sub-03 task contextvisualonauditory trial {first} has "
                                        "no response rows") as info:
        observer_data(data, AudioVisualDirectionObserver)
    assert str(info.value).startswith(str(events))
