"""Display geometry (exact visual angle), luminance calibration and frame schedules."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from impep.models.errors import ConfigError
from impep.stimuli.display import DISPLAY_PRESETS, Display, LuminanceCalibration, frame_schedule

CRT = Display.preset("thesis-crt")


def test_thesis_preset_is_the_sec_3_2_2_setup():
    assert (CRT.width_px, CRT.height_px, CRT.distance_cm) == (1024, 768, 36.0)
    diagonal_inch = math.hypot(CRT.width_cm, CRT.height_cm) / 2.54
    assert diagonal_inch == pytest.approx(20.0)          # the viewable area of a 22-inch CRT
    assert CRT.width_cm / CRT.height_cm == pytest.approx(4 / 3)
    assert frame_schedule(CRT, 31.25).exact
    assert set(DISPLAY_PRESETS) >= {"thesis-crt", "lcd-60hz"}
    with pytest.raises(ConfigError, match="unknown display preset"):
        Display.preset("nope")


def test_pixels_per_degree_is_exact_not_small_angle():
    # centre: D * pi/180 cm per degree, over the pixel width
    pixel_cm = 40.64 / 1024
    assert CRT.pixels_per_degree() == pytest.approx(36 * math.pi / 180 / pixel_cm)
    # at eccentricity e the local scale grows as sec^2(e)
    assert CRT.pixels_per_degree(10.0) == pytest.approx(
        CRT.pixels_per_degree() / math.cos(math.radians(10)) ** 2)
    # one degree centred at 10 deg: exact pixel count from tan differences
    span_cm = 36 * (math.tan(math.radians(10.5)) - math.tan(math.radians(9.5)))
    assert span_cm / pixel_cm == pytest.approx(CRT.pixels_per_degree(10.0), rel=1e-4)
    width_deg, height_deg = CRT.size_deg
    assert width_deg == pytest.approx(2 * math.degrees(math.atan(20.32 / 36)))
    assert width_deg < math.degrees(40.64 / 36) - 5          # the small-angle value is 64.7
    assert CRT.pixels_per_degree(5.0, axis="vertical") == pytest.approx(
        CRT.pixels_per_degree(5.0))                          # square pixels
    with pytest.raises(ConfigError, match="eccentricity"):
        CRT.pixels_per_degree(90.0)
    with pytest.raises(ConfigError, match="axis"):
        CRT.pixels_per_degree(1.0, axis="diagonal")


def test_pixel_centres_and_directions():
    x, y = CRT.pixel_centres_cm(np.array([0, 1023]), np.array([0, 767]))
    half_px = 40.64 / 1024 / 2
    np.testing.assert_allclose(x, [-20.32 + half_px, 20.32 - half_px])
    np.testing.assert_allclose(y, [15.24 - half_px, -15.24 + half_px])   # row 0 at the top
    d = CRT.directions(511.5, 383.5)
    np.testing.assert_allclose(d, [0.0, 0.0, 1.0], atol=1e-15)
    col, row = CRT.deg_to_px(10.0, 0.0)
    assert CRT.angular_distance_deg(col, row, 0.0, 0.0) == pytest.approx(10.0)
    col, row = CRT.deg_to_px(0.0, -8.0)
    assert row > 383.5 and CRT.angular_distance_deg(col, row, 0.0, 0.0) == pytest.approx(8.0)


@given(st.floats(-25, 25), st.floats(-20, 20))
def test_deg_px_round_trip(x_deg, y_deg):
    col, row = CRT.deg_to_px(x_deg, y_deg)
    back = CRT.px_to_deg(col, row)
    assert back[0] == pytest.approx(x_deg, abs=1e-9) and back[1] == pytest.approx(y_deg, abs=1e-9)


@given(st.floats(-15, 15), st.floats(-12, 12))
def test_tangent_coordinates_have_unit_scale_at_their_centre(x_deg, y_deg):
    col, row = CRT.deg_to_px(x_deg, y_deg)
    p, q, dist = CRT.tangent_coordinates_deg(np.array([col, col + 1, col]),
                                             np.array([row, row, row - 1]), x_deg, y_deg)
    assert abs(p[0]) < 1e-9 and abs(q[0]) < 1e-9 and dist[0] < 1e-6
    # one pixel right / up: its exact angular size, in the right / up direction
    right = CRT.angular_distance_deg(col + 1, row, x_deg, y_deg)
    up = CRT.angular_distance_deg(col, row - 1, x_deg, y_deg)
    assert math.hypot(p[1], q[1]) == pytest.approx(float(right), rel=1e-4)
    assert math.hypot(p[2], q[2]) == pytest.approx(float(up), rel=1e-4)
    # a screen row is tilted by perspective off the meridians (about tan x tan y rad)
    assert p[1] > 0 and abs(q[1]) < 0.07 * p[1]
    assert q[2] > 0 and abs(p[2]) < 0.07 * q[2]


def test_luminance_calibration():
    cal = LuminanceCalibration.power_law(gamma=2.2, black_cd_m2=0.5, white_cd_m2=80.0)
    assert cal.range_cd_m2 == (0.5, 80.0)
    level = 128
    expected = 0.5 + 79.5 * (level / 255) ** 2.2
    assert float(cal.to_luminance(level)) == pytest.approx(expected)
    assert float(cal.to_grey(expected)) == pytest.approx(level)
    display = CRT.replace(gamma=cal)
    grey = display.luminance_to_grey(np.array([0.5, expected, 80.0]))
    assert grey.dtype == np.uint8 and grey.tolist() == [0, 128, 255]
    with pytest.raises(ConfigError, match=r"range \[0.5, 80\]"):
        display.luminance_to_grey(100.0)
    measured = LuminanceCalibration((0, 64, 128, 192, 255), (0.3, 3.0, 15.0, 40.0, 75.0))
    assert float(measured.to_grey(9.0)) == pytest.approx(96.0)   # linear between entries
    with pytest.raises(ConfigError, match="increase strictly"):
        LuminanceCalibration((0, 128, 255), (1.0, 5.0, 4.0))
    with pytest.raises(ConfigError, match="equally long"):
        LuminanceCalibration((0, 255), (1.0, 5.0, 9.0))


def test_uncalibrated_display_is_nominal_linear():
    plain = Display(800, 600, 32.0, 24.0, 57.0, 60.0)
    assert plain.calibration.range_cd_m2 == (0.0, 100.0)
    assert plain.luminance_to_grey(50.0) in (127, 128)


@pytest.mark.parametrize(("refresh", "held", "exact", "achieved"), [
    (125.0, 4, True, 31.25), (62.5, 2, True, 31.25), (60.0, 2, False, 30.0),
    (144.0, 5, False, 28.8), (100.0, 3, False, 100 / 3), (20.0, 1, False, 20.0),
])
def test_frame_schedule(refresh, held, exact, achieved):
    schedule = frame_schedule(CRT.replace(refresh_hz=refresh), 31.25)
    assert schedule.refreshes_per_frame == held and schedule.exact is exact
    assert schedule.achieved_fps == pytest.approx(achieved)
    assert schedule.frame_error_s == pytest.approx(1 / achieved - 1 / 31.25, abs=1e-15)
    assert schedule.drift_s(938) == pytest.approx(938 * schedule.frame_error_s)
    np.testing.assert_allclose(schedule.onset_times(3), [0, held / refresh, 2 * held / refresh])
    assert ("exact" in schedule.describe()) is exact


def test_frame_schedule_refuses_inexact_timing_when_required():
    with pytest.raises(ConfigError, match=r"refresh_hz 60.*62\.5.*125"):
        frame_schedule(Display.preset("lcd-60hz"), 31.25, exact=True)
    assert frame_schedule(Display.preset("crt-62.5hz"), 31.25, exact=True).exact
    with pytest.raises(ConfigError, match="fps"):
        frame_schedule(CRT, 0.0)


@pytest.mark.parametrize(("field", "value"), [
    ("width_px", 0), ("width_px", 10.5), ("width_cm", -1.0), ("distance_cm", 0.0),
    ("refresh_hz", float("nan")), ("gamma", 2.2),
])
def test_display_validation(field, value):
    with pytest.raises(ConfigError, match=field):
        CRT.replace(**{field: value})
