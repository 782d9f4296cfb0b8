"""Tests of the binaural processor (thesis sec. 2.2.2, Figs 2.6-2.8, eqs 2.4-2.6)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from impep.models.errors import ConfigError
from impep.models.frontends.binaural import (
    BinauralConfig,
    BinauralProcessor,
    analyse,
    basilar_membrane,
    erb_bandwidth,
    erb_rate,
    erb_space,
    gammatone_coefficients,
    gammatone_impulse_response,
    init_state,
    neural_activity_pattern,
    process_buffer,
)

FS = 44100


def _noise(n, seed=0, level=0.1):
    return np.random.default_rng(seed).standard_normal(n) * level


def _delayed_pair(x, itd_samples, ild_db=0.0):
    """Left leads by ``itd_samples`` (> 0) and is louder by ``ild_db``; fractional via FFT."""
    n = x.size
    spectrum = np.fft.rfft(x, 2 * n)
    freqs = np.fft.rfftfreq(2 * n)
    late = np.fft.irfft(spectrum * np.exp(-2j * np.pi * freqs * abs(itd_samples)), 2 * n)[:n]
    early = x
    gain = 10 ** (ild_db / 20.0)
    if itd_samples >= 0:
        return early * gain, late
    return late * gain, early


# -- ERB scale and gammatone filters ----------------------------------------------------------


def test_erb_formula_matches_glasberg_moore():
    assert erb_bandwidth(1000.0) == pytest.approx(24.7 * (4.37 + 1.0), rel=1e-3)
    assert erb_bandwidth(0.0) == pytest.approx(24.7)
    # ERB-rate is the integral of 1/ERB: its derivative is 1/ERB(f)
    f = np.array([100.0, 500.0, 2000.0, 8000.0])
    derivative = (erb_rate(f + 0.01) - erb_rate(f - 0.01)) / 0.02
    np.testing.assert_allclose(derivative, 1.0 / erb_bandwidth(f), rtol=2e-3)


@given(st.floats(50.0, 1000.0), st.floats(1500.0, 15000.0), st.integers(2, 40))
def test_erb_space_is_equally_spaced_in_erb_rate(f_lo, f_hi, n):
    f = erb_space(f_lo, f_hi, n)
    assert f[0] == pytest.approx(f_lo) and f[-1] == pytest.approx(f_hi)
    steps = np.diff(erb_rate(f))
    np.testing.assert_allclose(steps, steps[0], rtol=1e-9)


def test_processor_impulse_response_equals_closed_form_gammatone():
    config = BinauralConfig(fs=FS, n_channels=8)
    impulse = np.zeros(4096)
    impulse[0] = 1.0
    bm = basilar_membrane(config, impulse, impulse)
    expected = gammatone_impulse_response(config.frequencies, FS, 4096)
    np.testing.assert_allclose(bm[:, 0], expected, atol=1e-12 * np.abs(expected).max())
    np.testing.assert_allclose(bm[:, 1], bm[:, 0])


def test_gammatone_matches_pyfar_hohmann_filterbank():
    pyfar = pytest.importorskip("pyfar", reason="pyfar is a dev dependency (test reference)")
    bank = pyfar.dsp.filter.GammatoneBands([100.0, 8000.0], sampling_rate=FS)
    real, imag = bank.process(pyfar.signals.impulse(2048, sampling_rate=FS))
    theirs = real.time[:, 0, :] + 1j * imag.time[:, 0, :]
    ours = gammatone_impulse_response(bank.frequencies, FS, 2048)
    np.testing.assert_allclose(ours, theirs, atol=1e-10 * np.abs(theirs).max())


@pytest.mark.parametrize("fc", [100.0, 500.0, 1000.0, 4000.0, 8000.0])
def test_gammatone_bandwidths_follow_the_erb(fc):
    # the complex (analytic) filter: its magnitude response is the gammatone's, free of the
    # negative-frequency image that the real part has near 0 Hz
    n = 1 << 16
    h = gammatone_impulse_response([fc], FS, n)[0]
    spectrum = np.abs(np.fft.fft(h))[: n // 2]
    freqs = np.fft.fftfreq(n, 1 / FS)[: n // 2]
    peak = np.argmax(spectrum)
    assert freqs[peak] == pytest.approx(fc, rel=0.01)
    assert spectrum[peak] == pytest.approx(2.0, rel=1e-3)  # the real part has unit gain
    assert np.abs(np.fft.rfft(h.real))[peak] == pytest.approx(1.0, abs=0.02)
    power = spectrum**2
    equivalent = power.sum() * (freqs[1] - freqs[0]) / power[peak]
    assert equivalent == pytest.approx(float(erb_bandwidth(fc)), rel=0.02)
    level = spectrum[peak] / math.sqrt(2.0)
    above = np.flatnonzero(spectrum >= level)
    lo, hi = above[0], above[-1]  # interpolate the -3 dB crossings between FFT bins
    edges = [np.interp(level, spectrum[[lo - 1, lo]], freqs[[lo - 1, lo]]),
             np.interp(level, spectrum[[hi + 1, hi]], freqs[[hi + 1, hi]])]
    # a 4th-order gammatone's -3 dB bandwidth is 2 b sqrt(2^(1/4) - 1) = 0.887 ERB
    a_gamma = math.pi * math.factorial(6) * 2.0**-6 / math.factorial(3) ** 2
    expected = 2.0 * float(erb_bandwidth(fc)) / a_gamma * math.sqrt(2 ** 0.25 - 1)
    assert edges[1] - edges[0] == pytest.approx(expected, rel=0.01)
    assert expected == pytest.approx(0.887 * float(erb_bandwidth(fc)), rel=1e-3)


def test_gammatone_coefficients_reject_bad_frequencies():
    with pytest.raises(ConfigError, match="centre frequencies"):
        gammatone_coefficients([0.0], FS)
    with pytest.raises(ConfigError, match="centre frequencies"):
        gammatone_coefficients([30000.0], FS)


# -- inner hair cell ---------------------------------------------------------------------------


def test_nap_is_nonnegative_lowpassed_and_compressed():
    config = BinauralConfig(fs=FS, n_channels=4)
    x = _noise(FS // 2)
    nap = neural_activity_pattern(config, x, 4 * x)  # the right ear 12 dB louder
    assert nap.shape == (4, 2, -(-x.size // config.decimation))
    # the Butterworth low-pass rings a little below zero; the activity is positive on average
    assert nap.min() > -0.06 * nap.max() and np.all(nap[..., 2000:].mean(axis=-1) > 0)
    # level ratio 4 -> NAP ratio 4^(2 * 0.23) (compressed envelope, squared)
    ratio = nap[:, 1, 2000:].mean(axis=1) / nap[:, 0, 2000:].mean(axis=1)
    np.testing.assert_allclose(ratio, 4 ** (2 * 0.23), rtol=1e-6)



def _nap_reference(config, left, right):
    """The cochlear stage in float64 SciPy/NumPy, by the equations (no compiled kernel).

    Complex gammatone cascade by ``scipy.signal.sosfilt`` (four one-pole sections per
    channel), exact ``|y|^(2 (c - 1))`` compression with half-wave rectification and squaring,
    the Butterworth low-pass by ``sosfilt``, decimation on the global grid.
    """
    import scipy.signal

    poles, gain = gammatone_coefficients(config.frequencies, config.fs)
    lowpass = scipy.signal.butter(config.lowpass_order, config.lowpass_hz, fs=config.fs,
                                  output="sos")
    out = []
    for pole, g in zip(poles, gain, strict=True):
        sos = np.tile(np.array([g, 0, 0, 1, -pole, 0], dtype=complex), (4, 1))
        y = scipy.signal.sosfilt(sos, np.stack([left, right]).astype(complex), axis=-1)
        power = y.real ** 2 + y.imag ** 2
        active = (y.real > 0) & (power > 1e-30)
        hair = np.where(active, y.real ** 2 * np.where(active, power, 1.0)
                        ** (config.compression - 1.0), 0.0)
        out.append(scipy.signal.sosfilt(lowpass, hair, axis=-1)[:, :: config.decimation])
    return np.stack(out)


@pytest.mark.parametrize("fs, n_channels, compression", [
    (44100, 16, 0.23), (16000, 5, 0.23), (22050, 9, 0.5), (44100, 3, 1.0)])
def test_compiled_cochlea_equals_the_scipy_reference(fs, n_channels, compression):
    # pins the SIMD kernel (channels as lanes, single-precision compression gain) to the
    # equations: float32 rounding of |y|^(2 (c - 1)) only, relative 1e-6 of the NAP's range
    config = BinauralConfig(fs=fs, n_channels=n_channels, compression=compression)
    left, right = _delayed_pair(_noise(fs // 5, seed=21), 7, 4.0)
    ours = neural_activity_pattern(config, left, right)
    reference = _nap_reference(config, left, right)
    scale = np.abs(reference).max(axis=-1, keepdims=True)
    np.testing.assert_allclose(ours / scale, reference / scale, rtol=0, atol=1e-6)
    parallel = _kernels_nap(config, left, right, parallel=True)
    np.testing.assert_array_equal(parallel, ours)  # lane blocks on threads: same numbers


def _kernels_nap(config, left, right, *, parallel):
    from impep.models.frontends.binaural import _check_buffers, _run_cochlea

    nap, _, _, _ = _run_cochlea(config, init_state(config), _check_buffers(left, right),
                                parallel, keep_bm=False)
    return nap


@given(st.floats(1e-30, 1e30), st.floats(-1.0, 0.0))
def test_single_precision_power_is_accurate(value, exponent):
    from impep.models.frontends.binaural import _power32, _power_parts

    values = np.full(11, value, dtype=np.float32) * np.float32(1.0 + 1e-3 * np.arange(11))
    expected = values.astype(np.float64) ** exponent
    _power32(values, *_power_parts(exponent))
    np.testing.assert_allclose(values, expected, rtol=4e-7)



def test_running_cross_correlation_equals_a_numpy_reference():
    # pins the compiled correlation kernel (channels as SIMD lanes) to Faller & Merimaa's
    # windowed correlation computed lag by lag with scipy.signal.lfilter
    import scipy.signal

    from impep.models.frontends.binaural import _run_binaural

    config = BinauralConfig(fs=16000, n_channels=3)
    left, right = _delayed_pair(_noise(6000, seed=8), 3, 2.0)
    nap = neural_activity_pattern(config, left, right)
    out = _run_binaural(config, init_state(config), nap, False)
    lag_max, alpha, n = config.max_lag, config.alpha, nap.shape[2]

    def window(signal):
        return scipy.signal.lfilter([alpha], [1.0, alpha - 1.0], signal)

    def delayed(signal, d):
        return np.concatenate([np.zeros(d), signal[:n - d]])

    looks = out["looks"]
    assert len(looks) > 100
    for k in range(config.n_channels):
        x1, x2 = nap[k, 0], nap[k, 1]
        a12, power = [], []
        for li in range(2 * lag_max + 1):
            d1, d2 = max(li - lag_max, 0), max(lag_max - li, 0)
            a12.append(window(delayed(x1, d1) * delayed(x2, d2)))
            power.append(delayed(window(x1 * x1), d1) * delayed(window(x2 * x2), d2))
        a12, power = np.array(a12), np.array(power)
        np.testing.assert_allclose(out["xcorr"][k], a12[:, -1], rtol=1e-12)
        gamma = np.where(power > 1e-300, a12 / np.sqrt(np.maximum(power, 1e-300)), 0.0)
        mine = looks.channel == k
        for t_s, tau in zip(looks.t[mine], looks.tau[mine], strict=True):
            g = gamma[:, round(t_s * config.nap_fs)]
            best = int(np.argmax(g))
            g0, g1, g2 = g[best - 1], g[best], g[best + 1]  # selected looks are interior
            offset = np.clip(0.5 * (g0 - g2) / (g0 - 2 * g1 + g2), -0.5, 0.5)
            assert tau == pytest.approx((best - lag_max + offset) / config.nap_fs, abs=1e-9)

def test_histograms_equal_bincount():
    from impep.models.frontends.binaural import _histograms

    rng = np.random.default_rng(5)
    n, m, n_bins = 5000, 7, 50
    tau = rng.uniform(-1.2e-3, 1.2e-3, n)
    channel = rng.integers(0, m, n)
    ild, ic = rng.normal(0, 5, n), rng.random(n)
    width, first = 2 * 1.0e-3 / n_bins, -1.0e-3
    bins = np.clip(np.floor((tau - first) / width).astype(np.int64), 0, n_bins - 1)
    flat = channel * n_bins + bins
    sums = _histograms(tau, channel, ild, ic, first, width, m, n_bins)
    for row, weights in enumerate((None, tau, ild, ic)):
        expected = np.bincount(flat, weights=weights, minlength=m * n_bins).reshape(m, n_bins)
        np.testing.assert_array_equal(sums[row], expected)

def test_streaming_equals_one_buffer():
    config = BinauralConfig(fs=16000, n_channels=6)
    left, right = _delayed_pair(_noise(8000, seed=3), 4, 3.0)
    whole_state, whole = process_buffer(config, init_state(config), left, right)
    state = init_state(config)
    for start, stop in ((0, 777), (777, 778), (778, 5001), (5001, 8000)):
        state, frame = process_buffer(config, state, left[start:stop], right[start:stop])
    for name in ("gammatone", "lowpass", "nap_tail", "xcorr", "levels", "level_tail"):
        np.testing.assert_allclose(getattr(state, name), getattr(whole_state, name),
                                   rtol=1e-9, atol=1e-14)
    assert state.n_nap == whole_state.n_nap and state.n_samples == whole_state.n_samples
    np.testing.assert_allclose(np.sort(state.looks.tau), np.sort(whole_state.looks.tau))
    assert frame.cues[0].tau == pytest.approx(whole.cues[0].tau)


def test_state_is_not_modified():
    config = BinauralConfig(fs=16000, n_channels=4)
    state = init_state(config)
    before = state.gammatone.copy()
    process_buffer(config, state, _noise(800), _noise(800, seed=1))
    np.testing.assert_array_equal(state.gammatone, before)


# -- binaural cues ----------------------------------------------------------------------------


@pytest.mark.parametrize("itd_ms", [0.3, -0.3, 0.1, -0.65])
def test_itd_and_ild_of_a_lateral_noise_are_recovered(itd_ms):
    itd = itd_ms * 1e-3 * FS  # fractional samples
    ild = 6.0 if itd > 0 else -6.0
    left, right = _delayed_pair(_noise(FS // 2, seed=1), itd, ild)
    cue = analyse(left, right, FS)[-1].cues[0]
    assert abs(cue.tau - itd_ms * 1e-3) < 1.0 / FS  # within one sample at 44.1 kHz
    assert abs(cue.tau - itd_ms * 1e-3) < 0.2 / FS  # in fact within a fifth of one
    np.testing.assert_allclose(cue.ild, ild, atol=0.3)
    assert cue.ic > 0.99 and cue.saliency > 0.9
    assert cue.z.shape == (17,) and cue.z[0] == cue.tau
    np.testing.assert_array_equal(cue.z[1:], cue.ild)


@pytest.mark.parametrize("compression", [0.23, 0.5])
def test_ild_reads_in_physical_db_for_any_compression(compression):
    left, right = _delayed_pair(_noise(FS // 4, seed=2), 5, -9.0)
    cue = analyse(left, right, FS, compression=compression)[-1].cues[0]
    np.testing.assert_allclose(cue.ild, -9.0, atol=0.3)


def test_swapping_the_ears_negates_the_cues():
    left, right = _delayed_pair(_noise(FS // 4, seed=4), 7, 4.0)
    a = analyse(left, right, FS)[-1].cues[0]
    b = analyse(right, left, FS)[-1].cues[0]
    assert b.tau == pytest.approx(-a.tau, abs=1e-7)
    np.testing.assert_allclose(b.ild, -a.ild, atol=1e-6)


def test_two_uncorrelated_sources_give_two_peaks():
    n = FS
    t = np.arange(n) / FS
    # two independent noises, active in alternation (4 Hz raised-cosine envelopes in antiphase)
    envelope = 0.5 * (1 + np.cos(2 * np.pi * 4 * t))
    a_left, a_right = _delayed_pair(_noise(n, seed=10), 0.4e-3 * FS)
    b_left, b_right = _delayed_pair(_noise(n, seed=11), -0.25e-3 * FS)
    left = envelope**2 * a_left + (1 - envelope) ** 2 * b_left
    right = envelope**2 * a_right + (1 - envelope) ** 2 * b_right
    cues = analyse(left, right, FS)[-1].cues
    assert len(cues) == 2
    found = sorted(c.tau for c in cues)
    assert found[0] == pytest.approx(-0.25e-3, abs=1.0 / FS)
    assert found[1] == pytest.approx(0.4e-3, abs=1.0 / FS)
    assert cues[0].saliency >= cues[1].saliency


def test_diffuse_noise_has_low_coherence_and_no_cues():
    left, right = _noise(FS // 2, seed=20), _noise(FS // 2, seed=21)
    frames = analyse(left, right, FS)
    assert all(f.active for f in frames)  # loud enough: the gate is open
    assert all(f.n_looks == 0 and not f.cues for f in frames)
    everything = analyse(left, right, FS, c0=0.0)[-1]
    assert everything.n_looks > 0
    state = init_state(BinauralConfig(fs=FS, c0=0.0))
    state, _ = process_buffer(BinauralConfig(fs=FS, c0=0.0), state, left, right)
    assert np.median(state.looks.ic) < 0.6  # the offset a of the rectified NAP removed
    raw = BinauralConfig(fs=FS, c0=0.0, coherence_floor_removed=False)
    state, _ = process_buffer(raw, init_state(raw), left, right)
    upper = state.looks.channel >= 12
    assert np.median(state.looks.ic[upper]) > 0.9  # Faller & Merimaa's range [a, 1]


def test_a_reflection_lowers_the_coherence():
    x = _noise(FS // 2, seed=5)
    direct_l, direct_r = _delayed_pair(x, 0.3e-3 * FS)
    delay = int(0.004 * FS)  # a reflection 4 ms later from the other side
    refl_l, refl_r = _delayed_pair(np.concatenate([np.zeros(delay), x[:-delay]]),
                                   -0.5e-3 * FS)
    config = BinauralConfig(fs=FS, c0=0.0)

    def median_ic(left, right):
        state, _ = process_buffer(config, init_state(config), left, right)
        return float(np.median(state.looks.ic))

    anechoic = median_ic(direct_l, direct_r)
    reverberant = median_ic(direct_l + 0.7 * refl_l, direct_r + 0.7 * refl_r)
    assert anechoic > 0.99
    assert reverberant < anechoic - 0.02


def test_silence_and_quiet_noise_are_gated():
    silent = analyse(np.zeros(FS // 4), np.zeros(FS // 4), FS)
    assert all(not f.active and not f.cues and f.energy_db < -200 for f in silent)
    quiet = _noise(FS // 4, level=1e-4)  # -80 dB, below the default E0 of -60 dB
    frames = analyse(quiet[3:], quiet[:-3], FS)
    assert all(not f.active and f.n_looks == 0 for f in frames)
    assert frames[0].threshold_db == -60.0
    loud = analyse(quiet[3:] * 1e3, quiet[:-3] * 1e3, FS)  # -20 dB
    assert loud[-1].active and loud[-1].cues


def test_adaptive_gate_follows_a_steady_background():
    background = _noise(8 * FS, seed=6, level=0.01)  # -40 dB
    processor = BinauralProcessor(FS, n_channels=4, gate="adaptive", e0_db=-70.0,
                                  adaptive_margin_db=6.0, adaptive_rise_db_per_s=10.0)
    step = FS // 20
    actives = []
    for start in range(0, background.size, step):
        processor.process(background[start:start + step], background[start:start + step])
        actives.append(processor.last_frame.active)
    assert actives[0] and not actives[-1]  # open at first, closed once adapted
    burst = _noise(step, seed=7, level=0.1)  # a 20 dB louder sound passes the adapted gate
    processor.process(burst, burst)
    assert processor.last_frame.active
    assert processor.last_frame.threshold_db > -70.0


def test_multiple_looks_buffer_forgets_after_looks_s():
    config = BinauralConfig(fs=16000, n_channels=4, looks_s=0.2)
    left, right = _delayed_pair(_noise(8000, seed=8), 3)
    state, _ = process_buffer(config, init_state(config), left, right)
    assert len(state.looks) > 0
    assert state.looks.t.min() > 0.5 - 0.2 - 1e-9
    state, frame = process_buffer(config, state, np.zeros(4000), np.zeros(4000))
    assert len(state.looks) == 0 and not frame.cues


def test_processor_class_streams_and_resets():
    processor = BinauralProcessor(FS, n_channels=8)
    left, right = _delayed_pair(_noise(FS // 4, seed=9), 10)
    cues = []
    for start in range(0, left.size, 2205):
        cues = processor.process(left[start:start + 2205], right[start:start + 2205])
    assert cues and cues[0].tau == pytest.approx(10 / FS, abs=0.2 / FS)
    assert processor.frequencies.shape == (8,)
    processor.reset()
    assert processor.state.n_samples == 0 and processor.last_frame is None


def test_parallel_kernels_give_the_same_result():
    left, right = _delayed_pair(_noise(FS // 8, seed=12), 6, 2.0)
    serial = analyse(left, right, FS)[-1].cues[0]
    parallel = analyse(left, right, FS, parallel=True)[-1].cues[0]
    assert parallel.tau == serial.tau
    np.testing.assert_array_equal(parallel.ild, serial.ild)


def test_bad_input_is_rejected():
    config = BinauralConfig(fs=16000)
    state = init_state(config)
    with pytest.raises(ConfigError, match="same length"):
        process_buffer(config, state, np.zeros(10), np.zeros(11))
    with pytest.raises(ConfigError, match="non-finite"):
        process_buffer(config, state, np.full(10, np.nan), np.zeros(10))
    with pytest.raises(ConfigError, match="1-D"):
        process_buffer(config, state, np.zeros((2, 10)), np.zeros((2, 10)))
    with pytest.raises(ConfigError, match="f_hi"):
        BinauralConfig(fs=16000, f_hi=9000.0)
    with pytest.raises(ConfigError, match="n_channels"):
        BinauralConfig(fs=16000, n_channels=0)
    with pytest.raises(ConfigError, match="c0"):
        BinauralConfig(fs=16000, c0=1.0)
    with pytest.raises(ConfigError, match="gate"):
        BinauralConfig(fs=16000, gate="sometimes")
    assert BinauralConfig(fs=16000).f_hi == pytest.approx(7200.0)
