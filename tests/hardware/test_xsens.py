"""Xsens MT binary protocol: framing, checksum, MTData2, streaming parser, driver, transports.

Byte streams are built here from the MT Low-Level Communication Protocol specification
(preamble 0xFA, bus id 0xFF, message id, length / extended length, data, checksum making the
byte sum from the bus id on 0 mod 256; MTData2 = XDI uint16 | size uint8 | big-endian value),
plus messages recorded from an MTi-300 with Xsens MT Manager (published as reference
material), so the tests do not just replay the implementation's own encoder.
"""

from __future__ import annotations

import errno
import struct
import time

import numpy as np
import pytest
import usb.core
from hypothesis import given
from hypothesis import strategies as st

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
    # the corrupted one is skipped by its checksum and shows again as a counter gap
    assert imu.stats.skipped_packets >= 2
    assert len(imu.stats.gaps) == 1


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
