"""``impep fit observer|hierarchy``: fits from the command line, tables, plots, seeds."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from impep.experiments.cli import main


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    from impep.experiments.runner import run_study

    root = tmp_path_factory.mktemp("study")
    run_study("prerun-ambiguity", dataset_root=root, n_participants=3, seed=8)
    return root


def test_fit_observer_writes_tables_plots_and_recovery(study, tmp_path):
    out = tmp_path / "fit"
    status = main(["fit", "observer", str(study), "--model", "bistable", "--out", str(out),
                   "--params", "coherence_bias,rightward_bias", "--walkers", "6", "--steps",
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
    assert sorted(record["files"]) == sorted(
        p.name for p in out.iterdir() if p.name != "fit.json")  # what this fit wrote

    # a refit into the same folder, without posterior predictive draws and per subject only:
    # the report shows this fit's files, not the earlier population table or predictive plot
    assert main(["fit", "observer", str(study), "--model", "bistable", "--out", str(out),
                 "--params", "coherence_bias", "--walkers", "6", "--steps", "60",
                 "--predictive", "0", "--no-hierarchical", "--seed", "4",
                 "--scheduler", "serial"]) == 0
    record = json.loads((out / "fit.json").read_text())
    assert "posterior_predictive.csv" not in record["files"]
    assert "population.csv" not in record["files"]
    report = tmp_path / "report"
    assert main(["report", "study", str(study), "--fit", str(out), "--out", str(report)]) == 0
    text = (report / "report.md").read_text()
    assert "No posterior predictive draws" in text and "Population posterior" not in text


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


def test_fit_observer_audiovisual_writes_the_recovery_report(tmp_path):
    from impep.analysis.fit import read_recovery, recovery_population
    from impep.analysis.load import load_dataset
    from impep.experiments.runner import run_study

    data = tmp_path / "study"
    run_study("context-visual-on-auditory", dataset_root=data, n_participants=3, seed=2,
              population=recovery_population("audiovisual"))
    out = tmp_path / "fit"
    status = main(["fit", "observer", str(data), "--model", "audiovisual", "--out", str(out),
                   "--walkers", "12", "--steps", "40", "--population-steps", "100",
                   "--predictive", "1", "--seed", "1", "--scheduler", "serial"])
    assert status == 0
    report = read_recovery(out)
    assert report.honest and report.prob == 0.9
    assert list(report.table["parameter"]) == ["visual_weight", "ild_rate_sensitivity_s_per_db",
                                               "leftward_bias", "uncertain_max",
                                               "redecision_rate_hz", "reaction_s"]
    assert report.totals()["subjects"][1] == 5 * 3
    assert json.loads((out / "fit.json").read_text())["recovery_honest"] is True
    # the participants' true parameters are what the report compares with
    truth = load_dataset(data).observer_parameters()
    assert {p["visual.coherence_bias"] for p in truth.values()} == {
        recovery_population("audiovisual").mean.visual.coherence_bias}


# ------------------------------------------------- a free-viewing session, then its fit
def test_an_unfinished_refit_leaves_no_fit_json_behind(study, tmp_path, monkeypatch, capsys):
    import impep.analysis.fit
    out = tmp_path / "fit"
    out.mkdir()
    (out / "fit.json").write_text('{"command": "fit observer", "files": ["subjects.csv"]}\n')

    def crash(*args, **kwargs):
        raise RuntimeError("power cut")

    monkeypatch.setattr(impep.analysis.fit, "fit_observer", crash)
    with pytest.raises(RuntimeError):
        main(["fit", "observer", str(study), "--model", "bistable", "--out", str(out),
              "--params", "coherence_bias", "--scheduler", "serial"])
    assert not (out / "fit.json").exists()  # the study report refuses the folder now
    assert main(["report", "study", str(study), "--fit", str(out), "--out",
                 str(tmp_path / "r")]) == 2
    assert "no fit.json" in capsys.readouterr().err
