"""``impep fit observer|hierarchy`` (experiments/commands/fit.py): the review's command-line
findings -- outputs and sources kept safe, bad settings refused before any fitting, and the
terminal tables showing what the CSV files hold."""

from __future__ import annotations

import io
import json

import pandas as pd

from experiments.cli import main

HIERARCHY = ["--levels", "auditory", "--fixations", "30", "--steps", "20", "--walkers", "6"]


def test_simulate_into_a_folder_is_refused_and_writes_nothing_beside_it(tmp_path, capsys):
    """Review finding 13: 'impep fit hierarchy DATASET --simulate baseline' wrote DATASET.npz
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

    from experiments.commands.fit import _print_table

    console = Console(file=io.StringIO(), width=160, color_system=None)
    frame = pd.DataFrame({"parameter": ["alpha[exploration]", "beta[auditory]"],
                          "mean": [1.5, 0.25], "note": ["[bold]x[/bold]", "y"]})
    _print_table(console, frame, "hierarchy [90 %]")
    text = console.file.getvalue()
    for shown in ("alpha[exploration]", "beta[auditory]", "[bold]x[/bold]", "hierarchy [90 %]"):
        assert shown in text, text
