"""``impep view``: summary of the recording, viewer spawned with a display, advice without."""

from __future__ import annotations

import numpy as np
import pytest

from impep.experiments import cli
from impep.experiments.commands import view
from impep.models.bvm import BVMConfig
from impep.reports.rerun_log import RerunLogger

CFG = BVMConfig(n_distance=3, rho_min=1.0, rho_max=2.0, d_theta_deg=30, d_phi_deg=30)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("view") / "out.rrd"
    occupancy = np.full(CFG.shape, 0.2)
    occupancy[1, 6, 3] = 0.9
    with RerunLogger(path, CFG, map_interval_s=0.0) as rec:
        for step in range(4):
            rec.log_step(0.1 * step, occupancy, timings={"bvm": 1.0})
    return path


def test_missing_file_exits_2_with_the_path(tmp_path, capsys):
    missing = tmp_path / "nothing.rrd"
    assert cli.main(["view", str(missing)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("impep view: error:") and "recording not found" in err
    assert str(missing) in err and "Traceback" not in err


def test_a_file_that_is_not_a_recording_exits_2(tmp_path, capsys):
    junk = tmp_path / "junk.rrd"
    junk.write_text("hello")
    assert cli.main(["view", str(junk)]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_without_display_it_says_how_to_open_the_file(recording, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(view.sys, "platform", "linux")

    def no_spawn(*a, **k):  # pragma: no cover - must not be called
        raise AssertionError("the viewer must not be started without a display")

    monkeypatch.setattr(view.subprocess, "Popen", no_spawn)
    assert cli.main(["view", str(recording)]) == 0
    out = capsys.readouterr().out
    assert "4 time points" in out and "world/map/occupied" in out
    assert "no display" in out and f"{recording}" in out and "--web-viewer" in out


def test_with_display_it_spawns_the_viewer_detached(recording, monkeypatch, capsys):
    monkeypatch.setenv("DISPLAY", ":99")
    calls = []

    class FakeProcess:
        pid = 4242

        def __init__(self, argv, **kwargs):
            calls.append((argv, kwargs))

    monkeypatch.setattr(view.subprocess, "Popen", FakeProcess)
    monkeypatch.setattr(view, "viewer_executable", lambda: "/opt/rerun/bin/rerun")
    assert cli.main(["view", str(recording)]) == 0
    (argv, kwargs), = calls
    assert argv == ["/opt/rerun/bin/rerun", str(recording)]
    assert kwargs["start_new_session"] is True
    assert "pid 4242" in capsys.readouterr().out


def test_no_spawn_only_summarises(recording, monkeypatch, capsys):
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr(view.subprocess, "Popen", None)
    assert cli.main(["view", str(recording), "--no-spawn"]) == 0
    assert "--no-spawn" in capsys.readouterr().out


def test_viewer_executable_is_the_installed_one():
    exe = view.viewer_executable()
    assert exe is not None and exe.endswith("rerun")
