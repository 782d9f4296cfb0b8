"""Eye trackers behind :class:`impep.hardware.interfaces.EyeTracker`: the mouse and a log replay.

The free-viewing experiments of thesis sec. 6.2.1 (Figs 6.1-6.2) record where a subject looks
in a virtual room; the lab's setup had eye trackers integrated in a head-mounted display. Two
trackers here stand in for a real one, behind the same interface (``open``, ``read(timeout)``
returning :class:`~impep.hardware.interfaces.GazeSample` on the screen, ``close``), so that a real
driver can be added later without touching the experiments:

:class:`MouseEyeTracker`
    The pointer stands in for gaze (pilots, demonstrations, tests): a sampling thread reads
    the pointer position at ``rate_hz`` on the presentation clock. The default pointer is the
    X11 pointer (``XQueryPointer`` on its own display connection, read from the sampling
    thread only); any ``pointer()`` callable returning ``(x, y)`` in screen pixels, or None
    while the position is unknown, can be given instead.
:class:`ReplayEyeTracker`
    Re-plays a recorded gaze log in real time on the presentation clock (the first sample at
    :meth:`~ReplayEyeTracker.open`), or as fast as it is read (``realtime=False``): a BIDS
    eye-tracking recording (``*_physio.tsv.gz`` with its ``*_physio.json`` sidecar, as
    :mod:`impep.experiments.presentation.eyetracking` writes it) or a TSV/CSV file with a header
    (``t``/``timestamp``, ``x``/``x_coordinate``, ``y``/``y_coordinate``, optional
    ``pupil``/``pupil_size``, ``valid``). Samples are re-timed, never re-ordered or
    interpolated; an invalid sample (``valid = 0``, or NaN coordinates) stays invalid.

Gaze positions are screen pixels, origin top-left, ``x`` right and ``y`` down (BIDS
``gaze-on-screen``), NaN when invalid.

Examples
--------
>>> import io, tempfile, pathlib
>>> log = pathlib.Path(tempfile.mkdtemp()) / "gaze.tsv"
>>> _ = log.write_text("t\\tx\\ty\\n0.0\\t100\\t200\\n0.004\\t101\\t200\\n0.008\\tnan\\tnan\\n")
>>> tracker = ReplayEyeTracker(log, realtime=False)
>>> tracker.open()
>>> [(round(s.t - tracker.start_time, 3), s.x, s.valid) for s in tracker.read(0.0)]
[(0.0, 100.0, True), (0.004, 101.0, True), (0.008, nan, False)]
>>> tracker.rate_hz
250.0
"""

from __future__ import annotations

import csv
import ctypes
import ctypes.util
import gzip
import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np

from impep.models.errors import ConfigError, DataError, DeviceError, check_range

from .interfaces import DeviceInfo, DeviceStats, GazeSample

__all__ = ["MouseEyeTracker", "ReplayEyeTracker", "x11_pointer", "load_gaze_log", "GazeLog"]

log = logging.getLogger(__name__)

Pointer = Callable[[], "tuple[float, float] | None"]


# --------------------------------------------------------------------------------- pointer


def x11_pointer(display: str | None = None) -> Pointer:
    """A ``pointer()`` reading the X11 pointer position on the root window (screen pixels).

    The display connection is opened on the first call, in the calling thread (call it from
    one thread only, as the mouse tracker's sampling thread does).

    Raises
    ------
    DeviceError
        When libX11 or the display cannot be opened.
    """
    state: dict[str, object] = {}

    def pointer() -> tuple[float, float] | None:
        if "lib" not in state:
            name = ctypes.util.find_library("X11")
            if name is None:
                raise DeviceError("libX11 not found: the mouse tracker needs an X11 session",
                                  device="mouse")
            lib = ctypes.CDLL(name)
            lib.XOpenDisplay.restype = ctypes.c_void_p
            lib.XOpenDisplay.argtypes = [ctypes.c_char_p]
            lib.XDefaultRootWindow.restype = ctypes.c_ulong
            lib.XDefaultRootWindow.argtypes = [ctypes.c_void_p]
            lib.XQueryPointer.restype = ctypes.c_int
            lib.XQueryPointer.argtypes = [ctypes.c_void_p, ctypes.c_ulong] + [
                ctypes.c_void_p] * 7
            handle = lib.XOpenDisplay(display.encode() if display else None)
            if not handle:
                raise DeviceError(f"cannot open X display {display or '(DISPLAY)'} for the "
                                  "mouse tracker", device="mouse")
            state.update(lib=lib, display=handle, root=lib.XDefaultRootWindow(handle))
        lib, handle, root = state["lib"], state["display"], state["root"]
        root_return, child = ctypes.c_ulong(), ctypes.c_ulong()
        x, y, wx, wy, mask = (ctypes.c_int(), ctypes.c_int(), ctypes.c_int(), ctypes.c_int(),
                              ctypes.c_uint())
        same_screen = lib.XQueryPointer(handle, root, ctypes.byref(root_return),
                                        ctypes.byref(child), ctypes.byref(x), ctypes.byref(y),
                                        ctypes.byref(wx), ctypes.byref(wy), ctypes.byref(mask))
        if not same_screen:
            return None
        return float(x.value), float(y.value)

    return pointer


# ------------------------------------------------------------------------------ the mouse


class MouseEyeTracker:
    """The pointer as a gaze tracker (implements :class:`impep.hardware.interfaces.EyeTracker`).

    Parameters
    ----------
    pointer : callable or None
        ``pointer() -> (x, y) | None`` in screen pixels; default :func:`x11_pointer`.
    rate_hz : float
        Sampling rate of the pointer, Hz (default 120).
    screen_px : (int, int) or None
        Screen size; a position outside it is an invalid sample (the pointer left the screen).
    origin_px : (float, float)
        Screen position of the presentation's top-left corner (subtracted from the pointer).
    clock : callable
        The presentation clock (``time.monotonic``).
    max_buffer : int
        Samples kept between reads (oldest dropped and counted in ``stats.overflows``).
    """

    def __init__(self, pointer: Pointer | None = None, *, rate_hz: float = 120.0,
                 screen_px: tuple[int, int] | None = None,
                 origin_px: tuple[float, float] = (0.0, 0.0),
                 clock: Callable[[], float] = time.monotonic, max_buffer: int = 100_000):
        check_range("rate_hz", rate_hz, low=1.0, high=10_000.0)
        check_range("max_buffer", max_buffer, low=1)
        self.rate_hz = float(rate_hz)
        self._pointer = pointer
        self.screen_px = screen_px
        self.origin_px = (float(origin_px[0]), float(origin_px[1]))
        self.clock = clock
        self.info = DeviceInfo("eyetracker", "mouse", "pointer",
                               "the pointer stands in for gaze (pilots and tests)")
        self.stats = DeviceStats()
        self._buffer: deque[GazeSample] = deque(maxlen=int(max_buffer))
        self._lock = threading.Condition()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._error: BaseException | None = None

    def open(self) -> None:
        """Start sampling (a daemon thread). Raises DeviceError when the pointer fails."""
        if self._thread is not None:
            return
        self._stop.clear()
        started = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(started,), daemon=True,
                                        name="impep-mouse-tracker")
        self._thread.start()
        started.wait(5.0)
        if self._error is not None:
            error, self._error = self._error, None
            self._thread = None
            raise error if isinstance(error, DeviceError) else DeviceError(
                f"the mouse tracker failed: {error}", device="mouse")

    def _sample(self, pointer: Pointer) -> GazeSample:
        t = self.clock()
        position = pointer()
        if position is None:
            return GazeSample(t, math.nan, math.nan, valid=False)
        x, y = position[0] - self.origin_px[0], position[1] - self.origin_px[1]
        inside = self.screen_px is None or (0 <= x < self.screen_px[0]
                                            and 0 <= y < self.screen_px[1])
        if not inside:
            return GazeSample(t, math.nan, math.nan, valid=False)
        return GazeSample(t, x, y, valid=True)

    def _run(self, started: threading.Event) -> None:
        try:
            pointer = self._pointer or x11_pointer()
            first = self._sample(pointer)
        except BaseException as exc:  # noqa: BLE001 - reported by open()
            self._error = exc
            started.set()
            return
        self._push(first)
        started.set()
        period = 1.0 / self.rate_hz
        due = first.t
        while not self._stop.is_set():
            due += period
            delay = due - self.clock()
            if delay > 0:
                self._stop.wait(delay)
            else:
                due = self.clock()  # fell behind: no burst of catch-up samples
            try:
                self._push(self._sample(pointer))
            except Exception as exc:  # noqa: BLE001 - the device vanished; read() raises it
                self._error = exc
                with self._lock:
                    self._lock.notify_all()
                return

    def _push(self, sample: GazeSample) -> None:
        with self._lock:
            if len(self._buffer) == self._buffer.maxlen:
                self.stats.overflows += 1
            self._buffer.append(sample)
            self.stats.samples += 1
            self._lock.notify_all()

    def read(self, timeout: float) -> list[GazeSample]:
        """Samples since the last call, waiting at most ``timeout`` s for the first.

        Raises
        ------
        DeviceError
            When the tracker is not open, or its pointer failed.
        """
        if self._thread is None:
            raise DeviceError("the mouse tracker is not open", device="mouse")
        with self._lock:
            if not self._buffer and timeout > 0:
                self._lock.wait(timeout)
            if self._error is not None:
                raise DeviceError(f"the mouse tracker failed: {self._error}", device="mouse")
            samples = list(self._buffer)
            self._buffer.clear()
        return samples

    def close(self) -> None:
        """Stop sampling; safe to call twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self._thread = None


# ------------------------------------------------------------------------------- the replay


class GazeLog:
    """A recorded gaze log as arrays (s, px, px, device units, bool), in time order."""

    def __init__(self, t: np.ndarray, x: np.ndarray, y: np.ndarray, pupil: np.ndarray,
                 valid: np.ndarray, *, recorded_eye: str | None = None,
                 sampling_hz: float | None = None, source: str = ""):
        self.t = np.asarray(t, dtype=float)
        self.x = np.asarray(x, dtype=float)
        self.y = np.asarray(y, dtype=float)
        self.pupil = np.asarray(pupil, dtype=float)
        self.valid = np.asarray(valid, dtype=bool) & np.isfinite(self.x) & np.isfinite(self.y)
        n = self.t.size
        if not (self.x.size == self.y.size == self.pupil.size == self.valid.size == n):
            raise DataError("gaze log columns differ in length", path=source)
        if n == 0:
            raise DataError("the gaze log has no samples", path=source)
        if not np.all(np.isfinite(self.t)) or np.any(np.diff(self.t) < 0):
            raise DataError("gaze log times must be finite and non-decreasing", path=source)
        self.recorded_eye = recorded_eye
        self.source = source
        if sampling_hz is None and n > 1:
            steps = np.diff(self.t)
            steps = steps[steps > 0]
            sampling_hz = 1.0 / float(np.median(steps)) if steps.size else None
        self.sampling_hz = sampling_hz

    def __len__(self) -> int:
        return int(self.t.size)


_ALIASES = {"t": "timestamp", "time": "timestamp", "x": "x_coordinate", "y": "y_coordinate",
            "pupil": "pupil_size"}


def load_gaze_log(path: str | Path) -> GazeLog:
    """Read a gaze log: a BIDS eye-tracking recording or a TSV/CSV file with a header.

    Raises
    ------
    DataError
        Naming the file (and line) of a missing file, a missing column or a bad value.
    """
    path = Path(path)
    if not path.exists():
        raise DataError("gaze log not found", path=str(path))
    name = path.name
    recorded_eye = sampling = None
    if name.endswith("_physio.tsv.gz"):
        sidecar_path = path.with_name(name[:-len(".tsv.gz")] + ".json")
        try:
            sidecar = json.loads(sidecar_path.read_text(encoding="utf-8"))
            columns = list(sidecar["Columns"])
        except (OSError, KeyError, ValueError) as exc:
            raise DataError(f"a BIDS physio file needs its sidecar with Columns: {exc}",
                            path=str(sidecar_path)) from None
        recorded_eye = sidecar.get("RecordedEye")
        sampling = sidecar.get("SamplingFrequency")
        with gzip.open(path, "rt", encoding="utf-8") as handle:
            rows = [line.rstrip("\n").split("\t") for line in handle if line.strip()]
        header = columns
    else:
        opener = gzip.open if name.endswith(".gz") else open
        with opener(path, "rt", encoding="utf-8", newline="") as handle:
            text = handle.read()
        dialect = "excel-tab" if "\t" in text.split("\n", 1)[0] else "excel"
        table = list(csv.reader(text.splitlines(), dialect=dialect))
        if not table:
            raise DataError("empty gaze log", path=str(path))
        header, rows = [h.strip().lower() for h in table[0]], table[1:]
    header = [_ALIASES.get(h, h) for h in header]
    for needed in ("timestamp", "x_coordinate", "y_coordinate"):
        if needed not in header:
            raise DataError(f"the gaze log has no {needed} column (columns: {header})",
                            path=str(path))
    index = {h: i for i, h in enumerate(header)}
    values = {k: [] for k in ("timestamp", "x_coordinate", "y_coordinate", "pupil_size",
                              "valid")}
    for number, row in enumerate(rows, start=2):
        if len(row) != len(header):
            raise DataError(f"expected {len(header)} fields, got {len(row)}", path=str(path),
                            line=number)
        try:
            for key in ("timestamp", "x_coordinate", "y_coordinate"):
                values[key].append(_number(row[index[key]]))
            values["pupil_size"].append(_number(row[index["pupil_size"]])
                                        if "pupil_size" in index else math.nan)
            values["valid"].append(_flag(row[index["valid"]]) if "valid" in index else True)
        except ValueError as exc:
            raise DataError(str(exc), path=str(path), line=number) from None
    return GazeLog(values["timestamp"], values["x_coordinate"], values["y_coordinate"],
                   values["pupil_size"], values["valid"], recorded_eye=recorded_eye,
                   sampling_hz=float(sampling) if sampling else None, source=str(path))


def _number(text: str) -> float:
    text = text.strip()
    if text in ("n/a", "", "nan", "NaN"):
        return math.nan
    return float(text)


def _flag(text: str) -> bool:
    text = text.strip().lower()
    if text in ("1", "true", "yes"):
        return True
    if text in ("0", "false", "no", "n/a", ""):
        return False
    raise ValueError(f"valid must be 0/1 or true/false, got {text!r}")


class ReplayEyeTracker:
    """Re-plays a gaze log (implements :class:`impep.hardware.interfaces.EyeTracker`).

    Parameters
    ----------
    source : str, Path or GazeLog
        The log (:func:`load_gaze_log`).
    realtime : bool
        True: sample ``i`` becomes available at ``start_time + (t_i - t_0)`` on ``clock``
        (the first at :meth:`open`); False: :meth:`read` returns up to ``chunk`` samples per
        call at once, timed the same way.
    clock : callable
        The presentation clock.
    chunk : int
        Samples per read without real time.
    loop : bool
        Start the log again after its end (else the tracker is exhausted: reads return
        nothing and :attr:`exhausted` is True).
    """

    def __init__(self, source: str | Path | GazeLog, *, realtime: bool = True,
                 clock: Callable[[], float] = time.monotonic, chunk: int = 64,
                 loop: bool = False):
        self.log = source if isinstance(source, GazeLog) else load_gaze_log(source)
        check_range("chunk", chunk, low=1)
        self.realtime = bool(realtime)
        self.clock = clock
        self.chunk = int(chunk)
        self.loop = bool(loop)
        self.rate_hz = float(self.log.sampling_hz or 0.0)
        if self.rate_hz <= 0:
            raise ConfigError("cannot tell the gaze log's sampling rate (one sample only?)")
        self.info = DeviceInfo("eyetracker", "replay", self.log.source,
                               f"replay of {Path(self.log.source).name or 'a gaze log'}")
        self.stats = DeviceStats()
        self.start_time: float | None = None
        self._next = 0
        self._lap = 0

    @property
    def duration_s(self) -> float:
        """Length of one pass through the log, s (one sample period past the last)."""
        return float(self.log.t[-1] - self.log.t[0]) + 1.0 / self.rate_hz

    @property
    def exhausted(self) -> bool:
        """Whether every sample has been read (never, with ``loop``)."""
        return not self.loop and self._next >= len(self.log)

    def open(self) -> None:
        """Start the replay now: the first sample is at the clock's current time."""
        self.start_time = self.clock()
        self._next, self._lap = 0, 0

    def _time(self, i: int, lap: int) -> float:
        return self.start_time + lap * self.duration_s + float(self.log.t[i] - self.log.t[0])

    def read(self, timeout: float) -> list[GazeSample]:
        """Samples due since the last call (waiting at most ``timeout`` s for one).

        Raises
        ------
        DeviceError
            When the tracker is not open.
        """
        if self.start_time is None:
            raise DeviceError("the replay tracker is not open", device="replay")
        if self.exhausted:
            return []
        if self.realtime:
            due = self._time(self._next, self._lap)
            wait = due - self.clock()
            if wait > 0:
                if wait > timeout:
                    time.sleep(max(0.0, timeout))
                    if self._time(self._next, self._lap) > self.clock():
                        return []
                else:
                    time.sleep(wait)
            now = self.clock()
            limit = math.inf
        else:
            now, limit = math.inf, self.chunk
        out: list[GazeSample] = []
        log_ = self.log
        while len(out) < limit and not self.exhausted:
            t = self._time(self._next, self._lap)
            if t > now:
                break
            i = self._next
            valid = bool(log_.valid[i])
            out.append(GazeSample(t, float(log_.x[i]) if valid else math.nan,
                                  float(log_.y[i]) if valid else math.nan,
                                  float(log_.pupil[i]), valid))
            self._next += 1
            if self._next >= len(log_) and self.loop:
                self._next, self._lap = 0, self._lap + 1
        self.stats.samples += len(out)
        return out

    def close(self) -> None:
        """Stop the replay; safe to call twice."""
        self.start_time = None
