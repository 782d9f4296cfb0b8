"""The binaural sensor model of the BVM (thesis sec. 2.3.3, Fig. 2.12; sec. 4.2.3, eqs 4.9a-d).

Variables (Fig. 2.12): the measurement ``Z = [tau, dL(f_1), ..., dL(f_m)]`` of one sound source
(eq. 2.6; ``tau`` in seconds, positive when the LEFT ear leads; ``dL`` in dB, positive when the
LEFT ear is louder), the occupancy ``O_C`` of cell ``C`` and the auxiliary ``S_C`` (a sound source
in ``C``). Decomposition:

    ``P(Z S_C O_C C) = P(C) P(O_C | C) P(S_C | O_C) P(tau | S_C O_C theta_C)
    prod_k P(dL(f_k) | S_C O_C C)``

with the table of Fig. 2.12, ``P(S_C = 1 | O_C = 0) = 0`` and ``P(S_C = 1 | O_C = 1) = 0.5``, and
normal distributions learned by calibration (eqs 4.9a-d): for ``S_C = 1`` the mean and standard
deviation of the measurements ``M_c`` taken with the source in cell ``c``, for ``S_C = 0`` those of
all other measurements ``M \\ M_c``. Two questions are answered:

* the direct model ``P(Z | O_C C) = sum_S P(S | O_C) P(Z | S C)`` -- :func:`binaural_loglik`,
  the BVM's auditory evidence (``O_C = 0``: ``P(Z | S = 0)``; ``O_C = 1``: the even mixture);
* the sound-source map ``P(S_C = 1 | Z C)`` and its maximum a posteriori cell, the auditory gaze
  direction -- :func:`sound_source_map`.

Auditory grid
-------------
A :class:`BinauralCalibration` lives on its own *auditory sensor space*, a :class:`BVMConfig`
that is usually coarser than the BVM (e.g. 10 x 10 degree cells) and may cover only part of it.
Each BVM cell takes the statistics of the auditory cell that contains the BVM cell's centre
(``grid.cell_index(*cfg.cell_centers())``, the lookup table of sec. 4.2.2); BVM cells whose centre
is outside the auditory grid, or whose auditory cell was never calibrated, get no evidence (0 in
both log-likelihoods). The ``tau`` statistics are per cell, from ``M_c`` as eqs 4.9a-b write them;
they are conditioned on the cell's azimuth in the thesis's notation, but a per-cell fit also
captures the dependence of the ITD on elevation (cones of confusion).

Symmetry reduction (sec. 4.2.3): ITDs and ILDs are front-back symmetric (``theta -> pi - theta``)
and left-right antisymmetric (``theta -> -theta`` flips the signs of ``tau`` and every ``dL``), so
a calibration may measure only the front-left quadrant (``0 <= theta <= 90`` deg) and use each
measurement for its three mirror images (``BinauralCalibration.fit(..., symmetric=True)``).

Examples
--------
>>> import numpy as np
>>> from impep.models.bvm import BVMConfig
>>> grid = BVMConfig(n_distance=4, rho_min=0.5, rho_max=3.0, d_theta_deg=15, d_phi_deg=15,
...                  phi_range_deg=(-45, 45), log_unit=0.1)
>>> calibration = spherical_head_calibration(grid, rng=0)
>>> tau, ild = spherical_head_cues(1.2, np.radians(40.0), 0.0, calibration.frequencies_hz)
>>> result = sound_source_map(grid, calibration, np.concatenate([[tau], ild]))
>>> lateral = np.degrees(np.arcsin(np.sin(result.theta) * np.cos(result.phi)))
>>> bool(abs(lateral - 40.0) < 7.5)  # the MAP cell lies on the source's cone of confusion
True
>>> front = tuple(int(c) for c in grid.cell_index(1.2, np.radians(40.0), 0.0))
>>> back = tuple(int(c) for c in grid.cell_index(1.2, np.radians(140.0), 0.0))
>>> bool(result.probability[front] == result.probability[back] > 0.99)  # Fig. 2.17
True
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError, DataError, check_range
from impep.models.files import atomic_write_bytes, check_writable

__all__ = [
    "BinauralCalibration",
    "SoundSourceMap",
    "binaural_loglik",
    "sound_source_map",
    "spherical_head_cues",
    "spherical_head_calibration",
    "P_SOURCE_GIVEN_OCCUPIED",
    "CALIBRATION_VERSION",
]

#: ``P([S_C = 1] | [O_C = 1])`` of the table of Fig. 2.12 (and ``P([S_C = 1] | [O_C = 0]) = 0``).
P_SOURCE_GIVEN_OCCUPIED = 0.5

#: Version of the calibration file format written by :meth:`BinauralCalibration.save`.
CALIBRATION_VERSION = 1

_GRID_FIELDS = ("n_distance", "rho_min", "rho_max", "d_theta_deg", "d_phi_deg",
                "theta_range_deg", "phi_range_deg", "log_unit", "epsilon")


def _grid_to_dict(grid: BVMConfig) -> dict[str, Any]:
    return {name: getattr(grid, name) for name in _GRID_FIELDS}


@dataclass(frozen=True, eq=False)
class BinauralCalibration:
    """Per-cell normal distributions of the binaural cues (eqs 4.9a-d) on an auditory grid.

    The arrays are read-only copies. Build one with :meth:`fit` (from measurement vectors per
    cell), with :func:`spherical_head_calibration` (a physical model, for tests and
    simulation) or with :meth:`load`.

    Attributes
    ----------
    grid : BVMConfig
        The auditory sensor space.
    frequencies_hz : tuple of float
        Centre frequencies ``f_1..f_m`` of the ILD channels (``m`` may be 0).
    mean_source, sd_source : ndarray, shape grid.shape + (1 + m,)
        Mean and standard deviation of ``Z`` for ``S_C = 1`` (from ``M_c``; eqs 4.9a, 4.9c),
        component 0 is ``tau`` (s), then ``dL(f_k)`` (dB). NaN where the cell (or a component)
        has no measurement.
    mean_background, sd_background : ndarray, shape grid.shape + (1 + m,)
        The same for ``S_C = 0`` (from ``M \\ M_c``; eqs 4.9b, 4.9d).
    n_measurements : ndarray of int, shape grid.shape
        Number of measurement vectors per cell (after the symmetry reduction, if used).
    symmetric : bool
        Whether the front-back / left-right symmetry reduction was applied.
    meta : dict
        Free description (source of the data, seed, noise levels), saved with the file.
    """

    grid: BVMConfig
    frequencies_hz: tuple[float, ...]
    mean_source: np.ndarray
    sd_source: np.ndarray
    mean_background: np.ndarray
    sd_background: np.ndarray
    n_measurements: np.ndarray
    symmetric: bool = False
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        shape = self.grid.shape + (1 + len(self.frequencies_hz),)
        for name in ("mean_source", "sd_source", "mean_background", "sd_background"):
            value = np.array(getattr(self, name), dtype=np.float64)  # own, read-only copy
            if value.shape != shape:
                raise ConfigError(f"{name} must have shape {shape}, got {value.shape}")
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        counts = np.array(self.n_measurements, dtype=np.int64)
        if counts.shape != self.grid.shape:
            raise ConfigError(f"n_measurements must have shape {self.grid.shape}, "
                              f"got {counts.shape}")
        counts.setflags(write=False)
        object.__setattr__(self, "n_measurements", counts)
        object.__setattr__(self, "frequencies_hz", tuple(float(f) for f in self.frequencies_hz))
        for name in ("sd_source", "sd_background"):
            sd = getattr(self, name)
            if np.any(sd[np.isfinite(sd)] <= 0):
                raise ConfigError(f"{name} must be > 0 where defined")

    @property
    def n_channels(self) -> int:
        """Number ``m`` of ILD channels."""
        return len(self.frequencies_hz)

    @property
    def calibrated(self) -> np.ndarray:
        """Boolean mask of the cells with a source distribution (``n_measurements > 0``)."""
        return self.n_measurements > 0

    # ------------------------------------------------------------------------------- fitting
    @classmethod
    def fit(
        cls,
        grid: BVMConfig,
        z,
        *,
        cells=None,
        directions=None,
        frequencies_hz=(),
        symmetric: bool = False,
        min_sd_tau_s: float = 1e-5,
        min_sd_ild_db: float = 0.1,
        meta: dict | None = None,
    ) -> BinauralCalibration:
        """Learn the distributions of eqs 4.9a-d from measurement vectors collected per cell.

        Parameters
        ----------
        grid : BVMConfig
            The auditory sensor space.
        z : array_like, shape (M, 1 + m)
            Measurement vectors ``[tau_s, ild_db(f_1), ..., ild_db(f_m)]``; NaN components
            (a channel without a cue) are left out of that component's statistics.
        cells : array_like of int, shape (M, 3), or None
            Zero-based auditory cell ``(k, i, j)`` of each measurement.
        directions : array_like, shape (M, 3), or None
            Source position ``(rho_m, theta_rad, phi_rad)`` of each measurement instead of
            ``cells`` (exactly one of the two must be given); positions outside the grid are
            dropped.
        frequencies_hz : sequence of float
            Centre frequencies of the ``m`` ILD channels.
        symmetric : bool
            Apply the symmetry reduction of sec. 4.2.3: each measurement at ``(rho, theta, phi)``
            is also used at ``(rho, pi - theta, phi)`` unchanged and at ``(rho, -theta, phi)``
            and ``(rho, theta - pi, phi)`` with every component negated. Measure the front-left
            quadrant (``0 <= theta <= pi / 2``) only.
        min_sd_tau_s, min_sd_ild_db : float
            Floors of the standard deviations (a cell with one measurement, or identical ones,
            would otherwise get a zero spread); the defaults are about half a sample at 44.1 kHz
            and a tenth of a dB.
        meta : dict or None
            Description saved with the calibration.

        Returns
        -------
        BinauralCalibration

        Raises
        ------
        ConfigError
            On shape mismatches, cell indices outside the grid, both or neither of
            ``cells``/``directions``, or no measurement inside the grid.
        """
        z = np.asarray(z, dtype=np.float64)
        m = len(tuple(frequencies_hz))
        if z.ndim != 2 or z.shape[1] != 1 + m:
            raise ConfigError(f"z must have shape (M, 1 + m) = (M, {1 + m}) for {m} ILD "
                              f"frequencies, got {z.shape}")
        if np.any(np.isinf(z)):
            raise ConfigError("z must not contain infinite values (use NaN for a missing cue)")
        check_range("min_sd_tau_s", min_sd_tau_s, low=0.0, low_inclusive=False)
        check_range("min_sd_ild_db", min_sd_ild_db, low=0.0, low_inclusive=False)
        if (cells is None) == (directions is None):
            raise ConfigError("give exactly one of cells= or directions= for the measurements")
        if cells is not None:
            index = np.asarray(cells)
            if index.shape != (len(z), 3) or not np.issubdtype(index.dtype, np.integer):
                raise ConfigError(f"cells must be integers of shape ({len(z)}, 3), "
                                  f"got {index.shape} {index.dtype}")
            for axis, (name, size) in enumerate(zip("kij", grid.shape, strict=True)):
                if np.any((index[:, axis] < 0) | (index[:, axis] >= size)):
                    raise ConfigError(f"cells[:, {axis}] ({name}) must be in [0, {size - 1}]")
            positions = np.stack(grid.cell_center(index[:, 0], index[:, 1], index[:, 2]), -1)
        else:
            positions = np.asarray(directions, dtype=np.float64)
            if positions.shape != (len(z), 3):
                raise ConfigError(f"directions must have shape ({len(z)}, 3) as "
                                  f"(rho_m, theta_rad, phi_rad), got {positions.shape}")
        if symmetric:
            rho, theta, phi = positions.T
            positions = np.concatenate([
                positions,
                np.stack([rho, np.pi - theta, phi], -1),
                np.stack([rho, -theta, phi], -1),
                np.stack([rho, theta - np.pi, phi], -1),
            ])
            z = np.concatenate([z, z, -z, -z])
        k, i, j = grid.cell_index(positions[:, 0], positions[:, 1], positions[:, 2])
        inside = k >= 0
        if not np.any(inside):
            raise ConfigError("no measurement lies inside the auditory grid")
        flat = np.ravel_multi_index((k[inside], i[inside], j[inside]), grid.shape)
        z = z[inside]
        mean_s, sd_s, mean_b, sd_b, counts = _cell_statistics(flat, z, grid.n_cells)
        floors = np.array([min_sd_tau_s] + [min_sd_ild_db] * m)
        sd_s, sd_b = _floor_sd(sd_s, floors), _floor_sd(sd_b, floors)
        shape = grid.shape + (1 + m,)
        return cls(
            grid=grid,
            frequencies_hz=tuple(frequencies_hz),
            mean_source=mean_s.reshape(shape),
            sd_source=sd_s.reshape(shape),
            mean_background=mean_b.reshape(shape),
            sd_background=sd_b.reshape(shape),
            n_measurements=counts.reshape(grid.shape),
            symmetric=bool(symmetric),
            meta=dict(meta or {}),
        )

    # ---------------------------------------------------------------------------- file I/O
    def save(self, path, *, overwrite: bool = False) -> Path:
        """Write the calibration to an ``.npz`` file (with a format version) and return its path.

        The file is written whole to a temporary file and renamed over ``path``
        (:func:`impep.models.files.atomic_write_bytes`), so an interrupted save leaves the previous
        file intact; an existing file is replaced only with ``overwrite=True``.

        Raises
        ------
        DataError
            If ``path`` exists (and ``overwrite`` is False), is a folder, or cannot be written.
        """
        header = {
            "format": "impep.binaural_calibration",
            "version": CALIBRATION_VERSION,
            "grid": _grid_to_dict(self.grid),
            "frequencies_hz": list(self.frequencies_hz),
            "symmetric": self.symmetric,
            "meta": self.meta,
        }
        check_writable(path, overwrite=overwrite)  # before the arrays are serialised
        buffer = io.BytesIO()
        np.savez(
            buffer,
            header=np.array(json.dumps(header, default=str)),
            mean_source=self.mean_source,
            sd_source=self.sd_source,
            mean_background=self.mean_background,
            sd_background=self.sd_background,
            n_measurements=self.n_measurements,
        )
        return atomic_write_bytes(path, buffer.getvalue(), overwrite=overwrite)

    @classmethod
    def load(cls, path) -> BinauralCalibration:
        """Read a calibration written by :meth:`save`.

        Raises
        ------
        DataError
            If the file is missing, not a calibration, or of an unknown format version.
        """
        path = Path(path)
        names = ("mean_source", "sd_source", "mean_background", "sd_background",
                 "n_measurements")
        try:
            with open(path, "rb") as handle:
                magic = handle.read(4)
            if magic != b"PK\x03\x04":  # an .npz is a zip archive
                raise DataError("not a binaural calibration file (not an .npz archive)",
                                path=str(path))
            with np.load(path, allow_pickle=False) as data:
                header = json.loads(str(data["header"]))
                arrays = {name: np.array(data[name]) for name in names}
        except DataError:
            raise
        except FileNotFoundError:
            raise DataError("binaural calibration file not found", path=str(path)) from None
        except (OSError, ValueError, KeyError, UnicodeDecodeError) as exc:
            raise DataError(f"not a binaural calibration file ({exc})", path=str(path)) from None
        if not isinstance(header, dict) or header.get("format") != "impep.binaural_calibration":
            raise DataError("not a binaural calibration file", path=str(path))
        if header.get("version") != CALIBRATION_VERSION:
            raise DataError(f"binaural calibration version {header.get('version')!r} is not "
                            f"supported (expected {CALIBRATION_VERSION})", path=str(path))
        try:
            grid_fields = dict(header["grid"])
            for name in ("theta_range_deg", "phi_range_deg"):
                grid_fields[name] = tuple(grid_fields[name])
            return cls(grid=BVMConfig(**grid_fields), frequencies_hz=header["frequencies_hz"],
                       symmetric=bool(header["symmetric"]), meta=header.get("meta", {}),
                       **arrays)
        except KeyError as exc:
            raise DataError(f"incomplete binaural calibration: no {exc.args[0]!r} in its "
                            "header", path=str(path)) from None
        except ConfigError as exc:
            raise DataError(f"inconsistent binaural calibration: {exc}", path=str(path)) from None
        except (TypeError, ValueError) as exc:
            raise DataError(f"inconsistent binaural calibration header ({exc})",
                            path=str(path)) from None


def _cell_statistics(flat: np.ndarray, z: np.ndarray, n_cells: int):
    """Per-cell mean/sd (``M_c``) and complement mean/sd (``M \\ M_c``), NaN-aware, ddof = 1."""
    finite = np.isfinite(z)
    centre = np.array([np.mean(col[f]) if f.any() else 0.0 for col, f in zip(z.T, finite.T,
                                                                            strict=True)])
    values = np.where(finite, z - centre, 0.0)  # centred: sums of squares stay well conditioned
    n_comp = z.shape[1]
    count = np.zeros((n_cells, n_comp))
    total = np.zeros((n_cells, n_comp))
    square = np.zeros((n_cells, n_comp))
    np.add.at(count, flat, finite.astype(np.float64))
    np.add.at(total, flat, values)
    np.add.at(square, flat, values * values)

    def mean_sd(n, s, q):
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(n > 0, s / n, np.nan)
            var = np.where(n > 1, (q - n * mean * mean) / (n - 1), 0.0)
        sd = np.where(n > 0, np.sqrt(np.maximum(var, 0.0)), np.nan)
        return mean + centre, sd

    mean_source, sd_source = mean_sd(count, total, square)
    rest = count.sum(0) - count
    mean_background, sd_background = mean_sd(rest, total.sum(0) - total,
                                             square.sum(0) - square)
    n_vectors = np.bincount(flat, minlength=n_cells)
    return mean_source, sd_source, mean_background, sd_background, n_vectors


def _floor_sd(sd: np.ndarray, floors: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(sd), np.maximum(sd, floors), np.nan)


# --------------------------------------------------------------------- physical head model
def spherical_head_cues(
    rho,
    theta,
    phi,
    frequencies_hz=(),
    *,
    head_radius_m: float = 0.0875,
    speed_of_sound: float = 343.0,
):
    """ITD and ILDs of a rigid spherical head for a source at ``(rho, theta, phi)``.

    * ITD: Woodworth's far-field formula ``tau = (a / c) (alpha + sin alpha)`` with the lateral
      angle ``alpha = arcsin(sin theta cos phi)`` (angle from the median plane; positive, and
      ``tau > 0``, when the source is on the left). It is front-back symmetric and constant on
      cones of confusion.
    * ILD: a head-shadow term ``0.18 sqrt(f / Hz) sin(alpha)`` dB (about 6 dB at 1 kHz and 18 dB
      at 10 kHz for a source at 90 degrees, the order of measured human ILDs) plus the near-field
      level difference ``20 log10(d_right / d_left)`` of the straight distances to ears at
      ``(+-a, 0, 0)``, which makes the ILD depend on distance within 1-2 m (Shinn-Cunningham
      et al. 2000). A simple model for tests and simulation, not an HRTF.

    Parameters
    ----------
    rho : array_like
        Source distance in metres, > ``head_radius_m``.
    theta, phi : array_like
        Source azimuth and elevation in radians (egocentric frame: positive left, up).
    frequencies_hz : sequence of float
        ILD channel centre frequencies, > 0.
    head_radius_m : float
        Sphere radius ``a`` (8.75 cm, an average adult head).
    speed_of_sound : float
        ``c`` in m/s.

    Returns
    -------
    tau : ndarray
        ITD in seconds, positive when the left ear leads (shape of the broadcast inputs).
    ild : ndarray
        ILDs in dB, positive when the left ear is louder, shape ``tau.shape + (m,)``.

    Examples
    --------
    >>> tau, ild = spherical_head_cues(2.0, np.pi / 2, 0.0, [1000.0])
    >>> round(float(tau) * 1e6), round(float(ild[0]), 1)
    (656, 6.5)
    """
    check_range("head_radius_m", head_radius_m, low=0.0, low_inclusive=False)
    check_range("speed_of_sound", speed_of_sound, low=0.0, low_inclusive=False)
    rho, theta, phi = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64)
                                            for a in (rho, theta, phi)))
    if np.any(rho <= head_radius_m):
        raise ConfigError(f"source distance rho must be > head_radius_m = {head_radius_m} m")
    freqs = np.asarray(frequencies_hz, dtype=np.float64)
    if freqs.ndim != 1 or np.any(freqs <= 0):
        raise ConfigError(f"frequencies_hz must be a sequence of values > 0, got "
                          f"{frequencies_hz!r}")
    sin_alpha = np.clip(np.sin(theta) * np.cos(phi), -1.0, 1.0)
    alpha = np.arcsin(sin_alpha)
    tau = head_radius_m / speed_of_sound * (alpha + sin_alpha)
    x = rho * np.cos(phi) * np.sin(theta)
    y = rho * np.sin(phi)
    zf = rho * np.cos(phi) * np.cos(theta)
    d_left = np.sqrt((x - head_radius_m) ** 2 + y * y + zf * zf)
    d_right = np.sqrt((x + head_radius_m) ** 2 + y * y + zf * zf)
    near_field = 20.0 * np.log10(d_right / d_left)
    ild = 0.18 * np.sqrt(freqs) * sin_alpha[..., None] + near_field[..., None]
    return tau, ild


def spherical_head_calibration(
    grid: BVMConfig,
    frequencies_hz=(500.0, 1000.0, 2000.0, 4000.0, 8000.0),
    *,
    n_per_cell: int = 12,
    tau_noise_s: float = 2e-5,
    ild_noise_db: float = 1.0,
    positions: str = "uniform",
    symmetric: bool = True,
    head_radius_m: float = 0.0875,
    speed_of_sound: float = 343.0,
    rng: int | np.random.Generator = 0,
) -> BinauralCalibration:
    """A calibration simulated with :func:`spherical_head_cues`, as the procedure of sec. 4.2.3.

    For every cell (only the front-left quadrant ``0 <= theta <= 90`` deg when ``symmetric``),
    ``n_per_cell`` measurement vectors are drawn: the cues of a source at a uniformly random
    position inside the cell (``positions="uniform"``, the default) or at the cell's centre
    (``"centre"``, the loudspeaker "positioned at the geometric centre of each cell" of
    sec. 4.2.3), plus Gaussian noise of ``tau_noise_s`` and ``ild_noise_db``; then
    :meth:`BinauralCalibration.fit` learns eqs 4.9a-d. The default differs from the thesis on
    purpose: the per-cell normal law is meant to describe a source anywhere in the cell, and
    with noise-free simulated cues a centre-only calibration would make sources between centres
    look unlikely in every cell.

    Parameters
    ----------
    grid : BVMConfig
        Auditory grid; its ``rho_min`` must exceed the head radius.
    frequencies_hz : sequence of float
        ILD channel centre frequencies.
    n_per_cell : int
        Measurement vectors per calibrated cell, >= 1.
    tau_noise_s, ild_noise_db : float
        Standard deviations of the measurement noise, >= 0.
    positions : {"centre", "uniform"}
        Where the simulated loudspeaker stands in each cell.
    symmetric : bool
        Measure the front-left quadrant only and fit with the symmetry reduction.
    head_radius_m, speed_of_sound : float
        Head model (see :func:`spherical_head_cues`).
    rng : int or numpy.random.Generator
        Seed or generator; an int seed is recorded in ``meta``.

    Returns
    -------
    BinauralCalibration
    """
    if isinstance(n_per_cell, bool) or int(n_per_cell) != n_per_cell or n_per_cell < 1:
        raise ConfigError(f"n_per_cell must be an integer >= 1, got {n_per_cell!r}")
    check_range("tau_noise_s", tau_noise_s, low=0.0)
    check_range("ild_noise_db", ild_noise_db, low=0.0)
    if positions not in ("centre", "uniform"):
        raise ConfigError(f"positions must be 'centre' or 'uniform', got {positions!r}")
    if grid.distance_edges()[0] <= head_radius_m:
        raise ConfigError(f"the auditory grid must start beyond the head: rho_min + log_unit "
                          f"must be > head_radius_m = {head_radius_m} m")
    seed = rng if isinstance(rng, int | np.integer) else None
    generator = np.random.default_rng(rng)
    k, i, j = (a.ravel() for a in np.meshgrid(*(np.arange(s) for s in grid.shape),
                                              indexing="ij"))
    _, theta_c, _ = grid.cell_center(k, i, j)
    if symmetric:
        keep = (theta_c >= 0) & (theta_c <= np.pi / 2)
        k, i, j = k[keep], i[keep], j[keep]
    k, i, j = (np.repeat(a, int(n_per_cell)) for a in (k, i, j))
    if positions == "centre":
        rho, theta, phi = grid.cell_center(k, i, j)
    else:
        edges = grid.distance_edges()
        rho = generator.uniform(edges[k], edges[k + 1])
        theta = grid.theta_min + (i + generator.uniform(size=i.shape)) * grid.d_theta
        phi = grid.phi_min + (j + generator.uniform(size=j.shape)) * grid.d_phi
    tau, ild = spherical_head_cues(rho, theta, phi, frequencies_hz, head_radius_m=head_radius_m,
                                   speed_of_sound=speed_of_sound)
    z = np.concatenate([tau[:, None], ild], axis=1)
    z[:, 0] += generator.normal(0.0, tau_noise_s, len(z))
    z[:, 1:] += generator.normal(0.0, ild_noise_db, z[:, 1:].shape)
    meta = {
        "source": "spherical_head_calibration", "seed": seed, "n_per_cell": int(n_per_cell),
        "tau_noise_s": tau_noise_s, "ild_noise_db": ild_noise_db, "positions": positions,
        "head_radius_m": head_radius_m, "speed_of_sound": speed_of_sound,
    }
    return BinauralCalibration.fit(grid, z, cells=np.stack([k, i, j], -1),
                                   frequencies_hz=frequencies_hz, symmetric=symmetric,
                                   meta=meta)


# ---------------------------------------------------------------------- evidence on the BVM
@lru_cache(maxsize=32)
def _auditory_index(cfg: BVMConfig, grid: BVMConfig) -> np.ndarray:
    """Flat auditory cell of every BVM cell's centre (-1 outside the auditory grid)."""
    if cfg == grid:
        return np.arange(cfg.n_cells, dtype=np.int32)
    k, i, j = grid.cell_index(*cfg.cell_centers())
    flat = np.where(k >= 0, (k * grid.n_theta + i) * grid.n_phi + j, -1)
    return flat.ravel().astype(np.int32)


def _check_z(calibration: BinauralCalibration, z, use_ild: bool) -> np.ndarray:
    z = np.array(z, dtype=np.float64)  # a copy: the ILDs may be blanked below
    if z.ndim == 1:
        z = z[None, :]
    m = calibration.n_channels
    width = z.shape[-1] if z.ndim == 2 else -1
    if z.ndim != 2 or (width != 1 + m and not (width == 1 and not use_ild)):
        raise ConfigError(
            f"z must be [tau_s, ild_db(f_1), ..., ild_db(f_{m})] of length {1 + m} (or a stack "
            f"of them, shape (n_sources, {1 + m})), got shape {np.shape(z)}"
        )
    if np.any(np.isinf(z)):
        raise ConfigError("z must be finite (NaN marks a missing cue)")
    if width == 1:
        z = np.concatenate([z, np.full((len(z), m), np.nan)], axis=1)
    if not use_ild:
        z[:, 1:] = np.nan
    return z


@jax.jit
def _cue_logliks(mean_s, sd_s, mean_b, sd_b, z):
    """``log P(Z_n | S_C = 1 | 0, C)``, shape (n_sources, cells), over the present components."""
    present = jnp.isfinite(z)  # (n_sources, 1 + m)
    zz = jnp.where(present, z, 0.0)[:, None, :]

    def log_normal(mean, sd):
        ok = jnp.isfinite(mean) & jnp.isfinite(sd)
        safe_sd = jnp.where(ok, sd, 1.0)
        value = -0.5 * ((zz - jnp.where(ok, mean, 0.0)) / safe_sd) ** 2 - jnp.log(
            safe_sd * math.sqrt(2 * math.pi))
        return jnp.sum(jnp.where(present[:, None, :] & ok, value, 0.0), axis=2)

    return log_normal(mean_s, sd_s), log_normal(mean_b, sd_b)


@jax.jit
def _direct_logliks(log_source, log_background, calibrated):
    """Fig. 2.12 mixture per source, summed over sources: (loglik_occupied, loglik_empty)."""
    p = P_SOURCE_GIVEN_OCCUPIED
    occupied = jnp.logaddexp(math.log1p(-p) + log_background, math.log(p) + log_source)
    occupied = jnp.where(calibrated, occupied.sum(axis=0), 0.0)
    empty = jnp.where(calibrated, log_background.sum(axis=0), 0.0)
    return occupied, empty


@lru_cache(maxsize=8)
def _device_arrays(calibration: BinauralCalibration):
    # Cached per calibration object (identity: it is immutable) so that a measurement per BVM
    # step does not copy the tables to the device again.
    m = 1 + calibration.n_channels
    return tuple(jnp.asarray(a.reshape(-1, m), jnp.float32) for a in (
        calibration.mean_source, calibration.sd_source, calibration.mean_background,
        calibration.sd_background))


@lru_cache(maxsize=8)
def _device_lookup(cfg: BVMConfig, calibration: BinauralCalibration):
    return (jnp.asarray(_auditory_index(cfg, calibration.grid)),
            jnp.asarray(calibration.calibrated.ravel()))


@jax.jit
def _to_bvm(values, index):
    return jnp.where(index >= 0, values[jnp.maximum(index, 0)], 0.0)


def binaural_loglik(cfg: BVMConfig, calibration: BinauralCalibration, z, *,
                    use_ild: bool = True):
    """Auditory evidence ``log P(Z | [O_C = 1 | 0] C)`` on the BVM grid (Fig. 2.12, eqs 4.9a-d).

    ``P(Z | O_C = 0) = P(Z | S_C = 0)`` and ``P(Z | O_C = 1) = 0.5 P(Z | S_C = 0) + 0.5
    P(Z | S_C = 1)`` (the S_C table of Fig. 2.12), each ``P(Z | S_C C)`` the product of the
    normal densities of ``tau`` and of every ``dL(f_k)``. All velocities of a cell share these
    values. Uncalibrated cells and cells outside the auditory grid get 0 in both arrays.

    Parameters
    ----------
    cfg : BVMConfig
        The BVM.
    calibration : BinauralCalibration
        Learned distributions; see the module docstring for how its grid maps onto ``cfg``.
    z : array_like, shape (1 + m,) or (n_sources, 1 + m)
        ``[tau_s, ild_db(f_1), ..., ild_db(f_m)]`` (tau positive when the left ear leads, ILD
        positive when the left ear is louder). NaN components are marginalised out (dropped).
        Several sources' vectors are independent observations: their log-likelihoods add.
    use_ild : bool
        False uses the ITD alone (Fig. 2.16, left); ``z`` may then be just ``[tau_s]``.

    Returns
    -------
    loglik_occupied, loglik_empty : jax.Array, float32, shape cfg.shape

    Raises
    ------
    ConfigError
        If ``z`` does not match the calibration's channels or is infinite.
    """
    z = _check_z(calibration, z, use_ild)
    log_source, log_background = _cue_logliks(*_device_arrays(calibration),
                                              jnp.asarray(z, jnp.float32))
    index, calibrated = _device_lookup(cfg, calibration)
    occupied, empty = _direct_logliks(log_source, log_background, calibrated)
    return (_to_bvm(occupied, index).reshape(cfg.shape),
            _to_bvm(empty, index).reshape(cfg.shape))


@dataclass(frozen=True)
class SoundSourceMap:
    """Answer of the second question of Fig. 2.12 on the BVM grid.

    Attributes
    ----------
    probability : ndarray, float64, shape cfg.shape
        ``P([S_C = 1] | Z C)`` per cell; cells without calibration keep the prior
        ``P_SOURCE_GIVEN_OCCUPIED * p_occupied``.
    cell : tuple of int
        The maximum a posteriori cell ``(k, i, j)``.
    rho, theta, phi : float
        Its centre in metres and radians: the auditory gaze direction of interest.
    """

    probability: np.ndarray
    cell: tuple[int, int, int]
    rho: float
    theta: float
    phi: float


def sound_source_map(cfg: BVMConfig, calibration: BinauralCalibration, z, *,
                     use_ild: bool = True, p_occupied: float = 0.5) -> SoundSourceMap:
    """``P([S_C = 1] | Z C)`` for every BVM cell and its MAP cell (Fig. 2.12, second question).

    ``P(S_C = 1 | Z C) = a P(Z | S = 1) / (a P(Z | S = 1) + (1 - a) P(Z | S = 0))`` with
    ``a = P(S_C = 1) = 0.5 p_occupied`` from the S_C table. The map is not normalised over
    cells (each cell's question is separate); a symmetric head gives the same value at
    ``theta`` and ``pi - theta`` (front-back confusion, Fig. 2.17). With several sources'
    vectors, each is answered separately and every cell keeps the largest of their posteriors
    (as sec. 5.3.1 keeps the highest saliency along a direction); the MAP cell is the best
    over all sources.

    Parameters
    ----------
    cfg, calibration, z, use_ild
        As in :func:`binaural_loglik`.
    p_occupied : float
        Prior occupancy ``P([O_C = 1] | C)`` of every cell, in ]0, 1[.

    Returns
    -------
    SoundSourceMap
    """
    check_range("p_occupied", p_occupied, low=0.0, high=1.0, low_inclusive=False,
                high_inclusive=False)
    z = _check_z(calibration, z, use_ild)
    log_source, log_background = (np.asarray(a, np.float64) for a in _cue_logliks(
        *_device_arrays(calibration), jnp.asarray(z, jnp.float32)))
    prior = P_SOURCE_GIVEN_OCCUPIED * p_occupied
    log_odds = np.max(math.log(prior) - math.log1p(-prior) + log_source - log_background, axis=0)
    with np.errstate(over="ignore"):
        probability = 1.0 / (1.0 + np.exp(-log_odds))
    calibrated = calibration.calibrated.ravel()
    probability = np.where(calibrated, probability, prior)
    log_odds = np.where(calibrated, log_odds, -np.inf)
    index = _auditory_index(cfg, calibration.grid)
    on_bvm = np.where(index >= 0, probability[np.maximum(index, 0)], prior).reshape(cfg.shape)
    score = np.where(index >= 0, log_odds[np.maximum(index, 0)], -np.inf).reshape(cfg.shape)
    if not np.any(np.isfinite(score)):
        raise ConfigError("no calibrated auditory cell lies inside the BVM grid")
    cell = tuple(int(c) for c in np.unravel_index(int(np.argmax(score)), cfg.shape))
    rho, theta, phi = cfg.cell_center(*cell)
    return SoundSourceMap(probability=on_bvm, cell=cell, rho=float(rho), theta=float(theta),
                          phi=float(phi))
