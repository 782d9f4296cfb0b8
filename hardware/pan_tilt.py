"""Pan-tilt head on Dynamixel servos: Protocol 2.0 packets, CRC-16, limits and emergency stop.

The IMPEP head turns its cameras, microphones and IMU with a motorised pan-tilt unit (thesis
sec. 2.2.1, Fig. 2.3; a second PC drives its motors, sec. 4.2.1, Fig. 4.4). The thesis does not
name the motor protocol, so impep speaks one that is publicly and completely documented:
ROBOTIS **Dynamixel Protocol 2.0**, with the X-series control table (XM430/XH430/XL430 ...).
Chosen over the FLIR/DP PTU ASCII protocol because (1) every byte is specified (header,
byte stuffing, CRC-16 and status errors), so the driver is testable byte by byte against the
manual's example packets; (2) Dynamixel servos are what research pan-tilt heads are commonly
built from today; (3) the servo reports position, velocity and a "moving" flag in one sync
read, which is what :class:`impep.hardware.interfaces.HeadState` needs, and enforces position limits
in its own EEPROM as a second line of defence.

Packet (instruction and status)
    ``FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAM... | CRC_L CRC_H``: the length counts
    instruction, parameters and CRC (after stuffing); wherever ``FF FF FD`` occurs after the
    header an extra ``FD`` is inserted (byte stuffing) so that the header cannot appear inside
    a packet; the CRC is CRC-16/IBM (polynomial 0x8005, initial value 0, not reflected) over
    everything from the header to the last parameter, sent little-endian. A status packet has
    instruction 0x55 followed by an error byte (bit 7: hardware alert; bits 0-6: result
    error) and its parameters. Multi-byte values are little-endian.

Safety
    Every command is clipped to :class:`HeadLimits` in software (position, speed, acceleration)
    before it is sent; at :meth:`DynamixelPanTilt.open` the same limits are written to the
    servos' EEPROM position and velocity limits. :meth:`~DynamixelPanTilt.stop` is an
    emergency stop: it commands each joint to hold its present position and latches, so no
    further motion is accepted until :meth:`~DynamixelPanTilt.resume`; if the servos cannot be
    reached to hold, it broadcasts torque-off (the head becomes limp rather than keep moving).

Examples
--------
>>> ping_packet(1).hex(" ")
'ff ff fd 00 01 03 00 01 19 4e'
>>> write_packet(1, 116, (512).to_bytes(4, "little")).hex(" ")
'ff ff fd 00 01 09 00 03 74 00 00 02 00 00 ca 89'
>>> parser = StatusParser()
>>> parser.feed(bytes.fromhex("ff ff fd 00 01 08 00 55 00 a6 00 00 00 8c c0"))
[StatusPacket(dxl_id=1, error=0, params=b'\\xa6\\x00\\x00\\x00')]
"""

from __future__ import annotations

import errno
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np

from impep.models.errors import ConfigError, DeviceError, check_range

from .interfaces import Clock, DeviceInfo, DeviceStats, HeadLimits, HeadState
from .timing import Deadline, MonotonicClock
from .transports import ByteTransport, SerialTransport

__all__ = [
    "BROADCAST_ID",
    "HARDWARE_ERRORS",
    "HEADER",
    "Instruction",
    "JointConfig",
    "STATUS_ERRORS",
    "StatusPacket",
    "StatusParser",
    "X_SERIES",
    "XControlTable",
    "DynamixelPanTilt",
    "crc16",
    "instruction_packet",
    "ping_packet",
    "read_packet",
    "stuff",
    "sync_read_packet",
    "sync_write_packet",
    "unstuff",
    "write_packet",
]

log = logging.getLogger(__name__)

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
_MAX_ID = 0xFC
_MAX_LENGTH = 1024  # far above any packet this driver exchanges; longer lengths are garbage


class Instruction(IntEnum):
    """Protocol 2.0 instruction codes."""

    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    FACTORY_RESET = 0x06
    REBOOT = 0x08
    CLEAR = 0x10
    STATUS = 0x55
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83
    BULK_READ = 0x92
    BULK_WRITE = 0x93


#: Result error codes of a status packet (error byte, bits 0-6).
STATUS_ERRORS = {
    0x01: "result fail",
    0x02: "instruction error",
    0x03: "CRC error",
    0x04: "data range error",
    0x05: "data length error",
    0x06: "data limit error",
    0x07: "access error",
}
#: Bits of the X-series Hardware Error Status register (address 70).
HARDWARE_ERRORS = {
    0: "input voltage error",
    2: "overheating",
    3: "motor encoder error",
    4: "electrical shock",
    5: "overload",
}


@dataclass(frozen=True)
class XControlTable:
    """Addresses (bytes) of the X-series control table registers the driver uses."""

    operating_mode: int = 11
    velocity_limit: int = 44
    max_position_limit: int = 48
    min_position_limit: int = 52
    torque_enable: int = 64
    hardware_error_status: int = 70
    profile_acceleration: int = 108
    profile_velocity: int = 112
    goal_position: int = 116
    moving: int = 122
    present_velocity: int = 128
    present_position: int = 132
    position_control_mode: int = 3


X_SERIES = XControlTable()


# --------------------------------------------------------------------------- CRC, packets
def _crc_table() -> tuple[int, ...]:
    # CRC-16/IBM as ROBOTIS specifies it (poly 0x8005, MSB first, init 0). No maintained
    # library is in impep's dependencies for this; the table is the textbook construction.
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data: bytes) -> int:
    """CRC-16 of Dynamixel Protocol 2.0 over ``data`` (header through last parameter).

    >>> hex(crc16(bytes.fromhex("ff ff fd 00 01 03 00 01")))
    '0x4e19'
    """
    crc = 0
    for byte in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ byte) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Insert ``FD`` after every ``FF FF FD`` (byte stuffing of instruction + parameters).

    >>> stuff(bytes.fromhex("03 ff ff fd 01")).hex(" ")
    '03 ff ff fd fd 01'
    """
    return bytes(body).replace(b"\xff\xff\xfd", b"\xff\xff\xfd\xfd")


def unstuff(body: bytes) -> bytes:
    """Remove the stuffing bytes (inverse of :func:`stuff`)."""
    return bytes(body).replace(b"\xff\xff\xfd\xfd", b"\xff\xff\xfd")


def _check_id(dxl_id: int, *, broadcast: bool = False) -> int:
    top = BROADCAST_ID if broadcast else _MAX_ID
    if not (isinstance(dxl_id, (int, np.integer)) and 0 <= int(dxl_id) <= top):
        raise ConfigError(f"Dynamixel id must be an integer in 0..{top}, got {dxl_id!r}")
    return int(dxl_id)


def instruction_packet(dxl_id: int, instruction: int, params: bytes = b"") -> bytes:
    """A complete instruction packet (header, id, length, stuffed body, CRC).

    Parameters
    ----------
    dxl_id : int
        Servo id 0..252, or :data:`BROADCAST_ID` (0xFE).
    instruction : int
        :class:`Instruction` code.
    params : bytes
        Parameters (little-endian values).
    """
    dxl_id = _check_id(dxl_id, broadcast=True)
    body = stuff(bytes([int(instruction)]) + bytes(params))
    length = len(body) + 2
    packet = HEADER + bytes([dxl_id, length & 0xFF, length >> 8]) + body
    return packet + crc16(packet).to_bytes(2, "little")


def ping_packet(dxl_id: int) -> bytes:
    """PING: the servo answers with its model number and firmware version."""
    return instruction_packet(dxl_id, Instruction.PING)


def read_packet(dxl_id: int, address: int, length: int) -> bytes:
    """READ ``length`` bytes from ``address`` of one servo's control table."""
    return instruction_packet(dxl_id, Instruction.READ, _u16(address) + _u16(length))


def write_packet(dxl_id: int, address: int, data: bytes) -> bytes:
    """WRITE ``data`` at ``address`` of one servo (or broadcast, which gets no reply)."""
    return instruction_packet(dxl_id, Instruction.WRITE, _u16(address) + bytes(data))


def sync_read_packet(ids: Sequence[int], address: int, length: int) -> bytes:
    """SYNC READ the same register block of several servos (one status packet each).

    >>> sync_read_packet([1, 2], 132, 4).hex(" ")
    'ff ff fd 00 fe 09 00 82 84 00 04 00 01 02 ce fa'
    """
    params = _u16(address) + _u16(length) + bytes(_check_id(i) for i in ids)
    return instruction_packet(BROADCAST_ID, Instruction.SYNC_READ, params)


def sync_write_packet(address: int, length: int, items: Mapping[int, bytes]) -> bytes:
    """SYNC WRITE one register block of several servos (no reply).

    >>> sync_write_packet(116, 4, {1: (150).to_bytes(4, "little"),
    ...                            2: (170).to_bytes(4, "little")}).hex(" ")
    'ff ff fd 00 fe 11 00 83 74 00 04 00 01 96 00 00 00 02 aa 00 00 00 82 87'
    """
    params = bytearray(_u16(address) + _u16(length))
    for dxl_id, data in items.items():
        if len(data) != length:
            raise ConfigError(f"sync write data for id {dxl_id} must be {length} bytes, "
                              f"got {len(data)}")
        params += bytes([_check_id(dxl_id)]) + bytes(data)
    return instruction_packet(BROADCAST_ID, Instruction.SYNC_WRITE, bytes(params))


def _u16(value: int) -> bytes:
    if not 0 <= int(value) <= 0xFFFF:
        raise ConfigError(f"address/length must be in 0..65535, got {value!r}")
    return int(value).to_bytes(2, "little")


@dataclass(frozen=True)
class StatusPacket:
    """A status packet: servo id, error byte, parameters (unstuffed)."""

    dxl_id: int
    error: int
    params: bytes

    @property
    def alert(self) -> bool:
        """Bit 7: the servo has a hardware error (read Hardware Error Status)."""
        return bool(self.error & 0x80)

    @property
    def result_error(self) -> int:
        """Bits 0-6: the instruction's result error (0 = success)."""
        return self.error & 0x7F


class StatusParser:
    """Reassemble status packets from a byte stream, resynchronising on the header.

    Attributes
    ----------
    crc_errors : int
        Candidate packets whose CRC failed.
    skipped_bytes : int
        Bytes that belonged to no valid packet.
    other_packets : int
        Valid packets that were not status packets (an adapter echoing instructions).
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.crc_errors = 0
        self.skipped_bytes = 0
        self.other_packets = 0

    def feed(self, data: bytes) -> list[StatusPacket]:
        """Add bytes; return the status packets they complete, in order."""
        buf = self._buf
        buf += data
        out: list[StatusPacket] = []
        pos = 0
        while True:
            start = buf.find(HEADER, pos)
            if start < 0:
                keep = max(pos, len(buf) - (len(HEADER) - 1))  # a header may straddle reads
                self.skipped_bytes += keep - pos
                pos = keep
                break
            self.skipped_bytes += start - pos
            pos = start
            if len(buf) - pos < 7:
                break
            length = buf[pos + 5] | (buf[pos + 6] << 8)
            if length < 3 or length > _MAX_LENGTH:
                self.skipped_bytes += 1
                pos += 1
                continue
            end = pos + 7 + length
            if end > len(buf):
                break
            packet = bytes(buf[pos:end])
            if crc16(packet[:-2]) != int.from_bytes(packet[-2:], "little"):
                self.crc_errors += 1
                self.skipped_bytes += 1
                pos += 1
                continue
            pos = end
            body = unstuff(packet[7:-2])
            if body[0] != Instruction.STATUS or len(body) < 2:
                self.other_packets += 1
                continue
            out.append(StatusPacket(dxl_id=packet[4], error=body[1], params=body[2:]))
        del buf[:pos]
        return out


# --------------------------------------------------------------------------------- driver
@dataclass(frozen=True)
class JointConfig:
    """How one joint maps onto its servo.

    Parameters
    ----------
    dxl_id : int
        Servo id on the bus.
    zero_ticks : int
        Encoder reading at joint angle 0 (head looking straight ahead, level).
    direction : {1, -1}
        +1 when the servo's positive (counter-clockwise seen from the horn) turn is the
        joint's positive direction (pan to the left, tilt up; DESIGN sec. 3).
    ticks_per_rev : int
        Encoder resolution (4096 on X-series).
    velocity_unit_rpm : float
        One velocity unit in rev/min (0.229 on X-series).
    acceleration_unit_rpm2 : float
        One profile-acceleration unit in rev/min^2 (214.577 on X-series).
    """

    dxl_id: int
    zero_ticks: int = 2048
    direction: int = 1
    ticks_per_rev: int = 4096
    velocity_unit_rpm: float = 0.229
    acceleration_unit_rpm2: float = 214.577

    def __post_init__(self) -> None:
        _check_id(self.dxl_id)
        if self.direction not in (1, -1):
            raise ConfigError(f"direction must be 1 or -1, got {self.direction!r}")
        check_range("ticks_per_rev", self.ticks_per_rev, low=1)
        check_range("zero_ticks", self.zero_ticks, low=0, high=self.ticks_per_rev - 1)
        check_range("velocity_unit_rpm", self.velocity_unit_rpm, low=0, low_inclusive=False)
        check_range("acceleration_unit_rpm2", self.acceleration_unit_rpm2, low=0,
                    low_inclusive=False)

    def ticks(self, angle: float) -> int:
        """Encoder ticks for a joint angle in radians."""
        return int(round(self.zero_ticks
                         + self.direction * angle * self.ticks_per_rev / (2 * math.pi)))

    def angle(self, ticks: int) -> float:
        """Joint angle in radians for encoder ticks."""
        return self.direction * (ticks - self.zero_ticks) * 2 * math.pi / self.ticks_per_rev

    def velocity_units(self, speed: float) -> int:
        """Profile-velocity units for a speed in rad/s (at least 1: 0 means unlimited)."""
        rpm = abs(speed) * 60.0 / (2 * math.pi)
        return max(1, int(math.floor(rpm / self.velocity_unit_rpm)))

    def speed(self, units: int) -> float:
        """Joint speed in rad/s for signed velocity units."""
        return self.direction * units * self.velocity_unit_rpm * 2 * math.pi / 60.0

    def acceleration_units(self, acceleration: float) -> int:
        """Profile-acceleration units for rad/s^2 (at least 1: 0 means unlimited)."""
        rpm2 = abs(acceleration) * 3600.0 / (2 * math.pi)
        return max(1, int(math.floor(rpm2 / self.acceleration_unit_rpm2)))


def _i32(data: bytes) -> int:
    return int.from_bytes(data[:4], "little", signed=True)


def _le32(value: int) -> bytes:
    return int(value).to_bytes(4, "little", signed=value < 0)


class DynamixelPanTilt:
    """A pan-tilt head of two Dynamixel X-series servos (implements :class:`PanTiltHead`).

    Parameters
    ----------
    transport : ByteTransport
        The bus adapter (:meth:`serial` builds a U2D2 / USB-serial one).
    pan, tilt : JointConfig
        Servo id and encoder mapping of each joint (ids 1 and 2 by default).
    limits : HeadLimits
        Joint, speed and acceleration limits, enforced on every command.
    clock : Clock or None
        Host clock for :class:`HeadState` timestamps.
    timeout : float
        Seconds to wait for a status packet.
    eeprom_limits : bool
        Write the position and velocity limits into the servos' EEPROM at :meth:`open` (a
        second line of defence if the host crashes mid-move).
    table : XControlTable
        Register addresses.

    Attributes
    ----------
    stats : DeviceStats
        ``samples`` (state reads), ``checksum_errors`` (status CRC failures), ``timeouts``.
    clipped_commands : int
        Commands that exceeded a limit and were clipped.
    stopped : bool
        True after an emergency stop until :meth:`resume`.
    """

    def __init__(self, transport: ByteTransport, *, pan: JointConfig | None = None,
                 tilt: JointConfig | None = None, limits: HeadLimits | None = None,
                 clock: Clock | None = None, timeout: float = 0.1,
                 eeprom_limits: bool = True, table: XControlTable = X_SERIES) -> None:
        self.transport = transport
        self.pan = pan or JointConfig(1)
        self.tilt = tilt or JointConfig(2)
        if self.pan.dxl_id == self.tilt.dxl_id:
            raise ConfigError(f"pan and tilt need different servo ids, both are "
                              f"{self.pan.dxl_id}")
        self.limits = limits or HeadLimits()
        for name, (low, high) in (("pan", self.limits.pan), ("tilt", self.limits.tilt)):
            if not (math.isfinite(low) and math.isfinite(high) and low < high):
                raise ConfigError(f"limits.{name} must be a finite (low, high) with low < high, "
                                  f"got {(low, high)!r}")
        check_range("limits.max_speed", self.limits.max_speed, low=0.0, low_inclusive=False)
        check_range("limits.max_acceleration", self.limits.max_acceleration, low=0.0,
                    low_inclusive=False)
        check_range("timeout", timeout, low=0.0, low_inclusive=False)
        self.clock = clock or MonotonicClock()
        self.timeout = float(timeout)
        self.eeprom_limits = bool(eeprom_limits)
        self.table = table
        self.info = DeviceInfo(kind="head", driver="dynamixel", address=transport.address,
                               description="Dynamixel Protocol 2.0 pan-tilt head")
        self.stats = DeviceStats()
        self.clipped_commands = 0
        self.stopped = False
        self.model_numbers: dict[int, int] = {}
        self._parser = StatusParser()
        self._open = False

    @classmethod
    def serial(cls, port: str, baudrate: int = 57600, **kwargs: Any) -> DynamixelPanTilt:
        """A head on a USB-serial adapter (U2D2); 57600 baud is the X-series default."""
        return cls(SerialTransport(port, baudrate), **kwargs)

    @property
    def _joints(self) -> tuple[JointConfig, JointConfig]:
        return self.pan, self.tilt

    def _name(self, dxl_id: int | None = None) -> str:
        suffix = f" id {dxl_id}" if dxl_id is not None else ""
        return f"head {self.transport.address}{suffix}"

    # -- bus transactions
    def _drain(self) -> None:
        for _ in range(64):
            if not self.transport.read(4096, timeout=0.0):
                return

    def _transact(self, packet: bytes, reply_ids: Sequence[int]) -> dict[int, StatusPacket]:
        self._drain()
        self.transport.write(packet, timeout=self.timeout)
        replies: dict[int, StatusPacket] = {}
        deadline = Deadline(self.timeout, clock=self.clock)
        while len(replies) < len(reply_ids):
            chunk = self.transport.read(4096, timeout=min(0.02, deadline.remaining()))
            for status in self._parser.feed(chunk):
                if status.dxl_id in reply_ids:
                    replies[status.dxl_id] = status
            self.stats.checksum_errors = self._parser.crc_errors
            if len(replies) < len(reply_ids) and deadline.expired():
                self.stats.timeouts += 1
                missing = [i for i in reply_ids if i not in replies]
                raise DeviceError(
                    f"no status packet from Dynamixel id(s) {missing} within {self.timeout:g} s: "
                    "check the servo power supply, the ids and the baud rate",
                    code=errno.ETIMEDOUT, device=self._name())
        for dxl_id in reply_ids:
            self._check_status(replies[dxl_id])
        return replies

    def _check_status(self, status: StatusPacket) -> None:
        if status.result_error:
            meaning = STATUS_ERRORS.get(status.result_error, "unknown error")
            raise DeviceError(f"Dynamixel id {status.dxl_id} rejected the instruction: "
                              f"{meaning}", code=status.error, device=self._name(status.dxl_id))
        if status.alert:
            detail = self._hardware_error(status.dxl_id)
            raise DeviceError(f"Dynamixel id {status.dxl_id} reports a hardware error: {detail}; "
                              "its torque is off until it is rebooted", code=status.error,
                              device=self._name(status.dxl_id))

    def _hardware_error(self, dxl_id: int) -> str:
        try:
            self._drain()
            self.transport.write(read_packet(dxl_id, self.table.hardware_error_status, 1),
                                 timeout=self.timeout)
            deadline = Deadline(self.timeout, clock=self.clock)
            while not deadline.expired():
                for status in self._parser.feed(self.transport.read(64, timeout=0.02)):
                    if status.dxl_id == dxl_id and status.params:
                        bits = status.params[0]
                        names = [name for bit, name in HARDWARE_ERRORS.items() if bits >> bit & 1]
                        return ", ".join(names) or f"status 0x{bits:02X}"
        except DeviceError:
            pass
        return "unknown (the Hardware Error Status register could not be read)"

    def _write(self, dxl_id: int, address: int, data: bytes) -> None:
        self._transact(write_packet(dxl_id, address, data), [dxl_id])

    def _sync_write(self, address: int, items: Mapping[int, bytes]) -> None:
        length = len(next(iter(items.values())))
        self._drain()
        self.transport.write(sync_write_packet(address, length, items), timeout=self.timeout)

    # -- life cycle
    def open(self) -> None:
        """Ping both servos, write limits and profiles, enable torque.

        Raises
        ------
        DeviceError
            If a servo does not answer, rejects a write, or reports a hardware error.
        """
        self.transport.open()
        try:
            for joint in self._joints:
                reply = self._transact(ping_packet(joint.dxl_id), [joint.dxl_id])
                params = reply[joint.dxl_id].params
                if len(params) >= 2:
                    self.model_numbers[joint.dxl_id] = int.from_bytes(params[:2], "little")
            t = self.table
            for joint, (low, high) in zip(self._joints, (self.limits.pan, self.limits.tilt),
                                          strict=True):
                self._write(joint.dxl_id, t.torque_enable, b"\x00")
                if self.eeprom_limits:
                    ticks = sorted((joint.ticks(low), joint.ticks(high)))
                    self._write(joint.dxl_id, t.operating_mode, bytes([t.position_control_mode]))
                    self._write(joint.dxl_id, t.min_position_limit, _le32(ticks[0]))
                    self._write(joint.dxl_id, t.max_position_limit, _le32(ticks[1]))
                    self._write(joint.dxl_id, t.velocity_limit,
                                _le32(joint.velocity_units(self.limits.max_speed)))
                self._write(joint.dxl_id, t.profile_acceleration,
                            _le32(joint.acceleration_units(self.limits.max_acceleration)))
                self._write(joint.dxl_id, t.profile_velocity,
                            _le32(joint.velocity_units(self.limits.max_speed)))
                self._write(joint.dxl_id, t.torque_enable, b"\x01")
        except DeviceError:
            self.transport.close()
            raise
        self._open = True

    def close(self) -> None:
        """Close the bus (the servos keep their torque and hold the last goal); safe twice."""
        self._open = False
        self.transport.close()

    def _require_open(self) -> None:
        if not self._open:
            raise DeviceError("the head is not open; call open() first", device=self._name())

    # -- PanTiltHead
    def clip(self, pan: float, tilt: float, speed: float | None = None) -> tuple[float, float,
                                                                                 float]:
        """The command actually sent: angles and speed clipped to the limits.

        Raises
        ------
        ConfigError
            If an angle is not finite or the speed is not > 0.
        """
        check_range("pan", pan)
        check_range("tilt", tilt)
        if speed is None:
            speed = self.limits.max_speed
        check_range("speed", speed, low=0.0, low_inclusive=False)
        clipped = (float(np.clip(pan, *self.limits.pan)), float(np.clip(tilt, *self.limits.tilt)),
                   float(min(speed, self.limits.max_speed)))
        return clipped

    def command(self, pan: float, tilt: float, *, speed: float | None = None) -> None:
        """Start moving toward ``(pan, tilt)`` radians at ``speed`` rad/s (clipped to limits).

        Raises
        ------
        DeviceError
            After an emergency stop (call :meth:`resume` first), or on a bus failure.
        ConfigError
            If an angle is not finite or the speed is not > 0.
        """
        self._require_open()
        if self.stopped:
            raise DeviceError("emergency stop is engaged; call resume() before commanding "
                              "the head again", device=self._name())
        goal_pan, goal_tilt, goal_speed = self.clip(pan, tilt, speed)
        if (goal_pan, goal_tilt) != (float(pan), float(tilt)) or (
                speed is not None and goal_speed < speed):
            self.clipped_commands += 1
            log.info("head command (%.4f, %.4f) rad clipped to (%.4f, %.4f)", pan, tilt,
                     goal_pan, goal_tilt)
        # One sync write of profile velocity (112..115) and goal position (116..119).
        items = {joint.dxl_id: _le32(joint.velocity_units(goal_speed)) + _le32(joint.ticks(goal))
                 for joint, goal in zip(self._joints, (goal_pan, goal_tilt), strict=True)}
        self._sync_write(self.table.profile_velocity, items)

    def _present(self) -> dict[int, tuple[bool, int, int]]:
        t = self.table
        length = t.present_position + 4 - t.moving
        ids = [j.dxl_id for j in self._joints]
        replies = self._transact(sync_read_packet(ids, t.moving, length), ids)
        out = {}
        for dxl_id, status in replies.items():
            p = status.params
            if len(p) != length:
                self.stats.skipped_packets += 1
                raise DeviceError(f"Dynamixel id {dxl_id} returned {len(p)} bytes, expected "
                                  f"{length}", device=self._name(dxl_id))
            velocity = _i32(p[t.present_velocity - t.moving:])
            position = _i32(p[t.present_position - t.moving:])
            out[dxl_id] = (bool(p[0]), velocity, position)
        return out

    def state(self) -> HeadState:
        """The current encoder reading (one sync read of both servos)."""
        self._require_open()
        present = self._present()
        now = self.clock.now()
        (pan_moving, pan_v, pan_p), (tilt_moving, tilt_v, tilt_p) = (
            present[self.pan.dxl_id], present[self.tilt.dxl_id])
        self.stats.samples += 1
        return HeadState(t=now, pan=self.pan.angle(pan_p), tilt=self.tilt.angle(tilt_p),
                         pan_velocity=self.pan.speed(pan_v),
                         tilt_velocity=self.tilt.speed(tilt_v),
                         moving=pan_moving or tilt_moving)

    def stop(self) -> None:
        """Emergency stop: hold the present position now, and refuse motion until resumed.

        If the servos cannot be read, torque is switched off on the whole bus (broadcast) so
        that the head cannot keep moving, and the :class:`DeviceError` is raised.
        """
        self.stopped = True
        try:
            present = self._present()
            items = {dxl_id: _le32(position) for dxl_id, (_m, _v, position) in present.items()}
            self._sync_write(self.table.goal_position, items)
        except DeviceError as exc:
            log.error("emergency stop could not hold position (%s); switching torque off", exc)
            try:
                self.transport.write(write_packet(BROADCAST_ID, self.table.torque_enable,
                                                  b"\x00"), timeout=self.timeout)
            except DeviceError:
                pass
            raise

    def resume(self) -> None:
        """Release the emergency stop latch (the head stays where it is).

        After a stop that had to switch torque off, call :meth:`open` again to re-enable it.
        """
        self.stopped = False
