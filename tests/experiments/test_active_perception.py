"""Active-perception sessions on the simulated head (experiments.active_perception; thesis
Fig. 4.5, Figs 4.14-4.15, sec. 5.4).

The behavioural runs use the session protocols with a coarser map (2 x 4 degree cells, 8
distances) and 7.5 Hz frames so that the suite stays within minutes; each run is shared by
the checks that read it (module-scoped fixtures).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from impep.experiments.active_perception import (
    FIXATION_COLUMNS,
    GAZE_COLUMNS,
    load_session,
    perception_config,
    read_tsv,
    replay_measurements,
    replay_run,
    run_active_session,
    session_names,
    simulated_rig,
    simulator_calibration,
)
from impep.hardware.sim import _head_rotations
from impep.models.errors import DeviceError, ProtocolError
from impep.models.exploration import entropy, entropy_gradient, frontier
from impep.stimuli.vr.pose import head_rotation, rotation_y

GRID = {"n_distance": 8, "rho_min": 1.0, "rho_max": 2.5, "d_theta_deg": 2.0, "d_phi_deg": 4.0,
        "epsilon": 0.002}
FAST = {"grid": GRID, "camera": {"rate_hz": 7.5}}


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("IMPEP_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "impep-cache"))
    yield
    mp.undo()


@pytest.fixture(scope="module")
def calibration(cache):
    return simulator_calibration(load_session("1").audio, seed=0)


def session(name, scenario, seconds, out, calibration, **changes):
    protocol = load_session(name, scenario=scenario, seconds=seconds, **{**FAST, **changes})
    rig = simulated_rig(protocol)
    config = perception_config(protocol,
                               calibration=calibration if protocol.stages.audition else None)
    return protocol, rig, config, run_active_session(protocol, rig, config, out, seconds=seconds)


def neck_truth(rig, cfg, name, map_offset):
    """Ground-truth cells of one person, in the map frame of ``map_offset``."""
    truth = rig.simulation.ground_truth_occupancy(cfg, frame="neck", objects=[name],
                                                  include_room=False)
    return np.roll(np.roll(truth, map_offset[0], axis=1), map_offset[1], axis=2)


# ------------------------------------------------------------------------------ protocols
def test_the_five_sessions_load_with_their_thesis_parameters():
    assert session_names() == [f"impep-session-{n}" for n in range(1, 6)]
    protocols = {p.session: p for p in map(load_session, session_names())}
    assert protocols[1].hierarchy.params().saliency["auditory"].beta == 0.01
    swapped = protocols[2].hierarchy.params().saliency
    assert (swapped["auditory"].beta, swapped["face"].beta) == (0.6, 0.01)
    assert protocols[3].hierarchy.params().levels == ("exploration", "auditory", "face",
                                                      "optical_flow", "ior")
    assert not protocols[3].hierarchy.params().exploration.is_uniform
    assert protocols[3].hierarchy.params().ior.is_uniform
    assert protocols[4].scenario == "walker" and protocols[4].stages.saliency == (
        "optical_flow",)
    assert protocols[5].hierarchy.params().saliency["face"].is_uniform
    assert load_session("2").name == "impep-session-2"


@pytest.mark.parametrize("text, field", [
    ('kind = "active-perception"\nname = "x"\nsession = 9\nscenario = "walker"\n', "session"),
    ('kind = "active-perception"\nname = "x"\nsession = 1\nscenario = "nowhere"\n',
     "scenario"),
    ('kind = "active-perception"\nname = "x"\nsession = 1\nscenario = "walker"\n'
     '[grid]\nd_theta_deg = 7\n', "grid"),
    ('kind = "active-perception"\nname = "x"\nsession = 1\nscenario = "walker"\n'
     '[hierarchy]\nlevels = {face = [1.0, -2.0]}\n', "hierarchy.levels"),
    ('kind = "trials"\nname = "x"\nsession = 1\nscenario = "walker"\n', "kind"),
    ('kind = "active-perception"\nname = "x"\nsession = 1\nscenario = "walker"\nbogus = 1\n',
     "bogus"),
    ("this is = not = toml", "TOML"),
])
def test_bad_session_files_name_file_field_and_reason(tmp_path, text, field):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ProtocolError) as error:
        load_session(path)
    message = str(error.value)
    assert str(path) in message and field in message


def test_missing_session_is_a_protocol_error():
    with pytest.raises(ProtocolError, match="shipped"):
        load_session("impep-session-77")


def test_simulated_microphone_rotations_match_the_pose_module():
    pan = np.linspace(-1.5, 1.5, 31)
    tilt = np.linspace(-0.7, 0.7, 31)
    expected = np.stack([head_rotation(p, q) for p, q in zip(pan, tilt, strict=True)])
    np.testing.assert_allclose(_head_rotations(pan, tilt), expected, atol=1e-15)
    axis = np.stack([rotation_y(p) @ np.array([-1.0, 0.0, 0.0]) for p in pan])
    np.testing.assert_allclose(np.stack([-np.cos(pan), 0 * pan, np.sin(pan)], -1), axis,
                               atol=1e-15)


# ---------------------------------------------------------------- session 1: two speakers
@pytest.fixture(scope="module")
def baseline(tmp_path_factory, calibration):
    out = tmp_path_factory.mktemp("baseline") / "run"
    return session("1", "two-speakers", 20.0, out, calibration)


@pytest.mark.slow
def test_baseline_fixates_both_speakers_within_20_seconds(baseline):
    _, _, _, result = baseline
    first = result.summary["first_fixation_s"]
    assert set(first) == {"speaker-left", "speaker-right"}
    assert all(t is not None and t <= 20.0 for t in first.values())
    assert result.summary["people_fixated"] == ["speaker-left", "speaker-right"]


@pytest.mark.slow
def test_baseline_map_carves_out_each_fixated_speaker(baseline):
    """P(O) > 0.7 at the speakers' true cells (ground truth from the scene).

    The BVM's prediction (eq. 2.12, uniform P(A) over the 7 antecedents) lets an unobserved
    object fade within a few steps, so each speaker is checked in the map saved at the end
    of a fixation on them (the snapshot taken at the next gaze shift), and the final map at
    the speaker it fixates.
    """
    protocol, rig, config, result = baseline
    snapshots = read_tsv(result.folder / "task-impepsession1_snapshots.tsv")
    carved = {}
    for n, fixation in enumerate(result.fixations[:-1]):
        name = fixation["target"]
        if name is None:
            continue
        with np.load(result.folder / snapshots[n + 1]["file"]) as data:
            occupancy, offset = data["occupancy"], tuple(data["map_offset"])
        truth = neck_truth(rig, config.bvm, name, offset)
        carved[name] = max(carved.get(name, 0), int((occupancy[truth] > 0.7).sum()))
    assert carved.get("speaker-left", 0) >= 10 and carved.get("speaker-right", 0) >= 10
    final = np.asarray(result.last_maps.occupancy)
    last = result.fixations[-1]["target"]
    if last is not None:
        truth = neck_truth(rig, config.bvm, last, result.last_maps.map_offset)
        assert (final[truth] > 0.7).sum() >= 10


@pytest.mark.slow
def test_baseline_logs_are_bids_style_tables_with_sidecars(baseline):
    _, _, config, result = baseline
    folder = result.folder
    gaze = read_tsv(folder / "task-impepsession1_gaze.tsv")
    assert list(gaze[0]) == list(GAZE_COLUMNS) and len(gaze) == 400
    sidecar = json.loads((folder / "task-impepsession1_gaze.json").read_text())
    assert set(sidecar) == set(GAZE_COLUMNS) and all("Description" in v for v in sidecar.values())
    fixations = read_tsv(folder / "task-impepsession1_fixations.tsv")
    assert list(fixations[0]) == list(FIXATION_COLUMNS)
    assert len(fixations) == sum(r["command"] == "1" for r in gaze) == len(result.fixations)
    snapshots = read_tsv(folder / "task-impepsession1_snapshots.tsv")
    assert len(snapshots) == len(fixations)
    with np.load(folder / snapshots[0]["file"]) as data:
        assert data["occupancy"].shape == config.bvm.shape
    timings = read_tsv(folder / "task-impepsession1_timings.tsv")
    assert all(float(r["total_ms"]) > 0 for r in timings)
    run = json.loads((folder / "run.json").read_text())
    assert run["seed"] == 0 and run["scenario"] == "two-speakers" and run["simulated"]
    assert {r["dominant"] for r in fixations} <= {"exploration", "auditory", "face",
                                                  "optical_flow", "ior", "n/a"}


# -------------------------------------------------------------------------------- replay
@pytest.mark.slow
def test_replay_reproduces_the_logged_gaze_sequence_exactly(tmp_path, calibration):
    protocol, rig, config, result = session("1", "two-speakers", 3.0, tmp_path / "run",
                                            calibration)
    del protocol, rig
    logged = read_tsv(tmp_path / "run" / "task-impepsession1_gaze.tsv")
    assert any(r["command"] == "1" for r in logged)
    # the recipe: the simulated head re-created and driven by the logged commands
    from_log, replayed = replay_run(tmp_path / "run", config)
    keys = ["onset", "cell_k", "cell_i", "cell_j", "command", "dominant", "log_posterior"]
    assert [[r[k] for k in keys] for r in replayed] == [[r[k] for k in keys] for r in from_log]


@pytest.mark.slow
def test_recorded_measurements_replay_through_perceive(tmp_path, calibration):
    protocol = load_session("1", scenario="two-speakers", seconds=1.5, **FAST)
    rig = simulated_rig(protocol)
    config = perception_config(protocol, calibration=calibration)
    result = run_active_session(protocol, rig, config, tmp_path / "run", record=True)
    maps = replay_measurements(tmp_path / "run", config)
    assert [m.gaze_cell for m in maps] == [
        (int(r["cell_k"]), int(r["cell_i"]), int(r["cell_j"])) for r in result.gaze]
    # the replayed pipeline decides the same gaze shifts, at the same steps, to the same
    # pan/tilt as the run logged them (gaze.tsv 'command' flags, commands.tsv rows)
    assert [m.command is not None for m in maps] == [bool(r["command"]) for r in result.gaze]
    logged = read_tsv(tmp_path / "run" / "task-impepsession1_commands.tsv")
    assert logged, "the 1.5 s run commanded no gaze shift: nothing to compare"
    replayed = [(m.t, *m.command) for m in maps if m.command is not None]
    np.testing.assert_array_equal(  # the TSV holds repr(float): exact
        np.asarray(replayed, dtype=float),
        np.asarray([[float(r[k]) for k in ("onset", "pan_rad", "tilt_rad")] for r in logged]))
    np.testing.assert_array_equal(np.asarray(maps[-1].occupancy),
                                  np.asarray(result.last_maps.occupancy))


# ----------------------------------------------------- Fig. 4.14: audio-only vs vision-only
@pytest.mark.slow
def test_audio_only_fixates_the_speaker_before_vision_only(tmp_path, calibration):
    """One speaker at 41 degrees, outside the cameras' 30-degree field of view (Fig. 4.14)."""
    times = {}
    for mode, stages in (("audio", {"vision": False, "saliency": []}),
                         ("vision", {"audition": False, "saliency": []})):
        _, _, _, result = session("3", "one-speaker", 10.0, tmp_path / mode, calibration,
                                  stages=stages)
        times[mode] = result.summary["first_fixation_s"]["speaker"]
    assert times["audio"] is not None and times["audio"] < 4.0
    assert times["vision"] is None or times["vision"] > times["audio"] + 1.0


# ----------------------------------------------------------------- session 2: the deadlock
@pytest.mark.slow
def test_swapped_priorities_deadlock_on_the_first_speakers_face(tmp_path, calibration):
    """Session 2: once a face catches the gaze, it never leaves that speaker, even while the
    other speaker talks (session-1 script: the left speaker talks from 7 to 11 s)."""
    _, _, _, result = session("2", "session-1", 13.0, tmp_path / "run", calibration)
    fixations = result.fixations
    caught = [n for n, f in enumerate(fixations) if f["dominant"] == "face" and f["target"]]
    assert caught, "no face caught the gaze"
    first = caught[0]
    speaker = fixations[first]["target"]
    assert fixations[first]["onset"] < 7.0
    # the closed loop is chaotic (one argmax decided otherwise on another CPU changes the
    # rest of the trajectory), so not every later fixation is asserted: the gaze stays on
    # that speaker at least 90 % of the time from then on (here 100 %: caught at 6.55 s, one
    # fixation to the end). Breaking the deadlock fails it: the other speaker's turn (7-11 s)
    # is at least 31 % of that time (4 of 13 s), whenever before 7 s the face caught the gaze
    later = fixations[first:]
    on = sum(f["duration"] for f in later if f["target"] == speaker)
    share = on / sum(f["duration"] for f in later)
    assert share >= 0.9, (share, [(f["onset"], f["target"]) for f in later])
    # the session runs to its end (13 s), after the other one's turn
    assert fixations[-1]["onset"] + fixations[-1]["duration"] == pytest.approx(13.0)


# ------------------------------------------------------------------ session 5: IoR only
@pytest.mark.slow
def test_ior_only_never_fixates_the_same_cell_twice_in_a_row(tmp_path):
    _, _, _, result = session("5", "session-1", 6.0, tmp_path / "run", None,
                              stages={"audition": False, "saliency": []})
    gaze = result.gaze
    decisions = [r for r in gaze if r["decision"]]
    assert len(decisions) >= 6
    assert all(r["command"] for r in decisions)   # every decision moves the gaze
    cells = [(r["cell_k"], r["neck_i"], r["neck_j"]) for r in decisions]
    assert all(a != b for a, b in zip(cells, cells[1:], strict=False))
    pans = [f["theta_deg"] for f in result.fixations]
    assert max(pans) - min(pans) > 60.0             # the gaze keeps moving across the range


# ---------------------------------------------------------- session 3: exploration only
@pytest.mark.slow
def test_exploration_only_visits_directions_of_high_entropy_gradient(tmp_path, calibration):
    protocol = load_session("3", scenario="session-1", seconds=4.0, **FAST)
    rig = simulated_rig(protocol)
    config = perception_config(protocol, calibration=calibration)
    from impep.experiments.active_perception import _drain_audio
    from impep.models.perception import Measurements, init_perception, perceive

    sim, state = rig.simulation, init_perception(config)
    chosen, typical = [], []
    for n in range(1, 81):
        sim.advance_to(n * 0.05)
        frame = sim.cameras.grab(0.0)
        m = Measurements(t=n * 0.05, frames=[frame] if frame else [],
                         audio=_drain_audio(sim.microphones), imu=sim.imu.read(0.0),
                         head=sim.head.state())
        state, maps = perceive(config, state, m)
        if maps.command is None:
            continue
        sim.head.command(*maps.command)
        _, magnitude = entropy_gradient(config.bvm, entropy(state.bvm))
        magnitude = np.asarray(magnitude)
        on_frontier = np.asarray(frontier(config.bvm, state.bvm))
        reachable = np.isfinite(np.asarray(maps.log_posterior))
        pool = magnitude[on_frontier & reachable]
        chosen.append(magnitude[maps.gaze_cell])
        typical.append(np.percentile(pool, 90))
    assert len(chosen) >= 4
    # the gaze goes to a frontier cell whose entropy gradient is in the top 10 per cent: at
    # least 80 % of the decisions (the closed loop is chaotic, so one decision taken
    # otherwise on another CPU is allowed; a gaze chosen regardless of the gradient is in
    # the top 10 % one time in ten)
    top = [bool(c >= t) for c, t in zip(chosen, typical, strict=True)]
    assert np.mean(top) >= 0.8, (top, chosen, typical)
    assert np.mean(chosen) > 0.3, chosen


# ------------------------------------------------------------------------ device failure
class _FailingCamera:
    """A camera that raises DeviceError from ``fail_at`` seconds on."""

    def __init__(self, inner, fail_at):
        self.inner, self.fail_at = inner, fail_at
        self.camera, self.rate_hz = inner.camera, inner.rate_hz
        self.info, self.stats = inner.info, inner.stats

    def grab(self, timeout):
        if self.inner.rig.clock.now() >= self.fail_at:
            raise DeviceError("camera unplugged", code=-4, device="stereo-camera sim")
        return self.inner.grab(timeout)


@pytest.mark.slow
def test_a_camera_that_fails_mid_run_leaves_a_logged_gap(tmp_path, calibration):
    protocol = load_session("1", scenario="two-speakers", seconds=2.0, **FAST)
    rig = simulated_rig(protocol)
    rig.cameras = _FailingCamera(rig.cameras, fail_at=1.0)
    config = perception_config(protocol, calibration=calibration)
    result = run_active_session(protocol, rig, config, tmp_path / "run")
    gaps = result.summary["device_gaps"]
    assert len(gaps) == 1 and gaps[0]["device"] == "stereo-camera"
    assert gaps[0]["from"] == pytest.approx(1.0) and "unplugged" in gaps[0]["error"]
    assert len(result.gaze) == 40                           # the loop ran to the end
    after = [r for r in result.gaze if r["onset"] > 1.0]
    assert all(r["vision"] == "0" for r in after) and any(r["sources"] > 0 for r in after)
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert run["summary"]["device_gaps"][0]["to"] == pytest.approx(2.0)
    assert math.isfinite(result.summary["loop_rate_hz"])
