"""Tangent-law panning (eq. 3.1), trajectories, noise, level, binaural rendering and WAV."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import scipy.signal
from hypothesis import given
from hypothesis import strategies as st

from impep.models.errors import ConfigError, DataError
from impep.stimuli.audio import (
    FULL_SCALE_RMS,
    THESIS_LOUDSPEAKER_DISTANCE_M,
    THESIS_THETA0,
    PannedNoiseParams,
    Trajectory,
    audio_preset,
    audio_preset_names,
    binaural_motion,
    broadband_noise,
    level_db_spl,
    loudspeaker_half_angle,
    panned_motion,
    panned_noise,
    read_wav,
    set_spl,
    tangent_law_gains,
    trajectory_for_motion,
    virtual_loudspeakers,
    write_wav,
)
from impep.stimuli.spatial import HRIRSet, spherical_head_ild

unit = st.floats(-1.0, 1.0, allow_nan=False)
theta0s = st.floats(0.05, 1.5, allow_nan=False)


# --- eq. 3.1 ---------------------------------------------------------------------------------


def test_thesis_loudspeaker_geometry():
    assert THESIS_THETA0 == pytest.approx(math.atan(28 / 36))
    assert math.degrees(THESIS_THETA0) == pytest.approx(37.875, abs=1e-3)
    assert loudspeaker_half_angle(56.0, 36.0) == pytest.approx(THESIS_THETA0)
    assert THESIS_LOUDSPEAKER_DISTANCE_M == pytest.approx(0.4561, abs=1e-4)


@given(unit, theta0s)
def test_sum_gains_satisfy_eq_3_1_and_sum_to_one_exactly(fraction, theta0):
    phi = fraction * theta0
    g_l, g_r = tangent_law_gains(phi, theta0)
    assert float(g_l) + float(g_r) == 1.0                 # exactly, not approximately
    assert 0.0 <= g_l <= 1.0 and 0.0 <= g_r <= 1.0
    assert (g_l - g_r) / (g_l + g_r) == pytest.approx(math.tan(phi) / math.tan(theta0),
                                                      abs=1e-12)
    mirrored = tangent_law_gains(-phi, theta0)
    assert float(mirrored[0]) == float(g_r) and float(mirrored[1]) == float(g_l)


@given(unit, theta0s)
def test_power_gains_satisfy_eq_3_1_with_unit_power(fraction, theta0):
    phi = fraction * theta0
    g_l, g_r = tangent_law_gains(phi, theta0, normalisation="power")
    assert g_l**2 + g_r**2 == pytest.approx(1.0, abs=1e-14)
    assert (g_l - g_r) / (g_l + g_r) == pytest.approx(math.tan(phi) / math.tan(theta0),
                                                      abs=1e-12)


def test_gains_at_the_centre_and_at_the_loudspeakers():
    g_l, g_r = tangent_law_gains(0.0, THESIS_THETA0)
    assert float(g_l) == float(g_r) == 0.5
    g_l, g_r = tangent_law_gains(THESIS_THETA0, THESIS_THETA0)
    assert float(g_r) == 0.0 and float(g_l) == 1.0
    g_l, g_r = tangent_law_gains(-THESIS_THETA0, THESIS_THETA0)
    assert float(g_l) == 0.0 and float(g_r) == 1.0
    g_l, g_r = tangent_law_gains(0.0, THESIS_THETA0, normalisation="power")
    assert float(g_l) == pytest.approx(math.sqrt(0.5))
    # hand value: phi = 10 deg -> r = tan 10 / tan 37.875 = 0.22683, g_l = (1 + r) / 2
    r = math.tan(math.radians(10)) / (28 / 36)
    assert float(tangent_law_gains(math.radians(10), THESIS_THETA0)[0]) == pytest.approx(
        (1 + r) / 2, abs=1e-15)


def test_gains_outside_the_loudspeakers_are_refused():
    with pytest.raises(ConfigError, match=r"phi must be within .*37\.87"):
        tangent_law_gains(math.radians(40), THESIS_THETA0)
    with pytest.raises(ConfigError, match="theta0"):
        tangent_law_gains(0.0, math.pi / 2)
    with pytest.raises(ConfigError, match="normalisation"):
        tangent_law_gains(0.0, THESIS_THETA0, normalisation="vbap")


# --- trajectories ----------------------------------------------------------------------------


def test_alternating_trajectory_of_the_first_context_experiment():
    tr = Trajectory("alternating-lr")
    t = np.arange(0, 30, 0.01)
    az = tr.azimuth_deg(t)
    assert az[0] == 5.0 and tr.azimuth_deg(5.0) == -5.0 and tr.azimuth_deg(10.0) == 5.0
    np.testing.assert_allclose(np.abs(np.diff(az)) / 0.01, 2.0, atol=1e-9)   # 2 deg/s
    v = tr.velocity_deg_s(t)
    assert np.mean(v < 0) == pytest.approx(0.5, abs=1e-3)   # 50 % left-to-right
    np.testing.assert_allclose(tr.reversal_times(), [5, 10, 15, 20, 25])
    mirrored = Trajectory("alternating-rl")
    np.testing.assert_allclose(mirrored.azimuth_deg(t), -az)
    assert tr.extent_deg == (-5.0, 5.0)


def test_one_direction_trajectory_restarts_twice():
    tr = trajectory_for_motion("lr")
    assert tr.segment == 10.0 and tr.extent_deg == (-10.0, 10.0)
    np.testing.assert_allclose(tr.restart_times(), [10.0, 20.0])
    t = np.arange(0, 30, 0.01)
    assert np.all(tr.velocity_deg_s(t) == -2.0)
    az = tr.azimuth_deg(t)
    jumps = np.flatnonzero(np.diff(az) > 1)
    np.testing.assert_allclose(t[jumps + 1], [10.0, 20.0], atol=0.011)
    assert trajectory_for_motion("rl").azimuth_deg(0.0) == -10.0
    assert trajectory_for_motion("none") is None
    with pytest.raises(ConfigError, match="motion"):
        Trajectory("circle")


def test_panned_gains_follow_the_trajectory_as_an_ild():
    fs = 1000
    tr = Trajectory("alternating-lr", duration_s=20.0)
    out = panned_motion(np.ones(20 * fs), tr, THESIS_THETA0, fs)
    t = np.arange(20 * fs) / fs
    np.testing.assert_array_equal(out.sum(axis=1), 1.0)         # constant virtual volume
    expected = tangent_law_gains(tr.azimuth(t), THESIS_THETA0)
    np.testing.assert_allclose(out[:, 0], expected[0])
    # the level difference tracks the azimuth: positive (left louder) when the source is left
    ild = 20 * np.log10(out[:, 0] / out[:, 1])
    assert np.all(np.sign(ild[np.abs(tr.azimuth_deg(t)) > 0.01])
                  == np.sign(tr.azimuth_deg(t)[np.abs(tr.azimuth_deg(t)) > 0.01]))
    assert np.corrcoef(ild, tr.azimuth_deg(t))[0, 1] > 0.999


def _envelope_db(x, fs, window_s=0.01):
    n = int(window_s * fs)
    frames = x[: x.size // n * n].reshape(-1, n)
    return 10 * np.log10(np.mean(frames**2, axis=1))


@pytest.mark.parametrize("motion", ["alternating-lr", "lr"])
def test_no_envelope_discontinuity_at_reversals_or_restarts(motion):
    fs = 16_000
    tr = Trajectory(motion, duration_s=25.0)
    t = np.arange(25 * fs) / fs
    gains = panned_motion(np.ones(t.size), tr, THESIS_THETA0, fs)
    step = np.max(np.abs(np.diff(gains, axis=0)), axis=1)
    restarts = tr.restart_times()
    near_restart = np.zeros(t.size - 1, dtype=bool)
    for t_r in restarts:
        near_restart |= np.abs(t[1:] - t_r) < tr.restart_s
    # 2 deg/s moves a gain by < 1e-5 per sample, reversals included
    assert np.max(step[~near_restart]) < 1e-5
    if motion == "lr":
        # the jump back to the start of the path is a raised-cosine crossfade of restart_s:
        # its steepest step is (pi / 2) * jump / (restart_s * fs), not a click
        jump = float(np.diff(tangent_law_gains(np.radians([-10.0, 10.0]), THESIS_THETA0)[0])[0])
        assert np.max(step[near_restart]) == pytest.approx(
            np.pi / 2 * jump / (tr.restart_s * fs), rel=0.05)
    # the channel envelopes of panned noise (50 ms windows) change smoothly across reversals
    noise = broadband_noise(25.0, fs, seed=11)
    out = panned_motion(noise, tr, THESIS_THETA0, fs)
    relative = _envelope_db(out[:, 0], fs, 0.05) - _envelope_db(noise, fs, 0.05)
    window_starts = np.arange(relative.size) * 0.05
    jumps = np.abs(np.diff(relative))
    straddle = np.zeros(jumps.size, dtype=bool)
    for t_r in restarts:
        straddle |= np.abs(window_starts[1:] - t_r) < 0.06
    assert np.max(jumps[~straddle]) < 0.05
    assert len(tr.reversal_times()) + len(restarts) > 0


def test_panned_motion_accepts_functions_and_arrays():
    fs = 100
    x = np.ones(200)
    a = panned_motion(x, lambda t: 0.1 * np.sin(t), THESIS_THETA0, fs)
    b = panned_motion(x, 0.1 * np.sin(np.arange(200) / fs), THESIS_THETA0, fs)
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ConfigError, match="phi must be within"):
        panned_motion(x, np.full(200, 1.0), THESIS_THETA0, fs)
    with pytest.raises(ConfigError, match="one azimuth per sample"):
        panned_motion(x, np.zeros(3), THESIS_THETA0, fs)


# --- noise -----------------------------------------------------------------------------------


def test_noise_is_deterministic_and_scaled():
    a = broadband_noise(1.0, 8000, seed=5)
    np.testing.assert_array_equal(a, broadband_noise(1.0, 8000, seed=5))
    assert not np.array_equal(a, broadband_noise(1.0, 8000, seed=6))
    assert np.sqrt(np.mean(a**2)) == pytest.approx(0.1)
    assert abs(np.mean(a)) < 1e-12


def _slope_db_per_decade(x, fs, low, high):
    f, p = scipy.signal.welch(x, fs, nperseg=4096)
    band = (f > low) & (f < high)
    return np.polyfit(np.log10(f[band]), 10 * np.log10(p[band]), 1)[0]


def test_white_and_pink_spectra_and_band_limits():
    fs = 32_000
    white = broadband_noise(8.0, fs, seed=1)
    pink = broadband_noise(8.0, fs, seed=1, color="pink")
    assert abs(_slope_db_per_decade(white, fs, 100, 12000)) < 0.5
    assert _slope_db_per_decade(pink, fs, 100, 12000) == pytest.approx(-10.0, abs=0.5)
    band = broadband_noise(4.0, fs, seed=2, band_hz=(500.0, 4000.0))
    spectrum = np.abs(np.fft.rfft(band)) ** 2
    f = np.fft.rfftfreq(band.size, 1 / fs)
    assert spectrum[(f < 495) | (f > 4005)].sum() < 1e-12 * spectrum.sum()
    ramped = broadband_noise(1.0, fs, seed=3, ramp_s=0.01)
    assert abs(ramped[0]) < 1e-3 * np.max(np.abs(ramped)) + 1e-3
    with pytest.raises(ConfigError, match="color"):
        broadband_noise(1.0, fs, seed=0, color="brown")
    with pytest.raises(ConfigError, match=r"band_hz\[1\]"):
        broadband_noise(1.0, fs, seed=0, band_hz=(100.0, 20000.0))


# --- level -----------------------------------------------------------------------------------


def test_set_spl_uses_the_full_scale_sine_reference():
    fs = 8000
    sine = np.sin(2 * np.pi * 1000 * np.arange(fs) / fs)
    assert level_db_spl(sine, 94.0) == pytest.approx(94.0, abs=1e-6)   # 0 dBFS -> calibration
    assert level_db_spl(0.5 * sine, 94.0) == pytest.approx(94 - 20 * math.log10(2), abs=1e-6)
    x = broadband_noise(1.0, fs, seed=0)
    y = set_spl(x, 60.0, 100.0)
    assert np.sqrt(np.mean(y**2)) == pytest.approx(FULL_SCALE_RMS * 10 ** (-40 / 20))
    stereo = panned_motion(y, Trajectory(duration_s=1.0), THESIS_THETA0, fs)
    assert level_db_spl(stereo, 100.0) == pytest.approx(60.0)   # g_l + g_r = 1: sum unchanged
    assert level_db_spl(set_spl(stereo, 55.0, 100.0, channels="loudest"), 100.0,
                        channels="loudest") == pytest.approx(55.0)


def test_set_spl_refuses_to_clip_or_scale_silence():
    x = broadband_noise(1.0, 8000, seed=0)
    with pytest.raises(ConfigError, match=r"would clip.*at most"):
        set_spl(x, 99.0, 100.0)
    with pytest.raises(ConfigError, match="silent"):
        set_spl(np.zeros(100), 60.0, 100.0)


# --- binaural --------------------------------------------------------------------------------


def test_binaural_motion_ild_follows_the_trajectory():
    fs = 16_000
    tr = Trajectory("alternating-lr", speed_deg_s=16.0, segment_s=5.0, duration_s=10.0)
    noise = broadband_noise(10.0, fs, seed=4)
    ears = binaural_motion(noise, tr, fs)
    high = scipy.signal.sosfiltfilt(scipy.signal.butter(4, [2000, 7000], "bandpass", fs=fs,
                                                        output="sos"), ears, axis=0)
    win = fs // 4
    frames = high[: high.shape[0] // win * win].reshape(-1, win, 2)
    ild = 10 * np.log10(np.mean(frames[..., 0] ** 2, 1) / np.mean(frames[..., 1] ** 2, 1))
    centres = (np.arange(len(ild)) + 0.5) * win / fs
    expected = spherical_head_ild(tr.azimuth(centres), 0.0, 4000.0)
    assert np.corrcoef(ild, expected)[0, 1] > 0.97


def test_virtual_loudspeakers_are_symmetric_at_the_centre():
    fs = 16_000
    noise = broadband_noise(1.0, fs, seed=9)
    centred = panned_motion(noise, np.zeros(fs), THESIS_THETA0, fs)
    ears = virtual_loudspeakers(centred, fs)
    np.testing.assert_allclose(ears[:, 0], ears[:, 1], atol=1e-12)
    left = panned_motion(noise, np.full(fs, 0.8 * THESIS_THETA0), THESIS_THETA0, fs)
    ears = virtual_loudspeakers(left, fs)
    assert np.std(ears[:, 0]) > 1.3 * np.std(ears[:, 1])
    grid = np.radians([[a, 0.0] for a in range(-180, 180, 5)])
    hrirs = HRIRSet.spherical_head(fs, grid, n_taps=96)
    via_set = virtual_loudspeakers(left, fs, method=hrirs)
    assert np.std(via_set[:, 0]) > 1.3 * np.std(via_set[:, 1])


# --- whole trials, presets and files ---------------------------------------------------------


def test_panned_noise_trial():
    params = PannedNoiseParams("alternating-rl", duration_s=3.0, sample_rate_hz=8000,
                               calibration_db_spl=100.0)
    trial = panned_noise(params, seed=21)
    assert trial.signal.shape == (24_000, 2) and trial.fs == 8000 and trial.seed == 21
    assert level_db_spl(trial.signal, 100.0) == pytest.approx(60.0)
    assert trial.rendering == "loudspeakers" and trial.level_db_spl == 60.0
    np.testing.assert_array_equal(trial.signal, panned_noise(params, seed=21).signal)
    meta = trial.metadata()
    assert meta["seed"] == 21 and meta["params"]["motion"] == "alternating-rl"
    json.dumps(meta)
    uncalibrated = panned_noise(params.replace(calibration_db_spl=None), seed=21)
    assert uncalibrated.level_db_spl is None
    heard = panned_noise(params, seed=21, binaural=True)
    assert heard.rendering == "binaural-spherical-head"
    assert level_db_spl(heard.signal, 100.0, channels="loudest") == pytest.approx(60.0)
    # the first half second is on the right (right-to-left motion starts at -5 deg)
    start = trial.signal[:4000]
    assert np.std(start[:, 1]) > np.std(start[:, 0])


def test_panned_noise_parameter_checks():
    with pytest.raises(ConfigError, match="loudspeakers are at"):
        PannedNoiseParams("lr", speed_deg_s=10.0)
    with pytest.raises(ConfigError, match="noise"):
        PannedNoiseParams(noise="blue")
    with pytest.raises(ConfigError, match="seed"):
        panned_noise(PannedNoiseParams(duration_s=1.0), seed=-1)


def test_presets():
    names = audio_preset_names()
    assert {"alternating-left-to-right", "one-direction-right-to-left"} <= set(names)
    assert audio_preset("one-direction-left-to-right").trajectory().restart_times().size == 2
    with pytest.raises(ConfigError, match="unknown audio preset"):
        audio_preset("whistle")


@pytest.mark.parametrize(("fmt", "tolerance"), [("int16", 1 / 32767), ("int32", 1e-9),
                                                ("float32", 1e-7)])
def test_wav_round_trip(tmp_path, fmt, tolerance):
    x = 0.5 * np.column_stack([np.sin(np.arange(800) / 7), np.cos(np.arange(800) / 5)])
    path = write_wav(tmp_path / "s.wav", x, 8000, sample_format=fmt, metadata={"seed": 3})
    y, fs = read_wav(path)
    assert fs == 8000 and y.shape == (800, 2)
    np.testing.assert_allclose(y, x, atol=tolerance)
    assert json.loads((tmp_path / "s.wav.json").read_text()) == {"seed": 3}


def test_wav_errors(tmp_path):
    with pytest.raises(ConfigError, match="clip"):
        write_wav(tmp_path / "x.wav", np.array([0.5, 1.5]), 8000)
    with pytest.raises(ConfigError, match="sample_format"):
        write_wav(tmp_path / "x.wav", np.zeros(4), 8000, sample_format="mp3")
    with pytest.raises(DataError, match="cannot read"):
        read_wav(tmp_path / "missing.wav")
