"""Trials and response time lines of the ch. 3 observers: :class:`ObserverTrial`,
:class:`Interval`, the response states and :func:`checked_intervals`."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import numpy as np

from impep.models.errors import ConfigError, DataError, check_range

RESPONSE_STATES = ("A", "B", "both", "none")
DIRECTIONS = ("left", "right", "up", "down")

#: An ILD change faster than this (dB/s) is a jump of the source (the restart of a one-direction
#: sweep, sec. 3.2.2), not motion: the observer gives it no direction evidence. 20 dB/s is about
#: 50 deg/s of panned motion for the thesis set-up, 25 times the 2 deg/s of the stimuli.
MAX_MOTION_RATE_DB_S = 20.0

#: Probability that a trial's time line starts with a percept already reported at onset (a key
#: held from before) rather than with the reaction latency; keeps the likelihood of such
#: recordings finite. Both simulation and likelihood use it.
INITIAL_PERCEPT_PROBABILITY = 0.01

#: Per-bin probability, in the discrete-time likelihood of the auditory-direction task, of an
#: observed report change that the model does not explain (a lapse). A robustness floor of the
#: likelihood only; simulated observers do not lapse.
LAPSE_PROBABILITY = 1e-4

#: Largest overlap of two consecutive response intervals taken as rounding, s
#: (:func:`checked_intervals`). The events files store onsets and durations to 1 us, so the end
#: of one interval recomputed as onset + duration can pass the next onset by up to 1.5 us
#: (1.0 us is common in impep's own datasets); a real overlap -- two states at once, or a
#: duplicated row -- is far longer.
OVERLAP_TOLERANCE_S = 1e-5

_A, _B, _N = 0, 1, 2  # internal state codes; "both" is coded as _N
_CODE = {"A": _A, "B": _B, "none": _N, "both": _N}
_STATE_NAME = ("A", "B", "none")
_REPORTS = ("visual_coherence", "audio_direction")


class Interval(NamedTuple):
    """One interval of a response time line: ``state`` held from ``start_s`` to ``end_s``.

    ``state`` is ``"A"``, ``"B"``, ``"both"`` or ``"none"``; times are seconds from stimulus
    onset.
    """

    start_s: float
    end_s: float
    state: str


@dataclass(frozen=True, eq=False)
class ObserverTrial:
    """What an observer is shown in one trial (the stimulus parameters, not its frames).

    Parameters
    ----------
    duration_s : float
        Length of the response window (the 30 s stimulus of Fig. 3.3), s, > 0.
    report : {"visual_coherence", "audio_direction"}
        What the observer reports: coherence of the visual motion (A = coherent, B = incoherent;
        sec. 3.2.1 and the second context experiment) or the auditory motion direction
        (A = right-to-left, B = left-to-right; first context experiment of sec. 3.2.2).
    orientation_deg : (float, float) or None
        Orientations of the two gratings relative to the global motion axis, deg, each in
        [-90, 90] (``(-45, 45)`` is the symmetric +-45 condition, ``(-23, 45)`` the asymmetric
        -23/+45); ``None`` when no visual stimulus is shown.
    visual_direction : {"left", "right", "up", "down"} or None
        Global (coherent) motion direction of the visual stimulus; ``None`` without one.
    stimulus_kind : {"aperture", "plaid"}
        Discontinuous aperture array (Exps 1-2, context experiments) or contiguous plaid
        (Exp. 3); the right > left prior applies to discontinuous cues only (sec. 3.3).
    audio_times_s, audio_ild_db : array or None
        The interaural level difference implied by the panning, dB (positive: louder on the
        left), sampled at increasing times (s); ``None`` without sound.

    Raises
    ------
    ConfigError
        On an unknown report, direction or kind, an angle out of range, a visual report without
        a visual stimulus, or malformed audio samples.
    """

    duration_s: float = 30.0
    report: Literal["visual_coherence", "audio_direction"] = "visual_coherence"
    orientation_deg: tuple[float, float] | None = None
    visual_direction: Literal["left", "right", "up", "down"] | None = None
    stimulus_kind: Literal["aperture", "plaid"] = "aperture"
    audio_times_s: np.ndarray | None = None
    audio_ild_db: np.ndarray | None = None

    def __post_init__(self) -> None:
        check_range("duration_s", self.duration_s, low=0.0, low_inclusive=False)
        if self.report not in _REPORTS:
            raise ConfigError(f"report must be one of {_REPORTS}, got {self.report!r}")
        if self.stimulus_kind not in ("aperture", "plaid"):
            raise ConfigError(
                f"stimulus_kind must be 'aperture' or 'plaid', got {self.stimulus_kind!r}")
        if (self.orientation_deg is None) != (self.visual_direction is None):
            raise ConfigError("orientation_deg and visual_direction must both be given (a visual "
                              "stimulus) or both be None (no visual stimulus), got "
                              f"{self.orientation_deg!r} and {self.visual_direction!r}")
        if self.orientation_deg is not None:
            if len(self.orientation_deg) != 2:
                raise ConfigError("orientation_deg must be a pair of angles, got "
                                  f"{self.orientation_deg!r}")
            for angle in self.orientation_deg:
                check_range("orientation_deg", angle, low=-90.0, high=90.0)
            object.__setattr__(self, "orientation_deg",
                               (float(self.orientation_deg[0]), float(self.orientation_deg[1])))
        if self.visual_direction is not None and self.visual_direction not in DIRECTIONS:
            raise ConfigError(f"visual_direction must be one of {DIRECTIONS}, got "
                              f"{self.visual_direction!r}")
        if self.report == "visual_coherence" and self.orientation_deg is None:
            raise ConfigError("a visual_coherence report needs a visual stimulus "
                              "(orientation_deg and visual_direction)")
        if (self.audio_times_s is None) != (self.audio_ild_db is None):
            raise ConfigError("audio_times_s and audio_ild_db must both be given or both be None")
        if self.audio_times_s is not None:
            times = np.asarray(self.audio_times_s, dtype=float)
            ild = np.asarray(self.audio_ild_db, dtype=float)
            if times.ndim != 1 or times.shape != ild.shape or times.size < 2:
                raise ConfigError("audio_times_s and audio_ild_db must be 1-D arrays of the same "
                                  f"length >= 2, got shapes {times.shape} and {ild.shape}")
            if not (np.all(np.isfinite(times)) and np.all(np.isfinite(ild))):
                raise ConfigError("audio_times_s and audio_ild_db must be finite")
            if np.any(np.diff(times) <= 0):
                raise ConfigError("audio_times_s must be strictly increasing")
            times.setflags(write=False)
            ild.setflags(write=False)
            object.__setattr__(self, "audio_times_s", times)
            object.__setattr__(self, "audio_ild_db", ild)

    @property
    def has_visual(self) -> bool:
        """Whether a visual stimulus is shown."""
        return self.orientation_deg is not None

    @property
    def has_audio(self) -> bool:
        """Whether a sound is played."""
        return self.audio_times_s is not None


def _rng(rng: int | np.random.Generator | None) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def _merged(intervals: list[Interval]) -> list[Interval]:
    out: list[Interval] = []
    for interval in intervals:
        if interval.end_s <= interval.start_s:
            continue
        if out and out[-1].state == interval.state:
            out[-1] = Interval(out[-1].start_s, interval.end_s, interval.state)
        else:
            out.append(interval)
    return out


def checked_intervals(response: Any) -> list[Interval]:
    """A recorded response time line, sorted by start and checked.

    Parameters
    ----------
    response : sequence of (start_s, end_s, state), or an object with ``.intervals``
        In any order. Times in s from stimulus onset; states :data:`RESPONSE_STATES`.

    Returns
    -------
    list of Interval
        Sorted by start. An overlap with the previous interval of at most
        :data:`OVERLAP_TOLERANCE_S` (rounding of the recorded times) is clipped: the interval
        then starts where the previous one ends.

    Raises
    ------
    DataError
        On an unknown state, a time that is not a finite number, an interval that ends before
        it starts, or two intervals that overlap by more than :data:`OVERLAP_TOLERANCE_S` (a
        time line holds one state at a time; both keys held is the state ``"both"``).

    Examples
    --------
    >>> checked_intervals([(5.0, 30.0, "B"), (0.0, 5.0000005, "A")])[1]
    Interval(start_s=5.0000005, end_s=30.0, state='B')
    >>> checked_intervals([(0, 20, "A"), (0, 20, "A")])
    Traceback (most recent call last):
    ...
    impep.models.errors.DataError: response intervals overlap by 20 s: (0.0, 20.0, 'A') and \
(0.0, 20.0, 'A')
    """
    items = []
    for item in getattr(response, "intervals", response):
        try:
            start, end, state = float(item[0]), float(item[1]), str(item[2])
        except (TypeError, ValueError, IndexError) as exc:
            raise DataError(f"a response interval must be (start_s, end_s, state), got "
                            f"{item!r} ({exc})") from None
        if state not in _CODE:
            raise DataError(f"response state must be one of {RESPONSE_STATES}, got {state!r}")
        if not (math.isfinite(start) and math.isfinite(end)):
            raise DataError("response interval times must be finite numbers, got "
                            f"{(start, end, state)}")
        if end < start:
            raise DataError(f"a response interval ends before it starts: {(start, end, state)}")
        items.append((start, end, state))
    items.sort()
    out: list[Interval] = []
    for start, end, state in items:
        if out and start < out[-1].end_s:
            overlap = out[-1].end_s - start
            if overlap > OVERLAP_TOLERANCE_S:
                raise DataError(f"response intervals overlap by {overlap:.6g} s: "
                                f"{tuple(out[-1])} and {(start, end, state)}")
            start = min(out[-1].end_s, end)
        out.append(Interval(start, end, state))
    return out
