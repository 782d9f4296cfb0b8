"""The ``free-viewing-vr`` protocol of sec. 6.2.1: its schema, its loader and its trial list.

A sibling of the psychophysics schema (:mod:`impep.experiments.protocol`) and of the
active-perception one (:mod:`impep.experiments.active_perception`), on the same base model,
reader and error format; :mod:`impep.experiments.presentation.vr_trials` presents it (the
window, the gaze-following head, the recording).

Protocol file (``kind = "free-viewing-vr"``; every table refuses unknown fields):
``name``, ``task``, ``title``, ``description``, ``reference``, ``seed``, ``task_text``;
``[timing]`` ``fixation_s``, ``min_trial_s``, ``max_trial_s``, ``rest_between_trials_s``;
``[design]`` ``repetitions``, ``randomisation`` (``shuffle`` | ``none``);
``[display]`` ``preset``, ``render_width_px``, ``render_rate_hz``;
``[eye_tracker]`` ``kind`` (``mouse`` | ``replay``), ``rate_hz``, ``file`` (replay),
``recorded_eye``; ``[head]`` ``mode``, ``dead_zone_deg``, ``gain_per_s``, ``max_speed_deg_s``,
``pan_limit_deg``, ``tilt_limit_deg``; ``[response]`` ``end_key``;
``[instructions]`` ``text``, ``rest``, ``end``; ``[[trials]]`` ``scene`` (a table of
``[scenes]`` in the file, a :func:`impep.stimuli.vr.load_scenario` name, or a scene TOML path
relative to the protocol) and an optional ``task_text``; ``[scenes.<name>]`` inline scenes
(the :mod:`impep.stimuli.vr.scene` schema).

Examples
--------
>>> p = load_free_viewing_protocol("free-viewing-vr")
>>> p.kind, len(p.trials), p.response.end_key
('free-viewing-vr', 4, 'space')
>>> [t.scene for t in make_vr_trials(p, seed=1)] == [t.scene for t in make_vr_trials(p, 1)]
True
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field, PrivateAttr, ValidationError

from impep.analysis.schema import check_text
from impep.experiments.protocol import (
    ProtocolModel,
    read_protocol_file,
    resolve_protocol_path,
    validation_message,
)
from impep.models.errors import ConfigError, ImpepError, ProtocolError

__all__ = [
    "KIND",
    "FreeViewingProtocol",
    "VRTrial",
    "load_free_viewing_protocol",
    "is_free_viewing_protocol",
    "make_vr_trials",
    "resolve_scene",
    "protocol_relative_path",
]

KIND = "free-viewing-vr"


# --------------------------------------------------------------------------------------------
# The protocol


_Model = ProtocolModel  # the one base of every protocol schema


class VRTiming(_Model):
    """Trial timing: fixation, then the room until the end key (or the time limit)."""

    fixation_s: float = Field(1.0, ge=0.0, le=60.0)
    min_trial_s: float = Field(2.0, ge=0.0, le=3600.0)
    max_trial_s: float = Field(180.0, gt=0.0, le=7200.0)
    rest_between_trials_s: float = Field(0.0, ge=0.0, le=3600.0)


class VRDesign(_Model):
    """How often and in which order the rooms are shown."""

    repetitions: int = Field(1, ge=1, le=100)
    randomisation: Literal["shuffle", "none"] = "shuffle"


class VRDisplay(_Model):
    """The screen (a :mod:`impep.stimuli.display` preset) and the rendering of the room."""

    preset: str = "thesis-crt"
    render_width_px: int = Field(320, ge=32, le=4096)
    render_rate_hz: float = Field(30.0, gt=0.0, le=240.0)


class VREyeTracker(_Model):
    """Which :mod:`impep.hardware.eyetrackers` tracker measures gaze."""

    kind: Literal["mouse", "replay"] = "mouse"
    rate_hz: float = Field(120.0, gt=0.0, le=10000.0)
    file: str | None = None
    recorded_eye: Literal["left", "right", "cyclopean"] = "cyclopean"


class VRHead(_Model):
    """How the virtual head (the viewpoint) follows gaze (module docstring)."""

    mode: Literal["gaze-follow", "fixed"] = "gaze-follow"
    dead_zone_deg: float = Field(10.0, ge=0.0, le=60.0)
    gain_per_s: float = Field(2.0, ge=0.0, le=50.0)
    max_speed_deg_s: float = Field(90.0, gt=0.0, le=1000.0)
    pan_limit_deg: float = Field(150.0, gt=0.0, le=180.0)
    tilt_limit_deg: float = Field(45.0, gt=0.0, le=89.0)


class VRResponse(_Model):
    """The key that ends a presentation."""

    end_key: str = "space"


class VRInstructions(_Model):
    """Texts shown to the subject."""

    text: str = Field(min_length=1)
    rest: str = "Rest. Press a key when you are ready to continue."
    end: str = "Thank you. The experiment is over."


class VRTrialSpec(_Model):
    """One room of the protocol."""

    scene: str = Field(min_length=1)
    task_text: str | None = None


class FreeViewingProtocol(_Model):
    """A validated ``free-viewing-vr`` protocol (module docstring)."""

    schema_version: Literal[1]
    kind: Literal["free-viewing-vr"]
    name: str = Field(pattern=r"^[a-z0-9]+(-[a-z0-9]+)*$")
    task: str = Field(pattern=r"^[A-Za-z0-9]+$")
    title: str
    description: str = ""
    reference: str = ""
    seed: int = Field(ge=0, le=2**63 - 1)
    task_text: str = ("Look at the following scene; you must be able to describe it in detail "
                      "when you're finished.")
    timing: VRTiming = Field(default_factory=VRTiming)
    design: VRDesign = Field(default_factory=VRDesign)
    display: VRDisplay = Field(default_factory=VRDisplay)
    eye_tracker: VREyeTracker = Field(default_factory=VREyeTracker)
    head: VRHead = Field(default_factory=VRHead)
    response: VRResponse = Field(default_factory=VRResponse)
    instructions: VRInstructions
    trials: list[VRTrialSpec] = Field(min_length=1)
    scenes: dict[str, dict[str, Any]] = Field(default_factory=dict)

    _source_path: Path | None = PrivateAttr(default=None)
    _source_text: str = PrivateAttr(default="")

    @property
    def source_path(self) -> Path | None:
        """The file the protocol came from."""
        return self._source_path

    @property
    def source_text(self) -> str:
        """The file's text (copied into the session folder)."""
        return self._source_text

    def canonical_hash(self) -> str:
        """SHA-256 of the validated content."""
        import hashlib

        payload = json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(payload.encode()).hexdigest()


def _resolve_path(name_or_path: str | Path) -> Path:
    return resolve_protocol_path(name_or_path)


def is_free_viewing_protocol(name_or_path: str | Path) -> bool:
    """Whether the protocol file (path or shipped name) is a ``free-viewing-vr`` protocol."""
    try:
        path = _resolve_path(name_or_path)
        return tomllib.loads(path.read_text(encoding="utf-8")).get("kind") == KIND
    except (ImpepError, OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return False  # the loader that runs next reports what is wrong with the file


def load_free_viewing_protocol(name_or_path: str | Path) -> FreeViewingProtocol:
    """Load and validate a ``free-viewing-vr`` protocol (a path or a shipped name).

    Every trial's scene is resolved and validated now, so a bad scene stops the session
    before it starts.

    Raises
    ------
    ProtocolError
        ``"<file>: <field>: <reason>"``.
    """
    path = _resolve_path(name_or_path)
    label = str(path)
    text, data = read_protocol_file(path)
    try:
        protocol = FreeViewingProtocol.model_validate(data)
    except ValidationError as exc:
        raise ProtocolError(validation_message(label, exc, FreeViewingProtocol)) from None
    protocol._source_path = path
    protocol._source_text = text
    _check(protocol, label)
    return protocol


def _check(p: FreeViewingProtocol, label: str) -> None:
    from impep.experiments.presentation.keys import normalise_key_name
    from impep.stimuli.display import DISPLAY_PRESETS

    if p.display.preset not in DISPLAY_PRESETS:
        raise ProtocolError(f"{label}: display.preset: unknown display preset "
                            f"{p.display.preset!r} (known: {', '.join(sorted(DISPLAY_PRESETS))})")
    display = DISPLAY_PRESETS[p.display.preset]
    width_px, height_px = display.pixel_size_cm
    if abs(width_px - height_px) > 0.01 * width_px:
        raise ProtocolError(f"{label}: display.preset: {p.display.preset!r} has non-square "
                            "pixels; the virtual camera needs square ones")
    if p.timing.min_trial_s > p.timing.max_trial_s:
        raise ProtocolError(f"{label}: timing.min_trial_s: {p.timing.min_trial_s:g} s is longer "
                            f"than timing.max_trial_s ({p.timing.max_trial_s:g} s)")
    key = normalise_key_name(p.response.end_key)
    if key == "escape":
        raise ProtocolError(f"{label}: response.end_key: escape pauses the session; choose "
                            "another key")
    if p.eye_tracker.kind == "replay":
        if not p.eye_tracker.file:
            raise ProtocolError(f"{label}: eye_tracker.file: the replay tracker needs the gaze "
                                "log to replay")
        if not protocol_relative_path(p, p.eye_tracker.file).exists():
            raise ProtocolError(f"{label}: eye_tracker.file: {p.eye_tracker.file} not found")
    _check_cell_texts(p, label)
    for index, trial in enumerate(p.trials):
        try:
            resolve_scene(p, trial.scene)
        except ConfigError as exc:
            raise ProtocolError(f"{label}: trials[{index}].scene: {exc}") from None


def _check_cell_texts(p: FreeViewingProtocol, label: str) -> None:
    """Refuse, before a session starts, protocol text that a trial writes into a TSV cell
    (task texts, scene names) and that no cell can hold (:func:`check_text`); line breaks and
    tabs are fine, they are escaped when written."""
    texts = [("task_text", p.task_text)]
    for index, trial in enumerate(p.trials):
        texts.append((f"trials[{index}].scene", trial.scene))
        if trial.task_text is not None:
            texts.append((f"trials[{index}].task_text", trial.task_text))
    for where, text in texts:
        try:
            check_text(f"{label}: {where}", text)
        except ConfigError as exc:
            raise ProtocolError(str(exc)) from None


def protocol_relative_path(p: FreeViewingProtocol, name: str) -> Path:
    """A file named in the protocol (a scene, a replayed gaze log): as given when absolute,
    else relative to the protocol file's folder."""
    path = Path(name)
    if not path.is_absolute() and p.source_path is not None:
        path = p.source_path.parent / path
    return path


def resolve_scene(protocol: FreeViewingProtocol, name: str):
    """The :class:`impep.stimuli.vr.scene.Scene` called ``name``: an inline ``[scenes.<name>]``
    table, else a :func:`impep.stimuli.vr.load_scenario` name, else a scene TOML file (relative to
    the protocol).

    Raises
    ------
    ConfigError
        When nothing matches, or the scene is invalid (naming the field).
    """
    from impep.stimuli.vr import load_scenario, load_scene, scenario_names, scene_from_dict

    if name in protocol.scenes:
        return scene_from_dict(dict(protocol.scenes[name]), origin=f"scenes.{name}")
    if name in scenario_names():
        return load_scenario(name)
    path = protocol_relative_path(protocol, name)
    if path.suffix == ".toml" and path.exists():
        return load_scene(path)
    raise ConfigError(f"{name!r} is not a scene of the protocol ([scenes]), a stimuli.vr "
                      f"scenario ({', '.join(scenario_names())}) or a scene file")


# --------------------------------------------------------------------------------------------
# Trials


@dataclass(frozen=True)
class VRTrial:
    """One scheduled room presentation."""

    number: int
    scene: str
    task_text: str
    seed: int

    def to_dict(self) -> dict[str, Any]:
        """JSON form (saved in the plan)."""
        return asdict(self)


def make_vr_trials(protocol: FreeViewingProtocol, seed: int) -> list[VRTrial]:
    """The session's trials: every room ``repetitions`` times, each repetition in a seeded
    random order (``randomisation = "shuffle"``) or the file's order."""
    from impep.experiments.trials import trial_seed

    rng = np.random.default_rng(seed)
    order: list[VRTrialSpec] = []
    for _ in range(protocol.design.repetitions):
        specs = list(protocol.trials)
        if protocol.design.randomisation == "shuffle":
            specs = [specs[i] for i in rng.permutation(len(specs))]
        order += specs
    return [VRTrial(n, spec.scene, spec.task_text or protocol.task_text, trial_seed(seed, n))
            for n, spec in enumerate(order, start=1)]
