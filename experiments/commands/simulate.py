"""``impep simulate SCENARIO``: an active-perception session on the simulated IMPEP head.

The closed loop of Fig. 4.5 (thesis chs 4-5) runs in simulated time in a virtual room
(``impep.stimuli.vr`` scenario: two-speakers, session-1, walker, ...): stereo, binaural and inertial
front-ends, the sensor models, the BVM, the gaze hierarchy of ch. 5 with the parameters of a
session protocol (``--protocol``, default session 1: baseline priorities) and fixations with
saccadic suppression. The run folder gets the gaze time line, the fixation list, occupancy
snapshots at every gaze shift and per-stage timings (BIDS-style TSV + JSON), ``run.json`` (the
replay recipe, the summary and the list of recorded step files) and, with ``--rerun``, a rerun
recording. A run folder holds one run: an earlier run in it is replaced only with
``--overwrite``. The summary lists the
people of the scene that were fixated, the loop rate and the time per stage.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["register"]

#: Simulated seconds when ``--seconds`` is not given: both speakers of two-speakers have spoken.
DEFAULT_SECONDS = 12.0

#: The ``--coarse`` map: 2 x 4 degree cells, 8 distances (a quick look; the thesis uses 1 x 2).
COARSE_GRID = {"n_distance": 8, "rho_min": 1.0, "rho_max": 2.5, "d_theta_deg": 2.0,
               "d_phi_deg": 4.0, "epsilon": 0.002}


def _run(args: argparse.Namespace) -> int:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from impep.experiments.active_perception import (
        check_run_folder,
        load_session,
        perception_config,
        run_active_session,
        simulated_rig,
        simulator_calibration,
    )
    from impep.experiments.commands._console import console as make_console
    from impep.models.errors import ConfigError
    from impep.stimuli.vr import scenario_names

    if args.scenario not in scenario_names():
        raise ConfigError(f"unknown scenario {args.scenario!r}; choose one of "
                          f"{scenario_names()}")
    overrides: dict = {"scenario": args.scenario}
    if args.seed is not None:
        if args.seed < 0:
            raise ConfigError(f"--seed must be >= 0, got {args.seed}")
        overrides["seed"] = args.seed
    if args.coarse:
        overrides["grid"] = COARSE_GRID
    protocol = load_session(args.protocol, **overrides)
    seconds = DEFAULT_SECONDS if args.seconds is None else args.seconds
    if not seconds > 0:
        raise ConfigError(f"--seconds must be > 0, got {seconds}")
    out = args.out or Path("simulate-output") / f"{protocol.name}-{args.scenario}"
    check_run_folder(out, overwrite=args.overwrite)  # before the calibration, not after it
    console = make_console(stderr=True)
    interactive = sys.stderr.isatty()
    console.print(f"[bold]{protocol.title}[/bold] in {args.scenario!r}, {seconds:g} simulated "
                  f"s, seed {protocol.seed}")
    with Progress(TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn(),
                  console=console, disable=not interactive, transient=True) as progress:
        task = progress.add_task("binaural calibration", total=None)
        calibration = None
        if protocol.stages.audition:
            calibration = simulator_calibration(
                protocol.audio, seed=protocol.seed,
                progress=lambda done, total: progress.update(task, completed=done,
                                                             total=total))
        progress.update(task, description="active perception", completed=0, total=seconds)
        rig = simulated_rig(protocol)
        config = perception_config(protocol, calibration=calibration)
        result = run_active_session(protocol, rig, config, out, seconds=seconds, record=args.record,
                             rerun=args.rerun, overwrite=args.overwrite,
                             progress=lambda done, total: progress.update(task,
                                                                          completed=done))
    s = result.summary
    print(f"run folder: {result.folder}")
    print(f"  {protocol.name} ({protocol.hierarchy.preset}) in {args.scenario}: "
          f"{s['simulated_s']:g} simulated s, {s['steps']} BVM steps at {s['bvm_rate_hz']:g} Hz,"
          f" seed {s['seed']}, {s['cells']} cells")
    people = s["first_fixation_s"]
    if people:
        seen = ", ".join(f"{name} at {t:.2f} s" if t is not None else f"{name} never"
                         for name, t in people.items())
        print(f"  fixated: {len(s['people_fixated'])} of {len(people)} people ({seen}); "
              f"{s['fixations']} gaze shifts")
    print(f"  loop: {s['loop_rate_hz']:.2f} steps per wall second ({s['wall_s']:.1f} s wall, "
          f"simulation rendering included)")
    stages = ", ".join(f"{name} {ms:.1f}" for name, ms in s["stage_ms"].items()
                       if name != "total")
    print(f"  stage ms per step: {stages}; perceive total {s['stage_ms']['total']:.1f}")
    for gap in s["device_gaps"]:
        print(f"  device gap: {gap['device']} from {gap['from']:.2f} s ({gap['error']})")
    if args.rerun is not None:
        print(f"  rerun recording: {args.rerun}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``impep simulate``."""
    parser = subparsers.add_parser(
        "simulate", help="run an active-perception session on the simulated head",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenario", metavar="SCENARIO",
                        help="virtual room (two-speakers, session-1, walker, one-speaker, ...)")
    parser.add_argument("--protocol", default="impep-session-1",
                        help="session protocol: impep-session-1..5, 1..5, or a TOML file "
                             "(default impep-session-1, baseline priorities)")
    parser.add_argument("--seconds", type=float, default=None,
                        help=f"simulated seconds (default {DEFAULT_SECONDS:g})")
    parser.add_argument("--out", type=Path, default=None,
                        help="run folder, missing or empty (default "
                             "simulate-output/<protocol>-<scenario>)")
    parser.add_argument("--overwrite", "--force", action="store_true", dest="overwrite",
                        help="replace the earlier run in the run folder (kept until the new "
                             "run has ended)")
    parser.add_argument("--rerun", type=Path, default=None, metavar="OUT.rrd",
                        help="also write a rerun recording")
    parser.add_argument("--seed", type=int, default=None,
                        help="seed of the simulation and the filters (default: the protocol's)")
    parser.add_argument("--record", action="store_true",
                        help="save every step's measurements for exact replay")
    parser.add_argument("--coarse", action="store_true",
                        help="2 x 4 degree map cells instead of the protocol's (faster)")
    parser.set_defaults(func=_run)
