"""``impep stimulus preview|movie|audio|list``: outputs match the stimulus generators."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from PIL import Image

from impep.experiments import cli
from impep.experiments.commands import stimulus as stimulus_command
from impep.experiments.commands.stimulus import resolve_source
from impep.experiments.protocol import load_protocol
from impep.experiments.runner import build_stimulus, derive_seed, make_trial_list
from impep.models.errors import ConfigError
from impep.stimuli.audio import audio_preset, level_db_spl, panned_noise, read_wav
from impep.stimuli.gratings import aperture_array, visual_preset


def _run(capsys, *args):
    status = cli.main(["stimulus", *args])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def test_preview_of_a_preset_is_the_generator_frame(tmp_path, capsys):
    out = tmp_path / "frame.png"
    status, text, _ = _run(capsys, "preview", "exp1-symmetric-45-right", "--frame", "7",
                           "--out", str(out))
    assert status == 0 and "exact" in text and "loop jump" in text
    with Image.open(out) as image:
        pixels = np.asarray(image)
        meta = json.loads(image.text["impep"])
    expected = aperture_array("thesis-crt", visual_preset("exp1-symmetric-45-right")).frame(
        7, "grey")
    np.testing.assert_array_equal(pixels, expected)
    assert meta["source"] == "exp1-symmetric-45-right" and meta["frame"] == 7


def test_preview_of_a_protocol_trial_follows_the_session_order(tmp_path, capsys):
    out = tmp_path / "trial.png"
    status, text, _ = _run(capsys, "preview", "exp1-aperture-coherence", "--trial", "4",
                           "--participant", "07", "--time", "0.5", "--out", str(out))
    assert status == 0
    protocol = load_protocol("exp1-aperture-coherence")
    seed = derive_seed(protocol.seed, protocol.task, "07", "1")
    trial = make_trial_list(protocol, seed)[3]
    frames = build_stimulus(protocol, trial).visual_frames()
    with Image.open(out) as image:
        np.testing.assert_array_equal(np.asarray(image), frames.at(0.5, "grey"))
        meta = json.loads(image.text["impep"])
    assert meta["trial"]["number"] == 4 and meta["session_seed"] == seed
    assert trial.condition in text


def test_preview_variants(tmp_path, capsys):
    status, _, _ = _run(capsys, "preview", "exp3-plaid-up", "--fixation", "--out",
                        str(tmp_path / "cue.png"))
    assert status == 0
    with Image.open(tmp_path / "cue.png") as image:
        assert len(np.unique(np.asarray(image))) <= 8     # background and the fixation dot
    status, text, _ = _run(capsys, "preview", "exp3-plaid-up", "--stretch", "--out",
                           str(tmp_path / "s.png"))
    assert status == 0 and "stretched" in text
    with Image.open(tmp_path / "s.png") as image:
        pixels = np.asarray(image)
    assert pixels.max() > 200 and pixels.min() < 10    # light/dark bars and the fixation dot
    status, _, _ = _run(capsys, "preview", "exp1-symmetric-45-right", "--display", "lcd-60hz",
                        "--out", str(tmp_path / "lcd.png"))
    with Image.open(tmp_path / "lcd.png") as image:
        assert image.size == (1920, 1080)


def test_movie_gif_keeps_the_frame_rate_on_average(tmp_path, capsys):
    out = tmp_path / "m.gif"
    status, text, _ = _run(capsys, "movie", "prerun-ambiguity", "--trial", "2",
                           "--duration-s", "0.5", "--scale", "0.25", "--out", str(out))
    assert status == 0
    meta = json.loads((tmp_path / "m.gif.json").read_text())
    assert meta["fixation_frames"] == 31                  # 1 s of cue at 31.25 frames/s
    with Image.open(out) as image:
        n = image.n_frames
        durations = []
        for k in range(n):
            image.seek(k)
            durations.append(image.info["duration"])
    # Pillow merges the identical cue frames into one, keeping their total delay
    assert n == 1 + 16 and image.size == (256, 192)
    assert sum(durations) == pytest.approx(1000 * (31 + 16) / 31.25, abs=10)
    assert durations[0] == pytest.approx(1000 * 31 / 31.25, abs=10)
    assert "averaging" in text


def test_movie_mp4_has_every_frame(tmp_path, capsys):
    import cv2

    out = tmp_path / "m.mp4"
    status, _, _ = _run(capsys, "movie", "exp2-asymmetric-45-23-down", "--duration-s", "1",
                        "--scale", "0.5", "--out", str(out))
    assert status == 0
    capture = cv2.VideoCapture(str(out))
    assert capture.get(cv2.CAP_PROP_FPS) == pytest.approx(31.25)
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 32
    capture.release()


def test_audio_of_a_preset_and_of_a_protocol_trial(tmp_path, capsys):
    out = tmp_path / "a.wav"
    status, text, _ = _run(capsys, "audio", "one-direction-left-to-right", "--duration-s", "2",
                           "--sample-rate-hz", "16000", "--calibration-db-spl", "95",
                           "--seed", "4", "--out", str(out), "--format", "float32")
    assert status == 0 and "60.0 dB SPL" in text
    signal, fs = read_wav(out)
    expected = panned_noise(audio_preset("one-direction-left-to-right").replace(
        duration_s=2.0, sample_rate_hz=16000, calibration_db_spl=95.0), seed=4)
    np.testing.assert_allclose(signal, expected.signal, atol=1e-6)
    assert fs == 16000 and level_db_spl(signal, 95.0) == pytest.approx(60.0, abs=1e-4)
    meta = json.loads((tmp_path / "a.wav.json").read_text())
    assert meta["audio"]["seed"] == 4

    status, text, _ = _run(capsys, "audio", "context-visual-on-auditory", "--trial", "3",
                           "--orientation=-45/+45", "--duration-s", "1", "--binaural",
                           "--out", str(tmp_path / "b.wav"))
    assert status == 0 and "level not set" in text and "binaural" in text
    signal, _ = read_wav(tmp_path / "b.wav")
    assert signal.shape == (44100, 2)


def test_resolve_source_matches_the_runner():
    resolved = resolve_source("context-auditory-on-visual", trial=5, orientation="-23/+45")
    protocol = load_protocol("context-auditory-on-visual")
    seed = derive_seed(protocol.seed, protocol.task, "01", "1")
    trial = make_trial_list(protocol, seed, dependency={"orientation": "-23/+45"})[4]
    assert resolved.audio_seed == trial.seed and resolved.fixation_s == 1.0
    if trial.visual_direction != "none":
        assert resolved.frames.params.angles_deg == (-23.0, 45.0)


@pytest.mark.parametrize(("args", "message"), [
    (["preview", "no-such-thing", "--out", "x.png"], "neither a stimulus preset"),
    (["preview", "exp1-aperture-coherence", "--trial", "999", "--out", "x.png"], "--trial"),
    (["preview", "alternating-left-to-right", "--out", "x.png"], "no visual stimulus"),
    (["audio", "exp3-plaid-up", "--out", "x.wav"], "no sound"),
    (["preview", "context-visual-on-auditory", "--out", "x.png"], "--orientation"),
    (["preview", "exp3-plaid-up", "--frame", "5000", "--out", "x.png"], "frame index"),
    (["preview", "exp3-plaid-up", "--out", "x.jpg"], ".png"),
    (["movie", "exp3-plaid-up", "--out", "x.avi"], ".gif or .mp4"),
    (["preview", "exp3-plaid-up", "--trial", "2", "--out", "x.png"], "single trial"),
])
def test_bad_requests_are_one_line_errors(tmp_path, capsys, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    status, _, err = _run(capsys, *args)
    assert status == 2 and message in err and err.count("\n") == 1


def test_the_orientation_advice_can_be_typed(tmp_path, capsys):
    """The example the error gives is a command line argparse accepts
    (``--orientation -45/+45`` is refused: the value starts with '-')."""
    out = str(tmp_path / "x.png")
    status, _, err = _run(capsys, "preview", "context-visual-on-auditory", "--out", out)
    assert status == 2
    advice = re.search(r"e\.g\. (--orientation=\S+)\)", err)
    assert advice, err
    status, text, err = _run(capsys, "preview", "context-visual-on-auditory", advice.group(1),
                             "--out", out)
    assert status == 0, err
    with Image.open(out) as image:
        assert json.loads(image.text["impep"])["trial"]["orientation"] == "-45/+45"
    with pytest.raises(SystemExit):
        cli.main(["stimulus", "preview", "--help"])
    assert "--orientation=-45/+45" in " ".join(capsys.readouterr().out.split())


def test_trial_zero_is_out_of_range_not_trial_one(tmp_path, capsys):
    """``--trial 0`` used to show trial 1 (``trial or 1``)."""
    out = tmp_path / "x.png"
    status, _, err = _run(capsys, "preview", "exp1-aperture-coherence", "--trial", "0",
                          "--out", str(out))
    assert status == 2 and "--trial must be within [1, 48]" in err and "got 0" in err
    assert not out.exists()
    with pytest.raises(ConfigError, match="got 0"):
        resolve_source("exp1-aperture-coherence", trial=0)
    assert resolve_source("exp1-aperture-coherence").metadata["trial"]["number"] == 1


@pytest.mark.parametrize("action, source, name", [
    ("preview", "exp3-plaid-up", "f.png"),
    ("movie", "exp3-plaid-up", "f.gif"),
    ("audio", "alternating-left-to-right", "f.wav"),
])
def test_out_is_checked_before_anything_is_rendered(tmp_path, capsys, monkeypatch, action,
                                                    source, name):
    """``--out`` under a file, or naming a folder, is one line, exit 2,
    before the stimulus is resolved or rendered."""
    def not_now(*args, **kwargs):
        raise AssertionError("the stimulus was resolved before --out was checked")

    monkeypatch.setattr(stimulus_command, "resolve_source", not_now)
    (tmp_path / "file").write_text("x")
    (tmp_path / name).mkdir()
    for out, message in ((tmp_path / "file" / name, "file is a file, not a folder"),
                         (tmp_path / name, "must be a file, but this is a folder")):
        status, _, err = _run(capsys, action, source, "--out", str(out))
        assert status == 2 and message in err and err.count("\n") == 1, err


def test_a_period_below_two_pixels_is_refused(tmp_path, capsys):
    """A protocol grating of 0.0001 deg is not previewed as noise."""
    text = load_protocol("exp1-aperture-coherence").source_path.read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("period_deg = 1.1", "period_deg = 0.0001"))
    status, _, err = _run(capsys, "preview", str(bad), "--out", str(tmp_path / "x.png"))
    assert status == 2 and "period_deg must be >= 0.1263 deg" in err and err.count("\n") == 1
    assert not (tmp_path / "x.png").exists()


def test_list_and_bare_command(capsys):
    status, text, _ = _run(capsys, "list")
    assert status == 0
    for name in ("thesis-crt", "exp1-symmetric-45-right", "exp3-plaid-up",
                 "alternating-left-to-right", "prerun-ambiguity: 8 trials"):
        assert name in text
    assert cli.main(["stimulus"]) == 2
