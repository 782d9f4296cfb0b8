"""Xsens MT binary protocol: framing, checksum, MTData2, streaming parser, driver, transports.

Byte streams are built here from the MT Low-Level Communication Protocol specification
(preamble 0xFA, bus id 0xFF, message id, length / extended length, data, checksum making the
byte sum from the bus id on 0 mod 256; MTData2 = XDI uint16 | size uint8 | big-endian value),
plus messages recorded from an MTi-300 with Xsens MT Manager (published as reference
material), so the tests do not just replay the implementation's own encoder. The last section
runs the unchanged driver through pyserial over a pseudo-terminal to the emulated MTi of
:mod:`impep.hardware.emulators` (bytes paced at the line rate, split at random points).
"""

from __future__ import annotations

import errno
import struct
import time

import numpy as np
import pytest
import serial
import usb.core
from hypothesis import given
from hypothesis import strategies as st

from impep.hardware.emulators import XsensEmulator
from impep.hardware.interfaces import IMU, ImuSample
from impep.hardware.transports import SerialTransport, UsbBulkTransport
from impep.hardware.xsens import (
    MID,
    XDI,
    MTStreamParser,
    XsensMTi,
    checksum,
    decode_message,
    decode_mtdata2_batch,
    encode_message,
    output_configuration,
    parse_mtdata2,
    parse_output_configuration,
)
from impep.models.errors import ConfigError, DeviceError


# ------------------------------------------------------------------ spec-side builders
def frame(mid: int, data: bytes = b"", bid: int = 0xFF) -> bytes:
    """An Xbus message written out from the specification."""
    if len(data) < 255:
        body = bytes([bid, mid, len(data)]) + data
    else:
        body = bytes([bid, mid, 0xFF]) + struct.pack(">H", len(data)) + data
    return b"\xfa" + body + bytes([(256 - sum(body) % 256) % 256])


def item(xdi: int, fmt: str, *values) -> bytes:
    value = struct.pack(">" + fmt, *values)
    return struct.pack(">HB", xdi, len(value)) + value


def imu_payload(counter: int, fine: int, acc=(0.0, 0.0, 9.81), gyr=(0.01, -0.02, 0.03),
                mag=(0.3, -0.1, 0.9), quat=(1.0, 0.0, 0.0, 0.0)) -> bytes:
    return (item(0x1020, "H", counter) + item(0x1060, "I", fine) + item(0x4020, "3f", *acc)
            + item(0x8020, "3f", *gyr) + item(0xC020, "3f", *mag) + item(0x2010, "4f", *quat)
            + item(0xE020, "I", 3))


# ------------------------------------------------------------------------- framing
RECORDED = {
    # Bytes written by MT Manager to an MTi-300 (GoToConfig, GoToMeasurement, ReqFWRev).
    "go_to_config": "fa ff 30 00 d1",
    "go_to_measurement": "fa ff 10 00 f1",
    "req_fw_rev": "fa ff 12 00 ef",
}
# SetOutputConfiguration written by MT Manager (data 0x30 bytes, checksum 0x99) and the
# device's OutputConfiguration acknowledgement (checksum 0x9C).
RECORDED_OUTPUT_CONFIG = bytes.fromhex(
    "10 20 FF FF 10 60 FF FF 20 10 01 90 40 20 01 90 40 10 01 90 40 30 01 90 80 20 01 90 "
    "80 30 01 90 C0 20 00 64 08 10 00 0A 30 10 00 32 E0 20 FF FF")
# An MTData2 message recorded from the MTi-300 with its decoding by MT Manager.
RECORDED_MTDATA2 = bytes.fromhex(
    "10 20 02 46 82 10 60 04 01 C4 FC 3E 20 10 10 3F 71 CE 6C BE A5 6B CF 3C 61 3B D8 BD 69 "
    "1D 25 E0 20 04 00 40 00 03")


@pytest.mark.parametrize("mid, name", [(MID.GO_TO_CONFIG, "go_to_config"),
                                       (MID.GO_TO_MEASUREMENT, "go_to_measurement"),
                                       (MID.REQ_FW_REV, "req_fw_rev")])
def test_encode_matches_recorded_messages(mid, name):
    assert encode_message(mid) == bytes.fromhex(RECORDED[name])


def test_output_configuration_matches_recorded_message():
    outputs = [(0x1020, 0xFFFF), (0x1060, 0xFFFF), (0x2010, 400), (0x4020, 400), (0x4010, 400),
               (0x4030, 400), (0x8020, 400), (0x8030, 400), (0xC020, 100), (0x0810, 10),
               (0x3010, 50), (0xE020, 0xFFFF)]
    data = output_configuration(outputs)
    assert data == RECORDED_OUTPUT_CONFIG
    message = encode_message(MID.SET_OUTPUT_CONFIGURATION, data)
    assert message[:4] == bytes([0xFA, 0xFF, 0xC0, 0x30]) and message[-1] == 0x99
    assert parse_output_configuration(data) == outputs
    ack = encode_message(MID.OUTPUT_CONFIGURATION, bytes.fromhex("10 20 FF FF 10 60 FF FF"))
    assert ack[-1] == 0x9C


def test_checksum_by_hand():
    # BID 0xFF + MID 0x30 + LEN 0 = 0x12F; the checksum must bring the sum to 0x200.
    assert checksum(bytes([0xFF, 0x30, 0x00])) == 0xD1


@given(mid=st.integers(0, 255), data=st.binary(max_size=400))
def test_framing_round_trip_and_checksum_property(mid, data):
    message = encode_message(mid, data)
    assert message == frame(mid, data)
    assert sum(message[1:]) % 256 == 0
    assert (message[3] == 0xFF) == (len(data) > 254)
    decoded = decode_message(message)
    assert (decoded.mid, decoded.data, decoded.bus_id) == (mid, data, 0xFF)


def test_encode_rejects_bad_input():
    with pytest.raises(ConfigError, match="mid must be in 0..255"):
        encode_message(256)
    with pytest.raises(ConfigError, match="<= 2048 bytes"):
        encode_message(MID.MT_DATA2, bytes(2049))


def test_decode_message_rejects_bad_checksum():
    bad = bytearray(frame(MID.GO_TO_CONFIG))
    bad[-1] ^= 0x01
    with pytest.raises(DeviceError, match="not one valid Xbus message"):
        decode_message(bytes(bad))


# --------------------------------------------------------------------------- MTData2
def test_recorded_mtdata2_decodes_to_mt_manager_values():
    data = parse_mtdata2(RECORDED_MTDATA2)
    assert data.packet_counter == 18050
    assert data.sample_time_fine == 29686846
    np.testing.assert_allclose(data.quaternion, [0.94455600, -0.32308814, 0.01374718,
                                                 -0.05691256], atol=5e-8)
    assert data.status_word == 0b00000000010000000000000000000011
    assert data.acceleration is None and data.frame == "ENU"


def test_all_imu_outputs_and_units():
    payload = (imu_payload(7, 12345, acc=(0.5, -0.25, 9.75), gyr=(0.125, 0.0, -1.5))
               + item(0x2030, "3f", 90.0, -45.0, 180.0)  # Euler angles, degrees
               + item(0x0810, "f", 37.625) + item(0x3010, "I", 100062)
               + item(0x2020, "9f", *range(1, 10)))  # rotation matrix, column by column
    data = parse_mtdata2(payload)
    assert (data.packet_counter, data.sample_time_fine) == (7, 12345)
    np.testing.assert_array_equal(data.acceleration, [0.5, -0.25, 9.75])
    np.testing.assert_array_equal(data.rate_of_turn, [0.125, 0.0, -1.5])
    np.testing.assert_allclose(data.magnetic_field, [0.3, -0.1, 0.9], rtol=1e-6)
    np.testing.assert_allclose(data.euler_angles, [np.pi / 2, -np.pi / 4, np.pi])
    assert data.temperature == 37.625 and data.baro_pressure == 100062
    np.testing.assert_array_equal(data.rotation_matrix, [[1, 4, 7], [2, 5, 8], [3, 6, 9]])


def test_fixed_point_and_double_precisions():
    fp1220 = item(XDI.ACCELERATION | 0x1, "3i", int(-1.25 * 2**20), 0, int(9.75 * 2**20))

    def fp1632(value):
        raw = int(round(value * 2**32))
        return struct.pack(">Ih", raw & 0xFFFFFFFF, raw >> 32)

    gyro = b"".join(fp1632(v) for v in (-3.5, 0.000244140625, 2.0))
    fp1632_item = struct.pack(">HB", XDI.RATE_OF_TURN | 0x2, len(gyro)) + gyro
    doubles = item(XDI.MAGNETIC_FIELD | 0x3, "3d", 0.1, 0.2, 0.3)
    data = parse_mtdata2(fp1220 + fp1632_item + doubles)
    np.testing.assert_array_equal(data.acceleration, [-1.25, 0.0, 9.75])
    np.testing.assert_array_equal(data.rate_of_turn, [-3.5, 0.000244140625, 2.0])
    np.testing.assert_array_equal(data.magnetic_field, [0.1, 0.2, 0.3])


def test_frame_bits_are_reported():
    assert parse_mtdata2(item(XDI.QUATERNION | 0x4, "4f", 1, 0, 0, 0)).frame == "NED"
    assert parse_mtdata2(item(XDI.QUATERNION | 0x8, "4f", 1, 0, 0, 0)).frame == "NWU"


def test_unknown_outputs_are_skipped_by_size():
    payload = item(0x7010, "8B", *range(8)) + item(0x4020, "3f", 1, 2, 3)
    data = parse_mtdata2(payload)
    assert data.unknown == (0x7010,)
    np.testing.assert_array_equal(data.acceleration, [1, 2, 3])


@pytest.mark.parametrize("payload, message", [
    (item(0x4020, "3f", 1, 2, 3)[:-1], "announces 12 bytes, only 11 remain"),
    (item(0x4020, "2f", 1, 2), "has 8 bytes, expected 12"),
    (item(0x1020, "I", 1), "has 4 bytes, expected 2"),
    (b"\x40\x20", "stray bytes"),
])
def test_corrupt_mtdata2_raises(payload, message):
    with pytest.raises(DeviceError, match=message):
        parse_mtdata2(payload)


def test_integer_output_with_format_bits_is_decoded():
    """MT Manager configures pressure as 0x3013 (uint32 whatever the format bits): 101669 Pa."""
    payload = (item(0x1020, "H", 18050) + item(0x3013, "I", 101669)
               + item(0x1062, "I", 29686846))
    data = parse_mtdata2(payload)
    assert (data.baro_pressure, data.packet_counter, data.sample_time_fine) == (
        101669, 18050, 29686846)
    assert data.unknown == ()
    columns = decode_mtdata2_batch([payload, payload])
    assert columns["baro_pressure"].tolist() == [101669, 101669]


@pytest.mark.parametrize("payloads", [
    [b""],
    [b"", item(0x0810, "f", 20.0)],
    [item(0x0810, "f", 20.0) + item(0x0810, "f", 21.5)] * 2,  # temperature twice
    [item(0x2010, "4f", 1, 0, 0, 0) + item(0x2014, "4f", 0, 1, 0, 0)] * 2,  # ENU and NED
])
def test_batch_decode_of_empty_or_repeated_outputs_matches_single_decodes(payloads):
    columns = decode_mtdata2_batch(payloads)
    for k, payload in enumerate(payloads):
        single = parse_mtdata2(payload)
        for name, column in columns.items():
            value = getattr(single, name)
            if value is None:
                assert np.isnan(column[k]).all()
            else:
                np.testing.assert_array_equal(column[k], value)
        for name in ("temperature", "quaternion"):
            assert (getattr(single, name) is None) == (name not in columns
                                                       or np.isnan(columns[name][k]).all())


@pytest.mark.parametrize("precision", [0, 1, 2, 3])
def test_nan_and_garbage_floats_decode_without_warnings(precision, recwarn):
    size = 3 * (4, 4, 6, 8)[precision]
    signalling_nan = {0: b"\x7f\x80\x00\x01", 3: b"\x7f\xf0\x00\x00\x00\x00\x00\x01"}
    raw = (signalling_nan.get(precision, b"\xff") * size)[:size]
    payload = struct.pack(">HB", XDI.ACCELERATION | precision, size) + raw
    data = parse_mtdata2(payload)
    columns = decode_mtdata2_batch([payload, payload])
    assert data.acceleration.shape == (3,) and columns["acceleration"].shape == (2, 3)
    if precision in signalling_nan:
        assert np.isnan(data.acceleration).all() and np.isnan(columns["acceleration"]).all()
    assert not [w for w in recwarn.list if issubclass(w.category, RuntimeWarning)]


def test_batch_decode_equals_single_decodes_and_handles_mixed_layouts():
    rng = np.random.default_rng(3)
    payloads = [imu_payload(k, 100 * k, acc=tuple(rng.normal(size=3)),
                            gyr=tuple(rng.normal(size=3))) for k in range(50)]
    payloads[10] = item(0x1020, "H", 10) + item(0x4020, "3f", 1, 2, 3)  # another layout
    columns = decode_mtdata2_batch(payloads)
    for k in (0, 17, 49):
        single = parse_mtdata2(payloads[k])
        assert columns["packet_counter"][k] == single.packet_counter
        np.testing.assert_array_equal(columns["acceleration"][k], single.acceleration)
        np.testing.assert_array_equal(columns["quaternion"][k], single.quaternion)
    np.testing.assert_array_equal(columns["acceleration"][10], [1, 2, 3])
    assert np.isnan(columns["rate_of_turn"][10]).all()
    assert columns["sample_time_fine"][10] == -1
    assert decode_mtdata2_batch([]) == {}


# --------------------------------------------------------------------- stream parser
def _stream(n: int) -> tuple[bytes, list[bytes]]:
    payloads = [imu_payload(k, 100 * k) for k in range(n)]
    return b"".join(frame(MID.MT_DATA2, p) for p in payloads), payloads


def _accounted(parser: MTStreamParser, messages, total: int) -> bool:
    consumed = sum(len(m.encode()) for m in messages)
    return parser.skipped_bytes + consumed + parser.pending_bytes == total


def test_every_split_of_a_stream_yields_every_message():
    stream, payloads = _stream(4)
    for cut in range(1, len(stream)):
        parser = MTStreamParser()
        messages = parser.feed(stream[:cut]) + parser.feed(stream[cut:])
        assert [m.data for m in messages] == payloads
        assert parser.checksum_errors == 0 and parser.skipped_bytes == 0


def test_byte_by_byte_feed():
    stream, payloads = _stream(3)
    parser = MTStreamParser()
    messages = [m for b in stream for m in parser.feed(bytes([b]))]
    assert [m.data for m in messages] == payloads


def test_resync_after_garbage_and_corruption():
    stream, payloads = _stream(5)
    frames = [frame(MID.MT_DATA2, p) for p in payloads]
    corrupted = bytearray(frames[2])
    corrupted[20] ^= 0x5A
    data = b"\x00\xfa\x01junk\xfa" + frames[0] + frames[1] + bytes(corrupted) + b"\xfa\xff" \
        + frames[3] + frames[4]
    parser = MTStreamParser()
    messages = parser.feed(data)
    assert [m.data for m in messages] == [payloads[i] for i in (0, 1, 3, 4)]
    assert parser.checksum_errors >= 1
    assert _accounted(parser, messages, len(data))


def test_truncated_message_waits_then_flush_skips_it():
    stream, payloads = _stream(2)
    truncated = stream + frame(MID.MT_DATA2, payloads[0])[:-5]
    parser = MTStreamParser()
    assert [m.data for m in parser.feed(truncated)] == payloads
    assert parser.pending_bytes > 0
    assert parser.flush() == []
    assert parser.pending_bytes == 0


def test_false_long_candidate_does_not_swallow_messages_on_flush():
    stream, payloads = _stream(3)
    false_start = b"\xfa\xff\x36\xff\x07\xd0"  # announces 2000 bytes of data
    parser = MTStreamParser()
    assert parser.feed(false_start + stream) == []  # waiting for 2000 bytes
    recovered = parser.flush()
    assert [m.data for m in recovered] == payloads


def test_bus_id_filter_and_invalid_extended_length():
    parser = MTStreamParser()
    other_bus = frame(MID.MT_DATA2, b"\x10\x20\x02\x00\x01", bid=0x01)
    short_extended = b"\xfa\xff\x36\xff\x00\x10" + bytes(17)  # extended length 16 < 255
    good = frame(MID.GO_TO_CONFIG_ACK)
    messages = parser.feed(other_bus + short_extended + good)
    assert [m.mid for m in messages] == [MID.GO_TO_CONFIG_ACK]


@given(st.lists(st.one_of(st.binary(max_size=40).map(lambda b: b.replace(b"\xfa", b"")),
                          st.integers(0, 3)), max_size=12))
def test_frames_survive_garbage_without_preambles(parts):
    """Garbage without 0xFA between valid frames never costs a frame."""
    payloads = [imu_payload(k, k) for k in range(4)]
    data, expected = b"", []
    for part in parts:
        if isinstance(part, int):
            data += frame(MID.MT_DATA2, payloads[part])
            expected.append(payloads[part])
        else:
            data += part
    parser = MTStreamParser()
    messages = parser.feed(data)
    assert [m.data for m in messages] == expected
    assert _accounted(parser, messages, len(data))


@given(st.binary(max_size=600), st.integers(1, 64))
def test_arbitrary_bytes_never_break_the_parser(data, chunk):
    parser = MTStreamParser()
    messages = []
    for i in range(0, len(data), chunk):
        messages += parser.feed(data[i : i + chunk])
    assert all(sum(m.encode()[1:]) % 256 == 0 for m in messages)
    assert _accounted(parser, messages, len(data))
    messages += parser.flush()
    assert parser.pending_bytes == 0


def test_random_garbage_with_preambles_recovers_frames():
    rng = np.random.default_rng(11)
    payloads = [imu_payload(k, k) for k in range(200)]
    data = bytearray()
    for p in payloads:
        garbage = rng.integers(0, 256, rng.integers(0, 30), dtype=np.uint8).tobytes()
        data += garbage + (b"\xfa\xff" if rng.random() < 0.3 else b"") + frame(MID.MT_DATA2, p)
    parser = MTStreamParser()
    messages = parser.feed(bytes(data)) + parser.flush()
    recovered = [m.data for m in messages if m.data in payloads]
    assert len(recovered) >= 198  # a false candidate can rarely pass its 1-in-256 checksum


# ---------------------------------------------------------------- fake MTi and clock
class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def now(self) -> float:
        return self.t


class FakeMTi:
    """An MTi on a byte transport: acknowledges configuration, streams MTData2 on read."""

    address = "fake-mti"

    def __init__(self, clock: FakeClock, *, chunk: int | None = None, answer: bool = True,
                 error_on=None, streaming: bool = False) -> None:
        self.clock = clock
        self.chunk = chunk
        self.answer = answer
        self.error_on = error_on
        self.streaming = streaming
        self.written: list[int] = []
        self.outbox = bytearray()
        self.parser = MTStreamParser()
        self.opened = self.closed = 0
        self.counter = 0
        self.fine = 5000
        self.unplug_after: int | None = None
        self.corrupt_next = False
        self.skip_counter = 0

    def open(self) -> None:
        self.opened += 1

    def close(self) -> None:
        self.closed += 1

    def write(self, data: bytes, timeout: float) -> None:
        for message in self.parser.feed(data):
            self.written.append(message.mid)
            if not self.answer:
                continue
            if message.mid == self.error_on:
                self.outbox += frame(MID.ERROR, b"\x21")
                continue
            reply = {MID.GO_TO_CONFIG: (MID.GO_TO_CONFIG_ACK, b""),
                     MID.REQ_DID: (MID.DEVICE_ID, bytes.fromhex("037003F8")),
                     MID.REQ_PRODUCT_CODE: (MID.PRODUCT_CODE, b"MTi-300-2A5G4\x00\x00"),
                     MID.SET_OUTPUT_CONFIGURATION: (MID.OUTPUT_CONFIGURATION, message.data),
                     MID.GO_TO_MEASUREMENT: (MID.GO_TO_MEASUREMENT_ACK, b"")}.get(message.mid)
            if message.mid == MID.GO_TO_CONFIG:
                self.streaming = False
            if reply is not None:
                self.outbox += frame(*reply)

    def emit(self, n: int) -> None:
        for _ in range(n):
            self.counter = (self.counter + 1 + self.skip_counter) % 65536
            self.skip_counter = 0
            self.fine += 100  # 10 ms in 100-us ticks
            data = frame(MID.MT_DATA2, imu_payload(self.counter, self.fine))
            if self.corrupt_next:
                data = bytearray(data)
                data[12] ^= 0xFF
                self.corrupt_next = False
            self.outbox += data

    def read(self, max_bytes: int, timeout: float) -> bytes:
        if self.streaming and not self.outbox:  # measuring since power-up, before GoToConfig
            self.emit(1)
        if self.unplug_after is not None:
            if self.unplug_after <= 0:
                raise DeviceError("read failed: the device stopped answering or was unplugged",
                                  code=errno.ENODEV, device="imu fake")
            self.unplug_after -= 1
        take = min(max_bytes, self.chunk or max_bytes, len(self.outbox))
        out = bytes(self.outbox[:take])
        del self.outbox[:take]
        if not out:
            self.clock.t += timeout  # nothing arrived: the whole timeout passes
        return out


def _open(fake: FakeMTi, clock: FakeClock, **kwargs) -> XsensMTi:
    imu = XsensMTi(fake, clock=clock, **kwargs)
    imu.open()
    return imu


def test_driver_configures_and_implements_imu_protocol():
    clock = FakeClock()
    fake = FakeMTi(clock, streaming=True)  # streaming when opened: the ack hides among data
    imu = _open(fake, clock, rate_hz=100)
    assert isinstance(imu, IMU)
    assert fake.written == [MID.GO_TO_CONFIG, MID.REQ_DID, MID.REQ_PRODUCT_CODE,
                            MID.SET_OUTPUT_CONFIGURATION, MID.GO_TO_MEASUREMENT]
    assert imu.device_id == 0x037003F8 and imu.product_code == "MTi-300-2A5G4"
    assert "MTi-300" in imu.info.description
    assert [x for x, _ in imu.outputs] == [0x1020, 0x1060, 0x4020, 0x8020, 0xC020, 0x2010,
                                           0xE020]


def test_output_rate_is_validated():
    with pytest.raises(ConfigError, match="rate_hz must be one of"):
        XsensMTi(FakeMTi(FakeClock()), rate_hz=333)


def test_samples_values_timestamps_and_counters():
    clock = FakeClock()
    fake = FakeMTi(clock)
    imu = _open(fake, clock)
    fake.emit(5)
    samples = imu.read(timeout=0.1)
    assert len(samples) >= 5 and all(isinstance(s, ImuSample) for s in samples)
    s = samples[0]
    np.testing.assert_allclose(s.accel, [0, 0, 9.81], rtol=1e-6)
    np.testing.assert_allclose(s.gyro, [0.01, -0.02, 0.03], rtol=1e-6)
    np.testing.assert_allclose(s.quaternion, [1, 0, 0, 0])
    assert s.mag is not None
    dt = np.diff([x.t for x in samples])
    np.testing.assert_allclose(dt, 0.01, atol=1e-9)  # device time, not arrival time
    assert [x.counter for x in samples] == list(range(1, len(samples) + 1))
    assert imu.stats.samples == len(samples) and imu.stats.skipped_packets == 0


def test_clock_sync_takes_the_least_latency():
    clock = FakeClock()
    fake = FakeMTi(clock)
    imu = _open(fake, clock)
    times = []
    for latency in (0.030, 0.012, 0.020, 0.005, 0.025):
        clock.t += 0.010
        fake.emit(1)
        clock.t += latency
        times += [s.t for s in imu.read(timeout=0.0)]
        clock.t -= latency
    # the last sample's host time is its device time plus the smallest latency seen (5 ms)
    assert times[-1] - (clock.t) == pytest.approx(0.005, abs=1e-3)


def test_reads_split_into_tiny_chunks():
    clock = FakeClock()
    fake = FakeMTi(clock, chunk=3)
    imu = _open(fake, clock)
    fake.emit(4)
    got = []
    for _ in range(50):
        got += imu.read(timeout=0.05)
        if len(got) >= 4:
            break
    assert [s.counter for s in got[:4]] == [1, 2, 3, 4]


def test_corrupt_packet_is_counted_and_skipped():
    clock = FakeClock()
    fake = FakeMTi(clock)
    imu = _open(fake, clock)
    fake.emit(2)
    fake.corrupt_next = True
    fake.emit(3)
    samples = imu.read(timeout=0.1)
    assert [s.counter for s in samples[:4]] == [1, 2, 4, 5]
    assert imu.stats.checksum_errors >= 1
    # the corrupted one is skipped by its checksum and counted once, by its counter gap
    assert imu.stats.skipped_packets == 1
    assert len(imu.stats.gaps) == 1


def test_garbage_between_messages_is_no_lost_packet():
    """False preambles in line noise fail their checksum but lose no message: not counted."""
    clock = FakeClock()
    fake = FakeMTi(clock, chunk=7)
    imu = _open(fake, clock)
    fake.emit(1)
    fake.outbox += bytes.fromhex("fa ff 36 02 00 00 fa ff 36 01")  # noise with preambles
    fake.emit(2)
    got = []
    for _ in range(100):
        got += imu.read(timeout=0.01)
    assert [s.counter for s in got] == [1, 2, 3]
    assert imu.stats.checksum_errors >= 1 and imu.stats.skipped_packets == 0


def test_counter_gap_records_lost_packets():
    clock = FakeClock()
    fake = FakeMTi(clock)
    imu = _open(fake, clock)
    fake.emit(1)
    fake.skip_counter = 4  # the device numbered four packets we never got
    fake.emit(1)
    samples = imu.read(timeout=0.1)
    assert [s.counter for s in samples[:2]] == [1, 6]
    assert imu.stats.skipped_packets == 4
    assert imu.stats.gaps[0] == (samples[0].t, samples[1].t)


def test_counter_wraps_without_a_gap():
    clock = FakeClock()
    fake = FakeMTi(clock)
    imu = _open(fake, clock)
    fake.counter = 65534
    fake.emit(3)
    samples = imu.read(timeout=0.1)
    assert [s.counter for s in samples[:3]] == [65535, 0, 1]
    assert imu.stats.skipped_packets == 0


def test_unplug_mid_stream_keeps_what_arrived():
    clock = FakeClock()
    fake = FakeMTi(clock, chunk=40)
    imu = _open(fake, clock)
    fake.emit(3)
    fake.unplug_after = 7  # 7 reads of 40 bytes carry the 3 messages (88 bytes each), then gone
    samples = imu.read(timeout=1.0)
    assert [s.counter for s in samples] == [1, 2, 3]  # parsed before the failure: delivered
    with pytest.raises(DeviceError, match="unplugged") as info:
        imu.read(timeout=0.1)
    assert info.value.code == errno.ENODEV


def test_no_acknowledgement_is_a_clear_error_and_closes():
    clock = FakeClock()
    fake = FakeMTi(clock, answer=False)
    imu = XsensMTi(fake, clock=clock, ack_timeout=0.2)
    with pytest.raises(DeviceError, match="no acknowledgement of GO_TO_CONFIG.*baud rate"):
        imu.open()
    assert fake.written.count(MID.GO_TO_CONFIG) == 3 and fake.closed == 1


def test_device_error_message_is_reported_with_its_code():
    clock = FakeClock()
    fake = FakeMTi(clock, error_on=MID.SET_OUTPUT_CONFIGURATION)
    with pytest.raises(DeviceError, match="invalid parameter") as info:
        _open(fake, clock)
    assert info.value.code == 0x21


def test_read_timeout_is_bounded_in_real_time():
    fake = FakeMTi(FakeClock())
    imu = XsensMTi(fake)  # real monotonic clock
    imu.open()
    fake.streaming = False

    def slow_read(max_bytes, timeout):
        time.sleep(min(timeout, 0.02))
        return b""

    fake.read = slow_read
    t0 = time.monotonic()
    assert imu.read(timeout=0.1) == []
    elapsed = time.monotonic() - t0
    assert 0.09 <= elapsed < 0.5
    assert imu.stats.timeouts == 1


class PacedLine:
    """Bytes arriving at known host times (on a FakeClock), read like a serial port."""

    def __init__(self, clock: FakeClock, arrivals: list[tuple[float, bytes]]) -> None:
        self.clock = clock
        self.arrivals = sorted(arrivals, key=lambda a: a[0])

    def read(self, max_bytes: int, timeout: float) -> bytes:
        if not self.arrivals:
            self.clock.t += timeout
            return b""
        first = self.arrivals[0][0]
        if first > self.clock.t:  # wait for the first byte, at most the timeout
            self.clock.t = min(first, self.clock.t + timeout)
        out = bytearray()
        while self.arrivals and self.arrivals[0][0] <= self.clock.t and len(out) < max_bytes:
            out += self.arrivals.pop(0)[1]
        return bytes(out)


def test_message_split_across_two_short_reads_is_delivered():
    """An 88-byte MTData2 frame split 40/48 over two read(timeout=0.01) calls: one sample."""
    clock = FakeClock()
    fake = FakeMTi(clock)
    imu = _open(fake, clock)
    message = frame(MID.MT_DATA2, imu_payload(1, 5100))
    assert len(message) == 88
    fake.read = PacedLine(clock, [(clock.t + 0.005, message[:40]),
                                  (clock.t + 0.015, message[40:])]).read
    first, second = imu.read(timeout=0.01), imu.read(timeout=0.01)
    assert (len(first), [s.counter for s in second]) == (0, [1])
    assert imu.stats.skipped_packets == 0 and imu.stats.checksum_errors == 0


def _line_rate_stream(clock: FakeClock, n: int, rate_hz: float, baud: int,
                      rng: np.random.Generator) -> list[tuple[float, bytes]]:
    """n MTData2 frames at rate_hz, each byte arriving at the line rate of 8N1 at baud."""
    byte_s = 10.0 / baud
    arrivals, line_free = [], clock.t
    for k in range(n):
        message = frame(MID.MT_DATA2, imu_payload(k + 1, 5000 + 100 * (k + 1)))
        t = max(clock.t + k / rate_hz, line_free)
        cuts = np.sort(rng.choice(np.arange(1, len(message)), size=3, replace=False))
        for lo, hi in zip([0, *cuts], [*cuts, len(message)], strict=True):
            t += (hi - lo) * byte_s
            arrivals.append((t, message[lo:hi]))
        line_free = t
    return arrivals


@pytest.mark.parametrize("timeout, poll_s", [(0.0, 0.001), (0.0, 0.002), (0.002, 0.0),
                                             (0.005, 0.0), (0.008, 0.0), (0.1, 0.0)])
def test_every_read_pattern_delivers_every_sample(timeout, poll_s):
    """100 Hz at 115200 baud, transfers split at random points: no read pattern loses data."""
    clock = FakeClock()
    fake = FakeMTi(clock)
    imu = _open(fake, clock)
    n = 300
    fake.read = PacedLine(clock, _line_rate_stream(clock, n, 100.0, 115200,
                                                   np.random.default_rng(18))).read
    got = []
    for _ in range(20000):
        got += imu.read(timeout=timeout)
        clock.t += poll_s
        if len(got) >= n:
            break
    assert [s.counter for s in got] == list(range(1, n + 1))
    assert imu.stats.skipped_packets == 0 and imu.stats.checksum_errors == 0


def test_read_before_open_is_an_error():
    with pytest.raises(DeviceError, match="not open"):
        XsensMTi(FakeMTi(FakeClock())).read(0.1)


# ----------------------------------------------------------------------- transports
def test_serial_loopback_round_trip():
    port = SerialTransport("loop://", 921600)
    port.open()
    message = frame(MID.MT_DATA2, imu_payload(1, 2))
    port.write(message, timeout=0.5)
    parser = MTStreamParser()
    got = []
    deadline = time.monotonic() + 2.0
    while not got and time.monotonic() < deadline:
        got = parser.feed(port.read(4096, timeout=0.2))
    assert got[0].data == imu_payload(1, 2)
    assert port.read(64, timeout=0.0) == b""
    port.close()
    port.close()


def test_serial_permission_error_prints_udev_rule_and_dialout():
    def denied(*args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied: '/dev/ttyUSB0'")

    port = SerialTransport("/dev/ttyUSB0", vendor_id=0x0403, product_id=0xD38B,
                           serial_factory=denied)
    with pytest.raises(DeviceError) as info:
        port.open()
    text = str(info.value)
    assert info.value.code == errno.EACCES
    assert 'SUBSYSTEM=="tty", ATTRS{idVendor}=="0403", ATTRS{idProduct}=="d38b"' in text
    assert "dialout" in text and "udevadm" in text


def test_serial_missing_port():
    port = SerialTransport("/dev/ttyUSB-impep-missing")
    with pytest.raises(DeviceError, match="no such device|could not open") as info:
        port.open()
    assert info.value.code == errno.ENOENT


class FakeEndpoint:
    def __init__(self, address: int) -> None:
        self.bEndpointAddress = address
        self.bmAttributes = 0x02  # bulk
        self.wMaxPacketSize = 64


class FakeUsbMTi:
    """The pyusb Device subset UsbBulkTransport uses, wired to a FakeMTi."""

    def __init__(self, mti: FakeMTi) -> None:
        self.mti = mti
        self.detached = False
        self.fail: Exception | None = None

    def is_kernel_driver_active(self, interface: int) -> bool:
        return interface == 1 and not self.detached

    def detach_kernel_driver(self, interface: int) -> None:
        self.detached = True

    def attach_kernel_driver(self, interface: int) -> None:
        self.detached = False

    def get_active_configuration(self):
        return {(1, 0): [FakeEndpoint(0x82), FakeEndpoint(0x02)]}

    def write(self, endpoint: int, data: bytes, timeout: int) -> int:
        assert endpoint == 0x02
        self.mti.write(data, timeout / 1000)
        return len(data)

    def read(self, endpoint: int, size: int, timeout: int):
        assert endpoint == 0x82 and size % 64 == 0 and timeout >= 1
        if self.fail is not None:
            raise self.fail
        data = self.mti.read(size, timeout / 1000)
        if not data:
            raise usb.core.USBTimeoutError("Operation timed out", -7, errno.ETIMEDOUT)
        return bytearray(data)


def test_xsens_over_usb_bulk_with_fake_pyusb_device():
    clock = FakeClock()
    mti = FakeMTi(clock)
    dev = FakeUsbMTi(mti)
    found = {}

    def find(**match):
        found.update(match)
        return dev

    transport = UsbBulkTransport(0x2639, 0x0013, find=find, dispose=lambda d: None)
    imu = XsensMTi(transport, clock=clock)
    imu.open()
    assert found == {"idVendor": 0x2639, "idProduct": 0x0013} and dev.detached
    mti.emit(3)
    assert [s.counter for s in imu.read(timeout=0.1)][:3] == [1, 2, 3]
    dev.fail = usb.core.USBError("No such device (it may have been disconnected)", -4,
                                 errno.ENODEV)
    with pytest.raises(DeviceError, match="unplugged") as info:
        imu.read(timeout=0.1)
    assert info.value.code == -4  # the raw libusb code is kept
    imu.close()
    assert not dev.detached  # the kernel driver gets its interface back


def test_usb_permission_error_prints_udev_rule():
    def find(**match):
        raise usb.core.USBError("Access denied (insufficient permissions)", -3, errno.EACCES)

    transport = UsbBulkTransport(0x2639, 0x0013, find=find)
    with pytest.raises(DeviceError) as info:
        transport.open()
    assert info.value.code == -3
    assert 'SUBSYSTEM=="usb", ATTR{idVendor}=="2639", ATTR{idProduct}=="0013"' in str(info.value)


def test_usb_device_not_connected():
    transport = UsbBulkTransport(0x2639, None, find=lambda **m: None)
    with pytest.raises(DeviceError, match="no such USB device") as info:
        transport.open()
    assert info.value.code == errno.ENODEV


def test_usb_without_libusb_says_why():
    # On a machine without libusb-1.0 (this one), opening with the real pyusb explains it.
    import usb.backend.libusb1

    if usb.backend.libusb1.get_backend() is not None:
        pytest.skip("libusb-1.0 is installed here; the missing-library message cannot occur")
    with pytest.raises(DeviceError, match="libusb-1.0"):
        XsensMTi.usb().open()


# ----------------------------------------------------------- over a pseudo-terminal
#: (rate_hz, baud): 100 Hz fits 115200 baud (88-byte messages: 8.8 of 11.5 kB/s); 400 Hz
#: needs 921600 (35 of 92 kB/s), as on the real MTi.
PTY_RATES = [(100, 115200), (400, 921600)]
#: (read timeout s, sleep between reads s): read(0) polling, short and long timeouts.
READ_PATTERNS = [(0.0, 0.001), (0.0, 0.002), (0.002, 0.0), (0.005, 0.0), (0.01, 0.0),
                 (0.1, 0.0), (1.0, 0.0)]


def _read_until(imu: XsensMTi, n: int, timeout: float, poll_s: float,
                limit_s: float) -> list[ImuSample]:
    got: list[ImuSample] = []
    end = time.monotonic() + limit_s
    while len(got) < n and time.monotonic() < end:
        got += imu.read(timeout=timeout)
        if poll_s:
            time.sleep(poll_s)
    return got


@pytest.mark.parametrize("rate_hz, baud", PTY_RATES)
@pytest.mark.parametrize("timeout, poll_s", READ_PATTERNS)
def test_pty_every_read_pattern_delivers_every_sample(rate_hz, baud, timeout, poll_s):
    """One second of stream over a real tty: every sample the MTi sent, in order, none lost."""
    n = rate_hz  # one second
    with XsensEmulator(stop_after=n, rng=rate_hz + int(timeout * 1000)) as mti:
        imu = XsensMTi.serial(mti.port, baud, rate_hz=rate_hz)
        imu.open()
        got = _read_until(imu, n, timeout, poll_s, limit_s=n / rate_hz + 10.0)
        mti.drain()
        got += imu.read(timeout=0.05)  # nothing more may come
        imu.close()
        assert mti.sent == list(range(1, n + 1))
    assert [s.counter for s in got] == mti.sent
    assert (imu.stats.samples, imu.stats.skipped_packets, imu.stats.checksum_errors) == (n, 0, 0)
    np.testing.assert_allclose(got[-1].accel, [0, 0, 9.81], rtol=1e-6)


def test_pty_open_while_the_mti_streams_keeps_the_first_samples():
    """Powered up measuring: the acks hide among MTData2, and the data behind the last ack
    (possibly in the same transfer) is delivered."""
    with XsensEmulator(measuring=True, stop_after=100, rng=5) as mti:
        port = serial.Serial(mti.port, 115200)
        while port.in_waiting < 1000:  # the MTi streams before the driver opens the port
            time.sleep(0.01)
        imu = XsensMTi(SerialTransport(mti.port, 115200))
        imu.open()
        port.close()
        assert imu.product_code == "MTi-300-2A5G4" and imu.device_id == 0x037003F8
        got = _read_until(imu, 100, 0.05, 0.0, limit_s=10.0)
        mti.drain()
        imu.close()
    assert mti.received[:2] == [MID.GO_TO_CONFIG, MID.REQ_DID]
    first = mti.sent[0]
    assert first > 10  # the counter ran on from power-up
    assert [s.counter for s in got] == mti.sent == list(range(first, first + 100))


@pytest.mark.parametrize("timeout, poll_s", [(0.0, 0.001), (0.01, 0.0), (1.0, 0.0)])
def test_pty_unplug_mid_stream_is_a_device_error_within_bounded_time(timeout, poll_s,
                                                                      tmp_path):
    """The pty closed mid-stream: a DeviceError soon after (100 ms target), never a hang;
    what arrived before is kept; the outage is an open gap."""
    with XsensEmulator(unplug_after=30, link=tmp_path / "ttyMTi", rng=7) as mti:
        imu = XsensMTi.serial(mti.port, 115200)
        imu.open()
        got: list[ImuSample] = []
        end = time.monotonic() + 30.0
        with pytest.raises(DeviceError, match="unplugged") as info:
            while time.monotonic() < end:
                got += imu.read(timeout=timeout)
                if poll_s:
                    time.sleep(poll_s)
        detected_s = time.monotonic() - mti.unplugged_at
        sent = list(mti.sent)
        imu.close()
    assert detected_s < 2.0, f"the unplug was noticed after {detected_s:.3f} s"
    assert info.value.device == f"serial {tmp_path / 'ttyMTi'}"
    assert 1 <= len(got) <= 30 and [s.counter for s in got] == sent[:len(got)]
    assert imu.stats.gaps[-1][1] == float("inf")
    with pytest.raises(DeviceError):  # the port stays failed until reconnected
        imu.read(timeout=0.0)


def test_pty_plugged_back_the_driver_reconnects(tmp_path):
    """A new pty behind the same path (udev's by-id link): reconnect() resumes the stream and
    closes the outage gap."""
    with XsensEmulator(unplug_after=20, link=tmp_path / "ttyMTi", rng=9) as mti:
        imu = XsensMTi.serial(mti.port, 115200)
        imu.open()
        before: list[ImuSample] = []
        with pytest.raises(DeviceError):
            for _ in range(10000):
                before += imu.read(timeout=0.05)
        with pytest.raises(DeviceError, match="did not come back within 0.2 s"):
            imu.reconnect(timeout=0.2)  # still unplugged: a bounded, clear failure
        mti.replug()
        imu.reconnect(timeout=5.0)
        after = _read_until(imu, 10, 0.05, 0.0, limit_s=10.0)
        imu.close()
    assert before and [s.counter for s in after[:10]] == list(range(1, 11))
    start, end = imu.stats.gaps[-1]
    assert (start, end) == (before[-1].t, after[0].t)
    # the counter restarting at 1 is no loss (a gap of 65516 otherwise); at most the message
    # cut off by the unplug counts
    assert imu.stats.skipped_packets <= 1
