"""Textured stereo images with ground-truth depth from a head pose (thesis Fig. 2.4, sec. 6.2.1).

A ray caster: one ray per pixel centre of a :class:`models.camera.StereoCameraModel` view,
placed by :func:`stimuli.vr.pose.camera_frames` (frontoparallel, verged, or turned by
eye-in-head gaze). Every ray gets the distance at which it leaves the room box (walls, floor,
ceiling); every solid (:mod:`stimuli.vr.primitives`) is intersected analytically, but only by
the rays of the pixel rectangle its bounds cover, and a z-buffer keeps the nearest hit. The
rectangle is the intersection of two conservative bounds: the projection of the solid's
oriented bounding box (the hull of its 8 projected corners, when all are in front of the
camera) and the exact projection bound of its bounding sphere (the planes through the
camera's vertical axis that touch a sphere of radius ``r`` whose centre is at horizontal angle
``beta`` and horizontal distance ``d`` make angles ``beta +- asin(r / d)`` and project to the
columns ``u = cx - f tan(angle)``; likewise rows).

Shading is Lambertian under one directional light plus ambient light, on procedural textures
(:mod:`stimuli.vr.textures`); heads show a photographic face. The *depth map* follows
:mod:`models.camera`: the Z coordinate, in the view's own camera frame, of the surface point
each pixel sees (metres, NaN where nothing is seen), so that for a frontoparallel pair
``disparity = f b / depth`` holds exactly.

Implementation (NumPy, float32, structure of arrays). A pixel's ray is ``o + z R (a, b, 1)``
with ``(a, b) = (-(u - cx) / f, -(v - cy) / f)``, so the ray parameter is the depth ``Z``
itself and the z-buffer is the depth map. The (pixel, solid) pairs of all rectangles of a view
are intersected in one vectorised pass (in each solid's frame, per-solid values repeated over
its block of pairs), a scatter-min (``numpy.minimum.at``) reduces them into the z-buffer, the
winners' surface attributes are computed and scattered, and every pixel of both views is
shaded in one pass; passes run in chunks of 32k pixels so that their temporaries stay in
cache. The number of NumPy calls per frame does not grow with the number of pixels and only
mildly with the number of solids. (A JAX/XLA version of the same kernel was measured slower
on this machine's CPU, so the renderer stays NumPy; it needs no compilation.)

Examples
--------
>>> import numpy as np
>>> from models.camera import StereoCameraModel
>>> from stimuli.vr.scene import scene_from_dict
>>> scene = scene_from_dict({"room": {"min_corner": [-2, 0, -1], "max_corner": [2, 3, 3]}})
>>> cam = StereoCameraModel(width=64, height=48, focal_px=60.0, baseline_m=0.1)
>>> pair = render_stereo(scene, HeadPose(position=(0.0, 1.5, 0.0)), 0.0, cam)
>>> pair.left.shape, pair.left.dtype.name
((48, 64, 3), 'uint8')
>>> round(float(pair.depth_left[24, 32]), 5)   # the far wall at Z = 3 m
3.0
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from models.camera import StereoCameraModel
from models.errors import ConfigError, check_range

from .pose import CameraFrame, HeadPose, camera_frames
from .primitives import Primitive, local_intervals, local_surface
from .scene import Material, Scene
from .textures import MaterialTable, face_albedo, shade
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
        :attr:`stimuli.vr.world.World.labels`, -1 nothing.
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
"""The default 640 x 480 pair of :mod:`models.camera`."""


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


_CHUNK = 32768  # pixels per pass: the temporaries of one chunk stay in the CPU's L2 cache


def _chunks(n: int):
    return [slice(start, min(start + _CHUNK, n)) for start in range(0, n, _CHUNK)]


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


def _pairs(camera: StereoCameraModel, frame: CameraFrame, solids: _Solids, rays: _Rays):
    # (pixel, solid) pairs: every pixel of every solid's bounding rectangle, with the pixels'
    # ray coordinates (a, b); pairs come in one contiguous block per solid
    width = camera.width
    pixels, a, b, blocks, counts = [], [], [], [], []
    for index, (r0, r1, c0, c1) in enumerate(_solid_rects(camera, frame, solids).tolist()):
        if r0 >= r1 or c0 >= c1:
            continue
        rows, cols = r1 - r0, c1 - c0
        pixels.append((np.arange(r0, r1, dtype=np.int32)[:, None] * width
                       + np.arange(c0, c1, dtype=np.int32)[None, :]).ravel())
        a.append(np.broadcast_to(rays.column[c0:c1], (rows, cols)).ravel())
        b.append(np.repeat(rays.row[r0:r1], cols))
        blocks.append(index)
        counts.append(rows * cols)
    if not pixels:
        return None
    return (np.concatenate(pixels), np.concatenate(a), np.concatenate(b),
            np.array(blocks, dtype=np.int32), np.array(counts, dtype=np.int64))


def _trace_view(room, frame: CameraFrame, camera: StereoCameraModel, solids: _Solids,
                face_rows: np.ndarray, near_m: float):
    """Nearest surface and its attributes for every pixel of one view (component arrays).

    Rays are ``o + z R (a, b, 1)`` with ``z`` the depth in the camera frame, so the z-buffer
    holds the depth map itself.
    """
    rays = _camera_rays(camera)
    r = frame.rotation.tolist()
    o = [float(c) for c in frame.origin]
    n = rays.a.size
    d = [np.empty(n, np.float32) for _ in range(3)]
    normals = [np.empty(n, np.float32) for _ in range(3)]
    z, u, v = (np.empty(n, np.float32) for _ in range(3))
    row = np.empty(n, np.int32)
    low = [float(room.min_corner[k]) - o[k] for k in range(3)]
    high = [float(room.max_corner[k]) - o[k] for k in range(3)]
    for part in _chunks(n):
        a, b = rays.a[part], rays.b[part]
        dc = [np.float32(r[k][0]) * a + np.float32(r[k][1]) * b + np.float32(r[k][2])
              for k in range(3)]
        # where each ray leaves the room, and through which face; a ray parallel to a pair
        # of walls never meets them (infinite depth)
        z_axis = [np.divide(np.where(dc[k] > 0, np.float32(high[k]), np.float32(low[k])),
                            dc[k], out=np.full_like(dc[k], np.inf), where=dc[k] != 0)
                  for k in range(3)]
        on_x = (z_axis[0] <= z_axis[1]) & (z_axis[0] <= z_axis[2])
        on_y = ~on_x & (z_axis[1] <= z_axis[2])
        on_z = ~on_x & ~on_y
        zc = np.minimum(np.minimum(z_axis[0], z_axis[1]), z_axis[2])
        positive = np.where(on_x, dc[0] > 0, np.where(on_y, dc[1] > 0, dc[2] > 0))
        code = np.where(on_x, 0, np.where(on_y, 2, 4)) + positive
        sign = np.where(positive, np.float32(-1.0), np.float32(1.0))
        zero = np.zeros_like(zc)
        for k, on in enumerate((on_x, on_y, on_z)):
            d[k][part] = dc[k]
            normals[k][part] = np.where(on, sign, zero)
        z[part] = zc
        u[part] = (np.where(on_x, o[2] + zc * dc[2], o[0] + zc * dc[0])
                   + _FACE_SHIFT[:, 0].take(code))
        v[part] = (np.where(on_y, o[2] + zc * dc[2], o[1] + zc * dc[1])
                   + _FACE_SHIFT[:, 1].take(code))
        row[part] = face_rows.take(code)
    label = np.zeros(n, dtype=np.int16)
    face = None

    pairs = _pairs(camera, frame, solids, rays)
    if pairs is not None:
        pixel, pa, pb, blocks, counts = pairs
        # per solid: M = R_solid^T R_camera and the camera origin in the solid's frame;
        # per pair (repeated over each solid's contiguous block): local ray o_l + z M (a, b, 1)
        rot = solids.rotation[:, :, blocks]
        cam = frame.rotation
        m = [[sum(rot[j, k] * cam[j, i] for j in range(3)) for i in range(3)]
             for k in range(3)]
        oc = [o[j] - solids.centre[j][blocks] for j in range(3)]
        origin_solid = [rot[0, k] * oc[0] + rot[1, k] * oc[1] + rot[2, k] * oc[2]
                        for k in range(3)]

        def spread(values):
            return np.repeat(values.astype(np.float32), counts)

        local_d = [spread(m[k][0]) * pa + spread(m[k][1]) * pb + spread(m[k][2])
                   for k in range(3)]
        local_o = [spread(c) for c in origin_solid]
        quadric = [spread(c[blocks]) for c in solids.quadric]
        slab = [spread(c[blocks]) for c in solids.slab]
        z_pair = np.empty(pixel.size, np.float32)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            for part in _chunks(pixel.size):
                z_in, z_out = local_intervals([c[part] for c in local_o],
                                              [c[part] for c in local_d],
                                              [c[part] for c in quadric],
                                              [c[part] for c in slab])
                # a chord shorter than 10 um is a grazing ray that float32 cannot decide
                hit = (z_in > near_m) & (z_out - z_in > 1e-5)
                z_pair[part] = np.where(hit, z_in, np.float32(np.inf))
        # z-buffer: the room's exit depth, lowered by every nearer solid
        np.minimum.at(z, pixel, z_pair)
        won = np.flatnonzero(z_pair == z.take(pixel))
        if won.size:
            # winners keep the pairs' order, so they too come in one block per solid: their
            # per-solid values are repeats, not gathers
            ends = np.cumsum(counts)
            per_block = np.diff(np.searchsorted(won, np.concatenate([[0], ends])))

            def winners(values):
                return np.repeat(np.asarray(values)[blocks], per_block)

            hit_pixel = pixel.take(won)
            hit_solid = np.repeat(blocks, per_block)
            reach = z_pair.take(won)
            local = [np.repeat(origin_solid[k].astype(np.float32), per_block)
                     + reach * local_d[k].take(won) for k in range(3)]
            with np.errstate(invalid="ignore", divide="ignore"):
                normal_local, su, sv = local_surface(
                    local, [winners(q) for q in solids.quadric],
                    [winners(q) for q in solids.slab], winners(solids.uv_radius))
            for k in range(3):
                normals[k][hit_pixel] = (winners(solids.rotation[k, 0]) * normal_local[0]
                                         + winners(solids.rotation[k, 1]) * normal_local[1]
                                         + winners(solids.rotation[k, 2]) * normal_local[2])
            u[hit_pixel] = su + winners(solids.offset[0])
            v[hit_pixel] = sv + winners(solids.offset[1])
            row[hit_pixel] = winners(solids.row)
            label[hit_pixel] = winners(solids.label)
            is_face = winners(solids.is_face)
            if is_face.any():
                keep = np.flatnonzero(is_face)
                semi = 1.0 / solids.quadric[:, hit_solid[keep]].T
                face = (hit_pixel[keep], np.stack([c[keep] for c in local], axis=-1), semi)
    return d, z, normals, u, v, row, label, face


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
        (:func:`stimuli.vr.pose.camera_frames`).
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
    d, normals = ([np.concatenate([view[i][k] for view in traced]) for k in range(3)]
                  for i in (0, 2))
    depth, u, v, row = (np.concatenate([view[i] for view in traced]) for i in (1, 3, 4, 5))
    length = np.tile(_camera_rays(camera).length, len(frames))
    distance = depth * length
    total = distance.size
    image = np.empty((total, 3), np.uint8)
    brightness = np.empty(total, np.float32)
    footprint = np.empty(total, np.float32)
    light = [np.float32(c) for c in lighting.unit_direction]
    ambient = np.float32(lighting.ambient)
    gain = np.float32(lighting.exposure * 255.0)
    for part in _chunks(total):
        dn = [c[part] for c in normals]
        # pixel footprint on the surface: distance / f over the cosine of incidence
        incidence = np.abs(d[0][part] * dn[0] + d[1][part] * dn[1] + d[2][part] * dn[2])
        fp = distance[part] * np.float32(1.0 / camera.focal_px) / np.maximum(
            incidence / length[part], np.float32(0.2))
        lambert = np.maximum(light[0] * dn[0] + light[1] * dn[1] + light[2] * dn[2],
                             np.float32(0.0))
        br = (ambient + (1 - ambient) * lambert) * gain
        colour = shade(table, row[part], u[part], v[part], fp)
        image[part] = np.clip(colour * br[:, None] + np.float32(0.5), 0, 255)
        footprint[part], brightness[part] = fp, br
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
