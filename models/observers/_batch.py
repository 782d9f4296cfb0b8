"""Batched likelihoods: one call for many parameter vectors (the walkers of an emcee
ensemble), equal to the one-vector kernels."""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import numpy as np

from impep.models.errors import ConfigError
from impep.models.observers._bistable import _bistable_terms, _BistableData
from impep.models.observers._direction import _DirectionData
from impep.models.observers.features import _eta, ild_rate
from impep.models.observers.parameters import BistableCoherenceParams, _expit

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
