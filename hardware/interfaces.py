"""One interface per device kind, shared by the real drivers and their simulated twins.

The active-perception loop (:mod:`impep.experiments.active_perception`) and the experiment runner
only ever see these types, so they run unchanged on the IMPEP head or on the simulated head of
:mod:`impep.hardware.sim`. Every sample carries a timestamp in seconds from the device's
:class:`Clock` (``time.monotonic`` for real devices, the simulated clock for twins); a driver
never blocks longer than the ``timeout`` it is given.

Faults follow pyusb's shape: a backend whose library cannot load is reported as unavailable
with the reason; raw error codes are wrapped in :class:`impep.models.errors.DeviceError`, which
keeps
them; a corrupt packet is counted in :attr:`DeviceStats` and skipped, never raised.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from impep.models.camera import StereoCameraModel

__all__ = [
    "AudioBuffer",
    "AudioInput",
    "Clock",
    "DeviceInfo",
    "DeviceStats",
    "EyeTracker",
    "GazeSample",
    "HeadLimits",
    "HeadState",
    "IMU",
    "ImuSample",
    "KeyEvent",
    "PanTiltHead",
    "ResponseKeys",
    "StereoCamera",
    "StereoFrame",
]


# --------------------------------------------------------------------------------- samples
@dataclass(frozen=True)
class ImuSample:
    """One inertial sample in the sensor frame.

    Attributes
    ----------
    t : float
        Timestamp, seconds.
    gyro : ndarray, shape (3,)
        Rate of turn, rad/s.
    accel : ndarray, shape (3,)
        Specific force (acceleration minus gravity, so +9.81 m/s^2 upward at rest), m/s^2.
    mag : ndarray or None
        Magnetic field (arbitrary units normalised to the earth field), when the device gives it.
    quaternion : ndarray or None
        Orientation (w, x, y, z) from the device's own filter, when it gives one.
    counter : int or None
        The device's packet counter (gaps reveal lost packets).
    """

    t: float
    gyro: np.ndarray
    accel: np.ndarray
    mag: np.ndarray | None = None
    quaternion: np.ndarray | None = None
    counter: int | None = None


@dataclass(frozen=True)
class StereoFrame:
    """A rectified stereo pair grabbed at one instant.

    Attributes
    ----------
    t : float
        Timestamp of the exposure, seconds.
    left, right : ndarray
        Images, ``(height, width)`` grey or ``(height, width, 3)`` RGB, uint8.
    moving : bool
        True when the head was moving during the exposure (motion blur; the loop suppresses
        vision updates, saccadic suppression of sec. 4.2.2).
    index : int
        Frame counter.
    """

    t: float
    left: np.ndarray
    right: np.ndarray
    moving: bool = False
    index: int = 0


@dataclass(frozen=True)
class AudioBuffer:
    """One buffer of two-channel microphone audio (left channel = left ear).

    Attributes
    ----------
    t : float
        Timestamp of the first sample, seconds.
    left, right : ndarray, shape (n,)
        Samples as float32 in [-1, 1] full scale.
    fs : float
        Sampling rate, Hz.
    overflows : int
        Input overflows counted since the previous buffer (lost samples).
    """

    t: float
    left: np.ndarray
    right: np.ndarray
    fs: float
    overflows: int = 0


@dataclass(frozen=True)
class HeadLimits:
    """Joint limits of a pan-tilt(-vergence) head, radians and rad/s, rad/s^2."""

    pan: tuple[float, float] = (-np.pi / 2, np.pi / 2)
    tilt: tuple[float, float] = (-np.pi / 4, np.pi / 4)
    max_speed: float = np.radians(180.0)
    max_acceleration: float = np.radians(1000.0)


@dataclass(frozen=True)
class HeadState:
    """Encoder reading of the head.

    Attributes
    ----------
    t : float
        Timestamp, seconds.
    pan, tilt : float
        Joint angles in radians (pan positive to the left, tilt positive up; DESIGN sec. 3).
    pan_velocity, tilt_velocity : float
        Joint speeds, rad/s.
    moving : bool
        True while a commanded shift is under way.
    vergence : float
        Vergence angle in radians (0 for a frontoparallel head).
    """

    t: float
    pan: float
    tilt: float
    pan_velocity: float = 0.0
    tilt_velocity: float = 0.0
    moving: bool = False
    vergence: float = 0.0


@dataclass(frozen=True)
class KeyEvent:
    """A key going down or up.

    Attributes
    ----------
    t : float
        Host timestamp, seconds.
    key : str
        Key name in lower case (``"q"``, ``"p"``, ``"escape"``) or ``"usage-0xNN"``.
    down : bool
        True on key-down, False on key-up.
    """

    t: float
    key: str
    down: bool


@dataclass(frozen=True)
class GazeSample:
    """One eye-tracker sample.

    Attributes
    ----------
    t : float
        Timestamp, seconds.
    x, y : float
        Gaze position on the screen in pixels (origin top-left), NaN when invalid.
    pupil : float
        Pupil size (device units), NaN when unknown.
    valid : bool
        False during blinks or tracking loss.
    """

    t: float
    x: float
    y: float
    pupil: float = float("nan")
    valid: bool = True


@dataclass(frozen=True)
class DeviceInfo:
    """What a device is: its kind, the driver that serves it, and its address."""

    kind: str
    driver: str
    address: str = ""
    description: str = ""


@dataclass
class DeviceStats:
    """Counters a driver keeps while streaming (faults are counted, not raised)."""

    samples: int = 0
    skipped_packets: int = 0
    checksum_errors: int = 0
    overflows: int = 0
    timeouts: int = 0
    gaps: list[tuple[float, float]] = field(default_factory=list)


# ------------------------------------------------------------------------------ interfaces
@runtime_checkable
class Clock(Protocol):
    """A source of timestamps in seconds."""

    def now(self) -> float:
        """Current time, seconds."""
        ...


@runtime_checkable
class _Device(Protocol):
    info: DeviceInfo
    stats: DeviceStats

    def open(self) -> None:
        """Open the device (raises :class:`DeviceError` with the reason)."""
        ...

    def close(self) -> None:
        """Release the device; safe to call twice."""
        ...


@runtime_checkable
class IMU(_Device, Protocol):
    """An inertial measurement unit streaming :class:`ImuSample` at ``rate_hz``."""

    rate_hz: float

    def read(self, timeout: float) -> list[ImuSample]:
        """Samples that arrived since the last call, waiting at most ``timeout`` seconds."""
        ...


@runtime_checkable
class StereoCamera(_Device, Protocol):
    """A rectified stereo pair with a known :class:`StereoCameraModel`."""

    camera: StereoCameraModel
    rate_hz: float

    def grab(self, timeout: float) -> StereoFrame | None:
        """The next frame, or None when none arrived within ``timeout`` seconds."""
        ...


@runtime_checkable
class AudioInput(_Device, Protocol):
    """Two-channel microphone input delivering fixed-length :class:`AudioBuffer` objects."""

    fs: float
    buffer_s: float

    def read(self, timeout: float) -> AudioBuffer | None:
        """The next buffer, or None when none is complete within ``timeout`` seconds."""
        ...


@runtime_checkable
class PanTiltHead(_Device, Protocol):
    """A motorised pan-tilt head with software-enforced limits."""

    limits: HeadLimits

    def command(self, pan: float, tilt: float, *, speed: float | None = None) -> None:
        """Start moving toward ``(pan, tilt)`` radians (clipped to the limits)."""
        ...

    def state(self) -> HeadState:
        """The current encoder reading."""
        ...

    def stop(self) -> None:
        """Emergency stop: halt now and hold position."""
        ...


@runtime_checkable
class ResponseKeys(_Device, Protocol):
    """Response keys (a keyboard or a USB response pad)."""

    def poll(self, timeout: float) -> list[KeyEvent]:
        """Key events since the last call, waiting at most ``timeout`` seconds for the first."""
        ...


@runtime_checkable
class EyeTracker(_Device, Protocol):
    """An eye tracker delivering :class:`GazeSample` on the screen."""

    rate_hz: float

    def read(self, timeout: float) -> list[GazeSample]:
        """Samples since the last call, waiting at most ``timeout`` seconds."""
        ...
