"""Head-based binaural calibration: a fixed loudspeaker and a turning head (thesis Fig. 4.11).

Sec. 4.2.3: "A further simplification of the procedure consists in positioning the
loudspeaker, for each of the N_d considered distances from the binaural system, precisely in
front of the active perception head (i.e. (theta, phi) = (0, 0)) and to *rotate the active
head* so that the whole range of azimuths and elevations of the auditory sensor space is
covered." Combined with the symmetry reduction to the front-left quadrant, this is what
:func:`head_calibration` does, on any :class:`impep.hardware.interfaces.PanTiltHead` and
:class:`impep.hardware.interfaces.AudioInput`:

1. for each distance cell ``k`` (the N_d distances are the cells' centre distances), a
   :data:`Station` puts the loudspeaker straight ahead at that distance, playing broadband
   noise (the operator on the real head: :func:`operator_station`; a loudspeaker placed in a
   virtual room on the simulated head: :func:`simulated_station`);
2. for each calibration cell of that distance (:func:`impep.hardware.binaural_calibration.
   calibration_cells`), the head turns so that the loudspeaker appears at the cell's centre
   (:func:`head_angles_for_direction`), waits until the motion has ended, records
   ``record_s`` seconds and extracts the measurement vectors ``Z`` of eq. 2.6
   (:func:`impep.hardware.binaural_calibration.measurement_vectors`);
3. each recording is assigned to the cell in which the loudspeaker *actually* was, computed
   from the head's encoder reading (:func:`source_direction`), so joint quantisation or a
   clipped command cannot mislabel data; cells the joints cannot reach are listed in
   ``meta["unreachable_cells"]``;
4. the per-cell normal distributions of eqs 4.9a-d are fitted by
   :func:`impep.hardware.binaural_calibration.fit_calibration`: the result is the same
   :class:`impep.models.sensors.audition.BinauralCalibration` (and file) as the virtual
   ``impep calibrate binaural --hrir``, with distance information (``distance_informative``)
   because the loudspeaker really is at each distance.

Kinematics (pan, then tilt about the pan stage's horizontal axis, rotations about the
cyclopean point; :mod:`impep.stimuli.vr.pose` and :class:`impep.hardware.interfaces.HeadState`: pan
positive left, tilt positive up): a loudspeaker straight ahead of the neck is seen by the head
at direction ``d = (-sin pan, -cos pan sin tilt, cos pan cos tilt)`` (X left, Y up, Z forward),
so the head angles that put it at azimuth ``theta`` and elevation ``phi`` are
``pan = -asin(cos phi sin theta)`` and ``tilt = atan2(-sin phi, cos phi cos theta)``.
Front-left cells near 90 degrees of azimuth at non-zero elevation need large tilts and may be
unreachable within the joint limits; the front-back and left-right symmetry
(``symmetric=True``, the default) fills the other quadrants.

Examples
--------
>>> import numpy as np
>>> pan, tilt = head_angles_for_direction(np.radians(30.0), np.radians(10.0))
>>> [round(float(np.degrees(a)), 6) for a in source_direction(pan, tilt)]
[30.0, 10.0]
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError, DataError, DeviceError, check_range
from impep.models.frontends.binaural import BinauralConfig
from impep.models.sensors.audition import BinauralCalibration

from .binaural_calibration import (
    CalibrationMeasurements,
    calibration_cells,
    fit_calibration,
    measurement_vectors,
)
from .interfaces import AudioInput, HeadState, PanTiltHead

__all__ = [
    "Station",
    "head_angles_for_direction",
    "head_calibration",
    "operator_station",
    "simulated_station",
    "source_direction",
]

#: ``station(k, rho_m) -> (head, microphones)``: put the loudspeaker straight ahead of the head
#: at ``rho_m`` metres (distance cell ``k``), playing broadband noise, and return the devices.
Station = Callable[[int, float], tuple[PanTiltHead, AudioInput]]


def head_angles_for_direction(theta: float, phi: float) -> tuple[float, float]:
    """Pan and tilt (rad) that make a loudspeaker straight ahead appear at ``(theta, phi)``.

    Valid for ``|theta| <= pi / 2`` (the loudspeaker cannot be put behind the head by turning
    it less than a quarter turn).

    Raises
    ------
    ConfigError
        If ``|theta| > pi / 2`` or ``|phi| > pi / 2``.
    """
    check_range("theta", theta, low=-math.pi / 2 - 1e-12, high=math.pi / 2 + 1e-12)
    check_range("phi", phi, low=-math.pi / 2, high=math.pi / 2)
    pan = -math.asin(max(-1.0, min(1.0, math.cos(phi) * math.sin(theta))))
    tilt = math.atan2(-math.sin(phi), math.cos(phi) * math.cos(theta))
    return pan, tilt


def source_direction(pan: float, tilt: float) -> tuple[float, float]:
    """Azimuth and elevation (rad) at which the head sees a loudspeaker straight ahead."""
    x = -math.sin(pan)
    y = -math.cos(pan) * math.sin(tilt)
    z = math.cos(pan) * math.cos(tilt)
    return math.atan2(x, z), math.asin(max(-1.0, min(1.0, y)))


def _within(limits: tuple[float, float], value: float) -> bool:
    return limits[0] - 1e-9 <= value <= limits[1] + 1e-9


def _wait_still(head: PanTiltHead, microphones: AudioInput, timeout_s: float) -> HeadState:
    """Read (and discard) audio until the head has stopped; the time base is the audio."""
    waited = 0.0
    state = head.state()
    while state.moving:
        if waited > timeout_s:
            raise DeviceError(f"the head was still moving {timeout_s:g} s after the command; "
                              "check the motors and their limits", device="head")
        buffer = microphones.read(timeout=2.0 * microphones.buffer_s)
        waited += microphones.buffer_s if buffer is not None else 2.0 * microphones.buffer_s
        state = head.state()
    return state


def _record(head: PanTiltHead, microphones: AudioInput, since: float, record_s: float,
            timeout_s: float) -> tuple[np.ndarray, np.ndarray]:
    """``record_s`` seconds of audio that start after ``since`` with the head still."""
    left: list[np.ndarray] = []
    right: list[np.ndarray] = []
    have, waited = 0.0, 0.0
    while have < record_s - 1e-9:
        if waited > timeout_s + record_s:
            raise DeviceError(f"no audio arrived for {timeout_s:g} s while recording; check the "
                              "microphones", device="audio")
        buffer = microphones.read(timeout=2.0 * microphones.buffer_s)
        if buffer is None:
            waited += 2.0 * microphones.buffer_s
            continue
        waited += microphones.buffer_s
        if buffer.t + 1e-9 < since:
            continue  # recorded (partly) while the head was still turning
        if head.state().moving:
            raise DeviceError("the head moved during a calibration recording", device="head")
        left.append(buffer.left)
        right.append(buffer.right)
        have += len(buffer.left) / buffer.fs
    return np.concatenate(left), np.concatenate(right)


def head_calibration(station: Station, grid: BVMConfig, *,
                     config: BinauralConfig | None = None, symmetric: bool = True,
                     record_s: float = 0.6, settle_s: float = 0.15, move_timeout_s: float = 10.0,
                     progress: Callable[[int, int], None] | None = None,
                     meta: dict[str, Any] | None = None, **options) -> BinauralCalibration:
    """Calibrate the binaural system by turning the head toward a fixed loudspeaker (Fig. 4.11).

    Parameters
    ----------
    station : Station
        Puts the loudspeaker at each distance and returns the head and microphones.
    grid : BVMConfig
        The auditory sensor space (its distance cells are the N_d loudspeaker distances).
    config : BinauralConfig or None
        The binaural processor; None builds one at the microphones' rate from ``options``.
    symmetric : bool
        Measure the front-left quadrant only and mirror it (sec. 4.2.3); without it only the
        cells with ``|theta| <= 90 deg`` are reachable and the rear ones stay uncalibrated.
    record_s : float
        Recording per cell, seconds (> ``settle_s``).
    settle_s : float
        Start of each recording ignored while the processor settles, seconds.
    move_timeout_s : float
        Longest wait for one head movement, seconds of audio.
    progress : callable ``(done, total)`` or None
        Called after each cell.
    meta : dict or None
        Extra description saved with the calibration.
    **options
        :class:`BinauralConfig` fields when ``config`` is None.

    Returns
    -------
    BinauralCalibration
        ``meta`` records the procedure, the distances, the cells measured, the unreachable
        cells, the cells whose measurement landed in a neighbour, and the processor.

    Raises
    ------
    ConfigError
        For bad arguments, or when no cell is reachable.
    DeviceError
        When a device fails or the head does not come to rest.
    DataError
        When no recording gave a binaural cue (loudspeaker off or too quiet).
    """
    check_range("record_s", record_s, low=settle_s + 0.05)
    check_range("settle_s", settle_s, low=0.0)
    check_range("move_timeout_s", move_timeout_s, low=0.0, low_inclusive=False)
    if config is not None and options:
        raise ConfigError(f"give either config or options, not both (got {sorted(options)})")
    cells, centres = calibration_cells(grid, symmetric=symmetric)
    total = len(cells)
    z_rows: list[np.ndarray] = []
    cell_rows: list[np.ndarray] = []
    unreachable: list[list[int]] = []
    relabelled: list[list[int]] = []
    distances: list[float] = []
    done = 0
    for k in range(grid.n_distance):
        in_k = cells[:, 0] == k
        if not np.any(in_k):
            continue
        rho = float(centres[in_k][0, 0])
        distances.append(rho)
        head, microphones = station(k, rho)
        if config is None:
            config = BinauralConfig(fs=microphones.fs, **options)
        if abs(config.fs - microphones.fs) > 1e-9:
            raise ConfigError(f"the processor runs at {config.fs:g} Hz but the microphones "
                              f"record at {microphones.fs:g} Hz")
        for cell, (_, theta, phi) in zip(cells[in_k], centres[in_k], strict=True):
            done += 1
            if abs(theta) > math.pi / 2 + 1e-9:
                unreachable.append(cell.tolist())
                continue
            pan, tilt = head_angles_for_direction(float(theta), float(phi))
            if not (_within(head.limits.pan, pan) and _within(head.limits.tilt, tilt)):
                unreachable.append(cell.tolist())
                if progress is not None:
                    progress(done, total)
                continue
            head.command(pan, tilt)
            state = _wait_still(head, microphones, move_timeout_s)
            left, right = _record(head, microphones, state.t, record_s, move_timeout_s)
            z = measurement_vectors(config, left, right, settle_s=settle_s,
                                    buffer_s=microphones.buffer_s)
            actual_theta, actual_phi = source_direction(state.pan, state.tilt)
            actual = np.asarray(grid.cell_index(rho, actual_theta, actual_phi), dtype=np.int64)
            if np.any(actual < 0):
                unreachable.append(cell.tolist())
            else:
                if not np.array_equal(actual, cell):
                    relabelled.append(cell.tolist())
                z_rows.append(z)
                cell_rows.append(np.repeat(actual[None, :], len(z), axis=0))
            if progress is not None:
                progress(done, total)
        head.command(0.0, 0.0)  # face the loudspeaker again, ready for the next distance
        _wait_still(head, microphones, move_timeout_s)
    if not z_rows:
        raise ConfigError(f"no calibration cell was reachable within the head's limits "
                          f"({len(unreachable)} cells tried); widen the tilt range or use "
                          "symmetric=True")
    z_all = np.concatenate(z_rows)
    if len(z_all) == 0:
        raise DataError("no binaural cue was detected in any recording: is the loudspeaker "
                        "playing broadband noise loud enough (above the gate e0_db)?")
    measurements = CalibrationMeasurements(z=z_all, cells=np.concatenate(cell_rows),
                                           processor=config)
    info = {
        "source": "head-based calibration (sec. 4.2.3, Fig. 4.11): loudspeaker straight ahead "
                  "at each distance, the head turned toward every cell",
        "distances_m": distances,
        "record_s": float(record_s),
        "settle_s": float(settle_s),
        "cells_measured": int(total - len(unreachable)),
        "unreachable_cells": unreachable,
        "relabelled_cells": relabelled,
        "distance_informative": True,
        **(meta or {}),
    }
    return fit_calibration(measurements, grid, symmetric=symmetric, meta=info)


def operator_station(head: PanTiltHead, microphones: AudioInput, *,
                     prompt: Callable[[str], Any] = input,
                     move_timeout_s: float = 10.0) -> Station:
    """A station on the real head: the operator places the loudspeaker at each distance.

    The head is turned to ``(0, 0)`` first, then ``prompt`` (``input`` by default) asks the
    operator to place the loudspeaker and start the noise, and waits for confirmation.
    """

    def station(k: int, rho: float) -> tuple[PanTiltHead, AudioInput]:
        head.command(0.0, 0.0)
        _wait_still(head, microphones, move_timeout_s)
        prompt(f"distance cell {k}: place the loudspeaker straight ahead of the head, at "
               f"{rho:.3f} m from the midpoint between the microphones, at their height; start "
               "broadband noise (about 70 dB SPL) and press Enter ")
        return head, microphones

    return station


def simulated_station(scene=None, *, level_db_spl: float = 70.0, seed: int = 0,
                      audio_fs: float = 44100.0, audio_buffer_s: float = 0.05,
                      **rig_options) -> Station:
    """A station in a virtual room: a white-noise loudspeaker placed ahead of the simulated head.

    Parameters
    ----------
    scene : stimuli.vr.scene.Scene or None
        Room, acoustics and head pose (its sound sources are removed: the calibration runs in a
        quiet room); an empty default room when None.
    level_db_spl : float
        Loudspeaker level at 1 m, dB SPL.
    seed : int
        Seed of the noise and of the simulated sensors.
    audio_fs, audio_buffer_s : float
        Microphone rate (Hz) and buffer length (s).
    **rig_options
        Passed to :class:`impep.hardware.sim.SimulatedHead` (``limits``, ``hrirs``, ...).

    Raises
    ------
    ConfigError
        If a loudspeaker position falls outside the room.
    """
    from impep.stimuli.vr.pose import head_rotation
    from impep.stimuli.vr.scene import NoiseSignal, Scene, SoundSource

    from .sim import SimulatedHead

    base = scene if scene is not None else Scene(name="binaural-calibration")

    def station(k: int, rho: float) -> tuple[PanTiltHead, AudioInput]:
        neck = head_rotation(math.radians(base.head.pan_deg), math.radians(base.head.tilt_deg))
        position = np.asarray(base.head.position, float) + neck @ np.array([0.0, 0.0, rho])
        if not base.room.contains(position):
            raise ConfigError(f"a loudspeaker {rho:.2f} m ahead of the head ({position.round(2)})"
                              f" is outside the room; use a larger room or fewer distances")
        speaker = SoundSource(name="calibration-loudspeaker",
                              signal=NoiseSignal(colour="white", seed=seed + k),
                              position=tuple(float(v) for v in position),
                              level_db_spl=level_db_spl)
        rig = SimulatedHead(base.model_copy(update={"sources": [speaker]}), seed=seed,
                            audio_fs=audio_fs, audio_buffer_s=audio_buffer_s, **rig_options)
        rig.open()
        return rig.head, rig.microphones

    return station
