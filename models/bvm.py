"""The log-spherical Bayesian Volumetric Map (thesis sec. 2.3.1-2.3.2, Figs 2.9-2.10).

This module holds the map geometry, :class:`BVMConfig` (eqs 2.9-2.10): an egocentric grid of
``N`` log-distance partitions by ``n_theta`` azimuth by ``n_phi`` elevation cells, each indexed
by its far corner.

Conventions (DESIGN sec. 3)
---------------------------
* Distance index ``k`` (zero-based; thesis cell ``k + 1``) covers
  ``]rho_min + u * b**k, rho_min + u * b**(k + 1)]`` with ``b = ((rho_max - rho_min) / u)**(1/N)``
  and ``u = log_unit`` (1 mm by default; the thesis computes ``b`` in millimetres).
* Azimuth index ``i`` covers ``]theta_min + i * dtheta, theta_min + (i + 1) * dtheta]``; elevation
  index ``j`` likewise. Azimuth wraps when the map covers 360 degrees; elevation and distance do not
  (beyond them is unknown). Because the intervals are open below, a point exactly at
  ``theta_min`` of a partial map, at ``phi_min`` (e.g. straight down on a full-sphere map) or at a
  distance ``<= rho_min + u`` lies outside the map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from models.errors import ConfigError, check_range
from models.frames import array_namespace

__all__ = [
    "BVMConfig",
]


def _as_pair(field: str, value) -> tuple[float, float]:
    try:
        low, high = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"{field} must be a pair (low, high) in degrees, got {value!r}") from None
    return low, high


@dataclass(frozen=True)
class BVMConfig:
    """Geometry and transition parameters of a log-spherical Bayesian Volumetric Map.

    Parameters
    ----------
    n_distance : int
        Number ``N`` of log-distance partitions, >= 1.
    rho_min : float
        Egocentric gap ``rho_Min`` in metres, >= 0.
    rho_max : float
        Maximum reach ``rho_Max`` in metres, > ``rho_min + log_unit``.
    d_theta_deg : float
        Azimuth resolution in degrees, in ]0, 360].
    d_phi_deg : float
        Elevation resolution in degrees, in ]0, 180].
    theta_range_deg : tuple of float
        Azimuth range ``(theta_min, theta_max)`` in degrees, inside [-360, 360], of width
        <= 360 and divisible by ``d_theta_deg``.
    phi_range_deg : tuple of float
        Elevation range in degrees, inside [-90, 90], divisible by ``d_phi_deg``.
    log_unit : float
        Unit ``u`` of the log-distance partition in metres (the thesis uses millimetres).
    epsilon : float
        Probability that a cell does not follow the constant-velocity hypothesis (the transition
        matrix ``T = [[1 - eps, eps], [eps, 1 - eps]]`` of sec. 2.3.2), in [0, 0.5]. The thesis
        gives no value; the default 0.01 lets an unobserved cell forget its occupancy with a
        half-life of about 35 steps while observed cells follow their evidence.

    Examples
    --------
    The map of Fig. 2.19:

    >>> cfg = BVMConfig(n_distance=40, rho_min=1.0, rho_max=11.0, d_theta_deg=1, d_phi_deg=2)
    >>> cfg.shape, round(cfg.base, 4)
    ((40, 360, 90), 1.2589)
    >>> [int(v) for v in cfg.cell_index(1.2, 0.0, 0.0)]
    [23, 179, 44]
    """

    n_distance: int
    rho_min: float
    rho_max: float
    d_theta_deg: float
    d_phi_deg: float
    theta_range_deg: tuple[float, float] = (-180.0, 180.0)
    phi_range_deg: tuple[float, float] = (-90.0, 90.0)
    log_unit: float = 0.001
    epsilon: float = 0.01

    def __post_init__(self) -> None:
        if isinstance(self.n_distance, bool) or int(self.n_distance) != self.n_distance:
            raise ConfigError(f"n_distance must be an integer >= 1, got {self.n_distance!r}")
        if self.n_distance < 1:
            raise ConfigError(f"n_distance must be >= 1, got {self.n_distance!r}")
        object.__setattr__(self, "n_distance", int(self.n_distance))
        check_range("rho_min", self.rho_min, low=0.0)
        check_range("log_unit", self.log_unit, low=0.0, low_inclusive=False)
        check_range("rho_max", self.rho_max)
        if self.rho_max <= self.rho_min + self.log_unit:
            raise ConfigError(
                f"rho_max must be > rho_min + log_unit = {self.rho_min + self.log_unit:g} m, "
                f"got {self.rho_max!r}"
            )
        check_range("d_theta_deg", self.d_theta_deg, low=0.0, high=360.0, low_inclusive=False)
        check_range("d_phi_deg", self.d_phi_deg, low=0.0, high=180.0, low_inclusive=False)
        check_range("epsilon", self.epsilon, low=0.0, high=0.5)
        theta = _as_pair("theta_range_deg", self.theta_range_deg)
        phi = _as_pair("phi_range_deg", self.phi_range_deg)
        object.__setattr__(self, "theta_range_deg", theta)
        object.__setattr__(self, "phi_range_deg", phi)
        for name, (low, high), limit, step, step_name in (
            ("theta_range_deg", theta, 360.0, self.d_theta_deg, "d_theta_deg"),
            ("phi_range_deg", phi, 90.0, self.d_phi_deg, "d_phi_deg"),
        ):
            if not (-limit <= low < high <= limit):
                raise ConfigError(
                    f"{name} must satisfy -{limit:g} <= low < high <= {limit:g} degrees, "
                    f"got {(low, high)!r}"
                )
            width = high - low
            if name == "theta_range_deg" and width > 360.0:
                raise ConfigError(f"{name} must span at most 360 degrees, got {width:g}")
            cells = width / step
            if abs(cells - round(cells)) > 1e-9 * max(1.0, cells):
                raise ConfigError(
                    f"{name} width {width:g} deg must be divisible by {step_name} = {step:g} deg"
                )

    # ----------------------------------------------------------------------------- geometry
    @property
    def n_theta(self) -> int:
        """Number of azimuth cells."""
        return int(round((self.theta_range_deg[1] - self.theta_range_deg[0]) / self.d_theta_deg))

    @property
    def n_phi(self) -> int:
        """Number of elevation cells."""
        return int(round((self.phi_range_deg[1] - self.phi_range_deg[0]) / self.d_phi_deg))

    @property
    def shape(self) -> tuple[int, int, int]:
        """Grid shape ``(N, n_theta, n_phi)``."""
        return (self.n_distance, self.n_theta, self.n_phi)

    @property
    def n_cells(self) -> int:
        """Total number of cells."""
        n, t, p = self.shape
        return n * t * p

    @property
    def base(self) -> float:
        """Log-distance base ``b = ((rho_max - rho_min) / u) ** (1 / N)`` (sec. 2.3.1)."""
        return ((self.rho_max - self.rho_min) / self.log_unit) ** (1.0 / self.n_distance)

    @property
    def wraps_azimuth(self) -> bool:
        """True when the azimuth range covers the full circle (azimuth indices wrap)."""
        return abs(self.theta_range_deg[1] - self.theta_range_deg[0] - 360.0) < 1e-9

    @property
    def d_theta(self) -> float:
        """Azimuth resolution in radians."""
        return math.radians(self.d_theta_deg)

    @property
    def d_phi(self) -> float:
        """Elevation resolution in radians."""
        return math.radians(self.d_phi_deg)

    @property
    def theta_min(self) -> float:
        """Lower azimuth limit in radians."""
        return math.radians(self.theta_range_deg[0])

    @property
    def phi_min(self) -> float:
        """Lower elevation limit in radians."""
        return math.radians(self.phi_range_deg[0])

    def distance_edges(self) -> np.ndarray:
        """The ``N + 1`` distance boundaries ``rho_min + u * b**k``, k = 0..N (metres)."""
        k = np.arange(self.n_distance + 1, dtype=np.float64)
        edges = self.rho_min + self.log_unit * self.base**k
        edges[-1] = self.rho_max  # exact despite rounding in b
        return edges

    def theta_edges(self) -> np.ndarray:
        """The ``n_theta + 1`` azimuth boundaries in radians."""
        return np.radians(
            self.theta_range_deg[0] + self.d_theta_deg * np.arange(self.n_theta + 1)
        )

    def phi_edges(self) -> np.ndarray:
        """The ``n_phi + 1`` elevation boundaries in radians."""
        return np.radians(self.phi_range_deg[0] + self.d_phi_deg * np.arange(self.n_phi + 1))

    def distance_index(self, rho):
        """Zero-based distance index of ``rho`` (metres); -1 outside ``]rho_min + u, rho_max]``."""
        return self._interval_index(rho, self.distance_edges())

    def theta_index(self, theta):
        """Zero-based azimuth index of ``theta`` (radians); wraps on a 360-degree map, else -1."""
        xp = array_namespace(theta)
        theta = xp.asarray(theta)
        if self.wraps_azimuth:
            # bring theta into ]theta_min, theta_min + 2 pi]
            relative = xp.mod(theta - self.theta_min, 2 * np.pi)
            theta = xp.where(relative == 0, self.theta_min + 2 * np.pi, self.theta_min + relative)
        return self._interval_index(theta, self.theta_edges())

    def phi_index(self, phi):
        """Zero-based elevation index of ``phi`` (radians); -1 outside ``]phi_min, phi_max]``."""
        return self._interval_index(phi, self.phi_edges())

    @staticmethod
    def _interval_index(value, edges: np.ndarray):
        # Index k with edges[k] < value <= edges[k + 1], by binary search on the same edge array
        # that defines the cells, so boundaries are exact (no rounding of a log or a division).
        xp = array_namespace(value)
        value = xp.asarray(value)
        if not xp.issubdtype(value.dtype, xp.floating):
            value = value.astype(np.float64 if xp is np else xp.float32)
        edges_x = xp.asarray(edges, dtype=value.dtype if xp is not np else np.float64)
        position = xp.searchsorted(edges_x, value, side="left") - 1
        valid = (position >= 0) & (position < len(edges) - 1)
        return xp.where(valid, position, -1).astype(xp.int32)

    def cell_index(self, rho, theta, phi):
        """Cell ``(k, i, j)`` holding the point ``(rho, theta, phi)``.

        Parameters
        ----------
        rho : array_like
            Distance in metres.
        theta, phi : array_like
            Azimuth and elevation in radians (egocentric frame, DESIGN sec. 3).

        Returns
        -------
        k, i, j : int32 arrays
            Zero-based distance, azimuth and elevation indices, broadcast together; a point
            outside the map gets -1 in every index.
        """
        xp = array_namespace(rho, theta, phi)
        k = self.distance_index(rho)
        i = self.theta_index(theta)
        j = self.phi_index(phi)
        k, i, j = xp.broadcast_arrays(k, i, j)
        outside = (k < 0) | (i < 0) | (j < 0)
        return tuple(xp.where(outside, -1, index) for index in (k, i, j))

    def cell_center(self, k, i, j):
        """Geometric centre ``(rho, theta, phi)`` of cell ``(k, i, j)``.

        The distance is the midpoint of the cell's two limiting distances (metres); the angles
        are the bisecting angles of its azimuth and elevation limits (radians), the direction
        used for gaze (sec. 4.1, step 3).

        Raises
        ------
        ConfigError
            If an index is outside the grid.
        """
        k = np.asarray(k)
        i = np.asarray(i)
        j = np.asarray(j)
        for name, index, size in (("k", k, self.n_distance), ("i", i, self.n_theta),
                                  ("j", j, self.n_phi)):
            if np.any((index < 0) | (index >= size)):
                raise ConfigError(f"cell index {name} must be in [0, {size - 1}], got {index!r}")
        edges = self.distance_edges()
        rho = 0.5 * (edges[k] + edges[k + 1])
        theta = self.theta_min + (i + 0.5) * self.d_theta
        phi = self.phi_min + (j + 0.5) * self.d_phi
        return rho, theta, phi

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centres of every cell as three arrays of :attr:`shape` (metres, radians)."""
        k, i, j = np.meshgrid(
            np.arange(self.n_distance), np.arange(self.n_theta), np.arange(self.n_phi),
            indexing="ij",
        )
        return self.cell_center(k, i, j)
