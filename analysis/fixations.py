"""Fixations from eye-tracking samples, and where on the screen they point (thesis sec. 6.2.1).

The first stage of fitting the hierarchy to people's gaze (:mod:`impep.analysis.gaze`):
:func:`detect_fixations` finds fixations and saccades in BIDS eye-tracking samples (I-VT
velocity threshold, or REMoDNaV), and :func:`gaze_directions` turns each fixation's screen
position, through the display geometry (:class:`ScreenGeometry`) and the head orientation, into
a direction of the egocentric frame. NumPy and pandas only: the BIDS reader
(:mod:`impep.analysis.load`) uses it without loading JAX.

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
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from impep.models.errors import ConfigError, DataError

__all__ = [
    "FIXATION_COLUMNS",
    "ScreenGeometry",
    "detect_fixations",
    "gaze_directions",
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
