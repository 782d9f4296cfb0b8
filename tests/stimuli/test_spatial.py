"""Spherical-head ITD/ILD, fractional delay, HRIR sets (SOFA) and binaural rendering."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal
from hypothesis import given
from hypothesis import strategies as st

from impep.models.errors import ConfigError, DataError
from impep.stimuli.spatial import (
    HEAD_RADIUS_M,
    SPEED_OF_SOUND_M_S,
    HRIRSet,
    ear_delays,
    fractional_delay,
    head_shadow_alpha,
    lateral_angle,
    render_binaural,
    spherical_head_ild,
    woodworth_itd,
)

A_OVER_C = HEAD_RADIUS_M / SPEED_OF_SOUND_M_S
angles = st.floats(-np.pi, np.pi, allow_nan=False)
elevations = st.floats(-np.pi / 2, np.pi / 2, allow_nan=False)


def _noise(n, seed=0):
    return np.random.default_rng(seed).standard_normal(n)


def _lag_s(left, right, fs, max_lag):
    """Delay of right relative to left (s), parabolic sub-sample peak of the cross-correlation."""
    corr = scipy.signal.correlate(right, left, mode="full")
    lags = scipy.signal.correlation_lags(right.size, left.size, mode="full")
    keep = np.abs(lags) <= max_lag
    corr, lags = corr[keep], lags[keep]
    k = int(np.argmax(corr))
    y0, y1, y2 = corr[k - 1], corr[k], corr[k + 1]
    return (lags[k] + 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)) / fs


def _band(x, fs, low, high):
    sos = scipy.signal.butter(6, [low, high], btype="bandpass", fs=fs, output="sos")
    return scipy.signal.sosfiltfilt(sos, x, axis=0)


# --- cues ----------------------------------------------------------------------------------


def test_woodworth_itd_hand_values_and_sign():
    # (a/c)(alpha + sin alpha): 90 deg -> (a/c)(pi/2 + 1); 30 deg -> (a/c)(pi/6 + 1/2)
    assert woodworth_itd(np.pi / 2) == pytest.approx(A_OVER_C * (np.pi / 2 + 1), rel=1e-12)
    assert woodworth_itd(np.radians(30)) == pytest.approx(A_OVER_C * (np.pi / 6 + 0.5))
    assert woodworth_itd(np.pi / 2) == pytest.approx(655.8e-6, abs=0.1e-6)
    assert woodworth_itd(np.radians(20)) > 0 > woodworth_itd(np.radians(-20))  # left leads
    assert woodworth_itd(np.pi / 2, head_radius_m=0.1) == pytest.approx(
        0.1 / SPEED_OF_SOUND_M_S * (np.pi / 2 + 1))


@given(angles, elevations)
def test_itd_symmetries_and_ear_delays(theta, phi):
    itd = woodworth_itd(theta, phi)
    assert woodworth_itd(-theta, phi) == pytest.approx(-itd, abs=1e-15)   # left-right
    assert woodworth_itd(np.pi - theta, phi) == pytest.approx(itd, abs=1e-12)  # front-back
    assert abs(itd) <= A_OVER_C * (np.pi / 2 + 1) + 1e-15
    t_left, t_right = ear_delays(theta, phi)
    assert t_right - t_left == pytest.approx(itd, abs=1e-15)
    assert -A_OVER_C - 1e-15 <= min(t_left, t_right) and max(t_left, t_right) <= (
        A_OVER_C * np.pi / 2 + 1e-15)


def test_lateral_angle_uses_elevation():
    assert lateral_angle(np.pi / 2, np.pi / 3) == pytest.approx(np.pi / 6)
    assert lateral_angle(0.3, np.pi / 2) == pytest.approx(0.0, abs=1e-15)


def test_head_shadow_alpha_limits():
    assert head_shadow_alpha(0.0) == pytest.approx(2.0)
    assert head_shadow_alpha(np.radians(150)) == pytest.approx(0.1)
    assert head_shadow_alpha(np.pi) == pytest.approx(1.05 + 0.95 * np.cos(np.pi * 180 / 150))


def test_ild_frequency_dependence_and_antisymmetry():
    f = np.geomspace(20, 20000, 50)
    ild_left = spherical_head_ild(np.pi / 2, 0.0, f)
    assert abs(ild_left[0]) < 0.05                    # low frequencies bend round the head
    assert np.all(np.diff(ild_left) > 0)              # grows with frequency
    limit = 20 * np.log10(2.0 / head_shadow_alpha(np.pi))
    assert ild_left[-1] == pytest.approx(limit, abs=0.5) and limit == pytest.approx(17.0, abs=0.1)
    theta = np.radians(np.linspace(-170, 170, 35))
    table = spherical_head_ild(theta[None, :], 0.0, f[:, None])
    np.testing.assert_allclose(table, -table[:, ::-1], atol=1e-12)
    np.testing.assert_allclose(spherical_head_ild(0.0, 0.0, f), 0.0, atol=1e-12)


# --- fractional delay ------------------------------------------------------------------------


def test_fractional_delay_integer_is_a_shift():
    x = _noise(500)
    y = fractional_delay(x, 7.0)
    np.testing.assert_allclose(y[7:], x[:-7], atol=1e-7)   # Farrow fit error ~4e-9 per tap
    np.testing.assert_allclose(y[:7], 0.0, atol=1e-7)
    np.testing.assert_allclose(fractional_delay(x, 600.0), 0.0, atol=1e-12)  # all beyond the end


@pytest.mark.parametrize("delay", [0.25, 3.5, 12.8, -2.3])
def test_fractional_delay_of_a_sine(delay):
    fs, f = 48_000.0, 3000.0
    n = np.arange(4000)
    y = fractional_delay(np.sin(2 * np.pi * f * n / fs), delay)
    expected = np.sin(2 * np.pi * f * (n - delay) / fs)
    np.testing.assert_allclose(y[100:-100], expected[100:-100], atol=2e-3)


def test_farrow_delay_equals_the_direct_windowed_sinc():
    import scipy.special

    x = _noise(300, seed=9)
    delay = 20 + 15 * np.sin(np.arange(300) / 25.0) - 40 * (np.arange(300) > 250)
    h = 16
    expected = np.zeros(300)
    for n in range(300):
        k = np.arange(np.floor(n - delay[n]) - h + 1, np.floor(n - delay[n]) + h + 1)
        d = k - (n - delay[n])
        w = np.sinc(d) * scipy.special.i0(8.0 * np.sqrt(np.clip(1 - (d / h) ** 2, 0, 1)))
        inside = (k >= 0) & (k < 300)
        expected[n] = np.sum(w[inside] * x[k[inside].astype(int)]) / w.sum()
    np.testing.assert_allclose(fractional_delay(x, delay), expected, atol=1e-7)


def test_time_varying_delay_gives_the_doppler_shift():
    fs, f, k = 16_000.0, 1000.0, 0.02                 # delay grows by k samples per sample
    n = np.arange(16_000)
    y = fractional_delay(np.sin(2 * np.pi * f * n / fs), k * n)
    spectrum = np.abs(np.fft.rfft(y[2000:] * np.hanning(n.size - 2000)))
    peak = np.fft.rfftfreq(n.size - 2000, 1 / fs)[np.argmax(spectrum)]
    assert peak == pytest.approx(f * (1 - k), abs=2.0)


# --- rendering by the spherical head ---------------------------------------------------------


@pytest.mark.parametrize("theta_deg", [-60.0, -20.0, 0.0, 35.0, 90.0])
def test_rendered_high_frequency_itd_is_woodworth(theta_deg):
    fs = 48_000
    # Woodworth's ITD is the high-frequency limit: the shadow filters' group delay adds a
    # little in the 3-10 kHz band and less above, converging on it
    out = render_binaural(_noise(fs // 2), fs, np.radians(theta_deg))
    expected = woodworth_itd(np.radians(theta_deg))
    mid, high = (_band(out, fs, low, high) for low, high in ((3000, 10000), (6000, 16000)))
    lag_mid, lag_high = (_lag_s(b[:, 0], b[:, 1], fs, max_lag=60) for b in (mid, high))
    assert lag_high == pytest.approx(expected, abs=12e-6)
    assert abs(lag_high - expected) <= abs(lag_mid - expected) + 1e-7
    assert np.sign(lag_mid) == np.sign(expected) or expected == 0


def test_low_frequency_itd_is_longer_than_woodworth():
    # the shadow filters' group delay lengthens low-frequency ITDs, as on real heads (Kuhn 1977)
    fs = 48_000
    out = _band(render_binaural(_noise(fs), fs, np.pi / 2), fs, 100, 500)
    measured = _lag_s(out[:, 0], out[:, 1], fs, max_lag=80)
    assert 1.15 * woodworth_itd(np.pi / 2) < measured < 1.45 * woodworth_itd(np.pi / 2)


def test_rendered_ild_spectrum_matches_the_model():
    fs = 48_000
    theta = np.radians(50.0)
    out = render_binaural(_noise(4 * fs, seed=3), fs, theta)
    f, p_left = scipy.signal.welch(out[:, 0], fs, nperseg=2048)
    _, p_right = scipy.signal.welch(out[:, 1], fs, nperseg=2048)
    band = (f > 300) & (f < 4000)
    measured = 10 * np.log10(p_left[band] / p_right[band])
    np.testing.assert_allclose(measured, spherical_head_ild(theta, 0.0, f[band]), atol=0.6)


def test_moving_source_ild_follows_the_trajectory():
    fs = 32_000
    duration = 3.0

    def trajectory(t):
        return np.radians(70.0) * np.cos(2 * np.pi * t / duration)   # left, right, left

    out = _band(render_binaural(_noise(int(duration * fs), seed=4), fs, trajectory), fs,
                2000, 8000)
    win = fs // 20
    frames = out[: out.shape[0] // win * win].reshape(-1, win, 2)
    ild = 10 * np.log10(np.mean(frames[..., 0] ** 2, 1) / np.mean(frames[..., 1] ** 2, 1))
    centres = (np.arange(len(ild)) + 0.5) * win / fs
    f = np.linspace(2000, 8000, 61)[:, None]
    expected = 10 * np.log10(np.mean(10 ** (spherical_head_ild(trajectory(centres), 0.0, f)
                                            / 10), axis=0))
    assert np.corrcoef(ild, expected)[0, 1] > 0.97
    assert np.median(np.abs(ild - expected)) < 1.5


def test_moving_source_has_no_clicks():
    fs, f = 16_000, 300.0
    t = np.arange(2 * fs) / fs
    tone = np.sin(2 * np.pi * f * t)
    fast = render_binaural(tone, fs, lambda s: np.radians(80.0) * np.sin(2 * np.pi * s))
    # a sine of amplitude <= 1.1 (shadow gain at 300 Hz) moves at most 2 pi f / fs per sample
    step = np.max(np.abs(np.diff(fast[fs // 10:], axis=0)))
    assert step < 1.1 * 2 * np.pi * f / fs


def test_distance_gain_and_propagation_delay():
    fs = 48_000
    x = _noise(fs // 4)
    near = render_binaural(x, fs, 0.3)
    far = render_binaural(x, fs, 0.3, distance=2.0)
    lag = _lag_s(near[:, 0], far[:, 0], fs, max_lag=400)
    assert lag == pytest.approx(2.0 / SPEED_OF_SOUND_M_S, abs=1 / fs)
    assert np.std(far[2000:, 0]) == pytest.approx(0.5 * np.std(near[2000:, 0]), rel=0.02)


def test_trajectory_function_may_return_theta_and_phi():
    fs = 8000
    x = _noise(fs // 4)
    a = render_binaural(x, fs, lambda t: (0.4 + 0 * t, 0.2 + 0 * t))
    b = render_binaural(x, fs, 0.4, 0.2)
    np.testing.assert_allclose(a, b, atol=1e-12)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"signal": np.zeros((3, 2))}, "mono"),
    ({"distance": -1.0}, "distance"),
    ({"method": "kemar"}, "method"),
    ({"theta": np.zeros(5)}, "theta"),
    ({"fs": 0.0}, "fs"),
])
def test_render_rejects_bad_input(kwargs, match):
    args = {"signal": np.zeros(100), "fs": 8000.0, "theta": 0.0} | kwargs
    with pytest.raises(ConfigError, match=match):
        render_binaural(args.pop("signal"), args.pop("fs"), args.pop("theta"), **args)


# --- HRIR sets -------------------------------------------------------------------------------


def _sphere_grid(step_deg=15.0):
    rows = [(t, e) for e in np.arange(-45, 89.9, step_deg) for t in np.arange(-180, 180, step_deg)]
    rows.append((0.0, 90.0))
    return np.radians(np.array(rows))


@pytest.fixture(scope="module")
def sphere_set():
    return HRIRSet.spherical_head(16_000, _sphere_grid(), n_taps=96)


def test_spherical_head_set_carries_the_itd():
    fs = 48_000
    grid = np.radians([[t, 0.0] for t in range(-180, 180, 10)])
    hrirs = HRIRSet.spherical_head(fs, grid, n_taps=128)
    k = int(hrirs.nearest(np.radians(40), 0.0))
    assert np.degrees(hrirs.directions[k, 0]) == pytest.approx(40.0)
    noise = _noise(fs // 2)
    left, right = (_band(scipy.signal.lfilter(ir, 1, noise), fs, 3000, 10000)
                   for ir in (hrirs.left[k], hrirs.right[k]))
    assert _lag_s(left, right, fs, 60) == pytest.approx(woodworth_itd(np.radians(40)), abs=20e-6)


def test_sofa_round_trip(tmp_path, sphere_set):
    path = sphere_set.to_sofa(tmp_path / "head.sofa")
    back = HRIRSet.from_sofa(path)
    assert back.fs == sphere_set.fs and back.distance_m == sphere_set.distance_m
    np.testing.assert_allclose(back.left, sphere_set.left, atol=1e-12)
    np.testing.assert_allclose(back.right, sphere_set.right, atol=1e-12)
    np.testing.assert_allclose(np.cos(back.directions), np.cos(sphere_set.directions), atol=1e-9)
    np.testing.assert_allclose(np.sin(back.directions), np.sin(sphere_set.directions), atol=1e-9)


def test_sofa_cartesian_positions_and_delays(tmp_path):
    import sofar

    sofa = sofar.Sofa("SimpleFreeFieldHRIR")
    ir = np.zeros((2, 2, 32))
    ir[:, :, 0] = 1.0
    sofa.Data_IR = ir
    sofa.Data_SamplingRate = 8000.0
    sofa.Data_Delay = np.array([[0.0, 3.0], [2.0, 0.0]])
    # SOFA cartesian: x front, y left, z up -> a source on the left and one above
    sofa.SourcePosition = np.array([[0.0, 1.5, 0.0], [0.0, 0.0, 1.5]])
    sofa.SourcePosition_Type = "cartesian"
    sofa.SourcePosition_Units = "metre"
    sofar.write_sofa(str(tmp_path / "c.sofa"), sofa)
    hrirs = HRIRSet.from_sofa(tmp_path / "c.sofa")
    np.testing.assert_allclose(hrirs.directions, [[np.pi / 2, 0.0], [0.0, np.pi / 2]], atol=1e-12)
    assert hrirs.distance_m == pytest.approx(1.5)
    assert np.argmax(hrirs.right[0]) == 3 and np.argmax(hrirs.left[1]) == 2
    assert np.argmax(hrirs.left[0]) == 0


def test_from_sofa_errors(tmp_path):
    with pytest.raises(DataError, match="not found"):
        HRIRSet.from_sofa(tmp_path / "missing.sofa")
    (tmp_path / "junk.sofa").write_bytes(b"not a netcdf file")
    with pytest.raises(DataError, match="cannot read"):
        HRIRSet.from_sofa(tmp_path / "junk.sofa")


def test_interpolation_weights_are_exact_at_measurements(sphere_set):
    index, weight = sphere_set.interpolation_weights(sphere_set.directions[:, 0],
                                                     sphere_set.directions[:, 1])
    dense = np.zeros((sphere_set.n_directions, sphere_set.n_directions))
    np.add.at(dense, (np.repeat(np.arange(len(index)), 3), index.ravel()), weight.ravel())
    np.testing.assert_allclose(dense, np.eye(sphere_set.n_directions), atol=1e-9)


_COARSE = HRIRSet(_sphere_grid(30.0), np.eye(len(_sphere_grid(30.0)), 8),
                  np.eye(len(_sphere_grid(30.0)), 8), 8000)


@given(angles, st.floats(-np.pi / 4, np.pi / 2 - 1e-3, allow_nan=False))
def test_interpolation_weights_are_a_convex_combination(theta, phi):
    hrirs = _COARSE
    index, weight = hrirs.interpolation_weights(theta, phi)
    assert np.all(weight >= 0) and weight.sum() == pytest.approx(1.0)
    # the interpolating measurements lie around the query (within one grid cell diagonal)
    query = np.array([np.cos(phi) * np.sin(theta), np.sin(phi), np.cos(phi) * np.cos(theta)])
    used = hrirs.unit_vectors[index[0][weight[0] > 1e-12]]
    assert np.all(used @ query > np.cos(np.radians(45.0)))


def test_interpolation_is_continuous_along_a_path(sphere_set):
    theta = np.linspace(-np.pi, np.pi, 4000)
    phi = 0.4 * np.sin(3 * theta)
    index, weight = sphere_set.interpolation_weights(theta, phi)
    dense = np.zeros((theta.size, sphere_set.n_directions))
    np.add.at(dense, (np.repeat(np.arange(theta.size), 3), index.ravel()), weight.ravel())
    assert np.max(np.abs(np.diff(dense, axis=0))) < 0.05


def test_horizontal_set_interpolates_in_azimuth_with_wrap():
    grid = np.radians([[t, 0.0] for t in range(-180, 180, 30)])
    hrirs = HRIRSet.spherical_head(8000, grid, n_taps=64)
    index, weight = hrirs.interpolation_weights(np.radians([10.0, 170.0]), 0.0)
    got = {tuple(sorted(zip(np.degrees(hrirs.directions[i, 0]).round(), w.round(6),
                                strict=True)))
           for i, w in zip(index, weight, strict=True)}
    assert ((0.0, 0.0), (0.0, 0.666667), (30.0, 0.333333)) in got
    assert ((-180.0, 0.666667), (150.0, 0.0), (150.0, 0.333333)) in got


def test_hrir_rendering_static_equals_convolution(sphere_set):
    x = _noise(4000)
    k = 30
    out = render_binaural(x, sphere_set.fs, sphere_set.directions[k, 0],
                          sphere_set.directions[k, 1], method=sphere_set)
    np.testing.assert_allclose(out[:, 0], np.convolve(x, sphere_set.left[k])[:4000], atol=1e-9)
    np.testing.assert_allclose(out[:, 1], np.convolve(x, sphere_set.right[k])[:4000], atol=1e-9)


def test_hrir_rendering_moving_source_is_smooth_and_lateralised(sphere_set):
    fs = int(sphere_set.fs)
    t = np.arange(2 * fs) / fs
    tone = np.sin(2 * np.pi * 200 * t)
    out = render_binaural(tone, fs, lambda s: np.radians(80.0) * (1 - s), method=sphere_set)
    assert np.max(np.abs(np.diff(out[200:], axis=0))) < 1.2 * 2 * np.pi * 200 / fs * 2.0
    noise = _band(render_binaural(_noise(2 * fs), fs, lambda s: np.radians(80.0) * (1 - s),
                                  method=sphere_set), fs, 2000, 7000)
    start, end = noise[: fs // 4], noise[-fs // 4:]
    assert np.std(start[:, 0]) > 2 * np.std(start[:, 1])     # at +80 deg: left louder
    assert np.std(end[:, 1]) > 2 * np.std(end[:, 0])         # at -80 deg: right louder


def test_hrir_rendering_rejects_a_sampling_rate_mismatch(sphere_set):
    with pytest.raises(ConfigError, match="resample"):
        render_binaural(np.zeros(100), 44_100, 0.0, method=sphere_set)


def test_hrirset_validation():
    with pytest.raises(ConfigError, match="directions"):
        HRIRSet(np.zeros((3, 3)), np.zeros((3, 8)), np.zeros((3, 8)), 8000)
    with pytest.raises(ConfigError, match="right"):
        HRIRSet(np.zeros((3, 2)), np.zeros((3, 8)), np.zeros((2, 8)), 8000)
    with pytest.raises(ConfigError, match="fs"):
        HRIRSet(np.zeros((1, 2)), np.zeros((1, 8)), np.zeros((1, 8)), -1)
    hrirs = HRIRSet(np.zeros((1, 2)), np.ones((1, 8)), np.ones((1, 8)), 8000)
    assert not hrirs.left.flags.writeable
