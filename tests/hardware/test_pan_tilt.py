"""Dynamixel Protocol 2.0: packets and CRC against the ROBOTIS e-Manual examples, byte
stuffing, the status parser, and the pan-tilt driver on an emulated servo bus (limits,
emergency stop, timeouts, corrupt replies, hardware errors, unplugging); the last section runs
the unchanged driver through pyserial over a pseudo-terminal to the servo emulator of
:mod:`impep.hardware.emulators` (bytes paced at 57600 baud, split at random points)."""

from __future__ import annotations

import errno
import math
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from impep.hardware.emulators import DynamixelEmulator
from impep.hardware.interfaces import HeadLimits, PanTiltHead
from impep.hardware.pan_tilt import (
    BROADCAST_ID,
    HEADER,
    DynamixelPanTilt,
    Instruction,
    JointConfig,
    StatusPacket,
    StatusParser,
    crc16,
    instruction_packet,
    ping_packet,
    read_packet,
    stuff,
    sync_read_packet,
    sync_write_packet,
    unstuff,
    write_packet,
)
from impep.models.errors import ConfigError, DeviceError

# Example packets of the ROBOTIS e-Manual, Protocol 2.0 (instruction and status sections).
MANUAL = {
    "ping id 1": "FF FF FD 00 01 03 00 01 19 4E",
    "ping status, XM430-W210 model 1030, firmware 38": "FF FF FD 00 01 07 00 55 00 06 04 26 65 5D",
    "read present position id 1": "FF FF FD 00 01 07 00 02 84 00 04 00 1D 15",
    "read status, position 166": "FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0",
    "write goal position 512": "FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89",
    "sync read ids 1, 2 present position": "FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CE FA",
    "sync write goal 150 / 170": ("FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 "
                                  "00 00 82 87"),
}


def manual(name: str) -> bytes:
    return bytes.fromhex(MANUAL[name])


def test_packets_match_the_manual():
    assert ping_packet(1) == manual("ping id 1")
    assert read_packet(1, 132, 4) == manual("read present position id 1")
    assert write_packet(1, 116, (512).to_bytes(4, "little")) == manual("write goal position 512")
    assert sync_read_packet([1, 2], 132, 4) == manual("sync read ids 1, 2 present position")
    assert sync_write_packet(116, 4, {1: (150).to_bytes(4, "little"),
                                      2: (170).to_bytes(4, "little")}) == manual(
        "sync write goal 150 / 170")


@pytest.mark.parametrize("name", list(MANUAL))
def test_crc_of_every_manual_packet(name):
    packet = manual(name)
    assert crc16(packet[:-2]) == int.from_bytes(packet[-2:], "little")


def test_crc_by_hand_for_one_byte():
    # CRC-16/IBM, MSB first, init 0: the CRC of a single 0x01 byte is the polynomial itself.
    assert crc16(b"\x01") == 0x8005
    assert crc16(b"") == 0


def test_status_packets_of_the_manual_parse():
    parser = StatusParser()
    ping, read = parser.feed(manual("ping status, XM430-W210 model 1030, firmware 38")
                             + manual("read status, position 166"))
    assert ping == StatusPacket(1, 0, bytes([0x06, 0x04, 0x26]))
    assert int.from_bytes(ping.params[:2], "little") == 1030
    assert int.from_bytes(read.params, "little") == 166


def test_byte_stuffing_in_packets():
    # writing FF FF FD into a register must not put a header inside the packet
    packet = write_packet(1, 200, b"\xff\xff\xfd")
    assert packet.count(b"\xff\xff\xfd") == 2  # header, and the stuffed FF FF FD FD
    assert b"\xff\xff\xfd\xfd" in packet
    length = int.from_bytes(packet[5:7], "little")
    assert length == len(packet) - 7
    assert crc16(packet[:-2]) == int.from_bytes(packet[-2:], "little")


@given(st.binary(max_size=60))
def test_stuffing_round_trip(body):
    stuffed = stuff(body)
    assert unstuff(stuffed) == body
    # after stuffing, every FF FF FD is followed by FD, so no header can start inside a body
    i = stuffed.find(b"\xff\xff\xfd")
    while i >= 0:
        assert stuffed[i + 3 : i + 4] == b"\xfd"
        i = stuffed.find(b"\xff\xff\xfd", i + 4)
    assert b"\xff\xff\xfd\x00" not in stuffed


@given(st.integers(0, 252), st.integers(0, 0x7F), st.binary(max_size=40))
def test_status_parser_round_trip_with_stuffing(dxl_id, error, params):
    packet = _status(dxl_id, error, params)
    assert StatusParser().feed(packet) == [StatusPacket(dxl_id, error, params)]


def _status(dxl_id: int, error: int, params: bytes) -> bytes:
    body = stuff(bytes([Instruction.STATUS, error]) + params)
    head = HEADER + bytes([dxl_id]) + (len(body) + 2).to_bytes(2, "little") + body
    return head + crc16(head).to_bytes(2, "little")


def test_status_parser_resync_split_and_crc_errors():
    good = [_status(1, 0, b"\x01\x02"), _status(2, 0, b"\x03")]
    bad = bytearray(_status(1, 0, b"\x09"))
    bad[-3] ^= 1
    stream = b"\x00\xff\xff" + good[0] + bytes(bad) + b"\xfd\x00" + good[1]
    for cut in range(len(stream)):
        parser = StatusParser()
        got = parser.feed(stream[:cut]) + parser.feed(stream[cut:])
        assert [p.dxl_id for p in got] == [1, 2]
        assert parser.crc_errors == 1


def test_echoed_instruction_is_not_a_status():
    parser = StatusParser()
    assert parser.feed(ping_packet(1) + _status(1, 0, b"")) == [StatusPacket(1, 0, b"")]
    assert parser.other_packets == 1


@given(st.binary(max_size=300))
def test_status_parser_never_fails_on_garbage(data):
    parser = StatusParser()
    for packet in parser.feed(data):
        assert isinstance(packet, StatusPacket)


def test_bad_ids_and_sizes_are_rejected():
    with pytest.raises(ConfigError, match="id must be an integer in 0..254"):
        instruction_packet(255, Instruction.PING)
    with pytest.raises(ConfigError, match="must be 4 bytes"):
        sync_write_packet(116, 4, {1: b"\x00"})


# ----------------------------------------------------------------------- joint units
def test_joint_conversions():
    joint = JointConfig(1, zero_ticks=2048, direction=-1)
    assert joint.ticks(0.0) == 2048
    assert joint.ticks(math.pi / 2) == 2048 - 1024
    assert joint.angle(1024) == pytest.approx(math.pi / 2)
    # 1 unit = 0.229 rev/min = 0.023981 rad/s
    assert joint.velocity_units(math.radians(180)) == int(30.0 / 0.229)
    assert joint.velocity_units(1e-6) == 1  # 0 would mean "no limit"
    assert joint.speed(100) == pytest.approx(-100 * 0.229 * 2 * math.pi / 60)
    assert joint.acceleration_units(1e-9) == 1
    with pytest.raises(ConfigError, match="direction must be 1 or -1"):
        JointConfig(1, direction=2)


# ------------------------------------------------------------------ emulated servo bus
class FakeClock:
    def __init__(self) -> None:
        self.t = 10.0

    def now(self) -> float:
        return self.t


class FakeServoBus:
    """Two X-series servos on a half-duplex bus: control tables, motion, status packets."""

    address = "fake-bus"

    def __init__(self, clock: FakeClock, ids=(1, 2)) -> None:
        self.clock = clock
        self.tables = {i: bytearray(256) for i in ids}
        for table in self.tables.values():
            table[0:2] = (1030).to_bytes(2, "little")
            table[132:136] = (2048).to_bytes(4, "little", signed=True)
            table[116:120] = (2048).to_bytes(4, "little", signed=True)
            table[68] = 2
        self.outbox = bytearray()
        self.instructions: list[tuple[int, int, bytes]] = []
        self.silent: set[int] = set()
        self.corrupt_next = False
        self.alert: dict[int, int] = {}
        self.unplugged = False
        self.opened = self.closed = 0
        self._last_t = clock.now()

    # motion: present position moves toward the goal at the profile velocity
    def _advance(self) -> None:
        dt, self._last_t = self.clock.now() - self._last_t, self.clock.now()
        for table in self.tables.values():
            if not table[64]:
                table[128:132] = (0).to_bytes(4, "little")
                table[122] = 0
                continue
            goal = int.from_bytes(table[116:120], "little", signed=True)
            pos = int.from_bytes(table[132:136], "little", signed=True)
            units = max(1, int.from_bytes(table[112:116], "little"))
            ticks_per_s = units * 0.229 / 60 * 4096
            step = int(round(min(abs(goal - pos), ticks_per_s * dt)))
            direction = 1 if goal > pos else -1
            pos += direction * step
            moving = pos != goal
            table[132:136] = pos.to_bytes(4, "little", signed=True)
            velocity = direction * units if moving else 0
            table[128:132] = velocity.to_bytes(4, "little", signed=True)
            table[122] = int(moving)

    def open(self) -> None:
        self.opened += 1

    def close(self) -> None:
        self.closed += 1

    def _reply(self, dxl_id: int, params: bytes = b"", error: int = 0) -> None:
        if dxl_id in self.silent:
            return
        error |= 0x80 if dxl_id in self.alert else 0
        packet = bytearray(_status(dxl_id, error, params))
        if self.corrupt_next:
            packet[-1] ^= 0xFF
            self.corrupt_next = False
        self.outbox += packet

    def write(self, data: bytes, timeout: float) -> None:
        if self.unplugged:
            raise DeviceError("write failed: the adapter was probably unplugged",
                              device="serial fake")
        self._advance()
        assert data.startswith(HEADER)
        length = int.from_bytes(data[5:7], "little")
        assert len(data) == 7 + length and crc16(data[:-2]) == int.from_bytes(data[-2:],
                                                                               "little")
        dxl_id, body = data[4], unstuff(data[7:-2])
        inst, params = body[0], body[1:]
        self.instructions.append((dxl_id, inst, params))
        if inst == Instruction.PING and dxl_id in self.tables:
            self._reply(dxl_id, bytes(self.tables[dxl_id][0:2]) + b"\x26")
        elif inst == Instruction.READ and dxl_id in self.tables:
            address, size = (int.from_bytes(params[i:i + 2], "little") for i in (0, 2))
            if address == 70:
                self._reply(dxl_id, bytes([self.alert.get(dxl_id, 0)]))
            else:
                self._reply(dxl_id, bytes(self.tables[dxl_id][address:address + size]))
        elif inst == Instruction.WRITE:
            address = int.from_bytes(params[:2], "little")
            targets = list(self.tables) if dxl_id == BROADCAST_ID else [dxl_id]
            for target in targets:
                if target in self.tables:
                    self.tables[target][address:address + len(params) - 2] = params[2:]
            if dxl_id in self.tables:
                self._reply(dxl_id)
        elif inst == Instruction.SYNC_READ:
            address, size = (int.from_bytes(params[i:i + 2], "little") for i in (0, 2))
            for target in params[4:]:
                if target in self.tables:
                    self._reply(target, bytes(self.tables[target][address:address + size]))
        elif inst == Instruction.SYNC_WRITE:
            address, size = (int.from_bytes(params[i:i + 2], "little") for i in (0, 2))
            rest = params[4:]
            for k in range(0, len(rest), size + 1):
                target = rest[k]
                self.tables[target][address:address + size] = rest[k + 1:k + 1 + size]

    def read(self, max_bytes: int, timeout: float) -> bytes:
        if self.unplugged:
            raise DeviceError("read failed: the adapter was probably unplugged",
                              device="serial fake")
        out = bytes(self.outbox[:max_bytes])
        del self.outbox[:max_bytes]
        if not out:
            self.clock.t += timeout
        return out

    def reg(self, dxl_id: int, address: int, size: int = 4) -> int:
        return int.from_bytes(self.tables[dxl_id][address:address + size], "little", signed=True)


LIMITS = HeadLimits(pan=(-math.radians(90), math.radians(90)),
                    tilt=(-math.radians(30), math.radians(45)),
                    max_speed=math.radians(120), max_acceleration=math.radians(600))


@pytest.fixture
def head():
    clock = FakeClock()
    bus = FakeServoBus(clock)
    head = DynamixelPanTilt(bus, limits=LIMITS, clock=clock,
                            tilt=JointConfig(2, zero_ticks=2048, direction=-1))
    head.open()
    return head, bus, clock


def test_open_pings_writes_limits_and_enables_torque(head):
    head, bus, _ = head
    assert isinstance(head, PanTiltHead)
    assert head.model_numbers == {1: 1030, 2: 1030}
    for dxl_id in (1, 2):
        table = bus.tables[dxl_id]
        assert table[64] == 1 and table[11] == 3  # torque on, position control mode
    # pan: +/- 90 deg -> 2048 -/+ 1024; tilt is reversed: -30..45 deg -> 2560..1707
    assert (bus.reg(1, 52), bus.reg(1, 48)) == (1024, 3072)
    assert (bus.reg(2, 52), bus.reg(2, 48)) == (2048 - 512, 2048 + 341)
    assert bus.reg(1, 44) == int(20.0 / 0.229)  # 120 deg/s = 20 rev/min
    assert bus.reg(1, 108) == int(math.radians(600) * 3600 / (2 * math.pi) / 214.577)


def test_command_sends_one_sync_write_and_the_head_moves(head):
    head, bus, clock = head
    bus.instructions.clear()
    head.command(math.radians(30), math.radians(10), speed=math.radians(60))
    assert [(i, inst) for i, inst, _ in bus.instructions] == [(BROADCAST_ID,
                                                               Instruction.SYNC_WRITE)]
    assert bus.reg(1, 116) == 2048 + round(4096 * 30 / 360)
    assert bus.reg(2, 116) == 2048 - round(4096 * 10 / 360)
    assert bus.reg(1, 112) == int(10.0 / 0.229)  # 60 deg/s = 10 rev/min
    clock.t += 0.1
    state = head.state()
    assert state.moving and state.pan > 0 and state.pan < math.radians(30)
    assert state.pan_velocity == pytest.approx(math.radians(60), rel=0.03)
    clock.t += 2.0
    state = head.state()
    assert not state.moving
    assert state.pan == pytest.approx(math.radians(30), abs=math.radians(0.1))
    assert state.tilt == pytest.approx(math.radians(10), abs=math.radians(0.1))
    assert head.stats.samples == 2


def test_limits_are_enforced_in_software(head):
    head, bus, _ = head
    head.command(math.radians(170), math.radians(-80), speed=math.radians(1000))
    assert bus.reg(1, 116) == 2048 + 1024  # clipped to +90 deg
    assert bus.reg(2, 116) == 2048 + round(4096 * 30 / 360)  # -30 deg, reversed joint
    assert bus.reg(1, 112) == int(20.0 / 0.229)  # speed clipped to 120 deg/s
    assert head.clipped_commands == 1
    assert head.clip(0.1, 0.2, 0.5) == (0.1, 0.2, 0.5)
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="pan must be finite"):
            head.command(bad, 0.0)
    with pytest.raises(ConfigError, match="speed must be > 0"):
        head.command(0.0, 0.0, speed=0.0)


@given(pan=st.floats(-10, 10), tilt=st.floats(-10, 10), speed=st.floats(1e-3, 100))
def test_no_command_leaves_the_limits(pan, tilt, speed):
    clock = FakeClock()
    head = DynamixelPanTilt(FakeServoBus(clock), limits=LIMITS, clock=clock, eeprom_limits=False)
    p, t, s = head.clip(pan, tilt, speed)
    assert LIMITS.pan[0] <= p <= LIMITS.pan[1] and LIMITS.tilt[0] <= t <= LIMITS.tilt[1]
    assert 0 < s <= LIMITS.max_speed


def test_emergency_stop_holds_position_and_latches(head):
    head, bus, clock = head
    head.command(math.radians(80), 0.0, speed=math.radians(40))
    clock.t += 0.5
    head.stop()
    held = bus.reg(1, 132)
    assert bus.reg(1, 116) == held  # goal = present position
    clock.t += 1.0
    assert head.state().pan == pytest.approx(math.radians(20), abs=0.02)  # 0.5 s at 40 deg/s
    assert not head.state().moving
    with pytest.raises(DeviceError, match="emergency stop is engaged"):
        head.command(0.0, 0.0)
    head.resume()
    head.command(0.0, 0.0)


def test_stop_without_answers_switches_torque_off(head):
    head, bus, _ = head
    bus.silent = {1, 2}
    with pytest.raises(DeviceError, match="no status packet"):
        head.stop()
    assert bus.tables[1][64] == 0 and bus.tables[2][64] == 0  # broadcast torque off
    assert bus.instructions[-1][:2] == (BROADCAST_ID, Instruction.WRITE)


def test_missing_servo_is_a_clear_timeout():
    clock = FakeClock()
    bus = FakeServoBus(clock, ids=(1,))
    head = DynamixelPanTilt(bus, clock=clock)
    with pytest.raises(DeviceError, match=r"id\(s\) \[2\].*power supply") as info:
        head.open()
    assert info.value.code == errno.ETIMEDOUT and bus.closed == 1
    assert head.stats.timeouts == 1


def test_corrupt_status_is_counted_then_times_out(head):
    head, bus, _ = head
    bus.corrupt_next = True
    with pytest.raises(DeviceError, match="no status packet"):
        head.state()
    assert head.stats.checksum_errors == 1
    head.state()  # the next exchange works


def test_hardware_alert_is_decoded(head):
    head, bus, _ = head
    bus.alert[1] = 0b0010_0100  # overload + overheating
    with pytest.raises(DeviceError, match="hardware error: overheating, overload"):
        head.state()


def test_result_error_is_reported_with_its_code():
    clock = FakeClock()
    bus = FakeServoBus(clock)
    original = bus._reply

    def reject_writes(dxl_id, params=b"", error=0):
        last = bus.instructions[-1][1]
        original(dxl_id, params, 0x06 if last == Instruction.WRITE else error)

    bus._reply = reject_writes
    head = DynamixelPanTilt(bus, clock=clock)
    with pytest.raises(DeviceError, match="data limit error") as info:
        head.open()
    assert info.value.code == 0x06


def test_unplugged_adapter(head):
    head, bus, _ = head
    bus.unplugged = True
    with pytest.raises(DeviceError, match="unplugged"):
        head.state()


def test_configuration_is_validated():
    clock = FakeClock()
    with pytest.raises(ConfigError, match="different servo ids"):
        DynamixelPanTilt(FakeServoBus(clock), pan=JointConfig(3), tilt=JointConfig(3))
    with pytest.raises(ConfigError, match="limits.pan"):
        DynamixelPanTilt(FakeServoBus(clock), limits=HeadLimits(pan=(1.0, -1.0)))
    with pytest.raises(DeviceError, match="not open"):
        DynamixelPanTilt(FakeServoBus(clock)).state()


def test_state_values_round_trip_the_encoder(head):
    head, bus, _ = head
    bus.tables[1][132:136] = (2048 + 512).to_bytes(4, "little", signed=True)
    bus.tables[2][132:136] = (2048 - 256).to_bytes(4, "little", signed=True)
    state = head.state()
    assert state.pan == pytest.approx(np.pi / 4)
    assert state.tilt == pytest.approx(np.pi / 8)  # reversed joint: fewer ticks = up


# ----------------------------------------------------------- over a pseudo-terminal
TICK = 2 * math.pi / 4096  # one encoder tick, rad


@pytest.fixture
def bus(tmp_path):
    with DynamixelEmulator((1, 2), link=tmp_path / "ttyU2D2", rng=2) as emulator:
        yield emulator


def _pty_head(bus: DynamixelEmulator, **kwargs) -> DynamixelPanTilt:
    head = DynamixelPanTilt.serial(bus.port, 57600, limits=LIMITS,
                                   tilt=JointConfig(2, direction=-1), **kwargs)
    head.open()
    return head


def test_pty_open_writes_the_eeprom_limits_and_enables_torque(bus):
    head = _pty_head(bus)
    assert head.model_numbers == {1: 1020, 2: 1020}
    assert [(1, Instruction.PING), (2, Instruction.PING)] == bus.instructions[:2]
    assert (bus.register(1, 52, 4), bus.register(1, 48, 4)) == (1024, 3072)
    assert (bus.register(2, 52, 4), bus.register(2, 48, 4)) == (2048 - 512, 2048 + 341)
    assert bus.register(1, 44, 4) == int(20.0 / 0.229)
    assert bus.register(1, 64, 1) == bus.register(2, 64, 1) == 1
    head.close()


def test_pty_open_while_torque_is_on_switches_it_off_before_the_eeprom(bus):
    """The servo refuses EEPROM writes with torque on (access error): open() orders them."""
    bus.set_register(1, 64, 1, 1)
    bus.set_register(2, 64, 1, 1)
    head = _pty_head(bus)
    assert bus.register(1, 48, 4) == 3072 and bus.register(1, 64, 1) == 1
    head.close()


def test_pty_command_moves_the_head_and_state_follows(bus):
    head = _pty_head(bus)
    head.command(math.radians(30), math.radians(-20), speed=math.radians(90))
    states = []
    end = time.monotonic() + 10.0
    while time.monotonic() < end:
        states.append(head.state())
        if not states[-1].moving and len(states) > 1:
            break
    assert any(s.moving for s in states[:-1]) and not states[-1].moving
    assert states[-1].pan == pytest.approx(math.radians(30), abs=TICK)
    assert states[-1].tilt == pytest.approx(math.radians(-20), abs=TICK)
    moving = [s for s in states if s.moving]
    assert all(0 <= s.pan_velocity <= math.radians(90) for s in moving)
    assert any(s.pan_velocity > math.radians(80) for s in moving)  # the profile velocity
    head.close()


def test_pty_command_beyond_the_limits_is_clipped_within_the_servo_limits(bus):
    head = _pty_head(bus)
    head.command(math.radians(170), math.radians(80))
    assert head.clipped_commands == 1
    goal_pan, goal_tilt = bus.register(1, 116, 4), bus.register(2, 116, 4)
    assert (goal_pan, goal_tilt) == (3072, 2048 - 512)  # +90 deg; tilt +45 deg, reversed
    assert bus.register(1, 52, 4) <= goal_pan <= bus.register(1, 48, 4)
    head.close()


def test_pty_hardware_error_bits_are_reported(bus):
    head = _pty_head(bus)
    bus.set_hardware_error(2, 0b0010_0001)  # overload + input voltage
    with pytest.raises(DeviceError, match="id 2 reports a hardware error: input voltage "
                                          "error, overload") as info:
        head.state()
    assert info.value.code & 0x80
    head.close()


def test_pty_slow_replies_within_the_timeout_are_fine(bus):
    head = _pty_head(bus, timeout=0.2)
    bus.set_reply_delay(0.05)
    head.command(0.1, 0.0)
    assert head.state().t > 0 and head.stats.timeouts == 0
    head.close()


def test_pty_stop_without_answers_switches_torque_off(bus):
    """Replies slower than the timeout: stop() cannot hold, so it broadcasts torque off."""
    head = _pty_head(bus, timeout=0.1)
    head.command(math.radians(60), 0.0, speed=math.radians(10))
    bus.set_reply_delay(1.0)
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match="no status packet"):
        head.stop()
    assert time.monotonic() - t0 < 2.0
    assert bus.register(1, 64, 1) == bus.register(2, 64, 1) == 0
    assert head.stopped
    with pytest.raises(DeviceError, match="emergency stop"):
        head.command(0.0, 0.0)
    head.close()


def test_pty_unplug_is_a_device_error_and_open_again_reconnects(bus):
    head = _pty_head(bus)
    head.state()
    unplugged_at = bus.unplug()
    with pytest.raises(DeviceError, match="unplugged"):
        head.state()
    assert time.monotonic() - unplugged_at < 2.0
    bus.replug()
    head.close()
    head.open()  # the reconnect path: the same path, a new tty
    assert head.model_numbers == {1: 1020, 2: 1020}
    assert bus.register(1, 64, 1) == 1
    head.close()
