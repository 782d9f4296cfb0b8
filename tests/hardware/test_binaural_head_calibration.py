"""Head-based binaural calibration (Fig. 4.11) on the simulated head in a virtual room."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from impep.hardware.binaural_calibration import measurement_vectors
from impep.hardware.binaural_head_calibration import (
    head_angles_for_direction,
    head_calibration,
    operator_station,
    simulated_station,
    source_direction,
)
from impep.hardware.interfaces import HeadLimits
from impep.hardware.sim import SimulatedHead
from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError
from impep.models.frontends.binaural import BinauralConfig
from impep.models.sensors.audition import BinauralCalibration
from impep.stimuli.vr.pose import HeadPose, head_rotation
from impep.stimuli.vr.scene import Acoustics, NoiseSignal, Room, Scene, SoundSource
from impep.stimuli.vr.sound import render_ears

FS = 16000.0
GRID = BVMConfig(n_distance=2, rho_min=0.5, rho_max=2.5, d_theta_deg=45, d_phi_deg=30,
                 phi_range_deg=(-15, 15), log_unit=0.1)


@given(st.floats(-math.pi / 2, math.pi / 2), st.floats(-1.4, 1.4))
def test_head_angles_put_the_loudspeaker_at_the_direction(theta, phi):
    pan, tilt = head_angles_for_direction(theta, phi)
    got_theta, got_phi = source_direction(pan, tilt)
    assert got_phi == pytest.approx(phi, abs=1e-9)
    if abs(math.cos(phi)) > 1e-6:
        assert got_theta == pytest.approx(theta, abs=1e-7)
    # the same geometry as the virtual room's head (world-from-head = R_y(pan) R_x(-tilt))
    seen = head_rotation(pan, tilt).T @ np.array([0.0, 0.0, 1.0])
    expected = [math.cos(phi) * math.sin(theta), math.sin(phi), math.cos(phi) * math.cos(theta)]
    np.testing.assert_allclose(seen, expected, atol=1e-9)


def test_direction_limits():
    with pytest.raises(ConfigError, match="theta must be <="):
        head_angles_for_direction(2.0, 0.0)


@pytest.fixture(scope="module")
def calibration():
    calls = []
    station = simulated_station(audio_fs=FS, seed=3)

    def recording_station(k, rho):
        calls.append((k, rho))
        return station(k, rho)

    cal = head_calibration(recording_station, GRID, record_s=0.35, n_channels=6)
    return cal, calls


@pytest.mark.slow
def test_procedure_of_fig_4_11_on_the_simulated_head(calibration, tmp_path):
    cal, calls = calibration
    # one loudspeaker placement per distance cell, at the cells' centre distances
    centres = [float(GRID.cell_center(k, 0, 0)[0]) for k in range(GRID.n_distance)]
    assert calls == [(k, pytest.approx(c)) for k, c in enumerate(centres)]
    assert cal.meta["distances_m"] == pytest.approx(centres)
    assert cal.meta["distance_informative"] is True and cal.meta["unreachable_cells"] == []
    assert cal.meta["cells_measured"] == 4  # front-left quadrant: 22.5 and 67.5 deg, 2 distances
    assert cal.symmetric and (cal.n_measurements > 0).all()  # the reduction fills every cell
    tau = cal.mean_source[..., 0, 0]  # (distance, azimuth), one elevation
    theta = np.degrees(GRID.cell_center(0, np.arange(GRID.shape[1]), 0)[1])
    left = (theta > 0) & (theta < 90)
    assert (tau[:, left] > 0).all()  # a source on the left leads at the left ear
    order = np.argsort(theta[left])
    assert np.all(np.diff(tau[:, left][:, order], axis=1) > 100e-6)  # grows toward the side
    np.testing.assert_allclose(tau[:, ::-1], -tau)  # left-right antisymmetry (mirrored)
    path = cal.save(tmp_path / "head.npz")
    loaded = BinauralCalibration.load(path)
    np.testing.assert_array_equal(loaded.mean_source, cal.mean_source)
    assert loaded.meta["distances_m"] == pytest.approx(centres)


@pytest.mark.slow
def test_turning_the_head_equals_moving_the_loudspeaker(calibration):
    """The cues learned by turning the head are those of a source placed in the cell."""
    cal, _ = calibration
    config = BinauralConfig(fs=FS, n_channels=6)
    k, i = 0, 5  # 0.77 m, azimuth 67.5 deg
    rho, theta, phi = (float(v) for v in GRID.cell_center(k, i, 0))
    head = (0.0, 1.45, 0.0)
    where = np.array(head) + rho * np.array([math.cos(phi) * math.sin(theta), math.sin(phi),
                                             math.cos(phi) * math.cos(theta)])
    scene = Scene(sources=[SoundSource(name="speaker", signal=NoiseSignal(colour="white",
                                                                          seed=11),
                                       position=tuple(where), level_db_spl=70.0)])
    ears = render_ears(scene, HeadPose(position=head), 0.0, int(0.35 * FS), FS)
    z = measurement_vectors(config, ears[:, 0], ears[:, 1])
    assert np.median(z[:, 0]) == pytest.approx(cal.mean_source[k, i, 0, 0], abs=30e-6)


@pytest.mark.slow
def test_unreachable_cells_are_reported():
    grid = BVMConfig(n_distance=1, rho_min=0.8, rho_max=1.6, d_theta_deg=90, d_phi_deg=30,
                     phi_range_deg=(-30, 30), log_unit=0.1)
    tight = HeadLimits(tilt=(-0.1, 0.3))
    with pytest.raises(ConfigError, match="no calibration cell was reachable"):
        head_calibration(simulated_station(audio_fs=FS, limits=tight), grid, record_s=0.3,
                         n_channels=4)
    cal = head_calibration(simulated_station(audio_fs=FS, limits=HeadLimits(tilt=(-0.5, 0.3))),
                           grid, record_s=0.3, n_channels=4)
    # elevation +15 deg needs the head tilted down by 20 deg (reachable), -15 deg up by 20 (not)
    assert cal.meta["unreachable_cells"] == [[0, 2, 0]]
    assert cal.meta["cells_measured"] == 1


def test_operator_station_prompts_for_each_distance():
    rig = SimulatedHead(Scene(acoustics=Acoustics(ambient_noise_db_spl=None)), audio_fs=FS)
    rig.open()
    rig.head.command(0.3, 0.1)
    prompts = []
    station = operator_station(rig.head, rig.microphones, prompt=prompts.append)
    head, microphones = station(1, 1.234)
    assert (head, microphones) == (rig.head, rig.microphones)
    assert "1.234 m" in prompts[0] and "distance cell 1" in prompts[0]
    state = rig.head.state()
    assert abs(state.pan) < 1e-3 and abs(state.tilt) < 1e-3 and not state.moving


def test_loudspeaker_outside_the_room():
    small = Scene(room=Room(min_corner=(-1.0, 0.0, -1.0), max_corner=(1.0, 2.5, 1.0)))
    with pytest.raises(ConfigError, match="outside the room"):
        simulated_station(small)(0, 2.0)


def test_config_and_options_are_exclusive():
    with pytest.raises(ConfigError, match="either config or options"):
        head_calibration(simulated_station(), GRID, config=BinauralConfig(fs=FS), n_channels=4)
