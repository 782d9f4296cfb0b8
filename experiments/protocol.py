"""Protocol files: the experiments of thesis ch. 3 as validated TOML data.

A protocol (``protocols/*.toml``, installed as the package data :mod:`impep.experiments.protocols`)
says everything a run needs: the factors and their levels, repetitions, runs, blocks (random
sequences) and rests, the trial timing (1 s fixation/cue + 30 s stimulus, Fig. 3.3), the response
keys and what A and B mean (Q/P held down, sec. 3.2.2), the instructions, the stimulus
parameters (keyword arguments of the :mod:`stimuli` generators), the randomisation seed, and
``depends_on`` -- the context experiments take each subject's most ambiguous grating
orientation from the pre-run (sec. 3.2.2).

Schema (``schema_version = 1``; every table refuses unknown fields):

``name``, ``task`` (BIDS task label, letters and digits), ``title``, ``description``,
``reference``, ``seed`` (int >= 0);
``[timing]`` ``fixation_s``, ``stimulus_s``, ``inter_trial_s``, ``rest_between_blocks_s``,
``rest_between_runs_s``, ``expected_total_min`` (optional; the computed length must be within
15 % of it);
``[design]`` ``runs``, ``blocks_per_run``, ``repetitions`` (of each condition per block),
``randomisation`` (``"block"``: each block a fresh permutation; ``"run"``: one permutation of
all of a run's trials; ``"none"``: the factorial order);
``[factors.<name>]`` ``levels``, ``description`` -- ``<name>`` is one of ``orientation``
(levels ``"a/b"``: the two grating orientations relative to the global motion axis, deg, in
[-90, 90], e.g. ``"-45/+45"``, ``"-23/+45"``), ``visual_direction`` (``left``, ``right``,
``up``, ``down``, ``none``) and ``audio_motion`` (``none``, ``alternating-lr``,
``alternating-rl``, ``lr``, ``rl``); each of the three is set by exactly one of a factor,
``[fixed]`` or ``depends_on`` (absent modalities default to ``none``);
``[fixed]`` constant levels of the same names;
``[response]`` ``report`` (``visual_coherence`` | ``audio_direction``), ``key_a``, ``key_b``,
``meaning_a``, ``meaning_b``, ``mode = "hold"``;
``[instructions]`` ``text``, ``rest``, ``end``;
``[stimulus]`` ``display`` (a :mod:`impep.stimuli.display` preset), ``[stimulus.visual]``
``generator`` (``aperture_array`` | ``plaid``), ``exact_timing`` and ``params`` (fields of
:class:`impep.stimuli.gratings.ApertureArrayParams` / ``PlaidParams``), ``[stimulus.audio]``
``generator = "panned_noise"`` and ``params`` (fields of
:class:`impep.stimuli.audio.PannedNoiseParams`:
``speed_deg_s``, ``segment_s``, ``level_db_spl``, ``calibration_db_spl``,
``loudspeaker_separation_cm``, ``listening_distance_cm``, ``sample_rate_hz``, ``noise``, ...);
``[depends_on]`` ``protocol`` (name or path), ``select = "most-balanced"``,
``factor = "orientation"``;
``[simulation]`` ``observer`` (``bistable-coherence`` | ``audio-visual-direction``);
``[presentation]`` ``max_dropped_frames`` (default 0: a trial with more frames shown late is
flagged in its ``frame_timing`` column by the window and browser backends).

A wrong field, an unknown level or an impossible timing raises
:class:`impep.models.errors.ProtocolError` whose message names the file, the field and the reason.

Examples
--------
>>> from impep.experiments.protocol import load_protocol, shipped_protocols
>>> "prerun-ambiguity" in shipped_protocols()
True
>>> p = load_protocol("prerun-ambiguity")
>>> p.n_trials, round(p.total_duration_s / 60, 1)
(8, 4.1)
"""

from __future__ import annotations

import hashlib
import itertools
import json
import re
import tomllib
import typing
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError

from impep.analysis.schema import (
    AUDIO_MOTIONS,
    VISUAL_DIRECTIONS,
    check_label,
    format_orientation,
    parse_orientation,
)
from impep.models.errors import ConfigError, ProtocolError

__all__ = [
    "ProtocolModel",
    "read_protocol_file",
    "validation_message",
    "Protocol",
    "Timing",
    "Design",
    "Factor",
    "Response",
    "Instructions",
    "Stimulus",
    "VisualStimulus",
    "AudioStimulus",
    "Dependency",
    "Simulation",
    "Presentation",
    "FACTOR_NAMES",
    "load_protocol",
    "parse_protocol",
    "resolve_protocol_path",
    "shipped_protocols",
    "parse_orientation",
    "format_orientation",
    "visual_params_class",
    "RESERVED_VISUAL_PARAMS",
    "RESERVED_AUDIO_PARAMS",
]

FACTOR_NAMES = ("orientation", "visual_direction", "audio_motion")
_KEY = re.compile(r"^([a-z0-9]|space|left|right|up|down|lshift|rshift|lctrl|rctrl)$")


class ProtocolModel(BaseModel):
    """The one base of every protocol schema (psychophysics, free-viewing-vr,
    active-perception): unknown fields are refused, values are frozen once validated, and
    surrounding whitespace is stripped from strings."""

    model_config = ConfigDict(extra="forbid", frozen=True, str_strip_whitespace=True)


_Model = ProtocolModel


class Timing(_Model):
    """Trial timing (Fig. 3.3: 1 s fixation/cue, then 30 s of stimulus with responses)."""

    fixation_s: float = Field(1.0, ge=0.0, le=60.0)
    stimulus_s: float = Field(30.0, gt=0.0, le=3600.0)
    inter_trial_s: float = Field(0.0, ge=0.0, le=600.0)
    rest_between_blocks_s: float = Field(0.0, ge=0.0, le=3600.0)
    rest_between_runs_s: float = Field(0.0, ge=0.0, le=7200.0)
    expected_total_min: float | None = Field(None, gt=0.0)


class Design(_Model):
    """Runs, blocks (random sequences) and repetitions."""

    runs: int = Field(1, ge=1, le=100)
    blocks_per_run: int = Field(1, ge=1, le=1000)
    repetitions: int = Field(1, ge=1, le=1000)
    randomisation: Literal["block", "run", "none"] = "block"


class Factor(_Model):
    """A within-subject factor: its levels, in order."""

    levels: list[str] = Field(min_length=1)
    description: str = ""


class Response(_Model):
    """What is reported and with which held keys (sec. 3.2.2)."""

    report: Literal["visual_coherence", "audio_direction"]
    key_a: str = "q"
    key_b: str = "p"
    meaning_a: str
    meaning_b: str
    mode: Literal["hold"] = "hold"


class Instructions(_Model):
    """Texts shown to the subject."""

    text: str = Field(min_length=1)
    rest: str = "Rest. Press a key when you are ready to continue."
    end: str = "Thank you. The experiment is over."


class VisualStimulus(_Model):
    """Visual stimulus: a :mod:`impep.stimuli.gratings` generator and its keyword arguments.

    The per-trial orientation pair (``angles_deg``), global direction (``direction``) and
    duration (``duration_s``, the protocol's ``timing.stimulus_s``) come from the trial; the
    ``params`` are the other fields of :class:`impep.stimuli.gratings.ApertureArrayParams` or
    :class:`impep.stimuli.gratings.PlaidParams` (validated by building them). ``exact_timing``
    refuses a display on which the stimulus frame rate cannot be shown exactly
    (:func:`impep.stimuli.display.frame_schedule`).
    """

    generator: Literal["aperture_array", "plaid"]
    exact_timing: bool = True
    params: dict[str, Any] = Field(default_factory=dict)


class AudioStimulus(_Model):
    """Auditory stimulus: amplitude-panned broadband noise (sec. 3.2.2, eq. 3.1).

    The per-trial motion (``motion``, from the trial's ``audio_motion``) and duration
    (``duration_s``, the protocol's ``timing.stimulus_s``) come from the trial; ``params`` are
    the other fields of :class:`impep.stimuli.audio.PannedNoiseParams` (validated by building them
    for every motion the protocol uses).
    """

    generator: Literal["panned_noise"] = "panned_noise"
    params: dict[str, Any] = Field(default_factory=dict)


class Stimulus(_Model):
    """The stimuli: display preset, visual and auditory parts (either may be absent)."""

    display: str = "thesis-crt"
    visual: VisualStimulus | None = None
    audio: AudioStimulus | None = None


class Dependency(_Model):
    """A condition taken from each subject's results in an earlier protocol (sec. 3.2.2)."""

    protocol: str
    select: Literal["most-balanced"] = "most-balanced"
    factor: Literal["orientation"] = "orientation"


class Presentation(_Model):
    """How the presentation backends (window, browser) judge a trial's timing."""

    max_dropped_frames: int = Field(0, ge=0, le=1_000_000)


class Simulation(_Model):
    """Which simulated observer answers with ``--backend simulated``."""

    observer: Literal["bistable-coherence", "audio-visual-direction"] = "bistable-coherence"


class Protocol(_Model):
    """A validated protocol (see the module docstring for the schema)."""

    schema_version: Literal[1]
    name: str = Field(pattern=r"^[a-z0-9]+(-[a-z0-9]+)*$")
    task: str
    title: str
    description: str = ""
    reference: str = ""
    seed: int = Field(ge=0, le=2**63 - 1)
    timing: Timing
    design: Design
    factors: dict[str, Factor] = Field(default_factory=dict)
    fixed: dict[str, str] = Field(default_factory=dict)
    response: Response
    instructions: Instructions
    stimulus: Stimulus
    depends_on: Dependency | None = None
    simulation: Simulation = Field(default_factory=Simulation)
    presentation: Presentation = Field(default_factory=Presentation)

    _source_path: Path | None = PrivateAttr(default=None)
    _source_text: str | None = PrivateAttr(default=None)

    # -- derived quantities ------------------------------------------------------------------

    @property
    def source_path(self) -> Path | None:
        """The file this protocol was loaded from."""
        return self._source_path

    @property
    def source_text(self) -> str:
        """The protocol file's text (copied into every session folder)."""
        if self._source_text is None:
            return _to_toml(self.model_dump(mode="json", exclude_none=True))
        return self._source_text

    @property
    def trial_duration_s(self) -> float:
        """One trial: fixation + stimulus + inter-trial interval, s."""
        t = self.timing
        return t.fixation_s + t.stimulus_s + t.inter_trial_s

    @property
    def conditions(self) -> list[dict[str, str]]:
        """The factorial conditions (factors in file order, levels in order)."""
        names = list(self.factors)
        return [dict(zip(names, combo, strict=True))
                for combo in itertools.product(*(self.factors[n].levels for n in names))]

    @property
    def trials_per_block(self) -> int:
        """Conditions x repetitions."""
        return len(self.conditions) * self.design.repetitions

    @property
    def trials_per_run(self) -> int:
        """Trials in one run."""
        return self.trials_per_block * self.design.blocks_per_run

    @property
    def n_trials(self) -> int:
        """Trials in the session."""
        return self.trials_per_run * self.design.runs

    @property
    def total_duration_s(self) -> float:
        """Session length on the nominal schedule, rests included, s."""
        d, t = self.design, self.timing
        rests = ((d.blocks_per_run - 1) * d.runs * t.rest_between_blocks_s
                 + (d.runs - 1) * t.rest_between_runs_s)
        return self.n_trials * self.trial_duration_s + rests

    def fixed_levels(self) -> dict[str, str]:
        """Level of every condition name not set by a factor or the dependency."""
        out = {}
        for name in FACTOR_NAMES:
            if name in self.factors or (self.depends_on and self.depends_on.factor == name):
                continue
            out[name] = self.fixed.get(name, "none")
        return out

    def canonical_hash(self) -> str:
        """SHA-256 of the validated content (insensitive to comments and formatting)."""
        payload = json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(payload.encode()).hexdigest()

    def differences(self, other: Protocol) -> list[str]:
        """Dotted names of the top-level fields (and tables' fields) that differ."""
        a, b = self.model_dump(mode="json"), other.model_dump(mode="json")
        out = []
        for key in sorted(set(a) | set(b)):
            if a.get(key) == b.get(key):
                continue
            if isinstance(a.get(key), dict) and isinstance(b.get(key), dict):
                out += [f"{key}.{k}" for k in sorted(set(a[key]) | set(b[key]))
                        if a[key].get(k) != b[key].get(k)]
            else:
                out.append(key)
        return out


# --------------------------------------------------------------------------------------------
# Orientation levels


# --------------------------------------------------------------------------------------------
# Loading


#: Kinds of protocol file and the command that runs each; a file without a ``kind`` field is
#: a psychophysics protocol of this module's schema.
PROTOCOL_KINDS: dict[str, str] = {
    "psychophysics": "impep run NAME --participant ID",
    "free-viewing-vr": "impep run NAME --participant ID",
    "active-perception": "impep simulate SCENARIO --protocol NAME",
}


def shipped_protocols(kind: str | None = None) -> list[str]:
    """Names of the protocols installed with impep (``impep.experiments.protocols``).

    Parameters
    ----------
    kind : str or None
        Only protocols of this kind (a key of :data:`PROTOCOL_KINDS`); all when None.
    """
    if kind is not None and kind not in PROTOCOL_KINDS:
        raise ProtocolError(f"kind must be one of {sorted(PROTOCOL_KINDS)}, got {kind!r}")
    folder = resources.files("impep.experiments.protocols")
    names = sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))
    return [n for n in names if kind is None or protocol_kind(n) == kind]


def protocol_kind(name_or_path: str | Path) -> str:
    """The kind of a protocol file: its ``kind`` field, ``"psychophysics"`` when it has none.

    Raises
    ------
    ProtocolError
        If the file cannot be found, read or parsed, or names an unknown kind.
    """
    path = resolve_protocol_path(name_or_path)
    _, data = read_protocol_file(path)
    kind = data.get("kind", "psychophysics")
    if kind not in PROTOCOL_KINDS:
        raise ProtocolError(f"{path}: kind: must be one of {sorted(PROTOCOL_KINDS)}, "
                            f"got {kind!r}")
    return kind


def resolve_protocol_path(name_or_path: str | Path, *, relative_to: Path | None = None) -> Path:
    """The file of a protocol given as a path or as the name of a shipped protocol.

    Parameters
    ----------
    name_or_path : str or Path
        An existing file, or a protocol name (with or without ``.toml``) looked up first beside
        ``relative_to`` and then among the shipped protocols.
    relative_to : Path, optional
        Folder of the protocol that refers to this one.

    Raises
    ------
    ProtocolError
        When nothing matches (the message lists the shipped names).
    """
    candidate = Path(name_or_path)
    if candidate.is_file():
        return candidate
    name = candidate.name[:-5] if candidate.name.endswith(".toml") else candidate.name
    if relative_to is not None and (Path(relative_to) / f"{name}.toml").is_file():
        return Path(relative_to) / f"{name}.toml"
    shipped = resources.files("impep.experiments.protocols") / f"{name}.toml"
    if candidate.parent == Path(".") and shipped.is_file():
        return Path(str(shipped))
    raise ProtocolError(f"{name_or_path}: no such protocol file, and not a shipped protocol "
                        f"(shipped: {', '.join(shipped_protocols())})")


def read_protocol_file(path: str | Path) -> tuple[str, dict[str, Any]]:
    """The text and the parsed TOML of a protocol file: the one reader of every kind.

    Raises
    ------
    ProtocolError
        ``"<file>: cannot be read (...)"``, ``"<file>: not UTF-8 text (...)"`` or
        ``"<file>: TOML syntax: ... (at line L, column C)"``.
    """
    label = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"{label}: not UTF-8 text ({exc.reason} at byte {exc.start}); "
                            "a protocol file is TOML, saved as UTF-8") from None
    except OSError as exc:
        raise ProtocolError(f"{label}: cannot be read ({exc.strerror or exc})") from None
    try:
        return text, tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProtocolError(f"{label}: TOML syntax: {exc}") from None


def validation_message(label: str, exc: ValidationError, model: type[BaseModel]) -> str:
    """The one format of a schema error of any protocol kind: ``"<file>: <field>: <reason>"``.

    ``<field>`` is dotted with ``[i]`` for array items (``trials[2].scene``); an unknown field
    is reported first (it explains a missing one: a misspelt table) with the fields allowed in
    its table, found by walking ``model``.
    """
    errors = sorted(exc.errors(), key=lambda e: e["type"] != "extra_forbidden")
    error = errors[0]
    loc = tuple(p for p in error["loc"] if p not in ("function-after",))
    where = _location(loc)
    kind = error["type"]
    if kind == "extra_forbidden":
        allowed = _allowed_fields(loc[:-1], model)
        reason = "unknown field" + (f" (allowed: {', '.join(allowed)})" if allowed else "")
    elif kind == "missing":
        reason = "required field is missing"
    else:
        reason = f"{error['msg']} (got {error.get('input')!r})"
    more = len(exc.errors()) - 1
    return f"{label}: {where}: {reason}" + (f" [and {more} more problem(s)]" if more else "")


def load_protocol(name_or_path: str | Path) -> Protocol:
    """Load and validate a protocol file (a path or a shipped protocol's name).

    Raises
    ------
    ProtocolError
        ``"<file>: <field>: <reason>"`` for a TOML syntax error, a wrong or missing field, an
        unknown level, an impossible timing or an inconsistent design.
    """
    path = resolve_protocol_path(name_or_path)
    text, _ = read_protocol_file(path)
    return parse_protocol(text, source=path)


def parse_protocol(text: str, *, source: str | Path = "<protocol>") -> Protocol:
    """Validate protocol TOML text (``source`` names it in errors and resolves ``depends_on``).

    Raises
    ------
    ProtocolError
        As :func:`load_protocol`.
    """
    label = str(source)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProtocolError(f"{label}: TOML syntax: {exc}") from None
    kind = data.get("kind", "psychophysics")
    if kind != "psychophysics":
        how = PROTOCOL_KINDS.get(kind)
        raise ProtocolError(
            f"{label}: kind: this is a protocol of kind {kind!r}, not a psychophysics one"
            + (f"; run it with `{how}`" if how else f"; known kinds: {sorted(PROTOCOL_KINDS)}"))
    try:
        protocol = Protocol.model_validate(data)
    except ValidationError as exc:
        raise ProtocolError(validation_message(label, exc, Protocol)) from None
    protocol._source_text = text
    protocol._source_path = Path(source) if Path(source).exists() else None
    _check_semantics(protocol, label)
    return protocol


def _location(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def _allowed_fields(loc: tuple, root: type[BaseModel]) -> list[str]:
    """Field names of the table at ``loc`` (for "unknown field" messages)."""
    model: Any = root
    parts = list(loc)
    while parts:
        part = parts.pop(0)
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            return []
        info = model.model_fields.get(part)
        if info is None:
            return []
        annotation = info.annotation
        if typing.get_origin(annotation) is dict:
            if parts:
                parts.pop(0)  # the key of a table of tables (factors.<name>)
            model = typing.get_args(annotation)[1]
        else:
            model = next((a for a in (typing.get_args(annotation) or (annotation,))
                          if isinstance(a, type) and issubclass(a, BaseModel)), None)
    if isinstance(model, type) and issubclass(model, BaseModel):
        return list(model.model_fields)
    return []


def _fail(label: str, field: str, reason: str) -> None:
    raise ProtocolError(f"{label}: {field}: {reason}")


def _check_level(label: str, field: str, name: str, level: str) -> None:
    if name == "orientation":
        try:
            parse_orientation(level)
        except ConfigError as exc:
            _fail(label, field, f"unknown level {level!r}: {exc}")
    elif name == "visual_direction" and level not in VISUAL_DIRECTIONS:
        _fail(label, field, f"unknown level {level!r} (allowed: {', '.join(VISUAL_DIRECTIONS)})")
    elif name == "audio_motion" and level not in AUDIO_MOTIONS:
        _fail(label, field, f"unknown level {level!r} (allowed: {', '.join(AUDIO_MOTIONS)})")


def _check_semantics(p: Protocol, label: str) -> None:
    try:
        check_label("task", p.task)
    except ConfigError as exc:
        _fail(label, "task", str(exc))
    # factors and fixed levels
    for name, factor in p.factors.items():
        if name not in FACTOR_NAMES:
            _fail(label, f"factors.{name}", f"unknown factor (allowed: {', '.join(FACTOR_NAMES)})")
        if len(set(factor.levels)) != len(factor.levels):
            _fail(label, f"factors.{name}.levels", "levels must be unique")
        for i, level in enumerate(factor.levels):
            _check_level(label, f"factors.{name}.levels[{i}]", name, level)
    for name, level in p.fixed.items():
        if name not in FACTOR_NAMES:
            _fail(label, f"fixed.{name}", f"unknown condition (allowed: {', '.join(FACTOR_NAMES)})")
        if name in p.factors:
            _fail(label, f"fixed.{name}", f"{name} is already a factor")
        _check_level(label, f"fixed.{name}", name, level)
    if p.depends_on is not None:
        dep = p.depends_on.factor
        if dep in p.factors or dep in p.fixed:
            _fail(label, "depends_on.factor", f"{dep} is also set by factors/fixed")
        try:
            other = resolve_protocol_path(
                p.depends_on.protocol,
                relative_to=p._source_path.parent if p._source_path else None)
        except ProtocolError as exc:
            _fail(label, "depends_on.protocol", str(exc))
        if other.resolve() == (p._source_path.resolve() if p._source_path else None):
            _fail(label, "depends_on.protocol", "a protocol cannot depend on itself")
    # every trial's conditions must be complete and fit the stimuli and the report
    visual, audio = p.stimulus.visual, p.stimulus.audio
    levels = {name: (p.factors[name].levels if name in p.factors else
                     [p.fixed.get(name, "none")] if name != getattr(p.depends_on, "factor", "")
                     else ["(from dependency)"])
              for name in FACTOR_NAMES}
    where = {name: (f"factors.{name}.levels" if name in p.factors else f"fixed.{name}")
             for name in FACTOR_NAMES}
    if visual is None:
        if any(v != "none" for v in levels["visual_direction"]):
            _fail(label, where["visual_direction"], "a visual direction needs [stimulus.visual]")
        if "orientation" in p.factors or "orientation" in p.fixed or p.depends_on:
            _fail(label, where["orientation"], "an orientation needs [stimulus.visual]")
    else:
        if levels["visual_direction"] == ["none"]:
            _fail(label, "fixed.visual_direction", "[stimulus.visual] is given but no trial "
                  "shows it: set visual_direction by a factor or in [fixed]")
        if levels["orientation"] == ["none"]:
            _fail(label, "fixed.orientation", "[stimulus.visual] needs an orientation: a "
                  "factor, a [fixed] level such as '-45/+45', or depends_on")
    if audio is None and any(v != "none" for v in levels["audio_motion"]):
        _fail(label, where["audio_motion"], "an audio motion needs [stimulus.audio]")
    if audio is not None and levels["audio_motion"] == ["none"]:
        _fail(label, "fixed.audio_motion", "[stimulus.audio] is given but no trial plays it: "
              "set audio_motion by a factor or in [fixed]")
    if p.response.report == "visual_coherence" and "none" in levels["visual_direction"]:
        _fail(label, where["visual_direction"], "visual-coherence reports need a visual "
              "stimulus in every trial (level 'none' is not allowed)")
    if p.response.report == "audio_direction" and "none" in levels["audio_motion"]:
        _fail(label, where["audio_motion"], "auditory-direction reports need sound in every "
              "trial (level 'none' is not allowed)")
    if p.simulation.observer == "bistable-coherence" and p.response.report != "visual_coherence":
        _fail(label, "simulation.observer", "bistable-coherence reports visual coherence only; "
              "use audio-visual-direction")
    # response keys
    for field in ("key_a", "key_b"):
        key = getattr(p.response, field)
        if not _KEY.fullmatch(key):
            _fail(label, f"response.{field}", f"unknown key {key!r} (a lower-case letter or "
                  "digit, or space/left/right/up/down/lshift/rshift/lctrl/rctrl)")
    if p.response.key_a == p.response.key_b:
        _fail(label, "response.key_b", f"must differ from key_a ({p.response.key_a!r})")
    # timing
    expected = p.timing.expected_total_min
    if expected is not None:
        actual = p.total_duration_s / 60.0
        if abs(actual - expected) > 0.15 * expected:
            _fail(label, "timing.expected_total_min", f"impossible timing: {p.n_trials} trials of "
                  f"{p.trial_duration_s:g} s plus rests last {actual:.1f} min, not about "
                  f"{expected:g} min")
    _check_stimulus_api(p, label)


#: Stimulus fields set per trial by the runner, not by ``stimulus.visual.params``.
RESERVED_VISUAL_PARAMS = ("angles_deg", "direction", "duration_s")
#: Audio fields set per trial by the runner, not by ``stimulus.audio.params``.
RESERVED_AUDIO_PARAMS = ("motion", "duration_s")


def visual_params_class(generator: str) -> type:
    """The :mod:`impep.stimuli.gratings` parameter class of a visual generator."""
    from impep.stimuli import gratings

    return {"aperture_array": gratings.ApertureArrayParams, "plaid": gratings.PlaidParams}[
        generator]


def _check_stimulus_api(p: Protocol, label: str) -> None:
    """Check the stimulus against the :mod:`stimuli` API: display preset, grating parameters
    (by building them) and the frame schedule."""
    import dataclasses

    from impep.stimuli.display import DISPLAY_PRESETS, frame_schedule
    from impep.stimuli.gratings import check_displayable

    if p.stimulus.display not in DISPLAY_PRESETS:
        _fail(label, "stimulus.display", f"unknown display preset {p.stimulus.display!r} "
              f"(known: {', '.join(sorted(DISPLAY_PRESETS))})")
    _check_audio_api(p, label)
    visual = p.stimulus.visual
    if visual is None:
        return
    cls = visual_params_class(visual.generator)
    allowed = [f.name for f in dataclasses.fields(cls) if f.name not in RESERVED_VISUAL_PARAMS]
    for key in visual.params:
        if key in RESERVED_VISUAL_PARAMS:
            _fail(label, f"stimulus.visual.params.{key}", "set per trial from the conditions "
                  "and timing; remove it here")
        if key not in allowed:
            _fail(label, f"stimulus.visual.params.{key}", f"not a parameter of "
                  f"impep.stimuli.gratings.{cls.__name__} (allowed: {', '.join(allowed)})")
    try:
        params = cls(duration_s=p.timing.stimulus_s, **visual.params)
    except (ConfigError, TypeError, ValueError) as exc:
        _fail(label, "stimulus.visual.params", str(exc))
    display = DISPLAY_PRESETS[p.stimulus.display]
    try:
        check_displayable(display, params)
    except ConfigError as exc:
        _fail(label, "stimulus.visual.params.period_deg", str(exc))
    try:
        frame_schedule(display, params.fps, exact=visual.exact_timing)
    except ConfigError as exc:
        _fail(label, "stimulus.display", f"impossible timing: display {p.stimulus.display!r} "
              f"cannot show {params.fps:g} frames/s exactly (stimulus.visual.exact_timing is "
              f"true): {exc}")


def _check_audio_api(p: Protocol, label: str) -> None:
    audio = p.stimulus.audio
    if audio is None:
        return
    import dataclasses

    from impep.stimuli.audio import PannedNoiseParams

    allowed = [f.name for f in dataclasses.fields(PannedNoiseParams)
               if f.name not in RESERVED_AUDIO_PARAMS]
    for key in audio.params:
        if key in RESERVED_AUDIO_PARAMS:
            _fail(label, f"stimulus.audio.params.{key}", "set per trial from the conditions "
                  "and timing; remove it here")
        if key not in allowed:
            _fail(label, f"stimulus.audio.params.{key}", "not a parameter of "
                  f"impep.stimuli.audio.PannedNoiseParams (allowed: {', '.join(allowed)})")
    motions = p.factors["audio_motion"].levels if "audio_motion" in p.factors else [
        p.fixed.get("audio_motion", "none")]
    for motion in motions:
        if motion == "none":
            continue
        try:
            params = PannedNoiseParams(motion=motion, duration_s=p.timing.stimulus_s,
                                       **audio.params)
        except (ConfigError, TypeError, ValueError) as exc:
            _fail(label, "stimulus.audio.params", f"for audio_motion {motion!r}: {exc}")
        segment = params.trajectory().segment
        if segment > p.timing.stimulus_s:
            _fail(label, "stimulus.audio.params.segment_s", f"impossible timing: a {segment:g} s "
                  f"sweep does not fit in the {p.timing.stimulus_s:g} s stimulus")


def _to_toml(data: dict[str, Any], prefix: str = "") -> str:
    """Minimal TOML writer for a protocol dump (used when a protocol was built in code)."""
    scalars, tables = [], []
    for key, value in data.items():
        if isinstance(value, dict):
            tables.append((key, value))
        else:
            scalars.append(f"{key} = {json.dumps(value)}")
    out = "\n".join(scalars) + ("\n" if scalars else "")
    for key, value in tables:
        name = f"{prefix}{key}"
        out += f"\n[{name}]\n" + _to_toml(value, prefix=f"{name}.")
    return out
