"""``impep bench stimuli``: stimulus frame and sound generation rates beside naive versions.

* aperture-array frames at the thesis display size (1024x768): ours (only the 16 aperture
  patches are evaluated, geometry precomputed) beside the PsychoPy-style layout (each
  aperture a full-screen grating texture times a full-screen mask, same equations) and, in a
  full run, beside a per-pixel Python loop (same equations); the metric is the largest
  difference from the reference, in cd/m^2;
* grey-level frames through the display calibration, and plaid frames;
* a trial's panned noise (30 s at 44.1 kHz; 5 s with ``--quick``) beside a per-sample Python
  loop of the tangent law;
* binaural rendering of a moving source by the spherical head (Farrow fractional delay)
  beside the per-sample windowed-sinc kernel, and by HRIR interpolation.

Real-time needs: a frame every 32 ms (31.25 frames/s), 30 s of sound well under 30 s.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.signal
import scipy.special

from impep.reports.bench import BenchCase
from impep.stimuli.audio import THESIS_THETA0, PannedNoiseParams, panned_noise, tangent_law_gains
from impep.stimuli.display import Display
from impep.stimuli.gratings import ApertureArrayParams, aperture_array, plaid
from impep.stimuli.spatial import (
    HRIRSet,
    ear_delays,
    head_shadow_alpha,
    lateral_angle,
    render_binaural,
)

__all__ = ["cases"]

GROUP = "stimuli"


# --- references ------------------------------------------------------------------------------


def _square(u: np.ndarray, half: float) -> np.ndarray:
    def integral(v):
        f = v % 1.0
        return np.minimum(f, 1.0 - f)

    return (integral(u + half) - integral(u - half)) / (2 * half)


def _psychopy_style_frame(display: Display, params: ApertureArrayParams, t: float) -> np.ndarray:
    """Each aperture drawn as a full-screen grating times a full-screen mask (same equations;
    the pixel directions are computed once per frame and shared by the 16 layers)."""
    cols, rows = np.meshgrid(np.arange(display.width_px), np.arange(display.height_px))
    d = display.directions(cols, rows)
    mean = (params.high_cd_m2 + params.low_cd_m2) / 2
    amplitude = (params.high_cd_m2 - params.low_cd_m2) / 2
    frame = np.full(cols.shape, mean)
    centres = params.aperture_centres_deg()
    comps = params.components()
    radius = params.aperture_diameter_deg / 2
    for r in range(params.n_rows):
        for c in range(params.n_cols):
            x, y = centres[r, c]
            comp = comps[params.grating_of(r, c)]
            centre = display.direction_of(x, y)
            up = np.array([0.0, 1.0, 0.0]) - centre[1] * centre
            up /= np.linalg.norm(up)
            right = np.cross(up, centre)
            along = d @ centre
            p = np.degrees((d @ right) / along)
            q = np.degrees((d @ up) / along)
            dist = np.degrees(np.arccos(np.clip(along, -1.0, 1.0)))
            ppd = display.pixels_per_degree(math.degrees(math.acos(float(centre[2]))))
            w = math.radians(comp.direction_deg)
            s = p * math.cos(w) + q * math.sin(w) + x * math.cos(w) + y * math.sin(w)
            grating = mean + amplitude * _square((s - comp.speed_deg_s * t) / comp.period_deg,
                                                 0.5 / ppd / comp.period_deg)
            mask = np.clip(0.5 + (radius - dist) * ppd, 0.0, 1.0)
            frame = frame + mask * (grating - mean)
    return frame.astype(np.float32)


def _per_pixel_frame(display: Display, params: ApertureArrayParams, t: float) -> np.ndarray:
    """A per-pixel Python loop over the same equations (what a first implementation does)."""
    mean = (params.high_cd_m2 + params.low_cd_m2) / 2
    amplitude = (params.high_cd_m2 - params.low_cd_m2) / 2
    radius = params.aperture_diameter_deg / 2
    comps = params.components()
    spacing = params.spacing_deg
    d = display.distance_cm
    width, height = display.pixel_size_cm
    # per-aperture constants: centre direction, tangent basis, local pixel size
    basis = {}
    centres = params.aperture_centres_deg()
    for r in range(params.n_rows):
        for c in range(params.n_cols):
            x, y = centres[r, c]
            centre = display.direction_of(x, y)
            up = np.array([0.0, 1.0, 0.0]) - centre[1] * centre
            up /= np.linalg.norm(up)
            right = np.cross(up, centre)
            right = -right if right[0] < 0 else right
            ecc = math.degrees(math.acos(float(centre[2])))
            basis[r, c] = (tuple(centre), tuple(right), tuple(up), x, y,
                           display.pixels_per_degree(ecc))
    frame = np.full((display.height_px, display.width_px), mean, dtype=np.float32)
    for row in range(display.height_px):
        y_cm = (display.height_px / 2 - row - 0.5) * height
        for col in range(display.width_px):
            x_cm = (col + 0.5 - display.width_px / 2) * width
            gx = math.degrees(math.atan2(x_cm, d)) / spacing + (params.n_cols - 1) / 2
            gy = (params.n_rows - 1) / 2 - math.degrees(math.atan2(y_cm, d)) / spacing
            c, r = round(gx), round(gy)
            if not (0 <= c < params.n_cols and 0 <= r < params.n_rows):
                continue
            centre, right, up, x, y, ppd = basis[r, c]
            norm = math.sqrt(x_cm * x_cm + y_cm * y_cm + d * d)
            v = (x_cm / norm, y_cm / norm, d / norm)
            along = v[0] * centre[0] + v[1] * centre[1] + v[2] * centre[2]
            cross = math.sqrt((v[1] * centre[2] - v[2] * centre[1]) ** 2
                              + (v[2] * centre[0] - v[0] * centre[2]) ** 2
                              + (v[0] * centre[1] - v[1] * centre[0]) ** 2)
            dist = math.degrees(math.atan2(cross, along))
            cover = min(1.0, max(0.0, 0.5 + (radius - dist) * ppd))
            if cover == 0.0:
                continue
            p = math.degrees((v[0] * right[0] + v[1] * right[1] + v[2] * right[2]) / along)
            q = math.degrees((v[0] * up[0] + v[1] * up[1] + v[2] * up[2]) / along)
            comp = comps[(r + c) % 2]
            w = math.radians(comp.direction_deg)
            s = p * math.cos(w) + q * math.sin(w) + x * math.cos(w) + y * math.sin(w)
            u = (s - comp.speed_deg_s * t) / comp.period_deg
            half = 0.5 / ppd / comp.period_deg
            f1, f2 = (u + half) % 1.0, (u - half) % 1.0
            value = (min(f1, 1 - f1) - min(f2, 1 - f2)) / (2 * half)
            frame[row, col] = mean + cover * amplitude * value
    return frame


def _per_sample_panning(signal: np.ndarray, azimuth: np.ndarray, theta0: float) -> np.ndarray:
    out = np.empty((signal.size, 2))
    tan0 = math.tan(theta0)
    for n in range(signal.size):
        r = math.tan(azimuth[n]) / tan0
        out[n, 0] = signal[n] * (1 + r) / 2
        out[n, 1] = signal[n] * (1 - r) / 2
    return out


def _direct_sinc_delay(x: np.ndarray, delay: np.ndarray) -> np.ndarray:
    """The per-sample windowed-sinc kernel (32 taps, Kaiser 8), chunked NumPy."""
    h = 16
    n = x.size
    padded = np.concatenate([np.zeros(h + 1), x, np.zeros(h + 1)])
    offsets = np.arange(-h + 1, h + 1)
    out = np.empty(n)
    for start in range(0, n, 1 << 15):
        stop = min(n, start + (1 << 15))
        position = np.arange(start, stop) - delay[start:stop]
        base = np.floor(position)
        distance = offsets[None, :] - (position - base)[:, None]
        weights = np.sinc(distance) * scipy.special.i0(
            8.0 * np.sqrt(np.clip(1 - (distance / h) ** 2, 0.0, 1.0)))
        weights /= weights.sum(axis=1, keepdims=True)
        index = np.clip(base.astype(np.int64)[:, None] + offsets + h + 1, 0, padded.size - 1)
        out[start:stop] = np.sum(padded[index] * weights, axis=1)
    return out


def _reference_binaural(x: np.ndarray, fs: float, theta: np.ndarray) -> np.ndarray:
    """Spherical-head rendering with the direct kernel (the same shadow filter)."""
    a, c = 0.0875, 343.0
    t_left, t_right = ear_delays(theta, 0.0)
    alpha = lateral_angle(theta, 0.0)
    w0, k = c / a, 2 * fs
    ears = []
    for delay, incidence in ((t_left, np.pi / 2 - alpha), (t_right, np.pi / 2 + alpha)):
        y = _direct_sinc_delay(x, (delay + a / c) * fs)
        previous = np.concatenate([[0.0], y[:-1]])
        drive = 2 * w0 * (y + previous) + head_shadow_alpha(incidence) * k * (y - previous)
        ears.append(scipy.signal.lfilter([1.0], [2 * w0 + k, 2 * w0 - k], drive))
    return np.column_stack(ears)


# --- cases -----------------------------------------------------------------------------------


def cases(quick: bool) -> list[BenchCase]:
    """The stimulus benchmarks (``quick``: shorter sounds, no per-pixel loop)."""
    display = Display.preset("thesis-crt")
    params = ApertureArrayParams(angles_deg=(-45.0, 45.0), fixation_diameter_deg=0.0)
    movie = aperture_array(display, params)
    k, t = 7, movie.stimulus_time(7)
    out: list[BenchCase] = []

    def ours_frame():
        return movie.frame(k)

    # the full-screen reference takes seconds per frame: a quick run compares at half size
    small = display.replace(width_px=512, height_px=384, name="thesis-crt at 512x384")
    compared = small if quick else display
    compared_movie = aperture_array(compared, params)
    size = f"{compared.width_px}x{compared.height_px}"
    out.append(BenchCase(
        f"aperture frame {size} (cd/m^2)", GROUP, run=lambda: compared_movie.frame(k),
        reference=lambda: _psychopy_style_frame(compared, params, t),
        reference_label="PsychoPy-style: 16 full-screen gratings x masks (NumPy)",
        unit_label=f"{size} frame", target_ms=32.0,
        metrics=lambda: {"max_abs_diff_cd_m2": float(np.max(np.abs(
            compared_movie.frame(k) - _psychopy_style_frame(compared, params, t))))},
        notes="target: one frame per 32 ms (31.25 frames/s); same equations in both",
        params={"display": compared.name, "angles_deg": params.angles_deg}))
    if quick:
        out.append(BenchCase("aperture frame 1024x768 (cd/m^2)", GROUP, run=ours_frame,
                             unit_label="1024x768 frame", target_ms=32.0))
    if not quick:
        out.append(BenchCase(
            "aperture frame 1024x768, per-pixel loop", GROUP, run=ours_frame,
            reference=lambda: _per_pixel_frame(display, params, t),
            reference_label="per-pixel Python loop (same equations)",
            unit_label="1024x768 frame", target_ms=32.0,
            metrics=lambda: {"max_abs_diff_cd_m2": float(np.max(np.abs(
                ours_frame() - _per_pixel_frame(display, params, t))))}))
    out.append(BenchCase(
        "aperture frame 1024x768 (uint8 grey)", GROUP, run=lambda: movie.frame(k, "grey"),
        reference=lambda: display.luminance_to_grey(movie.frame(k)),
        reference_label="luminance frame + full-frame calibration lookup",
        unit_label="1024x768 frame", target_ms=32.0,
        metrics=lambda: {"max_abs_diff_grey": float(np.max(np.abs(
            movie.frame(k, "grey").astype(int)
            - display.luminance_to_grey(movie.frame(k)).astype(int))))}))
    plaid_movie = plaid(display)
    out.append(BenchCase("plaid frame 1024x768 (cd/m^2)", GROUP,
                         run=lambda: plaid_movie.frame(k), unit_label="1024x768 frame",
                         target_ms=32.0))

    duration = 5.0 if quick else 30.0
    fs = 44100
    noise_params = PannedNoiseParams("alternating-lr", duration_s=duration, sample_rate_hz=fs,
                                     calibration_db_spl=95.0)
    trial = panned_noise(noise_params, seed=1)
    azimuth = noise_params.trajectory().azimuth(np.arange(trial.signal.shape[0]) / fs)
    mono = trial.signal.sum(axis=1)

    def panning_ours():
        g_l, g_r = tangent_law_gains(azimuth, THESIS_THETA0)
        return np.column_stack([g_l * mono, g_r * mono])

    out.append(BenchCase(
        f"tangent-law panning {duration:g} s @ 44.1 kHz", GROUP, run=panning_ours,
        reference=lambda: _per_sample_panning(mono, azimuth, THESIS_THETA0),
        reference_label="per-sample Python loop", unit_label=f"{duration:g} s of sound",
        metrics=lambda: {"max_abs_diff": float(np.max(np.abs(
            panning_ours() - _per_sample_panning(mono, azimuth, THESIS_THETA0))))}))
    out.append(BenchCase(
        f"panned noise trial {duration:g} s @ 44.1 kHz (noise, pan, level)", GROUP,
        run=lambda: panned_noise(noise_params, seed=1), unit_label=f"{duration:g} s of sound",
        target_ms=1000 * duration, notes="target: faster than real time"))

    seconds = 2.0 if quick else 10.0
    fs_b = 48000
    x = np.random.default_rng(0).standard_normal(int(seconds * fs_b))
    theta = np.radians(60.0) * np.sin(2 * np.pi * np.arange(x.size) / fs_b / seconds)

    def binaural_ours():
        return render_binaural(x, fs_b, theta)

    out.append(BenchCase(
        f"binaural moving source {seconds:g} s @ 48 kHz (spherical head)", GROUP,
        run=binaural_ours, reference=lambda: _reference_binaural(x, fs_b, theta),
        reference_label="per-sample windowed-sinc kernel (NumPy)",
        unit_label=f"{seconds:g} s of sound", target_ms=1000 * seconds,
        metrics=lambda: {"max_abs_diff": float(np.max(np.abs(
            binaural_ours() - _reference_binaural(x, fs_b, theta))))}))
    grid = np.radians([[a, e] for e in range(-40, 90, 10) for a in range(-180, 180, 10)])
    hrirs = HRIRSet.spherical_head(fs_b, grid, n_taps=256)
    out.append(BenchCase(
        f"binaural moving source {seconds:g} s @ 48 kHz (HRIR, {len(grid)} directions)",
        GROUP, run=lambda: render_binaural(x, fs_b, theta, method=hrirs),
        unit_label=f"{seconds:g} s of sound", target_ms=1000 * seconds,
        notes="VBAP-style triangle weights every 1 ms, linearly interpolated per sample"))
    return out
