"""``impep bench fit``: model-fitting costs (thesis sec. 3.2, ch. 5; issue "analysis").

* ``hierarchical fit 12 subjects``: the two-stage hierarchical emcee fit of the bistable
  observer (:func:`impep.analysis.fit.fit_observer`) to a simulated 12-subject study, run on a dask
  ``LocalCluster`` of 2 worker processes (ours) against the same fit run serially (the
  reference); the ratio is the parallel speed-up. Results are identical (same seeds).
* ``gaze_sequence_loglik``: one evaluation of :func:`impep.models.hierarchy.gaze_sequence_loglik`
  (jitted JAX) on a replay-sized problem against the same equations in NumPy (Beta
  log-densities of every level, log-softmax over cells, observed cells picked).
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy import special

from impep.reports.bench import BenchCase

__all__ = ["cases", "numpy_sequence_loglik"]


def numpy_sequence_loglik(params, U, Q, R, cells) -> float:
    """:func:`impep.models.hierarchy.gaze_sequence_loglik` written in NumPy (float64), the
    reference of the benchmark and of its accuracy metric."""
    clip = 1e-6

    def log_beta(x, dist):
        x = np.asarray(x, dtype=np.float64)
        a, b = float(dist.alpha), float(dist.beta)
        norm = 0.0 if (a == 1.0 and b == 1.0) else special.betaln(a, b)
        return ((a - 1) * np.log(np.clip(x, clip, 1 - clip))
                + (b - 1) * np.log(np.clip(1 - x, clip, 1 - clip)) - norm)

    total = log_beta(U, params.exploration) + log_beta(R, params.ior)
    for name, value in Q.items():
        total = total + log_beta(value, params.saliency[name])
    flat = total.reshape(total.shape[0], -1)
    log_softmax = flat - special.logsumexp(flat, axis=1, keepdims=True)
    return float(log_softmax[np.arange(flat.shape[0]), cells].sum())


def _study(n_subjects: int, seed: int):
    from impep.models.observers import BistableCoherenceObserver, ObserverTrial

    population = BistableCoherenceObserver.population()
    rng = np.random.default_rng(seed)
    trials = [ObserverTrial(orientation_deg=o, visual_direction=d)
              for o in [(-23, 45), (-45, 45), (-68, -45), (-90, 90)]
              for d in ("left", "right", "up")] * 2
    return {f"{k + 1:02d}": (trials, [BistableCoherenceObserver(p).simulate(t, rng)
                                      for t in trials])
            for k, p in enumerate(population.draw(n_subjects, rng=seed))}


def _fit_case(quick: bool) -> BenchCase:
    from impep.analysis.fit import default_priors, fit_observer
    from impep.models.observers import BistableCoherenceObserver

    data = _study(12, seed=1)
    names = ("coherence_bias", "horizontal_bias", "rightward_bias")
    priors = default_priors(BistableCoherenceObserver, names)
    steps = 150 if quick else 400
    options = dict(n_walkers=8, n_steps=steps, seed=7, population_steps=300 if quick else 1000,
                   n_predictive=0)

    last: dict[str, object] = {}

    def run(scheduler: str):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            last[scheduler] = fit_observer(BistableCoherenceObserver, data, priors,
                                           scheduler=scheduler, n_workers=2, **options)
        return last[scheduler]

    def metrics():
        serial = last.get("serial") or run("serial")
        parallel = last.get("local") or run("local")
        same = all(np.array_equal(serial.per_subject[s].samples,
                                  parallel.per_subject[s].samples) for s in data)
        return {"identical_to_serial": float(same),
                "mu_covered_of_3": float(serial.recovery(
                    BistableCoherenceObserver.population())["mu_covered"].sum())}

    return BenchCase(
        name=f"hierarchical fit 12 subjects ({steps} steps, 8 walkers, 3 params)",
        group="fit", run=lambda: run("local"), reference=lambda: run("serial"),
        reference_label="same fit, serial", unit_label="12-subject fit",
        warmup=lambda: None, metrics=metrics,
        notes="ours = dask LocalCluster, 2 worker processes (cluster start-up included); "
              "ratio = parallel speed-up",
        params={"subjects": 12, "trials_per_subject": 24, "n_steps": steps})


def _loglik_case(quick: bool) -> BenchCase:
    import jax

    from impep.analysis.gaze import random_maps, simulate_gaze_sequence
    from impep.models.bvm import BVMConfig
    from impep.models.hierarchy import HierarchyParams, gaze_sequence_loglik

    # a replay-sized grid: 5 distances, 6 x 6 deg over +-90 / +-45 deg (thesis maps are
    # N = 10, 1 x 2 deg over 360 x 180 deg; this keeps the benchmark in memory)
    cfg = (BVMConfig(n_distance=3, rho_min=0.5, rho_max=5.0, d_theta_deg=10.0, d_phi_deg=10.0,
                     theta_range_deg=(-90, 90), phi_range_deg=(-45, 45)) if quick else
           BVMConfig(n_distance=5, rho_min=0.5, rho_max=5.0, d_theta_deg=6.0, d_phi_deg=6.0,
                     theta_range_deg=(-90, 90), phi_range_deg=(-45, 45)))
    n_fixations = 50 if quick else 200
    params = HierarchyParams()
    U, Q = random_maps(cfg, n_fixations, 0)
    seq = simulate_gaze_sequence(params, cfg, U, Q, rng=1)
    args = (seq.U, seq.Q, seq.R, seq.cells)
    device_args = (jax.device_put(seq.U), {k: jax.device_put(v) for k, v in seq.Q.items()},
                   jax.device_put(seq.R))

    def ours():
        return gaze_sequence_loglik(params, *device_args, seq.cells).block_until_ready()

    def metrics():
        a = float(ours())
        b = numpy_sequence_loglik(params, *args)
        return {"abs_diff_nats": abs(a - b), "rel_diff": abs(a - b) / abs(b),
                "cells": float(np.prod(cfg.shape))}

    return BenchCase(
        name=f"gaze_sequence_loglik {n_fixations} fixations x {int(np.prod(cfg.shape))} cells",
        group="fit", run=ours, reference=lambda: numpy_sequence_loglik(params, *args),
        reference_label="NumPy, same equations (float64)", unit_label="evaluation",
        metrics=metrics, notes="jitted JAX float32 on the default device",
        params={"grid": list(cfg.shape), "fixations": n_fixations})


def cases(quick: bool) -> list[BenchCase]:
    """The ``fit`` benchmark cases (smaller problems with ``quick``)."""
    return [_loglik_case(quick), _fit_case(quick)]
