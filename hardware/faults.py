"""One place that turns raw device failures into :class:`impep.models.errors.DeviceError`.

pyusb's shape (STYLE "Hardware"): every back end (libusb through pyusb, hidapi, pyserial,
PortAudio, OpenCV) reports failures its own way; :func:`as_device_error` maps each to one
``DeviceError`` whose message says what happened and how to fix it, and whose ``code`` keeps the
raw code unchanged (the libusb error code for pyusb, the errno for the operating system and
pyserial, the PortAudio error code). A permission failure carries the udev rule that fixes it
(:func:`udev_rule`), because on Linux a freshly plugged Xsens MTi, response pad or
USB-serial adapter is usually readable only by root.

Examples
--------
>>> for part in udev_rule(0x2639, 0x0013, subsystem="usb").split(", "):
...     print(part)
SUBSYSTEM=="usb"
ATTR{idVendor}=="2639"
ATTR{idProduct}=="0013"
MODE="0660"
GROUP="plugdev"
TAG+="uaccess"
>>> err = as_device_error(PermissionError(13, "Permission denied"), device="imu /dev/ttyUSB0",
...                       action="open", vendor_id=0x0403, product_id=0xD38B, subsystem="tty")
>>> err.code, "dialout" in str(err), 'ATTRS{idVendor}=="0403"' in str(err)
(13, True, True)
"""

from __future__ import annotations

import errno as errno_codes

from impep.models.errors import ConfigError, DeviceError

__all__ = [
    "LIBUSB_ERRORS",
    "RULES_FILE",
    "as_device_error",
    "udev_fix",
    "udev_rule",
]

#: Where the rule belongs, and how to load it without rebooting.
RULES_FILE = "/etc/udev/rules.d/99-impep.rules"

#: libusb-1.0 error codes (libusb.h ``enum libusb_error``) -> short meaning.
LIBUSB_ERRORS = {
    -1: "input/output error",
    -2: "invalid parameter",
    -3: "access denied (insufficient permissions)",
    -4: "no such device (it may have been disconnected)",
    -5: "entity not found",
    -6: "resource busy",
    -7: "operation timed out",
    -8: "overflow",
    -9: "pipe error (endpoint halted)",
    -10: "system call interrupted",
    -11: "insufficient memory",
    -12: "operation not supported or unimplemented on this platform",
    -99: "other error",
}

_SUBSYSTEMS = ("usb", "hidraw", "tty")
# errno classes; libusb codes are mapped onto the same classes below.
_PERMISSION = {errno_codes.EACCES, errno_codes.EPERM}
_GONE = {errno_codes.ENODEV, errno_codes.ENXIO, errno_codes.EIO, errno_codes.ESHUTDOWN,
         errno_codes.EPIPE}
_MISSING = {errno_codes.ENOENT}
_BUSY = {errno_codes.EBUSY}
_TIMEOUT = {errno_codes.ETIMEDOUT, errno_codes.EAGAIN}
_LIBUSB_CLASS = {-3: errno_codes.EACCES, -4: errno_codes.ENODEV, -5: errno_codes.ENOENT,
                 -6: errno_codes.EBUSY, -7: errno_codes.ETIMEDOUT, -1: errno_codes.EIO,
                 -9: errno_codes.EPIPE}


def udev_rule(vendor_id: int, product_id: int | None = None, *, subsystem: str = "usb",
              group: str = "plugdev") -> str:
    """The udev rule that lets the logged-in user (and ``group``) open a device.

    Parameters
    ----------
    vendor_id, product_id : int
        USB vendor and product id (0..0xFFFF); ``product_id=None`` matches every product of
        the vendor.
    subsystem : {"usb", "hidraw", "tty"}
        ``usb`` for raw USB access (pyusb/libusb), ``hidraw`` for hidapi on Linux, ``tty`` for a
        USB-serial adapter (pyserial); for ``tty`` the group defaults to ``dialout``.
    group : str
        Group given read/write access; ``TAG+="uaccess"`` also grants the seat's user.

    Returns
    -------
    str
        One line for :data:`RULES_FILE`.

    Raises
    ------
    ConfigError
        If an id is outside 0..0xFFFF or the subsystem is unknown.
    """
    for name, value in (("vendor_id", vendor_id), ("product_id", product_id)):
        if value is not None and not (isinstance(value, int) and 0 <= value <= 0xFFFF):
            raise ConfigError(f"{name} must be an integer in 0..0xFFFF, got {value!r}")
    if subsystem not in _SUBSYSTEMS:
        raise ConfigError(f"subsystem must be one of {list(_SUBSYSTEMS)}, got {subsystem!r}")
    if subsystem == "usb":
        match = ['SUBSYSTEM=="usb"', f'ATTR{{idVendor}}=="{vendor_id:04x}"']
        if product_id is not None:
            match.append(f'ATTR{{idProduct}}=="{product_id:04x}"')
    else:
        head = 'KERNEL=="hidraw*"' if subsystem == "hidraw" else 'SUBSYSTEM=="tty"'
        match = [head, f'ATTRS{{idVendor}}=="{vendor_id:04x}"']
        if product_id is not None:
            match.append(f'ATTRS{{idProduct}}=="{product_id:04x}"')
        if subsystem == "tty" and group == "plugdev":
            group = "dialout"
    return ", ".join(match + ['MODE="0660"', f'GROUP="{group}"', 'TAG+="uaccess"'])


def udev_fix(vendor_id: int | None, product_id: int | None = None, *,
             subsystem: str = "usb") -> str:
    """Instructions that fix a permission error: the rule, where it goes, how to reload it."""
    steps = []
    if vendor_id is not None:
        rule = udev_rule(vendor_id, product_id, subsystem=subsystem)
        steps.append(f"add this line to {RULES_FILE}: {rule}")
        steps.append("then run `sudo udevadm control --reload-rules && sudo udevadm trigger` "
                     "and re-plug the device")
    if subsystem == "tty":
        steps.append("or add yourself to the dialout group (`sudo usermod -aG dialout $USER`, "
                     "then log in again)")
    if not steps:
        steps.append("run `impep devices` to see the device's vendor/product id and the rule")
    return "; ".join(steps)


def as_device_error(exc: BaseException, *, device: str, action: str,
                    vendor_id: int | None = None, product_id: int | None = None,
                    subsystem: str = "usb") -> DeviceError:
    """Wrap a back end's exception in one :class:`DeviceError` that keeps its raw code.

    Parameters
    ----------
    exc : BaseException
        What the back end raised: an ``OSError`` (errno), ``serial.SerialException``,
        ``usb.core.USBError`` (libusb code in ``backend_error_code``), a PortAudio error
        (code in ``args[1]``), or anything else.
    device : str
        Which device, e.g. ``"imu usb:2639:0013"`` or ``"keys /dev/hidraw3"``.
    action : str
        What was being done (``"open"``, ``"read"``, ``"write"``).
    vendor_id, product_id : int or None
        The device's USB ids, used to print the udev rule on a permission error.
    subsystem : {"usb", "hidraw", "tty"}
        Which udev subsystem the device is reached through.

    Returns
    -------
    DeviceError
        ``code`` is the libusb code when there is one, else the errno, else the back end's own
        code, else None.
    """
    if isinstance(exc, DeviceError):
        return exc
    libusb_code = getattr(exc, "backend_error_code", None)
    os_errno = getattr(exc, "errno", None)
    if os_errno is None and isinstance(getattr(exc, "__cause__", None), OSError):
        os_errno = exc.__cause__.errno
    code = libusb_code if isinstance(libusb_code, int) else os_errno
    if code is None and len(getattr(exc, "args", ())) >= 2 and isinstance(exc.args[1], int):
        code = exc.args[1]  # sounddevice.PortAudioError(message, errcode, hosterror)
    kind = _LIBUSB_CLASS.get(libusb_code) if isinstance(libusb_code, int) else os_errno
    text = _describe(exc, libusb_code)
    if kind in _PERMISSION:
        hint = udev_fix(vendor_id, product_id, subsystem=subsystem)
        message = f"cannot {action}: permission denied ({text}); to fix it {hint}"
    elif kind in _GONE:
        message = (f"{action} failed: the device stopped answering or was unplugged ({text}); "
                   "data recorded before this point is kept; reconnect it and restart")
    elif kind in _MISSING:
        message = (f"cannot {action}: no such device ({text}); check the cable and "
                   "`impep devices`")
    elif kind in _BUSY:
        message = (f"cannot {action}: the device is in use by another program or kernel driver "
                   f"({text}); close that program (or unload the driver) and retry")
    elif kind in _TIMEOUT:
        message = f"{action} timed out ({text}); check power, cable and baud rate"
    else:
        message = f"{action} failed: {text}"
    return DeviceError(message, code=code, device=device)


def _describe(exc: BaseException, libusb_code: object) -> str:
    if isinstance(libusb_code, int) and libusb_code in LIBUSB_ERRORS:
        return f"libusb: {LIBUSB_ERRORS[libusb_code]}"
    text = getattr(exc, "strerror", None) or (exc.args[0] if exc.args else "") or ""
    return f"{type(exc).__name__}: {text}".rstrip(": ")
