"""Textured stereo images with ground-truth depth from a head pose (thesis Fig. 2.4, sec. 6.2.1).

A ray caster: one ray per pixel centre of a :class:`impep.models.camera.StereoCameraModel` view,
placed by :func:`impep.stimuli.vr.pose.camera_frames` (frontoparallel, verged, or turned by
eye-in-head gaze). Every ray gets the distance at which it leaves the room box (walls, floor,
ceiling); every solid (:mod:`impep.stimuli.vr.primitives`) is intersected analytically, but only by
the rays of the pixel rectangle its bounds cover, and a z-buffer keeps the nearest hit. The
rectangle is the intersection of two conservative bounds: the projection of the solid's
oriented bounding box (the hull of its 8 projected corners, when all are in front of the
camera) and the exact projection bound of its bounding sphere (the planes through the
camera's vertical axis that touch a sphere of radius ``r`` whose centre is at horizontal angle
``beta`` and horizontal distance ``d`` make angles ``beta +- asin(r / d)`` and project to the
columns ``u = cx - f tan(angle)``; likewise rows).

Shading is Lambertian under one directional light plus ambient light, on procedural textures
(:mod:`impep.stimuli.vr.textures`); heads show a photographic face. The *depth map* follows
:mod:`impep.models.camera`: the Z coordinate, in the view's own camera frame, of the surface point
each pixel sees (metres, NaN where nothing is seen), so that for a frontoparallel pair
``disparity = f b / depth`` holds exactly.

Implementation (float32, structure of arrays). A pixel's ray is ``o + z R (a, b, 1)`` with
``(a, b) = (-(u - cx) / f, -(v - cy) / f)``, so the ray parameter is the depth ``Z`` itself and
the z-buffer is the depth map. Three Numba kernels do the per-pixel work, each a scalar
restatement, operation by operation in float32, of the vectorised functions the rest of
:mod:`impep.stimuli.vr` uses (:func:`impep.stimuli.vr.primitives.local_intervals`,
:func:`~impep.stimuli.vr.primitives.local_surface`, :func:`impep.stimuli.vr.textures.shade`),
pinned to
them bit for bit in the tests: the room pass (where each ray leaves the room box), the solid
pass (every (pixel, solid) pair of each solid's rectangle, in solid order: entry depths into
the z-buffer, then the pairs whose depth equals the final z-buffer value write their surface
attributes, a later one overwriting an earlier one) and the shading pass (Lambertian lighting
on the material's texture, 8-bit RGB). The per-pixel NumPy passes they replace made
thousands of array temporaries per frame (twice as slow at 320x240); the kernels run on
one thread (no thread pool to contend with the machine's other work).
Faces are shaded afterwards on their pixels with :func:`face_albedo`.

Examples
--------
>>> import numpy as np
>>> from impep.models.camera import StereoCameraModel
>>> from impep.stimuli.vr.scene import scene_from_dict
>>> scene = scene_from_dict({"room": {"min_corner": [-2, 0, -1], "max_corner": [2, 3, 3]}})
>>> cam = StereoCameraModel(width=64, height=48, focal_px=60.0, baseline_m=0.1)
>>> pair = render_stereo(scene, HeadPose(position=(0.0, 1.5, 0.0)), 0.0, cam)
>>> pair.left.shape, pair.left.dtype.name
((48, 64, 3), 'uint8')
>>> round(float(pair.depth_left[24, 32]), 5)   # the far wall at Z = 3 m
3.0
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numba
import numpy as np

from impep.models.camera import StereoCameraModel
from impep.models.errors import ConfigError, check_range

from .pose import CameraFrame, HeadPose, camera_frames
from .primitives import Primitive
from .scene import Material, Scene
from .textures import NOISE_TEXELS_PER_FEATURE, MaterialTable, face_albedo, noise_stack, shade
from .world import World

__all__ = [
    "Lighting",
    "ViewRender",
    "StereoRender",
    "render_views",
    "render_view",
    "render_stereo",
    "motion_blur",
    "add_sensor_noise",
    "to_grey",
]


@dataclass(frozen=True)
class Lighting:
    """Scene lighting: ambient fraction and one directional light.

    Parameters
    ----------
    ambient : float
        Fraction of the light that is ambient (reaches every surface), in [0, 1].
    direction : tuple of float
        World direction *toward* the light (normalised internally); default from above, a
        little to the left and behind the observer, like ceiling lamps of a lab.
    exposure : float
        Brightness gain applied before 8-bit quantisation, > 0.
    """

    ambient: float = 0.45
    direction: tuple[float, float, float] = (0.3, 1.0, -0.5)
    exposure: float = 1.0

    def __post_init__(self) -> None:
        check_range("ambient", self.ambient, low=0.0, high=1.0)
        check_range("exposure", self.exposure, low=0.0, low_inclusive=False)
        norm = float(np.linalg.norm(self.direction))
        if not norm > 0:
            raise ConfigError(f"direction must be a non-zero vector, got {self.direction!r}")

    @property
    def unit_direction(self) -> np.ndarray:
        """Unit vector toward the light."""
        d = np.asarray(self.direction, dtype=float)
        return d / np.linalg.norm(d)


@dataclass(frozen=True)
class ViewRender:
    """One rendered view.

    Attributes
    ----------
    image : ndarray, (height, width, 3) uint8
        RGB image.
    depth : ndarray, (height, width) float32
        Z of the seen point in this view's camera frame, metres; NaN where nothing is seen.
    distance : ndarray, (height, width) float32
        Distance along the ray from the optical centre, metres; NaN where nothing is seen.
    labels : ndarray, (height, width) int16
        Which scene object each pixel sees: 0 the room, ``k`` the k-th entry of
        :attr:`impep.stimuli.vr.world.World.labels`, -1 nothing.
    """

    image: np.ndarray
    depth: np.ndarray
    distance: np.ndarray
    labels: np.ndarray


@dataclass(frozen=True)
class StereoRender:
    """A rendered stereo pair at time ``t`` from ``pose`` (left camera at ``X = +b/2``)."""

    t: float
    pose: HeadPose
    left_view: ViewRender
    right_view: ViewRender

    @property
    def left(self) -> np.ndarray:
        """Left RGB image."""
        return self.left_view.image

    @property
    def right(self) -> np.ndarray:
        """Right RGB image."""
        return self.right_view.image

    @property
    def depth_left(self) -> np.ndarray:
        """Ground-truth depth of the left view, metres."""
        return self.left_view.depth

    @property
    def depth_right(self) -> np.ndarray:
        """Ground-truth depth of the right view, metres."""
        return self.right_view.depth


DEFAULT_CAMERA = StereoCameraModel()
"""The default 640 x 480 pair of :mod:`impep.models.camera`."""


@dataclass(frozen=True)
class _Rays:
    """Camera-frame pixel rays ``(a, b, 1)`` (unnormalised, so the ray parameter of a point is
    its depth Z), per column and per row and for every pixel, and their lengths."""

    column: np.ndarray  # a of each column, -(u - cx) / f
    row: np.ndarray  # b of each row, -(v - cy) / f
    a: np.ndarray  # (height * width,)
    b: np.ndarray
    length: np.ndarray  # |(a, b, 1)|


@lru_cache(maxsize=8)
def _camera_rays(camera: StereoCameraModel) -> _Rays:
    column = (-(np.arange(camera.width) - camera.cx) / camera.focal_px).astype(np.float32)
    row = (-(np.arange(camera.height) - camera.cy) / camera.focal_px).astype(np.float32)
    a = np.tile(column, camera.height)
    b = np.repeat(row, camera.width)
    rays = _Rays(column, row, a, b, np.sqrt(a * a + b * b + np.float32(1.0)))
    for array in (rays.column, rays.row, rays.a, rays.b, rays.length):
        array.setflags(write=False)
    return rays


_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                    dtype=float)


def _sphere_bounds(centre: np.ndarray, radius: np.ndarray, principal: float, focal: float,
                   size: int) -> tuple[np.ndarray, np.ndarray]:
    # Pixel range [lo, hi) along one image axis that spheres may cover: the planes through the
    # camera containing the other image axis that touch a sphere whose centre sits at angle
    # beta and distance d (in the plane of this axis and the optical axis) make angles
    # beta +- asin(r / d) and project to principal - f tan(angle). A range that wraps past
    # +-90 deg is open on that side; one wholly behind the camera is empty.
    a, z = centre
    distance = np.hypot(a, z)
    inside = distance <= radius
    beta = np.arctan2(a, z)
    half = np.arcsin(np.clip(radius / np.where(inside, 1.0, distance), 0.0, 1.0))
    low, high = beta - half, beta + half
    limit = 0.5 * np.pi - 1e-9
    behind = (low >= limit) | (high <= -limit)
    first = principal - focal * np.tan(np.clip(high, -limit, limit))
    last = principal - focal * np.tan(np.clip(low, -limit, limit))
    lo = np.where(inside | (high >= limit), 0, np.floor(first) - 1)
    hi = np.where(inside | (low <= -limit), size, np.ceil(last) + 2)
    lo = np.where(behind, size, lo)
    hi = np.where(behind, 0, hi)
    return np.clip(lo, 0, size).astype(np.int64), np.clip(hi, 0, size).astype(np.int64)


def _solid_rects(camera: StereoCameraModel, frame: CameraFrame, solids: _Solids) -> np.ndarray:
    """Rows and columns ``(r0, r1, c0, c1)`` (half-open) each solid may cover, ``(P, 4)``.

    The intersection of the exact bound of the solid's bounding sphere and, when all its
    corners are in front of the camera, the hull of its oriented bounding box's projection.
    Empty rectangles (``r0 >= r1`` or ``c0 >= c1``) mark solids out of view.
    """
    centre = (solids.centre64 - frame.origin) @ frame.rotation  # camera frame, (P, 3)
    c0, c1 = _sphere_bounds((centre[:, 0], centre[:, 2]), solids.radius, camera.cx,
                            camera.focal_px, camera.width)
    r0, r1 = _sphere_bounds((centre[:, 1], centre[:, 2]), solids.radius, camera.cy,
                            camera.focal_px, camera.height)
    # the 8 box corners of every solid in the camera frame, (P, 8, 3)
    local = _CORNERS[None, :, :] * solids.size64[:, None, :]
    world = solids.centre64[:, None, :] + np.einsum("pij,pcj->pci", solids.rotation64, local)
    corners = (world - frame.origin) @ frame.rotation
    ahead = np.all(corners[..., 2] > 1e-3, axis=1)
    depth = np.where(ahead[:, None], corners[..., 2], 1.0)
    u = camera.cx - camera.focal_px * corners[..., 0] / depth
    v = camera.cy - camera.focal_px * corners[..., 1] / depth
    with np.errstate(invalid="ignore"):
        box = [np.floor(v.min(axis=1)) - 1, np.ceil(v.max(axis=1)) + 2,
               np.floor(u.min(axis=1)) - 1, np.ceil(u.max(axis=1)) + 2]
    rects = np.stack([r0, r1, c0, c1], axis=1)
    boxed = np.stack([np.clip(box[0], 0, camera.height), np.clip(box[1], 0, camera.height),
                      np.clip(box[2], 0, camera.width), np.clip(box[3], 0, camera.width)],
                     axis=1).astype(np.int64)
    rects[ahead, 0::2] = np.maximum(rects[ahead, 0::2], boxed[ahead, 0::2])
    rects[ahead, 1::2] = np.minimum(rects[ahead, 1::2], boxed[ahead, 1::2])
    return rects


_TINY32 = np.float32(1e-30)  # primitives' guard against division by zero, in float32


# Room faces (code = 2 * axis + positive side): a shift of the pattern per face, so the four
# walls do not repeat one another.
_FACE_SHIFT = np.array([[0.0, 0.0], [1.7, 0.9], [3.4, 1.8], [5.1, 2.7], [6.8, 3.6], [8.5, 4.5]],
                       dtype=np.float32)


@dataclass(frozen=True)
class _Solids:
    """The solids of one frame as float32 columns (structure of arrays), for gathers."""

    centre: np.ndarray  # (3, P)
    rotation: np.ndarray  # (3, 3, P)
    quadric: np.ndarray  # (3, P)
    slab: np.ndarray  # (3, P)
    uv_radius: np.ndarray  # (P,)
    offset: np.ndarray  # (2, P)
    row: np.ndarray  # (P,) material row (the back material's for face-textured heads)
    label: np.ndarray  # (P,)
    is_face: np.ndarray  # (P,)
    centre64: np.ndarray  # (P, 3) float64, for the screen bounds
    rotation64: np.ndarray  # (P, 3, 3)
    size64: np.ndarray  # (P, 3) half-extents of the oriented bounding box
    radius: np.ndarray  # (P,) bounding-sphere radius

    @staticmethod
    def build(primitives: Sequence[Primitive], rows: dict[Material, int]) -> _Solids:
        count = len(primitives)

        def column(values, width: int) -> np.ndarray:
            return np.array(values, dtype=np.float32).reshape(count, width).T.copy()

        face = [p.material.pattern == "face" for p in primitives]
        return _Solids(
            centre=column([p.centre for p in primitives], 3),
            rotation=column([p.rotation for p in primitives], 9).reshape(3, 3, count),
            quadric=column([p.quadric for p in primitives], 3),
            slab=column([p.slab for p in primitives], 3),
            uv_radius=column([p.uv_radius for p in primitives], 1)[0],
            offset=column([p.texture_offset for p in primitives], 2),
            row=np.array([rows[p.back_material] if f else rows[p.material]
                          for p, f in zip(primitives, face, strict=True)], dtype=np.int32),
            label=np.array([p.label for p in primitives], dtype=np.int16),
            is_face=np.array(face, dtype=bool),
            centre64=np.array([p.centre for p in primitives], dtype=float).reshape(count, 3),
            rotation64=np.array([p.rotation for p in primitives],
                                dtype=float).reshape(count, 3, 3),
            size64=np.array([p.size for p in primitives], dtype=float).reshape(count, 3),
            radius=np.array([p.bounding_radius for p in primitives], dtype=float),
        )


def _trace_view(room, frame: CameraFrame, camera: StereoCameraModel, solids: _Solids,
                face_rows: np.ndarray, near_m: float):
    """Nearest surface and its attributes for every pixel of one view (component arrays).

    Rays are ``o + z R (a, b, 1)`` with ``z`` the depth in the camera frame, so the z-buffer
    holds the depth map itself.
    """
    rays = _camera_rays(camera)
    o = [float(c) for c in frame.origin]
    n = rays.a.size
    d = np.empty((3, n), np.float32)
    normals = np.empty((3, n), np.float32)
    z, u, v = (np.empty(n, np.float32) for _ in range(3))
    row = np.empty(n, np.int32)
    low = np.array([float(room.min_corner[k]) - o[k] for k in range(3)], np.float32)
    high = np.array([float(room.max_corner[k]) - o[k] for k in range(3)], np.float32)
    _room_pass(rays.a, rays.b, frame.rotation.astype(np.float32), np.array(o, np.float32), low,
               high, _FACE_SHIFT, face_rows, d, normals, z, u, v, row)
    label = np.zeros(n, dtype=np.int16)
    face = None
    rects = _solid_rects(camera, frame, solids)
    visible = (rects[:, 0] < rects[:, 1]) & (rects[:, 2] < rects[:, 3])
    if visible.any():
        # per solid: M = R_solid^T R_camera and the camera origin in the solid's frame; a
        # pixel's ray in the solid's frame is origin_solid + z M (a, b, 1)
        rot, cam = solids.rotation, frame.rotation
        m = np.stack([np.stack([(rot[0, k].astype(float) * cam[0, i]
                                 + rot[1, k].astype(float) * cam[1, i])
                                + rot[2, k].astype(float) * cam[2, i] for i in range(3)])
                      for k in range(3)]).astype(np.float32)  # (3, 3, P): [k][i]
        oc = [np.float32(o[j]) - solids.centre[j] for j in range(3)]
        origin_solid = np.stack([rot[0, k] * oc[0] + rot[1, k] * oc[1] + rot[2, k] * oc[2]
                                 for k in range(3)])
        n_pairs = int(((rects[:, 1] - rects[:, 0]) * (rects[:, 3] - rects[:, 2]))[visible].sum())
        face_pixel = np.empty(n_pairs, np.int64)
        face_local = np.empty((n_pairs, 3), np.float32)
        face_solid = np.empty(n_pairs, np.int64)
        n_faces = _solid_pass(rays.column, rays.row, camera.width, rects, m, origin_solid,
                              solids.quadric, solids.slab, solids.rotation, solids.uv_radius,
                              solids.offset, solids.row, solids.label, solids.is_face,
                              np.float32(near_m), z, normals, u, v, row, label, face_pixel,
                              face_local, face_solid)
        if n_faces:
            semi = 1.0 / solids.quadric[:, face_solid[:n_faces]].T
            face = (face_pixel[:n_faces], face_local[:n_faces], semi)
    return d, z, normals, u, v, row, label, face


@numba.njit(cache=True, error_model="numpy")
def _room_pass(a, b, rotation, origin, low, high, face_shift, face_rows, d, normals, z, u, v,
               row):  # pragma: no cover - compiled by numba
    """Where each pixel's ray leaves the room box, through which face, and its coordinates.

    Float32 throughout, operation by operation as the NumPy formulation (a ray parallel to a
    pair of walls never meets them: infinite depth there).
    """
    inf = np.float32(np.inf)
    for p in range(a.size):
        dc0 = rotation[0, 0] * a[p] + rotation[0, 1] * b[p] + rotation[0, 2]
        dc1 = rotation[1, 0] * a[p] + rotation[1, 1] * b[p] + rotation[1, 2]
        dc2 = rotation[2, 0] * a[p] + rotation[2, 1] * b[p] + rotation[2, 2]
        e0 = ((high[0] if dc0 > 0 else low[0]) / dc0) if dc0 != 0 else inf
        e1 = ((high[1] if dc1 > 0 else low[1]) / dc1) if dc1 != 0 else inf
        e2 = ((high[2] if dc2 > 0 else low[2]) / dc2) if dc2 != 0 else inf
        if e0 <= e1 and e0 <= e2:
            axis, positive = 0, dc0 > 0
        elif e1 <= e2:
            axis, positive = 1, dc1 > 0
        else:
            axis, positive = 2, dc2 > 0
        zc = min(min(e0, e1), e2)
        code = 2 * axis + (1 if positive else 0)
        sign = np.float32(-1.0) if positive else np.float32(1.0)
        d[0, p], d[1, p], d[2, p] = dc0, dc1, dc2
        normals[0, p] = sign if axis == 0 else np.float32(0.0)
        normals[1, p] = sign if axis == 1 else np.float32(0.0)
        normals[2, p] = sign if axis == 2 else np.float32(0.0)
        z[p] = zc
        along_z = origin[2] + zc * dc2
        u[p] = (along_z if axis == 0 else origin[0] + zc * dc0) + face_shift[code, 0]
        v[p] = (along_z if axis == 1 else origin[1] + zc * dc1) + face_shift[code, 1]
        row[p] = face_rows[code]


@numba.njit(cache=True, error_model="numpy")
def _solid_pass(column, row_b, width, rects, m, origin_solid, quadric, slab, rotation,
                uv_radius, offset, material_row, solid_label, is_face, near, z, normals, u, v,
                row, label, face_pixel, face_local,
                face_solid):  # pragma: no cover - compiled by numba
    """Intersect every (pixel, solid) pair of the solids' rectangles, z-buffer, shade inputs.

    Pass 1 takes each pair's entry depth (:func:`_interval`) and lowers the z-buffer; pass 2
    visits the pairs again in the same order (solid by solid, rows then columns) and lets
    every pair whose depth equals the final z-buffer value write its surface attributes (a
    later one overwriting an earlier one), as the vectorised formulation did. Returns the
    number of face-textured winners written to ``face_*``.
    """
    n_solids = rects.shape[0]
    inf = np.float32(np.inf)
    chord = np.float32(1e-5)  # a chord shorter than 10 um: a grazing ray float32 can't decide
    total = 0
    for s in range(n_solids):
        if rects[s, 0] < rects[s, 1] and rects[s, 2] < rects[s, 3]:
            total += (rects[s, 1] - rects[s, 0]) * (rects[s, 3] - rects[s, 2])
    depth = np.empty(total, np.float32)
    for second in (False, True):
        pair = 0
        n_faces = 0
        for s in range(n_solids):
            r0, r1, c0, c1 = rects[s, 0], rects[s, 1], rects[s, 2], rects[s, 3]
            if r0 >= r1 or c0 >= c1:
                continue
            for y in range(r0, r1):
                for x in range(c0, c1):
                    pixel = y * width + x
                    ld0 = m[0, 0, s] * column[x] + m[0, 1, s] * row_b[y] + m[0, 2, s]
                    ld1 = m[1, 0, s] * column[x] + m[1, 1, s] * row_b[y] + m[1, 2, s]
                    ld2 = m[2, 0, s] * column[x] + m[2, 1, s] * row_b[y] + m[2, 2, s]
                    if not second:
                        z_in, z_out = _interval(
                            origin_solid[0, s], origin_solid[1, s], origin_solid[2, s], ld0,
                            ld1, ld2, quadric[0, s], quadric[1, s], quadric[2, s], slab[0, s],
                            slab[1, s], slab[2, s])
                        hit = (z_in > near) and (z_out - z_in > chord)
                        zp = z_in if hit else inf
                        depth[pair] = zp
                        if not zp >= z[pixel]:
                            z[pixel] = zp
                    elif depth[pair] == z[pixel]:
                        reach = depth[pair]
                        p0 = origin_solid[0, s] + reach * ld0
                        p1 = origin_solid[1, s] + reach * ld1
                        p2 = origin_solid[2, s] + reach * ld2
                        n0, n1, n2, su, sv = _surface(p0, p1, p2, quadric[0, s],
                                                      quadric[1, s], quadric[2, s], slab[0, s],
                                                      slab[1, s], slab[2, s], uv_radius[s])
                        for k in range(3):
                            normals[k, pixel] = (rotation[k, 0, s] * n0 + rotation[k, 1, s] * n1
                                                 + rotation[k, 2, s] * n2)
                        u[pixel] = su + offset[0, s]
                        v[pixel] = sv + offset[1, s]
                        row[pixel] = material_row[s]
                        label[pixel] = solid_label[s]
                        if is_face[s]:
                            face_pixel[n_faces] = pixel
                            face_local[n_faces, 0] = p0
                            face_local[n_faces, 1] = p1
                            face_local[n_faces, 2] = p2
                            face_solid[n_faces] = s
                            n_faces += 1
                    pair += 1
    return n_faces


@numba.njit(inline="always")
def _nan_max(a, b):  # pragma: no cover - numba
    # numpy.maximum: NaN if either is NaN
    return a if (a != a or a >= b) else b


@numba.njit(inline="always")
def _nan_min(a, b):  # pragma: no cover - numba
    # numpy.minimum: NaN if either is NaN
    return a if (a != a or a <= b) else b


@numba.njit(inline="always")
def _interval(o0, o1, o2, d0, d1, d2, q0, q1, q2, h0, h1, h2):  # pragma: no cover - numba
    """:func:`impep.stimuli.vr.primitives.local_intervals` for one float32 ray and solid."""
    one = np.float32(1.0)
    dd = d0 * d0 + d1 * d1 + d2 * d2
    t_c = -(o0 * d0 + o1 * d1 + o2 * d2) / (dd if dd > 0 else one)
    o0 = o0 + t_c * d0
    o1 = o1 + t_c * d1
    o2 = o2 + t_c * d2
    qo0, qo1, qo2 = o0 * q0, o1 * q1, o2 * q2
    qd0, qd1, qd2 = d0 * q0, d1 * q1, d2 * q2
    a = qd0 * qd0 + qd1 * qd1 + qd2 * qd2
    b = qo0 * qd0 + qo1 * qd1 + qo2 * qd2
    c = qo0 * qo0 + qo1 * qo1 + qo2 * qo2 - one
    disc = b * b - a * c
    root = np.sqrt(disc if disc > 0 else np.float32(0.0))
    inverse = one / (a if a > 0 else one)
    far, nan = np.float32(np.inf), np.float32(np.nan)
    if a > 0 and disc >= 0:
        t_in, t_out = (-b - root) * inverse, (-b + root) * inverse
    elif a <= 0 and c <= 0:
        t_in, t_out = -far, far
    else:
        t_in, t_out = nan, nan
    for k in range(3):
        h = h0 if k == 0 else (h1 if k == 1 else h2)
        ok = o0 if k == 0 else (o1 if k == 1 else o2)
        dk = d0 if k == 0 else (d1 if k == 1 else d2)
        inverse_d = one / (_TINY32 if dk == 0.0 else dk)
        t1 = (-h - ok) * inverse_d
        t2 = (h - ok) * inverse_d
        t_in = _nan_max(t_in, _nan_min(t1, t2))
        t_out = _nan_min(t_out, _nan_max(t1, t2))
    if not t_in <= t_out:
        return nan, nan
    return t_in + t_c, t_out + t_c


@numba.njit(inline="always")
def _surface(p0, p1, p2, q0, q1, q2, h0, h1, h2, uv_radius):  # pragma: no cover - numba
    """:func:`impep.stimuli.vr.primitives.local_surface` for one float32 point."""
    one, zero = np.float32(1.0), np.float32(0.0)
    s0, s1, s2 = q0 * q0, q1 * q1, q2 * q2
    on_quadric = np.sqrt(p0 * p0 * s0 + p1 * p1 * s1 + p2 * p2 * s2)
    on_x, on_y, on_z = abs(p0) / h0, abs(p1) / h1, abs(p2) / h2
    best = _nan_max(on_quadric, _nan_max(on_x, _nan_max(on_y, on_z)))
    is_q = on_quadric >= best
    is_x = not is_q and on_x >= best
    is_y = not is_q and not is_x and on_y >= best
    is_z = not is_q and not is_x and not is_y
    g0, g1, g2 = p0 * s0, p1 * s1, p2 * s2
    norm = np.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
    inverse = one / (norm if norm > _TINY32 else one)
    if is_q:
        n0, n1, n2 = g0 * inverse, g1 * inverse, g2 * inverse
        su = _atan2(p0, p2) * uv_radius
    else:
        n0 = (-one if np.signbit(p0) else one) if is_x else zero
        n1 = (-one if np.signbit(p1) else one) if is_y else zero
        n2 = (-one if np.signbit(p2) else one) if is_z else zero
        su = p2 if is_x else p0
    sv = p2 if is_y else p1
    return n0, n1, n2, su, sv


@numba.njit(inline="always")
def _atan2(y, x):  # pragma: no cover - numba
    """:func:`impep.stimuli.vr.primitives.fast_atan2` for one float32 pair."""
    ax, ay = abs(x), abs(y)
    big = max(ax, ay)
    ratio = min(ax, ay) / (big if big > 0 else np.float32(1.0))
    r2 = ratio * ratio
    angle = ratio * (np.float32(0.99997726) + r2 * (np.float32(-0.33262347) + r2 * (
        np.float32(0.19354346) + r2 * (np.float32(-0.11643287) + r2 * (
            np.float32(0.05265332) + r2 * np.float32(-0.01172120))))))
    if ay > ax:
        angle = np.float32(0.5 * np.pi) - angle
    if np.signbit(x):
        angle = np.float32(np.pi) - angle
    return -angle if np.signbit(y) else angle


@numba.njit(cache=True, error_model="numpy")
def _shade_pixels(d, normals, distance, length, row, u, v, inv_focal, light, ambient, gain,
                  pattern, scale, amount, colour, colour2, noise, image, footprint,
                  brightness):  # pragma: no cover - compiled by numba
    """Lambertian shading of every pixel on its material's texture, one pass (8-bit RGB).

    Per pixel, float32 operation by operation as :func:`impep.stimuli.vr.textures.shade` and the
    lighting of :func:`render_views` (the tests pin the two): the footprint ``distance / f``
    over the cosine of incidence picks the noise stack's blur level; the value noise is read
    bilinearly (periodic tile); checkers and stripes are box-filtered square waves mixed with
    the finer noise by the material's noise amount. Also writes each pixel's footprint and
    brightness (the faces are shaded over them afterwards).
    """
    n_levels, tile_h, tile_w = noise.shape
    zero, one, half = np.float32(0.0), np.float32(1.0), np.float32(0.5)
    sqrt2 = np.float32(np.sqrt(2.0))
    for p in range(distance.size):
        n0, n1, n2 = normals[0, p], normals[1, p], normals[2, p]
        incidence = abs(d[0, p] * n0 + d[1, p] * n1 + d[2, p] * n2)
        fp = distance[p] * inv_focal / _max32(incidence / length[p], np.float32(0.2))
        lambert = _max32(light[0] * n0 + light[1] * n1 + light[2] * n2, zero)
        br = (ambient + (one - ambient) * lambert) * gain
        k = row[p]
        kind, size = pattern[k], scale[k]
        texel = (size if kind == 0 else size / np.float32(3.0)) / np.float32(
            NOISE_TEXELS_PER_FEATURE)
        # the blur level whose texel matches the footprint: floor(log2(sqrt(2) ratio))
        ratio = _max32(fp / texel * sqrt2, np.float32(1e-30))
        level = min(max(math.frexp(ratio)[1] - 1, 0), n_levels - 1)
        x, y = u[p] / texel, v[p] / texel
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = x - x0, y - y0
        ix, iy = int(x0) & (tile_w - 1), int(y0) & (tile_h - 1)
        jx, jy = (int(x0) + 1) & (tile_w - 1), (int(y0) + 1) & (tile_h - 1)
        a, b = noise[level, iy, ix], noise[level, iy, jx]
        c, e = noise[level, jy, ix], noise[level, jy, jx]
        top = a + fx * (b - a)
        bottom = c + fx * (e - c)
        fine = top + fy * (bottom - top)
        if kind == 0:
            value = fine
        else:
            base = one
            if kind == 1 or kind == 2:
                width = fp / size
                wave_u = _square_wave(u[p] / size, width)
                if kind == 1:
                    wave_v = _square_wave(v[p] / size, width)
                    base = wave_u * wave_v + (one - wave_u) * (one - wave_v)
                else:
                    base = wave_u
            value = (one - amount[k]) * base + amount[k] * fine
        for channel in range(3):
            low = colour2[k, channel]
            shaded = (low + value * (colour[k, channel] - low)) * br + half
            image[p, channel] = np.uint8(min(max(shaded, zero), np.float32(255.0)))
        footprint[p] = fp
        brightness[p] = br


@numba.njit(inline="always")
def _max32(a, b):  # pragma: no cover - numba
    # numpy.maximum: NaN if either is NaN
    return a if (a != a or a >= b) else b


@numba.njit(inline="always")
def _square_wave(x, width):  # pragma: no cover - numba
    """``impep.stimuli.vr.textures._square_wave`` for one float32 value."""
    w = _max32(width, np.float32(1e-6))
    return (_square_integral(x + np.float32(0.5) * w)
            - _square_integral(x - np.float32(0.5) * w)) / w


@numba.njit(inline="always")
def _square_integral(t):  # pragma: no cover - numba
    periods = np.floor(t * np.float32(0.5))
    return periods + min(max(t - np.float32(2.0) * periods, np.float32(0.0)), np.float32(1.0))


def render_views(world: World | Scene, frames: Sequence[CameraFrame],
                 camera: StereoCameraModel, t: float, *, lighting: Lighting = Lighting(),
                 near_m: float = 0.02) -> list[ViewRender]:
    """Render what cameras (or eyes) at ``frames`` see at time ``t``.

    Parameters
    ----------
    world : World or Scene
        The scene (a Scene is compiled on the fly).
    frames : sequence of CameraFrame
        Optical centres and world-from-camera rotations
        (:func:`impep.stimuli.vr.pose.camera_frames`).
    camera : StereoCameraModel
        Intrinsics (the baseline is already in the frames).
    t : float
        Scene time, seconds.
    lighting : Lighting
        Lighting model.
    near_m : float
        Surfaces nearer than this along a ray are not drawn, metres, >= 0.

    Returns
    -------
    list of ViewRender
        One per frame.
    """
    check_range("near_m", near_m, low=0.0)
    world = world if isinstance(world, World) else World(world)
    primitives = world.primitives(t)
    room = world.scene.room
    height, width = camera.height, camera.width
    materials = [room.walls, room.floor, room.ceiling]
    for prim in primitives:
        materials.append(prim.material)
        if prim.back_material is not None:
            materials.append(prim.back_material)
    table = MaterialTable.from_materials(materials)
    rows = table.index_of
    face_rows = np.full(6, rows[room.walls], dtype=np.int32)
    face_rows[2], face_rows[3] = rows[room.floor], rows[room.ceiling]
    solids = _Solids.build(primitives, rows)

    # trace every view, then shade all pixels of all views in one pass
    traced = [_trace_view(room, frame, camera, solids, face_rows, near_m)
              for frame in frames]
    d, normals = (np.concatenate([view[i] for view in traced], axis=1) for i in (0, 2))
    depth, u, v, row = (np.concatenate([view[i] for view in traced]) for i in (1, 3, 4, 5))
    length = np.tile(_camera_rays(camera).length, len(frames))
    distance = depth * length
    total = distance.size
    image = np.empty((total, 3), np.uint8)
    brightness = np.empty(total, np.float32)
    footprint = np.empty(total, np.float32)
    noise = noise_stack().data[..., 0]
    _shade_pixels(d, normals, distance, length, row, u, v, np.float32(1.0 / camera.focal_px),
                  lighting.unit_direction.astype(np.float32), np.float32(lighting.ambient),
                  np.float32(lighting.exposure * 255.0), table.pattern, table.scale,
                  table.noise, table.colour, table.colour2, noise, image, footprint,
                  brightness)
    n_pixels = height * width
    for view, traced_view in enumerate(traced):
        if traced_view[7] is not None:
            # faces: the photograph over the hair colour (row = the hair's material there)
            pixel, local, semi = traced_view[7]
            index = pixel + view * n_pixels
            hair = shade(table, row[index], u[index], v[index], footprint[index])
            colour = face_albedo(local, semi, footprint[index], hair)
            image[index] = np.clip(colour * brightness[index][:, None] + 0.5, 0, 255)
    out = []
    for view, traced_view in enumerate(traced):
        span = slice(view * n_pixels, (view + 1) * n_pixels)
        z_view = depth[span]
        seen = np.isfinite(z_view)
        out.append(ViewRender(
            image=image[span].reshape(height, width, 3),
            depth=np.where(seen, z_view, np.float32(np.nan)).reshape(height, width),
            distance=np.where(seen, distance[span], np.float32(np.nan)).reshape(height, width),
            labels=np.where(seen, traced_view[6], np.int16(-1)).reshape(height, width),
        ))
    return out


def render_view(world: World | Scene, frame: CameraFrame, camera: StereoCameraModel, t: float,
                *, lighting: Lighting = Lighting(), near_m: float = 0.02) -> ViewRender:
    """Render what one camera (or eye) at ``frame`` sees at time ``t`` (see
    :func:`render_views`); e.g. the cyclopean view ``camera_frames(pose, camera)["cyclopean"]``.
    """
    return render_views(world, [frame], camera, t, lighting=lighting, near_m=near_m)[0]


def render_stereo(world: World | Scene, pose: HeadPose, t: float,
                  camera: StereoCameraModel = DEFAULT_CAMERA, *,
                  lighting: Lighting = Lighting(), near_m: float = 0.02) -> StereoRender:
    """Render the stereo pair (and ground-truth depth) seen from ``pose`` at time ``t``.

    Parameters
    ----------
    world : World or Scene
        The scene.
    pose : HeadPose
        Head pose in the room (with vergence and gaze when wanted).
    t : float
        Scene time, seconds.
    camera : StereoCameraModel
        Intrinsics and baseline of the pair.
    lighting : Lighting
        Lighting model.
    near_m : float
        Near clipping distance, metres.

    Returns
    -------
    StereoRender
        Left and right RGB images, depth maps (Z in each camera's frame), labels.
    """
    frames = camera_frames(pose, camera)
    left, right = render_views(world, [frames["left"], frames["right"]], camera, t,
                               lighting=lighting, near_m=near_m)
    return StereoRender(t=float(t), pose=pose, left_view=left, right_view=right)


def motion_blur(image: np.ndarray, shift_px: tuple[float, float]) -> np.ndarray:
    """Blur an image along the motion of its content during one exposure.

    Parameters
    ----------
    image : ndarray, (height, width[, channels]) uint8 or float
        The sharp image.
    shift_px : (float, float)
        How far the image content moves during the exposure, ``(du, dv)`` pixels.

    Returns
    -------
    ndarray
        The image averaged along the segment (a line kernel, OpenCV ``filter2D``), same dtype.
    """
    import cv2

    du, dv = (float(s) for s in shift_px)
    length = float(np.hypot(du, dv))
    if length < 1.0:
        return image
    size = int(np.ceil(length)) | 1
    kernel = np.zeros((size, size), dtype=np.float32)
    centre = size // 2
    steps = max(2, 4 * size)
    for s in np.linspace(-0.5, 0.5, steps):
        kernel[int(round(centre + s * dv)), int(round(centre + s * du))] += 1.0
    kernel /= kernel.sum()
    return cv2.filter2D(image, -1, kernel, borderType=cv2.BORDER_REPLICATE)


def add_sensor_noise(image: np.ndarray, std: float, rng: int | np.random.Generator
                     ) -> np.ndarray:
    """Add Gaussian sensor noise of ``std`` grey levels to a uint8 image (seeded)."""
    check_range("std", std, low=0.0)
    if std == 0:
        return image
    rng = np.random.default_rng(rng)
    noisy = image.astype(np.float32) + rng.normal(0.0, std, size=image.shape).astype(np.float32)
    return np.clip(noisy + 0.5, 0, 255).astype(np.uint8)


def to_grey(image: np.ndarray) -> np.ndarray:
    """ITU-R BT.601 luma of an RGB uint8 image (OpenCV's ``COLOR_RGB2GRAY``)."""
    import cv2

    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
