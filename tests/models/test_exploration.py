"""Entropy-based active exploration (thesis sec. 4.1, eqs 4.1-4.3, Fig. 4.1) on hand-built maps."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from impep.models.bvm import BVMConfig, from_joint, init_state, occupancy, step
from impep.models.errors import ConfigError
from impep.models.exploration import (
    FRONTIER_TOLERANCE,
    entropy,
    entropy_gradient,
    frontier,
    gaze_target,
    uncertainty_interest,
)
from impep.reports.benchmarks.bvm import reference_interest

CFG = BVMConfig(n_distance=5, rho_min=1.0, rho_max=3.0, d_theta_deg=30, d_phi_deg=30)
PARTIAL = BVMConfig(n_distance=4, rho_min=1.0, rho_max=3.0, d_theta_deg=30, d_phi_deg=30,
                    theta_range_deg=(-90, 90), phi_range_deg=(-30, 60))


def _cells(cfg: BVMConfig, occupancy: np.ndarray, stay: float = 1 / 7) -> np.ndarray:
    """A joint with the given P(O=1) per cell, P(V=stay) = stay and the rest uniform."""
    velocity = np.full(7, (1 - stay) / 6)
    velocity[0] = stay
    occupancy = np.asarray(occupancy, dtype=float)[..., None, None]
    both = np.concatenate([1 - occupancy, occupancy], axis=-2)
    return both * velocity


def _direction(cfg: BVMConfig, theta_deg: float, phi_deg: float) -> tuple[int, int]:
    _, i, j = (int(v) for v in cfg.cell_index(1.5, math.radians(theta_deg),
                                              math.radians(phi_deg)))
    return i, j


# ---------------------------------------------------------------------------- entropy
def test_entropy_limits_and_a_hand_computed_cell():
    assert np.allclose(np.asarray(entropy(init_state(CFG))), math.log(14), atol=1e-6)
    probabilities = np.zeros(CFG.shape + (2, 7))
    probabilities[..., 1, 0] = 1.0                      # certainly occupied and static
    probabilities[1, 2, 3] = 0.0
    probabilities[1, 2, 3, :, 0] = 0.5                  # O unknown, V certain: log 2
    probabilities[2, 2, 3] = 0.0
    probabilities[2, 2, 3, 1, :4] = 0.25                # four equal states: log 4
    h = np.array(entropy(from_joint(CFG, probabilities)))
    assert h[1, 2, 3] == pytest.approx(math.log(2), abs=1e-6)
    assert h[2, 2, 3] == pytest.approx(math.log(4), abs=1e-6)
    h[1, 2, 3] = h[2, 2, 3] = 0.0
    np.testing.assert_allclose(h, 0.0, atol=1e-6)


@given(seed=st.integers(0, 2**32 - 1), concentration=st.floats(0.05, 5.0))
def test_interest_agrees_with_the_numpy_reference(seed, concentration):
    rng = np.random.default_rng(seed)
    cfg = PARTIAL if seed % 2 else CFG
    probabilities = rng.gamma(concentration, size=cfg.shape + (2, 7))
    probabilities /= probabilities.sum(axis=(-2, -1), keepdims=True)
    state = from_joint(cfg, probabilities)
    h, magnitude, mask, interest = reference_interest(cfg, probabilities)
    np.testing.assert_allclose(np.asarray(entropy(state)), h, atol=1e-5)
    _, ours_magnitude = entropy_gradient(cfg, entropy(state))
    np.testing.assert_allclose(np.asarray(ours_magnitude), magnitude, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(frontier(cfg, state)), mask)
    ours = np.asarray(uncertainty_interest(cfg, state))
    np.testing.assert_allclose(ours, interest, atol=1e-5)
    assert ours.min() >= 0.0 and ours.max() <= 1.0 + 1e-6


# --------------------------------------------------------------------------- gradient
def test_gradient_is_a_backward_difference_with_wrap():
    n, t, p = CFG.shape
    k, i, j = np.meshgrid(np.arange(n), np.arange(t), np.arange(p), indexing="ij")
    h = (1.0 * k + 10.0 * i + 100.0 * j).astype(np.float32)
    gradient, magnitude = (np.asarray(x) for x in entropy_gradient(CFG, h))
    np.testing.assert_allclose(gradient[1:, :, :, 0], 1.0)
    np.testing.assert_allclose(gradient[0, :, :, 0], 0.0)       # no nearer neighbour
    np.testing.assert_allclose(gradient[:, 1:, :, 1], 10.0)
    np.testing.assert_allclose(gradient[:, 0, :, 1], -10.0 * (t - 1))  # wraps: 0 - (T-1)
    np.testing.assert_allclose(gradient[:, :, 1:, 2], 100.0)
    np.testing.assert_allclose(gradient[:, :, 0, 2], 0.0)       # no lower neighbour
    np.testing.assert_allclose(magnitude, np.sqrt((gradient ** 2).sum(-1)), rtol=1e-6)


def test_gradient_of_a_partial_map_does_not_wrap():
    n, t, p = PARTIAL.shape
    h = np.tile(np.arange(t, dtype=np.float32)[None, :, None], (n, 1, p))
    gradient, _ = entropy_gradient(PARTIAL, h)
    gradient = np.asarray(gradient)
    np.testing.assert_allclose(gradient[:, 0, :, 1], 0.0)
    np.testing.assert_allclose(gradient[:, 1:, :, 1], 1.0)
    with pytest.raises(ConfigError, match="entropy_map"):
        entropy_gradient(PARTIAL, h[:, :-1])


# --------------------------------------------------------------------------- frontier
def test_frontier_is_the_last_free_cell_before_the_first_occupied():
    n, t, p = CFG.shape
    occupancy = np.full(CFG.shape, 0.2)
    occupancy[3:, 0, 0] = 0.9                 # first occupied at k=3 -> frontier at k=2
    occupancy[0, 1, 0] = 0.5                  # nearest cell occupied (0.5 counts) -> none
    occupancy[1, 2, 0] = 0.7                  # occupied at k=1 -> frontier at k=0
    occupancy[2, 3, 0], occupancy[4, 3, 0] = 0.6, 0.1   # only the first occupied matters
    mask = np.asarray(frontier(CFG, from_joint(CFG, _cells(CFG, occupancy))))
    assert mask[:, 0, 0].tolist() == [False, False, True, False, False]
    assert not mask[:, 1, 0].any()
    assert mask[:, 2, 0].tolist() == [True, False, False, False, False]
    assert mask[:, 3, 0].tolist() == [False, True, False, False, False]
    untouched = np.ones((t, p), bool)
    untouched[:4, 0] = False
    assert mask[n - 1][untouched].all()       # no occupied cell: the farthest one
    assert (mask.sum(axis=0) == untouched + np.array([1, 0, 1, 1] + [0] * (t - 4))[:, None]
            * np.eye(1, p, dtype=bool)).all()


def test_unexplored_map_has_no_frontier_and_zero_interest():
    state = init_state(CFG)                   # P(O=1) = 0.5 everywhere: nothing is free
    assert not np.asarray(frontier(CFG, state)).any()
    interest = np.asarray(uncertainty_interest(CFG, state))
    assert np.all(interest == 0.0) and not np.isnan(interest).any()


def test_uniformly_free_map_has_zero_gradient_and_zero_interest():
    state = from_joint(CFG, _cells(CFG, np.full(CFG.shape, 0.1)))
    assert np.asarray(frontier(CFG, state))[-1].all()
    interest = np.asarray(uncertainty_interest(CFG, state))
    assert np.all(interest == 0.0) and not np.isnan(interest).any()


# ---------------------------------------------------------------------------- U_C
def test_interest_formula_on_a_hand_built_map():
    # free space with one uncertain distant cell: the frontier cells of all directions are
    # the farthest ones; entropy differs only in one direction's last cell
    occupancy = np.full(CFG.shape, 0.1)
    i, j = _direction(CFG, 45, 15)
    occupancy[-1, i, j] = 0.4
    state = from_joint(CFG, _cells(CFG, occupancy))
    interest = np.asarray(uncertainty_interest(CFG, state))
    h = np.asarray(entropy(state))
    _, magnitude = (np.asarray(x) for x in entropy_gradient(CFG, h))
    mask = np.asarray(frontier(CFG, state))
    assert mask[-1].all() and mask.sum() == CFG.n_theta * CFG.n_phi
    largest = magnitude[mask].max()
    expected = np.where(mask, (1 - occupancy) * magnitude / largest, 0.0)
    np.testing.assert_allclose(interest, expected, atol=1e-6)
    # the uncertain cell has the steepest gradient: U = 1 - P(O=1) = 0.6 there
    assert interest[-1, i, j] == pytest.approx(0.6, abs=1e-6)
    assert np.unravel_index(interest.argmax(), interest.shape) == (CFG.n_distance - 1, i, j)


# ------------------------------------------------------------------------ gaze target
def test_gaze_target_is_the_bisector_of_the_best_cell():
    occupancy = np.full(CFG.shape, 0.1)
    i, j = _direction(CFG, -75, 45)
    occupancy[-1, i, j] = 0.4
    theta, phi = gaze_target(CFG, from_joint(CFG, _cells(CFG, occupancy)), (0.0, 0.0))
    _, centre_theta, centre_phi = CFG.cell_center(CFG.n_distance - 1, i, j)
    assert float(theta) == pytest.approx(centre_theta, abs=1e-6)
    assert float(phi) == pytest.approx(centre_phi, abs=1e-6)
    assert math.degrees(float(theta)) == pytest.approx(-75.0, abs=1e-4)


@pytest.mark.parametrize("heading_deg,expected_deg", [((50, 0), 60), ((-50, 0), -60),
                                                      ((130, 0), 60), ((-100, 0), -60)])
def test_ties_break_toward_the_heading(heading_deg, expected_deg):
    occupancy = np.full(CFG.shape, 0.1)
    for theta in (-60, 60):                   # two mirror-image, equally interesting cells
        i, j = _direction(CFG, theta - 15, 15)
        occupancy[-1, i, j] = 0.4
    state = from_joint(CFG, _cells(CFG, occupancy))
    heading = tuple(math.radians(v) for v in heading_deg)
    theta, _ = gaze_target(CFG, state, heading)
    assert math.degrees(float(theta)) + 15 == pytest.approx(expected_deg, abs=1e-4)


def test_ties_use_great_circle_distance_not_azimuth():
    # candidate A near the zenith at theta = 15 deg, candidate B on the horizon at 105 deg;
    # heading (150, 80) deg is 135 deg of azimuth from A but only ~24 deg of arc away
    cfg = BVMConfig(n_distance=3, rho_min=1.0, rho_max=3.0, d_theta_deg=30, d_phi_deg=10)
    occupancy = np.full(cfg.shape, 0.1)
    a = _direction(cfg, 15, 75)
    b = _direction(cfg, 105, 5)
    for i, j in (a, b):
        occupancy[-1, i, j] = 0.4
    state = from_joint(cfg, _cells(cfg, occupancy))
    interest = np.asarray(uncertainty_interest(cfg, state))
    assert interest[-1][a] == pytest.approx(interest[-1][b], rel=1e-6)
    theta, phi = gaze_target(cfg, state, (math.radians(150), math.radians(80)))
    assert (round(math.degrees(float(theta))), round(math.degrees(float(phi)))) == (15, 75)


def test_all_zero_interest_keeps_the_gaze_nearest_the_heading():
    theta, phi = gaze_target(CFG, init_state(CFG), (math.radians(100), math.radians(-20)))
    assert math.degrees(float(theta)) == pytest.approx(105.0, abs=1e-4)
    assert math.degrees(float(phi)) == pytest.approx(-15.0, abs=1e-4)


def test_exploration_runs_inside_jit_with_a_traced_heading():
    occupancy = np.full(CFG.shape, 0.1)
    for theta in (-60, 60):
        i, j = _direction(CFG, theta - 15, 15)
        occupancy[-1, i, j] = 0.4
    state = from_joint(CFG, _cells(CFG, occupancy))
    target = jax.jit(lambda s, h: gaze_target(CFG, s, h))
    theta, _ = target(state, jnp.array([1.0, 0.0]))
    assert math.degrees(float(theta)) == pytest.approx(45.0, abs=1e-4)


def test_exploration_after_observing_an_object():
    l1 = np.zeros(CFG.shape, np.float32)
    l0 = np.zeros(CFG.shape, np.float32)
    i, j = _direction(CFG, 15, 15)
    l0[:3, i, j] = 2.0                         # free space in front of an object at k = 3
    l1[3, i, j] = 2.0
    state = step(CFG, init_state(CFG), l1, l0)
    mask = np.asarray(frontier(CFG, state))
    assert mask[2, i, j] and mask.sum() == 1
    interest = np.array(uncertainty_interest(CFG, state))
    p_occupied = float(np.asarray(occupancy(state))[2, i, j])
    assert p_occupied < 0.5
    # the only frontier cell: its gradient is the maximum, so U = 1 - P(O = 1)
    assert interest[2, i, j] == pytest.approx(1 - p_occupied, abs=1e-6)
    interest[2, i, j] = 0.0
    assert np.all(interest == 0.0)


def test_bad_inputs_raise_config_errors():
    state = init_state(CFG)
    with pytest.raises(ConfigError, match="heading"):
        gaze_target(CFG, state, (0.0,))
    with pytest.raises(ConfigError, match="heading"):
        gaze_target(CFG, state, (np.nan, 0.0))
    with pytest.raises(ConfigError, match="grid shape"):
        frontier(PARTIAL, state)
    with pytest.raises(ConfigError, match="BVMState"):
        entropy(np.zeros(3))


@pytest.mark.parametrize("use_jit", [True, False], ids=["jit", "no-jit"])
def test_jit_and_eager_agree(use_jit):
    rng = np.random.default_rng(7)
    probabilities = rng.gamma(0.3, size=PARTIAL.shape + (2, 7))
    state = from_joint(PARTIAL, probabilities / probabilities.sum(axis=(-2, -1), keepdims=True))
    expected = np.asarray(uncertainty_interest(PARTIAL, state))
    expected_gaze = [float(v) for v in gaze_target(PARTIAL, state, (0.3, 0.2))]
    if use_jit:
        ours = np.asarray(jax.jit(lambda s: uncertainty_interest(PARTIAL, s))(state))
        gaze = jax.jit(lambda s: gaze_target(PARTIAL, s, (0.3, 0.2)))(state)
    else:
        with jax.disable_jit():
            ours = np.asarray(uncertainty_interest(PARTIAL, state))
            gaze = gaze_target(PARTIAL, state, (0.3, 0.2))
    np.testing.assert_allclose(ours, expected, atol=1e-6)
    assert [float(v) for v in gaze] == pytest.approx(expected_gaze, abs=1e-6)


# ------------------------------------------------------- frontier on genuinely unknown maps
def _partly_seen_map(cfg: BVMConfig, drift_nats: float, steps: int = 30):
    """Vision saw free space out to k = 2 in one direction and an object at k = 3 in another;
    every other cell was never seen, only nudged by weak evidence of emptiness at every step
    (the binaural looks' far-field likelihood) until it drifts a little below 0.5."""
    seen_free = _direction(cfg, 15, 15)
    seen_object = _direction(cfg, -45, 15)
    l1 = np.zeros(cfg.shape, np.float32)
    l0 = np.full(cfg.shape, drift_nats, np.float32)
    state = init_state(cfg)
    for n in range(steps):
        o, e = l1.copy(), l0.copy()
        if n == steps - 1:
            e[:3][(slice(None), *seen_free)] = 3.0          # free out to k = 2, then unknown
            e[:3][(slice(None), *seen_object)] = 3.0        # free in front of the object
            o[(3, *seen_object)] = 3.0
        state = step(cfg, state, o, e)
    return state, seen_free, seen_object


@pytest.mark.parametrize("drift_nats", [1e-4, 5e-4, 2e-3])
def test_the_frontier_is_where_known_empty_meets_unknown(drift_nats):
    state, seen_free, seen_object = _partly_seen_map(CFG, drift_nats)
    p = np.asarray(occupancy(state))
    unseen = np.ones(CFG.shape[1:], bool)
    unseen[seen_free] = unseen[seen_object] = False
    # the unknown drifted below 0.5 (the strict rule's trap), but by less than the tolerance
    drifted = p[:, unseen]
    assert drifted.max() < 0.5 and drifted.min() > 0.5 - FRONTIER_TOLERANCE
    mask = np.asarray(frontier(CFG, state))
    assert mask[:, seen_free[0], seen_free[1]].tolist() == [False, False, True, False, False]
    assert mask[:, seen_object[0], seen_object[1]].tolist() == [False, False, True, False,
                                                                  False]
    assert not mask[:, unseen].any()          # no frontier at the far end of unexplored rays
    # the strict P < .5 of the thesis's text reads every drifted ray as seen empty
    strict = np.asarray(frontier(CFG, state, tolerance=0.0))
    assert strict[-1][unseen].all()
    # U_C lives on the two frontier cells only, and the gaze goes to one of them
    interest = np.asarray(uncertainty_interest(CFG, state))
    assert set(zip(*np.nonzero(interest), strict=True)) <= {(2, *seen_free), (2, *seen_object)}
    assert interest.max() > 0.0
    theta, phi = gaze_target(CFG, state, (0.0, 0.0))
    direction = _direction(CFG, math.degrees(float(theta)), math.degrees(float(phi)))
    assert direction in (seen_free, seen_object)


def test_frontier_tolerance_is_checked():
    state = init_state(CFG)
    for bad in (-0.1, 0.5, "x"):
        with pytest.raises(ConfigError, match="tolerance"):
            frontier(CFG, state, tolerance=bad)
