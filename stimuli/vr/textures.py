"""Procedural surface textures for the virtual rooms (stereo matching needs texture).

A rectified stereo matcher (sec. 2.2.2, the ``impep.models.frontends.stereo`` front-end) finds
disparities only where the image has texture, and finds wrong ones where a pattern repeats, so
every surface of a virtual room carries band-limited value noise: alone (``"noise"``) or mixed
over a checker, stripes or a plain colour. People's heads carry the photographic face of
``skimage.data.astronaut()`` (bundled with scikit-image) so that face detection (sec. 5.3.1,
OpenCV's Haar cascade) works on rendered images.

Patterns are looked up in texture *stacks*: one image at several blur levels (a mip-map kept at
full resolution so every level shares one index arithmetic). Each pixel reads the level whose
blur matches its footprint on the surface (``distance / (f * |cos(incidence)|)`` metres), so a
distant or grazing surface shows the local mean of its pattern instead of aliased speckle that
would differ between the two cameras. Lookups are bilinear and fully vectorised.

Examples
--------
>>> import numpy as np
>>> from impep.stimuli.vr.scene import Material
>>> rgb = albedo(Material(pattern="checker", colour=(1, 1, 1), colour2=(0, 0, 0), noise=0.0,
...                       scale_m=1.0), np.array([0.5, 1.5]), np.array([0.5, 0.5]),
...              footprint=np.full(2, 1e-3))
>>> [round(float(c), 6) for c in rgb[:, 0]]
[1.0, 0.0]
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .scene import Material

__all__ = [
    "TextureStack",
    "MaterialTable",
    "noise_stack",
    "face_stack",
    "shade",
    "albedo",
    "face_albedo",
    "NOISE_TEXELS_PER_FEATURE",
]

NOISE_TEXELS_PER_FEATURE = 8.0
_NOISE_SIZE = 256
_NOISE_LEVELS = 7


@dataclass(frozen=True)
class TextureStack:
    """An image at ``levels`` blur levels, shape ``(levels, height, width, channels)``.

    Level ``L`` is the image low-passed to a resolution of ``2**L`` texels (a mip-map kept at
    full size). ``wrap`` selects periodic (tiles) or clamped (photos) addressing.
    """

    data: np.ndarray
    wrap: bool = True

    @property
    def levels(self) -> int:
        """Number of blur levels."""
        return self.data.shape[0]

    def sample(self, x, y, level, *, flat=None):
        """Bilinear lookup at texel coordinates ``(x, y)`` of integer ``level`` per point.

        ``flat`` may give the texels already reshaped to ``(-1, channels)``.

        Returns
        -------
        ndarray, shape (n, channels)
        """
        xp = np
        n_levels, height, width, channels = self.data.shape
        if flat is None:
            flat = xp.asarray(self.data.reshape(-1, channels))
        x0 = xp.floor(x)
        y0 = xp.floor(y)
        fx = (x - x0)[:, None]
        fy = (y - y0)[:, None]
        x0 = x0.astype(xp.int32)
        y0 = y0.astype(xp.int32)
        if self.wrap and width & (width - 1) == 0 and height & (height - 1) == 0:
            xs = (x0 & (width - 1), (x0 + 1) & (width - 1))
            ys = (y0 & (height - 1), (y0 + 1) & (height - 1))
        elif self.wrap:
            xs = (xp.mod(x0, width), xp.mod(x0 + 1, width))
            ys = (xp.mod(y0, height), xp.mod(y0 + 1, height))
        else:
            xs = (xp.clip(x0, 0, width - 1), xp.clip(x0 + 1, 0, width - 1))
            ys = (xp.clip(y0, 0, height - 1), xp.clip(y0 + 1, 0, height - 1))
        base = xp.clip(level, 0, n_levels - 1).astype(xp.int32) * (height * width)
        row0 = base + ys[0] * width
        row1 = base + ys[1] * width
        a, b = (_take(xp, flat, row0 + x) for x in xs)
        c, d = (_take(xp, flat, row1 + x) for x in xs)
        top = a + fx * (b - a)
        bottom = c + fx * (d - c)
        return top + fy * (bottom - top)


def _take(xp, table, index):
    # rows of a small table by index (NumPy's take is much faster than fancy indexing)
    return table.take(index, axis=0)


def _periodic_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    # Gaussian low-pass by FFT, exactly periodic (a tile stays seamless at every level).
    if sigma <= 0:
        return image
    fy = np.fft.fftfreq(image.shape[0])[:, None]
    fx = np.fft.rfftfreq(image.shape[1])[None, :]
    gain = np.exp(-2.0 * (np.pi * sigma) ** 2 * (fx**2 + fy**2))
    return np.fft.irfft2(np.fft.rfft2(image, axes=(0, 1)) * gain[..., None] if image.ndim == 3
                         else np.fft.rfft2(image) * gain, s=image.shape[:2], axes=(0, 1))


@lru_cache(maxsize=1)
def noise_stack() -> TextureStack:
    """The shared tileable value-noise texture (fixed seed, so renders are reproducible).

    Fractal (1/f amplitude) noise between 2 texels and 64 texels, with most contrast at about
    :data:`NOISE_TEXELS_PER_FEATURE` texels per blob; values mapped to [0, 1] by their
    cumulative distribution (uniform histogram, full contrast).
    """
    rng = np.random.default_rng(20100101)
    spectrum = np.fft.rfft2(rng.standard_normal((_NOISE_SIZE, _NOISE_SIZE)))
    fy = np.fft.fftfreq(_NOISE_SIZE)[:, None]
    fx = np.fft.rfftfreq(_NOISE_SIZE)[None, :]
    f = np.hypot(fx, fy)
    peak = 1.0 / (2 * NOISE_TEXELS_PER_FEATURE)
    band = (f >= 1.0 / 64) & (f <= 0.5)
    shaped = np.where(band, 1.0 / np.maximum(f, peak), 0.0)
    tile = np.fft.irfft2(spectrum * shaped, s=(_NOISE_SIZE, _NOISE_SIZE))
    ranks = np.argsort(np.argsort(tile.ravel()))
    tile = ((ranks + 0.5) / ranks.size).reshape(tile.shape)
    levels = [tile if level == 0 else 0.5 + (_periodic_blur(tile, 0.5 * 2.0**level) - 0.5)
              for level in range(_NOISE_LEVELS)]
    return TextureStack(np.stack(levels)[..., None].astype(np.float32), wrap=True)


# The head in skimage.data.astronaut() (512 x 512), cropped to rows 0..208 and columns
# 144..306: centre and half-extents (pixels, in the crop) of the ellipse that maps onto a
# head's front half (hair top to chin, ear to ear).
_FACE_CROP = (slice(0, 208), slice(144, 306))
_FACE_CENTRE = (105.0, 81.0)  # row, column
_FACE_HALF = (95.0, 75.0)


@lru_cache(maxsize=1)
def face_stack() -> TextureStack:
    """The astronaut's head from scikit-image (RGB in [0, 1]) at five blur levels."""
    import cv2
    from skimage import data

    image = np.ascontiguousarray(data.astronaut()[_FACE_CROP]).astype(np.float32) / 255.0
    levels = [image]
    for level in range(1, 5):
        sigma = 0.5 * 2.0**level
        levels.append(cv2.GaussianBlur(image, (0, 0), sigmaX=sigma, sigmaY=sigma,
                                       borderType=cv2.BORDER_REPLICATE))
    return TextureStack(np.stack(levels), wrap=False)


def _level(footprint, texel_m, n_levels: int):
    # the blur level whose texel matches the pixel footprint: round(log2(footprint / texel))
    # = floor(log2(sqrt(2) * ratio)), read off the float's binary exponent (frexp gives
    # floor(log2(x)) + 1), several times cheaper than a logarithm
    ratio = np.maximum(np.asarray(footprint / texel_m) * np.float32(np.sqrt(2.0)), 1e-30)
    return np.clip(np.frexp(ratio)[1] - 1, 0, n_levels - 1).astype(np.int32)


def _square_wave(x, width):
    # Box-filtered square wave (period 2, value 1 on [0, 1)), averaged over a footprint of
    # ``width`` (same units as x), so distant checkers fade to grey instead of aliasing.
    xp = np

    def integral(t):
        periods = xp.floor(t * 0.5)
        return periods + xp.clip(t - 2.0 * periods, 0.0, 1.0)

    w = xp.maximum(width, 1e-6)
    return (integral(x + 0.5 * w) - integral(x - 0.5 * w)) / w


_PATTERNS = {"noise": 0, "checker": 1, "stripes": 2, "plain": 3, "face": 4}


@dataclass(frozen=True)
class MaterialTable:
    """The materials of one frame as arrays, so every pixel is shaded in one vectorised pass.

    Built by :meth:`from_materials`; ``index_of[material]`` is a material's row.
    """

    materials: tuple[Material, ...]
    pattern: np.ndarray
    scale: np.ndarray
    noise: np.ndarray
    colour: np.ndarray
    colour2: np.ndarray

    @staticmethod
    def from_materials(materials) -> MaterialTable:
        """A table of the distinct ``materials`` (in first-seen order)."""
        unique = tuple(dict.fromkeys(materials))
        colour = np.array([m.colour for m in unique], dtype=np.float32).reshape(-1, 3)
        colour2 = np.array([0.35 * np.asarray(m.colour) if m.colour2 is None else m.colour2
                            for m in unique], dtype=np.float32).reshape(-1, 3)
        return MaterialTable(
            materials=unique,
            pattern=np.array([_PATTERNS[m.pattern] for m in unique], dtype=np.int8),
            scale=np.array([m.scale_m for m in unique], dtype=np.float32),
            noise=np.array([m.noise for m in unique], dtype=np.float32),
            colour=colour,
            colour2=colour2,
        )

    @property
    def index_of(self) -> dict[Material, int]:
        """Row of each material."""
        return {m: i for i, m in enumerate(self.materials)}


def shade(table, index, u, v, footprint, *, noise_flat=None):
    """Reflectance of surface points whose materials are rows ``index`` of ``table``.

    The ``"face"`` pattern is not evaluated here (it needs the head's
    local geometry; see :func:`face_albedo`); its rows come out as plain ``colour``.

    Parameters
    ----------
    table : MaterialTable or tuple
        The materials, or its arrays ``(pattern, scale, noise, colour, colour2)``.
    index : ndarray of int, shape (n,)
        Material row per point.
    u, v : ndarray, shape (n,)
        Surface coordinates, metres.
    footprint : ndarray, shape (n,)
        Pixel size on the surface, metres.

    Returns
    -------
    ndarray, shape (n, 3), float32
    """
    xp = np
    if isinstance(table, MaterialTable):
        table = (table.pattern, table.scale, table.noise, table.colour, table.colour2)
    patterns, scales, amounts, colours, colours2 = (xp.asarray(a) for a in table)
    pattern = _take(xp, patterns, index)
    scale = _take(xp, scales, index)
    is_noise = pattern == 0
    # the noise pattern uses blobs of scale_m; the others carry finer noise (scale_m / 3)
    texel = xp.where(is_noise, scale, scale / 3.0) / NOISE_TEXELS_PER_FEATURE
    stack = noise_stack()
    fine = stack.sample(u / texel, v / texel, _level(footprint, texel, stack.levels),
                        flat=noise_flat)[:, 0]
    checker, stripes = pattern == 1, pattern == 2
    if checker.any() or stripes.any():
        width = footprint / scale
        a = _square_wave(u / scale, width)
        b = _square_wave(v / scale, width) if checker.any() else a
        base = xp.where(checker, a * b + (1 - a) * (1 - b), xp.where(stripes, a, 1.0))
    else:
        base = 1.0
    if is_noise.all():
        value = fine.astype(xp.float32)
    else:
        amount = _take(xp, amounts, index)
        value = xp.where(is_noise, fine, (1.0 - amount) * base + amount * fine).astype(
            xp.float32)
    colour2 = _take(xp, colours2, index)
    return colour2 + value[:, None] * (_take(xp, colours, index) - colour2)


def albedo(material: Material, u: np.ndarray, v: np.ndarray, *, footprint: np.ndarray,
           local: np.ndarray | None = None, size: np.ndarray | None = None,
           hair: Material | None = None) -> np.ndarray:
    """Linear-RGB reflectance of surface points of one ``material``.

    Parameters
    ----------
    material : Material
        Pattern and colours.
    u, v : ndarray, shape (n,)
        Surface coordinates in metres (with any per-solid offset already added).
    footprint : ndarray, shape (n,)
        Size of one pixel on the surface, metres (selects the blur level).
    local, size : ndarray or None
        For the ``"face"`` pattern: local points on the head ellipsoid ``(n, 3)`` and its
        semi-axes; the front (+Z) half shows the photograph.
    hair : Material or None
        For the ``"face"`` pattern: material of the back of the head.

    Returns
    -------
    ndarray, shape (n, 3)
        Reflectance in [0, 1].
    """
    u = np.asarray(u, dtype=float)
    v = np.asarray(v, dtype=float)
    footprint = np.broadcast_to(np.asarray(footprint, dtype=float), u.shape)
    if material.pattern == "face":
        if local is None or size is None:
            raise ValueError("the face pattern needs the local points and semi-axes of the head")
        return face_albedo(local, size, footprint,
                           albedo(hair or Material(), u, v, footprint=footprint))
    table = MaterialTable.from_materials([material])
    return shade(table, np.zeros(u.shape, dtype=np.int64), u, v, footprint)


def face_albedo(local, size, footprint, back, *, flat=None):
    """Reflectance of face-textured heads at local points ``(n, 3)`` of semi-axes ``size``.

    The front half (+Z, the person's front) shows the astronaut's head photograph by planar
    projection along Z (the person's left, +X, is the photo's right); toward the ears it
    blends into ``back`` (the hair reflectance of the same points, ``(n, 3)``).
    """
    xp = np
    stack = face_stack()
    q = local / size
    row = _FACE_CENTRE[0] - q[..., 1] * _FACE_HALF[0]
    col = _FACE_CENTRE[1] - q[..., 0] * _FACE_HALF[1]
    texel = size[..., 0] / _FACE_HALF[1]
    photo = stack.sample(col, row, _level(footprint, texel, stack.levels), flat=flat)
    weight = xp.clip((q[..., 2] - 0.05) / 0.25, 0.0, 1.0)[..., None]
    return weight * photo + (1.0 - weight) * back
