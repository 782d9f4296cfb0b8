"""Read a BIDS dataset written by impep (or any with the same columns) into tidy tables.

The layout and columns are those of :mod:`impep.analysis.schema` (what :mod:`impep.experiments.data`
writes): ``participants.tsv``, per run ``..._beh.tsv`` (one row per trial) and
``..._events.tsv`` (fixation, stimulus and one row per response interval, sec. 3.2.2), and BIDS
eye-tracking recordings -- ``..._recording-<label>_physio.tsv[.gz]`` with a JSON sidecar whose
``PhysioType`` is ``eyetrack`` and whose ``Columns`` name ``timestamp``, ``x_coordinate``,
``y_coordinate`` (and optionally ``pupil_size``), plus ``..._physioevents.tsv[.gz]`` when the
tracker's own fixations, saccades and blinks were written.

:func:`load_dataset` returns a :class:`Dataset` of pandas tables:

* ``participants`` -- ``participants.tsv`` (with the simulated observers' parameters);
* ``trials`` -- one row per trial: ``participant_id``, ``session``, ``task``, every
  ``_beh.tsv`` column (conditions, ``percent_a``/``percent_b``/``percent_both``/
  ``percent_none``, ``switches``, ...) and ``protocol``;
* ``intervals`` -- one row per response interval, with ``start_s``/``end_s`` from stimulus
  onset;
* ``gaze`` -- eye-tracking samples, ``time_s`` on the run clock;
* ``fixations`` -- from the physioevents file when it lists fixations (position: the mean of
  the samples inside each, when the file gives none), else detected with
  :func:`impep.analysis.gaze.detect_fixations` (I-VT defaults) from the samples;
* ``head`` -- head trajectories (physio recordings with ``head_pan``/``head_tilt`` columns, the
  viewpoint of the free-viewing trials, Fig. 6.1);
* ``viewing`` -- ``_beh.tsv`` rows of tasks without the ch. 3 response columns (the
  free-viewing VR trials of sec. 6.2.1: scene, stimulus file, how the trial ended, the task
  text, ...), typed and decoded by :data:`impep.analysis.schema.VIEWING_BEH_COLUMNS`.

Sidecars are found beside their file or, by BIDS inheritance, at the task level.

A missing or malformed file raises :class:`impep.models.errors.DataError` naming the file and line;
with ``strict=False`` the error is recorded in ``Dataset.errors`` and the rest still loads.

Examples
--------
>>> import tempfile, pathlib
>>> root = pathlib.Path(tempfile.mkdtemp())
>>> (root / "dataset_description.json").write_text('{"Name": "x", "BIDSVersion": "1.10.0"}')
38
>>> (root / "participants.tsv").write_text("participant_id\\tobserver\\nsub-01\\thuman\\n")
37
>>> load_dataset(root).participants["participant_id"].tolist()
['sub-01']
"""

from __future__ import annotations

import io
import json
import math
import re
import tomllib
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from impep.analysis import schema
from impep.analysis.fixations import ScreenGeometry, detect_fixations
from impep.models.errors import ConfigError, DataError

__all__ = [
    "Dataset",
    "EyeRecording",
    "load_dataset",
    "observer_data",
]

_RUN_FILE = re.compile(r"^sub-(?P<sub>[A-Za-z0-9]+)_ses-(?P<ses>[A-Za-z0-9]+)_task-"
                       r"(?P<task>[A-Za-z0-9]+)_run-(?P<run>\d+)_(?P<suffix>beh|events)\.tsv$")
_PHYSIO_FILE = re.compile(r"^sub-(?P<sub>[A-Za-z0-9]+)(_ses-(?P<ses>[A-Za-z0-9]+))?_task-"
                          r"(?P<task>[A-Za-z0-9]+)(_run-(?P<run>\d+))?_recording-"
                          r"(?P<rec>[A-Za-z0-9]+)_physio\.tsv(\.gz)?$")
_TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9}


@dataclass(eq=False)
class EyeRecording:
    """One eye-tracking recording and its sidecar metadata.

    Attributes
    ----------
    participant_id, session, task : str
    run : int or None
    recording : str
        The ``recording-<label>`` entity (``eye1``, ``eye2``).
    path : Path
    sidecar : dict
        ``SamplingFrequency``, ``StartTime``, ``RecordedEye``, ``SampleCoordinateSystem``,
        ``SampleCoordinateUnits``, ``ScreenSize``, ``ScreenResolution``, ``ScreenDistance``,
        ...
    """

    participant_id: str
    session: str
    task: str
    run: int | None
    recording: str
    path: Path
    sidecar: dict[str, Any]

    @property
    def pixels_per_degree(self) -> float | None:
        """From the screen geometry (:class:`impep.analysis.fixations.ScreenGeometry`), or None."""
        try:
            return ScreenGeometry.from_sidecar(self.sidecar).pixels_per_degree
        except DataError:
            return None


@dataclass(eq=False)
class Dataset:
    """A loaded BIDS dataset (see the module docstring for the tables)."""

    root: Path
    description: dict[str, Any]
    participants: pd.DataFrame
    trials: pd.DataFrame
    intervals: pd.DataFrame
    gaze: pd.DataFrame
    fixations: pd.DataFrame
    recordings: list[EyeRecording] = field(default_factory=list)
    head: pd.DataFrame = field(default_factory=pd.DataFrame)
    viewing: pd.DataFrame = field(default_factory=pd.DataFrame)
    protocols: dict[tuple[str, str, str], dict[str, Any]] = field(default_factory=dict)
    errors: list[DataError] = field(default_factory=list)

    @property
    def tasks(self) -> list[str]:
        """Task labels present in the trials table."""
        return sorted(self.trials["task"].dropna().unique().tolist()) if len(self.trials) else []

    def protocol_name(self, task: str) -> str | None:
        """The protocol (``name`` field) that produced ``task``, if its copy was found."""
        names = self.trials.loc[self.trials["task"] == task, "protocol"].dropna().unique()
        return str(names[0]) if len(names) else None

    def observer_parameters(self) -> dict[str, dict[str, float]]:
        """Simulated subjects' true parameters (``participants.tsv``), by participant_id.

        The column is checked when the dataset is loaded (:func:`load_dataset`), so this does
        not fail after a long fit.

        Raises
        ------
        DataError
            When a cell is not a JSON object of numbers (only for a table not read by
            :func:`load_dataset`).
        """
        out: dict[str, dict[str, float]] = {}
        if "observer_parameters" not in self.participants:
            return out
        path = self.root / "participants.tsv"
        for pid, text in zip(self.participants["participant_id"],
                             self.participants["observer_parameters"], strict=True):
            values = _observer_parameters(pid, text, path)
            if values is not None:
                out[str(pid)] = values
        return out


def _observer_parameters(pid: Any, text: Any, path: Path) -> dict[str, float] | None:
    """One ``observer_parameters`` cell of ``participants.tsv``: None when empty, else a JSON
    object of numbers (flat parameter names)."""
    if not isinstance(text, str) or not text or text == schema.NA:
        return None
    try:
        values = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DataError(f"observer_parameters of {pid} is not JSON ({exc.msg} at character "
                        f"{exc.pos}): {text[:60]!r}{'...' if len(text) > 60 else ''}",
                        path=str(path)) from None
    if not isinstance(values, dict):
        raise DataError(f"observer_parameters of {pid} must be a JSON object of parameter "
                        f"values, got {type(values).__name__}", path=str(path))
    out = {}
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise DataError(f"observer_parameters of {pid}: {name} must be a number, got "
                            f"{value!r}", path=str(path))
        out[str(name)] = float(value)
    return out


def _fail(errors: list[DataError], strict: bool, error: DataError) -> None:
    if strict:
        raise error
    errors.append(error)


def _read_json(path: Path) -> dict[str, Any]:
    text = schema.read_utf8(path)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise DataError(f"invalid JSON: {exc.msg}", path=str(path), line=exc.lineno) from None


def _read_participants(root: Path, errors: list[DataError], strict: bool) -> pd.DataFrame:
    """``participants.tsv``, with each ``observer_parameters`` cell checked now (a broken one
    is an error at load time, not after a fit; with ``strict=False`` it is recorded and the
    cell emptied)."""
    path = root / "participants.tsv"
    frame = schema.read_table(path, schema.PARTICIPANTS_COLUMNS, required=["participant_id"])
    if "observer_parameters" in frame:
        for index, pid, text in zip(frame.index, frame["participant_id"],
                                    frame["observer_parameters"], strict=True):
            try:
                _observer_parameters(pid, text, path)
            except DataError as exc:
                _fail(errors, strict, exc)
                frame.loc[index, "observer_parameters"] = None
    return frame


def _protocol_copy(root: Path, sub: str, ses: str, task: str) -> dict[str, Any] | None:
    path = schema.session_file(root, sub, ses, task, "protocol.toml")
    if not path.exists():
        return None
    text = schema.read_utf8(path)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DataError(f"invalid protocol copy: {exc}", path=str(path)) from None


def _intervals(events: pd.DataFrame, beh: pd.DataFrame, path: Path) -> pd.DataFrame:
    responses = events[events["trial_type"] == "response"].copy()
    onsets = beh.set_index("trial")["stimulus_onset"]
    unknown = sorted(set(responses["trial"].dropna().astype(int)) - set(onsets.index.astype(int)))
    if unknown:
        raise DataError(f"response rows of trials {unknown} have no row in the _beh.tsv",
                        path=str(path))
    stimulus = responses["trial"].astype(int).map(onsets.astype(float).to_dict())
    out = pd.DataFrame({
        "trial": responses["trial"].astype(int).to_numpy(),
        "onset": responses["onset"].astype(float).to_numpy(),
        "duration": responses["duration"].astype(float).to_numpy(),
        "start_s": (responses["onset"].astype(float) - stimulus).to_numpy(),
        "state": responses["response"].astype(str).to_numpy(),
        "key": responses["key"].astype("string").to_numpy()
        if "key" in responses else pd.array([pd.NA] * len(responses), dtype="string"),
    })
    out["end_s"] = out["start_s"] + out["duration"]
    durations = beh.set_index("trial")["stimulus_duration"].astype(float).to_dict()
    out = out.sort_values(["trial", "start_s"], kind="stable").reset_index(drop=True)
    for trial, rows in out.groupby("trial", sort=False):  # the one rebuild, with snapping
        snapped = schema.snap_intervals(
            list(zip(rows["start_s"], rows["end_s"], rows["state"], strict=True)),
            durations[int(trial)])
        out.loc[rows.index, "start_s"] = [s for s, _, _ in snapped]
        out.loc[rows.index, "end_s"] = [e for _, e, _ in snapped]
    return out


def _sidecar_path(path: Path) -> Path:
    """The JSON sidecar of a data file: beside it, else the task-level one without the run
    entity (BIDS inheritance)."""
    own = path.with_name(re.sub(r"\.tsv(\.gz)?$", ".json", path.name))
    if own.exists():
        return own
    inherited = own.with_name(re.sub(r"_run-\d+", "", own.name))
    return inherited if inherited.exists() else own


def _read_physio(path: Path, sidecar: dict[str, Any],
                 required: Sequence[str] = ("timestamp", "x_coordinate", "y_coordinate"),
                 ) -> pd.DataFrame:
    columns = sidecar.get("Columns")
    if not isinstance(columns, list) or not columns:
        raise DataError("the physio sidecar must list its Columns", path=str(path))
    for name in required:
        if name not in columns:
            raise DataError(f"eye-tracking Columns must include {name!r}, got {columns}",
                            path=str(path))
    text = schema.read_utf8(path)
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line:
            continue
        fields = line.split("\t")
        if len(fields) != len(columns):
            raise DataError(f"expected {len(columns)} fields ({', '.join(columns)}), got "
                            f"{len(fields)}", path=str(path), line=number)
        try:
            rows.append([math.nan if f in ("n/a", "") else float(f) for f in fields])
        except ValueError as exc:
            raise DataError(f"not a number: {exc}", path=str(path), line=number) from None
    frame = pd.DataFrame(rows, columns=columns, dtype=float)
    unit = str(sidecar.get("timestamp", {}).get("Units", "s")) if isinstance(
        sidecar.get("timestamp"), dict) else "s"
    scale = _TIME_UNITS.get(unit)
    if scale is None:
        raise DataError(f"timestamp Units must be one of {sorted(_TIME_UNITS)}, got {unit!r}",
                        path=str(path))
    start = float(sidecar.get("StartTime", 0.0) or 0.0)
    stamps = frame["timestamp"].to_numpy()
    first = stamps[0] if len(stamps) else 0.0
    frame["time_s"] = start + (stamps - first) * scale
    if len(frame) > 1 and np.any(np.diff(frame["time_s"].to_numpy()) <= 0):
        raise DataError("timestamps must increase", path=str(path))
    return frame


def _read_physioevents(path: Path, sidecar: dict[str, Any], start_time: float,
                       first_stamp: float, scale: float) -> pd.DataFrame | None:
    if not path.exists():
        return None
    columns = sidecar.get("Columns") or ["onset", "duration", "trial_type", "blink", "message"]
    text = schema.read_utf8(path)  # a truncated .gz (a crash while recording): DataError
    try:
        frame = pd.read_csv(io.StringIO(text), sep="\t", header=None, names=columns,
                            na_values=["n/a"], keep_default_na=False)
    except (ValueError, pd.errors.EmptyDataError) as exc:
        raise DataError(f"malformed physioevents table: {exc}", path=str(path)) from None
    if "onset" not in frame or "trial_type" not in frame:
        raise DataError("physioevents need onset and trial_type columns", path=str(path))
    fixations = frame[frame["trial_type"].astype(str) == "fixation"].copy()
    if fixations.empty:
        return None
    fixations["onset"] = start_time + (fixations["onset"].astype(float) - first_stamp) * scale
    fixations["duration"] = fixations["duration"].astype(float) * scale
    return fixations


def _load_eyetracking(root: Path, beh_folder: Path, errors: list[DataError], strict: bool,
                      recordings: list[EyeRecording], gaze: list[pd.DataFrame],
                      fixations: list[pd.DataFrame], head: list[pd.DataFrame]) -> None:
    for path in sorted(beh_folder.glob("*_physio.tsv*")):
        match = _PHYSIO_FILE.match(path.name)
        if match is None:
            continue
        sidecar_path = _sidecar_path(path)
        run = int(match["run"]) if match["run"] else None
        try:
            sidecar = _read_json(sidecar_path)
            if sidecar.get("PhysioType") != "eyetrack":
                columns = sidecar.get("Columns") or []
                if {"head_pan", "head_tilt"} <= set(columns):  # a head trajectory
                    trajectory = _read_physio(path, sidecar, required=("timestamp",))
                    head.append(trajectory.assign(
                        participant_id=f"sub-{match['sub']}", session=match["ses"] or "",
                        task=match["task"], run=run, recording=match["rec"]))
                continue
            samples = _read_physio(path, sidecar)
        except DataError as exc:
            _fail(errors, strict, exc)
            continue
        recording = EyeRecording(f"sub-{match['sub']}", match["ses"] or "", match["task"], run,
                                 match["rec"], path, sidecar)
        recordings.append(recording)
        labels = {"participant_id": recording.participant_id, "session": recording.session,
                  "task": recording.task, "run": run, "recording": recording.recording}
        gaze.append(samples.assign(**labels))
        unit = sidecar.get("timestamp", {}).get("Units", "s") if isinstance(
            sidecar.get("timestamp"), dict) else "s"
        events_path = Path(str(path).replace("_physio.tsv", "_physioevents.tsv"))
        events_sidecar_path = _sidecar_path(events_path)
        try:
            events_sidecar = (_read_json(events_sidecar_path) if events_sidecar_path.exists()
                              else {})
            listed = _read_physioevents(events_path, events_sidecar,
                                        float(sidecar.get("StartTime", 0.0) or 0.0),
                                        float(samples["timestamp"].iloc[0]) if len(samples)
                                        else 0.0, _TIME_UNITS.get(str(unit), 1.0))
        except (DataError, ValueError) as exc:
            _fail(errors, strict, exc if isinstance(exc, DataError)
                  else DataError(str(exc), path=str(events_path)))
            listed = None
        if listed is not None:
            table = pd.DataFrame({"onset": listed["onset"].to_numpy(float),
                                  "duration": listed["duration"].to_numpy(float)})
            if "x_coordinate" in listed and "y_coordinate" in listed:
                table["x"] = listed["x_coordinate"].to_numpy(float)
                table["y"] = listed["y_coordinate"].to_numpy(float)
            else:  # position from the samples inside each fixation
                times = samples["time_s"].to_numpy()
                positions = []
                for onset, duration in zip(table["onset"], table["duration"], strict=True):
                    inside = (times >= onset - 1e-9) & (times <= onset + duration + 1e-9)
                    with np.errstate(all="ignore"), warnings.catch_warnings():
                        warnings.simplefilter("ignore", RuntimeWarning)
                        positions.append((np.nanmean(samples["x_coordinate"].to_numpy()[inside]),
                                          np.nanmean(samples["y_coordinate"].to_numpy()[inside])))
                table["x"] = [p[0] for p in positions]
                table["y"] = [p[1] for p in positions]
            table["source"] = "physioevents"
        else:
            ppd = recording.pixels_per_degree
            units = str(sidecar.get("SampleCoordinateUnits", "pixel"))
            if units.startswith("deg"):
                ppd = 1.0
            if ppd is None:
                _fail(errors, strict, DataError(
                    "cannot detect fixations: the sidecar gives neither the screen geometry "
                    "(ScreenSize, ScreenResolution, ScreenDistance) nor degree units",
                    path=str(sidecar_path)))
                continue
            table = detect_fixations(samples["time_s"].to_numpy(),
                                     samples["x_coordinate"].to_numpy(),
                                     samples["y_coordinate"].to_numpy(), pixels_per_degree=ppd)
            table["source"] = "ivt"
        fixations.append(table.assign(**labels))


def load_dataset(root: str | Path, strict: bool = True) -> Dataset:
    """Load a BIDS dataset into tidy tables.

    Parameters
    ----------
    root : str or Path
        Dataset root (with ``dataset_description.json``).
    strict : bool
        Raise on the first missing or malformed file (default); with False, record the error
        in ``Dataset.errors`` and load the rest.

    Returns
    -------
    Dataset

    Raises
    ------
    DataError
        Naming the file (and line): no dataset description, an unreadable ``participants.tsv``
        or a malformed ``observer_parameters`` cell in it, a ``_beh.tsv`` without its
        ``_events.tsv``, a malformed row, ...
    """
    root = Path(root)
    errors: list[DataError] = []
    if not root.is_dir():
        raise DataError("not a directory", path=str(root))
    try:
        description = _read_json(root / "dataset_description.json")
    except DataError as exc:
        _fail(errors, strict, exc)
        description = {}
    try:
        participants = _read_participants(root, errors, strict)
    except DataError as exc:
        _fail(errors, strict, exc)
        participants = pd.DataFrame({"participant_id": pd.Series([], dtype="string")})
    trial_tables, interval_tables = [], []
    recordings: list[EyeRecording] = []
    gaze: list[pd.DataFrame] = []
    fixations: list[pd.DataFrame] = []
    head: list[pd.DataFrame] = []
    viewing: list[pd.DataFrame] = []
    protocols: dict[tuple[str, str, str], dict[str, Any]] = {}
    folders = sorted(set(root.glob("sub-*/ses-*/beh")) | set(root.glob("sub-*/beh")))
    for folder in folders:
        for beh_path in sorted(folder.glob("*_beh.tsv")):
            match = _RUN_FILE.match(beh_path.name)
            if match is None:
                continue
            sub, ses, task = match["sub"], match["ses"], match["task"]
            events_path = beh_path.with_name(beh_path.name.replace("_beh.tsv", "_events.tsv"))
            try:
                first_line = schema.read_utf8(beh_path).split("\n", 1)[0]
                if "report" not in first_line.split("\t"):  # not a ch. 3 response task
                    other = schema.read_table(beh_path, schema.VIEWING_BEH_COLUMNS,
                                              required=["trial"])
                    viewing.append(other.assign(participant_id=f"sub-{sub}", session=ses,
                                                task=task, run=int(match["run"])))
                    continue
                beh = schema.read_table(beh_path, schema.BEH_COLUMNS)
                events = schema.read_table(events_path, schema.EVENTS_COLUMNS)
                intervals = _intervals(events, beh, events_path)
                key = (sub, ses, task)
                if key not in protocols:
                    protocols[key] = _protocol_copy(root, sub, ses, task) or {}
            except DataError as exc:
                _fail(errors, strict, exc)
                continue
            labels = {"participant_id": f"sub-{sub}", "session": ses, "task": task}
            beh = beh.assign(**labels)
            beh["protocol"] = protocols[key].get("name")
            trial_tables.append(beh)
            intervals = intervals.assign(**labels, run=int(match["run"]))
            interval_tables.append(intervals)
        _load_eyetracking(root, folder, errors, strict, recordings, gaze, fixations, head)
    trials = (pd.concat(trial_tables, ignore_index=True) if trial_tables
              else pd.DataFrame(columns=["participant_id", "session", "task",
                                         *schema.names(schema.BEH_COLUMNS), "protocol"]))
    front = ["participant_id", "session", "task"]
    trials = trials[front + [c for c in trials.columns if c not in front]]
    intervals = (pd.concat(interval_tables, ignore_index=True) if interval_tables else
                 pd.DataFrame(columns=[*front, "run", "trial", "onset", "duration", "start_s",
                                       "end_s", "state", "key"]))
    intervals = intervals[[*front, "run", "trial", "onset", "duration", "start_s", "end_s",
                           "state", "key"]]
    return Dataset(
        root=root, description=description, participants=participants, trials=trials,
        intervals=intervals,
        gaze=pd.concat(gaze, ignore_index=True) if gaze else pd.DataFrame(
            columns=[*front, "run", "recording", "timestamp", "x_coordinate", "y_coordinate",
                     "time_s"]),
        fixations=pd.concat(fixations, ignore_index=True) if fixations else pd.DataFrame(
            columns=[*front, "run", "recording", "onset", "duration", "x", "y", "source"]),
        recordings=recordings, head=pd.concat(head, ignore_index=True) if head
        else pd.DataFrame(), viewing=pd.concat(viewing, ignore_index=True) if viewing
        else pd.DataFrame(), protocols=protocols, errors=errors)


# ------------------------------------------------------------------ observer fit inputs
def observer_data(dataset: Dataset, observer: Any = None, *,
                  reports: Sequence[str] | None = None, tasks: Sequence[str] | None = None):
    """Each participant's trials and response time lines as
    :class:`impep.analysis.schema.SubjectData`.

    Parameters
    ----------
    dataset : Dataset
    observer : observer class or None
        Keeps the trials whose report the observer can give (its ``reports``).
    reports, tasks : sequence of str or None
        Further restrict to these reports / task labels.

    Raises
    ------
    DataError
        When no trial is left, a trial's stimulus cannot be rebuilt, or a trial has no
        response rows in its ``_events.tsv`` (named with the participant, task and trial).
    """
    allowed = set(reports) if reports is not None else None
    if observer is not None:
        cls = observer if isinstance(observer, type) else type(observer)
        own = set(getattr(cls, "reports", ()))
        allowed = own if allowed is None else allowed & own
    trials = dataset.trials
    if allowed is not None:
        trials = trials[trials["report"].isin(sorted(allowed))]
    if tasks is not None:
        trials = trials[trials["task"].isin(list(tasks))]
    if trials.empty:
        raise DataError(f"no trials with reports {sorted(allowed or [])} in {dataset.root}")
    grouped = dataset.intervals.groupby(["participant_id", "session", "task", "trial"],
                                        sort=False)
    lines = {key: list(zip(frame["start_s"], frame["end_s"], frame["state"], strict=True))
             for key, frame in grouped}
    out = []
    for pid, frame in trials.groupby("participant_id", sort=True):
        items, responses = [], []
        for row in frame.to_dict("records"):
            key = (row["participant_id"], row["session"], row["task"], int(row["trial"]))
            protocol = dataset.protocols.get((pid[4:], row["session"], row["task"]))
            try:
                items.append(schema.observer_trial_from_row(
                    row, schema.protocol_audio_params(protocol)))
            except ConfigError as exc:
                raise DataError(f"{pid} trial {row['trial']} ({row['task']}): {exc}") from exc
            if key not in lines:
                run = row.get("run")
                events = (schema.run_file(dataset.root, pid[4:], row["session"], row["task"],
                                          int(run), "events")
                          if run is not None and not pd.isna(run) else dataset.root)
                raise DataError(f"{pid} task {row['task']} trial {row['trial']} has no response "
                                "rows (trial_type 'response') in its _events.tsv: a trial needs "
                                "its recorded time line to be fitted", path=str(events))
            responses.append(tuple(lines[key]))
        out.append(schema.SubjectData(str(pid[4:] if pid.startswith("sub-") else pid), tuple(items),
                               tuple(responses)))
    return out
