"""Kernels of the bistable coherence observer: simulation (an alternating renewal of
gamma dwells), the interval likelihood, and which parameters a design informs."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from impep.models.errors import ConfigError
from impep.models.observers.features import _eta, _trial_features
from impep.models.observers.parameters import BistableCoherenceParams, _expit, _log_expit
from impep.models.observers.trials import (
    _A,
    _B,
    _CODE,
    _N,
    _STATE_NAME,
    INITIAL_PERCEPT_PROBABILITY,
    Interval,
    ObserverTrial,
    _merged,
    checked_intervals,
)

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
