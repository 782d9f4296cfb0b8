"""The rectified, frontoparallel stereo camera model of IMPEP (thesis Fig. 2.4, eqs 4.4-4.6).

One model is shared by the stereo front-end, the vision sensor model, the saliency projection,
the virtual-room renderer and the calibration procedures, so that pixels, disparities and
egocentric points mean the same thing everywhere.

Geometry
--------
The egocentric (cyclopean) origin lies midway between the two optical centres; axes follow
DESIGN sec. 3 (X left, Y up, Z forward). The left camera sits at ``X = +baseline / 2``, the right
at ``X = -baseline / 2``, both looking along +Z with the same intrinsics. Image coordinates are
pixels with ``u`` to the right and ``v`` down, the principal point at ``(cx, cy)``.

For a point ``(X, Y, Z)``: ``u_left = cx - f (X - b/2) / Z``, ``u_right = cx - f (X + b/2) / Z``,
``v = cy - f Y / Z``. The disparity follows the Middlebury convention: the left pixel ``u`` matches
the right pixel ``u - d``, so ``d = u_left - u_right = f b / Z > 0``. Inverting (eq. 4.4, with the
sign of X flipped because the thesis's image X points right) gives, for a left-image pixel,
``Z = f b / d``, ``X = -(u - d/2 - cx) b / d``, ``Y = -(v - cy) b / d``.

A *depth map* in impep is the Z coordinate (metres along the optical axis) of the scene point
seen at each pixel of the named view (left, right or cyclopean), NaN where nothing is seen. Its
spherical coordinates come from :func:`impep.models.frames.cartesian_to_spherical`, which is exact;
eq. 4.5's ``theta = 2 atan(X / 2f)`` is only a small-angle form of the same geometry.

Examples
--------
>>> cam = StereoCameraModel(width=640, height=480, focal_px=600.0, baseline_m=0.12)
>>> float(cam.depth_from_disparity(36.0))
2.0
>>> x, y, z = cam.points_from_disparity(cam.cx + 18.0, cam.cy, 36.0)
>>> [round(float(c), 6) + 0.0 for c in (x, y, z)]
[0.0, 0.0, 2.0]
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from impep.models.errors import ConfigError, check_range
from impep.models.frames import array_namespace, cartesian_to_spherical

__all__ = ["StereoCameraModel", "View"]

View = Literal["left", "right", "cyclopean"]
_VIEW_OFFSET = {"left": 0.5, "right": -0.5, "cyclopean": 0.0}


@dataclass(frozen=True)
class StereoCameraModel:
    """Intrinsics and baseline of a rectified frontoparallel stereo pair.

    Parameters
    ----------
    width, height : int
        Image size in pixels, >= 1.
    focal_px : float
        Focal length in pixels, > 0.
    baseline_m : float
        Distance between the optical centres in metres, > 0. The default 0.12 m is a
        human-like interocular distance scaled to the IMPEP head (the thesis gives no value).
    cx, cy : float or None
        Principal point in pixels; ``None`` means the image centre ``((w - 1) / 2, (h - 1) / 2)``.
    """

    width: int = 640
    height: int = 480
    focal_px: float = 600.0
    baseline_m: float = 0.12
    cx: float | None = None
    cy: float | None = None

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ConfigError(f"{name} must be an integer >= 1 pixel, got {value!r}")
            object.__setattr__(self, name, int(value))
        check_range("focal_px", self.focal_px, low=0.0, low_inclusive=False)
        check_range("baseline_m", self.baseline_m, low=0.0, low_inclusive=False)
        if self.cx is None:
            object.__setattr__(self, "cx", (self.width - 1) / 2.0)
        if self.cy is None:
            object.__setattr__(self, "cy", (self.height - 1) / 2.0)
        check_range("cx", self.cx)
        check_range("cy", self.cy)

    @property
    def horizontal_fov(self) -> float:
        """Horizontal field of view in radians."""
        return 2.0 * float(np.arctan(self.width / (2.0 * self.focal_px)))

    @property
    def vertical_fov(self) -> float:
        """Vertical field of view in radians."""
        return 2.0 * float(np.arctan(self.height / (2.0 * self.focal_px)))

    def _check_view(self, view: str) -> float:
        if view not in _VIEW_OFFSET:
            raise ConfigError(f"view must be one of {sorted(_VIEW_OFFSET)}, got {view!r}")
        return _VIEW_OFFSET[view] * self.baseline_m

    def pixel_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Pixel-centre coordinates ``(u, v)``, each of shape ``(height, width)``."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        return u, v

    def depth_from_disparity(self, disparity):
        """Depth ``Z = f b / d`` in metres (NaN where ``d <= 0`` or not finite)."""
        xp = array_namespace(disparity)
        d = xp.asarray(disparity)
        valid = xp.isfinite(d) & (d > 0)
        return xp.where(valid, self.focal_px * self.baseline_m / xp.where(valid, d, 1.0), xp.nan)

    def disparity_from_depth(self, depth):
        """Disparity ``d = f b / Z`` in pixels (NaN where ``Z <= 0`` or not finite)."""
        return self.depth_from_disparity(depth)  # the relation is its own inverse

    def points_from_disparity(self, u, v, disparity):
        """Egocentric points ``(X, Y, Z)`` of left-image pixels with a disparity (eq. 4.4).

        Parameters
        ----------
        u, v : array_like
            Left-image pixel coordinates.
        disparity : array_like
            Disparity in pixels (Middlebury convention), > 0 where valid.

        Returns
        -------
        X, Y, Z : arrays
            Metres; NaN where the disparity is invalid.
        """
        z = self.depth_from_disparity(disparity)
        return self.points_from_depth(u, v, z, view="left")

    def points_from_depth(self, u, v, depth, view: View = "left"):
        """Egocentric points of pixels ``(u, v)`` of ``view`` whose depth (Z, metres) is known."""
        offset = self._check_view(view)
        xp = array_namespace(u, v, depth)
        u, v, z = xp.asarray(u), xp.asarray(v), xp.asarray(depth)
        x = offset - (u - self.cx) * z / self.focal_px
        y = -(v - self.cy) * z / self.focal_px
        return x, y, z

    def spherical_from_depth(self, depth, view: View = "left"):
        """``(rho, theta, phi)`` of every pixel of a depth map of shape ``(height, width)``.

        Raises
        ------
        ConfigError
            If the depth map's shape is not ``(height, width)``.
        """
        depth = self._check_image("depth", depth)
        u, v = self.pixel_grid()
        return cartesian_to_spherical(*self.points_from_depth(u, v, depth, view=view))

    def project(self, x, y, z, view: View = "left"):
        """Pixel coordinates ``(u, v)`` of egocentric points in ``view`` (NaN behind it)."""
        offset = self._check_view(view)
        xp = array_namespace(x, y, z)
        x, y, z = xp.asarray(x), xp.asarray(y), xp.asarray(z)
        in_front = z > 0
        safe_z = xp.where(in_front, z, 1.0)
        u = xp.where(in_front, self.cx - self.focal_px * (x - offset) / safe_z, xp.nan)
        v = xp.where(in_front, self.cy - self.focal_px * y / safe_z, xp.nan)
        return u, v

    def ray_directions(self, view: View = "left") -> np.ndarray:
        """Unit ray direction (egocentric) of every pixel centre, shape ``(height, width, 3)``."""
        self._check_view(view)
        u, v = self.pixel_grid()
        rays = np.stack(
            [-(u - self.cx) / self.focal_px, -(v - self.cy) / self.focal_px, np.ones_like(u)],
            axis=-1,
        )
        return rays / np.linalg.norm(rays, axis=-1, keepdims=True)

    def optical_centre(self, view: View = "left") -> np.ndarray:
        """Egocentric position of the view's optical centre (metres)."""
        return np.array([self._check_view(view), 0.0, 0.0])

    def _check_image(self, field: str, image):
        xp = array_namespace(image)
        image = xp.asarray(image)
        if image.shape[:2] != (self.height, self.width):
            raise ConfigError(
                f"{field} must have shape ({self.height}, {self.width}) for this camera, "
                f"got {tuple(image.shape)}"
            )
        return image
