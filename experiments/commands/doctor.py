"""``impep doctor``: what this installation has and what it can drive.

One line per check, ``OK`` or ``--`` with the reason: Python, each required package, the JAX
backend and its devices, the OpenCV build, which hardware back ends and drivers load, and the
connected devices an impep driver would take (the listing of ``impep devices``). Exits 0 when
every required package imports (missing hardware back ends are normal on a workstation), 1
otherwise.
"""

from __future__ import annotations

import argparse
import importlib
import platform
import sys
import warnings
from dataclasses import dataclass

from impep import LOCK_FILE, environment, lock_mismatches, locked_versions, version

__all__ = ["Check", "lock_check", "portaudio_devices", "run_checks", "register"]

# (import name, distribution name) of what impep needs to run.
_REQUIRED = (
    ("numpy", "numpy"),
    ("scipy", "scipy"),
    ("pandas", "pandas"),
    ("statsmodels", "statsmodels"),
    ("pingouin", "pingouin"),
    ("emcee", "emcee"),
    ("arviz", "arviz"),
    ("jax", "jax"),
    ("cv2", "opencv-python-headless"),
    ("pydantic", "pydantic"),
    ("rich", "rich"),
    ("matplotlib", "matplotlib"),
    ("rerun", "rerun-sdk"),
    ("sofar", "sofar"),
    ("distributed", "distributed"),
)


@dataclass(frozen=True)
class Check:
    """One line of the doctor's report."""

    name: str
    ok: bool
    detail: str
    required: bool = True


def _package(module: str, dist: str) -> Check:
    from importlib.metadata import PackageNotFoundError, version

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. ArviZ's refactor notice on import
            importlib.import_module(module)
    except Exception as exc:  # noqa: BLE001 - the reason is the report
        return Check(dist, False, f"cannot import {module}: {exc}")
    try:
        return Check(dist, True, version(dist))
    except PackageNotFoundError:
        return Check(dist, True, "imported (version unknown)")


def _jax() -> Check:
    try:
        import jax
        import jax.numpy as jnp

        value = float(jax.jit(lambda x: (x * x).sum())(jnp.arange(4.0)))
        devices = ", ".join(str(d) for d in jax.devices())
        ok = value == 14.0
        return Check("jax backend", ok, f"{jax.default_backend()} ({devices}); jit "
                     + ("works" if ok else f"gave {value}, expected 14"))
    except Exception as exc:  # noqa: BLE001
        return Check("jax backend", False, str(exc))


def _opencv() -> Check:
    try:
        import os

        import cv2

        cascade = os.path.join(cv2.data.haarcascades, "haarcascade_frontalface_default.xml")
        if not os.path.exists(cascade):
            return Check("opencv build", False,
                         f"OpenCV {cv2.__version__} lacks the Haar cascades (face saliency); "
                         "install opencv-python-headless>=4.10,<5")
        threads = cv2.getNumThreads()
        return Check("opencv build", True,
                     f"OpenCV {cv2.__version__}, {threads} threads, Haar cascades present")
    except Exception as exc:  # noqa: BLE001
        return Check("opencv build", False, str(exc))


# Where Debian's ALSA looks for its plugins (the ``pulse`` PCM of libasound2-plugins).
_ALSA_PLUGIN_GLOBS = ("/usr/lib/*/alsa-lib/libasound_module_pcm_pulse.so",
                      "/usr/lib/alsa-lib/libasound_module_pcm_pulse.so",
                      "/usr/lib64/alsa-lib/libasound_module_pcm_pulse.so")


def portaudio_devices(sd_module=None, *, plugin_globs=_ALSA_PLUGIN_GLOBS,
                      which=None) -> Check:
    """Whether PortAudio has a stereo output and input; where not, the packages that give one.

    PortAudio loading is the ``portaudio`` back end's line; this one says whether it has
    anything to play to and record from. With no sound card and no sound server, it names what
    gives PortAudio a device on Debian: ``pulseaudio`` (the server; a null sink needs no
    hardware) and ``libasound2-plugins`` (ALSA's ``pulse`` device, through which PortAudio
    reaches it); with the library itself missing, ``libportaudio2``.
    """
    import glob
    import shutil

    which = which or shutil.which
    name = "portaudio devices"
    try:
        if sd_module is None:
            import sounddevice as sd_module
        devices = list(sd_module.query_devices())
    except OSError as exc:  # sounddevice raises OSError when libportaudio is missing
        return Check(name, False, f"PortAudio cannot be loaded ({exc}); install it: "
                     "apt-get install libportaudio2", required=False)
    except Exception as exc:  # noqa: BLE001 - the reason is the report
        return Check(name, False, f"cannot list the PortAudio devices: {exc}", required=False)
    outputs = [d["name"] for d in devices if d.get("max_output_channels", 0) >= 2]
    inputs = [d["name"] for d in devices if d.get("max_input_channels", 0) >= 2]
    detail = (f"{len(outputs)} stereo output(s){': ' + ', '.join(outputs[:4]) if outputs else ''}"
              f"; {len(inputs)} stereo input(s)"
              f"{': ' + ', '.join(inputs[:4]) if inputs else ''}")
    if outputs and inputs:
        return Check(name, True, detail, required=False)
    missing = []
    if which("pulseaudio") is None and which("pipewire-pulse") is None:
        missing.append("pulseaudio (a sound server)")
    if not any(glob.glob(pattern) for pattern in plugin_globs):
        missing.append("libasound2-plugins (ALSA's pulse device)")
    hint = (f"install {' and '.join(missing)}: apt-get install "
            + " ".join(m.split()[0] for m in missing)) if missing else (
        "no sound card and no sound server running (start pulseaudio, or plug in the "
        "audio interface)")
    return Check(name, False, f"{detail}; {hint}", required=False)


def run_checks() -> list[Check]:
    """All checks of the report, in the order printed."""
    from impep.hardware.discovery import discover

    checks = [Check("python", sys.version_info >= (3, 11),
                    f"{platform.python_version()} ({sys.executable})")]
    checks += [_package(module, dist) for module, dist in _REQUIRED]
    checks += [_jax(), _opencv()]
    report = discover()  # the same listing as `impep devices`
    for status in report.backends:
        checks.append(Check(f"backend {status.name}", status.ok,
                            f"{status.detail} [{status.serves}]", required=False))
    checks.append(portaudio_devices())
    for driver in report.drivers:
        checks.append(Check(f"driver {driver.driver}", driver.ok,
                            f"{driver.kind} via {driver.backend}", required=False))
    matched = ", ".join(f"{d.match.driver} at {d.address}" for d in report.matched)
    checks.append(Check("devices", bool(report.matched),
                        f"{len(report.devices)} connected, {len(report.matched)} with an impep "
                        f"driver{': ' + matched if matched else ''} (details: impep devices)",
                        required=False))
    return checks


def lock_check() -> Check:
    """Whether the installed versions are those of the lock (``constraints.txt``)."""
    pins = locked_versions()
    if not pins:
        return Check("lock", False, f"no {LOCK_FILE} shipped with this installation",
                     required=False)
    off = lock_mismatches()
    detail = f"{len(pins) - len(off)} of {len(pins)} pinned versions installed"
    if off:
        shown = ", ".join(f"{name} {installed} (locked {locked})"
                          for name, locked, installed in off[:8])
        detail += f"; differs: {shown}{' ...' if len(off) > 8 else ''} (`make` reinstalls)"
    return Check("lock", not off, detail, required=False)


def _run(args: argparse.Namespace) -> int:
    print(f"impep {version()}")
    env = environment()
    print("environment: " + ", ".join(f"{name} {value}" for name, value in env.items()))
    checks = run_checks() + [lock_check()]
    width = max(len(c.name) for c in checks)
    for check in checks:
        mark = "OK" if check.ok else "--"
        print(f"{mark}  {check.name:<{width}}  {check.detail}")
    failed = [c.name for c in checks if c.required and not c.ok]
    if failed:
        print(f"missing or broken: {', '.join(failed)}; reinstall with `make test` or "
              "`pip install -e .`", file=sys.stderr)
        return 1
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``impep doctor``."""
    parser = subparsers.add_parser("doctor", help="check this installation and its back ends",
                                   description=__doc__)
    parser.set_defaults(func=_run)
