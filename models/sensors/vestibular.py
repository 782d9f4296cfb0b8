"""The Bayesian vestibular model: a particle filter over rotation, angular velocity and linear
acceleration (thesis sec. 2.2.2 "Inertial sensing system", eqs 2.7-2.8; sec. 2.3.3, Fig. 2.13).

After Laurens and Droulez (2006), the state is ``xi = (Theta, Omega, A)``: the rotation
``Theta`` from the sensor frame to a geocentric frame (Z up), the angular velocity ``Omega`` and
the geocentric linear acceleration ``A``. Frames follow the thesis: in the sensor (IMU) frame X
points forward, Y left and Z up; yaw turns about Z, pitch about Y, roll about X, and a combined
rotation applies yaw, then pitch, then roll, so ``Theta = Rz(yaw) Ry(pitch) Rx(roll)``.

Model (Fig. 2.13):

* dynamics, eq. 2.7: ``Theta^t = Theta^(t - dt) R(dy, dp, dr)`` with the matrix printed in the
  thesis and ``(dy, dp, dr) = Omega dt``;
* gravito-inertial acceleration, eq. 2.8: ``F = Theta^-1 (G - A)`` with ``G = (0, 0, -9.81)``;
* sensors: gyros ``Phi = Omega + eta_Phi`` and accelerometers ``Upsilon = F + eta_Upsilon``,
  independent Gaussian noise ``sigma_gyro``, ``sigma_accel`` per axis;
* priors: ``P(Omega) ~ N(|Omega|; 0, sigma_omega)`` and ``P(A) ~ N(|A|; 0, sigma_a)``, with the
  thesis defaults ``sigma_a = 0.3 m/s^2`` and ``sigma_omega = 1 rad/s`` (Fig. 2.18).

Inputs are what an IMU gives (:class:`impep.hardware.interfaces.ImuSample`): ``gyro`` as body rates
``(omega_x, omega_y, omega_z)`` in rad/s (so ``Omega = (omega_z, omega_y, omega_x)`` in the
thesis's yaw-pitch-roll order) and ``accel`` as the specific force in m/s^2, +9.81 upward at rest.
The accelerometer of eq. 2.8 measures ``G - A`` (downward at rest), so ``Upsilon = -accel``.

Particle filter
---------------
``n_particles`` particles, each with a log-weight. Per sample, ``Omega`` and ``A`` of every
particle are drawn and eqs 2.7-2.8 applied, as in the thesis. With ``proposal="conditional"``
(the default) they are drawn from their exact conditional posteriors given the current readings
-- the product of the isotropic Gaussian prior and the Gaussian sensor model is Gaussian:
``Omega ~ N(k_O Phi, k_O sigma_gyro^2)`` with ``k_O = sigma_omega^2 / (sigma_omega^2 +
sigma_gyro^2)`` and ``A ~ N(k_A (G - Theta Upsilon), k_A sigma_accel^2)`` likewise -- and each
weight is multiplied by the predictive likelihood ``N(G - Theta Upsilon; 0, sigma_a^2 +
sigma_accel^2)``, which is what ties pitch and roll to gravity. This "locally optimal" proposal
(Doucet, Godsill and Andrieu 2000) targets the same posterior as drawing from the priors
(``proposal="prior"``, the literal reading of the thesis, kept for comparison), but with far fewer
wasted particles: from a 1 rad/s prior almost no particle lands within a gyro standard deviation
of the reading. Systematic resampling is applied whenever the effective sample size
``1 / sum w^2`` falls below ``resample_threshold * n_particles`` (default one half); the thesis
resamples at every step, which ``resample_threshold=1`` reproduces.

Gyro bias (opt-in, beyond the thesis)
-------------------------------------
The thesis state has no gyro bias, so a bias is integrated into the orientation: yaw drifts
without bound and pitch and roll are pulled off by about ``bias * tau``, where ``tau`` (a few
seconds with ``sigma_a = 0.3``) is how fast gravity corrects them. With
``estimate_gyro_bias=True`` every particle also carries a bias ``B`` (body axes, rad/s):

* sensor: ``Phi = Omega + B + eta_Phi``, so the conditional proposal draws
  ``Omega ~ N(k_O (Phi - B), k_O sigma_gyro^2)`` for each particle's own ``B``;
* dynamics: a random walk ``B^t = B^(t - dt) + N(0, sigma_bias^2 dt)`` per axis;
* prior at the first sample: ``B ~ N(0, sigma_bias_init^2)`` per axis.

The bias is identified through gravity alone: particles whose bias turns them away from the
accelerometer's vertical lose weight. The predictive density of the gyro reading,
``N(Phi; B, sigma_omega^2 + sigma_gyro^2)``, is left out of the weights: with the white prior on
``Omega`` it would read every sustained turn as a bias. The vertical component is observable
only while the sensor is tilted; yaw still drifts by what remains of it.

Defaults. In-run bias instability of MEMS gyros is of order 1-100 deg/h (5e-6 to 5e-4 rad/s),
and the bias moves more while the sensor warms up; ``sigma_bias = 1e-4`` rad/s/sqrt(s) lets it
move by 1e-3 rad/s (0.06 deg/s, 200 deg/h) in 100 s, the fast end of that range, so that warm-up
drift is followed. ``sigma_bias_init = 0.01`` rad/s (0.57 deg/s) is the order of the zero-rate
offset left in a factory-calibrated MEMS gyro; raise it for an uncalibrated one.

A nearly static parameter starves a particle filter: after a few resamplings the 200 copies
share a handful of bias values and the cloud's spread collapses below the posterior's (with
2,000 particles the collapse does not happen). At each resampling the biases are therefore
spread by Liu and West's (2001) kernel ``a B_i + (1 - a) mean + h L eps``, with
``a = (3 delta - 1) / (2 delta)``, ``h^2 = 1 - a^2`` and ``L L^T`` the weighted covariance of the
biases, which keeps the cloud's mean and covariance; ``bias_discount = delta = 0.7`` (it acts
only at resamplings, about one step in ten, not at every step as in Liu and West). On pure
rotations with a bias of (3, -2, 4) mrad/s the filter's tilt error is then below that of ahrs's
Madgwick, Mahony and EKF at their defaults: 0.8-1.0 times Madgwick's (the best of the three)
with the thesis's ``sigma_a = 0.3``, 0.6 times with ``sigma_a = 0.1`` (the recordings have no
linear acceleration; a head whose IMU sits near its rotation axes has little); without the bias
state it is 6-14 times worse (``impep bench sensors``). The price is yaw: the vertical component
of the bias is weakly observed, and on an unbiased recording its wandering estimate makes yaw
drift faster than the thesis filter's. On a short real recording with strong linear
accelerations (19 s of a hand-held Xsens, 50 Hz) the bias state did not help: tilt 3.7 deg
against 2.2 deg for the thesis filter, measured against the Xsens's own orientation output.

Egomotion of the BVM
--------------------
:func:`egomotion_shift` turns two orientation estimates into the BVM index shift
``(d_i, d_j)`` that :func:`impep.models.bvm.step` takes: a world-fixed point seen straight ahead
before
the rotation is seen at azimuth ``d_theta`` and elevation ``d_phi`` after it (egocentric frame of
DESIGN sec. 3: X left, Y up, Z forward; the sensor's X forward, Y left, Z up map to the
egocentric Z, X, Y), and the map content moves by ``d_i = d_theta / cfg.d_theta`` azimuth cells
and ``d_j = d_phi / cfg.d_phi`` elevation cells (cell ``i`` before is cell ``i + d_i`` after:
``numpy.roll(grid, d_i, axis=1)``). A yaw to the left (positive yaw) gives ``d_i < 0``; a pitch
down (positive pitch about the left axis) gives ``d_j > 0``. Roll cannot be expressed as an
index shift and is ignored; the elevation shift is exact near the horizon only. The fractional
remainder is returned so that slow rotations accumulate instead of being rounded away.

Examples
--------
>>> import numpy as np
>>> f = VestibularFilter(n_particles=200, seed=0)
>>> gyro = np.tile([0.0, 0.0, 0.5], (101, 1))           # 0.5 rad/s yaw to the left
>>> accel = np.tile([0.0, 0.0, 9.81], (101, 1))          # level, at rest
>>> track = f.run(gyro, accel, rate_hz=100.0)
>>> yaw_deg = float(np.degrees(track.ypr[-1, 0]))           # 0.5 rad = 28.65 deg, +- 0.01
>>> bool(abs(yaw_deg - 28.65) < 0.1), bool(abs(track.ypr[-1, 1]) < 0.01)
(True, True)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError, check_range

__all__ = [
    "GRAVITY",
    "SENSOR_TO_EGOCENTRIC",
    "VestibularParams",
    "VestibularState",
    "VestibularEstimate",
    "VestibularTrack",
    "VestibularFilter",
    "FilterCarry",
    "filter_init",
    "filter_step",
    "filter_run",
    "vestibular_init",
    "vestibular_step",
    "vestibular_run",
    "RUN_CHUNK",
    "rotation_ypr",
    "ypr_from_rotation",
    "egomotion_shift",
    "synthetic_rotation_imu",
]

#: Standard gravity in m/s^2; the thesis's ``G = (0, 0, -9.81)``.
GRAVITY = 9.81

#: Axes of the sensor frame (X forward, Y left, Z up) in the egocentric frame (X left, Y up,
#: Z forward): ``v_ego = SENSOR_TO_EGOCENTRIC @ v_sensor``.
SENSOR_TO_EGOCENTRIC = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
SENSOR_TO_EGOCENTRIC.setflags(write=False)


# ----------------------------------------------------------------------------- rotations
def rotation_ypr(yaw, pitch, roll):
    """The matrix ``R(y, p, r) = Rz(y) Ry(p) Rx(r)`` of eq. 2.7 (NumPy or JAX, broadcasting).

    Parameters
    ----------
    yaw, pitch, roll : array_like
        Angles in radians about Z, Y and X, applied in this order.

    Returns
    -------
    array, shape broadcast + (3, 3)

    Examples
    --------
    >>> np.round(rotation_ypr(np.pi / 2, 0.0, 0.0), 6) + 0.0
    array([[ 0., -1.,  0.],
           [ 1.,  0.,  0.],
           [ 0.,  0.,  1.]])
    """
    xp = jnp if any(isinstance(a, jax.Array) for a in (yaw, pitch, roll)) else np
    y, p, r = xp.broadcast_arrays(*(xp.asarray(a) for a in (yaw, pitch, roll)))
    cy, sy, cp, sp, cr, sr = xp.cos(y), xp.sin(y), xp.cos(p), xp.sin(p), xp.cos(r), xp.sin(r)
    return xp.stack([
        xp.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        xp.stack([sy * cp, cy * cr + sy * sp * sr, -cy * sr + sy * sp * cr], -1),
        xp.stack([-sp, cp * sr, cp * cr], -1),
    ], -2)


def ypr_from_rotation(rotation):
    """Yaw, pitch and roll (radians) of ``Rz(y) Ry(p) Rx(r)`` matrices, the inverse of
    :func:`rotation_ypr` (pitch in ``[-pi/2, pi/2]``). Works on NumPy or JAX arrays.

    Returns
    -------
    array, shape rotation.shape[:-2] + (3,)
    """
    xp = jnp if isinstance(rotation, jax.Array) else np
    r = xp.asarray(rotation)
    yaw = xp.arctan2(r[..., 1, 0], r[..., 0, 0])
    pitch = xp.arctan2(-r[..., 2, 0], xp.sqrt(r[..., 2, 1] ** 2 + r[..., 2, 2] ** 2))
    roll = xp.arctan2(r[..., 2, 1], r[..., 2, 2])
    return xp.stack([yaw, pitch, roll], -1)


def _matmul3(a, b):
    # Products of (batches of) 3 x 3 matrices as one fusible elementwise product and sum: XLA's
    # CPU dot for a batch of 200 tiny matrices costs more than the rest of a filter step.
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def _orthonormalise(m, iterations: int):
    # Bjorck's iteration towards the nearest rotation (polar factor): X <- X (3 I - X^T X) / 2.
    # Converges for singular values in ]0, sqrt(3)[, which holds for a weighted mean of
    # rotations and for a product of rotations with float32 rounding; no LAPACK call per step.
    eye = jnp.eye(3, dtype=m.dtype)
    for _ in range(iterations):
        m = 0.5 * _matmul3(m, 3.0 * eye - _matmul3(jnp.swapaxes(m, -1, -2), m))
    return m


# ------------------------------------------------------------------------ configuration
@dataclass(frozen=True)
class VestibularParams:
    """Parameters of the vestibular particle filter (a JAX pytree).

    ``n_particles``, ``proposal`` and ``estimate_gyro_bias`` fix the shapes and the code
    (static); the noise levels and the resampling threshold are data, so changing them does not
    recompile.

    Parameters
    ----------
    n_particles : int
        Number of particles, >= 1 (200 in Fig. 2.18).
    sigma_a : float
        Prior standard deviation ``sigma_A`` of the linear acceleration, m/s^2, > 0.
    sigma_omega : float
        Prior standard deviation ``sigma_Omega`` of the angular velocity, rad/s, > 0.
    sigma_gyro : float
        Gyro noise ``sigma_Phi`` per axis and sample, rad/s, > 0. The thesis gives no value; the
        default 0.01 rad/s is the per-sample noise of an Xsens MTi-class gyro at 100 Hz.
    sigma_accel : float
        Accelerometer noise ``sigma_Upsilon`` per axis and sample, m/s^2, > 0 (default 0.02).
    resample_threshold : float
        Resample when the effective sample size falls below this fraction of ``n_particles``,
        in [0, 1] (1: every step, as the thesis; 0: never).
    proposal : {"conditional", "prior"}
        How ``Omega`` and ``A`` are drawn (see the module docstring).
    sigma_init : float
        Standard deviation (rad) of the initial pitch and roll of the particles around the
        values given by the first accelerometer reading, > 0.
    gravity : float
        ``|G|`` in m/s^2.
    estimate_gyro_bias : bool
        Add a gyro bias ``B`` to every particle (beyond the thesis; see "Gyro bias" in the
        module docstring). False (the default) is the thesis filter, unchanged bit for bit.
    sigma_bias : float
        Random walk of the bias, rad/s/sqrt(s), > 0: over ``dt`` seconds each axis of ``B``
        moves by ``N(0, sigma_bias^2 dt)``. Default 1e-4 (see "Gyro bias" in the module
        docstring). Used only with ``estimate_gyro_bias``, like the next two.
    sigma_bias_init : float
        Prior standard deviation of each axis of the bias at the first sample, rad/s, > 0.
        Default 0.01 rad/s (0.57 deg/s).
    bias_discount : float
        Liu and West's discount ``delta`` of the kernel that spreads the resampled biases,
        in ]0.5, 1] (1: no kernel). Default 0.7.
    """

    n_particles: int = 200
    sigma_a: float = 0.3
    sigma_omega: float = 1.0
    sigma_gyro: float = 0.01
    sigma_accel: float = 0.02
    resample_threshold: float = 0.5
    proposal: str = "conditional"
    sigma_init: float = 0.02
    gravity: float = GRAVITY
    estimate_gyro_bias: bool = False
    sigma_bias: float = 1e-4
    sigma_bias_init: float = 0.01
    bias_discount: float = 0.7

    def __post_init__(self) -> None:
        if (isinstance(self.n_particles, bool) or int(self.n_particles) != self.n_particles
                or self.n_particles < 1):
            raise ConfigError(f"n_particles must be an integer >= 1, got {self.n_particles!r}")
        object.__setattr__(self, "n_particles", int(self.n_particles))
        if self.proposal not in ("conditional", "prior"):
            raise ConfigError(f"proposal must be 'conditional' or 'prior', got "
                              f"{self.proposal!r}")
        if not isinstance(self.estimate_gyro_bias, bool | np.bool_):
            raise ConfigError(f"estimate_gyro_bias must be True or False, got "
                              f"{self.estimate_gyro_bias!r}")
        object.__setattr__(self, "estimate_gyro_bias", bool(self.estimate_gyro_bias))
        # JAX rebuilds the pytree with traced values inside jit: check concrete numbers only.
        checks = {"resample_threshold": {"low": 0.0, "high": 1.0},
                  "bias_discount": {"low": 0.5, "high": 1.0, "low_inclusive": False}}
        for name in _PARAM_DATA:
            value = getattr(self, name)
            if isinstance(value, jax.Array):
                continue
            check_range(name, value, **checks.get(name, {"low": 0.0, "low_inclusive": False}))
            object.__setattr__(self, name, float(value))


_PARAM_DATA = ("sigma_a", "sigma_omega", "sigma_gyro", "sigma_accel", "resample_threshold",
               "sigma_init", "gravity", "sigma_bias", "sigma_bias_init", "bias_discount")
jax.tree_util.register_dataclass(VestibularParams, data_fields=list(_PARAM_DATA),
                                 meta_fields=["n_particles", "proposal", "estimate_gyro_bias"])


def _pytree(cls):
    return jax.tree_util.register_dataclass(
        cls, data_fields=[f for f in cls.__dataclass_fields__], meta_fields=[])


@_pytree
@dataclass(frozen=True)
class VestibularState:
    """Particles of the filter (a JAX pytree; replace, never mutate).

    Attributes
    ----------
    rotation : Array, shape (P, 3, 3)
        ``Theta`` of each particle, sensor to geocentric frame.
    omega : Array, shape (P, 3)
        Angular velocity of each particle as body rates ``(omega_x, omega_y, omega_z)``, rad/s.
    accel : Array, shape (P, 3)
        Geocentric linear acceleration ``A`` of each particle, m/s^2.
    log_weights : Array, shape (P,)
        Normalised log-weights (``logsumexp == 0``).
    gyro_bias : Array, shape (P, 3), or None
        Gyro bias ``B`` of each particle, body axes ``(x, y, z)``, rad/s; None unless
        ``estimate_gyro_bias``.
    """

    rotation: Any
    omega: Any
    accel: Any
    log_weights: Any
    gyro_bias: Any = None

    def replace(self, **changes) -> VestibularState:
        """A copy with some fields replaced."""
        return replace(self, **changes)


@_pytree
@dataclass(frozen=True)
class VestibularEstimate:
    """Summary of the particle cloud after one sample (a JAX pytree).

    Attributes
    ----------
    rotation : Array, shape (3, 3)
        Weighted mean rotation (projection of the weighted sum onto SO(3)), sensor to
        geocentric.
    ypr : Array, shape (3,)
        Its yaw, pitch and roll, rad.
    omega : Array, shape (3,)
        Weighted mean body rates ``(omega_x, omega_y, omega_z)``, rad/s.
    ypr_std : Array, shape (3,)
        Weighted standard deviation of the particles' yaw, pitch and roll around ``ypr``, rad.
    omega_std : Array, shape (3,)
        Weighted standard deviation of the body rates, rad/s.
    angle_spread : Array, scalar
        Weighted RMS rotation angle between the particles and ``rotation``, rad.
    ess : Array, scalar
        Effective sample size ``1 / sum w^2`` before resampling.
    resampled : Array, bool scalar
        Whether this sample triggered resampling.
    gyro_bias, gyro_bias_std : Array, shape (3,), or None
        Weighted mean and standard deviation of the particles' gyro bias (body axes, rad/s);
        None unless ``estimate_gyro_bias``.
    """

    rotation: Any
    ypr: Any
    omega: Any
    ypr_std: Any
    omega_std: Any
    angle_spread: Any
    ess: Any
    resampled: Any
    gyro_bias: Any = None
    gyro_bias_std: Any = None


# ----------------------------------------------------------------------- filter functions
def _summary(log_weights, rotation, omega, ess, resampled, bias=None) -> VestibularEstimate:
    w = jnp.exp(log_weights)
    mean = _orthonormalise(jnp.sum(w[:, None, None] * rotation, axis=0), 8)
    ypr = ypr_from_rotation(mean)
    delta = jnp.mod(ypr_from_rotation(rotation) - ypr + jnp.pi, 2 * jnp.pi) - jnp.pi
    ypr_std = jnp.sqrt(jnp.sum(w[:, None] * delta * delta, axis=0))
    omega_mean = jnp.sum(w[:, None] * omega, axis=0)
    omega_std = jnp.sqrt(jnp.sum(w[:, None] * (omega - omega_mean) ** 2, axis=0))
    relative = _matmul3(mean.T, rotation)  # mean^T R_p
    cos_angle = jnp.clip((jnp.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    sin_angle = 0.5 * jnp.linalg.norm(jnp.stack([
        relative[:, 2, 1] - relative[:, 1, 2], relative[:, 0, 2] - relative[:, 2, 0],
        relative[:, 1, 0] - relative[:, 0, 1]], -1), axis=-1)
    angle = jnp.arctan2(sin_angle, cos_angle)
    spread = jnp.sqrt(jnp.sum(w * angle * angle))
    bias_mean = bias_std = None
    if bias is not None:
        bias_mean = jnp.sum(w[:, None] * bias, axis=0)
        bias_std = jnp.sqrt(jnp.sum(w[:, None] * (bias - bias_mean) ** 2, axis=0))
    return VestibularEstimate(rotation=mean, ypr=ypr, omega=omega_mean, ypr_std=ypr_std,
                              omega_std=omega_std, angle_spread=spread, ess=ess,
                              resampled=resampled, gyro_bias=bias_mean,
                              gyro_bias_std=bias_std)


def _level_from_accel(accel):
    """Pitch and roll of a sensor at rest whose specific force is ``accel``."""
    up = accel / jnp.linalg.norm(accel)  # Theta^T e_z: third row of Theta
    pitch = jnp.arctan2(-up[0], jnp.sqrt(up[1] ** 2 + up[2] ** 2))
    roll = jnp.arctan2(up[1], up[2])
    return pitch, roll


def vestibular_init(params: VestibularParams, accel, key, yaw: float = 0.0):
    """Initial particles: pitch and roll from one accelerometer reading, the given yaw.

    The yaw of the geocentric frame is a convention (no magnetometer): ``yaw`` (rad) fixes it,
    0 by default. Pitch and roll of the particles spread by ``params.sigma_init`` around the
    values that put gravity along ``accel``; ``Omega = A = 0``; equal weights. With
    ``params.estimate_gyro_bias`` each particle's bias is drawn from ``N(0, sigma_bias_init^2)``
    per axis.

    Parameters
    ----------
    params : VestibularParams
    accel : array_like, shape (3,)
        Specific force at rest (m/s^2), non-zero.
    key : jax.Array
        PRNG key.
    yaw : float
        Initial yaw in radians.

    Returns
    -------
    state : VestibularState
    estimate : VestibularEstimate
    """
    _, result = _keyed_init(params, key, jnp.asarray(accel, jnp.float32), jnp.float32(yaw))
    return result


def _init(params: VestibularParams, accel, yaw, key):
    n = params.n_particles
    pitch, roll = _level_from_accel(accel)
    bias = None
    if params.estimate_gyro_bias:
        draws = jax.random.normal(key, (5, n), jnp.float32)
        noise = params.sigma_init * draws[:2]
        bias = params.sigma_bias_init * draws[2:].T
    else:  # the thesis filter: exactly its draws
        noise = params.sigma_init * jax.random.normal(key, (2, n), jnp.float32)
    rotation = rotation_ypr(jnp.full((n,), yaw), pitch + noise[0], roll + noise[1])
    state = VestibularState(
        rotation=rotation.astype(jnp.float32), omega=jnp.zeros((n, 3), jnp.float32),
        accel=jnp.zeros((n, 3), jnp.float32),
        log_weights=jnp.full((n,), -math.log(n), jnp.float32), gyro_bias=bias,
    )
    estimate = _summary(state.log_weights, state.rotation, state.omega, jnp.float32(n),
                        jnp.bool_(False), bias)
    return state, estimate


def _log_normal3(residual, variance):
    return (-0.5 * jnp.sum(residual * residual, axis=-1) / variance
            - 1.5 * jnp.log(2 * jnp.pi * variance))


def _systematic_indices(offset, log_weights):
    n = log_weights.shape[0]
    cumulative = jnp.cumsum(jnp.exp(log_weights))
    positions = (offset + jnp.arange(n)) / n
    # compare_all is one fused pass for the thesis's 200 particles; sorting scales to many more
    method = "compare_all" if n <= 512 else "sort"
    index = jnp.searchsorted(cumulative / cumulative[-1], positions, method=method)
    return jnp.clip(index, 0, n - 1)


def _noise(params: VestibularParams, key, leading=()):
    # All the randomness of a step in one draw (6 N normals for Omega and A, one more whose
    # normal CDF is the uniform offset of systematic resampling, and 3 N for the bias walk when
    # it is estimated): one threefry call per step, or per chunk of steps, instead of three,
    # which dominates compile time on CPU.
    size = (12 if params.estimate_gyro_bias else 6) * params.n_particles + 1
    return jax.random.normal(key, tuple(leading) + (size,), jnp.float32)


def _step(params: VestibularParams, state: VestibularState, gyro, accel, dt, noise):
    n = params.n_particles
    g = jnp.stack([0.0, 0.0, -params.gravity]).astype(jnp.float32)
    upsilon = -accel  # eq. 2.8 measures G - A: downward at rest
    eps_omega = noise[: 3 * n].reshape(n, 3)
    eps_accel = noise[3 * n: 6 * n].reshape(n, 3)
    offset = jnp.clip(jax.scipy.special.ndtr(noise[6 * n]), 0.0, 1.0 - 1e-7)
    var_o, var_g = params.sigma_omega ** 2, params.sigma_gyro ** 2
    var_a, var_u = params.sigma_a ** 2, params.sigma_accel ** 2
    bias, rate = state.gyro_bias, gyro
    if params.estimate_gyro_bias:  # gyro = Omega + B + noise, B a random walk
        eps_bias = noise[6 * n + 1: 9 * n + 1].reshape(n, 3)
        bias = bias + params.sigma_bias * jnp.sqrt(dt) * eps_bias
        rate = gyro - bias  # (n, 3): the reading less each particle's bias
    if params.proposal == "conditional":
        gain = var_o / (var_o + var_g)
        omega = gain * rate + jnp.sqrt(gain * var_g) * eps_omega
    else:
        omega = params.sigma_omega * eps_omega
    # eq. 2.7: (dy, dp, dr) = (omega_z, omega_y, omega_x) dt
    increment = rotation_ypr(omega[:, 2] * dt, omega[:, 1] * dt, omega[:, 0] * dt)
    rotation = _orthonormalise(_matmul3(state.rotation, increment), 1)
    seen = jnp.sum(rotation * upsilon, axis=-1)  # Theta Upsilon = G - A + noise
    if params.proposal == "conditional":
        gain = var_a / (var_a + var_u)
        linear = gain * (g - seen) + jnp.sqrt(gain * var_u) * eps_accel
        log_increment = _log_normal3(g - seen, var_a + var_u)
    else:
        linear = params.sigma_a * eps_accel
        gravito_inertial = jnp.sum(rotation * (g - linear)[:, :, None], axis=1)  # eq. 2.8
        log_increment = (_log_normal3(rate - omega, var_g)
                         + _log_normal3(upsilon - gravito_inertial, var_u))
    log_weights = state.log_weights + log_increment
    log_weights = log_weights - jax.scipy.special.logsumexp(log_weights)
    ess = 1.0 / jnp.sum(jnp.exp(2.0 * log_weights))
    resample = ess < params.resample_threshold * n
    estimate = _summary(log_weights, rotation, omega, ess, resample, bias)
    new_state = VestibularState(rotation=rotation, omega=omega, accel=linear,
                                log_weights=log_weights, gyro_bias=bias)

    def resampled(state):
        index = _systematic_indices(offset, state.log_weights)
        return VestibularState(rotation=state.rotation[index], omega=state.omega[index],
                               accel=state.accel[index],
                               log_weights=jnp.full((n,), -math.log(n), jnp.float32),
                               gyro_bias=None if bias is None else _bias_kernel(
                                   params, state.log_weights, state.gyro_bias, index,
                                   noise[9 * n + 1: 12 * n + 1].reshape(n, 3)))

    return jax.lax.cond(resample, resampled, lambda state: state, new_state), estimate


def _cholesky3(c):
    # Lower Cholesky factor of a symmetric positive definite 3 x 3 matrix, written out (no
    # LAPACK call in the step); the floors keep a degenerate cloud finite.
    l00 = jnp.sqrt(jnp.maximum(c[0, 0], 1e-30))
    l10 = c[1, 0] / l00
    l20 = c[2, 0] / l00
    l11 = jnp.sqrt(jnp.maximum(c[1, 1] - l10 * l10, 1e-30))
    l21 = (c[2, 1] - l20 * l10) / l11
    l22 = jnp.sqrt(jnp.maximum(c[2, 2] - l20 * l20 - l21 * l21, 0.0))
    zero = jnp.zeros_like(l00)
    return jnp.stack([jnp.stack([l00, zero, zero]), jnp.stack([l10, l11, zero]),
                      jnp.stack([l20, l21, l22])])


def _bias_kernel(params, log_weights, bias, index, eps):
    # Liu and West (2001) kernel shrinkage of the resampled biases: a b_i + (1 - a) mean +
    # h L eps with a = (3 delta - 1) / (2 delta), h^2 = 1 - a^2 and L L^T the weighted
    # covariance: keeps the cloud's mean and covariance while spreading the copies.
    w = jnp.exp(log_weights)
    mean = jnp.sum(w[:, None] * bias, axis=0)
    centred = bias - mean
    cov = jnp.sum(w[:, None, None] * centred[:, :, None] * centred[:, None, :], axis=0)
    cov = cov + 1e-12 * jnp.eye(3, dtype=cov.dtype)
    delta = params.bias_discount
    a = (3.0 * delta - 1.0) / (2.0 * delta)
    h = jnp.sqrt(jnp.maximum(1.0 - a * a, 0.0))
    return a * bias[index] + (1.0 - a) * mean + h * (eps @ _cholesky3(cov).T)


def _keyed(function):
    # Jitted with the key advanced inside: an eager jax.random.split costs about a millisecond,
    # more than the filter step itself.
    def wrapped(params, key, *args):
        key, sub = jax.random.split(key)
        return key, function(params, *args, sub)

    return jax.jit(wrapped)


def _keyed_single_step(params, state, gyro, accel, dt, key):
    return _step(params, state, gyro, accel, dt, _noise(params, key))


def _scan_chunk(params, state, gyro, accel, valid, dt, key):
    noise = _noise(params, key, (gyro.shape[0],))

    def body(carry, inputs):
        g, a, ok, eps = inputs
        new, estimate = _step(params, carry, g, a, dt, eps)
        new = jax.tree_util.tree_map(lambda x, y: jnp.where(ok, x, y), new, carry)
        return new, estimate

    return jax.lax.scan(body, state, (gyro, accel, valid, noise))


_keyed_init = _keyed(_init)
_keyed_step = _keyed(_keyed_single_step)
_keyed_chunk = _keyed(_scan_chunk)

#: Samples per compiled scan of :func:`vestibular_run`: recordings of any length reuse one
#: compilation (the last chunk is padded with samples that leave the state unchanged).
RUN_CHUNK = 256


def vestibular_step(params: VestibularParams, state: VestibularState, gyro, accel, dt, key):
    """One sample of the filter of Fig. 2.13: propose, weight, estimate, maybe resample.

    Pure and jitted: the perception pipeline carries ``state`` (and splits its key).

    Parameters
    ----------
    params : VestibularParams
    state : VestibularState
    gyro : array_like, shape (3,)
        Body rates ``(omega_x, omega_y, omega_z)``, rad/s.
    accel : array_like, shape (3,)
        Specific force, m/s^2 (+9.81 upward at rest).
    dt : float
        Time since the previous sample, seconds, > 0.
    key : jax.Array
        PRNG key (split it between calls).

    Returns
    -------
    state : VestibularState
        The new particles.
    estimate : VestibularEstimate
        Orientation, angular velocity and spreads after this sample (before resampling).
    """
    _, result = _keyed_step(params, key, state, jnp.asarray(gyro, jnp.float32),
                            jnp.asarray(accel, jnp.float32), jnp.float32(dt))
    return result


def _run_chunks(params, state, key, gyro, accel, dt):
    gyro = np.asarray(gyro, np.float32)
    accel = np.asarray(accel, np.float32)
    total = len(gyro)
    pieces = []
    for start in range(0, total, RUN_CHUNK):
        count = min(RUN_CHUNK, total - start)
        pad = RUN_CHUNK - count
        g = np.pad(gyro[start:start + count], ((0, pad), (0, 0)))
        a = np.pad(accel[start:start + count], ((0, pad), (0, 0)), constant_values=1.0)
        valid = np.arange(RUN_CHUNK) < count
        key, (state, estimates) = _keyed_chunk(params, key, state, g, a, valid,
                                               np.float32(dt))
        pieces.append(jax.tree_util.tree_map(lambda x, n=count: x[:n], estimates))
    estimates = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *pieces)
    return state, key, estimates


def vestibular_run(params: VestibularParams, state: VestibularState, gyro, accel, dt, key):
    """:func:`vestibular_step` over a whole recording (``jax.lax.scan`` in fixed-size chunks).

    Parameters
    ----------
    gyro, accel : array_like, shape (T, 3)
        Samples in rad/s and m/s^2 (sensor frame), at a constant interval ``dt`` seconds.

    Returns
    -------
    state : VestibularState
        The particles after the last sample.
    estimates : VestibularEstimate
        Per-sample estimates, every field with a leading axis of length T.
    """
    state, _, estimates = _run_chunks(params, state, key, gyro, accel, dt)
    return state, estimates


# ------------------------------------------------------------------------- streaming API
@dataclass(frozen=True)
class VestibularTrack:
    """Per-sample output of :meth:`VestibularFilter.run` (NumPy arrays, leading axis T).

    Attributes
    ----------
    rotation : ndarray, shape (T, 3, 3)
        Sensor to geocentric frame (Z up).
    ypr : ndarray, shape (T, 3)
        Yaw, pitch, roll in radians.
    omega : ndarray, shape (T, 3)
        Body rates ``(omega_x, omega_y, omega_z)`` in rad/s.
    ypr_std, omega_std : ndarray, shape (T, 3)
        Spreads of the particles (rad, rad/s).
    angle_spread : ndarray, shape (T,)
        RMS rotation angle of the particles around the estimate, rad.
    ess : ndarray, shape (T,)
        Effective sample size before resampling.
    resampled : ndarray of bool, shape (T,)
    rate_hz : float
    seed : int
        The filter's seed.
    gyro_bias, gyro_bias_std : ndarray, shape (T, 3), or None
        Estimated gyro bias and its spread (body axes, rad/s); None unless the filter was made
        with ``estimate_gyro_bias=True``.
    """

    rotation: np.ndarray
    ypr: np.ndarray
    omega: np.ndarray
    ypr_std: np.ndarray
    omega_std: np.ndarray
    angle_spread: np.ndarray
    ess: np.ndarray
    resampled: np.ndarray
    rate_hz: float
    seed: int
    gyro_bias: np.ndarray | None = None
    gyro_bias_std: np.ndarray | None = None


def _check_vector(field: str, value) -> np.ndarray:
    v = np.asarray(value, dtype=np.float32)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ConfigError(f"{field} must be a finite 3-vector, got {value!r}")
    return v


@dataclass(frozen=True)
class FilterCarry:
    """What the streaming filter carries between samples: the particles and the PRNG key.

    A JAX pytree (numpyro's way: the key lives in the state, each step returns the next one).

    Attributes
    ----------
    particles : VestibularState or None
        None until the first sample has initialised them.
    key : jax.Array
        The PRNG key of the next step.
    seed : int
        The seed the key was made from (static; recorded in every :class:`VestibularTrack`).
    """

    particles: VestibularState | None
    key: Any
    seed: int

    def replace(self, **changes) -> FilterCarry:
        """A copy with some fields replaced."""
        return replace(self, **changes)


jax.tree_util.register_dataclass(FilterCarry, data_fields=["particles", "key"],
                                 meta_fields=["seed"])


def filter_init(seed: int = 0) -> FilterCarry:
    """The carry of a filter that has seen no sample yet (the next sample initialises it).

    Raises
    ------
    ConfigError
        When ``seed`` is not an integer.
    """
    if isinstance(seed, bool) or int(seed) != seed:
        raise ConfigError(f"seed must be an integer, got {seed!r}")
    return FilterCarry(particles=None, key=jax.random.key(int(seed)), seed=int(seed))


def filter_step(params: VestibularParams, carry: FilterCarry, gyro, accel, dt: float
                ) -> tuple[FilterCarry, VestibularEstimate]:
    """One IMU sample through the filter: a pure function of the carry (eqs 2.7-2.8).

    The first sample (``carry.particles is None``) initialises the particles from its
    accelerometer reading (:func:`vestibular_init`) and its estimate is that initial state;
    every later sample integrates its gyro over the ``dt`` that ends at it.

    Parameters
    ----------
    params : VestibularParams
    carry : FilterCarry
    gyro : array_like, shape (3,)
        Body rates in rad/s.
    accel : array_like, shape (3,)
        Specific force in m/s^2.
    dt : float
        Seconds since the previous sample, > 0 (unused by the first sample).

    Returns
    -------
    (FilterCarry, VestibularEstimate)
        The next carry and the estimate as NumPy values.

    Raises
    ------
    ConfigError
        For a non-finite or wrongly shaped vector, a zero first accelerometer reading or
        ``dt <= 0``.
    """
    gyro = _check_vector("gyro", gyro)
    accel = _check_vector("accel", accel)
    if carry.particles is None:
        carry, estimate = _initialise(params, carry, accel)
    else:
        check_range("dt", dt, low=0.0, low_inclusive=False)
        key, (particles, estimate) = _keyed_step(params, carry.key, carry.particles, gyro,
                                                  accel, np.float32(dt))
        carry = carry.replace(particles=particles, key=key)
    return carry, jax.tree_util.tree_map(np.asarray, estimate)


def filter_run(params: VestibularParams, carry: FilterCarry, gyro, accel, rate_hz: float
               ) -> tuple[FilterCarry, VestibularTrack]:
    """A whole recording at a constant rate through the filter, from ``carry`` (pure).

    Parameters
    ----------
    params : VestibularParams
    carry : FilterCarry
    gyro, accel : array_like, shape (T, 3)
        Body rates (rad/s) and specific force (m/s^2) in the sensor frame.
    rate_hz : float
        Sampling rate, > 0.

    Returns
    -------
    (FilterCarry, VestibularTrack)
    """
    gyro = np.asarray(gyro, dtype=np.float32)
    accel = np.asarray(accel, dtype=np.float32)
    if gyro.ndim != 2 or gyro.shape[1] != 3 or gyro.shape != accel.shape or len(gyro) < 1:
        raise ConfigError(f"gyro and accel must both have shape (T, 3) with T >= 1, got "
                          f"{gyro.shape} and {accel.shape}")
    if not (np.all(np.isfinite(gyro)) and np.all(np.isfinite(accel))):
        raise ConfigError("gyro and accel must be finite")
    check_range("rate_hz", rate_hz, low=0.0, low_inclusive=False)
    parts = []
    if carry.particles is None:
        carry, first = _initialise(params, carry, accel[0])
        parts.append(jax.tree_util.tree_map(lambda a: np.asarray(a)[None], first))
        gyro, accel = gyro[1:], accel[1:]
    if len(gyro):
        particles, key, estimates = _run_chunks(params, carry.particles, carry.key, gyro,
                                                accel, 1.0 / rate_hz)
        carry = carry.replace(particles=particles, key=key)
        parts.append(jax.tree_util.tree_map(np.asarray, estimates))
    names = ["rotation", "ypr", "omega", "ypr_std", "omega_std", "angle_spread", "ess",
             "resampled"]
    if params.estimate_gyro_bias:
        names += ["gyro_bias", "gyro_bias_std"]
    joined = {name: np.concatenate([getattr(p, name) for p in parts]) for name in names}
    return carry, VestibularTrack(rate_hz=float(rate_hz), seed=carry.seed, **joined)


def _initialise(params: VestibularParams, carry: FilterCarry, accel
                ) -> tuple[FilterCarry, VestibularEstimate]:
    if not np.linalg.norm(accel) > 0:
        raise ConfigError("the first accel sample must be non-zero (gravity)")
    key, (particles, estimate) = _keyed_init(params, carry.key,
                                             jnp.asarray(accel, jnp.float32), jnp.float32(0.0))
    return carry.replace(particles=particles, key=key), estimate


class VestibularFilter:
    """Streaming and batch front of the vestibular particle filter (Fig. 2.13, Fig. 2.18).

    A thin driver of the pure :func:`filter_step` / :func:`filter_run`: it holds the
    parameters and the current :class:`FilterCarry` (:attr:`carry`), and each call replaces
    the carry with the one the pure function returns.

    Parameters
    ----------
    n_particles, sigma_a, sigma_omega, sigma_gyro, sigma_accel
        See :class:`VestibularParams` (thesis defaults: 200 particles, 0.3 m/s^2, 1 rad/s).
    seed : int
        Seed of the filter's JAX PRNG key; recorded in every :class:`VestibularTrack`.
    estimate_gyro_bias : bool
        Estimate a gyro bias as part of the state (beyond the thesis; "Gyro bias" in the
        module docstring). False, the default, is the thesis filter.
    **options
        Other :class:`VestibularParams` fields (``resample_threshold``, ``proposal``,
        ``sigma_init``, ``gravity``, ``sigma_bias``, ``sigma_bias_init``).

    Notes
    -----
    The first sample (of :meth:`step` or :meth:`run`) initialises the particles from its
    accelerometer reading (:func:`vestibular_init`) and its estimate is that initial state; the
    gyro of every later sample is integrated over the interval that ends at it.
    """

    def __init__(self, n_particles: int = 200, sigma_a: float = 0.3, sigma_omega: float = 1.0,
                 sigma_gyro: float = 0.01, sigma_accel: float = 0.02, seed: int = 0,
                 estimate_gyro_bias: bool = False, **options):
        self.params = VestibularParams(n_particles=n_particles, sigma_a=sigma_a,
                                       sigma_omega=sigma_omega, sigma_gyro=sigma_gyro,
                                       sigma_accel=sigma_accel,
                                       estimate_gyro_bias=estimate_gyro_bias, **options)
        self.carry = filter_init(seed)

    @property
    def seed(self) -> int:
        """The seed of the filter's PRNG key."""
        return self.carry.seed

    @property
    def state(self) -> VestibularState | None:
        """The current particles (None before the first sample)."""
        return self.carry.particles

    def reset(self) -> None:
        """Forget the particles; the next sample initialises them again."""
        self.carry = filter_init(self.carry.seed)

    def step(self, gyro, accel, dt: float) -> VestibularEstimate:
        """Process one sample (:func:`filter_step`); returns the estimate as NumPy values."""
        self.carry, estimate = filter_step(self.params, self.carry, gyro, accel, dt)
        return estimate

    def run(self, gyro, accel, rate_hz: float) -> VestibularTrack:
        """Process a whole recording at a constant rate (:func:`filter_run`), continuing from
        the current state."""
        self.carry, track = filter_run(self.params, self.carry, gyro, accel, rate_hz)
        return track


# ------------------------------------------------------------------------ BVM egomotion
def egomotion_shift(
    cfg: BVMConfig,
    rotation_before,
    rotation_after,
    *,
    residual=(0.0, 0.0),
    sensor_to_egocentric=SENSOR_TO_EGOCENTRIC,
) -> tuple[tuple[int, int], tuple[float, float]]:
    """BVM index shift ``(d_i, d_j)`` compensating a head rotation (see the module docstring).

    Parameters
    ----------
    cfg : BVMConfig
        The map (its ``d_theta`` and ``d_phi``).
    rotation_before, rotation_after : array_like, shape (3, 3)
        Orientation estimates (sensor to geocentric) at the previous and current BVM step.
    residual : pair of float
        Fractional cells left over by the previous call (``(0, 0)`` at the start).
    sensor_to_egocentric : array_like, shape (3, 3)
        Rotation taking sensor-frame vectors to the egocentric frame of the map; the default is
        the axis relabelling of a head-aligned IMU. With a calibrated IMU, pass
        ``SENSOR_TO_EGOCENTRIC @ R`` where ``R`` maps IMU vectors to head-aligned sensor axes.

    Returns
    -------
    shift : tuple of int
        ``(d_i, d_j)``: the map content moves by ``d_i`` azimuth and ``d_j`` elevation cells.
    residual : tuple of float
        The rounding remainder in cells, to pass to the next call.

    Examples
    --------
    >>> from impep.models.bvm import BVMConfig
    >>> cfg = BVMConfig(n_distance=10, rho_min=1.0, rho_max=11.0, d_theta_deg=1, d_phi_deg=2)
    >>> before = rotation_ypr(0.0, 0.0, 0.0)
    >>> after = rotation_ypr(np.radians(5.3), 0.0, 0.0)  # 5.3 degrees yaw to the left
    >>> shift, rest = egomotion_shift(cfg, before, after)
    >>> shift, round(rest[0], 3)
    ((-5, 0), -0.3)
    """
    before = np.asarray(rotation_before, dtype=np.float64)
    after = np.asarray(rotation_after, dtype=np.float64)
    to_ego = np.asarray(sensor_to_egocentric, dtype=np.float64)
    for name, m in (("rotation_before", before), ("rotation_after", after),
                    ("sensor_to_egocentric", to_ego)):
        if m.shape != (3, 3) or not np.all(np.isfinite(m)):
            raise ConfigError(f"{name} must be a finite 3 x 3 rotation matrix, got shape "
                              f"{m.shape}")
    delta = to_ego @ (before.T @ after) @ to_ego.T  # rotation of the head, egocentric axes
    seen = delta.T @ np.array([0.0, 0.0, 1.0])  # the point straight ahead, after the rotation
    d_theta = math.atan2(seen[0], seen[2])
    d_phi = math.atan2(seen[1], math.hypot(seen[0], seen[2]))
    cells_i = d_theta / cfg.d_theta + float(residual[0])
    cells_j = d_phi / cfg.d_phi + float(residual[1])
    shift = (int(round(cells_i)), int(round(cells_j)))
    return shift, (cells_i - shift[0], cells_j - shift[1])


# ------------------------------------------------------------------------ synthetic data
def synthetic_rotation_imu(
    ypr,
    rate_hz: float,
    *,
    sigma_gyro: float = 0.0,
    sigma_accel: float = 0.0,
    gyro_bias=(0.0, 0.0, 0.0),
    gravity: float = GRAVITY,
    rng: int | np.random.Generator = 0,
):
    """IMU readings of a sensor that only rotates (no linear acceleration), for tests.

    The body rate of sample ``t`` is the constant angular velocity that takes the orientation of
    sample ``t - 1`` to that of sample ``t`` (the rotation vector of ``R_{t-1}^T R_t`` over
    ``dt``; sample 0 repeats sample 1); the specific force is ``R_t^T (0, 0, gravity)``.

    Parameters
    ----------
    ypr : array_like, shape (T, 3)
        True yaw, pitch, roll per sample (radians), ``T >= 2``.
    rate_hz : float
        Sampling rate.
    sigma_gyro, sigma_accel : float
        White noise added per axis (rad/s, m/s^2).
    gyro_bias : sequence of 3 float
        Constant gyro bias (rad/s), the source of yaw drift.
    gravity : float
        ``|G|`` in m/s^2.
    rng : int or numpy.random.Generator

    Returns
    -------
    gyro, accel : ndarray, shape (T, 3)
    rotation : ndarray, shape (T, 3, 3)
        The true orientations.
    """
    from scipy.spatial.transform import Rotation

    ypr = np.asarray(ypr, dtype=np.float64)
    if ypr.ndim != 2 or ypr.shape[1] != 3 or len(ypr) < 2:
        raise ConfigError(f"ypr must have shape (T, 3) with T >= 2, got {ypr.shape}")
    check_range("rate_hz", rate_hz, low=0.0, low_inclusive=False)
    generator = np.random.default_rng(rng)
    rotation = rotation_ypr(ypr[:, 0], ypr[:, 1], ypr[:, 2])
    relative = np.einsum("tji,tjk->tik", rotation[:-1], rotation[1:])
    rates = Rotation.from_matrix(relative).as_rotvec() * rate_hz
    gyro = np.concatenate([rates[:1], rates]) + np.asarray(gyro_bias, dtype=np.float64)
    accel = np.einsum("tji,j->ti", rotation, np.array([0.0, 0.0, gravity]))
    gyro = gyro + generator.normal(0.0, sigma_gyro, gyro.shape) if sigma_gyro else gyro
    accel = accel + generator.normal(0.0, sigma_accel, accel.shape) if sigma_accel else accel
    return gyro, accel, rotation
