"""Per-trial and per-subject measures of the ch. 3 experiments.

* the share of the trial spent in each answer -- "the percentages of total *A* answered time and
  *B* answered time relative to full trial length, per trial" (sec. 3.2.2) -- and the number of
  switches between A and B, from a response time line (:func:`timeline_measures`);
* percent coherent time (sec. 3.2.1, Fig. 3.1; key Q = A = coherent): :func:`percent_coherent`;
* the normalised auditory direction index of Fig. 3.4,
  ``(%Left - %Right) / (%Left + %Right)`` (key Q = A = right-to-left = leftward motion), NaN when
  the subject gave neither answer: :func:`direction_index`;
* per-subject, per-condition means, the unit of the repeated-measures GLMs
  (:func:`subject_means`).

Examples
--------
>>> measures = timeline_measures([(0.0, 0.5, "none"), (0.5, 10.0, "A"), (10.0, 30.0, "B")], 30)
>>> round(measures["percent_a"], 3), round(measures["percent_b"], 3), measures["switches"]
(31.667, 66.667, 1)
>>> float(direction_index(30.0, 10.0)), bool(np.isnan(direction_index(0.0, 0.0)))
(0.5, True)
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import pandas as pd

from impep.models.errors import DataError, check_range
from impep.models.observers import checked_intervals

__all__ = [
    "STATES",
    "direction_index",
    "percent_coherent",
    "subject_means",
    "timeline_measures",
    "add_direction_index",
]

#: Response states of a time line (sec. 3.2.2): answer A, answer B, both keys, no answer.
STATES = ("A", "B", "both", "none")


def timeline_measures(intervals: Iterable[Sequence], duration_s: float) -> dict[str, Any]:
    """Percentages of the trial in each state, A/B switches and first-answer latency.

    Parameters
    ----------
    intervals : iterable of (start_s, end_s, state)
        The response time line; times in s from stimulus onset, clipped to
        ``[0, duration_s]``; time not covered by an interval counts as no answer. The
        intervals may come in any order but must not overlap: a time line holds one state at a
        time (both keys held is the state ``"both"``, sec. 3.2.2). Overlaps up to
        :data:`impep.models.observers.OVERLAP_TOLERANCE_S` (10 us) are the rounding of recorded
        times and are clipped (:func:`impep.models.observers.checked_intervals`).
    duration_s : float
        The full trial length (the 30 s stimulus), s, > 0.

    Returns
    -------
    dict
        ``percent_a``, ``percent_b``, ``percent_both``, ``percent_none`` (% of ``duration_s``;
        they sum to 100), ``switches`` (changes between A and B, skipping no-answer and
        both-keys periods in between: A, none, B is one switch) and ``first_response_s``
        (NaN without an answer).

    Raises
    ------
    DataError
        On an unknown state, a time that is not a finite number (a NaN end time), an interval
        that ends before it starts, or intervals that overlap (a duplicated row).

    Examples
    --------
    >>> try:
    ...     timeline_measures([(0, 20, "A"), (10, 30, "B")], 30)
    ... except DataError as error:
    ...     print(error)
    response intervals overlap by 10 s: (0.0, 20.0, 'A') and (10.0, 30.0, 'B')
    """
    check_range("duration_s", duration_s, low=0.0, low_inclusive=False)
    time_in = dict.fromkeys(STATES, 0.0)
    answers: list[str] = []
    first = math.nan
    for start, end, state in checked_intervals(intervals):
        start, end = max(start, 0.0), min(end, float(duration_s))
        if end <= start:
            continue
        time_in[state] += end - start
        if state in ("A", "B"):
            if math.isnan(first):
                first = start
            if not answers or answers[-1] != state:
                answers.append(state)
    covered = sum(time_in.values())
    time_in["none"] += max(0.0, float(duration_s) - covered)
    out = {f"percent_{s.lower()}": 100.0 * time_in[s] / float(duration_s) for s in STATES}
    out["switches"] = max(0, len(answers) - 1)
    out["first_response_s"] = first
    return out


def direction_index(percent_left, percent_right):
    """``(%Left - %Right) / (%Left + %Right)`` of Fig. 3.4, in [-1, 1]; NaN where both are 0.

    Parameters
    ----------
    percent_left, percent_right : float or array
        Percent of the trial answered "leftward" (right-to-left, key Q, A) and "rightward"
        (left-to-right, key P, B).

    Returns
    -------
    float or ndarray
        +1 when only leftward was answered, -1 when only rightward, NaN when neither (no
        direction was reported, so the index is undefined rather than 0).
    """
    left = np.asarray(percent_left, dtype=float)
    right = np.asarray(percent_right, dtype=float)
    total = left + right
    with np.errstate(divide="ignore", invalid="ignore"):
        index = np.where(total > 0, (left - right) / np.where(total > 0, total, 1.0), np.nan)
    return index if index.ndim else float(index)


def percent_coherent(trials: pd.DataFrame, *, coherent_column: str = "percent_a") -> pd.Series:
    """Percent coherent time per trial (key Q held = answer A = coherent, sec. 3.2.1-3.2.2).

    Raises
    ------
    DataError
        If the column is missing.
    """
    if coherent_column not in trials.columns:
        raise DataError(f"column {coherent_column!r} not in the trials table; it has "
                        f"{list(trials.columns)}")
    return pd.to_numeric(trials[coherent_column], errors="coerce").rename("percent_coherent")


def add_direction_index(trials: pd.DataFrame, *, left_column: str = "percent_a",
                        right_column: str = "percent_b",
                        name: str = "direction_index") -> pd.DataFrame:
    """A copy of ``trials`` with the Fig. 3.4 index per trial in column ``name``."""
    for column in (left_column, right_column):
        if column not in trials.columns:
            raise DataError(f"column {column!r} not in the trials table; it has "
                            f"{list(trials.columns)}")
    out = trials.copy()
    out[name] = direction_index(pd.to_numeric(out[left_column], errors="coerce").to_numpy(),
                                pd.to_numeric(out[right_column], errors="coerce").to_numpy())
    return out


def subject_means(trials: pd.DataFrame, dv: str | Sequence[str], by: str | Sequence[str],
                  subject: str = "participant_id") -> pd.DataFrame:
    """Mean of ``dv`` per subject and condition (NaN trials skipped), with the trial count.

    Parameters
    ----------
    trials : DataFrame
        One row per trial.
    dv : str or sequence of str
        Measure column(s).
    by : str or sequence of str
        Condition column(s).
    subject : str
        Subject column.

    Returns
    -------
    DataFrame
        Columns ``subject``, ``by``..., each ``dv`` and ``n_trials`` (trials with a value of
        the first ``dv``).
    """
    dvs = [dv] if isinstance(dv, str) else list(dv)
    keys = [subject, *([by] if isinstance(by, str) else list(by))]
    missing = [c for c in (*keys, *dvs) if c not in trials.columns]
    if missing:
        raise DataError(f"columns {missing} not in the trials table; it has "
                        f"{list(trials.columns)}")
    data = trials[keys + dvs].copy()
    for column in dvs:
        data[column] = pd.to_numeric(data[column], errors="coerce")
    grouped = data.groupby(keys, observed=True, sort=True, dropna=False)
    out = grouped[dvs].mean()
    out["n_trials"] = grouped[dvs[0]].count()
    return out.reset_index()
