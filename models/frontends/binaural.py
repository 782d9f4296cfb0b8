"""The binaural processor of IMPEP (thesis sec. 2.2.2 "Auditory system", Figs 2.6-2.8, eqs 2.4-2.6).

Two ear signals, in buffers, become interaural cues and, per detected sound source, the
measurement vector ``Z = [tau, dL(f_1) ... dL(f_m)]`` (eq. 2.6) that
:mod:`impep.models.sensors.audition` consumes. The stages are those of Fig. 2.6:

1. **Monaural cochlear unit.** A 4th-order gammatone filterbank (Patterson et al. 1988) with
   centre frequencies equally spaced on the ERB-rate scale of Glasberg & Moore (1990), designed
   as Hohmann's (2002) complex all-pole filters, then the inner-hair-cell stage that turns basilar
   membrane motion into the neural activity pattern (NAP): envelope compression (the envelope is
   raised to the power 0.23, the fine structure kept), half-wave rectification, squaring and a
   4th-order 425 Hz low-pass (Bernstein et al. 1999, as used by Faller & Merimaa 2004).
2. **Binaural unit.** Per channel, the running normalised cross-correlation of Faller & Merimaa
   (2004) with an exponential window (time constant 10 ms) over lags of +-1 ms gives the ITD
   ``tau(n)`` at its peak (parabolic sub-sample interpolation), the interaural coherence
   ``c12(n)`` as the peak value, and the ILD ``dL(n)`` from the levels at the same offsets.
   Cues are kept only where ``c12 > c0`` (eq. 2.4, default ``c0 = 0.98``) and only in buffers
   whose energy passes the noise gate ``E_avg > E0`` (eq. 2.5; fixed or adaptive ``E0``).
3. **Scene analysis.** The selected cues of the last second ("multiple looks", Fig. 2.7) form an
   ITD histogram per channel; their sum over channels is the summary cross-correlogram, whose
   largest peaks are the most salient sources. For each, the ILD of each channel is taken from
   the cues nearest the peak's ITD, giving ``Z`` (eq. 2.6).

Conventions
-----------
``left`` is ear 1 (``x_1``), ``right`` ear 2. ``tau`` is in seconds, **positive when the left
ear leads** (the source is on the left, theta > 0 in impep's frame). ILDs are in dB, **positive
when the left ear is louder**. Because of the envelope compression the NAP-domain level
difference of Faller & Merimaa is ``compression`` (0.23) times the physical one (sec. 2.2.2); impep
divides it by ``compression`` so that ``ild`` reads in physical dB for a coherent source
(a 6 dB level difference reads 6 dB, not 1.4 dB). The calibration (eqs 4.9a-d) learns whatever
the processor outputs, so this rescaling changes no localisation result.

Implementation choices (the thesis and Faller & Merimaa leave these open)
------------------------------------------------------------------------
- The gammatone filters are Hohmann's complex filters ``H(z) = 2 (1 - |a|)^4 / (1 - a z^-1)^4``,
  ``a = exp(-2 pi b / fs + 2 pi i fc / fs)``, ``b = ERB(fc) / a_gamma``, run as four complex
  one-pole stages (the real part of the output is the filter output, its magnitude the
  envelope the compression needs). pyfar's ``GammatoneBands`` implements the same equations but
  fixes its centre frequencies to a 1-ERB grid anchored at 1 kHz and keeps its filter state
  inside the object; here the channel count and range are free and the state is explicit (the
  tests check the impulse response against pyfar's and against the closed form).
- The per-sample recursions (filterbank, hair cell, low-pass, running correlation) are
  compiled with Numba: SciPy filters one channel per call, and its per-call overhead alone at
  16 channels x 2 ears x 20 buffers per second would exceed the real-time budget. The
  cochlear kernel runs the channel-ear streams as SIMD lanes (the innermost loops run across
  channels, time in 256-sample chunks), and computes the hair cell's ``r^2 |y|^(2 (c - 1))``
  (the same as ``(r^2 / |y|^2) |y|^(2c)``) with a single-precision power written for SIMD
  (relative error ~2e-7, the float32 rounding of the gain; the filters run in float64).
- The NAP is band-limited by the 425 Hz low-pass, so after it the signal is decimated to a rate
  of at least ``nap_rate_hz`` (8 kHz; 8.82 kHz at 44.1 kHz input, where the low-pass attenuates
  the new Nyquist frequency by 80 dB) before the cross-correlation; the ITD keeps sub-sample
  precision through parabolic interpolation of the correlation peak.
- Looks are taken every ``look_interval_s`` (1 ms; the 10 ms window makes closer looks
  redundant). A look whose correlation peak lies on the edge of the lag range is not a peak
  inside the physical ITD range and is discarded, as are the looks of the first ``2 T`` of a
  stream or after a gated buffer, while the exponential windows still hold few samples.
- The half-wave rectified NAP has a DC offset, so the IC of independent ear signals is not 0
  but ``a`` (sec. 2.2.2: the range is "compressed to [a; 1]"), about 0.97 in the upper
  channels -- above any usable ``c0``. impep estimates ``a`` in the same windows (the
  normalised correlation that independent signals with the measured means and powers would
  have) and reports ``(c12 - a) / (1 - a)``; ``coherence_floor_removed=False`` keeps Faller &
  Merimaa's raw value.
- The energy gate (eq. 2.5) uses the mean of the two ear signals' squared samples over the
  buffer, in dB re 1 (dB re full scale for audio normalised to [-1, 1]), so that ``E0`` does not
  depend on the buffer length. The thesis writes eq. 2.5 with the channel signals; the ear
  signals give a threshold a user can set from a level meter.
- The adaptive gate tracks a noise floor that follows quieter buffers at once and rises by at
  most ``adaptive_rise_db_per_s``; the threshold is ``max(e0_db, floor + adaptive_margin_db)``.
- Each channel's histogram is normalised to sum to one before the summary over channels, so
  that every frequency band votes equally; a source's ``saliency`` is the fraction of all looks
  (averaged over channels) within ``itd_match_s`` of its ITD, in [0, 1].

References
----------
Thesis sec. 2.2.2, eqs 2.4-2.6, Figs 2.6-2.8; sec. 4.2.1.
C. Faller and J. Merimaa, "Source localization in complex listening situations: selection of
binaural cues based on interaural coherence", J. Acoust. Soc. Am. 116(5), 3075-3089 (2004).
V. Hohmann, "Frequency analysis and synthesis using a gammatone filterbank", Acta Acust. 88,
433-442 (2002). B. R. Glasberg and B. C. J. Moore, Hear. Res. 47, 103-138 (1990).
L. R. Bernstein, S. van de Par and C. Trahiotis, J. Acoust. Soc. Am. 106, 870-876 (1999).

Examples
--------
>>> import numpy as np
>>> fs = 44100
>>> noise = np.random.default_rng(0).standard_normal(fs // 2) * 0.1
>>> left, right = noise[13:], noise[:-13]          # the left ear leads by 13 samples
>>> frames = analyse(left, right, fs, buffer_s=0.05)
>>> cue = frames[-1].cues[0]
>>> round(cue.tau * fs, 1)                           # about 13 samples, left leading
13.0
>>> cue.z.shape                                      # [tau, dL(f_1) .. dL(f_16)]
(17,)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Literal

import numba
import numpy as np
import scipy.ndimage
import scipy.signal
from llvmlite import ir as llvm_ir
from numba.extending import intrinsic

from impep.models.errors import ConfigError, check_range

__all__ = [
    "BinauralConfig",
    "BinauralState",
    "BinauralLooks",
    "BinauralCue",
    "BinauralFrame",
    "BinauralProcessor",
    "analyse",
    "init_state",
    "process_buffer",
    "erb_bandwidth",
    "erb_rate",
    "erb_space",
    "gammatone_coefficients",
    "gammatone_impulse_response",
    "basilar_membrane",
    "neural_activity_pattern",
]

_ORDER = 4  # gammatone order (the thesis and Patterson et al. 1988)
# Hohmann (2002) eq. 14.3: a_gamma = pi (2n-2)! 2^-(2n-2) / ((n-1)!)^2 for n = 4
_A_GAMMA = math.pi * math.factorial(2 * _ORDER - 2) * 2.0 ** (-(2 * _ORDER - 2)) / (
    math.factorial(_ORDER - 1) ** 2)
_TINY = 1e-30


def erb_bandwidth(frequency_hz):
    """Equivalent rectangular bandwidth of the auditory filter at ``frequency_hz``.

    ``ERB(f) = 24.7 (4.37 f / 1000 + 1) = 24.7 + f / 9.265`` Hz (Glasberg & Moore 1990; Hohmann
    2002 eq. 13).

    Examples
    --------
    >>> round(float(erb_bandwidth(1000.0)), 2)
    132.63
    """
    return 24.7 + np.asarray(frequency_hz, dtype=float) / 9.265


def erb_rate(frequency_hz):
    """ERB-rate (number of ERBs below ``frequency_hz``): ``9.2645 ln(1 + 0.00437 f)``.

    Examples
    --------
    >>> round(float(erb_rate(1000.0)), 3)
    15.572
    """
    return 9.2645 * np.log1p(0.00437 * np.asarray(frequency_hz, dtype=float))


def erb_space(f_lo: float, f_hi: float, n: int) -> np.ndarray:
    """``n`` frequencies from ``f_lo`` to ``f_hi`` (Hz, both included) equally spaced in ERB-rate.

    Examples
    --------
    >>> erb_space(100.0, 8000.0, 3).round(1).tolist()
    [100.0, 1416.1, 8000.0]
    """
    rates = np.linspace(erb_rate(f_lo), erb_rate(f_hi), int(n))
    return np.expm1(rates / 9.2645) / 0.00437


@dataclass(frozen=True)
class BinauralConfig:
    """Parameters of the binaural processor (validated; frozen and hashable).

    Parameters
    ----------
    fs : float
        Sampling rate of the ear signals in Hz, >= 4000.
    n_channels : int
        Number of gammatone channels ``m``, 1..64 (16 by default).
    f_lo, f_hi : float
        Centre frequencies of the lowest and highest channel in Hz. ``f_hi=None`` means
        ``min(8000, 0.45 fs)``. Requires ``20 <= f_lo <= f_hi < 0.48 fs``.
    c0 : float
        Interaural-coherence threshold of the cue selection (eq. 2.4), in [0, 1).
    compression : float
        Envelope compression exponent of the inner-hair-cell stage, in (0, 1].
    lowpass_hz : float
        Cut-off of the inner-hair-cell low-pass, Hz.
    lowpass_order : int
        Order of that (Butterworth) low-pass, even, 2..8.
    time_constant_s : float
        Time constant T of the exponential window of the running cross-correlation (s).
    max_itd_s : float
        Largest |ITD| considered (s); the lag range of the cross-correlation.
    nap_rate_hz : float
        Lowest sampling rate the NAP is decimated to before the cross-correlation (Hz).
    look_interval_s : float
        Time between successive looks (cue triplets) per channel (s).
    gate : {"fixed", "adaptive"}
        Energy noise gate of eq. 2.5: a fixed threshold ``e0_db`` or an adaptive one.
    e0_db : float
        Fixed threshold (and the adaptive gate's lowest threshold), dB re 1 mean square.
    adaptive_margin_db : float
        Adaptive gate: how far above the tracked noise floor a buffer must be (dB).
    adaptive_rise_db_per_s : float
        Adaptive gate: the fastest rise of the tracked noise floor (dB/s).
    looks_s : float
        Length of the multiple-looks buffer (s), 1 s in Fig. 2.7.
    histogram_bin_s : float
        Width of an ITD histogram bin (s).
    itd_match_s : float
        Cues within this distance of a source's ITD belong to it (s).
    max_sources : int
        Most sources reported per buffer (the ``k`` most salient).
    min_saliency : float
        Peaks of the summary correlogram with a lower saliency are not reported, in [0, 1].
    min_source_separation_s : float
        Smallest ITD difference between two reported sources (s).
    itd_max_frequency_hz : float
        Channels up to this centre frequency form the summary cross-correlogram that finds the
        sources and their ITD (all channels when none is that low): ITDs are the dominant
        cue below about 1.5 kHz (sec. 2.2.2), where they come from the fine structure; higher
        channels contribute their ILDs.
    coherence_floor_removed : bool
        Map the interaural coherence from the range ``[a, 1]`` that the rectified NAP
        compresses it into (sec. 2.2.2) back to [0, 1]: ``(c12 - a) / (1 - a)``, ``a`` the
        normalised correlation that independent signals with the same windowed means and
        powers would give. Without it, independent noises reach ``c12 ~ 0.97`` in the upper
        channels and pass ``c0 = 0.98`` in a tenth of the looks. False gives Faller &
        Merimaa's raw ``c12``.
    """

    fs: float
    n_channels: int = 16
    f_lo: float = 100.0
    f_hi: float | None = None
    c0: float = 0.98
    compression: float = 0.23
    lowpass_hz: float = 425.0
    lowpass_order: int = 4
    time_constant_s: float = 0.010
    max_itd_s: float = 1.0e-3
    nap_rate_hz: float = 8000.0
    look_interval_s: float = 1.0e-3
    gate: Literal["fixed", "adaptive"] = "fixed"
    e0_db: float = -60.0
    adaptive_margin_db: float = 10.0
    adaptive_rise_db_per_s: float = 1.0
    looks_s: float = 1.0
    histogram_bin_s: float = 20.0e-6
    itd_match_s: float = 50.0e-6
    max_sources: int = 2
    min_saliency: float = 0.05
    min_source_separation_s: float = 0.1e-3
    itd_max_frequency_hz: float = 1000.0
    coherence_floor_removed: bool = True

    def __post_init__(self) -> None:
        check_range("fs", self.fs, low=4000.0)
        object.__setattr__(self, "fs", float(self.fs))
        for name, low, high in (("n_channels", 1, 64), ("lowpass_order", 2, 8),
                                ("max_sources", 1, 32)):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or not low <= value <= high:
                raise ConfigError(f"{name} must be an integer in [{low}, {high}], got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.lowpass_order % 2:
            raise ConfigError(f"lowpass_order must be even, got {self.lowpass_order}")
        if self.f_hi is None:
            object.__setattr__(self, "f_hi", min(8000.0, 0.45 * self.fs))
        check_range("f_lo", self.f_lo, low=20.0)
        check_range("f_hi", self.f_hi, low=float(self.f_lo), high=0.48 * self.fs,
                    high_inclusive=False)
        check_range("c0", self.c0, low=0.0, high=1.0, high_inclusive=False)
        check_range("compression", self.compression, low=0.0, high=1.0, low_inclusive=False)
        check_range("lowpass_hz", self.lowpass_hz, low=20.0, high=0.25 * self.fs)
        check_range("time_constant_s", self.time_constant_s, low=1e-4, high=1.0)
        check_range("max_itd_s", self.max_itd_s, low=1e-4, high=0.01)
        check_range("nap_rate_hz", self.nap_rate_hz, low=4.0 * self.lowpass_hz, high=self.fs)
        check_range("look_interval_s", self.look_interval_s, low=0.0, high=0.1,
                    low_inclusive=False)
        object.__setattr__(self, "coherence_floor_removed", bool(self.coherence_floor_removed))
        if self.gate not in ("fixed", "adaptive"):
            raise ConfigError(f"gate must be 'fixed' or 'adaptive', got {self.gate!r}")
        check_range("e0_db", self.e0_db, low=-300.0, high=100.0)
        check_range("adaptive_margin_db", self.adaptive_margin_db, low=0.0, high=100.0)
        check_range("adaptive_rise_db_per_s", self.adaptive_rise_db_per_s, low=0.0, high=1e3)
        check_range("looks_s", self.looks_s, low=0.0, high=60.0, low_inclusive=False)
        check_range("histogram_bin_s", self.histogram_bin_s, low=1e-7,
                    high=self.max_itd_s / 2)
        check_range("itd_match_s", self.itd_match_s, low=1e-7, high=self.max_itd_s)
        check_range("min_saliency", self.min_saliency, low=0.0, high=1.0)
        check_range("min_source_separation_s", self.min_source_separation_s, low=0.0,
                    high=2 * self.max_itd_s)
        check_range("itd_max_frequency_hz", self.itd_max_frequency_hz, low=0.0)
        for name in ("f_lo", "f_hi", "c0", "compression", "lowpass_hz", "time_constant_s",
                     "max_itd_s", "nap_rate_hz", "look_interval_s", "e0_db",
                     "adaptive_margin_db", "adaptive_rise_db_per_s", "looks_s",
                     "histogram_bin_s", "itd_match_s", "min_saliency",
                     "min_source_separation_s", "itd_max_frequency_hz"):
            object.__setattr__(self, name, float(getattr(self, name)))

    # -- derived quantities -------------------------------------------------------------------

    @cached_property
    def frequencies(self) -> np.ndarray:
        """Centre frequencies ``f_c^k`` of the channels, Hz (equally spaced in ERB-rate)."""
        return erb_space(self.f_lo, self.f_hi, self.n_channels)

    @property
    def decimation(self) -> int:
        """Integer factor from the input rate to the NAP rate."""
        return max(1, int(self.fs // self.nap_rate_hz))

    @property
    def nap_fs(self) -> float:
        """Sampling rate of the decimated NAP and of the cross-correlation (Hz)."""
        return self.fs / self.decimation

    @property
    def max_lag(self) -> int:
        """Largest lag of the cross-correlation, in NAP samples (``M``; lags are -M..M)."""
        return max(1, math.ceil(self.max_itd_s * self.nap_fs - 1e-9))

    @property
    def alpha(self) -> float:
        """Forgetting factor of the exponential window, ``1 - exp(-1 / (T f_nap))``."""
        return 1.0 - math.exp(-1.0 / (self.time_constant_s * self.nap_fs))

    @property
    def look_hop(self) -> int:
        """NAP samples between successive looks."""
        return max(1, round(self.look_interval_s * self.nap_fs))

    @cached_property
    def itd_channels(self) -> np.ndarray:
        """Indices of the channels that form the summary cross-correlogram."""
        low = np.flatnonzero(self.frequencies <= self.itd_max_frequency_hz)
        return low if low.size else np.arange(self.n_channels)

    @cached_property
    def itd_edges(self) -> np.ndarray:
        """Edges of the ITD histogram bins (s), symmetric about zero."""
        n_half = math.ceil(self.max_itd_s / self.histogram_bin_s - 1e-9)
        return np.arange(-n_half, n_half + 1) * self.histogram_bin_s

    @cached_property
    def _gammatone(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        poles, gain = gammatone_coefficients(self.frequencies, self.fs)
        return np.ascontiguousarray(poles.real), np.ascontiguousarray(poles.imag), gain

    @cached_property
    def _lowpass_sos(self) -> np.ndarray:
        return scipy.signal.butter(self.lowpass_order, self.lowpass_hz, fs=self.fs,
                                   output="sos")

    @cached_property
    def _lanes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # the cochlear kernel's lanes: lane = ear * m + channel; coefficient rows pole real
        # and imaginary parts, stage gain, stage gain on the left-ear and right-ear lanes
        a_re, a_im, gain = self._gammatone
        m = self.n_channels
        zeros = np.zeros(m)
        coef = np.stack([np.tile(a_re, 2), np.tile(a_im, 2), np.tile(gain, 2),
                         np.concatenate([gain, zeros]), np.concatenate([zeros, gain])])
        lanes = np.arange(2 * m)
        return np.ascontiguousarray(coef), lanes % m, lanes // m

    @cached_property
    def _power(self) -> tuple[np.float32, np.float32, np.float32]:
        # exponent of |y|^2 in the hair cell's r^2 |y|^(2 (c - 1)) = r^2 (|y|^2)^(c - 1)
        return _power_parts(self.compression - 1.0)


def gammatone_coefficients(frequencies, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """Poles and per-stage gains of Hohmann's (2002) 4th-order complex gammatone filters.

    Channel ``k`` is the cascade of four identical complex one-pole stages
    ``g_k / (1 - a_k z^-1)``, so ``H_k(z) = g_k^4 / (1 - a_k z^-1)^4`` with
    ``a_k = lambda_k exp(i beta_k)``, ``lambda_k = exp(-2 pi b_k / fs)``,
    ``beta_k = 2 pi f_k / fs``, ``b_k = ERB(f_k) / a_gamma`` (Hohmann eqs 1, 10, 13, 14) and
    ``g_k^4 = 2 (1 - lambda_k)^4``, which gives the real part unit gain at ``f_k``. Splitting the
    gain evenly over the stages keeps every intermediate signal near unit gain.

    Parameters
    ----------
    frequencies : array_like
        Centre frequencies in Hz, each in (0, fs/2).
    fs : float
        Sampling rate in Hz.

    Returns
    -------
    poles : ndarray (n,), complex
        ``a_k``.
    stage_gain : ndarray (n,)
        ``g_k``.

    Examples
    --------
    >>> poles, gain = gammatone_coefficients([1000.0], 44100.0)
    >>> round(float(abs(poles[0])), 4), round(float(gain[0] ** 4 / (1 - abs(poles[0])) ** 4), 6)
    (0.9809, 2.0)
    """
    f = np.asarray(frequencies, dtype=float).reshape(-1)
    if f.size == 0 or np.any(f <= 0) or np.any(f >= fs / 2):
        raise ConfigError(f"gammatone centre frequencies must lie in (0, {fs / 2:g}) Hz, got "
                          f"{f.tolist()}")
    b = erb_bandwidth(f) / _A_GAMMA
    lam = np.exp(-2.0 * np.pi * b / fs)
    poles = lam * np.exp(2j * np.pi * f / fs)
    stage_gain = 2.0 ** (1.0 / _ORDER) * (1.0 - lam)
    return poles, stage_gain


def gammatone_impulse_response(frequencies, fs: float, n_samples: int) -> np.ndarray:
    """Closed-form complex impulse responses ``h_k[n] = g_k^4 C(n+3, 3) a_k^n`` (n >= 0).

    The real part is the gammatone filter's impulse response, the magnitude its envelope
    (``t^3 exp(-2 pi b t)``, the gammatone shape of Patterson et al. 1988).

    Examples
    --------
    >>> h = gammatone_impulse_response([1000.0], 44100.0, 4096)
    >>> h.shape, bool(abs(h[0, 0].real - gammatone_coefficients([1000.0], 44100.0)[1][0] ** 4)
    ...                 < 1e-15)
    ((1, 4096), True)
    """
    poles, gain = gammatone_coefficients(frequencies, fs)
    n = np.arange(int(n_samples))
    binomial = (n + 1.0) * (n + 2.0) * (n + 3.0) / 6.0
    return (gain[:, None] ** _ORDER) * binomial[None, :] * poles[:, None] ** n[None, :]


# -- state ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BinauralLooks:
    """The multiple-looks buffer: every selected cue of the last ``looks_s`` seconds.

    All arrays are 1-D with one entry per look: ``t`` (s), ``channel`` (index), ``tau`` (s),
    ``ild`` (dB) and ``ic`` (interaural coherence).
    """

    t: np.ndarray
    channel: np.ndarray
    tau: np.ndarray
    ild: np.ndarray
    ic: np.ndarray

    @staticmethod
    def empty() -> BinauralLooks:
        """A buffer with no looks."""
        z = np.zeros(0)
        return BinauralLooks(z, np.zeros(0, dtype=np.int64), z, z, z)

    def __len__(self) -> int:
        return int(self.t.size)

    def appended(self, other: BinauralLooks, t_min: float) -> BinauralLooks:
        """Looks of both buffers newer than ``t_min`` (s)."""
        joined = [np.concatenate([getattr(self, n), getattr(other, n)]) for n in
                  ("t", "channel", "tau", "ild", "ic")]
        keep = joined[0] > t_min
        return BinauralLooks(*(a[keep] for a in joined))


@dataclass(frozen=True)
class BinauralState:
    """Everything the processor carries from one buffer to the next (immutable).

    Attributes
    ----------
    n_samples : int
        Input samples processed so far (per ear); ``n_samples / fs`` is the stream time (s).
    gammatone : ndarray (m, 2, 4, 2)
        Outputs of the four complex one-pole stages of each channel and ear (real, imaginary).
    lowpass : ndarray (m, 2, sections, 2)
        State of the inner-hair-cell low-pass (SciPy's ``sosfilt`` convention).
    n_nap : int
        NAP samples produced so far.
    nap_tail : ndarray (m, 2, M)
        Last ``M`` NAP samples of each channel and ear (the lag history).
    xcorr : ndarray (m, 2M + 1)
        Exponentially windowed cross products ``a_12`` at every lag.
    levels : ndarray (m, 4)
        Exponentially windowed ``x'_1``, ``x'_2``, ``x'_1^2`` and ``x'_2^2``.
    level_tail : ndarray (m, 4, M)
        The last ``M`` values of ``levels`` (the levels at the lagged offsets).
    floor_db : float
        Noise floor tracked by the adaptive gate (dB).
    warm_from_nap : int
        First NAP sample whose looks may be selected (2 T after the stream start or after the
        last gated buffer: until then the windows hold a few samples only).
    looks : BinauralLooks
        The multiple-looks buffer.
    """

    n_samples: int
    gammatone: np.ndarray
    lowpass: np.ndarray
    n_nap: int
    nap_tail: np.ndarray
    xcorr: np.ndarray
    levels: np.ndarray
    level_tail: np.ndarray
    floor_db: float
    warm_from_nap: int = 0
    looks: BinauralLooks = field(default_factory=BinauralLooks.empty)


def init_state(config: BinauralConfig) -> BinauralState:
    """The processor's state before any sound (silence so far, empty multiple-looks buffer)."""
    m, lags = config.n_channels, config.max_lag
    return BinauralState(
        n_samples=0,
        gammatone=np.zeros((m, 2, _ORDER, 2)),
        lowpass=np.zeros((m, 2, config.lowpass_order // 2, 2)),
        n_nap=0,
        nap_tail=np.zeros((m, 2, lags)),
        xcorr=np.zeros((m, 2 * lags + 1)),
        levels=np.zeros((m, 4)),
        level_tail=np.zeros((m, 4, lags)),
        floor_db=config.e0_db - config.adaptive_margin_db,
        warm_from_nap=_warmup_samples(config),
    )


# -- outputs ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class BinauralCue:
    """The binaural measurement of one sound source at one time (eq. 2.6).

    Attributes
    ----------
    t : float
        Time of the measurement (end of the buffer), s from the start of the stream.
    tau : float
        Interaural time difference (s), positive when the left ear leads.
    ic : float
        Mean interaural coherence ``c12`` of the looks that support the source, in [0, 1].
    ild : ndarray (m,)
        Interaural level difference per channel (dB, physical scale), positive when the left
        ear is louder; NaN for a channel with no selected cue in the multiple-looks buffer.
    saliency : float
        Fraction of the looks (averaged over channels) that support this source, in [0, 1].
    frequencies : ndarray (m,)
        Centre frequencies ``f_c^k`` of the channels (Hz).
    n_looks : int
        Number of looks that support the source.
    """

    t: float
    tau: float
    ic: float
    ild: np.ndarray
    saliency: float
    frequencies: np.ndarray
    n_looks: int = 0

    @property
    def z(self) -> np.ndarray:
        """The measurement vector ``Z = [tau, dL(f_1) ... dL(f_m)]`` (eq. 2.6; s, then dB)."""
        return np.concatenate([[self.tau], self.ild])


@dataclass(frozen=True)
class BinauralFrame:
    """What the processor reports for one buffer.

    Attributes
    ----------
    t : float
        End time of the buffer (s).
    energy_db : float
        ``E_avg`` of eq. 2.5 as the mean square of the two ear signals, dB re 1.
    threshold_db : float
        The gate threshold ``E0`` in force for this buffer (dB).
    active : bool
        Whether the buffer passed the gate (its cues were collected).
    cues : tuple of BinauralCue
        Detected sources, most salient first (empty when gated).
    n_looks : int
        Looks in the multiple-looks buffer after this buffer.
    summary : ndarray
        The summary cross-correlogram over :attr:`BinauralConfig.itd_edges` (sum over channels
        of each channel's normalised ITD histogram; zeros when gated).
    """

    t: float
    energy_db: float
    threshold_db: float
    active: bool
    cues: tuple[BinauralCue, ...]
    n_looks: int
    summary: np.ndarray


# -- the pure step ----------------------------------------------------------------------------


def process_buffer(
    config: BinauralConfig,
    state: BinauralState,
    left,
    right,
    *,
    parallel: bool = False,
) -> tuple[BinauralState, BinauralFrame]:
    """Process one buffer of both ears; return the new state and the buffer's frame.

    Parameters
    ----------
    config : BinauralConfig
        Processor parameters.
    state : BinauralState
        State after the previous buffer (:func:`init_state` for the first); not modified.
    left, right : array_like, shape (n,)
        The ear signals of this buffer (same length, any length >= 1), in a linear unit
        (normalised full scale or pascals; ``e0_db`` is in dB re 1 of that unit squared).
    parallel : bool
        Run the channels on all cores (Numba threads); the result is the same.

    Returns
    -------
    state : BinauralState
        The state after this buffer.
    frame : BinauralFrame
        Energy, gate decision and the detected sources of this buffer.

    Raises
    ------
    ConfigError
        If the buffers are not 1-D, differ in length, are empty or contain non-finite values.
    """
    x = _check_buffers(left, right)
    n = x.shape[1]
    t_end = (state.n_samples + n) / config.fs

    energy_db = 10.0 * math.log10(max(float(np.mean(x * x)), _TINY))
    threshold_db, floor_db = _gate(config, state.floor_db, energy_db, n / config.fs)
    active = energy_db > threshold_db

    nap, gammatone, lowpass, _ = _run_cochlea(config, state, x, parallel, keep_bm=False)
    corr = _run_binaural(config, state, nap, parallel)
    fresh = corr.pop("looks")
    warm_from_nap = state.warm_from_nap
    if not active:  # a gated buffer is labelled noise: its cues are not collected (eq. 2.5)
        fresh = BinauralLooks.empty()
        # after a gated stretch (silence, background) the windows must fill again
        warm_from_nap = corr["n_nap"] + _warmup_samples(config)
    looks = state.looks.appended(fresh, t_end - config.looks_s)
    new_state = replace(state, n_samples=state.n_samples + n, gammatone=gammatone,
                        lowpass=lowpass, floor_db=floor_db, looks=looks,
                        warm_from_nap=warm_from_nap, **corr)
    if active:
        cues, summary = _sources(config, looks, t_end)
    else:
        cues, summary = (), np.zeros(config.itd_edges.size - 1)
    frame = BinauralFrame(t=t_end, energy_db=energy_db, threshold_db=threshold_db,
                          active=bool(active), cues=cues, n_looks=len(looks), summary=summary)
    return new_state, frame


def basilar_membrane(config: BinauralConfig, left, right) -> np.ndarray:
    """Complex gammatone output of both ears from silence, shape ``(m, 2, n)``.

    The real part is basilar membrane motion in each channel, the magnitude its envelope
    (Hohmann 2002); the same filters the processor runs (Fig. 2.6, cochlear unit).
    """
    x = _check_buffers(left, right)
    _, _, _, bm = _run_cochlea(config, init_state(config), x, False, keep_bm=True)
    return bm[..., 0] + 1j * bm[..., 1]


def neural_activity_pattern(config: BinauralConfig, left, right) -> np.ndarray:
    """Decimated NAP ``x'_i`` of both ears from silence, shape ``(m, 2, n_nap)`` (sec. 2.2.2).

    Envelope compression, half-wave rectification, squaring and low-pass of
    :func:`basilar_membrane`, sampled at :attr:`BinauralConfig.nap_fs`.
    """
    x = _check_buffers(left, right)
    nap, _, _, _ = _run_cochlea(config, init_state(config), x, False, keep_bm=False)
    return nap


def _check_buffers(left, right) -> np.ndarray:
    arrays = []
    for name, value in (("left", left), ("right", right)):
        a = np.asarray(value, dtype=float)
        if a.ndim != 1 or a.size == 0:
            raise ConfigError(f"{name} must be a non-empty 1-D array of samples, got shape "
                              f"{a.shape}")
        if not np.all(np.isfinite(a)):
            raise ConfigError(f"{name} contains non-finite samples (NaN or inf)")
        arrays.append(a)
    if arrays[0].size != arrays[1].size:
        raise ConfigError(f"left and right must have the same length, got {arrays[0].size} "
                          f"and {arrays[1].size}")
    return np.ascontiguousarray(np.stack(arrays))


def _run_cochlea(config: BinauralConfig, state: BinauralState, x: np.ndarray, parallel: bool,
                 *, keep_bm: bool):
    coef, lane_channel, lane_ear = config._lanes
    d = config.decimation
    n = x.shape[1]
    start = (-state.n_samples) % d  # first sample of this buffer on the global NAP grid
    n_out = max(0, -(-(n - start) // d))
    gammatone = state.gammatone.copy()
    lowpass = state.lowpass.copy()
    nap = np.empty((config.n_channels, 2, n_out))
    bm = np.empty((config.n_channels, 2, n, 2) if keep_bm else (0, 0, 0, 0))
    kernel = _kernels(parallel)[0]
    kernel(x, coef, lane_channel, lane_ear, config._lowpass_sos, config._power, d, start,
           gammatone, lowpass, nap, bm)
    return nap, gammatone, lowpass, bm


def _run_binaural(config: BinauralConfig, state: BinauralState, nap: np.ndarray,
                  parallel: bool) -> dict:
    m, lag_max, n = config.n_channels, config.max_lag, nap.shape[2]
    history = np.concatenate([state.nap_tail, nap], axis=-1)
    # the kernel's time-major layouts (channels last): ear histories, lags, levels
    ear1 = np.ascontiguousarray(history[:, 0].T)
    ear2 = np.ascontiguousarray(history[:, 1].T)
    level_history = np.empty((4, lag_max + n, m))
    level_history[:, :lag_max] = state.level_tail.transpose(1, 2, 0)
    xcorr = np.ascontiguousarray(state.xcorr.T)
    levels = np.ascontiguousarray(state.levels.T)
    hop = config.look_hop
    first = (-state.n_nap) % hop
    n_looks = max(0, -(-(n - first) // hop))
    tau = np.empty((m, n_looks))
    ild = np.empty((m, n_looks))
    ic = np.empty((m, n_looks))
    ok = np.zeros((m, n_looks), dtype=np.bool_)
    kernel = _kernels(parallel)[1]
    # looks while the exponential windows still fill (the first 2 T of the stream or after a
    # gated buffer) compare a few samples only and are trivially coherent: not selected
    warmup = state.warm_from_nap - state.n_nap
    kernel(ear1, ear2, lag_max, config.alpha, first, hop, config.nap_fs, config.compression,
           config.c0, config.coherence_floor_removed, warmup, xcorr, levels, level_history,
           tau, ild, ic, ok)
    channel = np.broadcast_to(np.arange(m)[:, None], ok.shape)
    t = np.broadcast_to((state.n_nap + first + hop * np.arange(n_looks))[None, :]
                        / config.nap_fs, ok.shape)
    looks = BinauralLooks(t=t[ok].astype(float), channel=channel[ok].astype(np.int64),
                          tau=tau[ok], ild=ild[ok], ic=ic[ok])
    return {
        "n_nap": state.n_nap + n,
        "nap_tail": np.ascontiguousarray(history[..., history.shape[-1] - lag_max:]),
        "xcorr": np.ascontiguousarray(xcorr.T),
        "levels": np.ascontiguousarray(levels.T),
        "level_tail": np.ascontiguousarray(level_history[:, n:].transpose(2, 0, 1)),
        "looks": looks,
    }


# -- compiled kernels -------------------------------------------------------------------------
# The recursions below run sample by sample with different coefficients per channel, which no
# SciPy call does for a whole filterbank at once (sosfilt and lfilter take one filter per call,
# and their per-call overhead alone would exceed the real-time budget at 50 ms buffers), so
# they are compiled with Numba. Each is checked against SciPy / closed forms in the tests.


# Single-precision constants of the compression kernel (Numba freezes NumPy scalars as typed
# constants, so its arithmetic stays in float32).
_ONE32, _HALF32, _TWO32 = np.float32(1.0), np.float32(0.5), np.float32(2.0)
_SQRT2_32 = np.float32(math.sqrt(2.0))
_LOG2E_32, _LN2_32 = np.float32(1.0 / math.log(2.0)), np.float32(math.log(2.0))
_THIRD32, _FIFTH32, _SEVENTH32 = np.float32(1 / 3), np.float32(1 / 5), np.float32(1 / 7)
_INV_FACT32 = tuple(np.float32(1.0 / math.factorial(k)) for k in range(8))
_ROUND32 = np.float32(1024.5)
_TINY_POWER = 1e-30  # |y|^2 below this (amplitude 1e-15) is numerical noise: no activity
_CHUNK = 256  # samples per pass of the cochlear kernel: its work arrays stay in the L2 cache
_LANE_BLOCK = 8  # lanes (channel-ear streams) per thread of the parallel cochlear kernel


@intrinsic
def _float32_bits(typingctx, value):  # pragma: no cover - compiled by numba
    """The IEEE-754 bits of a float32 as an int32 (a register bitcast, vectorisable)."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], llvm_ir.IntType(32))
    return numba.types.int32(numba.types.float32), codegen


@intrinsic
def _bits_float32(typingctx, bits):  # pragma: no cover - compiled by numba
    """The float32 whose IEEE-754 bits are the int32 ``bits``."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], llvm_ir.FloatType())
    return numba.types.float32(numba.types.int32), codegen


def _power_parts(exponent: float) -> tuple[np.float32, np.float32, np.float32]:
    """``exponent`` as float32 ``(hi, lo, full)``: ``hi`` has 12 significant bits, so that
    ``hi * e`` is exact in float32 for every binary exponent ``e`` of a float32."""
    hi = round(exponent * 4096.0) / 4096.0
    return np.float32(hi), np.float32(exponent - hi), np.float32(exponent)


@numba.njit(cache=True, error_model="numpy")
def _power32(values, hi, lo, exponent):  # pragma: no cover - compiled by numba
    """``values <- values ** exponent`` in place, float32, for positive normal ``values``.

    ``v = m 2^e`` (m in [sqrt(1/2), sqrt(2))) is read off the bits; ``log2 m`` comes from the
    atanh series ``ln m = 2 (z + z^3/3 + z^5/5 + z^7/7)``, ``z = (m - 1) / (m + 1)``; the result
    ``2^y``, ``y = exponent (e + log2 m)``, is ``2^j exp((y - j) ln 2)`` with ``j = round(y)``
    (``hi e - j`` exact), a degree-7 Taylor polynomial and ``2^j`` built from its bits.
    Relative error about 2e-7 (float32 rounding). Written out because Numba calls scalar libm
    ``log``/``exp`` (no vector math library is installed), which cost half of the cochlear
    stage; this loop compiles to SIMD code.
    """
    for i in range(values.size):
        bits = _float32_bits(values[i])
        e = np.float32((bits >> 23) - 127)
        m = _bits_float32((bits & 0x007FFFFF) | 0x3F800000)  # in [1, 2)
        big = m > _SQRT2_32
        m = _HALF32 * m if big else m
        e = e + _ONE32 if big else e
        z = (m - _ONE32) / (m + _ONE32)
        z2 = z * z
        log2_m = (_TWO32 * z * (_ONE32 + z2 * (_THIRD32 + z2 * (_FIFTH32 + z2 * _SEVENTH32)))
                  * _LOG2E_32)
        whole = hi * e
        rest = lo * e + exponent * log2_m
        j = np.int32(whole + rest + _ROUND32) - 1024  # round(y), |y| < 1024
        x = ((whole - np.float32(j)) + rest) * _LN2_32  # |x| <= ln(2) / 2
        x2 = x * x
        poly = ((_ONE32 + x) + x2 * ((_INV_FACT32[2] + x * _INV_FACT32[3])
                + x2 * ((_INV_FACT32[4] + x * _INV_FACT32[5])
                        + x2 * (_INV_FACT32[6] + x * _INV_FACT32[7]))))
        values[i] = poly * _bits_float32((j + 127) << 23)


@numba.njit(cache=True, error_model="numpy")
def _cochlea_lanes(x, coef, lane_channel, lane_ear, sos, power, decimation, start, gt, lp, nap,
                   bm, lane0, lane1):  # pragma: no cover - compiled by numba
    """Lanes ``lane0 .. lane1`` (channel-ear streams) of the cochlear unit for one buffer.

    gammatone -> envelope compression, half-wave rectification, squaring -> low-pass ->
    decimation, with the lanes in the innermost loops (SIMD across channels) and time in
    chunks of ``_CHUNK`` samples. ``coef`` rows: pole real and imaginary parts, stage gain, and
    the stage gain masked to the left-ear and to the right-ear lanes (the first stage's input
    ``g x`` is ``g_left x_left + g_right x_right``, exact since the other term is zero).
    """
    n = x.shape[1]
    width = lane1 - lane0
    n_sections = sos.shape[0]
    hi, lo, exponent = power
    keep_bm = bm.shape[2] > 0
    c = np.ascontiguousarray(coef[:, lane0:lane1])
    st = np.empty((8, width))  # real and imaginary parts of the four stages
    z = np.empty((n_sections, 2, width))
    for w in range(width):
        k, e = lane_channel[lane0 + w], lane_ear[lane0 + w]
        for q in range(4):
            st[2 * q, w] = gt[k, e, q, 0]
            st[2 * q + 1, w] = gt[k, e, q, 1]
        for q in range(n_sections):
            z[q, 0, w] = lp[k, e, q, 0]
            z[q, 1, w] = lp[k, e, q, 1]
    amplitude = np.empty((_CHUNK, width))
    envelope = np.empty((_CHUNK, width), dtype=np.float32)
    flat_envelope = envelope.reshape(_CHUNK * width)
    j = 0
    countdown = start  # samples until the next one on the NAP grid
    for t0 in range(0, n, _CHUNK):
        length = min(_CHUNK, n - t0)
        for t in range(length):
            x_left = x[0, t0 + t]
            x_right = x[1, t0 + t]
            for w in range(width):
                # four complex one-pole stages u <- a u + g * input (Hohmann 2002 eq. 1)
                ar, ai, g = c[0, w], c[1, w], c[2, w]
                r0, i0, r1, i1 = st[0, w], st[1, w], st[2, w], st[3, w]
                r2, i2, r3, i3 = st[4, w], st[5, w], st[6, w], st[7, w]
                nr = ar * r0 - ai * i0 + (c[3, w] * x_left + c[4, w] * x_right)
                i0 = ar * i0 + ai * r0
                r0 = nr
                nr = ar * r1 - ai * i1 + g * r0
                i1 = ar * i1 + ai * r1 + g * i0
                r1 = nr
                nr = ar * r2 - ai * i2 + g * r1
                i2 = ar * i2 + ai * r2 + g * i1
                r2 = nr
                nr = ar * r3 - ai * i3 + g * r2
                i3 = ar * i3 + ai * r3 + g * i2
                r3 = nr
                st[0, w], st[1, w], st[2, w], st[3, w] = r0, i0, r1, i1
                st[4, w], st[5, w], st[6, w], st[7, w] = r2, i2, r3, i3
                # inner hair cell: r3 |y|^(c - 1) compresses the envelope |y| to |y|^c and
                # keeps the fine structure; half-wave rectified and squared, r3^2 |y|^(2(c-1))
                power = r3 * r3 + i3 * i3
                active = (r3 > 0.0) & (power > _TINY_POWER)
                amplitude[t, w] = r3 if active else 0.0
                envelope[t, w] = np.float32(power) if active else _ONE32
            if keep_bm:
                for w in range(width):
                    k, e = lane_channel[lane0 + w], lane_ear[lane0 + w]
                    bm[k, e, t0 + t, 0] = st[6, w]
                    bm[k, e, t0 + t, 1] = st[7, w]
        _power32(flat_envelope[:length * width], hi, lo, exponent)
        for t in range(length):
            for w in range(width):
                a = amplitude[t, w]
                amplitude[t, w] = a * a * np.float64(envelope[t, w])
            for q in range(n_sections):  # low-pass, transposed direct form II as sosfilt's
                b0, b1, b2 = sos[q, 0], sos[q, 1], sos[q, 2]
                a1, a2 = sos[q, 4], sos[q, 5]
                for w in range(width):
                    s = amplitude[t, w]
                    y = b0 * s + z[q, 0, w]
                    z[q, 0, w] = b1 * s - a1 * y + z[q, 1, w]
                    z[q, 1, w] = b2 * s - a2 * y
                    amplitude[t, w] = y
            if countdown == 0:
                for w in range(width):
                    nap[lane_channel[lane0 + w], lane_ear[lane0 + w], j] = amplitude[t, w]
                j += 1
                countdown = decimation
            countdown -= 1
    for w in range(width):
        k, e = lane_channel[lane0 + w], lane_ear[lane0 + w]
        for q in range(4):
            gt[k, e, q, 0] = st[2 * q, w]
            gt[k, e, q, 1] = st[2 * q + 1, w]
        for q in range(n_sections):
            lp[k, e, q, 0] = z[q, 0, w]
            lp[k, e, q, 1] = z[q, 1, w]


@numba.njit(cache=True, error_model="numpy")
def _binaural_lanes(ear1, ear2, lag_max, alpha, first, hop, nap_fs, compression, c0, expand,
                    warmup, acc, levels, level_history, tau, ild, ic, ok, k0,
                    k1):  # pragma: no cover - compiled by numba
    """Running normalised cross-correlation of channels ``k0 .. k1`` and their looks.

    Faller & Merimaa's ``a12(n, m) <- (1 - alpha) a12 + alpha x1(n - d1) x2(n - d2)`` with
    ``d1 = max(m, 0)``, ``d2 = max(-m, 0)``; the windowed powers and levels at the same offsets
    are the windowed powers and levels of each ear delayed by ``d1`` or ``d2`` (the window is
    linear and time invariant), read from their recent history. Arrays are time-major with the
    channels last (``ear1[t, k]``, ``acc[lag, k]``, ``level_history[q, t, k]``) so that the
    innermost loops run across channels (SIMD lanes); lag index ``li = lag_max + m``, ``m > 0``
    delays ear 1 by ``m``, ``m < 0`` delays ear 2 by ``-m``.
    """
    n_lags = 2 * lag_max + 1
    n = ear1.shape[0] - lag_max
    width = k1 - k0
    keep = 1.0 - alpha
    gamma = np.empty((n_lags, width))
    best = np.empty(width, dtype=np.int64)
    countdown = first  # NAP samples until the next look
    j = -1
    for t in range(n):
        pos = lag_max + t
        for m in range(lag_max + 1):  # ear 1 delayed by m (and m = 0)
            li = lag_max + m
            for k in range(k0, k1):
                acc[li, k] = keep * acc[li, k] + (alpha * ear2[pos, k]) * ear1[pos - m, k]
        for m in range(1, lag_max + 1):  # ear 2 delayed by m
            li = lag_max - m
            for k in range(k0, k1):
                acc[li, k] = keep * acc[li, k] + (alpha * ear1[pos, k]) * ear2[pos - m, k]
        for k in range(k0, k1):
            a1 = alpha * ear1[pos, k]
            a2 = alpha * ear2[pos, k]
            levels[0, k] = keep * levels[0, k] + a1
            levels[1, k] = keep * levels[1, k] + a2
            levels[2, k] = keep * levels[2, k] + a1 * ear1[pos, k]
            levels[3, k] = keep * levels[3, k] + a2 * ear2[pos, k]
            for q in range(4):
                level_history[q, pos, k] = levels[q, k]
        if countdown != 0:
            countdown -= 1
            continue
        countdown = hop - 1
        j += 1
        # normalised correlation at every lag, and its (first) largest value per channel
        for li in range(n_lags):
            d1 = li - lag_max if li > lag_max else 0
            d2 = lag_max - li if li < lag_max else 0
            for k in range(k0, k1):
                power = level_history[2, pos - d1, k] * level_history[3, pos - d2, k]
                gamma[li, k - k0] = acc[li, k] / math.sqrt(power) if power > 1e-300 else 0.0
        for w in range(width):
            best[w] = 0
        for li in range(1, n_lags):
            for w in range(width):
                if gamma[li, w] > gamma[best[w], w]:
                    best[w] = li
        for k in range(k0, k1):
            w = k - k0
            b = best[w]
            interior = 0 < b < n_lags - 1
            offset = 0.0
            peak = gamma[b, w]
            if interior:
                g0, g1, g2 = gamma[b - 1, w], gamma[b, w], gamma[b + 1, w]
                curvature = g0 - 2.0 * g1 + g2
                if curvature < -1e-12:  # parabola through the three samples around the peak
                    offset = min(0.5, max(-0.5, 0.5 * (g0 - g2) / curvature))
                    peak = g1 - 0.25 * (g0 - g2) * offset
            d1 = b - lag_max if b > lag_max else 0
            d2 = lag_max - b if b < lag_max else 0
            l1 = level_history[0, pos - d1, k]
            l2 = level_history[1, pos - d2, k]
            tau[k, j] = (b - lag_max + offset) / nap_fs
            valid = l1 > 1e-300 and l2 > 1e-300
            coherence = min(1.0, max(0.0, peak))
            if expand and valid:
                # the normalised correlation of independent signals with these windowed means
                # and powers: the floor a of the range [a, 1] the rectified NAP compresses IC
                floor = l1 * l2 / math.sqrt(level_history[2, pos - d1, k]
                                            * level_history[3, pos - d2, k])
                coherence = (max(0.0, min(1.0, (peak - floor) / (1.0 - floor)))
                             if floor < 1.0 - 1e-9 else 0.0)
            ic[k, j] = coherence
            ild[k, j] = 10.0 * math.log10(l1 / l2) / compression if valid else 0.0
            ok[k, j] = interior and valid and coherence > c0 and t >= warmup


@numba.njit(cache=True)
def _cochlea_serial(x, coef, lane_channel, lane_ear, sos, power, decimation, start, gt, lp, nap,
                    bm):  # pragma: no cover - compiled by numba
    _cochlea_lanes(x, coef, lane_channel, lane_ear, sos, power, decimation, start, gt, lp, nap,
                   bm, 0, lane_channel.size)


@numba.njit(cache=True, parallel=True)
def _cochlea_parallel(x, coef, lane_channel, lane_ear, sos, power, decimation, start, gt, lp,
                      nap, bm):  # pragma: no cover - compiled by numba
    n_lanes = lane_channel.size
    for block in numba.prange((n_lanes + _LANE_BLOCK - 1) // _LANE_BLOCK):
        _cochlea_lanes(x, coef, lane_channel, lane_ear, sos, power, decimation, start, gt, lp,
                       nap, bm, block * _LANE_BLOCK, min(n_lanes, (block + 1) * _LANE_BLOCK))


@numba.njit(cache=True)
def _binaural_serial(ear1, ear2, lag_max, alpha, first, hop, nap_fs, compression, c0, expand,
                     warmup, acc, levels, level_history, tau, ild, ic,
                     ok):  # pragma: no cover - compiled by numba
    _binaural_lanes(ear1, ear2, lag_max, alpha, first, hop, nap_fs, compression, c0, expand,
                    warmup, acc, levels, level_history, tau, ild, ic, ok, 0, ear1.shape[1])


@numba.njit(cache=True, parallel=True)
def _binaural_parallel(ear1, ear2, lag_max, alpha, first, hop, nap_fs, compression, c0, expand,
                       warmup, acc, levels, level_history, tau, ild, ic,
                       ok):  # pragma: no cover - compiled by numba
    m = ear1.shape[1]
    for block in numba.prange((m + _LANE_BLOCK - 1) // _LANE_BLOCK):
        _binaural_lanes(ear1, ear2, lag_max, alpha, first, hop, nap_fs, compression, c0,
                        expand, warmup, acc, levels, level_history, tau, ild, ic, ok,
                        block * _LANE_BLOCK, min(m, (block + 1) * _LANE_BLOCK))


def _kernels(parallel: bool):
    """The compiled (cochlea, binaural) kernels; Numba compiles them on first use and caches
    them on disk."""
    if parallel:
        return _cochlea_parallel, _binaural_parallel
    return _cochlea_serial, _binaural_serial


def _warmup_samples(config: BinauralConfig) -> int:
    """NAP samples the exponential windows need to fill (2 time constants)."""
    return math.ceil(2.0 * config.time_constant_s * config.nap_fs)


def _gate(config: BinauralConfig, floor_db: float, energy_db: float,
          duration_s: float) -> tuple[float, float]:
    """The threshold ``E0`` for this buffer and the updated noise floor (eq. 2.5)."""
    lowest = config.e0_db - config.adaptive_margin_db
    if config.gate == "fixed":
        return config.e0_db, floor_db
    threshold = max(config.e0_db, floor_db + config.adaptive_margin_db)
    if energy_db < floor_db:
        new_floor = energy_db
    else:
        new_floor = min(energy_db, floor_db + config.adaptive_rise_db_per_s * duration_s)
    return threshold, max(new_floor, lowest)


def _sources(config: BinauralConfig, looks: BinauralLooks,
             t: float) -> tuple[tuple[BinauralCue, ...], np.ndarray]:
    """Summary cross-correlogram, its most salient peaks and Z per source (Fig. 2.7, eq. 2.6).

    Everything is computed from per-channel, per-ITD-bin sums of the looks (counts and sums of
    tau, ILD and IC), one pass over the multiple-looks buffer. The summary is taken over the
    ITD channels (see :attr:`BinauralConfig.itd_channels`); a source's cues in them are the
    looks in the bins whose centres lie within ``itd_match_s`` of its ITD. For the ILD of each
    channel, the channel's own histogram mode nearest to the source's ITD is found ("a search
    is made across each frequency band to find the closest ITD and its ILD pair", sec. 2.2.2)
    and the looks within ``itd_match_s`` of that mode are averaged: a real head's ITD changes
    with frequency (by up to 1.5x between low and high frequencies), so a channel's cues of one
    source need not sit at the reference ITD.
    """
    edges = config.itd_edges
    width = config.histogram_bin_s
    n_bins, m = edges.size - 1, config.n_channels
    if len(looks) == 0:
        return (), np.zeros(n_bins)
    # per channel and ITD bin: number of looks and sums of tau, ILD and IC (rows of `sums`)
    sums = _histograms(looks.tau, looks.channel, looks.ild, looks.ic, float(edges[0]), width,
                       m, n_bins)
    count, tau_sum, ild_sum, ic_sum = sums
    per_channel = np.maximum(count.sum(axis=1), 1.0)
    itd = config.itd_channels
    count_itd, per_channel_itd = count[itd], per_channel[itd]
    summary = (count_itd / per_channel_itd[:, None]).sum(axis=0)
    sigma = max(0.5, 0.5 * config.itd_match_s / width)
    # the summary and each channel's histogram smoothed in one call (row by row)
    smoothed = scipy.ndimage.gaussian_filter1d(np.vstack([count, summary[None, :]]), sigma,
                                               axis=1, mode="constant")
    channel_smooth, smooth = smoothed[:m], smoothed[m]
    distance = max(1, round(config.min_source_separation_s / width))
    order = _peaks(smooth, distance)
    centres = 0.5 * (edges[:-1] + edges[1:])
    # each channel's histogram modes: local maxima of its smoothed ITD histogram
    before = np.concatenate([np.zeros((m, 1)), channel_smooth[:, :-1]], axis=1)
    after = np.concatenate([channel_smooth[:, 1:], np.zeros((m, 1))], axis=1)
    is_mode = (channel_smooth > before) & (channel_smooth >= after) & (channel_smooth > 0)
    has_mode = is_mode.any(axis=1)
    tau_itd, ic_itd = tau_sum[itd], ic_sum[itd]
    cues: list[BinauralCue] = []
    for peak in order:
        window = np.abs(centres - centres[peak]) <= config.itd_match_s
        total = count_itd[:, window].sum()
        if total == 0:
            continue
        tau = float(tau_itd[:, window].sum() / total)
        window = np.abs(centres - tau) <= config.itd_match_s  # re-centred on the cues' mean
        support = count_itd[:, window].sum(axis=1)
        if support.sum() == 0:
            continue
        saliency = float(np.mean(support / per_channel_itd))
        if saliency < config.min_saliency:
            continue
        if any(abs(tau - c.tau) < config.min_source_separation_s for c in cues):
            continue
        # per channel, the mode nearest the source's ITD and the looks around it
        mode = np.argmin(np.where(is_mode, np.abs(centres - tau)[None, :], np.inf), axis=1)
        near = np.abs(centres[None, :] - centres[mode][:, None]) <= config.itd_match_s
        near &= has_mode[:, None]
        n_near = (count * near).sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            ild = np.where(n_near > 0, (ild_sum * near).sum(axis=1) / n_near, np.nan)
        cues.append(BinauralCue(
            t=t, tau=tau, ic=float(ic_itd[:, window].sum() / support.sum()), ild=ild,
            saliency=saliency, frequencies=config.frequencies, n_looks=int(support.sum()),
        ))
        if len(cues) == config.max_sources:
            break
    cues.sort(key=lambda c: -c.saliency)
    return tuple(cues), summary


@numba.njit(cache=True)
def _histograms(tau, channel, ild, ic, first_edge, width, n_channels,
                n_bins):  # pragma: no cover - compiled by numba
    """Looks per (channel, ITD bin) and their sums of tau, ILD and IC, shape (4, m, bins).

    One pass in the looks' order (the sums equal ``numpy.bincount``'s); a look beyond the
    outer edges counts in the outer bin.
    """
    out = np.zeros((4, n_channels, n_bins))
    for i in range(tau.size):
        b = min(max(int(math.floor((tau[i] - first_edge) / width)), 0), n_bins - 1)
        k = channel[i]
        out[0, k, b] += 1.0
        out[1, k, b] += tau[i]
        out[2, k, b] += ild[i]
        out[3, k, b] += ic[i]
    return out


def _peaks(values: np.ndarray, distance: int) -> np.ndarray:
    """Indices of the local maxima of ``values`` (edges included), highest first."""
    if not np.any(values > 0):
        return np.zeros(0, dtype=np.int64)
    peaks, _ = scipy.signal.find_peaks(np.concatenate([[0.0], values, [0.0]]),
                                       distance=distance)
    peaks = peaks - 1
    return peaks[np.argsort(-values[peaks], kind="stable")]


# -- conveniences -----------------------------------------------------------------------------


class BinauralProcessor:
    """Streaming binaural processor: feed buffers, get the cues of each (Fig. 2.6).

    A thin holder of a :class:`BinauralConfig` and a :class:`BinauralState` around the pure
    :func:`process_buffer`; the pure perception pipeline carries :attr:`state` itself.

    Parameters
    ----------
    fs : float
        Sampling rate (Hz).
    n_channels, f_lo, f_hi, c0 : see :class:`BinauralConfig`.
    parallel : bool
        Spread the channels over all cores (same results).
    **options
        Any other :class:`BinauralConfig` field.

    Examples
    --------
    >>> import numpy as np
    >>> proc = BinauralProcessor(16000, n_channels=8)
    >>> proc.process(np.zeros(800), np.zeros(800))   # silence is gated
    []
    >>> proc.last_frame.active
    False
    """

    def __init__(self, fs: float, n_channels: int = 16, f_lo: float = 100.0,
                 f_hi: float | None = None, c0: float = 0.98, *, parallel: bool = False,
                 **options) -> None:
        self.config = BinauralConfig(fs=fs, n_channels=n_channels, f_lo=f_lo, f_hi=f_hi, c0=c0,
                                     **options)
        self.parallel = bool(parallel)
        self.state = init_state(self.config)
        self.last_frame: BinauralFrame | None = None

    @property
    def frequencies(self) -> np.ndarray:
        """Centre frequencies of the channels (Hz)."""
        return self.config.frequencies

    def process_frame(self, left, right) -> BinauralFrame:
        """Process one buffer and return its full :class:`BinauralFrame`."""
        self.state, self.last_frame = process_buffer(self.config, self.state, left, right,
                                                     parallel=self.parallel)
        return self.last_frame

    def process(self, left, right) -> list[BinauralCue]:
        """Process one buffer; the detected sources, most salient first (empty when gated)."""
        return list(self.process_frame(left, right).cues)

    def reset(self) -> None:
        """Forget everything heard so far."""
        self.state = init_state(self.config)
        self.last_frame = None


def analyse(left, right, fs: float, *, buffer_s: float = 0.05,
            config: BinauralConfig | None = None, parallel: bool = False,
            **options) -> list[BinauralFrame]:
    """Run the processor over a whole recording in buffers of ``buffer_s`` seconds.

    Parameters
    ----------
    left, right : array_like, shape (n,)
        The two ear signals.
    fs : float
        Their sampling rate (Hz).
    buffer_s : float
        Buffer length (s); 50 ms by default, the real-time setting. The last partial buffer
        is processed too.
    config : BinauralConfig or None
        Processor parameters (``fs`` must match); when None they are built from ``fs`` and
        ``options``.
    parallel : bool
        Spread the channels over all cores (same results).
    **options
        :class:`BinauralConfig` fields, when ``config`` is None.

    Returns
    -------
    list of BinauralFrame
        One per buffer, in time order.

    Raises
    ------
    ConfigError
        For bad signals or parameters.
    """
    if config is None:
        config = BinauralConfig(fs=fs, **options)
    elif options:
        raise ConfigError(f"give either config or options, not both (got {sorted(options)})")
    elif abs(config.fs - float(fs)) > 1e-9:
        raise ConfigError(f"fs ({fs:g} Hz) differs from config.fs ({config.fs:g} Hz)")
    x = _check_buffers(left, right)
    check_range("buffer_s", buffer_s, low=1e-3, high=10.0)
    step = max(1, round(buffer_s * config.fs))
    state = init_state(config)
    frames: list[BinauralFrame] = []
    for start in range(0, x.shape[1], step):
        state, frame = process_buffer(config, state, x[0, start:start + step],
                                      x[1, start:start + step], parallel=parallel)
        frames.append(frame)
    return frames

