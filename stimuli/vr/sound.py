"""Binaural audio of a virtual room at the observing head's two ears (thesis sec. 2.2.2, 4.3).

Every sound source of a scene emits its signal (:func:`source_signal`: speech-like modulated
noise, a tone, white/pink noise, or the user's WAV file) at ``level_db_spl`` (RMS at 1 m, free
field) while its schedule is on. Each source, and optionally its six first-order image sources
in the room's walls, floor and ceiling (Allen & Berkley's image method, pressure reflection
coefficient ``wall_reflection``), reaches the ears through
:func:`impep.stimuli.spatial.render_binaural`: propagation delay ``r / c`` and ``1 / r`` attenuation
per sample (so moving sources and a turning head give Doppler shifts and smoothly varying
cues), the spherical-head ITD (Woodworth; positive when the left ear leads, a source at
``theta > 0``) and frequency-dependent ILD (Brown & Duda's head shadow), or an HRIR set when
the user gives one. A diffuse background (independent pink noise at each ear,
``ambient_noise_db_spl``) stands in for the "noise coming from the background" of Fig. 4.14.

Choices where the thesis is silent: the microphones' midpoint is the egocentric (cyclopean)
origin of the head pose; objects do not occlude sound; the output is in pascals divided by
``full_scale_pa`` (1 Pa = 94 dB SPL by default), clipped to [-1, 1] like an ADC. Both ears
lag the physical arrival by the constant ``a / c`` (0.26 ms) that ``render_binaural`` adds to
keep the nearer ear causal; interaural differences are unaffected.

Signals are pure functions of time (random-access, seeded per source and per one-second chunk),
so any buffer can be rendered on its own and consecutive buffers join seamlessly: each buffer
is rendered with enough signal history before it to fill the propagation, interaural and
filter delays, and only its own samples are kept.

Examples
--------
>>> import numpy as np
>>> from impep.stimuli.vr.scene import scene_from_dict
>>> scene = scene_from_dict({"sources": [{"name": "tone", "position": [1.0, 1.45, 1.0],
...     "signal": {"kind": "tone", "frequency_hz": 500.0}, "level_db_spl": 70.0}],
...     "acoustics": {"ambient_noise_db_spl": None}})
>>> ears = render_ears(scene, HeadPose(position=(0.0, 1.45, 0.0)), 0.5, 2205, 44100.0)
>>> ears.shape, bool(np.std(ears[:, 0]) > np.std(ears[:, 1]))   # source on the left
((2205, 2), True)
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path

import numpy as np
import scipy.signal

from impep.models.errors import ConfigError, DataError, check_range
from impep.stimuli.spatial import HEAD_RADIUS_M, HRIRSet, render_binaural

from .pose import HeadPose
from .scene import NoiseSignal, Scene, SoundSource, SpeechSignal, ToneSignal, WavSignal
from .world import World, schedule_gain

__all__ = [
    "P_REF_PA",
    "HeadPath",
    "source_signal",
    "image_sources",
    "render_ears",
    "static_head",
]

P_REF_PA = 20e-6
"""Reference sound pressure of dB SPL, pascals."""

_CHUNK_S = 1.0
_FIR_TAPS = 1023
_SPEECH_BUMP_S = (0.08, 0.25)

HeadPath = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
"""A head trajectory: times (s, shape (n,)) -> positions (n, 3) and world-from-head rotations
(n, 3, 3)."""


def static_head(pose: HeadPose) -> HeadPath:
    """A head trajectory that stays at ``pose``."""
    position, rotation = pose.origin, pose.head_rotation()

    def path(t: np.ndarray):
        n = np.shape(t)[0]
        return np.broadcast_to(position, (n, 3)), np.broadcast_to(rotation, (n, 3, 3))

    return path


# ------------------------------------------------------------------------------- signals
def _seed(*keys) -> int:
    return zlib.crc32("/".join(str(k) for k in keys).encode())


def _white(seed: int, start: int, n: int, fs: float) -> np.ndarray:
    # Unit-variance Gaussian noise, samples [start, start + n), from one-second chunks each
    # seeded by (seed, chunk index): any stretch of time can be generated on its own.
    chunk = int(round(_CHUNK_S * fs))
    first, last = start // chunk, (start + n - 1) // chunk
    pieces = [np.random.default_rng([seed, k & 0xFFFFFFFF, k >> 32 & 0xFFFFFFFF])
              .standard_normal(chunk) for k in range(first, last + 1)]
    joined = np.concatenate(pieces)
    offset = start - first * chunk
    return joined[offset:offset + n]


@lru_cache(maxsize=16)
def _shaping_filter(kind: str, fs: float) -> np.ndarray:
    # Linear-phase FIR shaping white noise into pink noise (-3 dB/octave) or a speech-shaped
    # spectrum (after the long-term average speech spectrum of Byrne et al. 1994: flat up to
    # 500 Hz for male, 800 Hz for female voices, -6 dB/octave above, 100 Hz high-pass, rolled
    # off above 8 kHz). Normalised to unit RMS gain on white noise.
    nyquist = fs / 2
    f = np.linspace(0, nyquist, 512)
    safe = np.maximum(f, 1.0)
    if kind == "pink":
        gain = np.where(f < 20.0, 0.0, 1.0 / np.sqrt(safe / 20.0))
    else:
        corner = 500.0 if kind == "male" else 800.0
        gain = np.where(safe < corner, 1.0, corner / safe)
        gain = gain * np.where(f < 100.0, (f / 100.0) ** 2, 1.0)
        gain = np.where(f > 8000.0, gain * np.exp(-(f - 8000.0) / 1000.0), gain)
    taps = scipy.signal.firwin2(_FIR_TAPS, f / nyquist, gain)
    return taps / np.sqrt(np.sum(taps**2))


def _shaped(kind: str, seed: int, start: int, n: int, fs: float) -> np.ndarray:
    taps = _shaping_filter(kind, fs)
    white = _white(seed, start - len(taps) + 1, n + len(taps) - 1, fs)
    return scipy.signal.oaconvolve(white, taps, mode="valid")


def _syllable_envelope(seed: int, t: np.ndarray, rate_hz: float) -> np.ndarray:
    # Speech's syllabic amplitude modulation (about 4 Hz): raised-cosine bumps of random
    # onset, duration (80-250 ms) and peak (0.4-1), drawn per one-second chunk of time.
    envelope = np.zeros_like(t)
    if t.size == 0:
        return envelope
    first = int(np.floor(t[0] / _CHUNK_S)) - 1
    last = int(np.floor(t[-1] / _CHUNK_S))
    for k in range(first, last + 1):
        rng = np.random.default_rng([seed, 7, k & 0xFFFFFFFF])
        count = rng.poisson(rate_hz * _CHUNK_S)
        onsets = (k + rng.random(count)) * _CHUNK_S
        durations = rng.uniform(*_SPEECH_BUMP_S, size=count)
        peaks = rng.uniform(0.4, 1.0, size=count)
        for onset, duration, peak in zip(onsets, durations, peaks, strict=True):
            inside = (t >= onset) & (t < onset + duration)
            if inside.any():
                phase = (t[inside] - onset) / duration
                envelope[inside] = np.maximum(envelope[inside],
                                              peak * np.sin(np.pi * phase) ** 2)
    return envelope


@lru_cache(maxsize=8)
def _wav(path: str, fs: float) -> np.ndarray:
    from scipy.io import wavfile

    try:
        rate, data = wavfile.read(path)
    except (OSError, ValueError) as error:
        raise DataError(f"cannot read WAV file: {error}", path=path) from None
    data = np.asarray(data)
    if data.ndim > 1:
        data = data[:, 0]
    if np.issubdtype(data.dtype, np.integer):
        data = data / float(np.iinfo(data.dtype).max)
    data = data.astype(float)
    if rate != fs:
        from fractions import Fraction

        ratio = Fraction(fs / rate).limit_denominator(1000)
        data = scipy.signal.resample_poly(data, ratio.numerator, ratio.denominator)
    rms = float(np.sqrt(np.mean(data**2))) if data.size else 0.0
    if rms == 0.0:
        raise DataError("WAV file is silent or empty", path=path)
    return data / rms


@lru_cache(maxsize=4)
def _sofa(path: str) -> HRIRSet:
    return HRIRSet.from_sofa(path)


def source_signal(scene: Scene, source: SoundSource, t0: float, n: int, fs: float
                  ) -> np.ndarray:
    """The pressure a source emits, referred to 1 m, for samples ``t0 + k / fs``, pascals.

    The signal has unit RMS times ``20 uPa * 10 ** (level_db_spl / 20)`` while on (speech:
    RMS over its syllables' envelope of unit peak, about 0.5 of a steady noise's), times the
    schedule's raised-cosine gate. Deterministic: the same scene seed, source and times give
    the same samples whatever the buffering.

    Parameters
    ----------
    scene : Scene
    source : SoundSource
    t0 : float
        Time of the first sample, seconds (may be negative: silence before 0).
    n : int
        Number of samples.
    fs : float
        Sampling rate, Hz.

    Returns
    -------
    ndarray, shape (n,)
    """
    check_range("fs", fs, low=1000.0)
    start = int(round(t0 * fs))
    t = (start + np.arange(n)) / fs
    signal = source.signal
    seed = _seed(scene.seed, source.name)
    if isinstance(signal, ToneSignal):
        unit = np.sqrt(2.0) * np.sin(2 * np.pi * signal.frequency_hz * t)
    elif isinstance(signal, NoiseSignal):
        seed = seed if signal.seed is None else signal.seed
        unit = (_white(seed, start, n, fs) if signal.colour == "white"
                else _shaped("pink", seed, start, n, fs))
    elif isinstance(signal, SpeechSignal):
        seed = seed if signal.seed is None else signal.seed
        unit = _shaped(signal.voice, seed, start, n, fs) * _syllable_envelope(
            seed, t, signal.syllable_rate_hz)
    elif isinstance(signal, WavSignal):
        data = _wav(str(Path(signal.path)), float(fs))
        index = start + np.arange(n)
        if signal.loop:
            unit = data[np.mod(index, data.size)]
        else:
            inside = (index >= 0) & (index < data.size)
            unit = np.where(inside, data[np.clip(index, 0, data.size - 1)], 0.0)
    else:  # pragma: no cover - the schema admits only these signals
        raise ConfigError(f"unknown signal {signal!r}")
    gate = schedule_gain(source, t) * (t >= 0)
    return unit * gate * (P_REF_PA * 10.0 ** (source.level_db_spl / 20.0))


# -------------------------------------------------------------------------------- images
def image_sources(room, position: np.ndarray, reflection: float
                  ) -> list[tuple[np.ndarray, float]]:
    """The source itself and its six first-order images in a box room.

    Parameters
    ----------
    room : Room
    position : ndarray, (..., 3)
        Source positions, world metres.
    reflection : float
        Pressure reflection coefficient of the surfaces.

    Returns
    -------
    list of (positions, gain)
        ``(position, 1.0)`` first, then each image (mirror position in a wall plane) with gain
        ``reflection``. For a listener inside the room every first-order image path meets its
        wall inside the wall's rectangle, so all six are audible.
    """
    out = [(position, 1.0)]
    for axis in range(3):
        for plane in (room.min_corner[axis], room.max_corner[axis]):
            mirrored = np.array(position, dtype=float, copy=True)
            mirrored[..., axis] = 2.0 * plane - mirrored[..., axis]
            out.append((mirrored, float(reflection)))
    return out


# ------------------------------------------------------------------------------ rendering
def _history_samples(scene: Scene, fs: float, reflections: bool) -> int:
    room = scene.room
    diagonal = float(np.linalg.norm(np.subtract(room.max_corner, room.min_corner)))
    reach = 3.0 * diagonal if reflections else diagonal
    delay_s = reach / scene.acoustics.speed_of_sound_m_s + 2 * HEAD_RADIUS_M / 343.0 + 0.01
    return int(np.ceil(delay_s * fs)) + 64


def render_ears(scene: Scene | World, head: HeadPose | HeadPath, t0: float, n: int, fs: float,
                *, hrirs: HRIRSet | str | Path | None = None, reflections: bool | None = None,
                full_scale_pa: float = 1.0, seed: int | None = None) -> np.ndarray:
    """Two-channel microphone signals of ``n`` samples starting at scene time ``t0``.

    Parameters
    ----------
    scene : Scene or World
        The room, its sources and acoustics.
    head : HeadPose or HeadPath
        The head: a fixed pose, or a function of time giving positions and world-from-head
        rotations (a head turning during the buffer).
    t0 : float
        Time of the first sample, seconds.
    n : int
        Number of samples, >= 1.
    fs : float
        Sampling rate, Hz (>= 8 kHz).
    hrirs : HRIRSet, str, Path or None
        Measured head-related impulse responses (same sampling rate), or the path of a SOFA
        file of them; when None, the scene's ``acoustics.hrir_file`` if it names one, else the
        spherical head.
    reflections : bool or None
        First-order image sources; None takes the scene's ``acoustics.reflections``.
    full_scale_pa : float
        Pressure (Pa) of a full-scale sample (1.0), > 0.
    seed : int or None
        Seed of the ambient noise; the scene's seed when None.

    Returns
    -------
    ndarray, shape (n, 2), float32
        Columns (left ear, right ear), in [-1, 1] full scale.
    """
    world = scene if isinstance(scene, World) else World(scene)
    scene = world.scene
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ConfigError(f"n must be an integer >= 1 sample, got {n!r}")
    n = int(n)
    check_range("fs", fs, low=8000.0)
    check_range("full_scale_pa", full_scale_pa, low=0.0, low_inclusive=False)
    path = static_head(head) if isinstance(head, HeadPose) else head
    acoustics = scene.acoustics
    use_reflections = acoustics.reflections if reflections is None else reflections
    history = _history_samples(scene, fs, use_reflections)
    start = int(round(t0 * fs))
    total = history + n
    times = (start - history + np.arange(total)) / fs
    positions, rotations = path(times)
    positions = np.asarray(positions, dtype=float)
    rotations = np.asarray(rotations, dtype=float)
    if hrirs is None and acoustics.hrir_file is not None:
        hrirs = acoustics.hrir_file
    if isinstance(hrirs, str | Path):
        hrirs = _sofa(str(hrirs))
    method = "spherical-head" if hrirs is None else hrirs
    ears = np.zeros((total, 2))
    for source in scene.sources:
        emitted = source_signal(scene, source, times[0], total, fs)
        if not np.any(emitted):
            continue
        where = world.source_position(source, times)
        images = (image_sources(scene.room, where, acoustics.wall_reflection)
                  if use_reflections else [(where, 1.0)])
        for image, gain in images:
            relative = np.einsum("nij,ni->nj", rotations, image - positions)
            distance = np.maximum(np.linalg.norm(relative, axis=1), 0.05)
            theta = np.arctan2(relative[:, 0], relative[:, 2])
            phi = np.arcsin(np.clip(relative[:, 1] / distance, -1.0, 1.0))
            ears += gain * render_binaural(
                emitted, fs, theta, phi, distance, method=method,
                speed_of_sound_m_s=acoustics.speed_of_sound_m_s)
    ears = ears[history:]
    if acoustics.ambient_noise_db_spl is not None:
        noise_seed = _seed(scene.seed if seed is None else seed, "ambient")
        level = P_REF_PA * 10.0 ** (acoustics.ambient_noise_db_spl / 20.0)
        for ear in range(2):
            ears[:, ear] += level * _shaped("pink", noise_seed + ear, start, n, fs)
    return np.clip(ears / full_scale_pa, -1.0, 1.0).astype(np.float32)
