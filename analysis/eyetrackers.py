"""Eye-tracker logs as exported by their vendors, read into one form for BIDS import (issue 19).

The lab's trackers (thesis sec. 6.2.1) write their own logs; :func:`read_tracker_log` reads
each into a :class:`TrackerLog`: every sample of every recorded eye in file order (invalid
ones as NaN: nothing is dropped, interpolated or resampled), the tracker's own fixations,
saccades and blinks, its messages, and what the file says about the tracker and the screen.
:mod:`impep.experiments.eyetracking_import` writes it as BIDS eye-tracking data.

Formats (``fmt``):

``eyelink-asc``
    EDF2ASC text, parsed by :mod:`impep.analysis.eyelink_asc` (written by hand).
``eyelink-edf``
    The binary EDF, read through ``eyelinkio`` (SR Research's EDF API). eyelinkio gives times
    in seconds from the first sample, with the gaps between recording blocks closed (it
    numbers samples at the sampling rate), and event times mapped onto that axis: those are
    the timestamps written.
``tobii-tsv``
    Tobii Pro Lab "Data export" TSV, with the columns of the *Tobii Pro Lab User Manual*
    ("Data export"): ``Recording timestamp [μs]`` (``[ms]`` or no unit in older versions),
    ``Sensor``, ``Gaze point X/Y``, ``Gaze point left/right X/Y``,
    ``Pupil diameter left/right``, ``Validity left/right``, ``Eye movement type``,
    ``Gaze event duration``, ``Eye movement type index``, ``Fixation point X/Y``,
    ``Event``, ``Event value``, ``Recording resolution width/height``, ``Recording software
    version``, ``Eyetracker timestamp``...).
``pupil-csv``
    A Pupil Labs export folder: Pupil Core (Pupil Player: ``gaze_positions.csv``,
    ``fixations.csv``, ``blinks.csv``, ``info.player.json``) or Neon (Pupil Cloud / Neon
    Player: ``gaze.csv``, ``fixations.csv``, ``blinks.csv``, ``events.csv``, optionally
    ``saccades.csv`` and ``info.json``).

Examples
--------
>>> import tempfile, pathlib
>>> path = pathlib.Path(tempfile.mkdtemp()) / "rec.asc"
>>> _ = path.write_text("START\\t1000 \\tLEFT\\tSAMPLES\\tEVENTS\\n"
...                     "SAMPLES\\tGAZE\\tLEFT\\tRATE\\t500.00\\tTRACKING\\tCR\\tFILTER\\t2\\n"
...                     "1000\\t 512.0\\t 384.0\\t 1000.0\\t...\\n"
...                     "1002\\t   .\\t   .\\t    0.0\\t...\\n"
...                     "END\\t1002 \\tSAMPLES\\tEVENTS\\tRES\\t 30.0\\t 30.0\\n")
>>> log = read_tracker_log(path, "eyelink-asc")
>>> log.sampling_frequency_hz, [r.eye for r in log.recordings], log.recordings[0].n_samples
(500.0, ['left'], 2)
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from impep.analysis.eyelink_asc import read_eyelink_asc
from impep.analysis.schema import read_bytes, read_utf8
from impep.analysis.tracker_log import (
    EVENT_TYPES,
    FORMATS,
    EyeSamples,
    TrackerEvent,
    TrackerLog,
)
from impep.models.errors import ConfigError, DataError

__all__ = [
    "FORMATS",
    "EVENT_TYPES",
    "EyeSamples",
    "TrackerEvent",
    "TrackerLog",
    "read_tracker_log",
    "read_eyelink_asc",
    "read_eyelink_edf",
    "read_tobii_tsv",
    "read_pupil_export",
]

def read_tracker_log(path: str | Path, fmt: str) -> TrackerLog:
    """Read a tracker's export (``fmt``: one of :data:`FORMATS`).

    Raises
    ------
    ConfigError
        For an unknown format.
    DataError
        Naming the file and line of what is wrong in it.
    """
    path = Path(path)
    readers = {"eyelink-asc": read_eyelink_asc, "eyelink-edf": read_eyelink_edf,
               "tobii-tsv": read_tobii_tsv, "pupil-csv": read_pupil_export}
    if fmt not in readers:
        raise ConfigError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    return readers[fmt](path)


# --------------------------------------------------------------------------- EyeLink EDF
def read_eyelink_edf(path: str | Path) -> TrackerLog:
    """An EyeLink EDF through ``eyelinkio`` (timestamps: s from the first sample, as eyelinkio
    gives them; see the module docstring).

    Raises
    ------
    DataError
        When eyelinkio is missing, or the file is not an EDF or is truncated (checked before
        the EDF API sees it: that library crashes on a file cut inside its preamble).
    """
    path = Path(path)
    head = read_bytes(path)[:65536]
    if not head.startswith(b"SR_RESEARCH"):
        raise DataError("not an EyeLink EDF file (it does not start with SR_RESEARCH)",
                        path=str(path), line=1)
    if b"ENDP:" not in head:
        raise DataError("truncated EDF: the file ends inside its preamble (no ENDP:)",
                        path=str(path))
    try:
        import eyelinkio
    except ImportError:  # pragma: no cover - a dependency
        raise DataError("reading EDF needs the eyelinkio package (pip install eyelinkio); "
                        "or convert the file with SR Research's edf2asc and use "
                        "--format eyelink-asc", path=str(path)) from None
    try:
        edf = _quiet(eyelinkio.read_edf, str(path))
    except (OSError, RuntimeError, ValueError, AssertionError, IndexError) as exc:
        raise DataError(f"truncated or corrupt EDF (the EyeLink EDF API refused it: "
                        f"{type(exc).__name__})", path=str(path)) from None
    info, discrete = edf["info"], edf["discrete"]
    samples, times = np.asarray(edf["samples"], dtype=float), np.asarray(edf["times"], float)
    fields = list(info["sample_fields"])
    eyes = {"LEFT_EYE": ["left"], "RIGHT_EYE": ["right"], "BINOCULAR": ["left", "right"]}.get(
        str(info.get("eye")), ["left"])
    recordings = []
    for eye in eyes:
        def column(name: str, eye: str = eye) -> np.ndarray:
            key = name if name in fields else f"{name}_{eye}"
            return samples[fields.index(key)]
        recordings.append(EyeSamples(eye, times, column("xpos"), column("ypos"),
                                     column("ps")))
    events: list[TrackerEvent] = []
    eye_names = {0: "left", 1: "right"}
    for kind, label in (("fixations", "fixation"), ("saccades", "saccade"),
                        ("blinks", "blink")):
        for row in discrete.get(kind, ()):
            names = row.dtype.names
            eye = eye_names.get(int(row["eye"]), "left") if "eye" in names else eyes[0]
            x = y = None
            message = None
            if label == "fixation":
                x, y = float(row["axp"]), float(row["ayp"])
            if label == "saccade":
                message = (f"sxp={_g(row['sxp'])} syp={_g(row['syp'])} exp={_g(row['exp'])} "
                           f"eyp={_g(row['eyp'])} pv={_g(row['pv'])}")
            events.append(TrackerEvent(float(row["stime"]),
                                       float(row["etime"]) - float(row["stime"]), label, eye,
                                       message, x, y))
    for row in discrete.get("messages", ()):
        text = row["msg"].decode("utf-8", "replace") if isinstance(row["msg"], bytes) \
            else str(row["msg"])
        events.append(TrackerEvent(float(row["stime"]), None, "message",
                                   message=_one_line(text)))
    for kind, label in (("inputs", "input"), ("buttons", "button")):
        for row in discrete.get(kind, ()):
            value = row["input"] if label == "input" else row["buttons"]
            events.append(TrackerEvent(float(row["stime"]), None, label,
                                       message=f"{label.upper()} {_g(value)}"))
    events.sort(key=lambda e: e.onset)
    resolution = info.get("screen_coords")
    units = str(info.get("ps_units", ""))
    return TrackerLog(
        path=path, fmt="eyelink-edf", timestamp_unit="s",
        sampling_frequency_hz=float(info["sfreq"]), recordings=recordings, events=events,
        manufacturer="SR Research", model=str(info.get("camera", "") or info.get("version", "")),
        software_versions="; ".join(str(v) for v in (info.get("version"),
                                                     f"edfapi {info.get('edfapi_version')}")
                                    if v),
        serial_number=info.get("serial"),
        screen_resolution=(int(resolution[0]), int(resolution[1]))
        if resolution is not None else None,
        screen_resolution_source=f"{path.name} preamble (GAZE_COORDS)",
        pupil_description=(f"Pupil {'diameter' if 'DIAMETER' in units else 'area'} "
                           f"(EyeLink {units or 'PUPIL_AREA'}), arbitrary units."),
        method="P-CR",
        notes={"eyelinkio": getattr(eyelinkio, "__version__", ""),
               "timestamps": "eyelinkio's: seconds from the first sample, gaps between "
                             "recording blocks closed"})


def _quiet(function, *args):
    """Call ``function`` with the process's stdout silenced (the EDF API prints there)."""
    import sys

    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
            return function(*args)
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _g(value: Any) -> str:
    """Short text of a number (``n/a`` for NaN)."""
    value = float(value)
    return "n/a" if not math.isfinite(value) else f"{value:g}"


def _one_line(text: str) -> str:
    """A message on one line (EDF messages may hold line breaks)."""
    return " ".join(text.replace("\x00", "").split())


# ------------------------------------------------------------------------------- Tobii TSV
_TOBII_UNIT = re.compile(r"^(?P<name>.*?)\s*\[(?P<unit>[^\]]*)\]\s*$")


def _tobii_columns(header: Sequence[str]) -> dict[str, tuple[int, str | None]]:
    """Column name without its ``[unit]`` -> (index, unit)."""
    out: dict[str, tuple[int, str | None]] = {}
    for index, name in enumerate(header):
        match = _TOBII_UNIT.match(name.strip())
        base, unit = (match["name"], match["unit"]) if match else (name.strip(), None)
        out.setdefault(base.lower(), (index, unit))
    return out


def read_tobii_tsv(path: str | Path) -> TrackerLog:
    """A Tobii Pro Lab TSV data export.

    Rows of the eye tracker (``Sensor`` ``Eye Tracker``, or every row with a timestamp and
    gaze columns when there is no ``Sensor`` column) are samples; rows with an ``Event`` are
    messages; runs of rows with one ``Eye movement type index`` are the classifier's events
    (``Gaze event duration`` long). ``Validity`` other than ``Valid`` makes that eye's sample
    n/a. With per-eye gaze columns there is one recording per eye, else one of the combined
    gaze point.

    Raises
    ------
    DataError
        Naming the file and line: no timestamp or gaze columns, a malformed number, a row
        with too few fields, timestamps that do not increase.
    """
    path = Path(path)
    text = read_utf8(path)
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    if not lines:
        raise DataError("empty file (no header line)", path=str(path), line=1)
    header = lines[0].lstrip("\ufeff").rstrip("\r").split("\t")
    cols = _tobii_columns(header)
    stamp_key = next((k for k in ("recording timestamp", "eyetracker timestamp")
                      if k in cols), None)
    if stamp_key is None:
        raise DataError("no 'Recording timestamp' column: not a Tobii Pro Lab data export",
                        path=str(path), line=1)
    stamp_index, stamp_unit = cols[stamp_key]
    unit = {"μs": "us", "µs": "us", "us": "us", "ms": "ms", None: "?"}.get(stamp_unit)
    if unit is None:
        raise DataError(f"timestamp unit [{stamp_unit}] is not μs or ms", path=str(path),
                        line=1)
    binocular = "gaze point left x" in cols and "gaze point right x" in cols
    eyes = ["left", "right"] if binocular else ["cyclopean"]
    if not binocular and "gaze point x" not in cols:
        raise DataError("no gaze columns ('Gaze point X' or 'Gaze point left X' / 'right X')",
                        path=str(path), line=1)
    sensor = cols.get("sensor")
    event_col = cols.get("event")
    event_value = cols.get("event value")

    def get(fields: list[str], key: str) -> str:
        entry = cols.get(key)
        return fields[entry[0]].strip() if entry and entry[0] < len(fields) else ""

    def number(fields: list[str], key: str, line: int) -> float:
        value = get(fields, key)
        if value == "":
            return math.nan
        try:
            return float(value.replace(",", "."))
        except ValueError:
            raise DataError(f"column {key!r}: not a number: {value!r}", path=str(path),
                            line=line) from None

    stamps: list[int | float] = []
    data = {eye: ([], [], []) for eye in eyes}
    events: list[TrackerEvent] = []
    movement: list[tuple[str, str, int | float, float, float, float]] = []
    software = resolution = None
    for number_, line in enumerate(lines[1:], start=2):
        fields = line.rstrip("\r").split("\t")
        if len(fields) <= stamp_index:
            raise DataError(f"expected {len(header)} tab-separated fields, got {len(fields)} "
                            "(a file cut short?)", path=str(path), line=number_)
        raw = fields[stamp_index].strip()
        try:
            stamp: int | float = int(raw) if re.fullmatch(r"-?\d+", raw) else float(raw)
        except ValueError:
            raise DataError(f"timestamp {raw!r} is not a number", path=str(path),
                            line=number_) from None
        if software is None and get(fields, "recording software version"):
            software = get(fields, "recording software version")
        if resolution is None and get(fields, "recording resolution width"):
            resolution = (int(number(fields, "recording resolution width", number_)),
                          int(number(fields, "recording resolution height", number_)))
        if event_col is not None and get(fields, "event"):
            value = get(fields, "event value") if event_value is not None else ""
            events.append(TrackerEvent(stamp, None, "message",
                                       message=f"{get(fields, 'event')} {value}".strip()))
        is_sample = (get(fields, "sensor") == "Eye Tracker") if sensor is not None else \
            any(get(fields, k) for k in ("gaze point x", "gaze point left x",
                                          "validity left"))
        if not is_sample:
            continue
        if stamps and stamp <= stamps[-1]:
            raise DataError(f"timestamp {raw} does not increase (previous {stamps[-1]})",
                            path=str(path), line=number_)
        stamps.append(stamp)
        for eye in eyes:
            side = "" if eye == "cyclopean" else f" {eye}"
            x = number(fields, f"gaze point{side} x", number_)
            y = number(fields, f"gaze point{side} y", number_)
            pupil = number(fields, f"pupil diameter {eye}", number_) if eye != "cyclopean" \
                else number(fields, "pupil diameter filtered", number_)
            validity = [get(fields, f"validity {e}") for e in
                        ((eye,) if eye != "cyclopean" else ("left", "right"))]
            if validity and all(v and v != "Valid" for v in validity):
                x = y = math.nan
            data[eye][0].append(x)
            data[eye][1].append(y)
            data[eye][2].append(pupil)
        kind = get(fields, "eye movement type")
        if kind:
            movement.append((kind, get(fields, "eye movement type index"), stamp,
                             number(fields, "gaze event duration", number_),
                             number(fields, "fixation point x", number_),
                             number(fields, "fixation point y", number_)))
    if not stamps:
        raise DataError("no eye-tracker samples (rows with Sensor 'Eye Tracker')",
                        path=str(path))
    if unit == "?":
        unit = _tobii_stamp_unit(stamps, _first_value(lines, header, "recording duration"))
    labels = {"Fixation": "fixation", "Saccade": "saccade", "EyesNotFound": "eyes-not-found",
              "Unclassified": "unclassified"}
    scale = {"us": 1000.0, "ms": 1.0}[unit]  # Gaze event duration is in ms
    previous = None
    for kind, index, stamp, duration_ms, fx, fy in movement:
        if (kind, index) == previous:
            continue
        previous = (kind, index)
        label = labels.get(kind, re.sub(r"[^a-z0-9]+", "-", kind.lower()).strip("-"))
        duration = duration_ms * scale if math.isfinite(duration_ms) else None
        if duration is not None and unit == "us":
            duration = int(round(duration))
        x = fx if label == "fixation" and math.isfinite(fx) else None
        y = fy if label == "fixation" and math.isfinite(fy) else None
        events.append(TrackerEvent(stamp, duration, label, None, None, x, y))
    events.sort(key=lambda e: e.onset)
    times = np.asarray(stamps)
    recordings = [EyeSamples(eye, times, np.asarray(data[eye][0], float),
                             np.asarray(data[eye][1], float), np.asarray(data[eye][2], float))
                  for eye in eyes]
    pupil_unit = cols.get("pupil diameter left", (0, None))[1] or "mm"
    return TrackerLog(
        path=path, fmt="tobii-tsv", timestamp_unit=unit,
        sampling_frequency_hz=_rate_from_stamps(times, unit, path),
        recordings=recordings, events=events, manufacturer="Tobii",
        model=_first_value(lines, header, "sensor serial") or "",
        software_versions=f"Tobii Pro Lab {software}" if software else "Tobii Pro Lab",
        screen_resolution=resolution,
        screen_resolution_source=f"{path.name} (Recording resolution width/height)"
        if resolution else None,
        pupil_description="Pupil diameter as exported by Tobii Pro Lab.",
        pupil_unit=pupil_unit, method="P-CR",
        notes={"sampling_frequency": "median interval of the eye-tracker timestamps",
               "eye_movement_classifier": _first_value(
                   lines, header, "recording fixation filter name") or "unknown"})


def _tobii_stamp_unit(stamps: Sequence[int | float], duration_ms: str | None) -> str:
    """The unit of a ``Recording timestamp`` column exported without one: μs when the
    timestamps span more than twice the ``Recording duration`` (ms) would in ms -- Pro Lab's
    clock --, ms otherwise; μs without a duration."""
    try:
        duration = float(duration_ms) if duration_ms else None
    except ValueError:
        duration = None
    if duration is None or duration <= 0:
        return "us"
    return "us" if stamps[-1] - stamps[0] > 2 * duration else "ms"


def _first_value(lines: Sequence[str], header: Sequence[str], name: str) -> str | None:
    """The first non-empty cell of a Tobii column (by its name without unit), or None."""
    cols = _tobii_columns(header)
    if name not in cols:
        return None
    index = cols[name][0]
    for line in lines[1:]:
        fields = line.split("\t")
        if index < len(fields) and fields[index].strip():
            return fields[index].strip()
    return None


_SCALE = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}


#: Sampling rates trackers are sold with (Tobii Pro, Pupil Labs), Hz: an estimate within 1 % of
#: one is that rate (timestamps are quantised and jitter).
NOMINAL_RATES_HZ = (30.0, 33.0, 40.0, 50.0, 60.0, 90.0, 100.0, 120.0, 150.0, 200.0, 240.0,
                    250.0, 300.0, 500.0, 600.0, 1000.0, 1200.0, 2000.0)


def _rate_from_stamps(times: np.ndarray, unit: str, path: Path) -> float:
    """The sampling rate (Hz) of the median timestamp interval: the nominal rate within 1 %
    of it (:data:`NOMINAL_RATES_HZ`), else rounded to 0.1 Hz."""
    if len(times) < 2:
        raise DataError("fewer than two samples: the sampling rate cannot be known",
                        path=str(path))
    step = statistics.median(np.diff(times).tolist()) * _SCALE[unit]
    rate = 1.0 / step
    for nominal in NOMINAL_RATES_HZ:
        if abs(rate - nominal) <= 0.01 * nominal:
            return nominal
    return round(rate, 1)


# ---------------------------------------------------------------------------- Pupil Labs
def _read_csv(path: Path) -> tuple[list[str], list[tuple[int, dict[str, str]]]]:
    """Header and ``(line, row)`` of a CSV file (DataError naming the file and line)."""
    text = read_utf8(path)
    reader = csv.reader(text.splitlines())
    try:
        header = next(reader)
    except StopIteration:
        raise DataError("empty file (no header line)", path=str(path), line=1) from None
    header = [h.lstrip("\ufeff").strip() for h in header]
    rows = []
    for fields in reader:
        line = reader.line_num
        if not fields:
            continue
        if len(fields) != len(header):
            raise DataError(f"expected {len(header)} comma-separated fields, got {len(fields)} "
                            "(a file cut short?)", path=str(path), line=line)
        rows.append((line, dict(zip(header, fields, strict=True))))
    return header, rows


def _need(header: Sequence[str], names: Sequence[str], path: Path) -> None:
    missing = [n for n in names if n not in header]
    if missing:
        raise DataError(f"missing columns {missing}", path=str(path), line=1)


def _num(row: Mapping[str, str], key: str, path: Path, line: int, *,
         integer: bool = False) -> Any:
    text = row[key].strip()
    if text == "":
        return math.nan
    try:
        return int(text) if integer else float(text)
    except ValueError:
        raise DataError(f"column {key!r}: not a number: {text!r}", path=str(path),
                        line=line) from None


def read_pupil_export(folder: str | Path) -> TrackerLog:
    """A Pupil Labs export folder: Core (``gaze_positions.csv``) or Neon (``gaze.csv``).

    Core gaze is in normalised world-camera coordinates (``norm_pos_x``, ``norm_pos_y``:
    0..1, origin bottom-left), one combined gaze stream with its ``confidence`` kept as a
    column (timestamps: Pupil time, s); Neon gaze in scene-camera pixels (``gaze x [px]``,
    origin top-left; timestamps: ns since 1970, written as integers). Both are head-mounted
    scene-camera coordinates (``gaze-in-world``), so no screen geometry is required.

    Raises
    ------
    DataError
        When the folder holds neither export, a column is missing, or a value is malformed
        (naming the file and line).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError("a Pupil Labs export is a folder (gaze_positions.csv or gaze.csv "
                        "with fixations.csv, blinks.csv...)", path=str(folder))
    if (folder / "gaze_positions.csv").exists():
        return _read_pupil_core(folder)
    if (folder / "gaze.csv").exists():
        return _read_pupil_neon(folder)
    raise DataError("neither gaze_positions.csv (Pupil Core) nor gaze.csv (Neon) is in the "
                    "folder", path=str(folder))


def _increasing(stamps: Sequence[Any], lines: Sequence[int], path: Path) -> None:
    for index in range(1, len(stamps)):
        if not stamps[index] > stamps[index - 1]:
            raise DataError(f"timestamp {stamps[index]} does not increase (previous "
                            f"{stamps[index - 1]})", path=str(path), line=lines[index])


def _read_pupil_core(folder: Path) -> TrackerLog:
    path = folder / "gaze_positions.csv"
    header, rows = _read_csv(path)
    _need(header, ["gaze_timestamp", "norm_pos_x", "norm_pos_y", "confidence"], path)
    stamps = [_num(r, "gaze_timestamp", path, n) for n, r in rows]
    _increasing(stamps, [n for n, _ in rows], path)
    x = np.array([_num(r, "norm_pos_x", path, n) for n, r in rows], float)
    y = np.array([_num(r, "norm_pos_y", path, n) for n, r in rows], float)
    confidence = np.array([_num(r, "confidence", path, n) for n, r in rows], float)
    events: list[TrackerEvent] = []
    fixations = folder / "fixations.csv"
    if fixations.exists():
        fheader, frows = _read_csv(fixations)
        _need(fheader, ["start_timestamp", "duration", "norm_pos_x", "norm_pos_y"], fixations)
        for n, r in frows:  # Core fixation durations are in ms
            events.append(TrackerEvent(
                _num(r, "start_timestamp", fixations, n),
                _num(r, "duration", fixations, n) / 1000.0, "fixation",
                x=_num(r, "norm_pos_x", fixations, n), y=_num(r, "norm_pos_y", fixations, n),
                message=f"id={r.get('id', '')} dispersion={r.get('dispersion', '')} "
                        f"confidence={r.get('confidence', '')}"))
    blinks = folder / "blinks.csv"
    if blinks.exists():
        bheader, brows = _read_csv(blinks)
        _need(bheader, ["start_timestamp", "duration"], blinks)
        for n, r in brows:  # Core blink durations are in s
            events.append(TrackerEvent(_num(r, "start_timestamp", blinks, n),
                                       _num(r, "duration", blinks, n), "blink",
                                       message=f"id={r.get('id', '')} "
                                               f"confidence={r.get('confidence', '')}"))
    annotations = folder / "annotations.csv"
    if annotations.exists():
        aheader, arows = _read_csv(annotations)
        _need(aheader, ["timestamp", "label"], annotations)
        for n, r in arows:
            events.append(TrackerEvent(_num(r, "timestamp", annotations, n), None, "message",
                                       message=r["label"]))
    events.sort(key=lambda e: e.onset)
    info = _json_or_empty(folder / "info.player.json")
    times = np.asarray(stamps, float)
    return TrackerLog(
        path=folder, fmt="pupil-csv", timestamp_unit="s",
        sampling_frequency_hz=_rate_from_stamps(times, "s", path),
        recordings=[EyeSamples("cyclopean", times, x, y, None,
                               {"confidence": confidence})],
        events=events, manufacturer="Pupil Labs", model="Pupil Core",
        software_versions=f"Pupil Capture {info['recording_software_version']}"
        if "recording_software_version" in info else "Pupil Player export",
        coordinate_system="gaze-in-world", coordinate_units="arbitrary",
        environment_coordinates="bottom-left", needs_screen=False,
        pupil_description="Not exported in gaze_positions.csv.", method="pupil (3D eye model)",
        extra_columns={"confidence": ("Pupil Labs gaze confidence, 0..1 (below 0.6 is "
                                      "usually treated as unreliable).", None)},
        notes={"coordinates": "norm_pos_x, norm_pos_y: normalised world-camera image "
                              "coordinates, 0..1, origin bottom-left",
               "sampling_frequency": "median interval of the gaze timestamps"})


def _read_pupil_neon(folder: Path) -> TrackerLog:
    path = folder / "gaze.csv"
    header, rows = _read_csv(path)
    _need(header, ["timestamp [ns]", "gaze x [px]", "gaze y [px]"], path)
    stamps = [_num(r, "timestamp [ns]", path, n, integer=True) for n, r in rows]
    _increasing(stamps, [n for n, _ in rows], path)
    x = np.array([_num(r, "gaze x [px]", path, n) for n, r in rows], float)
    y = np.array([_num(r, "gaze y [px]", path, n) for n, r in rows], float)
    extra: dict[str, np.ndarray] = {}
    described: dict[str, tuple[str, str | None]] = {}
    if "worn" in header:
        extra["worn"] = np.array([_num(r, "worn", path, n) for n, r in rows], float)
        described["worn"] = ("Neon's worn detector: 1 worn, 0 not worn.", None)
    events: list[TrackerEvent] = []
    for name, label in (("fixations.csv", "fixation"), ("saccades.csv", "saccade"),
                        ("blinks.csv", "blink")):
        table = folder / name
        if not table.exists():
            continue
        theader, trows = _read_csv(table)
        _need(theader, ["start timestamp [ns]", "end timestamp [ns]"], table)
        for n, r in trows:
            start = _num(r, "start timestamp [ns]", table, n, integer=True)
            end = _num(r, "end timestamp [ns]", table, n, integer=True)
            fx = fy = None
            message = None
            if label == "fixation" and "fixation x [px]" in theader:
                fx, fy = _num(r, "fixation x [px]", table, n), _num(r, "fixation y [px]",
                                                                   table, n)
            if label == "saccade":
                message = " ".join(f"{k}={r[k]}" for k in ("amplitude [deg]",
                                                           "peak velocity [px/s]") if k in r)
                message = message or None
            events.append(TrackerEvent(start, end - start, label, message=message, x=fx,
                                       y=fy))
    table = folder / "events.csv"
    if table.exists():
        theader, trows = _read_csv(table)
        _need(theader, ["timestamp [ns]", "name"], table)
        for n, r in trows:
            events.append(TrackerEvent(_num(r, "timestamp [ns]", table, n, integer=True),
                                       None, "message", message=r["name"]))
    events.sort(key=lambda e: e.onset)
    info = _json_or_empty(folder / "info.json")
    times = np.asarray(stamps, dtype=np.int64)
    return TrackerLog(
        path=folder, fmt="pupil-csv", timestamp_unit="ns",
        sampling_frequency_hz=_rate_from_stamps(times, "ns", path),
        recordings=[EyeSamples("cyclopean", times, x, y, None, extra)], events=events,
        manufacturer="Pupil Labs", model="Neon",
        software_versions=f"Neon Companion {info['app_version']}" if "app_version" in info
        else "Pupil Cloud export",
        serial_number=str(info["module_serial_number"]) if "module_serial_number" in info
        else None,
        coordinate_system="gaze-in-world", coordinate_units="pixel",
        environment_coordinates="top-left", needs_screen=False,
        pupil_description="Not exported in gaze.csv.", method="neural network (NeonNet)",
        extra_columns=described,
        notes={"coordinates": "gaze x [px], gaze y [px]: scene-camera image pixels, origin "
                              "top-left",
               "sampling_frequency": "median interval of the gaze timestamps"})


def _json_or_empty(path: Path) -> dict[str, Any]:
    if not path.exists():
        return {}
    try:
        value = json.loads(read_utf8(path))
    except json.JSONDecodeError as exc:
        raise DataError(f"invalid JSON: {exc.msg}", path=str(path), line=exc.lineno) from None
    return value if isinstance(value, dict) else {}
