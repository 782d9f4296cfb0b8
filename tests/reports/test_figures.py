"""Tests for reports.figures: the thesis figures' numbers, and that every figure draws."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure

from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError, DataError
from impep.reports import figures as F

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _is_png(path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == PNG_MAGIC and path.stat().st_size > 2000


# -------------------------------------------------------------------------- Fig. 2.14
def test_direct_vision_model_has_the_four_properties_of_fig_2_14(tmp_path):
    data = F.compute_direct_vision()
    c = data["cell"]
    assert c == 13                                          # thesis [C = 14]
    for name in ("dirac", "gaussian"):
        p_occ, p_emp = data[name]
        assert p_occ.sum() == pytest.approx(1.0) and p_emp.sum() == pytest.approx(1.0)
        assert p_occ[c] > 100 * max(p_emp[c], 1e-6) * 0.5  # Z = C: occupied >> empty
        assert p_occ[c + 1:40].sum() < 1e-2                 # Z >> C: occluded
        assert p_emp[c + 1:40].sum() > 0.2
    dirac_occ, dirac_emp = data["dirac"]
    np.testing.assert_allclose(dirac_occ[:c], dirac_emp[:c])  # Z << C: equal
    # hand-computed ideal model: P(Z = C | O = 1) = P_E^C, P(Z = k < C) = P_E^k (1 - P_E)
    assert dirac_occ[c] == pytest.approx(0.9 ** 13)
    assert dirac_occ[3] == pytest.approx(0.9 ** 3 * 0.1)
    facts = data["facts"]["dirac"]
    assert facts["at_cell_occupied"] == pytest.approx(0.9 ** 13)
    assert facts["beyond_occupied"] == 0.0 and facts["max_difference_before"] == 0.0
    fig = F.fig_direct_vision(data, tmp_path / "a" / "fig.png")
    assert isinstance(fig, Figure) and _is_png(tmp_path / "a" / "fig.png")


# -------------------------------------------------------------------------- Fig. 2.15
def test_line_of_sight_inference_empties_the_front_and_keeps_the_prior_behind(tmp_path):
    data = F.compute_line_of_sight()
    readings = [case["reading"] for case in data["cases"]]
    assert readings[0] == 23                     # 1.2 m is zero-based cell 23 (DESIGN sec. 3)
    for case in data["cases"]:
        post = case["posterior"]
        assert np.all((post >= 0) & (post <= 1))
        assert case["at_reading"] > 0.9
        assert case["front_max"] < 0.15
        assert case["behind_departure"] < 1e-6
        assert post[-1] == pytest.approx(0.5)
        assert case["elementary"].sum() == pytest.approx(1.0)
    # soft evidence: the 100 mm reading at 2 m spreads over more cells than at 5 m
    assert data["cases"][1]["n_above_0_6"] > data["cases"][2]["n_above_0_6"]
    F.fig_line_of_sight(data, tmp_path / "los.png")
    assert _is_png(tmp_path / "los.png")
    with pytest.raises(ConfigError, match="outside the map"):
        F.compute_line_of_sight([(0.1, 20.0)])


# -------------------------------------------------------------------------- Fig. 5.7
def test_hierarchy_betas_are_the_thesis_baseline(tmp_path):
    data = F.compute_hierarchy_betas()
    assert data["params"] == {"exploration": (1.0, 0.92), "auditory": (1.0, 0.01),
                              "face": (1.0, 0.6), "optical_flow": (1.0, 0.85),
                              "ior": (0.8, 1.0)}
    x = data["x"]
    for level in ("exploration", "face", "optical_flow", "ior"):
        # Beta(a, b) on [0.0005, 0.9995]: all but the mass of the two end slivers
        assert np.trapezoid(data["densities"][level], x) == pytest.approx(1.0, abs=0.05)
    # Beta(1, b): density (1 - x)^(b - 1) / B(1, b), so p(0.95) / p(0.5) = 0.1^(b - 1)
    ratios = data["facts"]["ratio_095_05"]
    assert ratios["face"] == pytest.approx(0.1 ** (0.6 - 1))
    assert ratios["auditory"] == pytest.approx(0.1 ** (0.01 - 1), rel=1e-4)
    order = sorted(ratios, key=ratios.get, reverse=True)
    assert order == ["auditory", "face", "optical_flow", "exploration", "ior"]
    F.fig_hierarchy_betas(data, tmp_path / "b.png")
    assert _is_png(tmp_path / "b.png")


# -------------------------------------------------------------------------- Fig. 2.18
def test_vestibular_yaw_drifts_while_gravity_bounds_pitch(tmp_path):
    data = F.compute_vestibular(duration_s=10.0, seed=1)
    facts = data["facts"]
    assert data["filter"].shape == data["truth"].shape == (1000, 3)
    # pitch: the accelerometer's gravity corrects the gyro's drift
    assert abs(facts["final_pitch_error_deg"]) < abs(facts["final_pitch_error_gyro_deg"])
    assert facts["rms_pitch_deg"] < facts["rms_pitch_gyro_deg"]
    # yaw: nothing observes it, so the filter drifts like gyro integration
    assert facts["rms_yaw_deg"] > 2 * facts["rms_pitch_deg"]
    assert facts["rms_yaw_deg"] == pytest.approx(facts["rms_yaw_gyro_deg"], rel=0.5)
    assert facts["seed"] == 1 and facts["n_particles"] == 200
    F.fig_vestibular(data, tmp_path / "v.png")
    assert _is_png(tmp_path / "v.png")


# -------------------------------------------------------------------------- Fig. 2.17
def test_binaural_localisation_shows_front_back_confusion(tmp_path):
    data = F.compute_binaural_localisation(n_channels=8, per_cell=1, snippet_s=0.3, seed=2,
                                           auditory_cell_deg=20.0)
    facts = data["facts"]
    assert facts["n_above"] > 0
    assert facts["fraction_front"] == pytest.approx(0.5, abs=0.05)   # mirror symmetric
    assert facts["max_near_true"] > 0.75
    assert facts["max_near_mirror"] == pytest.approx(facts["max_near_true"], abs=1e-6)
    # the cells lie on the source's cone of confusion (lateral angle ~33.5 deg)
    assert facts["lateral_true_deg"] == pytest.approx(
        math.degrees(math.asin(math.sin(math.radians(36)) * math.cos(math.radians(20)))))
    # the mean lateral angle of the drawn cells: over seeds 0-11 within 7.5 deg of the cone
    # (SD 4.2; 15 deg was 3.6 SDs): within one auditory cell, 20 deg (4.8 SDs)
    assert abs(facts["lateral_mean_deg"] - facts["lateral_true_deg"]) < 20.0, facts
    assert facts["itd_us"] > 200                       # source on the left: left ear leads
    # the drawn cells are exactly those above the threshold (a definition, not a draw: the
    # occupancy of 0.75 is the figure's threshold, not a measured margin)
    assert data["threshold"] == 0.75
    assert sorted(map(tuple, data["cells"].tolist())) == sorted(
        map(tuple, np.argwhere(data["occupancy"] > 0.75).tolist()))
    F.fig_binaural_localisation(data, tmp_path / "bin.png")
    assert _is_png(tmp_path / "bin.png")


# -------------------------------------------------------------------------- Fig. 4.12
def test_processing_times_table_and_figure(tmp_path):
    lines = []
    data = F.compute_processing_times((3,), (20.0,), repeats=2, d_theta_deg=30.0,
                                      progress=lines.append)
    rows = data["rows"]
    assert len(lines) == 1
    assert list(rows["activity"]) == ["bvm", "vision", "audition", "exploration", "gaze"]
    assert (rows["median_ms"] > 0).all() and (rows["iqr_ms"] >= 0).all()
    assert (rows["cells"] == BVMConfig(n_distance=3, rho_min=1.0, rho_max=2.5,
                                       d_theta_deg=30, d_phi_deg=20).n_cells).all()
    F.fig_processing_times(data, tmp_path / "t.png")
    assert _is_png(tmp_path / "t.png")
    with pytest.raises(ConfigError, match="repeats"):
        F.compute_processing_times((2,), (30.0,), repeats=0)


# ---------------------------------------------------------------------- data figures
def _trials():
    rows = []
    for n, (condition, a, b) in enumerate([("visual_direction=left", 60, 30),
                                           ("visual_direction=right", 20, 70)] * 2):
        rows.append({"run": 1, "trial": n + 1, "condition": condition, "percent_a": a,
                     "percent_b": b, "percent_both": 0.0, "percent_none": 100 - a - b,
                     "stimulus_duration": 30.0, "dropped_frames": n,
                     "frame_interval_max": 0.02 + 0.01 * n})
    return pd.DataFrame(rows)


def _intervals():
    rows = []
    for n in range(1, 5):
        rows += [{"run": 1, "trial": n, "start_s": 0.0, "end_s": 10.0, "state": "A"},
                 {"run": 1, "trial": n, "start_s": 10.0, "end_s": 12.0, "state": "none"},
                 {"run": 1, "trial": n, "start_s": 12.0, "end_s": 30.0, "state": "B"}]
    return pd.DataFrame(rows)


def test_session_figures(tmp_path):
    trials = _trials()
    fig = F.fig_response_timelines(_intervals(), trials, title="t", path=tmp_path / "r.png")
    ax = fig.axes[0]
    assert len(ax.collections) == 4 * 3                     # 4 trials x 3 states
    assert ax.get_xlim() == (0.0, 30.0)
    fig = F.fig_percent_by_condition(trials, title="p", path=tmp_path / "p.png")
    widths = [patch.get_width() for patch in fig.axes[0].patches]
    assert widths[:2] == [60.0, 20.0]                       # left, right: mean percent A
    F.fig_frame_timing(trials, title="f", path=tmp_path / "f.png")
    for name in ("r", "p", "f"):
        assert _is_png(tmp_path / f"{name}.png")
    with pytest.raises(DataError, match="frame-timing"):
        F.fig_frame_timing(trials.assign(dropped_frames=np.nan), title="f")
    with pytest.raises(DataError):
        F.fig_response_timelines(_intervals(), trials.iloc[:0], title="t")


def test_condition_bars_are_means_of_subject_means(tmp_path):
    per_subject = pd.DataFrame({
        "participant_id": ["sub-01", "sub-02", "sub-01", "sub-02"],
        "visual_direction": ["left", "left", "right", "right"],
        "direction_index": [0.2, 0.4, -0.1, -0.3]})
    fig = F.fig_condition_bars(per_subject, "visual_direction", "direction_index",
                               order=["left", "none", "right"], title="x", ylabel="y",
                               path=tmp_path / "bars.png")
    heights = [p.get_height() for p in fig.axes[0].patches]
    assert heights == pytest.approx([0.3, -0.2])           # "none" has no data: dropped
    assert "n = 2" in fig.axes[0].get_title()
    assert _is_png(tmp_path / "bars.png")
    with pytest.raises(DataError):
        F.fig_condition_bars(per_subject.iloc[:0], "visual_direction", "direction_index",
                             title="x", ylabel="y")


def test_fit_figures(tmp_path):
    subjects = pd.DataFrame({
        "subject": ["01", "02"] * 2, "parameter": ["w", "w", "s", "s"],
        "mean": [1.0, 2.0, 0.1, 0.2], "lower": [0.5, 1.5, 0.0, 0.1],
        "upper": [1.5, 2.5, 0.2, 0.3], "true": [1.1, 1.9, 0.15, 0.5]})
    fig = F.fig_observer_posteriors(subjects, title="obs", path=tmp_path / "post.png")
    assert [ax.get_title() for ax in fig.axes if ax.get_visible()] == ["w", "s"]
    rng = np.random.default_rng(0)
    observed = rng.uniform(0, 100, 40)
    predictive = pd.DataFrame({"subject": "01", "trial": range(40),
                               "observed_percent_a": observed,
                               "predicted_percent_a": observed + rng.normal(0, 5, 40),
                               "predicted_percent_a_lower": observed - 20,
                               "predicted_percent_a_upper": observed + 20})
    fig = F.fig_posterior_predictive(predictive, title="obs", path=tmp_path / "pp.png")
    assert "100 % inside" in fig.axes[0].get_title()
    assert _is_png(tmp_path / "post.png") and _is_png(tmp_path / "pp.png")
    with pytest.raises(DataError, match="observed_"):
        F.fig_posterior_predictive(predictive[["subject"]], title="obs")


def test_map_snapshots_place_cells_in_the_neck_frame(tmp_path):
    cfg = BVMConfig(n_distance=4, rho_min=1.0, rho_max=2.5, d_theta_deg=10, d_phi_deg=10)
    occupancy = np.full(cfg.shape, 0.5)
    k, i, j = (int(a) for a in cfg.cell_index(1.8, math.radians(25), math.radians(5)))
    occupancy[k, i, j] = 0.95
    snapshots = [{"t": 1.0, "occupancy": occupancy, "map_offset": (0, 0), "gaze": (0.4, 0.1)},
                 {"t": 2.0, "occupancy": occupancy, "map_offset": (2, 0), "label": "AS"}]
    fig = F.fig_map_snapshots(snapshots, cfg, path=tmp_path / "m.png")
    front_0, front_1 = fig.axes[0], fig.axes[1]
    x0, y0 = front_0.collections[0].get_offsets()[0]
    rho, theta, phi = cfg.cell_center(k, i, j)
    assert x0 == pytest.approx(rho * math.cos(phi) * math.sin(theta), rel=1e-5)
    assert y0 == pytest.approx(rho * math.sin(phi), rel=1e-5)
    # shifted by +2 azimuth cells: the neck-frame azimuth is 20 degrees smaller
    x1, _ = front_1.collections[0].get_offsets()[0]
    assert x1 == pytest.approx(rho * math.cos(phi) * math.sin(theta - math.radians(20)),
                               rel=1e-5)
    assert _is_png(tmp_path / "m.png")
    with pytest.raises(DataError):
        F.fig_map_snapshots([], cfg)


def test_gaze_timeline_and_stage_timings(tmp_path):
    t = np.arange(1, 41) * 0.05
    gaze = pd.DataFrame({"onset": t, "head_theta_deg": np.where(t > 1, 20.0, 0.0),
                         "theta_deg": 20.0, "command": np.where(np.isclose(t, 1.0), 1, 0)})
    fixations = pd.DataFrame({"onset": [0.0, 1.0], "duration": [1.0, 1.0],
                              "theta_deg": [0.0, 20.0], "dominant": ["exploration", "face"],
                              "target": [None, "speaker-left"]})
    fig = F.fig_gaze_timeline(gaze, fixations, title="g",
                              people={"speaker-left": [(0.0, 20.0), (2.0, 20.0)]},
                              path=tmp_path / "g.png")
    labels = fig.axes[0].get_legend_handles_labels()[1]
    assert labels == ["AE", "FD"]
    timings = pd.DataFrame({"onset": t, "bvm_ms": 5000.0, "vision_ms": 10.0,
                            "total_ms": 20.0})
    timings.loc[1:, "bvm_ms"] = 10.0
    fig = F.fig_stage_timings(timings, title="s", path=tmp_path / "s.png")
    assert "50.0 Hz" in fig.axes[0].get_title()        # 1000 / 20 ms
    assert fig.axes[0].get_ylim()[1] < 1000             # the compile step is left out
    assert _is_png(tmp_path / "g.png") and _is_png(tmp_path / "s.png")
    with pytest.raises(DataError):
        F.fig_gaze_timeline(gaze.iloc[:0], fixations, title="g")
