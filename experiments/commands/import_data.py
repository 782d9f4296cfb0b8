"""``impep import eyetracking SRC --format F --data D --participant L --task T --run N``.

Reads a tracker's own log -- EyeLink EDF (through eyelinkio) or ASC, a Tobii Pro Lab
TSV export, a Pupil Labs Core or Neon export folder -- and writes it into the BIDS dataset D as
eye-tracking data laid out like impep's own free-viewing recordings
(``sub-L/ses-S/beh/..._run-N_recording-eye1_physio.tsv.gz`` with its sidecar and
``..._physioevents.tsv.gz``: the tracker's fixations, saccades, blinks and messages; one
recording per eye of a binocular log). Every sample is kept, in order, invalid ones as n/a.

The screen: the file's resolution where it gives one (EyeLink DISPLAY_COORDS / GAZE_COORDS,
Tobii's recording resolution), else --screen-resolution; the visible width and the viewing
distance from --screen-width-cm and --screen-distance-cm (required for gaze on a screen; the
height follows from the resolution unless --screen-height-cm is given). A value the file has
and the options contradict is refused, naming both.

Unknown lines of an ASC file are counted by their first word, printed here and kept in the
sidecar (``ImportedFrom.UnknownLines``). Bad input is one line, FILE:LINE: reason, exit 2.
"""

from __future__ import annotations

import argparse
import re
import time
from pathlib import Path

from impep.analysis.tracker_log import FORMATS
from impep.experiments.commands._types import dataset_folder

__all__ = ["register", "resolution"]


def resolution(text: str) -> tuple[int, int]:
    """``1920x1080`` -> ``(1920, 1080)``."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if match is None:
        raise argparse.ArgumentTypeError(f"must be WIDTHxHEIGHT in pixels (1920x1080), got "
                                         f"{text!r}")
    return int(match[1]), int(match[2])


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _eyetracking(args: argparse.Namespace) -> int:
    from impep.analysis.eyetrackers import read_tracker_log
    from impep.experiments.eyetracking_import import ScreenOptions, import_tracker_log

    started = time.perf_counter()
    log = read_tracker_log(args.src, args.format)
    parsed = time.perf_counter() - started
    result = import_tracker_log(
        log, args.data, args.participant, args.session, args.task, args.run,
        screen=ScreenOptions(args.screen_width_cm, args.screen_height_cm,
                             args.screen_distance_cm, args.screen_resolution),
        clock_offset_s=args.clock_offset_s)
    points = log.recordings[0].n_samples  # sample times (one line of an ASC file each)
    eyes = "+".join(r.eye for r in log.recordings)
    print(f"{args.src}: {log.fmt}, {log.manufacturer} {log.model}".rstrip()
          + f", {log.sampling_frequency_hz:g} Hz, {eyes}; {points} sample times read in "
          f"{parsed:.2f} s ({points / max(parsed, 1e-9):,.0f}/s)")
    root = Path(args.data)
    for (label, count), recording in zip(result.samples.items(), log.recordings, strict=True):
        physio = next(p for p in result.files
                      if p.name.endswith(f"recording-{label}_physio.tsv.gz"))
        print(f"  {label} ({recording.eye}): {count} samples, {result.invalid[label]} n/a -> "
              f"{physio.relative_to(root) if physio.is_relative_to(root) else physio}")
    events = ", ".join(f"{n} {kind}" for kind, n in result.events.items()) or "none"
    print(f"  events: {events}")
    unknown = sum(result.unknown_lines.values())
    if unknown:
        kinds = ", ".join(f"{word} x{n} (first at line {log.unknown_first_line[word]})"
                          for word, n in result.unknown_lines.items())
        print(f"  unknown lines: {unknown} ({kinds}); counted in the sidecar's "
              "ImportedFrom.UnknownLines")
    else:
        print("  unknown lines: 0")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``impep import eyetracking``."""
    parser = subparsers.add_parser(
        "import", help="import data recorded by other software (eye-tracker logs) as BIDS",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    what = parser.add_subparsers(dest="what", metavar="eyetracking", required=True)
    eye = what.add_parser("eyetracking", help="an eye tracker's log -> BIDS eye-tracking",
                          description=__doc__,
                          formatter_class=argparse.RawDescriptionHelpFormatter)
    eye.add_argument("src", metavar="SRC", help="the log file (a folder for pupil-csv)")
    eye.add_argument("--format", required=True, choices=FORMATS)
    eye.add_argument("--data", required=True, metavar="DATASET", type=dataset_folder,
                     help="BIDS dataset root")
    eye.add_argument("--participant", required=True, metavar="LABEL")
    eye.add_argument("--session", default="1", metavar="LABEL", help="default: 1")
    eye.add_argument("--task", required=True, metavar="TASK")
    eye.add_argument("--run", required=True, type=int, metavar="N")
    eye.add_argument("--screen-width-cm", type=_positive, metavar="W")
    eye.add_argument("--screen-height-cm", type=_positive, metavar="H")
    eye.add_argument("--screen-distance-cm", type=_positive, metavar="D")
    eye.add_argument("--screen-resolution", type=resolution, metavar="WxH",
                     help="pixels, when the file does not give them")
    eye.add_argument("--clock-offset-s", type=float, metavar="S",
                     help="session time = tracker time + S (written as StartTime)")
    eye.set_defaults(func=_eyetracking)
