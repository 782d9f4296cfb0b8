"""Fixtures of the presentation tests: a virtual X server (Xvfb), X11 focus control, short
protocols written to a temporary folder."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from impep.experiments.data import read_journal

SHORT_PROTOCOL = """\
schema_version = 1
name = "{name}"
task = "{task}"
title = "A short aperture-grating protocol for presentation tests"
seed = 5
[timing]
fixation_s = {fixation_s}
stimulus_s = {stimulus_s}
[design]
runs = 1
[factors.orientation]
levels = ["-45/+45"]
[factors.visual_direction]
levels = ["left", "right"]
[response]
report = "visual_coherence"
meaning_a = "coherent"
meaning_b = "incoherent"
[instructions]
text = "Hold Q for coherent motion, P for incoherent motion."
[stimulus]
display = "{display}"
[stimulus.visual]
generator = "aperture_array"
exact_timing = {exact}
[stimulus.visual.params]
fps = 31.25
cycle_frames = 31
{extra}
"""


def write_protocol(folder: Path, *, name: str = "short-test", display: str = "crt-62.5hz",
                   fixation_s: float = 0.5, stimulus_s: float = 4.0, exact: bool = True,
                   extra: str = "") -> Path:
    """A two-trial protocol (left, right) written to ``folder``."""
    path = folder / f"{name}.toml"
    path.write_text(SHORT_PROTOCOL.format(name=name, task=name.replace("-", ""),
                                          display=display, fixation_s=fixation_s,
                                          stimulus_s=stimulus_s, exact=str(exact).lower(),
                                          extra=extra))
    return path


def journal_records(path: Path) -> list[dict]:
    """The complete lines of a session journal."""
    return read_journal(path)[0]


def wait_for(predicate, timeout: float, what: str, poll: float = 0.05):
    """Poll ``predicate`` until it returns a true value; fail after ``timeout`` s."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


class X11:
    """What a test needs of an X display: keys through xdotool, focus through Xlib."""

    def __init__(self, name: str):
        self.name = name
        self.env = {**os.environ, "DISPLAY": name}
        library = ctypes.util.find_library("X11") or "libX11.so.6"
        self._x = ctypes.CDLL(library)
        self._x.XOpenDisplay.restype = ctypes.c_void_p
        self._x.XOpenDisplay.argtypes = [ctypes.c_char_p]
        self._x.XSetInputFocus.argtypes = [ctypes.c_void_p, ctypes.c_ulong, ctypes.c_int,
                                           ctypes.c_ulong]
        self._x.XFlush.argtypes = [ctypes.c_void_p]
        self._x.XSync.argtypes = [ctypes.c_void_p, ctypes.c_int]
        self._display = self._x.XOpenDisplay(name.encode())
        if not self._display:
            raise RuntimeError(f"cannot open X display {name}")

    def xdotool(self, *args: str) -> tuple[float, float]:
        """Run xdotool; return the monotonic times just before and after it."""
        before = time.monotonic()
        subprocess.run(["xdotool", *args], env=self.env, check=True, timeout=10,
                       stdout=subprocess.PIPE)
        return before, time.monotonic()

    def window_id(self, name: str = "impep", timeout: float = 30.0) -> int:
        """The id of the first visible window called ``name``."""
        out = subprocess.run(["xdotool", "search", "--sync", "--onlyvisible", "--name", name],
                             env=self.env, capture_output=True, text=True, timeout=timeout)
        return int(out.stdout.split()[0])

    def focus(self, window: int) -> tuple[float, float]:
        """Give the keyboard focus to ``window`` (0: to nobody); monotonic bracket."""
        before = time.monotonic()
        self._x.XSetInputFocus(self._display, window, 2 if window else 0, 0)
        self._x.XSync(self._display, 0)
        return before, time.monotonic()


@pytest.fixture(scope="session")
def xvfb():
    """A private Xvfb display (1024x768, 24 bits) with xdotool, for the whole test session."""
    for tool in ("Xvfb", "xdotool"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} is not installed (`make system-deps` installs xvfb and "
                        "xdotool with apt-get)")
    for number in range(77, 140):
        if not Path(f"/tmp/.X11-unix/X{number}").exists() and \
                not Path(f"/tmp/.X{number}-lock").exists():
            break
    name = f":{number}"
    process = subprocess.Popen(["Xvfb", name, "-screen", "0", "1024x768x24", "-nolisten", "tcp",
                                "-noreset"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        wait_for(lambda: Path(f"/tmp/.X11-unix/X{number}").exists() or process.poll() is not None,
                 20, "Xvfb to start")
        if process.poll() is not None:
            raise RuntimeError(f"Xvfb failed: {process.stderr.read().decode()[-500:]}")
        yield X11(name)
    finally:
        process.terminate()
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()


def impep_command(*args: str) -> list[str]:
    """The ``impep`` command line in this interpreter."""
    return [sys.executable, "-m", "impep.experiments.cli", *args]


@pytest.fixture(scope="session")
def helpers():
    """The helper functions of this folder's tests (test modules cannot import conftest)."""
    import types

    return types.SimpleNamespace(write_protocol=write_protocol, journal_records=journal_records,
                                 wait_for=wait_for, impep_command=impep_command)
