"""The page-to-server protocol of the ``browser`` backend under input that impep did not write.

Real HTTP on 127.0.0.1 against a :class:`SessionServer` (raw sockets where a request must be
malformed): posted results that are ``[]``, ``null``, of the wrong types, with ``Infinity``
onsets or nested thousands deep, arbitrary JSON bodies, wrong ``Content-Length`` values, bad
tokens and paths, and a client that disconnects mid-response. Every answer is 2xx/3xx/4xx with
a one-line reason, nothing malformed is accepted, no server thread prints a traceback, and the
server still takes a valid result afterwards.
"""

from __future__ import annotations

import http.client
import json
import logging
import math
import socket
import struct
import threading
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from impep.experiments.presentation.browser import SessionServer, timeline_from_page

STATIC = {"index.html": b"<html>page</html>", "impep.js": b"js", "style.css": b"css"}
CLIENT = "holder"
#: Requests each fuzzing test sent (reported by the tests' last assertion).
SENT: dict[str, int] = {}


class Page:
    """A page that holds the session (its ``api/hold`` stays open) and talks raw HTTP."""

    def __init__(self, server: SessionServer):
        self.server = server
        self.connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
        self.connection.request("GET", f"/s/{server.token}/api/hold?client={CLIENT}")
        self.hold = self.connection.getresponse()
        assert self.hold.status == 200 and self.hold.fp.readline() == b"held\n"

    def close(self) -> None:
        self.hold.close()
        self.connection.close()

    def request(self, raw: bytes, *, half_close: bool = False) -> tuple[int, bytes]:
        """Send ``raw`` as it is; the status and body of the first response."""
        with socket.create_connection(("127.0.0.1", self.server.port), timeout=10) as sock:
            sock.sendall(raw)
            if half_close:
                sock.shutdown(socket.SHUT_WR)
            return _read_response(sock)

    def post(self, body: bytes, *, client: str = CLIENT, length: str | None = None,
             half_close: bool = False, token: str | None = None) -> tuple[int, bytes]:
        """POST ``body`` to ``api/done`` with a ``Content-Length`` (``length``: as written)."""
        token = self.server.token if token is None else token
        head = (f"POST /s/{token}/api/done?client={client} HTTP/1.1\r\n"
                f"Host: 127.0.0.1:{self.server.port}\r\n"
                "Content-Type: application/json\r\n"
                f"Content-Length: {len(body) if length is None else length}\r\n\r\n")
        return self.request(head.encode() + body, half_close=half_close)


def _read_response(sock: socket.socket) -> tuple[int, bytes]:
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(65536)
        if not chunk:
            raise AssertionError(f"the server closed the connection without an answer: {data!r}")
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    headers = {k.strip().lower(): v.strip() for k, _, v in (x.partition(":") for x in lines[1:])}
    length = int(headers.get("content-length", "0"))
    while len(body) < length:
        chunk = sock.recv(65536)
        if not chunk:
            break
        body += chunk
    return status, body[:length]


@pytest.fixture(scope="module")
def server():
    srv = SessionServer(static=STATIC, takeover_grace_s=0.2)
    yield srv
    srv.close()


@pytest.fixture(scope="module")
def page(server):
    holder = Page(server)
    yield holder
    holder.close()


@pytest.fixture()
def quiet(capsys, caplog):
    """Collects what server threads print or raise; the test asserts it stayed quiet."""
    raised: list = []
    previous = threading.excepthook
    threading.excepthook = raised.append
    caplog.set_level(logging.DEBUG, logger="impep.experiments.presentation.browser")

    def check():
        err = capsys.readouterr().err
        assert "Traceback" not in err and "Exception occurred" not in err, err
        assert not raised, raised
        assert not [r for r in caplog.records if r.exc_info and r.levelno > logging.DEBUG]
        return caplog.records

    yield check
    threading.excepthook = previous


def _trial_step(server: SessionServer, trial: int = 1) -> int:
    return server.publish({"kind": "trial", "trial": trial})


def _envelope(seq: int, result) -> bytes:
    return json.dumps({"seq": seq, "result": result}, allow_nan=True).encode()


def _valid_result(trial: int = 1) -> dict:
    return {"trial": trial, "client": CLIENT, "onset_ms": 1500.0, "fixation_onset_ms": 1000.0,
            "end_ms": 4500.0, "raf_ms": [1500.0 + 16.7 * k for k in range(10)],
            "frames_shown": list(range(10)), "late_frames": 0,
            "keys": [[1700.0, "KeyP", 1, 0], [2900.0, "KeyP", 0, 0]], "focus": [[2000.0, 1]],
            "audio": None}


def _accepts_valid(page: Page) -> None:
    """The server still takes a valid trial result (and hands it over unchanged)."""
    seq = _trial_step(page.server)
    status, body = page.post(_envelope(seq, _valid_result()))
    assert (status, json.loads(body)) == (200, {"status": "accepted"})
    assert page.server.wait_result(seq, 2.0) == _valid_result()


def _is_finite_number(value) -> bool:
    """A number the runner can compute with: a ``performance.now()`` time in ms (< 1e12 in size:
    31 years)."""
    return (isinstance(value, int | float) and not isinstance(value, bool)
            and math.isfinite(float(value)) and abs(value) <= 1e12)


def _usable_trial_result(result) -> bool:
    """What the runner needs of a trial result, written here independently of the server."""
    if not isinstance(result, dict) or not _is_finite_number(result.get("onset_ms")):
        return False
    keys, focus = result.get("keys", []), result.get("focus", [])
    raf = result.get("raf_ms", [])
    return (isinstance(keys, list) and isinstance(focus, list) and isinstance(raf, list)
            and all(isinstance(k, list) and len(k) == 4 and _is_finite_number(k[0])
                    and isinstance(k[1], str) for k in keys)
            and all(isinstance(f, list) and len(f) == 2 and _is_finite_number(f[0])
                    for f in focus)
            and all(_is_finite_number(t) for t in raf))


def _one_line_reason(status: int, body: bytes) -> None:
    assert 400 <= status < 500, (status, body)
    text = body.decode("utf-8", "replace")
    assert text.endswith("\n") and text.count("\n") == 1 and len(text) <= 320, text
    assert "Traceback" not in text


# -------------------------------------------------------------- the cases of issue 17 item 5

MALFORMED = {
    "a list": [],
    "null": None,
    "a string": "done",
    "keys not a list": {"onset_ms": 1000.0, "keys": {"KeyP": 1}},
    "a key time as a string": {"onset_ms": 1000.0, "keys": [["x", "KeyP", 1, 0]]},
    "a short key event": {"onset_ms": 1000.0, "keys": [[1000.0]]},
    "an onset as a string": {"onset_ms": "soon"},
    "an onset as a boolean": {"onset_ms": True},
    "no onset": {"keys": []},
    "a focus change as an object": {"onset_ms": 1000.0, "focus": [{"t": 1}]},
    "frame times as a string": {"onset_ms": 1000.0, "raf_ms": "16.7"},
    "audio as a list": {"onset_ms": 1000.0, "audio": [1, 2]},
    "another trial's result": {"onset_ms": 1000.0, "trial": 99},
    "an overflowing onset": {"onset_ms": 10**400},
}


@pytest.mark.parametrize("what", sorted(MALFORMED))
def test_a_malformed_trial_result_is_refused_and_changes_nothing(page, quiet, what):
    seq = _trial_step(page.server)
    status, body = page.post(_envelope(seq, MALFORMED[what]))
    _one_line_reason(status, body)
    assert body.startswith(b"bad result: ")
    _accepted_after(page, seq)
    quiet()


def _accepted_after(page: Page, seq: int) -> None:
    """Step ``seq`` took nothing from the refused post: its valid result is accepted now."""
    status, body = page.post(_envelope(seq, _valid_result()))
    assert (status, json.loads(body)["status"]) == (200, "accepted")
    assert page.server.wait_result(seq, 2.0) == _valid_result()


@pytest.mark.parametrize("literal", ["Infinity", "-Infinity", "NaN", "1e999"])
def test_infinite_or_nan_onsets_are_refused(page, quiet, literal):
    seq = _trial_step(page.server)
    body = (f'{{"seq": {seq}, "result": {{"onset_ms": {literal}, "keys": [[{literal}, "KeyP", '
            '1, 0]]}}').encode()
    status, answer = page.post(body)
    _one_line_reason(status, answer)
    _accepted_after(page, seq)
    quiet()


@pytest.mark.parametrize("depth", [50, 5000, 200_000])
def test_deeply_nested_json_is_refused(page, quiet, depth):
    seq = _trial_step(page.server)
    nested = b"[" * depth + b"]" * depth
    body = b'{"seq": %d, "result": {"onset_ms": 1.0, "audio": {"info": ' % seq + nested + b"}}}"
    status, answer = page.post(body)
    _one_line_reason(status, answer)
    _accepted_after(page, seq)
    quiet()


@pytest.mark.parametrize("raf_ms", [[0.0] * 10, [5.0] * 10, [16.7 * k for k in range(10, 0, -1)],
                                    [0.0, 16.7, 33.4], [16.7 * k for k in range(4)] + [50.1] * 6],
                         ids=["zeros", "frozen", "backwards", "too few", "mostly stuck"])
def test_a_calibration_whose_frame_times_do_not_advance_is_refused(page, quiet, raf_ms):
    """Frame times all alike would make a zero refresh period (a division by zero)."""
    seq = page.server.publish({"kind": "calibrate", "n_frames": 10})
    status, body = page.post(_envelope(seq, {"raf_ms": raf_ms}))
    _one_line_reason(status, body)
    # a browser may stamp two frames alike (seen in headless Chromium): that one is taken
    good = {"raf_ms": [0.0, 16.7, 16.7, 33.4, 50.1, 66.8, 83.5, 100.2]}
    status, body = page.post(_envelope(seq, good))
    assert (status, json.loads(body)["status"]) == (200, "accepted")
    assert page.server.wait_result(seq, 2.0) == good
    quiet()


def test_a_client_leaving_mid_response_costs_one_log_line(page, quiet):
    """A page that closes its connection while a frame is being sent (a reset): no traceback
    on the experimenter's terminal, one log line at most, and the server goes on."""
    seq = page.server.publish({"kind": "trial", "trial": 1},
                              {"frame/0": (b"\0" * (32 * 1024 * 1024), "image/png")})
    sock = socket.create_connection(("127.0.0.1", page.server.port), timeout=10)
    sock.sendall(f"GET /s/{page.server.token}/step/{seq}/frame/0.png HTTP/1.1\r\n"
                 f"Host: 127.0.0.1:{page.server.port}\r\n\r\n".encode())
    assert sock.recv(65536).startswith(b"HTTP/1.1 200")
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    sock.close()                                               # a reset mid-body
    records = []
    end = time.monotonic() + 10
    while time.monotonic() < end:
        records = [r for r in quiet() if "ended mid-request" in r.getMessage()]
        if records:
            break
        time.sleep(0.05)
    assert len(records) == 1 and "\n" not in records[0].getMessage()
    _accepts_valid(page)
    quiet()


# ------------------------------------------------------------------------------- fuzzing

JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.text(max_size=8)
    | st.floats(allow_nan=True, allow_infinity=True),
    lambda children: st.lists(children, max_size=4)
    | st.dictionaries(st.text(max_size=6), children, max_size=4),
    max_leaves=16)
TRIAL_LIKE = st.fixed_dictionaries(
    {"onset_ms": JSON},
    optional={"keys": JSON | st.lists(st.lists(JSON, max_size=5), max_size=3),
              "focus": JSON | st.lists(st.lists(JSON, max_size=3), max_size=3),
              "raf_ms": JSON | st.lists(JSON, max_size=4), "audio": JSON,
              "fixation_onset_ms": JSON, "end_ms": JSON, "frames_shown": JSON,
              "late_frames": JSON, "trial": JSON, "client": JSON})
#: Page times: mostly what a page sends, sometimes far out of range.
TIME = st.one_of(st.floats(0, 1e7), st.floats(0, 1e7), st.integers(0, 10**7),
                 st.floats(allow_nan=False, allow_infinity=False), st.integers(-10**15, 10**15))
PLAUSIBLE = st.fixed_dictionaries(
    {"onset_ms": TIME},
    optional={"keys": st.lists(st.tuples(TIME, st.sampled_from(["KeyQ", "KeyP", "Space", "KeyP",
                                                               ""]),
                                         st.sampled_from([0, 1, 1, 0, True, 2]),
                                         st.sampled_from([0, 1])).map(list), max_size=3),
              "focus": st.lists(st.tuples(TIME, st.sampled_from([0, 1, False])).map(list),
                                max_size=3),
              "raf_ms": st.lists(TIME, max_size=5),
              "audio": st.none() | st.fixed_dictionaries(
                  {}, optional={"onset_offset_ms": TIME | st.none(),
                                "reason": st.text(max_size=10)}),
              "late_frames": st.integers(-1, 9), "trial": st.sampled_from([1, 1, 1, 2]),
              "frames_shown": st.lists(st.integers(-2, 100), max_size=4)})
FUZZ = settings(max_examples=60, suppress_health_check=[HealthCheck.function_scoped_fixture])


@FUZZ
@given(result=JSON | TRIAL_LIKE | PLAUSIBLE, seq_offset=st.sampled_from([0, 0, 0, 0, 0, 1, -1]),
       envelope=st.sampled_from(["object"] * 5 + ["list", "no result", "seq as text"]))
def test_fuzzed_results_get_2xx_or_4xx_and_only_usable_ones_are_taken(page, quiet, result,
                                                                      seq_offset, envelope):
    seq = _trial_step(page.server)
    message = {"object": {"seq": seq + seq_offset, "result": result},
               "list": [seq, result], "no result": {"seq": seq},
               "seq as text": {"seq": str(seq), "result": result}}[envelope]
    status, body = page.post(json.dumps(message, allow_nan=True).encode())
    SENT["results"] = SENT.get("results", 0) + 1
    if status == 200:
        answer = json.loads(body)["status"]
        if answer == "accepted":
            SENT["accepted"] = SENT.get("accepted", 0) + 1
            taken = page.server.wait_result(seq, 2.0)
            assert envelope == "object" and seq_offset == 0 and taken == result
            assert _usable_trial_result(taken), taken
            timeline_from_page(taken, duration_s=3.0, key_a="q", key_b="p")  # the runner's use
        else:
            assert answer == "stale" and seq_offset != 0
    else:
        _one_line_reason(status, body)
    quiet()


GOOD_TIME = st.floats(0, 1e7) | st.integers(0, 10**7)
SCALAR = st.none() | st.booleans() | st.integers(-1000, 1000) | st.floats(-1e6, 1e6) | st.text(
    max_size=5)
WELL_FORMED = st.fixed_dictionaries(
    {"onset_ms": GOOD_TIME},
    optional={"keys": st.lists(st.tuples(GOOD_TIME, st.sampled_from(["KeyQ", "KeyP", "Space"]),
                                         st.sampled_from([0, 1, True, False]),
                                         st.sampled_from([0, 1])).map(list), max_size=6),
              "focus": st.lists(st.tuples(GOOD_TIME, st.sampled_from([0, 1])).map(list),
                                max_size=3),
              "raf_ms": st.lists(GOOD_TIME, max_size=8), "fixation_onset_ms": GOOD_TIME,
              "end_ms": GOOD_TIME | st.none(), "late_frames": st.integers(0, 9),
              "frames_shown": st.lists(st.integers(0, 100), max_size=4), "trial": st.just(1),
              "client": st.text(max_size=12),
              "audio": st.none() | st.fixed_dictionaries(
                  {}, optional={"onset_offset_ms": st.floats(-50, 50) | st.none(),
                                "reason": st.text(max_size=10),
                                "info": st.dictionaries(st.text(max_size=5), SCALAR,
                                                        max_size=3)})})


@settings(FUZZ, max_examples=40)
@given(result=WELL_FORMED)
def test_fuzzed_well_formed_results_are_taken_unchanged(page, quiet, result):
    """The other side: every result of the page's own shape is accepted and handed over as
    posted, and the runner's time line is built from it."""
    seq = _trial_step(page.server)
    status, body = page.post(_envelope(seq, result))
    SENT["well-formed"] = SENT.get("well-formed", 0) + 1
    assert (status, json.loads(body)) == (200, {"status": "accepted"}), body
    taken = page.server.wait_result(seq, 2.0)
    assert taken == result and _usable_trial_result(taken)
    timeline_from_page(taken, duration_s=3.0, key_a="q", key_b="p")
    quiet()


@FUZZ
@given(body=st.binary(max_size=64) | JSON.map(lambda v: json.dumps(v, allow_nan=True).encode()),
       length=st.one_of(st.integers(-3, 80).map(str),
                        st.sampled_from(["", "abc", "1e3", " 7", "0x10", "+5", "99999999999"])),
       half_close=st.booleans())
def test_fuzzed_bodies_and_content_lengths(page, quiet, body, length, half_close):
    """Arbitrary bodies under arbitrary ``Content-Length`` values; a client that declares
    more than it sends closes its side (a server waiting forever is tested elsewhere: the
    request times out)."""
    seq = _trial_step(page.server)
    declared = int(length) if length.strip().lstrip("+").isdigit() else None
    shorter = declared is not None and declared > len(body)
    status, answer = page.post(body, length=length, half_close=half_close or shorter)
    SENT["bodies"] = SENT.get("bodies", 0) + 1
    assert 200 <= status < 500, (status, answer)
    if status == 200:
        assert json.loads(answer)["status"] in ("accepted", "stale", "duplicate")
        if json.loads(answer)["status"] == "accepted":
            assert _usable_trial_result(page.server.wait_result(seq, 2.0))
    quiet()


TOKEN_CHARS = st.characters(min_codepoint=0x21, max_codepoint=0x7E, exclude_characters="?#/")


@FUZZ
@given(token=st.text(TOKEN_CHARS, max_size=40) | st.just("TOKEN"),
       rest=st.sampled_from(["", "index.html", "impep.js", "api/next?after=0&wait=0",
                             f"api/next?after=0&wait=0&client={CLIENT}", "api/hold",
                             "api/hold?client=x y", "api/done", "step/1/frame/0.png",
                             "api/next?after=x", "api/next?wait=nan&client=" + CLIENT,
                             "api/hold?client=" + "a" * 65, "../../etc/passwd"]),
       method=st.sampled_from(["GET", "HEAD", "POST", "PUT", "DELETE", "BREW"]),
       host=st.sampled_from(["ours", "localhost", "evil.example", ""]))
def test_fuzzed_tokens_paths_and_methods(page, quiet, token, rest, method, host):
    token = page.server.token if token == "TOKEN" else token
    hosts = {"ours": f"127.0.0.1:{page.server.port}", "localhost":
             f"localhost:{page.server.port}", "evil.example": "evil.example", "": ""}
    raw = (f"{method} /s/{token}/{rest} HTTP/1.1\r\nHost: {hosts[host]}\r\n"
           "Content-Length: 0\r\n\r\n").encode()
    status, _ = page.request(raw, half_close=True)
    SENT["requests"] = SENT.get("requests", 0) + 1
    assert 200 <= status < 500, status
    if token != page.server.token or host in ("evil.example", ""):
        assert status in (400, 403, 404, 405, 501), status      # nothing served without both
    quiet()


def test_after_the_fuzzing_the_server_still_serves(page, quiet):
    """Runs after the fuzzing tests of this module (the same server and holding page)."""
    _accepts_valid(page)
    assert page.server.owner == CLIENT
    status, body = page.request(f"GET /s/{page.server.token}/ HTTP/1.1\r\nHost: 127.0.0.1:"
                                f"{page.server.port}\r\n\r\n".encode(), half_close=True)
    assert (status, body) == (200, STATIC["index.html"])
    quiet()
    assert SENT.get("results", 0) >= 60 and SENT.get("bodies", 0) >= 60, SENT
    assert SENT.get("requests", 0) >= 60, SENT
    assert SENT.get("well-formed", 0) >= 40, SENT
