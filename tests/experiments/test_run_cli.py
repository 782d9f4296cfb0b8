"""``impep run`` at its boundary: options that would record nonsense about a person, options
that do not apply, files that are not protocols, and the labels of the printed tables."""

from __future__ import annotations

from pathlib import Path

import pytest

from impep.experiments import cli
from impep.experiments.data import DatasetWriter


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    status = cli.main(["run", *argv])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def _nothing_recorded(data: Path) -> bool:
    return not (data / "sub-01").exists() and DatasetWriter(data).participant("01") is None


@pytest.mark.parametrize("age, message", [("-5", "must be in [0, 120] years, got -5"),
                                          ("300", "must be in [0, 120] years, got 300"),
                                          ("abc", "must be a whole number of years")])
def test_an_impossible_age_is_refused_before_anything_is_written(tmp_path, capsys, age,
                                                                 message):
    data = tmp_path / "data"
    with pytest.raises(SystemExit) as exit_:  # argparse: usage line and the reason
        _run(capsys, "prerun-ambiguity", "--participant", "01", "--backend",
             "scripted-person", "--data", str(data), "--age", age)
    assert exit_.value.code == 2 and message in capsys.readouterr().err
    assert _nothing_recorded(data)
    # the library refuses it as well (the boundary for callers other than the CLI)
    from impep.experiments.runner import run_session
    from impep.models.errors import ConfigError

    if age.lstrip("-").isdigit():
        with pytest.raises(ConfigError, match="age"):
            run_session("prerun-ambiguity", dataset_root=data, participant="01",
                        backend="scripted-person", participant_info={"age": int(age)})
        assert _nothing_recorded(data)


@pytest.mark.parametrize("backend", ["simulated", "replay"])
def test_age_and_sex_are_refused_for_a_simulated_or_replayed_participant(tmp_path, capsys,
                                                                       backend):
    data = tmp_path / "data"
    for flags in (["--age", "30"], ["--sex", "F"]):
        status, _, err = _run(capsys, "prerun-ambiguity", "--participant", "01", "--backend",
                              backend, "--data", str(data), "--no-progress", *flags)
        assert status == 2 and "--age/--sex describe a person" in err
    assert _nothing_recorded(data)


def test_a_bad_backend_option_value_is_one_line_and_records_nothing(tmp_path, capsys):
    data = tmp_path / "data"
    status, _, err = _run(capsys, "prerun-ambiguity", "--participant", "01", "--backend",
                          "simulated", "--data", str(data), "--no-progress",
                          "--backend-option", "time_scale=abc")
    assert status == 2
    assert "backend option time_scale must be a number, got 'abc'" in err
    assert len(err.strip().splitlines()) == 1 and _nothing_recorded(data)
    # then the same participant runs normally: nothing pinned them to a backend or observer
    status, out, _ = _run(capsys, "prerun-ambiguity", "--participant", "01", "--backend",
                          "simulated", "--data", str(data), "--no-progress",
                          "--backend-option", "time_scale=0")
    assert status == 0 and "8 trial(s) recorded now" in out


def test_an_unknown_backend_records_nothing(tmp_path, capsys):
    data = tmp_path / "data"
    status, _, err = _run(capsys, "prerun-ambiguity", "--participant", "01", "--backend",
                          "nosuch", "--data", str(data), "--no-progress")
    assert status == 2 and "unknown backend 'nosuch'" in err and _nothing_recorded(data)
    status, _, _ = _run(capsys, "prerun-ambiguity", "--participant", "01", "--backend",
                        "simulated", "--data", str(data), "--no-progress", "--resume")
    assert status == 0


def test_first_participant_needs_a_study(tmp_path, capsys):
    status, _, err = _run(capsys, "prerun-ambiguity", "--participant", "01", "--backend",
                          "simulated", "--data", str(tmp_path), "--first-participant", "3")
    assert status == 2 and "needs --participants N" in err


def test_the_norm_column_is_labelled_for_the_protocol(tmp_path, capsys):
    status, out, _ = _run(capsys, "prerun-ambiguity", "--participant", "01", "--backend",
                          "simulated", "--data", str(tmp_path / "a"), "--no-progress")
    assert status == 0
    assert "(coherent - incoherent) / (coherent + incoherent)" in out
    assert "Fig. 3.4" not in out  # the thesis's index is the auditory one
    status, out, _ = _run(capsys, "context-visual-on-auditory", "--participants", "1",
                          "--data", str(tmp_path / "b"), "--no-progress")
    assert status == 0
    assert "(%Left - %Right) / (%Left + %Right)" in " ".join(out.split())
    assert "Fig. 3.4" in out


def test_a_protocol_file_that_is_not_text_is_one_line(tmp_path, capsys):
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00kind")
    status, _, err = _run(capsys, str(binary), "--participant", "01", "--backend",
                          "simulated", "--data", str(tmp_path / "data"))
    assert status == 2 and "bin.toml" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("flags, named", [
    (["--time-scale", "3"], "--time-scale"),
    (["--replay-from", "x"], "--replay-from"),
    (["--replay-participant", "02"], "--replay-participant"),
    (["--replay-session", "2"], "--replay-session"),
    (["--fsync"], "--fsync"),
    (["--first-participant", "1"], "--first-participant"),
])
def test_a_free_viewing_session_refuses_options_it_would_ignore(tmp_path, capsys, flags,
                                                                named):
    data = tmp_path / "data"
    status, _, err = _run(capsys, "free-viewing-vr", "--participant", "01", "--data",
                          str(data), *flags)
    assert status == 2 and named in err and "do(es) not apply to a free-viewing session" in err
    assert _nothing_recorded(data)


@pytest.fixture(autouse=True)
def _scripted_person():
    """A backend a person would use, without a window: answers A throughout."""
    from impep.experiments.backends import BackendBase, register_backend
    from impep.experiments.responses import ResponseTimeline

    class Scripted(BackendBase):
        name = "scripted-person"

        def present(self, trial, stimulus):
            return ResponseTimeline.from_intervals([(0.0, stimulus.duration_s, "A")],
                                                   stimulus.duration_s)

    register_backend("scripted-person", lambda context, options: Scripted(), replace=True)


def test_labels_too_long_for_file_names_and_an_empty_data_folder_leave_no_trace(tmp_path):
    """A failed start writes nothing: a 200-character participant, a 300-character session,
    ``--data ''`` (which would be the current folder)."""
    import subprocess
    import sys

    from impep.analysis.schema import MAX_LABEL_LENGTH

    def impep(*args):
        return subprocess.run([sys.executable, "-m", "impep.experiments.cli", "run",
                               "prerun-ambiguity", "--backend", "simulated", *args],
                              cwd=tmp_path, capture_output=True, text=True, timeout=300)

    data = tmp_path / "data"
    for args, word in (
            (["--participant", "a" * 200, "--data", str(data)], "participant label"),
            (["--participant", "01", "--session", "b" * 300, "--data", str(data)],
             "session label"),
            (["--participant", "01", "--data", ""], "--data")):
        out = impep(*args)
        assert out.returncode == 2, out.stderr
        assert word in out.stderr and "Traceback" not in out.stderr
        assert len(out.stderr.strip().splitlines()) <= 10  # usage + one error line at most
        assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing written anywhere
    ok = impep("--participant", "c" * MAX_LABEL_LENGTH, "--data", str(data), "--no-progress")
    assert ok.returncode == 0, ok.stderr
    longest = max(len(p.name) for p in data.rglob("*"))
    assert longest < 200  # the longest name impep wrote, with a label of the longest length
