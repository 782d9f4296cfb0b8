"""The trial runner: protocol -> trial list -> present -> responses -> session data.

The procedure of Fig. 3.3 with an interchangeable observer (Fig. 2.2):

1. :func:`~impep.experiments.trials.make_trial_list` -- the protocol's conditions, repeated and
   permuted per block with a seeded generator, numbered and scheduled (nominal onsets). The
   seed and the whole list are saved before the first trial
   (:meth:`impep.experiments.data.SessionRecorder.begin`).
2. for each trial: :func:`~impep.experiments.trials.build_stimulus` (lazy: only parameters;
   frames and sound are rendered by whoever needs them), ``backend.present(trial, stimulus)`` -> a
   :class:`~impep.experiments.responses.ResponseTimeline`, then its ``_events.tsv`` and
   ``_beh.tsv`` rows (:func:`impep.analysis.schema.trial_rows`), fsync'ed, committed in the
   journal.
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

import json
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from impep.analysis.schema import (
    AUDIO_SAMPLE_STEP_S,
    check_label,
    task_sidecars,
    trial_rows,
)
from impep.experiments.backends import SessionContext, backend_observer, create_backend
from impep.experiments.data import (
    MAX_AGE_YEARS,
    DatasetWriter,
    SessionRecorder,
    read_journal,
)
from impep.experiments.protocol import (
    Protocol,
    load_protocol,
    resolve_protocol_path,
)
from impep.experiments.responses import ExperimentSummary, summarise
from impep.experiments.trials import (
    Trial,
    TrialStimulus,
    build_stimulus,
    derive_seed,
    make_trial_list,
    seed_from_words,
    trial_seed,
    trials_from_plan,
    valid_observer_record,
)
from impep.models.errors import ConfigError, DataError, ProtocolError, check_range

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
    if observer is not None and not valid_observer_record(observer):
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
    dataset = DatasetWriter(dataset_root)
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


def _existing_observer(dataset: DatasetWriter, participant: str) -> dict[str, Any] | None:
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
    dataset = DatasetWriter(dataset_root)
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


def _register_participant(dataset: DatasetWriter, participant: str, backend: str,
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
        source = DatasetWriter(options.get("replay_from", dataset.root))
        row = source.participant(options.get("replay_participant") or participant) or {}
        parameters = row.get("observer_parameters")
        write(participant, observer=row.get("observer") or "human",
              observer_seed=row.get("observer_seed"),
              observer_parameters=None if parameters is None else json.loads(parameters),
              age=row.get("age"), sex=row.get("sex"))
        return
    write(participant, observer=kind, age=info.get("age"), sex=info.get("sex"))


def _run_locked(protocol: Protocol, dataset: DatasetWriter, recorder: SessionRecorder,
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
            events_sidecar, beh_sidecar = task_sidecars(protocol, backend_name)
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
                events, beh = trial_rows(protocol, trial, attempt, timeline, backend_name,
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
    dataset = DatasetWriter(dataset_root)
    for index, label in zip(range(first, first + n_participants),
                            study_labels(n_participants, first), strict=True):
        observer = _existing_observer(dataset, label)
        if observer is None:  # a new subject: draw from the population
            observer_seed = seed_from_words([study_seed & 0xFFFFFFFF, study_seed >> 32, index])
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
