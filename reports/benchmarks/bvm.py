"""``impep bench bvm``: the BVM filter step and active exploration beside plain NumPy.

Cases (``cases(quick)``):

* ``step (N, 360, 90)`` for N = 10 and 40 (the thesis's real-time map and the Fig. 2.19
  map): :func:`impep.models.bvm.step` after warm-up (compile time reported separately), beside
  :func:`reference_step`, a straightforward NumPy implementation of the same equations on
  the ``(N, T, P, 2, 7)`` joint layout. Metrics: the memory-bandwidth bound (the ~120 bytes
  per cell a step must move at least, divided by a copy bandwidth measured in the same run),
  the bytes our layout actually moves, and the largest difference between the two results.
* ``step_into`` (double-buffered, no fresh memory per step), and a step with an egomotion
  ``shift``.
* ``uncertainty_interest`` and ``gaze_target`` beside :func:`reference_interest`.

The NumPy references are also the oracles of ``tests/models/test_bvm.py`` and
``tests/models/test_exploration.py``.

Examples
--------
>>> from impep.models.bvm import BVMConfig, init_state, joint
>>> cfg = BVMConfig(n_distance=2, rho_min=1.0, rho_max=2.0, d_theta_deg=90, d_phi_deg=90)
>>> ll = np.zeros(cfg.shape, np.float32)
>>> out = reference_step(cfg, np.asarray(joint(init_state(cfg))), ll, ll)
>>> out.shape, bool(np.allclose(out, 1 / 14))
((2, 4, 2, 2, 7), True)
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import jax
import numpy as np

from impep.models.bvm import (
    EVIDENCE_CLIP_NATS,
    VELOCITY_FLOOR,
    VELOCITY_OFFSETS,
    BVMConfig,
    from_joint,
    init_state,
    joint,
    step,
    step_into,
)
from impep.models.exploration import FRONTIER_TOLERANCE, gaze_target, uncertainty_interest
from impep.reports.bench import BenchCase

__all__ = [
    "cases",
    "copy_bandwidth",
    "reference_interest",
    "reference_step",
    "MIN_BYTES_PER_CELL",
]

#: Bytes a filter step must move per cell at least, float32: read the 14 values of
#: P(O, V), write 14, read the two log-likelihoods.
MIN_BYTES_PER_CELL = (14 + 14 + 2) * 4


def reference_step(cfg: BVMConfig, probabilities: np.ndarray, loglik_occupied,
                   loglik_empty, shift=(0, 0)) -> np.ndarray:
    """One BVM filter step written directly from eqs 2.12-2.15, in NumPy.

    Same semantics as :func:`impep.models.bvm.step` (antecedent ``a = c - v_k``, uniform
    ``P(A)``, marginals of the antecedent, transition matrix ``T``, unknown prior beyond
    the borders, azimuth wrap, the same evidence clip and velocity floor), but on the
    ``(N, T, P, 2, 7)`` joint layout with ``np.roll`` / ``np.pad``, and with ``exp`` of the
    clipped log-likelihood difference.

    Parameters
    ----------
    cfg : BVMConfig
        Map geometry.
    probabilities : ndarray, shape ``cfg.shape + (2, 7)``
        Previous ``P(O, V)``.
    loglik_occupied, loglik_empty : array_like, shape ``cfg.shape``
        Summed sensor log-likelihoods.
    shift : pair of int
        Egomotion index shift applied to the previous state first.

    Returns
    -------
    ndarray, shape ``cfg.shape + (2, 7)``, float32
    """
    dtype = np.float32
    previous = _shift_joint(cfg, np.asarray(probabilities, dtype), shift)
    p_velocity = previous.sum(axis=-2)                      # P(V | a), shape + (7,)
    p_occupancy = previous.sum(axis=-1)                     # P(O' | a), shape + (2,)
    eps = cfg.epsilon
    transition = np.array([[1 - eps, eps], [eps, 1 - eps]], dtype)
    alpha = np.empty_like(previous)
    for k, offset in enumerate(VELOCITY_OFFSETS):
        velocity_k = _antecedent(cfg, p_velocity[..., k], offset, 1 / 7)
        velocity_k = np.maximum(velocity_k, dtype(VELOCITY_FLOOR))
        occupancy = [_antecedent(cfg, p_occupancy[..., o], offset, 0.5) for o in (0, 1)]
        for o in (0, 1):
            carried = occupancy[0] * transition[0, o] + occupancy[1] * transition[1, o]
            alpha[..., o, k] = velocity_k * carried / 7        # P(A) = 1/7
    d = np.clip(np.asarray(loglik_occupied, dtype) - np.asarray(loglik_empty, dtype),
                -EVIDENCE_CLIP_NATS, EVIDENCE_CLIP_NATS)
    likelihood_occupied = np.exp(np.minimum(d, 0))           # ratio 1 : exp(-d), no overflow
    likelihood_empty = np.exp(np.minimum(-d, 0))
    beta = alpha.copy()
    beta[..., 1, :] *= likelihood_occupied[..., None]
    beta[..., 0, :] *= likelihood_empty[..., None]
    return (beta / beta.sum(axis=(-2, -1), keepdims=True)).astype(dtype)


def reference_interest(cfg: BVMConfig, probabilities: np.ndarray,
                       tolerance: float = FRONTIER_TOLERANCE):
    """Eqs 4.1-4.3 in NumPy: entropy, gradient magnitude, frontier mask and ``U_C``.

    A cell is close-to-empty when ``P(O = 1) < 0.5 - tolerance``
    (:data:`impep.models.exploration.FRONTIER_TOLERANCE`).

    Returns
    -------
    entropy, magnitude, frontier, interest : ndarrays of ``cfg.shape``
    """
    p = np.asarray(probabilities, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = -np.where(p > 0, p * np.log(p), 0.0).sum(axis=(-2, -1))
    n, t, q = cfg.shape
    gradient = np.zeros(cfg.shape + (3,))
    gradient[1:, :, :, 0] = h[1:] - h[:-1]
    if cfg.wraps_azimuth:
        gradient[:, :, :, 1] = h - np.roll(h, 1, axis=1)
    else:
        gradient[:, 1:, :, 1] = h[:, 1:] - h[:, :-1]
    gradient[:, :, 1:, 2] = h[:, :, 1:] - h[:, :, :-1]
    magnitude = np.sqrt((gradient ** 2).sum(axis=-1))
    occupancy = p[..., 1, :].sum(axis=-1)
    mask = np.zeros(cfg.shape, bool)
    for i in range(t):
        for j in range(q):
            occupied = np.nonzero(occupancy[:, i, j] >= 0.5 - tolerance)[0]
            last_free = occupied[0] - 1 if occupied.size else n - 1
            if last_free >= 0:
                mask[last_free, i, j] = True
    largest = magnitude[mask].max() if mask.any() else 0.0
    interest = np.zeros(cfg.shape)
    if largest > 0:
        interest[mask] = (1 - occupancy[mask]) * magnitude[mask] / largest
    return h, magnitude, mask, interest


def copy_bandwidth(n_bytes: int = 1 << 27, repeats: int = 5) -> float:
    """Memory copy bandwidth of this machine in bytes/s (read + write counted), now.

    Copies between two preallocated buffers (no page faults) with one NumPy copy per core
    on disjoint halves; the best of ``repeats``.
    """
    n = n_bytes // 4
    source = np.ones(n, np.float32)
    target = np.empty_like(source)
    workers = 2
    bounds = np.linspace(0, n, workers + 1).astype(int)

    def part(w):
        np.copyto(target[bounds[w]:bounds[w + 1]], source[bounds[w]:bounds[w + 1]])

    best = float("inf")
    with ThreadPoolExecutor(workers) as pool:
        for _ in range(repeats):
            t0 = time.perf_counter()
            list(pool.map(part, range(workers)))
            best = min(best, time.perf_counter() - t0)
    return 2 * source.nbytes / best


def cases(quick: bool) -> list[BenchCase]:
    """The ``impep bench bvm`` cases (see the module docstring)."""
    sizes = [10] if quick else [10, 40]
    out: list[BenchCase] = []
    for n in sizes:
        out.extend(_step_cases(n, with_variants=(n == 10) or not quick))
    out.extend(_exploration_cases(10))
    return out


# ------------------------------------------------------------------------------ helpers
def _antecedent(cfg: BVMConfig, grid: np.ndarray, offset, fill: float) -> np.ndarray:
    """``grid`` read at ``c - offset`` for every cell; ``fill`` beyond a non-wrapping edge."""
    out = grid
    for axis, d in enumerate(offset):
        if d == 0:
            continue
        if axis == 1 and cfg.wraps_azimuth:
            out = np.roll(out, d, axis=axis)
            continue
        width = [(0, 0)] * 3
        width[axis] = (1, 0) if d > 0 else (0, 1)
        padded = np.pad(out, width, constant_values=fill)
        index = [slice(None)] * 3
        index[axis] = slice(0, -1) if d > 0 else slice(1, None)
        out = padded[tuple(index)]
    return out


def _shift_joint(cfg: BVMConfig, probabilities: np.ndarray, shift) -> np.ndarray:
    d_i, d_j = (int(v) for v in shift)
    if d_i == 0 and d_j == 0:
        return probabilities
    _, t, p = cfg.shape
    out = np.full_like(probabilities, 1 / 14)
    for i in range(t):
        source_i = (i - d_i) % t if cfg.wraps_azimuth else i - d_i
        if not 0 <= source_i < t:
            continue
        low, high = max(0, d_j), min(p, p + d_j)
        if low < high:
            out[:, i, low:high] = probabilities[:, source_i, low - d_j:high - d_j]
    return out


def _cpu_seconds(fn, calls: int) -> float:
    """Process CPU time (all threads, user + system) per call of ``fn``: on a shared machine
    a steadier measure of the work than wall time."""
    start = time.process_time()
    for _ in range(calls):
        fn()
    return (time.process_time() - start) / calls


def _map_config(n: int) -> BVMConfig:
    # the Fig. 2.19 map has N = 40 over 1-11 m; N = 10 is the thesis's real-time map
    return BVMConfig(n_distance=n, rho_min=1.0, rho_max=11.0, d_theta_deg=1, d_phi_deg=2)


def _inputs(cfg: BVMConfig, seed: int = 0):
    """A non-trivial state (random joint distributions) and one step's log-likelihoods.

    Built without calling :func:`impep.models.bvm.step`, so that the first timed call of each case
    is the one that compiles (reported as ``compile_s``).
    """
    rng = np.random.default_rng(seed)
    probabilities = rng.gamma(0.5, size=cfg.shape + (2, 7)).astype(np.float32)
    state = from_joint(cfg, probabilities)
    l1 = rng.normal(0.0, 1.0, cfg.shape).astype(np.float32)
    l0 = rng.normal(0.0, 1.0, cfg.shape).astype(np.float32)
    return state, l1, l0


def _layout_bytes(cfg: BVMConfig) -> int:
    """Bytes our step moves if every plane is read once per pass: the two log-likelihood
    maps, then (in ghost-plane sizes) the likelihood-ratio plane written (1), the normaliser
    pass (7 velocity + occupancy + ratio read, 1 written: 10) and the two output passes
    (10 read each, 8 + 7 written: 35)."""
    n, t, p = cfg.shape
    plane = (t + 2) * (n + 1) * (p + 1) * 4
    return 2 * n * t * p * 4 + plane * (1 + 10 + 35)


def _step_cases(n: int, with_variants: bool) -> list[BenchCase]:
    cfg = _map_config(n)
    state, l1, l0 = _inputs(cfg)
    l1_device, l0_device = jax.device_put(l1), jax.device_put(l0)
    previous = np.asarray(joint(state))
    params = {"shape": list(cfg.shape), "cells": cfg.n_cells, "seed": 0, "epsilon": cfg.epsilon}
    label = "NumPy, same equations"

    def run():
        jax.block_until_ready(step(cfg, state, l1_device, l0_device))

    def reference():
        reference_step(cfg, previous, l1, l0)

    def metrics():
        bandwidth = copy_bandwidth()
        minimum = MIN_BYTES_PER_CELL * cfg.n_cells
        ours = np.asarray(joint(step(cfg, state, l1_device, l0_device)))
        return {
            "cpu_ms_per_step": 1e3 * _cpu_seconds(run, 5),
            "copy_gb_s": bandwidth / 1e9,
            "bytes_per_step_min": float(minimum),
            "bandwidth_bound_ms": 1e3 * minimum / bandwidth,
            "layout_bytes_per_step": float(_layout_bytes(cfg)),
            "layout_bound_ms": 1e3 * _layout_bytes(cfg) / bandwidth,
            "max_abs_diff_vs_numpy": float(np.abs(ours - reference_step(cfg, previous, l1,
                                                                          l0)).max()),
        }

    target = 8.0 if n == 10 else 40.0
    stretch = 5.0 if n == 10 else 20.0
    out = [BenchCase(
        name=f"step {cfg.shape}", group="bvm", run=run, reference=reference,
        reference_label=label, unit_label="step", metrics=metrics, target_ms=target,
        notes=f"impep.models.bvm.step, fresh output buffers each call; stretch target {stretch} ms",
        params=params,
    )]
    if not with_variants:
        return out

    # own copies: step_into donates (deletes) the buffers it is given as scratch
    buffers = {"state": jax.tree_util.tree_map(jax.numpy.copy, state),
               "scratch": init_state(cfg)}

    def run_into():
        new = step_into(cfg, buffers["state"], buffers["scratch"], l1_device, l0_device)
        buffers["scratch"], buffers["state"] = buffers["state"], new
        jax.block_until_ready(new)

    out.append(BenchCase(
        name=f"step_into {cfg.shape}", group="bvm", run=run_into, reference=reference,
        reference_label=label, unit_label="step", target_ms=target,
        metrics=lambda: {"cpu_ms_per_step": 1e3 * _cpu_seconds(run_into, 5)},
        notes="double-buffered: the spent state's memory is donated to the result",
        params=params,
    ))

    def run_shifted():
        jax.block_until_ready(step(cfg, state, l1_device, l0_device, shift=(3, -1)))

    def reference_shifted():
        reference_step(cfg, previous, l1, l0, shift=(3, -1))

    out.append(BenchCase(
        name=f"step shift=(3,-1) {cfg.shape}", group="bvm", run=run_shifted,
        reference=reference_shifted, reference_label=label, unit_label="step",
        notes="egomotion index shift of the previous state, then the step",
        params=params | {"shift": [3, -1]},
    ))
    return out


def _exploration_cases(n: int) -> list[BenchCase]:
    cfg = _map_config(n)
    state, _, _ = _inputs(cfg, seed=1)
    probabilities = np.asarray(joint(state))
    params = {"shape": list(cfg.shape), "seed": 1}

    def run_interest():
        jax.block_until_ready(uncertainty_interest(cfg, state))

    def run_gaze():
        jax.block_until_ready(gaze_target(cfg, state, (0.0, 0.0)))

    def reference():
        reference_interest(cfg, probabilities)

    def metrics():
        ours = np.asarray(uncertainty_interest(cfg, state))
        return {"max_abs_diff_vs_numpy": float(np.abs(
            ours - reference_interest(cfg, probabilities)[3]).max())}

    return [
        BenchCase(name=f"uncertainty_interest {cfg.shape}", group="bvm", run=run_interest,
                  reference=reference, reference_label="NumPy eqs 4.1-4.3", unit_label="map",
                  metrics=metrics, notes="entropy, gradient, frontier and U_C", params=params),
        BenchCase(name=f"gaze_target {cfg.shape}", group="bvm", run=run_gaze,
                  reference=reference, reference_label="NumPy eqs 4.1-4.3 (U_C only)",
                  unit_label="map", notes="U_C, argmax and heading tie-break",
                  params=params),
    ]

