"""Inertial measurements synthesised from a head trajectory (thesis sec. 2.2.1, eqs 2.7-2.8).

An IMU rigidly mounted on the head measures, in its own sensor frame,

* the rate of turn ``Omega`` (rad/s): the head's angular velocity in body coordinates;
* the specific force ``f = R^T (a - g)`` (m/s^2), the acceleration of the sensor point minus
  gravity ``g = (0, -9.81, 0)`` (world Y up), so a sensor at rest reads ``+9.81`` along its up
  axis. The thesis's eq. 2.8 writes the gravito-inertial acceleration ``F = Theta^-1 (G - A)``,
  the same vector with the opposite sign; impep follows the convention of
  :class:`impep.hardware.interfaces.ImuSample` and of real accelerometers (+g up at rest);
* optionally the unit earth magnetic field (north along world +Z, dipping by the inclination).

Each sensor adds white Gaussian noise of standard deviation ``*_noise_std`` (the thesis's
``sigma_Phi``, ``sigma_Upsilon``) and a bias (a constant plus an optional random walk), seeded.
The sensor frame is the head frame (X left, Y up, Z forward) turned by ``mount_rotation``
(head-from-sensor) and displaced by ``lever_arm_m`` from the rotation centre (a rotating head
then also gives the sensor a centripetal and tangential acceleration) -- the quantities the
camera-inertial calibration of sec. 4.2.3 (eqs 4.7-4.8) recovers.

Examples
--------
>>> import numpy as np
>>> t = np.arange(5) / 100.0
>>> rest = np.broadcast_to(np.eye(3), (5, 3, 3))
>>> gyro, accel = ideal_imu(rest, np.zeros((5, 3)), np.zeros((5, 3)), np.zeros((5, 3)))
>>> accel[0].round(2).tolist(), gyro[0].tolist()
([0.0, 9.81, 0.0], [0.0, 0.0, 0.0])
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from impep.models.errors import ConfigError, check_range

__all__ = [
    "GRAVITY_M_S2",
    "ImuNoise",
    "ImuNoiseState",
    "ideal_imu",
    "add_imu_noise",
    "magnetometer",
    "angular_velocity_from_rotations",
    "imu_from_poses",
]

GRAVITY_M_S2 = 9.81
"""Standard gravity used by the synthesis, m/s^2."""


def _vector(field_name: str, value) -> tuple[float, float, float]:
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"{field_name} must be three numbers, got {value!r}") from None
    if len(out) != 3 or not all(np.isfinite(out)):
        raise ConfigError(f"{field_name} must be three finite numbers, got {value!r}")
    return out


@dataclass(frozen=True)
class ImuNoise:
    """Noise and bias of a simulated IMU.

    Parameters
    ----------
    gyro_noise_std : float
        White noise of each gyro axis per sample, rad/s (default 0.0087 rad/s = 0.5 deg/s,
        an Xsens MTi's 0.05 deg/s/sqrt(Hz) at 100 Hz).
    accel_noise_std : float
        White noise of each accelerometer axis per sample, m/s^2 (default 0.02 m/s^2,
        0.002 m/s^2/sqrt(Hz) at 100 Hz).
    gyro_bias, accel_bias : tuple of float
        Constant biases, rad/s and m/s^2.
    gyro_bias_walk, accel_bias_walk : float
        Bias random walk: standard deviation of the bias change per sqrt(second), rad/s/sqrt(s)
        and m/s^2/sqrt(s); 0 keeps the bias constant.
    """

    gyro_noise_std: float = 0.0087
    accel_noise_std: float = 0.02
    gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gyro_bias_walk: float = 0.0
    accel_bias_walk: float = 0.0

    def __post_init__(self) -> None:
        for name in ("gyro_noise_std", "accel_noise_std", "gyro_bias_walk", "accel_bias_walk"):
            check_range(name, getattr(self, name), low=0.0)
        object.__setattr__(self, "gyro_bias", _vector("gyro_bias", self.gyro_bias))
        object.__setattr__(self, "accel_bias", _vector("accel_bias", self.accel_bias))

    @staticmethod
    def none() -> ImuNoise:
        """A perfect IMU (no noise, no bias)."""
        return ImuNoise(gyro_noise_std=0.0, accel_noise_std=0.0)


@dataclass
class ImuNoiseState:
    """The current bias (constant plus random walk so far) of a streaming IMU, and its RNG."""

    rng: np.random.Generator
    gyro_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @staticmethod
    def start(noise: ImuNoise, rng: int | np.random.Generator) -> ImuNoiseState:
        """The state of a freshly switched-on IMU (biases at their constants)."""
        return ImuNoiseState(rng=np.random.default_rng(rng),
                             gyro_bias=np.asarray(noise.gyro_bias, dtype=float).copy(),
                             accel_bias=np.asarray(noise.accel_bias, dtype=float).copy())


def ideal_imu(rotation, angular_velocity, angular_acceleration, acceleration, *,
              lever_arm_m=(0.0, 0.0, 0.0), mount_rotation=None
              ) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free gyro and accelerometer readings (sensor frame) of a rigid-body motion.

    Parameters
    ----------
    rotation : array, (n, 3, 3)
        World-from-head rotations.
    angular_velocity, angular_acceleration : array, (n, 3)
        The head's angular velocity (rad/s) and acceleration (rad/s^2) in world coordinates.
    acceleration : array, (n, 3)
        Linear acceleration of the rotation centre in world coordinates, m/s^2.
    lever_arm_m : tuple of float
        Sensor position in the head frame relative to the rotation centre, metres.
    mount_rotation : array (3, 3) or None
        Head-from-sensor rotation; identity when None.

    Returns
    -------
    gyro, accel : ndarray, (n, 3)
        Rate of turn (rad/s) and specific force (m/s^2, +9.81 up at rest), sensor frame.
    """
    rotation = np.asarray(rotation, dtype=float)
    omega = np.asarray(angular_velocity, dtype=float)
    alpha = np.asarray(angular_acceleration, dtype=float)
    a = np.asarray(acceleration, dtype=float)
    arm = rotation @ np.asarray(_vector("lever_arm_m", lever_arm_m))
    a_sensor = a + np.cross(alpha, arm) + np.cross(omega, np.cross(omega, arm))
    gravity = np.array([0.0, -GRAVITY_M_S2, 0.0])
    # world -> head: R^T v for each sample
    gyro = np.einsum("nji,nj->ni", rotation, omega)
    accel = np.einsum("nji,nj->ni", rotation, a_sensor - gravity)
    if mount_rotation is not None:
        mount = np.asarray(mount_rotation, dtype=float)
        gyro, accel = gyro @ mount, accel @ mount
    return gyro, accel


def add_imu_noise(gyro: np.ndarray, accel: np.ndarray, noise: ImuNoise, state: ImuNoiseState,
                  dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Add bias and white noise to consecutive ideal samples ``dt`` apart (updates ``state``).

    The random numbers are drawn sample after sample from ``state.rng``, so reading a stream
    in chunks of any size gives the same samples as reading it at once.
    """
    check_range("dt", dt, low=0.0, low_inclusive=False)
    n = len(gyro)
    draws = state.rng.standard_normal((n, 12))
    walk = np.sqrt(dt)
    gyro_bias = state.gyro_bias + np.cumsum(draws[:, 6:9] * noise.gyro_bias_walk * walk, axis=0)
    accel_bias = state.accel_bias + np.cumsum(draws[:, 9:12] * noise.accel_bias_walk * walk,
                                              axis=0)
    if n:
        state.gyro_bias = gyro_bias[-1].copy()
        state.accel_bias = accel_bias[-1].copy()
    return (gyro + gyro_bias + noise.gyro_noise_std * draws[:, 0:3],
            accel + accel_bias + noise.accel_noise_std * draws[:, 3:6])


def magnetometer(rotation, *, inclination_deg: float = 52.0, mount_rotation=None) -> np.ndarray:
    """Unit earth magnetic field in the sensor frame (north along world +Z, dipping down).

    ``inclination_deg`` is the dip below the horizontal (about 52 deg in central Portugal).
    """
    check_range("inclination_deg", inclination_deg, low=-90.0, high=90.0)
    dip = np.radians(inclination_deg)
    field_world = np.array([0.0, -np.sin(dip), np.cos(dip)])
    mag = np.einsum("nji,j->ni", np.asarray(rotation, dtype=float), field_world)
    if mount_rotation is not None:
        mag = mag @ np.asarray(mount_rotation, dtype=float)
    return mag


def angular_velocity_from_rotations(times: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """World angular velocity of sampled rotations, by central differences of the log map.

    ``omega_k`` is the rotation vector of ``R_{k+1} R_{k-1}^T`` over ``t_{k+1} - t_{k-1}``
    (one-sided at the ends); exact for a constant-rate rotation.
    """
    from scipy.spatial.transform import Rotation

    times = np.asarray(times, dtype=float)
    rotations = np.asarray(rotations, dtype=float)
    if len(times) < 2:
        return np.zeros((len(times), 3))
    after = np.concatenate([np.arange(1, len(times)), [len(times) - 1]])
    before = np.concatenate([[0], np.arange(0, len(times) - 1)])
    step = np.einsum("nij,nkj->nik", rotations[after], rotations[before])
    return Rotation.from_matrix(step).as_rotvec() / (times[after] - times[before])[:, None]


def imu_from_poses(times, positions, rotations, *, noise: ImuNoise = ImuNoise(),
                   rng: int | np.random.Generator = 0, lever_arm_m=(0.0, 0.0, 0.0),
                   mount_rotation=None) -> tuple[np.ndarray, np.ndarray]:
    """IMU readings at sampled poses of any head trajectory (e.g. a subject's head tracker).

    Angular velocity and acceleration come from central differences of the rotations
    (:func:`angular_velocity_from_rotations`) and of the angular velocity; the linear
    acceleration from second differences of the positions (``numpy.gradient``).

    Parameters
    ----------
    times : array, (n,)
        Sample times, seconds, increasing (uniform spacing for the noise model).
    positions : array, (n, 3)
        Rotation-centre positions, world metres.
    rotations : array, (n, 3, 3)
        World-from-head rotations.
    noise : ImuNoise
        Noise and bias.
    rng : int or Generator
        Seed of the noise.
    lever_arm_m, mount_rotation
        As in :func:`ideal_imu`.

    Returns
    -------
    gyro, accel : ndarray, (n, 3)
        Sensor-frame readings (rad/s, m/s^2).
    """
    times = np.asarray(times, dtype=float)
    if times.ndim != 1 or len(times) < 3 or np.any(np.diff(times) <= 0):
        raise ConfigError("times must be at least 3 increasing sample times (seconds)")
    positions = np.asarray(positions, dtype=float)
    omega = angular_velocity_from_rotations(times, rotations)
    alpha = np.gradient(omega, times, axis=0)
    velocity = np.gradient(positions, times, axis=0)
    acceleration = np.gradient(velocity, times, axis=0)
    gyro, accel = ideal_imu(rotations, omega, alpha, acceleration, lever_arm_m=lever_arm_m,
                            mount_rotation=mount_rotation)
    state = ImuNoiseState.start(noise, rng)
    return add_imu_noise(gyro, accel, noise, state, float(np.mean(np.diff(times))))
