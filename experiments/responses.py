"""Response time lines: the "A answered", "B answered", "no answer" periods of a trial.

In every experiment of sec. 3.2.2 (and the continuous reports of sec. 3.2.1) subjects keep key Q
pressed while answer A holds, key P while answer B holds, and no key while uncertain. A trial's
record is the time line of those periods, "along with the percentages of total A answered time
and B answered time relative to full trial length, per trial", and a summary per experiment of
the total averages (sec. 3.2.2, Fig. 3.3). This module holds that record:

* :class:`ResponseTimeline` -- contiguous intervals covering ``[0, duration_s]`` (seconds from
  stimulus onset) in the states ``"A"``, ``"B"``, ``"both"`` (both keys held at once, recorded
  as such) and ``"none"``; built from intervals or from key-down/key-up events; percentages,
  switches, first-response latency.
* :func:`summarise` -- the per-experiment summary, overall and per condition, including the
  normalised index ``(%A - %B) / (%A + %B)`` of Fig. 3.4.

Examples
--------
>>> from impep.experiments.responses import ResponseTimeline
>>> timeline = ResponseTimeline.from_intervals([(0.5, 10.0, "A"), (12.0, 30.0, "B")], 30.0)
>>> [tuple(i) for i in timeline.intervals]
[(0.0, 0.5, 'none'), (0.5, 10.0, 'A'), (10.0, 12.0, 'none'), (12.0, 30.0, 'B')]
>>> round(timeline.percent_a, 3), round(timeline.percent_b, 3), timeline.switches
(31.667, 60.0, 1)
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from impep.models.errors import ConfigError, check_range
from impep.models.observers import OVERLAP_TOLERANCE_S, RESPONSE_STATES, Interval

__all__ = [
    "Interval",
    "ResponseTimeline",
    "ExperimentSummary",
    "summarise",
    "RESPONSE_STATES",
]

_EPS = 1e-9


@dataclass(frozen=True)
class ResponseTimeline:
    """A trial's response time line.

    Use :meth:`from_intervals` or :meth:`from_key_events` to build one; the constructor checks
    that ``intervals`` are already normalised: contiguous from 0 to ``duration_s``, each longer
    than zero, neighbours in different states.

    Parameters
    ----------
    duration_s : float
        Length of the response window (the stimulus), s, > 0.
    intervals : tuple of Interval
        ``(start_s, end_s, state)`` with state in ``"A"``, ``"B"``, ``"both"``, ``"none"``.
    meta : mapping, optional
        What the backend measured about the trial (for example ``dropped_frames``,
        ``audio_start_offset_s``); written into the trial's row when the schema has a column.

    Raises
    ------
    ConfigError
        When the intervals are not normalised or a state is unknown.
    """

    duration_s: float
    intervals: tuple[Interval, ...]
    meta: Mapping[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        check_range("duration_s", self.duration_s, low=0.0, low_inclusive=False)
        intervals = tuple(Interval(float(s), float(e), str(state))
                          for s, e, state in self.intervals)
        if not intervals:
            raise ConfigError("a response time line needs at least one interval")
        expected = 0.0
        for number, (start, end, state) in enumerate(intervals):
            if state not in RESPONSE_STATES:
                raise ConfigError(f"interval {number}: state must be one of {RESPONSE_STATES}, "
                                  f"got {state!r}")
            if abs(start - expected) > 1e-6:
                raise ConfigError(f"interval {number} starts at {start:g} s, expected {expected:g}"
                                  " s (intervals must be contiguous; use from_intervals)")
            if end <= start:
                raise ConfigError(f"interval {number} has end {end:g} s <= start {start:g} s")
            if number and intervals[number - 1].state == state:
                raise ConfigError(f"intervals {number - 1} and {number} are both {state!r} "
                                  "(merge them; use from_intervals)")
            expected = end
        if abs(expected - self.duration_s) > 1e-6:
            raise ConfigError(f"the last interval ends at {expected:g} s, expected duration_s="
                              f"{self.duration_s:g} s")
        object.__setattr__(self, "intervals", intervals)
        object.__setattr__(self, "meta", MappingProxyType(dict(self.meta)))

    # -- construction ------------------------------------------------------------------------

    @classmethod
    def from_intervals(cls, intervals: Iterable[Sequence], duration_s: float, *,
                       meta: Mapping[str, Any] | None = None) -> ResponseTimeline:
        """Normalise intervals into a time line.

        Intervals are clipped to ``[0, duration_s]``, gaps are filled with ``"none"``,
        zero-length ones dropped and neighbours in the same state merged.

        Parameters
        ----------
        intervals : iterable of (start_s, end_s, state)
            In any order; they must not overlap (an overlap up to
            :data:`impep.models.observers.OVERLAP_TOLERANCE_S`, the rounding of recorded times, is
            snapped to the previous end, as the analysis does).
        duration_s : float
            Response window, s.
        meta : mapping, optional
            Stored as :attr:`meta`.

        Raises
        ------
        ConfigError
            On overlapping intervals, an end before a start, a non-finite time or an unknown
            state.
        """
        check_range("duration_s", duration_s, low=0.0, low_inclusive=False)
        items = []
        for number, item in enumerate(intervals):
            start, end, state = float(item[0]), float(item[1]), str(item[2])
            if not (math.isfinite(start) and math.isfinite(end)):
                raise ConfigError(f"interval {number}: times must be finite, got {item!r}")
            if end < start:
                raise ConfigError(f"interval {number}: end {end:g} s is before start {start:g} s")
            if state not in RESPONSE_STATES:
                raise ConfigError(f"interval {number}: state must be one of {RESPONSE_STATES}, "
                                  f"got {state!r}")
            items.append((start, end, state))
        items.sort()
        out: list[list] = []
        cursor = 0.0
        for start, end, state in items:
            start, end = max(start, 0.0), min(end, duration_s)
            if end - start <= _EPS:
                continue
            if start < cursor - OVERLAP_TOLERANCE_S:  # recorded times round to 1 us
                raise ConfigError(f"intervals overlap: {state!r} from {start:g} s starts before "
                                  f"the previous interval ends at {cursor:g} s")
            if start > cursor + _EPS:
                _append(out, cursor, start, "none")
            else:
                start = cursor  # snap sub-nanosecond gaps and overlaps
            _append(out, start, end, state)
            cursor = end
        if cursor < duration_s - _EPS or not out:
            _append(out, cursor, duration_s, "none")
        out[-1][1] = duration_s
        return cls(duration_s, tuple(Interval(*i) for i in out), meta or {})

    @classmethod
    def from_key_events(cls, events: Iterable[Any], duration_s: float, *, key_a: str = "q",
                        key_b: str = "p", onset_s: float = 0.0,
                        meta: Mapping[str, Any] | None = None) -> ResponseTimeline:
        """Build a time line from key-down/key-up events (the held-key report of sec. 3.2.2).

        Parameters
        ----------
        events : iterable
            Objects with ``t`` (s, any clock), ``key`` and ``down`` attributes (such as
            :class:`impep.hardware.interfaces.KeyEvent`) or ``(t, key, down)`` tuples, in time
            order.
        duration_s : float
            Response window, s.
        key_a, key_b : str
            Keys of answers A and B (case-insensitive).
        onset_s : float
            Stimulus onset on the events' clock; times become ``t - onset_s``. Keys pressed
            before onset and still held count from 0.
        meta : mapping, optional
            Stored as :attr:`meta`, with the counts ``key_repeats`` (key-down while already
            down, from auto-repeat; ignored) and ``unmatched_releases`` (key-up without a
            key-down; ignored) added.

        Returns
        -------
        ResponseTimeline
            ``"both"`` where both keys are held; keys still held at the end run to
            ``duration_s``; other keys are ignored.
        """
        key_a, key_b = key_a.lower(), key_b.lower()
        if key_a == key_b:
            raise ConfigError(f"key_a and key_b must differ, both are {key_a!r}")
        held = {key_a: False, key_b: False}
        repeats = unmatched = 0
        changes: list[tuple[float, str]] = [(0.0, "none")]
        last_t = -math.inf
        for event in events:
            t, key, down = (event.t, event.key, event.down) if hasattr(event, "t") else event
            t = float(t) - onset_s
            if t < last_t - 1e-9:
                raise ConfigError(f"key events must be in time order: {t:g} s after {last_t:g} s")
            last_t = t
            key = str(key).lower()
            if key not in held:
                continue
            if bool(down) == held[key]:
                repeats += bool(down)
                unmatched += not bool(down)
                continue
            held[key] = bool(down)
            state = ("both" if held[key_a] and held[key_b] else "A" if held[key_a]
                     else "B" if held[key_b] else "none")
            changes.append((min(max(t, 0.0), duration_s), state))
        intervals = []
        for (start, state), (end, _) in zip(changes, changes[1:] + [(duration_s, "")],
                                            strict=True):
            intervals.append((start, end, state))
        info = dict(meta or {})
        info.update(key_repeats=repeats, unmatched_releases=unmatched)
        return cls.from_intervals(intervals, duration_s, meta=info)

    # -- measures ----------------------------------------------------------------------------

    def time_in(self, state: str) -> float:
        """Total time in ``state``, s."""
        if state not in RESPONSE_STATES:
            raise ConfigError(f"state must be one of {RESPONSE_STATES}, got {state!r}")
        return math.fsum(i.end_s - i.start_s for i in self.intervals if i.state == state)

    def percent(self, state: str) -> float:
        """Time in ``state`` relative to the full trial length, % (sec. 3.2.2)."""
        return 100.0 * self.time_in(state) / self.duration_s

    @property
    def percent_a(self) -> float:
        """"A answered" time, % of the trial."""
        return self.percent("A")

    @property
    def percent_b(self) -> float:
        """"B answered" time, % of the trial."""
        return self.percent("B")

    @property
    def percent_both(self) -> float:
        """Both keys held, % of the trial."""
        return self.percent("both")

    @property
    def percent_none(self) -> float:
        """No answer, % of the trial."""
        return self.percent("none")

    @property
    def switches(self) -> int:
        """Number of changes between answer A and answer B (perceptual reversals).

        No-answer and both-keys periods in between are skipped: A, none, B is one switch; A,
        none, A is none.
        """
        answers = [i.state for i in self.intervals if i.state in ("A", "B")]
        return sum(a != b for a, b in zip(answers, answers[1:], strict=False))

    @property
    def first_response_s(self) -> float:
        """Latency of the first A or B answer, s from onset (NaN when there is none)."""
        return next((i.start_s for i in self.intervals if i.state in ("A", "B")), math.nan)

    def state_at(self, t: float) -> str:
        """The state at time ``t`` (s); the end point belongs to the last interval."""
        check_range("t", t, low=0.0, high=self.duration_s)
        for interval in self.intervals:
            if t < interval.end_s:
                return interval.state
        return self.intervals[-1].state

    def summary(self) -> dict[str, float | int]:
        """Per-trial measures: percentages, switches, first response latency."""
        return {
            "percent_a": self.percent_a, "percent_b": self.percent_b,
            "percent_both": self.percent_both, "percent_none": self.percent_none,
            "switches": self.switches, "first_response_s": self.first_response_s,
        }

    def shifted(self, offset_s: float) -> list[Interval]:
        """The intervals with ``offset_s`` added to their times (for run-relative onsets)."""
        return [Interval(i.start_s + offset_s, i.end_s + offset_s, i.state)
                for i in self.intervals]


def _append(out: list[list], start: float, end: float, state: str) -> None:
    if out and out[-1][2] == state:
        out[-1][1] = end
    else:
        out.append([start, end, state])


@dataclass(frozen=True)
class ExperimentSummary:
    """Averages over an experiment's trials (the summary file of sec. 3.2.2).

    Attributes
    ----------
    n_trials : int
        Trials summarised.
    overall : dict
        Mean ``percent_a``, ``percent_b``, ``percent_both``, ``percent_none``, ``switches`` and
        the normalised index ``a_minus_b_normalised`` = (%A - %B) / (%A + %B) of the means
        (NaN when both are 0).
    by_condition : list of dict
        The same per combination of the condition columns, with ``n_trials``.
    factors : tuple of str
        The condition columns used.
    """

    n_trials: int
    overall: dict[str, float]
    by_condition: list[dict[str, Any]]
    factors: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form (NaN becomes None)."""
        def clean(value):
            return None if isinstance(value, float) and math.isnan(value) else value

        return {
            "n_trials": self.n_trials,
            "factors": list(self.factors),
            "overall": {k: clean(v) for k, v in self.overall.items()},
            "by_condition": [{k: clean(v) for k, v in row.items()} for row in self.by_condition],
        }


_MEASURES = ("percent_a", "percent_b", "percent_both", "percent_none", "switches")


def _means(rows: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    out = {m: math.fsum(float(r[m]) for r in rows) / len(rows) if rows else math.nan
           for m in _MEASURES}
    total = out["percent_a"] + out["percent_b"]
    out["a_minus_b_normalised"] = ((out["percent_a"] - out["percent_b"]) / total
                                   if total > 0 else math.nan)
    return out


def summarise(rows: Iterable[Mapping[str, Any]], factors: Sequence[str] = (), *,
              levels: Mapping[str, Sequence[str]] | None = None) -> ExperimentSummary:
    """Summarise trials: overall means and means per condition.

    Parameters
    ----------
    rows : iterable of mapping
        One per trial, with ``percent_a``, ``percent_b``, ``percent_both``, ``percent_none``,
        ``switches`` and the condition columns named in ``factors`` (for example the rows of a
        ``_beh.tsv`` or ``ResponseTimeline.summary()`` merged with the trial's conditions).
    factors : sequence of str
        Condition columns to group by, in order.
    levels : mapping, optional
        Per factor, the order of its levels (the protocol's); conditions are listed in that
        order (unlisted levels last, in order of appearance), else in order of appearance.

    Returns
    -------
    ExperimentSummary

    Examples
    --------
    >>> rows = [dict(visual_direction=d, percent_a=a, percent_b=b, percent_both=0,
    ...              percent_none=100 - a - b, switches=1)
    ...         for d, a, b in [("left", 60, 30), ("left", 50, 40), ("right", 30, 60)]]
    >>> s = summarise(rows, ["visual_direction"])
    >>> s.n_trials, [r["percent_a"] for r in s.by_condition]
    (3, [55.0, 30.0])
    >>> round(s.by_condition[0]["a_minus_b_normalised"], 4)
    0.2222
    """
    rows = list(rows)
    for number, row in enumerate(rows):
        missing = [m for m in (*_MEASURES, *factors) if m not in row]
        if missing:
            raise ConfigError(f"trial row {number} lacks {missing}")
    groups: dict[tuple, list] = {}
    for row in rows:
        groups.setdefault(tuple(row[f] for f in factors), []).append(row)
    order = levels or {}

    def rank(key: tuple) -> tuple:
        return tuple(list(order[f]).index(v) if f in order and v in order[f] else len(order.get(f,
                     ())) for f, v in zip(factors, key, strict=True))

    by_condition = []
    for key, members in sorted(groups.items(), key=lambda item: rank(item[0])):
        entry: dict[str, Any] = dict(zip(factors, key, strict=True))
        entry["n_trials"] = len(members)
        entry.update(_means(members))
        by_condition.append(entry)
    return ExperimentSummary(len(rows), _means(rows), by_condition, tuple(factors))
