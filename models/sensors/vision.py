"""The vision sensor model of the BVM (thesis sec. 2.3.3, Figs 2.11, 2.14, 2.15; sec. 4.2.2).

Along one line of sight (a projection line ``(theta, phi)``) the cells are indexed by their
log-distance index alone. With ``N`` cells, zero-based cell ``c`` and a reading ``Z`` that is a
cell index ``0..N-1`` or "No Detection" (stored last, at index ``N``):

* the *elementary sensor model* ``P_k(Z)`` is the distribution of the reading when cell ``k`` is
  the only occupied cell (eqs 2.18-2.19): :func:`elementary_dirac` (the ideal sensor) and
  :func:`elementary_gaussian` (a normal law integrated over each log-distance cell);
* the *direct model* ``P(Z | [O_C = 0 | 1] C)`` marginalises the unknown state of the other cells
  of the line of sight, knowing only that the first occupied cell produces the reading
  (Yguel, Aycard and Laugier 2007; Definition 1, Properties 1.1-1.4, eqs 2.20-2.23):
  :func:`direct_model`;
* :func:`depth_to_loglik` applies the model to every pixel of a depth map (eqs 4.4-4.6) and
  accumulates the log-likelihoods of all the lines of sight into the BVM grid -- the many-to-one
  scatter of Fig. 4.7 -- as the ``loglik_occupied`` / ``loglik_empty`` arrays of
  :func:`impep.models.bvm.step`.

Coordinate transform of eq. 2.19
--------------------------------
Eq. 2.19 integrates a normal density over log-distance cells, with the operators ``mu(.)`` and
``sigma(.)`` carrying the mean and the spread between the index space of the cells and metric
space. They are made concrete as follows. Zero-based cell ``k`` is the metric interval
``]e_k, e_{k+1}]`` with ``e_k = rho_min + u b^k`` (DESIGN sec. 3). The elementary model of cell
``k`` is the metric normal law ``N(mu_k, sigma_rho)`` with

* ``mu_k = rho_min + u b^(k + 0.5)``, the metric position of the cell's log-space centre (the
  thesis's ``mu(k - 0.5)`` in its one-based numbering), and
* ``sigma_rho`` in metres (eq. 2.18: ``sigma_min / lambda``), the same for every cell,

integrated over each cell's metric interval: ``P_k(z) = Phi((e_{z+1} - mu_k) / sigma_rho) -
Phi((e_z - mu_k) / sigma_rho)``. Equivalently, in the continuous log-index coordinate
``x = log_b((rho - rho_min) / u)`` in which the cells are the unit intervals ``]k, k + 1]``, the
density is the normal law carried through the exact change of variables ``rho(x)``, which is what
``mu(.)`` and ``sigma(.)`` stand for. Mass below the first cell -- including the negative
distances a normal law would otherwise give, the thesis's reason for the transform -- goes to
cell 0 (first line of eq. 2.19), mass beyond ``rho_max`` to "No Detection" (third line). The
transform is exact, not a linearisation: near ``rho_min`` the cells are millimetres wide and a
centimetre-wide error spreads over many of them, as the logarithmic partition implies
(Fig. 2.15).

Readings
--------
A pixel's depth is turned into the egocentric point of eq. 4.4 (:mod:`impep.models.camera`), whose
exact spherical coordinates give its line of sight ``(theta, phi)`` and its reading ``rho``
(eq. 4.5; eq. 4.6 is the same distance). The reading ``Z`` is the cell containing ``rho``
(eq. 2.19 quantises readings by the same cells); a reading beyond ``rho_max`` is "No Detection"
(the ``]N, +inf]`` bin of eq. 2.19: the whole mapped line of sight is seen through); a reading in
the egocentric gap (``rho <= rho_min + u``) is ignored, because an object there occludes the whole
map and says nothing about any cell. Its confidence ``lambda`` sets ``sigma_rho = sigma_min /
lambda`` (eq. 2.18). As in the thesis, the line of sight is the egocentric direction of the
measured point, fixed along the whole line (only ``log_b rho`` varies); for the left or right
view the true camera ray is offset by half the baseline, so cells in front of a near reading
lie up to ``atan(b / 2 rho)`` off that ray (about 3 degrees at 1 m for a 12 cm baseline).

Examples
--------
The ideal sensor of Fig. 2.14 (top), cell ``C = 14`` of the thesis (zero-based 13):

>>> import numpy as np
>>> p_occ, p_emp = direct_model(40, 13, 0.9, elementary_dirac(40))
>>> round(float(p_occ[13]), 4), float(p_emp[13]), round(float(p_occ.sum()), 12)
(0.2542, 0.0, 1.0)
>>> bool(np.allclose(p_occ[:13], p_emp[:13])), float(p_occ[20]), round(float(p_emp[20]), 4)
(True, 0.0, 0.0135)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from scipy.special import log_ndtr

from impep.models.bvm import BVMConfig
from impep.models.camera import StereoCameraModel
from impep.models.errors import ConfigError, check_range
from impep.models.frames import cartesian_to_spherical

__all__ = [
    "VisionInfo",
    "direct_model",
    "elementary_dirac",
    "elementary_gaussian",
    "occupancy_posterior",
    "depth_to_loglik",
    "depth_to_loglik_reference",
    "make_depth_to_loglik",
    "SIGMA_LEVELS",
    "MIN_CONFIDENCE",
]

#: Confidences below this are treated as equal to it (``sigma_rho`` at most 1000 x ``sigma_min``,
#: an almost flat elementary model); exactly zero still means "ignore the pixel".
MIN_CONFIDENCE = 1e-3

#: Number of tabulated ``sigma_rho`` levels, log-spaced from ``sigma_min`` to
#: ``sigma_min / MIN_CONFIDENCE`` (2.7 % apart), between which :func:`depth_to_loglik`
#: interpolates (see :func:`make_depth_to_loglik`).
SIGMA_LEVELS = 256


# --------------------------------------------------------------------------- elementary models
def _check_cells(n_cells) -> int:
    if isinstance(n_cells, bool) or int(n_cells) != n_cells or n_cells < 1:
        raise ConfigError(f"n_cells must be an integer >= 1, got {n_cells!r}")
    return int(n_cells)


def elementary_dirac(n_cells: int) -> np.ndarray:
    """The ideal elementary sensor model: the reading is exactly the occupied cell (Fig. 2.14 top).

    Parameters
    ----------
    n_cells : int
        Number ``N`` of cells in the line of sight, >= 1.

    Returns
    -------
    ndarray, shape (N, N + 1)
        Row ``k`` is ``P_k(Z)``, a one at ``Z = k``; the "No Detection" column is zero.

    Examples
    --------
    >>> elementary_dirac(2)
    array([[1., 0., 0.],
           [0., 1., 0.]])
    """
    n = _check_cells(n_cells)
    return np.eye(n, n + 1)


def _log_ndtr_diff(lower, upper):
    """``log(Phi(upper) - Phi(lower))`` for ``lower < upper``, accurate in both tails."""
    lower = np.asarray(lower, dtype=np.float64)
    upper = np.asarray(upper, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        # Upper tail (lower >= 0): Phi(u) - Phi(l) = Phi(-l) - Phi(-u).
        hi_a, hi_b = log_ndtr(-lower), log_ndtr(-upper)
        upper_tail = hi_a + np.log1p(-np.exp(hi_b - hi_a))
        lo_a, lo_b = log_ndtr(upper), log_ndtr(lower)
        lower_tail = lo_a + np.log1p(-np.exp(lo_b - lo_a))
    return np.where(lower >= 0, upper_tail, lower_tail)


def _log_gaussian_masses(cfg: BVMConfig, sigma_rho, readings) -> np.ndarray:
    """``log P_k(Z = z)`` of the Gaussian elementary model (eq. 2.19), float64.

    ``sigma_rho`` (metres) and ``readings`` (ints in 0..N, N = No Detection) broadcast together;
    the cell axis ``k`` is appended last.
    """
    n = cfg.n_distance
    edges = cfg.distance_edges()
    mu = cfg.rho_min + cfg.log_unit * cfg.base ** (np.arange(n, dtype=np.float64) + 0.5)
    sigma = np.asarray(sigma_rho, dtype=np.float64)[..., None]
    z = np.asarray(readings)[..., None]
    lower = np.where(z == 0, -np.inf, edges[np.clip(z, 0, n)])
    upper = np.where(z >= n, np.inf, edges[np.clip(z + 1, 0, n)])
    return _log_ndtr_diff((lower - mu) / sigma, (upper - mu) / sigma)


def elementary_gaussian(cfg: BVMConfig, sigma_rho) -> np.ndarray:
    """Gaussian elementary sensor model integrated over each log-distance cell (eq. 2.19).

    Row ``k`` is the distribution of the reading when cell ``k`` is the only occupied cell: the
    normal law ``N(rho_min + u b^(k + 0.5), sigma_rho)`` integrated over each cell's distance
    interval (see the module docstring for the coordinate transform); mass below the first cell
    goes to cell 0 and mass beyond the last to "No Detection" (the last column).

    Parameters
    ----------
    cfg : BVMConfig
        Map whose distance partition is the line of sight (``cfg.n_distance`` cells).
    sigma_rho : float or array_like
        Metric standard deviation of the reading in metres (eq. 2.18: ``sigma_min / lambda``),
        > 0. An array gives one model per value (leading axes of the result).

    Returns
    -------
    ndarray, shape sigma_rho.shape + (N, N + 1)
        Each row sums to 1.

    Raises
    ------
    ConfigError
        If ``sigma_rho`` is not finite and > 0.

    References
    ----------
    Thesis eqs 2.18-2.19; Yguel, Aycard and Laugier (2007), Gaussian elementary model.

    Examples
    --------
    >>> from impep.models.bvm import BVMConfig
    >>> cfg = BVMConfig(n_distance=40, rho_min=1.0, rho_max=11.0, d_theta_deg=1, d_phi_deg=2)
    >>> model = elementary_gaussian(cfg, 0.001)
    >>> model.shape, bool(np.allclose(model.sum(axis=1), 1.0)), int(model[13].argmax())
    ((40, 41), True, 13)
    """
    sigma = np.asarray(sigma_rho, dtype=np.float64)
    if not np.all(np.isfinite(sigma) & (sigma > 0)):
        raise ConfigError(f"sigma_rho must be finite and > 0 metres, got {sigma_rho!r}")
    n = cfg.n_distance
    z = np.arange(n + 1)
    logs = _log_gaussian_masses(cfg, sigma[..., None], z)  # (..., N + 1, N): [z, k]
    return np.exp(np.swapaxes(logs, -1, -2))


# --------------------------------------------------------------------------------- direct model
def _check_p_empty(p_empty) -> float:
    check_range("p_empty", p_empty, low=0.0, high=1.0, low_inclusive=False, high_inclusive=False)
    return float(p_empty)


def direct_model(n_cells: int, cell, p_empty: float, elementary) -> tuple[np.ndarray, np.ndarray]:
    """Occlusion-aware direct model ``P(Z | [O_C = 1] C)`` and ``P(Z | [O_C = 0] C)``.

    Implements eqs 2.20-2.23 (Yguel et al. 2007): the reading depends only on the first occupied
    cell ``k`` of the line of sight; the other cells are empty with probability ``P_Empty`` each,
    so the first occupied cell is ``k < c`` with probability ``P_Empty^k (1 - P_Empty)``
    (Property 1.3, zero-based) and ``k > c`` with ``P_Empty^(k-1) (1 - P_Empty)`` (Property 1.4).

    * ``O_C = 1`` (eq. 2.20): ``sum_{k<c} P_E^k (1 - P_E) P_k(Z) + P_E^c P_c(Z)``;
    * ``O_C = 0`` (eq. 2.22): ``sum_{k<c} P_E^k (1 - P_E) P_k(Z)
      + sum_{k>c} P_E^(k-1) (1 - P_E) P_k(Z) + P_E^(N-1) delta_{Z = No Detection}``;
    * "No Detection" is ``1 - sum`` of the detections in both cases (eqs 2.21, 2.23). Written out,
      that is the mixture's own "No Detection" mass plus, for ``O_C = 0``, the empty line of sight
      ``P_E^(N-1)``. (Eq. 2.23 as printed adds ``P_E^(N-1)`` once more after the ``1 - sum``,
      which would count the empty line of sight twice and break normalisation; the text says the
      "No Detection" case ensures normalisation, which is what is done here.)

    Both outputs sum to 1 over the ``N + 1`` readings.

    Parameters
    ----------
    n_cells : int
        Number ``N`` of cells in the line of sight.
    cell : int or array_like of int
        Zero-based index of the cell ``C`` (thesis cell ``C + 1``), in ``[0, N - 1]``. An array
        evaluates several cells at once and broadcasts against the leading axes of
        ``elementary`` (e.g. ``numpy.arange(N)`` for every cell of one line of sight; pass
        ``elementary[:, None]`` and ``numpy.arange(N)`` for every cell of many lines).
    p_empty : float
        ``P_Empty = P([O_C = 0] | C)``, the prior probability that a cell is empty, in ]0, 1[.
    elementary : array_like, shape (..., N, N + 1)
        Elementary sensor models: row ``k`` is ``P_k(Z)`` over ``Z = 0..N-1`` and, last,
        "No Detection"; each row sums to 1. Leading axes index lines of sight.

    Returns
    -------
    p_z_occupied, p_z_empty : ndarray, shape broadcast(cell, elementary[..., 0, 0]) + (N + 1,)
        ``P(Z | [O_C = 1] C)`` and ``P(Z | [O_C = 0] C)``, last entry "No Detection".

    Raises
    ------
    ConfigError
        If the shapes disagree, a cell index is outside the line of sight, ``p_empty`` is not in
        ]0, 1[ or a row of ``elementary`` is not a probability distribution.

    References
    ----------
    Thesis sec. 2.3.3, Fig. 2.11, eqs 2.17 and 2.20-2.23; Yguel, Aycard and Laugier (2007).

    Examples
    --------
    >>> p_occ, p_emp = direct_model(3, 1, 0.5, elementary_dirac(3))
    >>> p_occ.tolist(), p_emp.tolist()
    ([0.5, 0.5, 0.0, 0.0], [0.5, 0.0, 0.25, 0.25])
    """
    n = _check_cells(n_cells)
    p = _check_p_empty(p_empty)
    model = np.asarray(elementary, dtype=np.float64)
    if model.ndim < 2 or model.shape[-2:] != (n, n + 1):
        raise ConfigError(
            f"elementary must have shape (..., {n}, {n + 1}) for n_cells={n}, got {model.shape}"
        )
    if not np.all(np.isfinite(model)) or np.any(model < 0) or not np.allclose(
        model.sum(axis=-1), 1.0, atol=1e-9
    ):
        raise ConfigError("each row of elementary must be a probability distribution "
                          "(finite, >= 0, summing to 1)")
    c = np.asarray(cell)
    if not np.issubdtype(c.dtype, np.integer):
        if not np.all(c == np.round(c)):
            raise ConfigError(f"cell must be integer indices, got {cell!r}")
        c = c.astype(np.int64)
    if np.any((c < 0) | (c >= n)):
        raise ConfigError(f"cell must be in [0, {n - 1}] (zero-based), got {cell!r}")
    k = np.arange(n)
    cc = c[..., None]
    before = np.where(k < cc, p ** k * (1.0 - p), 0.0)  # Property 1.3
    after = np.where(k > cc, p ** np.maximum(k - 1, 0) * (1.0 - p), 0.0)  # Property 1.4
    w_occupied = before + np.where(k == cc, p ** cc, 0.0)
    w_empty = before + after
    p_occupied = np.einsum("...k,...kz->...z", w_occupied, model)
    p_empty_line = np.einsum("...k,...kz->...z", w_empty, model)
    for out in (p_occupied, p_empty_line):  # eqs 2.21 and 2.23: "No Detection" normalises
        out[..., n] = np.clip(1.0 - out[..., :n].sum(axis=-1), 0.0, 1.0)
    return p_occupied, p_empty_line


def occupancy_posterior(p_empty: float, elementary, reading, prior: float = 0.5) -> np.ndarray:
    """``P([O_C = 1] | [Z = reading] C)`` for every cell of a line of sight (Fig. 2.15).

    One step of Bayes' rule with the direct model of :func:`direct_model`:
    ``P(O = 1 | Z) = P(Z | O = 1) prior / (P(Z | O = 1) prior + P(Z | O = 0) (1 - prior))``.

    Parameters
    ----------
    p_empty : float
        ``P_Empty`` of the direct model, in ]0, 1[.
    elementary : array_like, shape (N, N + 1)
        Elementary sensor models (e.g. :func:`elementary_gaussian`).
    reading : int
        The reading ``Z``: a zero-based cell index, or ``N`` for "No Detection".
    prior : float
        Prior occupancy of every cell, in ]0, 1[ (0.5 in Fig. 2.15).

    Returns
    -------
    ndarray, shape (N,)
        Posterior occupancy of each cell; where both likelihoods vanish the prior is returned.

    Examples
    --------
    Ideal sensor, reading in cell 2 of 5: empty in front, occupied there, prior behind.

    >>> occupancy_posterior(0.9, elementary_dirac(5), 2).tolist()
    [0.0, 0.0, 1.0, 0.5, 0.5]
    """
    model = np.asarray(elementary, dtype=np.float64)
    n = model.shape[-2] if model.ndim == 2 else -1
    if model.ndim != 2:
        raise ConfigError(f"elementary must have shape (N, N + 1), got {model.shape}")
    check_range("prior", prior, low=0.0, high=1.0, low_inclusive=False, high_inclusive=False)
    if isinstance(reading, bool) or int(reading) != reading or not 0 <= reading <= n:
        raise ConfigError(f"reading must be an integer in [0, {n}] (N = No Detection), "
                          f"got {reading!r}")
    p_occ, p_emp = direct_model(n, np.arange(n), p_empty, model)
    like_occ = p_occ[:, int(reading)] * prior
    like_emp = p_emp[:, int(reading)] * (1.0 - prior)
    total = like_occ + like_emp
    return np.where(total > 0, like_occ / np.where(total > 0, total, 1.0), prior)


# ------------------------------------------------------------------------ log-space direct model
def _log_direct_from_columns(log_pk, log_p: float, log_1mp: float, no_detection):
    """Log direct model for every cell from one reading's column ``log P_k(z)`` (last axis k).

    Prefix/suffix cumulative log-sum-exps make it O(N) per reading instead of O(N^2).
    """
    n = log_pk.shape[-1]
    k = np.arange(n, dtype=np.float64)
    terms = k * log_p + log_1mp + log_pk  # P_E^k (1 - P_E) P_k(z)
    neg = np.full(log_pk.shape[:-1] + (1,), -np.inf)
    prefix = np.concatenate([neg, np.logaddexp.accumulate(terms, axis=-1)[..., :-1]], axis=-1)
    occupied = np.logaddexp(prefix, k * log_p + log_pk)  # eq. 2.20
    later = terms - log_p  # P_E^(k-1) (1 - P_E) P_k(z)
    suffix = np.logaddexp.accumulate(later[..., ::-1], axis=-1)[..., ::-1]
    suffix = np.concatenate([suffix[..., 1:], neg], axis=-1)
    empty = np.logaddexp(prefix, suffix)  # eq. 2.22
    empty = np.where(np.asarray(no_detection)[..., None],
                     np.logaddexp(empty, (n - 1) * log_p), empty)  # eq. 2.23
    return occupied, empty


# ---------------------------------------------------------------------------- depth map -> BVM
@dataclass(frozen=True)
class VisionInfo:
    """What :func:`depth_to_loglik` did with the pixels of one depth map.

    Attributes
    ----------
    n_pixels : int
        Pixels in the map.
    n_used : int
        Pixels whose line of sight was accumulated into the grid (including "No Detection").
    n_invalid : int
        Pixels ignored because their depth was NaN, infinite or <= 0, or their confidence was
        zero or NaN.
    n_outside : int
        Valid pixels whose direction lies outside the map's azimuth/elevation range.
    n_too_near : int
        Valid pixels whose distance is in the egocentric gap (``rho <= rho_min + u``).
    n_no_detection : int
        Used pixels whose distance is beyond ``rho_max`` (reading "No Detection").
    """

    n_pixels: int
    n_used: int
    n_invalid: int
    n_outside: int
    n_too_near: int
    n_no_detection: int

    @property
    def n_ignored(self) -> int:
        """All pixels that contributed nothing (invalid, outside or too near)."""
        return self.n_invalid + self.n_outside + self.n_too_near


def _sigma_levels(sigma_min: float, with_confidence: bool) -> np.ndarray:
    if not with_confidence:
        return np.array([sigma_min])
    return sigma_min * np.exp(np.linspace(0.0, -math.log(MIN_CONFIDENCE), SIGMA_LEVELS))


def _reading_table(cfg: BVMConfig, sigma_levels: np.ndarray, p_empty: float) -> np.ndarray:
    """Log direct model of every cell for every reading and sigma level, shape (N+1, L, 2N)."""
    n = cfg.n_distance
    readings = np.arange(n + 1)
    log_pk = _log_gaussian_masses(cfg, sigma_levels[None, :], readings[:, None])  # (N+1, L, N)
    occupied, empty = _log_direct_from_columns(
        log_pk, math.log(p_empty), math.log1p(-p_empty), (readings == n)[:, None]
    )
    return np.concatenate([occupied, empty], axis=-1)


def _classify(cfg: BVMConfig, rho, theta, phi, valid):
    """Reading (N = No Detection), direction index and use mask of pixels; exact, NumPy."""
    n = cfg.n_distance
    i = cfg.theta_index(theta)
    j = cfg.phi_index(phi)
    k = cfg.distance_index(rho)
    edges = cfg.distance_edges()
    beyond = rho > edges[-1]
    too_near = rho <= edges[0]
    in_field = (i >= 0) & (j >= 0)
    use = valid & in_field & ~too_near
    counts = (use.sum(), (~valid).sum(), (valid & ~in_field).sum(),
              (valid & in_field & too_near).sum(), (use & beyond).sum())
    return np.where(beyond, n, k), i * cfg.n_phi + j, use, counts


def _atan_coefficients(degree: int = 9) -> np.ndarray:
    # Least-squares fit of atan(t) / t as a polynomial in t^2 on [0, 1]; max error ~1e-9 rad,
    # far below float32 rounding. Written by hand because XLA's CPU atan2 is scalar code: two
    # atan2 calls cost more than the whole rest of the 640x480 kernel.
    t = np.linspace(0.0, 1.0, 2001)
    target = np.where(t > 0, np.arctan(t) / np.where(t > 0, t, 1.0), 1.0)
    return np.polynomial.polynomial.polyfit(t * t, target, degree)


_ATAN_COEFFICIENTS = tuple(float(c) for c in _atan_coefficients())


def _fast_atan2(y, x):
    """``arctan2(y, x)`` in float32 JAX from a polynomial (error < 1e-6 rad)."""
    ay, ax = jnp.abs(y), jnp.abs(x)
    big = jnp.maximum(ay, ax)
    t = jnp.minimum(ay, ax) / jnp.where(big > 0, big, 1.0)
    t2 = t * t
    poly = jnp.full_like(t, _ATAN_COEFFICIENTS[-1])
    for c in _ATAN_COEFFICIENTS[-2::-1]:
        poly = poly * t2 + c
    angle = t * poly
    angle = jnp.where(ay > ax, np.pi / 2 - angle, angle)
    angle = jnp.where(x < 0, np.pi - angle, angle)
    return jnp.where(jnp.signbit(y), -angle, angle)


def _fast_index(value, low: float, step: float, size: int, wraps: bool, period: float):
    """Zero-based index of ``value`` in cells ``]low + i step, low + (i + 1) step]``; -1 outside.

    With ``wraps``, ``value - low`` must lie in ``(-period, 2 period)`` (an angle from
    :func:`_fast_atan2` does): one shift by ``period`` then equals ``jnp.mod`` exactly (the
    shifted value is exact above, and the same addition below), without its remainder.
    """
    relative = value - low
    if wraps:
        relative = jnp.where(relative >= period, relative - period,
                             jnp.where(relative < 0, relative + period, relative))
    index = jnp.ceil(relative / step).astype(jnp.int32) - 1
    if wraps:
        return jnp.where(index < 0, size - 1, jnp.minimum(index, size - 1))
    return jnp.where((index >= 0) & (index < size), index, -1)


def make_depth_to_loglik(
    cfg: BVMConfig,
    camera: StereoCameraModel,
    *,
    sigma_min: float = 0.02,
    p_empty: float = 0.9,
    view: str = "left",
    with_confidence: bool = True,
):
    """Build the jitted depth-map kernel of :func:`depth_to_loglik` for one map and camera.

    The direct model of every cell for every possible reading is tabulated once (float64, then
    float32): ``N + 1`` readings x ``L`` levels of ``sigma_rho`` log-spaced from ``sigma_min`` to
    ``sigma_min / MIN_CONFIDENCE`` (``L = SIGMA_LEVELS``; one level when ``with_confidence`` is
    False). Per pixel the kernel then computes the reading and direction, interpolates the two
    neighbouring table rows linearly in ``1 / sigma_rho^2`` (exact for the Gaussian tails that
    dominate the values far from the reading) and scatter-adds the ``2 N`` values into the grid
    with :func:`jax.ops.segment_sum`; without confidence it counts the pixels per direction and
    reading and multiplies the counts by the table. The interpolation error in a pixel's
    log-likelihood ratio per cell is below 3e-4 relative (or absolute below 1 nat), measured in
    the tests against :func:`depth_to_loglik_reference`.

    Parameters
    ----------
    cfg : BVMConfig
        The map (static).
    camera : StereoCameraModel
        Camera model of the depth maps (static).
    sigma_min : float
        ``sigma_min`` of eq. 2.18 in metres, > 0.
    p_empty : float
        ``P_Empty`` of the direct model, in ]0, 1[.
    view : {"left", "right", "cyclopean"}
        View whose pixels the depth map holds.
    with_confidence : bool
        False builds the faster kernel for ``lambda = 1`` everywhere (no confidence input).

    Returns
    -------
    callable
        ``kernel(depth, confidence) -> (loglik_occupied, loglik_empty, counts)``: ``depth`` and
        ``confidence`` float32 arrays of shape ``(camera.height, camera.width)`` (``confidence``
        is ignored when ``with_confidence`` is False), the two float32 arrays of ``cfg.shape``
        and an int32 array ``[n_used, n_invalid, n_outside, n_too_near, n_no_detection]``. Pure
        and jitted, so it can run inside a larger jitted pipeline.
    """
    return _cached_kernel(cfg, camera, float(sigma_min), _check_p_empty(p_empty), view,
                          bool(with_confidence))


@lru_cache(maxsize=32)
def _cached_kernel(cfg, camera, sigma_min, p_empty, view, with_confidence):
    check_range("sigma_min", sigma_min, low=0.0, low_inclusive=False)
    camera._check_view(view)
    n = cfg.n_distance
    levels = _sigma_levels(sigma_min, with_confidence)
    n_levels = len(levels)
    table = jnp.asarray(
        _reading_table(cfg, levels, p_empty).reshape((n + 1) * n_levels, 2 * n), jnp.float32
    )
    step = math.log(levels[-1] / levels[0]) / (n_levels - 1) if n_levels > 1 else 1.0
    n_dirs = cfg.n_theta * cfg.n_phi
    height, width = camera.height, camera.width

    rho_near = float(cfg.distance_edges()[0])
    rho_max = float(cfg.distance_edges()[-1])
    inv_log_base = 1.0 / math.log(cfg.base)
    offset = camera.optical_centre(view)[0]

    def geometry(depth, conf):
        # eq. 4.4 for every pixel (models.camera.points_from_depth, written out to stay fused)
        x_ray = -(jax.lax.broadcasted_iota(jnp.float32, (height, width), 1) - camera.cx)
        y_ray = -(jax.lax.broadcasted_iota(jnp.float32, (height, width), 0) - camera.cy)
        if with_confidence:
            valid = jnp.isfinite(depth) & (depth > 0) & jnp.isfinite(conf) & (conf > 0)
        else:
            valid = jnp.isfinite(depth) & (depth > 0)
        z = jnp.where(valid, depth, 1.0)
        x = offset + x_ray * (z / camera.focal_px)
        y = y_ray * (z / camera.focal_px)
        horizontal = jnp.sqrt(x * x + z * z)
        rho = jnp.sqrt(horizontal * horizontal + y * y)
        # eq. 4.5 (exact form) and the cell indices of BVMConfig.cell_index, in float32
        i = _fast_index(_fast_atan2(x, z), cfg.theta_min, cfg.d_theta, cfg.n_theta,
                        cfg.wraps_azimuth, 2 * np.pi)
        j = _fast_index(_fast_atan2(y, horizontal), cfg.phi_min, cfg.d_phi, cfg.n_phi, False, 0)
        log_distance = jnp.log(jnp.maximum(rho - cfg.rho_min, 1e-30) / cfg.log_unit)
        k = jnp.clip(jnp.ceil(log_distance * inv_log_base).astype(jnp.int32) - 1, 0, n - 1)
        return i, j, k, rho > rho_max, rho <= rho_near, valid

    def rows(reading, conf, valid):
        lam = jnp.clip(jnp.where(valid, conf, 1.0), MIN_CONFIDENCE, 1.0)
        position = jnp.clip(-jnp.log(lam) * (1.0 / step), 0.0, n_levels - 1.0)
        low = jnp.minimum(position.astype(jnp.int32), n_levels - 2)
        # Linear in 1 / sigma^2 between the two levels: exact for the Gaussian tails
        # (-r^2 / 2 sigma^2), which dominate the values far from the reading.
        frac = (lam * lam * jnp.exp(2.0 * step * low) - 1.0) * (1.0 / math.expm1(-2 * step))
        return (reading * n_levels + low).ravel(), jnp.clip(frac, 0.0, 1.0).ravel()[:, None]

    def kernel(depth, confidence):
        depth = jnp.asarray(depth, jnp.float32)
        conf = jnp.asarray(confidence, jnp.float32) if with_confidence else depth
        # the per-pixel geometry, computed once: otherwise XLA re-fuses the whole atan chain
        # into every consumer below
        i, j, k, beyond, too_near, valid = _materialise(geometry, (depth, conf), depth)
        in_field = (i >= 0) & (j >= 0)
        use = valid & in_field & ~too_near
        counts = jnp.stack([jnp.sum(m, dtype=jnp.int32) for m in (
            use, ~valid, valid & ~in_field, valid & in_field & too_near, use & beyond)])
        reading = jnp.where(beyond, n, k)
        direction = jnp.where(use, i * cfg.n_phi + j, n_dirs).ravel()
        if with_confidence:
            # computed once, or the gathers recompute a pixel's row for each of its 2N values
            row, frac = _materialise(rows, (reading, conf, valid), depth)
            values = table[row] * (1.0 - frac) + table[row + 1] * frac
            summed = jax.ops.segment_sum(values, direction, num_segments=n_dirs)  # (dirs, 2N)
        else:
            # Without confidence every pixel of a direction with the same reading contributes
            # the same table row: count pixels per (direction, reading), then one matmul.
            slot = _materialise(lambda d, r: d * (n + 1) + r.ravel(), (direction, reading),
                                depth)
            counts_per_slot = jnp.zeros(n_dirs * (n + 1), jnp.float32).at[slot].add(
                1.0, mode="drop")
            summed = counts_per_slot.reshape(n_dirs, n + 1) @ table
        grid = summed.T.reshape(2, n, cfg.n_theta, cfg.n_phi)
        return grid[0], grid[1], counts

    return jax.jit(kernel)


def _materialise(compute, operands, probe):
    """``compute(*operands)``, evaluated into buffers before any consumer reads it (in jit).

    XLA's CPU pipeline drops ``jax.lax.optimization_barrier`` before fusion (jax 0.10) and
    then fuses cheap-looking producers into every consumer: the table gathers recomputed each
    pixel's reading (a logarithm) and sigma level for every one of the ``2 N`` values they
    read, and the pixel counts recomputed the atan chain (the kernel ran 2x slower). A
    conditional is a computation boundary that fusion does not cross, so ``compute`` runs as
    the branch of one, writing its results straight into the conditional's buffers; the other
    branch (zeros) is never taken: the predicate ``x == x or x != x`` of one element of
    ``probe`` is always true, yet data-dependent, so XLA cannot fold the conditional away.
    """
    first = probe.ravel()[0]

    def zeros(*args):
        return jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype),
                                      jax.eval_shape(compute, *args))

    return jax.lax.cond((first == first) | (first != first), compute, zeros, *operands)


def _is_measurement(obj: Any) -> bool:
    return all(hasattr(obj, name) for name in ("depth", "disparity", "confidence", "camera"))


def _unpack_inputs(depth, confidence, camera, disparity=None, view="left"):
    if _is_measurement(depth):
        measurement = depth
        if camera is None:
            camera = measurement.camera
        if confidence is None:
            confidence = measurement.confidence
        depth = measurement.depth
        if depth is None:
            disparity = measurement.disparity
    if depth is None:
        if disparity is None:
            raise ConfigError("give a depth map, a disparity map (disparity=) or a stereo "
                              "measurement")
        if view != "left":
            raise ConfigError(f"a disparity map belongs to the left image: view must be "
                              f"'left', got {view!r}")
        disparity = np.asarray(disparity, dtype=np.float64)
        if camera is None:
            if disparity.ndim != 2:
                raise ConfigError(f"disparity must be a 2-D map, got shape {disparity.shape}")
            camera = StereoCameraModel(width=disparity.shape[1], height=disparity.shape[0])
        depth = camera.depth_from_disparity(disparity)
    elif disparity is not None:
        raise ConfigError("give either a depth map or disparity=, not both")
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ConfigError(f"depth must be a 2-D depth map (height, width), got shape "
                          f"{depth.shape}")
    if camera is None:
        camera = StereoCameraModel(width=depth.shape[1], height=depth.shape[0])
    if depth.shape != (camera.height, camera.width):
        raise ConfigError(f"depth must have shape ({camera.height}, {camera.width}) for this "
                          f"camera, got {depth.shape}")
    if confidence is not None:
        confidence = np.asarray(confidence, dtype=np.float32)
        if confidence.shape != depth.shape:
            raise ConfigError(f"confidence must have the depth map's shape {depth.shape}, "
                              f"got {confidence.shape}")
        finite = confidence[np.isfinite(confidence)]
        if finite.size and (finite.min() < 0 or finite.max() > 1):
            raise ConfigError(f"confidence must be in [0, 1], got values in "
                              f"[{finite.min():g}, {finite.max():g}]")
    return depth, confidence, camera


def depth_to_loglik(
    cfg: BVMConfig,
    depth,
    confidence=None,
    camera: StereoCameraModel | None = None,
    *,
    sigma_min: float = 0.02,
    p_empty: float = 0.9,
    view: str = "left",
    return_info: bool = False,
    disparity=None,
):
    """Vision evidence of one depth map on the BVM grid (Figs 2.11, 4.7; eqs 2.18-2.23, 4.4-4.6).

    Every valid pixel is a line of sight ``(theta, phi)`` with a reading (the cell of its
    distance, or "No Detection" beyond ``rho_max``) and ``sigma_rho = sigma_min / lambda``; the
    direct model gives ``log P(Z | [O_C = 1 | 0] C)`` for each of the ``N`` cells along that
    direction, and the values of all pixels are summed per cell (pixels are independent
    sensors; many pixels fall in one direction -- the many-to-one scatter of Fig. 4.7). Cells no
    pixel looks through get 0 in both arrays (no evidence). See the module docstring for how
    readings are formed and :func:`make_depth_to_loglik` for the jitted, tabulated kernel.

    Parameters
    ----------
    cfg : BVMConfig
        The map.
    depth : array_like, shape (H, W), a stereo measurement, or None
        Depth map: the Z coordinate in metres of what each pixel of ``view`` sees, NaN where
        nothing (:mod:`impep.models.camera`). Any object with attributes ``depth`` (or None),
        ``disparity`` (pixels), ``confidence`` and ``camera`` (such as
        ``impep.models.frontends.stereo.StereoMeasurement``) is accepted too: its depth is used, or
        its disparity through the camera when depth is None, and its confidence and camera fill
        the arguments left as None. None with ``disparity=`` uses a disparity map.
    confidence : array_like, shape (H, W), or None
        Per-pixel confidence ``lambda`` in [0, 1] (eq. 2.18); 0 or NaN ignores the pixel, values
        below ``MIN_CONFIDENCE`` count as ``MIN_CONFIDENCE``. None means 1 everywhere.
    camera : StereoCameraModel or None
        Camera of the depth map; None takes the measurement's camera, else
        ``StereoCameraModel(width=W, height=H)``.
    sigma_min : float
        Smallest depth error of the stereo system in metres (eq. 2.18; sec. 4.2.3 takes it from
        the calibration's reprojection error), > 0. The default 0.02 m is the value of
        Fig. 2.15 (top).
    p_empty : float
        ``P_Empty`` of the direct model, in ]0, 1[ (0.9 in Fig. 2.14).
    view : {"left", "right", "cyclopean"}
        View whose pixels the depth map holds.
    return_info : bool
        Also return a :class:`VisionInfo` with the pixel counts.
    disparity : array_like, shape (H, W), or None
        A disparity map of the left image (pixels, Middlebury convention, NaN or <= 0 invalid)
        instead of ``depth``: depth is ``Z = f b / d`` (eq. 4.4) and ``view`` must be "left".

    Returns
    -------
    loglik_occupied, loglik_empty : jax.Array, float32, shape cfg.shape
        Summed ``log P(Z | [O_C = 1] C)`` and ``log P(Z | [O_C = 0] C)``.
    info : VisionInfo
        Only when ``return_info`` is True.

    Raises
    ------
    ConfigError
        If the depth map is not 2-D or does not match the camera, the confidence has another
        shape or values outside [0, 1], or a parameter is out of range.

    Examples
    --------
    >>> import numpy as np
    >>> from impep.models.bvm import BVMConfig
    >>> from impep.models.camera import StereoCameraModel
    >>> cfg = BVMConfig(n_distance=10, rho_min=1.0, rho_max=11.0, d_theta_deg=5, d_phi_deg=5)
    >>> cam = StereoCameraModel(width=64, height=48, focal_px=60.0)
    >>> depth = np.full((48, 64), 3.0); depth[0, 0] = np.nan
    >>> lo, le, info = depth_to_loglik(cfg, depth, camera=cam, view="cyclopean",
    ...                                return_info=True)
    >>> lo.shape, info.n_used, info.n_invalid
    ((10, 72, 36), 3071, 1)
    >>> k, i, j = (int(x) for x in cfg.cell_index(3.0, 0.0, 0.0))
    >>> bool(lo[k, i, j] > le[k, i, j]), bool(lo[k - 3, i, j] < le[k - 3, i, j])
    (True, True)
    """
    depth, confidence, camera = _unpack_inputs(depth, confidence, camera, disparity, view)
    check_range("sigma_min", sigma_min, low=0.0, low_inclusive=False)
    kernel = make_depth_to_loglik(cfg, camera, sigma_min=sigma_min, p_empty=p_empty, view=view,
                                  with_confidence=confidence is not None)
    lo, le, counts = kernel(depth, depth if confidence is None else confidence)
    if not return_info:
        return lo, le
    used, invalid, outside, near, beyond = (int(c) for c in np.asarray(counts))
    info = VisionInfo(n_pixels=int(depth.size), n_used=used, n_invalid=invalid,
                      n_outside=outside, n_too_near=near, n_no_detection=beyond)
    return lo, le, info


def depth_to_loglik_reference(
    cfg: BVMConfig,
    depth,
    confidence=None,
    camera: StereoCameraModel | None = None,
    *,
    sigma_min: float = 0.02,
    p_empty: float = 0.9,
    view: str = "left",
    disparity=None,
):
    """The same evidence as :func:`depth_to_loglik`, computed exactly in float64 NumPy.

    Every pixel's own ``sigma_rho`` is used (no table, no interpolation) and the scatter is
    ``numpy.add.at``. Slow; it is the reference for tests and for ``impep bench sensors``.

    Returns
    -------
    loglik_occupied, loglik_empty : ndarray, float64, shape cfg.shape
    info : VisionInfo
    """
    depth, confidence, camera = _unpack_inputs(depth, confidence, camera, disparity, view)
    check_range("sigma_min", sigma_min, low=0.0, low_inclusive=False)
    p = _check_p_empty(p_empty)
    depth = depth.astype(np.float64)
    if confidence is None:
        conf = np.ones_like(depth)
    else:
        conf = confidence.astype(np.float64)
    valid = np.isfinite(depth) & (depth > 0) & np.isfinite(conf) & (conf > 0)
    u, v = camera.pixel_grid()
    rho, theta, phi = cartesian_to_spherical(
        *camera.points_from_depth(u, v, np.where(valid, depth, 1.0), view)
    )
    reading, direction, use, counts = _classify(cfg, rho, theta, phi, valid)
    sigma = sigma_min / np.clip(conf[use], MIN_CONFIDENCE, 1.0)
    z = reading[use]
    log_pk = _log_gaussian_masses(cfg, sigma, z)
    occupied, empty = _log_direct_from_columns(log_pk, math.log(p), math.log1p(-p),
                                               z == cfg.n_distance)
    n = cfg.n_distance
    lo = np.zeros((cfg.n_theta * cfg.n_phi, n))
    le = np.zeros_like(lo)
    np.add.at(lo, direction[use], occupied)
    np.add.at(le, direction[use], empty)
    shape = cfg.shape
    used, invalid, outside, near, beyond = (int(c) for c in counts)
    info = VisionInfo(n_pixels=int(depth.size), n_used=used, n_invalid=invalid,
                      n_outside=outside, n_too_near=near, n_no_detection=beyond)
    return lo.T.reshape(shape), le.T.reshape(shape), info
