"""``impep bench frontends``: stereo, binaural and saliency front-ends beside peers.

Cases (``cases(quick)``):

* ``stereo sgbm|bm 640x480 64d`` -- :class:`impep.models.frontends.stereo.StereoMatcher` (both views
  matched, left-right confidence, depth, cyclopean image) on the Middlebury motorcycle pair
  cropped to 640x480, beside a single OpenCV matcher call with its built-in left-right check
  (``disp12MaxDiff=1``, no confidence map). Target 66.7 ms (15 Hz, the thesis's rate).
  Metrics: fraction of pixels within 1 px of ground truth (of the matched pixels, and of all
  pixels with ground truth) for ours and for the reference; our CPU time per pair and the
  wall time of our two OpenCV matcher calls alone (the floor of a two-view check).
* ``stereo population`` -- Henkel's coherence detection (eqs 2.1-2.2), no reference.
* ``binaural 16ch 44.1k`` -- :func:`impep.models.frontends.binaural.process_buffer` over 1 s of
  stereo
  noise in 50 ms buffers, serial and on all cores, beside a SciPy implementation of the
  cochlear stage alone (complex ``sosfilt`` per channel, NumPy hair cell, ``sosfilt``
  low-pass). Target 50 ms (20x real time). Metrics: the real-time factor and the CPU time per
  second of audio.
* ``saliency flow|faces|itti|projection 640x480`` -- each conspicuity map per frame; the flow
  beside OpenCV's Farneback flow.
* ``localisation accuracy`` -- median azimuth error (deg) in the frontal hemifield of ``impep
  localise``'s pipeline (virtual calibration from a spherical-head HRIR set, binaural processor,
  MAP cell) beside pyroomacoustics' SRP-PHAT with two microphones at the ears (for a pair it
  is GCC-PHAT), on the same rendered signals, anechoic and in a shoebox room (image sources
  rendered through the HRIR set), errors folded front-back (a head without pinnae cannot tell
  them apart). The timed call is one localisation of 0.5 s; the warm-up, the calibration.
"""

from __future__ import annotations

import math
import time
from functools import lru_cache

import cv2
import numpy as np
import scipy.signal

from impep.models.bvm import BVMConfig
from impep.models.camera import StereoCameraModel
from impep.models.frontends.binaural import BinauralConfig, init_state, process_buffer
from impep.models.frontends.saliency import (
    face_conspicuity,
    flow_conspicuity,
    itti_koch_conspicuity,
    project_to_grid,
)
from impep.models.frontends.stereo import StereoMatcher, to_grey
from impep.reports.bench import BenchCase
from impep.reports.benchmarks._timing import cpu_ms, wall_ms

__all__ = ["cases", "stereo_pair", "cochlea_reference", "localisation_errors"]

_SPEED_OF_SOUND = 343.0



@lru_cache(maxsize=1)
def stereo_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Middlebury 2014 motorcycle pair (scikit-image) cropped to 640x480, with truth."""
    from skimage import data

    left, right, truth = data.stereo_motorcycle()
    crop = (slice(10, 490), slice(101, 741))  # keep the right part: the left border is unmatched
    return (np.ascontiguousarray(left[crop]), np.ascontiguousarray(right[crop]),
            np.ascontiguousarray(truth[crop]))


def _within(disparity: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    known = np.isfinite(truth)
    matched = known & np.isfinite(disparity)
    good = np.abs(disparity - truth) < 1.0
    return float(good[matched].mean()), float((good & matched)[known].mean())


def _opencv_reference(method: str, num: int):
    left, right, _ = stereo_pair()
    grey_l, grey_r = to_grey(left), to_grey(right)
    if method == "bm":
        matcher = cv2.StereoBM_create(numDisparities=num, blockSize=15)
    else:
        matcher = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num, blockSize=5,
                                        P1=200, P2=800, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
                                        uniquenessRatio=10, speckleWindowSize=100,
                                        speckleRange=2)
    matcher.setDisp12MaxDiff(1)

    def run():
        raw = matcher.compute(grey_l, grey_r)
        return np.where(raw < 0, np.nan, raw / 16.0)

    return run


def _stereo_cases(quick: bool) -> list[BenchCase]:
    left, right, truth = stereo_pair()
    camera = StereoCameraModel(width=640, height=480, focal_px=995.0, baseline_m=0.193)
    out = []
    for method in ("sgbm", "bm"):
        matcher = StereoMatcher(num_disparities=64, method=method, camera=camera)
        reference = _opencv_reference(method, 64)

        def metrics(matcher=matcher, reference=reference):
            ours = _within(matcher.compute(left, right).disparity, truth)
            theirs = _within(reference(), truth)
            grey_l, grey_r = to_grey(left), to_grey(right)
            mirrored = (np.ascontiguousarray(grey_r[:, ::-1]),
                        np.ascontiguousarray(grey_l[:, ::-1]))

            def matcher_calls():  # what any check matching both views must spend
                matcher._left.compute(grey_l, grey_r)
                matcher._right.compute(*mirrored)

            return {"within1_of_matched_ours": ours[0], "within1_of_all_ours": ours[1],
                    "within1_of_matched_ref": theirs[0], "within1_of_all_ref": theirs[1],
                    "cpu_ms_ours": cpu_ms(lambda: matcher.compute(left, right)),
                    "two_opencv_calls_ms": wall_ms(matcher_calls)}

        out.append(BenchCase(
            name=f"stereo {method} 640x480 64d", group="frontends",
            run=lambda matcher=matcher: matcher.compute(left, right),
            reference=reference, reference_label=f"OpenCV {method.upper()} one view, "
                                                 "built-in LR check",
            unit_label="640x480 pair", metrics=metrics, target_ms=1000.0 / 15.0,
            notes="ours matches both views for the confidence map (two matcher calls)",
            params={"num_disparities": 64, "method": method}))
    if not quick:
        population = StereoMatcher(num_disparities=64, method="population")
        out.append(BenchCase(
            name="stereo population 640x480 64d", group="frontends",
            run=lambda: population.compute(left, right), unit_label="640x480 pair",
            metrics=lambda: dict(zip(("within1_of_matched_ours", "within1_of_all_ours"),
                                     _within(population.compute(left, right).disparity,
                                             truth), strict=True)),
            notes="Henkel coherence detection, 3 scales x 9 working ranges"))
    return out


def cochlea_reference(config: BinauralConfig, x: np.ndarray) -> np.ndarray:
    """The cochlear stage with SciPy calls per channel (complex cascade, NumPy hair cell)."""
    a_re, a_im, gain = config._gammatone
    poles = a_re + 1j * a_im
    lowpass = config._lowpass_sos
    out = []
    for k in range(config.n_channels):
        sos = np.tile(np.array([gain[k], 0, 0, 1, -poles[k], 0], dtype=complex), (4, 1))
        y = scipy.signal.sosfilt(sos, x.astype(complex), axis=-1)
        power = np.maximum(y.real**2 + y.imag**2, 1e-300)
        nap = np.where(y.real > 0, y.real**2 * power ** (config.compression - 1.0), 0.0)
        out.append(scipy.signal.sosfilt(lowpass, nap, axis=-1)[:, :: config.decimation])
    return np.stack(out)


def _binaural_cases(quick: bool) -> list[BenchCase]:
    fs = 44100
    config = BinauralConfig(fs=fs, n_channels=16)
    x = np.random.default_rng(0).standard_normal(fs) * 0.1
    left, right = x[11:], x[:-11]
    step = fs // 20

    def stream(parallel: bool):
        state = init_state(config)
        for start in range(0, left.size, step):
            state, _ = process_buffer(config, state, left[start:start + step],
                                      right[start:start + step], parallel=parallel)
        return state

    stereo = np.stack([left, right])
    out = []
    for parallel in (False, True):
        def metrics(parallel=parallel):
            t0 = time.perf_counter()
            stream(parallel)
            return {"real_time_factor": (left.size / fs) / (time.perf_counter() - t0),
                    "cpu_ms_per_s_audio": cpu_ms(lambda: stream(parallel), 3)}

        out.append(BenchCase(
            name="binaural 16ch 44.1k 50ms buffers" + (" parallel" if parallel else ""),
            group="frontends", run=lambda parallel=parallel: stream(parallel),
            reference=lambda: cochlea_reference(config, stereo),
            reference_label="SciPy sosfilt per channel, cochlear stage only",
            unit_label="1 s of stereo audio", metrics=metrics, target_ms=50.0,
            notes="whole processor (cochlea, cross-correlation, looks, sources)"
                  + ("; Numba threads over channels" if parallel else "; one thread"),
            params={"fs": fs, "n_channels": 16, "buffer_s": 0.05}))
    return out


def _saliency_cases(quick: bool) -> list[BenchCase]:
    from skimage import data

    image = cv2.resize(data.astronaut(), (640, 480))
    grey = to_grey(image)
    moved = np.roll(grey, 3, axis=1)
    cfg = BVMConfig(n_distance=10, rho_min=1.0, rho_max=5.0, d_theta_deg=1.0, d_phi_deg=2.0,
                    phi_range_deg=(-30, 30), theta_range_deg=(-40, 40))
    camera = StereoCameraModel()
    depth = np.random.default_rng(1).uniform(1.2, 4.5, (480, 640))
    conspicuity = itti_koch_conspicuity(image)
    return [
        BenchCase(name="saliency flow 640x480", group="frontends",
                  run=lambda: flow_conspicuity(grey, moved),
                  reference=lambda: cv2.calcOpticalFlowFarneback(grey, moved, None, 0.5, 3, 15,
                                                                 3, 5, 1.2, 0),
                  reference_label="OpenCV Farneback flow", unit_label="640x480 frame",
                  notes="DIS fast preset, magnitude normalised"),
        BenchCase(name="saliency faces 640x480", group="frontends",
                  run=lambda: face_conspicuity(image), unit_label="640x480 frame",
                  notes="Haar cascade (frontal face default), Gaussians"),
        BenchCase(name="saliency itti-koch 640x480", group="frontends",
                  run=lambda: itti_koch_conspicuity(image), unit_label="640x480 frame"),
        BenchCase(name="saliency projection 640x480", group="frontends",
                  run=lambda: project_to_grid(cfg, conspicuity, depth, camera),
                  unit_label="640x480 map", notes=f"grid {cfg.shape}"),
    ]


@lru_cache(maxsize=2)
def _localisation_setup(quick: bool, seed: int = 0):
    """A spherical-head HRIR set and its virtual calibration (cached: it takes a while)."""
    from impep.hardware.binaural_calibration import virtual_calibration
    from impep.stimuli.spatial import HRIRSet

    fs = 16000 if quick else 44100
    step_deg = 10 if quick else 5
    directions = np.radians([[t, p] for t in range(-180, 180, step_deg) for p in (-20, 0, 20)])
    head = HRIRSet.spherical_head(fs, directions, n_taps=256)
    grid = BVMConfig(n_distance=1, rho_min=0.5, rho_max=3.0, d_theta_deg=step_deg,
                     d_phi_deg=30, phi_range_deg=(-15, 15), log_unit=0.1)
    calibration = virtual_calibration(head, grid, duration_s=0.3 if quick else 0.4,
                                      per_cell=3, rng=seed)
    return fs, head, calibration


def _our_azimuth(left, right, fs, calibration) -> float:
    """The MAP azimuth (deg) of the most salient source of the last 0.25 s window."""
    from impep.hardware.binaural_calibration import processor_config
    from impep.models.frontends.binaural import analyse
    from impep.models.sensors.audition import sound_source_map

    frames = analyse(left, right, fs, buffer_s=0.25, config=processor_config(calibration, fs))
    if not frames[-1].cues:
        return float("nan")
    result = sound_source_map(calibration.grid, calibration, frames[-1].cues[0].z)
    return math.degrees(result.theta)


def localisation_errors(quick: bool, *, seed: int = 0) -> dict[str, float]:
    """Median frontal azimuth errors (deg) of ours and of pyroomacoustics SRP-PHAT."""
    import pyroomacoustics as pra

    from impep.stimuli.spatial import HEAD_RADIUS_M, render_binaural

    fs, head, calibration = _localisation_setup(quick, seed)
    rng = np.random.default_rng(seed + 1)
    truths = rng.uniform(-80.0, 80.0, 8 if quick else 24)
    mics = np.array([[0.0, 0.0], [HEAD_RADIUS_M, -HEAD_RADIUS_M]])  # x forward, y left
    grid_deg = np.arange(-90.0, 90.5, 0.5)
    room = (6.0, 5.0, 3.0)
    head_position = np.array([3.0, 2.5, 1.5])
    results: dict[str, list[float]] = {}
    for condition in ("anechoic", "reverberant"):
        for truth in truths:
            x = rng.standard_normal(int(0.5 * fs)) * 0.05
            theta = math.radians(truth)
            ears = render_binaural(x, fs, theta, 0.0, method=head)
            if condition == "reverberant":
                ears = ears + _reflections(x, fs, head, head_position, room, theta, pra)
            ours = _our_azimuth(ears[:, 0], ears[:, 1], fs, calibration)
            results.setdefault(f"{condition}_ours", []).append(_folded_error(ours, truth))
            srp = pra.doa.algorithms["SRP"](mics, fs, 512, c=_SPEED_OF_SOUND, num_src=1,
                                            azimuth=np.radians(grid_deg))
            stft = np.stack([pra.transform.stft.analysis(ears[:, m], 512, 256).T
                             for m in range(2)])
            srp.locate_sources(stft, freq_range=[200.0, 4000.0])
            estimate = float(np.degrees(srp.azimuth_recon[0]))
            results.setdefault(f"{condition}_srp_phat", []).append(
                _folded_error(estimate, truth))
    return {f"median_az_error_deg_{name}": float(np.nanmedian(v)) for name, v in
            results.items()} | {"n_directions": float(len(truths)), "fs": float(fs)}


def _folded_error(estimate_deg: float, truth_deg: float) -> float:
    """Azimuth error after folding both angles into the frontal hemifield (front-back)."""
    if not math.isfinite(estimate_deg):
        return float("nan")

    def fold(a):
        a = (a + 180.0) % 360.0 - 180.0
        return math.copysign(180.0 - abs(a), a) if abs(a) > 90.0 else a

    return abs(fold(estimate_deg) - fold(truth_deg))


def _reflections(x, fs, head, position, room, theta, pra) -> np.ndarray:
    """Image sources of a shoebox room (order 3) rendered through the HRIR set."""
    from impep.stimuli.spatial import render_binaural

    source = position + 2.0 * np.array([math.cos(theta), math.sin(theta), 0.0])
    shoebox = pra.ShoeBox(list(room), fs=fs, materials=pra.Material(0.3), max_order=3)
    shoebox.add_source(source.tolist())
    shoebox.add_microphone(position.tolist())
    shoebox.image_source_model()
    images = shoebox.sources[0].images.T
    damping = shoebox.sources[0].damping[0]
    orders = shoebox.sources[0].orders
    direct = np.linalg.norm(source - position)
    out = np.zeros((x.size, 2))
    for image, gain, order in zip(images, damping, orders, strict=True):
        if order == 0:
            continue
        offset = image - position
        distance = float(np.linalg.norm(offset))
        delay = int(round((distance - direct) / _SPEED_OF_SOUND * fs))
        if delay >= x.size:
            continue
        azimuth = math.atan2(offset[1], offset[0])  # x forward, y left: positive to the left
        elevation = math.atan2(offset[2], math.hypot(offset[0], offset[1]))
        delayed = np.concatenate([np.zeros(delay), x[: x.size - delay]]) * gain * direct / distance
        out += render_binaural(delayed, fs, azimuth, elevation, method=head)
    return out


def cases(quick: bool) -> list[BenchCase]:
    """The front-end benchmark cases (see the module docstring)."""
    out = _stereo_cases(quick) + _binaural_cases(quick) + _saliency_cases(quick)
    cache: dict[str, dict[str, float]] = {}

    def accuracy() -> dict[str, float]:
        if "v" not in cache:
            cache["v"] = localisation_errors(quick)
        return cache["v"]

    def one_localisation():
        fs, head, calibration = _localisation_setup(quick)
        from impep.stimuli.spatial import render_binaural

        x = np.random.default_rng(5).standard_normal(fs // 2) * 0.05
        ears = render_binaural(x, fs, math.radians(30.0), 0.0, method=head)
        return _our_azimuth(ears[:, 0], ears[:, 1], fs, calibration)

    out.append(BenchCase(
        name="localisation accuracy (frontal)", group="frontends",
        run=one_localisation, warmup=lambda: _localisation_setup(quick),
        unit_label="0.5 s recording localised", metrics=accuracy,
        notes="spherical-head HRIR set; ours: MAP cell of the virtual calibration; "
              "peer: pyroomacoustics SRP-PHAT, 2 mics 17.5 cm apart at the ears"))
    return out
