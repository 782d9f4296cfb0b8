"""Presentation backends: who is shown the trials and answers them (Fig. 2.2).

The runner (:mod:`impep.experiments.runner`) presents every trial through a :class:`Backend` and
gets
a :class:`~impep.experiments.responses.ResponseTimeline` back. The observer behind the backend is
interchangeable (sec. 2.1, Fig. 2.2): a person in front of a screen, or a model. Backends here:

``simulated``
    A simulated observer of :mod:`impep.models.observers` answers from the trial's stimulus
    parameters alone (no frames are rendered). Time is compressed: a 30 s trial takes
    microseconds, unless ``time_scale`` asks for wall-clock pacing (1.0 = real time).
``replay``
    Re-plays the response time lines recorded in a BIDS dataset (``replay_from``), trial by
    trial (for tests and for re-deriving outputs).

Other backends (the lab's ``window`` and ``browser`` presentation, the IMPEP head) register
themselves with :func:`register_backend` -- from a module of their own, an entry point of the
group ``impep.backends`` (value ``"module:factory"``), or the package
``impep.experiments.presentation`` (imported, if present, the first time a backend is looked up) --
so that this module never needs to change for them.

A factory takes ``(context, options)``: the :class:`SessionContext` and a mapping of
backend-specific options (from the CLI), and returns a :class:`Backend`.

Examples
--------
>>> from impep.experiments.backends import available_backends
>>> {"replay", "simulated"} <= set(available_backends())
True
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from impep.models.errors import ConfigError, DataError
from impep.models.observers import OBSERVER_KINDS

if TYPE_CHECKING:
    from impep.experiments.protocol import Protocol as ExperimentProtocol
    from impep.experiments.responses import ResponseTimeline
    from impep.experiments.trials import Trial, TrialStimulus

__all__ = [
    "Backend",
    "BackendBase",
    "SessionContext",
    "SimulatedBackend",
    "ReplayBackend",
    "OBSERVERS",
    "make_observer",
    "register_backend",
    "available_backends",
    "backend_observer",
    "create_backend",
    "PLUGIN_ERRORS",
]

#: Simulated observer kinds: canonical name -> (observer class, parameter class), a view of
#: :data:`impep.models.observers.OBSERVER_KINDS`.
OBSERVERS: dict[str, tuple[type, type]] = {
    name: (kind.observer, kind.params) for name, kind in OBSERVER_KINDS.items()}


def make_observer(kind: str, parameters: Mapping[str, float] | None = None):
    """A simulated observer of ``kind`` with flat ``parameters`` (defaults: typical subject).

    Raises
    ------
    ConfigError
        For an unknown kind or parameter.
    """
    if kind not in OBSERVERS:
        raise ConfigError(f"unknown simulated observer {kind!r} (known: {', '.join(OBSERVERS)})")
    observer_cls, params_cls = OBSERVERS[kind]
    params = params_cls.from_flat(dict(parameters or {}))
    return observer_cls(params)


@dataclass(frozen=True)
class SessionContext:
    """What a backend knows about the session it serves.

    Attributes
    ----------
    protocol : experiments.protocol.Protocol
        The protocol.
    participant, session : str
        BIDS labels.
    dataset_root : Path
        The dataset being written.
    seed : int
        The session seed.
    observer : dict or None
        ``{"kind", "parameters"}`` of the simulated observer (simulated sessions only).
    """

    protocol: ExperimentProtocol
    participant: str
    session: str
    dataset_root: Path
    seed: int
    observer: Mapping[str, Any] | None = None


@runtime_checkable
class Backend(Protocol):
    """The presentation interface the runner drives.

    ``start`` once before the first trial, ``calibrate`` after it (returns what was measured,
    logged in the session journal), ``instruct`` with the protocol's instructions, then
    ``present`` for each trial (``rest`` between runs and blocks), and ``stop`` at the end --
    also after an error or Ctrl-C.
    """

    name: str

    def start(self, context: SessionContext) -> None:
        """Open devices, windows or servers."""

    def calibrate(self) -> Mapping[str, Any]:
        """Measure what the session needs (refresh interval, audio latency); JSON-able."""

    def instruct(self, text: str) -> None:
        """Show the instructions and wait until the subject is ready."""

    def present(self, trial: Trial, stimulus: TrialStimulus) -> ResponseTimeline:
        """Show one trial (fixation, then stimulus) and return the response time line."""

    def rest(self, seconds: float, text: str) -> None:
        """A rest between runs or blocks."""

    def stop(self) -> None:
        """Release everything ``start`` opened."""


class BackendBase:
    """Convenience base: hooks that a backend without devices does not need.

    ``start`` keeps the context, ``calibrate`` reports nothing measured, ``instruct`` and
    ``rest`` record what would have been shown (``self.shown``), ``stop`` does nothing to
    release.
    """

    name = "base"

    def __init__(self) -> None:
        self.context: SessionContext | None = None
        self.shown: list[tuple[str, str]] = []

    def start(self, context: SessionContext) -> None:
        self.context = context

    def calibrate(self) -> Mapping[str, Any]:
        return {"backend": self.name, "measured": {}}

    def instruct(self, text: str) -> None:
        self.shown.append(("instructions", text))

    def rest(self, seconds: float, text: str) -> None:
        self.shown.append(("rest", text))

    def stop(self) -> None:
        self.context = None


class SimulatedBackend(BackendBase):
    """A :mod:`impep.models.observers` observer answers each trial (time-compressed).

    Each trial's randomness comes from its own ``trial.seed``, so a re-run of an interrupted
    trial, or a resumed session, gives the answers an uninterrupted session would have.

    Parameters
    ----------
    observer : BistableCoherenceObserver or AudioVisualDirectionObserver
        Who answers.
    time_scale : float
        Wall-clock seconds per stimulus second (0: as fast as possible; 1: real time), >= 0.
    sleep : callable
        ``time.sleep`` (replaceable in tests).
    """

    name = "simulated"

    def __init__(self, observer, *, time_scale: float = 0.0,
                 sleep: Callable[[float], None] = time.sleep):
        super().__init__()
        if time_scale < 0 or not np.isfinite(time_scale):
            raise ConfigError(f"time_scale must be >= 0, got {time_scale!r}")
        self.observer = observer
        self.time_scale = float(time_scale)
        self._sleep = sleep

    def present(self, trial: Trial, stimulus: TrialStimulus) -> ResponseTimeline:
        from impep.experiments.responses import ResponseTimeline

        observer_trial = stimulus.observer_trial()
        reports = getattr(self.observer, "reports", ())
        if observer_trial.report not in reports:
            raise ConfigError(f"the simulated {type(self.observer).__name__} cannot report "
                              f"{observer_trial.report}; choose another observer")
        self._wait((stimulus.fixation_s + stimulus.duration_s) * self.time_scale)
        intervals = self.observer.simulate(observer_trial, np.random.default_rng(trial.seed))
        return ResponseTimeline.from_intervals(intervals, stimulus.duration_s)

    def rest(self, seconds: float, text: str) -> None:
        super().rest(seconds, text)
        self._wait(seconds * self.time_scale)

    def _wait(self, seconds: float) -> None:
        # in slices, so that Ctrl-C and signals are handled promptly
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            self._sleep(min(left, 0.05))


class ReplayBackend(BackendBase):
    """Re-plays recorded response time lines from a BIDS dataset.

    Trials are matched by session trial number; the recorded trial must have the same
    conditions as the one being presented.

    Parameters
    ----------
    source_root : str or Path
        Dataset that holds the recording.
    participant, session, task : str
        Whose recording (the session being run, by default, in :func:`create_backend`).

    Raises
    ------
    DataError
        When the recording is missing or malformed.
    """

    name = "replay"

    def __init__(self, source_root: str | Path, participant: str, session: str, task: str):
        super().__init__()
        from impep.experiments.data import DatasetWriter, SessionRecorder

        self.source_root = Path(source_root)
        recorder = SessionRecorder(DatasetWriter(self.source_root), participant, session, task)
        rows = recorder.beh_rows()
        if not rows:
            raise DataError(f"no recorded trials of sub-{participant} ses-{session} "
                            f"task-{task} to replay", path=str(recorder.beh_folder))
        self._beh = {int(r["trial"]): r for r in rows}
        self._events: dict[int, list[dict]] = {}
        for run in sorted({int(r["run"]) for r in rows}):
            for row in recorder.events_rows(run):
                self._events.setdefault(int(row["trial"]), []).append(row)

    def present(self, trial: Trial, stimulus: TrialStimulus) -> ResponseTimeline:
        from impep.experiments.responses import ResponseTimeline

        row = self._beh.get(trial.number)
        if row is None:
            raise DataError(f"trial {trial.number} was not recorded in the replayed session",
                            path=str(self.source_root))
        if row["condition"] != trial.condition:
            raise DataError(f"trial {trial.number}: recorded condition {row['condition']!r} is "
                            f"not the presented {trial.condition!r}", path=str(self.source_root))
        from impep.analysis.schema import response_intervals

        onset, duration = float(row["stimulus_onset"]), float(row["stimulus_duration"])
        intervals = response_intervals(self._events.get(trial.number, []), trial.number, onset,
                                       duration)
        return ResponseTimeline.from_intervals(intervals, duration,
                                               meta={"replayed_from": str(self.source_root)})


BackendFactory = Callable[[SessionContext, Mapping[str, Any]], Backend]


@dataclass
class _Entry:
    factory: BackendFactory
    description: str
    observer: str | None = field(default=None)


_REGISTRY: dict[str, _Entry] = {}
_PLUGINS_LOADED = False
#: Plugins that failed to load: module or entry point -> the error (shown when a backend is
#: missing and by ``impep run --list-backends``; a broken optional plugin must not stop the
#: simulated and replay backends).
PLUGIN_ERRORS: dict[str, str] = {}


def register_backend(name: str, factory: BackendFactory, *, description: str = "",
                     observer: str | None = "human", replace: bool = False) -> None:
    """Make a backend available to the runner and to ``impep run --backend NAME``.

    Parameters
    ----------
    name : str
        Backend name (lower case, letters, digits and dashes).
    factory : callable
        ``factory(context, options) -> Backend``.
    description : str
        One line for ``impep run --list-backends``.
    observer : str or None
        Who answers through it, as written in ``participants.tsv`` (``"human"``); None when the
        runner decides (simulated observers, replays).
    replace : bool
        Allow replacing an existing registration.

    Raises
    ------
    ConfigError
        For an invalid name or a name already registered (unless ``replace``).
    """
    import re

    if not re.fullmatch(r"[a-z][a-z0-9-]*", name):
        raise ConfigError(f"backend name must be lower-case letters, digits and dashes, got "
                          f"{name!r}")
    if name in _REGISTRY and not replace:
        raise ConfigError(f"backend {name!r} is already registered")
    _REGISTRY[name] = _Entry(factory, description, observer)


def _load_plugins() -> None:
    """Register the backends of the ``impep.backends`` entry-point group, once.

    impep's own window and browser backends arrive this way too (``pyproject.toml`` names
    their factories in :mod:`impep.experiments.presentation`), so this module imports no
    presentation code and the presentation package imports nothing of this one at run time.
    A factory may carry ``description`` and ``observer`` attributes for
    :func:`register_backend`. One that fails to load is recorded in :data:`PLUGIN_ERRORS`
    under its entry point's value and named when its backend is asked for.
    """
    global _PLUGINS_LOADED
    if _PLUGINS_LOADED:
        return
    _PLUGINS_LOADED = True
    from importlib.metadata import entry_points

    for point in entry_points(group="impep.backends"):
        if point.name in _REGISTRY:
            continue
        try:
            factory = point.load()
            register_backend(point.name, factory,
                             description=getattr(factory, "description", f"plugin {point.value}"),
                             observer=getattr(factory, "observer", "human"))
        except Exception as exc:  # noqa: BLE001 - reported, see PLUGIN_ERRORS
            PLUGIN_ERRORS[point.value] = f"{type(exc).__name__}: {exc}"


def available_backends() -> dict[str, str]:
    """Registered backend names and their descriptions."""
    _load_plugins()
    return {name: entry.description for name, entry in sorted(_REGISTRY.items())}


def backend_observer(name: str) -> str | None:
    """Who answers through backend ``name`` (``"human"``), or None when the runner decides."""
    _load_plugins()
    return _REGISTRY[name].observer if name in _REGISTRY else "human"


def create_backend(name: str, context: SessionContext,
                   options: Mapping[str, Any] | None = None) -> Backend:
    """Build backend ``name`` for a session.

    Raises
    ------
    ConfigError
        For an unknown backend (the message lists the available ones) or bad options.
    """
    _load_plugins()
    if name not in _REGISTRY:
        failed = "".join(f"; {where} failed to load: {error}"
                         for where, error in PLUGIN_ERRORS.items())
        raise ConfigError(f"unknown backend {name!r} (available: "
                          f"{', '.join(sorted(_REGISTRY))}){failed}")
    return _REGISTRY[name].factory(context, dict(options or {}))


def _simulated_factory(context: SessionContext, options: Mapping[str, Any]) -> Backend:
    unknown = set(options) - {"time_scale"}
    if unknown:
        raise ConfigError(f"the simulated backend takes no option(s) {sorted(unknown)}")
    spec = context.observer or {"kind": context.protocol.simulation.observer, "parameters": {}}
    observer = make_observer(spec["kind"], spec.get("parameters"))
    return SimulatedBackend(observer, time_scale=_number_option(
        "time_scale", options.get("time_scale", 0.0)))


def _number_option(name: str, value: Any) -> float:
    """A numeric backend option given as a number or as ``--backend-option NAME=TEXT``.

    Raises
    ------
    ConfigError
        Naming the option and the value, when it is not a number.
    """
    if isinstance(value, bool):
        raise ConfigError(f"backend option {name} must be a number, got {value!r}")
    try:
        return float(value.strip() if isinstance(value, str) else value)
    except (TypeError, ValueError):
        raise ConfigError(f"backend option {name} must be a number, got {value!r}") from None


def _replay_factory(context: SessionContext, options: Mapping[str, Any]) -> Backend:
    unknown = set(options) - {"replay_from", "replay_participant", "replay_session"}
    if unknown:
        raise ConfigError(f"the replay backend takes no option(s) {sorted(unknown)}")
    source = options.get("replay_from")
    if not source:
        raise ConfigError("the replay backend needs replay_from (impep run --replay-from "
                          "DATASET): the dataset whose recorded time lines it plays back")
    return ReplayBackend(source, options.get("replay_participant") or context.participant,
                         options.get("replay_session") or context.session,
                         context.protocol.task)


register_backend("simulated", _simulated_factory, observer=None,
                 description="a models.observers observer answers (time-compressed)")
register_backend("replay", _replay_factory, observer=None,
                 description="re-plays recorded response time lines (--replay-from DATASET)")
