"""Gaze sequences: fixations as cells of the BVM grid with the maps in force (ch. 5, sec. 6.2.1).

A :class:`GazeSequence` holds, for each fixation of one subject, the fixated cell of the
log-spherical grid (:func:`fixation_cells`, :func:`fixation_targets`) beside the ``U_C``,
``Q_C^i`` and ``R_C`` maps in force when it was chosen -- what the hierarchy likelihoods of
:mod:`impep.analysis.gaze` score. Sequences are saved and loaded as ``.npz`` files
(:func:`save_sequences`, :func:`load_sequences`), simulated from a
:class:`~impep.models.hierarchy.HierarchyParams` (:func:`simulate_gaze_sequence`) on random or
replayed maps (:func:`random_maps`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError, DataError
from impep.models.hierarchy import (
    HierarchyParams,
    gaze_log_posterior,
    ior_map,
    level_log_densities,
)

__all__ = [
    "GazeSequence",
    "concatenate",
    "fixation_cells",
    "fixation_targets",
    "load_sequences",
    "random_maps",
    "save_sequences",
    "sequence_path",
    "simulate_gaze_sequence",
]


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
