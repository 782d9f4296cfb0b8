"""Binaural sensor model: Fig. 2.12, calibration eqs 4.9a-d, Figs 2.16-2.17."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.stats import norm

from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError, DataError
from impep.models.sensors.audition import (
    CALIBRATION_VERSION,
    BinauralCalibration,
    binaural_loglik,
    sound_source_map,
    spherical_head_calibration,
    spherical_head_cues,
)

GRID = BVMConfig(n_distance=5, rho_min=0.3, rho_max=3.3, d_theta_deg=10, d_phi_deg=10,
                 phi_range_deg=(-60, 60), log_unit=0.1)
FREQS = (500.0, 1000.0, 2000.0, 4000.0, 8000.0)


@pytest.fixture(scope="module")
def calibration():
    return spherical_head_calibration(GRID, FREQS, rng=0)


def _z(rho, theta_deg, phi_deg, freqs=FREQS):
    tau, ild = spherical_head_cues(rho, np.radians(theta_deg), np.radians(phi_deg), freqs)
    return np.concatenate([[float(tau)], ild])


def _cell(rho, theta_deg, phi_deg, grid=GRID):
    return tuple(int(c) for c in grid.cell_index(rho, np.radians(theta_deg),
                                                 np.radians(phi_deg)))


# ------------------------------------------------------------------------ spherical head
def test_woodworth_itd_and_ild_values():
    tau, ild = spherical_head_cues(2.0, np.pi / 2, 0.0, [1000.0, 4000.0])
    assert float(tau) == pytest.approx(0.0875 / 343.0 * (np.pi / 2 + 1.0))  # 656 us
    near_field = 20 * np.log10((2.0 + 0.0875) / (2.0 - 0.0875))
    assert ild[0] == pytest.approx(0.18 * np.sqrt(1000.0) + near_field)
    assert ild[1] > ild[0]  # head shadow grows with frequency
    tau0, ild0 = spherical_head_cues(1.0, 0.0, 0.3, FREQS)
    assert float(tau0) == 0.0 and np.allclose(ild0, 0.0)


@given(theta=st.floats(-np.pi, np.pi), phi=st.floats(-1.4, 1.4), rho=st.floats(0.2, 10.0))
def test_cues_are_front_back_symmetric_and_left_right_antisymmetric(theta, phi, rho):
    tau, ild = spherical_head_cues(rho, theta, phi, FREQS)
    tau_fb, ild_fb = spherical_head_cues(rho, np.pi - theta, phi, FREQS)
    tau_lr, ild_lr = spherical_head_cues(rho, -theta, phi, FREQS)
    assert float(tau_fb) == pytest.approx(float(tau), abs=1e-12)
    assert np.allclose(ild_fb, ild, atol=1e-9)
    assert float(tau_lr) == pytest.approx(-float(tau), abs=1e-12)
    assert np.allclose(ild_lr, -ild, atol=1e-9)
    if np.sin(theta) * np.cos(phi) > 1e-6:
        assert tau > 0 and np.all(ild > 0)  # left source: left ear leads and is louder


def test_near_field_ild_decreases_with_distance():
    ilds = [spherical_head_cues(rho, np.radians(60), 0.0, [500.0])[1][0]
            for rho in (0.3, 0.6, 1.2, 3.0)]
    assert all(a > b for a, b in zip(ilds, ilds[1:], strict=False))


def test_spherical_head_rejects_sources_inside_the_head():
    with pytest.raises(ConfigError, match="head_radius"):
        spherical_head_cues(0.05, 0.0, 0.0, FREQS)
    with pytest.raises(ConfigError, match="frequencies"):
        spherical_head_cues(1.0, 0.0, 0.0, [-1.0])


# ------------------------------------------------------------------------------ fitting
TINY = BVMConfig(n_distance=1, rho_min=1.0, rho_max=2.0, d_theta_deg=90, d_phi_deg=180,
                 log_unit=0.1)


def test_fit_matches_hand_computed_statistics_of_eqs_4_9():
    cells = np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 2, 0], [0, 2, 0], [0, 3, 0]])
    z = np.array([[1e-4, 2.0], [2e-4, 4.0], [3e-4, np.nan], [-1e-4, -2.0], [-3e-4, -6.0],
                  [5e-4, 1.0]])
    cal = BinauralCalibration.fit(TINY, z, cells=cells, frequencies_hz=[1000.0])
    assert cal.n_measurements.ravel().tolist() == [3, 0, 2, 1]
    source = cal.mean_source[0, :, 0]
    assert source[0].tolist() == pytest.approx([2e-4, 3.0])  # NaN ILD left out
    assert cal.sd_source[0, 0, 0].tolist() == pytest.approx([1e-4, np.sqrt(2.0)])
    assert np.all(np.isnan(source[1])) and np.all(np.isnan(cal.sd_source[0, 1, 0]))
    # a single measurement: the standard deviation floors
    assert cal.sd_source[0, 3, 0].tolist() == pytest.approx([1e-5, 0.1])
    # S = 0 from the complement M \ M_c
    for cell in range(4):
        rest = ~np.all(cells == [0, cell, 0], axis=1)
        for comp in range(2):
            values = z[rest, comp][np.isfinite(z[rest, comp])]
            assert cal.mean_background[0, cell, 0, comp] == pytest.approx(values.mean())
            assert cal.sd_background[0, cell, 0, comp] == pytest.approx(
                max(values.std(ddof=1), (1e-5, 0.1)[comp]))


def test_fit_from_directions_equals_fit_from_cells(calibration):
    rng = np.random.default_rng(1)
    cells = np.stack([rng.integers(0, s, 200) for s in GRID.shape], -1)
    z = rng.normal(size=(200, 1 + len(FREQS)))
    by_cells = BinauralCalibration.fit(GRID, z, cells=cells, frequencies_hz=FREQS)
    centres = np.stack(GRID.cell_center(*cells.T), -1)
    by_directions = BinauralCalibration.fit(GRID, z, directions=centres, frequencies_hz=FREQS)
    for name in ("mean_source", "sd_source", "mean_background", "sd_background"):
        assert np.allclose(getattr(by_cells, name), getattr(by_directions, name),
                           equal_nan=True)


def test_symmetry_reduction_equals_measuring_the_mirror_images():
    rng = np.random.default_rng(2)
    m = 60
    rho = rng.uniform(0.45, 3.2, m)
    theta = rng.uniform(0.01, np.pi / 2 - 0.01, m)  # front-left quadrant only
    phi = rng.uniform(-1.0, 1.0, m)
    z = rng.normal(size=(m, 3))
    reduced = BinauralCalibration.fit(GRID, z, directions=np.stack([rho, theta, phi], -1),
                                      frequencies_hz=(1e3, 2e3), symmetric=True)
    mirrored = np.concatenate([np.stack(d, -1) for d in (
        (rho, theta, phi), (rho, np.pi - theta, phi), (rho, -theta, phi),
        (rho, theta - np.pi, phi))])
    full = BinauralCalibration.fit(GRID, np.concatenate([z, z, -z, -z]), directions=mirrored,
                                   frequencies_hz=(1e3, 2e3))
    for name in ("mean_source", "sd_source", "mean_background", "sd_background"):
        assert np.allclose(getattr(reduced, name), getattr(full, name), equal_nan=True)
    assert reduced.symmetric and reduced.n_measurements.sum() == 4 * m


def test_simulated_calibration_is_front_back_symmetric_and_left_right_antisymmetric(
        calibration):
    n_theta = GRID.n_theta
    i = np.arange(n_theta)
    _, theta, _ = GRID.cell_center(0, i, 0)  # mirrored centres are centres again
    mirror_lr = GRID.theta_index(-theta)
    mirror_fb = GRID.theta_index(np.pi - theta)
    mean = calibration.mean_source
    assert np.allclose(mean[:, mirror_lr], -mean, equal_nan=True)
    assert np.allclose(mean[:, mirror_fb], mean, equal_nan=True)
    assert calibration.calibrated.all()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"z": np.zeros((3, 2))}, "1 \\+ m"),
        ({"cells": None}, "exactly one"),
        ({"directions": np.zeros((3, 3))}, "exactly one"),
        ({"cells": np.array([[0, 0, 0], [0, 9, 0], [0, 0, 0]])}, "cells"),
        ({"cells": np.zeros((3, 2), int)}, "cells"),
        ({"z": np.array([[0.0], [np.inf], [0.0]]), "frequencies_hz": ()}, "infinite"),
        ({"min_sd_tau_s": 0.0}, "min_sd_tau_s"),
    ],
)
def test_fit_rejects_bad_input(kwargs, match):
    args = {"z": np.zeros((3, 1)), "cells": np.zeros((3, 3), int), "frequencies_hz": ()}
    args.update(kwargs)
    with pytest.raises(ConfigError, match=match):
        BinauralCalibration.fit(TINY, **args)


def test_fit_needs_a_measurement_inside_the_grid():
    with pytest.raises(ConfigError, match="inside"):
        BinauralCalibration.fit(TINY, np.zeros((1, 1)), directions=[[50.0, 0.0, 0.0]])


# ---------------------------------------------------------------------------- file I/O
def test_save_and_load_round_trip(tmp_path, calibration):
    path = calibration.save(tmp_path / "binaural.npz")
    loaded = BinauralCalibration.load(path)
    assert loaded.grid == calibration.grid and loaded.frequencies_hz == FREQS
    assert loaded.symmetric and loaded.meta["seed"] == 0
    for name in ("mean_source", "sd_source", "mean_background", "sd_background",
                 "n_measurements"):
        assert np.array_equal(getattr(loaded, name), getattr(calibration, name),
                              equal_nan=True)


def test_load_rejects_missing_foreign_and_future_files(tmp_path, calibration):
    with pytest.raises(DataError, match="not found"):
        BinauralCalibration.load(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(DataError, match="not a binaural calibration"):
        BinauralCalibration.load(tmp_path / "junk.npz")
    path = calibration.save(tmp_path / "future.npz")
    with np.load(path) as data:
        arrays = dict(data)
    header = str(arrays["header"]).replace(f'"version": {CALIBRATION_VERSION}',
                                           '"version": 99')
    arrays["header"] = np.array(header)
    np.savez(path, **arrays)
    with pytest.raises(DataError, match="version 99"):
        BinauralCalibration.load(path)


def test_load_rejects_incomplete_headers_and_text_files(tmp_path, calibration):
    path = calibration.save(tmp_path / "cal.npz")
    with np.load(path) as data:
        arrays = dict(data)
    header = json.loads(str(arrays["header"]))
    for damage, match in [(lambda h: h.pop("grid"), "no 'grid'"),
                          (lambda h: h["grid"].update(future_field=1), "header"),
                          (lambda h: h.pop("symmetric"), "no 'symmetric'")]:
        broken = json.loads(json.dumps(header))
        damage(broken)
        np.savez(tmp_path / "broken.npz", **{**arrays, "header": np.array(json.dumps(broken))})
        with pytest.raises(DataError, match=match):
            BinauralCalibration.load(tmp_path / "broken.npz")
    (tmp_path / "notes.txt").write_text("tau 0.3 ms\n")
    with pytest.raises(DataError, match="not an .npz archive") as error:
        BinauralCalibration.load(tmp_path / "notes.txt")
    assert str(error.value).count("not a binaural calibration file") == 1  # said once


def test_save_never_replaces_a_calibration_unless_asked(tmp_path, calibration):
    path = calibration.save(tmp_path / "new" / "folder" / "cal.npz")  # parents created
    before = path.read_bytes()
    with pytest.raises(DataError, match="already exists"):
        calibration.save(path)
    assert path.read_bytes() == before
    with pytest.raises(DataError, match="folder"):
        calibration.save(tmp_path)
    assert calibration.save(path, overwrite=True) == path
    assert BinauralCalibration.load(path).grid == calibration.grid
    assert not list(path.parent.glob(".*.tmp"))  # no temporary left behind


# ----------------------------------------------------------------------- BVM evidence
def _hand_calibration():
    shape = TINY.shape + (2,)
    mean_s = np.zeros(shape)
    mean_s[0, :, 0] = [[3e-4, 5.0], [1e-4, 1.0], [-1e-4, -1.0], [-3e-4, -5.0]]
    sd_s = np.full(shape, 1.0)
    sd_s[..., 0] = 5e-5
    mean_b = np.zeros(shape)
    sd_b = np.full(shape, 6.0)
    sd_b[..., 0] = 3e-4
    counts = np.array([[[4], [4], [4], [0]]])
    mean_s[0, 3, 0] = np.nan  # cell 3 uncalibrated
    sd_s[0, 3, 0] = np.nan
    return BinauralCalibration(TINY, (1000.0,), mean_s, sd_s, mean_b, sd_b, counts)


def test_binaural_loglik_is_the_mixture_of_fig_2_12():
    cal = _hand_calibration()
    z = np.array([1.2e-4, 0.5])
    lo, le = binaural_loglik(TINY, cal, z)
    assert lo.shape == le.shape == TINY.shape and str(lo.dtype) == "float32"
    for cell in range(3):
        log_s = (norm.logpdf(z[0], cal.mean_source[0, cell, 0, 0], cal.sd_source[0, cell, 0, 0])
                 + norm.logpdf(z[1], cal.mean_source[0, cell, 0, 1], 1.0))
        log_b = norm.logpdf(z[0], 0.0, 3e-4) + norm.logpdf(z[1], 0.0, 6.0)
        expected_o1 = np.logaddexp(np.log(0.5) + log_b, np.log(0.5) + log_s)
        assert float(lo[0, cell, 0]) == pytest.approx(expected_o1, rel=1e-5)
        assert float(le[0, cell, 0]) == pytest.approx(log_b, rel=1e-5)
    assert float(lo[0, 3, 0]) == float(le[0, 3, 0]) == 0.0  # uncalibrated: no evidence
    # P(O = 1 | Z) never drops below 1/3 (a silent cell is not an empty cell)
    assert np.all(np.asarray(lo - le) >= np.log(0.5) - 1e-6)


def test_missing_cues_are_marginalised_and_itd_only_mode_drops_the_ilds():
    cal = _hand_calibration()
    with_nan = binaural_loglik(TINY, cal, [1.2e-4, np.nan])
    itd_only = binaural_loglik(TINY, cal, [1.2e-4, 7.0], use_ild=False)
    itd_alone = binaural_loglik(TINY, cal, [1.2e-4], use_ild=False)
    for a, b in zip(with_nan, itd_only, strict=True):
        assert np.allclose(np.asarray(a), np.asarray(b))
    for a, b in zip(itd_only, itd_alone, strict=True):
        assert np.allclose(np.asarray(a), np.asarray(b))


def test_several_sources_add_their_log_likelihoods():
    cal = _hand_calibration()
    z = np.array([[1.2e-4, 0.5], [-2.9e-4, -4.0]])
    both = binaural_loglik(TINY, cal, z)
    for i in range(2):
        single = [np.asarray(a) for a in binaural_loglik(TINY, cal, z[i])]
        if i == 0:
            total = single
        else:
            total = [t + s for t, s in zip(total, single, strict=True)]
    for a, b in zip(both, total, strict=True):
        assert np.allclose(np.asarray(a), b, rtol=1e-5)


def test_calibration_maps_onto_a_finer_bvm_grid(calibration):
    bvm = BVMConfig(n_distance=10, rho_min=0.3, rho_max=3.3, d_theta_deg=5, d_phi_deg=5)
    z = _z(1.32, 36.0, 20.0)
    lo, le = binaural_loglik(bvm, calibration, z)
    lo_a, le_a = binaural_loglik(GRID, calibration, z)
    assert lo.shape == bvm.shape
    centres = bvm.cell_centers()
    k, i, j = GRID.cell_index(*centres)
    inside = k >= 0
    assert np.allclose(np.asarray(lo)[inside], np.asarray(lo_a)[k[inside], i[inside], j[inside]])
    assert np.all(np.asarray(lo)[~inside] == 0) and np.all(np.asarray(le)[~inside] == 0)
    assert (~inside).any()  # the BVM covers elevations beyond the auditory grid


def test_binaural_loglik_rejects_malformed_measurements(calibration):
    for bad in ([1e-4, 1.0], np.zeros((2, 2, 6)), [np.inf] + [0.0] * 5):
        with pytest.raises(ConfigError):
            binaural_loglik(GRID, calibration, bad)


# ------------------------------------------------------------------- sound-source map
def test_source_posterior_matches_bayes_rule_with_the_s_table():
    cal = _hand_calibration()
    z = np.array([1.2e-4, 0.5])
    result = sound_source_map(TINY, cal, z, p_occupied=0.4)
    a = 0.5 * 0.4
    for cell in range(3):
        like_s = (norm.pdf(z[0], cal.mean_source[0, cell, 0, 0], 5e-5)
                  * norm.pdf(z[1], cal.mean_source[0, cell, 0, 1], 1.0))
        like_b = norm.pdf(z[0], 0.0, 3e-4) * norm.pdf(z[1], 0.0, 6.0)
        expected = a * like_s / (a * like_s + (1 - a) * like_b)
        assert result.probability[0, cell, 0] == pytest.approx(expected, rel=1e-4)
    assert result.probability[0, 3, 0] == pytest.approx(a)  # prior where uncalibrated
    assert result.cell == (0, 1, 0)
    assert result.theta == pytest.approx(math.radians(-45.0))


def test_fig_2_17_front_back_confusion_is_visible(calibration):
    # source at rho = 1320 mm, theta = 36 deg, phi = 20 deg (Fig. 2.17)
    result = sound_source_map(GRID, calibration, _z(1.32, 36.0, 20.0))
    front = _cell(1.32, 36.0, 20.0)
    back = _cell(1.32, 180.0 - 36.0, 20.0)
    assert result.probability[front] > 0.99
    assert result.probability[back] == pytest.approx(result.probability[front], rel=1e-9)
    lateral = math.degrees(math.asin(math.sin(result.theta) * math.cos(result.phi)))
    true_lateral = math.degrees(math.asin(math.sin(math.radians(36)) * math.cos(math.radians(20))))
    assert abs(lateral - true_lateral) < 10.0  # the MAP lies on the cone of confusion
    # cells on the other side of the head are ruled out
    assert result.probability[_cell(1.32, -36.0, 20.0)] < 1e-6


def _source_entropy(grid, calibration, z, use_ild):
    lo, le = binaural_loglik(grid, calibration, z, use_ild=use_ild)
    ratio = np.asarray(lo - le, np.float64).ravel()  # log(0.5 + 0.5 L1 / L0), monotone in L1/L0
    odds = np.log(np.maximum(2.0 * np.exp(ratio) - 1.0, 1e-300))
    p = np.exp(odds - odds.max())
    p /= p.sum()
    return float(-(p * np.log(np.where(p > 0, p, 1.0))).sum()), ratio.reshape(grid.shape)


@pytest.mark.parametrize("source", [(1.32, 36.0, 20.0), (0.55, 62.0, 3.0)])
def test_fig_2_16_ilds_sharpen_the_localisation(calibration, source):
    z = _z(*source)
    h_itd, _ = _source_entropy(GRID, calibration, z, use_ild=False)
    h_both, _ = _source_entropy(GRID, calibration, z, use_ild=True)
    # the calibration's positions are random: over its seeds 0-99 the entropy fell by
    # 0.66 +- 0.055 (least 0.53) and 1.08 +- 0.13 (least 0.87) for these two sources, so
    # 0.3 is more than 6 SDs below either; without ILDs the fall is 0
    assert h_both < h_itd - 0.3, (h_itd, h_both)


def test_fig_2_16_itds_leave_distance_open_while_near_field_ilds_resolve_it(calibration):
    rho, theta, phi = 0.55, 62.0, 3.0
    k, i, j = _cell(rho, theta, phi)
    _, itd = _source_entropy(GRID, calibration, _z(rho, theta, phi), use_ild=False)
    _, both = _source_entropy(GRID, calibration, _z(rho, theta, phi), use_ild=True)
    profile_itd = itd[:, i, j]
    profile_both = both[:, i, j]
    # over the calibration's seeds 0-99 the distance profile peaked in the true cell 90 times
    # and in a neighbour otherwise, the true cell at most 0.7 below the peak (in the
    # profile's log-likelihood-ratio units)
    assert abs(int(np.argmax(profile_both)) - k) <= 1, (k, profile_both)
    assert profile_both[k] >= profile_both.max() - 1.5, (k, profile_both)
    # ILDs spread the profile 17 times more than ITDs (geometric mean over 100 seeds, log SD
    # 0.52, least 5.2): a factor 2 is 4.1 log SDs below, where 3 was 3.3 (a 5e-4 tail)
    assert np.ptp(profile_both) > 2.0 * np.ptp(profile_itd), (profile_both, profile_itd)


def test_two_sources_keep_both_directions_in_the_source_map(calibration):
    z = np.stack([_z(1.32, 36.0, 20.0), _z(1.32, -71.0, -12.0)])
    result = sound_source_map(GRID, calibration, z)
    for source in ((1.32, 36.0, 20.0), (1.32, -71.0, -12.0)):
        single = sound_source_map(GRID, calibration, _z(*source))
        assert result.probability[_cell(*source)] == pytest.approx(
            single.probability[_cell(*source)])
        assert result.probability[_cell(*source)] > 0.9
