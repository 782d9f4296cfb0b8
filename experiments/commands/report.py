"""``impep report thesis|session|study|simulation ... --out DIR``: self-contained reports.

``impep report thesis --out DIR [--quick] [--seed N]``
    Reproduces the thesis's model figures from the library (Figs 2.14, 2.15, 2.17, 2.18,
    4.12 measured on this machine, 5.7), each beside what the thesis shows and what ours
    shows, with the numbers computed now (:func:`impep.reports.build.thesis_report`).
``impep report session DATASET --participant 01 [--session 1] --out DIR``
    One participant: response time lines per trial, percent A/B per condition, dropped frames.
``impep report study DATASET [--fit FIT_DIR ...] --out DIR``
    The thesis's repeated-measures tables with bar plots like Figs 3.1-3.6, and observer fits
    from ``impep fit observer --out FIT_DIR`` folders (posteriors, posterior predictive).
``impep report simulation RUN_DIR --out DIR``
    An ``impep simulate`` run folder: the map at each gaze shift (Figs 4.13-4.16), the gaze time
    line with the dominating behaviour (Fig. 5.10) and the stage timings.

Each writes ``DIR/report.html`` (figures embedded; open it in any browser), ``report.md``,
``report.json`` and every figure and table under ``DIR/figures`` and ``DIR/tables``. Bad
input (a missing dataset, participant, fit or run folder, an ``--out`` that is a file or lies
under one) is reported in one line, exit status 2, before any figure is computed.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from impep.experiments.commands._types import positive_int, seed

__all__ = ["register"]


def _done(console, files) -> int:
    # plain print: paths must not be wrapped or styled (scripts read these lines)
    print(f"report: {files.html}")
    print(f"        {files.markdown} ({len(files.figures)} figures under "
          f"{files.folder / 'figures'}, {len(files.tables)} tables under "
          f"{files.folder / 'tables'})")
    return 0


def _thesis(args: argparse.Namespace) -> int:
    from impep.experiments.commands._console import console as make_console
    from impep.reports.build import thesis_report

    console = make_console()
    files = thesis_report(args.out, quick=args.quick, seed=args.seed,
                          progress=lambda text: console.print(f"  {text}"))
    return _done(console, files)


def _session(args: argparse.Namespace) -> int:
    from impep.experiments.commands._console import console as make_console
    from impep.reports.build import session_report

    console = make_console()
    files = session_report(args.dataset, args.participant, args.out, session=args.session)
    return _done(console, files)


def _study(args: argparse.Namespace) -> int:
    from impep.experiments.commands._console import console as make_console
    from impep.reports.build import study_report

    console = make_console()
    files = study_report(args.dataset, args.out, fits=args.fit or ())
    return _done(console, files)


def _simulation(args: argparse.Namespace) -> int:
    from impep.experiments.commands._console import console as make_console
    from impep.reports.build import simulation_report

    console = make_console()
    files = simulation_report(args.run, args.out, threshold=args.threshold,
                              max_snapshots=args.max_snapshots)
    return _done(console, files)


def _probability(text: str) -> float:
    value = float(text)
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1), got {value}")
    return value


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``impep report`` and its four kinds."""
    parser = subparsers.add_parser("report", help="write an HTML/Markdown report",
                                   description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    kinds = parser.add_subparsers(dest="kind", metavar="KIND", required=True)

    thesis = kinds.add_parser("thesis", help="the thesis's model figures, reproduced")
    thesis.add_argument("--out", type=Path, required=True, metavar="DIR")
    thesis.add_argument("--quick", action="store_true",
                        help="fewer map sizes and repeats for Fig. 4.12")
    thesis.add_argument("--seed", type=seed, default=0, metavar="N",
                        help="seed of every random draw, in [0, 2**63) (default 0)")
    thesis.set_defaults(func=_thesis)

    session = kinds.add_parser("session", help="one participant of a BIDS dataset")
    session.add_argument("dataset", type=Path, metavar="DATASET")
    session.add_argument("--participant", required=True, metavar="LABEL",
                         help="participant label, e.g. 01 or sub-01")
    session.add_argument("--session", metavar="LABEL", help="only this session")
    session.add_argument("--out", type=Path, required=True, metavar="DIR")
    session.set_defaults(func=_session)

    study = kinds.add_parser("study", help="a whole dataset: GLMs, bar plots, observer fits")
    study.add_argument("dataset", type=Path, metavar="DATASET")
    study.add_argument("--fit", type=Path, action="append", metavar="FIT_DIR",
                       help="an `impep fit observer` output folder (repeatable)")
    study.add_argument("--out", type=Path, required=True, metavar="DIR")
    study.set_defaults(func=_study)

    simulation = kinds.add_parser("simulation", help="an active-perception run folder")
    simulation.add_argument("run", type=Path, metavar="RUN_DIR")
    simulation.add_argument("--out", type=Path, required=True, metavar="DIR")
    simulation.add_argument("--threshold", type=_probability, default=0.7,
                            help="draw cells with P(O) above this (default 0.7, Fig. 4.13)")
    simulation.add_argument("--max-snapshots", type=positive_int, default=8,
                            help="gaze shifts drawn at most (default 8)")
    simulation.set_defaults(func=_simulation)
