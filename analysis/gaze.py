"""Hierarchy weights from eye-tracking logs (thesis ch. 5 and sec. 6.2.1).

Sec. 6.2.1 proposes to learn "the switching/weighing of these strategies" -- active
exploration (``pi_A``), automatic orienting by saliency (``pi_B``) and inhibition of return
(``pi_C``) -- from people's free viewing of virtual scenes with a head-mounted display, eye and
head tracking (Fig. 6.1). The chain here:

1. :func:`detect_fixations` (:mod:`impep.analysis.fixations`) -- fixations and saccades from
   BIDS eye-tracking samples (I-VT velocity threshold, or REMoDNaV);
2. :func:`gaze_directions` (:mod:`impep.analysis.fixations`) / :func:`fixation_cells`
   (:mod:`impep.analysis.sequences`) -- each fixation's screen position through the display
   geometry and the head orientation into a direction of the egocentric frame, and with the
   fixated depth into a cell of the log-spherical BVM grid;
3. :func:`replay_maps` (:mod:`impep.analysis.replay`) -- the same stimuli re-rendered along the
   subject's own head trajectory and run through :func:`impep.models.perception.perceive` (the
   pipeline the robot runs) for the ``U_C``, ``Q_C^i`` and ``R_C`` maps in force at each
   fixation;
4. :func:`fit_hierarchy` (here) -- emcee over the Beta parameters of
   :class:`impep.models.hierarchy.HierarchyParams` with the likelihood
   :func:`impep.models.hierarchy.gaze_sequence_loglik` (model ``"weighting"``: the product of
   eq. 5.5) or a switching mixture (model ``"switching"``: at each fixation one behaviour is
   picked, with probabilities ``w``, and the fixation drawn from that behaviour's own
   normalised map);
5. fixation-prediction scores of the fitted posterior maps: :mod:`impep.analysis.saliency`.

This module holds the likelihoods and the fit, and re-exports every name of the chain, so that
``impep.analysis.gaze.detect_fixations`` and the others stay importable from here.

The choice model is the normalised posterior: a person fixates cell ``C`` with probability
``P([G^t = C] | ...)`` (eq. 5.5 normalised over cells), the stochastic counterpart of the
robot's argmax -- what :func:`impep.models.hierarchy.gaze_sequence_loglik` computes. Because the
softmax over cells cancels each Beta's normaliser, only ``alpha - 1`` and ``beta - 1`` of each
level are identified by fixations; a Beta with ``beta`` near 0 (auditory, Fig. 5.7) is told
from ``beta = 0.1`` but barely from ``beta = 0.001``, which the credible intervals show.

Examples
--------
>>> from impep.analysis import gaze, fixations
>>> gaze.detect_fixations is fixations.detect_fixations  # the chain's names, re-exported
True
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from scipy import stats

from impep.analysis.fixations import (
    FIXATION_COLUMNS,
    ScreenGeometry,
    detect_fixations,
    gaze_directions,
)
from impep.analysis.mcmc import ConvergenceWarning, ParameterSpace, Posterior, sample
from impep.analysis.parallel import map_jobs, resolve_scheduler
from impep.analysis.replay import (
    FreeViewingRun,
    ReplayOptions,
    dataset_sequences,
    free_viewing_runs,
    map_cell,
    replay_camera,
    replay_config,
    replay_maps,
    replay_measurements,
    replay_run,
)
from impep.analysis.sequences import (
    GazeSequence,
    concatenate,
    fixation_cells,
    fixation_targets,
    load_sequences,
    random_maps,
    save_sequences,
    sequence_path,
    simulate_gaze_sequence,
)
from impep.models.errors import ConfigError
from impep.models.hierarchy import (
    HierarchyParams,
    beta_log_density,
    gaze_log_posterior,
    gaze_sequence_loglik,
    level_log_densities,
)

__all__ = [
    "FIXATION_COLUMNS",
    "FreeViewingRun",
    "GazeSequence",
    "HierarchyFit",
    "ReplayOptions",
    "ScreenGeometry",
    "concatenate",
    "dataset_sequences",
    "default_hierarchy_priors",
    "detect_fixations",
    "fit_hierarchy",
    "fixation_cells",
    "fixation_targets",
    "free_viewing_runs",
    "gaze_directions",
    "AT_CAP_SHARE",
    "informative_levels",
    "levels_at_cap",
    "load_sequences",
    "map_cell",
    "posterior_maps",
    "random_maps",
    "replay_camera",
    "replay_config",
    "replay_maps",
    "replay_measurements",
    "replay_run",
    "save_sequences",
    "sequence_path",
    "simulate_gaze_sequence",
    "switching_loglik",
]


# ------------------------------------------------------------------------- likelihoods
def _level_names(base: HierarchyParams, data: GazeSequence) -> tuple[str, ...]:
    return ("exploration", *[n for n in base.saliency if n in data.Q], "ior")


def _switch_terms(params: HierarchyParams, U, Q, R, cells, names):
    """``log softmax_c(level_k)[c_t]`` for every level ``k`` and fixation ``t``: ``(K, T)``."""
    def one(U_t, Q_t, R_t, c):
        levels = level_log_densities(params, U_t, Q_t, R_t)
        return jnp.stack([jax.nn.log_softmax(levels[n].ravel())[c] for n in names])

    return jax.vmap(one)(U, Q, R, cells).T


def switching_loglik(params: HierarchyParams, weights, data: GazeSequence,
                     levels: Sequence[str] | None = None, *, pointwise: bool = False):
    """Log-likelihood of fixations under the switching mixture.

    ``log p(c_t) = log sum_k w_k softmax(log P(X_k | [G = C]))[c_t]``: at each fixation one
    behaviour ``k`` (a level of the hierarchy) is picked with probability ``w_k`` and the
    fixation drawn from that level's own normalised map -- the alternative to weighting all
    levels in one product (eq. 5.5) that sec. 6.2.1's "switching/weighing" asks to test.

    Parameters
    ----------
    params : HierarchyParams
        Beta parameters of each level.
    weights : array, shape ``(K,)``
        Behaviour probabilities (summing to 1) in the order of ``levels``.
    data : GazeSequence
    levels : sequence of str or None
        Behaviours (default: exploration, each saliency property with a map, IoR).
    pointwise : bool
        Return the per-fixation values.
    """
    names = tuple(_level_names(params, data) if levels is None else levels)
    terms = _switch_terms(params, jnp.asarray(data.U), {k: jnp.asarray(v) for k, v in
                                                         data.Q.items()},
                          jnp.asarray(data.R), jnp.asarray(data.cells), names)
    log_w = jnp.log(jnp.asarray(weights, dtype=jnp.float32))[:, None]
    values = jax.scipy.special.logsumexp(terms + log_w, axis=0)
    return values if pointwise else jnp.sum(values)


def _weighting_pointwise(params: HierarchyParams, U, Q, R, cells):
    def one(U_t, Q_t, R_t, c):
        return jax.nn.log_softmax(gaze_log_posterior(params, U_t, Q_t, R_t).ravel())[c]

    return jax.vmap(one)(U, Q, R, cells)


def informative_levels(sequences: Sequence[GazeSequence] | GazeSequence,
                       base: HierarchyParams | None = None) -> tuple[str, ...]:
    """The levels whose maps vary between cells at one fixation at least.

    ``U`` for exploration, each ``Q`` for its saliency property, ``R`` for inhibition of
    return (constant before a sequence's first fixation), in the order of the hierarchy.
    """
    sequences = [sequences] if isinstance(sequences, GazeSequence) else list(sequences)
    base = HierarchyParams() if base is None else base
    for name in sequences[0].Q:
        if name not in base.saliency:
            base = base.with_saliency(name, 1.0, 1.0)

    def varies(maps: np.ndarray) -> bool:
        flat = maps.reshape(maps.shape[0], -1)
        return bool(np.any(flat.max(axis=1) > flat.min(axis=1)))

    out = []
    for name in _level_names(base, sequences[0]):
        if name == "exploration":
            maps = [s.U for s in sequences]
        elif name == "ior":
            maps = [s.R for s in sequences]
        else:
            maps = [s.Q[name] for s in sequences]
        if any(varies(m) for m in maps):
            out.append(name)
    return tuple(out)


def _parameter_names(levels: Sequence[str], model: str) -> tuple[str, ...]:
    names = [f"{p}[{level}]" for level in levels for p in ("alpha", "beta")]
    if model == "switching":
        names += [f"weight[{level}]" for level in levels]
    return tuple(names)


def default_hierarchy_priors(levels: Sequence[str], model: str = "weighting") -> dict[str, Any]:
    """Priors of :func:`fit_hierarchy`.

    ``LogNormal(0, 2)`` on each alpha and beta (95 % in [0.02, 50]; the auditory beta of
    Fig. 5.7, 0.01, is 2.3 SD below the median), and for the switching model ``Gamma(1, 1)``
    on unnormalised weights, so that the normalised weights are ``Dirichlet(1, ..., 1)`` (the
    gamma representation of the Dirichlet; the redundant total scale keeps its Gamma(K, 1)
    prior).
    """
    priors: dict[str, Any] = {}
    for level in levels:
        priors[f"alpha[{level}]"] = stats.lognorm(s=2.0, scale=1.0)
        priors[f"beta[{level}]"] = stats.lognorm(s=2.0, scale=1.0)
    if model == "switching":
        for level in levels:
            priors[f"weight[{level}]"] = stats.gamma(1.0)
    return priors


@dataclass(frozen=True, eq=False)
class _HierarchyJob:
    data: GazeSequence
    base: HierarchyParams
    levels: tuple[str, ...]
    model: str
    space: ParameterSpace
    n_walkers: int
    n_steps: int
    burn: int | None
    seed: int
    pointwise: bool
    chunk: int
    pointwise_draws: int


def _loglik_functions(job: _HierarchyJob):
    data, base, levels = job.data, job.base, job.levels
    arrays = (jnp.asarray(data.U), {k: jnp.asarray(v) for k, v in data.Q.items()},
              jnp.asarray(data.R), jnp.asarray(data.cells))
    n_beta = 2 * len(levels)
    behaviours = _level_names(base, data) if job.model == "switching" else None
    if behaviours is not None and set(levels) != set(behaviours):
        raise ConfigError(f"the switching model needs every behaviour free: levels must be "
                          f"{list(behaviours)}, got {list(levels)}")

    def params_of(row):
        return base.from_vector(row[:n_beta], levels)

    # The maps are arguments, not closure constants: XLA would otherwise constant-fold
    # through them at compile time, which costs seconds per compile.
    if job.model == "weighting":
        def total(row, U, Q, R, cells):
            return gaze_sequence_loglik(params_of(row), U, Q, R, data.cells)

        def pointwise(row, U, Q, R, cells):
            return _weighting_pointwise(params_of(row), U, Q, R, cells)
    else:
        order = jnp.asarray([levels.index(n) for n in behaviours])

        def pointwise(row, U, Q, R, cells):
            w = row[n_beta:][order]
            terms = _switch_terms(params_of(row), U, Q, R, cells, behaviours)
            return jax.scipy.special.logsumexp(terms + jnp.log(w / jnp.sum(w))[:, None],
                                               axis=0)

        def total(row, U, Q, R, cells):
            return jnp.sum(pointwise(row, U, Q, R, cells))

    rows_only = (0, None, None, None, None)
    batched_total = jax.jit(jax.vmap(total, in_axes=rows_only))
    batched_pointwise = jax.jit(jax.vmap(pointwise, in_axes=rows_only))
    single = jax.jit(total)
    width = max(1, job.n_walkers // 2)  # emcee's half-ensemble: one compiled batch shape

    def padded(fn, theta: np.ndarray, size: int) -> np.ndarray:
        theta = np.atleast_2d(np.asarray(theta, dtype=np.float32))
        n = theta.shape[0]
        rows = -(-n // size) * size
        full = np.concatenate([theta, np.repeat(theta[-1:], rows - n, axis=0)])
        parts = [np.asarray(fn(jnp.asarray(full[i:i + size]), *arrays), dtype=float)
                 for i in range(0, rows, size)]
        return np.concatenate(parts)[:n]

    def loglik(theta: np.ndarray) -> np.ndarray:
        out = padded(batched_total, theta, width)
        return np.where(np.isfinite(out), out, -np.inf)

    def loglik_pointwise(theta: np.ndarray) -> np.ndarray:
        return padded(batched_pointwise, theta, job.chunk)

    def loglik_one(row: np.ndarray) -> float:
        value = float(single(jnp.asarray(row, dtype=jnp.float32), *arrays))
        return value if math.isfinite(value) else -math.inf

    return loglik, loglik_pointwise, loglik_one


def _fit_hierarchy_job(job: _HierarchyJob) -> Posterior:
    loglik, pointwise, loglik_one = _loglik_functions(job)
    start = [float(getattr(job.base.level(n), p)) for n in job.levels for p in ("alpha", "beta")]
    if job.model == "switching":
        start += [1.0] * len(job.levels)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always", ConvergenceWarning)
        return sample(loglik, job.space, n_walkers=job.n_walkers, n_steps=job.n_steps,
                      burn=job.burn, seed=job.seed, vectorize=True, start=start,
                      pointwise=pointwise if job.pointwise else None,
                      max_pointwise_draws=job.pointwise_draws, log_likelihood_one=loglik_one)


@dataclass(eq=False)
class HierarchyFit:
    """Result of :func:`fit_hierarchy`.

    Attributes
    ----------
    model : str
        ``"weighting"`` or ``"switching"``.
    levels : tuple of str
        Levels whose Beta parameters were fitted.
    base : HierarchyParams
        Values of the levels not fitted.
    posteriors : dict of str to Posterior
        One posterior per fitted group: ``"all"`` for a pooled fit, one per subject with
        ``by_subject``. Each ``inference_data`` has a ``log_likelihood`` group (one value per
        fixation) when fitted with ``pointwise=True``.
    n_fixations : dict of str to int
    seed : int
    scheduler : str
    """

    model: str
    levels: tuple[str, ...]
    base: HierarchyParams
    posteriors: dict[str, Posterior]
    n_fixations: dict[str, int]
    seed: int
    scheduler: str
    warnings: list[str] = field(default_factory=list)

    def params(self, group: str | None = None) -> HierarchyParams:
        """Posterior-mean parameters of ``group`` (the only group by default)."""
        posterior = self._posterior(group)
        mean = posterior.mean()
        vector = [mean[f"{p}[{n}]"] for n in self.levels for p in ("alpha", "beta")]
        return self.base.from_vector(vector, self.levels)

    def weights(self, group: str | None = None) -> dict[str, float]:
        """Posterior-mean behaviour probabilities (switching model)."""
        if self.model != "switching":
            raise ConfigError("behaviour weights exist only for the switching model")
        flat = self._posterior(group)
        columns = np.column_stack([flat.column(f"weight[{n}]") for n in self.levels])
        normalised = columns / columns.sum(axis=1, keepdims=True)
        return dict(zip(self.levels, normalised.mean(axis=0).tolist(), strict=True))

    def _posterior(self, group: str | None) -> Posterior:
        if group is None:
            if len(self.posteriors) != 1:
                raise ConfigError(f"name a group: one of {sorted(self.posteriors)}")
            return next(iter(self.posteriors.values()))
        if group not in self.posteriors:
            raise ConfigError(f"unknown group {group!r}; known: {sorted(self.posteriors)}")
        return self.posteriors[group]

    def summary(self, prob: float = 0.9) -> pd.DataFrame:
        """Per group and parameter: mean, SD, interval, ESS, R-hat, tau."""
        tables = []
        for group, posterior in self.posteriors.items():
            table = posterior.summary(prob).reset_index()
            table.insert(0, "group", group)
            tables.append(table)
        return pd.concat(tables, ignore_index=True)


def _as_sequences(data: Any) -> list[GazeSequence]:
    if isinstance(data, GazeSequence):
        return [data]
    if isinstance(data, Sequence) and data and all(isinstance(s, GazeSequence) for s in data):
        return list(data)
    if hasattr(data, "gaze_sequences"):
        return list(data.gaze_sequences())
    if hasattr(data, "viewing") and hasattr(data, "head"):  # a loaded BIDS dataset
        return dataset_sequences(data)
    raise ConfigError("fit_hierarchy needs GazeSequence items (maps and fixated cells) or a "
                      "loaded free-viewing dataset (analysis.load.load_dataset), replayed by "
                      "dataset_sequences")


def fit_hierarchy(data: Any, levels: Sequence[str] | None = None,
                  priors: Mapping[str, Any] | None = None, *,
                  base: HierarchyParams | None = None, model: str = "weighting",
                  n_walkers: int | None = None, n_steps: int = 1500,
                  burn: int | None = None, seed: int = 0, by_subject: bool = False,
                  scheduler: str | None = "serial",
                  n_workers: int | None = None, pointwise: bool = True, chunk: int = 64,
                  pointwise_draws: int = 1000,
                  progress: Callable[[int, int], None] | None = None) -> HierarchyFit:
    """emcee over the Beta parameters of the hierarchy from observed fixation sequences.

    Parameters
    ----------
    data : GazeSequence, sequence of GazeSequence, or a dataset with ``gaze_sequences()``
        Maps before each fixation and the fixated cells.
    levels : sequence of str or None
        Levels to fit (``"exploration"``, saliency names, ``"ior"``); default every level
        whose maps vary between cells at some fixation (:func:`informative_levels`; a map
        constant over the cells adds the same log-density to every cell, which the
        normalisation over cells cancels, so its Beta parameters would only return their
        prior -- e.g. a face map when no face was ever detected). Levels not fitted keep
        their value in ``base``; those left out are named in ``warnings``.
    priors : mapping or None
        Priors on ``alpha[level]``, ``beta[level]`` (and ``weight[level]`` for switching), as
        frozen scipy.stats distributions on (0, inf); default
        :func:`default_hierarchy_priors`.
    base : HierarchyParams or None
        Parameters of the levels not fitted, and the starting point (default: the Fig. 5.7
        baseline ``HierarchyParams()``). Saliency properties in the data but not in ``base``
        are added at Beta(1, 1).
    model : {"weighting", "switching"}
        The product of eq. 5.5 (:func:`impep.models.hierarchy.gaze_sequence_loglik`) or the
        switching mixture (:func:`switching_loglik`).
    n_walkers : int or None
        Ensemble size (default ``max(16, 2 p + 2)`` for ``p`` parameters).
    n_steps, burn, seed
        emcee settings; the seed is written into the result (group ``n`` uses child ``n`` of
        ``SeedSequence(seed)``).
    by_subject : bool
        Fit each subject's sequences separately (for random-effects model comparison).
    scheduler : str or None
        How per-subject fits run (:func:`impep.analysis.parallel.map_jobs`).
    pointwise : bool
        Store per-fixation log-likelihoods (for PSIS-LOO / WAIC in :mod:`impep.analysis.compare`).
    chunk : int
        Posterior draws per vectorised pointwise evaluation (memory bound).
    pointwise_draws : int
        Posterior draws (evenly thinned) on which the per-fixation log-likelihoods are kept.

    Returns
    -------
    HierarchyFit
    """
    if model not in ("weighting", "switching"):
        raise ConfigError(f"model must be 'weighting' or 'switching', got {model!r}")
    sequences = _as_sequences(data)
    base = HierarchyParams() if base is None else base
    for name in sequences[0].Q:
        if name not in base.saliency:
            base = base.with_saliency(name, 1.0, 1.0)
    available = _level_names(base, sequences[0])
    constant = [n for n in available if n not in informative_levels(sequences, base)]
    levels = tuple([n for n in available if n not in constant] if levels is None else levels)
    for name in levels:
        if name not in available:
            raise ConfigError(f"level {name!r} has no data to fit; available: {list(available)}")
    if not levels:
        raise ConfigError(f"no level has maps that vary between cells (constant: {constant})")
    priors = default_hierarchy_priors(levels, model) if priors is None else dict(priors)
    names = _parameter_names(levels, model)
    if set(priors) != set(names):
        raise ConfigError(f"priors must be given for exactly {list(names)}, got {sorted(priors)}")
    space = ParameterSpace.from_priors({n: priors[n] for n in names})
    if n_walkers is None:
        n_walkers = max(16, 2 * space.n_params + 2)
    for name, (_, low, high) in zip(space.names, space.transforms, strict=True):
        if low < 0 or not math.isinf(high):
            raise ConfigError(f"prior of {name} must live on (0, inf), got support "
                              f"({low}, {high})")
    if by_subject:
        groups: dict[str, list[GazeSequence]] = {}
        for s in sequences:
            groups.setdefault(s.subject or "all", []).append(s)
    else:
        groups = {"all": sequences}
    children = np.random.SeedSequence(seed).spawn(len(groups))
    jobs = [_HierarchyJob(concatenate(items), base, levels, model, space, n_walkers, n_steps,
                          burn, int(child.generate_state(1)[0]), pointwise, chunk,
                          pointwise_draws)
            for items, child in zip(groups.values(), children, strict=True)]
    how = resolve_scheduler(scheduler, len(jobs))
    posteriors = map_jobs(_fit_hierarchy_job, jobs, scheduler=how, n_workers=n_workers,
                          progress=progress)
    labels = list(groups)
    messages = [f"{g}: {m}" for g, p in zip(labels, posteriors, strict=True) for m in p.warnings]
    left_out = [n for n in constant if n not in levels]
    if left_out:
        messages.append(f"levels left out because their maps are constant over the cells at "
                        f"every fixation (no information about their Beta parameters): "
                        f"{', '.join(left_out)}")
    return HierarchyFit(model, levels, base, dict(zip(labels, posteriors, strict=True)),
                        {g: j.data.n_fixations for g, j in zip(labels, jobs, strict=True)},
                        int(seed), how, messages)


#: A fitted level is reported as sitting at its cap when at least this share of the fixated
#: cells has its value at the level's clip, where its Beta density is capped.
AT_CAP_SHARE = 0.5


def levels_at_cap(fit: HierarchyFit, data: Any, group: str | None = None
                  ) -> dict[str, dict[str, Any]]:
    """Which fitted levels sit at their cap (:meth:`HierarchyParams.cap_nats`).

    Each level's variable is clipped to ``[clip, 1 - clip]`` before its Beta density
    (:attr:`impep.models.hierarchy.HierarchyParams.clip`). Where the fixated cells' values sit
    at the clip on the side where the fitted density is largest (``Q = 1`` for a saliency
    level with ``beta < 1``, ``R`` beyond the IoR's reach), the likelihood sees only the capped
    value: the level's pull there is set by the clip, not by the data, and its fitted
    parameters are shaped by that cap.

    Parameters
    ----------
    fit : HierarchyFit
    data : as for :func:`fit_hierarchy`
        The sequences the fit was made on.
    group : str or None
        The posterior group (the only one by default).

    Returns
    -------
    dict of level name to dict
        ``cap_nats`` (at the posterior-mean parameters), ``clip``, ``share`` (of fixations
        whose fixated cell is at the capped clip) and ``at_cap`` (``share >=``
        :data:`AT_CAP_SHARE`).
    """
    params = fit.params(group)
    data = concatenate(_as_sequences(data))
    values_of = {"exploration": data.U, "ior": data.R, **dict(data.Q)}
    out: dict[str, dict[str, Any]] = {}
    for name in fit.levels:
        if name not in values_of:
            continue
        dist, clip = params.level(name), params.clip_of(name)
        cap = params.cap_nats(name)
        fixated = np.asarray(values_of[name]).reshape(data.n_fixations, -1)[
            np.arange(data.n_fixations), np.asarray(data.cells)]
        low = np.asarray(beta_log_density(0.0, dist, clip), dtype=float)
        high = np.asarray(beta_log_density(1.0, dist, clip), dtype=float)
        capped = np.zeros(fixated.shape, bool)
        if cap > 0.0 and abs(float(low) - cap) < 1e-3:
            capped |= fixated <= clip
        if cap > 0.0 and abs(float(high) - cap) < 1e-3:
            capped |= fixated >= 1.0 - clip
        share = float(capped.mean()) if capped.size else 0.0
        out[name] = {"cap_nats": round(cap, 4), "clip": clip, "share": round(share, 4),
                     "at_cap": bool(share >= AT_CAP_SHARE)}
    return out


def posterior_maps(params: HierarchyParams, data: GazeSequence) -> np.ndarray:
    """The normalised gaze posterior ``P([G^t = C] | ...)`` before each fixation, ``(T, *grid)``
    (for the fixation-prediction scores of :mod:`impep.analysis.saliency`)."""
    def one(U_t, Q_t, R_t):
        return jax.nn.softmax(gaze_log_posterior(params, U_t, Q_t, R_t).ravel())

    maps = jax.jit(jax.vmap(one))(jnp.asarray(data.U), {k: jnp.asarray(v) for k, v in
                                                         data.Q.items()}, jnp.asarray(data.R))
    return np.asarray(maps, dtype=float).reshape((data.n_fixations, *data.grid))
