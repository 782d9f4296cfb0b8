"""The pure perception pipeline of the IMPEP head (thesis Figs 4.2, 4.5 and 5.6).

One call of :func:`perceive` is one BVM time step of the activity diagram of Fig. 4.5:

1. **IMU -> vestibular filter -> egomotion** (sec. 2.2.2, Fig. 2.13; sec. 2.3.2 "Using the BVM
   for sensory combination ... vestibular sensing"): the IMU samples of the step advance the
   particle filter of :mod:`impep.models.sensors.vestibular`; the head's orientation, expressed as
   the
   azimuth and elevation of its forward axis in the neck frame, becomes an integer index shift
   of the map (the map is egocentric: it turns with the head, and its content is shifted the
   other way so that the world stays put);
2. **camera frames -> stereo -> vision log-likelihoods** (sec. 2.3.3, Fig. 4.7): the newest frame
   of the step, unless it was exposed while the head moved or a gaze shift is under way
   (*saccadic suppression*, sec. 4.2.2), is matched (:class:`~impep.models.frontends.stereo.
   StereoMatcher`) and its depth map scattered on the grid
   (:func:`~impep.models.sensors.vision.make_depth_to_loglik`); the same frame gives the visual
   saliency maps ``Q_C`` (sec. 5.3.1: face detection and optical-flow magnitude on the right,
   dominant, camera, projected through its depth);
3. **audio buffers -> binaural processor -> audition log-likelihoods** (sec. 2.2.2, Fig. 2.12):
   every buffer goes through :func:`~impep.models.frontends.binaural.process_buffer`; each detected
   source's ``Z`` vector gives :func:`~impep.models.sensors.audition.binaural_loglik` and the
   auditory
   saliency ``P([S_C = 1] | Z C)`` (sec. 5.3.2);
4. **BVM step** (eqs 2.12-2.16) with the egomotion shift and the summed log-likelihoods;
5. ``U_C`` (eq. 4.3), ``Q_C`` by property and ``R_C = (1/2)^d_IoR`` (eq. 5.4) -> the gaze
   log-posterior of eq. 5.5 (:mod:`impep.models.hierarchy`) -> the gaze cell and, when the current
   fixation has lasted ``fixation_s``, a gaze-shift command for the head (sec. 4.2.2: fixation
   for a few hundred milliseconds, then the shift with vision suspended).

The function is pure: the state goes in and a new state comes out, nothing is read from a clock
or a device (time comes in with the measurements) and nothing is written. The per-stage
timings it reports are measured, but nothing computed depends on them, so replaying recorded
:class:`Measurements` through :func:`perceive` reproduces the same gaze sequence exactly; the
online loop (:mod:`impep.experiments.active_perception`) and the offline replay of gaze fits
(:mod:`impep.analysis.gaze`) run this same code.

Choices where the thesis is silent (each documented where it is made, and tested)
--------------------------------------------------------------------------------
* **Map frame.** The BVM is kept in the head's egocentric frame, content shifted against the
  head's rotation (the thesis's re-indexing of ``C``); the total shift applied so far is
  :attr:`PerceptionState.map_offset`, so a map azimuth ``theta`` is the neck azimuth ``theta -
  map_offset[0] * d_theta``. Only whole cells are shifted; the remainder stays in the offset
  bookkeeping (the shift is recomputed from the absolute head direction every step), so slow
  rotations are not rounded away.
* **Head direction** comes from the vestibular filter (``egomotion="vestibular"``, the thesis's
  choice) or from the motor encoders (``"encoders"``). When a step brings no IMU sample (the
  IMU failed) the encoders are used, and this is noted in :attr:`PerceptionMaps.notes`.
* **Fixation and saccadic suppression.** A gaze decision is taken only once the current
  fixation has lasted ``fixation_s`` (0.3 s: "a few hundred milliseconds", Carpenter 2004) with
  the head at rest; then either the argmax cell is the fixated cell (the fixation goes on) or a
  shift is commanded. From the command until the encoders report the head at rest again, and
  for any frame flagged as exposed during motion, vision evidence and visual saliency are
  suspended; audition, vestibular sensing and the BVM keep running (the filter's prediction
  goes on, as the thesis's constant-rate requirement asks). The start of a run counts as a
  fixation of the initial direction, so the first decision sees a map that vision has filled.
* **Reach.** The gaze policy chooses only among cells whose centre direction the head can turn
  to (``pan_range_deg``, ``tilt_range_deg`` in the neck frame); cells outside get a
  log-posterior of ``-inf``.
* **Ties.** Cells whose log-posterior is within :data:`TIE_NATS` of the maximum tie. The
  thesis gives two rules: sec. 4.1, step 2 ("In case there is more than one global maximum,
  choose the cell corresponding to the direction closest to the current heading") for active
  exploration, and, with the inhibition of return alone, a head "redirecting gaze to random
  directions at a constant rate" (sec. 5.4, session 5), which only a random choice among the
  tied cells produces (:func:`impep.models.hierarchy.random_tie_break`). So: while
  exploration (``pi_A``) is weighted, its heading rule breaks ties (sessions 1-3); with
  exploration switched off, a tie is broken uniformly at random, from
  :attr:`PerceptionState.gaze_key` (seeded by ``PerceptionConfig.seed``); and a flat
  posterior (every reachable cell ties: no level prefers any cell) keeps the gaze nearest the
  heading in every session (least effort: nothing to look at).
* **IoR.** ``G^{t-1}`` of eq. 5.4 is the fixated cell (the last commanded gaze), carried along
  by the egomotion shifts; before the first shift ``R_C = 1`` everywhere. ``d_IoR`` is the
  angle between directions in degrees (:func:`impep.models.hierarchy.ior_distance`).
* **Held saliency.** Saliency maps are held (and shifted with the map) between the steps that
  refresh them. Face detection may run on every n-th accepted frame only
  (``SaliencyParams.face_every``; the thesis's detector ran at 6 Hz) and a face map survives
  detection runs that miss the face for ``face_hold_s``; the auditory map of the last buffer
  with a detected source survives ``auditory_hold_s`` of silent buffers (speech pauses, the
  energy gate of eq. 2.5). Optical flow is computed between consecutive accepted frames of one
  fixation only (across a shift the whole image moves) and is not held.

Examples
--------
A step with no measurements at all only predicts the map; the gaze stays ahead:

>>> from impep.models.bvm import BVMConfig
>>> cfg = PerceptionConfig(bvm=BVMConfig(n_distance=2, rho_min=1.0, rho_max=2.0,
...                                      d_theta_deg=30, d_phi_deg=30))
>>> state = init_perception(cfg)
>>> state, maps = perceive(cfg, state, Measurements(t=0.05))
>>> maps.U.shape == cfg.bvm.shape, maps.command, maps.phase
(True, None, 'fixating')
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from impep.models import bvm as bvm_lib
from impep.models.bvm import BVMConfig, BVMState
from impep.models.camera import StereoCameraModel
from impep.models.errors import ConfigError, check_range
from impep.models.exploration import uncertainty_interest
from impep.models.frontends import binaural as binaural_lib
from impep.models.frontends.binaural import BinauralConfig, BinauralState
from impep.models.frontends.saliency import (
    detect_faces,
    flow_conspicuity,
    gaussian_spots,
    project_to_grid,
)
from impep.models.frontends.stereo import METHODS, StereoMatcher, to_grey
from impep.models.hierarchy import (
    HierarchyParams,
    ior_map,
    level_log_densities,
    random_tie_break,
)
from impep.models.sensors.audition import BinauralCalibration, binaural_loglik, sound_source_map
from impep.models.sensors.vestibular import (
    SENSOR_TO_EGOCENTRIC,
    VestibularParams,
    VestibularState,
    vestibular_init,
    vestibular_step,
)
from impep.models.sensors.vision import make_depth_to_loglik

__all__ = [
    "EGOMOTION_SOURCES",
    "HEAD_AXES_IMU",
    "Measurements",
    "PerceptionConfig",
    "PERCEPTION_STATE_STATIC",
    "PerceptionMaps",
    "PerceptionState",
    "SALIENCY_PROPERTIES",
    "STAGES",
    "SaliencyParams",
    "StereoParams",
    "TIE_NATS",
    "init_perception",
    "neck_cell",
    "perceive",
]

#: The saliency properties the pipeline computes (sec. 5.3): names of ``Q`` maps.
SALIENCY_PROPERTIES = ("auditory", "face", "optical_flow")

#: Where the head direction for the egomotion shift comes from.
EGOMOTION_SOURCES = ("vestibular", "encoders")

#: Stages whose wall-clock time :func:`perceive` reports, in ms (Fig. 4.5's lanes).
STAGES = ("vestibular", "stereo", "vision_model", "saliency", "binaural", "audition_model",
          "bvm", "gaze", "total")

#: Log-posterior values within this many nats of the maximum count as the same maximum.
TIE_NATS = 1e-4

# The gaze tie-break's PRNG stream: the seed's key folded with this tag, apart from the
# vestibular filter's stream (which the seed's key itself starts).
_GAZE_STREAM = 0x6A2E

#: IMU axes of a unit mounted with the head's egocentric axes (X left, Y up, Z forward), as the
#: simulated IMU of :mod:`impep.hardware.sim` is: the rotation that takes its readings to the
#: vestibular model's sensor axes (X forward, Y left, Z up); pass it as
#: ``PerceptionConfig.imu_to_sensor``.
HEAD_AXES_IMU = tuple(tuple(float(v) for v in row) for row in SENSOR_TO_EGOCENTRIC.T)

_IDENTITY = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


# ------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class StereoParams:
    """Parameters of the stereo front-end (:class:`impep.models.frontends.stereo.StereoMatcher`).

    Parameters
    ----------
    method : {"sgbm", "bm", "population"}
        Matcher (sec. 2.2.2; the thesis's GPU matcher was a basic block matcher with a
        left-right check, which "sgbm" and "bm" both run).
    num_disparities : int
        Disparities searched, a positive multiple of 16; must be smaller than the image width.
    block_size : int or None
        Matching window (None: the matcher's default).
    """

    method: str = "sgbm"
    num_disparities: int = 64
    block_size: int | None = None

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ConfigError(f"stereo method must be one of {list(METHODS)}, got "
                              f"{self.method!r}")
        if (isinstance(self.num_disparities, bool) or int(self.num_disparities)
                != self.num_disparities or self.num_disparities < 16
                or self.num_disparities % 16):
            raise ConfigError(f"num_disparities must be a positive multiple of 16, got "
                              f"{self.num_disparities!r}")


@dataclass(frozen=True)
class SaliencyParams:
    """Parameters of the visual saliency front-end (sec. 5.3.1).

    Parameters
    ----------
    face_sigma_per_width : float
        Spread of each face's Gaussian as a fraction of the face box width, > 0.
    face_min_size_px : int
        Smallest face searched, pixels (>= 8).
    face_min_neighbors : int
        Viola-Jones ``minNeighbors``, >= 0.
    face_scale_factor : float
        Viola-Jones image pyramid step, > 1.
    face_every : int
        Run face detection on every n-th accepted frame (>= 1) and hold its map in between.
    face_hold_s : float
        A face map stays (shifted with the map) through detection runs that find no face
        for up to this long after its last detection, seconds >= 0 (a detector missing one
        frame does not break a fixation).
    auditory_hold_s : float
        The auditory saliency map of the last buffer with a detected source stays for this
        long through buffers without one (the gaps between syllables), seconds >= 0.
    flow_preset : {"ultrafast", "fast", "medium"}
        DIS optical-flow preset.
    flow_min_full_scale_px : float
        Flow magnitude (pixels per frame) that maps to conspicuity 1 at least, > 0.
    """

    face_sigma_per_width: float = 0.5
    face_min_size_px: int = 24
    face_min_neighbors: int = 3
    face_scale_factor: float = 1.1
    face_every: int = 1
    face_hold_s: float = 1.0
    auditory_hold_s: float = 0.5
    flow_preset: str = "fast"
    flow_min_full_scale_px: float = 1.0

    def __post_init__(self) -> None:
        check_range("face_sigma_per_width", self.face_sigma_per_width, low=0.0,
                    low_inclusive=False)
        check_range("face_min_size_px", self.face_min_size_px, low=8)
        check_range("face_min_neighbors", self.face_min_neighbors, low=0)
        check_range("face_scale_factor", self.face_scale_factor, low=1.0, low_inclusive=False)
        check_range("face_hold_s", self.face_hold_s, low=0.0)
        check_range("auditory_hold_s", self.auditory_hold_s, low=0.0)
        if int(self.face_every) != self.face_every or self.face_every < 1:
            raise ConfigError(f"face_every must be an integer >= 1, got {self.face_every!r}")
        if self.flow_preset not in ("ultrafast", "fast", "medium"):
            raise ConfigError(f"flow_preset must be 'ultrafast', 'fast' or 'medium', got "
                              f"{self.flow_preset!r}")
        check_range("flow_min_full_scale_px", self.flow_min_full_scale_px, low=0.0,
                    low_inclusive=False)


def _default_bvm() -> BVMConfig:
    # Fig. 4.14's map: N = 10, rho in [1, 2.5] m, 1 x 2 degree cells, the whole sphere.
    return BVMConfig(n_distance=10, rho_min=1.0, rho_max=2.5, d_theta_deg=1.0, d_phi_deg=2.0)


@dataclass(frozen=True)
class PerceptionConfig:
    """Everything :func:`perceive` needs to know that does not change with the measurements.

    Parameters
    ----------
    bvm : BVMConfig
        The map (default Fig. 4.14's: N = 10, rho 1-2.5 m, 1 deg x 2 deg, 324 000 cells).
    camera : StereoCameraModel
        The rectified stereo pair of the frames (its size must match the images).
    stereo : StereoParams
        Stereo matcher.
    sigma_min : float
        Smallest stereo depth error of eq. 2.18, metres, > 0 (sec. 4.2.3: from the
        calibration's reprojection error).
    p_empty : float
        ``P_Empty`` of the vision direct model, in ]0, 1[.
    calibration : BinauralCalibration or None
        The binaural calibration (eqs 4.9a-d); None switches audition off.
    binaural : BinauralConfig or None
        The binaural processor; None builds it from the calibration's recorded processor
        (``calibration.meta["processor"]``) at the audio buffers' sampling rate.
    use_ild : bool
        Use the ILDs of ``Z`` besides the ITD.
    vestibular : VestibularParams
        The vestibular particle filter.
    imu_to_sensor : 3 x 3 nested tuple
        Rotation taking IMU readings to the vestibular sensor axes (X forward, Y left, Z up):
        the camera-IMU calibration of eqs 4.7-4.8 composed with the axis convention. Identity
        for an IMU with those axes; :data:`HEAD_AXES_IMU` for one with the head's egocentric
        axes (the simulated IMU).
    egomotion : {"vestibular", "encoders"}
        Source of the head direction for the map shift (module docstring).
    hierarchy : HierarchyParams
        Beta parameters of the gaze hierarchy (default: Fig. 5.7's baseline). It may be replaced
        between steps (``dataclasses.replace(config, hierarchy=...)``: top-down adaptivity).
    use_vision, use_audition : bool
        Stage switches: vision (stereo evidence and visual saliency) and audition (binaural
        evidence and auditory saliency).
    saliency : tuple of str
        Saliency properties to compute, a subset of :data:`SALIENCY_PROPERTIES`. A property is
        used only when ``hierarchy`` has parameters for it.
    saliency_params : SaliencyParams
        Visual saliency front-end parameters.
    fixation_s : float
        Shortest fixation before the next gaze decision, seconds, >= 0.
    pan_range_deg, tilt_range_deg : pair of float
        Directions the gaze can be sent to, in the neck frame (degrees).
    seed : int
        Seed of the vestibular filter's PRNG key (written into every output of the loop).

    Raises
    ------
    ConfigError
        For out-of-range values or inconsistent parts.
    """

    bvm: BVMConfig = field(default_factory=_default_bvm)
    camera: StereoCameraModel = field(default_factory=StereoCameraModel)
    stereo: StereoParams = field(default_factory=StereoParams)
    sigma_min: float = 0.02
    p_empty: float = 0.9
    calibration: BinauralCalibration | None = None
    binaural: BinauralConfig | None = None
    use_ild: bool = True
    vestibular: VestibularParams = field(default_factory=VestibularParams)
    imu_to_sensor: tuple = _IDENTITY
    egomotion: str = "vestibular"
    hierarchy: HierarchyParams = field(default_factory=HierarchyParams)
    use_vision: bool = True
    use_audition: bool = True
    saliency: tuple[str, ...] = SALIENCY_PROPERTIES
    saliency_params: SaliencyParams = field(default_factory=SaliencyParams)
    fixation_s: float = 0.3
    pan_range_deg: tuple[float, float] = (-90.0, 90.0)
    tilt_range_deg: tuple[float, float] = (-45.0, 45.0)
    seed: int = 0

    def __post_init__(self) -> None:
        for name, kind in (("bvm", BVMConfig), ("camera", StereoCameraModel),
                           ("stereo", StereoParams), ("vestibular", VestibularParams),
                           ("hierarchy", HierarchyParams), ("saliency_params", SaliencyParams)):
            if not isinstance(getattr(self, name), kind):
                raise ConfigError(f"{name} must be a {kind.__name__}, got "
                                  f"{type(getattr(self, name)).__name__}")
        if self.calibration is not None and not isinstance(self.calibration,
                                                            BinauralCalibration):
            raise ConfigError(f"calibration must be a BinauralCalibration or None, got "
                              f"{type(self.calibration).__name__}")
        if self.binaural is not None and not isinstance(self.binaural, BinauralConfig):
            raise ConfigError(f"binaural must be a BinauralConfig or None, got "
                              f"{type(self.binaural).__name__}")
        if (self.binaural is not None and self.calibration is not None and not np.allclose(
                self.binaural.frequencies, self.calibration.frequencies_hz, rtol=1e-6)):
            raise ConfigError("binaural processor channels differ from the calibration's "
                              "frequencies_hz; use the processor the calibration was made with")
        check_range("sigma_min", self.sigma_min, low=0.0, low_inclusive=False)
        check_range("p_empty", self.p_empty, low=0.0, high=1.0, low_inclusive=False,
                    high_inclusive=False)
        check_range("fixation_s", self.fixation_s, low=0.0, high=60.0)
        if self.egomotion not in EGOMOTION_SOURCES:
            raise ConfigError(f"egomotion must be one of {list(EGOMOTION_SOURCES)}, got "
                              f"{self.egomotion!r}")
        rotation = np.asarray(self.imu_to_sensor, dtype=float)
        if rotation.shape != (3, 3) or not np.allclose(rotation @ rotation.T, np.eye(3),
                                                       atol=1e-6):
            raise ConfigError(f"imu_to_sensor must be a 3 x 3 rotation matrix, got "
                              f"{self.imu_to_sensor!r}")
        object.__setattr__(self, "imu_to_sensor",
                           tuple(tuple(float(v) for v in row) for row in rotation))
        names = tuple(self.saliency)
        unknown = [n for n in names if n not in SALIENCY_PROPERTIES]
        if unknown:
            raise ConfigError(f"saliency properties {unknown} are not computed by the "
                              f"pipeline; choose from {list(SALIENCY_PROPERTIES)}")
        object.__setattr__(self, "saliency", names)
        for name, limit in (("pan_range_deg", 180.0), ("tilt_range_deg", 90.0)):
            try:
                low, high = (float(v) for v in getattr(self, name))
            except (TypeError, ValueError):
                raise ConfigError(f"{name} must be a pair (low, high) in degrees, got "
                                  f"{getattr(self, name)!r}") from None
            if not -limit <= low <= high <= limit:
                raise ConfigError(f"{name} must satisfy -{limit:g} <= low <= high <= "
                                  f"{limit:g}, got {(low, high)}")
            object.__setattr__(self, name, (low, high))
        if self.stereo.num_disparities >= self.camera.width:
            raise ConfigError(f"stereo num_disparities ({self.stereo.num_disparities}) must be "
                              f"smaller than the image width ({self.camera.width} px)")
        if isinstance(self.seed, bool) or int(self.seed) != self.seed:
            raise ConfigError(f"seed must be an integer, got {self.seed!r}")

    @property
    def audition_on(self) -> bool:
        """Whether audition runs (switched on and calibrated)."""
        return self.use_audition and self.calibration is not None

    @property
    def active_saliency(self) -> tuple[str, ...]:
        """Saliency properties computed and weighted by the hierarchy."""
        names = [n for n in self.saliency if n in self.hierarchy.saliency]
        if not self.use_vision:
            names = [n for n in names if n == "auditory"]
        if not self.audition_on:
            names = [n for n in names if n != "auditory"]
        return tuple(names)


# ---------------------------------------------------------------------------- measurements
@dataclass(frozen=True)
class Measurements:
    """What the sensors delivered during one BVM time step (plain data, no devices).

    The items are duck-typed on the sample types of :mod:`impep.hardware.interfaces` (which this
    library does not import): any object with the same attributes will do.

    Parameters
    ----------
    t : float
        Time of the step (its end), seconds; strictly increasing from step to step.
    frames : sequence
        Stereo frames (``t``, ``left``, ``right``, ``moving``), oldest first; the newest is used.
    audio : sequence
        Audio buffers (``t``, ``left``, ``right``, ``fs``), in order, each processed.
    imu : sequence
        IMU samples (``t``, ``gyro``, ``accel``), in order.
    head : object or None
        The encoder reading at ``t`` (``pan``, ``tilt``, ``moving``), radians.
    """

    t: float
    frames: Sequence[Any] = ()
    audio: Sequence[Any] = ()
    imu: Sequence[Any] = ()
    head: Any = None

    def __post_init__(self) -> None:
        check_range("t", self.t)
        for name in ("frames", "audio", "imu"):
            object.__setattr__(self, name, tuple(getattr(self, name)))


# ----------------------------------------------------------------------------------- state
@dataclass(frozen=True)
class PerceptionState:
    """Everything :func:`perceive` carries from one step to the next (immutable, a JAX pytree).

    Registered with ``jax.tree_util``: its leaves are the map, the particles, the PRNG key and
    the other carried values; ``binaural_config`` and ``phase`` are static
    (:data:`PERCEPTION_STATE_STATIC`). ``state.replace(...)`` returns a new state.

    Attributes
    ----------
    t : float or None
        Time of the last step (None before the first).
    step : int
        Steps done.
    bvm : BVMState
        The map ``P(O_C, V_C)``, in the head's egocentric frame.
    vestibular : VestibularState or None
        Particles of the vestibular filter (None until the first IMU sample).
    key : jax.Array
        PRNG key of the vestibular filter.
    gaze_key : jax.Array
        PRNG key of the gaze decision's random tie-break (module docstring, "Ties"); split at
        every step, so a replay with the same seed draws the same numbers.
    imu_t : float or None
        Time of the last IMU sample used.
    reference_rotation : ndarray (3, 3) or None
        Vestibular orientation at the first IMU sample (the neck-frame reference).
    reference_angles : tuple of float
        Neck-frame head direction (pan, tilt) at that sample, radians (anchored to the
        encoders at the end of the first step with IMU samples; 0 without encoders).
    head_direction : tuple of float
        The head's forward direction ``(theta, phi)`` in the neck frame, radians.
    map_offset : tuple of int
        Total egomotion shift ``(d_i, d_j)`` applied to the map since the start.
    binaural : BinauralState or None
        State of the binaural processor.
    binaural_config : BinauralConfig or None
        The processor in use (built at the first buffer when the config gives none).
    fixation_cell : tuple of int or None
        The fixated cell ``G^{t-1}`` (map frame), None before the first shift.
    phase : {"fixating", "shifting"}
        Whether the head fixates or a commanded shift is under way.
    phase_since : float or None
        When the phase began, seconds.
    saliency_q : mapping of str to ndarray
        The held saliency maps (map frame, shifted with it).
    saliency_t : mapping of str to float
        When each held map last had evidence (a detected face, a heard source), seconds.
    last_right : ndarray or None
        Grey right image of the last accepted frame of the current fixation (optical flow).
    frames_used : int
        Frames accepted for vision so far.
    """

    t: float | None
    step: int
    bvm: BVMState
    vestibular: VestibularState | None
    key: Any
    gaze_key: Any
    imu_t: float | None
    reference_rotation: np.ndarray | None
    reference_angles: tuple[float, float]
    head_direction: tuple[float, float]
    map_offset: tuple[int, int]
    binaural: BinauralState | None
    binaural_config: BinauralConfig | None
    fixation_cell: tuple[int, int, int] | None
    phase: str
    phase_since: float | None
    saliency_q: Mapping[str, np.ndarray]
    saliency_t: Mapping[str, float]
    last_right: np.ndarray | None
    frames_used: int

    def replace(self, **changes) -> PerceptionState:
        """A copy with some fields replaced."""
        return dataclasses.replace(self, **changes)


#: The fields of :class:`PerceptionState` that are static for JAX (a string and a
#: configuration object): they go into the pytree's structure, not its leaves.
PERCEPTION_STATE_STATIC = ("binaural_config", "phase")

# A pytree in the flax/numpyro style: jax.tree_util maps over the arrays (map, particles, key,
# held saliency maps), device_put moves them, and the static fields are compared as structure.
jax.tree_util.register_dataclass(
    PerceptionState,
    data_fields=[f.name for f in dataclasses.fields(PerceptionState)
                 if f.name not in PERCEPTION_STATE_STATIC],
    meta_fields=list(PERCEPTION_STATE_STATIC))


@dataclass(frozen=True)
class PerceptionMaps:
    """What one :func:`perceive` step produced.

    Attributes
    ----------
    t : float
        Time of the step, seconds.
    step : int
        Index of the step (0 for the first).
    occupancy : jax.Array, ``bvm.shape``
        ``P(O_C = 1)`` after the step (eq. 2.16a).
    U : jax.Array, ``bvm.shape``
        Uncertainty-based interest (eq. 4.3).
    Q : dict of str to array
        Saliency maps by property (sec. 5.3), those the hierarchy weights.
    R : jax.Array, ``bvm.shape``
        Inhibition of return (eq. 5.4).
    log_posterior : jax.Array, ``bvm.shape``
        ``log P([G^t = C] | ...)`` up to a constant (eq. 5.5), ``-inf`` outside the reach.
    gaze_cell : tuple of int
        The argmax cell (map frame).
    gaze_value : float
        The log-posterior there.
    gaze_angles : tuple of float
        Its bisecting angles ``(theta, phi)`` in the map (head) frame, radians.
    gaze_neck : tuple of float
        The same direction in the neck frame, radians.
    gaze_neck_cell : tuple of int
        The gaze cell's index in the neck frame (:func:`neck_cell`).
    decision : bool
        Whether the fixation was long enough for a gaze decision at this step.
    command : tuple of float or None
        ``(pan, tilt)`` in radians to send to the head (a gaze shift), or None.
    dominant : str or None
        At a decision, the hierarchy level that pulled the gaze most
        (:func:`impep.models.hierarchy.dominant_level`); None when no level pulled the chosen cell
        above its average (a flat posterior: the gaze stays near the heading).
    phase : str
        ``"fixating"`` or ``"shifting"`` after the step.
    shift : tuple of int
        Egomotion shift ``(d_i, d_j)`` applied at this step.
    head_direction : tuple of float
        Head direction ``(theta, phi)`` in the neck frame used for the shift, radians.
    map_offset : tuple of int
        Total shift after the step.
    vision_used : bool
        Whether a frame's evidence entered the map.
    vision_suppressed : bool
        Whether a frame arrived but was suppressed (head moving: saccadic suppression).
    n_buffers, n_sources, n_imu : int
        Audio buffers processed, sound sources detected, IMU samples used.
    timings : dict of str to float
        Wall-clock ms per stage of :data:`STAGES` (reported only; no result depends on it);
        ``gaze`` is U, Q, R, the posterior and the decision.
    notes : tuple of str
        Anything unusual about the step (missing modality, fallbacks).
    """

    t: float
    step: int
    occupancy: Any
    U: Any
    Q: Mapping[str, Any]
    R: Any
    log_posterior: Any
    gaze_cell: tuple[int, int, int]
    gaze_value: float
    gaze_angles: tuple[float, float]
    gaze_neck: tuple[float, float]
    gaze_neck_cell: tuple[int, int, int]
    decision: bool
    command: tuple[float, float] | None
    dominant: str | None
    phase: str
    shift: tuple[int, int]
    head_direction: tuple[float, float]
    map_offset: tuple[int, int]
    vision_used: bool
    vision_suppressed: bool
    n_buffers: int
    n_sources: int
    n_imu: int
    timings: Mapping[str, float]
    notes: tuple[str, ...] = ()


def init_perception(config: PerceptionConfig) -> PerceptionState:
    """The pipeline's state before any measurement: an unknown map, fixating straight ahead.

    Parameters
    ----------
    config : PerceptionConfig

    Returns
    -------
    PerceptionState
    """
    if not isinstance(config, PerceptionConfig):
        raise ConfigError(f"config must be a PerceptionConfig, got {type(config).__name__}")
    return PerceptionState(
        t=None, step=0, bvm=bvm_lib.init_state(config.bvm), vestibular=None,
        key=jax.random.key(int(config.seed)),
        gaze_key=jax.random.fold_in(jax.random.key(int(config.seed)), _GAZE_STREAM),
        imu_t=None, reference_rotation=None,
        reference_angles=(0.0, 0.0), head_direction=(0.0, 0.0), map_offset=(0, 0),
        binaural=None, binaural_config=config.binaural, fixation_cell=None,
        phase="fixating", phase_since=None, saliency_q={}, saliency_t={}, last_right=None,
        frames_used=0)


def neck_cell(cfg: BVMConfig, cell, map_offset) -> tuple[int, int, int]:
    """A map-frame cell's index in the neck frame (the map before any egomotion shift).

    The map content was shifted by ``map_offset = (d_i, d_j)`` cells in total, so map cell
    ``(k, i, j)`` holds what neck cell ``(k, i - d_i, j - d_j)`` holds (azimuth wrapping on a
    360-degree map; elevation clipped to the grid).

    Examples
    --------
    >>> cfg = BVMConfig(n_distance=2, rho_min=1.0, rho_max=2.0, d_theta_deg=90, d_phi_deg=90)
    >>> neck_cell(cfg, (1, 0, 1), (-1, 0))
    (1, 1, 1)
    """
    k, i, j = (int(v) for v in cell)
    d_i, d_j = (int(v) for v in map_offset)
    i = i - d_i
    i = i % cfg.n_theta if cfg.wraps_azimuth else min(max(i, 0), cfg.n_theta - 1)
    j = min(max(j - d_j, 0), cfg.n_phi - 1)
    return (k, i, j)


# -------------------------------------------------------------------------------- pipeline
def perceive(config: PerceptionConfig, state: PerceptionState,
             measurements: Measurements) -> tuple[PerceptionState, PerceptionMaps]:
    """One BVM time step of the active perception system (Figs 4.2, 4.5, 5.6).

    See the module docstring for the stages and the choices made.

    Parameters
    ----------
    config : PerceptionConfig
        The pipeline's configuration.
    state : PerceptionState
        The state after the previous step (:func:`init_perception` for the first).
    measurements : Measurements
        What the sensors delivered since the previous step.

    Returns
    -------
    state : PerceptionState
        The new state.
    maps : PerceptionMaps
        Occupancy, ``U``, ``Q``, ``R``, the gaze posterior and decision, timings.

    Raises
    ------
    ConfigError
        If the inputs do not match the configuration (image sizes, buffer rates) or time does
        not advance.
    """
    if not isinstance(config, PerceptionConfig):
        raise ConfigError(f"config must be a PerceptionConfig, got {type(config).__name__}")
    if not isinstance(state, PerceptionState):
        raise ConfigError(f"state must be a PerceptionState, got {type(state).__name__}")
    if not isinstance(measurements, Measurements):
        raise ConfigError(f"measurements must be a Measurements, got "
                          f"{type(measurements).__name__}")
    t = float(measurements.t)
    if state.t is not None and not t > state.t:
        raise ConfigError(f"measurements.t must increase from step to step: {t!r} after "
                          f"{state.t!r}")
    cfg = config.bvm
    timings = dict.fromkeys(STAGES, 0.0)
    notes: list[str] = []
    start = time.perf_counter()
    head = measurements.head
    head_moving = bool(getattr(head, "moving", False)) if head is not None else False
    phase_since = t if state.phase_since is None else state.phase_since

    # 1. IMU -> vestibular filter -> head direction -> egomotion shift
    clock = time.perf_counter()
    vestibular, key, imu_t, reference, reference_angles, direction, n_imu = _egomotion(
        config, state, measurements, notes)
    target = (int(round(-direction[0] / cfg.d_theta)), int(round(-direction[1] / cfg.d_phi)))
    shift = (target[0] - state.map_offset[0], target[1] - state.map_offset[1])
    map_offset = target
    fixation_cell = _shift_cell(cfg, state.fixation_cell, shift)
    held = {name: _shift_map(cfg, q, shift) for name, q in state.saliency_q.items()}
    held_t = dict(state.saliency_t)
    timings["vestibular"] = _ms(clock)

    # phase bookkeeping: a shift ends when the encoders report the head at rest again
    phase = state.phase
    if phase == "shifting" and not head_moving and t > phase_since:
        phase, phase_since = "fixating", t

    # 2. vision (suppressed while the head moves)
    zeros = _zeros(cfg)
    loglik_occupied, loglik_empty = zeros, zeros
    vision_used = vision_suppressed = False
    last_right, frames_used = state.last_right, state.frames_used
    if phase == "shifting":
        last_right = None
    frame = measurements.frames[-1] if measurements.frames else None
    if frame is not None and config.use_vision:
        if bool(getattr(frame, "moving", False)) or head_moving or phase == "shifting":
            vision_suppressed = True
        else:
            (loglik_occupied, loglik_empty, fresh, last_right,
             frames_used) = _vision(config, frame, last_right, frames_used, timings)
            _refresh(held, held_t, fresh, t, config.saliency_params)
            vision_used = True

    # 3. audition
    binaural_state, binaural_config = state.binaural, state.binaural_config
    n_sources = 0
    auditory = {}
    if config.audition_on and measurements.audio:
        (binaural_state, binaural_config, audio_l1, audio_l0, auditory,
         n_sources) = _audition(config, binaural_state, binaural_config, measurements.audio,
                                timings)
        if audio_l1 is not None:
            loglik_occupied = loglik_occupied + audio_l1
            loglik_empty = loglik_empty + audio_l0
        _refresh(held, held_t, auditory, t, config.saliency_params)
    elif config.audition_on:
        notes.append("no audio buffer")

    # 4. the BVM step with the egomotion shift
    clock = time.perf_counter()
    bvm_state = bvm_lib.step(cfg, state.bvm, loglik_occupied, loglik_empty, shift=shift)
    occupancy = bvm_lib.occupancy(bvm_state)
    occupancy.block_until_ready()
    timings["bvm"] = _ms(clock)

    # 5. U, Q, R -> gaze posterior (one compiled kernel: U, the level densities of eq. 5.5,
    #    their sum, the reach mask, the tie-broken argmax and each level's pull there)
    clock = time.perf_counter()
    _refresh(held, held_t, {}, t, config.saliency_params)
    Q = {name: held.get(name, zeros) for name in config.active_saliency}
    R = _ior(cfg, fixation_cell)
    reach = _reach_mask(cfg, config.pan_range_deg, config.tilt_range_deg, map_offset)
    heading = (direction[0] + map_offset[0] * cfg.d_theta,
               direction[1] + map_offset[1] * cfg.d_phi)
    theta_axis, phi_axis = _direction_axes(cfg)
    # a switched-off (uniform) saliency level adds 0 everywhere: it is left out of the kernel
    weighted = {n: q for n, q in Q.items() if not config.hierarchy.saliency[n].is_uniform}
    U, log_posterior, summary, gaze_key = _gaze_kernel(
        cfg, config.hierarchy, bvm_state, weighted, R, reach, theta_axis, phi_axis,
        jnp.asarray(heading, jnp.float32), state.gaze_key)
    summary = np.asarray(summary)  # one transfer: flat index, its value, each level's pull
    flat, gaze_value, pulls = int(summary[0]), float(summary[1]), summary[2:]
    gaze_cell = tuple(int(v) for v in np.unravel_index(flat, cfg.shape))
    _, theta_c, phi_c = cfg.cell_center(*gaze_cell)
    gaze_angles = (float(theta_c), float(phi_c))
    gaze_neck = (gaze_angles[0] - map_offset[0] * cfg.d_theta,
                 gaze_angles[1] - map_offset[1] * cfg.d_phi)

    # 6. fixation / gaze-shift decision (sec. 4.2.2)
    decision = (phase == "fixating" and not head_moving
                and t - phase_since >= config.fixation_s - 1e-9)
    command = dominant = None
    if decision:
        # the level with the largest pull; None when none pulled (a flat posterior)
        best = int(np.argmax(pulls))
        dominant = _level_names(config.hierarchy, weighted)[best] if pulls[best] > 0 else None
        if gaze_cell != fixation_cell:
            pan = float(np.clip(gaze_neck[0], *np.radians(config.pan_range_deg)))
            tilt = float(np.clip(gaze_neck[1], *np.radians(config.tilt_range_deg)))
            command = (pan, tilt)
            fixation_cell = gaze_cell
            phase, phase_since = "shifting", t
            last_right = None
    timings["gaze"] = _ms(clock)
    timings["total"] = _ms(start)

    new_state = state.replace(
        t=t, step=state.step + 1, bvm=bvm_state, vestibular=vestibular, key=key,
        gaze_key=gaze_key, imu_t=imu_t,
        reference_rotation=reference, reference_angles=reference_angles,
        head_direction=direction, map_offset=map_offset, binaural=binaural_state,
        binaural_config=binaural_config, fixation_cell=fixation_cell, phase=phase,
        phase_since=phase_since, saliency_q=held, saliency_t=held_t, last_right=last_right,
        frames_used=frames_used)
    maps = PerceptionMaps(
        t=t, step=state.step, occupancy=occupancy, U=U, Q=Q, R=R, log_posterior=log_posterior,
        gaze_cell=gaze_cell, gaze_value=gaze_value, gaze_angles=gaze_angles,
        gaze_neck=gaze_neck, gaze_neck_cell=neck_cell(cfg, gaze_cell, map_offset),
        decision=decision, command=command, dominant=dominant, phase=phase, shift=shift,
        head_direction=direction, map_offset=map_offset, vision_used=vision_used,
        vision_suppressed=vision_suppressed, n_buffers=len(measurements.audio),
        n_sources=n_sources, n_imu=n_imu, timings=timings, notes=tuple(notes))
    return new_state, maps


# ---------------------------------------------------------------------------------- stages
def _ms(since: float) -> float:
    return (time.perf_counter() - since) * 1000.0


def _egomotion(config: PerceptionConfig, state: PerceptionState, m: Measurements, notes):
    """Vestibular filter over the step's IMU samples; the head direction in the neck frame."""
    head = m.head
    encoders = None if head is None else (float(head.pan), float(head.tilt))
    vestibular, key, imu_t = state.vestibular, state.key, state.imu_t
    reference, reference_angles = state.reference_rotation, state.reference_angles
    direction = state.head_direction
    samples = m.imu if config.egomotion == "vestibular" else ()
    rotation = None
    first = vestibular is None
    if samples:
        to_sensor = np.asarray(config.imu_to_sensor, dtype=np.float32)
        gyro = np.stack([np.asarray(s.gyro, np.float32) for s in samples]) @ to_sensor.T
        accel = np.stack([np.asarray(s.accel, np.float32) for s in samples]) @ to_sensor.T
        times = np.array([float(s.t) for s in samples])
        if vestibular is None:
            key, sub = jax.random.split(key)
            vestibular, estimate = vestibular_init(config.vestibular, accel[0], sub)
            reference = np.asarray(estimate.rotation, dtype=np.float64)
            gyro, accel, times, imu_t = gyro[1:], accel[1:], times[1:], times[0]
            rotation = reference
        if len(times):
            dts = np.diff(np.concatenate([[imu_t], times])).astype(np.float32)
            if np.any(dts <= 0):
                raise ConfigError("IMU sample times must increase")
            vestibular, key, last = _vestibular_samples(config.vestibular, vestibular, key,
                                                        gyro, accel, dts)
            rotation = np.asarray(last, dtype=np.float64)
            imu_t = float(times[-1])
    if rotation is not None:
        relative = reference.T @ rotation  # sensor axes at the reference
        forward = SENSOR_TO_EGOCENTRIC @ relative @ np.array([1.0, 0.0, 0.0])
        turned = (math.atan2(forward[0], forward[2]),
                  math.atan2(forward[1], math.hypot(forward[0], forward[2])))
        if first and encoders is not None:
            # The reference is the first sample's orientation; the encoders are read at the
            # step's end: anchor the neck frame so that both agree at the end of this step.
            # Without encoders the first sample's orientation is the neck frame.
            reference_angles = (encoders[0] - turned[0], encoders[1] - turned[1])
        direction = (reference_angles[0] + turned[0], reference_angles[1] + turned[1])
    elif encoders is not None and (config.egomotion == "encoders" or vestibular is None
                                   or not samples):
        if config.egomotion == "vestibular":
            notes.append("no IMU sample: head direction from the encoders")
        direction = encoders
    elif config.egomotion == "vestibular":
        notes.append("no IMU sample and no encoder reading: head direction held")
    return vestibular, key, imu_t, reference, reference_angles, direction, len(samples)


@jax.jit
def _vestibular_samples(params, state, key, gyro, accel, dts):
    def body(carry, inputs):
        particles, k = carry
        k, sub = jax.random.split(k)
        particles, estimate = vestibular_step(params, particles, inputs[0], inputs[1],
                                              inputs[2], sub)
        return (particles, k), estimate.rotation

    (state, key), rotations = jax.lax.scan(body, (state, key), (gyro, accel, dts))
    return state, key, rotations[-1]


def _vision(config: PerceptionConfig, frame, last_right, frames_used, timings):
    cfg, camera = config.bvm, config.camera
    clock = time.perf_counter()
    left, right = np.asarray(frame.left), np.asarray(frame.right)
    if left.shape[:2] != (camera.height, camera.width):
        raise ConfigError(f"frames are {left.shape[1]}x{left.shape[0]} pixels but the camera "
                          f"model is {camera.width}x{camera.height}")
    measurement = _matcher(config.stereo, camera).compute(left, right)
    timings["stereo"] = _ms(clock)
    clock = time.perf_counter()
    kernel = make_depth_to_loglik(cfg, camera, sigma_min=config.sigma_min,
                                  p_empty=config.p_empty, view="left")
    loglik_occupied, loglik_empty, _ = kernel(measurement.depth, measurement.confidence)
    loglik_empty.block_until_ready()
    timings["vision_model"] = _ms(clock)
    clock = time.perf_counter()
    names = [n for n in config.active_saliency if n in ("face", "optical_flow")]
    fresh: dict[str, np.ndarray | None] = {}
    grey = to_grey(right, "right")
    if names:
        depth_right = measurement.depth_in_view("right")
        params = config.saliency_params
        if "face" in names and frames_used % params.face_every == 0:
            faces = detect_faces(right, min_size_px=params.face_min_size_px,
                                 min_neighbors=params.face_min_neighbors,
                                 scale_factor=params.face_scale_factor)
            # Each face is certain (1) at the pixel nearest its box centre: the Beta
            # likelihoods of eq. 5.5 are steep near 1, so a peak of 0.9993 (a half-pixel
            # centre) instead of 1 would change the behaviour (sessions 1-2).
            centres = [(round(f.centre[0]), round(f.centre[1])) for f in faces]
            face = gaussian_spots(grey.shape, centres,
                                  [params.face_sigma_per_width * f.width for f in faces])
            fresh["face"] = (project_to_grid(cfg, face, depth_right, camera, view="right")
                             if faces else None)
        if "optical_flow" in names:
            if last_right is not None:
                flow = flow_conspicuity(last_right, grey, preset=params.flow_preset,
                                        min_full_scale_px=params.flow_min_full_scale_px)
                fresh["optical_flow"] = project_to_grid(cfg, flow, depth_right, camera,
                                                        view="right")
            else:
                fresh["optical_flow"] = np.zeros(cfg.shape, np.float32)
    timings["saliency"] = _ms(clock)
    return loglik_occupied, loglik_empty, fresh, grey, frames_used + 1


def _refresh(held: dict, held_t: dict, fresh: Mapping, t: float,
             params: SaliencyParams) -> None:
    """Update the held saliency maps with a step's fresh ones, then expire old ones (in place).

    ``fresh[name]`` is a new map, or None when the front-end ran and found nothing (no face,
    no sound source). A map with evidence replaces the held one. Face and auditory maps are
    dropped once ``face_hold_s`` / ``auditory_hold_s`` have passed since their last evidence;
    optical flow is replaced by every accepted frame (a None drops it).
    """
    hold = {"face": params.face_hold_s, "auditory": params.auditory_hold_s}
    for name, value in fresh.items():
        if value is not None:
            held[name], held_t[name] = value, t
        elif name not in hold:
            held.pop(name, None)
            held_t.pop(name, None)
    for name, seconds in hold.items():
        if name in held and t - held_t.get(name, -math.inf) > seconds + 1e-9:
            del held[name]
            held_t.pop(name, None)


def _audition(config: PerceptionConfig, state, processor, buffers, timings):
    cfg, calibration = config.bvm, config.calibration
    l1 = l0 = None
    q = None
    n_sources = 0
    for buffer in buffers:
        clock = time.perf_counter()
        fs = float(buffer.fs)
        if processor is None:
            processor = _processor_from_calibration(calibration, fs)
        elif abs(processor.fs - fs) > 1e-6:
            raise ConfigError(f"audio buffers at {fs:g} Hz but the binaural processor runs at "
                              f"{processor.fs:g} Hz")
        if state is None:
            state = binaural_lib.init_state(processor)
        state, frame = binaural_lib.process_buffer(processor, state, buffer.left, buffer.right)
        timings["binaural"] += _ms(clock)
        if not frame.cues:
            continue
        clock = time.perf_counter()
        z = np.stack([cue.z for cue in frame.cues])
        occupied, empty = binaural_loglik(cfg, calibration, z, use_ild=config.use_ild)
        l1 = occupied if l1 is None else l1 + occupied
        l0 = empty if l0 is None else l0 + empty
        if "auditory" in config.active_saliency:
            probability = sound_source_map(cfg, calibration, z,
                                           use_ild=config.use_ild).probability
            probability = probability.astype(np.float32)
            q = probability if q is None else np.maximum(q, probability)
        n_sources += len(frame.cues)
        timings["audition_model"] += _ms(clock)
    fresh = {"auditory": q} if "auditory" in config.active_saliency else {}
    return state, processor, l1, l0, fresh, n_sources


def _processor_from_calibration(calibration: BinauralCalibration, fs: float) -> BinauralConfig:
    """The calibration's recorded binaural processor at the buffers' rate ``fs``."""
    fields = calibration.meta.get("processor")
    if not isinstance(fields, Mapping):
        raise ConfigError("the binaural calibration records no processor; give "
                          "PerceptionConfig.binaural explicitly")
    names = {f.name for f in dataclasses.fields(BinauralConfig)} - {"fs"}
    config = BinauralConfig(fs=fs, **{k: v for k, v in fields.items() if k in names})
    if not np.allclose(config.frequencies, calibration.frequencies_hz, rtol=1e-6):
        raise ConfigError("the calibration's channel frequencies do not match its processor")
    return config


@lru_cache(maxsize=8)
def _matcher(params: StereoParams, camera: StereoCameraModel) -> StereoMatcher:
    # OpenCV's matchers keep no state between pairs: one per configuration is reused.
    return StereoMatcher(num_disparities=params.num_disparities, block_size=params.block_size,
                         method=params.method, camera=camera)


@lru_cache(maxsize=64)
def _ior(cfg: BVMConfig, cell) -> jax.Array:
    # R_C changes only when the fixated cell does (a shift or an egomotion shift): cached.
    return jnp.asarray(ior_map(cfg, cell))


@lru_cache(maxsize=4)
def _zeros(cfg: BVMConfig) -> jax.Array:
    return jnp.zeros(cfg.shape, jnp.float32)


def _shift_cell(cfg: BVMConfig, cell, shift):
    """A map cell after the content moved by ``shift``; None when it left the grid."""
    if cell is None:
        return None
    k, i, j = cell
    i, j = i + shift[0], j + shift[1]
    if cfg.wraps_azimuth:
        i %= cfg.n_theta
    elif not 0 <= i < cfg.n_theta:
        return None
    if not 0 <= j < cfg.n_phi:
        return None
    return (int(k), int(i), int(j))


def _shift_map(cfg: BVMConfig, grid, shift):
    """``numpy.roll`` of a map by ``shift`` (azimuth wraps on 360 degrees; 0 shifted in)."""
    d_i, d_j = shift
    if d_i == 0 and d_j == 0:
        return grid
    out = np.asarray(grid)
    if d_i:
        out = np.roll(out, d_i, axis=1)
        if not cfg.wraps_azimuth:
            if d_i > 0:
                out[:, :d_i] = 0.0
            else:
                out[:, d_i:] = 0.0
    if d_j:
        out = np.roll(out, d_j, axis=2)
        if d_j > 0:
            out[:, :, :d_j] = 0.0
        else:
            out[:, :, d_j:] = 0.0
    return out


@lru_cache(maxsize=64)
def _reach_mask(cfg: BVMConfig, pan_range_deg, tilt_range_deg, map_offset) -> jax.Array:
    """Directions (map frame) whose neck-frame angles the head can be turned to."""
    theta = cfg.theta_min + (np.arange(cfg.n_theta) + 0.5) * cfg.d_theta
    phi = cfg.phi_min + (np.arange(cfg.n_phi) + 0.5) * cfg.d_phi
    neck_theta = theta - map_offset[0] * cfg.d_theta
    neck_theta = (neck_theta + np.pi) % (2 * np.pi) - np.pi
    neck_phi = phi - map_offset[1] * cfg.d_phi
    pan = np.radians(pan_range_deg)
    tilt = np.radians(tilt_range_deg)
    ok_theta = (neck_theta >= pan[0] - 1e-9) & (neck_theta <= pan[1] + 1e-9)
    ok_phi = (neck_phi >= tilt[0] - 1e-9) & (neck_phi <= tilt[1] + 1e-9)
    mask = ok_theta[:, None] & ok_phi[None, :]
    if not mask.any():  # the head is beyond its own range (cannot happen with clipped moves)
        mask[:] = True
    return jnp.asarray(mask)


def _level_names(params: HierarchyParams, Q: Mapping[str, Any]) -> tuple[str, ...]:
    """Levels of eq. 5.5 in the order of the kernel's pulls: the keys of
    :func:`impep.models.hierarchy.level_log_densities`, which come out of ``jax.jit`` sorted."""
    return tuple(sorted(("exploration", *[n for n in params.saliency if n in Q], "ior")))


def _gaze(cfg: BVMConfig, params: HierarchyParams, bvm_state: BVMState, Q, R, reach, theta,
          phi, heading, key):
    U = uncertainty_interest(cfg, bvm_state)                       # eq. 4.3
    levels = level_log_densities(params, U, Q, R)                  # eqs 5.1-5.4
    total = levels["exploration"]     # eq. 5.5, summed in the order of gaze_log_posterior
    for name, value in levels.items():
        if name != "exploration":
            total = total + value
    masked = jnp.where(reach[None], total, -jnp.inf)
    best = jnp.max(masked)
    tied = masked >= best - TIE_NATS
    closeness = (jnp.sin(phi)[None, :] * jnp.sin(heading[1])
                 + jnp.cos(phi)[None, :] * jnp.cos(heading[1])
                 * jnp.cos(theta[:, None] - heading[0]))
    score = jnp.where(tied, jnp.broadcast_to(closeness[None], masked.shape), -jnp.inf)
    nearest = jnp.argmax(score.reshape(-1))
    # the tie-break (module docstring, "Ties"): the heading rule of sec. 4.1 while exploration
    # is weighted or when the posterior is flat, else uniformly at random (sec. 5.4, session 5)
    drawn, key = random_tie_break(key, masked, tied)
    exploring = ~((params.exploration.alpha == 1.0) & (params.exploration.beta == 1.0))
    flat_posterior = jnp.all(tied | ~reach[None])
    flat = jnp.where(exploring | flat_posterior, nearest, drawn)
    # each level's pull at the chosen cell: its log-density there minus its mean over all
    # cells (the advantage of models.hierarchy.dominant_level)
    pulls = [levels[name].reshape(-1)[flat] - jnp.mean(levels[name])
             for name in _level_names(params, Q)]
    summary = jnp.stack([flat.astype(jnp.float32), masked.reshape(-1)[flat], *pulls])
    return U, masked, summary, key


_gaze_kernel = jax.jit(_gaze, static_argnums=0)


@lru_cache(maxsize=8)
def _direction_axes(cfg: BVMConfig):
    theta = cfg.theta_min + (np.arange(cfg.n_theta) + 0.5) * cfg.d_theta
    phi = cfg.phi_min + (np.arange(cfg.n_phi) + 0.5) * cfg.d_phi
    return jnp.asarray(theta, jnp.float32), jnp.asarray(phi, jnp.float32)
