"""Device discovery: a fake sysfs tree, fake hidapi / pyserial / PortAudio listings, driver
matching by vendor/product id, interface class and HID usage, and back-end status."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from impep.hardware.backends import DRIVERS, BackendStatus, backend_status, driver_status
from impep.hardware.discovery import (
    discover,
    format_report,
    list_hid,
    list_serial,
    list_usb,
    list_video_nodes,
    match_hid,
    match_usb,
)


def make_usb(root, name, vid, pid, *, manufacturer="", product="", device_class="00",
             interfaces=()):
    dev = root / name
    dev.mkdir(parents=True)
    (dev / "idVendor").write_text(f"{vid:04x}\n")
    (dev / "idProduct").write_text(f"{pid:04x}\n")
    (dev / "bDeviceClass").write_text(device_class + "\n")
    if manufacturer:
        (dev / "manufacturer").write_text(manufacturer + "\n")
    if product:
        (dev / "product").write_text(product + "\n")
    for k, cls in enumerate(interfaces):
        intf = root / f"{name}:1.{k}"
        intf.mkdir()
        (intf / "bInterfaceClass").write_text(f"{cls:02x}\n")


@pytest.fixture
def sysfs(tmp_path):
    root = tmp_path / "sys" / "bus" / "usb" / "devices"
    make_usb(root, "usb1", 0x1D6B, 0x0002, product="xHCI Host Controller", device_class="09")
    make_usb(root, "1-1", 0x2639, 0x0013, manufacturer="Xsens", product="MTi-300 AHRS",
             interfaces=(0xFF, 0xFF))
    make_usb(root, "1-2", 0x0403, 0xD38B, manufacturer="Xsens", product="USB-serial Converter",
             interfaces=(0xFF,))
    make_usb(root, "1-3", 0x046D, 0x0825, manufacturer="Logitech", product="Webcam C270",
             device_class="ef", interfaces=(0x0E, 0x0E, 0x01, 0x01))
    make_usb(root, "1-4", 0x0582, 0x0074, manufacturer="Roland", product="EDIROL UA-25",
             interfaces=(0x01, 0x01, 0x01))
    make_usb(root, "1-5", 0x0403, 0x6014, manufacturer="FTDI", product="USB <-> Serial Converter",
             interfaces=(0xFF,))
    make_usb(root, "1-6", 0x1234, 0x5678, product="Something else", interfaces=(0x08,))
    return root


def test_sysfs_listing_and_matching(sysfs):
    entries, problems = list_usb(sysfs_root=sysfs)
    assert problems == []
    by_name = {e.address: e for e in entries}
    assert "usb1" not in by_name  # hubs are left out
    assert by_name["1-1"].match.driver == "xsens-usb" and by_name["1-1"].ids == "2639:0013"
    assert by_name["1-1"].description == "Xsens MTi-300 AHRS"
    assert by_name["1-2"].match.driver == "xsens-serial"
    assert by_name["1-3"].match.kind == "stereo" and by_name["1-3"].match.driver == "opencv"
    assert by_name["1-4"].match.driver == "sounddevice"
    assert by_name["1-5"].match.driver == "dynamixel" and "candidate" in by_name["1-5"].match.note
    assert by_name["1-6"].match is None


@pytest.mark.parametrize("vid, pid, driver", [
    (0x2639, 0x0001, "xsens-usb"), (0x2639, 0x0003, "xsens-usb"), (0x2639, 0x0011, "xsens-usb"),
    (0x2639, 0x0017, "xsens-usb"), (0x2639, 0x0300, "xsens-usb"), (0x0403, 0xD388, "xsens-serial"),
    (0x0403, 0xD38F, "xsens-serial"), (0x2639, 0xD00D, "xsens-serial"),
    (0x0403, 0x6001, "dynamixel"),
])
def test_vendor_product_table(vid, pid, driver):
    assert match_usb(vid, pid).driver == driver


def test_non_xsens_ftdi_and_unknowns_are_not_taken():
    assert match_usb(0x0403, 0xD390) is None
    assert match_usb(None, None) is None


def test_hid_keyboards_go_to_hid_keys():
    assert match_hid(0x01, 0x06).driver == "hid-keys"
    assert match_hid(0x01, 0x02) is None  # a mouse
    fake = SimpleNamespace(enumerate=lambda: [
        {"path": b"/dev/hidraw0", "vendor_id": 0x046D, "product_id": 0xC31C,
         "manufacturer_string": "Logitech", "product_string": "USB Keyboard", "usage_page": 1,
         "usage": 6},
        {"path": b"/dev/hidraw1", "vendor_id": 0x046D, "product_id": 0xC077,
         "manufacturer_string": "Logitech", "product_string": "USB Optical Mouse",
         "usage_page": 1, "usage": 2}])
    entries, problems = list_hid(fake)
    assert [(e.address, e.match.driver if e.match else None) for e in entries] == [
        ("/dev/hidraw0", "hid-keys"), ("/dev/hidraw1", None)]


def test_serial_ports_are_matched_by_their_adapter():
    ports = [SimpleNamespace(device="/dev/ttyUSB0", vid=0x0403, pid=0xD38B, manufacturer="Xsens",
                             product="USB-serial Converter", description=""),
             SimpleNamespace(device="/dev/ttyUSB1", vid=0x0403, pid=0x6014, manufacturer="FTDI",
                             product=None, description="U2D2"),
             SimpleNamespace(device="/dev/ttyS0", vid=None, pid=None, manufacturer=None,
                             product=None, description="n/a")]
    entries, _ = list_serial(lambda: ports)
    assert [(e.address, e.match.driver) for e in entries] == [("/dev/ttyUSB0", "xsens-serial"),
                                                              ("/dev/ttyUSB1", "dynamixel")]


def test_video_nodes(tmp_path):
    for name in ("video0", "video1", "video-meta", "vcs"):
        (tmp_path / name).write_text("")
    assert [e.address for e in list_video_nodes(tmp_path)] == [str(tmp_path / "video0"),
                                                               str(tmp_path / "video1")]


def test_a_failing_source_says_why_and_the_others_still_run(sysfs, tmp_path):
    def broken_hid():
        raise OSError("libhidapi-hidraw.so.0: cannot open shared object file")

    backends = [BackendStatus("portaudio", False, "PortAudio library not found", "audio")]
    report = discover(sysfs_root=sysfs, dev_root=tmp_path,
                      hid_module=SimpleNamespace(enumerate=broken_hid),
                      comports=lambda: [], backends=backends)
    assert any("hidapi cannot load" in p for p in report.problems)
    assert {e.match.driver for e in report.matched} >= {"xsens-usb", "opencv"}
    text = format_report(report)
    assert "2639:0013" in text and "imu: xsens-usb" in text
    assert "note: HID listing" in text
    data = json.loads(report.to_json())
    assert {d["driver"] for d in data["drivers"]} == {d.name for d in DRIVERS}


def test_audio_inputs_from_portaudio(tmp_path):
    sd = SimpleNamespace(query_devices=lambda: [
        {"name": "FA-66", "max_input_channels": 2, "default_samplerate": 48000.0},
        {"name": "HDMI", "max_input_channels": 0, "default_samplerate": 48000.0}])
    report = discover(sysfs_root=tmp_path / "none", dev_root=tmp_path,
                      hid_module=SimpleNamespace(enumerate=lambda: []), comports=lambda: [],
                      sd_module=sd, usb_find=lambda find_all: [], backends=[])
    assert [(e.bus, e.address, e.match.driver) for e in report.devices] == [
        ("audio", "0", "sounddevice")]


class FakePyusbDevice:
    """What pyusb's find(find_all=True) yields: ids, strings, configurations of interfaces."""

    idVendor, idProduct, bDeviceClass, bus, address = 0x2639, 0x0012, 0, 1, 4
    manufacturer, product = "Xsens", "MTi-200 VRU"

    def __iter__(self):
        return iter([[SimpleNamespace(bInterfaceClass=0xFF)]])


def test_pyusb_fallback_listing(tmp_path):
    entries, problems = list_usb(sysfs_root=tmp_path / "absent",
                                 usb_find=lambda find_all: [FakePyusbDevice()])
    assert problems == []
    assert (entries[0].address, entries[0].ids, entries[0].match.driver) == (
        "1-4", "2639:0012", "xsens-usb")
    assert entries[0].description == "Xsens MTi-200 VRU"


def test_backends_and_drivers_never_raise_and_give_reasons():
    statuses = backend_status()
    assert all(s.detail for s in statuses)
    drivers = driver_status(statuses)
    assert [d.driver for d in drivers] == [d.name for d in DRIVERS]
    by_backend = {s.name: s for s in statuses}
    for d in drivers:
        assert d.ok == by_backend[d.backend].ok
    fake = [BackendStatus("hidapi", False, "libhidapi missing", "keys")]
    keys = next(d for d in driver_status(fake) if d.driver == "hid-keys")
    assert not keys.ok and keys.detail == "libhidapi missing"


def test_real_discovery_on_this_machine_never_raises():
    report = discover()
    assert isinstance(format_report(report), str)
    assert len(report.drivers) == len(DRIVERS)
