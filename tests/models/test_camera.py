"""Stereo camera model (eqs 4.4-4.6) and the egocentric frame."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from impep.models.camera import StereoCameraModel
from impep.models.errors import ConfigError
from impep.models.frames import cartesian_to_spherical, spherical_to_cartesian, wrap_angle

CAM = StereoCameraModel(width=640, height=480, focal_px=600.0, baseline_m=0.12)


def test_egocentric_frame_axes():
    # X left -> positive azimuth; Y up -> positive elevation; Z forward -> zero angles.
    assert np.degrees(cartesian_to_spherical(1.0, 0.0, 0.0)[1]) == pytest.approx(90.0)
    assert np.degrees(cartesian_to_spherical(0.0, 1.0, 0.0)[2]) == pytest.approx(90.0)
    rho, theta, phi = cartesian_to_spherical(0.0, 0.0, 2.0)
    assert (float(rho), float(theta), float(phi)) == (2.0, 0.0, 0.0)
    assert float(wrap_angle(np.pi)) == pytest.approx(np.pi)
    assert float(wrap_angle(-np.pi)) == pytest.approx(np.pi)
    assert float(wrap_angle(3 * np.pi / 2)) == pytest.approx(-np.pi / 2)


@given(x=st.floats(-3, 3), y=st.floats(-3, 3), z=st.floats(0.1, 5))
def test_spherical_round_trip(x, y, z):
    back = spherical_to_cartesian(*cartesian_to_spherical(x, y, z))
    assert np.allclose(back, (x, y, z), atol=1e-9)


@given(x=st.floats(-1, 1), y=st.floats(-1, 1), z=st.floats(0.5, 10))
def test_projection_and_disparity_reconstruction_invert_each_other(x, y, z):
    ul, vl = CAM.project(x, y, z, view="left")
    ur, vr = CAM.project(x, y, z, view="right")
    assert vl == pytest.approx(vr)
    d = ul - ur
    assert d == pytest.approx(CAM.focal_px * CAM.baseline_m / z)  # Middlebury: u_r = u_l - d
    back = CAM.points_from_disparity(ul, vl, d)
    assert np.allclose(back, (x, y, z), atol=1e-9)


def test_point_to_the_left_projects_left_of_centre_and_has_positive_azimuth():
    u, v = CAM.project(0.5, 0.2, 2.0, view="cyclopean")
    assert u < CAM.cx and v < CAM.cy
    _, theta, phi = cartesian_to_spherical(0.5, 0.2, 2.0)
    assert theta > 0 and phi > 0


def test_depth_map_spherical_coordinates_match_eq_4_6_on_the_optical_axis():
    depth = np.full((480, 640), 2.0)
    rho, theta, phi = CAM.spherical_from_depth(depth, view="cyclopean")
    centre = (int(CAM.cy), int(CAM.cx))
    # eq. 4.6 with theta = phi = 0 reduces to rho = f b / delta = Z
    assert rho.shape == (480, 640)
    assert rho[centre] == pytest.approx(2.0, rel=1e-5)
    assert (rho >= 2.0 - 1e-12).all()
    with pytest.raises(ConfigError, match="depth must have shape"):
        CAM.spherical_from_depth(np.ones((10, 10)))


def test_invalid_disparity_is_nan_and_bad_parameters_are_rejected():
    assert np.isnan(CAM.depth_from_disparity(np.array([0.0, -1.0, np.nan]))).all()
    with pytest.raises(ConfigError, match="focal_px"):
        StereoCameraModel(focal_px=0)
    with pytest.raises(ConfigError, match="width"):
        StereoCameraModel(width=0)
    with pytest.raises(ConfigError, match="view"):
        CAM.project(0, 0, 1, view="middle")  # type: ignore[arg-type]


def test_ray_directions_are_unit_and_centre_points_forward():
    rays = CAM.ray_directions()
    assert np.allclose(np.linalg.norm(rays, axis=-1), 1.0)
    assert rays[0, 0, 0] > 0 and rays[0, 0, 1] > 0  # top-left pixel looks left and up
    assert np.degrees(CAM.horizontal_fov) == pytest.approx(56.14, abs=0.01)
