"""``impep protocol check FILE...`` and ``impep protocol schema --out DIR``.

A lab writes its own experiments, not only the thesis's. ``check`` validates protocol files of
any kind (psychophysics, free-viewing-vr, active-perception) without running them: one line per
file, ``FILE: ok (kind, what it holds)`` or ``FILE:LINE: field: reason`` for its first problem,
and exit status 2 when any file has one. ``schema`` writes the JSON Schema of each kind
(``impep-<kind>.schema.json``, from the pydantic models), which TOML editors use to complete
and check a protocol file whose first line names it: ``#:schema ./impep-psychophysics.schema.json``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from impep.experiments.protocol_kinds import ProtocolProblem, check_protocol, write_schemas
from impep.models.files import check_output_folder

__all__ = ["register", "summary"]


def summary(kind: str, protocol: Any) -> str:
    """What a valid protocol holds, in a few words."""
    if kind == "psychophysics":
        from impep.experiments.trials import make_trial_list

        n = len(make_trial_list(protocol, protocol.seed))
        return f"psychophysics, task {protocol.task}, {n} trials"
    if kind == "free-viewing-vr":
        return f"free-viewing-vr, task {protocol.task}, {len(protocol.trials)} rooms"
    return f"active-perception, scenario {protocol.scenario}, {protocol.seconds:g} s"


def _check(args: argparse.Namespace) -> int:
    failed = 0
    for name in args.files:
        result = check_protocol(name)
        if isinstance(result, ProtocolProblem):
            failed += 1
            print(str(result), file=sys.stderr)
        else:
            print(f"{name}: ok ({summary(*result)})")
    return 2 if failed else 0


def _schema(args: argparse.Namespace) -> int:
    out = check_output_folder(args.out)
    for path in write_schemas(out):
        print(path)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``impep protocol check`` and ``impep protocol schema``."""
    parser = subparsers.add_parser(
        "protocol", help="check protocol files of any kind, or write their JSON Schemas",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    what = parser.add_subparsers(dest="what", metavar="check|schema", required=True)
    check = what.add_parser("check", help="validate protocol files without running them")
    check.add_argument("files", nargs="+", metavar="FILE",
                       help="protocol TOML files (or names of shipped protocols)")
    check.set_defaults(func=_check)
    schema = what.add_parser("schema", help="write the JSON Schema of each protocol kind")
    schema.add_argument("--out", metavar="DIR", type=Path, required=True)
    schema.set_defaults(func=_schema)
