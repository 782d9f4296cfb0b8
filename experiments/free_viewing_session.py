"""Free-viewing sessions (sec. 6.2.1): plan, present, record, resume.

The session of the ``free-viewing-vr`` protocol (:mod:`impep.experiments.free_viewing`), a
sibling of the ch. 3 sessions (:func:`impep.experiments.runner.run_session`) and of the ch. 5
active-perception runs (:func:`impep.experiments.active_perception.run_active_session`), each
with its own result type. It plans the rooms (saved with their seed before the first one),
presents each through the window (the display code:
:class:`impep.experiments.presentation.vr_trials.RoomPresentation`) and records it
crash-safely (:class:`impep.experiments.presentation.eyetracking.FreeViewingRecorder`);
``--resume`` goes on with the first room not yet recorded.
"""

from __future__ import annotations

import json
import platform
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from impep.experiments.free_viewing import (
    KIND,
    FreeViewingProtocol,
    VRTrial,
    load_free_viewing_protocol,
    make_vr_trials,
)
from impep.experiments.presentation.eyetracking import FreeViewingRecorder
from impep.experiments.presentation.vr_trials import RoomPresentation, room_tracker
from impep.models.errors import ConfigError, DataError

__all__ = ["FreeViewingResult", "run_free_viewing", "run_from_cli"]


@dataclass
class FreeViewingResult:
    """What :func:`run_free_viewing` did."""

    participant: str
    session: str
    task: str
    folder: Path
    seed: int
    n_trials: int
    recorded_now: int
    resumed: bool
    trials: list[dict[str, Any]]


def run_free_viewing(protocol: FreeViewingProtocol | str | Path, *, dataset_root: str | Path,
                     participant: str, session: str = "1", seed: int | None = None,
                     resume: bool = False, window_options: Mapping[str, Any] | None = None,
                     tracker=None, participant_info: Mapping[str, Any] | None = None,
                     on_event: Callable[[str, Mapping[str, Any]], None] | None = None
                     ) -> FreeViewingResult:
    """Run (or resume) a free-viewing session in the ``window`` backend's window.

    Parameters
    ----------
    protocol : FreeViewingProtocol, str or Path
    dataset_root : str or Path
        The BIDS dataset.
    participant, session : str
        Labels.
    seed : int, optional
        Default: derived from the protocol's seed and the labels
        (:func:`impep.experiments.runner.derive_seed`).
    resume : bool
        Continue an interrupted session at its first unrecorded trial.
    window_options : mapping, optional
        :class:`~impep.experiments.presentation.window.WindowOptions` fields.
    tracker : EyeTracker, optional
        Replaces the protocol's tracker (tests, a real device).
    participant_info : mapping, optional
        ``age``, ``sex``.
    on_event : callable, optional
        ``on_event(kind, info)``: ``"session"``, ``"trial"``, ``"finished"``.

    Raises
    ------
    DataError
        When the session exists and ``resume`` is False, or was started with another protocol
        or seed.
    """
    from impep import environment, version
    from impep.analysis.schema import check_label
    from impep.experiments.data import DatasetWriter
    from impep.experiments.presentation.window import Screen, WindowOptions, parse_options
    from impep.experiments.trials import derive_seed
    from impep.stimuli.display import Display

    if not isinstance(protocol, FreeViewingProtocol):
        protocol = load_free_viewing_protocol(protocol)
    import impep.analysis.gaze  # noqa: F401 - heavy (JAX, dask): loaded now, not after the first room

    check_label("participant", participant)
    check_label("session", session)
    emit = on_event or (lambda kind, info: None)
    dataset = DatasetWriter(dataset_root)
    dataset.ensure()
    recorder = FreeViewingRecorder(dataset, participant, session, protocol.task)
    session_recorder = recorder.session
    options = parse_options(WindowOptions, dict(window_options or {}), "window")
    display = Display.preset(protocol.display.preset)
    info = dict(participant_info or {})
    with session_recorder.lock():
        # Order (as in experiments.runner): everything is checked and the window and the eye
        # tracker opened before the first byte of a new session is written; a finished session
        # is reported from its journal without touching a file.
        resumed = session_recorder.exists()
        if resumed:
            if not resume:
                raise DataError(f"sub-{participant} ses-{session} task-{protocol.task} already "
                                "exists: pass --resume to continue it, or choose another "
                                "--session", path=str(session_recorder.folder))
            plan = session_recorder.load_plan()
            if plan["protocol"]["hash"] != protocol.canonical_hash():
                raise DataError("refusing to resume: the protocol differs from the one this "
                                "session was started with", path=str(session_recorder.folder))
            if seed is not None and int(plan["seed"]) != int(seed):
                raise DataError(f"refusing to resume: --seed {seed} differs from the session's "
                                f"seed {plan['seed']} (pass the saved seed, or omit --seed to "
                                "use it)", path=str(session_recorder.plan_path))
            seed = int(plan["seed"])
            trials = [VRTrial(**t) for t in plan["trials"]]
            state = session_recorder.read_state()
            if not state.finished:
                dataset.check_participant(participant, observer="human", age=info.get("age"),
                                          sex=info.get("sex"))
                state = recorder.recover()
            if state.finished:  # its recorded files must still be what was committed
                session_recorder.check_committed(state)
            if state.finished or len(state.done) == len(trials):
                if not state.finished:  # the last trial was written from its kept recording
                    _finish(recorder, protocol, int(seed), trials, [])
                emit("finished", {"already": True})
                return FreeViewingResult(participant, session, protocol.task,
                                         session_recorder.folder, int(seed), len(trials), 0,
                                         True, [])
        else:
            from impep.experiments.data import RecoveryState

            if seed is None:
                seed = derive_seed(protocol.seed, protocol.task, participant, session)
            state = RecoveryState()
            trials = make_vr_trials(protocol, seed)
            plan = {"impep_version": version(), "environment": environment(), "kind": KIND,
                    "protocol": {"name": protocol.name, "hash": protocol.canonical_hash(),
                                 "file": session_recorder.protocol_path.name},
                    "participant": participant, "session": session, "task": protocol.task,
                    "seed": int(seed), "backend": "window", "n_trials": len(trials),
                    "trials": [t.to_dict() for t in trials]}
            dataset.check_participant(participant, observer="human", age=info.get("age"),
                                      sex=info.get("sex"))
        remaining = [t for t in trials if t.number not in state.done]

        def record_start() -> None:
            """The participant row and the plan (new) or the resume note, once all is open."""
            dataset.add_participant(participant, observer="human", age=info.get("age"),
                                    sex=info.get("sex"))
            if resumed:
                session_recorder.note({"event": "resume", "completed": len(state.done)})
                return
            from impep.experiments.data import atomic_write_text

            session_recorder.beh_folder.mkdir(parents=True, exist_ok=True)
            atomic_write_text(session_recorder.protocol_path, protocol.source_text)
            atomic_write_text(session_recorder.plan_path, json.dumps(plan, indent=1) + "\n")
            session_recorder.note_begin(plan)  # with the digests --resume checks

        own_tracker = tracker is None
        holder: dict[str, Any] = {}
        # (events before the session object exists -- the window's first focus -- are ignored)
        screen = Screen(display, options,
                        lambda t, n, d: holder["s"].on_key(t, n, d) if "s" in holder else None,
                        lambda t, f: holder["s"].on_focus(t, f) if "s" in holder else None,
                        caption="impep")
        recorded: list[dict[str, Any]] = []
        try:
            calibration = screen.calibrate(options.calibration_flips, 1.0 / display.refresh_hz)
            if own_tracker:
                tracker = room_tracker(protocol, (screen.width, screen.height), screen.clock)
            vr = RoomPresentation(protocol, recorder, screen, tracker, display, emit)
            holder["s"] = vr
            tracker.open()
            vr.read_gaze()
            record_start()
            emit("session", {"n_trials": len(trials), "remaining": len(remaining),
                             "resumed": resumed, "seed": seed,
                             "folder": session_recorder.folder})
            tracker_info = {"rate_hz": getattr(tracker, "rate_hz", protocol.eye_tracker.rate_hz),
                            "recorded_eye": protocol.eye_tracker.recorded_eye,
                            "manufacturer": "impep",
                            "model": f"{tracker.info.driver} eye tracker "
                                     f"({tracker.info.description})",
                            "method": "the mouse pointer stands in for gaze"
                            if tracker.info.driver == "mouse" else
                            f"replay of {tracker.info.address}"}
            recorder.write_sidecars(
                screen=vr.info, tracker=tracker_info,
                render_rate_hz=protocol.display.render_rate_hz,
                task={"task": protocol.task, "title": protocol.title,
                      "instructions": protocol.instructions.text, "version": version(),
                      "OperatingSystem": f"{platform.system()} {platform.release()}"})
            session_recorder.note({"event": "calibration", "result": {
                "backend": "window", "measured": {**calibration, "renderer": screen.renderer,
                                                  "key_clock": screen.key_clock},
                "eye_tracker": tracker_info}})
            vr.text(protocol.instructions.text)
            previous = None
            for trial in remaining:
                if previous is not None and protocol.timing.rest_between_trials_s > 0:
                    vr.text(protocol.instructions.rest)
                attempt = state.next_attempt(trial.number)
                state.attempts[trial.number] = attempt
                session_recorder.start_trial(trial.number, attempt, trial.number)
                vr.screen.show_text(trial.task_text)
                vr._guarded(lambda: vr.wait_key((vr.end_key, "space")))
                try:
                    record = vr.present(trial, attempt)
                    recorder.write_trial(record)
                except BaseException as exc:
                    session_recorder.mark_interrupted(trial.number, attempt,
                                                      f"{type(exc).__name__}: {exc}")
                    raise
                state.done[trial.number] = attempt
                summary = {"trial": trial.number, "scene": trial.scene,
                           "duration_s": record.scene_end - record.scene_onset,
                           "ended_by": record.ended_by, "fixations": len(record.fixations),
                           "gaze_samples": int(record.gaze.shape[0])}
                recorded.append(summary)
                emit("trial", summary)
                previous = trial
            vr.text(protocol.instructions.end)
        finally:
            if tracker is not None:
                tracker.close()
            screen.close()
        if len(state.done) == len(trials):
            _finish(recorder, protocol, int(seed), trials, recorded)
        emit("finished", {"already": False})
        return FreeViewingResult(participant, session, protocol.task, session_recorder.folder,
                                 int(seed), len(trials), len(recorded), resumed, recorded)


def _finish(recorder: FreeViewingRecorder, protocol: FreeViewingProtocol, seed: int,
            trials: list[VRTrial], recorded: list[dict[str, Any]]) -> None:
    """Write the session summary (``recorded``: the trials recorded by this process) and the
    journal's ``finished`` record."""
    from impep.experiments.data import atomic_write_text

    atomic_write_text(recorder.session.summary_path, json.dumps(
        {"protocol": protocol.name, "task": protocol.task, "seed": seed,
         "n_trials": len(trials), "trials": recorded}, indent=2) + "\n")
    recorder.session.note({"event": "finished"})


def run_from_cli(args, console) -> int:
    """``impep run <free-viewing protocol> ...`` (dispatched by
    :mod:`impep.experiments.commands.run`).

    Raises
    ------
    ConfigError
        For options that do not apply to a free-viewing session.
    """
    if args.participant is None:
        raise ConfigError("a free-viewing session needs --participant LABEL (there is no "
                          "simulated free-viewing observer)")
    if args.backend not in (None, "window"):
        raise ConfigError(f"free-viewing VR trials run in the window backend, not "
                          f"{args.backend!r}")
    ignored = [flag for flag, given in (
        ("--time-scale", getattr(args, "time_scale", None) is not None),
        ("--replay-from", getattr(args, "replay_from", None) is not None),
        ("--replay-participant", getattr(args, "replay_participant", None) is not None),
        ("--replay-session", getattr(args, "replay_session", None) is not None),
        ("--fsync", bool(getattr(args, "fsync", False))),
        ("--first-participant", getattr(args, "first_participant", None) is not None),
    ) if given]
    if ignored:
        raise ConfigError(f"{', '.join(ignored)} do(es) not apply to a free-viewing session: "
                          "a person explores the rooms in the window (a replayed gaze log is "
                          "the protocol's eye_tracker.kind = \"replay\"), and every trial is "
                          "always written and fsync'ed")
    options: dict[str, str] = {}
    for item in getattr(args, "backend_option", None) or []:
        name, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--backend-option must be NAME=VALUE, got {item!r}")
        options[name.strip().replace("-", "_")] = value.strip()
    protocol = load_free_viewing_protocol(args.protocol)

    def progress(kind: str, info: Mapping[str, Any]) -> None:
        if kind == "trial" and not args.no_progress:
            console.print(f"trial {info['trial']}: {info['scene']} for "
                          f"{info['duration_s']:.1f} s (ended by {info['ended_by']}), "
                          f"{info['fixations']} fixations")

    result = run_free_viewing(protocol, dataset_root=args.data, participant=args.participant,
                              session=args.session, seed=args.seed, resume=args.resume,
                              window_options=options,
                              participant_info={"age": args.age, "sex": args.sex},
                              on_event=progress)
    console.print(f"[bold]{protocol.name}[/bold] sub-{result.participant} ses-{result.session}: "
                  f"{result.recorded_now} trial(s) recorded now, "
                  f"{result.n_trials} in the session; seed {result.seed}")
    console.print(f"data: {result.folder}")
    return 0
