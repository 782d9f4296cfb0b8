"""Camera-IMU rotation from paired measurements of the vertical (thesis sec. 4.2.3, eqs 4.7-4.8).

The inertial sensors measure the vertical when the head is still (the sensed acceleration then
has the magnitude of gravity); the camera measures it as the vanishing point of a vertical
target such as a hanging chessboard (Lobo and Dias 2007). Given ``n`` pairs of unit vectors
``I_v_i`` (IMU frame) and ``C_v_i`` (camera frame), the rotation from the IMU frame to the camera
frame is the unit quaternion ``q`` maximising

    ``sum_i (q I_v_i q*) . C_v_i = q^T N q``                               (eqs 4.7-4.8)

with ``N = sum_i Rbar(I_v_i)^T L(C_v_i)``, where ``L(v)`` and ``Rbar(v)`` are the 4 x 4 matrices
of left and right multiplication by the pure quaternion ``(0, v)`` (``q (0, a) = Rbar(a) q``,
``(0, b) q = L(b) q``; the matrix ``V_i`` printed in the thesis is ``L``). ``N`` is symmetric and
the maximiser is the eigenvector of its largest eigenvalue (Horn 1987).

Quaternions are ``(w, x, y, z)`` with ``w >= 0``; the rotation matrix ``R`` maps IMU vectors to
camera vectors, ``C_v ~ R I_v``.

Examples
--------
>>> import numpy as np
>>> v_imu = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 1.0]])
>>> turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg about z
>>> result = rotation_from_verticals(v_imu, v_imu @ turn.T)
>>> bool(np.allclose(result.rotation, turn)), (np.round(result.quaternion, 4) + 0.0).tolist()
(True, [0.7071, 0.0, 0.0, 0.7071])
>>> float(result.residuals.max()) < 1e-9
True
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from impep.models.errors import ConfigError

__all__ = [
    "VerticalsRotation",
    "rotation_from_verticals",
    "quaternion_to_rotation",
    "quaternion_matrices",
]


class VerticalsRotation(NamedTuple):
    """Result of :func:`rotation_from_verticals` (unpacks as ``q, R, residuals``).

    Attributes
    ----------
    quaternion : ndarray, shape (4,)
        Unit quaternion ``(w, x, y, z)``, ``w >= 0``, rotating IMU-frame vectors into the camera
        frame.
    rotation : ndarray, shape (3, 3)
        The same rotation as a matrix: ``v_cam ~ rotation @ v_imu``.
    residuals : ndarray, shape (n,)
        Angle in radians between each rotated IMU vertical and its camera vertical (the
        per-frame alignment errors of Fig. 4.10, bottom).
    """

    quaternion: np.ndarray
    rotation: np.ndarray
    residuals: np.ndarray


def quaternion_matrices(v) -> tuple[np.ndarray, np.ndarray]:
    """Left and right multiplication matrices of pure quaternions ``(0, v)``.

    Parameters
    ----------
    v : array_like, shape (..., 3)
        Vector parts.

    Returns
    -------
    left, right : ndarray, shape (..., 4, 4)
        ``left @ q`` is the product ``(0, v) q`` and ``right @ q`` is ``q (0, v)``.
    """
    v = np.asarray(v, dtype=np.float64)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = np.zeros_like(x)
    left = np.stack([
        np.stack([zero, -x, -y, -z], -1),
        np.stack([x, zero, -z, y], -1),
        np.stack([y, z, zero, -x], -1),
        np.stack([z, -y, x, zero], -1),
    ], -2)
    right = np.stack([
        np.stack([zero, -x, -y, -z], -1),
        np.stack([x, zero, z, -y], -1),
        np.stack([y, -z, zero, x], -1),
        np.stack([z, y, -x, zero], -1),
    ], -2)
    return left, right


def quaternion_to_rotation(q) -> np.ndarray:
    """Rotation matrix of a quaternion ``(w, x, y, z)`` (normalised first).

    Raises
    ------
    ConfigError
        If ``q`` does not have 4 components or has zero norm.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise ConfigError(f"a quaternion has 4 components (w, x, y, z), got shape {q.shape}")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm == 0) or not np.all(np.isfinite(norm)):
        raise ConfigError("quaternion must be finite and non-zero")
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _unit_rows(field: str, v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ConfigError(f"{field} must have shape (n, 3), got {v.shape}")
    norms = np.linalg.norm(v, axis=1)
    if not np.all(np.isfinite(norms)) or np.any(norms == 0):
        raise ConfigError(f"{field} must hold finite, non-zero vectors")
    return v / norms[:, None]


def rotation_from_verticals(v_imu, v_cam) -> VerticalsRotation:
    """Rotation from the IMU frame to the camera frame from paired verticals (eqs 4.7-4.8).

    Parameters
    ----------
    v_imu : array_like, shape (n, 3)
        Verticals measured by the IMU (e.g. accelerometer readings at rest); any length, they
        are normalised.
    v_cam : array_like, shape (n, 3)
        The same verticals measured by the camera (vanishing-point directions), paired row by
        row with ``v_imu``.

    Returns
    -------
    VerticalsRotation
        ``(quaternion, rotation, residuals)``.

    Raises
    ------
    ConfigError
        If the shapes differ, a vector is zero or not finite, or fewer than two non-parallel
        pairs are given (the rotation about a single vertical is undetermined).

    References
    ----------
    Thesis sec. 4.2.3, eqs 4.7-4.8, Fig. 4.9; Lobo and Dias (2007); Horn (1987), closed-form
    absolute orientation with unit quaternions.
    """
    a = _unit_rows("v_imu", v_imu)
    b = _unit_rows("v_cam", v_cam)
    if a.shape != b.shape:
        raise ConfigError(f"v_imu and v_cam must pair row by row, got {a.shape} and {b.shape}")
    for field, v in (("v_imu", a), ("v_cam", b)):
        singular = np.linalg.svd(v, compute_uv=False)
        if len(v) < 2 or singular[1] <= 1e-6 * singular[0]:
            raise ConfigError(
                f"{field} needs at least 2 non-parallel verticals to fix the rotation, got "
                f"{len(v)} pair(s) spanning one direction"
            )
    left_b, _ = quaternion_matrices(b)
    _, right_a = quaternion_matrices(a)
    n_matrix = np.einsum("nji,njk->ik", right_a, left_b)  # sum_i Rbar(a_i)^T L(b_i)
    n_matrix = 0.5 * (n_matrix + n_matrix.T)
    _, vectors = np.linalg.eigh(n_matrix)
    q = vectors[:, -1]
    q = q if q[0] >= 0 else -q
    rotation = quaternion_to_rotation(q)
    rotated = a @ rotation.T
    residuals = np.arctan2(np.linalg.norm(np.cross(rotated, b), axis=1),
                           np.einsum("ni,ni->n", rotated, b))  # accurate near 0, unlike arccos
    return VerticalsRotation(quaternion=q / np.linalg.norm(q), rotation=rotation,
                             residuals=residuals)
