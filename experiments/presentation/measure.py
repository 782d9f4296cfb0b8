"""Timing measurements of the two presentation backends on this machine (``impep bench``).

``python -m experiments.presentation.measure window|browser [--seconds S] [--keys N]`` prints
one JSON object:

``window``
    A full-screen :class:`~impep.experiments.presentation.window.Screen` on the display preset
    (``thesis-crt``: 125 Hz) flips a 31-frame aperture-grating cycle, each frame held 4
    refreshes, for ``--seconds``; meanwhile ``--keys`` key presses are injected through the
    XTest extension (``XTestFakeKeyEvent`` on a connection of its own, as xdotool does, but
    without a process start per key, so that the injection time is known to a fraction of a
    millisecond). Reported: the refresh-interval mean, SD and maximum, the dropped frames
    (> 1.5 periods), the pacing (vsync, or software under Xvfb), and the key-timestamp error:
    the key-down time the backend recorded minus the midpoint of the monotonic-clock bracket
    around the injection (with the bracket's half-width, the measurement's own uncertainty).
    Without a ``DISPLAY`` it starts a private Xvfb.
``browser``
    Debian's chromium, headless, driven by Playwright, opens the session page of
    :class:`~impep.experiments.presentation.browser.SessionServer`; the page's calibration step logs
    ``requestAnimationFrame`` for ``--seconds``; then ``--keys`` key presses are dispatched and
    the ``event.timeStamp`` the page receives is compared with the ``performance.now()``
    bracket around each dispatch.

Both report ``{"skipped": reason}`` when the tools (Xvfb/xdotool, chromium/Playwright) are not
installed. The numbers of a shared, busy machine are indicative only.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["measure_window", "measure_browser", "main"]

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]


def _summary(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "max_abs": None, "sd": None}
    array = np.asarray(values, dtype=float)
    return {"median": float(np.median(array)), "max_abs": float(np.max(np.abs(array))),
            "sd": float(np.std(array, ddof=1)) if array.size > 1 else 0.0}


def _frame_summary(times: np.ndarray, period: float) -> dict[str, Any]:
    from impep.experiments.presentation.timing import frame_statistics

    stats = frame_statistics(times, period)
    return {"frame_interval_mean_ms": stats.mean_s * 1e3, "frame_interval_sd_ms": stats.sd_s * 1e3,
            "frame_interval_max_ms": stats.max_s * 1e3, "dropped_frames": stats.dropped,
            "n_intervals": stats.n_intervals, "nominal_period_ms": period * 1e3}


def _xvfb() -> tuple[subprocess.Popen | None, str]:
    for number in range(140, 200):
        if not Path(f"/tmp/.X11-unix/X{number}").exists() and \
                not Path(f"/tmp/.X{number}-lock").exists():
            break
    name = f":{number}"
    process = subprocess.Popen(["Xvfb", name, "-screen", "0", "1024x768x24", "-nolisten", "tcp"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    end = time.monotonic() + 20
    while time.monotonic() < end and not Path(f"/tmp/.X11-unix/X{number}").exists():
        time.sleep(0.05)
    return process, name


def measure_window(seconds: float = 3.0, keys: int = 10,
                   preset: str = "thesis-crt") -> dict[str, Any]:
    """The window backend's refresh intervals and key-timestamp error (module docstring)."""
    from impep.experiments.presentation.window import Screen, WindowOptions
    from impep.stimuli.display import Display
    from impep.stimuli.gratings import ApertureArrayParams, aperture_array

    if shutil.which("xdotool") is None or (not os.environ.get("DISPLAY")
                                           and shutil.which("Xvfb") is None):
        return {"skipped": "xdotool and an X display (or Xvfb) are needed"}
    server = None
    if not os.environ.get("DISPLAY"):
        server, name = _xvfb()
        os.environ["DISPLAY"] = name
    try:
        display = Display.preset(preset)
        stamps: list[tuple[float, str, bool]] = []
        screen = Screen(display, WindowOptions(), lambda t, k, d: stamps.append((t, k, d)),
                        lambda t, f: None)
        try:
            calibration = screen.calibrate(60, 1.0 / display.refresh_hz)
            movie = aperture_array(display, ApertureArrayParams(duration_s=seconds))
            textures = [screen.texture(movie.frame(k, "grey")) for k in range(31)]
            injected: list[tuple[float, float]] = []

            press = _xtest(os.environ["DISPLAY"])

            def inject() -> None:
                time.sleep(0.3)
                gap = max(0.05, (seconds - 0.6) / max(keys, 1))
                for _ in range(keys):
                    for down in (True, False):
                        before = time.monotonic()
                        press("q", down)
                        after = time.monotonic()
                        if down:
                            injected.append((before, after))
                        time.sleep(gap / 2)

            thread = threading.Thread(target=inject, daemon=True)
            period = 1.0 / display.refresh_hz
            n = round(seconds * display.refresh_hz)
            flips = []
            thread.start()
            r = 0
            onset = None
            while r < n:
                screen.show(textures[(r // 4) % 31])
                t = screen.flip()
                onset = t if onset is None else onset
                flips.append(t)
                screen.poll()
                r = max(r, round((t - onset) / period)) + 1
            thread.join(30)
            for _ in range(10):
                screen.poll()
                time.sleep(0.02)
        finally:
            screen.close()
        downs = [t for t, k, d in stamps if k == "q" and d]
        errors, widths = [], []
        for (before, after), t in zip(injected, _first_after(downs, injected), strict=False):
            if t is not None:
                errors.append((t - (before + after) / 2) * 1e3)
                widths.append((after - before) / 2 * 1e3)
        return {"backend": "window", "display": preset, "renderer": screen.renderer,
                "pacing": calibration["pacing"], "key_clock": screen.key_clock,
                **_frame_summary(np.asarray(flips), period),
                "key_error_ms": _summary(errors), "key_bracket_halfwidth_ms": _summary(widths),
                "keys_matched": len(errors), "keys_injected": len(injected)}
    finally:
        if server is not None:
            server.terminate()
            server.wait(10)


def _xtest(display: str):
    """``press(key, down)`` through XTest (libXtst), or through xdotool when it is missing."""
    import ctypes
    import ctypes.util

    x11, xtst = ctypes.util.find_library("X11"), ctypes.util.find_library("Xtst")
    if x11 is None or xtst is None:
        def by_xdotool(key: str, down: bool) -> None:
            subprocess.run(["xdotool", "keydown" if down else "keyup", key], check=True,
                           timeout=10)

        return by_xdotool
    lib, ext = ctypes.CDLL(x11), ctypes.CDLL(xtst)
    lib.XOpenDisplay.restype = ctypes.c_void_p
    lib.XOpenDisplay.argtypes = [ctypes.c_char_p]
    lib.XStringToKeysym.restype = ctypes.c_ulong
    lib.XStringToKeysym.argtypes = [ctypes.c_char_p]
    lib.XKeysymToKeycode.restype = ctypes.c_ubyte
    lib.XKeysymToKeycode.argtypes = [ctypes.c_void_p, ctypes.c_ulong]
    lib.XSync.argtypes = [ctypes.c_void_p, ctypes.c_int]
    ext.XTestFakeKeyEvent.argtypes = [ctypes.c_void_p, ctypes.c_uint, ctypes.c_int,
                                      ctypes.c_ulong]
    handle = lib.XOpenDisplay(display.encode())

    def by_xtest(key: str, down: bool) -> None:
        code = lib.XKeysymToKeycode(handle, lib.XStringToKeysym(key.encode()))
        ext.XTestFakeKeyEvent(handle, code, int(down), 0)
        lib.XSync(handle, 0)

    return by_xtest


def _first_after(times: list[float], brackets: list[tuple[float, float]]) -> list[float | None]:
    """For each bracket, the first recorded time after its start (minus a millisecond of
    clock resolution), each used once."""
    out, used = [], set()
    for before, _after in brackets:
        match = next((i for i, t in enumerate(times) if i not in used and t >= before - 0.002),
                     None)
        out.append(None if match is None else times[match])
        if match is not None:
            used.add(match)
    return out


def measure_browser(seconds: float = 3.0, keys: int = 10) -> dict[str, Any]:
    """The browser page's rAF intervals and key-timestamp error (module docstring)."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return {"skipped": "playwright is not installed (pip install -e .[dev])"}
    if not Path(CHROMIUM).exists():
        return {"skipped": f"{CHROMIUM} is not installed (make system-deps)"}
    from impep.experiments.presentation.browser import SessionServer

    server = SessionServer()
    try:
        with sync_playwright() as playwright, tempfile.TemporaryDirectory() as profile:
            context = playwright.chromium.launch_persistent_context(
                profile, executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS,
                viewport={"width": 1024, "height": 768})
            try:
                page = context.pages[0] if context.pages else context.new_page()
                page.goto(server.url)
                seq = server.publish({"kind": "calibrate", "n_frames": int(seconds * 60),
                                      "width": 1024, "height": 768})
                result = server.wait_result(seq, 60.0)
                raf = np.asarray(result["raf_ms"], dtype=float) / 1000.0
                period = float(np.median(np.diff(raf)))
                server.publish({"kind": "text", "text": "measuring keys", "key": "space"})
                page.evaluate("window.__stamps = []; document.addEventListener('keydown', "
                              "e => window.__stamps.push(e.timeStamp), true)")
                brackets = []
                for _ in range(keys):
                    before = page.evaluate("performance.now()")
                    page.keyboard.down("q")
                    after = page.evaluate("performance.now()")
                    page.keyboard.up("q")
                    brackets.append((before, after))
                    time.sleep(0.05)
                stamps = page.evaluate("window.__stamps")
                user_agent = result.get("user_agent")
            finally:
                context.close()
    finally:
        server.close()
    errors = [t - (a + b) / 2 for (a, b), t in zip(brackets, stamps, strict=False)]
    widths = [(b - a) / 2 for a, b in brackets]
    return {"backend": "browser", "user_agent": user_agent,
            **_frame_summary(raf, period), "refresh_hz": 1.0 / period,
            "key_error_ms": _summary(errors), "key_bracket_halfwidth_ms": _summary(widths),
            "keys_matched": len(errors), "keys_injected": len(brackets)}


def main(argv: list[str] | None = None) -> int:
    """Command line (module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("backend", choices=("window", "browser"))
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--keys", type=int, default=10)
    args = parser.parse_args(argv)
    if args.backend == "window":
        result = measure_window(args.seconds, args.keys)
    else:
        result = measure_browser(args.seconds, args.keys)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
