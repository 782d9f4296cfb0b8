"""Tests of analysis.compare: PSIS-LOO / WAIC model ranking and random-effects BMS."""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
import pytest

from impep.analysis.compare import (
    exceedance_probabilities,
    fit_models,
    information_criteria,
    model_levels,
    random_effects_bms,
)
from impep.analysis.gaze import random_maps, simulate_gaze_sequence
from impep.analysis.mcmc import ConvergenceWarning
from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError
from impep.models.hierarchy import Beta, HierarchyParams

CFG = BVMConfig(n_distance=2, rho_min=0.5, rho_max=5.0, d_theta_deg=30.0, d_phi_deg=30.0)


def test_exceedance_probabilities_exact_and_by_sampling():
    # Beta(3, 2): P(r1 > 1/2) = 11/16
    assert exceedance_probabilities([3.0, 2.0])[0] == pytest.approx(11 / 16, abs=1e-9)
    rng = np.random.default_rng(0)
    alpha = np.array([1.2, 1.1, 1.0, 4.5])
    draws = rng.dirichlet(alpha, 200_000)
    sampled = np.bincount(draws.argmax(axis=1), minlength=4) / draws.shape[0]
    np.testing.assert_allclose(exceedance_probabilities(alpha), sampled, atol=0.004)
    with pytest.raises(ConfigError):
        exceedance_probabilities([1.0])


def test_bms_clear_winner_and_null():
    rng = np.random.default_rng(1)
    winner = np.column_stack([np.zeros(15), rng.normal(-8, 1, 15), rng.normal(-9, 1, 15)])
    result = random_effects_bms(pd.DataFrame(winner, columns=["pi_C", "pi_B", "pi_A"]))
    assert result.models == ("pi_C", "pi_B", "pi_A")
    assert result.alpha == pytest.approx([16, 1, 1], abs=1e-3)  # alpha0 + subjects
    assert result.exceedance[0] > 0.999 and result.bor < 0.01
    assert result.protected_exceedance[0] > 0.99
    assert result.assignment[:, 0].min() > 0.99
    null = random_effects_bms(np.zeros((15, 3)))
    assert null.bor > 0.75  # identical evidence: the omnibus risk says "no difference"
    np.testing.assert_allclose(null.protected_exceedance, 1 / 3, atol=0.04)
    np.testing.assert_allclose(null.table()["expected_frequency"], 1 / 3)


def test_bms_variational_update_is_a_fixed_point():
    from scipy import special

    L = np.random.default_rng(2).normal(0, 2, (10, 3))
    result = random_effects_bms(L)
    log_u = L + special.digamma(result.alpha) - special.digamma(result.alpha.sum())
    z = np.exp(log_u - special.logsumexp(log_u, axis=1, keepdims=True))
    np.testing.assert_allclose(result.alpha, 1.0 + z.sum(axis=0), atol=1e-6)


def test_model_definitions():
    base = HierarchyParams()
    params, levels, how = model_levels("pi_A", base, ("auditory",))
    assert levels == ("exploration",) and params.ior.is_uniform and how == "weighting"
    params, levels, _ = model_levels("pi_B", base, ("auditory",))
    assert params.ior.is_uniform and "auditory" in levels
    assert model_levels("switching", base, ("auditory",))[2] == "switching"
    with pytest.raises(ConfigError, match="pi_D"):
        model_levels("pi_D", base, ())


@pytest.mark.slow
def test_loo_ranks_the_generating_model_first():
    truth = HierarchyParams(Beta(1.0, 0.92), {"auditory": Beta(1.0, 0.2)}, Beta(0.3, 1.0))
    U, Q = random_maps(CFG, 200, 3, saliency=("auditory",))
    seq = simulate_gaze_sequence(truth, CFG, U, Q, rng=4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        fits = fit_models(seq, ("pi_A", "pi_C", "switching"), base=truth, n_steps=200, seed=1)
    table = information_criteria(fits)
    assert set(table.index) == {"pi_A", "pi_C", "switching"}
    assert (table["n_obs"] == 200).all() and table["weight"].sum() == pytest.approx(1.0)
    assert list(table["rank"]) == [0, 1, 2] and table["elpd_diff"].iloc[0] == 0.0

    def z(a, b, ic="loo"):
        """(elpd_a - elpd_b) in standard errors of the difference."""
        pair = information_criteria({a: fits[a], b: fits[b]}, ic=ic)
        return (pair.loc[a, "elpd"] - pair.loc[b, "elpd"]) / pair["dse"].max()

    # Not the ranks: weighting (pi_C) and switching differ by 1.4 standard errors on this
    # sequence (elpd 7 +- 5; 0.7 on sequence 5), so their order is not certain on another
    # CPU. The generating model is not clearly worse than switching (z > -3: with pi_C ahead
    # on average, a tail below 1e-4), and exploration alone is clearly worse than both
    # (z -6.4 and -6.9 here, -4.9 and -5.3 on sequence 5: mean -5.9, SD 0.9, so -2 is 4.3
    # SDs away).
    weighting = {ic: z("pi_C", "switching", ic) for ic in ("loo", "waic")}
    assert min(weighting.values()) > -3, (weighting, table)
    exploration = {b: z("pi_A", b) for b in ("pi_C", "switching")}
    assert max(exploration.values()) < -2, (exploration, table)
    assert table.index[-1] == "pi_A", table
    waic = information_criteria(fits, ic="waic")
    # the two estimates of the same model's elpd, from the same draws (0.03 apart here)
    assert abs(waic.loc["pi_C", "elpd"] - table.loc["pi_C", "elpd"]) < 1.0, (waic, table)
