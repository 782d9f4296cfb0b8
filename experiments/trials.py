"""Trials: the planned trial list of a protocol and each trial's stimulus (Fig. 3.3).

:func:`make_trial_list` expands a protocol's conditions, repeated and permuted per block with a
seeded generator, into numbered and scheduled :class:`Trial` items (nominal onsets); the seed
and the whole list are saved before the first trial, and :func:`trials_from_plan` reads them
back, checked, for a resumed session. :func:`build_stimulus` turns a trial into its
:class:`TrialStimulus` (parameters only: frames and sound are rendered by whoever needs them).
The runner (:mod:`impep.experiments.runner`) presents them; the backends receive them.

Examples
--------
>>> from impep.experiments.protocol import load_protocol
>>> trials = make_trial_list(load_protocol("prerun-ambiguity"), seed=1)
>>> len(trials), sorted({t.visual_direction for t in trials})
(8, ['left', 'right'])
>>> trials == make_trial_list(load_protocol("prerun-ambiguity"), seed=1)
True
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from impep.analysis.schema import (
    AUDIO_MOTIONS,
    VISUAL_DIRECTIONS,
    observer_trial,
)
from impep.experiments.data import (
    plan_trial_line,
)
from impep.experiments.protocol import (
    Protocol,
    parse_orientation,
    visual_params_class,
)
from impep.models.errors import ConfigError, DataError, ProtocolError
from impep.models.observers import ObserverTrial

__all__ = [
    "Trial",
    "TrialStimulus",
    "derive_seed",
    "seed_from_words",
    "trial_seed",
    "make_trial_list",
    "trials_from_plan",
    "valid_observer_record",
    "build_stimulus",
]


# --------------------------------------------------------------------------------------------
# Seeds


def seed_from_words(words: Iterable[int]) -> int:
    state = np.random.SeedSequence(list(words)).generate_state(2, np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1])) & (2**63 - 1)


def derive_seed(base_seed: int, task: str, participant: str, session: str) -> int:
    """The session seed derived from a base seed and the session's labels (63-bit).

    Different participants, sessions and tasks get independent trial orders from one protocol
    (or study) seed; the same labels always give the same seed.

    Examples
    --------
    >>> derive_seed(1, "prerunambiguity", "01", "1") == derive_seed(1, "prerunambiguity", "01",
    ...                                                               "1")
    True
    >>> derive_seed(1, "prerunambiguity", "01", "1") != derive_seed(1, "prerunambiguity", "02",
    ...                                                               "1")
    True
    """
    digest = hashlib.sha256(f"{task}\0{participant}\0{session}".encode()).digest()
    words = [int.from_bytes(digest[i:i + 4], "little") for i in range(0, 16, 4)]
    base = int(base_seed)
    return seed_from_words([base & 0xFFFFFFFF, base >> 32, *words])


def trial_seed(session_seed: int, number: int) -> int:
    """The seed of trial ``number`` (1-based) of a session: its own independent stream."""
    return seed_from_words([int(session_seed) & 0xFFFFFFFF, int(session_seed) >> 32, int(number)])


# --------------------------------------------------------------------------------------------
# Trials


@dataclass(frozen=True)
class Trial:
    """One scheduled trial.

    Attributes
    ----------
    number : int
        Session trial number, 1-based, in presentation order.
    run, block, trial_in_run : int
        Position in the design (1-based).
    orientation : str or None
        Orientation level ``"a/b"`` (deg), None without a visual stimulus.
    visual_direction : str
        ``left``, ``right``, ``up``, ``down`` or ``none``.
    audio_motion : str
        ``none``, ``alternating-lr``, ``alternating-rl``, ``lr`` or ``rl``.
    condition : str
        The protocol factors' levels, ``"factor=level;..."``.
    onset_s : float
        Nominal trial start (fixation onset) from the start of the run, s.
    seed : int
        The trial's own seed (:func:`trial_seed`).
    """

    number: int
    run: int
    block: int
    trial_in_run: int
    orientation: str | None
    visual_direction: str
    audio_motion: str
    condition: str
    onset_s: float
    seed: int

    def to_dict(self) -> dict[str, Any]:
        """JSON form (saved in the trial list)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Trial:
        """Inverse of :meth:`to_dict`."""
        return cls(**{k: data[k] for k in cls.__dataclass_fields__})


#: What each field of a saved trial must be: (check, description for the error message).
_TRIAL_FIELDS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "number": (lambda v: _is_whole(v, 1), "a whole number >= 1"),
    "run": (lambda v: _is_whole(v, 1), "a whole number >= 1"),
    "block": (lambda v: _is_whole(v, 1), "a whole number >= 1"),
    "trial_in_run": (lambda v: _is_whole(v, 1), "a whole number >= 1"),
    "orientation": (lambda v: v is None or isinstance(v, str), "a text or null"),
    "visual_direction": (lambda v: v in VISUAL_DIRECTIONS, f"one of {list(VISUAL_DIRECTIONS)}"),
    "audio_motion": (lambda v: v in AUDIO_MOTIONS, f"one of {list(AUDIO_MOTIONS)}"),
    "condition": (lambda v: isinstance(v, str), "a text"),
    "onset_s": (lambda v: _is_real(v) and v >= 0, "a finite number of seconds >= 0"),
    "seed": (lambda v: _is_whole(v, 0) and v < 2**63, "a whole number in [0, 2**63)"),
}


def _is_whole(value: Any, low: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= low


def _is_real(value: Any) -> bool:
    return (isinstance(value, int | float) and not isinstance(value, bool)
            and math.isfinite(value))


def trials_from_plan(plan: Mapping[str, Any], path: str | Path) -> list[Trial]:
    """The :class:`Trial` list of a saved plan, each field's type checked.

    Parameters
    ----------
    plan : mapping
        The plan (:meth:`~impep.experiments.data.SessionRecorder.load_plan`: a ``trials`` list
        of objects).
    path : str or Path
        The plan file, named in errors.

    Raises
    ------
    DataError
        Naming the file, the line where the entry begins and the entry (1-based), for a
        missing field or one of the wrong type or level, or trial numbers that are not 1 to n
        in presentation order.
    """
    trials = []
    for index, entry in enumerate(plan["trials"], start=1):
        for name, (valid, what) in _TRIAL_FIELDS.items():
            if name not in entry:
                raise DataError(f"trial entry {index}: field {name!r} is missing: the trial "
                                "list was changed outside impep; restore it from a backup",
                                path=str(path), line=plan_trial_line(path, index))
            if not valid(entry[name]):
                shown = repr(entry[name])
                shown = shown if len(shown) <= 60 else shown[:57] + "..."
                raise DataError(f"trial entry {index}: field {name!r} must be {what}, got "
                                f"{shown}: the trial list was changed outside impep; restore "
                                "it from a backup", path=str(path),
                                line=plan_trial_line(path, index))
        trials.append(Trial.from_dict(entry))
    if [t.number for t in trials] != list(range(1, len(trials) + 1)):
        index = next(i for i, t in enumerate(trials, start=1) if t.number != i)
        raise DataError(f"trial numbers must be 1 to {len(trials)} in order, entry {index} is "
                        f"trial {trials[index - 1].number}: the trial list was changed outside "
                        "impep; restore it from a backup", path=str(path),
                        line=plan_trial_line(path, index))
    return trials



def make_trial_list(protocol: Protocol, seed: int, *,
                    dependency: Mapping[str, str] | None = None) -> list[Trial]:
    """The session's trials in presentation order.

    Each block holds every condition ``repetitions`` times; with ``randomisation = "block"``
    each block is an independent random permutation (the "random sequences" of sec. 3.2.2),
    with ``"run"`` a run's trials are permuted together, with ``"none"`` they keep the
    factorial order. Onsets follow the nominal schedule: trials back to back, the block rest
    between blocks; each run's clock starts at 0.

    Parameters
    ----------
    protocol : Protocol
        The protocol.
    seed : int
        The session seed (saved with the list).
    dependency : mapping, optional
        Levels taken from an earlier protocol (``{"orientation": "-45/+45"}``).

    Raises
    ------
    ProtocolError
        When the protocol depends on an earlier one and ``dependency`` lacks its level.
    """
    design, timing = protocol.design, protocol.timing
    fixed = protocol.fixed_levels()
    if protocol.depends_on is not None:
        factor = protocol.depends_on.factor
        if not dependency or factor not in dependency:
            raise ProtocolError(f"{protocol.name}: depends_on: the {factor} level from "
                                f"{protocol.depends_on.protocol} is needed to build the trials")
        fixed[factor] = dependency[factor]
    conditions = protocol.conditions
    factor_names = list(protocol.factors)
    rng = np.random.default_rng(seed)
    trials: list[Trial] = []
    number = 0
    for run in range(1, design.runs + 1):
        blocks = []
        for _ in range(design.blocks_per_run):
            block = [c for c in conditions for _ in range(design.repetitions)]
            if design.randomisation == "block":
                block = [block[i] for i in rng.permutation(len(block))]
            blocks.append(block)
        if design.randomisation == "run":
            flat = [c for b in blocks for c in b]
            flat = [flat[i] for i in rng.permutation(len(flat))]
            size = protocol.trials_per_block
            blocks = [flat[i:i + size] for i in range(0, len(flat), size)]
        onset, in_run = 0.0, 0
        for block_number, block in enumerate(blocks, start=1):
            if block_number > 1:
                onset += timing.rest_between_blocks_s
            for condition in block:
                number += 1
                in_run += 1
                levels = {**fixed, **condition}
                visual = levels.get("visual_direction", "none")
                orientation = levels.get("orientation", "none")
                trials.append(Trial(
                    number=number, run=run, block=block_number, trial_in_run=in_run,
                    orientation=None if visual == "none" or orientation == "none"
                    else orientation,
                    visual_direction=visual, audio_motion=levels.get("audio_motion", "none"),
                    condition=";".join(f"{n}={condition[n]}" for n in factor_names),
                    onset_s=round(onset, 9), seed=trial_seed(seed, number)))
                onset += protocol.trial_duration_s
    return trials


# --------------------------------------------------------------------------------------------
# Stimuli


@dataclass(frozen=True)
class TrialStimulus:
    """The stimulus of one trial, as parameters; rendering is lazy.

    A simulated observer needs only :meth:`observer_trial`; the presentation backends render
    the frames with :meth:`visual_frames` (a lazy :class:`impep.stimuli.gratings.GratingFrames`) and
    the sound with :meth:`audio_signal` (:func:`impep.stimuli.audio.panned_noise`).

    Attributes
    ----------
    trial : Trial
        The trial.
    report : str
        ``visual_coherence`` or ``audio_direction``.
    display : str
        :mod:`impep.stimuli.display` preset.
    fixation_s, duration_s : float
        Fixation/cue and stimulus durations, s.
    visual_generator : str or None
        ``aperture_array`` or ``plaid``; None without a visual stimulus.
    visual_params : dict or None
        All fields of the generator's parameter class for this trial (``angles_deg``,
        ``direction`` and ``duration_s`` included).
    exact_timing : bool
        Whether the frame rate must be shown exactly.
    audio_params : dict or None
        All fields of :class:`impep.stimuli.audio.PannedNoiseParams` for this trial (``motion`` and
        ``duration_s`` included); None without sound.
    audio_motion : str
        The trial's auditory motion.
    """

    trial: Trial
    report: str
    display: str
    fixation_s: float
    duration_s: float
    visual_generator: str | None
    visual_params: Mapping[str, Any] | None
    exact_timing: bool
    audio_params: Mapping[str, Any] | None
    audio_motion: str

    @property
    def has_visual(self) -> bool:
        """Whether a visual stimulus is shown."""
        return self.visual_generator is not None

    @property
    def has_audio(self) -> bool:
        """Whether a sound is played."""
        return self.audio_params is not None

    @property
    def orientation_deg(self) -> tuple[float, float] | None:
        """The two grating orientations relative to the global axis, deg."""
        return None if self.visual_params is None else tuple(self.visual_params["angles_deg"])

    def noise_params(self):
        """The :class:`impep.stimuli.audio.PannedNoiseParams` of the trial's sound."""
        if not self.has_audio:
            raise ConfigError("this trial has no sound")
        from impep.stimuli.audio import PannedNoiseParams

        return PannedNoiseParams(**self.audio_params)

    def audio_azimuth(self, times_s: np.ndarray) -> np.ndarray:
        """Panned source azimuth at ``times_s`` (s from stimulus onset), rad, positive left."""
        return self.noise_params().trajectory().azimuth(times_s)

    def audio_ild_db(self, times_s: np.ndarray) -> np.ndarray:
        """ILD implied by the tangent-law gains (eq. 3.1), ``20 log10(g_l / g_r)``, dB.

        The gains are those of :meth:`impep.stimuli.audio.Trajectory.gains`, restart crossfades
        included.
        """
        return self.noise_params().ild_db(times_s)

    def audio_signal(self, *, binaural: bool = False):
        """The trial's sound, rendered (:func:`impep.stimuli.audio.panned_noise`, seeded by the
        trial's seed)."""
        from impep.stimuli.audio import panned_noise

        return panned_noise(self.noise_params(), self.trial.seed, binaural=binaural)

    def observer_trial(self) -> ObserverTrial:
        """What a simulated observer is given (no frames, no samples of sound).

        Built by :func:`impep.analysis.schema.observer_trial`, the function that rebuilds it from
        the
        written rows for fitting, so that fits see exactly what the observer saw.
        """
        audio = None
        if self.audio_params is not None:
            audio = {k: v for k, v in self.audio_params.items()
                     if k not in ("motion", "duration_s")}
        return observer_trial(
            duration_s=self.duration_s, report=self.report,
            orientation_deg=self.orientation_deg,
            visual_direction=self.trial.visual_direction if self.has_visual else None,
            visual_stimulus=self.visual_generator, audio_motion=self.audio_motion,
            audio_params=audio)

    def visual_frames(self):
        """The lazy movie of the visual stimulus (:mod:`impep.stimuli.gratings`)."""
        if not self.has_visual:
            raise ConfigError("this trial has no visual stimulus")
        from impep.stimuli import gratings
        from impep.stimuli.display import Display, frame_schedule

        display = Display.preset(self.display)
        params = visual_params_class(self.visual_generator)(**self.visual_params)
        frame_schedule(display, params.fps, exact=self.exact_timing)
        return getattr(gratings, self.visual_generator)(display, params)


def build_stimulus(protocol: Protocol, trial: Trial) -> TrialStimulus:
    """The (lazy) stimulus of ``trial`` under ``protocol``."""
    visual_generator = visual_params = None
    spec = protocol.stimulus.visual
    if spec is not None and trial.visual_direction != "none":
        visual_generator = spec.generator
        visual_params = {**spec.params, "angles_deg": parse_orientation(trial.orientation),
                         "direction": trial.visual_direction,
                         "duration_s": protocol.timing.stimulus_s}
    audio_params = None
    if protocol.stimulus.audio is not None and trial.audio_motion != "none":
        audio_params = {**protocol.stimulus.audio.params, "motion": trial.audio_motion,
                        "duration_s": protocol.timing.stimulus_s}
    return TrialStimulus(
        trial=trial, report=protocol.response.report, display=protocol.stimulus.display,
        fixation_s=protocol.timing.fixation_s, duration_s=protocol.timing.stimulus_s,
        visual_generator=visual_generator, visual_params=visual_params,
        exact_timing=bool(spec.exact_timing) if spec else True,
        audio_params=audio_params, audio_motion=trial.audio_motion)


# --------------------------------------------------------------------------------------------
# Dependencies (pre-run -> context experiments)


def valid_observer_record(observer: Any) -> bool:
    """Whether a saved plan's ``observer`` field is an object with a ``kind`` text,
    ``parameters`` (names -> finite numbers, or null) and a whole ``seed`` (or null)."""
    if not (isinstance(observer, dict) and isinstance(observer.get("kind"), str)):
        return False
    parameters, seed = observer.get("parameters"), observer.get("seed")
    return ((parameters is None or (isinstance(parameters, dict)
                                    and all(_is_real(v) for v in parameters.values())))
            and (seed is None or _is_whole(seed, 0)))
