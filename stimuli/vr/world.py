"""A scene compiled for evaluation at any time: solids, labels, people's bodies, source positions.

:class:`World` turns a validated :class:`~impep.stimuli.vr.scene.Scene` into what the renderer, the
ground-truth occupancy and the binaural renderer need at time ``t``: the list of convex
:class:`~impep.stimuli.vr.primitives.Primitive` solids (each object is one; each person is seven),
the
label of every solid (label 0 is the room, label ``k >= 1`` the k-th of ``objects`` then
``people``), and the world position of every sound source (vectorised over time, for
per-sample audio).

The body of a person
--------------------
Sizes scale with ``height_m / 1.75``. In the person's frame (X to the person's left, Y up,
Z to the front, origin at the floor point): head ellipsoid of semi-axes 7.5 x 10.5 x 9.5 cm
centred at 0.93 * height (the face on its front half), neck cylinder, torso ellipsoid
18 x 33 x 11 cm centred at 0.69 * height, two arm ellipsoids hanging from the shoulders and two
leg cylinders from the hips. While walking, legs swing by +-25 degrees about the hips in
antiphase with the arms (+-15 degrees), one stride per 1.3 * height/1.75 m travelled, so a
walker produces the limb motion that optical-flow saliency (sec. 5.3.1, session 4) responds to.
A person's sound source sits at the mouth, 9 cm in front of and 4 cm below the head centre.

Examples
--------
>>> from impep.stimuli.vr.scene import scene_from_dict
>>> world = World(scene_from_dict({"people": [{"name": "p", "position": [0.0, 0.0, 2.0]}],
...                                "sources": [{"name": "v", "attach": "p",
...                                             "signal": {"kind": "tone", "frequency_hz": 440}}]}))
>>> world.labels
['room', 'p']
>>> len(world.primitives(0.0))
7
>>> [round(float(c), 3) for c in world.source_position(world.scene.sources[0], 0.0)]
[0.0, 1.587, 1.91]
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .motion import Path, carrier_path, person_yaw
from .pose import head_rotation, rotation_x, rotation_y
from .primitives import Primitive
from .scene import (
    BoxObject,
    CylinderObject,
    EllipsoidObject,
    Material,
    Person,
    Scene,
    SoundSource,
    SphereObject,
)

__all__ = ["World", "BodyPart", "body_parts", "schedule_gain", "MOUTH_OFFSET"]

REFERENCE_HEIGHT_M = 1.75
MOUTH_OFFSET = np.array([0.0, -0.04, 0.09])  # from the head centre, person frame, metres
_STRIDE_M = 1.3
_LEG_SWING = np.radians(25.0)
_ARM_SWING = np.radians(15.0)


@dataclass(frozen=True)
class BodyPart:
    """One solid of the body model in the person's frame (before scaling by height)."""

    name: str
    kind: str
    joint: tuple[float, float, float]  # pivot (hip, shoulder) or centre, metres
    offset: tuple[float, float, float]  # centre relative to the pivot, metres
    size: tuple[float, float, float]
    material: str  # which Person material field
    swing: float = 0.0  # swing amplitude, radians, signed for antiphase


_BODY = (
    BodyPart("head", "ellipsoid", (0.0, 1.6275, 0.0), (0, 0, 0), (0.075, 0.105, 0.095), "skin"),
    BodyPart("neck", "cylinder", (0.0, 1.47, 0.0), (0, 0, 0), (0.05, 0.06, 0.05), "skin"),
    BodyPart("torso", "ellipsoid", (0.0, 1.20, 0.0), (0, 0, 0), (0.18, 0.33, 0.11), "shirt"),
    BodyPart("arm-left", "ellipsoid", (0.19, 1.43, 0.0), (0, -0.30, 0), (0.045, 0.32, 0.05),
             "shirt", -_ARM_SWING),
    BodyPart("arm-right", "ellipsoid", (-0.19, 1.43, 0.0), (0, -0.30, 0), (0.045, 0.32, 0.05),
             "shirt", _ARM_SWING),
    BodyPart("leg-left", "cylinder", (0.09, 0.93, 0.0), (0, -0.465, 0), (0.07, 0.465, 0.07),
             "trousers", _LEG_SWING),
    BodyPart("leg-right", "cylinder", (-0.09, 0.93, 0.0), (0, -0.465, 0), (0.07, 0.465, 0.07),
             "trousers", -_LEG_SWING),
)


def body_parts() -> tuple[BodyPart, ...]:
    """The seven solids of the body model (module docstring)."""
    return _BODY


@lru_cache(maxsize=4096)
def _texture_offset(*keys) -> np.ndarray:
    # Python's hash() is salted per process; CRC32 keeps renders identical across runs.
    code = zlib.crc32("/".join(str(k) for k in keys).encode())
    offset = np.array([(code & 0xFFFF) / 0xFFFF, (code >> 16) / 0xFFFF]) * 10.0
    offset.setflags(write=False)  # cached: shared by every call
    return offset


class World:
    """A scene ready to be evaluated at any time (module docstring).

    Parameters
    ----------
    scene : Scene
        A validated scene.
    """

    def __init__(self, scene: Scene):
        self.scene = scene
        self.carriers = [*scene.objects, *scene.people]
        self.labels = ["room", *[item.name for item in self.carriers]]
        self._paths: dict[str, Path] = {item.name: carrier_path(item) for item in self.carriers}
        self._label = {item.name: index + 1 for index, item in enumerate(self.carriers)}

    def label_of(self, name: str) -> int:
        """Label of the object or person ``name`` (0 is the room)."""
        if name == "room":
            return 0
        try:
            return self._label[name]
        except KeyError:
            from impep.models.errors import ConfigError

            raise ConfigError(f"no object or person named {name!r}; known: "
                              f"{self.labels}") from None

    def path(self, name: str) -> Path:
        """The motion path of an object's centre or a person's floor point."""
        return self._paths[name]

    # --------------------------------------------------------------------------- solids
    def primitives(self, t: float) -> list[Primitive]:
        """Every solid of the scene at time ``t`` (seconds)."""
        solids: list[Primitive] = []
        for item in self.carriers:
            if isinstance(item, Person):
                solids.extend(self._person(item, t))
            else:
                solids.append(self._object(item, t))
        return solids

    def _object(self, item, t: float) -> Primitive:
        path = self._paths[item.name]
        rotation = head_rotation(np.radians(item.yaw_deg), np.radians(item.pitch_deg),
                                 np.radians(item.roll_deg))
        if isinstance(item, BoxObject):
            kind, size = "box", np.asarray(item.size, float) / 2.0
        elif isinstance(item, SphereObject):
            kind, size = "ellipsoid", np.full(3, item.radius)
        elif isinstance(item, EllipsoidObject):
            kind, size = "ellipsoid", np.asarray(item.radii, float)
        elif isinstance(item, CylinderObject):
            kind, size = "cylinder", np.array([item.radius, item.height / 2.0, item.radius])
        else:  # pragma: no cover - the schema admits only the four shapes
            raise TypeError(f"unknown object {item!r}")
        return Primitive(kind, path.position(t), rotation, size, material=item.material,
                         label=self._label[item.name],
                         texture_offset=_texture_offset(self.scene.seed, item.name),
                         velocity=path.velocity(t))

    def person_frame(self, person: Person, t: float) -> tuple[np.ndarray, np.ndarray, float]:
        """Floor point, world-from-person rotation and body scale of ``person`` at ``t``."""
        path = self._paths[person.name]
        yaw = float(person_yaw(person, self.scene, t))
        return path.position(t), rotation_y(yaw), person.height_m / REFERENCE_HEIGHT_M

    def _person(self, person: Person, t: float) -> list[Primitive]:
        path = self._paths[person.name]
        feet, rotation, scale = self.person_frame(person, t)
        velocity = path.velocity(t)
        speed = float(np.hypot(velocity[0], velocity[2]))
        phase = 2.0 * np.pi * float(path.distance(t)) / (_STRIDE_M * scale)
        walking = min(1.0, speed / 0.5)
        label = self._label[person.name]
        solids = []
        for part in _BODY:
            joint = np.asarray(part.joint) * scale
            swing = rotation_x(part.swing * walking * np.sin(phase))
            centre_local = joint + swing @ (np.asarray(part.offset) * scale)
            part_rotation = rotation @ swing
            face = part.name == "head" and person.face == "astronaut"
            material = Material(pattern="face") if face else getattr(person, part.material)
            solids.append(Primitive(
                part.kind, feet + rotation @ centre_local, part_rotation,
                np.asarray(part.size) * scale, material=material, label=label,
                texture_offset=_texture_offset(self.scene.seed, person.name, part.name),
                velocity=velocity, back_material=person.hair if face else None,
            ))
        return solids

    # -------------------------------------------------------------------------- sources
    def source_position(self, source: SoundSource, t) -> np.ndarray:
        """World position(s) of a sound source at time(s) ``t``, shape ``t.shape + (3,)``.

        A source on a person sits at the mouth plus ``offset`` (person frame); on an object at
        its centre plus ``offset`` (object frame).
        """
        t = np.asarray(t, dtype=float)
        if source.attach is None:
            return np.broadcast_to(np.asarray(source.position, float), t.shape + (3,)).copy()
        item = self.scene.carrier(source.attach)
        base = self._paths[item.name].position(t)
        offset = np.asarray(source.offset, dtype=float)
        if isinstance(item, Person):
            scale = item.height_m / REFERENCE_HEIGHT_M
            yaw = person_yaw(item, self.scene, t)
            local = (np.array([0.0, _BODY[0].joint[1], 0.0]) + MOUTH_OFFSET) * scale + offset
            c, s = np.cos(yaw), np.sin(yaw)
            x = c * local[0] + s * local[2]
            z = -s * local[0] + c * local[2]
            return base + np.stack([x, np.full_like(x, local[1]), z], axis=-1)
        rotation = head_rotation(np.radians(item.yaw_deg), np.radians(item.pitch_deg),
                                 np.radians(item.roll_deg))
        return base + offset @ rotation.T


def schedule_gain(source: SoundSource, t) -> np.ndarray:
    """Gain in [0, 1] of a source's on/off schedule at times ``t`` (raised-cosine ramps).

    Examples
    --------
    >>> from impep.stimuli.vr.scene import SoundSource, ToneSignal
    >>> s = SoundSource(name="s", position=(0, 1, 1), signal=ToneSignal(frequency_hz=100),
    ...                 schedule=[(1.0, 2.0)], ramp_s=0.1)
    >>> schedule_gain(s, [0.5, 1.05, 1.5, 2.5]).round(3).tolist()
    [0.0, 0.5, 1.0, 0.0]
    """
    t = np.asarray(t, dtype=float)
    if source.schedule is None:
        return np.ones(t.shape)
    gain = np.zeros(t.shape)
    ramp = source.ramp_s
    for start, stop in source.schedule:
        if ramp > 0:
            rise = np.clip((t - start) / ramp, 0.0, 1.0)
            fall = np.clip((stop - t) / ramp, 0.0, 1.0)
            window = np.minimum(0.5 - 0.5 * np.cos(np.pi * rise), 0.5 - 0.5 * np.cos(np.pi * fall))
        else:
            window = ((t >= start) & (t < stop)).astype(float)
        gain = np.maximum(gain, window)
    return gain
