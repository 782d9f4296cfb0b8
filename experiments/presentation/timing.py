"""Frame timing of the presentation backends: flip statistics, dropped frames, refresh pacing.

Both the native ``window`` backend (one flip per display refresh, a timestamp per flip) and
the ``browser`` backend (one ``requestAnimationFrame`` callback per refresh, a
``performance.now()`` timestamp each) reduce a trial's frame times to the same numbers,
written into the trial's row of ``_beh.tsv``:

* the mean, standard deviation and maximum of the intervals between consecutive refreshes
  during the stimulus (s);
* the number of *dropped frames*: intervals longer than 1.5 nominal refresh periods (a
  refresh that came late because the previous frame was not ready in time, the definition of
  the issue and of PsychoPy's ``recordFrameIntervals``: every such interval counts once);
* a flag, ``"flagged"``, when that number exceeds the protocol's
  ``presentation.max_dropped_frames``, else ``"ok"``; ``"unknown"`` (and no dropped-frame
  count) when fewer than two refreshes were reported, e.g. a page that logged no animation
  frames: nothing was measured, so nothing is claimed to be fine.

Which stimulus frame a refresh shows follows :func:`impep.stimuli.display.frame_schedule`: at
31.25 frames/s each frame is held 4 refreshes at 125 Hz and 2 at 62.5 Hz (thesis sec. 3.2.2;
the CRT of the thesis ran at a whole multiple of the frame rate). On a display whose rate is
not a whole multiple the frames are still held whole refreshes (``refreshes_per_frame``, the
nearest whole number) and the stimulus runs at the achieved rate that the schedule reports;
the trial still lasts ``duration_s``.

When the display driver does not pace flips (a virtual X server, a driver with vsync off), a
:class:`SoftwarePacer` holds each flip to its refresh deadline: it sleeps until shortly before
the deadline and spins for the rest, which keeps the interval jitter well under a millisecond
on an idle machine.

Examples
--------
>>> import numpy as np
>>> flips = np.array([0.0, 0.008, 0.016, 0.032, 0.040])   # one late refresh at 125 Hz
>>> stats = frame_statistics(flips, 0.008)
>>> stats.dropped, round(stats.mean_s, 4), round(stats.max_s, 3)
(1, 0.01, 0.016)
>>> stats.flag(max_dropped_frames=0), stats.flag(max_dropped_frames=1)
('flagged', 'ok')
>>> refresh_frame_indices(8, refreshes_per_frame=4, n_frames=938).tolist()
[0, 0, 0, 0, 1, 1, 1, 1]
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from impep.models.errors import ConfigError, check_range

__all__ = [
    "DROP_FACTOR",
    "FrameStatistics",
    "frame_statistics",
    "refresh_frame_indices",
    "n_refreshes",
    "measured_refresh_period",
    "SoftwarePacer",
]

#: An interval longer than this many nominal refresh periods is a dropped frame.
DROP_FACTOR = 1.5


@dataclass(frozen=True)
class FrameStatistics:
    """Refresh-interval statistics of one trial.

    Attributes
    ----------
    n_intervals : int
        Intervals measured (flips - 1).
    mean_s, sd_s, max_s : float
        Mean, sample standard deviation (ddof=1; 0 for one interval) and maximum interval, s
        (NaN without intervals).
    dropped : int
        Intervals longer than ``DROP_FACTOR`` nominal periods.
    nominal_period_s : float
        The nominal refresh period used, s.
    """

    n_intervals: int
    mean_s: float
    sd_s: float
    max_s: float
    dropped: int
    nominal_period_s: float

    @property
    def measured(self) -> bool:
        """Whether any refresh interval was measured (at least two refreshes)."""
        return self.n_intervals > 0

    def flag(self, max_dropped_frames: int) -> str:
        """``"flagged"`` when more than ``max_dropped_frames`` frames were dropped, ``"ok"``
        when not, ``"unknown"`` when no interval was measured.

        Examples
        --------
        >>> frame_statistics([], 0.016).flag(max_dropped_frames=0)
        'unknown'
        """
        check_range("max_dropped_frames", max_dropped_frames, low=0)
        if not self.measured:
            return "unknown"
        return "flagged" if self.dropped > max_dropped_frames else "ok"

    def meta(self, max_dropped_frames: int) -> dict[str, float | int | str | None]:
        """The trial-row fields (``_beh.tsv`` columns) of these statistics.

        Without a measured interval ``dropped_frames`` and the interval fields are None (n/a)
        and ``frame_timing`` is ``"unknown"``.
        """

        def clean(value: float) -> float | None:
            return None if math.isnan(value) else float(value)

        return {"dropped_frames": self.dropped if self.measured else None,
                "frame_interval_mean": clean(self.mean_s),
                "frame_interval_sd": clean(self.sd_s), "frame_interval_max": clean(self.max_s),
                "frame_timing": self.flag(max_dropped_frames)}


def frame_statistics(flip_times: Sequence[float] | np.ndarray, nominal_period_s: float, *,
                     drop_factor: float = DROP_FACTOR) -> FrameStatistics:
    """Interval statistics and dropped frames of a sequence of flip (refresh) times.

    Parameters
    ----------
    flip_times : sequence of float
        Flip timestamps in presentation order, s (any clock).
    nominal_period_s : float
        The display's nominal refresh period, s, > 0.
    drop_factor : float
        An interval longer than ``drop_factor * nominal_period_s`` is a dropped frame (> 1).

    Raises
    ------
    ConfigError
        For a non-positive period, a factor <= 1 or flip times that go backwards.
    """
    check_range("nominal_period_s", nominal_period_s, low=0.0, low_inclusive=False)
    check_range("drop_factor", drop_factor, low=1.0, low_inclusive=False)
    times = np.asarray(flip_times, dtype=float)
    intervals = np.diff(times)
    if np.any(intervals < 0) or not np.all(np.isfinite(times)):
        raise ConfigError("flip times must be finite and non-decreasing")
    if intervals.size == 0:
        return FrameStatistics(0, math.nan, math.nan, math.nan, 0, float(nominal_period_s))
    sd = float(np.std(intervals, ddof=1)) if intervals.size > 1 else 0.0
    dropped = int(np.count_nonzero(intervals > drop_factor * nominal_period_s))
    return FrameStatistics(int(intervals.size), float(intervals.mean()), sd,
                           float(intervals.max()), dropped, float(nominal_period_s))


def n_refreshes(duration_s: float, refresh_hz: float) -> int:
    """Refreshes in ``duration_s`` at ``refresh_hz`` (rounded; 3750 for 30 s at 125 Hz)."""
    check_range("duration_s", duration_s, low=0.0, low_inclusive=False)
    check_range("refresh_hz", refresh_hz, low=0.0, low_inclusive=False)
    return max(1, round(duration_s * refresh_hz))


def refresh_frame_indices(n: int, *, refreshes_per_frame: int, n_frames: int) -> np.ndarray:
    """The stimulus frame shown at each of ``n`` refreshes: ``min(r // rpf, n_frames - 1)``.

    Raises
    ------
    ConfigError
        For ``refreshes_per_frame`` or ``n_frames`` < 1.
    """
    check_range("refreshes_per_frame", refreshes_per_frame, low=1)
    check_range("n_frames", n_frames, low=1)
    return np.minimum(np.arange(int(n)) // int(refreshes_per_frame), int(n_frames) - 1)


def measured_refresh_period(flip_times: Sequence[float] | np.ndarray) -> float:
    """The median interval of a run of flips, s (robust to a few late ones).

    Raises
    ------
    ConfigError
        With fewer than 3 flips.
    """
    times = np.asarray(flip_times, dtype=float)
    if times.size < 3:
        raise ConfigError(f"need at least 3 flips to measure the refresh, got {times.size}")
    return float(np.median(np.diff(times)))


class SoftwarePacer:
    """Hold flips to a fixed refresh grid when the display does not (no effective vsync).

    Refresh ``n`` is due at ``origin + n * period_s``; :meth:`wait` sleeps until
    ``spin_s`` before the next due refresh and busy-waits the rest. A refresh already missed
    is skipped (the grid never drifts), so a late frame shows up as a long interval, exactly
    as on a vsync'ed display.

    Parameters
    ----------
    period_s : float
        Refresh period, s, > 0.
    clock : callable
        Monotonic clock (``time.monotonic``).
    spin_s : float
        Busy-wait margin before each deadline, s (default 1.5 ms).
    sleep : callable
        ``time.sleep``.

    Examples
    --------
    A simulated clock, so that the example does not depend on how busy the machine is:
    sleeping advances it, and each reading takes 0.1 ms.

    >>> class SimulatedClock:
    ...     now_s = 0.0
    ...     def __call__(self):
    ...         self.now_s += 1e-4
    ...         return self.now_s
    ...     def sleep(self, duration_s):
    ...         self.now_s += duration_s
    >>> clock = SimulatedClock()
    >>> pacer = SoftwarePacer(0.01, clock=clock, sleep=clock.sleep)
    >>> t0 = pacer.wait(); t1 = pacer.wait()
    >>> round(t1 - t0, 3)
    0.01
    """

    def __init__(self, period_s: float, *, clock: Callable[[], float] = time.monotonic,
                 spin_s: float = 0.0015, sleep: Callable[[float], None] = time.sleep):
        check_range("period_s", period_s, low=0.0, low_inclusive=False)
        check_range("spin_s", spin_s, low=0.0)
        self.period_s = float(period_s)
        self._clock = clock
        self._sleep = sleep
        self._spin_s = float(spin_s)
        self._origin: float | None = None
        self._next = 0

    def reset(self) -> None:
        """Start a new grid at the next :meth:`wait`."""
        self._origin = None

    def wait(self) -> float:
        """Block until the next refresh deadline; return it (the clock's time then)."""
        now = self._clock()
        if self._origin is None:
            self._origin, self._next = now, 0
            return now
        self._next += 1
        due = self._origin + self._next * self.period_s
        if due < now - 0.25 * self.period_s:  # missed: go to the next grid point ahead
            self._next = math.ceil((now - self._origin) / self.period_s)
            due = self._origin + self._next * self.period_s
        if due - now > self._spin_s:
            self._sleep(due - now - self._spin_s)
        while self._clock() < due:
            pass
        return self._clock()
