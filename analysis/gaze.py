"""Hierarchy weights from eye-tracking logs (thesis ch. 5 and sec. 6.2.1).

Sec. 6.2.1 proposes to learn "the switching/weighing of these strategies" -- active
exploration (``pi_A``), automatic orienting by saliency (``pi_B``) and inhibition of return
(``pi_C``) -- from people's free viewing of virtual scenes with a head-mounted display, eye and
head tracking (Fig. 6.1). The chain here:

1. :func:`detect_fixations` -- fixations and saccades from BIDS eye-tracking samples (I-VT
   velocity threshold, or REMoDNaV);
2. :func:`gaze_directions` / :func:`fixation_cells` -- each fixation's screen position through
   the display geometry and the head orientation into a direction of the egocentric frame, and
   with the fixated depth into a cell of the log-spherical BVM grid;
3. :func:`replay_maps` -- the same stimuli re-rendered along the subject's own head trajectory
   and run through :func:`impep.models.perception.perceive` (the pipeline the robot runs) for the
   ``U_C``, ``Q_C^i`` and ``R_C`` maps in force at each fixation;
4. :func:`fit_hierarchy` -- emcee over the Beta parameters of
   :class:`impep.models.hierarchy.HierarchyParams` with the likelihood
   :func:`impep.models.hierarchy.gaze_sequence_loglik` (model ``"weighting"``: the product of
   eq. 5.5) or a switching mixture (model ``"switching"``: at each fixation one behaviour is
   picked, with probabilities ``w``, and the fixation drawn from that behaviour's own
   normalised map);
5. fixation-prediction scores of the fitted posterior maps: :mod:`impep.analysis.saliency`.

The choice model is the normalised posterior: a person fixates cell ``C`` with probability
``P([G^t = C] | ...)`` (eq. 5.5 normalised over cells), the stochastic counterpart of the
robot's argmax -- what :func:`impep.models.hierarchy.gaze_sequence_loglik` computes. Because the
softmax over cells cancels each Beta's normaliser, only ``alpha - 1`` and ``beta - 1`` of each
level are identified by fixations; a Beta with ``beta`` near 0 (auditory, Fig. 5.7) is told
from ``beta = 0.1`` but barely from ``beta = 0.001``, which the credible intervals show.

Examples
--------
>>> import numpy as np
>>> t = np.arange(0, 1.0, 0.004)                         # 250 Hz
>>> x = np.where(t < 0.5, 100.0, 400.0); y = np.full_like(t, 300.0)
>>> x[(t >= 0.5) & (t < 0.52)] = np.linspace(100, 400, 5)  # a 20 ms saccade
>>> fix = detect_fixations(t, x, y, pixels_per_degree=30.0)
>>> fix[["x", "y"]].round().to_numpy().tolist()
[[100.0, 300.0], [400.0, 300.0]]
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from scipy import stats

from impep.analysis.mcmc import ConvergenceWarning, ParameterSpace, Posterior, sample
from impep.analysis.parallel import map_jobs, resolve_scheduler
from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError, DataError
from impep.models.hierarchy import (
    HierarchyParams,
    gaze_log_posterior,
    gaze_sequence_loglik,
    ior_map,
    level_log_densities,
)

__all__ = [
    "FIXATION_COLUMNS",
    "FreeViewingRun",
    "GazeSequence",
    "HierarchyFit",
    "ReplayOptions",
    "ScreenGeometry",
    "concatenate",
    "dataset_sequences",
    "default_hierarchy_priors",
    "detect_fixations",
    "fit_hierarchy",
    "fixation_cells",
    "fixation_targets",
    "free_viewing_runs",
    "gaze_directions",
    "informative_levels",
    "load_sequences",
    "map_cell",
    "posterior_maps",
    "random_maps",
    "replay_camera",
    "replay_config",
    "replay_maps",
    "replay_measurements",
    "replay_run",
    "save_sequences",
    "sequence_path",
    "simulate_gaze_sequence",
    "switching_loglik",
]

#: Columns of :func:`detect_fixations` (onset and duration in s, x and y in the input's units).
FIXATION_COLUMNS = ("onset", "duration", "x", "y", "n_samples", "dispersion_deg")


# ------------------------------------------------------------------------------- fixations
def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` index ranges of the True runs of ``mask``."""
    padded = np.concatenate([[False], mask, [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return list(zip(edges[::2], edges[1::2], strict=True))


def _fill_short_gaps(t, x, y, max_gap_s):
    """Linear interpolation across NaN gaps shorter than ``max_gap_s`` (Tobii's gap fill-in);
    longer gaps (blinks, track loss) stay NaN."""
    x, y = x.copy(), y.copy()
    missing = ~(np.isfinite(x) & np.isfinite(y))
    for start, stop in _runs(missing):
        if start == 0 or stop == len(t):
            continue
        if t[stop] - t[start - 1] <= max_gap_s:
            for values in (x, y):
                values[start:stop] = np.interp(t[start:stop], [t[start - 1], t[stop]],
                                               [values[start - 1], values[stop]])
    return x, y


def _ivt(t, x, y, ppd, velocity_threshold_deg_s, max_gap_s, min_duration_s,
         merge_max_gap_s, merge_max_angle_deg):
    x, y = _fill_short_gaps(t, x, y, max_gap_s)
    valid = np.isfinite(x) & np.isfinite(y)
    speed = np.full(t.shape, np.inf)
    for start, stop in _runs(valid):
        if stop - start >= 2:
            vx = np.gradient(x[start:stop], t[start:stop])
            vy = np.gradient(y[start:stop], t[start:stop])
            speed[start:stop] = np.hypot(vx, vy) / ppd
    slow = valid & (speed < velocity_threshold_deg_s)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    fixations = [[start, stop] for start, stop in _runs(slow)]
    merged: list[list[int]] = []
    for start, stop in fixations:  # merge fixations split by noise (Tobii I-VT, Olsen 2012)
        if merged:
            p_start, p_stop = merged[-1]
            gap = t[start] - t[p_stop - 1]
            angle = math.hypot(np.mean(x[start:stop]) - np.mean(x[p_start:p_stop]),
                               np.mean(y[start:stop]) - np.mean(y[p_start:p_stop])) / ppd
            between_valid = bool(np.all(valid[p_stop:start]))
            if gap <= merge_max_gap_s and angle <= merge_max_angle_deg and between_valid:
                merged[-1][1] = stop
                continue
        merged.append([start, stop])
    rows = []
    for start, stop in merged:
        keep = slice(start, stop)
        onset, duration = t[start], t[stop - 1] - t[start] + dt
        if duration < min_duration_s:
            continue
        cx, cy = float(np.mean(x[keep])), float(np.mean(y[keep]))
        dispersion = float(np.max(np.hypot(x[keep] - cx, y[keep] - cy))) / ppd
        rows.append((float(onset), float(duration), cx, cy, stop - start, dispersion))
    return rows


def _remodnav(t, x, y, ppd, min_duration_s, **options):
    import logging

    from remodnav import EyegazeClassifier

    dt = np.diff(t)
    rate = float(np.round(1.0 / float(np.median(dt)), 3))
    if np.max(np.abs(dt * rate - 1.0)) > 0.01:
        raise ConfigError("method='remodnav' needs regularly sampled data (its filters assume "
                          "a constant rate); resample first or use method='ivt'")
    data = np.rec.fromarrays([x.astype(float), y.astype(float)], names="x,y")
    logging.getLogger("remodnav").setLevel(logging.ERROR)
    clf = EyegazeClassifier(px2deg=1.0 / ppd, sampling_rate=rate,
                            min_fixation_duration=min_duration_s, **options)
    window = int(0.019 * rate)  # REMoDNaV's 19 ms Savitzky-Golay window, as an odd count
    window += 1 - window % 2
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        events = clf(clf.preproc(data, savgol_length=(window + 0.5) / rate))
    rows = []
    for event in events:
        if event["label"] != "FIXA":
            continue
        start = int(round(event["start_time"] * rate))
        stop = max(start + 1, int(round(event["end_time"] * rate)))
        keep = slice(start, stop)
        cx, cy = float(np.nanmean(x[keep])), float(np.nanmean(y[keep]))
        dispersion = float(np.nanmax(np.hypot(x[keep] - cx, y[keep] - cy))) / ppd
        rows.append((float(t[0] + event["start_time"]),
                     float(event["end_time"] - event["start_time"]), cx, cy, stop - start,
                     dispersion))
    return rows


def detect_fixations(t, x, y, *, pixels_per_degree: float, method: str = "ivt",
                     velocity_threshold_deg_s: float = 30.0, max_gap_s: float = 0.075,
                     min_duration_s: float = 0.06, merge_max_gap_s: float = 0.075,
                     merge_max_angle_deg: float = 0.5, **remodnav_options) -> pd.DataFrame:
    """Fixations in eye-tracking samples, by velocity threshold (I-VT) or REMoDNaV.

    I-VT (Salvucci & Goldberg 2000) with the defaults of the Tobii I-VT fixation filter
    (Olsen 2012): NaN gaps shorter than ``max_gap_s`` (75 ms) are interpolated, longer ones
    (blinks, track loss) split fixations; the angular speed is the central difference of the
    position (``numpy.gradient``) divided by ``pixels_per_degree``; samples slower than
    ``velocity_threshold_deg_s`` (30 deg/s) form fixations; neighbouring fixations less than
    ``merge_max_gap_s`` (75 ms) and ``merge_max_angle_deg`` (0.5 deg) apart, with no missing
    sample between them, are merged; fixations shorter than ``min_duration_s`` (60 ms) are
    dropped.

    ``method="remodnav"`` runs REMoDNaV (Dar, Wagner & Hanke 2021; adaptive thresholds, robust
    to the smooth pursuit of dynamic scenes) on regularly sampled data and keeps its ``FIXA``
    events; extra keyword arguments go to its ``EyegazeClassifier``.

    Parameters
    ----------
    t : array, s
        Sample times, increasing.
    x, y : array
        Gaze positions in any linear unit (screen pixels, or degrees with
        ``pixels_per_degree=1``); NaN where the tracker lost the eye.
    pixels_per_degree : float
        Input units per degree of visual angle (> 0).
    method : {"ivt", "remodnav"}

    Returns
    -------
    DataFrame
        :data:`FIXATION_COLUMNS`: ``onset`` (s, time of the first sample), ``duration``
        (s, first to last sample plus one sample period), ``x``, ``y`` (mean position, input
        units), ``n_samples``, ``dispersion_deg`` (largest distance of a sample from the
        mean).

    Raises
    ------
    ConfigError
        On mismatched or non-increasing arrays, a non-positive threshold, or an unknown method.
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if not (t.ndim == x.ndim == y.ndim == 1 and t.shape == x.shape == y.shape):
        raise ConfigError(f"t, x and y must be 1-D arrays of one length, got shapes "
                          f"{t.shape}, {x.shape}, {y.shape}")
    if t.size and (not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0)):
        raise ConfigError("t must be finite and strictly increasing")
    for name, value in (("pixels_per_degree", pixels_per_degree),
                        ("velocity_threshold_deg_s", velocity_threshold_deg_s)):
        if not (np.isfinite(value) and value > 0):
            raise ConfigError(f"{name} must be > 0, got {value!r}")
    for name, value in (("max_gap_s", max_gap_s), ("min_duration_s", min_duration_s),
                        ("merge_max_gap_s", merge_max_gap_s),
                        ("merge_max_angle_deg", merge_max_angle_deg)):
        if not (np.isfinite(value) and value >= 0):
            raise ConfigError(f"{name} must be >= 0, got {value!r}")
    if t.size < 3:
        rows = []
    elif method == "ivt":
        rows = _ivt(t, x, y, float(pixels_per_degree), velocity_threshold_deg_s, max_gap_s,
                    min_duration_s, merge_max_gap_s, merge_max_angle_deg)
    elif method == "remodnav":
        rows = _remodnav(t, x, y, float(pixels_per_degree), min_duration_s, **remodnav_options)
    else:
        raise ConfigError(f"method must be 'ivt' or 'remodnav', got {method!r}")
    frame = pd.DataFrame(rows, columns=list(FIXATION_COLUMNS))
    return frame.astype({"onset": float, "duration": float, "x": float, "y": float,
                         "n_samples": int, "dispersion_deg": float})


# -------------------------------------------------------------------------- geometry
@dataclass(frozen=True)
class ScreenGeometry:
    """A flat screen in front of the eye (a monitor, or an HMD's virtual screen).

    Parameters
    ----------
    width_m, height_m : float
        Visible screen size, m (BIDS ``ScreenSize``).
    width_px, height_px : int
        Resolution (BIDS ``ScreenResolution``).
    distance_m : float
        Eye-to-screen distance along the line of sight through the screen centre, m (BIDS
        ``ScreenDistance``), > 0.

    Notes
    -----
    Screen pixel ``(u, v)`` (origin top-left, ``u`` right, ``v`` down; BIDS
    ``gaze-on-screen``) lies at ``X = -(u - (W - 1)/2) * width_m / W`` (X is to the left),
    ``Y = -(v - (H - 1)/2) * height_m / H`` (Y up), ``Z = distance_m`` in the eye's frame.
    """

    width_m: float
    height_m: float
    width_px: int
    height_px: int
    distance_m: float

    def __post_init__(self) -> None:
        for name in ("width_m", "height_m", "width_px", "height_px", "distance_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be > 0, got {value!r}")

    @classmethod
    def from_sidecar(cls, sidecar: Mapping[str, Any]) -> ScreenGeometry:
        """From a BIDS eye-tracking sidecar (``ScreenSize``, ``ScreenResolution``,
        ``ScreenDistance``; a 3-vector distance uses its Z entry).

        Raises
        ------
        DataError
            When a field is missing or malformed.
        """
        try:
            size, resolution = sidecar["ScreenSize"], sidecar["ScreenResolution"]
            distance = sidecar["ScreenDistance"]
            if isinstance(distance, Sequence):
                distance = distance[-1]
            return cls(float(size[0]), float(size[1]), int(resolution[0]), int(resolution[1]),
                       float(distance))
        except (KeyError, TypeError, IndexError, ValueError, ConfigError) as exc:
            raise DataError(f"the eye-tracking sidecar needs ScreenSize [w, h] (m), "
                            f"ScreenResolution [w, h] (px) and ScreenDistance (m): {exc}") from exc

    @property
    def pixels_per_degree(self) -> float:
        """Pixels spanned by one degree at the screen centre (``W / w * D * tan 1 deg``)."""
        return self.width_px / self.width_m * self.distance_m * math.tan(math.radians(1.0))

    def eye_directions(self, u, v) -> tuple[np.ndarray, np.ndarray]:
        """Azimuth ``theta`` and elevation ``phi`` (rad, eye frame) of screen pixels."""
        u = np.asarray(u, dtype=float)
        v = np.asarray(v, dtype=float)
        x = -(u - (self.width_px - 1) / 2.0) * self.width_m / self.width_px
        y = -(v - (self.height_px - 1) / 2.0) * self.height_m / self.height_px
        z = np.full_like(x, self.distance_m)
        return np.arctan2(x, z), np.arctan2(y, np.hypot(x, z))


def _unit(theta, phi) -> np.ndarray:
    theta, phi = np.asarray(theta, dtype=float), np.asarray(phi, dtype=float)
    return np.stack([np.cos(phi) * np.sin(theta), np.sin(phi), np.cos(phi) * np.cos(theta)],
                    axis=-1)


def gaze_directions(fixations: pd.DataFrame, geometry: ScreenGeometry,
                    head_rotation: Callable[[np.ndarray], np.ndarray] | None = None,
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Gaze direction of each fixation in the egocentric (BVM) frame, rad.

    Parameters
    ----------
    fixations : DataFrame
        ``onset``, ``duration``, ``x``, ``y`` (screen pixels), as :func:`detect_fixations`.
    geometry : ScreenGeometry
        The display (fixed to the head for an HMD).
    head_rotation : callable or None
        ``t (n,) -> (n, 3, 3)`` rotation matrices taking head-frame vectors into the BVM frame
        at the fixations' mid times (the head tracker's orientation relative to the pose at
        which the map was anchored; DESIGN sec. 3 frame). None: the head stays still.

    Returns
    -------
    theta, phi : ndarray
        Azimuth (positive left) and elevation (positive up), rad.
    """
    theta, phi = geometry.eye_directions(fixations["x"].to_numpy(), fixations["y"].to_numpy())
    if head_rotation is None:
        return theta, phi
    mid = fixations["onset"].to_numpy(float) + fixations["duration"].to_numpy(float) / 2.0
    rotation = np.asarray(head_rotation(mid), dtype=float)
    if rotation.shape != (len(mid), 3, 3):
        raise ConfigError(f"head_rotation must return ({len(mid)}, 3, 3) matrices, got "
                          f"{rotation.shape}")
    world = np.einsum("nij,nj->ni", rotation, _unit(theta, phi))
    return (np.arctan2(world[:, 0], world[:, 2]),
            np.arctan2(world[:, 1], np.hypot(world[:, 0], world[:, 2])))


def fixation_cells(cfg: BVMConfig, theta, phi, distance_m) -> np.ndarray:
    """Cells ``(k, i, j)`` of fixations at directions ``(theta, phi)`` and fixated distances.

    Parameters
    ----------
    cfg : BVMConfig
        The log-spherical grid.
    theta, phi : array, rad
        Gaze directions (:func:`gaze_directions`).
    distance_m : array, m
        Distance to the fixated surface along the gaze (from the scene: the depth rendered at
        the fixated pixel, converted from Z to range; NaN where the gaze hits nothing).

    Returns
    -------
    ndarray, int32, shape ``(n, 3)``
        Cell indices; ``-1`` rows for fixations outside the map or on nothing. A fixation
        beyond ``rho_max`` is placed in the last distance cell along its direction (what is
        looked at is beyond the map's horizon; its direction is what the hierarchy predicts).
    """
    rho = np.asarray(distance_m, dtype=float)
    edges = cfg.distance_edges()
    rho = np.where(np.isfinite(rho) & (rho > edges[-1]), edges[-1] - 1e-9, rho)
    k, i, j = cfg.cell_index(np.nan_to_num(rho, nan=-1.0), np.asarray(theta, dtype=float),
                             np.asarray(phi, dtype=float))
    out = np.stack([np.asarray(k), np.asarray(i), np.asarray(j)], axis=-1).astype(np.int32)
    out[~np.isfinite(np.asarray(distance_m, dtype=float))] = -1
    return out


def fixation_targets(cfg: BVMConfig, scene: Any, head_poses: Sequence[Any], eye_theta,
                     eye_phi, times_s, *, reference: Any = None) -> pd.DataFrame:
    """Where each fixation landed in the scene: direction, distance and BVM cell.

    For fixation ``n`` the subject's head pose (a :class:`impep.stimuli.vr.pose.HeadPose` from the
    head trajectory stored with the trial) is combined with the eye-in-head direction from the
    screen (:meth:`ScreenGeometry.eye_directions`) into the pose's gaze, and the scene
    (:mod:`impep.stimuli.vr`) is ray cast along that line of sight from the cyclopean eye at the
    fixation's time: the distance to the first surface is the fixated depth. The direction is
    expressed in the egocentric frame of ``reference`` (the pose the map is anchored to, X
    left, Y up, Z forward; default: the first pose), which with the distance gives the cell.

    Parameters
    ----------
    cfg : BVMConfig
    scene : stimuli.vr Scene or World
    head_poses : sequence of HeadPose
        One per fixation (eye-in-head gaze fields are replaced).
    eye_theta, eye_phi : array, rad
        Eye-in-head gaze of each fixation.
    times_s : array, s
        Scene time of each fixation (moving objects and people).
    reference : HeadPose or None

    Returns
    -------
    DataFrame
        ``theta``, ``phi`` (rad, reference frame), ``distance_m`` (NaN when the gaze meets
        nothing), ``k``, ``i``, ``j`` (``-1`` outside the map).
    """
    from impep.models.camera import StereoCameraModel
    from impep.stimuli.vr.pose import camera_frames
    from impep.stimuli.vr.render import render_view

    eye_theta = np.asarray(eye_theta, dtype=float)
    eye_phi = np.asarray(eye_phi, dtype=float)
    times = np.asarray(times_s, dtype=float)
    if not (len(head_poses) == eye_theta.size == eye_phi.size == times.size):
        raise ConfigError("head_poses, eye_theta, eye_phi and times_s need one entry per "
                          "fixation")
    reference = head_poses[0] if reference is None else reference
    anchor = reference.head_rotation()
    # a 3 x 3 pixel camera whose centre pixel looks along the optical axis (the gaze)
    probe = StereoCameraModel(width=3, height=3, focal_px=100.0, baseline_m=0.01)
    theta, phi, distance = [], [], []
    for pose, a, e, t in zip(head_poses, eye_theta, eye_phi, times, strict=True):
        gazing = pose.replace(gaze_azimuth=float(a), gaze_elevation=float(e), vergence=0.0)
        frame = camera_frames(gazing, probe)["cyclopean"]
        view = render_view(scene, frame, probe, float(t))
        distance.append(float(view.distance[1, 1]))
        direction = anchor.T @ (frame.rotation @ np.array([0.0, 0.0, 1.0]))
        theta.append(math.atan2(direction[0], direction[2]))
        phi.append(math.atan2(direction[1], math.hypot(direction[0], direction[2])))
    cells = fixation_cells(cfg, theta, phi, distance)
    return pd.DataFrame({"theta": theta, "phi": phi, "distance_m": distance,
                         "k": cells[:, 0], "i": cells[:, 1], "j": cells[:, 2]})


# ------------------------------------------------------------------------- sequences
@dataclass(frozen=True, eq=False)
class GazeSequence:
    """The maps in force before each fixation and the cell fixated, for one trial.

    Parameters
    ----------
    U : array, shape ``(T, *grid)``
        Uncertainty-based interest ``U_C`` (eq. 4.3) before each fixation.
    Q : mapping of str to array ``(T, *grid)``
        Saliency maps ``Q_C^i`` by property.
    R : array, shape ``(T, *grid)``
        Inhibition of return ``R_C`` (eq. 5.4) from the *previous observed* fixation.
    cells : int array, shape ``(T,)``
        Fixated cells as flat C-order indices into ``grid``.
    subject, trial : str
        Labels.
    """

    U: np.ndarray
    Q: Mapping[str, np.ndarray]
    R: np.ndarray
    cells: np.ndarray
    subject: str = ""
    trial: str = ""

    def __post_init__(self) -> None:
        U = np.asarray(self.U, dtype=np.float32)
        if U.ndim < 2:
            raise ConfigError(f"U must have shape (T, *grid), got {U.shape}")
        R = np.asarray(self.R, dtype=np.float32)
        Q = {name: np.asarray(q, dtype=np.float32) for name, q in sorted(self.Q.items())}
        for name, value in (("R", R), *((f"Q[{n!r}]", q) for n, q in Q.items())):
            if value.shape != U.shape:
                raise ConfigError(f"{name} must have the shape of U {U.shape}, got "
                                  f"{value.shape}")
        cells = np.asarray(self.cells)
        if cells.ndim == 2:
            cells = np.ravel_multi_index(tuple(cells.T), U.shape[1:])
        if cells.shape != (U.shape[0],) or np.any((cells < 0) | (cells >= np.prod(U.shape[1:]))):
            raise ConfigError(f"cells must be {U.shape[0]} cell indices inside the grid")
        object.__setattr__(self, "U", U)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "Q", Q)
        object.__setattr__(self, "cells", cells.astype(np.int32))

    @property
    def n_fixations(self) -> int:
        return int(self.U.shape[0])

    @property
    def grid(self) -> tuple[int, ...]:
        return tuple(self.U.shape[1:])


def sequence_path(path: str | Path) -> Path:
    """The file :func:`save_sequences` writes for ``path``: ``path`` itself when it ends in
    ``.npz``, else ``path`` with ``.npz`` appended (what NumPy's ``savez`` would do).

    Examples
    --------
    >>> sequence_path("fit/seqs").as_posix(), sequence_path("fit/seqs.npz").as_posix()
    ('fit/seqs.npz', 'fit/seqs.npz')
    """
    path = Path(path)
    return path if path.suffix == ".npz" else path.with_name(path.name + ".npz")


def save_sequences(path: str | Path, sequences: Sequence[GazeSequence], *,
                   overwrite: bool = False, **metadata) -> Path:
    """Write gaze sequences to one ``.npz`` file (``seq<n>_U``, ``seq<n>_R``,
    ``seq<n>_cells``, ``seq<n>_Q_<name>``, labels and any JSON-serialisable metadata).

    The file is written whole to a temporary file in the same folder, flushed to disk and
    then renamed over the target (``os.replace``), so an interrupted or failed write leaves
    any earlier file intact and never a half-written one.

    Parameters
    ----------
    path : str or Path
        Target file; ``.npz`` is appended when missing (:func:`sequence_path`). Its folder is
        created when needed.
    sequences : sequence of GazeSequence
    overwrite : bool
        Replace an existing file (default: refuse, since the file may hold sequences replayed
        from a recorded session).
    **metadata
        JSON-serialisable values stored with the sequences (:func:`load_sequences` returns
        them).

    Returns
    -------
    Path
        The file written (the name :func:`load_sequences` finds).

    Raises
    ------
    DataError
        When the file exists and ``overwrite`` is False, the path is a folder, or the file
        cannot be written.
    """
    import json
    import os
    import tempfile

    target = sequence_path(path)
    if target.is_dir():
        raise DataError("is a folder: gaze sequences are written to a .npz file",
                        path=str(target))
    if target.exists() and not overwrite:
        raise DataError("exists: refusing to overwrite gaze sequences (pass overwrite=True, "
                        "or --force on the command line, to replace them)", path=str(target))
    arrays: dict[str, np.ndarray] = {}
    labels = []
    for n, s in enumerate(sequences):
        arrays[f"seq{n}_U"], arrays[f"seq{n}_R"] = s.U, s.R
        arrays[f"seq{n}_cells"] = s.cells
        for name, q in s.Q.items():
            arrays[f"seq{n}_Q_{name}"] = q
        labels.append({"subject": s.subject, "trial": s.trial, "saliency": sorted(s.Q)})
    arrays["index"] = np.array(json.dumps({"sequences": labels, "metadata": metadata}))
    temporary = None
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=target.parent, prefix=f".{target.name}.",
                                         suffix=".tmp", delete=False) as handle:
            temporary = Path(handle.name)
            np.savez_compressed(handle, **arrays)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, target)
    except OSError as exc:
        raise DataError(f"cannot write gaze sequences: {exc.strerror or exc}",
                        path=str(target)) from None
    finally:
        if temporary is not None and temporary.exists():
            temporary.unlink()
    return target


def load_sequences(path: str | Path) -> tuple[list[GazeSequence], dict[str, Any]]:
    """Read what :func:`save_sequences` wrote: the sequences and the metadata.

    ``path`` may be given as to :func:`save_sequences` (without ``.npz``).

    Raises
    ------
    DataError
        When the file is missing or not such a file.
    """
    import json
    import zipfile

    path = Path(path)
    if not path.exists() and sequence_path(path).exists():
        path = sequence_path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            index = json.loads(str(data["index"]))
            sequences = [GazeSequence(data[f"seq{n}_U"],
                                      {q: data[f"seq{n}_Q_{q}"] for q in item["saliency"]},
                                      data[f"seq{n}_R"], data[f"seq{n}_cells"],
                                      subject=item["subject"], trial=item["trial"])
                         for n, item in enumerate(index["sequences"])]
    except FileNotFoundError:
        raise DataError("file not found", path=str(path)) from None
    except (KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise DataError(f"not a gaze-sequence file written by save_sequences: {exc}",
                        path=str(path)) from None
    return sequences, dict(index.get("metadata", {}))


def concatenate(sequences: Sequence[GazeSequence]) -> GazeSequence:
    """All fixations of ``sequences`` as one sequence (fixations are independent given their
    maps, so the log-likelihood of the whole is the sum over sequences)."""
    if not sequences:
        raise DataError("no gaze sequences to fit")
    names = set(sequences[0].Q)
    for s in sequences:
        if set(s.Q) != names or s.grid != sequences[0].grid:
            raise DataError("gaze sequences must share the grid and the saliency properties")
    return GazeSequence(np.concatenate([s.U for s in sequences]),
                        {n: np.concatenate([s.Q[n] for s in sequences]) for n in names},
                        np.concatenate([s.R for s in sequences]),
                        np.concatenate([s.cells for s in sequences]), subject="+".join(
                            sorted({s.subject for s in sequences})), trial="all")


def simulate_gaze_sequence(params: HierarchyParams, cfg: BVMConfig, U_seq, Q_seq: Mapping,
                           rng: int | np.random.Generator, *, model: str = "weighting",
                           weights: Mapping[str, float] | None = None,
                           previous=None, subject: str = "", trial: str = "") -> GazeSequence:
    """Fixations drawn from the hierarchy's normalised posterior over given U and Q maps.

    At each step ``R`` is the IoR map of the previous (simulated) fixation (eq. 5.4) and the
    next cell is drawn from the softmax of :func:`impep.models.hierarchy.gaze_log_posterior`
    (``"weighting"``) or, for ``"switching"``, a behaviour is drawn with probabilities
    ``weights`` and the cell from that level's own normalised map.
    """
    rng = np.random.default_rng(rng)
    U_seq = np.asarray(U_seq, dtype=np.float32)
    T = U_seq.shape[0]
    cells, R_seq = [], []
    for t in range(T):
        R = ior_map(cfg, previous)
        Q = {n: np.asarray(q[t]) for n, q in Q_seq.items()}
        if model == "weighting":
            log_post = np.asarray(gaze_log_posterior(params, U_seq[t], Q, R), dtype=float)
        elif model == "switching":
            levels = level_log_densities(params, U_seq[t], Q, R)
            names = list(levels)
            w = np.array([float((weights or {}).get(n, 0.0)) for n in names])
            if w.sum() <= 0:
                raise ConfigError(f"switching weights must be > 0 for some level of {names}")
            log_post = np.asarray(levels[names[rng.choice(len(names), p=w / w.sum())]],
                                  dtype=float)
        else:
            raise ConfigError(f"model must be 'weighting' or 'switching', got {model!r}")
        p = np.exp(log_post.ravel() - log_post.max())
        cell = int(rng.choice(p.size, p=p / p.sum()))
        cells.append(cell)
        R_seq.append(R)
        previous = np.unravel_index(cell, cfg.shape)
    return GazeSequence(U_seq, {n: np.asarray(q, dtype=np.float32) for n, q in Q_seq.items()},
                        np.stack(R_seq), np.array(cells), subject=subject, trial=trial)


def random_maps(cfg: BVMConfig, n_fixations: int, rng: int | np.random.Generator, *,
                saliency: Sequence[str] = ("auditory", "face", "optical_flow"),
                smooth_cells: float = 1.5, low: float = 0.02, high: float = 0.95,
                ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Smooth random ``U`` and ``Q`` maps in ``[low, high]`` on ``cfg``'s grid, per fixation.

    For simulation studies of the fits (power, recovery): Gaussian-filtered uniform noise
    (``smooth_cells`` cells in azimuth -- wrapping on a full circle -- and elevation, one cell
    in distance), rescaled to ``[low, high]`` per map. Real maps come from :func:`replay_maps`.
    """
    from scipy import ndimage

    rng = np.random.default_rng(rng)
    modes = ("nearest", "nearest", "wrap" if cfg.wraps_azimuth else "nearest", "nearest")

    def one() -> np.ndarray:
        noise = rng.random((int(n_fixations), *cfg.shape))
        field_ = ndimage.gaussian_filter(noise, sigma=(0, 1.0, smooth_cells, smooth_cells),
                                         mode=modes)
        lo = field_.min(axis=(1, 2, 3), keepdims=True)
        span = np.maximum(np.ptp(field_, axis=(1, 2, 3), keepdims=True), 1e-12)
        return (low + (high - low) * (field_ - lo) / span).astype(np.float32)

    U = one()
    return U, {name: one() for name in saliency}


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


# ------------------------------------------------------------------------- likelihoods
def _level_names(base: HierarchyParams, data: GazeSequence) -> tuple[str, ...]:
    return ("exploration", *[n for n in base.saliency if n in data.Q], "ior")


def _switch_terms(params: HierarchyParams, U, Q, R, cells, names):
    """``log softmax_c(level_k)[c_t]`` for every level ``k`` and fixation ``t``: ``(K, T)``."""
    def one(U_t, Q_t, R_t, c):
        levels = level_log_densities(params, U_t, Q_t, R_t)
        return jnp.stack([jax.nn.log_softmax(levels[n].ravel())[c] for n in names])

    return jax.vmap(one)(U, Q, R, cells).T


def switching_loglik(params: HierarchyParams, weights, data: GazeSequence,
                     levels: Sequence[str] | None = None, *, pointwise: bool = False):
    """Log-likelihood of fixations under the switching mixture.

    ``log p(c_t) = log sum_k w_k softmax(log P(X_k | [G = C]))[c_t]``: at each fixation one
    behaviour ``k`` (a level of the hierarchy) is picked with probability ``w_k`` and the
    fixation drawn from that level's own normalised map -- the alternative to weighting all
    levels in one product (eq. 5.5) that sec. 6.2.1's "switching/weighing" asks to test.

    Parameters
    ----------
    params : HierarchyParams
        Beta parameters of each level.
    weights : array, shape ``(K,)``
        Behaviour probabilities (summing to 1) in the order of ``levels``.
    data : GazeSequence
    levels : sequence of str or None
        Behaviours (default: exploration, each saliency property with a map, IoR).
    pointwise : bool
        Return the per-fixation values.
    """
    names = tuple(_level_names(params, data) if levels is None else levels)
    terms = _switch_terms(params, jnp.asarray(data.U), {k: jnp.asarray(v) for k, v in
                                                         data.Q.items()},
                          jnp.asarray(data.R), jnp.asarray(data.cells), names)
    log_w = jnp.log(jnp.asarray(weights, dtype=jnp.float32))[:, None]
    values = jax.scipy.special.logsumexp(terms + log_w, axis=0)
    return values if pointwise else jnp.sum(values)


def _weighting_pointwise(params: HierarchyParams, U, Q, R, cells):
    def one(U_t, Q_t, R_t, c):
        return jax.nn.log_softmax(gaze_log_posterior(params, U_t, Q_t, R_t).ravel())[c]

    return jax.vmap(one)(U, Q, R, cells)


def informative_levels(sequences: Sequence[GazeSequence] | GazeSequence,
                       base: HierarchyParams | None = None) -> tuple[str, ...]:
    """The levels whose maps vary between cells at one fixation at least.

    ``U`` for exploration, each ``Q`` for its saliency property, ``R`` for inhibition of
    return (constant before a sequence's first fixation), in the order of the hierarchy.
    """
    sequences = [sequences] if isinstance(sequences, GazeSequence) else list(sequences)
    base = HierarchyParams() if base is None else base
    for name in sequences[0].Q:
        if name not in base.saliency:
            base = base.with_saliency(name, 1.0, 1.0)

    def varies(maps: np.ndarray) -> bool:
        flat = maps.reshape(maps.shape[0], -1)
        return bool(np.any(flat.max(axis=1) > flat.min(axis=1)))

    out = []
    for name in _level_names(base, sequences[0]):
        if name == "exploration":
            maps = [s.U for s in sequences]
        elif name == "ior":
            maps = [s.R for s in sequences]
        else:
            maps = [s.Q[name] for s in sequences]
        if any(varies(m) for m in maps):
            out.append(name)
    return tuple(out)


def _parameter_names(levels: Sequence[str], model: str) -> tuple[str, ...]:
    names = [f"{p}[{level}]" for level in levels for p in ("alpha", "beta")]
    if model == "switching":
        names += [f"weight[{level}]" for level in levels]
    return tuple(names)


def default_hierarchy_priors(levels: Sequence[str], model: str = "weighting") -> dict[str, Any]:
    """Priors of :func:`fit_hierarchy`.

    ``LogNormal(0, 2)`` on each alpha and beta (95 % in [0.02, 50]; the auditory beta of
    Fig. 5.7, 0.01, is 2.3 SD below the median), and for the switching model ``Gamma(1, 1)``
    on unnormalised weights, so that the normalised weights are ``Dirichlet(1, ..., 1)`` (the
    gamma representation of the Dirichlet; the redundant total scale keeps its Gamma(K, 1)
    prior).
    """
    priors: dict[str, Any] = {}
    for level in levels:
        priors[f"alpha[{level}]"] = stats.lognorm(s=2.0, scale=1.0)
        priors[f"beta[{level}]"] = stats.lognorm(s=2.0, scale=1.0)
    if model == "switching":
        for level in levels:
            priors[f"weight[{level}]"] = stats.gamma(1.0)
    return priors


@dataclass(frozen=True, eq=False)
class _HierarchyJob:
    data: GazeSequence
    base: HierarchyParams
    levels: tuple[str, ...]
    model: str
    space: ParameterSpace
    n_walkers: int
    n_steps: int
    burn: int | None
    seed: int
    pointwise: bool
    chunk: int
    pointwise_draws: int


def _loglik_functions(job: _HierarchyJob):
    data, base, levels = job.data, job.base, job.levels
    arrays = (jnp.asarray(data.U), {k: jnp.asarray(v) for k, v in data.Q.items()},
              jnp.asarray(data.R), jnp.asarray(data.cells))
    n_beta = 2 * len(levels)
    behaviours = _level_names(base, data) if job.model == "switching" else None
    if behaviours is not None and set(levels) != set(behaviours):
        raise ConfigError(f"the switching model needs every behaviour free: levels must be "
                          f"{list(behaviours)}, got {list(levels)}")

    def params_of(row):
        return base.from_vector(row[:n_beta], levels)

    # The maps are arguments, not closure constants: XLA would otherwise constant-fold
    # through them at compile time, which costs seconds per compile.
    if job.model == "weighting":
        def total(row, U, Q, R, cells):
            return gaze_sequence_loglik(params_of(row), U, Q, R, data.cells)

        def pointwise(row, U, Q, R, cells):
            return _weighting_pointwise(params_of(row), U, Q, R, cells)
    else:
        order = jnp.asarray([levels.index(n) for n in behaviours])

        def pointwise(row, U, Q, R, cells):
            w = row[n_beta:][order]
            terms = _switch_terms(params_of(row), U, Q, R, cells, behaviours)
            return jax.scipy.special.logsumexp(terms + jnp.log(w / jnp.sum(w))[:, None],
                                               axis=0)

        def total(row, U, Q, R, cells):
            return jnp.sum(pointwise(row, U, Q, R, cells))

    rows_only = (0, None, None, None, None)
    batched_total = jax.jit(jax.vmap(total, in_axes=rows_only))
    batched_pointwise = jax.jit(jax.vmap(pointwise, in_axes=rows_only))
    single = jax.jit(total)
    width = max(1, job.n_walkers // 2)  # emcee's half-ensemble: one compiled batch shape

    def padded(fn, theta: np.ndarray, size: int) -> np.ndarray:
        theta = np.atleast_2d(np.asarray(theta, dtype=np.float32))
        n = theta.shape[0]
        rows = -(-n // size) * size
        full = np.concatenate([theta, np.repeat(theta[-1:], rows - n, axis=0)])
        parts = [np.asarray(fn(jnp.asarray(full[i:i + size]), *arrays), dtype=float)
                 for i in range(0, rows, size)]
        return np.concatenate(parts)[:n]

    def loglik(theta: np.ndarray) -> np.ndarray:
        out = padded(batched_total, theta, width)
        return np.where(np.isfinite(out), out, -np.inf)

    def loglik_pointwise(theta: np.ndarray) -> np.ndarray:
        return padded(batched_pointwise, theta, job.chunk)

    def loglik_one(row: np.ndarray) -> float:
        value = float(single(jnp.asarray(row, dtype=jnp.float32), *arrays))
        return value if math.isfinite(value) else -math.inf

    return loglik, loglik_pointwise, loglik_one


def _fit_hierarchy_job(job: _HierarchyJob) -> Posterior:
    loglik, pointwise, loglik_one = _loglik_functions(job)
    start = [float(getattr(job.base.level(n), p)) for n in job.levels for p in ("alpha", "beta")]
    if job.model == "switching":
        start += [1.0] * len(job.levels)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always", ConvergenceWarning)
        return sample(loglik, job.space, n_walkers=job.n_walkers, n_steps=job.n_steps,
                      burn=job.burn, seed=job.seed, vectorize=True, start=start,
                      pointwise=pointwise if job.pointwise else None,
                      max_pointwise_draws=job.pointwise_draws, log_likelihood_one=loglik_one)


@dataclass(eq=False)
class HierarchyFit:
    """Result of :func:`fit_hierarchy`.

    Attributes
    ----------
    model : str
        ``"weighting"`` or ``"switching"``.
    levels : tuple of str
        Levels whose Beta parameters were fitted.
    base : HierarchyParams
        Values of the levels not fitted.
    posteriors : dict of str to Posterior
        One posterior per fitted group: ``"all"`` for a pooled fit, one per subject with
        ``by_subject``. Each ``inference_data`` has a ``log_likelihood`` group (one value per
        fixation) when fitted with ``pointwise=True``.
    n_fixations : dict of str to int
    seed : int
    scheduler : str
    """

    model: str
    levels: tuple[str, ...]
    base: HierarchyParams
    posteriors: dict[str, Posterior]
    n_fixations: dict[str, int]
    seed: int
    scheduler: str
    warnings: list[str] = field(default_factory=list)

    def params(self, group: str | None = None) -> HierarchyParams:
        """Posterior-mean parameters of ``group`` (the only group by default)."""
        posterior = self._posterior(group)
        mean = posterior.mean()
        vector = [mean[f"{p}[{n}]"] for n in self.levels for p in ("alpha", "beta")]
        return self.base.from_vector(vector, self.levels)

    def weights(self, group: str | None = None) -> dict[str, float]:
        """Posterior-mean behaviour probabilities (switching model)."""
        if self.model != "switching":
            raise ConfigError("behaviour weights exist only for the switching model")
        flat = self._posterior(group)
        columns = np.column_stack([flat.column(f"weight[{n}]") for n in self.levels])
        normalised = columns / columns.sum(axis=1, keepdims=True)
        return dict(zip(self.levels, normalised.mean(axis=0).tolist(), strict=True))

    def _posterior(self, group: str | None) -> Posterior:
        if group is None:
            if len(self.posteriors) != 1:
                raise ConfigError(f"name a group: one of {sorted(self.posteriors)}")
            return next(iter(self.posteriors.values()))
        if group not in self.posteriors:
            raise ConfigError(f"unknown group {group!r}; known: {sorted(self.posteriors)}")
        return self.posteriors[group]

    def summary(self, prob: float = 0.9) -> pd.DataFrame:
        """Per group and parameter: mean, SD, interval, ESS, R-hat, tau."""
        tables = []
        for group, posterior in self.posteriors.items():
            table = posterior.summary(prob).reset_index()
            table.insert(0, "group", group)
            tables.append(table)
        return pd.concat(tables, ignore_index=True)


def _as_sequences(data: Any) -> list[GazeSequence]:
    if isinstance(data, GazeSequence):
        return [data]
    if isinstance(data, Sequence) and data and all(isinstance(s, GazeSequence) for s in data):
        return list(data)
    if hasattr(data, "gaze_sequences"):
        return list(data.gaze_sequences())
    if hasattr(data, "viewing") and hasattr(data, "head"):  # a loaded BIDS dataset
        return dataset_sequences(data)
    raise ConfigError("fit_hierarchy needs GazeSequence items (maps and fixated cells) or a "
                      "loaded free-viewing dataset (analysis.load.load_dataset), replayed by "
                      "dataset_sequences")


def fit_hierarchy(data: Any, levels: Sequence[str] | None = None,
                  priors: Mapping[str, Any] | None = None, *,
                  base: HierarchyParams | None = None, model: str = "weighting",
                  n_walkers: int | None = None, n_steps: int = 1500,
                  burn: int | None = None, seed: int = 0, by_subject: bool = False,
                  scheduler: str | None = "serial",
                  n_workers: int | None = None, pointwise: bool = True, chunk: int = 64,
                  pointwise_draws: int = 1000,
                  progress: Callable[[int, int], None] | None = None) -> HierarchyFit:
    """emcee over the Beta parameters of the hierarchy from observed fixation sequences.

    Parameters
    ----------
    data : GazeSequence, sequence of GazeSequence, or a dataset with ``gaze_sequences()``
        Maps before each fixation and the fixated cells.
    levels : sequence of str or None
        Levels to fit (``"exploration"``, saliency names, ``"ior"``); default every level
        whose maps vary between cells at some fixation (:func:`informative_levels`; a map
        constant over the cells adds the same log-density to every cell, which the
        normalisation over cells cancels, so its Beta parameters would only return their
        prior -- e.g. a face map when no face was ever detected). Levels not fitted keep
        their value in ``base``; those left out are named in ``warnings``.
    priors : mapping or None
        Priors on ``alpha[level]``, ``beta[level]`` (and ``weight[level]`` for switching), as
        frozen scipy.stats distributions on (0, inf); default
        :func:`default_hierarchy_priors`.
    base : HierarchyParams or None
        Parameters of the levels not fitted, and the starting point (default: the Fig. 5.7
        baseline ``HierarchyParams()``). Saliency properties in the data but not in ``base``
        are added at Beta(1, 1).
    model : {"weighting", "switching"}
        The product of eq. 5.5 (:func:`impep.models.hierarchy.gaze_sequence_loglik`) or the
        switching mixture (:func:`switching_loglik`).
    n_walkers : int or None
        Ensemble size (default ``max(16, 2 p + 2)`` for ``p`` parameters).
    n_steps, burn, seed
        emcee settings; the seed is written into the result (group ``n`` uses child ``n`` of
        ``SeedSequence(seed)``).
    by_subject : bool
        Fit each subject's sequences separately (for random-effects model comparison).
    scheduler : str or None
        How per-subject fits run (:func:`impep.analysis.parallel.map_jobs`).
    pointwise : bool
        Store per-fixation log-likelihoods (for PSIS-LOO / WAIC in :mod:`impep.analysis.compare`).
    chunk : int
        Posterior draws per vectorised pointwise evaluation (memory bound).
    pointwise_draws : int
        Posterior draws (evenly thinned) on which the per-fixation log-likelihoods are kept.

    Returns
    -------
    HierarchyFit
    """
    if model not in ("weighting", "switching"):
        raise ConfigError(f"model must be 'weighting' or 'switching', got {model!r}")
    sequences = _as_sequences(data)
    base = HierarchyParams() if base is None else base
    for name in sequences[0].Q:
        if name not in base.saliency:
            base = base.with_saliency(name, 1.0, 1.0)
    available = _level_names(base, sequences[0])
    constant = [n for n in available if n not in informative_levels(sequences, base)]
    levels = tuple([n for n in available if n not in constant] if levels is None else levels)
    for name in levels:
        if name not in available:
            raise ConfigError(f"level {name!r} has no data to fit; available: {list(available)}")
    if not levels:
        raise ConfigError(f"no level has maps that vary between cells (constant: {constant})")
    priors = default_hierarchy_priors(levels, model) if priors is None else dict(priors)
    names = _parameter_names(levels, model)
    if set(priors) != set(names):
        raise ConfigError(f"priors must be given for exactly {list(names)}, got {sorted(priors)}")
    space = ParameterSpace.from_priors({n: priors[n] for n in names})
    if n_walkers is None:
        n_walkers = max(16, 2 * space.n_params + 2)
    for name, (_, low, high) in zip(space.names, space.transforms, strict=True):
        if low < 0 or not math.isinf(high):
            raise ConfigError(f"prior of {name} must live on (0, inf), got support "
                              f"({low}, {high})")
    if by_subject:
        groups: dict[str, list[GazeSequence]] = {}
        for s in sequences:
            groups.setdefault(s.subject or "all", []).append(s)
    else:
        groups = {"all": sequences}
    children = np.random.SeedSequence(seed).spawn(len(groups))
    jobs = [_HierarchyJob(concatenate(items), base, levels, model, space, n_walkers, n_steps,
                          burn, int(child.generate_state(1)[0]), pointwise, chunk,
                          pointwise_draws)
            for items, child in zip(groups.values(), children, strict=True)]
    how = resolve_scheduler(scheduler, len(jobs))
    posteriors = map_jobs(_fit_hierarchy_job, jobs, scheduler=how, n_workers=n_workers,
                          progress=progress)
    labels = list(groups)
    messages = [f"{g}: {m}" for g, p in zip(labels, posteriors, strict=True) for m in p.warnings]
    left_out = [n for n in constant if n not in levels]
    if left_out:
        messages.append(f"levels left out because their maps are constant over the cells at "
                        f"every fixation (no information about their Beta parameters): "
                        f"{', '.join(left_out)}")
    return HierarchyFit(model, levels, base, dict(zip(labels, posteriors, strict=True)),
                        {g: j.data.n_fixations for g, j in zip(labels, jobs, strict=True)},
                        int(seed), how, messages)


def posterior_maps(params: HierarchyParams, data: GazeSequence) -> np.ndarray:
    """The normalised gaze posterior ``P([G^t = C] | ...)`` before each fixation, ``(T, *grid)``
    (for the fixation-prediction scores of :mod:`impep.analysis.saliency`)."""
    def one(U_t, Q_t, R_t):
        return jax.nn.softmax(gaze_log_posterior(params, U_t, Q_t, R_t).ravel())

    maps = jax.jit(jax.vmap(one))(jnp.asarray(data.U), {k: jnp.asarray(v) for k, v in
                                                         data.Q.items()}, jnp.asarray(data.R))
    return np.asarray(maps, dtype=float).reshape((data.n_fixations, *data.grid))

