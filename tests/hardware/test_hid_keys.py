"""HID boot-keyboard reports -> key events, and the hidapi response-keys driver.

Reports are built here from the USB HID 1.11 boot-keyboard layout (modifier byte, reserved
byte, six usage codes of the Keyboard page: a = 0x04, so q = 0x14 and p = 0x13; ErrorRollOver
0x01 in every slot when too many keys are down).
"""

from __future__ import annotations

import errno

import pytest
from hypothesis import given
from hypothesis import strategies as st

from impep.hardware.hid_keys import (
    DEFAULT_USAGE_NAMES,
    BootKeyboardDecoder,
    HidResponseKeys,
    usage_names_for,
)
from impep.hardware.interfaces import KeyEvent, ResponseKeys
from impep.models.errors import ConfigError, DeviceError

Q, P, ESC = 0x14, 0x13, 0x29


def report(*usages: int, modifiers: int = 0) -> bytes:
    slots = list(usages)[:6] + [0] * (6 - min(6, len(usages)))
    return bytes([modifiers, 0, *slots])


def events(decoder, reports_at):
    out = []
    for t, rep in reports_at:
        out += [(e.t, e.key, e.down) for e in decoder.decode(rep, t)]
    return out


def test_usage_codes_of_q_and_p():
    assert DEFAULT_USAGE_NAMES[0x14] == "q" and DEFAULT_USAGE_NAMES[0x13] == "p"
    assert DEFAULT_USAGE_NAMES[0x04] == "a" and DEFAULT_USAGE_NAMES[0x1D] == "z"
    assert DEFAULT_USAGE_NAMES[0x1E] == "1" and DEFAULT_USAGE_NAMES[0x27] == "0"
    assert DEFAULT_USAGE_NAMES[ESC] == "escape"


def test_single_key_hold_and_release():
    d = BootKeyboardDecoder()
    assert events(d, [(1.0, report(Q)), (1.2, report(Q)), (3.5, report())]) == [
        (1.0, "q", True), (3.5, "q", False)]


def test_both_keys_and_release_order():
    d = BootKeyboardDecoder()
    got = events(d, [(1.0, report(Q)), (2.0, report(Q, P)), (3.0, report(P)),
                     (4.0, report())])
    assert got == [(1.0, "q", True), (2.0, "p", True), (3.0, "q", False), (4.0, "p", False)]


def test_slot_order_changes_do_not_make_events():
    # a device may move the held key to another slot when one is released
    d = BootKeyboardDecoder()
    got = events(d, [(1.0, report(Q, P)), (2.0, report(P, Q)), (3.0, report(0, P))])
    assert got == [(1.0, "q", True), (1.0, "p", True), (3.0, "q", False)]


def test_simultaneous_release_in_press_order_then_presses():
    d = BootKeyboardDecoder()
    got = events(d, [(1.0, report(P)), (1.5, report(P, Q)), (2.0, report(ESC))])
    assert got == [(1.0, "p", True), (1.5, "q", True), (2.0, "p", False), (2.0, "q", False),
                   (2.0, "escape", True)]


def test_rollover_report_keeps_the_previous_state():
    d = BootKeyboardDecoder()
    rollover = bytes([0, 0] + [0x01] * 6)
    got = events(d, [(1.0, report(Q, P)), (1.1, rollover), (1.2, report(Q, P)),
                     (2.0, report())])
    assert got == [(1.0, "q", True), (1.0, "p", True), (2.0, "q", False), (2.0, "p", False)]
    assert d.rollover_reports == 1


def test_rollover_report_applies_its_modifier_byte():
    """As Linux hid-core: the key array of ErrorRollOver is ignored, the modifiers are not."""
    d = BootKeyboardDecoder()
    shift = 0b0000_0010
    rollover_no_shift = bytes([0, 0] + [0x01] * 6)
    rollover_right_alt = bytes([0b0100_0000, 0] + [0x01] * 6)
    got = events(d, [(1.0, report(Q, P, modifiers=shift)), (1.1, rollover_no_shift),
                     (1.2, rollover_right_alt), (1.3, report(Q, P)), (2.0, report())])
    assert got == [(1.0, "left-shift", True), (1.0, "q", True), (1.0, "p", True),
                   (1.1, "left-shift", False), (1.2, "right-alt", True),
                   (1.3, "right-alt", False), (2.0, "q", False), (2.0, "p", False)]
    assert d.rollover_reports == 2
    assert d.pressed == ()


def test_modifiers_are_keys():
    d = BootKeyboardDecoder()
    got = events(d, [(1.0, report(modifiers=0b0000_0010)), (2.0, report(Q, modifiers=0b0010_0010)),
                     (3.0, report())])
    assert got == [(1.0, "left-shift", True), (2.0, "right-shift", True), (2.0, "q", True),
                   (3.0, "left-shift", False), (3.0, "right-shift", False), (3.0, "q", False)]


def test_configured_mapping_filters_and_renames():
    d = BootKeyboardDecoder(usage_names_for({"1": "q", "2": "p"}))  # a pad typing digits
    got = events(d, [(1.0, report(0x1E)), (2.0, report(0x1E, 0x04)), (3.0, report(0x1F))])
    assert got == [(1.0, "q", True), (3.0, "q", False), (3.0, "p", True)]
    with pytest.raises(ConfigError, match="unknown key name"):
        usage_names_for(["nope"])


def test_unknown_usage_gets_a_generic_name():
    d = BootKeyboardDecoder()
    assert [e.key for e in d.decode(report(0x87), 1.0)] == ["usage-0x87"]


def test_report_id_prefix_and_malformed_reports():
    d = BootKeyboardDecoder(report_id=1)
    assert d.decode(b"\x01" + report(Q), 1.0) == [KeyEvent(1.0, "q", True)]
    assert d.decode(b"\x02" + report(), 1.1) == [] and d.ignored_reports == 1
    assert d.decode(b"\x01\x00\x00", 1.2) == [] and d.malformed_reports == 1
    assert d.pressed == (Q,)


def test_duplicate_usage_counts_once():
    d = BootKeyboardDecoder()
    assert events(d, [(1.0, report(Q, Q))]) == [(1.0, "q", True)]


@given(st.lists(st.sets(st.sampled_from([Q, P, ESC, 0x04, 0x05, 0x06, 0x07]), max_size=6),
                max_size=30))
def test_events_reconstruct_the_held_set(states):
    """Replaying the events always gives back the set of keys each report says are held."""
    d = BootKeyboardDecoder()
    held: set[str] = set()
    for k, state in enumerate(states):
        for e in d.decode(report(*sorted(state)), float(k)):
            assert (e.key in held) != e.down  # down only when up, up only when down
            (held.add if e.down else held.discard)(e.key)
        assert held == {DEFAULT_USAGE_NAMES[u] for u in state}


# ------------------------------------------------------------------------ the driver
class FakeClock:
    def __init__(self) -> None:
        self.t = 50.0

    def now(self) -> float:
        self.t += 0.001
        return self.t


class FakeHidDevice:
    """The python-hid ``device`` API, playing reports."""

    def __init__(self, reports, *, open_error: bool = False, fail_after: int | None = None):
        self.reports = list(reports)
        self.open_error = open_error
        self.fail_after = fail_after
        self.opened_with = None
        self.nonblocking = None
        self.reads = []
        self.closed = False

    def open(self, vendor_id, product_id, serial_number=None):
        if self.open_error:
            raise OSError("open failed")
        self.opened_with = (vendor_id, product_id, serial_number)

    def open_path(self, path):
        if self.open_error:
            raise OSError("open failed")
        self.opened_with = path

    def set_nonblocking(self, value):
        self.nonblocking = value

    def get_product_string(self):
        return "RB-540 response pad"

    def get_manufacturer_string(self):
        return "Cedrus"

    def read(self, max_length, timeout_ms=0):
        self.reads.append(timeout_ms)
        if self.fail_after is not None:
            if self.fail_after == 0:
                raise OSError("read error")
            self.fail_after -= 1
        return list(self.reports.pop(0)) if self.reports else []

    def close(self):
        self.closed = True


class FakeHid:
    def __init__(self, device):
        self._device = device

    def device(self):
        return self._device


def test_driver_polls_reports_into_events():
    dev = FakeHidDevice([report(Q), report(Q, P), report(P), report()])
    keys = HidResponseKeys(0x1234, 0x5678, usage_names=usage_names_for(["q", "p"]),
                           clock=FakeClock(), hid_module=FakeHid(dev))
    assert isinstance(keys, ResponseKeys)
    keys.open()
    assert dev.opened_with == (0x1234, 0x5678, None) and dev.nonblocking == 1
    assert keys.info.description == "Cedrus RB-540 response pad"
    got = keys.poll(timeout=0.5)
    assert [(e.key, e.down) for e in got] == [("q", True), ("p", True), ("q", False),
                                              ("p", False)]
    assert all(b.t > a.t for a, b in zip(got, got[1:], strict=False))  # one host time per report
    assert 490 <= dev.reads[0] <= 500  # waits (up to the timeout) for the first report only
    assert all(ms == 0 for ms in dev.reads[1:])
    assert keys.poll(timeout=0.0) == [] and keys.stats.timeouts == 1
    keys.close()
    keys.close()
    assert dev.closed


def test_open_by_path():
    dev = FakeHidDevice([])
    keys = HidResponseKeys(path="/dev/hidraw7", hid_module=FakeHid(dev), clock=FakeClock())
    keys.open()
    assert dev.opened_with == b"/dev/hidraw7"


def test_open_failure_prints_the_udev_rule():
    keys = HidResponseKeys(0x046D, 0xC31C, hid_module=FakeHid(FakeHidDevice([],
                                                                             open_error=True)))
    with pytest.raises(DeviceError) as info:
        keys.open()
    text = str(info.value)
    assert 'KERNEL=="hidraw*", ATTRS{idVendor}=="046d", ATTRS{idProduct}=="c31c"' in text


def test_permission_denied_on_a_hidraw_node(monkeypatch):
    import impep.hardware.hid_keys as hid_keys

    # A node the user may not read (os.access is what the driver asks; this runs as root).
    monkeypatch.setattr(hid_keys.os, "access", lambda path, mode: False)
    monkeypatch.setattr(hid_keys.os.path, "exists", lambda path: True)
    keys = HidResponseKeys(0x046D, 0xC31C, path="/dev/hidraw9",
                           hid_module=FakeHid(FakeHidDevice([], open_error=True)))
    with pytest.raises(DeviceError, match="permission denied") as info:
        keys.open()
    assert info.value.code == errno.EACCES and "udevadm" in str(info.value)
    assert 'ATTRS{idVendor}=="046d"' in str(info.value)


def test_unplug_releases_held_keys_then_raises():
    dev = FakeHidDevice([report(Q)], fail_after=1)
    keys = HidResponseKeys(1, 2, hid_module=FakeHid(dev), clock=FakeClock())
    keys.open()
    got = keys.poll(timeout=0.1)
    # q went down, then the device vanished: q is released so the response interval closes
    assert [(e.key, e.down) for e in got] == [("q", True), ("q", False)]
    with pytest.raises(DeviceError, match="unplugged"):
        keys.poll(timeout=0.1)


def test_needs_an_address_and_open():
    with pytest.raises(ConfigError, match="vendor_id and product_id, or its hidapi path"):
        HidResponseKeys()
    with pytest.raises(DeviceError, match="not open"):
        HidResponseKeys(1, 2).poll(0.1)


def test_real_hidapi_reports_a_missing_device():
    # hidapi loads on this machine; no such device is connected.
    keys = HidResponseKeys(0xFFFE, 0xFFFD)
    with pytest.raises(DeviceError, match="not connected"):
        keys.open()
