"""Crash-safe BIDS session data: the writer of :mod:`analysis.schema`'s layout.

Every finished trial survives Ctrl-C, a crash, ``kill -9`` or a power cut:

* before the first trial the session plan -- seed, protocol hash and the whole trial list -- is
  written to ``..._trials.json`` and the protocol file copied beside it (atomically: written to a
  temporary file, fsync'ed, renamed, the folder fsync'ed);
* each trial appends its rows to the run's ``_events.tsv`` and ``_beh.tsv`` in one write per
  file, flushed and fsync'ed, and only then commits itself with a ``done`` line in the journal
  ``..._journal.jsonl`` (fsync'ed) that records the files' sizes;
* a ``start`` line opens each attempt, so a later :meth:`SessionRecorder.recover` finds the
  trial that was running when the process died, marks it ``interrupted`` in the journal (never
  silently merged), and truncates whatever that attempt had half-written past the committed
  sizes -- keeping the discarded bytes in the journal entry. The trial is then run again as
  attempt 2, which the ``attempt`` column of ``_beh.tsv`` shows.

A session is locked while it records (``fcntl.flock`` on ``..._trials.lock``, released by the
kernel when the process dies), so two processes never write it at once.

Examples
--------
>>> import tempfile
>>> from experiments.data import Dataset
>>> root = tempfile.mkdtemp()
>>> dataset = Dataset(root)
>>> dataset.ensure()
>>> dataset.add_participant("01", observer="bistable-coherence", observer_seed=7)
>>> [row["participant_id"] for row in dataset.participants()]
['sub-01']
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import fcntl
import json
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from analysis.schema import (
    BEH_COLUMNS,
    BIDS_VERSION,
    BIDSIGNORE,
    EVENTS_COLUMNS,
    PARTICIPANTS_COLUMNS,
    beh_dir,
    check_label,
    format_row,
    header,
    names,
    parse_row,
    run_file,
    session_dir,
    session_file,
    sidecar,
    task_sidecar,
)
from models.errors import DataError

__all__ = [
    "Dataset",
    "SessionRecorder",
    "RecoveryState",
    "atomic_write_text",
    "append_durable",
    "read_journal",
]


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Replace ``path`` by ``text`` atomically and durably (temp file, fsync, rename, fsync).

    A crash leaves either the old or the new file, never a mixture.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(temporary, "w", encoding="utf-8", newline="\n") as handle:
        handle.write(text)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(temporary, path)
    _fsync_dir(path.parent)


def append_durable(path: str | Path, text: str, *, sync: bool = True) -> int:
    """Append ``text`` to ``path`` (created if needed), flush and fsync; return the new size, B.

    With ``sync=False`` the data reach the kernel (they survive the process being killed) but
    are not forced to the disk (a power cut may lose them).
    """
    path = Path(path)
    created = not path.exists()
    with open(path, "a", encoding="utf-8", newline="\n") as handle:
        handle.write(text)
        handle.flush()
        if sync:
            os.fsync(handle.fileno())
        size = handle.tell()
    if created and sync:
        _fsync_dir(path.parent)
    return size


def read_journal(path: str | Path) -> tuple[list[dict[str, Any]], int]:
    """The journal's complete records and the byte length they occupy.

    A last line cut short by a crash (no newline, or not valid JSON) is not a record; its
    bytes are past the returned length.
    """
    path = Path(path)
    if not path.exists():
        return [], 0
    data = path.read_bytes()
    records, good = [], 0
    for line in data.split(b"\n")[:-1]:
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            break
        good += len(line) + 1
    return records, good


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


_README = """impep dataset
=============

Behavioural data recorded (or simulated) by impep, the reimplementation of J. F. Ferreira (2010),
"Bayesian Cognitive Models for 3D Structure and Motion Multimodal Perception", chapter 3.

Layout (BIDS {version}, datatype beh): sub-<label>/ses-<label>/beh/ holds, per task and run,
_events.tsv (fixation, stimulus and response-interval rows) and _beh.tsv (one row per trial with
its conditions, the percentages of answer-A, answer-B, both-keys and no-answer time, and the
number of A/B switches), described by the task's _events.json and _beh.json sidecars. Each
session folder also keeps the protocol file, the trial list with its seed, the crash journal and
the experiment summary (listed in .bidsignore).

Participant labels are pseudonyms. participants.tsv says who answered: a person, or a simulated
observer of models.observers with its parameters.
"""


class Dataset:
    """A BIDS dataset root that impep writes into.

    Parameters
    ----------
    root : str or Path
        The dataset folder (created if needed).
    name : str
        ``Name`` of ``dataset_description.json`` when it is created.
    """

    def __init__(self, root: str | Path, *, name: str = "impep behavioural dataset"):
        self.root = Path(root)
        self.name = name

    @property
    def participants_tsv(self) -> Path:
        """``participants.tsv``."""
        return self.root / "participants.tsv"

    def ensure(self) -> None:
        """Create the dataset-level files that are missing (never overwrites user edits).

        ``dataset_description.json`` (Name, BIDSVersion, DatasetType, GeneratedBy), ``README``,
        ``.bidsignore`` (impep's own patterns added to any existing ones), ``participants.json``
        and an empty ``participants.tsv``.
        """
        from experiments.cli import version

        self.root.mkdir(parents=True, exist_ok=True)
        description = self.root / "dataset_description.json"
        if not description.exists():
            atomic_write_text(description, json.dumps({
                "Name": self.name,
                "BIDSVersion": BIDS_VERSION,
                "DatasetType": "raw",
                "Authors": ["impep"],
                "GeneratedBy": [{
                    "Name": "impep", "Version": version(),
                    "Description": "Trial runner of impep (Ferreira 2010, ch. 3 experiments)",
                }],
            }, indent=2) + "\n")
        readme = self.root / "README"
        if not readme.exists():
            atomic_write_text(readme, _README.format(version=BIDS_VERSION))
        ignore = self.root / ".bidsignore"
        present = ignore.read_text().splitlines() if ignore.exists() else []
        missing = [p for p in BIDSIGNORE if p not in present]
        if missing:
            atomic_write_text(ignore, "\n".join(present + missing) + "\n")
        participants_json = self.root / "participants.json"
        if not participants_json.exists():
            atomic_write_text(participants_json,
                              json.dumps(sidecar(PARTICIPANTS_COLUMNS), indent=2) + "\n")
        if not self.participants_tsv.exists():
            atomic_write_text(self.participants_tsv, header(PARTICIPANTS_COLUMNS))

    def participants(self) -> list[dict[str, Any]]:
        """Rows of ``participants.tsv`` (typed), in file order.

        Raises
        ------
        DataError
            Naming the file and line of a malformed row.
        """
        if not self.participants_tsv.exists():
            return []
        lines = self.participants_tsv.read_text(encoding="utf-8").splitlines()
        if not lines:
            return []
        header_names = lines[0].split("\t")
        out = []
        for number, line in enumerate(lines[1:], start=2):
            try:
                out.append(parse_row(PARTICIPANTS_COLUMNS, line.split("\t"), header_names))
            except ValueError as exc:
                raise DataError(str(exc), path=str(self.participants_tsv), line=number) from None
        return out

    def participant(self, label: str) -> dict[str, Any] | None:
        """The row of ``sub-<label>``, or None."""
        return next((r for r in self.participants() if r["participant_id"] == f"sub-{label}"),
                    None)

    def add_participant(self, label: str, *, observer: str = "human",
                        observer_seed: int | None = None,
                        observer_parameters: Mapping[str, float] | None = None,
                        age: int | None = None, sex: str | None = None) -> None:
        """Add ``sub-<label>`` to ``participants.tsv`` or fill in its missing values.

        The file is rewritten atomically.

        Raises
        ------
        ConfigError
            For a label that is not letters and digits.
        DataError
            When the participant is already recorded with a different observer or different
            observer parameters (a pseudonym must not be reused for someone else).
        """
        check_label("participant", label)
        self.ensure()
        rows = self.participants()
        parameters = (json.dumps(dict(observer_parameters), sort_keys=True)
                      if observer_parameters is not None else None)
        new = {"participant_id": f"sub-{label}", "age": age, "sex": sex, "observer": observer,
               "observer_seed": observer_seed, "observer_parameters": parameters}
        for row in rows:
            if row["participant_id"] != new["participant_id"]:
                continue
            for key in ("observer", "observer_seed", "observer_parameters", "age", "sex"):
                old, value = row.get(key), new[key]
                if key == "observer_parameters" and old is not None and value is not None:
                    old, value = json.loads(old), json.loads(value)
                if value is not None and old is not None and old != value:
                    raise DataError(f"sub-{label} is already recorded with {key}={row.get(key)}, "
                                    f"not {new[key]}; use another participant label",
                                    path=str(self.participants_tsv))
                if old is None and value is not None:
                    row[key] = new[key]
            break
        else:
            rows.append(new)
        text = header(PARTICIPANTS_COLUMNS) + "".join(
            format_row(PARTICIPANTS_COLUMNS, {k: r.get(k) for k in names(PARTICIPANTS_COLUMNS)})
            for r in rows)
        atomic_write_text(self.participants_tsv, text)


@dataclass
class RecoveryState:
    """What the journal says about a session (see :meth:`SessionRecorder.recover`).

    Attributes
    ----------
    done : dict
        Trial number -> the attempt that was committed.
    attempts : dict
        Trial number -> attempts started so far.
    interrupted : list of dict
        ``{"trial", "attempt", "reason"}`` of every interrupted attempt, oldest first.
    finished : bool
        Whether the session wrote its ``finished`` record.
    discarded_bytes : int
        Bytes past the committed sizes removed by this recovery (kept in the journal).
    """

    done: dict[int, int] = field(default_factory=dict)
    attempts: dict[int, int] = field(default_factory=dict)
    interrupted: list[dict[str, Any]] = field(default_factory=list)
    finished: bool = False
    discarded_bytes: int = 0

    def next_attempt(self, trial: int) -> int:
        """The attempt number the next try of ``trial`` gets."""
        return self.attempts.get(trial, 0) + 1


class SessionRecorder:
    """Writes one session (participant x session x task) trial by trial, crash-safely.

    Parameters
    ----------
    dataset : Dataset
        Where.
    participant, session, task : str
        BIDS labels (letters and digits).
    durable : bool
        fsync every trial's rows and journal lines (the default, for people). False keeps the
        same write order and journal -- a killed process still loses nothing -- without
        forcing each trial to the disk; for simulated sessions, which are reproducible from
        their seeds and would otherwise spend most of their time waiting for the disk.

    Raises
    ------
    ConfigError
        For an invalid label.
    """

    def __init__(self, dataset: Dataset, participant: str, session: str, task: str, *,
                 durable: bool = True):
        self.durable = bool(durable)
        self.dataset = dataset
        self.participant = check_label("participant", participant)
        self.session = check_label("session", session)
        self.task = check_label("task", task)
        root = dataset.root
        self.folder = session_dir(root, participant, session)
        self.beh_folder = beh_dir(root, participant, session)
        self.plan_path = session_file(root, participant, session, task, "trials.json")
        self.protocol_path = session_file(root, participant, session, task, "protocol.toml")
        self.journal_path = session_file(root, participant, session, task, "journal.jsonl")
        self.summary_path = session_file(root, participant, session, task, "summary.json")
        self.lock_path = self.plan_path.with_name(self.plan_path.name[:-5] + ".lock")

    def run_path(self, run: int, suffix: str) -> Path:
        """A run's TSV file (``suffix`` ``"events"`` or ``"beh"``)."""
        return run_file(self.dataset.root, self.participant, self.session, self.task, run,
                        suffix)  # type: ignore[arg-type]

    def relative(self, path: Path) -> str:
        """``path`` relative to the dataset root (as written in the journal)."""
        return path.relative_to(self.dataset.root).as_posix()

    # -- state -------------------------------------------------------------------------------

    def exists(self) -> bool:
        """Whether the session has begun (its plan is saved)."""
        return self.plan_path.exists()

    def load_plan(self) -> dict[str, Any]:
        """The saved plan (seed, protocol hash, trial list, ...).

        Raises
        ------
        DataError
            When the plan is missing or unreadable.
        """
        try:
            return json.loads(self.plan_path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise DataError("no session plan (the session never started)",
                            path=str(self.plan_path)) from None
        except json.JSONDecodeError as exc:
            raise DataError(f"unreadable session plan: {exc}", path=str(self.plan_path)) from None

    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Hold the session's exclusive lock (released when the process ends, even by kill -9).

        Raises
        ------
        DataError
            When another process is recording this session.
        """
        self.folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise DataError("another impep process is recording this session right now",
                                    path=str(self.folder)) from None
                raise
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            yield
        finally:
            os.close(fd)

    def begin(self, plan: Mapping[str, Any], protocol_text: str, *,
              events_sidecar: Mapping[str, Any], beh_sidecar: Mapping[str, Any]) -> None:
        """Save the plan, the protocol copy and the task sidecars, then open the journal.

        Everything is written atomically before the first trial; the plan last, since its
        presence is what :meth:`exists` tests.
        """
        self.beh_folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.protocol_path, protocol_text)
        for suffix, content in (("events", events_sidecar), ("beh", beh_sidecar)):
            atomic_write_text(task_sidecar(self.dataset.root, self.participant, self.session,
                                           self.task, suffix),  # type: ignore[arg-type]
                              json.dumps(content, indent=2) + "\n")
        if self.journal_path.exists():  # left by a start that died before its plan was saved
            self.journal_path.unlink()
        atomic_write_text(self.plan_path, json.dumps(plan, indent=1) + "\n")
        self._journal({"event": "begin", "time": _now(), "n_trials": len(plan["trials"]),
                       "seed": plan["seed"], "protocol_hash": plan["protocol"]["hash"],
                       "fsync_per_trial": self.durable})

    def recover(self) -> RecoveryState:
        """Read the journal, repair what a crash left, and return the session's state.

        Truncates a half-written journal line, removes bytes of the run files past their last
        committed size (saving them in a ``recovered`` journal record), deletes run files no
        trial was committed to, and marks each attempt that started but never finished as
        ``interrupted``.

        Raises
        ------
        DataError
            When a run file is shorter than the journal says (data lost outside impep).
        """
        records, good = read_journal(self.journal_path)
        if self.journal_path.exists() and self.journal_path.stat().st_size > good:
            with open(self.journal_path, "r+b") as handle:
                handle.truncate(good)
                handle.flush()
                os.fsync(handle.fileno())
        state = RecoveryState()
        sizes: dict[str, int] = {}
        open_attempts: dict[tuple[int, int], bool] = {}
        for record in records:
            event = record.get("event")
            if event == "start":
                key = (record["trial"], record["attempt"])
                state.attempts[key[0]] = max(state.attempts.get(key[0], 0), key[1])
                open_attempts[key] = True
            elif event == "done":
                state.done[record["trial"]] = record["attempt"]
                open_attempts.pop((record["trial"], record["attempt"]), None)
                sizes.update(record["sizes"])
            elif event == "interrupted":
                open_attempts.pop((record["trial"], record["attempt"]), None)
                state.interrupted.append({k: record[k] for k in ("trial", "attempt", "reason")})
            elif event == "finished":
                state.finished = True
        discarded: dict[str, str] = {}
        for path in sorted(self.beh_folder.glob(f"sub-{self.participant}_ses-{self.session}_"
                                                f"task-{self.task}_run-*_*.tsv")):
            name = self.relative(path)
            committed = sizes.get(name, 0)
            actual = path.stat().st_size
            if actual < committed:
                raise DataError(f"file is {actual} bytes but the journal committed {committed}: "
                                "data were lost outside impep; restore it from a backup",
                                path=str(path))
            if actual > committed:
                with open(path, "r+b") as handle:
                    handle.seek(committed)
                    discarded[name] = handle.read().decode("utf-8", errors="replace")
                    handle.truncate(committed)
                    handle.flush()
                    os.fsync(handle.fileno())
                state.discarded_bytes += actual - committed
            if committed == 0:
                path.unlink()
                _fsync_dir(path.parent)
        if discarded:
            self._journal({"event": "recovered", "time": _now(), "discarded": discarded})
        for trial, attempt in open_attempts:
            reason = "the process ended during the trial (crash, kill or power loss)"
            self._journal({"event": "interrupted", "time": _now(), "trial": trial,
                           "attempt": attempt, "reason": reason})
            state.interrupted.append({"trial": trial, "attempt": attempt, "reason": reason})
        return state

    # -- trials ------------------------------------------------------------------------------

    def note(self, record: Mapping[str, Any]) -> None:
        """Append a free record (resume, calibration, rest) to the journal."""
        self._journal({"time": _now(), **record})

    def start_trial(self, trial: int, attempt: int) -> None:
        """Journal that an attempt of ``trial`` (1-based) starts."""
        self._journal({"event": "start", "time": _now(), "trial": trial, "attempt": attempt})

    def mark_interrupted(self, trial: int, attempt: int, reason: str) -> None:
        """Journal that an attempt ended without being written (Ctrl-C, an error)."""
        self._journal({"event": "interrupted", "time": _now(), "trial": trial,
                       "attempt": attempt, "reason": reason})

    def write_trial(self, trial: int, attempt: int, run: int,
                    events_rows: Sequence[Mapping[str, Any]],
                    beh_row: Mapping[str, Any]) -> None:
        """Append a trial's rows (fsync'ed), then commit it in the journal.

        Raises
        ------
        ConfigError
            When a row does not fit the schema (nothing is written then).
        """
        events_text = "".join(format_row(EVENTS_COLUMNS, row) for row in events_rows)
        beh_text = format_row(BEH_COLUMNS, beh_row)
        sizes = {}
        for suffix, columns, text in (("events", EVENTS_COLUMNS, events_text),
                                      ("beh", BEH_COLUMNS, beh_text)):
            path = self.run_path(run, suffix)
            if not path.exists():
                text = header(columns) + text
            sizes[self.relative(path)] = append_durable(path, text, sync=self.durable)
        self._journal({"event": "done", "time": _now(), "trial": trial, "attempt": attempt,
                       "run": run, "sizes": sizes})

    def finish(self, summary: Mapping[str, Any]) -> None:
        """Write the experiment summary and the journal's ``finished`` record."""
        atomic_write_text(self.summary_path, json.dumps(summary, indent=2) + "\n")
        self._journal({"event": "finished", "time": _now()})

    def beh_rows(self) -> list[dict[str, Any]]:
        """Every committed ``_beh.tsv`` row of the session, runs in order (typed).

        Raises
        ------
        DataError
            Naming the file and line of a malformed row.
        """
        rows = []
        for path in sorted(self.beh_folder.glob(f"sub-{self.participant}_ses-{self.session}_"
                                                f"task-{self.task}_run-*_beh.tsv"),
                           key=lambda p: int(p.name.split("_run-")[1].split("_")[0])):
            rows += _read_rows(path, BEH_COLUMNS)
        return rows

    def events_rows(self, run: int) -> list[dict[str, Any]]:
        """The committed ``_events.tsv`` rows of one run (typed)."""
        path = self.run_path(run, "events")
        return _read_rows(path, EVENTS_COLUMNS) if path.exists() else []

    def _journal(self, record: Mapping[str, Any]) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        append_durable(self.journal_path, json.dumps(record, separators=(",", ":")) + "\n",
                       sync=self.durable)


def _read_rows(path: Path, columns) -> list[dict[str, Any]]:
    text = path.read_text(encoding="utf-8")
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    if not lines:
        return []
    header_names = lines[0].split("\t")
    out = []
    for number, line in enumerate(lines[1:], start=2):
        try:
            out.append(parse_row(columns, line.split("\t"), header_names))
        except ValueError as exc:
            raise DataError(str(exc), path=str(path), line=number) from None
    return out
