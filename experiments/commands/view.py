"""``impep view out.rrd``: open a rerun recording in the rerun viewer.

The file is first read back with rerun's own reader (so a truncated or foreign file is reported
rather than handed to the viewer), and what it holds is summarised. With a display (``DISPLAY``
or ``WAYLAND_DISPLAY`` on Linux; always on macOS and Windows) the native viewer shipped with
rerun-sdk is started as a separate process and the command returns at once; without one, the
command says how to open the file elsewhere. A missing or unreadable file exits with status 2.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from pathlib import Path

__all__ = ["has_display", "register", "viewer_executable"]


def has_display(environ=None, platform: str | None = None) -> bool:
    """Whether a native window can be opened here.

    Parameters
    ----------
    environ : mapping or None
        Environment variables (``os.environ`` if None).
    platform : str or None
        ``sys.platform`` if None.

    Examples
    --------
    >>> has_display({"DISPLAY": ":0"}, "linux"), has_display({}, "linux"), has_display({}, "darwin")
    (True, False, True)
    """
    environ = os.environ if environ is None else environ
    platform = sys.platform if platform is None else platform
    if platform.startswith(("darwin", "win")):
        return True
    return bool(environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY"))


def viewer_executable() -> str | None:
    """Path of the ``rerun`` viewer: next to this Python (the venv's bin), else on PATH."""
    here = Path(sys.executable).parent / ("rerun.exe" if os.name == "nt" else "rerun")
    if here.is_file():
        return str(here)
    return shutil.which("rerun")


def _run(args: argparse.Namespace) -> int:
    from impep.reports.rerun_log import read_recording

    summary = read_recording(args.recording)  # DataError (exit 2) if missing or unreadable
    print(summary.describe())
    viewer = viewer_executable()
    how = (f"open it with `{viewer or 'rerun'} {args.recording}` on a machine with a display, "
           f"or `{viewer or 'rerun'} --web-viewer {args.recording}` to serve it to a browser "
           f"(rerun-sdk {_rerun_version()} or newer)")
    if args.no_spawn:
        print(f"not starting the viewer (--no-spawn): {how}")
        return 0
    if not has_display():
        print(f"no display here (DISPLAY and WAYLAND_DISPLAY are unset): {how}")
        return 0
    if viewer is None:
        print(f"the rerun viewer executable was not found (install rerun-sdk): {how}")
        return 1
    process = subprocess.Popen([viewer, str(args.recording)], stdin=subprocess.DEVNULL,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True)
    print(f"started the rerun viewer (pid {process.pid}) on {args.recording}")
    return 0


def _rerun_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("rerun-sdk")
    except PackageNotFoundError:  # pragma: no cover - rerun-sdk is a dependency
        return "0.41"


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``impep view``."""
    parser = subparsers.add_parser("view", help="open a rerun recording (.rrd) in the viewer",
                                   description=__doc__)
    parser.add_argument("recording", type=Path, metavar="RECORDING.rrd",
                        help="the recording, e.g. from `impep simulate ... --rerun out.rrd`")
    parser.add_argument("--no-spawn", action="store_true",
                        help="only summarise the file; do not start the viewer")
    parser.set_defaults(func=_run)
