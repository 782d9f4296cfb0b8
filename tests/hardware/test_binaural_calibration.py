"""Tests of the binaural calibration (thesis sec. 4.2.3, eqs 4.9a-d, Fig. 4.11)."""

from __future__ import annotations

import numpy as np
import pytest

from impep.hardware.binaural_calibration import (
    calibration_cells,
    cell_positions,
    collect_measurements,
    fit_calibration,
    measurement_vectors,
    processor_config,
    virtual_calibration,
)
from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError, DataError
from impep.models.frontends.binaural import BinauralConfig
from impep.models.sensors.audition import BinauralCalibration
from impep.stimuli.spatial import HRIRSet, woodworth_itd

FS = 16000
GRID = BVMConfig(n_distance=2, rho_min=0.5, rho_max=3.0, d_theta_deg=30, d_phi_deg=30,
                 phi_range_deg=(-15, 15), log_unit=0.1)


@pytest.fixture(scope="module")
def head():
    directions = np.radians([[t, p] for t in range(-180, 180, 10) for p in (-20, 0, 20)])
    return HRIRSet.spherical_head(FS, directions, n_taps=128)


@pytest.fixture(scope="module")
def calibration(head):
    return virtual_calibration(head, GRID, duration_s=0.3, per_cell=2, rng=1, n_channels=8)


def test_calibration_cells_cover_the_grid_or_the_front_left_quadrant():
    cells, centres = calibration_cells(GRID)
    assert len(cells) == GRID.n_cells
    np.testing.assert_array_equal(GRID.cell_index(*centres.T), cells.T)
    cells, centres = calibration_cells(GRID, symmetric=True)
    assert np.all((centres[:, 1] >= 0) & (centres[:, 1] <= np.pi / 2))
    assert len(cells) == 2 * 3  # two distances x azimuth centres 15, 45, 75 deg
    one, _ = calibration_cells(GRID, distance_informative=False)
    assert np.all(one[:, 0] == 0) and len(one) == GRID.n_cells // GRID.n_distance


def test_cell_positions_are_inside_their_cells_and_seeded():
    cells, _ = calibration_cells(GRID)
    places = cell_positions(GRID, cells, 5, rng=3)
    inside = np.array(GRID.cell_index(*places.T)).T
    np.testing.assert_array_equal(inside, np.repeat(cells, 5, axis=0))
    np.testing.assert_array_equal(places, cell_positions(GRID, cells, 5, rng=3))
    assert np.ptp(places[:5, 1]) > 0  # spread inside a cell, not its centre


def test_measurement_vectors_of_a_delayed_noise():
    config = BinauralConfig(fs=FS, n_channels=8)
    x = np.random.default_rng(0).standard_normal(FS // 2) * 0.1
    z = measurement_vectors(config, x[4:], x[:-4], settle_s=0.15)
    assert z.shape == (8, 9)  # buffers ending at 0.15, 0.20 .. 0.45 s and the last, partial one
    np.testing.assert_allclose(z[:, 0], 4 / FS, atol=0.2 / FS)
    np.testing.assert_allclose(z[:, 1:], 0.0, atol=0.1)


def test_virtual_calibration_learns_lateral_cues(calibration, head):
    assert calibration.calibrated.all()
    assert calibration.n_channels == 8
    meta = calibration.meta
    assert meta["distance_informative"] is False and meta["seed"] == 1
    assert meta["processor"]["n_channels"] == 8 and meta["processor_fs_hz"] == FS
    k, i, j = (int(c) for c in GRID.cell_index(1.0, np.radians(45.0), 0.0))
    right = tuple(int(c) for c in GRID.cell_index(1.0, np.radians(-45.0), 0.0))
    back = tuple(int(c) for c in GRID.cell_index(1.0, np.radians(135.0), 0.0))
    # two random positions per cell: their mean ITD lies between the cell edges' (30-60 deg),
    # whatever positions are drawn, so only its sign and size are checked here
    assert calibration.mean_source[k, i, j, 0] > 2e-4, calibration.mean_source[k, i, j, 0]
    assert calibration.mean_source[right][0] < -2e-4, calibration.mean_source[right][0]
    # one HRIR distance: every distance cell has the same statistics
    np.testing.assert_array_equal(calibration.mean_source[0], calibration.mean_source[1])
    # the symmetries, at the cell centres (the thesis's loudspeaker placement): the cues then
    # differ between cells by the noise only -- over seeds 1-4, by at most 0.1 % in ITD and
    # 0.4 % in ILD (0.1 dB), so a 2 % tolerance holds whatever the noise and still fails on a
    # half-sample (30 us of 550 us) asymmetry
    centre = virtual_calibration(head, GRID, duration_s=0.3, positions="centre", per_cell=1,
                                 rng=1, n_channels=8).mean_source
    left_tau, high_ild = centre[k, i, j, 0], centre[k, i, j, -1]
    assert centre[right][0] == pytest.approx(-left_tau, rel=0.02), (left_tau, centre[right])
    assert centre[right][-1] == pytest.approx(-high_ild, rel=0.02), (high_ild, centre[right])
    # low-frequency ITD of a spherical head: between Woodworth's value and 1.5 times it
    # (1.45 times it at the centre, 45 deg)
    woodworth = float(woodworth_itd(np.radians(45.0)))
    assert woodworth * 0.9 < left_tau < woodworth * 1.6, (left_tau, woodworth)
    assert high_ild > 3.0, high_ild  # the left ear is louder at high frequencies
    # front-back symmetry of a spherical head
    assert centre[back][0] == pytest.approx(left_tau, rel=0.02), (left_tau, centre[back])


def test_sofa_round_trip_and_processor_at_another_rate(tmp_path, head, calibration):
    path = head.to_sofa(tmp_path / "head.sofa")
    again = HRIRSet.from_sofa(path)
    np.testing.assert_allclose(again.left, head.left, atol=1e-6)
    saved = calibration.save(tmp_path / "cal.npz")
    loaded = BinauralCalibration.load(saved)
    config = processor_config(loaded, 22050.0)
    assert config.fs == 22050.0
    np.testing.assert_allclose(config.frequencies, loaded.frequencies_hz)
    assert config.c0 == 0.98 and config.n_channels == 8
    with pytest.raises(ConfigError, match="highest"):
        processor_config(loaded, 8000.0)


def test_processor_config_needs_the_processor_record(calibration):
    bare = BinauralCalibration(
        grid=calibration.grid, frequencies_hz=calibration.frequencies_hz,
        mean_source=calibration.mean_source, sd_source=calibration.sd_source,
        mean_background=calibration.mean_background, sd_background=calibration.sd_background,
        n_measurements=calibration.n_measurements)
    with pytest.raises(DataError, match="processor"):
        processor_config(bare, FS)


def test_symmetric_calibration_mirrors_the_front_left_quadrant(head):
    grid = BVMConfig(n_distance=1, rho_min=0.5, rho_max=2.0, d_theta_deg=30, d_phi_deg=30,
                     phi_range_deg=(-15, 15), log_unit=0.1)
    cal = virtual_calibration(head, grid, duration_s=0.3, per_cell=1, rng=2, n_channels=4,
                              symmetric=True)
    assert cal.symmetric and cal.calibrated.all()
    front_left = tuple(int(c) for c in grid.cell_index(1.0, np.radians(45.0), 0.0))
    mirror = tuple(int(c) for c in grid.cell_index(1.0, np.radians(-45.0), 0.0))
    np.testing.assert_allclose(cal.mean_source[mirror], -cal.mean_source[front_left])


def test_collect_measurements_with_any_renderer():
    config = BinauralConfig(fs=FS, n_channels=4)
    grid = BVMConfig(n_distance=1, rho_min=0.5, rho_max=2.0, d_theta_deg=90, d_phi_deg=30,
                     phi_range_deg=(-15, 15), log_unit=0.1)
    rng = np.random.default_rng(4)
    calls = []

    def render(rho, theta, phi):  # an ITD proportional to sin(theta), no ILD
        calls.append(theta)
        x = rng.standard_normal(FS // 3) * 0.1
        shift = int(round(6 * np.sin(theta)))
        return np.roll(x, -shift) if shift > 0 else x, np.roll(x, shift) if shift < 0 else x

    measured = collect_measurements(config, grid, render, positions="centre", per_cell=2)
    assert len(calls) == 2 * grid.n_cells and len(measured) > 0
    cal = fit_calibration(measured, grid)
    assert cal.meta["processor"]["n_channels"] == 4
    left = tuple(int(c) for c in grid.cell_index(1.0, np.radians(45.0), 0.0))
    assert cal.mean_source[left][0] == pytest.approx(4 / FS, abs=0.3 / FS)
    with pytest.raises(ConfigError, match="positions"):
        collect_measurements(config, grid, render, positions="random")


def test_silent_calibration_is_an_error():
    config = BinauralConfig(fs=FS, n_channels=4)
    grid = BVMConfig(n_distance=1, rho_min=0.5, rho_max=2.0, d_theta_deg=180, d_phi_deg=30,
                     phi_range_deg=(-15, 15), log_unit=0.1)
    with pytest.raises(DataError, match="no binaural cue"):
        collect_measurements(config, grid, lambda r, t, p: (np.zeros(FS // 3),
                                                            np.zeros(FS // 3)))


def test_resampled_hrirs(head):
    grid = BVMConfig(n_distance=1, rho_min=0.5, rho_max=2.0, d_theta_deg=60, d_phi_deg=30,
                     phi_range_deg=(-15, 15), log_unit=0.1)
    cal = virtual_calibration(head, grid, duration_s=0.3, per_cell=1, n_channels=4,
                              fs=22050.0)
    assert cal.meta["processor_fs_hz"] == 22050.0 and cal.meta["hrir_fs_hz"] == 22050.0
    k, i, j = (int(c) for c in grid.cell_index(1.0, np.radians(30.0), 0.0))
    assert cal.mean_source[k, i, j, 0] > 1e-4
