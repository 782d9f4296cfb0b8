"""Tests of analysis.metrics: per-trial percentages, switches and the Fig. 3.4 index."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import given
from hypothesis import strategies as st

from impep.analysis.metrics import (
    add_direction_index,
    direction_index,
    percent_coherent,
    subject_means,
    timeline_measures,
)
from impep.models.errors import DataError


def test_timeline_measures_by_hand():
    m = timeline_measures([(0.5, 10.0, "A"), (12.0, 18.0, "B"), (18.0, 20.0, "both"),
                           (20.0, 30.0, "A")], 30.0)
    assert m["percent_a"] == pytest.approx(100 * 19.5 / 30)
    assert m["percent_b"] == pytest.approx(20.0)
    assert m["percent_both"] == pytest.approx(100 * 2 / 30)
    assert m["percent_none"] == pytest.approx(100 * 2.5 / 30)  # 0-0.5 and 10-12 uncovered
    assert m["switches"] == 2  # A -> B -> A; the both-keys period is skipped
    assert m["first_response_s"] == 0.5


def test_no_answer_gives_nan_latency_and_no_switch():
    m = timeline_measures([(0.0, 30.0, "none")], 30.0)
    assert m["percent_none"] == 100.0 and m["switches"] == 0
    assert math.isnan(m["first_response_s"])
    assert timeline_measures([(0, 5, "A"), (5, 8, "none"), (8, 30, "A")], 30)["switches"] == 0


def test_timeline_measures_match_the_runner_record():
    from impep.experiments.responses import ResponseTimeline

    intervals = [(0.2, 4.0, "A"), (4.0, 9.5, "none"), (9.5, 21.0, "B"), (21.0, 30.0, "A")]
    record = ResponseTimeline.from_intervals(intervals, 30.0)
    ours = timeline_measures(intervals, 30.0)
    for key in ("percent_a", "percent_b", "percent_both", "percent_none", "switches"):
        assert ours[key] == pytest.approx(getattr(record, key))


def test_bad_states_and_intervals_are_refused():
    with pytest.raises(DataError, match="maybe"):
        timeline_measures([(0, 1, "maybe")], 30)
    with pytest.raises(DataError, match="ends before"):
        timeline_measures([(5, 1, "A")], 30)


def test_overlapping_duplicated_or_nan_intervals_are_refused():
    """Overlaps were counted twice (A = B = 66.7 %, a duplicated row 133 %)
    and a NaN end time gave NaN percentages."""
    with pytest.raises(DataError, match="overlap by 10 s"):
        timeline_measures([(0, 20, "A"), (10, 30, "B")], 30)
    with pytest.raises(DataError, match="overlap by 20 s"):
        timeline_measures([(0, 20, "A"), (0, 20, "A")], 30)
    with pytest.raises(DataError, match="finite"):
        timeline_measures([(0, math.nan, "A")], 30)
    with pytest.raises(DataError, match="finite"):
        timeline_measures([(math.inf, 5, "A")], 30)


def test_recorded_rounding_overlaps_are_clipped_and_order_does_not_matter():
    # the events files round to 1 us: consecutive intervals overlap by about 1e-6 s
    intervals = [(10.0000012, 30.0, "B"), (0.0, 0.5, "none"), (0.5, 10.0000022, "A")]
    m = timeline_measures(intervals, 30.0)
    assert m["percent_a"] + m["percent_b"] + m["percent_none"] == pytest.approx(100.0, abs=1e-12)
    assert m["percent_a"] == pytest.approx(100 * 9.5000022 / 30, abs=1e-12)
    assert m["switches"] == 1 and m["first_response_s"] == 0.5


@given(st.lists(st.tuples(st.floats(0, 40), st.floats(0, 10),
                          st.sampled_from(["A", "B", "none", "both"])), max_size=12))
def test_percentages_sum_to_100(raw):
    t, intervals = 0.0, []
    for _, length, state in raw:  # contiguous, possibly running past the trial end
        intervals.append((t, t + length, state))
        t += length
    m = timeline_measures(intervals, 30.0)
    total = m["percent_a"] + m["percent_b"] + m["percent_both"] + m["percent_none"]
    assert total == pytest.approx(100.0)
    assert all(0 <= m[k] <= 100 + 1e-9 for k in ("percent_a", "percent_b", "percent_none"))


@given(st.floats(0, 100), st.floats(0, 100))
def test_direction_index_bounds_and_antisymmetry(left, right):
    value = direction_index(left, right)
    if left + right == 0:
        assert math.isnan(value)
    else:
        assert -1.0 <= value <= 1.0
        assert direction_index(right, left) == pytest.approx(-value)


def test_direction_index_arrays_and_fig_3_4_values():
    out = direction_index(np.array([60.0, 0.0, 25.0]), np.array([20.0, 0.0, 75.0]))
    assert out[0] == pytest.approx(0.5) and math.isnan(out[1]) and out[2] == pytest.approx(-0.5)
    trials = pd.DataFrame({"percent_a": [60.0, 0.0], "percent_b": [20.0, 0.0]})
    assert add_direction_index(trials)["direction_index"].iloc[0] == pytest.approx(0.5)
    with pytest.raises(DataError, match="percent_b"):
        add_direction_index(trials.drop(columns="percent_b"))


def test_subject_means_and_percent_coherent():
    trials = pd.DataFrame({
        "participant_id": ["sub-01"] * 4 + ["sub-02"] * 2,
        "visual_direction": ["left", "left", "right", "right", "left", "right"],
        "percent_a": [40.0, 60.0, 70.0, np.nan, 10.0, 20.0],
    })
    means = subject_means(trials, "percent_a", "visual_direction")
    row = means[(means.participant_id == "sub-01") & (means.visual_direction == "right")]
    assert row["percent_a"].item() == 70.0 and row["n_trials"].item() == 1
    assert means.loc[0, "percent_a"] == 50.0
    assert percent_coherent(trials).name == "percent_coherent"
    with pytest.raises(DataError, match="orientation"):
        subject_means(trials, "percent_a", "orientation")
