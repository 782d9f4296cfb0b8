"""Stimulus features the observers respond to: orientation separation and asymmetry,
the panned ILD rate (eq. 3.1), audio-visual congruence, the coherence log-odds."""

from __future__ import annotations

import numpy as np

from impep.models.errors import ConfigError
from impep.models.observers.parameters import BistableCoherenceParams
from impep.models.observers.trials import MAX_MOTION_RATE_DB_S, ObserverTrial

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
