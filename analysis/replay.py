"""Replay: the stimuli a subject saw, re-rendered along their own head trajectory (sec. 6.2.1).

A free-viewing run of impep's own recording (:mod:`impep.experiments.presentation.vr_trials`)
is re-rendered from the recorded head poses and run through
:func:`impep.models.perception.perceive` -- the pure pipeline the robot runs online -- so that
each fixation is paired with the ``U_C``, ``Q_C^i`` and ``R_C`` maps in force when it was made
(:func:`replay_maps`, :func:`replay_run`, :func:`dataset_sequences`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from impep.analysis.fixations import (
    ScreenGeometry,
)
from impep.analysis.sequences import GazeSequence, fixation_targets
from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError, DataError
from impep.models.hierarchy import ior_map

__all__ = [
    "FreeViewingRun",
    "ReplayOptions",
    "dataset_sequences",
    "free_viewing_runs",
    "map_cell",
    "replay_camera",
    "replay_config",
    "replay_maps",
    "replay_measurements",
    "replay_run",
]


# ----------------------------------------------------------------------------- replay
def replay_maps(perception_config: Any, initial_state: Any, measurements: Sequence[Any],
                fixation_steps: Sequence[int], *, fixated_cells=None,
                perceive: Callable | None = None,
                saliency_names: Sequence[str] | None = None,
                cells_frame: str = "map") -> dict[str, np.ndarray]:
    """U, Q and R maps at each fixation from measurements re-rendered along the subject's path.

    The stimuli of the trial (``impep.stimuli.vr`` scene) are rendered from the subject's own head
    (and eye) trajectory into the measurements the robot would have received -- stereo
    frames, binaural buffers, IMU samples with their timestamps -- and fed, in order, through
    :func:`impep.models.perception.perceive`, the same pure pipeline the online loop runs
    (DESIGN sec. 2). The maps the pipeline returns at the step before each fixation are the
    ones that fixation is scored against.

    Parameters
    ----------
    perception_config, initial_state
        A ``impep.models.perception.PerceptionConfig`` and its initial ``PerceptionState``.
    measurements : sequence
        One ``measurements`` argument of ``perceive`` per pipeline step, in time order.
    fixation_steps : sequence of int
        For each fixation, the index of the last step whose output it sees.
    fixated_cells : int array ``(n_fixations, 3)`` or None
        The subject's observed fixation cells. When given, ``R`` before fixation ``t`` is the
        inhibition of return of the subject's own previous fixation (eq. 5.4; none before the
        first) -- the pipeline's ``R`` follows the robot's own gaze decisions, which a person
        need not share. None: the pipeline's ``R``.
    perceive : callable or None
        The pipeline step ``(config, state, measurements) -> (state, maps)``; default
        :func:`impep.models.perception.perceive`.
    saliency_names : sequence of str or None
        Saliency properties to keep (default: every ``Q`` the pipeline returns).
    cells_frame : {"map", "neck"}
        Frame of ``fixated_cells``. ``"map"``: indices of the maps as returned. ``"neck"``:
        cells of the fixed neck (world-aligned) frame, the frame of the head tracker's angles
        (:func:`fixation_targets` with a world-aligned reference); the pipeline's map is
        egocentric and shifted against the head's rotation (``PerceptionMaps.map_offset``),
        so each fixation's cell -- and the previous fixation's cell for ``R`` -- is moved into
        the map frame of the step the fixation sees (:func:`map_cell`). A row of ``-1`` is a
        fixation on nothing or off the map: it gets maps but no cell, and the next fixation
        has no inhibition of return.

    Returns
    -------
    dict
        ``"U"``, ``"R"`` (``(n_fixations, *grid)``) and ``"Q"`` (name -> array) float32;
        with ``fixated_cells`` also ``"cells"`` (``(n_fixations, 3)`` map-frame cells, ``-1``
        rows where there is none) and ``"map_offset"`` (``(n_fixations, 2)``, the map shift
        each fixation saw; zeros when the pipeline reports none).

    Raises
    ------
    ConfigError
        When ``impep.models.perception`` is not available or its maps lack ``U``/``Q``/``R``.
    """
    if perceive is None:
        try:
            from impep.models.perception import perceive
        except ImportError as exc:
            raise ConfigError("offline replay needs models.perception.perceive, which this "
                              "installation does not provide") from exc
    steps = np.asarray(fixation_steps, dtype=int)
    if steps.size and (steps.min() < 0 or steps.max() >= len(measurements)):
        raise ConfigError(f"fixation_steps must index the {len(measurements)} measurement "
                          f"steps, got range [{steps.min()}, {steps.max()}]")
    if cells_frame not in ("map", "neck"):
        raise ConfigError(f"cells_frame must be 'map' or 'neck', got {cells_frame!r}")
    wanted = {int(s): n for n, s in enumerate(steps)}
    state = initial_state
    U, R, Q = [None] * steps.size, [None] * steps.size, [None] * steps.size
    offsets = np.zeros((steps.size, 2), dtype=int)
    last = int(steps.max()) if steps.size else -1
    for index, item in enumerate(measurements[:last + 1]):
        state, maps = perceive(perception_config, state, item)
        if index in wanted:
            U_map, Q_maps, R_map = _maps_of(maps)
            offset = _get(maps, "map_offset")
            for n, s in enumerate(steps):
                if s == index:
                    U[n], R[n] = U_map, R_map
                    Q[n] = {k: v for k, v in Q_maps.items()
                            if saliency_names is None or k in saliency_names}
                    if offset is not None:
                        offsets[n] = [int(v) for v in offset]
    names = sorted(Q[0]) if Q and Q[0] is not None else []
    out: dict[str, Any] = {}
    if fixated_cells is not None:
        cells = np.asarray(fixated_cells, dtype=int).reshape(-1, 3)
        if cells.shape[0] != steps.size:
            raise ConfigError(f"{cells.shape[0]} fixated cells for {steps.size} fixations")
        bvm = getattr(perception_config, "bvm", None)
        if bvm is None:
            raise ConfigError("perception_config must carry its BVM grid as .bvm")

        def in_map(cell, n):
            if np.any(cell < 0):
                return None
            return tuple(cell) if cells_frame == "map" else map_cell(bvm, cell, offsets[n])

        R = [ior_map(bvm, None if n == 0 else in_map(cells[n - 1], n))
             for n in range(steps.size)]
        mapped = [in_map(cells[n], n) for n in range(steps.size)]
        out["cells"] = np.array([(-1, -1, -1) if c is None else c for c in mapped],
                                dtype=np.int32).reshape(-1, 3)
        out["map_offset"] = offsets
    return {"U": np.stack(U).astype(np.float32), "R": np.stack(R).astype(np.float32),
            "Q": {k: np.stack([q[k] for q in Q]).astype(np.float32) for k in names}, **out}


def map_cell(cfg: BVMConfig, cell, map_offset) -> tuple[int, int, int] | None:
    """A neck-frame cell's index in a map shifted by ``map_offset`` (the inverse of
    :func:`impep.models.perception.neck_cell`): ``(k, i + d_i, j + d_j)``, the azimuth wrapping on a
    full-circle map; None when the cell is shifted off the map.

    Examples
    --------
    >>> cfg = BVMConfig(n_distance=2, rho_min=1.0, rho_max=2.0, d_theta_deg=90, d_phi_deg=90)
    >>> map_cell(cfg, (1, 1, 1), (-1, 0)), map_cell(cfg, (0, 0, 1), (-1, 0))
    ((1, 0, 1), (0, 3, 1))
    >>> map_cell(cfg, (0, 0, 1), (0, 1)) is None
    True
    """
    k, i, j = (int(v) for v in cell)
    d_i, d_j = (int(v) for v in map_offset)
    i, j = i + d_i, j + d_j
    if cfg.wraps_azimuth:
        i %= cfg.n_theta
    if not (0 <= i < cfg.n_theta and 0 <= j < cfg.n_phi):
        return None
    return (k, i, j)


def _get(maps: Any, name: str):
    if isinstance(maps, Mapping):
        return maps.get(name)
    return getattr(maps, name, None)


def _maps_of(maps: Any):
    U, Q, R = _get(maps, "U"), _get(maps, "Q"), _get(maps, "R")
    if U is None or R is None:
        raise ConfigError("perceive must return maps with U, Q and R (uncertainty interest, "
                          "saliency by property, inhibition of return)")
    return np.asarray(U), {k: np.asarray(v) for k, v in dict(Q or {}).items()}, np.asarray(R)


# ------------------------------------------------------------ free-viewing datasets (sec. 6.2.1)
def _default_replay_bvm() -> BVMConfig:
    # a room-sized map around the subject: 0.5-8 m in 8 log-spaced shells (the rooms of
    # stimuli.vr are 6 m across), 5 deg cells over the whole sphere (the subject can turn
    # the virtual head +-150 deg): 72 x 36 x 8 = 20 736 cells
    return BVMConfig(n_distance=8, rho_min=0.5, rho_max=8.0, d_theta_deg=5.0, d_phi_deg=5.0)


@dataclass(frozen=True)
class ReplayOptions:
    """How :func:`dataset_sequences` replays free-viewing runs through the robot's pipeline.

    Parameters
    ----------
    bvm : BVMConfig
        The map the maps and fixated cells live on (default: 0.5-8 m in 8 shells, 5 x 5 deg
        cells over the whole sphere).
    render_width_px : int
        Width of the re-rendered stereo images, px (>= 32). The virtual cameras have the
        subject's display geometry (focal length = viewing distance in pixels, as the session
        rendered the room), so the pipeline sees the visual angle the subject saw, at this
        resolution; the height follows the screen's aspect ratio.
    baseline_m : float
        Stereo baseline of the re-rendered pair, m (default 0.063, the interocular distance
        of the session's camera).
    step_s : float
        BVM time step, s (default 0.05: the 20 Hz rate of the thesis's loop, set by the 50 ms
        audio buffers, sec. 2.3.2).
    frame_rate_hz : float
        Rate of the re-rendered stereo frames (default 15 Hz, the IMPEP cameras'); a step
        receives the newest frame exposed during it.
    num_disparities : int or None
        Disparities searched by the stereo matcher (a multiple of 16, < ``render_width_px``);
        None (default): enough for the map's nearest distance ``rho_min``
        (``f b / rho_min`` pixels, rounded up to a multiple of 16), at most half the image
        width (the matcher finds no match in the first ``num_disparities`` columns).
    calibration : BinauralCalibration or None
        A binaural calibration recording its processor (``impep calibrate binaural``): audition
        then runs on binaural sound rendered along the head trajectory (``audio_fs_hz``) and
        the maps include the auditory saliency. None (default): vision only.
    audio_fs_hz : float
        Sampling rate of the rendered sound, Hz.
    saliency : tuple of str
        Saliency properties the pipeline computes (``impep.models.perception.SALIENCY_PROPERTIES``).
    seed : int
        Seed of the pipeline (written into the sequence file).

    Raises
    ------
    ConfigError
        For out-of-range values.
    """

    bvm: BVMConfig = field(default_factory=_default_replay_bvm)
    render_width_px: int = 160
    baseline_m: float = 0.063
    step_s: float = 0.05
    frame_rate_hz: float = 15.0
    num_disparities: int | None = None
    calibration: Any = None
    audio_fs_hz: float = 16000.0
    saliency: tuple[str, ...] = ("auditory", "face", "optical_flow")
    seed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.bvm, BVMConfig):
            raise ConfigError(f"bvm must be a BVMConfig, got {type(self.bvm).__name__}")
        if int(self.render_width_px) != self.render_width_px or self.render_width_px < 32:
            raise ConfigError(f"render_width_px must be an integer >= 32, got "
                              f"{self.render_width_px!r}")
        for name in ("baseline_m", "step_s", "frame_rate_hz", "audio_fs_hz"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be > 0, got {value!r}")
        if self.num_disparities is not None and self.num_disparities >= self.render_width_px:
            raise ConfigError(f"num_disparities ({self.num_disparities}) must be smaller than "
                              f"render_width_px ({self.render_width_px})")
        object.__setattr__(self, "saliency", tuple(self.saliency))

    def describe(self) -> dict[str, Any]:
        """The options as JSON-serialisable values (written with the sequences)."""
        cfg = self.bvm
        return {"bvm": {"n_distance": cfg.n_distance, "rho_min": cfg.rho_min,
                        "rho_max": cfg.rho_max, "d_theta_deg": cfg.d_theta_deg,
                        "d_phi_deg": cfg.d_phi_deg, "shape": list(cfg.shape)},
                "render_width_px": int(self.render_width_px), "baseline_m": self.baseline_m,
                "step_s": self.step_s, "frame_rate_hz": self.frame_rate_hz,
                "num_disparities": self.num_disparities,
                "audition": self.calibration is not None, "audio_fs_hz": self.audio_fs_hz,
                "saliency": list(self.saliency), "seed": int(self.seed)}


@dataclass(frozen=True, eq=False)
class FreeViewingRun:
    """One recorded room presentation of a free-viewing session, ready for replay.

    Attributes
    ----------
    participant, session, task : str
        Labels (``participant`` without ``sub-``).
    run : int
        BIDS run (one per room presentation).
    scene : stimuli.vr Scene
        The room, from the scene file the session saved under ``/stimuli``.
    stim_file : str
        That file, relative to the stimuli folder.
    scene_duration : float
        How long the room was explored, s.
    head : ndarray, shape ``(n, 7)``
        The head trajectory, one row per shown frame: scene time (s), pan, tilt, roll (rad),
        position x, y, z (m, room frame).
    fixations : DataFrame
        ``onset`` (scene time, s), ``duration`` (s), ``x``, ``y`` (screen pixels).
    geometry : ScreenGeometry
        The screen the gaze was measured on.
    """

    participant: str
    session: str
    task: str
    run: int
    scene: Any
    stim_file: str
    scene_duration: float
    head: np.ndarray
    fixations: pd.DataFrame
    geometry: ScreenGeometry

    @property
    def label(self) -> str:
        return f"sub-{self.participant} ses-{self.session} task-{self.task} run-{self.run}"

    def pose_at(self, scene_time: float):
        """The head pose of the frame on the screen at ``scene_time`` (the last frame shown at
        or before it)."""
        from impep.stimuli.vr.pose import HeadPose

        index = int(np.searchsorted(self.head[:, 0], scene_time, side="right")) - 1
        row = self.head[max(index, 0)]
        return HeadPose(position=tuple(row[4:7]), pan=float(row[1]), tilt=float(row[2]),
                        roll=float(row[3]))


def free_viewing_runs(dataset: Any) -> list[FreeViewingRun]:
    """The free-viewing runs of a loaded dataset (:func:`impep.analysis.load.load_dataset`).

    Each run is one room presentation written by ``impep run <free-viewing protocol>``
    (:mod:`impep.experiments.presentation.vr_trials`): its ``_beh.tsv`` row (scene, stimulus file,
    scene onset and duration), the head trajectory recording, the fixations (from the
    physioevents file, or detected from the samples) and the eye tracker's screen geometry.
    Fixation onsets are moved from the run clock to the scene's.

    Raises
    ------
    DataError
        When the dataset has no free-viewing run, or a run lacks its scene file, head
        trajectory or screen geometry.
    """
    import json

    from impep.stimuli.vr import scene_from_dict

    viewing = getattr(dataset, "viewing", None)
    if viewing is None or len(viewing) == 0 or "stim_file" not in viewing:
        raise DataError("the dataset has no free-viewing runs (no _beh.tsv rows with a scene "
                        "file, as impep run free-viewing-vr writes)", path=str(dataset.root))
    runs = []
    for row in viewing.to_dict("records"):
        pid, session, task, run = (str(row["participant_id"]), str(row["session"]),
                                   str(row["task"]), int(row["run"]))
        where = f"{pid} ses-{session} task-{task} run-{run}"
        path = Path(dataset.root) / "stimuli" / str(row["stim_file"])
        try:
            scene = scene_from_dict(json.loads(path.read_text()), origin=str(path))
        except FileNotFoundError:
            raise DataError(f"{where}: the scene file is missing", path=str(path)) from None
        except (ValueError, ConfigError, OSError) as exc:  # bad JSON or UTF-8, a folder, ...
            raise DataError(f"{where}: unreadable scene file: {exc}", path=str(path)) from None
        head = dataset.head
        if len(head):
            head = head[(head["participant_id"] == pid) & (head["session"].astype(str) == session)
                        & (head["task"] == task) & (head["run"] == run)]
        if len(head) == 0:
            raise DataError(f"{where}: no head trajectory (recording-head physio file)",
                            path=str(dataset.root))
        trajectory = head.sort_values("scene_time")[
            ["scene_time", "head_pan", "head_tilt", "head_roll", "head_x", "head_y",
             "head_z"]].to_numpy(float)
        recordings = [r for r in dataset.recordings if r.participant_id == pid
                      and r.session == session and r.task == task and r.run == run]
        if not recordings:
            raise DataError(f"{where}: no eye-tracking recording", path=str(dataset.root))
        geometry = ScreenGeometry.from_sidecar(recordings[0].sidecar)
        fixations = dataset.fixations
        fixations = fixations[(fixations["participant_id"] == pid)
                              & (fixations["session"].astype(str) == session)
                              & (fixations["task"] == task) & (fixations["run"] == run)
                              & (fixations["recording"] == recordings[0].recording)]
        onset = float(row["scene_onset"])
        table = pd.DataFrame({"onset": fixations["onset"].to_numpy(float) - onset,
                              "duration": fixations["duration"].to_numpy(float),
                              "x": fixations["x"].to_numpy(float),
                              "y": fixations["y"].to_numpy(float)})
        runs.append(FreeViewingRun(pid[4:] if pid.startswith("sub-") else pid, session, task,
                                   run, scene, str(row["stim_file"]),
                                   float(row["scene_duration"]), trajectory,
                                   table.sort_values("onset", ignore_index=True), geometry))
    return runs


@dataclass(frozen=True)
class _Frame:
    """A re-rendered stereo pair (the duck type of ``impep.hardware.interfaces.StereoFrame``)."""

    t: float
    left: np.ndarray
    right: np.ndarray
    moving: bool = False


@dataclass(frozen=True)
class _Buffer:
    """A rendered binaural buffer (the duck type of ``impep.hardware.interfaces.AudioBuffer``)."""

    t: float
    left: np.ndarray
    right: np.ndarray
    fs: float


@dataclass(frozen=True)
class _Encoders:
    """The head tracker's angles as encoder readings (``impep.hardware.interfaces.HeadState``)."""

    t: float
    pan: float
    tilt: float
    moving: bool = False


def replay_camera(geometry: ScreenGeometry, width_px: int, baseline_m: float = 0.063):
    """The stereo camera of a replay: the screen's geometry at ``width_px`` pixels.

    The focal length is the viewing distance in pixels of the rendered image, as the
    free-viewing session rendered the room (:mod:`impep.experiments.presentation.vr_trials`), so the
    image spans the visual angle the screen subtends.
    """
    from impep.models.camera import StereoCameraModel

    height = max(16, round(width_px * geometry.height_px / geometry.width_px))
    focal = geometry.distance_m * width_px / geometry.width_m
    return StereoCameraModel(width=int(width_px), height=int(height), focal_px=float(focal),
                             baseline_m=float(baseline_m))


def replay_config(run: FreeViewingRun, options: ReplayOptions):
    """The ``impep.models.perception.PerceptionConfig`` of a replay (see :func:`replay_run`)."""
    from impep.models.perception import PerceptionConfig, StereoParams

    camera = replay_camera(run.geometry, options.render_width_px, options.baseline_m)
    disparities = options.num_disparities
    if disparities is None:
        nearest = camera.focal_px * camera.baseline_m / options.bvm.rho_min
        disparities = min(16 * math.ceil(nearest / 16), max(16, 16 * (camera.width // 32)))
    return PerceptionConfig(
        bvm=options.bvm, camera=camera, stereo=StereoParams(num_disparities=int(disparities)),
        calibration=options.calibration, use_audition=options.calibration is not None,
        egomotion="encoders", saliency=options.saliency, pan_range_deg=(-180.0, 180.0),
        tilt_range_deg=(-90.0, 90.0), seed=int(options.seed))


def replay_measurements(run: FreeViewingRun, options: ReplayOptions, until_s: float) -> list:
    """The measurements the robot would have received along the subject's head trajectory.

    One ``impep.models.perception.Measurements`` per BVM step of ``options.step_s`` from the room's
    onset to ``until_s`` (scene time): the newest stereo pair exposed during the step,
    re-rendered (:func:`impep.stimuli.vr.render_stereo`) from the head pose on the screen at its
    exposure time; with a calibration, the step's binaural buffer rendered
    (:func:`impep.stimuli.vr.render_ears`) from the pose at its start; and the head tracker's pan
    and tilt as encoder readings (the map's egomotion source: the head pose that set the
    viewpoint is known exactly, no vestibular estimate is needed). Frames are never flagged
    as moving: the rendered views are sharp, as the subject saw them.
    """
    from impep.models.perception import Measurements
    from impep.stimuli.vr import World, render_ears, render_stereo

    world = World(run.scene)
    camera = replay_camera(run.geometry, options.render_width_px, options.baseline_m)
    n_steps = max(1, int(math.floor(until_s / options.step_s + 1e-9)))
    frame_period = 1.0 / options.frame_rate_hz
    n_audio = int(round(options.step_s * options.audio_fs_hz))
    out, next_frame = [], 0.0
    for k in range(n_steps):
        start, end = k * options.step_s, (k + 1) * options.step_s
        frames = []
        while next_frame <= end + 1e-9:
            exposure, next_frame = next_frame, next_frame + frame_period
            if exposure < start - 1e-9:
                continue
            frames = [exposure]
        rendered = []
        if frames:
            pair = render_stereo(world, run.pose_at(frames[-1]), frames[-1], camera)
            rendered = [_Frame(frames[-1], pair.left, pair.right)]
        audio = []
        if options.calibration is not None:
            ears = render_ears(world, run.pose_at(start), start, n_audio, options.audio_fs_hz)
            audio = [_Buffer(start, ears[:, 0], ears[:, 1], options.audio_fs_hz)]
        pose = run.pose_at(end)
        out.append(Measurements(t=end, frames=rendered, audio=audio,
                                head=_Encoders(end, pose.pan, pose.tilt)))
    return out


def replay_run(run: FreeViewingRun, options: ReplayOptions | None = None,
               ) -> tuple[GazeSequence | None, dict[str, Any]]:
    """One free-viewing run replayed into a :class:`GazeSequence` (sec. 6.2.1, Fig. 6.2).

    The chain "the Bayesian model for saccade generation ... is then fed offline with the
    same stimuli as the subject": the room is re-rendered along the subject's own head
    trajectory (:func:`replay_measurements`) and run through
    :func:`impep.models.perception.perceive` (:func:`replay_maps`); each fixation is ray cast in
    the scene from the head pose on the screen at its middle and its eye-in-head direction
    (:func:`fixation_targets`, in the world-aligned neck frame of the head tracker's angles),
    and its cell moved into the egocentric map of the step before its onset; ``R`` is the
    inhibition of return of the subject's previous fixation.

    Fixations that start before the first BVM step (no map yet), after the room ended, look
    at nothing or outside the map are left out (counted in the returned info).

    Returns
    -------
    sequence : GazeSequence or None
        None when no fixation is left.
    info : dict
        ``label``, ``fixations`` (recorded), ``used``, ``before_first_step``,
        ``after_end``, ``off_map``, ``steps``.
    """
    from impep.models.perception import init_perception
    from impep.stimuli.vr import World
    from impep.stimuli.vr.pose import HeadPose

    options = ReplayOptions() if options is None else options
    fix = run.fixations
    onset = fix["onset"].to_numpy(float)
    middle = onset + fix["duration"].to_numpy(float) / 2.0
    step_index = np.floor(onset / options.step_s + 1e-9).astype(int) - 1
    early = step_index < 0
    late = middle > run.scene_duration + 1e-9
    keep = ~(early | late)
    info: dict[str, Any] = {"label": run.label, "fixations": int(len(fix)),
                            "before_first_step": int(early.sum()),
                            "after_end": int((late & ~early).sum())}
    cfg = options.bvm
    world = World(run.scene)
    kept = np.flatnonzero(keep)
    theta_eye, phi_eye = run.geometry.eye_directions(fix["x"].to_numpy(float)[kept],
                                                     fix["y"].to_numpy(float)[kept])
    poses = [run.pose_at(t) for t in middle[kept]]
    reference = HeadPose(position=run.pose_at(0.0).position)  # world-aligned neck frame
    targets = (fixation_targets(cfg, world, poses, theta_eye, phi_eye, middle[kept],
                                reference=reference)
               if kept.size else pd.DataFrame(columns=["k", "i", "j"]))
    neck = targets[["k", "i", "j"]].to_numpy(int).reshape(-1, 3)
    if not kept.size:
        info.update(used=0, off_map=0, steps=0)
        return None, info
    steps = step_index[kept]
    config = replay_config(run, options)
    measurements = replay_measurements(run, options, (int(steps.max()) + 1) * options.step_s)
    maps = replay_maps(config, init_perception(config), measurements, steps,
                       fixated_cells=neck, cells_frame="neck")
    valid = np.all(maps["cells"] >= 0, axis=1)
    info.update(used=int(valid.sum()), off_map=int((~valid).sum()), steps=len(measurements))
    if not valid.any():
        return None, info
    sequence = GazeSequence(maps["U"][valid], {k: v[valid] for k, v in maps["Q"].items()},
                            maps["R"][valid], maps["cells"][valid], subject=run.participant,
                            trial=f"ses-{run.session}_task-{run.task}_run-{run.run}")
    return sequence, info


def dataset_sequences(dataset: Any, options: ReplayOptions | None = None, *,
                      progress: Callable[[int, int], None] | None = None,
                      info: list[dict[str, Any]] | None = None) -> list[GazeSequence]:
    """Gaze sequences of every free-viewing run of a BIDS dataset, for :func:`fit_hierarchy`.

    Parameters
    ----------
    dataset : analysis.load.Dataset or path
        A dataset written by ``impep run <free-viewing protocol>`` (or its root folder).
    options : ReplayOptions or None
        How the runs are replayed (:class:`ReplayOptions`).
    progress : callable or None
        ``progress(done, total)`` after each run.
    info : list or None
        When given, each run's replay summary (:func:`replay_run`) is appended to it.

    Returns
    -------
    list of GazeSequence
        One per run with at least one usable fixation (subject = participant label, trial =
        ``ses-<s>_task-<t>_run-<n>``).

    Raises
    ------
    DataError
        When the dataset has no free-viewing runs or no run has a usable fixation.
    """
    if isinstance(dataset, str | Path):
        from impep.analysis.load import load_dataset

        dataset = load_dataset(dataset)
    runs = free_viewing_runs(dataset)
    sequences = []
    for n, run in enumerate(runs, start=1):
        sequence, summary = replay_run(run, options)
        if info is not None:
            info.append(summary)
        if sequence is not None:
            sequences.append(sequence)
        if progress is not None:
            progress(n, len(runs))
    if not sequences:
        raise DataError("no free-viewing run has a fixation that can be replayed (all before "
                        "the first map step, after the room, or off the map)",
                        path=str(dataset.root))
    return sequences
