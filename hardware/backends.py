"""Which device back ends can load on this machine, each with a reason when it cannot.

pyusb's rule: a backend that fails to load says why and is skipped; nothing here raises.
``impep doctor`` and ``impep devices`` print :func:`backend_status` and :func:`driver_status`
(every real driver of :mod:`hardware`, the device kind it serves and whether its back end
loads).

Examples
--------
>>> statuses = backend_status()
>>> sorted(s.name for s in statuses)[:2]
['hidapi', 'linux-sysfs']
>>> all(isinstance(s.ok, bool) and s.detail for s in statuses)
True
>>> sorted({d.backend for d in driver_status()}) == sorted(
...     {"pyusb/libusb", "pyserial", "hidapi", "opencv-videoio", "portaudio"})
True
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass

__all__ = ["BackendStatus", "DRIVERS", "DriverSpec", "DriverStatus", "backend_status",
           "driver_status"]


@dataclass(frozen=True)
class BackendStatus:
    """Whether one device back end loads.

    Attributes
    ----------
    name : str
        Back end (``"pyusb/libusb"``, ``"hidapi"``, ...).
    ok : bool
        True when it loaded.
    detail : str
        Version when it loaded, otherwise the reason and how to fix it.
    serves : str
        Which device kinds it serves.
    """

    name: str
    ok: bool
    detail: str
    serves: str


@dataclass(frozen=True)
class DriverSpec:
    """A real driver of impep: what it drives and which back end it needs."""

    name: str
    kind: str
    backend: str
    entry_point: str
    description: str


@dataclass(frozen=True)
class DriverStatus:
    """A driver and whether its back end loads here."""

    driver: str
    kind: str
    backend: str
    ok: bool
    detail: str
    entry_point: str


#: Every real driver (the simulated twins live in :mod:`impep.hardware.sim`).
DRIVERS: tuple[DriverSpec, ...] = (
    DriverSpec("xsens-usb", "imu", "pyusb/libusb", "impep.hardware.xsens.XsensMTi.usb",
               "Xsens MTi, native USB (vendor 0x2639), MT binary protocol"),
    DriverSpec("xsens-serial", "imu", "pyserial", "impep.hardware.xsens.XsensMTi.serial",
               "Xsens MTi behind an FTDI USB-serial converter or on a UART"),
    DriverSpec("hid-keys", "keys", "hidapi", "impep.hardware.hid_keys.HidResponseKeys",
               "keyboard or USB response pad (HID boot-keyboard reports)"),
    DriverSpec("opencv", "stereo", "opencv-videoio", "impep.hardware.cameras.OpenCVStereoCamera",
               "stereo pair: two cameras or one side-by-side stream"),
    DriverSpec("sounddevice", "audio", "portaudio", "impep.hardware.audio_input.SounddeviceInput",
               "binaural microphones, two channels at 44.1/48 kHz"),
    DriverSpec("dynamixel", "head", "pyserial", "impep.hardware.pan_tilt.DynamixelPanTilt.serial",
               "pan-tilt head of Dynamixel X-series servos, Protocol 2.0"),
)


def _pyusb() -> str:
    import usb.backend.libusb1
    import usb.core

    backend = usb.backend.libusb1.get_backend()
    if backend is None:
        raise RuntimeError(
            "pyusb is installed but libusb-1.0 was not found "
            "(install it: apt-get install libusb-1.0-0)"
        )
    return f"pyusb {usb.__version__} with libusb-1.0"


def _hidapi() -> str:
    import hid

    hid.enumerate()  # exercises the shared library
    return f"hidapi {getattr(hid, '__version__', 'loaded')}"


def _pyserial() -> str:
    import serial

    return f"pyserial {serial.__version__}"


def _portaudio() -> str:
    try:
        import sounddevice
    except OSError as exc:  # the module raises OSError when libportaudio is missing
        raise RuntimeError(
            f"{exc} (install PortAudio: apt-get install libportaudio2)"
        ) from None
    return sounddevice.get_portaudio_version()[1]


def _opencv() -> str:
    import cv2
    from cv2 import videoio_registry

    cameras = [videoio_registry.getBackendName(b) for b in videoio_registry.getCameraBackends()]
    files = [videoio_registry.getBackendName(b) for b in videoio_registry.getStreamBackends()]
    if not cameras and not files:
        raise RuntimeError(f"OpenCV {cv2.__version__} has no video I/O back end")
    return (f"OpenCV {cv2.__version__}, cameras: {', '.join(cameras) or 'none'}; "
            f"files: {', '.join(files) or 'none'}")


def _sysfs() -> str:
    root = "/sys/bus/usb/devices"
    if not os.path.isdir(root):
        raise RuntimeError(f"{root} does not exist (not Linux, or sysfs not mounted); "
                           "USB listing falls back to pyusb")
    return f"{root} ({len(os.listdir(root))} entries)"


_CHECKS: tuple[tuple[str, str, Callable[[], str]], ...] = (
    ("pyusb/libusb", "Xsens MTi (native USB), USB devices listing", _pyusb),
    ("hidapi", "HID response keys / pads", _hidapi),
    ("pyserial", "Xsens MTi over FTDI serial, Dynamixel pan-tilt head", _pyserial),
    ("portaudio", "binaural microphones, stimulus audio", _portaudio),
    ("opencv-videoio", "stereo cameras", _opencv),
    ("linux-sysfs", "USB devices listing without libusb", _sysfs),
)


def backend_status() -> list[BackendStatus]:
    """Try to load every back end; never raises."""
    statuses = []
    for name, serves, check in _CHECKS:
        try:
            statuses.append(BackendStatus(name, True, check(), serves))
        except Exception as exc:  # noqa: BLE001 - any load failure is a reason to report
            reason = str(exc) or type(exc).__name__
            statuses.append(BackendStatus(name, False, reason, serves))
    return statuses


def driver_status(backends: Sequence[BackendStatus] | None = None) -> list[DriverStatus]:
    """Every real driver with the load status of its back end; never raises.

    Parameters
    ----------
    backends : sequence of BackendStatus or None
        Statuses already computed (:func:`backend_status` is called when None).
    """
    by_name = {b.name: b for b in (backends if backends is not None else backend_status())}
    out = []
    for spec in DRIVERS:
        backend = by_name.get(spec.backend)
        ok = backend is not None and backend.ok
        detail = backend.detail if backend is not None else "back end not checked"
        out.append(DriverStatus(spec.name, spec.kind, spec.backend, ok, detail,
                                spec.entry_point))
    return out
