"""The log-spherical Bayesian Volumetric Map and its Bayesian filter (thesis sec. 2.3.1-2.3.2).

Geometry, :class:`BVMConfig` (eqs 2.9-2.10): an egocentric grid of ``N`` log-distance
partitions by ``n_theta`` azimuth by ``n_phi`` elevation cells, each indexed by its far corner.
Filter (Fig. 2.10, eqs 2.12-2.16): :class:`BVMState` holds ``P(O_C, V_C)`` for every cell
(occupancy ``O`` and one of the 7 local motions of :data:`VELOCITIES`); :func:`init_state`,
:func:`step` (prediction from the 7 antecedents, observation, normalisation, optional
egomotion index shift), :func:`step_into`, :func:`run`, and the marginals :func:`occupancy`,
:func:`velocity` and :func:`joint`.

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
* Velocity ``+theta`` means the content moved one cell towards larger azimuth: its antecedent
  is at ``i - 1`` (likewise for ``rho`` and ``phi``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from impep.models.errors import ConfigError, check_range
from impep.models.frames import array_namespace

__all__ = [
    "BVMConfig",
    "BVMState",
    "EVIDENCE_CLIP_NATS",
    "VELOCITIES",
    "VELOCITY_FLOOR",
    "VELOCITY_OFFSETS",
    "from_joint",
    "init_state",
    "joint",
    "occupancy",
    "run",
    "shift_for_rotation",
    "step",
    "step_into",
    "velocity",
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


# ===================================================================================== filter
#
# Storage layout of BVMState (the "ghost-plane" layout)
# ----------------------------------------------------
# The filter is memory-bound: per step it must read the previous state and the two
# log-likelihood maps and write the new state. XLA on CPU turns stencil reads written with
# jnp.roll / jnp.pad into per-element branches that defeat vectorisation (measured 5-20x
# slower than plain slices), so every array is stored with one layer of ghost cells and every
# neighbour read is a plain slice at a constant flat offset:
#
#   plane[t + 1, (n + 1) * (P + 1) + (p + 1)] = value of cell (k=n, i=t, j=p)
#
# i.e. each plane is (T + 2, R) with R = (N + 1)(P + 1): slab t + 1 holds azimuth index t as
# N + 1 lines of P + 1 values; line 0 and element 0 of every line are ghosts (the unknown
# prior), and line N + 1 of a slab is line 0 of the next slab, so the +rho neighbour of the
# farthest cell and the +phi neighbour of the highest cell land on ghosts too. Slabs 0 and
# T + 1 hold copies of slabs T and 1 when the map wraps in azimuth, the prior otherwise.
#
# Two arrays hold the joint distribution P(O, V) of every cell in 15 planes:
#   velocity_planes (7, T+2, R):  P(V = v_k | c)            (ghost value 1/7)
#   occupied_planes (8, T+2, R):  P(O = 1, V = v_k | c), k < 7 (ghost 1/14),
#                                 and plane 7: P(O = 1 | c)    (ghost 1/2)
# so P(O = 0, V = v_k) = velocity - occupied. The prediction of eq. 2.12 needs only the two
# marginals of each antecedent, which are stored directly; the joint is still complete.

#: Velocity hypotheses, in the order of the last axis of :func:`velocity` and :func:`joint`.
#: ``"+theta"`` means the content moved one cell towards larger azimuth (antecedent at i - 1).
VELOCITIES = ("stay", "+rho", "-rho", "+theta", "-theta", "+phi", "-phi")

#: Cell offsets ``(dk, di, dj)`` of each velocity of :data:`VELOCITIES`; the antecedent of
#: cell ``c`` for velocity ``v`` is ``c - v``.
VELOCITY_OFFSETS = ((0, 0, 0), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1),
                    (0, 0, -1))

#: Log-likelihood differences ``log P(Z|O=1) - log P(Z|O=0)`` are clipped to this many nats
#: per step (a likelihood ratio of about 1e13), so that certain but contradictory evidence
#: (e.g. an ideal sensor's infinite log-likelihood against a prediction that underflowed to
#: zero) cannot produce 0/0.
EVIDENCE_CLIP_NATS = 30.0

#: Lower bound on every predicted P(V = v_k | antecedent) (eq. 2.12). Without it a velocity
#: hypothesis that underflowed to zero in float32 could never recover, and a cell whose every
#: antecedent excludes it would get an all-zero prediction. 1e-20 changes no probability
#: above ~1e-15.
VELOCITY_FLOOR = 1e-20

_N_VEL = len(VELOCITIES)
_PRIOR_VELOCITY = 1.0 / _N_VEL
_PRIOR_OCCUPIED = 0.5 / _N_VEL
_PRIOR_OCCUPANCY = 0.5


@dataclass(frozen=True)
class BVMState:
    """Joint occupancy and velocity distribution ``P(O_C, V_C)`` of every cell (Fig. 2.10).

    An immutable JAX pytree (the two arrays are leaves; ``shape`` is static), so it can be
    passed through ``jax.jit``, ``lax.scan`` and ``jax.device_put``. Build it with
    :func:`init_state` or :func:`from_joint`; read it with :func:`occupancy`,
    :func:`velocity` and :func:`joint` (which return the grid layout ``cfg.shape``); advance
    it with :func:`step`.

    Parameters
    ----------
    velocity_planes : float32 array, shape (7, n_theta + 2, (N + 1) * (n_phi + 1))
        ``P(V_C = v_k)`` for each velocity of :data:`VELOCITIES`, in the ghost-plane layout.
    occupied_planes : float32 array, shape (8, n_theta + 2, (N + 1) * (n_phi + 1))
        ``P(O_C = 1, V_C = v_k)`` (planes 0-6) and ``P(O_C = 1)`` (plane 7).
    shape : tuple of int
        Grid shape ``(N, n_theta, n_phi)`` (static).

    Notes
    -----
    This layout is equivalent to an array of ``cfg.shape + (2, 7)``: ``joint(state)[..., 1,
    k]`` is ``occupied_planes[k]`` and ``joint(state)[..., 0, k]`` is ``velocity_planes[k] -
    occupied_planes[k]`` at the cell's position. Each plane stores the grid as
    ``plane[i + 1, (k + 1) * (n_phi + 1) + (j + 1)]`` for cell ``(k, i, j)``, with one layer
    of ghost cells holding the unknown prior (or, across the azimuth seam of a 360-degree map,
    copies of the wrapped-around cells), so that the filter reads every neighbour with a
    plain slice (the reason is performance; see the module source).
    """

    velocity_planes: jax.Array
    occupied_planes: jax.Array
    shape: tuple[int, int, int]

    def replace(self, **changes) -> BVMState:
        """A copy with some fields replaced (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)


jax.tree_util.register_dataclass(
    BVMState, data_fields=["velocity_planes", "occupied_planes"], meta_fields=["shape"]
)


def init_state(cfg: BVMConfig) -> BVMState:
    """The map before any observation: ``P(O = 1) = 0.5`` and uniform velocities everywhere.

    Parameters
    ----------
    cfg : BVMConfig
        Map geometry.

    Returns
    -------
    BVMState
        ``P(O_C = o, V_C = v_k) = 1/14`` for every cell, float32.

    Examples
    --------
    >>> cfg = BVMConfig(n_distance=4, rho_min=1.0, rho_max=3.0, d_theta_deg=30, d_phi_deg=30)
    >>> state = init_state(cfg)
    >>> float(occupancy(state).mean()), velocity(state).shape
    (0.5, (4, 12, 6, 7))
    """
    _check_config(cfg)
    n, t, p = cfg.shape
    plane_shape = (t + 2, (n + 1) * (p + 1))
    velocity_planes = jnp.full((_N_VEL,) + plane_shape, _PRIOR_VELOCITY, jnp.float32)
    occupied = jnp.full((_N_VEL + 1,) + plane_shape, _PRIOR_OCCUPIED, jnp.float32)
    occupied = occupied.at[_N_VEL].set(_PRIOR_OCCUPANCY)
    return BVMState(velocity_planes, occupied, cfg.shape)


def step(cfg: BVMConfig, state: BVMState, loglik_occupied, loglik_empty,
         shift=(0, 0)) -> BVMState:
    """One iteration of the BVM Bayesian filter: prediction, observation, normalisation.

    For every cell ``c`` and velocity ``v_k`` (sec. 2.3.2, eqs 2.12-2.15):

    * prediction (2.12): with the antecedent ``a = c - v_k``,
      ``alpha(o, v_k) = P(A = a) P(V = v_k | a) sum_o' P(O' = o' | a) T[o', o]``, where
      ``P(A)`` is uniform over the 7 antecedents, ``P(V | a)`` and ``P(O' | a)`` are the
      marginals of cell ``a`` in the previous state and ``T = [[1 - eps, eps], [eps, 1 -
      eps]]`` (``eps = cfg.epsilon``). An antecedent beyond the distance or elevation border,
      or beyond a partial azimuth range, has the unknown prior ``P(O) = 0.5`` and uniform
      ``P(V)``; azimuth wraps on a 360-degree map.
    * observation (2.13): ``beta(o, v_k) = P(Z | O = o) alpha(o, v_k)``, with the product of
      the sensor models given as summed log-likelihoods (velocity-independent, as in the
      thesis).
    * normalisation (2.14-2.15): ``beta`` divided by its sum over ``(o, v_k)``, per cell.

    Parameters
    ----------
    cfg : BVMConfig
        Map geometry and ``epsilon``.
    state : BVMState
        The previous estimate, for the same grid.
    loglik_occupied, loglik_empty : array_like, shape ``cfg.shape``
        ``sum_i log P(Z_i | O_C = 1, C)`` and ``sum_i log P(Z_i | O_C = 0, C)`` over the
        sensors, natural log. Only their difference matters; zeros mean "no measurement".
        ``+-inf`` is allowed (an ideal sensor); the difference is clipped to
        ``+-EVIDENCE_CLIP_NATS``. NaN (e.g. ``-inf`` in both) makes that cell NaN.
    shift : pair of int
        Egomotion compensation ``(d_i, d_j)`` (sec. 2.3.2, "Using the BVM for sensory
        combination ... vestibular sensing"): before the prediction the previous state is
        index-shifted so that its content moves by ``+d_i`` azimuth cells and ``+d_j``
        elevation cells (``numpy.roll`` semantics; azimuth wraps on a 360-degree map, cells
        shifted in from an edge get the unknown prior). After a head rotation of ``+dtheta``
        (to the left) a world-fixed point appears at smaller azimuth, so pass
        ``shift_for_rotation(cfg, dtheta, dphi)``. May be traced.

    Returns
    -------
    BVMState
        The new estimate ``P(O_C, V_C | Z_1 ... Z_S, C)``; every cell sums to 1.

    Raises
    ------
    ConfigError
        If the state or a log-likelihood map does not have the grid shape of ``cfg``.

    Notes
    -----
    ``step`` is a pure function compiled with ``jax.jit`` (``cfg`` is static); it runs
    wherever JAX places its inputs (CPU by default, a GPU when JAX finds one) and may be
    called inside ``jit``, ``lax.scan`` or ``lax.fori_loop``. The ``1/7`` of ``P(A)``
    cancels in the normalisation. Numerics: each step renormalises every cell from scratch,
    the likelihood ratio enters as ``exp(-|d|)`` (never overflows), the predicted velocity
    probabilities are floored at :data:`VELOCITY_FLOOR` and ``d`` is clipped to
    :data:`EVIDENCE_CLIP_NATS`, so no sequence of finite or infinite evidence underflows the
    normaliser to 0 or produces NaN. For long loops on large maps :func:`step_into` (which
    reuses a spent state's memory) is about twice as fast on CPU.

    References
    ----------
    Ferreira (2010), sec. 2.3.2, Fig. 2.10, eqs 2.12-2.16; Tay et al. (2007).

    Examples
    --------
    A cell seen as occupied three times, on a tiny map:

    >>> cfg = BVMConfig(n_distance=3, rho_min=1.0, rho_max=2.0, d_theta_deg=90, d_phi_deg=60)
    >>> state = init_state(cfg)
    >>> l1 = np.zeros(cfg.shape, np.float32); l0 = np.zeros(cfg.shape, np.float32)
    >>> l1[1, 2, 1] = np.log(0.9); l0[1, 2, 1] = np.log(0.1)
    >>> for _ in range(3):
    ...     state = step(cfg, state, l1, l0)
    >>> p = occupancy(state)
    >>> bool(p[1, 2, 1] > 0.9), bool(abs(p[0, 0, 0] - 0.5) < 1e-6)
    (True, True)
    """
    _check_step_inputs(cfg, state, loglik_occupied, loglik_empty)
    shift = _as_shift(shift)
    if shift is not None:  # a separate executable: fused into the update it would slow it
        state = _shift_separately(cfg, state, shift)
    return _step_jit(cfg, state, loglik_occupied, loglik_empty)


def step_into(cfg: BVMConfig, state: BVMState, scratch: BVMState, loglik_occupied,
              loglik_empty, shift=(0, 0)) -> BVMState:
    """:func:`step`, writing the result into the memory of a spent state ``scratch``.

    Identical results to ``step(cfg, state, loglik_occupied, loglik_empty, shift)``. The
    buffers of ``scratch`` are donated to the result (``jax.jit(donate_argnums=...)``):
    ``scratch`` must not be used afterwards, and must not be ``state`` itself. This avoids
    allocating, and on CPU page-faulting, fresh memory for every step, which at 1.3 million
    cells costs about as much as the step; double-buffer like this::

        scratch = init_state(cfg)
        for l1, l0 in measurements:
            state, scratch = step_into(cfg, state, scratch, l1, l0), state

    Parameters
    ----------
    cfg, state, loglik_occupied, loglik_empty, shift
        As :func:`step`.
    scratch : BVMState
        A state of the same grid that is no longer needed (its arrays are deleted).

    Returns
    -------
    BVMState
        The new estimate, stored in ``scratch``'s former memory.

    Raises
    ------
    ConfigError
        As :func:`step`, and if ``scratch`` is ``state`` or has another grid shape.
    """
    _check_step_inputs(cfg, state, loglik_occupied, loglik_empty)
    if not isinstance(scratch, BVMState) or scratch.shape != cfg.shape:
        raise ConfigError(f"scratch must be a BVMState of shape {cfg.shape}, got "
                          f"{getattr(scratch, 'shape', type(scratch).__name__)}")
    if (scratch.velocity_planes is state.velocity_planes
            or scratch.occupied_planes is state.occupied_planes):
        raise ConfigError("scratch must be a spent state, not the state being stepped")
    shift = _as_shift(shift)
    if shift is not None:
        state = _shift_separately(cfg, state, shift)
    return _step_into_jit(cfg, state, loglik_occupied, loglik_empty, scratch)


def run(cfg: BVMConfig, state: BVMState, loglik_occupied, loglik_empty,
        shifts=None) -> BVMState:
    """Apply :func:`step` once per row of a batch of measurements (``lax.scan``).

    Parameters
    ----------
    cfg : BVMConfig
        Map geometry.
    state : BVMState
        Initial estimate.
    loglik_occupied, loglik_empty : array_like, shape ``(n_steps,) + cfg.shape``
        Log-likelihood maps of successive steps.
    shifts : array_like of int, shape (n_steps, 2), or None
        Egomotion shift of each step (see :func:`step`); None for no shifts.

    Returns
    -------
    BVMState
        The estimate after the last step (equal to calling :func:`step` in a loop).

    Raises
    ------
    ConfigError
        If the batch shapes do not match ``cfg``.

    Examples
    --------
    >>> cfg = BVMConfig(n_distance=2, rho_min=1.0, rho_max=2.0, d_theta_deg=90, d_phi_deg=90)
    >>> l1 = np.zeros((5,) + cfg.shape, np.float32); l0 = np.full_like(l1, -2.0)
    >>> state = run(cfg, init_state(cfg), l1, l0)
    >>> round(float(occupancy(state).min()), 3)
    0.975
    """
    _check_config(cfg)
    _check_state(cfg, state, "state")
    loglik_occupied = jnp.asarray(loglik_occupied, jnp.float32)
    loglik_empty = jnp.asarray(loglik_empty, jnp.float32)
    for name, value in (("loglik_occupied", loglik_occupied), ("loglik_empty", loglik_empty)):
        if value.ndim != 4 or value.shape[1:] != cfg.shape:
            raise ConfigError(f"{name} must have shape (n_steps,) + {cfg.shape}, "
                              f"got {value.shape}")
    if loglik_occupied.shape != loglik_empty.shape:
        raise ConfigError(f"loglik_occupied and loglik_empty must have the same shape, got "
                          f"{loglik_occupied.shape} and {loglik_empty.shape}")
    if shifts is None:
        return _run_jit(cfg, state, loglik_occupied, loglik_empty)
    shifts = jnp.asarray(shifts)
    if shifts.shape != (loglik_occupied.shape[0], 2) or not jnp.issubdtype(shifts.dtype,
                                                                            jnp.integer):
        raise ConfigError(f"shifts must be integers of shape ({loglik_occupied.shape[0]}, 2), "
                          f"got {shifts.dtype} {shifts.shape}")
    return _run_shifted_jit(cfg, state, loglik_occupied, loglik_empty, shifts)


def occupancy(state: BVMState) -> jax.Array:
    """``P(O_C = 1)`` of every cell (eq. 2.16a), float32 of shape ``(N, n_theta, n_phi)``.

    Examples
    --------
    >>> cfg = BVMConfig(n_distance=2, rho_min=1.0, rho_max=2.0, d_theta_deg=90, d_phi_deg=90)
    >>> occupancy(init_state(cfg)).shape
    (2, 4, 2)
    """
    return _occupancy_jit(state)


def velocity(state: BVMState) -> jax.Array:
    """``P(V_C = v_k)`` of every cell (eq. 2.16b), shape ``(N, n_theta, n_phi, 7)``.

    The last axis follows :data:`VELOCITIES`.
    """
    return _velocity_jit(state)


def joint(state: BVMState) -> jax.Array:
    """``P(O_C = o, V_C = v_k)`` of every cell, shape ``(N, n_theta, n_phi, 2, 7)``.

    Axis -2 is ``o`` (0 empty, 1 occupied), axis -1 follows :data:`VELOCITIES`. Values are
    clipped at 0 against the rounding of ``P(V) - P(O=1, V)``.
    """
    return _joint_jit(state)


def from_joint(cfg: BVMConfig, probabilities) -> BVMState:
    """Build a state from an explicit joint distribution.

    Parameters
    ----------
    cfg : BVMConfig
        Map geometry.
    probabilities : array_like, shape ``cfg.shape + (2, 7)``
        ``P(O = o, V = v_k)`` per cell, non-negative; each cell is normalised to sum to 1.

    Returns
    -------
    BVMState

    Raises
    ------
    ConfigError
        If the shape is wrong, a value is negative or not finite, or a cell sums to 0.
    """
    _check_config(cfg)
    probabilities = np.asarray(probabilities, dtype=np.float64)
    if probabilities.shape != cfg.shape + (2, _N_VEL):
        raise ConfigError(f"probabilities must have shape {cfg.shape + (2, _N_VEL)}, "
                          f"got {probabilities.shape}")
    if not np.all(np.isfinite(probabilities)) or np.any(probabilities < 0):
        raise ConfigError("probabilities must be finite and >= 0")
    total = probabilities.sum(axis=(-2, -1), keepdims=True)
    if np.any(total <= 0):
        raise ConfigError("every cell of probabilities must have a positive sum")
    probabilities = probabilities / total
    velocity_grid = np.moveaxis(probabilities.sum(axis=-2), -1, 0)        # (7, N, T, P)
    occupied_grid = np.moveaxis(probabilities[..., 1, :], -1, 0)          # (7, N, T, P)
    occupied_grid = np.concatenate([occupied_grid, occupied_grid.sum(axis=0)[None]])
    return BVMState(
        _to_planes(cfg, velocity_grid.astype(np.float32), [_PRIOR_VELOCITY] * _N_VEL),
        _to_planes(cfg, occupied_grid.astype(np.float32),
                   [_PRIOR_OCCUPIED] * _N_VEL + [_PRIOR_OCCUPANCY]),
        cfg.shape,
    )


def shift_for_rotation(cfg: BVMConfig, d_theta: float, d_phi: float) -> tuple[int, int]:
    """The :func:`step` ``shift`` that compensates a head rotation (sec. 2.3.2).

    Parameters
    ----------
    cfg : BVMConfig
        Map geometry.
    d_theta, d_phi : float
        Change of the head's azimuth (positive to the left) and elevation (positive up)
        since the previous step, radians.

    Returns
    -------
    (d_i, d_j) : tuple of int
        ``(-round(d_theta / dtheta), -round(d_phi / dphi))``: a world-fixed point moves the
        opposite way in the egocentric map. The thesis assumes encoders and inertial sensors
        are more precise than a cell; the sub-cell remainder is the caller's to accumulate.

    Examples
    --------
    >>> cfg = BVMConfig(n_distance=2, rho_min=1.0, rho_max=2.0, d_theta_deg=1, d_phi_deg=2)
    >>> shift_for_rotation(cfg, math.radians(3.2), math.radians(-4.0))
    (-3, 2)
    """
    return (-int(round(d_theta / cfg.d_theta)), -int(round(d_phi / cfg.d_phi)))


# ------------------------------------------------------------------------ input checking
def _check_config(cfg) -> None:
    if not isinstance(cfg, BVMConfig):
        raise ConfigError(f"cfg must be a BVMConfig, got {type(cfg).__name__}")


def _check_state(cfg: BVMConfig, state, name: str) -> None:
    if not isinstance(state, BVMState):
        raise ConfigError(f"{name} must be a BVMState, got {type(state).__name__}")
    if state.shape != cfg.shape:
        raise ConfigError(f"{name} has grid shape {state.shape}, but cfg has {cfg.shape}")


def _check_step_inputs(cfg, state, loglik_occupied, loglik_empty) -> None:
    _check_config(cfg)
    _check_state(cfg, state, "state")
    for name, value in (("loglik_occupied", loglik_occupied), ("loglik_empty", loglik_empty)):
        shape = tuple(np.shape(value))
        if shape != cfg.shape:
            raise ConfigError(f"{name} must have the grid shape {cfg.shape}, got {shape}")


def _as_shift(shift):
    """None for a concrete zero shift, else an int32 array of two elements."""
    if isinstance(shift, jax.core.Tracer):
        value = shift
    elif isinstance(shift, (tuple, list)) and any(isinstance(v, jax.core.Tracer) for v in shift):
        value = jnp.stack([jnp.asarray(v) for v in shift])
    else:
        try:
            value = np.asarray(shift)
        except (TypeError, ValueError):
            raise ConfigError(f"shift must be a pair of integers, got {shift!r}") from None
        if value.shape != (2,) or not np.issubdtype(value.dtype, np.integer):
            raise ConfigError(f"shift must be a pair of integers (d_i, d_j), got {shift!r}")
        if not value.any():
            return None
    if value.shape != (2,) or not jnp.issubdtype(value.dtype, jnp.integer):
        raise ConfigError(f"shift must be a pair of integers (d_i, d_j), got {shift!r}")
    return jnp.asarray(value, jnp.int32)


# ------------------------------------------------------------------ ghost-plane layout
def _row_length(shape) -> int:
    n, _, p = shape
    return (n + 1) * (p + 1)


def _flat_offset(shape, velocity_index: int) -> int:
    """Flat offset inside a plane of the cell ``c + v_k`` relative to ``c``."""
    n, _, p = shape
    dk, di, dj = VELOCITY_OFFSETS[velocity_index]
    return di * _row_length(shape) + dk * (p + 1) + dj


def _valid_row_mask(shape) -> np.ndarray:
    n, _, p = shape
    mask = np.zeros((n + 1, p + 1), dtype=bool)
    mask[1:, 1:] = True
    return mask.reshape(-1)


def _to_planes(cfg: BVMConfig, grid, ghosts) -> jax.Array:
    """(K, N, T, P) grid values -> (K, T + 2, R) planes with ghost layers (NumPy, exact)."""
    n, t, p = cfg.shape
    grid = np.asarray(grid, dtype=np.float32)
    k = grid.shape[0]
    planes = np.empty((k, t + 2, n + 1, p + 1), dtype=np.float32)
    planes[...] = np.asarray(ghosts, dtype=np.float32)[:, None, None, None]
    planes[:, 1:t + 1, 1:, 1:] = np.transpose(grid, (0, 2, 1, 3))
    if cfg.wraps_azimuth:
        planes[:, 0] = planes[:, t]
        planes[:, t + 1] = planes[:, 1]
    return jnp.asarray(planes.reshape(k, t + 2, _row_length(cfg.shape)))


def _from_planes(planes: jax.Array, shape) -> jax.Array:
    """(K, T + 2, R) planes -> (N, T, P, K) grid values."""
    n, t, p = shape
    k = planes.shape[0]
    core = planes.reshape(k, t + 2, n + 1, p + 1)[:, 1:t + 1, 1:, 1:]   # (K, T, N, P)
    return jnp.transpose(core, (2, 1, 3, 0))


def _read(plane: jax.Array, offset: int, rows: tuple[int, int], row_length: int) -> jax.Array:
    """Values of ``plane`` at ``c - offset`` for the cells of interior slabs ``rows``.

    A plain slice of the flattened plane: the ghost layers keep it in bounds, and XLA
    vectorises it (a roll or pad here would not be).
    """
    first, last = rows
    start = (first + 1) * row_length - offset
    flat = plane.reshape(-1)
    return lax.slice_in_dim(flat, start, start + (last - first) * row_length).reshape(
        last - first, row_length)


# ----------------------------------------------------------------------------- kernels
def _signed_ratio(cfg: BVMConfig, loglik_occupied, loglik_empty) -> jax.Array:
    """Per cell ``s = +-exp(-|d|)``, ``d = log P(Z|O=1) - log P(Z|O=0)``, sign of ``d``.

    So ``(P(Z|O=1), P(Z|O=0))`` is proportional to ``(1, s)`` when ``s >= 0`` and to
    ``(-s, 1)`` otherwise: one plane, no overflow. Returned as (T, R) rows (ghosts: 1).
    """
    n, t, p = cfg.shape
    d = jnp.asarray(loglik_occupied, jnp.float32) - jnp.asarray(loglik_empty, jnp.float32)
    d = jnp.clip(d, -EVIDENCE_CLIP_NATS, EVIDENCE_CLIP_NATS)
    e = jnp.exp(-jnp.abs(d))
    s = jnp.where(d >= 0, e, -e)
    s = jnp.transpose(s, (1, 0, 2))                                   # (T, N, P)
    s = lax.pad(s, jnp.float32(1.0), [(0, 0, 0), (1, 0, 0), (1, 0, 0)])
    return s.reshape(t, _row_length(cfg.shape))


def _predictions(cfg: BVMConfig, state: BVMState, rows):
    """For each velocity k: ``P(V = v_k | a)`` (floored) and ``sum_o' P(O'=o'|a) T[o', 1]``.

    Both are read at the antecedent ``a = c - v_k`` of the cells of slabs ``rows``.
    """
    eps = cfg.epsilon
    length = _row_length(cfg.shape)
    occupancy_plane = state.occupied_planes[_N_VEL]
    g, h = [], []
    for k in range(_N_VEL):
        offset = _flat_offset(cfg.shape, k)
        g.append(jnp.maximum(_read(state.velocity_planes[k], offset, rows, length),
                             VELOCITY_FLOOR))
        h.append(eps + (1.0 - 2.0 * eps) * _read(occupancy_plane, offset, rows, length))
    return g, h


def _inverse_normaliser(cfg: BVMConfig, state: BVMState, s: jax.Array) -> jax.Array:
    """``1 / sum_{o, k} P(Z | o) alpha(o, v_k)`` per cell (eqs 2.14-2.15), (T, R) rows."""
    g, h = _predictions(cfg, state, (0, cfg.n_theta))
    like_occupied = jnp.where(s >= 0, 1.0, -s)
    like_empty = jnp.where(s >= 0, s, 1.0)
    total = g[0] * (like_empty + (like_occupied - like_empty) * h[0])
    for k in range(1, _N_VEL):  # explicit adds: XLA's CPU reduction path is far slower here
        total = total + g[k] * (like_empty + (like_occupied - like_empty) * h[k])
    return 1.0 / total


def _updated_rows(cfg: BVMConfig, state: BVMState, s, inverse, rows):
    """New velocity and occupied planes for the cells of interior slabs ``rows``."""
    first, last = rows
    s = s[first:last]
    inverse = inverse[first:last]
    # w1 = P(Z|O=1) / Z, w0 = P(Z|O=0) / Z. Written differently from _inverse_normaliser's
    # likelihoods on purpose, so that XLA does not share (and materialise) them.
    w1 = jnp.where(s >= 0, inverse, -s * inverse)
    w0 = jnp.where(s >= 0, s * inverse, inverse)
    g, h = _predictions(cfg, state, rows)
    mask = jnp.asarray(_valid_row_mask(cfg.shape))
    occupied = [w1 * g[k] * h[k] for k in range(_N_VEL)]
    occupancy_sum = occupied[0]
    for k in range(1, _N_VEL):
        occupancy_sum = occupancy_sum + occupied[k]
    velocity_rows = [jnp.where(mask, g[k] * (w0 + (w1 - w0) * h[k]), _PRIOR_VELOCITY)
                     for k in range(_N_VEL)]
    occupied_rows = [jnp.where(mask, x, _PRIOR_OCCUPIED) for x in occupied]
    occupied_rows.append(jnp.where(mask, occupancy_sum, _PRIOR_OCCUPANCY))
    return velocity_rows, occupied_rows


def _assemble(rows, ghosts, length: int) -> jax.Array:
    """Stack interior rows into planes with constant ghost slabs 0 and T + 1."""
    planes = []
    for x, ghost in zip(rows, ghosts, strict=True):
        edge = jnp.full((1, length), ghost, jnp.float32)
        planes.append(jnp.concatenate([edge, x, edge], axis=0))
    return jnp.stack(planes)


def _update(cfg: BVMConfig, state: BVMState, loglik_occupied, loglik_empty) -> BVMState:
    """Prediction, observation and normalisation of every cell (the body of :func:`step`)."""
    t = cfg.n_theta
    length = _row_length(cfg.shape)
    s = _signed_ratio(cfg, loglik_occupied, loglik_empty)
    inverse = _inverse_normaliser(cfg, state, s)
    velocity_rows, occupied_rows = _updated_rows(cfg, state, s, inverse, (0, t))
    velocity_ghosts = [_PRIOR_VELOCITY] * _N_VEL
    occupied_ghosts = [_PRIOR_OCCUPIED] * _N_VEL + [_PRIOR_OCCUPANCY]
    velocity_planes = _assemble(velocity_rows, velocity_ghosts, length)
    occupied_planes = _assemble(occupied_rows, occupied_ghosts, length)
    if cfg.wraps_azimuth:
        # Ghost slabs 0 and T + 1 must repeat slabs T and 1. They are recomputed from the
        # inputs rather than sliced from the result, so XLA updates the result in place.
        for source, target in (((t - 1, t), 0), ((0, 1), t + 1)):
            v_rows, o_rows = _updated_rows(cfg, state, s, inverse, source)
            velocity_planes = lax.dynamic_update_slice_in_dim(
                velocity_planes, jnp.stack(v_rows), target, axis=1)
            occupied_planes = lax.dynamic_update_slice_in_dim(
                occupied_planes, jnp.stack(o_rows), target, axis=1)
    return BVMState(velocity_planes, occupied_planes, cfg.shape)


def _shift_slabs(cfg: BVMConfig, planes: jax.Array, ghosts, d_i) -> jax.Array:
    """Planes (K, T + 4, R) whose content moved by ``d_i`` slabs, with two ghost slabs a side.

    A dynamic slice of the slabs repeated (360-degree map) or padded with the prior: XLA
    fuses this into one pass as fast as a copy. The second ghost slab on each side gives
    :func:`_shift_lines` the slack for its flat offset.
    """
    _, t, _ = cfg.shape
    k, _, length = planes.shape
    core = planes[:, 1:t + 1]
    if cfg.wraps_azimuth:
        # rows -2 .. t + 1 of the rolled slabs, from enough periodic repeats to stay in bounds
        repeats = -(-(3 * t + 4) // t)
        repeated = jnp.concatenate([core] * repeats, axis=1)
        return lax.dynamic_slice_in_dim(repeated, 2 * t - 2 - jnp.mod(d_i, t), t + 4, axis=1)
    prior = jnp.broadcast_to(jnp.asarray(ghosts, jnp.float32)[:, None, None], (k, t, length))
    padded = jnp.concatenate([prior, core, prior], axis=1)
    moved = lax.dynamic_slice_in_dim(padded, t - jnp.clip(d_i, -t, t), t, axis=1)
    edge = prior[:, :2]
    return jnp.concatenate([edge, moved, edge], axis=1)


def _shift_lines(cfg: BVMConfig, planes: jax.Array, ghosts, d_j) -> jax.Array:
    """(K, T + 4, R) planes -> (K, T + 2, R) planes whose lines moved by ``d_j`` cells.

    One uniform dynamic offset into the flattened planes (kept in bounds by the extra ghost
    slabs); values that crossed a line end are replaced by the prior.
    """
    _, t, p = cfg.shape
    k, _, length = planes.shape
    d_j = jnp.clip(d_j, -p, p)                   # |d_j| >= p leaves only the prior anyway
    flat = planes.reshape(k, (t + 4) * length)
    moved = lax.dynamic_slice_in_dim(flat, length - d_j, (t + 2) * length, axis=1)
    element = np.arange(length) % (p + 1) - 1              # elevation index j, -1 on ghosts
    source = jnp.asarray(element) - d_j
    keep = jnp.asarray(_valid_row_mask(cfg.shape)) & (source >= 0) & (source < p)
    fill = jnp.asarray(ghosts, jnp.float32)[:, None, None]
    return jnp.where(keep, moved.reshape(k, t + 2, length), fill)


_VELOCITY_GHOSTS = (_PRIOR_VELOCITY,) * _N_VEL
_OCCUPIED_GHOSTS = (_PRIOR_OCCUPIED,) * _N_VEL + (_PRIOR_OCCUPANCY,)


def _shift_state_slabs(cfg: BVMConfig, state: BVMState, d_i):
    return (_shift_slabs(cfg, state.velocity_planes, _VELOCITY_GHOSTS, d_i),
            _shift_slabs(cfg, state.occupied_planes, _OCCUPIED_GHOSTS, d_i))


def _shift_state_lines(cfg: BVMConfig, planes, d_j) -> BVMState:
    velocity_planes, occupied_planes = planes
    return BVMState(_shift_lines(cfg, velocity_planes, _VELOCITY_GHOSTS, d_j),
                    _shift_lines(cfg, occupied_planes, _OCCUPIED_GHOSTS, d_j), cfg.shape)


def _shift(cfg: BVMConfig, state: BVMState, shift) -> BVMState:
    """Index-shift the whole state by ``shift = (d_i, d_j)`` cells (egomotion compensation).

    Traceable (used inside :func:`run`); :func:`step` calls the two passes as separate
    executables instead, because XLA fused into one pass turns them into slow indexing.
    """
    return _shift_state_lines(cfg, _shift_state_slabs(cfg, state, shift[0]), shift[1])


def _shift_separately(cfg: BVMConfig, state: BVMState, shift) -> BVMState:
    return _shift_lines_jit(cfg, _shift_slabs_jit(cfg, state, shift[0]), shift[1])


def _update_into(cfg, state, loglik_occupied, loglik_empty, scratch):
    del scratch  # only its buffers are used, for the result (donated)
    return _update(cfg, state, loglik_occupied, loglik_empty)




def _run_scan(cfg, state, loglik_occupied, loglik_empty):
    def body(carry, inputs):
        return _update(cfg, carry, *inputs), None

    return lax.scan(body, state, (loglik_occupied, loglik_empty))[0]


def _run_shifted_scan(cfg, state, loglik_occupied, loglik_empty, shifts):
    def body(carry, inputs):
        l1, l0, shift = inputs
        shifted = lax.cond(jnp.any(shift != 0), lambda s: _shift(cfg, s, shift),
                           lambda s: s, carry)
        return _update(cfg, shifted, l1, l0), None

    return lax.scan(body, state, (loglik_occupied, loglik_empty, shifts))[0]


def _occupancy_grid(state: BVMState) -> jax.Array:
    return _from_planes(state.occupied_planes[_N_VEL:], state.shape)[..., 0]


def _velocity_grid(state: BVMState) -> jax.Array:
    return _from_planes(state.velocity_planes, state.shape)


def _joint_grid(state: BVMState) -> jax.Array:
    occupied = _from_planes(state.occupied_planes[:_N_VEL], state.shape)
    empty = jnp.maximum(_from_planes(state.velocity_planes, state.shape) - occupied, 0.0)
    return jnp.stack([empty, occupied], axis=-2)


_step_jit = jax.jit(_update, static_argnums=0)
_shift_slabs_jit = jax.jit(_shift_state_slabs, static_argnums=0)
_shift_lines_jit = jax.jit(_shift_state_lines, static_argnums=0)
_step_into_jit = jax.jit(_update_into, static_argnums=0, donate_argnums=4, keep_unused=True)
_run_jit = jax.jit(_run_scan, static_argnums=0)
_run_shifted_jit = jax.jit(_run_shifted_scan, static_argnums=0)
_occupancy_jit = jax.jit(_occupancy_grid)
_velocity_jit = jax.jit(_velocity_grid)
_joint_jit = jax.jit(_joint_grid)
