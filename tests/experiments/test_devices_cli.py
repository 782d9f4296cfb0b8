"""``impep devices`` (table, JSON, udev rules) and ``impep doctor`` reusing discovery."""

from __future__ import annotations

import json

from impep.experiments import cli
from impep.hardware.backends import DRIVERS


def test_devices_table_lists_every_driver_and_its_backend(capsys):
    assert cli.main(["devices"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("Connected devices")
    for spec in DRIVERS:
        assert spec.name in out and f"[{spec.backend}]" in out
    # this machine has no PortAudio: the audio driver is marked and says why
    audio = next(line for line in out.splitlines() if "sounddevice" in line)
    assert audio.lstrip().startswith(("--", "OK"))
    if audio.lstrip().startswith("--"):
        assert "PortAudio" in audio


def test_devices_json(capsys):
    assert cli.main(["devices", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert {d["driver"] for d in data["drivers"]} == {d.name for d in DRIVERS}
    assert isinstance(data["devices"], list) and isinstance(data["problems"], list)
    assert all({"name", "ok", "detail"} <= set(b) for b in data["backends"])


def test_devices_prints_a_udev_rule(capsys):
    assert cli.main(["devices", "--udev", "2639:0013"]) == 0
    out = capsys.readouterr().out
    assert 'SUBSYSTEM=="usb", ATTR{idVendor}=="2639", ATTR{idProduct}=="0013"' in out
    assert "udevadm control --reload-rules" in out
    assert cli.main(["devices", "--udev", "046d:c31c:hidraw"]) == 0
    assert 'KERNEL=="hidraw*", ATTRS{idVendor}=="046d"' in capsys.readouterr().out


def test_bad_udev_argument_is_a_one_line_error(capsys):
    assert cli.main(["devices", "--udev", "xyz"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--udev wants VID:PID" in err
    assert cli.main(["devices", "--udev", "2639:0013:bluetooth"]) == 2
    assert "subsystem must be one of" in capsys.readouterr().err


def test_doctor_reports_drivers_and_devices(capsys):
    status = cli.main(["doctor"])
    out = capsys.readouterr().out
    assert status in (0, 1)
    for spec in DRIVERS:
        assert f"driver {spec.name}" in out
    devices = next(line for line in out.splitlines() if "  devices  " in line)
    assert "connected" in devices and "impep devices" in devices
