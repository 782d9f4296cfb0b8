"""Calibration of the IMPEP head: stereo chessboard calibration and camera-IMU boresight.

Thesis sec. 4.2.3 ("Visuoinertial calibration"):

Stereo (eq. 4.4)
    Chessboard views -> each camera's intrinsics and distortion (``cv2.calibrateCamera``), the
    rotation ``R`` and translation ``T`` from the left to the right camera, then everything
    refined jointly (``cv2.stereoCalibrateExtended``, which also gives the per-view
    reprojection errors), and
    the rectification that makes the pair frontoparallel (``cv2.stereoRectify`` with zero
    disparity at infinity) plus its pixel maps (``cv2.initUndistortRectifyMap``). The rectified
    pair is exactly :class:`impep.models.camera.StereoCameraModel` (focal length ``f``, baseline
    ``b``, principal point), so eq. 4.4 applies to rectified disparities.
sigma_min (eqs 2.18-2.19)
    "Using reprojection error measurements given by the calibration procedure, parameter
    sigma_min of equation (2.19) is defined as being equal to the maximum error exhibited by the
    stereovision system." impep takes the largest per-view RMS reprojection error of either
    camera (pixels) as ``sigma_min_px``. Sec. 2.3.2 calls sigma_min "the estimate of the
    smallest error in depth", so it is also given in metres: a disparity is the difference of
    two image coordinates, each with error ``sigma_min_px``, so ``sigma_d = sqrt(2) sigma_min_px``
    and by ``Z = f b / d`` the depth error at distance ``rho`` is ``rho^2 sigma_d / (f b)``;
    ``sigma_min_m`` is that error at the nearest distance the calibration target was seen
    (the smallest depth error the system exhibited). Both choices are this module's reading of
    the thesis, which is silent on units.
Camera-IMU rotation (eqs 4.7-4.8, Figs 4.9-4.10)
    A chessboard placed vertically gives the vertical direction in the camera frame as the
    vanishing point of its vertical lines of corners (Lobo and Dias 2007); the IMU at rest
    gives it as the direction of the sensed specific force (accepted only when its magnitude
    equals gravity). :func:`impep.models.calibration.rotation_from_verticals` finds the rotation
    that
    best maps the IMU verticals onto the camera verticals (max q^T N q); the residual angle of
    every frame is reported (Fig. 4.10, bottom). The thesis uses the right camera as the
    dominant eye; so does impep by default.

Files are versioned JSON (``"version": 1``): human-readable numbers, loadable without impep
(``StereoCameraModel(**json.load(f)["camera_model"])``), with the rectification maps in a
sibling ``.maps.npz`` (recomputed from the parameters when absent).

Frames: camera frames follow OpenCV (x right, y down, z forward); the egocentric frame of
DESIGN sec. 3 (X left, Y up, Z forward) is the rectified frame with x and y negated.

Examples
--------
>>> spec = ChessboardSpec(columns=9, rows=6, square_m=0.025)
>>> spec.object_points().shape, (1000 * spec.object_points()[10]).round().tolist()
((54, 3), [25.0, 25.0, 0.0])
"""

from __future__ import annotations

import datetime as _dt
import io
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from impep.models.calibration import rotation_from_verticals
from impep.models.camera import StereoCameraModel
from impep.models.errors import ConfigError, DataError, check_range
from impep.models.files import atomic_write_bytes, check_writable

__all__ = [
    "CALIBRATION_VERSION",
    "CameraImuCalibration",
    "ChessboardRenderer",
    "ChessboardSpec",
    "StereoCalibration",
    "calibrate_camera_imu",
    "calibrate_stereo",
    "calibrate_stereo_points",
    "find_chessboard",
    "gravity_vertical",
    "load_camera_imu_calibration",
    "load_stereo_calibration",
    "split_side_by_side",
    "vertical_from_corners",
]

CALIBRATION_VERSION = 1
STANDARD_GRAVITY = 9.80665  # m/s^2
_EGO_FROM_RECTIFIED = np.diag([-1.0, -1.0, 1.0])  # OpenCV (x right, y down) -> (X left, Y up)
_MIN_VIEWS = 3


# ------------------------------------------------------------------------------ targets
@dataclass(frozen=True)
class ChessboardSpec:
    """A planar chessboard target.

    Parameters
    ----------
    columns, rows : int
        Inner corners per row and per column (OpenCV's ``patternSize``); >= 3 each. One even
        and one odd count make the pattern's orientation unambiguous.
    square_m : float
        Side of a square in metres, > 0.
    """

    columns: int = 9
    rows: int = 6
    square_m: float = 0.025

    def __post_init__(self) -> None:
        for name in ("columns", "rows"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 3:
                raise ConfigError(f"chessboard {name} must be an integer >= 3 inner corners, "
                                  f"got {value!r}")
        check_range("square_m", self.square_m, low=0.0, low_inclusive=False)

    @property
    def pattern_size(self) -> tuple[int, int]:
        """``(columns, rows)``, as OpenCV wants it."""
        return (int(self.columns), int(self.rows))

    def object_points(self) -> np.ndarray:
        """Corner positions on the board, metres, shape ``(rows * columns, 3)``, row by row.

        x runs along a row (column index), y down the board (row index), z = 0.
        """
        j, i = np.mgrid[0 : self.rows, 0 : self.columns]
        pts = np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=1) * self.square_m
        return pts.astype(np.float32)

    @classmethod
    def parse(cls, pattern: str, square_mm: float) -> ChessboardSpec:
        """From ``"9x6"`` and a square size in millimetres (the CLI's form)."""
        try:
            columns, rows = (int(x) for x in pattern.lower().split("x"))
        except ValueError:
            raise ConfigError(f"pattern must look like 9x6 (inner corners), got {pattern!r}") \
                from None
        check_range("square_mm", square_mm, low=0.0, low_inclusive=False)
        return cls(columns, rows, float(square_mm) / 1000.0)


class ChessboardRenderer:
    """Render a chessboard seen through a camera with known intrinsics and distortion.

    Synthetic targets test the calibration procedure end to end (detection included) and let
    the simulated head be calibrated like the real one. Each output pixel averages
    ``supersample^2`` rays; each ray is undistorted once (``cv2.undistortPointsIter``), then
    intersected with the board plane for every pose. The board has a one-square white margin
    and lies on a grey background.

    Parameters
    ----------
    camera_matrix : ndarray (3, 3)
        Intrinsics K.
    dist_coeffs : array_like
        OpenCV distortion coefficients (k1, k2, p1, p2[, k3]).
    image_size : tuple of int
        ``(width, height)`` in pixels.
    spec : ChessboardSpec
        The target.
    supersample : int
        Rays per pixel side (anti-aliasing), >= 1.
    """

    def __init__(self, camera_matrix: np.ndarray, dist_coeffs: Sequence[float],
                 image_size: tuple[int, int], spec: ChessboardSpec, *,
                 supersample: int = 2) -> None:
        check_range("supersample", supersample, low=1)
        self.spec = spec
        self.width, self.height = (int(v) for v in image_size)
        self.supersample = int(supersample)
        s = self.supersample
        offsets = (np.arange(s) + 0.5) / s - 0.5
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        uu = (u[:, :, None, None] + offsets[None, None, None, :])
        vv = (v[:, :, None, None] + offsets[None, None, :, None])
        uu, vv = np.broadcast_arrays(uu, vv)
        pix = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
        norm = cv2.undistortPointsIter(pix, np.asarray(camera_matrix, np.float64),
                                       np.asarray(dist_coeffs, np.float64), None, None,
                                       criteria).reshape(-1, 2)
        # Normalised coordinates (x, y, 1) of every ray, float32 for speed.
        self._x = np.ascontiguousarray(norm[:, 0], dtype=np.float32)
        self._y = np.ascontiguousarray(norm[:, 1], dtype=np.float32)

    def render(self, rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
        """The grey uint8 image of the board at pose (rvec, tvec) (board -> camera)."""
        rot, _ = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))
        t = np.asarray(tvec, np.float64).reshape(3)
        # Ray s * d (d = (x, y, 1)) meets the board plane z_b = 0, X_b = R^T (s d - t).
        r = rot.astype(np.float32)
        origin = (rot.T @ t).astype(np.float32)
        x, y = self._x, self._y
        dz = r[0, 2] * x + r[1, 2] * y + r[2, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = origin[2] / dz
        inv_sq = np.float32(1.0 / self.spec.square_m)
        xb = (s * (r[0, 0] * x + r[1, 0] * y + r[2, 0]) - origin[0]) * inv_sq
        yb = (s * (r[0, 1] * x + r[1, 1] * y + r[2, 1]) - origin[1]) * inv_sq
        visible = np.isfinite(s) & (s > 0)
        xb = np.where(visible, xb, -1e6)
        i = np.floor(np.clip(xb, -1e6, 1e6)).astype(np.int32) + 1  # square columns 0..columns
        j = np.floor(np.clip(np.where(visible, yb, -1e6), -1e6, 1e6)).astype(np.int32) + 1
        cols, rows = self.spec.pattern_size
        board = (i >= 0) & (i <= cols) & (j >= 0) & (j <= rows)
        margin = (i >= -1) & (i <= cols + 1) & (j >= -1) & (j <= rows + 1)
        value = np.where(margin, np.float32(255.0), np.float32(128.0))
        value[board & (((i + j) & 1) == 0)] = 0.0
        k = self.supersample
        value = value.reshape(self.height, self.width, k, k).mean(axis=(2, 3))
        return np.clip(np.round(value), 0, 255).astype(np.uint8)


def find_chessboard(image: np.ndarray, spec: ChessboardSpec) -> np.ndarray | None:
    """Inner-corner positions of the chessboard in an image, or None when not found.

    Uses OpenCV's sector-based detector (``findChessboardCornersSB``, sub-pixel accurate), and
    the classic detector plus ``cornerSubPix`` when that fails.

    Returns
    -------
    ndarray (rows * columns, 2) or None
        Pixel coordinates, row by row, float64.
    """
    grey = _grey(image)
    flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
    found, corners = cv2.findChessboardCornersSB(grey, spec.pattern_size, flags=flags)
    if not found:
        found, corners = cv2.findChessboardCorners(
            grey, spec.pattern_size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH |
            cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not found:
            return None
        criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 60, 1e-4)
        corners = cv2.cornerSubPix(grey, corners, (5, 5), (-1, -1), criteria)
    return corners.reshape(-1, 2).astype(np.float64)


def _grey(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY if image.shape[2] == 3 else
                             cv2.COLOR_RGBA2GRAY)
    if image.dtype != np.uint8:
        raise ConfigError(f"calibration images must be uint8, got {image.dtype}")
    return image


def split_side_by_side(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left and right halves of a side-by-side stereo image (even width required)."""
    width = image.shape[1]
    if width % 2:
        raise ConfigError(f"a side-by-side image needs an even width, got {width}")
    return image[:, : width // 2], image[:, width // 2 :]


def _align_order(left: np.ndarray, right: np.ndarray, spec: ChessboardSpec) -> np.ndarray:
    """Reverse the right view's corner order when the detector numbered it the other way."""
    cols = spec.columns
    lrow = left[cols - 1] - left[0]
    rrow = right[cols - 1] - right[0]
    return right[::-1].copy() if float(lrow @ rrow) < 0 else right


# -------------------------------------------------------------------------- stereo file
@dataclass(frozen=True)
class StereoCalibration:
    """A calibrated stereo pair (thesis sec. 4.2.3, eq. 4.4).

    Attributes
    ----------
    version : int
        File format version (:data:`CALIBRATION_VERSION`).
    image_size : tuple of int
        ``(width, height)`` of the raw images, pixels.
    camera_matrix_left, camera_matrix_right : ndarray (3, 3)
        Intrinsics K of each camera.
    dist_left, dist_right : ndarray (5,)
        Distortion (k1, k2, p1, p2, k3).
    rotation : ndarray (3, 3)
        R, and ``translation`` T (metres): ``x_right = R x_left + T``.
    essential, fundamental : ndarray (3, 3)
        E and F of the pair.
    rect_left, rect_right : ndarray (3, 3)
        Rectifying rotations R1, R2.
    proj_left, proj_right : ndarray (3, 4)
        Rectified projections P1, P2.
    disparity_to_depth : ndarray (4, 4)
        Q of ``cv2.reprojectImageTo3D``.
    rms_left, rms_right, rms_stereo : float
        Overall RMS reprojection errors, pixels.
    frame_errors : ndarray (n, 2)
        Per-view RMS reprojection error of the left and right camera, pixels.
    sigma_min_px : float
        Largest per-view error: sigma_min of eq. 2.19 in image units.
    nearest_distance_m : float
        Smallest distance at which a target corner was seen, metres.
    pattern : ChessboardSpec
        The target used.
    image_names : tuple of str
        Views used, in order; ``rejected`` lists views where a board was not found in both.
    created : str
        ISO 8601 time of the calibration.
    """

    image_size: tuple[int, int]
    camera_matrix_left: np.ndarray
    dist_left: np.ndarray
    camera_matrix_right: np.ndarray
    dist_right: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    essential: np.ndarray
    fundamental: np.ndarray
    rect_left: np.ndarray
    rect_right: np.ndarray
    proj_left: np.ndarray
    proj_right: np.ndarray
    disparity_to_depth: np.ndarray
    rms_left: float
    rms_right: float
    rms_stereo: float
    frame_errors: np.ndarray
    sigma_min_px: float
    nearest_distance_m: float
    pattern: ChessboardSpec
    image_names: tuple[str, ...] = ()
    rejected: tuple[str, ...] = ()
    created: str = ""
    version: int = CALIBRATION_VERSION
    _maps: Any = field(default=None, compare=False, repr=False)

    # -- the rectified model
    @property
    def focal_px(self) -> float:
        """Rectified focal length f, pixels."""
        return float(self.proj_left[0, 0])

    @property
    def baseline_m(self) -> float:
        """Rectified baseline b, metres (from P2 = [f 0 cx -f b; ...])."""
        return float(-self.proj_right[0, 3] / self.proj_right[0, 0])

    def camera_model(self) -> StereoCameraModel:
        """The rectified pair as the :class:`StereoCameraModel` the models use."""
        width, height = self.image_size
        return StereoCameraModel(width=width, height=height, focal_px=self.focal_px,
                                 baseline_m=self.baseline_m, cx=float(self.proj_left[0, 2]),
                                 cy=float(self.proj_left[1, 2]))

    @property
    def sigma_disparity_px(self) -> float:
        """Disparity error, pixels: ``sqrt(2) * sigma_min_px`` (difference of two coordinates)."""
        return math.sqrt(2.0) * self.sigma_min_px

    def depth_sigma(self, rho: float | np.ndarray) -> float | np.ndarray:
        """Depth error ``rho^2 sigma_d / (f b)`` in metres at distance ``rho`` metres."""
        rho = np.asarray(rho, dtype=np.float64)
        value = rho ** 2 * self.sigma_disparity_px / (self.focal_px * self.baseline_m)
        return float(value) if value.ndim == 0 else value

    @property
    def sigma_min_m(self) -> float:
        """sigma_min of eq. 2.18 in metres: the depth error at the nearest target distance."""
        return float(self.depth_sigma(self.nearest_distance_m))

    def rotation_ego_from_camera(self, camera: Literal["left", "right"] = "right") -> np.ndarray:
        """Rotation from a raw camera frame (OpenCV axes) to the egocentric frame."""
        rect = self.rect_right if camera == "right" else self.rect_left
        return _EGO_FROM_RECTIFIED @ rect

    # -- rectification
    def rectification_maps(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(map_left_x, map_left_y, map_right_x, map_right_y)`` for ``cv2.remap``, float32."""
        if self._maps is None:
            left = cv2.initUndistortRectifyMap(self.camera_matrix_left, self.dist_left,
                                               self.rect_left, self.proj_left, self.image_size,
                                               cv2.CV_32FC1)
            right = cv2.initUndistortRectifyMap(self.camera_matrix_right, self.dist_right,
                                                self.rect_right, self.proj_right,
                                                self.image_size, cv2.CV_32FC1)
            object.__setattr__(self, "_maps", (*left, *right))
        return self._maps

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rectified copies of a raw pair (bilinear interpolation).

        Raises
        ------
        ConfigError
            If an image's size is not the calibrated ``image_size``.
        """
        width, height = self.image_size
        for name, image in (("left", left), ("right", right)):
            if image.shape[:2] != (height, width):
                raise ConfigError(f"{name} image is {image.shape[1]}x{image.shape[0]} but the "
                                  f"calibration is for {width}x{height}")
        mlx, mly, mrx, mry = self.rectification_maps()
        return (cv2.remap(left, mlx, mly, cv2.INTER_LINEAR),
                cv2.remap(right, mrx, mry, cv2.INTER_LINEAR))

    # -- files
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready content (without the maps)."""
        model = self.camera_model()
        return {
            "version": self.version,
            "kind": "impep.stereo_calibration",
            "created": self.created,
            "image_size": list(self.image_size),
            "pattern": {"columns": self.pattern.columns, "rows": self.pattern.rows,
                        "square_m": self.pattern.square_m},
            "camera_matrix_left": self.camera_matrix_left.tolist(),
            "dist_left": self.dist_left.tolist(),
            "camera_matrix_right": self.camera_matrix_right.tolist(),
            "dist_right": self.dist_right.tolist(),
            "rotation": self.rotation.tolist(),
            "translation_m": self.translation.tolist(),
            "essential": self.essential.tolist(),
            "fundamental": self.fundamental.tolist(),
            "rect_left": self.rect_left.tolist(),
            "rect_right": self.rect_right.tolist(),
            "proj_left": self.proj_left.tolist(),
            "proj_right": self.proj_right.tolist(),
            "disparity_to_depth": self.disparity_to_depth.tolist(),
            "rms_left_px": self.rms_left,
            "rms_right_px": self.rms_right,
            "rms_stereo_px": self.rms_stereo,
            "frame_errors_px": self.frame_errors.tolist(),
            "sigma_min_px": self.sigma_min_px,
            "sigma_disparity_px": self.sigma_disparity_px,
            "nearest_distance_m": self.nearest_distance_m,
            "sigma_min_m": self.sigma_min_m,
            "image_names": list(self.image_names),
            "rejected": list(self.rejected),
            "camera_model": {"width": model.width, "height": model.height,
                             "focal_px": model.focal_px, "baseline_m": model.baseline_m,
                             "cx": model.cx, "cy": model.cy},
        }

    def save(self, path: str | Path, *, maps: bool = True, overwrite: bool = False) -> Path:
        """Write the JSON file (and ``<stem>.maps.npz`` with the rectification maps).

        Each file is written whole and renamed into place
        (:func:`impep.models.files.atomic_write_bytes`); existing files are replaced only with
        ``overwrite=True`` (else :class:`DataError`, before anything is written).
        """
        path = check_writable(path, overwrite=overwrite)
        data = self.to_dict()
        if maps:
            maps_path = check_writable(path.with_suffix(".maps.npz"), overwrite=overwrite)
            mlx, mly, mrx, mry = self.rectification_maps()
            buffer = io.BytesIO()
            np.savez_compressed(buffer, map_left_x=mlx, map_left_y=mly, map_right_x=mrx,
                                map_right_y=mry)
            atomic_write_bytes(maps_path, buffer.getvalue(), overwrite=overwrite)
            data["rectification_maps"] = maps_path.name
        return atomic_write_bytes(path, (json.dumps(data, indent=2) + "\n").encode(),
                                  overwrite=overwrite)


def _array(data: dict, key: str, shape: tuple[int, ...], path: Path) -> np.ndarray:
    if key not in data:
        raise DataError(f"calibration file lacks {key!r}", path=str(path))
    value = np.asarray(data[key], dtype=np.float64)
    if value.shape != shape:
        raise DataError(f"{key} must have shape {shape}, got {value.shape}", path=str(path))
    if not np.all(np.isfinite(value)):
        raise DataError(f"{key} holds non-finite numbers", path=str(path))
    return value


def _read_json(path: Path, kind: str) -> dict:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError("calibration file not found", path=str(path)) from None
    except json.JSONDecodeError as exc:
        raise DataError(f"not valid JSON ({exc.msg})", path=str(path), line=exc.lineno) \
            from None
    if not isinstance(data, dict) or data.get("kind") != kind:
        raise DataError(f"not an {kind} file (its 'kind' is "
                        f"{data.get('kind') if isinstance(data, dict) else None!r})",
                        path=str(path))
    version = data.get("version")
    if not isinstance(version, int) or not 1 <= version <= CALIBRATION_VERSION:
        raise DataError(f"unsupported calibration version {version!r}; this impep reads "
                        f"versions 1..{CALIBRATION_VERSION}", path=str(path))
    return data


def load_stereo_calibration(path: str | Path) -> StereoCalibration:
    """Read a stereo calibration file written by :meth:`StereoCalibration.save`.

    Raises
    ------
    DataError
        If the file is missing, not JSON, of another kind or version, or malformed.
    """
    path = Path(path)
    data = _read_json(path, "impep.stereo_calibration")
    try:
        width, height = (int(v) for v in data["image_size"])
        pattern = ChessboardSpec(**data["pattern"])
        n = len(data["frame_errors_px"])
        calib = StereoCalibration(
            image_size=(width, height),
            camera_matrix_left=_array(data, "camera_matrix_left", (3, 3), path),
            dist_left=_array(data, "dist_left", (5,), path),
            camera_matrix_right=_array(data, "camera_matrix_right", (3, 3), path),
            dist_right=_array(data, "dist_right", (5,), path),
            rotation=_array(data, "rotation", (3, 3), path),
            translation=_array(data, "translation_m", (3,), path),
            essential=_array(data, "essential", (3, 3), path),
            fundamental=_array(data, "fundamental", (3, 3), path),
            rect_left=_array(data, "rect_left", (3, 3), path),
            rect_right=_array(data, "rect_right", (3, 3), path),
            proj_left=_array(data, "proj_left", (3, 4), path),
            proj_right=_array(data, "proj_right", (3, 4), path),
            disparity_to_depth=_array(data, "disparity_to_depth", (4, 4), path),
            rms_left=float(data["rms_left_px"]), rms_right=float(data["rms_right_px"]),
            rms_stereo=float(data["rms_stereo_px"]),
            frame_errors=_array(data, "frame_errors_px", (n, 2), path),
            sigma_min_px=float(data["sigma_min_px"]),
            nearest_distance_m=float(data["nearest_distance_m"]),
            pattern=pattern, image_names=tuple(data.get("image_names", ())),
            rejected=tuple(data.get("rejected", ())), created=str(data.get("created", "")),
            version=int(data["version"]))
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, DataError):
            raise
        raise DataError(f"malformed stereo calibration ({type(exc).__name__}: {exc})",
                        path=str(path)) from None
    maps_name = data.get("rectification_maps")
    if maps_name and (path.parent / maps_name).exists():
        with np.load(path.parent / maps_name) as maps:
            arrays = tuple(maps[k] for k in ("map_left_x", "map_left_y", "map_right_x",
                                             "map_right_y"))
        if all(a.shape == (height, width) for a in arrays):
            object.__setattr__(calib, "_maps", arrays)
    return calib


# ---------------------------------------------------------------------- stereo procedure
def calibrate_stereo_points(image_points_left: Sequence[np.ndarray],
                            image_points_right: Sequence[np.ndarray], spec: ChessboardSpec,
                            image_size: tuple[int, int], *,
                            image_names: Sequence[str] | None = None,
                            rejected: Sequence[str] = ()) -> StereoCalibration:
    """Stereo calibration from detected chessboard corners.

    Parameters
    ----------
    image_points_left, image_points_right : sequence of ndarray (rows * columns, 2)
        Corners of each view in each camera, row by row, pixels.
    spec : ChessboardSpec
        The target.
    image_size : tuple of int
        ``(width, height)`` of the images.
    image_names : sequence of str or None
        Names of the views, for the per-view report.
    rejected : sequence of str
        Views dropped earlier (recorded in the file).

    Returns
    -------
    StereoCalibration

    Raises
    ------
    ConfigError
        If fewer than 3 views are given or a view's corner count does not match ``spec``.
    """
    n = len(image_points_left)
    if n != len(image_points_right):
        raise ConfigError(f"got {n} left and {len(image_points_right)} right views")
    if n < _MIN_VIEWS:
        raise ConfigError(f"stereo calibration needs at least {_MIN_VIEWS} views with the board "
                          f"found in both cameras, got {n}; take more views (15-25 is typical)")
    expected = spec.columns * spec.rows
    obj = spec.object_points()
    left, right = [], []
    for k, (pl, pr) in enumerate(zip(image_points_left, image_points_right, strict=True)):
        pl = np.asarray(pl, np.float32).reshape(-1, 2)
        pr = np.asarray(pr, np.float32).reshape(-1, 2)
        if len(pl) != expected or len(pr) != expected:
            raise ConfigError(f"view {k} has {len(pl)}/{len(pr)} corners, the pattern "
                              f"{spec.columns}x{spec.rows} has {expected}")
        left.append(pl.reshape(-1, 1, 2))
        right.append(_align_order(pl, pr, spec).reshape(-1, 1, 2))
    objs = [obj.reshape(-1, 1, 3)] * n
    size = (int(image_size[0]), int(image_size[1]))
    flags = cv2.CALIB_FIX_K3  # k3 over-fits with a handful of views
    rms_l, k_l, d_l, rvecs_l, tvecs_l = cv2.calibrateCamera(objs, left, size, None, None,
                                                            flags=flags)
    rms_r, k_r, d_r, _rv, _tv = cv2.calibrateCamera(objs, right, size, None, None, flags=flags)
    # Intrinsics from each camera alone, then R and T with them fixed (fast, robust start),
    # then a joint refinement of everything from there: with 0.2 px corner noise it halves the
    # vertical misalignment of the rectified pair (0.6 -> 0.25 px at the image edges).
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-7)
    result = cv2.stereoCalibrateExtended(
        objs, left, right, k_l, d_l, k_r, d_r, size, np.eye(3), np.zeros((3, 1)),
        flags=cv2.CALIB_FIX_INTRINSIC, criteria=criteria)
    _rms, k_l, d_l, k_r, d_r, rot, t = result[:7]
    result = cv2.stereoCalibrateExtended(
        objs, left, right, k_l, d_l, k_r, d_r, size, rot, t,
        flags=cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_USE_EXTRINSIC_GUESS | cv2.CALIB_FIX_K3,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-7))
    rms, k_l, d_l, k_r, d_r, rot, t, e_mat, f_mat, _rv2, _tv2, per_view = result
    r1, r2, p1, p2, q, _roi1, _roi2 = cv2.stereoRectify(
        k_l, d_l, k_r, d_r, size, rot, t, flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    nearest = min(float((cv2.Rodrigues(rv)[0] @ obj.T.astype(np.float64)
                         + tv.reshape(3, 1))[2].min()) for rv, tv in zip(rvecs_l, tvecs_l,
                                                                          strict=True))
    per_view = np.asarray(per_view, np.float64).reshape(n, 2)
    names = tuple(image_names) if image_names is not None else tuple(f"view-{k:03d}"
                                                                      for k in range(n))
    return StereoCalibration(
        image_size=size, camera_matrix_left=k_l, dist_left=d_l.reshape(-1)[:5],
        camera_matrix_right=k_r, dist_right=d_r.reshape(-1)[:5], rotation=rot,
        translation=t.reshape(3), essential=e_mat, fundamental=f_mat, rect_left=r1,
        rect_right=r2, proj_left=p1, proj_right=p2, disparity_to_depth=q,
        rms_left=float(rms_l), rms_right=float(rms_r), rms_stereo=float(rms),
        frame_errors=per_view, sigma_min_px=float(per_view.max()), nearest_distance_m=nearest,
        pattern=spec, image_names=names, rejected=tuple(rejected),
        created=_dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"))


def calibrate_stereo(left_images: Sequence[np.ndarray], right_images: Sequence[np.ndarray],
                     spec: ChessboardSpec, *, image_names: Sequence[str] | None = None,
                     progress: Callable[[int, int], None] | None = None) -> StereoCalibration:
    """Stereo calibration from chessboard image pairs (detection, then
    :func:`calibrate_stereo_points`).

    Parameters
    ----------
    left_images, right_images : sequence of ndarray
        Raw (unrectified) uint8 images, grey or RGB, all of one size.
    spec : ChessboardSpec
        The target.
    image_names : sequence of str or None
        Names for the report (file names).
    progress : callable or None
        Called as ``progress(done, total)`` after each pair.

    Raises
    ------
    ConfigError
        If the lists differ in length, image sizes differ, or fewer than 3 pairs show the
        board in both images.
    """
    if len(left_images) != len(right_images):
        raise ConfigError(f"got {len(left_images)} left and {len(right_images)} right images")
    names = list(image_names) if image_names is not None else [
        f"pair-{k:03d}" for k in range(len(left_images))]
    if not left_images:
        raise ConfigError("no calibration images were given")
    height, width = np.asarray(left_images[0]).shape[:2]
    pts_l, pts_r, used, rejected = [], [], [], []
    for k, (left, right) in enumerate(zip(left_images, right_images, strict=True)):
        for side, image in (("left", left), ("right", right)):
            if np.asarray(image).shape[:2] != (height, width):
                raise ConfigError(f"{names[k]} ({side}) is {image.shape[1]}x{image.shape[0]}, "
                                  f"the first image is {width}x{height}")
        cl, cr = find_chessboard(left, spec), find_chessboard(right, spec)
        if cl is None or cr is None:
            rejected.append(names[k])
        else:
            pts_l.append(cl)
            pts_r.append(cr)
            used.append(names[k])
        if progress is not None:
            progress(k + 1, len(left_images))
    if len(used) < _MIN_VIEWS:
        raise ConfigError(f"the {spec.columns}x{spec.rows} chessboard was found in both images "
                          f"of only {len(used)} of {len(names)} pairs (need {_MIN_VIEWS}); check "
                          "the pattern size (inner corners) and the lighting")
    return calibrate_stereo_points(pts_l, pts_r, spec, (width, height), image_names=used,
                                   rejected=rejected)


# ---------------------------------------------------------------------- camera-IMU rotation
def vertical_from_corners(corners: np.ndarray, spec: ChessboardSpec,
                          camera_matrix: np.ndarray, dist_coeffs: np.ndarray, *,
                          vertical_lines: Literal["columns", "rows"] = "columns",
                          ) -> tuple[np.ndarray, float]:
    """The vertical direction in the camera frame from a vertical chessboard's vanishing point.

    The corners of each vertical line of the board (a column of corners when
    ``vertical_lines="columns"``) are undistorted to normalised image coordinates and a line
    is fitted through them (total least squares); the vanishing point is the least-squares
    intersection of those lines (the right singular vector of their stacked homogeneous
    coefficients), which, in normalised coordinates, *is* the 3-D direction of the lines in the
    camera frame. It works when the lines are parallel in the image (vanishing point at
    infinity). The sign is chosen so the vector points up in the image (negative OpenCV y),
    which holds whenever the camera is less than 90 degrees from upright.

    Parameters
    ----------
    corners : ndarray (rows * columns, 2)
        Detected corners, pixels, row by row.
    spec : ChessboardSpec
        The target.
    camera_matrix, dist_coeffs : ndarray
        Intrinsics and distortion of the camera that saw it.
    vertical_lines : {"columns", "rows"}
        Which lines of corners were vertical: ``"columns"`` when the board's rows of squares
        were horizontal.

    Returns
    -------
    vertical : ndarray (3,)
        Unit vector, camera frame (OpenCV axes), pointing up.
    line_rms : float
        RMS distance of the corners from their fitted lines, normalised image units (a quality
        measure: large when the corners were mis-detected or the distortion model is off).
    """
    grid = np.asarray(corners, np.float64).reshape(spec.rows, spec.columns, 2)
    norm = cv2.undistortPoints(grid.reshape(-1, 1, 2), np.asarray(camera_matrix, np.float64),
                               np.asarray(dist_coeffs, np.float64)).reshape(grid.shape)
    lines_pts = np.transpose(norm, (1, 0, 2)) if vertical_lines == "columns" else norm
    lines, residuals = [], []
    for pts in lines_pts:
        centre = pts.mean(axis=0)
        _u, _s, vt = np.linalg.svd(pts - centre)
        normal = vt[1]  # perpendicular to the line's direction
        lines.append([normal[0], normal[1], -normal @ centre])
        residuals.append((pts - centre) @ normal)
    _u, _s, vt = np.linalg.svd(np.asarray(lines))
    vertical = vt[-1] / np.linalg.norm(vt[-1])
    if vertical[1] > 0:
        vertical = -vertical
    return vertical, float(np.sqrt(np.mean(np.concatenate(residuals) ** 2)))


def gravity_vertical(accel: np.ndarray, *, tolerance: float = 0.02) -> np.ndarray | None:
    """The vertical measured by the IMU at rest, or None when it was not at rest.

    Parameters
    ----------
    accel : array_like (3,) or (n, 3)
        Specific force samples, m/s^2 (averaged when several).
    tolerance : float
        Accepted relative deviation of the magnitude from standard gravity (thesis: "when the
        IMU sensed acceleration is equal in magnitude to gravity, the sensed direction is the
        vertical").

    Returns
    -------
    ndarray (3,) or None
        Unit vector in the IMU frame pointing up.
    """
    a = np.asarray(accel, np.float64).reshape(-1, 3).mean(axis=0)
    magnitude = float(np.linalg.norm(a))
    if not np.isfinite(magnitude) or abs(magnitude / STANDARD_GRAVITY - 1.0) > tolerance:
        return None
    return a / magnitude


@dataclass(frozen=True)
class CameraImuCalibration:
    """Rotation between the IMU and a camera (thesis eqs 4.7-4.8, Fig. 4.10).

    Attributes
    ----------
    camera : str
        ``"right"`` (the thesis's dominant eye) or ``"left"``.
    quaternion : ndarray (4,)
        Unit quaternion ``(w, x, y, z)`` rotating IMU-frame vectors into the camera frame.
    rotation : ndarray (3, 3)
        The same rotation as a matrix: ``v_cam = rotation @ v_imu``.
    rotation_ego_from_imu : ndarray (3, 3)
        IMU frame -> egocentric frame of DESIGN sec. 3 (through the rectification).
    residuals_deg : ndarray (n,)
        Per-frame angle between the rotated IMU vertical and the camera vertical, degrees.
    v_imu, v_cam : ndarray (n, 3)
        The paired verticals used.
    frame_names : tuple of str
        Frames used; ``rejected`` lists frames dropped, each with the reason.
    """

    camera: str
    quaternion: np.ndarray
    rotation: np.ndarray
    rotation_ego_from_imu: np.ndarray
    residuals_deg: np.ndarray
    v_imu: np.ndarray
    v_cam: np.ndarray
    frame_names: tuple[str, ...] = ()
    rejected: tuple[str, ...] = ()
    created: str = ""
    version: int = CALIBRATION_VERSION

    @property
    def rms_deg(self) -> float:
        """RMS residual angle, degrees."""
        return float(np.sqrt(np.mean(self.residuals_deg ** 2)))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready content."""
        return {
            "version": self.version, "kind": "impep.camera_imu_calibration",
            "created": self.created, "camera": self.camera,
            "quaternion_wxyz": self.quaternion.tolist(),
            "rotation_camera_from_imu": self.rotation.tolist(),
            "rotation_ego_from_imu": self.rotation_ego_from_imu.tolist(),
            "residuals_deg": self.residuals_deg.tolist(), "rms_deg": self.rms_deg,
            "max_deg": float(self.residuals_deg.max()),
            "v_imu": self.v_imu.tolist(), "v_cam": self.v_cam.tolist(),
            "frame_names": list(self.frame_names), "rejected": list(self.rejected),
        }

    def save(self, path: str | Path, *, overwrite: bool = False) -> Path:
        """Write the JSON file (whole, renamed into place; an existing file is replaced only
        with ``overwrite=True``, else :class:`DataError`)."""
        return atomic_write_bytes(path, (json.dumps(self.to_dict(), indent=2) + "\n").encode(),
                                  overwrite=overwrite)


def load_camera_imu_calibration(path: str | Path) -> CameraImuCalibration:
    """Read a camera-IMU calibration file.

    Raises
    ------
    DataError
        If the file is missing, of another kind or version, or malformed.
    """
    path = Path(path)
    data = _read_json(path, "impep.camera_imu_calibration")
    try:
        n = len(data["residuals_deg"])
        return CameraImuCalibration(
            camera=str(data["camera"]), quaternion=_array(data, "quaternion_wxyz", (4,), path),
            rotation=_array(data, "rotation_camera_from_imu", (3, 3), path),
            rotation_ego_from_imu=_array(data, "rotation_ego_from_imu", (3, 3), path),
            residuals_deg=_array(data, "residuals_deg", (n,), path),
            v_imu=_array(data, "v_imu", (n, 3), path), v_cam=_array(data, "v_cam", (n, 3), path),
            frame_names=tuple(data.get("frame_names", ())),
            rejected=tuple(data.get("rejected", ())), created=str(data.get("created", "")),
            version=int(data["version"]))
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, DataError):
            raise
        raise DataError(f"malformed camera-IMU calibration ({type(exc).__name__}: {exc})",
                        path=str(path)) from None


def calibrate_camera_imu(stereo: StereoCalibration, images: Sequence[np.ndarray],
                         accels: Sequence[np.ndarray], spec: ChessboardSpec, *,
                         camera: Literal["left", "right"] = "right",
                         vertical_lines: Literal["columns", "rows"] = "columns",
                         gravity_tolerance: float = 0.02,
                         frame_names: Sequence[str] | None = None) -> CameraImuCalibration:
    """Boresight rotation between the IMU and a camera from vertical-chessboard frames.

    Fig. 4.9's steps: for each frame, the board (placed vertically, at a different position and
    orientation each time) is detected in ``camera``'s raw image and its vertical vanishing
    direction computed (:func:`vertical_from_corners`); the IMU's specific-force reading(s) at
    that moment give the IMU vertical (:func:`gravity_vertical`); the rotation maximising
    eq. 4.7 is found by :func:`impep.models.calibration.rotation_from_verticals` (eq. 4.8).

    Parameters
    ----------
    stereo : StereoCalibration
        Intrinsics of the cameras (and the rectification, to express the result in the
        egocentric frame).
    images : sequence of ndarray
        Raw images of ``camera``, uint8.
    accels : sequence of array_like
        Per frame, the IMU specific force (3,) or a short burst (n, 3) at rest, m/s^2.
    spec : ChessboardSpec
        The target.
    camera : {"right", "left"}
        Which camera the images come from.
    vertical_lines : {"columns", "rows"}
        Which lines of corners were vertical.
    gravity_tolerance : float
        Relative tolerance on the magnitude of the IMU reading.
    frame_names : sequence of str or None
        Names for the report.

    Raises
    ------
    ConfigError
        If the inputs differ in length, or fewer than 2 frames are usable (the rotation needs
        two non-parallel verticals).
    """
    if camera not in ("left", "right"):
        raise ConfigError(f"camera must be 'left' or 'right', got {camera!r}")
    if len(images) != len(accels):
        raise ConfigError(f"got {len(images)} images and {len(accels)} IMU readings")
    names = list(frame_names) if frame_names is not None else [
        f"frame-{k:03d}" for k in range(len(images))]
    k_mat = stereo.camera_matrix_right if camera == "right" else stereo.camera_matrix_left
    dist = stereo.dist_right if camera == "right" else stereo.dist_left
    v_imu, v_cam, used, rejected = [], [], [], []
    for name, image, accel in zip(names, images, accels, strict=True):
        up = gravity_vertical(accel, tolerance=gravity_tolerance)
        if up is None:
            rejected.append(f"{name}: IMU not at rest (|a| differs from g by more than "
                            f"{100 * gravity_tolerance:g} %)")
            continue
        corners = find_chessboard(image, spec)
        if corners is None:
            rejected.append(f"{name}: chessboard not found")
            continue
        vertical, _rms = vertical_from_corners(corners, spec, k_mat, dist,
                                               vertical_lines=vertical_lines)
        v_imu.append(up)
        v_cam.append(vertical)
        used.append(name)
    if len(used) < 2:
        raise ConfigError(f"only {len(used)} usable frame(s) of {len(names)}; the camera-IMU "
                          f"rotation needs at least 2 with different board orientations "
                          f"(rejected: {'; '.join(rejected) or 'none'})")
    quaternion, rotation, residuals = rotation_from_verticals(np.asarray(v_imu),
                                                             np.asarray(v_cam))
    ego = stereo.rotation_ego_from_camera(camera) @ rotation
    return CameraImuCalibration(
        camera=camera, quaternion=quaternion, rotation=rotation, rotation_ego_from_imu=ego,
        residuals_deg=np.degrees(residuals), v_imu=np.asarray(v_imu), v_cam=np.asarray(v_cam),
        frame_names=tuple(used), rejected=tuple(rejected),
        created=_dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"))

