"""The simulated IMPEP head: interfaces, joint dynamics, sensor streams on one clock."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from impep.hardware import interfaces
from impep.hardware.interfaces import HeadLimits
from impep.hardware.sim import AxisMove, SimulatedClock, SimulatedHead, SimulatedPanTiltHead
from impep.models.bvm import BVMConfig
from impep.models.camera import StereoCameraModel
from impep.models.errors import ConfigError, DeviceError
from impep.stimuli.vr import load_scenario, scene_from_dict
from impep.stimuli.vr.imu import GRAVITY_M_S2, ImuNoise

TINY = StereoCameraModel(width=48, height=36, focal_px=45.0, baseline_m=0.12)
SPEED = np.radians(180.0)
ACCEL = np.radians(1000.0)


@pytest.fixture(scope="module")
def scene():
    return load_scenario("two-speakers", duration_s=10.0)


def test_the_twins_implement_the_device_protocols(scene):
    sim = SimulatedHead(scene, camera=TINY)
    assert isinstance(sim.cameras, interfaces.StereoCamera)
    assert isinstance(sim.microphones, interfaces.AudioInput)
    assert isinstance(sim.imu, interfaces.IMU)
    assert isinstance(sim.head, interfaces.PanTiltHead)
    assert isinstance(sim.clock, interfaces.Clock)
    assert sim.cameras.rate_hz == 15.0 and sim.imu.rate_hz == 100.0
    assert sim.microphones.fs == 44100.0 and sim.microphones.buffer_s == pytest.approx(0.05)
    assert all(d.info.driver == "sim" for d in sim.devices)


def test_a_head_command_reaches_its_target_within_the_modelled_time():
    clock = SimulatedClock()
    head = SimulatedPanTiltHead(clock, HeadLimits(max_speed=SPEED, max_acceleration=ACCEL),
                                encoder_resolution_rad=0.0)
    target = np.radians(30.0)
    head.command(target, 0.0)
    # triangular profile: peak speed sqrt(a D) < max speed, duration 2 sqrt(D / a)
    duration = 2 * np.sqrt(target / ACCEL)
    assert head.motion_end() == pytest.approx(duration, rel=1e-12)
    clock.advance(duration * 0.99)
    early = head.state()
    assert early.moving and 0 < early.pan < target
    clock.advance(duration * 0.01 + 1e-9)
    done = head.state()
    assert not done.moving and done.pan == pytest.approx(target, abs=1e-12)
    assert done.pan_velocity == 0.0


def test_a_long_shift_cruises_at_the_maximum_speed():
    move = AxisMove.plan(0.0, 0.0, 0.0, np.radians(90.0), SPEED, ACCEL)
    ramp = SPEED / ACCEL
    assert move.duration == pytest.approx(np.radians(90.0) / SPEED + ramp)
    t = np.linspace(0, move.duration, 2001)
    v = move.velocity(t)
    assert np.max(np.abs(v)) == pytest.approx(SPEED)
    a = np.diff(v) / np.diff(t)
    assert np.max(np.abs(a)) <= ACCEL * (1 + 1e-6)
    x = move.position(t)
    # the mean speed over each step is the mean of its end speeds, except across a change of
    # phase (a kink of v): at most ACCEL * dt / 4 off there
    np.testing.assert_allclose(np.diff(x) / np.diff(t), 0.5 * (v[1:] + v[:-1]),
                               atol=ACCEL * (t[1] - t[0]) / 4)


@given(st.floats(-1.5, 1.5), st.floats(-3.0, 3.0), st.floats(-1.5, 1.5),
       st.floats(0.5, 4.0), st.floats(2.0, 20.0))
def test_any_move_is_continuous_within_limits_and_ends_at_rest_on_target(x0, v0, target, vmax,
                                                                         amax):
    move = AxisMove.plan(0.0, x0, v0, target, vmax, amax)
    t = np.linspace(0.0, move.duration + 0.1, 3001)
    x, v = move.position(t), move.velocity(t)
    assert x[0] == pytest.approx(x0, abs=1e-9) and v[0] == pytest.approx(v0, abs=1e-9)
    assert x[-1] == pytest.approx(target, abs=1e-9) and v[-1] == 0.0
    assert np.all(np.abs(v) <= max(vmax, abs(v0)) + 1e-9)
    assert np.max(np.abs(np.diff(v))) <= amax * (t[1] - t[0]) * (1 + 1e-6) + 1e-9
    assert np.max(np.abs(np.diff(x))) <= max(vmax, abs(v0)) * (t[1] - t[0]) + 1e-9


def test_commands_are_clipped_replanned_from_the_current_motion_and_stopped():
    clock = SimulatedClock()
    limits = HeadLimits(pan=(-1.0, 1.0), tilt=(-0.5, 0.5), max_speed=SPEED,
                        max_acceleration=ACCEL)
    head = SimulatedPanTiltHead(clock, limits, encoder_resolution_rad=0.0)
    head.command(5.0, -3.0)
    clock.advance(10.0)
    assert (head.state().pan, head.state().tilt) == (1.0, -0.5)
    head.command(-1.0, 0.0)
    clock.advance(0.2)
    before = head.state()
    head.command(1.0, 0.0)  # reverse while moving: decelerate first, no jump
    assert head.state().pan == before.pan and head.state().pan_velocity == before.pan_velocity
    clock.advance(0.01)
    assert head.state().pan_velocity > before.pan_velocity  # slowing its leftward motion
    head.stop()
    clock.advance(1.0)
    stopped = head.state()
    assert not stopped.moving and stopped.pan_velocity == 0.0
    with pytest.raises(ConfigError, match="speed"):
        head.command(0.0, 0.0, speed=0.0)


def test_encoders_are_quantised():
    clock = SimulatedClock()
    head = SimulatedPanTiltHead(clock, encoder_resolution_rad=np.radians(0.1))
    head.command(np.radians(12.3456), 0.0)
    clock.advance(2.0)
    assert np.degrees(head.state().pan) == pytest.approx(12.3, abs=1e-9)


def test_camera_frames_come_at_15_hz_flagged_and_blurred_while_the_head_moves(scene):
    sim = SimulatedHead(scene, camera=TINY, pixel_noise_std=0.0)
    still = sim.cameras.grab(timeout=0.0)
    assert still.t == 0.0 and not still.moving and still.index == 0
    sim.head.command(np.radians(40.0), 0.0)
    frames = [sim.cameras.grab(timeout=1.0) for _ in range(10)]
    times = np.array([f.t for f in frames])
    np.testing.assert_allclose(np.diff(times), 1 / 15, atol=1e-12)
    assert sim.now() == pytest.approx(times[-1])
    shift_end = sim.head.motion_end()
    for frame in frames:
        exposed_during_shift = frame.t - sim.cameras.exposure_s < shift_end
        assert frame.moving == exposed_during_shift
    # the frame exposed at full speed (180 deg/s: 2.8 px of image motion in 20 ms)
    fastest = max((f for f in frames if f.moving),
                  key=lambda f: abs(sim.head.velocities(f.t - 0.01)[0]))
    from impep.stimuli.vr.render import render_stereo

    exposure_mid = fastest.t - sim.cameras.exposure_s / 2
    crisp = render_stereo(sim.world, sim.pose(exposure_mid), exposure_mid, TINY).left
    detail = lambda img: np.abs(np.diff(img.astype(float), axis=1)).mean()  # noqa: E731
    vertical = lambda img: np.abs(np.diff(img.astype(float), axis=0)).mean()  # noqa: E731
    # blurred along the image rows: less horizontal detail than the same view rendered sharp
    assert detail(fastest.left) < 0.8 * detail(crisp)
    assert vertical(fastest.left) > 0.8 * vertical(crisp)


def test_an_unread_camera_keeps_only_the_newest_frame_and_timeouts_advance_the_clock(scene):
    sim = SimulatedHead(scene, camera=TINY)
    sim.advance(1.0)
    frame = sim.cameras.grab(timeout=0.0)
    assert frame.index == 15 and sim.cameras.stats.overflows == 15
    assert sim.cameras.grab(timeout=0.01) is None
    assert sim.now() == pytest.approx(1.01) and sim.cameras.stats.timeouts == 1
    nxt = sim.cameras.grab(timeout=1.0)
    assert nxt.index == 16 and sim.now() == pytest.approx(16 / 15)


def test_audio_buffers_are_contiguous_50_ms_and_join_into_one_signal(scene):
    sim = SimulatedHead(scene, camera=TINY)
    buffers = [sim.microphones.read(timeout=1.0) for _ in range(4)]
    np.testing.assert_allclose([b.t for b in buffers], [0.0, 0.05, 0.1, 0.15])
    assert sim.now() == pytest.approx(0.2)
    assert all(b.left.size == 2205 and b.left.dtype == np.float32 for b in buffers)
    from impep.stimuli.vr.sound import render_ears

    joined = np.concatenate([np.column_stack([b.left, b.right]) for b in buffers])
    whole = render_ears(sim.world, sim.head_path, 0.0, 4 * 2205, 44100.0)
    np.testing.assert_allclose(joined, whole, atol=2e-7)
    # an unread stream overflows after max_buffers, and says so
    sim.advance(2.0)
    late = sim.microphones.read(timeout=0.0)
    assert late.overflows > 0 and sim.microphones.stats.overflows > 0


def test_the_imu_reads_gravity_at_rest_and_the_pan_rate_while_turning(scene):
    sim = SimulatedHead(scene, camera=TINY, imu_noise=ImuNoise.none())
    sim.advance(0.5)
    rest = sim.imu.read(timeout=0.0)
    assert len(rest) == 51 and rest[1].t - rest[0].t == pytest.approx(0.01)
    np.testing.assert_allclose(rest[-1].accel, [0.0, GRAVITY_M_S2, 0.0], atol=1e-12)
    np.testing.assert_allclose(rest[-1].gyro, 0.0, atol=1e-12)
    sim.head.command(np.radians(60.0), np.radians(10.0))
    sim.advance(1.0)
    turning = sim.imu.read(timeout=0.0)
    t = np.array([s.t for s in turning])
    gyro = np.array([s.gyro for s in turning])
    pan_rate = sim.head.velocities(t)[0]
    tilt_rate = sim.head.velocities(t)[1]
    # pan about the vertical: the head-frame rate of turn is R^T (pan' e_y) + tilt about -X
    assert np.max(np.abs(gyro[:, 1])) > np.radians(100.0)
    np.testing.assert_allclose(gyro[:, 0], -tilt_rate, atol=1e-9)
    np.testing.assert_allclose(gyro[:, 1], pan_rate * np.cos(sim.head.angles(t)[1]), atol=1e-9)
    # the integrated pan rate is the pan angle turned
    assert np.trapezoid(pan_rate, t) == pytest.approx(np.radians(60.0), abs=0.02)


def test_next_event_steps_through_the_sensor_clocks_in_order(scene):
    sim = SimulatedHead(scene, camera=TINY)
    sim.cameras.grab(timeout=0.0)
    sim.imu.read(timeout=0.0)
    events = []
    while sim.now() < 0.1:
        t, kind = sim.next_event()
        events.append((round(t, 6), kind))
        {"camera": lambda: sim.cameras.grab(0.0), "audio": lambda: sim.microphones.read(0.0),
         "imu": lambda: sim.imu.read(0.0)}[kind]()
    assert events[0] == (0.01, "imu")
    assert (0.05, "audio") in events and (round(1 / 15, 6), "camera") in events
    assert [t for t, _ in events] == sorted(t for t, _ in events)


def test_the_simulation_is_deterministic_for_a_seed(scene):
    def run(seed):
        sim = SimulatedHead(scene, camera=TINY, seed=seed)
        sim.head.command(0.3, 0.1)
        sim.advance(0.3)
        return sim.cameras.grab(0.0).left, np.array([s.gyro for s in sim.imu.read(0.0)])

    (a_img, a_gyro), (b_img, b_gyro), (c_img, _) = run(4), run(4), run(5)
    np.testing.assert_array_equal(a_img, b_img)
    np.testing.assert_array_equal(a_gyro, b_gyro)
    assert not np.array_equal(a_img, c_img)


def test_closed_devices_refuse_to_read():
    sim = SimulatedHead(scene_from_dict({}), camera=TINY)
    with sim:
        sim.cameras.grab(0.0)
    with pytest.raises(DeviceError, match="closed"):
        sim.imu.read(0.0)
    with pytest.raises(DeviceError, match="closed"):
        sim.head.command(0.1, 0.0)


def test_ground_truth_occupancy_follows_the_head_frame(scene):
    cfg = BVMConfig(n_distance=10, rho_min=1.0, rho_max=2.5, d_theta_deg=2, d_phi_deg=2)
    sim = SimulatedHead(scene, camera=TINY)
    neck = sim.ground_truth_occupancy(cfg, frame="neck", objects=["speaker-left"],
                                      include_room=False)
    sim.head.command(np.radians(22.0), 0.0)
    sim.advance(1.0)
    head = sim.ground_truth_occupancy(cfg, objects=["speaker-left"], include_room=False)
    np.testing.assert_array_equal(np.roll(neck, -11, axis=1), head)
    _, i, _ = np.nonzero(head)
    centre = cfg.theta_edges()[:-1][i] + cfg.d_theta / 2
    assert abs(np.degrees(np.median(centre))) < 3.0  # the speaker is now straight ahead
