"""Display geometry, luminance calibration and frame timing (thesis sec. 3.2.2, methods).

A :class:`Display` is a flat screen viewed from a point on the perpendicular through its centre
(the chin rest of sec. 3.2.2). Visual angles are exact (``atan``), not the small-angle
``size / distance``: at the thesis's 36 cm viewing distance the small-angle formula is 1.5 %
off at 12 deg of eccentricity and the thesis screen subtends 58.9 deg, not 64.7 deg.

Screen coordinates: ``x`` to the right and ``y`` up, in cm from the screen centre; pixel
``(column, row)`` has its centre at ``x = (column + 0.5 - width_px / 2) * pixel_width`` and
``y = (height_px / 2 - row - 0.5) * pixel_height`` (rows count downwards as in an image).
A viewing direction is the unit vector ``(x, y, distance) / |(x, y, distance)|``.

*Visual-angle positions* ``(x_deg, y_deg)`` name a screen point by its horizontal and vertical
angular offsets measured along the meridians through fixation: the point at
``(distance tan(x_deg), distance tan(y_deg))`` cm. Along either meridian they are exact
eccentricities; off the meridians they are the usual "flat-corrected" degrees.

Examples
--------
>>> crt = Display.preset("thesis-crt")
>>> round(crt.pixels_per_degree(), 3), round(crt.size_deg[0], 2)
(15.832, 58.88)
>>> schedule = frame_schedule(crt, 31.25)
>>> schedule.refreshes_per_frame, schedule.exact
(4, True)
>>> frame_schedule(crt.replace(refresh_hz=60.0), 31.25).achieved_fps
30.0
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from impep.models.errors import ConfigError, check_range

__all__ = [
    "LuminanceCalibration",
    "Display",
    "FrameSchedule",
    "frame_schedule",
    "DISPLAY_PRESETS",
]


@dataclass(frozen=True)
class LuminanceCalibration:
    """Grey level <-> luminance table of a display (a photometer's gamma measurement).

    Parameters
    ----------
    grey_levels : tuple of float
        Measured grey levels, strictly increasing, within ``[0, max_level]``.
    luminance_cd_m2 : tuple of float
        Luminance measured at each level, cd/m^2, strictly increasing.
    max_level : int
        Highest grey level of the frame buffer (255 for 8 bits).

    Notes
    -----
    Between measured levels the table is interpolated linearly in both directions, so a
    table measured at every level is used as it is; a coarse table (e.g. 17 levels) should be
    built with :meth:`power_law` from a fitted gamma instead.

    Examples
    --------
    >>> cal = LuminanceCalibration.power_law(gamma=2.0, black_cd_m2=0.0, white_cd_m2=100.0)
    >>> cal.to_luminance([0, 255]).tolist(), round(float(cal.to_grey(25.0)), 2)
    ([0.0, 100.0], 127.5)
    """

    grey_levels: tuple[float, ...]
    luminance_cd_m2: tuple[float, ...]
    max_level: int = 255

    def __post_init__(self) -> None:
        levels = np.asarray(self.grey_levels, dtype=float)
        lum = np.asarray(self.luminance_cd_m2, dtype=float)
        check_range("max_level", self.max_level, low=1)
        if levels.ndim != 1 or levels.size < 2 or levels.shape != lum.shape:
            raise ConfigError("grey_levels and luminance_cd_m2 must be two equally long "
                              f"sequences of >= 2 values, got {levels.shape} and {lum.shape}")
        if not (np.all(np.isfinite(levels)) and np.all(np.isfinite(lum))):
            raise ConfigError("grey_levels and luminance_cd_m2 must be finite")
        if np.any(np.diff(levels) <= 0) or levels[0] < 0 or levels[-1] > self.max_level:
            raise ConfigError(f"grey_levels must increase strictly within [0, {self.max_level}]")
        if np.any(np.diff(lum) <= 0) or lum[0] < 0:
            raise ConfigError("luminance_cd_m2 must be >= 0 and increase strictly with the grey "
                              "level (re-measure or smooth the table)")
        object.__setattr__(self, "grey_levels", tuple(float(v) for v in levels))
        object.__setattr__(self, "luminance_cd_m2", tuple(float(v) for v in lum))

    @classmethod
    def power_law(cls, gamma: float = 2.2, black_cd_m2: float = 0.0,
                  white_cd_m2: float = 100.0, max_level: int = 255) -> LuminanceCalibration:
        """The table of ``L = black + (white - black) (level / max_level) ** gamma``.

        Parameters
        ----------
        gamma : float
            Display gamma (> 0).
        black_cd_m2, white_cd_m2 : float
            Luminance at level 0 and at ``max_level``, cd/m^2.
        max_level : int
            Highest grey level.
        """
        check_range("gamma", gamma, low=0, low_inclusive=False)
        check_range("black_cd_m2", black_cd_m2, low=0)
        check_range("white_cd_m2", white_cd_m2, low=black_cd_m2, low_inclusive=False)
        levels = np.arange(int(max_level) + 1, dtype=float)
        lum = black_cd_m2 + (white_cd_m2 - black_cd_m2) * (levels / max_level) ** gamma
        return cls(tuple(levels), tuple(lum), int(max_level))

    @property
    def range_cd_m2(self) -> tuple[float, float]:
        """Darkest and brightest displayable luminance, cd/m^2."""
        return self.luminance_cd_m2[0], self.luminance_cd_m2[-1]

    def to_luminance(self, grey) -> np.ndarray:
        """Luminance (cd/m^2) shown at grey level(s) ``grey``."""
        return np.interp(np.asarray(grey, dtype=float), self.grey_levels, self.luminance_cd_m2)

    def to_grey(self, luminance_cd_m2) -> np.ndarray:
        """Continuous grey level that shows ``luminance_cd_m2`` (round it for a frame buffer).

        Raises
        ------
        ConfigError
            If a luminance is outside the displayable range.
        """
        lum = np.asarray(luminance_cd_m2, dtype=float)
        low, high = self.range_cd_m2
        if lum.size and (np.nanmin(lum) < low - 1e-9 or np.nanmax(lum) > high + 1e-9):
            raise ConfigError(f"luminance must be within the display's range [{low:g}, "
                              f"{high:g}] cd/m^2, got [{np.nanmin(lum):g}, {np.nanmax(lum):g}]")
        return np.interp(lum, self.luminance_cd_m2, self.grey_levels)


@dataclass(frozen=True)
class Display:
    """A flat monitor and its viewing geometry.

    Parameters
    ----------
    width_px, height_px : int
        Resolution, pixels.
    width_cm, height_cm : float
        Size of the visible image, cm.
    distance_cm : float
        Eye-to-screen distance along the perpendicular through the screen centre, cm.
    refresh_hz : float
        Refresh rate, Hz.
    gamma : LuminanceCalibration or None
        Measured luminance table. None means uncalibrated: the display is then taken as
        linear from 0 to 100 cd/m^2 (nominal only; measure it before running subjects).
    name : str
        Label for reports.

    References
    ----------
    Thesis sec. 3.2.2 (22-inch monitor, 1024x768, 36 cm viewing distance).
    """

    width_px: int
    height_px: int
    width_cm: float
    height_cm: float
    distance_cm: float
    refresh_hz: float
    gamma: LuminanceCalibration | None = None
    name: str = ""

    def __post_init__(self) -> None:
        for field in ("width_px", "height_px"):
            value = getattr(self, field)
            if int(value) != value:
                raise ConfigError(f"{field} must be an integer, got {value!r}")
            check_range(field, value, low=1, high=100_000)
            object.__setattr__(self, field, int(value))
        for field in ("width_cm", "height_cm", "distance_cm", "refresh_hz"):
            check_range(field, getattr(self, field), low=0, low_inclusive=False)
            object.__setattr__(self, field, float(getattr(self, field)))
        if self.gamma is not None and not isinstance(self.gamma, LuminanceCalibration):
            raise ConfigError(f"gamma must be a LuminanceCalibration or None, got "
                              f"{type(self.gamma).__name__}")

    @classmethod
    def preset(cls, name: str) -> Display:
        """A named display: ``thesis-crt``, ``crt-62.5hz`` or ``lcd-60hz`` (see
        :data:`DISPLAY_PRESETS`).

        Raises
        ------
        ConfigError
            If the name is unknown.
        """
        try:
            return DISPLAY_PRESETS[name]
        except KeyError:
            raise ConfigError(f"unknown display preset {name!r}; available: "
                              f"{sorted(DISPLAY_PRESETS)}") from None

    def replace(self, **changes) -> Display:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    # --- geometry ------------------------------------------------------------------------

    @property
    def calibration(self) -> LuminanceCalibration:
        """The luminance table in use (the nominal linear one when ``gamma`` is None)."""
        return self.gamma if self.gamma is not None else _NOMINAL_LINEAR

    @property
    def pixel_size_cm(self) -> tuple[float, float]:
        """Width and height of one pixel, cm."""
        return self.width_cm / self.width_px, self.height_cm / self.height_px

    @property
    def size_deg(self) -> tuple[float, float]:
        """Full width and height of the screen as visual angles, deg (exact)."""
        return (2 * math.degrees(math.atan(self.width_cm / 2 / self.distance_cm)),
                2 * math.degrees(math.atan(self.height_cm / 2 / self.distance_cm)))

    @property
    def frame_period_s(self) -> float:
        """One refresh, seconds."""
        return 1.0 / self.refresh_hz

    def pixels_per_degree(self, eccentricity_deg: float = 0.0, axis: str = "horizontal"):
        """Exact local pixels per degree at an eccentricity along a meridian.

        A point at angle ``e`` from fixation along a meridian lies at ``D tan(e)`` cm, so one
        degree there spans ``D sec^2(e) pi / 180`` cm: more pixels per degree away from the
        centre (3.3 % more at 10 deg).

        Parameters
        ----------
        eccentricity_deg : float or array_like
            Angle from fixation along the meridian, deg (|e| < 90).
        axis : "horizontal" or "vertical"
            Which meridian (pixels need not be square).

        Returns
        -------
        float or ndarray
            Pixels per degree.
        """
        if axis not in ("horizontal", "vertical"):
            raise ConfigError(f"axis must be 'horizontal' or 'vertical', got {axis!r}")
        e = np.radians(np.asarray(eccentricity_deg, dtype=float))
        if np.any(np.abs(e) >= np.pi / 2):
            raise ConfigError(f"eccentricity_deg must be within ]-90, 90[, got "
                              f"{eccentricity_deg!r}")
        pixel = self.pixel_size_cm[0 if axis == "horizontal" else 1]
        result = self.distance_cm / np.cos(e) ** 2 * np.pi / 180 / pixel
        return float(result) if np.ndim(result) == 0 else result

    def min_period_deg(self) -> float:
        """The shortest grating period the display can draw, deg: two pixels at fixation.

        A period needs at least two pixels, one for the light and one for the dark half (the
        Nyquist limit of the pixel grid); a shorter one is drawn as aliased noise. A pixel
        subtends the most visual angle at the screen centre (:meth:`pixels_per_degree` grows
        as ``sec^2`` of the eccentricity), and the coarser of the two pixel axes counts, so
        this limit holds everywhere on the screen and for every bar orientation.

        Examples
        --------
        >>> round(Display.preset("thesis-crt").min_period_deg(), 4)
        0.1263
        """
        coarsest = min(self.pixels_per_degree(0.0, "horizontal"),
                       self.pixels_per_degree(0.0, "vertical"))
        return 2.0 / coarsest

    def pixel_centres_cm(self, columns, rows) -> tuple[np.ndarray, np.ndarray]:
        """Screen position (x right, y up, cm from the centre) of pixel centres.

        Parameters
        ----------
        columns, rows : array_like
            Pixel indices (or fractional pixel coordinates); broadcast together.
        """
        width, height = self.pixel_size_cm
        columns, rows = np.asarray(columns, dtype=float), np.asarray(rows, dtype=float)
        return ((columns + 0.5 - self.width_px / 2) * width,
                (self.height_px / 2 - rows - 0.5) * height)

    def deg_to_px(self, x_deg, y_deg) -> tuple[np.ndarray, np.ndarray]:
        """Fractional ``(column, row)`` of the point at visual-angle position ``(x_deg, y_deg)``.

        Examples
        --------
        >>> crt = Display.preset("thesis-crt")
        >>> [round(float(v), 3) for v in crt.deg_to_px(0.0, 0.0)]
        [511.5, 383.5]
        """
        x_cm = self.distance_cm * np.tan(np.radians(np.asarray(x_deg, dtype=float)))
        y_cm = self.distance_cm * np.tan(np.radians(np.asarray(y_deg, dtype=float)))
        width, height = self.pixel_size_cm
        return x_cm / width + self.width_px / 2 - 0.5, self.height_px / 2 - 0.5 - y_cm / height

    def px_to_deg(self, columns, rows) -> tuple[np.ndarray, np.ndarray]:
        """Visual-angle position ``(x_deg, y_deg)`` of pixel coordinates (inverse of
        :meth:`deg_to_px`)."""
        x_cm, y_cm = self.pixel_centres_cm(columns, rows)
        return (np.degrees(np.arctan2(x_cm, self.distance_cm)),
                np.degrees(np.arctan2(y_cm, self.distance_cm)))

    def directions(self, columns, rows) -> np.ndarray:
        """Unit viewing vectors ``(x right, y up, z into the screen)`` of pixel centres,
        shape ``broadcast(columns, rows).shape + (3,)``."""
        x_cm, y_cm = self.pixel_centres_cm(columns, rows)
        x_cm, y_cm = np.broadcast_arrays(x_cm, y_cm)
        vectors = np.stack([x_cm, y_cm, np.full_like(x_cm, self.distance_cm)], axis=-1)
        return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)

    def direction_of(self, x_deg: float, y_deg: float) -> np.ndarray:
        """Unit viewing vector of the visual-angle position ``(x_deg, y_deg)``."""
        vector = np.array([math.tan(math.radians(x_deg)), math.tan(math.radians(y_deg)), 1.0])
        return vector / np.linalg.norm(vector)

    def angular_distance_deg(self, columns, rows, x_deg: float, y_deg: float) -> np.ndarray:
        """Exact visual angle between pixel centres and the point ``(x_deg, y_deg)``, deg."""
        return _angle_deg(self.directions(columns, rows), self.direction_of(x_deg, y_deg))

    def tangent_coordinates_deg(self, columns, rows, x_deg: float, y_deg: float):
        """Local visual-angle coordinates of pixels around the direction of ``(x_deg, y_deg)``.

        The gnomonic projection onto the plane tangent to the unit sphere at that direction,
        scaled to degrees, with axes "right" and "up" (the screen's up direction projected on
        the tangent plane). Its scale is exactly one degree per degree at the centre (0.05 %
        off at 1.3 deg away), and it maps straight lines on the screen to straight lines, so
        gratings drawn in it have straight bars and the exact local period and orientation.

        Returns
        -------
        p_deg, q_deg : ndarray
            Rightward and upward coordinates, deg.
        distance_deg : ndarray
            Exact angular distance from the centre direction, deg.
        """
        d = self.directions(columns, rows)
        c = self.direction_of(x_deg, y_deg)
        up = np.array([0.0, 1.0, 0.0]) - c[1] * c
        up /= np.linalg.norm(up)
        right = np.cross(up, c)
        if right[0] < 0:
            right = -right
        along = d @ c
        return (np.degrees((d @ right) / along), np.degrees((d @ up) / along),
                _angle_deg(d, c))

    # --- luminance -----------------------------------------------------------------------

    def luminance_to_grey(self, luminance_cd_m2, dtype=np.uint8) -> np.ndarray:
        """Frame-buffer grey levels that show the given luminance (nearest level).

        Parameters
        ----------
        luminance_cd_m2 : array_like
            Luminance, cd/m^2, within the calibration's range.
        dtype : numpy dtype
            Integer type of the result (``uint8`` for 8-bit, ``uint16`` for deeper buffers).

        Raises
        ------
        ConfigError
            If a luminance is outside the display's range.
        """
        grey = np.rint(self.calibration.to_grey(luminance_cd_m2))
        return grey.astype(dtype)


def _angle_deg(vectors: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Angle between unit vectors and a unit centre, deg (atan2 form: accurate near 0)."""
    cross = np.linalg.norm(np.cross(vectors, centre), axis=-1)
    return np.degrees(np.arctan2(cross, vectors @ centre))


_NOMINAL_LINEAR = LuminanceCalibration((0.0, 255.0), (0.0, 100.0), 255)

# A 22-inch CRT (Mitsubishi) has a 20-inch viewable diagonal: 40.64 x 30.48 cm at 4:3. The
# thesis gives no refresh rate; 31.25 frames/s shows exactly on 62.5 or 125 Hz, and a CRT at
# 1024x768 runs at 125 Hz, so that is the preset. Nominal CRT gamma 2.2 from 0.1 to 100 cd/m^2
# (measure yours and pass the table).
DISPLAY_PRESETS: Mapping[str, Display] = MappingProxyType({
    "thesis-crt": Display(1024, 768, 40.64, 30.48, 36.0, 125.0,
                          LuminanceCalibration.power_law(2.2, 0.1, 100.0), "thesis-crt"),
    "crt-62.5hz": Display(1024, 768, 40.64, 30.48, 36.0, 62.5,
                          LuminanceCalibration.power_law(2.2, 0.1, 100.0), "crt-62.5hz"),
    "lcd-60hz": Display(1920, 1080, 53.1, 29.9, 57.0, 60.0,
                        LuminanceCalibration.power_law(2.2, 0.2, 250.0), "lcd-60hz"),
})
"""Named displays. ``thesis-crt``: the 22-inch CRT of sec. 3.2.2 (1024x768, viewable
40.64 x 30.48 cm, 36 cm away, 125 Hz, nominal gamma 2.2); ``crt-62.5hz``: the same at 62.5 Hz;
``lcd-60hz``: a common 24-inch LCD at 57 cm, on which 31.25 frames/s cannot be exact."""


@dataclass(frozen=True)
class FrameSchedule:
    """How a stimulus frame rate maps onto a display's refreshes.

    Parameters
    ----------
    requested_fps : float
        Stimulus frames per second the protocol asks for.
    refresh_hz : float
        The display's refresh rate.
    refreshes_per_frame : int
        Refreshes each stimulus frame is held (the nearest whole number, at least 1).
    """

    requested_fps: float
    refresh_hz: float
    refreshes_per_frame: int

    @property
    def achieved_fps(self) -> float:
        """Frames per second actually shown."""
        return self.refresh_hz / self.refreshes_per_frame

    @property
    def frame_duration_s(self) -> float:
        """Duration of each shown frame, seconds."""
        return self.refreshes_per_frame / self.refresh_hz

    @property
    def frame_error_s(self) -> float:
        """Shown minus requested frame duration, seconds (positive: frames last too long)."""
        return self.frame_duration_s - 1.0 / self.requested_fps

    @property
    def exact(self) -> bool:
        """True when the refresh rate is a whole multiple of the frame rate (to 1e-9)."""
        return abs(self.frame_error_s) * self.requested_fps <= 1e-9

    def drift_s(self, n_frames: int) -> float:
        """Timing error accumulated after ``n_frames`` frames, seconds."""
        return n_frames * self.frame_error_s

    def onset_times(self, n_frames: int) -> np.ndarray:
        """Onset time of each of ``n_frames`` frames on the display, seconds."""
        return np.arange(int(n_frames)) * self.frame_duration_s

    def describe(self) -> str:
        """One line for logs and CLI output."""
        text = (f"{self.requested_fps:g} frames/s on {self.refresh_hz:g} Hz: each frame held "
                f"{self.refreshes_per_frame} refreshes")
        if self.exact:
            return text + " (exact)"
        return (text + f", achieved {self.achieved_fps:.6g} frames/s, "
                f"{self.frame_error_s * 1e3:+.4g} ms per frame")


def frame_schedule(display: Display, fps: float, *, exact: bool = False) -> FrameSchedule:
    """The number of refreshes each stimulus frame is held, and the timing error.

    Parameters
    ----------
    display : Display
        The monitor.
    fps : float
        Stimulus frame rate, frames/s (31.25 in the thesis, sec. 3.2.2).
    exact : bool
        Refuse (``ConfigError``) unless the display shows ``fps`` exactly, as a protocol that
        requires exact timing asks.

    Returns
    -------
    FrameSchedule
        With the achieved rate and per-frame error when the rate is not exact.

    Raises
    ------
    ConfigError
        If ``fps`` is not positive, or ``exact`` is set and the refresh rate is not a whole
        multiple of ``fps``.

    Examples
    --------
    >>> lcd = Display.preset("lcd-60hz")
    >>> s = frame_schedule(lcd, 31.25)
    >>> s.refreshes_per_frame, s.exact, round(s.frame_error_s * 1e3, 4)
    (2, False, 1.3333)
    """
    check_range("fps", fps, low=0, low_inclusive=False)
    ratio = display.refresh_hz / fps
    schedule = FrameSchedule(float(fps), display.refresh_hz, max(1, round(ratio)))
    if exact and not schedule.exact:
        multiples = ", ".join(f"{fps * k:g}" for k in range(1, 5))
        raise ConfigError(f"{fps:g} frames/s cannot be shown exactly at refresh_hz "
                          f"{display.refresh_hz:g}: it needs a whole multiple ({multiples}, "
                          f"... Hz); {schedule.describe()}")
    return schedule
