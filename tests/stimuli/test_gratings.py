"""Aperture arrays and plaids, measured on the generated images (FFT, blobs, edges)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.ndimage
import scipy.optimize
from hypothesis import given
from hypothesis import strategies as st

from impep.models.errors import ConfigError
from impep.stimuli.display import Display
from impep.stimuli.gratings import (
    DIRECTIONS_DEG,
    ORIENTATION_CONDITIONS,
    ApertureArrayParams,
    PlaidParams,
    aperture_array,
    check_displayable,
    michelson_contrast,
    plaid,
    visual_preset,
    visual_preset_names,
)

CRT = Display.preset("thesis-crt")


@pytest.fixture(scope="module")
def movie():
    return aperture_array(CRT, ApertureArrayParams(angles_deg=(-23.0, 45.0), direction="right"))


def _blobs(frame, background):
    labels, n = scipy.ndimage.label(np.abs(frame - background) > 1e-4)
    return labels, n


def _jacobian(display, col, row):
    """d(p, q)/d(col, row) of the local tangent coordinates at a pixel, deg per pixel."""
    x_deg, y_deg = display.px_to_deg(col, row)
    p, q, _ = display.tangent_coordinates_deg(np.array([col, col + 1, col]),
                                              np.array([row, row, row + 1]), x_deg, y_deg)
    return np.array([[p[1] - p[0], p[2] - p[0]], [q[1] - q[0], q[2] - q[0]]])


def _design(shape, ks):
    rows, cols = np.indices(shape)
    columns = [np.ones(shape)]
    for k in ks:
        arg = 2 * np.pi * (k[0] * cols + k[1] * rows)
        columns += [np.cos(arg), np.sin(arg)]
    return np.stack([c.ravel() for c in columns], axis=1)


def _fit(patch, weights, ks):
    """Weighted least-squares fit of a constant plus one sinusoid per frequency vector."""
    design = _design(patch.shape, ks)
    sw = np.sqrt(weights.ravel())
    coef, *_ = np.linalg.lstsq(design * sw[:, None], patch.ravel() * sw, rcond=None)
    residual = np.sum(weights.ravel() * (patch.ravel() - design @ coef) ** 2)
    return coef, residual


def _grating_frequency(patch, weights, n_peaks=1):
    """Spatial frequencies (cycles/px, (col, row)): 2-D FFT peaks, refined by fitting
    sinusoids (the FFT peak of a two-cycle window is biased by its mirror image)."""
    size = 512
    centred = patch - np.sum(weights * patch) / np.sum(weights)
    signal = np.zeros((size, size))
    signal[: patch.shape[0], : patch.shape[1]] = weights * centred
    spectrum = np.abs(np.fft.fft2(signal))
    freqs = np.fft.fftfreq(size)
    spectrum[:, freqs < 0] = 0                         # one of each conjugate pair
    spectrum[0, freqs <= 0] = 0
    starts = []
    rr, cc = np.ogrid[:size, :size]
    for _ in range(n_peaks):
        r, c = np.unravel_index(np.argmax(spectrum), spectrum.shape)
        starts.append([freqs[c], freqs[r]])
        spectrum[(np.abs(rr - r) < 12) & (np.abs(cc - c) < 12)] = 0
    best = scipy.optimize.minimize(
        lambda k: _fit(patch, weights, k.reshape(-1, 2))[1], np.ravel(starts),
        method="Nelder-Mead", options={"xatol": 1e-8, "fatol": 1e-12, "maxiter": 4000})
    return list(best.x.reshape(-1, 2))


def _phase(patch, weights, k):
    coef, _ = _fit(patch, weights, [k])
    return math.atan2(coef[2], coef[1])   # patch ~ A cos(2 pi k.x - phase)


def _to_degrees(k_px, jac):
    """Frequency vector in cycles/px (col, row) -> cycles/deg in local (p right, q up)."""
    return np.linalg.solve(jac.T, k_px)


def _aperture_crops(movie, frame):
    """Crops (frame, weights, centre col, centre row, (row, col) index) of every aperture."""
    params = movie.params
    centres = params.aperture_centres_deg()
    crops = []
    for r in range(params.n_rows):
        for c in range(params.n_cols):
            x_deg, y_deg = centres[r, c]
            col, row = CRT.deg_to_px(x_deg, y_deg)
            half = 24
            r0, c0 = int(row) - half, int(col) - half
            rows, cols = np.mgrid[r0:r0 + 2 * half, c0:c0 + 2 * half]
            dist = CRT.angular_distance_deg(cols, rows, x_deg, y_deg)
            # smooth window well inside the aperture (radius 1.3 deg)
            weights = np.clip(1.1 - dist, 0, None) ** 2
            crops.append((frame[r0:r0 + 2 * half, c0:c0 + 2 * half].astype(float), weights,
                          col - c0, row - r0, (r, c), (c0, r0)))
    return crops


# --- geometry --------------------------------------------------------------------------------


def test_sixteen_apertures_with_exact_centres_and_diameters():
    # make the apertures stand out from the background and nearly uniform inside
    params = ApertureArrayParams(background_cd_m2=2.0, high_cd_m2=8.58, low_cd_m2=8.57,
                                 fixation_diameter_deg=0.0)
    frame = aperture_array(CRT, params).frame(0).astype(float)
    coverage = (frame - 2.0) / (8.575 - 2.0)
    labels, n = _blobs(frame, 2.0)
    assert n == 16
    expected = {(x, y) for x in (-9.75, -3.25, 3.25, 9.75) for y in (-9.75, -3.25, 3.25, 9.75)}
    found = set()
    for index in range(1, n + 1):
        rows, cols = np.nonzero(labels == index)
        w = coverage[rows, cols]
        col, row = np.sum(w * cols) / w.sum(), np.sum(w * rows) / w.sum()
        x_deg, y_deg = CRT.px_to_deg(col, row)
        centre = min(expected, key=lambda e: math.hypot(e[0] - x_deg, e[1] - y_deg))
        assert math.hypot(centre[0] - x_deg, centre[1] - y_deg) < 0.01
        found.add(centre)
        # exact visual angle of the disc: pixels mostly covered are within 1.3 deg of the
        # centre direction, and the covered solid angle is that of a 1.3 deg cone
        dist = CRT.angular_distance_deg(cols, rows, *centre)
        assert dist[w > 0.99].max() < 1.3 and dist[w > 0.01].max() > 1.3 - 0.07
        pixel_sr = CRT.pixel_size_cm[0] * CRT.pixel_size_cm[1] * CRT.distance_cm / np.linalg.norm(
            np.stack([*CRT.pixel_centres_cm(cols, rows), np.full(cols.shape, 36.0)]), axis=0) ** 3
        cone_sr = 2 * np.pi * (1 - math.cos(math.radians(1.3)))
        assert np.sum(w * pixel_sr) == pytest.approx(cone_sr, rel=0.01)
    assert found == expected
    # neighbours are 6.5 deg apart along the meridians and 6.41-6.5 deg as true angles
    a, b = CRT.direction_of(3.25, 9.75), CRT.direction_of(9.75, 9.75)
    assert 6.40 < math.degrees(math.acos(a @ b)) < 6.5


def test_apertures_are_circular_in_visual_angle_not_on_the_screen():
    params = ApertureArrayParams(background_cd_m2=2.0, high_cd_m2=8.58, low_cd_m2=8.57,
                                 fixation_diameter_deg=0.0)
    frame = aperture_array(CRT, params).frame(0)
    labels, _ = _blobs(frame, 2.0)
    widths = {}
    for (x, y) in ((3.25, 3.25), (9.75, 9.75)):
        col, row = CRT.deg_to_px(x, y)
        blob = labels == labels[int(round(row)), int(round(col))]
        widths[(x, y)] = np.ptp(np.nonzero(blob)[1])
    # the outer disc spans more pixels: same angle, farther from the eye, seen obliquely
    assert widths[(9.75, 9.75)] > widths[(3.25, 3.25)]


# --- gratings: period, orientation, diagonals, contrast, drift --------------------------------


def test_period_orientation_and_diagonals_by_fft(movie):
    comps = movie.components
    frame = movie.frame(0)
    for patch, weights, col, row, (r, c), (c0, r0) in _aperture_crops(movie, frame):
        (k_px,) = _grating_frequency(patch, weights)
        k_deg = _to_degrees(k_px, _jacobian(CRT, c0 + col, r0 + row))
        period = 1 / np.linalg.norm(k_deg)
        # k is (p right, q up); its direction is the grating normal, modulo 180 deg
        normal = math.degrees(math.atan2(k_deg[1], k_deg[0])) % 180
        expected = comps[(r + c) % 2]
        assert period == pytest.approx(1.1, rel=0.005)   # 2 cycles per aperture, ~17 px each
        assert abs((normal - expected.direction_deg % 180 + 90) % 180 - 90) < 0.3
    # grating 0 (row + col even) at -23 deg, grating 1 at +45 deg from rightward
    assert [round(cp.direction_deg) for cp in comps] == [337, 45]


def test_period_from_bar_edges_is_exact_at_every_eccentricity():
    params = ApertureArrayParams(angles_deg=(0.0, 0.0), fixation_diameter_deg=0.0)
    frame = aperture_array(CRT, params).frame(0).astype(float)
    mid = (8.58 + 5.85) / 2
    for x_deg in (-9.75, -3.25, 3.25, 9.75):
        col, row = CRT.deg_to_px(x_deg, 3.25)
        line = frame[int(round(row)), int(col) - 22:int(col) + 23]
        cols = np.arange(int(col) - 22, int(col) + 23)
        inside = CRT.angular_distance_deg(cols, round(row), x_deg, 3.25) < 1.2
        crossings = []
        for i in range(len(line) - 1):
            if inside[i] and inside[i + 1] and (line[i] - mid) * (line[i + 1] - mid) < 0:
                crossings.append(cols[i] + (mid - line[i]) / (line[i + 1] - line[i]))
        assert len(crossings) >= 3
        # edge-to-edge spacing along the row, converted to exact local visual angle
        p, _, _ = CRT.tangent_coordinates_deg(np.array(crossings), np.full(len(crossings),
                                              float(round(row))), x_deg, 3.25)
        np.testing.assert_allclose(np.diff(p), 0.55, atol=0.01)


def test_contrast_and_luminances(movie):
    frame = movie.frame(3)
    rows, cols = np.indices(frame.shape)
    away_from_fixation = CRT.angular_distance_deg(cols, rows, 0.0, 0.0) > 1.0
    inside = (np.abs(frame - movie.background_cd_m2) > 1e-6) & away_from_fixation
    values = frame[inside]
    assert values.max() == pytest.approx(8.58, abs=1e-5)
    assert values.min() == pytest.approx(5.85, abs=1e-5)
    assert michelson_contrast(values.max(), values.min()) == pytest.approx(0.1892, abs=1e-4)
    assert movie.background_cd_m2 == pytest.approx((8.58 + 5.85) / 2)
    # between the apertures: the mean luminance; at the centre: the dark fixation point
    assert frame[5, 5] == pytest.approx(7.215)
    assert frame[383, 511] == pytest.approx(CRT.calibration.range_cd_m2[0], abs=0.05)
    # the mean of a full period of a square wave is the background: no luminance step at
    # the aperture edge on average
    assert np.mean(values) == pytest.approx(7.215, abs=0.1)


def test_drift_per_frame_follows_the_intersection_of_constraints(movie):
    first, second = movie.frame(10), movie.frame(11)
    for (a, w, col, row, (r, c), (c0, r0)), (b, *_) in zip(
            _aperture_crops(movie, first), _aperture_crops(movie, second), strict=True):
        comp = movie.components[(r + c) % 2]
        (k_px,) = _grating_frequency(a, w)
        shift = -((_phase(b, w, k_px) - _phase(a, w, k_px) + np.pi) % (2 * np.pi) - np.pi)
        k_deg = _to_degrees(k_px, _jacobian(CRT, c0 + col, r0 + row))
        # displacement along k of a pattern f(s - v t): -phase / (2 pi |k|) deg
        normal = k_deg / np.linalg.norm(k_deg)
        drift = -shift / (2 * np.pi * np.linalg.norm(k_deg))
        w_rad = math.radians(comp.direction_deg)
        sign = np.sign(normal @ [math.cos(w_rad), math.sin(w_rad)])
        assert sign * drift == pytest.approx(comp.speed_deg_s / 31.25, abs=0.002)
    # speeds: 2 cos(23) and 2 cos(45) deg/s; each grating's normal velocity is the global
    # velocity (2 deg/s rightward) projected on its normal
    v = np.array([2.0, 0.0])
    for comp in movie.components:
        n = np.array([math.cos(math.radians(comp.direction_deg)),
                      math.sin(math.radians(comp.direction_deg))])
        assert comp.speed_deg_s == pytest.approx(v @ n)


@given(st.sampled_from(sorted(ORIENTATION_CONDITIONS)), st.sampled_from(sorted(DIRECTIONS_DEG)))
def test_components_obey_the_intersection_of_constraints(condition, direction):
    params = ApertureArrayParams(angles_deg=ORIENTATION_CONDITIONS[condition],
                                 direction=direction)
    psi = math.radians(DIRECTIONS_DEG[direction])
    v = 2.0 * np.array([math.cos(psi), math.sin(psi)])
    for comp, angle in zip(params.components(), params.angles_deg, strict=True):
        n = np.array([math.cos(math.radians(comp.direction_deg)),
                      math.sin(math.radians(comp.direction_deg))])
        assert comp.speed_deg_s == pytest.approx(max(0.0, v @ n), abs=1e-12)
        assert comp.direction_deg == pytest.approx((DIRECTIONS_DEG[direction] + angle) % 360)
        assert comp.period_deg == 1.1


def test_thirty_one_frame_cycle_and_trial_timing(movie):
    assert movie.n_frames == 938 and len(movie) == 938 and movie.cycle_frames == 31
    np.testing.assert_array_equal(movie.frame(31), movie.frame(0))
    np.testing.assert_array_equal(movie.frame(937), movie.frame(937 % 31))
    assert not np.array_equal(movie.frame(1), movie.frame(0))
    assert movie.time_of(31) == pytest.approx(0.992)
    assert movie.stimulus_time(32) == pytest.approx(1 / 31.25)
    assert movie.index_at(0.0) == 0 and movie.index_at(29.99999) == 937
    assert movie.index_at(100.0) == 937
    np.testing.assert_array_equal(movie.at(0.05), movie.frame(1))
    # the loop restarts each grating 0.992 s * speed back: the jump, wrapped to half a period
    for comp, jump in zip(movie.components, movie.loop_discontinuity_deg, strict=True):
        travelled = comp.speed_deg_s * 31 / 31.25
        assert (travelled + jump) / 1.1 == pytest.approx(round((travelled + jump) / 1.1))
        assert abs(jump) <= 0.55
    continuous = aperture_array(CRT, movie.params.replace(cycle_frames=None))
    assert continuous.loop_discontinuity_deg == ()
    assert not np.array_equal(continuous.frame(31), continuous.frame(0))
    with pytest.raises(ConfigError, match="frame index"):
        movie.frame(938)


def test_frames_are_deterministic_and_lazy(movie):
    again = aperture_array(CRT, movie.params)
    np.testing.assert_array_equal(again.frame(17), movie.frame(17))
    gen = movie.frames(start=5, stop=8)
    assert next(gen).shape == (768, 1024)
    assert len(list(gen)) == 2


def test_fixation_frame_is_the_cue_screen(movie):
    cue = movie.fixation_frame()
    assert set(np.unique(cue[:300]).tolist()) == {np.float32(movie.background_cd_m2)}
    assert cue[383, 511] < 1.0 and cue.shape == (768, 1024)
    grey = movie.fixation_frame("grey")
    assert grey.dtype == np.uint8 and grey[5, 5] == movie.frame(0, "grey")[5, 5]


def test_grey_frames_use_the_display_calibration(movie):
    grey = movie.frame(0, kind="grey")
    assert grey.dtype == np.uint8 and grey.shape == (768, 1024)
    light, dark, mean = (int(CRT.luminance_to_grey(v)) for v in (8.58, 5.85, 7.215))
    assert {light, dark} <= set(np.unique(grey).tolist())
    assert grey[5, 5] == mean and grey.max() == light
    shown = CRT.calibration.to_luminance(grey[grey > 0].astype(float))
    assert shown.max() == pytest.approx(8.58, abs=0.25)
    with pytest.raises(ConfigError, match="kind"):
        movie.frame(0, kind="rgb")


def test_symmetric_90_is_static_and_symmetric_0_is_one_grating():
    static = aperture_array(CRT, ApertureArrayParams(angles_deg=(-90.0, 90.0)))
    assert all(c.speed_deg_s == 0 for c in static.components)
    np.testing.assert_array_equal(static.frame(0), static.frame(5))
    single = aperture_array(CRT, ApertureArrayParams(angles_deg=(0.0, 0.0), direction="up",
                                                     fixation_diameter_deg=0.0))
    assert single.components[0] == single.components[1]
    assert single.components[0].orientation_deg == pytest.approx(0.0)  # horizontal bars


# --- plaid -----------------------------------------------------------------------------------


def test_plaid_has_two_components_in_one_aperture():
    params = PlaidParams(direction="up", fixation_diameter_deg=0.0)
    outlined = plaid(CRT, params.replace(background_cd_m2=2.0)).frame(0).astype(float)
    labels, n = _blobs(outlined, 2.0)
    assert n == 1
    rows, cols = np.nonzero(labels)
    assert CRT.angular_distance_deg(cols, rows, 0.0, 0.0).max() == pytest.approx(2.5, abs=0.07)
    movie = plaid(CRT, params)
    frame = movie.frame(0).astype(float)
    levels, counts = np.unique(np.round(frame[labels > 0], 3), return_counts=True)
    common = set(levels[counts > 100].tolist())
    assert common == {5.85, 7.215, 8.58}      # dark-dark, mixed and light-light crossings
    col, row = CRT.deg_to_px(0.0, 0.0)
    half = 36
    crop = frame[int(row) - half:int(row) + half, int(col) - half:int(col) + half]
    rr, cc = np.mgrid[int(row) - half:int(row) + half, int(col) - half:int(col) + half]
    w = np.clip(2.2 - CRT.angular_distance_deg(cc, rr, 0.0, 0.0), 0, None) ** 2
    normals = []
    for k_px in _grating_frequency(crop, w, n_peaks=2):
        k_deg = _to_degrees(k_px, _jacobian(CRT, col, row))
        assert 1 / np.linalg.norm(k_deg) == pytest.approx(1.1, rel=0.01)
        normals.append(math.degrees(math.atan2(k_deg[1], k_deg[0])) % 180)
    assert sorted(round(a) for a in normals) == [45, 135]    # up +- 45 deg
    assert [c.direction_deg for c in movie.components] == [45.0, 135.0]


# --- presets and errors ----------------------------------------------------------------------


def test_presets_cover_the_thesis_conditions():
    names = visual_preset_names()
    assert len([n for n in names if n.startswith("exp1-")]) == 8 * 3
    assert len([n for n in names if n.startswith("exp2-")]) == 8 * 4
    assert len([n for n in names if n.startswith("context-")]) == 4 * 2
    assert visual_preset("exp2-asymmetric-68-45-down").angles_deg == (-68.0, -45.0)
    assert isinstance(visual_preset("exp3-plaid-left"), PlaidParams)
    with pytest.raises(ConfigError, match="unknown visual preset"):
        visual_preset("exp9-nothing")


@pytest.mark.parametrize(("change", "match"), [
    ({"direction": "sideways"}, "direction"),
    ({"angles_deg": (0.0, 100.0)}, "angles_deg"),
    ({"angles_deg": (0.0,)}, "two angles"),
    ({"spacing_deg": 2.0}, "spacing_deg"),
    ({"high_cd_m2": 5.0}, "high_cd_m2"),
    ({"period_deg": 0.0}, "period_deg"),
    ({"cycle_frames": 2.5}, "cycle_frames"),
    ({"waveform": "triangle"}, "waveform"),
    ({"aperture_diameter_deg": 1.0}, "at least one whole period"),
])
def test_parameter_validation(change, match):
    with pytest.raises(ConfigError, match=match):
        ApertureArrayParams().replace(**change)


def test_display_limits_are_enforced():
    small = Display(400, 300, 16.0, 12.0, 36.0, 60.0)
    with pytest.raises(ConfigError, match="does not fit"):
        aperture_array(small)
    with pytest.raises(ConfigError, match="high_cd_m2 must be within"):
        aperture_array(CRT, high_cd_m2=150.0)
    with pytest.raises(ConfigError, match="display"):
        aperture_array(42)
    assert aperture_array("thesis-crt").display == CRT


def test_periods_below_two_pixels_are_refused():
    """A period under the pixel grid's Nyquist limit (two pixels at
    fixation, 2 / 15.832 = 0.1263 deg on the thesis CRT) would be drawn as aliased noise."""
    limit = CRT.min_period_deg()
    assert limit == pytest.approx(2 / (36.0 * math.pi / 180 / (40.64 / 1024)), rel=1e-12)
    for build, params in ((aperture_array, ApertureArrayParams(period_deg=0.0001)),
                          (plaid, PlaidParams(period_deg=0.0001)),
                          (plaid, PlaidParams(period_deg=0.999 * limit))):
        with pytest.raises(ConfigError, match=r"period_deg must be >= 0\.1263 deg on display "
                                              r"thesis-crt .*got"):
            build(CRT, params)
    movie = plaid(CRT, period_deg=1.001 * limit, fixation_diameter_deg=0.0, duration_s=0.1)
    assert movie.frame(0).std() > 0                           # just above it: drawn
    # non-square pixels: the coarser (horizontal, 0.05 cm) axis sets the limit
    wide = Display(800, 600, 40.0, 20.0, 57.0, 60.0, name="wide-pixels")
    assert wide.min_period_deg() == pytest.approx(2 * 0.05 / (57.0 * math.pi / 180))
    check_displayable(wide, PlaidParams(period_deg=0.101))
    with pytest.raises(ConfigError, match="wide-pixels"):
        check_displayable(wide, PlaidParams(period_deg=0.1))


def test_benchmark_references_compute_the_same_frame():
    from impep.reports.benchmarks.stimuli import _per_pixel_frame, _psychopy_style_frame

    coarse = CRT.replace(width_px=256, height_px=192)
    params = ApertureArrayParams(fixation_diameter_deg=0.0, angles_deg=(-68.0, 23.0))
    movie = aperture_array(coarse, params)
    t = movie.stimulus_time(5)
    ours = movie.frame(5)
    np.testing.assert_allclose(_psychopy_style_frame(coarse, params, t), ours, atol=2e-5)
    np.testing.assert_allclose(_per_pixel_frame(coarse, params, t), ours, atol=2e-5)
