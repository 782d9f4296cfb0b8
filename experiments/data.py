"""Crash-safe BIDS session data: the writer of :mod:`impep.analysis.schema`'s layout.

Every finished trial survives Ctrl-C, a crash, ``kill -9`` or a power cut:

* before the first trial the session plan -- seed, protocol hash and the whole trial list -- is
  written to ``..._trials.json`` and the protocol file copied beside it (atomically: written to a
  temporary file, fsync'ed, renamed, the folder fsync'ed); the journal's ``begin`` record then
  holds the number of trials, the seed and the SHA-256 of both files, so that a resume uses
  the plan the session began with or refuses (:meth:`SessionRecorder.load_plan`);
* each trial appends its rows to the run's ``_events.tsv`` and ``_beh.tsv`` in one write per
  file, flushed and fsync'ed, and only then commits itself with a ``done`` line in the journal
  ``..._journal.jsonl`` (fsync'ed) that records each file's size and the SHA-256 digest of its
  content up to that size;
* a ``start`` line (trial, attempt, run) opens each attempt, so a later
  :meth:`SessionRecorder.recover` finds the trial that was running when the process died,
  marks it ``interrupted`` in the journal (never silently merged), and removes what that
  attempt had half-written past the committed sizes -- keeping the discarded bytes in a
  ``recovered`` journal entry. The trial is then run again as attempt 2, which the ``attempt``
  column of ``_beh.tsv`` shows.

Recovery only ever removes bytes it can prove are impep's own uncommitted tail: the committed
prefix of every file must still have its journalled digest, and the bytes past it (or a run
file no trial committed) must belong to an attempt that started after the last commit. Anything
else -- a file edited or re-saved outside impep (a CRLF conversion), a missing or damaged
journal, a missing plan beside recorded trials -- stops with a
:class:`~impep.models.errors.DataError`
that names the file and says what to do, and nothing is changed. So does a journal record
whose fields have the wrong type, naming its line (:func:`journal_state`), and a plan or
protocol copy that is not the one the session began with. A finished session is checked the
same way before it is reported (:meth:`SessionRecorder.check_committed`). Journals written
before the digests existed stay readable: their run files' prefixes are checked for ending at
a line end, and for a plan begun without digests its number of trials, seed and protocol hash
are compared while its content cannot be (:meth:`SessionRecorder.plan_digested` says so, and
``impep run --resume`` prints a note).

A session is locked while it records (``fcntl.flock`` on ``..._trials.lock``, released by the
kernel when the process dies), so two processes never write it at once; the dataset-level files
(``participants.tsv``, ``.bidsignore``) are read, merged and rewritten under a lock of their own
(``participants.tsv.lock``), so two booths writing into one dataset never lose each other's
rows.

Examples
--------
>>> import tempfile
>>> from impep.experiments.data import DatasetWriter
>>> root = tempfile.mkdtemp()
>>> dataset = DatasetWriter(root)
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
import hashlib
import json
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from impep.analysis.schema import (
    BEH_COLUMNS,
    BIDS_VERSION,
    BIDSIGNORE,
    EVENTS_COLUMNS,
    NA,
    PARTICIPANTS_COLUMNS,
    beh_dir,
    check_label,
    format_row,
    header,
    names,
    read_rows,
    read_utf8,
    run_file,
    session_dir,
    session_file,
    sidecar,
    task_sidecar,
)
from impep.models.errors import ConfigError, DataError, check_range
from impep.models.files import atomic_write_bytes

__all__ = [
    "DatasetWriter",
    "SessionRecorder",
    "RecoveryState",
    "atomic_write_text",
    "append_durable",
    "read_journal",
    "journal_state",
    "run_number",
    "sha256_prefix",
    "plan_trial_line",
    "MAX_AGE_YEARS",
]

#: The oldest age ``participants.tsv`` accepts, years (a typo such as 300 is refused).
MAX_AGE_YEARS = 120


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Replace ``path`` by ``text`` atomically and durably (temp file, fsync, rename, fsync).

    A crash leaves either the old or the new file, never a mixture
    (:func:`impep.models.files.atomic_write_bytes`, UTF-8, ``\n`` line ends as given).
    """
    atomic_write_bytes(path, text.encode("utf-8"), overwrite=True)


def _append_bytes(path: Path, data: bytes, *, sync: bool) -> int:
    created = not path.exists()
    with open(path, "ab") as handle:
        handle.write(data)
        handle.flush()
        if sync:
            os.fsync(handle.fileno())
        size = handle.tell()
    if created and sync:
        _fsync_dir(path.parent)
    return size


def append_durable(path: str | Path, text: str, *, sync: bool = True) -> int:
    """Append ``text`` to ``path`` (created if needed), flush and fsync; return the new size, B.

    The text is written as UTF-8 with its newlines unchanged. With ``sync=False`` the data
    reach the kernel (they survive the process being killed) but are not forced to the disk (a
    power cut may lose them).
    """
    return _append_bytes(Path(path), text.encode("utf-8"), sync=sync)


def sha256_prefix(path: str | Path, size: int) -> str:
    """Hex SHA-256 of the first ``size`` bytes of ``path`` (what a ``done`` record commits).

    Examples
    --------
    >>> import hashlib, tempfile
    >>> path = Path(tempfile.mkdtemp()) / "x.tsv"
    >>> _ = path.write_bytes(b"a\\tb\\n1\\t2\\n")
    >>> sha256_prefix(path, 4) == hashlib.sha256(b"a\\tb\\n").hexdigest()
    True
    """
    digest = hashlib.sha256()
    left = int(size)
    with open(path, "rb") as handle:
        while left > 0:
            chunk = handle.read(min(left, 1 << 20))
            if not chunk:
                break
            digest.update(chunk)
            left -= len(chunk)
    return digest.hexdigest()


def _file_sha256(path: Path) -> str | None:
    """Hex SHA-256 of a whole file, or None when it does not exist."""
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except FileNotFoundError:
        return None


def _parse_plan(data: bytes, path: Path) -> dict[str, Any]:
    """The plan JSON object in ``data`` (``..._trials.json``), its top-level shape checked.

    Raises
    ------
    DataError
        Naming ``path`` (and the line, for text that is not JSON).
    """
    try:
        plan = json.loads(data.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise DataError(f"unreadable session plan: not UTF-8 text ({exc.reason} at byte "
                        f"{exc.start})", path=str(path)) from None
    except json.JSONDecodeError as exc:
        raise DataError(f"unreadable session plan: {exc.msg} (column {exc.colno})",
                        path=str(path), line=exc.lineno) from None
    except RecursionError:
        raise DataError("unreadable session plan: nested too deeply", path=str(path)) from None

    def refuse(what: str) -> None:
        raise DataError(f"the session plan's {what}: it was changed outside impep; restore it "
                        "from a backup, then resume", path=str(path))

    if not isinstance(plan, dict):
        refuse(f"content must be a JSON object, got {type(plan).__name__}")
    seed = plan.get("seed")
    if not (isinstance(seed, int) and not isinstance(seed, bool) and 0 <= seed < 2**63):
        refuse(f"field 'seed' must be a whole number in [0, 2**63), got {_short(seed)}")
    protocol = plan.get("protocol")
    if not (isinstance(protocol, dict) and isinstance(protocol.get("hash"), str)):
        refuse(f"field 'protocol' must be an object with the protocol's 'hash', got "
               f"{_short(protocol)}")
    trials = plan.get("trials")
    if not isinstance(trials, list):
        refuse(f"field 'trials' must be a list of trials, got {_short(trials)}")
    for index, trial in enumerate(trials, start=1):
        if not isinstance(trial, dict):
            raise DataError(f"the session plan's trial entry {index} must be an object, got "
                            f"{_short(trial)}: it was changed outside impep; restore it from a "
                            "backup, then resume", path=str(path),
                            line=plan_trial_line(path, index))
    if "n_trials" in plan and plan["n_trials"] != len(trials):
        refuse(f"field 'n_trials' is {_short(plan['n_trials'])} but it lists {len(trials)} "
               "trials")
    return plan


def plan_trial_line(path: str | Path, index: int) -> int | None:
    """The line of ``path`` (a plan, ``..._trials.json``) where trial entry ``index`` begins.

    For error messages about one trial of a plan that is valid JSON: the file is walked with
    :meth:`json.JSONDecoder.raw_decode`, whatever its layout.

    Parameters
    ----------
    path : str or Path
        The plan file.
    index : int
        The 1-based position of the entry in the plan's ``trials`` list.

    Returns
    -------
    int or None
        1-based line number; None when the file cannot be read, is not a JSON object with a
        ``trials`` list, or the list is shorter.

    Examples
    --------
    >>> import tempfile
    >>> path = Path(tempfile.mkdtemp()) / "x_trials.json"
    >>> _ = path.write_text('{"seed": 1,\\n "trials": [\\n  {"number": 1},\\n  {"number": 2}]}')
    >>> plan_trial_line(path, 2)
    4
    """
    try:
        text = Path(path).read_text(encoding="utf-8")
        starts = _trial_starts(text)
    except (OSError, ValueError, RecursionError, IndexError):
        return None
    if starts is None or not 1 <= index <= len(starts):
        return None
    return text.count("\n", 0, starts[index - 1]) + 1


def _trial_starts(text: str) -> list[int] | None:
    """Character offsets of the entries of the top-level ``trials`` list of JSON ``text``."""
    decoder = json.JSONDecoder()

    def skip(at: int, *allowed: str) -> int:
        while at < len(text) and (text[at].isspace() or text[at] in allowed):
            at += 1
        return at

    at = skip(0)
    if text[at] != "{":
        return None
    at, found = skip(at + 1), None
    while text[at] != "}":
        key, at = decoder.raw_decode(text, at)
        at = skip(at, ":")
        value_at = at
        value, at = decoder.raw_decode(text, at)
        if key == "trials" and isinstance(value, list):
            found = []
            inner = skip(value_at + 1)
            while text[inner] != "]":
                found.append(inner)
                _, inner = decoder.raw_decode(text, inner)
                inner = skip(inner, ",")
        at = skip(at, ",")
    return found


def read_journal(path: str | Path) -> tuple[list[dict[str, Any]], int]:
    """The journal's complete records and the byte length they occupy.

    Only a last line without its newline is a write cut short by a crash: it is not a record,
    and its bytes are past the returned length. Every newline-terminated line must be a JSON
    object.

    Raises
    ------
    DataError
        Naming the journal and the line, for a terminated line that is not a JSON object (the
        journal was damaged: impep writes each record with its newline in one write, so a crash
        cannot leave one). Nothing is repaired then; the later records stay where they are.
    """
    path = Path(path)
    if not path.exists():
        return [], 0
    data = path.read_bytes()
    lines = data.split(b"\n")[:-1]  # the remainder after the last newline is a torn write
    records, good = [], 0
    for number, line in enumerate(lines, start=1):
        try:
            record = json.loads(line)
        except (ValueError, RecursionError):  # not JSON, not UTF-8, or nested past the stack
            record = None
        if not isinstance(record, dict):
            later = len(lines) - number
            raise DataError(
                f"the session journal is damaged: this line is not a journal record "
                f"({later} record(s) follow it); impep will not guess which trials were "
                "committed. Restore the journal from a backup, or repair the line by hand",
                path=str(path), line=number)
        records.append(record)
        good += len(line) + 1
    return records, good


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


@contextlib.contextmanager
def _file_lock(path: Path) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (waits for the holder; released at exit)."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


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


class DatasetWriter:
    """A BIDS dataset root that impep writes into (read it with
    :class:`impep.analysis.load.Dataset`, via :func:`impep.analysis.load.load_dataset`).

    Parameters
    ----------
    root : str or Path
        The dataset folder (created if needed).
    name : str
        ``Name`` of ``dataset_description.json`` when it is created.
    """

    def __init__(self, root: str | Path, *, name: str = "impep behavioural dataset"):
        if not str(root).strip():  # Path("") would be the current folder
            raise ConfigError("the dataset folder (--data) must be named, got an empty path; "
                              "give a folder such as --data data")
        self.root = Path(root)
        self.name = name

    @property
    def participants_tsv(self) -> Path:
        """``participants.tsv``."""
        return self.root / "participants.tsv"

    @property
    def lock_path(self) -> Path:
        """``participants.tsv.lock``: held while the dataset-level files are merged."""
        return self.root / "participants.tsv.lock"

    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Hold the dataset's lock (other processes wait; released when this one ends)."""
        self.root.mkdir(parents=True, exist_ok=True)
        with _file_lock(self.lock_path):
            yield

    def ensure(self) -> None:
        """Create the dataset-level files that are missing (never overwrites user edits).

        ``dataset_description.json`` (Name, BIDSVersion, DatasetType, GeneratedBy), ``README``,
        ``.bidsignore`` (impep's own patterns added to any existing ones), ``participants.json``
        and an empty ``participants.tsv``; under the dataset's lock.
        """
        with self.lock():
            self._ensure_locked()

    def _ensure_locked(self) -> None:
        from impep import version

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
        present = read_utf8(ignore).splitlines() if ignore.exists() else []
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

        Columns that impep does not write (``handedness``, ``group``, ...) are kept as text.

        Raises
        ------
        DataError
            Naming the file and line of a malformed row.
        """
        return self._read_participants()[1]

    def _read_participants(self) -> tuple[list[str], list[dict[str, Any]]]:
        if not self.participants_tsv.exists():
            return list(names(PARTICIPANTS_COLUMNS)), []
        if self.participants_tsv.stat().st_size == 0:
            return list(names(PARTICIPANTS_COLUMNS)), []
        return read_rows(self.participants_tsv, PARTICIPANTS_COLUMNS, strict_end=False,
                         accept_crlf=True)

    def participant(self, label: str) -> dict[str, Any] | None:
        """The row of ``sub-<label>``, or None."""
        return next((r for r in self.participants() if r["participant_id"] == f"sub-{label}"),
                    None)

    def check_participant(self, label: str, *, observer: str = "human",
                          observer_seed: int | None = None,
                          observer_parameters: Mapping[str, float] | None = None,
                          age: int | None = None, sex: str | None = None) -> None:
        """Raise what :meth:`add_participant` would raise, without writing anything.

        Lets a session refuse a conflicting participant before its backend starts.
        """
        check_label("participant", label)
        new = _participant_row(label, observer, observer_seed, observer_parameters, age, sex)
        _merge_participant(self.participants(), new, self.participants_tsv)

    def add_participant(self, label: str, *, observer: str = "human",
                        observer_seed: int | None = None,
                        observer_parameters: Mapping[str, float] | None = None,
                        age: int | None = None, sex: str | None = None) -> None:
        """Add ``sub-<label>`` to ``participants.tsv`` or fill in its missing values.

        The file is read, merged and rewritten atomically under the dataset's lock, so
        sessions recording into one dataset at the same time keep each other's rows. Every
        column of the file is kept, those impep does not write included.

        Raises
        ------
        ConfigError
            For a label that is not letters and digits, or an age outside 0..120 years.
        DataError
            When the participant is already recorded with a different observer, observer
            parameters, age or sex (a pseudonym must not be reused for someone else).
        """
        check_label("participant", label)
        new = _participant_row(label, observer, observer_seed, observer_parameters, age, sex)
        with self.lock():
            self._ensure_locked()
            header_names, rows = self._read_participants()
            text = read_utf8(self.participants_tsv)
            raw = [dict(zip(header_names, line.split("\t"), strict=True))
                   for line in text.splitlines()[1:]]
            rows = _merge_participant(rows, new, self.participants_tsv)
            columns = header_names + [n for n in names(PARTICIPANTS_COLUMNS)
                                      if n not in header_names]
            known = {c.name: c for c in PARTICIPANTS_COLUMNS}
            lines = []
            for index, row in enumerate(rows):
                if row["participant_id"] == new["participant_id"]:  # the row written now
                    old = raw[index] if index < len(raw) else {}
                    fields = [known[n].format(row.get(n)) if n in known else old.get(n, NA)
                              for n in columns]
                else:  # everyone else's row: as it was, n/a in the columns impep adds
                    fields = [raw[index].get(n, NA) for n in columns]
                lines.append("\t".join(fields) + "\n")
            atomic_write_text(self.participants_tsv, "\t".join(columns) + "\n" + "".join(lines))


def _participant_row(label: str, observer: str, observer_seed: int | None,
                     observer_parameters: Mapping[str, float] | None, age: int | None,
                     sex: str | None) -> dict[str, Any]:
    if age is not None:
        check_range("age", age, low=0, high=MAX_AGE_YEARS)
        if int(age) != age:
            raise ConfigError(f"age must be a whole number of years, got {age!r}")
        age = int(age)
    parameters = (json.dumps(dict(observer_parameters), sort_keys=True)
                  if observer_parameters is not None else None)
    return {"participant_id": f"sub-{label}", "age": age, "sex": sex, "observer": observer,
            "observer_seed": observer_seed, "observer_parameters": parameters}


def _merge_participant(rows: list[dict[str, Any]], new: Mapping[str, Any],
                       path: Path) -> list[dict[str, Any]]:
    """``rows`` with ``new`` added or its missing values filled in (conflicts raise)."""
    for row in rows:
        if row["participant_id"] != new["participant_id"]:
            continue
        for key in ("observer", "observer_seed", "observer_parameters", "age", "sex"):
            old, value = row.get(key), new[key]
            if key == "observer_parameters" and old is not None and value is not None:
                old, value = json.loads(old), json.loads(value)
            if value is not None and old is not None and old != value:
                raise DataError(f"{new['participant_id']} is already recorded with "
                                f"{key}={row.get(key)}, not {new[key]}; use another "
                                "participant label", path=str(path))
            if old is None and value is not None:
                row[key] = new[key]
        return rows
    return [*rows, dict(new)]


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
    begun : bool
        Whether the journal holds the session's ``begin`` record.
    sizes, sha256 : dict
        Per run file (relative to the dataset root): its committed size, B, and the hex
        SHA-256 of its content up to that size (absent in journals written before digests).
    """

    done: dict[int, int] = field(default_factory=dict)
    attempts: dict[int, int] = field(default_factory=dict)
    interrupted: list[dict[str, Any]] = field(default_factory=list)
    finished: bool = False
    discarded_bytes: int = 0
    begun: bool = False
    sizes: dict[str, int] = field(default_factory=dict)
    sha256: dict[str, str] = field(default_factory=dict)
    # attempts started after the last commit: their runs (None: not journalled), and the
    # attempts still open (no done or interrupted record)
    _pending_runs: set = field(default_factory=set, repr=False)
    _open: dict = field(default_factory=dict, repr=False)

    def next_attempt(self, trial: int) -> int:
        """The attempt number the next try of ``trial`` gets."""
        return self.attempts.get(trial, 0) + 1

    def written_by_pending_attempt(self, run: int) -> bool:
        """Whether an attempt started after the last commit may have written run ``run``."""
        return None in self._pending_runs or int(run) in self._pending_runs


def journal_state(records: Sequence[Mapping[str, Any]], *,
                  path: str | Path | None = None) -> RecoveryState:
    """The :class:`RecoveryState` that journal ``records`` describe (nothing is changed).

    Parameters
    ----------
    records : sequence of mapping
        The journal's records in file order (:func:`read_journal`: record ``i`` is line
        ``i + 1``).
    path : str or Path, optional
        The journal, named in errors.

    Raises
    ------
    DataError
        Naming the journal and the line, for a record whose fields impep needs have the wrong
        type (``"trial": "x"``, a ``start`` without its trial, ``sizes`` that are not a mapping
        of file names to byte counts, a digest that is not 64 hex digits). Nothing is
        repaired: the journal was edited or damaged outside impep.
    """
    state = RecoveryState()
    where = None if path is None else str(path)
    for line, record in enumerate(records, start=1):
        _check_record(record, where, line)
        event = record.get("event")
        if event == "begin":
            state.begun = True
        elif event == "start":
            key = (record["trial"], record["attempt"])
            state.attempts[key[0]] = max(state.attempts.get(key[0], 0), key[1])
            state._open[key] = True
            state._pending_runs.add(record.get("run"))
        elif event == "done":
            state.done[record["trial"]] = record["attempt"]
            state._open.pop((record["trial"], record["attempt"]), None)
            state.sizes.update(record.get("sizes", {}))
            for name in record.get("sizes", {}):
                state.sha256.pop(name, None)
            state.sha256.update(record.get("sha256", {}))
            state._pending_runs = set()
        elif event == "interrupted":
            state._open.pop((record["trial"], record["attempt"]), None)
            state.interrupted.append({k: record[k] for k in ("trial", "attempt", "reason")})
        elif event == "finished":
            state.finished = True
    return state


_HEX_DIGEST = re.compile(r"[0-9a-f]{64}")


def _is_count(value: Any, low: int) -> bool:
    """Whether ``value`` is a JSON whole number >= ``low`` (``true`` is not a number)."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= low


def _is_run_file_name(name: Any) -> bool:
    """Whether ``name`` can be a file of the dataset as the journal writes it (relative)."""
    return (isinstance(name, str) and name != "" and "\x00" not in name
            and not name.startswith("/") and ".." not in name.split("/"))


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _check_record(record: Mapping[str, Any], path: str | None, line: int) -> None:
    """Raise a :class:`DataError` for a journal record whose fields impep reads are wrong."""

    def refuse(name: str, what: str) -> None:
        shown = "missing" if name not in record else f"{_short(record[name])}"
        raise DataError(f"journal record field {name!r} must be {what}, got {shown}: the "
                        "journal was changed outside impep; restore it from a backup",
                        path=path, line=line)

    event = record.get("event")
    if event in ("start", "done", "interrupted"):
        for name in ("trial", "attempt"):
            if not _is_count(record.get(name), 1):
                refuse(name, "a whole number >= 1")
    if event in ("start", "done") and record.get("run") is not None \
            and not _is_count(record["run"], 1):
        refuse("run", "a whole number >= 1 or absent")
    if event == "done":
        sizes = record.get("sizes", {})
        if not (isinstance(sizes, dict) and all(_is_run_file_name(k) and _is_count(v, 0)
                                                for k, v in sizes.items())):
            refuse("sizes", "an object of dataset-relative file names and byte counts >= 0")
        digests = record.get("sha256", {})
        if not (isinstance(digests, dict) and all(
                _is_run_file_name(k) and isinstance(v, str) and _HEX_DIGEST.fullmatch(v)
                for k, v in digests.items())):
            refuse("sha256", "an object of dataset-relative file names and SHA-256 hex digests")
    if event == "interrupted" and not isinstance(record.get("reason"), str):
        refuse("reason", "a text")
    if event == "begin":
        if record.get("n_trials") is not None and not _is_count(record["n_trials"], 0):
            refuse("n_trials", "a whole number >= 0")
        if record.get("seed") is not None and not _is_count(record["seed"], 0):
            refuse("seed", "a whole number >= 0")
        for name in ("protocol_hash", "plan_sha256", "protocol_sha256"):
            value = record.get(name)
            if value is not None and not isinstance(value, str):
                refuse(name, "a text")
        for name in ("plan_sha256", "protocol_sha256"):
            if record.get(name) is not None and not _HEX_DIGEST.fullmatch(record[name]):
                refuse(name, "a SHA-256 hex digest")


_RUN_NUMBER = re.compile(r"_run-(\d+)_")

#: The ending of every run file impep writes: the events and trial tables, and the BIDS
#: physio recordings of free viewing. Any other file in the folder (a copy the user made, a
#: ``..._run-1_beh-backup.tsv``) is not impep's: recovery neither counts nor touches it.
_RUN_FILE_ENDING = re.compile(r"_run-\d+_(events|beh|recording-[A-Za-z0-9]+_physio(events)?)"
                              r"\.tsv(\.gz)?$")


def run_number(path: str | Path) -> int:
    """The ``run-<n>`` entity of a run file's name.

    Raises
    ------
    DataError
        If the name has no ``_run-<digits>_`` entity.
    """
    match = _RUN_NUMBER.search(Path(path).name)
    if match is None:
        raise DataError("not a run file (no _run-<number>_ in its name)", path=str(path))
    return int(match.group(1))


class SessionRecorder:
    """Writes one session (participant x session x task) trial by trial, crash-safely.

    Parameters
    ----------
    dataset : DatasetWriter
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

    def __init__(self, dataset: DatasetWriter, participant: str, session: str, task: str, *,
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
        # per run file: (running SHA-256, bytes hashed) of what this process wrote
        self._digests: dict[str, tuple[Any, int]] = {}

    def run_path(self, run: int, suffix: str) -> Path:
        """A run's TSV file (``suffix`` ``"events"`` or ``"beh"``)."""
        return run_file(self.dataset.root, self.participant, self.session, self.task, run,
                        suffix)  # type: ignore[arg-type]

    def relative(self, path: Path) -> str:
        """``path`` relative to the dataset root (as written in the journal)."""
        return path.relative_to(self.dataset.root).as_posix()

    def run_files(self, pattern: str = "*.tsv") -> list[Path]:
        """The session's run files whose name ends as ``pattern`` (``*.tsv``, ``*.tsv.gz``).

        Only names impep writes (``_run-<n>_events.tsv``, ``_beh.tsv``,
        ``_recording-<label>_physio[events].tsv.gz``) are listed; other files beside them are
        the user's and are left alone.
        """
        stem = f"sub-{self.participant}_ses-{self.session}_task-{self.task}"
        return sorted(path for path in self.beh_folder.glob(f"{stem}_run-*_{pattern}")
                      if path.name.startswith(stem + "_run-")
                      and _RUN_FILE_ENDING.search(path.name[len(stem):]))

    # -- state -------------------------------------------------------------------------------

    def exists(self) -> bool:
        """Whether anything of the session is on disk: its plan, its journal or a run file.

        A session whose plan is missing but whose journal or trials are there is not new: it
        must be resumed (and then refuses, saying so) or moved away, never written over.
        """
        return (self.plan_path.exists() or self.journal_path.exists()
                or bool(self.run_files("*.tsv") or self.run_files("*.tsv.gz")))

    def load_plan(self) -> dict[str, Any]:
        """The saved plan (seed, protocol hash, trial list, ...), checked before it is used.

        The plan must be a JSON object with a whole-number ``seed``, a ``protocol`` object with
        its ``hash`` and a ``trials`` list of objects (the fields of each trial are the
        runner's to check). When the journal holds the session's ``begin`` record, the plan
        must also be the one the session began with: its number of trials and seed equal the
        record's, and the SHA-256 of the plan file and of the protocol copy
        (``..._protocol.toml``) equal the digests the record holds. A journal written before
        impep recorded those digests has none: the number of trials, the seed and the
        protocol hash are still compared, the files' contents cannot be
        (:meth:`plan_digested` says which).

        Raises
        ------
        DataError
            Naming the plan or the protocol copy (and, for text that is not JSON, the line),
            when the plan is missing or unreadable, has the wrong shape, or is not what the
            session began with; or naming the journal when it is damaged. Nothing is changed.
        """
        try:
            data = self.plan_path.read_bytes()
        except FileNotFoundError:
            if self.journal_path.exists() or self.run_files("*.tsv"):
                raise DataError(
                    "the session plan (its seed and trial list) is missing, but the session's "
                    "journal or recorded trials are there; impep cannot continue it without "
                    "the plan. Restore the file from a backup, or move the session's files "
                    "away and start again", path=str(self.plan_path)) from None
            raise DataError("no session plan (the session never started)",
                            path=str(self.plan_path)) from None
        plan = _parse_plan(data, self.plan_path)
        begin = self.begin_record()
        if begin is not None:
            self._check_plan_against(begin, plan, data)
        return plan

    def begin_record(self) -> dict[str, Any] | None:
        """The journal's (first) ``begin`` record, or None (no journal, or none yet).

        Raises
        ------
        DataError
            When the journal is damaged (:func:`read_journal`, :func:`journal_state`).
        """
        records, _ = read_journal(self.journal_path)
        journal_state(records, path=self.journal_path)
        return next((dict(r) for r in records if r.get("event") == "begin"), None)

    def plan_digested(self) -> bool:
        """Whether the journal's ``begin`` record holds the digests of the plan and the
        protocol copy (journals written before impep recorded them do not)."""
        begin = self.begin_record() or {}
        return begin.get("plan_sha256") is not None and begin.get("protocol_sha256") is not None

    def _check_plan_against(self, begin: Mapping[str, Any], plan: Mapping[str, Any],
                            data: bytes) -> None:
        """Refuse a plan or protocol copy that is not what the ``begin`` record saved."""
        journal = self.journal_path.name
        n_trials, seed = begin.get("n_trials"), begin.get("seed")
        if n_trials is not None and len(plan["trials"]) != n_trials:
            raise DataError(f"the trial list holds {len(plan['trials'])} trials but the "
                            f"session began with {n_trials} ({journal}): it was changed outside "
                            "impep; restore it from a backup, then resume",
                            path=str(self.plan_path))
        if seed is not None and plan["seed"] != seed:
            raise DataError(f"the trial list's seed {plan['seed']} differs from the seed {seed} "
                            f"the session began with ({journal}): it was changed outside impep; "
                            "restore it from a backup, then resume", path=str(self.plan_path))
        saved_hash = begin.get("protocol_hash")
        if saved_hash is not None and plan["protocol"]["hash"] != saved_hash:
            raise DataError(f"the trial list's protocol hash differs from the one the session "
                            f"began with ({journal}): it was changed outside impep; restore it "
                            "from a backup, then resume", path=str(self.plan_path))
        digest = begin.get("plan_sha256")
        if digest is not None and hashlib.sha256(data).hexdigest() != digest:
            raise DataError(f"the trial list is no longer the one the session began with (its "
                            f"SHA-256 differs from the digest in {journal}): a trial's "
                            "condition, seed or order was changed outside impep; restore it "
                            "from a backup, then resume", path=str(self.plan_path))
        digest = begin.get("protocol_sha256")
        if digest is not None:
            try:
                copy = self.protocol_path.read_bytes()
            except FileNotFoundError:
                raise DataError("the session's protocol copy is missing (the journal holds its "
                                "digest); restore it from a backup, then resume",
                                path=str(self.protocol_path)) from None
            if hashlib.sha256(copy).hexdigest() != digest:
                raise DataError(f"the session's protocol copy is no longer the one the session "
                                f"began with (its SHA-256 differs from the digest in {journal}):"
                                " it was changed outside impep; restore it from a backup, then "
                                "resume", path=str(self.protocol_path))

    def read_state(self) -> RecoveryState:
        """What the journal says, without repairing or changing anything.

        Raises
        ------
        DataError
            When the journal is damaged (:func:`read_journal`).
        """
        return journal_state(read_journal(self.journal_path)[0], path=self.journal_path)

    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Hold the session's exclusive lock (released when the process ends, even by kill -9).

        When nothing of the session was written while it was held (a start that failed its
        checks), the lock file and the session folders it created are removed again, so a
        failed start leaves no trace in the dataset.

        Raises
        ------
        DataError
            When another process is recording this session.
        """
        created = [p for p in (self.folder.parent, self.folder) if not p.exists()]
        self.folder.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                os.close(fd)
                if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise DataError("another impep process is recording this session right now",
                                    path=str(self.folder)) from None
                raise
            try:
                same = os.stat(self.lock_path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)  # its last holder removed the file after a failed start: lock anew
        try:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            yield
        finally:
            try:
                if not self.exists():
                    self.lock_path.unlink(missing_ok=True)
                    for folder in reversed(created):
                        with contextlib.suppress(OSError):  # not empty: someone else's
                            folder.rmdir()
            finally:
                os.close(fd)

    def begin(self, plan: Mapping[str, Any], protocol_text: str, *,
              events_sidecar: Mapping[str, Any], beh_sidecar: Mapping[str, Any]) -> None:
        """Save the plan, the protocol copy and the task sidecars, then open the journal.

        Everything is written atomically before the first trial; the plan before the journal,
        so a journal never exists without its plan.

        Raises
        ------
        DataError
            When anything of the session already exists (:meth:`exists`): an existing
            session is resumed, never begun again over its journal or trials.
        """
        if self.exists():
            raise DataError("the session already has a plan, a journal or recorded trials; "
                            "resume it (--resume) or choose another --session",
                            path=str(self.folder))
        self.beh_folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.protocol_path, protocol_text)
        for suffix, content in (("events", events_sidecar), ("beh", beh_sidecar)):
            atomic_write_text(task_sidecar(self.dataset.root, self.participant, self.session,
                                           self.task, suffix),  # type: ignore[arg-type]
                              json.dumps(content, indent=2) + "\n")
        atomic_write_text(self.plan_path, json.dumps(plan, indent=1) + "\n")
        self._journal(self._begin_record(plan))

    def _begin_record(self, plan: Mapping[str, Any]) -> dict[str, Any]:
        """The ``begin`` record of ``plan``, with the SHA-256 of the plan file and the protocol
        copy as they are on disk (written just before)."""
        return {"event": "begin", "time": _now(), "n_trials": len(plan.get("trials", [])),
                "seed": plan.get("seed"),
                "protocol_hash": (plan.get("protocol") or {}).get("hash"),
                "plan_sha256": _file_sha256(self.plan_path),
                "protocol_sha256": _file_sha256(self.protocol_path),
                "fsync_per_trial": self.durable}

    def recover(self) -> RecoveryState:
        """Read the journal, repair what a crash left, and return the session's state.

        Removes the journal's last line when a crash cut it short, removes the bytes of the run
        files past their last committed size and the run files no trial was committed to --
        both only when an attempt started after the last commit wrote them, and saving them in
        a ``recovered`` journal record first -- and marks each attempt that started but never
        finished as ``interrupted``. A session whose plan was saved but whose ``begin`` record
        never reached the journal gets it now.

        Raises
        ------
        DataError
            Naming the file, with nothing changed: a run file shorter than the journal says,
            or whose committed part is no longer what was committed (edited or re-saved outside
            impep); bytes or run files that no unfinished attempt wrote; run files beside a
            missing journal or one without its ``begin`` record; a damaged journal.
        """
        records, good = read_journal(self.journal_path)
        state = journal_state(records, path=self.journal_path)
        files = self.run_files("*.tsv")
        if not state.begun:
            if records or files or self.run_files("*.tsv.gz"):
                what = ("has no begin record" if records else "is missing")
                raise DataError(
                    f"the session journal {self.journal_path.name} {what}, but the session "
                    "has recorded files; impep cannot tell which trials were committed and "
                    "changes nothing. Restore the journal from a backup, or move the session's "
                    "files away and start again", path=str(self.journal_path))
        for name, committed in sorted(state.sizes.items()):
            if committed > 0 and not (self.dataset.root / name).exists():
                raise DataError(
                    f"the journal committed {committed} bytes of this file, but it is missing: "
                    "recorded trials were removed outside impep; impep changes nothing. "
                    "Restore the file from a backup, then resume",
                    path=str(self.dataset.root / name))
        plans: list[tuple[Path, int, str]] = []  # (file, keep bytes, discarded text)
        for path in files:
            name = self.relative(path)
            actual = path.stat().st_size
            committed = state.sizes.get(name)
            run = run_number(path)
            if committed is None:
                if not state.written_by_pending_attempt(run):
                    raise DataError(
                        "no committed trial of this session wrote this file, and no unfinished "
                        "attempt of its run was journalled: impep did not write it (or its "
                        "journal is incomplete) and leaves it alone. Move it out of the session "
                        "folder, or restore the journal from a backup", path=str(path))
                plans.append((path, -1, path.read_bytes().decode("utf-8", errors="replace")))
                continue
            if actual < committed:
                raise DataError(f"file is {actual} bytes but the journal committed {committed}: "
                                "data were lost outside impep; restore it from a backup",
                                path=str(path))
            self._check_prefix(path, name, committed, state)
            if actual > committed:
                if not state.written_by_pending_attempt(run):
                    raise DataError(
                        f"{actual - committed} bytes follow the last committed trial of this "
                        "file, and no unfinished attempt of its run was journalled: they were "
                        "added outside impep. Move them to another file (impep keeps only "
                        "what it recorded), then resume", path=str(path))
                with open(path, "rb") as handle:
                    handle.seek(committed)
                    tail = handle.read().decode("utf-8", errors="replace")
                plans.append((path, committed, tail))
        torn = b""
        if self.journal_path.exists() and self.journal_path.stat().st_size > good:
            with open(self.journal_path, "rb") as handle:  # a record cut short by a crash
                handle.seek(good)
                torn = handle.read()
            self._truncate(self.journal_path, good)
        if not state.begun and self.plan_path.exists():
            self._journal({**self._begin_record(self.load_plan()), "recreated":
                           "the process ended between saving the plan and journalling it"})
            state.begun = True
        if plans or torn:
            self._journal({"event": "recovered", "time": _now(),
                           "discarded": {self.relative(p): text for p, _, text in plans},
                           **({"journal_tail": torn.decode("utf-8", errors="replace")}
                              if torn else {})})
            for path, keep, _ in plans:
                actual = path.stat().st_size
                if keep < 0:
                    path.unlink()
                    _fsync_dir(path.parent)
                    state.discarded_bytes += actual
                else:
                    self._truncate(path, keep)
                    state.discarded_bytes += actual - keep
        self._digests.clear()
        for key in list(state._open):
            trial, attempt = key
            reason = "the process ended during the trial (crash, kill or power loss)"
            self._journal({"event": "interrupted", "time": _now(), "trial": trial,
                           "attempt": attempt, "reason": reason})
            state.interrupted.append({"trial": trial, "attempt": attempt, "reason": reason})
            del state._open[key]
        return state

    def check_committed(self, state: RecoveryState | None = None) -> None:
        """Check, reading only, that every committed file still holds what was committed.

        For each file of the journal's ``done`` records: it exists, it is at least the
        committed size, and its committed prefix has the journalled SHA-256 (journals from
        before the digests: the prefix ends at a line end). Bytes past the committed size are
        not data and are not checked. This is what :meth:`recover` checks first; a finished
        session, which is never recovered, is checked with it before it is reported.

        Raises
        ------
        DataError
            Naming the first file that is missing, shorter than committed or changed.
        """
        state = self.read_state() if state is None else state
        for name, committed in sorted(state.sizes.items()):
            path = self.dataset.root / name
            if not path.exists():
                if committed > 0:
                    raise DataError(
                        f"the journal committed {committed} bytes of this file, but it is "
                        "missing: recorded trials were removed outside impep; impep changes "
                        "nothing. Restore the file from a backup, then resume", path=str(path))
                continue
            actual = path.stat().st_size
            if actual < committed:
                raise DataError(f"file is {actual} bytes but the journal committed {committed}: "
                                "data were lost outside impep; restore it from a backup",
                                path=str(path))
            self._check_prefix(path, name, committed, state)

    def _check_prefix(self, path: Path, name: str, committed: int,
                      state: RecoveryState) -> None:
        digest = state.sha256.get(name)
        if digest is not None:
            if sha256_prefix(path, committed) != digest:
                raise DataError(
                    "the recorded trials in this file are no longer what impep committed (was "
                    "it edited or re-saved outside impep, e.g. with Windows line endings?); "
                    "impep changes nothing. Restore the file from a backup, then resume",
                    path=str(path))
            return
        if committed > 0:  # a journal from before the digests: the prefix must end a line
            with open(path, "rb") as handle:
                handle.seek(committed - 1)
                if handle.read(1) != b"\n":
                    raise DataError(
                        f"the committed {committed} bytes of this file do not end at a line "
                        "end: it was changed outside impep; restore it from a backup, then "
                        "resume", path=str(path))

    def _truncate(self, path: Path, size: int) -> None:
        with open(path, "r+b") as handle:
            handle.truncate(size)
            handle.flush()
            os.fsync(handle.fileno())

    # -- trials ------------------------------------------------------------------------------

    def note(self, record: Mapping[str, Any]) -> None:
        """Append a free record (resume, calibration, rest) to the journal."""
        self._journal({"time": _now(), **record})

    def note_begin(self, plan: Mapping[str, Any]) -> None:
        """Journal the ``begin`` record of a plan and protocol copy already written to disk
        (for session kinds that write them themselves, such as free viewing): the same record,
        with the same digests, as :meth:`begin` writes, so that resuming checks them."""
        self._journal(self._begin_record(plan))

    def start_trial(self, trial: int, attempt: int, run: int | None = None) -> None:
        """Journal that an attempt of ``trial`` (1-based) of ``run`` starts."""
        record = {"event": "start", "time": _now(), "trial": trial, "attempt": attempt}
        if run is not None:
            record["run"] = int(run)
        self._journal(record)

    def mark_interrupted(self, trial: int, attempt: int, reason: str) -> None:
        """Journal that an attempt ended without being written (Ctrl-C, an error)."""
        self._journal({"event": "interrupted", "time": _now(), "trial": trial,
                       "attempt": attempt, "reason": reason})

    def write_trial(self, trial: int, attempt: int, run: int,
                    events_rows: Sequence[Mapping[str, Any]],
                    beh_row: Mapping[str, Any]) -> None:
        """Append a trial's rows (fsync'ed), then commit them in the journal.

        The ``done`` record holds each file's new size and the SHA-256 of its whole content.

        Raises
        ------
        ConfigError
            When a row does not fit the schema: nothing is written to the run files then, and
            the rows are kept in an ``unwritten`` journal record (the trial is run again).
        DataError
            When a file was changed by someone else since this process last wrote it.
        """
        try:
            events_text = "".join(format_row(EVENTS_COLUMNS, row) for row in events_rows)
            beh_text = format_row(BEH_COLUMNS, beh_row)
        except ConfigError as exc:  # what the trial recorded stays in the journal
            self._journal({"event": "unwritten", "time": _now(), "trial": trial,
                           "attempt": attempt, "run": run, "reason": str(exc),
                           "events_rows": [_plain_row(row) for row in events_rows],
                           "beh_row": _plain_row(beh_row)})
            raise
        sizes, digests = {}, {}
        for suffix, columns, text in (("events", EVENTS_COLUMNS, events_text),
                                      ("beh", BEH_COLUMNS, beh_text)):
            path = self.run_path(run, suffix)
            name = self.relative(path)
            if not path.exists():
                text = header(columns) + text
            data = text.encode("utf-8")
            hasher, hashed = self._running_digest(path, name)
            size = _append_bytes(path, data, sync=self.durable)
            if size != hashed + len(data):
                raise DataError(f"file is {size} bytes after appending {len(data)} to "
                                f"{hashed}: someone else writes it", path=str(path))
            hasher.update(data)
            self._digests[name] = (hasher, size)
            sizes[name], digests[name] = size, hasher.hexdigest()
        self._journal({"event": "done", "time": _now(), "trial": trial, "attempt": attempt,
                       "run": run, "sizes": sizes, "sha256": digests})

    def _running_digest(self, path: Path, name: str) -> tuple[Any, int]:
        actual = path.stat().st_size if path.exists() else 0
        if name in self._digests:
            hasher, hashed = self._digests[name]
            if hashed == actual:
                return hasher.copy(), hashed
            raise DataError(f"file is {actual} bytes but this session wrote {hashed}: it was "
                            "changed outside impep while recording", path=str(path))
        hasher = hashlib.sha256()
        if actual:
            with open(path, "rb") as handle:
                hasher.update(handle.read())
        return hasher, actual

    def finish(self, summary: Mapping[str, Any]) -> None:
        """Write the experiment summary and the journal's ``finished`` record."""
        atomic_write_text(self.summary_path, json.dumps(summary, indent=2) + "\n")
        self._journal({"event": "finished", "time": _now()})

    def beh_rows(self) -> list[dict[str, Any]]:
        """Every committed ``_beh.tsv`` row of the session, runs in order (typed).

        With a journal, only the committed part of each file is read (bytes past it are not
        data); without one (a dataset shared without impep's own files), the whole files.

        Raises
        ------
        DataError
            Naming the file and line of a malformed row, or a damaged journal.
        """
        committed = self._committed_sizes()
        rows = []
        for path in sorted(self.run_files("beh.tsv"), key=run_number):
            rows += read_rows(path, BEH_COLUMNS, limit=self._limit(path, committed),
                              strict_end=False)[1]
        return rows

    def events_rows(self, run: int) -> list[dict[str, Any]]:
        """The committed ``_events.tsv`` rows of one run (typed)."""
        path = self.run_path(run, "events")
        if not path.exists():
            return []
        return read_rows(path, EVENTS_COLUMNS, limit=self._limit(path, self._committed_sizes()),
                         strict_end=False)[1]

    def _committed_sizes(self) -> dict[str, int] | None:
        if not self.journal_path.exists():
            return None
        return self.read_state().sizes

    def _limit(self, path: Path, committed: dict[str, int] | None) -> int | None:
        if committed is None:
            return None
        return committed.get(self.relative(path), 0)

    def _journal(self, record: Mapping[str, Any]) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        append_durable(self.journal_path, json.dumps(record, separators=(",", ":")) + "\n",
                       sync=self.durable)


def _plain_row(row: Mapping[str, Any]) -> dict[str, Any]:
    """``row`` as strict JSON values (NumPy scalars as numbers; NaN, infinities and other
    objects as their ``repr``), for the journal."""
    out: dict[str, Any] = {}
    for key, value in row.items():
        if type(value).__module__ == "numpy" and getattr(value, "ndim", None) == 0:
            value = value.item()  # a NumPy scalar
        if isinstance(value, float) and (value != value or abs(value) == float("inf")):
            value = repr(value)
        elif value is not None and not isinstance(value, (str, int, float)):
            value = repr(value)
        out[str(key)] = value
    return out
