"""Camera-IMU rotation from paired verticals (thesis sec. 4.2.3, eqs 4.7-4.8)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from impep.models.calibration import (
    quaternion_matrices,
    quaternion_to_rotation,
    rotation_from_verticals,
)
from impep.models.errors import ConfigError


def _quat_mul(p, q):
    w1, x1, y1, z1 = p
    w2, x2, y2, z2 = q
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


def _unit(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _angle_deg(a, b):
    e = a @ b.T
    return np.degrees(np.arccos(np.clip((np.trace(e) - 1) / 2, -1, 1)))


def test_thesis_matrix_v_is_left_multiplication_and_products_match():
    rng = np.random.default_rng(0)
    v = rng.normal(size=3)
    q = rng.normal(size=4)
    left, right = quaternion_matrices(v)
    x, y, z = v
    printed = np.array([[0, -x, -y, -z], [x, 0, -z, y], [y, z, 0, -x], [z, -y, x, 0]])
    assert np.allclose(left, printed)  # the V_i of eq. 4.8
    pure = np.concatenate([[0.0], v])
    assert np.allclose(left @ q, _quat_mul(pure, q))
    assert np.allclose(right @ q, _quat_mul(q, pure))


def test_objective_of_eq_4_7_is_the_quadratic_form_of_eq_4_8():
    rng = np.random.default_rng(1)
    a, b = _unit(rng, 6), _unit(rng, 6)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    conj = q * np.array([1, -1, -1, -1])
    direct = sum(_quat_mul(_quat_mul(q, np.concatenate([[0], ai])), conj)[1:] @ bi
                 for ai, bi in zip(a, b, strict=True))
    left_b, _ = quaternion_matrices(b)
    _, right_a = quaternion_matrices(a)
    n_matrix = np.einsum("nji,njk->ik", right_a, left_b)
    assert np.allclose(n_matrix, n_matrix.T)
    assert q @ n_matrix @ q == pytest.approx(direct)


@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 30))
def test_noise_free_pairs_recover_the_rotation_exactly(seed, n):
    rng = np.random.default_rng(seed)
    truth = Rotation.random(random_state=rng).as_matrix()
    v_imu = _unit(rng, n) * rng.uniform(0.5, 12.0, (n, 1))  # lengths do not matter
    result = rotation_from_verticals(v_imu, v_imu @ truth.T)
    q, rotation, residuals = result
    assert np.allclose(rotation, truth, atol=1e-8)
    assert q[0] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
    assert np.allclose(quaternion_to_rotation(q), rotation)
    assert residuals.shape == (n,) and residuals.max() < 1e-7


def test_recovery_error_falls_as_pairs_increase():
    rng = np.random.default_rng(2)
    noise_rad = np.radians(0.5)
    mean_error = []
    for n in (2, 5, 20, 100):
        errors = []
        for _ in range(40):
            truth = Rotation.random(random_state=rng).as_matrix()
            v_imu = _unit(rng, n)
            v_cam = v_imu @ truth.T + rng.normal(0.0, noise_rad, (n, 3))
            result = rotation_from_verticals(v_imu, v_cam)
            errors.append(_angle_deg(result.rotation, truth))
            assert np.median(np.degrees(result.residuals)) < 4 * np.degrees(noise_rad)
        mean_error.append(np.mean(errors))
    assert all(a > b for a, b in zip(mean_error, mean_error[1:], strict=False))
    assert mean_error[-1] < 0.25 * mean_error[0]


def test_quaternion_convention_matches_scipy():
    rng = np.random.default_rng(3)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    expected = Rotation.from_quat(q, scalar_first=True).as_matrix()
    assert np.allclose(quaternion_to_rotation(q), expected)
    assert np.allclose(quaternion_to_rotation(-q), expected)


@pytest.mark.parametrize(
    "v_imu, v_cam, match",
    [
        ([[0.0, 0.0, 1.0]], [[0.0, 0.0, 1.0]], "at least 2"),
        ([[0, 0, 1.0], [0, 0, 2.0], [0, 0, -3.0]], [[0, 1.0, 0], [0, 1.0, 0], [0, -1.0, 0]],
         "non-parallel"),
        ([[0, 0, 1.0], [0, 1.0, 0]], [[0, 0, 1.0], [0, 0, 1.0]], "v_cam"),
        ([[0, 0, 1.0], [0, 1.0, 0]], [[0, 0, 1.0]], "pair"),
        ([[0, 0, 0.0], [0, 1.0, 0]], [[0, 0, 1.0], [0, 1.0, 0]], "non-zero"),
        ([[0, 0, 1.0, 0.0]], [[0, 0, 1.0, 0.0]], "shape"),
    ],
)
def test_degenerate_or_malformed_pairs_raise(v_imu, v_cam, match):
    with pytest.raises(ConfigError, match=match):
        rotation_from_verticals(v_imu, v_cam)


def test_quaternion_to_rotation_rejects_bad_quaternions():
    with pytest.raises(ConfigError, match="4 components"):
        quaternion_to_rotation([1.0, 0.0, 0.0])
    with pytest.raises(ConfigError, match="non-zero"):
        quaternion_to_rotation([0.0, 0.0, 0.0, 0.0])
