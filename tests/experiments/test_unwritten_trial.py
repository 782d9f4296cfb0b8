"""A ch. 3 trial whose rows the schema refuses is not lost: its rows stay in the journal."""

from __future__ import annotations

import math

import numpy as np
import pytest

from impep.experiments.data import DatasetWriter, SessionRecorder, read_journal
from impep.models.errors import ConfigError


def test_rows_the_schema_refuses_are_kept_in_the_journal(tmp_path):
    recorder = SessionRecorder(DatasetWriter(tmp_path), "01", "1", "prerun")
    recorder.begin({"seed": 1, "trials": [{}]}, "", events_sidecar={}, beh_sidecar={})
    recorder.start_trial(1, 1, run=1)
    events = [{"onset": 0.0, "duration": 1.0, "trial_type": "fixation", "trial": 1},
              {"onset": 1.0, "duration": math.inf, "trial_type": "stimulus",
               "trial": np.int64(1)}]
    beh = {"trial": 1, "run": 1, "backend": "window", "percent_a": np.float64(12.5),
           "first_response": math.nan}
    with pytest.raises(ConfigError, match="column 'duration' must be finite"):
        recorder.write_trial(1, 1, 1, events, beh)
    assert not list(recorder.beh_folder.glob("*_run-1_*.tsv"))   # nothing half-written
    records, _ = read_journal(recorder.journal_path)
    kept = [r for r in records if r.get("event") == "unwritten"]
    assert len(kept) == 1 and kept[0]["trial"] == 1 and kept[0]["attempt"] == 1
    assert "must be finite" in kept[0]["reason"]
    assert kept[0]["events_rows"][1] == {"onset": 1.0, "duration": "inf",
                                         "trial_type": "stimulus", "trial": 1}
    assert kept[0]["beh_row"] == {"trial": 1, "run": 1, "backend": "window",
                                  "percent_a": 12.5, "first_response": "nan"}
    state = recorder.recover()                                    # the attempt is run again
    assert state.done == {} and state.next_attempt(1) == 2
