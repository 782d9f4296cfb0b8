"""Response keys over HID: boot-keyboard reports -> key-down / key-up events (hidapi).

The ch. 3 experiments record *continuous, key-held* responses: the subject holds Q while
perceiving one interpretation, P for the other, nothing when unsure (thesis sec. 3.2.2); the
time line of "A answered" / "B answered" / "no answer" is built from key-down and key-up
times. A USB response pad that presents itself as a keyboard, or a keyboard used as one,
sends HID *boot-keyboard input reports* (USB HID 1.11, appendix B.1):

    byte 0: modifier bits (bit 0 left Ctrl, 1 left Shift, 2 left Alt, 3 left GUI, 4 right Ctrl,
            5 right Shift, 6 right Alt, 7 right GUI)
    byte 1: reserved
    bytes 2-7: up to six usage codes of the keys held (HID Usage Tables, Keyboard page 0x07:
            a = 0x04 ... z = 0x1D, so Q = 0x14 and P = 0x13), 0 in unused slots

Each report is the complete *state* of the keys, so events are the differences between
consecutive reports (:class:`BootKeyboardDecoder`). When more keys are held than the report
can carry, every slot holds ErrorRollOver (0x01): the key array of that report says nothing
about which keys are down, so, as Linux's hid-core does, the held non-modifier keys are kept,
the modifier byte (a bit field, valid in every report) is applied, and the report is counted
(``rollover_reports``).

:class:`HidResponseKeys` reads the reports through hidapi (``hid.device``), stamps each with
the host clock at arrival, and implements :class:`impep.hardware.interfaces.ResponseKeys`. The
mapping from usage codes to key names is configurable per protocol (``usage_names``), so a pad
whose buttons send digits can answer as ``"q"`` / ``"p"``.

Examples
--------
>>> decoder = BootKeyboardDecoder()
>>> q, p = 0x14, 0x13
>>> [(e.key, e.down) for e in decoder.decode(bytes([0, 0, q, 0, 0, 0, 0, 0]), t=1.0)]
[('q', True)]
>>> [(e.key, e.down) for e in decoder.decode(bytes([0, 0, q, p, 0, 0, 0, 0]), t=1.5)]
[('p', True)]
>>> [(e.key, e.down, e.t) for e in decoder.decode(bytes(8), t=2.0)]
[('q', False, 2.0), ('p', False, 2.0)]
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Mapping
from typing import Any

from impep.models.errors import ConfigError, DeviceError, check_range

from .faults import as_device_error, udev_fix
from .interfaces import Clock, DeviceInfo, DeviceStats, KeyEvent
from .timing import Deadline, MonotonicClock

__all__ = [
    "BOOT_REPORT_LENGTH",
    "BootKeyboardDecoder",
    "DEFAULT_USAGE_NAMES",
    "HidResponseKeys",
    "MODIFIER_NAMES",
    "usage_names_for",
]

log = logging.getLogger(__name__)

BOOT_REPORT_LENGTH = 8
_ERROR_ROLL_OVER = 0x01
_POST_FAIL = 0x02
_ERROR_UNDEFINED = 0x03
_MODIFIER_BASE = 0xE0  # modifier bit i is usage 0xE0 + i

#: Names of the modifier usages 0xE0..0xE7 (bits 0..7 of byte 0).
MODIFIER_NAMES = ("left-ctrl", "left-shift", "left-alt", "left-gui", "right-ctrl",
                  "right-shift", "right-alt", "right-gui")


def _default_names() -> dict[int, str]:
    names = {0x04 + i: chr(ord("a") + i) for i in range(26)}
    names.update({0x1E + i: str((i + 1) % 10) for i in range(10)})  # 1..9, 0
    names.update({0x28: "enter", 0x29: "escape", 0x2A: "backspace", 0x2B: "tab", 0x2C: "space",
                  0x4F: "right", 0x50: "left", 0x51: "down", 0x52: "up"})
    names.update({0x3A + i: f"f{i + 1}" for i in range(12)})
    names.update({0x59 + i: f"keypad-{(i + 1) % 10}" for i in range(10)})  # keypad 1..9, 0
    names.update({_MODIFIER_BASE + i: name for i, name in enumerate(MODIFIER_NAMES)})
    return names


#: Usage code (Keyboard/Keypad page 0x07) -> key name, for the keys experiments use.
DEFAULT_USAGE_NAMES: Mapping[int, str] = _default_names()


def usage_names_for(mapping: Mapping[str, str] | Iterable[str]) -> dict[int, str]:
    """Build a usage -> name table from key names, optionally renaming them.

    Parameters
    ----------
    mapping : iterable of str or mapping of str to str
        Key names as in :data:`DEFAULT_USAGE_NAMES` (``["q", "p"]``), or a mapping from the
        key a device sends to the name the protocol expects (``{"1": "q", "2": "p"}`` for a
        pad whose buttons type digits).

    Raises
    ------
    ConfigError
        If a key name is unknown.

    Examples
    --------
    >>> usage_names_for(["q", "p"])
    {20: 'q', 19: 'p'}
    >>> usage_names_for({"1": "q", "2": "p"})
    {30: 'q', 31: 'p'}
    """
    by_name = {name: usage for usage, name in DEFAULT_USAGE_NAMES.items()}
    pairs = mapping.items() if isinstance(mapping, Mapping) else ((k, k) for k in mapping)
    table = {}
    for sent, name in pairs:
        if sent not in by_name:
            raise ConfigError(f"unknown key name {sent!r}; known: {sorted(by_name)}")
        table[by_name[sent]] = str(name)
    return table


class BootKeyboardDecoder:
    """Turn successive boot-keyboard reports into key-down and key-up events.

    Parameters
    ----------
    usage_names : mapping of int to str or None
        Which usages produce events and under which names; None means
        :data:`DEFAULT_USAGE_NAMES` plus ``"usage-0xNN"`` for any other usage.
    report_id : int or None
        When the device prefixes its reports with a report id (a composite device), that id;
        reports with another id are ignored (counted in ``ignored_reports``).

    Attributes
    ----------
    pressed : tuple of int
        Usages currently held, in the order they went down.
    rollover_reports, ignored_reports, malformed_reports : int
        Reports whose key array carried no key state (ErrorRollOver/POSTFail/ErrorUndefined:
        the held keys are kept, the modifier byte is applied), had another report id, or were
        too short.

    Notes
    -----
    Event order inside one report: releases before presses, each in the order the keys went
    down (releases) or their slot order (presses); all events of a report share its
    timestamp. A report may list a usage twice (some pads do); it counts once.
    """

    def __init__(self, usage_names: Mapping[int, str] | None = None, *,
                 report_id: int | None = None) -> None:
        self.usage_names = dict(usage_names) if usage_names is not None else None
        self.report_id = report_id
        self._pressed: list[int] = []
        self.rollover_reports = 0
        self.ignored_reports = 0
        self.malformed_reports = 0

    @property
    def pressed(self) -> tuple[int, ...]:
        return tuple(self._pressed)

    def _name(self, usage: int) -> str | None:
        if self.usage_names is None:
            return DEFAULT_USAGE_NAMES.get(usage, f"usage-0x{usage:02x}")
        return self.usage_names.get(usage)

    def decode(self, report: bytes | Iterable[int], t: float) -> list[KeyEvent]:
        """Events implied by one report received at host time ``t`` (seconds)."""
        report = bytes(report)
        if self.report_id is not None:
            if not report or report[0] != self.report_id:
                self.ignored_reports += 1
                return []
            report = report[1:]
        if len(report) < BOOT_REPORT_LENGTH:
            self.malformed_reports += 1
            return []
        codes = report[2:BOOT_REPORT_LENGTH]
        now: list[int] = [_MODIFIER_BASE + bit for bit in range(8) if report[0] >> bit & 1]
        if any(c in (_ERROR_ROLL_OVER, _POST_FAIL, _ERROR_UNDEFINED) for c in codes):
            # hid-core ignores the key array of such a report but applies the modifier byte.
            self.rollover_reports += 1
            codes = bytes(u for u in self._pressed if not _is_modifier(u))
        for code in codes:
            if code and code not in now:
                now.append(code)
        released = [u for u in self._pressed if u not in now]
        pressed = [u for u in now if u not in self._pressed]
        self._pressed = [u for u in self._pressed if u in now] + pressed
        events = []
        for usage, down in [(u, False) for u in released] + [(u, True) for u in pressed]:
            name = self._name(usage)
            if name is not None:
                events.append(KeyEvent(t=float(t), key=name, down=down))
        return events

    def release_all(self, t: float) -> list[KeyEvent]:
        """Key-up events for every held key (the device vanished: close the intervals)."""
        events = [KeyEvent(t=float(t), key=name, down=False)
                  for name in (self._name(u) for u in self._pressed) if name is not None]
        self._pressed = []
        return events


def _is_modifier(usage: int) -> bool:
    return _MODIFIER_BASE <= usage < _MODIFIER_BASE + len(MODIFIER_NAMES)


class HidResponseKeys:
    """Response keys read through hidapi (implements :class:`ResponseKeys`).

    Parameters
    ----------
    vendor_id, product_id : int or None
        USB ids of the keyboard or pad (see ``impep devices``); or give ``path``.
    path : bytes or str or None
        hidapi device path (``/dev/hidrawN`` on Linux), from ``impep devices``.
    serial_number : str or None
        Pick one of several identical devices.
    usage_names : mapping of int to str or None
        Usage -> key name (:func:`usage_names_for`); None reports every key.
    report_id : int or None
        Report id prefix of the keyboard reports, for composite devices.
    clock : Clock or None
        Host clock for event times.
    hid_module : module or None
        The ``hid`` module (tests pass a fake with the same ``device()`` API).

    Notes
    -----
    On Linux the hidraw node of a keyboard is readable by root only until a udev rule grants
    access (printed in the error). Reading it does not stop the keys from also reaching the
    desktop. When the device disappears mid-session, the keys still held get key-up events at
    the time of the failure (so no response interval stays open) and :meth:`poll` raises a
    :class:`DeviceError` on the following call.
    """

    def __init__(self, vendor_id: int | None = None, product_id: int | None = None, *,
                 path: bytes | str | None = None, serial_number: str | None = None,
                 usage_names: Mapping[int, str] | None = None, report_id: int | None = None,
                 clock: Clock | None = None, hid_module: Any = None) -> None:
        if path is None and vendor_id is None:
            raise ConfigError("give the device's vendor_id and product_id, or its hidapi path "
                              "(see `impep devices`)")
        self.vendor_id = vendor_id
        self.product_id = product_id
        self.path = path.encode() if isinstance(path, str) else path
        self.serial_number = serial_number
        self.clock = clock or MonotonicClock()
        self.decoder = BootKeyboardDecoder(usage_names, report_id=report_id)
        self._hid = hid_module
        self._dev: Any = None
        self._pending_error: DeviceError | None = None
        address = (self.path.decode(errors="replace") if self.path else
                   f"hid:{vendor_id:04x}:{(product_id or 0):04x}")
        self.info = DeviceInfo(kind="keys", driver="hid-keys", address=address,
                               description="HID boot keyboard")
        self.stats = DeviceStats()

    def _name(self) -> str:
        return f"keys {self.info.address}"

    def open(self) -> None:
        """Open the HID device.

        Raises
        ------
        DeviceError
            If hidapi cannot load, the device is missing, or access is denied (with the udev
            rule that fixes it).
        """
        if self._dev is not None:
            return
        hid = self._hid
        if hid is None:
            try:
                import hid
            except ImportError as exc:
                raise DeviceError(f"hidapi cannot load ({exc}); pip install hidapi, and on "
                                  "Linux apt-get install libhidapi-hidraw0",
                                  device=self._name()) from None
        dev = hid.device()
        try:
            if self.path is not None:
                dev.open_path(self.path)
            else:
                dev.open(self.vendor_id, self.product_id, self.serial_number)
        except OSError as exc:
            raise self._open_error(exc) from None
        # python-hid's read(n, 0) calls hid_read, which blocks unless the device is set
        # non-blocking; read(n, ms > 0) calls hid_read_timeout, which waits at most ms.
        dev.set_nonblocking(1)
        self._dev = dev
        try:
            product = dev.get_product_string() or ""
            maker = dev.get_manufacturer_string() or ""
            if product or maker:
                self.info = DeviceInfo(kind="keys", driver="hid-keys",
                                       address=self.info.address,
                                       description=f"{maker} {product}".strip())
        except OSError:
            pass

    def _open_error(self, exc: OSError) -> DeviceError:
        # hidapi says only "open failed"; find out whether it was a permission problem.
        node = self.path.decode(errors="replace") if self.path else None
        if node and node.startswith("/dev/") and os.path.exists(node) and not os.access(
                node, os.R_OK | os.W_OK):
            fix = udev_fix(self.vendor_id, self.product_id, subsystem="hidraw")
            return DeviceError(f"cannot open {node}: permission denied; to fix it {fix}",
                               code=13, device=self._name())
        if self.vendor_id is not None and getattr(exc, "errno", None) is None:
            fix = udev_fix(self.vendor_id, self.product_id, subsystem="hidraw")
            return DeviceError(f"cannot open the HID device ({exc}): it is not connected, or "
                               f"you may not read it; if `impep devices` lists it, {fix}",
                               device=self._name())
        return as_device_error(exc, device=self._name(), action="open",
                               vendor_id=self.vendor_id, product_id=self.product_id,
                               subsystem="hidraw")

    def close(self) -> None:
        """Close the device; safe to call twice."""
        dev, self._dev = self._dev, None
        if dev is not None:
            try:
                dev.close()
            except Exception:  # noqa: BLE001
                pass

    def poll(self, timeout: float) -> list[KeyEvent]:
        """Key events since the last call, waiting at most ``timeout`` s for the first report.

        Raises
        ------
        DeviceError
            When the device failed; events decoded before the failure were returned first.
        """
        if self._pending_error is not None:
            error, self._pending_error = self._pending_error, None
            raise error
        if self._dev is None:
            raise DeviceError("the response keys are not open; call open() first",
                              device=self._name())
        check_range("timeout", timeout, low=0.0)
        deadline = Deadline(timeout, clock=self.clock)
        events: list[KeyEvent] = []
        got_report = False
        while True:
            wait_ms = 0 if got_report else max(0, int(deadline.remaining() * 1000))
            try:
                report = self._dev.read(64, wait_ms)
            except (OSError, ValueError) as exc:
                t = self.clock.now()
                events += self.decoder.release_all(t)
                self.stats.gaps.append((t, float("inf")))
                error = as_device_error(exc, device=self._name(), action="read")
                if not isinstance(exc, OSError) or getattr(exc, "errno", None) is None:
                    error = DeviceError(f"reading the response keys failed ({exc}); the device "
                                        "was probably unplugged; events so far are kept",
                                        device=self._name())
                if events:
                    self._pending_error = error
                    return events
                raise error from None
            if report:
                got_report = True
                self.stats.samples += 1
                before = (self.decoder.malformed_reports + self.decoder.rollover_reports)
                events += self.decoder.decode(report, self.clock.now())
                if self.decoder.malformed_reports + self.decoder.rollover_reports > before:
                    self.stats.skipped_packets += 1
                continue
            if got_report or deadline.expired():
                break
        if not got_report:
            self.stats.timeouts += 1
        return events
