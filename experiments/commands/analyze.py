"""``impep analyze DATASET [--out DIR]``: the thesis's statistics for a BIDS dataset.

Loads the dataset (:func:`impep.analysis.load.load_dataset`), runs the repeated-measures analyses of
thesis sec. 3.2.1-3.2.2 for every experiment it holds
(:func:`impep.analysis.tables.experiment_tables`:
main effects of grating angle and of direction, right vs left and horizontal vs vertical
contrasts, visual context on auditory direction with the Fig. 3.4 index, auditory context on
visual coherence), prints each table with what the thesis reported beside it, and writes them
as CSV files and one ``analysis.md`` under ``--out`` (default ``DATASET/derivatives/impep``).
``--lenient`` loads what it can when some files are damaged and lists the problems. DATASET
and ``--out`` are checked before anything is loaded: a DATASET that is not a folder, or an
``--out`` that is a file or lies under one, is a one-line error (exit status 2).
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["register"]

#: Columns left out of the printed tables (they are in the CSV and Markdown files).
_CONSOLE_HIDDEN = ("sphericity", "W_spher", "n_subjects", "hedges", "dof", "ddof1_GG")


def _run(args: argparse.Namespace) -> int:
    from impep.analysis.load import load_dataset
    from impep.analysis.tables import experiment_tables, write_tables
    from impep.experiments.commands._console import console as make_console
    from impep.experiments.commands._console import table as make_table
    from impep.models.errors import DataError
    from impep.models.files import check_output_folder

    root = Path(args.dataset)
    if not root.is_dir():
        raise DataError("DATASET must be a BIDS dataset folder (impep run --data), but "
                        + ("this is a file" if root.exists() else "it does not exist"),
                        path=str(root))
    out = check_output_folder(Path(args.out) if args.out else root / "derivatives" / "impep")
    console = make_console()
    dataset = load_dataset(root, strict=not args.lenient)
    for error in dataset.errors:
        console.print(f"[yellow]skipped:[/yellow] {error}")
    n_subjects = dataset.trials["participant_id"].nunique()
    console.print(f"[bold]impep analyze[/bold] {dataset.root}: {n_subjects} participants, "
                  f"{len(dataset.trials)} trials, tasks {', '.join(dataset.tasks) or 'none'}")
    tables = experiment_tables(dataset)
    for item in tables:
        frame = item.frame[[c for c in item.frame.columns if c not in _CONSOLE_HIDDEN]]
        table = make_table(*map(str, frame.columns), title=f"{item.task}: {item.title}",
                           title_justify="left")
        for row in frame.itertuples(index=False):
            table.add_row(*(f"{v:.4g}" if isinstance(v, float) else str(v) for v in row))
        console.print(table)
        if item.thesis:
            console.print(f"  thesis: {item.thesis}")
    written = write_tables(tables, out, title=f"impep analyze {root.name}")
    console.print(f"wrote {len(written) - 1} tables (CSV) and {written[-1]}")
    return 0


def register(subparsers) -> None:
    """Add ``impep analyze``."""
    parser = subparsers.add_parser(
        "analyze", help="the thesis's GLM tables (CSV + Markdown) for a BIDS dataset",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", metavar="DATASET", help="BIDS dataset root")
    parser.add_argument("--out", metavar="DIR",
                        help="output folder (default DATASET/derivatives/impep)")
    parser.add_argument("--lenient", action="store_true",
                        help="load what can be loaded when some files are damaged")
    parser.set_defaults(func=_run)
