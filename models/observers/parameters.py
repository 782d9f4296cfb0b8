"""The observers' parameters: bounded, with their unconstrained transforms (log, logit)
and flat views for fitting."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, ClassVar

import numpy as np

from impep.models.errors import ConfigError, check_range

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

    >>> from impep.models.observers import ObserverTrial, coherence_log_odds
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
