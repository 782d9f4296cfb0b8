"""Rerun recordings (``.rrd``) of a BVM time series: the map, the head, gaze and every signal.

One :class:`RerunLogger` writes one run to one ``.rrd`` file on one timeline (simulated or
real time, seconds since the start of the run). The active-perception loop calls
:meth:`RerunLogger.log_step` (plain arrays) or :meth:`RerunLogger.log_perception` (a
:class:`impep.models.perception.PerceptionMaps` as it comes out of ``perceive``) once per BVM step;
``impep view out.rrd`` opens the file in the rerun viewer. :func:`read_recording` re-reads a
file with rerun's own reader (:class:`rerun.chunk.RrdReader`) and summarises it.

What is logged, and where (entity paths; the stable part of this module's contract)
-------------------------------------------------------------------------------------
``run``                        static: JSON text of the run's description (seed, scenario, map)
``world``                      static: view coordinates ``LUF`` (see *Frames* below)
``world/map/occupied``         cells with ``P(O_C = 1) > threshold`` as oriented 3-D boxes (or
                               points), grey from the cyclopean image, alpha from probability
                               (Fig. 2.19 rule, :func:`alpha_from_probability`)
``world/map/velocity``         red arrows for drawn cells whose velocity distribution is not
                               uniform, along the most probable local motion (Fig. 2.19)
``world/head``                 the head pose (rotation from pan/tilt), with
``world/head/forward``         its forward axis as an arrow, and
``world/head/camera``          a pinhole camera showing the cyclopean (or left) image in 3-D
``world/gaze``                 the gaze arrow, origin -> chosen cell (sec. 4.1 step 3, eq. 5.5)
``world/audio``                arrows along the audio-derived directions (MAP sound directions)
``images/<name>``              camera images (``left``, ``right``, ``cyclopean``, ...)
``maps/<name>``                direction images (azimuth x elevation, maximum over distance) of
                               ``uncertainty_interest`` (U_C, eq. 4.3), ``gaze_posterior``
                               (eq. 5.5, normalised to a maximum of 1), ``saliency/<property>``
                               (Q_C, sec. 5.3) and ``inhibition_of_return`` (R_C, eq. 5.4)
``audio/azimuth_deg``          azimuths of the audio-derived directions, degrees (one series per
                               source index)
``head/pan_deg``, ``head/tilt_deg``  head direction, degrees
``gaze/azimuth_deg``, ``gaze/elevation_deg``  gaze direction, degrees
``imu/<angle>_deg``            IMU / vestibular angles (yaw, pitch, roll ...), degrees
``timings/<stage>_ms``         per-stage wall-clock times, milliseconds
``map/occupied_cells``         number of cells above the threshold (all of them, not only drawn)
``events``                     text log: gaze decisions with the dominating behaviour, notes

Frames
------
impep's egocentric frame (DESIGN sec. 3, thesis Fig. 2.16 caption) is X to the left, Y up, Z
forward, a right-handed frame; rerun names it ``LUF`` and the recording declares it on
``world``, so the viewer shows "up" as up and "forward" into the screen without any change of
coordinates: every 3-D position is logged exactly as the library computes it. ``world`` is the
neck frame (the frame the head turns in). The BVM is kept in the head's frame, shifted by whole
cells against the head's rotation (``PerceptionState.map_offset``); a map azimuth ``theta`` is
the neck azimuth ``theta - map_offset[0] * d_theta`` (likewise elevation), so cells are placed
at their neck-frame positions and a world-fixed object stays put in the viewer while the head
turns. The head's pose is the rotation ``R_y(pan) R_x(-tilt)`` (pan positive to the left about
+Y, tilt positive up), which turns the forward axis +Z to the direction ``(pan, tilt)``. The
camera is the cyclopean view of :class:`impep.models.camera.StereoCameraModel` (image u to the
right,
v down), logged as a rerun pinhole in ``RDF`` coordinates under a 180-degree turn about Z.

Choices where the thesis is silent
----------------------------------
* **Boxes.** A log-spherical cell is drawn as the box tangent to it at its centre: depth
  ``Δρ`` along the line of sight, ``ρ cos(φ) Δθ`` by ``ρ Δφ`` across it (the cell's size at
  its centre distance), rotated like the head's pose by the cell's bisecting angles.
* **Grey** (Fig. 2.19: "an average of grayscale levels taken from the cyclopean view"): the
  mean grey of the cyclopean pixels whose line of sight lies in the cell's direction (all
  distances share it: a pixel sees only the first surface). Directions no pixel sees are drawn
  in a light blue-grey (:data:`UNSEEN_COLOUR`), so cells made by audition alone stand out.
* **Non-uniform velocity**: ``max_v P(V_C = v) - min_v P(V_C = v) > velocity_tolerance``
  (0.05); the arrow points from the cell's centre to the centre of the neighbour along the most
  probable velocity (skipped when that is "stay"), with the cell's alpha.
* **Budget.** At most ``max_cells`` cells (the most probable) are drawn per map, and maps,
  images and slices are written at most every ``map_interval_s`` seconds of the timeline (and
  always when a step is flagged ``key_frame``, e.g. a gaze decision); scalars go in at every
  step. A 1 x 2 degree full-sphere map holds 324,000 cells; without a budget a recording would
  grow by megabytes per step.
* Only the run's own timeline is written (rerun's ``log_time``/``log_tick`` are switched off),
  so a recording has exactly one timeline.

References
----------
Thesis sec. 2.3 (the BVM), Fig. 2.19 (rendering rule), Figs 4.13-4.16 and 5.8-5.13 (what a
run looks like), eq. 4.3 (U_C), eqs 5.4-5.5 (R_C, gaze posterior).

Examples
--------
>>> import tempfile, pathlib
>>> import numpy as np
>>> from impep.models.bvm import BVMConfig
>>> cfg = BVMConfig(n_distance=4, rho_min=1.0, rho_max=3.0, d_theta_deg=30, d_phi_deg=30)
>>> path = pathlib.Path(tempfile.mkdtemp()) / "run.rrd"
>>> occupancy = np.full(cfg.shape, 0.5, np.float32)
>>> occupancy[1, 5, 3] = 0.9
>>> with RerunLogger(path, cfg, map_interval_s=0.0, run_info={"seed": 1}) as rec:
...     for step in range(3):
...         drawn = rec.log_step(0.1 * step, occupancy, timings={"bvm": 1.0})
>>> summary = read_recording(path)
>>> summary.n_time_points, "world/map/occupied" in summary.entity_paths, drawn
(3, True, 1)
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from impep.models.bvm import VELOCITIES, VELOCITY_OFFSETS, BVMConfig
from impep.models.camera import StereoCameraModel
from impep.models.errors import ConfigError, DataError, check_range
from impep.models.frames import cartesian_to_spherical, spherical_to_cartesian

__all__ = [
    "ENTITY_PATHS",
    "RecordingSummary",
    "RerunLogger",
    "UNSEEN_COLOUR",
    "alpha_from_probability",
    "cell_geometry",
    "direction_grey",
    "direction_image",
    "head_rotation",
    "read_recording",
    "velocity_arrows",
]

#: Colour (RGB) of drawn cells in directions that no cyclopean pixel sees.
UNSEEN_COLOUR = (170, 180, 200)

#: Entity paths a full :meth:`RerunLogger.log_step` writes (``images/*``, ``maps/saliency/*``,
#: ``imu/*`` and ``timings/*`` add one path per name given).
ENTITY_PATHS = (
    "run", "world", "world/map/occupied", "world/map/velocity", "world/head",
    "world/head/forward", "world/head/camera", "world/gaze", "world/audio",
    "maps/uncertainty_interest", "maps/gaze_posterior", "maps/inhibition_of_return",
    "audio/azimuth_deg", "head/pan_deg", "head/tilt_deg", "gaze/azimuth_deg",
    "gaze/elevation_deg", "map/occupied_cells", "events",
)

_VELOCITY_RGB = (220, 30, 30)
_GAZE_RGB = (255, 170, 0)
_AUDIO_RGB = (40, 140, 255)
_HEAD_RGB = (60, 200, 90)


# ------------------------------------------------------------------------------ pure helpers
def alpha_from_probability(p, threshold: float = 0.6):
    """Opacity of a cell from its occupancy probability (thesis Fig. 2.19 rule).

    "60 % probability corresponds to maximum transparency, while 100 % probability corresponds
    to maximum opacity": alpha rises linearly from 0 at ``threshold`` to 1 at ``P = 1``.

    Parameters
    ----------
    p : array_like
        ``P(O_C = 1)``, in [0, 1].
    threshold : float
        Probability drawn fully transparent, in [0, 1[ (0.6 in Fig. 2.19).

    Returns
    -------
    ndarray
        Alpha in [0, 1] (0 at and below the threshold).

    Examples
    --------
    >>> alpha_from_probability([0.5, 0.6, 0.8, 1.0]).round(6).tolist()
    [0.0, 0.0, 0.5, 1.0]
    """
    check_range("threshold", threshold, low=0.0, high=1.0, high_inclusive=False)
    p = np.asarray(p, dtype=np.float64)
    return np.clip((p - threshold) / (1.0 - threshold), 0.0, 1.0)


def head_rotation(pan: float, tilt: float) -> np.ndarray:
    """Rotation matrix of a head turned to azimuth ``pan`` and elevation ``tilt`` (radians).

    ``R = R_y(pan) R_x(-tilt)`` in the egocentric frame (X left, Y up, Z forward): it maps the
    forward axis +Z to the direction of azimuth ``pan`` (positive left) and elevation ``tilt``
    (positive up), and keeps the head's X axis horizontal (a pan-tilt head has no roll).

    Examples
    --------
    >>> import math
    >>> from impep.models.frames import cartesian_to_spherical
    >>> forward = head_rotation(math.radians(30), math.radians(10)) @ [0.0, 0.0, 1.0]
    >>> [round(math.degrees(float(a)), 6) for a in cartesian_to_spherical(*forward)[1:]]
    [30.0, 10.0]
    """
    c_p, s_p = math.cos(pan), math.sin(pan)
    c_t, s_t = math.cos(-tilt), math.sin(-tilt)
    r_y = np.array([[c_p, 0.0, s_p], [0.0, 1.0, 0.0], [-s_p, 0.0, c_p]])
    r_x = np.array([[1.0, 0.0, 0.0], [0.0, c_t, -s_t], [0.0, s_t, c_t]])
    return r_y @ r_x


def cell_geometry(cfg: BVMConfig, k, i, j, map_offset=(0, 0)) -> dict[str, np.ndarray]:
    """Cartesian boxes of log-spherical cells, placed in the neck frame.

    Parameters
    ----------
    cfg : BVMConfig
        Map geometry.
    k, i, j : array_like of int
        Cell indices (distance, azimuth, elevation), equal shapes ``(n,)``.
    map_offset : tuple of int
        The map's total egomotion shift ``(d_i, d_j)``: the neck-frame direction of a map
        direction ``(theta, phi)`` is ``(theta - d_i * d_theta, phi - d_j * d_phi)``.

    Returns
    -------
    dict
        ``centres`` (n, 3) metres (neck frame), ``half_sizes`` (n, 3) metres (across in
        azimuth, across in elevation, along the line of sight), ``quaternions`` (n, 4) xyzw
        rotating each box's local axes to the neck frame, and ``rho``, ``theta``, ``phi``
        (neck-frame spherical centres).

    Examples
    --------
    >>> cfg = BVMConfig(n_distance=4, rho_min=1.0, rho_max=3.0, d_theta_deg=30, d_phi_deg=30)
    >>> g = cell_geometry(cfg, [0], [6], [3])
    >>> g["centres"].round(3).tolist()
    [[0.251, 0.26, 0.937]]
    """
    k, i, j = (np.asarray(a, dtype=np.int64).ravel() for a in (k, i, j))
    rho, theta, phi = cfg.cell_center(k, i, j)
    theta = theta - map_offset[0] * cfg.d_theta
    phi = phi - map_offset[1] * cfg.d_phi
    edges = cfg.distance_edges()
    depth = edges[k + 1] - edges[k]
    x, y, z = spherical_to_cartesian(rho, theta, phi)
    half = np.stack([0.5 * rho * np.cos(phi) * cfg.d_theta, 0.5 * rho * cfg.d_phi,
                     0.5 * depth], axis=-1)
    return {
        "centres": np.stack([x, y, z], axis=-1),
        "half_sizes": half,
        "quaternions": _yaw_pitch_quaternions(theta, phi),
        "rho": np.asarray(rho, dtype=np.float64),
        "theta": np.asarray(theta, dtype=np.float64),
        "phi": np.asarray(phi, dtype=np.float64),
    }


def velocity_arrows(cfg: BVMConfig, velocity, k, i, j, map_offset=(0, 0),
                    tolerance: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Velocity arrows of cells whose local-motion distribution is not uniform (Fig. 2.19).

    Parameters
    ----------
    cfg : BVMConfig
        Map geometry.
    velocity : array_like, ``cfg.shape + (7,)``
        ``P(V_C = v)`` of every cell (:func:`impep.models.bvm.velocity`), last axis in the order of
        :data:`impep.models.bvm.VELOCITIES`.
    k, i, j : array_like of int
        The cells to consider (normally the drawn, occupied ones), shapes ``(n,)``.
    map_offset : tuple of int
        As in :func:`cell_geometry`.
    tolerance : float
        A distribution is non-uniform when ``max P - min P > tolerance``.

    Returns
    -------
    selected : ndarray of int, (m,)
        Positions (into ``k``, ``i``, ``j``) of the cells that get an arrow.
    vectors : ndarray, (m, 3)
        From each cell's centre to the centre of its neighbour along the most probable
        velocity (metres, neck frame). Cells whose most probable velocity is "stay" get none.

    Examples
    --------
    >>> cfg = BVMConfig(n_distance=4, rho_min=1.0, rho_max=3.0, d_theta_deg=30, d_phi_deg=30)
    >>> v = np.full(cfg.shape + (7,), 1 / 7)
    >>> v[2, 6, 3] = [0.1, 0.4, 0.1, 0.1, 0.1, 0.1, 0.1]   # moving away (+rho)
    >>> selected, vectors = velocity_arrows(cfg, v, [2, 1], [6, 6], [3, 3])
    >>> selected.tolist(), bool(vectors[0, 2] > 0)
    ([0], True)
    """
    velocity = np.asarray(velocity)
    if velocity.shape != cfg.shape + (len(VELOCITIES),):
        raise ConfigError(f"velocity must have shape {cfg.shape + (len(VELOCITIES),)}, "
                          f"got {velocity.shape}")
    k, i, j = (np.asarray(a, dtype=np.int64).ravel() for a in (k, i, j))
    p = velocity[k, i, j]
    best = np.argmax(p, axis=-1)
    moving = (p.max(axis=-1) - p.min(axis=-1) > tolerance) & (best != VELOCITIES.index("stay"))
    selected = np.flatnonzero(moving)
    offsets = np.asarray(VELOCITY_OFFSETS)[best[selected]]
    start = _unbounded_centres(cfg, k[selected], i[selected], j[selected], map_offset)
    end = _unbounded_centres(cfg, k[selected] + offsets[:, 0], i[selected] + offsets[:, 1],
                             j[selected] + offsets[:, 2], map_offset)
    return selected, end - start


def direction_grey(cfg: BVMConfig, camera: StereoCameraModel, image) -> np.ndarray:
    """Mean grey level of the cyclopean pixels seen in each map direction (Fig. 2.19).

    Parameters
    ----------
    cfg : BVMConfig
        Map geometry.
    camera : StereoCameraModel
        The camera whose cyclopean view the image is.
    image : array_like, (height, width) or (height, width, 3)
        Cyclopean image (any numeric type; colour is averaged to grey).

    Returns
    -------
    ndarray, (n_theta, n_phi), float64
        Mean grey per direction in the image's units; NaN where no pixel looks.

    Examples
    --------
    >>> cam = StereoCameraModel(width=64, height=48, focal_px=60)
    >>> cfg = BVMConfig(n_distance=2, rho_min=1.0, rho_max=2.0, d_theta_deg=10, d_phi_deg=10)
    >>> grey = direction_grey(cfg, cam, np.full((48, 64), 7.0))
    >>> float(np.nanmax(grey)), bool(np.isnan(grey[0, 0]))
    (7.0, True)
    """
    return _DirectionAverager(cfg, camera)(image)


def direction_image(grid, reduce: str = "max") -> np.ndarray:
    """A map as an image of directions: rows elevation (top = up), columns azimuth (left = left).

    Parameters
    ----------
    grid : array_like, (N, n_theta, n_phi)
        A per-cell map (U_C, Q_C, a posterior...).
    reduce : {"max", "sum", "mean"}
        How the distance axis is collapsed (saliency is a maximum along a direction, sec. 5.3.1).

    Returns
    -------
    ndarray, (n_phi, n_theta)
        ``image[r, c]`` is direction ``(i = n_theta - 1 - c, j = n_phi - 1 - r)``: azimuth is
        positive to the left, so it decreases from left to right as on a panorama.

    Examples
    --------
    >>> g = np.zeros((2, 3, 2)); g[1, 0, 1] = 5.0
    >>> direction_image(g).tolist()
    [[0.0, 0.0, 5.0], [0.0, 0.0, 0.0]]
    """
    grid = np.asarray(grid, dtype=np.float64)
    if grid.ndim != 3:
        raise ConfigError(f"grid must be 3-D (N, n_theta, n_phi), got shape {grid.shape}")
    reducers = {"max": np.max, "sum": np.sum, "mean": np.mean}
    if reduce not in reducers:
        raise ConfigError(f"reduce must be one of {sorted(reducers)}, got {reduce!r}")
    return reducers[reduce](grid, axis=0).T[::-1, ::-1].copy()


# ---------------------------------------------------------------------------------- logger
class RerunLogger:
    """Write a BVM time series to an ``.rrd`` file, one call per BVM step.

    Parameters
    ----------
    path : str or Path
        The ``.rrd`` file to write (its folder is created; an existing file is replaced).
    cfg : BVMConfig
        The map's geometry.
    camera : StereoCameraModel or None
        The stereo head's camera; enables the cyclopean grey of cells and the 3-D pinhole.
    threshold : float
        Cells with ``P(O_C = 1) > threshold`` are drawn (0.6, Fig. 2.19); in [0, 1[.
    cells : {"boxes", "points"}
        Draw cells as oriented boxes or as points at their centres.
    max_cells : int
        At most this many cells (the most probable) are drawn per map.
    map_interval_s : float
        Maps, images and slices are written at most this often (seconds of the timeline);
        0 writes them at every step.
    velocity_tolerance : float
        See :func:`velocity_arrows`.
    jpeg_quality : int or None
        Camera images are stored as JPEG of this quality (1-100); None stores raw pixels
        (a 640 x 480 colour frame is 0.9 MB raw, tens of kB as JPEG).
    timeline : str
        Name of the run's timeline (seconds since the start of the run).
    application_id : str
        Rerun application id (groups recordings in the viewer).
    recording_name : str or None
        Name shown in the viewer (defaults to the file's stem).
    run_info : mapping or None
        JSON-serialisable description of the run (seed, scenario, protocol...), written as
        the static text document ``run`` together with the map geometry.

    Raises
    ------
    ConfigError
        If a parameter is out of range.

    Notes
    -----
    Use as a context manager, or call :meth:`close`; data is flushed to the file at close.
    Times must not decrease from call to call.
    """

    def __init__(self, path, cfg: BVMConfig, *, camera: StereoCameraModel | None = None,
                 threshold: float = 0.6, cells: str = "boxes", max_cells: int = 5000,
                 map_interval_s: float = 0.25, velocity_tolerance: float = 0.05,
                 jpeg_quality: int | None = 85, timeline: str = "time",
                 application_id: str = "impep", recording_name: str | None = None,
                 run_info: Mapping | None = None) -> None:
        import rerun as rr  # deferred: rerun-sdk loads a native library (~0.5 s)

        if not isinstance(cfg, BVMConfig):
            raise ConfigError(f"cfg must be a BVMConfig, got {type(cfg).__name__}")
        if camera is not None and not isinstance(camera, StereoCameraModel):
            raise ConfigError(f"camera must be a StereoCameraModel, got {type(camera).__name__}")
        check_range("threshold", threshold, low=0.0, high=1.0, high_inclusive=False)
        if cells not in ("boxes", "points"):
            raise ConfigError(f"cells must be 'boxes' or 'points', got {cells!r}")
        check_range("max_cells", max_cells, low=1)
        check_range("map_interval_s", map_interval_s, low=0.0)
        check_range("velocity_tolerance", velocity_tolerance, low=0.0, high=1.0)
        if jpeg_quality is not None:
            check_range("jpeg_quality", jpeg_quality, low=1, high=100)
        if not timeline or not isinstance(timeline, str):
            raise ConfigError(f"timeline must be a non-empty string, got {timeline!r}")
        self.path = Path(path)
        self.cfg = cfg
        self.camera = camera
        self.threshold = float(threshold)
        self.cells = cells
        self.max_cells = int(max_cells)
        self.map_interval_s = float(map_interval_s)
        self.velocity_tolerance = float(velocity_tolerance)
        self.jpeg_quality = None if jpeg_quality is None else int(jpeg_quality)
        self.timeline = timeline
        self.n_steps = 0
        self._rr = rr
        self._last_t: float | None = None
        self._last_map_t: float | None = None
        self._blueprint_names: set[str] | None = None
        self._averager = _DirectionAverager(cfg, camera) if camera is not None else None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rec = rr.RecordingStream(application_id, make_default=False,
                                       make_thread_default=False)
        self._rec.set_log_time_enabled(False)
        self._rec.set_log_tick_enabled(False)
        self._rec.save(str(self.path))
        self._rec.send_recording_name(recording_name or self.path.stem)
        self._log_static(run_info or {})

    # ------------------------------------------------------------------------- lifecycle
    def __enter__(self) -> RerunLogger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Flush everything to the file and close it (idempotent)."""
        if self._rec is not None:
            self._rec.flush()
            self._rec.disconnect()
            self._rec = None

    # --------------------------------------------------------------------------- logging
    def log_step(self, t: float, occupancy, *, velocity=None, map_offset=(0, 0),
                 head: tuple[float, float] | None = None,
                 gaze: tuple[float, float] | None = None, gaze_distance: float | None = None,
                 cyclopean=None, images: Mapping[str, Any] | None = None,
                 uncertainty_interest=None, gaze_log_posterior=None,
                 saliency: Mapping[str, Any] | None = None, inhibition_of_return=None,
                 audio_directions: Sequence[tuple[float, float]] | None = None,
                 imu_angles: Mapping[str, float] | None = None,
                 timings: Mapping[str, float] | None = None,
                 events: Sequence[str] = (), key_frame: bool = False) -> int:
        """Log one BVM step at time ``t``.

        Parameters
        ----------
        t : float
            Time of the step, seconds since the start of the run (not decreasing).
        occupancy : array_like, ``cfg.shape``
            ``P(O_C = 1)`` (eq. 2.16a), map frame.
        velocity : array_like, ``cfg.shape + (7,)``, optional
            ``P(V_C)`` (eq. 2.16b) for the velocity arrows.
        map_offset : tuple of int
            The map's total egomotion shift (see *Frames* in the module docstring).
        head : (pan, tilt) or None
            Head direction in the neck frame, radians.
        gaze : (theta, phi) or None
            Gaze direction in the neck frame, radians.
        gaze_distance : float or None
            Length of the gaze arrow (the gaze cell's distance), metres; ``rho_max`` if None.
        cyclopean : array_like (height, width[, 3]) or None
            Cyclopean image, grey levels on the 0-255 scale (any dtype, e.g. the float32
            :attr:`~impep.models.frontends.stereo.StereoResult.cyclopean`): cell greys,
            ``images/cyclopean`` and the 3-D pinhole.
        images : mapping of str to array, optional
            Further camera images (``left``, ``right``...; 0-255 scale), logged under
            ``images/<name>``.
        uncertainty_interest, gaze_log_posterior, inhibition_of_return : array_like, optional
            ``U_C`` (eq. 4.3), ``log P(G = C | ...)`` (eq. 5.5) and ``R_C`` (eq. 5.4) over the
            grid; logged as direction images (maximum over distance).
        saliency : mapping of str to array_like, optional
            ``Q_C`` by property (sec. 5.3), logged under ``maps/saliency/<property>``.
        audio_directions : sequence of (theta, phi), optional
            Audio-derived source directions in the neck frame, radians.
        imu_angles : mapping of str to float, optional
            IMU / vestibular angles by name (``yaw``, ``pitch``, ``roll``), radians.
        timings : mapping of str to float, optional
            Per-stage wall-clock times, milliseconds.
        events : sequence of str
            Text lines for the ``events`` log (decisions, notes).
        key_frame : bool
            Write the maps even if ``map_interval_s`` has not elapsed (e.g. a gaze shift).

        Returns
        -------
        int
            Number of cells drawn at this step (0 when the maps were not written).

        Raises
        ------
        ConfigError
            If an array has the wrong shape or ``t`` goes backwards.
        ImpepError
            If the logger is closed.
        """
        rr = self._rr
        rec = self._require_open()
        t = float(t)
        check_range("t", t)
        if self._last_t is not None and t < self._last_t:
            raise ConfigError(f"t must not decrease: got {t} after {self._last_t}")
        occupancy = self._grid("occupancy", occupancy)
        self._last_t = t
        self.n_steps += 1
        rec.set_time(self.timeline, duration=t)

        above = occupancy > self.threshold
        rec.log("map/occupied_cells", rr.Scalars(float(np.count_nonzero(above))))
        if head is not None:
            rec.log("head/pan_deg", rr.Scalars(math.degrees(head[0])))
            rec.log("head/tilt_deg", rr.Scalars(math.degrees(head[1])))
        if gaze is not None:
            rec.log("gaze/azimuth_deg", rr.Scalars(math.degrees(gaze[0])))
            rec.log("gaze/elevation_deg", rr.Scalars(math.degrees(gaze[1])))
        if audio_directions is not None and len(audio_directions):
            azimuths = np.degrees([float(d[0]) for d in audio_directions])
            rec.log("audio/azimuth_deg", rr.Scalars(azimuths))
        for name, angle in (imu_angles or {}).items():
            rec.log(f"imu/{_part(name)}_deg", rr.Scalars(math.degrees(float(angle))))
        for name, ms in (timings or {}).items():
            rec.log(f"timings/{_part(name)}_ms", rr.Scalars(float(ms)))
        for line in events:
            rec.log("events", rr.TextLog(str(line), level="INFO"))

        due = (key_frame or self._last_map_t is None
               or t - self._last_map_t >= self.map_interval_s - 1e-9)
        if not due:
            return 0
        self._last_map_t = t
        views = ({"cyclopean"} if cyclopean is not None else set()) | set(images or {})
        views |= {f"saliency/{name}" for name in (saliency or {})}
        if self._blueprint_names is None or not views <= self._blueprint_names:
            # the viewer layout, sent again (a new blueprint store) when new views appear
            self._blueprint_names = (self._blueprint_names or set()) | views
            rec.send_blueprint(_blueprint(self._blueprint_names))
        drawn = self._log_cells(occupancy, above, velocity, map_offset, cyclopean)
        self._log_pose(head, gaze, gaze_distance)
        if audio_directions is not None:
            self._log_audio(audio_directions)
        if cyclopean is not None:
            picture = _image(rr, cyclopean, self.jpeg_quality)
            rec.log("images/cyclopean", picture)
            if self.camera is not None:
                rec.log("world/head/camera", picture)
        for name, image in (images or {}).items():
            rec.log(f"images/{_part(name)}", _image(rr, image, self.jpeg_quality))
        for name, grid in (("uncertainty_interest", uncertainty_interest),
                           ("inhibition_of_return", inhibition_of_return)):
            if grid is not None:
                rec.log(f"maps/{name}", rr.Image(direction_image(self._grid(name, grid))
                                                 .astype(np.float32)))
        if gaze_log_posterior is not None:
            rec.log("maps/gaze_posterior", rr.Image(self._posterior_image(gaze_log_posterior)))
        for name, grid in (saliency or {}).items():
            rec.log(f"maps/saliency/{_part(name)}",
                    rr.Image(direction_image(self._grid(f"saliency[{name!r}]", grid))
                             .astype(np.float32)))
        return drawn

    def log_perception(self, maps, *, bvm_state=None, cyclopean=None,
                       images: Mapping[str, Any] | None = None,
                       audio_directions: Sequence[tuple[float, float]] | None = None,
                       imu_angles: Mapping[str, float] | None = None, t: float | None = None,
                       key_frame: bool | None = None) -> int:
        """Log one step from the output of :func:`impep.models.perception.perceive`.

        Parameters
        ----------
        maps : PerceptionMaps
            The step's maps (duck-typed: ``t``, ``occupancy``, ``U``, ``Q``, ``R``,
            ``log_posterior``, ``gaze_cell``, ``gaze_neck``, ``head_direction``,
            ``map_offset``, ``decision``, ``command``, ``dominant``, ``timings``, ``notes``).
        bvm_state : BVMState or None
            The map state after the step; gives the velocity arrows.
        cyclopean, images, audio_directions, imu_angles
            As in :meth:`log_step` (what ``maps`` does not carry).
        t : float or None
            Timeline time; ``maps.t`` if None (pass ``maps.t - t0`` for wall-clock runs).
        key_frame : bool or None
            Force the maps out; by default at every gaze decision that commands a shift.

        Returns
        -------
        int
            Number of cells drawn.
        """
        from impep.models.bvm import velocity as bvm_velocity

        events = []
        if getattr(maps, "command", None) is not None:
            theta, phi = maps.gaze_neck
            events.append(f"gaze shift to ({math.degrees(theta):.1f} deg, "
                          f"{math.degrees(phi):.1f} deg), cell {tuple(maps.gaze_cell)}, "
                          f"dominant: {maps.dominant}")
        events.extend(getattr(maps, "notes", ()))
        k = int(maps.gaze_cell[0])
        gaze_distance = float(self.cfg.cell_center(k, 0, 0)[0])
        return self.log_step(
            maps.t if t is None else t, np.asarray(maps.occupancy),
            velocity=None if bvm_state is None else np.asarray(bvm_velocity(bvm_state)),
            map_offset=tuple(maps.map_offset), head=tuple(maps.head_direction),
            gaze=tuple(maps.gaze_neck), gaze_distance=gaze_distance, cyclopean=cyclopean,
            images=images, uncertainty_interest=np.asarray(maps.U),
            gaze_log_posterior=np.asarray(maps.log_posterior),
            saliency={name: np.asarray(q) for name, q in maps.Q.items()},
            inhibition_of_return=np.asarray(maps.R), audio_directions=audio_directions,
            imu_angles=imu_angles, timings=dict(maps.timings), events=events,
            key_frame=(maps.command is not None) if key_frame is None else key_frame,
        )

    # -------------------------------------------------------------------------- internals
    def _require_open(self):
        if self._rec is None:
            from impep.models.errors import ImpepError
            raise ImpepError(f"the recording {self.path} is closed")
        return self._rec

    def _grid(self, name: str, grid) -> np.ndarray:
        grid = np.asarray(grid, dtype=np.float64)
        if grid.shape != self.cfg.shape:
            raise ConfigError(f"{name} must have the map's shape {self.cfg.shape}, "
                              f"got {grid.shape}")
        return grid

    def _log_static(self, run_info: Mapping) -> None:
        rr = self._rr
        rec = self._rec
        cfg = self.cfg
        info = {
            "run": dict(run_info),
            "bvm": {"n_distance": cfg.n_distance, "rho_min": cfg.rho_min,
                    "rho_max": cfg.rho_max, "d_theta_deg": math.degrees(cfg.d_theta),
                    "d_phi_deg": math.degrees(cfg.d_phi), "shape": list(cfg.shape)},
            "rendering": {"threshold": self.threshold, "cells": self.cells,
                          "max_cells": self.max_cells, "map_interval_s": self.map_interval_s,
                          "timeline": self.timeline},
        }
        try:
            text = json.dumps(info, indent=2, default=_json_default)
        except (TypeError, ValueError) as error:
            raise ConfigError(f"run_info must be JSON-serialisable: {error}") from error
        rec.log("run", rr.TextDocument(text), static=True)
        rec.log("world", rr.ViewCoordinates.LUF, static=True)
        if self.camera is not None:
            cam = self.camera
            rec.log("world/head/camera",
                    rr.Transform3D(rotation=rr.RotationAxisAngle(axis=[0, 0, 1], degrees=180)),
                    rr.Pinhole(focal_length=float(cam.focal_px),
                               principal_point=[float(cam.cx), float(cam.cy)],
                               resolution=[cam.width, cam.height],
                               camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.5),
                    static=True)

    def _log_cells(self, occupancy, above, velocity, map_offset, cyclopean) -> int:
        rr = self._rr
        k, i, j = np.nonzero(above)
        p = occupancy[k, i, j]
        if p.size > self.max_cells:
            keep = np.argsort(-p, kind="stable")[: self.max_cells]
            k, i, j, p = k[keep], i[keep], j[keep], p[keep]
        geometry = cell_geometry(self.cfg, k, i, j, map_offset)
        alpha = np.round(255 * alpha_from_probability(p, self.threshold)).astype(np.uint8)
        rgb = np.tile(np.asarray(UNSEEN_COLOUR, np.uint8), (p.size, 1))
        if cyclopean is not None and self._averager is not None:
            grey = self._averager(cyclopean)[i, j]
            seen = np.isfinite(grey)
            level = np.clip(np.rint(np.nan_to_num(grey)), 0, 255).astype(np.uint8)
            rgb[seen] = level[seen, None]
        colours = np.column_stack([rgb, alpha])
        labels = [f"P(O)={v:.2f}" for v in p] if p.size <= 200 else None
        if self.cells == "boxes":
            archetype = rr.Boxes3D(centers=geometry["centres"], half_sizes=geometry["half_sizes"],
                                   quaternions=geometry["quaternions"], colors=colours,
                                   fill_mode="solid", labels=labels, show_labels=False)
        else:
            radii = geometry["half_sizes"].min(axis=1)
            archetype = rr.Points3D(geometry["centres"], radii=radii, colors=colours,
                                    labels=labels, show_labels=False)
        self._rec.log("world/map/occupied", archetype)
        if velocity is not None:
            velocity = np.asarray(velocity)
            selected, vectors = velocity_arrows(self.cfg, velocity, k, i, j, map_offset,
                                                self.velocity_tolerance)
            arrow_colours = np.column_stack([
                np.tile(np.asarray(_VELOCITY_RGB, np.uint8), (selected.size, 1)),
                alpha[selected]])
            self._rec.log("world/map/velocity",
                          rr.Arrows3D(vectors=vectors, origins=geometry["centres"][selected],
                                      colors=arrow_colours))
        return int(p.size)

    def _log_pose(self, head, gaze, gaze_distance) -> None:
        rr = self._rr
        rec = self._rec
        if head is not None:
            quaternion = _yaw_pitch_quaternions(np.array([head[0]]), np.array([head[1]]))[0]
            rec.log("world/head", rr.Transform3D(quaternion=rr.Quaternion(xyzw=quaternion)))
            rec.log("world/head/forward",
                    rr.Arrows3D(vectors=[[0.0, 0.0, 0.5 * self.cfg.rho_min]],
                                colors=[_HEAD_RGB]))
        if gaze is not None:
            length = self.cfg.rho_max if gaze_distance is None else float(gaze_distance)
            direction = np.array(spherical_to_cartesian(length, gaze[0], gaze[1]))
            rec.log("world/gaze", rr.Arrows3D(vectors=[direction], colors=[_GAZE_RGB],
                                              labels=["gaze"]))

    def _log_audio(self, directions) -> None:
        vectors = np.array([spherical_to_cartesian(self.cfg.rho_max, float(d[0]), float(d[1]))
                            for d in directions]).reshape(-1, 3)
        colours = np.tile(np.asarray(_AUDIO_RGB, np.uint8), (len(vectors), 1))
        self._rec.log("world/audio", self._rr.Arrows3D(vectors=vectors, colors=colours))

    def _posterior_image(self, log_posterior) -> np.ndarray:
        log_posterior = self._grid("gaze_log_posterior", log_posterior)
        finite = np.isfinite(log_posterior)
        if not finite.any():
            return np.zeros(direction_image(log_posterior).shape, np.float32)
        top = log_posterior[finite].max()
        relative = np.where(finite, np.exp(np.where(finite, log_posterior, top) - top), 0.0)
        return direction_image(relative).astype(np.float32)


# ---------------------------------------------------------------------------------- reading
@dataclass(frozen=True)
class RecordingSummary:
    """What an ``.rrd`` file holds, read back with :class:`rerun.chunk.RrdReader`.

    Attributes
    ----------
    path : Path
        The file.
    application_id, recording_id : str
        Rerun's identifiers of the (first) recording in the file.
    entity_paths : tuple of str
        Every entity path with data (without the leading ``/``; rerun's own ``__properties``
        are left out), sorted.
    timelines : tuple of str
        Names of the timelines.
    n_time_points : int
        Number of distinct times on the first timeline.
    time_range : (float, float) or None
        First and last time of the first timeline, seconds.
    rows : dict of str to int
        Number of temporal rows (logged values) per entity path.
    """

    path: Path
    application_id: str
    recording_id: str
    entity_paths: tuple[str, ...]
    timelines: tuple[str, ...]
    n_time_points: int
    time_range: tuple[float, float] | None
    rows: Mapping[str, int]

    def describe(self) -> str:
        """A few lines for people: ids, time range and entity paths."""
        span = ("no time points" if self.time_range is None else
                f"{self.n_time_points} time points, {self.time_range[0]:.3f}-"
                f"{self.time_range[1]:.3f} s on '{self.timelines[0]}'")
        lines = [f"{self.path}: application '{self.application_id}', recording "
                 f"{self.recording_id}, {span}", "entities:"]
        lines += [f"  {p} ({self.rows.get(p, 0)} rows)" for p in self.entity_paths]
        return "\n".join(lines)


def read_recording(path) -> RecordingSummary:
    """Re-read an ``.rrd`` file with rerun's reader and summarise what it holds.

    Parameters
    ----------
    path : str or Path
        The recording.

    Returns
    -------
    RecordingSummary

    Raises
    ------
    DataError
        If the file is missing, is not an rrd file, or holds no recording.
    """
    from rerun.chunk import RrdReader

    path = Path(path)
    if not path.is_file():
        raise DataError(f"recording not found: {path}", path=str(path))
    try:
        reader = RrdReader(path)
        stores = reader.recordings()
        if not stores:
            raise DataError(f"{path} holds no rerun recording", path=str(path))
        chunks = reader.stream(store=stores[0]).to_chunks()
    except DataError:
        raise
    except Exception as error:  # rerun raises plain ValueError/OSError/RuntimeError subclasses
        raise DataError(f"cannot read {path} as a rerun recording: {error}",
                        path=str(path)) from error
    entities: set[str] = set()
    rows: dict[str, int] = {}
    timelines: list[str] = []
    times: dict[str, set] = {}
    for chunk in chunks:
        entity = chunk.entity_path.lstrip("/")
        if entity.startswith("__"):
            continue
        entities.add(entity)
        if chunk.is_static:
            continue
        rows[entity] = rows.get(entity, 0) + chunk.num_rows
        batch = chunk.to_record_batch()
        for name in chunk.timeline_names:
            if name not in timelines:
                timelines.append(name)
            times.setdefault(name, set()).update(_seconds(batch.column(name)))
    first = timelines[0] if timelines else None
    values = sorted(times.get(first, ())) if first else []
    store = stores[0]
    return RecordingSummary(
        path=path, application_id=str(store.application_id),
        recording_id=str(store.recording_id), entity_paths=tuple(sorted(entities)),
        timelines=tuple(timelines), n_time_points=len(values),
        time_range=(values[0], values[-1]) if values else None, rows=rows,
    )


# ---------------------------------------------------------------------------------- private
class _DirectionAverager:
    """Mean of image pixels per map direction; the pixel -> direction table is built once."""

    def __init__(self, cfg: BVMConfig, camera: StereoCameraModel) -> None:
        rays = camera.ray_directions("cyclopean")
        _, theta, phi = cartesian_to_spherical(rays[..., 0], rays[..., 1], rays[..., 2])
        i = np.asarray(cfg.theta_index(theta))
        j = np.asarray(cfg.phi_index(phi))
        inside = (i >= 0) & (j >= 0)
        self.shape = (cfg.n_theta, cfg.n_phi)
        self.image_shape = (camera.height, camera.width)
        self.index = np.where(inside, i * cfg.n_phi + j, -1).ravel()
        self.inside = self.index >= 0
        self.count = np.bincount(self.index[self.inside], minlength=cfg.n_theta * cfg.n_phi)

    def __call__(self, image) -> np.ndarray:
        image = np.asarray(image, dtype=np.float64)
        if image.ndim == 3:
            image = image.mean(axis=-1)
        if image.shape != self.image_shape:
            raise ConfigError(f"cyclopean must have shape {self.image_shape} for this camera, "
                              f"got {image.shape}")
        total = np.bincount(self.index[self.inside], weights=image.ravel()[self.inside],
                            minlength=self.count.size)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(self.count > 0, total / np.maximum(self.count, 1), np.nan)
        return mean.reshape(self.shape)


def _blueprint(names: set[str]):
    """The viewer layout: the 3-D map beside camera images, map slices and time series."""
    import rerun.blueprint as rrb

    images = sorted(n for n in names if not n.startswith("saliency/"))
    saliency = sorted(n for n in names if n.startswith("saliency/"))
    image_views = [rrb.Spatial2DView(origin=f"images/{n}", name=n) for n in images]
    map_views = [rrb.Spatial2DView(origin=f"maps/{n}", name=label) for n, label in (
        ("gaze_posterior", "gaze posterior (eq. 5.5)"),
        ("uncertainty_interest", "U_C (eq. 4.3)"),
        ("inhibition_of_return", "R_C (eq. 5.4)"))]
    map_views += [rrb.Spatial2DView(origin=f"maps/{n}", name=f"Q_C {n[9:]}") for n in saliency]
    right = [rrb.Tabs(*image_views)] if image_views else []
    right += [
        rrb.Tabs(*map_views),
        rrb.Tabs(
            rrb.TimeSeriesView(origin="/", contents=["/head/**", "/gaze/**", "/audio/**"],
                               name="head, gaze, audio (deg)"),
            rrb.TimeSeriesView(origin="imu", name="IMU (deg)"),
            rrb.TimeSeriesView(origin="map", name="occupied cells"),
        ),
        rrb.Tabs(rrb.TextLogView(origin="events", name="events"),
                 rrb.TextDocumentView(origin="run", name="run")),
    ]
    left = rrb.Vertical(rrb.Spatial3DView(origin="world", name="BVM (neck frame)"),
                        rrb.TimeSeriesView(origin="timings", name="stage timings (ms)"),
                        row_shares=[3, 1])
    return rrb.Blueprint(rrb.Horizontal(left, rrb.Vertical(*right), column_shares=[3, 2]),
                         collapse_panels=True)


def _yaw_pitch_quaternions(theta, phi) -> np.ndarray:
    """xyzw quaternions of ``R_y(theta) R_x(-phi)`` (see :func:`head_rotation`)."""
    theta = np.asarray(theta, dtype=np.float64)
    phi = np.asarray(phi, dtype=np.float64)
    # q = q_y(theta) * q_x(-phi), written out (Hamilton product of two axis rotations).
    cy, sy = np.cos(theta / 2), np.sin(theta / 2)
    cx, sx = np.cos(-phi / 2), np.sin(-phi / 2)
    return np.stack([cy * sx, sy * cx, -sy * sx, cy * cx], axis=-1)


def _unbounded_centres(cfg: BVMConfig, k, i, j, map_offset) -> np.ndarray:
    """Cartesian centres of cells, also one step outside the grid (for arrow tips)."""
    u, b = cfg.log_unit, cfg.base
    rho = cfg.rho_min + 0.5 * u * (b ** k + b ** (k + 1.0))
    theta = cfg.theta_min + (i + 0.5 - map_offset[0]) * cfg.d_theta
    phi = cfg.phi_min + (j + 0.5 - map_offset[1]) * cfg.d_phi
    return np.stack(spherical_to_cartesian(rho, theta, phi), axis=-1)


def _image(rr, image, jpeg_quality: int | None):
    """A camera image (grey levels on the 0-255 scale, any dtype) as 8-bit, JPEG if asked."""
    image = np.asarray(image)
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3, 4)):
        raise ConfigError(f"an image must be (height, width) or (height, width, 1|3|4), "
                          f"got shape {image.shape}")
    if image.dtype == np.bool_:
        image = image.astype(np.uint8) * 255
    elif image.dtype != np.uint8:
        image = np.clip(np.rint(np.nan_to_num(image.astype(np.float64))), 0, 255).astype(
            np.uint8)
    archetype = rr.Image(image)
    if jpeg_quality is not None and (image.ndim == 2 or image.shape[2] in (1, 3)):
        return archetype.compress(jpeg_quality=jpeg_quality)
    return archetype


def _part(name: str) -> str:
    """An entity-path part from a free name (rerun escapes what it must)."""
    return str(name).replace("/", "_").replace(" ", "_")


def _seconds(column) -> list[float]:
    import pyarrow as pa

    if pa.types.is_duration(column.type):
        unit = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}[column.type.unit]
        return [v * unit for v in column.cast(pa.int64()).to_pylist() if v is not None]
    if pa.types.is_timestamp(column.type):
        unit = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}[column.type.unit]
        return [v * unit for v in column.cast(pa.int64()).to_pylist() if v is not None]
    return [float(v) for v in column.to_pylist() if v is not None]


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")
