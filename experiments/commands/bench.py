"""``impep bench``: time every kernel beside a naive or peer implementation.

``impep bench`` runs every group, ``impep bench bvm sensors`` the named ones, ``--quick`` a
smaller, roughly one-minute run. Results are printed as they are measured and written as
``bench.json`` and ``bench.md`` under ``--out``; an ``--out`` that is a file or lies under one
is refused before any benchmark runs (one line, exit status 2).
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["register"]


def _run(args: argparse.Namespace) -> int:
    from impep.experiments.commands._console import console as make_console
    from impep.experiments.commands._console import table as make_table
    from impep.models.files import check_output_folder
    from impep.reports.bench import available_groups, machine_info, run_benchmarks

    console = make_console()
    if args.list:
        for group in available_groups():
            console.print(group)
        return 0
    check_output_folder(args.out)
    info = machine_info()
    console.print(
        f"[bold]impep bench[/bold] on {info.get('cpu_model', info['processor'])}, "
        f"{info['cpu_count']} cores, JAX {info.get('jax')} ({info.get('jax_backend')})"
    )
    table = make_table("group", "case", "median ms", "IQR ms", "compile s", "target ms",
                       "reference", "ref ms", "ratio", "metrics")

    def progress(case, row):
        metrics = ", ".join(f"{k}={v:.3g}" for k, v in row.get("metrics", {}).items())
        ratio = row.get("ratio")
        console.print(
            f"  {row['group']}/{row['name']}: {row['median_ms']:.3g} ms"
            + (f", {row['reference']} {row['reference_median_ms']:.3g} ms (x{ratio:.3g})"
               if ratio is not None else "")
            + (f"  [{metrics}]" if metrics else "")
        )
        table.add_row(
            row["group"], row["name"], f"{row['median_ms']:.3g}", f"{row['iqr_ms']:.2g}",
            f"{row['compile_s']:.2g}",
            "" if row.get("target_ms") is None else f"{row['target_ms']:g}",
            row.get("reference", ""),
            "" if ratio is None else f"{row['reference_median_ms']:.3g}",
            "" if ratio is None else f"{ratio:.3g}", metrics,
        )

    run_benchmarks(args.groups or None, quick=args.quick, out=args.out, progress=progress)
    console.print(table)
    console.print(f"written: {args.out / 'bench.json'} and {args.out / 'bench.md'}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``impep bench``."""
    parser = subparsers.add_parser("bench", help="benchmark kernels against references",
                                   description=__doc__)
    parser.add_argument("groups", nargs="*", metavar="GROUP",
                        help="benchmark groups to run (default: all; see --list)")
    parser.add_argument("--quick", action="store_true", help="smaller, ~1 minute run")
    parser.add_argument("--out", type=Path, default=Path("bench-output"),
                        help="folder for bench.json and bench.md (default: bench-output)")
    parser.add_argument("--list", action="store_true", help="list the groups and exit")
    parser.set_defaults(func=_run)
