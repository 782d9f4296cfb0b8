"""``impep localise WAV --calibration FILE [--json]``: where the sounds of a recording come from.

A two-channel recording (left channel = left ear) runs through the binaural processor of
Fig. 2.6 (:mod:`impep.models.frontends.binaural`) in analysis windows; for every source it detects,
the binaural sensor model (:mod:`impep.models.sensors.audition`, Fig. 2.12) with the calibration of
``impep calibrate binaural`` gives the map ``P([S_C = 1] | Z C)`` and its maximum a posteriori
cell. One line per window is printed: the MAP azimuth, elevation and distance of each source,
most salient first, and ``P(S = 1)`` there. With ``--json`` each line is one JSON object::

    {"t": 0.5, "sources": [{"azimuth_deg": 30.0, "elevation_deg": 0.0, "distance_m": 1.2,
                            "probability": 0.98}]}

``t`` is the end of the window in seconds; a window with no source (below the noise gate, or
no coherent cue) has an empty list. Azimuth is positive to the left, elevation upward (impep's
egocentric frame). A head without pinnae cannot tell front from back (Fig. 2.17): when the
MAP cell is behind and the most probable frontal cell is about as probable (at least 90 % of
its ``P(S = 1)``), the frontal one is reported.
When the calibration's distance is not informative (an HRIR set measured at one distance), the
distance reported is that of the cell containing the measurement distance.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["LocalisedSource", "LocalisationWindow", "localise", "read_wav", "register"]

#: A mirrored (front) cell at least this fraction as probable as a back MAP cell is preferred.
_FRONT_BACK_TIE = 0.9


@dataclass(frozen=True)
class LocalisedSource:
    """One source in one window: its MAP cell centre and ``P(S = 1)`` there."""

    azimuth_deg: float
    elevation_deg: float
    distance_m: float
    probability: float
    tau_s: float
    saliency: float

    def as_json(self) -> dict:
        """The four fields of the ``--json`` output."""
        return {"azimuth_deg": round(self.azimuth_deg, 3),
                "elevation_deg": round(self.elevation_deg, 3),
                "distance_m": round(self.distance_m, 4),
                "probability": round(self.probability, 6)}


@dataclass(frozen=True)
class LocalisationWindow:
    """The sources of one analysis window (most salient first)."""

    t: float
    sources: tuple[LocalisedSource, ...]
    energy_db: float
    active: bool


def read_wav(path) -> tuple[np.ndarray, np.ndarray, float]:
    """A two-channel WAV file as float ``(left, right, fs)`` in full-scale units.

    Integer samples are scaled to [-1, 1); float files are used as they are.

    Raises
    ------
    DataError
        If the file is missing, unreadable, or does not have exactly two channels.
    """
    import scipy.io.wavfile

    from impep.models.errors import DataError

    path = Path(path)
    if not path.is_file():
        raise DataError("WAV file not found", path=str(path))
    try:
        fs, data = scipy.io.wavfile.read(path)
    except (ValueError, OSError) as exc:
        raise DataError(f"cannot read WAV file: {exc}", path=str(path)) from None
    if data.ndim != 2 or data.shape[1] != 2:
        raise DataError(f"need a two-channel recording (left ear, right ear), got shape "
                        f"{data.shape}", path=str(path))
    if np.issubdtype(data.dtype, np.integer):
        info = np.iinfo(data.dtype)
        if info.min == 0:  # unsigned 8-bit WAV
            x = (data.astype(np.float64) - (info.max + 1) / 2) / ((info.max + 1) / 2)
        else:
            x = data.astype(np.float64) / float(-info.min)
    else:
        x = data.astype(np.float64)
    if x.shape[0] == 0:
        raise DataError("the WAV file has no samples", path=str(path))
    return x[:, 0], x[:, 1], float(fs)


def localise(left, right, fs: float, calibration, *, window_s: float = 0.25,
             parallel: bool = False) -> list[LocalisationWindow]:
    """Localise the sources of a two-ear recording, window by window.

    Parameters
    ----------
    left, right : array_like (n,)
        Ear signals.
    fs : float
        Their rate (Hz); any rate that carries the calibration's channels.
    calibration : models.sensors.audition.BinauralCalibration
        From ``impep calibrate binaural`` (it records its processor).
    window_s : float
        Analysis window (s); each is one processor buffer.
    parallel : bool
        Run the processor's channels on all cores.

    Returns
    -------
    list of LocalisationWindow
    """
    from impep.hardware.binaural_calibration import processor_config
    from impep.models.errors import check_range
    from impep.models.frontends.binaural import analyse
    from impep.models.sensors.audition import sound_source_map

    check_range("window_s", window_s, low=0.005, high=10.0)
    config = processor_config(calibration, fs)
    grid = calibration.grid
    frames = analyse(left, right, fs, buffer_s=window_s, config=config, parallel=parallel)
    windows = []
    for frame in frames:
        sources = []
        for cue in frame.cues:
            result = sound_source_map(grid, calibration, cue.z)
            k, i, j = _resolve_ties(grid, calibration, result)
            rho, theta, phi = (float(c) for c in grid.cell_center(k, i, j))
            sources.append(LocalisedSource(
                azimuth_deg=math.degrees(theta), elevation_deg=math.degrees(phi),
                distance_m=rho, probability=float(result.probability[k, i, j]),
                tau_s=cue.tau, saliency=cue.saliency))
        windows.append(LocalisationWindow(t=frame.t, sources=tuple(sources),
                                          energy_db=frame.energy_db, active=frame.active))
    return windows


def _resolve_ties(grid, calibration, result) -> tuple[int, int, int]:
    """The MAP cell, moved to the front in a front-back near-tie and, when the calibration's
    distance is not informative, to the distance cell of the measurements."""
    k, i, j = result.cell
    p = result.probability
    _, theta, _ = grid.cell_center(k, i, j)
    if abs(float(theta)) > math.pi / 2:
        front = np.abs(grid.cell_centers()[1]) <= math.pi / 2
        if front.any():
            best = np.where(front, p, -np.inf)
            candidate = tuple(int(c) for c in np.unravel_index(int(np.argmax(best)), p.shape))
            if p[candidate] >= _FRONT_BACK_TIE * p[k, i, j]:
                k, i, j = candidate
    meta = calibration.meta
    if not meta.get("distance_informative", True) and "hrir_distance_m" in meta:
        measured = int(grid.distance_index(float(meta["hrir_distance_m"])))
        if 0 <= measured < grid.n_distance and p[measured, i, j] >= p[k, i, j]:
            k = measured
    return int(k), int(i), int(j)


def _run(args: argparse.Namespace) -> int:
    from impep.models.sensors.audition import BinauralCalibration

    calibration = BinauralCalibration.load(args.calibration)
    left, right, fs = read_wav(args.wav)
    windows = localise(left, right, fs, calibration, window_s=args.window_s)
    if not args.json:
        meta = calibration.meta
        print(f"{args.wav}: {len(left) / fs:.2f} s at {fs:g} Hz; calibration {args.calibration}")
        if not meta.get("distance_informative", True):
            print(f"  note: {meta.get('distance_note', 'distance is not informative')}")
    for window in windows:
        if args.json:
            print(json.dumps({"t": round(window.t, 6),
                              "sources": [s.as_json() for s in window.sources]}), flush=True)
            continue
        if not window.sources:
            reason = "below the noise gate" if not window.active else "no coherent source"
            print(f"t={window.t:7.2f} s  -- ({reason}, {window.energy_db:.1f} dB)")
            continue
        parts = [f"#{n + 1} az {s.azimuth_deg:+6.1f} deg, el {s.elevation_deg:+5.1f} deg, "
                 f"{s.distance_m:.2f} m, P(S=1)={s.probability:.3f}"
                 for n, s in enumerate(window.sources)]
        print(f"t={window.t:7.2f} s  " + "; ".join(parts))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``impep localise``."""
    parser = subparsers.add_parser("localise", help="localise the sound sources of a recording",
                                   description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("wav", type=Path, metavar="WAV",
                        help="two-channel recording (left channel = left ear)")
    parser.add_argument("--calibration", type=Path, required=True, metavar="FILE",
                        help="binaural calibration from `impep calibrate binaural`")
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    parser.add_argument("--window-s", type=float, default=0.25,
                        help="analysis window, s (default 0.25)")
    parser.set_defaults(func=_run)
