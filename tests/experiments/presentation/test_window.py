"""The ``window`` backend under Xvfb with keys injected by xdotool: the recorded time line
matches the injected presses within one frame; frame schedule, key repeat, focus loss, Escape
pause/quit and resume (thesis Fig. 3.3, sec. 3.2.2)."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

from impep.analysis.schema import BEH_COLUMNS, EVENTS_COLUMNS, read_table
from impep.experiments.presentation.timing import frame_statistics
from impep.experiments.responses import ResponseTimeline


@pytest.fixture(autouse=True)
def _helpers(helpers):
    global impep_command, journal_records, wait_for, write_protocol
    impep_command, journal_records = helpers.impep_command, helpers.journal_records
    wait_for, write_protocol = helpers.wait_for, helpers.write_protocol


def _session(tmp_path, protocol, x11, *extra):
    log = open(tmp_path / "impep.log", "a")
    process = subprocess.Popen(impep_command("run", str(protocol), "--backend", "window",
                                             "--participant", "01", "--data",
                                             str(tmp_path / "data"), "--no-progress", *extra),
                               env=x11.env, stdout=log, stderr=subprocess.STDOUT)
    return process


def _journal(tmp_path, task):
    return tmp_path / "data" / "sub-01" / "ses-1" / f"sub-01_ses-1_task-{task}_journal.jsonl"


def _wait_record(journal, predicate, what, timeout=60.0, process=None):
    def found():
        if process is not None and process.poll() is not None:
            raise AssertionError(f"impep exited ({process.returncode}) while waiting for {what}")
        return next((r for r in journal_records(journal) if predicate(r)), None)

    return wait_for(found, timeout, what)


class Injector:
    """Key presses through xdotool, each bracketed by monotonic times."""

    def __init__(self, x11):
        self.x11 = x11
        self.events: list[tuple[float, float, str, bool]] = []

    def key(self, key: str, down: bool) -> None:
        before, after = self.x11.xdotool("keydown" if down else "keyup", key)
        self.events.append((before, after, key, down))

    def focus(self, window: int) -> tuple[float, float]:
        return self.x11.focus(window)


def _recorded_timeline(tmp_path, task, trial):
    beh_path = tmp_path / "data" / "sub-01" / "ses-1" / "beh" / \
        f"sub-01_ses-1_task-{task}_run-1_beh.tsv"
    events_path = beh_path.with_name(beh_path.name.replace("_beh", "_events"))
    beh = read_table(beh_path, BEH_COLUMNS)
    events = read_table(events_path, EVENTS_COLUMNS)
    row = beh[beh.trial == trial].iloc[0]
    onset = float(row.stimulus_onset)
    responses = events[(events.trial == trial) & (events.trial_type == "response")]
    intervals = [(float(r.onset) - onset, float(r.onset) - onset + float(r.duration),
                  str(r.response)) for r in responses.itertuples()]
    return ResponseTimeline.from_intervals(intervals, float(row.stimulus_duration)), row


def _compare(recorded: ResponseTimeline, expected: ResponseTimeline, tolerance: float) -> None:
    assert [i.state for i in recorded.intervals] == [i.state for i in expected.intervals], (
        recorded.intervals, expected.intervals)
    for got, want in zip(recorded.intervals, expected.intervals, strict=True):
        assert abs(got.start_s - want.start_s) <= tolerance, (got, want)
        assert abs(got.end_s - want.end_s) <= tolerance, (got, want)


def test_time_line_matches_injected_keys_within_one_frame(tmp_path, xvfb):
    protocol = write_protocol(tmp_path, name="window-keys", display="crt-62.5hz",
                              fixation_s=0.5, stimulus_s=4.0)
    task = "windowkeys"
    journal = _journal(tmp_path, task)
    process = _session(tmp_path, protocol, xvfb)
    try:
        calibration = _wait_record(journal, lambda r: r.get("event") == "calibration",
                                   "calibration", process=process)
        window = xvfb.window_id()
        time.sleep(0.3)
        xvfb.xdotool("key", "space")                       # past the instructions
        inject = {1: Injector(xvfb), 2: Injector(xvfb)}
        focus_lost: tuple[float, float] | None = None
        for trial in (1, 2):
            _wait_record(journal, lambda r, n=trial: r.get("event") == "fixation-onset"
                         and r.get("trial") == n, f"trial {trial}", process=process)
            time.sleep(0.7)                                # the 0.5 s fixation
            keys = inject[trial]
            if trial == 1:
                keys.key("q", True)
                time.sleep(0.9)                            # longer than the repeat delay
                keys.key("q", False)
                time.sleep(0.3)
                keys.key("p", True)
                time.sleep(0.3)
                keys.key("q", True)                        # both keys held
                time.sleep(0.4)
                keys.key("p", False)
                time.sleep(0.3)
                keys.key("q", False)
            else:
                keys.key("p", True)
                time.sleep(0.4)
                focus_lost = keys.focus(0)                 # nobody has the focus
                time.sleep(0.3)
                keys.key("p", False)                       # never reaches the window
                time.sleep(0.2)
                keys.focus(window)
                time.sleep(0.3)
                keys.key("q", True)
                time.sleep(0.5)
                keys.key("q", False)
            _wait_record(journal, lambda r, n=trial: r.get("event") == "done"
                         and r.get("trial") == n, f"trial {trial} written", process=process)
        time.sleep(0.3)
        xvfb.xdotool("key", "space")                       # the end screen
        assert process.wait(30) == 0, (tmp_path / "impep.log").read_text()[-3000:]
    finally:
        if process.poll() is None:
            process.kill()
    measured = calibration["result"]["measured"]
    assert measured["key_clock"] == "x-server"
    assert measured["grey_levels_exact"] is True          # all 256 levels reach the screen
    assert measured["pacing"] == "software" and measured["vsync_effective"] is False
    notes = {r["trial"]: r for r in journal_records(journal) if r.get("event") == "presentation"}
    period = 1.0 / 62.5
    for trial in (1, 2):
        note = notes[trial]
        # 31.25 frames/s on 62.5 Hz: each frame held 2 refreshes; 4 s = 250 refreshes; a late
        # flip skips the refreshes it missed, so the stimulus ends on time
        assert note["refreshes_per_frame"] == 2 and note["n_refreshes"] == 250
        flips = note["stimulus_onset"] + np.asarray(note["flips_us"]) * 1e-6
        stats = frame_statistics(flips, period)
        # (timings are those of a shared, busy machine under Xvfb: only coarse bounds here;
        # impep bench presentation reports them)
        assert 125 <= len(flips) <= 251
        assert flips[-1] - flips[0] == pytest.approx(4.0, abs=0.1)
        recorded, row = _recorded_timeline(tmp_path, task, trial)
        # the trial row: measured refresh intervals, dropped frames and their flag
        assert row.dropped_frames == stats.dropped
        assert row.frame_interval_mean == pytest.approx(stats.mean_s, abs=3e-6)
        assert row.frame_interval_sd == pytest.approx(stats.sd_s, abs=3e-6)
        assert row.frame_interval_max == pytest.approx(stats.max_s, abs=3e-6)
        assert row.frame_timing == ("flagged" if stats.dropped > 0 else "ok")
        assert row.focus_losses == (1 if trial == 2 else 0)
        assert pd.isna(row.audio_onset_offset)                 # no sound in this protocol
        # the expected time line from the injected presses (bracket midpoints) on the
        # recorded stimulus onset; the keys released by the focus loss end at the loss
        events = [((a + b) / 2, key, down) for a, b, key, down in inject[trial].events]
        slack = max(b - a for a, b, _, _ in inject[trial].events) / 2
        if trial == 2:
            events = [e for e in events if not (e[1] == "p" and not e[2])]
            events.append(((focus_lost[0] + focus_lost[1]) / 2, "p", False))
            events.sort()
        expected = ResponseTimeline.from_key_events(events, 4.0, onset_s=note["stimulus_onset"])
        _compare(recorded, expected, tolerance=period + slack + 0.002)
        assert recorded.intervals[0].state == "none"      # the presses fell in the stimulus
    keys_1 = notes[1]["keys"]
    q_downs = [k for k in keys_1 if k[1] == "q" and k[2] == 1]
    assert len(q_downs) > 2                               # auto-repeat arrived and was kept
    assert _recorded_timeline(tmp_path, task, 1)[1].key_repeats == len(q_downs) - 2
    assert any(i.state == "both" for i in _recorded_timeline(tmp_path, task, 1)[0].intervals)
    assert [f[1] for f in notes[2]["focus"]] == [0, 1]    # lost, then regained


def test_escape_pauses_repeats_quits_and_the_session_resumes(tmp_path, xvfb):
    # the thesis CRT: 125 Hz, each 31.25 frames/s frame held 4 refreshes
    protocol = write_protocol(tmp_path, name="window-escape", display="thesis-crt",
                              fixation_s=0.5, stimulus_s=2.0)
    task = "windowescape"
    journal = _journal(tmp_path, task)
    process = _session(tmp_path, protocol, xvfb)
    try:
        _wait_record(journal, lambda r: r.get("event") == "calibration", "calibration",
                     process=process)
        time.sleep(0.3)
        xvfb.xdotool("key", "space")
        _wait_record(journal, lambda r: r.get("event") == "fixation-onset", "trial 1",
                     process=process)
        time.sleep(1.0)
        xvfb.xdotool("key", "Escape")                      # pause ...
        _wait_record(journal, lambda r: r.get("event") == "presentation-aborted",
                     "the abandoned trial", process=process)
        time.sleep(0.3)
        xvfb.xdotool("key", "space")                       # ... and repeat the trial
        time.sleep(1.0)
        xvfb.xdotool("key", "Escape")                      # pause again ...
        wait_for(lambda: sum(r.get("event") == "presentation-aborted"
                             for r in journal_records(journal)) == 2, 20, "second pause")
        time.sleep(0.3)
        xvfb.xdotool("key", "Escape")                      # ... and confirm quitting
        assert process.wait(30) == 130  # a stop, like Ctrl-C, not bad input
    finally:
        if process.poll() is None:
            process.kill()
    assert "quit with Escape" in (tmp_path / "impep.log").read_text()
    records = journal_records(journal)
    assert [r["trial"] for r in records if r.get("event") == "interrupted"] == [1]
    assert not any(r.get("event") == "done" for r in records)
    process = _session(tmp_path, protocol, xvfb, "--resume")
    try:
        wait_for(lambda: sum(r.get("event") == "calibration"
                             for r in journal_records(journal)) == 2, 60, "calibration")
        time.sleep(0.3)
        xvfb.xdotool("key", "space")
        _wait_record(journal, lambda r: r.get("event") == "done" and r.get("trial") == 2,
                     "trial 2 written", process=process)
        time.sleep(0.3)
        xvfb.xdotool("key", "space")
        assert process.wait(30) == 0, (tmp_path / "impep.log").read_text()[-3000:]
    finally:
        if process.poll() is None:
            process.kill()
    beh = read_table(tmp_path / "data" / "sub-01" / "ses-1" / "beh" /
                     f"sub-01_ses-1_task-{task}_run-1_beh.tsv", BEH_COLUMNS)
    assert beh.trial.tolist() == [1, 2] and beh.attempt.tolist() == [2, 1]
    assert (beh.percent_none == 100.0).all()              # nobody pressed anything
    notes = [r for r in journal_records(journal) if r.get("event") == "presentation"]
    assert [n["refreshes_per_frame"] for n in notes] == [4, 4]
    assert [n["n_refreshes"] for n in notes] == [250, 250]


# --------------------------------------------------------------- the backend's logic, no X


AUDIO = """
[fixed]
audio_motion = "alternating-lr"
[stimulus.audio]
generator = "panned_noise"
[stimulus.audio.params]
segment_s = 1.0
sample_rate_hz = 8000
"""


class FakeTexture:
    def __init__(self, image):
        self.image = image
        self.width, self.height = image.shape[1], image.shape[0]


class FakeScreen:
    """The Screen API on a simulated clock: flips advance it by one refresh (two for the flips
    listed in ``late``); scripted key events are delivered by ``poll``."""

    def __init__(self, display, options, on_key, on_focus, *, late=()):
        self.period = 1.0 / display.refresh_hz
        self.t = 10.0
        self.on_key, self.on_focus = on_key, on_focus
        self.width, self.height = display.width_px, display.height_px
        self.renderer, self.key_clock, self._x_offset, self.pacer = "fake", "fake", None, None
        self.script: list[tuple[float, str, bool]] = []
        self.late = set(late)
        self.flips: list[tuple[float, object]] = []
        self.current = None

    def clock(self):
        return self.t

    def at(self, offset, key, down):
        self.script.append((self.t + offset, key, down))
        self.script.sort()

    def texture(self, image, smooth=False):
        return FakeTexture(np.array(image))

    def update_texture(self, texture, image):
        texture.image = np.array(image)

    def release(self, texture):
        pass

    def show(self, texture, size=None, background_grey=None):
        self.current = texture

    def show_text(self, text, **kwargs):
        self.current = text

    def flip(self):
        self.t += self.period * (2 if len(self.flips) in self.late else 1)
        self.flips.append((self.t, self.current))
        return self.t

    def poll(self):
        while self.script and self.script[0][0] <= self.t:
            t, key, down = self.script.pop(0)
            if key == "focus":
                self.on_focus(t, down)
            else:
                self.on_key(t, key, down)

    def calibrate(self, n, nominal):
        return {"vsync_effective": True, "measured_period_s": nominal, "pacing": "vsync",
                "grey_levels_exact": True}

    def close(self):
        pass


def _backend(tmp_path, helpers, *, late=(), audio=False, screen_class=None, **options):
    from impep.experiments.backends import SessionContext
    from impep.experiments.presentation.window import WindowBackend, WindowOptions
    from impep.experiments.protocol import load_protocol
    from impep.experiments.runner import build_stimulus, make_trial_list

    protocol = load_protocol(helpers.write_protocol(
        tmp_path, name="fake-window", display="crt-62.5hz", fixation_s=0.5, stimulus_s=2.0,
        exact=True, extra=audio if isinstance(audio, str) else AUDIO if audio else ""))
    screens = []

    def factory(display, options, on_key, on_focus):
        screens.append((screen_class or FakeScreen)(display, options, on_key, on_focus,
                                                    late=late))
        return screens[-1]

    backend = WindowBackend(WindowOptions(**options), screen_factory=factory)
    backend.start(SessionContext(protocol, "01", "1", tmp_path / "data", 1))
    calibration = backend.calibrate()
    trial = make_trial_list(protocol, 1)[0]
    return backend, screens[0], trial, build_stimulus(protocol, trial), calibration


def test_frames_follow_the_schedule_and_late_flips_skip_refreshes(tmp_path, helpers):
    n_fix = round(0.5 * 62.5)
    late_flip = n_fix + 10                                   # the 11th stimulus refresh is late
    backend, screen, trial, stimulus, _ = _backend(tmp_path, helpers, late=(late_flip,))
    screen.at(0.0, "space", True)
    backend.instruct("hello")
    start = len(screen.flips)
    timeline = backend.present(trial, stimulus)
    shown = screen.flips[start:]
    cycle = backend._textures[next(iter(backend._textures))]
    index = [cycle.index(texture) if texture in cycle else None for _, texture in shown]
    assert index[:n_fix] == [None] * n_fix                   # the fixation screen
    stimulus_index = index[n_fix:-1]
    expected = [(r // 2) % 31 for r in range(125) if r != 11]  # refresh 11 was missed
    assert stimulus_index == expected and index[-1] is None
    assert timeline.meta["dropped_frames"] == 1 and timeline.meta["frame_timing"] == "flagged"
    onset, end = shown[n_fix][0], shown[-1][0]
    assert end - onset == pytest.approx(2.0)                 # 125 refreshes, on time
    assert timeline.meta["frame_interval_max"] == pytest.approx(2 / 62.5)
    backend.stop()


def test_keys_on_the_flip_clock_both_focus_and_repeats(tmp_path, helpers):
    backend, screen, trial, stimulus, _ = _backend(tmp_path, helpers)
    screen.at(0.0, "space", True)
    backend.instruct("hello")
    onset = screen.t + (31 + 1) / 62.5      # after the fixation's round(0.5 x 62.5) refreshes
    screen.at(0.3, "q", True)                                # held from the fixation: from 0
    for dt, key, down in ((0.9, "q", True), (1.0, "q", True),   # auto-repeat
                          (1.2, "p", True), (1.5, "q", False), (1.8, "focus", False),
                          (1.9, "p", False), (2.1, "q", True), (2.4, "q", False)):
        screen.script.append((onset + dt - 0.5, key, down))
    screen.script.sort()
    timeline = backend.present(trial, stimulus)
    expected = [(0.0, 0.7, "A"), (0.7, 1.0, "both"), (1.0, 1.3, "B"), (1.3, 1.6, "none"),
                (1.6, 1.9, "A"), (1.9, 2.0, "none")]
    assert [(round(i.start_s, 6), round(i.end_s, 6), i.state) for i in timeline.intervals] == \
        expected
    assert timeline.meta["key_repeats"] == 2 and timeline.meta["focus_losses"] == 1
    assert timeline.meta["unmatched_releases"] == 1          # P's key-up after the focus loss
    backend.stop()


def test_a_missing_audio_output_is_logged_and_the_trial_goes_on(tmp_path, helpers):
    backend, screen, trial, stimulus, calibration = _backend(
        tmp_path, helpers, audio=True, audio_device="impep-no-such-device")
    audio = calibration["measured"]["audio"]
    assert audio["available"] is False and "no audio device" in audio["reason"]
    screen.at(0.0, "space", True)
    backend.instruct("hello")
    timeline = backend.present(trial, stimulus)
    assert timeline.meta["audio_onset_offset"] is None
    notes = [r for r in journal_records(tmp_path / "data" / "sub-01" / "ses-1" /
                                        "sub-01_ses-1_task-fakewindow_journal.jsonl")
             if r.get("event") == "presentation"]
    assert "no audio device" in notes[-1]["audio"]["status"]["reason"]
    assert "impep-no-such-device" in notes[-1]["audio"]["status"]["reason"]
    backend.stop()


def test_no_audio_output_and_require_audio():
    from impep.experiments.presentation.audio import NoAudio, open_audio_output
    from impep.models.errors import DeviceError

    output = open_audio_output(44100.0, device="impep-no-such-device")
    assert isinstance(output, NoAudio) and output.onset() is None
    assert "no audio device" in output.status.reason
    assert "impep-no-such-device" in output.status.reason
    with pytest.raises(DeviceError, match="require_audio"):
        open_audio_output(44100.0, device="impep-no-such-device", require=True)
    # without the PortAudio library (a fresh interpreter whose ctypes cannot find it)
    code = ("import ctypes.util; find = ctypes.util.find_library; "
            "ctypes.util.find_library = lambda n: None if 'portaudio' in n else find(n); "
            "from impep.experiments.presentation.audio import open_audio_output; "
            "print(open_audio_output(44100.0).status.reason)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "PortAudio unavailable" in out.stdout and "libportaudio2" in out.stdout, out.stdout


def test_the_portaudio_callback_starts_at_the_scheduled_sample():
    from impep.experiments.presentation.audio import PortAudioOutput

    class Stream:
        def __init__(self, callback, **kwargs):
            self.callback, self.kwargs = callback, kwargs
            self.time, self.latency, self.device = 500.0, 0.02, 0

        def start(self):
            pass

        def stop(self):
            pass

        def close(self):
            pass

    class SoundDevice:
        def OutputStream(self, **kwargs):  # noqa: N802 - sounddevice's name
            self.stream = Stream(**kwargs)
            return self.stream

        def query_devices(self, device, kind):
            return {"name": "fake output"}

    from types import SimpleNamespace

    sd = SoundDevice()
    now = [100.0]
    output = PortAudioOutput(sd, 1000.0, clock=lambda: now[0])  # stream clock = ours + 400
    signal = np.ones((50, 2), dtype=np.float32)
    output.play_at(signal, 1000.0, start_time=100.105)         # due at stream time 500.105
    buffers = []
    for k in range(8):                                           # 32-sample buffers from 500.0
        out = np.zeros((32, 2), dtype=np.float32)
        sd.stream.callback(out, 32, SimpleNamespace(outputBufferDacTime=500.0 + k * 0.032),
                           None)
        buffers.append(out[:, 0].copy())
    played = np.concatenate(buffers)
    assert np.flatnonzero(played)[0] == 105 and played.sum() == 50
    assert output.onset() == pytest.approx(100.105)
    assert output.status.device == "fake output"


# A sweep of the panned noise wide enough to test eq. 3.1's gains: +-15 deg (theta0 = 37.9 deg),
# at the null sink's rate (no resampling: the samples come back bit for bit)
AUDIO_SWEEP = """
[fixed]
audio_motion = "alternating-lr"
[stimulus.audio]
generator = "panned_noise"
[stimulus.audio.params]
segment_s = 1.0
speed_deg_s = 30.0
sample_rate_hz = 48000
"""


class PacedScreen(FakeScreen):
    """The fake screen on the host's monotonic clock: each flip waits for the next refresh of
    a fixed grid (a vsync'ed screen; a refresh already past is skipped)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.t = time.monotonic()

    def clock(self):
        return time.monotonic()

    def flip(self):
        behind = max(0.0, time.monotonic() - self.t)
        self.t += self.period * max(1, int(np.ceil(behind / self.period)))
        time.sleep(max(0.0, self.t - time.monotonic()))
        self.flips.append((self.t, self.current))
        return self.t


def test_the_panned_noise_plays_through_portaudio_and_comes_back_with_the_tangent_law(
        tmp_path, helpers, pulse_audio, record_property):
    """The window backend's sound (eq. 3.1 tangent law, g_l + g_r = 1) played by PortAudio
    into a PulseAudio null sink and recorded from its monitor by the binaural input driver:
    the recorded gains follow the tangent law over the sweep, and the sound starts in the
    recording when the journal says it reached the DAC."""
    from impep.hardware.audio_input import SounddeviceInput
    from impep.stimuli.audio import broadband_noise, tangent_law_gains

    fs = pulse_audio.fs
    mic = SounddeviceInput(pulse_audio.device, fs=fs, buffer_s=0.05, max_queue_s=60.0)
    mic.open()
    buffers = []
    backend = None
    try:
        deadline = time.monotonic() + 20.0
        while mic.read(timeout=0.5) is None:     # a loaded machine takes seconds to start
            assert time.monotonic() < deadline, f"the monitor records nothing: {mic.stats}"
        backend, screen, trial, stimulus, calibration = _backend(
            tmp_path, helpers, audio=AUDIO_SWEEP, screen_class=PacedScreen,
            require_audio=True, audio_device="pulse")
        status = calibration["measured"]["audio"]
        assert status["available"] is True and status["device"] == "pulse", status
        time.sleep(1.0)     # PulseAudio's latency estimates (the DAC times) settle
        screen.at(0.0, "space", True)
        backend.instruct("hello")
        backend.present(trial, stimulus)
        end = time.monotonic() + 0.5
        while not buffers or buffers[-1].t < end:
            buffer = mic.read(timeout=5.0)
            assert buffer is not None, f"the recording stopped: {mic.stats}"
            buffers.append(buffer)
    finally:
        if backend is not None:
            backend.stop()
        mic.close()
    assert mic.stats.skipped_packets == 0 and mic.stats.overflows == 0
    note = [r for r in journal_records(tmp_path / "data" / "sub-01" / "ses-1" /
                                       "sub-01_ses-1_task-fakewindow_journal.jsonl")
            if r.get("event") == "presentation"][-1]
    offset = note["audio"]["onset_offset_s"]
    assert offset is not None, note["audio"]
    logged_dac_onset = note["stimulus_onset"] + offset

    sound = stimulus.audio_signal()
    params, n = sound.params, len(sound.signal)
    assert sound.fs == fs
    # the source before panning, rebuilt from the trial's seed
    noise = broadband_noise(params.duration_s, fs, sound.seed, color=params.noise,
                            band_hz=params.band_hz, rms=params.rms, ramp_s=params.ramp_s)
    left = np.concatenate([b.left for b in buffers]).astype(np.float64)
    right = np.concatenate([b.right for b in buffers]).astype(np.float64)
    from scipy.signal import correlate

    match = correlate(left + right, noise[: int(fs) // 4], mode="valid", method="fft")
    start = int(np.argmax(match))
    assert start + n <= len(left), "the recording ends before the sound does"
    heard_l, heard_r = left[start:start + n], right[start:start + n]
    assert np.all(left[max(0, start - int(fs) // 10):start] == 0)   # silence before it

    # the gains, sample by sample where the noise is not near a zero crossing
    t = np.arange(n) / fs
    phi = params.trajectory().azimuth(t)
    strong = np.abs(noise) > 0.02
    g_l, g_r = heard_l[strong] / noise[strong], heard_r[strong] / noise[strong]
    np.testing.assert_allclose(g_l + g_r, 1.0, atol=1e-5)             # g_l + g_r = 1
    # eq. 3.1: (g_l - g_r) / (g_l + g_r) = tan(phi) / tan(theta0)
    np.testing.assert_allclose((g_l - g_r) / (g_l + g_r),
                               np.tan(phi[strong]) / np.tan(params.theta0), atol=1e-5)
    law_l, law_r = tangent_law_gains(phi[strong], params.theta0)
    np.testing.assert_allclose(g_l, law_l, atol=1e-5)
    np.testing.assert_allclose(g_r, law_r, atol=1e-5)
    assert g_l.max() > 0.66 and g_l.min() < 0.34                     # the sweep, both ends
    record_property("gain_left_range", [round(float(g_l.min()), 4), round(float(g_l.max()), 4)])
    record_property("gain_max_error", float(np.max(np.abs(g_l - law_l))))

    # the onset: the host time of the recorded sound's first sample (the buffers' ADC times,
    # the median over the two seconds around it of each buffer's time minus its position, as
    # one buffer's time jitters by a few ms) against the DAC time the backend logged. Both are
    # PortAudio's estimates from PulseAudio's latency reports (the null sink renders and its
    # monitor records at one instant, so they should agree): they do to within +-5 ms from
    # one stream start to the next. 10 ms is under half the loop latency and under the 16 ms
    # refresh: a DAC time that left out the output latency (35 ms here), or a sound started a
    # refresh late, fails.
    block = mic.block_size
    near = range(max(0, start // block - 20), min(len(buffers), start // block + 20))
    zero = np.median([buffers[k].t - k * block / fs for k in near])  # time of sample 0
    recorded_onset = zero + start / fs
    error = recorded_onset - logged_dac_onset
    record_property("onset_error_ms", round(float(error) * 1e3, 3))
    print(f"gains: g_l {g_l.min():.4f}..{g_l.max():.4f}, max |g_l - eq. 3.1| "
          f"{np.max(np.abs(g_l - law_l)):.2e}; onset: recorded - logged DAC "
          f"{error * 1e3:.3f} ms; logged DAC - first flip {offset * 1e3:.3f} ms")
    assert abs(error) < 0.010
    # the sound was scheduled at the predicted flip: it starts there to the sample
    predicted = note["audio"]["predicted_onset_error_s"]
    assert offset == pytest.approx(-predicted, abs=1.5 / fs)


def test_the_software_pacer_keeps_its_grid_and_skips_missed_refreshes():
    from impep.experiments.presentation.timing import SoftwarePacer

    now = [0.0]

    def sleep(seconds):
        now[0] += seconds

    def clock():
        now[0] += 1e-5  # each reading costs a little time (the busy-wait ends)
        return now[0]

    pacer = SoftwarePacer(0.008, clock=clock, sleep=sleep)
    first = pacer.wait()
    times = [pacer.wait() - first for _ in range(3)]
    assert times == pytest.approx([0.008, 0.016, 0.024], abs=1e-4)
    now[0] += 0.020                                         # a stall: 2.5 refreshes lost
    late = pacer.wait() - first
    assert late == pytest.approx(0.048, abs=1e-4)            # the next grid point, not a burst
    assert pacer.wait() - first == pytest.approx(0.056, abs=1e-4)


def test_key_names_of_every_source():
    from impep.experiments.presentation.keys import KeyRecorder, normalise_key_name

    assert [normalise_key_name(k) for k in ("Q", "KeyQ", "q", "SPACE", "Space", " ",
                                            "ArrowUp", "LSHIFT", "ShiftLeft", "_1")] == [
        "q", "q", "q", "space", "space", "space", "up", "lshift", "lshift", "1"]
    recorder = KeyRecorder(("q", "p"))
    recorder.key(1.0, "KeyQ", True)
    recorder.begin_trial(5.0)                                # q still held into the next trial
    assert [(e.t, e.key, e.down) for e in recorder.events] == [(5.0, "q", True)]
    recorder.key(4.9, "q", False)                            # a coarser clock: kept in order
    assert recorder.events[-1].t == 5.0


def test_rest_and_instruction_screens_wait_for_the_subject(tmp_path, helpers):
    backend, screen, trial, stimulus, _ = _backend(tmp_path, helpers)
    screen.at(0.05, "space", True)                 # too early: the rest is not over yet
    screen.at(1.2, "p", True)                      # not the continue key
    screen.at(1.5, "space", True)
    start = screen.t
    backend.rest(1.0, "Rest a little.")
    assert screen.t - start == pytest.approx(1.5, abs=2 / 62.5)
    texts = [c for _, c in screen.flips if isinstance(c, str)]
    assert texts[0].startswith("Rest a little.\n\n1 s") and "Press SPACE" in texts[-1]
    assert backend.shown[-1] == ("rest", "Rest a little.")
    # Escape on a screen: the confirm screen; Escape again quits
    from impep.experiments.presentation.window import QuitRequested

    screen.at(0.1, "escape", True)
    screen.at(0.3, "escape", True)
    with pytest.raises(QuitRequested, match="finished trials are saved"):
        backend.instruct("Hold Q or P.")
    backend.stop()
