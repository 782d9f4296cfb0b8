"""Tests for reports.build: the report writer and the session, study and simulation reports."""

from __future__ import annotations

import base64
import io
import json
import re

import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure

from impep.experiments import cli
from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError, DataError
from impep.reports.build import (
    Report,
    check_output_file,
    check_output_folder,
    fit_folder_files,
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
    from impep.analysis.load import load_dataset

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
def make_fit_folder(fit, **record):
    """A small ``impep fit observer`` output folder: subjects, posterior predictive, fit.json."""
    fit.mkdir(parents=True, exist_ok=True)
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
    (fit / "fit.json").write_text(json.dumps(
        {"observer": "AudioVisualDirectionObserver", "model": "audiovisual", "free": ["w", "b"],
         "seed": 3, "n_walkers": 8, "n_steps": 10, "hierarchical": True, "warnings": [],
         **record}))
    return fit


def _png(path):
    buffer = io.BytesIO()
    _figure().savefig(buffer, format="png")
    path.write_bytes(buffer.getvalue())


def test_study_report_with_tables_bars_and_a_fit(dataset, tmp_path):
    fit = make_fit_folder(tmp_path / "fit")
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
    with pytest.raises(DataError, match="no fit.json"):
        study_report(dataset, tmp_path / "bad", fits=[tmp_path])


def _stale_population(fit):
    """What a hierarchical fit of two parameters leaves behind."""
    pd.DataFrame({"parameter": ["coherence_bias", "separation_slope"], "mu_mean": [0.1, 0.2]}
                 ).to_csv(fit / "population.csv", index=False)
    pd.DataFrame({"parameter": ["separation_slope"], "true_mu": [0.3]}).to_csv(
        fit / "recovery.csv", index=False)
    _png(fit / "population_trace.png")
    _png(fit / "sub-07_trace.png")


def test_a_refit_into_the_same_folder_shows_only_its_own_files(dataset, tmp_path):
    """A --no-hierarchical refit over a hierarchical fit: fit.json without a files list (as
    written before the list existed) says what that fit made; the stale population table,
    recovery table and plots of the earlier fit are not presented as current."""
    fit = make_fit_folder(tmp_path / "fit", hierarchical=False, free=["coherence_bias"],
                          subjects=["01", "02"])
    _stale_population(fit)
    _png(fit / "sub-01_trace.png")
    _, listed = fit_folder_files(fit)
    assert listed == ("subjects.csv", "posterior_predictive.csv", "sub-01_trace.png")
    files = study_report(dataset, tmp_path / "study", fits=[fit])
    page = files.html.read_text()
    assert "free parameters coherence_bias" in page and "per subject" in page
    assert "Population posterior" not in page and "Recovery of the simulating" not in page
    assert "separation_slope" not in page
    assert {p.stem for p in files.figures if p.stem.startswith("fit-")} == {
        "fit-fit_posteriors", "fit-fit_predictive", "fit-fit_sub-01_trace"}
    assert not [p for p in files.tables if p.stem.startswith("fit-")]


def test_a_fit_json_files_list_is_followed_exactly(tmp_path):
    fit = make_fit_folder(tmp_path / "fit", subjects=["07"], population_covered={"mu": 1})
    _stale_population(fit)
    files = ["subjects.csv", "posterior_predictive.csv", "population.csv",
             "population_trace.png", "fit.json"]
    record = json.loads((fit / "fit.json").read_text())
    (fit / "fit.json").write_text(json.dumps({**record, "files": files}))
    _, listed = fit_folder_files(fit)
    # recovery.csv and sub-07_trace.png exist and fit.json's options would imply them, but
    # the list does not name them: an earlier fit wrote them
    assert listed == ("subjects.csv", "posterior_predictive.csv", "population.csv",
                      "population_trace.png")
    (fit / "population.csv").unlink()
    with pytest.raises(DataError, match="lists population.csv, which is missing"):
        fit_folder_files(fit)
    for bad in ("../subjects.csv", "/etc/passwd"):
        (fit / "fit.json").write_text(json.dumps({**record, "files": ["subjects.csv", bad]}))
        with pytest.raises(DataError, match="not a name inside the fit folder"):
            fit_folder_files(fit)
    (fit / "fit.json").write_text(json.dumps({**record, "files": ["posterior_predictive.csv"]}))
    with pytest.raises(DataError, match="no subjects.csv in fit.json's files"):
        fit_folder_files(fit)
    (fit / "fit.json").write_text("{not json")
    with pytest.raises(DataError, match="cannot read fit.json"):
        fit_folder_files(fit)


def test_bad_fit_folders_are_refused_before_the_analysis(dataset, tmp_path, monkeypatch):
    import impep.analysis.load
    def no_loading(*args, **kwargs):
        raise AssertionError("the dataset was loaded before the fit folders were checked")

    monkeypatch.setattr(impep.analysis.load, "load_dataset", no_loading)
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    (unfinished / "subjects.csv").write_text("subject,parameter\n")
    for folder, message in ((unfinished, "no fit.json"),
                            (tmp_path / "missing", "must be an `impep fit observer` output")):
        with pytest.raises(DataError, match=message):
            study_report(dataset, tmp_path / "study", fits=[folder])
    assert not (tmp_path / "study").exists()


# ------------------------------------------------------------------------ output paths
def test_output_folder_checks(tmp_path):
    assert check_output_folder(tmp_path / "a" / "b") == tmp_path / "a" / "b"
    assert not (tmp_path / "a").exists()                     # nothing is created
    (tmp_path / "file").write_text("x")
    with pytest.raises(DataError, match="--out must be a folder, but this is a file"):
        check_output_folder(tmp_path / "file")
    with pytest.raises(DataError, match=r"cannot create the folder: .*file is a file"):
        check_output_folder(tmp_path / "file" / "x" / "y")
    (tmp_path / "link").symlink_to(tmp_path / "nowhere")
    with pytest.raises(DataError, match="--bench-out must be a folder, but this is a dangling"):
        check_output_folder(tmp_path / "link", field="--bench-out")


def test_output_file_checks(tmp_path):
    assert check_output_file(tmp_path / "x" / "f.PNG", suffixes=(".png",)).name == "f.PNG"
    (tmp_path / "old.png").write_bytes(b"old")
    assert check_output_file(tmp_path / "old.png").name == "old.png"   # may be replaced
    with pytest.raises(ConfigError, match=r"--out must be a \.gif or \.mp4 file, got"):
        check_output_file(tmp_path / "f.avi", suffixes=(".gif", ".mp4"))
    (tmp_path / "dir.png").mkdir()
    with pytest.raises(DataError, match="must be a file, but this is a folder"):
        check_output_file(tmp_path / "dir.png")
    with pytest.raises(DataError, match=r"cannot create the file: .*old.png is a file"):
        check_output_file(tmp_path / "old.png" / "f.png")
    (tmp_path / "link.png").symlink_to(tmp_path / "nowhere" / "f.png")
    with pytest.raises(DataError, match="dangling link"):
        check_output_file(tmp_path / "link.png")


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
