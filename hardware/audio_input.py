"""Binaural microphone capture through sounddevice (PortAudio) in fixed 50 ms buffers.

The IMPEP head's binaural set-up is two microphones into a two-channel audio interface
(thesis sec. 2.2.1: AKG C417 microphones, Edirol FA-66); the binaural front-end
(:mod:`impep.models.frontends.binaural`, after Lu et al. 2007) works on consecutive buffers, and the
BVM loop runs at the rate of the fastest modality (sec. 4.2.2). :class:`SounddeviceInput`
opens a two-channel PortAudio input stream at 44.1 or 48 kHz (any rate the device supports
is accepted), whose callback hands every block of ``buffer_s`` seconds (50 ms by default:
2205 samples at 44.1 kHz, 2400 at 48 kHz) to :meth:`~SounddeviceInput.read` through a queue,
so nothing is lost while the consumer is busy.

Timestamps: each buffer's ``t`` is the host (monotonic) time of its first sample, from
PortAudio's ADC time of the buffer mapped onto the host clock (the offset between the
stream's clock and the host's is measured when the stream starts, from a bracketed reading);
where the host API reports no ADC time, the callback's arrival time minus the buffer duration is
used. Through PulseAudio (ALSA's ``pulse`` device) the ADC times are PulseAudio's latency
estimates: they settle during the first second of a stream and then agree with the
output's DAC times to within a few ms (``tests/hardware/test_audio_input.py`` measures it on
a null sink's monitor).

Faults: PortAudio not installed (``OSError`` when :mod:`sounddevice` is imported), no such
device, or an unsupported rate give a clear :class:`impep.models.errors.DeviceError` (PortAudio's
error code kept). Input overflows reported by PortAudio are counted per buffer
(``AudioBuffer.overflows``) and in ``stats.overflows``; a queue that fills up (the consumer
stopped reading for longer than ``max_queue_s``) drops the oldest buffer and counts it as
skipped. PulseAudio buffers seconds of input for a stalled client and does not report an
overrun to PortAudio, so there a stall shows as late buffers, not as overflows. A stream that
ends (device unplugged) makes :meth:`~SounddeviceInput.read` return the buffers still queued,
then raise.

Examples
--------
>>> mic = SounddeviceInput(fs=48000)
>>> mic.block_size
2400
"""

from __future__ import annotations

import collections
import threading
from typing import Any

import numpy as np

from impep.models.errors import ConfigError, DeviceError, check_range

from .faults import as_device_error
from .interfaces import AudioBuffer, Clock, DeviceInfo, DeviceStats
from .timing import MonotonicClock

__all__ = ["SounddeviceInput", "load_sounddevice"]


def load_sounddevice() -> Any:
    """Import :mod:`sounddevice`, turning a missing PortAudio into a clear DeviceError.

    Raises
    ------
    DeviceError
        When the module or the PortAudio library cannot be loaded.
    """
    try:
        import sounddevice
    except OSError as exc:  # sounddevice raises OSError when libportaudio is missing
        raise DeviceError(f"PortAudio cannot be loaded ({exc}); install it "
                          "(apt-get install libportaudio2, or brew install portaudio)",
                          device="audio") from None
    except ImportError as exc:
        raise DeviceError(f"sounddevice is not installed ({exc}); pip install sounddevice",
                          device="audio") from None
    return sounddevice


class SounddeviceInput:
    """Two-channel audio input (implements :class:`AudioInput`).

    Parameters
    ----------
    device : int or str or None
        PortAudio input device (index or a substring of its name); the default input when
        None.
    fs : float
        Sampling rate in Hz, 8000..192000 (44100 or 48000 for the binaural front-end).
    buffer_s : float
        Buffer duration in seconds (0.05 = 50 ms), 1 ms..1 s.
    channels : tuple of int
        Zero-based device channels of the left and right ears.
    max_queue_s : float
        Audio kept waiting for :meth:`read` before the oldest buffers are dropped, seconds.
    clock : Clock or None
        Host clock (monotonic by default).
    sd_module : module or None
        The ``sounddevice`` module (tests pass a fake with the same API).

    Attributes
    ----------
    stats : DeviceStats
        ``samples`` (buffers delivered), ``overflows`` (PortAudio input overflows),
        ``skipped_packets`` (buffers dropped from a full queue), ``timeouts``.
    """

    def __init__(self, device: int | str | None = None, *, fs: float = 48000.0,
                 buffer_s: float = 0.05, channels: tuple[int, int] = (0, 1),
                 max_queue_s: float = 10.0, clock: Clock | None = None,
                 sd_module: Any = None) -> None:
        check_range("fs", fs, low=8000.0, high=192000.0)
        check_range("buffer_s", buffer_s, low=0.001, high=1.0)
        check_range("max_queue_s", max_queue_s, low=buffer_s)
        if len(channels) != 2 or len(set(channels)) != 2 or min(channels) < 0:
            raise ConfigError(f"channels must be two different channel indices (left, right), "
                              f"got {channels!r}")
        self.device = device
        self.fs = float(fs)
        self.buffer_s = float(buffer_s)
        self.block_size = int(round(self.fs * self.buffer_s))
        self.channels = (int(channels[0]), int(channels[1]))
        self.clock = clock or MonotonicClock()
        self._sd = sd_module
        self._queue: collections.deque[AudioBuffer] = collections.deque(
            maxlen=max(1, int(max_queue_s / self.buffer_s)))
        self._cond = threading.Condition()
        self._stream: Any = None
        self._offset = 0.0
        self._overflows_since = 0
        self._ended: DeviceError | None = None
        self.info = DeviceInfo(kind="audio", driver="sounddevice",
                               address=str(device if device is not None else "default"),
                               description=f"binaural input {self.fs:g} Hz")
        self.stats = DeviceStats()

    def _name(self) -> str:
        return f"audio {self.info.address}"

    def open(self) -> None:
        """Open and start the input stream.

        Raises
        ------
        DeviceError
            If PortAudio is missing, the device does not exist or cannot record two channels
            at ``fs``.
        """
        if self._stream is not None:
            return
        sd = self._sd or load_sounddevice()
        self._sd = sd
        n_channels = max(self.channels) + 1
        try:
            info = sd.query_devices(self.device, "input")
        except (ValueError, sd.PortAudioError) as exc:
            raise DeviceError(f"no audio input device {self.device!r} ({exc}); the inputs are: "
                              f"{self._inputs(sd)}", device=self._name()) from None
        try:
            sd.check_input_settings(device=self.device, channels=n_channels,
                                    samplerate=self.fs, dtype="float32")
            stream = sd.InputStream(device=self.device, channels=n_channels,
                                    samplerate=self.fs, blocksize=self.block_size,
                                    dtype="float32", callback=self._callback,
                                    finished_callback=self._finished)
            stream.start()
        except (ValueError, sd.PortAudioError) as exc:
            raise as_device_error(exc, device=self._name(), action=(
                f"record {n_channels} channels at {self.fs:g} Hz")) from None
        before = self.clock.now()
        stream_now = float(stream.time)
        self._offset = (before + self.clock.now()) / 2 - stream_now
        self._stream = stream
        self._ended = None
        name = info.get("name", "") if isinstance(info, dict) else getattr(info, "name", "")
        self.info = DeviceInfo(kind="audio", driver="sounddevice", address=self.info.address,
                               description=f"{name} {self.fs:g} Hz".strip())

    @staticmethod
    def _inputs(sd: Any) -> str:
        try:
            devices = sd.query_devices()
            names = [f"{i}: {d['name']}" for i, d in enumerate(devices)
                     if d.get("max_input_channels", 0) >= 2]
            return ", ".join(names) or "none with two channels"
        except Exception:  # noqa: BLE001 - only decorates an error message
            return "unknown"

    def close(self) -> None:
        """Stop and close the stream (queued buffers are discarded); safe twice."""
        stream, self._stream = self._stream, None
        if stream is not None:
            try:
                stream.stop()
                stream.close()
            except Exception:  # noqa: BLE001
                pass
        with self._cond:
            self._queue.clear()

    # -- PortAudio thread
    def _callback(self, indata: np.ndarray, frames: int, time_info: Any, status: Any) -> None:
        now = self.clock.now()
        adc = float(getattr(time_info, "inputBufferAdcTime", 0.0) or 0.0)
        t = adc + self._offset if adc > 0 else now - frames / self.fs
        overflow = bool(getattr(status, "input_overflow", False))
        left = np.array(indata[:, self.channels[0]], dtype=np.float32)
        right = np.array(indata[:, self.channels[1]], dtype=np.float32)
        with self._cond:
            if overflow:
                self.stats.overflows += 1
                self._overflows_since += 1
            if len(self._queue) == self._queue.maxlen:
                self.stats.skipped_packets += 1
                dropped = self._queue[0]
                self.stats.gaps.append((dropped.t, dropped.t + self.buffer_s))
            self._queue.append(AudioBuffer(t=t, left=left, right=right, fs=self.fs,
                                           overflows=self._overflows_since))
            self._overflows_since = 0
            self._cond.notify_all()

    def _finished(self) -> None:
        with self._cond:
            if self._stream is not None:
                self._ended = DeviceError("the audio stream ended (device unplugged or its "
                                          "driver failed); buffers recorded before are kept",
                                          device=self._name())
            self._cond.notify_all()

    # -- AudioInput
    def read(self, timeout: float) -> AudioBuffer | None:
        """The next buffer, or None when none is complete within ``timeout`` seconds.

        Raises
        ------
        DeviceError
            When the stream ended and no buffer is left.
        """
        check_range("timeout", timeout, low=0.0)
        with self._cond:
            if not self._queue and self._ended is None:
                if self._stream is None:
                    raise DeviceError("the audio input is not open; call open() first",
                                      device=self._name())
                self._cond.wait_for(lambda: self._queue or self._ended is not None,
                                    timeout=float(timeout))
            if self._queue:
                self.stats.samples += 1
                return self._queue.popleft()
            if self._ended is not None:
                raise self._ended
            self.stats.timeouts += 1
            return None

