"""The ``browser`` backend: the trials in a local web page, for any machine with a browser.

``impep run PROTOCOL --participant 01 --backend browser`` starts an HTTP server bound to
``127.0.0.1`` on a free port with a random per-session token and opens
``http://127.0.0.1:<port>/s/<token>/`` in the default browser (or prints it; the backend
option ``open_browser=false``). The server never listens on another interface, answers 403
to any request without the token (or with a ``Host`` header that is not the loopback address,
against DNS rebinding), and serves only the session's own assets: the page
(``static/index.html``, ``impep.js``, ``style.css``), the current step's frames and sound, and
its small JSON API.

The page (``static/impep.js``) runs the steps the runner hands the backend -- calibration,
instruction and rest screens, trials, the end screen -- one at a time:

* **frames** are the :mod:`impep.stimuli.gratings` frames rendered by Python, sent as lossless grey
  PNGs and drawn 1:1 into a canvas with smoothing off, so what is shown is the Python
  generator's grey level exactly (0 difference; the test reads the canvas back). A cycling
  stimulus (31 frames) is decoded before the trial starts; a longer one is streamed ahead;
* **timing** follows ``requestAnimationFrame``: the stimulus starts at the first rAF after the
  fixation period, each rAF shows the frame the frame schedule assigns to its refresh
  (:func:`impep.stimuli.display.frame_schedule` on the refresh rate measured at calibration; a late
  rAF skips the refreshes it missed), every rAF timestamp is logged, and intervals longer than
  1.5 refresh periods are dropped frames. Note that a rAF timestamp is the start of the frame
  whose drawing appears at the next vsync: the onset the page reports leads the photons by
  about one refresh (as in every browser-based toolkit);
* **sound** is decoded into an ``AudioBuffer`` and started with ``AudioBufferSourceNode.start``
  at the AudioContext time that ``getOutputTimestamp()`` maps to the predicted stimulus onset;
  the audio start offset reported is that time (re-mapped after the start) minus the visual
  onset. A context that cannot run (no audio device, autoplay refused) is reported and the
  trial goes on without sound;
* **keys** are ``keydown``/``keyup`` with ``event.timeStamp`` (the ``performance.now()``
  timeline), ``event.repeat`` marked; ``blur``/``visibilitychange`` release held keys
  (:class:`~impep.experiments.presentation.keys.KeyRecorder` builds the time line server-side, the
  same code as the window backend).

Escape has no special meaning in the page: the experimenter stops a session with Ctrl-C in the
terminal (finished trials are saved; ``--resume`` continues it).

Each finished trial is posted at once (kept in the page's ``localStorage`` until the server
acknowledges it, and re-posted after a reload); :meth:`BrowserBackend.present` returns it to
the runner, which writes it (fsync'ed, journal-committed) before it asks for the next trial.
A closed tab or a lost connection therefore loses no finished trial: reopening the same URL
re-runs the trial that was interrupted (logged in the journal as restarted), and if the whole
``impep`` process dies, ``impep run ... --resume`` continues the session.

One page owns the session: the first page to open the address holds it for as long as it is
open (its ``api/hold`` response stays open). A second page opened meanwhile (another tab,
another browser) is answered 409, shows "already open elsewhere" and records nothing; the
journal notes ``page-refused`` with its time, the page that holds the session and the trial
it was running. When the holding page goes (closed, reloaded, connection lost: journalled as
``page-closed``), the next page to open the address takes the session over. Whatever a page
posts is checked first (:mod:`~impep.experiments.presentation.page_results`): a malformed
result is answered 400 with one line and changes nothing, and a connection that ends
mid-request costs one log line, never a traceback.

Options (``--backend-option NAME=VALUE``): ``open_browser`` (true), ``port`` (0: a free
port), ``disconnect_timeout_s`` (600: how long a step waits for a page before the session is
interrupted, resumable), ``allow_inexact_timing`` (false: a protocol with
``exact_timing = true`` is refused on a screen whose refresh is not a whole multiple of the
frame rate), ``calibration_frames`` (120), ``on_ready`` (Python API only: called with the URL).
"""

from __future__ import annotations

import datetime as _dt
import hmac
import io
import json
import logging
import re
import secrets
import select
import sys
import threading
import time
import wave
import webbrowser
from collections.abc import Mapping
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs, urlsplit

import numpy as np

from impep.experiments.backends import BackendBase, SessionContext
from impep.experiments.presentation.keys import KeyRecorder, normalise_key_name
from impep.experiments.presentation.page_results import check_page_result, parse_post
from impep.experiments.presentation.timing import frame_statistics, n_refreshes
from impep.experiments.presentation.window import fixation_image, max_dropped_frames, parse_options
from impep.models.errors import ConfigError, DataError, DeviceError, check_range

if TYPE_CHECKING:
    from impep.experiments.responses import ResponseTimeline
    from impep.experiments.trials import Trial, TrialStimulus

__all__ = [
    "BrowserOptions",
    "BrowserBackend",
    "SessionServer",
    "browser_factory",
    "encode_png",
    "encode_wav",
    "timeline_from_page",
]

log = logging.getLogger(__name__)

_STATIC = ("index.html", "impep.js", "style.css")
_CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                  ".css": "text/css; charset=utf-8", ".png": "image/png",
                  ".wav": "audio/wav", ".json": "application/json"}
_MAX_POST_BYTES = 16 * 1024 * 1024
_ASSET = re.compile(r"^step/(\d+)/(?:frame/(\d+|fixation)\.png|(audio)\.wav)$")
_CLIENT = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
#: How long a second page's ``api/hold`` waits for the holding page's connection to end (a
#: reload closes the old page's connection a moment after the new page asks), s.
TAKEOVER_GRACE_S = 1.5
_HOLD_TICK_S = 0.5
_REQUEST_TIMEOUT_S = 30.0
ALREADY_OPEN = (b"already open elsewhere: this session is open in another tab or window. Use "
                b"that page; nothing done on this one is recorded. To move the session here, "
                b"close the other page, then reload this one.\n")


@dataclass(frozen=True)
class BrowserOptions:
    """Options of the ``browser`` backend (module docstring)."""

    open_browser: bool = True
    port: int = 0
    disconnect_timeout_s: float = 600.0
    allow_inexact_timing: bool = False
    calibration_frames: int = 120
    on_ready: Any = None

    def __post_init__(self) -> None:
        check_range("port", self.port, low=0, high=65535)
        check_range("disconnect_timeout_s", self.disconnect_timeout_s, low=1.0)
        check_range("calibration_frames", self.calibration_frames, low=10, high=10000)
        if self.on_ready is not None and not callable(self.on_ready):
            raise ConfigError("on_ready must be a callable taking the page URL")


# --------------------------------------------------------------------------------------------
# Encoding


def encode_png(grey: np.ndarray) -> bytes:
    """A lossless 8-bit grey PNG of ``grey`` (no gamma or colour chunk, so browsers draw the
    levels unchanged)."""
    import cv2

    image = np.ascontiguousarray(grey, dtype=np.uint8)
    ok, data = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise DataError("PNG encoding failed")
    return data.tobytes()


def encode_wav(signal: np.ndarray, fs: int) -> bytes:
    """A 16-bit PCM WAV of ``signal`` ``(n, channels)`` in [-1, 1] (refusing to clip).

    Raises
    ------
    ConfigError
        When a sample is outside [-1, 1].
    """
    signal = np.asarray(signal, dtype=float)
    if signal.ndim == 1:
        signal = signal[:, None]
    peak = float(np.max(np.abs(signal))) if signal.size else 0.0
    if peak > 1.0:
        raise ConfigError(f"the sound clips (peak {peak:.3f} > 1 full scale)")
    pcm = np.round(signal * 32767.0).astype("<i2")
    buffer = io.BytesIO()
    with wave.open(buffer, "wb") as handle:
        handle.setnchannels(signal.shape[1])
        handle.setsampwidth(2)
        handle.setframerate(int(fs))
        handle.writeframes(pcm.tobytes())
    return buffer.getvalue()


# --------------------------------------------------------------------------------------------
# The page's results


def timeline_from_page(result: Mapping[str, Any], *, duration_s: float, key_a: str,
                       key_b: str, meta: Mapping[str, Any] | None = None):
    """The response time line and key measures of a trial posted by the page.

    Parameters
    ----------
    result : mapping
        ``keys`` (``[t_ms, code, down, repeat]`` each), ``focus`` (``[t_ms, focused]``) and
        ``onset_ms``, all on the page's ``performance.now()`` clock.
    duration_s : float
        The stimulus length, s.
    key_a, key_b : str
        The response keys.
    meta : mapping, optional
        Further trial-row measures to keep in the time line's meta.

    Returns
    -------
    timeline : ResponseTimeline
    meta : dict
        ``key_repeats``, ``unmatched_releases``, ``focus_losses``.

    Raises
    ------
    DataError
        For a malformed result (:func:`~.page_results.check_page_result`).
    """
    try:
        check_page_result("trial", dict(result) if isinstance(result, Mapping) else result)
    except DataError as exc:
        raise DataError(f"malformed trial result from the page: {exc}") from None
    try:
        events = [(float(t) / 1000.0, 0, normalise_key_name(code), bool(down))
                  for t, code, down, *_ in result.get("keys", [])]
        events += [(float(t) / 1000.0, 1, "", bool(focused))
                   for t, focused in result.get("focus", [])]
        onset = float(result["onset_ms"]) / 1000.0
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"malformed trial result from the page: {exc}") from None
    recorder = KeyRecorder((key_a, key_b))
    for t, kind, name, flag in sorted(events, key=lambda e: (e[0], e[1])):
        if kind == 0:
            recorder.key(t, name, flag)
        else:
            recorder.focus(t, flag)
    return recorder.timeline(onset=onset, duration_s=duration_s, key_a=key_a, key_b=key_b,
                             meta=dict(meta or {}))


# --------------------------------------------------------------------------------------------
# The server


class SessionServer:
    """The session's HTTP server on 127.0.0.1 and the step hand-over to the page.

    The runner's thread :meth:`publish`-es one step at a time and waits for the page's result
    (:meth:`wait_result`); the page long-polls ``api/next`` for the current step and posts
    ``api/done``. Thread-safe.

    One page owns the session: the first page to open ``api/hold`` (a response that stays open
    while the page lives) holds it, and only the holder's ``api/next`` and ``api/done`` are
    answered. A second page asking while the first still holds it is answered 409 ("already
    open elsewhere"; the page shows so) after :data:`TAKEOVER_GRACE_S`, and the refusal is kept
    in :attr:`events`. When the holder's connection ends (the tab closed, reloaded or lost), the
    next page to ask takes over; a trial it takes over runs again from its fixation
    (``trial-restarted``). Results are checked (:func:`~.page_results.parse_post`) before they
    are handed over: a malformed one is answered 400 and changes nothing.

    Parameters
    ----------
    port : int
        0 for a free port.
    static : mapping of str to bytes, optional
        The page's files (default: the package's ``static`` folder).
    takeover_grace_s : float
        How long a second page's ``api/hold`` waits for the holder to go, s.
    """

    def __init__(self, port: int = 0, *, static: Mapping[str, bytes] | None = None,
                 takeover_grace_s: float = TAKEOVER_GRACE_S):
        self.token = secrets.token_urlsafe(24)
        self._static = dict(static) if static is not None else _load_static()
        self._lock = threading.Condition()
        self._seq = 0
        self._step: dict[str, Any] | None = None
        self._assets: dict[str, tuple[bytes, str]] = {}
        self._results: dict[int, Any] = {}
        self._clients: dict[int, set[str]] = {}
        self._owner: str | None = None
        self._hold = 0
        self._refused: set[str] = set()
        self._closing = False
        self.takeover_grace_s = float(takeover_grace_s)
        self.last_contact: float | None = None
        self.events: list[dict[str, Any]] = []
        handler = _handler_class(self)
        try:
            self.httpd = _QuietHTTPServer(("127.0.0.1", int(port)), handler)
        except OSError as exc:
            raise DeviceError(f"cannot start the session server on 127.0.0.1:{port}: {exc}",
                              device="browser") from exc
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="impep-server",
                                        daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        """The page's address (with the token)."""
        return f"http://127.0.0.1:{self.port}/s/{self.token}/"

    def close(self) -> None:
        """Stop serving (the held page's connection is closed too)."""
        with self._lock:
            self._closing = True
            self._lock.notify_all()
        self.httpd.shutdown()
        self.httpd.server_close()

    def take_events(self) -> list[dict[str, Any]]:
        """The page events (``page-opened``, ``page-refused``, ``page-closed``,
        ``trial-restarted``, ...) since the last call, oldest first; each has its ``time``."""
        with self._lock:
            events, self.events = self.events, []
            return events

    @property
    def owner(self) -> str | None:
        """The client id of the page that holds the session (None: no page holds it)."""
        with self._lock:
            return self._owner

    # -- the runner's side -------------------------------------------------------------------

    def publish(self, step: Mapping[str, Any],
                assets: Mapping[str, tuple[Any, str]] | None = None) -> int:
        """Make ``step`` the current step (with its assets); return its sequence number.

        An asset is ``(bytes, content_type)``, or ``(callable, content_type)`` to be rendered
        when the page first asks for it.
        """
        with self._lock:
            self._seq += 1
            self._step = {**step, "seq": self._seq}
            self._assets = dict(assets or {})
            self._lock.notify_all()
            return self._seq

    def wait_result(self, seq: int, timeout_s: float) -> Any:
        """Block until the page posts the result of step ``seq``.

        The wait is measured from the last contact with a page: a page that keeps polling
        (a subject reading the instructions) never times out.

        Raises
        ------
        DeviceError
            When no page has been in contact for ``timeout_s`` s (the session is interrupted;
            finished trials are saved).
        """
        with self._lock:
            start = time.monotonic()
            while seq not in self._results:
                last = self.last_contact if self.last_contact is not None else start
                left = timeout_s - (time.monotonic() - max(last, start))
                if left <= 0:
                    raise DeviceError(f"no browser page has contacted the session for "
                                      f"{timeout_s:g} s (open {self.url}); the session is "
                                      "interrupted, finished trials are saved (continue with "
                                      "impep run ... --resume)", device="browser")
                self._lock.wait(min(left, 1.0))
            return self._results[seq]

    # -- the page's side ---------------------------------------------------------------------

    def _event(self, event: str, **fields: Any) -> None:
        """Keep a page event (the lock is held) with the wall-clock time it happened."""
        step = self._step or {}
        where = {"seq": step.get("seq"), "step": step.get("kind")}
        if step.get("kind") == "trial":
            where["trial"] = step.get("trial")
        self.events.append({"event": event, "time": _utc_now(), **where, **fields})

    def _acquire(self, client: str, user_agent: str) -> int | None:
        """Make ``client`` the page that holds the session; its hold number, or None when
        another page holds it still after the grace time (the refusal is an event)."""
        with self._lock:
            end = time.monotonic() + self.takeover_grace_s
            while self._owner not in (None, client) and not self._closing:
                left = end - time.monotonic()
                if left <= 0:
                    if client not in self._refused:
                        self._refused.add(client)
                        self._event("page-refused", client=client, owner=self._owner,
                                    user_agent=user_agent,
                                    reason="a second page opened the session address while "
                                           "another page held the session: it was answered "
                                           "409 and shows 'already open elsewhere'; nothing "
                                           "it does is recorded")
                    return None
                self._lock.wait(left)
            if self._closing:
                return None
            if self._owner != client:
                self._event("page-opened", client=client, user_agent=user_agent)
            self._owner = client
            self._hold += 1
            self.last_contact = time.monotonic()
            self._lock.notify_all()
            return self._hold

    def _release(self, client: str, hold: int) -> None:
        """The held connection ``hold`` of ``client`` ended."""
        with self._lock:
            if self._owner == client and self._hold == hold:
                self._owner = None
                if not self._closing:
                    self._event("page-closed", client=client,
                                reason="the page's connection ended (tab closed, reloaded or "
                                       "connection lost)")
                self._lock.notify_all()

    def _holds(self, client: str) -> bool:
        with self._lock:
            return client == self._owner

    def _next(self, after: int, client: str, wait_s: float) -> dict[str, Any] | None:
        with self._lock:
            end = time.monotonic() + wait_s
            while True:
                self.last_contact = time.monotonic()
                if client != self._owner:
                    return None
                step = self._step
                if step is not None and step["seq"] > after and step["seq"] not in self._results:
                    clients = self._clients.setdefault(step["seq"], set())
                    if clients and client not in clients and step.get("kind") == "trial":
                        self._event("trial-restarted", client=client,
                                    previous=sorted(clients),
                                    reason="the page that ran the trial went away (closed, "
                                           "reloaded or lost); the page that took the session "
                                           "over runs it again from its fixation")
                    clients.add(client)
                    return step
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self._lock.wait(left)

    def _done(self, seq: int, payload: Any) -> str:
        """Take the result of step ``seq`` (checked against the step's kind); raise
        :class:`DataError` for a malformed one, which changes nothing."""
        with self._lock:
            self.last_contact = time.monotonic()
            if seq in self._results:
                return "duplicate"
            if self._step is None or seq != self._step["seq"]:
                return "stale"
            check_page_result(self._step.get("kind", ""), payload, trial=self._step.get("trial"))
            self._results[seq] = payload
            self._lock.notify_all()
            return "accepted"

    def _asset(self, seq: int, name: str) -> tuple[bytes, str] | None:
        with self._lock:
            if self._step is None or seq != self._step["seq"]:
                return None
            entry = self._assets.get(name)
        if entry is None or not callable(entry[0]):
            return entry
        data = (entry[0](), entry[1])  # rendered on first request (a long movie's frames)
        with self._lock:
            if self._step is not None and seq == self._step["seq"]:
                self._assets[name] = data
        return data


def _load_static() -> dict[str, bytes]:
    folder = resources.files("impep.experiments.presentation") / "static"
    return {name: (folder / name).read_bytes() for name in _STATIC}


def _utc_now() -> str:
    """The wall-clock time, as the session journal writes it (ISO 8601, UTC, ms)."""
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


class _QuietHTTPServer(ThreadingHTTPServer):
    """A threading HTTP server whose failed requests cost one log line, never a traceback on
    the experimenter's terminal (a page that closes its connection mid-response is normal)."""

    daemon_threads = True

    def handle_error(self, request: Any, client_address: Any) -> None:
        error = sys.exc_info()[1]
        if isinstance(error, OSError):
            log.info("browser: a page's connection ended mid-request (%s: %s)",
                     type(error).__name__, error)
        else:
            log.error("browser: a request failed (%s: %s)", type(error).__name__, error)
            log.debug("browser: the failed request's traceback", exc_info=error)


def _handler_class(server: SessionServer):
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"
        server_version = "impep"
        timeout = _REQUEST_TIMEOUT_S  # a page that stops sending mid-request is dropped
        error_message_format = "%(code)d %(message)s\n"  # http.server's own answers: one line
        error_content_type = "text/plain; charset=utf-8"

        def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base's name
            log.debug("page %s: " + format, self.address_string(), *args)

        def send_error(self, code: int, message: str | None = None,
                       explain: str | None = None) -> None:
            if code == HTTPStatus.NOT_IMPLEMENTED:  # a method the page never uses
                code, message = HTTPStatus.METHOD_NOT_ALLOWED, "only GET, HEAD and POST"
            super().send_error(code, message, explain)

        def _send(self, status: int, body: bytes = b"", content_type: str = "text/plain",
                  cache: bool = False) -> None:
            self.send_response(status)
            self.send_header("Content-Type", content_type)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "max-age=3600, immutable" if cache else "no-store")
            self.send_header("X-Content-Type-Options", "nosniff")
            self.send_header("Referrer-Policy", "no-referrer")
            if self.close_connection:
                self.send_header("Connection", "close")
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(body)

        def _refuse(self, status: int, reason: str) -> None:
            """A 4xx answer with a one-line reason; the connection is not reused."""
            self.close_connection = True
            self._send(status, reason.encode("utf-8", "replace")[:300] + b"\n")

        def _route(self) -> str | None:
            """The path after ``/s/<token>/``, or None after answering 403."""
            host = self.headers.get("Host", "")
            if host not in (f"127.0.0.1:{server.port}", f"localhost:{server.port}"):
                self._send(HTTPStatus.FORBIDDEN, b"forbidden: wrong host\n")
                return None
            path = urlsplit(self.path).path
            parts = path.split("/", 3)
            if len(parts) < 3 or parts[1] != "s" or not hmac.compare_digest(
                    parts[2].encode(), server.token.encode()):
                self._send(HTTPStatus.FORBIDDEN, b"forbidden: this session needs its token\n")
                return None
            if len(parts) == 3:  # /s/<token> without the slash
                self.send_response(HTTPStatus.MOVED_PERMANENTLY)
                self.send_header("Location", path + "/")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return None
            return parts[3]

        def _client(self) -> str | None:
            """The page's client id from the query, or None after answering 400."""
            client = parse_qs(urlsplit(self.path).query).get("client", [""])[0]
            if not _CLIENT.fullmatch(client):
                self._refuse(HTTPStatus.BAD_REQUEST, "bad client: a page id of 1 to 64 "
                                                     "letters, digits, '-' or '_'")
                return None
            return client

        def _holder(self) -> str | None:
            """The client id when it is the page holding the session, else None after
            answering 400 or 409."""
            client = self._client()
            if client is not None and not server._holds(client):
                self._refuse(HTTPStatus.CONFLICT, ALREADY_OPEN.decode().strip())
                return None
            return client

        def do_GET(self) -> None:  # noqa: N802 - http.server's name
            rest = self._route()
            if rest is None:
                return
            if rest in ("", "index.html"):
                self._send(HTTPStatus.OK, server._static["index.html"], _CONTENT_TYPES[".html"])
            elif rest in _STATIC:
                self._send(HTTPStatus.OK, server._static[rest],
                           _CONTENT_TYPES["." + rest.rsplit(".", 1)[1]])
            elif rest == "api/hold":
                self._hold()
            elif rest == "api/next":
                self._next()
            else:
                match = _ASSET.fullmatch(rest)
                asset = None
                if match:
                    name = f"frame/{match.group(2)}" if match.group(2) is not None else "audio"
                    asset = server._asset(int(match.group(1)), name)
                if asset is None:
                    self._send(HTTPStatus.NOT_FOUND, b"not found\n")
                else:
                    self._send(HTTPStatus.OK, asset[0], asset[1], cache=True)

        do_HEAD = do_GET  # noqa: N815

        def _next(self) -> None:
            query = parse_qs(urlsplit(self.path).query)
            try:
                after = int(query.get("after", ["0"])[0])
                wait_s = min(25.0, max(0.0, float(query.get("wait", ["20"])[0])))
            except ValueError:
                self._refuse(HTTPStatus.BAD_REQUEST, "bad query")
                return
            if wait_s != wait_s:  # NaN
                wait_s = 0.0
            client = self._holder()
            if client is None:
                return
            step = server._next(after, client, wait_s)
            if step is None:
                self._send(HTTPStatus.NO_CONTENT)
            else:
                self._send(HTTPStatus.OK, json.dumps(step).encode(), _CONTENT_TYPES[".json"])

        def _hold(self) -> None:
            """``api/hold``: the page holds the session while this response stays open (a
            line now, a newline each tick); 409 when another page holds it."""
            if self.command != "GET":
                self._refuse(HTTPStatus.METHOD_NOT_ALLOWED, "api/hold needs GET")
                return
            client = self._client()
            if client is None:
                return
            hold = server._acquire(client, self.headers.get("User-Agent", "")[:200])
            if hold is None:
                self._refuse(HTTPStatus.CONFLICT, ALREADY_OPEN.decode().strip())
                return
            self.close_connection = True
            try:
                self.send_response(HTTPStatus.OK)
                self.send_header("Content-Type", "text/plain; charset=utf-8")
                self.send_header("Cache-Control", "no-store")
                self.send_header("X-Content-Type-Options", "nosniff")
                self.send_header("Connection", "close")
                self.end_headers()
                self.wfile.write(b"held\n")
                self.wfile.flush()
                while _connection_open(self.connection, _HOLD_TICK_S) and not server._closing:
                    server.last_contact = time.monotonic()
                    self.wfile.write(b"\n")
                    self.wfile.flush()
            except OSError:
                pass  # the page went away: that is what the release records
            finally:
                server._release(client, hold)

        def do_POST(self) -> None:  # noqa: N802
            rest = self._route()
            if rest is None:
                return
            if rest != "api/done":
                self._refuse(HTTPStatus.NOT_FOUND, "not found")
                return
            origin = self.headers.get("Origin")
            if origin is not None and origin not in (f"http://127.0.0.1:{server.port}",
                                                     f"http://localhost:{server.port}"):
                self._refuse(HTTPStatus.FORBIDDEN, "forbidden: cross-origin post")
                return
            try:
                length = int(self.headers.get("Content-Length", "0"))
            except ValueError:
                length = -1
            if not 0 < length <= _MAX_POST_BYTES:
                self._refuse(HTTPStatus.BAD_REQUEST, "bad length: a result needs a "
                             f"Content-Length of 1 to {_MAX_POST_BYTES} bytes")
                return
            body = self.rfile.read(length)
            if len(body) != length:
                self._refuse(HTTPStatus.BAD_REQUEST, f"bad length: the body has {len(body)} of "
                                                     f"its {length} bytes")
                return
            client = self._holder()
            if client is None:
                return
            try:
                seq, payload = parse_post(body, None)
                status = server._done(seq, payload)
            except DataError as exc:
                log.warning("browser: refused a result from the page: %s", exc)
                self._refuse(HTTPStatus.BAD_REQUEST, f"bad result: {exc}")
                return
            self._send(HTTPStatus.OK, json.dumps({"status": status}).encode(),
                       _CONTENT_TYPES[".json"])

    return Handler


def _connection_open(connection: Any, wait_s: float) -> bool:
    """Wait up to ``wait_s`` s; False when the peer has closed ``connection`` (or sent bytes
    that a held response does not expect)."""
    readable, _, _ = select.select([connection], [], [], wait_s)
    if readable:
        try:
            connection.recv(1024)
        except OSError:
            pass
    return not readable


# --------------------------------------------------------------------------------------------
# The backend


class BrowserBackend(BackendBase):
    """Presents the trials in a browser page served on 127.0.0.1 (module docstring).

    Parameters
    ----------
    options : BrowserOptions
    """

    name = "browser"

    def __init__(self, options: BrowserOptions = BrowserOptions()):
        super().__init__()
        self.options = options
        self.server: SessionServer | None = None
        self.refresh_hz: float | None = None
        self.calibration: dict[str, Any] = {}
        self._journal = None
        self._frames_cache: dict[Any, dict[str, tuple[bytes, str]]] = {}

    def start(self, context: SessionContext) -> None:
        from impep.experiments.data import DatasetWriter, SessionRecorder
        from impep.stimuli.display import Display

        super().start(context)
        self.display = Display.preset(context.protocol.stimulus.display)
        self._journal = SessionRecorder(DatasetWriter(context.dataset_root), context.participant,
                                        context.session, context.protocol.task)
        self.server = SessionServer(self.options.port)
        url = self.server.url
        log.warning("browser: the session page is %s", url)
        print(f"impep: open {url} in a browser (this session's private address)", flush=True)
        if self.options.on_ready is not None:
            self.options.on_ready(url)
        if self.options.open_browser:
            webbrowser.open(url)

    def _run_step(self, step: Mapping[str, Any],
                  assets: Mapping[str, tuple[bytes, str]] | None = None) -> Any:
        server = self._need_server()
        seq = server.publish(step, assets)
        try:
            return server.wait_result(seq, self.options.disconnect_timeout_s)
        finally:
            self._note_page_events()

    def _note_page_events(self) -> None:
        """Journal what the pages did (opened, refused, closed, took a trial over)."""
        if self.server is not None:
            for event in self.server.take_events():
                self._note(event)

    def _need_server(self) -> SessionServer:
        if self.server is None:
            raise ConfigError("the browser backend was not started")
        return self.server

    def calibrate(self) -> Mapping[str, Any]:
        from impep.stimuli.display import frame_schedule

        result = self._run_step({"kind": "calibrate", "n_frames": self.options.calibration_frames,
                                 "width": self.display.width_px,
                                 "height": self.display.height_px})
        try:  # frame times that do not advance would give a zero or negative refresh period
            check_page_result("calibrate", result)
        except DataError as exc:
            raise DataError(f"malformed calibration from the page: {exc}") from None
        times = np.asarray(result["raf_ms"], dtype=float) / 1000.0
        intervals = np.diff(times)
        if intervals.size < 5:
            raise DataError("the page measured too few animation frames")
        period = float(np.median(intervals))
        self.refresh_hz = 1.0 / period
        visual = self.context.protocol.stimulus.visual
        schedule = None
        if visual is not None:
            fps = float(visual.params.get("fps", 31.25))
            schedule = frame_schedule(self.display.replace(refresh_hz=self.refresh_hz), fps)
            if visual.exact_timing and not _nearly_exact(schedule, fps) and \
                    not self.options.allow_inexact_timing:
                raise ConfigError(
                    f"this screen refreshes at {self.refresh_hz:.2f} Hz: {fps:g} frames/s "
                    f"cannot be shown exactly ({schedule.describe()}); the protocol asks for "
                    "exact timing. Use a screen at a whole multiple of the frame rate, the "
                    "window backend, or --backend-option allow_inexact_timing=true")
        geometry = [result.get("canvas_device_px", [None, None]),
                    [self.display.width_px, self.display.height_px]]
        self.calibration = {
            "backend": self.name, "url_port": self._need_server().port,
            "measured_period_s": period, "refresh_hz": self.refresh_hz,
            "interval_sd_s": float(np.std(intervals, ddof=1)),
            "schedule": schedule.describe() if schedule is not None else None,
            "user_agent": result.get("user_agent"),
            "device_pixel_ratio": result.get("device_pixel_ratio"),
            "viewport_px": result.get("viewport_px"), "screen_px": result.get("screen_px"),
            "canvas_device_px": geometry[0],
            "audio": result.get("audio"), "key_clock": "event.timeStamp (performance.now)",
        }
        return {"backend": self.name, "measured": self.calibration}

    def instruct(self, text: str) -> None:
        super().instruct(text)
        self._run_step({"kind": "text", "text": text, "key": "space"})

    def rest(self, seconds: float, text: str) -> None:
        super().rest(seconds, text)
        self._run_step({"kind": "rest", "text": text, "seconds": float(seconds),
                        "key": "space"})

    def stop(self) -> None:
        if self.server is not None:
            self.server.publish({"kind": "end", "text": "The session has ended. You may "
                                                        "close this page."})
            time.sleep(0.2)  # let a polling page see it
            self._note_page_events()
            self.server.close()
            self.server = None
        super().stop()

    def _assets(self, stimulus: TrialStimulus, movie) -> tuple[dict, int]:
        """The PNG frames of the stimulus and how many there are: a cycle is rendered now
        (and cached per stimulus), a long movie's frames when the page streams them."""
        if movie is None:
            return {}, 0
        if not movie.cycle_frames:
            return ({f"frame/{k}": (lambda k=k: encode_png(movie.frame(k, "grey")), "image/png")
                     for k in range(movie.n_frames)}, movie.n_frames)
        n_images = movie.cycle_frames
        key = (stimulus.visual_generator, json.dumps(dict(stimulus.visual_params),
                                                     sort_keys=True, default=str))
        if key not in self._frames_cache:
            if len(self._frames_cache) >= 4:
                self._frames_cache.pop(next(iter(self._frames_cache)))
            self._frames_cache[key] = {f"frame/{k}": (encode_png(movie.frame(k, "grey")),
                                                      "image/png") for k in range(n_images)}
        return dict(self._frames_cache[key]), n_images

    def present(self, trial: Trial, stimulus: TrialStimulus) -> ResponseTimeline:
        from impep.stimuli.display import frame_schedule

        protocol = self.context.protocol
        movie = stimulus.visual_frames() if stimulus.has_visual else None
        assets, n_images = self._assets(stimulus, movie)
        fixation = fixation_image(movie, self.display)
        assets["frame/fixation"] = (encode_png(fixation), "image/png")
        rpf = 1
        if movie is not None:
            rpf = frame_schedule(self.display.replace(refresh_hz=self.refresh_hz),
                                 movie.fps).refreshes_per_frame
        if stimulus.has_audio:
            sound = stimulus.audio_signal()
            assets["audio"] = (encode_wav(sound.signal, sound.fs), "audio/wav")
        step = {
            "kind": "trial", "trial": trial.number, "fixation_s": stimulus.fixation_s,
            "duration_s": stimulus.duration_s, "refresh_hz": self.refresh_hz,
            "n_refreshes": n_refreshes(stimulus.duration_s, self.refresh_hz),
            "refreshes_per_frame": rpf, "n_frames": movie.n_frames if movie else 0,
            "n_images": n_images, "cycle": bool(movie is not None and movie.cycle_frames),
            "width": self.display.width_px, "height": self.display.height_px,
            "background": int(fixation[0, 0]), "audio": stimulus.has_audio,
            "keys": [protocol.response.key_a, protocol.response.key_b],
        }
        result = self._run_step(step, assets)
        key_a, key_b = protocol.response.key_a, protocol.response.key_b
        try:
            raf = np.asarray(result.get("raf_ms", []), dtype=float) / 1000.0
        except (TypeError, ValueError):
            raise DataError(f"trial {trial.number}: malformed frame log from the page") from None
        stats = frame_statistics(raf, 1.0 / self.refresh_hz)
        meta: dict[str, Any] = stats.meta(max_dropped_frames(protocol))
        audio = result.get("audio") or {}
        if stimulus.has_audio:
            meta["audio_onset_offset"] = _audio_offset(audio)
            if meta["audio_onset_offset"] is None:
                log.warning("trial %d: its sound was not played (%s)", trial.number,
                            audio.get("reason", "the page reported no audio"))
        timeline, meta = timeline_from_page(result, duration_s=stimulus.duration_s,
                                            key_a=key_a, key_b=key_b, meta=meta)
        onset = float(result["onset_ms"])
        self._note({
            "event": "presentation", "trial": trial.number, "backend": self.name,
            "clock": "page performance.now(), ms", "stimulus_onset_ms": onset,
            "fixation_onset_ms": result.get("fixation_onset_ms"),
            "end_ms": result.get("end_ms"), "refresh_hz": self.refresh_hz,
            "refreshes_per_frame": rpf, "n_refreshes": step["n_refreshes"],
            "raf_us": [round((t * 1000.0 - onset) * 1000.0) for t in raf],
            "frames_shown": result.get("frames_shown"), "late_frames": result.get("late_frames"),
            "keys": [[round(float(t) - onset, 3), *rest] for t, *rest in result.get("keys", [])],
            "focus": [[round(float(t) - onset, 3), f] for t, f in result.get("focus", [])],
            "audio": audio, "client": result.get("client"),
            "frame_stats": {"mean_s": stats.mean_s, "sd_s": stats.sd_s, "max_s": stats.max_s,
                            "dropped": stats.dropped},
        })
        return timeline

    def _note(self, record: Mapping[str, Any]) -> None:
        if self._journal is not None:
            self._journal.note(dict(record))


def _audio_offset(audio: Mapping[str, Any]) -> float | None:
    offset = audio.get("onset_offset_ms")
    return None if offset is None else float(offset) / 1000.0


def _nearly_exact(schedule, fps: float) -> bool:
    """A measured refresh within 0.5 % of a whole multiple of the frame rate counts as exact
    (the rAF period is measured, never exactly 125.000 Hz)."""
    return abs(schedule.refresh_hz / schedule.refreshes_per_frame - fps) <= 0.005 * fps


def browser_factory(context: SessionContext, options: Mapping[str, Any]) -> BrowserBackend:
    """``browser`` backend factory for :func:`impep.experiments.backends.register_backend`."""
    return BrowserBackend(parse_options(BrowserOptions, options, "browser"))
