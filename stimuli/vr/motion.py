"""Where things are at time t: trajectories, carrier poses and sound-source positions.

A :class:`~impep.stimuli.vr.scene.Trajectory` (waypoints walked at a constant speed, with a start
time, dwell at each waypoint and a once/loop/pingpong mode) becomes a piecewise-linear keyframe
path, :class:`Path`, evaluated exactly (no numerical integration) and vectorised over time, so
the renderer, the occupancy ground truth and the per-sample audio all see one motion.

Orientation of objects follows :func:`impep.stimuli.vr.pose.head_rotation` with their
``yaw_deg, pitch_deg, roll_deg``; a person turns about the vertical only: toward the observing
head (``facing = "head"``), along the direction of travel (``"walking"``; while standing still
the last heading is kept) or to a fixed yaw.

Examples
--------
>>> from impep.stimuli.vr.scene import Trajectory
>>> path = Path.from_trajectory(Trajectory(waypoints=[(0, 0, 1), (1, 0, 1)], speed_m_s=0.5,
...                                        start_s=2.0, mode="pingpong"))
>>> [float(x) for x in path.position([0.0, 3.0, 4.0, 5.0])[:, 0]]
[0.0, 0.5, 1.0, 0.5]
>>> float(path.period)
4.0
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .pose import head_rotation, rotation_y
from .scene import Person, Scene, Trajectory

__all__ = [
    "Path",
    "carrier_path",
    "carrier_position",
    "carrier_rotation",
    "person_yaw",
]


@dataclass(frozen=True)
class Path:
    """A piecewise-linear path through keyframes, optionally periodic.

    Attributes
    ----------
    times : ndarray, shape (n,)
        Keyframe times in seconds, non-decreasing, ``times[0]`` the start time.
    points : ndarray, shape (n, 3)
        Keyframe positions, metres.
    period : float or None
        For loop/pingpong paths the duration of one cycle (the path repeats after
        ``times[-1]``); None for a path that stops at its last keyframe.
    """

    times: np.ndarray
    points: np.ndarray
    period: float | None = None

    @staticmethod
    def fixed(point) -> Path:
        """A path that stays at ``point`` forever."""
        return Path(times=np.zeros(1), points=np.asarray(point, dtype=float).reshape(1, 3))

    @staticmethod
    def from_trajectory(trajectory: Trajectory) -> Path:
        """Keyframes of a scene trajectory (constant speed, dwells, mode)."""
        waypoints = [np.asarray(w, dtype=float) for w in trajectory.waypoints]
        if trajectory.mode == "loop":
            waypoints = [*waypoints, waypoints[0]]
        elif trajectory.mode == "pingpong":
            waypoints = [*waypoints, *waypoints[-2::-1]]
        times = [trajectory.start_s]
        points = [waypoints[0]]
        for point in waypoints[1:]:
            times.append(times[-1] + float(np.linalg.norm(point - points[-1]))
                         / trajectory.speed_m_s)
            points.append(point)
            if trajectory.dwell_s > 0:
                times.append(times[-1] + trajectory.dwell_s)
                points.append(point)
        period = None if trajectory.mode == "once" else times[-1] - times[0]
        if period is not None and period <= 0:
            period = None  # all waypoints coincide: the object never moves
        return Path(times=np.asarray(times), points=np.asarray(points), period=period)

    def _local_time(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        if self.period is None:
            return t
        start = self.times[0]
        return np.where(t <= start, t, start + np.mod(t - start, self.period))

    def position(self, t) -> np.ndarray:
        """Positions at times ``t`` (seconds), shape ``t.shape + (3,)``."""
        local = self._local_time(t)
        if len(self.times) == 1:
            return np.broadcast_to(self.points[0], local.shape + (3,)).copy()
        return np.stack([np.interp(local, self.times, self.points[:, a]) for a in range(3)],
                        axis=-1)

    def velocity(self, t) -> np.ndarray:
        """Velocities at ``t`` (m/s), shape ``t.shape + (3,)``; the segment's constant velocity."""
        local = self._local_time(t)
        out = np.zeros(local.shape + (3,))
        if len(self.times) == 1:
            return out
        segment = np.clip(np.searchsorted(self.times, local, side="right") - 1, 0,
                          len(self.times) - 2)
        dt = np.diff(self.times)
        step = np.diff(self.points, axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            seg_velocity = np.where(dt[:, None] > 0, step / np.where(dt > 0, dt, 1.0)[:, None],
                                    0.0)
        inside = (local >= self.times[0]) & ((local < self.times[-1]) | (self.period is not None))
        out[...] = np.where(inside[..., None], seg_velocity[segment], 0.0)
        return out

    def distance(self, t) -> np.ndarray:
        """Path length travelled by time ``t`` (metres), counting all completed cycles."""
        t = np.asarray(t, dtype=float)
        if len(self.times) == 1:
            return np.zeros(t.shape)
        lengths = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.points, axis=0),
                                                                  axis=1))])
        local = self._local_time(t)
        travelled = np.interp(local, self.times, lengths)
        if self.period is not None:
            cycles = np.floor(np.maximum(t - self.times[0], 0.0) / self.period)
            travelled = travelled + cycles * lengths[-1]
        return travelled

    def heading(self, t) -> np.ndarray:
        """Yaw of the direction of travel at ``t`` (radians; 0 = +Z, pi/2 = +X).

        While the path rests, the heading of the last segment that moved is kept (before the
        start: the first moving segment's).
        """
        local = np.atleast_1d(self._local_time(t))
        step = np.diff(self.points, axis=0)
        horizontal = np.hypot(step[:, 0], step[:, 2])
        moving = np.flatnonzero(horizontal > 1e-12)
        if moving.size == 0:
            return np.zeros(np.shape(t))
        yaw = np.arctan2(step[:, 0], step[:, 2])
        segment = np.clip(np.searchsorted(self.times, local, side="right") - 1, 0,
                          len(step) - 1)
        # last moving segment at or before each segment, else the first moving one
        position = np.searchsorted(moving, segment, side="right") - 1
        chosen = np.where(position >= 0, moving[np.maximum(position, 0)], moving[0])
        return yaw[chosen].reshape(np.shape(t))


def carrier_path(item) -> Path:
    """The path of an object's centre or a person's floor point."""
    if item.trajectory is not None:
        return Path.from_trajectory(item.trajectory)
    return Path.fixed(item.position)


def carrier_position(item, t) -> np.ndarray:
    """World position of an object's centre or a person's floor point at ``t``."""
    return carrier_path(item).position(t)


def person_yaw(person: Person, scene: Scene, t) -> np.ndarray:
    """Yaw of a person's front at ``t`` (radians; 0 faces +Z)."""
    path = carrier_path(person)
    if person.facing == "walking":
        return path.heading(t)
    if person.facing == "head":
        where = path.position(t)
        head = np.asarray(scene.head.position, dtype=float)
        return np.arctan2(head[0] - where[..., 0], head[2] - where[..., 2])
    return np.full(np.shape(t), np.radians(float(person.facing)))


def carrier_rotation(item, scene: Scene, t: float) -> np.ndarray:
    """World-from-local rotation (3x3) of an object or person at time ``t``."""
    if isinstance(item, Person):
        return rotation_y(float(person_yaw(item, scene, t)))
    return head_rotation(np.radians(item.yaw_deg), np.radians(item.pitch_deg),
                         np.radians(item.roll_deg))

