"""Device emulators on pseudo-terminals: an Xsens MTi and Dynamixel servos, byte for byte.

STYLE "Hardware": the serial drivers are tested over a real tty, not over a fake of their own
transport. Each emulator here owns the master side of a pseudo-terminal (``os.openpty``) and
runs in a thread; the unchanged driver opens the slave side with pyserial
(``XsensMTi.serial(emulator.port)``, ``DynamixelPanTilt.serial(emulator.port)``), so the
kernel's tty layer, pyserial's timeouts and the drivers' parsers all run as on a lab machine.
A lab can use them too: to try a protocol file or ``impep devices`` without the head.

The link behaves like a UART: bytes go out at the line rate of the baud rate the host set on
the tty (10 bits a byte, 8N1; or a fixed ``baudrate``) and reach the host in pieces cut at
random points (as USB-serial adapters hand them over), from a seeded generator. Emulated
faults: the device unplugged (:meth:`PtyDevice.unplug` closes the pty: the host's next read
fails) and plugged back (:meth:`PtyDevice.replug`: a new pty behind the same ``link`` path,
as a udev ``/dev/serial/by-id`` link follows a re-plugged adapter), slow replies, hardware
errors.

:class:`XsensEmulator`
    The MT binary protocol of an MTi (:mod:`impep.hardware.xsens`): configuration-mode
    replies (GoToConfig, ReqDID, ReqProductCode, ReqFWRev, SetOutputConfiguration,
    GoToMeasurement), Error 0x04/0x21 for what it cannot do, and MTData2 at the configured
    rate (1-400 Hz, the divisors of the 400 Hz output clock) with the configured outputs.
    ``sent`` lists the packet counter of every message whose last byte reached the tty.
:class:`DynamixelEmulator`
    X-series servos on a Protocol 2.0 bus (:mod:`impep.hardware.pan_tilt`): PING, READ,
    WRITE, SYNC READ, SYNC WRITE and broadcast WRITE on a control table; the EEPROM area is
    writable only with torque off (access error), goal positions outside the position limits
    are refused (data limit error), a hardware error sets the alert bit of every status and
    switches torque off, the joint moves toward its goal at the profile velocity while torque
    is on, and replies can be delayed.

Thread model: every change of state runs in the emulator's thread (:meth:`PtyDevice.call`),
and :meth:`PtyDevice.stop` ends it deterministically (a wake-up pipe, then ``join``); an
exception in the thread is raised again by ``stop``. POSIX only (pseudo-terminals).

Examples
--------
>>> from impep.hardware.xsens import XsensMTi
>>> with XsensEmulator(stop_after=3, rng=0) as mti:
...     imu = XsensMTi.serial(mti.port, 115200)
...     imu.open()
...     samples = []
...     for _ in range(100):
...         samples += imu.read(timeout=0.05)
...         if len(samples) == 3:
...             break
...     imu.close()
>>> [s.counter for s in samples], mti.sent
([1, 2, 3], [1, 2, 3])
"""

from __future__ import annotations

import math
import os
import queue
import select
import struct
import termios
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from impep.models.errors import ConfigError, DeviceError, check_range

from .pan_tilt import (
    BROADCAST_ID,
    HEADER,
    X_SERIES,
    Instruction,
    XControlTable,
    crc16,
    instruction_packet,
    unstuff,
)
from .xsens import MID, VALID_RATES_HZ, XDI, MTStreamParser, encode_message, output_configuration

__all__ = [
    "DynamixelEmulator",
    "PtyDevice",
    "XsensEmulator",
    "line_seconds",
]

_T = TypeVar("_T")
#: Standard termios speeds; the tty's ``B...`` constant is looked up here.
_BAUDS = (50, 75, 110, 134, 150, 200, 300, 600, 1200, 1800, 2400, 4800, 9600, 19200, 38400,
          57600, 115200, 230400, 460800, 500000, 576000, 921600, 1000000, 1152000, 1500000,
          2000000, 2500000, 3000000, 3500000, 4000000)
_CALL_TIMEOUT_S = 5.0
_STALL_RETRY_S = 1e-3


def line_seconds(n_bytes: int, baudrate: int, *, bits_per_byte: int = 10) -> float:
    """Seconds a UART needs to send ``n_bytes`` at ``baudrate`` bit/s.

    Parameters
    ----------
    n_bytes : int
        Bytes, >= 0.
    baudrate : int
        Line rate, bit/s, >= 1.
    bits_per_byte : int
        Start + data + parity + stop bits (10 for 8N1).

    Examples
    --------
    >>> round(line_seconds(88, 115200) * 1e3, 3)  # one IMU MTData2 message, ms
    7.639
    """
    check_range("n_bytes", n_bytes, low=0)
    check_range("baudrate", baudrate, low=1)
    return n_bytes * bits_per_byte / float(baudrate)


def _speed_table() -> dict[int, int]:
    return {getattr(termios, f"B{b}"): b for b in _BAUDS if hasattr(termios, f"B{b}")}


@dataclass
class _Chunk:
    at: float  # host time its last byte has crossed the line
    data: bytes
    tag: Any = None  # reported by _on_delivered once the whole chunk is written


class PtyDevice:
    """A device on the master side of a pseudo-terminal, run by a thread.

    Subclasses implement the device: :meth:`_on_bytes` (bytes the host wrote),
    :meth:`_on_tick` (time-driven output; returns when to be called again),
    :meth:`_power_up` (state at power-on and after :meth:`replug`) and, optionally,
    :meth:`_on_delivered`; they send with :meth:`_send`.

    Parameters
    ----------
    link : str or Path or None
        A symbolic link made to point at the tty, kept across :meth:`replug` (the stable name
        a udev rule gives an adapter); None: :attr:`port` is the tty's own name.
    baudrate : int or None
        Line rate that paces the bytes, bit/s; None follows the rate the host set on the tty.
    max_cuts : int
        Each message reaches the host in up to ``max_cuts + 1`` pieces, cut at random points.
    rng : int or numpy.random.Generator or None
        Seed or generator of the cut points.
    """

    #: Line rate assumed while the host has set none the table knows, bit/s.
    default_baudrate = 115200

    def __init__(self, *, link: str | os.PathLike[str] | None = None,
                 baudrate: int | None = None, max_cuts: int = 3,
                 rng: int | np.random.Generator | None = None) -> None:
        if baudrate is not None:
            check_range("baudrate", baudrate, low=1)
        check_range("max_cuts", max_cuts, low=0)
        self.link = Path(link) if link is not None else None
        self.baudrate = baudrate
        self.max_cuts = int(max_cuts)
        self.rng = np.random.default_rng(rng)
        self.unplugged_at: float | None = None
        self.stalls = 0
        self._master: int | None = None
        self._slave: int | None = None
        self._tty = ""
        self._tx: deque[_Chunk] = deque()
        self._line_free_at = 0.0
        self._stall_until = 0.0
        self._speeds = _speed_table()
        self._commands: queue.Queue[tuple[Callable[[], Any], dict[str, Any],
                                          threading.Event]] = queue.Queue()
        self._wake_r, self._wake_w = -1, -1
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._error: BaseException | None = None

    # -- life cycle
    @property
    def port(self) -> str:
        """The path a driver opens: :attr:`link` when given, else the tty."""
        return str(self.link) if self.link is not None else self._tty

    def start(self) -> PtyDevice:
        """Create the pty, power the device up and start its thread (returns ``self``)."""
        if self._thread is not None:
            raise DeviceError("the emulator is already running", device=self._name())
        self._wake_r, self._wake_w = os.pipe()
        self._open_pty()
        self._power_up()
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=type(self).__name__,
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = _CALL_TIMEOUT_S) -> None:
        """Stop the thread, close the pty and remove the link; safe to call twice.

        Raises
        ------
        DeviceError
            If the thread does not end within ``timeout`` s.
        BaseException
            What the thread raised, if it failed.
        """
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stopping = True
            os.write(self._wake_w, b"x")
            thread.join(timeout)
            if thread.is_alive():
                raise DeviceError(f"the emulator thread did not stop within {timeout:g} s",
                                  device=self._name())
        self._close_pty()
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                os.close(fd)
        self._wake_r = self._wake_w = -1
        if self.link is not None and self.link.is_symlink():
            self.link.unlink()
        error, self._error = self._error, None
        if error is not None:
            raise error

    def __enter__(self) -> PtyDevice:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def call(self, fn: Callable[[], _T]) -> _T:
        """Run ``fn`` in the emulator's thread (between two bytes) and return its result.

        Raises
        ------
        DeviceError
            If the thread does not run it within 5 s.
        """
        if self._thread is None or not self._thread.is_alive():
            return fn()
        done = threading.Event()
        box: dict[str, Any] = {}
        self._commands.put((fn, box, done))
        os.write(self._wake_w, b"c")
        if not done.wait(_CALL_TIMEOUT_S):
            raise DeviceError("the emulator thread did not answer within "
                              f"{_CALL_TIMEOUT_S:g} s", device=self._name())
        if "error" in box:
            raise box["error"]
        return box["result"]

    def unplug(self) -> float:
        """Close the pty as a pulled cable would; returns the host time it happened (s)."""
        return self.call(self._unplug_now)

    def replug(self) -> None:
        """Plug the device back: a new pty behind :attr:`link`, the device powered up again.

        Raises
        ------
        ConfigError
            Without a ``link`` (the new tty would have another name).
        """
        if self.link is None:
            raise ConfigError("replug needs the emulator's link path (the new pty gets another "
                              "name); give link=... when creating it")

        def plug() -> None:
            self._close_pty()
            self._open_pty()
            self.unplugged_at = None
            self._power_up()

        self.call(plug)

    def drain(self, timeout: float = _CALL_TIMEOUT_S) -> None:
        """Wait until every byte queued so far has been handed to the tty.

        Raises
        ------
        DeviceError
            If the line is still busy after ``timeout`` s.
        """
        deadline = time.monotonic() + timeout
        while self.call(lambda: bool(self._tx)):
            if time.monotonic() > deadline:
                raise DeviceError(f"the emulated line did not drain within {timeout:g} s",
                                  device=self._name())
            time.sleep(0.005)

    # -- for subclasses
    def _power_up(self) -> None:
        """Reset the device state (power-on)."""

    def _on_bytes(self, data: bytes, now: float) -> None:
        """Bytes the host wrote, received at host time ``now``."""

    def _on_tick(self, now: float) -> float | None:
        """Time-driven work at ``now``; returns the next time it is needed (None: never)."""
        return None

    def _on_delivered(self, tag: Any) -> None:
        """The last byte of a message sent with ``tag`` reached the tty."""

    def _send(self, data: bytes, ready_at: float, tag: Any = None) -> None:
        """Queue ``data`` for the line from host time ``ready_at`` on (dropped if unplugged)."""
        if self._master is None or not data:
            return
        byte_s = line_seconds(1, self._line_rate())
        n_cuts = int(self.rng.integers(0, min(self.max_cuts, len(data) - 1) + 1))
        cuts = sorted(self.rng.choice(np.arange(1, len(data)), size=n_cuts, replace=False)
                      .tolist()) if n_cuts else []
        t = max(ready_at, self._line_free_at)
        for lo, hi in zip([0, *cuts], [*cuts, len(data)], strict=True):
            t += (hi - lo) * byte_s
            self._tx.append(_Chunk(t, data[lo:hi], tag if hi == len(data) else None))
        self._line_free_at = t

    def _name(self) -> str:
        return f"{type(self).__name__} {self.port or '(not started)'}"

    # -- the pty
    def _line_rate(self) -> int:
        if self.baudrate is not None:
            return self.baudrate
        try:
            speed = termios.tcgetattr(self._master)[5]
        except (termios.error, OSError, TypeError):
            return self.default_baudrate
        return self._speeds.get(speed, self.default_baudrate)

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing before the driver configures it
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._tty = os.ttyname(slave)
        self._tx.clear()
        self._line_free_at = 0.0
        if self.link is not None:
            tmp = self.link.with_name(self.link.name + ".new")
            if tmp.is_symlink():
                tmp.unlink()
            tmp.symlink_to(self._tty)
            os.replace(tmp, self.link)

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None
        self._tx.clear()

    def _unplug_now(self) -> float:
        self.unplugged_at = time.monotonic()  # before: the host may notice within microseconds
        self._close_pty()
        return self.unplugged_at

    # -- the thread
    def _run(self) -> None:
        try:
            while not self._stopping:
                now = time.monotonic()
                self._deliver(now)
                wake = [t for t in (self._on_tick(now) if self._master is not None else None,
                                    self._tx[0].at if self._tx else None,
                                    self._stall_until if self._tx else None) if t is not None]
                timeout = max(0.0, min(wake) - time.monotonic()) if wake else None
                fds = [self._wake_r] + ([self._master] if self._master is not None else [])
                ready, _, _ = select.select(fds, [], [], timeout)
                if self._master is not None and self._master in ready:
                    try:
                        data = os.read(self._master, 4096)
                    except OSError:  # BlockingIOError included
                        data = b""
                    if data:
                        self._on_bytes(data, time.monotonic())
                if self._wake_r in ready:  # after the host's bytes: a call sees their effect
                    os.read(self._wake_r, 4096)
                    self._run_commands()
        except BaseException as exc:  # noqa: BLE001 - re-raised by stop()
            self._error = exc
        finally:
            self._run_commands()

    def _run_commands(self) -> None:
        while True:
            try:
                fn, box, done = self._commands.get_nowait()
            except queue.Empty:
                return
            try:
                box["result"] = fn()
            except BaseException as exc:  # noqa: BLE001 - handed to the caller
                box["error"] = exc
            done.set()

    def _deliver(self, now: float) -> None:
        if now < self._stall_until:
            return
        while self._tx and self._tx[0].at <= now and self._master is not None:
            chunk = self._tx[0]
            try:
                written = os.write(self._master, chunk.data)
            except BlockingIOError:
                written = 0
            if written < len(chunk.data):  # the host's input queue is full: wait for it
                chunk.data = chunk.data[written:]
                self.stalls += 1
                self._stall_until = now + _STALL_RETRY_S
                return
            self._tx.popleft()
            if chunk.tag is not None:
                self._on_delivered(chunk.tag)


# ------------------------------------------------------------------------------- Xsens MTi
def _mti_defaults(rate_hz: int) -> list[tuple[int, int]]:
    every = 0xFFFF
    return [(XDI.PACKET_COUNTER, every), (XDI.SAMPLE_TIME_FINE, every),
            (XDI.ACCELERATION, rate_hz), (XDI.RATE_OF_TURN, rate_hz),
            (XDI.MAGNETIC_FIELD, min(rate_hz, 100)), (XDI.QUATERNION, rate_hz),
            (XDI.STATUS_WORD, every)]


class XsensEmulator(PtyDevice):
    """An Xsens MTi on a pseudo-terminal (MT binary protocol, MTData2 stream).

    Parameters
    ----------
    rate_hz : int
        Output rate at power-up (one of the divisors of 400 Hz); SetOutputConfiguration
        changes it to the highest configured frequency.
    measuring : bool
        Power up in measurement mode (streaming), as an MTi with a stored configuration does.
    stop_after : int or None
        Stop generating samples after this many MTData2 messages of one measurement (a run of
        known length).
    unplug_after : int or None
        Unplug (close the pty) right after this many messages reached the tty.
    device_id : int
        Reply to ReqDID.
    product_code : str
        Reply to ReqProductCode.
    **kwargs
        ``link``, ``baudrate``, ``max_cuts``, ``rng`` of :class:`PtyDevice`.

    Attributes
    ----------
    sent : list of int
        Packet counters of the MTData2 messages of the current measurement (since the last
        GoToMeasurement, or power-up) delivered whole to the tty; the counter itself runs on
        from power-up.
    received : list of int
        Message ids the host sent since power-up.
    outputs : list of (int, int)
        Current output configuration ``(data identifier, frequency)``.
    measuring : bool
        True in measurement mode.
    """

    def __init__(self, *, rate_hz: int = 100, measuring: bool = False,
                 stop_after: int | None = None, unplug_after: int | None = None,
                 device_id: int = 0x037003F8, product_code: str = "MTi-300-2A5G4",
                 **kwargs: Any) -> None:
        super().__init__(**kwargs)
        if rate_hz not in VALID_RATES_HZ:
            raise ConfigError(f"rate_hz must be one of {list(VALID_RATES_HZ)}, got {rate_hz!r}")
        for name, value in (("stop_after", stop_after), ("unplug_after", unplug_after)):
            if value is not None:
                check_range(name, value, low=1)
        self.power_up_rate_hz = int(rate_hz)
        self.power_up_measuring = bool(measuring)
        self.stop_after = stop_after
        self.unplug_after = unplug_after
        self.device_id = int(device_id)
        self.product_code = str(product_code)
        self.sent: list[int] = []
        self.received: list[int] = []
        self.outputs: list[tuple[int, int]] = []
        self.measuring = False

    @property
    def rate_hz(self) -> int:
        """The rate of the fastest configured output, Hz."""
        rates = [f for _, f in self.outputs if f != 0xFFFF]
        return max(rates) if rates else self.power_up_rate_hz

    def _power_up(self) -> None:
        self._parser = MTStreamParser()
        self._powered_at = time.monotonic()
        self._counter = 0
        self._generated = 0
        self.sent = []
        self.received = []
        self.outputs = [(int(x), int(f)) for x, f in _mti_defaults(self.power_up_rate_hz)]
        self.measuring = False
        if self.power_up_measuring:
            self._start_measuring(self._powered_at)

    def _start_measuring(self, now: float) -> None:
        self.measuring = True
        self.sent = []
        self._generated = 0
        self._next_sample_at = now + 1.0 / self.rate_hz

    def _on_bytes(self, data: bytes, now: float) -> None:
        for message in self._parser.feed(data):
            self.received.append(message.mid)
            self._answer(message.mid, message.data, now)

    def _answer(self, mid: int, data: bytes, now: float) -> None:
        reply: tuple[int, bytes] | None
        if mid == MID.GO_TO_CONFIG:
            self.measuring = False
            reply = (MID.GO_TO_CONFIG_ACK, b"")
        elif mid == MID.GO_TO_MEASUREMENT:
            reply = (MID.GO_TO_MEASUREMENT_ACK, b"")
        elif self.measuring:
            reply = (MID.ERROR, b"\x04")  # configuration messages need configuration mode
        elif mid == MID.REQ_DID:
            reply = (MID.DEVICE_ID, self.device_id.to_bytes(4, "big"))
        elif mid == MID.REQ_PRODUCT_CODE:
            reply = (MID.PRODUCT_CODE, self.product_code.encode("ascii").ljust(20, b" "))
        elif mid == MID.REQ_FW_REV:
            reply = (MID.FIRMWARE_REV, bytes([1, 8, 2]))
        elif mid == MID.SET_OUTPUT_CONFIGURATION:
            reply = self._configure(data)
        else:
            reply = (MID.ERROR, b"\x04")  # invalid message
        self._send(encode_message(*reply), now)
        if mid == MID.GO_TO_MEASUREMENT:
            self._start_measuring(now)

    def _configure(self, data: bytes) -> tuple[int, bytes]:
        if len(data) % 4 or not data:
            return MID.ERROR, b"\x21"
        outputs = [struct.unpack_from(">HH", data, i) for i in range(0, len(data), 4)]
        for xdi, frequency in outputs:
            top = 100 if xdi & 0xFFF0 == XDI.MAGNETIC_FIELD else 400
            if frequency != 0xFFFF and (frequency not in VALID_RATES_HZ or frequency > top):
                return MID.ERROR, b"\x21"  # invalid parameter
        self.outputs = [(int(x), int(f)) for x, f in outputs]
        return MID.OUTPUT_CONFIGURATION, output_configuration(self.outputs)

    def _on_tick(self, now: float) -> float | None:
        if not self.measuring:
            return None
        while self._next_sample_at <= now:
            if self.stop_after is not None and self._generated >= self.stop_after:
                return None
            self._emit(self._next_sample_at)
            self._next_sample_at += 1.0 / self.rate_hz
        return self._next_sample_at

    def _emit(self, t: float) -> None:
        self._counter = (self._counter + 1) % 65536
        index = self._generated
        self._generated += 1
        payload = self._mtdata2(index, t)
        self._send(encode_message(MID.MT_DATA2, payload), t, tag=self._counter)

    def _mtdata2(self, index: int, t: float) -> bytes:
        """One MTData2 payload: a head turning slowly about its vertical axis."""
        rate = self.rate_hz
        elapsed = t - self._powered_at
        yaw = 0.2 * math.sin(2 * math.pi * 0.5 * elapsed)
        yaw_rate = 0.2 * 2 * math.pi * 0.5 * math.cos(2 * math.pi * 0.5 * elapsed)
        values = {
            XDI.PACKET_COUNTER: struct.pack(">H", self._counter),
            XDI.SAMPLE_TIME_FINE: struct.pack(">I", int(elapsed * 1e4) & 0xFFFFFFFF),
            XDI.ACCELERATION: (0.0, 0.0, 9.81),
            XDI.RATE_OF_TURN: (0.0, 0.0, yaw_rate),
            XDI.MAGNETIC_FIELD: (math.cos(yaw), -math.sin(yaw), 0.5),
            XDI.QUATERNION: (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)),
            XDI.STATUS_WORD: struct.pack(">I", 3),
        }
        out = bytearray()
        for xdi, frequency in self.outputs:
            if frequency != 0xFFFF and index % max(1, rate // frequency):
                continue
            value = values.get(xdi & 0xFFF0)
            if value is None:
                continue
            if not isinstance(value, bytes):
                value = _float_output(value, xdi & 0x3)
            out += struct.pack(">HB", xdi, len(value)) + value
        return bytes(out)

    def _on_delivered(self, tag: Any) -> None:
        self.sent.append(int(tag))
        if self.unplug_after is not None and len(self.sent) >= self.unplug_after:
            self._unplug_now()


def _float_output(values: Sequence[float], precision: int) -> bytes:
    if precision == 0:
        return struct.pack(f">{len(values)}f", *values)
    if precision == 3:
        return struct.pack(f">{len(values)}d", *values)
    if precision == 1:
        return struct.pack(f">{len(values)}i", *(int(round(v * (1 << 20))) for v in values))
    out = bytearray()
    for v in values:
        raw = int(round(v * (1 << 32)))
        out += struct.pack(">Ih", raw & 0xFFFFFFFF, raw >> 32)
    return bytes(out)


# ------------------------------------------------------------------------------- Dynamixel
_RESULT_OK = 0x00
_INSTRUCTION_ERROR = 0x02
_DATA_RANGE_ERROR = 0x04
_DATA_LENGTH_ERROR = 0x05
_DATA_LIMIT_ERROR = 0x06
_ACCESS_ERROR = 0x07
_ALERT = 0x80
_TABLE_SIZE = 147  # X-series control table up to Present Temperature (146)
_RETURN_DELAY = 9  # Return Delay Time register, units of 2 us
_EEPROM_END = 64
_READ_ONLY = (122, _TABLE_SIZE)  # Moving .. Present Temperature


@dataclass
class _Servo:
    """One emulated X-series servo: its control table and motion."""

    dxl_id: int
    table: bytearray
    position: float
    reply_delay_s: float = 0.0
    silent: bool = False

    def get(self, address: int, size: int) -> int:
        return int.from_bytes(self.table[address:address + size], "little", signed=size == 4)

    def put(self, address: int, size: int, value: int) -> None:
        self.table[address:address + size] = int(value).to_bytes(size, "little",
                                                                   signed=value < 0)


class DynamixelEmulator(PtyDevice):
    """Dynamixel X-series servos on a Protocol 2.0 bus behind a pseudo-terminal.

    Parameters
    ----------
    ids : sequence of int
        Servo ids on the bus (1 and 2: pan and tilt of :class:`DynamixelPanTilt`).
    model_number : int
        Model number register (1020: XM430-W350).
    reply_delay_s : float
        Extra delay of every status packet, seconds (on top of the Return Delay Time
        register, 250 x 2 us at power-up), >= 0.
    table : XControlTable
        Register addresses.
    **kwargs
        ``link``, ``baudrate`` (57600 is the X-series default), ``max_cuts``, ``rng`` of
        :class:`PtyDevice`.

    Attributes
    ----------
    instructions : list of (int, int)
        ``(id, instruction)`` of every valid packet the host sent since power-up.
    """

    default_baudrate = 57600

    def __init__(self, ids: Iterable[int] = (1, 2), *, model_number: int = 1020,
                 reply_delay_s: float = 0.0, table: XControlTable = X_SERIES,
                 **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.ids = tuple(int(i) for i in ids)
        if not self.ids or len(set(self.ids)) != len(self.ids) or not all(
                0 <= i < BROADCAST_ID for i in self.ids):
            raise ConfigError(f"ids must be distinct servo ids in 0..252, got {self.ids!r}")
        check_range("reply_delay_s", reply_delay_s, low=0.0)
        self.model_number = int(model_number)
        self.power_up_reply_delay_s = float(reply_delay_s)
        self.table = table
        self.instructions: list[tuple[int, int]] = []
        self._servos: dict[int, _Servo] = {}

    # -- what tests and users change or look at (run in the emulator thread)
    def register(self, dxl_id: int, address: int, size: int) -> int:
        """The value of a register (little-endian, ``size`` 1, 2 or 4 bytes)."""
        return self.call(lambda: self._at(dxl_id, time.monotonic()).get(address, size))

    def set_register(self, dxl_id: int, address: int, size: int, value: int) -> None:
        """Set a register directly (as the servo's firmware would)."""
        self.call(lambda: self._servo(dxl_id).put(address, size, value))

    def set_hardware_error(self, dxl_id: int, bits: int) -> None:
        """Raise Hardware Error Status bits (``HARDWARE_ERRORS``): alert set, torque off."""
        def fault() -> None:
            servo = self._at(dxl_id, time.monotonic())
            servo.put(self.table.hardware_error_status, 1, bits & 0xFF)
            servo.put(self.table.torque_enable, 1, 0)

        self.call(fault)

    def set_reply_delay(self, seconds: float, dxl_id: int | None = None) -> None:
        """Delay the status packets of one servo (or all) by ``seconds`` (>= 0)."""
        check_range("seconds", seconds, low=0.0)
        def change() -> None:
            for i in ([dxl_id] if dxl_id is not None else self.ids):
                self._servo(i).reply_delay_s = float(seconds)

        self.call(change)

    def set_silent(self, dxl_id: int, silent: bool = True) -> None:
        """A servo that executes instructions but never answers (a broken status line)."""
        self.call(lambda: setattr(self._servo(dxl_id), "silent", bool(silent)))

    # -- device
    def _servo(self, dxl_id: int) -> _Servo:
        if dxl_id not in self._servos:
            raise ConfigError(f"no servo with id {dxl_id} on the bus (ids {list(self.ids)})")
        return self._servos[dxl_id]

    def _power_up(self) -> None:
        self._packets = _PacketParser()
        self.instructions = []
        t = self.table
        self._servos = {}
        for dxl_id in self.ids:
            servo = _Servo(dxl_id, bytearray(_TABLE_SIZE), 2048.0,
                           reply_delay_s=self.power_up_reply_delay_s)
            servo.put(0, 2, self.model_number)
            servo.put(6, 1, 45)  # firmware version
            servo.put(7, 1, dxl_id)
            servo.put(8, 1, 1)  # baud rate register: 57600
            servo.put(_RETURN_DELAY, 1, 250)
            servo.put(t.operating_mode, 1, t.position_control_mode)
            servo.put(t.velocity_limit, 4, 265)
            servo.put(t.max_position_limit, 4, 4095)
            servo.put(t.min_position_limit, 4, 0)
            servo.put(t.goal_position, 4, 2048)
            servo.put(t.present_position, 4, 2048)
            self._servos[dxl_id] = servo
        self._moved_at = time.monotonic()

    def _advance(self, now: float) -> None:
        """Move every joint toward its goal at its profile velocity (torque on only)."""
        t = self.table
        dt = max(0.0, now - self._moved_at)
        self._moved_at = now
        for servo in self._servos.values():
            goal = servo.get(t.goal_position, 4)
            units = servo.get(t.profile_velocity, 4)
            torque = servo.get(t.torque_enable, 1) == 1
            step = math.inf if units == 0 else units * 0.229 / 60.0 * 4096 * dt
            delta = goal - servo.position
            moving = torque and abs(delta) > 0.5
            if moving:
                servo.position = goal if abs(delta) <= step else servo.position + math.copysign(
                    step, delta)
                moving = abs(goal - servo.position) > 0.5
            servo.put(t.present_position, 4, int(round(servo.position)))
            servo.put(t.moving, 1, int(moving))
            servo.put(t.present_velocity, 4,
                      int(math.copysign(units, delta)) if moving else 0)

    def _at(self, dxl_id: int, now: float) -> _Servo:
        self._advance(now)
        return self._servo(dxl_id)

    def _on_bytes(self, data: bytes, now: float) -> None:
        for dxl_id, instruction, params in self._packets.feed(data):
            self.instructions.append((dxl_id, instruction))
            self._advance(now)
            self._execute(dxl_id, instruction, params, now)

    def _execute(self, dxl_id: int, instruction: int, params: bytes, now: float) -> None:
        targets = self.ids if dxl_id == BROADCAST_ID else (
            (dxl_id,) if dxl_id in self._servos else ())
        if instruction == Instruction.SYNC_READ and dxl_id == BROADCAST_ID and len(params) >= 4:
            address, size = struct.unpack_from("<HH", params)
            for i in params[4:]:
                if i in self._servos:
                    self._status(i, *self._read(self._servos[i], address, size), now)
            return
        if instruction == Instruction.SYNC_WRITE and dxl_id == BROADCAST_ID and len(params) >= 4:
            address, size = struct.unpack_from("<HH", params)
            for k in range(4, len(params) - size + 1, size + 1):
                if params[k] in self._servos:
                    self._write(self._servos[params[k]], address, params[k + 1:k + 1 + size])
            return
        for i in targets:
            servo = self._servos[i]
            if instruction == Instruction.PING:
                result = (_RESULT_OK, servo.table[0:2] + servo.table[6:7])
            elif instruction == Instruction.READ and len(params) == 4:
                result = self._read(servo, *struct.unpack("<HH", params))
            elif instruction == Instruction.WRITE and len(params) >= 3:
                result = (self._write(servo, struct.unpack_from("<H", params)[0], params[2:]),
                          b"")
            else:
                result = (_INSTRUCTION_ERROR, b"")
            if dxl_id != BROADCAST_ID or instruction == Instruction.PING:
                self._status(i, *result, now)

    def _read(self, servo: _Servo, address: int, size: int) -> tuple[int, bytes]:
        if address + size > _TABLE_SIZE or size == 0:
            return _DATA_RANGE_ERROR, b""
        return _RESULT_OK, bytes(servo.table[address:address + size])

    def _write(self, servo: _Servo, address: int, data: bytes) -> int:
        t = self.table
        end = address + len(data)
        if not data or end > _TABLE_SIZE:
            return _DATA_RANGE_ERROR
        torque_on = servo.get(t.torque_enable, 1) == 1
        if address < _EEPROM_END and torque_on:
            return _ACCESS_ERROR  # the EEPROM area is writable with torque off only
        if address < _READ_ONLY[1] and end > _READ_ONLY[0]:
            return _ACCESS_ERROR
        if address <= t.goal_position < end:
            if end < t.goal_position + 4:
                return _DATA_LENGTH_ERROR
            goal = int.from_bytes(data[t.goal_position - address:t.goal_position - address + 4],
                                  "little", signed=True)
            low, high = servo.get(t.min_position_limit, 4), servo.get(t.max_position_limit, 4)
            if not low <= goal <= high:
                return _DATA_LIMIT_ERROR
        if address <= t.torque_enable < end and servo.get(t.hardware_error_status, 1):
            data = bytearray(data)
            data[t.torque_enable - address] = 0  # no torque until rebooted
        servo.table[address:end] = data
        return _RESULT_OK

    def _status(self, dxl_id: int, error: int, params: bytes, now: float) -> None:
        servo = self._servos[dxl_id]
        if servo.silent:
            return
        if servo.get(self.table.hardware_error_status, 1):
            error |= _ALERT
        delay = servo.get(_RETURN_DELAY, 1) * 2e-6 + servo.reply_delay_s
        self._send(instruction_packet(dxl_id, Instruction.STATUS, bytes([error]) + params),
                   now + delay)


class _PacketParser:
    """Protocol 2.0 packets (any instruction) from a byte stream: ``(id, instruction, params)``."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.crc_errors = 0

    def feed(self, data: bytes) -> list[tuple[int, int, bytes]]:
        buf = self._buf
        buf += data
        out = []
        pos = 0
        while True:
            start = buf.find(HEADER, pos)
            if start < 0:
                pos = max(pos, len(buf) - (len(HEADER) - 1))
                break
            pos = start
            if len(buf) - pos < 7:
                break
            length = buf[pos + 5] | (buf[pos + 6] << 8)
            end = pos + 7 + length
            if length < 3:
                pos += 1
                continue
            if end > len(buf):
                break
            packet = bytes(buf[pos:end])
            if crc16(packet[:-2]) != int.from_bytes(packet[-2:], "little"):
                self.crc_errors += 1
                pos += 1
                continue
            body = unstuff(packet[7:-2])
            out.append((packet[4], body[0], body[1:]))
            pos = end
        del buf[:pos]
        return out
