"""Convex solid primitives with analytic ray intervals, shared by the renderer and the occupancy.

Every solid of a virtual room (a box, an ellipsoid (a sphere is one), a capped cylinder) is a
:class:`Primitive` at one instant: a centre, a world-from-local rotation and a size. All three
are one family, written once: in the solid's local frame, the set

``{p : sum_k (q_k p_k)^2 <= 1} and |p_k| <= h_k for k = x, y, z``

with an ellipsoid's ``q = 1 / r`` (no slabs, ``h = inf``); a cylinder's ``q = (1/r, 0, 1/r)``
and ``h = (inf, half_height, inf)``; a box's ``q = 0`` (no quadric) and ``h`` its half-extents.
Because each is convex, a ray ``o + t d`` meets it in one interval ``[t_in, t_out]``, the
intersection of the quadric's interval (roots of ``|q (o + t d)|^2 = 1``) with the slabs'
(``(-+h_k - o_k) / d_k``, the slab method). On the surface, the active constraint (the largest
of ``|q p|`` and ``|p_k| / h_k``, all 1 there) gives the outward normal and the texture
coordinates (in-plane coordinates on a flat face; arc length about the local Y axis and height
on a curved one).

The renderer takes ``t_in`` (the visible surface); the ground-truth occupancy takes the whole
interval. :func:`ray_intervals` and :func:`surface_attributes` are vectorised over (ray,
solid) pairs (NumPy broadcasting), so the renderer and the occupancy share one implementation.

Examples
--------
>>> import numpy as np
>>> ball = Primitive.sphere(centre=(0.0, 0.0, 2.0), radius=0.5)
>>> t_in, t_out = ball.ray_interval(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))
>>> float(t_in[0]), float(t_out[0])
(1.5, 2.5)
>>> bool(ball.contains(np.array([[0.0, 0.4, 2.0]]))[0])
True
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .scene import Material

__all__ = [
    "Primitive",
    "PrimitiveKind",
    "ray_intervals",
    "local_intervals",
    "surface_attributes",
    "local_surface",
    "local_vectors",
    "fast_atan2",
]

PrimitiveKind = Literal["box", "ellipsoid", "cylinder"]
_TINY = 1e-30


def local_vectors(rotation, vector):
    """``R^T v`` on ``(..., 3)`` arrays written out (world vector -> local components)."""
    return [rotation[..., 0, k] * vector[..., 0] + rotation[..., 1, k] * vector[..., 1]
            + rotation[..., 2, k] * vector[..., 2] for k in range(3)]


def fast_atan2(y, x):
    """``atan2(y, x)`` to about 2e-6 rad, from a minimax polynomial of ``atan`` on [0, 1].

    Texture coordinates need no more, and NumPy's float32 ``arctan2`` costs as much as
    twenty multiplications per element.
    """
    xp = np
    ax, ay = xp.abs(x), xp.abs(y)
    big = xp.maximum(ax, ay)
    ratio = xp.minimum(ax, ay) / xp.where(big > 0, big, 1.0)
    r2 = ratio * ratio
    angle = ratio * (0.99997726 + r2 * (-0.33262347 + r2 * (0.19354346 + r2 * (
        -0.11643287 + r2 * (0.05265332 + r2 * -0.01172120)))))
    angle = xp.where(ay > ax, 0.5 * np.pi - angle, angle)
    angle = xp.where(xp.signbit(x), np.pi - angle, angle)  # signed zeros as in atan2
    return xp.where(xp.signbit(y), -angle, angle)


def local_intervals(o, d, quadric, slab):
    """:func:`ray_intervals` in the solids' local frames, on components.

    Parameters
    ----------
    o, d : sequences of three arrays (or scalars)
        Local ray origin and direction components.
    quadric, slab : sequences of three arrays (or scalars)
        Inverse semi-axes and slab half-widths (module docstring).

    Returns
    -------
    t_in, t_out : arrays
        NaN where the line misses.
    """
    xp = np
    # Solve from the ray's point of closest approach to the centre (t = t_c): the quadratic's
    # terms then stay of the solid's size, so float32 loses no precision to cancellation
    # when the camera is metres away from a centimetre-thin solid.
    dd = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    t_c = -(o[0] * d[0] + o[1] * d[1] + o[2] * d[2]) / xp.where(dd > 0, dd, 1.0)
    o = [o[k] + t_c * d[k] for k in range(3)]
    qo = [o[k] * quadric[k] for k in range(3)]
    qd = [d[k] * quadric[k] for k in range(3)]
    a = qd[0] * qd[0] + qd[1] * qd[1] + qd[2] * qd[2]
    b = qo[0] * qd[0] + qo[1] * qd[1] + qo[2] * qd[2]
    c = qo[0] * qo[0] + qo[1] * qo[1] + qo[2] * qo[2] - 1.0
    disc = b * b - a * c
    root = xp.sqrt(xp.maximum(disc, 0.0))
    inverse = 1.0 / xp.where(a > 0, a, 1.0)
    # a == 0: no quadric along this ray; inside everywhere when c <= 0 (e.g. a box's q = 0)
    through = (a > 0) & (disc >= 0)
    everywhere = (a <= 0) & (c <= 0)
    real = np.result_type(b)  # typed constants keep float32 inputs in float32
    far, nan = real.type(np.inf), real.type(np.nan)
    t_in = xp.where(through, (-b - root) * inverse, xp.where(everywhere, -far, nan))
    t_out = xp.where(through, (-b + root) * inverse, xp.where(everywhere, far, nan))
    for k in range(3):
        h = slab[k]
        inverse_d = 1.0 / xp.where(d[k] == 0.0, _TINY, d[k])
        t1 = (-h - o[k]) * inverse_d
        t2 = (h - o[k]) * inverse_d
        t_in = xp.maximum(t_in, xp.minimum(t1, t2))
        t_out = xp.minimum(t_out, xp.maximum(t1, t2))
    miss = ~(t_in <= t_out)
    return xp.where(miss, xp.nan, t_in + t_c), xp.where(miss, xp.nan, t_out + t_c)


def ray_intervals(centre, rotation, quadric, slab, origin, direction):
    """Intervals of ``t`` where rays ``origin + t * direction`` are inside convex solids.

    Vectorised over (ray, solid) pairs (arguments broadcast).

    Parameters
    ----------
    centre : array, (..., 3)
        Solid centres, world metres.
    rotation : array, (..., 3, 3)
        World-from-local rotations.
    quadric : array, (..., 3)
        Inverse semi-axes ``q`` of the quadric (0 drops an axis; all 0: no quadric), 1/m.
    slab : array, (..., 3)
        Slab half-widths ``h`` (inf: no slab), metres.
    origin, direction : array, (..., 3)
        Ray origins (metres) and unit directions (so ``t`` is metres).

    Returns
    -------
    t_in, t_out : arrays
        The interval (may start behind the origin); NaN where the ray's line misses.
    """
    return local_intervals(local_vectors(rotation, origin - centre),
                           local_vectors(rotation, direction),
                           [quadric[..., k] for k in range(3)], [slab[..., k] for k in range(3)])


def local_surface(p, quadric, slab, uv_radius):
    """:func:`surface_attributes` on components: returns ``((nx, ny, nz), u, v)``."""
    xp = np
    q2 = [quadric[k] * quadric[k] for k in range(3)]
    on_quadric = xp.sqrt(p[0] * p[0] * q2[0] + p[1] * p[1] * q2[1] + p[2] * p[2] * q2[2])
    on_slab = [xp.abs(p[k]) / slab[k] for k in range(3)]
    # the active constraint: the largest normalised distance (all equal 1 on the surface)
    best = xp.maximum(on_quadric, xp.maximum(on_slab[0], xp.maximum(on_slab[1], on_slab[2])))
    is_q = on_quadric >= best
    is_x = ~is_q & (on_slab[0] >= best)
    is_y = ~is_q & ~is_x & (on_slab[1] >= best)
    is_z = ~is_q & ~is_x & ~is_y
    gradient = [p[k] * q2[k] for k in range(3)]
    norm = xp.sqrt(gradient[0] * gradient[0] + gradient[1] * gradient[1]
                   + gradient[2] * gradient[2])
    inverse = 1.0 / xp.where(norm > _TINY, norm, 1.0)
    real = np.result_type(norm)  # typed constants keep float32 inputs in float32
    one, zero = real.type(1.0), real.type(0.0)
    normals = tuple(
        xp.where(is_q, gradient[k] * inverse,
                 xp.where(on_face, xp.where(xp.signbit(p[k]), -one, one), zero))
        for k, on_face in enumerate((is_x, is_y, is_z)))
    u = xp.where(is_q, fast_atan2(p[0], p[2]) * uv_radius, xp.where(is_x, p[2], p[0]))
    v = xp.where(is_y, p[2], p[1])
    return normals, u, v


def surface_attributes(quadric, slab, uv_radius, local):
    """Outward normals and texture coordinates of points on solids' surfaces (local frame).

    Parameters
    ----------
    quadric, slab : array, (..., 3)
        As in :func:`ray_intervals`.
    uv_radius : array
        Radius that turns the angle about the local Y axis into arc length on curved faces.
    local : array, (..., 3)
        Surface points in each solid's local frame, metres.

    Returns
    -------
    normals : array, (..., 3)
        Outward unit normals, local frame.
    u, v : arrays
        Surface coordinates in metres: in-plane coordinates on a flat face (a box face, a
        cylinder cap), arc length about the local Y axis and height on a curved one.
    """
    xp = np
    normals, u, v = local_surface([local[..., k] for k in range(3)],
                                  [quadric[..., k] for k in range(3)],
                                  [slab[..., k] for k in range(3)], uv_radius)
    return xp.stack(normals, axis=-1), u, v


@dataclass(frozen=True, eq=False)
class Primitive:
    """One convex solid at one instant.

    Attributes
    ----------
    kind : str
        ``"box"``, ``"ellipsoid"`` or ``"cylinder"``.
    centre : ndarray, shape (3,)
        World position of the centre, metres.
    rotation : ndarray, shape (3, 3)
        World-from-local rotation.
    size : ndarray, shape (3,)
        Box half-extents; ellipsoid semi-axes; cylinder ``(radius, half_height, radius)``.
    material : Material
        Surface appearance.
    label : int
        Which scene object this is part of (0 is the room; see
        :class:`impep.stimuli.vr.world.World`).
    texture_offset : ndarray, shape (2,)
        Offset (metres) of the pattern, so equal materials on different solids differ.
    velocity : ndarray, shape (3,)
        Velocity of the centre, m/s (for motion-aware consumers).
    back_material : Material or None
        For a face-textured head: the material of the back of the head (hair).
    """

    kind: PrimitiveKind
    centre: np.ndarray
    rotation: np.ndarray
    size: np.ndarray
    material: Material = field(default_factory=Material)
    label: int = 1
    texture_offset: np.ndarray = field(default_factory=lambda: np.zeros(2))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    back_material: Material | None = None

    @staticmethod
    def sphere(centre, radius: float, **kwargs) -> Primitive:
        """A sphere (an ellipsoid with equal semi-axes)."""
        return Primitive("ellipsoid", np.asarray(centre, float), np.eye(3),
                         np.full(3, float(radius)), **kwargs)

    @staticmethod
    def box(centre, half_extents, rotation=None, **kwargs) -> Primitive:
        """A box with the given half-extents (metres)."""
        return Primitive("box", np.asarray(centre, float),
                         np.eye(3) if rotation is None else np.asarray(rotation, float),
                         np.asarray(half_extents, float), **kwargs)

    @property
    def quadric(self) -> np.ndarray:
        """Inverse semi-axes of the solid's quadric (module docstring), 1/m."""
        if self.kind == "ellipsoid":
            return 1.0 / self.size
        if self.kind == "cylinder":
            return np.array([1.0 / self.size[0], 0.0, 1.0 / self.size[2]])
        return np.zeros(3)

    @property
    def slab(self) -> np.ndarray:
        """Half-widths of the solid's slabs (inf where none), metres."""
        if self.kind == "box":
            return np.asarray(self.size, dtype=float)
        if self.kind == "cylinder":
            return np.array([np.inf, self.size[1], np.inf])
        return np.full(3, np.inf)

    @property
    def uv_radius(self) -> float:
        """Radius turning the angle about local Y into arc length on the curved surface."""
        return float(self.size[0] if self.kind == "cylinder" else 0.5 * (self.size[0]
                                                                          + self.size[2]))

    @property
    def bounding_radius(self) -> float:
        """Radius of a sphere about :attr:`centre` that holds the solid, metres."""
        if self.kind == "ellipsoid":
            return float(np.max(self.size))
        if self.kind == "cylinder":
            return float(np.hypot(self.size[0], self.size[1]))
        return float(np.linalg.norm(self.size))

    def to_local(self, points: np.ndarray) -> np.ndarray:
        """World points ``(n, 3)`` in the primitive's local frame."""
        return (np.asarray(points, dtype=float) - self.centre) @ self.rotation

    def ray_interval(self, origins: np.ndarray, directions: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Where rays ``origins + t * directions`` are inside the solid.

        Parameters
        ----------
        origins : ndarray, shape (n, 3) or (3,)
            Ray origins, world metres.
        directions : ndarray, shape (n, 3)
            Ray directions (unit vectors, so ``t`` is a distance in metres).

        Returns
        -------
        t_in, t_out : ndarray, shape (n,)
            The interval of ``t`` inside the solid (may start behind the origin); NaN where
            the ray's line misses it.
        """
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            return ray_intervals(self.centre, self.rotation, self.quadric, self.slab,
                                 np.asarray(origins, dtype=float),
                                 np.asarray(directions, dtype=float))

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Boolean mask of the world points ``(n, 3)`` inside (or on) the solid."""
        p = self.to_local(points)
        inside = np.sum((p * self.quadric) ** 2, axis=-1) <= 1.0
        return inside & np.all(np.abs(p) <= self.slab, axis=-1)

    def surface(self, local: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Local normals and texture coordinates of local surface points ``(n, 3)``."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return surface_attributes(self.quadric, self.slab, self.uv_radius,
                                      np.asarray(local, dtype=float))
