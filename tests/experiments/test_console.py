"""The commands' console (``impep.experiments.commands._console``): output that survives a log
file. Not a terminal: tables at their natural width, messages on one line, no cell cut; on a
terminal narrower than a table: cells fold, never end in an ellipsis."""

from __future__ import annotations

import io

import pandas as pd

from impep.experiments.commands._console import RULE_WIDTH, console, table

WIDE = pd.DataFrame({
    "parameter": ["sigma_visual_population_mean[exploration]", "mu_auditory_population_sd"],
    "mean": [1.834567891, 0.000123456789], "sd": [0.123456789, 12345.6789],
    "q05": [1.23456789, -3.456789e-07], "q95": [2.34567891, 98765.4321],
    "rhat": [1.00123, 1.0456], "ess": [1234.5678, 98.7654321], "true value": [1.8, 0.0001],
    "covered": ["True", "False"], "modality": ["visual-auditory-vestibular", "auditory"]})


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _rows(text: str) -> set[tuple[str, ...]]:
    return {tuple(cell.strip() for cell in line.split("│")[1:-1])
            for line in text.splitlines() if line.startswith("│")}


def test_a_fit_table_is_printed_whole_when_not_a_terminal():
    """impep fit's table printer on the console a log file gets: each row one line, each
    number whole (80 columns cut them to "1.83…", "sigm…")."""
    from impep.experiments.commands.fit import _print_table

    out = console(file=io.StringIO())
    assert not out.is_terminal
    _print_table(out, WIDE, "posterior of alpha[exploration]")
    text = out.file.getvalue()
    assert "…" not in text and "posterior of alpha[exploration]" in text
    expected = {tuple(f"{v:.4g}" if isinstance(v, float) else str(v) for v in row)
                for row in WIDE.itertuples(index=False)}
    assert expected <= _rows(text), _rows(text)
    assert max(map(len, text.splitlines())) > 80      # wider than the old 80 columns


def test_messages_stay_on_one_line_and_rules_keep_a_fixed_width():
    out = console(file=io.StringIO())
    message = "wrote 12 files under " + "/a-long-folder" * 12
    out.print(message)
    out.rule("summary")
    lines = out.file.getvalue().splitlines()
    assert lines[0] == message
    assert len(lines[1]) == RULE_WIDTH and "summary" in lines[1]


def test_a_narrow_terminal_folds_cells_instead_of_cutting_them(monkeypatch):
    monkeypatch.setenv("COLUMNS", "40")
    out = console(file=_Terminal())
    assert out.is_terminal and out.width == 40
    out.print(table("parameter", "mean", rows=[["sigma_visual_population_mean", "1.834567891"]]))
    text = out.file.getvalue()
    assert "…" not in text
    rows = [line.split("│")[1:-1] for line in text.splitlines() if line.startswith("│")]
    columns = list(zip(*rows, strict=True))
    assert "".join(c.strip() for c in columns[0]) == "sigma_visual_population_mean"
    assert "".join(c.strip() for c in columns[1]) == "1.834567891"


def test_the_commands_use_the_one_console():
    """No command makes its own rich Console (each would squeeze a log file to 80 columns)."""
    from pathlib import Path

    import impep.experiments

    root = Path(impep.experiments.__file__).parent
    sources = [root / "demo.py", *sorted((root / "commands").glob("*.py"))]
    offenders = [p.name for p in sources
                 if p.name != "_console.py" and "Console(" in p.read_text()]
    assert not offenders, offenders
