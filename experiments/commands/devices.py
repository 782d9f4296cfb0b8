"""``impep devices``: what is connected, which impep driver takes it, which back ends load.

Lists USB devices (sysfs on Linux, pyusb elsewhere), HID devices (hidapi), serial ports
(pyserial), ``/dev/video*`` nodes and PortAudio inputs; for each, the driver that would take it
(matched by USB vendor/product id, interface class or HID usage; see
:mod:`impep.hardware.discovery`); then every driver of :mod:`hardware` with the load status of its
back end. ``--json`` prints the same as JSON. ``--udev VID:PID[:SUBSYSTEM]`` prints the udev
rule that grants access to one device. Exits 0 (a missing device is not an error).
"""

from __future__ import annotations

import argparse

from impep.models.errors import ConfigError

__all__ = ["register"]


def _udev(spec: str) -> str:
    from impep.hardware.faults import RULES_FILE, udev_rule

    parts = spec.split(":")
    if len(parts) not in (2, 3):
        raise ConfigError(f"--udev wants VID:PID or VID:PID:SUBSYSTEM (hex ids), got {spec!r}")
    try:
        vid, pid = int(parts[0], 16), int(parts[1], 16)
    except ValueError:
        raise ConfigError(f"--udev ids must be hexadecimal, like 2639:0013, got {spec!r}") \
            from None
    subsystem = parts[2] if len(parts) == 3 else "usb"
    rule = udev_rule(vid, pid, subsystem=subsystem)
    return (f"# add to {RULES_FILE}, then: sudo udevadm control --reload-rules && "
            f"sudo udevadm trigger\n{rule}")


def _run(args: argparse.Namespace) -> int:
    if args.udev:
        print(_udev(args.udev))
        return 0
    from impep.hardware.discovery import discover, format_report

    report = discover()
    print(report.to_json() if args.json else format_report(report))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``impep devices``."""
    parser = subparsers.add_parser("devices", help="list connected devices and their drivers",
                                   description=__doc__)
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--udev", metavar="VID:PID[:SUBSYSTEM]",
                        help="print the udev rule for one device (subsystem usb, hidraw or tty)")
    parser.set_defaults(func=_run)
