"""Tests of the visual saliency front-end and the projection onto the grid (sec. 5.3.1)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from impep.models.bvm import BVMConfig
from impep.models.camera import StereoCameraModel
from impep.models.errors import ConfigError
from impep.models.frontends.saliency import (
    detect_faces,
    face_conspicuity,
    flow_conspicuity,
    gaussian_spots,
    itti_koch_conspicuity,
    project_to_grid,
)


def _textured_background(shape=(240, 320), seed=0):
    rng = np.random.default_rng(seed)
    import cv2

    return cv2.GaussianBlur((rng.random(shape) * 255).astype(np.float32), (0, 0), 2.0).astype(
        np.uint8)


def test_a_moving_square_is_salient_only_where_it_moves():
    background = _textured_background()
    square = (np.random.default_rng(1).random((40, 40)) * 255).astype(np.uint8)
    previous, current = background.copy(), background.copy()
    previous[100:140, 100:140] = square
    current[100:140, 106:146] = square  # moved 6 px right; the background stands still
    q, flow = flow_conspicuity(previous, current, return_flow=True)
    assert q.dtype == np.float32 and q.min() >= 0.0 and q.max() <= 1.0
    assert np.median(q[108:132, 110:140]) > 0.6
    _, medium = flow_conspicuity(previous, current, preset="medium", return_flow=True)
    assert np.median(medium[108:132, 110:140, 0]) == pytest.approx(6.0, abs=0.5)
    assert np.median(flow[108:132, 110:140, 0]) > 4.0  # the fast preset underestimates a bit
    far = np.ones_like(q, bool)
    far[80:160, 80:170] = False
    assert np.percentile(q[far], 95) < 0.1


def test_a_still_scene_has_no_flow_saliency():
    frame = _textured_background(seed=2)
    assert flow_conspicuity(frame, frame).max() < 0.05


def test_faces_are_detected_on_the_astronaut_and_rendered_as_gaussians():
    data = pytest.importorskip("skimage.data")
    image = data.astronaut()
    faces = detect_faces(image)
    assert len(faces) >= 1
    u, v = faces[0].centre
    assert 180 < u < 270 and 70 < v < 170  # Eileen Collins' face
    q, found = face_conspicuity(image, sigma_per_width=0.5)
    assert found == faces
    assert q.shape == image.shape[:2] and q.dtype == np.float32
    assert q[round(v), round(u)] == pytest.approx(1.0, abs=1e-3)
    assert q[450, 450] < 1e-3
    assert q.min() >= 0.0 and q.max() <= 1.0


def test_no_face_in_noise():
    noise = (np.random.default_rng(3).random((200, 200)) * 255).astype(np.uint8)
    q, faces = face_conspicuity(noise)
    assert faces == () and q.max() == 0.0


def test_gaussian_spots_values():
    q = gaussian_spots((50, 60), [(20.0, 25.0), (21.0, 25.0)], [4.0, 2.0])
    assert q[25, 20] == pytest.approx(1.0)
    # (24, 25): one sigma from the first spot, 1.5 sigma from the second -> the larger value
    assert q[25, 24] == pytest.approx(max(math.exp(-0.5), math.exp(-9 / 8)), rel=1e-5)
    # one sigma from the first spot along v
    assert q[29, 20] == pytest.approx(math.exp(-0.5), rel=1e-5)
    assert q.max() <= 1.0
    with pytest.raises(ConfigError, match="sigmas_px"):
        gaussian_spots((5, 5), [(1, 1)], [0.0])


def test_itti_koch_finds_a_pop_out_target():
    image = np.full((256, 256, 3), 0.4, dtype=np.float32)
    image[120:136, 60:76] = (1.0, 0.0, 0.0)  # a red square on grey
    s, channels = itti_koch_conspicuity(image, return_channels=True)
    assert s.shape == (256, 256) and s.dtype == np.float32
    assert s.min() >= 0.0 and s.max() == pytest.approx(1.0)
    peak = np.unravel_index(np.argmax(s), s.shape)
    assert 100 < peak[0] < 156 and 40 < peak[1] < 96
    assert set(channels) == {"intensity", "colour", "orientation"}
    grey = itti_koch_conspicuity(image.mean(axis=2))
    assert grey.shape == (256, 256)
    with pytest.raises(ConfigError, match="too small"):
        itti_koch_conspicuity(np.zeros((64, 64)))


def test_projection_keeps_the_maximum_per_cell():
    cfg = BVMConfig(n_distance=10, rho_min=0.5, rho_max=5.0, d_theta_deg=5, d_phi_deg=5)
    camera = StereoCameraModel(width=64, height=48, focal_px=60.0)
    q = np.zeros((48, 64), np.float32)
    q[24, 32], q[24, 33], q[10, 10] = 0.3, 0.8, 0.6
    depth = np.full((48, 64), 2.0)
    depth[10, 10] = np.nan  # no depth: not projected
    grid = project_to_grid(cfg, q, depth, camera, view="right")
    assert grid.shape == cfg.shape and grid.dtype == np.float32
    rho, theta, phi = camera.spherical_from_depth(depth, view="right")
    k, i, j = (int(c) for c in cfg.cell_index(rho[24, 32], theta[24, 32], phi[24, 32]))
    assert cfg.cell_index(rho[24, 33], theta[24, 33], phi[24, 33]) == (k, i, j)
    assert grid[k, i, j] == pytest.approx(0.8)  # the highest of the two pixels
    assert np.count_nonzero(grid) == 1


def test_projection_keeps_the_maximum_per_cell_not_per_direction():
    """Two pixels of one direction cell at 1.5 m and 3 m keep their own values in their own
    distance cells (the documented reading of sec. 5.3.1 step 2)."""
    cfg = BVMConfig(n_distance=10, rho_min=0.5, rho_max=5.0, d_theta_deg=5, d_phi_deg=5)
    camera = StereoCameraModel(width=64, height=48, focal_px=60.0)
    q = np.zeros((48, 64), np.float32)
    q[24, 32], q[24, 33] = 0.9, 0.4
    depth = np.full((48, 64), np.nan)
    depth[24, 32], depth[24, 33] = 1.5, 3.0
    grid = project_to_grid(cfg, q, depth, camera, view="right")
    rho, theta, phi = camera.spherical_from_depth(depth, view="right")
    near = tuple(int(c) for c in cfg.cell_index(rho[24, 32], theta[24, 32], phi[24, 32]))
    far = tuple(int(c) for c in cfg.cell_index(rho[24, 33], theta[24, 33], phi[24, 33]))
    assert near[1:] == far[1:] and near[0] < far[0]  # one direction, two distance cells
    assert grid[near] == pytest.approx(0.9) and grid[far] == pytest.approx(0.4)
    assert np.count_nonzero(grid) == 2  # nothing in the cells between or beyond


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000))
def test_projection_equals_a_brute_force_maximum(seed):
    rng = np.random.default_rng(seed)
    cfg = BVMConfig(n_distance=6, rho_min=0.5, rho_max=4.0, d_theta_deg=4, d_phi_deg=4)
    camera = StereoCameraModel(width=40, height=30, focal_px=40.0)
    q = rng.random((30, 40)).astype(np.float32)
    depth = rng.uniform(0.3, 6.0, (30, 40))
    depth[rng.random((30, 40)) < 0.2] = np.nan
    grid = project_to_grid(cfg, q, depth, camera, view="left")
    expected = np.zeros(cfg.shape, np.float32)
    rho, theta, phi = camera.spherical_from_depth(depth, view="left")
    for v in range(30):
        for u in range(40):
            if not np.isfinite(depth[v, u]):
                continue
            cell = tuple(int(c) for c in cfg.cell_index(rho[v, u], theta[v, u], phi[v, u]))
            if cell[0] >= 0:
                expected[cell] = max(expected[cell], q[v, u])
    np.testing.assert_array_equal(grid, expected)


def test_projection_rejects_bad_maps():
    cfg = BVMConfig(n_distance=4, rho_min=0.5, rho_max=3.0, d_theta_deg=10, d_phi_deg=10)
    camera = StereoCameraModel(width=20, height=10, focal_px=20.0)
    with pytest.raises(ConfigError, match="shape"):
        project_to_grid(cfg, np.zeros((10, 21)), np.ones((10, 20)), camera)
    with pytest.raises(ConfigError, match=r"\[0, 1\]"):
        project_to_grid(cfg, np.full((10, 20), 1.5), np.ones((10, 20)), camera)
