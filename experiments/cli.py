"""The ``impep`` command line.

Sub-commands live one per module in :mod:`impep.experiments.commands` and are discovered at
start-up;
each module's ``register(subparsers)`` adds its parser. Errors of impep's own types
(:class:`impep.models.errors.ImpepError`) are printed as one line on stderr, without a traceback,
and
the process exits with status 2; argparse usage errors also exit 2; Ctrl-C exits 130 after the
command has saved what it recorded.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from collections.abc import Sequence

from impep import version
from impep.models.errors import ImpepError

__all__ = ["build_parser", "main"]

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every discovered sub-command."""
    import impep.experiments.commands as commands

    parser = argparse.ArgumentParser(
        prog="impep",
        description=(
            "impep: Bayesian models of 3D structure and motion perception (Ferreira 2010) for "
            "psychophysics experiments, model fits and the IMPEP robot head."
        ),
    )
    parser.add_argument("--version", action="version", version=f"impep {version()}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"impep.experiments.commands.{info.name}")
        module.register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI and return its exit status (the console script exits with it)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return EXIT_USAGE
    try:
        status = args.func(args)
    except ImpepError as exc:
        status = getattr(exc, "exit_status", EXIT_USAGE)
        word = "stopped" if status == EXIT_INTERRUPTED else "error"
        print(f"impep {args.command}: {word}: {exc}", file=sys.stderr)
        return status
    except OSError as exc:  # a path the user gave that the system refused (exists, not a dir)
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"impep {args.command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"impep {args.command}: interrupted; everything recorded so far is saved",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_OK if status is None else int(status)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
