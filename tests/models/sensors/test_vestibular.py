"""Vestibular particle filter: eqs 2.7-2.8, Fig. 2.13, Fig. 2.18; BVM egomotion shift."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError
from impep.models.sensors.vestibular import (
    SENSOR_TO_EGOCENTRIC,
    VestibularFilter,
    VestibularParams,
    egomotion_shift,
    rotation_ypr,
    synthetic_rotation_imu,
    vestibular_init,
    vestibular_step,
    ypr_from_rotation,
)

RATE = 100.0
CFG = BVMConfig(n_distance=10, rho_min=1.0, rho_max=11.0, d_theta_deg=1, d_phi_deg=2)


def _motion(seconds: float, rate: float = RATE) -> np.ndarray:
    t = np.arange(int(seconds * rate)) / rate
    return np.stack([
        np.radians(30) * np.sin(2 * np.pi * 0.1 * t),
        np.radians(15) * np.sin(2 * np.pi * 0.07 * t + 0.3),
        np.radians(10) * np.sin(2 * np.pi * 0.13 * t + 1.0),
    ], -1)


def _angle_errors_deg(estimate_ypr, true_ypr):
    return np.degrees(np.mod(estimate_ypr - true_ypr + np.pi, 2 * np.pi) - np.pi)


# ----------------------------------------------------------------------------- rotations
@given(y=st.floats(-3.1, 3.1), p=st.floats(-1.5, 1.5), r=st.floats(-3.1, 3.1))
def test_eq_2_7_matrix_is_yaw_then_pitch_then_roll(y, p, r):
    c, s = math.cos, math.sin
    printed = np.array([  # the matrix of eq. 2.7 as printed
        [c(y) * c(p), c(y) * s(p) * s(r) - s(y) * c(r), c(y) * s(p) * c(r) + s(y) * s(r)],
        [s(y) * c(p), c(y) * c(r) + s(y) * s(p) * s(r), -c(y) * s(r) + s(y) * s(p) * c(r)],
        [-s(p), c(p) * s(r), c(p) * c(r)],
    ])
    ours = rotation_ypr(y, p, r)
    assert np.allclose(ours, printed, atol=1e-12)
    assert np.allclose(ours, Rotation.from_euler("ZYX", [y, p, r]).as_matrix(), atol=1e-12)
    assert np.allclose(ypr_from_rotation(ours), [y, p, r], atol=1e-9)


def test_synthetic_imu_follows_the_sensor_conventions():
    ypr = np.zeros((5, 3))
    ypr[:, 0] = 0.02 * np.arange(5)  # yaw at 2 rad/s at 100 Hz
    ypr[:, 1] = 0.3  # pitched nose down
    gyro, accel, rotation = synthetic_rotation_imu(ypr, RATE)
    assert np.allclose(accel[:, 0], -9.81 * np.sin(0.3))  # specific force, up at rest
    assert np.allclose(np.linalg.norm(accel, axis=1), 9.81)
    # yawing about the geocentric vertical while pitched: body rates mix z and x
    assert np.allclose(np.linalg.norm(gyro, axis=1), 2.0, rtol=1e-3)
    assert np.allclose(rotation, rotation_ypr(ypr[:, 0], ypr[:, 1], ypr[:, 2]))


# ------------------------------------------------------------------------ filter behaviour
@pytest.fixture(scope="module")
def biased_run():
    true = _motion(40.0)
    gyro, accel, _ = synthetic_rotation_imu(true, RATE, sigma_gyro=0.01, sigma_accel=0.02,
                                            gyro_bias=(0.003, -0.002, 0.004), rng=1)
    return true, VestibularFilter(seed=0).run(gyro, accel, RATE)


def test_fig_2_18_pitch_and_roll_stay_bounded_while_yaw_drifts(biased_run):
    true, track = biased_run
    err = _angle_errors_deg(track.ypr, true)
    n = len(true)
    early, late = slice(0, n // 4), slice(3 * n // 4, n)
    for axis in (1, 2):  # pitch, roll: gravity bounds the drift
        assert np.sqrt(np.mean(err[:, axis] ** 2)) < 2.5
        assert np.abs(err[late, axis]).max() < 4.0
    yaw = np.abs(err[:, 0])
    assert yaw[late].mean() > 3 * yaw[early].mean()  # yaw drifts slowly...
    assert yaw[late].mean() > 3 * np.abs(err[late, 1:]).mean()  # ...and is not bounded
    # the drift is the integrated yaw-rate bias (0.004 rad/s), not something worse
    assert yaw[-1] < 2.0 * math.degrees(0.004 * n / RATE)


def test_unbiased_imu_tracks_as_well_as_madgwick():
    from ahrs.filters import Madgwick

    true = _motion(30.0)
    gyro, accel, _ = synthetic_rotation_imu(true, RATE, sigma_gyro=0.01, sigma_accel=0.02,
                                            rng=2)
    track = VestibularFilter(seed=3).run(gyro, accel, RATE)
    ours = np.sqrt(np.mean(_angle_errors_deg(track.ypr, true) ** 2, axis=0))
    quaternions = Madgwick(gyr=gyro, acc=accel, frequency=RATE).Q
    theirs_ypr = ypr_from_rotation(Rotation.from_quat(quaternions, scalar_first=True).as_matrix())
    theirs = np.sqrt(np.mean(_angle_errors_deg(theirs_ypr, true) ** 2, axis=0))
    assert np.all(ours[1:] < 0.25)  # degrees
    assert np.all(ours[1:] < 1.5 * theirs[1:])
    assert ours[0] < 2.0 * theirs[0] + 0.2


def test_outputs_have_the_documented_shapes_and_meaning(biased_run):
    true, track = biased_run
    n = len(true)
    assert track.rotation.shape == (n, 3, 3) and track.ypr.shape == (n, 3)
    assert track.omega.shape == track.ypr_std.shape == track.omega_std.shape == (n, 3)
    assert track.angle_spread.shape == track.ess.shape == track.resampled.shape == (n,)
    assert track.seed == 0 and track.rate_hz == RATE
    eye = np.einsum("tji,tjk->tik", track.rotation, track.rotation)
    assert np.allclose(eye, np.eye(3), atol=1e-4)  # rotations stay orthonormal
    assert np.allclose(ypr_from_rotation(track.rotation), track.ypr, atol=1e-5)
    # Z up: the estimated vertical in the sensor frame follows the true one
    up_true = rotation_ypr(*true[-1])[2]
    assert np.degrees(np.arccos(np.clip(track.rotation[-1, 2] @ up_true, -1, 1))) < 4.0
    # angular velocity estimate follows the gyro (body rates, x y z)
    assert np.all(track.angle_spread > 0) and np.all(track.ypr_std[10:] > 0)
    assert np.all(track.ess <= 200 + 1e-3) and np.all(track.ess >= 1.0)
    # resampling happens only when the effective sample size drops below one half
    assert np.all(track.ess[track.resampled] < 100.0)
    assert np.all(track.ess[~track.resampled] >= 100.0)


def test_angular_velocity_estimate_tracks_the_gyro():
    gyro = np.tile([0.1, -0.2, 0.5], (101, 1))
    accel = np.tile([0.0, 0.0, 9.81], (101, 1))
    track = VestibularFilter(seed=0).run(gyro, accel, RATE)
    gain = 1.0 / (1.0 + 0.01 ** 2)  # prior sigma_omega = 1 rad/s shrinks the reading
    assert np.allclose(track.omega[1:].mean(axis=0), gain * gyro[0], atol=2e-3)
    assert np.allclose(track.omega_std[1:].mean(axis=0), 0.01, rtol=0.2)


def test_streaming_and_batch_agree():
    true = _motion(3.0)
    gyro, accel, _ = synthetic_rotation_imu(true, RATE, sigma_gyro=0.01, sigma_accel=0.02,
                                            rng=4)
    batch = VestibularFilter(seed=0).run(gyro, accel, RATE)
    streaming = VestibularFilter(seed=0)
    estimates = [streaming.step(g, a, 1.0 / RATE) for g, a in zip(gyro, accel, strict=True)]
    ypr = np.stack([e.ypr for e in estimates])
    assert np.allclose(ypr[0], batch.ypr[0], atol=1e-6)  # same initialisation
    assert np.abs(_angle_errors_deg(ypr, batch.ypr)).max() < 0.5
    assert np.abs(_angle_errors_deg(ypr, true)).max() < 1.0


def test_functional_step_is_pure_and_deterministic_for_a_key():
    params = VestibularParams()
    key = jax.random.key(5)
    state, first = vestibular_init(params, [0.0, 0.0, 9.81], key)
    before = np.asarray(state.rotation).copy()
    a = vestibular_step(params, state, [0.0, 0.0, 0.3], [0.0, 0.0, 9.81], 0.01, key)
    b = vestibular_step(params, state, [0.0, 0.0, 0.3], [0.0, 0.0, 9.81], 0.01, key)
    assert np.array_equal(np.asarray(a[0].rotation), np.asarray(b[0].rotation))
    assert np.array_equal(np.asarray(state.rotation), before)  # state was not mutated
    assert float(a[1].ypr[0]) == pytest.approx(0.003, abs=3e-4)
    assert float(jax.scipy.special.logsumexp(a[0].log_weights)) == pytest.approx(0.0, abs=1e-5)


def test_initial_state_is_levelled_by_gravity():
    pitch, roll = 0.2, -0.35
    accel = rotation_ypr(0.0, pitch, roll).T @ np.array([0.0, 0.0, 9.81])
    f = VestibularFilter(seed=1)
    estimate = f.step([0.0, 0.0, 0.0], accel, 0.01)
    assert np.allclose(estimate.ypr, [0.0, pitch, roll], atol=0.01)
    assert float(estimate.ess) == pytest.approx(200.0)


@pytest.mark.parametrize("threshold, expected", [(1.0, True), (0.0, False)])
def test_resampling_rule_thresholds(threshold, expected):
    gyro = np.tile([0.0, 0.0, 0.0], (30, 1))
    accel = np.tile([0.0, 0.5, 9.8], (30, 1))
    track = VestibularFilter(seed=0, resample_threshold=threshold).run(
        gyro, accel, RATE)
    assert np.all(track.resampled[1:] == expected)


def test_prior_proposal_of_the_thesis_runs_but_degenerates():
    true = _motion(2.0)
    gyro, accel, _ = synthetic_rotation_imu(true, RATE, sigma_gyro=0.01, sigma_accel=0.02)
    track = VestibularFilter(n_particles=64, seed=0, proposal="prior").run(gyro, accel, RATE)
    assert np.all(np.isfinite(track.ypr))
    assert np.median(track.ess[1:]) < 2.0  # why the conditional proposal is the default


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda f: f.run(np.zeros((5, 2)), np.zeros((5, 2)), RATE), "shape"),
        (lambda f: f.run(np.zeros((5, 3)), np.ones((5, 3)), 0.0), "rate_hz"),
        (lambda f: f.run(np.zeros((5, 3)), np.zeros((5, 3)), RATE), "non-zero"),
        (lambda f: f.run(np.full((5, 3), np.nan), np.ones((5, 3)), RATE), "finite"),
        (lambda f: (f.step([0, 0, 0], [0, 0, 9.81], 0.01), f.step([0, 0, 0], [0, 0, 9.81], 0)),
         "dt"),
        (lambda f: f.step([0, 0], [0, 0, 9.81], 0.01), "gyro"),
    ],
)
def test_filter_rejects_bad_input(call, match):
    with pytest.raises(ConfigError, match=match):
        call(VestibularFilter(seed=0))


@pytest.mark.parametrize(
    "kwargs, match",
    [({"n_particles": 0}, "n_particles"), ({"sigma_a": 0.0}, "sigma_a"),
     ({"resample_threshold": 1.5}, "resample_threshold"), ({"proposal": "magic"}, "proposal")],
)
def test_params_are_validated(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        VestibularParams(**kwargs)


# -------------------------------------------------------------------------- BVM egomotion
def test_yaw_left_moves_the_map_content_to_lower_azimuth_indices():
    before = rotation_ypr(0.0, 0.0, 0.0)
    after = rotation_ypr(math.radians(5.3), 0.0, 0.0)
    shift, rest = egomotion_shift(CFG, before, after)
    assert shift == (-5, 0) and rest[0] == pytest.approx(-0.3, abs=1e-9)
    # check against a world-fixed point: its cell index moves by exactly the shift
    world = np.array([4.0, 1.0, 0.3])  # sensor frame at the start: ahead, a bit left and up
    for angle in (math.radians(7.0), math.radians(-12.0)):
        after = rotation_ypr(angle, 0.0, 0.0)
        (d_i, d_j), _ = egomotion_shift(CFG, before, after)
        seen_before = SENSOR_TO_EGOCENTRIC @ world
        seen_after = SENSOR_TO_EGOCENTRIC @ (after.T @ before @ world)
        cells = [CFG.cell_index(np.linalg.norm(v), math.atan2(v[0], v[2]),
                                math.atan2(v[1], math.hypot(v[0], v[2]))) for v in
                 (seen_before, seen_after)]
        assert int(cells[1][1]) - int(cells[0][1]) == d_i
        assert d_j == 0


def test_pitch_down_moves_the_content_up_and_roll_is_ignored():
    before = rotation_ypr(0.3, 0.0, 0.0)
    (d_i, d_j), _ = egomotion_shift(CFG, before, before @ rotation_ypr(0.0, math.radians(4.0),
                                                                      0.0))
    assert (d_i, d_j) == (0, 2)
    shift, _ = egomotion_shift(CFG, before, before @ rotation_ypr(0.0, 0.0, 0.4))
    assert shift == (0, 0)


def test_sub_cell_rotations_accumulate_through_the_residual():
    rotation = rotation_ypr(0.0, 0.0, 0.0)
    residual = (0.0, 0.0)
    total = 0
    for _ in range(10):
        after = rotation @ rotation_ypr(math.radians(0.3), 0.0, 0.0)
        shift, residual = egomotion_shift(CFG, rotation, after, residual=residual)
        total += shift[0]
        rotation = after
    assert total == -3 and abs(residual[0]) < 0.5


def test_egomotion_shift_validates_matrices():
    with pytest.raises(ConfigError, match="rotation_before"):
        egomotion_shift(CFG, np.eye(2), np.eye(3))


def test_the_filter_is_a_carry_and_a_pure_step_driven_by_a_thin_class():
    """numpyro's shape: the key lives in the carry; the same carry gives the same step twice,
    and the class gives exactly what the pure functions give."""
    import jax

    from impep.models.sensors.vestibular import (
        FilterCarry,
        VestibularParams,
        filter_init,
        filter_run,
        filter_step,
    )

    gyro, accel, _ = synthetic_rotation_imu(_motion(10.0)[:40], RATE)
    params = VestibularParams()
    carry = filter_init(5)
    assert carry.particles is None and carry.seed == 5
    first, estimate = filter_step(params, carry, gyro[0], accel[0], 1 / RATE)
    assert carry.particles is None  # the carry passed in is not changed
    again, estimate_again = filter_step(params, carry, gyro[0], accel[0], 1 / RATE)
    np.testing.assert_array_equal(estimate.rotation, estimate_again.rotation)
    second, _ = filter_step(params, first, gyro[1], accel[1], 1 / RATE)
    assert not np.array_equal(np.asarray(jax.random.key_data(second.key)),
                              np.asarray(jax.random.key_data(first.key)))
    leaves, tree = jax.tree_util.tree_flatten(second)
    assert isinstance(jax.tree_util.tree_unflatten(tree, leaves), FilterCarry)
    _, track = filter_run(params, filter_init(5), gyro, accel, RATE)
    driven = VestibularFilter(seed=5)
    np.testing.assert_array_equal(driven.run(gyro, accel, RATE).ypr, track.ypr)
    assert driven.seed == 5 and driven.state is driven.carry.particles is not None
    driven.reset()
    assert driven.state is None
    with pytest.raises(ConfigError, match="seed must be an integer"):
        filter_init(1.5)


# ---------------------------------------------------------- opt-in gyro-bias state (issue 21)
BIAS = (0.003, -0.002, 0.004)  # rad/s, as in the thesis-era measurement against Madgwick


def _tilt_rms_deg(rotation, true_rotation) -> float:
    """RMS angle between the estimated and the true vertical in the sensor frame (yaw-free)."""
    cos = np.clip(np.sum(rotation[:, 2] * true_rotation[:, 2], axis=-1), -1.0, 1.0)
    return float(np.degrees(np.sqrt(np.mean(np.arccos(cos) ** 2))))


def _ahrs_rotation(quaternions) -> np.ndarray:
    return Rotation.from_quat(quaternions, scalar_first=True).as_matrix()


def test_gyro_bias_state_is_opt_in_and_the_thesis_filter_is_unchanged_bit_for_bit():
    gyro, accel, _ = synthetic_rotation_imu(_motion(4.0), RATE, sigma_gyro=0.01,
                                            sigma_accel=0.02, gyro_bias=BIAS, rng=7)
    assert VestibularParams().estimate_gyro_bias is False
    thesis = VestibularFilter(seed=2)
    track = thesis.run(gyro, accel, RATE)
    # the bias parameters are data of the params pytree: they must not reach the thesis filter
    other = VestibularFilter(seed=2, estimate_gyro_bias=False, sigma_bias=0.05,
                             sigma_bias_init=0.3, bias_discount=0.9)
    again = other.run(gyro, accel, RATE)
    for name in ("rotation", "ypr", "omega", "ypr_std", "omega_std", "angle_spread", "ess",
                 "resampled"):
        np.testing.assert_array_equal(getattr(again, name), getattr(track, name))
    assert track.gyro_bias is None and track.gyro_bias_std is None
    assert thesis.state.gyro_bias is None
    np.testing.assert_array_equal(np.asarray(other.state.rotation),
                                  np.asarray(thesis.state.rotation))
    step = VestibularFilter(seed=2).step(gyro[0], accel[0], 1 / RATE)
    assert step.gyro_bias is None


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_bias_state_beats_madgwick_mahony_and_ekf_on_tilt_with_a_gyro_bias(seed):
    from ahrs.filters import EKF, Madgwick, Mahony

    gyro, accel, true_rotation = synthetic_rotation_imu(
        _motion(30.0), RATE, sigma_gyro=0.01, sigma_accel=0.02, gyro_bias=BIAS, rng=seed)
    theirs = {name: _tilt_rms_deg(_ahrs_rotation(f(gyr=gyro, acc=accel, frequency=RATE).Q),
                                  true_rotation)
              for name, f in (("madgwick", Madgwick), ("mahony", Mahony), ("ekf", EKF))}
    # sigma_a = 0.1 m/s^2: the recording is a pure rotation (A = 0), as a head whose IMU sits
    # near its pan and tilt axes; the same sigma_a without the bias state is far behind
    ours = _tilt_rms_deg(VestibularFilter(n_particles=200, sigma_a=0.1, seed=seed,
                                          estimate_gyro_bias=True).run(gyro, accel,
                                                                       RATE).rotation,
                         true_rotation)
    thesis = _tilt_rms_deg(VestibularFilter(sigma_a=0.1, seed=seed).run(gyro, accel,
                                                                        RATE).rotation,
                           true_rotation)
    assert ours < 0.8 * min(theirs.values()), (ours, theirs)  # measured <= 0.62 x
    assert thesis > 3.0 * ours, (thesis, ours)  # measured >= 6 x
    # with the thesis's sigma_a = 0.3 the bias state brings it level with Madgwick
    level = _tilt_rms_deg(VestibularFilter(seed=seed, estimate_gyro_bias=True).run(
        gyro, accel, RATE).rotation, true_rotation)
    assert level < 1.2 * theirs["madgwick"], (level, theirs)


def test_the_bias_estimate_is_exposed_and_converges_on_the_observable_axes():
    gyro, accel, _ = synthetic_rotation_imu(_motion(30.0), RATE, sigma_gyro=0.01,
                                            sigma_accel=0.02, gyro_bias=BIAS, rng=4)
    track = VestibularFilter(sigma_a=0.1, seed=4, estimate_gyro_bias=True).run(gyro, accel,
                                                                                RATE)
    n = len(gyro)
    assert track.gyro_bias.shape == track.gyro_bias_std.shape == (n, 3)
    assert np.all(np.isfinite(track.gyro_bias)) and np.all(track.gyro_bias_std > 0)
    # the prior (0.01 rad/s per axis) narrows; x and y (mostly horizontal) converge to the
    # truth, z (near the vertical, observable only while tilted) more loosely
    assert np.allclose(track.gyro_bias_std[0], 0.01, rtol=0.3)
    assert np.all(track.gyro_bias_std[-1, :2] < 0.1 * track.gyro_bias_std[0, :2])
    error = np.abs(track.gyro_bias[-500:].mean(axis=0) - np.asarray(BIAS))
    assert np.all(error[:2] < 1.2e-3) and error[2] < 4e-3, error
    # Omega is the rate less the bias: the mean body rate follows gyro - bias
    residual = (gyro[1:] - track.gyro_bias[1:]) - track.omega[1:]
    assert np.abs(residual[-1000:].mean(axis=0)).max() < 1e-3


def test_bias_state_keeps_the_pure_keyed_step():
    from impep.models.sensors.vestibular import filter_init, filter_run, filter_step

    params = VestibularParams(estimate_gyro_bias=True)
    key = jax.random.key(3)
    state, first = vestibular_init(params, [0.0, 0.0, 9.81], key)
    assert state.gyro_bias.shape == (200, 3) and first.gyro_bias.shape == (3,)
    bias_before = np.asarray(state.gyro_bias).copy()
    a = vestibular_step(params, state, [0.01, 0.0, 0.3], [0.0, 0.0, 9.81], 0.01, key)
    b = vestibular_step(params, state, [0.01, 0.0, 0.3], [0.0, 0.0, 9.81], 0.01, key)
    np.testing.assert_array_equal(np.asarray(a[0].gyro_bias), np.asarray(b[0].gyro_bias))
    np.testing.assert_array_equal(np.asarray(state.gyro_bias), bias_before)  # not mutated
    # one step of the random walk: sigma_bias sqrt(dt) = 1e-5 rad/s (before any resampling)
    moved = np.asarray(a[0].gyro_bias) - bias_before
    if not bool(a[1].resampled):
        assert np.std(moved) == pytest.approx(1e-4 * math.sqrt(0.01), rel=0.2)
    # streaming and batch give the same kind of output and the class drives the pure functions
    gyro, accel, _ = synthetic_rotation_imu(_motion(1.0), RATE, gyro_bias=BIAS)
    _, track = filter_run(params, filter_init(6), gyro, accel, RATE)
    driven = VestibularFilter(seed=6, estimate_gyro_bias=True)
    np.testing.assert_array_equal(driven.run(gyro, accel, RATE).gyro_bias, track.gyro_bias)
    carry, estimate = filter_step(params, filter_init(6), gyro[0], accel[0], 1 / RATE)
    carry, estimate = filter_step(params, carry, gyro[1], accel[1], 1 / RATE)
    assert estimate.gyro_bias.shape == estimate.gyro_bias_std.shape == (3,)


@pytest.mark.parametrize(
    "kwargs, match",
    [({"estimate_gyro_bias": "yes"}, "estimate_gyro_bias"), ({"sigma_bias": 0.0}, "sigma_bias"),
     ({"sigma_bias_init": -1.0}, "sigma_bias_init"), ({"bias_discount": 0.4}, "bias_discount")],
)
def test_bias_params_are_validated(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        VestibularParams(**kwargs)
