"""Auditory stimuli of thesis sec. 3.2.2: broadband noise, tangent-law panning, level, WAV.

Sound-source motion is simulated by amplitude panning between two loudspeakers in the plane
of the monitor, 56 cm apart, with the listener 36 cm away: each loudspeaker is seen at
``theta0 = atan(28 / 36)`` = 37.9 deg from the median plane. The gains follow the tangent
law (eq. 3.1, Bennett via Pulkki 1998)::

    tan(phi) / tan(theta0) = (g_l - g_r) / (g_l + g_r)

with ``g_l + g_r = 1`` (constant virtual volume, ``C = 1``, as in the thesis) or, as an
option, the constant-power normalisation ``g_l^2 + g_r^2 = 1``. Here ``phi`` is the virtual
source azimuth, positive toward the LEFT loudspeaker (the egocentric convention of
:mod:`impep.models.frames`). Stereo arrays have shape ``(n_samples, 2)``, columns (left, right).

Motions (deg/s of visual angle, matched to the 2 deg/s visual motion): the first context
experiment's 30 s stimulus alternates 5 s left-to-right and right-to-left sweeps (two mirrored
conditions); the second uses one direction only, restarting the path (:class:`Trajectory`).

Examples
--------
>>> import numpy as np
>>> g_l, g_r = tangent_law_gains(np.radians(10.0), THESIS_THETA0)
>>> round(float(g_l), 4), round(float(g_r), 4), float(g_l + g_r)
(0.6134, 0.3866, 1.0)
>>> noise = broadband_noise(1.0, 16_000, seed=7)
>>> stereo = panned_motion(noise, Trajectory(duration_s=1.0), THESIS_THETA0, 16_000)
>>> stereo.shape
(16000, 2)
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from impep.models.errors import ConfigError, DataError, check_range
from impep.stimuli.spatial import HRIRSet, render_binaural

__all__ = [
    "THESIS_THETA0",
    "THESIS_LOUDSPEAKER_DISTANCE_M",
    "FULL_SCALE_RMS",
    "loudspeaker_half_angle",
    "broadband_noise",
    "tangent_law_gains",
    "Trajectory",
    "trajectory_for_motion",
    "panned_motion",
    "level_db_spl",
    "set_spl",
    "binaural_motion",
    "virtual_loudspeakers",
    "PannedNoiseParams",
    "AudioTrial",
    "panned_noise",
    "write_wav",
    "read_wav",
    "audio_preset",
    "audio_preset_names",
]

THESIS_THETA0 = math.atan2(28.0, 36.0)
"""Loudspeaker half-angle of sec. 3.2.2 (56 cm apart at 36 cm): atan(28/36) rad = 37.87 deg."""

THESIS_LOUDSPEAKER_DISTANCE_M = math.hypot(0.28, 0.36)
"""Listener-to-loudspeaker distance of sec. 3.2.2, m (0.456)."""

FULL_SCALE_RMS = 1 / math.sqrt(2)
"""RMS of a full-scale sine (0 dBFS in AES17): the reference of the level calibration."""

_MOTIONS = ("alternating-lr", "alternating-rl", "lr", "rl", "static")


def loudspeaker_half_angle(separation_cm: float, distance_cm: float) -> float:
    """``theta0`` of the tangent law for loudspeakers ``separation_cm`` apart, in the plane at
    ``distance_cm`` from the listener (rad).

    Examples
    --------
    >>> round(math.degrees(loudspeaker_half_angle(56.0, 36.0)), 3)
    37.875
    """
    check_range("separation_cm", separation_cm, low=0, low_inclusive=False)
    check_range("distance_cm", distance_cm, low=0, low_inclusive=False)
    return math.atan2(separation_cm / 2, distance_cm)


# --- noise -----------------------------------------------------------------------------------


def broadband_noise(duration_s: float, fs: float, seed: int | np.random.Generator, *,
                    color: str = "white", band_hz: tuple[float, float] | None = None,
                    rms: float = 0.1, ramp_s: float = 0.0) -> np.ndarray:
    """Gaussian broadband noise, white or pink, optionally band-limited.

    Synthesised in the frequency domain: white Gaussian samples, their spectrum shaped by
    ``1 / sqrt(f)`` for pink noise (-3 dB per octave) and zeroed outside ``band_hz`` (an exact
    brick-wall band), then scaled to the requested RMS.

    Parameters
    ----------
    duration_s : float
        Duration, seconds.
    fs : float
        Sampling rate, Hz.
    seed : int or numpy.random.Generator
        Randomness (the same seed gives the same noise).
    color : {"white", "pink"}
        Spectral slope.
    band_hz : (float, float) or None
        Pass band ``(low, high)``, Hz, within ``[0, fs / 2]``; None = full band (DC removed).
    rms : float
        RMS of the result, full-scale units (0.1 = -17 dB re a full-scale sine).
    ramp_s : float
        Raised-cosine onset and offset ramps, seconds (0 = none).

    Returns
    -------
    ndarray, shape (round(duration_s * fs),)

    Raises
    ------
    ConfigError
        On a bad duration, rate, colour, band or ramp.

    Examples
    --------
    >>> x = broadband_noise(0.5, 8000, seed=1, color="pink", band_hz=(100.0, 3000.0))
    >>> x.shape, round(float(np.sqrt(np.mean(x ** 2))), 6)
    ((4000,), 0.1)
    """
    check_range("duration_s", duration_s, low=0, low_inclusive=False)
    check_range("fs", fs, low=0, low_inclusive=False)
    check_range("rms", rms, low=0, low_inclusive=False)
    check_range("ramp_s", ramp_s, low=0, high=duration_s / 2)
    if color not in ("white", "pink"):
        raise ConfigError(f"color must be 'white' or 'pink', got {color!r}")
    n = int(round(duration_s * fs))
    if n < 2:
        raise ConfigError(f"duration_s * fs must give at least 2 samples, got {n}")
    rng = np.random.default_rng(seed)
    spectrum = np.fft.rfft(rng.standard_normal(n))
    f = np.fft.rfftfreq(n, 1 / fs)
    shape = np.ones_like(f)
    shape[0] = 0.0
    if color == "pink":
        shape[1:] = 1 / np.sqrt(f[1:] / f[1])
    if band_hz is not None:
        low, high = (float(v) for v in band_hz)
        check_range("band_hz[0]", low, low=0, high=fs / 2)
        check_range("band_hz[1]", high, low=low, high=fs / 2, low_inclusive=False)
        shape[(f < low) | (f > high)] = 0.0
        if not np.any(shape):
            raise ConfigError(f"band_hz {band_hz} holds no frequency bin at this duration")
    x = np.fft.irfft(spectrum * shape, n)
    x *= rms / np.sqrt(np.mean(x**2))
    if ramp_s > 0:
        x = x * _ramps(n, int(round(ramp_s * fs)))
    return x


def _ramps(n: int, m: int) -> np.ndarray:
    envelope = np.ones(n)
    if m > 0:
        rise = 0.5 - 0.5 * np.cos(np.pi * (np.arange(m) + 0.5) / m)
        envelope[:m] = rise
        envelope[n - m:] = rise[::-1]
    return envelope


# --- panning ---------------------------------------------------------------------------------


def tangent_law_gains(phi, theta0: float, *, normalisation: str = "sum"
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Loudspeaker gains of the tangent law (eq. 3.1) for virtual source azimuths ``phi``.

    ``(g_l - g_r) / (g_l + g_r) = tan(phi) / tan(theta0) = r``. With ``normalisation="sum"``
    (the thesis: ``g_l + g_r = 1``) ``g_l = (1 + r) / 2`` and ``g_r = (1 - r) / 2``, computed
    so that their floating-point sum is exactly 1 (the larger is formed first and the smaller
    is ``1 - larger``, which is exact by Sterbenz's lemma). With ``"power"``
    (``g_l^2 + g_r^2 = 1``) ``g = (1 +- r) / sqrt(2 (1 + r^2))``.

    Parameters
    ----------
    phi : float or array_like
        Virtual source azimuth, rad, positive toward the LEFT loudspeaker; ``|phi| <= theta0``.
    theta0 : float
        Loudspeaker half-angle, rad, in ``]0, pi/2[`` (:data:`THESIS_THETA0` for sec. 3.2.2).
    normalisation : {"sum", "power"}
        Which constant-level rule.

    Returns
    -------
    g_l, g_r : ndarray
        Gains of the left and right loudspeakers, in [0, 1], shaped like ``phi``.

    Raises
    ------
    ConfigError
        If ``|phi| > theta0`` (the tangent law only places sources between the loudspeakers),
        ``theta0`` is out of range or ``normalisation`` unknown.

    References
    ----------
    Thesis sec. 3.2.2, eq. 3.1; V. Pulkki, "Virtual sound source positioning using vector base
    amplitude panning", J. Audio Eng. Soc. 45(6), 1997; J. C. Bennett, K. Barker and
    F. O. Edeko, "A new approach to the assessment of stereophonic sound system performance",
    J. Audio Eng. Soc. 33(5), 1985.

    Examples
    --------
    >>> g_l, g_r = tangent_law_gains([0.0, THESIS_THETA0, -THESIS_THETA0], THESIS_THETA0)
    >>> g_l.tolist(), g_r.tolist()
    ([0.5, 1.0, 0.0], [0.5, 0.0, 1.0])
    """
    check_range("theta0", theta0, low=0, high=math.pi / 2, low_inclusive=False,
                high_inclusive=False)
    if normalisation not in ("sum", "power"):
        raise ConfigError(f"normalisation must be 'sum' or 'power', got {normalisation!r}")
    phi = np.asarray(phi, dtype=float)
    if not np.all(np.isfinite(phi)):
        raise ConfigError("phi must be finite")
    if phi.size and np.max(np.abs(phi)) > theta0 * (1 + 1e-12):
        worst = float(phi.ravel()[np.argmax(np.abs(phi))])
        raise ConfigError(f"phi must be within [-theta0, theta0] = [{-theta0:.6g}, "
                          f"{theta0:.6g}] rad (+-{math.degrees(theta0):.4g} deg), got "
                          f"{worst:.6g} rad ({math.degrees(worst):.4g} deg)")
    r = np.clip(np.tan(phi) / math.tan(theta0), -1.0, 1.0)
    if normalisation == "sum":
        larger = (1.0 + np.abs(r)) / 2
        smaller = 1.0 - larger
        return np.where(r >= 0, larger, smaller), np.where(r >= 0, smaller, larger)
    norm = np.sqrt(2 * (1 + r * r))
    return (1 + r) / norm, (1 - r) / norm


@dataclass(frozen=True)
class Trajectory:
    """A virtual source azimuth path in deg/s (sec. 3.2.2).

    Parameters
    ----------
    motion : {"alternating-lr", "alternating-rl", "lr", "rl", "static"}
        ``alternating-lr``: sweeps left-to-right, then right-to-left, ... (triangle wave: the
        position is continuous at each reversal); ``alternating-rl`` its mirror image;
        ``lr`` / ``rl``: one direction only, the path restarting at its beginning after each
        sweep (Exp. 2 of sec. 3.2.2); ``static``: fixed at ``centre_deg``.
    speed_deg_s : float
        Angular speed of the source, deg/s (2, matched to the visual motion).
    segment_s : float or None
        Duration of one sweep, s. None: 5 s for alternating motions (each direction 50 % of the
        trial) and 10 s for one-direction motions (the 10 s complete path of the thesis, so a
        30 s stimulus restarts it twice).
    centre_deg : float
        Azimuth at the middle of each sweep, deg (positive left).
    duration_s : float
        Stimulus duration, s (30).
    restart_s : float
        Duration of the gain crossfade at each one-direction restart, s (the jump back to the
        start of the path is a 20 ms raised-cosine crossfade, not a click).

    Notes
    -----
    A sweep spans ``speed * segment`` deg centred on ``centre_deg``: +-5 deg for the thesis's
    alternating stimulus, +-10 deg for its one-direction runs, well inside ``theta0`` = 37.9 deg.
    "Left-to-right" means the azimuth decreases (positive azimuth is to the left).

    Examples
    --------
    >>> tr = Trajectory("alternating-lr")
    >>> tr.azimuth_deg(np.array([0.0, 2.5, 5.0, 7.5, 10.0])).tolist()
    [5.0, 0.0, -5.0, 0.0, 5.0]
    >>> Trajectory("rl").azimuth_deg(np.array([0.0, 5.0, 9.999, 10.0])).round(3).tolist()
    [-10.0, 0.0, 9.998, -10.0]
    """

    motion: str = "alternating-lr"
    speed_deg_s: float = 2.0
    segment_s: float | None = None
    centre_deg: float = 0.0
    duration_s: float = 30.0
    restart_s: float = 0.02

    def __post_init__(self) -> None:
        if self.motion not in _MOTIONS:
            raise ConfigError(f"motion must be one of {list(_MOTIONS)}, got {self.motion!r}")
        check_range("speed_deg_s", self.speed_deg_s, low=0)
        if self.segment_s is not None:
            check_range("segment_s", self.segment_s, low=0, low_inclusive=False)
        check_range("centre_deg", self.centre_deg, low=-90, high=90)
        check_range("duration_s", self.duration_s, low=0, low_inclusive=False)
        check_range("restart_s", self.restart_s, low=0, high=self.segment / 2)

    def replace(self, **changes) -> Trajectory:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    @property
    def segment(self) -> float:
        """Sweep duration in use, s."""
        if self.segment_s is not None:
            return float(self.segment_s)
        return 5.0 if self.motion.startswith("alternating") else 10.0

    @property
    def span_deg(self) -> float:
        """Azimuth range of one sweep, deg."""
        return 0.0 if self.motion == "static" else self.speed_deg_s * self.segment

    @property
    def extent_deg(self) -> tuple[float, float]:
        """Lowest and highest azimuth reached, deg."""
        return self.centre_deg - self.span_deg / 2, self.centre_deg + self.span_deg / 2

    def restart_times(self) -> np.ndarray:
        """Times of the one-direction restarts within the duration, s (empty otherwise)."""
        if self.motion not in ("lr", "rl"):
            return np.zeros(0)
        k = np.arange(1, math.ceil(self.duration_s / self.segment))
        return k * self.segment

    def reversal_times(self) -> np.ndarray:
        """Times at which an alternating motion reverses, s (empty otherwise)."""
        if not self.motion.startswith("alternating"):
            return np.zeros(0)
        k = np.arange(1, math.ceil(self.duration_s / self.segment))
        return k * self.segment

    def azimuth_deg(self, t) -> np.ndarray:
        """Virtual source azimuth at times ``t`` (s), deg, positive to the left."""
        t = np.asarray(t, dtype=float)
        if self.motion == "static":
            return np.full(t.shape, float(self.centre_deg))
        half = self.span_deg / 2
        segment = self.segment
        # progress u in [0, 1) through the current sweep, and the sweep's direction
        if self.motion.startswith("alternating"):
            phase = np.mod(t, 2 * segment) / segment          # [0, 2): out and back
            u = np.where(phase < 1, phase, 2 - phase)
            start = half if self.motion == "alternating-lr" else -half
        else:
            u = np.mod(t, segment) / segment
            start = half if self.motion == "lr" else -half
        return self.centre_deg + start - 2 * start * u

    def azimuth(self, t) -> np.ndarray:
        """Virtual source azimuth at times ``t`` (s), rad."""
        return np.radians(self.azimuth_deg(t))

    def velocity_deg_s(self, t) -> np.ndarray:
        """Angular velocity at times ``t``, deg/s (negative = moving rightward)."""
        t = np.asarray(t, dtype=float)
        if self.motion == "static":
            return np.zeros(t.shape)
        sign = 1.0 if self.motion in ("alternating-rl", "rl") else -1.0
        if self.motion.startswith("alternating"):
            out_and_back = np.where(np.mod(t, 2 * self.segment) < self.segment, 1.0, -1.0)
            return sign * out_and_back * self.speed_deg_s
        return np.full(t.shape, sign * self.speed_deg_s)

    def gains(self, t, theta0: float, *, normalisation: str = "sum"):
        """Loudspeaker gains ``(g_l, g_r)`` at times ``t`` (s), with the restart crossfades."""
        t = np.asarray(t, dtype=float)
        g_l, g_r = tangent_law_gains(self.azimuth(t), theta0, normalisation=normalisation)
        if self.restart_s > 0:
            for t_restart in self.restart_times():
                near = np.abs(t - t_restart) < self.restart_s / 2
                if not np.any(near):
                    continue
                # crossfade from the end of the old sweep (continued) to the new one's start
                w = 0.5 - 0.5 * np.cos(np.pi * ((t[near] - t_restart) / self.restart_s + 0.5))
                before = self.azimuth(np.minimum(t[near], t_restart - 1e-12))
                after = self.azimuth(np.maximum(t[near], t_restart))
                old_l, old_r = tangent_law_gains(before, theta0, normalisation=normalisation)
                new_l, new_r = tangent_law_gains(after, theta0, normalisation=normalisation)
                g_l, g_r = g_l.copy(), g_r.copy()
                g_l[near] = (1 - w) * old_l + w * new_l
                g_r[near] = (1 - w) * old_r + w * new_r
        return g_l, g_r


def trajectory_for_motion(motion: str, *, speed_deg_s: float = 2.0,
                          segment_s: float | None = None, duration_s: float = 30.0,
                          centre_deg: float = 0.0) -> Trajectory | None:
    """The :class:`Trajectory` of a protocol's ``audio_motion`` level (None for ``"none"``).

    Examples
    --------
    >>> trajectory_for_motion("lr").segment, trajectory_for_motion("none") is None
    (10.0, True)
    """
    if motion == "none":
        return None
    return Trajectory(motion, speed_deg_s=speed_deg_s, segment_s=segment_s,
                      duration_s=duration_s, centre_deg=centre_deg)


def panned_motion(signal, trajectory: Trajectory | Callable | np.ndarray, theta0: float,
                  fs: float, *, normalisation: str = "sum") -> np.ndarray:
    """Pan a mono signal between two loudspeakers along a trajectory (eq. 3.1).

    The gains are evaluated at every sample from the continuous trajectory, so they change
    smoothly (no zipper noise from block-wise gain updates); at alternating reversals the
    position is continuous, and one-direction restarts are crossfaded
    (:meth:`Trajectory.gains`).

    Parameters
    ----------
    signal : array_like, shape (n,)
        Mono signal (e.g. :func:`broadband_noise`).
    trajectory : Trajectory, callable or array_like
        The path: a :class:`Trajectory`, a function of time (s, array) returning the azimuth
        in rad, or one azimuth per sample (rad). Positive azimuth is toward the left.
    theta0 : float
        Loudspeaker half-angle, rad (:data:`THESIS_THETA0`).
    fs : float
        Sampling rate, Hz.
    normalisation : {"sum", "power"}
        Tangent-law normalisation (see :func:`tangent_law_gains`).

    Returns
    -------
    ndarray, shape (n, 2)
        Loudspeaker signals, columns (left, right).

    Raises
    ------
    ConfigError
        If the trajectory leaves ``[-theta0, theta0]`` or the input is malformed.
    """
    x = np.asarray(signal, dtype=float)
    if x.ndim != 1 or x.size == 0:
        raise ConfigError(f"signal must be a non-empty mono array, got shape {x.shape}")
    check_range("fs", fs, low=0, low_inclusive=False)
    t = np.arange(x.size) / fs
    if isinstance(trajectory, Trajectory):
        g_l, g_r = trajectory.gains(t, theta0, normalisation=normalisation)
    else:
        phi = trajectory(t) if callable(trajectory) else trajectory
        phi = np.asarray(phi, dtype=float)
        if phi.shape not in ((), t.shape):
            raise ConfigError(f"trajectory must give one azimuth per sample ({t.size}), got "
                              f"shape {phi.shape}")
        g_l, g_r = tangent_law_gains(np.broadcast_to(phi, t.shape), theta0,
                                     normalisation=normalisation)
    return np.column_stack([g_l * x, g_r * x])


# --- level -----------------------------------------------------------------------------------


def _reference_rms(signal: np.ndarray, channels: str) -> float:
    x = np.asarray(signal, dtype=float)
    if x.ndim == 1:
        return float(np.sqrt(np.mean(x**2)))
    if x.ndim != 2:
        raise ConfigError(f"signal must be (n,) or (n, channels), got shape {x.shape}")
    if channels == "sum":
        return float(np.sqrt(np.mean(np.sum(x, axis=1) ** 2)))
    if channels == "loudest":
        return float(np.max(np.sqrt(np.mean(x**2, axis=0))))
    raise ConfigError(f"channels must be 'sum' or 'loudest', got {channels!r}")


def level_db_spl(signal, calibration_db_spl: float, *, channels: str = "sum") -> float:
    """Sound pressure level a signal produces on a calibrated rig, dB SPL.

    ``L = calibration + 20 log10(rms / FULL_SCALE_RMS)``.

    Parameters
    ----------
    signal : array_like, shape (n,) or (n, channels)
        Samples in full-scale units.
    calibration_db_spl : float
        dB SPL measured at the listening position for a full-scale sine (0 dBFS) on this rig.
    channels : {"sum", "loudest"}
        For multichannel signals: the level of the channels' sum (loudspeakers adding at the
        listener; what ``g_l + g_r = 1`` keeps constant) or of the loudest channel (headphones).
    """
    rms = _reference_rms(signal, channels)
    if rms <= 0:
        return -math.inf
    return calibration_db_spl + 20 * math.log10(rms / FULL_SCALE_RMS)


def set_spl(signal, db_spl: float, calibration_db_spl: float, *,
            channels: str = "sum") -> np.ndarray:
    """Scale a signal so that the rig plays it at ``db_spl`` dB SPL (60 in the protocols).

    Parameters
    ----------
    signal : array_like, shape (n,) or (n, channels)
        Samples in full-scale units.
    db_spl : float
        Target level, dB SPL (re 20 uPa) at the listening position.
    calibration_db_spl : float
        dB SPL measured at the listening position for a full-scale sine on this rig (the
        calibration constant).
    channels : {"sum", "loudest"}
        How a multichannel level is defined (see :func:`level_db_spl`).

    Returns
    -------
    ndarray
        The scaled signal.

    Raises
    ------
    ConfigError
        If the signal is silent or the scaled signal would clip (a peak above full scale),
        with the highest level this signal can be played at on this rig.

    Examples
    --------
    >>> x = broadband_noise(1.0, 8000, seed=0)
    >>> y = set_spl(x, 60.0, calibration_db_spl=100.0)
    >>> round(level_db_spl(y, 100.0), 9)
    60.0
    """
    check_range("db_spl", db_spl, low=-50, high=200)
    check_range("calibration_db_spl", calibration_db_spl, low=0, high=200)
    x = np.asarray(signal, dtype=float)
    rms = _reference_rms(x, channels)
    if rms <= 0:
        raise ConfigError("cannot set the level of a silent signal")
    scale = FULL_SCALE_RMS * 10 ** ((db_spl - calibration_db_spl) / 20) / rms
    peak = float(np.max(np.abs(x))) * scale
    if peak > 1.0:
        highest = db_spl - 20 * math.log10(peak)
        raise ConfigError(f"db_spl {db_spl:g} would clip (peak {peak:.3g} x full scale); this "
                          f"signal plays at most {highest:.1f} dB SPL with calibration_db_spl "
                          f"{calibration_db_spl:g}: turn the amplifier up and re-calibrate")
    return x * scale


# --- binaural --------------------------------------------------------------------------------


def binaural_motion(signal, trajectory: Trajectory | Callable, fs: float, *,
                    method: str | HRIRSet = "spherical-head",
                    distance_m: float | None = None) -> np.ndarray:
    """Render a mono source moving along a trajectory directly to the two ears (headphones).

    The trajectory's azimuth is used as the source azimuth in the horizontal plane, through
    :func:`impep.stimuli.spatial.render_binaural` (spherical-head ITD/ILD or HRIR convolution).

    Parameters
    ----------
    signal : array_like, shape (n,)
    trajectory : Trajectory or callable
        Path (a callable returns the azimuth in rad for times in s).
    fs : float
    method : "spherical-head" or HRIRSet
    distance_m : float or None
        Source distance, m (None: reference distance, no propagation delay).

    Returns
    -------
    ndarray, shape (n, 2)
        Ear signals (left, right).
    """
    theta = trajectory.azimuth if isinstance(trajectory, Trajectory) else trajectory
    return render_binaural(signal, fs, theta, 0.0, distance_m, method=method)


def virtual_loudspeakers(stereo, fs: float, theta0: float = THESIS_THETA0, *,
                         method: str | HRIRSet = "spherical-head",
                         distance_m: float | None = THESIS_LOUDSPEAKER_DISTANCE_M) -> np.ndarray:
    """Ear signals of a listener facing the two loudspeakers (free field, no room).

    The left loudspeaker feed is rendered from azimuth ``+theta0``, the right one from
    ``-theta0``, and the two are summed at each ear: headphone playback of the thesis rig, or
    the input of a binaural model of how the panned sound is heard.

    Parameters
    ----------
    stereo : array_like, shape (n, 2)
        Loudspeaker feeds (left, right), e.g. from :func:`panned_motion`.
    fs : float
    theta0 : float
        Loudspeaker half-angle, rad.
    method : "spherical-head" or HRIRSet
    distance_m : float or None
        Loudspeaker distance, m (0.456 in the thesis).

    Returns
    -------
    ndarray, shape (n, 2)
        Ear signals (left, right).
    """
    x = np.asarray(stereo, dtype=float)
    if x.ndim != 2 or x.shape[1] != 2:
        raise ConfigError(f"stereo must have shape (n, 2), got {x.shape}")
    left = render_binaural(x[:, 0], fs, theta0, 0.0, distance_m, method=method)
    right = render_binaural(x[:, 1], fs, -theta0, 0.0, distance_m, method=method)
    return left + right


# --- a whole trial's sound -------------------------------------------------------------------


@dataclass(frozen=True)
class PannedNoiseParams:
    """The auditory stimulus of sec. 3.2.2: 30 s of panned mono broadband noise.

    Parameters
    ----------
    motion : str
        A :class:`Trajectory` motion (``alternating-lr``, ``alternating-rl``, ``lr``, ``rl``,
        ``static``).
    speed_deg_s, segment_s, centre_deg
        As in :class:`Trajectory`.
    duration_s : float
        Duration, s (30).
    level_db_spl : float
        Level at the listening position, dB SPL (60, "around 60 dB SPL at listening distance").
    calibration_db_spl : float or None
        The rig's dB SPL for a full-scale sine. None: uncalibrated; the noise is left at
        ``rms`` and the trial records that its level was not set.
    loudspeaker_separation_cm, listening_distance_cm : float
        Rig geometry (56 and 36 cm): ``theta0 = atan(separation / 2 / distance)``.
    sample_rate_hz : int
        Sampling rate (44100).
    noise : {"white", "pink"}
    band_hz : (float, float) or None
        Noise pass band, Hz.
    normalisation : {"sum", "power"}
        Tangent-law normalisation (sum in the thesis).
    rms : float
        Noise RMS before the level is set (full-scale units).
    ramp_s : float
        Onset/offset raised-cosine ramps, s (10 ms, against clicks).
    """

    motion: str = "alternating-lr"
    speed_deg_s: float = 2.0
    segment_s: float | None = None
    centre_deg: float = 0.0
    duration_s: float = 30.0
    level_db_spl: float = 60.0
    calibration_db_spl: float | None = None
    loudspeaker_separation_cm: float = 56.0
    listening_distance_cm: float = 36.0
    sample_rate_hz: int = 44100
    noise: str = "white"
    band_hz: tuple[float, float] | None = None
    normalisation: str = "sum"
    rms: float = 0.1
    ramp_s: float = 0.01

    def __post_init__(self) -> None:
        self.trajectory()                     # validates motion, speed, segment, duration
        check_range("level_db_spl", self.level_db_spl, low=-50, high=130)
        if self.calibration_db_spl is not None:
            check_range("calibration_db_spl", self.calibration_db_spl, low=0, high=200)
        check_range("sample_rate_hz", self.sample_rate_hz, low=1000, high=768_000)
        if int(self.sample_rate_hz) != self.sample_rate_hz:
            raise ConfigError(f"sample_rate_hz must be an integer, got {self.sample_rate_hz!r}")
        if self.noise not in ("white", "pink"):
            raise ConfigError(f"noise must be 'white' or 'pink', got {self.noise!r}")
        if self.normalisation not in ("sum", "power"):
            raise ConfigError(f"normalisation must be 'sum' or 'power', got "
                              f"{self.normalisation!r}")
        check_range("rms", self.rms, low=0, low_inclusive=False, high=1)
        check_range("ramp_s", self.ramp_s, low=0, high=self.duration_s / 2)
        low, high = self.trajectory().extent_deg
        limit = math.degrees(self.theta0)
        if max(abs(low), abs(high)) > limit:
            raise ConfigError(f"the trajectory reaches {low:g} .. {high:g} deg but the "
                              f"loudspeakers are at +-{limit:.4g} deg (theta0): reduce "
                              "speed_deg_s or segment_s")

    @property
    def theta0(self) -> float:
        """Loudspeaker half-angle, rad."""
        return loudspeaker_half_angle(self.loudspeaker_separation_cm, self.listening_distance_cm)

    def trajectory(self) -> Trajectory:
        """The source path."""
        return Trajectory(self.motion, speed_deg_s=self.speed_deg_s, segment_s=self.segment_s,
                          centre_deg=self.centre_deg, duration_s=self.duration_s)

    def replace(self, **changes) -> PannedNoiseParams:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def ild_db(self, times_s) -> np.ndarray:
        """The interaural level difference the panning implies, ``20 log10(g_l / g_r)``, dB.

        The one place impep computes the ILD of eq. 3.1: the gains of
        :meth:`Trajectory.gains` (tangent law with this stimulus's normalisation, restart
        crossfades included) at ``times_s``. The runner hands it to simulated observers, and
        the analysis rebuilds it from the recorded rows with this same method.

        Parameters
        ----------
        times_s : array_like
            Times from stimulus onset, s.

        Returns
        -------
        ndarray
            ILD in dB, positive when the source is to the left (g_l > g_r).

        Examples
        --------
        >>> params = PannedNoiseParams(motion="static")  # a source at the midline
        >>> params.ild_db([0.0, 15.0]).tolist()
        [0.0, 0.0]
        >>> bool(PannedNoiseParams(motion="lr").ild_db([0.5])[0] > 0)  # starts to the left
        True
        """
        g_l, g_r = self.trajectory().gains(np.asarray(times_s, dtype=float), self.theta0,
                                           normalisation=self.normalisation)
        return 20.0 * np.log10(np.asarray(g_l) / np.asarray(g_r))


@dataclass(frozen=True, eq=False)
class AudioTrial:
    """A rendered trial sound and how it was made.

    Attributes
    ----------
    signal : ndarray, shape (n, 2)
        Loudspeaker feeds (or ear signals when ``rendering`` is binaural), columns (left, right).
    fs : int
    seed : int
        The noise seed (written into every output).
    params : PannedNoiseParams
    rendering : str
        ``"loudspeakers"``, ``"binaural-spherical-head"`` or ``"binaural-hrir"``.
    level_db_spl : float or None
        The level set, or None when the rig is uncalibrated.
    """

    signal: np.ndarray
    fs: int
    seed: int
    params: PannedNoiseParams
    rendering: str
    level_db_spl: float | None

    def metadata(self) -> dict:
        """JSON-ready description (parameters, seed, level, rendering)."""
        return {"seed": self.seed, "fs": self.fs, "rendering": self.rendering,
                "level_db_spl": self.level_db_spl, "n_samples": int(self.signal.shape[0]),
                "params": dataclasses.asdict(self.params)}


def panned_noise(params: PannedNoiseParams, seed: int, *, binaural: bool = False,
                 hrirs: HRIRSet | None = None) -> AudioTrial:
    """Build a trial's sound: noise -> tangent-law panning -> level (-> binaural).

    Parameters
    ----------
    params : PannedNoiseParams
    seed : int
        Noise seed (>= 0); recorded in the result.
    binaural : bool
        Render for headphones: the two loudspeaker feeds are heard through the spherical head
        (or ``hrirs``) from +-theta0 (:func:`virtual_loudspeakers`); the level is then that of
        the loudest ear.
    hrirs : HRIRSet or None
        Measured HRIRs for the binaural rendering (implies ``binaural``).

    Returns
    -------
    AudioTrial

    Examples
    --------
    >>> trial = panned_noise(PannedNoiseParams(duration_s=2.0, sample_rate_hz=8000,
    ...                                        calibration_db_spl=95.0), seed=3)
    >>> trial.signal.shape, round(level_db_spl(trial.signal, 95.0), 6), trial.seed
    ((16000, 2), 60.0, 3)
    """
    if int(seed) != seed or seed < 0:
        raise ConfigError(f"seed must be an integer >= 0, got {seed!r}")
    fs = int(params.sample_rate_hz)
    noise = broadband_noise(params.duration_s, fs, int(seed), color=params.noise,
                            band_hz=params.band_hz, rms=params.rms, ramp_s=params.ramp_s)
    stereo = panned_motion(noise, params.trajectory(), params.theta0, fs,
                           normalisation=params.normalisation)
    rendering, channels = "loudspeakers", "sum"
    if binaural or hrirs is not None:
        method = hrirs if hrirs is not None else "spherical-head"
        distance = math.hypot(params.loudspeaker_separation_cm / 2,
                              params.listening_distance_cm) / 100
        stereo = virtual_loudspeakers(stereo, fs, params.theta0, method=method,
                                      distance_m=distance)
        rendering = "binaural-hrir" if hrirs is not None else "binaural-spherical-head"
        channels = "loudest"
    level = None
    if params.calibration_db_spl is not None:
        stereo = set_spl(stereo, params.level_db_spl, params.calibration_db_spl,
                         channels=channels)
        level = params.level_db_spl
    return AudioTrial(stereo, fs, int(seed), params, rendering, level)


# --- files -----------------------------------------------------------------------------------


def write_wav(path: str | Path, signal, fs: int, *, sample_format: str = "int16",
              metadata: dict | None = None) -> Path:
    """Write a WAV file (scipy.io.wavfile), refusing to clip.

    Parameters
    ----------
    path : str or Path
    signal : array_like, shape (n,) or (n, channels)
        Samples in full-scale units, within [-1, 1].
    fs : int
        Sampling rate, Hz.
    sample_format : {"int16", "int32", "float32"}
        PCM 16 or 32 bit, or IEEE float.
    metadata : dict or None
        Written beside the WAV as ``<path>.json`` (the seed and parameters of the sound).

    Returns
    -------
    Path

    Raises
    ------
    ConfigError
        If a sample is outside [-1, 1] or the format is unknown.
    """
    import scipy.io.wavfile

    x = np.asarray(signal, dtype=float)
    if x.ndim not in (1, 2) or x.size == 0:
        raise ConfigError(f"signal must be (n,) or (n, channels), got shape {x.shape}")
    peak = float(np.max(np.abs(x)))
    if not np.isfinite(peak) or peak > 1.0:
        raise ConfigError(f"signal would clip: peak {peak:.4g} > 1 (full scale); lower the level")
    if sample_format == "int16":
        data = np.round(x * 32767).astype(np.int16)
    elif sample_format == "int32":
        data = np.round(x * 2147483647).astype(np.int32)
    elif sample_format == "float32":
        data = x.astype(np.float32)
    else:
        raise ConfigError(f"sample_format must be 'int16', 'int32' or 'float32', got "
                          f"{sample_format!r}")
    check_range("fs", fs, low=1)
    path = Path(path)
    scipy.io.wavfile.write(path, int(fs), data)
    if metadata is not None:
        path.with_suffix(path.suffix + ".json").write_text(
            json.dumps(metadata, indent=2, default=str) + "\n")
    return path


def read_wav(path: str | Path) -> tuple[np.ndarray, int]:
    """Read a WAV file as float samples in full-scale units and its sampling rate.

    Raises
    ------
    DataError
        If the file is missing or not a readable WAV.
    """
    import scipy.io.wavfile

    path = Path(path)
    try:
        fs, data = scipy.io.wavfile.read(path)
    except (OSError, ValueError) as exc:
        raise DataError(f"cannot read WAV file: {exc}", path=str(path)) from None
    if data.dtype == np.int16:
        x = data / 32767.0
    elif data.dtype == np.int32:
        x = data / 2147483647.0
    elif data.dtype == np.uint8:
        x = (data.astype(float) - 128) / 127.0
    else:
        x = data.astype(float)
    return x, int(fs)


# --- presets ---------------------------------------------------------------------------------

_AUDIO_PRESETS: dict[str, PannedNoiseParams] = {
    "alternating-left-to-right": PannedNoiseParams("alternating-lr"),
    "alternating-right-to-left": PannedNoiseParams("alternating-rl"),
    "one-direction-left-to-right": PannedNoiseParams("lr"),
    "one-direction-right-to-left": PannedNoiseParams("rl"),
    "static-centre": PannedNoiseParams("static"),
}


def audio_preset_names() -> list[str]:
    """Names of the auditory presets: the two mirrored alternating conditions (first context
    experiment), the two one-direction conditions (second context experiment) and a static
    centred source."""
    return sorted(_AUDIO_PRESETS)


def audio_preset(name: str) -> PannedNoiseParams:
    """The parameters of a named auditory preset.

    Raises
    ------
    ConfigError
        If the name is unknown.
    """
    try:
        return _AUDIO_PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown audio preset {name!r}; available: "
                          f"{audio_preset_names()}") from None
