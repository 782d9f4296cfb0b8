"""A private PulseAudio server with a null sink, for the tests of the real audio path.

The audio drivers (:mod:`impep.hardware.audio_input`, :mod:`impep.experiments.presentation.audio`)
are tested unchanged through PortAudio (``sounddevice``) against a real audio server instead of
a fake of PortAudio: :func:`start_pulse_server` starts ``pulseaudio`` in a temporary folder
(its own runtime, state and configuration folders, a native-protocol socket inside it, no
D-Bus, no autospawn) with one null sink, ``impep_null`` (float32, 48 kHz, stereo: samples go
through bit-exact at unit volume), which is the default sink; its monitor is the default
source. PortAudio reaches it through ALSA's ``pulse`` device (libasound2-plugins), so what a
test plays into the sink is what it records from the monitor.

PortAudio lists its devices once, when it is initialised (``sounddevice`` does it on import),
and the ``pulse`` device is listed only while a server answers: :func:`portaudio_through`
therefore sets ``PULSE_SERVER`` (and a client configuration without autospawn) in this
process's environment and re-initialises PortAudio (``sounddevice._terminate()`` then
``_initialize()``, the way sounddevice documents to refresh the device list), and restores
both afterwards. Subprocesses get :attr:`PulseServer.client_env` instead.

The server is stopped by its process id (SIGTERM, then SIGKILL), never by name, and gets
SIGTERM if the test process dies first (``PR_SET_PDEATHSIG``). Where
``pulseaudio``, PortAudio or ALSA's pulse plugin is missing, or the server does not start,
:class:`PulseUnavailable` says why (the fixtures turn it into a skip; ``make test`` installs
``pulseaudio``, ``libasound2-plugins`` and ``libportaudio2``).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

__all__ = ["PulseServer", "PulseUnavailable", "portaudio_through", "pulse_session",
           "serve", "start_pulse_server"]

SINK = "impep_null"
RATE_HZ = 48000
INSTALL_HINT = "`make system-deps` installs pulseaudio, libasound2-plugins and libportaudio2"


class PulseUnavailable(RuntimeError):
    """The real audio path cannot be set up here (the message says why)."""


@dataclass
class PulseServer:
    """A running private PulseAudio server."""

    folder: Path
    socket: Path
    process: subprocess.Popen
    log: Path
    client_env: dict[str, str] = field(default_factory=dict)
    sink: str = SINK
    monitor: str = SINK + ".monitor"
    fs: float = float(RATE_HZ)
    device: int | None = None   # PortAudio's index of ALSA's ``pulse`` device, once known

    @property
    def pid(self) -> int:
        return self.process.pid

    def log_tail(self, n: int = 1500) -> str:
        try:
            return self.log.read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def stop(self) -> None:
        """Stop the server by its process id."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(10)
        shutil.rmtree(self.folder, ignore_errors=True)


def _answers(path: Path) -> bool:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(1.0)
        try:
            s.connect(str(path))
        except OSError:
            return False
    return True


def _die_with_parent() -> None:  # in the child, before exec: SIGTERM when pytest dies
    try:
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def start_pulse_server(*, timeout: float = 30.0) -> PulseServer:
    """Start a private ``pulseaudio`` with the null sink; return once its socket answers.

    Raises
    ------
    PulseUnavailable
        When ``pulseaudio`` is not installed or does not start within ``timeout`` seconds.
    """
    binary = shutil.which("pulseaudio")
    if binary is None:
        raise PulseUnavailable(f"pulseaudio is not installed ({INSTALL_HINT})")
    # a short path: a unix socket's path is limited to 107 bytes
    folder = Path(tempfile.mkdtemp(prefix="impep-pulse-", dir="/tmp"))
    runtime, home, config, state = (folder / n for n in ("runtime", "home", "config", "state"))
    for path in (runtime, home, config / "pulse", state):
        path.mkdir(parents=True, mode=0o700)
    sock = folder / "native"
    (config / "pulse" / "daemon.conf").write_text(
        "default-sample-format = float32le\n"
        f"default-sample-rate = {RATE_HZ}\n"
        f"alternate-sample-rate = {RATE_HZ}\n"
        "avoid-resampling = yes\n"
        "flat-volumes = no\n")
    client_conf = folder / "client.conf"
    client_conf.write_text("autospawn = no\n")
    script = folder / "impep.pa"
    script.write_text(
        f"load-module module-null-sink sink_name={SINK} format=float32le rate={RATE_HZ} "
        "channels=2 channel_map=front-left,front-right "
        "sink_properties=device.description=impep-null-sink\n"
        f"load-module module-native-protocol-unix auth-anonymous=1 socket={sock}\n"
        f"set-default-sink {SINK}\n"
        f"set-default-source {SINK}.monitor\n")
    env = {**os.environ, "HOME": str(home), "XDG_CONFIG_HOME": str(config),
           "XDG_RUNTIME_DIR": str(runtime), "PULSE_RUNTIME_PATH": str(runtime),
           "PULSE_STATE_PATH": str(state), "PULSE_CLIENTCONFIG": str(client_conf),
           "DBUS_SESSION_BUS_ADDRESS": "disabled:", "DBUS_SYSTEM_BUS_ADDRESS": "disabled:"}
    env.pop("PULSE_SERVER", None)
    log = folder / "pulseaudio.log"
    command = [binary, "-n", "--daemonize=no", "--system=false", "--exit-idle-time=-1",
               "--disallow-exit", "--use-pid-file=no", "--realtime=no", "--high-priority=no",
               "--log-target=stderr", "-F", str(script)]
    with open(log, "wb") as out:
        process = subprocess.Popen(command, env=env, stdin=subprocess.DEVNULL, stdout=out,
                                   stderr=subprocess.STDOUT, start_new_session=True,
                                   preexec_fn=_die_with_parent)
    server = PulseServer(folder, sock, process, log, client_env={
        "PULSE_SERVER": f"unix:{sock}", "PULSE_CLIENTCONFIG": str(client_conf)})
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if process.poll() is not None:
            tail = server.log_tail()
            server.stop()
            raise PulseUnavailable(f"pulseaudio exited ({process.returncode}) at start: {tail}")
        if sock.exists() and _answers(sock):
            return server
        time.sleep(0.05)
    tail = server.log_tail()
    server.stop()
    raise PulseUnavailable(f"pulseaudio did not open {sock} within {timeout:g} s: {tail}")


@contextlib.contextmanager
def portaudio_through(server: PulseServer) -> Iterator[int]:
    """Point this process's PortAudio at ``server``; yield the ``pulse`` device's index.

    Raises
    ------
    PulseUnavailable
        When PortAudio cannot be loaded or has no ``pulse`` device (ALSA's PulseAudio plugin
        missing).
    """
    try:
        import sounddevice as sd
    except OSError as exc:  # libportaudio2 missing
        raise PulseUnavailable(f"PortAudio cannot be loaded ({exc}; {INSTALL_HINT})") from None
    saved = {k: os.environ.get(k) for k in server.client_env}
    os.environ.update(server.client_env)
    try:
        sd._terminate()
        sd._initialize()  # PortAudio lists the devices again, now with the server answering
        names = [d["name"] for d in sd.query_devices()]
        if "pulse" not in names:
            raise PulseUnavailable(
                "PortAudio has no 'pulse' device: ALSA's PulseAudio plugin is missing "
                f"(apt-get install libasound2-plugins); its devices: {names}")
        server.device = names.index("pulse")
        yield server.device
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        with contextlib.suppress(Exception):
            sd._terminate()
            sd._initialize()


@contextlib.contextmanager
def pulse_session() -> Iterator[PulseServer]:
    """A started server with this process's PortAudio pointed at it; stopped at the end.

    Raises
    ------
    PulseUnavailable
        As :func:`start_pulse_server` and :func:`portaudio_through`.
    """
    server = start_pulse_server()
    try:
        with portaudio_through(server):
            yield server
    finally:
        server.stop()


def serve() -> Iterator[PulseServer]:
    """The body of the ``pulse_audio`` fixtures: :func:`pulse_session`, or a skip that says
    why it cannot be set up."""
    try:
        session = pulse_session()
        server = session.__enter__()
    except PulseUnavailable as exc:
        pytest.skip(str(exc))
    try:
        yield server
    finally:
        session.__exit__(None, None, None)

