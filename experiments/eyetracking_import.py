"""Write a tracker's own log as BIDS eye-tracking data, laid out as impep's own recordings.

``impep import eyetracking`` (issue 19, "Import") reads a log with
:func:`impep.analysis.eyetrackers.read_tracker_log` and writes, in the session's ``beh`` folder
beside the free-viewing recordings of :mod:`impep.experiments.presentation.eyetracking`
(BIDS 1.11 physio, the eye-tracking extension):

``sub-<p>_ses-<s>_task-<t>_run-<n>_recording-eye<k>_physio.tsv.gz``
    One row per sample, no header, every sample of the file in order: ``timestamp`` (the
    tracker's clock in its own unit, named in the sidecar: ms for EyeLink, μs for Tobii, ns
    for Neon, s for Pupil Core and eyelinkio), ``x_coordinate``, ``y_coordinate`` (n/a:
    invalid sample), ``pupil_size`` (when the tracker exports one) and the further columns
    the file has (velocity, resolution, input port, confidence). Numbers are written with
    the shortest text that reads back to the same value, so what is read equals what the
    tracker wrote. One recording per eye: ``eye1`` the left eye, ``eye2`` the right one of a
    binocular recording (a monocular or combined one is ``eye1``; ``RecordedEye`` says which).
``..._recording-eye<k>_physio.json``
    Beside the file (an import is one run; the free-viewing task-level sidecars stay as they
    are): ``SamplingFrequency``, ``StartTime``, ``Columns``, ``PhysioType: eyetrack``,
    ``RecordedEye``, ``SampleCoordinateSystem``/``Units``, ``EnvironmentCoordinates``,
    ``Manufacturer``, ``ManufacturersModelName``, ``SoftwareVersions``,
    ``DeviceSerialNumber``, ``EyeTrackingMethod``, ``ScreenSize``, ``ScreenDistance`` (m),
    ``ScreenResolution`` and ``ImportedFrom`` (source file, format, its SHA-256, the unknown
    lines counted by their first word, clock offset, notes).
``..._recording-eye<k>_physioevents.tsv.gz`` and ``.json``
    ``onset`` (the samples' clock, ``OnsetSource: timestamp``), ``duration``, ``trial_type``
    (``fixation``, ``saccade``, ``blink``, ``message``, ``input``, ``button``, ...: the
    tracker's own detections, :data:`impep.analysis.eyetrackers.EVENT_TYPES`), ``message``
    and the fixation's mean position ``x_coordinate``, ``y_coordinate``. Messages belong to
    every eye and are written into each eye's file.

``..._run-<n>_events.tsv`` and ``..._run-<n>_events.json``
    Only when the run has no events file yet (an import of a session impep did not run): the
    tracker's messages as ``onset`` (s from the first sample), ``duration`` (n/a),
    ``trial_type`` (``message``) and ``message``, with the screen in the sidecar's
    ``StimulusPresentation`` -- the BIDS validator requires an events file with the screen
    geometry beside on-screen gaze. :func:`impep.analysis.load.load_dataset` reads events only
    with a ``_beh.tsv``, so this file changes nothing it loads.

``StartTime`` is 0 (the run clock starts at the first sample), or, with ``clock_offset_s``,
the first sample's time on the session clock (``tracker time in s + offset``), which
:func:`impep.analysis.load.load_dataset` adds to every ``time_s``.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from impep.analysis.schema import Column, beh_dir, check_label, encode_text, sidecar, stem
from impep.analysis.tracker_log import EVENT_TYPES, EyeSamples, TrackerLog
from impep.experiments.data import DatasetWriter, atomic_write_text
from impep.models.errors import ConfigError, DataError
from impep.models.files import atomic_write_bytes

__all__ = ["ScreenOptions", "ImportResult", "import_tracker_log", "screen_fields"]

_UNITS = {"s": "s", "ms": "ms", "us": "us", "ns": "ns"}
_SCALE = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}


@dataclass(frozen=True)
class ScreenOptions:
    """The screen as the command line gives it (None: not given).

    Attributes
    ----------
    width_cm, height_cm, distance_cm : float or None
        Visible size and eye-to-screen distance.
    resolution : tuple of int or None
        ``(width, height)`` pixels.
    """

    width_cm: float | None = None
    height_cm: float | None = None
    distance_cm: float | None = None
    resolution: tuple[int, int] | None = None


@dataclass
class ImportResult:
    """What an import wrote.

    Attributes
    ----------
    files : list of Path
    samples : dict of str to int
        Per recording label (``eye1``...), the samples written.
    invalid : dict of str to int
        Per recording label, the samples written with n/a coordinates.
    events : dict of str to int
        Per ``trial_type``, the tracker's events (messages once, not per eye).
    unknown_lines : dict of str to int
    """

    files: list[Path] = field(default_factory=list)
    samples: dict[str, int] = field(default_factory=dict)
    invalid: dict[str, int] = field(default_factory=dict)
    events: dict[str, int] = field(default_factory=dict)
    unknown_lines: dict[str, int] = field(default_factory=dict)


def screen_fields(log: TrackerLog, options: ScreenOptions) -> dict[str, Any]:
    """The BIDS screen fields: the file's resolution where it has one, the rest from options.

    Raises
    ------
    ConfigError
        When a field required for on-screen gaze is missing (naming it and the option that
        gives it), a value is not positive, or the file and the options disagree (naming
        both).
    """
    for name, value in (("--screen-width-cm", options.width_cm),
                        ("--screen-height-cm", options.height_cm),
                        ("--screen-distance-cm", options.distance_cm)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ConfigError(f"{name} must be > 0, got {value:g}")
    resolution = log.screen_resolution
    if options.resolution is not None:
        if min(options.resolution) < 1:
            raise ConfigError("--screen-resolution must be WIDTHxHEIGHT pixels, both >= 1, "
                              f"got {options.resolution[0]}x{options.resolution[1]}")
        if resolution is not None and tuple(resolution) != tuple(options.resolution):
            raise ConfigError(
                f"mismatched screen geometry: {log.screen_resolution_source} gives "
                f"ScreenResolution {resolution[0]}x{resolution[1]} but --screen-resolution "
                f"is {options.resolution[0]}x{options.resolution[1]}; leave the option out "
                "or correct it")
        resolution = tuple(options.resolution)
    out: dict[str, Any] = {}
    if log.needs_screen:
        if resolution is None:
            raise ConfigError(f"ScreenResolution is missing: {log.path.name} does not give "
                              "it; give --screen-resolution WIDTHxHEIGHT (pixels)")
        if options.width_cm is None:
            raise ConfigError("ScreenSize is missing: give --screen-width-cm W (the visible "
                              "width of the screen, cm; the height follows from the "
                              "resolution, or give --screen-height-cm)")
        if options.distance_cm is None:
            raise ConfigError("ScreenDistance is missing: give --screen-distance-cm D (eye to "
                              "screen centre, cm)")
    if resolution is not None:
        out["ScreenResolution"] = [int(resolution[0]), int(resolution[1])]
    if options.width_cm is not None:
        height = options.height_cm
        if height is None:
            if resolution is None:
                raise ConfigError("ScreenSize needs the height: give --screen-height-cm H "
                                  "or --screen-resolution WIDTHxHEIGHT")
            height = options.width_cm * resolution[1] / resolution[0]
        elif resolution is not None:
            size_aspect = options.width_cm / height
            pixel_aspect = resolution[0] / resolution[1]
            if abs(size_aspect / pixel_aspect - 1.0) > 0.02:
                where = log.screen_resolution_source or "--screen-resolution"
                raise ConfigError(
                    f"mismatched screen geometry: --screen-width-cm {options.width_cm:g} x "
                    f"--screen-height-cm {height:g} is {size_aspect:.3f}:1 but the "
                    f"ScreenResolution {resolution[0]}x{resolution[1]} ({where}) is "
                    f"{pixel_aspect:.3f}:1 (square pixels); correct one of them")
        out["ScreenSize"] = [options.width_cm / 100.0, height / 100.0]
    if options.distance_cm is not None:
        out["ScreenDistance"] = options.distance_cm / 100.0
    if out and log.needs_screen:
        out["ScreenOrigin"] = ["top", "left"]
    return out


def import_tracker_log(log: TrackerLog, root: str | Path, participant: str, session: str,
                       task: str, run: int, *, screen: ScreenOptions | None = None,
                       clock_offset_s: float | None = None) -> ImportResult:
    """Write ``log`` into the BIDS dataset at ``root`` (module docstring).

    Every check runs before anything is written; each file is written whole and atomically.

    Raises
    ------
    ConfigError
        A bad label or run, missing or mismatched screen geometry (:func:`screen_fields`).
    DataError
        When the run's recording files already exist (impep never overwrites a recording).
    """
    check_label("participant", participant)
    check_label("session", session)
    check_label("task", task)
    if isinstance(run, bool) or int(run) != run or run < 1:
        raise ConfigError(f"--run must be an integer >= 1, got {run!r}")
    if clock_offset_s is not None and not math.isfinite(clock_offset_s):
        raise ConfigError(f"--clock-offset-s must be finite, got {clock_offset_s!r}")
    screen_info = screen_fields(log, screen or ScreenOptions())
    folder = beh_dir(root, participant, session)
    base = f"{stem(participant, session, task, int(run))}"
    labels = _labels(log.recordings)
    targets = []
    for label in labels:
        for suffix in ("physio.tsv.gz", "physio.json", "physioevents.tsv.gz",
                       "physioevents.json"):
            path = folder / f"{base}_recording-{label}_{suffix}"
            if path.exists():
                raise DataError("already exists: impep does not overwrite a recording; "
                                "import into another --run (or remove the run's files)",
                                path=str(path))
            targets.append(path)
    payloads = _payloads(log, task, labels, screen_info, clock_offset_s)
    events_path = folder / f"{base}_events.tsv"
    if not events_path.exists():
        targets += [events_path, folder / f"{base}_events.json"]
        payloads.update(_run_events(log, task, screen_info))
    DatasetWriter(root).add_participant(participant)
    result = ImportResult(events=log.event_counts(), unknown_lines=dict(log.unknown_lines))
    for label, recording in zip(labels, log.recordings, strict=True):
        result.samples[label] = recording.n_samples
        result.invalid[label] = recording.n_invalid
    for path in targets:
        data = payloads[path.name.removeprefix(base + "_")]
        if path.suffix == ".tsv":
            data = data.encode("utf-8")
        if path.suffix == ".json":
            atomic_write_text(path, data)
        else:
            atomic_write_bytes(path, data)
        result.files.append(path)
    return result


def _labels(recordings: Sequence[EyeSamples]) -> list[str]:
    return [f"eye{index}" for index in range(1, len(recordings) + 1)]


def _cells(values: np.ndarray) -> np.ndarray:
    """The shortest exact text of each value (``n/a`` for NaN); integers as integers.

    Values with at most three decimals (the trackers' own precision: EyeLink's 0.1 px, Tobii's
    integer μs) are formatted by NumPy from their scaled integers -- ``float(text)`` is then
    the value itself, as the decimal was parsed -- and others by ``repr`` (the shortest text
    that reads back to the same float).
    """
    values = np.asarray(values)
    if values.dtype.kind in "iu":
        return values.astype(str)
    v = values.astype(float)
    finite = np.isfinite(v)
    text = None
    if not finite.any():
        text = np.full(len(v), "n/a", dtype="<U3")
    elif np.abs(v[finite]).max() < 1e15:
        for decimals in range(4):
            scale = 10.0 ** decimals
            scaled = np.round(v[finite] * scale)
            if np.abs(scaled).max() < 2 ** 53 and np.array_equal(scaled / scale, v[finite]):
                ints = np.zeros(len(v), dtype=np.int64)
                ints[finite] = scaled.astype(np.int64)
                text = _decimal_text(ints, decimals)
                break
    if text is None:
        text = np.array([repr(x) for x in v.tolist()])
    return np.where(finite, text, "n/a")


def _decimal_text(ints: np.ndarray, decimals: int) -> np.ndarray:
    """``ints / 10**decimals`` as decimal text (``-12.5`` from -125 and 1)."""
    if decimals == 0:
        return ints.astype(str)
    magnitude = np.abs(ints)
    unit = 10 ** decimals
    whole = (magnitude // unit).astype(str)
    fraction = np.strings.zfill((magnitude % unit).astype(str), decimals)
    text = np.strings.add(np.strings.add(whole, "."), fraction)
    return np.where(ints < 0, np.strings.add("-", text), text)


def _rows(columns: Sequence[np.ndarray]) -> str:
    """Tab-separated lines of the columns' texts (each line with its newline)."""
    if not len(columns[0]):
        return ""
    joined = np.asarray(columns[0], dtype=str)
    for column in columns[1:]:
        joined = np.strings.add(np.strings.add(joined, "\t"), np.asarray(column, dtype=str))
    return "\n".join(joined.tolist()) + "\n"


def _cell(value: Any) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, int | np.integer):
        return str(int(value))
    return _cells(np.asarray([float(value)]))[0]


def _text(value: str | None) -> str:
    """A message as a TSV cell: control characters other than tab/newline as spaces."""
    if value is None or value == "":
        return "n/a"
    clean = "".join(c if c in "\t\n\r" or (ord(c) >= 0x20 and not 0x7F <= ord(c) <= 0x9F
                                           and ord(c) not in (0x2028, 0x2029)) else " "
                    for c in value)
    return encode_text(clean)


def _gzip(text: str) -> bytes:
    """One gzip member (the validator refuses multi-member files); level 1: an hour at
    1000 Hz compresses in seconds, about a quarter larger than at level 6."""
    return gzip.compress(text.encode("utf-8"), compresslevel=1, mtime=0)


def _sample_columns(log: TrackerLog, recording: EyeSamples) -> list[Column]:
    unit = _UNITS[log.timestamp_unit]
    coord = log.coordinate_units
    columns = [
        Column("timestamp", "float", f"Tracker timestamp ({log.manufacturer} clock, "
               f"{unit}), as in the source file.", unit=unit, nullable=False),
        Column("x_coordinate", "float", "Gaze position, horizontal (n/a: invalid sample).",
               unit=coord),
        Column("y_coordinate", "float", "Gaze position, vertical (n/a: invalid sample).",
               unit=coord),
    ]
    if recording.pupil is not None:
        columns.append(Column("pupil_size", "float", log.pupil_description,
                              unit=log.pupil_unit))
    for name in recording.extra:
        description, extra_unit = log.extra_columns.get(name, (name, None))
        columns.append(Column(name, "float", description, unit=extra_unit))
    return columns


_EVENT_COLUMNS_BASE = ("onset", "duration", "trial_type", "message", "x_coordinate",
                       "y_coordinate")


def _event_columns(log: TrackerLog, levels: Sequence[str]) -> list[Column]:
    unit = _UNITS[log.timestamp_unit]
    return [
        Column("onset", "float", "Event start on the samples' timestamp clock.", unit=unit,
               nullable=False),
        Column("duration", "float", "Event length as the tracker gives it (n/a: a point "
               "event).", unit=unit),
        Column("trial_type", "str", "Kind of event.",
               levels={level: EVENT_TYPES[level] for level in levels}),
        Column("message", "str", "Text of a message; details of a detected event."),
        Column("x_coordinate", "float", "Mean gaze position of a fixation, horizontal.",
               unit=log.coordinate_units),
        Column("y_coordinate", "float", "Mean gaze position of a fixation, vertical.",
               unit=log.coordinate_units),
    ]


def _imported_from(log: TrackerLog, clock_offset_s: float | None) -> dict[str, Any]:
    source = log.path
    digest = None
    if source.is_file():
        digest = hashlib.sha256(source.read_bytes()).hexdigest()
    out: dict[str, Any] = {"File": source.name, "Format": log.fmt}
    if digest is not None:
        out["SHA256"] = digest
    out["UnknownLines"] = {"Count": int(sum(log.unknown_lines.values())),
                           "ByFirstWord": dict(log.unknown_lines),
                           "FirstLine": dict(log.unknown_first_line)}
    if clock_offset_s is not None:
        out["ClockOffset"] = {"OffsetS": clock_offset_s, "Source": "--clock-offset-s",
                              "Description": "session time = tracker time (s) + OffsetS"}
    out["Notes"] = {k: v for k, v in log.notes.items()}
    return out


_RUN_EVENTS_COLUMNS = (
    Column("onset", "float", "Time of the tracker's message, s from the recording's first "
           "sample.", unit="s", nullable=False),
    Column("duration", "float", "n/a: messages are points in time.", unit="s"),
    Column("trial_type", "str", "Kind of event.", levels={"message": EVENT_TYPES["message"]}),
    Column("message", "str", "The message's text."),
)


def _run_events(log: TrackerLog, task: str, screen_info: dict[str, Any]) -> dict[str, Any]:
    """``events.tsv`` / ``events.json`` of the run (module docstring)."""
    first = log.recordings[0].timestamp[0] if log.recordings[0].n_samples else 0
    scale = _SCALE[log.timestamp_unit]
    rows = []
    for event in log.events:
        if event.trial_type == "message":
            onset = (event.onset - first) * scale
            rows.append(f"{onset:.6f}\tn/a\tmessage\t{_text(event.message)}\n")
    presentation = {key: screen_info[key] for key in ("ScreenDistance", "ScreenOrigin",
                                                      "ScreenResolution", "ScreenSize")
                    if key in screen_info}
    extra: dict[str, Any] = {"TaskName": task}
    if presentation:
        extra["StimulusPresentation"] = presentation
    header = "\t".join(c.name for c in _RUN_EVENTS_COLUMNS) + "\n"
    return {"events.tsv": header + "".join(rows),
            "events.json": json.dumps(sidecar(_RUN_EVENTS_COLUMNS, extra=extra), indent=2)
            + "\n"}


def _payloads(log: TrackerLog, task: str, labels: Sequence[str],
              screen_info: dict[str, Any], clock_offset_s: float | None) -> dict[str, Any]:
    """File suffix (``recording-eye1_physio.tsv.gz``...) -> its bytes or JSON text."""
    out: dict[str, Any] = {}
    imported = _imported_from(log, clock_offset_s)
    kinds = [k for k in EVENT_TYPES if k in {e.trial_type for e in log.events}]
    for label, recording in zip(labels, log.recordings, strict=True):
        columns = _sample_columns(log, recording)
        series = [recording.timestamp, recording.x, recording.y]
        if recording.pupil is not None:
            series.append(recording.pupil)
        series.extend(recording.extra.values())
        out[f"recording-{label}_physio.tsv.gz"] = _gzip(_rows([_cells(s) for s in series]))
        start = 0.0
        if clock_offset_s is not None and recording.n_samples:
            start = float(recording.timestamp[0]) * _SCALE[log.timestamp_unit] + clock_offset_s
        extra = {
            "TaskName": task, "SamplingFrequency": float(log.sampling_frequency_hz),
            "StartTime": start, "Columns": [c.name for c in columns],
            "PhysioType": "eyetrack", "RecordedEye": recording.eye,
            "SampleCoordinateSystem": log.coordinate_system,
            "SampleCoordinateUnits": log.coordinate_units,
            "EnvironmentCoordinates": log.environment_coordinates,
            "Manufacturer": log.manufacturer, "ManufacturersModelName": log.model,
            "SoftwareVersions": log.software_versions,
        }
        if log.serial_number:
            extra["DeviceSerialNumber"] = log.serial_number
        if log.method:
            extra["EyeTrackingMethod"] = log.method
        extra.update(screen_info)
        extra["ImportedFrom"] = imported
        out[f"recording-{label}_physio.json"] = json.dumps(sidecar(columns, extra=extra),
                                                          indent=2) + "\n"
        rows = []
        for event in log.events:
            if event.eye is not None and recording.eye not in (event.eye, "cyclopean"):
                continue
            rows.append("\t".join((_cell(event.onset), _cell(event.duration),
                                   event.trial_type, _text(event.message), _cell(event.x),
                                   _cell(event.y))) + "\n")
        out[f"recording-{label}_physioevents.tsv.gz"] = _gzip("".join(rows))
        event_columns = _event_columns(log, kinds)
        out[f"recording-{label}_physioevents.json"] = json.dumps(sidecar(event_columns, extra={
            "TaskName": task, "Columns": [c.name for c in event_columns],
            "OnsetSource": "timestamp",
            "Description": f"The {log.manufacturer} tracker's own events and messages, "
                           f"imported from {log.path.name} ({log.fmt}).",
            "ImportedFrom": {"File": imported["File"], "Format": log.fmt}}), indent=2) + "\n"
    return out
