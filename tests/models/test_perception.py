"""Tests of the pure perception pipeline (models.perception; thesis Figs 4.2, 4.5, 5.6)."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from impep.models.bvm import BVMConfig, occupancy
from impep.models.camera import StereoCameraModel
from impep.models.errors import ConfigError
from impep.models.hierarchy import HierarchyParams, ior_active_distance, ior_distance, ior_map
from impep.models.perception import (
    HEAD_AXES_IMU,
    Measurements,
    PerceptionConfig,
    StereoParams,
    init_perception,
    neck_cell,
    perceive,
)
from impep.models.sensors.vestibular import synthetic_rotation_imu

GRID = BVMConfig(n_distance=6, rho_min=1.0, rho_max=4.0, d_theta_deg=5.0, d_phi_deg=5.0,
                 epsilon=0.002)
CAMERA = StereoCameraModel(width=160, height=120, focal_px=300.0)


def config(**changes) -> PerceptionConfig:
    base = PerceptionConfig(bvm=GRID, camera=CAMERA, stereo=StereoParams(num_disparities=32),
                            use_audition=False, egomotion="encoders", fixation_s=0.3)
    return dataclasses.replace(base, **changes)


def head(pan=0.0, tilt=0.0, moving=False, t=0.0):
    return SimpleNamespace(t=t, pan=pan, tilt=tilt, moving=moving)


def plane_frame(t, disparity=24, moving=False, seed=0):
    """A textured frontoparallel plane at Z = f b / d (left pixel u = right pixel u - d)."""
    rng = np.random.default_rng(seed)
    texture = (rng.random((CAMERA.height, CAMERA.width + disparity)) * 255).astype(np.uint8)
    left = texture[:, :CAMERA.width]
    right = texture[:, disparity:disparity + CAMERA.width]
    return SimpleNamespace(t=t, left=left, right=right, moving=moving, index=0)


def run(cfg, items):
    state = init_perception(cfg)
    out = []
    for m in items:
        state, maps = perceive(cfg, state, m)
        out.append(maps)
    return state, out


# --------------------------------------------------------------------------- validation
@pytest.mark.parametrize("changes, word", [
    ({"egomotion": "magic"}, "egomotion"),
    ({"saliency": ("auditory", "colour")}, "saliency"),
    ({"imu_to_sensor": ((1, 0, 0), (0, 1, 0), (0, 0, 2))}, "imu_to_sensor"),
    ({"pan_range_deg": (10.0, -10.0)}, "pan_range_deg"),
    ({"fixation_s": -1.0}, "fixation_s"),
    ({"stereo": StereoParams(num_disparities=160)}, "num_disparities"),
])
def test_bad_configuration_names_the_field(changes, word):
    with pytest.raises(ConfigError, match=word):
        config(**changes)


def test_time_must_advance():
    cfg = config()
    state, _ = perceive(cfg, init_perception(cfg), Measurements(t=0.1))
    with pytest.raises(ConfigError, match="increase"):
        perceive(cfg, state, Measurements(t=0.1))


def test_frame_of_the_wrong_size_is_rejected():
    cfg = config()
    frame = SimpleNamespace(t=0.0, left=np.zeros((10, 10), np.uint8),
                            right=np.zeros((10, 10), np.uint8), moving=False)
    with pytest.raises(ConfigError, match="camera model"):
        perceive(cfg, init_perception(cfg), Measurements(t=0.05, frames=[frame]))


# ------------------------------------------------------------------------------- vision
def test_a_plane_is_mapped_at_its_distance_and_the_space_in_front_cleared():
    cfg = config(fixation_s=5.0)
    depth = CAMERA.focal_px * CAMERA.baseline_m / 24           # 1.5 m
    _, maps = run(cfg, [Measurements(t=0.05 * (n + 1), frames=[plane_frame(0.05 * n)],
                                     head=head()) for n in range(4)])
    p = np.asarray(maps[-1].occupancy)
    k, i, j = (int(v) for v in GRID.cell_index(depth, 0.01, 0.01))
    assert maps[-1].vision_used and not maps[-1].vision_suppressed
    assert p[k, i, j] > 0.9
    assert np.all(p[:k, i, j] < 0.2)                             # seen through: empty
    assert abs(float(p[k, i + 30, j]) - 0.5) < 0.05               # behind the head: unknown


def test_saccadic_suppression_keeps_vision_out_of_the_map():
    cfg = config(fixation_s=5.0)
    blurred = [Measurements(t=0.05, frames=[plane_frame(0.0, moving=True)], head=head())]
    moving_head = [Measurements(t=0.05, frames=[plane_frame(0.0)], head=head(moving=True))]
    nothing = [Measurements(t=0.05, head=head())]
    reference = np.asarray(run(cfg, nothing)[1][0].occupancy)
    for items in (blurred, moving_head):
        maps = run(cfg, items)[1][0]
        assert maps.vision_suppressed and not maps.vision_used
        np.testing.assert_array_equal(np.asarray(maps.occupancy), reference)


# --------------------------------------------------------------------------- egomotion
def test_encoder_egomotion_shifts_the_map_content_against_the_rotation():
    cfg = config(fixation_s=5.0)
    seen = [Measurements(t=0.05 * (n + 1), frames=[plane_frame(0.05 * n)], head=head())
            for n in range(3)]
    turned = seen + [Measurements(t=0.2, head=head(pan=math.radians(20.0)))]
    _, maps = run(cfg, turned)
    before, after = np.asarray(maps[2].occupancy), np.asarray(maps[3].occupancy)
    assert maps[3].shift == (-4, 0) and maps[3].map_offset == (-4, 0)
    # a world-fixed object now lies 20 degrees to the right in the head's frame
    k, i, j = (int(v) for v in GRID.cell_index(1.5, 0.01, 0.01))
    assert after[k, i - 4, j] > 0.5 > after[k, i + 4, j] - 0.4
    assert before[k, i, j] > 0.9
    assert neck_cell(GRID, (k, i - 4, j), maps[3].map_offset) == (k, i, j)


def test_vestibular_egomotion_follows_a_yaw_rotation():
    yaw = np.radians(np.linspace(0.0, 30.0, 101))
    ypr = np.stack([yaw, np.zeros_like(yaw), np.zeros_like(yaw)], axis=1)
    gyro, accel, _ = synthetic_rotation_imu(ypr, 100.0)
    samples = [SimpleNamespace(t=n / 100.0, gyro=g, accel=a)
               for n, (g, a) in enumerate(zip(gyro, accel, strict=True))]
    cfg = config(egomotion="vestibular")
    steps = [Measurements(t=0.05 * (n + 1) + 1e-6, imu=samples[5 * n + (n > 0):5 * n + 6])
             for n in range(20)]
    _, maps = run(cfg, steps)
    assert math.degrees(maps[-1].head_direction[0]) == pytest.approx(30.0, abs=0.5)
    assert maps[-1].map_offset == (-6, 0)                            # 30 deg / 5 deg cells
    assert sum(m.n_imu for m in maps) == 101


def test_imu_in_head_axes_needs_its_mounting_rotation():
    yaw = np.radians(np.linspace(0.0, 20.0, 41))
    gyro, accel, _ = synthetic_rotation_imu(np.stack([yaw, 0 * yaw, 0 * yaw], 1), 100.0)
    # the same motion as an IMU with the head's axes (X left, Y up, Z forward) reports it
    to_head = np.asarray(HEAD_AXES_IMU).T
    samples = [SimpleNamespace(t=n / 100.0, gyro=to_head @ g, accel=to_head @ a)
               for n, (g, a) in enumerate(zip(gyro, accel, strict=True))]
    cfg = config(egomotion="vestibular", imu_to_sensor=HEAD_AXES_IMU)
    _, maps = run(cfg, [Measurements(t=0.5, imu=samples)])
    assert math.degrees(maps[0].head_direction[0]) == pytest.approx(20.0, abs=0.5)


def test_without_imu_samples_the_encoders_are_used_and_noted():
    cfg = config(egomotion="vestibular")
    _, maps = run(cfg, [Measurements(t=0.05, head=head(pan=math.radians(10.0)))])
    assert maps[0].map_offset == (-2, 0)
    assert any("encoders" in note for note in maps[0].notes)


# ------------------------------------------------------------------- fixation and gaze
def test_a_decision_waits_for_the_fixation_and_a_shift_for_the_head():
    cfg = config(hierarchy=HierarchyParams.preset("ior-only"))
    # the start of the run (t = 0.05) is the first fixation; no decision before 0.3 s of it
    state, maps = run(cfg, [Measurements(t=0.05 * (n + 1), head=head()) for n in range(6)])
    assert not any(m.decision for m in maps) and all(m.command is None for m in maps)
    state, first = perceive(cfg, state, Measurements(t=0.35, head=head()))
    assert first.decision and first.command is not None and first.phase == "shifting"
    # while the head reports motion no decision is taken, and vision is suppressed
    state, moving = perceive(cfg, state, Measurements(t=0.40, head=head(moving=True),
                                                      frames=[plane_frame(0.35)]))
    assert not moving.decision and moving.vision_suppressed
    state, rest = perceive(cfg, state, Measurements(t=0.45, head=head(*first.command)))
    assert rest.phase == "fixating" and not rest.decision
    # inhibition of return is centred on the new fixation (carried along by the shift)
    assert float(np.asarray(rest.R)[state.fixation_cell]) == 1.0
    np.testing.assert_array_equal(np.asarray(rest.R), ior_map(GRID, state.fixation_cell))
    # the next decision comes 0.3 s later and goes far from the inhibited fixation
    fixated = state.fixation_cell
    for t in (0.5, 0.55, 0.6, 0.65, 0.7):
        state, maps = perceive(cfg, state, Measurements(t=t, head=head(*first.command)))
        assert not maps.decision
    state, second = perceive(cfg, state, Measurements(t=0.75, head=head(*first.command)))
    assert second.decision and second.command is not None and second.dominant == "ior"
    # outside the inhibited neighbourhood: the IoR is active within 19.93 deg of the fixation
    away = float(ior_distance(GRID, fixated)[tuple(second.gaze_cell)])
    assert away >= ior_active_distance(), (away, second.gaze_cell, fixated)


def test_gaze_stays_within_reach_and_flat_posteriors_keep_the_heading():
    cfg = config(pan_range_deg=(-20.0, 20.0), tilt_range_deg=(-10.0, 10.0),
                 hierarchy=HierarchyParams().only("exploration"))
    _, maps = run(cfg, [Measurements(t=0.05, head=head())])
    m = maps[0]
    lp = np.asarray(m.log_posterior)
    _, theta, phi = GRID.cell_centers()
    outside = (np.abs(theta) > math.radians(20.0)) | (np.abs(phi) > math.radians(10.0))
    assert np.all(np.isneginf(lp[outside])) and np.all(np.isfinite(lp[~outside]))
    # an unknown map gives U = 0 everywhere: every cell ties, the nearest to the heading wins
    assert abs(m.gaze_angles[0]) <= GRID.d_theta and abs(m.gaze_angles[1]) <= GRID.d_phi


@settings(max_examples=20)
@given(st.floats(-60.0, 60.0), st.floats(-30.0, 30.0))
def test_gaze_commands_are_the_gaze_cell_direction_in_the_neck_frame(pan_deg, tilt_deg):
    cfg = config(hierarchy=HierarchyParams.preset("ior-only"), fixation_s=0.0)
    pan, tilt = math.radians(pan_deg), math.radians(tilt_deg)
    _, maps = run(cfg, [Measurements(t=0.05, head=head(pan, tilt))])
    m = maps[0]
    assert m.command is not None
    offset = m.map_offset
    assert m.gaze_neck[0] == pytest.approx(m.gaze_angles[0] - offset[0] * GRID.d_theta)
    assert m.command[0] == pytest.approx(np.clip(m.gaze_neck[0], -math.pi / 2, math.pi / 2))
    assert math.radians(-45.0) - 1e-9 <= m.command[1] <= math.radians(45.0) + 1e-9


def test_hierarchy_parameters_can_change_between_steps():
    cfg = config(fixation_s=0.0)
    steps = [Measurements(t=0.05 * (n + 1), frames=[plane_frame(0.05 * n)], head=head())
             for n in range(3)]
    state, _ = run(cfg, steps[:2])
    explore = dataclasses.replace(cfg, hierarchy=HierarchyParams.preset("exploration-only"))
    inhibit = dataclasses.replace(cfg, hierarchy=HierarchyParams.preset("ior-only"))
    _, a = perceive(explore, state, steps[2])
    _, b = perceive(inhibit, state, steps[2])
    assert a.dominant == "exploration" and b.dominant == "ior"
    assert not np.array_equal(np.asarray(a.log_posterior), np.asarray(b.log_posterior))


# ------------------------------------------------------------------------------ replay
def test_replaying_the_same_measurements_gives_the_same_gazes_and_maps():
    cfg = config(egomotion="vestibular", fixation_s=0.1)
    yaw = np.radians(np.linspace(0.0, 10.0, 41))
    gyro, accel, _ = synthetic_rotation_imu(np.stack([yaw, 0 * yaw, 0 * yaw], 1), 100.0,
                                            sigma_gyro=0.01, rng=3)
    samples = [SimpleNamespace(t=n / 100.0, gyro=g, accel=a)
               for n, (g, a) in enumerate(zip(gyro, accel, strict=True))]
    steps = [Measurements(t=0.05 * (n + 1) + 1e-6, frames=[plane_frame(0.05 * n, seed=n)],
                          imu=samples[5 * n + (n > 0):5 * n + 6], head=head())
             for n in range(8)]
    first_state, first = run(cfg, steps)
    second_state, second = run(cfg, steps)
    assert [m.gaze_cell for m in first] == [m.gaze_cell for m in second]
    assert [m.command for m in first] == [m.command for m in second]
    np.testing.assert_array_equal(np.asarray(occupancy(first_state.bvm)),
                                  np.asarray(occupancy(second_state.bvm)))
    assert all(set(m.timings) >= {"bvm", "total"} for m in first)


def test_the_fused_gaze_kernel_is_eq_5_5_of_the_hierarchy_module():
    from impep.models.hierarchy import dominant_level, gaze_log_posterior

    cfg = config(fixation_s=0.0, hierarchy=HierarchyParams())
    steps = [Measurements(t=0.05 * (n + 1), frames=[plane_frame(0.05 * n)], head=head())
             for n in range(3)]
    _, maps = run(cfg, steps)
    for m in maps:
        reference = np.asarray(gaze_log_posterior(cfg.hierarchy, m.U, m.Q, m.R))
        ours = np.asarray(m.log_posterior)
        reachable = np.isfinite(ours)
        np.testing.assert_allclose(ours[reachable], reference[reachable], rtol=1e-6,
                                   atol=1e-6)
        assert m.gaze_value == pytest.approx(float(reference[m.gaze_cell]), abs=1e-5)
        assert m.gaze_value >= ours[reachable].max() - 1e-4
        if m.decision:
            assert m.dominant == dominant_level(cfg.hierarchy, m.U, m.Q, m.R, m.gaze_cell)


def test_the_perception_state_is_a_pytree_with_static_config_and_phase():
    """flax/numpyro style: tree_map rebuilds an equal state; static fields are structure."""
    import jax

    from impep.models.perception import PERCEPTION_STATE_STATIC

    cfg = config(fixation_s=5.0)
    state, _ = run(cfg, [Measurements(t=0.05, frames=[plane_frame(0.0)], head=head())])
    leaves, tree = jax.tree_util.tree_flatten(state)
    assert any(leaf is state.bvm.occupied_planes for leaf in leaves)
    assert any(leaf is state.key for leaf in leaves)
    again = jax.tree_util.tree_unflatten(tree, leaves)
    assert type(again) is type(state) and again.step == state.step == 1
    assert np.array_equal(np.asarray(again.bvm.occupied_planes),
                          np.asarray(state.bvm.occupied_planes))
    # doubling every float leaf doubles the map and leaves the static fields alone
    doubled = jax.tree_util.tree_map(
        lambda x: x * 2 if isinstance(x, jax.Array) and jax.numpy.issubdtype(
            x.dtype, jax.numpy.floating) else x, state)
    assert np.allclose(np.asarray(doubled.bvm.occupied_planes),
                       2 * np.asarray(state.bvm.occupied_planes))
    assert doubled.phase == state.phase and doubled.binaural_config is state.binaural_config
    assert set(PERCEPTION_STATE_STATIC) == {"binaural_config", "phase"}
    shifting = state.replace(phase="shifting")
    assert jax.tree_util.tree_structure(shifting) != tree  # a static field is structure
    # the state goes through a jitted function whole
    step_plus_one = jax.jit(lambda s: s.replace(step=s.step + 1))(state)
    assert int(step_plus_one.step) == 2
