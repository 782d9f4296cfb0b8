"""``impep bench presentation``: frame timing and key-timestamp error of the two backends.

Each case runs ``python -m experiments.presentation.measure <backend>`` in a subprocess (the
presentation backends live in :mod:`experiments`, above :mod:`reports` in the layering, so
they are measured as a program rather than imported) and reports what it measured:

* ``window`` -- the pyglet window at the thesis CRT's 125 Hz (under a private Xvfb when there
  is no display: software-paced flips on a CPU rasteriser, so frame timing there says more
  about the machine than about a lab PC with vsync), with keys injected through XTest: the
  refresh-interval SD, the dropped frames, and the key-timestamp error (X-server event time on
  the flip clock minus the injection time);
* ``browser`` -- the page in headless Chromium: the requestAnimationFrame interval SD and
  the ``event.timeStamp`` error of keys dispatched by Playwright.

Beside them, the numbers the issue quotes for the peers (measured by their authors on lab
hardware, not run here): PsychoPy's frame timing under 1 ms SD in the lab; PsychoJS/jsPsych in
Chrome with key-press lags of 20-44 ms and 5-8 ms SD (Bridges et al. 2020, PeerJ 8:e9414).
The median time of a case is the whole measurement (start-up included), not a kernel.
"""

from __future__ import annotations

import json
import subprocess
import sys
from typing import Any

from impep.reports.bench import BenchCase

__all__ = ["cases", "PEER_NUMBERS"]

GROUP = "presentation"

#: What the issue quotes for the peers (ms), shown beside ours.
PEER_NUMBERS = {
    "psychopy_lab_frame_sd_ms_below": 1.0,
    "psychojs_chrome_key_lag_ms_min": 20.0,
    "psychojs_chrome_key_lag_ms_max": 44.0,
    "jspsych_chrome_key_sd_ms_min": 5.0,
    "jspsych_chrome_key_sd_ms_max": 8.0,
}


def _measure(backend: str, seconds: float, keys: int) -> dict[str, Any]:
    out = subprocess.run([sys.executable, "-m", "impep.experiments.presentation.measure", backend,
                          "--seconds", str(seconds), "--keys", str(keys)],
                         capture_output=True, text=True, timeout=300)
    if out.returncode != 0:
        return {"skipped": f"the measurement failed: {out.stderr.strip()[-300:]}"}
    return json.loads(out.stdout.strip().splitlines()[-1])


def _case(backend: str, quick: bool) -> BenchCase:
    seconds, keys = (2.0, 8) if quick else (5.0, 20)
    results: list[dict[str, Any]] = []

    def run() -> None:
        results.append(_measure(backend, seconds, keys))

    def metrics() -> dict[str, float]:
        done = [r for r in results if "skipped" not in r]
        if not done:
            reason = results[-1]["skipped"] if results else "not run"
            print(f"bench presentation {backend}: skipped ({reason})", file=sys.stderr)
            return {"skipped": 1.0}
        last = done[-1]
        out = {
            "frame_interval_sd_ms": max(r["frame_interval_sd_ms"] for r in done),
            "frame_interval_sd_ms_best": min(r["frame_interval_sd_ms"] for r in done),
            "frame_interval_mean_ms": last["frame_interval_mean_ms"],
            "nominal_period_ms": last["nominal_period_ms"],
            "dropped_frames_per_run": sum(r["dropped_frames"] for r in done) / len(done),
            "key_error_median_ms": last["key_error_ms"]["median"],
            "key_error_max_abs_ms": max(r["key_error_ms"]["max_abs"] for r in done),
            "key_error_sd_ms": last["key_error_ms"]["sd"],
            "key_injection_halfwidth_ms": last["key_bracket_halfwidth_ms"]["median"],
            "runs": float(len(done)),
        }
        out.update(PEER_NUMBERS)
        return out

    description = {
        "window": "pyglet window, thesis CRT 125 Hz, 31.25 frames/s held 4 refreshes; keys "
                  "by XTest; under Xvfb when there is no display (software pacing, CPU "
                  "rasteriser)",
        "browser": "session page in headless Chromium (rAF), keys by Playwright",
    }[backend]
    return BenchCase(f"{backend}: {seconds:g} s of frames + {keys} keys", GROUP, run=run,
                     reference=None, warmup=run, unit_label="measurement", metrics=metrics,
                     notes=description + ". Peers (not run): PsychoPy < 1 ms frame SD in the "
                     "lab; PsychoJS/jsPsych in Chrome 20-44 ms key lag, 5-8 ms SD (Bridges et "
                     "al. 2020)", params={"seconds": seconds, "keys": keys})


def cases(quick: bool) -> list[BenchCase]:
    """The two backends' measurements."""
    return [_case("window", quick), _case("browser", quick)]
