"""The trial runner: protocol -> trial list -> present -> responses -> session data.

The procedure of Fig. 3.3 with an interchangeable observer (Fig. 2.2):

1. :func:`make_trial_list` -- the protocol's conditions, repeated and permuted per block with a
   seeded generator, numbered and scheduled (nominal onsets). The seed and the whole list are
   saved before the first trial (:meth:`impep.experiments.data.SessionRecorder.begin`).
2. for each trial: :func:`build_stimulus` (lazy: only parameters; frames and sound are rendered
   by whoever needs them), ``backend.present(trial, stimulus)`` -> a
   :class:`~impep.experiments.responses.ResponseTimeline`, then its ``_events.tsv`` and ``_beh.tsv``
   rows, fsync'ed, committed in the journal.
3. at the end, the experiment summary (sec. 3.2.2).

:func:`run_session` resumes an interrupted session (``resume=True``) at its first unfinished
trial with the saved trial list, marks the interrupted attempt, refuses a different protocol or
seed, and reports a finished session without touching it. The context experiments take each
subject's most ambiguous orientation from the pre-run (:func:`select_most_balanced`,
:func:`resolve_dependency`; with ``run_dependencies`` a missing pre-run is run first).
:func:`run_study` runs a whole simulated study, each subject's observer parameters drawn from
the observer's population distribution.

Examples
--------
>>> from impep.experiments.protocol import load_protocol
>>> from impep.experiments.runner import make_trial_list
>>> trials = make_trial_list(load_protocol("prerun-ambiguity"), seed=1)
>>> len(trials), sorted({t.visual_direction for t in trials})
(8, ['left', 'right'])
>>> trials == make_trial_list(load_protocol("prerun-ambiguity"), seed=1)
True
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from impep.analysis.schema import (
    AUDIO_MOTIONS,
    AUDIO_SAMPLE_STEP_S,
    BEH_COLUMNS,
    EVENTS_COLUMNS,
    VISUAL_DIRECTIONS,
    check_label,
    observer_trial,
    sidecar,
)
from impep.experiments.backends import SessionContext, backend_observer, create_backend
from impep.experiments.data import (
    MAX_AGE_YEARS,
    Dataset,
    SessionRecorder,
    plan_trial_line,
    read_journal,
)
from impep.experiments.protocol import (
    Protocol,
    format_orientation,
    load_protocol,
    parse_orientation,
    resolve_protocol_path,
    visual_params_class,
)
from impep.experiments.responses import ExperimentSummary, ResponseTimeline, summarise
from impep.models.errors import ConfigError, DataError, ProtocolError, check_range
from impep.models.observers import ObserverTrial

__all__ = [
    "Trial",
    "TrialStimulus",
    "DependencyChoice",
    "SessionResult",
    "derive_seed",
    "trial_seed",
    "make_trial_list",
    "trials_from_plan",
    "load_saved_plan",
    "build_stimulus",
    "select_most_balanced",
    "resolve_dependency",
    "run_session",
    "run_study",
    "study_labels",
    "AUDIO_SAMPLE_STEP_S",
]



# --------------------------------------------------------------------------------------------
# Seeds


def _seed_from(words: Iterable[int]) -> int:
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
    return _seed_from([base & 0xFFFFFFFF, base >> 32, *words])


def trial_seed(session_seed: int, number: int) -> int:
    """The seed of trial ``number`` (1-based) of a session: its own independent stream."""
    return _seed_from([int(session_seed) & 0xFFFFFFFF, int(session_seed) >> 32, int(number)])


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


def load_saved_plan(recorder: SessionRecorder) -> tuple[dict[str, Any], list[Trial]]:
    """A session's saved plan and its trials, checked before a resume uses them.

    The plan is read and compared with the journal's ``begin`` record by
    :meth:`~impep.experiments.data.SessionRecorder.load_plan` (number of trials, seed, the
    digests of the plan and of the protocol copy); then each trial's fields
    (:func:`trials_from_plan`) and the simulated observer and dependency choice it saved.

    Raises
    ------
    DataError
        Naming the plan (or the protocol copy, or the journal) with what is wrong; nothing is
        changed.
    """
    plan = recorder.load_plan()
    trials = trials_from_plan(plan, recorder.plan_path)
    observer = plan.get("observer")
    if observer is not None and not _valid_observer(observer):
        raise DataError("the session plan's field 'observer' must be null or an object with a "
                        "'kind' text, 'parameters' (names -> finite numbers, or null) and a "
                        "'seed' (whole number or null): the trial list was changed outside "
                        "impep; restore it from a backup", path=str(recorder.plan_path))
    dependency = plan.get("dependency")
    if dependency is not None and not (
            isinstance(dependency, dict)
            and all(isinstance(dependency.get(k), str)
                    for k in ("protocol", "factor", "level", "source"))
            and set(dependency) <= {"protocol", "factor", "level", "source", "table"}
            and isinstance(dependency.get("table", []), list)):
        raise DataError("the session plan's field 'dependency' must be null or an object with "
                        "the 'protocol', 'factor', 'level' and 'source' texts and a 'table' "
                        "list: the trial list was changed outside impep; restore it from a "
                        "backup", path=str(recorder.plan_path))
    return plan, trials


def _valid_observer(observer: Any) -> bool:
    if not (isinstance(observer, dict) and isinstance(observer.get("kind"), str)):
        return False
    parameters, seed = observer.get("parameters"), observer.get("seed")
    return ((parameters is None or (isinstance(parameters, dict)
                                    and all(_is_real(v) for v in parameters.values())))
            and (seed is None or _is_whole(seed, 0)))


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


@dataclass(frozen=True)
class DependencyChoice:
    """The level chosen from a subject's earlier protocol.

    Attributes
    ----------
    protocol : str
        The earlier protocol's name.
    factor, level : str
        What was chosen (``orientation``, ``"-45/+45"``).
    source : str
        The session folder the results came from (relative to the dataset root).
    table : list of dict
        Per level: mean ``percent_a``, ``percent_b``, ``imbalance`` (|%A - %B|), ``n_trials``.
    """

    protocol: str
    factor: str
    level: str
    source: str
    table: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """JSON form."""
        return asdict(self)


def select_most_balanced(rows: Iterable[Mapping[str, Any]],
                         factor: str = "orientation") -> tuple[str, list[dict[str, Any]]]:
    """The level whose coherent (A) and incoherent (B) times are most balanced (sec. 3.2.2).

    For each level of ``factor`` the subject's mean percentages of A and B time over its trials
    are compared; the chosen level has the smallest ``|%A - %B|`` (percent of trial time). Ties
    go to the level with more answered time (%A + %B), then to the first in order of
    appearance.

    Parameters
    ----------
    rows : iterable of mapping
        Trial rows with ``factor``, ``percent_a`` and ``percent_b`` (a ``_beh.tsv``).
    factor : str
        The column to choose a level of.

    Returns
    -------
    level : str
    table : list of dict
        Per level (in order of appearance): ``level``, ``n_trials``, ``percent_a``,
        ``percent_b``, ``imbalance``.

    Raises
    ------
    DataError
        When no row has a level.

    Examples
    --------
    >>> rows = [{"orientation": o, "percent_a": a, "percent_b": b}
    ...         for o, a, b in [("-23/+23", 80, 10), ("-45/+45", 45, 40), ("-45/+45", 40, 50),
    ...                         ("-68/+68", 15, 75)]]
    >>> select_most_balanced(rows)[0]
    '-45/+45'
    """
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for row in rows:
        level = row.get(factor)
        if level is None:
            continue
        groups.setdefault(str(level), []).append(row)
    if not groups:
        raise DataError(f"no trials with a {factor} level to choose from")
    table = []
    for level, members in groups.items():
        a = math.fsum(float(r["percent_a"]) for r in members) / len(members)
        b = math.fsum(float(r["percent_b"]) for r in members) / len(members)
        table.append({"level": level, "n_trials": len(members), "percent_a": a,
                      "percent_b": b, "imbalance": abs(a - b)})
    best = min(range(len(table)), key=lambda i: (table[i]["imbalance"],
                                                  -(table[i]["percent_a"]
                                                    + table[i]["percent_b"]), i))
    return table[best]["level"], table


def resolve_dependency(protocol: Protocol, dataset_root: str | Path, participant: str,
                       session: str) -> DependencyChoice:
    """Choose the dependent level from the participant's finished earlier session.

    The earlier protocol's session with the same label is used when it is finished; otherwise
    the participant's other finished session of that protocol that finished last (by the time
    of its journal's ``finished`` record; equal times go to the higher session label, compared
    as numbers when both are numbers). Unfinished sessions are never used.

    Raises
    ------
    DataError
        When the earlier protocol was not run, or not finished, for this participant (the
        message says which command to run), when a journal is damaged, or when the finished
        session's committed trials were changed outside impep
        (:meth:`~impep.experiments.data.SessionRecorder.check_committed`).
    """
    if protocol.depends_on is None:
        raise ConfigError(f"{protocol.name} has no depends_on")
    dependency = _dependency_protocol(protocol)
    dataset = Dataset(dataset_root)
    subject = Path(dataset_root) / f"sub-{participant}"
    labels = [session] + sorted((p.name[4:] for p in subject.glob("ses-*")
                                 if p.name[4:] != session), key=_label_order)
    incomplete = None
    finished: list[tuple[str, str, SessionRecorder]] = []  # (finished time, label, recorder)
    for label in labels:
        try:
            recorder = SessionRecorder(dataset, participant, label, dependency.task)
        except ConfigError:  # a folder whose name is not a BIDS label: not impep's
            continue
        if not recorder.exists():
            continue
        records, _ = read_journal(recorder.journal_path)
        times = [str(r.get("time", "")) for r in records if r.get("event") == "finished"]
        if not times:
            incomplete = incomplete or label
            continue
        if label == session:
            finished = [(times[-1], label, recorder)]
            break
        finished.append((times[-1], label, recorder))
    if finished:
        _, _, recorder = max(finished, key=lambda f: (f[0], _label_order(f[1])))
        recorder.check_committed()  # its trials as recorded, not as edited since
        level, table = select_most_balanced(recorder.beh_rows(), protocol.depends_on.factor)
        return DependencyChoice(dependency.name, protocol.depends_on.factor, level,
                                recorder.folder.relative_to(dataset.root).as_posix(), table)
    if incomplete is not None:
        raise DataError(f"{protocol.name} needs the {protocol.depends_on.factor} chosen by "
                        f"{dependency.name}, whose session ses-{incomplete} of sub-{participant}"
                        f" is not finished: run `impep run {dependency.name} --participant "
                        f"{participant} --session {incomplete} --resume` first",
                        path=str(subject))
    raise DataError(f"{protocol.name} needs the {protocol.depends_on.factor} chosen by "
                    f"{dependency.name} for sub-{participant}: run `impep run "
                    f"{dependency.name} --participant {participant} --session {session}` first",
                    path=str(Path(dataset_root)))


def _label_order(label: str) -> tuple[int, int, str]:
    """Session labels in natural order: numbers by value (``2`` before ``10``), then text."""
    return (0, int(label), label) if label.isdigit() else (1, 0, label)


def _dependency_protocol(protocol: Protocol) -> Protocol:
    folder = protocol.source_path.parent if protocol.source_path else None
    return load_protocol(resolve_protocol_path(protocol.depends_on.protocol, relative_to=folder))


# --------------------------------------------------------------------------------------------
# Sessions


@dataclass
class SessionResult:
    """What :func:`run_session` did.

    Attributes
    ----------
    participant, session, task, protocol : str
        Which session.
    folder : Path
        The session folder.
    seed : int
        The session seed.
    n_trials : int
        Trials in the plan.
    recorded_now : int
        Trials recorded by this call.
    resumed : bool
        Whether an existing session was continued.
    already_finished : bool
        Whether the session was finished before this call (nothing was recorded).
    interrupted : list of dict
        Interrupted attempts (trial, attempt, reason), oldest first.
    summary : ExperimentSummary
        Averages over every recorded trial of the session.
    dependency : DependencyChoice or None
        The level taken from an earlier protocol.
    observer : dict or None
        The simulated observer (kind, parameters, seed).
    plan_checked : bool
        Whether the saved trial list and protocol copy were compared with the digests of the
        journal's ``begin`` record (always for a new session; False when a session recorded
        by an impep from before those digests was resumed: its number of trials, seed and
        protocol hash were still compared).
    """

    participant: str
    session: str
    task: str
    protocol: str
    folder: Path
    seed: int
    n_trials: int
    recorded_now: int
    resumed: bool
    already_finished: bool
    interrupted: list[dict[str, Any]]
    summary: ExperimentSummary
    dependency: DependencyChoice | None = None
    observer: Mapping[str, Any] | None = None
    plan_checked: bool = True


EventCallback = Callable[[str, Mapping[str, Any]], None]


def _coerce_protocol(protocol: Protocol | str | Path) -> Protocol:
    return protocol if isinstance(protocol, Protocol) else load_protocol(protocol)


def _typical_observer(kind: str) -> dict[str, Any]:
    from impep.experiments.backends import make_observer

    return {"kind": kind, "parameters": make_observer(kind).params.flat(), "seed": None}


def _existing_observer(dataset: Dataset, participant: str) -> dict[str, Any] | None:
    """The simulated observer ``participants.tsv`` already records for ``participant``."""
    from impep.experiments.backends import OBSERVERS

    row = dataset.participant(participant)
    if row is None or row.get("observer") not in OBSERVERS:
        return None
    parameters = row.get("observer_parameters")
    return {"kind": row["observer"], "seed": row.get("observer_seed"),
            "parameters": json.loads(parameters) if parameters else None}


def _check_reports(observer: Mapping[str, Any], protocol: Protocol, participant: str) -> None:
    from impep.experiments.backends import OBSERVERS

    kind = observer["kind"]
    if kind not in OBSERVERS:
        raise ConfigError(f"unknown simulated observer {kind!r} (known: {', '.join(OBSERVERS)})")
    if protocol.response.report not in OBSERVERS[kind][0].reports:
        raise DataError(f"sub-{participant} is a simulated {kind} observer, which cannot report "
                        f"{protocol.response.report} ({protocol.name}); use another participant "
                        "label")


def _key(state: str, key_a: str, key_b: str) -> str | None:
    return {"A": key_a, "B": key_b, "both": f"{key_a}+{key_b}"}.get(state)


def _trial_rows(protocol: Protocol, trial: Trial, attempt: int, timeline: ResponseTimeline,
                backend: str, stimulus: TrialStimulus) -> tuple[list[dict], dict]:
    timing, response = protocol.timing, protocol.response
    stimulus_onset = trial.onset_s + timing.fixation_s
    events: list[dict] = []
    if timing.fixation_s > 0:
        events.append({"onset": trial.onset_s, "duration": timing.fixation_s,
                       "trial_type": "fixation", "trial": trial.number})
    events.append({"onset": stimulus_onset, "duration": timing.stimulus_s,
                   "trial_type": "stimulus", "trial": trial.number})
    for interval in timeline.intervals:
        events.append({"onset": stimulus_onset + interval.start_s,
                       "duration": interval.end_s - interval.start_s,
                       "trial_type": "response", "trial": trial.number,
                       "response": interval.state,
                       "key": _key(interval.state, response.key_a, response.key_b)})
    measures = timeline.summary()
    angles = stimulus.orientation_deg
    beh = {
        "trial": trial.number, "run": trial.run, "block": trial.block,
        "trial_in_run": trial.trial_in_run, "attempt": attempt, "trial_onset": trial.onset_s,
        "trial_duration": timing.fixation_s + timing.stimulus_s,
        "stimulus_onset": stimulus_onset,
        "stimulus_duration": timing.stimulus_s, "condition": trial.condition,
        "orientation": None if angles is None else format_orientation(*angles),
        "orientation_a_deg": None if angles is None else angles[0],
        "orientation_b_deg": None if angles is None else angles[1],
        "visual_direction": trial.visual_direction, "audio_motion": trial.audio_motion,
        "visual_stimulus": stimulus.visual_generator or "none", "report": response.report,
        "percent_a": measures["percent_a"], "percent_b": measures["percent_b"],
        "percent_both": measures["percent_both"], "percent_none": measures["percent_none"],
        "switches": measures["switches"], "first_response": measures["first_response_s"],
        "dropped_frames": timeline.meta.get("dropped_frames"), "backend": backend,
        "trial_seed": trial.seed,
    }
    # what the backend measured, where the schema has a column (frame intervals, audio offset)
    beh.update({k: v for k, v in timeline.meta.items() if k in _BEH_NAMES and k not in beh})
    return events, beh


_BEH_NAMES = frozenset(c.name for c in BEH_COLUMNS)


def _sidecars(protocol: Protocol, backend: str) -> tuple[dict, dict]:
    import platform

    from impep import version

    r = protocol.response
    meaning = {"A": f"{r.meaning_a} (key {r.key_a.upper()} held)",
               "B": f"{r.meaning_b} (key {r.key_b.upper()} held)",
               "both": "both keys held at once", "none": "no key held: unsure"}
    common = {"TaskName": protocol.task, "TaskDescription": protocol.title,
              "Instructions": protocol.instructions.text}
    presentation = {"OperatingSystem": f"{platform.system()} {platform.release()}",
                    "SoftwareName": "impep", "SoftwareVersion": version(),
                    "Code": f"impep.experiments.runner with the {backend} backend at the start of "
                            "the session (each trial's backend is in _beh.tsv)"}
    events = sidecar(EVENTS_COLUMNS, levels={"response": meaning},
                     extra={**common, "StimulusPresentation": presentation})
    beh = sidecar(BEH_COLUMNS, extra={
        **common, "ProtocolName": protocol.name, "ProtocolReference": protocol.reference})
    return events, beh


def _plan(protocol: Protocol, participant: str, session: str, seed: int, seed_source: str,
          trials: list[Trial], backend: str, observer: Mapping[str, Any] | None,
          dependency: DependencyChoice | None, recorder: SessionRecorder) -> dict[str, Any]:
    from impep import environment, version

    return {
        "impep_version": version(),
        "environment": environment(),
        "protocol": {"name": protocol.name, "hash": protocol.canonical_hash(),
                     "file": recorder.protocol_path.name},
        "participant": participant, "session": session, "task": protocol.task,
        "seed": seed, "seed_source": seed_source, "backend": backend,
        "observer": dict(observer) if observer else None,
        "dependency": dependency.to_dict() if dependency else None,
        "n_trials": len(trials), "trials": [t.to_dict() for t in trials],
    }


def run_session(protocol: Protocol | str | Path, *, dataset_root: str | Path, participant: str,
                session: str = "1", backend: str = "simulated",
                backend_options: Mapping[str, Any] | None = None, seed: int | None = None,
                seed_base: int | None = None, resume: bool = False,
                observer: Mapping[str, Any] | None = None, run_dependencies: bool = False,
                participant_info: Mapping[str, Any] | None = None, durable: bool | None = None,
                on_event: EventCallback | None = None) -> SessionResult:
    """Run (or resume) one session of a protocol and write it as BIDS data.

    Parameters
    ----------
    protocol : Protocol, str or Path
        The protocol (or its path or shipped name).
    dataset_root : str or Path
        The BIDS dataset to write into.
    participant, session : str
        Pseudonymous labels (letters and digits).
    backend : str
        Presentation backend (``simulated``, ``replay`` or a registered one).
    backend_options : mapping, optional
        Options of the backend (``time_scale``; ``replay_from``).
    seed : int, optional
        The session seed. Default: derived from ``seed_base`` (default the protocol's ``seed``),
        the task and the labels (:func:`derive_seed`).
    seed_base : int, optional
        Base of the derived seed (a study seed).
    resume : bool
        Continue an existing session at its first unfinished trial (start it if it never
        began; report a finished one and return).
    observer : mapping, optional
        ``{"kind", "parameters", "seed"}`` of the simulated observer. Simulated backend only.
        Default: the observer ``participants.tsv`` records for this participant, else the
        protocol's observer kind with the typical parameters.
    run_dependencies : bool
        Run a missing or unfinished earlier protocol (the pre-run) first, with the same
        participant, session, backend and observer.
    participant_info : mapping, optional
        ``age`` and ``sex`` for ``participants.tsv``.
    durable : bool, optional
        fsync each trial (:class:`~impep.experiments.data.SessionRecorder`). Default: yes, except
        for the simulated backend, whose sessions are reproducible from their seeds (a killed
        process loses no finished trial either way; only a power cut could).
    on_event : callable, optional
        ``on_event(kind, info)`` with kinds ``"session"`` (start), ``"trial"`` (each
        recorded trial), ``"rest"``, ``"dependency"`` and ``"finished"``; for progress display.

    Returns
    -------
    SessionResult

    Raises
    ------
    DataError
        When the session exists and ``resume`` is False, when the saved session has another
        protocol, seed or observer, when another process records it, or when a dependency is
        missing.
    ProtocolError, ConfigError
        For an invalid protocol, label or backend.
    """
    protocol = _coerce_protocol(protocol)
    check_label("participant", participant)
    check_label("session", session)
    emit = on_event or (lambda kind, info: None)
    dataset = Dataset(dataset_root)
    dataset.ensure()
    durable = backend != "simulated" if durable is None else bool(durable)
    recorder = SessionRecorder(dataset, participant, session, protocol.task, durable=durable)
    info = dict(participant_info or {})
    if backend_observer(backend) is None and any(info.get(k) is not None
                                                 for k in ("age", "sex")):
        raise ConfigError(f"--age/--sex describe a person; with the {backend} backend the "
                          "participant is a simulated observer or a replayed recording, whose "
                          "row in participants.tsv comes from the model or the recording")
    if info.get("age") is not None:
        check_range("age", info["age"], low=0, high=MAX_AGE_YEARS)
    if backend == "simulated":
        if observer is None:
            observer = (_existing_observer(dataset, participant)
                        or _typical_observer(protocol.simulation.observer))
        _check_reports(observer, protocol, participant)
    elif observer is not None:
        raise ConfigError("a simulated observer was given but the backend is "
                          f"{backend!r}; use --backend simulated")
    dependency = None
    if protocol.depends_on is not None and not (resume and recorder.exists()):
        try:
            dependency = resolve_dependency(protocol, dataset.root, participant, session)
        except DataError:
            if not run_dependencies:
                raise
            dep_protocol = _dependency_protocol(protocol)
            run_session(dep_protocol, dataset_root=dataset_root, participant=participant,
                        session=session, backend=backend, backend_options=backend_options,
                        seed_base=seed_base, resume=True, observer=observer,
                        run_dependencies=True, participant_info=participant_info,
                        durable=durable, on_event=on_event)
            dependency = resolve_dependency(protocol, dataset.root, participant, session)
        emit("dependency", {"choice": dependency})
    with recorder.lock():
        return _run_locked(protocol, dataset, recorder, participant, session, backend,
                           dict(backend_options or {}), seed, seed_base, resume, observer,
                           dependency, info, emit)


def _check_resume(protocol: Protocol, plan: Mapping[str, Any], seed: int | None,
                  seed_base: int | None, participant: str, session: str,
                  observer: Mapping[str, Any] | None, recorder: SessionRecorder) -> None:
    """Refuse to resume with another protocol, seed or observer than the session's.

    Without ``seed`` and ``seed_base`` the saved seed is used: only a seed that was asked for
    and differs is refused.
    """
    saved = plan["protocol"]
    if saved["hash"] != protocol.canonical_hash():
        try:
            from impep.experiments.protocol import parse_protocol

            old = parse_protocol(recorder.protocol_path.read_text(encoding="utf-8"),
                                 source=recorder.protocol_path)
            changed = ", ".join(protocol.differences(old)) or "content"
        except (OSError, ValueError, ProtocolError):
            changed = "content"
        raise DataError(f"refusing to resume: the protocol differs from the one this session "
                        f"was started with ({saved.get('name')}; changed: {changed}); the "
                        f"saved copy is {recorder.protocol_path.name}", path=str(recorder.folder))
    if seed is not None and int(plan["seed"]) != int(seed):
        raise DataError(f"refusing to resume: --seed {seed} differs from the seed "
                        f"{plan['seed']} this session was started with (pass the saved seed, "
                        "or omit --seed to use it)", path=str(recorder.plan_path))
    if seed is None and seed_base is not None:
        derived = derive_seed(seed_base, protocol.task, participant, session)
        if derived != int(plan["seed"]):
            raise DataError(f"refusing to resume: the study seed {seed_base} gives this session "
                            f"the seed {derived}, not the seed {plan['seed']} it was started "
                            "with (pass the study's original --seed, or omit --seed to use the "
                            "saved one)", path=str(recorder.plan_path))
    saved_observer = plan.get("observer")
    if observer is not None and saved_observer is not None and (
            saved_observer.get("kind") != observer.get("kind")
            or not _same_parameters(saved_observer.get("parameters"),
                                    observer.get("parameters"))):
        raise DataError("refusing to resume: the simulated observer differs from the one this "
                        "session was started with", path=str(recorder.plan_path))


def _same_parameters(a: Mapping | None, b: Mapping | None) -> bool:
    a, b = dict(a or {}), dict(b or {})
    return a.keys() == b.keys() and all(math.isclose(float(a[k]), float(b[k]), rel_tol=1e-12,
                                                     abs_tol=1e-12) for k in a)


def _register_participant(dataset: Dataset, participant: str, backend: str,
                          observer: Mapping[str, Any] | None, info: Mapping[str, Any],
                          options: Mapping[str, Any], *, check_only: bool = False) -> None:
    """Record who answers in ``participants.tsv`` (or, ``check_only``, raise what would
    conflict without writing)."""
    write = dataset.check_participant if check_only else dataset.add_participant
    kind = backend_observer(backend)
    if backend == "simulated" and observer is not None:
        write(participant, observer=observer["kind"], observer_seed=observer.get("seed"),
              observer_parameters=observer.get("parameters"))
        return
    if kind is None:  # a replay: who answered is whoever was recorded
        source = Dataset(options.get("replay_from", dataset.root))
        row = source.participant(options.get("replay_participant") or participant) or {}
        parameters = row.get("observer_parameters")
        write(participant, observer=row.get("observer") or "human",
              observer_seed=row.get("observer_seed"),
              observer_parameters=None if parameters is None else json.loads(parameters),
              age=row.get("age"), sex=row.get("sex"))
        return
    write(participant, observer=kind, age=info.get("age"), sex=info.get("sex"))


def _run_locked(protocol: Protocol, dataset: Dataset, recorder: SessionRecorder,
                participant: str, session: str, backend_name: str, options: dict,
                seed: int | None, seed_base: int | None, resume: bool,
                observer: Mapping[str, Any] | None, dependency: DependencyChoice | None,
                participant_info: Mapping[str, Any], emit: Callable) -> SessionResult:
    # Order (DESIGN sec. 3: nothing recorded is lost because of an error): everything is
    # checked -- the saved session, the backend and its options, the participant row -- and
    # the backend started before the first byte of a new session is written; a finished
    # session is reported from its journal without touching a file.
    resumed = recorder.exists()
    if resumed:
        if not resume:
            raise DataError(f"sub-{participant} ses-{session} task-{protocol.task} already "
                            "exists: pass --resume to continue it, or choose another --session",
                            path=str(recorder.folder))
        plan, trials = load_saved_plan(recorder)  # compared with the journal's begin record
        _check_resume(protocol, plan, seed, seed_base, participant, session, observer,
                      recorder)
        observer = plan.get("observer") or observer
        dependency = (DependencyChoice(**plan["dependency"]) if plan.get("dependency")
                      else dependency)
        plan_checked = recorder.plan_digested()
        state = recorder.read_state()
        if state.finished:  # reported and left alone, once its recorded files are checked
            recorder.check_committed(state)
            return _already_finished(protocol, recorder, plan, state, trials, dependency,
                                     observer, emit, plan_checked)
    else:
        if seed is None:
            base = protocol.seed if seed_base is None else seed_base
            seed = derive_seed(base, protocol.task, participant, session)
            seed_source = (f"derived from base seed {base}, task {protocol.task}, participant "
                           f"{participant}, session {session}")
        else:
            seed_source = "given"
        trials = make_trial_list(protocol, seed, dependency={dependency.factor: dependency.level}
                                 if dependency else None)
        plan = _plan(protocol, participant, session, seed, seed_source, trials, backend_name,
                     observer, dependency, recorder)
        plan_checked = True
        from impep.experiments.data import RecoveryState

        state = RecoveryState()
    context = SessionContext(protocol, participant, session, dataset.root, int(plan["seed"]),
                             observer)
    backend = create_backend(backend_name, context, options)  # unknown names, bad options
    _register_participant(dataset, participant, backend_name, observer, participant_info,
                          options, check_only=True)
    if resumed:
        state = recorder.recover()
        if len(state.done) == len(trials):  # the last trial was committed, not the finish
            recorder.finish(_summary_record(protocol, recorder, plan, state, dependency))
            return _already_finished(protocol, recorder, plan, state, trials, dependency,
                                     observer, emit, plan_checked)
    remaining = [t for t in trials if t.number not in state.done]
    backend.start(context)
    try:
        _register_participant(dataset, participant, backend_name, observer, participant_info,
                              options)
        if resumed:
            recorder.note({"event": "resume", "completed": len(state.done),
                           "backend": backend_name})
        else:
            events_sidecar, beh_sidecar = _sidecars(protocol, backend_name)
            recorder.begin(plan, protocol.source_text, events_sidecar=events_sidecar,
                           beh_sidecar=beh_sidecar)
        emit("session", {"protocol": protocol, "participant": participant, "session": session,
                         "n_trials": len(trials), "remaining": len(remaining),
                         "resumed": resumed, "interrupted": list(state.interrupted),
                         "seed": plan["seed"], "folder": recorder.folder,
                         "plan_checked": plan_checked})
        recorded = 0
        recorder.note({"event": "calibration", "result": dict(backend.calibrate())})
        backend.instruct(protocol.instructions.text)
        previous: Trial | None = None
        for trial in remaining:
            if previous is not None and trial.run != previous.run:
                backend.rest(protocol.timing.rest_between_runs_s, protocol.instructions.rest)
                emit("rest", {"after_run": previous.run})
            elif (previous is not None and trial.block != previous.block
                  and protocol.timing.rest_between_blocks_s > 0):
                backend.rest(protocol.timing.rest_between_blocks_s, protocol.instructions.rest)
                emit("rest", {"after_block": previous.block})
            attempt = state.next_attempt(trial.number)
            state.attempts[trial.number] = attempt
            recorder.start_trial(trial.number, attempt, trial.run)
            try:
                stimulus = build_stimulus(protocol, trial)
                timeline = backend.present(trial, stimulus)
                if abs(timeline.duration_s - protocol.timing.stimulus_s) > 1e-6:
                    raise DataError(f"backend {backend_name} returned a {timeline.duration_s:g} s"
                                    f" time line for a {protocol.timing.stimulus_s:g} s stimulus")
                events, beh = _trial_rows(protocol, trial, attempt, timeline, backend_name,
                                          stimulus)
                recorder.write_trial(trial.number, attempt, trial.run, events, beh)
            except KeyboardInterrupt:
                recorder.mark_interrupted(trial.number, attempt, "interrupted by the user "
                                          "(Ctrl-C); finished trials are saved")
                raise
            except Exception as exc:
                recorder.mark_interrupted(trial.number, attempt,
                                          f"{type(exc).__name__}: {exc}")
                raise
            state.done[trial.number] = attempt
            recorded += 1
            emit("trial", {"trial": trial, "attempt": attempt, "timeline": timeline,
                           "done": len(state.done), "n_trials": len(trials)})
            previous = trial
        backend.instruct(protocol.instructions.end)
    finally:
        backend.stop()
    record = _summary_record(protocol, recorder, plan, state, dependency)
    recorder.finish(record)
    summary = _summarise(protocol, recorder)
    emit("finished", {"already": False, "summary": summary})
    return SessionResult(participant, session, protocol.task, protocol.name, recorder.folder,
                         int(plan["seed"]), len(trials), recorded, resumed, False,
                         list(state.interrupted), summary, dependency, observer, plan_checked)


def _already_finished(protocol: Protocol, recorder: SessionRecorder, plan: Mapping[str, Any],
                      state, trials: list[Trial], dependency: DependencyChoice | None,
                      observer: Mapping[str, Any] | None, emit: Callable,
                      plan_checked: bool) -> SessionResult:
    summary = _summarise(protocol, recorder)
    emit("finished", {"already": True, "summary": summary})
    return SessionResult(recorder.participant, recorder.session, protocol.task, protocol.name,
                         recorder.folder, int(plan["seed"]), len(trials), 0, True, True,
                         state.interrupted, summary, dependency, observer, plan_checked)


def _summarise(protocol: Protocol, recorder: SessionRecorder) -> ExperimentSummary:
    return summarise(recorder.beh_rows(), list(protocol.factors),
                     levels={name: f.levels for name, f in protocol.factors.items()})


def _summary_record(protocol: Protocol, recorder: SessionRecorder, plan: Mapping[str, Any],
                    state, dependency: DependencyChoice | None) -> dict[str, Any]:
    summary = _summarise(protocol, recorder)
    return {
        "protocol": protocol.name, "task": protocol.task,
        "participant": recorder.participant, "session": recorder.session,
        "seed": plan["seed"], "report": protocol.response.report,
        "meaning": {"A": protocol.response.meaning_a, "B": protocol.response.meaning_b},
        "observer": plan.get("observer"),
        "dependency": dependency.to_dict() if dependency else None,
        "interrupted_attempts": list(state.interrupted),
        **summary.to_dict(),
    }


# --------------------------------------------------------------------------------------------
# Studies


def study_labels(n_participants: int, first: int = 1) -> list[str]:
    """Participant labels ``01``, ``02``, ... (zero-padded to at least two digits)."""
    if int(n_participants) < 1:
        raise ConfigError(f"participants must be >= 1, got {n_participants}")
    last = first + n_participants - 1
    width = max(2, len(str(last)))
    return [f"{i:0{width}d}" for i in range(first, last + 1)]


def run_study(protocol: Protocol | str | Path, *, dataset_root: str | Path,
              n_participants: int, seed: int | None = None, session: str = "1",
              resume: bool = False, backend_options: Mapping[str, Any] | None = None,
              population=None, first: int = 1, durable: bool = False,
              on_event: EventCallback | None = None) -> list[SessionResult]:
    """A whole simulated study: ``n_participants`` simulated subjects through the protocol.

    Each subject's observer parameters are drawn from the observer's population distribution
    (``population``, default :meth:`~impep.models.observers.BistableCoherenceObserver.population` or
    its audio-visual counterpart) with the seed ``SeedSequence([seed, i])`` of participant
    ``i`` (independent of how many are run), and recorded in ``participants.tsv``; a
    participant already recorded there as a simulated observer keeps that observer (the same
    simulated subject goes through several experiments, as the thesis's subjects did). The
    session seeds derive from the labels and ``seed`` when it is given (every session of the
    study, the pre-runs included, then uses it); without ``seed`` each session uses its own
    protocol's seed, so a subject's pre-run is the same session whether it is run on its own
    or as this study's dependency (and ``--resume`` finds it). Earlier protocols the protocol
    depends on (the pre-run) are run first for each subject.

    ``durable`` fsyncs every trial as for people (off by default: a simulated study is
    reproducible from its seed).

    Returns
    -------
    list of SessionResult
        One per participant, in label order.
    """
    protocol = _coerce_protocol(protocol)
    from impep.experiments.backends import OBSERVERS

    kind = protocol.simulation.observer
    observer_cls = OBSERVERS[kind][0]
    population = population or observer_cls.population()
    study_seed = protocol.seed if seed is None else int(seed)
    results = []
    dataset = Dataset(dataset_root)
    for index, label in zip(range(first, first + n_participants),
                            study_labels(n_participants, first), strict=True):
        observer = _existing_observer(dataset, label)
        if observer is None:  # a new subject: draw from the population
            observer_seed = _seed_from([study_seed & 0xFFFFFFFF, study_seed >> 32, index])
            params = population.draw(1, rng=observer_seed)[0]
            observer = {"kind": kind, "parameters": params.flat(), "seed": observer_seed}
        if on_event:
            on_event("participant", {"label": label, "index": index - first,
                                     "n_participants": n_participants})
        results.append(run_session(protocol, dataset_root=dataset_root, participant=label,
                                   session=session, backend="simulated",
                                   backend_options=backend_options,
                                   seed_base=None if seed is None else study_seed,
                                   resume=resume, observer=observer, run_dependencies=True,
                                   durable=durable, on_event=on_event))
    return results
