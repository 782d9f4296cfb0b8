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
   and run through :func:`models.perception.perceive` (the pipeline the robot runs) for the
   ``U_C``, ``Q_C^i`` and ``R_C`` maps in force at each fixation;
4. :func:`fit_hierarchy` -- emcee over the Beta parameters of
   :class:`models.hierarchy.HierarchyParams` with the likelihood
   :func:`models.hierarchy.gaze_sequence_loglik` (model ``"weighting"``: the product of
   eq. 5.5) or a switching mixture (model ``"switching"``: at each fixation one behaviour is
   picked, with probabilities ``w``, and the fixation drawn from that behaviour's own
   normalised map);
5. fixation-prediction scores of the fitted posterior maps: :mod:`analysis.saliency`.

The choice model is the normalised posterior: a person fixates cell ``C`` with probability
``P([G^t = C] | ...)`` (eq. 5.5 normalised over cells), the stochastic counterpart of the
robot's argmax -- what :func:`models.hierarchy.gaze_sequence_loglik` computes. Because the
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
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from scipy import stats

from analysis.mcmc import ConvergenceWarning, ParameterSpace, Posterior, sample
from analysis.parallel import map_jobs, resolve_scheduler
from models.bvm import BVMConfig
from models.errors import ConfigError, DataError
from models.hierarchy import (
    HierarchyParams,
    gaze_log_posterior,
    gaze_sequence_loglik,
    ior_map,
    level_log_densities,
)

__all__ = [
    "FIXATION_COLUMNS",
    "GazeSequence",
    "HierarchyFit",
    "ScreenGeometry",
    "concatenate",
    "default_hierarchy_priors",
    "detect_fixations",
    "fit_hierarchy",
    "fixation_cells",
    "fixation_targets",
    "gaze_directions",
    "load_sequences",
    "posterior_maps",
    "random_maps",
    "replay_maps",
    "save_sequences",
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

    For fixation ``n`` the subject's head pose (a :class:`stimuli.vr.pose.HeadPose` from the
    head trajectory stored with the trial) is combined with the eye-in-head direction from the
    screen (:meth:`ScreenGeometry.eye_directions`) into the pose's gaze, and the scene
    (:mod:`stimuli.vr`) is ray cast along that line of sight from the cyclopean eye at the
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
    from models.camera import StereoCameraModel
    from stimuli.vr.pose import camera_frames
    from stimuli.vr.render import render_view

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


def save_sequences(path, sequences: Sequence[GazeSequence], **metadata) -> None:
    """Write gaze sequences to one ``.npz`` file (``seq<n>_U``, ``seq<n>_R``,
    ``seq<n>_cells``, ``seq<n>_Q_<name>``, labels and any JSON-serialisable metadata)."""
    import json

    arrays: dict[str, np.ndarray] = {}
    labels = []
    for n, s in enumerate(sequences):
        arrays[f"seq{n}_U"], arrays[f"seq{n}_R"] = s.U, s.R
        arrays[f"seq{n}_cells"] = s.cells
        for name, q in s.Q.items():
            arrays[f"seq{n}_Q_{name}"] = q
        labels.append({"subject": s.subject, "trial": s.trial, "saliency": sorted(s.Q)})
    arrays["index"] = np.array(json.dumps({"sequences": labels, "metadata": metadata}))
    np.savez_compressed(path, **arrays)


def load_sequences(path) -> tuple[list[GazeSequence], dict[str, Any]]:
    """Read what :func:`save_sequences` wrote: the sequences and the metadata.

    Raises
    ------
    DataError
        When the file is missing or not such a file.
    """
    import json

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
    except (KeyError, ValueError, OSError) as exc:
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
    next cell is drawn from the softmax of :func:`models.hierarchy.gaze_log_posterior`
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
                saliency_names: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """U, Q and R maps at each fixation from measurements re-rendered along the subject's path.

    The stimuli of the trial (``stimuli.vr`` scene) are rendered from the subject's own head
    (and eye) trajectory into the measurements the robot would have received -- stereo
    frames, binaural buffers, IMU samples with their timestamps -- and fed, in order, through
    :func:`models.perception.perceive`, the same pure pipeline the online loop runs
    (DESIGN sec. 2). The maps the pipeline returns at the step before each fixation are the
    ones that fixation is scored against.

    Parameters
    ----------
    perception_config, initial_state
        A ``models.perception.PerceptionConfig`` and its initial ``PerceptionState``.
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
        :func:`models.perception.perceive`.
    saliency_names : sequence of str or None
        Saliency properties to keep (default: every ``Q`` the pipeline returns).

    Returns
    -------
    dict
        ``"U"``, ``"R"`` (``(n_fixations, *grid)``) and ``"Q"`` (name -> array) float32.

    Raises
    ------
    ConfigError
        When ``models.perception`` is not available or its maps lack ``U``/``Q``/``R``.
    """
    if perceive is None:
        try:
            from models.perception import perceive
        except ImportError as exc:
            raise ConfigError("offline replay needs models.perception.perceive, which this "
                              "installation does not provide") from exc
    steps = np.asarray(fixation_steps, dtype=int)
    if steps.size and (steps.min() < 0 or steps.max() >= len(measurements)):
        raise ConfigError(f"fixation_steps must index the {len(measurements)} measurement "
                          f"steps, got range [{steps.min()}, {steps.max()}]")
    wanted = {int(s): n for n, s in enumerate(steps)}
    state = initial_state
    U, R, Q = [None] * steps.size, [None] * steps.size, [None] * steps.size
    last = int(steps.max()) if steps.size else -1
    for index, item in enumerate(measurements[:last + 1]):
        state, maps = perceive(perception_config, state, item)
        if index in wanted:
            U_map, Q_maps, R_map = _maps_of(maps)
            for n, s in enumerate(steps):
                if s == index:
                    U[n], R[n] = U_map, R_map
                    Q[n] = {k: v for k, v in Q_maps.items()
                            if saliency_names is None or k in saliency_names}
    names = sorted(Q[0]) if Q and Q[0] is not None else []
    if fixated_cells is not None:
        cells = np.asarray(fixated_cells, dtype=int).reshape(-1, 3)
        if cells.shape[0] != steps.size:
            raise ConfigError(f"{cells.shape[0]} fixated cells for {steps.size} fixations")
        bvm = getattr(perception_config, "bvm", None)
        if bvm is None:
            raise ConfigError("perception_config must carry its BVM grid as .bvm")
        R = [ior_map(bvm, None if n == 0 else tuple(cells[n - 1])) for n in range(steps.size)]
    return {"U": np.stack(U).astype(np.float32), "R": np.stack(R).astype(np.float32),
            "Q": {k: np.stack([q[k] for q in Q]).astype(np.float32) for k in names}}


def _maps_of(maps: Any):
    def get(name):
        if isinstance(maps, Mapping):
            return maps.get(name)
        return getattr(maps, name, None)

    U, Q, R = get("U"), get("Q"), get("R")
    if U is None or R is None:
        raise ConfigError("perceive must return maps with U, Q and R (uncertainty interest, "
                          "saliency by property, inhibition of return)")
    return np.asarray(U), {k: np.asarray(v) for k, v in dict(Q or {}).items()}, np.asarray(R)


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
    raise ConfigError("fit_hierarchy needs GazeSequence items (maps and fixated cells) or a "
                      "loaded dataset with replayed gaze sequences")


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
        Levels to fit (``"exploration"``, saliency names, ``"ior"``); default every level with
        data. Levels not fitted keep their value in ``base``.
    priors : mapping or None
        Priors on ``alpha[level]``, ``beta[level]`` (and ``weight[level]`` for switching), as
        frozen scipy.stats distributions on (0, inf); default
        :func:`default_hierarchy_priors`.
    base : HierarchyParams or None
        Parameters of the levels not fitted, and the starting point (default: the Fig. 5.7
        baseline ``HierarchyParams()``). Saliency properties in the data but not in ``base``
        are added at Beta(1, 1).
    model : {"weighting", "switching"}
        The product of eq. 5.5 (:func:`models.hierarchy.gaze_sequence_loglik`) or the
        switching mixture (:func:`switching_loglik`).
    n_walkers : int or None
        Ensemble size (default ``max(16, 2 p + 2)`` for ``p`` parameters).
    n_steps, burn, seed
        emcee settings; the seed is written into the result (group ``n`` uses child ``n`` of
        ``SeedSequence(seed)``).
    by_subject : bool
        Fit each subject's sequences separately (for random-effects model comparison).
    scheduler : str or None
        How per-subject fits run (:func:`analysis.parallel.map_jobs`).
    pointwise : bool
        Store per-fixation log-likelihoods (for PSIS-LOO / WAIC in :mod:`analysis.compare`).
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
    levels = tuple(available if levels is None else levels)
    for name in levels:
        if name not in available:
            raise ConfigError(f"level {name!r} has no data to fit; available: {list(available)}")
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
    return HierarchyFit(model, levels, base, dict(zip(labels, posteriors, strict=True)),
                        {g: j.data.n_fixations for g, j in zip(labels, jobs, strict=True)},
                        int(seed), how, messages)


def posterior_maps(params: HierarchyParams, data: GazeSequence) -> np.ndarray:
    """The normalised gaze posterior ``P([G^t = C] | ...)`` before each fixation, ``(T, *grid)``
    (for the fixation-prediction scores of :mod:`analysis.saliency`)."""
    def one(U_t, Q_t, R_t):
        return jax.nn.softmax(gaze_log_posterior(params, U_t, Q_t, R_t).ravel())

    maps = jax.jit(jax.vmap(one))(jnp.asarray(data.U), {k: jnp.asarray(v) for k, v in
                                                         data.Q.items()}, jnp.asarray(data.R))
    return np.asarray(maps, dtype=float).reshape((data.n_fixations, *data.grid))

