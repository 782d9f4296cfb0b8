"""``impep analyze``: the thesis's tables for a simulated study, as CSV + Markdown."""

from __future__ import annotations

import pandas as pd
import pytest

from impep.experiments.cli import main


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    from impep.experiments.runner import run_study

    root = tmp_path_factory.mktemp("study")
    run_study("context-visual-on-auditory", dataset_root=root, n_participants=6, seed=5)
    return root


def test_analyze_writes_the_thesis_tables(study, tmp_path, capsys):
    out = tmp_path / "tables"
    assert main(["analyze", str(study), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "6 participants" in printed and "thesis: p << 0.0001" in printed
    anova = pd.read_csv(out / "contextvisualonauditory_anova_visual_context.csv")
    assert list(anova.columns[:8]) == ["Source", "F", "ddof1", "ddof2", "p_unc", "p_GG_corr",
                                       "eps", "np2"]
    assert (anova.loc[0, "ddof1"], anova.loc[0, "ddof2"]) == (2, 10)
    assert anova.loc[0, "p_unc"] < 0.05  # visual context biases auditory direction (Fig. 3.4)
    means = pd.read_csv(out / "contextvisualonauditory_means.csv")
    left = means[means.visual_direction == "left"]["mean"].mean()
    right = means[means.visual_direction == "right"]["mean"].mean()
    assert left > 0 > right  # leftward context -> more "leftward" answers
    assert (out / "prerunambiguity_anova_orientation.csv").exists()
    markdown = (out / "analysis.md").read_text()
    assert "## contextvisualonauditory" in markdown and "| Source | F |" in markdown


def test_analyze_reports_a_missing_dataset(tmp_path, capsys):
    assert main(["analyze", str(tmp_path / "none")]) == 2
    assert "DATASET must be a BIDS dataset folder" in capsys.readouterr().err
    assert not (tmp_path / "none").exists()          # the default --out was not created
    (tmp_path / "file").write_text("x")
    assert main(["analyze", str(tmp_path / "file")]) == 2
    assert "but this is a file" in capsys.readouterr().err


def test_analyze_checks_out_before_loading(study, tmp_path, capsys, monkeypatch):
    """An --out that is a file, or lies under one, is one line and exit
    status 2 before the dataset is loaded (it was a traceback after the analysis)."""
    import impep.analysis.load
    def not_now(*args, **kwargs):
        raise AssertionError("the dataset was loaded before --out was checked")

    monkeypatch.setattr(impep.analysis.load, "load_dataset", not_now)
    (tmp_path / "file").write_text("x")
    for out, message in ((tmp_path / "file", "--out must be a folder, but this is a file"),
                         (tmp_path / "file" / "t", "file is a file, not a folder")):
        assert main(["analyze", str(study), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("impep analyze: error:") and message in err
        assert len(err.strip().splitlines()) == 1


def test_analyze_lenient_skips_a_damaged_file(study, tmp_path, capsys):
    import shutil

    root = tmp_path / "damaged"
    shutil.copytree(study, root)
    next(root.glob("sub-03/ses-1/beh/*prerunambiguity_run-1_events.tsv")).write_text("x\n")
    assert main(["analyze", str(root)]) == 2
    assert "events.tsv" in capsys.readouterr().err
    assert main(["analyze", str(root), "--lenient", "--out", str(tmp_path / "o")]) == 0
    assert "skipped:" in capsys.readouterr().out


def test_analyze_prints_every_table_whole_into_a_log_file(study, tmp_path, capsys):
    """Output that is not a terminal (a log file, a pipe; here pytest's capture) gets every
    table at its full width: each row of each CSV is one printed line with every cell whole,
    and no cell is cut with an ellipsis (they were squeezed to 80 columns: "8.734e…")."""
    from impep.experiments.commands.analyze import _CONSOLE_HIDDEN

    out = tmp_path / "tables"
    assert main(["analyze", str(study), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "…" not in printed
    lines = {tuple(cell.strip() for cell in line.split("│")[1:-1])
             for line in printed.splitlines() if line.startswith("│")}
    checked = 0
    for path in sorted(out.glob("*.csv")):
        frame = pd.read_csv(path)
        frame = frame[[c for c in frame.columns if c not in _CONSOLE_HIDDEN]]
        assert tuple(map(str, frame.columns)) in {
            tuple(cell.strip() for cell in line.split("┃")[1:-1])
            for line in printed.splitlines() if line.startswith("┃")}, path.name
        for row in frame.itertuples(index=False):
            cells = tuple("nan" if isinstance(v, float) and v != v else
                          f"{v:.4g}" if isinstance(v, float) else str(v) for v in row)
            assert cells in lines, (path.name, cells)
            checked += 1
    assert checked >= 20, checked
