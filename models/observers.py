"""Simulated observers for the psychophysics tasks of thesis ch. 3 (the ideal observer of Fig. 2.2).

An observer stands in for a person inside the same experimental procedure (sec. 2.1, Fig. 2.2):
it receives the parameters of a trial's stimulus and answers with a *response time line*, the
list of "A answered", "B answered" and "no answer" intervals of sec. 3.2.2, exactly like the
key-held Q/P reports of a subject. Two observers cover the six experiments of ch. 3:

:class:`BistableCoherenceObserver`
    Reports the coherence of the Alais et al. (1998) aperture stimulus or of a plaid (sec. 3.2.1,
    Exps 1-3; the pre-run and the second context experiment of sec. 3.2.2). Its percept
    alternates between coherent (A, key Q) and incoherent (B, key P) with gamma-distributed
    dwell times (the standard renewal model of bistable perception); the share of coherent time
    falls with the angular separation of the two gratings (Fig. 3.1b) and with the asymmetry of
    the pair about the global motion axis (the -68/-45 exception of sec. 3.2.1), and rises with a
    direction prior: horizontal > vertical, and right > left for discontinuous (aperture) cues
    only (sec. 3.3). Near perfect ambiguity it more often pauses with no answer.

:class:`AudioVisualDirectionObserver`
    Judges the direction of amplitude-panned auditory motion (first context experiment of sec.
    3.2.2; A = right-to-left, key Q; B = left-to-right, key P) from the rate of change of the
    interaural level difference the panning implies (eq. 3.1, sec. 2.2.2), with a visual-context
    prior of adjustable weight that acts while its (hidden, bistable) visual percept is coherent
    -- visual dominance, Fig. 3.4 -- and reports visual coherence in the second context
    experiment with an auditory influence that is zero by default (Fig. 3.6).

Both take parameters as frozen dataclasses, draw from an explicit ``numpy.random.Generator``,
give a log-likelihood ``loglik(params, trials, responses)`` of recorded time lines for fitting
(emcee in :mod:`analysis`), and define a population distribution from which
``impep run --participants N`` draws each simulated subject's parameters.

Conventions
-----------
* Times are seconds from stimulus onset; a trial's response window is ``[0, duration_s]``.
* Response states are ``"A"``, ``"B"``, ``"both"`` (both keys held) and ``"none"``. The
  observers never answer ``"both"``; their likelihoods treat a recorded ``"both"`` as no answer.
* Directions are the global motion directions of the display: ``"left"``, ``"right"``,
  ``"up"``, ``"down"``. Leftward is positive (the X axis of the egocentric frame points left).
* The interaural level difference is ``ild_db = 20 log10(g_l / g_r)`` (positive: louder on the
  left), sampled at ``audio_times_s``; its rate of change is the motion evidence.

References
----------
Ferreira (2010), sec. 2.1 (Figs 2.1-2.2), sec. 2.2.2, sec. 3.2.1 (Figs 3.1-3.2), sec. 3.2.2
(eq. 3.1, Figs 3.3-3.6), sec. 3.3. Alais, van der Smagt, van den Berg & van de Grind (1998),
Local and global factors affecting the coherent motion of gratings presented in multiple
apertures, Vision Research 38. Levelt (1967) and Brascamp et al. (2005) for gamma-distributed
dominance durations of bistable percepts.

Examples
--------
>>> import numpy as np
>>> from impep.models.observers import BistableCoherenceObserver, ObserverTrial
>>> trial = ObserverTrial(orientation_deg=(-45.0, 45.0), visual_direction="right")
>>> observer = BistableCoherenceObserver()
>>> timeline = observer.simulate(trial, np.random.default_rng(1))
>>> timeline[0].start_s, round(timeline[-1].end_s, 6)
(0.0, 30.0)
>>> {interval.state for interval in timeline} <= {"A", "B", "none"}
True
>>> bool(np.isfinite(observer.loglik(observer.params, [trial], [timeline])))
True
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from functools import lru_cache
from typing import Any, ClassVar, Literal, NamedTuple

import numpy as np

from impep.models.errors import ConfigError, DataError, check_range

__all__ = [
    "Interval",
    "ObserverTrial",
    "BistableCoherenceParams",
    "AudioVisualDirectionParams",
    "BistableCoherenceObserver",
    "AudioVisualDirectionObserver",
    "PopulationDistribution",
    "ObserverKind",
    "OBSERVER_KINDS",
    "observer_kind",
    "orientation_features",
    "coherence_log_odds",
    "ild_rate",
    "audio_visual_congruence",
    "checked_intervals",
    "RESPONSE_STATES",
    "OVERLAP_TOLERANCE_S",
    "DIRECTIONS",
    "MAX_MOTION_RATE_DB_S",
    "INITIAL_PERCEPT_PROBABILITY",
    "LAPSE_PROBABILITY",
]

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


# --------------------------------------------------------------------------------------------
# Parameters


_TRANSFORM_NAMES = ("identity", "log", "logit")


class _Parameters:
    """Flat-vector helpers shared by the parameter dataclasses (for emcee and populations).

    Each subclass lists ``_TRANSFORMS`` (field -> "identity" | "log" | "logit", the map to the
    unconstrained real line) and ``_NESTED`` (field -> parameter class, flattened with a
    ``"field."`` prefix).
    """

    _TRANSFORMS: ClassVar[dict[str, str]] = {}
    _NESTED: ClassVar[dict[str, type]] = {}

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """Flat parameter names, nested ones prefixed (``"visual.mean_dwell_s"``)."""
        out: list[str] = []
        for f in fields(cls):  # type: ignore[arg-type]
            if f.name in cls._NESTED:
                out += [f"{f.name}.{n}" for n in cls._NESTED[f.name].names()]
            else:
                out.append(f.name)
        return tuple(out)

    @classmethod
    def transforms(cls) -> dict[str, str]:
        """Flat name -> transform to the unconstrained scale."""
        out: dict[str, str] = {}
        for f in fields(cls):  # type: ignore[arg-type]
            if f.name in cls._NESTED:
                out.update({f"{f.name}.{n}": t
                            for n, t in cls._NESTED[f.name].transforms().items()})
            else:
                out[f.name] = cls._TRANSFORMS[f.name]
        return out

    def flat(self) -> dict[str, float]:
        """Flat name -> value."""
        out: dict[str, float] = {}
        for f in fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if f.name in self._NESTED:
                out.update({f"{f.name}.{n}": v for n, v in value.flat().items()})
            else:
                out[f.name] = float(value)
        return out

    @classmethod
    def from_flat(cls, values: Mapping[str, float]):
        """Build from a flat name -> value mapping (missing names keep their defaults).

        Raises
        ------
        ConfigError
            On an unknown name or an invalid value.
        """
        unknown = set(values) - set(cls.names())
        if unknown:
            raise ConfigError(f"unknown {cls.__name__} parameter(s) {sorted(unknown)}; "
                              f"known: {list(cls.names())}")
        kwargs: dict[str, Any] = {}
        for f in fields(cls):  # type: ignore[arg-type]
            if f.name in cls._NESTED:
                prefix = f"{f.name}."
                sub = {k[len(prefix):]: v for k, v in values.items() if k.startswith(prefix)}
                kwargs[f.name] = cls._NESTED[f.name].from_flat(sub)
            elif f.name in values:
                kwargs[f.name] = float(values[f.name])
        return cls(**kwargs)

    def to_unconstrained(self) -> np.ndarray:
        """The parameters on the unconstrained real line (order of :meth:`names`)."""
        transforms = self.transforms()
        return np.array([_forward(transforms[n], v) for n, v in self.flat().items()])

    @classmethod
    def from_unconstrained(cls, vector: Sequence[float] | np.ndarray):
        """Inverse of :meth:`to_unconstrained`.

        Raises
        ------
        ConfigError
            When the vector has the wrong length or maps to invalid parameters.
        """
        vector = np.asarray(vector, dtype=float)
        names = cls.names()
        if vector.shape != (len(names),):
            raise ConfigError(f"{cls.__name__} vector must have {len(names)} entries "
                              f"({', '.join(names)}), got shape {vector.shape}")
        transforms = cls.transforms()
        return cls.from_flat({n: _inverse(transforms[n], x) for n, x in zip(names, vector,
                                                                             strict=True)})

    def replace(self, **changes: Any):
        """A copy with some fields changed (validated)."""
        return replace(self, **changes)  # type: ignore[type-var]

    def as_dict(self) -> dict[str, Any]:
        """Nested plain dict (JSON-serialisable)."""
        return asdict(self)  # type: ignore[call-overload]


def _expit(x):
    """The logistic function ``1 / (1 + exp(-x))``, overflow-free (NumPy only)."""
    x = np.asarray(x, dtype=float)
    e = np.exp(-np.abs(x))
    out = np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e))
    return out if out.ndim else float(out)


def _log_expit(x):
    """``log(expit(x))``, accurate for large ``|x|``."""
    return -np.logaddexp(0.0, -np.asarray(x, dtype=float))


def _forward(transform: str, value: float) -> float:
    if transform == "log":
        return math.log(value)
    if transform == "logit":
        return math.log(value / (1.0 - value))
    return float(value)


def _inverse(transform: str, x: float) -> float:
    if transform == "log":
        return float(math.exp(min(x, 700.0)))
    if transform == "logit":
        return float(_expit(x))
    return float(x)


def _check_fields(params: _Parameters) -> None:
    for name, transform in params._TRANSFORMS.items():
        value = getattr(params, name)
        if transform == "log":
            check_range(name, value, low=0.0, low_inclusive=False)
        elif transform == "logit":
            check_range(name, value, low=0.0, high=1.0, low_inclusive=False,
                        high_inclusive=False)
        else:
            check_range(name, value)


@dataclass(frozen=True)
class BistableCoherenceParams(_Parameters):
    """Parameters of :class:`BistableCoherenceObserver` (defaults: a typical subject).

    The coherence log-odds of a trial (:func:`coherence_log_odds`) is

    ``eta = coherence_bias - separation_slope * sep / 90 - asymmetry_slope * asym / 90
    + horizontal_bias * [left or right] + rightward_bias * [right, aperture stimulus]
    + audio_weight * congruence``

    with ``sep`` and ``asym`` from :func:`orientation_features` (deg). Coherent and incoherent
    dwell times are gamma distributed with shape ``dwell_shape`` and means
    ``mean_dwell_s * exp(+-eta / 2)``, so that the coherent share of the answered time is
    ``sigmoid(eta)``. After each percept the observer pauses with no answer with probability
    ``uncertain_max * 4 p (1 - p)``, ``p = sigmoid(eta)`` (most often at perfect ambiguity), for
    a gamma time of mean ``none_dwell_s`` and shape ``none_shape`` -- the same distribution as
    the reaction latency that opens every trial.

    The defaults make +-45 and -23/+45 about 50 % coherent for leftward motion, the most
    ambiguous conditions of the thesis (sec. 3.2.1), coherence fall with separation
    (0 deg: 92 %, +-90 deg: 8 % for leftward motion; Fig. 3.1b), -68/-45 less coherent than its
    small separation alone predicts, and right > left > up = down (sec. 3.3).

    Parameters
    ----------
    coherence_bias : float
        Log-odds of coherence for a single orientation (zero separation) moving vertically.
    separation_slope : float
        Decrease of the log-odds per 90 deg of angular separation between the gratings, > 0.
    asymmetry_slope : float
        Decrease of the log-odds per 90 deg of the pair's bisector offset from the global axis,
        > 0.
    horizontal_bias : float
        Log-odds added for horizontal (left/right) global motion (horizontal > vertical prior).
    rightward_bias : float
        Further log-odds for rightward motion of discontinuous (aperture) stimuli (right > left).
    mean_dwell_s : float
        Geometric mean of the coherent and incoherent mean dwell times, s, > 0.
    dwell_shape : float
        Gamma shape of the dwell times, > 0 (about 3-5 in bistable perception).
    uncertain_max : float
        Probability of a no-answer pause after a percept at perfect ambiguity, in (0, 1).
    none_dwell_s : float
        Mean of the no-answer pauses and of the initial reaction latency, s, > 0.
    none_shape : float
        Gamma shape of those pauses, > 0.
    audio_weight : float
        Log-odds added per unit of audio-visual direction congruence (auditory context on visual
        coherence; 0 by default, Fig. 3.6).

    Raises
    ------
    ConfigError
        When a value is outside its range.

    Examples
    --------
    Coherent share ``sigmoid(eta)`` of leftward motion at zero and at the largest separation
    (``eta = 2 + 0.5 = 2.5`` and ``eta = 2 - 2.5 * 180 / 90 + 0.5 = -2.5``):

    >>> p = BistableCoherenceParams()
    >>> def percent_coherent(orientation):
    ...     trial = ObserverTrial(orientation_deg=orientation, visual_direction="left")
    ...     return round(100 / (1 + math.exp(-coherence_log_odds(p, trial))), 1)
    >>> percent_coherent((0, 0)), percent_coherent((-90, 90))
    (92.4, 7.6)
    """

    coherence_bias: float = 2.0
    separation_slope: float = 2.5
    asymmetry_slope: float = 5.0
    horizontal_bias: float = 0.5
    rightward_bias: float = 0.4
    mean_dwell_s: float = 4.0
    dwell_shape: float = 4.0
    uncertain_max: float = 0.3
    none_dwell_s: float = 1.0
    none_shape: float = 2.0
    audio_weight: float = 0.0

    _TRANSFORMS: ClassVar[dict[str, str]] = {
        "coherence_bias": "identity", "separation_slope": "log", "asymmetry_slope": "log",
        "horizontal_bias": "identity", "rightward_bias": "identity", "mean_dwell_s": "log",
        "dwell_shape": "log", "uncertain_max": "logit", "none_dwell_s": "log",
        "none_shape": "log", "audio_weight": "identity",
    }

    def __post_init__(self) -> None:
        _check_fields(self)


@dataclass(frozen=True)
class AudioVisualDirectionParams(_Parameters):
    """Parameters of :class:`AudioVisualDirectionObserver` (defaults: a typical subject).

    At each decision the log-odds of reporting leftward (A, right-to-left) motion is

    ``lambda = ild_rate_sensitivity_s_per_db * r(t - reaction_s)
    + visual_weight * s_v * [visual percept coherent] + leftward_bias``

    with ``r`` the ILD rate (dB/s, :func:`ild_rate`) and ``s_v`` = +1 for leftward, -1 for
    rightward global visual motion (0 for vertical or no visual stimulus). It answers no answer
    with probability ``uncertain_max * 4 q (1 - q)``, ``q = sigmoid(lambda)``, else A with
    probability ``q``. Decisions are taken ``reaction_s`` after the sound starts, after each
    change of the perceived auditory direction, at each switch of the visual percept, and
    spontaneously at ``redecision_rate_hz``.

    Parameters
    ----------
    visual : BistableCoherenceParams
        The (hidden) bistable visual percept; also used for visual-coherence reports.
    ild_rate_sensitivity_s_per_db : float
        Log-odds per dB/s of ILD change, s/dB, > 0. The thesis set-up gives about 0.8 dB/s at
        2 deg/s, so the default 4 makes the sound's direction clear (about 95 % correct without
        a visual context; sec. 3.2.2: "subjects could in fact easily determine its direction").
    visual_weight : float
        Weight of the coherent visual motion direction (visual dominance, Fig. 3.4), log-odds.
    leftward_bias : float
        Response bias toward "right-to-left", log-odds.
    reaction_s : float
        Reaction lag of the auditory judgement, s, > 0.
    uncertain_max : float
        Probability of no answer at a perfectly ambiguous decision, in (0, 1).
    redecision_rate_hz : float
        Rate of spontaneous re-decisions, 1/s, > 0.

    Raises
    ------
    ConfigError
        When a value is outside its range.
    """

    visual: BistableCoherenceParams = field(default_factory=BistableCoherenceParams)
    ild_rate_sensitivity_s_per_db: float = 4.0
    visual_weight: float = 2.0
    leftward_bias: float = 0.0
    reaction_s: float = 0.5
    uncertain_max: float = 0.2
    redecision_rate_hz: float = 0.1

    _TRANSFORMS: ClassVar[dict[str, str]] = {
        "ild_rate_sensitivity_s_per_db": "log", "visual_weight": "identity",
        "leftward_bias": "identity", "reaction_s": "log", "uncertain_max": "logit",
        "redecision_rate_hz": "log",
    }
    _NESTED: ClassVar[dict[str, type]] = {"visual": BistableCoherenceParams}

    def __post_init__(self) -> None:
        if not isinstance(self.visual, BistableCoherenceParams):
            raise ConfigError("visual must be a BistableCoherenceParams, got "
                              f"{type(self.visual).__name__}")
        _check_fields(self)


# --------------------------------------------------------------------------------------------
# Stimulus features


def orientation_features(orientation_deg: tuple[float, float]) -> tuple[float, float]:
    """Angular separation and asymmetry of a grating pair, deg.

    Parameters
    ----------
    orientation_deg : (float, float)
        Orientations of the two gratings relative to the global motion axis, deg.

    Returns
    -------
    separation_deg : float
        ``|a - b|``, in [0, 180]: the "angular separation between the gratings" of sec. 3.2.1.
    asymmetry_deg : float
        ``|a + b| / 2``: offset of the pair's bisector from the global axis (0 for the
        symmetric conditions; 56.5 for -68/-45, whose coherence is lower than its 23 deg
        separation predicts -- the exception the thesis notes).

    Examples
    --------
    >>> orientation_features((-45, 45))
    (90.0, 0.0)
    >>> orientation_features((-68, -45))
    (23.0, 56.5)
    """
    a, b = float(orientation_deg[0]), float(orientation_deg[1])
    return abs(a - b), abs(a + b) / 2.0


def _direction_sign(direction: str | None) -> float:
    return {"left": 1.0, "right": -1.0}.get(direction or "", 0.0)


def ild_rate(trial: ObserverTrial, times_s: np.ndarray | float) -> np.ndarray:
    """Rate of change of the trial's ILD at the given times, dB/s (positive: moving left).

    The ILD samples are joined by straight lines; the rate is that of the segment containing
    each time, 0 outside the sampled span and without sound. A segment faster than
    :data:`MAX_MOTION_RATE_DB_S` is a jump of the source (the restart of a one-direction sweep,
    sec. 3.2.2), not motion: it carries on the rate of the segment before it, so a restarting
    sweep is perceived as one continuous motion.

    Parameters
    ----------
    trial : ObserverTrial
        The trial (its ``audio_times_s`` and ``audio_ild_db``).
    times_s : array_like
        Query times, s.

    Returns
    -------
    numpy.ndarray
        Rates, same shape as ``times_s``.

    Examples
    --------
    >>> import numpy as np
    >>> t = np.array([0.0, 1.0, 2.0, 2.05, 3.0])
    >>> trial = ObserverTrial(orientation_deg=(0, 0), visual_direction="left",
    ...                       audio_times_s=t, audio_ild_db=np.array([0.0, 1, 2, 0, 1]))
    >>> ild_rate(trial, [0.5, 2.02, 2.5, 5.0]).round(3).tolist()
    [1.0, 1.0, 1.053, 0.0]
    """
    times = np.asarray(times_s, dtype=float)
    if not trial.has_audio:
        return np.zeros_like(times)
    rates = _segment_rates(trial)
    t = trial.audio_times_s
    segment = np.searchsorted(t, times, side="right") - 1
    inside = (segment >= 0) & (segment < rates.size)
    return np.where(inside, rates[np.clip(segment, 0, rates.size - 1)], 0.0)


def _segment_rates(trial: ObserverTrial) -> np.ndarray:
    """Per-sample-segment ILD rates with jump segments carrying the previous rate (computed
    once per trial: the trial and its arrays are immutable)."""
    cached = trial.__dict__.get("_segment_rates")
    if cached is not None:
        return cached
    t, ild = trial.audio_times_s, trial.audio_ild_db
    rates = np.diff(ild) / np.diff(t)
    jump = np.abs(rates) > MAX_MOTION_RATE_DB_S
    if jump.any():
        index = np.where(jump, 0, np.arange(rates.size))
        np.maximum.accumulate(index, out=index)
        rates = np.where(jump & (index == 0) & jump[0], 0.0, rates[index])
    rates.setflags(write=False)
    object.__setattr__(trial, "_segment_rates", rates)
    return rates


def audio_visual_congruence(trial: ObserverTrial) -> float:
    """Mean agreement, in [-1, 1], of the auditory and the global visual motion direction.

    Time average over the sampled sound of ``sign(ILD rate) * s_v`` (``s_v`` = +1 leftward,
    -1 rightward visual motion, 0 vertical); 0 without sound or visual stimulus. One-direction
    sweeps give +-1, the alternating 5 s sweeps of sec. 3.2.2 about 0.
    """
    if not (trial.has_audio and trial.has_visual):
        return 0.0
    t = trial.audio_times_s
    mid = 0.5 * (t[1:] + t[:-1])
    weights = np.diff(t)
    signs = np.sign(ild_rate(trial, mid))
    return float(np.sum(signs * weights) / trial.duration_s
                 * _direction_sign(trial.visual_direction))


def coherence_log_odds(params: BistableCoherenceParams, trial: ObserverTrial) -> float:
    """The coherence log-odds ``eta`` of a trial (formula in :class:`BistableCoherenceParams`).

    Examples
    --------
    >>> p = BistableCoherenceParams()
    >>> round(coherence_log_odds(p, ObserverTrial(orientation_deg=(-45, 45),
    ...                                           visual_direction="left")), 6)
    0.0
    >>> coherence_log_odds(p, ObserverTrial(orientation_deg=(-45, 45), visual_direction="up"))
    -0.5
    """
    if not trial.has_visual:
        raise ConfigError("coherence_log_odds needs a trial with a visual stimulus")
    return float(_eta(params, *_trial_features(trial)))


def _trial_features(trial: ObserverTrial) -> tuple[float, float, float, float, float]:
    separation, asymmetry = orientation_features(trial.orientation_deg)
    horizontal = float(trial.visual_direction in ("left", "right"))
    rightward = float(trial.visual_direction == "right" and trial.stimulus_kind == "aperture")
    return separation, asymmetry, horizontal, rightward, audio_visual_congruence(trial)


def _eta(p: BistableCoherenceParams, separation, asymmetry, horizontal, rightward, congruence):
    return (p.coherence_bias - p.separation_slope * np.asarray(separation) / 90.0
            - p.asymmetry_slope * np.asarray(asymmetry) / 90.0
            + p.horizontal_bias * np.asarray(horizontal)
            + p.rightward_bias * np.asarray(rightward) + p.audio_weight * np.asarray(congruence))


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


# --------------------------------------------------------------------------------------------
# Bistable coherence observer


def _simulate_bistable(p: BistableCoherenceParams, eta: float, duration: float,
                       rng: np.random.Generator) -> list[Interval]:
    prob = float(_expit(eta))
    gap = p.uncertain_max * 4.0 * prob * (1.0 - prob)
    means = (p.mean_dwell_s * math.exp(eta / 2.0), p.mean_dwell_s * math.exp(-eta / 2.0))
    if rng.random() < INITIAL_PERCEPT_PROBABILITY:
        state = _A if rng.random() < prob else _B
    else:
        state = _N
    t, out = 0.0, []
    while t < duration:
        if state == _N:
            dwell = rng.gamma(p.none_shape, p.none_dwell_s / p.none_shape)
        else:
            dwell = rng.gamma(p.dwell_shape, means[state] / p.dwell_shape)
        end = min(t + dwell, duration)
        out.append(Interval(t, end, _STATE_NAME[state]))
        t = end
        if state == _N:
            state = _A if rng.random() < prob else _B
        else:
            state = _N if rng.random() < gap else 1 - state
    return _merged(out)


@dataclass(frozen=True)
class _BistableData:
    """Responses of visual-coherence trials as flat arrays (see :func:`_prepare_bistable`)."""

    n_trials: int
    separation: np.ndarray  # per trial
    asymmetry: np.ndarray
    horizontal: np.ndarray
    rightward: np.ndarray
    congruence: np.ndarray
    trial: np.ndarray  # per interval: trial number 0..n_trials-1
    state: np.ndarray  # per interval: _A, _B, _N
    previous: np.ndarray  # per interval: previous state or -1 for the first
    dwell: np.ndarray  # per interval: duration, s
    censored: np.ndarray  # per interval: True when it runs to the end of the trial


def _coded_intervals(response: Any, duration: float) -> list[tuple[int, float, bool]]:
    """(state code, dwell, censored) after mapping both->none, clipping and merging."""
    coded: list[list] = []
    for start, end, state in checked_intervals(response):
        start, end = max(start, 0.0), min(end, duration)
        if end - start <= 1e-9:
            continue
        code = _CODE[state]
        if coded and coded[-1][0] == code:
            coded[-1][1] += end - start
            coded[-1][2] = end
        else:
            coded.append([code, end - start, end])
    if not coded:
        raise ConfigError("a response time line must cover part of the trial, got none")
    return [(c, d, bool(e >= duration - 1e-6)) for c, d, e in coded]


def _prepare_bistable(trials: Sequence[ObserverTrial], responses: Sequence[Any]) -> _BistableData:
    features, trial_ids, states, previous, dwells, censored = [], [], [], [], [], []
    for n, (trial, response) in enumerate(zip(trials, responses, strict=True)):
        features.append(_trial_features(trial))
        last = -1
        for code, dwell, cens in _coded_intervals(response, trial.duration_s):
            trial_ids.append(n)
            states.append(code)
            previous.append(last)
            dwells.append(dwell)
            censored.append(cens)
            last = code
    f = np.array(features, dtype=float).reshape(-1, 5)
    return _BistableData(len(trials), f[:, 0], f[:, 1], f[:, 2], f[:, 3], f[:, 4],
                         np.array(trial_ids, dtype=int), np.array(states, dtype=int),
                         np.array(previous, dtype=int), np.array(dwells, dtype=float),
                         np.array(censored, dtype=bool))


def _gamma_logpdf_or_logsf(x, shape, mean, censored):
    scale = mean / shape
    from scipy import special  # imported here: simulating observers needs no SciPy

    logpdf = ((shape - 1.0) * np.log(x) - x / scale - special.gammaln(shape)
              - shape * np.log(scale))
    with np.errstate(divide="ignore"):
        logsf = np.log(np.maximum(special.gammaincc(shape, x / scale), 1e-300))
    return np.where(censored, logsf, logpdf)


def _bistable_terms(p, data: _BistableData) -> np.ndarray:
    """Log-likelihood of each response interval of the semi-Markov process (exact, see the
    observer): shape ``(n_intervals,)`` for a parameters dataclass, ``(W, n_intervals)`` for a
    :class:`_Batch` of ``W`` vectors (the same expressions broadcast over its columns)."""
    eta = _eta(p, data.separation, data.asymmetry, data.horizontal, data.rightward,
               data.congruence)[..., data.trial]
    log_p, log_q = _log_expit(eta), _log_expit(-eta)
    log_gap = np.log(p.uncertain_max * 4.0) + log_p + log_q
    log_no_gap = np.log1p(-np.exp(log_gap))
    state, prev = data.state, data.previous
    perceptual = np.where(state == _A, log_p, log_q)
    log_eps = math.log(INITIAL_PERCEPT_PROBABILITY)
    trans = np.select(
        [prev == -1, prev == _N],
        [np.where(state == _N, math.log1p(-INITIAL_PERCEPT_PROBABILITY), log_eps + perceptual),
         perceptual],
        default=np.where(state == _N, log_gap, log_no_gap))
    mean = np.select([state == _A, state == _B],
                     [p.mean_dwell_s * np.exp(eta / 2.0), p.mean_dwell_s * np.exp(-eta / 2.0)],
                     default=p.none_dwell_s)
    shape = np.where(state == _N, p.none_shape, p.dwell_shape)
    return trans + _gamma_logpdf_or_logsf(data.dwell, shape, mean, data.censored)


def _bistable_loglik(p: BistableCoherenceParams, data: _BistableData) -> np.ndarray:
    """Per-trial log-likelihood of the semi-Markov response process (exact, see the observer)."""
    if data.state.size == 0:
        return np.zeros(data.n_trials)
    return np.bincount(data.trial, weights=_bistable_terms(p, data), minlength=data.n_trials)


# --------------------------------------------------------------------------------------------
# Which parameters a design informs (checked before a fit: analysis.fit.fit_observer)

#: The terms of the coherence log-odds ``eta`` (:class:`BistableCoherenceParams`), in the order
#: in which :func:`_eta_gaps` accepts them: each is linear in one trial feature.
_ETA_TERMS = ("coherence_bias", "separation_slope", "asymmetry_slope", "horizontal_bias",
              "rightward_bias", "audio_weight")


def _values(values, unit: str = "") -> str:
    shown = sorted({round(float(v), 3) for v in values})
    text = ", ".join(f"{v:g}" for v in shown[:6]) + (", ..." if len(shown) > 6 else "")
    return f"{text}{unit}" if shown else "none"


def _eta_gaps(trials: Sequence[ObserverTrial], free: Sequence[str], prefix: str = "",
              ) -> dict[str, str]:
    """Free ``eta`` terms that ``trials`` (with a visual stimulus) cannot tell apart.

    ``eta`` is linear in its terms, so a set of them is identified by these trials exactly
    when their feature columns (1, -sep/90, -asym/90, horizontal, rightward, congruence) are
    linearly independent over the trials. The free terms are taken in :data:`_ETA_TERMS`
    order and a term whose column is zero or a combination of the columns already accepted
    is reported (with the terms it moves with), so that the accepted ones are a set these
    trials identify whatever order the caller lists them in.
    """
    names = [n for n in _ETA_TERMS if f"{prefix}{n}" in set(free)]
    if not names:
        return {}
    features = np.array([_trial_features(t) for t in trials], dtype=float).reshape(-1, 5)
    separation, asymmetry, horizontal, rightward, congruence = features.T
    columns = {"coherence_bias": np.ones(len(trials)), "separation_slope": -separation / 90.0,
               "asymmetry_slope": -asymmetry / 90.0, "horizontal_bias": horizontal,
               "rightward_bias": rightward, "audio_weight": congruence}
    directions = _values([]) if not trials else ", ".join(sorted(
        {f"{t.visual_direction}{' (plaid)' if t.stimulus_kind == 'plaid' else ''}"
         for t in trials}))
    need = {
        "coherence_bias": "needs trials with a visual stimulus (these data have none)",
        "separation_slope": "needs trials at two or more angular separations of the gratings "
                            f"(these have {_values(separation, ' deg')})",
        "asymmetry_slope": "needs two or more asymmetries of the grating pair about the motion "
                           f"axis (these have {_values(asymmetry, ' deg')})",
        "horizontal_bias": "needs both horizontal (left, right) and vertical (up, down) global "
                           f"motion (these have {directions})",
        "rightward_bias": "needs both leftward and rightward aperture trials (these have "
                          f"{directions})",
        "audio_weight": "needs trials whose sound moves with and against the visual motion "
                        f"(audio-visual congruence {_values(congruence)})",
    }
    accepted: list[str] = []
    out = {}
    for name in names:
        column = columns[name]
        if not len(trials) or np.max(np.abs(column)) < 1e-12:
            out[f"{prefix}{name}"] = f"{need[name]}: its term is 0 in every trial"
            continue
        if accepted:
            basis = np.column_stack([columns[a] for a in accepted])
            coefficients, *_ = np.linalg.lstsq(basis, column, rcond=None)
            residual = np.linalg.norm(basis @ coefficients - column)
            if residual <= 1e-9 * np.linalg.norm(column):
                partners = [f"{prefix}{a}" for a, c in zip(accepted, coefficients, strict=True)
                            if abs(c) > 1e-9]
                out[f"{prefix}{name}"] = (f"{need[name]}: here its term moves with that of "
                                          f"{', '.join(partners)}")
                continue
        accepted.append(name)
    return out


def _bistable_gaps(data: _BistableData, free: Sequence[str], prefix: str = "",
                   dwell_elsewhere: bool = False) -> dict[str, str]:
    """Free dwell and pause parameters of the bistable process that the recorded intervals of
    ``data`` cannot inform (their likelihood terms are absent)."""
    percepts = int(np.sum(data.state != _N))
    after_percept = int(np.sum((data.previous == _A) | (data.previous == _B)))
    pauses = int(np.sum(data.state == _N))
    rules = {
        "mean_dwell_s": (percepts > 0 or dwell_elsewhere,
                         "needs reported percepts (A or B intervals) in visual-coherence trials"
                         + (" or audio_direction trials with leftward or rightward visual "
                            "motion" if prefix else "")),
        "dwell_shape": (percepts > 0, "needs reported percepts (A or B intervals) in "
                                      "visual-coherence trials"),
        "uncertain_max": (after_percept > 0, "needs a reported percept followed by another "
                                             "interval in visual-coherence trials"),
        "none_dwell_s": (pauses > 0, "needs no-answer intervals (the reaction latency, pauses) "
                                     "in visual-coherence trials"),
        "none_shape": (pauses > 0, "needs no-answer intervals (the reaction latency, pauses) "
                                   "in visual-coherence trials"),
    }
    return {f"{prefix}{name}": f"{text} (these data have {data.n_trials} such trials)"
            for name, (ok, text) in rules.items() if f"{prefix}{name}" in set(free) and not ok}


class BistableCoherenceObserver:
    """Bistable coherent/incoherent motion percepts with gamma dwell times (sec. 3.2.1, 3.3).

    The response process is a semi-Markov chain over A (coherent), B (incoherent) and no
    answer: a trial opens with no answer for a gamma reaction latency (or, with probability
    :data:`INITIAL_PERCEPT_PROBABILITY`, with a percept already reported); from no answer the
    percept becomes coherent with probability ``p = sigmoid(eta)``; a percept is followed by the
    other one, or by a no-answer pause with probability ``uncertain_max * 4 p (1 - p)``. Dwell
    times are gamma distributed (see :class:`BistableCoherenceParams`); the trial end censors
    the last one.

    :meth:`loglik` is the exact log-likelihood of recorded time lines under this process:
    the sum over intervals of the log transition probability and the log gamma density of the
    dwell (the log survival function for the censored last interval). It is smooth in every
    parameter and vectorised over all intervals of all trials (about a millisecond for a
    12-subject study).

    Parameters
    ----------
    params : BistableCoherenceParams, optional
        This observer's parameters (default: the typical subject).
    seed : int or numpy.random.Generator, optional
        Source of randomness of :meth:`simulate` when no ``rng`` is passed there.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(3)
    >>> observer = BistableCoherenceObserver()
    >>> easy = ObserverTrial(orientation_deg=(0, 0), visual_direction="right")
    >>> hard = ObserverTrial(orientation_deg=(-90, 90), visual_direction="right")
    >>> def coherent(trial):
    ...     runs = [observer.simulate(trial, rng) for _ in range(20)]
    ...     return np.mean([sum(i.end_s - i.start_s for i in r if i.state == "A") for r in runs])
    >>> bool(coherent(easy) > coherent(hard))
    True
    """

    params_type: ClassVar[type] = BistableCoherenceParams
    reports: ClassVar[tuple[str, ...]] = ("visual_coherence",)

    def __init__(self, params: BistableCoherenceParams | None = None):
        self.params = BistableCoherenceParams() if params is None else params
        if not isinstance(self.params, BistableCoherenceParams):
            raise ConfigError("params must be BistableCoherenceParams, got "
                              f"{type(self.params).__name__}")

    def simulate(self, trial: ObserverTrial, rng: int | np.random.Generator) -> list[Interval]:
        """One trial's response time line (covers ``[0, trial.duration_s]``, states A/B/none).

        Parameters
        ----------
        trial : ObserverTrial
            A visual-coherence trial.
        rng : int or numpy.random.Generator
            The randomness of this trial, passed in (numpy's way: a Generator is advanced in
            place, so passing the same one to successive trials draws fresh responses, and a
            seed or a new Generator of the same seed repeats them). The observer holds no
            random state of its own.

        Raises
        ------
        ConfigError
            When the trial asks for another report.
        """
        if trial.report != "visual_coherence":
            raise ConfigError("BistableCoherenceObserver reports visual coherence only, the trial"
                              f" asks for {trial.report!r}; use AudioVisualDirectionObserver")
        generator = _rng(rng)
        return _simulate_bistable(self.params, coherence_log_odds(self.params, trial),
                                  trial.duration_s, generator)

    @staticmethod
    def prepare(trials: Sequence[ObserverTrial], responses: Sequence[Any]) -> _BistableData:
        """Pre-process trials and time lines once for repeated :meth:`loglik_prepared` calls."""
        for trial in trials:
            if trial.report != "visual_coherence":
                raise ConfigError("BistableCoherenceObserver.loglik takes visual-coherence trials"
                                  f" only, got {trial.report!r}")
        return _prepare_bistable(trials, responses)

    @staticmethod
    def loglik_prepared(params: BistableCoherenceParams, data: _BistableData, *,
                        pointwise: bool = False) -> float | np.ndarray:
        """:meth:`loglik` on data from :meth:`prepare` (the fast path for samplers)."""
        values = _bistable_loglik(params, data)
        return values if pointwise else float(values.sum())

    @staticmethod
    def loglik_batch(params: Sequence[BistableCoherenceParams] | np.ndarray,
                     data: _BistableData, *, pointwise: bool = False) -> np.ndarray:
        """:meth:`loglik_prepared` for many parameter vectors in one call.

        The batched form emcee calls with ``vectorize=True`` (a whole half-ensemble of walkers
        per call): the same expressions evaluated on ``(W, ...)`` arrays.

        Parameters
        ----------
        params : sequence of BistableCoherenceParams, or array ``(W, P)``
            Parameter vectors; an array holds natural-scale values in the order of
            ``BistableCoherenceParams.names()``. A row outside the parameters' ranges gets
            ``-inf`` (it is not an error: samplers propose such rows).
        data
            From :meth:`prepare`.
        pointwise : bool
            Return ``(W, n_trials)`` per-trial values instead of ``(W,)`` totals.

        Returns
        -------
        numpy.ndarray
            Equal to :meth:`loglik_prepared` of each row to rounding (1e-12 relative).
        """
        rows, valid = _batch_rows(BistableCoherenceParams, params)
        values = _bistable_loglik_batch(_Batch(BistableCoherenceParams, rows), data)
        values[~valid] = -np.inf
        return values if pointwise else values.sum(axis=1)

    @classmethod
    def loglik(cls, params: BistableCoherenceParams, trials: Sequence[ObserverTrial],
               responses: Sequence[Any], *, pointwise: bool = False) -> float | np.ndarray:
        """Log-likelihood of recorded time lines given parameters (see the class docstring).

        Parameters
        ----------
        params : BistableCoherenceParams
            Parameters to evaluate.
        trials : sequence of ObserverTrial
            The trials, one per time line.
        responses : sequence
            Per trial, a sequence of ``(start_s, end_s, state)`` (or an object with
            ``.intervals``, such as ``impep.experiments.responses.ResponseTimeline``).
        pointwise : bool
            Return the per-trial values (for LOO/WAIC) instead of their sum.

        Returns
        -------
        float or numpy.ndarray
            The total log-likelihood, or one value per trial.
        """
        return cls.loglik_prepared(params, cls.prepare(trials, responses), pointwise=pointwise)

    @staticmethod
    def population() -> PopulationDistribution:
        """The default population of subjects (means: the typical subject)."""
        return PopulationDistribution(BistableCoherenceParams(), _BISTABLE_POPULATION_SD)

    @classmethod
    def uninformed_parameters(cls, trials: Sequence[ObserverTrial], responses: Sequence[Any],
                              free: Sequence[str]) -> dict[str, str]:
        """Parameters among ``free`` that these trials cannot inform, with what is lacking.

        Fitted anyway, their posteriors would be their priors (or, for terms that move
        together, only their sum would be learnt). The coherence log-odds terms are checked
        by the rank of their feature columns (:func:`_eta_gaps`: the slopes need two or more
        separations / asymmetries when ``coherence_bias`` is free, ``horizontal_bias``
        horizontal and vertical motion, ``rightward_bias`` leftward and rightward aperture
        trials, ``audio_weight`` varying audio-visual congruence); the dwell parameters need
        reported percepts, ``uncertain_max`` a percept followed by another interval, and
        ``none_*`` no-answer intervals.

        Parameters
        ----------
        trials, responses
            As for :meth:`loglik` (visual-coherence trials).
        free : sequence of str
            Parameter names (flat).

        Returns
        -------
        dict of str to str
            ``{name: reason}``; empty when every free parameter is informed.

        Examples
        --------
        >>> trials = [ObserverTrial(orientation_deg=(-45, 45), visual_direction=d)
        ...           for d in ("left", "right")]
        >>> rng = np.random.default_rng(1)
        >>> observer = BistableCoherenceObserver()
        >>> gaps = BistableCoherenceObserver.uninformed_parameters(
        ...     trials, [observer.simulate(t, rng) for t in trials],
        ...     ["coherence_bias", "separation_slope", "rightward_bias"])
        >>> list(gaps)
        ['separation_slope']
        >>> need, why = gaps["separation_slope"].split(": ")
        >>> need
        'needs trials at two or more angular separations of the gratings (these have 90 deg)'
        >>> why
        'here its term moves with that of coherence_bias'
        """
        data = cls.prepare(trials, responses)
        return {**_eta_gaps(list(trials), free), **_bistable_gaps(data, free)}


# --------------------------------------------------------------------------------------------
# Audio-visual direction observer


def _alternating_renewal(p: BistableCoherenceParams, eta: float, duration: float,
                         rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Hidden coherent (True) / incoherent percept: switch times and the state after each."""
    prob = float(_expit(eta))
    means = (p.mean_dwell_s * math.exp(eta / 2.0), p.mean_dwell_s * math.exp(-eta / 2.0))
    coherent = rng.random() < prob
    times, states, t = [0.0], [coherent], 0.0
    while True:
        mean = means[0] if coherent else means[1]
        t += rng.gamma(p.dwell_shape, mean / p.dwell_shape)
        if t >= duration:
            break
        coherent = not coherent
        times.append(t)
        states.append(coherent)
    return np.array(times), np.array(states)


def _decision_probabilities(lam: np.ndarray, uncertain_max: float) -> np.ndarray:
    """(..., 3) probabilities of A (leftward), B (rightward), none at log-odds ``lam``."""
    q = _expit(lam)
    none = uncertain_max * 4.0 * q * (1.0 - q)
    return np.stack([(1.0 - none) * q, (1.0 - none) * (1.0 - q), none], axis=-1)


def _simulate_direction(p: AudioVisualDirectionParams, trial: ObserverTrial,
                        rng: np.random.Generator) -> list[Interval]:
    duration, lag = trial.duration_s, p.reaction_s
    sign_v = _direction_sign(trial.visual_direction)
    if trial.has_visual:
        eta = coherence_log_odds(p.visual, trial)
        switch_times, coherent_after = _alternating_renewal(p.visual, eta, duration, rng)
    else:
        switch_times, coherent_after = np.array([0.0]), np.array([False])
    events = [lag]
    if trial.has_audio:
        t = trial.audio_times_s
        signs = np.sign(_segment_rates(trial))
        changes = t[1:-1][np.diff(signs) != 0]
        events += list(changes + lag)
    events += list(switch_times[1:])
    n_spontaneous = rng.poisson(p.redecision_rate_hz * duration)
    events += list(rng.uniform(0.0, duration, n_spontaneous))
    events = np.unique(np.array([e for e in events if lag <= e < duration]))
    out = [Interval(0.0, min(lag, duration), "none")]
    if events.size:
        state_index = np.searchsorted(switch_times, events, side="right") - 1
        coherent = coherent_after[state_index]
        lam = (p.ild_rate_sensitivity_s_per_db * ild_rate(trial, events - lag)
               + p.visual_weight * sign_v * coherent + p.leftward_bias)
        probs = _decision_probabilities(lam, p.uncertain_max)
        draws = (rng.random(events.size)[:, None] > np.cumsum(probs, axis=1)).sum(axis=1)
        ends = np.append(events[1:], duration)
        out += [Interval(float(s), float(e), _STATE_NAME[min(int(c), 2)])
                for s, e, c in zip(events, ends, draws, strict=True)]
    return _merged(out)


@dataclass(frozen=True)
class _DirectionData:
    """Auditory-direction trials binned for the forward algorithm."""

    n_trials: int
    bin_s: float
    observed: np.ndarray  # (n, J) report codes at bin centres; -1 = past the trial's end
    centres: np.ndarray  # (J,) bin centres, s
    trial_objects: tuple[ObserverTrial, ...]
    features: np.ndarray  # (n, 5) visual features for eta
    has_visual: np.ndarray  # (n,)
    sign_v: np.ndarray  # (n,)
    # lag-independent arrays of the batched path (:func:`_direction_loglik_batch`)
    codes: np.ndarray  # (n, J) int8 report codes, none in padding
    hold: np.ndarray  # (n, J) probability of the observed report given no decision
    length: np.ndarray  # (n,) bins inside each trial (padding is a suffix)
    group: np.ndarray  # (n,) index of the trial's sound among the distinct sounds
    group_trials: tuple[ObserverTrial | None, ...]  # one trial per distinct sound
    c_key: np.ndarray  # (n,) row of the (sound, visual sign) table for a coherent percept
    i_key: np.ndarray  # (n,) row of that table for an incoherent percept (sign 0)
    key_group: np.ndarray  # (K,) sound of each table row
    key_sign: np.ndarray  # (K,) visual sign of each table row
    rate_cache: dict = field(default_factory=dict)  # reaction_s -> structure()

    def structure(self, lag: float) -> dict[str, np.ndarray]:
        """Arrays of the forward algorithm that depend on the data and ``lag`` only (cached).

        ``rate`` (ILD rate at ``t_j - lag``), ``active`` (decisions possible: ``t_j >= lag``),
        ``audio_event`` (perceived auditory direction changes, or first decision), ``obs`` (the
        report, none in padding), ``pad`` and ``hold`` (probability of the observed report
        given no decision).
        """
        key = float(lag)
        if key not in self.rate_cache:
            if len(self.rate_cache) > 8:
                self.rate_cache.clear()
            n = self.n_trials
            rate = np.stack([ild_rate(trial, self.centres - key)
                             for trial in self.trial_objects]).reshape(n, self.centres.size)
            active = (self.centres >= key)[None, :]
            sign = np.where(active, np.sign(rate), 0.0)
            previous_sign = np.hstack([np.zeros((n, 1)), sign[:, :-1]])
            first = active & ~np.hstack([np.zeros((1, 1), dtype=bool), active[:, :-1]])
            pad = self.observed < 0
            obs = np.where(pad, _N, self.observed)
            previous = np.hstack([np.full((n, 1), _N), obs[:, :-1]])
            hold = (np.where(obs == previous, 1.0 - LAPSE_PROBABILITY, 0.0)
                    + LAPSE_PROBABILITY / 3.0)
            self.rate_cache[key] = {
                "rate": rate, "active": active, "pad": pad, "obs": obs, "hold": hold,
                "audio_event": active & ((sign != previous_sign) | first),
                "is_a": obs == _A, "is_b": obs == _B,
            }
        return self.rate_cache[key]


def _observed_codes(response: Any, duration: float, centres: np.ndarray) -> np.ndarray:
    """Report code at each bin centre (none in gaps; -1 past the trial's end)."""
    items = checked_intervals(response)
    starts = np.array([i[0] for i in items])
    ends = np.array([i[1] for i in items])
    codes = np.array([_CODE[i[2]] for i in items], dtype=int)
    index = np.searchsorted(starts, centres, side="right") - 1
    safe = np.clip(index, 0, max(len(items) - 1, 0))
    covered = (index >= 0) & (centres < ends[safe]) if len(items) else np.zeros_like(centres,
                                                                                   dtype=bool)
    observed = np.where(covered, codes[safe] if len(items) else _N, _N)
    return np.where(centres < duration, observed, -1)


def _prepare_direction(trials: Sequence[ObserverTrial], responses: Sequence[Any],
                       bin_s: float) -> _DirectionData:
    n_bins = max((int(round(t.duration_s / bin_s)) for t in trials), default=0)
    centres = (np.arange(n_bins) + 0.5) * bin_s
    observed = np.stack([_observed_codes(r, t.duration_s, centres)
                         for t, r in zip(trials, responses, strict=True)]) if trials else \
        np.zeros((0, 0), dtype=int)
    features = np.array([_trial_features(t) if t.has_visual else (0.0,) * 5 for t in trials],
                        dtype=float).reshape(-1, 5)
    sign_v = np.array([_direction_sign(t.visual_direction) for t in trials], dtype=float)
    pad = observed < 0
    codes = np.where(pad, _N, observed)
    previous = np.hstack([np.full((codes.shape[0], 1), _N), codes[:, :-1]])
    hold = np.where(codes == previous, 1.0 - LAPSE_PROBABILITY, 0.0) + LAPSE_PROBABILITY / 3.0
    # trials with the same sound share their ILD-rate rows (a study has a few sounds only)
    sounds: dict[Any, int] = {}
    group_trials: list[ObserverTrial | None] = []
    group = np.zeros(len(trials), dtype=np.int64)
    for n, trial in enumerate(trials):
        key = (None if not trial.has_audio else
               (trial.audio_times_s.tobytes(), trial.audio_ild_db.tobytes()))
        if key not in sounds:
            sounds[key] = len(group_trials)
            group_trials.append(trial if trial.has_audio else None)
        group[n] = sounds[key]
    table: dict[tuple[int, float], int] = {}
    c_key, i_key = np.zeros(len(trials), np.int64), np.zeros(len(trials), np.int64)
    for n in range(len(trials)):
        for out, sign in ((c_key, float(sign_v[n])), (i_key, 0.0)):
            out[n] = table.setdefault((int(group[n]), sign), len(table))
    keys = sorted(table, key=table.get)
    return _DirectionData(
        len(trials), bin_s, observed, centres, tuple(trials), features,
        np.array([t.has_visual for t in trials], dtype=bool), sign_v,
        codes.astype(np.int8), hold, (~pad).sum(axis=1).astype(np.int64), group,
        tuple(group_trials), c_key, i_key,
        np.array([k[0] for k in keys], dtype=np.int64), np.array([k[1] for k in keys]))


def _chain_loglik(m00, m01, m10, m11, initial0, initial1) -> np.ndarray:
    """log(initial @ M_0 @ M_1 @ ... @ 1) per trial for 2x2 matrices given entry-wise.

    Each ``mXY`` is (n, J): entry (from X, to Y) of the J matrices of each of n trials. The
    product is taken as a tree of pairwise products (log2 J vectorised levels), rescaled at
    each level against underflow. Written by hand because NumPy has no associative scan and
    stacked 2x2 ``matmul`` is dominated by per-matrix overhead.
    """
    n = m00.shape[0]
    log_scale = np.zeros(n)
    with np.errstate(divide="ignore", invalid="ignore"):
        while m00.shape[1] > 1:
            if m00.shape[1] % 2:
                one, zero = np.ones((n, 1)), np.zeros((n, 1))
                m00, m01, m10, m11 = (np.hstack([m00, one]), np.hstack([m01, zero]),
                                      np.hstack([m10, zero]), np.hstack([m11, one]))
            a00, a01, a10, a11 = m00[:, 0::2], m01[:, 0::2], m10[:, 0::2], m11[:, 0::2]
            b00, b01, b10, b11 = m00[:, 1::2], m01[:, 1::2], m10[:, 1::2], m11[:, 1::2]
            m00, m01 = a00 * b00 + a01 * b10, a00 * b01 + a01 * b11
            m10, m11 = a10 * b00 + a11 * b10, a10 * b01 + a11 * b11
            scale = np.maximum(np.maximum(m00, m01), np.maximum(m10, m11))
            scale = np.where(scale > 0, scale, 1.0)
            m00, m01, m10, m11 = m00 / scale, m01 / scale, m10 / scale, m11 / scale
            log_scale += np.log(scale).sum(axis=1)
        if m00.shape[1] == 0:
            return np.log(initial0 + initial1)
        total = initial0 * (m00[:, 0] + m01[:, 0]) + initial1 * (m10[:, 0] + m11[:, 0])
        return np.log(total) + log_scale


def _direction_loglik(p: AudioVisualDirectionParams, data: _DirectionData) -> np.ndarray:
    """Per-trial log-likelihood of auditory-direction time lines (forward algorithm)."""
    n = data.observed.shape[0]
    if n == 0:
        return np.zeros(0)
    dt = data.bin_s
    arrays = data.structure(p.reaction_s)
    rate, active, audio_event = arrays["rate"], arrays["active"], arrays["audio_event"]
    pad, hold, is_a, is_b = arrays["pad"], arrays["hold"], arrays["is_a"], arrays["is_b"]
    # hidden visual percept: 0 = coherent, 1 = incoherent (always 1 without a visual stimulus)
    eta = _eta(p.visual, *data.features.T)
    prob = _expit(eta)
    leave_c = -np.expm1(-dt / (p.visual.mean_dwell_s * np.exp(eta / 2.0)))
    leave_i = -np.expm1(-dt / (p.visual.mean_dwell_s * np.exp(-eta / 2.0)))
    leave_c = np.where(data.has_visual, leave_c, 0.0)[:, None]
    leave_i = np.where(data.has_visual, leave_i, 0.0)[:, None]
    base = p.ild_rate_sensitivity_s_per_db * rate + p.leftward_bias

    def observed_probability(lam):  # P(observed report | a decision at log-odds lam)
        q = _expit(lam)
        none = p.uncertain_max * 4.0 * q * (1.0 - q)
        return np.where(is_a, (1.0 - none) * q, np.where(is_b, (1.0 - none) * (1.0 - q), none))

    d_c = observed_probability(base + p.visual_weight * data.sign_v[:, None])
    d_i = observed_probability(base)
    spontaneous = -np.expm1(-p.redecision_rate_hz * dt)
    keep = np.where(active, 1.0 - spontaneous, 1.0) * hold
    stay_c = np.where(audio_event, d_c, keep + np.where(active, spontaneous * d_c, 0.0))
    stay_i = np.where(audio_event, d_i, keep + np.where(active, spontaneous * d_i, 0.0))
    to_c = np.where(active, d_c, hold)  # a switch of the visual percept triggers a decision
    to_i = np.where(active, d_i, hold)
    m00 = np.where(pad, 1.0, (1.0 - leave_c) * stay_c)
    m01 = np.where(pad, 0.0, leave_c * to_i)
    m10 = np.where(pad, 0.0, leave_i * to_c)
    m11 = np.where(pad, 1.0, (1.0 - leave_i) * stay_i)
    initial0 = np.where(data.has_visual, prob, 0.0)
    return _chain_loglik(m00, m01, m10, m11, initial0, 1.0 - initial0)


# --------------------------------------------------------------------------------------------
# Batched likelihoods: one call for many parameter vectors (the walkers of an emcee ensemble)


class _Batch:
    """Parameters of ``W`` parameter vectors as attributes holding ``(W, 1)`` columns.

    Stands in for a parameters dataclass in the shared formulas (:func:`_eta`), so that the
    batched likelihoods evaluate the same expressions, in the same order, as the scalar ones.
    ``rows`` is ``(W, P)`` in the order of ``params_type.names()``; nested parameters
    (``visual.*``) become a nested batch.
    """

    def __init__(self, params_type: type, rows: np.ndarray):
        self.rows = rows
        for name, index in _layout(params_type)[0].items():
            setattr(self, name, rows[:, index, None])
        for name, (sub_type, index) in _layout(params_type)[1].items():
            setattr(self, name, _Batch(sub_type, rows[:, index]))


@lru_cache(maxsize=16)
def _layout(params_type: type):
    """Column of each plain field, (type, columns) of each nested one; log / logit columns."""
    names, transforms = params_type.names(), params_type.transforms()
    plain = {n: j for j, n in enumerate(names) if "." not in n}
    nested = {}
    for field_name, sub_type in params_type._NESTED.items():
        columns = np.array([j for j, n in enumerate(names)
                            if n.startswith(f"{field_name}.")])
        nested[field_name] = (sub_type, columns)
    log = np.array([j for j, n in enumerate(names) if transforms[n] == "log"], dtype=int)
    logit = np.array([j for j, n in enumerate(names) if transforms[n] == "logit"], dtype=int)
    defaults = np.array(list(params_type().flat().values()), dtype=float)
    return plain, nested, log, logit, defaults


def _batch_rows(params_type: type, params: Any) -> tuple[np.ndarray, np.ndarray]:
    """Parameter rows ``(W, P)`` and which of them are valid parameters.

    ``params`` is a sequence of ``params_type`` instances or an array ``(W, P)`` of
    natural-scale values in the order of ``params_type.names()``. A row is invalid when a
    value is outside its range (not finite; <= 0 for a positive parameter; outside (0, 1) for
    a probability); invalid rows are replaced by a valid one (reported ``-inf`` afterwards).
    """
    names = params_type.names()
    if isinstance(params, np.ndarray) or (len(params) and not isinstance(params[0],
                                                                       params_type)):
        rows = np.array(params, dtype=float)
        if rows.ndim != 2 or rows.shape[1] != len(names):
            raise ConfigError(f"{params_type.__name__} rows must be an array (W, {len(names)}) "
                              f"in the order of names() ({', '.join(names)}), got shape "
                              f"{rows.shape}")
    else:
        for item in params:
            if not isinstance(item, params_type):
                raise ConfigError(f"params must be {params_type.__name__} instances or an "
                                  f"array of rows, got {type(item).__name__}")
        rows = np.array([list(item.flat().values()) for item in params],
                        dtype=float).reshape(-1, len(names))
    _, _, log, logit, defaults = _layout(params_type)
    valid = (np.all(np.isfinite(rows), axis=1) & np.all(rows[:, log] > 0, axis=1)
             & np.all((rows[:, logit] > 0) & (rows[:, logit] < 1), axis=1))
    if not valid.all():
        fill = rows[np.argmax(valid)] if valid.any() else defaults
        rows[~valid] = fill
    return rows, valid


def _bistable_loglik_batch(p: _Batch, data: _BistableData) -> np.ndarray:
    """:func:`_bistable_loglik` for ``W`` parameter vectors at once: ``(W, n_trials)``."""
    n_rows = p.rows.shape[0]
    if data.state.size == 0:
        return np.zeros((n_rows, data.n_trials))
    values = _bistable_terms(p, data)
    out = np.zeros((n_rows, data.n_trials))
    for n_row in range(n_rows):  # bincount per row: the order of the scalar sum
        out[n_row] = np.bincount(data.trial, weights=values[n_row], minlength=data.n_trials)
    return out


def _direction_tables(data: _DirectionData, lags: np.ndarray):
    """ILD-rate rows and decision structure per distinct sound, for each lag (cached).

    Returns ``rate`` ``(L, G, J)`` (ILD rate at ``t_j - lag``), ``active`` ``(L, J)``
    (decisions possible) and ``audio_event`` ``(L, G, J)`` (perceived direction changes, or
    the first decision) -- what :meth:`_DirectionData.structure` gives per trial.
    """
    n_groups, n_bins = len(data.group_trials), data.centres.size
    rates, actives, events = [], [], []
    for lag in lags:
        key = ("groups", float(lag))
        if key not in data.rate_cache:
            if len(data.rate_cache) > 512:
                data.rate_cache.clear()
            rate = np.stack([np.zeros(n_bins) if trial is None else
                             ild_rate(trial, data.centres - float(lag))
                             for trial in data.group_trials]).reshape(n_groups, n_bins)
            active = (data.centres >= float(lag))[None, :]
            sign = np.where(active, np.sign(rate), 0.0)
            previous_sign = np.hstack([np.zeros((n_groups, 1)), sign[:, :-1]])
            first = active & ~np.hstack([np.zeros((1, 1), dtype=bool), active[:, :-1]])
            data.rate_cache[key] = (rate, active[0], active & ((sign != previous_sign) | first))
        rate, active, event = data.rate_cache[key]
        rates.append(rate)
        actives.append(active)
        events.append(event)
    return np.stack(rates), np.stack(actives), np.stack(events)


@lru_cache(maxsize=1)
def _forward_kernel():
    """The compiled forward recursion of :func:`_direction_loglik_batch` (numba, cached on
    disk). Written as a loop because the recursion is sequential in time: NumPy has no scan,
    and XLA's CPU while-loop and tree reduction were measured 5-20 times slower here."""
    import numba

    @numba.njit(cache=True, error_model="numpy")
    def forward(rate, key_group, key_sign, sensitivity, bias, visual_weight, lag_index,
                c_key, i_key, group, active, audio_event, codes, hold, length,
                leave_c, leave_i, initial, uncertain_max, spontaneous, out):
        scale = 2.0 ** 500
        log_scale = 500.0 * math.log(2.0)
        tiny = 2.0 ** -500
        n_keys, n_bins = key_group.size, rate.shape[2]
        # P(observed report | a decision) per (sound, visual sign) row, report code and bin
        d = np.empty((n_keys, 3, n_bins))
        for w in range(lag_index.size):
            lag = lag_index[w]
            um = uncertain_max[w]
            sp = spontaneous[w]
            for k in range(n_keys):
                shift = visual_weight[w] * key_sign[k]
                for j in range(n_bins):
                    lam = sensitivity[w] * rate[lag, key_group[k], j] + bias[w]
                    if key_sign[k] != 0.0:
                        lam = lam + shift
                    e = math.exp(-abs(lam))  # _expit(lam)
                    q = 1.0 / (1.0 + e) if lam >= 0 else e / (1.0 + e)
                    none = um * 4.0 * q * (1.0 - q)
                    d[k, 0, j] = (1.0 - none) * q
                    d[k, 1, j] = (1.0 - none) * (1.0 - q)
                    d[k, 2, j] = none
            for n in range(codes.shape[0]):
                lc, li = leave_c[w, n], leave_i[w, n]
                ck, ik, g = c_key[n], i_key[n], group[n]
                v0 = initial[w, n]
                v1 = 1.0 - v0
                rescaled = 0
                visual = not (lc == 0.0 and li == 0.0 and v0 == 0.0)
                for j in range(length[n]):
                    code = codes[n, j]
                    h = hold[n, j]
                    d_i = d[ik, code, j]
                    if active[lag, j]:
                        stay_i = d_i if audio_event[lag, g, j] else (1.0 - sp) * h + sp * d_i
                    else:
                        stay_i = h
                    if not visual:  # no visual stimulus: the chain stays incoherent
                        v1 = v1 * stay_i
                        if v1 < tiny:
                            v1 *= scale
                            rescaled += 1
                        continue
                    d_c = d[ck, code, j]
                    if active[lag, j]:
                        stay_c = d_c if audio_event[lag, g, j] else (1.0 - sp) * h + sp * d_c
                        to_c, to_i = d_c, d_i
                    else:
                        stay_c = to_c = to_i = h
                    n0 = v0 * ((1.0 - lc) * stay_c) + v1 * (li * to_c)
                    n1 = v0 * (lc * to_i) + v1 * ((1.0 - li) * stay_i)
                    v0, v1 = n0, n1
                    if v0 + v1 < tiny:  # exact power-of-two rescaling against underflow
                        v0 *= scale
                        v1 *= scale
                        rescaled += 1
                out[w, n] = math.log(v0 + v1) - rescaled * log_scale

    return forward


def _direction_loglik_batch(p: _Batch, data: _DirectionData) -> np.ndarray:
    """:func:`_direction_loglik` for ``W`` parameter vectors at once: ``(W, n_trials)``.

    The same discrete-time model and the same formulas; the decision probabilities are taken
    on the few distinct (sound, visual sign) rows instead of per trial, and the products of
    the 2 x 2 matrices run as a forward recursion (rescaled by powers of two) instead of a
    tree, so the values agree with the scalar ones to rounding (about 1e-13 relative).
    """
    n_rows, n = p.rows.shape[0], data.observed.shape[0]
    if n == 0:
        return np.zeros((n_rows, 0))
    dt = data.bin_s
    reaction = p.reaction_s[:, 0]
    if np.all(reaction == reaction[0]):
        lags, lag_index = reaction[:1], np.zeros(n_rows, dtype=np.int64)
    else:
        lags, lag_index = np.unique(reaction, return_inverse=True)
    rate, active, audio_event = _direction_tables(data, lags)
    eta = _eta(p.visual, *data.features.T)  # (W, n)
    prob = _expit(eta)
    leave_c = -np.expm1(-dt / (p.visual.mean_dwell_s * np.exp(eta / 2.0)))
    leave_i = -np.expm1(-dt / (p.visual.mean_dwell_s * np.exp(-eta / 2.0)))
    leave_c = np.where(data.has_visual, leave_c, 0.0)
    leave_i = np.where(data.has_visual, leave_i, 0.0)
    initial = np.where(data.has_visual, prob, 0.0)
    spontaneous = -np.expm1(-p.redecision_rate_hz[:, 0] * dt)
    out = np.empty((n_rows, n))
    column = np.ascontiguousarray
    _forward_kernel()(rate, data.key_group, data.key_sign,
                      column(p.ild_rate_sensitivity_s_per_db[:, 0]), column(p.leftward_bias[:, 0]),
                      column(p.visual_weight[:, 0]), lag_index.astype(np.int64).reshape(-1),
                      data.c_key, data.i_key, data.group, active, audio_event, data.codes,
                      data.hold, data.length, leave_c, leave_i, initial,
                      column(p.uncertain_max[:, 0]), spontaneous, out)
    return out

def _visual_trials_batch(visual: _Batch, data: dict) -> np.ndarray:
    """Visual-coherence trials of :meth:`AudioVisualDirectionObserver.loglik_batch`:
    ``(W, n_visual)``.

    They depend on the ``visual.*`` parameters only, which a fit of the auditory judgement
    holds fixed: each distinct visual row is evaluated once and remembered in ``data``.
    """
    rows = visual.rows
    if np.all(rows == rows[:1]):  # the usual case: one visual row for the whole batch
        unique, inverse = rows[:1], np.zeros(rows.shape[0], dtype=int)
    else:
        unique, inverse = np.unique(rows, axis=0, return_inverse=True)
    memo = data.setdefault("visual_memo", {})
    missing = [k for k, row in enumerate(unique) if row.tobytes() not in memo]
    if missing:
        if len(memo) > 256:
            memo.clear()
        fresh = _bistable_loglik_batch(_Batch(BistableCoherenceParams, unique[missing]),
                                       data["visual"])
        for k, value in zip(missing, fresh, strict=True):
            memo[unique[k].tobytes()] = value
    return np.stack([memo[row.tobytes()] for row in unique])[inverse.reshape(-1)]

class AudioVisualDirectionObserver:
    """Auditory motion direction from panned sound with a visual-context prior (sec. 3.2.2).

    Auditory-direction trials: the observer derives the motion direction from the rate of
    change of the ILD implied by the amplitude panning (:func:`ild_rate`); a hidden bistable
    visual percept (the :class:`BistableCoherenceObserver` process of ``params.visual``, gamma
    dwells) adds ``visual_weight`` toward the global visual direction while it is coherent --
    the asymmetric visual dominance of Fig. 3.4. Decisions and their probabilities are given in
    :class:`AudioVisualDirectionParams`; between decisions the report is held.

    Visual-coherence trials (the second context experiment): the bistable process of
    ``params.visual``, whose ``audio_weight`` (0 by default: Fig. 3.6) adds the audio-visual
    congruence to the coherence log-odds.

    :meth:`loglik` for auditory-direction trials is the forward-algorithm likelihood of the
    report sampled every ``bin_s`` (0.1 s) under the discrete-time version of the process: the
    hidden visual percept is a two-state Markov chain with the same mean dwells (an
    exponential approximation of the gamma dwells, which only shifts the timing of the
    visually triggered decisions), a report is redrawn at auditory direction changes, at visual
    switches and spontaneously, and held otherwise (with a lapse floor of
    :data:`LAPSE_PROBABILITY`). It is smooth in every parameter except ``reaction_s``, on which
    it is piecewise constant at the bin resolution -- hold that one fixed when sampling. The
    2x2 products run as vectorised tree reductions (a few ms for a 12-subject study).
    Visual-coherence trials use the exact likelihood of :class:`BistableCoherenceObserver`.

    Parameters
    ----------
    params : AudioVisualDirectionParams, optional
        This observer's parameters (default: the typical subject).
    seed : int or numpy.random.Generator, optional
        Source of randomness of :meth:`simulate` when no ``rng`` is passed there.
    """

    params_type: ClassVar[type] = AudioVisualDirectionParams
    reports: ClassVar[tuple[str, ...]] = ("visual_coherence", "audio_direction")
    bin_s: ClassVar[float] = 0.1

    def __init__(self, params: AudioVisualDirectionParams | None = None):
        self.params = AudioVisualDirectionParams() if params is None else params
        if not isinstance(self.params, AudioVisualDirectionParams):
            raise ConfigError("params must be AudioVisualDirectionParams, got "
                              f"{type(self.params).__name__}")

    def simulate(self, trial: ObserverTrial, rng: int | np.random.Generator) -> list[Interval]:
        """One trial's response time line (covers ``[0, trial.duration_s]``, states A/B/none).

        Parameters
        ----------
        trial : ObserverTrial
            An auditory-direction or a visual-coherence trial.
        rng : int or numpy.random.Generator
            The randomness of this trial, passed in (numpy's way: a Generator is advanced in
            place, so passing the same one to successive trials draws fresh responses, and a
            seed or a new Generator of the same seed repeats them). The observer holds no
            random state of its own.
        """
        generator = _rng(rng)
        if trial.report == "visual_coherence":
            return _simulate_bistable(self.params.visual,
                                      coherence_log_odds(self.params.visual, trial),
                                      trial.duration_s, generator)
        return _simulate_direction(self.params, trial, generator)

    @classmethod
    def prepare(cls, trials: Sequence[ObserverTrial], responses: Sequence[Any]) -> dict:
        """Pre-process trials and time lines once for repeated :meth:`loglik_prepared` calls."""
        trials, responses = list(trials), list(responses)
        if len(trials) != len(responses):
            raise ConfigError(f"got {len(trials)} trials but {len(responses)} responses")
        visual = [n for n, t in enumerate(trials) if t.report == "visual_coherence"]
        audio = [n for n, t in enumerate(trials) if t.report == "audio_direction"]
        return {
            "n_trials": len(trials),
            "visual_index": np.array(visual, dtype=int),
            "audio_index": np.array(audio, dtype=int),
            "visual": _prepare_bistable([trials[n] for n in visual],
                                        [responses[n] for n in visual]),
            "audio": _prepare_direction([trials[n] for n in audio],
                                        [responses[n] for n in audio], cls.bin_s),
        }

    @staticmethod
    def loglik_prepared(params: AudioVisualDirectionParams, data: dict, *,
                        pointwise: bool = False) -> float | np.ndarray:
        """:meth:`loglik` on data from :meth:`prepare` (the fast path for samplers)."""
        values = np.zeros(data["n_trials"])
        values[data["visual_index"]] = _bistable_loglik(params.visual, data["visual"])
        values[data["audio_index"]] = _direction_loglik(params, data["audio"])
        return values if pointwise else float(values.sum())

    @staticmethod
    def loglik_batch(params: Sequence[AudioVisualDirectionParams] | np.ndarray, data: dict, *,
                     pointwise: bool = False) -> np.ndarray:
        """:meth:`loglik_prepared` for many parameter vectors in one call.

        The batched form emcee calls with ``vectorize=True`` (a whole half-ensemble of walkers
        per call). Visual-coherence trials use the batched exact likelihood of
        :class:`BistableCoherenceObserver`; auditory-direction trials the same discrete-time
        model as :meth:`loglik_prepared`, with everything that depends on the data only (report
        codes, hold probabilities, the ILD-rate rows of each distinct sound per
        ``reaction_s``) computed once, the decision probabilities on the few distinct
        (sound, visual direction) rows, and the 2 x 2 products as a compiled forward recursion
        over the bins (numba; :func:`_direction_loglik_batch`). About 20 times faster per
        parameter vector than the scalar path on a 60-trial subject, and equal to it to
        rounding (1e-12 relative; tested to 1e-9).

        Parameters
        ----------
        params : sequence of AudioVisualDirectionParams, or array ``(W, P)``
            Parameter vectors; an array holds natural-scale values in the order of
            ``AudioVisualDirectionParams.names()`` (``visual.*`` first). A row outside the
            parameters' ranges gets ``-inf``. Rows may differ in every parameter, including
            ``reaction_s``.
        data : dict
            From :meth:`prepare`.
        pointwise : bool
            Return ``(W, n_trials)`` per-trial values instead of ``(W,)`` totals.

        Returns
        -------
        numpy.ndarray
        """
        rows, valid = _batch_rows(AudioVisualDirectionParams, params)
        batch = _Batch(AudioVisualDirectionParams, rows)
        values = np.zeros((valid.size, data["n_trials"]))
        values[:, data["visual_index"]] = _visual_trials_batch(batch.visual, data)
        values[:, data["audio_index"]] = _direction_loglik_batch(batch, data["audio"])
        values[~valid] = -np.inf
        return values if pointwise else values.sum(axis=1)

    @classmethod
    def loglik(cls, params: AudioVisualDirectionParams, trials: Sequence[ObserverTrial],
               responses: Sequence[Any], *, pointwise: bool = False) -> float | np.ndarray:
        """Log-likelihood of recorded time lines given parameters (see the class docstring).

        Parameters and returns as :meth:`BistableCoherenceObserver.loglik`.
        """
        return cls.loglik_prepared(params, cls.prepare(trials, responses), pointwise=pointwise)

    @staticmethod
    def population() -> PopulationDistribution:
        """The default population of subjects (means: the typical subject)."""
        sd = {f"visual.{k}": v for k, v in _BISTABLE_POPULATION_SD.items()}
        sd.update(_DIRECTION_POPULATION_SD)
        return PopulationDistribution(AudioVisualDirectionParams(), sd)

    @classmethod
    def uninformed_parameters(cls, trials: Sequence[ObserverTrial], responses: Sequence[Any],
                              free: Sequence[str]) -> dict[str, str]:
        """Parameters among ``free`` that these trials cannot inform, with what is lacking.

        The auditory parameters enter the likelihood of audio_direction trials only:
        ``visual_weight`` needs some with leftward or rightward visual motion,
        ``ild_rate_sensitivity_s_per_db`` and ``reaction_s`` some with moving sound,
        ``leftward_bias``, ``uncertain_max`` and ``redecision_rate_hz`` any, and
        ``leftward_bias`` with a free sensitivity sound moving both ways (with one ILD rate
        ``r`` only ``sensitivity * r + bias`` is learnt). The ``visual.*`` parameters follow
        :meth:`BistableCoherenceObserver.uninformed_parameters` on the visual-coherence trials,
        where the coherence log-odds terms and ``visual.mean_dwell_s`` are also informed by
        audio_direction trials with leftward or rightward visual motion (the hidden percept).

        Parameters and returns as :meth:`BistableCoherenceObserver.uninformed_parameters`.

        Examples
        --------
        A pre-run alone (visual-coherence trials) informs none of the auditory parameters:

        >>> trials = [ObserverTrial(orientation_deg=(-45, 45), visual_direction="left")]
        >>> rng = np.random.default_rng(1)
        >>> observer = AudioVisualDirectionObserver()
        >>> gaps = AudioVisualDirectionObserver.uninformed_parameters(
        ...     trials, [observer.simulate(t, rng) for t in trials],
        ...     ["visual_weight", "leftward_bias", "visual.coherence_bias"])
        >>> sorted(gaps)
        ['leftward_bias', 'visual_weight']
        """
        trials, responses = list(trials), list(responses)
        cls.prepare(trials, responses)  # checks the time lines
        free = list(free)
        visual = [n for n, t in enumerate(trials) if t.report == "visual_coherence"]
        audio = [trials[n] for n, t in enumerate(trials) if t.report == "audio_direction"]
        contextual = [t for t in audio if t.has_visual and _direction_sign(t.visual_direction)]
        moving = [t for t in audio if t.has_audio and np.any(_segment_rates(t) != 0)]
        rates = set()
        for trial in audio:
            rates |= ({round(float(r), 6) for r in _segment_rates(trial)} if trial.has_audio
                      else {0.0})
        count = f"(these data have {len(audio)} audio_direction trials"
        rules = {
            "visual_weight": (bool(contextual), "needs audio_direction trials with leftward or "
                                                f"rightward visual motion {count}, "
                                                f"{len(contextual)} of them with such motion)"),
            "ild_rate_sensitivity_s_per_db": (bool(moving), "needs audio_direction trials with "
                                                            f"moving sound {count})"),
            "reaction_s": (bool(moving), "needs audio_direction trials with moving sound "
                                         f"{count})"),
            "leftward_bias": (bool(audio), f"needs audio_direction trials {count})"),
            "uncertain_max": (bool(audio), f"needs audio_direction trials {count})"),
            "redecision_rate_hz": (bool(audio), f"needs audio_direction trials {count})"),
        }
        out = {name: text for name, (ok, text) in rules.items() if name in free and not ok}
        if ("leftward_bias" in free and "leftward_bias" not in out and len(rates) < 2
                and "ild_rate_sensitivity_s_per_db" in free
                and "ild_rate_sensitivity_s_per_db" not in out):
            out["leftward_bias"] = (
                "needs sound moving both leftward and rightward (or still) while "
                "ild_rate_sensitivity_s_per_db is free: with one ILD rate "
                f"({_values(rates, ' dB/s')}) the bias moves with the sensitivity")
        visual_data = _prepare_bistable([trials[n] for n in visual],
                                        [responses[n] for n in visual])
        out.update(_eta_gaps([trials[n] for n in visual] + contextual, free, "visual."))
        out.update(_bistable_gaps(visual_data, free, "visual.",
                                  dwell_elsewhere=bool(contextual)))
        return out


# --------------------------------------------------------------------------------------------
# Populations

#: Between-subject SD of each parameter on its unconstrained scale (log for positive
#: parameters, logit for probabilities). Chosen so that simulated groups spread like the
#: thesis's 11-15 subjects: individual most-ambiguous conditions differ (sec. 3.2.2), and the
#: group effects of Figs 3.1c and 3.4 stay visible.
_BISTABLE_POPULATION_SD = {
    "coherence_bias": 0.5, "separation_slope": 0.2, "asymmetry_slope": 0.2,
    "horizontal_bias": 0.3, "rightward_bias": 0.3, "mean_dwell_s": 0.3, "dwell_shape": 0.2,
    "uncertain_max": 0.5, "none_dwell_s": 0.3, "none_shape": 0.2, "audio_weight": 0.1,
}
_DIRECTION_POPULATION_SD = {
    "ild_rate_sensitivity_s_per_db": 0.3, "visual_weight": 0.5, "leftward_bias": 0.3,
    "reaction_s": 0.2, "uncertain_max": 0.5, "redecision_rate_hz": 0.3,
}


@dataclass(frozen=True)
class PopulationDistribution:
    """Independent normal distribution of subjects' parameters on the unconstrained scale.

    Parameters
    ----------
    mean : BistableCoherenceParams or AudioVisualDirectionParams
        The population-mean subject (its unconstrained vector is the normal's mean).
    sd : mapping of str to float
        Between-subject SD per flat parameter name (on the unconstrained scale, >= 0); names not
        given have SD 0 (fixed in the population).

    Examples
    --------
    >>> population = BistableCoherenceObserver.population()
    >>> subjects = population.draw(12, rng=7)
    >>> len(subjects), subjects[0] == population.draw(12, rng=7)[0]
    (12, True)
    """

    mean: Any
    sd: Mapping[str, float]

    def __post_init__(self) -> None:
        names = self.mean.names()
        unknown = set(self.sd) - set(names)
        if unknown:
            raise ConfigError(f"population sd names unknown parameters {sorted(unknown)}")
        for name, value in self.sd.items():
            check_range(f"sd[{name}]", value, low=0.0)

    @property
    def sd_vector(self) -> np.ndarray:
        """SDs in the order of ``mean.names()``."""
        return np.array([float(self.sd.get(n, 0.0)) for n in self.mean.names()])

    def draw(self, n: int, rng: int | np.random.Generator | None = None) -> list:
        """``n`` subjects' parameters, independently drawn.

        Parameters
        ----------
        n : int
            Number of subjects, >= 1.
        rng : int or numpy.random.Generator
            Seed or generator.
        """
        check_range("n", n, low=1)
        generator = _rng(rng)
        centre, spread = self.mean.to_unconstrained(), self.sd_vector
        draws = centre + spread * generator.standard_normal((int(n), centre.size))
        names, exact = self.mean.names(), self.mean.flat()
        out = []
        for row in draws:
            values = type(self.mean).from_unconstrained(row).flat()
            # parameters fixed in the population keep their value exactly (no exp(log x))
            values.update({k: exact[k] for k, s in zip(names, spread, strict=True) if s == 0})
            out.append(type(self.mean).from_flat(values))
        return out

    def logpdf(self, params: Any) -> float:
        """Log density of one subject's parameters on the unconstrained scale (fixed ones
        ignored)."""
        x, centre, spread = params.to_unconstrained(), self.mean.to_unconstrained(), self.sd_vector
        free = spread > 0
        z = (x[free] - centre[free]) / spread[free]
        return float(-0.5 * np.sum(z * z) - np.sum(np.log(spread[free]))
                     - 0.5 * free.sum() * math.log(2 * math.pi))


# --------------------------------------------------------------------------------------------
# The registry: one canonical name per observer
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ObserverKind:
    """A simulated observer as impep names it everywhere.

    Attributes
    ----------
    name : str
        The canonical name: the ``[simulation] observer`` of protocol files, the ``observer``
        column of ``participants.tsv``, the key of :data:`OBSERVER_KINDS`.
    observer : type
        The observer class.
    params : type
        Its parameter class.
    aliases : tuple of str
        Short names the command line also accepts (``impep fit observer --model``).
    """

    name: str
    observer: type
    params: type
    aliases: tuple[str, ...] = ()


#: Every simulated observer, by canonical name.
OBSERVER_KINDS: Mapping[str, ObserverKind] = {
    kind.name: kind for kind in (
        ObserverKind("bistable-coherence", BistableCoherenceObserver, BistableCoherenceParams,
                     aliases=("bistable",)),
        ObserverKind("audio-visual-direction", AudioVisualDirectionObserver,
                     AudioVisualDirectionParams, aliases=("audiovisual",)),
    )
}


def observer_kind(name_or_class: Any) -> ObserverKind:
    """The :class:`ObserverKind` of a canonical name, an alias, an observer class or instance.

    Raises
    ------
    ConfigError
        For a name or class that is not a registered observer (the message lists the names).

    Examples
    --------
    >>> observer_kind("audiovisual").name
    'audio-visual-direction'
    >>> observer_kind(BistableCoherenceObserver).aliases
    ('bistable',)
    >>> observer_kind("bistable-coherence") is observer_kind("bistable")
    True
    """
    for kind in OBSERVER_KINDS.values():
        if isinstance(name_or_class, str):
            if name_or_class == kind.name or name_or_class in kind.aliases:
                return kind
        else:
            cls = name_or_class if isinstance(name_or_class, type) else type(name_or_class)
            if issubclass(cls, kind.observer):
                return kind
    known = ", ".join(f"{k.name} (or {', '.join(k.aliases)})" for k in OBSERVER_KINDS.values())
    raise ConfigError(f"unknown observer {name_or_class!r}; known: {known}")
