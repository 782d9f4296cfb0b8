"""Xsens MTi driver: the MT binary communication protocol, MTData2 parsing and an :class:`IMU`.

The IMPEP head's inertial sensor is an Xsens MTi (thesis sec. 2.2.1: "digital output of 3D
acceleration, 3D rate of turn (rate gyro) and 3D earth-magnetic field data"; its readings
feed the vestibular model of eqs 2.7-2.8 and the camera-IMU calibration of eqs 4.7-4.8).
This module implements, from Xsens' public *MT Low-Level Communication Protocol*
documentation, what impep needs of it:

Framing (Xbus message)
    ``PRE BID MID LEN [EXTLEN_H EXTLEN_L] DATA... CS``: preamble 0xFA, bus id 0xFF for the
    device itself, message id, length (0xFF announces a two-byte big-endian extended length,
    used only for data longer than 254 bytes), data, and a checksum chosen so that the byte sum
    from BID through CS is 0 modulo 256 (:func:`checksum`, :func:`encode_message`).
Configuration
    GoToConfig (0x30, ack 0x31), SetOutputConfiguration (0xC0, ack 0xC1 echoing what the device
    applied; data = one big-endian ``(data identifier, output frequency)`` pair of uint16 per
    output), GoToMeasurement (0x10, ack 0x11), ReqDID (0x00 -> 0x01), ReqProductCode
    (0x1C -> 0x1D), and Error (0x42, one error-code byte).
MTData2 (0x36)
    A sequence of ``XDI (uint16) | size (uint8) | value`` packets, big-endian. The two low bits
    of a data identifier select the precision (0 float32, 1 fixed-point 12.20, 2 fixed-point
    16.32, 3 float64), bits 2-3 the frame (ENU, NED, NWU). Integer outputs (packet counter,
    sample times, pressure, status) have one fixed encoding and are matched on the type part
    too, whatever format bits the configuration set (MT Manager sends pressure as 0x3013).
    :func:`parse_mtdata2` decodes one message; :func:`decode_mtdata2_batch` decodes many of
    one layout with one NumPy view. NaN and garbage floats decode silently (no NumPy warning).
Streaming
    :class:`MTStreamParser` reassembles messages split across reads, resynchronises after
    garbage on the next preamble, counts checksum failures and skipped bytes, and never waits
    forever: an incomplete candidate is resolved by more bytes or by :meth:`~MTStreamParser.flush`.
    The driver keeps a half-received message across reads (a read that ends between two USB
    or serial transfers loses nothing) and flushes only when the stream ends.

:class:`XsensMTi` puts the device in configuration mode, sets the outputs (packet counter,
sample time, acceleration, rate of turn, magnetic field, orientation quaternion) at ``rate_hz``,
starts measurement and delivers :class:`impep.hardware.interfaces.ImuSample` objects over a
:class:`impep.hardware.transports.ByteTransport` (native USB via pyusb, or an FTDI serial port).

Units: acceleration in m/s^2 (specific force, +9.81 along the upward axis at rest), rate of
turn in rad/s, magnetic field in arbitrary units normalised to the local earth field,
orientation as a unit quaternion ``(w, x, y, z)`` of the sensor frame in the earth frame,
Euler angles converted from the device's degrees to radians, temperature in degrees Celsius,
pressure in Pa, SampleTimeFine in ticks of 100 microseconds.

Examples
--------
>>> encode_message(MID.GO_TO_CONFIG).hex(" ")
'fa ff 30 00 d1'
>>> parser = MTStreamParser()
>>> frame = encode_message(MID.MT_DATA2, bytes.fromhex("1020 02 4682"))
>>> [m.mid for m in parser.feed(b"\\x00garbage" + frame[:4])], parser.skipped_bytes
([], 8)
>>> [parse_mtdata2(m.data).packet_counter for m in parser.feed(frame[4:])]
[18050]
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from enum import IntEnum
from typing import Any

import numpy as np

from impep.models.errors import ConfigError, DeviceError, check_range

from .interfaces import Clock, DeviceInfo, DeviceStats, ImuSample
from .timing import Deadline, MonotonicClock
from .transports import ByteTransport, SerialTransport, UsbBulkTransport

__all__ = [
    "BUS_ID_MASTER",
    "ERROR_CODES",
    "MAX_DATA_LENGTH",
    "MID",
    "MTData2",
    "MTStreamParser",
    "Message",
    "PREAMBLE",
    "VALID_RATES_HZ",
    "XDI",
    "XSENS_VENDOR_ID",
    "XsensMTi",
    "checksum",
    "decode_message",
    "decode_mtdata2_batch",
    "encode_message",
    "output_configuration",
    "parse_mtdata2",
    "parse_output_configuration",
]

log = logging.getLogger(__name__)

PREAMBLE = 0xFA
BUS_ID_MASTER = 0xFF
_EXTENDED = 0xFF
#: Largest data field accepted: the MT documentation's maximum extended message payload.
MAX_DATA_LENGTH = 2048
#: USB vendor id of Xsens (natively enumerating MTi-10/100 series).
XSENS_VENDOR_ID = 0x2639
#: Output rates the MTi-10/100 series accept: the divisors of its 400 Hz output clock.
VALID_RATES_HZ = (1, 2, 4, 5, 8, 10, 16, 20, 25, 40, 50, 80, 100, 200, 400)
#: SampleTimeFine counts at 10 kHz.
_FINE_TICK_S = 1e-4
#: Output frequency 0xFFFF: "with every data message" (packet counter, sample time, status).
_EVERY_PACKET = 0xFFFF


class MID(IntEnum):
    """Message identifiers used by impep (MT Low-Level Communication Protocol)."""

    REQ_DID = 0x00
    DEVICE_ID = 0x01
    GO_TO_MEASUREMENT = 0x10
    GO_TO_MEASUREMENT_ACK = 0x11
    REQ_FW_REV = 0x12
    FIRMWARE_REV = 0x13
    REQ_PRODUCT_CODE = 0x1C
    PRODUCT_CODE = 0x1D
    GO_TO_CONFIG = 0x30
    GO_TO_CONFIG_ACK = 0x31
    MT_DATA2 = 0x36
    WAKE_UP = 0x3E
    WAKE_UP_ACK = 0x3F
    RESET = 0x40
    RESET_ACK = 0x41
    ERROR = 0x42
    WARNING = 0x43
    SET_OUTPUT_CONFIGURATION = 0xC0
    OUTPUT_CONFIGURATION = 0xC1


class XDI(IntEnum):
    """MTData2 data identifiers (type part; the low four bits carry precision and frame)."""

    TEMPERATURE = 0x0810
    UTC_TIME = 0x1010
    PACKET_COUNTER = 0x1020
    SAMPLE_TIME_FINE = 0x1060
    SAMPLE_TIME_COARSE = 0x1070
    QUATERNION = 0x2010
    ROTATION_MATRIX = 0x2020
    EULER_ANGLES = 0x2030
    BARO_PRESSURE = 0x3010
    DELTA_V = 0x4010
    ACCELERATION = 0x4020
    FREE_ACCELERATION = 0x4030
    ACCELERATION_HR = 0x4040
    RATE_OF_TURN = 0x8020
    DELTA_Q = 0x8030
    RATE_OF_TURN_HR = 0x8040
    MAGNETIC_FIELD = 0xC020
    VELOCITY_XYZ = 0xD010
    STATUS_BYTE = 0xE010
    STATUS_WORD = 0xE020


#: Error-message codes (MID 0x42) and their meaning.
ERROR_CODES = {
    0x03: "invalid period",
    0x04: "invalid message",
    0x1E: "timer overflow",
    0x20: "invalid baud rate",
    0x21: "invalid parameter",
    0x28: "device error (try updating the firmware)",
}

# Floating-point outputs: field name and number of values. Precision from the XDI's low bits.
_FLOAT_FIELDS: dict[int, tuple[str, int]] = {
    XDI.TEMPERATURE: ("temperature", 1),
    XDI.QUATERNION: ("quaternion", 4),
    XDI.ROTATION_MATRIX: ("rotation_matrix", 9),
    XDI.EULER_ANGLES: ("euler_angles", 3),
    XDI.DELTA_V: ("delta_v", 3),
    XDI.ACCELERATION: ("acceleration", 3),
    XDI.FREE_ACCELERATION: ("free_acceleration", 3),
    XDI.ACCELERATION_HR: ("acceleration_hr", 3),
    XDI.RATE_OF_TURN: ("rate_of_turn", 3),
    XDI.DELTA_Q: ("delta_q", 4),
    XDI.RATE_OF_TURN_HR: ("rate_of_turn_hr", 3),
    XDI.MAGNETIC_FIELD: ("magnetic_field", 3),
    XDI.VELOCITY_XYZ: ("velocity", 3),
}
# Integer outputs: field name and big-endian NumPy type.
_INT_FIELDS: dict[int, tuple[str, str]] = {
    XDI.PACKET_COUNTER: ("packet_counter", ">u2"),
    XDI.SAMPLE_TIME_FINE: ("sample_time_fine", ">u4"),
    XDI.SAMPLE_TIME_COARSE: ("sample_time_coarse", ">u4"),
    XDI.BARO_PRESSURE: ("baro_pressure", ">u4"),
    XDI.STATUS_BYTE: ("status_byte", "u1"),
    XDI.STATUS_WORD: ("status_word", ">u4"),
}
_PRECISION_BYTES = (4, 4, 6, 8)  # float32, fp12.20, fp16.32, float64
_FRAMES = {0x0: "ENU", 0x4: "NED", 0x8: "NWU"}


# ----------------------------------------------------------------------------- framing
@dataclass(frozen=True)
class Message:
    """One Xbus message: message id, data bytes and bus id."""

    mid: int
    data: bytes = b""
    bus_id: int = BUS_ID_MASTER

    def encode(self) -> bytes:
        """The framed bytes (see :func:`encode_message`)."""
        return encode_message(self.mid, self.data, bus_id=self.bus_id)


def checksum(body: bytes) -> int:
    """The checksum byte for ``body`` = BID through the last data byte.

    Chosen so that ``(sum(body) + checksum) % 256 == 0``.

    >>> checksum(bytes([0xFF, 0x30, 0x00]))
    209
    """
    return (-sum(body)) & 0xFF


def encode_message(mid: int, data: bytes = b"", *, bus_id: int = BUS_ID_MASTER) -> bytes:
    """Frame a message: preamble, bus id, message id, (extended) length, data, checksum.

    Parameters
    ----------
    mid : int
        Message id, 0..255.
    data : bytes
        Data field, at most :data:`MAX_DATA_LENGTH` bytes; more than 254 bytes use the
        extended length.
    bus_id : int
        0xFF (the device itself) unless it sits behind an Xbus master.

    Raises
    ------
    ConfigError
        If an id is outside 0..255 or the data is too long.
    """
    for name, value in (("mid", mid), ("bus_id", bus_id)):
        if not 0 <= int(value) <= 0xFF:
            raise ConfigError(f"{name} must be in 0..255, got {value!r}")
    data = bytes(data)
    if len(data) > MAX_DATA_LENGTH:
        raise ConfigError(f"message data must be <= {MAX_DATA_LENGTH} bytes, got {len(data)}")
    if len(data) < _EXTENDED:
        body = bytes([bus_id, mid, len(data)]) + data
    else:
        body = bytes([bus_id, mid, _EXTENDED, len(data) >> 8, len(data) & 0xFF]) + data
    return bytes([PREAMBLE]) + body + bytes([checksum(body)])


def decode_message(frame: bytes) -> Message:
    """Decode exactly one framed message.

    Raises
    ------
    DeviceError
        If the bytes are not one complete message with a valid checksum.
    """
    parser = MTStreamParser(bus_id=None)
    messages = parser.feed(frame)
    if len(messages) != 1 or parser.pending_bytes or parser.skipped_bytes:
        raise DeviceError(f"not one valid Xbus message: {bytes(frame[:16]).hex(' ')}... "
                          f"({parser.checksum_errors} checksum errors)")
    return messages[0]


class MTStreamParser:
    """Reassemble Xbus messages from a byte stream, resynchronising after garbage.

    Parameters
    ----------
    bus_id : int or None
        Accept only messages from this bus id (0xFF for a directly connected MTi), which makes
        resynchronisation more selective; None accepts any.
    max_data_length : int
        Longest data field accepted; longer announced lengths are garbage.

    Attributes
    ----------
    messages : int
        Valid messages produced.
    checksum_errors : int
        Candidate messages whose checksum failed (each is skipped by one byte and rescanned).
    skipped_bytes : int
        Bytes discarded as garbage (not part of any valid message).

    Notes
    -----
    Resynchronisation: the parser looks for the preamble, checks the bus id, reads the length
    (an extended length below 255 is invalid, as the protocol uses the extended form only
    beyond 254 bytes) and waits for the whole message; a failed checksum drops the preamble
    byte and searches again, so a valid message that follows garbage is never lost. A false
    preamble announcing a long message delays the messages behind it until enough bytes
    arrive (at most ``max_data_length + 7``); :meth:`flush` (called when the stream ends)
    resolves it at once.
    """

    def __init__(self, *, bus_id: int | None = BUS_ID_MASTER,
                 max_data_length: int = MAX_DATA_LENGTH) -> None:
        self.bus_id = bus_id
        self.max_data_length = int(max_data_length)
        self._buf = bytearray()
        self.messages = 0
        self.checksum_errors = 0
        self.skipped_bytes = 0

    @property
    def pending_bytes(self) -> int:
        """Bytes held while waiting for the rest of a message."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[Message]:
        """Add bytes; return every message completed by them, in stream order."""
        buf = self._buf
        buf += data
        out: list[Message] = []
        pos = 0
        n = len(buf)
        while True:
            start = buf.find(PREAMBLE, pos)
            if start < 0:
                self.skipped_bytes += n - pos
                pos = n
                break
            self.skipped_bytes += start - pos
            pos = start
            if n - pos < 4:
                break
            if self.bus_id is not None and buf[pos + 1] != self.bus_id:
                self.skipped_bytes += 1
                pos += 1
                continue
            length = buf[pos + 3]
            header = 4
            if length == _EXTENDED:
                if n - pos < 6:
                    break
                length = (buf[pos + 4] << 8) | buf[pos + 5]
                header = 6
                if length < _EXTENDED or length > self.max_data_length:
                    self.skipped_bytes += 1
                    pos += 1
                    continue
            end = pos + header + length + 1
            if end > n:
                break
            if sum(buf[pos + 1 : end]) & 0xFF:
                self.checksum_errors += 1
                self.skipped_bytes += 1
                pos += 1
                continue
            out.append(Message(mid=buf[pos + 2], data=bytes(buf[pos + header : end - 1]),
                               bus_id=buf[pos + 1]))
            pos = end
        del buf[:pos]
        self.messages += len(out)
        return out

    def flush(self) -> list[Message]:
        """Give up on an incomplete candidate: skip it and return what lies behind it.

        Bytes of a message truncated by the end of the stream are counted as skipped.
        """
        out = self.feed(b"")
        while self._buf:
            self.skipped_bytes += 1
            del self._buf[:1]
            out += self.feed(b"")
        return out


# ------------------------------------------------------------------------ configuration
def output_configuration(outputs: Iterable[tuple[int, int]]) -> bytes:
    """Data of a SetOutputConfiguration message.

    Parameters
    ----------
    outputs : iterable of (int, int)
        ``(data identifier, output frequency in Hz)``; frequency 0xFFFF means "in every data
        message" (packet counter, sample time, status word).

    Examples
    --------
    >>> output_configuration([(XDI.PACKET_COUNTER, 0xFFFF), (XDI.ACCELERATION, 100)]).hex(" ")
    '10 20 ff ff 40 20 00 64'
    """
    data = bytearray()
    for xdi, frequency in outputs:
        if not (0 <= int(xdi) <= 0xFFFF and 0 <= int(frequency) <= 0xFFFF):
            raise ConfigError(f"output ({xdi!r}, {frequency!r}) must be two integers in "
                              "0..0xFFFF")
        data += struct.pack(">HH", int(xdi), int(frequency))
    return bytes(data)


def parse_output_configuration(data: bytes) -> list[tuple[int, int]]:
    """Inverse of :func:`output_configuration` (the OutputConfiguration acknowledgement)."""
    if len(data) % 4:
        raise DeviceError(f"output configuration of {len(data)} bytes is not a multiple of 4")
    return [struct.unpack_from(">HH", data, i) for i in range(0, len(data), 4)]


# ------------------------------------------------------------------------------ MTData2
@dataclass(frozen=True)
class MTData2:
    """The decoded content of one MTData2 message; absent outputs are None.

    Attributes
    ----------
    packet_counter : int or None
        16-bit counter, wraps at 65536.
    sample_time_fine : int or None
        Sample time in ticks of 100 microseconds (32-bit, wraps).
    sample_time_coarse : int or None
        Seconds since start-up.
    quaternion : ndarray (4,) or None
        Orientation ``(w, x, y, z)``.
    rotation_matrix : ndarray (3, 3) or None
        Orientation matrix (the device sends it column by column).
    euler_angles : ndarray (3,) or None
        Roll, pitch, yaw in radians (the device sends degrees).
    acceleration, free_acceleration, acceleration_hr, delta_v : ndarray (3,) or None
        m/s^2 (delta_v in m/s).
    rate_of_turn, rate_of_turn_hr : ndarray (3,) or None
        rad/s.
    delta_q : ndarray (4,) or None
        Orientation increment quaternion.
    magnetic_field : ndarray (3,) or None
        Arbitrary units normalised to the earth field.
    velocity : ndarray (3,) or None
        m/s.
    temperature : float or None
        Degrees Celsius.
    baro_pressure : int or None
        Pa.
    status_byte, status_word : int or None
        Status bits.
    frame : str
        Frame of the orientation outputs (``"ENU"``, ``"NED"``, ``"NWU"``).
    unknown : tuple of int
        Data identifiers present but not decoded (skipped by their size).
    """

    packet_counter: int | None = None
    sample_time_fine: int | None = None
    sample_time_coarse: int | None = None
    quaternion: np.ndarray | None = None
    rotation_matrix: np.ndarray | None = None
    euler_angles: np.ndarray | None = None
    acceleration: np.ndarray | None = None
    free_acceleration: np.ndarray | None = None
    acceleration_hr: np.ndarray | None = None
    delta_v: np.ndarray | None = None
    rate_of_turn: np.ndarray | None = None
    rate_of_turn_hr: np.ndarray | None = None
    delta_q: np.ndarray | None = None
    magnetic_field: np.ndarray | None = None
    velocity: np.ndarray | None = None
    temperature: float | None = None
    baro_pressure: int | None = None
    status_byte: int | None = None
    status_word: int | None = None
    frame: str = "ENU"
    unknown: tuple[int, ...] = field(default_factory=tuple)


def _decode_values(raw: bytes, precision: int, count: int) -> np.ndarray:
    if precision == 0:
        with np.errstate(invalid="ignore", over="ignore"):  # a signalling NaN stays a NaN
            return np.frombuffer(raw, dtype=">f4", count=count).astype(np.float64)
    if precision == 3:
        with np.errstate(invalid="ignore", over="ignore"):
            return np.frombuffer(raw, dtype=">f8", count=count).astype(np.float64)
    if precision == 1:  # signed 12.20 fixed point
        return np.frombuffer(raw, dtype=">i4", count=count) / float(1 << 20)
    # 16.32 fixed point: the 32-bit fraction word, then the signed 16-bit integer word
    parts = np.frombuffer(raw, dtype=np.dtype([("frac", ">u4"), ("int", ">i2")]), count=count)
    return parts["int"].astype(np.float64) + parts["frac"] / float(1 << 32)


def _finish(name: str, values: np.ndarray) -> Any:
    if name == "temperature":
        return float(values[0])
    if name == "euler_angles":
        return np.radians(values)
    if name == "rotation_matrix":
        return values.reshape(3, 3).T.copy()
    return values


def parse_mtdata2(payload: bytes) -> MTData2:
    """Decode the data of one MTData2 message.

    Unknown data identifiers are skipped by their announced size and listed in ``unknown``;
    an output present twice keeps its last value (and the frame of the last orientation).

    Raises
    ------
    DeviceError
        If a packet runs past the end of the payload or a known output has the wrong size.

    Examples
    --------
    >>> import struct
    >>> payload = bytes.fromhex("4020 0c") + struct.pack(">3f", 0.0, 0.0, 9.81)
    >>> parse_mtdata2(payload).acceleration.round(2).tolist()
    [0.0, 0.0, 9.81]
    """
    payload = bytes(payload)
    values: dict[str, Any] = {}
    unknown: list[int] = []
    frame = "ENU"
    pos = 0
    n = len(payload)
    while pos < n:
        if n - pos < 3:
            raise DeviceError(f"corrupt MTData2: {n - pos} stray bytes at offset {pos}")
        xdi = (payload[pos] << 8) | payload[pos + 1]
        size = payload[pos + 2]
        start, pos = pos + 3, pos + 3 + size
        if pos > n:
            raise DeviceError(f"corrupt MTData2: output 0x{xdi:04X} announces {size} bytes, "
                              f"only {n - start} remain")
        raw = payload[start:pos]
        kind = xdi & 0xFFF0
        if kind in _FLOAT_FIELDS:
            name, count = _FLOAT_FIELDS[kind]
            precision = xdi & 0x3
            if size != count * _PRECISION_BYTES[precision]:
                raise DeviceError(f"corrupt MTData2: {name} (0x{xdi:04X}) has {size} bytes, "
                                  f"expected {count * _PRECISION_BYTES[precision]}")
            values[name] = _finish(name, _decode_values(raw, precision, count))
            if kind in (XDI.QUATERNION, XDI.ROTATION_MATRIX, XDI.EULER_ANGLES):
                frame = _FRAMES.get(xdi & 0xC, "ENU")
        elif kind in _INT_FIELDS:
            name, dtype = _INT_FIELDS[kind]
            if size != np.dtype(dtype).itemsize:
                raise DeviceError(f"corrupt MTData2: {name} (0x{xdi:04X}) has {size} bytes, "
                                  f"expected {np.dtype(dtype).itemsize}")
            values[name] = int(np.frombuffer(raw, dtype=dtype)[0])
        else:
            unknown.append(xdi)
    return MTData2(frame=frame, unknown=tuple(unknown), **values)


def _layout(payload: bytes) -> tuple[np.dtype, list[tuple[str, int, int]]] | None:
    """Structured dtype of a payload's layout and, per field, (name, precision, count).

    None when the payload cannot be viewed through one dtype: empty, truncated, a known
    output of the wrong size, or an output present twice (temperature twice, quaternion in
    ENU and NED), which :func:`parse_mtdata2` decodes as the last one.
    """
    fields: list[tuple[str, Any]] = []
    decoded: list[tuple[str, int, int]] = []
    pos, n, k = 0, len(payload), 0
    while pos < n:
        if n - pos < 3:
            return None
        xdi = (payload[pos] << 8) | payload[pos + 1]
        size = payload[pos + 2]
        fields.append((f"_h{k}", "V3"))
        kind = xdi & 0xFFF0
        if kind in _FLOAT_FIELDS:
            name, count = _FLOAT_FIELDS[kind]
            precision = xdi & 0x3
            if size != count * _PRECISION_BYTES[precision]:
                return None
            wire = [">f4", ">i4", [("frac", ">u4"), ("int", ">i2")], ">f8"][precision]
            fields.append((name, wire, (count,)))
            decoded.append((name, precision, count))
        elif kind in _INT_FIELDS:
            name, dtype = _INT_FIELDS[kind]
            if size != np.dtype(dtype).itemsize:
                return None
            fields.append((name, dtype))
            decoded.append((name, -1, 1))
        else:
            fields.append((f"_u{k}", f"V{size}"))
        pos += 3 + size
        k += 1
    names = [name for name, _, _ in decoded]
    if pos != n or not fields or len(set(names)) != len(names):
        return None  # empty, truncated, or an output repeated: decoded one by one
    return np.dtype(fields), decoded


def decode_mtdata2_batch(payloads: Sequence[bytes]) -> dict[str, np.ndarray]:
    """Decode many MTData2 payloads into columns (one NumPy view per layout).

    The layout (outputs, order, precisions) is taken from the first payload; payloads with the
    same length and the same packet headers are decoded together by viewing their bytes
    through one structured dtype; any other payload is decoded alone by
    :func:`parse_mtdata2`. Values are converted as in :func:`parse_mtdata2`.

    Parameters
    ----------
    payloads : sequence of bytes
        MTData2 message data fields.

    Returns
    -------
    dict of str to ndarray
        One column per output present in any payload: shape ``(n,)`` for scalars,
        ``(n, k)`` for vectors (``(n, 3, 3)`` for the rotation matrix); float columns hold
        NaN and integer columns -1 where a payload lacks the output.

    Raises
    ------
    DeviceError
        If a payload is corrupt.
    """
    n = len(payloads)
    if n == 0:
        return {}
    layout = _layout(bytes(payloads[0]))
    columns: dict[str, np.ndarray] = {}
    matched = np.zeros(n, dtype=bool)
    if layout is not None:
        dtype, decoded = layout
        size = dtype.itemsize
        same_size = np.fromiter((len(p) == size for p in payloads), dtype=bool, count=n)
        idx = np.flatnonzero(same_size)
        raw = np.frombuffer(b"".join(payloads[i] for i in idx), dtype=np.uint8)
        raw = raw.reshape(len(idx), size)
        header_cols = _header_columns(dtype)
        ok = (raw[:, header_cols] == raw[0, header_cols]).all(axis=1)
        idx = idx[ok]
        matched[idx] = True
        records = raw[ok].copy().view(dtype).reshape(-1)
        for name, precision, count in decoded:
            column = records[name]
            if precision < 0:
                values = column.astype(np.int64)
            elif precision == 2:
                values = column["int"].astype(np.float64) + column["frac"] / float(1 << 32)
            elif precision == 1:
                values = column / float(1 << 20)
            else:
                with np.errstate(invalid="ignore", over="ignore"):  # signalling NaNs
                    values = column.astype(np.float64)
            if precision >= 0:
                values = values.reshape(len(idx), count)
                if name == "temperature":
                    values = values[:, 0]
                elif name == "euler_angles":
                    values = np.radians(values)
                elif name == "rotation_matrix":
                    values = values.reshape(-1, 3, 3).transpose(0, 2, 1)
            columns[name] = _scatter(columns.get(name), values, idx, n)
    for i in np.flatnonzero(~matched):
        record = parse_mtdata2(payloads[i])
        for name in _decoded_names():
            value = getattr(record, name)
            if value is None:
                continue
            columns[name] = _scatter(columns.get(name), np.asarray(value)[None], np.array([i]),
                                     n)
    return columns


def _header_columns(dtype: np.dtype) -> np.ndarray:
    cols = []
    for name in dtype.names:
        if name.startswith("_h"):
            offset = dtype.fields[name][1]
            cols.extend(range(offset, offset + 3))
    return np.array(cols, dtype=np.intp)


def _decoded_names() -> list[str]:
    return [name for name, _ in _FLOAT_FIELDS.values()] + [name for name, _ in
                                                           _INT_FIELDS.values()]


def _scatter(column: np.ndarray | None, values: np.ndarray, idx: np.ndarray,
             n: int) -> np.ndarray:
    if column is None:
        fill = -1 if values.dtype.kind in "iu" else np.nan
        column = np.full((n, *values.shape[1:]), fill, dtype=values.dtype)
    column[idx] = values
    return column


# ------------------------------------------------------------------------------- driver
@dataclass
class _ClockSync:
    """Maps device time to host time: offset = running minimum of (arrival - device time).

    The sample that arrived with the least latency bounds the offset; the offset may grow by
    ``drift`` seconds per second so that a device clock slower than the host's is followed.
    """

    drift: float = 1e-4
    offset: float | None = None
    last_device_t: float | None = None

    def update(self, device_t: float, arrival: float) -> float:
        """Account for a message of device time ``device_t`` arriving at host ``arrival``."""
        candidate = arrival - device_t
        if self.offset is None:
            self.offset = candidate
        else:
            elapsed = max(0.0, device_t - (self.last_device_t or device_t))
            self.offset = min(self.offset + self.drift * elapsed, candidate)
        self.last_device_t = device_t
        return self.offset


def _default_outputs(rate_hz: int, magnetometer: bool, orientation: bool) -> list[tuple[int,
                                                                                       int]]:
    outputs = [(XDI.PACKET_COUNTER, _EVERY_PACKET), (XDI.SAMPLE_TIME_FINE, _EVERY_PACKET),
               (XDI.ACCELERATION, rate_hz), (XDI.RATE_OF_TURN, rate_hz)]
    if magnetometer:
        outputs.append((XDI.MAGNETIC_FIELD, min(rate_hz, 100)))  # the magnetometer's maximum
    if orientation:
        outputs.append((XDI.QUATERNION, rate_hz))
    outputs.append((XDI.STATUS_WORD, _EVERY_PACKET))
    return [(int(x), int(f)) for x, f in outputs]


class XsensMTi:
    """An Xsens MTi streaming :class:`ImuSample` objects (implements :class:`IMU`).

    Parameters
    ----------
    transport : ByteTransport
        The link: :meth:`serial` (FTDI converter) or :meth:`usb` (native USB) build one.
    rate_hz : int
        Output rate; one of :data:`VALID_RATES_HZ` (default 100 Hz).
    magnetometer, orientation : bool
        Also request the magnetic field (at most 100 Hz) and the device's orientation
        quaternion.
    clock : Clock or None
        Host clock for timestamps (monotonic by default).
    ack_timeout : float
        Seconds to wait for each configuration acknowledgement (three tries each).

    Attributes
    ----------
    stats : DeviceStats
        ``samples`` delivered; ``checksum_errors`` (candidate frames whose checksum failed,
        garbage included); ``skipped_packets``: MTData2 messages the device sent that were
        not delivered, i.e. packet-counter gaps (lost on the link, failed checksum, lost in a
        resynchronisation, undecodable: each counted once, and logged in ``gaps`` as
        ``(t_before, t_after)``), plus messages without acceleration or rate of turn, plus
        one for a message cut off by a transport failure (and, only for messages without a
        packet counter, checksum failures and undecodable messages); ``timeouts`` (reads
        that got no sample).

    Notes
    -----
    Timestamps: ``ImuSample.t`` is the device's SampleTimeFine mapped onto the host clock by
    a running minimum of the arrival latency (:class:`_ClockSync`), so USB/serial buffering
    jitter does not enter the vestibular filter; without a sample time the arrival time is
    used. Faults: a read failure (unplugged device) after some samples were parsed in the same
    call returns those samples first and raises the :class:`DeviceError` on the next call, so
    nothing received is lost; the outage is logged in ``stats.gaps`` as ``(t_last, inf)`` and
    closed by the first sample after :meth:`reconnect` (or ``close()`` then ``open()``).
    """

    def __init__(self, transport: ByteTransport, *, rate_hz: int = 100,
                 magnetometer: bool = True, orientation: bool = True,
                 clock: Clock | None = None, ack_timeout: float = 1.0) -> None:
        if rate_hz not in VALID_RATES_HZ:
            raise ConfigError(f"rate_hz must be one of {list(VALID_RATES_HZ)} (divisors of the "
                              f"MTi's 400 Hz output clock), got {rate_hz!r}")
        check_range("ack_timeout", ack_timeout, low=0.0, low_inclusive=False)
        self.transport = transport
        self.rate_hz = float(rate_hz)
        self.outputs = _default_outputs(int(rate_hz), magnetometer, orientation)
        self.clock = clock or MonotonicClock()
        self.ack_timeout = float(ack_timeout)
        self.info = DeviceInfo(kind="imu", driver="xsens", address=transport.address,
                               description="Xsens MTi")
        self.stats = DeviceStats()
        self.device_id: int | None = None
        self.product_code: str | None = None
        self._parser = MTStreamParser()
        self._seen_checksum_errors = 0  # of this parser, already added to the stats
        self._unnumbered_losses = 0  # checksum failures / undecodable since the last counter
        self._backlog: list[Message] = []  # messages that arrived behind an acknowledgement
        self._sync = _ClockSync()
        self._last: tuple[int, float] | None = None  # (packet counter, t)
        self._fine_wraps = 0
        self._last_fine: int | None = None
        self._pending_error: DeviceError | None = None
        self._outage_open = False  # stats.gaps[-1] is an outage waiting for its end
        self._open = False

    # -- construction helpers
    @classmethod
    def serial(cls, port: str, baudrate: int = 115200, **kwargs: Any) -> XsensMTi:
        """An MTi behind a USB-serial (FTDI) converter or on a UART."""
        return cls(SerialTransport(port, baudrate), **kwargs)

    @classmethod
    def usb(cls, product_id: int | None = None, *, serial_number: str | None = None,
            **kwargs: Any) -> XsensMTi:
        """A natively enumerating MTi (USB vendor 0x2639) through pyusb bulk endpoints."""
        return cls(UsbBulkTransport(XSENS_VENDOR_ID, product_id, serial_number=serial_number,
                                    interface=1), **kwargs)

    # -- life cycle
    def open(self) -> None:
        """Configure the outputs and start measurement.

        Raises
        ------
        DeviceError
            If the transport cannot open, the device does not acknowledge a configuration
            message within ``ack_timeout`` (three tries), or it answers with an Error message.
        """
        self._reset_stream()
        self.transport.open()
        try:
            self._request(MID.GO_TO_CONFIG, b"", MID.GO_TO_CONFIG_ACK)
            reply = self._request(MID.REQ_DID, b"", MID.DEVICE_ID, required=False)
            if reply is not None and reply.data:
                self.device_id = int.from_bytes(reply.data, "big")
            reply = self._request(MID.REQ_PRODUCT_CODE, b"", MID.PRODUCT_CODE, required=False)
            if reply is not None:
                self.product_code = reply.data.rstrip(b"\x00 ").decode("ascii", "replace")
            wanted = output_configuration(self.outputs)
            ack = self._request(MID.SET_OUTPUT_CONFIGURATION, wanted, MID.OUTPUT_CONFIGURATION)
            applied = parse_output_configuration(ack.data)
            if applied != parse_output_configuration(wanted):
                raise DeviceError(f"the device applied output configuration {applied}, not "
                                  f"the requested {parse_output_configuration(wanted)}",
                                  device=self._name())
            self._request(MID.GO_TO_MEASUREMENT, b"", MID.GO_TO_MEASUREMENT_ACK)
        except DeviceError:
            self.transport.close()
            raise
        description = "Xsens " + (self.product_code or "MTi")
        if self.device_id is not None:
            description += f" (device id {self.device_id:08X})"
        self.info = replace(self.info, description=description)
        self._open = True

    def close(self) -> None:
        """Close the transport; safe to call twice."""
        self._open = False
        self.transport.close()

    def reconnect(self, timeout: float = 5.0, *, interval: float = 0.05) -> None:
        """Close the link and open it again until the device answers (after an unplug).

        The port is opened by its path again, so a USB-serial adapter plugged back in (a
        new tty behind the same udev symlink) is found. The outage stays in ``stats.gaps``
        and ends at the first sample after the reconnection.

        Parameters
        ----------
        timeout : float
            Seconds to keep trying, >= 0 (one try at least).
        interval : float
            Seconds between tries, > 0.

        Raises
        ------
        DeviceError
            If the device did not come back within ``timeout`` (the last reason included).
        """
        check_range("timeout", timeout, low=0.0)
        check_range("interval", interval, low=0.0, low_inclusive=False)
        deadline = Deadline(timeout, clock=self.clock)
        tries = int(math.ceil(timeout / interval)) + 1  # bounded even on a stopped clock
        self.close()
        for attempt in range(tries):
            try:
                self.open()
                return
            except DeviceError as error:
                if deadline.expired() or attempt == tries - 1:
                    raise DeviceError(f"the IMU did not come back within {timeout:g} s: "
                                      f"{error}", code=error.code,
                                      device=self._name()) from None
            time.sleep(min(interval, deadline.remaining()))

    def _reset_stream(self) -> None:
        """Forget the state of the previous stream (a new connection starts a new one)."""
        self._parser = MTStreamParser()
        self._seen_checksum_errors = 0
        self._unnumbered_losses = 0
        self._backlog = []
        self._sync = _ClockSync()
        self._last = None
        self._fine_wraps = 0
        self._last_fine = None
        self._pending_error = None

    def _name(self) -> str:
        return f"imu {self.transport.address}"

    def _request(self, mid: int, data: bytes, reply_mid: int, *,
                 required: bool = True) -> Message | None:
        frame = encode_message(mid, data)
        self._backlog = []
        for _attempt in range(3):
            self.transport.write(frame, timeout=self.ack_timeout)
            deadline = Deadline(self.ack_timeout, clock=self.clock)
            while not deadline.expired():
                chunk = self.transport.read(4096, timeout=min(0.05, deadline.remaining()))
                messages = self._parser.feed(chunk)
                for i, message in enumerate(messages):
                    if message.mid == reply_mid:
                        self._backlog = messages[i + 1:]  # data behind the ack is kept
                        return message
                    if message.mid == MID.ERROR:
                        code = message.data[0] if message.data else None
                        meaning = ERROR_CODES.get(code, "unknown error")
                        if not required:
                            return None
                        raise DeviceError(f"the MTi rejected {MID(mid).name} with error "
                                          f"0x{code or 0:02X}: {meaning}", code=code,
                                          device=self._name())
        if not required:
            return None
        raise DeviceError(f"no acknowledgement of {MID(mid).name} within {self.ack_timeout:g} s "
                          "(3 tries): check power, cable and baud rate (115200 by default)",
                          device=self._name())

    # -- streaming
    def read(self, timeout: float) -> list[ImuSample]:
        """Samples that arrived since the last call, waiting at most ``timeout`` seconds.

        A message still arriving when the call returns is kept and completed by the next
        call, so any pattern of calls (``read(0)`` polling, short or long timeouts) delivers
        every sample.

        Raises
        ------
        DeviceError
            When the transport failed (the samples parsed before the failure were returned by
            the previous call).
        """
        if self._pending_error is not None:
            error, self._pending_error = self._pending_error, None
            raise error
        if not self._open:
            raise DeviceError("the IMU is not open; call open() first", device=self._name())
        check_range("timeout", timeout, low=0.0)
        deadline = Deadline(timeout, clock=self.clock)
        backlog, self._backlog = self._backlog, []
        samples = self._handle(backlog, self.clock.now())
        while True:
            wait = 0.0 if samples else deadline.remaining()
            try:
                chunk = self.transport.read(8192, timeout=wait)
            except DeviceError as error:
                samples += self._stream_failed()
                self.stats.samples += len(samples)
                if samples:
                    self._pending_error = error
                    return samples
                raise
            if chunk:
                samples += self._handle(self._parser.feed(chunk), self.clock.now())
            if (samples and (not chunk or deadline.expired())) or (
                    not chunk and deadline.expired()):
                break  # a stream faster than we read cannot keep us here past the deadline
        if not samples:
            self.stats.timeouts += 1
        self.stats.samples += len(samples)
        return samples

    def _stream_failed(self) -> list[ImuSample]:
        """The link failed: flush the parser, count a cut-off message, open an outage gap."""
        now = self.clock.now()
        cut_off = self._parser.pending_bytes > 0
        samples = self._handle(self._parser.flush(), now)
        if cut_off:
            self.stats.skipped_packets += 1
        if not self._outage_open:
            start = samples[-1].t if samples else (self._last[1] if self._last else now)
            self.stats.gaps.append((start, math.inf))
            self._outage_open = True
        return samples

    def _handle(self, messages: list[Message], arrival: float) -> list[ImuSample]:
        new_checksum_errors = self._parser.checksum_errors - self._seen_checksum_errors
        self._seen_checksum_errors = self._parser.checksum_errors
        self.stats.checksum_errors += new_checksum_errors
        self._unnumbered_losses += new_checksum_errors
        decoded: list[MTData2] = []
        for message in messages:
            if message.mid == MID.MT_DATA2:
                try:
                    decoded.append(parse_mtdata2(message.data))
                except DeviceError as exc:
                    self._unnumbered_losses += 1  # its counter is lost: the gap counts it
                    log.warning("skipped a corrupt MTData2 message: %s", exc)
            elif message.mid == MID.ERROR:
                code = message.data[0] if message.data else 0
                log.warning("MTi error message 0x%02X: %s", code,
                            ERROR_CODES.get(code, "unknown error"))
        device_times = [None if d.sample_time_fine is None else
                        self._device_time(d.sample_time_fine) for d in decoded]
        known = [t for t in device_times if t is not None]
        if known:
            # The newest message of a batch has the least latency: it updates the offset,
            # which then dates every message of the batch.
            self._sync.update(max(known), arrival)
        samples = []
        for data, device_t in zip(decoded, device_times, strict=True):
            t = arrival if device_t is None else device_t + self._sync.offset
            self._account(data.packet_counter, t)
            if data.acceleration is None or data.rate_of_turn is None:
                self.stats.skipped_packets += 1
            else:
                samples.append(self._sample(data, t))
        return samples

    def _account(self, counter: int | None, t: float) -> None:
        """Count the messages lost before one with packet ``counter`` at host time ``t``."""
        if self._outage_open:
            self.stats.gaps[-1] = (self.stats.gaps[-1][0], t)
            self._outage_open = False
        if counter is None:
            self.stats.skipped_packets += self._unnumbered_losses
        elif self._last is not None:
            lost = (counter - self._last[0] - 1) % 65536
            if lost:
                self.stats.skipped_packets += lost
                self.stats.gaps.append((self._last[1], t))
        self._unnumbered_losses = 0
        if counter is not None:
            self._last = (counter, t)

    def _device_time(self, fine: int) -> float:
        if self._last_fine is not None and fine < self._last_fine:
            self._fine_wraps += 1
        self._last_fine = fine
        return (fine + self._fine_wraps * (1 << 32)) * _FINE_TICK_S

    @staticmethod
    def _sample(data: MTData2, t: float) -> ImuSample:
        return ImuSample(t=t, gyro=data.rate_of_turn, accel=data.acceleration,
                         mag=data.magnetic_field, quaternion=data.quaternion,
                         counter=data.packet_counter)
