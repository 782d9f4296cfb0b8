"""The stereovision front-end of IMPEP (thesis sec. 2.2.2 "Vision system", eqs 2.1-2.3; sec. 4.2.1).

A rectified, frontoparallel image pair becomes a :class:`StereoMeasurement`: a disparity map
(pixels, Middlebury convention: the left pixel ``u`` matches the right pixel ``u - d``; NaN where
invalid), a per-pixel confidence ``lambda`` in [0, 1], a depth map (the Z coordinate of what each
LEFT-view pixel sees, eq. 4.4 through :class:`impep.models.camera.StereoCameraModel`) and the
cyclopean
image (eq. 2.3). All maps share the left image's pixel grid.

Methods
-------
``"sgbm"`` (default) and ``"bm"``
    OpenCV's semi-global and block matchers. As in the thesis's GPU implementation (sec. 4.2.1:
    "computing left and right disparity maps and performing left-right consistency validation,
    which in our adaptation is used to produce the stereovision confidence maps") both views'
    disparity maps are computed -- the right one by matching the mirrored pair -- and the
    confidence of a left pixel ``u`` with disparity ``d_L`` is

        ``lambda = exp(-(d_L(u) - d_R(u - d_L(u)))^2 / (2 sigma^2))``,  ``sigma = lr_sigma_px``,

    where ``d_R`` is sampled at the matching right pixel (linear interpolation). Pixels whose
    left-right difference exceeds ``lr_max_diff_px``, or that a matcher rejects (no texture,
    not unique, speckle, image border), are invalid: NaN disparity and ``lambda = 0``.
``"population"``
    Henkel's coherence detection (eqs 2.1-2.2). Every view direction holds a stack of disparity
    units: block matchers at several scales (``population_block_sizes``), each restricted to a
    working range ``D_i = [delta_min_i, delta_max_i)`` of ``population_range_px`` disparities,
    the ranges overlapping by half, so that every disparity lies in the ranges of exactly two
    units per scale. A unit whose range contains the true disparity codes it; the others alias.
    The largest cluster ``C`` of estimates with ``|delta_i - delta_j| < epsilon`` (``epsilon =
    coherence_epsilon_px``, 0.5 px, the upper end of Henkel's 0.3-0.5) gives the disparity as
    its mean (eq. 2.1) and the coherence ratio ``|C| / |C u C-bar|`` (eq. 2.2). Choice: the ratio
    is taken over the units whose working range contains the estimate (``2 x n_scales``), not
    over the whole stack -- units that cannot see the disparity alias by construction, and
    counting them would cap lambda at ``2 / n_ranges``; it is clipped to 1 when aliasing units
    happen to agree. Pixels with fewer than ``population_min_units`` coherent units are invalid.

Cyclopean image (eq. 2.3)
    ``I_C(u) = (I_L(u) + I_R(u - d(u))) / 2`` -- the average of the two views of the scene
    point of each left pixel (the thesis's sum over coherent units, halved so grey levels keep
    the input's range); the left intensity where the disparity is invalid. It is registered to
    the left pixel grid like the disparity and depth maps, so the three index the same points.

Examples
--------
>>> import numpy as np
>>> rng = np.random.default_rng(0)
>>> left = (rng.random((120, 200)) * 255).astype(np.uint8)
>>> right = np.roll(left, -12, axis=1)            # the left pixel u is the right pixel u - 12
>>> m = StereoMatcher(num_disparities=32).compute(left, right)
>>> float(np.nanmedian(m.disparity))
12.0
>>> bool(np.nanmin(m.confidence) >= 0.0 and np.nanmax(m.confidence) <= 1.0)
True
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numba
import numpy as np

from impep.models.camera import StereoCameraModel, View
from impep.models.errors import ConfigError, check_range

__all__ = ["StereoMatcher", "StereoMeasurement", "to_grey", "METHODS"]

#: The matching methods of :class:`StereoMatcher`.
METHODS = ("sgbm", "bm", "population")
_DEFAULT_BLOCK = {"sgbm": 5, "bm": 15, "population": 7}


@dataclass(frozen=True)
class StereoMeasurement:
    """One stereo measurement, every map on the LEFT image's pixel grid.

    Attributes
    ----------
    disparity : ndarray (H, W), float32
        Pixels, Middlebury convention (left ``u`` matches right ``u - d``), NaN where invalid.
    confidence : ndarray (H, W), float32
        ``lambda`` in [0, 1] (0 where invalid); see the module docstring for how it is computed.
    depth : ndarray (H, W), float32, or None
        Z coordinate (metres) of the scene point each left pixel sees (eq. 4.4), NaN where
        invalid; None when the matcher has no camera model.
    cyclopean : ndarray (H, W), float32
        Cyclopean grey image (eq. 2.3), same scale as the input (0-255).
    camera : StereoCameraModel or None
        The camera model used for depth.
    method : str
        The matcher that produced it.
    """

    disparity: np.ndarray
    confidence: np.ndarray
    depth: np.ndarray | None
    cyclopean: np.ndarray
    camera: StereoCameraModel | None
    method: str

    @property
    def valid(self) -> np.ndarray:
        """Boolean mask of the pixels with a disparity."""
        return np.isfinite(self.disparity)

    def depth_in_view(self, view: View = "right") -> np.ndarray:
        """The depth map seen from another view of the rig (NaN where nothing is seen).

        Each valid left pixel ``(u, v)`` with disparity ``d`` sees a point that projects to
        ``u - d`` in the right view and ``u - d / 2`` in the cyclopean view, at the same depth
        (frontoparallel rig); it is splatted to the nearest pixel there, the nearest point
        winning where several land on one pixel (a z-buffer). Needed to project the right
        (dominant) camera's saliency (sec. 5.3.1).

        Raises
        ------
        ConfigError
            If the measurement has no camera (no depth) or the view is unknown.
        """
        if self.depth is None or self.camera is None:
            raise ConfigError("depth_in_view needs a measurement made with a camera model")
        shift = {"left": 0.0, "right": 1.0, "cyclopean": 0.5}
        if view not in shift:
            raise ConfigError(f"view must be one of {sorted(shift)}, got {view!r}")
        if view == "left":
            return self.depth.copy()
        h, w = self.disparity.shape
        v, u = np.nonzero(self.valid & np.isfinite(self.depth))
        target = np.rint(u - shift[view] * self.disparity[v, u]).astype(np.int64)
        inside = (target >= 0) & (target < w)
        v, u, target = v[inside], u[inside], target[inside]
        z = self.depth[v, u]
        order = np.argsort(-z, kind="stable")  # far first, so that nearer points overwrite
        out = np.full((h, w), np.nan, dtype=np.float32)
        out[v[order], target[order]] = z[order]
        return out


class StereoMatcher:
    """Rectified pair -> :class:`StereoMeasurement` (sec. 2.2.2, eqs 2.1-2.3, 4.4).

    Parameters
    ----------
    num_disparities : int
        Number of disparities searched, ``min_disparity .. min_disparity + num - 1``; a
        positive multiple of 16 (OpenCV's matchers need it).
    block_size : int or None
        Matching window side (odd): None gives 5 for SGBM, 15 for BM, 7 for the population.
    method : {"sgbm", "bm", "population"}
        See the module docstring; "bm" is the fast option.
    camera : StereoCameraModel or None
        Rig model for the depth map (eq. 4.4); its image size must match the images.
    min_disparity : int
        Smallest disparity searched (pixels).
    lr_max_diff_px : float
        Largest left-right disparity difference of a valid pixel (SGBM/BM).
    lr_sigma_px : float
        Scale of the left-right consistency confidence (SGBM/BM), > 0.
    uniqueness_ratio : int
        OpenCV's uniqueness margin in percent (SGBM/BM).
    speckle_window : int
        OpenCV speckle filter: largest region treated as noise (pixels; 0 disables).
    speckle_range_px : int
        OpenCV speckle filter: largest disparity variation inside a region.
    population_block_sizes : tuple of int
        Scales (odd window sides) of the population units.
    population_range_px : int
        Width of each population unit's working range (even, >= 4, <= num_disparities).
    coherence_epsilon_px : float
        Henkel's similarity threshold epsilon (pixels).
    population_min_units : int
        Fewest coherent units for a valid population estimate.

    Raises
    ------
    ConfigError
        For out-of-range parameters.
    """

    def __init__(
        self,
        num_disparities: int = 64,
        block_size: int | None = None,
        method: Literal["sgbm", "bm", "population"] = "sgbm",
        camera: StereoCameraModel | None = None,
        *,
        min_disparity: int = 0,
        lr_max_diff_px: float = 1.0,
        lr_sigma_px: float = 0.5,
        uniqueness_ratio: int = 10,
        speckle_window: int = 100,
        speckle_range_px: int = 2,
        population_block_sizes: tuple[int, ...] = (5, 9, 13),
        population_range_px: int = 16,
        coherence_epsilon_px: float = 0.5,
        population_min_units: int = 4,
    ) -> None:
        if method not in METHODS:
            raise ConfigError(f"method must be one of {list(METHODS)}, got {method!r}")
        if (isinstance(num_disparities, bool) or int(num_disparities) != num_disparities
                or num_disparities < 16 or num_disparities % 16):
            raise ConfigError("num_disparities must be a positive multiple of 16, got "
                              f"{num_disparities!r}")
        block = _DEFAULT_BLOCK[method] if block_size is None else block_size
        low = 5 if method == "bm" else 1
        if int(block) != block or block % 2 == 0 or not low <= block <= 255:
            raise ConfigError(f"block_size must be an odd integer in [{low}, 255] for {method}, "
                              f"got {block!r}")
        if int(min_disparity) != min_disparity:
            raise ConfigError(f"min_disparity must be an integer, got {min_disparity!r}")
        check_range("lr_max_diff_px", lr_max_diff_px, low=0.0)
        check_range("lr_sigma_px", lr_sigma_px, low=0.0, low_inclusive=False)
        check_range("uniqueness_ratio", uniqueness_ratio, low=0, high=100)
        check_range("speckle_window", speckle_window, low=0)
        check_range("speckle_range_px", speckle_range_px, low=0)
        sizes = tuple(int(s) for s in population_block_sizes)
        if not sizes or any(s % 2 == 0 or s < 1 for s in sizes):
            raise ConfigError("population_block_sizes must be odd integers >= 1, got "
                              f"{population_block_sizes!r}")
        if (int(population_range_px) != population_range_px or population_range_px % 2
                or not 4 <= population_range_px <= num_disparities):
            raise ConfigError(f"population_range_px must be even, in [4, {num_disparities}], "
                              f"got {population_range_px!r}")
        check_range("coherence_epsilon_px", coherence_epsilon_px, low=0.0, low_inclusive=False)
        check_range("population_min_units", population_min_units, low=1)
        if camera is not None and not isinstance(camera, StereoCameraModel):
            raise ConfigError(f"camera must be a StereoCameraModel or None, got {type(camera)}")
        self.num_disparities = int(num_disparities)
        self.block_size = int(block)
        self.method = method
        self.camera = camera
        self.min_disparity = int(min_disparity)
        self.lr_max_diff_px = float(lr_max_diff_px)
        self.lr_sigma_px = float(lr_sigma_px)
        self.uniqueness_ratio = int(uniqueness_ratio)
        self.speckle_window = int(speckle_window)
        self.speckle_range_px = int(speckle_range_px)
        self.population_block_sizes = sizes
        self.population_range_px = int(population_range_px)
        self.coherence_epsilon_px = float(coherence_epsilon_px)
        self.population_min_units = int(population_min_units)
        self._left, self._right = self._matchers()
        self._table: np.ndarray | None = None

    def __repr__(self) -> str:
        return (f"StereoMatcher(num_disparities={self.num_disparities}, block_size="
                f"{self.block_size}, method={self.method!r}, camera={self.camera!r})")

    def compute(self, left, right) -> StereoMeasurement:
        """Match a rectified pair.

        Parameters
        ----------
        left, right : array_like (H, W) or (H, W, 3)
            Grey or RGB images of the left and right cameras, uint8 (0-255), uint16, or float
            in [0, 1] (see :func:`to_grey`).

        Returns
        -------
        StereoMeasurement

        Raises
        ------
        ConfigError
            If the images differ in shape, are too small for the disparity range, or do not
            match the camera model.
        """
        grey_l, grey_r = to_grey(left, "left"), to_grey(right, "right")
        if grey_l.shape != grey_r.shape:
            raise ConfigError(f"left and right images differ in shape: {grey_l.shape} vs "
                              f"{grey_r.shape}")
        h, w = grey_l.shape
        if w <= self.min_disparity + self.num_disparities or h < self.block_size:
            raise ConfigError(f"images of {w}x{h} pixels are too small for disparities "
                              f"{self.min_disparity}..{self.min_disparity + self.num_disparities}"
                              f" and block_size {self.block_size}")
        if self.camera is not None and (self.camera.width, self.camera.height) != (w, h):
            raise ConfigError(f"camera is {self.camera.width}x{self.camera.height} but the "
                              f"images are {w}x{h}")
        if self.method == "population":
            disparity, confidence = self._population(grey_l, grey_r)
            cyclopean = _cyclopean(grey_l, grey_r, disparity)
            depth = None
            if self.camera is not None:
                depth = np.asarray(self.camera.depth_from_disparity(disparity),
                                   dtype=np.float32)
        else:
            disparity, confidence, cyclopean, depth = self._consistency(grey_l, grey_r)
        return StereoMeasurement(disparity=disparity, confidence=confidence, depth=depth,
                                 cyclopean=cyclopean, camera=self.camera, method=self.method)

    # -- OpenCV matchers with the left-right consistency check --------------------------------

    def _matchers(self):
        if self.method == "population":
            return None, None

        def make(min_disparity: int):
            if self.method == "bm":
                matcher = cv2.StereoBM_create(numDisparities=self.num_disparities,
                                              blockSize=self.block_size)
                matcher.setMinDisparity(min_disparity)
            else:
                area = self.block_size * self.block_size
                matcher = cv2.StereoSGBM_create(
                    minDisparity=min_disparity, numDisparities=self.num_disparities,
                    blockSize=self.block_size, P1=8 * area, P2=32 * area,
                    mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY, preFilterCap=63)
            matcher.setUniquenessRatio(self.uniqueness_ratio)
            matcher.setSpeckleWindowSize(self.speckle_window)
            matcher.setSpeckleRange(self.speckle_range_px)
            matcher.setDisp12MaxDiff(-1)  # the consistency check is ours (it gives lambda)
            return matcher

        # mirrored images turn right-view disparities into left-view ones of the same sign
        return make(self.min_disparity), make(self.min_disparity)

    def _consistency(self, grey_l: np.ndarray, grey_r: np.ndarray):
        return self._check(
            self._left.compute(grey_l, grey_r),
            # the right view's disparities, as left-view ones of the mirrored pair
            self._right.compute(np.ascontiguousarray(grey_r[:, ::-1]),
                                np.ascontiguousarray(grey_l[:, ::-1])),
            grey_l, grey_r)

    def _check(self, raw_left, raw_mirrored, grey_l, grey_r):
        """Disparity, confidence, cyclopean image and depth from the matchers' outputs."""
        h, w = raw_left.shape
        disparity, confidence, cyclopean = (np.empty((h, w), np.float32) for _ in range(3))
        depth = np.empty((h, w) if self.camera is not None else (0, 0), np.float32)
        fb = np.float32(np.nan if self.camera is None
                        else self.camera.focal_px * self.camera.baseline_m)
        _left_right_check(raw_left, raw_mirrored, 16 * self.min_disparity,
                          np.float32(self.lr_max_diff_px), self._confidence_table, fb, grey_l,
                          grey_r, disparity, confidence, cyclopean, depth)
        return disparity, confidence, cyclopean, depth if self.camera is not None else None

    @property
    def _confidence_table(self) -> np.ndarray:
        # lambda of every possible left-right difference: a difference is a multiple of
        # 1/256 px (1/16-px disparities, 1/16-px interpolation weights) below both
        # lr_max_diff_px and the disparity range; computed by NumPy in float32 as
        # exp(-0.5 (diff / sigma)^2), so the kernel's lookup equals that formula exactly
        if self._table is None:
            span = min(self.lr_max_diff_px, float(self.num_disparities))
            gaps = np.arange(int(np.ceil(span * 256.0)) + 1, dtype=np.float32) / np.float32(256)
            self._table = np.exp(np.float32(-0.5) * np.square(
                np.divide(gaps, np.float32(self.lr_sigma_px))))
        return self._table

    # -- Henkel's coherence detection (eqs 2.1-2.2) --------------------------------------------

    def _population(self, grey_l: np.ndarray, grey_r: np.ndarray):
        d0, n = self.min_disparity, self.num_disparities
        half = self.population_range_px // 2
        # working ranges overlapping by half; a unit codes the inside of its range (a best
        # match on an edge is rejected), so each range extends one disparity beyond the band
        # [start, start + width) it codes, and every disparity is coded by two units per scale
        starts = np.arange(d0 - half, d0 + n, half)
        ranges = [(max(s - 1, d0), min(s + self.population_range_px + 1, d0 + n))
                  for s in starts]
        ranges = np.array([(a, b) for a, b in ranges if b - a >= 3], dtype=np.int64)
        left = _prefilter(grey_l)
        right = _prefilter(grey_r)
        h, w = left.shape
        estimates = np.full((h, w, len(self.population_block_sizes) * len(ranges)), np.nan,
                            dtype=np.float32)
        differences = np.empty((n, h, w), dtype=np.float32)
        for i in range(n):
            d = d0 + i  # left u against right u - d (edge-replicated outside the image)
            shifted = np.roll(right, d, axis=1)
            if d > 0:
                shifted[:, :d] = right[:, :1]
            elif d < 0:
                shifted[:, d:] = right[:, -1:]
            np.abs(left - shifted, out=differences[i])
        row = 0
        cost = np.empty_like(differences)
        for size in self.population_block_sizes:
            reach = size // 2
            for i in range(n):
                cost[i] = cv2.boxFilter(differences[i], -1, (size, size), normalize=True,
                                        borderType=cv2.BORDER_REPLICATE)
                d = d0 + i  # windows that reach past the right image's border see nothing
                if d > 0:
                    cost[i][:, : min(w, d + reach)] = np.inf
                elif d < 0:
                    cost[i][:, max(0, w + d - reach):] = np.inf
            # pixel-major layout: each pixel's costs are contiguous for the kernel
            _unit_estimates(np.ascontiguousarray(cost.transpose(1, 2, 0)), ranges, d0,
                            estimates, row)
            row += len(ranges)
        disparity, count = _coherence(estimates, np.float32(self.coherence_epsilon_px))
        coverage = 2 * len(self.population_block_sizes)
        valid = count >= self.population_min_units
        confidence = np.where(valid, np.minimum(1.0, count / coverage), 0.0)
        return (np.where(valid, disparity, np.nan).astype(np.float32),
                confidence.astype(np.float32))


def to_grey(image, name: str = "image") -> np.ndarray:
    """An image as contiguous uint8 grey (RGB weights of ITU-R BT.601).

    uint8 images are used as they are, uint16 ones scaled by 1/257, floating-point ones must lie
    in [0, 1] (scikit-image's convention) and are scaled by 255.

    Raises
    ------
    ConfigError
        For other dtypes or shapes, or float values outside [0, 1].
    """
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] in (3, 4):
        a = a[..., :3]
    elif a.ndim != 2:
        raise ConfigError(f"{name} must be (H, W) grey or (H, W, 3) RGB, got shape {a.shape}")
    if a.dtype == np.uint8:
        pass
    elif a.dtype == np.uint16:
        a = (a // 257).astype(np.uint8)
    elif np.issubdtype(a.dtype, np.floating):
        if a.size and (not np.all(np.isfinite(a)) or a.min() < 0.0 or a.max() > 1.0):
            raise ConfigError(f"a floating-point {name} must lie in [0, 1]")
        a = np.rint(a * 255.0).astype(np.uint8)
    else:
        raise ConfigError(f"{name} must be uint8, uint16 or float in [0, 1], got {a.dtype}")
    if a.ndim == 3:
        a = cv2.cvtColor(np.ascontiguousarray(a), cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(a)


def _cyclopean(grey_l: np.ndarray, grey_r: np.ndarray, disparity: np.ndarray) -> np.ndarray:
    """``(I_L(u) + I_R(u - d)) / 2`` on the left grid; ``I_L`` where ``d`` is invalid (eq. 2.3)."""
    h, w = grey_l.shape
    left = grey_l.astype(np.float32)
    valid = np.isfinite(disparity)
    u = (np.arange(w, dtype=np.float32)[None, :] - np.where(valid, disparity, 0.0)).astype(
        np.float32)
    v = np.ascontiguousarray(np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)))
    right = cv2.remap(grey_r.astype(np.float32), np.ascontiguousarray(u), v, cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REPLICATE)
    return np.where(valid, 0.5 * (left + right), left).astype(np.float32)


@numba.njit(cache=True, error_model="numpy")
def _left_right_check(raw_left, raw_mirrored, invalid_below, max_diff, confidence_table, fb,
                      grey_l, grey_r, disparity, confidence, cyclopean,
                      depth):  # pragma: no cover - numba
    """Left-right consistency, confidence, cyclopean image and depth in one pass (eqs 2.3, 4.4).

    ``raw_left`` and ``raw_mirrored`` are OpenCV's 1/16-pixel disparities of the left image
    and of the mirrored pair (column ``w - 1 - x`` of the latter is the right view's column
    ``x``); values below ``invalid_below`` are rejections. ``d_R(u - d_L(u))`` is read as
    ``cv2.remap`` reads it -- bilinear taps weighted by the fractional column, NaN when any
    tap of the 2x2 neighbourhood is NaN or outside, then the nearest pixel (column rounded
    half to even) where that is NaN -- and the cyclopean image as ``cv2.remap`` with
    replicated borders does. The right pixel ``u - d`` is a multiple of 1/16 pixel, so its
    column and weights come exactly from integer arithmetic on ``16 u - raw``, and the
    difference is a multiple of 1/256 pixel: ``confidence_table[256 * difference]`` is its
    lambda. Depth is ``fb / d`` where ``d > 0`` (``depth`` may be empty: no camera). The
    results equal the NumPy/OpenCV formulation (pinned in the tests).
    """
    h, w = raw_left.shape
    nan = np.float32(np.nan)
    one, half, sixteenth = np.float32(1.0), np.float32(0.5), np.float32(1.0 / 16.0)
    with_depth = depth.shape[0] > 0
    for y in range(h):
        for x in range(w):
            left = np.float32(grey_l[y, x])
            raw = np.int64(raw_left[y, x])
            gap = nan
            d = nan
            if raw >= invalid_below:
                d = np.float32(raw) * sixteenth
                position = 16 * x - raw  # 16 (u - d), an integer
                x0 = position >> 4  # floor
                fx = np.float32(position & 15) * sixteenth
                back = nan
                if 0 <= x0 and x0 + 1 < w and y + 1 < h:
                    s0 = _right_disparity(raw_mirrored, invalid_below, y, x0, w)
                    s1 = _right_disparity(raw_mirrored, invalid_below, y, x0 + 1, w)
                    s2 = _right_disparity(raw_mirrored, invalid_below, y + 1, x0, w)
                    s3 = _right_disparity(raw_mirrored, invalid_below, y + 1, x0 + 1, w)
                    if s0 + s1 + s2 + s3 == s0 + s1 + s2 + s3:  # no NaN among the taps
                        back = s0 * (one - fx) + s1 * fx
                if back != back:  # at a depth edge: the nearest pixel
                    nearest = (position + 8) >> 4
                    if position & 15 == 8 and nearest & 1:
                        nearest -= 1  # round half to even
                    if 0 <= nearest < w:
                        back = _right_disparity(raw_mirrored, invalid_below, y, nearest, w)
                gap = abs(d - back)
                if not gap <= max_diff:  # also NaN
                    gap = nan
            if gap == gap:
                disparity[y, x] = d
                confidence[y, x] = confidence_table[int(gap * np.float32(256.0))]
                position = 16 * x - raw
                x0 = position >> 4
                fx = np.float32(position & 15) * sixteenth
                a = np.float32(grey_r[y, min(max(x0, 0), w - 1)])
                b = np.float32(grey_r[y, min(max(x0 + 1, 0), w - 1)])
                cyclopean[y, x] = half * (left + (a * (one - fx) + b * fx))
                if with_depth:
                    depth[y, x] = fb / d if d > 0 else nan
            else:
                disparity[y, x] = nan
                confidence[y, x] = np.float32(0.0)
                cyclopean[y, x] = left
                if with_depth:
                    depth[y, x] = nan


@numba.njit(inline="always")
def _right_disparity(raw_mirrored, invalid_below, y, x, w):  # pragma: no cover - numba
    """The right view's disparity at column ``x`` of row ``y`` (pixels, NaN if rejected)."""
    raw = raw_mirrored[y, w - 1 - x]
    return np.float32(raw) * np.float32(1.0 / 16.0) if raw >= invalid_below else np.float32(
        np.nan)


def _prefilter(grey: np.ndarray) -> np.ndarray:
    """Horizontal Sobel response plus a tenth of the intensity (robust to brightness offsets)."""
    g = grey.astype(np.float32)
    return cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) + 0.1 * g


@numba.njit(cache=True, parallel=True)
def _unit_estimates(cost, ranges, first, out, row0):  # pragma: no cover - compiled by numba
    """Population units of one scale: the best disparity inside each working range.

    ``cost[y, x, i]`` is the matching cost of disparity ``first + i``; unit ``r`` searches
    ``ranges[r, 0] <= d < ranges[r, 1]`` and writes its estimate (sub-pixel parabola) to
    ``out[y, x, row0 + r]``. A best match on the edge of the range is no minimum of the cost: the
    true disparity lies outside the unit's working range and the unit reports nothing (NaN)
    rather than an aliased value that units of other scales, sharing the edge, would repeat.
    """
    n_units = ranges.shape[0]
    h, w, _ = cost.shape
    for y in numba.prange(h):
        for x in range(w):
            for r in range(n_units):
                lo = ranges[r, 0] - first
                hi = ranges[r, 1] - first
                best = lo
                for i in range(lo + 1, hi):
                    if cost[y, x, i] < cost[y, x, best]:
                        best = i
                value = np.nan
                if lo < best < hi - 1:
                    c0 = cost[y, x, best - 1]
                    c1 = cost[y, x, best]
                    c2 = cost[y, x, best + 1]
                    curvature = c0 - 2.0 * c1 + c2
                    if np.isfinite(curvature) and curvature > 0.0:
                        offset = min(0.5, max(-0.5, 0.5 * (c0 - c2) / curvature))
                        value = first + best + offset
                out[y, x, row0 + r] = value


@numba.njit(cache=True, parallel=True)
def _coherence(estimates, epsilon):  # pragma: no cover - compiled by numba
    """Largest cluster of units with ``|delta_i - delta_j| < epsilon`` per pixel (eqs 2.1-2.2).

    The units' estimates are sorted; the largest window of sorted values spanning less than
    ``epsilon`` is the coherent class ``C`` (every pair in it is within ``epsilon``). Returns its
    mean (eq. 2.1) and size ``|C|``.
    """
    h, w, n = estimates.shape
    mean = np.full((h, w), np.nan, dtype=np.float32)
    count = np.zeros((h, w), dtype=np.float32)
    for y in numba.prange(h):
        values = np.empty(n, dtype=np.float32)
        for x in range(w):
            m = 0
            for i in range(n):
                e = estimates[y, x, i]
                if e == e:  # not NaN
                    values[m] = e
                    m += 1
            if m == 0:
                continue
            ordered = np.sort(values[:m])
            best, best_start = 0, 0
            end = 0
            for start in range(m):
                if end < start:
                    end = start
                while end + 1 < m and ordered[end + 1] - ordered[start] < epsilon:
                    end += 1
                if end - start + 1 > best:
                    best, best_start = end - start + 1, start
            total = 0.0
            for i in range(best_start, best_start + best):
                total += ordered[i]
            mean[y, x] = total / best
            count[y, x] = best
    return mean, count
