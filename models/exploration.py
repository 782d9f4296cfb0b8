"""Entropy-based active exploration on the Bayesian Volumetric Map (thesis sec. 4.1, Fig. 4.1).

The joint entropy ``H(c)`` of each cell's state ``(O_C, V_C)`` (eq. 4.1), its first-order
gradient (eq. 4.2), the frontier cells (the last non-occluded, close-to-empty cell of every
direction, close-to-empty meaning below 0.5 by :data:`FRONTIER_TOLERANCE`), the uncertainty-based
interest ``U_C`` (eq. 4.3) and the gaze direction that it
selects, with ties broken toward the current heading.

Every function is pure and ``jax.jit``-compiled (``cfg`` is static); inputs may be traced, so
the whole exploration step runs inside a jitted perception pipeline.

Examples
--------
A map that has seen an object straight ahead, 2.5 m away:

>>> import math
>>> from impep.models.bvm import BVMConfig, init_state, step
>>> cfg = BVMConfig(n_distance=6, rho_min=1.0, rho_max=4.0, d_theta_deg=30, d_phi_deg=30)
>>> l1 = np.zeros(cfg.shape, np.float32); l0 = np.zeros(cfg.shape, np.float32)
>>> k, i, j = (int(v) for v in cfg.cell_index(2.5, 0.01, 0.01))
>>> l0[:k, i, j] = 2.0; l1[k, i, j] = 2.0   # free space in front, the object at k
>>> state = step(cfg, init_state(cfg), l1, l0)
>>> bool(frontier(cfg, state)[k - 1, i, j]), bool(frontier(cfg, state)[k, i, j])
(True, False)
>>> theta, phi = gaze_target(cfg, state, heading=(0.0, 0.0))
>>> round(math.degrees(float(theta))), round(math.degrees(float(phi)))
(15, 15)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import entr

# _from_planes: the ghost-plane layout of models.bvm, read here without a detour through the
# full joint (both modules are the BVM's; the layout is private to them).
from impep.models.bvm import BVMConfig, BVMState, _from_planes
from impep.models.errors import ConfigError

__all__ = [
    "entropy",
    "entropy_gradient",
    "frontier",
    "gaze_target",
    "uncertainty_interest",
    "FRONTIER_TOLERANCE",
    "TIE_TOLERANCE",
]

#: Relative tolerance under which two values of ``U_C`` count as the same maximum in
#: :func:`gaze_target` (float32 sums of equal terms can differ in the last bits).
TIE_TOLERANCE = 1e-6

#: How far below 0.5 ``P(O = 1)`` must be for a cell to count as "close-to-empty" in the
#: frontier rule (sec. 4.1, step 1: ``P([O_C = 1] | [C = c]) < .5``): ``P < 0.5 - tolerance``.
#: A cell nothing has been observed about keeps ``P = 0.5`` only in exact arithmetic: the weak
#: evidence of every binaural look (a source's likelihood lowers ``P(O)`` slightly in every
#: other direction) and the prediction move unobserved cells to 0.4996-0.49998 within 30
#: steps and by up to about 4e-3 in a 20-s session, which the strict ``< .5`` reads as "seen
#: empty", putting a frontier at the far end of every unexplored direction. A frontier is
#: where known-empty space meets the unknown (Rocha et al. 2005), so cells within this
#: tolerance of 0.5 are unknown; vision's free-space evidence (``P_Empty = 0.9``) takes a cell
#: seen empty below 0.3 in one frame. 0 restores the strict rule.
FRONTIER_TOLERANCE = 0.01


def entropy(state: BVMState) -> jax.Array:
    """Joint entropy ``H(c) = -sum_{o, v} P(v, o | z, c) log P(v, o | z, c)`` (eq. 4.1).

    Natural log (nats), ``0 log 0 = 0``; ranges from 0 (a certain state) to ``log 14``
    (the uniform prior of :func:`impep.models.bvm.init_state`).

    Parameters
    ----------
    state : BVMState
        A BVM estimate.

    Returns
    -------
    float32 array of shape ``(N, n_theta, n_phi)``

    Examples
    --------
    >>> import math
    >>> from impep.models.bvm import BVMConfig, init_state
    >>> cfg = BVMConfig(n_distance=2, rho_min=1.0, rho_max=2.0, d_theta_deg=90, d_phi_deg=90)
    >>> bool(jnp.allclose(entropy(init_state(cfg)), math.log(14)))
    True
    """
    _check_state(state)
    return _entropy_jit(state)


def entropy_gradient(cfg: BVMConfig, entropy_map) -> tuple[jax.Array, jax.Array]:
    """First-order entropy gradient by backward differences (eq. 4.2) and its magnitude.

    ``grad H(c) = [H(c) - H(c_rho-), H(c) - H(c_theta-), H(c) - H(c_phi-)]``, cell edges of
    unit length in log-spherical space. Azimuth wraps on a 360-degree map; a missing
    neighbour (the nearest distance cell, the lowest elevation cell, the first azimuth cell of
    a partial map) makes that component 0.

    Parameters
    ----------
    cfg : BVMConfig
        Map geometry.
    entropy_map : array_like, shape ``cfg.shape``
        ``H(c)``, e.g. from :func:`entropy`.

    Returns
    -------
    gradient : float32 array, shape ``cfg.shape + (3,)``
        Components along (rho, theta, phi).
    magnitude : float32 array, shape ``cfg.shape``
        Euclidean norm ``||grad H(c)||``.

    Raises
    ------
    ConfigError
        If ``entropy_map`` does not have the grid shape.
    """
    _check_map(cfg, entropy_map, "entropy_map")
    return _gradient_jit(cfg, jnp.asarray(entropy_map, jnp.float32))


def frontier(cfg: BVMConfig, state: BVMState,
             tolerance: float = FRONTIER_TOLERANCE) -> jax.Array:
    """Frontier cells ``F`` (sec. 4.1, step 1; Rocha et al. 2005).

    Along each direction ``(i, j)``, walking outward from ``k = 0``: the last close-to-empty
    cell (``P(O = 1) < 0.5 - tolerance``) before the first cell that is not (occupied, or
    unknown: within ``tolerance`` of 0.5) -- the last non-occluded, close-to-empty cell, where
    known-empty space meets the occupied or the unknown -- or the farthest cell when every
    cell of that direction is close-to-empty. A direction whose nearest cell is not
    close-to-empty (occupied, or never observed) has no frontier cell.

    Parameters
    ----------
    cfg : BVMConfig
    state : BVMState
    tolerance : float
        :data:`FRONTIER_TOLERANCE` by default; in [0, 0.5[.

    Returns
    -------
    bool array of shape ``cfg.shape``
        At most one True per direction.
    """
    _check_state(state, cfg)
    return _frontier_jit(cfg, state, _check_tolerance(tolerance))


def uncertainty_interest(cfg: BVMConfig, state: BVMState,
                         tolerance: float = FRONTIER_TOLERANCE) -> jax.Array:
    """Uncertainty-based interest ``U_C`` (eq. 4.3).

    ``U_C = (1 - P(O_C = 1)) ||grad H(C)|| / max ||grad H||`` on frontier cells, 0 elsewhere.
    The thesis leaves the set of the maximum open; here it is the frontier (the only cells
    where ``U_C`` is defined), so the most interesting frontier cell of an empty map scores
    ``1 - P(O = 1)`` and a steep entropy step behind an occupied surface cannot shrink it.
    All zeros (never NaN) when no frontier cell has a non-zero gradient. ``tolerance`` is the
    frontier's (:func:`frontier`).

    Returns
    -------
    float32 array of shape ``cfg.shape``, values in [0, 1]

    References
    ----------
    Ferreira (2010), sec. 4.1, eqs 4.1-4.3; Rocha, Dias and Carvalho (2005).
    """
    _check_state(state, cfg)
    return _interest_jit(cfg, state, _check_tolerance(tolerance))


def gaze_target(cfg: BVMConfig, state: BVMState, heading,
                tolerance: float = FRONTIER_TOLERANCE) -> tuple[jax.Array, jax.Array]:
    """Gaze direction of active exploration (sec. 4.1, steps 2-3, Fig. 4.1).

    The cell ``c_s = argmax U_C`` (:func:`uncertainty_interest`); when several cells share
    the maximum (within :data:`TIE_TOLERANCE`, relative), the one whose direction is closest
    on the great circle to ``heading`` (least gaze-shift effort). When ``U_C`` is 0 everywhere
    every cell ties, so the gaze stays on the direction nearest the heading.

    Parameters
    ----------
    cfg : BVMConfig
        Map geometry.
    state : BVMState
        The current BVM estimate.
    heading : pair of float
        Current gaze direction ``(theta, phi)``, radians, egocentric frame. May be traced.
    tolerance : float
        The frontier's (:func:`frontier`).

    Returns
    -------
    theta, phi : float32 scalars (JAX)
        The angles bisecting cell ``c_s`` (its geometric centre direction), radians.

    Raises
    ------
    ConfigError
        If ``heading`` is not a pair of finite numbers.
    """
    _check_state(state, cfg)
    if not isinstance(heading, jax.core.Tracer):
        values = np.asarray(heading, dtype=float) if _is_pair(heading) else None
        if values is None or values.shape != (2,) or not np.all(np.isfinite(values)):
            raise ConfigError(f"heading must be a pair of finite angles (theta, phi) in "
                              f"radians, got {heading!r}")
    return _gaze_jit(cfg, state, jnp.asarray(heading, jnp.float32), _check_tolerance(tolerance))


# --------------------------------------------------------------------------- checking
def _is_pair(value) -> bool:
    try:
        return len(value) == 2
    except TypeError:
        return False


def _check_state(state, cfg: BVMConfig | None = None) -> None:
    if not isinstance(state, BVMState):
        raise ConfigError(f"state must be a BVMState, got {type(state).__name__}")
    if cfg is not None:
        if not isinstance(cfg, BVMConfig):
            raise ConfigError(f"cfg must be a BVMConfig, got {type(cfg).__name__}")
        if state.shape != cfg.shape:
            raise ConfigError(f"state has grid shape {state.shape}, but cfg has {cfg.shape}")


def _check_tolerance(tolerance):
    if isinstance(tolerance, jax.core.Tracer):
        return tolerance
    try:
        value = float(tolerance)
    except (TypeError, ValueError):
        raise ConfigError(f"tolerance must be a number in [0, 0.5[, got {tolerance!r}") from None
    if not 0.0 <= value < 0.5:
        raise ConfigError(f"tolerance must be in [0, 0.5[, got {tolerance!r}")
    return jnp.float32(value)


def _check_map(cfg: BVMConfig, value, name: str) -> None:
    if not isinstance(cfg, BVMConfig):
        raise ConfigError(f"cfg must be a BVMConfig, got {type(cfg).__name__}")
    if tuple(np.shape(value)) != cfg.shape:
        raise ConfigError(f"{name} must have the grid shape {cfg.shape}, "
                          f"got {tuple(np.shape(value))}")


# ----------------------------------------------------------------------------- kernels
def _entropy(state: BVMState) -> jax.Array:
    occupied = state.occupied_planes[:-1]
    empty = jnp.maximum(state.velocity_planes - occupied, 0.0)
    planes = entr(occupied) + entr(empty)
    total = planes[0]
    for k in range(1, planes.shape[0]):  # explicit adds (XLA's CPU small-axis reduce is slow)
        total = total + planes[k]
    return _from_planes(total[None], state.shape)[..., 0]


def _backward_difference(h: jax.Array, axis: int, wraps: bool) -> jax.Array:
    previous = jnp.roll(h, 1, axis=axis)
    difference = h - previous
    if wraps:
        return difference
    first = jnp.arange(h.shape[axis]).reshape([-1 if a == axis else 1 for a in range(h.ndim)])
    return jnp.where(first == 0, 0.0, difference)


def _gradient(cfg: BVMConfig, h: jax.Array):
    gradient = jnp.stack([
        _backward_difference(h, 0, False),
        _backward_difference(h, 1, cfg.wraps_azimuth),
        _backward_difference(h, 2, False),
    ], axis=-1)
    magnitude = jnp.sqrt(gradient[..., 0] ** 2 + gradient[..., 1] ** 2 + gradient[..., 2] ** 2)
    return gradient, magnitude


def _occupancy(state: BVMState) -> jax.Array:
    return _from_planes(state.occupied_planes[-1:], state.shape)[..., 0]


def _frontier_from_occupancy(p_occupied: jax.Array, tolerance) -> jax.Array:
    n = p_occupied.shape[0]
    ends = p_occupied >= 0.5 - tolerance          # occupied or unknown: not close-to-empty
    first_end = jnp.where(ends.any(axis=0), jnp.argmax(ends, axis=0), n)
    last_free = first_end - 1                                       # -1: no frontier cell
    return jnp.arange(n)[:, None, None] == last_free[None]


def _frontier(cfg: BVMConfig, state: BVMState, tolerance) -> jax.Array:
    del cfg
    return _frontier_from_occupancy(_occupancy(state), tolerance)


def _interest(cfg: BVMConfig, state: BVMState, tolerance) -> jax.Array:
    p_occupied = _occupancy(state)
    cells = _frontier_from_occupancy(p_occupied, tolerance)
    _, magnitude = _gradient(cfg, _entropy(state))
    on_frontier = jnp.where(cells, magnitude, 0.0)
    largest = jnp.max(on_frontier)
    scale = jnp.where(largest > 0, 1.0 / jnp.where(largest > 0, largest, 1.0), 0.0)
    return jnp.where(cells, (1.0 - p_occupied) * on_frontier * scale, 0.0)


def _gaze(cfg: BVMConfig, state: BVMState, heading: jax.Array, tolerance):
    interest = _interest(cfg, state, tolerance)
    best = jnp.max(interest)
    tied = interest >= best - TIE_TOLERANCE * best
    n, t, p = cfg.shape
    theta = cfg.theta_min + (jnp.arange(t, dtype=jnp.float32) + 0.5) * cfg.d_theta
    phi = cfg.phi_min + (jnp.arange(p, dtype=jnp.float32) + 0.5) * cfg.d_phi
    # cosine of the great-circle angle between each cell direction and the heading
    closeness = (jnp.sin(phi)[None, :] * jnp.sin(heading[1])
                 + jnp.cos(phi)[None, :] * jnp.cos(heading[1])
                 * jnp.cos(theta[:, None] - heading[0]))
    score = jnp.where(tied, jnp.broadcast_to(closeness[None], cfg.shape), -jnp.inf)
    flat = jnp.argmax(score.reshape(-1))
    i = (flat // p) % t
    j = flat % p
    return theta[i], phi[j]


_entropy_jit = jax.jit(_entropy)
_gradient_jit = jax.jit(_gradient, static_argnums=0)
_frontier_jit = jax.jit(_frontier, static_argnums=0)
_interest_jit = jax.jit(_interest, static_argnums=0)
_gaze_jit = jax.jit(_gaze, static_argnums=0)
