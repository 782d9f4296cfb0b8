"""Binaural audio capture through sounddevice, on a fake PortAudio module (PortAudio is not
installed on this machine; the real import must give a clear DeviceError)."""

from __future__ import annotations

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


def test_portaudio_missing_here_gives_a_clear_error():
    # PortAudio is not installed on this machine: importing sounddevice raises OSError.
    try:
        import sounddevice  # noqa: F401
    except OSError:
        pass
    else:
        pytest.skip("PortAudio is installed here; its absence cannot be tested")
    with pytest.raises(DeviceError, match="PortAudio cannot be loaded.*libportaudio2"):
        load_sounddevice()
    with pytest.raises(DeviceError, match="PortAudio"):
        SounddeviceInput().open()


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
