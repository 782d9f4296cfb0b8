"""Tests for reports.build: the report writer and the session, study and simulation reports."""

from __future__ import annotations

import base64
import json
import re

import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure

from experiments import cli
from models.bvm import BVMConfig
from models.errors import ConfigError, DataError
from reports.build import (
    Report,
    session_report,
    simulation_report,
    study_report,
    write_report,
)

GRID = {"n_distance": 4, "rho_min": 1.0, "rho_max": 2.5, "d_theta_deg": 10.0,
        "d_phi_deg": 10.0, "phi_range_deg": [-90.0, 90.0],
        "theta_range_deg": [-180.0, 180.0], "log_unit": 0.001, "epsilon": 0.002}


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Three simulated audio-visual observers (context-visual-on-auditory, with their pre-run)
    and three bistable observers (exp3 plaids). (With two subjects pingouin's sphericity test
    divides by zero inside analysis.glm.rm_anova.)"""
    root = tmp_path_factory.mktemp("study") / "data"
    for protocol, first in (("context-visual-on-auditory", "1"), ("exp3-plaid-coherence",
                                                                  "4")):
        status = cli.main(["run", protocol, "--backend", "simulated", "--participants", "3",
                           "--first-participant", first, "--data", str(root), "--seed", "4",
                           "--no-progress"])
        assert status == 0
    return root


def make_run_folder(folder, *, n_steps=40, shifts=((0.5, 20.0, -5.0, "auditory",
                                                    "speaker-left"),
                                                   (1.2, -15.0, 0.0, "face", None))):
    """A synthetic active-perception run folder in the layout of impep simulate."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "snapshots").mkdir(exist_ok=True)
    cfg = BVMConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in GRID.items()})
    t = np.arange(1, n_steps + 1) * 0.05
    head = np.zeros(n_steps)
    for onset, pan, _, _, _ in shifts:
        head[t > onset + 0.1] = pan
    gaze = pd.DataFrame({"onset": t, "cell_k": 1, "cell_i": 18, "cell_j": 9, "neck_i": 18,
                         "neck_j": 9, "theta_deg": head, "phi_deg": 0.0, "log_posterior": 0.1,
                         "decision": 0, "command": [int(any(abs(x - s[0]) < 1e-9
                                                            for s in shifts)) for x in t],
                         "dominant": "n/a", "phase": "fixating", "head_theta_deg": head,
                         "head_phi_deg": 0.0, "vision": 1, "sources": 0})
    gaze.to_csv(folder / "task-test_gaze.tsv", sep="\t", index=False)
    rows, snaps = [], []
    for n, (onset, pan, tilt, level, target) in enumerate(shifts):
        until = shifts[n + 1][0] if n + 1 < len(shifts) else t[-1]
        rows.append({"onset": onset, "duration": until - onset, "cell_k": 1, "neck_i": 18,
                     "neck_j": 9, "theta_deg": pan, "phi_deg": tilt, "dominant": level,
                     "target": target or "n/a"})
        occupancy = np.full(cfg.shape, 0.5, np.float32)
        occupancy[1, 20, 9] = 0.9 + 0.05 * n
        name = f"snapshots/occupancy-{n:04d}.npz"
        np.savez_compressed(folder / name, occupancy=occupancy, t=np.float64(onset),
                            map_offset=np.array([n, 0]))
        snaps.append({"onset": onset, "file": name, "offset_i": n, "offset_j": 0})
    pd.DataFrame(rows).to_csv(folder / "task-test_fixations.tsv", sep="\t", index=False)
    pd.DataFrame(snaps).to_csv(folder / "task-test_snapshots.tsv", sep="\t", index=False)
    timings = pd.DataFrame({"onset": t, "vestibular_ms": 1.0, "bvm_ms": 4.0,
                            "hierarchy_ms": 3.0, "total_ms": 8.0})
    timings.loc[0, "bvm_ms"] = 900.0
    timings.to_csv(folder / "task-test_timings.tsv", sep="\t", index=False)
    record = {"format": "impep.active_perception_run", "version": 1, "seed": 11,
              "simulated": True, "scenario": "two-speakers",
              "protocol": {"name": "impep-session-test", "title": "Test session",
                           "description": "synthetic", "expected": "both fixated",
                           "grid": GRID},
              "summary": {"simulated_s": float(t[-1]), "steps": n_steps, "bvm_rate_hz": 20.0,
                          "wall_s": 1.0, "loop_rate_hz": 40.0,
                          "stage_ms": {"bvm": 4.0, "hierarchy": 3.0},
                          "first_fixation_s": {"speaker-left": 0.5, "speaker-right": None},
                          "device_gaps": [{"device": "imu", "from": 0.5, "to": 1.0,
                                           "error": "unplugged"}]}}
    (folder / "run.json").write_text(json.dumps(record))
    return folder


# --------------------------------------------------------------------------- the writer
def _figure():
    fig = Figure(figsize=(2, 2))
    fig.subplots().plot([0, 1], [1, 0])
    return fig


def test_write_report_is_self_contained(tmp_path):
    report = Report("A <b>title</b>", meta={"seed": 5, "grid": {"n": 3}})
    report.intro.append("Intro with **bold** & <tags>.")
    section = report.section("One", "First paragraph.")
    section.figure("fig-a", _figure(), "caption a")
    section.table("numbers", pd.DataFrame({"name": ["x", "y"], "value": [1.23456789, 2e-6]}),
                  "A table", note="a note")
    report.section("Two").figure("fig-b", _figure(), "caption b")
    report.numbers["answer"] = np.float64(42.0)
    files = write_report(report, tmp_path / "out")
    page = files.html.read_text()
    assert page.count('src="data:image/png;base64,') == 2
    images = re.findall(r'base64,([A-Za-z0-9+/=]+)"', page)
    assert all(base64.b64decode(i)[:4] == b"\x89PNG" for i in images)
    assert not re.search(r'(src|href)="(http|file|/)', page)       # nothing external
    assert "A &lt;b&gt;title&lt;/b&gt;" in page and "<b>bold</b>" in page
    assert "&amp; &lt;tags&gt;" in page
    assert "1.235" in page and "2e-06" in page and "a note" in page
    markdown = files.markdown.read_text()
    for name in ("fig-a", "fig-b"):
        assert f"(figures/{name}.png)" in markdown
        assert (files.folder / "figures" / f"{name}.png").is_file()
    assert "| name | value |" in markdown and "- **seed**: 5" in markdown
    assert pd.read_csv(files.tables[0])["value"].tolist() == [1.23456789, 2e-6]
    record = json.loads(files.json.read_text())
    assert record["meta"]["seed"] == 5 and record["numbers"]["answer"] == 42.0


def test_write_report_rejects_bad_names(tmp_path):
    report = Report("x")
    section = report.section("s")
    with pytest.raises(ConfigError, match="figure name"):
        section.figure("a b/c", _figure())
    with pytest.raises(ConfigError, match="table name"):
        section.table("../t", pd.DataFrame())
    section.figure("same", _figure())
    section.figure("same", _figure())
    with pytest.raises(ConfigError, match="two figures"):
        write_report(report, tmp_path)


# ---------------------------------------------------------------------- session report
def test_session_report_per_task(dataset, tmp_path):
    from analysis.load import load_dataset

    files = session_report(dataset, "01", tmp_path / "session")
    page = files.html.read_text()
    tasks = sorted(load_dataset(dataset).trials.query("participant_id == 'sub-01'")["task"]
                   .unique())
    assert tasks == ["contextvisualonauditory", "prerunambiguity"]
    for task in tasks:
        assert f"ses-1 task-{task}" in page
    assert len(files.figures) == 2 * len(tasks)       # time lines + percent per task
    assert page.count("Frame timing: not measured") == len(tasks)
    assert "A: right-to-left (leftward, Q)" in page   # the audio task's answer labels
    # the per-condition table is the mean over the participant's trials
    trials = load_dataset(dataset).trials
    mine = trials[(trials["participant_id"] == "sub-01")
                  & (trials["task"] == "contextvisualonauditory")]
    table = pd.read_csv(files.folder / "tables"
                        / "ses-1_task-contextvisualonauditory_conditions.csv")
    expected = mine.groupby("condition")["percent_a"].mean()
    np.testing.assert_allclose(table.set_index("condition")["percent_a"], expected)
    assert table["trials"].sum() == len(mine)


def test_session_report_errors(dataset, tmp_path):
    with pytest.raises(DataError, match="no trials of sub-09.*sub-01, sub-02, sub-03"):
        session_report(dataset, "09", tmp_path)
    with pytest.raises(DataError, match="session 7"):
        session_report(dataset, "sub-01", tmp_path, session="7")


# ------------------------------------------------------------------------ study report
def test_study_report_with_tables_bars_and_a_fit(dataset, tmp_path):
    fit = tmp_path / "fit"
    fit.mkdir()
    pd.DataFrame({"subject": ["01", "02"] * 2, "parameter": ["w", "w", "b", "b"],
                  "mean": [1.0, 1.2, 0.0, 0.1], "lower": [0.5, 0.7, -0.2, -0.1],
                  "upper": [1.5, 1.7, 0.2, 0.3], "true": [1.1, 2.0, 0.05, 0.0],
                  "covered": [True, False, True, True]}).to_csv(fit / "subjects.csv",
                                                                index=False)
    pd.DataFrame({"subject": "01", "trial": range(6), "observed_percent_a": np.arange(6.0),
                  "predicted_percent_a": np.arange(6.0) + 1,
                  "predicted_percent_a_lower": np.arange(6.0) - 2,
                  "predicted_percent_a_upper": np.arange(6.0) + 2}).to_csv(
        fit / "posterior_predictive.csv", index=False)
    (fit / "fit.json").write_text(json.dumps({"observer": "AudioVisualDirectionObserver",
                                              "model": "audiovisual", "free": ["w", "b"],
                                              "seed": 3, "n_walkers": 8, "n_steps": 10,
                                              "hierarchical": True, "warnings": []}))
    files = study_report(dataset, tmp_path / "study", fits=[fit])
    page = files.html.read_text()
    names = {p.stem for p in files.figures}
    assert {"contextvisualonauditory_visual_context", "exp3plaidcoherence_direction",
            "prerunambiguity_orientation", "fit-fit_posteriors",
            "fit-fit_predictive"} <= names
    tables = {p.stem for p in files.tables}
    assert {"contextvisualonauditory_anova_visual_context",
            "exp3plaidcoherence_anova_direction"} <= tables
    assert "Thesis: F = 22.4, p &lt;&lt; 0.001, n = 15 (Exp. 3)" in page
    assert "cover the simulated truth in 3 of 4" in page
    assert "seed 3" in page
    with pytest.raises(DataError, match="subjects.csv"):
        study_report(dataset, tmp_path / "bad", fits=[tmp_path])


# ------------------------------------------------------------------- simulation report
def test_simulation_report_from_a_run_folder(tmp_path):
    run = make_run_folder(tmp_path / "run")
    files = simulation_report(run, tmp_path / "out")
    page = files.html.read_text()
    assert {p.stem for p in files.figures} == {"map-snapshots", "gaze-timeline",
                                               "stage-timings"}
    assert "people fixated: speaker-left at 0.500 s; never fixated: speaker-right" in page
    assert "2 gaze shifts; cells above 0.7: 1 to 1" in page
    assert "auditory x1" in page and "face x1" in page
    assert "unplugged" in page                                   # the device gap table
    assert "Seed 11" in page and "Expected (thesis):" in page
    fixations = pd.read_csv(files.folder / "tables" / "fixations.csv")
    assert fixations["theta_deg"].tolist() == [20.0, -15.0]


def test_simulation_report_errors(tmp_path):
    with pytest.raises(DataError, match="no run.json"):
        simulation_report(tmp_path, tmp_path / "out")
    run = make_run_folder(tmp_path / "run")
    (run / "snapshots" / "occupancy-0001.npz").unlink()
    with pytest.raises(DataError, match="missing map snapshot"):
        simulation_report(run, tmp_path / "out")
