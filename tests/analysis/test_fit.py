"""Tests of analysis.mcmc and analysis.fit: transforms, sampling, observer fits and recovery."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy import integrate, stats

from impep.analysis.fit import default_priors, fit_observer
from impep.analysis.mcmc import ConvergenceWarning, ParameterSpace, _fast_logpdf, sample
from impep.models.errors import ConfigError
from impep.models.observers import (
    BistableCoherenceObserver,
    BistableCoherenceParams,
    ObserverTrial,
    PopulationDistribution,
)


@pytest.mark.parametrize("prior", [stats.norm(1, 2), stats.lognorm(0.7, scale=2.0),
                                   stats.beta(2.0, 5.0), stats.halfnorm(0, 1.5),
                                   stats.gamma(3.0, scale=0.5), stats.uniform(-1, 3)])
def test_prior_density_in_the_sampled_space_integrates_to_one(prior):
    space = ParameterSpace.from_priors({"x": prior})
    total, _ = integrate.quad(lambda z: np.exp(space.log_prior(np.array([[z]]))[0]), -40, 40,
                              limit=400)
    assert total == pytest.approx(1.0, abs=1e-6)
    x = np.linspace(*np.clip(prior.support(), -5, 5), 13)[1:-1]
    with np.errstate(all="ignore"):
        np.testing.assert_allclose(_fast_logpdf(prior)(x), prior.logpdf(x), rtol=1e-10)


@given(st.floats(-5, 5))
def test_transforms_round_trip(z):
    space = ParameterSpace.from_priors({"a": stats.norm(), "b": stats.lognorm(1.0),
                                        "c": stats.beta(2, 2)})
    row = np.array([[z, z, z]])
    np.testing.assert_allclose(space.to_unconstrained(space.to_natural(row)), row, atol=1e-7)


def test_conjugate_normal_posterior_and_determinism():
    rng = np.random.default_rng(3)
    data = rng.normal(1.5, 1.0, 40)
    space = ParameterSpace.from_priors({"mu": stats.norm(0, 10)})

    def loglik(theta):
        return stats.norm.logpdf(data[None, :], theta[:, :1], 1.0).sum(axis=1)

    post = sample(loglik, space, n_walkers=8, n_steps=1500, seed=5)
    precision = 1 / 100 + data.size
    mean = data.sum() / precision
    assert post.column("mu").mean() == pytest.approx(mean, abs=0.02)
    assert post.column("mu").std() == pytest.approx(precision ** -0.5, rel=0.1)
    assert post.converged and post.summary().loc["mu", "r_hat"] < 1.05
    assert 0.2 < post.acceptance_fraction.mean() < 0.9
    again = sample(loglik, space, n_walkers=8, n_steps=1500, seed=5)
    np.testing.assert_array_equal(post.samples, again.samples)
    assert "mu" in post.inference_data.posterior


def test_short_chain_warns_and_bad_settings_raise():
    space = ParameterSpace.from_priors({"mu": stats.norm(0, 1), "s": stats.lognorm(1.0)})
    with pytest.warns(ConvergenceWarning, match="50 autocorrelation times"):
        post = sample(lambda th: np.zeros(len(th)), space, n_walkers=6, n_steps=20, seed=0)
    assert not post.converged and post.warnings
    with pytest.raises(ConfigError, match="n_walkers"):
        sample(lambda th: np.zeros(len(th)), space, n_walkers=4, n_steps=50)
    with pytest.raises(ConfigError, match="support"):
        fit_observer(BistableCoherenceObserver, {}, {"mean_dwell_s": stats.norm(4, 1)})


def _study(truth: PopulationDistribution, n: int, seed: int):
    subjects = truth.draw(n, rng=seed)
    rng = np.random.default_rng(seed + 1)
    trials = [ObserverTrial(orientation_deg=o, visual_direction=d)
              for o in [(-23, 45), (-45, 45), (-68, -45), (-90, 90)]
              for d in ("left", "right", "up")] * 2
    return {f"{k + 1:02d}": (trials, [BistableCoherenceObserver(p).simulate(t, rng)
                                      for t in trials]) for k, p in enumerate(subjects)}


@pytest.mark.slow
def test_hierarchical_recovery_of_a_12_subject_study():
    truth = PopulationDistribution(BistableCoherenceParams(),
                                   {"coherence_bias": 0.5, "horizontal_bias": 0.3})
    data = _study(truth, 12, seed=12)
    priors = {"coherence_bias": stats.norm(2, 2), "horizontal_bias": stats.norm(0.5, 2)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        fit = fit_observer(BistableCoherenceObserver, data, priors, n_walkers=8, n_steps=300,
                           seed=3, scheduler="serial", n_predictive=4, population_steps=1000)
    recovery = fit.recovery(truth, prob=0.9)
    assert list(recovery["parameter"]) == ["coherence_bias", "horizontal_bias"]
    # Not "every 90 % interval covers" (a chain is not bit-identical across CPUs, and four
    # intervals all cover with probability 0.66 even when calibrated): z-scores in posterior
    # SDs. Over data seeds 12-15 the population means' z had SD 1.2 (largest |z| 2.2), so
    # they get 5 SDs: 4.2 of their own SDs, or 3.8 if the intervals are as under-calibrated
    # as issue 23 measured (80 % at a nominal 90 %, SDs 1.3 times too small): a 1e-4 tail.
    # The SD's z -- against the population's and the drawn sample's spread, which 12
    # subjects inform -- had SD 0.6 (largest 1.2): 4 SDs are more than 6 of their own.
    drawn = truth.draw(12, rng=12)
    for _, row in recovery.iterrows():
        mu = fit.population.column(f"mu[{row.parameter}]")
        sigma = fit.population.column(f"sigma[{row.parameter}]")
        spread = np.std([getattr(p, row.parameter) for p in drawn], ddof=1)
        z = {"mu": (mu.mean() - row.true_mu) / mu.std(),
             "sigma": (sigma.mean() - row.true_sigma) / sigma.std(),
             "spread": (sigma.mean() - spread) / sigma.std()}
        assert abs(z["mu"]) < 5 and abs(z["sigma"]) < 4 and abs(z["spread"]) < 4, (
            row.parameter, z, recovery)
    table = fit.subject_table()
    assert set(table.subject) == set(data) and (table.weights_ess > 50).all(), (
        table.weights_ess.min())
    # shrinkage itself is checked exactly, against the closed form, in
    # test_shrinkage_weights_give_the_normal_normal_posterior (the spread of 12 shrunk means
    # is below the prior-only one only on average)
    pivot = table[table.parameter == "coherence_bias"]
    ppc = fit.posterior_predictive
    assert len(ppc) == 12 * 24
    assert np.corrcoef(ppc.observed_percent_a, ppc.predicted_percent_a)[0, 1] > 0.6
    assert fit.subject_parameters("01").coherence_bias == pytest.approx(
        pivot[pivot.subject == "01"]["mean"].item())


def test_shrinkage_weights_give_the_normal_normal_posterior():
    """Reweighting a subject's stage-1 samples (likelihood N(y | z, e) under pi0 = N(0, tau))
    by N(z | mu, sigma) / pi0(z) gives the posterior under the population prior: normal with
    precision 1/e^2 + 1/sigma^2 and mean (y/e^2 + mu/sigma^2) / precision, closer to mu than
    the prior-only mean -- shrinkage, deterministically (stratified quantiles, not draws)."""
    from types import SimpleNamespace

    from impep.analysis.fit import _shrinkage_weights

    tau, e, mu, sigma = 3.0, 0.8, -1.0, 0.6
    space = ParameterSpace.from_priors({"x": stats.norm(0.0, tau)})
    k = np.arange(4000)
    per_subject, expected = [], []
    for y in (2.0, -0.5, 0.3):
        alone_precision = 1 / e**2 + 1 / tau**2  # the stage-1 posterior, normal-normal
        alone_mean = y / e**2 / alone_precision
        z = alone_mean + stats.norm.ppf((k + 0.5) / k.size) / math.sqrt(alone_precision)
        per_subject.append(SimpleNamespace(flat=lambda z=z: z[:, None]))
        precision = 1 / e**2 + 1 / sigma**2
        expected.append(((y / e**2 + mu / sigma**2) / precision, precision ** -0.5,
                         alone_mean))
    population = SimpleNamespace(flat=lambda: np.tile([mu, sigma], (7, 1)))  # a point mass
    weights = _shrinkage_weights(per_subject, space, population, max_samples=k.size)
    for w, posterior, (mean, sd, alone_mean) in zip(weights, per_subject, expected,
                                                    strict=True):
        z = posterior.flat()[:, 0]
        assert w.sum() == pytest.approx(1.0) and np.all(w >= 0)
        shrunk = np.sum(w * z)
        assert shrunk == pytest.approx(mean, abs=1e-3), (shrunk, mean)
        assert math.sqrt(np.sum(w * (z - shrunk) ** 2)) == pytest.approx(sd, rel=1e-2)
        assert abs(shrunk - mu) < abs(alone_mean - mu)


@pytest.mark.slow
def test_dask_local_cluster_gives_the_serial_results():
    data = _study(BistableCoherenceObserver.population(), 3, seed=2)
    priors = default_priors(BistableCoherenceObserver, ("coherence_bias",))
    options = dict(n_walkers=4, n_steps=40, seed=9, hierarchical=False, n_predictive=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        serial = fit_observer(BistableCoherenceObserver, data, priors, scheduler="serial",
                              **options)
        parallel = fit_observer(BistableCoherenceObserver, data, priors, scheduler="local",
                                n_workers=2, **options)
    assert parallel.scheduler == "local"
    for subject in data:
        np.testing.assert_array_equal(serial.per_subject[subject].samples,
                                      parallel.per_subject[subject].samples)


# ------------------------------------------------------------------ the audio-visual observer
def _context_study(population: PopulationDistribution, n: int, seed: int):
    """A simulated first context experiment (sec. 3.2.2): per subject 60 trials of alternating
    panned sound, visual context left / right / none on the -45/+45 gratings."""
    from impep.models.observers import AudioVisualDirectionObserver

    t = np.arange(0.0, 30.0 + 0.025, 0.05)
    theta0 = math.atan2(28.0, 36.0)
    trials = []
    for first in ("lr", "rl"):
        phase = np.mod(t, 10.0)
        tri = np.where(phase < 5.0, phase, 10.0 - phase) * 2.0
        azimuth = np.radians(5.0 - tri if first == "lr" else tri - 5.0)
        x = np.tan(azimuth) / np.tan(theta0)
        ild = 20 * np.log10((1 + x) / (1 - x))
        for visual in ("left", "right", None):
            trials += [ObserverTrial(report="audio_direction",
                                     orientation_deg=(-45, 45) if visual else None,
                                     visual_direction=visual, audio_times_s=t,
                                     audio_ild_db=ild)] * 10
    rng = np.random.default_rng(seed + 1)
    subjects = population.draw(n, rng=seed)
    data = {f"{k + 1:02d}": (trials, [AudioVisualDirectionObserver(p).simulate(tr, rng)
                                      for tr in trials]) for k, p in enumerate(subjects)}
    truth = {label: p.flat() for label, p in zip(data, subjects, strict=True)}
    return data, truth


def test_recovery_population_varies_only_the_fitted_parameters():
    from impep.analysis.fit import DEFAULT_FREE, EXACT_HELD, recovery_population
    from impep.models.observers import AudioVisualDirectionObserver

    population = recovery_population("audiovisual")
    default = AudioVisualDirectionObserver.population()
    varying = {n for n, sd in population.sd.items() if sd > 0}
    assert varying == set(DEFAULT_FREE["AudioVisualDirectionObserver"]) | {"reaction_s"}
    assert all(population.sd[n] == default.sd[n] for n in varying)
    assert population.mean.visual.dwell_shape == EXACT_HELD[
        "AudioVisualDirectionObserver"]["visual.dwell_shape"] == 1.0
    drawn = population.draw(5, rng=1)
    assert len({p.visual.coherence_bias for p in drawn}) == 1  # held: identical in everyone
    assert len({p.visual_weight for p in drawn}) == 5
    narrow = recovery_population(BistableCoherenceObserver, ["coherence_bias"], profiled=[])
    assert {n for n, sd in narrow.sd.items() if sd > 0} == {"coherence_bias"}
    with pytest.raises(ConfigError, match="unknown"):
        recovery_population("audiovisual", ["no_such_parameter"])


def test_batched_subject_likelihood_equals_the_scalar_one():
    from impep.analysis.fit import _batched
    from impep.models.observers import AudioVisualDirectionObserver

    data, _ = _context_study(AudioVisualDirectionObserver.population(), 1, seed=4)
    trials, responses = data["01"]
    prepared = AudioVisualDirectionObserver.prepare(trials[::6], responses[::6])
    names = AudioVisualDirectionObserver.params_type.names()
    rows = np.array([list(p.flat().values())
                     for p in AudioVisualDirectionObserver.population().draw(6, rng=3)])
    rows[2, names.index("uncertain_max")] = 2.0  # not a probability: -inf, not an error

    class RowByRow(AudioVisualDirectionObserver):
        loglik_batch = None  # an observer without a batched likelihood: row by row

    fast = _batched(AudioVisualDirectionObserver)(rows, prepared)
    slow = _batched(RowByRow)(rows, prepared)
    assert fast[2] == slow[2] == -np.inf
    np.testing.assert_allclose(fast, slow, rtol=1e-9)
    np.testing.assert_allclose(_batched(AudioVisualDirectionObserver)(rows, prepared,
                                                                      pointwise=True)[0],
                               _batched(RowByRow)(rows, prepared, pointwise=True)[0],
                               rtol=1e-9)


@pytest.mark.slow
def test_audio_visual_recovery_of_a_12_subject_study():
    from impep.analysis.fit import recovery_population, recovery_report
    from impep.models.observers import AudioVisualDirectionObserver

    truth_population = recovery_population(AudioVisualDirectionObserver)
    data, truth = _context_study(truth_population, 12, seed=21)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        fit = fit_observer(AudioVisualDirectionObserver, data, n_walkers=12, n_steps=300,
                           seed=5, scheduler="local", n_workers=2, n_predictive=0,
                           population_steps=2000)
    report = recovery_report(fit, truth)
    totals = report.totals()
    assert report.honest and totals["mu"][1] == totals["sample_sigma"][1] == 5, report.lines()
    assert totals["subjects"][1] == 60, report.lines()
    # Coverage is random, and the chains are not bit-identical across CPUs, so no single
    # interval is asserted: the counts are bounded below at a 1e-4 binomial tail. The working
    # coverage is 0.8, not the nominal 0.9: issue 23 measured these intervals covering about
    # 80 % (over 8 seeds of this study: population means 31/40, subjects 412/480; seeds
    # 21-23: 17-19 of these 20 population intervals, 49-53 of 60 subjects), so the bounds
    # hold at that level and keep holding once the fit is calibrated. A broken fit,
    # covering nothing, still fails them.
    population = sum(totals[key][0] for key in ("mu", "sigma", "sample_mu", "sample_sigma"))
    bound = stats.binom.ppf(1e-4, 20, 0.8)  # 8 of 20
    assert population >= bound, (population, bound, report.lines())
    bound = stats.binom.ppf(1e-4, 60, 0.8)  # 35 of 60
    assert totals["subjects"][0] >= bound, (totals["subjects"], bound, report.lines())
    profiled = report.table[report.table["profiled"]].iloc[0]
    bound = stats.binom.ppf(1e-4, 12, 0.95)  # 7 of 12 grid values within one bin
    assert profiled.parameter == "reaction_s" and profiled.subjects_covered >= bound, (
        profiled.subjects_covered, bound)
    # what the data strongly inform: each population mean sits within 4 posterior SDs of the
    # 12 simulated subjects' own mean (unconstrained scale). Over data seeds 21-23 these 15
    # z-scores had SD 0.65 (largest |z| 2.0): 4 SDs are 6 of their own, and still 4 if
    # the SDs were 1.5 times too small (issue 23's 73 % at a nominal 90 %): a 6e-5 tail.
    drawn = fit.space.to_unconstrained(np.array([[truth[s][n] for n in fit.names]
                                                 for s in fit.subjects]))
    for j, name in enumerate(fit.names):
        mu = fit.population.column(f"mu[{name}]")
        z = (mu.mean() - drawn[:, j].mean()) / mu.std()
        assert abs(z) < 4, (name, z, mu.mean(), mu.std(), drawn[:, j].mean())
    # held parameters varying between subjects are reported as a bias by design
    varied = {k: {**v, "visual.coherence_bias": v["visual.coherence_bias"] + 0.1 * i}
              for i, (k, v) in enumerate(truth.items())}
    assert set(recovery_report(fit, varied).held_varying) == {"visual.coherence_bias"}


def test_population_likelihood_kernel_is_the_log_mean_of_importance_weights():
    """Stage 2, per walker: sum_s log mean_k N(z_sk | mu, sigma) / pi0(z_sk), computed here
    with scipy (the -p/2 log 2 pi per subject added back)."""
    from impep.analysis.fit import _population_kernel

    rng = np.random.default_rng(3)
    n_subjects, n_samples, p, walkers = 4, 50, 3, 6
    z = rng.normal(size=(n_subjects, n_samples, p))
    log_pi0 = rng.normal(size=(n_subjects, n_samples))
    mu = rng.normal(size=(walkers, p))
    sigma = rng.uniform(0.3, 2.0, size=(walkers, p))
    out = np.empty(walkers)
    _population_kernel()(z, -log_pi0, mu, sigma, out)
    for w in range(walkers):
        log_w = stats.norm.logpdf(z, mu[w], sigma[w]).sum(axis=-1) - log_pi0
        expected = sum(np.logaddexp.reduce(row) - math.log(n_samples) for row in log_w)
        assert out[w] - n_subjects * p * 0.5 * math.log(2 * math.pi) == pytest.approx(
            expected, rel=1e-12, abs=1e-9)
    log_pi0[1, :] = np.inf  # pi0 = infinity everywhere for one subject: no finite weight
    _population_kernel()(z, -log_pi0, mu, sigma, out)
    assert np.all(out == -np.inf)


@pytest.fixture(scope="module")
def small_audio_visual_fit():
    """A quick hierarchical audio-visual fit of 2 simulated subjects (10 trials each)."""
    from impep.analysis.fit import recovery_population
    from impep.models.observers import AudioVisualDirectionObserver

    data, truth = _context_study(recovery_population(AudioVisualDirectionObserver), 2, seed=7)
    data = {k: (trials[::6], responses[::6]) for k, (trials, responses) in data.items()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        fit = fit_observer(AudioVisualDirectionObserver, data, n_walkers=12, n_steps=20,
                           seed=2, scheduler="serial", n_predictive=0, population_steps=20)
    return fit, truth


def test_profiled_rows_of_the_recovery_report_claim_no_coverage(small_audio_visual_fit,
                                                                 tmp_path):
    """A profiled parameter has no credible interval, so its coverage columns are null in
    recovery.json (never True), and totals() counts only fitted parameters."""
    import json

    from impep.analysis.fit import read_recovery, recovery_report

    fit, truth = small_audio_visual_fit
    report = recovery_report(fit, truth)
    profiled = report.table[report.table["profiled"]]
    assert list(profiled["parameter"]) == ["reaction_s"]
    columns = ["mu_covered", "sigma_covered", "sample_mu_covered", "sample_sigma_covered"]
    assert profiled[columns].isna().all(axis=None)
    record = report.to_json()
    (row,) = [r for r in record["parameters"] if r["profiled"]]
    assert all(row[c] is None for c in columns)
    (tmp_path / "recovery.json").write_text(json.dumps(record))
    back = read_recovery(tmp_path)
    assert back.totals() == report.totals()
    assert back.totals()["mu"][1] == 5  # the five sampled parameters only
    assert any("reaction_s (profiled)" in line for line in back.lines())


@pytest.mark.parametrize("change, error, message", [
    ({"subjects": 1}, "DataError", "at least 2 subjects, got 1"),
    ({"population_steps": 5}, "ConfigError", "population_steps must be an integer >= 10"),
    ({"n_predictive": -1}, "ConfigError", "n_predictive must be an integer >= 0"),
    ({"n_walkers": 7}, "ConfigError", "n_walkers must be even"),
    ({"n_walkers": 4}, "ConfigError", r">= 2 \* n_params \+ 2 = 6"),
    ({"n_steps": 5}, "ConfigError", "n_steps must be an integer >= 10"),
    ({"burn": 50}, "ConfigError", "burn must be in"),
    ({"scheduler": "locall"}, "ConfigError", "'serial', 'local' or a dask"),
])
def test_settings_are_checked_before_any_subject_is_fitted(monkeypatch, change, error,
                                                           message):
    """A 1-subject hierarchical fit, --population-steps 5 and the like
    failed only after every subject's fit (minutes); --predictive -1 was taken as 0."""
    import impep.analysis.fit
    from impep.models import errors

    def must_not_run(job):
        raise AssertionError(f"subject {job.data.subject} was fitted before the check")

    monkeypatch.setattr(impep.analysis.fit, "_fit_subject", must_not_run)
    trials = [ObserverTrial(orientation_deg=(-45, 45), visual_direction=d)
              for d in ("left", "right", "up")]
    observer = BistableCoherenceObserver()
    options = {"n_walkers": 6, "n_steps": 40, "population_steps": 40, "n_predictive": 0,
               "scheduler": "serial", "subjects": 2, **change}
    data = {f"{k:02d}": (trials, [observer.simulate(t, k) for t in trials])
            for k in range(1, options.pop("subjects") + 1)}
    with pytest.raises(getattr(errors, error), match=message):
        fit_observer(BistableCoherenceObserver, data,
                     default_priors(BistableCoherenceObserver, ("coherence_bias",
                                                                "rightward_bias")), **options)


# ------------------------------------------------------- parameters the data cannot inform
def _prerun_data(n_subjects=2, seed=0):
    """Visual-coherence trials only (a pre-run): 3 orientations x left/right."""
    observer = BistableCoherenceObserver()
    rng = np.random.default_rng(seed)
    trials = [ObserverTrial(orientation_deg=o, visual_direction=d)
              for o in [(-23, 23), (-45, 45), (-68, 68)] for d in ("left", "right")]
    return {f"{k + 1:02d}": (trials, [observer.simulate(t, rng) for t in trials])
            for k in range(n_subjects)}


def test_free_parameters_the_design_cannot_inform_are_refused_before_fitting(monkeypatch):
    """Fitting the audio-visual observer to a pre-run wrote its priors as
    estimates of the auditory parameters."""
    import impep.analysis.fit
    from impep.analysis.fit import DEFAULT_FREE, informed_parameters
    from impep.models.errors import DataError
    from impep.models.observers import AudioVisualDirectionObserver

    def must_not_run(job):
        raise AssertionError("a subject was fitted")

    monkeypatch.setattr(impep.analysis.fit, "_fit_subject", must_not_run)
    data = _prerun_data()
    with pytest.raises(DataError) as info:
        fit_observer(AudioVisualDirectionObserver, data, scheduler="serial")
    message = str(info.value)
    assert message.startswith("these data cannot inform 5 of the 5 free parameters")
    for name in DEFAULT_FREE["AudioVisualDirectionObserver"]:
        assert f"{name} needs audio_direction trials" in message
    assert "[every subject]" in message
    informed = informed_parameters(AudioVisualDirectionObserver, data)
    assert informed == ("visual.coherence_bias", "visual.separation_slope",
                        "visual.rightward_bias", "visual.mean_dwell_s", "visual.dwell_shape",
                        "visual.uncertain_max", "visual.none_dwell_s", "visual.none_shape")
    assert f"Parameters these data inform: {', '.join(informed)}" in message
    # the bistable defaults on the same design: only horizontal motion -> no horizontal_bias
    with pytest.raises(DataError, match=r"1 of the 7 free parameters.*horizontal_bias needs "
                                        r"both horizontal.*--params coherence_bias,"
                                        r"separation_slope,rightward_bias,mean_dwell_s") as info:
        fit_observer(BistableCoherenceObserver, data, scheduler="serial")
    # the suggested set passes the check: the fit goes on to the subjects
    suggested = str(info.value).split("--params ")[1].rstrip(")").split(",")
    assert "horizontal_bias" not in suggested and len(suggested) == 6
    with pytest.raises(AssertionError, match="a subject was fitted"):
        fit_observer(BistableCoherenceObserver, data,
                     default_priors(BistableCoherenceObserver, suggested), scheduler="serial",
                     n_walkers=14)
    # one subject without what a parameter needs is named
    data["02"] = ([t for t in data["02"][0] if t.visual_direction == "left"],
                  [r for t, r in zip(*data["02"], strict=True) if t.visual_direction == "left"])
    with pytest.raises(DataError, match=r"rightward_bias needs both leftward and rightward "
                                        r"aperture trials \(these have left\).*\[subject 02\]"):
        fit_observer(BistableCoherenceObserver, data,
                     default_priors(BistableCoherenceObserver, ("coherence_bias",
                                                                "rightward_bias")),
                     scheduler="serial")


class _DeafToRightward(BistableCoherenceObserver):
    """A likelihood that ignores rightward_bias, and no design rules: only the numerical
    check can notice."""

    uninformed_parameters = None

    @staticmethod
    def loglik_batch(params, data, *, pointwise=False):
        rows = np.array(params, dtype=float)
        rows[:, BistableCoherenceParams.names().index("rightward_bias")] = 0.4
        return BistableCoherenceObserver.loglik_batch(rows, data, pointwise=pointwise)


def test_a_flat_log_likelihood_is_reported_as_a_warning():
    """The numerical safeguard: the log-likelihood does not move across the
    prior's 5-95 % range of a free parameter."""
    data = _prerun_data()
    priors = default_priors(BistableCoherenceObserver, ("coherence_bias", "rightward_bias"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        fit = fit_observer(_DeafToRightward, data, priors, n_walkers=6, n_steps=20, seed=1,
                           hierarchical=False, scheduler="serial", n_predictive=0)
        honest = fit_observer(BistableCoherenceObserver, data, priors, n_walkers=6,
                              n_steps=20, seed=1, hierarchical=False, scheduler="serial",
                              n_predictive=0)
    assert fit.flat == {"rightward_bias": ("01", "02")}
    assert fit.warnings[0].startswith("subjects 01, 02: the log-likelihood does not change "
                                      "when rightward_bias moves across its prior's 5 % - 95 %")
    assert "its posterior is its prior" in fit.warnings[0]
    assert honest.flat == {} and not any("does not change" in w for w in honest.warnings)
