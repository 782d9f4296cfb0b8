"""What is connected, and which impep driver would take it (``impep devices``).

Lists USB devices (Linux sysfs, which needs no permissions; pyusb/libusb elsewhere), HID
devices (hidapi), serial ports (pyserial), video nodes and PortAudio inputs, and matches each
to a driver of :data:`impep.hardware.backends.DRIVERS` by USB vendor/product id or, where ids are
not
specific, by interface class or HID usage:

========================================  =====================================================
device                                    driver
========================================  =====================================================
Xsens 0x2639:0x0001-0003, 0x0011-0013,    ``xsens-usb`` (native USB MTi-10/100 series; the
0x0017                                    PIDs of Linux's xsens_mt driver)
Xsens/FTDI 0x0403:0xD388-0xD38F,          ``xsens-serial`` (Xsens USB-serial converters;
0x2639:0xD00D, 0x2639:0x0301              the PIDs of Linux's ftdi_sio)
HID usage page 0x01, usage 0x06           ``hid-keys`` (anything that is a keyboard: a
                                          keyboard or a response pad that types keys)
USB interface class 0x0E (video)          ``opencv`` (a UVC camera)
USB interface class 0x01 (audio)          ``sounddevice`` (a USB audio interface)
FTDI 0x0403:0x6014 (FT232H), 0x6001       ``dynamixel`` candidate (the chips of ROBOTIS U2D2
                                          and USB2Dynamixel; generic, so only a candidate)
========================================  =====================================================

Every source is optional: one that cannot be read is reported in ``problems`` with the reason
(pyusb's rule) and the others still run.

Examples
--------
>>> match_usb(0x2639, 0x0013).driver
'xsens-usb'
>>> match_usb(0x0403, 0xD38B).driver
'xsens-serial'
>>> match_usb(0x046D, 0x0825, interface_classes=(0x0E, 0x01)).driver
'opencv'
>>> match_usb(0x1234, 0x5678) is None
True
"""

from __future__ import annotations

import glob
import json
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from .backends import BackendStatus, DriverStatus, backend_status, driver_status

__all__ = [
    "DeviceEntry",
    "DeviceReport",
    "Match",
    "discover",
    "format_report",
    "list_audio_inputs",
    "list_hid",
    "list_serial",
    "list_usb",
    "list_video_nodes",
    "match_hid",
    "match_usb",
]

_XSENS = 0x2639
_FTDI = 0x0403
_CLASS_AUDIO = 0x01
_CLASS_HID = 0x03
_CLASS_HUB = 0x09
_CLASS_VIDEO = 0x0E


@dataclass(frozen=True)
class Match:
    """Which driver would take a device."""

    kind: str
    driver: str
    note: str = ""


_KNOWN: dict[tuple[int, int], Match] = {
    **{(_XSENS, pid): Match("imu", "xsens-usb", name) for pid, name in (
        (0x0001, "Xsens MTi-10 IMU"), (0x0002, "Xsens MTi-20 VRU"), (0x0003, "Xsens MTi-30 AHRS"),
        (0x0011, "Xsens MTi-100 IMU"), (0x0012, "Xsens MTi-200 VRU"),
        (0x0013, "Xsens MTi-300 AHRS"), (0x0017, "Xsens MTi-G-700 GPS/INS"))},
    **{(_FTDI, pid): Match("imu", "xsens-serial", "Xsens USB-serial converter; use its serial "
                           "port") for pid in range(0xD388, 0xD390)},
    (_XSENS, 0xD00D): Match("imu", "xsens-serial", "Xsens USB-serial converter; use its serial "
                            "port"),
    (_XSENS, 0x0301): Match("imu", "xsens-serial", "Xsens MTi USB converter; use its serial "
                            "port"),
    (_FTDI, 0x6014): Match("head", "dynamixel", "candidate: FT232H, the chip of the ROBOTIS U2D2"),
    (_FTDI, 0x6001): Match("head", "dynamixel", "candidate: FT232R, the chip of USB2Dynamixel"),
}


def match_usb(vendor_id: int | None, product_id: int | None, *,
              interface_classes: Iterable[int] = ()) -> Match | None:
    """The driver for a USB device, or None (see the table in the module docstring)."""
    if vendor_id is None:
        return None
    known = _KNOWN.get((vendor_id, product_id or 0))
    if known is not None:
        return known
    if vendor_id == _XSENS:
        return Match("imu", "xsens-usb", "Xsens device not in the MTi list; try the driver")
    classes = set(interface_classes)
    if _CLASS_VIDEO in classes:
        return Match("stereo", "opencv", "UVC camera (one of a pair, or a side-by-side stream)")
    if _CLASS_AUDIO in classes:
        return Match("audio", "sounddevice", "USB audio interface (through PortAudio)")
    return None


def match_hid(usage_page: int | None, usage: int | None) -> Match | None:
    """``hid-keys`` for anything that reports as a keyboard (usage page 1, usage 6)."""
    if usage_page == 0x01 and usage == 0x06:
        return Match("keys", "hid-keys", "keyboard / response pad (boot-keyboard reports)")
    return None


@dataclass(frozen=True)
class DeviceEntry:
    """One connected device as listed by one source.

    Attributes
    ----------
    bus : str
        ``"usb"``, ``"hid"``, ``"serial"``, ``"video"`` or ``"audio"``.
    address : str
        Where to open it: sysfs location, hidraw path, serial port, ``/dev/videoN``, PortAudio
        index.
    vendor_id, product_id : int or None
        USB ids where known.
    description : str
        Manufacturer and product strings.
    match : Match or None
        The driver that would take it.
    """

    bus: str
    address: str
    vendor_id: int | None = None
    product_id: int | None = None
    description: str = ""
    match: Match | None = None

    @property
    def ids(self) -> str:
        """``"vvvv:pppp"`` or ``"-"``."""
        if self.vendor_id is None:
            return "-"
        return f"{self.vendor_id:04x}:{(self.product_id or 0):04x}"


# ------------------------------------------------------------------------------ sources
def _read(path: Path) -> str:
    try:
        return path.read_text().strip()
    except OSError:
        return ""


def _hex(text: str) -> int | None:
    try:
        return int(text, 16)
    except ValueError:
        return None


def list_usb(*, sysfs_root: str | os.PathLike = "/sys/bus/usb/devices",
             usb_find: Callable[..., Any] | None = None) -> tuple[list[DeviceEntry], list[str]]:
    """USB devices (hubs left out), from sysfs when present, else pyusb.

    Returns
    -------
    entries : list of DeviceEntry
    problems : list of str
        Why a source could not be read.
    """
    root = Path(sysfs_root)
    if root.is_dir():
        entries = []
        for dev in sorted(root.iterdir()):
            if ":" in dev.name or not (dev / "idVendor").exists():
                continue
            if _hex(_read(dev / "bDeviceClass")) == _CLASS_HUB:
                continue
            vid, pid = _hex(_read(dev / "idVendor")), _hex(_read(dev / "idProduct"))
            classes = tuple(c for c in (_hex(_read(Path(p))) for p in
                                        glob.glob(str(dev) + ":*/bInterfaceClass"))
                            if c is not None)
            product = _read(dev / "product")
            description = " ".join(x for x in (_read(dev / "manufacturer"), product) if x)
            entries.append(DeviceEntry("usb", dev.name, vid, pid, description,
                                       match_usb(vid, pid, interface_classes=classes)))
        return entries, []
    return _list_usb_pyusb(usb_find)


def _list_usb_pyusb(usb_find: Callable[..., Any] | None) -> tuple[list[DeviceEntry], list[str]]:
    try:
        if usb_find is None:
            import usb.backend.libusb1
            import usb.core

            if usb.backend.libusb1.get_backend() is None:
                return [], ["USB listing: no sysfs and pyusb cannot load libusb-1.0 (install "
                            "it: apt-get install libusb-1.0-0)"]
            usb_find = usb.core.find
        devices = list(usb_find(find_all=True))
    except Exception as exc:  # noqa: BLE001 - a source that fails says why
        return [], [f"USB listing failed: {exc}"]
    entries = []
    for dev in devices:
        if getattr(dev, "bDeviceClass", None) == _CLASS_HUB:
            continue
        classes: list[int] = []
        description = ""
        try:
            for cfg in dev:
                classes += [intf.bInterfaceClass for intf in cfg]
            description = " ".join(x for x in (dev.manufacturer, dev.product) if x)
        except Exception:  # noqa: BLE001 - strings need permissions; ids do not
            description = "(strings unreadable: permission)"
        address = f"{getattr(dev, 'bus', '?')}-{getattr(dev, 'address', '?')}"
        entries.append(DeviceEntry("usb", address, dev.idVendor, dev.idProduct, description,
                                   match_usb(dev.idVendor, dev.idProduct,
                                             interface_classes=classes)))
    return entries, []


def list_hid(hid_module: Any = None) -> tuple[list[DeviceEntry], list[str]]:
    """HID devices through hidapi (one entry per HID interface)."""
    try:
        if hid_module is None:
            import hid as hid_module
        infos = hid_module.enumerate()
    except Exception as exc:  # noqa: BLE001
        return [], [f"HID listing: hidapi cannot load ({exc})"]
    entries = []
    for info in infos:
        path = info.get("path", b"")
        path = path.decode(errors="replace") if isinstance(path, bytes) else str(path)
        description = " ".join(x for x in (info.get("manufacturer_string"),
                                          info.get("product_string")) if x)
        entries.append(DeviceEntry("hid", path, info.get("vendor_id"), info.get("product_id"),
                                   description, match_hid(info.get("usage_page"),
                                                          info.get("usage"))))
    return entries, []


def list_serial(comports: Callable[[], Iterable[Any]] | None = None
                ) -> tuple[list[DeviceEntry], list[str]]:
    """Serial ports through pyserial, matched by the USB ids of their adapter."""
    try:
        if comports is None:
            from serial.tools.list_ports import comports
        ports = list(comports())
    except Exception as exc:  # noqa: BLE001
        return [], [f"serial listing: pyserial failed ({exc})"]
    entries = []
    for port in ports:
        vid, pid = getattr(port, "vid", None), getattr(port, "pid", None)
        if vid is None and not str(getattr(port, "device", "")).startswith("/dev/ttyACM"):
            continue  # legacy on-board UARTs (/dev/ttyS*) with nothing behind them
        description = " ".join(x for x in (getattr(port, "manufacturer", None),
                                          getattr(port, "product", None)) if x) or getattr(
            port, "description", "")
        entries.append(DeviceEntry("serial", port.device, vid, pid, description,
                                   match_usb(vid, pid)))
    return entries, []


def list_video_nodes(dev_root: str | os.PathLike = "/dev") -> list[DeviceEntry]:
    """``/dev/video*`` nodes (V4L2 capture devices; the OpenCV index is the number)."""
    entries = []
    for node in sorted(Path(dev_root).glob("video*")):
        suffix = node.name[len("video"):]
        if suffix.isdigit():
            entries.append(DeviceEntry("video", str(node), description=f"OpenCV index {suffix}",
                                       match=Match("stereo", "opencv")))
    return entries


def list_audio_inputs(sd_module: Any = None) -> tuple[list[DeviceEntry], list[str]]:
    """PortAudio devices with at least two input channels."""
    try:
        if sd_module is None:
            import sounddevice as sd_module
        devices = sd_module.query_devices()
    except Exception as exc:  # noqa: BLE001
        return [], [f"audio listing: PortAudio cannot load ({exc})"]
    entries = []
    for index, dev in enumerate(devices):
        if dev.get("max_input_channels", 0) >= 2:
            entries.append(DeviceEntry(
                "audio", str(index),
                description=f"{dev.get('name', '')} ({dev['max_input_channels']} in, "
                            f"{dev.get('default_samplerate', 0):g} Hz)",
                match=Match("audio", "sounddevice")))
    return entries, []


# ------------------------------------------------------------------------------- report
@dataclass
class DeviceReport:
    """Everything ``impep devices`` prints."""

    devices: list[DeviceEntry] = field(default_factory=list)
    drivers: list[DriverStatus] = field(default_factory=list)
    backends: list[BackendStatus] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    @property
    def matched(self) -> list[DeviceEntry]:
        """Devices some driver would take."""
        return [d for d in self.devices if d.match is not None]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready content."""
        return {
            "devices": [{**asdict(d), "ids": d.ids} for d in self.devices],
            "drivers": [asdict(d) for d in self.drivers],
            "backends": [asdict(b) for b in self.backends],
            "problems": list(self.problems),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)


def discover(*, sysfs_root: str | os.PathLike = "/sys/bus/usb/devices",
             dev_root: str | os.PathLike = "/dev", hid_module: Any = None,
             comports: Callable[[], Iterable[Any]] | None = None, sd_module: Any = None,
             usb_find: Callable[..., Any] | None = None,
             backends: Sequence[BackendStatus] | None = None) -> DeviceReport:
    """List every connected device and driver; never raises.

    The keyword arguments replace each source (tests point them at fakes).
    """
    report = DeviceReport()
    report.backends = list(backends) if backends is not None else backend_status()
    report.drivers = driver_status(report.backends)
    portaudio_ok = any(b.name == "portaudio" and b.ok for b in report.backends)
    sources: list[Callable[[], tuple[list[DeviceEntry], list[str]]]] = [
        lambda: list_usb(sysfs_root=sysfs_root, usb_find=usb_find),
        lambda: list_hid(hid_module),
        lambda: list_serial(comports),
        lambda: (list_video_nodes(dev_root), []),
    ]
    if sd_module is not None or portaudio_ok:
        sources.append(lambda: list_audio_inputs(sd_module))
    for source in sources:
        try:
            entries, problems = source()
        except Exception as exc:  # noqa: BLE001 - never let one source break the listing
            entries, problems = [], [f"listing failed: {exc}"]
        report.devices += entries
        report.problems += problems
    return report


def format_report(report: DeviceReport) -> str:
    """The human-readable table of ``impep devices``."""
    lines = ["Connected devices"]
    if report.devices:
        rows = [(d.bus, d.address, d.ids, d.description or "-",
                 f"{d.match.kind}: {d.match.driver}" + (f" ({d.match.note})" if d.match.note
                                                         else "") if d.match else "-")
                for d in report.devices]
        header = ("BUS", "ADDRESS", "VID:PID", "DESCRIPTION", "IMPEP DRIVER")
        widths = [max(len(r[i]) for r in [header, *rows]) for i in range(4)]
        for row in [header, *rows]:
            lines.append("  " + "  ".join(c.ljust(w) for c, w in zip(row[:4], widths,
                                                                      strict=True))
                         + "  " + row[4])
    else:
        lines.append("  none found")
    lines.append("Drivers")
    width = max(len(d.driver) for d in report.drivers) if report.drivers else 0
    for d in report.drivers:
        mark = "OK" if d.ok else "--"
        lines.append(f"  {mark}  {d.kind:<6}  {d.driver:<{width}}  [{d.backend}] {d.detail}")
    for problem in report.problems:
        lines.append(f"  note: {problem}")
    return "\n".join(lines)
