"""Which device back ends can load on this machine, each with a reason when it cannot.

pyusb's rule: a backend that fails to load says why and is skipped; nothing here raises.
``impep doctor`` and ``impep devices`` print :func:`backend_status`.

Examples
--------
>>> statuses = backend_status()
>>> sorted(s.name for s in statuses)[:2]
['hidapi', 'opencv-videoio']
>>> all(isinstance(s.ok, bool) and s.detail for s in statuses)
True
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["BackendStatus", "backend_status"]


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

    info = cv2.getBuildInformation()
    backends = []
    for name in ("V4L/V4L2", "FFMPEG", "GStreamer"):
        for line in info.splitlines():
            if line.strip().startswith(name + ":") and "YES" in line:
                backends.append(name)
                break
    return f"OpenCV {cv2.__version__}, video I/O: {', '.join(backends) or 'none'}"


_CHECKS: tuple[tuple[str, str, Callable[[], str]], ...] = (
    ("pyusb/libusb", "Xsens MTi (native USB), USB devices listing", _pyusb),
    ("hidapi", "HID response keys / pads", _hidapi),
    ("pyserial", "Xsens MTi over FTDI serial, Dynamixel pan-tilt head", _pyserial),
    ("portaudio", "binaural microphones, stimulus audio", _portaudio),
    ("opencv-videoio", "stereo cameras", _opencv),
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
