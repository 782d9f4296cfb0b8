"""The gaze hierarchy of ch. 5 (eqs 5.1-5.5, Fig. 5.7)."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy import stats
from scipy.special import betaln, logsumexp

from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError
from impep.models.hierarchy import (
    CLIP,
    PRESETS,
    UNIFORM,
    Beta,
    HierarchyParams,
    beta_log_density,
    dominant_level,
    gaze_from_posterior,
    gaze_log_posterior,
    gaze_sequence_loglik,
    ior_active_distance,
    ior_distance,
    ior_map,
    level_log_densities,
    random_tie_break,
)

CFG = BVMConfig(n_distance=4, rho_min=1.0, rho_max=3.0, d_theta_deg=30, d_phi_deg=30)


def test_baseline_is_fig_5_7():
    p = HierarchyParams()
    assert (p.exploration.alpha, p.exploration.beta) == (1.0, 0.92)
    assert (p.saliency["auditory"].alpha, p.saliency["auditory"].beta) == (1.0, 0.01)
    assert (p.saliency["face"].alpha, p.saliency["face"].beta) == (1.0, 0.6)
    assert (p.saliency["optical_flow"].alpha, p.saliency["optical_flow"].beta) == (1.0, 0.85)
    assert (p.ior.alpha, p.ior.beta) == (0.8, 1.0)
    assert p.levels == ("exploration", "auditory", "face", "optical_flow", "ior")


def test_beta_log_density_hand_computed():
    # Beta(1, 0.92) at 0.5: (0.92 - 1) log(0.5) - log B(1, 0.92), B(1, b) = 1 / b
    expected = -0.08 * math.log(0.5) + math.log(0.92)
    assert float(beta_log_density(0.5, Beta(1.0, 0.92))) == pytest.approx(expected, abs=1e-6)
    assert expected == pytest.approx(-0.027929, abs=1e-6)
    # Beta(0.8, 1) at 0.25: -0.2 log 0.25 + log 0.8
    assert float(beta_log_density(0.25, Beta(0.8, 1.0))) == pytest.approx(
        -0.2 * math.log(0.25) + math.log(0.8), abs=1e-6)


def test_beta_log_density_is_finite_at_the_clipped_ends():
    for x in (0.0, 1.0):
        value = float(beta_log_density(x, Beta(1.0, 0.01)))
        assert math.isfinite(value)
    top = stats.beta(1.0, 0.01).logpdf(1.0 - CLIP)
    assert float(beta_log_density(1.0, Beta(1.0, 0.01))) == pytest.approx(top, rel=1e-3)


@given(x=arrays(np.float64, 16, elements=st.floats(0.0, 1.0)),
       a=st.floats(0.05, 5.0), b=st.floats(0.05, 5.0))
def test_beta_log_density_matches_scipy(x, a, b):
    ours = np.asarray(beta_log_density(x, Beta(a, b)), dtype=np.float64)
    x32 = x.astype(np.float32).astype(np.float64)
    theirs = ((a - 1) * np.log(np.clip(x32, CLIP, 1 - CLIP))
              + (b - 1) * np.log(np.clip(1 - x32, CLIP, 1 - CLIP)) - betaln(a, b))
    assert np.allclose(ours, theirs, rtol=2e-4, atol=2e-3)
    inner = (x32 > 1e-3) & (x32 < 1 - 1e-3)
    assert np.allclose(ours[inner], stats.beta(a, b).logpdf(x32[inner]), rtol=2e-4, atol=2e-3)


def test_uniform_level_contributes_exactly_zero():
    x = np.linspace(0, 1, 11)
    assert np.all(np.asarray(beta_log_density(x, UNIFORM)) == 0.0)
    p = HierarchyParams().switch_off("exploration", "auditory", "face", "optical_flow", "ior")
    U = np.random.default_rng(0).random(CFG.shape)
    assert np.all(np.asarray(gaze_log_posterior(p, U, {}, U)) == 0.0)


def _maps(seed=0):
    rng = np.random.default_rng(seed)
    U = rng.random(CFG.shape).astype(np.float32)
    Q = {name: rng.random(CFG.shape).astype(np.float32)
         for name in ("auditory", "face", "optical_flow")}
    R = ior_map(CFG, (1, 3, 2))
    return U, Q, R


def test_posterior_is_the_sum_of_scipy_log_densities():
    U, Q, R = _maps()
    p = HierarchyParams()
    expected = stats.beta(1, 0.92).logpdf(np.clip(U, CLIP, 1 - CLIP))
    for name, q in Q.items():
        d = p.saliency[name]
        expected = expected + stats.beta(d.alpha, d.beta).logpdf(np.clip(q, CLIP, 1 - CLIP))
    expected = expected + stats.beta(0.8, 1).logpdf(np.clip(R, CLIP, 1 - CLIP))
    ours = np.asarray(gaze_log_posterior(p, U, Q, R))
    assert ours.shape == CFG.shape and ours.dtype == np.float32
    assert np.allclose(ours, expected, rtol=1e-4, atol=1e-3)
    levels = level_log_densities(p, U, Q, R)
    assert set(levels) == {"exploration", "auditory", "face", "optical_flow", "ior"}
    assert np.allclose(sum(np.asarray(v) for v in levels.values()), ours, atol=1e-4)


def test_exploration_only_looks_at_the_most_uncertain_cell():
    U = np.zeros(CFG.shape, np.float32)
    U[2, 7, 3] = 0.9
    U[0, 1, 1] = 0.4
    p = HierarchyParams.preset("exploration-only")
    cell, (theta, phi) = gaze_from_posterior(CFG, gaze_log_posterior(p, U, {}, ior_map(CFG, None)))
    assert cell == (2, 7, 3)
    assert math.degrees(theta) == pytest.approx(-180 + 7.5 * 30)
    assert math.degrees(phi) == pytest.approx(-90 + 3.5 * 30)


def test_auditory_saliency_dominates_exploration_at_baseline():
    # Beta(1, 0.01) makes a salient sound overwhelm uncertainty (sessions 1-2, sec. 5.4)
    U = np.zeros(CFG.shape, np.float32)
    U[3, 0, 0] = 1.0
    Q = {"auditory": np.zeros(CFG.shape, np.float32)}
    Q["auditory"][1, 5, 2] = 0.95
    log_post = gaze_log_posterior(HierarchyParams(), U, Q, ior_map(CFG, None))
    cell, _ = gaze_from_posterior(CFG, log_post)
    assert cell == (1, 5, 2)
    assert dominant_level(HierarchyParams(), U, Q, ior_map(CFG, None), cell) == "auditory"


def test_swapped_preset_exchanges_auditory_and_face():
    swapped = HierarchyParams.preset("swapped")
    assert swapped.saliency["face"].beta == 0.01 and swapped.saliency["auditory"].beta == 0.6
    Q = {"auditory": np.zeros(CFG.shape, np.float32), "face": np.zeros(CFG.shape, np.float32)}
    Q["auditory"][0, 2, 2] = 0.9
    Q["face"][0, 9, 2] = 0.9
    U = np.zeros(CFG.shape, np.float32)
    R = ior_map(CFG, None)
    assert gaze_from_posterior(CFG, gaze_log_posterior(HierarchyParams(), U, Q, R))[0] == \
        (0, 2, 2)
    assert gaze_from_posterior(CFG, gaze_log_posterior(swapped, U, Q, R))[0] == (0, 9, 2)
    assert set(PRESETS) == {"baseline", "swapped", "exploration-only", "optical-flow-only",
                            "ior-only"}
    with pytest.raises(ConfigError, match="unknown hierarchy preset"):
        HierarchyParams.preset("nope")


def test_ior_map_is_eq_5_4_over_the_angle_between_directions():
    # CFG: 30-degree cells; (1, 0, 2) points at theta = -165, phi = -15 degrees
    R = ior_map(CFG, (1, 0, 2))
    d = ior_distance(CFG, (1, 0, 2))
    assert R[1, 0, 2] == 1.0 and np.all(d[:, 0, 2] == 0.0)   # every distance of the direction
    # one azimuth cell away at phi = -15: 2 asin(cos 15 sin 15) = 2 asin(0.25) = 28.955 deg
    side = math.degrees(2 * math.asin(0.25))
    assert side == pytest.approx(28.955, abs=1e-3)
    assert d[0, 1, 2] == pytest.approx(side, abs=1e-3)
    assert d[3, 11, 2] == pytest.approx(side, abs=1e-3)        # azimuth wraps: 11 is next to 0
    assert d[2, 0, 3] == pytest.approx(30.0, abs=1e-3)         # one elevation cell: 30 degrees
    assert d[1, 6, 2] == pytest.approx(150.0, abs=1e-3)        # over the pole: 180 - 15 - 15
    np.testing.assert_allclose(R, 0.5 ** d.astype(np.float64), rtol=1e-5, atol=1e-30)
    np.testing.assert_allclose(ior_distance(CFG, (1, 0, 2), unit_deg=10.0), d / 10.0, rtol=1e-6)
    assert np.all(ior_map(CFG, None) == 1.0)
    partial = BVMConfig(n_distance=2, rho_min=1, rho_max=2, d_theta_deg=10, d_phi_deg=10,
                        theta_range_deg=(-30, 30), phi_range_deg=(-10, 10))
    assert ior_distance(partial, (0, 0, 0))[0, 5, 0] == pytest.approx(
        math.degrees(2 * math.asin(math.cos(math.radians(5)) * math.sin(math.radians(25)))),
        abs=1e-3)                                              # 50 degrees of azimuth, no wrap
    with pytest.raises(ConfigError, match="previous_gaze i"):
        ior_map(CFG, (0, 12, 0))
    with pytest.raises(ConfigError, match="unit_deg"):
        ior_distance(CFG, (0, 0, 0), unit_deg=0.0)


def test_ior_is_active_within_log2_of_one_over_the_clip_degrees():
    assert ior_active_distance() == pytest.approx(math.log2(1e6), rel=1e-12)   # 19.93 deg
    assert ior_active_distance(1e-3, unit_deg=2.0) == pytest.approx(2 * math.log2(1e3))
    fine = BVMConfig(n_distance=2, rho_min=1.0, rho_max=2.0, d_theta_deg=1.0, d_phi_deg=2.0,
                     phi_range_deg=(-30, 30))
    p = HierarchyParams.preset("ior-only")
    d = ior_distance(fine, (0, 180, 15))
    density = np.asarray(level_log_densities(p, np.zeros(fine.shape, np.float32), {},
                                             ior_map(fine, (0, 180, 15)))["ior"])
    # beyond the active distance R is at the clip: one value, the IoR cap
    far = d > ior_active_distance() + 1e-3
    assert np.ptp(density[far]) == 0.0
    assert density[far][0] == pytest.approx(p.cap_nats("ior"), abs=1e-4)
    # nearer, the IoR still tells cells apart: a smaller pull the nearer the cell
    near = d < ior_active_distance() - 1.0
    assert density[near].max() < density[far][0]


def test_ior_only_gaze_leaves_the_inhibited_neighbourhood():
    p = HierarchyParams.preset("ior-only")
    U = np.zeros(CFG.shape, np.float32)
    gaze = (0, 0, 0)
    for _ in range(8):
        cell, _ = gaze_from_posterior(CFG, gaze_log_posterior(p, U, {}, ior_map(CFG, gaze)))
        assert ior_distance(CFG, gaze)[cell] >= ior_active_distance()
        gaze = cell


def test_level_caps_are_explicit_and_reproduce_the_default_clip():
    p = HierarchyParams()
    # hand-computed: (1 - beta) ln(1 / clip) - ln B(1, beta), B(1, b) = 1 / b
    assert p.cap_nats("auditory") == pytest.approx(0.99 * math.log(1e6) + math.log(0.01))
    assert p.cap_nats("auditory") == pytest.approx(9.0722, abs=1e-4)
    assert p.cap_nats("exploration") == pytest.approx(0.08 * math.log(1e6) + math.log(0.92))
    above_zero = p.cap_nats("exploration") - float(beta_log_density(0.0, p.exploration))
    assert above_zero == pytest.approx(0.08 * math.log(1e6), abs=1e-4)      # 1.1 nats
    assert p.cap_nats("ior") == pytest.approx(0.2 * math.log(1e6) + math.log(0.8))
    assert HierarchyParams().switch_off("face").cap_nats("face") == 0.0
    x = np.linspace(0.0, 1.0, 100001, dtype=np.float32)
    for name in p.levels:
        assert p.clip_of(name) == CLIP
        density = np.asarray(beta_log_density(x, p.level(name)))
        assert density.max() == pytest.approx(p.cap_nats(name), abs=2e-3), name
    # an explicit clip moves the cap, in the densities the hierarchy sums
    loose = p.with_clip(auditory=1e-3)
    assert loose.cap_nats("auditory") == pytest.approx(0.99 * math.log(1e3) + math.log(0.01))
    U = np.zeros(CFG.shape, np.float32)
    Q = {"auditory": np.zeros(CFG.shape, np.float32)}
    Q["auditory"][1, 2, 3] = 1.0
    levels = level_log_densities(loose, U, Q, ior_map(CFG, None))
    assert float(levels["auditory"][1, 2, 3]) == pytest.approx(loose.cap_nats("auditory"),
                                                                abs=1e-3)
    # the clip is static structure: it survives jit, tree maps and level replacement
    same = jax.tree_util.tree_map(lambda v: v, loose)
    assert same.clip_of("auditory") == 1e-3 and same.clip_of("face") == CLIP
    assert loose.replace_level("face", Beta(1.0, 0.5)).clip_of("auditory") == 1e-3
    assert loose.from_vector([1.0, 0.5], ("auditory",)).clip_of("auditory") == 1e-3
    assert loose.with_saliency("colour", 1.0, 0.5).clip_of("auditory") == 1e-3
    with pytest.raises(ConfigError, match="clip"):
        p.with_clip(auditory=0.0)
    with pytest.raises(ConfigError, match="unknown level"):
        p.with_clip(smell=1e-3)


def test_random_tie_break_is_uniform_over_the_tied_cells_and_keyed():
    tied = np.zeros(CFG.shape, bool)
    cells = [(0, 1, 2), (1, 5, 0), (3, 11, 5), (2, 7, 3)]
    for cell in cells:
        tied[cell] = True
    flat_cells = {int(np.ravel_multi_index(c, CFG.shape)) for c in cells}
    posterior = np.zeros(CFG.shape, np.float32)
    pick = jax.jit(random_tie_break)
    for seed in (0, 1, 2):
        key = jax.random.key(seed)
        counts = dict.fromkeys(flat_cells, 0)
        for _ in range(800):
            flat, key = pick(key, posterior, tied)
            counts[int(flat)] += 1                  # KeyError if an untied cell were chosen
        assert all(150 <= c <= 250 for c in counts.values()), counts   # 200 +- 3.5 sigma
    first, _ = pick(jax.random.key(3), posterior, tied)
    again, _ = pick(jax.random.key(3), posterior, tied)
    assert int(first) == int(again)                 # the key decides: no hidden state


def test_shape_and_name_errors_are_config_errors():
    U, Q, R = _maps()
    with pytest.raises(ConfigError, match="no parameters"):
        gaze_log_posterior(HierarchyParams(), U, {"colour": U}, R)
    with pytest.raises(ConfigError, match="shape"):
        gaze_log_posterior(HierarchyParams(), U, {}, R[:2])
    with pytest.raises(ConfigError, match="alpha"):
        Beta(0.0, 1.0)
    with pytest.raises(ConfigError, match="unknown hierarchy level"):
        HierarchyParams().switch_off("smell")
    with pytest.raises(ConfigError, match="log_posterior must have shape"):
        gaze_from_posterior(CFG, np.zeros((2, 2)))


def test_added_saliency_property_is_used():
    p = HierarchyParams().with_saliency("colour", 1.0, 0.05)
    U, Q, R = _maps()
    Q = {"colour": np.zeros(CFG.shape, np.float32)}
    Q["colour"][3, 4, 5] = 1.0
    assert gaze_from_posterior(CFG, gaze_log_posterior(p, U * 0, Q, ior_map(CFG, None)))[0] == \
        (3, 4, 5)


def test_params_are_a_pytree_and_can_change_between_jitted_calls():
    U, Q, R = _maps()
    f = jax.jit(lambda params: gaze_log_posterior(params, U, Q, R).sum())
    a = float(f(HierarchyParams()))
    b = float(f(HierarchyParams.preset("swapped")))
    assert a != b
    leaves = jax.tree_util.tree_leaves(HierarchyParams())
    assert len(leaves) == 10
    v = HierarchyParams().to_vector()
    assert HierarchyParams().from_vector(v).to_vector().tolist() == v.tolist()


def _manual_sequence_loglik(params, U_seq, Q_seq, R_seq, cells):
    total = 0.0
    for t in range(len(cells)):
        lp = np.asarray(gaze_log_posterior(params, U_seq[t], {k: v[t] for k, v in Q_seq.items()},
                                           R_seq[t]), dtype=np.float64).ravel()
        flat = np.ravel_multi_index(tuple(cells[t]), CFG.shape)
        total += lp[flat] - logsumexp(lp)
    return total


def _sequence(seed, T=6):
    rng = np.random.default_rng(seed)
    U_seq = rng.random((T, *CFG.shape)).astype(np.float32)
    Q_seq = {"auditory": rng.random((T, *CFG.shape)).astype(np.float32) ** 8,
             "face": rng.random((T, *CFG.shape)).astype(np.float32) ** 8}
    R_seq = rng.random((T, *CFG.shape)).astype(np.float32)
    return U_seq, Q_seq, R_seq


def test_sequence_loglik_matches_a_manual_softmax_and_accepts_flat_cells():
    U_seq, Q_seq, R_seq = _sequence(1)
    cells = np.array([[0, 1, 2], [3, 11, 5], [2, 2, 2], [1, 0, 0], [0, 6, 3], [3, 3, 3]])
    p = HierarchyParams()
    ours = float(gaze_sequence_loglik(p, U_seq, Q_seq, R_seq, cells))
    assert ours == pytest.approx(_manual_sequence_loglik(p, U_seq, Q_seq, R_seq, cells),
                                 rel=1e-4)
    flat = np.ravel_multi_index(tuple(cells.T), CFG.shape)
    assert float(gaze_sequence_loglik(p, U_seq, Q_seq, R_seq, flat)) == pytest.approx(ours)
    with pytest.raises(ConfigError, match="fixations"):
        gaze_sequence_loglik(p, U_seq, Q_seq, R_seq, cells[:3])
    with pytest.raises(ConfigError, match="index 1"):
        gaze_sequence_loglik(p, U_seq, Q_seq, R_seq, cells + np.array([0, 20, 0]))


def test_sequence_loglik_gradient_matches_finite_differences():
    U_seq, Q_seq, R_seq = _sequence(2)
    cells = np.random.default_rng(3).integers(0, 4, size=(6, 3))
    levels = ("exploration", "auditory", "ior")
    base = HierarchyParams()

    def f(vector):
        return gaze_sequence_loglik(base.from_vector(vector, levels), U_seq, Q_seq, R_seq, cells)

    x0 = jax.numpy.asarray(base.to_vector(levels), dtype=jax.numpy.float32)
    grad = np.asarray(jax.grad(f)(x0))
    assert np.all(np.isfinite(grad))
    for n in range(len(x0)):
        h = 0.004 * float(x0[n])
        step = np.zeros(len(x0), np.float32)
        step[n] = h
        numeric = (float(f(x0 + step)) - float(f(x0 - step))) / (2 * h)
        assert grad[n] == pytest.approx(numeric, rel=0.05, abs=0.05)


def test_sequences_from_baseline_and_swapped_are_told_apart():
    rng = np.random.default_rng(7)
    T = 40
    U_seq = rng.random((T, *CFG.shape)).astype(np.float32) * 0.5
    Q_seq = {name: (rng.random((T, *CFG.shape)) ** 30).astype(np.float32)
             for name in ("auditory", "face")}
    R_seq = np.ones((T, *CFG.shape), np.float32)

    def simulate(params, seed):
        r = np.random.default_rng(seed)
        cells = []
        for t in range(T):
            lp = np.asarray(gaze_log_posterior(params, U_seq[t],
                                               {k: v[t] for k, v in Q_seq.items()}, R_seq[t]),
                            dtype=np.float64).ravel()
            prob = np.exp(lp - logsumexp(lp))
            cells.append(r.choice(prob.size, p=prob / prob.sum()))
        return np.array(cells)

    baseline, swapped = HierarchyParams(), HierarchyParams.preset("swapped")
    for truth, other, seed in ((baseline, swapped, 1), (swapped, baseline, 2)):
        cells = simulate(truth, seed)
        assert float(gaze_sequence_loglik(truth, U_seq, Q_seq, R_seq, cells)) > \
            float(gaze_sequence_loglik(other, U_seq, Q_seq, R_seq, cells))
