"""``impep calibrate binaural-head``: the head-based binaural calibration of Fig. 4.11.

Registered by :mod:`impep.experiments.commands.calibrate`. A loudspeaker straight ahead of the head
at each of the grid's N_d distances, the head turned toward every cell of the front-left
quadrant, Z vectors per cell -> the normal distributions of eqs 4.9a-d
(:func:`impep.hardware.binaural_head_calibration.head_calibration`), written as the same ``.npz``
file as ``impep calibrate binaural --hrir`` (read by ``impep localise``).

``--head sim`` runs it on the simulated head in a virtual room (a white-noise loudspeaker is
placed in the room at each distance; ``--scene`` picks the room). ``--head dynamixel --port
/dev/ttyUSB0`` runs it on the real head (Dynamixel pan-tilt, PortAudio microphones): the
operator is asked to place the loudspeaker at each distance.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from impep.experiments.commands._types import seed

__all__ = ["add_binaural_head"]


def _scene(name: str | None):
    if name is None:
        return None
    from impep.stimuli.vr import load_scenario
    from impep.stimuli.vr.scene import load_scene

    path = Path(name)
    return load_scene(path) if path.suffix or path.exists() else load_scenario(name)


def _run(args: argparse.Namespace) -> int:
    from rich.progress import Progress

    from impep.hardware.binaural_head_calibration import (
        head_calibration,
        operator_station,
        simulated_station,
    )
    from impep.models.bvm import BVMConfig
    from impep.models.errors import ConfigError
    from impep.models.files import check_writable

    grid = BVMConfig(n_distance=args.n_distance, rho_min=args.rho_min, rho_max=args.rho_max,
                     d_theta_deg=args.d_theta_deg, d_phi_deg=args.d_phi_deg,
                     phi_range_deg=(args.phi_min_deg, args.phi_max_deg), log_unit=args.log_unit)
    options = {"n_channels": args.channels, "f_lo": args.f_lo}
    if args.f_hi is not None:
        options["f_hi"] = args.f_hi
    check_writable(args.out, overwrite=args.force)  # before the head turns, not after
    devices = []
    if args.head == "sim":
        station = simulated_station(_scene(args.scene), level_db_spl=args.level_db_spl,
                                    seed=args.seed, audio_fs=args.fs)
        where = "simulated head" + (f" in {args.scene}" if args.scene else "")
    else:
        from impep.hardware.audio_input import SounddeviceInput
        from impep.hardware.pan_tilt import DynamixelPanTilt

        if args.port is None:
            raise ConfigError("--head dynamixel needs --port (the U2D2's serial port, see "
                              "`impep devices`)")
        head = DynamixelPanTilt.serial(args.port, args.baud)
        head.open()
        devices.append(head)
        microphones = SounddeviceInput(args.audio_device, fs=args.fs)
        microphones.open()
        devices.append(microphones)
        station = operator_station(head, microphones)
        where = f"IMPEP head on {args.port}"
    try:
        with Progress(transient=True, disable=not sys.stderr.isatty()) as progress:
            task = progress.add_task("calibrating cells", total=None)
            calibration = head_calibration(
                station, grid, symmetric=not args.no_symmetric, record_s=args.record_s,
                progress=lambda done, total: progress.update(task, completed=done,
                                                             total=total),
                meta={"head": args.head, "seed": args.seed}, **options)
    finally:
        for device in devices:
            device.close()
    out = calibration.save(args.out, overwrite=args.force)
    meta = calibration.meta
    print(f"binaural calibration written to {out}")
    print(f"  procedure: Fig. 4.11 on the {where}; loudspeaker at "
          + ", ".join(f"{d:.2f}" for d in meta["distances_m"]) + " m straight ahead")
    print(f"  auditory grid: {grid.n_distance} distances x {grid.shape[1]} azimuths x "
          f"{grid.shape[2]} elevations; {meta['cells_measured']} cells measured"
          + (" (front-left quadrant, mirrored)" if calibration.symmetric else "")
          + f", {int((calibration.n_measurements > 0).sum())} of {grid.n_cells} calibrated")
    if meta["unreachable_cells"]:
        print(f"  {len(meta['unreachable_cells'])} cells unreachable within the joint limits: "
              + ", ".join(str(tuple(c)) for c in meta["unreachable_cells"][:8]))
    print(f"  processor: {calibration.n_channels} channels at {meta['processor_fs_hz']:g} Hz; "
          f"seed {args.seed}")
    return 0


def add_binaural_head(procedures: argparse._SubParsersAction) -> None:
    """Add ``impep calibrate binaural-head``."""
    parser = procedures.add_parser(
        "binaural-head", help="binaural calibration by turning the head (Fig. 4.11)",
        description=__doc__)
    parser.add_argument("--head", choices=("sim", "dynamixel"), required=True,
                        help="the simulated head, or the real Dynamixel head")
    parser.add_argument("--out", type=Path, required=True, metavar="CAL.npz",
                        help="calibration file to write")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing calibration file (default: refuse)")
    parser.add_argument("--scene", default=None,
                        help="sim: scenario name or scene file for the room (empty room)")
    parser.add_argument("--level-db-spl", type=float, default=70.0,
                        help="sim: loudspeaker level at 1 m, dB SPL (70)")
    parser.add_argument("--port", default=None, help="dynamixel: serial port of the bus")
    parser.add_argument("--baud", type=int, default=57600, help="dynamixel: baud rate (57600)")
    parser.add_argument("--audio-device", default=None,
                        help="real head: PortAudio input (index or name; default input)")
    parser.add_argument("--fs", type=float, default=44100.0, help="audio rate, Hz (44100)")
    parser.add_argument("--record-s", type=float, default=0.6,
                        help="recording per cell, s (0.6)")
    parser.add_argument("--no-symmetric", action="store_true",
                        help="do not use the front-back / left-right symmetry reduction")
    parser.add_argument("--seed", type=seed, default=0, help="noise and sensor seed (sim)")
    grid = parser.add_argument_group("auditory grid (log-spherical, sec. 2.3.1)")
    grid.add_argument("--n-distance", type=int, default=4, help="distance cells = loudspeaker "
                      "distances N_d (4)")
    grid.add_argument("--rho-min", type=float, default=0.5, help="nearest distance, m")
    grid.add_argument("--rho-max", type=float, default=3.0, help="farthest distance, m")
    grid.add_argument("--log-unit", type=float, default=0.01,
                      help="unit u of the log-spherical distance partition, m (0.01)")
    grid.add_argument("--d-theta-deg", type=float, default=10.0, help="azimuth cell, deg")
    grid.add_argument("--d-phi-deg", type=float, default=10.0, help="elevation cell, deg")
    grid.add_argument("--phi-min-deg", type=float, default=-40.0, help="lowest elevation, deg")
    grid.add_argument("--phi-max-deg", type=float, default=40.0, help="highest elevation, deg")
    proc = parser.add_argument_group("binaural processor")
    proc.add_argument("--channels", type=int, default=16, help="gammatone channels (16)")
    proc.add_argument("--f-lo", type=float, default=100.0, help="lowest centre frequency, Hz")
    proc.add_argument("--f-hi", type=float, default=None,
                      help="highest centre frequency, Hz (default min(8000, 0.45 fs))")
    parser.set_defaults(func=_run)
