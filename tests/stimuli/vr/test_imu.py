"""IMU synthesis: gravity at rest, rates of turn, lever arm, mounting, noise and bias."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from impep.models.errors import ConfigError
from impep.stimuli.vr.imu import (
    GRAVITY_M_S2,
    ImuNoise,
    ImuNoiseState,
    add_imu_noise,
    angular_velocity_from_rotations,
    ideal_imu,
    imu_from_poses,
    magnetometer,
)
from impep.stimuli.vr.pose import head_rotation, rotation_z


def _still(rotation, n=200):
    return (np.broadcast_to(rotation, (n, 3, 3)), np.zeros((n, 3)), np.zeros((n, 3)),
            np.zeros((n, 3)))


def test_at_rest_the_imu_reads_gravity_up_and_no_rotation():
    times = np.arange(500) / 100.0
    gyro, accel = imu_from_poses(times, np.tile([0.0, 1.45, 0.0], (500, 1)),
                                 np.broadcast_to(np.eye(3), (500, 3, 3)), rng=1)
    np.testing.assert_allclose(accel.mean(axis=0), [0.0, GRAVITY_M_S2, 0.0], atol=0.005)
    np.testing.assert_allclose(gyro.mean(axis=0), 0.0, atol=0.0015)
    assert np.linalg.norm(accel, axis=1).mean() == pytest.approx(GRAVITY_M_S2, abs=0.01)


@given(st.floats(-1.2, 1.2), st.floats(-np.pi, np.pi), st.floats(-0.5, 0.5))
def test_a_still_tilted_head_sees_gravity_in_its_own_frame(tilt, pan, roll):
    rotation = head_rotation(pan, tilt, roll)
    gyro, accel = ideal_imu(*_still(rotation, 3))
    np.testing.assert_allclose(accel[0], rotation.T @ [0.0, GRAVITY_M_S2, 0.0], atol=1e-12)
    # pitch up by tilt: gravity appears along the forward axis with +g sin(tilt)
    if roll == 0:
        assert accel[0, 2] == pytest.approx(GRAVITY_M_S2 * np.sin(tilt), abs=1e-9)
    np.testing.assert_array_equal(gyro, 0.0)


def test_a_constant_pan_rate_reads_on_the_vertical_gyro_and_a_lever_arm_adds_centripetal():
    rate = np.radians(90.0)
    times = np.arange(0, 1, 0.01)
    rotations = np.stack([head_rotation(rate * t, 0.0) for t in times])
    omega = np.tile([0.0, rate, 0.0], (len(times), 1))
    gyro, accel = ideal_imu(rotations, omega, np.zeros_like(omega), np.zeros_like(omega),
                            lever_arm_m=(0.0, 0.0, 0.1))
    np.testing.assert_allclose(gyro, omega, atol=1e-12)  # pan is about the head's own Y axis
    # the sensor 10 cm in front of the axis is pulled toward it: -omega^2 r along forward
    np.testing.assert_allclose(accel[:, 2], -rate**2 * 0.1, atol=1e-12)
    np.testing.assert_allclose(accel[:, 1], GRAVITY_M_S2, atol=1e-12)
    recovered = angular_velocity_from_rotations(times, rotations)
    np.testing.assert_allclose(recovered, omega, atol=1e-9)


def test_a_mounting_rotation_turns_the_readings_into_the_sensor_frame():
    mount = rotation_z(np.radians(90.0))  # sensor X = head Y
    gyro, accel = ideal_imu(*_still(np.eye(3), 2), mount_rotation=mount)
    np.testing.assert_allclose(accel[0], [GRAVITY_M_S2, 0.0, 0.0], atol=1e-12)
    mag = magnetometer(np.eye(3)[None], inclination_deg=60.0)
    np.testing.assert_allclose(mag[0], [0.0, -np.sin(np.radians(60)), np.cos(np.radians(60))])


def test_noise_and_bias_have_their_configured_sizes_and_are_seeded():
    noise = ImuNoise(gyro_noise_std=0.01, accel_noise_std=0.05, gyro_bias=(0.02, 0, 0),
                     accel_bias=(0, 0, -0.1))
    gyro, accel = ideal_imu(*_still(np.eye(3), 20000))
    g1, a1 = add_imu_noise(gyro, accel, noise, ImuNoiseState.start(noise, 5), 0.01)
    g2, a2 = add_imu_noise(gyro, accel, noise, ImuNoiseState.start(noise, 5), 0.01)
    np.testing.assert_array_equal(g1, g2)
    assert g1.std(axis=0) == pytest.approx([0.01] * 3, rel=0.03)
    assert a1.std(axis=0) == pytest.approx([0.05] * 3, rel=0.03)
    np.testing.assert_allclose(g1.mean(axis=0), [0.02, 0, 0], atol=3e-4)
    np.testing.assert_allclose(a1.mean(axis=0), [0, GRAVITY_M_S2, -0.1], atol=2e-3)


def test_a_bias_random_walk_grows_like_the_square_root_of_time_and_streams_in_chunks():
    noise = ImuNoise(gyro_noise_std=0.0, accel_noise_std=0.0, gyro_bias_walk=0.01)
    gyro, accel = ideal_imu(*_still(np.eye(3), 10000))
    ends = []
    for seed in range(40):
        g, _ = add_imu_noise(gyro, accel, noise, ImuNoiseState.start(noise, seed), 0.01)
        ends.append(g[-1])
    # after 100 s the walk has a standard deviation of 0.01 * sqrt(100) = 0.1 rad/s
    assert np.std(ends) == pytest.approx(0.1, rel=0.25)
    whole, _ = add_imu_noise(gyro[:300], accel[:300], noise, ImuNoiseState.start(noise, 9), 0.01)
    state = ImuNoiseState.start(noise, 9)
    parts = [add_imu_noise(gyro[a:b], accel[a:b], noise, state, 0.01)[0]
             for a, b in ((0, 120), (120, 121), (121, 300))]
    np.testing.assert_allclose(np.concatenate(parts), whole, atol=1e-15)


def test_bad_noise_settings_are_rejected():
    with pytest.raises(ConfigError, match="gyro_noise_std"):
        ImuNoise(gyro_noise_std=-1.0)
    with pytest.raises(ConfigError, match="accel_bias"):
        ImuNoise(accel_bias=(0.0, 1.0))
    with pytest.raises(ConfigError, match="increasing"):
        imu_from_poses([0.0, 0.0, 1.0], np.zeros((3, 3)), np.broadcast_to(np.eye(3), (3, 3, 3)))
