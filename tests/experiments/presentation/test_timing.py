"""Frame timing of the presentation backends: a trial with no frame times is recorded as
unknown (never as fine), and a calibration whose frame times do not advance is refused with
a DataError instead of dividing by a zero refresh period."""

from __future__ import annotations

import math

import pytest

from impep.analysis.schema import BEH_COLUMNS, NA
from impep.experiments.presentation.browser import BrowserBackend
from impep.experiments.presentation.timing import frame_statistics
from impep.models.errors import DataError
from impep.stimuli.display import Display


@pytest.mark.parametrize("flips", [[], [0.25]], ids=["no-frames", "one-frame"])
def test_a_trial_without_measured_intervals_is_unknown_not_ok(flips):
    stats = frame_statistics(flips, 0.016)
    meta = stats.meta(max_dropped_frames=0)
    assert meta["frame_timing"] == "unknown"
    assert meta["dropped_frames"] is None  # n/a: not "0 dropped"
    assert meta["frame_interval_mean"] is None and meta["frame_interval_max"] is None
    # the trial row holds it: "unknown" is a level of the column, dropped_frames n/a
    column = next(c for c in BEH_COLUMNS if c.name == "frame_timing")
    assert "unknown" in column.levels
    assert column.format(meta["frame_timing"]) == "unknown"
    dropped = next(c for c in BEH_COLUMNS if c.name == "dropped_frames")
    assert dropped.format(meta["dropped_frames"]) == NA


def test_two_frames_on_time_are_measured_and_ok():
    meta = frame_statistics([0.0, 0.016], 0.016).meta(max_dropped_frames=0)
    assert meta["frame_timing"] == "ok" and meta["dropped_frames"] == 0
    assert math.isclose(meta["frame_interval_mean"], 0.016)
    late = frame_statistics([0.0, 0.016, 0.048], 0.016).meta(max_dropped_frames=0)
    assert late["frame_timing"] == "flagged" and late["dropped_frames"] == 1


class _Page(BrowserBackend):
    """A browser backend whose page answers the calibration step with ``raf_ms``."""

    def __init__(self, raf_ms):
        super().__init__()
        self.display = Display.preset("crt-62.5hz")
        self.raf_ms = raf_ms

    def _run_step(self, step, assets=None):
        assert step["kind"] == "calibrate"
        return {"raf_ms": self.raf_ms}


@pytest.mark.parametrize("raf_ms", [
    [0.0] * 120,                                  # a frozen clock: every timestamp zero
    [5.0] * 120,
    [float(k) for k in range(60)] + [59.0] * 60,   # most intervals zero: median 0
    [16.0 * k for k in range(60, 0, -1)],          # going backwards
], ids=["zeros", "constant", "mostly-stuck", "backwards"])
def test_a_calibration_whose_frame_times_do_not_advance_is_a_data_error(raf_ms):
    backend = _Page(raf_ms)
    with pytest.raises(DataError, match="raf_ms"):
        backend.calibrate()
    assert backend.refresh_hz is None  # nothing was taken from it
