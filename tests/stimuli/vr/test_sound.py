"""Binaural microphone signals of a virtual room: ITD, distance, schedules, reflections."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal
from scipy.io import wavfile

from impep.stimuli.spatial import HEAD_RADIUS_M, SPEED_OF_SOUND_M_S, HRIRSet, woodworth_itd
from impep.stimuli.vr import HeadPose, render_ears, scene_from_dict, source_signal
from impep.stimuli.vr.sound import P_REF_PA, image_sources

FS = 44100.0
HEAD = HeadPose(position=(0.0, 1.5, 0.0))
QUIET = {"ambient_noise_db_spl": None}


def _scene(position, signal=None, **extra):
    source = {"name": "s", "position": list(position),
              "signal": signal or {"kind": "noise", "colour": "white"}, "level_db_spl": 70.0}
    source.update(extra)
    return scene_from_dict({"sources": [source], "acoustics": QUIET})


def _lag(a: np.ndarray, b: np.ndarray, max_lag: int) -> float:
    # lag k (samples, sub-sample by parabola) maximising sum_n a[n] b[n + k]
    full = scipy.signal.correlate(b, a, mode="full", method="fft")
    centre = len(a) - 1
    window = full[centre - max_lag: centre + max_lag + 1]
    k = int(np.argmax(window))
    y0, y1, y2 = window[k - 1], window[k], window[k + 1]
    return k - max_lag + 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)


@pytest.mark.parametrize("azimuth_deg", [40.0, -25.0, 70.0])
def test_a_source_at_a_known_azimuth_gives_the_spherical_head_itd(azimuth_deg):
    theta = np.radians(azimuth_deg)
    position = [1.5 * np.sin(theta), 1.5, 1.5 * np.cos(theta)]
    ears = render_ears(_scene(position), HEAD, 0.2, 22050, FS).astype(float)
    # Woodworth's ITD is the high-frequency limit: the head-shadow filters add an interaural
    # group delay falling as 1/f^2 (stimuli.spatial), about 10 us left at 6-14 kHz
    sos = scipy.signal.butter(6, [6000, 14000], btype="band", fs=FS, output="sos")
    left, right = (scipy.signal.sosfiltfilt(sos, ears[:, k]) for k in range(2))
    itd = _lag(left, right, 60) / FS  # right lags left by the ITD (t_right - t_left)
    expected = float(woodworth_itd(theta))
    assert np.sign(itd) == np.sign(azimuth_deg)  # positive when the left ear leads
    assert itd == pytest.approx(expected, abs=20e-6)
    # and the near ear is the louder one
    assert (np.std(left) > np.std(right)) == (azimuth_deg > 0)


def test_propagation_delay_and_inverse_distance_attenuation():
    rms, lags = [], []
    for distance in (1.0, 2.0):
        scene = _scene([0.0, 1.5, distance])
        ears = render_ears(scene, HEAD, 0.5, 8820, FS).astype(float)
        emitted = source_signal(scene, scene.sources[0], 0.5, 8820, FS)
        rms.append(np.sqrt(np.mean(ears**2)))
        lags.append(_lag(emitted, ears[:, 0], 400))
    assert rms[0] / rms[1] == pytest.approx(2.0, rel=0.03)
    for distance, lag in zip((1.0, 2.0), lags, strict=True):
        # straight ahead each ear hears the centre's delay r/c, plus the constant a/c that
        # stimuli.spatial.render_binaural adds to keep both ears causal
        expected = (distance + HEAD_RADIUS_M) / SPEED_OF_SOUND_M_S
        assert lag / FS == pytest.approx(expected, abs=1.5 / FS)


def test_a_tone_has_its_level_at_one_metre_exactly():
    scene = _scene([0.0, 1.5, 1.0], signal={"kind": "tone", "frequency_hz": 441.0},
                   level_db_spl=80.0)
    emitted = source_signal(scene, scene.sources[0], 1.0, 44100, FS)
    assert np.sqrt(np.mean(emitted**2)) == pytest.approx(P_REF_PA * 10**4, rel=1e-6)


def test_schedules_switch_sources_on_and_off_with_ramps():
    scene = _scene([0.5, 1.5, 1.5], schedule=[[0.2, 0.4]], ramp_s=0.01)
    ears = render_ears(scene, HEAD, 0.0, int(0.6 * FS), FS).astype(float)
    energy = lambda a, b: np.sqrt(np.mean(ears[int(a * FS):int(b * FS)] ** 2))  # noqa: E731
    assert energy(0.0, 0.19) == 0.0 and energy(0.43, 0.6) == 0.0
    assert energy(0.22, 0.38) > 1e-3


def test_consecutive_buffers_join_seamlessly_even_with_a_turning_head():
    scene = _scene([0.8, 1.5, 1.2])

    def turning(t):
        from impep.stimuli.vr.pose import head_rotation

        pan = np.radians(90.0) * t  # 90 deg/s
        return (np.broadcast_to(HEAD.origin, (len(t), 3)),
                np.stack([head_rotation(p, 0.0) for p in pan]))

    whole = render_ears(scene, turning, 1.0, 4410, FS)
    parts = np.concatenate([render_ears(scene, turning, 1.0 + k * 0.05, 2205, FS)
                            for k in range(2)])
    assert np.max(np.abs(whole)) > 1e-3
    np.testing.assert_allclose(parts, whole, atol=2e-7)


def test_first_order_reflections_add_the_floor_echo_at_the_image_path_delay():
    position = np.array([0.0, 1.5, 1.5])
    plain = _scene(position)
    emitted = source_signal(plain, plain.sources[0], 0.3, 13230, FS)
    direct = render_ears(plain, HEAD, 0.3, 13230, FS, reflections=False)[:, 0].astype(float)
    echoed = render_ears(plain, HEAD, 0.3, 13230, FS, reflections=True)[:, 0].astype(float)
    residual = echoed - direct
    images = image_sources(plain.room, position, plain.acoustics.wall_reflection)
    floor = images[3][0]  # mirror in the floor (Y min)
    assert floor[1] == pytest.approx(-1.5)
    delay = np.linalg.norm(floor - HEAD.origin) / SPEED_OF_SOUND_M_S
    lag = _lag(emitted, residual, 800) / FS
    # the strongest single echo at this spot is the floor's (nearest wall); ear offset ~a/c
    assert lag == pytest.approx(delay, abs=HEAD_RADIUS_M / SPEED_OF_SOUND_M_S + 2 / FS)
    assert np.std(echoed) > np.std(direct)


def test_a_user_wav_file_is_played_at_its_level_and_looped(tmp_path):
    t = np.arange(int(0.25 * 22050)) / 22050
    wavfile.write(tmp_path / "beep.wav", 22050, (0.3 * np.sin(2 * np.pi * 500 * t) * 32767)
                  .astype(np.int16))
    scene = scene_from_dict({"sources": [{"name": "w", "position": [0.0, 1.5, 1.0],
                                          "signal": {"kind": "wav",
                                                     "path": str(tmp_path / "beep.wav")},
                                          "level_db_spl": 74.0}], "acoustics": QUIET})
    emitted = source_signal(scene, scene.sources[0], 0.0, int(FS), FS)
    assert np.sqrt(np.mean(emitted**2)) == pytest.approx(P_REF_PA * 10**3.7, rel=0.02)
    period = 2 * len(t)  # 22.05 kHz resampled to 44.1 kHz
    np.testing.assert_allclose(emitted[100:1000], emitted[period + 100:period + 1000],
                               atol=1e-3 * np.max(np.abs(emitted)))


def test_speech_like_noise_is_modulated_at_the_syllable_rate_and_seeded():
    scene = _scene([0.0, 1.5, 1.0], signal={"kind": "speech", "syllable_rate_hz": 4.0})
    x = source_signal(scene, scene.sources[0], 0.0, int(8 * FS), FS)
    envelope = np.sqrt(np.convolve(x**2, np.ones(441) / 441, mode="same"))[::441]  # 100 Hz
    spectrum = np.abs(np.fft.rfft(envelope - envelope.mean()))
    freqs = np.fft.rfftfreq(len(envelope), 0.01)
    band = (freqs > 1.0) & (freqs < 10.0)
    assert spectrum[band].sum() > 2 * spectrum[freqs > 15.0].sum()
    again = source_signal(scene, scene.sources[0], 2.0, 1000, FS)
    np.testing.assert_allclose(again, x[int(2 * FS):int(2 * FS) + 1000], rtol=0, atol=1e-12)
    other = scene_from_dict({**scene.model_dump(), "seed": 1})
    assert not np.allclose(source_signal(other, other.sources[0], 2.0, 1000, FS), again)


def test_an_hrir_set_can_replace_the_spherical_head():
    grid = np.column_stack([np.radians(np.arange(-90, 91, 10.0)), np.zeros(19)])
    hrirs = HRIRSet.spherical_head(FS, grid)
    theta = np.radians(30.0)
    scene = _scene([1.5 * np.sin(theta), 1.5, 1.5 * np.cos(theta)])
    ears = render_ears(scene, HEAD, 0.2, 8820, FS, hrirs=hrirs).astype(float)
    assert np.std(ears[:, 0]) > 1.3 * np.std(ears[:, 1])


def test_ambient_noise_is_uncorrelated_between_the_ears_at_its_level():
    scene = scene_from_dict({"acoustics": {"ambient_noise_db_spl": 50.0}})
    ears = render_ears(scene, HEAD, 0.0, 44100, FS).astype(float)
    assert np.sqrt(np.mean(ears**2, axis=0)) == pytest.approx(
        [P_REF_PA * 10**2.5] * 2, rel=0.05)
    assert abs(np.corrcoef(ears[:, 0], ears[:, 1])[0, 1]) < 0.05


def test_a_scene_can_name_a_sofa_file_of_hrirs(tmp_path):
    grid = np.column_stack([np.radians(np.arange(-90, 91, 10.0)), np.zeros(19)])
    HRIRSet.spherical_head(FS, grid).to_sofa(tmp_path / "head.sofa")
    theta = np.radians(-40.0)
    (tmp_path / "room.toml").write_text(
        "[acoustics]\nhrir_file = \"head.sofa\"\nambient_noise_db_spl = 0.0\n\n[[sources]]\n"
        f"name = \"s\"\nposition = [{1.5 * np.sin(theta)}, 1.5, {1.5 * np.cos(theta)}]\n"
        "signal = { kind = \"noise\", colour = \"white\" }\n")
    from impep.stimuli.vr import load_scene

    scene = load_scene(tmp_path / "room.toml")
    assert scene.acoustics.hrir_file == str((tmp_path / "head.sofa").resolve())
    ears = render_ears(scene, HEAD, 0.2, 4410, FS).astype(float)
    assert np.std(ears[:, 1]) > 1.3 * np.std(ears[:, 0])  # source on the right
    direct = render_ears(scene, HEAD, 0.2, 4410, FS, hrirs=HRIRSet.from_sofa(
        tmp_path / "head.sofa")).astype(float)
    np.testing.assert_allclose(ears, direct, atol=1e-7)
