"""Binaural audio capture through sounddevice: the driver's logic on a fake PortAudio module, and
the unchanged driver through the real PortAudio and a private PulseAudio server (the
``pulse_audio`` fixture of ``conftest.py``): what is played into the null sink is recorded from
its monitor sample for sample, with the gains intact, no loss, counted drops and timestamps on
the host clock. A missing PortAudio library gives a clear DeviceError (checked in a
subprocess that cannot find it)."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from impep.hardware.audio_input import SounddeviceInput, load_sounddevice
from impep.hardware.interfaces import AudioBuffer, AudioInput
from impep.models.errors import ConfigError, DeviceError


class PortAudioError(Exception):
    """sounddevice.PortAudioError: (message, error code, host error)."""


class FakeStream:
    def __init__(self, sd, **kwargs):
        self.sd = sd
        self.kwargs = kwargs
        self.time = 1000.0  # PortAudio's stream clock, unrelated to the host's
        self.started = self.stopped = self.closed = False
        sd.streams.append(self)

    def start(self):
        self.started = True

    def stop(self):
        self.stopped = True

    def close(self):
        self.closed = True

    def deliver(self, block: np.ndarray, adc_time: float, overflow: bool = False):
        info = SimpleNamespace(inputBufferAdcTime=adc_time, currentTime=adc_time + 0.01)
        status = SimpleNamespace(input_overflow=overflow)
        self.kwargs["callback"](block, len(block), info, status)

    def finish(self):
        self.kwargs["finished_callback"]()


class FakeSounddevice:
    """The subset of the sounddevice API the driver uses."""

    PortAudioError = PortAudioError

    def __init__(self, devices=None, rates=(44100.0, 48000.0)):
        self.devices = devices if devices is not None else [
            {"name": "Built-in Output", "max_input_channels": 0, "default_samplerate": 48000.0},
            {"name": "FA-66 Binaural", "max_input_channels": 2, "default_samplerate": 48000.0}]
        self.rates = rates
        self.streams: list[FakeStream] = []

    def query_devices(self, device=None, kind=None):
        if device is None and kind is None:
            return self.devices
        if device is None:
            return self.devices[1]
        if isinstance(device, int):
            if 0 <= device < len(self.devices) and self.devices[device]["max_input_channels"]:
                return self.devices[device]
            raise PortAudioError("Error querying device", -9996, 0)
        for dev in self.devices:
            if device in dev["name"] and dev["max_input_channels"]:
                return dev
        raise ValueError(f"No input device matching {device!r}")

    def check_input_settings(self, device=None, channels=None, samplerate=None, dtype=None):
        if samplerate not in self.rates:
            raise PortAudioError("Error opening InputStream: Invalid sample rate", -9997, 0)

    def InputStream(self, **kwargs):  # noqa: N802 - sounddevice's name
        return FakeStream(self, **kwargs)


class FakeClock:
    def __init__(self):
        self.t = 500.0

    def now(self):
        return self.t


def _mic(**kwargs):
    sd = FakeSounddevice()
    clock = FakeClock()
    mic = SounddeviceInput(sd_module=sd, clock=clock, **kwargs)
    return mic, sd, clock


def test_a_missing_portaudio_gives_a_clear_error_naming_the_package():
    # a fresh interpreter in which ctypes cannot find libportaudio: sounddevice raises OSError
    code = textwrap.dedent("""
        import ctypes.util
        find = ctypes.util.find_library
        ctypes.util.find_library = lambda name: None if "portaudio" in name else find(name)
        from impep.hardware.audio_input import SounddeviceInput, load_sounddevice
        from impep.models.errors import DeviceError
        for attempt in (load_sounddevice, SounddeviceInput().open):
            try:
                attempt()
            except DeviceError as exc:
                print("DeviceError:", exc)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    assert len(lines) == 2, out.stdout
    assert all("PortAudio cannot be loaded" in line and "apt-get install libportaudio2" in line
               for line in lines), lines


@pytest.mark.parametrize("fs, samples", [(44100.0, 2205), (48000.0, 2400)])
def test_50_ms_buffers_at_both_rates(fs, samples):
    mic, sd, _ = _mic(fs=fs)
    assert isinstance(mic, AudioInput)
    mic.open()
    stream = sd.streams[0]
    assert stream.kwargs["blocksize"] == samples and stream.kwargs["channels"] == 2
    assert stream.kwargs["samplerate"] == fs and stream.kwargs["dtype"] == "float32"
    assert stream.started
    assert "FA-66" in mic.info.description


def test_buffers_channels_and_timestamps():
    mic, sd, clock = _mic(fs=48000.0)
    mic.open()
    stream = sd.streams[0]
    offset = 500.0 - 1000.0  # host - stream clock at start
    for k in range(3):
        block = np.zeros((2400, 2), np.float32)
        block[:, 0] = k + 0.25  # left ear
        block[:, 1] = -(k + 0.5)  # right ear
        stream.deliver(block, adc_time=1000.0 + 0.05 * k)
    got = [mic.read(timeout=0.1) for _ in range(3)]
    assert all(isinstance(b, AudioBuffer) for b in got)
    assert [float(b.left[0]) for b in got] == [0.25, 1.25, 2.25]
    assert [float(b.right[0]) for b in got] == [-0.5, -1.5, -2.5]
    np.testing.assert_allclose([b.t for b in got], [1000.0 + offset + 0.05 * k
                                                    for k in range(3)])
    assert got[0].fs == 48000.0 and got[0].left.dtype == np.float32
    assert mic.stats.samples == 3


def test_missing_adc_time_falls_back_to_arrival_minus_duration():
    mic, sd, clock = _mic(fs=48000.0)
    mic.open()
    clock.t = 600.0
    sd.streams[0].deliver(np.zeros((2400, 2), np.float32), adc_time=0.0)
    assert mic.read(timeout=0.1).t == pytest.approx(600.0 - 0.05)


def test_overflows_are_counted_per_buffer():
    mic, sd, _ = _mic()
    mic.open()
    stream = sd.streams[0]
    for overflow in (False, True, True, False):
        stream.deliver(np.zeros((2400, 2), np.float32), 1000.0, overflow=overflow)
    got = [mic.read(timeout=0.1).overflows for _ in range(4)]
    assert got == [0, 1, 1, 0] and mic.stats.overflows == 2


def test_full_queue_drops_oldest_and_records_the_gap():
    mic, sd, _ = _mic(buffer_s=0.05, max_queue_s=0.1)  # room for two buffers
    mic.open()
    for k in range(4):
        sd.streams[0].deliver(np.full((2400, 2), k, np.float32), 1000.0 + 0.05 * k)
    got = [float(mic.read(timeout=0.1).left[0]) for _ in range(2)]
    assert got == [2.0, 3.0]
    assert mic.stats.skipped_packets == 2 and len(mic.stats.gaps) == 2


def test_read_times_out_and_waits_for_the_callback_thread():
    mic, sd, _ = _mic()
    mic.open()
    t0 = time.monotonic()
    assert mic.read(timeout=0.1) is None
    assert 0.09 <= time.monotonic() - t0 < 0.5 and mic.stats.timeouts == 1
    timer = threading.Timer(0.05, lambda: sd.streams[0].deliver(
        np.ones((2400, 2), np.float32), 1000.0))
    timer.start()
    buffer = mic.read(timeout=2.0)
    timer.join()
    assert buffer is not None and float(buffer.left[0]) == 1.0


def test_stream_end_keeps_queued_buffers_then_raises():
    mic, sd, _ = _mic()
    mic.open()
    sd.streams[0].deliver(np.ones((2400, 2), np.float32), 1000.0)
    sd.streams[0].finish()  # device unplugged: PortAudio stops the stream
    assert mic.read(timeout=0.1) is not None
    with pytest.raises(DeviceError, match="stream ended"):
        mic.read(timeout=0.1)


def test_missing_device_lists_the_inputs():
    mic, sd, _ = _mic(device="Scarlett")
    with pytest.raises(DeviceError, match=r"no audio input device 'Scarlett'.*1: FA-66"):
        mic.open()


def test_unsupported_rate_keeps_the_portaudio_code():
    sd = FakeSounddevice(rates=(48000.0,))
    mic = SounddeviceInput(fs=44100.0, sd_module=sd)
    with pytest.raises(DeviceError, match="Invalid sample rate") as info:
        mic.open()
    assert info.value.code == -9997


def test_configuration_is_validated():
    with pytest.raises(ConfigError, match="fs must be >= 8000"):
        SounddeviceInput(fs=100.0)
    with pytest.raises(ConfigError, match="channels must be two different"):
        SounddeviceInput(channels=(1, 1))
    with pytest.raises(DeviceError, match="not open"):
        SounddeviceInput(sd_module=FakeSounddevice()).read(0.1)


def test_ear_channels_can_be_chosen():
    mic, sd, _ = _mic(channels=(3, 1))
    mic.open()
    assert sd.streams[0].kwargs["channels"] == 4
    block = np.arange(8, dtype=np.float32).reshape(2, 4)
    sd.streams[0].deliver(block, 1000.0)
    buffer = mic.read(timeout=0.1)
    assert buffer.left.tolist() == [3.0, 7.0] and buffer.right.tolist() == [1.0, 5.0]


# ------------------------------------------- the real PortAudio, into a PulseAudio null sink

GAINS = (0.5, 0.25)          # left, right gains played into the null sink
INDEX_SCALE = float(1 << 20)  # sample k is played as ((k mod 2**20) + 1) / 2**20 x gain


def _indexed(start: int, frames: int) -> np.ndarray:
    """Samples that say which they are: exact in float32, never 0 (0 is silence)."""
    k = np.arange(start, start + frames)
    value = ((k % (1 << 20)) + 1) / INDEX_SCALE
    return np.stack([GAINS[0] * value, GAINS[1] * value], axis=1).astype(np.float32)


def _decode(left: np.ndarray) -> np.ndarray:
    """The played sample index (mod 2**20) of each recorded left sample; -1 for silence."""
    return np.rint(left.astype(np.float64) / GAINS[0] * INDEX_SCALE).astype(np.int64) - 1


class IndexedOutput:
    """A PortAudio output stream playing :func:`_indexed` samples into the null sink; logs each
    callback's first index and its DAC time on the host clock."""

    def __init__(self, sd, device, fs):
        self.fs = fs
        self.position = 0
        self.dac: list[tuple[int, float]] = []
        self.stream = sd.OutputStream(device=device, samplerate=fs, channels=2,
                                      dtype="float32", callback=self._callback)
        before = time.monotonic()
        stream_now = self.stream.time
        self.offset = (before + time.monotonic()) / 2 - stream_now  # host - stream clock
        self.stream.start()

    def _callback(self, outdata, frames, time_info, status):
        outdata[:] = _indexed(self.position, frames)
        self.dac.append((self.position, float(time_info.outputBufferDacTime) + self.offset))
        self.position += frames

    def dac_time(self, index: int) -> float:
        """Host time at which played sample ``index`` reached the (null) DAC."""
        starts = np.array([p for p, _ in self.dac])
        j = int(np.searchsorted(starts, index, side="right")) - 1
        return self.dac[j][1] + (index - self.dac[j][0]) / self.fs

    def close(self):
        self.stream.stop()
        self.stream.close()


def _settled(mic: SounddeviceInput, *, warm_s: float = 0.5, timeout: float = 20.0) -> None:
    """Wait for the first buffer (a loaded machine takes seconds to start the stream), then
    drop ``warm_s`` of them: PulseAudio's latency estimates, hence the ADC times, settle."""
    end = time.monotonic() + timeout
    while mic.read(timeout=0.5) is None:
        if time.monotonic() > end:
            raise AssertionError(f"no audio buffer within {timeout:g} s: {mic.stats}")
    for _ in range(int(warm_s / mic.buffer_s)):
        mic.read(timeout=2.0)


def _read(mic: SounddeviceInput, seconds: float) -> list[AudioBuffer]:
    got = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        buffer = mic.read(timeout=1.0)
        if buffer is not None:
            got.append(buffer)
    return got


def _duplex_loop(sd, device, fs: int, *, seconds: float, attempts: int = 3
                 ) -> tuple[list[int], list[np.ndarray]]:
    """Play indexed samples into the null sink and record its monitor on one duplex stream
    (one sample clock) for ``seconds``. ALSA's pulse plugin now and then stalls a stream at
    its start (``ContinuePoll`` fails, the callback stops after a few periods): a stream that
    stalls is closed and a new one started, up to ``attempts`` times; what a running stream
    delivers is checked exactly by the caller."""
    for _ in range(attempts):
        played = [0]
        recorded: list[np.ndarray] = []

        def duplex(indata, outdata, frames, time_info, status, played=played,
                   recorded=recorded):  # one stream: one sample clock
            outdata[:] = _indexed(played[0], frames)
            played[0] += frames
            recorded.append(indata.copy())

        with sd.Stream(device=device, samplerate=fs, channels=2, dtype="float32",
                       callback=duplex):
            deadline = time.monotonic() + 10.0
            while played[0] < seconds * fs and time.monotonic() < deadline:
                time.sleep(0.05)
        if played[0] >= seconds * fs:
            return played, recorded
    raise AssertionError(f"the duplex stream stalled {attempts} times (last: {played[0]} "
                         f"samples played)")


def test_the_null_sink_loop_keeps_the_gains_and_has_a_constant_latency(pulse_audio,
                                                                       record_property):
    sd = load_sounddevice()
    fs = pulse_audio.fs
    played, recorded = _duplex_loop(sd, pulse_audio.device, fs, seconds=4.0)
    audio = np.concatenate(recorded)
    heard = np.flatnonzero(audio[:, 0] != 0)
    assert heard.size > 2 * fs, f"{heard.size} samples came back of {played[0]} played"
    # ALSA's pulse plugin can drop or pad a period now and then on this virtual machine (an
    # xrun: seen in about a quarter of fresh servers' streams): the checks are made on the
    # longest stretch the loop delivered unbroken, which must be at least a second long, and
    # the breaks are counted. Within it every sample is back, in order, none lost or repeated
    # (the index is the input position), with its gains bit-exact.
    start = int(heard[0])
    index = _decode(audio[start:, 0])
    steps = (np.diff(index) % (1 << 20)) == 1
    edges = np.flatnonzero(np.diff(np.concatenate([[0], steps.astype(np.int8), [0]])))
    runs = edges.reshape(-1, 2)  # [begin, end) of each stretch of +1 steps
    begin, end = max(runs, key=lambda r: r[1] - r[0])
    length = int(end - begin) + 1
    record_property("loop_breaks", int(len(runs) - 1))
    assert length >= fs, f"longest unbroken stretch {length} samples, {len(runs)} stretches"
    first = start + int(begin)
    segment = audio[first:first + length]
    expected = _indexed(int(index[begin]), length)
    np.testing.assert_array_equal(segment, expected)  # 0.5/0.25 in, 0.5/0.25 out
    latency_s = (first - int(index[begin])) / fs  # input position minus output position
    record_property("loop_latency_ms", round(float(latency_s) * 1e3, 2))
    print(f"null-sink loop latency: {latency_s * 1e3:.2f} ms, {len(runs) - 1} breaks")
    assert 0.001 < latency_s < 0.1      # the issue measured about 23 ms on this machine kind


def test_the_driver_records_the_monitor_in_50_ms_buffers_without_loss(pulse_audio,
                                                                      record_property):
    sd = load_sounddevice()
    fs = pulse_audio.fs
    mic = SounddeviceInput(pulse_audio.device, fs=fs, buffer_s=0.05)
    mic.open()
    output = IndexedOutput(sd, pulse_audio.device, fs)
    try:
        _settled(mic, warm_s=1.0)                         # the output's DAC times settle too
        buffers = _read(mic, 2.0)
    finally:
        mic.close()
        output.close()
    assert "pulse" in mic.info.description and len(buffers) >= 30
    assert all(len(b.left) == len(b.right) == 2400 and b.fs == fs for b in buffers)
    left = np.concatenate([b.left for b in buffers])
    right = np.concatenate([b.right for b in buffers])
    index = _decode(left)
    assert index[0] >= 0, "the monitor was silent: the output did not reach the null sink"
    np.testing.assert_array_equal(index, np.arange(index[0], index[0] + len(index)) % (1 << 20))
    np.testing.assert_array_equal(right, left * (GAINS[1] / GAINS[0]))   # the gains, exact
    assert mic.stats.overflows == 0 and mic.stats.skipped_packets == 0
    assert all(b.overflows == 0 for b in buffers)
    # each buffer's t is the host time of its first sample: the time the same sample reached
    # the null sink's "DAC" (the sink renders and its monitor captures at one instant)
    errors = np.array([b.t - output.dac_time(int(k * 2400 + index[0]))
                       for k, b in enumerate(buffers)])
    median, p90 = np.median(errors), np.percentile(np.abs(errors), 90)
    record_property("input_timestamp_error_ms", round(float(median) * 1e3, 3))
    print(f"input timestamps - output DAC times: median {median * 1e3:.3f} ms, "
          f"90th percentile of |.| {p90 * 1e3:.3f} ms")
    # Both sides are PortAudio's estimates from PulseAudio's latency reports: they agree to
    # within +-5 ms from one stream start to the next and jitter by a few ms per buffer (more
    # on a loaded machine). 10 ms is under half the loop latency and a fifth of a buffer: a
    # timestamp that left out the input latency (0.1 s here) or a buffer's length fails.
    assert abs(median) < 0.010 and p90 < 0.025
    assert np.median(np.diff([b.t for b in buffers])) == pytest.approx(0.05, abs=5e-4)


def test_a_stalled_reader_loses_exactly_the_counted_buffers(pulse_audio):
    sd = load_sounddevice()
    fs = pulse_audio.fs
    mic = SounddeviceInput(pulse_audio.device, fs=fs, buffer_s=0.05, max_queue_s=0.2)
    mic.open()                                            # room for four 50 ms buffers
    output = IndexedOutput(sd, pulse_audio.device, fs)
    try:
        _settled(mic)
        buffers = _read(mic, 0.5)
        time.sleep(1.0)                                   # the consumer stops reading
        buffers += _read(mic, 0.5)
    finally:
        mic.close()
        output.close()
    first = _decode(np.array([b.left[0] for b in buffers]))
    steps = np.diff(first) % (1 << 20)
    assert mic.stats.skipped_packets >= 10 and len(mic.stats.gaps) == mic.stats.skipped_packets
    # the only jump in the played index is the dropped buffers, counted one by one
    assert set(steps.tolist()) == {2400, 2400 * (1 + mic.stats.skipped_packets)}, steps
    assert mic.stats.overflows == 0


# ------------------------------------------------------------ impep doctor's PortAudio line

def test_doctor_names_the_packages_that_give_portaudio_a_device(tmp_path):
    from impep.experiments.commands.doctor import portaudio_devices

    class NoLibrary:
        def query_devices(self):
            raise OSError("PortAudio library not found")

    check = portaudio_devices(NoLibrary())
    assert not check.ok and "apt-get install libportaudio2" in check.detail
    no_devices = SimpleNamespace(query_devices=lambda: [])
    check = portaudio_devices(no_devices, plugin_globs=(str(tmp_path / "*.so"),),
                              which=lambda name: None)
    assert not check.ok and "0 stereo output(s)" in check.detail
    assert "apt-get install pulseaudio libasound2-plugins" in check.detail
    (tmp_path / "libasound_module_pcm_pulse.so").write_bytes(b"")
    check = portaudio_devices(no_devices, plugin_globs=(str(tmp_path / "*.so"),),
                              which=lambda name: None)
    assert "apt-get install pulseaudio" in check.detail and "plugins" not in check.detail


def test_doctor_finds_the_pulse_device_of_a_running_server(pulse_audio):
    from impep.experiments.commands.doctor import portaudio_devices

    check = portaudio_devices()       # the real PortAudio, pointed at the private server
    assert check.ok and "pulse" in check.detail, check
