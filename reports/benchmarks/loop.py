"""``impep bench loop``: the full active-perception loop rate (thesis secs 4.3, 5.3.4; Fig. 4.12).

The thesis reports, for N = 10, 1 deg x 2 deg (10 x 360 x 90 = 324,000 cells) on a GeForce
9800 GTX, "about 5 Hz" for the full hierarchy (all behaviours; face detection the bottleneck,
sec. 5.3.4) and 6-10 Hz for entropy-based exploration alone (sec. 4.3); impep's target is
>= 20 Hz, the BVM rate of the 50 ms audio buffers.

The measurements of a closed-loop run of the simulated head in the ``two-speakers`` room
(320 x 240 stereo at 15 Hz, 44.1 kHz audio in 50 ms buffers, 100 Hz IMU, session 1's
camera and map) are recorded once, then replayed through :func:`impep.models.perception.perceive`:
one timed call is one simulated second (20 BVM steps: every front-end, sensor model, the BVM
step with its egomotion shift, U/Q/R, the gaze posterior and the fixation logic). The
simulator's rendering is not timed: on the head the frames come from the cameras. The metrics
are the loop rate in steps per second, the per-stage times (mean ms per step, Fig. 4.5's
lanes) and the thesis's rate beside it. There is no peer implementation to compare with.
"""

from __future__ import annotations

import math
import time

import numpy as np

from impep.models.bvm import BVMConfig
from impep.models.camera import StereoCameraModel
from impep.models.hierarchy import HierarchyParams
from impep.models.perception import (
    HEAD_AXES_IMU,
    STAGES,
    Measurements,
    PerceptionConfig,
    SaliencyParams,
    StereoParams,
    init_perception,
    perceive,
)
from impep.reports.bench import BenchCase

__all__ = ["cases", "record_run"]

GROUP = "loop"
SEED = 0
STEP_S = 0.05


def _calibration(fs: float, seed: int):
    """The simulator's binaural calibration on a 10 x 10 degree auditory grid (sec. 4.2.3),
    the recipe of ``impep.experiments.active_perception.simulator_calibration`` (which this layer
    cannot import)."""
    from impep.hardware.binaural_calibration import collect_measurements, fit_calibration
    from impep.models.frontends.binaural import BinauralConfig
    from impep.stimuli.spatial import render_binaural

    grid = BVMConfig(n_distance=1, rho_min=0.5, rho_max=3.0, d_theta_deg=10.0, d_phi_deg=10.0,
                     phi_range_deg=(-20.0, 20.0), log_unit=0.01)
    processor = BinauralConfig(fs=fs, n_channels=16)
    rng = np.random.default_rng(seed)
    n = int(round(0.3 * fs))
    amplitude = 20e-6 * 10.0 ** (65.0 / 20.0)

    def render(rho, theta, phi):
        ears = render_binaural(rng.standard_normal(n) * amplitude, fs, theta, phi, rho)
        return ears[:, 0], ears[:, 1]

    measurements = collect_measurements(processor, grid, render, symmetric=True,
                                        distance_informative=False, positions="uniform",
                                        per_cell=2, rng=rng)
    return fit_calibration(measurements, grid, symmetric=True, min_sd_tau_s=2e-5,
                           min_sd_ild_db=1.0)


def _config(hierarchy: HierarchyParams, saliency: tuple[str, ...], calibration):
    return PerceptionConfig(
        bvm=BVMConfig(n_distance=10, rho_min=1.0, rho_max=2.5, d_theta_deg=1.0, d_phi_deg=2.0,
                      epsilon=0.002),
        camera=StereoCameraModel(width=320, height=240, focal_px=600.0),
        stereo=StereoParams(num_disparities=64), calibration=calibration,
        imu_to_sensor=HEAD_AXES_IMU, hierarchy=hierarchy, saliency=saliency,
        saliency_params=SaliencyParams(face_every=3), tilt_range_deg=(-15.0, 15.0),
        seed=SEED)


def record_run(config: PerceptionConfig, seconds: float, *, scenario: str = "two-speakers"):
    """Closed-loop measurements of the simulated head: one :class:`Measurements` per step."""
    from impep.hardware.sim import SimulatedHead
    from impep.stimuli.vr import load_scenario

    sim = SimulatedHead(load_scenario(scenario, seed=SEED), camera=config.camera, seed=SEED)
    state = init_perception(config)
    recorded = []
    for n in range(1, int(round(seconds / STEP_S)) + 1):
        t = n * STEP_S
        sim.advance_to(t)
        frame = sim.cameras.grab(timeout=0.0)
        audio = []
        while (buffer := sim.microphones.read(timeout=0.0)) is not None:
            audio.append(buffer)
        m = Measurements(t=t, frames=[frame] if frame is not None else [], audio=audio,
                         imu=sim.imu.read(timeout=0.0), head=sim.head.state())
        state, maps = perceive(config, state, m)
        if maps.command is not None:
            sim.head.command(*maps.command)
        recorded.append(m)
    return recorded


class _Replay:
    """Replays recorded steps through ``perceive``, one simulated second per call."""

    def __init__(self, config: PerceptionConfig, recorded, per_call: int):
        self.config, self.recorded, self.per_call = config, recorded, per_call
        self.stage_ms = {s: [] for s in STAGES}
        self._restart()

    def _restart(self) -> None:
        self.state = init_perception(self.config)
        self.cursor = 0
        self.offset = 0.0

    def __call__(self) -> None:
        for _ in range(self.per_call):
            if self.cursor == len(self.recorded):
                # start over; time keeps increasing, as perceive requires
                self.state = init_perception(self.config)
                self.cursor = 0
            m = self.recorded[self.cursor]
            self.cursor += 1
            self.state, maps = perceive(self.config, self.state, m)
            for s in STAGES:
                self.stage_ms[s].append(maps.timings[s])

    def metrics(self, thesis_hz: float) -> dict[str, float]:
        total = float(np.mean(self.stage_ms["total"]))
        out = {"steps_per_s": 1000.0 / total, "thesis_hz": thesis_hz, "target_hz": 20.0}
        out.update({f"{s}_ms": float(np.mean(v)) for s, v in self.stage_ms.items()})
        return out


def cases(quick: bool) -> list[BenchCase]:
    seconds = 2.0 if quick else 6.0
    t0 = time.perf_counter()
    calibration = _calibration(44100.0, SEED)
    calibration_s = time.perf_counter() - t0
    out = []
    for name, hierarchy, saliency, thesis_hz in (
            ("full loop, all behaviours", HierarchyParams(),
             ("auditory", "face", "optical_flow"), 5.0),
            ("full loop, exploration only", HierarchyParams.preset("exploration-only"), (),
             8.0)):
        config = _config(hierarchy, saliency, calibration)
        recorded = record_run(config, seconds)
        per_call = int(round(1.0 / STEP_S))
        replay = _Replay(config, recorded, per_call)
        calls = math.ceil(len(recorded) / per_call)
        out.append(BenchCase(
            name=f"{name} (10, 360, 90)", group=GROUP, run=replay,
            warmup=lambda r=replay, n=calls: [r() for _ in range(n)],
            unit_label="simulated second (20 BVM steps)",
            metrics=lambda r=replay, hz=thesis_hz: r.metrics(hz),
            target_ms=1000.0,
            notes=(f"thesis: {thesis_hz:g} Hz on a GeForce 9800 GTX "
                   f"({'sec. 5.3.4: about 5 Hz' if thesis_hz == 5.0 else 'sec. 4.3: 6-10 Hz'})"
                   f"; target >= 20 steps/s (one call <= 1000 ms); {len(recorded)} recorded "
                   f"steps of two-speakers replayed; binaural calibration "
                   f"{calibration_s:.1f} s"),
            params={"cells": config.bvm.n_cells, "camera": [240, 320], "seed": SEED,
                    "recorded_s": seconds}))
    return out
