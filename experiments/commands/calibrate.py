"""``impep calibrate``: calibration procedures of the IMPEP head (thesis sec. 4.2.3).

Each procedure is a sub-command with its own options; ``impep calibrate binaural --hrir
SET.sofa --out cal.npz`` is the virtual binaural calibration: broadband noise convolved with a
published HRIR set at positions inside every cell of the auditory grid stands in for the
loudspeaker of Fig. 4.11, and the binaural processor's Z vectors per cell give the normal
distributions of eqs 4.9a-d, written as an ``.npz`` file that ``impep localise`` reads.
``impep calibrate stereo`` (chessboard pairs -> intrinsics, R, T, rectification, sigma_min) and
``impep calibrate camera-imu`` (vertical chessboards + gravity -> eqs 4.7-4.8) are in
:mod:`impep.experiments.commands._calibrate_vision`; ``impep calibrate binaural-head`` (Fig. 4.11: a
fixed loudspeaker and the head turning, on the simulated or the real head) in
:mod:`impep.experiments.commands._calibrate_binaural_head`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from impep.experiments.commands._types import seed

__all__ = ["register"]


def _binaural(args: argparse.Namespace) -> int:
    from rich.progress import Progress

    from impep.hardware.binaural_calibration import virtual_calibration
    from impep.models.bvm import BVMConfig
    from impep.models.errors import ConfigError
    from impep.models.files import check_writable
    from impep.stimuli.spatial import HRIRSet

    if args.hrir is None:
        raise ConfigError("give --hrir SET.sofa (the head-based procedure of Fig. 4.11 needs "
                          "the IMPEP head)")
    check_writable(args.out, overwrite=args.force)  # before the calibration runs
    hrirs = HRIRSet.from_sofa(args.hrir)
    grid = BVMConfig(n_distance=args.n_distance, rho_min=args.rho_min, rho_max=args.rho_max,
                     d_theta_deg=args.d_theta_deg, d_phi_deg=args.d_phi_deg,
                     phi_range_deg=(args.phi_min_deg, args.phi_max_deg), log_unit=args.log_unit)
    options = {"n_channels": args.channels, "f_lo": args.f_lo}
    if args.f_hi is not None:
        options["f_hi"] = args.f_hi
    with Progress(transient=True, disable=not sys.stderr.isatty()) as progress:
        task = progress.add_task("calibrating cells", total=None)

        def report(done: int, total: int) -> None:
            progress.update(task, completed=done, total=total)

        calibration = virtual_calibration(
            hrirs, grid, duration_s=args.duration_s, level_db=args.level_db, rng=args.seed,
            symmetric=args.symmetric, fs=args.fs, positions=args.positions,
            per_cell=args.per_cell, progress=report, **options)
    calibration.meta["hrir_file"] = str(args.hrir)
    out = calibration.save(args.out, overwrite=args.force)
    meta = calibration.meta
    print(f"binaural calibration written to {out}")
    print(f"  HRIR set: {args.hrir} ({meta['hrir_directions']} directions, "
          f"{meta['hrir_fs_hz']:g} Hz, measured at {meta['hrir_distance_m']:g} m)")
    print(f"  auditory grid: {grid.n_distance} distances x {grid.shape[1]} azimuths x "
          f"{grid.shape[2]} elevations; {int(calibration.calibrated.sum())} of {grid.n_cells} "
          f"cells calibrated from {int(calibration.n_measurements.sum())} measurement vectors"
          + (" (front-left quadrant, mirrored)" if args.symmetric else ""))
    print(f"  processor: {calibration.n_channels} channels "
          f"{calibration.frequencies_hz[0]:.0f}-{calibration.frequencies_hz[-1]:.0f} Hz at "
          f"{meta['processor_fs_hz']:g} Hz; noise seed {args.seed}")
    print(f"  note: {meta['distance_note']}; near-field ILD cues carry no distance information")
    return 0


def _add_binaural(procedures: argparse._SubParsersAction) -> None:
    parser = procedures.add_parser(
        "binaural", help="binaural calibration (eqs 4.9a-d) from an HRIR set",
        description="Virtual binaural calibration (sec. 4.2.3): noise convolved with an HRIR "
                    "set at positions inside every cell of the auditory grid -> binaural "
                    "processor -> Z vectors per cell -> normal distributions of eqs 4.9a-d.")
    parser.add_argument("--hrir", type=Path, metavar="SET.sofa",
                        help="HRIR set (SOFA, SimpleFreeFieldHRIR)")
    parser.add_argument("--out", type=Path, required=True, metavar="CAL.npz",
                        help="calibration file to write")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing calibration file (default: refuse)")
    grid = parser.add_argument_group("auditory grid (log-spherical, sec. 2.3.1)")
    grid.add_argument("--n-distance", type=int, default=4, help="distance cells (default 4)")
    grid.add_argument("--rho-min", type=float, default=0.5, help="nearest distance, m")
    grid.add_argument("--rho-max", type=float, default=3.0, help="farthest distance, m")
    grid.add_argument("--log-unit", type=float, default=0.01,
                      help="unit u of the log-spherical distance partition, m (default 0.01)")
    grid.add_argument("--d-theta-deg", type=float, default=10.0, help="azimuth cell, deg")
    grid.add_argument("--d-phi-deg", type=float, default=10.0, help="elevation cell, deg")
    grid.add_argument("--phi-min-deg", type=float, default=-40.0, help="lowest elevation, deg")
    grid.add_argument("--phi-max-deg", type=float, default=40.0, help="highest elevation, deg")
    proc = parser.add_argument_group("binaural processor")
    proc.add_argument("--channels", type=int, default=16, help="gammatone channels (16)")
    proc.add_argument("--f-lo", type=float, default=100.0, help="lowest centre frequency, Hz")
    proc.add_argument("--f-hi", type=float, default=None,
                      help="highest centre frequency, Hz (default min(8000, 0.45 fs))")
    proc.add_argument("--fs", type=float, default=None,
                      help="processing rate, Hz (default: the HRIR set's; else resampled)")
    stim = parser.add_argument_group("stimulus")
    stim.add_argument("--duration-s", type=float, default=0.4,
                      help="noise per position, s (default 0.4)")
    stim.add_argument("--level-db", type=float, default=-20.0, help="noise RMS, dB FS")
    stim.add_argument("--seed", type=seed, default=0,
                      help="seed of the noise and positions (written to the file)")
    stim.add_argument("--positions", choices=("uniform", "centre"), default="uniform",
                      help="noise at uniform positions inside each cell (default) or at its "
                           "centre")
    stim.add_argument("--per-cell", type=int, default=3, help="positions per cell (3)")
    parser.add_argument("--symmetric", action="store_true",
                        help="measure the front-left quadrant only and mirror (symmetric heads)")
    parser.set_defaults(func=_binaural)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``impep calibrate`` and its procedures (one ``_add_<procedure>`` each)."""
    parser = subparsers.add_parser("calibrate", help="calibrate the head's sensors",
                                   description=__doc__)
    procedures = parser.add_subparsers(dest="procedure", metavar="PROCEDURE")
    _add_binaural(procedures)

    def usage(args: argparse.Namespace) -> int:
        parser.print_help()
        return 2

    parser.set_defaults(func=usage)  # no procedure named: show the procedures
    from impep.experiments.commands._calibrate_vision import add_camera_imu, add_stereo

    add_stereo(procedures)  # stereo chessboards (eq. 4.4, sigma_min)
    add_camera_imu(procedures)  # camera-IMU rotation (eqs 4.7-4.8)
    from impep.experiments.commands._calibrate_binaural_head import add_binaural_head

    add_binaural_head(procedures)  # Fig. 4.11: fixed loudspeaker, turning head
