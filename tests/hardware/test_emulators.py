"""The pty device emulators themselves: line-rate pacing, deterministic stop, faults.

The drivers' own tests over these emulators are in ``test_xsens.py`` and ``test_pan_tilt.py``
(sections "over a pseudo-terminal").
"""

from __future__ import annotations

import os
import time

import pytest
import serial

from impep.hardware.emulators import DynamixelEmulator, PtyDevice, XsensEmulator, line_seconds
from impep.hardware.xsens import MID, MTStreamParser, XsensMTi, encode_message
from impep.models.errors import ConfigError, DeviceError


def test_line_seconds_is_ten_bits_a_byte():
    assert line_seconds(11520, 115200) == pytest.approx(1.0)
    assert line_seconds(0, 9600) == 0.0
    with pytest.raises(ConfigError, match="baudrate"):
        line_seconds(1, 0)


def test_a_saturated_line_paces_the_stream_and_loses_nothing():
    """400 Hz of 73-byte messages (29 kB/s) on 115200 baud (11.5 kB/s): the line, not the
    output clock, sets the pace, and the driver still gets every message."""
    n = 100
    with XsensEmulator(stop_after=n, rng=1) as mti:
        imu = XsensMTi.serial(mti.port, 115200, rate_hz=400, magnetometer=False)
        imu.open()
        t0 = time.monotonic()
        got = []
        while len(got) < n and time.monotonic() - t0 < 30.0:
            got += imu.read(timeout=0.1)
        elapsed = time.monotonic() - t0
        imu.close()
    assert [s.counter for s in got] == list(range(1, n + 1))
    # a lower bound only (a loaded machine can only make it slower): 73 bytes each at
    # 115200 baud, less the few messages that may have gone out before the clock started
    assert elapsed >= line_seconds(73 * (n - 5), 115200)


def test_messages_reach_the_tty_in_pieces():
    """Bytes arrive split at random points; reassembled they are the framed replies."""
    with XsensEmulator(max_cuts=3, rng=4) as mti:
        port = serial.Serial(mti.port, 115200, timeout=0.5)
        chunks = []
        for _ in range(20):
            port.write(encode_message(MID.REQ_PRODUCT_CODE))
            reply = b""
            while len(reply) < 25:
                piece = port.read(max(1, port.in_waiting))
                assert piece, "the emulator did not answer"
                chunks.append(len(piece))
                reply += piece
            assert MTStreamParser().feed(reply)[0].data.startswith(b"MTi-300")
        port.close()
    assert len(chunks) > 20  # some replies came in more than one piece


def test_stop_is_deterministic_and_removes_the_link(tmp_path):
    link = tmp_path / "ttyMTi"
    mti = XsensEmulator(link=link, rng=0).start()
    tty = os.path.realpath(link)
    assert os.path.exists(tty)
    thread = mti._thread
    mti.stop()
    assert not thread.is_alive() and not link.exists() and not link.is_symlink()
    mti.stop()  # twice is fine


def test_unplug_and_replug_keep_the_link_path(tmp_path):
    link = tmp_path / "ttyU2D2"
    with DynamixelEmulator(link=link, rng=0) as bus:
        first = os.path.realpath(link)
        assert bus.unplug() <= time.monotonic() and bus.unplugged_at is not None
        with pytest.raises(serial.SerialException):
            serial.Serial(str(link), 57600)  # the tty is gone; the link dangles
        bus.replug()
        assert os.path.exists(link) and os.path.realpath(link).startswith(os.path.dirname(first))
        assert bus.unplugged_at is None
        serial.Serial(str(link), 57600).close()  # a tty again


def test_replug_needs_a_link_and_ids_are_checked():
    with XsensEmulator(rng=0) as mti, pytest.raises(ConfigError, match="link"):
        mti.replug()
    with pytest.raises(ConfigError, match="distinct servo ids"):
        DynamixelEmulator((1, 1))
    with pytest.raises(ConfigError, match="rate_hz"):
        XsensEmulator(rate_hz=333)


class _Broken(PtyDevice):
    def _on_bytes(self, data: bytes, now: float) -> None:
        raise RuntimeError("emulator bug")


def test_an_exception_in_the_thread_is_raised_by_stop():
    device = _Broken(rng=0).start()
    port = serial.Serial(device.port, 115200)
    port.write(b"x")
    port.close()
    deadline = time.monotonic() + 5.0
    while device._thread.is_alive() and time.monotonic() < deadline:
        time.sleep(0.01)
    with pytest.raises(RuntimeError, match="emulator bug"):
        device.stop()


def test_call_into_a_stopped_thread_runs_inline_and_errors_are_device_errors():
    bus = DynamixelEmulator(rng=0)
    bus.start()
    bus.stop()
    assert bus.call(lambda: 42) == 42
    with pytest.raises(DeviceError, match="already running"):
        bus.start().start()
    bus.stop()
