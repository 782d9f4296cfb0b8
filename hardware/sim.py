"""A simulated IMPEP head in a virtual room: stereo cameras, binaural microphones, IMU and a
pan-tilt(-vergence) head on one simulated clock (thesis sec. 2.2.1, Fig. 2.3; sec. 4.3 rates).

The twins implement the Protocols of :mod:`impep.hardware.interfaces` exactly, so the
active-perception
loop runs unchanged on them and on the real drivers. Nothing sleeps: time is a
:class:`SimulatedClock` that the caller advances (:meth:`SimulatedHead.advance`,
:meth:`SimulatedHead.next_event`); a sensor read with a ``timeout`` advances the clock as far as
the real device would have made the caller wait (to the next sample, or by the timeout when
none comes). Sensor data are produced lazily, for exactly the instants they belong to:

* **cameras** (15 Hz): frame ``k`` is exposed over ``[k / rate - exposure_s, k / rate]`` and
  stamped ``k / rate``; it is rendered (:func:`impep.stimuli.vr.render.render_stereo`) from the head
  pose at mid-exposure when it is grabbed. A frame exposed while the head moves is flagged
  ``moving=True`` and blurred along the image motion (the loop suppresses vision then:
  saccadic suppression, sec. 4.2.2). At most ``buffer_frames`` frames wait (1: the newest);
  older ones are dropped and counted in ``stats.overflows``, like a camera's ring buffer.
* **microphones** (44.1 kHz, 50 ms buffers): buffer ``k`` covers ``[k B, (k + 1) B)`` and is
  ready at ``(k + 1) B`` (:func:`impep.stimuli.vr.sound.render_ears`, the head turning sample by
  sample during the buffer). Unread buffers beyond ``max_buffers`` are dropped and reported as
  ``overflows`` of the next buffer.
* **IMU** (100 Hz): gyro, specific force and magnetic field of the moving head
  (:mod:`impep.stimuli.vr.imu`), with noise and bias, seeded.
* **pan-tilt head**: each joint follows a time-optimal trapezoidal velocity profile under the
  joint's maximum speed and acceleration (:class:`AxisMove`), from its current position and
  velocity; targets are clipped to the joint limits; encoders are quantised. So a commanded
  gaze shift takes realistic time (a 30 deg shift at 180 deg/s and 1000 deg/s^2 takes 0.35 s).

The head's egocentric origin (cyclopean point) sits at the scene's ``head.position``; pan and
tilt rotate about it (:mod:`impep.stimuli.vr.pose`), added to the scene's base
``pan_deg``/``tilt_deg``.
Everything is deterministic for a seed: pixel noise is seeded per frame index, the IMU noise
per stream, the microphones' ambient noise by the scene.

Examples
--------
>>> import numpy as np
>>> from impep.models.camera import StereoCameraModel
>>> from impep.stimuli.vr import load_scenario
>>> sim = SimulatedHead(load_scenario("two-speakers"),
...                     camera=StereoCameraModel(width=64, height=48, focal_px=60.0))
>>> sim.head.command(np.radians(22.0), 0.0)      # a gaze shift to the left speaker
>>> sim.advance(0.1)
>>> frame = sim.cameras.grab(timeout=0.0)        # the newest frame, taken during the shift
>>> round(frame.t, 4), frame.moving, frame.left.shape
(0.0667, True, (48, 64, 3))
>>> sim.advance(1.0)
>>> state = sim.head.state()
>>> round(float(np.degrees(state.pan)), 2), state.moving
(22.0, False)
>>> len(sim.imu.read(timeout=0.0)), sim.microphones.read(timeout=0.0).left.shape
(111, (2205,))
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from impep.models.camera import StereoCameraModel
from impep.models.errors import ConfigError, DeviceError, check_range
from impep.stimuli.vr.imu import ImuNoise, ImuNoiseState, add_imu_noise, ideal_imu, magnetometer
from impep.stimuli.vr.pose import HeadPose
from impep.stimuli.vr.render import (
    DEFAULT_CAMERA,
    StereoRender,
    add_sensor_noise,
    motion_blur,
    render_stereo,
)
from impep.stimuli.vr.scene import Scene
from impep.stimuli.vr.sound import render_ears
from impep.stimuli.vr.world import World

from .interfaces import (
    AudioBuffer,
    DeviceInfo,
    DeviceStats,
    HeadLimits,
    HeadState,
    ImuSample,
    StereoFrame,
)

__all__ = [
    "AxisMove",
    "SimulatedClock",
    "SimulatedPanTiltHead",
    "SimulatedStereoCamera",
    "SimulatedMicrophones",
    "SimulatedImu",
    "SimulatedHead",
]

_EPS = 1e-12
DEFAULT_LIMITS = HeadLimits()
DEFAULT_IMU_NOISE = ImuNoise()


class SimulatedClock:
    """Simulated time in seconds; it moves only when told to.

    Examples
    --------
    >>> clock = SimulatedClock()
    >>> clock.advance(0.25); clock.advance_to(1.0); clock.now()
    1.0
    """

    def __init__(self, start: float = 0.0):
        check_range("start", start)
        self._t = float(start)

    def now(self) -> float:
        """Current simulated time, seconds."""
        return self._t

    def advance(self, dt: float) -> None:
        """Move time forward by ``dt`` seconds (>= 0)."""
        check_range("dt", dt, low=0.0)
        self._t += float(dt)

    def advance_to(self, t: float) -> None:
        """Move time forward to ``t`` (no-op if ``t`` is not later than now)."""
        check_range("t", t)
        self._t = max(self._t, float(t))


# ------------------------------------------------------------------------------ the joints
@dataclass(frozen=True)
class AxisMove:
    """Time-optimal move of one joint to rest at ``target`` under speed and acceleration limits.

    Starting at ``t0`` from position ``x0`` and velocity ``v0``, the joint accelerates (or, if
    faster than ``max_speed``, decelerates) toward a peak speed, cruises at it if there is room,
    and decelerates at ``max_acceleration`` to stop exactly at the target (the trapezoidal
    profile; triangular for short moves). If it cannot stop short of the target at its current
    velocity it overshoots and comes back, as a real motor does.

    Examples
    --------
    >>> import numpy as np
    >>> move = AxisMove.plan(0.0, 0.0, 0.0, np.radians(30.0), np.radians(180.0),
    ...                      np.radians(1000.0))
    >>> round(move.duration, 4)    # triangular: 2 sqrt(D / a)
    0.3464
    >>> [round(float(np.degrees(x)), 2) for x in move.position([move.duration / 2, 1.0])]
    [15.0, 30.0]
    """

    t0: float
    x0: float
    sign: float
    u0: float
    a1: float
    up: float
    t1: float
    t2: float
    t3: float
    acceleration: float
    target: float

    @staticmethod
    def hold(t0: float, x: float) -> AxisMove:
        """A joint at rest at ``x``."""
        return AxisMove(t0, x, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, x)

    @staticmethod
    def plan(t0: float, x0: float, v0: float, target: float, max_speed: float,
             max_acceleration: float) -> AxisMove:
        """The move from ``(x0, v0)`` at ``t0`` to rest at ``target`` (radians, rad/s)."""
        a = float(max_acceleration)
        d = float(target) - float(x0)
        stopping = v0 * abs(v0) / (2 * a)
        sign = math.copysign(1.0, d - stopping) if abs(d - stopping) > _EPS else (
            math.copysign(1.0, v0) if v0 else 1.0)
        u0 = sign * v0
        distance = sign * d
        vmax = float(max_speed)
        if u0 > vmax:  # slow down to the allowed speed, cruise, stop
            up = vmax
            cruise = (distance - u0 * u0 / (2 * a)) / vmax
        elif (2 * vmax * vmax - u0 * u0) / (2 * a) <= distance:
            up = vmax
            cruise = (distance - (2 * vmax * vmax - u0 * u0) / (2 * a)) / vmax
        else:
            up = math.sqrt(max(0.0, (2 * a * distance + u0 * u0) / 2))
            cruise = 0.0
        cruise = max(cruise, 0.0)
        a1 = a if up >= u0 else -a
        t1 = abs(up - u0) / a
        t2 = t1 + cruise
        t3 = t2 + up / a
        return AxisMove(float(t0), float(x0), sign, u0, a1, up, t1, t2, t3, a, float(target))

    @property
    def duration(self) -> float:
        """Time from the start to rest at the target, seconds."""
        return self.t3

    @property
    def end(self) -> float:
        """Time at which the joint comes to rest, seconds."""
        return self.t0 + self.t3

    def _phase(self, t):
        tau = np.asarray(t, dtype=float) - self.t0
        x1 = self.x0 + self.sign * (self.u0 * self.t1 + 0.5 * self.a1 * self.t1**2)
        x2 = x1 + self.sign * self.up * (self.t2 - self.t1)
        return tau, x1, x2

    def position(self, t) -> np.ndarray:
        """Joint position (rad) at times ``t``."""
        tau, x1, x2 = self._phase(t)
        t1, t2, t3 = self.t1, self.t2, self.t3
        s1 = np.clip(tau, 0.0, t1)
        s3 = np.clip(tau - t2, 0.0, t3 - t2)
        first = self.x0 + self.sign * (self.u0 * s1 + 0.5 * self.a1 * s1 * s1)
        cruise = x1 + self.sign * self.up * (np.clip(tau, t1, t2) - t1)
        last = x2 + self.sign * (self.up * s3 - 0.5 * self.acceleration * s3 * s3)
        out = np.where(tau < t1, first, np.where(tau < t2, cruise, last))
        return np.where(tau >= t3, self.target, out)

    def velocity(self, t) -> np.ndarray:
        """Joint velocity (rad/s) at times ``t``."""
        tau, _, _ = self._phase(t)
        u = np.where(tau < self.t1, self.u0 + self.a1 * np.maximum(tau, 0.0),
                     np.where(tau < self.t2, self.up,
                              self.up - self.acceleration * (tau - self.t2)))
        return np.where(tau >= self.t3, 0.0, self.sign * u)

    def acceleration_at(self, t) -> np.ndarray:
        """Joint acceleration (rad/s^2) at times ``t``."""
        tau, _, _ = self._phase(t)
        acc = np.where(tau < self.t1, self.a1, np.where(tau < self.t2, 0.0,
                                                        -self.acceleration))
        return np.where((tau >= self.t3) | (tau < 0), 0.0, self.sign * acc)


class _Device:
    """Open/close bookkeeping shared by the twins."""

    def __init__(self, kind: str, description: str):
        self.info = DeviceInfo(kind=kind, driver="sim", address="virtual",
                               description=description)
        self.stats = DeviceStats()
        self._open = True

    def open(self) -> None:
        """Open the device (the simulated twins start open; opening twice is harmless)."""
        self._open = True

    def close(self) -> None:
        """Release the device; safe to call twice."""
        self._open = False

    def _check_open(self) -> None:
        if not self._open:
            raise DeviceError("the device is closed; call open() first",
                              device=f"{self.info.kind} {self.info.address}")


class SimulatedPanTiltHead(_Device):
    """A pan-tilt head with vergence, limits, speed/acceleration limits and encoders.

    Parameters
    ----------
    clock : SimulatedClock
    limits : HeadLimits
        Joint ranges, maximum speed (rad/s) and acceleration (rad/s^2).
    encoder_resolution_rad : float
        Encoder quantum, radians (default 0.01 deg); 0 reports exact angles.
    vergence_range : tuple of float
        Vergence limits, radians.
    latency_s : float
        Delay between a command and the start of the motion, seconds.
    """

    def __init__(self, clock: SimulatedClock, limits: HeadLimits = DEFAULT_LIMITS, *,
                 encoder_resolution_rad: float = math.radians(0.01),
                 vergence_range: tuple[float, float] = (0.0, math.radians(30.0)),
                 latency_s: float = 0.0):
        super().__init__("head", "simulated pan-tilt-vergence head")
        check_range("encoder_resolution_rad", encoder_resolution_rad, low=0.0)
        check_range("latency_s", latency_s, low=0.0)
        check_range("max_speed", limits.max_speed, low=0.0, low_inclusive=False)
        check_range("max_acceleration", limits.max_acceleration, low=0.0, low_inclusive=False)
        for name, (low, high) in (("pan", limits.pan), ("tilt", limits.tilt),
                                  ("vergence_range", vergence_range)):
            if not low <= high:
                raise ConfigError(f"{name} limits must satisfy low <= high, got {(low, high)}")
        self.clock = clock
        self.limits = limits
        self.encoder_resolution_rad = float(encoder_resolution_rad)
        self.vergence_range = (float(vergence_range[0]), float(vergence_range[1]))
        self.latency_s = float(latency_s)
        t = clock.now()
        start = (float(np.clip(0.0, *limits.pan)), float(np.clip(0.0, *limits.tilt)),
                 float(np.clip(0.0, *self.vergence_range)))
        # the motion history: per joint, (start times, moves), appended by every command
        self._moves: list[tuple[list[float], list[AxisMove]]] = [
            ([t], [AxisMove.hold(t, x)]) for x in start]

    # ------------------------------------------------------------------------- protocol
    def command(self, pan: float, tilt: float, *, speed: float | None = None) -> None:
        """Start moving toward ``(pan, tilt)`` radians (clipped to the limits).

        ``speed`` caps this move's joint speed (rad/s, > 0; at most the limit).
        """
        self._check_open()
        for name, value in (("pan", pan), ("tilt", tilt)):
            check_range(name, value)
        limit = self.limits.max_speed if speed is None else min(
            check_range("speed", speed, low=0.0, low_inclusive=False), self.limits.max_speed)
        self._start(0, float(np.clip(pan, *self.limits.pan)), limit)
        self._start(1, float(np.clip(tilt, *self.limits.tilt)), limit)
        self.stats.samples += 1

    def command_vergence(self, vergence: float, *, speed: float | None = None) -> None:
        """Start verging to ``vergence`` radians (clipped to :attr:`vergence_range`)."""
        self._check_open()
        check_range("vergence", vergence)
        limit = self.limits.max_speed if speed is None else min(
            check_range("speed", speed, low=0.0, low_inclusive=False), self.limits.max_speed)
        self._start(2, float(np.clip(vergence, *self.vergence_range)), limit)

    def state(self) -> HeadState:
        """The encoder reading now."""
        self._check_open()
        t = self.clock.now()
        pan, tilt, vergence = (self._quantise(float(x)) for x in self.angles(t))
        pan_velocity, tilt_velocity, _ = (float(v) for v in self.velocities(t))
        return HeadState(t=t, pan=pan, tilt=tilt, pan_velocity=pan_velocity,
                         tilt_velocity=tilt_velocity, moving=self.is_moving(t),
                         vergence=vergence)

    def stop(self) -> None:
        """Emergency stop: every joint decelerates at full acceleration and holds there."""
        t = self.clock.now()
        for axis in range(3):
            x, v = float(self._at(axis, t, "position")), float(self._at(axis, t, "velocity"))
            stop_at = x + v * abs(v) / (2 * self.limits.max_acceleration)
            self._push(axis, t, AxisMove.plan(t, x, v, stop_at, max(abs(v), _EPS),
                                              self.limits.max_acceleration))

    # --------------------------------------------------------------------- trajectories
    def angles(self, t) -> np.ndarray:
        """True (unquantised) ``(pan, tilt, vergence)`` at time(s) ``t``, shape (3, ...)."""
        return np.stack([self._at(axis, t, "position") for axis in range(3)])

    def velocities(self, t) -> np.ndarray:
        """Joint velocities ``(pan, tilt, vergence)`` at time(s) ``t``, rad/s."""
        return np.stack([self._at(axis, t, "velocity") for axis in range(3)])

    def accelerations(self, t) -> np.ndarray:
        """Joint accelerations at time(s) ``t``, rad/s^2."""
        return np.stack([self._at(axis, t, "acceleration_at") for axis in range(3)])

    def is_moving(self, t: float) -> bool:
        """True while any joint has not yet come to rest at its target."""
        for starts, moves in self._moves:
            move = moves[max(bisect.bisect_right(starts, t) - 1, 0)]
            if move.duration > 0 and move.t0 <= t < move.end - _EPS:
                return True
        return False

    def moving_during(self, t0: float, t1: float) -> bool:
        """True if any joint moves at some instant of ``[t0, t1)``."""
        for starts, moves in self._moves:
            for k, move in enumerate(moves):
                active_end = starts[k + 1] if k + 1 < len(starts) else math.inf
                if move.duration > 0 and max(starts[k], t0) < min(move.end, active_end, t1):
                    return True
        return False

    def motion_end(self) -> float:
        """When the current commands will have been completed, seconds."""
        return max(moves[-1].end for _, moves in self._moves)

    def _quantise(self, x: float) -> float:
        q = self.encoder_resolution_rad
        return x if q == 0 else round(x / q) * q

    def _at(self, axis: int, t, what: str) -> np.ndarray:
        starts, moves = self._moves[axis]
        t = np.asarray(t, dtype=float)
        index = np.searchsorted(starts, t, side="right") - 1
        index = np.clip(index, 0, len(moves) - 1)
        if np.ndim(index) == 0:
            return getattr(moves[int(index)], what)(t)
        out = np.empty(t.shape)
        for k in np.unique(index):
            mask = index == k
            out[mask] = getattr(moves[int(k)], what)(t[mask])
        return out

    def _start(self, axis: int, target: float, speed: float) -> None:
        t = self.clock.now() + self.latency_s
        x, v = float(self._at(axis, t, "position")), float(self._at(axis, t, "velocity"))
        self._push(axis, t, AxisMove.plan(t, x, v, target, speed, self.limits.max_acceleration))

    def _push(self, axis: int, t: float, move: AxisMove) -> None:
        starts, moves = self._moves[axis]
        while starts and starts[-1] > t:  # a later pending move is superseded
            starts.pop()
            moves.pop()
        starts.append(t)
        moves.append(move)


# ---------------------------------------------------------------------------- the sensors
def _timed_wait(clock: SimulatedClock, next_t: float, timeout: float) -> bool:
    """Advance the clock as a blocking read would: to ``next_t`` if it comes within
    ``timeout`` (True), else by ``timeout`` (False)."""
    check_range("timeout", timeout, low=0.0)
    now = clock.now()
    if next_t <= now + timeout + _EPS:
        clock.advance_to(next_t)
        return True
    clock.advance(timeout)
    return False


class SimulatedStereoCamera(_Device):
    """The stereo pair, rendering the room from the simulated head (module docstring).

    Parameters
    ----------
    rig : SimulatedHead
        The head it is mounted on (pose, clock, world).
    camera : StereoCameraModel
    rate_hz : float
        Frame rate (15 Hz in sec. 4.3).
    exposure_s : float
        Exposure time, seconds, > 0 and shorter than a frame period.
    buffer_frames : int
        Frames kept while unread (older ones are dropped); 1, the default, always delivers the
        newest frame, as a real-time loop wants.
    pixel_noise_std : float
        Sensor noise, grey levels.
    seed : int
        Seed of the pixel noise (combined with the frame index).
    """

    def __init__(self, rig: SimulatedHead, camera: StereoCameraModel, *, rate_hz: float = 15.0,
                 exposure_s: float = 0.02, buffer_frames: int = 1, pixel_noise_std: float = 1.0,
                 seed: int = 0):
        super().__init__("stereo-camera", "simulated rectified stereo pair")
        check_range("rate_hz", rate_hz, low=0.0, low_inclusive=False)
        check_range("exposure_s", exposure_s, low=0.0, high=1.0 / rate_hz,
                    low_inclusive=False)
        if int(buffer_frames) != buffer_frames or buffer_frames < 1:
            raise ConfigError(f"buffer_frames must be an integer >= 1, got {buffer_frames!r}")
        check_range("pixel_noise_std", pixel_noise_std, low=0.0)
        self.rig = rig
        self.camera = camera
        self.rate_hz = float(rate_hz)
        self.exposure_s = float(exposure_s)
        self.buffer_frames = int(buffer_frames)
        self.pixel_noise_std = float(pixel_noise_std)
        self.seed = int(seed)
        self._start = rig.clock.now()
        self._next = 0  # index of the next frame not yet delivered or dropped
        self.last_render: StereoRender | None = None

    def frame_time(self, index: int) -> float:
        """Timestamp of frame ``index`` (end of its exposure), seconds."""
        return self._start + index / self.rate_hz

    def _ready(self) -> int:
        # index one past the newest frame whose exposure has ended
        return int(math.floor((self.rig.clock.now() - self._start) * self.rate_hz + 1e-9)) + 1

    def grab(self, timeout: float) -> StereoFrame | None:
        """The next frame, or None when none arrived within ``timeout`` seconds."""
        self._check_open()
        ready = self._ready()
        if ready <= self._next:
            if not _timed_wait(self.rig.clock, self.frame_time(self._next), timeout):
                self.stats.timeouts += 1
                return None
            ready = self._ready()
        if ready - self._next > self.buffer_frames:
            dropped = ready - self._next - self.buffer_frames
            self.stats.overflows += dropped
            self._next += dropped
        index = self._next
        self._next += 1
        frame = self.render(index)
        self.stats.samples += 1
        return frame

    def render(self, index: int) -> StereoFrame:
        """Render frame ``index`` (the image the camera takes at that instant)."""
        t_end = self.frame_time(index)
        t_start = t_end - self.exposure_s
        t_mid = 0.5 * (t_start + t_end)
        head = self.rig.head
        moving = head.moving_during(t_start, t_end)
        truth = render_stereo(self.rig.world, self.rig.pose(t_mid), t_mid, self.camera)
        images = [truth.left, truth.right]
        if moving:
            (pan0, tilt0, _), (pan1, tilt1, _) = head.angles([t_start, t_end]).T
            shift = (self.camera.focal_px * (pan1 - pan0), -self.camera.focal_px
                     * (tilt1 - tilt0))
            images = [motion_blur(image, shift) for image in images]
        rng = np.random.default_rng([self.seed, index])
        images = [add_sensor_noise(image, self.pixel_noise_std, rng) for image in images]
        self.last_render = truth
        return StereoFrame(t=t_end, left=images[0], right=images[1], moving=moving, index=index)


class SimulatedMicrophones(_Device):
    """The binaural pair: fixed-length buffers of the room's sound at the two ears.

    Parameters
    ----------
    rig : SimulatedHead
    fs : float
        Sampling rate, Hz (44.1 kHz in sec. 4.3).
    buffer_s : float
        Buffer length, seconds (50 ms in sec. 4.3).
    max_buffers : int
        Unread buffers kept; older ones are dropped (counted as overflows).
    full_scale_pa : float
        Pressure of a full-scale sample, Pa.
    hrirs : HRIRSet or None
        Measured HRIRs instead of the spherical head.
    """

    def __init__(self, rig: SimulatedHead, *, fs: float = 44100.0, buffer_s: float = 0.05,
                 max_buffers: int = 20, full_scale_pa: float = 1.0, hrirs=None):
        super().__init__("audio-input", "simulated binaural microphones")
        check_range("fs", fs, low=8000.0)
        check_range("buffer_s", buffer_s, low=0.0, low_inclusive=False)
        if int(max_buffers) != max_buffers or max_buffers < 1:
            raise ConfigError(f"max_buffers must be an integer >= 1, got {max_buffers!r}")
        self.rig = rig
        self.fs = float(fs)
        self.samples_per_buffer = max(1, int(round(buffer_s * fs)))
        self.buffer_s = self.samples_per_buffer / self.fs
        self.max_buffers = int(max_buffers)
        self.full_scale_pa = float(full_scale_pa)
        self.hrirs = hrirs
        self._start = rig.clock.now()
        self._next = 0
        self._pending_overflows = 0

    def buffer_time(self, index: int) -> float:
        """Time of the first sample of buffer ``index``, seconds."""
        return self._start + index * self.buffer_s

    def _ready(self) -> int:
        return int(math.floor((self.rig.clock.now() - self._start) / self.buffer_s + 1e-9))

    def read(self, timeout: float) -> AudioBuffer | None:
        """The next buffer, or None when none is complete within ``timeout`` seconds."""
        self._check_open()
        if self._ready() <= self._next:
            if not _timed_wait(self.rig.clock, self.buffer_time(self._next + 1), timeout):
                self.stats.timeouts += 1
                return None
        ready = self._ready()
        if ready - self._next > self.max_buffers:
            dropped = ready - self._next - self.max_buffers
            self._pending_overflows += dropped * self.samples_per_buffer
            self.stats.overflows += dropped
            self._next += dropped
        index = self._next
        self._next += 1
        t0 = self.buffer_time(index)
        ears = render_ears(self.rig.world, self.rig.head_path, t0, self.samples_per_buffer,
                           self.fs, hrirs=self.hrirs, full_scale_pa=self.full_scale_pa)
        overflows, self._pending_overflows = self._pending_overflows, 0
        self.stats.samples += 1
        return AudioBuffer(t=t0, left=ears[:, 0].copy(), right=ears[:, 1].copy(), fs=self.fs,
                           overflows=overflows)


class SimulatedImu(_Device):
    """An IMU fixed to the head (sensor frame = head frame turned by ``mount_rotation``).

    Parameters
    ----------
    rig : SimulatedHead
    rate_hz : float
        Sample rate (100 Hz in sec. 4.3).
    noise : ImuNoise
    seed : int
        Seed of the noise stream.
    lever_arm_m : tuple of float
        Sensor position relative to the rotation centre in the head frame, metres.
    mount_rotation : array (3, 3) or None
        Head-from-sensor rotation.
    """

    def __init__(self, rig: SimulatedHead, *, rate_hz: float = 100.0,
                 noise: ImuNoise = DEFAULT_IMU_NOISE, seed: int = 0,
                 lever_arm_m=(0.0, 0.0, 0.0), mount_rotation=None):
        super().__init__("imu", "simulated inertial measurement unit")
        check_range("rate_hz", rate_hz, low=0.0, low_inclusive=False)
        self.rig = rig
        self.rate_hz = float(rate_hz)
        self.noise = noise
        self.lever_arm_m = tuple(float(v) for v in lever_arm_m)
        self.mount_rotation = None if mount_rotation is None else np.asarray(mount_rotation,
                                                                               float)
        self._state = ImuNoiseState.start(noise, np.random.default_rng([seed, 0x1A2B]))
        self._start = rig.clock.now()
        self._next = 0

    def sample_time(self, index: int) -> float:
        """Timestamp of sample ``index``, seconds."""
        return self._start + index / self.rate_hz

    def _ready(self) -> int:
        return int(math.floor((self.rig.clock.now() - self._start) * self.rate_hz + 1e-9)) + 1

    def read(self, timeout: float) -> list[ImuSample]:
        """Samples that arrived since the last call, waiting at most ``timeout`` seconds."""
        self._check_open()
        if self._ready() <= self._next:
            if not _timed_wait(self.rig.clock, self.sample_time(self._next), timeout):
                self.stats.timeouts += 1
                return []
        ready = self._ready()
        index = np.arange(self._next, ready)
        self._next = ready
        t = self._start + index / self.rate_hz
        rotation, omega, alpha = self.rig.head_motion(t)
        gyro, accel = ideal_imu(rotation, omega, alpha, np.zeros_like(omega),
                                lever_arm_m=self.lever_arm_m,
                                mount_rotation=self.mount_rotation)
        gyro, accel = add_imu_noise(gyro, accel, self.noise, self._state, 1.0 / self.rate_hz)
        mag = magnetometer(rotation, mount_rotation=self.mount_rotation)
        self.stats.samples += len(index)
        return [ImuSample(t=float(t[i]), gyro=gyro[i], accel=accel[i], mag=mag[i],
                          counter=int(index[i]) & 0xFFFF) for i in range(len(index))]


# ------------------------------------------------------------------------------- the rig
def _head_rotations(pan: np.ndarray, tilt: np.ndarray) -> np.ndarray:
    """``head_rotation(pan[n], tilt[n])`` for every sample at once, shape (n, 3, 3).

    ``R_y(pan) R_x(-tilt)`` written out: the microphones ask for one rotation per audio
    sample (tens of thousands per second), too many for one small matrix product each.
    """
    cp, sp = np.cos(pan), np.sin(pan)
    ct, st = np.cos(tilt), np.sin(tilt)
    zero, one = np.zeros_like(pan), np.ones_like(pan)
    return np.stack([np.stack([cp, -sp * st, sp * ct], -1),
                     np.stack([zero, ct * one, st], -1),
                     np.stack([-sp, -cp * st, cp * ct], -1)], axis=-2)


class SimulatedHead:
    """IMPEP in a virtual room: cameras, microphones, IMU and motors on one clock.

    Parameters
    ----------
    scene : Scene or World
        The virtual room (the head's neck sits at ``scene.head``).
    camera : StereoCameraModel
        The stereo pair's intrinsics and baseline.
    limits : HeadLimits
        Joint limits, maximum speed and acceleration.
    camera_rate_hz, audio_fs, audio_buffer_s, imu_rate_hz : float
        Sensor rates (defaults of sec. 4.3: 15 Hz, 44.1 kHz, 50 ms, 100 Hz).
    imu_noise : ImuNoise
        IMU noise and bias.
    seed : int
        Seed of the sensor noises.
    start_time : float
        Scene time at which the simulation starts, seconds.
    exposure_s, pixel_noise_std, buffer_frames : camera options (see SimulatedStereoCamera).
    encoder_resolution_rad, latency_s : head options (see SimulatedPanTiltHead).
    hrirs : HRIRSet or None
        Measured HRIRs for the microphones.
    """

    def __init__(self, scene: Scene | World, *, camera: StereoCameraModel = DEFAULT_CAMERA,
                 limits: HeadLimits = DEFAULT_LIMITS, camera_rate_hz: float = 15.0,
                 audio_fs: float = 44100.0, audio_buffer_s: float = 0.05,
                 imu_rate_hz: float = 100.0, imu_noise: ImuNoise = DEFAULT_IMU_NOISE, seed: int = 0,
                 start_time: float = 0.0, exposure_s: float = 0.02,
                 pixel_noise_std: float = 1.0, buffer_frames: int = 1,
                 encoder_resolution_rad: float = math.radians(0.01), latency_s: float = 0.0,
                 hrirs=None):
        self.world = scene if isinstance(scene, World) else World(scene)
        self.scene = self.world.scene
        self.seed = int(seed)
        self.clock = SimulatedClock(start_time)
        self.head = SimulatedPanTiltHead(self.clock, limits,
                                         encoder_resolution_rad=encoder_resolution_rad,
                                         latency_s=latency_s)
        self.cameras = SimulatedStereoCamera(self, camera, rate_hz=camera_rate_hz,
                                             exposure_s=exposure_s,
                                             buffer_frames=buffer_frames,
                                             pixel_noise_std=pixel_noise_std, seed=seed)
        self.microphones = SimulatedMicrophones(self, fs=audio_fs, buffer_s=audio_buffer_s,
                                                hrirs=hrirs)
        self.imu = SimulatedImu(self, rate_hz=imu_rate_hz, noise=imu_noise, seed=seed)
        self._base_pan = math.radians(self.scene.head.pan_deg)
        self._base_tilt = math.radians(self.scene.head.tilt_deg)

    # ---------------------------------------------------------------------- devices
    @property
    def devices(self) -> tuple:
        """The four twins (cameras, microphones, IMU, head)."""
        return (self.cameras, self.microphones, self.imu, self.head)

    def open(self) -> None:
        """Open every device."""
        for device in self.devices:
            device.open()

    def close(self) -> None:
        """Close every device."""
        for device in self.devices:
            device.close()

    def __enter__(self) -> SimulatedHead:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --------------------------------------------------------------------------- time
    def now(self) -> float:
        """Current simulated time, seconds."""
        return self.clock.now()

    def advance(self, dt: float) -> None:
        """Let ``dt`` seconds of simulated time pass."""
        self.clock.advance(dt)

    def advance_to(self, t: float) -> None:
        """Let simulated time pass until ``t``."""
        self.clock.advance_to(t)

    def next_event(self) -> tuple[float, str]:
        """Advance to the next sensor sample and say which: ``"camera"``, ``"audio"``, ``"imu"``.

        Ties go in that order. The sample is not consumed: read it from the device.
        """
        upcoming = [
            (self.cameras.frame_time(max(self.cameras._next, self.cameras._ready())), "camera"),
            (self.microphones.buffer_time(max(self.microphones._next,
                                              self.microphones._ready()) + 1), "audio"),
            (self.imu.sample_time(max(self.imu._next, self.imu._ready())), "imu"),
        ]
        t, kind = min(upcoming, key=lambda item: item[0])
        self.clock.advance_to(t)
        return t, kind

    # --------------------------------------------------------------------------- pose
    def pose(self, t: float | None = None) -> HeadPose:
        """World head pose (with vergence) at time ``t`` (default now)."""
        t = self.clock.now() if t is None else t
        pan, tilt, vergence = (float(x) for x in self.head.angles(t))
        return HeadPose(position=self.scene.head.position, pan=self._base_pan + pan,
                        tilt=self._base_tilt + tilt, vergence=vergence)

    def neck_pose(self) -> HeadPose:
        """The head's base pose (joints at zero): the frame of the thesis's azimuths."""
        return HeadPose(position=self.scene.head.position, pan=self._base_pan,
                        tilt=self._base_tilt)

    def head_path(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions and world-from-head rotations at times ``t`` (for the microphones)."""
        rotation, _, _ = self.head_motion(t)
        return np.broadcast_to(np.asarray(self.scene.head.position, float), (len(t), 3)), \
            rotation

    def head_motion(self, t: np.ndarray):
        """World-from-head rotations, world angular velocities and accelerations at ``t``.

        With ``R = R_y(pan) R_x(-tilt)``: ``omega = pan' e_y + R_y(pan)(-tilt' e_x)`` and
        ``alpha = pan'' e_y + R_y(pan)(-tilt'' e_x) + pan' e_y x R_y(pan)(-tilt' e_x)``.
        """
        t = np.atleast_1d(np.asarray(t, dtype=float))
        pan, tilt, _ = self.head.angles(t)
        pan_v, tilt_v, _ = self.head.velocities(t)
        pan_a, tilt_a, _ = self.head.accelerations(t)
        pan = pan + self._base_pan
        tilt = tilt + self._base_tilt
        rotation = _head_rotations(pan, tilt)
        e_y = np.array([0.0, 1.0, 0.0])
        tilt_axis = np.stack([-np.cos(pan), np.zeros_like(pan), np.sin(pan)], axis=-1)
        omega = pan_v[:, None] * e_y + tilt_v[:, None] * tilt_axis
        alpha = (pan_a[:, None] * e_y + tilt_a[:, None] * tilt_axis
                 + np.cross(pan_v[:, None] * e_y, tilt_v[:, None] * tilt_axis))
        return rotation, omega, alpha

    def ground_truth_occupancy(self, cfg, *, t: float | None = None, frame: str = "head",
                               **options) -> np.ndarray:
        """Ground-truth occupancy (:func:`impep.stimuli.vr.occupancy.ground_truth_occupancy`) now.

        ``frame="head"`` uses the head's current egocentric frame, ``"neck"`` its base pose.
        """
        from impep.stimuli.vr.occupancy import ground_truth_occupancy

        t = self.clock.now() if t is None else t
        if frame not in ("head", "neck"):
            raise ConfigError(f"frame must be 'head' or 'neck', got {frame!r}")
        pose = self.pose(t) if frame == "head" else self.neck_pose()
        return ground_truth_occupancy(self.world, cfg, pose, t, **options)
