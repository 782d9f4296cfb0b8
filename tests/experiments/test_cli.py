"""The CLI: version, help, exit statuses, one-line errors, and ``impep doctor``."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

import impep
from impep.experiments import cli
from impep.models.errors import ConfigError, DataError, DeviceError, ImpepError, ProtocolError


def _impep(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "impep.experiments.cli", *args],
                          capture_output=True, text=True, timeout=300)


def test_version_prints_the_installed_version():
    result = _impep("--version")
    assert result.returncode == 0
    assert result.stdout.strip() == f"impep {impep.version()}"
    assert impep.version() != "0+unknown"


def test_help_lists_commands_and_no_command_exits_2():
    result = _impep("--help")
    assert result.returncode == 0
    assert "doctor" in result.stdout and "bench" in result.stdout
    assert _impep().returncode == 2


def test_unknown_command_is_a_usage_error():
    result = _impep("no-such-command")
    assert result.returncode == 2
    assert "invalid choice" in result.stderr


@pytest.mark.parametrize("error", [ConfigError, ProtocolError, DeviceError, DataError])
def test_impep_errors_become_one_line_and_exit_2(monkeypatch, capsys, error):
    def failing(args):
        raise error("d_theta_deg must be > 0, got -1")

    original = cli.build_parser

    def parser_with_failing_command():
        parser = original()
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        sub.add_parser("explode").set_defaults(func=failing)
        return parser

    monkeypatch.setattr(cli, "build_parser", parser_with_failing_command)
    assert cli.main(["explode"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "impep explode: error: d_theta_deg must be > 0, got -1" in err
    assert "Traceback" not in err


def test_error_hierarchy():
    for error in (ConfigError, ProtocolError, DeviceError, DataError):
        assert issubclass(error, ImpepError)
    assert issubclass(ConfigError, ValueError) and issubclass(DeviceError, OSError)
    assert str(DeviceError("timeout", code=-7, device="usb 2-1")) == \
        "timeout (device usb 2-1, code -7)"
    assert str(DataError("bad row", path="a.tsv", line=3)) == "a.tsv:3: bad row"


def test_non_impep_exceptions_are_not_swallowed(monkeypatch):
    monkeypatch.setattr(cli, "build_parser", lambda: _parser_raising(RuntimeError("bug")))
    with pytest.raises(RuntimeError):
        cli.main(["boom"])


def _parser_raising(exc):
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    sub.add_parser("boom").set_defaults(func=lambda args: (_ for _ in ()).throw(exc))
    return parser


def test_doctor_reports_every_check_on_this_machine():
    result = _impep("doctor")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0].startswith("impep ")
    assert lines[1].startswith("environment: python ")  # the provenance every dataset records
    body = lines[2:]
    assert all(line[:2] in ("OK", "--") for line in body)
    names = " ".join(body)
    for needed in ("python", "numpy", "jax backend", "opencv build", "backend hidapi",
                   "backend pyusb/libusb", "backend portaudio"):
        assert needed in names
    jax_line = next(line for line in body if "jax backend" in line)
    assert jax_line.startswith("OK") and "jit works" in jax_line
    for line in body:
        if line.startswith("--"):
            assert len(line.split(None, 2)[-1]) > 10, f"no reason given: {line}"


def test_a_refused_path_is_one_line_and_exit_2(monkeypatch, capsys, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    monkeypatch.setattr(cli, "build_parser", lambda: _parser_raising(
        NotADirectoryError(20, "Not a directory", str(blocker / "out"))))
    assert cli.main(["boom"]) == 2
    err = capsys.readouterr().err
    assert err == f"impep boom: error: {blocker / 'out'}: Not a directory\n"


def test_an_escape_quit_is_a_stop_not_bad_input(monkeypatch, capsys):
    from impep.experiments.presentation.window import QuitRequested

    monkeypatch.setattr(cli, "build_parser", lambda: _parser_raising(
        QuitRequested("the experimenter quit with Escape; finished trials are saved")))
    assert cli.main(["boom"]) == 130
    assert capsys.readouterr().err.startswith("impep boom: stopped: the experimenter quit")
