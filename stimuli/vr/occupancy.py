"""Ground-truth occupancy of a virtual room on a BVM grid (thesis sec. 2.3.1, Figs 2.9-2.10).

To evaluate a Bayesian Volumetric Map against the world it was built from, each log-spherical
cell of a :class:`impep.models.bvm.BVMConfig` (in the egocentric frame of a head pose: X left, Y up,
Z forward from the cyclopean point, rotated with the head but not with eye gaze) is marked
with the fraction of its volume that objects fill.

The fraction is computed along lines of sight, exactly in distance and sampled in direction:
every angular cell is crossed by ``samples x samples`` rays through its stratified
sub-directions (centres of a ``samples x samples`` split of its azimuth and elevation span);
each solid's interval ``[t_in, t_out]`` along a ray (:mod:`impep.stimuli.vr.primitives`) is
intersected with every distance cell ``]rho_k, rho_{k+1}]``. Weighting each ray by the solid
angle of its sub-cell (``cos(phi)``) and each overlap by ``rho^2 d rho`` gives the cell's filled
volume fraction. With ``samples`` rays per axis the angular error is at most half a sub-cell.

The room's walls, floor and ceiling count as solid slabs ``wall_thickness_m`` thick beyond the
inner surfaces (what a sensor sees there is occupied); ``include_room=False`` leaves them out.

Examples
--------
>>> import numpy as np
>>> from impep.models.bvm import BVMConfig
>>> from impep.stimuli.vr.scene import scene_from_dict
>>> scene = scene_from_dict({"objects": [{"name": "ball", "shape": "sphere",
...                                       "position": [0.0, 1.45, 1.5], "radius": 0.2}]})
>>> cfg = BVMConfig(n_distance=10, rho_min=1.0, rho_max=2.5, d_theta_deg=2, d_phi_deg=2)
>>> grid = ground_truth_occupancy(scene, cfg, HeadPose(position=(0.0, 1.45, 0.0)), 0.0,
...                               include_room=False)
>>> grid.shape == cfg.shape, bool(grid[cfg.cell_index(1.5, 0.0, 0.0)])
(True, True)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError, check_range

from .pose import HeadPose
from .primitives import Primitive
from .scene import Scene
from .world import World

__all__ = ["occupancy_fraction", "ground_truth_occupancy"]


def _sub_directions(cfg: BVMConfig, samples: int):
    # Stratified sub-directions of every angular cell: theta (n_theta, s), phi (n_phi, s)
    offsets = (np.arange(samples) + 0.5) / samples
    theta_edges, phi_edges = cfg.theta_edges(), cfg.phi_edges()
    theta = theta_edges[:-1, None] + offsets[None] * np.diff(theta_edges)[:, None]
    phi = phi_edges[:-1, None] + offsets[None] * np.diff(phi_edges)[:, None]
    return theta, phi


def _angular_window(cfg: BVMConfig, centre: np.ndarray, radius: float):
    # Index ranges of azimuth and elevation cells that a sphere (egocentric centre, radius)
    # may touch; None when it lies beyond the map's distance range.
    distance = float(np.linalg.norm(centre))
    edges = cfg.distance_edges()
    if distance - radius > edges[-1] or distance + radius <= edges[0]:
        return None
    n_theta, n_phi = cfg.n_theta, cfg.n_phi
    if distance <= radius:
        return np.arange(n_theta), np.arange(n_phi)
    half = np.arcsin(radius / distance)
    phi_c = np.arctan2(centre[1], np.hypot(centre[0], centre[2]))
    phi_lo, phi_hi = phi_c - half, phi_c + half
    j0 = int(np.clip(np.floor((phi_lo - cfg.phi_min) / cfg.d_phi), 0, n_phi - 1))
    j1 = int(np.clip(np.floor((phi_hi - cfg.phi_min) / cfg.d_phi), 0, n_phi - 1))
    if phi_hi <= cfg.phi_min or phi_lo > cfg.phi_min + n_phi * cfg.d_phi:
        return None
    phis = np.arange(j0, j1 + 1)
    if abs(phi_c) + half >= np.pi / 2 - 1e-9 or np.cos(phi_c) <= np.sin(half):
        return np.arange(n_theta), phis  # the cone reaches a pole: every azimuth
    theta_half = np.arcsin(min(1.0, np.sin(half) / np.cos(phi_c))) + 1e-9
    theta_c = np.arctan2(centre[0], centre[2])
    first = int(np.floor((theta_c - theta_half - cfg.theta_min) / cfg.d_theta))
    last = int(np.floor((theta_c + theta_half - cfg.theta_min) / cfg.d_theta))
    thetas = np.arange(first, last + 1)
    if cfg.wraps_azimuth:
        thetas = np.unique(np.mod(thetas, n_theta))
    else:
        thetas = thetas[(thetas >= 0) & (thetas < n_theta)]
    return thetas, phis


def _accumulate(fraction: np.ndarray, cfg: BVMConfig, thetas: np.ndarray, phis: np.ndarray,
                sub_theta: np.ndarray, sub_phi: np.ndarray, intervals) -> None:
    # Add the filled-volume fraction of the given angular cells from per-ray intervals.
    # intervals(directions (m, 3)) -> list of (t_in, t_out) arrays (m,), NaN where missed.
    s = sub_theta.shape[1]
    th = sub_theta[thetas]  # (a, s)
    ph = sub_phi[phis]  # (b, s)
    theta = np.broadcast_to(th[:, None, :, None], (len(thetas), len(phis), s, s))
    phi = np.broadcast_to(ph[None, :, None, :], (len(thetas), len(phis), s, s))
    directions = np.stack([np.cos(phi) * np.sin(theta), np.sin(phi),
                           np.cos(phi) * np.cos(theta)], axis=-1).reshape(-1, 3)
    weight = np.cos(phi).reshape(-1)
    edges = cfg.distance_edges()
    cell_volume = (edges[1:] ** 3 - edges[:-1] ** 3) / 3.0
    filled = np.zeros((directions.shape[0], cfg.n_distance))
    for t_in, t_out in intervals(directions):
        inside = np.isfinite(t_in)
        if not inside.any():
            continue
        lo = np.clip(np.where(inside, t_in, 0.0)[:, None], edges[:-1], edges[1:])
        hi = np.clip(np.where(inside, t_out, 0.0)[:, None], edges[:-1], edges[1:])
        filled += np.where(inside[:, None], (hi**3 - lo**3) / 3.0, 0.0)
    # solid-angle weighted mean over each cell's s x s rays
    filled = filled.reshape(len(thetas), len(phis), s * s, cfg.n_distance)
    weight = weight.reshape(len(thetas), len(phis), s * s, 1)
    mean = (filled * weight).sum(axis=2) / weight.sum(axis=2) / cell_volume
    block = np.transpose(mean, (2, 0, 1))  # (k, a, b)
    current = fraction[:, thetas[:, None], phis[None, :]]
    fraction[:, thetas[:, None], phis[None, :]] = np.minimum(1.0, current + block)


def _reachable(cfg: BVMConfig, sub_phi: np.ndarray, theta: np.ndarray, intervals, reach: float):
    # Elevation cells (as runs of consecutive cells) where some ray of the azimuth strip
    # enters the solid before the map's far limit.
    phi = sub_phi.reshape(-1)
    grid_theta, grid_phi = np.meshgrid(theta, phi, indexing="ij")
    directions = np.stack([np.cos(grid_phi) * np.sin(grid_theta), np.sin(grid_phi),
                           np.cos(grid_phi) * np.cos(grid_theta)], axis=-1).reshape(-1, 3)
    (t_in, _), = intervals(directions)
    near = (t_in < reach).reshape(len(theta), cfg.n_phi, -1).any(axis=(0, 2))
    cells = np.flatnonzero(near)
    return [run for run in np.split(cells, np.flatnonzero(np.diff(cells) > 1) + 1) if run.size]


def occupancy_fraction(scene: Scene | World, cfg: BVMConfig, pose: HeadPose, t: float, *,
                       objects: Sequence[str] | None = None, include_room: bool = True,
                       wall_thickness_m: float = 0.1, samples: int = 3) -> np.ndarray:
    """Fraction of each BVM cell's volume filled by the scene's solids at time ``t``.

    Parameters
    ----------
    scene : Scene or World
    cfg : BVMConfig
        The map's geometry.
    pose : HeadPose
        Head pose whose egocentric frame (position and head orientation, without eye gaze)
        the map is in.
    t : float
        Scene time, seconds.
    objects : sequence of str or None
        Names of the objects/people to include; all when None.
    include_room : bool
        Count the room's surfaces as slabs ``wall_thickness_m`` thick.
    wall_thickness_m : float
        Thickness of the room's surfaces, metres, > 0.
    samples : int
        Rays per cell along azimuth and along elevation, >= 1.

    Returns
    -------
    ndarray of float, shape ``cfg.shape``
        Values in [0, 1] (overlapping solids are capped at 1).

    Raises
    ------
    ConfigError
        On an unknown object name or bad parameters.
    """
    world = scene if isinstance(scene, World) else World(scene)
    if isinstance(samples, bool) or int(samples) != samples or samples < 1:
        raise ConfigError(f"samples must be an integer >= 1, got {samples!r}")
    samples = int(samples)
    check_range("wall_thickness_m", wall_thickness_m, low=0.0, low_inclusive=False)
    wanted = None
    if objects is not None:
        wanted = {world.label_of(name) for name in objects}
    solids: list[Primitive] = [p for p in world.primitives(t)
                               if wanted is None or p.label in wanted]
    rotation = pose.head_rotation()
    origin = pose.origin
    sub_theta, sub_phi = _sub_directions(cfg, samples)
    fraction = np.zeros(cfg.shape)

    def to_world(directions):
        return directions @ rotation.T

    for solid in solids:
        centre = rotation.T @ (solid.centre - origin)
        window = _angular_window(cfg, centre, solid.bounding_radius)
        if window is None:
            continue
        thetas, phis = window
        if len(thetas) == 0 or len(phis) == 0:
            continue

        def intervals(directions, solid=solid):
            t_in, t_out = solid.ray_interval(origin, to_world(directions))
            return [(np.maximum(t_in, 0.0), t_out)]

        _accumulate(fraction, cfg, thetas, phis, sub_theta, sub_phi, intervals)

    if include_room:
        room = world.scene.room
        inner = (np.asarray(room.min_corner), np.asarray(room.max_corner))
        thick = wall_thickness_m

        def walls(directions):
            d = to_world(directions)
            with np.errstate(divide="ignore", invalid="ignore"):
                exit_inner = np.min(np.where(d > 0, (inner[1] - origin) / d,
                                             np.where(d < 0, (inner[0] - origin) / d, np.inf)),
                                    axis=1)
                exit_outer = np.min(np.where(d > 0, (inner[1] + thick - origin) / d,
                                             np.where(d < 0, (inner[0] - thick - origin) / d,
                                                      np.inf)), axis=1)
            return [(exit_inner, exit_outer)]

        # Any cell may hold a wall; only the angular cells whose walls come within reach of
        # the map are integrated, one azimuth strip at a time (bounded memory).
        reach = cfg.distance_edges()[-1]
        for block in np.array_split(np.arange(cfg.n_theta), max(1, cfg.n_theta // 30)):
            theta = sub_theta[block].reshape(-1)
            for phis in _reachable(cfg, sub_phi, theta, walls, reach):
                _accumulate(fraction, cfg, block, phis, sub_theta, sub_phi, walls)
    return fraction


def ground_truth_occupancy(scene: Scene | World, cfg: BVMConfig, pose: HeadPose, t: float, *,
                           min_fraction: float = 0.0, objects: Sequence[str] | None = None,
                           include_room: bool = True, wall_thickness_m: float = 0.1,
                           samples: int = 3) -> np.ndarray:
    """Which BVM cells the scene's solids occupy at time ``t``, as a boolean array.

    A cell is occupied when more than ``min_fraction`` of its volume is filled
    (:func:`occupancy_fraction`; the default 0 marks every cell that any sampled line of
    sight finds matter in, i.e. the cells a surface or a solid passes through).

    Parameters
    ----------
    scene, cfg, pose, t, objects, include_room, wall_thickness_m, samples
        As in :func:`occupancy_fraction`.
    min_fraction : float
        Volume fraction a cell must exceed, in [0, 1[.

    Returns
    -------
    ndarray of bool, shape ``cfg.shape``
    """
    check_range("min_fraction", min_fraction, low=0.0, high=1.0, high_inclusive=False)
    fraction = occupancy_fraction(scene, cfg, pose, t, objects=objects,
                                  include_room=include_room,
                                  wall_thickness_m=wall_thickness_m, samples=samples)
    return fraction > max(min_fraction, 1e-12)
