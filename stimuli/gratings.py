"""Aperture-grating arrays (Alais et al. 1998) and plaids: the visual stimuli of thesis ch. 3.

Both are pure functions of a :class:`~impep.stimuli.display.Display` and a frozen parameter object,
returning a :class:`GratingFrames`: a lazy, deterministic movie (a frame function of the frame
index or of time, and a generator), in luminance (cd/m^2, float32) or in frame-buffer grey
levels through the display's calibration.

Geometry (exact visual angle, see :mod:`impep.stimuli.display`):

* aperture ``(row, column)`` of the ``n_rows x n_cols`` array is centred at the visual-angle
  position ``((column - (n_cols - 1) / 2) s, ((n_rows - 1) / 2 - row) s)`` with ``s`` the
  spacing (6.5 deg), so the 4x4 array has centres at +-3.25 and +-9.75 deg along each meridian
  and the fixation point falls between the four central apertures;
* an aperture is the set of screen points within *exactly* half its diameter (1.3 deg) of visual
  angle from its centre direction (a cone, i.e. a slightly elliptical disc on the flat screen);
* inside an aperture the grating is drawn in the local tangent-plane coordinates of
  :meth:`Display.tangent_coordinates_deg`, so its period (1.1 deg) and orientation are exact at
  the aperture, with phase continuous across the array as if one surface lay behind it;
* edges (bars, apertures, fixation point) are anti-aliased by pixel-area averaging, so a
  grating drifting by a fraction of a pixel per frame moves smoothly.

Motion: ``angles_deg`` are the drift directions of the two gratings (the normals to their bars)
counter-clockwise from the global direction; each drifts along its normal at
``speed cos(angle)``, so that the intersection of constraints of the pair is the global motion
(left, right, up, down) at ``speed`` (2 deg/s). Grating 0 is on apertures with ``row + column``
even, grating 1 on the others: the alternate diagonals of sec. 3.2.2. At +-90 deg the component
speed is zero (bars parallel to the global axis): that condition carries no motion.

Examples
--------
>>> from impep.stimuli.display import Display
>>> params = ApertureArrayParams(angles_deg=(-45, 45), fixation_diameter_deg=0.0)
>>> movie = aperture_array(Display.preset("thesis-crt"), params)
>>> movie.n_frames, movie.cycle_frames, movie.frame(0).shape
(938, 31, (768, 1024))
>>> f = movie.frame(0)
>>> round(float(f.max()), 2), round(float(f.min()), 2), bool((movie.frame(31) == f).all())
(8.58, 5.85, True)
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from impep.models.errors import ConfigError, check_range
from impep.stimuli.display import Display

__all__ = [
    "DIRECTIONS_DEG",
    "ORIENTATION_CONDITIONS",
    "GratingComponent",
    "ApertureArrayParams",
    "PlaidParams",
    "GratingFrames",
    "aperture_array",
    "check_displayable",
    "plaid",
    "michelson_contrast",
    "visual_preset",
    "visual_preset_names",
]

DIRECTIONS_DEG: dict[str, float] = {"right": 0.0, "up": 90.0, "left": 180.0, "down": 270.0}
"""Global motion directions, deg counter-clockwise from rightward on the screen."""

ORIENTATION_CONDITIONS: dict[str, tuple[float, float]] = {
    "symmetric-0": (0.0, 0.0),
    "symmetric-23": (-23.0, 23.0),
    "symmetric-45": (-45.0, 45.0),
    "symmetric-68": (-68.0, 68.0),
    "symmetric-90": (-90.0, 90.0),
    "asymmetric-23-45": (-23.0, 45.0),
    "asymmetric-68-45": (-68.0, -45.0),
    "asymmetric-45-23": (-45.0, -23.0),
}
"""The 8 orientation conditions of Exps 1-2 (sec. 3.2.1): drift directions of the two gratings
relative to the global direction, deg (symmetric +-0/23/45/68/90; asymmetric -23/+45,
-68/-45, -45/-23)."""


def michelson_contrast(high_cd_m2: float, low_cd_m2: float) -> float:
    """``(Lmax - Lmin) / (Lmax + Lmin)``; 0.189 for the thesis's 8.58 and 5.85 cd/m^2.

    Examples
    --------
    >>> round(michelson_contrast(8.58, 5.85), 4)
    0.1892
    """
    return (high_cd_m2 - low_cd_m2) / (high_cd_m2 + low_cd_m2)


@dataclass(frozen=True)
class GratingComponent:
    """One drifting grating.

    Parameters
    ----------
    direction_deg : float
        Drift direction (normal to the bars), deg counter-clockwise from rightward.
    speed_deg_s : float
        Drift speed along that normal, deg/s (may be 0).
    period_deg : float
        Spatial period, deg of visual angle.
    """

    direction_deg: float
    speed_deg_s: float
    period_deg: float

    @property
    def orientation_deg(self) -> float:
        """Orientation of the bars, deg in ``[0, 180)``, perpendicular to ``direction_deg``
        (90 = vertical bars, which drift sideways)."""
        return (self.direction_deg + 90.0) % 180.0


def _check_common(params) -> None:
    check_range("speed_deg_s", params.speed_deg_s, low=0)
    check_range("period_deg", params.period_deg, low=0, low_inclusive=False)
    check_range("aperture_diameter_deg", params.aperture_diameter_deg, low=0,
                low_inclusive=False, high=90)
    # an aperture narrower than one period shows part of a bar, not a grating whose motion
    # can be judged (thesis: 2.6 deg apertures, 1.1 deg period; the plaid region is 5 deg)
    if params.aperture_diameter_deg < params.period_deg:
        raise ConfigError(f"aperture_diameter_deg must be >= period_deg ({params.period_deg:g}"
                          f" deg): an aperture must show at least one whole period, got "
                          f"{params.aperture_diameter_deg:g}")
    check_range("low_cd_m2", params.low_cd_m2, low=0)
    check_range("high_cd_m2", params.high_cd_m2, low=params.low_cd_m2, low_inclusive=False)
    if params.background_cd_m2 is not None:
        check_range("background_cd_m2", params.background_cd_m2, low=0)
    if params.fixation_cd_m2 is not None:
        check_range("fixation_cd_m2", params.fixation_cd_m2, low=0)
    check_range("fixation_diameter_deg", params.fixation_diameter_deg, low=0)
    check_range("fps", params.fps, low=0, low_inclusive=False)
    check_range("duration_s", params.duration_s, low=0, low_inclusive=False)
    if params.cycle_frames is not None:
        check_range("cycle_frames", params.cycle_frames, low=1)
        if int(params.cycle_frames) != params.cycle_frames:
            raise ConfigError(f"cycle_frames must be an integer or None, got "
                              f"{params.cycle_frames!r}")
    if params.direction not in DIRECTIONS_DEG:
        raise ConfigError(f"direction must be one of {sorted(DIRECTIONS_DEG)}, got "
                          f"{params.direction!r}")
    if params.waveform not in ("square", "sine"):
        raise ConfigError(f"waveform must be 'square' or 'sine', got {params.waveform!r}")
    angles = tuple(params.angles_deg)
    if len(angles) != 2:
        raise ConfigError(f"angles_deg must hold two angles, got {params.angles_deg!r}")
    for angle in angles:
        check_range("angles_deg", angle, low=-90, high=90)
    object.__setattr__(params, "angles_deg", tuple(float(a) for a in angles))


@dataclass(frozen=True)
class ApertureArrayParams:
    """Parameters of the Alais et al. (1998) multi-aperture stimulus (thesis sec. 3.2.2).

    Parameters
    ----------
    angles_deg : (float, float)
        Drift directions of grating 0 (``row + column`` even) and grating 1, deg
        counter-clockwise from the global direction, each in [-90, 90]; see
        :data:`ORIENTATION_CONDITIONS`.
    direction : {"left", "right", "up", "down"}
        Global (coherent) motion direction.
    speed_deg_s : float
        Global speed, deg/s (2 in the thesis).
    period_deg : float
        Grating period, deg (1.1).
    aperture_diameter_deg : float
        Aperture diameter, deg (2.6).
    spacing_deg : float
        Distance between neighbouring aperture centres along a meridian, deg (6.5).
    n_rows, n_cols : int
        Array size (4 x 4).
    high_cd_m2, low_cd_m2 : float
        Luminance of the light and dark bars, cd/m^2 (8.58 and 5.85: Michelson 0.189).
    background_cd_m2 : float or None
        Luminance between the apertures; None = the gratings' mean (7.215 cd/m^2).
    fixation_diameter_deg : float
        Diameter of the central fixation point, deg (0 = none).
    fixation_cd_m2 : float or None
        Its luminance; None = the darkest the display shows.
    fps : float
        Stimulus frame rate, frames/s (31.25).
    cycle_frames : int or None
        Length of the frame cycle that loops (31 in the thesis); None = continuous drift.
    duration_s : float
        Presentation time, s (30).
    waveform : {"square", "sine"}
        Luminance profile of the gratings (square in the thesis).

    Examples
    --------
    >>> p = ApertureArrayParams(angles_deg=(-23, 45), direction="up")
    >>> [(round(c.direction_deg), round(c.speed_deg_s, 4)) for c in p.components()]
    [(67, 1.841), (135, 1.4142)]
    """

    angles_deg: tuple[float, float] = (-45.0, 45.0)
    direction: str = "right"
    speed_deg_s: float = 2.0
    period_deg: float = 1.1
    aperture_diameter_deg: float = 2.6
    spacing_deg: float = 6.5
    n_rows: int = 4
    n_cols: int = 4
    high_cd_m2: float = 8.58
    low_cd_m2: float = 5.85
    background_cd_m2: float | None = None
    fixation_diameter_deg: float = 0.2
    fixation_cd_m2: float | None = None
    fps: float = 31.25
    cycle_frames: int | None = 31
    duration_s: float = 30.0
    waveform: str = "square"

    def __post_init__(self) -> None:
        _check_common(self)
        for name in ("n_rows", "n_cols"):
            value = getattr(self, name)
            check_range(name, value, low=1, high=64)
            if int(value) != value:
                raise ConfigError(f"{name} must be an integer, got {value!r}")
        check_range("spacing_deg", self.spacing_deg, low=self.aperture_diameter_deg,
                    low_inclusive=False)

    def replace(self, **changes) -> ApertureArrayParams:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def components(self) -> tuple[GratingComponent, GratingComponent]:
        """The two gratings: drift direction, component speed ``speed cos(angle)``, period."""
        return _components(self)

    def aperture_centres_deg(self) -> np.ndarray:
        """Visual-angle positions ``(x_deg, y_deg)`` of the aperture centres, shape
        ``(n_rows, n_cols, 2)``, row 0 at the top."""
        cols = (np.arange(self.n_cols) - (self.n_cols - 1) / 2) * self.spacing_deg
        rows = ((self.n_rows - 1) / 2 - np.arange(self.n_rows)) * self.spacing_deg
        x, y = np.meshgrid(cols, rows)
        return np.stack([x, y], axis=-1)

    def grating_of(self, row: int, col: int) -> int:
        """Which grating (0 or 1) aperture ``(row, col)`` shows: alternate diagonals."""
        return (row + col) % 2


@dataclass(frozen=True)
class PlaidParams:
    """Parameters of the plaid of Exp. 3 (sec. 3.2.1): two gratings overlapping in one aperture.

    The two square-wave components add: ``L = mean + a (s_0 + s_1)`` with ``a = (high - low) / 4``
    and ``s_k = +-1``, so where two light bars cross the luminance is ``high_cd_m2``, where two
    dark bars cross ``low_cd_m2``, elsewhere the mean. The thesis gives only the 5 deg central
    report region; it is the default aperture (make the aperture larger to surround it).

    Parameters
    ----------
    angles_deg : (float, float)
        Drift directions of the components relative to the global direction, deg (+-45 by
        default: components 90 deg apart).
    direction, speed_deg_s, period_deg, high_cd_m2, low_cd_m2, background_cd_m2,
    fixation_diameter_deg, fixation_cd_m2, fps, cycle_frames, duration_s, waveform
        As in :class:`ApertureArrayParams` (here ``cycle_frames`` defaults to None: continuous).
    aperture_diameter_deg : float
        Diameter of the single central aperture, deg (5).
    """

    angles_deg: tuple[float, float] = (-45.0, 45.0)
    direction: str = "right"
    speed_deg_s: float = 2.0
    period_deg: float = 1.1
    aperture_diameter_deg: float = 5.0
    high_cd_m2: float = 8.58
    low_cd_m2: float = 5.85
    background_cd_m2: float | None = None
    fixation_diameter_deg: float = 0.2
    fixation_cd_m2: float | None = None
    fps: float = 31.25
    cycle_frames: int | None = None
    duration_s: float = 30.0
    waveform: str = "square"

    def __post_init__(self) -> None:
        _check_common(self)

    def replace(self, **changes) -> PlaidParams:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def components(self) -> tuple[GratingComponent, GratingComponent]:
        """The two components: drift direction, speed ``speed cos(angle)``, period."""
        return _components(self)


def _components(params) -> tuple[GratingComponent, GratingComponent]:
    base = DIRECTIONS_DEG[params.direction]
    return tuple(
        GratingComponent((base + angle) % 360.0, _component_speed(params.speed_deg_s, angle),
                         params.period_deg)
        for angle in params.angles_deg)


def _component_speed(speed_deg_s: float, angle_deg: float) -> float:
    """``speed cos(angle)``, exactly 0 at +-90 deg (where ``cos`` rounds to 6e-17)."""
    return 0.0 if abs(angle_deg) == 90.0 else speed_deg_s * math.cos(math.radians(angle_deg))


@dataclass(frozen=True, eq=False)
class _Patch:
    """Precomputed geometry of one aperture: pixel box, local coordinates and coverage."""

    rows: slice
    cols: slice
    p_deg: np.ndarray
    q_deg: np.ndarray
    coverage: np.ndarray
    centre_deg: tuple[float, float]
    components: tuple[int, ...]
    pixel_deg: float


@dataclass(frozen=True, eq=False)
class GratingFrames:
    """A lazy, deterministic grating movie: frame ``k`` is a pure function of ``k``.

    Build it with :func:`aperture_array` or :func:`plaid`. Frame ``k`` starts at ``k / fps``
    s and shows the gratings as they are ``(k mod cycle_frames) / fps`` s after onset (or
    ``k / fps`` when there is no cycle). There are ``ceil(duration_s fps)`` frames (938 for
    30 s at 31.25 frames/s; the last is cut short by the end of the trial).

    Attributes
    ----------
    display : Display
    params : ApertureArrayParams or PlaidParams
    components : tuple of GratingComponent
    """

    display: Display
    params: ApertureArrayParams | PlaidParams
    components: tuple[GratingComponent, ...]
    _patches: tuple[_Patch, ...] = field(repr=False)
    _amplitudes: tuple[float, ...] = field(repr=False)
    _mean_cd_m2: float = field(repr=False)
    _background_cd_m2: float = field(repr=False)
    _fixation: tuple[slice, slice, np.ndarray, float] | None = field(repr=False)

    @property
    def fps(self) -> float:
        """Stimulus frames per second."""
        return self.params.fps

    @property
    def n_frames(self) -> int:
        """Frames in the whole presentation, ``ceil(duration_s * fps)``."""
        return max(1, math.ceil(self.params.duration_s * self.params.fps - 1e-9))

    @property
    def cycle_frames(self) -> int | None:
        """Frames in the looping cycle (None: continuous drift)."""
        return None if self.params.cycle_frames is None else int(self.params.cycle_frames)

    @property
    def background_cd_m2(self) -> float:
        """Luminance outside the apertures, cd/m^2."""
        return self._background_cd_m2

    @property
    def loop_discontinuity_deg(self) -> tuple[float, ...]:
        """Extra displacement of each grating when the cycle restarts, deg along its normal
        (wrapped to half a period; 0 = seamless loop; empty when there is no cycle)."""
        if self.cycle_frames is None:
            return ()
        out = []
        for c in self.components:
            travelled = c.speed_deg_s * self.cycle_frames / self.fps
            wrapped = (travelled / c.period_deg + 0.5) % 1.0 - 0.5
            out.append(-wrapped * c.period_deg)
        return tuple(out)

    def __len__(self) -> int:
        return self.n_frames

    def time_of(self, k: int) -> float:
        """Onset of frame ``k``, seconds from stimulus onset."""
        return self._check_index(k) / self.fps

    def index_at(self, t: float) -> int:
        """Index of the frame on screen at time ``t`` (seconds, clipped to the trial)."""
        check_range("t", t, low=0)
        return min(self.n_frames - 1, int(math.floor(t * self.fps + 1e-9)))

    def stimulus_time(self, k: int) -> float:
        """How far the gratings have drifted in frame ``k``: its time within the cycle, s."""
        k = self._check_index(k)
        return (k % self.cycle_frames if self.cycle_frames else k) / self.fps

    def frame(self, k: int, kind: str = "luminance") -> np.ndarray:
        """Frame ``k`` as luminance (``kind="luminance"``: float32 cd/m^2, shape (H, W)) or
        as frame-buffer grey levels (``kind="grey"``: uint8 through the display calibration).

        Raises
        ------
        ConfigError
            If ``k`` is outside ``[0, n_frames)`` or ``kind`` is unknown.
        """
        t = self.stimulus_time(k)
        if kind == "luminance":
            return self._render(t, None)
        if kind == "grey":
            return self._render(t, self.display)
        raise ConfigError(f"kind must be 'luminance' or 'grey', got {kind!r}")

    def fixation_frame(self, kind: str = "luminance") -> np.ndarray:
        """The fixation/cue screen shown before the stimulus (Fig. 3.3): the background and
        the fixation point only, as luminance or grey levels (see :meth:`frame`)."""
        if kind not in ("luminance", "grey"):
            raise ConfigError(f"kind must be 'luminance' or 'grey', got {kind!r}")
        return self._render(0.0, None if kind == "luminance" else self.display, patches=())

    def at(self, t: float, kind: str = "luminance") -> np.ndarray:
        """The frame on screen at time ``t`` (seconds from stimulus onset)."""
        return self.frame(self.index_at(t), kind)

    def frames(self, kind: str = "luminance", start: int = 0,
               stop: int | None = None) -> Iterator[np.ndarray]:
        """Generate frames ``start .. stop - 1`` (all by default), one at a time."""
        stop = self.n_frames if stop is None else stop
        for k in range(start, stop):
            yield self.frame(k, kind)

    def __iter__(self) -> Iterator[np.ndarray]:
        return self.frames()

    def _check_index(self, k: int) -> int:
        if int(k) != k or not 0 <= k < self.n_frames:
            raise ConfigError(f"frame index must be an integer in [0, {self.n_frames - 1}], "
                              f"got {k!r}")
        return int(k)

    def _render(self, t: float, display: Display | None,
                patches: tuple[_Patch, ...] | None = None) -> np.ndarray:
        height, width = self.display.height_px, self.display.width_px
        if display is None:
            frame = np.full((height, width), self._background_cd_m2, dtype=np.float32)
        else:
            level = display.luminance_to_grey(self._background_cd_m2)
            frame = np.full((height, width), level, dtype=np.uint8)
        for patch in self._patches if patches is None else patches:
            lum = np.full(patch.p_deg.shape, self._mean_cd_m2)
            for index in patch.components:
                comp = self.components[index]
                lum += self._amplitudes[index] * _grating_profile(
                    patch, comp, t, self.params.waveform)
            lum = self._background_cd_m2 + patch.coverage * (lum - self._background_cd_m2)
            region = (patch.rows, patch.cols)
            frame[region] = lum if display is None else _blend_grey(display, lum)
        if self._fixation is not None:
            rows, cols, coverage, level = self._fixation
            current = frame[rows, cols].astype(float)
            if display is not None:
                current = display.calibration.to_luminance(current)
            lum = current + coverage * (level - current)
            frame[rows, cols] = lum if display is None else _blend_grey(display, lum)
        return frame


def _blend_grey(display: Display, luminance: np.ndarray) -> np.ndarray:
    return display.luminance_to_grey(luminance)


def _grating_profile(patch: _Patch, comp: GratingComponent, t: float,
                     waveform: str) -> np.ndarray:
    """Grating value in [-1, 1] at the patch's pixels at time ``t``."""
    w = math.radians(comp.direction_deg)
    cx, cy = patch.centre_deg
    s = (patch.p_deg * math.cos(w) + patch.q_deg * math.sin(w)
         + (cx * math.cos(w) + cy * math.sin(w)) - comp.speed_deg_s * t)
    u = s / comp.period_deg
    if waveform == "sine":
        return np.cos(2 * np.pi * u)
    half = 0.5 * patch.pixel_deg / comp.period_deg
    if half <= 0:
        return np.where((u % 1.0) < 0.5, 1.0, -1.0)
    # box-filtered square wave: the difference of its antiderivative min(f, 1 - f) over the
    # pixel footprint (exact area average of a 1-D square wave)
    return (_square_integral(u + half) - _square_integral(u - half)) / (2 * half)


def _square_integral(u: np.ndarray) -> np.ndarray:
    f = u % 1.0
    return np.minimum(f, 1.0 - f)


def _disc_patch(display: Display, centre_deg: tuple[float, float], diameter_deg: float,
                components: tuple[int, ...]) -> _Patch:
    """Geometry of a disc of ``diameter_deg`` visual angle around ``centre_deg``."""
    radius = diameter_deg / 2
    x, y = centre_deg
    col_c, row_c = display.deg_to_px(x, y)
    ecc = math.degrees(math.acos(float(display.direction_of(x, y)[2])))
    ppd = display.pixels_per_degree(min(ecc + radius, 89.0))
    ppd_v = display.pixels_per_degree(min(ecc + radius, 89.0), axis="vertical")
    half_w, half_h = radius * ppd + 2, radius * ppd_v + 2
    c0, c1 = int(math.floor(col_c - half_w)), int(math.ceil(col_c + half_w)) + 1
    r0, r1 = int(math.floor(row_c - half_h)), int(math.ceil(row_c + half_h)) + 1
    if c0 < 0 or r0 < 0 or c1 > display.width_px or r1 > display.height_px:
        raise ConfigError(
            f"an aperture of {diameter_deg:g} deg at ({x:g}, {y:g}) deg does not fit on the "
            f"display ({display.size_deg[0]:.3g} x {display.size_deg[1]:.3g} deg); use a "
            "larger display or viewing distance, or a smaller array")
    cols, rows = np.meshgrid(np.arange(c0, c1), np.arange(r0, r1))
    p, q, dist = display.tangent_coordinates_deg(cols, rows, x, y)
    local_ppd = display.pixels_per_degree(ecc)
    coverage = np.clip(0.5 + (radius - dist) * local_ppd, 0.0, 1.0)
    return _Patch(slice(r0, r1), slice(c0, c1), p, q, coverage, (float(x), float(y)),
                  components, 1.0 / local_ppd)


def check_displayable(display: Display, params: ApertureArrayParams | PlaidParams) -> None:
    """Refuse a grating the display cannot draw: a period shorter than two pixels.

    :func:`aperture_array` and :func:`plaid` call this; a protocol checker can call it to
    refuse such a stimulus when the protocol is loaded, before a session starts.

    Parameters
    ----------
    display : Display
    params : ApertureArrayParams or PlaidParams

    Raises
    ------
    ConfigError
        If ``params.period_deg`` is below :meth:`Display.min_period_deg` (0.126 deg on the
        thesis CRT: the period of 1.1 deg spans 17 pixels there).

    Examples
    --------
    >>> check_displayable(Display.preset("thesis-crt"), PlaidParams(period_deg=0.0001))
    Traceback (most recent call last):
    ...
    impep.models.errors.ConfigError: period_deg must be >= 0.1263 deg on display thesis-crt ...
    """
    limit = display.min_period_deg()
    if params.period_deg < limit:
        raise ConfigError(f"period_deg must be >= {limit:.4g} deg on display "
                          f"{display.name or 'of this size'} (two pixels at fixation, the "
                          f"Nyquist limit of its pixel grid), got {params.period_deg:g}")


def _resolve_display(display: Display | str) -> Display:
    if isinstance(display, str):
        return Display.preset(display)
    if not isinstance(display, Display):
        raise ConfigError(f"display must be a stimuli.display.Display or a preset name, got "
                          f"{type(display).__name__}")
    return display


def _assemble(display: Display, params, patches: list[_Patch], amplitudes: tuple[float, ...],
              ) -> GratingFrames:
    mean = (params.high_cd_m2 + params.low_cd_m2) / 2
    background = mean if params.background_cd_m2 is None else float(params.background_cd_m2)
    darkest, brightest = display.calibration.range_cd_m2
    fixation_level = darkest if params.fixation_cd_m2 is None else float(params.fixation_cd_m2)
    for name, value in (("high_cd_m2", params.high_cd_m2), ("low_cd_m2", params.low_cd_m2),
                        ("background_cd_m2", background), ("fixation_cd_m2", fixation_level)):
        if not darkest - 1e-9 <= value <= brightest + 1e-9:
            raise ConfigError(f"{name} must be within the display's range [{darkest:g}, "
                              f"{brightest:g}] cd/m^2, got {value:g}")
    fixation = None
    if params.fixation_diameter_deg > 0:
        dot = _disc_patch(display, (0.0, 0.0), params.fixation_diameter_deg, ())
        fixation = (dot.rows, dot.cols, dot.coverage, fixation_level)
    return GratingFrames(display, params, params.components(), tuple(patches), amplitudes,
                         mean, background, fixation)


def aperture_array(display: Display | str, params: ApertureArrayParams | None = None,
                   **overrides) -> GratingFrames:
    """The bistable multi-aperture grating stimulus of Alais et al. (1998), as in the thesis.

    Parameters
    ----------
    display : Display or str
        The monitor, or the name of a display preset (e.g. ``"thesis-crt"``).
    params : ApertureArrayParams or None
        Stimulus parameters (thesis defaults when None).
    **overrides
        Fields of :class:`ApertureArrayParams` to change, e.g. ``direction="up"``.

    Returns
    -------
    GratingFrames
        The lazy movie: ``frame(k)``, ``at(t)``, ``frames()``.

    Raises
    ------
    ConfigError
        On invalid parameters, luminances the display cannot show, a period shorter than two
        of its pixels (:func:`check_displayable`), or an array that does not fit on the
        display.

    References
    ----------
    Thesis sec. 3.2.1 (Exps 1-2, Fig. 3.1) and sec. 3.2.2 (methods: 16 apertures of 2.6 deg in
    a 4x4 array, 6.5 deg apart, square-wave gratings of period 1.1 deg, 8.58 / 5.85 cd/m^2,
    alternate diagonals, 31 frames at 31.25 frames/s for 30 s); D. Alais, M. J. van der
    Smagt, A. V. van den Berg and W. A. van de Grind, "Local and global factors affecting the
    coherent motion of gratings presented in multiple apertures", Vision Res. 38, 1998.
    """
    display = _resolve_display(display)
    params = params if params is not None else ApertureArrayParams()
    if overrides:
        params = params.replace(**overrides)
    check_displayable(display, params)
    centres = params.aperture_centres_deg()
    patches = [
        _disc_patch(display, tuple(centres[r, c]), params.aperture_diameter_deg,
                    (params.grating_of(r, c),))
        for r in range(params.n_rows) for c in range(params.n_cols)
    ]
    amplitude = (params.high_cd_m2 - params.low_cd_m2) / 2
    return _assemble(display, params, patches, (amplitude, amplitude))


def plaid(display: Display | str, params: PlaidParams | None = None, **overrides) -> GratingFrames:
    """Two overlapping drifting gratings in one central aperture (Exp. 3, Fig. 3.2).

    Parameters
    ----------
    display : Display or str
        The monitor, or the name of a display preset.
    params : PlaidParams or None
        Stimulus parameters (defaults when None).
    **overrides
        Fields of :class:`PlaidParams` to change.

    Returns
    -------
    GratingFrames

    References
    ----------
    Thesis sec. 3.2.1, Exp. 3 (coherence judged within a 5 deg central region; coherent plaid
    motion in the four cardinal directions); M. Castelo-Branco et al., "Activity patterns in
    human motion-sensitive areas depend on the interpretation of global motion", PNAS 99, 2002.

    Examples
    --------
    >>> from impep.stimuli.display import Display
    >>> movie = plaid(Display.preset("thesis-crt"), direction="down", fixation_diameter_deg=0)
    >>> f = movie.frame(0)
    >>> round(float(f.max()), 2), round(float(f.min()), 2)
    (8.58, 5.85)
    """
    display = _resolve_display(display)
    params = params if params is not None else PlaidParams()
    if overrides:
        params = params.replace(**overrides)
    check_displayable(display, params)
    patch = _disc_patch(display, (0.0, 0.0), params.aperture_diameter_deg, (0, 1))
    amplitude = (params.high_cd_m2 - params.low_cd_m2) / 4
    return _assemble(display, params, [patch], (amplitude, amplitude))


# --- presets ---------------------------------------------------------------------------------


def _build_presets() -> dict[str, ApertureArrayParams | PlaidParams]:
    presets: dict[str, ApertureArrayParams | PlaidParams] = {}
    experiments = {"exp1": ("left", "right", "up"), "exp2": tuple(DIRECTIONS_DEG)}
    for experiment, directions in experiments.items():
        for condition, angles in ORIENTATION_CONDITIONS.items():
            for direction in directions:
                presets[f"{experiment}-{condition}-{direction}"] = ApertureArrayParams(
                    angles_deg=angles, direction=direction)
    for condition in ("symmetric-23", "symmetric-45", "symmetric-68", "asymmetric-23-45"):
        for direction in ("left", "right"):
            presets[f"context-{condition}-{direction}"] = ApertureArrayParams(
                angles_deg=ORIENTATION_CONDITIONS[condition], direction=direction)
    for direction in DIRECTIONS_DEG:
        presets[f"exp3-plaid-{direction}"] = PlaidParams(direction=direction)
    return presets


_PRESETS = _build_presets()


def visual_preset_names() -> list[str]:
    """Names of the visual stimulus presets.

    ``exp1-<condition>-<left|right|up>`` and ``exp2-<condition>-<left|right|up|down>`` for
    the 8 conditions of :data:`ORIENTATION_CONDITIONS` (sec. 3.2.1), ``context-<condition>-
    <left|right>`` for the 4 conditions of the visuo-auditory experiments (sec. 3.2.2:
    +-23, +-45, +-68, -23/+45) and ``exp3-plaid-<direction>``.
    """
    return sorted(_PRESETS)


def visual_preset(name: str) -> ApertureArrayParams | PlaidParams:
    """The parameters of a named visual preset (see :func:`visual_preset_names`).

    Raises
    ------
    ConfigError
        If the name is unknown.

    Examples
    --------
    >>> visual_preset("exp1-symmetric-45-right").angles_deg
    (-45.0, 45.0)
    """
    try:
        return _PRESETS[name]
    except KeyError:
        close = [n for n in _PRESETS if name.split("-")[0] in n][:6]
        raise ConfigError(f"unknown visual preset {name!r}; e.g. {close or sorted(_PRESETS)[:6]}"
                          " (impep stimulus list shows all)") from None
