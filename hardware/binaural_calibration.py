"""Binaural system calibration (thesis sec. 4.2.3, eqs 4.9a-d, Fig. 4.11).

Calibration presents a broadband stimulus from the centre of every cell of the auditory sensor
space, runs the binaural processor (:mod:`impep.models.frontends.binaural`) on what the ears
receive,
collects the measurement vectors ``Z = [tau, dL(f_1) .. dL(f_m)]`` (eq. 2.6) per cell (the sets
``M_c``) and learns the per-cell normal distributions of eqs 4.9a-d with
:meth:`impep.models.sensors.audition.BinauralCalibration.fit`.

The procedure is split so that each step can be reused by any way of producing the ear
signals:

1. :func:`calibration_cells` -- the cells to measure (all, or the front-left quadrant when the
   symmetry reduction of sec. 4.2.3 is used) and their centres; :func:`cell_positions` --
   stimulus positions spread uniformly inside them;
2. :func:`measurement_vectors` -- the ``Z`` vectors of one recording (one per processor buffer
   once the multiple-looks buffer has settled);
3. :func:`collect_measurements` -- steps 1-2 over every cell, given a function that returns
   the ear signals for a cell centre (a loudspeaker and a head, or a virtual rendering);
4. :func:`fit_calibration` -- eqs 4.9a-d, with the processor's parameters stored in the file so
   that :func:`processor_config` rebuilds the same processor for any recording's rate.

:func:`virtual_calibration` is steps 1-4 with an HRIR set standing in for the loudspeaker of
Fig. 4.11: broadband Gaussian noise convolved with the set's impulse responses at each cell
(:func:`impep.stimuli.spatial.render_binaural`). Choice: the noise is placed at three uniform
positions inside each cell by default rather than at its centre only (see
:func:`cell_positions`), so the learned spreads describe a source anywhere in the cell.
Everything is in physical units (``tau`` in seconds, ILD in dB), so a calibration made at the
HRIR set's rate serves recordings at another rate. An HRIR set measured at one distance gives
the same cues for every distance cell, so such a calibration assigns its measurements to all
distance cells alike: the near-field ILD
cues that carry distance information within 1-2 m (sec. 2.2.2) are absent, and the distance of
a localised source is not informative (recorded as ``meta["distance_informative"] = False``).

Examples
--------
>>> import numpy as np
>>> from impep.models.bvm import BVMConfig
>>> from impep.stimuli.spatial import HRIRSet
>>> grid = BVMConfig(n_distance=1, rho_min=0.5, rho_max=2.0, d_theta_deg=30, d_phi_deg=30,
...                  phi_range_deg=(-15, 15), log_unit=0.1)
>>> hrirs = HRIRSet.spherical_head(16000, np.radians([[t, 0.0] for t in range(-180, 180, 15)]))
>>> calibration = virtual_calibration(hrirs, grid, duration_s=0.3, per_cell=1, rng=0,
...                                   n_channels=8)
>>> int(calibration.calibrated.sum()), calibration.meta["distance_informative"]
(12, False)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError, DataError, check_range
from impep.models.frontends.binaural import BinauralConfig, analyse
from impep.models.sensors.audition import BinauralCalibration

__all__ = [
    "CalibrationMeasurements",
    "calibration_cells",
    "cell_positions",
    "measurement_vectors",
    "collect_measurements",
    "fit_calibration",
    "virtual_calibration",
    "processor_config",
]

#: The processor fields saved with a calibration (everything but the sampling rate).
_PROCESSOR_FIELDS = tuple(f.name for f in dataclasses.fields(BinauralConfig) if f.name != "fs")

RenderCell = Callable[[float, float, float], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class CalibrationMeasurements:
    """The measurement vectors of a calibration run, cell by cell (the sets ``M_c``).

    Attributes
    ----------
    z : ndarray (M, 1 + m)
        Measurement vectors ``[tau_s, ild_db(f_1), ..., ild_db(f_m)]`` (NaN: no cue in that
        channel).
    cells : ndarray of int (M, 3)
        Auditory cell ``(k, i, j)`` of each vector.
    processor : BinauralConfig
        The processor that produced them (its rate is the recordings').
    """

    z: np.ndarray
    cells: np.ndarray
    processor: BinauralConfig

    def __len__(self) -> int:
        return int(self.z.shape[0])


def calibration_cells(grid: BVMConfig, *, symmetric: bool = False,
                      distance_informative: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The cells to measure and the centres where the stimulus is placed (sec. 4.2.3).

    Parameters
    ----------
    grid : BVMConfig
        The auditory sensor space.
    symmetric : bool
        Only the front-left quadrant (cell centres with ``0 <= theta <= pi / 2``), the thesis's
        factor-4 reduction (:meth:`BinauralCalibration.fit` mirrors the measurements).
    distance_informative : bool
        False measures one distance per direction (the first distance cell); the caller then
        assigns its vectors to every distance cell (an HRIR set at one distance).

    Returns
    -------
    cells : ndarray of int (n, 3)
        ``(k, i, j)`` of every cell to measure.
    centres : ndarray (n, 3)
        ``(rho_m, theta_rad, phi_rad)`` of their centres.
    """
    k, i, j = np.meshgrid(np.arange(grid.n_distance if distance_informative else 1),
                          np.arange(grid.shape[1]), np.arange(grid.shape[2]), indexing="ij")
    cells = np.stack([k.ravel(), i.ravel(), j.ravel()], axis=1)
    rho, theta, phi = (np.asarray(c, dtype=float) for c in grid.cell_center(*cells.T))
    if symmetric:
        keep = (theta >= -1e-9) & (theta <= np.pi / 2 + 1e-9)
        cells, rho, theta, phi = cells[keep], rho[keep], theta[keep], phi[keep]
    if len(cells) == 0:
        raise ConfigError("the auditory grid has no cell to calibrate (with symmetric=True it "
                          "needs cells with 0 <= theta <= 90 deg)")
    return cells.astype(np.int64), np.stack([rho, theta, phi], axis=1)


def cell_positions(grid: BVMConfig, cells, per_cell: int,
                   rng: int | np.random.Generator = 0) -> np.ndarray:
    """``per_cell`` stimulus positions drawn uniformly inside each cell (direction and distance).

    Azimuth and elevation are uniform between the cell's angular limits, the distance uniform
    between its two limiting distances. Placing the stimulus anywhere in the cell rather than
    at its centre lets the per-cell normal laws of eqs 4.9a-d describe a source anywhere in
    the cell (their spread then includes the within-cell change of the cues); with one
    position per cell at the centre the learned spread is only the measurement noise, and a
    source between two centres fits neither.

    Returns
    -------
    ndarray (len(cells) * per_cell, 3)
        ``(rho_m, theta_rad, phi_rad)``, cell by cell.
    """
    check_range("per_cell", per_cell, low=1)
    generator = np.random.default_rng(rng)
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 3)
    rho_edges, theta_edges, phi_edges = grid.distance_edges(), grid.theta_edges(), grid.phi_edges()
    k, i, j = (np.repeat(cells[:, a], per_cell) for a in range(3))
    u = generator.random((len(k), 3))
    rho = rho_edges[k] + u[:, 0] * (rho_edges[k + 1] - rho_edges[k])
    theta = theta_edges[i] + u[:, 1] * (theta_edges[i + 1] - theta_edges[i])
    phi = phi_edges[j] + u[:, 2] * (phi_edges[j + 1] - phi_edges[j])
    return np.stack([rho, theta, phi], axis=1)


def measurement_vectors(config: BinauralConfig, left, right, *, settle_s: float = 0.15,
                        buffer_s: float = 0.05) -> np.ndarray:
    """The ``Z`` vectors of one calibration recording: the most salient source of each buffer.

    Buffers that end before ``settle_s`` (while the filters and the multiple-looks buffer fill)
    or in which no source is detected give none.

    Returns
    -------
    ndarray (n, 1 + m)
    """
    check_range("settle_s", settle_s, low=0.0)
    frames = analyse(left, right, config.fs, buffer_s=buffer_s, config=config)
    rows = [f.cues[0].z for f in frames if f.t >= settle_s and f.cues]
    return np.array(rows).reshape(len(rows), 1 + config.n_channels)


def collect_measurements(
    config: BinauralConfig,
    grid: BVMConfig,
    render: RenderCell,
    *,
    symmetric: bool = False,
    distance_informative: bool = True,
    positions: str = "centre",
    per_cell: int = 1,
    rng: int | np.random.Generator = 0,
    settle_s: float = 0.15,
    progress: Callable[[int, int], None] | None = None,
) -> CalibrationMeasurements:
    """Measure every calibration cell: render the stimulus in it, process, keep its ``Z``.

    Parameters
    ----------
    config : BinauralConfig
        The processor (its ``fs`` is the rate of the rendered signals).
    grid : BVMConfig
        The auditory sensor space.
    render : callable ``(rho_m, theta_rad, phi_rad) -> (left, right)``
        The ear signals with the stimulus at a position.
    symmetric, distance_informative
        See :func:`calibration_cells`; with ``distance_informative=False`` every direction's
        vectors are assigned to all its distance cells.
    positions : {"centre", "uniform"}
        The stimulus at each cell's centre (the thesis's loudspeaker placement) or at
        ``per_cell`` uniform positions inside it (:func:`cell_positions`).
    per_cell : int
        Recordings per cell (at the centre they repeat the same position).
    rng : int or numpy.random.Generator
        Seed of the uniform positions.
    settle_s : float
        See :func:`measurement_vectors`.
    progress : callable ``(done, total)`` or None
        Called after each cell.

    Returns
    -------
    CalibrationMeasurements
    """
    cells, centres = calibration_cells(grid, symmetric=symmetric,
                                       distance_informative=distance_informative)
    check_range("per_cell", per_cell, low=1)
    if positions == "centre":
        places = np.repeat(centres, per_cell, axis=0)
    elif positions == "uniform":
        places = cell_positions(grid, cells, per_cell, rng)
    else:
        raise ConfigError(f"positions must be 'centre' or 'uniform', got {positions!r}")
    places = places.reshape(len(cells), per_cell, 3)
    z_rows: list[np.ndarray] = []
    cell_rows: list[np.ndarray] = []
    for n, (cell, where) in enumerate(zip(cells, places, strict=True)):
        z = np.concatenate([
            measurement_vectors(config, *render(float(rho), float(theta), float(phi)),
                                settle_s=settle_s) for rho, theta, phi in where])
        targets = [cell] if distance_informative else [
            np.array([k, cell[1], cell[2]]) for k in range(grid.n_distance)]
        for target in targets:
            z_rows.append(z)
            cell_rows.append(np.repeat(target[None, :], len(z), axis=0))
        if progress is not None:
            progress(n + 1, len(cells))
    z_all = np.concatenate(z_rows) if z_rows else np.zeros((0, 1 + config.n_channels))
    if len(z_all) == 0:
        raise DataError("no binaural cue was detected in any calibration recording (is the "
                        "stimulus above the gate threshold e0_db?)")
    return CalibrationMeasurements(z=z_all, cells=np.concatenate(cell_rows).astype(np.int64),
                                   processor=config)


def fit_calibration(measurements: CalibrationMeasurements, grid: BVMConfig, *,
                    symmetric: bool = False, meta: dict | None = None,
                    min_sd_tau_s: float = 1e-5,
                    min_sd_ild_db: float = 0.1) -> BinauralCalibration:
    """Eqs 4.9a-d from the measurements, with the processor's parameters kept in ``meta``.

    ``meta["processor"]`` holds every :class:`BinauralConfig` field but the rate and
    ``meta["processor_fs_hz"]`` the rate of the calibration recordings; see
    :func:`processor_config`. ``min_sd_tau_s`` and ``min_sd_ild_db`` floor the learned
    standard deviations (:meth:`BinauralCalibration.fit`); they are recorded in ``meta``.
    """
    config = measurements.processor
    info = dict(meta or {})
    info["processor"] = {name: getattr(config, name) for name in _PROCESSOR_FIELDS}
    info["processor_fs_hz"] = config.fs
    info["min_sd_tau_s"] = float(min_sd_tau_s)
    info["min_sd_ild_db"] = float(min_sd_ild_db)
    return BinauralCalibration.fit(grid, measurements.z, cells=measurements.cells,
                                   frequencies_hz=tuple(float(f) for f in config.frequencies),
                                   symmetric=symmetric, meta=info, min_sd_tau_s=min_sd_tau_s,
                                   min_sd_ild_db=min_sd_ild_db)


def processor_config(calibration: BinauralCalibration, fs: float) -> BinauralConfig:
    """The calibration's binaural processor at another sampling rate ``fs``.

    The channels' centre frequencies, thresholds and time constants are those of the
    calibration; the ITD (s) and ILD (dB) it outputs are therefore comparable.

    Raises
    ------
    DataError
        If the calibration does not record its processor.
    ConfigError
        If ``fs`` cannot carry the calibration's highest channel.
    """
    fields = calibration.meta.get("processor")
    if not isinstance(fields, dict):
        raise DataError("the calibration does not record its binaural processor (make it with "
                        "`impep calibrate binaural`)")
    fields = {k: v for k, v in fields.items() if k in _PROCESSOR_FIELDS}
    f_hi = float(fields.get("f_hi", 0.0))
    if f_hi >= 0.48 * fs:
        raise ConfigError(f"a recording at {fs:g} Hz cannot carry the calibration's highest "
                          f"channel ({f_hi:g} Hz, which needs fs > {f_hi / 0.48:.0f} Hz)")
    config = BinauralConfig(fs=fs, **fields)
    if not np.allclose(config.frequencies, calibration.frequencies_hz, rtol=1e-9):
        raise DataError("the calibration's channel frequencies do not match its processor")
    return config


def virtual_calibration(
    hrirs,
    grid: BVMConfig,
    *,
    config: BinauralConfig | None = None,
    duration_s: float = 0.4,
    level_db: float = -20.0,
    rng: int | np.random.Generator = 0,
    symmetric: bool = False,
    fs: float | None = None,
    positions: str = "uniform",
    per_cell: int = 3,
    min_sd_tau_s: float = 2e-5,
    min_sd_ild_db: float = 1.0,
    progress: Callable[[int, int], None] | None = None,
    **options,
) -> BinauralCalibration:
    """A calibration from an HRIR set standing in for the loudspeaker of Fig. 4.11.

    Parameters
    ----------
    hrirs : stimuli.spatial.HRIRSet
        The head-related impulse responses (e.g. :meth:`HRIRSet.from_sofa`).
    grid : BVMConfig
        The auditory sensor space.
    config : BinauralConfig or None
        The processor; None builds one at the processing rate from ``options``.
    duration_s : float
        Length of the noise burst per position (s).
    level_db : float
        RMS level of the noise, dB re 1 (full scale).
    rng : int or numpy.random.Generator
        Seed of the noise (recorded in ``meta["seed"]`` when an int).
    symmetric : bool
        Measure the front-left quadrant only and mirror (sec. 4.2.3); for symmetric heads.
    fs : float or None
        Processing rate; None uses the set's rate, another value resamples the responses.
    positions, per_cell
        Where the noise is placed in each cell (see :func:`collect_measurements`); by default
        three uniform positions per cell, so that the learned spreads cover the cell.
    min_sd_tau_s, min_sd_ild_db : float
        Floors of the learned spreads. A virtual recording has no noise, no head movement and
        no room, so its cues repeat almost exactly; the defaults (20 us, about one sample at
        44.1 kHz, and 1 dB) stand for the variability of real recordings and for the rendering
        differences between sampling rates, so that a recording's cues are not judged
        impossible for being 0.3 dB off the calibration.
    progress : callable ``(done, total)`` or None
        Called after each cell.
    **options
        :class:`BinauralConfig` fields when ``config`` is None.

    Returns
    -------
    BinauralCalibration
        With ``meta`` recording the HRIR set, the noise, the seed, the processor and
        ``distance_informative = False``.
    """
    from impep.stimuli.spatial import HRIRSet, render_binaural

    if not isinstance(hrirs, HRIRSet):
        raise ConfigError(f"hrirs must be a stimuli.spatial.HRIRSet, got {type(hrirs)}")
    check_range("duration_s", duration_s, low=0.25, high=60.0)
    check_range("level_db", level_db, low=-120.0, high=0.0)
    if fs is not None and abs(float(fs) - hrirs.fs) > 1e-9:
        hrirs = _resampled(hrirs, float(fs))
    rate = hrirs.fs
    if config is None:
        config = BinauralConfig(fs=rate, **options)
    elif options:
        raise ConfigError(f"give either config or options, not both (got {sorted(options)})")
    elif abs(config.fs - rate) > 1e-9:
        raise ConfigError(f"config.fs ({config.fs:g} Hz) differs from the processing rate "
                          f"({rate:g} Hz)")
    seed = rng if isinstance(rng, int) else None
    generator = np.random.default_rng(rng)
    n = int(round(duration_s * rate))
    amplitude = 10.0 ** (level_db / 20.0)

    def render(rho: float, theta: float, phi: float):
        noise = generator.standard_normal(n) * amplitude
        ears = render_binaural(noise, rate, theta, phi, method=hrirs)
        return ears[:, 0], ears[:, 1]

    measurements = collect_measurements(config, grid, render, symmetric=symmetric,
                                        distance_informative=False, positions=positions,
                                        per_cell=per_cell, rng=generator, progress=progress)
    meta = {
        "source": "virtual calibration from an HRIR set (sec. 4.2.3, Fig. 4.11)",
        "stimulus": "white Gaussian noise",
        "duration_s": float(duration_s),
        "level_db": float(level_db),
        "seed": seed,
        "positions": positions,
        "per_cell": int(per_cell),
        "hrir_fs_hz": float(hrirs.fs),
        "hrir_distance_m": float(hrirs.distance_m),
        "hrir_directions": int(hrirs.n_directions),
        "distance_informative": False,
        "distance_note": (f"HRIR set measured at {hrirs.distance_m:g} m only: every distance "
                          "cell has the same cues, so distance is not informative"),
    }
    return fit_calibration(measurements, grid, symmetric=symmetric, meta=meta,
                           min_sd_tau_s=min_sd_tau_s, min_sd_ild_db=min_sd_ild_db)


def _resampled(hrirs, fs: float):
    """The set's responses resampled to ``fs`` (polyphase, rational factor)."""
    from fractions import Fraction

    import scipy.signal

    from impep.stimuli.spatial import HRIRSet

    check_range("fs", fs, low=4000.0)
    ratio = Fraction(fs / hrirs.fs).limit_denominator(1000)
    if abs(float(ratio) * hrirs.fs - fs) > 1e-6 * fs:
        raise ConfigError(f"cannot resample {hrirs.fs:g} Hz to {fs:g} Hz by a rational factor")
    up, down = ratio.numerator, ratio.denominator
    # resample_poly keeps waveform values; an impulse response keeps its gain when its samples
    # are scaled by the ratio of the rates (old / new)
    left = scipy.signal.resample_poly(hrirs.left, up, down, axis=1) * (down / up)
    right = scipy.signal.resample_poly(hrirs.right, up, down, axis=1) * (down / up)
    return HRIRSet(hrirs.directions, left, right, fs, hrirs.distance_m)

