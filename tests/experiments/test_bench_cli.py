"""``impep bench``: a bad ``--out`` is refused before any benchmark runs."""

from __future__ import annotations

import pytest

import impep.reports.bench
from impep.experiments import cli
from impep.models.errors import DataError


def _no_cases(*args, **kwargs):
    raise AssertionError("a benchmark ran before --out was checked")


def test_bench_checks_out_before_running(tmp_path, capsys, monkeypatch):
    """``impep bench --out FILE`` ran every case, then failed to write."""
    monkeypatch.setattr(impep.reports.bench, "run_case", _no_cases)
    (tmp_path / "file").write_text("x")
    for out, message in ((tmp_path / "file", "--out must be a folder, but this is a file"),
                         (tmp_path / "file" / "b", "file is a file, not a folder")):
        assert cli.main(["bench", "stimuli", "--quick", "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("impep bench: error:") and message in err
        assert len(err.strip().splitlines()) == 1
    with pytest.raises(DataError, match="but this is a file"):
        impep.reports.bench.run_benchmarks(["stimuli"], quick=True, out=tmp_path / "file")


def test_bench_list_needs_no_out(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(impep.reports.bench, "run_case", _no_cases)
    (tmp_path / "file").write_text("x")
    assert cli.main(["bench", "--list", "--out", str(tmp_path / "file")]) == 0
    assert "stimuli" in capsys.readouterr().out.split()
