"""BVMConfig geometry (thesis sec. 2.3.1, eqs 2.9-2.10, Fig. 2.15 and Fig. 2.19 numbers)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError

FIG_2_19 = dict(n_distance=40, rho_min=1.0, rho_max=11.0, d_theta_deg=1, d_phi_deg=2)


def test_fig_2_19_map_shape_and_base():
    cfg = BVMConfig(**FIG_2_19)
    assert cfg.shape == (40, 360, 90)
    assert cfg.n_cells == 1_296_000
    assert cfg.base == pytest.approx(1.2589, abs=5e-5)  # Fig. 2.15: b ~ 1.2589
    assert cfg.base == pytest.approx(10 ** 0.1, rel=1e-12)
    assert cfg.wraps_azimuth


def test_rho_1_2_m_is_thesis_cell_24():
    cfg = BVMConfig(**FIG_2_19)
    # b^23 = 199.5 mm < 200 mm <= b^24 = 251.2 mm
    assert cfg.base**23 < 200.0 <= cfg.base**24
    k, i, j = cfg.cell_index(1.2, 0.0, 0.0)
    assert int(k) == 23
    # theta = 0 is the upper (closed) edge of cell ]-1 deg, 0 deg], index 179
    assert int(i) == 179 and int(j) == 44


def test_distance_intervals_are_open_below_and_closed_above():
    cfg = BVMConfig(**FIG_2_19)
    edges = cfg.distance_edges()
    assert edges[0] == pytest.approx(1.001) and edges[-1] == 11.0
    for k in (0, 5, 23, 39):
        assert int(cfg.distance_index(edges[k + 1])) == k
        assert int(cfg.distance_index(np.nextafter(edges[k + 1], 20.0))) == min(k + 1, 39) \
            or k == 39
    assert int(cfg.distance_index(edges[0])) == -1
    assert int(cfg.distance_index(11.0)) == 39
    assert int(cfg.distance_index(11.0001)) == -1
    assert int(cfg.distance_index(0.5)) == -1


def test_outside_points_get_minus_one_everywhere():
    cfg = BVMConfig(n_distance=10, rho_min=1.0, rho_max=3.0, d_theta_deg=2, d_phi_deg=2,
                    theta_range_deg=(-30, 30), phi_range_deg=(-20, 20))
    assert not cfg.wraps_azimuth
    k, i, j = cfg.cell_index(np.array([2.0, 2.0, 20.0]), np.radians([40.0, 0.0, 0.0]),
                             np.radians([0.0, 30.0, 0.0]))
    assert (k == -1).all() and (i == -1).all() and (j == -1).all()


def test_azimuth_wraps_on_a_full_circle():
    cfg = BVMConfig(**FIG_2_19)
    theta = np.radians([-180.0, 180.0, 179.5, -179.5, 540.0, -0.5])
    i = cfg.theta_index(theta)
    assert i.tolist() == [359, 359, 359, 0, 359, 179]


@given(
    rho=st.floats(1.002, 11.0),
    theta=st.floats(-math.pi + 1e-6, math.pi),
    phi=st.floats(-math.pi / 2 + 1e-6, math.pi / 2),
)
def test_cell_center_lies_inside_its_own_cell(rho, theta, phi):
    cfg = BVMConfig(**FIG_2_19)
    k, i, j = (int(v) for v in cfg.cell_index(rho, theta, phi))
    assert min(k, i, j) >= 0
    center = cfg.cell_center(k, i, j)
    assert [int(v) for v in cfg.cell_index(*center)] == [k, i, j]
    edges = cfg.distance_edges()
    assert edges[k] < rho <= edges[k + 1] + 1e-12


def test_cell_centers_grid_matches_cell_center():
    cfg = BVMConfig(n_distance=3, rho_min=1.0, rho_max=2.0, d_theta_deg=90, d_phi_deg=90)
    rho, theta, phi = cfg.cell_centers()
    assert rho.shape == cfg.shape == (3, 4, 2)
    assert theta[0, :, 0] == pytest.approx(np.radians([-135, -45, 45, 135]))
    assert phi[0, 0, :] == pytest.approx(np.radians([-45, 45]))
    with pytest.raises(ConfigError, match="cell index k"):
        cfg.cell_center(3, 0, 0)


def test_cell_index_works_on_jax_arrays_under_jit():
    import jax
    import jax.numpy as jnp

    cfg = BVMConfig(**FIG_2_19)
    k, i, j = jax.jit(lambda r, t, p: cfg.cell_index(r, t, p))(
        jnp.array([1.2, 5.0]), jnp.array([0.1, -0.1]), jnp.array([0.0, 0.3]))
    ref = cfg.cell_index(np.array([1.2, 5.0]), np.array([0.1, -0.1]), np.array([0.0, 0.3]))
    for a, b in zip((k, i, j), ref, strict=True):
        assert np.asarray(a).tolist() == b.tolist()


@pytest.mark.parametrize(
    "changes, field",
    [
        (dict(n_distance=0), "n_distance"),
        (dict(n_distance=2.5), "n_distance"),
        (dict(rho_min=5.0, rho_max=4.0), "rho_max"),
        (dict(rho_min=-1.0), "rho_min"),
        (dict(d_theta_deg=0), "d_theta_deg"),
        (dict(d_theta_deg=7), "theta_range_deg"),
        (dict(d_phi_deg=7), "phi_range_deg"),
        (dict(phi_range_deg=(-100, 90)), "phi_range_deg"),
        (dict(theta_range_deg=(10, -10)), "theta_range_deg"),
        (dict(epsilon=0.9), "epsilon"),
        (dict(log_unit=0), "log_unit"),
    ],
)
def test_invalid_configurations_name_the_field(changes, field):
    with pytest.raises(ConfigError, match=field):
        BVMConfig(**{**FIG_2_19, **changes})


def test_config_is_hashable_and_frozen():
    cfg = BVMConfig(**FIG_2_19)
    assert hash(cfg) == hash(BVMConfig(**FIG_2_19))
    with pytest.raises(AttributeError):
        cfg.n_distance = 3  # type: ignore[misc]
