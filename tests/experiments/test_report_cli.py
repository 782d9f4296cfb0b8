"""``impep report thesis|session|study|simulation``: wiring, outputs and one-line errors."""

from __future__ import annotations

import functools
import importlib.util
import json
from pathlib import Path

import pytest

from impep.experiments import cli
from impep.reports import figures as F

_spec = importlib.util.spec_from_file_location(
    "_report_build_helpers", Path(__file__).parents[1] / "reports" / "test_build.py")
_helpers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_helpers)
make_run_folder = _helpers.make_run_folder


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli") / "data"
    assert cli.main(["run", "exp3-plaid-coherence", "--backend", "simulated",
                     "--participants", "3", "--data", str(root), "--seed", "2",
                     "--no-progress"]) == 0
    return root


def test_thesis_report_through_the_cli(tmp_path, monkeypatch, capsys):
    """The whole thesis report, with the three slow computations made small."""
    monkeypatch.setattr(F, "compute_binaural_localisation", functools.partial(
        F.compute_binaural_localisation, n_channels=8, per_cell=1, snippet_s=0.3,
        auditory_cell_deg=20.0))
    monkeypatch.setattr(F, "compute_vestibular", functools.partial(F.compute_vestibular,
                                                                   duration_s=3.0))
    real_times = F.compute_processing_times

    def small_times(n_values, d_phi_values, **options):
        assert tuple(n_values) == (5, 8, 10) and tuple(d_phi_values) == (2.0, 1.0)
        return real_times((2, 3), (30.0,), repeats=1, d_theta_deg=30.0, seed=options["seed"])

    monkeypatch.setattr(F, "compute_processing_times", small_times)
    out = tmp_path / "thesis"
    assert cli.main(["report", "thesis", "--quick", "--seed", "3", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Fig. 2.17" in printed and str(out / "report.html") in printed
    page = (out / "report.html").read_text()
    for number in ("2.14", "2.15", "2.17", "2.18", "5.7", "4.12"):
        assert f"Fig. {number} --" in page
    assert page.count("data:image/png;base64") == 6
    assert page.count("<b>Thesis:</b>") == 6 and page.count("<b>Ours:</b>") == 6
    assert "P(Z = 14 | O = 1) = 0.2542" in page          # 0.9 ** 13, computed
    assert "auditory (9.77) &gt; face (2.51)" in page     # 0.1 ** -0.99, 0.1 ** -0.4
    record = json.loads((out / "report.json").read_text())
    assert record["meta"]["seed"] == 3 and record["meta"]["quick"] is True
    assert record["numbers"]["fig_2_17"]["n_above"] > 0
    assert len(record["numbers"]["fig_4_12"]) == 2 * 5
    assert "from N = 2 to 3 at dphi = 30 deg" in page
    assert sorted(p.name for p in (out / "figures").iterdir()) == [
        "fig-2-14-direct-vision-model.png", "fig-2-15-line-of-sight.png",
        "fig-2-17-binaural-localisation.png", "fig-2-18-vestibular.png",
        "fig-4-12-processing-times.png", "fig-5-7-hierarchy-betas.png"]


def test_session_and_study_reports(dataset, tmp_path, capsys):
    out = tmp_path / "session"
    assert cli.main(["report", "session", str(dataset), "--participant", "sub-02",
                     "--out", str(out)]) == 0
    assert "task-exp3plaidcoherence" in (out / "report.html").read_text()
    out = tmp_path / "study"
    assert cli.main(["report", "study", str(dataset), "--out", str(out)]) == 0
    assert (out / "figures" / "exp3plaidcoherence_direction.png").is_file()
    assert (out / "tables" / "exp3plaidcoherence_posthoc_visual_direction.csv").is_file()
    assert "report.md" in capsys.readouterr().out


def test_simulation_report(tmp_path):
    run = make_run_folder(tmp_path / "run")
    out = tmp_path / "sim"
    assert cli.main(["report", "simulation", str(run), "--out", str(out), "--threshold",
                     "0.92", "--max-snapshots", "1"]) == 0
    page = (out / "report.html").read_text()
    assert "cells above 0.92: 0 to 1" in page


@pytest.mark.parametrize("argv, message", [
    (["report", "study", "/nonexistent/data", "--out", "x"], "/nonexistent/data"),
    (["report", "simulation", "/nonexistent/run", "--out", "x"], "no run.json"),
])
def test_bad_input_is_one_line_and_exit_2(argv, message, capsys, tmp_path):
    argv = [a if a != "x" else str(tmp_path / "x") for a in argv]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("impep report: error:") and message in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_unknown_participant_and_usage_errors(dataset, tmp_path, capsys):
    assert cli.main(["report", "session", str(dataset), "--participant", "42",
                     "--out", str(tmp_path)]) == 2
    assert "no trials of sub-42" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["report", "simulation", str(tmp_path), "--out", str(tmp_path),
                  "--threshold", "1.5"])
    assert exit_info.value.code == 2
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["report"])
    assert exit_info.value.code == 2


def test_thesis_seed_is_range_checked(capsys):
    """A negative seed was a numpy traceback after minutes of work."""
    for bad in ("-1", str(2**63), "abc"):
        with pytest.raises(SystemExit) as exit_info:
            cli.main(["report", "thesis", "--out", "x", "--seed", bad])
        assert exit_info.value.code == 2
        assert "argument --seed" in capsys.readouterr().err
    args = cli.build_parser().parse_args(["report", "thesis", "--out", "x",
                                          "--seed", str(2**63 - 1)])
    assert args.seed == 2**63 - 1


@pytest.mark.parametrize("kind", ["thesis", "session", "study", "simulation"])
def test_out_is_checked_before_any_work(kind, dataset, tmp_path, capsys, monkeypatch):
    """An --out that is a file, or lies under one, is refused in one line
    with exit status 2 before a figure is computed or a dataset loaded."""
    import impep.analysis.load
    def not_now(*args, **kwargs):
        raise AssertionError("work started before --out was checked")

    monkeypatch.setattr(F, "compute_direct_vision", not_now)
    monkeypatch.setattr(impep.analysis.load, "load_dataset", not_now)
    run = make_run_folder(tmp_path / "run")
    inputs = {"thesis": [], "session": [str(dataset), "--participant", "01"],
              "study": [str(dataset)], "simulation": [str(run)]}[kind]
    (tmp_path / "file").write_text("x")
    for out, message in ((tmp_path / "file", "--out must be a folder, but this is a file"),
                         (tmp_path / "file" / "report", "file is a file, not a folder")):
        assert cli.main(["report", kind, *inputs, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("impep report: error:") and message in err, err
        assert len(err.strip().splitlines()) == 1
    assert (tmp_path / "file").read_text() == "x"
