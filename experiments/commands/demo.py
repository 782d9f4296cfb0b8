"""``impep demo``: the whole toolkit end to end, no hardware, no network.

The demo runs, in order, each stage of :mod:`impep.experiments.demo` and writes every output under
``--out`` (default ``demo-output``), ending with where each output is and a short summary.
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["register"]


def _run(args: argparse.Namespace) -> int:
    from impep.experiments.demo import run_demo

    return run_demo(args.out, quick=args.quick)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``impep demo``."""
    parser = subparsers.add_parser("demo", help="run the end-to-end demo (no hardware)",
                                   description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("demo-output"),
                        help="output folder (default: demo-output)")
    parser.add_argument("--quick", action="store_true",
                        help="smaller problems, for a fast check of the whole chain")
    parser.set_defaults(func=_run)
