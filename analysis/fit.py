"""emcee fits of the ch. 3 observers to people: per subject and hierarchical (Fig. 2.2).

The ideal observer of Fig. 2.2 is "interchangeable with a human observer ... and performances
can thus be compared": here its parameters are fitted to each subject's response time lines
through the observer's own likelihood (``loglik`` of :mod:`models.observers`), and to the group.

Model
-----
For subject ``s`` with free parameters ``theta_s`` (natural scale; the others held at
``fixed``), the per-subject posterior is ``p(theta_s | y_s) ~ pi0(theta_s) L_s(theta_s)`` with
``pi0`` the given priors. The hierarchical model puts the population distribution of
:class:`models.observers.PopulationDistribution` on the subjects -- independent normals on the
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
>>> from models.observers import BistableCoherenceObserver, ObserverTrial
>>> observer = BistableCoherenceObserver(seed=0)
>>> trials = [ObserverTrial(orientation_deg=(-45, 45), visual_direction=d)
...           for d in ("left", "right", "up")] * 20
>>> data = {"01": (trials, [observer.simulate(t) for t in trials])}
>>> fit = fit_observer(observer, data, {"coherence_bias": stats.norm(2, 2)},
...                    n_walkers=6, n_steps=200, seed=1, hierarchical=False,
...                    scheduler="serial", n_predictive=5)
>>> lo, hi = fit.per_subject["01"].interval("coherence_bias")
>>> bool(lo < 2.0 < hi)
True
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats
from scipy.special import logsumexp

from analysis.mcmc import ConvergenceWarning, ParameterSpace, Posterior, sample
from analysis.metrics import timeline_measures
from analysis.parallel import map_jobs, resolve_scheduler
from models.errors import ConfigError, DataError
from models.observers import (
    AudioVisualDirectionObserver,
    BistableCoherenceObserver,
    ObserverTrial,
    PopulationDistribution,
)

__all__ = [
    "DEFAULT_FREE",
    "DEFAULT_PROFILED",
    "OBSERVERS",
    "ObserverFit",
    "SubjectData",
    "default_priors",
    "fit_observer",
    "observer_class",
    "population_posterior",
]

#: Observer classes by the short names of ``impep fit observer --model``.
OBSERVERS: dict[str, type] = {
    "bistable": BistableCoherenceObserver,
    "audiovisual": AudioVisualDirectionObserver,
}

#: Parameters fitted by default (the rest are held at the population mean). For the bistable
#: observer: the coherence log-odds terms of Fig. 3.1 / sec. 3.3 and the dwell process; for the
#: audio-visual observer: the auditory judgement and its visual-context weight (Fig. 3.4).
#: ``reaction_s`` is never free by default (its likelihood is piecewise constant at the bin
#: resolution, see :class:`models.observers.AudioVisualDirectionObserver`).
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

_SUPPORT = {"identity": (-math.inf, math.inf), "log": (0.0, math.inf), "logit": (0.0, 1.0)}


@dataclass(frozen=True, eq=False)
class SubjectData:
    """One subject's trials and response time lines for an observer fit.

    Parameters
    ----------
    subject : str
        Participant label.
    trials : tuple of ObserverTrial
        What was shown.
    responses : tuple of tuple of (start_s, end_s, state)
        The recorded time line of each trial.
    """

    subject: str
    trials: tuple[ObserverTrial, ...]
    responses: tuple[tuple, ...]

    def __post_init__(self) -> None:
        if len(self.trials) != len(self.responses):
            raise DataError(f"subject {self.subject}: {len(self.trials)} trials but "
                            f"{len(self.responses)} response time lines")
        if not self.trials:
            raise DataError(f"subject {self.subject} has no trials to fit")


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


def _profile(job: _SubjectJob, prepared) -> dict[str, float]:
    """Grid maximum likelihood of each profiled parameter (others at ``job.fixed``), the
    middle of the best plateau."""
    base = dict(job.fixed.flat())
    chosen: dict[str, float] = {}
    for name, grid in job.profiled.items():
        values = []
        for value in grid:
            try:
                params = job.cls.params_type.from_flat({**base, name: value})
                values.append(float(job.cls.loglik_prepared(params, prepared)))
            except ConfigError:
                values.append(-math.inf)
        values_arr = np.asarray(values)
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
    prepared = job.cls.prepare(list(job.data.trials), [list(r) for r in job.data.responses])
    profiled = _profile(job, prepared) if job.profiled else {}
    base = {**job.fixed.flat(), **profiled}
    params_type = job.cls.params_type
    names = job.space.names

    def params_of(row):
        return params_type.from_flat({**base, **dict(zip(names, map(float, row),
                                                           strict=True))})

    def loglik(row) -> float:
        try:
            value = job.cls.loglik_prepared(params_of(row), prepared)
        except ConfigError:
            return -math.inf
        return float(value) if np.isfinite(value) else -math.inf

    def pointwise(theta) -> np.ndarray:
        return np.stack([np.asarray(job.cls.loglik_prepared(params_of(row), prepared,
                                                            pointwise=True), dtype=float)
                         for row in theta])

    return loglik, pointwise, profiled


def _fit_subject(job: _SubjectJob) -> Posterior:
    loglik, pointwise, profiled = _subject_loglik(job)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConvergenceWarning)
        posterior = sample(loglik, job.space, n_walkers=job.n_walkers, n_steps=job.n_steps,
                           burn=job.burn, seed=job.seed, vectorize=False,
                           start=[job.fixed.flat()[n] for n in job.space.names],
                           pointwise=pointwise if job.pointwise_draws else None,
                           max_pointwise_draws=max(job.pointwise_draws, 1))
    del caught  # recorded in posterior.warnings; not re-emitted from worker processes
    posterior.info["profiled"] = profiled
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

    n_subjects, k = z.shape[:2]
    flat_z = z.reshape(-1, p)
    features = np.hstack([flat_z ** 2, flat_z])  # (S K, 2p): the quadratic form as a product
    log_k = math.log(k)

    @np.errstate(over="ignore", divide="ignore", invalid="ignore")
    def loglik(theta: np.ndarray) -> np.ndarray:
        mu, sigma = theta[:, :p], theta[:, p:]
        precision = 1.0 / sigma ** 2
        coefficients = np.hstack([-0.5 * precision, mu * precision])  # (W, 2p)
        constant = (-0.5 * mu ** 2 * precision - np.log(sigma)).sum(axis=1)
        # log N(z | mu, sigma) - log pi0(z), up to -p/2 log(2 pi), for every walker and sample
        log_w = (features @ coefficients.T).T.reshape(-1, n_subjects, k) + (
            constant[:, None, None] - log_pi0[None])
        top = log_w.max(axis=-1, keepdims=True)  # log-mean-exp over the K samples
        top = np.where(np.isfinite(top), top, 0.0)
        return (np.log(np.exp(log_w - top).sum(axis=-1)) - log_k + top[..., 0]).sum(axis=-1)

    walkers = max(n_walkers + n_walkers % 2, 4 * p + 2)
    return sample(loglik, hyper_space, n_walkers=walkers,
                  n_steps=n_steps, seed=seed, vectorize=True, progress=progress,
                  start=np.concatenate([z.reshape(-1, p).mean(axis=0),
                                        np.maximum(z.mean(axis=1).std(axis=0), 0.05)]))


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
        Convergence warnings of the runs (subject-prefixed).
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
    from analysis.load import observer_data  # a loaded BIDS dataset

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
        :class:`models.observers.BistableCoherenceObserver` or
        :class:`models.observers.AudioVisualDirectionObserver`.
    dataset : mapping, sequence of SubjectData, or a loaded dataset
        ``{subject: (trials, responses)}``, :class:`SubjectData` items, or the
        :class:`analysis.load.Dataset` of ``load_dataset`` (converted by
        :func:`analysis.load.observer_data`).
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
        On an unknown observer or parameter, or a prior with the wrong support.
    DataError
        When a subject has no trials.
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
    how = resolve_scheduler(scheduler, len(jobs))
    posteriors = map_jobs(_fit_subject, jobs, scheduler=how, n_workers=n_workers,
                          progress=None if progress is None else
                          (lambda done, total: progress("subjects", done, total)))
    per_subject = dict(zip(labels, posteriors, strict=True))
    messages = [f"subject {s}: {m}" for s, p in per_subject.items()
                for m in getattr(p, "warnings", [])]
    population = weights = None
    if hierarchical:
        if len(subjects) < 2:
            raise DataError("a hierarchical fit needs at least 2 subjects, got 1")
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
    fit = ObserverFit(cls.__name__, space.names, fixed, space, tuple(labels), per_subject,
                      population, weights, pd.DataFrame(), int(seed), how, max_samples,
                      messages)
    if n_predictive > 0:
        rng = np.random.default_rng(children[-1])
        tables = []
        for data in subjects:
            flat, w = fit._subject_samples(data.subject)
            tables.append(_predictive(cls, fit.subject_fixed(data.subject), space.names, data,
                                      flat, w, n_predictive, rng))
        fit.posterior_predictive = pd.concat(tables, ignore_index=True)
    return fit
