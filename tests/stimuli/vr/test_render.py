"""The ray caster: ground-truth depth, stereo geometry, textures, faces, vergence and gaze."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from impep.models.camera import StereoCameraModel
from impep.stimuli.vr import HeadPose, camera_frames, render_stereo, render_view, scene_from_dict
from impep.stimuli.vr.primitives import Primitive, fast_atan2
from impep.stimuli.vr.render import motion_blur, to_grey

SMALL = StereoCameraModel(width=96, height=72, focal_px=90.0, baseline_m=0.12)
ROOM = {"min_corner": [-2.0, 0.0, -1.0], "max_corner": [2.0, 3.0, 3.0]}
HEAD = HeadPose(position=(0.0, 1.5, 0.0))


def _sphere_scene(centre, radius):
    return scene_from_dict({"room": ROOM, "objects": [
        {"name": "ball", "shape": "sphere", "position": list(centre), "radius": radius}]})


def test_depth_of_the_far_wall_is_its_distance_everywhere_the_wall_is_seen():
    pair = render_stereo(scene_from_dict({"room": ROOM}), HEAD, 0.0, SMALL)
    for view, depth in (("left", pair.depth_left), ("right", pair.depth_right)):
        frame = camera_frames(HEAD, SMALL)[view]
        rays = SMALL.ray_directions(view) @ frame.rotation.T
        t = (3.0 - frame.origin[2]) / rays[..., 2]
        hits_wall = np.all(np.abs(frame.origin[[0, 1]] + t[..., None] * rays[..., [0, 1]]
                                  - [0.0, 1.5]) < [1.99, 1.49], axis=-1)
        assert hits_wall.mean() > 0.5
        np.testing.assert_allclose(depth[hits_wall], 3.0, rtol=2e-6)


def test_depth_of_the_floor_from_a_tilted_head_matches_the_ray_plane_intersection():
    pose = HeadPose(position=(0.0, 1.5, 0.0), tilt=np.radians(-30.0), pan=np.radians(10.0))
    view = render_view(scene_from_dict({"room": ROOM}), camera_frames(pose, SMALL)["left"],
                       SMALL, 0.0)
    frame = camera_frames(pose, SMALL)["left"]
    cam_rays = SMALL.ray_directions("left")
    rays = cam_rays @ frame.rotation.T
    t = -frame.origin[1] / rays[..., 1]
    hit = frame.origin + t[..., None] * rays
    on_floor = (rays[..., 1] < 0) & np.all(np.abs(hit[..., [0, 2]] - [0.0, 1.0])
                                            < [1.99, 1.99], axis=-1)
    assert on_floor.mean() > 0.3
    np.testing.assert_allclose(view.depth[on_floor], (t * cam_rays[..., 2])[on_floor],
                               rtol=2e-5)
    assert set(np.unique(view.labels)) == {0}


@given(st.floats(-0.4, 0.4), st.floats(1.2, 1.8), st.floats(1.2, 2.6), st.floats(0.05, 0.3))
def test_depth_of_a_sphere_matches_the_analytic_ray_sphere_distance(x, y, z, radius):
    centre = np.array([x, y, z])
    view = render_view(_sphere_scene(centre, radius), camera_frames(HEAD, SMALL)["left"],
                       SMALL, 0.0)
    frame = camera_frames(HEAD, SMALL)["left"]
    cam_rays = SMALL.ray_directions("left")
    rays = cam_rays @ frame.rotation.T
    oc = frame.origin - centre
    b = rays @ oc
    disc = b * b - (oc @ oc - radius**2)
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    expected = t * cam_rays[..., 2]
    labelled = view.labels == 1
    # the sphere covers exactly the pixels whose rays meet it (grazing rays either way)
    assert np.all(disc[labelled] > -1e-5) and np.all(labelled[disc > 1e-4])
    clear = labelled & (disc > 1e-4)
    # float32 arithmetic: tens of micrometres at most
    np.testing.assert_allclose(view.depth[clear], expected[clear], rtol=1e-5, atol=1e-4)


def test_left_and_right_depth_maps_agree_through_the_disparity_relation():
    scene = _sphere_scene((0.1, 1.45, 1.6), 0.25)
    pair = render_stereo(scene, HEAD, 0.0, SMALL)
    v, u = np.nonzero(pair.left_view.labels == 1)
    z = pair.depth_left[v, u].astype(float)
    x, y, z = SMALL.points_from_depth(u, v, z, view="left")
    ur, vr = SMALL.project(x, y, z, view="right")
    np.testing.assert_allclose(vr, v, atol=1e-6)
    np.testing.assert_allclose(u - ur, SMALL.disparity_from_depth(z), rtol=1e-9)
    inside = np.round(ur).astype(int)
    ok = (inside >= 0) & (inside < SMALL.width)
    right_depth = pair.depth_right[v[ok], inside[ok]]
    assert np.median(np.abs(right_depth - z[ok])) < 0.01


def test_labels_name_what_each_pixel_sees_and_rendering_is_deterministic():
    scene = scene_from_dict({"room": ROOM, "people": [{"name": "p", "position": [0, 0, 2]}],
                             "objects": [{"name": "box", "shape": "box",
                                          "position": [-0.6, 1.2, 1.5],
                                          "size": [0.3, 0.3, 0.3]}]})
    a = render_stereo(scene, HEAD, 0.0, SMALL)
    b = render_stereo(scene, HEAD, 0.0, SMALL)
    np.testing.assert_array_equal(a.left, b.left)
    np.testing.assert_array_equal(a.depth_right, b.depth_right)
    assert set(np.unique(a.left_view.labels)) == {0, 1, 2}
    # the box (label 1, first object) is at X < 0: on the right of the image
    _, cols = np.nonzero(a.left_view.labels == 1)
    assert cols.mean() > SMALL.cx


def test_every_surface_is_textured_enough_for_stereo_matching():
    scene = scene_from_dict({"room": ROOM, "people": [{"name": "p", "position": [0.2, 0, 1.7]}]})
    cam = StereoCameraModel(width=320, height=240, focal_px=300.0, baseline_m=0.12)
    pair = render_stereo(scene, HEAD, 0.0, cam)
    grey = to_grey(pair.left).astype(float)
    local_std = np.sqrt(np.maximum(cv2.blur(grey**2, (9, 9)) - cv2.blur(grey, (9, 9)) ** 2, 0))
    assert np.mean(local_std > 4.0) > 0.9
    # and OpenCV's semi-global matcher recovers the ground-truth disparity
    matcher = cv2.StereoSGBM_create(minDisparity=0, numDisparities=64, blockSize=7,
                                    P1=8 * 49, P2=32 * 49, uniquenessRatio=5)
    disparity = matcher.compute(to_grey(pair.left), to_grey(pair.right)).astype(float) / 16
    truth = cam.disparity_from_depth(pair.depth_left)
    valid = (disparity > 0) & np.isfinite(truth)
    valid[:, :70] = False  # no match possible left of the search range
    assert valid.mean() > 0.6
    assert np.mean(np.abs(disparity[valid] - truth[valid]) < 1.0) > 0.85


@pytest.mark.parametrize("distance_m", [1.0, 1.5, 2.5])
def test_opencv_haar_cascade_detects_the_rendered_face(distance_m):
    scene = scene_from_dict({"people": [{"name": "p", "position": [0.0, 0.0, distance_m]}]})
    cam = StereoCameraModel()  # 640 x 480, f = 600 px
    head = HeadPose(position=(0.0, 1.6, 0.0))
    view = render_view(scene, camera_frames(head, cam)["left"], cam, 0.0)
    detector = cv2.CascadeClassifier(cv2.data.haarcascades
                                     + "haarcascade_frontalface_default.xml")
    faces = detector.detectMultiScale(to_grey(view.image), scaleFactor=1.1, minNeighbors=3)
    assert len(faces) >= 1
    # the detection lies on the person's head
    x, y, w, h = faces[0]
    rows, cols = np.nonzero(view.labels == 1)
    top = rows.min()
    assert top <= y + h / 2 <= top + 0.25 * (rows.max() - top) + h
    assert abs(x + w / 2 - cols.mean()) < w


def test_vergence_turns_both_cameras_to_fixate_a_point_on_the_midline():
    distance = 1.2
    vergence = 2 * np.arctan(SMALL.baseline_m / 2 / distance)
    pose = HeadPose(position=(0.0, 1.5, 0.0), vergence=vergence)
    frames = camera_frames(pose, SMALL)
    target = np.array([0.0, 1.5, distance])
    for name in ("left", "right"):
        local = frames[name].to_camera(target)
        assert local[0] == pytest.approx(0.0, abs=1e-12) and local[1] == pytest.approx(0.0)
    scene = _sphere_scene(target, 0.05)
    for name in ("left", "right"):
        view = render_view(scene, frames[name], SMALL, 0.0)
        rows, cols = np.nonzero(view.labels == 1)
        assert cols.mean() == pytest.approx(SMALL.cx, abs=0.6)
        assert rows.mean() == pytest.approx(SMALL.cy, abs=0.6)


def test_gaze_turns_the_view_to_an_object_at_that_direction():
    azimuth, elevation = np.radians(40.0), np.radians(-10.0)
    direction = np.array([np.cos(elevation) * np.sin(azimuth), np.sin(elevation),
                          np.cos(elevation) * np.cos(azimuth)])
    target = np.array([0.0, 1.5, 0.0]) + 1.5 * direction
    scene = _sphere_scene(target, 0.06)
    pose = HeadPose(position=(0.0, 1.5, 0.0), gaze_azimuth=azimuth, gaze_elevation=elevation)
    view = render_view(scene, camera_frames(pose, SMALL)["cyclopean"], SMALL, 0.0)
    rows, cols = np.nonzero(view.labels == 1)
    assert cols.mean() == pytest.approx(SMALL.cx, abs=0.6)
    assert rows.mean() == pytest.approx(SMALL.cy, abs=0.6)
    plain = render_view(scene, camera_frames(HEAD, SMALL)["cyclopean"], SMALL, 0.0)
    assert not np.any(plain.labels == 1)  # outside the field of view without the gaze shift


def test_motion_blur_smears_along_the_motion_only():
    image = np.zeros((40, 40), dtype=np.uint8)
    image[20, 20] = 255
    blurred = motion_blur(image, (9.0, 0.0))
    row = blurred[20].astype(float)
    assert np.count_nonzero(row) == 9 and np.count_nonzero(blurred[19]) == 0
    assert row.sum() == pytest.approx(255, abs=10)
    np.testing.assert_array_equal(motion_blur(image, (0.4, 0.0)), image)


@given(st.floats(-5, 5), st.floats(-5, 5))
def test_fast_atan2_is_accurate_to_microradians(y, x):
    assert float(fast_atan2(np.float64(y), np.float64(x))) == pytest.approx(np.arctan2(y, x),
                                                                          abs=3e-6)


@pytest.mark.parametrize("kind", ["box", "ellipsoid", "cylinder"])
def test_ray_intervals_bound_the_solid_and_normals_face_the_ray(kind):
    rng = np.random.default_rng(4)
    rotation = cv2.Rodrigues(np.array([0.3, -0.5, 0.2]))[0]
    size = np.array([0.2, 0.35, 0.2 if kind == "cylinder" else 0.15])
    solid = Primitive(kind, np.array([0.1, -0.1, 2.0]), rotation, size)
    directions = rng.normal([0.0, 0.0, 1.0], 0.15, size=(4000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    t_in, t_out = solid.ray_interval(np.zeros(3), directions)
    hit = np.isfinite(t_in)
    assert 0.1 < hit.mean() < 0.9
    for fraction in (0.01, 0.5, 0.99):
        inside = directions[hit] * (t_in[hit] + fraction * (t_out[hit] - t_in[hit]))[:, None]
        assert solid.contains(inside).all()
    outside = directions[hit] * (t_in[hit] - 1e-6)[:, None]
    assert not solid.contains(outside).any()
    beyond = directions[hit] * (t_out[hit] + 1e-6)[:, None]
    assert not solid.contains(beyond).any()
    # misses really miss: points along missing rays are outside
    ts = np.linspace(1.0, 3.0, 200)
    for d in directions[~hit][:50]:
        assert not solid.contains(ts[:, None] * d).any()
    normals, _, _ = solid.surface(solid.to_local(directions[hit] * t_in[hit][:, None]))
    world = normals @ rotation.T
    np.testing.assert_allclose(np.linalg.norm(world, axis=1), 1.0, atol=1e-9)
    assert np.all(np.einsum("ij,ij->i", world, directions[hit]) < 1e-9)


# -- the compiled kernels against the NumPy formulations of primitives / textures ------------
# The renderer's per-pixel Numba kernels restate, operation by operation in float32, the
# vectorised functions that the occupancy and the texture API keep using; these tests pin the
# two bit for bit (NaN where one is NaN).


def _solid_columns(rng, n):
    """Random float32 local rays and solids of all three kinds (with axis-parallel rays)."""
    kinds = rng.integers(0, 3, n)
    size = rng.uniform(0.05, 0.6, (3, n))
    quadric = np.where(kinds == 0, 1.0 / size, np.where(kinds == 1, 1.0 / size, 0.0))
    quadric[1] = np.where(kinds == 1, 0.0, quadric[1])  # cylinder: no quadric along local Y
    slab = np.where(kinds == 2, size, np.inf)
    slab[1] = np.where(kinds == 1, size[1], slab[1])
    origin = rng.normal(0.0, 1.5, (3, n))
    direction = -origin + rng.normal(0.0, 0.4, (3, n))  # mostly toward the solid
    direction[rng.integers(0, 3, n // 4), np.arange(n // 4)] = 0.0
    origin[:, : n // 8] = rng.uniform(-0.05, 0.05, (3, n // 8))  # rays from inside
    return [a.astype(np.float32) for a in (origin, direction, quadric, slab)]


def test_compiled_ray_interval_equals_local_intervals():
    from impep.stimuli.vr.primitives import local_intervals
    from impep.stimuli.vr.render import _interval

    origin, direction, quadric, slab = _solid_columns(np.random.default_rng(11), 3000)
    with np.errstate(all="ignore"):
        t_in, t_out = local_intervals(origin, direction, quadric, slab)
    assert 0.2 < np.isfinite(t_in).mean() < 0.9
    ours = np.array([_interval(*origin[:, i], *direction[:, i], *quadric[:, i], *slab[:, i])
                     for i in range(origin.shape[1])], dtype=np.float32)
    np.testing.assert_array_equal(ours[:, 0], t_in)
    np.testing.assert_array_equal(ours[:, 1], t_out)


def test_compiled_surface_attributes_equal_local_surface():
    from impep.stimuli.vr.primitives import local_intervals, local_surface
    from impep.stimuli.vr.render import _surface

    origin, direction, quadric, slab = _solid_columns(np.random.default_rng(12), 3000)
    uv_radius = np.float32(0.5) * (1.0 / np.where(quadric[0] > 0, quadric[0], 4.0)).astype(
        np.float32)
    with np.errstate(all="ignore"):
        t_in, _ = local_intervals(origin, direction, quadric, slab)
    hit = np.isfinite(t_in)
    points = [(origin[k] + t_in * direction[k])[hit] for k in range(3)]
    q, h, r = quadric[:, hit], slab[:, hit], uv_radius[hit]
    with np.errstate(all="ignore"):
        normals, su, sv = local_surface(points, q, h, r)
    ours = np.array([_surface(points[0][i], points[1][i], points[2][i], *q[:, i], *h[:, i], r[i])
                     for i in range(hit.sum())], dtype=np.float32)
    for k in range(3):
        np.testing.assert_array_equal(ours[:, k], normals[k])
    np.testing.assert_array_equal(ours[:, 3], su)
    np.testing.assert_array_equal(ours[:, 4], sv)


def test_compiled_shading_equals_textures_shade_and_the_lighting_model():
    from impep.stimuli.vr.render import Lighting, _shade_pixels
    from impep.stimuli.vr.scene import Material
    from impep.stimuli.vr.textures import MaterialTable, noise_stack, shade

    table = MaterialTable.from_materials([
        Material(), Material(pattern="checker", colour=(0.9, 0.2, 0.1), noise=0.3),
        Material(pattern="stripes", colour=(0.1, 0.5, 0.9), scale_m=0.05, noise=0.6),
        Material(pattern="plain", colour=(0.4, 0.4, 0.3), noise=0.1),
        Material(pattern="noise", colour=(0.7, 0.6, 0.2), scale_m=0.3)])
    rng = np.random.default_rng(13)
    n = 20000
    d = rng.normal(0.0, 1.0, (3, n)).astype(np.float32)
    normals = rng.normal(0.0, 1.0, (3, n)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=0)
    length = np.linalg.norm(d, axis=0).astype(np.float32)
    distance = rng.uniform(0.3, 12.0, n).astype(np.float32)
    row = rng.integers(0, len(table.materials), n).astype(np.int32)
    u, v = (rng.uniform(-20.0, 20.0, n).astype(np.float32) for _ in range(2))
    lighting, focal = Lighting(), np.float32(1.0 / 300.0)
    light = lighting.unit_direction.astype(np.float32)
    ambient, gain = np.float32(lighting.ambient), np.float32(lighting.exposure * 255.0)
    # the NumPy formulation (the renderer before it was compiled)
    incidence = np.abs(d[0] * normals[0] + d[1] * normals[1] + d[2] * normals[2])
    fp = distance * focal / np.maximum(incidence / length, np.float32(0.2))
    lambert = np.maximum(light[0] * normals[0] + light[1] * normals[1]
                         + light[2] * normals[2], np.float32(0.0))
    br = (ambient + (1 - ambient) * lambert) * gain
    expected = np.empty((n, 3), np.uint8)
    expected[:] = np.clip(shade(table, row, u, v, fp) * br[:, None] + np.float32(0.5), 0, 255)
    image = np.empty((n, 3), np.uint8)
    footprint, brightness = np.empty(n, np.float32), np.empty(n, np.float32)
    _shade_pixels(d, normals, distance, length, row, u, v, focal, light, ambient, gain,
                  table.pattern, table.scale, table.noise, table.colour, table.colour2,
                  noise_stack().data[..., 0], image, footprint, brightness)
    np.testing.assert_array_equal(image, expected)
    np.testing.assert_array_equal(footprint, fp)
    np.testing.assert_array_equal(brightness, br)
