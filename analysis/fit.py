"""emcee fits of the ch. 3 observers to people: per subject and hierarchical (Fig. 2.2).

The ideal observer of Fig. 2.2 is "interchangeable with a human observer ... and performances
can thus be compared": here its parameters are fitted to each subject's response time lines
through the observer's own likelihood (``loglik`` of :mod:`impep.models.observers`), and to the
group.

Model
-----
For subject ``s`` with free parameters ``theta_s`` (natural scale; the others held at
``fixed``), the per-subject posterior is ``p(theta_s | y_s) ~ pi0(theta_s) L_s(theta_s)`` with
``pi0`` the given priors. The hierarchical model puts the population distribution of
:class:`impep.models.observers.PopulationDistribution` on the subjects -- independent normals on the
observer's unconstrained scale, ``z_s = T(theta_s) ~ N(mu, sigma)`` (log for positive
parameters, logit for probabilities) -- with hyperpriors ``mu_j ~ N(T(median pi0_j), 3)`` and
``sigma_j ~ HalfNormal(1)``.

The hierarchical posterior is sampled in two stages (Hogg, Myers & Bovy 2010, the emcee
authors' method for population inference from per-object posterior samples): (1) each subject
is fitted alone under ``pi0`` -- independent jobs, run in parallel through dask; (2) emcee
samples ``(mu, sigma)`` under the marginal likelihood estimated from those samples by
importance sampling, ``p(y_s | mu, sigma) ~ mean_k N(z_sk | mu, sigma) / pi0(z_sk)``. Each
subject's parameters under the population (shrunk toward it) are the stage-1 samples reweighted
by ``N(z | mu, sigma) / pi0(z)`` averaged over stage-2 draws. This is exact as the number of
stage-1 samples grows, provided ``pi0`` is broader than the population (the default priors
are); the effective sample size of the weights is reported so that a failure shows.

Results are identical whichever scheduler runs stage 1: every subject's fit is seeded from its
own child of ``SeedSequence(seed)``.

Examples
--------
>>> import numpy as np
>>> from scipy import stats
>>> from impep.models.observers import BistableCoherenceObserver, ObserverTrial
>>> rng = np.random.default_rng(0)
>>> observer = BistableCoherenceObserver()
>>> trials = [ObserverTrial(orientation_deg=(-45, 45), visual_direction=d)
...           for d in ("left", "right", "up")] * 20
>>> data = {"01": (trials, [observer.simulate(t, rng) for t in trials])}
>>> fit = fit_observer(observer, data, {"coherence_bias": stats.norm(2, 2)},
...                    n_walkers=6, n_steps=200, seed=1, hierarchical=False,
...                    scheduler="serial", n_predictive=5)
>>> draws = fit.per_subject["01"].column("coherence_bias")  # the true value is 2.0
>>> bool(abs(draws.mean() - 2.0) < 4 * draws.std())
True
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats
from scipy.special import logsumexp

from impep.analysis.mcmc import ConvergenceWarning, ParameterSpace, Posterior, sample
from impep.analysis.metrics import timeline_measures
from impep.analysis.parallel import map_jobs, resolve_scheduler
from impep.analysis.schema import SubjectData
from impep.models.errors import ConfigError, DataError
from impep.models.observers import (
    OBSERVER_KINDS,
    PopulationDistribution,
)

__all__ = [
    "DEFAULT_FREE",
    "DEFAULT_PROFILED",
    "EXACT_HELD",
    "FLAT_RANGE",
    "FLAT_TOLERANCE",
    "OBSERVERS",
    "ObserverFit",
    "RecoveryReport",
    "SubjectData",
    "default_priors",
    "fit_observer",
    "informed_parameters",
    "observer_class",
    "population_posterior",
    "read_recovery",
    "recovery_population",
    "recovery_report",
]

#: Observer classes by every name ``impep fit observer --model`` accepts: the canonical names
#: of :data:`impep.models.observers.OBSERVER_KINDS` and their aliases.
OBSERVERS: dict[str, type] = {
    name: kind.observer for kind in OBSERVER_KINDS.values()
    for name in (kind.name, *kind.aliases)}

#: Parameters fitted by default (the rest are held at the population mean). For the bistable
#: observer: the coherence log-odds terms of Fig. 3.1 / sec. 3.3 and the dwell process; for the
#: audio-visual observer: the auditory judgement and its visual-context weight (Fig. 3.4).
#: ``reaction_s`` is never free by default (its likelihood is piecewise constant at the bin
#: resolution, see :class:`impep.models.observers.AudioVisualDirectionObserver`).
DEFAULT_FREE: dict[str, tuple[str, ...]] = {
    "BistableCoherenceObserver": ("coherence_bias", "separation_slope", "horizontal_bias",
                                  "rightward_bias", "mean_dwell_s", "dwell_shape",
                                  "uncertain_max"),
    "AudioVisualDirectionObserver": ("visual_weight", "ild_rate_sensitivity_s_per_db",
                                     "leftward_bias", "uncertain_max", "redecision_rate_hz"),
}

#: Parameters set per subject by a grid search of the likelihood before sampling, because the
#: likelihood is piecewise constant in them: the audio-visual observer's ``reaction_s`` moves
#: report changes between 0.1 s bins, so a value off by half a bin costs a lapse at every
#: decision (held at the population mean it biases everything else). The plateau of highest
#: likelihood on a 10 ms grid is found and its middle kept.
DEFAULT_PROFILED: dict[str, dict[str, tuple[float, ...]]] = {
    "AudioVisualDirectionObserver": {
        "reaction_s": tuple(float(v) for v in np.round(np.arange(0.10, 1.505, 0.01), 2))},
}

#: Held parameters of a recovery study (:func:`recovery_population`) set to the value for which
#: the observer's likelihood is exact: the audio-visual likelihood's hidden visual percept is a
#: Markov chain, exact for exponential (shape 1) dwells.
EXACT_HELD: dict[str, dict[str, float]] = {
    "AudioVisualDirectionObserver": {"visual.dwell_shape": 1.0},
}

_SUPPORT = {"identity": (-math.inf, math.inf), "log": (0.0, math.inf), "logit": (0.0, 1.0)}


def observer_class(observer: Any) -> type:
    """The observer class of a class, an instance or a name in :data:`OBSERVERS`."""
    if isinstance(observer, str):
        if observer not in OBSERVERS:
            raise ConfigError(f"unknown observer {observer!r}; known: {sorted(OBSERVERS)}")
        return OBSERVERS[observer]
    cls = observer if isinstance(observer, type) else type(observer)
    for attribute in ("params_type", "loglik_prepared", "prepare", "simulate", "population"):
        if not hasattr(cls, attribute):
            raise ConfigError(f"{cls.__name__} is not an observer: it lacks {attribute!r} "
                              f"(see models.observers)")
    return cls


def default_priors(observer: Any, names: Sequence[str] | None = None) -> dict[str, Any]:
    """Weakly informative priors centred on the population mean of ``observer``.

    Log-odds and other unbounded parameters: ``Normal(mean, 2)``; positive parameters:
    ``LogNormal(log mean, 1)`` (a factor e either way at one SD); probabilities:
    ``Beta(4 m, 4 (1 - m))`` with mean ``m``. ``names`` defaults to :data:`DEFAULT_FREE`.
    """
    cls = observer_class(observer)
    mean = cls.population().mean.flat()
    transforms = cls.params_type.transforms()
    names = tuple(DEFAULT_FREE.get(cls.__name__, tuple(mean)) if names is None else names)
    priors = {}
    for name in names:
        if name not in mean:
            raise ConfigError(f"unknown {cls.__name__} parameter {name!r}; known: {list(mean)}")
        value, kind = mean[name], transforms[name]
        if kind == "log":
            priors[name] = stats.lognorm(s=1.0, scale=value)
        elif kind == "logit":
            priors[name] = stats.beta(4.0 * value, 4.0 * (1.0 - value))
        else:
            priors[name] = stats.norm(value, 2.0)
    return priors


def _check_priors(cls: type, priors: Mapping[str, Any]) -> ParameterSpace:
    transforms = cls.params_type.transforms()
    for name, prior in priors.items():
        if name not in transforms:
            raise ConfigError(f"prior given for unknown {cls.__name__} parameter {name!r}; "
                              f"known: {list(transforms)}")
        try:
            low, high = (float(v) for v in prior.support())
        except (AttributeError, TypeError) as exc:
            raise ConfigError(f"prior for {name!r} must be a frozen scipy.stats distribution, "
                              f"got {prior!r}") from exc
        want = _SUPPORT[transforms[name]]
        if (low, high) != want:
            raise ConfigError(f"prior for {name!r} must have support {want} (a "
                              f"{transforms[name]}-scale parameter), got ({low}, {high})")
    return ParameterSpace.from_priors(dict(priors))


@dataclass(frozen=True, eq=False)
class _SubjectJob:
    cls: type
    fixed: Any
    space: ParameterSpace
    data: SubjectData
    n_walkers: int
    n_steps: int
    burn: int | None
    seed: int
    pointwise_draws: int
    profiled: Mapping[str, tuple[float, ...]]


def _batched(cls: type) -> Callable[[np.ndarray, Any], np.ndarray]:
    """``rows (W, P), prepared -> (W,)`` log-likelihoods in the order of
    ``cls.params_type.names()``: the observer's ``loglik_batch`` when it has one, else its
    ``loglik_prepared`` row by row (-inf for rows that are not valid parameters)."""
    if getattr(cls, "loglik_batch", None) is not None:
        return lambda rows, prepared, **kw: cls.loglik_batch(rows, prepared, **kw)
    names = cls.params_type.names()

    def rows_one_by_one(rows, prepared, pointwise=False):
        out = []
        for row in rows:
            try:
                params = cls.params_type.from_flat(dict(zip(names, map(float, row),
                                                            strict=True)))
                out.append(cls.loglik_prepared(params, prepared, pointwise=pointwise))
            except ConfigError:
                out.append(-math.inf)
        if pointwise:
            width = max((np.size(v) for v in out), default=0)
            return np.stack([np.broadcast_to(np.asarray(v, dtype=float), (width,))
                             for v in out])
        return np.asarray(out, dtype=float)

    return rows_one_by_one


def _profile(job: _SubjectJob, prepared) -> dict[str, float]:
    """Grid maximum likelihood of each profiled parameter (others at ``job.fixed``), the
    middle of the best plateau; the whole grid is one batched likelihood call."""
    names = job.cls.params_type.names()
    base = dict(job.fixed.flat())
    loglik = _batched(job.cls)
    chosen: dict[str, float] = {}
    for name, grid in job.profiled.items():
        rows = np.tile(np.array([base[n] for n in names], dtype=float), (len(grid), 1))
        rows[:, names.index(name)] = grid
        values_arr = np.asarray(loglik(rows, prepared), dtype=float)
        values_arr = np.where(np.isfinite(values_arr), values_arr, -math.inf)
        best = np.flatnonzero(values_arr >= values_arr.max() - 1e-9)
        run_start = best[0]
        runs, current = [], [run_start]
        for index in best[1:]:
            if index == current[-1] + 1:
                current.append(index)
            else:
                runs.append(current)
                current = [index]
        runs.append(current)
        longest = max(runs, key=len)
        chosen[name] = float(grid[longest[len(longest) // 2]])
        base[name] = chosen[name]
    return chosen


def _subject_loglik(job: _SubjectJob) -> tuple[Callable, Callable, dict[str, float]]:
    """The subject's vectorised log-likelihood ``theta (n, p) -> (n,)`` of the free parameters
    (natural scale), its pointwise version, and the profiled values."""
    prepared = job.cls.prepare(list(job.data.trials), [list(r) for r in job.data.responses])
    profiled = _profile(job, prepared) if job.profiled else {}
    base = {**job.fixed.flat(), **profiled}
    names = job.cls.params_type.names()
    base_row = np.array([base[n] for n in names], dtype=float)
    free = [names.index(n) for n in job.space.names]
    batched = _batched(job.cls)

    def rows_of(theta) -> np.ndarray:
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        rows = np.tile(base_row, (theta.shape[0], 1))
        rows[:, free] = theta
        return rows

    def loglik(theta) -> np.ndarray:
        values = np.asarray(batched(rows_of(theta), prepared), dtype=float)
        return np.where(np.isfinite(values), values, -math.inf)

    def pointwise(theta) -> np.ndarray:
        return np.asarray(batched(rows_of(theta), prepared, pointwise=True), dtype=float)

    return loglik, pointwise, profiled


def _fit_subject(job: _SubjectJob) -> Posterior:
    loglik, pointwise, profiled = _subject_loglik(job)
    start = [{**job.fixed.flat(), **profiled}[n] for n in job.space.names]
    flat = _flat_parameters(loglik, job.space, start)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConvergenceWarning)
        posterior = sample(loglik, job.space, n_walkers=job.n_walkers, n_steps=job.n_steps,
                           burn=job.burn, seed=job.seed, vectorize=True,
                           start=[job.fixed.flat()[n] for n in job.space.names],
                           pointwise=pointwise if job.pointwise_draws else None,
                           max_pointwise_draws=max(job.pointwise_draws, 1),
                           log_likelihood_one=lambda row: float(loglik(row[None, :])[0]))
    del caught  # recorded in posterior.warnings; not re-emitted from worker processes
    posterior.info["profiled"] = profiled
    posterior.info["flat"] = flat  # reported by fit_observer, for all subjects at once
    return posterior


def population_posterior(per_subject: Sequence[Posterior], space: ParameterSpace, *,
                         hyperpriors: Mapping[str, Any] | None = None, n_walkers: int = 32,
                         n_steps: int = 2000, seed: int = 0, max_samples: int = 1000,
                         progress: Callable[[int, int], None] | None = None) -> Posterior:
    """Stage 2: the posterior of the population ``(mu, sigma)`` from per-subject samples.

    Parameters
    ----------
    per_subject : sequence of Posterior
        Stage-1 posteriors, all on ``space`` (fitted under its priors ``pi0``).
    space : ParameterSpace
        The per-subject parameters and ``pi0``.
    hyperpriors : mapping or None
        Priors on ``mu[name]`` and ``sigma[name]`` (unconstrained scale); defaults in the
        module docstring.
    max_samples : int
        Stage-1 samples per subject used in the importance-sampling estimate (evenly thinned).

    Returns
    -------
    Posterior
        Parameters ``mu[name]`` and ``sigma[name]`` for each name of ``space``.
    """
    z = np.stack([space.to_unconstrained(_thinned(p.flat(), max_samples)) for p in per_subject])
    log_pi0 = np.stack([space.log_prior(zs) for zs in z])  # (S, K)
    hyper = _hyperpriors(space) if hyperpriors is None else dict(hyperpriors)
    hyper_space = ParameterSpace.from_priors(hyper)
    p = space.n_params

    z_c = np.ascontiguousarray(z, dtype=float)
    neg_log_pi0 = np.ascontiguousarray(-log_pi0, dtype=float)
    kernel = _population_kernel()

    def loglik(theta: np.ndarray) -> np.ndarray:
        theta = np.ascontiguousarray(theta, dtype=float)
        out = np.empty(theta.shape[0])
        kernel(z_c, neg_log_pi0, theta[:, :p].copy(), theta[:, p:].copy(), out)
        return out

    walkers = max(n_walkers + n_walkers % 2, 4 * p + 2)
    return sample(loglik, hyper_space, n_walkers=walkers,
                  n_steps=n_steps, seed=seed, vectorize=True, progress=progress,
                  start=np.concatenate([z.reshape(-1, p).mean(axis=0),
                                        np.maximum(z.mean(axis=1).std(axis=0), 0.05)]))


@lru_cache(maxsize=1)
def _population_kernel():
    """The compiled stage-2 likelihood (numba, cached on disk): for each walker ``(mu,
    sigma)``, ``sum_s log mean_k N(z_sk | mu, sigma) / pi0(z_sk)`` (up to ``-p/2 log 2 pi``
    per subject), a log-mean-exp over each subject's samples. A loop because NumPy needs six
    temporaries of ``walkers x subjects x samples`` per call (measured 4-6 times slower)."""
    import numba

    @numba.njit(cache=True, error_model="numpy")
    def kernel(z, neg_log_pi0, mu, sigma, out):
        n_subjects, n_samples, p = z.shape
        values = np.empty(n_samples)
        log_k = math.log(n_samples)
        inverse = np.empty(p)
        for w in range(mu.shape[0]):
            log_norm = 0.0
            for j in range(p):
                log_norm -= math.log(sigma[w, j])
                inverse[j] = 1.0 / sigma[w, j]
            total = 0.0
            for s in range(n_subjects):
                top = -np.inf
                for k in range(n_samples):
                    q = 0.0
                    for j in range(p):
                        d = (z[s, k, j] - mu[w, j]) * inverse[j]
                        q += d * d
                    v = -0.5 * q + neg_log_pi0[s, k]
                    values[k] = v
                    if v > top:
                        top = v
                if not np.isfinite(top):
                    total = -np.inf if top < 0 else np.nan
                    break
                acc = 0.0
                for k in range(n_samples):
                    acc += math.exp(values[k] - top)
                total += math.log(acc) - log_k + top + log_norm
            out[w] = total

    return kernel


def _hyperpriors(space: ParameterSpace) -> dict[str, Any]:
    medians = space.to_unconstrained(np.array([[float(p.median()) for p in space.priors]]))[0]
    out: dict[str, Any] = {f"mu[{n}]": stats.norm(float(c), 3.0)
                           for n, c in zip(space.names, medians, strict=True)}
    out.update({f"sigma[{n}]": stats.halfnorm(0.0, 1.0) for n in space.names})
    return out


def _thinned(flat: np.ndarray, max_samples: int) -> np.ndarray:
    step = max(1, int(math.ceil(flat.shape[0] / max_samples)))
    return flat[::step][:max_samples]


def _shrinkage_weights(per_subject: Sequence[Posterior], space: ParameterSpace,
                       population: Posterior, max_samples: int, n_population_draws: int = 200,
                       ) -> list[np.ndarray]:
    """Importance weights of each subject's (thinned) samples under the population."""
    p = space.n_params
    flat = population.flat()
    draws = _thinned(flat, n_population_draws)
    mu, sigma = draws[:, :p], draws[:, p:]
    weights = []
    for posterior in per_subject:
        z = space.to_unconstrained(_thinned(posterior.flat(), max_samples))
        log_pi0 = space.log_prior(z)
        log_n = (-0.5 * ((z[None] - mu[:, None]) / sigma[:, None]) ** 2
                 - np.log(sigma[:, None])).sum(axis=-1) - log_pi0[None]  # (M, K)
        log_w = log_n - logsumexp(log_n, axis=1, keepdims=True)
        w = np.exp(logsumexp(log_w, axis=0) - math.log(draws.shape[0]))
        weights.append(w / w.sum())
    return weights


def _weighted_quantile(values: np.ndarray, weights: np.ndarray, q: float) -> float:
    order = np.argsort(values)
    cdf = np.cumsum(weights[order])
    return float(values[order][min(np.searchsorted(cdf, q * cdf[-1]), values.size - 1)])


@dataclass(eq=False)
class ObserverFit:
    """Result of :func:`fit_observer`.

    Attributes
    ----------
    observer : str
        Observer class name.
    names : tuple of str
        Free parameters.
    fixed : parameters dataclass
        Values of the parameters that were not fitted (and the free ones' starting point).
    subjects : tuple of str
    per_subject : dict of str to Posterior
        Stage-1 posterior of each subject under the priors alone.
    population : Posterior or None
        Posterior of ``mu[name]``, ``sigma[name]`` (hierarchical fits).
    weights : dict of str to ndarray or None
        Importance weights of each subject's thinned stage-1 samples under the population.
    posterior_predictive : DataFrame
        Per subject and trial: the observed percent A/B time and its posterior predictive
        mean and 90 % interval from simulations through the same observer.
    seed : int
    scheduler : str
        How stage 1 ran (``"serial"``, ``"local"`` or the scheduler address).
    warnings : list of str
        Warnings of the runs (subject-prefixed): a flat log-likelihood in a free parameter
        (first), then convergence.
    flat : dict of str to tuple of str
        Free parameters in which a subject's log-likelihood did not change across the prior's
        5-95 % range (:data:`FLAT_TOLERANCE`), with those subjects: their posteriors are their
        priors.
    """

    observer: str
    names: tuple[str, ...]
    fixed: Any
    space: ParameterSpace
    subjects: tuple[str, ...]
    per_subject: dict[str, Posterior]
    population: Posterior | None
    weights: dict[str, np.ndarray] | None
    posterior_predictive: pd.DataFrame
    seed: int
    scheduler: str
    max_samples: int
    warnings: list[str]
    flat: dict[str, tuple[str, ...]] = field(default_factory=dict)

    def _subject_samples(self, subject: str) -> tuple[np.ndarray, np.ndarray]:
        flat = _thinned(self.per_subject[subject].flat(), self.max_samples)
        if self.weights is None:
            return flat, np.full(flat.shape[0], 1.0 / flat.shape[0])
        return flat, self.weights[subject]

    def subject_table(self, prob: float = 0.9) -> pd.DataFrame:
        """Per subject and parameter: mean and interval (under the population when
        hierarchical), the prior-only stage-1 interval, R-hat, ESS, tau, acceptance and the
        effective sample size of the shrinkage weights."""
        lo_q, hi_q = (1 - prob) / 2, 1 - (1 - prob) / 2
        rows = []
        for subject in self.subjects:
            posterior = self.per_subject[subject]
            summary = posterior.summary(prob)
            flat, w = self._subject_samples(subject)
            ess_w = float(1.0 / np.sum(w ** 2))
            for j, name in enumerate(self.names):
                rows.append({
                    "subject": subject, "parameter": name,
                    "mean": float(np.sum(w * flat[:, j])),
                    "lower": _weighted_quantile(flat[:, j], w, lo_q),
                    "upper": _weighted_quantile(flat[:, j], w, hi_q),
                    "alone_mean": float(summary.loc[name, "mean"]),
                    "alone_lower": float(summary.iloc[j, 2]),
                    "alone_upper": float(summary.iloc[j, 3]),
                    "r_hat": float(summary.loc[name, "r_hat"]),
                    "ess_bulk": float(summary.loc[name, "ess_bulk"]),
                    "tau": float(summary.loc[name, "tau"]),
                    "acceptance": float(np.mean(posterior.acceptance_fraction)),
                    "weights_ess": ess_w,
                })
        return pd.DataFrame(rows)

    def population_table(self, prob: float = 0.9) -> pd.DataFrame:
        """Per parameter: posterior mean and interval of ``mu`` and ``sigma`` (unconstrained
        scale), the population median on the natural scale ``T^-1(mu)``, R-hat and tau."""
        if self.population is None:
            raise ConfigError("this fit is not hierarchical: there is no population posterior")
        summary = self.population.summary(prob)
        transforms = _observer_transforms(self.observer)
        rows = []
        for j, name in enumerate(self.names):
            mu, sigma = f"mu[{name}]", f"sigma[{name}]"
            mu_values = self.population.column(mu)
            natural = self.space.to_natural(np.column_stack(
                [mu_values if k == j else np.zeros_like(mu_values)
                 for k in range(len(self.names))]))[:, j]
            rows.append({
                "parameter": name, "scale": transforms.get(name, "identity"),
                "mu_mean": float(summary.loc[mu, "mean"]),
                "mu_lower": float(summary.loc[mu].iloc[2]),
                "mu_upper": float(summary.loc[mu].iloc[3]),
                "sigma_mean": float(summary.loc[sigma, "mean"]),
                "sigma_lower": float(summary.loc[sigma].iloc[2]),
                "sigma_upper": float(summary.loc[sigma].iloc[3]),
                "median_natural": float(np.median(natural)),
                "r_hat_mu": float(summary.loc[mu, "r_hat"]),
                "tau_mu": float(summary.loc[mu, "tau"]),
            })
        return pd.DataFrame(rows)

    def recovery(self, truth: PopulationDistribution, prob: float = 0.9) -> pd.DataFrame:
        """Whether the ``prob`` credible intervals cover a known population's ``mu``, ``sigma``.

        Parameters
        ----------
        truth : PopulationDistribution
            The population the subjects were drawn from (``mean`` and ``sd`` on the
            unconstrained scale).
        """
        table = self.population_table(prob)
        centre = dict(zip(truth.mean.names(), truth.mean.to_unconstrained(), strict=True))
        table["true_mu"] = [float(centre[n]) for n in table["parameter"]]
        table["true_sigma"] = [float(truth.sd.get(n, 0.0)) for n in table["parameter"]]
        table["mu_covered"] = (table["mu_lower"] <= table["true_mu"]) & (
            table["true_mu"] <= table["mu_upper"])
        table["sigma_covered"] = (table["sigma_lower"] <= table["true_sigma"]) & (
            table["true_sigma"] <= table["sigma_upper"])
        return table[["parameter", "scale", "true_mu", "mu_mean", "mu_lower", "mu_upper",
                      "mu_covered", "true_sigma", "sigma_mean", "sigma_lower", "sigma_upper",
                      "sigma_covered"]]

    def subject_fixed(self, subject: str) -> dict[str, float]:
        """The subject's values of the parameters not sampled (fixed and profiled)."""
        return {**self.fixed.flat(), **self.per_subject[subject].info.get("profiled", {})}

    def subject_parameters(self, subject: str):
        """The subject's posterior-mean parameters (under the population when hierarchical)."""
        flat, w = self._subject_samples(subject)
        values = dict(zip(self.names, (w[:, None] * flat).sum(axis=0), strict=True))
        return type(self.fixed).from_flat({**self.subject_fixed(subject), **values})



def recovery_population(observer: Any, free: Sequence[str] | None = None, *,
                        profiled: Sequence[str] | None = None) -> PopulationDistribution:
    """The population to simulate a recovery study from: only the fitted parameters vary.

    The observer's default population (:meth:`population` of
    :mod:`impep.models.observers`) with its between-subject SD kept on the parameters the fit
    estimates per subject -- the sampled ones (``free``, default :data:`DEFAULT_FREE`) and the
    profiled ones (default: the keys of :data:`DEFAULT_PROFILED`) -- and set to 0 on all the
    others, which stay at the population mean for every subject.

    Why: :func:`fit_observer` holds the parameters it does not fit at the population mean.
    When they vary between the simulated subjects, every subject's held values are wrong and
    the fitted parameters absorb the error, so the credible intervals miss the truth for a
    reason that has nothing to do with the sampler (the audio-visual observer's ten
    ``visual.*`` parameters, varying in the default population, gave 26 of 36 subject
    intervals and 2 of 3 population means covered). Fitting those parameters instead is not
    an option: the context experiment shows each subject one grating orientation (the most
    ambiguous of the pre-run), which identifies the coherence of that one stimulus, not the
    ten parameters behind it. The recovery check therefore simulates the model the fit
    assumes; its means and SDs of the fitted parameters are those of the default population.

    For the same reason, held parameters listed in :data:`EXACT_HELD` are set to the value
    for which the observer's likelihood is exact rather than approximate: the audio-visual
    likelihood treats the hidden visual percept as a two-state Markov chain (exponential
    dwells), so the recovery study simulates ``visual.dwell_shape = 1`` (gamma dwells of
    shape 1 are exponential; the coherent share and the mean dwells are unchanged). Measured
    on 12-subject studies (seeds 1 and 2, 600 steps): with the default shape 4 the 90 %
    intervals covered 8/10 population means, 7/10 SDs and 100/120 subject values, and a
    6-fold longer single-subject study put ``visual_weight`` 1.6 posterior SDs high; with
    shape 1, 9/10, 10/10 and 101/120, and 0.1 SD.

    Parameters
    ----------
    observer : observer class, instance, or name in :data:`OBSERVERS`
    free : sequence of str or None
        Sampled parameters (default :data:`DEFAULT_FREE` of the observer).
    profiled : sequence of str or None
        Parameters set per subject by grid search (default :data:`DEFAULT_PROFILED`).

    Returns
    -------
    PopulationDistribution

    Examples
    --------
    >>> population = recovery_population("audiovisual")
    >>> sorted(n for n, sd in population.sd.items() if sd > 0)[:2]
    ['ild_rate_sensitivity_s_per_db', 'leftward_bias']
    >>> population.sd["visual.coherence_bias"]
    0.0
    """
    cls = observer_class(observer)
    default = cls.population()
    names = set(DEFAULT_FREE.get(cls.__name__, ()) if free is None else free)
    names |= set(DEFAULT_PROFILED.get(cls.__name__, {}) if profiled is None else profiled)
    unknown = names - set(cls.params_type.names())
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} parameter(s) {sorted(unknown)}")
    sd = {n: (float(default.sd.get(n, 0.0)) if n in names else 0.0)
          for n in cls.params_type.names()}
    exact = {n: v for n, v in EXACT_HELD.get(cls.__name__, {}).items() if n not in names}
    mean = cls.params_type.from_flat({**default.mean.flat(), **exact})
    return PopulationDistribution(mean, sd)


@dataclass(frozen=True)
class RecoveryReport:
    """How well a fit recovered a simulated study (:func:`recovery_report`).

    Attributes
    ----------
    table : DataFrame
        One row per fitted parameter: ``parameter``, ``mu_covered``, ``sigma_covered``
        (whether the 90 % intervals of the population mean and SD, unconstrained scale, cover
        the simulating population's), ``sample_mu_covered``, ``sample_sigma_covered``
        (whether they cover the mean and SD of the simulated subjects' own values: 12
        subjects tell about their sample, which is itself drawn from the population -- a
        population miss with the sample covered is sampling, not a failure of the fit),
        ``subjects_covered``, ``subjects`` (how many subjects' intervals, under the population,
        cover their true value), ``profiled`` (False), and for profiled parameters
        (``profiled`` True) ``subjects_covered`` counting grid values within one response bin
        of the truth and the four population coverage columns None (no interval is computed
        for them; null in recovery.json).
    held_varying : dict of str to float
        Parameters the fit held fixed whose true values differ between subjects (their range):
        non-empty means the recovery is biased by design.
    prob : float
        Credible-interval probability.
    """

    table: pd.DataFrame
    held_varying: dict[str, float]
    prob: float = 0.9

    def totals(self) -> dict[str, tuple[int, int]]:
        """``{"mu": (covered, total), "sigma": ..., "sample_mu": ..., "sample_sigma": ...,
        "subjects": ...}`` over the sampled parameters."""
        sampled = self.table[~self.table["profiled"].astype(bool)]
        out = {key: (int(sampled[f"{key}_covered"].astype(bool).sum()), len(sampled))
               for key in ("mu", "sigma", "sample_mu", "sample_sigma")}
        out["subjects"] = (int(sampled["subjects_covered"].sum()),
                           int(sampled["subjects"].sum()))
        return out

    @property
    def honest(self) -> bool:
        """Whether the simulated subjects differ only in the parameters the fit estimates."""
        return not self.held_varying

    def lines(self) -> list[str]:
        """A few summary lines (for a terminal or a report)."""
        t = self.totals()
        out = [f"population means covered {t['mu'][0]}/{t['mu'][1]}, SDs {t['sigma'][0]}/"
               f"{t['sigma'][1]} (the simulated sample's: {t['sample_mu'][0]}/"
               f"{t['sample_mu'][1]}, {t['sample_sigma'][0]}/{t['sample_sigma'][1]}), subject "
               f"intervals {t['subjects'][0]}/{t['subjects'][1]} ({100 * self.prob:g} % "
               f"intervals)"]

        def word(flag) -> str:
            return "covered" if flag else "MISSED"

        for row in self.table.itertuples():
            if row.profiled:
                out.append(f"  {row.parameter} (profiled): {row.subjects_covered}/"
                           f"{row.subjects} subjects within one response bin")
            else:
                out.append(f"  {row.parameter}: mu {word(row.mu_covered)} (sample "
                           f"{word(row.sample_mu_covered)}), sigma {word(row.sigma_covered)} "
                           f"(sample {word(row.sample_sigma_covered)}), subjects "
                           f"{row.subjects_covered}/{row.subjects}")
        if self.held_varying:
            out.append("  biased by design: held parameters vary between subjects ("
                       + ", ".join(sorted(self.held_varying)) + "); simulate from "
                       "impep.analysis.fit.recovery_population")
        return out

    def to_json(self) -> dict[str, Any]:
        """A JSON-serialisable form (what ``impep fit observer`` writes as recovery.json)."""
        return {"prob": self.prob, "totals": {k: list(v) for k, v in self.totals().items()},
                "parameters": self.table.to_dict("records"),
                "held_varying": self.held_varying, "honest": self.honest}


def recovery_report(fit: ObserverFit, truth: Mapping[str, Mapping[str, float]],
                    population: PopulationDistribution | None = None,
                    prob: float = 0.9) -> RecoveryReport:
    """Coverage of the simulated truth by a hierarchical fit, per parameter.

    Parameters
    ----------
    fit : ObserverFit
        A hierarchical fit.
    truth : mapping
        Each subject's true parameters by subject label (``"01"`` or ``"sub-01"``; flat
        names), as :meth:`impep.analysis.load.Dataset.observer_parameters` gives them.
    population : PopulationDistribution or None
        The simulating population (default :func:`recovery_population` of the fit's
        observer, whose means and SDs of the fitted parameters are the default
        population's).
    prob : float
        Interval probability.

    Returns
    -------
    RecoveryReport

    Raises
    ------
    ConfigError
        When the fit is not hierarchical or a subject has no true parameters.
    """
    cls = observer_class(next(c for c in OBSERVERS.values() if c.__name__ == fit.observer))
    population = recovery_population(cls) if population is None else population
    truth = {str(k)[4:] if str(k).startswith("sub-") else str(k): dict(v)
             for k, v in truth.items()}
    missing = [s for s in fit.subjects if s not in truth]
    if missing:
        raise ConfigError(f"no true parameters for subjects {missing}")
    pop = fit.recovery(population, prob).set_index("parameter")
    subjects = fit.subject_table(prob)
    drawn = fit.space.to_unconstrained(np.array([[truth[s][n] for n in fit.names]
                                                 for s in fit.subjects]))
    rows = []
    for j, name in enumerate(fit.names):
        part = subjects[subjects["parameter"] == name]
        true = np.array([truth[s][name] for s in part["subject"]])
        covered = int(((part["lower"].to_numpy() <= true)
                       & (true <= part["upper"].to_numpy())).sum())
        sample_mu, sample_sigma = float(drawn[:, j].mean()), float(drawn[:, j].std(ddof=1))
        row = pop.loc[name]
        rows.append({"parameter": name, "mu_covered": bool(row["mu_covered"]),
                     "sigma_covered": bool(row["sigma_covered"]),
                     "sample_mu_covered": bool(row["mu_lower"] <= sample_mu <= row["mu_upper"]),
                     "sample_sigma_covered": bool(row["sigma_lower"] <= sample_sigma
                                                  <= row["sigma_upper"]),
                     "subjects_covered": covered, "subjects": len(part), "profiled": False})
    bin_s = float(getattr(cls, "bin_s", 0.1))
    profiled_names = sorted({n for s in fit.subjects
                             for n in fit.per_subject[s].info.get("profiled", {})})
    for name in profiled_names:
        close = [abs(fit.per_subject[s].info["profiled"][name] - truth[s][name]) <= bin_s
                 for s in fit.subjects]
        # no interval is computed for a profiled parameter (a grid maximum per subject, no
        # population stage): its coverage columns are None (null in recovery.json)
        rows.append({"parameter": name, "mu_covered": None, "sigma_covered": None,
                     "sample_mu_covered": None, "sample_sigma_covered": None,
                     "subjects_covered": int(sum(close)), "subjects": len(close),
                     "profiled": True})
    held = [n for n in cls.params_type.names() if n not in fit.names
            and n not in profiled_names]
    fixed = fit.fixed.flat()
    held_varying = {}
    for name in held:
        values = [truth[s].get(name, fixed[name]) for s in fit.subjects]
        spread = max(values) - min(values)
        if spread > 1e-9 * max(1.0, abs(fixed[name])):
            held_varying[name] = float(spread)
    return RecoveryReport(pd.DataFrame(rows), held_varying, float(prob))


def read_recovery(out: str | Path) -> RecoveryReport:
    """The :class:`RecoveryReport` that ``impep fit observer ... --out DIR`` wrote
    (``DIR/recovery.json``).

    Raises
    ------
    DataError
        When the file is missing (the dataset's participants were not simulated observers of
        the fitted model, or the fit was not hierarchical) or malformed.
    """
    path = Path(out) / "recovery.json"
    try:
        record = json.loads(path.read_text())
        return RecoveryReport(pd.DataFrame(record["parameters"]),
                              {k: float(v) for k, v in record["held_varying"].items()},
                              float(record["prob"]))
    except FileNotFoundError:
        raise DataError("no recovery.json: fit a simulated study hierarchically first",
                        path=str(path)) from None
    except (KeyError, TypeError, ValueError, OSError) as exc:  # bad JSON, not UTF-8, a folder
        raise DataError(f"not a recovery file written by impep fit observer: {exc}",
                        path=str(path)) from None

def _observer_transforms(observer: str) -> dict[str, str]:
    for cls in OBSERVERS.values():
        if cls.__name__ == observer:
            return cls.params_type.transforms()
    return {}


def _as_subject_data(dataset: Any, cls: type) -> list[SubjectData]:
    if isinstance(dataset, Mapping):
        items = []
        for subject, value in dataset.items():
            if isinstance(value, SubjectData):
                items.append(value)
            else:
                trials, responses = value
                items.append(SubjectData(str(subject), tuple(trials),
                                         tuple(tuple(tuple(i) for i in r) for r in responses)))
        return items
    if isinstance(dataset, Sequence) and all(isinstance(v, SubjectData) for v in dataset):
        return list(dataset)
    from impep.analysis.load import observer_data  # a loaded BIDS dataset

    return observer_data(dataset, cls)


def _predictive(cls: type, base: Mapping[str, float], names: tuple[str, ...],
                data: SubjectData, flat: np.ndarray, weights: np.ndarray, n_draws: int,
                rng: np.random.Generator) -> pd.DataFrame:
    index = rng.choice(flat.shape[0], size=n_draws, replace=True, p=weights)
    predicted = np.zeros((n_draws, len(data.trials), 2))
    for d, k in enumerate(index):
        params = cls.params_type.from_flat({**base, **dict(zip(names, flat[k], strict=True))})
        observer = cls(params)
        for n, trial in enumerate(data.trials):
            m = timeline_measures(observer.simulate(trial, rng), trial.duration_s)
            predicted[d, n] = m["percent_a"], m["percent_b"]
    rows = []
    for n, (trial, response) in enumerate(zip(data.trials, data.responses, strict=True)):
        observed = timeline_measures(response, trial.duration_s)
        row = {"subject": data.subject, "trial": n, "observed_percent_a": observed["percent_a"],
               "observed_percent_b": observed["percent_b"]}
        for k, label in enumerate(("a", "b")):
            values = predicted[:, n, k]
            row[f"predicted_percent_{label}"] = float(values.mean())
            row[f"predicted_percent_{label}_lower"] = float(np.quantile(values, 0.05))
            row[f"predicted_percent_{label}_upper"] = float(np.quantile(values, 0.95))
        rows.append(row)
    return pd.DataFrame(rows)


def informed_parameters(observer: Any, dataset: Any) -> tuple[str, ...]:
    """The observer parameters that every subject's trials inform (what can be fitted).

    The observer's ``uninformed_parameters`` rules (:mod:`impep.models.observers`) applied to all
    its parameters -- the usual free ones (:data:`DEFAULT_FREE`) first, then the others, the
    grid-profiled ones (:data:`DEFAULT_PROFILED`) left out -- for each subject; a parameter is
    kept when no subject lacks what it needs. The coherence log-odds terms kept are ones the
    trials tell apart together, so the whole tuple can be fitted at once.

    Parameters
    ----------
    observer : observer class, instance or name in :data:`OBSERVERS`
    dataset
        As for :func:`fit_observer`.

    Returns
    -------
    tuple of str
        Flat parameter names (all of them for an observer without such rules).

    Examples
    --------
    >>> from impep.models.observers import BistableCoherenceObserver, ObserverTrial
    >>> trials = [ObserverTrial(orientation_deg=(-45, 45), visual_direction=d)
    ...           for d in ("left", "right")]
    >>> rng = np.random.default_rng(2)
    >>> observer = BistableCoherenceObserver()
    >>> names = informed_parameters(observer, {"01": (trials, [observer.simulate(t, rng)
    ...                                                      for t in trials])})
    >>> names[:3], "separation_slope" in names, "horizontal_bias" in names
    (('coherence_bias', 'rightward_bias', 'mean_dwell_s'), False, False)
    """
    cls = observer_class(observer)
    return _informed(cls, _as_subject_data(dataset, cls))


def _candidates(cls: type) -> list[str]:
    usual = list(DEFAULT_FREE.get(cls.__name__, ()))
    profiled = set(DEFAULT_PROFILED.get(cls.__name__, {}))
    return usual + [n for n in cls.params_type.names() if n not in usual and n not in profiled]


def _informed(cls: type, subjects: Sequence[SubjectData]) -> tuple[str, ...]:
    rules = getattr(cls, "uninformed_parameters", None)
    candidates = _candidates(cls)
    if rules is None:
        return tuple(candidates)
    lacking: set[str] = set()
    for data in subjects:
        lacking |= set(rules(data.trials, data.responses, candidates))
    return tuple(n for n in candidates if n not in lacking)


def _check_design(cls: type, subjects: Sequence[SubjectData], names: Sequence[str]) -> None:
    """Refuse free parameters that some subject's trials cannot inform (their posterior would
    be the prior): :class:`DataError` naming each, what it needs, the subjects, and what the
    data do inform."""
    rules = getattr(cls, "uninformed_parameters", None)
    if rules is None:  # an observer without design rules: the likelihood check still runs
        return
    gaps: dict[str, dict[str, str]] = {}
    for data in subjects:
        for name, reason in rules(data.trials, data.responses, list(names)).items():
            gaps.setdefault(name, {})[data.subject] = reason
    if not gaps:
        return
    parts = []
    for name in [n for n in names if n in gaps]:
        by_subject = gaps[name]
        who = ("every subject" if len(by_subject) == len(subjects) else
               "subject" + ("s " if len(by_subject) > 1 else " ") + ", ".join(by_subject))
        parts.append(f"{name} {next(iter(by_subject.values()))} [{who}]")
    informed = list(_informed(cls, subjects))
    # the free parameters not refused pass the same rules on their own (the log-odds terms
    # are accepted in a fixed order, each against those accepted before it)
    kept = [n for n in names if n not in gaps]
    raise DataError(
        f"these data cannot inform {len(gaps)} of the {len(names)} free parameters of "
        f"{cls.__name__} (fitted, their posteriors would be their priors): "
        + "; ".join(parts)
        + f". Parameters these data inform: {', '.join(informed) or 'none'}. Fit only those "
          "(priors for them alone, or impep fit observer --params "
        + (",".join(kept) if kept else "NAME,NAME") + ")")


#: Width of a free parameter's move in the flat-likelihood check: its prior's 5-95 % range.
FLAT_RANGE = (0.05, 0.95)

#: The log-likelihood counts as flat in a parameter when it changes by less than this across
#: :data:`FLAT_RANGE` (the others at their starting values).
FLAT_TOLERANCE = 1e-9


def _flat_parameters(loglik: Callable, space: ParameterSpace, start: Sequence[float],
                     ) -> list[str]:
    """Free parameters in which ``loglik`` does not change (by :data:`FLAT_TOLERANCE`) at the
    5 %, 50 % and 95 % points of the prior, the others held at ``start``: the data carry no
    information on them, whatever the design rules said."""
    start = np.asarray(start, dtype=float)
    rows = []
    for j, prior in enumerate(space.priors):
        for q in (FLAT_RANGE[0], 0.5, FLAT_RANGE[1]):
            row = start.copy()
            row[j] = float(prior.ppf(q))
            rows.append(row)
    values = np.asarray(loglik(np.array(rows)), dtype=float).reshape(space.n_params, 3)
    flat = []
    for name, row in zip(space.names, values, strict=True):
        if np.all(np.isfinite(row)) and np.ptp(row) < FLAT_TOLERANCE:
            flat.append(name)
    return flat


def _check_settings(space: ParameterSpace, *, n_walkers: int, n_steps: int, burn: int | None,
                    population_steps: int, max_samples: int, n_predictive: int,
                    pointwise_draws: int) -> None:
    """The sampler settings of :func:`fit_observer`, checked before any subject is fitted (the
    same rules :func:`impep.analysis.mcmc.sample` applies, which would otherwise fail only in the
    population stage, after every subject's fit)."""
    p = space.n_params
    if int(n_walkers) != n_walkers or n_walkers < 2 * p + 2 or n_walkers % 2:
        raise ConfigError(f"n_walkers must be even and >= 2 * n_params + 2 = {2 * p + 2} for "
                          f"{p} free parameters, got {n_walkers}")
    for name, value in (("n_steps", n_steps), ("population_steps", population_steps)):
        if int(value) != value or value < 10:
            raise ConfigError(f"{name} must be an integer >= 10, got {value}")
    if burn is not None and not 0 <= burn < n_steps - 1:
        raise ConfigError(f"burn must be in [0, {n_steps - 2}], got {burn}")
    if int(max_samples) != max_samples or max_samples < 1:
        raise ConfigError(f"max_samples must be an integer >= 1, got {max_samples}")
    for name, value in (("n_predictive", n_predictive), ("pointwise_draws", pointwise_draws)):
        if int(value) != value or value < 0:
            raise ConfigError(f"{name} must be an integer >= 0, got {value}")


def fit_observer(observer: Any, dataset: Any, priors: Mapping[str, Any] | None = None, *,
                 n_walkers: int = 32, n_steps: int = 1500, seed: int = 0,
                 burn: int | None = None, hierarchical: bool = True, fixed: Any = None,
                 scheduler: str | None = None, n_workers: int | None = None,
                 hyperpriors: Mapping[str, Any] | None = None,
                 population_steps: int = 2000, max_samples: int = 1000,
                 n_predictive: int = 20, pointwise_draws: int = 0,
                 profiled: Mapping[str, Sequence[float]] | None = None,
                 progress: Callable[[str, int, int], None] | None = None) -> ObserverFit:
    """Fit an observer's parameters to subjects' time lines with emcee.

    Parameters
    ----------
    observer : observer class, instance, or ``"bistable"`` / ``"audiovisual"``
        :class:`impep.models.observers.BistableCoherenceObserver` or
        :class:`impep.models.observers.AudioVisualDirectionObserver`.
    dataset : mapping, sequence of SubjectData, or a loaded dataset
        ``{subject: (trials, responses)}``, :class:`SubjectData` items, or the
        :class:`impep.analysis.load.Dataset` of ``load_dataset`` (converted by
        :func:`impep.analysis.load.observer_data`).
    priors : mapping of str to scipy.stats frozen distribution, or None
        Priors ``pi0`` of the free parameters (natural scale; the support must match the
        parameter: real line, positive, or (0, 1)). None: :func:`default_priors`.
    n_walkers, n_steps, burn : int
        emcee ensemble size, steps and burn-in (default a third) of each subject's fit.
    seed : int
        Root seed; subject ``n`` uses child ``n`` of ``SeedSequence(seed)``, the population
        stage and the predictive simulations further children. Written into the results.
    hierarchical : bool
        Also sample the population (two-stage, module docstring).
    fixed : parameters dataclass or None
        Values of the parameters not fitted (default: the instance's parameters when an
        instance is given, else the observer's population mean).
    scheduler : str or None
        Where the per-subject fits run: ``"serial"``, ``"local"`` (dask ``LocalCluster``) or a
        dask scheduler address; None: local cluster for two or more subjects on two or more
        CPUs, else serial. Results do not depend on it.
    n_workers : int or None
        Workers of the local cluster.
    hyperpriors : mapping or None
        Priors on ``mu[name]`` / ``sigma[name]``.
    population_steps, max_samples : int
        emcee steps of the population stage; stage-1 samples per subject it uses.
    n_predictive : int
        Posterior draws simulated per subject for the posterior predictive table (0: none).
    pointwise_draws : int
        When > 0, per-trial log-likelihoods on that many draws are stored in each subject's
        ``inference_data`` (for PSIS-LOO / WAIC).
    profiled : mapping of str to grid, or None
        Parameters set per subject by grid maximum likelihood before sampling (default
        :data:`DEFAULT_PROFILED` minus the free ones; ``{}`` for none). Their values are in
        each posterior's ``info["profiled"]`` and used by the predictive simulations.
    progress : callable or None
        ``progress(stage, done, total)`` with stage ``"subjects"`` or ``"population"``.

    Returns
    -------
    ObserverFit

    Raises
    ------
    ConfigError
        On an unknown observer or parameter, a prior with the wrong support, or a setting out
        of range (walkers, steps, population steps, burn-in, predictive draws, scheduler) --
        all checked before any subject is fitted.
    DataError
        When a subject has no trials, a hierarchical fit has fewer than 2 subjects, or some
        subject's trials cannot inform a free parameter (the observer's
        ``uninformed_parameters`` rules: auditory parameters without audio_direction trials,
        slopes with one grating orientation, direction biases without both directions, ...);
        the message names each, what it needs, and the parameters the data do inform
        (:func:`informed_parameters`).

    Notes
    -----
    Besides those design rules, each subject's log-likelihood is evaluated at the 5 %, 50 %
    and 95 % points of each free parameter's prior (the others at their starting values);
    where it changes by less than :data:`FLAT_TOLERANCE`, the fit warns (first in
    ``warnings``; ``flat``): the data do not inform that parameter.
    """
    cls = observer_class(observer)
    if fixed is None:
        fixed = (observer.params if not isinstance(observer, type | str)
                 else cls.population().mean)
    if not isinstance(fixed, cls.params_type):
        raise ConfigError(f"fixed must be {cls.params_type.__name__}, got "
                          f"{type(fixed).__name__}")
    priors = default_priors(cls) if priors is None else dict(priors)
    space = _check_priors(cls, priors)
    subjects = _as_subject_data(dataset, cls)
    if not subjects:
        raise DataError("the dataset has no subjects with trials for this observer")
    labels = [s.subject for s in subjects]
    if len(set(labels)) != len(labels):
        raise DataError(f"subject labels must be unique, got {labels}")
    _check_design(cls, subjects, space.names)
    _check_settings(space, n_walkers=n_walkers, n_steps=n_steps, burn=burn,
                    population_steps=population_steps, max_samples=max_samples,
                    n_predictive=n_predictive, pointwise_draws=pointwise_draws)
    if hierarchical and len(subjects) < 2:
        raise DataError(f"a hierarchical fit needs at least 2 subjects, got {len(subjects)} "
                        f"({', '.join(labels)}); fit per subject (hierarchical=False, "
                        "impep fit observer --no-hierarchical)")
    how = resolve_scheduler(scheduler, len(subjects))
    if profiled is None:
        profiled = {k: v for k, v in DEFAULT_PROFILED.get(cls.__name__, {}).items()
                    if k not in space.names}
    profiled = {str(k): tuple(float(v) for v in grid) for k, grid in profiled.items()}
    for name in profiled:
        if name in space.names or name not in cls.params_type.names():
            raise ConfigError(f"profiled parameter {name!r} must be a parameter of "
                              f"{cls.__name__} that is not sampled")
    root = np.random.SeedSequence(seed)
    children = root.spawn(len(subjects) + 2)
    jobs = [_SubjectJob(cls, fixed, space, data, n_walkers, n_steps, burn,
                        int(child.generate_state(1)[0]), pointwise_draws, profiled)
            for data, child in zip(subjects, children, strict=False)]
    posteriors = map_jobs(_fit_subject, jobs, scheduler=how, n_workers=n_workers,
                          progress=None if progress is None else
                          (lambda done, total: progress("subjects", done, total)))
    per_subject = dict(zip(labels, posteriors, strict=True))
    messages = [f"subject {s}: {m}" for s, p in per_subject.items()
                for m in getattr(p, "warnings", [])]
    population = weights = None
    if hierarchical:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ConvergenceWarning)
            population = population_posterior(
                posteriors, space, hyperpriors=hyperpriors, n_walkers=n_walkers,
                n_steps=population_steps, seed=int(children[-2].generate_state(1)[0]),
                max_samples=max_samples,
                progress=None if progress is None else
                (lambda done, total: progress("population", done, total)))
        messages += [f"population: {w.message}" for w in caught]
        weights = dict(zip(labels, _shrinkage_weights(posteriors, space, population,
                                                      max_samples), strict=True))
    flat: dict[str, tuple[str, ...]] = {}
    for label, posterior in per_subject.items():
        for name in posterior.info.get("flat", ()):
            flat[name] = (*flat.get(name, ()), label)
    flat = {n: flat[n] for n in space.names if n in flat}
    lo, hi = (f"{100 * q:g} %" for q in FLAT_RANGE)
    messages[:0] = [
        f"subject{'s' if len(who) > 1 else ''} {', '.join(who)}: the log-likelihood does not "
        f"change when {name} moves across its prior's {lo} - {hi} range "
        f"({prior.ppf(FLAT_RANGE[0]):.4g} to {prior.ppf(FLAT_RANGE[1]):.4g}): the data do not "
        f"inform {name}, its posterior is its prior"
        for name, prior in zip(space.names, space.priors, strict=True)
        if (who := flat.get(name))]
    fit = ObserverFit(cls.__name__, space.names, fixed, space, tuple(labels), per_subject,
                      population, weights, pd.DataFrame(), int(seed), how, max_samples,
                      messages, flat)
    if n_predictive > 0:
        rng = np.random.default_rng(children[-1])
        tables = []
        for data in subjects:
            flat, w = fit._subject_samples(data.subject)
            tables.append(_predictive(cls, fit.subject_fixed(data.subject), space.names, data,
                                      flat, w, n_predictive, rng))
        fit.posterior_predictive = pd.concat(tables, ignore_index=True)
    return fit
