"""``impep calibrate stereo`` and ``impep calibrate camera-imu`` end to end, on chessboard
images rendered through a known camera pair and written to disk."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from impep.experiments import cli
from impep.hardware.calibration import (
    ChessboardRenderer,
    ChessboardSpec,
    load_camera_imu_calibration,
    load_stereo_calibration,
)
from impep.models.camera import StereoCameraModel

SIZE = (640, 480)
SPEC = ChessboardSpec(9, 6, 0.025)
K_L = np.array([[650.0, 0, 318.0], [0, 650.0, 242.0], [0, 0, 1]])
K_R = np.array([[652.0, 0, 322.0], [0, 651.0, 238.0], [0, 0, 1]])
D_L = np.array([-0.08, 0.02, 0.0, 0.0, 0.0])
D_R = np.array([-0.07, 0.015, 0.0, 0.0, 0.0])
BASELINE = 0.10
R_LR = cv2.Rodrigues(np.array([0.0, 0.015, 0.0]))[0]
T_LR = -R_LR @ np.array([BASELINE, 0.0, 0.0])


def _rot(rx, ry, rz):
    return cv2.Rodrigues(np.radians([rx, ry, rz]))[0]


@pytest.fixture(scope="module")
def pair_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pairs")
    rng = np.random.default_rng(7)
    render_l = ChessboardRenderer(K_L, D_L, SIZE, SPEC)
    render_r = ChessboardRenderer(K_R, D_R, SIZE, SPEC)
    centre = SPEC.object_points().astype(np.float64).mean(axis=0)
    for k in range(8):
        rot = _rot(*rng.uniform(-28, 28, 3))
        tvec = np.array([BASELINE / 2 + rng.uniform(-0.06, 0.06), rng.uniform(-0.05, 0.05),
                         rng.uniform(0.5, 0.9)]) - rot @ centre
        cv2.imwrite(str(folder / f"left_{k:02d}.png"), render_l.render(cv2.Rodrigues(rot)[0],
                                                                       tvec))
        cv2.imwrite(str(folder / f"right_{k:02d}.png"), render_r.render(
            cv2.Rodrigues(R_LR @ rot)[0], R_LR @ tvec + T_LR))
    return folder


@pytest.fixture(scope="module")
def stereo_file(pair_folder, tmp_path_factory):
    out = tmp_path_factory.mktemp("cal") / "stereo.json"
    assert cli.main(["calibrate", "stereo", "--pairs", str(pair_folder), "--pattern", "9x6",
                     "--square-mm", "25", "--out", str(out), "--plot",
                     str(out.with_suffix(".png"))]) == 0
    return out


def test_stereo_command_recovers_focal_length_and_baseline(stereo_file, capsys):
    cal = load_stereo_calibration(stereo_file)
    assert cal.camera_matrix_left[0, 0] == pytest.approx(650.0, rel=0.01)
    assert cal.camera_matrix_right[0, 0] == pytest.approx(652.0, rel=0.01)
    assert cal.baseline_m == pytest.approx(BASELINE, rel=0.01)
    assert len(cal.image_names) == 8 and cal.image_names[0] == "pair_00.png"
    data = json.loads(stereo_file.read_text())
    assert StereoCameraModel(**data["camera_model"]).baseline_m == pytest.approx(BASELINE,
                                                                                 rel=0.01)
    assert stereo_file.with_suffix(".maps.npz").exists()
    assert stereo_file.with_suffix(".png").stat().st_size > 10_000


def test_stereo_command_prints_the_summary(pair_folder, tmp_path, capsys):
    out = tmp_path / "s.json"
    assert cli.main(["calibrate", "stereo", "--left", str(pair_folder / "left_0[0-3].png"),
                     "--right", str(pair_folder / "right_0[0-3].png"), "--square-mm", "25",
                     "--out", str(out), "--no-maps"]) == 0
    text = capsys.readouterr().out
    assert "4 of 4 pairs used (640x480, 9x6 corners, 25 mm squares)" in text
    assert "RMS reprojection error" in text and "sigma_min =" in text
    assert "baseline |T| = " in text
    assert not out.with_suffix(".maps.npz").exists()


def test_side_by_side_input(pair_folder, tmp_path):
    for k in range(4):
        left = cv2.imread(str(pair_folder / f"left_{k:02d}.png"))
        right = cv2.imread(str(pair_folder / f"right_{k:02d}.png"))
        cv2.imwrite(str(tmp_path / f"sbs_{k:02d}.png"), np.hstack([left, right]))
    out = tmp_path / "sbs.json"
    assert cli.main(["calibrate", "stereo", "--side-by-side", str(tmp_path / "sbs_*.png"),
                     "--square-mm", "25", "--out", str(out), "--no-maps"]) == 0
    cal = load_stereo_calibration(out)
    assert cal.image_names == tuple(f"sbs_{k:02d}.png" for k in range(4))
    assert cal.baseline_m == pytest.approx(BASELINE, rel=0.03)  # four views only


@pytest.mark.parametrize("argv, message", [
    (["--pairs", "/nonexistent-folder"], "is not a folder"),
    (["--left", "/nonexistent/*.png", "--right", "/nonexistent/*.png"], "matches no image"),
    (["--pattern", "nine-by-six", "--left", "a", "--right", "b"], "pattern must look like 9x6"),
    ([], "give --pairs DIR"),
])
def test_stereo_command_errors(argv, message, tmp_path, capsys):
    status = cli.main(["calibrate", "stereo", "--square-mm", "25", "--out",
                       str(tmp_path / "x.json"), *argv])
    assert status == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_camera_imu_command(stereo_file, tmp_path, capsys):
    cal = load_stereo_calibration(stereo_file)
    render = ChessboardRenderer(K_R, D_R, SIZE, SPEC)  # the true right camera
    r_cam_from_imu = _rot(-88.0, 2.0, 4.0)
    centre = SPEC.object_points().astype(np.float64).mean(axis=0)
    rng = np.random.default_rng(9)
    rows = ["image,ax,ay,az"]
    for k in range(6):
        r_cam_from_world = _rot(rng.uniform(-12, 12), rng.uniform(-8, 8), rng.uniform(-12, 12))
        yaw = math.radians(rng.uniform(-30, 30))
        board = np.array([[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0],
                          [-math.sin(yaw), 0, math.cos(yaw)]])
        rot = r_cam_from_world @ board
        image = render.render(cv2.Rodrigues(rot)[0], np.array([0, 0, 0.8]) - rot @ centre)
        cv2.imwrite(str(tmp_path / f"v_{k}.png"), image)
        up_imu = r_cam_from_imu.T @ (r_cam_from_world @ np.array([0.0, -1.0, 0.0]))
        for _ in range(3):  # a short burst at rest
            a = 9.80665 * up_imu + rng.normal(0, 0.01, 3)
            rows.append(f"v_{k}.png,{a[0]:.5f},{a[1]:.5f},{a[2]:.5f}")
    (tmp_path / "imu.csv").write_text("\n".join(rows) + "\n")
    out = tmp_path / "camimu.json"
    status = cli.main(["calibrate", "camera-imu", "--stereo", str(stereo_file), "--images",
                       str(tmp_path / "v_*.png"), "--imu", str(tmp_path / "imu.csv"), "--out",
                       str(out), "--plot", str(tmp_path / "camimu.png")])
    assert status == 0
    text = capsys.readouterr().out
    assert "6 frames used (right camera)" in text and "residual angle per frame" in text
    result = load_camera_imu_calibration(out)
    error = np.degrees(np.arccos(np.clip((np.trace(result.rotation @ r_cam_from_imu.T) - 1) / 2,
                                         -1, 1)))
    assert error < 1.0  # degrees, through a calibration that is itself estimated
    assert (tmp_path / "camimu.png").stat().st_size > 10_000
    np.testing.assert_allclose(cal.rotation_ego_from_camera("right") @ result.rotation,
                               result.rotation_ego_from_imu)


def test_camera_imu_bad_imu_file(stereo_file, tmp_path, capsys):
    (tmp_path / "imu.csv").write_text("image,ax,ay\nv.png,0,0\n")
    cv2.imwrite(str(tmp_path / "v.png"), np.zeros((480, 640), np.uint8))
    status = cli.main(["calibrate", "camera-imu", "--stereo", str(stereo_file), "--images",
                       str(tmp_path / "v.png"), "--imu", str(tmp_path / "imu.csv"), "--out",
                       str(tmp_path / "o.json")])
    assert status == 2
    assert "imu.csv:1: the IMU file needs the columns image,ax,ay,az" in capsys.readouterr().err


# --------------------------------------------------------------- binaural-head (Fig. 4.11)
@pytest.mark.slow
def test_binaural_head_on_the_simulated_head(tmp_path, capsys):
    from impep.models.sensors.audition import BinauralCalibration

    out = tmp_path / "head.npz"
    status = cli.main(["calibrate", "binaural-head", "--head", "sim", "--out", str(out),
                       "--n-distance", "1", "--rho-min", "0.8", "--rho-max", "1.6",
                       "--log-unit", "0.1", "--d-theta-deg", "90", "--d-phi-deg", "30",
                       "--phi-min-deg", "-15", "--phi-max-deg", "15", "--channels", "4",
                       "--fs", "16000", "--record-s", "0.3"])
    assert status == 0
    text = capsys.readouterr().out
    assert "Fig. 4.11 on the simulated head" in text and "1 cells measured" in text
    cal = BinauralCalibration.load(out)
    assert (cal.n_measurements > 0).all() and cal.meta["head"] == "sim"
    tau = cal.mean_source[0, :, 0, 0]  # azimuths -135, -45, 45, 135 deg
    assert tau[2] > 0 and tau[1] == pytest.approx(-tau[2]) and tau[3] == pytest.approx(tau[2])


def test_binaural_head_on_a_bus_without_servos(tmp_path, capsys):
    # the real path, on pyserial's loopback: the ping comes back as an echo, no servo answers
    status = cli.main(["calibrate", "binaural-head", "--head", "dynamixel", "--port", "loop://",
                       "--out", str(tmp_path / "x.npz")])
    assert status == 2
    err = capsys.readouterr().err
    assert "no status packet from Dynamixel id(s) [1]" in err and err.count("\n") == 1
    assert cli.main(["calibrate", "binaural-head", "--head", "dynamixel", "--out",
                     str(tmp_path / "x.npz")]) == 2
    assert "--head dynamixel needs --port" in capsys.readouterr().err


# ------------------------------------------------------- recorded calibrations are kept
def test_an_existing_calibration_is_refused_before_any_work_and_kept(stereo_file, pair_folder,
                                                                     tmp_path, capsys):
    out = tmp_path / "stereo.json"
    out.write_text("measured last week\n")
    status = cli.main(["calibrate", "stereo", "--pairs", str(pair_folder), "--square-mm", "25",
                       "--out", str(out)])
    assert status == 2
    err = capsys.readouterr().err
    assert "already exists" in err and "--force" in err and err.count("\n") == 1
    assert out.read_text() == "measured last week\n"
    # --force replaces it (atomically); parent folders of a new --out are created
    assert cli.main(["calibrate", "stereo", "--pairs", str(pair_folder), "--square-mm", "25",
                     "--out", str(out), "--force", "--no-maps"]) == 0
    assert load_stereo_calibration(out).image_size == SIZE
    deep = tmp_path / "new" / "rig" / "stereo.json"
    assert cli.main(["calibrate", "stereo", "--pairs", str(pair_folder), "--square-mm", "25",
                     "--out", str(deep), "--no-maps"]) == 0 and deep.exists()


def test_camera_imu_never_writes_over_its_inputs(stereo_file, tmp_path, capsys):
    before = stereo_file.read_bytes()
    (tmp_path / "imu.csv").write_text("image,ax,ay,az\nv.png,0,9.8,0\n")
    status = cli.main(["calibrate", "camera-imu", "--stereo", str(stereo_file), "--images",
                       str(tmp_path / "v.png"), "--imu", str(tmp_path / "imu.csv"), "--out",
                       str(stereo_file), "--force"])
    assert status == 2
    assert "is the --stereo input" in capsys.readouterr().err
    assert stereo_file.read_bytes() == before


@pytest.mark.parametrize("procedure", [["binaural", "--hrir", "x.sofa"],
                                       ["binaural-head", "--head", "sim"]])
def test_binaural_calibrations_check_out_and_seed_first(procedure, tmp_path, capsys):
    out = tmp_path / "cal.npz"
    out.write_bytes(b"PK measured")
    assert cli.main(["calibrate", *procedure, "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert out.read_bytes() == b"PK measured"
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["calibrate", *procedure, "--out", str(tmp_path / "b.npz"), "--seed", "-1"])
    assert exit_info.value.code == 2
    assert "must be in [0, 2**63)" in capsys.readouterr().err
