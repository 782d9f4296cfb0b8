"""Response time lines (sec. 3.2.2): intervals, held keys, percentages, switches, summaries."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from impep.experiments.responses import ResponseTimeline, summarise
from impep.hardware.interfaces import KeyEvent
from impep.models.errors import ConfigError


def states(timeline):
    return [(round(i.start_s, 9), round(i.end_s, 9), i.state) for i in timeline.intervals]


def test_from_intervals_fills_gaps_merges_and_clips():
    timeline = ResponseTimeline.from_intervals(
        [(12, 20, "B"), (-1, 5, "A"), (5, 8, "A"), (20, 20, "A"), (25, 40, "B")], 30.0)
    assert states(timeline) == [(0, 8, "A"), (8, 12, "none"), (12, 20, "B"),
                                (20, 25, "none"), (25, 30, "B")]
    assert ResponseTimeline.from_intervals([], 30.0).intervals[0].state == "none"


def test_rounding_overlaps_of_recorded_times_are_snapped_real_ones_refused():
    """An events file stores times to 1 us, so onset + duration can pass the next onset by
    about 1 us; that is rounding (snapped), 50 us is two states at once (refused)."""
    timeline = ResponseTimeline.from_intervals([(0.0, 1.4896715, "B"),
                                                (1.4896700, 3.0, "A")], 4.0)  # 1.5 us
    assert states(timeline) == [(0, 1.4896715, "B"), (1.4896715, 3.0, "A"), (3.0, 4.0, "none")]
    with pytest.raises(ConfigError, match="overlap"):
        ResponseTimeline.from_intervals([(0.0, 1.49, "B"), (1.48995, 3.0, "A")], 4.0)


@pytest.mark.parametrize("bad, message", [
    ([(0, 10, "A"), (9, 12, "B")], "overlap"),
    ([(5, 4, "A")], "before start"),
    ([(0, 4, "Q")], "state must be"),
    ([(0, math.nan, "A")], "finite"),
])
def test_from_intervals_rejects_bad_input(bad, message):
    with pytest.raises(ConfigError, match=message):
        ResponseTimeline.from_intervals(bad, 30.0)


def test_constructor_requires_normalised_intervals():
    with pytest.raises(ConfigError, match="contiguous"):
        ResponseTimeline(30.0, ((0, 10, "A"), (11, 30, "B")))
    with pytest.raises(ConfigError, match="merge"):
        ResponseTimeline(30.0, ((0, 10, "A"), (10, 30, "A")))
    with pytest.raises(ConfigError, match="duration_s"):
        ResponseTimeline(30.0, ((0, 10, "A"),))


def test_percentages_switches_and_first_response():
    timeline = ResponseTimeline.from_intervals(
        [(1, 6, "A"), (6, 7, "both"), (7, 12, "B"), (14, 20, "B"), (21, 24, "A"), (25, 27, "A")],
        30.0)
    assert timeline.percent_a == pytest.approx(100 * 10 / 30)
    assert timeline.percent_b == pytest.approx(100 * 11 / 30)
    assert timeline.percent_both == pytest.approx(100 * 1 / 30)
    assert timeline.percent_none == pytest.approx(100 * 8 / 30)
    # A -(both)- B -(none)- B -(none)- A -(none)- A : two reversals
    assert timeline.switches == 2
    assert timeline.first_response_s == 1.0
    assert timeline.state_at(6.5) == "both" and timeline.state_at(30.0) == "none"
    assert math.isnan(ResponseTimeline.from_intervals([], 30.0).first_response_s)


def test_key_events_build_the_held_key_timeline():
    """Q held = A, P held = B, both = "both", none = no key (sec. 3.2.2)."""
    events = [KeyEvent(99.0, "q", True),            # held before onset (100 s)
              KeyEvent(103.0, "p", True),           # both
              KeyEvent(104.0, "Q", False),          # B alone
              KeyEvent(104.5, "p", True),           # auto-repeat: ignored
              KeyEvent(106.0, "p", False),
              KeyEvent(107.0, "q", False),          # release without press: ignored
              KeyEvent(108.0, "x", True),           # another key: ignored
              KeyEvent(110.0, "q", True)]           # still held at the end
    timeline = ResponseTimeline.from_key_events(events, 30.0, onset_s=100.0)
    assert states(timeline) == [(0, 3, "A"), (3, 4, "both"), (4, 6, "B"), (6, 10, "none"),
                                (10, 30, "A")]
    assert timeline.meta["key_repeats"] == 1 and timeline.meta["unmatched_releases"] == 1
    tuples = ResponseTimeline.from_key_events([(0.5, "p", True), (2.0, "p", False)], 3.0)
    assert states(tuples) == [(0, 0.5, "none"), (0.5, 2.0, "B"), (2.0, 3.0, "none")]
    with pytest.raises(ConfigError, match="time order"):
        ResponseTimeline.from_key_events([(2.0, "q", True), (1.0, "q", False)], 3.0)
    with pytest.raises(ConfigError, match="differ"):
        ResponseTimeline.from_key_events([], 3.0, key_a="q", key_b="Q")


interval_lists = st.lists(
    st.tuples(st.floats(-5, 35), st.floats(0, 10), st.sampled_from(["A", "B", "both", "none"])),
    max_size=12)


@given(interval_lists)
def test_percentages_always_sum_to_100(raw):
    # make non-overlapping intervals out of arbitrary (start, length) pairs
    items, cursor = [], -5.0
    for start, length, state in sorted(raw):
        start = max(start, cursor)
        items.append((start, start + length, state))
        cursor = start + length
    timeline = ResponseTimeline.from_intervals(items, 30.0)
    total = (timeline.percent_a + timeline.percent_b + timeline.percent_both
             + timeline.percent_none)
    assert total == pytest.approx(100.0)
    assert timeline.intervals[0].start_s == 0.0 and timeline.intervals[-1].end_s == 30.0
    again = ResponseTimeline.from_intervals(timeline.intervals, 30.0)
    assert again == timeline


def test_summary_per_experiment_and_condition():
    rows = []
    for visual, a, b in [("left", 60, 20), ("left", 50, 30), ("none", 40, 40), ("right", 20, 60)]:
        rows.append({"visual_direction": visual, "percent_a": a, "percent_b": b,
                     "percent_both": 0, "percent_none": 100 - a - b, "switches": 2})
    summary = summarise(rows, ["visual_direction"],
                        levels={"visual_direction": ["right", "left", "none"]})
    assert [r["visual_direction"] for r in summary.by_condition] == ["right", "left", "none"]
    left = summary.by_condition[1]
    assert left["n_trials"] == 2 and left["percent_a"] == 55 and left["percent_b"] == 25
    assert left["a_minus_b_normalised"] == pytest.approx(30 / 80)
    assert summary.overall["percent_a"] == pytest.approx(42.5)
    assert summary.to_dict()["overall"]["switches"] == 2
    nothing = summarise([{"percent_a": 0, "percent_b": 0, "percent_both": 0,
                          "percent_none": 100, "switches": 0}])
    assert nothing.to_dict()["overall"]["a_minus_b_normalised"] is None
    with pytest.raises(ConfigError, match="lacks"):
        summarise([{"percent_a": 1}])
