"""Byte transports of the real drivers: a serial port (pyserial) and USB bulk endpoints (pyusb).

The Xsens MTi (:mod:`impep.hardware.xsens`) reaches the host either natively over USB (MTi-10/100
series, USB vendor 0x2639, bulk endpoints on interface 1, the interface Linux's ``xsens_mt``
driver binds) or through an FTDI-based USB-serial converter; the Dynamixel pan-tilt head
(:mod:`impep.hardware.pan_tilt`) through a USB-serial adapter (U2D2). Both drivers talk to a
:class:`ByteTransport`, so tests run them on a fake transport built from the protocol
specification, and pyserial's ``loop://`` URL exercises the real serial code path.

Every call is bounded: ``read`` returns what arrived within ``timeout`` seconds (``b""`` when
nothing did) and ``timeout <= 0`` returns only what is already buffered; ``write`` gives up
after ``timeout``. Failures are :class:`impep.models.errors.DeviceError` from
:func:`impep.hardware.faults.as_device_error` (raw code kept, udev rule on a permission error).

Examples
--------
>>> port = SerialTransport("loop://", baudrate=115200)
>>> port.open()
>>> port.write(b"\\xfa\\xff\\x30\\x00\\xd1", timeout=0.1)
>>> port.read(64, timeout=0.5)
b'\\xfa\\xff0\\x00\\xd1'
>>> port.read(64, timeout=0.0)
b''
>>> port.close()
"""

from __future__ import annotations

import errno
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

from impep.models.errors import DeviceError, check_range

from .faults import as_device_error

__all__ = ["ByteTransport", "SerialTransport", "UsbBulkTransport"]

# Smallest pyusb timeout: libusb treats 0 as "wait forever", so "do not wait" becomes 1 ms.
_USB_POLL_MS = 1


@runtime_checkable
class ByteTransport(Protocol):
    """A bidirectional byte stream with bounded reads and writes."""

    address: str

    def open(self) -> None:
        """Open the link (raises :class:`DeviceError` with the reason)."""
        ...

    def close(self) -> None:
        """Release the link; safe to call twice."""
        ...

    def read(self, max_bytes: int, timeout: float) -> bytes:
        """Up to ``max_bytes`` bytes that arrive within ``timeout`` s (``b""`` if none)."""
        ...

    def write(self, data: bytes, timeout: float) -> None:
        """Send all of ``data`` within ``timeout`` seconds."""
        ...


class SerialTransport:
    """A serial port through pyserial (``/dev/ttyUSB0``, ``COM3``, or a pyserial URL).

    Parameters
    ----------
    port : str
        Device path or pyserial URL (``loop://`` for a loopback).
    baudrate : int
        Bits per second (Xsens MTi default 115200; Dynamixel X-series default 57600).
    vendor_id, product_id : int or None
        USB ids of the adapter, used for the udev rule of a permission error; looked up from
        the port when None.
    serial_factory : callable or None
        ``(port, **settings) -> serial.Serial``; ``serial.serial_for_url`` when None.
    """

    def __init__(self, port: str, baudrate: int = 115200, *, vendor_id: int | None = None,
                 product_id: int | None = None,
                 serial_factory: Callable[..., Any] | None = None) -> None:
        check_range("baudrate", baudrate, low=1)
        self.address = str(port)
        self.baudrate = int(baudrate)
        self.vendor_id = vendor_id
        self.product_id = product_id
        self._factory = serial_factory
        self._port: Any = None

    def _ids(self) -> tuple[int | None, int | None]:
        if self.vendor_id is not None:
            return self.vendor_id, self.product_id
        try:
            from serial.tools import list_ports

            for info in list_ports.comports():
                if info.device == self.address:
                    return info.vid, info.pid
        except Exception:  # noqa: BLE001 - the lookup only improves an error message
            pass
        return None, None

    def _error(self, exc: BaseException, action: str) -> DeviceError:
        if getattr(exc, "errno", None) is None and action != "open":
            # pyserial reports a vanished adapter as a SerialException without an errno.
            return DeviceError(f"{action} failed: {exc}; the adapter was probably unplugged; "
                               "data recorded before this point is kept",
                               device=f"serial {self.address}")
        vid, pid = self._ids()
        return as_device_error(exc, device=f"serial {self.address}", action=action,
                               vendor_id=vid, product_id=pid, subsystem="tty")

    def open(self) -> None:
        """Open the port at ``baudrate``, 8N1, non-blocking."""
        if self._port is not None:
            return
        try:
            import serial
        except ImportError as exc:
            raise DeviceError(f"pyserial is not installed ({exc}); pip install pyserial",
                              device=f"serial {self.address}") from None
        factory = self._factory or serial.serial_for_url
        try:
            self._port = factory(self.address, baudrate=self.baudrate, timeout=0,
                                 write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise self._error(exc, "open") from None

    def close(self) -> None:
        """Close the port; safe to call twice."""
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except Exception:  # noqa: BLE001 - closing a vanished port must not raise
                pass

    def _require(self) -> Any:
        if self._port is None:
            raise DeviceError("the serial port is not open; call open() first",
                              device=f"serial {self.address}")
        return self._port

    def read(self, max_bytes: int, timeout: float) -> bytes:
        """Bytes that arrive within ``timeout`` seconds, at most ``max_bytes``."""
        port = self._require()
        try:
            port.timeout = max(0.0, float(timeout))
            first = port.read(1)  # waits up to the timeout for the first byte only
            if not first:
                return b""
            port.timeout = 0
            waiting = min(max(0, int(port.in_waiting)), max(0, int(max_bytes) - 1))
            return first + (port.read(waiting) if waiting else b"")
        except Exception as exc:  # noqa: BLE001 - every pyserial failure becomes DeviceError
            raise self._error(exc, "read") from None

    def write(self, data: bytes, timeout: float) -> None:
        """Write all bytes; a write that does not finish within ``timeout`` is an error."""
        port = self._require()
        try:
            port.write_timeout = max(1e-3, float(timeout))
            port.write(bytes(data))
            port.flush()
        except Exception as exc:  # noqa: BLE001
            raise self._error(exc, "write") from None


class UsbBulkTransport:
    """USB bulk IN/OUT endpoints through pyusb (libusb-1.0).

    Parameters
    ----------
    vendor_id : int
        USB vendor id (0x2639 for Xsens).
    product_id : int or None
        USB product id; the first device of the vendor when None.
    serial_number : str or None
        Pick one of several identical devices.
    interface : int
        Interface holding the bulk endpoints (1 for the Xsens MTi, as in Linux's xsens_mt).
    find : callable or None
        ``(**match) -> device or None``; ``usb.core.find`` when None (tests pass a fake).
    dispose : callable or None
        ``(device) -> None`` releasing the interface; ``usb.util.dispose_resources`` when None.
    """

    def __init__(self, vendor_id: int, product_id: int | None = None, *,
                 serial_number: str | None = None, interface: int = 1,
                 find: Callable[..., Any] | None = None,
                 dispose: Callable[[Any], None] | None = None) -> None:
        self.vendor_id = int(vendor_id)
        self.product_id = product_id
        self.serial_number = serial_number
        self.interface = int(interface)
        pid = f"{product_id:04x}" if product_id is not None else "*"
        self.address = f"usb:{self.vendor_id:04x}:{pid}"
        self._find = find
        self._dispose = dispose
        self._dev: Any = None
        self._ep_in: int | None = None
        self._ep_out: int | None = None
        self._packet = 64
        self._reattach = False

    def _error(self, exc: BaseException, action: str) -> DeviceError:
        return as_device_error(exc, device=f"usb {self.address}", action=action,
                               vendor_id=self.vendor_id, product_id=self.product_id,
                               subsystem="usb")

    def open(self) -> None:
        """Find the device, detach a kernel driver from the interface, locate the endpoints."""
        if self._dev is not None:
            return
        find = self._find
        if find is None:
            try:
                import usb.backend.libusb1
                import usb.core
            except ImportError as exc:
                raise DeviceError(f"pyusb is not installed ({exc}); pip install pyusb",
                                  device=f"usb {self.address}") from None
            if usb.backend.libusb1.get_backend() is None:
                raise DeviceError("pyusb cannot load libusb-1.0 (install it: apt-get install "
                                  "libusb-1.0-0), or use the serial transport",
                                  device=f"usb {self.address}")
            find = usb.core.find
        match: dict[str, Any] = {"idVendor": self.vendor_id}
        if self.product_id is not None:
            match["idProduct"] = self.product_id
        if self.serial_number is not None:
            wanted = self.serial_number
            match["custom_match"] = lambda d: getattr(d, "serial_number", None) == wanted
        try:
            dev = find(**match)
        except Exception as exc:  # noqa: BLE001
            raise self._error(exc, "open") from None
        if dev is None:
            raise DeviceError("no such USB device is connected; check the cable and "
                              "`impep devices`", code=errno.ENODEV, device=f"usb {self.address}")
        try:
            try:
                if dev.is_kernel_driver_active(self.interface):
                    dev.detach_kernel_driver(self.interface)
                    self._reattach = True
            except NotImplementedError:  # platforms without kernel drivers to detach
                pass
            try:
                cfg = dev.get_active_configuration()
            except Exception:  # noqa: BLE001 - not configured yet
                dev.set_configuration()
                cfg = dev.get_active_configuration()
            intf = cfg[(self.interface, 0)]
            for ep in intf:
                is_bulk = (ep.bmAttributes & 0x03) == 0x02
                if not is_bulk:
                    continue
                if ep.bEndpointAddress & 0x80 and self._ep_in is None:
                    self._ep_in = ep.bEndpointAddress
                    self._packet = int(ep.wMaxPacketSize)
                elif not ep.bEndpointAddress & 0x80 and self._ep_out is None:
                    self._ep_out = ep.bEndpointAddress
        except DeviceError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise self._error(exc, "open") from None
        if self._ep_in is None or self._ep_out is None:
            raise DeviceError(f"interface {self.interface} has no bulk IN and OUT endpoints; "
                              "is this the right device?", device=f"usb {self.address}")
        self._dev = dev

    def close(self) -> None:
        """Release the interface (and give it back to the kernel driver); safe twice."""
        dev, self._dev = self._dev, None
        self._ep_in = self._ep_out = None
        if dev is None:
            return
        try:
            if self._dispose is not None:
                self._dispose(dev)
            else:
                import usb.util

                usb.util.dispose_resources(dev)
            if self._reattach:
                dev.attach_kernel_driver(self.interface)
        except Exception:  # noqa: BLE001 - a vanished device cannot be released
            pass
        self._reattach = False

    def _require(self) -> Any:
        if self._dev is None:
            raise DeviceError("the USB device is not open; call open() first",
                              device=f"usb {self.address}")
        return self._dev

    def read(self, max_bytes: int, timeout: float) -> bytes:
        """Bytes from the bulk IN endpoint within ``timeout`` seconds."""
        dev = self._require()
        size = max(self._packet, (int(max_bytes) // self._packet) * self._packet)
        timeout_ms = max(_USB_POLL_MS, int(round(float(timeout) * 1000)))
        try:
            return bytes(dev.read(self._ep_in, size, timeout=timeout_ms))
        except Exception as exc:  # noqa: BLE001
            if _is_usb_timeout(exc):
                return b""
            raise self._error(exc, "read") from None

    def write(self, data: bytes, timeout: float) -> None:
        """Write to the bulk OUT endpoint; an incomplete write is an error."""
        dev = self._require()
        timeout_ms = max(_USB_POLL_MS, int(round(float(timeout) * 1000)))
        try:
            written = dev.write(self._ep_out, bytes(data), timeout=timeout_ms)
        except Exception as exc:  # noqa: BLE001
            raise self._error(exc, "write") from None
        if written != len(data):
            raise DeviceError(f"write sent {written} of {len(data)} bytes",
                              code=errno.EIO, device=f"usb {self.address}")


def _is_usb_timeout(exc: BaseException) -> bool:
    return (type(exc).__name__ == "USBTimeoutError"
            or getattr(exc, "backend_error_code", None) == -7
            or getattr(exc, "errno", None) == errno.ETIMEDOUT)
