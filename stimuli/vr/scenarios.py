"""The thesis's scenarios as named virtual rooms (thesis secs 2.3.3, 4.3, 5.4; Figs 2.8, 2.19,
4.13-4.16, 5.9-5.13).

Each scenario is built in code from a few parameters (so a user can move a speaker with a
keyword) and validated like a scene file; :func:`scenario_names` lists them and
:func:`load_scenario` builds one. The observing head (the IMPEP "neck") sits at the world
origin, 1.45 m above the floor, looking along +Z, so a speaker's azimuth is measured "relative
to the Z axis, which defines the frontal heading respective to the IMPEP neck" (Fig. 4.14
caption), positive to the left. Speakers stand in the "personal space" of the BVMs of
Figs 4.13-4.16 (rho in 1-2.5 m) unless stated, in a cluttered lab (tables, shelves, cabinets,
boxes, a plant). Distances below are horizontal, from the head to the speaker's body axis.

================  ==============================================================================
name              content
================  ==============================================================================
one-speaker       a male speaker calling out at 41 deg, 1.6 m (Fig. 4.14a; Fig. 4.13 gives
                  about 30 deg: ``azimuth_deg=30``); 1.5 s calls every 3 s
two-speakers      two male speakers in dialogue at +22 deg (left, 1.7 m) and -14 deg (right,
                  1.9 m) (Fig. 4.15); the right one speaks first
three-speakers    three male speakers at +18, -2 and -35 deg (Fig. 4.16); the right one (-35)
                  first, then the left (+18), then the centre
session-1         the two-speaker script of Figs 5.9-5.10 (reconstructed: the figure's script is
                  not in the text): speakers at -20 deg (right, 1.8 m) and +30 deg (left,
                  1.7 m) take turns; at 14 s the left speaker walks, talking, to +50 deg,
                  1.5 m, the only speaker who walks (sec. 5.4)
walker            one silent person walking back and forth across the horopter at 2 m between
                  +35 and -35 deg at 0.7 m/s, facing the way he walks (session 4, Fig. 5.13)
cocktail-party    a female speaker at -8 deg, 1.5 m, calling out every 3 s (Fig. 2.8), with
                  four background talkers 3-4 m away outside the cameras' field of view
                  (+75, +115, -100, +160 deg) and a spotlight on the left that is moved further
                  left at 10 s (Fig. 2.19); first-order wall reflections on
================  ==============================================================================

Examples
--------
>>> scenario_names()
['cocktail-party', 'one-speaker', 'session-1', 'three-speakers', 'two-speakers', 'walker']
>>> scene = load_scenario("two-speakers")
>>> [p.name for p in scene.people]
['speaker-left', 'speaker-right']
>>> round(speaker_azimuth_deg(scene, "speaker-right"), 6)
-14.0
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from impep.models.errors import ConfigError

from .scene import Scene, scene_from_dict

__all__ = ["scenario_names", "load_scenario", "scenario_builders", "speaker_azimuth_deg",
           "HEAD_HEIGHT_M"]

HEAD_HEIGHT_M = 1.45
_ROOM = {"min_corner": [-3.0, 0.0, -1.5], "max_corner": [3.0, 3.0, 5.5]}


def _floor_point(azimuth_deg: float, distance_m: float) -> list[float]:
    theta = np.radians(azimuth_deg)
    return [float(distance_m * np.sin(theta)), 0.0, float(distance_m * np.cos(theta))]


def speaker_azimuth_deg(scene: Scene, name: str, t: float = 0.0) -> float:
    """Azimuth (deg, positive left) of a person's floor point seen from the scene's head."""
    from .motion import carrier_position

    where = carrier_position(scene.carrier(name), t)
    head = np.asarray(scene.head.position)
    return float(np.degrees(np.arctan2(where[0] - head[0], where[2] - head[2])))


def _material(pattern: str, colour, scale_m: float, **extra) -> dict[str, Any]:
    return {"pattern": pattern, "colour": list(colour), "scale_m": scale_m, **extra}


def _lab_clutter() -> list[dict[str, Any]]:
    """Furniture of a cluttered lab, kept clear of the speakers' places (within +-60 deg,
    1-2.6 m in front of the head) and of the head itself."""
    wood = _material("noise", (0.55, 0.38, 0.22), 0.06)
    grey = _material("noise", (0.55, 0.56, 0.60), 0.05)
    white = _material("noise", (0.85, 0.85, 0.82), 0.04)
    return [
        {"name": "bench-back", "shape": "box", "position": [0.0, 0.45, 5.1],
         "size": [3.0, 0.9, 0.7], "material": wood},
        {"name": "monitor", "shape": "box", "position": [-0.6, 1.15, 5.2],
         "size": [0.55, 0.4, 0.06], "material": _material("checker", (0.2, 0.2, 0.25), 0.05)},
        {"name": "crate", "shape": "box", "position": [0.7, 1.05, 5.0], "yaw_deg": 20,
         "size": [0.4, 0.3, 0.35], "material": _material("stripes", (0.8, 0.6, 0.2), 0.04)},
        {"name": "cabinet-left", "shape": "box", "position": [2.6, 0.9, 3.8],
         "size": [0.6, 1.8, 1.0], "material": grey},
        {"name": "shelf-right", "shape": "box", "position": [-2.7, 1.0, 2.5],
         "size": [0.5, 2.0, 1.6], "material": _material("checker", (0.6, 0.45, 0.3), 0.12)},
        {"name": "bin", "shape": "cylinder", "position": [-1.9, 0.25, 1.2], "radius": 0.18,
         "height": 0.5, "material": _material("stripes", (0.2, 0.5, 0.3), 0.03)},
        {"name": "table-left", "shape": "box", "position": [2.2, 0.37, 0.6],
         "size": [1.2, 0.74, 0.8], "material": wood},
        {"name": "box-on-table", "shape": "box", "position": [2.1, 0.9, 0.5], "yaw_deg": -15,
         "size": [0.35, 0.32, 0.3], "material": white},
        {"name": "pot", "shape": "cylinder", "position": [-2.2, 0.2, 4.6], "radius": 0.2,
         "height": 0.4, "material": _material("noise", (0.6, 0.3, 0.2), 0.03)},
        {"name": "plant", "shape": "ellipsoid", "position": [-2.2, 0.8, 4.6],
         "radii": [0.35, 0.45, 0.35], "material": _material("noise", (0.2, 0.55, 0.2), 0.04)},
    ]


def _scene(name: str, description: str, duration_s: float, people, sources, *,
           objects=None, seed: int = 0, acoustics=None, room=None) -> Scene:
    data = {
        "name": name,
        "description": description,
        "duration_s": duration_s,
        "seed": seed,
        "head": {"position": [0.0, HEAD_HEIGHT_M, 0.0]},
        "room": room or _ROOM,
        "objects": [*_lab_clutter(), *(objects or [])],
        "people": people,
        "sources": sources,
    }
    if acoustics is not None:
        data["acoustics"] = acoustics
    return scene_from_dict(data, origin=f"scenario {name!r}")


_SHIRTS = [
    _material("stripes", (0.25, 0.35, 0.70), 0.03, colour2=[0.80, 0.80, 0.85], noise=0.35),
    _material("noise", (0.70, 0.20, 0.15), 0.03, colour2=[0.35, 0.08, 0.06]),
    _material("checker", (0.20, 0.45, 0.25), 0.04, colour2=[0.85, 0.85, 0.75], noise=0.35),
    _material("noise", (0.75, 0.65, 0.30), 0.025, colour2=[0.30, 0.25, 0.10]),
]


def _speaker(name: str, azimuth_deg: float, distance_m: float, **extra) -> dict[str, Any]:
    # each person gets a different shirt (by a stable hash of the name)
    shirt = _SHIRTS[sum(map(ord, name)) % len(_SHIRTS)]
    return {"name": name, "position": _floor_point(azimuth_deg, distance_m), "shirt": shirt,
            **extra}


def _voice(name: str, speaker: str, schedule, *, voice: str = "male",
           level_db_spl: float = 65.0) -> dict[str, Any]:
    return {"name": name, "attach": speaker, "signal": {"kind": "speech", "voice": voice},
            "level_db_spl": level_db_spl, "schedule": [list(s) for s in schedule]}


def _calls(start: float, on: float, period: float, duration: float) -> list[tuple[float, float]]:
    out, t = [], start
    while t + on <= duration:
        out.append((round(t, 6), round(t + on, 6)))
        t += period
    return out


def one_speaker(*, azimuth_deg: float = 41.0, distance_m: float = 1.6,
                duration_s: float = 40.0, seed: int = 0) -> Scene:
    """A male speaker calling out (Figs 4.13-4.14)."""
    people = [_speaker("speaker", azimuth_deg, distance_m)]
    sources = [_voice("voice", "speaker", _calls(1.0, 1.5, 3.0, duration_s))]
    return _scene("one-speaker", "one male speaker calling out in a cluttered lab "
                  "(thesis Figs 4.13-4.14)", duration_s, people, sources, seed=seed)


def _turns(speakers: list[str], first: float, turn: float, gap: float, duration: float):
    schedule: dict[str, list[tuple[float, float]]] = {s: [] for s in speakers}
    t, k = first, 0
    while t + turn <= duration:
        schedule[speakers[k % len(speakers)]].append((round(t, 6), round(t + turn, 6)))
        t += turn + gap
        k += 1
    return schedule


def two_speakers(*, azimuths_deg: tuple[float, float] = (22.0, -14.0),
                 distances_m: tuple[float, float] = (1.7, 1.9), duration_s: float = 40.0,
                 seed: int = 0) -> Scene:
    """Two male speakers in dialogue (Fig. 4.15); the right one speaks first."""
    names = ["speaker-left", "speaker-right"]
    people = [_speaker(n, a, d) for n, a, d in zip(names, azimuths_deg, distances_m,
                                                   strict=True)]
    turns = _turns(["speaker-right", "speaker-left"], 1.0, 3.0, 1.0, duration_s)
    sources = [_voice(f"voice-{n.split('-')[1]}", n, turns[n]) for n in names]
    return _scene("two-speakers", "two male speakers in dialogue at +22 and -14 deg "
                  "(thesis Fig. 4.15)", duration_s, people, sources, seed=seed)


def three_speakers(*, azimuths_deg: tuple[float, float, float] = (18.0, -2.0, -35.0),
                   distances_m: tuple[float, float, float] = (1.7, 1.9, 1.6),
                   duration_s: float = 45.0, seed: int = 0) -> Scene:
    """Three male speakers in dialogue (Fig. 4.16): right, then left, then centre."""
    names = ["speaker-left", "speaker-centre", "speaker-right"]
    people = [_speaker(n, a, d) for n, a, d in zip(names, azimuths_deg, distances_m,
                                                   strict=True)]
    turns = _turns(["speaker-right", "speaker-left", "speaker-centre"], 1.0, 3.0, 1.0,
                   duration_s)
    sources = [_voice(f"voice-{n.split('-')[1]}", n, turns[n]) for n in names]
    return _scene("three-speakers", "three male speakers in dialogue at +18, -2 and -35 deg "
                  "(thesis Fig. 4.16)", duration_s, people, sources, seed=seed)


def session_1(*, duration_s: float = 36.0, seed: int = 0) -> Scene:
    """The two-speaker acting script of Experimental Session 1 (Figs 5.9-5.10, reconstructed)."""
    start = _floor_point(30.0, 1.7)
    end = _floor_point(50.0, 1.5)
    people = [
        _speaker("speaker-right", -20.0, 1.8),
        {"name": "speaker-left", "trajectory": {"waypoints": [start, end], "speed_m_s": 0.5,
                                                "start_s": 14.0}},
    ]
    sources = [
        _voice("voice-right", "speaker-right", [(2.0, 6.0), (11.5, 13.5), (25.0, 29.0)]),
        _voice("voice-left", "speaker-left", [(7.0, 11.0), (14.0, 20.0), (30.0, 34.0)]),
    ]
    return _scene("session-1", "two speakers taking turns; the left speaker walks to a new "
                  "place while talking at 14 s (thesis Figs 5.9-5.10, script reconstructed)",
                  duration_s, people, sources, seed=seed)


def walker(*, distance_m: float = 2.0, azimuths_deg: tuple[float, float] = (35.0, -35.0),
           speed_m_s: float = 0.7, duration_s: float = 30.0, seed: int = 0) -> Scene:
    """One person walking across the horopter (Experimental Session 4, Fig. 5.13)."""
    a = _floor_point(azimuths_deg[0], distance_m)
    b = _floor_point(azimuths_deg[1], distance_m)
    people = [{"name": "walker", "facing": "walking",
               "trajectory": {"waypoints": [a, b], "speed_m_s": speed_m_s, "start_s": 1.0,
                              "dwell_s": 1.0, "mode": "pingpong"}}]
    return _scene("walker", "one person walking back and forth across the horopter "
                  "(thesis session 4, Fig. 5.13)", duration_s, people, [], seed=seed)


def cocktail_party(*, duration_s: float = 30.0, seed: int = 0) -> Scene:
    """A speaker among background talkers outside the field of view (Figs 2.8, 2.19)."""
    room = {"min_corner": [-4.0, 0.0, -4.0], "max_corner": [4.0, 3.0, 5.5]}
    background = [(75.0, 3.2), (115.0, 3.0), (-100.0, 3.4), (160.0, 3.5)]
    people = [_speaker("speaker", -8.0, 1.5, height_m=1.65)]
    sources = [_voice("voice", "speaker", _calls(0.5, 1.2, 3.0, duration_s), voice="female",
                      level_db_spl=66.0)]
    for k, (azimuth, distance) in enumerate(background):
        name = f"talker-{k + 1}"
        people.append(_speaker(name, azimuth, distance, facing=float(azimuth + 90.0)))
        turns = _calls(0.3 + 0.7 * k, 2.0 + 0.5 * k, 3.1 + 0.6 * k, duration_s)
        sources.append(_voice(f"voice-{k + 1}", name, turns, level_db_spl=60.0))
    lamp = _floor_point(35.0, 1.4)
    moved = _floor_point(48.0, 1.4)
    objects = [
        {"name": "spotlight-stand", "shape": "cylinder", "radius": 0.03, "height": 1.6,
         "trajectory": {"waypoints": [[lamp[0], 0.8, lamp[2]], [moved[0], 0.8, moved[2]]],
                        "speed_m_s": 0.4, "start_s": 10.0},
         "material": _material("noise", (0.2, 0.2, 0.2), 0.02)},
        {"name": "spotlight", "shape": "sphere", "radius": 0.12,
         "trajectory": {"waypoints": [[lamp[0], 1.7, lamp[2]], [moved[0], 1.7, moved[2]]],
                        "speed_m_s": 0.4, "start_s": 10.0},
         "material": _material("checker", (0.9, 0.9, 0.8), 0.04)},
    ]
    return _scene("cocktail-party", "a female speaker calling out among background talkers "
                  "outside the field of view; a spotlight moved at 10 s (thesis Figs 2.8, "
                  "2.19)", duration_s, people, sources, objects=objects, seed=seed,
                  room=room, acoustics={"reflections": True, "ambient_noise_db_spl": 35.0})


_BUILDERS: dict[str, Callable[..., Scene]] = {
    "one-speaker": one_speaker,
    "two-speakers": two_speakers,
    "three-speakers": three_speakers,
    "session-1": session_1,
    "walker": walker,
    "cocktail-party": cocktail_party,
}


def scenario_builders() -> dict[str, Callable[..., Scene]]:
    """The builder function of every named scenario (keywords move speakers, set durations)."""
    return dict(_BUILDERS)


def scenario_names() -> list[str]:
    """Names of the built-in scenarios, sorted."""
    return sorted(_BUILDERS)


def load_scenario(name: str, **parameters) -> Scene:
    """Build a named scenario (optionally with keyword parameters of its builder).

    Raises
    ------
    ConfigError
        If the name is unknown (the message lists the names) or a parameter is not one the
        builder takes.
    """
    try:
        builder = _BUILDERS[name]
    except KeyError:
        raise ConfigError(f"unknown scenario {name!r}; choose one of {scenario_names()}") from None
    try:
        return builder(**parameters)
    except TypeError as error:
        raise ConfigError(f"scenario {name!r}: {error}") from None
