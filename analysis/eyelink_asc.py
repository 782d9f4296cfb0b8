"""EyeLink ASC (EDF2ASC text) logs, parsed by hand into a :class:`TrackerLog`.

This parser is written by hand on purpose: the packages on the registry that read ASC either
drop what they do not know (messages, INPUT, blocks), pick one eye, interpolate blinks, or
need pandas regular expressions that take minutes on an hour at 1000 Hz. Here every line is
either understood or counted, per its first word, in :attr:`TrackerLog.unknown_lines` (written
into the sidecar and printed by ``impep import eyetracking``), and every sample is kept.

What is read (SR Research, *EyeLink 1000 Plus User Manual*, sec. 4.9 "ASC file format", and
*EDF Access C API*, "ASC file structure"):

- ``**`` preamble lines (``VERSION``, ``SOURCE``, the host software line, ``CAMERA``,
  ``SERIAL NUMBER``, ``CONVERTED FROM ... using edfapi``);
- ``START <time> <eyes> SAMPLES EVENTS`` / ``END <time> SAMPLES EVENTS RES <xr> <yr>``
  recording blocks; every sample and event line must be inside one, and a file that ends
  inside a block (no ``END``) is truncated;
- ``SAMPLES`` / ``EVENTS`` lines (``GAZE LEFT RIGHT VEL RES RATE 1000.00 TRACKING CR FILTER 2
  INPUT``): the recorded eyes, the optional sample columns and the sampling rate. A rate that
  changes inside a block, or between blocks, is refused (one ``SamplingFrequency``);
- ``PRESCALER`` / ``VPRESCALER`` (positions and velocities are divided by them), ``PUPIL
  AREA|DIAMETER``;
- samples: monocular ``time x y pupil``, binocular ``time xl yl pl xr yr pr``, then
  ``xv yv`` per eye with ``VEL``, ``xr yr`` with ``RES``, the port value with ``INPUT``, then
  the flags word(s) (``...``, ``C.R..``: not written). ``.`` is a missing value (n/a);
- ``SFIX``/``SSACC``/``SBLINK`` (the start lines; the ``E`` lines repeat their start) and
  ``EFIX <eye> <start> <end> <dur> <axp> <ayp> <aps>``, ``ESACC <eye> <start> <end> <dur>
  <sxp> <syp> <exp> <eyp> <ampl> <pv>``, ``EBLINK <eye> <start> <end> <dur>`` (optional
  resolution fields after them);
- ``MSG <time> <text>`` (``DISPLAY_COORDS l t r b`` and ``GAZE_COORDS l t r b`` give the
  screen resolution, ``RECCFG`` the tracking mode), ``INPUT <time> <value>``, ``BUTTON
  <time> <button> <state>``.

Examples
--------
>>> import tempfile, pathlib
>>> path = pathlib.Path(tempfile.mkdtemp()) / "rec.asc"
>>> _ = path.write_text("MSG\\t999 DISPLAY_COORDS 0 0 1023 767\\n"
...                     "START\\t1000 \\tLEFT\\tSAMPLES\\tEVENTS\\n"
...                     "SAMPLES\\tGAZE\\tLEFT\\tRATE\\t500.00\\tTRACKING\\tCR\\tFILTER\\t2\\n"
...                     "1000\\t 512.0\\t 384.0\\t 1000.0\\t...\\n"
...                     "VFRAME 3\\n"
...                     "END\\t1002 \\tSAMPLES\\tEVENTS\\tRES\\t 30.0\\t 30.0\\n")
>>> log = read_eyelink_asc(path)
>>> log.screen_resolution, log.unknown_lines
((1024, 768), {'VFRAME': 1})
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from impep.analysis.schema import read_bytes
from impep.analysis.tracker_log import EyeSamples, TrackerEvent, TrackerLog
from impep.models.errors import DataError

__all__ = ["read_eyelink_asc"]

_NAN = math.nan
_EYES = {"L": "left", "R": "right", "LEFT": "left", "RIGHT": "right"}


@dataclass
class _Layout:
    """The sample columns a ``SAMPLES`` line announces."""

    eyes: tuple[str, ...]
    velocity: bool
    resolution: bool
    input: bool
    rate: float
    line: int
    n_numbers: int = field(init=False, compare=False)

    def __post_init__(self) -> None:
        n = len(self.eyes)
        self.n_numbers = 1 + 3 * n + (2 * n if self.velocity else 0) \
            + (2 if self.resolution else 0) + (1 if self.input else 0)


@dataclass
class _State:
    path: Path
    block_start: int | None = None  # line of the open START
    block_eyes: tuple[str, ...] | None = None
    layout: _Layout | None = None
    rate: float | None = None
    rate_line: int | None = None
    eyes: tuple[str, ...] | None = None
    eyes_line: int | None = None
    prescaler: float = 1.0
    vprescaler: float = 1.0
    times: list = field(default_factory=list)
    segment: list = field(default_factory=list)  # the rows of the open block's samples
    segment_lines: list = field(default_factory=list)
    segments: list = field(default_factory=list)  # (layout, prescaler, vprescaler, rows)
    events: list = field(default_factory=list)
    unknown: dict[str, int] = field(default_factory=dict)
    unknown_first: dict[str, int] = field(default_factory=dict)
    preamble: dict[str, str] = field(default_factory=dict)
    display: tuple[tuple[int, int], int] | None = None
    gaze_coords: tuple[tuple[int, int], int] | None = None
    recording_mode: str | None = None
    pupil: str = "AREA"
    blocks: int = 0
    float_time: bool = False

    def fail(self, message: str, line: int) -> DataError:
        return DataError(message, path=str(self.path), line=line)


def _time(text: str, state: _State, line: int) -> int | float:
    try:
        if "." in text:
            state.float_time = True
            return float(text)
        return int(text)
    except ValueError:
        raise state.fail(f"timestamp {text!r} is not a number", line) from None


def _value(text: str, state: _State, line: int) -> float:
    if text == ".":
        return _NAN
    try:
        return float(text)
    except ValueError:
        raise state.fail(f"{text!r} is not a number or '.'", line) from None


def _coords(text: str, state: _State, line: int, what: str) -> tuple[int, int]:
    """``l t r b`` of DISPLAY_COORDS / GAZE_COORDS -> (width, height) pixels."""
    parts = text.split()
    try:
        left, top, right, bottom = (float(p) for p in parts[:4])
    except ValueError:
        raise state.fail(f"{what} needs four numbers (left top right bottom), got "
                         f"{text!r}", line) from None
    if len(parts) < 4:
        raise state.fail(f"{what} needs four numbers (left top right bottom), got {text!r}",
                         line)
    return int(round(right - left + 1)), int(round(bottom - top + 1))


def _layout(words: list[str], state: _State, line: int) -> _Layout:
    """The ``SAMPLES`` (or ``EVENTS``) line's eyes, optional columns and rate."""
    eyes = tuple(_EYES[w] for w in words if w in ("LEFT", "RIGHT"))
    if not eyes:
        raise state.fail(f"{words[0]} line names no eye (LEFT, RIGHT)", line)
    try:
        rate = float(words[words.index("RATE") + 1])
    except (ValueError, IndexError):
        raise state.fail(f"{words[0]} line has no RATE <Hz>", line) from None
    if not 0 < rate <= 10000:
        raise state.fail(f"sampling RATE must be > 0 Hz, got {rate:g}", line)
    return _Layout(eyes, "VEL" in words, "RES" in words, "INPUT" in words, rate, line)


def _set_rate(layout: _Layout, state: _State, line: int, word: str) -> None:
    if state.rate is None:
        state.rate, state.rate_line = layout.rate, line
    elif layout.rate != state.rate:
        where = ("inside the recording block that starts at line "
                 f"{state.block_start}" if state.block_start is not None else "between blocks")
        raise state.fail(f"{word} RATE {layout.rate:g} Hz differs from {state.rate:g} Hz (line "
                         f"{state.rate_line}) {where}: a sampling rate that changes cannot be "
                         "written as one recording; split the file at its blocks", line)
    if state.eyes is None:
        state.eyes, state.eyes_line = layout.eyes, line
    elif layout.eyes != state.eyes:
        raise state.fail(f"{word} records {'+'.join(layout.eyes)} but line {state.eyes_line} "
                         f"recorded {'+'.join(state.eyes)}: the recorded eye changes; split "
                         "the file at its blocks", line)


def _sample(words: list[str], state: _State, line: int) -> None:
    """One sample line: its time and its numbers (``.`` -> NaN) onto the block's segment."""
    layout = state.layout
    if layout is None:
        if state.block_start is None:
            raise state.fail("sample outside a START ... END recording block", line)
        raise state.fail("sample before the block's SAMPLES line (eyes and rate unknown)", line)
    need = layout.n_numbers
    if len(words) < need:
        raise state.fail(f"sample has {len(words)} fields, the SAMPLES line (line "
                         f"{layout.line}) announces {need}: a line cut short (truncated "
                         "file?)", line)
    text = words[0]
    try:
        stamp = int(text)
    except ValueError:
        stamp = _time(text, state, line)
    times = state.times
    if times and stamp <= times[-1]:
        raise state.fail(f"sample time {text} does not increase (previous {times[-1]})", line)
    times.append(stamp)
    state.segment.append(words[1:need])  # converted by NumPy when the segment closes
    state.segment_lines.append(line)


def _event(words: list[str], state: _State, line: int) -> None:
    kind = words[0]
    if state.block_start is None:
        raise state.fail(f"{kind} outside a START ... END recording block", line)
    need = {"EFIX": 8, "ESACC": 11, "EBLINK": 5}[kind]
    if len(words) < need:
        raise state.fail(f"{kind} needs {need - 1} fields after it, got {len(words) - 1} (a "
                         "line cut short?)", line)
    eye = _EYES.get(words[1])
    if eye is None:
        raise state.fail(f"{kind} eye must be L or R, got {words[1]!r}", line)
    onset, end = _time(words[2], state, line), _time(words[3], state, line)
    duration = _time(words[4], state, line)
    if end < onset:
        raise state.fail(f"{kind} ends ({words[3]}) before it starts ({words[2]})", line)
    if kind == "EFIX":
        x, y = (_value(w, state, line) / state.prescaler for w in words[5:7])
        message = f"aps={words[7]}"
        state.events.append(TrackerEvent(onset, duration, "fixation", eye, message,
                                         None if math.isnan(x) else x,
                                         None if math.isnan(y) else y))
    elif kind == "ESACC":
        for w in words[5:11]:
            _value(w, state, line)
        message = (f"sxp={words[5]} syp={words[6]} exp={words[7]} eyp={words[8]} "
                   f"ampl={words[9]} pv={words[10]}")
        state.events.append(TrackerEvent(onset, duration, "saccade", eye, message))
    else:
        state.events.append(TrackerEvent(onset, duration, "blink", eye))


def _message(line_text: str, state: _State, line: int) -> None:
    parts = line_text.split(None, 2)
    if len(parts) < 2:
        raise state.fail("MSG needs a time", line)
    stamp = _time(parts[1], state, line)
    text = parts[2].strip() if len(parts) > 2 else ""
    body = re.sub(r"^-?\d+\s+", "", text)  # a message written with an offset: "MSG t -12 X"
    for key in ("DISPLAY_COORDS", "GAZE_COORDS"):
        if body.startswith(key + " ") or body.startswith(key + "\t"):
            size = _coords(body[len(key):], state, line, key)
            attribute = "display" if key == "DISPLAY_COORDS" else "gaze_coords"
            seen = getattr(state, attribute)
            if seen is not None and seen[0] != size:
                raise state.fail(f"{key} {size[0]}x{size[1]} differs from {key} "
                                 f"{seen[0][0]}x{seen[0][1]} at line {seen[1]}: the screen "
                                 "geometry changes within the file", line)
            if seen is None:
                setattr(state, attribute, (size, line))
    if body.startswith("RECCFG "):
        state.recording_mode = body.split()[1] if len(body.split()) > 1 else None
    state.events.append(TrackerEvent(stamp, None, "message", None, text))


def _unknown(word: str, state: _State, line: int) -> None:
    state.unknown[word] = state.unknown.get(word, 0) + 1
    state.unknown_first.setdefault(word, line)


def _close_segment(state: _State) -> None:
    """Keep the samples read under the current SAMPLES line (with its prescalers)."""
    if state.segment:
        state.segments.append((state.layout, state.prescaler, state.vprescaler,
                               _numbers(state)))
    state.segment, state.segment_lines = [], []


def _numbers(state: _State) -> np.ndarray:
    """The open segment's sample fields as floats (``.`` -> NaN), converted in bulk; a field
    that is not a number is reported with its line."""
    table = np.asarray(state.segment, dtype=str)
    table[table == "."] = "nan"
    try:
        return table.astype(float)
    except ValueError:
        for row, line in zip(state.segment, state.segment_lines, strict=True):
            for w in row:
                _value(w, state, line)  # raises, naming the field and its line
        raise


def _segment_columns(layout: _Layout, prescaler: float, vprescaler: float,
                     table: np.ndarray) -> dict[str, np.ndarray]:
    """``eye:name`` -> values of one segment (module docstring's column order)."""
    table = table.reshape(len(table), layout.n_numbers - 1)
    out: dict[str, np.ndarray] = {}
    n = len(layout.eyes)
    for index, eye in enumerate(layout.eyes):
        out[f"{eye}:x"] = table[:, 3 * index] / prescaler
        out[f"{eye}:y"] = table[:, 3 * index + 1] / prescaler
        out[f"{eye}:pupil"] = table[:, 3 * index + 2]
    at = 3 * n
    if layout.velocity:
        for index, eye in enumerate(layout.eyes):
            out[f"{eye}:x_velocity"] = table[:, at + 2 * index] / vprescaler
            out[f"{eye}:y_velocity"] = table[:, at + 2 * index + 1] / vprescaler
        at += 2 * n
    if layout.resolution:
        for eye in layout.eyes:
            out[f"{eye}:x_resolution"] = table[:, at]
            out[f"{eye}:y_resolution"] = table[:, at + 1]
        at += 2
    if layout.input:
        for eye in layout.eyes:
            out[f"{eye}:input_port"] = table[:, at]
    return out


def _decode(path: Path) -> tuple[str, str]:
    data = read_bytes(path)
    try:
        return data.decode("utf-8"), "utf-8"
    except UnicodeDecodeError:  # messages written by Windows experiment code
        return data.decode("latin-1"), "latin-1"


def read_eyelink_asc(path: str | Path) -> TrackerLog:
    """Parse an EDF2ASC file (module docstring) into a :class:`TrackerLog` (timestamps in ms).

    Raises
    ------
    DataError
        Naming the file and line: a sampling rate or recorded eye that changes, a sample or
        event outside a block or cut short, a malformed number, times that do not increase,
        a file that ends inside a block (truncated), screen coordinates that change, no
        samples at all.
    """
    path = Path(path)
    text, encoding = _decode(path)
    state = _State(path)
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    for number, raw in enumerate(lines, start=1):
        if raw[:1].isdigit():  # most lines: a sample
            _sample(raw.split(), state, number)
            continue
        line_text = raw.rstrip("\r")
        words = line_text.split()
        if not words:
            continue
        first = words[0]
        if first[0].isdigit():
            _sample(words, state, number)
        elif first in ("EFIX", "ESACC", "EBLINK"):
            _event(words, state, number)
        elif first in ("SFIX", "SSACC", "SBLINK"):
            if state.block_start is None:
                raise state.fail(f"{first} outside a START ... END recording block", number)
        elif first == "MSG":
            _message(line_text, state, number)
        elif first in ("INPUT", "BUTTON"):
            if len(words) < 3:
                raise state.fail(f"{first} needs a time and a value", number)
            stamp = _time(words[1], state, number)
            state.events.append(TrackerEvent(stamp, None, first.lower(), None,
                                             " ".join(words)))
        elif first == "START":
            if state.block_start is not None:
                raise state.fail(f"START inside the block that starts at line "
                                 f"{state.block_start} (no END before it)", number)
            state.block_start, state.layout = number, None
            state.blocks += 1
            state.block_eyes = tuple(_EYES[w] for w in words[2:] if w in ("LEFT", "RIGHT"))
        elif first == "END":
            if state.block_start is None:
                raise state.fail("END without START", number)
            _close_segment(state)
            state.block_start, state.layout = None, None
        elif first in ("SAMPLES", "EVENTS"):
            layout = _layout(words, state, number)
            _set_rate(layout, state, number, first)
            if first == "SAMPLES":
                if state.layout is not None and state.segment and state.layout != layout:
                    raise state.fail("a second SAMPLES line with other columns inside the "
                                     f"block that starts at line {state.block_start}", number)
                _close_segment(state)
                state.layout = layout
        elif first in ("PRESCALER", "VPRESCALER"):
            try:
                value = float(words[1])
            except (IndexError, ValueError):
                raise state.fail(f"{first} needs a number", number) from None
            if value <= 0:
                raise state.fail(f"{first} must be > 0, got {value:g}", number)
            _close_segment(state)  # the samples before it keep the old factor
            if first == "PRESCALER":
                state.prescaler = value
            else:
                state.vprescaler = value
        elif first == "PUPIL":
            state.pupil = words[1] if len(words) > 1 else state.pupil
        elif first.startswith("**"):
            body = line_text.lstrip("*").strip()
            key, _, value = body.partition(":")
            if value and key.isupper():
                state.preamble.setdefault(key.strip(), value.strip())
            elif body.upper().startswith("EYELINK"):
                state.preamble.setdefault("HOST", body)
        else:
            _unknown(first, state, number)
    if state.block_start is not None:
        raise state.fail(f"the file ends inside the recording block that starts at line "
                         f"{state.block_start} (no END line): truncated?", len(lines))
    if not state.times:
        raise DataError("no samples (no SAMPLES line, or EDF2ASC run with -ns / -e)",
                        path=str(path))
    return _log(state, encoding)


def _log(state: _State, encoding: str) -> TrackerLog:
    path = state.path
    eyes = tuple(e for e in ("left", "right") if e in (state.eyes or ()))
    dtype = np.float64 if state.float_time else np.int64
    times = np.asarray(state.times, dtype=dtype)
    extra_names = {"x_velocity": ("Gaze velocity, x (EDF2ASC VEL), divided by VPRESCALER.",
                                  "pixel/s"),
                   "y_velocity": ("Gaze velocity, y (EDF2ASC VEL).", "pixel/s"),
                   "x_resolution": ("Angular resolution, x (EDF2ASC RES).", "pixel/deg"),
                   "y_resolution": ("Angular resolution, y (EDF2ASC RES).", "pixel/deg"),
                   "input_port": ("Digital input port value (EDF2ASC INPUT).", None)}
    parts = [_segment_columns(*segment) for segment in state.segments]
    names = set(parts[0])
    for part, segment in zip(parts, state.segments, strict=True):
        if set(part) != names:
            raise DataError("the blocks' SAMPLES lines announce different sample columns (VEL, "
                            "RES, INPUT in some only): split the file at its blocks",
                            path=str(path), line=segment[0].line)
    column = {name: np.concatenate([part[name] for part in parts]) for name in names}
    recordings = []
    used: dict[str, tuple[str, str | None]] = {}
    for eye in eyes:
        extra = {}
        for name, described in extra_names.items():
            if f"{eye}:{name}" in column:
                extra[name] = column[f"{eye}:{name}"]
                used[name] = described
        recordings.append(EyeSamples(eye, times, column[f"{eye}:x"], column[f"{eye}:y"],
                                     column[f"{eye}:pupil"], extra))
    resolution = source = None
    if state.display is not None:
        resolution, line = state.display
        source = f"{path.name} line {line} (DISPLAY_COORDS)"
    if state.gaze_coords is not None:
        size, line = state.gaze_coords
        if resolution is not None and size != resolution:
            raise DataError(f"GAZE_COORDS {size[0]}x{size[1]} (line {line}) differs from "
                            f"DISPLAY_COORDS {resolution[0]}x{resolution[1]} (line "
                            f"{state.display[1]}): mismatched screen geometry in the file",
                            path=str(path), line=line)
        if resolution is None:
            resolution, source = size, f"{path.name} line {line} (GAZE_COORDS)"
    pre = state.preamble
    software = "; ".join(v for v in (pre.get("HOST"), pre.get("VERSION"),
                                     _converter(pre.get("CONVERTED FROM"))) if v)
    mode = state.recording_mode or ""
    notes: dict[str, Any] = {"blocks": state.blocks, "prescaler": state.prescaler,
                             "vprescaler": state.vprescaler, "pupil": state.pupil,
                             "sampling_frequency": f"SAMPLES line {state.rate_line}",
                             "encoding": encoding}
    if pre.get("DATE"):
        notes["date"] = pre["DATE"]
    return TrackerLog(
        path=path, fmt="eyelink-asc", timestamp_unit="ms",
        sampling_frequency_hz=float(state.rate), recordings=recordings, events=state.events,
        manufacturer="SR Research",
        model=pre.get("CAMERA") or pre.get("SOURCE") or pre.get("VERSION") or "EyeLink",
        software_versions=software, serial_number=pre.get("SERIAL NUMBER"),
        screen_resolution=resolution, screen_resolution_source=source,
        pupil_description=f"Pupil {state.pupil.lower()} (EDF2ASC PUPIL {state.pupil}), "
                          "EyeLink arbitrary units; 0 when the pupil was lost.",
        method="pupil" if mode.startswith("P") and "CR" not in mode else "P-CR",
        unknown_lines=dict(state.unknown), unknown_first_line=dict(state.unknown_first),
        extra_columns=used, notes=notes)


def _converter(text: str | None) -> str | None:
    """``edfapi 4.2.1`` from ``CONVERTED FROM x.edf using edfapi 4.2.1 Mar 4 2021``."""
    if not text:
        return None
    match = re.search(r"using (.*)$", text)
    return f"converted by {match.group(1).strip()}" if match else None
