"""The virtual-room scene schema: a validated description of a room and what is in it.

One scene drives a human free-viewing trial (thesis sec. 6.2.1, Figs 6.1-6.2) and a simulated
IMPEP run (the ch. 4-5 scenarios), so robot and person see and hear the same world. A scene is
a room (an axis-aligned box with textured walls, floor and ceiling), static or moving objects
(boxes, spheres, cylinders, ellipsoids), people (an articulated ellipsoid body with a face-like
textured head), sound sources attached to objects or people with their signals and on/off
schedules, the acoustics, and the base pose of the observing head.

Scenes are pydantic models (frozen, unknown fields rejected) and load from TOML with
:func:`load_scene`; every invalid field raises :class:`impep.models.errors.ConfigError` naming the
field (``objects[1].radius``), the value and the rule. Units are SI; angles in a field whose
name ends in ``_deg`` are degrees. Coordinates are in the room's world frame (X left, Y up,
Z forward, metres; :mod:`impep.stimuli.vr.pose`).

A minimal scene file::

    name = "my-room"
    duration_s = 20

    [room]
    min_corner = [-3.0, 0.0, -1.5]
    max_corner = [3.0, 3.0, 5.5]

    [[people]]
    name = "talker"
    position = [0.6, 0.0, 1.8]      # the floor point under the person

    [[sources]]
    name = "voice"
    attach = "talker"               # at the talker's mouth
    signal = { kind = "speech", voice = "male" }
    level_db_spl = 65.0             # at 1 m
    schedule = [[1.0, 4.0], [6.0, 9.0]]

Examples
--------
>>> scene = scene_from_dict({"people": [{"name": "p", "position": [0.5, 0.0, 2.0]}]})
>>> scene.people[0].height_m, scene.room.max_corner
(1.75, (3.0, 3.0, 5.5))
>>> scene_from_dict({"objects": [{"name": "b", "shape": "sphere", "position": [0, 1, 2],
...                                "radius": -1}]})
Traceback (most recent call last):
...
impep.models.errors.ConfigError: scene: objects[0].radius: Input should be greater than 0 (got -1)
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from impep.models.errors import ConfigError

__all__ = [
    "Vec3",
    "Material",
    "Trajectory",
    "BoxObject",
    "SphereObject",
    "CylinderObject",
    "EllipsoidObject",
    "SceneObject",
    "Person",
    "SpeechSignal",
    "ToneSignal",
    "NoiseSignal",
    "WavSignal",
    "Signal",
    "SoundSource",
    "Acoustics",
    "Room",
    "HeadSpec",
    "Scene",
    "load_scene",
    "scene_from_dict",
    "scene_to_toml",
]

Vec3 = tuple[float, float, float]
RGB = tuple[
    Annotated[float, Field(ge=0.0, le=1.0)],
    Annotated[float, Field(ge=0.0, le=1.0)],
    Annotated[float, Field(ge=0.0, le=1.0)],
]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Material(_Model):
    """Surface appearance: a procedural pattern between two colours.

    Attributes
    ----------
    pattern : str
        ``"noise"`` (fractal value noise), ``"checker"``, ``"stripes"``, ``"plain"``, or
        ``"face"`` (the photographic face of ``skimage.data.astronaut()`` on the front of a
        head; hair-coloured noise elsewhere).
    colour, colour2 : tuple of float
        Linear RGB in [0, 1]; the pattern value 1 gives ``colour``, 0 gives ``colour2``
        (default: ``colour`` at 35 % brightness).
    scale_m : float
        Feature size of the pattern in metres (checker square, stripe width, noise blob), > 0.
    noise : float
        Amount of fine value noise mixed over checker/stripes/plain, in [0, 1]: stereo matching
        needs texture everywhere (a plain or perfectly periodic surface is ambiguous).
    """

    pattern: Literal["noise", "checker", "stripes", "plain", "face"] = "noise"
    colour: RGB = (0.7, 0.7, 0.7)
    colour2: RGB | None = None
    scale_m: float = Field(default=0.05, gt=0.0, le=10.0)
    noise: float = Field(default=0.25, ge=0.0, le=1.0)


class Trajectory(_Model):
    """Waypoints walked at a constant speed.

    Attributes
    ----------
    waypoints : list of Vec3
        At least two world positions (metres) of the object's reference point.
    speed_m_s : float
        Speed along the polyline, m/s, > 0.
    start_s : float
        The object rests at the first waypoint until this time, seconds.
    dwell_s : float
        Pause at every waypoint after the first, seconds.
    mode : str
        ``"once"`` (stop at the last waypoint), ``"loop"`` (back to the first and again) or
        ``"pingpong"`` (back and forth).
    """

    waypoints: list[Vec3] = Field(min_length=2)
    speed_m_s: float = Field(gt=0.0, le=20.0)
    start_s: float = Field(default=0.0, ge=0.0)
    dwell_s: float = Field(default=0.0, ge=0.0)
    mode: Literal["once", "loop", "pingpong"] = "once"


class _Placed(_Model):
    name: str = Field(min_length=1)
    position: Vec3 | None = None
    trajectory: Trajectory | None = None

    @model_validator(mode="after")
    def _position_or_trajectory(self):
        if self.position is None and self.trajectory is None:
            raise ValueError("needs a position or a trajectory")
        if self.position is not None and self.trajectory is not None:
            if any(abs(a - b) > 1e-9 for a, b in zip(self.position, self.trajectory.waypoints[0],
                                                      strict=True)):
                raise ValueError("position must equal the first waypoint of the trajectory "
                                 "(or be left out)")
        return self


class _Shape(_Placed):
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    material: Material = Material()


class BoxObject(_Shape):
    """A box centred on ``position`` with full extents ``size`` (metres) along its own axes."""

    shape: Literal["box"] = "box"
    size: tuple[Annotated[float, Field(gt=0)], Annotated[float, Field(gt=0)],
                Annotated[float, Field(gt=0)]]


class SphereObject(_Shape):
    """A sphere of ``radius`` metres centred on ``position``."""

    shape: Literal["sphere"] = "sphere"
    radius: float = Field(gt=0.0)


class CylinderObject(_Shape):
    """A capped cylinder centred on ``position``, its axis along its own Y (vertical by default)."""

    shape: Literal["cylinder"] = "cylinder"
    radius: float = Field(gt=0.0)
    height: float = Field(gt=0.0)


class EllipsoidObject(_Shape):
    """An ellipsoid centred on ``position`` with semi-axes ``radii`` (metres) along its own axes."""

    shape: Literal["ellipsoid"] = "ellipsoid"
    radii: tuple[Annotated[float, Field(gt=0)], Annotated[float, Field(gt=0)],
                 Annotated[float, Field(gt=0)]]


SceneObject = Annotated[
    BoxObject | SphereObject | CylinderObject | EllipsoidObject, Field(discriminator="shape")
]


def _skin() -> Material:
    return Material(pattern="noise", colour=(0.85, 0.66, 0.55), colour2=(0.70, 0.50, 0.42),
                    scale_m=0.02, noise=0.2)


def _shirt() -> Material:
    return Material(pattern="stripes", colour=(0.25, 0.35, 0.70), colour2=(0.80, 0.80, 0.85),
                    scale_m=0.03, noise=0.35)


def _trousers() -> Material:
    return Material(pattern="noise", colour=(0.25, 0.22, 0.20), colour2=(0.10, 0.09, 0.08),
                    scale_m=0.02)


def _hair() -> Material:
    return Material(pattern="noise", colour=(0.45, 0.32, 0.18), colour2=(0.20, 0.13, 0.07),
                    scale_m=0.01)


class Person(_Placed):
    """A person: an articulated ellipsoid body with a face-like textured head.

    Attributes
    ----------
    position : Vec3
        The floor point under the person's centre (metres); or give a ``trajectory`` of such
        points (legs and arms swing while walking).
    height_m : float
        Standing height in metres, in [1.0, 2.2]; the head centre sits at ``0.93 * height_m``.
    facing : float or str
        ``"head"`` (turn toward the observing head, the default for talkers), ``"walking"``
        (along the direction of travel) or a yaw in degrees (0 faces world +Z, 90 faces +X).
    face : str
        ``"astronaut"`` (the photographic face, which OpenCV's frontal-face detector finds) or
        ``"plain"`` (skin texture only).
    skin, hair, shirt, trousers : Material
        Materials of the body parts.
    """

    height_m: float = Field(default=1.75, ge=1.0, le=2.2)
    facing: float | Literal["head", "walking"] = "head"
    face: Literal["astronaut", "plain"] = "astronaut"
    skin: Material = Field(default_factory=_skin)
    hair: Material = Field(default_factory=_hair)
    shirt: Material = Field(default_factory=_shirt)
    trousers: Material = Field(default_factory=_trousers)


class SpeechSignal(_Model):
    """Speech-like modulated noise: speech-shaped noise gated into syllables and phrases.

    ``voice`` sets the spectral tilt (``"male"`` or ``"female"``); ``syllable_rate_hz`` the mean
    syllable rate (about 4 per second in running speech); ``seed`` the random syllable pattern
    (default: derived from the scene seed and the source name).
    """

    kind: Literal["speech"] = "speech"
    voice: Literal["male", "female"] = "male"
    syllable_rate_hz: float = Field(default=4.0, gt=0.5, le=10.0)
    seed: int | None = None


class ToneSignal(_Model):
    """A pure tone of ``frequency_hz``."""

    kind: Literal["tone"] = "tone"
    frequency_hz: float = Field(gt=0.0, le=20000.0)


class NoiseSignal(_Model):
    """Stationary white or pink noise."""

    kind: Literal["noise"] = "noise"
    colour: Literal["white", "pink"] = "pink"
    seed: int | None = None


class WavSignal(_Model):
    """A WAV file the user gives (mono, or the first channel), looped when ``loop``.

    A relative ``path`` is resolved against the scene file's folder.
    """

    kind: Literal["wav"] = "wav"
    path: str = Field(min_length=1)
    loop: bool = True


Signal = Annotated[SpeechSignal | ToneSignal | NoiseSignal | WavSignal,
                   Field(discriminator="kind")]


class SoundSource(_Model):
    """A sound source: a signal, its level, its on/off schedule and where it is.

    Attributes
    ----------
    attach : str or None
        Name of an object or person carrying the source (a person's source sits at the mouth).
    offset : Vec3
        Offset from the attachment point in the carrier's own frame (metres).
    position : Vec3 or None
        World position when not attached.
    level_db_spl : float
        RMS sound pressure level at 1 m in free field while on, dB re 20 uPa, in [0, 130].
    schedule : list of (start_s, stop_s) or None
        Intervals in which the source is on; ``None`` means always on.
    ramp_s : float
        Raised-cosine onset/offset ramp at each schedule edge, seconds (no clicks).
    """

    name: str = Field(min_length=1)
    signal: Signal
    attach: str | None = None
    offset: Vec3 = (0.0, 0.0, 0.0)
    position: Vec3 | None = None
    level_db_spl: float = Field(default=65.0, ge=0.0, le=130.0)
    schedule: list[tuple[float, float]] | None = None
    ramp_s: float = Field(default=0.01, ge=0.0, le=1.0)

    @model_validator(mode="after")
    def _where(self):
        if (self.attach is None) == (self.position is None):
            raise ValueError("give exactly one of attach (an object or person name) or position")
        for start, stop in self.schedule or []:
            if not (0.0 <= start < stop):
                raise ValueError(f"schedule intervals need 0 <= start < stop, got "
                                 f"[{start}, {stop}]")
        return self


class Acoustics(_Model):
    """Sound propagation in the room.

    Attributes
    ----------
    speed_of_sound_m_s : float
        Speed of sound, m/s (343 at 20 degrees C).
    reflections : bool
        Add the six first-order image sources of the room's walls, floor and ceiling.
    wall_reflection : float
        Pressure reflection coefficient of the room surfaces, in [0, 1[.
    ambient_noise_db_spl : float or None
        Diffuse background noise at the ears (independent pink noise per ear), dB SPL, or None.
    hrir_file : str or None
        A SOFA file (``SimpleFreeFieldHRIR``) of measured head-related impulse responses to
        use instead of the spherical head; a relative path is resolved against the scene
        file's folder. Its sampling rate must be the microphones'.
    """

    speed_of_sound_m_s: float = Field(default=343.0, gt=100.0, le=2000.0)
    reflections: bool = False
    wall_reflection: float = Field(default=0.6, ge=0.0, lt=1.0)
    ambient_noise_db_spl: float | None = Field(default=30.0, ge=0.0, le=120.0)
    hrir_file: str | None = Field(default=None, min_length=1)


def _walls() -> Material:
    return Material(pattern="noise", colour=(0.82, 0.80, 0.74), colour2=(0.45, 0.44, 0.40),
                    scale_m=0.08)


def _floor() -> Material:
    return Material(pattern="checker", colour=(0.55, 0.45, 0.35), colour2=(0.30, 0.24, 0.18),
                    scale_m=0.3, noise=0.4)


def _ceiling() -> Material:
    return Material(pattern="noise", colour=(0.90, 0.90, 0.88), colour2=(0.70, 0.70, 0.68),
                    scale_m=0.15)


class Room(_Model):
    """An axis-aligned box room; the floor is at ``min_corner[1]``."""

    min_corner: Vec3 = (-3.0, 0.0, -1.5)
    max_corner: Vec3 = (3.0, 3.0, 5.5)
    walls: Material = Field(default_factory=_walls)
    floor: Material = Field(default_factory=_floor)
    ceiling: Material = Field(default_factory=_ceiling)

    @model_validator(mode="after")
    def _ordered(self):
        for axis, low, high in zip("XYZ", self.min_corner, self.max_corner, strict=True):
            if not high - low >= 0.5:
                raise ValueError(f"max_corner must exceed min_corner by >= 0.5 m along {axis}, "
                                 f"got {low} .. {high}")
        return self

    def contains(self, point, margin: float = 0.0) -> bool:
        """True if ``point`` lies inside the room, at least ``margin`` metres from every wall."""
        return all(lo + margin <= p <= hi - margin
                   for p, lo, hi in zip(point, self.min_corner, self.max_corner, strict=True))


class HeadSpec(_Model):
    """Base pose of the observing head (the IMPEP neck, or a subject's initial head pose)."""

    position: Vec3 = (0.0, 1.45, 0.0)
    pan_deg: float = Field(default=0.0, ge=-180.0, le=180.0)
    tilt_deg: float = Field(default=0.0, ge=-90.0, le=90.0)


class Scene(_Model):
    """A virtual room with its objects, people and sound sources (module docstring).

    Attributes
    ----------
    name, description : str
        Identification.
    duration_s : float
        Length of a run in this scene, seconds (schedules and trajectories may be shorter).
    seed : int
        Seed of every random element (textures, signals) not given its own.
    head : HeadSpec
        Base pose of the observing head.
    room : Room
    objects : list of SceneObject
    people : list of Person
    sources : list of SoundSource
    acoustics : Acoustics
    """

    name: str = "scene"
    description: str = ""
    duration_s: float = Field(default=60.0, gt=0.0, le=86400.0)
    seed: int = Field(default=0, ge=0)
    head: HeadSpec = HeadSpec()
    room: Room = Room()
    objects: list[SceneObject] = Field(default_factory=list)
    people: list[Person] = Field(default_factory=list)
    sources: list[SoundSource] = Field(default_factory=list)
    acoustics: Acoustics = Acoustics()

    @model_validator(mode="after")
    def _consistent(self):
        names: dict[str, str] = {}
        for group in ("objects", "people", "sources"):
            for index, item in enumerate(getattr(self, group)):
                if item.name in names:
                    raise ValueError(f"{group}[{index}].name {item.name!r} is already used by "
                                     f"{names[item.name]}; names must be unique")
                names[item.name] = f"{group}[{index}]"
        carriers = {item.name for item in [*self.objects, *self.people]}
        for index, source in enumerate(self.sources):
            if source.attach is not None and source.attach not in carriers:
                raise ValueError(f"sources[{index}].attach {source.attach!r} names no object or "
                                 f"person; known: {sorted(carriers)}")
            if source.position is not None and not self.room.contains(source.position):
                raise ValueError(f"sources[{index}].position {source.position} is outside the "
                                 f"room")
        if not self.room.contains(self.head.position, margin=0.05):
            raise ValueError(f"head.position {self.head.position} must lie inside the room, "
                             f">= 0.05 m from the walls")
        for group in ("objects", "people"):
            for index, item in enumerate(getattr(self, group)):
                points = [item.position] if item.trajectory is None else item.trajectory.waypoints
                for point in points:
                    if not self.room.contains(point):
                        where = "position" if item.trajectory is None else "trajectory.waypoints"
                        raise ValueError(f"{group}[{index}].{where} {point} is outside the room "
                                         f"{self.room.min_corner} .. {self.room.max_corner}")
        return self

    @field_validator("duration_s")
    @classmethod
    def _finite(cls, value: float) -> float:
        if not math.isfinite(value):
            raise ValueError("must be finite")
        return value

    def carrier(self, name: str):
        """The object or person called ``name``.

        Raises
        ------
        ConfigError
            If no object or person has that name.
        """
        for item in [*self.objects, *self.people]:
            if item.name == name:
                return item
        raise ConfigError(f"no object or person named {name!r} in scene {self.name!r}")


_KINDS = {"box", "sphere", "cylinder", "ellipsoid", "speech", "tone", "noise", "wav"}


def _location(loc: tuple[Any, ...]) -> str:
    parts: list[str] = []
    for index, item in enumerate(loc):
        if isinstance(item, int):
            parts.append(f"[{item}]")
            continue
        previous = loc[index - 1] if index else None
        if item in _KINDS and (isinstance(previous, int) or previous == "signal"):
            continue  # the discriminator tag pydantic puts into the location
        parts.append(("." if parts else "") + str(item))
    return "".join(parts)


def _config_error(error: ValidationError, origin: str) -> ConfigError:
    lines = []
    for item in error.errors(include_url=False):
        where = _location(tuple(item["loc"]))
        if item["type"] in ("union_tag_invalid", "union_tag_not_found"):
            tag = str(item.get("ctx", {}).get("discriminator", "")).strip("'")
            where = f"{where}.{tag}" if where else tag
        message = item["msg"].removeprefix("Value error, ")
        got = item.get("input")
        shown = "" if isinstance(got, dict) or where == "" else f" (got {got!r})"
        lines.append(f"{where}: {message}{shown}" if where else message)
    return ConfigError(f"{origin}: " + "; ".join(lines))


def scene_from_dict(data: dict[str, Any], *, origin: str = "scene") -> Scene:
    """Validate a scene given as a dictionary (the parsed TOML).

    Parameters
    ----------
    data : dict
        Scene fields (module docstring).
    origin : str
        Name used in error messages (a file path).

    Raises
    ------
    ConfigError
        Naming every invalid field, e.g. ``objects[1].radius``.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{origin}: a scene must be a table of fields, got {type(data).__name__}")
    try:
        return Scene.model_validate(data)
    except ValidationError as error:
        raise _config_error(error, origin) from None


def load_scene(path: str | Path) -> Scene:
    """Load and validate a scene TOML file.

    Relative WAV and SOFA paths in the file are resolved against the file's folder.

    Raises
    ------
    ConfigError
        If the file is missing, is not valid TOML, or has an invalid field (named).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise ConfigError(f"{path}: cannot read scene file ({error.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: not valid TOML: {error}") from None
    acoustics = data.get("acoustics")
    if isinstance(acoustics, dict) and isinstance(acoustics.get("hrir_file"), str):
        sofa = Path(acoustics["hrir_file"])
        if not sofa.is_absolute():
            acoustics["hrir_file"] = str((path.parent / sofa).resolve())
    for source in data.get("sources", []) if isinstance(data.get("sources"), list) else []:
        signal = source.get("signal") if isinstance(source, dict) else None
        if isinstance(signal, dict) and signal.get("kind") == "wav" and "path" in signal:
            wav = Path(str(signal["path"]))
            if not wav.is_absolute():
                signal["path"] = str((path.parent / wav).resolve())
    return scene_from_dict(data, origin=str(path))


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"cannot write the non-finite number {value!r} to TOML")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid TOML basic string
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        items = [f"{key} = {_toml_value(v)}" for key, v in value.items() if v is not None]
        return "{ " + ", ".join(items) + " }"
    raise ConfigError(f"cannot write {type(value).__name__} to TOML")


def scene_to_toml(scene: Scene) -> str:
    """The scene as a TOML document that :func:`load_scene` reads back to an equal scene.

    Use it to start a scene file from a built-in scenario:
    ``Path("my.toml").write_text(scene_to_toml(load_scenario("two-speakers")))``.

    Examples
    --------
    >>> scene = scene_from_dict({"people": [{"name": "p", "position": [0.5, 0.0, 2.0]}]})
    >>> scene_from_dict(tomllib.loads(scene_to_toml(scene))) == scene
    True
    """
    data = scene.model_dump(mode="json", exclude_none=True)
    lines = []
    for key, value in data.items():
        if not isinstance(value, dict | list):
            lines.append(f"{key} = {_toml_value(value)}")
    for key, value in data.items():
        if isinstance(value, dict):
            lines += ["", f"[{key}]"]
            lines += [f"{k} = {_toml_value(v)}" for k, v in value.items()]
    for key, value in data.items():
        if isinstance(value, list):
            for item in value:
                lines += ["", f"[[{key}]]"]
                lines += [f"{k} = {_toml_value(v)}" for k, v in item.items()]
    return "\n".join(lines) + "\n"
