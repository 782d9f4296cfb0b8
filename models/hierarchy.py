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

import math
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
    "IOR_UNIT_DEG",
    "UNIFORM",
    "beta_log_density",
    "dominant_level",
    "gaze_from_posterior",
    "gaze_log_posterior",
    "gaze_sequence_loglik",
    "ior_active_distance",
    "ior_distance",
    "ior_map",
    "level_cap_nats",
    "level_log_densities",
    "random_tie_break",
]

#: Default clip of every level: its variable (U, Q or R) is clipped to ``[CLIP, 1 - CLIP]``
#: before its Beta density, so Beta(1, 0.01) stays finite. The clip caps how hard a level can
#: pull (:func:`level_cap_nats`: auditory saliency at 9.07 nats at ``Q = 1``, exploration at
#: 1.02 nats at ``U = 1``, 1.1 nats above ``U = 0``) and, for the inhibition of return, how far
#: its effect reaches (:func:`ior_active_distance`: 19.9 units of :data:`IOR_UNIT_DEG`).
#: Per level it is :attr:`HierarchyParams.clip`. The thesis gives no value; it says only that
#: ``R_C`` ranges "from 1 to values close to 0" (sec. 5.3.3).
CLIP = 1e-6

#: The unit of ``d_IoR`` (eq. 5.4), degrees of arc between two gaze directions: one azimuth
#: cell of the thesis's map (sec. 5.3.4: N = 10, ``Delta theta = 1 deg``, ``Delta phi = 2 deg``),
#: so that ``R_C`` halves with every degree away from the previous fixation whatever the
#: map's resolution.
IOR_UNIT_DEG = 1.0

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
    clip : mapping of str to float
        Per-level clip ``eps`` in ]0, 0.5[: the level's variable is clipped to
        ``[eps, 1 - eps]`` before its Beta density, which caps the level's pull
        (:meth:`cap_nats`) and, for ``"ior"``, the reach of the inhibition
        (:func:`ior_active_distance`). Levels not named use :data:`CLIP` (1e-6, the
        thesis-faithful default that every session of sec. 5.4 runs with). Static: part of the
        pytree's structure, not a fitted leaf.

    Examples
    --------
    >>> p = HierarchyParams()
    >>> p.saliency["auditory"]
    Beta(alpha=1.0, beta=0.01)
    >>> p.switch_off("exploration").exploration.is_uniform
    True
    >>> sorted(p.with_saliency("colour", 1.0, 0.5).saliency)
    ['auditory', 'colour', 'face', 'optical_flow']
    >>> round(p.cap_nats("auditory"), 2), round(p.cap_nats("exploration"), 2)
    (9.07, 1.02)
    >>> p.with_clip(ior=1e-3).clip_of("ior"), p.clip_of("ior")
    (0.001, 1e-06)
    """

    exploration: Beta = field(default_factory=lambda: Beta(1.0, 0.92))
    saliency: Mapping[str, Beta] = field(default_factory=_baseline_saliency)
    ior: Beta = field(default_factory=lambda: Beta(0.8, 1.0))
    clip: Mapping[str, float] = field(default_factory=dict)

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
        clips = {}
        for name, value in dict(self.clip).items():
            if name not in self.levels:
                raise ConfigError(f"clip names an unknown level {name!r}; known: "
                                  f"{list(self.levels)}")
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise ConfigError(f"clip[{name!r}] must be a number in ]0, 0.5[, got "
                                  f"{value!r}") from None
            if not 0.0 < value < 0.5:
                raise ConfigError(f"clip[{name!r}] must be in ]0, 0.5[, got {value!r}")
            if value != CLIP:
                clips[name] = value
        object.__setattr__(self, "clip", types.MappingProxyType(dict(sorted(clips.items()))))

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

    def clip_of(self, name: str) -> float:
        """The clip of level ``name`` (:attr:`clip`, else :data:`CLIP`)."""
        self.level(name)  # validates the name
        return float(self.clip.get(name, CLIP))

    def with_clip(self, **clips: float) -> HierarchyParams:
        """A copy with the clips of the named levels set (``with_clip(ior=1e-3)``)."""
        return HierarchyParams(**{**self._fields(), "clip": {**self.clip, **clips}})

    def cap_nats(self, name: str) -> float:
        """The most level ``name`` can add to one cell's log-posterior, nats (its cap).

        The largest Beta log-density over ``[clip, 1 - clip]``: a density that diverges at 0
        or 1 (``alpha < 1`` or ``beta < 1``) is capped there by the clip. For the Fig. 5.7
        baseline: auditory 9.07 nats at ``Q = 1``, face 5.01, optical flow 1.91, exploration
        1.02 at ``U = 1`` (1.1 above ``U = 0``), inhibition of return 2.54 at ``R = clip``.
        """
        return level_cap_nats(self.level(name), self.clip_of(name))

    def replace_level(self, name: str, value: Beta) -> HierarchyParams:
        """A copy with level ``name`` set to ``value`` (parameters can change between steps)."""
        self.level(name)  # validates the name
        if name in ("exploration", "ior"):
            return HierarchyParams(**{**self._fields(), name: value})
        return HierarchyParams(self.exploration, {**self.saliency, name: value}, self.ior,
                               self.clip)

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
                               self.ior, self.clip)

    @staticmethod
    def preset(name: str) -> HierarchyParams:
        """Parameters of one of the five sessions of sec. 5.4 (names in :data:`PRESETS`)."""
        return _preset(name)

    def _fields(self) -> dict[str, Any]:
        return {"exploration": self.exploration, "saliency": self.saliency, "ior": self.ior,
                "clip": self.clip}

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
        return ((self.exploration, self.ior, *(self.saliency[n] for n in names)),
                (names, tuple(self.clip.items())))

    @classmethod
    def tree_unflatten(cls, aux, children):
        names, clips = aux
        obj = object.__new__(cls)
        object.__setattr__(obj, "exploration", children[0])
        object.__setattr__(obj, "ior", children[1])
        object.__setattr__(obj, "saliency",
                           types.MappingProxyType(dict(zip(names, children[2:], strict=True))))
        object.__setattr__(obj, "clip", types.MappingProxyType(dict(clips)))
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
def beta_log_density(x, dist: Beta, clip: float = CLIP):
    """Log-density of ``Beta(alpha, beta)`` at ``x`` clipped to ``[clip, 1 - clip]``.

    ``(alpha - 1) log x + (beta - 1) log(1 - x) - log B(alpha, beta)``; exactly 0 for the
    uniform Beta(1, 1). ``x`` and ``1 - x`` are clipped separately, so that ``1 - x`` near 1 keeps
    its float32 precision (``1 - 1e-6`` itself is not representable in float32).

    Examples
    --------
    >>> round(float(beta_log_density(1.0, Beta(1.0, 0.01))), 3)   # 0.99 ln 1e6 - ln 100
    9.072
    """
    x = jnp.asarray(x, dtype=jnp.float32)
    log_x = jnp.log(jnp.clip(x, clip, 1.0 - clip))
    log_1mx = jnp.log(jnp.clip(1.0 - x, clip, 1.0 - clip))
    a = jnp.asarray(dist.alpha, dtype=jnp.float32)
    b = jnp.asarray(dist.beta, dtype=jnp.float32)
    uniform = (a == 1.0) & (b == 1.0)
    log_norm = jnp.where(uniform, 0.0, betaln(a, b))  # float32 betaln(1, 1) is 1e-6, not 0
    return (a - 1.0) * log_x + (b - 1.0) * log_1mx - log_norm


def level_cap_nats(dist: Beta, clip: float = CLIP) -> float:
    """The largest log-density of ``dist`` over ``[clip, 1 - clip]``, nats (a level's cap).

    Computed in float64 at both clipped ends and, for ``alpha, beta > 1``, at the mode.
    Exactly 0 for the uniform Beta(1, 1).

    Examples
    --------
    >>> round(level_cap_nats(Beta(1.0, 0.01)), 2), round(level_cap_nats(Beta(0.8, 1.0)), 2)
    (9.07, 2.54)
    """
    a, b = float(dist.alpha), float(dist.beta)
    if a == 1.0 and b == 1.0:
        return 0.0
    log_norm = math.lgamma(a) + math.lgamma(b) - math.lgamma(a + b)
    points = [clip, 1.0 - clip]
    if a > 1.0 and b > 1.0:
        points.append((a - 1.0) / (a + b - 2.0))
    values = [(a - 1.0) * math.log(x) + (b - 1.0) * math.log1p(-x) - log_norm for x in points]
    return float(max(values))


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
    out = {"exploration": beta_log_density(U, params.exploration, params.clip_of("exploration"))}
    for name in params.saliency:
        if name in Q:
            out[name] = beta_log_density(Q[name], params.saliency[name], params.clip_of(name))
    out["ior"] = beta_log_density(R, params.ior, params.clip_of("ior"))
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
        The sum of the Beta log-densities of ``U_C``, each ``Q_C^i`` and ``R_C``, each value
        clipped to its level's ``[clip, 1 - clip]`` (:attr:`HierarchyParams.clip`, default
        1e-6).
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
def ior_distance(cfg: BVMConfig, previous_gaze, unit_deg: float = IOR_UNIT_DEG) -> np.ndarray:
    """Distance ``d_IoR`` from the direction of ``previous_gaze`` to every cell (eq. 5.4).

    The thesis defines ``d_IoR`` as "the distance in Y between ``G^{t-1}`` and each ``C``"
    (sec. 5.3.3) without a metric. Read here as the **great-circle angle between the cells'
    centre directions**, in units of ``unit_deg`` (:data:`IOR_UNIT_DEG`, 1 degree):

    * a gaze is a direction: the head turns to "the angles that bisect" the chosen cell
      (sec. 4.1, step 3) and cannot fixate a distance, so every distance cell of one
      direction gets the same ``d_IoR`` (the log-distance index is not a length);
    * one metric for both angles: a cell-index distance would count a 2-degree elevation
      step as one 1-degree azimuth step, and an azimuth step near the poles as a whole one;
    * the angle is the shorter way round (on a partial map, the arc between the directions).

    Parameters
    ----------
    cfg : BVMConfig
        Map geometry.
    previous_gaze : tuple of int
        The previous fixation cell ``(k, i, j)``.
    unit_deg : float
        Degrees of arc per unit of ``d_IoR``, > 0.

    Returns
    -------
    ndarray, float32, ``cfg.shape``

    Examples
    --------
    >>> cfg = BVMConfig(n_distance=2, rho_min=1.0, rho_max=3.0, d_theta_deg=10, d_phi_deg=10)
    >>> d = ior_distance(cfg, (0, 18, 9))     # the cell whose centre is (5, 5) degrees
    >>> float(d[1, 18, 9]), round(float(d[0, 19, 9]), 3), round(float(d[0, 18, 10]), 3)
    (0.0, 9.962, 10.0)
    """
    k0, i0, j0 = (int(v) for v in previous_gaze)
    for name, index, size in (("k", k0, cfg.n_distance), ("i", i0, cfg.n_theta),
                              ("j", j0, cfg.n_phi)):
        if not 0 <= index < size:
            raise ConfigError(f"previous_gaze {name} must be in [0, {size - 1}], got {index}")
    if not (isinstance(unit_deg, int | float) and math.isfinite(unit_deg) and unit_deg > 0):
        raise ConfigError(f"unit_deg must be a finite number > 0, got {unit_deg!r}")
    theta = cfg.theta_min + (np.arange(cfg.n_theta) + 0.5) * cfg.d_theta
    phi = cfg.phi_min + (np.arange(cfg.n_phi) + 0.5) * cfg.d_phi
    # the haversine form: accurate at small angles, where the IoR matters most
    half = (np.sin((phi[None, :] - phi[j0]) / 2.0) ** 2
            + np.cos(phi[None, :]) * np.cos(phi[j0]) * np.sin((theta[:, None] - theta[i0]) / 2.0)
            ** 2)
    angle = 2.0 * np.arcsin(np.sqrt(np.clip(half, 0.0, 1.0)))
    d = np.degrees(angle) / float(unit_deg)
    return np.broadcast_to(d[None], cfg.shape).astype(np.float32)


def ior_active_distance(clip: float = CLIP, unit_deg: float = IOR_UNIT_DEG) -> float:
    """How far the inhibition of return reaches, degrees of arc: ``unit_deg * log2(1 / clip)``.

    ``R_C = (1/2)^d_IoR`` falls to the level's clip at ``d_IoR = log2(1 / clip)``; beyond it
    every cell has ``R_C = clip`` and the same IoR log-density, so the IoR no longer tells
    them apart. A direction is *inhibited* (its IoR active) while it lies nearer than this to
    the previous fixation: 19.93 degrees for the default clip of 1e-6 and unit of 1 degree.

    Examples
    --------
    >>> round(ior_active_distance(), 2)
    19.93
    """
    return float(unit_deg) * math.log2(1.0 / float(clip))


def ior_map(cfg: BVMConfig, previous_gaze, unit_deg: float = IOR_UNIT_DEG) -> np.ndarray:
    """Inhibition of return ``R_C = (1/2)^d_IoR`` (eq. 5.4).

    Parameters
    ----------
    cfg : BVMConfig
        Map geometry.
    previous_gaze : tuple of int or None
        The previous fixation cell ``(k, i, j)``; ``None`` before the first fixation, when every
        cell gets ``R_C = 1`` (a constant factor: nothing is inhibited).
    unit_deg : float
        Degrees of arc per unit of ``d_IoR`` (:func:`ior_distance`).

    Returns
    -------
    ndarray, float32, ``cfg.shape``
        1 in the direction of the previous fixation, halving with every ``unit_deg`` of arc
        away from it (:func:`ior_distance`).
    """
    if previous_gaze is None:
        return np.ones(cfg.shape, dtype=np.float32)
    return np.power(np.float32(0.5), ior_distance(cfg, previous_gaze, unit_deg)).astype(
        np.float32)


def random_tie_break(key, log_posterior, tied):
    """A uniformly random cell among the ``tied`` ones, and the next key (jit-friendly).

    The hierarchy's argmax (sec. 5.3.4, computed like Fig. 4.8(b)'s exploration argmax with
    CUDA atomic operations) does not say which of several equal maxima wins; the thesis
    reports that with the inhibition of return alone -- where most of the reachable field
    ties -- the head redirected its gaze "to random directions" (sec. 5.4, session 5). So the
    tie is broken uniformly at random, from an explicit PRNG key.

    Parameters
    ----------
    key : jax.Array
        PRNG key (``jax.random.key``); split here, the unused half is returned.
    log_posterior : array
        Only its shape is used.
    tied : bool array of the same shape
        The cells that share the maximum (at least one True).

    Returns
    -------
    flat : int32 scalar
        C-order index of the chosen cell.
    key : jax.Array
        The key to use next.
    """
    key, sub = jax.random.split(key)
    draw = jax.random.uniform(sub, jnp.shape(log_posterior))
    return jnp.argmax(jnp.where(tied, draw, -1.0).reshape(-1)), key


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
