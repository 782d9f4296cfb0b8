"""The Bayesian hierarchy of active visuoauditory perception (thesis ch. 5, eqs 5.1-5.5).

Three nested decision models infer the next fixation ``G^t`` over every cell ``C`` of the BVM:

* ``pi_A`` (eq. 5.1): entropy-based active exploration, a Beta likelihood on ``U_C`` (eq. 4.3);
* ``pi_B`` (eq. 5.2): ``pi_A`` times a Beta likelihood on each saliency property ``Q_C^i``
  (auditory saliency, face detection, optical-flow magnitude, or any property added by name);
* ``pi_C`` (eqs 5.3-5.4): ``pi_B`` times a Beta likelihood on the inhibition of return
  ``R_C = (1/2)^d_IoR``.

With the uniform distributions of ``[G^t != C]`` factored out, the log-posterior of a fixation at
``C`` is the sum of the Beta log-densities of ``U_C``, every ``Q_C^i`` and ``R_C`` (eq. 5.5); its
argmax is the gaze. Parameters are a JAX pytree, so they can change between steps (top-down
adaptivity), be switched off (a Beta(1, 1) density is uniform: log-density 0 everywhere) and be
fitted by gradient or MCMC through :func:`gaze_sequence_loglik`.

Examples
--------
>>> import numpy as np
>>> from impep.models.bvm import BVMConfig
>>> cfg = BVMConfig(n_distance=2, rho_min=1.0, rho_max=3.0, d_theta_deg=90, d_phi_deg=90)
>>> U = np.zeros(cfg.shape); U[1, 2, 0] = 1.0
>>> R = ior_map(cfg, None)
>>> log_post = gaze_log_posterior(HierarchyParams(), U, {}, R)
>>> cell, (theta, phi) = gaze_from_posterior(cfg, log_post)
>>> cell, round(float(np.degrees(theta))), round(float(np.degrees(phi)))
((1, 2, 0), 45, -45)
"""

from __future__ import annotations

import types
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import betaln, logsumexp

from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError

__all__ = [
    "Beta",
    "HierarchyParams",
    "PRESETS",
    "CLIP",
    "UNIFORM",
    "beta_log_density",
    "dominant_level",
    "gaze_from_posterior",
    "gaze_log_posterior",
    "gaze_sequence_loglik",
    "ior_distance",
    "ior_map",
    "level_log_densities",
]

#: Values of U, Q and R are clipped to ``[CLIP, 1 - CLIP]`` so Beta(1, 0.01) stays finite.
CLIP = 1e-6

#: Built-in saliency properties of sec. 5.3 and their Fig. 5.7 baseline parameters.
_BASELINE_SALIENCY = {"auditory": (1.0, 0.01), "face": (1.0, 0.6), "optical_flow": (1.0, 0.85)}


def _is_concrete(value: Any) -> bool:
    return not isinstance(value, jax.core.Tracer)


@jax.tree_util.register_pytree_node_class
@dataclass(frozen=True)
class Beta:
    """Parameters of a Beta distribution on [0, 1].

    Parameters
    ----------
    alpha, beta : float
        Shape parameters, > 0. ``Beta(1, 1)`` is uniform: the level is switched off.
    """

    alpha: Any = 1.0
    beta: Any = 1.0

    def __post_init__(self) -> None:
        for name in ("alpha", "beta"):
            value = getattr(self, name)
            if _is_concrete(value) and np.ndim(value) == 0:
                if not np.isfinite(float(value)) or float(value) <= 0:
                    raise ConfigError(f"Beta {name} must be a finite number > 0, got {value!r}")

    @property
    def is_uniform(self) -> bool:
        """True when this is Beta(1, 1) (the level contributes nothing)."""
        return bool(np.all(np.asarray(self.alpha) == 1.0) and np.all(np.asarray(self.beta) == 1.0))

    def tree_flatten(self):
        return (self.alpha, self.beta), None

    @classmethod
    def tree_unflatten(cls, aux, children):
        obj = object.__new__(cls)
        object.__setattr__(obj, "alpha", children[0])
        object.__setattr__(obj, "beta", children[1])
        return obj


#: The uniform distribution, used to switch a level off.
UNIFORM = Beta(1.0, 1.0)


def _baseline_saliency() -> Mapping[str, Beta]:
    return {name: Beta(a, b) for name, (a, b) in _BASELINE_SALIENCY.items()}


@jax.tree_util.register_pytree_node_class
@dataclass(frozen=True)
class HierarchyParams:
    """Beta parameters of every level of the hierarchy (Figs 5.3-5.5, baseline of Fig. 5.7).

    Parameters
    ----------
    exploration : Beta
        Likelihood of the uncertainty-based interest ``U_C`` given a fixation (``pi_A``);
        baseline ``Beta(1, 0.92)``.
    saliency : mapping of str to Beta
        One likelihood per saliency property ``Q_C^i`` (``pi_B``); baseline auditory
        ``Beta(1, 0.01)``, face ``Beta(1, 0.6)``, optical flow ``Beta(1, 0.85)``. Further
        properties can be added by name (scalability).
    ior : Beta
        Likelihood of the inhibition of return ``R_C`` (``pi_C``); baseline ``Beta(0.8, 1)``.

    Examples
    --------
    >>> p = HierarchyParams()
    >>> p.saliency["auditory"]
    Beta(alpha=1.0, beta=0.01)
    >>> p.switch_off("exploration").exploration.is_uniform
    True
    >>> sorted(p.with_saliency("colour", 1.0, 0.5).saliency)
    ['auditory', 'colour', 'face', 'optical_flow']
    """

    exploration: Beta = field(default_factory=lambda: Beta(1.0, 0.92))
    saliency: Mapping[str, Beta] = field(default_factory=_baseline_saliency)
    ior: Beta = field(default_factory=lambda: Beta(0.8, 1.0))

    def __post_init__(self) -> None:
        for name in ("exploration", "ior"):
            if not isinstance(getattr(self, name), Beta):
                raise ConfigError(f"{name} must be a Beta(alpha, beta), got "
                                  f"{getattr(self, name)!r}")
        items = dict(self.saliency)
        for name, value in items.items():
            if not isinstance(name, str) or not name or name in ("exploration", "ior"):
                raise ConfigError(f"saliency property names must be non-empty strings other "
                                  f"than 'exploration'/'ior', got {name!r}")
            if not isinstance(value, Beta):
                raise ConfigError(f"saliency[{name!r}] must be a Beta(alpha, beta), got {value!r}")
        object.__setattr__(self, "saliency", types.MappingProxyType(dict(sorted(items.items()))))

    # ------------------------------------------------------------------------------ levels
    @property
    def levels(self) -> tuple[str, ...]:
        """Level names: ``"exploration"``, each saliency property, ``"ior"``."""
        return ("exploration", *self.saliency, "ior")

    def level(self, name: str) -> Beta:
        """The Beta parameters of level ``name``."""
        if name == "exploration":
            return self.exploration
        if name == "ior":
            return self.ior
        if name in self.saliency:
            return self.saliency[name]
        raise ConfigError(f"unknown hierarchy level {name!r}; known: {list(self.levels)}")

    def replace_level(self, name: str, value: Beta) -> HierarchyParams:
        """A copy with level ``name`` set to ``value`` (parameters can change between steps)."""
        self.level(name)  # validates the name
        if name in ("exploration", "ior"):
            return HierarchyParams(**{**self._fields(), name: value})
        return HierarchyParams(self.exploration, {**self.saliency, name: value}, self.ior)

    def switch_off(self, *names: str) -> HierarchyParams:
        """A copy with the named levels replaced by the uniform distribution."""
        params = self
        for name in names:
            params = params.replace_level(name, UNIFORM)
        return params

    def only(self, *names: str) -> HierarchyParams:
        """A copy with every level but the named ones switched off."""
        for name in names:
            self.level(name)
        return self.switch_off(*(n for n in self.levels if n not in names))

    def with_saliency(self, name: str, alpha: float, beta: float) -> HierarchyParams:
        """A copy with saliency property ``name`` added or replaced (scalability)."""
        return HierarchyParams(self.exploration, {**self.saliency, name: Beta(alpha, beta)},
                               self.ior)

    @staticmethod
    def preset(name: str) -> HierarchyParams:
        """Parameters of one of the five sessions of sec. 5.4 (names in :data:`PRESETS`)."""
        return _preset(name)

    def _fields(self) -> dict[str, Any]:
        return {"exploration": self.exploration, "saliency": self.saliency, "ior": self.ior}

    # ------------------------------------------------------------------ vector form (fits)
    def to_vector(self, levels: tuple[str, ...] | None = None) -> np.ndarray:
        """``[alpha_1, beta_1, alpha_2, beta_2, ...]`` of ``levels`` (all levels by default)."""
        levels = self.levels if levels is None else levels
        return np.array([v for name in levels for v in (self.level(name).alpha,
                                                        self.level(name).beta)], dtype=float)

    def from_vector(self, vector, levels: tuple[str, ...] | None = None) -> HierarchyParams:
        """A copy with ``levels`` set from ``[alpha_1, beta_1, ...]`` (works on JAX arrays)."""
        levels = self.levels if levels is None else levels
        if len(vector) != 2 * len(levels):
            raise ConfigError(f"vector must have 2 * {len(levels)} = {2 * len(levels)} entries "
                              f"for levels {list(levels)}, got {len(vector)}")
        params = self
        for n, name in enumerate(levels):
            params = params.replace_level(name, Beta(vector[2 * n], vector[2 * n + 1]))
        return params

    # ---------------------------------------------------------------------------- pytree
    def tree_flatten(self):
        names = tuple(self.saliency)
        return (self.exploration, self.ior, *(self.saliency[n] for n in names)), names

    @classmethod
    def tree_unflatten(cls, names, children):
        obj = object.__new__(cls)
        object.__setattr__(obj, "exploration", children[0])
        object.__setattr__(obj, "ior", children[1])
        object.__setattr__(obj, "saliency",
                           types.MappingProxyType(dict(zip(names, children[2:], strict=True))))
        return obj


def _preset(name: str) -> HierarchyParams:
    base = HierarchyParams()
    if name == "baseline":  # session 1
        return base
    if name == "swapped":  # session 2: auditory and face priorities exchanged
        return base.replace_level("auditory", base.saliency["face"]).replace_level(
            "face", base.saliency["auditory"])
    if name == "exploration-only":  # session 3
        return base.only("exploration")
    if name == "optical-flow-only":  # session 4
        return base.only("optical_flow")
    if name == "ior-only":  # session 5
        return base.only("ior")
    raise ConfigError(f"unknown hierarchy preset {name!r}; known: {sorted(PRESETS)}")


#: Parameter sets of the five experimental sessions of sec. 5.4.
PRESETS: tuple[str, ...] = ("baseline", "swapped", "exploration-only", "optical-flow-only",
                            "ior-only")


# ------------------------------------------------------------------------------ densities
def beta_log_density(x, dist: Beta):
    """Log-density of ``Beta(alpha, beta)`` at ``x`` clipped to ``[CLIP, 1 - CLIP]``.

    ``(alpha - 1) log x + (beta - 1) log(1 - x) - log B(alpha, beta)``; exactly 0 for the
    uniform Beta(1, 1). ``x`` and ``1 - x`` are clipped separately, so that ``1 - x`` near 1 keeps
    its float32 precision (``1 - 1e-6`` itself is not representable in float32).
    """
    x = jnp.asarray(x, dtype=jnp.float32)
    log_x = jnp.log(jnp.clip(x, CLIP, 1.0 - CLIP))
    log_1mx = jnp.log(jnp.clip(1.0 - x, CLIP, 1.0 - CLIP))
    a = jnp.asarray(dist.alpha, dtype=jnp.float32)
    b = jnp.asarray(dist.beta, dtype=jnp.float32)
    uniform = (a == 1.0) & (b == 1.0)
    log_norm = jnp.where(uniform, 0.0, betaln(a, b))  # float32 betaln(1, 1) is 1e-6, not 0
    return (a - 1.0) * log_x + (b - 1.0) * log_1mx - log_norm


def _check_maps(params: HierarchyParams, U, Q: Mapping[str, Any], R) -> None:
    unknown = [name for name in Q if name not in params.saliency]
    if unknown:
        raise ConfigError(
            f"saliency maps {unknown} have no parameters; known properties: "
            f"{list(params.saliency)} (add one with HierarchyParams.with_saliency)"
        )
    shape = np.shape(U)
    for name, value in (("R", R), *((f"Q[{n!r}]", q) for n, q in Q.items())):
        if np.shape(value) != shape:
            raise ConfigError(f"{name} must have the shape of U {shape}, got {np.shape(value)}")


@jax.jit
def _level_log_densities(params: HierarchyParams, U, Q: Mapping[str, Any], R):
    out = {"exploration": beta_log_density(U, params.exploration)}
    for name in params.saliency:
        if name in Q:
            out[name] = beta_log_density(Q[name], params.saliency[name])
    out["ior"] = beta_log_density(R, params.ior)
    return out


def level_log_densities(params: HierarchyParams, U, Q: Mapping[str, Any], R) -> dict[str, Any]:
    """Per-level Beta log-densities of eq. 5.5, one array per level present.

    A saliency property with parameters but no map in ``Q`` contributes nothing (no measurement).

    Raises
    ------
    ConfigError
        If a map in ``Q`` has no parameters or a map's shape differs from ``U``'s.
    """
    _check_maps(params, U, Q, R)
    return _level_log_densities(params, U, dict(Q), R)


@jax.jit
def _gaze_log_posterior(params: HierarchyParams, U, Q, R):
    levels = _level_log_densities(params, U, Q, R)
    total = levels["exploration"]
    for name, value in levels.items():
        if name != "exploration":
            total = total + value
    return total


def gaze_log_posterior(params: HierarchyParams, U, Q: Mapping[str, Any], R):
    """``log P([G^t = C] | ...)`` for every cell, up to a constant (eq. 5.5).

    Parameters
    ----------
    params : HierarchyParams
        Beta parameters of every level (``HierarchyParams()`` is the Fig. 5.7 baseline).
    U : array, shape ``cfg.shape``
        Uncertainty-based interest ``U_C`` in [0, 1] (eq. 4.3).
    Q : mapping of str to array
        Saliency maps ``Q_C^i`` in [0, 1] by property name (``"auditory"``, ``"face"``,
        ``"optical_flow"``, ...).
    R : array
        Inhibition of return ``R_C`` in [0, 1] (eq. 5.4, :func:`ior_map`).

    Returns
    -------
    jax.Array, float32, shape of ``U``
        The sum of the Beta log-densities of ``U_C``, each ``Q_C^i`` and ``R_C``, values clipped
        to ``[1e-6, 1 - 1e-6]``.
    """
    _check_maps(params, U, Q, R)
    return _gaze_log_posterior(params, U, dict(Q), R)


def gaze_from_posterior(cfg: BVMConfig, log_posterior):
    """The argmax cell of a gaze posterior and its bisecting angles (sec. 4.1 step 3).

    Returns
    -------
    cell : tuple of int
        ``(k, i, j)``; ties go to the first cell in C order.
    angles : tuple of float
        ``(theta, phi)`` in radians, the centre direction of that cell.
    """
    if tuple(np.shape(log_posterior)) != cfg.shape:
        raise ConfigError(f"log_posterior must have shape {cfg.shape}, got "
                          f"{np.shape(log_posterior)}")
    flat = int(jnp.argmax(jnp.ravel(jnp.asarray(log_posterior))))
    cell = tuple(int(v) for v in np.unravel_index(flat, cfg.shape))
    _, theta, phi = cfg.cell_center(*cell)
    return cell, (float(theta), float(phi))


# ----------------------------------------------------------------------- inhibition of return
def ior_distance(cfg: BVMConfig, previous_gaze) -> np.ndarray:
    """Distance ``d_IoR`` in log-spherical index space from ``previous_gaze`` to every cell.

    The distance is Euclidean over the three cell indices ``(k, i, j)`` in units of one cell:
    ``sqrt(dk^2 + di^2 + dj^2)``, with ``di`` the shorter way round on a 360-degree map. A unit
    step in any index is one step of the partition of eq. 2.10 (one log-distance partition,
    ``d_theta`` or ``d_phi``), which is the natural metric of the space Y in which ``G`` lives.

    Parameters
    ----------
    cfg : BVMConfig
        Map geometry.
    previous_gaze : tuple of int
        The previous fixation cell ``(k, i, j)``.

    Returns
    -------
    ndarray, float32, ``cfg.shape``
    """
    k0, i0, j0 = (int(v) for v in previous_gaze)
    for name, index, size in (("k", k0, cfg.n_distance), ("i", i0, cfg.n_theta),
                              ("j", j0, cfg.n_phi)):
        if not 0 <= index < size:
            raise ConfigError(f"previous_gaze {name} must be in [0, {size - 1}], got {index}")
    dk = np.abs(np.arange(cfg.n_distance) - k0)
    di = np.abs(np.arange(cfg.n_theta) - i0)
    if cfg.wraps_azimuth:
        di = np.minimum(di, cfg.n_theta - di)
    dj = np.abs(np.arange(cfg.n_phi) - j0)
    d2 = dk[:, None, None] ** 2 + di[None, :, None] ** 2 + dj[None, None, :] ** 2
    return np.sqrt(d2).astype(np.float32)


def ior_map(cfg: BVMConfig, previous_gaze) -> np.ndarray:
    """Inhibition of return ``R_C = (1/2)^d_IoR`` (eq. 5.4).

    Parameters
    ----------
    cfg : BVMConfig
        Map geometry.
    previous_gaze : tuple of int or None
        The previous fixation cell ``(k, i, j)``; ``None`` before the first fixation, when every
        cell gets ``R_C = 1`` (a constant factor: nothing is inhibited).

    Returns
    -------
    ndarray, float32, ``cfg.shape``
        1 at the previous fixation, halving with every cell of distance (:func:`ior_distance`).
    """
    if previous_gaze is None:
        return np.ones(cfg.shape, dtype=np.float32)
    return np.power(np.float32(0.5), ior_distance(cfg, previous_gaze)).astype(np.float32)


# ------------------------------------------------------------------------ fitting and logging
def dominant_level(params: HierarchyParams, U, Q: Mapping[str, Any], R, cell) -> str:
    """The level that pulled the gaze to ``cell`` the most.

    For each level, the advantage of ``cell`` is its log-density there minus that level's
    log-density averaged over all cells; the level with the largest advantage dominated the
    decision (Fig. 5.10's annotation of which behaviour drove each fixation). Switched-off
    levels have zero advantage everywhere.
    """
    levels = level_log_densities(params, U, Q, R)
    index = tuple(int(v) for v in cell)
    advantage = {name: float(value[index] - jnp.mean(value)) for name, value in levels.items()}
    return max(advantage, key=lambda name: advantage[name])


@partial(jax.jit, static_argnames=())
def _sequence_loglik(params: HierarchyParams, U_seq, Q_seq, R_seq, flat_cells):
    def one(U, Q, R, cell):
        log_post = _gaze_log_posterior(params, U, Q, R).ravel()
        return log_post[cell] - logsumexp(log_post)

    return jnp.sum(jax.vmap(one)(U_seq, Q_seq, R_seq, flat_cells))


def gaze_sequence_loglik(params: HierarchyParams, U_seq, Q_seq: Mapping[str, Any], R_seq,
                         observed_cells):
    """Log-likelihood of an observed sequence of fixation cells under the hierarchy.

    At each time ``t`` the normalised posterior over cells is the softmax of
    :func:`gaze_log_posterior`; the result is ``sum_t log softmax(log_post_t)[c_t]``.
    Differentiable in the parameters (``jax.grad`` over the ``Beta`` leaves) and vectorised
    over time.

    Parameters
    ----------
    params : HierarchyParams
        Parameters (leaves may be JAX arrays or tracers).
    U_seq, R_seq : array, shape ``(T, *grid)``
        ``U`` and ``R`` at each fixation.
    Q_seq : mapping of str to array ``(T, *grid)``
        Saliency maps at each fixation.
    observed_cells : int array, shape ``(T, 3)`` or ``(T,)``
        Fixated cells as ``(k, i, j)`` rows or flat C-order indices.

    Returns
    -------
    jax.Array
        Scalar log-likelihood (natural log).
    """
    U_seq = jnp.asarray(U_seq)
    if U_seq.ndim < 2:
        raise ConfigError(f"U_seq must have shape (T, *grid), got {U_seq.shape}")
    grid = U_seq.shape[1:]
    cells = np.asarray(observed_cells)
    if cells.ndim == 2:
        if cells.shape[1] != len(grid):
            raise ConfigError(f"observed_cells rows must have {len(grid)} indices, "
                              f"got shape {cells.shape}")
        for axis, size in enumerate(grid):
            if np.any((cells[:, axis] < 0) | (cells[:, axis] >= size)):
                raise ConfigError(f"observed_cells index {axis} must be in [0, {size - 1}]")
        cells = np.ravel_multi_index(tuple(cells.T), grid)
    elif cells.ndim != 1 or np.any((cells < 0) | (cells >= int(np.prod(grid)))):
        raise ConfigError("observed_cells must be (T, 3) cell indices or (T,) flat indices "
                          "inside the grid")
    if cells.shape[0] != U_seq.shape[0]:
        raise ConfigError(f"observed_cells has {cells.shape[0]} fixations but U_seq has "
                          f"{U_seq.shape[0]} time steps")
    _check_maps(params, U_seq, Q_seq, R_seq)
    return _sequence_loglik(params, U_seq, dict(Q_seq), jnp.asarray(R_seq),
                            jnp.asarray(cells, dtype=jnp.int32))
