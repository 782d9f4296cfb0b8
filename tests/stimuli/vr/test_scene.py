"""Scene files, named scenarios and motion of things in a virtual room."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from impep.models.errors import ConfigError
from impep.stimuli.vr import load_scenario, load_scene, scenario_names, scene_from_dict
from impep.stimuli.vr.motion import Path, person_yaw
from impep.stimuli.vr.scenarios import speaker_azimuth_deg
from impep.stimuli.vr.scene import Trajectory
from impep.stimuli.vr.world import MOUTH_OFFSET, World

SCENE_TOML = """
name = "lab"
duration_s = 12
seed = 3

[room]
min_corner = [-2.0, 0.0, -1.0]
max_corner = [2.0, 2.8, 4.0]

[[objects]]
name = "ball"
shape = "sphere"
position = [0.3, 1.0, 2.0]
radius = 0.2
material = { pattern = "checker", scale_m = 0.05, colour = [0.9, 0.1, 0.1] }

[[people]]
name = "talker"
position = [-0.5, 0.0, 1.8]

[[sources]]
name = "voice"
attach = "talker"
signal = { kind = "speech", voice = "female" }
schedule = [[1.0, 3.0]]

[[sources]]
name = "radio"
position = [1.5, 1.0, 3.5]
signal = { kind = "wav", path = "clip.wav" }
"""


def test_a_scene_file_loads_with_its_fields_and_resolves_wav_paths(tmp_path):
    path = tmp_path / "lab.toml"
    path.write_text(SCENE_TOML)
    scene = load_scene(path)
    assert scene.name == "lab" and scene.seed == 3 and scene.duration_s == 12
    assert scene.objects[0].radius == 0.2 and scene.objects[0].material.pattern == "checker"
    assert scene.people[0].height_m == 1.75  # default
    assert scene.sources[0].signal.voice == "female"
    assert scene.sources[1].signal.path == str((tmp_path / "clip.wav").resolve())


@pytest.mark.parametrize(("patch", "field"), [
    ({"objects": [{"name": "b", "shape": "sphere", "position": [0, 1, 2], "radius": -1}]},
     "objects[0].radius"),
    ({"objects": [{"name": "b", "shape": "cone", "position": [0, 1, 2]}]}, "objects[0].shape"),
    ({"objects": [{"name": "b", "shape": "box", "position": [0, 1, 2], "size": [1, 1, 1],
                   "colour": [1, 0, 0]}]}, "objects[0].colour"),
    ({"objects": [{"name": "b", "shape": "box", "position": [0, 1, 9], "size": [1, 1, 1]}]},
     "objects[0].position"),
    ({"people": [{"name": "p", "position": [0, 0, 2], "height_m": 3.0}]}, "people[0].height_m"),
    ({"people": [{"name": "p", "position": [0, 0, 2], "shirt": {"scale_m": 0}}]},
     "people[0].shirt.scale_m"),
    ({"people": [{"name": "p", "trajectory": {"waypoints": [[0, 0, 1]], "speed_m_s": 1}}]},
     "people[0].trajectory.waypoints"),
    ({"sources": [{"name": "s", "position": [0, 1, 1], "signal": {"kind": "tone",
                                                                 "frequency_hz": -5}}]},
     "sources[0].signal.frequency_hz"),
    ({"sources": [{"name": "s", "attach": "nobody", "signal": {"kind": "tone",
                                                              "frequency_hz": 100}}]},
     "sources[0].attach"),
    ({"sources": [{"name": "s", "position": [0, 1, 1], "level_db_spl": 200,
                   "signal": {"kind": "noise"}}]}, "sources[0].level_db_spl"),
    ({"room": {"min_corner": [0, 0, 0], "max_corner": [0.2, 3, 3]}}, "max_corner"),
    ({"duration_s": 0}, "duration_s"),
    ({"head": {"position": [0, 1.5, 50]}}, "head.position"),
    ({"acoustics": {"wall_reflection": 1.5}}, "acoustics.wall_reflection"),
])
def test_bad_fields_are_rejected_with_the_field_named(patch, field):
    with pytest.raises(ConfigError) as error:
        scene_from_dict(patch)
    assert field in str(error.value)


def test_bad_toml_and_missing_files_are_config_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scene(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_scene(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="already used"):
        scene_from_dict({"objects": [{"name": "x", "shape": "sphere", "position": [0, 1, 1],
                                      "radius": 0.1}], "people": [{"name": "x",
                                                                   "position": [0, 0, 2]}]})


def test_every_named_scenario_builds_and_unknown_names_are_rejected():
    assert scenario_names() == ["cocktail-party", "one-speaker", "session-1", "three-speakers",
                                "two-speakers", "walker"]
    for name in scenario_names():
        scene = load_scenario(name)
        assert scene.name == name and scene.people
    with pytest.raises(ConfigError, match="unknown scenario"):
        load_scenario("four-speakers")
    with pytest.raises(ConfigError, match="unexpected keyword"):
        load_scenario("walker", colour="red")


@pytest.mark.parametrize(("name", "azimuths"), [
    ("one-speaker", {"speaker": 41.0}),
    ("two-speakers", {"speaker-left": 22.0, "speaker-right": -14.0}),
    ("three-speakers", {"speaker-left": 18.0, "speaker-centre": -2.0, "speaker-right": -35.0}),
])
def test_speakers_stand_at_the_thesis_azimuths_inside_the_personal_space(name, azimuths):
    scene = load_scenario(name)
    world = World(scene)
    head = np.asarray(scene.head.position)
    for person, azimuth in azimuths.items():
        assert speaker_azimuth_deg(scene, person) == pytest.approx(azimuth, abs=1e-9)
        source = next(s for s in scene.sources if s.attach == person)
        mouth = world.source_position(source, 0.0)
        assert 1.0 < np.linalg.norm(mouth - head) < 2.5  # the BVM horopter of Figs 4.13-4.16


def test_session_1_left_speaker_walks_and_talks_the_right_one_stays():
    scene = load_scenario("session-1")
    before = speaker_azimuth_deg(scene, "speaker-left", 10.0)
    after = speaker_azimuth_deg(scene, "speaker-left", 30.0)
    assert before == pytest.approx(30.0) and after == pytest.approx(50.0)
    assert speaker_azimuth_deg(scene, "speaker-right", 0.0) == pytest.approx(
        speaker_azimuth_deg(scene, "speaker-right", 30.0))
    voice_left = next(s for s in scene.sources if s.attach == "speaker-left")
    assert any(start <= 15.0 < stop for start, stop in voice_left.schedule)  # talks walking


def test_cocktail_party_background_talkers_are_outside_the_cameras_field_of_view():
    from impep.models.camera import StereoCameraModel

    scene = load_scenario("cocktail-party")
    half_fov = np.degrees(StereoCameraModel().horizontal_fov) / 2
    background = [p.name for p in scene.people if p.name.startswith("talker")]
    assert len(background) == 4
    for name in background:
        assert abs(speaker_azimuth_deg(scene, name)) > half_fov + 15
    assert abs(speaker_azimuth_deg(scene, "speaker")) < half_fov
    assert scene.acoustics.reflections


def test_walker_crosses_the_horopter_back_and_forth_facing_the_way_he_walks():
    scene = load_scenario("walker")
    person = scene.people[0]
    times = np.linspace(0, 20, 401)
    azimuths = [speaker_azimuth_deg(scene, "walker", t) for t in times]
    assert max(azimuths) == pytest.approx(35.0, abs=1e-6)
    assert min(azimuths) == pytest.approx(-35.0, abs=1e-6)
    path = World(scene).path("walker")
    moving = np.linalg.norm(path.velocity(times), axis=1) > 0
    velocity = path.velocity(times[moving])
    yaw = person_yaw(person, scene, times[moving])
    np.testing.assert_allclose(np.sin(yaw), velocity[:, 0] / np.linalg.norm(velocity, axis=1),
                               atol=1e-12)


def test_trajectory_modes_once_loop_and_pingpong():
    square = [(0, 0, 0), (1, 0, 0), (1, 0, 1)]
    once = Path.from_trajectory(Trajectory(waypoints=square, speed_m_s=1.0, start_s=1.0))
    loop = Path.from_trajectory(Trajectory(waypoints=square, speed_m_s=1.0, mode="loop"))
    ping = Path.from_trajectory(Trajectory(waypoints=square, speed_m_s=1.0, mode="pingpong",
                                           dwell_s=0.5))
    np.testing.assert_allclose(once.position([0.0, 1.5, 2.5, 10.0]),
                               [[0, 0, 0], [0.5, 0, 0], [1, 0, 0.5], [1, 0, 1]])
    assert loop.period == pytest.approx(2 + np.sqrt(2))
    np.testing.assert_allclose(loop.position(loop.period + 0.5), [0.5, 0, 0])
    # pingpong with dwells: out (1 s, dwell, 1 s, dwell) and back (1 s, dwell, 1 s, dwell)
    assert ping.period == pytest.approx(6.0)
    np.testing.assert_allclose(ping.position([1.2, 2.75, 3.25, 4.2, 6.0 + 0.5]),
                               [[1, 0, 0], [1, 0, 1], [1, 0, 0.75], [1, 0, 0], [0.5, 0, 0]])
    np.testing.assert_allclose(once.velocity([0.5, 1.5, 2.5, 5.0]),
                               [[0, 0, 0], [1, 0, 0], [0, 0, 1], [0, 0, 0]])
    assert once.distance(10.0) == pytest.approx(2.0)
    assert loop.distance(2 * loop.period) == pytest.approx(2 * (2 + np.sqrt(2)))


@given(st.floats(0.2, 3.0), st.floats(-np.pi, np.pi))
def test_a_speaker_facing_the_head_has_the_mouth_on_the_line_to_the_head(distance, azimuth):
    feet = [distance * np.sin(azimuth), 0.0, distance * np.cos(azimuth)]
    feet[2] = float(np.clip(feet[2], -1.4, 5.4))
    scene = scene_from_dict({"people": [{"name": "p", "position": feet}],
                             "sources": [{"name": "v", "attach": "p",
                                          "signal": {"kind": "tone", "frequency_hz": 300}}]})
    world = World(scene)
    mouth = world.source_position(scene.sources[0], 0.0)
    head = np.asarray(scene.head.position)
    to_head = (head - np.asarray(feet))[[0, 2]]
    to_mouth = (mouth - np.asarray(feet))[[0, 2]]
    # the mouth is MOUTH_OFFSET[2] in front of the body axis, toward the head
    assert np.linalg.norm(to_mouth) == pytest.approx(MOUTH_OFFSET[2], rel=1e-9)
    cross = to_head[0] * to_mouth[1] - to_head[1] * to_mouth[0]
    assert cross == pytest.approx(0.0, abs=1e-9)
    assert np.dot(to_head, to_mouth) > 0


@pytest.mark.parametrize("name", scenario_names())
def test_every_scenario_round_trips_through_a_toml_file(name, tmp_path):
    from impep.stimuli.vr.scene import scene_to_toml

    scene = load_scenario(name)
    path = tmp_path / f"{name}.toml"
    path.write_text(scene_to_toml(scene))
    assert load_scene(path) == scene
