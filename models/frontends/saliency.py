"""Visual saliency front-end: conspicuity maps and their projection on the BVM (thesis sec. 5.3.1).

Sec. 5.3.1 builds the conspicuity maps ``Q_C^i = P([S_C^i = 1] | Z_j^i C)`` in two steps:

1. a single-channel image with values in [0, 1] from the right (dominant) camera -- a dense
   conspicuity map normalised as in Itti et al. (1998), or Gaussians of given spread centred on
   sparse points of interest such as detected faces;
2. every pixel of that map with a stereo depth projects along its line of sight onto its
   log-spherical cell; where several pixels land in one cell only the highest value is kept.

This module provides three maps (all ``(H, W)`` float32 in [0, 1]) and step 2:

- :func:`flow_conspicuity` -- dense optical-flow magnitude between two frames (OpenCV's DIS flow,
  Kroeger et al. 2016, in place of the thesis's CUDA Bayesian multi-scale differential flow);
- :func:`face_conspicuity` -- Viola-Jones face detection with the Haar cascades shipped inside
  OpenCV (``cv2.data.haarcascades``, as the thesis used), each face a Gaussian;
- :func:`itti_koch_conspicuity` -- Itti, Koch & Niebur's intensity, colour-opponency and
  orientation channels (Gaussian pyramids, centre-surround differences, the normalisation
  operator N) built from OpenCV primitives (``cv2.saliency`` is not in opencv-python-headless);
- :func:`project_to_grid` -- step 2, giving ``Q_C`` with the BVM's shape.

The auditory conspicuity map is :func:`impep.models.sensors.audition.sound_source_map` (sec. 5.3.2).

Examples
--------
>>> import numpy as np
>>> previous = np.zeros((120, 160), np.uint8); previous[40:60, 40:60] = 255
>>> current = np.roll(previous, 4, axis=1)             # the square moved 4 pixels right
>>> q = flow_conspicuity(previous, current)
>>> bool(q[50, 50] > 0.5 and q[100, 140] < 0.05)
True
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from impep.models.bvm import BVMConfig
from impep.models.camera import StereoCameraModel, View
from impep.models.errors import ConfigError, DataError, check_range
from impep.models.frontends.stereo import to_grey

__all__ = [
    "FaceDetection",
    "flow_conspicuity",
    "face_conspicuity",
    "detect_faces",
    "itti_koch_conspicuity",
    "project_to_grid",
    "gaussian_spots",
]

_DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


def flow_conspicuity(previous, current, *, preset: str = "fast",
                     min_full_scale_px: float = 1.0, return_flow: bool = False):
    """Optical-flow-magnitude conspicuity between two frames of the right camera.

    The dense flow (pixels per frame) of OpenCV's DIS method is reduced to its magnitude and
    normalised as ``|v| / max(max |v|, min_full_scale_px)``: the fastest motion in the frame
    maps to 1, and a scene whose fastest motion is slower than ``min_full_scale_px`` (sensor
    noise, a still scene) stays near 0 instead of being blown up to full scale.

    Parameters
    ----------
    previous, current : array_like (H, W) or (H, W, 3)
        Consecutive frames (grey or RGB; see :func:`impep.models.frontends.stereo.to_grey`).
    preset : {"ultrafast", "fast", "medium"}
        DIS speed/quality preset.
    min_full_scale_px : float
        Smallest flow magnitude (pixels per frame) that maps to 1, > 0.
    return_flow : bool
        Also return the flow field ``(H, W, 2)`` (``u``, ``v`` in pixels).

    Returns
    -------
    ndarray (H, W) float32 in [0, 1] (and the flow when ``return_flow``)

    Raises
    ------
    ConfigError
        For frames of different shapes or a bad preset.
    """
    if preset not in _DIS_PRESETS:
        raise ConfigError(f"preset must be one of {sorted(_DIS_PRESETS)}, got {preset!r}")
    check_range("min_full_scale_px", min_full_scale_px, low=0.0, low_inclusive=False)
    a, b = to_grey(previous, "previous"), to_grey(current, "current")
    if a.shape != b.shape:
        raise ConfigError(f"previous and current frames differ in shape: {a.shape} vs {b.shape}")
    dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[preset])
    flow = dis.calc(a, b, None)
    magnitude = np.hypot(flow[..., 0], flow[..., 1])
    scale = max(float(magnitude.max()), float(min_full_scale_px))
    conspicuity = np.clip(magnitude / scale, 0.0, 1.0).astype(np.float32)
    return (conspicuity, flow) if return_flow else conspicuity


@dataclass(frozen=True)
class FaceDetection:
    """One detected face: the box in pixels (``x``, ``y`` top-left; ``width``, ``height``)."""

    x: int
    y: int
    width: int
    height: int

    @property
    def centre(self) -> tuple[float, float]:
        """Centre ``(u, v)`` of the box (pixels)."""
        return (self.x + (self.width - 1) / 2.0, self.y + (self.height - 1) / 2.0)


@lru_cache(maxsize=8)
def _cascade(name: str) -> cv2.CascadeClassifier:
    """A Haar cascade shipped with OpenCV, loaded once (read-only afterwards)."""
    path = name if os.path.isabs(name) else os.path.join(cv2.data.haarcascades, name)
    if not os.path.exists(path):
        raise DataError(f"Haar cascade not found (install opencv-python-headless>=4.10): {name}",
                        path=path)
    classifier = cv2.CascadeClassifier(path)
    if classifier.empty():
        raise DataError("not a Haar cascade file", path=path)
    return classifier


def detect_faces(image, *, cascade: str = "haarcascade_frontalface_default.xml",
                 scale_factor: float = 1.1, min_neighbors: int = 5,
                 min_size_px: int = 24) -> tuple[FaceDetection, ...]:
    """Faces in an image by the Viola-Jones detector with an OpenCV Haar cascade.

    Parameters
    ----------
    image : array_like (H, W) or (H, W, 3)
        Grey or RGB image.
    cascade : str
        File name inside ``cv2.data.haarcascades`` (or an absolute path).
    scale_factor : float
        Image pyramid step of the detector, > 1.
    min_neighbors : int
        Overlapping detections needed to keep one (higher: fewer false positives).
    min_size_px : int
        Smallest face side searched (pixels).

    Returns
    -------
    tuple of FaceDetection
        Largest first.

    Raises
    ------
    DataError
        If the cascade file is missing.
    """
    check_range("scale_factor", scale_factor, low=1.0, low_inclusive=False)
    check_range("min_neighbors", min_neighbors, low=0)
    check_range("min_size_px", min_size_px, low=1)
    grey = cv2.equalizeHist(to_grey(image))
    boxes = _cascade(cascade).detectMultiScale(grey, scaleFactor=scale_factor,
                                                minNeighbors=int(min_neighbors),
                                                minSize=(int(min_size_px), int(min_size_px)))
    faces = [FaceDetection(int(x), int(y), int(w), int(h)) for x, y, w, h in
             np.reshape(boxes, (-1, 4))]
    return tuple(sorted(faces, key=lambda f: -f.width * f.height))


def gaussian_spots(shape: tuple[int, int], centres, sigmas_px) -> np.ndarray:
    """Conspicuity of sparse points of interest: the maximum of unit-height Gaussians.

    ``Q(u, v) = max_k exp(-((u - u_k)^2 + (v - v_k)^2) / (2 sigma_k^2))`` -- each point of
    interest is certain at its centre (1) and the map stays in [0, 1] where spots overlap
    (sec. 5.3.1, step 1).

    Parameters
    ----------
    shape : (H, W)
        Image size.
    centres : sequence of (u, v)
        Spot centres in pixels.
    sigmas_px : float or sequence of float
        Standard deviation of each spot (pixels), > 0.
    """
    h, w = (int(s) for s in shape)
    out = np.zeros((h, w), dtype=np.float32)
    centres = np.reshape(np.asarray(centres, dtype=float), (-1, 2))
    sigmas = np.broadcast_to(np.asarray(sigmas_px, dtype=float), (len(centres),))
    if np.any(sigmas <= 0):
        raise ConfigError(f"sigmas_px must be > 0, got {sigmas.tolist()}")
    u = np.arange(w, dtype=np.float32)[None, :]
    v = np.arange(h, dtype=np.float32)[:, None]
    for (uc, vc), sigma in zip(centres, sigmas, strict=True):
        spot = np.exp(-((u - uc) ** 2 + (v - vc) ** 2) / (2.0 * sigma * sigma))
        np.maximum(out, spot.astype(np.float32), out=out)
    return out


def face_conspicuity(image, *, sigma_per_width: float = 0.5, **detector):
    """Face conspicuity: a Gaussian on every detected face (sec. 5.3.1, step 1).

    Parameters
    ----------
    image : array_like (H, W) or (H, W, 3)
        The right camera's image.
    sigma_per_width : float
        Spread of each face's Gaussian as a fraction of the face box width, > 0.
    **detector
        Options of :func:`detect_faces`.

    Returns
    -------
    conspicuity : ndarray (H, W) float32 in [0, 1]
    faces : tuple of FaceDetection
    """
    check_range("sigma_per_width", sigma_per_width, low=0.0, low_inclusive=False)
    faces = detect_faces(image, **detector)
    shape = np.asarray(image).shape[:2]
    conspicuity = gaussian_spots(shape, [f.centre for f in faces],
                                 [sigma_per_width * f.width for f in faces])
    return conspicuity, faces


def itti_koch_conspicuity(image, *, centre_levels: tuple[int, ...] = (2, 3, 4),
                          surround_deltas: tuple[int, ...] = (3, 4),
                          return_channels: bool = False):
    """Itti-Koch-Niebur (1998) saliency of an image, normalised to [0, 1].

    Intensity ``I = (r + g + b) / 3``; colour opponency ``RG = R - G`` and ``BY = B - Y`` with
    the broadly tuned ``R = r - (g + b)/2``, ``G = g - (r + b)/2``, ``B = b - (r + g)/2``,
    ``Y = (r + g)/2 - |r - g|/2 - b`` (negative values set to 0; r, g, b normalised by I where
    ``I`` exceeds a tenth of its maximum); orientation from Gabor filters at 0, 45, 90 and 135
    degrees of the intensity pyramid. Each feature's Gaussian pyramid (``cv2.pyrDown``, 9
    levels) gives centre-surround maps ``|F(c) - F(s)|`` for centre levels ``c`` and surrounds
    ``s = c + delta``; every map passes the normalisation operator N (scale to [0, 1], then
    multiply by ``(1 - mean of the other local maxima)^2``), the maps of a feature are summed at
    level 4 into its conspicuity map, and the saliency is the mean of the N-normalised
    intensity, colour and orientation conspicuities, resized to the image and divided by its
    maximum. A grey image has no colour channel.

    Parameters
    ----------
    image : array_like (H, W) or (H, W, 3)
        Grey or RGB image (uint8, or float in [0, 1]).
    centre_levels, surround_deltas : tuple of int
        Pyramid levels of the centres and the centre-surround level differences.
    return_channels : bool
        Also return the per-channel conspicuity maps (at level 4).

    Returns
    -------
    ndarray (H, W) float32 in [0, 1] (and a dict of channel maps when ``return_channels``)

    Raises
    ------
    ConfigError
        If the image is too small for the pyramid.
    """
    rgb = _as_rgb_float(image)
    h, w = rgb.shape[:2]
    deepest = max(centre_levels) + max(surround_deltas)
    if min(h, w) >> deepest < 1:
        raise ConfigError(f"an image of {w}x{h} pixels is too small for pyramid level "
                          f"{deepest}; use at least {2 ** deepest} pixels per side")
    intensity = rgb.mean(axis=2)
    features: dict[str, list[np.ndarray]] = {"intensity": [intensity]}
    grey_input = bool(np.allclose(rgb[..., 0], rgb[..., 1]) and np.allclose(rgb[..., 1],
                                                                              rgb[..., 2]))
    if not grey_input:
        r, g, b = (rgb[..., i] for i in range(3))
        lit = intensity > 0.1 * intensity.max()
        norm = np.where(lit, intensity, 1.0)
        r, g, b = (np.where(lit, c / norm, 0.0) for c in (r, g, b))
        red = np.maximum(r - (g + b) / 2, 0)
        green = np.maximum(g - (r + b) / 2, 0)
        blue = np.maximum(b - (r + g) / 2, 0)
        yellow = np.maximum((r + g) / 2 - np.abs(r - g) / 2 - b, 0)
        features["colour_rg"] = [red - green]
        features["colour_by"] = [blue - yellow]
    pyramids = {name: _pyramid(maps[0], deepest) for name, maps in features.items()}
    thetas = (0.0, 45.0, 90.0, 135.0)
    orientation = {theta: [cv2.filter2D(level, cv2.CV_32F, _gabor(theta))
                           for level in pyramids["intensity"]] for theta in thetas}
    target = pyramids["intensity"][4].shape[::-1]

    def across_scales(pyramid) -> np.ndarray:
        total = np.zeros(target[::-1], dtype=np.float32)
        for c in centre_levels:
            for delta in surround_deltas:
                centre = pyramid[c]
                surround = cv2.resize(pyramid[c + delta], centre.shape[::-1],
                                      interpolation=cv2.INTER_LINEAR)
                contrast = np.abs(centre - surround)
                total += cv2.resize(_normalise(contrast), target, interpolation=cv2.INTER_AREA)
        return total

    channels = {"intensity": across_scales(pyramids["intensity"])}
    if not grey_input:
        channels["colour"] = across_scales(pyramids["colour_rg"]) + across_scales(
            pyramids["colour_by"])
    channels["orientation"] = sum((_normalise(across_scales(orientation[t])) for t in thetas),
                                  np.zeros(target[::-1], dtype=np.float32))
    combined = sum(_normalise(c) for c in channels.values()) / len(channels)
    saliency = cv2.resize(combined.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    peak = float(saliency.max())
    saliency = np.clip(saliency / peak, 0.0, 1.0) if peak > 0 else np.zeros_like(saliency)
    saliency = saliency.astype(np.float32)
    return (saliency, channels) if return_channels else saliency


def project_to_grid(cfg: BVMConfig, conspicuity, depth, camera: StereoCameraModel,
                    view: View = "right") -> np.ndarray:
    """Step 2 of sec. 5.3.1: a conspicuity map projected on the log-spherical grid -> ``Q_C``.

    Every pixel of ``view`` with a finite depth and a finite conspicuity goes to the cell of
    its scene point (``(rho, theta, phi)`` from the depth through eq. 4.4); where several pixels
    land in one cell only the highest value is kept. Cells no pixel reaches get 0 (no evidence
    of saliency), as do pixels outside the grid.

    A choice where the thesis is ambiguous: sec. 5.3.1 says that "if two or more different
    saliency values are projected throughout the same direction, only the highest saliency
    value is used", but not which distance cells of that direction then carry it. Here each
    pixel's value stays at its own depth and the maximum is taken per *cell*: two pixels of one
    direction cell ``(i, j)`` at different depths (a face at 1.5 m before a wall at 3 m) keep
    their own values in their own distance cells, and only pixels meeting in the same cell are
    reduced to the highest. This keeps ``Q_C`` a statement about the cell that was seen, the
    occupied cell the gaze posterior (eq. 5.5) is combined with; a per-direction maximum
    spread over every distance cell of the direction would mark as salient the free space in
    front of the face and the wall behind it. The test
    ``test_projection_keeps_the_maximum_per_cell_not_per_direction`` pins this down.

    Parameters
    ----------
    cfg : BVMConfig
        The BVM grid.
    conspicuity : array_like (H, W)
        Values in [0, 1] (NaN ignored).
    depth : array_like (H, W)
        Depth map of ``view`` (Z in metres, NaN where unknown); for the right camera's maps use
        :meth:`impep.models.frontends.stereo.StereoMeasurement.depth_in_view` (``"right"``).
    camera : StereoCameraModel
        The rig.
    view : {"left", "right", "cyclopean"}
        The view the maps belong to (right: the dominant eye of sec. 5.3.1).

    Returns
    -------
    ndarray, float32, shape ``cfg.shape``
        ``Q_C`` in [0, 1].

    Raises
    ------
    ConfigError
        If the maps' shapes differ from the camera's or the conspicuity leaves [0, 1].

    Examples
    --------
    >>> import numpy as np
    >>> from impep.models.bvm import BVMConfig
    >>> from impep.models.camera import StereoCameraModel
    >>> cfg = BVMConfig(n_distance=10, rho_min=0.5, rho_max=5.0, d_theta_deg=5, d_phi_deg=5)
    >>> cam = StereoCameraModel(width=64, height=48, focal_px=60.0)
    >>> q = np.zeros((48, 64)); q[24, 32] = 0.9; q[24, 33] = 0.4   # two pixels, one cell
    >>> grid = project_to_grid(cfg, q, np.full((48, 64), 2.0), cam)
    >>> round(float(grid.max()), 6), grid.shape == cfg.shape
    (0.9, True)
    """
    q = np.asarray(conspicuity, dtype=np.float32)
    z = np.asarray(depth, dtype=np.float64)
    expected = (camera.height, camera.width)
    for name, value in (("conspicuity", q), ("depth", z)):
        if value.shape != expected:
            raise ConfigError(f"{name} must have shape {expected} for this camera, got "
                              f"{value.shape}")
    finite = np.isfinite(q)
    if np.any(q[finite] < 0.0) or np.any(q[finite] > 1.0):
        raise ConfigError("conspicuity must lie in [0, 1]")
    rho, theta, phi = camera.spherical_from_depth(z, view=view)
    k, i, j = cfg.cell_index(rho, theta, phi)
    keep = finite & np.isfinite(z) & (z > 0) & (np.asarray(k) >= 0)
    grid = np.zeros(cfg.n_cells, dtype=np.float32)
    flat = np.ravel_multi_index((np.asarray(k)[keep], np.asarray(i)[keep], np.asarray(j)[keep]),
                                cfg.shape)
    np.maximum.at(grid, flat, q[keep])
    return grid.reshape(cfg.shape)


# -- helpers ----------------------------------------------------------------------------------


def _as_rgb_float(image) -> np.ndarray:
    a = np.asarray(image)
    if a.ndim == 2:
        grey = to_grey(a).astype(np.float32) / 255.0
        return np.repeat(grey[..., None], 3, axis=2)
    if a.ndim == 3 and a.shape[2] in (3, 4):
        rgb = a[..., :3]
        if rgb.dtype == np.uint8:
            return rgb.astype(np.float32) / 255.0
        if np.issubdtype(rgb.dtype, np.floating):
            if rgb.size and (rgb.min() < 0.0 or rgb.max() > 1.0 or not np.all(np.isfinite(rgb))):
                raise ConfigError("a floating-point image must lie in [0, 1]")
            return rgb.astype(np.float32)
        if rgb.dtype == np.uint16:
            return rgb.astype(np.float32) / 65535.0
    raise ConfigError(f"image must be (H, W) grey or (H, W, 3) RGB of uint8, uint16 or float in "
                      f"[0, 1], got shape {a.shape} and dtype {a.dtype}")


def _pyramid(image: np.ndarray, depth: int) -> list[np.ndarray]:
    levels = [image.astype(np.float32)]
    for _ in range(depth):
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


@lru_cache(maxsize=8)
def _gabor(theta_deg: float) -> np.ndarray:
    # Itti et al. use Gabor pyramids; wavelength 4 px and sigma 2 px at each pyramid level
    return cv2.getGaborKernel((9, 9), sigma=2.0, theta=np.radians(theta_deg), lambd=4.0,
                              gamma=1.0, psi=0.0).astype(np.float32)


def _normalise(feature: np.ndarray) -> np.ndarray:
    """Itti et al.'s N(.): scale to [0, 1], then weight by (1 - mean of the other maxima)^2.

    A map with one strong peak keeps its weight, a map with many comparable peaks is
    suppressed. Local maxima are the pixels equal to the maximum of their 3x3 neighbourhood
    and above a tenth of the map's range.
    """
    f = feature.astype(np.float32)
    low, high = float(f.min()), float(f.max())
    if high - low <= 1e-12:
        return np.zeros_like(f)
    f = (f - low) / (high - low)
    peaks = (f == cv2.dilate(f, np.ones((3, 3), np.uint8))) & (f > 0.1)
    values = f[peaks]
    others = values[values < 1.0]
    mean_other = float(others.mean()) if others.size else 0.0
    return f * (1.0 - mean_other) ** 2
