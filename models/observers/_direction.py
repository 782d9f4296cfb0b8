"""Kernels of the audio-visual direction observer: simulation and the discrete-time
hidden-percept likelihood (a two-state chain per trial)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from impep.models.observers.features import (
    _direction_sign,
    _eta,
    _segment_rates,
    _trial_features,
    coherence_log_odds,
    ild_rate,
)
from impep.models.observers.parameters import (
    AudioVisualDirectionParams,
    BistableCoherenceParams,
    _expit,
)
from impep.models.observers.trials import (
    _A,
    _B,
    _CODE,
    _N,
    _STATE_NAME,
    LAPSE_PROBABILITY,
    Interval,
    ObserverTrial,
    _merged,
    checked_intervals,
)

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
