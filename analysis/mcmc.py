"""emcee sampling with priors, transforms, convergence checks and ArviZ output.

The machinery shared by the observer fits (:mod:`impep.analysis.fit`) and the hierarchy fits
(:mod:`impep.analysis.gaze`): parameters with priors given as :mod:`scipy.stats` frozen
distributions
(the natural, bounded space), sampled by emcee's affine-invariant ensemble in an unconstrained
space (log for a one-sided support, logit for an interval; the Jacobian is part of the density),
started from a Laplace approximation around the posterior mode, moved by emcee's
differential-evolution proposals (80 % ``DEMove``, 20 % ``DESnookerMove``, the mixture of emcee's
"moves" tutorial, whose autocorrelation times are two to three times shorter than the default
stretch move's on the posteriors fitted here), and returned as a
:class:`Posterior` holding the samples, an ArviZ ``InferenceData`` built by ``az.from_emcee``
(plus the natural-space variables), the integrated autocorrelation time, the acceptance
fractions and R-hat / ESS summaries. A chain shorter than 50 autocorrelation times gives a
:class:`ConvergenceWarning`, not an error (emcee's own rule of thumb; Foreman-Mackey et al. 2013).

R-hat here treats each walker as a chain. Walkers of one ensemble are not independent, so the
value is a diagnostic of stationarity across walkers rather than Gelman-Rubin's independent-chain
statistic; the autocorrelation time is the primary convergence check, as emcee recommends.

Examples
--------
>>> from scipy import stats
>>> space = ParameterSpace.from_priors({"mu": stats.norm(0, 10), "sigma": stats.halfnorm(0, 5)})
>>> data = np.array([1.8, 2.4, 1.9, 2.2, 2.1, 1.6, 2.3])
>>> def loglik(theta):  # theta: (n, 2) natural-space rows
...     mu, sigma = theta[:, :1], theta[:, 1:]
...     return stats.norm.logpdf(data, mu, sigma).sum(axis=1)
>>> post = sample(loglik, space, n_walkers=16, n_steps=900, seed=1)
>>> lo, hi = post.interval("mu", 0.9)
>>> bool(lo < 2.04 < hi), post.samples.shape[-1]
(True, 2)
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import arviz as az
import emcee
import numpy as np
import pandas as pd
from scipy import optimize

from impep.models.errors import ConfigError

__all__ = [
    "ConvergenceWarning",
    "ParameterSpace",
    "Posterior",
    "emcee_random_state",
    "sample",
]


class ConvergenceWarning(UserWarning):
    """The chain is too short for a reliable estimate (fewer than 50 autocorrelation times)."""


_TRANSFORMS = ("identity", "log", "neglog", "logit")


def _family(prior) -> tuple[str, list[float], float, float] | None:
    """``(name, shapes, loc, scale)`` of a frozen norm, halfnorm, lognorm, beta, gamma or
    uniform prior; None for other families."""
    dist = getattr(prior, "dist", None)
    name = getattr(dist, "name", None)
    args, kwds = tuple(getattr(prior, "args", ())), dict(getattr(prior, "kwds", {}))
    try:
        shapes = list(args)
        n_shapes = {"norm": 0, "halfnorm": 0, "lognorm": 1, "beta": 2, "gamma": 1,
                    "uniform": 0}.get(name)
        if n_shapes is None:
            return None
        while len(shapes) < n_shapes:
            shapes.append(kwds.pop({"lognorm": "s", "gamma": "a"}.get(name, "ab"[len(shapes)])))
        rest = list(shapes[n_shapes:])
        shapes = [float(v) for v in shapes[:n_shapes]]
        loc = float(rest[0] if rest else kwds.pop("loc", 0.0))
        scale = float(rest[1] if len(rest) > 1 else kwds.pop("scale", 1.0))
        if kwds:
            return None
    except (KeyError, TypeError, ValueError):
        return None
    return name, shapes, loc, scale


def _fast_logpdf(prior) -> Callable[[np.ndarray], np.ndarray]:
    """Closed-form log-density of common frozen scipy.stats priors (scipy's generic ``logpdf``
    costs about 0.3 ms a call, more than a likelihood); other families use ``prior.logpdf``."""
    family = _family(prior)
    if family is None:
        return prior.logpdf
    name, shapes, loc, scale = family
    log_scale = math.log(scale)
    half_log_2pi = 0.5 * math.log(2 * math.pi)

    def logpdf(x):
        y = (np.asarray(x, dtype=float) - loc) / scale
        with np.errstate(divide="ignore", invalid="ignore"):
            if name == "norm":
                out = -0.5 * y * y - half_log_2pi
            elif name == "halfnorm":
                out = np.where(y >= 0, -0.5 * y * y - half_log_2pi + math.log(2.0), -np.inf)
            elif name == "lognorm":
                s_ = shapes[0]
                out = np.where(y > 0, -0.5 * (np.log(y) / s_) ** 2 - np.log(y * s_)
                               - half_log_2pi, -np.inf)
            elif name == "gamma":
                a = shapes[0]
                out = np.where(y > 0, (a - 1) * np.log(y) - y - math.lgamma(a), -np.inf)
            elif name == "beta":
                a, b = shapes
                log_norm = math.lgamma(a) + math.lgamma(b) - math.lgamma(a + b)
                out = np.where((y > 0) & (y < 1), (a - 1) * np.log(y) + (b - 1) * np.log1p(-y)
                               - log_norm, -np.inf)
            else:  # uniform
                out = np.where((y >= 0) & (y <= 1), 0.0, -np.inf)
        return out - log_scale

    return logpdf


def _transform_of(prior) -> tuple[str, float, float]:
    try:
        low, high = (float(v) for v in prior.support())
    except (AttributeError, TypeError) as exc:
        raise ConfigError(f"a prior must be a frozen scipy.stats distribution with .support() "
                          f"and .logpdf(), got {prior!r}") from exc
    if math.isinf(low) and math.isinf(high):
        return "identity", low, high
    if math.isinf(high):
        return "log", low, high
    if math.isinf(low):
        return "neglog", low, high
    return "logit", low, high


@dataclass(frozen=True, eq=False)
class _VectorPrior:
    """Column groups of a parameter space for :meth:`ParameterSpace.log_prior`: per family the
    columns and their constants; the columns of other families; the Jacobian columns."""

    families: tuple[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
                    ...]  # (name, columns, loc, scale, shape a, shape b)
    generic: tuple[int, ...]
    log: np.ndarray  # columns with a log or neglog transform (Jacobian: + z)
    logit: np.ndarray  # columns with a logit transform
    log_width: np.ndarray  # log(high - low) of the logit columns

    @classmethod
    def build(cls, priors, transforms) -> _VectorPrior:
        groups: dict[str, list] = {}
        generic = []
        for j, prior in enumerate(priors):
            family = _family(prior)
            if family is None:
                generic.append(j)
                continue
            name, shapes, loc, scale = family
            groups.setdefault(name, []).append((j, loc, scale, *(shapes + [1.0, 1.0])[:2]))
        families = tuple((name, np.array([r[0] for r in rows]),
                          *(np.array([r[k] for r in rows], dtype=float) for k in range(1, 5)))
                         for name, rows in groups.items())
        log = np.array([j for j, t in enumerate(transforms) if t[0] in ("log", "neglog")],
                       dtype=int)
        logit = np.array([j for j, t in enumerate(transforms) if t[0] == "logit"], dtype=int)
        width = np.array([math.log(t[2] - t[1]) for t in transforms if t[0] == "logit"])
        return cls(families, tuple(generic), log, logit, width)


def _vector_log_prior(vector: _VectorPrior, theta: np.ndarray) -> np.ndarray:
    """Sum over the closed-form families of :class:`_VectorPrior` of the log densities (the
    formulas of :func:`_fast_logpdf`, on all of a family's columns at once)."""
    from scipy.special import betaln, gammaln

    total = np.zeros(theta.shape[:-1])
    half_log_2pi = 0.5 * math.log(2 * math.pi)
    for name, columns, loc, scale, a, b in vector.families:
        y = (theta[..., columns] - loc) / scale
        if name == "norm":
            out = -0.5 * y * y - half_log_2pi
        elif name == "halfnorm":
            out = np.where(y >= 0, -0.5 * y * y - half_log_2pi + math.log(2.0), -np.inf)
        elif name == "lognorm":
            out = np.where(y > 0, -0.5 * (np.log(y) / a) ** 2 - np.log(y * a) - half_log_2pi,
                           -np.inf)
        elif name == "gamma":
            out = np.where(y > 0, (a - 1) * np.log(y) - y - gammaln(a), -np.inf)
        elif name == "beta":
            out = np.where((y > 0) & (y < 1), (a - 1) * np.log(y) + (b - 1) * np.log1p(-y)
                           - betaln(a, b), -np.inf)
        else:  # uniform
            out = np.where((y >= 0) & (y <= 1), 0.0, -np.inf)
        total = total + (out - np.log(scale)).sum(axis=-1)
    return total


@dataclass(frozen=True, eq=False)
class ParameterSpace:
    """Named parameters with priors, and the map to the unconstrained space emcee samples.

    Parameters
    ----------
    names : tuple of str
        Parameter names, in vector order.
    priors : tuple of scipy.stats frozen distributions
        One prior per parameter on its natural scale; its support picks the transform:
        ``(-inf, inf)`` identity, ``(a, inf)`` ``z = log(x - a)``, ``(-inf, b)``
        ``z = log(b - x)``, ``(a, b)`` ``z = logit((x - a) / (b - a))``.
    """

    names: tuple[str, ...]
    priors: tuple[Any, ...]
    transforms: tuple[tuple[str, float, float], ...] = field(init=False)
    _logpdfs: tuple[Callable, ...] = field(init=False, repr=False)
    _vector: Any = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if len(self.names) != len(self.priors) or not self.names:
            raise ConfigError(f"need one prior per parameter, got {len(self.names)} names and "
                              f"{len(self.priors)} priors")
        if len(set(self.names)) != len(self.names):
            raise ConfigError(f"parameter names must be unique, got {list(self.names)}")
        object.__setattr__(self, "transforms", tuple(_transform_of(p) for p in self.priors))
        object.__setattr__(self, "_logpdfs", tuple(_fast_logpdf(p) for p in self.priors))
        object.__setattr__(self, "_vector", _VectorPrior.build(self.priors, self.transforms))

    @classmethod
    def from_priors(cls, priors: Mapping[str, Any]) -> ParameterSpace:
        """A space from ``{name: frozen scipy.stats distribution}`` (insertion order kept)."""
        return cls(tuple(priors), tuple(priors.values()))

    @property
    def n_params(self) -> int:
        return len(self.names)

    @property
    def unconstrained_names(self) -> tuple[str, ...]:
        """Names of the sampled coordinates: ``log(x)``, ``logit(x)``, ... ."""
        labels = {"identity": "{}", "log": "log({})", "neglog": "log(-{})", "logit": "logit({})"}
        return tuple(labels[t[0]].format(n) for n, t in zip(self.names, self.transforms,
                                                            strict=True))

    def to_natural(self, z) -> np.ndarray:
        """Map unconstrained rows ``z`` (..., p) to the natural space."""
        z = np.asarray(z, dtype=float)
        out = np.empty_like(z)
        for j, (kind, low, high) in enumerate(self.transforms):
            v = z[..., j]
            if kind == "identity":
                out[..., j] = v
            elif kind == "log":
                out[..., j] = low + np.exp(v)
            elif kind == "neglog":
                out[..., j] = high - np.exp(v)
            else:
                out[..., j] = low + (high - low) / (1.0 + np.exp(-v))
        return out

    def to_unconstrained(self, theta) -> np.ndarray:
        """Map natural-space rows ``theta`` (..., p) to the unconstrained space."""
        theta = np.asarray(theta, dtype=float)
        out = np.empty_like(theta)
        with np.errstate(divide="ignore", invalid="ignore"):
            for j, (kind, low, high) in enumerate(self.transforms):
                v = theta[..., j]
                if kind == "identity":
                    out[..., j] = v
                elif kind == "log":
                    out[..., j] = np.log(v - low)
                elif kind == "neglog":
                    out[..., j] = np.log(high - v)
                else:
                    u = (v - low) / (high - low)
                    out[..., j] = np.log(u) - np.log1p(-u)
        return out

    def log_prior(self, z) -> np.ndarray:
        """Log prior density of unconstrained rows ``z`` (..., p), Jacobian included.

        Priors of one common family (normal, half-normal, log-normal, gamma, beta, uniform)
        are evaluated together, as columns, in closed form (the sampler calls this once per
        half-ensemble); the others column by column through their ``logpdf``.
        """
        z = np.asarray(z, dtype=float)
        theta = self.to_natural(z)
        with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
            total = _vector_log_prior(self._vector, theta)
            for j in self._vector.generic:
                total = total + self._logpdfs[j](theta[..., j])
            jac = self._vector
            if jac.log.size:
                total = total + z[..., jac.log].sum(axis=-1)
            if jac.logit.size:
                v = z[..., jac.logit]
                total = total + (jac.log_width - np.logaddexp(0.0, -v)
                                 - np.logaddexp(0.0, v)).sum(axis=-1)
        return np.where(np.isfinite(total), total, -np.inf)

    def prior_draws(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` natural-space draws from the priors, shape ``(n, p)``."""
        return np.column_stack([np.asarray(p.rvs(size=n, random_state=rng), dtype=float)
                                for p in self.priors])


def emcee_random_state(seed: np.random.SeedSequence | int) -> tuple:
    """A legacy ``RandomState`` state for emcee, derived from ``seed`` (no global state)."""
    seq = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    return np.random.RandomState(np.random.MT19937(seq)).get_state()


@dataclass(eq=False)
class Posterior:
    """Samples and diagnostics of one emcee run.

    Attributes
    ----------
    space : ParameterSpace
        The parameters and priors.
    samples : ndarray, shape ``(n_walkers, n_draws, n_params)``
        Natural-space samples after burn-in and thinning.
    log_prob : ndarray, shape ``(n_walkers, n_draws)``
        Log posterior (unconstrained space) of each kept sample.
    acceptance_fraction : ndarray, shape ``(n_walkers,)``
    autocorr_time : ndarray, shape ``(n_params,)``
        Integrated autocorrelation time of each unconstrained coordinate, in steps, estimated
        on the post-burn-in chain (emcee's ``get_autocorr_time(tol=0)``).
    inference_data : arviz.InferenceData
        ``az.from_emcee`` output restricted to the kept draws, with the natural-space variables
        added to the posterior group (and a ``log_likelihood`` group when one was computed).
    n_steps, burn, thin : int
        Steps run, steps discarded, thinning factor.
    seed : int
        The seed the run was started from.
    converged : bool
        True when the kept chain spans at least 50 autocorrelation times of every coordinate.
    warnings : list of str
        The convergence warnings the run gave.
    info : dict
        Anything the caller attaches (e.g. parameters profiled before sampling).
    """

    space: ParameterSpace
    samples: np.ndarray
    log_prob: np.ndarray
    acceptance_fraction: np.ndarray
    autocorr_time: np.ndarray
    inference_data: Any
    n_steps: int
    burn: int
    thin: int
    seed: int
    converged: bool
    warnings: list[str] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def names(self) -> tuple[str, ...]:
        return self.space.names

    def flat(self) -> np.ndarray:
        """All kept samples as ``(n_walkers * n_draws, n_params)``."""
        return self.samples.reshape(-1, self.samples.shape[-1])

    def column(self, name: str) -> np.ndarray:
        """Flat samples of one parameter."""
        if name not in self.names:
            raise ConfigError(f"unknown parameter {name!r}; known: {list(self.names)}")
        return self.flat()[:, self.names.index(name)]

    def interval(self, name: str, prob: float = 0.9) -> tuple[float, float]:
        """Equal-tailed credible interval of ``name`` with probability ``prob``."""
        values = self.column(name)
        return (float(np.quantile(values, (1 - prob) / 2)),
                float(np.quantile(values, 1 - (1 - prob) / 2)))

    def mean(self) -> dict[str, float]:
        """Posterior mean of each parameter."""
        return {n: float(v) for n, v in zip(self.names, self.flat().mean(axis=0), strict=True)}

    def summary(self, prob: float = 0.9) -> pd.DataFrame:
        """Mean, SD, equal-tailed interval, ESS (bulk, tail), R-hat and tau per parameter."""
        lo_q, hi_q = (1 - prob) / 2, 1 - (1 - prob) / 2
        flat = self.flat()
        table = az.summary(self.inference_data, var_names=list(self.names), kind="diagnostics")
        rows = []
        for j, name in enumerate(self.names):
            rows.append({
                "parameter": name,
                "mean": float(flat[:, j].mean()),
                "sd": float(flat[:, j].std(ddof=1)),
                f"q{100 * lo_q:g}": float(np.quantile(flat[:, j], lo_q)),
                f"q{100 * hi_q:g}": float(np.quantile(flat[:, j], hi_q)),
                "ess_bulk": float(table.loc[name, "ess_bulk"]),
                "ess_tail": float(table.loc[name, "ess_tail"]),
                "r_hat": float(table.loc[name, "r_hat"]),
                "tau": float(self.autocorr_time[j]),
            })
        return pd.DataFrame(rows).set_index("parameter")


def _vectorised(log_likelihood: Callable, vectorize: bool) -> Callable[[np.ndarray], np.ndarray]:
    if vectorize:
        return lambda theta: np.asarray(log_likelihood(theta), dtype=float).reshape(-1)
    return lambda theta: np.array([float(log_likelihood(row)) for row in theta])


def _laplace_start(log_post: Callable[[np.ndarray], np.ndarray], z_map: np.ndarray,
                   n_walkers: int, rng: np.random.Generator) -> np.ndarray:
    """Walkers drawn from the Laplace approximation (finite-difference Hessian) at the mode."""
    p = z_map.size
    h = 1e-3 * np.maximum(1.0, np.abs(z_map))
    points = [z_map]
    pairs = [(i, j) for i in range(p) for j in range(i, p)]
    for i, j in pairs:
        for si, sj in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
            z = z_map.copy()
            z[i] += si * h[i]
            z[j] += sj * h[j]
            points.append(z)
    values = log_post(np.array(points))
    hessian = np.zeros((p, p))
    for n, (i, j) in enumerate(pairs):
        f_pp, f_pm, f_mp, f_mm = values[1 + 4 * n: 5 + 4 * n]
        hessian[i, j] = hessian[j, i] = (f_pp - f_pm - f_mp + f_mm) / (4 * h[i] * h[j])
    cov = None
    if np.all(np.isfinite(hessian)):
        try:
            cov = np.linalg.inv(-hessian)
            np.linalg.cholesky(cov)
        except np.linalg.LinAlgError:
            cov = None
    if cov is None:
        cov = np.diag(np.full(p, 0.1 ** 2))
    walkers = rng.multivariate_normal(z_map, cov, size=n_walkers, method="cholesky")
    bad = ~np.isfinite(log_post(walkers))
    if np.any(bad):  # keep every walker inside the support
        walkers[bad] = z_map + 1e-3 * rng.standard_normal((int(bad.sum()), p))
    return walkers


def _find_mode(log_post: Callable[[np.ndarray], np.ndarray], space: ParameterSpace,
               rng: np.random.Generator, n_candidates: int, start=None,
               log_post_one: Callable[[np.ndarray], float] | None = None) -> np.ndarray:
    if start is not None:
        candidates = space.to_unconstrained(np.atleast_2d(np.asarray(start, dtype=float)))
    else:
        candidates = space.to_unconstrained(space.prior_draws(n_candidates, rng))
        candidates = candidates[np.all(np.isfinite(candidates), axis=1)]
    values = log_post(candidates) if len(candidates) else np.array([])
    if not np.any(np.isfinite(values)):
        raise ConfigError("no starting point with a finite posterior density: check that the "
                          "priors' supports match the parameters the likelihood accepts")
    best = candidates[int(np.nanargmax(np.where(np.isfinite(values), values, -np.inf)))]

    def negative(z):
        value = log_post(z[None, :])[0] if log_post_one is None else log_post_one(z)
        return -value if np.isfinite(value) else 1e300

    # only a start near the mode is needed: the Laplace ball and burn-in do the rest
    result = optimize.minimize(negative, best, method="Nelder-Mead",
                               options={"maxiter": 100 * best.size, "xatol": 1e-3,
                                        "fatol": 1e-3})
    return result.x if result.fun <= negative(best) else best


def sample(log_likelihood: Callable, space: ParameterSpace, *, n_walkers: int = 32,
           n_steps: int = 2000, burn: int | None = None, thin: int = 1, seed: int = 0,
           vectorize: bool = True, start=None, n_candidates: int = 256,
           progress: Callable[[int, int], None] | None = None,
           pointwise: Callable[[np.ndarray], np.ndarray] | None = None,
           max_pointwise_draws: int = 4000, moves: str = "de",
           log_likelihood_one: Callable[[np.ndarray], float] | None = None) -> Posterior:
    """Sample the posterior ``prior(theta) * likelihood(theta)`` with emcee.

    Parameters
    ----------
    log_likelihood : callable
        ``theta (n, p) -> (n,)`` natural-space log-likelihoods when ``vectorize`` (one call per
        ensemble half-step), else ``theta (p,) -> float``. Must return ``-inf`` (not raise)
        where the likelihood is zero.
    space : ParameterSpace
        Names, priors and transforms.
    n_walkers : int
        Ensemble size, >= 2 p + 2 (emcee needs more walkers than twice the dimension).
    n_steps : int
        Ensemble steps, >= 10.
    burn : int or None
        Steps discarded as burn-in (default ``n_steps // 3``).
    thin : int
        Keep every ``thin``-th step after burn-in.
    seed : int
        Seeds the start and emcee's moves; the same seed gives the same samples.
    start : array or None
        Natural-space starting point for the mode search (default: the best of
        ``n_candidates`` prior draws).
    progress : callable or None
        Called as ``progress(step, n_steps)`` after each step.
    pointwise : callable or None
        ``theta (n, p) -> (n, n_obs)`` pointwise log-likelihoods; evaluated on at most
        ``max_pointwise_draws`` kept samples (further thinned evenly) and stored as the
        ``log_likelihood`` group (variable ``obs``) for PSIS-LOO / WAIC.
    moves : {"de", "stretch"}
        emcee proposals: the differential-evolution mixture (default) or the stretch move.
    log_likelihood_one : callable or None
        ``theta (p,) -> float``, used for the mode search when a single evaluation is much
        cheaper than a vectorised call (a compiled batch of fixed width).

    Returns
    -------
    Posterior

    Warns
    -----
    ConvergenceWarning
        When the kept chain is shorter than 50 integrated autocorrelation times.
    """
    p = space.n_params
    if n_walkers < 2 * p + 2 or n_walkers % 2:
        raise ConfigError(f"n_walkers must be even and >= 2 * n_params + 2 = {2 * p + 2}, "
                          f"got {n_walkers}")
    if n_steps < 10:
        raise ConfigError(f"n_steps must be >= 10, got {n_steps}")
    burn = n_steps // 3 if burn is None else int(burn)
    if not 0 <= burn < n_steps - 1:
        raise ConfigError(f"burn must be in [0, {n_steps - 2}], got {burn}")
    if thin < 1:
        raise ConfigError(f"thin must be >= 1, got {thin}")
    root = np.random.SeedSequence(seed)
    start_seq, emcee_seq = root.spawn(2)
    rng = np.random.default_rng(start_seq)
    loglik = _vectorised(log_likelihood, vectorize)

    def log_post(z: np.ndarray) -> np.ndarray:
        z = np.atleast_2d(z)
        lp = space.log_prior(z)
        out = np.full(z.shape[0], -np.inf)
        ok = np.isfinite(lp)
        if np.any(ok):
            ll = loglik(space.to_natural(z[ok]))
            out[ok] = lp[ok] + np.where(np.isnan(ll), -np.inf, ll)
        return out

    log_post_one = None
    if log_likelihood_one is not None:
        def log_post_one(z: np.ndarray) -> float:
            lp = float(space.log_prior(z[None, :])[0])
            if not np.isfinite(lp):
                return -np.inf
            value = float(log_likelihood_one(space.to_natural(z[None, :])[0]))
            return lp + value if np.isfinite(value) else -np.inf

    z_map = _find_mode(log_post, space, rng, n_candidates, start, log_post_one)
    p0 = _laplace_start(log_post, z_map, n_walkers, rng)
    if moves not in ("de", "stretch"):
        raise ConfigError(f"moves must be 'de' or 'stretch', got {moves!r}")
    proposal = ([(emcee.moves.DEMove(), 0.8), (emcee.moves.DESnookerMove(), 0.2)]
                if moves == "de" else None)
    sampler = emcee.EnsembleSampler(n_walkers, p, log_post, vectorize=True, moves=proposal)
    sampler.random_state = emcee_random_state(emcee_seq)
    for step, _ in enumerate(sampler.sample(p0, iterations=n_steps), start=1):
        if progress is not None:
            progress(step, n_steps)

    chain = sampler.get_chain(discard=burn, thin=thin)  # (draws, walkers, p)
    with np.errstate(invalid="ignore", divide="ignore"):
        tau = emcee.autocorr.integrated_time(sampler.get_chain(discard=burn), tol=0,
                                             quiet=True)
    kept_steps = n_steps - burn
    converged = bool(np.all(np.isfinite(tau)) and kept_steps >= 50 * np.max(tau))
    messages = []
    if not np.all(np.isfinite(tau)):
        messages.append(f"the autocorrelation time could not be estimated (tau = {tau}): the "
                        f"chain is stuck or constant; check the likelihood and the priors")
    elif not converged:
        messages.append(
            f"chain of {kept_steps} post-burn-in steps is shorter than 50 autocorrelation "
            f"times (max tau = {np.max(tau):.1f} steps): run at least "
            f"{int(np.ceil(50 * np.max(tau))) + burn} steps for reliable estimates")
    if messages:
        warnings.warn(messages[-1], ConvergenceWarning, stacklevel=2)
    natural = space.to_natural(chain).swapaxes(0, 1)  # (walkers, draws, p)
    log_prob = sampler.get_log_prob(discard=burn, thin=thin).T
    idata = _inference_data(sampler, space, burn, thin, natural)
    if pointwise is not None:
        idata = _with_log_likelihood(idata, natural, pointwise, max_pointwise_draws)
    return Posterior(space=space, samples=natural, log_prob=log_prob,
                     acceptance_fraction=np.asarray(sampler.acceptance_fraction),
                     autocorr_time=np.asarray(tau, dtype=float), inference_data=idata,
                     n_steps=n_steps, burn=burn, thin=thin, seed=int(seed), converged=converged,
                     warnings=messages)


def _inference_data(sampler, space: ParameterSpace, burn: int, thin: int, natural: np.ndarray):
    idata = az.from_emcee(sampler, var_names=list(space.unconstrained_names))
    idata = idata.sel(draw=slice(burn, None, thin))
    draws = np.arange(natural.shape[1])
    for group in idata.groups():
        dataset = idata[group]
        if "draw" in dataset.dims:
            idata[group] = dataset.assign_coords(draw=draws)
    for j, name in enumerate(space.names):
        if name not in space.unconstrained_names:
            idata.posterior[name] = (("chain", "draw"), natural[:, :, j])
    return idata


def _with_log_likelihood(idata, natural: np.ndarray, pointwise: Callable, max_draws: int):
    n_walkers, n_draws, p = natural.shape
    step = max(1, int(np.ceil(n_walkers * n_draws / max_draws)))
    keep = np.arange(0, n_draws, step)
    idata = idata.isel(draw=keep)
    idata = az.InferenceData(**{g: idata[g].assign_coords(draw=np.arange(keep.size))
                                for g in idata.groups()})
    values = np.asarray(pointwise(natural[:, keep].reshape(-1, p)), dtype=float)
    values = values.reshape(n_walkers, keep.size, -1)
    idata.add_groups(log_likelihood={"obs": values}, dims={"obs": ["obs_id"]})
    return idata
