"""``impep fit observer|hierarchy`` (experiments/commands/fit.py): the review's command-line
findings -- outputs and sources kept safe, bad settings refused before any fitting, and the
terminal tables showing what the CSV files hold."""

from __future__ import annotations

import io
import json
import shutil

import numpy as np
import pandas as pd
import pytest

from impep.experiments.cli import main
from impep.models.observers import BistableCoherenceObserver, BistableCoherenceParams

HIERARCHY = ["--levels", "auditory", "--fixations", "30", "--steps", "20", "--walkers", "6"]


def test_simulate_into_a_folder_is_refused_and_writes_nothing_beside_it(tmp_path, capsys):
    """'impep fit hierarchy DATASET --simulate baseline' wrote DATASET.npz
    beside the dataset, reported it as written into DATASET, then failed."""
    dataset = tmp_path / "data"
    dataset.mkdir()
    status = main(["fit", "hierarchy", str(dataset), "--simulate", "baseline", "--out",
                   str(tmp_path / "fit"), *HIERARCHY])
    assert status == 2 and "is a folder" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]


def test_simulate_writes_the_npz_it_names_and_replaces_it_only_with_force(tmp_path, capsys):
    source = tmp_path / "seqs"  # no suffix: the file is seqs.npz, and that is what is fitted
    argv = ["fit", "hierarchy", str(source), "--simulate", "baseline", "--out",
            str(tmp_path / "fit"), *HIERARCHY]
    assert main(argv) == 0
    assert (tmp_path / "seqs.npz").is_file() and not source.exists()
    record = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert record["source"] == str(tmp_path / "seqs.npz")
    capsys.readouterr()
    before = (tmp_path / "seqs.npz").read_bytes()
    assert main([*argv[:4], "swapped", *argv[5:]]) == 2  # another preset over the same file
    assert "refuses to overwrite" in capsys.readouterr().err
    assert (tmp_path / "seqs.npz").read_bytes() == before
    assert main([*argv[:4], "swapped", *argv[5:], "--force"]) == 0
    assert json.loads((tmp_path / "fit" / "fit.json").read_text())["metadata"]["preset"] == (
        "swapped")


def test_terminal_tables_keep_bracketed_level_names():
    """Outside-my-packages item: rich read '[exploration]' in 'alpha[exploration]' as markup
    and printed ten rows labelled only alpha / beta."""
    from rich.console import Console

    from impep.experiments.commands.fit import _print_table

    console = Console(file=io.StringIO(), width=160, color_system=None)
    frame = pd.DataFrame({"parameter": ["alpha[exploration]", "beta[auditory]"],
                          "mean": [1.5, 0.25], "note": ["[bold]x[/bold]", "y"]})
    _print_table(console, frame, "hierarchy [90 %]")
    text = console.file.getvalue()
    for shown in ("alpha[exploration]", "beta[auditory]", "[bold]x[/bold]", "hierarchy [90 %]"):
        assert shown in text, text


# ------------------------------------------------------------------ impep fit observer
@pytest.fixture(scope="module")
def prerun(tmp_path_factory):
    """Two simulated bistable observers through the pre-run (visual-coherence trials, four
    orientations, left and right motion)."""
    from impep.experiments.runner import run_study

    root = tmp_path_factory.mktemp("prerun")
    run_study("prerun-ambiguity", dataset_root=root, n_participants=2, seed=3)
    return root


OBSERVER = ["--walkers", "6", "--steps", "20", "--population-steps", "20", "--predictive",
            "0", "--scheduler", "serial"]


def test_uninformed_parameters_exit_2_before_fitting(prerun, tmp_path, capsys):
    """'impep fit observer PRERUN --model audiovisual' exited
    0 and wrote prior draws as estimates of the auditory parameters."""
    out = tmp_path / "fit"
    assert main(["fit", "observer", str(prerun), "--model", "audiovisual", "--out", str(out),
                 *OBSERVER]) == 2
    err = capsys.readouterr().err
    assert "these data cannot inform 5 of the 5 free parameters" in err
    assert "visual_weight needs audio_direction trials" in err and "Traceback" not in err
    assert "--params visual.coherence_bias," not in err  # none of the free ones is informed
    assert "Parameters these data inform: visual.coherence_bias, visual.separation_slope" in err
    assert not (out / "subjects.csv").exists()


class _DeafToRightward(BistableCoherenceObserver):
    """Ignores rightward_bias and has no design rules (only the numerical check notices)."""

    uninformed_parameters = None

    @staticmethod
    def loglik_batch(params, data, *, pointwise=False):
        rows = np.array(params, dtype=float)
        rows[:, BistableCoherenceParams.names().index("rightward_bias")] = 0.4
        return BistableCoherenceObserver.loglik_batch(rows, data, pointwise=pointwise)


def test_a_flat_likelihood_is_printed_and_written_to_fit_json(prerun, tmp_path, capsys,
                                                              monkeypatch):
    import impep.analysis.fit
    monkeypatch.setitem(impep.analysis.fit.OBSERVERS, "bistable", _DeafToRightward)
    out = tmp_path / "fit"
    assert main(["fit", "observer", str(prerun), "--model", "bistable", "--out", str(out),
                 "--params", "coherence_bias,rightward_bias", "--no-hierarchical",
                 *OBSERVER]) == 0
    record = json.loads((out / "fit.json").read_text())
    assert record["flat_likelihood"] == {"rightward_bias": ["01", "02"]}
    assert "does not change when rightward_bias moves" in record["warnings"][0]
    printed = " ".join(capsys.readouterr().out.split())
    assert "warning: subjects 01, 02: the log-likelihood does not change when rightward_bias" in (
        printed)


@pytest.mark.parametrize("argv, message", [
    (["--predictive", "-1"], "n_predictive must be an integer >= 0"),
    (["--population-steps", "5"], "population_steps must be an integer >= 10"),
    (["--walkers", "5"], "n_walkers must be even"),
])
def test_bad_settings_exit_2_before_fitting(prerun, tmp_path, capsys, argv, message):
    """Bad fit settings through the command line: exit 2 before any subject is fitted."""
    out = tmp_path / "fit"
    assert main(["fit", "observer", str(prerun), "--model", "bistable", "--out", str(out),
                 "--params", "coherence_bias,rightward_bias", *OBSERVER, *argv]) == 2
    assert message in capsys.readouterr().err
    assert not (out / "subjects.csv").exists()


def test_a_broken_observer_parameters_cell_exits_2_before_fitting(prerun, tmp_path, capsys):
    """A broken observer_parameters cell is reported before any fitting (parsed after the
    fit, it would lose population.csv and fit.json)."""
    root = tmp_path / "data"
    shutil.copytree(prerun, root)
    path = root / "participants.tsv"
    lines = path.read_text().split("\n")
    lines[1] = lines[1][:lines[1].index("{") + 30]  # sub-01's parameters cut short
    path.write_text("\n".join(lines))
    out = tmp_path / "fit"
    assert main(["fit", "observer", str(root), "--model", "bistable", "--out", str(out),
                 "--params", "coherence_bias,rightward_bias", *OBSERVER]) == 2
    assert "observer_parameters of sub-01" in capsys.readouterr().err
    assert not out.exists()
