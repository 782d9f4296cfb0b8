"""Tests for reports.rerun_log: rerun recordings of BVM time series, re-read with rerun's reader."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from impep.models.bvm import VELOCITIES, BVMConfig
from impep.models.camera import StereoCameraModel
from impep.models.errors import ConfigError, DataError, ImpepError
from impep.models.frames import cartesian_to_spherical
from impep.reports.rerun_log import (
    UNSEEN_COLOUR,
    RerunLogger,
    alpha_from_probability,
    cell_geometry,
    direction_grey,
    direction_image,
    head_rotation,
    read_recording,
    velocity_arrows,
)
from impep.reports.rerun_log import _yaw_pitch_quaternions as yaw_pitch_quaternions

CFG = BVMConfig(n_distance=5, rho_min=1.0, rho_max=3.0, d_theta_deg=10, d_phi_deg=10)
CAMERA = StereoCameraModel(width=80, height=60, focal_px=70)


def _chunks(path, entity):
    from rerun.chunk import RrdReader

    return [c for c in RrdReader(path).stream().to_chunks() if c.entity_path == "/" + entity]


def _column(path, entity, column):
    values = []
    for chunk in _chunks(path, entity):
        batch = chunk.to_record_batch()
        values.extend(batch.column(column).to_pylist())
    return values


# ---------------------------------------------------------------------------- the file itself
def test_recording_holds_expected_entities_and_time_points(tmp_path):
    path = tmp_path / "sub" / "run.rrd"
    occupancy = np.full(CFG.shape, 0.3)
    occupancy[2, 20, 10] = 0.95
    occupancy[3, 21, 10] = 0.7
    velocity = np.full(CFG.shape + (7,), 1 / 7)
    velocity[2, 20, 10] = [0.1, 0.1, 0.1, 0.4, 0.1, 0.1, 0.1]
    n_steps = 12
    with RerunLogger(path, CFG, camera=CAMERA, map_interval_s=0.2,
                     run_info={"seed": 7, "scenario": "unit"}) as rec:
        for step in range(n_steps):
            t = 0.05 * step
            rec.log_step(
                t, occupancy, velocity=velocity, head=(0.1, 0.0), gaze=(0.2, 0.05),
                cyclopean=np.full((60, 80), 100.0, np.float32),
                images={"left": np.zeros((60, 80, 3), np.uint8)},
                uncertainty_interest=occupancy, gaze_log_posterior=np.log(occupancy),
                saliency={"faces": occupancy}, inhibition_of_return=occupancy,
                audio_directions=[(0.5, 0.1)], imu_angles={"yaw": 0.01 * step},
                timings={"bvm": 1.0, "vision": 2.0}, events=["hello"] if step == 3 else (),
                key_frame=(step == 5))
    summary = read_recording(path)
    assert summary.timelines == ("time",)          # one timeline: no log_time / log_tick
    assert summary.n_time_points == n_steps
    assert summary.time_range == pytest.approx((0.0, 0.05 * (n_steps - 1)))
    expected = {
        "run", "world", "world/map/occupied", "world/map/velocity", "world/head",
        "world/head/forward", "world/head/camera", "world/gaze", "world/audio",
        "images/cyclopean", "images/left", "maps/uncertainty_interest", "maps/gaze_posterior",
        "maps/inhibition_of_return", "maps/saliency/faces", "audio/azimuth_deg",
        "head/pan_deg", "head/tilt_deg", "gaze/azimuth_deg", "gaze/elevation_deg",
        "imu/yaw_deg", "timings/bvm_ms", "timings/vision_ms", "map/occupied_cells", "events",
    }
    assert expected <= set(summary.entity_paths)
    # scalars at every step; maps at t = 0, 0.2, 0.4 (interval) and at the key frame t = 0.25
    assert summary.rows["timings/bvm_ms"] == n_steps
    assert summary.rows["world/map/occupied"] == 4
    assert summary.rows["events"] == 1
    assert "world/head/camera" in summary.describe()
    # the run description (with the seed) is in the file
    text = _column(path, "run", "TextDocument:text")[0][0]
    assert '"seed": 7' in text and '"n_distance": 5' in text
    # and a default viewer layout (blueprint store) beside the recording
    from rerun.chunk import RrdReader

    assert len(RrdReader(path).blueprints()) == 1          # the same views at every map


def test_cells_colours_follow_fig_2_19_rule(tmp_path):
    """Grey from the cyclopean view, alpha 0 at 60 %, 255 at 100 %; unseen directions tinted."""
    occupancy = np.full(CFG.shape, 0.1)
    ahead = CFG.cell_index(2.0, 0.01, 0.01)                # in the camera's field of view
    behind = CFG.cell_index(2.0, math.pi - 0.1, 0.0)       # no pixel looks there
    occupancy[tuple(int(a) for a in ahead)] = 1.0
    occupancy[tuple(int(a) for a in behind)] = 0.8
    path = tmp_path / "colours.rrd"
    with RerunLogger(path, CFG, camera=CAMERA, threshold=0.6) as rec:
        drawn = rec.log_step(0.0, occupancy, cyclopean=np.full((60, 80), 200.0))
    assert drawn == 2
    colours = _column(path, "world/map/occupied", "Boxes3D:colors")[0]
    rgba = [((c >> 24) & 255, (c >> 16) & 255, (c >> 8) & 255, c & 255) for c in colours]
    assert (200, 200, 200, 255) in rgba
    assert UNSEEN_COLOUR + (128,) in rgba                 # (0.8 - 0.6) / 0.4 = 0.5 -> 128


def test_max_cells_keeps_the_most_probable(tmp_path):
    occupancy = np.full(CFG.shape, 0.7)
    occupancy[1, 3, 4] = 0.99
    path = tmp_path / "budget.rrd"
    with RerunLogger(path, CFG, max_cells=1, cells="points") as rec:
        assert rec.log_step(0.0, occupancy) == 1
    positions = _column(path, "world/map/occupied", "Points3D:positions")[0]
    expected = cell_geometry(CFG, [1], [3], [4])["centres"][0]
    np.testing.assert_allclose(positions[0], expected, rtol=1e-5)
    counts = _column(path, "map/occupied_cells", "Scalars:scalars")[0]
    assert counts == [float(CFG.n_cells)]                 # the count is of all cells above


def test_log_perception_from_a_real_perceive_step(tmp_path):
    from impep.models.perception import Measurements, PerceptionConfig, init_perception, perceive

    cfg = PerceptionConfig(bvm=BVMConfig(n_distance=2, rho_min=1.0, rho_max=2.0,
                                         d_theta_deg=30, d_phi_deg=30))
    state = init_perception(cfg)
    path = tmp_path / "perceive.rrd"
    with RerunLogger(path, cfg.bvm, map_interval_s=0.0) as rec:
        for step in range(3):
            state, maps = perceive(cfg, state, Measurements(t=0.05 * (step + 1)))
            rec.log_perception(maps, bvm_state=state.bvm)
    summary = read_recording(path)
    assert summary.n_time_points == 3
    assert {"maps/uncertainty_interest", "maps/gaze_posterior", "world/gaze",
            "world/head"} <= set(summary.entity_paths)
    assert any(p.startswith("timings/") for p in summary.entity_paths)


# ------------------------------------------------------------------------------- errors
def test_bad_input_is_rejected(tmp_path):
    with pytest.raises(ConfigError, match="threshold"):
        RerunLogger(tmp_path / "a.rrd", CFG, threshold=1.0)
    with pytest.raises(ConfigError, match="cells"):
        RerunLogger(tmp_path / "a.rrd", CFG, cells="voxels")
    with pytest.raises(ConfigError, match="cfg"):
        RerunLogger(tmp_path / "a.rrd", None)
    rec = RerunLogger(tmp_path / "a.rrd", CFG)
    with pytest.raises(ConfigError, match="occupancy must have the map's shape"):
        rec.log_step(0.0, np.zeros((2, 2, 2)))
    rec.log_step(1.0, np.zeros(CFG.shape))
    with pytest.raises(ConfigError, match="t must not decrease"):
        rec.log_step(0.5, np.zeros(CFG.shape))
    rec.close()
    rec.close()                                           # idempotent
    with pytest.raises(ImpepError, match="closed"):
        rec.log_step(2.0, np.zeros(CFG.shape))


def test_read_recording_errors(tmp_path):
    with pytest.raises(DataError, match="not found"):
        read_recording(tmp_path / "missing.rrd")
    junk = tmp_path / "junk.rrd"
    junk.write_bytes(b"this is not a rerun file" * 10)
    with pytest.raises(DataError, match="junk.rrd"):
        read_recording(junk)


# ------------------------------------------------------------------------ pure geometry
def test_alpha_rule_endpoints_and_linearity():
    np.testing.assert_allclose(alpha_from_probability([0.0, 0.6, 0.7, 0.9, 1.0]),
                               [0.0, 0.0, 0.25, 0.75, 1.0])
    np.testing.assert_allclose(alpha_from_probability([0.75], threshold=0.5), [0.5])


@given(st.floats(0, 1), st.floats(0, 1))
def test_alpha_is_monotone_and_bounded(p, q):
    a, b = alpha_from_probability([p, q])
    assert 0.0 <= a <= 1.0 and 0.0 <= b <= 1.0
    if p <= q:
        assert a <= b


@given(st.floats(-math.pi, math.pi), st.floats(-1.5, 1.5))
def test_head_rotation_points_forward_axis_and_matches_quaternion(pan, tilt):
    r = head_rotation(pan, tilt)
    _, theta, phi = cartesian_to_spherical(*(r @ [0.0, 0.0, 1.0]))
    assert math.isclose(float(phi), tilt, abs_tol=1e-9)
    assert math.isclose(math.remainder(float(theta) - pan, 2 * math.pi), 0.0, abs_tol=1e-9)
    assert abs((r @ [1.0, 0.0, 0.0])[1]) < 1e-12           # no roll: X stays horizontal
    q = yaw_pitch_quaternions(np.array([pan]), np.array([tilt]))[0]
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), r, atol=1e-12)


def test_cell_geometry_centres_sizes_and_offset():
    k, i, j = np.array([0, 4, 2]), np.array([0, 17, 35]), np.array([0, 9, 17])
    g = cell_geometry(CFG, k, i, j)
    back = CFG.cell_index(*cartesian_to_spherical(*g["centres"].T))
    np.testing.assert_array_equal(np.stack(back), np.stack([k, i, j]))
    edges = CFG.distance_edges()
    np.testing.assert_allclose(2 * g["half_sizes"][:, 2], edges[k + 1] - edges[k])
    rho, _, phi = CFG.cell_center(k, i, j)
    np.testing.assert_allclose(2 * g["half_sizes"][:, 0], rho * np.cos(phi) * CFG.d_theta)
    # the box's local +Z axis is the cell's line of sight
    axes = Rotation.from_quat(g["quaternions"]).apply([0.0, 0.0, 1.0])
    np.testing.assert_allclose(axes, g["centres"] / np.linalg.norm(g["centres"], axis=1,
                                                                    keepdims=True), atol=1e-12)
    # a map shifted by +2 azimuth cells shows its content 2 cells to the right (neck frame)
    shifted = cell_geometry(CFG, [1], [18], [9], map_offset=(2, 0))
    plain = CFG.cell_center(1, 18, 9)
    assert shifted["theta"][0] == pytest.approx(plain[1] - 2 * CFG.d_theta)


@pytest.mark.parametrize("name", [v for v in VELOCITIES if v != "stay"])
def test_velocity_arrows_point_along_the_most_probable_motion(name):
    velocity = np.full(CFG.shape + (7,), 1 / 7)
    p = np.full(7, 0.1)
    p[VELOCITIES.index(name)] = 0.4
    velocity[2, 18, 9] = p
    selected, vectors = velocity_arrows(CFG, velocity, [2, 1], [18, 18], [9, 9])
    assert selected.tolist() == [0]
    start = cell_geometry(CFG, [2], [18], [9])
    tip = start["centres"][0] + vectors[0]
    rho, theta, phi = (float(a) for a in cartesian_to_spherical(*tip))
    sign = 1 if name[0] == "+" else -1
    axis = name[1:]
    d = {"rho": rho - start["rho"][0], "theta": theta - start["theta"][0],
         "phi": phi - start["phi"][0]}
    assert sign * d[axis] > 0
    for other in set(d) - {axis}:
        assert abs(d[other]) < 1e-9


def test_velocity_arrows_skip_uniform_and_stay():
    velocity = np.full(CFG.shape + (7,), 1 / 7)
    velocity[2, 18, 9] = [0.4, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]
    velocity[1, 18, 9] = 1 / 7 + np.array([0.02, -0.02, 0, 0, 0, 0, 0])   # within tolerance
    selected, vectors = velocity_arrows(CFG, velocity, [2, 1], [18, 18], [9, 9])
    assert selected.size == 0 and vectors.shape == (0, 3)
    with pytest.raises(ConfigError, match="velocity must have shape"):
        velocity_arrows(CFG, np.zeros(CFG.shape), [0], [0], [0])


def test_direction_grey_maps_image_left_to_positive_azimuth():
    cfg = BVMConfig(n_distance=2, rho_min=1.0, rho_max=2.0, d_theta_deg=5, d_phi_deg=5)
    image = np.zeros((60, 80))
    image[:, 40:] = 255.0                   # right half of the image is white
    grey = direction_grey(cfg, CAMERA, image)
    left = cfg.theta_index(math.radians(15.0)), cfg.phi_index(0.01)
    right = cfg.theta_index(math.radians(-15.0)), cfg.phi_index(0.01)
    assert grey[left] == 0.0 and grey[right] == 255.0
    assert np.isnan(grey[cfg.theta_index(math.radians(120.0)), cfg.phi_index(0.0)])
    # colour images are averaged to grey
    colour = np.stack([image, image, image], axis=-1)
    np.testing.assert_allclose(direction_grey(cfg, CAMERA, colour), grey, equal_nan=True)
    with pytest.raises(ConfigError, match="cyclopean must have shape"):
        direction_grey(cfg, CAMERA, np.zeros((10, 10)))


def test_direction_image_orientation_and_reductions():
    grid = np.zeros(CFG.shape)
    top_left = (CFG.n_theta - 1, CFG.n_phi - 1)            # most positive azimuth, highest
    grid[3, top_left[0], top_left[1]] = 2.0
    grid[1, top_left[0], top_left[1]] = 1.0
    image = direction_image(grid)
    assert image.shape == (CFG.n_phi, CFG.n_theta)
    assert image[0, 0] == 2.0 and image.sum() == 2.0
    assert direction_image(grid, reduce="sum")[0, 0] == 3.0
    with pytest.raises(ConfigError, match="reduce"):
        direction_image(grid, reduce="median")
