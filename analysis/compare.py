"""Model comparison of gaze strategies: pi_A vs pi_B vs pi_C, weighting vs switching (ch. 5,
sec. 6.2.1).

Sec. 6.2.1 proposes to use people's fixations "for a Bayesian learning process of
switching/weighing of these strategies", comparing "the hypotheses posited by each model". The
models here:

* ``pi_A`` -- active exploration only (eq. 5.1): every other level switched off;
* ``pi_B`` -- exploration and sensory saliency (eq. 5.2): inhibition of return off;
* ``pi_C`` -- the full hierarchy (eqs 5.3-5.5), weighting all levels in one product;
* ``switching`` -- the same levels, but each fixation is driven by one behaviour picked with
  probabilities ``w`` (:func:`impep.analysis.gaze.switching_loglik`).

Each is fitted with :func:`impep.analysis.gaze.fit_hierarchy` (per-fixation log-likelihoods kept)
and
compared by PSIS-LOO or WAIC through ArviZ (:func:`information_criteria`: expected log
predictive density with its standard error, differences with their standard errors, stacking
weights, Pareto-k warnings). Across subjects, :func:`random_effects_bms` treats the model as a
random effect (Stephan et al. 2009; Rigoux et al. 2014): a Dirichlet posterior on the model
frequencies in the population, exceedance probabilities, the Bayesian omnibus risk and the
protected exceedance probabilities. Each subject's log evidence is approximated by its summed
PSIS-LOO elpd (:func:`subject_log_evidence`), which, like the log marginal likelihood, is a
log predictive score that penalises complexity.

No installed library implements the random-effects scheme (pingouin, statsmodels and ArviZ do
not; VBA-toolbox is MATLAB), so the variational iteration of Stephan et al. (2009, eqs 13-14)
and the free energies of Rigoux et al. (2014, appendix) are written here by hand; the
exceedance probabilities are computed by one-dimensional quadrature (Soch & Allefeld 2016),
not by sampling, so they are deterministic.

Examples
--------
>>> import numpy as np
>>> log_evidence = np.array([[0.0, -6.0], [0.0, -5.0], [-1.0, 0.0], [0.0, -8.0]])
>>> bms = random_effects_bms(log_evidence, models=("pi_C", "switching"))
>>> [round(float(v), 2) for v in bms.expected_frequency]
[0.77, 0.23]
>>> bool(bms.exceedance[0] > 0.9)
True
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import arviz as az
import numpy as np
import pandas as pd
from scipy import integrate, special, stats

from impep.analysis.gaze import GazeSequence, HierarchyFit, fit_hierarchy
from impep.analysis.mcmc import Posterior
from impep.models.errors import ConfigError, DataError
from impep.models.hierarchy import HierarchyParams

__all__ = [
    "MODELS",
    "BMSResult",
    "exceedance_probabilities",
    "fit_models",
    "information_criteria",
    "model_levels",
    "random_effects_bms",
    "subject_log_evidence",
]

#: The gaze models compared.
MODELS = ("pi_A", "pi_B", "pi_C", "switching")


def model_levels(model: str, base: HierarchyParams, saliency: Sequence[str]
                 ) -> tuple[HierarchyParams, tuple[str, ...], str]:
    """``(base parameters, free levels, likelihood)`` of a named model.

    Parameters
    ----------
    model : {"pi_A", "pi_B", "pi_C", "switching"}
    base : HierarchyParams
        Starting values; levels a model switches off are set to Beta(1, 1).
    saliency : sequence of str
        Saliency properties with maps in the data.
    """
    names = tuple(saliency)
    if model == "pi_A":
        return base.only("exploration"), ("exploration",), "weighting"
    if model == "pi_B":
        return base.switch_off("ior"), ("exploration", *names), "weighting"
    if model == "pi_C":
        return base, ("exploration", *names, "ior"), "weighting"
    if model == "switching":
        return base, ("exploration", *names, "ior"), "switching"
    raise ConfigError(f"unknown model {model!r}; known: {list(MODELS)}")


def fit_models(data: Any, models: Sequence[str] = MODELS, *,
               base: HierarchyParams | None = None, **fit_options) -> dict[str, HierarchyFit]:
    """Fit each named model with :func:`impep.analysis.gaze.fit_hierarchy` (pointwise kept).

    ``fit_options`` go to :func:`fit_hierarchy` (``n_steps``, ``seed``, ``by_subject``,
    ``scheduler``, ...); every model gets the same seed. ``n_walkers`` is a minimum: a model
    with ``p`` parameters gets at least ``2 p + 2`` walkers.
    """
    sequences = [data] if isinstance(data, GazeSequence) else list(data)
    if not sequences:
        raise DataError("no gaze sequences to compare models on")
    saliency = tuple(sorted(sequences[0].Q))
    base = HierarchyParams() if base is None else base
    for name in saliency:
        if name not in base.saliency:
            base = base.with_saliency(name, 1.0, 1.0)
    fits = {}
    minimum = fit_options.pop("n_walkers", None)
    for model in models:
        params, levels, likelihood = model_levels(model, base, saliency)
        n_params = 2 * len(levels) + (len(levels) if likelihood == "switching" else 0)
        walkers = None if minimum is None else max(int(minimum), 2 * n_params + 2)
        fits[model] = fit_hierarchy(sequences, levels, base=params, model=likelihood,
                                    pointwise=True, n_walkers=walkers, **fit_options)
    return fits


def _inference_data(item: Any, group: str | None):
    if isinstance(item, HierarchyFit):
        item = item._posterior(group)
    if isinstance(item, Posterior):
        item = item.inference_data
    if not hasattr(item, "log_likelihood"):
        raise ConfigError("model comparison needs per-observation log-likelihoods: fit with "
                          "pointwise=True (or give InferenceData with a log_likelihood group)")
    return item


def information_criteria(fits: Mapping[str, Any], *, ic: str = "loo",
                         group: str | None = None) -> pd.DataFrame:
    """Rank models by PSIS-LOO or WAIC (``arviz.compare``), with standard errors.

    Parameters
    ----------
    fits : mapping of str to HierarchyFit, Posterior or InferenceData
        Fitted models on the same observations.
    ic : {"loo", "waic"}
    group : str or None
        Which group of per-subject fits to compare (None: the only one).

    Returns
    -------
    DataFrame
        Index: model; columns ``rank``, ``elpd`` (expected log pointwise predictive density,
        natural log), ``p`` (effective number of parameters), ``elpd_diff`` (to the best),
        ``weight`` (stacking), ``se``, ``dse`` (standard error of the difference),
        ``warning`` (True when Pareto k > 0.7 for some observation, or WAIC's variance
        warning), ``n_obs``.
    """
    if ic not in ("loo", "waic"):
        raise ConfigError(f"ic must be 'loo' or 'waic', got {ic!r}")
    if len(fits) < 2:
        raise ConfigError(f"compare at least two models, got {list(fits)}")
    data = {name: _inference_data(item, group) for name, item in fits.items()}
    sizes = {name: int(d.log_likelihood["obs"].shape[-1]) for name, d in data.items()}
    if len(set(sizes.values())) != 1:
        raise DataError(f"models were fitted on different observations: {sizes}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # reported in the warning column
        table = az.compare(data, ic=ic, scale="log")
    elpd = f"elpd_{ic}"
    p = f"p_{ic}"
    out = pd.DataFrame({
        "rank": table["rank"].astype(int), "elpd": table[elpd].astype(float),
        "p": table[p].astype(float), "elpd_diff": table["elpd_diff"].astype(float),
        "weight": table["weight"].astype(float), "se": table["se"].astype(float),
        "dse": table["dse"].astype(float), "warning": table["warning"].astype(bool),
    }, index=table.index)
    out["n_obs"] = next(iter(sizes.values()))
    out.index.name = "model"
    return out


def subject_log_evidence(fits: Mapping[str, HierarchyFit], *, ic: str = "loo") -> pd.DataFrame:
    """Per subject (rows) and model (columns): the subject's elpd, a log-evidence proxy.

    Parameters
    ----------
    fits : mapping of str to HierarchyFit
        Each fitted with ``by_subject=True`` on the same subjects.
    ic : {"loo", "waic"}
    """
    columns = {}
    subjects = None
    for model, fit in fits.items():
        groups = sorted(fit.posteriors)
        if subjects is None:
            subjects = groups
        elif groups != subjects:
            raise DataError(f"model {model} was fitted on subjects {groups}, others on "
                            f"{subjects}")
        values = []
        for group in groups:
            idata = _inference_data(fit, group)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                result = az.loo(idata) if ic == "loo" else az.waic(idata)
            values.append(float(result[f"elpd_{ic}"]))
        columns[model] = values
    frame = pd.DataFrame(columns, index=pd.Index(subjects, name="subject"))
    return frame


@dataclass(frozen=True)
class BMSResult:
    """Random-effects Bayesian model selection (Stephan et al. 2009; Rigoux et al. 2014).

    Attributes
    ----------
    models : tuple of str
    alpha : ndarray
        Parameters of the Dirichlet posterior on the population's model frequencies.
    expected_frequency : ndarray
        ``alpha / sum(alpha)``.
    exceedance : ndarray
        ``P(r_k > r_j for all j != k | data)`` for each model.
    protected_exceedance : ndarray
        ``(1 - bor) * exceedance + bor / K`` (Rigoux et al. 2014, eq. 7).
    bor : float
        Bayesian omnibus risk: posterior probability that all models are equally frequent.
    assignment : ndarray, shape ``(n_subjects, K)``
        Posterior probability that each subject's data came from each model.
    free_energy : float
        Variational lower bound on the log evidence of the random-effects model.
    """

    models: tuple[str, ...]
    alpha: np.ndarray
    expected_frequency: np.ndarray
    exceedance: np.ndarray
    protected_exceedance: np.ndarray
    bor: float
    assignment: np.ndarray
    free_energy: float

    def table(self) -> pd.DataFrame:
        """One row per model: alpha, expected frequency, exceedance, protected exceedance."""
        return pd.DataFrame({"alpha": self.alpha, "expected_frequency": self.expected_frequency,
                             "exceedance": self.exceedance,
                             "protected_exceedance": self.protected_exceedance},
                            index=pd.Index(self.models, name="model"))


def exceedance_probabilities(alpha) -> np.ndarray:
    """``P(r_k > r_j for all j != k)`` for ``r ~ Dirichlet(alpha)``, by quadrature.

    With ``r = g / sum(g)``, ``g_k ~ Gamma(alpha_k, 1)`` independent, the event is
    ``g_k > g_j`` for all ``j``, so ``xp_k = int_0^inf f_k(x) prod_{j != k} F_j(x) dx`` with
    ``f``, ``F`` the gamma densities and distribution functions (Soch & Allefeld 2016).
    """
    alpha = np.asarray(alpha, dtype=float)
    if alpha.ndim != 1 or alpha.size < 2 or np.any(~np.isfinite(alpha) | (alpha <= 0)):
        raise ConfigError(f"alpha must hold >= 2 positive numbers, got {alpha}")
    out = np.empty(alpha.size)
    upper = float(stats.gamma.ppf(1 - 1e-12, alpha.max())) + 10.0
    for k, a_k in enumerate(alpha):
        others = np.delete(alpha, k)

        def integrand(x, a_k=a_k, others=others):
            return float(stats.gamma.pdf(x, a_k) * np.prod(special.gammainc(others, x)))

        breaks = sorted({float(stats.gamma.ppf(q, a)) for a in alpha for q in (0.01, 0.5, 0.99)})
        value, _ = integrate.quad(integrand, 0.0, upper, points=breaks, limit=200,
                                  epsabs=1e-12, epsrel=1e-10)
        out[k] = value
    return out / out.sum()


def _free_energy(L: np.ndarray, alpha0: np.ndarray, alpha: np.ndarray, z: np.ndarray) -> float:
    """Variational free energy of the random-effects model (Rigoux et al. 2014, A20)."""
    e_log_r = special.digamma(alpha) - special.digamma(alpha.sum())
    with np.errstate(divide="ignore", invalid="ignore"):
        entropy_z = -np.sum(np.where(z > 0, z * np.log(z), 0.0))
    log_joint = (np.sum(z * (L + e_log_r)) + np.sum((alpha0 - 1) * e_log_r)
                 + special.gammaln(alpha0.sum()) - special.gammaln(alpha0).sum())
    entropy_r = (special.gammaln(alpha).sum() - special.gammaln(alpha.sum())
                 - np.sum((alpha - 1) * e_log_r))
    return float(log_joint + entropy_z + entropy_r)


def random_effects_bms(log_evidence, *, models: Sequence[str] | None = None,
                       alpha0: float | Sequence[float] = 1.0, tol: float = 1e-8,
                       max_iter: int = 1000) -> BMSResult:
    """Random-effects Bayesian model selection across subjects.

    Each subject's data come from one model, drawn with population frequencies
    ``r ~ Dirichlet(alpha0)``; the variational Bayes iteration (Stephan et al. 2009)
    alternates ``z_nk ~ exp(L_nk + psi(alpha_k) - psi(sum alpha))`` and
    ``alpha = alpha0 + sum_n z_n``. The Bayesian omnibus risk compares this model's free
    energy with the exact log evidence of the null hypothesis that all frequencies are equal,
    ``sum_n log(mean_k exp(L_nk))`` (Rigoux et al. 2014).

    Parameters
    ----------
    log_evidence : array or DataFrame, shape ``(n_subjects, K)``
        Natural-log model evidence (or a proxy such as elpd) per subject and model; a DataFrame
        gives the model names by its columns.
    models : sequence of str or None
        Model names (default: the DataFrame's columns or ``model0..``).
    alpha0 : float or sequence
        Dirichlet prior (1: uniform over frequencies).

    Returns
    -------
    BMSResult
    """
    if isinstance(log_evidence, pd.DataFrame):
        models = tuple(log_evidence.columns) if models is None else tuple(models)
        log_evidence = log_evidence.to_numpy(dtype=float)
    L = np.asarray(log_evidence, dtype=float)
    if L.ndim != 2 or L.shape[1] < 2 or L.shape[0] < 1:
        raise ConfigError(f"log_evidence must be (n_subjects, n_models >= 2), got {L.shape}")
    if not np.all(np.isfinite(L)):
        raise DataError("log_evidence must be finite")
    n, k = L.shape
    models = tuple(f"model{i}" for i in range(k)) if models is None else tuple(models)
    if len(models) != k:
        raise ConfigError(f"{len(models)} model names for {k} models")
    prior = np.broadcast_to(np.asarray(alpha0, dtype=float), (k,)).copy()
    if np.any(prior <= 0):
        raise ConfigError(f"alpha0 must be > 0, got {alpha0}")
    alpha = prior.copy()
    for _ in range(max_iter):
        log_u = L + special.digamma(alpha) - special.digamma(alpha.sum())
        z = np.exp(log_u - special.logsumexp(log_u, axis=1, keepdims=True))
        new = prior + z.sum(axis=0)
        done = np.max(np.abs(new - alpha)) < tol
        alpha = new
        if done:
            break
    log_u = L + special.digamma(alpha) - special.digamma(alpha.sum())
    z = np.exp(log_u - special.logsumexp(log_u, axis=1, keepdims=True))
    f1 = _free_energy(L, prior, alpha, z)
    f0 = float(np.sum(special.logsumexp(L, axis=1) - math.log(k)))
    bor = float(special.expit(f0 - f1))
    xp = exceedance_probabilities(alpha)
    return BMSResult(models, alpha, alpha / alpha.sum(), xp, (1 - bor) * xp + bor / k, bor, z,
                     f1)
