"""Head, eye and camera poses in a virtual room (thesis sec. 2.2.1, Fig. 2.4; sec. 6.2.1, Fig. 6.1).

World frame
-----------
A room's world frame uses the same axes as the egocentric frame of :mod:`impep.models.frames`
(X to the left, Y up, Z forward; metres), with the floor at the room's lowest Y. A head pose puts
the *cyclopean point* (midway between the cameras or eyes, the egocentric origin of Fig. 2.4)
at ``position`` and orients the head by

``R_head = R_y(pan) @ R_x(-tilt) @ R_z(roll)``   (world-from-head),

i.e. a pan-tilt unit: pan turns about the world's vertical axis (positive to the left, so a head
panned by ``pan`` looks at azimuth ``theta = pan``), tilt about the pan stage's horizontal axis
(positive up; a positive rotation about +X would pitch the head *down*, hence the sign), roll
about the line of sight (right-handed about +Z, positive when the left ear goes up). Rotations
are about the cyclopean point itself: the thesis's egomotion is rotational (sec. 2.3, "sensory
combination ... vestibular") and the BVM compensates it by shifting indices, which is exact only
for rotations about the egocentric origin.

Cameras and eyes
----------------
The views (cameras of IMPEP, eyes of a person) share the *view rotation*
``R_view = R_head @ R_y(gaze_azimuth) @ R_x(-gaze_elevation)``; eye-in-head gaze (the human case,
Fig. 6.1) turns the whole virtual stereo rig about the cyclopean point, which keeps the pair
rectified so the same stereo front-end reads it. With vergence ``v`` each camera additionally
turns toward the midline by ``v / 2`` about its own vertical axis (left camera by ``-v / 2``,
right by ``+v / 2``). Optical centres sit at ``position + R_view @ (+-baseline / 2, 0, 0)``
(left camera at ``+b/2``, as in :class:`impep.models.camera.StereoCameraModel`).

Examples
--------
>>> import numpy as np
>>> pose = HeadPose(position=(0.0, 1.4, 0.0), pan=np.radians(30.0))
>>> forward = pose.head_rotation() @ np.array([0.0, 0.0, 1.0])
>>> round(float(np.degrees(np.arctan2(forward[0], forward[2]))), 6)
30.0
>>> up = HeadPose(tilt=np.radians(10.0)).head_rotation() @ np.array([0.0, 0.0, 1.0])
>>> round(float(np.degrees(np.arcsin(up[1]))), 6)
10.0
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from impep.models.camera import StereoCameraModel, View
from impep.models.errors import ConfigError, check_range

__all__ = [
    "HeadPose",
    "CameraFrame",
    "rotation_x",
    "rotation_y",
    "rotation_z",
    "head_rotation",
    "camera_frames",
]


def rotation_x(angle: float) -> np.ndarray:
    """Right-handed rotation by ``angle`` radians about +X (3x3)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rotation_y(angle: float) -> np.ndarray:
    """Right-handed rotation by ``angle`` radians about +Y (3x3); turns +Z toward +X (left)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rotation_z(angle: float) -> np.ndarray:
    """Right-handed rotation by ``angle`` radians about +Z (3x3)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def head_rotation(pan: float, tilt: float, roll: float = 0.0) -> np.ndarray:
    """World-from-head rotation ``R_y(pan) @ R_x(-tilt) @ R_z(roll)`` (module docstring)."""
    return rotation_y(pan) @ rotation_x(-tilt) @ rotation_z(roll)


@dataclass(frozen=True)
class CameraFrame:
    """Where one camera (or eye) is and how it is turned, in world coordinates.

    Attributes
    ----------
    origin : ndarray, shape (3,)
        Optical centre, metres.
    rotation : ndarray, shape (3, 3)
        World-from-camera rotation; the camera's own axes are X left, Y up, Z along the
        optical axis, so a pixel's world ray is ``rotation @ camera.ray_directions(...)``.
    """

    origin: np.ndarray
    rotation: np.ndarray

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points ``(..., 3)`` in this camera's frame (the depth map is the Z column)."""
        return (np.asarray(points, dtype=float) - self.origin) @ self.rotation


@dataclass(frozen=True)
class HeadPose:
    """Pose of a head (IMPEP or a person) in the world frame of a room.

    Parameters
    ----------
    position : tuple of float
        World position of the cyclopean point, metres.
    pan, tilt, roll : float
        Head orientation in radians (module docstring): pan positive to the left, tilt positive
        up, roll right-handed about the line of sight. ``|tilt| <= pi / 2``.
    vergence : float
        Total vergence angle in radians, in [0, pi / 2[; 0 is the frontoparallel rig.
    gaze_azimuth, gaze_elevation : float
        Eye-in-head gaze in radians (the human free-viewing case, sec. 6.2.1), in ]-pi/2, pi/2[.
    """

    position: tuple[float, float, float] = (0.0, 1.45, 0.0)
    pan: float = 0.0
    tilt: float = 0.0
    roll: float = 0.0
    vergence: float = 0.0
    gaze_azimuth: float = 0.0
    gaze_elevation: float = 0.0

    def __post_init__(self) -> None:
        try:
            position = tuple(float(v) for v in self.position)
        except (TypeError, ValueError):
            raise ConfigError(f"position must be three numbers (metres), got "
                              f"{self.position!r}") from None
        if len(position) != 3 or not all(np.isfinite(position)):
            raise ConfigError(f"position must be three finite numbers (metres), got "
                              f"{self.position!r}")
        object.__setattr__(self, "position", position)
        for name in ("pan", "roll"):
            check_range(name, getattr(self, name))
        check_range("tilt", self.tilt, low=-np.pi / 2, high=np.pi / 2)
        check_range("vergence", self.vergence, low=0.0, high=np.pi / 2, high_inclusive=False)
        for name in ("gaze_azimuth", "gaze_elevation"):
            check_range(name, getattr(self, name), low=-np.pi / 2, high=np.pi / 2,
                        low_inclusive=False, high_inclusive=False)

    @property
    def origin(self) -> np.ndarray:
        """The cyclopean point as an array, metres."""
        return np.asarray(self.position, dtype=float)

    def head_rotation(self) -> np.ndarray:
        """World-from-head rotation (no gaze, no vergence)."""
        return head_rotation(self.pan, self.tilt, self.roll)

    def view_rotation(self) -> np.ndarray:
        """World-from-view rotation: head rotation followed by eye-in-head gaze."""
        return (self.head_rotation() @ rotation_y(self.gaze_azimuth)
                @ rotation_x(-self.gaze_elevation))

    def to_head(self, points) -> np.ndarray:
        """World points ``(..., 3)`` in the head's egocentric frame (X left, Y up, Z forward)."""
        return (np.asarray(points, dtype=float) - self.origin) @ self.head_rotation()

    def from_head(self, points) -> np.ndarray:
        """Egocentric head-frame points ``(..., 3)`` in world coordinates."""
        return np.asarray(points, dtype=float) @ self.head_rotation().T + self.origin

    def replace(self, **changes) -> HeadPose:
        """A copy with some fields changed."""
        return replace(self, **changes)


def camera_frames(pose: HeadPose, camera: StereoCameraModel) -> dict[View, CameraFrame]:
    """World frames of the left, right and cyclopean views of ``camera`` at ``pose``.

    Parameters
    ----------
    pose : HeadPose
        Head pose (with gaze and vergence).
    camera : StereoCameraModel
        Intrinsics and baseline.

    Returns
    -------
    dict
        ``{"left": CameraFrame, "right": CameraFrame, "cyclopean": CameraFrame}``.
    """
    view = pose.view_rotation()
    frames: dict[View, CameraFrame] = {}
    for name, turn in (("left", -0.5), ("right", 0.5), ("cyclopean", 0.0)):
        origin = pose.origin + view @ camera.optical_centre(name)
        frames[name] = CameraFrame(origin=origin,
                                   rotation=view @ rotation_y(turn * pose.vergence))
    return frames
