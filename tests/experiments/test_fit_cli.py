"""``impep fit observer|hierarchy``: fits from the command line, tables, plots, seeds."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from experiments.cli import main


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    from experiments.runner import run_study

    root = tmp_path_factory.mktemp("study")
    run_study("prerun-ambiguity", dataset_root=root, n_participants=3, seed=8)
    return root


def test_fit_observer_writes_tables_plots_and_recovery(study, tmp_path):
    out = tmp_path / "fit"
    status = main(["fit", "observer", str(study), "--model", "bistable", "--out", str(out),
                   "--params", "coherence_bias,horizontal_bias", "--walkers", "6", "--steps",
                   "80", "--population-steps", "200", "--predictive", "2", "--seed", "4",
                   "--scheduler", "serial"])
    assert status == 0
    record = json.loads((out / "fit.json").read_text())
    assert record["seed"] == 4 and record["scheduler"] == "serial"
    subjects = pd.read_csv(out / "subjects.csv")
    assert set(subjects.subject.astype(str).str.zfill(2)) == {"01", "02", "03"}
    assert {"mean", "lower", "upper", "r_hat", "true", "covered"} <= set(subjects.columns)
    assert (out / "recovery.csv").exists() and (out / "population.csv").exists()
    for name in ("population_trace.png", "population_corner.png", "sub-01_trace.png",
                 "sub-01_corner.png"):
        assert (out / name).stat().st_size > 1000
    assert len(pd.read_csv(out / "posterior_predictive.csv")) == 3 * 8


def test_fit_hierarchy_on_simulated_fixations(tmp_path):
    out = tmp_path / "h"
    status = main(["fit", "hierarchy", "--simulate", "baseline", "--fixations", "60",
                   "--levels", "auditory", "--steps", "60", "--walkers", "6", "--out",
                   str(out)])
    assert status == 0
    table = pd.read_csv(out / "hierarchy.csv")
    assert list(table.parameter) == ["alpha[auditory]", "beta[auditory]"]
    assert {"true", "covered"} <= set(table.columns)
    assert (out / "sequences.npz").exists() and (out / "hierarchy_corner.png").exists()


def test_fit_errors_exit_2(tmp_path, capsys):
    assert main(["fit", "hierarchy", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "replay" in capsys.readouterr().err
    assert main(["fit", "hierarchy", str(tmp_path / "none.npz"), "--out",
                 str(tmp_path / "o")]) == 2
