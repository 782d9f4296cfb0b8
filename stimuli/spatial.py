"""Spatial hearing: spherical-head ITD/ILD, HRIR sets (SOFA) and binaural rendering.

The models shared by the panned-audio stimuli (:mod:`impep.stimuli.audio`), the virtual rooms
(:mod:`impep.stimuli.vr`) and binaural calibration. Thesis sec. 2.2.2 ("audition") describes the
cues:
the interaural time difference (ITD), nearly independent of frequency and the main cue below
~1.5 kHz, and the interaural level difference (ILD) from the head's acoustic shadow, which grows
with frequency. Here both come from a rigid spherical head:

* ITD: Woodworth's far-field formula ``tau = (a / c) (alpha + sin alpha)`` for the lateral angle
  ``alpha`` (Woodworth & Schlosberg 1954); the per-ear delays are Brown & Duda's (1998) eq. 2.
* ILD: Brown & Duda's (1998) one-pole/one-zero head-shadow filter per ear,
  ``H(w, theta_inc) = (1 + j alpha(theta_inc) w / (2 w0)) / (1 + j w / (2 w0))`` with
  ``w0 = c / a`` and ``alpha(theta_inc) = (1 + alpha_min / 2) + (1 - alpha_min / 2)
  cos(theta_inc / theta_min * 180 deg)``, ``alpha_min = 0.1``, ``theta_min = 150 deg``.

Conventions (egocentric frame of :mod:`impep.models.frames`: X left, Y up, Z forward; azimuth
``theta`` positive to the LEFT, elevation ``phi`` positive up, radians):

* the left ear is on the +X axis, the right ear on -X (ears at azimuth +-90 deg);
* the lateral angle is ``alpha = asin(cos(phi) sin(theta))``, positive to the left, so a
  spherical head has the cones of confusion of thesis sec. 2.2.2 (front and back mirror images
  give the same cues; elevation acts only through ``alpha``; there are no pinna cues);
* **ITD = t_right - t_left**, positive when the LEFT ear leads (source on the left);
* **ILD = L_left - L_right** in dB, positive when the left ear is louder;
* binaural signals are arrays of shape ``(n_samples, 2)``, columns (left, right), as written
  to a stereo WAV file.

Examples
--------
>>> import numpy as np
>>> round(float(woodworth_itd(np.pi / 2)) * 1e6, 1)   # source at the left ear, microseconds
655.8
>>> float(woodworth_itd(0.0)), float(woodworth_itd(-np.pi / 6)) < 0
(0.0, True)
>>> fs = 48_000
>>> noise = np.random.default_rng(0).standard_normal(fs // 10)
>>> out = render_binaural(noise, fs, np.radians(45.0))
>>> out.shape, bool(np.std(out[:, 0]) > np.std(out[:, 1]))   # left ear louder
((4800, 2), True)
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.special

from impep.models.errors import ConfigError, DataError, check_range

__all__ = [
    "SPEED_OF_SOUND_M_S",
    "HEAD_RADIUS_M",
    "lateral_angle",
    "woodworth_itd",
    "ear_delays",
    "head_shadow_alpha",
    "head_shadow_response",
    "spherical_head_ild",
    "fractional_delay",
    "HRIRSet",
    "render_binaural",
]

SPEED_OF_SOUND_M_S = 343.0
"""Speed of sound in air at about 20 degC, m/s."""

HEAD_RADIUS_M = 0.0875
"""Default spherical-head radius, m (the usual 8.75 cm adult head)."""

_ALPHA_MIN = 0.1
_THETA_MIN = np.radians(150.0)
_SINC_HALF_WIDTH = 16  # taps on each side of the windowed-sinc fractional-delay kernel
_KAISER_BETA = 8.0
_FARROW_ORDER = 9

Direction = float | np.ndarray | Callable[[np.ndarray], Any]


# ---------------------------------------------------------------------------------------------
# cues of the spherical head


def lateral_angle(theta, phi=0.0) -> np.ndarray:
    """Lateral angle of a direction: its angle from the median plane, positive to the left.

    Parameters
    ----------
    theta, phi : array_like
        Azimuth (positive to the left) and elevation, radians; broadcast together.

    Returns
    -------
    ndarray
        ``asin(cos(phi) sin(theta))`` in ``[-pi/2, pi/2]`` radians. Front/back mirror
        directions (``theta`` and ``pi - theta``) have the same lateral angle.

    Examples
    --------
    >>> import numpy as np
    >>> round(float(np.degrees(lateral_angle(np.radians(150.0)))), 9)   # behind-left: 30 lateral
    30.0
    """
    theta, phi = np.asarray(theta, dtype=float), np.asarray(phi, dtype=float)
    return np.arcsin(np.clip(np.cos(phi) * np.sin(theta), -1.0, 1.0))


def woodworth_itd(theta, phi=0.0, *, head_radius_m: float = HEAD_RADIUS_M,
                  speed_of_sound_m_s: float = SPEED_OF_SOUND_M_S) -> np.ndarray:
    """Far-field ITD of a rigid spherical head (Woodworth's formula), seconds.

    ``tau = (a / c) (alpha + sin(alpha))`` with ``alpha`` the :func:`lateral_angle`.

    Parameters
    ----------
    theta, phi : array_like
        Source azimuth (positive to the left) and elevation, radians; broadcast together.
    head_radius_m : float
        Head radius ``a``, metres (default 0.0875).
    speed_of_sound_m_s : float
        ``c``, m/s (default 343).

    Returns
    -------
    ndarray
        ``t_right - t_left`` in seconds: positive when the left ear leads (source on the
        left), at most ``(a / c)(pi / 2 + 1)`` (0.656 ms for the default head).

    References
    ----------
    Thesis sec. 2.2.2 (ITD as the low-frequency cue); R. S. Woodworth and H. Schlosberg,
    *Experimental Psychology* (1954); C. P. Brown and R. O. Duda, "A structural model for
    binaural sound synthesis", IEEE Trans. Speech Audio Process. 6(5), 1998, eq. 2.

    Examples
    --------
    >>> import numpy as np
    >>> itd = woodworth_itd(np.radians([90.0, 30.0, 0.0, -30.0]))
    >>> np.round(itd * 1e6, 1).tolist()
    [655.8, 261.1, 0.0, -261.1]
    """
    _check_head(head_radius_m, speed_of_sound_m_s)
    alpha = lateral_angle(theta, phi)
    return head_radius_m / speed_of_sound_m_s * (alpha + np.sin(alpha))


def ear_delays(theta, phi=0.0, *, head_radius_m: float = HEAD_RADIUS_M,
               speed_of_sound_m_s: float = SPEED_OF_SOUND_M_S) -> tuple[np.ndarray, np.ndarray]:
    """Arrival time at each ear relative to the head centre (Brown & Duda 1998, eq. 2), s.

    For an ear at angle of incidence ``theta_inc`` from the source direction,
    ``T = -(a/c) cos(theta_inc)`` when ``theta_inc < pi/2`` (the ear faces the source) and
    ``T = (a/c)(theta_inc - pi/2)`` otherwise (the wave travels round the head). The left ear
    (+X) has ``theta_inc = pi/2 - alpha``, the right ear ``pi/2 + alpha``.

    Parameters
    ----------
    theta, phi : array_like
        Source direction, radians.
    head_radius_m, speed_of_sound_m_s : float
        As in :func:`woodworth_itd`.

    Returns
    -------
    t_left, t_right : ndarray
        Seconds, in ``[-a/c, (a/c) pi/2]``; ``t_right - t_left`` equals :func:`woodworth_itd`.

    Examples
    --------
    >>> import numpy as np
    >>> t_left, t_right = ear_delays(np.radians(40.0))
    >>> bool(np.isclose(t_right - t_left, woodworth_itd(np.radians(40.0))))
    True
    """
    _check_head(head_radius_m, speed_of_sound_m_s)
    alpha = lateral_angle(theta, phi)
    scale = head_radius_m / speed_of_sound_m_s

    def one_ear(incidence):
        return np.where(incidence < np.pi / 2, -scale * np.cos(incidence),
                        scale * (incidence - np.pi / 2))

    return one_ear(np.pi / 2 - alpha), one_ear(np.pi / 2 + alpha)


def head_shadow_alpha(incidence) -> np.ndarray:
    """High-frequency gain ``alpha(theta_inc)`` of Brown & Duda's head-shadow filter.

    ``alpha = (1 + alpha_min/2) + (1 - alpha_min/2) cos(theta_inc / theta_min * pi)`` with
    ``alpha_min = 0.1`` and ``theta_min = 150 deg``: 2 (+6 dB) facing the source, 0.1 (-20 dB)
    at 150 deg, and back up to 0.28 directly behind the ear (the "bright spot").

    Parameters
    ----------
    incidence : array_like
        Angle between the ear's axis and the source direction, radians in ``[0, pi]``.

    Returns
    -------
    ndarray
        The gain ``alpha``, dimensionless (the filter's gain as frequency goes to infinity).

    Examples
    --------
    >>> import numpy as np
    >>> np.round(head_shadow_alpha(np.radians([0.0, 90.0, 150.0])), 4).tolist()
    [2.0, 0.7564, 0.1]
    """
    incidence = np.asarray(incidence, dtype=float)
    return (1 + _ALPHA_MIN / 2) + (1 - _ALPHA_MIN / 2) * np.cos(incidence / _THETA_MIN * np.pi)


def head_shadow_response(frequency_hz, incidence, *, head_radius_m: float = HEAD_RADIUS_M,
                         speed_of_sound_m_s: float = SPEED_OF_SOUND_M_S) -> np.ndarray:
    """Complex frequency response of the head-shadow filter of one ear (analogue form).

    ``H = (1 + j alpha w / (2 w0)) / (1 + j w / (2 w0))``, ``w = 2 pi f``, ``w0 = c / a``.

    Parameters
    ----------
    frequency_hz : array_like
        Frequencies, Hz; broadcast with ``incidence``.
    incidence : array_like
        Angle of incidence at that ear, radians (see :func:`head_shadow_alpha`).
    head_radius_m, speed_of_sound_m_s : float
        Head radius (m) and speed of sound (m/s).

    Returns
    -------
    ndarray of complex
        ``H(f)``; ``|H| -> 1`` at low and ``-> alpha`` at high frequencies.

    References
    ----------
    Brown & Duda (1998), eq. 3.
    """
    _check_head(head_radius_m, speed_of_sound_m_s)
    w = 2 * np.pi * np.asarray(frequency_hz, dtype=float)
    w0 = speed_of_sound_m_s / head_radius_m
    alpha = head_shadow_alpha(incidence)
    return (1 + 1j * alpha * w / (2 * w0)) / (1 + 1j * w / (2 * w0))


def spherical_head_ild(theta, phi=0.0, frequency_hz=4000.0, *,
                       head_radius_m: float = HEAD_RADIUS_M,
                       speed_of_sound_m_s: float = SPEED_OF_SOUND_M_S) -> np.ndarray:
    """Frequency-dependent ILD of the spherical head, ``L_left - L_right`` in dB.

    Parameters
    ----------
    theta, phi : array_like
        Source azimuth (positive left) and elevation, radians.
    frequency_hz : array_like
        Frequencies, Hz; broadcast with the direction (use ``f[:, None]`` against
        ``theta[None, :]`` for a table).
    head_radius_m, speed_of_sound_m_s : float
        Head radius (m) and speed of sound (m/s).

    Returns
    -------
    ndarray
        dB, positive when the left ear is louder; odd in ``theta`` (left-right antisymmetry of
        thesis sec. 4.2.2), near 0 dB below ~300 Hz, growing to about 17 dB at the highest
        frequencies for a source at the left ear.

    References
    ----------
    Thesis sec. 2.2.2 (ILD from the head shadow, larger at high frequencies); Brown & Duda
    (1998), eq. 3.

    Examples
    --------
    >>> import numpy as np
    >>> ild = spherical_head_ild(np.pi / 2, 0.0, np.array([100.0, 1000.0, 10000.0]))
    >>> np.round(ild, 1).tolist()
    [0.1, 5.3, 16.3]
    """
    alpha = lateral_angle(theta, phi)
    left = head_shadow_response(frequency_hz, np.pi / 2 - alpha, head_radius_m=head_radius_m,
                                speed_of_sound_m_s=speed_of_sound_m_s)
    right = head_shadow_response(frequency_hz, np.pi / 2 + alpha, head_radius_m=head_radius_m,
                                 speed_of_sound_m_s=speed_of_sound_m_s)
    return 20 * np.log10(np.abs(left) / np.abs(right))


# ---------------------------------------------------------------------------------------------
# signal processing primitives


def fractional_delay(signal, delay_samples) -> np.ndarray:
    """Delay a signal by a constant or per-sample, fractional number of samples.

    ``y[n] = x(n - D[n])``, with ``x`` between samples reconstructed by a Kaiser-windowed sinc
    (32 taps, beta 8, normalised to unit DC gain; flat to within 0.1 dB up to 0.4 fs). A
    smoothly varying ``D`` gives a smoothly varying delay (Doppler shift, moving ITD) without
    zipper noise; samples before the start and after the end of ``x`` are silence.

    The kernel's taps are degree-9 polynomials of the fractional delay (a Farrow structure,
    fitted to the exact kernel to 4e-9), so the whole signal is filtered by 10 fixed FIR
    filters and each output sample is one polynomial evaluation: ~30x faster than forming a
    kernel per sample. Written by hand because neither NumPy nor SciPy has a time-varying
    fractional delay.

    Parameters
    ----------
    signal : array_like, shape (n,)
        Input samples.
    delay_samples : float or array_like, shape (n,)
        Delay in samples (may be negative, i.e. an advance), constant or one per output sample.

    Returns
    -------
    ndarray, shape (n,)
        The delayed signal, float64.

    References
    ----------
    C. W. Farrow, "A continuously variable digital delay element", Proc. IEEE ISCAS 1988;
    T. I. Laakso et al., "Splitting the unit delay", IEEE Signal Process. Mag. 13(1), 1996.

    Examples
    --------
    >>> import numpy as np
    >>> x = np.zeros(64); x[10] = 1.0
    >>> int(np.argmax(fractional_delay(x, 5.0)))
    15
    """
    x = np.asarray(signal, dtype=float)
    if x.ndim != 1:
        raise ConfigError(f"signal must be one-dimensional, got shape {x.shape}")
    n = x.size
    delay = np.broadcast_to(np.asarray(delay_samples, dtype=float), (n,))
    if not np.all(np.isfinite(delay)):
        raise ConfigError("delay_samples must be finite")
    if n == 0:
        return x.copy()
    h = _SINC_HALF_WIDTH
    coefficients = _farrow_coefficients()  # (order + 1, 2 h); tap t is offset t - h + 1
    position = np.arange(n) - delay
    base = np.floor(position)
    u = 2.0 * (position - base) - 1.0              # fractional part mapped to [-1, 1]
    # F_p[i] = sum_t c[p, t] x[i - h + 1 + t]: the full convolution of the zero-padded signal
    # with the reversed taps, read at row i + 3 h; rows outside it are silence
    padded = np.concatenate([np.zeros(2 * h), x, np.zeros(2 * h)])
    row = base + 3 * h
    length = padded.size + 2 * h - 1
    valid = (row >= 0) & (row < length)
    rows = np.where(valid, row, 0).astype(np.int64)
    out = np.zeros(n)
    for c in coefficients[::-1]:                   # Horner's scheme in u
        out = out * u + np.convolve(padded, c[::-1], mode="full")[rows]
    return np.where(valid, out, 0.0)


@functools.cache
def _farrow_coefficients() -> np.ndarray:
    """Polynomial (in ``u = 2 frac - 1``) coefficients of each tap of the windowed sinc."""
    h = _SINC_HALF_WIDTH
    offsets = np.arange(-h + 1, h + 1)
    frac = np.linspace(0.0, 1.0, 1025)
    distance = offsets[None, :] - frac[:, None]
    kernel = np.sinc(distance) * scipy.special.i0(
        _KAISER_BETA * np.sqrt(np.clip(1 - (distance / h) ** 2, 0.0, 1.0)))
    kernel /= kernel.sum(axis=1, keepdims=True)
    vander = np.vander(2 * frac - 1, _FARROW_ORDER + 1, increasing=True)
    coefficients, *_ = np.linalg.lstsq(vander, kernel, rcond=None)
    coefficients.setflags(write=False)
    return coefficients


def _shadow_filter(signal: np.ndarray, alpha, fs: float, head_radius_m: float,
                   speed_of_sound_m_s: float) -> np.ndarray:
    """Brown & Duda's head-shadow filter with a constant or per-sample ``alpha``.

    Bilinear transform of ``H(s) = (2 w0 + alpha s) / (2 w0 + s)``: with ``K = 2 fs`` the
    numerator is ``2 w0 (x[n] + x[n-1]) + alpha[n] K (x[n] - x[n-1])`` and the denominator
    ``(2 w0 + K) + (2 w0 - K) z^-1`` does not depend on ``alpha``, so a time-varying ``alpha``
    only changes the FIR part: exact, vectorised, and free of coefficient-switching clicks.
    """
    w0 = speed_of_sound_m_s / head_radius_m
    k = 2.0 * fs
    previous = np.concatenate([[0.0], signal[:-1]])
    drive = 2 * w0 * (signal + previous) + np.asarray(alpha) * k * (signal - previous)
    from scipy.signal import lfilter  # scipy.signal costs ~1 s at import: load on use

    return lfilter([1.0], [2 * w0 + k, 2 * w0 - k], drive)


# ---------------------------------------------------------------------------------------------
# HRIR sets


@dataclass(frozen=True, eq=False)
class HRIRSet:
    """Head-related impulse responses measured (or modelled) on a set of directions.

    Parameters
    ----------
    directions : ndarray, shape (m, 2)
        ``(theta, phi)`` of each measurement, radians, in the egocentric frame (azimuth
        positive to the left, elevation positive up).
    left, right : ndarray, shape (m, n_taps)
        Impulse responses at the left and right ear for each direction.
    fs : float
        Sampling rate, Hz.
    distance_m : float
        Source distance of the measurements, metres (the reference distance for level).

    Notes
    -----
    SOFA files (AES69, convention ``SimpleFreeFieldHRIR``) store ``SourcePosition`` as
    (azimuth, elevation, distance) in degrees and metres with azimuth counter-clockwise from
    the front, i.e. positive to the left, as here; receiver 0 is the left ear (+y in SOFA).
    Cartesian SOFA positions (x front, y left, z up) are converted too.

    Examples
    --------
    >>> import numpy as np
    >>> grid = np.radians([[t, 0.0] for t in range(-180, 180, 10)])
    >>> hrirs = HRIRSet.spherical_head(48_000, grid, n_taps=128)
    >>> hrirs.n_directions, hrirs.n_taps
    (36, 128)
    >>> int(hrirs.nearest(np.radians(42.0), 0.0))   # the 40 deg measurement
    22
    """

    directions: np.ndarray
    left: np.ndarray
    right: np.ndarray
    fs: float
    distance_m: float = 1.0

    def __post_init__(self) -> None:
        directions = np.array(self.directions, dtype=float)
        left = np.array(self.left, dtype=float)
        right = np.array(self.right, dtype=float)
        if directions.ndim != 2 or directions.shape[1] != 2 or directions.shape[0] < 1:
            raise ConfigError(f"directions must have shape (m, 2) with m >= 1 (theta, phi in "
                              f"radians), got {directions.shape}")
        m = directions.shape[0]
        for name, ir in (("left", left), ("right", right)):
            if ir.ndim != 2 or ir.shape[0] != m or ir.shape[1] < 1:
                raise ConfigError(f"{name} must have shape ({m}, n_taps), got {ir.shape}")
        if left.shape != right.shape:
            raise ConfigError(f"left and right must have the same shape, got {left.shape} "
                              f"and {right.shape}")
        for name, array in (("directions", directions), ("left", left), ("right", right)):
            if not np.all(np.isfinite(array)):
                raise ConfigError(f"{name} must be finite")
        if np.any(np.abs(directions[:, 1]) > np.pi / 2 + 1e-9):
            raise ConfigError("directions[:, 1] (elevation) must be within [-pi/2, pi/2] rad")
        check_range("fs", self.fs, low=0, low_inclusive=False)
        check_range("distance_m", self.distance_m, low=0, low_inclusive=False)
        for name, array in (("directions", directions), ("left", left), ("right", right)):
            array.setflags(write=False)
            object.__setattr__(self, name, array)
        object.__setattr__(self, "fs", float(self.fs))
        object.__setattr__(self, "distance_m", float(self.distance_m))

    @property
    def n_directions(self) -> int:
        """Number of measured directions ``m``."""
        return int(self.directions.shape[0])

    @property
    def n_taps(self) -> int:
        """Length of each impulse response, samples."""
        return int(self.left.shape[1])

    @property
    def unit_vectors(self) -> np.ndarray:
        """Measurement directions as unit vectors (X left, Y up, Z forward), shape (m, 3)."""
        return _unit_vectors(self.directions[:, 0], self.directions[:, 1])

    @classmethod
    def spherical_head(cls, fs: float, directions, *, n_taps: int = 256,
                       head_radius_m: float = HEAD_RADIUS_M,
                       speed_of_sound_m_s: float = SPEED_OF_SOUND_M_S,
                       distance_m: float = 1.0) -> HRIRSet:
        """A synthetic set from the spherical head (Woodworth ITD + Brown-Duda shadow).

        Each response is a unit impulse delayed by ``16 + (a/c + T_ear) fs`` samples (16 for
        the windowed-sinc kernel's pre-ringing, ``a/c`` so that the nearest ear is causal)
        and filtered by the ear's head-shadow filter. For tests and for users without a
        measured set; it has no pinna, torso or room.

        Parameters
        ----------
        fs : float
            Sampling rate, Hz.
        directions : array_like, shape (m, 2)
            ``(theta, phi)`` pairs, radians.
        n_taps : int
            Response length, samples (>= 64).
        head_radius_m, speed_of_sound_m_s : float
            Head radius (m) and speed of sound (m/s).
        distance_m : float
            Nominal source distance recorded in the set, metres.

        Returns
        -------
        HRIRSet
        """
        check_range("fs", fs, low=0, low_inclusive=False)
        check_range("n_taps", n_taps, low=64)
        _check_head(head_radius_m, speed_of_sound_m_s)
        directions = np.asarray(directions, dtype=float).reshape(-1, 2)
        impulse = np.zeros(int(n_taps))
        impulse[0] = 1.0
        latency = _SINC_HALF_WIDTH + head_radius_m / speed_of_sound_m_s * fs
        t_left, t_right = ear_delays(directions[:, 0], directions[:, 1],
                                     head_radius_m=head_radius_m,
                                     speed_of_sound_m_s=speed_of_sound_m_s)
        alpha = lateral_angle(directions[:, 0], directions[:, 1])
        responses = []
        for delays, incidence in ((t_left, np.pi / 2 - alpha), (t_right, np.pi / 2 + alpha)):
            shaped = [
                _shadow_filter(fractional_delay(impulse, latency + d * fs),
                               head_shadow_alpha(inc), fs, head_radius_m, speed_of_sound_m_s)
                for d, inc in zip(delays, incidence, strict=True)
            ]
            responses.append(np.array(shaped).reshape(len(directions), int(n_taps)))
        return cls(directions, responses[0], responses[1], fs, distance_m)

    @classmethod
    def from_sofa(cls, path: str | Path) -> HRIRSet:
        """Read a SOFA file (``SimpleFreeFieldHRIR``) with :mod:`sofar`.

        ``Data.Delay`` (broadband delays in samples per measurement and ear) is applied to the
        responses, so the returned set is self-contained.

        Parameters
        ----------
        path : str or Path
            The ``.sofa`` file.

        Returns
        -------
        HRIRSet

        Raises
        ------
        DataError
            If the file is missing, unreadable, not an HRIR set with two receivers, or uses
            coordinates this reader does not know.
        """
        import sofar

        path = Path(path)
        if not path.is_file():
            raise DataError("SOFA file not found", path=str(path))
        try:
            sofa = sofar.read_sofa(str(path), verify=False, verbose=False)
        except Exception as exc:  # noqa: BLE001 - sofar/netCDF raise many kinds; report one
            raise DataError(f"cannot read SOFA file: {exc}", path=str(path)) from None
        ir = np.asarray(getattr(sofa, "Data_IR", None), dtype=float)
        if ir.ndim == 2:
            ir = ir[:, :, None]
        if ir.ndim != 3 or ir.shape[1] != 2:
            raise DataError(f"Data.IR must have shape (M, 2, N) for two ears, got {ir.shape}",
                            path=str(path))
        m = ir.shape[0]
        positions = np.atleast_2d(np.asarray(sofa.SourcePosition, dtype=float))
        if positions.shape[0] == 1 and m > 1:
            positions = np.repeat(positions, m, axis=0)
        kind = str(getattr(sofa, "SourcePosition_Type", "spherical")).lower()
        units = str(getattr(sofa, "SourcePosition_Units", "degree, degree, metre")).lower()
        if kind.startswith("cartesian"):
            x_front, y_left, z_up = positions.T
            distance, theta, phi = (np.sqrt(x_front**2 + y_left**2 + z_up**2),
                                    np.arctan2(y_left, x_front),
                                    np.arctan2(z_up, np.hypot(x_front, y_left)))
        elif kind.startswith("spherical"):
            scale = 1.0 if "rad" in units.split(",")[0] else np.pi / 180
            theta, phi, distance = positions[:, 0] * scale, positions[:, 1] * scale, positions[:, 2]
        else:
            raise DataError(f"SourcePosition:Type {kind!r} is not supported (spherical or "
                            "cartesian)", path=str(path))
        delay = np.asarray(getattr(sofa, "Data_Delay", 0.0), dtype=float)
        delay = np.broadcast_to(delay.reshape(-1, 2) if delay.size >= 2 else np.zeros((1, 2)),
                                (m, 2))
        if np.any(delay != 0):
            extra = int(np.ceil(delay.max()))
            padded = np.concatenate([ir, np.zeros((m, 2, extra))], axis=2)
            ir = np.array([[fractional_delay(padded[i, r], delay[i, r]) for r in range(2)]
                           for i in range(m)])
        theta = (theta + np.pi) % (2 * np.pi) - np.pi
        fs = float(np.asarray(sofa.Data_SamplingRate).ravel()[0])
        return cls(np.column_stack([theta, phi]), ir[:, 0, :], ir[:, 1, :], fs,
                   float(np.median(distance)))

    def to_sofa(self, path: str | Path, *, title: str = "impep HRIR set") -> Path:
        """Write the set as a SOFA file (``SimpleFreeFieldHRIR``, spherical degrees).

        Parameters
        ----------
        path : str or Path
            Output ``.sofa`` file.
        title : str
            ``GLOBAL_Title`` of the file.

        Returns
        -------
        Path
            The written file.
        """
        import sofar

        sofa = sofar.Sofa("SimpleFreeFieldHRIR")
        sofa.GLOBAL_Title = title
        sofa.GLOBAL_ApplicationName = "impep"
        sofa.Data_IR = np.stack([self.left, self.right], axis=1)
        sofa.Data_SamplingRate = self.fs
        sofa.Data_Delay = np.zeros((1, 2))
        sofa.SourcePosition = np.column_stack([
            np.degrees(self.directions[:, 0]) % 360.0, np.degrees(self.directions[:, 1]),
            np.full(self.n_directions, self.distance_m)])
        sofa.SourcePosition_Type = "spherical"
        sofa.SourcePosition_Units = "degree, degree, metre"
        path = Path(path)
        sofar.write_sofa(str(path), sofa, compression=4)
        return path

    def nearest(self, theta, phi=0.0) -> np.ndarray:
        """Index of the measured direction nearest (great-circle) to each query direction.

        Parameters
        ----------
        theta, phi : array_like
            Query azimuth and elevation, radians; broadcast together.

        Returns
        -------
        ndarray of int
            Indices into ``directions`` with the broadcast shape of the queries.
        """
        theta, phi = np.broadcast_arrays(np.asarray(theta, float), np.asarray(phi, float))
        queries = _unit_vectors(theta.ravel(), phi.ravel())
        vectors = self.unit_vectors
        index = np.concatenate([np.argmax(queries[s:s + 4096] @ vectors.T, axis=1)
                                for s in range(0, max(1, len(queries)), 4096)])
        return index.reshape(theta.shape)

    def interpolation_weights(self, theta, phi=0.0) -> tuple[np.ndarray, np.ndarray]:
        """Indices and weights of the measurements that interpolate each query direction.

        A set whose directions all share one elevation (a horizontal-plane set) is
        interpolated linearly in azimuth round the circle (the query's elevation is ignored).
        Any other set is triangulated on the sphere (convex hull of the unit vectors) and a
        query gets the barycentric weights of the triangle its ray crosses, as in VBAP
        (Pulkki 1997): continuous in the direction, so a moving source passes smoothly from
        one triangle to the next. Where no triangle faces the query (a set that leaves a
        region uncovered), the nearest measurement gets weight 1.

        Parameters
        ----------
        theta, phi : array_like
            Query azimuth and elevation, radians; broadcast together (flattened).

        Returns
        -------
        indices : ndarray of int, shape (q, 3)
        weights : ndarray of float, shape (q, 3)
            Non-negative, each row summing to 1.
        """
        theta, phi = np.broadcast_arrays(np.asarray(theta, float), np.asarray(phi, float))
        theta, phi = theta.ravel(), phi.ravel()
        if self.n_directions == 1:
            return (np.zeros((theta.size, 3), dtype=int),
                    np.tile([1.0, 0.0, 0.0], (theta.size, 1)))
        if np.ptp(self.directions[:, 1]) < 1e-6 or self.n_directions < 4:
            return self._azimuth_weights(theta)
        return self._triangle_weights(_unit_vectors(theta, phi))

    def hrir(self, theta, phi=0.0) -> tuple[np.ndarray, np.ndarray]:
        """Interpolated left and right responses for one direction (see
        :meth:`interpolation_weights`).

        Returns
        -------
        left, right : ndarray, shape (n_taps,)
        """
        index, weight = self.interpolation_weights(theta, phi)
        return weight[0] @ self.left[index[0]], weight[0] @ self.right[index[0]]

    def _azimuth_weights(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        order = np.argsort(self.directions[:, 0])
        sorted_theta = self.directions[order, 0]
        extended = np.concatenate([sorted_theta, [sorted_theta[0] + 2 * np.pi]])
        query = (theta - sorted_theta[0]) % (2 * np.pi) + sorted_theta[0]
        upper = np.clip(np.searchsorted(extended, query, side="right"), 1, len(extended) - 1)
        lower = upper - 1
        span = extended[upper] - extended[lower]
        fraction = np.where(span > 0, (query - extended[lower]) / np.where(span > 0, span, 1),
                            0.0)
        m = len(sorted_theta)
        indices = np.column_stack([order[lower % m], order[upper % m], order[lower % m]])
        weights = np.column_stack([1 - fraction, fraction, np.zeros_like(fraction)])
        return indices, weights

    def _triangle_weights(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from scipy.spatial import ConvexHull, QhullError

        vectors = self.unit_vectors
        try:
            facets = ConvexHull(vectors).simplices
        except QhullError:  # coplanar directions (e.g. one vertical circle): nearest only
            nearest = self.nearest(*_angles(queries))
            return (np.column_stack([nearest] * 3),
                    np.tile([1.0, 0.0, 0.0], (len(queries), 1)))
        matrices = vectors[facets].transpose(0, 2, 1)  # (F, 3, 3), columns = vertices
        determinant = np.linalg.det(matrices)
        usable = np.abs(determinant) > 1e-12
        facets, matrices = facets[usable], matrices[usable]
        inverses = np.linalg.inv(matrices)
        indices = np.empty((len(queries), 3), dtype=int)
        weights = np.empty((len(queries), 3))
        for start in range(0, len(queries), 256):
            chunk = queries[start:start + 256]
            lam = np.einsum("fij,qj->qfi", inverses, chunk)  # barycentric coordinates
            inside = np.all(lam >= -1e-9, axis=2) & (lam.sum(axis=2) > 0)
            found = inside.any(axis=1)
            best = np.argmax(inside, axis=1)
            lam_best = np.clip(lam[np.arange(len(chunk)), best], 0.0, None)
            w = lam_best / np.maximum(lam_best.sum(axis=1, keepdims=True), 1e-300)
            idx = facets[best]
            if not np.all(found):
                nearest = self.nearest(*_angles(chunk[~found]))
                idx[~found] = nearest[:, None]
                w[~found] = [1.0, 0.0, 0.0]
            indices[start:start + len(chunk)] = idx
            weights[start:start + len(chunk)] = w
        return indices, weights


# ---------------------------------------------------------------------------------------------
# rendering


def render_binaural(signal, fs: float, theta: Direction, phi: Direction = 0.0,
                    distance: Direction | None = None, *,
                    method: str | HRIRSet = "spherical-head",
                    head_radius_m: float = HEAD_RADIUS_M,
                    speed_of_sound_m_s: float = SPEED_OF_SOUND_M_S,
                    control_interval_s: float = 0.001) -> np.ndarray:
    """Render a mono signal from a static or moving source to the two ears.

    ``theta``, ``phi`` and ``distance`` are each a constant, an array with one value per
    sample, or a trajectory function of time ``t`` (seconds from the first sample, an array)
    returning such an array; a ``theta`` function may also return a ``(theta, phi)`` pair.

    * ``method="spherical-head"``: each ear gets its Brown-Duda delay (:func:`ear_delays`,
      shifted by ``a/c`` so that both are causal) through a per-sample windowed-sinc
      :func:`fractional_delay`, then its head-shadow filter with a per-sample ``alpha``
      (:func:`head_shadow_alpha`). Both follow the direction sample by sample, so a moving
      source has a smooth ITD and ILD (no zipper noise, no clicks). Woodworth's ITD is the
      high-frequency limit: the shadow filters' phase adds a group delay that lengthens the
      ITD below ~1 kHz by up to ~1.3x (0.87 ms at 90 deg), as on real heads (Kuhn 1977).
    * ``method=<HRIRSet>``: convolution with the set's responses; a moving source is rendered
      as ``sum_m w_m(t) (h_m * x)(t)`` with the interpolation weights of
      :meth:`HRIRSet.interpolation_weights` evaluated every ``control_interval_s`` and
      interpolated linearly between (weights are continuous, so the output is too). The set
      must have the signal's sampling rate. Mixing responses whose onsets differ blurs the
      ITD between measurements and adds a little comb filtering: use sets measured every
      5-10 deg or closer.
    * ``distance`` (metres): when given, the source also gets the gain ``r_ref / r`` (``r_ref``
      = 1 m for the spherical head, the set's ``distance_m`` for an HRIR set) and the
      propagation delay ``r / c`` (a moving source therefore has its Doppler shift). When
      None, the source is at the reference distance with no propagation delay.

    Parameters
    ----------
    signal : array_like, shape (n,)
        Mono source signal.
    fs : float
        Sampling rate, Hz.
    theta, phi : float, array_like or callable
        Source azimuth (positive to the left) and elevation, radians.
    distance : float, array_like, callable or None
        Source distance, metres (> 0).
    method : "spherical-head" or HRIRSet
        The head model.
    head_radius_m, speed_of_sound_m_s : float
        Spherical-head parameters (the speed of sound also sets the propagation delay).
    control_interval_s : float
        Interval at which HRIR weights are evaluated for a moving source, seconds.

    Returns
    -------
    ndarray, shape (n, 2)
        Ear signals, columns (left, right), as long as the input (a response's tail after
        the last input sample is dropped).

    Raises
    ------
    ConfigError
        On a bad signal, direction, distance, method or a sampling-rate mismatch.

    References
    ----------
    Thesis sec. 2.2.2 (binaural cues); Brown & Duda (1998); V. Pulkki, "Virtual sound source
    positioning using vector base amplitude panning", J. Audio Eng. Soc. 45(6), 1997.

    Examples
    --------
    >>> import numpy as np
    >>> fs = 16_000
    >>> x = np.random.default_rng(1).standard_normal(fs)
    >>> sweep = lambda t: np.radians(60.0) * (1 - 2 * t)     # left to right in one second
    >>> y = render_binaural(x, fs, sweep)
    >>> first, last = y[: fs // 4], y[-fs // 4:]
    >>> bool(np.std(first[:, 0]) > np.std(first[:, 1]) and np.std(last[:, 0]) < np.std(last[:, 1]))
    True
    """
    x = np.asarray(signal, dtype=float)
    if x.ndim != 1 or x.size == 0:
        raise ConfigError(f"signal must be a non-empty mono array, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ConfigError("signal must be finite")
    check_range("fs", fs, low=0, low_inclusive=False)
    _check_head(head_radius_m, speed_of_sound_m_s)
    check_range("control_interval_s", control_interval_s, low=0, low_inclusive=False)
    n = x.size
    t = np.arange(n) / fs
    theta_n, phi_n = _direction_per_sample(theta, phi, t)
    if distance is not None:
        r = _per_sample("distance", distance, t)
        if np.any(r <= 0):
            raise ConfigError(f"distance must be > 0 m, got minimum {r.min():g}")
    if isinstance(method, HRIRSet):
        if abs(method.fs - fs) > 1e-9 * fs:
            raise ConfigError(f"the HRIR set is sampled at {method.fs:g} Hz but the signal at "
                              f"{fs:g} Hz; resample one of them")
        if distance is not None:
            x = fractional_delay(x * method.distance_m / r, r / speed_of_sound_m_s * fs)
        return _render_hrir(x, fs, theta_n, phi_n, method, control_interval_s)
    if method != "spherical-head":
        raise ConfigError(f"method must be 'spherical-head' or an HRIRSet, got {method!r}")
    if distance is not None:
        x = x / r
        extra = r / speed_of_sound_m_s
    else:
        extra = 0.0
    t_left, t_right = ear_delays(theta_n, phi_n, head_radius_m=head_radius_m,
                                 speed_of_sound_m_s=speed_of_sound_m_s)
    alpha = lateral_angle(theta_n, phi_n)
    causal = head_radius_m / speed_of_sound_m_s
    ears = []
    for delay, incidence in ((t_left, np.pi / 2 - alpha), (t_right, np.pi / 2 + alpha)):
        delayed = fractional_delay(x, (delay + causal + extra) * fs)
        ears.append(_shadow_filter(delayed, head_shadow_alpha(incidence), fs, head_radius_m,
                                   speed_of_sound_m_s))
    return np.column_stack(ears)


def _render_hrir(x: np.ndarray, fs: float, theta: np.ndarray, phi: np.ndarray, hrirs: HRIRSet,
                 control_interval_s: float) -> np.ndarray:
    from scipy.signal import oaconvolve  # loaded on use: scipy.signal is slow to import

    n = x.size
    static = np.ptp(theta) == 0 and np.ptp(phi) == 0
    if static:
        left, right = hrirs.hrir(theta[0], phi[0])
        return np.column_stack([oaconvolve(x, left)[:n], oaconvolve(x, right)[:n]])
    hop = max(1, int(round(control_interval_s * fs)))
    control = np.unique(np.concatenate([np.arange(0, n, hop), [n - 1]]))
    index, weight = hrirs.interpolation_weights(theta[control], phi[control])
    used = np.unique(index[weight > 0])
    dense = np.zeros((len(control), hrirs.n_directions))
    np.add.at(dense, (np.repeat(np.arange(len(control)), 3), index.ravel()), weight.ravel())
    out = np.zeros((n, 2))
    taps = hrirs.n_taps
    samples = np.arange(n)
    for m in used:
        active = np.flatnonzero(dense[:, m] > 0)
        # the weight is non-zero between the control points around the active ones only
        lo = control[max(active[0] - 1, 0)]
        hi = control[min(active[-1] + 1, len(control) - 1)] + 1
        w = np.interp(samples[lo:hi], control, dense[:, m])
        start = max(0, lo - taps + 1)
        segment = x[start:hi]
        for ear, ir in enumerate((hrirs.left[m], hrirs.right[m])):
            wet = oaconvolve(segment, ir)[lo - start:hi - start]
            out[lo:hi, ear] += w * wet
    return out


# ---------------------------------------------------------------------------------------------
# helpers


def _check_head(head_radius_m: float, speed_of_sound_m_s: float) -> None:
    check_range("head_radius_m", head_radius_m, low=0, low_inclusive=False)
    check_range("speed_of_sound_m_s", speed_of_sound_m_s, low=0, low_inclusive=False)


def _unit_vectors(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    theta, phi = np.asarray(theta, float), np.asarray(phi, float)
    return np.column_stack([np.cos(phi) * np.sin(theta), np.sin(phi),
                            np.cos(phi) * np.cos(theta)])


def _angles(vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x, y, z = vectors.T
    return np.arctan2(x, z), np.arctan2(y, np.hypot(x, z))


def _per_sample(name: str, value, t: np.ndarray) -> np.ndarray:
    result = value(t) if callable(value) else value
    try:
        array = np.broadcast_to(np.asarray(result, dtype=float), t.shape)
    except ValueError:
        raise ConfigError(f"{name} must be a constant, {t.size} values (one per sample) or a "
                          f"function of time returning them, got shape "
                          f"{np.shape(result)}") from None
    if not np.all(np.isfinite(array)):
        raise ConfigError(f"{name} must be finite")
    return array


def _direction_per_sample(theta: Direction, phi: Direction, t: np.ndarray):
    if callable(theta):
        value = theta(t)
        if isinstance(value, tuple):
            if len(value) != 2:
                raise ConfigError("a theta trajectory function returns theta or (theta, phi)")
            return _per_sample("theta", value[0], t), _per_sample("phi", value[1], t)
        return _per_sample("theta", value, t), _per_sample("phi", phi, t)
    return _per_sample("theta", theta, t), _per_sample("phi", phi, t)
