"""Stereo and camera-IMU calibration on chessboards seen through known cameras.

Corners come from ``cv2.projectPoints`` through a known pair (with distortion and Gaussian
noise), and full images from :class:`ChessboardRenderer` (detection included); the
calibration must recover the focal length and the baseline within 1 % (issue 12), the
rectified pair must obey eq. 4.4, and the camera-IMU rotation of eqs 4.7-4.8 must be found
from vertical boards and gravity.
"""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from impep.hardware.calibration import (
    CALIBRATION_VERSION,
    ChessboardRenderer,
    ChessboardSpec,
    calibrate_camera_imu,
    calibrate_stereo,
    calibrate_stereo_points,
    find_chessboard,
    gravity_vertical,
    load_camera_imu_calibration,
    load_stereo_calibration,
    split_side_by_side,
    vertical_from_corners,
)
from impep.models.camera import StereoCameraModel
from impep.models.errors import ConfigError, DataError

SIZE = (640, 480)
SPEC = ChessboardSpec(9, 6, 0.03)
K_LEFT = np.array([[700.0, 0, 322.0], [0, 700.0, 239.0], [0, 0, 1]])
K_RIGHT = np.array([[705.0, 0, 318.0], [0, 704.0, 241.0], [0, 0, 1]])
D_LEFT = np.array([-0.12, 0.05, 0.001, -0.0005, 0.0])
D_RIGHT = np.array([-0.10, 0.03, -0.0008, 0.0004, 0.0])
BASELINE = 0.12
R_LR, _ = cv2.Rodrigues(np.array([0.01, -0.02, 0.005]))  # left -> right camera
T_LR = -R_LR @ np.array([BASELINE, 0.0, 0.0])  # the right camera sits at x = +b


def board_poses(n, rng, distance=(0.6, 1.2)):
    centre = SPEC.object_points().astype(np.float64).mean(axis=0)
    poses = []
    for _ in range(n):
        rvec = rng.uniform(-0.5, 0.5, 3)
        rot, _ = cv2.Rodrigues(rvec)
        target = np.array([rng.uniform(-0.1, 0.1) + BASELINE / 2, rng.uniform(-0.08, 0.08),
                           rng.uniform(*distance)])
        poses.append((rvec, target - rot @ centre))
    return poses


def right_pose(rvec, tvec):
    rot, _ = cv2.Rodrigues(rvec)
    return cv2.Rodrigues(R_LR @ rot)[0], R_LR @ tvec + T_LR


def project(poses, noise, rng):
    obj = SPEC.object_points().astype(np.float64)
    left, right = [], []
    for rvec, tvec in poses:
        pl = cv2.projectPoints(obj, rvec, tvec, K_LEFT, D_LEFT)[0].reshape(-1, 2)
        pr = cv2.projectPoints(obj, *right_pose(rvec, tvec), K_RIGHT, D_RIGHT)[0].reshape(-1, 2)
        left.append(pl + rng.normal(0, noise, pl.shape))
        right.append(pr + rng.normal(0, noise, pr.shape))
    return left, right


@pytest.fixture(scope="module")
def point_calibration():
    rng = np.random.default_rng(1)
    left, right = project(board_poses(15, rng), 0.2, rng)
    return calibrate_stereo_points(left, right, SPEC, SIZE)


@pytest.fixture(scope="module")
def rendered_pairs():
    rng = np.random.default_rng(2)
    poses = board_poses(8, rng)
    render_l = ChessboardRenderer(K_LEFT, D_LEFT, SIZE, SPEC)
    render_r = ChessboardRenderer(K_RIGHT, D_RIGHT, SIZE, SPEC)
    left = [render_l.render(*p) for p in poses]
    right = [render_r.render(*right_pose(*p)) for p in poses]
    # one view with the board outside the right camera: it must be rejected, not used
    left.append(render_l.render(np.zeros(3), np.array([0.25, 0.0, 0.5])))
    right.append(render_r.render(np.zeros(3), np.array([0.9, 0.0, 0.5])))
    return left, right, poses


def test_focal_length_and_baseline_within_one_percent_from_noisy_corners(point_calibration):
    cal = point_calibration
    for k_est, k_true in ((cal.camera_matrix_left, K_LEFT), (cal.camera_matrix_right, K_RIGHT)):
        assert k_est[0, 0] == pytest.approx(k_true[0, 0], rel=0.01)
        assert k_est[1, 1] == pytest.approx(k_true[1, 1], rel=0.01)
        assert k_est[:2, 2] == pytest.approx(k_true[:2, 2], abs=5.0)  # principal point, px
    assert np.linalg.norm(cal.translation) == pytest.approx(BASELINE, rel=0.01)
    assert cal.baseline_m == pytest.approx(BASELINE, rel=0.01)
    residual = cal.rotation @ R_LR.T  # rotation error between the cameras, < 0.5 degree
    assert np.degrees(np.arccos((np.trace(residual) - 1) / 2)) < 0.5
    # the per-view errors reflect the 0.2 px noise; sigma_min is the largest of them
    assert 0.12 < cal.rms_stereo < 0.3
    assert cal.frame_errors.shape == (15, 2)
    assert cal.sigma_min_px == pytest.approx(cal.frame_errors.max())
    assert 0.6 * 0.9 < cal.nearest_distance_m < 1.2


def test_rectified_pair_obeys_eq_4_4(point_calibration):
    """Points seen by the raw cameras, rectified, give Z = f b / d in the rectified frame."""
    cal = point_calibration
    model = cal.camera_model()
    assert isinstance(model, StereoCameraModel) and (model.width, model.height) == SIZE
    rng = np.random.default_rng(5)
    z = rng.uniform(0.8, 5.0, 50)  # points in the left raw camera frame, inside the region the
    points = np.column_stack([rng.uniform(-0.3, 0.3, 50) * z, rng.uniform(-0.2, 0.2, 50) * z,
                              z])  # boards covered (distortion is extrapolated beyond it)
    raw_l = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K_LEFT, D_LEFT)[0]
    raw_r = cv2.projectPoints(points, cv2.Rodrigues(R_LR)[0], T_LR, K_RIGHT, D_RIGHT)[0]
    rect_l = cv2.undistortPoints(raw_l, cal.camera_matrix_left, cal.dist_left,
                                 R=cal.rect_left, P=cal.proj_left).reshape(-1, 2)
    rect_r = cv2.undistortPoints(raw_r, cal.camera_matrix_right, cal.dist_right,
                                 R=cal.rect_right, P=cal.proj_right).reshape(-1, 2)
    np.testing.assert_allclose(rect_l[:, 1], rect_r[:, 1], atol=0.4)  # same rows, < 0.4 px
    disparity = rect_l[:, 0] - rect_r[:, 0]
    z_true = (cal.rect_left @ points.T)[2]
    # d = f b / Z to a fraction of a pixel (the calibration's own error), so Z within 1 %
    # where the boards were (0.6-1.2 m) and growing as Z^2 beyond
    np.testing.assert_allclose(disparity, model.disparity_from_depth(z_true), atol=0.3)
    near = z_true < 2.0
    np.testing.assert_allclose(model.depth_from_disparity(disparity)[near], z_true[near],
                               rtol=0.01)
    x, y, _ = model.points_from_disparity(rect_l[:, 0], rect_l[:, 1], disparity)
    # cyclopean origin midway to the right camera (at +b along the rectified x), X left, Y up
    ego_true = np.diag([-1, -1, 1]) @ (cal.rect_left @ points.T - np.array(
        [[cal.baseline_m / 2], [0], [0]]))
    np.testing.assert_allclose(x, ego_true[0], atol=0.02)
    np.testing.assert_allclose(y, ego_true[1], atol=0.02)


def test_sigma_min_in_pixels_and_metres(point_calibration):
    cal = point_calibration
    assert cal.sigma_disparity_px == pytest.approx(math.sqrt(2) * cal.sigma_min_px)
    rho = 2.0
    expected = rho ** 2 * cal.sigma_disparity_px / (cal.focal_px * cal.baseline_m)
    assert cal.depth_sigma(rho) == pytest.approx(expected)
    assert cal.sigma_min_m == pytest.approx(cal.depth_sigma(cal.nearest_distance_m))
    assert cal.depth_sigma(np.array([1.0, 2.0])).tolist() == pytest.approx(
        [cal.depth_sigma(1.0), cal.depth_sigma(2.0)])


def test_rendered_chessboards_detection_and_calibration(rendered_pairs):
    left, right, poses = rendered_pairs
    obj = SPEC.object_points().astype(np.float64)
    corners = find_chessboard(left[0], SPEC)
    truth = cv2.projectPoints(obj, *poses[0], K_LEFT, D_LEFT)[0].reshape(-1, 2)
    if np.linalg.norm(corners[0] - truth[0]) > np.linalg.norm(corners[0] - truth[-1]):
        corners = corners[::-1]  # the detector may number the board from the other end
    error = np.linalg.norm(corners - truth, axis=1)  # sub-pixel detection on rendered images
    assert error.mean() < 0.15 and error.max() < 0.5
    names = [f"pair-{k:02d}.png" for k in range(len(left))]
    cal = calibrate_stereo(left, right, SPEC, image_names=names)
    assert cal.rejected == ("pair-08.png",)
    assert len(cal.image_names) == 8
    assert cal.camera_matrix_left[0, 0] == pytest.approx(700.0, rel=0.01)
    assert cal.camera_matrix_right[0, 0] == pytest.approx(705.0, rel=0.01)
    assert cal.baseline_m == pytest.approx(BASELINE, rel=0.01)
    assert cal.rms_stereo < 0.3


def test_rectified_images_put_corners_on_the_same_rows(rendered_pairs, point_calibration):
    left, right, _ = rendered_pairs
    cal = point_calibration
    rl, rr = cal.rectify(left[1], right[1])
    cl, cr = find_chessboard(rl, SPEC), find_chessboard(rr, SPEC)
    if np.linalg.norm(cl[0] - cr[0]) > np.linalg.norm(cl[0] - cr[-1]):
        cr = cr[::-1]
    assert np.abs(cl[:, 1] - cr[:, 1]).max() < 0.5
    assert (cl[:, 0] - cr[:, 0]).min() > 0  # Middlebury: the left pixel is right of the match
    with pytest.raises(ConfigError, match="calibration is for 640x480"):
        cal.rectify(left[0][:10], right[0])


def test_file_round_trip_and_plain_json_camera_model(point_calibration, tmp_path):
    cal = point_calibration
    path = cal.save(tmp_path / "stereo.json")
    data = json.loads(path.read_text())
    assert data["version"] == CALIBRATION_VERSION and data["kind"] == "impep.stereo_calibration"
    assert StereoCameraModel(**data["camera_model"]) == cal.camera_model()  # no impep loader
    assert (tmp_path / "stereo.maps.npz").exists()
    loaded = load_stereo_calibration(path)
    np.testing.assert_allclose(loaded.camera_matrix_left, cal.camera_matrix_left)
    np.testing.assert_allclose(loaded.proj_right, cal.proj_right)
    assert loaded.camera_model() == cal.camera_model()
    assert loaded.sigma_min_px == cal.sigma_min_px and loaded.pattern == SPEC
    for a, b in zip(loaded.rectification_maps(), cal.rectification_maps(), strict=True):
        np.testing.assert_array_equal(a, b)
    (tmp_path / "stereo.maps.npz").unlink()  # maps are recomputed when absent
    again = load_stereo_calibration(path)
    np.testing.assert_allclose(again.rectification_maps()[0], cal.rectification_maps()[0],
                               atol=1e-3)


def test_bad_calibration_files(point_calibration, tmp_path):
    with pytest.raises(DataError, match="not found"):
        load_stereo_calibration(tmp_path / "missing.json")
    broken = tmp_path / "broken.json"
    broken.write_text('{"version": 1,\n "kind": ')
    with pytest.raises(DataError, match=r"broken.json:2: not valid JSON"):
        load_stereo_calibration(broken)
    data = point_calibration.to_dict()
    for change, message in ((("version", 99), "unsupported calibration version 99"),
                            (("kind", "impep.camera_imu_calibration"), "not an impep.stereo"),
                            (("rotation", [[1, 0], [0, 1]]), r"rotation must have shape \(3, 3\)"),
                            (("dist_left", [float("nan")] * 5), "non-finite")):
        bad = dict(data)
        bad[change[0]] = change[1]
        path = tmp_path / "bad.json"
        path.write_text(json.dumps(bad))
        with pytest.raises(DataError, match=message):
            load_stereo_calibration(path)


def test_input_errors():
    rng = np.random.default_rng(0)
    left, right = project(board_poses(2, rng), 0.1, rng)
    with pytest.raises(ConfigError, match="at least 3 views"):
        calibrate_stereo_points(left, right, SPEC, SIZE)
    left, right = project(board_poses(3, rng), 0.1, rng)
    with pytest.raises(ConfigError, match="has 53/54 corners"):
        calibrate_stereo_points([left[0][:-1], *left[1:]], right, SPEC, SIZE)
    blank = [np.full((480, 640), 128, np.uint8)] * 3
    with pytest.raises(ConfigError, match="found in both images of only 0 of 3 pairs"):
        calibrate_stereo(blank, blank, SPEC)
    with pytest.raises(ConfigError, match="inner corners"):
        ChessboardSpec.parse("9by6", 25)
    assert ChessboardSpec.parse("9x6", 25.0) == ChessboardSpec(9, 6, 0.025)
    with pytest.raises(ConfigError, match="columns must be an integer >= 3"):
        ChessboardSpec(2, 6)
    with pytest.raises(ConfigError, match="even width"):
        split_side_by_side(np.zeros((4, 5)))


def test_reversed_corner_numbering_in_one_camera_is_aligned():
    rng = np.random.default_rng(3)
    left, right = project(board_poses(8, rng), 0.1, rng)
    right = [r[::-1] for r in right]  # the detector numbered the right view from the far end
    cal = calibrate_stereo_points(left, right, SPEC, SIZE)
    assert cal.baseline_m == pytest.approx(BASELINE, rel=0.01)


# ------------------------------------------------------------------------- camera-IMU
def test_vertical_of_an_upright_frontoparallel_board():
    obj = SPEC.object_points().astype(np.float64)
    corners = cv2.projectPoints(obj, np.zeros(3), np.array([-0.1, -0.05, 1.0]), K_LEFT,
                                D_LEFT)[0].reshape(-1, 2)
    vertical, line_rms = vertical_from_corners(corners, SPEC, K_LEFT, D_LEFT)
    np.testing.assert_allclose(vertical, [0, -1, 0], atol=1e-6)  # up = -y in OpenCV axes
    assert line_rms < 1e-6
    horizontal, _ = vertical_from_corners(corners, SPEC, K_LEFT, D_LEFT, vertical_lines="rows")
    assert abs(horizontal[1]) < 1e-6 and abs(abs(horizontal[0]) - 1) < 1e-6


def test_vertical_vanishing_point_of_a_tilted_board():
    rng = np.random.default_rng(4)
    obj = SPEC.object_points().astype(np.float64)
    for _ in range(5):
        rvec = rng.uniform(-0.6, 0.6, 3)
        rot, _ = cv2.Rodrigues(rvec)
        corners = cv2.projectPoints(obj, rvec, np.array([-0.12, -0.08, 0.9]), K_LEFT,
                                    D_LEFT)[0].reshape(-1, 2)
        vertical, _ = vertical_from_corners(corners, SPEC, K_LEFT, D_LEFT)
        board_down = rot[:, 1]  # the board's y axis (down the columns) in the camera frame
        assert abs(vertical @ board_down) == pytest.approx(1.0, abs=1e-6)


def test_gravity_vertical_needs_rest():
    np.testing.assert_allclose(gravity_vertical([0, 0, 9.81]), [0, 0, 1])
    burst = np.array([[0.1, 0, 9.8], [-0.1, 0, 9.82]])
    np.testing.assert_allclose(gravity_vertical(burst), [0, 0, 1], atol=1e-9)
    assert gravity_vertical([0, 0, 11.0]) is None  # accelerating: not the vertical
    assert gravity_vertical([np.nan, 0, 9.8]) is None


def _rotation(rx, ry, rz):
    return cv2.Rodrigues(np.radians([rx, ry, rz]))[0]


def test_camera_imu_boresight_from_rendered_vertical_boards(point_calibration):
    cal = point_calibration
    r_cam_from_imu = _rotation(92.0, -3.0, 1.5)  # the IMU mounted sideways on the head
    rng = np.random.default_rng(8)
    render = ChessboardRenderer(cal.camera_matrix_right, cal.dist_right, SIZE, SPEC)
    obj_centre = SPEC.object_points().astype(np.float64).mean(axis=0)
    images, accels = [], []
    for k in range(8):
        # the head (camera) pitched and rolled between frames; the board vertical, turned
        r_cam_from_world = _rotation(rng.uniform(-15, 15), rng.uniform(-10, 10),
                                     rng.uniform(-15, 15))
        up_world = np.array([0.0, -1.0, 0.0])  # world frame with OpenCV-like axes, y down
        yaw = np.radians(rng.uniform(-35, 35))
        r_world_from_board = np.array([[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0],
                                       [-math.sin(yaw), 0, math.cos(yaw)]])
        rot = r_cam_from_world @ r_world_from_board
        tvec = np.array([0.0, 0.0, 0.9]) - rot @ obj_centre
        images.append(render.render(cv2.Rodrigues(rot)[0], tvec))
        up_cam = r_cam_from_world @ up_world
        accel = 9.80665 * (r_cam_from_imu.T @ up_cam) + rng.normal(0, 0.005, 3)
        accels.append(accel if k != 3 else accel * 1.2)  # frame 3: the head was moving
    result = calibrate_camera_imu(cal, images, accels, SPEC, camera="right")
    assert len(result.frame_names) == 7 and "frame-003: IMU not at rest" in result.rejected[0]
    angle = np.degrees(np.arccos(np.clip((np.trace(result.rotation @ r_cam_from_imu.T) - 1) / 2,
                                         -1, 1)))
    assert angle < 0.5  # degrees
    assert result.residuals_deg.shape == (7,) and result.rms_deg < 0.3
    np.testing.assert_allclose(result.rotation_ego_from_imu,
                               cal.rotation_ego_from_camera("right") @ result.rotation)
    w, x, y, z = result.quaternion
    assert w * w + x * x + y * y + z * z == pytest.approx(1.0)


def test_camera_imu_file_round_trip_and_errors(point_calibration, tmp_path):
    cal = point_calibration
    render = ChessboardRenderer(cal.camera_matrix_right, cal.dist_right, SIZE, SPEC)
    image = render.render(np.zeros(3), np.array([-0.12, -0.07, 0.8]))
    with pytest.raises(ConfigError, match="only 1 usable frame"):
        calibrate_camera_imu(cal, [image], [[0, 0, 9.81]], SPEC)
    with pytest.raises(ConfigError, match="2 images and 1 IMU readings"):
        calibrate_camera_imu(cal, [image, image], [[0, 0, 9.81]], SPEC)
    images = [render.render(cv2.Rodrigues(_rotation(0, 0, a))[0],
                            np.array([-0.12, -0.07, 0.8])) for a in (-12, 0, 12)]
    accels = [9.80665 * (_rotation(0, 0, a) @ np.array([0, -1.0, 0])) for a in (-12, 0, 12)]
    result = calibrate_camera_imu(cal, images, accels, SPEC)
    np.testing.assert_allclose(result.rotation, np.eye(3), atol=5e-3)
    path = result.save(tmp_path / "camimu.json")
    loaded = load_camera_imu_calibration(path)
    np.testing.assert_allclose(loaded.quaternion, result.quaternion)
    np.testing.assert_allclose(loaded.residuals_deg, result.residuals_deg)
    assert json.loads(path.read_text())["kind"] == "impep.camera_imu_calibration"
    with pytest.raises(DataError, match="not an impep.camera_imu_calibration"):
        load_camera_imu_calibration(cal.save(tmp_path / "stereo.json", maps=False))
