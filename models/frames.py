"""The egocentric frame shared by every impep model (thesis Fig. 2.16 caption, DESIGN sec. 3).

X points to the left, Y up, Z forward (a right-handed frame). Azimuth ``theta = atan2(X, Z)`` is
positive to the left, elevation ``phi = atan2(Y, hypot(X, Z))`` positive upward, distance
``rho = |(X, Y, Z)|``. All angles in radians, distances in metres.

The functions accept NumPy or JAX arrays (or scalars) and return the same kind, so they can be
used inside jitted kernels.

Examples
--------
>>> import numpy as np
>>> rho, theta, phi = cartesian_to_spherical(1.0, 0.0, 1.0)
>>> round(float(rho), 6), round(float(np.degrees(theta)), 6), float(phi)
(1.414214, 45.0, 0.0)
>>> x, y, z = spherical_to_cartesian(rho, theta, phi)
>>> [round(float(v), 6) for v in (x, y, z)]
[1.0, 0.0, 1.0]
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

__all__ = [
    "cartesian_to_spherical",
    "spherical_to_cartesian",
    "wrap_angle",
    "array_namespace",
]


def array_namespace(*values: Any):
    """Return ``jax.numpy`` if any value is a JAX array (or tracer), else ``numpy``.

    JAX is not imported here: a value can only be a JAX array once JAX has been imported, so
    NumPy-only callers never pay JAX's import time.
    """
    jax = sys.modules.get("jax")
    if jax is None:
        return np
    for value in values:
        if isinstance(value, jax.Array):
            return jax.numpy
    return np


def cartesian_to_spherical(x, y, z):
    """Egocentric Cartesian (X left, Y up, Z forward; metres) to (rho, theta, phi).

    Parameters
    ----------
    x, y, z : array_like
        Coordinates in metres.

    Returns
    -------
    rho : array
        Distance from the origin, metres.
    theta : array
        Azimuth ``atan2(X, Z)`` in radians, in ``[-pi, pi]``, positive to the left.
    phi : array
        Elevation ``atan2(Y, hypot(X, Z))`` in radians, in ``[-pi/2, pi/2]``.
    """
    xp = array_namespace(x, y, z)
    x, y, z = xp.asarray(x), xp.asarray(y), xp.asarray(z)
    horizontal = xp.hypot(x, z)
    return xp.sqrt(x * x + y * y + z * z), xp.arctan2(x, z), xp.arctan2(y, horizontal)


def spherical_to_cartesian(rho, theta, phi):
    """(rho, theta, phi) to egocentric Cartesian (X left, Y up, Z forward), the inverse above.

    Parameters
    ----------
    rho : array_like
        Distance, metres.
    theta, phi : array_like
        Azimuth and elevation, radians.

    Returns
    -------
    x, y, z : array
        Coordinates in metres.
    """
    xp = array_namespace(rho, theta, phi)
    rho, theta, phi = xp.asarray(rho), xp.asarray(theta), xp.asarray(phi)
    horizontal = rho * xp.cos(phi)
    return horizontal * xp.sin(theta), rho * xp.sin(phi), horizontal * xp.cos(theta)


def wrap_angle(angle):
    """Wrap angles (radians) into ``]-pi, pi]``."""
    xp = array_namespace(angle)
    angle = xp.asarray(angle)
    wrapped = xp.mod(angle + np.pi, 2 * np.pi) - np.pi
    return xp.where(wrapped == -np.pi, np.pi, wrapped)
