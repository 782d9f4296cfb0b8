"""Tests of ``impep calibrate binaural --hrir`` and ``impep localise`` (issue 5)."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import scipy.io.wavfile

from impep.experiments.cli import main
from impep.experiments.commands.localise import localise, read_wav
from impep.hardware.binaural_calibration import virtual_calibration
from impep.models.bvm import BVMConfig
from impep.models.sensors.audition import BinauralCalibration
from impep.stimuli.spatial import HRIRSet, render_binaural

FS = 16000


@pytest.fixture(scope="module")
def head():
    directions = np.radians([[t, p] for t in range(-180, 180, 5) for p in (-20, 0, 20)])
    return HRIRSet.spherical_head(FS, directions, n_taps=128)


@pytest.fixture(scope="module")
def calibration_file(tmp_path_factory, head):
    grid = BVMConfig(n_distance=2, rho_min=0.5, rho_max=3.0, d_theta_deg=10, d_phi_deg=30,
                     phi_range_deg=(-15, 15), log_unit=0.1)
    calibration = virtual_calibration(head, grid, duration_s=0.3, per_cell=4, rng=0,
                                      n_channels=8)
    return calibration.save(tmp_path_factory.mktemp("cal") / "cal.npz")


def _wav(path, left, right, fs, dtype=np.int16):
    data = np.column_stack([left, right])
    if dtype == np.int16:
        data = np.round(data * 32767).astype(np.int16)
    else:
        data = data.astype(dtype)
    scipy.io.wavfile.write(path, int(fs), data)
    return path


def _source(theta_deg, fs, seconds=1.0, seed=3):
    x = np.random.default_rng(seed).standard_normal(int(fs * seconds)) * 0.05
    ears = render_binaural(x, fs, np.radians(theta_deg), 0.0)  # spherical head, not the set
    return ears[:, 0], ears[:, 1]


@pytest.mark.parametrize("theta_deg, fs", [(40.0, FS), (-65.0, 22050)])
def test_localise_json_lines(tmp_path, capsys, calibration_file, theta_deg, fs):
    wav = _wav(tmp_path / "source.wav", *_source(theta_deg, fs), fs)
    assert main(["localise", str(wav), "--calibration", str(calibration_file), "--json"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    step = round(0.25 * fs)
    ends = [min(s + step, fs) / fs for s in range(0, fs, step)]
    assert [line["t"] for line in lines] == pytest.approx(ends, abs=1e-6)
    for line in lines[1:]:
        assert set(line) == {"t", "sources"}
        first = line["sources"][0]
        assert set(first) == {"azimuth_deg", "elevation_deg", "distance_m", "probability"}
        assert abs(first["azimuth_deg"] - theta_deg) <= 10.0  # within one 10-degree cell
        assert abs(first["azimuth_deg"]) < 90.0  # front-back tie resolved to the front
        assert 0.5 < first["probability"] <= 1.0
        assert 0.5 <= first["distance_m"] <= 3.0


def test_localise_text_output_and_silence(tmp_path, capsys, calibration_file):
    n = FS // 2
    left, right = _source(30.0, FS, seconds=0.5)
    wav = _wav(tmp_path / "mixed.wav", np.concatenate([np.zeros(n), left]),
               np.concatenate([np.zeros(n), right]), FS)
    assert main(["localise", str(wav), "--calibration", str(calibration_file)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "not informative" in out[1]
    assert "below the noise gate" in out[2]
    assert re.search(r"#1 az\s+\+\d+\.\d deg", out[-1]) and "P(S=1)=" in out[-1]


def test_localise_api_reports_saliency_order(calibration_file):
    calibration = BinauralCalibration.load(calibration_file)
    left, right = _source(-20.0, FS, seconds=0.6)
    windows = localise(left, right, FS, calibration, window_s=0.2)
    assert len(windows) == 3 and windows[-1].active
    source = windows[-1].sources[0]
    assert source.tau_s < 0 and abs(source.azimuth_deg + 20.0) <= 10.0
    saliencies = [s.saliency for s in windows[-1].sources]
    assert saliencies == sorted(saliencies, reverse=True)


def test_read_wav_scales_integer_and_float_files(tmp_path):
    x = np.linspace(-0.5, 0.5, 100)
    left, right, fs = read_wav(_wav(tmp_path / "a.wav", x, -x, 8000))
    np.testing.assert_allclose(left, x, atol=1e-4)
    np.testing.assert_allclose(right, -x, atol=1e-4)
    left, _, _ = read_wav(_wav(tmp_path / "b.wav", x, x, 8000, dtype=np.float32))
    np.testing.assert_allclose(left, x, atol=1e-7)
    assert fs == 8000.0


def test_localise_errors_exit_2(tmp_path, capsys, calibration_file):
    mono = tmp_path / "mono.wav"
    scipy.io.wavfile.write(mono, FS, np.zeros(100, np.int16))
    assert main(["localise", str(mono), "--calibration", str(calibration_file)]) == 2
    assert "two-channel" in capsys.readouterr().err
    low = _wav(tmp_path / "low.wav", np.zeros(800), np.zeros(800), 8000)
    assert main(["localise", str(low), "--calibration", str(calibration_file)]) == 2
    assert "highest channel" in capsys.readouterr().err
    assert main(["localise", str(low), "--calibration", str(tmp_path / "none.npz")]) == 2
    assert "not found" in capsys.readouterr().err


def test_calibrate_binaural_from_a_sofa_file(tmp_path, capsys, head):
    sofa = head.to_sofa(tmp_path / "head.sofa")
    out = tmp_path / "cal.npz"
    status = main(["calibrate", "binaural", "--hrir", str(sofa), "--out", str(out),
                   "--n-distance", "1", "--rho-max", "2.0", "--log-unit", "0.1",
                   "--d-theta-deg", "60", "--d-phi-deg", "30", "--phi-min-deg", "-15",
                   "--phi-max-deg", "15", "--channels", "4", "--duration-s", "0.3",
                   "--per-cell", "1", "--seed", "7"])
    assert status == 0
    text = capsys.readouterr().out
    assert "not informative" in text and str(out) in text
    calibration = BinauralCalibration.load(out)
    assert calibration.calibrated.all() and calibration.meta["seed"] == 7
    assert calibration.meta["hrir_file"] == str(sofa)
    assert main(["calibrate", "binaural", "--out", str(out)]) == 2
    assert "--hrir" in capsys.readouterr().err
