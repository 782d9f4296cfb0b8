"""The BVM Bayesian filter (thesis sec. 2.3.2, Fig. 2.10, eqs 2.12-2.16).

Hand-computed predictions, border semantics, normalisation, agreement with the NumPy
reference of ``impep.reports.benchmarks.bvm``, a static and a moving object observed by a
vision-like sensor, egomotion shifts against rotated maps, 100,000 steps of extreme
evidence, and the API's checks. Grids are small so the whole file runs in about a minute.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from impep.models.bvm import (
    VELOCITIES,
    BVMConfig,
    BVMState,
    from_joint,
    init_state,
    joint,
    occupancy,
    run,
    shift_for_rotation,
    step,
    step_into,
    velocity,
)
from impep.models.errors import ConfigError
from impep.reports.benchmarks.bvm import reference_step

EPS = 0.01

# one configuration per border semantics (each compiles once per test session)
FULL = BVMConfig(n_distance=4, rho_min=1.0, rho_max=3.0, d_theta_deg=45, d_phi_deg=30,
                 epsilon=EPS)                                          # 360-degree azimuth
PARTIAL = BVMConfig(n_distance=3, rho_min=1.0, rho_max=3.0, d_theta_deg=30, d_phi_deg=20,
                    theta_range_deg=(-60, 90), phi_range_deg=(-40, 60), epsilon=EPS)
THIN = BVMConfig(n_distance=1, rho_min=1.0, rho_max=2.0, d_theta_deg=360, d_phi_deg=45)
CONFIGS = [FULL, PARTIAL, THIN]
IDS = ["full-sphere", "partial", "N=1,T=1"]


def _random_joint(cfg: BVMConfig, rng: np.random.Generator, concentration: float = 1.0):
    joint_p = rng.gamma(concentration, size=cfg.shape + (2, 7))
    return joint_p / joint_p.sum(axis=(-2, -1), keepdims=True)


def _logliks(cfg: BVMConfig, rng: np.random.Generator, scale: float = 2.0):
    return (rng.normal(0, scale, cfg.shape).astype(np.float32),
            rng.normal(0, scale, cfg.shape).astype(np.float32))


def _joint(state) -> np.ndarray:
    return np.asarray(joint(state), dtype=np.float64)


def _rotate(cfg: BVMConfig, probabilities: np.ndarray, d_i: int, d_j: int) -> np.ndarray:
    """The map rotated by (d_i, d_j) cells, written independently of both implementations."""
    out = np.full_like(probabilities, 1 / 14)
    _, t, p = cfg.shape
    for i in range(t):
        for j in range(p):
            si, sj = i - d_i, j - d_j
            if cfg.wraps_azimuth:
                si %= t
            if 0 <= si < t and 0 <= sj < p:
                out[:, i, j] = probabilities[:, si, sj]
    return out


def _depth_loglik(cfg: BVMConfig, hit: np.ndarray, p_hit: float = 0.95):
    """A vision-like sensor: one depth reading per direction (hit = distance index, -1 none).

    The cell holding the reading is occupied with likelihood ratio p_hit : 1 - p_hit, the
    cells in front of it on the line of sight are empty with the inverse ratio, and the cells
    behind it are occluded (no measurement), as in the direct model of sec. 2.3.3.
    """
    l1 = np.zeros(cfg.shape, np.float32)
    l0 = np.zeros(cfg.shape, np.float32)
    k = np.arange(cfg.n_distance)[:, None, None]
    at = (k == hit[None]) & (hit[None] >= 0)
    before = (k < hit[None]) & (hit[None] >= 0)
    l1[at], l0[at] = math.log(p_hit), math.log(1 - p_hit)
    l1[before], l0[before] = math.log(1 - p_hit), math.log(p_hit)
    return l1, l0


# ------------------------------------------------------------------------ initial state
@pytest.mark.parametrize("cfg", CONFIGS, ids=IDS)
def test_init_state_is_the_unknown_prior(cfg):
    state = init_state(cfg)
    assert isinstance(state, BVMState) and state.shape == cfg.shape
    np.testing.assert_array_equal(np.asarray(occupancy(state)), 0.5)
    np.testing.assert_allclose(np.asarray(velocity(state)), 1 / 7, rtol=1e-7)
    np.testing.assert_allclose(_joint(state), 1 / 14, rtol=1e-6)
    assert state.velocity_planes.dtype == jnp.float32


@pytest.mark.parametrize("cfg", CONFIGS, ids=IDS)
def test_from_joint_round_trip(cfg):
    probabilities = _random_joint(cfg, np.random.default_rng(0))
    state = from_joint(cfg, probabilities)
    np.testing.assert_allclose(_joint(state), probabilities, atol=1e-7)
    np.testing.assert_allclose(np.asarray(occupancy(state)),
                               probabilities[..., 1, :].sum(-1), atol=1e-6)
    np.testing.assert_allclose(np.asarray(velocity(state)), probabilities.sum(-2), atol=1e-6)


# ------------------------------------------------------------ hand-computed predictions
def test_observation_of_the_prior_is_bayes_rule():
    # from the uniform prior every prediction is uniform, so one observation with
    # P(Z|O=1) = 0.9, P(Z|O=0) = 0.1 gives P(O=1) = 0.9 and leaves P(V) uniform
    l1 = np.zeros(FULL.shape, np.float32)
    l0 = np.zeros(FULL.shape, np.float32)
    l1[2, 3, 1], l0[2, 3, 1] = math.log(0.9), math.log(0.1)
    state = step(FULL, init_state(FULL), l1, l0)
    p = np.array(occupancy(state))
    assert p[2, 3, 1] == pytest.approx(0.9, abs=1e-6)
    p[2, 3, 1] = 0.5
    np.testing.assert_allclose(p, 0.5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(velocity(state)), 1 / 7, atol=1e-6)


def test_prediction_matches_eq_2_12_by_hand():
    # after the step above, a step without measurement predicts for the observed cell c:
    # alpha(1, stay) = (1/7)(1/7)[0.9 (1-eps) + 0.1 eps]; its six other antecedents still
    # have P(O) = 0.5, so alpha(1, v) = (1/7)(1/7)(0.5); P(V) stays uniform (rows of T sum
    # to 1). Each of the six neighbours has c as one antecedent, with the same numbers.
    l1 = np.zeros(FULL.shape, np.float32)
    l0 = np.zeros(FULL.shape, np.float32)
    l1[2, 3, 1], l0[2, 3, 1] = math.log(0.9), math.log(0.1)
    state = step(FULL, init_state(FULL), l1, l0)
    state = step(FULL, state, np.zeros_like(l1), np.zeros_like(l0))
    carried = 0.9 * (1 - EPS) + 0.1 * EPS
    expected_c = (carried + 6 * 0.5) / 7
    probabilities = _joint(state)
    assert probabilities[2, 3, 1, 1, 0] == pytest.approx(carried / 7, abs=1e-6)
    assert probabilities[2, 3, 1, 1, 1] == pytest.approx(0.5 / 7, abs=1e-6)
    p = np.asarray(occupancy(state))
    assert p[2, 3, 1] == pytest.approx(expected_c, abs=1e-6)
    # the neighbour at i + 1 gets c through its "+theta" antecedent, the one at k - 1
    # through "-rho", etc.; each has exactly one antecedent carrying c's occupancy
    neighbour_value = (carried + 6 * 0.5) / 7
    for cell, velocity_name in (((2, 4, 1), "+theta"), ((2, 2, 1), "-theta"),
                                ((3, 3, 1), "+rho"), ((1, 3, 1), "-rho"),
                                ((2, 3, 2), "+phi"), ((2, 3, 0), "-phi")):
        assert p[cell] == pytest.approx(neighbour_value, abs=1e-6), cell
        k = VELOCITIES.index(velocity_name)
        assert probabilities[cell + (1, k)] == pytest.approx(carried / 7, abs=1e-6)
    assert p[2, 5, 1] == pytest.approx(0.5, abs=1e-6)  # two cells away: untouched


def test_borders_contribute_the_unknown_prior():
    # every cell certainly occupied, uniform velocity: an interior cell predicts
    # P(O=1) = 1 - eps; each antecedent beyond a distance/elevation border (or a partial
    # azimuth edge) is the prior P(O=1) = 0.5 instead
    for cfg in (FULL, PARTIAL):
        probabilities = np.zeros(cfg.shape + (2, 7))
        probabilities[..., 1, :] = 1 / 7
        state = step(cfg, from_joint(cfg, probabilities), np.zeros(cfg.shape),
                     np.zeros(cfg.shape))
        p = np.asarray(occupancy(state), dtype=np.float64)
        n, t, q = cfg.shape
        k, i, j = np.meshgrid(np.arange(n), np.arange(t), np.arange(q), indexing="ij")
        outside = ((k == 0).astype(int) + (k == n - 1) + (j == 0) + (j == q - 1))
        if not cfg.wraps_azimuth:
            outside = outside + (i == 0) + (i == t - 1)
        expected = ((7 - outside) * (1 - EPS) + outside * 0.5) / 7
        np.testing.assert_allclose(p, expected, atol=2e-6)


# --------------------------------------------------------- normalisation and reference
@pytest.mark.parametrize("cfg", CONFIGS, ids=IDS)
def test_step_matches_the_numpy_reference_and_normalises(cfg):
    rng = np.random.default_rng(1)
    probabilities = _random_joint(cfg, rng, concentration=0.3)
    state = from_joint(cfg, probabilities)
    expected = probabilities.astype(np.float32)
    for _ in range(6):
        l1, l0 = _logliks(cfg, rng, scale=3.0)
        state = step(cfg, state, l1, l0)
        expected = reference_step(cfg, expected, l1, l0)
        ours = _joint(state)
        np.testing.assert_allclose(ours, expected, atol=1e-5)
        np.testing.assert_allclose(ours.sum(axis=(-2, -1)), 1.0, atol=1e-5)


@given(seed=st.integers(0, 2**32 - 1), scale=st.floats(0.0, 40.0),
       d_i=st.integers(-20, 20), d_j=st.integers(-8, 8))
def test_random_steps_agree_with_reference(seed, scale, d_i, d_j):
    rng = np.random.default_rng(seed)
    cfg = PARTIAL if seed % 2 else FULL
    probabilities = _random_joint(cfg, rng, concentration=0.5)
    l1, l0 = _logliks(cfg, rng, scale=scale)
    ours = _joint(step(cfg, from_joint(cfg, probabilities), l1, l0, shift=(d_i, d_j)))
    expected = reference_step(cfg, probabilities, l1, l0, shift=(d_i, d_j))
    np.testing.assert_allclose(ours, expected, atol=1e-5)
    np.testing.assert_allclose(ours.sum(axis=(-2, -1)), 1.0, atol=1e-5)
    assert ours.min() >= 0.0


def test_only_the_loglik_difference_matters():
    rng = np.random.default_rng(2)
    state = from_joint(FULL, _random_joint(FULL, rng))
    l1, l0 = _logliks(FULL, rng)
    a = _joint(step(FULL, state, l1, l0))
    b = _joint(step(FULL, state, l1 - 7.5, l0 - 7.5))
    np.testing.assert_allclose(a, b, atol=1e-6)


@pytest.mark.parametrize("use_jit", [True, False], ids=["jit", "no-jit"])
def test_jit_and_eager_agree(use_jit):
    rng = np.random.default_rng(3)
    cfg = PARTIAL
    state = from_joint(cfg, _random_joint(cfg, rng))
    l1, l0 = _logliks(cfg, rng)
    reference = _joint(step(cfg, state, l1, l0, shift=(1, -1)))
    if use_jit:
        wrapped = jax.jit(lambda s, a, b, d: step(cfg, s, a, b, shift=d))
        ours = _joint(wrapped(state, l1, l0, jnp.array([1, -1])))
    else:
        with jax.disable_jit():
            ours = _joint(step(cfg, state, l1, l0, shift=(1, -1)))
    np.testing.assert_allclose(ours, reference, atol=1e-6)


def test_state_is_a_pytree_with_static_shape():
    state = init_state(FULL)
    leaves, treedef = jax.tree_util.tree_flatten(state)
    assert len(leaves) == 2
    doubled = jax.tree_util.tree_map(lambda x: 2 * x, state)
    assert isinstance(doubled, BVMState) and doubled.shape == FULL.shape
    assert jax.tree_util.tree_unflatten(treedef, leaves).shape == FULL.shape


# ------------------------------------------------------------- objects seen by a camera
def test_static_object_converges():
    cfg = BVMConfig(n_distance=8, rho_min=1.0, rho_max=5.0, d_theta_deg=10, d_phi_deg=10,
                    theta_range_deg=(-60, 60), phi_range_deg=(-30, 30))
    _, t, q = cfg.shape
    hit = np.full((t, q), 6)            # a wall at distance cell 6 behind everything
    hit[5, 3] = 3                       # the object, straight ahead at cell 3
    l1, l0 = _depth_loglik(cfg, hit)
    state = init_state(cfg)
    for _ in range(30):
        state = step(cfg, state, l1, l0)
    p = np.asarray(occupancy(state))
    assert p[3, 5, 3] > 0.95
    assert p[:3, 5, 3].max() < 0.05     # in front of it along the line of sight
    assert p[6, 0, 0] > 0.95 and p[:6, 0, 0].max() < 0.05
    assert np.asarray(velocity(state))[3, 5, 3].argmax() == VELOCITIES.index("stay")


def test_moving_object_has_theta_velocity():
    cfg = BVMConfig(n_distance=8, rho_min=1.0, rho_max=5.0, d_theta_deg=10, d_phi_deg=10,
                    theta_range_deg=(-60, 60), phi_range_deg=(-30, 30))
    _, t, q = cfg.shape
    state = init_state(cfg)
    plus_theta = VELOCITIES.index("+theta")
    peaked_at = None
    for n in range(10):                 # one azimuth cell per step, to the left
        hit = np.full((t, q), 6)
        hit[1 + n, 3] = 3
        state = step(cfg, state, *_depth_loglik(cfg, hit))
        v = np.asarray(velocity(state))[3, 1 + n, 3]
        if v.argmax() == plus_theta and peaked_at is None:
            peaked_at = n
    assert peaked_at is not None and peaked_at < 10
    v = np.asarray(velocity(state))[3, 10, 3]
    assert v.argmax() == plus_theta and v[plus_theta] > 0.5


# ------------------------------------------------------------------ egomotion shift
@pytest.mark.parametrize("cfg", [FULL, PARTIAL], ids=["full-sphere", "partial"])
@pytest.mark.parametrize("d_i,d_j", [(1, 0), (0, 1), (-3, 2), (9, -1), (0, -7), (-11, 13)])
def test_shift_equals_stepping_a_rotated_map(cfg, d_i, d_j):
    rng = np.random.default_rng(4)
    probabilities = _random_joint(cfg, rng)
    l1, l0 = _logliks(cfg, rng)
    shifted = _joint(step(cfg, from_joint(cfg, probabilities), l1, l0, shift=(d_i, d_j)))
    rotated = _joint(step(cfg, from_joint(cfg, _rotate(cfg, probabilities, d_i, d_j)), l1,
                          l0))
    np.testing.assert_allclose(shifted, rotated, atol=1e-6)


def test_shift_for_rotation_keeps_a_world_fixed_object():
    cfg = FULL
    l1 = np.zeros(cfg.shape, np.float32)
    l0 = np.zeros(cfg.shape, np.float32)
    l1[2, 3, 1] = 4.0
    state = step(cfg, init_state(cfg), l1, l0)
    # the head turns left by one cell: the object now lies one cell to the right (i - 1)
    shift = shift_for_rotation(cfg, cfg.d_theta, 0.0)
    assert shift == (-1, 0)
    state = step(cfg, state, np.zeros_like(l1), np.zeros_like(l0), shift=shift)
    p = np.asarray(occupancy(state))
    assert np.unravel_index(p.argmax(), p.shape) == (2, 2, 1)


# ------------------------------------------------------------------ numerical stability
def test_one_hundred_thousand_steps_of_extreme_evidence():
    cfg = BVMConfig(n_distance=3, rho_min=1.0, rho_max=3.0, d_theta_deg=60, d_phi_deg=60,
                    theta_range_deg=(-180, 180), phi_range_deg=(-90, 90))
    rng = np.random.default_rng(5)
    strong = np.where(rng.random(cfg.shape) < 0.5, 1000.0, -1000.0).astype(np.float32)
    strong[0, 0, 0], strong[1, 2, 1] = np.inf, -np.inf        # ideal-sensor certainties
    zero = jnp.zeros(cfg.shape, jnp.float32)
    strong = jnp.asarray(strong)

    @jax.jit
    def many(state):
        def body(n, s):
            # every 1000 steps the evidence flips; every 7th step brings none
            sign = jnp.where((n // 1000) % 2 == 0, 1.0, -1.0)
            evidence = jnp.where(n % 7 == 0, zero, sign * strong)
            return step(cfg, s, evidence, zero, shift=jnp.array([n % 3 - 1, 0]))
        return jax.lax.fori_loop(0, 100_000, body, state)

    state = many(init_state(cfg))
    probabilities = _joint(state)
    assert np.all(np.isfinite(probabilities))
    assert probabilities.min() >= 0.0 and probabilities.max() <= 1.0 + 1e-6
    np.testing.assert_allclose(probabilities.sum(axis=(-2, -1)), 1.0, atol=1e-5)
    for planes in (state.velocity_planes, state.occupied_planes):
        assert bool(jnp.all(jnp.isfinite(planes)))


def test_certain_contradictions_without_transition_noise_stay_finite():
    # eps = 0: a cell predicted certainly empty then measured certainly occupied
    cfg = BVMConfig(n_distance=2, rho_min=1.0, rho_max=2.0, d_theta_deg=90, d_phi_deg=90,
                    epsilon=0.0)
    state = init_state(cfg)
    for evidence in (-np.inf, np.inf, -np.inf, np.inf):
        state = step(cfg, state, np.full(cfg.shape, evidence), np.zeros(cfg.shape))
        probabilities = _joint(state)
        assert np.all(np.isfinite(probabilities))
        np.testing.assert_allclose(probabilities.sum(axis=(-2, -1)), 1.0, atol=1e-5)
    assert np.asarray(occupancy(state)).min() > 0.99


# ----------------------------------------------------------------- runners and buffers
def test_run_and_step_into_equal_repeated_steps():
    cfg = PARTIAL
    rng = np.random.default_rng(6)
    l1 = rng.normal(0, 2, (5,) + cfg.shape).astype(np.float32)
    l0 = rng.normal(0, 2, (5,) + cfg.shape).astype(np.float32)
    shifts = rng.integers(-2, 3, (5, 2)).astype(np.int32)
    looped = init_state(cfg)
    double, scratch = init_state(cfg), init_state(cfg)
    for n in range(5):
        shift = tuple(int(v) for v in shifts[n])
        looped = step(cfg, looped, l1[n], l0[n], shift=shift)
        double, scratch = step_into(cfg, double, scratch, l1[n], l0[n], shift=shift), double
    np.testing.assert_allclose(_joint(double), _joint(looped), atol=1e-7)
    np.testing.assert_allclose(_joint(run(cfg, init_state(cfg), l1, l0, shifts)),
                               _joint(looped), atol=1e-6)
    unshifted = init_state(cfg)
    for n in range(5):
        unshifted = step(cfg, unshifted, l1[n], l0[n])
    np.testing.assert_allclose(_joint(run(cfg, init_state(cfg), l1, l0)), _joint(unshifted),
                               atol=1e-6)


# ------------------------------------------------------------------------- bad input
def test_bad_inputs_raise_config_errors():
    state = init_state(FULL)
    zeros = np.zeros(FULL.shape)
    with pytest.raises(ConfigError, match="loglik_occupied"):
        step(FULL, state, np.zeros((2, 2, 2)), zeros)
    with pytest.raises(ConfigError, match="loglik_empty"):
        step(FULL, state, zeros, np.zeros(FULL.shape[:2]))
    with pytest.raises(ConfigError, match="grid shape"):
        step(PARTIAL, state, np.zeros(PARTIAL.shape), np.zeros(PARTIAL.shape))
    with pytest.raises(ConfigError, match="shift"):
        step(FULL, state, zeros, zeros, shift=(0.5, 1))
    with pytest.raises(ConfigError, match="shift"):
        step(FULL, state, zeros, zeros, shift=(1, 2, 3))
    with pytest.raises(ConfigError, match="cfg"):
        step("map", state, zeros, zeros)
    with pytest.raises(ConfigError, match="scratch"):
        step_into(FULL, state, state, zeros, zeros)
    with pytest.raises(ConfigError, match="probabilities"):
        from_joint(FULL, -np.ones(FULL.shape + (2, 7)))
    with pytest.raises(ConfigError, match="probabilities"):
        from_joint(FULL, np.ones(FULL.shape + (7, 2)))
    with pytest.raises(ConfigError, match="n_steps"):
        run(FULL, state, zeros, zeros)


# ------------------------------------------------------- an independent, cell-by-cell reference
# Written from eqs 2.12-2.16 and Fig. 2.10 alone, sharing nothing with impep.models.bvm or the
# bench's NumPy reference (no offsets, clip or floor imported): the velocity of each name moves
# the cell by one index along its axis, the antecedent of cell c for velocity v is c - v,
# P(A) = 1/7, beyond the distance and elevation borders the antecedent is unknown (P(O) = 1/2,
# P(V) = 1/7), azimuth wraps on a full circle.
_THESIS_OFFSETS = {"stay": (0, 0, 0), "+rho": (1, 0, 0), "-rho": (-1, 0, 0),
                   "+theta": (0, 1, 0), "-theta": (0, -1, 0), "+phi": (0, 0, 1),
                   "-phi": (0, 0, -1)}
_CLIP_NATS = 30.0
_FLOOR = 1e-20


def _cell_by_cell_step(cfg, previous, l1, l0, wraps):
    n, t, q = cfg.shape
    out = np.zeros_like(previous, dtype=np.float64)
    eps = cfg.epsilon
    for k in range(n):
        for i in range(t):
            for j in range(q):
                alpha = np.zeros((2, 7))
                for v, name in enumerate(VELOCITIES):
                    dk, di, dj = _THESIS_OFFSETS[name]
                    a_k, a_i, a_j = k - dk, i - di, j - dj
                    if wraps:
                        a_i %= t
                    if 0 <= a_k < n and 0 <= a_i < t and 0 <= a_j < q:
                        cell = previous[a_k, a_i, a_j].astype(np.float64)
                        p_v, p_o = cell.sum(axis=0)[v], cell.sum(axis=1)
                    else:
                        p_v, p_o = 1 / 7, np.array([0.5, 0.5])
                    for o in (0, 1):
                        stay = p_o[o] * (1 - eps) + p_o[1 - o] * eps
                        alpha[o, v] = max(p_v, _FLOOR) * stay / 7
                d = min(max(float(l1[k, i, j]) - float(l0[k, i, j]), -_CLIP_NATS), _CLIP_NATS)
                beta = alpha * np.array([[1.0], [math.exp(d)]])
                out[k, i, j] = beta / beta.sum()
    return out


def test_the_constants_that_shape_every_map_are_pinned():
    from impep.models import bvm

    assert bvm.EVIDENCE_CLIP_NATS == 30.0
    assert bvm.VELOCITY_FLOOR == 1e-20
    assert dict(zip(bvm.VELOCITIES, bvm.VELOCITY_OFFSETS, strict=True)) == _THESIS_OFFSETS


@given(seed=st.integers(0, 2**31 - 1), wrap=st.booleans(),
       evidence=st.floats(0.1, 60.0))
def test_step_equals_a_cell_by_cell_reference_written_from_the_equations(seed, wrap, evidence):
    cfg = BVMConfig(n_distance=3, rho_min=1.0, rho_max=2.0,
                    d_theta_deg=90.0 if wrap else 30.0, d_phi_deg=60.0,
                    theta_range_deg=(-180.0, 180.0) if wrap else (-45.0, 45.0), epsilon=0.01)
    rng = np.random.default_rng(seed)
    previous = rng.random(cfg.shape + (2, 7)) ** 3 + 1e-6
    previous /= previous.sum(axis=(-2, -1), keepdims=True)
    l1 = rng.normal(0, evidence, cfg.shape).astype(np.float32)
    l0 = rng.normal(0, evidence, cfg.shape).astype(np.float32)
    state = from_joint(cfg, previous.astype(np.float32))
    ours = np.asarray(joint(step(cfg, state, l1, l0)), np.float64)
    expected = _cell_by_cell_step(cfg, np.asarray(joint(state)), l1, l0, cfg.wraps_azimuth)
    assert cfg.wraps_azimuth == wrap
    np.testing.assert_allclose(ours, expected, rtol=2e-4, atol=1e-6)
