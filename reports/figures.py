"""Figures of impep's reports: the thesis's model figures, sessions, studies and simulations.

Every ``fig_*`` function draws with Matplotlib's object interface (a fresh
:class:`matplotlib.figure.Figure`, no ``pyplot`` state, no display needed), returns the Figure
and, when ``path`` is given, saves it there as a PNG. The thesis figures are split into a pure
``compute_*`` function that returns the numbers (NumPy arrays and floats, from the model
library itself) and a ``fig_*`` function that draws them, so that the report can state the
numbers in words beside the picture (:mod:`impep.reports.build`).

Thesis figures (``impep report thesis``)
-----------------------------------------
* Fig. 2.14, :func:`compute_direct_vision` / :func:`fig_direct_vision`: the occlusion-aware
  direct vision model ``P(Z | O_C C)`` for ``[C = 14]``, ``P_Empty = .9``, N = 40, ideal
  (Dirac) and Gaussian (``sigma_rho = 1 mm``) elementary models (eqs 2.17-2.23).
* Fig. 2.15, :func:`compute_line_of_sight` / :func:`fig_line_of_sight`: one step of inference
  along a line of sight for the three readings of the caption.
* Fig. 2.17, :func:`compute_binaural_localisation` / :func:`fig_binaural_localisation`: a
  source at 1.32 m, 36 deg, 20 deg rendered to the two ears, processed by the binaural
  front-end and one BVM step; cells with ``P(O) > .75`` and the two directions of front-back
  confusion.
* Fig. 2.18, :func:`compute_vestibular` / :func:`fig_vestibular`: yaw and pitch of the
  vestibular particle filter (200 particles, ``sigma_A = 0.3``, ``sigma_Omega = 1``) on
  synthetic IMU data with known truth.
* Fig. 4.12, :func:`compute_processing_times` / :func:`fig_processing_times`: time per step of
  each BVM activity of Fig. 4.5 against ``N`` for ``dphi = 2`` and 1 deg, measured here.
* Fig. 5.7, :func:`compute_hierarchy_betas` / :func:`fig_hierarchy_betas`: the Beta
  distributions of the baseline hierarchy.

Data figures
------------
* sessions: :func:`fig_response_timelines`, :func:`fig_percent_by_condition`,
  :func:`fig_frame_timing`;
* studies: :func:`fig_condition_bars` (thesis-style bars of Figs 3.1b-c, 3.2, 3.4-3.6),
  :func:`fig_observer_posteriors`, :func:`fig_posterior_predictive`;
* simulations: :func:`fig_map_snapshots` (projections like Figs 4.13-4.16),
  :func:`fig_gaze_timeline` (Fig. 5.10), :func:`fig_stage_timings`.

Choices where the thesis is silent
----------------------------------
* Fig. 2.15 draws the posterior per cell as a step function of metric depth (each cell's
  value across its distance interval) and the elementary model of the reading's cell as the
  probability of each reading cell, on a second axis.
* Fig. 2.17: the thesis processed a recording of its own head; here the source is rendered
  with the spherical-head model of :mod:`impep.stimuli.spatial`, and the calibration is made the
  same way (sec. 4.2.3 procedure, :mod:`impep.hardware.binaural_calibration`). That head carries no
  distance cue, so the occupied cells fill whole lines of sight (the thesis's real head gave
  some distance information through near-field ILDs). The map is the personal-space map of
  Fig. 4.14 (N = 10, 1-2.5 m) with 2 x 2 degree cells.
* Fig. 2.18: the thesis compared with the Xsens firmware's magnetometer-aided estimate; the
  synthetic data here have a known truth, which is plotted instead, with plain gyro
  integration for comparison (drift in yaw; pitch bounded by gravity in the filter).
* Fig. 4.12 times the jitted kernels on this machine's JAX device (CPU by default), median of
  repeated calls after a warm-up that includes compilation, for BVM filter, vision sensor
  model (a full depth map), auditory sensor model, entropy-based exploration (U_C) and gaze
  posterior (eq. 5.5).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError, DataError

__all__ = [
    "LEVEL_LABELS",
    "STATE_COLOURS",
    "compute_binaural_localisation",
    "compute_direct_vision",
    "compute_hierarchy_betas",
    "compute_line_of_sight",
    "compute_processing_times",
    "compute_vestibular",
    "fig_binaural_localisation",
    "fig_condition_bars",
    "fig_direct_vision",
    "fig_frame_timing",
    "fig_gaze_timeline",
    "fig_hierarchy_betas",
    "fig_line_of_sight",
    "fig_map_snapshots",
    "fig_observer_posteriors",
    "fig_percent_by_condition",
    "fig_posterior_predictive",
    "fig_processing_times",
    "fig_response_timelines",
    "fig_stage_timings",
    "fig_vestibular",
    "save",
]

#: Colours of the response states of a time line (sec. 3.2.2).
STATE_COLOURS = {"A": "#2b7bba", "B": "#e5862d", "both": "#8e44ad", "none": "#d9d9d9"}

#: Short names of the hierarchy levels, as the annotation lanes of Fig. 5.10 write them.
LEVEL_LABELS = {"exploration": "AE", "auditory": "AS", "optical_flow": "OF", "face": "FD",
                "ior": "IoR"}

_LEVEL_COLOURS = {"exploration": "#4daf4a", "auditory": "#377eb8", "optical_flow": "#ff7f00",
                  "face": "#e41a1c", "ior": "#984ea3"}

#: The thesis's vision-model map (Figs 2.14-2.15): N = 40, 1-11 m.
_THESIS_LINE = dict(n_distance=40, rho_min=1.0, rho_max=11.0, d_theta_deg=1.0, d_phi_deg=2.0)


def save(figure: Figure, path: str | Path | None, dpi: int = 110) -> Figure:
    """Save ``figure`` as a PNG at ``path`` (folders created) and return it; no-op for None."""
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        figure.savefig(path, dpi=dpi, format="png")
    return figure


def _figure(width: float, height: float) -> Figure:
    return Figure(figsize=(width, height), layout="constrained")


# ======================================================================== Fig. 2.14
def compute_direct_vision(*, cell: int = 13, p_empty: float = 0.9,
                          sigma_rho: float = 0.001) -> dict[str, Any]:
    """The direct vision model of Fig. 2.14 for both elementary models.

    Parameters
    ----------
    cell : int
        Zero-based cell ``C`` (13 is the thesis's ``[C = 14]``).
    p_empty : float
        ``P_Empty`` (0.9).
    sigma_rho : float
        Spread of the Gaussian elementary model, metres (1 mm).

    Returns
    -------
    dict
        ``cfg``, ``cell``, ``p_empty``, ``sigma_rho`` and, for ``"dirac"`` and
        ``"gaussian"``, ``(p_z_occupied, p_z_empty)`` arrays of ``N + 1`` readings (last:
        "No Detection"), plus summary numbers under ``"facts"``: for each model the
        likelihoods at ``Z = C``, the largest difference between the two for ``Z < C`` and
        the probability of a reading beyond ``C`` under each hypothesis.

    Examples
    --------
    >>> data = compute_direct_vision()
    >>> round(data["facts"]["dirac"]["at_cell_occupied"], 4)
    0.2542
    """
    from impep.models.sensors.vision import direct_model, elementary_dirac, elementary_gaussian

    cfg = BVMConfig(**_THESIS_LINE)
    n = cfg.n_distance
    models = {"dirac": elementary_dirac(n), "gaussian": elementary_gaussian(cfg, sigma_rho)}
    out: dict[str, Any] = {"cfg": cfg, "cell": cell, "p_empty": p_empty,
                           "sigma_rho": sigma_rho, "facts": {}}
    for name, elementary in models.items():
        p_occ, p_emp = direct_model(n, cell, p_empty, elementary)
        out[name] = (p_occ, p_emp)
        out["facts"][name] = {
            "at_cell_occupied": float(p_occ[cell]), "at_cell_empty": float(p_emp[cell]),
            "max_difference_before": float(np.max(np.abs(p_occ[:cell] - p_emp[:cell])))
            if cell else 0.0,
            "beyond_occupied": float(p_occ[cell + 1:n].sum()),
            "beyond_empty": float(p_emp[cell + 1:n].sum()),
            "no_detection_occupied": float(p_occ[n]), "no_detection_empty": float(p_emp[n]),
        }
    return out


def fig_direct_vision(data: Mapping[str, Any], path=None) -> Figure:
    """Fig. 2.14: ``P(Z | [O_C = 1] C)`` and ``P(Z | [O_C = 0] C)`` against the reading."""
    fig = _figure(9, 5.6)
    axes = fig.subplots(2, 1, sharex=True)
    n = data["cfg"].n_distance
    z = np.arange(1, n + 2)  # thesis numbering; the last is "No Detection"
    titles = {"dirac": "ideal sensor model (Dirac)",
              "gaussian": f"Gaussian elementary model, sigma_rho = {data['sigma_rho'] * 1e3:g} mm"}
    for ax, name in zip(axes, ("dirac", "gaussian"), strict=True):
        p_occ, p_emp = data[name]
        ax.bar(z - 0.2, p_occ, width=0.4, color="#c0392b", label="P(Z | [O_C = 1] [C = "
               f"{data['cell'] + 1}])")
        ax.bar(z + 0.2, p_emp, width=0.4, color="#2e86c1", label="P(Z | [O_C = 0] [C = "
               f"{data['cell'] + 1}])")
        ax.axvline(data["cell"] + 1, color="k", ls=":", lw=1)
        ax.set_ylabel("probability")
        ax.set_title(titles[name], fontsize=10)
        ax.legend(fontsize=8, loc="upper right")
    axes[1].set_xticks(list(range(1, n + 1, 3)) + [n + 1],
                       [str(k) for k in range(1, n + 1, 3)] + ["ND"])
    axes[1].set_xlabel("reading Z (cell number; ND = no detection)")
    fig.suptitle(f"Direct vision sensor model (Fig. 2.14): C = {data['cell'] + 1}, "
                 f"P_Empty = {data['p_empty']:g}, N = {n}, rho 1-11 m", fontsize=11)
    return save(fig, path)


# ======================================================================== Fig. 2.15
def compute_line_of_sight(cases: Sequence[tuple[float, float]] = ((0.02, 1.2), (0.1, 2.0),
                                                                  (0.1, 5.0)),
                          *, p_empty: float = 0.9, prior: float = 0.5) -> dict[str, Any]:
    """One inference step along a line of sight for each ``(sigma_rho, reading distance)``.

    Parameters
    ----------
    cases : sequence of (float, float)
        ``sigma_rho`` (metres) and the distance of the reading (metres); the caption's three.
    p_empty, prior : float
        ``P_Empty`` of the direct model and the prior occupancy of every cell.

    Returns
    -------
    dict
        ``cfg``, ``edges`` (metres) and ``cases``: a list of dicts with ``sigma_rho``,
        ``distance``, ``reading`` (zero-based cell), ``posterior`` (N,), ``elementary``
        (``P_reading(Z)``, N + 1) and summary numbers: the largest posterior in front of the
        reading (cells ending more than ``3 sigma`` before it), the posterior of the reading's
        cell, the mean absolute departure from the prior behind it (cells starting more than
        ``3 sigma`` after it), and the number of cells with posterior above 0.6.

    Examples
    --------
    >>> data = compute_line_of_sight([(0.02, 1.2)])
    >>> case = data["cases"][0]
    >>> case["reading"], case["front_max"] < 0.1, case["at_reading"] > 0.5
    (23, True, True)
    """
    from impep.models.sensors.vision import elementary_gaussian, occupancy_posterior

    cfg = BVMConfig(**_THESIS_LINE)
    edges = cfg.distance_edges()
    out = {"cfg": cfg, "edges": edges, "p_empty": p_empty, "prior": prior, "cases": []}
    for sigma, distance in cases:
        reading = int(cfg.distance_index(distance))
        if reading < 0:
            raise ConfigError(f"reading distance {distance} m is outside the map "
                              f"({cfg.rho_min}-{cfg.rho_max} m)")
        elementary = elementary_gaussian(cfg, sigma)
        posterior = occupancy_posterior(p_empty, elementary, reading, prior)
        front = edges[1:] < distance - 3 * sigma
        behind = edges[:-1] > distance + 3 * sigma
        out["cases"].append({
            "sigma_rho": sigma, "distance": distance, "reading": reading,
            "posterior": posterior, "elementary": elementary[reading],
            "front_max": float(posterior[front].max()) if front.any() else math.nan,
            "at_reading": float(posterior[reading]),
            "behind_departure": float(np.abs(posterior[behind] - prior).mean())
            if behind.any() else math.nan,
            "n_above_0_6": int(np.count_nonzero(posterior > 0.6)),
        })
    return out


def fig_line_of_sight(data: Mapping[str, Any], path=None) -> Figure:
    """Fig. 2.15: posterior occupancy (red) and elementary model (blue) along the line.

    The depth axis is logarithmic in ``rho - rho_min`` (tick labels in metres of depth), the
    scale on which the log-spherical cells are evenly spaced, so that the millimetre-wide
    near cells and the metre-wide far ones are all visible.
    """
    cases = data["cases"]
    fig = _figure(9, 2.6 * len(cases))
    axes = np.atleast_1d(fig.subplots(len(cases), 1))
    edges = data["edges"]
    cfg = data["cfg"]
    unit = cfg.log_unit

    def forward(rho):
        return np.log10(np.maximum(np.asarray(rho, dtype=float) - cfg.rho_min, unit * 0.5))

    def inverse(x):
        return cfg.rho_min + 10.0 ** np.asarray(x, dtype=float)

    ticks = [1.002, 1.01, 1.05, 1.2, 1.5, 2.0, 3.0, 5.0, 8.0, 11.0]
    for ax, case in zip(axes, cases, strict=True):
        ax.set_xscale("function", functions=(forward, inverse))
        ax.stairs(case["posterior"], edges, color="#c0392b", lw=1.6,
                  label="P([O_C = 1] | [Z = k] C)")
        for e in edges:
            ax.axvline(e, color="k", ls="--", lw=0.4, alpha=0.35)
        ax.axvline(cfg.rho_max, color="k", lw=1.2)
        ax.axvline(case["distance"], color="#2e86c1", lw=0.8, ls=":")
        ax.axhline(data["prior"], color="0.5", lw=0.6)
        ax.set_ylim(-0.03, 1.03)
        ax.set_ylabel("P(O = 1)")
        twin = ax.twinx()
        twin.stairs(case["elementary"][:-1], edges, color="#2e86c1", lw=1.2,
                    label="P_k(Z) (elementary model of cell k)")
        twin.set_ylabel("P_k(Z)", color="#2e86c1")
        twin.set_ylim(0, max(1e-9, case["elementary"][:-1].max()) * 1.1)
        ax.set_title(f"sigma_rho = {case['sigma_rho'] * 1e3:g} mm, reading at "
                     f"{case['distance']:g} m (cell k = {case['reading'] + 1})", fontsize=10)
        lines = ax.get_legend_handles_labels()
        more = twin.get_legend_handles_labels()
        ax.legend(lines[0] + more[0], lines[1] + more[1], fontsize=8, loc="upper left")
        ax.set_xlim(edges[0], cfg.rho_max * 1.02)
        ax.set_xticks(ticks, [f"{v:g}" for v in ticks])
    axes[-1].set_xlabel("depth along the line of sight (m; logarithmic in rho - rho_min, "
                        "where the cells are evenly spaced)")
    fig.suptitle("Inference with the vision sensor model along a line of sight (Fig. 2.15): "
                 f"N = {cfg.n_distance}, rho {cfg.rho_min:g}-{cfg.rho_max:g} m, "
                 f"b = {cfg.base:.4f}", fontsize=11)
    return save(fig, path)


# ======================================================================== Fig. 2.17
def compute_binaural_localisation(*, source=(1.32, 36.0, 20.0), threshold: float = 0.75,
                                  seed: int = 0, fs: float = 44100.0, n_channels: int = 16,
                                  snippet_s: float = 0.5, per_cell: int = 2,
                                  auditory_cell_deg: float = 10.0,
                                  progress: Callable[[int, int], None] | None = None
                                  ) -> dict[str, Any]:
    """A single BVM inference step from the binaural processing of one audio snippet.

    The snippet (white noise, 65 dB SPL at 1 m, ``snippet_s`` long) is rendered from
    ``source`` to the two ears (:func:`impep.stimuli.spatial.render_binaural`, spherical head, with
    its distance); the calibration is the sec. 4.2.3 procedure with the same renderer on a
    10 x 10 degree auditory grid (``auditory_cell_deg``; elevations -40..40 deg,
    symmetry-reduced); the binaural
    processor (:func:`impep.models.frontends.binaural.analyse`) gives the ``Z`` vector(s) of the
    last window; :func:`impep.models.sensors.audition.binaural_loglik` and one
    :func:`impep.models.bvm.step` from the uninformed map give ``P(O)``.

    Parameters
    ----------
    source : (rho_m, theta_deg, phi_deg)
        Source position (Fig. 2.17: 1.32 m, 36 deg, 20 deg).
    threshold : float
        Cells above this occupancy are shown (0.75).
    seed : int
        Seed of the noise and of the calibration positions.
    fs, n_channels : float, int
        Audio rate and gammatone channels.
    snippet_s : float
        Length of the snippet, seconds.
    per_cell : int
        Calibration recordings per auditory cell.
    auditory_cell_deg : float
        Azimuth and elevation size of the auditory grid's cells (10 deg).
    progress : callable or None
        ``progress(done, total)`` during the calibration.

    Returns
    -------
    dict
        ``cfg``, ``source``, ``occupancy`` (map), ``cells`` (k, i, j of the cells above the
        threshold), their Cartesian ``points`` (n, 3), ``z`` (the cue vectors), the MAP
        direction of :func:`impep.models.sensors.audition.sound_source_map`, and facts: the number
        of cells above the threshold, the fractions within 15 degrees of the true direction
        and of its front-back mirror ``(180 - theta, phi)``, the largest occupancy near each,
        and the seed.
    """
    from impep.hardware.binaural_calibration import collect_measurements, fit_calibration
    from impep.models.bvm import init_state, occupancy, step
    from impep.models.frontends.binaural import BinauralConfig, analyse
    from impep.models.sensors.audition import binaural_loglik, sound_source_map
    from impep.stimuli.spatial import render_binaural

    rho_s, theta_deg, phi_deg = (float(v) for v in source)
    theta_s, phi_s = math.radians(theta_deg), math.radians(phi_deg)
    generator = np.random.default_rng(seed)
    amplitude = 20e-6 * 10.0 ** (65.0 / 20.0)  # Pa RMS at 1 m (full scale is 1 Pa)
    n_cal = int(round(0.3 * fs))

    def render(rho: float, theta: float, phi: float, n: int = n_cal):
        noise = generator.standard_normal(n) * amplitude
        ears = render_binaural(noise, fs, theta, phi, rho, method="spherical-head")
        return ears[:, 0], ears[:, 1]

    grid = BVMConfig(n_distance=1, rho_min=0.5, rho_max=3.0, d_theta_deg=auditory_cell_deg,
                     d_phi_deg=auditory_cell_deg, phi_range_deg=(-40.0, 40.0), log_unit=0.01)
    processor = BinauralConfig(fs=fs, n_channels=n_channels)
    measurements = collect_measurements(processor, grid, render, symmetric=True,
                                        distance_informative=False, positions="uniform",
                                        per_cell=per_cell, rng=generator, progress=progress)
    calibration = fit_calibration(measurements, grid, symmetric=True,
                                  meta={"source": "report thesis Fig. 2.17", "seed": seed},
                                  min_sd_tau_s=2e-5, min_sd_ild_db=1.0)
    left, right = render(rho_s, theta_s, phi_s, n=int(round(snippet_s * fs)))
    frames = analyse(left, right, fs, buffer_s=snippet_s, config=processor)
    cues = [cue for frame in frames for cue in frame.cues]
    if not cues:
        raise DataError("the binaural processor detected no source in the snippet")
    z = np.stack([np.asarray(cue.z, dtype=np.float64) for cue in cues[-1:]])
    cfg = BVMConfig(n_distance=10, rho_min=1.0, rho_max=2.5, d_theta_deg=2.0, d_phi_deg=2.0)
    loglik_occupied, loglik_empty = binaural_loglik(cfg, calibration, z)
    state = step(cfg, init_state(cfg), loglik_occupied, loglik_empty)
    p = np.asarray(occupancy(state), dtype=np.float64)
    k, i, j = np.nonzero(p > threshold)
    rho, theta, phi = cfg.cell_center(k, i, j)
    from impep.models.frames import spherical_to_cartesian

    points = np.stack(spherical_to_cartesian(rho, theta, phi), axis=-1)
    directions = np.stack(spherical_to_cartesian(1.0, theta, phi), axis=-1)

    def near(t, f):
        axis = np.array(spherical_to_cartesian(1.0, t, f))
        return directions @ axis > math.cos(math.radians(15.0))

    true_near = near(theta_s, phi_s)
    mirror_near = near(math.pi - theta_s, phi_s)
    source_map = sound_source_map(cfg, calibration, z)

    def best(mask_fn):
        kk, ii, jj = np.meshgrid(*(np.arange(s) for s in cfg.shape), indexing="ij")
        _, th, ph = cfg.cell_center(kk, ii, jj)
        d = np.stack(spherical_to_cartesian(1.0, th, ph), axis=-1)
        axis = np.array(spherical_to_cartesian(1.0, *mask_fn))
        return float(p[d @ axis > math.cos(math.radians(15.0))].max())

    n_drawn = int(len(k))
    lateral = np.degrees(np.arcsin(np.clip(np.sin(theta) * np.cos(phi), -1, 1)))
    direction_max = p.max(axis=0)
    return {
        "cfg": cfg, "source": (rho_s, theta_s, phi_s), "occupancy": p, "threshold": threshold,
        "cells": np.stack([k, i, j], axis=-1), "points": points, "z": z,
        "map_direction": (source_map.theta, source_map.phi), "seed": seed,
        "direction_max": direction_max,
        "facts": {
            "lateral_true_deg": math.degrees(math.asin(math.sin(theta_s) * math.cos(phi_s))),
            "lateral_mean_deg": float(lateral.mean()) if n_drawn else math.nan,
            "lateral_sd_deg": float(lateral.std()) if n_drawn else math.nan,
            "fraction_front": float((points[:, 2] > 0).mean()) if n_drawn else math.nan,
            "n_above": n_drawn,
            "fraction_near_true": float(true_near.mean()) if n_drawn else 0.0,
            "fraction_near_mirror": float(mirror_near.mean()) if n_drawn else 0.0,
            "max_near_true": best((theta_s, phi_s)),
            "max_near_mirror": best((math.pi - theta_s, phi_s)),
            "map_theta_deg": math.degrees(source_map.theta),
            "map_phi_deg": math.degrees(source_map.phi),
            "itd_us": float(z[0, 0] * 1e6),
            "n_calibration_vectors": int(len(measurements.z)),
        },
    }


def fig_binaural_localisation(data: Mapping[str, Any], path=None) -> Figure:
    """Fig. 2.17: occupied cells after one auditory step, with the two confusable directions.

    Three panels: the cells above the threshold in 3-D (egocentric axes in blue, dashed lines
    along ``(theta, phi)`` and ``(180 - theta, phi)``), a top view, and the direction map
    (largest ``P(O)`` over distance per azimuth and elevation) with both directions marked.
    """
    fig = _figure(15, 5.0)
    ax3 = fig.add_subplot(1, 3, 1, projection="3d")
    top = fig.add_subplot(1, 3, 2)
    sky = fig.add_subplot(1, 3, 3)
    points = data["points"]
    rho_s, theta_s, phi_s = data["source"]
    cfg = data["cfg"]
    p = data["occupancy"][tuple(data["cells"].T)] if len(points) else np.array([])
    # Matplotlib's 3-D axes: x = X (left), y = Z (forward), z = Y (up).
    if len(points):
        ax3.scatter(points[:, 0], points[:, 2], points[:, 1], s=2, c="#c0392b",
                    alpha=0.35, depthshade=False)
    length = cfg.rho_max
    for t, label in ((theta_s, "(theta, phi)"), (math.pi - theta_s, "(180 - theta, phi)")):
        d = length * np.array([math.cos(phi_s) * math.sin(t), math.sin(phi_s),
                               math.cos(phi_s) * math.cos(t)])
        ax3.plot([0, d[0]], [0, d[2]], [0, d[1]], "k--", lw=1.2)
        ax3.text(d[0], d[2], d[1], label, fontsize=8)
    for vec, name in (([1, 0, 0], "X"), ([0, 1, 0], "Y"), ([0, 0, 1], "Z")):
        v = 0.8 * np.asarray(vec, float)
        ax3.plot([0, v[0]], [0, v[2]], [0, v[1]], color="#2e86c1", lw=2.5)
        ax3.text(v[0], v[2], v[1], name, color="#2e86c1", fontsize=10)
    ax3.set_xlim(length, -length)  # X is to the left: show left on the left
    ax3.set_ylim(-length, length)
    ax3.set_zlim(-length, length)
    ax3.set_xlabel("X (left, m)", fontsize=8)
    ax3.set_ylabel("Z (forward, m)", fontsize=8)
    ax3.set_zlabel("Y (up, m)", fontsize=8)
    ax3.tick_params(labelsize=7)
    ax3.view_init(elev=18, azim=-125)
    ax3.set_title(f"{len(points)} cells with P(O) > {data['threshold']:g}", fontsize=10)
    if len(points):
        order = np.argsort(p)
        sc = top.scatter(points[order, 0], points[order, 2], s=3, c=p[order], cmap="Reds",
                         vmin=data["threshold"], vmax=1.0)
        fig.colorbar(sc, ax=top, label="P(O)", shrink=0.8)
    for t in (theta_s, math.pi - theta_s):
        top.plot([0, length * math.sin(t)], [0, length * math.cos(t)], "k--", lw=1)
    top.plot(rho_s * math.cos(phi_s) * math.sin(theta_s),
             rho_s * math.cos(phi_s) * math.cos(theta_s), marker="*", ms=14, color="gold",
             mec="k", ls="none", label="source")
    circle = np.linspace(0, 2 * np.pi, 200)
    for r in (cfg.rho_min, cfg.rho_max):
        top.plot(r * np.sin(circle), r * np.cos(circle), color="0.7", lw=0.6)
    top.set_aspect("equal")
    top.set_xlim(length + 0.2, -length - 0.2)
    top.set_xlabel("X (left, m)")
    top.set_ylabel("Z (forward, m)")
    top.legend(fontsize=8, loc="lower right")
    top.set_title("top view (all elevations)", fontsize=10)
    image = sky.imshow(data["direction_max"].T, origin="lower", aspect="auto", cmap="Reds",
                       vmin=0.0, vmax=1.0,
                       extent=[math.degrees(cfg.theta_min),
                               math.degrees(cfg.theta_min + cfg.n_theta * cfg.d_theta),
                               math.degrees(cfg.phi_min),
                               math.degrees(cfg.phi_min + cfg.n_phi * cfg.d_phi)])
    sky.invert_xaxis()  # positive azimuth (left) on the left, as seen from the head
    sky.plot(math.degrees(theta_s), math.degrees(phi_s), "*", ms=14, color="gold", mec="k",
             label="source (theta, phi)")
    sky.plot(180 - math.degrees(theta_s), math.degrees(phi_s), "o", ms=9, mfc="none",
             mec="k", label="mirror (180 - theta, phi)")
    sky.set_xlabel("azimuth theta (deg, positive left)")
    sky.set_ylabel("elevation phi (deg)")
    sky.set_ylim(-60, 60)
    sky.legend(fontsize=8, loc="lower left")
    fig.colorbar(image, ax=sky, label="max over distance of P(O)", shrink=0.8)
    sky.set_title("direction map", fontsize=10)
    fig.suptitle(f"Binaural localisation, one BVM step (Fig. 2.17): source at {rho_s:g} m, "
                 f"{math.degrees(theta_s):g} deg, {math.degrees(phi_s):g} deg", fontsize=11)
    return save(fig, path)


# ======================================================================== Fig. 2.18
def compute_vestibular(*, duration_s: float = 30.0, rate_hz: float = 100.0,
                       n_particles: int = 200, sigma_a: float = 0.3, sigma_omega: float = 1.0,
                       gyro_bias=(0.003, -0.002, 0.004), sigma_gyro: float = 0.01,
                       sigma_accel: float = 0.02, seed: int = 0) -> dict[str, Any]:
    """The vestibular particle filter on synthetic head rotations with known truth (Fig. 2.18).

    The head yaws (+-40 deg, 0.1 Hz plus 0.23 Hz) and pitches (+-20 deg, 0.15 Hz) without
    translating; :func:`impep.models.sensors.vestibular.synthetic_rotation_imu` gives the gyro and
    accelerometer readings with white noise and a constant gyro bias (the source of drift).

    Returns
    -------
    dict
        ``t`` (s), ``truth``, ``filter``, ``gyro_only`` (yaw, pitch, roll per sample, rad)
        and facts: RMS yaw and pitch errors of the filter and of plain gyro integration, the
        final yaw drift of the filter, and the parameters and seed.
    """
    from scipy.spatial.transform import Rotation

    from impep.models.sensors.vestibular import (
        VestibularFilter,
        synthetic_rotation_imu,
        ypr_from_rotation,
    )

    n = int(round(duration_s * rate_hz))
    t = np.arange(n) / rate_hz
    yaw = np.radians(30.0) * np.sin(2 * np.pi * 0.1 * t) + np.radians(10.0) * np.sin(
        2 * np.pi * 0.23 * t)
    pitch = np.radians(20.0) * np.sin(2 * np.pi * 0.15 * t + 0.5)
    truth = np.stack([yaw, pitch, np.zeros(n)], axis=-1)
    gyro, accel, rotation = synthetic_rotation_imu(truth, rate_hz, sigma_gyro=sigma_gyro,
                                                   sigma_accel=sigma_accel,
                                                   gyro_bias=gyro_bias, rng=seed)
    track = VestibularFilter(n_particles=n_particles, sigma_a=sigma_a,
                             sigma_omega=sigma_omega, sigma_gyro=sigma_gyro,
                             sigma_accel=sigma_accel, seed=seed).run(gyro, accel, rate_hz)
    # Dead reckoning from the first true orientation: R_t = R_{t-1} exp(omega dt).
    steps = Rotation.from_rotvec(gyro[1:] / rate_hz)
    current = Rotation.from_matrix(rotation[0])
    integrated = [current.as_matrix()]
    for s in steps:
        current = current * s
        integrated.append(current.as_matrix())
    gyro_only = np.asarray(ypr_from_rotation(np.asarray(integrated)))

    def rms(a, b):
        wrapped = np.remainder(a - b + np.pi, 2 * np.pi) - np.pi
        return float(np.sqrt(np.mean(wrapped ** 2)))

    estimate = np.asarray(track.ypr)
    return {
        "t": t, "truth": truth, "filter": estimate, "gyro_only": gyro_only,
        "ypr_std": np.asarray(track.ypr_std),
        "facts": {
            "rms_yaw_deg": math.degrees(rms(estimate[:, 0], truth[:, 0])),
            "rms_pitch_deg": math.degrees(rms(estimate[:, 1], truth[:, 1])),
            "rms_yaw_gyro_deg": math.degrees(rms(gyro_only[:, 0], truth[:, 0])),
            "rms_pitch_gyro_deg": math.degrees(rms(gyro_only[:, 1], truth[:, 1])),
            "final_yaw_error_deg": math.degrees(float(np.remainder(
                estimate[-1, 0] - truth[-1, 0] + np.pi, 2 * np.pi) - np.pi)),
            "final_pitch_error_deg": math.degrees(float(estimate[-1, 1] - truth[-1, 1])),
            "final_pitch_error_gyro_deg": math.degrees(float(gyro_only[-1, 1] - truth[-1, 1])),
            "n_particles": n_particles, "sigma_a": sigma_a, "sigma_omega": sigma_omega,
            "duration_s": float(duration_s),
            "gyro_bias_deg_s": [math.degrees(b) for b in gyro_bias], "rate_hz": rate_hz,
            "seed": seed,
        },
    }


def fig_vestibular(data: Mapping[str, Any], path=None) -> Figure:
    """Fig. 2.18: yaw (top) and pitch (bottom): truth, the Bayesian filter, gyro integration."""
    fig = _figure(9, 5.6)
    axes = fig.subplots(2, 1, sharex=True)
    t = data["t"]
    for ax, index, name in zip(axes, (0, 1), ("yaw", "pitch"), strict=True):
        ax.plot(t, np.degrees(data["truth"][:, index]), color="k", lw=1.4, label="truth")
        mean = np.degrees(data["filter"][:, index])
        spread = np.degrees(data["ypr_std"][:, index])
        ax.plot(t, mean, color="#c0392b", lw=1.1, label="Bayesian filter (particles)")
        ax.fill_between(t, mean - 2 * spread, mean + 2 * spread, color="#c0392b", alpha=0.2,
                        lw=0)
        ax.plot(t, np.degrees(data["gyro_only"][:, index]), color="#2e86c1", lw=1, ls="--",
                label="gyro integration only")
        ax.set_ylabel(f"{name} (deg)")
        ax.legend(fontsize=8, loc="upper right")
    axes[1].set_xlabel("time (s)")
    facts = data["facts"]
    fig.suptitle(f"Vestibular processing (Fig. 2.18): {facts['n_particles']} particles, "
                 f"sigma_A = {facts['sigma_a']:g} m/s^2, sigma_Omega = "
                 f"{facts['sigma_omega']:g} rad/s, {facts['rate_hz']:g} Hz", fontsize=11)
    return save(fig, path)


# ========================================================================= Fig. 5.7
def compute_hierarchy_betas(params=None, n: int = 999) -> dict[str, Any]:
    """Densities of every level's Beta distribution (Fig. 5.7), from :mod:`impep.models.hierarchy`.

    Returns
    -------
    dict
        ``x`` (n,), ``densities`` (level -> (n,)), ``params`` (level -> (alpha, beta)) and
        facts: the density ratio ``p(0.95) / p(0.5)`` of each level (how strongly the level
        prefers high values of its variable).

    Examples
    --------
    >>> data = compute_hierarchy_betas()
    >>> data["params"]["exploration"], data["params"]["auditory"]
    ((1.0, 0.92), (1.0, 0.01))
    """
    from impep.models.hierarchy import HierarchyParams, beta_log_density

    params = HierarchyParams() if params is None else params
    x = np.linspace(0.0005, 0.9995, n)
    densities, shapes, ratios = {}, {}, {}
    for level in params.levels:
        dist = params.level(level)
        densities[level] = np.exp(np.asarray(beta_log_density(x, dist), dtype=np.float64))
        shapes[level] = (float(dist.alpha), float(dist.beta))
        lo, hi = np.exp(np.asarray(beta_log_density(np.array([0.5, 0.95]), dist),
                                   dtype=np.float64))
        ratios[level] = float(hi / lo)
    return {"x": x, "densities": densities, "params": shapes, "facts": {"ratio_095_05": ratios}}


def fig_hierarchy_betas(data: Mapping[str, Any], path=None) -> Figure:
    """Fig. 5.7: the Beta distributions of the hierarchy's levels."""
    fig = _figure(8, 4.4)
    ax = fig.subplots()
    for level, density in data["densities"].items():
        a, b = data["params"][level]
        ax.plot(data["x"], density, lw=1.6, color=_LEVEL_COLOURS.get(level),
                label=f"{LEVEL_LABELS.get(level, level)} {level}: alpha = {a:g}, beta = {b:g}")
    ax.set_yscale("log")
    ax.set_xlabel("value of the level's variable (U_C, Q_C^i or R_C)")
    ax.set_ylabel("density (log scale)")
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title("Beta distributions of the active perception hierarchy, baseline (Fig. 5.7)",
                 fontsize=11)
    return save(fig, path)


# ======================================================================== Fig. 4.12
def compute_processing_times(n_values: Sequence[int] = (5, 7, 9, 11),
                             d_phi_values: Sequence[float] = (2.0, 1.0), *, repeats: int = 5,
                             d_theta_deg: float = 1.0, seed: int = 0,
                             progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Median time per call of each BVM activity of Fig. 4.5 against ``N`` (Fig. 4.12).

    For every ``N`` and ``dphi`` (``dtheta = d_theta_deg``, 1 deg as the thesis; the whole
    sphere, 1-2.5 m) the jitted
    kernels are called once to compile, then ``repeats`` times, each blocked until done:
    ``bvm`` (:func:`impep.models.bvm.step` with an egomotion shift), ``vision`` (the depth-map
    kernel
    of :func:`impep.models.sensors.vision.make_depth_to_loglik` on a 320 x 240 map of a plane 1.6 m
    ahead, with confidence), ``audition`` (:func:`impep.models.sensors.audition.binaural_loglik`
    with a spherical-head calibration on a 10 x 10 degree grid), ``exploration``
    (:func:`impep.models.exploration.uncertainty_interest`, eq. 4.3) and ``gaze`` (eq. 5.5,
    :func:`impep.models.hierarchy.gaze_log_posterior` with three saliency maps).

    Returns
    -------
    dict
        ``rows``: a DataFrame with columns ``n_distance``, ``d_phi_deg``, ``cells``,
        ``activity``, ``median_ms``, ``iqr_ms``; ``backend`` (JAX platform) and ``repeats``.
    """
    import jax

    from impep.models.bvm import init_state, step
    from impep.models.camera import StereoCameraModel
    from impep.models.exploration import uncertainty_interest
    from impep.models.hierarchy import HierarchyParams, gaze_log_posterior
    from impep.models.sensors.audition import (
        binaural_loglik,
        spherical_head_calibration,
        spherical_head_cues,
    )
    from impep.models.sensors.vision import make_depth_to_loglik

    check = int(repeats)
    if check < 1:
        raise ConfigError(f"repeats must be >= 1, got {repeats}")
    rng = np.random.default_rng(seed)
    camera = StereoCameraModel(width=320, height=240, focal_px=300.0)
    depth = np.full((camera.height, camera.width), 1.6, np.float32)
    depth[:, : camera.width // 3] = 2.2
    confidence = rng.uniform(0.5, 1.0, depth.shape).astype(np.float32)
    grid = BVMConfig(n_distance=1, rho_min=0.5, rho_max=3.0, d_theta_deg=10.0,
                     d_phi_deg=10.0, phi_range_deg=(-40.0, 40.0), log_unit=0.01)
    calibration = spherical_head_calibration(grid, rng=seed)
    tau, ild = spherical_head_cues(1.3, math.radians(30), 0.0, calibration.frequencies_hz)
    z = np.concatenate([[float(tau)], ild])
    params = HierarchyParams()
    rows = []
    for d_phi in d_phi_values:
        for n in n_values:
            cfg = BVMConfig(n_distance=int(n), rho_min=1.0, rho_max=2.5,
                            d_theta_deg=float(d_theta_deg), d_phi_deg=float(d_phi))
            if progress is not None:
                progress(f"N = {n}, dphi = {d_phi:g} deg ({cfg.n_cells} cells)")
            state = init_state(cfg)
            loglik = (jax.numpy.asarray(rng.normal(0, 0.1, cfg.shape), jax.numpy.float32),
                      jax.numpy.zeros(cfg.shape, jax.numpy.float32))
            kernel = make_depth_to_loglik(cfg, camera, sigma_min=0.02, p_empty=0.9)
            maps = {name: jax.numpy.asarray(rng.uniform(0, 1, cfg.shape), jax.numpy.float32)
                    for name in params.saliency}
            r_map = jax.numpy.asarray(rng.uniform(0, 1, cfg.shape), jax.numpy.float32)
            u_map = uncertainty_interest(cfg, state)
            activities = {
                "bvm": lambda cfg=cfg, state=state, loglik=loglik: step(
                    cfg, state, *loglik, shift=(1, 0)),
                "vision": lambda kernel=kernel: kernel(depth, confidence),
                "audition": lambda cfg=cfg: binaural_loglik(cfg, calibration, z),
                "exploration": lambda cfg=cfg, state=state: uncertainty_interest(cfg, state),
                "gaze": lambda maps=maps, u=u_map, r=r_map: gaze_log_posterior(params, u,
                                                                             maps, r),
            }
            for name, call in activities.items():
                jax.block_until_ready(call())
                times = []
                for _ in range(check):
                    start = time.perf_counter()
                    jax.block_until_ready(call())
                    times.append((time.perf_counter() - start) * 1e3)
                q1, median, q3 = np.percentile(times, [25, 50, 75])
                rows.append({"n_distance": int(n), "d_phi_deg": float(d_phi),
                             "cells": cfg.n_cells, "activity": name,
                             "median_ms": float(median), "iqr_ms": float(q3 - q1)})
            del state, loglik, maps, r_map, u_map
    return {"rows": pd.DataFrame(rows), "backend": jax.default_backend(), "repeats": check,
            "d_theta_deg": float(d_theta_deg), "seed": seed}


def fig_processing_times(data: Mapping[str, Any], path=None) -> Figure:
    """Fig. 4.12: time per activity against N, one panel per elevation resolution."""
    rows = data["rows"]
    d_phis = sorted(rows["d_phi_deg"].unique(), reverse=True)
    fig = _figure(5.2 * len(d_phis), 4.2)
    axes = np.atleast_1d(fig.subplots(1, len(d_phis), sharey=True))
    colours = {"bvm": "#c0392b", "vision": "#2e86c1", "audition": "#27ae60",
               "exploration": "#8e44ad", "gaze": "#f39c12"}
    for ax, d_phi in zip(axes, d_phis, strict=True):
        part = rows[rows["d_phi_deg"] == d_phi]
        for name, group in part.groupby("activity", sort=False):
            group = group.sort_values("n_distance")
            ax.errorbar(group["n_distance"], group["median_ms"], yerr=group["iqr_ms"] / 2,
                        marker="o", ms=4, capsize=2, color=colours.get(name), label=name)
        total = part.groupby("n_distance")["median_ms"].sum()
        ax.plot(total.index, total.values, "k--", lw=1, label="sum (one loop step)")
        ax.set_yscale("log")
        ax.set_xlabel("N (distance partitions)")
        ax.set_title(f"dtheta = {data.get('d_theta_deg', 1.0):g} deg, dphi = {d_phi:g} deg",
                     fontsize=10)
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("median time per call (ms)")
    axes[-1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.suptitle(f"BVM activity processing times (Fig. 4.12), measured here on JAX "
                 f"{data['backend']}, median of {data['repeats']} calls", fontsize=11)
    return save(fig, path)


# ======================================================================= sessions
def fig_response_timelines(intervals: pd.DataFrame, trials: pd.DataFrame, *, title: str,
                           labels: Mapping[str, str] | None = None,
                           duration_s: float | None = None, path=None) -> Figure:
    """Response time lines of one participant's trials: one row per trial, coloured by state.

    Parameters
    ----------
    intervals : DataFrame
        ``impep.analysis.load.Dataset.intervals`` rows of one participant and task (``run``,
        ``trial``, ``start_s``, ``end_s``, ``state``).
    trials : DataFrame
        The same trials (``run``, ``trial``, ``condition``, ``stimulus_duration``).
    title : str
        Figure title.
    labels : mapping or None
        Legend text of the states (e.g. ``{"A": "coherent", "B": "incoherent"}``).
    duration_s : float or None
        Length of the time axis (the longest stimulus when None).
    """
    if trials.empty:
        raise DataError("no trials to draw")
    trials = trials.sort_values(["run", "trial"]).reset_index(drop=True)
    labels = {**{s: s for s in STATE_COLOURS}, **(labels or {})}
    fig = _figure(10, 1.2 + 0.18 * len(trials))
    ax = fig.subplots()
    by_trial = {key: group for key, group in intervals.groupby(["run", "trial"])}
    for row_index, trial in trials.iterrows():
        group = by_trial.get((trial["run"], trial["trial"]))
        if group is None:
            continue
        for state, colour in STATE_COLOURS.items():
            part = group[group["state"] == state]
            if len(part):
                ax.broken_barh(list(zip(part["start_s"], part["end_s"] - part["start_s"],
                                        strict=True)),
                               (row_index - 0.4, 0.8), facecolors=colour)
    ax.set_yticks(range(len(trials)),
                  [f"r{r} t{t}: {c}" for r, t, c in zip(trials["run"], trials["trial"],
                                                         trials["condition"], strict=True)],
                  fontsize=6)
    ax.invert_yaxis()
    end = duration_s or float(pd.to_numeric(trials["stimulus_duration"]).max())
    ax.set_xlim(0, end)
    ax.set_xlabel("time from stimulus onset (s)")
    from matplotlib.patches import Patch

    ax.legend(handles=[Patch(color=c, label=labels[s]) for s, c in STATE_COLOURS.items()],
              fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.set_title(title, fontsize=10)
    return save(fig, path)


def fig_percent_by_condition(trials: pd.DataFrame, *, title: str,
                             labels: Mapping[str, str] | None = None, path=None) -> Figure:
    """Mean percent of the trial in each response state per condition (stacked bars)."""
    if trials.empty:
        raise DataError("no trials to draw")
    labels = {"A": "A", "B": "B", "both": "both", "none": "no answer", **(labels or {})}
    columns = {"A": "percent_a", "B": "percent_b", "both": "percent_both",
               "none": "percent_none"}
    table = trials.groupby("condition", sort=True)[list(columns.values())].agg(
        lambda s: pd.to_numeric(s, errors="coerce").mean())
    counts = trials.groupby("condition", sort=True).size()
    fig = _figure(9, 1.2 + 0.38 * len(table))
    ax = fig.subplots()
    left = np.zeros(len(table))
    y = np.arange(len(table))
    for state, column in columns.items():
        values = table[column].to_numpy(dtype=float)
        ax.barh(y, values, left=left, color=STATE_COLOURS[state], label=labels[state])
        for yy, x0, v in zip(y, left, values, strict=True):
            if v >= 8:
                ax.text(x0 + v / 2, yy, f"{v:.0f}", ha="center", va="center", fontsize=7)
        left += values
    ax.set_yticks(y, [f"{c} (n={counts[c]})" for c in table.index], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, 100)
    ax.set_xlabel("percent of the trial (mean over trials)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.set_title(title, fontsize=10)
    return save(fig, path)


def fig_frame_timing(trials: pd.DataFrame, *, title: str, path=None) -> Figure:
    """Dropped frames and the longest frame interval of every trial (presentation backends)."""
    data = trials.sort_values(["run", "trial"]).reset_index(drop=True)
    dropped = pd.to_numeric(data["dropped_frames"], errors="coerce")
    if dropped.notna().sum() == 0:
        raise DataError("no trial has frame-timing data")
    fig = _figure(9, 3.6)
    ax = fig.subplots()
    x = np.arange(len(data))
    ax.bar(x, dropped.fillna(0), color="#c0392b", label="dropped frames")
    ax.set_xlabel("trial (session order)")
    ax.set_ylabel("dropped frames")
    longest = pd.to_numeric(data.get("frame_interval_max"), errors="coerce") * 1e3
    if longest.notna().any():
        twin = ax.twinx()
        twin.plot(x, longest, color="#2e86c1", marker=".", lw=0.8, label="longest interval")
        twin.set_ylabel("longest frame interval (ms)", color="#2e86c1")
    ax.set_title(title, fontsize=10)
    return save(fig, path)


# ========================================================================= studies
def fig_condition_bars(per_subject: pd.DataFrame, factor: str, dv: str, *, order=None,
                       group: str | None = None, title: str, ylabel: str,
                       ylim: tuple[float, float] | None = None, path=None) -> Figure:
    """Thesis-style bars: mean of subject means per level, SEM error bars, subjects as dots.

    Parameters
    ----------
    per_subject : DataFrame
        One row per subject and cell (:func:`impep.analysis.metrics.subject_means`), with columns
        ``participant_id``, ``factor``, optionally ``group`` and ``dv``.
    factor : str
        The abscissa (e.g. ``visual_direction``).
    dv : str
        The measure.
    order : sequence or None
        Levels of ``factor`` in drawing order (sorted when None; unknown levels dropped).
    group : str or None
        A second factor drawn as side-by-side bars.
    """
    if per_subject.empty:
        raise DataError(f"no data for the {dv} by {factor} bars")
    levels = [lv for lv in (order or sorted(per_subject[factor].astype(str).unique()))
              if lv in set(per_subject[factor].astype(str))]
    groups = [None] if group is None else sorted(per_subject[group].astype(str).unique())
    fig = _figure(max(6.5, 1.1 * len(levels) * max(1, len(groups)) + 2), 4.2)
    ax = fig.subplots()
    width = 0.8 / len(groups)
    palette = ["#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3"]
    rng = np.random.default_rng(0)  # jitter of the subject dots only
    for g_index, g in enumerate(groups):
        part = per_subject if g is None else per_subject[per_subject[group].astype(str) == g]
        means, sems = [], []
        for level in levels:
            values = pd.to_numeric(part.loc[part[factor].astype(str) == level, dv],
                                   errors="coerce").dropna()
            means.append(values.mean() if len(values) else np.nan)
            sems.append(values.sem() if len(values) > 1 else np.nan)
            x = levels.index(level) + (g_index - (len(groups) - 1) / 2) * width
            ax.scatter(x + rng.uniform(-width / 5, width / 5, len(values)), values, s=9,
                       color="k", alpha=0.45, zorder=3)
        x = np.arange(len(levels)) + (g_index - (len(groups) - 1) / 2) * width
        ax.bar(x, means, width=width * 0.95, yerr=sems, capsize=3,
               color=palette[g_index % len(palette)], alpha=0.85,
               label=None if g is None else f"{group} = {g}")
    ax.set_xticks(range(len(levels)), levels)
    ax.set_xlabel(factor.replace("_", " "))
    ax.set_ylabel(ylabel)
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.axhline(0, color="k", lw=0.6)
    if group is not None:
        ax.legend(fontsize=8)
    n = per_subject["participant_id"].nunique()
    ax.set_title(f"{title}\n(n = {n}; mean of subject means +- SEM)", fontsize=10)
    return save(fig, path)


def fig_observer_posteriors(subjects: pd.DataFrame, *, title: str, path=None) -> Figure:
    """Posterior means and 90 % intervals of every observer parameter per subject (forest).

    ``subjects`` is the ``subjects.csv`` of ``impep fit observer`` (columns ``subject``,
    ``parameter``, ``mean``, ``lower``, ``upper`` and, for simulated participants, ``true``).
    """
    if subjects.empty:
        raise DataError("no fitted subjects")
    names = list(dict.fromkeys(subjects["parameter"]))
    columns = min(3, len(names))
    rows = -(-len(names) // columns)
    order = sorted(subjects["subject"].astype(str).unique())
    fig = _figure(3.6 * columns, (1.3 + 0.32 * len(order)) * rows)
    grid = np.atleast_1d(fig.subplots(rows, columns, squeeze=False))
    for ax in grid.ravel()[len(names):]:
        ax.set_visible(False)
    axes = grid.ravel()[: len(names)]
    for ax, name in zip(axes, names, strict=True):
        part = subjects[subjects["parameter"] == name].copy()
        part["y"] = [order.index(str(s)) for s in part["subject"]]
        ax.hlines(part["y"], part["lower"], part["upper"], color="#2e86c1", lw=2)
        ax.plot(part["mean"], part["y"], "o", color="#2e86c1", ms=4, label="posterior mean")
        if "true" in part and pd.to_numeric(part["true"], errors="coerce").notna().any():
            ax.plot(pd.to_numeric(part["true"], errors="coerce"), part["y"], "x", color="k",
                    ms=6, label="true (simulated)")
        ax.set_title(name, fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes:
        ax.set_yticks(range(len(order)), [f"sub-{s}" for s in order], fontsize=7)
        ax.set_ylim(len(order) - 0.5, -0.5)
    axes[-1].legend(fontsize=7, loc="best")
    fig.suptitle(f"{title}: posterior means and 90 % intervals", fontsize=10)
    return save(fig, path)


def fig_posterior_predictive(predictive: pd.DataFrame, *, title: str, path=None) -> Figure:
    """Observed percent time against the posterior predictive mean and 90 % interval.

    ``predictive`` is the ``posterior_predictive.csv`` of ``impep fit observer``: one row per
    subject and trial with observed and predicted columns (``observed_<m>``,
    ``predicted_<m>``, ``predicted_<m>_lower``, ``predicted_<m>_upper`` for each measure
    ``m``), as written by :class:`impep.analysis.fit.ObserverFit`.
    """
    measures = [c[len("observed_"):] for c in predictive.columns if c.startswith("observed_")]
    measures = [m for m in measures if f"predicted_{m}" in predictive.columns]
    if not measures:
        raise DataError("the posterior predictive table has no observed_/predicted_ pairs; "
                        f"columns: {list(predictive.columns)}")
    fig = _figure(4.2 * len(measures), 4.2)
    axes = np.atleast_1d(fig.subplots(1, len(measures)))
    for ax, m in zip(axes, measures, strict=True):
        obs = pd.to_numeric(predictive[f"observed_{m}"], errors="coerce")
        pred = pd.to_numeric(predictive[f"predicted_{m}"], errors="coerce")
        lo_col, hi_col = f"predicted_{m}_lower", f"predicted_{m}_upper"
        if lo_col in predictive and hi_col in predictive:
            ax.vlines(obs, predictive[lo_col], predictive[hi_col], color="#2e86c1", alpha=0.25,
                      lw=1)
            inside = (predictive[lo_col] <= obs) & (obs <= predictive[hi_col])
            coverage = f", {100 * inside.mean():.0f} % inside the 90 % interval"
        else:
            coverage = ""
        ax.plot(obs, pred, "o", ms=3, color="#2e86c1", alpha=0.7)
        low = float(np.nanmin([obs.min(), pred.min()]))
        high = float(np.nanmax([obs.max(), pred.max()]))
        ax.plot([low, high], [low, high], "k--", lw=0.8)
        r = np.corrcoef(obs[obs.notna() & pred.notna()], pred[obs.notna() & pred.notna()])[0, 1]
        ax.set_xlabel(f"observed {m}")
        ax.set_ylabel(f"predicted {m}")
        ax.set_title(f"{m}: r = {r:.2f}{coverage}", fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
    fig.suptitle(f"{title}: posterior predictive vs data (one point per trial)", fontsize=10)
    return save(fig, path)


# ===================================================================== simulations
def fig_map_snapshots(snapshots: Sequence[Mapping[str, Any]], cfg: BVMConfig, *,
                      threshold: float = 0.7, max_panels: int = 8,
                      title: str = "BVM at each gaze shift", path=None) -> Figure:
    """Projections of the log-spherical map at gaze shifts (like Figs 4.13-4.16).

    Each snapshot (``t``, ``occupancy`` in the map frame, ``map_offset`` and optionally
    ``gaze`` = (theta, phi) neck-frame radians and ``label``) becomes two panels: a frontal
    view (Z pointing out of the page, X to the left shown on the left) of the cells in front of
    the neck with ``P(O) > threshold``, coloured by distance, and a top view. Cells are placed
    in the neck frame (:func:`impep.reports.rerun_log.cell_geometry`). At most ``max_panels``
    snapshots are drawn, evenly spread over the run.
    """
    from impep.reports.rerun_log import cell_geometry

    if not snapshots:
        raise DataError("no map snapshots to draw")
    if len(snapshots) > max_panels:
        pick = np.unique(np.linspace(0, len(snapshots) - 1, max_panels).round().astype(int))
        snapshots = [snapshots[i] for i in pick]
    columns = min(4, len(snapshots))
    blocks = -(-len(snapshots) // columns)
    fig = _figure(2.9 * columns + 1.0, 5.4 * blocks)
    axes = fig.subplots(2 * blocks, columns, squeeze=False)
    limit = cfg.rho_max
    scatter = None
    for n in range(len(snapshots), blocks * columns):
        axes[2 * (n // columns), n % columns].set_visible(False)
        axes[2 * (n // columns) + 1, n % columns].set_visible(False)
    for index, snap in enumerate(snapshots):
        p = np.asarray(snap["occupancy"], dtype=np.float64)
        k, i, j = np.nonzero(p > threshold)
        g = cell_geometry(cfg, k, i, j, tuple(snap.get("map_offset", (0, 0))))
        xyz = g["centres"]
        block, col = divmod(index, columns)
        front, top = axes[2 * block, col], axes[2 * block + 1, col]
        ahead = xyz[:, 2] > 0
        order = np.argsort(-g["rho"][ahead])  # far first, near drawn on top
        if ahead.any():
            scatter = front.scatter(xyz[ahead, 0][order], xyz[ahead, 1][order], s=2,
                                    c=g["rho"][ahead][order], cmap="viridis_r",
                                    vmin=cfg.rho_min, vmax=cfg.rho_max, alpha=0.8, lw=0)
        top.scatter(xyz[:, 0], xyz[:, 2], s=2, c=g["rho"], cmap="viridis_r",
                    vmin=cfg.rho_min, vmax=cfg.rho_max, alpha=0.8, lw=0)
        gaze = snap.get("gaze")
        if gaze is not None:
            theta, phi = gaze
            length = 0.5 * (cfg.rho_min + cfg.rho_max)
            gx = length * math.cos(phi) * math.sin(theta)
            gy = length * math.sin(phi)
            gz = length * math.cos(phi) * math.cos(theta)
            front.annotate("", (gx, gy), (0, 0), arrowprops=dict(arrowstyle="->", color="b"))
            top.annotate("", (gx, gz), (0, 0), arrowprops=dict(arrowstyle="->", color="b"))
        circle = np.linspace(0, 2 * np.pi, 200)
        for r in (cfg.rho_min, cfg.rho_max):
            top.plot(r * np.sin(circle), r * np.cos(circle), color="0.8", lw=0.5)
        for ax in (front, top):
            ax.set_aspect("equal")
            ax.set_xlim(limit, -limit)
            ax.tick_params(labelsize=7)
        front.set_ylim(-limit, limit)
        top.set_ylim(-limit, limit)
        label = snap.get("label")
        front.set_title(f"t = {float(snap['t']):.2f} s" + (f"\n{label}" if label else "")
                        + f"\n{len(k)} cells", fontsize=8)
    for block in range(blocks):
        axes[2 * block, 0].set_ylabel("front view: Y up (m)", fontsize=8)
        axes[2 * block + 1, 0].set_ylabel("top view: Z forward (m)", fontsize=8)
        for ax in axes[2 * block + 1]:
            ax.set_xlabel("X left (m)", fontsize=8)
    if scatter is not None:
        fig.colorbar(scatter, ax=axes, label="distance (m)", shrink=0.6)
    fig.suptitle(f"{title}: cells with P(O) > {threshold:g}; N = {cfg.n_distance}, "
                 f"{cfg.rho_min:g}-{cfg.rho_max:g} m", fontsize=10)
    return save(fig, path)


def fig_gaze_timeline(gaze: pd.DataFrame, fixations: pd.DataFrame, *, title: str,
                      people: Mapping[str, Sequence[tuple[float, float]]] | None = None,
                      path=None) -> Figure:
    """The gaze time line with the dominating behaviour of each fixation (like Fig. 5.10).

    Parameters
    ----------
    gaze : DataFrame
        The run's gaze table (``onset``, ``head_theta_deg``, ``theta_deg``, ``command``).
    fixations : DataFrame
        The fixation list (``onset``, ``duration``, ``theta_deg``, ``dominant``, ``target``).
    people : mapping or None
        Optional azimuth tracks of the scene's people, name -> [(t, azimuth_deg), ...].
    """
    if gaze.empty:
        raise DataError("the gaze table is empty")
    fig = _figure(11, 5.0)
    lanes, ax = fig.subplots(2, 1, sharex=True, height_ratios=[1, 3])
    t = pd.to_numeric(gaze["onset"])
    ax.plot(t, pd.to_numeric(gaze["head_theta_deg"]), color="k", lw=1.4,
            label="head azimuth (neck frame)")
    ax.plot(t, pd.to_numeric(gaze["theta_deg"]), color="0.6", lw=0.6, ls=":",
            label="argmax of eq. 5.5 at each step")
    commands = gaze[gaze["command"].astype(str).isin(("1", "True", "true"))]
    ax.plot(pd.to_numeric(commands["onset"]), pd.to_numeric(commands["theta_deg"]), "v",
            color="#c0392b", ms=5, label="gaze-shift command")
    for name, track in (people or {}).items():
        track = np.asarray(track, dtype=float)
        if len(track):
            ax.plot(track[:, 0], track[:, 1], lw=4, alpha=0.25, label=f"{name} (truth)")
    seen = set()
    for _, row in fixations.iterrows():
        level = str(row.get("dominant"))
        start, length = float(row["onset"]), float(row["duration"])
        colour = _LEVEL_COLOURS.get(level, "0.7")
        lanes.broken_barh([(start, length)], (0.55, 0.4), facecolors=colour,
                          edgecolors="white", lw=0.5,
                          label=None if level in seen else LEVEL_LABELS.get(level, level))
        seen.add(level)
        target = row.get("target")
        if isinstance(target, str) and target not in ("", "n/a", "nan"):
            lanes.broken_barh([(start, length)], (0.05, 0.4), facecolors="#34495e",
                              edgecolors="white", lw=0.5)
            lanes.text(start + length / 2, 0.25, target.replace("speaker-", ""),
                       ha="center", va="center", fontsize=6, color="white", clip_on=True)
    lanes.set_yticks([0.25, 0.75], ["fixated person", "dominant behaviour"], fontsize=8)
    lanes.set_ylim(0, 1)
    lanes.legend(fontsize=7, ncol=5, loc="lower left", bbox_to_anchor=(0, 1.0))
    ax.set_ylabel("azimuth (deg, positive left)")
    ax.set_xlabel("time (s)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.grid(alpha=0.3)
    lanes.set_title(title, fontsize=10, pad=24)
    return save(fig, path)


def fig_stage_timings(timings: pd.DataFrame, *, title: str, skip_first: int = 1,
                      path=None) -> Figure:
    """Wall-clock time per stage of every loop step (box plots), first steps left out.

    ``timings`` has ``onset`` and one ``<stage>_ms`` column per stage (the run's timing table);
    the first ``skip_first`` steps include JIT compilation and are not drawn.
    """
    columns = [c for c in timings.columns if c.endswith("_ms") and c != "total_ms"]
    if not columns or len(timings) <= skip_first:
        raise DataError("no per-stage timings to draw")
    data = timings.iloc[skip_first:]
    values = [pd.to_numeric(data[c], errors="coerce").dropna().to_numpy() for c in columns]
    fig = _figure(9, 4.0)
    ax = fig.subplots()
    ax.boxplot(values, tick_labels=[c[:-3] for c in columns], showfliers=False)
    for x, v in enumerate(values, start=1):
        if len(v):
            ax.plot(x, v.mean(), "D", color="#c0392b", ms=4)
    ax.set_ylabel("ms per step")
    if "total_ms" in data:
        total = pd.to_numeric(data["total_ms"], errors="coerce").dropna()
        rate = 1e3 / total.mean() if len(total) and total.mean() > 0 else math.nan
        title = f"{title}: mean total {total.mean():.1f} ms per step ({rate:.1f} Hz)"
    ax.set_title(title + f" (first {skip_first} step(s) left out: compilation; red: mean)",
                 fontsize=9)
    ax.grid(alpha=0.3, axis="y")
    return save(fig, path)
