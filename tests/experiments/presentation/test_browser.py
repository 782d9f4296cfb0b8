"""The ``browser`` backend: the session server's security (token, loopback, assets only), the
page hand-over, and a whole short protocol in headless Chromium driven by Playwright -- keys
injected on the page clock give the expected time line and BIDS files, the canvas shows the
Python frames to the grey level, a closed tab resumes the interrupted trial, a second page is
refused while the first holds the session (and the journal says so, with its time)."""

from __future__ import annotations

import base64
import datetime
import http.client
import json
import shutil
import tempfile
import threading
import time
import urllib.request

import cv2
import numpy as np
import pytest

from impep.analysis.schema import BEH_COLUMNS, EVENTS_COLUMNS, read_table
from impep.experiments.presentation.browser import (
    SessionServer,
    encode_png,
    encode_wav,
    timeline_from_page,
)
from impep.experiments.protocol import load_protocol
from impep.experiments.responses import ResponseTimeline
from impep.experiments.runner import build_stimulus, make_trial_list
from impep.models.errors import ConfigError, DeviceError

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def _get(server, path, host=None, method="GET", body=None, headers=None):
    connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    connection.putrequest(method, path, skip_host=True)
    connection.putheader("Host", host or f"127.0.0.1:{server.port}")
    for name, value in (headers or {}).items():
        connection.putheader(name, value)
    if body is not None:
        connection.putheader("Content-Length", str(len(body)))
    connection.endheaders(body)
    response = connection.getresponse()
    data = response.read()
    connection.close()
    return response.status, data


def _hold(server, client):
    """Open ``api/hold`` as page ``client``: the status and, when held, the open response
    (closing it is the page going away), else the body."""
    connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    connection.request("GET", f"/s/{server.token}/api/hold?client={client}")
    response = connection.getresponse()
    if response.status != 200:
        body = response.read()
        connection.close()
        return response.status, body
    assert response.fp.readline() == b"held\n"
    return response.status, response


@pytest.fixture()
def server():
    srv = SessionServer(static={"index.html": b"<html>page</html>", "impep.js": b"js",
                                "style.css": b"css"}, takeover_grace_s=0.3)
    yield srv
    srv.close()


def _start_browser_session(protocol_path, data):
    """``run_session`` with the browser backend in a thread, its page not opened; returns the
    thread, the session URL (a one-item list once ready) and the outcome dict the thread fills
    (``result`` or ``error``)."""
    urls: list[str] = []
    ready = threading.Event()
    outcome: dict = {}

    def session():
        from impep.experiments.runner import run_session

        try:
            outcome["result"] = run_session(
                protocol_path, dataset_root=data, participant="01", backend="browser",
                backend_options={"open_browser": False, "disconnect_timeout_s": 60,
                                 "on_ready": lambda url: (urls.append(url), ready.set())})
        except BaseException as exc:  # noqa: BLE001 - reported by the tests
            outcome["error"] = exc
            ready.set()

    runner = threading.Thread(target=session, daemon=True)
    runner.start()
    assert ready.wait(60) and urls, outcome
    return runner, urls, outcome


def test_the_server_needs_its_token_and_serves_nothing_else(server):
    prefix = f"/s/{server.token}/"
    assert server.httpd.server_address[0] == "127.0.0.1"       # loopback only
    assert _get(server, prefix) == (200, b"<html>page</html>")
    assert _get(server, prefix + "impep.js") == (200, b"js")
    assert _get(server, "/")[0] == 403
    assert _get(server, "/s/not-the-token/")[0] == 403
    assert _get(server, f"/s/{server.token[:-1]}/impep.js")[0] == 403
    assert _get(server, "/impep.js")[0] == 403
    assert _get(server, f"/s/{server.token}")[0] == 301          # to the folder
    for path in ("../../../etc/passwd", "%2e%2e/%2e%2e/etc/passwd", "static/impep.js",
                 "step/1/frame/0.png", "step/x/audio.wav", "api/next/../../x", "browser.py"):
        assert _get(server, prefix + path)[0] == 404, path
    # a page on another origin (DNS rebinding) is refused
    assert _get(server, prefix, host="evil.example:80")[0] == 403
    status, _ = _get(server, prefix + "api/done", method="POST", body=b'{"seq": 1}',
                     headers={"Origin": "http://evil.example", "Content-Type": "text/plain"})
    assert status == 403
    other = SessionServer(static={"index.html": b"", "impep.js": b"", "style.css": b""})
    try:
        assert other.port != server.port and other.token != server.token
        assert len(server.token) >= 32
    finally:
        other.close()


def test_steps_results_and_assets_hand_over(server):
    prefix = f"/s/{server.token}/"
    seq = server.publish({"kind": "trial", "trial": 3}, {"frame/0": (b"PNG", "image/png")})
    status, holder = _hold(server, "a")
    assert status == 200 and server.owner == "a"
    status, body = _get(server, prefix + "api/next?after=0&client=a&wait=0")
    assert status == 200 and json.loads(body) == {"kind": "trial", "trial": 3, "seq": seq}
    assert _get(server, prefix + f"step/{seq}/frame/0.png") == (200, b"PNG")
    assert _get(server, prefix + f"step/{seq + 1}/frame/0.png")[0] == 404  # not this step's
    # page a goes away (tab closed); page b takes over: the trial runs again, and it is logged
    holder.close()
    wait_for_owner = time.monotonic() + 5
    while server.owner is not None and time.monotonic() < wait_for_owner:
        time.sleep(0.02)
    status, holder = _hold(server, "b")
    assert status == 200 and server.owner == "b"
    assert _get(server, prefix + "api/next?after=0&client=b&wait=0")[0] == 200
    events = [e["event"] for e in server.take_events()]
    assert events == ["page-opened", "page-closed", "page-opened", "trial-restarted"], events
    post = json.dumps({"seq": seq, "result": {"onset_ms": 5.0}}).encode()
    answers = [json.loads(_get(server, prefix + "api/done?client=b", method="POST", body=post,
                               headers={"Content-Type": "application/json"})[1])["status"]
               for _ in range(2)]
    assert answers == ["accepted", "duplicate"]                 # re-posted results are ignored
    assert server.wait_result(seq, 1.0) == {"onset_ms": 5.0}
    assert _get(server, prefix + "api/next?after=0&client=b&wait=0")[0] == 204  # done: none
    stale = json.dumps({"seq": seq + 5, "result": {}}).encode()
    assert json.loads(_get(server, prefix + "api/done?client=b", method="POST", body=stale,
                           headers={"Content-Type": "application/json"})[1])["status"] == "stale"
    holder.close()
    later = server.publish({"kind": "text"})
    with pytest.raises(DeviceError, match="no browser page"):
        server.wait_result(later, 0.3)


def test_a_second_page_is_refused_while_the_first_holds_the_session(server):
    """One rule: the first page holds the session; a second page opening the address while
    it lives gets 409 'already open elsewhere', cannot take the step or post a result, and the
    refusal is an event with its time. The first page's result is the one recorded."""
    prefix = f"/s/{server.token}/"
    seq = server.publish({"kind": "trial", "trial": 1})
    _, first = _hold(server, "first")
    assert _get(server, prefix + "api/next?after=0&client=first&wait=0")[0] == 200
    before = time.time()
    status, body = _hold(server, "second")
    assert status == 409 and body.startswith(b"already open elsewhere") and body.count(b"\n") == 1
    # the second page gets no step and cannot post; the first keeps the session
    assert _get(server, prefix + "api/next?after=0&client=second&wait=0")[0] == 409
    post = json.dumps({"seq": seq, "result": {"onset_ms": 1.0, "keys": []}}).encode()
    assert _get(server, prefix + "api/done?client=second", method="POST", body=post)[0] == 409
    assert _get(server, prefix + "api/done", method="POST", body=post)[0] == 400  # no client id
    assert server.owner == "first"
    events = server.take_events()
    refused = [e for e in events if e["event"] == "page-refused"]
    assert len(refused) == 1 and not any(e["event"] == "trial-restarted" for e in events)
    record = refused[0]
    assert (record["client"], record["owner"], record["trial"], record["seq"]) == (
        "second", "first", 1, seq)
    when = datetime.datetime.fromisoformat(record["time"]).timestamp()
    assert before - 0.01 <= when <= time.time() and "409" in record["reason"]
    mine = json.dumps({"seq": seq, "result": {"onset_ms": 2.0, "keys": [[2500.0, "KeyP", 1, 0]]}})
    status, body = _get(server, prefix + "api/done?client=first", method="POST",
                        body=mine.encode())
    assert (status, json.loads(body)["status"]) == (200, "accepted")
    assert server.wait_result(seq, 1.0)["keys"] == [[2500.0, "KeyP", 1, 0]]
    # the same second page asking again is refused again, but journalled once
    assert _hold(server, "second")[0] == 409 and server.take_events() == []
    first.close()


def test_page_results_become_time_lines():
    # keys on the page clock (ms); a repeat; a blur releases P; its late key-up is ignored
    result = {"onset_ms": 1000.0,
              "keys": [[1200.0, "KeyQ", 1, 0], [1700.0, "KeyQ", 1, 1], [1900.0, "KeyQ", 0, 0],
                       [2000.0, "KeyP", 1, 0], [2400.0, "KeyP", 0, 0], [2600.0, "Space", 1, 0]],
              "focus": [[2200.0, 0], [2300.0, 1]]}
    timeline, meta = timeline_from_page(result, duration_s=2.0, key_a="q", key_b="p",
                                        meta={"dropped_frames": 0})
    assert [(round(i.start_s, 3), round(i.end_s, 3), i.state) for i in timeline.intervals] == [
        (0.0, 0.2, "none"), (0.2, 0.9, "A"), (0.9, 1.0, "none"), (1.0, 1.2, "B"),
        (1.2, 2.0, "none")]
    assert meta["key_repeats"] == 1 and meta["focus_losses"] == 1
    assert meta["unmatched_releases"] == 1 and meta["dropped_frames"] == 0


def test_png_and_wav_encodings_are_exact():
    grey = np.random.default_rng(3).integers(0, 256, (48, 64), dtype=np.uint8)
    decoded = cv2.imdecode(np.frombuffer(encode_png(grey), np.uint8), cv2.IMREAD_UNCHANGED)
    assert decoded.dtype == np.uint8 and np.array_equal(decoded, grey)
    signal = np.stack([np.linspace(-1, 1, 100), np.zeros(100)], axis=1)
    import io
    import wave

    with wave.open(io.BytesIO(encode_wav(signal, 8000))) as handle:
        assert (handle.getnchannels(), handle.getframerate(), handle.getnframes()) == (2, 8000,
                                                                                       100)
    with pytest.raises(ConfigError, match="clips"):
        encode_wav(signal * 1.5, 8000)


# ------------------------------------------------------------------------------ end to end


AUDIO = """
[fixed]
audio_motion = "alternating-lr"
[stimulus.audio]
generator = "panned_noise"
[stimulus.audio.params]
segment_s = 1.5
sample_rate_hz = 16000
"""


def _launch(playwright, user_data):
    return playwright.chromium.launch_persistent_context(
        user_data, executable_path=CHROMIUM, headless=True, args=ARGS,
        viewport={"width": 1024, "height": 768}, device_scale_factor=1)


def _page_time(page):
    return page.evaluate("performance.now()")


def _wait_page(page, expression, timeout=60.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if page.evaluate(expression):
            return
        time.sleep(0.03)
    raise AssertionError(f"timed out waiting for {expression}")


def _key(page, key, down, log):
    before = _page_time(page)
    (page.keyboard.down if down else page.keyboard.up)(key)
    after = _page_time(page)
    log.append((before, after, key.lower(), down))


def _canvas(page):
    shown, data = page.evaluate("""() => {
        const c = document.getElementById('stage');
        const k = window.impep.shownFrame;
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let s = ''; const chunk = 0x8000;
        for (let i = 0; i < d.length; i += chunk)
            s += String.fromCharCode.apply(null, d.subarray(i, i + chunk));
        return [k, btoa(s)];
    }""")
    pixels = np.frombuffer(base64.b64decode(data), np.uint8).reshape(768, 1024, 4)
    return shown, pixels


@pytest.mark.skipif(shutil.which("chromium") is None and not __import__("os").path.exists(
    CHROMIUM), reason="Debian's chromium is not installed (`make system-deps` installs it)")
def test_a_whole_protocol_in_headless_chromium(tmp_path, helpers):
    from playwright.sync_api import sync_playwright

    protocol_path = helpers.write_protocol(tmp_path, name="browser-e2e", display="thesis-crt",
                                           fixation_s=0.5, stimulus_s=3.0, exact=False,
                                           extra=AUDIO)
    protocol = load_protocol(protocol_path)
    data = tmp_path / "data"
    runner, urls, outcome = _start_browser_session(protocol_path, data)
    injected: dict[int, list] = {1: [], 2: []}
    with sync_playwright() as playwright:
        context = _launch(playwright, tempfile.mkdtemp(dir=tmp_path))
        try:
            page = context.pages[0] if context.pages else context.new_page()
            page.goto(urls[0])
            _wait_page(page, "document.getElementById('text').textContent.startsWith('Hold')")
            page.keyboard.press("Space")                      # instructions (starts audio)
            # trial 1: A, a repeat, both keys, then B released by a focus loss
            _wait_page(page, "window.impep.phase === 'stimulus' && window.impep.trial === 1")
            time.sleep(0.2)
            log = injected[1]
            _key(page, "q", True, log)
            time.sleep(0.3)
            _key(page, "q", True, log)                        # auto-repeat (event.repeat)
            time.sleep(0.3)
            shown, pixels = _canvas(page)                     # what the canvas shows now
            _key(page, "p", True, log)
            time.sleep(0.3)
            _key(page, "q", False, log)
            time.sleep(0.3)
            before = _page_time(page)
            page.evaluate("window.dispatchEvent(new Event('blur'))")
            blur = (before + _page_time(page)) / 2
            time.sleep(0.2)
            _key(page, "p", False, log)                       # after the blur: ignored
            page.evaluate("window.dispatchEvent(new Event('focus'))")
            # trial 2: the tab is closed during the stimulus and the URL reopened
            _wait_page(page, "window.impep.phase === 'stimulus' && window.impep.trial === 2")
            time.sleep(0.5)
            page.close()
            page = context.new_page()
            page.goto(urls[0])
            _wait_page(page, "window.impep.phase === 'stimulus' && window.impep.trial === 2")
            time.sleep(0.3)
            _key(page, "p", True, injected[2])
            time.sleep(0.8)
            _key(page, "p", False, injected[2])
            _wait_page(page, "document.getElementById('text').textContent.includes('over')")
            page.keyboard.press("Space")
            runner.join(30)
        finally:
            context.close()
    assert not runner.is_alive() and "error" not in outcome, outcome.get("error")
    result = outcome["result"]
    assert result.recorded_now == 2 and result.summary.n_trials == 2

    # the BIDS files of the runner's writer
    beh_dir = data / "sub-01" / "ses-1" / "beh"
    beh = read_table(beh_dir / "sub-01_ses-1_task-browsere2e_run-1_beh.tsv", BEH_COLUMNS)
    events = read_table(beh_dir / "sub-01_ses-1_task-browsere2e_run-1_events.tsv",
                        EVENTS_COLUMNS)
    assert (beh_dir / "sub-01_ses-1_task-browsere2e_events.json").exists()
    assert beh.backend.tolist() == ["browser", "browser"] and beh.attempt.tolist() == [1, 1]
    assert beh.focus_losses.tolist() == [1, 0] and beh.key_repeats.tolist() == [1, 0]
    assert set(beh.frame_timing) <= {"ok", "flagged"} and beh.frame_interval_mean.notna().all()
    journal = data / "sub-01" / "ses-1" / "sub-01_ses-1_task-browsere2e_journal.jsonl"
    records = [json.loads(line) for line in journal.read_text().splitlines()]
    notes = {r["trial"]: r for r in records if r.get("event") == "presentation"}
    calibration = next(r for r in records if r.get("event") == "calibration")
    refresh = calibration["result"]["measured"]["refresh_hz"]
    assert 20 < refresh < 250
    frame = 1000.0 / refresh
    restarted = [r for r in records if r.get("event") == "trial-restarted"]
    assert [r["trial"] for r in restarted] == [2]              # the reopened tab took over

    # the canvas showed the Python generator's frame exactly
    row = beh[beh.trial == 1].iloc[0]
    trial_1 = next(t for t in make_trial_list(protocol, result.seed) if t.number == 1)
    assert trial_1.condition == row.condition
    movie = build_stimulus(protocol, trial_1).visual_frames()
    expected = movie.frame(shown, "grey")
    difference = np.abs(pixels[..., :3].astype(int) - expected[..., None].astype(int))
    assert difference.max() <= 1 and np.array_equal(pixels[..., 0], pixels[..., 2])

    # the recorded time lines against the injected keys (bracket midpoints, page clock)
    for trial in (1, 2):
        note = notes[trial]
        onset = note["stimulus_onset_ms"]
        keys = [((a + b) / 2, key, down) for a, b, key, down in injected[trial]]
        slack = max(b - a for a, b, _, _ in injected[trial]) / 2
        if trial == 1:
            keys = [k for k in keys if not (k[1] == "p" and not k[2])] + [(blur, "p", False)]
            keys.sort()
        expected_timeline = ResponseTimeline.from_key_events(
            [(t / 1000.0, k, d) for t, k, d in keys], 3.0, onset_s=onset / 1000.0)
        rows = events[(events.trial == trial) & (events.trial_type == "response")]
        stim_onset = float(beh[beh.trial == trial].stimulus_onset.iloc[0])
        recorded = ResponseTimeline.from_intervals(
            [(r.onset - stim_onset, r.onset - stim_onset + r.duration, r.response)
             for r in rows.itertuples()], 3.0)
        assert [i.state for i in recorded.intervals] == \
            [i.state for i in expected_timeline.intervals], (recorded, expected_timeline)
        tolerance = (frame + slack) / 1000.0 + 0.002
        for got, want in zip(recorded.intervals, expected_timeline.intervals, strict=True):
            assert abs(got.start_s - want.start_s) <= tolerance, (got, want)
        # rAF log: the stimulus lasted its refreshes; frames advanced on the schedule
        raf = np.asarray(note["raf_us"]) / 1e6
        assert raf[-1] == pytest.approx(3.0, abs=2 * frame / 1000.0)
        assert note["late_frames"] == 0
        shown_frames = np.asarray(note["frames_shown"])
        assert np.all(np.diff(shown_frames) >= 0) and shown_frames[-1] >= 80
    # (the states compared above include "both": Q and P held together in trial 1)
    assert [k[3] for k in notes[1]["keys"] if k[1] == "KeyQ" and k[2] == 1] == [0, 1]
    # sound: played on the AudioContext clock (offset measured), or a logged reason
    audio = notes[1]["audio"]
    assert ("onset_offset_ms" in audio and abs(audio["onset_offset_ms"]) < 50) or \
        "reason" in audio, audio
    if "onset_offset_ms" in audio:                         # written into the trial row
        assert beh.audio_onset_offset[0] == pytest.approx(audio["onset_offset_ms"] / 1000,
                                                          abs=1e-6)


def test_urllib_without_token_is_refused(server):
    with pytest.raises(urllib.error.HTTPError) as error:
        urllib.request.urlopen(f"http://127.0.0.1:{server.port}/index.html", timeout=5)
    assert error.value.code == 403


@pytest.mark.skipif(shutil.which("chromium") is None and not __import__("os").path.exists(
    CHROMIUM), reason="Debian's chromium is not installed (`make system-deps` installs it)")
def test_a_second_chromium_page_is_refused_and_the_first_keeps_the_trial(tmp_path, helpers):
    """Two Chromium pages on the session address during a trial: the first keeps the session
    (its 1.2 s of P is recorded as %B), the second shows 'already open elsewhere' and posts
    nothing (its keys are not recorded), and the journal says a second page was refused, when,
    and that no trial was restarted. Reloading the first page (trial 2) is not a second page:
    the reloaded page takes the session over and reruns the trial."""
    from playwright.sync_api import sync_playwright

    protocol_path = helpers.write_protocol(tmp_path, name="browser-two-pages",
                                           display="thesis-crt", fixation_s=0.5,
                                           stimulus_s=5.0, exact=False)
    data = tmp_path / "data"
    runner, urls, outcome = _start_browser_session(protocol_path, data)
    with sync_playwright() as playwright:
        context = _launch(playwright, tempfile.mkdtemp(dir=tmp_path))
        try:
            first = context.pages[0] if context.pages else context.new_page()
            first.goto(urls[0])
            _wait_page(first, "document.getElementById('text').textContent.startsWith('Hold')")
            first.keyboard.press("Space")
            _wait_page(first, "window.impep.phase === 'stimulus' && window.impep.trial === 1")
            opened = time.time()
            second = context.new_page()
            second.goto(urls[0])
            _wait_page(second, "window.impep.phase === 'refused'", timeout=20)
            refused_text = second.evaluate("document.getElementById('text').textContent")
            second.keyboard.down("q")                        # on the refused page: not recorded
            assert first.evaluate("window.impep.phase === 'stimulus' && "
                                  "window.impep.trial === 1")
            log: list = []
            _key(first, "p", True, log)
            time.sleep(1.2)
            _key(first, "p", False, log)
            second.keyboard.up("q")
            first_client = first.evaluate("window.impep.client")
            second_client = second.evaluate("window.impep.client")
            _wait_page(first, "window.impep.phase === 'stimulus' && window.impep.trial === 2")
            first.reload()
            _wait_page(first, "window.impep.phase === 'stimulus' && window.impep.trial === 2")
            reloaded_client = first.evaluate("window.impep.client")
            _wait_page(first, "document.getElementById('text').textContent.includes('over')")
            first.keyboard.press("Space")
            runner.join(30)
            assert second.evaluate("window.impep.phase") == "refused"
        finally:
            context.close()
    assert not runner.is_alive() and "error" not in outcome, outcome.get("error")
    assert "already open elsewhere" in refused_text and "nothing done on this one is recorded" \
        in refused_text
    beh = read_table(data / "sub-01" / "ses-1" / "beh" /
                     "sub-01_ses-1_task-browsertwopages_run-1_beh.tsv", BEH_COLUMNS)
    row = beh[beh.trial == 1].iloc[0]
    assert 100 * 1.0 / 5.0 <= row.percent_b <= 100 * 1.6 / 5.0, row.percent_b  # 1.2 s of 5 s
    assert row.percent_a == 0.0
    journal = data / "sub-01" / "ses-1" / "sub-01_ses-1_task-browsertwopages_journal.jsonl"
    records = helpers.journal_records(journal)
    refused = [r for r in records if r.get("event") == "page-refused"]
    assert len(refused) == 1, refused
    assert (refused[0]["client"], refused[0]["owner"], refused[0]["trial"]) == (
        second_client, first_client, 1)
    when = datetime.datetime.fromisoformat(refused[0]["time"]).timestamp()
    assert opened <= when <= opened + 20
    restarted = [r for r in records if r.get("event") == "trial-restarted"]
    assert [(r["trial"], r["client"]) for r in restarted] == [(2, reloaded_client)]
    presented = [r for r in records if r.get("event") == "presentation"]
    assert [r["client"] for r in presented] == [first_client, reloaded_client]
    assert beh.attempt.tolist() == [1, 1] and reloaded_client != first_client
    # the refusal is journalled before trial 1's rows are committed
    index = {id(r): i for i, r in enumerate(records)}
    done_1 = next(r for r in records if r.get("event") == "done" and r.get("trial") == 1)
    assert index[id(refused[0])] < index[id(done_1)]
