"""``impep bench sensors``: the sensor models of sec. 2.3.3 timed beside references.

* ``depth_to_loglik``: a 640x480 depth map with per-pixel confidence into the (10, 360, 90) map
  (target >= 60 Hz; the thesis's CUDA stereo sensor model ran at 15 Hz) beside the exact float64
  NumPy evaluation of the same equations (``depth_to_loglik_reference``); the metrics are the
  largest difference of the per-cell log-likelihood ratio (relative to max(1, |value|)) and our
  CPU time per frame (all threads). Also without confidence (one table row per pixel: a
  histogram and one matrix product).
* ``binaural_loglik`` for one measurement vector into the same map, from a 10 x 10 degree
  calibration, beside the same equations in NumPy (scipy.stats.norm per cell, then the lookup).
* The vestibular filter (200 particles, the thesis's number; 2,000): one streaming step
  (target >= 1 kHz at 200) beside one ``ahrs`` Madgwick update, and a 60 s recording at
  100 Hz beside ``ahrs`` Madgwick on the same samples. The metrics are the RMS yaw / pitch /
  roll / tilt errors in degrees (tilt: the angle between the estimated and the true vertical)
  of ours, ``ahrs`` Madgwick, Mahony and EKF (each at its defaults) on synthetic rotations with
  and without a gyro bias of (3, -2, 4) mrad/s (Fig. 2.18: gravity bounds pitch and roll; yaw
  drifts). Ours runs as the thesis filter (``ours``), with the opt-in gyro-bias state
  (``ours_bias``), and both with ``sigma_a = 0.1`` m/s^2 (``ours_sa01``, ``ours_bias_sa01``;
  the recordings are pure rotations). The same 200-particle run with the bias state is timed
  in its own case. No installed registry package ships a real IMU recording, so none is here.
"""

from __future__ import annotations

import math

import jax
import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import norm

from impep.models.bvm import BVMConfig
from impep.models.camera import StereoCameraModel
from impep.models.sensors.audition import (
    binaural_loglik,
    spherical_head_calibration,
    spherical_head_cues,
)
from impep.models.sensors.vestibular import (
    VestibularFilter,
    rotation_ypr,
    synthetic_rotation_imu,
    ypr_from_rotation,
)
from impep.models.sensors.vision import depth_to_loglik, depth_to_loglik_reference
from impep.reports.bench import BenchCase
from impep.reports.benchmarks._timing import cpu_ms

__all__ = ["cases"]

GROUP = "sensors"
SEED = 0


def _scene(camera: StereoCameraModel, rng: np.random.Generator):
    """A room-like depth map: a back wall, a floor, two boxes, holes; confidence in ]0, 1]."""
    u, v = camera.pixel_grid()
    depth = 6.0 + 2.0 * (u / camera.width)  # slanted back wall
    floor = v > 0.6 * camera.height
    depth[floor] = np.minimum(depth[floor], 1.2 * camera.focal_px / (v[floor] - camera.cy + 1))
    depth[(u > 100) & (u < 220) & (v > 150) & (v < 330)] = 2.3
    depth[(u > 400) & (u < 520) & (v > 120) & (v < 260)] = 3.7
    depth += rng.normal(0.0, 0.01, depth.shape)
    depth[rng.random(depth.shape) < 0.05] = np.nan
    confidence = np.clip(rng.beta(5.0, 1.5, depth.shape), 0.0, 1.0)
    return depth, confidence


def _vision_cases(quick: bool) -> list[BenchCase]:
    cfg = BVMConfig(n_distance=10, rho_min=1.0, rho_max=11.0, d_theta_deg=1, d_phi_deg=2)
    camera = StereoCameraModel(width=640, height=480)
    depth, confidence = _scene(camera, np.random.default_rng(SEED))
    params = {"cfg": list(cfg.shape), "image": [camera.height, camera.width], "seed": SEED}

    def ours(conf):
        return lambda: jax.block_until_ready(depth_to_loglik(cfg, depth, conf, camera))

    def metrics():
        lo, le, info = depth_to_loglik(cfg, depth, confidence, camera, return_info=True)
        rlo, rle, _ = depth_to_loglik_reference(cfg, depth, confidence, camera)
        ratio = np.asarray(lo - le, np.float64)
        ref = rlo - rle
        error = np.abs(ratio - ref) / np.maximum(1.0, np.abs(ref))
        return {"pixels_used": info.n_used, "pixels_ignored": info.n_ignored,
                "max_rel_error": float(error.max()),
                "cells_rel_error_over_1e-3": float((error > 1e-3).mean()),
                "cpu_ms_ours": cpu_ms(ours(confidence), 10)}

    return [
        BenchCase(
            "depth_to_loglik 640x480 -> (10, 360, 90)", GROUP, run=ours(confidence),
            reference=lambda: depth_to_loglik_reference(cfg, depth, confidence, camera),
            reference_label="NumPy float64, exact per pixel", unit_label="frame",
            metrics=metrics, target_ms=1000.0 / 60.0, params=params,
            notes="with per-pixel confidence (sigma table, 1/sigma^2 interpolation); "
                  "cells at a boundary may receive a pixel on either side in float32",
        ),
        BenchCase(
            "depth_to_loglik 640x480, no confidence", GROUP, run=ours(None),
            reference=lambda: depth_to_loglik_reference(cfg, depth, None, camera),
            reference_label="NumPy float64, exact per pixel", unit_label="frame",
            target_ms=1000.0 / 60.0, params=params,
            metrics=lambda: {"cpu_ms_ours": cpu_ms(ours(None), 10)},
        ),
    ]


def _binaural_reference(cfg, calibration, z, index):
    mean_s = calibration.mean_source.reshape(-1, len(z))
    sd_s = calibration.sd_source.reshape(-1, len(z))
    mean_b = calibration.mean_background.reshape(-1, len(z))
    sd_b = calibration.sd_background.reshape(-1, len(z))
    log_s = norm.logpdf(z, mean_s, sd_s).sum(axis=1)
    log_b = norm.logpdf(z, mean_b, sd_b).sum(axis=1)
    occupied = np.logaddexp(math.log(0.5) + log_b, math.log(0.5) + log_s)
    calibrated = calibration.calibrated.ravel()
    occupied = np.where(calibrated, occupied, 0.0)
    empty = np.where(calibrated, log_b, 0.0)
    lo = np.where(index >= 0, occupied[np.maximum(index, 0)], 0.0).reshape(cfg.shape)
    le = np.where(index >= 0, empty[np.maximum(index, 0)], 0.0).reshape(cfg.shape)
    return lo, le


def _binaural_cases(quick: bool) -> list[BenchCase]:
    cfg = BVMConfig(n_distance=10, rho_min=1.0, rho_max=11.0, d_theta_deg=1, d_phi_deg=2)
    grid = BVMConfig(n_distance=5, rho_min=1.0, rho_max=11.0, d_theta_deg=10, d_phi_deg=10,
                     log_unit=0.25)
    calibration = spherical_head_calibration(grid, rng=SEED)
    tau, ild = spherical_head_cues(1.32, math.radians(36.0), math.radians(20.0),
                                   calibration.frequencies_hz)
    z = np.concatenate([[float(tau)], ild])
    k, i, j = grid.cell_index(*cfg.cell_centers())
    index = np.where(k >= 0, (k * grid.n_theta + i) * grid.n_phi + j, -1).ravel()

    def metrics():
        lo, le = binaural_loglik(cfg, calibration, z)
        rlo, rle = _binaural_reference(cfg, calibration, z, index)
        return {"max_abs_error": float(max(np.abs(np.asarray(lo) - rlo).max(),
                                           np.abs(np.asarray(le) - rle).max()))}

    return [BenchCase(
        "binaural_loglik one Z -> (10, 360, 90)", GROUP,
        run=lambda: jax.block_until_ready(binaural_loglik(cfg, calibration, z)),
        reference=lambda: _binaural_reference(cfg, calibration, z, index),
        reference_label="NumPy/scipy.stats, same equations", unit_label="measurement",
        metrics=metrics, params={"cfg": list(cfg.shape), "auditory_grid": list(grid.shape),
                                 "seed": SEED},
        notes="calibration: simulated spherical head, 10 x 10 degree auditory cells, "
              "5 ILD channels",
    )]


def _motion(seconds: float, rate: float) -> np.ndarray:
    t = np.arange(int(seconds * rate)) / rate
    return np.stack([
        np.radians(30) * np.sin(2 * np.pi * 0.1 * t),
        np.radians(15) * np.sin(2 * np.pi * 0.07 * t + 0.3),
        np.radians(10) * np.sin(2 * np.pi * 0.13 * t + 1.0),
    ], -1)


def _rms_deg(estimate_ypr, true_ypr) -> np.ndarray:
    error = np.mod(estimate_ypr - true_ypr + np.pi, 2 * np.pi) - np.pi
    return np.degrees(np.sqrt(np.mean(error ** 2, axis=0)))


def _tilt_rms_deg(rotation, true_rotation) -> float:
    """RMS angle (deg) between the estimated and the true vertical in the sensor frame."""
    cos = np.clip(np.sum(rotation[:, 2] * true_rotation[:, 2], axis=-1), -1.0, 1.0)
    return float(np.degrees(np.sqrt(np.mean(np.arccos(cos) ** 2))))


def _vestibular_cases(quick: bool) -> list[BenchCase]:
    from ahrs.filters import EKF, Madgwick, Mahony

    rate = 100.0
    seconds = 20.0 if quick else 60.0
    true = _motion(seconds, rate)
    data = {}
    for label, bias in (("unbiased", (0.0, 0.0, 0.0)), ("biased", (0.003, -0.002, 0.004))):
        gyro, accel, _ = synthetic_rotation_imu(true, rate, sigma_gyro=0.01, sigma_accel=0.02,
                                                gyro_bias=bias, rng=SEED + 1)
        data[label] = (gyro, accel)
    true_rotation = rotation_ypr(true[:, 0], true[:, 1], true[:, 2])
    gyro, accel = data["unbiased"]

    def ahrs_rotation(quaternions):
        return Rotation.from_quat(quaternions, scalar_first=True).as_matrix()

    ours_variants = {"ours": {}, "ours_bias": {"estimate_gyro_bias": True},
                     "ours_sa01": {"sigma_a": 0.1},
                     "ours_bias_sa01": {"sigma_a": 0.1, "estimate_gyro_bias": True}}

    def comparison():
        out = {}
        for label, (g, a) in data.items():
            rotations = {name: VestibularFilter(seed=SEED, **options).run(g, a, rate).rotation
                         for name, options in ours_variants.items()}
            for name, f in (("madgwick", Madgwick), ("mahony", Mahony), ("ekf", EKF)):
                rotations[name] = ahrs_rotation(f(gyr=g, acc=a, frequency=rate).Q)
            for name, rotation in rotations.items():
                errors = (*_rms_deg(ypr_from_rotation(rotation), true),
                          _tilt_rms_deg(rotation, true_rotation))
                for axis, value in zip(("yaw", "pitch", "roll", "tilt"), errors, strict=True):
                    out[f"{label}_{name}_{axis}_rms_deg"] = float(value)
        return out

    cases = []
    for n in (200, 2000):
        stream = VestibularFilter(n_particles=n, seed=SEED)  # initialised by its first step
        position = {"t": 0}

        def one_step(stream=stream, position=position):
            t = position["t"] % len(gyro)
            position["t"] += 1
            return stream.step(gyro[t], accel[t], 1.0 / rate)

        madgwick = Madgwick(frequency=rate)
        state = {"q": np.array([1.0, 0.0, 0.0, 0.0])}

        def madgwick_step(state=state, madgwick=madgwick):
            state["q"] = madgwick.updateIMU(state["q"], gyr=gyro[1], acc=accel[1])

        cases.append(BenchCase(
            f"vestibular step, {n} particles", GROUP, run=one_step,
            warmup=lambda one_step=one_step: [one_step() for _ in range(3)],
            reference=madgwick_step, reference_label="ahrs Madgwick updateIMU",
            unit_label="sample", target_ms=1.0 if n == 200 else None,
            params={"n_particles": n, "rate_hz": rate, "seed": SEED},
            notes="streaming VestibularFilter.step: jitted step + host copy of the estimate",
        ))
    recording = len(gyro)
    cases.append(BenchCase(
        f"vestibular run {seconds:g} s at 100 Hz, 200 particles", GROUP,
        run=lambda: VestibularFilter(seed=SEED).run(gyro, accel, rate),
        reference=lambda: Madgwick(gyr=gyro, acc=accel, frequency=rate),
        reference_label="ahrs Madgwick, same samples", unit_label=f"{recording} samples",
        metrics=comparison, target_ms=float(recording),
        params={"n_particles": 200, "rate_hz": rate, "samples": recording, "seed": SEED},
        notes="metrics: RMS yaw / pitch / roll / tilt errors (deg) of ours (thesis, with the "
              "bias state, each also with sigma_a = 0.1) / ahrs Madgwick / Mahony / EKF on "
              "synthetic rotations, unbiased and with a gyro bias of (3, -2, 4) mrad/s",
    ))
    biased_gyro, biased_accel = data["biased"]
    cases.append(BenchCase(
        f"vestibular run {seconds:g} s at 100 Hz, 200 particles, gyro-bias state", GROUP,
        run=lambda: VestibularFilter(seed=SEED, estimate_gyro_bias=True).run(
            biased_gyro, biased_accel, rate),
        reference=lambda: Mahony(gyr=biased_gyro, acc=biased_accel, frequency=rate),
        reference_label="ahrs Mahony (estimates a bias), same samples",
        unit_label=f"{recording} samples", target_ms=float(recording),
        params={"n_particles": 200, "rate_hz": rate, "samples": recording, "seed": SEED,
                "estimate_gyro_bias": True},
        notes="the opt-in estimate_gyro_bias=True state (issue 21); its accuracy is in the "
              "metrics of the run above",
    ))
    return cases


def cases(quick: bool) -> list[BenchCase]:
    """The sensor-model benchmark cases (see the module docstring)."""
    return _vision_cases(quick) + _binaural_cases(quick) + _vestibular_cases(quick)
