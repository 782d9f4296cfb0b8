"""Sound output started in sync with the first stimulus frame (thesis sec. 3.2.2, Fig. 3.3).

The visuo-auditory experiments play 30 s of amplitude-panned noise together with the grating
movie. The ``window`` backend starts it through PortAudio (``sounddevice``): the output
stream runs from before the trial, silent, and its callback starts the trial's samples at the
exact sample whose DAC time (``outputBufferDacTime`` of the callback, PortAudio's stream
clock) is the predicted time of the first stimulus flip. The *measured audio start offset*
written into the trial row is the DAC time of the first sample (converted to the flip clock)
minus the time of the first stimulus flip: positive when the sound started late. It is what
the driver reports, not an acoustic measurement; a photodiode/microphone check of the whole
chain is the lab's job.

When no audio output can be opened (PortAudio not installed, no output device, a device
error), :func:`open_audio_output` returns a :class:`NoAudio` whose ``status`` says why; the
backends log it at calibration and in every trial that has a sound, and go on without sound
(the option ``require_audio`` turns it into an error instead).

Examples
--------
>>> import numpy as np
>>> out = np.zeros((8, 2), dtype=np.float32)
>>> signal = np.ones((5, 2), dtype=np.float32)
>>> # buffer 0 starts at DAC time 1.0 s, 1000 Hz: the sound is due at 1.003 s -> sample 3
>>> position, onset = fill_buffer(out, signal, 0, dac_time=1.0, start_time=1.003, fs=1000.0)
>>> out[:, 0].tolist(), position, round(onset, 6)
([0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0], 5, 1.003)
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from impep.models.errors import ConfigError, DeviceError

__all__ = ["AudioStatus", "NoAudio", "PortAudioOutput", "fill_buffer", "open_audio_output"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AudioStatus:
    """What the audio output is.

    Attributes
    ----------
    available : bool
        Whether sound can be played.
    reason : str
        Why not (empty when available).
    device : str
        Device name (empty when none).
    latency_s : float or None
        Output latency the driver reports, s.
    """

    available: bool
    reason: str = ""
    device: str = ""
    latency_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON form (journal)."""
        return {"available": self.available, "reason": self.reason, "device": self.device,
                "latency_s": self.latency_s}


def fill_buffer(out: np.ndarray, signal: np.ndarray | None, position: int, *, dac_time: float,
                start_time: float | None, fs: float) -> tuple[int, float | None]:
    """Fill one output buffer of a scheduled sound (the PortAudio callback's work).

    Parameters
    ----------
    out : ndarray, shape (frames, channels)
        The buffer to fill (float32), written in place.
    signal : ndarray or None
        The whole sound ``(n, channels)``; None: silence.
    position : int
        Samples of ``signal`` already played (0 before the start).
    dac_time : float
        When the buffer's first sample reaches the DAC, s on the stream clock.
    start_time : float or None
        When the sound's first sample is due, s on the stream clock; None: not scheduled.
    fs : float
        Sample rate, Hz.

    Returns
    -------
    position : int
        Samples played after this buffer.
    onset : float or None
        The DAC time of the sound's first sample when it is in this buffer (a late start begins
        at the buffer's first sample), else None.
    """
    out.fill(0.0)
    if signal is None or start_time is None or position >= len(signal):
        return position, None
    frames = out.shape[0]
    onset = None
    first = 0
    if position == 0:
        due = int(round((start_time - dac_time) * fs))
        if due >= frames:
            return 0, None
        first = max(0, due)
        onset = dac_time + first / fs
    count = min(frames - first, len(signal) - position)
    out[first:first + count] = signal[position:position + count]
    return position + count, onset


class NoAudio:
    """The audio output when none can be opened: plays nothing and says why."""

    def __init__(self, reason: str):
        self.status = AudioStatus(False, reason)

    def play_at(self, signal: np.ndarray, fs: float, start_time: float) -> None:
        """Nothing is played (the reason is in :attr:`status`)."""

    def onset(self, timeout: float = 0.0) -> float | None:
        """Always None: no sound was played."""
        return None

    def stop_sound(self) -> None:
        """Nothing to stop."""

    def close(self) -> None:
        """Nothing to release."""


class PortAudioOutput:
    """A PortAudio output stream that starts sounds at a time on the presentation clock.

    Parameters
    ----------
    sounddevice : module
        The ``sounddevice`` module (imported by :func:`open_audio_output`).
    fs : float
        Sample rate, Hz.
    channels : int
        Output channels (2: the loudspeaker pair or the headphones).
    device : int or str or None
        PortAudio device (None: the default output).
    clock : callable
        The presentation clock (``time.monotonic``); the offset between it and the stream clock
        is measured when the stream starts.
    """

    def __init__(self, sounddevice: Any, fs: float, *, channels: int = 2,
                 device: int | str | None = None, clock=time.monotonic):
        self._sd = sounddevice
        self.fs = float(fs)
        self._clock = clock
        self._lock = threading.Lock()
        self._signal: np.ndarray | None = None
        self._start: float | None = None
        self._position = 0
        self._onset: float | None = None
        self._onset_event = threading.Event()
        try:
            self._stream = sounddevice.OutputStream(samplerate=self.fs, channels=channels,
                                                    dtype="float32", device=device,
                                                    callback=self._callback)
            self._stream.start()
        except Exception as exc:  # noqa: BLE001 - PortAudio raises its own error types
            raise DeviceError(f"cannot open the audio output: {exc}", device="audio") from exc
        # stream clock - presentation clock, from a bracketed reading
        t0 = clock()
        stream_now = float(self._stream.time)
        t1 = clock()
        self._offset = stream_now - (t0 + t1) / 2
        info = sounddevice.query_devices(self._stream.device, "output")
        self.status = AudioStatus(True, "", str(info.get("name", "")),
                                  float(self._stream.latency))

    def _callback(self, outdata, frames, time_info, status) -> None:  # PortAudio thread
        with self._lock:
            position, onset = fill_buffer(outdata, self._signal, self._position,
                                          dac_time=float(time_info.outputBufferDacTime),
                                          start_time=self._start, fs=self.fs)
            self._position = position
            if onset is not None:
                self._onset = onset - self._offset
                self._onset_event.set()

    def play_at(self, signal: np.ndarray, fs: float, start_time: float) -> None:
        """Schedule ``signal`` ``(n, channels)`` to start at ``start_time`` (presentation
        clock, s).

        Raises
        ------
        ConfigError
            When the sound's sample rate is not the stream's.
        """
        if not math.isclose(float(fs), self.fs):
            raise ConfigError(f"the sound is at {fs:g} Hz but the audio output runs at "
                              f"{self.fs:g} Hz")
        with self._lock:
            self._signal = np.ascontiguousarray(signal, dtype=np.float32)
            self._start = float(start_time) + self._offset
            self._position, self._onset = 0, None
            self._onset_event.clear()

    def onset(self, timeout: float = 0.0) -> float | None:
        """When the scheduled sound's first sample reached the DAC (presentation clock), or
        None if it has not (yet)."""
        self._onset_event.wait(timeout)
        return self._onset

    def stop_sound(self) -> None:
        """Silence the current sound (the stream keeps running)."""
        with self._lock:
            self._signal, self._start = None, None

    def close(self) -> None:
        """Stop and close the stream."""
        try:
            self._stream.stop()
            self._stream.close()
        except Exception as exc:  # noqa: BLE001 - closing must not hide an earlier error
            log.warning("closing the audio output: %s", exc)


def _has_output(sounddevice: Any) -> bool:
    try:
        return any(d.get("max_output_channels", 0) > 0 for d in sounddevice.query_devices())
    except Exception:  # noqa: BLE001 - only decorates an error message
        return True


def open_audio_output(fs: float, *, device: int | str | None = None, channels: int = 2,
                      clock=time.monotonic, require: bool = False):
    """A :class:`PortAudioOutput`, or a :class:`NoAudio` saying why there is none.

    Raises
    ------
    DeviceError
        Only when ``require`` is set and no output could be opened.
    """
    try:
        import sounddevice
    except (ImportError, OSError) as exc:  # OSError: the PortAudio library is missing
        reason = (f"no audio device: sounddevice/PortAudio unavailable ({exc}; "
                  "apt-get install libportaudio2)")
    else:
        try:
            return PortAudioOutput(sounddevice, fs, channels=channels, device=device,
                                   clock=clock)
        except DeviceError as exc:
            reason = f"no audio device: {exc}"
            if not _has_output(sounddevice):
                reason += ("; PortAudio lists no output at all: no sound card and no sound "
                           "server running (apt-get install pulseaudio libasound2-plugins)")
    if require:
        raise DeviceError(reason + " (the backend option require_audio is set)", device="audio")
    log.warning("%s; trials with sound are presented without it", reason)
    return NoAudio(reason)
