"""Tests of the stereo front-end (thesis sec. 2.2.2 vision, eqs 2.1-2.3, 4.4; sec. 4.2.1)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from impep.models.camera import StereoCameraModel
from impep.models.errors import ConfigError
from impep.models.frontends.stereo import StereoMatcher, to_grey


def _texture(shape, seed):
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur((rng.random(shape) * 255).astype(np.float32), (0, 0), 1.0)


def plane_and_box(h=240, w=320, d_plane=10, d_box=24, box=(60, 180, 120, 240), seed=0):
    """A textured frontoparallel plane (disparity d_plane) and a nearer box (d_box).

    Returns the left and right images and the ground-truth left disparity (NaN where the
    plane is hidden from the right camera by the box).
    """
    pad = 64
    plane = _texture((h, w + 2 * pad), seed)
    front = _texture((h, w + 2 * pad), seed + 1)
    v0, v1, u0, u1 = box
    left = plane[:, pad:pad + w].copy()
    right = plane[:, pad + d_plane:pad + d_plane + w].copy()  # left u is right u - d
    left[v0:v1, u0:u1] = front[v0:v1, pad + u0:pad + u1]
    right[v0:v1, u0 - d_box:u1 - d_box] = front[v0:v1, pad + u0:pad + u1]
    truth = np.full((h, w), float(d_plane))
    truth[v0:v1, u0:u1] = d_box
    behind = np.zeros((h, w), bool)
    u = np.arange(w)[None, :] - d_plane
    behind[v0:v1] = (u >= u0 - d_box) & (u < u1 - d_box)
    behind[v0:v1, u0:u1] = False
    truth[behind] = np.nan
    return left.astype(np.uint8), right.astype(np.uint8), truth


@pytest.fixture(scope="module")
def scene():
    return plane_and_box()


@pytest.mark.parametrize("method, within, coverage", [
    ("sgbm", 0.99, 0.75), ("bm", 0.99, 0.65), ("population", 0.85, 0.75)])
def test_synthetic_plane_and_box_disparity(scene, method, within, coverage):
    left, right, truth = scene
    m = StereoMatcher(num_disparities=32, method=method).compute(left, right)
    usable = np.isfinite(truth)
    usable[:, :32] = False  # no match for the left border
    ok = usable & m.valid
    error = np.abs(m.disparity - truth)[ok]
    assert (error < 1.0).mean() >= within
    assert ok.sum() / usable.sum() >= coverage
    assert np.nanmedian(m.disparity[60:180, 150:230]) == pytest.approx(24.0, abs=0.25)
    assert m.disparity.dtype == np.float32 and m.confidence.dtype == np.float32



def _opencv_left_right_check(matcher, grey_l, grey_r):
    """The left-right check and cyclopean image written with NumPy and ``cv2.remap``."""
    def pixels(raw):
        return np.where(raw < 16 * matcher.min_disparity, np.nan,
                        raw.astype(np.float32) / 16.0).astype(np.float32)

    d_l = pixels(matcher._left.compute(grey_l, grey_r))
    d_r = pixels(matcher._right.compute(np.ascontiguousarray(grey_r[:, ::-1]),
                                        np.ascontiguousarray(grey_l[:, ::-1]))[:, ::-1])
    h, w = d_l.shape
    v = np.ascontiguousarray(np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)))
    u = (np.arange(w, dtype=np.float32)[None, :] - np.nan_to_num(d_l, nan=0.0)).astype(
        np.float32)
    d_r = np.ascontiguousarray(d_r)
    back = cv2.remap(d_r, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=float("nan"))
    nearest = cv2.remap(d_r, u, v, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=float("nan"))
    difference = np.abs(d_l - np.where(np.isfinite(back), back, nearest))
    valid = np.isfinite(d_l) & np.isfinite(difference) & (difference <= matcher.lr_max_diff_px)
    confidence = np.where(valid, np.exp(-0.5 * (difference / matcher.lr_sigma_px) ** 2), 0.0)
    disparity = np.where(valid, d_l, np.nan).astype(np.float32)
    u = (np.arange(w, dtype=np.float32)[None, :] - np.where(valid, disparity, 0.0)).astype(
        np.float32)
    right = cv2.remap(grey_r.astype(np.float32), u, v, cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REPLICATE)
    cyclopean = np.where(valid, 0.5 * (grey_l.astype(np.float32) + right), grey_l)
    return disparity, confidence.astype(np.float32), cyclopean.astype(np.float32)


@pytest.mark.parametrize("options", [
    {}, {"method": "bm"}, {"min_disparity": 3, "lr_max_diff_px": 2.0, "lr_sigma_px": 0.8},
    {"method": "bm", "min_disparity": -4, "block_size": 9}])
def test_compiled_left_right_check_equals_the_opencv_formulation(scene, options):
    # pins the one-pass kernel to cv2.remap's bilinear / nearest reads, bit for bit
    left, right, _ = scene
    camera = StereoCameraModel(width=320, height=240, focal_px=300.0, baseline_m=0.1)
    matcher = StereoMatcher(num_disparities=32, camera=camera, **options)
    m = matcher.compute(left, right)
    disparity, confidence, cyclopean = _opencv_left_right_check(matcher, left, right)
    np.testing.assert_array_equal(m.disparity, disparity)
    np.testing.assert_array_equal(m.confidence, confidence)
    np.testing.assert_array_equal(m.cyclopean, cyclopean)
    depth = np.asarray(camera.depth_from_disparity(disparity), dtype=np.float32)  # eq. 4.4
    np.testing.assert_array_equal(m.depth, depth)

def test_occluded_pixels_fail_the_left_right_check(scene):
    left, right, truth = scene
    m = StereoMatcher(num_disparities=32).compute(left, right)
    hidden = np.isnan(truth)
    assert m.valid[hidden].mean() < 0.1
    assert np.all(m.confidence[~m.valid] == 0.0)
    assert np.all((m.confidence >= 0) & (m.confidence <= 1))
    assert m.confidence[m.valid].mean() > 0.9


def test_confidence_follows_the_left_right_difference():
    rng = np.random.default_rng(3)
    left = cv2.GaussianBlur((rng.random((160, 240)) * 255).astype(np.float32), (0, 0), 1.0)
    right = np.roll(left, -8, axis=1)
    right[:, 120:] = np.roll(left, -9, axis=1)[:, 120:]  # the right half disagrees by 1 px...
    matcher = StereoMatcher(num_disparities=16, method="sgbm", lr_max_diff_px=2.0)
    m = matcher.compute(left.astype(np.uint8), right.astype(np.uint8))
    # consistent pixels have lambda ~ 1; lambda = exp(-diff^2 / (2 sigma^2)) elsewhere
    assert np.nanmedian(m.confidence[:, 40:100]) > 0.95
    difference = np.abs(m.disparity - 8.0)
    assert np.all(m.confidence[m.valid] <= 1.0)
    assert np.nanmedian(difference[:, 40:100]) < 0.2


def test_depth_follows_eq_4_4_and_views(scene):
    left, right, truth = scene
    camera = StereoCameraModel(width=320, height=240, focal_px=300.0, baseline_m=0.1)
    m = StereoMatcher(num_disparities=32, camera=camera).compute(left, right)
    np.testing.assert_allclose(m.depth[m.valid], 300.0 * 0.1 / m.disparity[m.valid], rtol=1e-6)
    assert np.nanmedian(m.depth[60:180, 150:230]) == pytest.approx(30.0 / 24.0, rel=0.01)
    assert np.all(np.isnan(m.depth[~m.valid]))
    assert m.camera is camera
    right_depth = m.depth_in_view("right")
    # the box (disparity 24) appears 24 pixels further left in the right view
    assert np.nanmedian(right_depth[60:180, 150 - 24:230 - 24]) == pytest.approx(1.25, rel=0.01)
    cyclo = m.depth_in_view("cyclopean")
    assert np.nanmedian(cyclo[60:180, 150 - 12:230 - 12]) == pytest.approx(1.25, rel=0.01)
    np.testing.assert_array_equal(m.depth_in_view("left"), m.depth)


def test_cyclopean_image_averages_the_two_views(scene):
    left, right, _ = scene
    m = StereoMatcher(num_disparities=32).compute(left, right)
    # here I_R(u - d) = I_L(u) wherever the match is right, so I_C equals I_L (eq. 2.3)
    good = m.valid & (np.abs(m.cyclopean - left) < 255)
    assert np.median(np.abs(m.cyclopean[good] - left[good])) < 2.0
    np.testing.assert_array_equal(m.cyclopean[~m.valid], left[~m.valid].astype(np.float32))


def test_middlebury_motorcycle_ground_truth():
    data = pytest.importorskip("skimage.data")
    left, right, truth = data.stereo_motorcycle()
    m = StereoMatcher(num_disparities=64).compute(left, right)
    ok = np.isfinite(truth) & m.valid
    within = (np.abs(m.disparity - truth)[ok] < 1.0).mean()
    coverage = ok.sum() / np.isfinite(truth).sum()
    # measured: 93% of the matched pixels within 1 px of ground truth, 79% of pixels matched
    assert within > 0.9
    assert coverage > 0.7


@settings(max_examples=8, deadline=None)
@given(st.integers(2, 40), st.integers(0, 1000))
def test_a_constant_shift_is_recovered(shift, seed):
    texture = _texture((96, 160), seed)
    left = texture.astype(np.uint8)
    right = np.roll(texture, -shift, axis=1).astype(np.uint8)
    m = StereoMatcher(num_disparities=48, method="bm", block_size=9).compute(left, right)
    assert np.nanmedian(m.disparity) == pytest.approx(shift, abs=0.25)


def test_bad_parameters_and_images():
    with pytest.raises(ConfigError, match="multiple of 16"):
        StereoMatcher(num_disparities=20)
    with pytest.raises(ConfigError, match="block_size"):
        StereoMatcher(block_size=4)
    with pytest.raises(ConfigError, match="method"):
        StereoMatcher(method="magic")
    matcher = StereoMatcher(num_disparities=16)
    with pytest.raises(ConfigError, match="differ in shape"):
        matcher.compute(np.zeros((50, 60), np.uint8), np.zeros((50, 61), np.uint8))
    with pytest.raises(ConfigError, match="too small"):
        matcher.compute(np.zeros((50, 10), np.uint8), np.zeros((50, 10), np.uint8))
    camera = StereoCameraModel(width=64, height=48)
    with pytest.raises(ConfigError, match="camera"):
        StereoMatcher(num_disparities=16, camera=camera).compute(
            np.zeros((50, 60), np.uint8), np.zeros((50, 60), np.uint8))
    with pytest.raises(ConfigError, match=r"\[0, 1\]"):
        to_grey(np.full((4, 4), 2.0))
    assert to_grey(np.ones((4, 4, 3))).max() == 255
