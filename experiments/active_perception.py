"""Active-perception sessions on the IMPEP head: the closed loop of Fig. 4.5 (thesis chs 4-5).

:func:`run_active_session` runs the loop at a constant BVM rate set by the fastest visuoauditory
modality (sec. 2.3.2, "Dealing with sensory synchronisation": the 50 ms audio buffers, 20 Hz;
frames arrive at 15 Hz and IMU samples at 100 Hz into the measurement buffers of each step):

    wait for the step time -> newest camera frame, the step's audio buffers and IMU samples,
    the encoders -> :func:`impep.models.perception.perceive` (stereo, binaural and vestibular
    front-ends, sensor models, BVM step, U/Q/R, gaze posterior, fixation logic) -> a gaze-shift
    command to the head when the fixation has lasted long enough -> logs.

Devices are seen only through :mod:`impep.hardware.interfaces`, so the loop runs unchanged on the
simulated head (:class:`impep.hardware.sim.SimulatedHead`, in simulated time: :func:`simulated_rig`)
and on the real drivers (a :class:`Rig` of real devices waits on the wall clock). A device that
fails mid-run (:class:`impep.models.errors.DeviceError`) is dropped: the loop goes on with the
remaining sensors and the gap is logged.

Sessions (sec. 5.4) are protocol files ``protocols/impep-session-1.toml`` ..
``impep-session-5.toml``, validated by :class:`SessionProtocol` (:func:`load_session`): the
scenario, the hierarchy parameters (a preset of :data:`impep.models.hierarchy.PRESETS` and optional
overrides), stage switches, the map, the camera and the loop timing.

Logs (:class:`RunLog`; BIDS-style TSV files, each with a JSON sidecar describing its columns, in
the run folder): the gaze time line (one row per step: time, gaze cell, angles, dominating
level, decision, command), the fixation list, the BVM occupancy snapshot at each gaze shift
(``snapshots/*.npz``), per-stage timings, the head commands, and ``run.json`` with the protocol,
the seed, the device gaps and the summary; with ``rerun=`` a rerun recording
(:class:`impep.reports.rerun_log.RerunLogger`). A simulated run is deterministic, so ``run.json`` is
also its replay recipe (:func:`replay_run` re-creates the simulated head from the scenario and
seed, drives it with the logged commands and feeds the measurements through ``perceive``); with
``record=True`` the measurements themselves are saved (``measurements/*.npz``, listed in
``run.json``) and :func:`replay_measurements` replays them without any simulator, as for a
real-head run.

A run folder holds one run. :func:`run_active_session` refuses a folder that is not empty
(:func:`check_run_folder`); with ``overwrite=True`` it replaces an earlier run -- only when the
folder holds nothing but the files a run writes -- by writing the new run into a fresh sibling
folder (``<name>.partial-*``) and swapping it in when the run has ended, so the earlier run is
kept if the new one is interrupted (its partial logs stay in the sibling folder) and the two
never mix.

Examples
--------
>>> protocol = load_session("impep-session-1")
>>> protocol.hierarchy.preset, protocol.scenario
('baseline', 'session-1')
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
import os
import re
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field, ValidationError, field_validator, model_validator

from impep.experiments.protocol import (
    ProtocolModel,
    read_protocol_file,
    resolve_protocol_path,
    validation_message,
)
from impep.hardware.interfaces import (
    IMU,
    AudioBuffer,
    AudioInput,
    Clock,
    HeadState,
    ImuSample,
    PanTiltHead,
    StereoCamera,
    StereoFrame,
)
from impep.models.bvm import BVMConfig
from impep.models.camera import StereoCameraModel
from impep.models.errors import ConfigError, DataError, DeviceError, ProtocolError
from impep.models.hierarchy import PRESETS, Beta, HierarchyParams
from impep.models.perception import (
    HEAD_AXES_IMU,
    SALIENCY_PROPERTIES,
    STAGES,
    Measurements,
    PerceptionConfig,
    PerceptionMaps,
    PerceptionState,
    SaliencyParams,
    StereoParams,
    init_perception,
    perceive,
)
from impep.models.sensors.audition import BinauralCalibration

__all__ = [
    "GAZE_COLUMNS",
    "FIXATION_COLUMNS",
    "Rig",
    "RunLog",
    "check_run_folder",
    "SessionProtocol",
    "ActiveSessionResult",
    "load_session",
    "perception_config",
    "replay_measurements",
    "replay_run",
    "read_tsv",
    "run_active_session",
    "session_names",
    "simulated_rig",
    "simulator_calibration",
    "speaker_directions",
]

_SESSION_PREFIX = "impep-session-"


# ================================================================================ protocol
_Model = ProtocolModel  # the one base of every protocol schema


class HierarchySpec(_Model):
    """Hierarchy parameters: a preset of sec. 5.4 and optional ``[alpha, beta]`` overrides."""

    preset: Literal[PRESETS] = "baseline"  # type: ignore[valid-type]
    levels: dict[str, tuple[float, float]] = Field(default_factory=dict)

    @field_validator("levels")
    @classmethod
    def _positive(cls, value: dict[str, tuple[float, float]]):
        for name, (a, b) in value.items():
            if not (a > 0 and b > 0 and math.isfinite(a) and math.isfinite(b)):
                raise ValueError(f"level {name!r}: alpha and beta must be finite and > 0, "
                                 f"got {[a, b]}")
        return value

    @model_validator(mode="after")
    def _valid_levels(self):
        try:
            self.params()
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        return self

    def params(self) -> HierarchyParams:
        """The :class:`HierarchyParams` this spec stands for."""
        params = HierarchyParams.preset(self.preset)
        for name, (a, b) in self.levels.items():
            if name in params.levels:
                params = params.replace_level(name, Beta(a, b))
            else:
                params = params.with_saliency(name, a, b)
        return params


class StagesSpec(_Model):
    """Stage switches of the pipeline."""

    vision: bool = True
    audition: bool = True
    vestibular: bool = True
    saliency: tuple[str, ...] = SALIENCY_PROPERTIES

    @field_validator("saliency")
    @classmethod
    def _known(cls, value):
        unknown = [n for n in value if n not in SALIENCY_PROPERTIES]
        if unknown:
            raise ValueError(f"unknown saliency properties {unknown}; choose from "
                             f"{list(SALIENCY_PROPERTIES)}")
        return tuple(value)


class GridSpec(_Model):
    """A log-spherical grid (:class:`impep.models.bvm.BVMConfig` fields)."""

    n_distance: int = Field(10, ge=1, le=64)
    rho_min: float = Field(1.0, ge=0.0)
    rho_max: float = Field(2.5, gt=0.0)
    d_theta_deg: float = Field(1.0, gt=0.0, le=360.0)
    d_phi_deg: float = Field(2.0, gt=0.0, le=180.0)
    phi_range_deg: tuple[float, float] = (-90.0, 90.0)
    theta_range_deg: tuple[float, float] = (-180.0, 180.0)
    log_unit: float = Field(0.001, gt=0.0)
    epsilon: float = Field(0.002, ge=0.0, le=0.5)

    @model_validator(mode="after")
    def _valid_grid(self):
        try:
            self.config()
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        return self

    def config(self) -> BVMConfig:
        """The grid as a :class:`BVMConfig`."""
        return BVMConfig(**self.model_dump())


class CameraSpec(_Model):
    """The simulated stereo pair and its matcher."""

    width: int = Field(320, ge=32, le=4096)
    height: int = Field(240, ge=24, le=4096)
    focal_px: float = Field(600.0, gt=0.0)
    baseline_m: float = Field(0.12, gt=0.0)
    rate_hz: float = Field(15.0, gt=0.0, le=200.0)
    stereo_method: Literal["sgbm", "bm", "population"] = "sgbm"
    num_disparities: int = Field(64, ge=16)
    sigma_min: float = Field(0.02, gt=0.0)

    @field_validator("num_disparities")
    @classmethod
    def _multiple_of_16(cls, value: int) -> int:
        if value % 16:
            raise ValueError(f"must be a multiple of 16, got {value}")
        return value

    def model(self) -> StereoCameraModel:
        """The camera model."""
        return StereoCameraModel(width=self.width, height=self.height, focal_px=self.focal_px,
                                 baseline_m=self.baseline_m)


class AudioSpec(_Model):
    """Microphones, binaural processor and auditory grid of the calibration (sec. 4.2.3)."""

    fs: float = Field(44100.0, ge=8000.0, le=192000.0)
    buffer_s: float = Field(0.05, gt=0.0, le=1.0)
    channels: int = Field(16, ge=1, le=64)
    grid: GridSpec = GridSpec(n_distance=1, rho_min=0.5, rho_max=3.0, d_theta_deg=10.0,
                              d_phi_deg=10.0, phi_range_deg=(-20.0, 20.0), log_unit=0.01)
    calibration_duration_s: float = Field(0.3, ge=0.25, le=10.0)
    calibration_per_cell: int = Field(2, ge=1, le=20)


class LoopSpec(_Model):
    """Loop timing (sec. 4.2.2)."""

    fixation_s: float = Field(0.3, ge=0.0, le=10.0)
    period_s: float | None = Field(None, gt=0.0, le=1.0)
    pan_range_deg: tuple[float, float] = (-90.0, 90.0)
    tilt_range_deg: tuple[float, float] = (-15.0, 15.0)
    face_every: int = Field(3, ge=1, le=100)


class SessionProtocol(_Model):
    """An active-perception session (sec. 5.4) as written in ``protocols/impep-session-N.toml``.

    Attributes
    ----------
    kind : "active-perception"
        Marks the file as a session protocol (not a psychophysics protocol).
    name, title, description : str
        Identification; ``name`` matches the file name.
    session : int
        Number of the thesis's experimental session, 1-5.
    scenario : str
        The default virtual room (:func:`impep.stimuli.vr.load_scenario`).
    scenario_options : dict
        Keyword parameters of the scenario builder.
    seconds : float
        Default run length (simulated seconds).
    seed : int
        Seed of the simulation's noise and of the vestibular filter.
    expected : str
        The behaviour the thesis reports for this session.
    hierarchy, stages, grid, camera, audio, loop
        See :class:`HierarchySpec`, :class:`StagesSpec`, :class:`GridSpec`,
        :class:`CameraSpec`, :class:`AudioSpec`, :class:`LoopSpec`.
    """

    kind: Literal["active-perception"]
    name: str = Field(min_length=1)
    title: str = ""
    session: int = Field(ge=1, le=5)
    description: str = ""
    scenario: str
    scenario_options: dict[str, Any] = Field(default_factory=dict)
    seconds: float = Field(20.0, gt=0.0, le=3600.0)
    seed: int = Field(0, ge=0)
    expected: str = ""
    hierarchy: HierarchySpec = HierarchySpec()
    stages: StagesSpec = StagesSpec()
    grid: GridSpec = GridSpec()
    camera: CameraSpec = CameraSpec()
    audio: AudioSpec = AudioSpec()
    loop: LoopSpec = LoopSpec()

    @field_validator("scenario")
    @classmethod
    def _known_scenario(cls, value: str) -> str:
        from impep.stimuli.vr import scenario_names

        if value not in scenario_names():
            raise ValueError(f"scenario {value!r} is unknown; choose one of "
                             f"{scenario_names()}")
        return value

    @model_validator(mode="after")
    def _consistent(self):
        if self.camera.num_disparities >= self.camera.width:
            raise ValueError("camera.num_disparities must be smaller than camera.width")
        return self


def session_names() -> list[str]:
    """Names of the shipped session protocols (``impep-session-1`` ..)."""
    folder = resources.files("impep.experiments.protocols")
    return sorted(p.name[:-5] for p in folder.iterdir()
                  if p.name.startswith(_SESSION_PREFIX) and p.name.endswith(".toml"))


def load_session(name_or_path: str | Path, **overrides) -> SessionProtocol:
    """Load and validate a session protocol (a path or a shipped name such as
    ``"impep-session-2"``, or just ``"2"``).

    ``overrides`` replace top-level fields (e.g. ``seconds=5``, ``scenario="walker"``).

    Raises
    ------
    ProtocolError
        Naming the file, the field and the reason, when the file is missing, not TOML, or
        invalid.
    """
    name = str(name_or_path)
    if not Path(name).is_file() and name.isdigit():
        name = f"{_SESSION_PREFIX}{name}"  # impep simulate --protocol 2
    try:
        path = resolve_protocol_path(name)
    except ProtocolError:
        raise ProtocolError(f"{name_or_path}: no such session protocol file, and not a "
                            f"shipped one (shipped: {', '.join(session_names())})") from None
    _, data = read_protocol_file(path)
    kind = data.get("kind", "psychophysics")
    if kind != "active-perception":
        raise ProtocolError(f"{path}: kind: this is a protocol of kind {kind!r}, not an "
                            "active-perception session (impep protocol check tells any kind)")
    data.update(overrides)
    try:
        return SessionProtocol.model_validate(data)
    except ValidationError as exc:
        raise ProtocolError(validation_message(str(path), exc, SessionProtocol)) from None


# ================================================================================ devices
@dataclass
class Rig:
    """The devices of one head, as :mod:`impep.hardware.interfaces` sees them.

    Attributes
    ----------
    clock : Clock
        The devices' time base.
    wait_until : callable ``(t) -> None``
        Block until time ``t`` (simulated: advance the simulated clock; real: sleep).
    cameras, microphones, imu, head : device or None
        Any of them may be missing (then that modality is simply absent).
    simulation : object or None
        The :class:`impep.hardware.sim.SimulatedHead` behind a simulated rig (ground truth).
    """

    clock: Clock
    wait_until: Callable[[float], None]
    cameras: StereoCamera | None = None
    microphones: AudioInput | None = None
    imu: IMU | None = None
    head: PanTiltHead | None = None
    simulation: Any = None


def simulated_rig(protocol: SessionProtocol, *, scenario: str | None = None,
                  seed: int | None = None, scenario_options: Mapping | None = None) -> Rig:
    """A :class:`Rig` around a :class:`impep.hardware.sim.SimulatedHead` in the protocol's
    scenario."""
    from impep.hardware.sim import SimulatedHead
    from impep.stimuli.vr import load_scenario

    name = protocol.scenario if scenario is None else scenario
    options = dict(protocol.scenario_options if scenario_options is None else scenario_options)
    seed = protocol.seed if seed is None else int(seed)
    sim = SimulatedHead(load_scenario(name, seed=seed, **options),
                        camera=protocol.camera.model(), camera_rate_hz=protocol.camera.rate_hz,
                        audio_fs=protocol.audio.fs, audio_buffer_s=protocol.audio.buffer_s,
                        seed=seed)
    return Rig(clock=sim.clock, wait_until=sim.advance_to, cameras=sim.cameras,
               microphones=sim.microphones, imu=sim.imu, head=sim.head, simulation=sim)


def _cache_dir() -> Path:
    root = os.environ.get("IMPEP_CACHE_DIR")
    return Path(root) if root else Path.home() / ".cache" / "impep"


def simulator_calibration(audio: AudioSpec, *, seed: int = 0, cache: bool = True,
                          progress: Callable[[int, int], None] | None = None
                          ) -> BinauralCalibration:
    """The binaural calibration of the simulated head (sec. 4.2.3, eqs 4.9a-d).

    The procedure of Fig. 4.11 with the simulator's own ears: white noise at 65 dB SPL (at
    1 m) rendered by :func:`impep.stimuli.spatial.render_binaural` (the spherical head the simulated
    microphones use) at ``calibration_per_cell`` uniform positions in every cell of the
    auditory grid's front-left quadrant (the symmetry reduction), processed by the binaural
    processor; the Z vectors per cell give the normal laws. The spherical head carries no
    distance cue, so every distance cell gets its direction's vectors. The result is cached
    (``$IMPEP_CACHE_DIR`` or ``~/.cache/impep``) under a hash of everything it depends on.
    """
    from impep.hardware.binaural_calibration import collect_measurements, fit_calibration
    from impep.models.frontends.binaural import BinauralConfig
    from impep.stimuli.spatial import render_binaural

    grid = audio.grid.config()
    processor = BinauralConfig(fs=audio.fs, n_channels=audio.channels)
    recipe = {"version": 1, "grid": audio.grid.model_dump(), "fs": audio.fs,
              "channels": audio.channels, "duration_s": audio.calibration_duration_s,
              "per_cell": audio.calibration_per_cell, "seed": int(seed),
              "level_db_spl": 65.0, "renderer": "spherical-head"}
    digest = hashlib.sha256(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:16]
    path = _cache_dir() / f"sim-binaural-calibration-{digest}.npz"
    if cache and path.is_file():
        try:
            return BinauralCalibration.load(path)
        except DataError:
            pass  # a damaged cache file is rebuilt
    generator = np.random.default_rng(seed)
    n = int(round(audio.calibration_duration_s * audio.fs))
    amplitude = 20e-6 * 10.0 ** (65.0 / 20.0)  # Pa RMS at 1 m; full scale is 1 Pa

    def render(rho: float, theta: float, phi: float):
        noise = generator.standard_normal(n) * amplitude
        ears = render_binaural(noise, audio.fs, theta, phi, rho, method="spherical-head")
        return ears[:, 0], ears[:, 1]

    measurements = collect_measurements(processor, grid, render, symmetric=True,
                                        distance_informative=False, positions="uniform",
                                        per_cell=audio.calibration_per_cell, rng=generator,
                                        progress=progress)
    calibration = fit_calibration(measurements, grid, symmetric=True,
                                  meta={"source": "simulator calibration", **recipe},
                                  min_sd_tau_s=2e-5, min_sd_ild_db=1.0)
    if cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        calibration.save(path, overwrite=True)  # atomic: a temporary file renamed into place
    return calibration


def perception_config(protocol: SessionProtocol, *,
                      calibration: BinauralCalibration | None = None,
                      imu_to_sensor=HEAD_AXES_IMU) -> PerceptionConfig:
    """The :class:`PerceptionConfig` of a session protocol (and a binaural calibration).

    ``imu_to_sensor`` defaults to the simulated IMU's mounting (head axes); give the
    camera-IMU calibration of the real head there.
    """
    camera = protocol.camera
    return PerceptionConfig(
        bvm=protocol.grid.config(), camera=camera.model(),
        stereo=StereoParams(method=camera.stereo_method,
                            num_disparities=camera.num_disparities),
        sigma_min=camera.sigma_min, calibration=calibration,
        imu_to_sensor=imu_to_sensor,
        egomotion="vestibular" if protocol.stages.vestibular else "encoders",
        hierarchy=protocol.hierarchy.params(), use_vision=protocol.stages.vision,
        use_audition=protocol.stages.audition, saliency=protocol.stages.saliency,
        saliency_params=SaliencyParams(face_every=protocol.loop.face_every),
        fixation_s=protocol.loop.fixation_s, pan_range_deg=protocol.loop.pan_range_deg,
        tilt_range_deg=protocol.loop.tilt_range_deg, seed=protocol.seed)


# ==================================================================================== logs
#: Columns of the gaze time line (one row per BVM step).
GAZE_COLUMNS = {
    "onset": "time of the BVM step, s from the start of the run",
    "cell_k": "gaze cell (argmax of eq. 5.5), distance index, map frame",
    "cell_i": "gaze cell azimuth index, map frame",
    "cell_j": "gaze cell elevation index, map frame",
    "neck_i": "gaze cell azimuth index in the neck frame",
    "neck_j": "gaze cell elevation index in the neck frame",
    "theta_deg": "gaze direction azimuth in the neck frame, degrees (positive left)",
    "phi_deg": "gaze direction elevation in the neck frame, degrees (positive up)",
    "log_posterior": "log P(G = gaze cell | ...) up to a constant (eq. 5.5)",
    "decision": "1 if the fixation had lasted fixation_s and a gaze decision was taken",
    "command": "1 if a gaze shift was commanded",
    "dominant": "hierarchy level that pulled the gaze most at a decision, else n/a",
    "phase": "fixating or shifting (saccadic suppression) after the step",
    "head_theta_deg": "head direction used for the egomotion shift, neck frame, degrees",
    "head_phi_deg": "head elevation used for the egomotion shift, neck frame, degrees",
    "vision": "1 if a frame entered the map, 0 if none, s if it was suppressed",
    "sources": "sound sources detected in the step's audio buffers",
}

#: Columns of the fixation list.
FIXATION_COLUMNS = {
    "onset": "time the gaze shift to this fixation was commanded, s",
    "duration": "time until the next shift was commanded (or the end of the run), s",
    "cell_k": "fixated cell distance index (map frame at the command)",
    "neck_i": "fixated cell azimuth index, neck frame",
    "neck_j": "fixated cell elevation index, neck frame",
    "theta_deg": "commanded pan, degrees (neck frame, positive left)",
    "phi_deg": "commanded tilt, degrees (positive up)",
    "dominant": "level that dominated the decision",
    "target": "person of the scene within the fixation tolerance (by default half the "
              "cameras' horizontal field of view) of the gaze azimuth, else n/a",
}

_TIMING_COLUMNS = {"onset": "time of the BVM step, s",
                   **{f"{s}_ms": f"wall-clock time of stage {s}, ms" for s in STAGES}}
_COMMAND_COLUMNS = {"onset": "time of the command, s", "pan_rad": "commanded pan, rad",
                    "tilt_rad": "commanded tilt, rad"}
_SNAPSHOT_COLUMNS = {"onset": "time of the gaze shift, s", "file": "occupancy snapshot (npz)",
                     "offset_i": "map offset (azimuth cells) at the snapshot",
                     "offset_j": "map offset (elevation cells) at the snapshot"}


class RunLog:
    """The files of one run (BIDS-style TSV tables with JSON sidecars), written as it goes.

    Every row is flushed as soon as it is written, so an interrupted run keeps every step
    logged before the interruption.
    """

    def __init__(self, folder: Path, label: str):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        (self.folder / "snapshots").mkdir(exist_ok=True)
        self.prefix = f"task-{''.join(c for c in label if c.isalnum())}"
        self._files: dict[str, Any] = {}
        self._writers: dict[str, Any] = {}
        for table, columns in (("gaze", GAZE_COLUMNS), ("timings", _TIMING_COLUMNS),
                               ("commands", _COMMAND_COLUMNS), ("snapshots", _SNAPSHOT_COLUMNS)):
            self._open(table, columns)

    def path(self, table: str, suffix: str = ".tsv") -> Path:
        """The file of a table (``gaze``, ``fixations``, ``timings``, ``commands``, ...)."""
        return self.folder / f"{self.prefix}_{table}{suffix}"

    def _open(self, table: str, columns: Mapping[str, str]) -> None:
        handle = self.path(table).open("w", newline="", encoding="utf-8")
        writer = csv.writer(handle, delimiter="\t", lineterminator="\n")
        writer.writerow(list(columns))
        handle.flush()
        self._files[table], self._writers[table] = handle, writer
        self.path(table, ".json").write_text(json.dumps(
            {name: {"Description": text} for name, text in columns.items()}, indent=2) + "\n")

    def row(self, table: str, values: Sequence[Any]) -> None:
        """Append one row to a table and flush it."""
        self._writers[table].writerow([_cell(v) for v in values])
        self._files[table].flush()

    def write_table(self, table: str, columns: Mapping[str, str], rows) -> None:
        """Write a whole table at once (the fixation list, at the end)."""
        self._open(table, columns)
        for values in rows:
            self.row(table, values)
        self._files[table].close()

    def snapshot(self, index: int, t: float, occupancy, map_offset) -> None:
        """Save the occupancy grid at a gaze shift."""
        name = f"snapshots/occupancy-{index:04d}.npz"
        np.savez_compressed(self.folder / name, occupancy=np.asarray(occupancy, np.float32),
                            t=np.float64(t), map_offset=np.asarray(map_offset, np.int64))
        self.row("snapshots", [t, name, map_offset[0], map_offset[1]])

    def close(self) -> None:
        """Close every table."""
        for handle in self._files.values():
            if not handle.closed:
                handle.close()


def _cell(value) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float | np.floating):
        return repr(float(value)) if math.isfinite(value) else "n/a"
    return str(value)


def read_tsv(path: Path) -> list[dict[str, str]]:
    """Rows of a TSV table as dictionaries of strings."""
    with Path(path).open(newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle, delimiter="\t"))


# ============================================================================ run folders
#: What an active-perception run writes into its folder (anything else stops an overwrite).
_RUN_FILE = re.compile(r"run\.json|task-[A-Za-z0-9]+_[a-z]+\.(tsv|json)")
_RUN_SUBFOLDERS = {"snapshots": re.compile(r"occupancy-\d+\.npz"),
                   "measurements": re.compile(r"step-\d+\.npz")}


def check_run_folder(folder: str | Path, *, overwrite: bool = False) -> list[Path]:
    """Refuse a run folder that would mix two runs; return the earlier run's files.

    Parameters
    ----------
    folder : str or Path
        The run folder. Missing or empty: fine (``[]``).
    overwrite : bool
        Whether an earlier run in it may be replaced.

    Returns
    -------
    list of Path
        The files of the earlier run that an overwrite replaces (``[]`` for a new folder).

    Raises
    ------
    DataError
        When ``folder`` is a file; when it is not empty and ``overwrite`` is False; or when it
        holds anything a run does not write (nothing of it is touched then).

    Examples
    --------
    >>> import tempfile
    >>> check_run_folder(Path(tempfile.mkdtemp()) / "run")
    []
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise DataError("the run folder is a file; give a folder with --out", path=str(folder))
    if not folder.exists() or not any(folder.iterdir()):
        return []
    if not overwrite:
        raise DataError("the run folder is not empty (it holds an earlier run); pass "
                        "--overwrite to replace that run, or give another --out",
                        path=str(folder))
    files = []
    for entry in sorted(folder.iterdir()):
        pattern = _RUN_SUBFOLDERS.get(entry.name)
        if entry.is_dir() and not entry.is_symlink() and pattern is not None:
            for inner in sorted(entry.iterdir()):
                if not (inner.is_file() and pattern.fullmatch(inner.name)):
                    raise DataError("not a file an active-perception run writes: impep will not "
                                    "replace a folder that holds it; move it away or give "
                                    "another --out", path=str(inner))
                files.append(inner)
            files.append(entry)
        elif entry.is_file() and not entry.is_symlink() and _RUN_FILE.fullmatch(entry.name):
            files.append(entry)
        else:
            raise DataError("not a file an active-perception run writes: impep will not "
                            "replace a folder that holds it; move it away or give another "
                            "--out", path=str(entry))
    return files


def _replace_run(folder: Path, earlier: list[Path], new: Path) -> None:
    """Remove the earlier run's (checked) files, then rename the new run into place."""
    for path in earlier:
        if path.is_dir():
            path.rmdir()  # emptied first: its files come before it in the list
        else:
            path.unlink()
    folder.rmdir()
    os.replace(new, folder)


# ===================================================================================== loop
@dataclass
class ActiveSessionResult:
    """Outcome of :func:`run_active_session`.

    Attributes
    ----------
    folder : Path
        The run folder.
    summary : dict
        What ``impep simulate`` prints (also in ``run.json``).
    state : PerceptionState
        The pipeline state at the end.
    last_maps : PerceptionMaps
        The maps of the last step.
    gaze : list of dict
        The gaze time line rows.
    fixations : list of dict
        The fixation list rows.
    """

    folder: Path
    summary: dict
    state: PerceptionState
    last_maps: PerceptionMaps
    gaze: list = field(default_factory=list)
    fixations: list = field(default_factory=list)


def run_active_session(protocol: SessionProtocol, rig: Rig, config: PerceptionConfig, out: Path, *,
                seconds: float | None = None, record: bool = False,
                rerun: Path | None = None, fixation_tolerance_deg: float | None = None,
                progress: Callable[[float, float], None] | None = None,
                command_script: Sequence[tuple[float, float, float]] | None = None,
                overwrite: bool = False) -> ActiveSessionResult:
    """Run the active-perception loop of Fig. 4.5 on a rig (module docstring).

    Parameters
    ----------
    protocol : SessionProtocol
        The session (its loop timing, seed and scenario are logged).
    rig : Rig
        The devices (simulated or real).
    config : PerceptionConfig
        The pipeline (:func:`perception_config`).
    out : Path
        Run folder to create.
    seconds : float or None
        Run length; the protocol's when None.
    record : bool
        Save every step's measurements (``measurements/step-NNNNN.npz``) for exact replay.
    rerun : Path or None
        Also write a rerun recording (``.rrd``) there.
    fixation_tolerance_deg : float or None
        A fixation is on a person of the simulated scene when the gaze azimuth is within this
        many degrees of the person's azimuth (summary, ``target`` column); None takes half the
        cameras' horizontal field of view (the person is then inside the stereo region of
        interest, as the thesis's Figs 4.14-4.15 judge a fixation).
    progress : callable ``(t_done, t_total)`` or None
        Called after every step.
    command_script : sequence of ``(t, pan, tilt)`` or None
        Replay mode: send these commands at these step times instead of the pipeline's.
    overwrite : bool
        Replace an earlier run in ``out`` (module docstring); otherwise ``out`` must be missing
        or empty.

    Returns
    -------
    ActiveSessionResult

    Raises
    ------
    DataError
        When ``out`` is not empty and ``overwrite`` is False, or holds files a run does not
        write (:func:`check_run_folder`).
    """
    seconds = protocol.seconds if seconds is None else float(seconds)
    if not seconds > 0:
        raise ConfigError(f"seconds must be > 0, got {seconds!r}")
    period = protocol.loop.period_s
    if period is None:
        period = rig.microphones.buffer_s if rig.microphones is not None else 1.0 / 20.0
    n_steps = max(1, int(round(seconds / period)))
    target = Path(out)
    earlier = check_run_folder(target, overwrite=overwrite)
    out = target
    if earlier:  # a fresh folder beside the earlier run, swapped in at the end
        out = Path(tempfile.mkdtemp(prefix=f"{target.name}.partial-", dir=target.parent))
    log = RunLog(out, protocol.name)
    recorder = _Recorder(out / "measurements") if record else None
    rerun_log = None
    if rerun is not None:
        from impep.reports.rerun_log import RerunLogger

        scenario = None if rig.simulation is None else rig.simulation.scene.name
        rerun_log = RerunLogger(Path(rerun), config.bvm, camera=config.camera,
                                run_info={"protocol": protocol.name, "seed": protocol.seed,
                                          "scenario": scenario,
                                          "hierarchy": protocol.hierarchy.preset})
    devices = {"stereo-camera": rig.cameras, "audio-input": rig.microphones,
               "imu": rig.imu, "head": rig.head}
    gaps: list[dict] = []
    t0 = rig.clock.now()
    state = init_perception(config)
    maps = None
    gaze_rows: list[dict] = []
    shifts: list[tuple[float, float, float, PerceptionMaps]] = []
    stage_totals = dict.fromkeys(STAGES, 0.0)
    scripted = list(command_script or [])
    wall_start = time.perf_counter()
    try:
        for n in range(1, n_steps + 1):
            t_step = t0 + n * period
            rig.wait_until(t_step)
            frames = _read(devices, "stereo-camera", gaps, t_step,
                           lambda d: [f] if (f := d.grab(timeout=0.0)) is not None else [])
            audio = _read(devices, "audio-input", gaps, t_step, _drain_audio)
            imu = _read(devices, "imu", gaps, t_step, lambda d: list(d.read(timeout=0.0)))
            head_state = _read(devices, "head", gaps, t_step, lambda d: d.state())
            measurements = Measurements(t=t_step - t0, frames=_relative(frames, t0),
                                        audio=_relative(audio, t0), imu=_relative(imu, t0),
                                        head=_relative_one(head_state, t0))
            if recorder is not None:
                recorder.save(n - 1, measurements)
            state, maps = perceive(config, state, measurements)
            command = maps.command
            if command_script is not None:
                command = None
                while scripted and scripted[0][0] <= maps.t + 1e-9:
                    _, pan, tilt = scripted.pop(0)
                    command = (pan, tilt)
            if command is not None:
                log.row("commands", [maps.t, command[0], command[1]])
                if devices["head"] is not None:
                    try:
                        devices["head"].command(*command)
                    except DeviceError as exc:
                        _fail(devices, "head", gaps, t_step - t0, exc)
                shifts.append((maps.t, command[0], command[1], maps))
                log.snapshot(len(shifts) - 1, maps.t, maps.occupancy, maps.map_offset)
            row = _gaze_row(config.bvm, maps)
            gaze_rows.append(row)
            log.row("gaze", list(row.values()))
            log.row("timings", [maps.t, *(maps.timings[s] for s in STAGES)])
            for s in STAGES:
                stage_totals[s] += maps.timings[s]
            if rerun_log is not None:
                images = {"left": frames[-1].left, "right": frames[-1].right} if frames else None
                rerun_log.log_perception(maps, bvm_state=state.bvm, images=images,
                                         key_frame=command is not None)
            if progress is not None:
                progress(n * period, n_steps * period)
    finally:
        for gap in gaps:
            if gap["to"] is None:
                gap["to"] = float(n_steps * period)
        if recorder is not None:
            recorder.close()
        if rerun_log is not None:
            rerun_log.close()
    wall = time.perf_counter() - wall_start
    people = speaker_directions(rig, t0) if rig.simulation is not None else {}
    if fixation_tolerance_deg is None:
        fixation_tolerance_deg = math.degrees(config.camera.horizontal_fov) / 2.0
    fixations = _fixations(shifts, n_steps * period, people, fixation_tolerance_deg)
    log.write_table("fixations", FIXATION_COLUMNS, [list(f.values()) for f in fixations])
    log.close()
    summary = _summary(protocol, config, n_steps, period, wall, stage_totals, fixations,
                       people, gaps, rig)
    summary["fixation_tolerance_deg"] = fixation_tolerance_deg
    steps = [] if recorder is None else recorder.files
    (out / "run.json").write_text(json.dumps(_run_record(protocol, rig, seconds, summary,
                                                         record, steps),
                                             indent=2, default=str) + "\n")
    if earlier:
        _replace_run(target, earlier, out)
    return ActiveSessionResult(folder=target, summary=summary, state=state, last_maps=maps,
                         gaze=gaze_rows, fixations=fixations)


def _drain_audio(device) -> list:
    buffers = []
    while (buffer := device.read(timeout=0.0)) is not None:
        buffers.append(buffer)
    return buffers


def _read(devices: dict, name: str, gaps: list, t: float, reader):
    device = devices.get(name)
    if device is None:
        return [] if name != "head" else None
    try:
        return reader(device)
    except DeviceError as exc:
        _fail(devices, name, gaps, t, exc)
        return [] if name != "head" else None


def _fail(devices: dict, name: str, gaps: list, t: float, exc: Exception) -> None:
    devices[name] = None
    gaps.append({"device": name, "from": float(t), "to": None, "error": str(exc)})


def _relative(items, t0: float) -> tuple:
    return tuple(_relative_one(item, t0) for item in items)


def _relative_one(item, t0: float):
    if item is None or t0 == 0.0:
        return item
    return dataclasses.replace(item, t=float(item.t) - t0)


def _gaze_row(cfg: BVMConfig, maps: PerceptionMaps) -> dict:
    k, i, j = maps.gaze_cell
    _, ni, nj = maps.gaze_neck_cell
    value = maps.gaze_value
    vision = "1" if maps.vision_used else ("s" if maps.vision_suppressed else "0")
    return {"onset": maps.t, "cell_k": k, "cell_i": i, "cell_j": j, "neck_i": ni, "neck_j": nj,
            "theta_deg": math.degrees(maps.gaze_neck[0]),
            "phi_deg": math.degrees(maps.gaze_neck[1]), "log_posterior": value,
            "decision": maps.decision, "command": maps.command is not None,
            "dominant": maps.dominant, "phase": maps.phase,
            "head_theta_deg": math.degrees(maps.head_direction[0]),
            "head_phi_deg": math.degrees(maps.head_direction[1]), "vision": vision,
            "sources": maps.n_sources}


def speaker_directions(rig: Rig, t0: float = 0.0) -> dict[str, Callable[[float], float]]:
    """For each person of a simulated scene, their azimuth (rad, neck frame) as a function of
    run time."""
    from impep.stimuli.vr.scenarios import speaker_azimuth_deg

    sim = rig.simulation
    base = math.radians(sim.scene.head.pan_deg)
    return {p.name: (lambda t, name=p.name: math.radians(
        speaker_azimuth_deg(sim.scene, name, t + t0)) - base) for p in sim.scene.people}


def _fixations(shifts, end: float, people, tolerance_deg: float) -> list[dict]:
    rows = []
    for n, (t, pan, tilt, maps) in enumerate(shifts):
        until = shifts[n + 1][0] if n + 1 < len(shifts) else end
        target = None
        best = math.radians(tolerance_deg)
        for name, azimuth in people.items():
            # the person's place at the end of the shift's first fixation half-second
            miss = abs(math.remainder(pan - azimuth(min(t + 0.5, until)), 2 * math.pi))
            if miss <= best:
                target, best = name, miss
        _, ni, nj = maps.gaze_neck_cell
        rows.append({"onset": t, "duration": until - t, "cell_k": maps.gaze_cell[0],
                     "neck_i": ni, "neck_j": nj, "theta_deg": math.degrees(pan),
                     "phi_deg": math.degrees(tilt), "dominant": maps.dominant,
                     "target": target})
    return rows


def _summary(protocol, config, n_steps, period, wall, totals, fixations, people, gaps,
             rig) -> dict:
    first: dict[str, float | None] = {name: None for name in people}
    for row in fixations:
        name = row["target"]
        if name is not None and first[name] is None:
            first[name] = row["onset"]
    return {
        "protocol": protocol.name, "session": protocol.session, "seed": protocol.seed,
        "simulated_s": n_steps * period, "steps": n_steps, "bvm_rate_hz": 1.0 / period,
        "wall_s": wall, "loop_rate_hz": n_steps / wall if wall > 0 else float("inf"),
        "stage_ms": {s: totals[s] / n_steps for s in STAGES},
        "fixations": len(fixations),
        "first_fixation_s": first,
        "people_fixated": sorted(n for n, t in first.items() if t is not None),
        "device_gaps": gaps,
        "cells": config.bvm.n_cells,
    }


def _run_record(protocol: SessionProtocol, rig: Rig, seconds: float, summary: dict,
                record: bool, steps: Sequence[str]) -> dict:
    sim = rig.simulation
    return {
        "format": "impep.active_perception_run", "version": 1,
        "protocol": protocol.model_dump(mode="json"),
        "seconds": seconds, "seed": protocol.seed,
        "simulated": sim is not None,
        "scenario": None if sim is None else sim.scene.name,
        "scenario_options": protocol.scenario_options,
        "measurements_recorded": bool(record),
        "measurement_files": list(steps),
        "replay": ("simulated: re-create the scenario with the seed, drive the head with the "
                   "logged commands, feed the measurements through models.perception.perceive"
                   if sim is not None else "replay the recorded measurements"),
        "summary": summary,
    }


# ============================================================================ recording
class _Recorder:
    """Every step's measurements as one ``.npz`` file (plain arrays, no pickles)."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.files: list[str] = []  # relative to the run folder, in step order

    def save(self, index: int, m: Measurements) -> None:
        arrays: dict[str, Any] = {"t": np.float64(m.t)}
        for n, f in enumerate(m.frames):
            arrays.update({f"frame{n}_t": np.float64(f.t), f"frame{n}_left": f.left,
                           f"frame{n}_right": f.right, f"frame{n}_moving": np.bool_(f.moving),
                           f"frame{n}_index": np.int64(getattr(f, "index", 0))})
        for n, b in enumerate(m.audio):
            arrays.update({f"audio{n}_t": np.float64(b.t), f"audio{n}_left": b.left,
                           f"audio{n}_right": b.right, f"audio{n}_fs": np.float64(b.fs)})
        if m.imu:
            arrays["imu_t"] = np.array([s.t for s in m.imu], np.float64)
            arrays["imu_gyro"] = np.stack([s.gyro for s in m.imu])
            arrays["imu_accel"] = np.stack([s.accel for s in m.imu])
        if m.head is not None:
            h = m.head
            arrays["head"] = np.array([h.t, h.pan, h.tilt, h.pan_velocity, h.tilt_velocity,
                                       float(h.moving), h.vergence], np.float64)
        name = f"step-{index:05d}.npz"
        np.savez_compressed(self.folder / name, **arrays)
        self.files.append(f"{self.folder.name}/{name}")

    def close(self) -> None:
        """Nothing is held open (each step is its own file)."""


def _load_step(path: Path) -> Measurements:
    with np.load(path, allow_pickle=False) as data:
        keys = set(data.files)
        frames = []
        n = 0
        while f"frame{n}_t" in keys:
            frames.append(StereoFrame(t=float(data[f"frame{n}_t"]), left=data[f"frame{n}_left"],
                                      right=data[f"frame{n}_right"],
                                      moving=bool(data[f"frame{n}_moving"]),
                                      index=int(data[f"frame{n}_index"])))
            n += 1
        audio = []
        n = 0
        while f"audio{n}_t" in keys:
            audio.append(AudioBuffer(t=float(data[f"audio{n}_t"]), left=data[f"audio{n}_left"],
                                     right=data[f"audio{n}_right"],
                                     fs=float(data[f"audio{n}_fs"])))
            n += 1
        imu = []
        if "imu_t" in keys:
            imu = [ImuSample(t=float(t), gyro=g, accel=a) for t, g, a in
                   zip(data["imu_t"], data["imu_gyro"], data["imu_accel"], strict=True)]
        head = None
        if "head" in keys:
            t, pan, tilt, vp, vt, moving, vergence = (float(v) for v in data["head"])
            head = HeadState(t=t, pan=pan, tilt=tilt, pan_velocity=vp, tilt_velocity=vt,
                             moving=bool(moving), vergence=vergence)
        return Measurements(t=float(data["t"]), frames=frames, audio=audio, imu=imu, head=head)


def recorded_measurements(folder: Path) -> Iterator[Measurements]:
    """The measurements a run recorded (``record=True``), step by step.

    The step files are those ``run.json`` lists (runs written before the list existed: every
    ``measurements/step-*.npz``).

    Raises
    ------
    DataError
        When the run recorded no measurements, or a listed step file is missing.
    """
    folder = Path(folder)
    record = None
    if (folder / "run.json").is_file():
        try:
            record = json.loads((folder / "run.json").read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DataError(f"unreadable run.json ({exc})", path=str(folder)) from None
    if record is not None and "measurement_files" in record:
        files = [folder / name for name in record["measurement_files"]]
        missing = [p for p in files if not p.is_file()]
        if missing:
            raise DataError(f"{len(missing)} recorded step file(s) listed in run.json are "
                            "missing", path=str(missing[0]))
    else:
        files = sorted((folder / "measurements").glob("step-*.npz"))
    if not files:
        raise DataError("this run recorded no measurements (run it with record=True / "
                        "--record)", path=str(folder))
    for path in files:
        yield _load_step(path)


def _run_files(folder: Path) -> tuple[dict, list[dict]]:
    folder = Path(folder)
    try:
        record = json.loads((folder / "run.json").read_text())
    except FileNotFoundError:
        raise DataError("not an active-perception run folder (no run.json)",
                        path=str(folder)) from None
    gaze_files = sorted(folder.glob("task-*_gaze.tsv"))
    if not gaze_files:
        raise DataError("the run folder has no gaze time line", path=str(folder))
    return record, read_tsv(gaze_files[0])


def replay_measurements(folder: Path, config: PerceptionConfig) -> list[PerceptionMaps]:
    """Feed a run's recorded measurements through :func:`perceive`; the maps of every step."""
    state = init_perception(config)
    out = []
    for m in recorded_measurements(folder):
        state, maps = perceive(config, state, m)
        out.append(maps)
    return out


def replay_run(folder: Path, config: PerceptionConfig) -> tuple[list[dict], list[dict]]:
    """Re-run a simulated run from its recipe and compare gaze time lines.

    The scenario is re-created with the logged seed, the head driven by the logged commands
    (not by the replayed pipeline), and every step's measurements fed through
    :func:`perceive` with ``config``. Returns ``(logged, replayed)`` gaze rows.
    """
    folder = Path(folder)
    record, logged = _run_files(folder)
    if not record.get("simulated"):
        raise DataError("only a simulated run can be replayed from its recipe; replay the "
                        "recorded measurements instead", path=str(folder))
    protocol = SessionProtocol.model_validate(record["protocol"])
    commands = [(float(r["onset"]), float(r["pan_rad"]), float(r["tilt_rad"]))
                for r in read_tsv(next(folder.glob("task-*_commands.tsv")))]
    rig = simulated_rig(protocol, scenario=record["scenario"])
    import tempfile

    with tempfile.TemporaryDirectory() as scratch:
        result = run_active_session(protocol, rig, config, Path(scratch) / "replay",
                             seconds=record["seconds"], command_script=commands)
    replayed = [{k: _cell(v) for k, v in row.items()} for row in result.gaze]
    return logged, replayed
