"""``impep run``: run a protocol with a person or a simulated observer, into a BIDS dataset.

    impep run PROTOCOL --participant 01 [--session 1] [--backend NAME] [--data DIR] [--seed N]
              [--resume]
    impep run PROTOCOL --backend simulated --participants 12     (a whole simulated study)
    impep run PROTOCOL --participant 01 --backend window|browser [--backend-option NAME=VALUE]
    impep run free-viewing-vr --participant 01      (sec. 6.2.1 free viewing, window backend)

PROTOCOL is a protocol file or the name of a shipped protocol (``--list-protocols``). Every
trial is written and fsync'ed when it ends; after Ctrl-C, a crash or ``kill -9``, the same
command with ``--resume`` continues at the first unfinished trial with the saved trial list (a
finished session is reported and left alone; a different protocol or seed is refused, and so
is a trial list, protocol copy or recorded file changed since impep wrote it). The
context experiments take each subject's most ambiguous orientation from their pre-run; with the
simulated backend a missing pre-run is run first. A progress bar advances per trial, and a
one-screen summary ends the run.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from impep.experiments.commands._types import dataset_folder, positive_int, seed

__all__ = ["register"]


def _age(text: str) -> int:
    from impep.experiments.data import MAX_AGE_YEARS

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number of years, got {text!r}") \
            from None
    if not 0 <= value <= MAX_AGE_YEARS:
        raise argparse.ArgumentTypeError(f"must be in [0, {MAX_AGE_YEARS}] years, got {value}")
    return value


def _default_backend() -> str:
    from impep.experiments.backends import available_backends
    from impep.models.errors import ConfigError

    available = available_backends()
    if "window" in available:
        return "window"
    raise ConfigError("no presentation backend for people is installed (window/browser); "
                      f"name one with --backend (available: {', '.join(available)}); "
                      "--backend simulated lets a model observer answer")


def _options(args: argparse.Namespace) -> dict:
    options = {}
    if args.time_scale is not None:
        options["time_scale"] = args.time_scale
    for name in ("replay_from", "replay_participant", "replay_session"):
        value = getattr(args, name)
        if value is not None:
            options[name] = str(value)
    for item in getattr(args, "backend_option", None) or []:
        from impep.models.errors import ConfigError

        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise ConfigError(f"--backend-option must be NAME=VALUE, got {item!r}")
        options[name.strip().replace("-", "_")] = value.strip()
    return options


class _Progress:
    """Per-trial progress bars (rich), fed by the runner's events."""

    def __init__(self, console, enabled: bool):
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )

        self.console = console
        self.progress = Progress(TextColumn("{task.description}"), BarColumn(),
                                 MofNCompleteColumn(), TextColumn("{task.fields[last]}"),
                                 TimeElapsedColumn(), console=console, disable=not enabled,
                                 transient=False)
        self.tasks: dict[str, int] = {}
        self.current = None

    def __enter__(self):
        self.progress.__enter__()
        return self

    def __exit__(self, *exc):
        return self.progress.__exit__(*exc)

    def __call__(self, kind: str, info) -> None:
        if kind == "session":
            protocol = info["protocol"]
            label = f"sub-{info['participant']} ses-{info['session']} {protocol.name}"
            done = info["n_trials"] - info["remaining"]
            self.current = self.progress.add_task(label, total=info["n_trials"],
                                                  completed=done, last="")
            if info["resumed"]:
                self.console.print(f"resuming {label} at trial {done + 1} of "
                                   f"{info['n_trials']}"
                                   + (f" ({len(info['interrupted'])} interrupted attempt(s) "
                                      "marked in the journal)" if info["interrupted"] else ""))
        elif kind == "trial" and self.current is not None:
            timeline = info["timeline"]
            self.progress.update(self.current, completed=info["done"],
                                 last=f"A {timeline.percent_a:4.1f}%  B "
                                      f"{timeline.percent_b:4.1f}%")
        elif kind == "dependency":
            choice = info["choice"]
            self.console.print(f"{choice.factor} from {choice.protocol} ({choice.source}): "
                               f"{choice.level} (most balanced coherent/incoherent time)")


def _norm_caption(report: str) -> str:
    """What the ``norm`` column is for a protocol's report.

    Thesis Fig. 3.4 defines ``(%Left Audio - %Right Audio) / (%Left + %Right)`` for the
    auditory direction report only (A = key Q = right-to-left, i.e. leftward motion); in the
    coherence reports A and B mean coherent and incoherent, so the same formula is not
    Fig. 3.4's index there.

    Examples
    --------
    >>> _norm_caption("visual_coherence")
    'norm = (coherent - incoherent) / (coherent + incoherent) time'
    """
    if report == "audio_direction":
        return "norm = (%Left - %Right) / (%Left + %Right), A = leftward: as Fig. 3.4"
    return "norm = (coherent - incoherent) / (coherent + incoherent) time"


def _condition_table(title: str, rows, factors, count: str = "n", *, norm: str):
    from rich import box
    from rich.table import Table

    table = Table(title=title, title_justify="left", box=box.SIMPLE_HEAD, padding=(0, 1),
                  caption=f"{norm}; sw = A/B switches per trial", caption_justify="left")
    short = {"orientation": "orientation", "visual_direction": "visual", "audio_motion": "audio"}
    for name in factors:
        table.add_column(short.get(name, name), overflow="fold")
    for name in (count, "%A", "%B", "%both", "%none", "sw", "norm"):
        table.add_column(name, justify="right", overflow="fold")

    def fmt(value, digits=1):
        return "n/a" if value is None or value != value else f"{value:.{digits}f}"

    for row in rows:
        table.add_row(*[str(row[f]) for f in factors], str(row["n_trials"]),
                      fmt(row["percent_a"]), fmt(row["percent_b"]), fmt(row["percent_both"]),
                      fmt(row["percent_none"]), fmt(row["switches"]),
                      fmt(row["a_minus_b_normalised"], 3))
    return table


def _print_session(console, result, protocol, dataset_root: Path) -> None:
    response = protocol.response
    status = ("already finished: nothing to do" if result.already_finished else
              f"{result.recorded_now} trial(s) recorded now, {result.summary.n_trials} of "
              f"{result.n_trials} in the session")
    console.print(f"[bold]{protocol.name}[/bold] sub-{result.participant} ses-{result.session}: "
                  f"{status}")
    console.print(f"A = {response.meaning_a} ({response.key_a.upper()}), B = "
                  f"{response.meaning_b} ({response.key_b.upper()}); seed {result.seed}")
    if result.dependency is not None:
        d = result.dependency
        console.print(f"{d.factor} {d.level} chosen from {d.protocol} ({d.source})")
    if result.interrupted:
        console.print(f"{len(result.interrupted)} interrupted attempt(s) kept in the journal: "
                      + ", ".join(f"trial {i['trial']} attempt {i['attempt']}"
                                  for i in result.interrupted[:6]))
    if not result.plan_checked:
        console.print("note: this session was begun by an impep that did not digest its trial "
                      "list and protocol copy; their number of trials, seed and protocol hash "
                      "were checked, their contents could not be")
    factors = list(result.summary.factors)
    console.print(_condition_table("per condition", result.summary.by_condition, factors,
                                   norm=_norm_caption(response.report)))
    overall = result.summary.overall
    console.print(f"overall: A {overall['percent_a']:.1f}%, B {overall['percent_b']:.1f}%, "
                  f"none {overall['percent_none']:.1f}%, {overall['switches']:.1f} switches "
                  "per trial")
    console.print(f"data: {result.folder}  (dataset {dataset_root})")


def _print_study(console, results, protocol, dataset_root: Path) -> None:
    from rich import box
    from rich.table import Table

    from impep.experiments.responses import summarise

    table = Table(title=f"{protocol.name}: {len(results)} simulated participants",
                  title_justify="left", box=box.SIMPLE_HEAD)
    for name in ("participant", "observer seed", "trials", "chosen", "% A", "% B", "% none"):
        table.add_column(name, justify="left" if name in ("participant", "chosen") else "right",
                         overflow="fold")
    rows = []
    for r in results:
        overall = r.summary.overall
        table.add_row(f"sub-{r.participant}", str((r.observer or {}).get("seed", "n/a")),
                      f"{r.summary.n_trials}/{r.n_trials}",
                      r.dependency.level if r.dependency else "-",
                      f"{overall['percent_a']:.1f}", f"{overall['percent_b']:.1f}",
                      f"{overall['percent_none']:.1f}")
        for row in r.summary.by_condition:
            rows.append(row)
    console.print(table)
    factors = list(protocol.factors)
    # mean over participants of their per-condition means (the repeated-measures layout)
    group = summarise(rows, factors, levels={n: f.levels for n, f in protocol.factors.items()})
    response = protocol.response
    console.print(_condition_table("group means per condition (mean of participant means)",
                                   group.by_condition, factors, count="subj",
                                   norm=_norm_caption(response.report)))
    console.print(f"data: {dataset_root}")


def _run(args: argparse.Namespace) -> int:
    from impep.experiments.backends import available_backends
    from impep.experiments.commands._console import console as make_console
    from impep.experiments.free_viewing import FreeViewingProtocol
    from impep.experiments.free_viewing_session import run_from_cli
    from impep.experiments.protocol import PROTOCOL_KINDS, Protocol, shipped_protocols
    from impep.experiments.protocol_kinds import load_any_protocol
    from impep.experiments.runner import run_session, run_study
    from impep.models.errors import ConfigError

    console = make_console()

    if args.list_protocols:
        for name in shipped_protocols():
            try:
                loaded = load_any_protocol(name)  # dispatched on the file's kind
                if isinstance(loaded, Protocol | FreeViewingProtocol):
                    console.print(f"{name}: {loaded.title}")
                else:  # ch. 5 sessions on the IMPEP head
                    console.print(f"{name}: active-perception session; run it with "
                                  f"`impep simulate SCENARIO --protocol {name}`")
            except Exception as exc:  # noqa: BLE001 - listing must go on; the reason is shown
                console.print(f"{name}: [red]invalid[/red] ({exc})")
        return 0
    if args.list_backends:
        from impep.experiments.backends import PLUGIN_ERRORS

        for name, description in available_backends().items():
            console.print(f"{name}: {description}")
        for where, error in PLUGIN_ERRORS.items():
            console.print(f"-- {where} failed to load: {error}")
        return 0
    if args.protocol is None:
        raise ConfigError("PROTOCOL is required (a file or a shipped name; see "
                          "--list-protocols)")
    if (args.participant is None) == (args.participants is None):
        raise ConfigError("give either --participant LABEL (one session) or --participants N "
                          "(a simulated study)")
    protocol = load_any_protocol(args.protocol)  # one loader, dispatched on the file's kind
    if isinstance(protocol, FreeViewingProtocol):  # sec. 6.2.1: its own session
        return run_from_cli(args, console)
    if not isinstance(protocol, Protocol):
        raise ConfigError(f"{args.protocol} is an active-perception session; run it with "
                          f"`{PROTOCOL_KINDS['active-perception']}`")
    backend = args.backend or ("simulated" if args.participants else _default_backend())
    options = _options(args)
    info = {"age": args.age, "sex": args.sex}
    dataset_root = Path(args.data)
    if backend in ("simulated", "replay") and (args.age is not None or args.sex is not None):
        raise ConfigError(f"--age/--sex describe a person; with --backend {backend} the "
                          "answers come from a simulated observer or a recording")
    if args.first_participant is not None and args.participants is None:
        raise ConfigError("--first-participant numbers the labels of a simulated study; it "
                          "needs --participants N")
    with _Progress(console, enabled=not args.no_progress) as progress:
        if args.participants is not None:
            if backend != "simulated":
                raise ConfigError(f"--participants runs a simulated study; it needs --backend "
                                  f"simulated, got {backend!r}")
            results = run_study(protocol, dataset_root=dataset_root,
                                n_participants=args.participants, seed=args.seed,
                                session=args.session, resume=args.resume,
                                backend_options=options, first=args.first_participant or 1,
                                durable=args.fsync, on_event=progress)
        else:
            result = run_session(protocol, dataset_root=dataset_root,
                                 participant=args.participant, session=args.session,
                                 backend=backend, backend_options=options, seed=args.seed,
                                 resume=args.resume, run_dependencies=backend == "simulated",
                                 participant_info=info, durable=True if args.fsync else None,
                                 on_event=progress)
    if args.participants is not None:
        _print_study(console, results, protocol, dataset_root)
    else:
        _print_session(console, result, protocol, dataset_root)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``impep run``."""
    parser = subparsers.add_parser(
        "run", help="run a protocol (a person or a simulated observer) into a BIDS dataset",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("protocol", nargs="?", metavar="PROTOCOL",
                        help="protocol file or shipped protocol name")
    who = parser.add_mutually_exclusive_group()
    who.add_argument("--participant", metavar="LABEL",
                     help="pseudonymous participant label (letters and digits, e.g. 01)")
    who.add_argument("--participants", type=positive_int, metavar="N",
                     help="run a whole simulated study of N participants (labels 01..N)")
    parser.add_argument("--session", default="1", metavar="LABEL",
                        help="session label (default: 1)")
    parser.add_argument("--backend", metavar="NAME",
                        help="presentation backend: simulated, replay, or a registered one "
                             "(see --list-backends; default: window when installed)")
    parser.add_argument("--data", default="data", metavar="DIR", type=dataset_folder,
                        help="BIDS dataset root (default: ./data)")
    parser.add_argument("--seed", type=seed, metavar="N",
                        help="session seed (a study's base seed with --participants); default:"
                             " derived from the protocol's seed and the labels")
    parser.add_argument("--resume", action="store_true",
                        help="continue an interrupted session at its first unfinished trial "
                             "(with its saved seed and trial list; a finished session is "
                             "reported and left alone)")
    parser.add_argument("--fsync", action="store_true",
                        help="fsync every trial also with the simulated backend (always done "
                             "for people)")
    parser.add_argument("--time-scale", type=float, metavar="X",
                        help="simulated backend: wall-clock seconds per stimulus second "
                             "(default 0: as fast as possible; 1: real time)")
    parser.add_argument("--replay-from", type=Path, metavar="DATASET",
                        help="replay backend: dataset whose recorded time lines are replayed")
    parser.add_argument("--replay-participant", metavar="LABEL",
                        help="replay backend: recorded participant (default: --participant)")
    parser.add_argument("--replay-session", metavar="LABEL",
                        help="replay backend: recorded session (default: --session)")
    parser.add_argument("--backend-option", action="append", metavar="NAME=VALUE",
                        help="an option of the presentation backend, repeatable (window: "
                             "fullscreen, pacing, allow_refresh_mismatch, require_audio, ...; "
                             "browser: open_browser, port, allow_inexact_timing, ...)")
    parser.add_argument("--first-participant", type=positive_int, default=None, metavar="K",
                        help="with --participants: number of the first label (default 1)")
    parser.add_argument("--age", type=_age, metavar="YEARS",
                        help="a person's age, 0 to 120 years (not for simulated runs)")
    parser.add_argument("--sex", choices=("M", "F", "O"), help="participant's sex")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--list-protocols", action="store_true",
                        help="list the shipped protocols and exit")
    parser.add_argument("--list-backends", action="store_true",
                        help="list the presentation backends and exit")
    parser.set_defaults(func=_run)
