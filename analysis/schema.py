"""The BIDS column schema and file layout of impep session data (written once, read everywhere).

:mod:`impep.experiments.data` writes session data with these columns and names and
:mod:`impep.analysis.load` reads them back, so what is written is what is read (DESIGN sec. 2). The
layout is BIDS 1.10 ``beh`` data:

``<root>/dataset_description.json``, ``README``, ``.bidsignore``,
``participants.tsv`` + ``participants.json``,
``sub-<label>/ses-<label>/beh/sub-<label>_ses-<label>_task-<task>_run-<n>_events.tsv``
(:data:`EVENTS_COLUMNS`: ``onset`` and ``duration`` first, then ``trial_type`` -- fixation,
stimulus and one ``response`` row per response-state interval of sec. 3.2.2),
``..._run-<n>_beh.tsv`` (:data:`BEH_COLUMNS`: one row per trial with its conditions,
percentages of A/B/both/none time and switches), JSON sidecars describing every column
(``..._task-<task>_events.json`` / ``_beh.json`` without the run entity, so that they apply to
every run by BIDS inheritance), and, in the session folder and listed in ``.bidsignore``, the
protocol copy ``..._protocol.toml``, the trial list ``..._trials.json``, the crash journal
``..._journal.jsonl`` and the experiment summary ``..._summary.json``.

Missing values are written ``n/a`` (BIDS). Times are seconds; percentages are of the full
trial length (sec. 3.2.2). Text cells are written by :func:`encode_text`: a tab, newline,
carriage return or backslash in a value becomes the two characters ``\\t``, ``\\n``, ``\\r``
or ``\\\\``, and :func:`decode_text` (every reader's :meth:`Column.parse`) turns them back, so a
multi-line task text round-trips exactly; other control characters cannot be written
(:func:`check_text`), and the protocol loaders refuse them before a session starts.

The same module turns rows back into what the models need, exactly as the runner built them:
:func:`observer_trial_from_row` (a ``_beh.tsv`` row and the protocol's audio parameters ->
:class:`impep.models.observers.ObserverTrial`) and :func:`response_intervals` (``_events.tsv``
response rows -> the trial's time line), so that fitting an observer to recorded data
(:mod:`analysis`) sees the trials the simulated observer saw.

Examples
--------
>>> from impep.analysis.schema import BEH_COLUMNS, format_row, names, run_file
>>> names(BEH_COLUMNS)[:4]
('trial', 'run', 'block', 'trial_in_run')
>>> run_file("data", "01", "1", "prerunambiguity", 1, "beh").as_posix()
'data/sub-01/ses-1/beh/sub-01_ses-1_task-prerunambiguity_run-1_beh.tsv'
>>> from impep.analysis.schema import EVENTS_COLUMNS
>>> format_row(EVENTS_COLUMNS, {"onset": 1.0, "duration": 0.5, "trial_type": "response",
...                             "trial": 1, "response": "none"})
'1.000000\\t0.500000\\tresponse\\t1\\tnone\\tn/a\\n'
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

from impep.models.errors import ConfigError, DataError
from impep.models.observers import ObserverTrial

__all__ = [
    "BIDS_VERSION",
    "NA",
    "Column",
    "TEXT_ESCAPES",
    "check_text",
    "encode_text",
    "decode_text",
    "EVENTS_COLUMNS",
    "BEH_COLUMNS",
    "PARTICIPANTS_COLUMNS",
    "VIEWING_EVENTS_COLUMNS",
    "VIEWING_BEH_COLUMNS",
    "CONDITION_COLUMNS",
    "VISUAL_DIRECTIONS",
    "AUDIO_MOTIONS",
    "REPORTS",
    "BIDSIGNORE",
    "names",
    "column",
    "sidecar",
    "header",
    "format_row",
    "parse_row",
    "read_bytes",
    "read_rows",
    "read_table",
    "read_utf8",
    "check_label",
    "MAX_LABEL_LENGTH",
    "subject_dir",
    "session_dir",
    "beh_dir",
    "run_file",
    "task_sidecar",
    "session_file",
    "stem",
    "AUDIO_SAMPLE_STEP_S",
    "panned_ild_db",
    "observer_trial",
    "SubjectData",
    "observer_trial_from_row",
    "protocol_audio_params",
    "response_intervals",
    "trial_rows",
    "task_sidecars",
    "parse_orientation",
    "format_orientation",
    "snap_intervals",
]

BIDS_VERSION = "1.10.0"
NA = "n/a"

VISUAL_DIRECTIONS = ("left", "right", "up", "down", "none")
AUDIO_MOTIONS = ("none", "alternating-lr", "alternating-rl", "lr", "rl")
REPORTS = ("visual_coherence", "audio_direction")

_ORIENTATION = re.compile(r"^\s*([+-]?\d+(?:\.\d+)?)\s*/\s*([+-]?\d+(?:\.\d+)?)\s*$")
_LABEL = re.compile(r"^[A-Za-z0-9]+$")

#: The longest participant, session or task label, characters. With three labels this long the
#: longest file name impep writes (``sub-..._ses-..._task-..._run-N_recording-eye1_physioevents
#: .tsv.gz``, a kept raw recording) stays far below the 255-byte file-name limit of Linux,
#: macOS and Windows file systems, so a label is refused before anything is written rather than
#: failing with "File name too long" halfway through a session's first files.
MAX_LABEL_LENGTH = 32

#: The characters a TSV cell cannot hold verbatim and the two-character escapes written for
#: them (the backslash itself is doubled, so that :func:`decode_text` undoes
#: :func:`encode_text` exactly).
TEXT_ESCAPES: Mapping[str, str] = MappingProxyType(
    {"\\": "\\\\", "\t": "\\t", "\n": "\\n", "\r": "\\r"})
_UNESCAPES = {escape[1]: char for char, escape in TEXT_ESCAPES.items()}
_ESCAPE = re.compile(r"\\([\\tnr])")


def check_text(name: str, text: str) -> str:
    """Return ``text`` if every character can be written in a TSV cell by :func:`encode_text`.

    Tabs, newlines, carriage returns and backslashes are escaped; what cannot be written is
    refused: other control characters (U+0000-U+001F, U+007F-U+009F), the Unicode line and
    paragraph separators (U+2028, U+2029: text readers split lines there) and lone surrogates
    (not UTF-8).

    Parameters
    ----------
    name : str
        What the text is (``"column 'task_text'"``, ``"protocol.toml: task_text"``), for the
        message.
    text : str
        The value.

    Raises
    ------
    ConfigError
        Naming ``name``, the character (``U+000B``) and its position, and what is allowed.

    Examples
    --------
    >>> check_text("task_text", "Look.\\nThen press SPACE.")
    'Look.\\nThen press SPACE.'
    >>> check_text("task_text", "Look.\\x0bThen")
    Traceback (most recent call last):
    ...
    impep.models.errors.ConfigError: task_text may not contain U+000B (character 6 of ...
    """
    for index, char in enumerate(text):
        if char in TEXT_ESCAPES:
            continue
        code = ord(char)
        if code < 0x20 or 0x7F <= code <= 0x9F or code in (0x2028, 0x2029) \
                or 0xD800 <= code <= 0xDFFF:
            raise ConfigError(f"{name} may not contain U+{code:04X} (character {index + 1} of "
                              f"{text!r}): a TSV cell holds printable text, tabs and line "
                              "breaks")
    return text


def encode_text(text: str) -> str:
    """The TSV cell of ``text``: backslash, tab, newline and carriage return as ``\\\\``,
    ``\\t``, ``\\n`` and ``\\r`` (:data:`TEXT_ESCAPES`); everything else verbatim.

    Examples
    --------
    >>> print(encode_text("two\\nlines\\tand C:\\\\data"))
    two\\nlines\\tand C:\\\\data
    >>> decode_text(encode_text("a\\\\n\\r\\n")) == "a\\\\n\\r\\n"
    True
    """
    if not any(char in text for char in TEXT_ESCAPES):
        return text
    return "".join(TEXT_ESCAPES.get(char, char) for char in text)


def decode_text(text: str) -> str:
    """The text of a TSV cell written by :func:`encode_text` (the exact inverse).

    A backslash followed by anything other than ``\\``, ``t``, ``n`` or ``r`` is kept as it
    is (cells written before impep encoded its text).
    """
    if "\\" not in text:
        return text
    return _ESCAPE.sub(lambda match: _UNESCAPES[match.group(1)], text)


@dataclass(frozen=True)
class Column:
    """One TSV column: name, type, unit and the description written into the JSON sidecar.

    Parameters
    ----------
    name : str
        Column name (snake_case; BIDS's ``onset``/``duration``/``trial_type`` where they
        apply).
    dtype : {"int", "float", "str"}
        Value type.
    description : str
        What the column holds (written as ``Description``).
    unit : str or None
        Unit of a numeric column (``Units``): ``"s"``, ``"%"``, ``"deg"``.
    levels : mapping of str to str, optional
        Allowed values of a categorical column and their meanings (``Levels``).
    long_name : str or None
        Short human-readable name (``LongName``).
    nullable : bool
        Whether ``n/a`` is allowed.
    """

    name: str
    dtype: Literal["int", "float", "str"]
    description: str
    unit: str | None = None
    levels: Mapping[str, str] | None = None
    long_name: str | None = None
    nullable: bool = True

    def __post_init__(self) -> None:
        if self.levels is not None:
            object.__setattr__(self, "levels", MappingProxyType(dict(self.levels)))

    def format(self, value: Any) -> str:
        """The TSV text of ``value`` (``n/a`` for None/NaN; text through :func:`encode_text`).

        Raises
        ------
        ConfigError
            For a value of the wrong type, not among the levels, missing where not nullable,
            or text that no TSV cell can hold (:func:`check_text`).
        """
        if value is None or (isinstance(value, float) and math.isnan(value)):
            if not self.nullable:
                raise ConfigError(f"column {self.name!r} must have a value, got {value!r}")
            return NA
        if self.dtype == "int":
            if isinstance(value, bool) or not float(value).is_integer():
                raise ConfigError(f"column {self.name!r} must be an integer, got {value!r}")
            return str(int(value))
        if self.dtype == "float":
            number = float(value)
            if not math.isfinite(number):
                raise ConfigError(f"column {self.name!r} must be finite, got {value!r}")
            return f"{number:.6f}"
        text = str(value)
        if self.levels is not None and text not in self.levels:
            raise ConfigError(f"column {self.name!r} must be one of {list(self.levels)}, "
                              f"got {text!r}")
        return encode_text(check_text(f"column {self.name!r}", text))

    def parse(self, text: str) -> Any:
        """The value of a TSV field (None for ``n/a``; text through :func:`decode_text`).

        Raises
        ------
        ValueError
            When the text is not of the column's type or level set.
        """
        if text == NA:
            if not self.nullable:
                raise ValueError(f"column {self.name!r} may not be n/a")
            return None
        if self.dtype == "int":
            return int(text)
        if self.dtype == "float":
            return float(text)
        text = decode_text(text)
        if self.levels is not None and text not in self.levels:
            raise ValueError(f"column {self.name!r} must be one of {list(self.levels)}, "
                             f"got {text!r}")
        return text

    def sidecar_entry(self) -> dict[str, Any]:
        """The column's BIDS sidecar object (LongName, Description, Units, Levels)."""
        entry: dict[str, Any] = {}
        if self.long_name:
            entry["LongName"] = self.long_name
        entry["Description"] = self.description
        if self.unit:
            entry["Units"] = self.unit
        if self.levels:
            entry["Levels"] = dict(self.levels)
        return entry

    @property
    def pandas_dtype(self) -> str:
        """The pandas dtype the reader uses (nullable integers, floats, strings)."""
        return {"int": "Int64", "float": "float64", "str": "string"}[self.dtype]


_RESPONSE_LEVELS = {
    "A": "answer A held (key A down alone; its meaning is given per task in the sidecar)",
    "B": "answer B held (key B down alone)",
    "both": "both response keys held at once",
    "none": "no answer (no response key held): the subject was unsure",
}

EVENTS_COLUMNS: tuple[Column, ...] = (
    Column("onset", "float", "Start of the period, seconds from the start of the run (the "
           "nominal schedule: trials follow each other without gaps, fixation then stimulus).",
           unit="s", nullable=False),
    Column("duration", "float", "Length of the period.", unit="s", nullable=False),
    Column("trial_type", "str", "Kind of period.", nullable=False, levels={
        "fixation": "fixation point / cue before the stimulus (Fig. 3.3)",
        "stimulus": "stimulus presentation, throughout which the subject responds",
        "response": "one interval of the response time line (state in column response)",
    }),
    Column("trial", "int", "Trial number within the session (1-based, order of the trial "
           "list); joins the rows of _beh.tsv.", nullable=False),
    Column("response", "str", "Response state of a response interval (sec. 3.2.2); n/a on "
           "fixation and stimulus rows.", levels=_RESPONSE_LEVELS),
    Column("key", "str", "Response key(s) held during the interval (n/a when none).",
           long_name="held keys"),
)

BEH_COLUMNS: tuple[Column, ...] = (
    Column("trial", "int", "Trial number within the session (1-based, order of the trial "
           "list saved before the first trial).", nullable=False),
    Column("run", "int", "Run number (1-based).", nullable=False),
    Column("block", "int", "Block (random sequence) number within the run (1-based).",
           nullable=False),
    Column("trial_in_run", "int", "Trial number within the run (1-based).", nullable=False),
    Column("attempt", "int", "1 for a trial recorded at the first try; k > 1 when k - 1 "
           "earlier attempts were interrupted (crash, kill or Ctrl-C) and discarded; their "
           "partial data are kept in the session journal.", nullable=False),
    Column("trial_onset", "float", "Trial start (fixation onset), seconds from the start of "
           "the run on the nominal schedule (BIDS keeps onset/duration for _events.tsv).",
           unit="s", nullable=False),
    Column("trial_duration", "float", "Trial length: fixation plus stimulus.", unit="s",
           nullable=False),
    Column("stimulus_onset", "float", "Stimulus onset, seconds from the start of the run.",
           unit="s", nullable=False),
    Column("stimulus_duration", "float", "Stimulus (response window) length.", unit="s",
           nullable=False),
    Column("condition", "str", "The trial's condition: factor=level pairs joined by ';'.",
           nullable=False),
    Column("orientation", "str", "Grating orientation condition a/b: orientations of the two "
           "gratings relative to the global motion axis, deg (e.g. -45/+45 is the symmetric "
           "+-45 condition, -23/+45 asymmetric); n/a without a visual stimulus."),
    Column("orientation_a_deg", "float", "Orientation of the first grating relative to the "
           "global motion axis.", unit="deg"),
    Column("orientation_b_deg", "float", "Orientation of the second grating.", unit="deg"),
    Column("visual_direction", "str", "Global (coherent) visual motion direction.",
           levels={d: f"global motion {d}" if d != "none" else "no visual stimulus"
                   for d in VISUAL_DIRECTIONS}),
    Column("audio_motion", "str", "Auditory motion of the amplitude-panned noise (sec. 3.2.2).",
           levels={
               "none": "no sound",
               "alternating-lr": "5 s left-to-right and right-to-left sweeps alternating, "
                                 "starting left-to-right",
               "alternating-rl": "the mirrored condition, starting right-to-left",
               "lr": "left-to-right sweeps only, the path restarting",
               "rl": "right-to-left sweeps only, the path restarting",
           }),
    Column("visual_stimulus", "str", "Visual stimulus generator.", levels={
        "aperture_array": "Alais et al. (1998) 4x4 aperture gratings (stimuli.gratings)",
        "plaid": "two overlapping gratings in one aperture (stimuli.gratings)",
        "none": "no visual stimulus",
    }),
    Column("report", "str", "What the subject reported.", nullable=False, levels={
        "visual_coherence": "A = coherent global motion, B = incoherent (more than one motion)",
        "audio_direction": "A = right-to-left auditory motion, B = left-to-right",
    }),
    Column("percent_a", "float", "Time with answer A, relative to the full trial (stimulus) "
           "length.", unit="%", nullable=False),
    Column("percent_b", "float", "Time with answer B, relative to the full trial length.",
           unit="%", nullable=False),
    Column("percent_both", "float", "Time with both keys held.", unit="%", nullable=False),
    Column("percent_none", "float", "Time with no answer.", unit="%", nullable=False),
    Column("switches", "int", "Changes between answers A and B (no-answer periods between "
           "them skipped).", nullable=False),
    Column("first_response", "float", "Latency of the first A or B answer from stimulus "
           "onset; n/a when there was none.", unit="s"),
    Column("dropped_frames", "int", "Frames shown late (interval > 1.5 nominal periods), as "
           "the presentation backend measured; n/a when the backend shows no frames."),
    # measured by the presentation backends (window, browser); n/a for simulated/replayed trials
    Column("frame_interval_mean", "float", "Mean interval between consecutive display "
           "refreshes (flips or animation frames) during the stimulus, as measured.", unit="s"),
    Column("frame_interval_sd", "float", "Standard deviation of those intervals.", unit="s"),
    Column("frame_interval_max", "float", "Longest of those intervals.", unit="s"),
    Column("frame_timing", "str", "Whether the trial's dropped frames stayed within the "
           "protocol's presentation.max_dropped_frames.", levels={
               "ok": "dropped frames within the protocol's threshold",
               "flagged": "more dropped frames than the protocol allows: check this trial",
               "unknown": "the backend reported no frame times: not measured"}),
    Column("audio_onset_offset", "float", "Start of the sound minus the first stimulus frame, "
           "as the backend measured it (the audio driver's DAC time or the AudioContext "
           "clock); n/a without sound or without an audio device.", unit="s"),
    Column("key_repeats", "int", "Auto-repeated key-downs of held keys (ignored for the time "
           "line)."),
    Column("focus_losses", "int", "Times the window or page lost the keyboard focus during the "
           "trial (held keys were released then)."),
    Column("backend", "str", "Presentation backend that ran the trial (simulated, replay, "
           "window, browser, ...).", nullable=False),
    Column("trial_seed", "int", "Seed of the trial's own randomness (stimulus noise, "
           "simulated observer), derived from the session seed and the trial number.",
           nullable=False),
)

PARTICIPANTS_COLUMNS: tuple[Column, ...] = (
    Column("participant_id", "str", "Pseudonymous participant label.", nullable=False),
    Column("age", "int", "Age at recording.", unit="year"),
    Column("sex", "str", "Sex as reported.", levels={
        "M": "male", "F": "female", "O": "other"}),
    Column("observer", "str", "Who answered: a person, or a simulated observer of "
           "impep.models.observers (sec. 2.1, Fig. 2.2: observers are interchangeable).",
           nullable=False, levels={
               "human": "a person",
               "bistable-coherence": "impep.models.observers.BistableCoherenceObserver",
               "audio-visual-direction": "impep.models.observers.AudioVisualDirectionObserver",
           }),
    Column("observer_seed", "int", "Seed from which a simulated observer's parameters were "
           "drawn; n/a for people."),
    Column("observer_parameters", "str", "A simulated observer's parameters as a JSON object "
           "(flat names of models.observers, e.g. visual.mean_dwell_s); n/a for people."),
)

#: The ``_events.tsv`` of a free-viewing run (sec. 6.2.1,
#: :mod:`impep.experiments.presentation.eyetracking`): fixation, room and the ending key press.
VIEWING_EVENTS_COLUMNS: tuple[Column, ...] = (
    Column("onset", "float", "Start of the period, seconds on the run clock (0 = the "
           "trial's fixation point; the clock of the eye-tracking timestamps).", unit="s",
           nullable=False),
    Column("duration", "float", "Length of the period (0 for a key press).", unit="s",
           nullable=False),
    Column("trial_type", "str", "Kind of period.", nullable=False, levels={
        "fixation": "central fixation point before the room (gaze check)",
        "scene": "the virtual room, explored freely until the subject's key press "
                 "(thesis Fig. 6.2)",
        "response": "the key press that ended the presentation",
    }),
    Column("trial", "int", "Trial number within the session (1-based).", nullable=False),
    Column("scene", "str", "Name of the virtual room (stimuli.vr scene)."),
    Column("stim_file", "str", "The scene file, relative to the dataset's stimuli folder."),
    Column("key", "str", "The key pressed (response rows)."),
)

#: The ``_beh.tsv`` of a free-viewing run: the room presentation's summary row.
VIEWING_BEH_COLUMNS: tuple[Column, ...] = (
    Column("trial", "int", "Trial number within the session (1-based).", nullable=False),
    Column("run", "int", "Recording run: one per room presentation (run n is trial n).",
           nullable=False),
    Column("attempt", "int", "1 at the first try; k > 1 after k - 1 interrupted attempts.",
           nullable=False),
    Column("scene", "str", "Name of the virtual room.", nullable=False),
    Column("stim_file", "str", "The scene file, relative to the stimuli folder.",
           nullable=False),
    Column("scene_onset", "float", "When the room appeared, s on the run clock.", unit="s",
           nullable=False),
    Column("scene_duration", "float", "How long the subject explored the room.", unit="s",
           nullable=False),
    Column("ended_by", "str", "What ended the presentation.", nullable=False, levels={
        "key": "the subject's key press (ready to describe the room)",
        "time-limit": "the protocol's max_trial_s",
    }),
    Column("gaze_samples", "int", "Gaze samples recorded during the room.", nullable=False),
    Column("gaze_valid_fraction", "float", "Fraction of those samples with a valid gaze."),
    Column("fixations", "int", "Fixations detected (I-VT, analysis.gaze.detect_fixations).",
           nullable=False),
    Column("frames", "int", "Frames rendered and shown.", nullable=False),
    Column("frame_interval_mean", "float", "Mean interval between shown frames.", unit="s"),
    Column("frame_interval_sd", "float", "Standard deviation of those intervals.", unit="s"),
    Column("dropped_frames", "int", "Intervals longer than 1.5 nominal render periods."),
    Column("task_text", "str", "The exploratory task the subject was given (sec. 6.2.1). "
           "Newlines, tabs, carriage returns and backslashes are written as the two "
           "characters \\n, \\t, \\r and \\\\ (impep.analysis.schema.encode_text)."),
    Column("trial_seed", "int", "Seed of the trial's randomness.", nullable=False),
)

#: The condition columns of _beh.tsv, i.e. the protocol factors they hold.
CONDITION_COLUMNS = ("orientation", "visual_direction", "audio_motion")

#: Patterns of the files impep keeps beside the BIDS data (written into ``.bidsignore``): the
#: protocol copy, trial list, journal, summary, locks, and the raw recording a free-viewing
#: trial keeps until its formatted files are committed (``..._rawrecording.npz``).
BIDSIGNORE = ("*_protocol.toml", "*_trials.json", "*_journal.jsonl", "*_summary.json",
              "*.lock", "*_rawrecording.npz")


def names(columns: Sequence[Column]) -> tuple[str, ...]:
    """The column names, in order."""
    return tuple(c.name for c in columns)


def column(columns: Sequence[Column], name: str) -> Column:
    """The column called ``name`` (``KeyError`` if absent)."""
    for c in columns:
        if c.name == name:
            return c
    raise KeyError(name)


def sidecar(columns: Sequence[Column], *, levels: Mapping[str, Mapping[str, str]] | None = None,
            extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The JSON sidecar of a TSV file: one entry per column, then ``extra`` keys.

    Parameters
    ----------
    columns : sequence of Column
        The file's columns.
    levels : mapping, optional
        Per column, levels replacing the schema's (e.g. the task's meaning of A and B).
    extra : mapping, optional
        Further top-level keys (``TaskName``, ``Instructions``, ...), written first.
    """
    out: dict[str, Any] = dict(extra or {})
    for c in columns:
        entry = c.sidecar_entry()
        if levels and c.name in levels:
            entry["Levels"] = dict(levels[c.name])
        out[c.name] = entry
    return out


def header(columns: Sequence[Column]) -> str:
    """The TSV header line (with its newline)."""
    return "\t".join(names(columns)) + "\n"


def format_row(columns: Sequence[Column], row: Mapping[str, Any]) -> str:
    """One TSV line (with its newline); absent keys are ``n/a``.

    Raises
    ------
    ConfigError
        For a key that is not a column or a value the column refuses.
    """
    unknown = set(row) - set(names(columns))
    if unknown:
        raise ConfigError(f"not columns of this file: {sorted(unknown)}")
    return "\t".join(c.format(row.get(c.name)) for c in columns) + "\n"


def parse_row(columns: Sequence[Column], fields: Sequence[str],
              header_names: Sequence[str]) -> dict[str, Any]:
    """Values of one TSV line split into ``fields`` under ``header_names``.

    Columns of the schema are typed; other columns are kept as text.

    Raises
    ------
    ValueError
        On a wrong field count or a value the column refuses.
    """
    if len(fields) != len(header_names):
        raise ValueError(f"expected {len(header_names)} fields, got {len(fields)}")
    known = {c.name: c for c in columns}
    return {name: known[name].parse(text) if name in known else (None if text == NA else text)
            for name, text in zip(header_names, fields, strict=True)}


def read_bytes(path: str | Path) -> bytes:
    """The bytes of a recorded file, or a :class:`impep.models.errors.DataError` naming it
    (``file not found``; ``cannot read``: permission, a directory, other OS errors)."""
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise DataError("file not found", path=str(path)) from None
    except OSError as exc:
        raise DataError(f"cannot read: {exc.strerror or exc}", path=str(path)) from None


def read_utf8(path: str | Path) -> str:
    """The text of a UTF-8 file (gzip-decompressed first when the name ends in ``.gz``).

    Every reader of recorded data goes through here, so that a damaged file -- a stray
    non-UTF-8 byte, a truncated gzip stream left by a crash during recording, no read
    permission, a folder where a file should be -- is a :class:`impep.models.errors.DataError`
    naming the file (and, for a bad byte, its line) rather than a traceback.

    Raises
    ------
    DataError
        ``file not found``; ``not UTF-8 text`` (with the line and the byte); ``truncated or
        corrupt gzip data``; ``cannot read`` (permission, a directory, other OS errors).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "x.tsv"
    >>> _ = path.write_bytes(b"trial\\n1\\n\\xff\\n")
    >>> try:
    ...     read_utf8(path)
    ... except DataError as error:
    ...     print(str(error).split(": ", 1)[1])
    not UTF-8 text: byte 0xff at offset 8
    """
    import gzip
    import zlib

    path = Path(path)
    data = read_bytes(path)
    if path.suffix == ".gz":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError, zlib.error) as exc:
            raise DataError(f"truncated or corrupt gzip data ({exc or type(exc).__name__}); "
                            "a recording cut short?", path=str(path)) from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise DataError(f"not UTF-8 text: byte {data[exc.start]:#04x} at offset {exc.start}",
                        path=str(path), line=line) from None


def read_rows(path: str | Path, columns: Sequence[Column], *, limit: int | None = None,
              required: Iterable[str] | None = None, strict_end: bool = True,
              accept_crlf: bool = False) -> tuple[list[str], list[dict[str, Any]]]:
    """The header and the typed rows of a TSV file of this schema: the one TSV reader.

    Every reader of impep's tables goes through here: :func:`read_table` (the analysis), the
    session writer reading back its committed rows (:mod:`impep.experiments.data`) and the
    participants table.

    Parameters
    ----------
    path : str or Path
        The TSV file.
    columns : sequence of Column
        Its schema; cells of schema columns are parsed (:func:`parse_row`), others stay text.
    limit : int, optional
        Read only the first ``limit`` bytes (a session's committed prefix); an empty prefix
        has no rows.
    required : iterable of str, optional
        Columns that must be in the header (default: none).
    strict_end : bool
        Refuse a last line without its newline (a write cut short by a crash); with False it
        is parsed like the others.
    accept_crlf : bool
        Read ``\\r\\n`` line ends as ``\\n`` (a table people edit, such as
        ``participants.tsv`` saved by a spreadsheet); recorded data is read byte-exact.

    Returns
    -------
    (list of str, list of dict)
        The header's column names and one dict per row.

    Raises
    ------
    DataError
        Naming the file and line: a missing or unreadable file (:func:`read_utf8`), an empty
        file (without ``limit``), a missing required column, a wrong field count or a
        malformed value.
    """
    path = Path(path)
    if limit is None:
        text = read_utf8(path)
        if not text:
            raise DataError("empty file (no header line)", path=str(path), line=1)
    else:
        try:
            with open(path, "rb") as handle:
                data = handle.read(limit)
        except OSError as exc:
            raise DataError(f"cannot read: {exc.strerror or exc}", path=str(path)) from None
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise DataError(f"not UTF-8 text ({exc})", path=str(path),
                            line=data[:exc.start].count(b"\n") + 1) from None
        if not text:
            return [], []
    if accept_crlf:
        text = text.replace("\r\n", "\n")
    lines = text.split("\n")
    if lines[-1] == "":
        lines.pop()
    elif strict_end and len(lines) > 1:
        raise DataError("the last line has no newline (a write cut short?)", path=str(path),
                        line=len(lines))
    header_names = lines[0].split("\t")
    missing = [n for n in (required or ()) if n not in header_names]
    if missing:
        raise DataError(f"missing columns {missing}", path=str(path), line=1)
    rows = []
    for number, line in enumerate(lines[1:], start=2):
        try:
            rows.append(parse_row(columns, line.split("\t"), header_names))
        except ValueError as exc:
            raise DataError(str(exc), path=str(path), line=number) from None
    return header_names, rows


def read_table(path: str | Path, columns: Sequence[Column], *,
               required: Iterable[str] | None = None):
    """Read a TSV file of this schema into a typed pandas DataFrame (:func:`read_rows`).

    Parameters
    ----------
    path : str or Path
        The TSV file.
    columns : sequence of Column
        Its schema; schema columns get their dtype, other columns stay strings.
    required : iterable of str, optional
        Columns that must be in the header (default: the schema's non-nullable ones).

    Raises
    ------
    DataError
        As :func:`read_rows`.
    """
    import pandas as pd

    required = [c.name for c in columns if not c.nullable] if required is None else list(required)
    header_names, rows = read_rows(path, columns, required=required)
    frame = pd.DataFrame(rows, columns=header_names)
    known = {c.name: c for c in columns}
    for name in header_names:
        if name in known:
            frame[name] = frame[name].astype(known[name].pandas_dtype)
    return frame


def check_label(kind: str, label: str) -> str:
    """Return ``label`` if it is a valid pseudonymous BIDS label (letters and digits only, at
    most :data:`MAX_LABEL_LENGTH` characters).

    Raises
    ------
    ConfigError
        Naming ``kind`` (participant, session, task) and the offending label.

    Examples
    --------
    >>> check_label("participant", "01")
    '01'
    >>> check_label("participant", "Jane Doe")
    Traceback (most recent call last):
    ...
    impep.models.errors.ConfigError: participant label must be letters and digits only ... \
got 'Jane Doe'
    """
    if not isinstance(label, str) or not _LABEL.fullmatch(label):
        raise ConfigError(f"{kind} label must be letters and digits only (a pseudonym such as "
                          f"01 or P07, no spaces, dashes, underscores or names), got {label!r}")
    if len(label) > MAX_LABEL_LENGTH:
        raise ConfigError(f"{kind} label must be at most {MAX_LABEL_LENGTH} characters (file "
                          f"names hold it), got {len(label)}: {label[:12]}...")
    return label


def stem(subject: str, session: str, task: str, run: int | None = None) -> str:
    """The BIDS file-name stem ``sub-<s>_ses-<s>_task-<t>[_run-<n>]``."""
    out = f"sub-{subject}_ses-{session}_task-{task}"
    return out if run is None else f"{out}_run-{int(run)}"


def subject_dir(root: str | Path, subject: str) -> Path:
    """``<root>/sub-<subject>``."""
    return Path(root) / f"sub-{subject}"


def session_dir(root: str | Path, subject: str, session: str) -> Path:
    """``<root>/sub-<subject>/ses-<session>``."""
    return subject_dir(root, subject) / f"ses-{session}"


def beh_dir(root: str | Path, subject: str, session: str) -> Path:
    """``<root>/sub-<subject>/ses-<session>/beh``."""
    return session_dir(root, subject, session) / "beh"


def run_file(root: str | Path, subject: str, session: str, task: str, run: int,
             suffix: Literal["events", "beh"]) -> Path:
    """A run's ``_events.tsv`` or ``_beh.tsv``."""
    return beh_dir(root, subject, session) / f"{stem(subject, session, task, run)}_{suffix}.tsv"


def task_sidecar(root: str | Path, subject: str, session: str, task: str,
                 suffix: Literal["events", "beh"]) -> Path:
    """The sidecar ``..._task-<t>_<suffix>.json`` that applies to every run (inheritance)."""
    return beh_dir(root, subject, session) / f"{stem(subject, session, task)}_{suffix}.json"


def session_file(root: str | Path, subject: str, session: str, task: str,
                 suffix: Literal["protocol.toml", "trials.json", "journal.jsonl",
                                 "summary.json"]) -> Path:
    """impep's own files in the session folder (listed in ``.bidsignore``)."""
    return session_dir(root, subject, session) / f"{stem(subject, session, task)}_{suffix}"



#: Sampling step of the panned ILD handed to observers, s (the runner uses the same).
AUDIO_SAMPLE_STEP_S = 0.05


def panned_ild_db(audio_params: Mapping[str, Any], motion: str, duration_s: float,
                  times_s) -> Any:
    """ILD ``20 log10(g_l / g_r)`` (dB) of the tangent-law panning (eq. 3.1) at ``times_s``.

    Parameters
    ----------
    audio_params : mapping
        The protocol's ``[stimulus.audio.params]`` (fields of
        :class:`impep.stimuli.audio.PannedNoiseParams` other than ``motion`` and ``duration_s``).
    motion : str
        The trial's ``audio_motion`` (not ``"none"``).
    duration_s : float
        Stimulus duration, s.
    times_s : array_like
        Times from stimulus onset, s.
    """
    import numpy as np

    from impep.stimuli.audio import PannedNoiseParams

    params = PannedNoiseParams(**{**dict(audio_params), "motion": motion,
                                  "duration_s": duration_s})
    return params.ild_db(np.asarray(times_s, dtype=float))


def observer_trial(*, duration_s: float, report: str, orientation_deg: tuple | None,
                   visual_direction: str | None, visual_stimulus: str | None,
                   audio_motion: str | None, audio_params: Mapping[str, Any] | None
                   ) -> ObserverTrial:
    """The :class:`~impep.models.observers.ObserverTrial` of a trial's stimulus parameters.

    ``visual_direction`` ``"none"`` (or None) means no visual stimulus; ``audio_motion``
    ``"none"`` (or None) no sound. The ILD is sampled every :data:`AUDIO_SAMPLE_STEP_S`.

    Raises
    ------
    ConfigError
        When a sound is named but ``audio_params`` is missing, or a value is invalid.
    """
    import numpy as np

    visual = visual_direction not in (None, "none")
    times = ild = None
    if audio_motion not in (None, "none"):
        if audio_params is None:
            raise ConfigError(f"audio_motion {audio_motion!r} needs the protocol's audio "
                              "parameters ([stimulus.audio.params] of the session's protocol "
                              "copy)")
        times = np.arange(0.0, duration_s + AUDIO_SAMPLE_STEP_S / 2, AUDIO_SAMPLE_STEP_S)
        ild = panned_ild_db(audio_params, audio_motion, duration_s, times)
    return ObserverTrial(
        duration_s=float(duration_s), report=report,  # type: ignore[arg-type]
        orientation_deg=tuple(orientation_deg) if visual else None,
        visual_direction=visual_direction if visual else None,  # type: ignore[arg-type]
        stimulus_kind="plaid" if visual_stimulus == "plaid" else "aperture",
        audio_times_s=times, audio_ild_db=ild)


def observer_trial_from_row(row: Any, audio_params: Mapping[str, Any] | None = None
                            ) -> ObserverTrial:
    """The observer's view of a ``_beh.tsv`` row (see :func:`observer_trial`).

    The one constructor from written rows: :mod:`impep.analysis.load` calls it for every
    trial it hands to a fit, so that fits see exactly what the runner's observer saw
    (:meth:`impep.experiments.runner.TrialStimulus.observer_trial` calls
    :func:`observer_trial` with the same fields before the row is written).

    Parameters
    ----------
    row : mapping or object with attributes
        A typed row of :data:`BEH_COLUMNS` (a dict, a pandas record or a named tuple); missing
        values may be None, NaN or ``pandas.NA``.
    audio_params : mapping, optional
        ``[stimulus.audio.params]`` of the session's protocol copy (needed for trials with
        sound).

    Raises
    ------
    DataError
        When the row has sound but ``audio_params`` is missing.
    """
    get = row.get if hasattr(row, "get") else (lambda k, d=None: getattr(row, k, d))

    def present(value: Any) -> bool:
        if value is None or (isinstance(value, float) and math.isnan(value)):
            return False
        return type(value).__name__ != "NAType"  # pandas.NA, without importing pandas here

    direction = get("visual_direction")
    has_visual = (present(direction) and direction != "none"
                  and present(get("orientation_a_deg")) and present(get("orientation_b_deg")))
    orientation = ((float(get("orientation_a_deg")), float(get("orientation_b_deg")))
                   if has_visual else None)
    motion = get("audio_motion")
    has_audio = present(motion) and motion != "none"
    if has_audio and audio_params is None:
        raise DataError(f"trial {get('trial')} has sound ({motion}) but no protocol copy "
                        "with [stimulus.audio.params] was found to rebuild it")
    return observer_trial(duration_s=float(get("stimulus_duration")), report=str(get("report")),
                          orientation_deg=orientation,
                          visual_direction=str(direction) if has_visual else None,
                          visual_stimulus=get("visual_stimulus"),
                          audio_motion=str(motion) if has_audio else None,
                          audio_params=audio_params)


@dataclass(frozen=True, eq=False)
class SubjectData:
    """One subject's trials and response time lines for an observer fit.

    Built from a dataset by :func:`impep.analysis.load.observer_data` and fitted by
    :func:`impep.analysis.fit.fit_observer` (which re-exports it).

    Parameters
    ----------
    subject : str
        Participant label.
    trials : tuple of ObserverTrial
        What was shown.
    responses : tuple of tuple of (start_s, end_s, state)
        The recorded time line of each trial.
    """

    subject: str
    trials: tuple[ObserverTrial, ...]
    responses: tuple[tuple, ...]

    def __post_init__(self) -> None:
        if len(self.trials) != len(self.responses):
            raise DataError(f"subject {self.subject}: {len(self.trials)} trials but "
                            f"{len(self.responses)} response time lines")
        if not self.trials:
            raise DataError(f"subject {self.subject} has no trials to fit")


def protocol_audio_params(protocol: Mapping[str, Any] | None) -> Mapping[str, Any] | None:
    """``[stimulus.audio.params]`` of a session's protocol copy (a parsed TOML), or None."""
    return (((protocol or {}).get("stimulus") or {}).get("audio") or {}).get("params")


def parse_orientation(level: str) -> tuple[float, float]:
    """The two grating orientations of a level ``"a/b"``, deg.

    Raises
    ------
    ConfigError
        When the level is not two numbers in [-90, 90] separated by ``/``.

    Examples
    --------
    >>> parse_orientation("-45/+45"), parse_orientation("-23/+45")
    ((-45.0, 45.0), (-23.0, 45.0))
    """
    match = _ORIENTATION.match(str(level))
    if not match:
        raise ConfigError(f"orientation level must be 'a/b' with two angles in degrees "
                          f"(e.g. '-45/+45', '-23/+45'), got {level!r}")
    a, b = float(match.group(1)), float(match.group(2))
    for angle in (a, b):
        if not -90.0 <= angle <= 90.0:
            raise ConfigError(f"orientation angles must be in [-90, 90] deg, got {level!r}")
    return a, b


def format_orientation(a: float, b: float) -> str:
    """The level text of an orientation pair (``format_orientation(-45, 45) == "-45/+45"``)."""
    def one(x: float) -> str:
        text = f"{x:+.1f}".rstrip("0").rstrip(".")
        return "0" if text in ("+0", "-0") else text

    return f"{one(a)}/{one(b)}"


def _key(state: str, key_a: str, key_b: str) -> str | None:
    return {"A": key_a, "B": key_b, "both": f"{key_a}+{key_b}"}.get(state)


def trial_rows(protocol: Any, trial: Any, attempt: int, timeline: Any, backend: str,
               stimulus: Any) -> tuple[list[dict], dict]:
    """The ``_events.tsv`` rows and the ``_beh.tsv`` row of one finished trial attempt.

    The one place a trial's recorded values become rows of :data:`EVENTS_COLUMNS` and
    :data:`BEH_COLUMNS` (fixation, stimulus and one response row per interval of the time
    line; the per-trial percentages of sec. 3.2.2), so that the runner writes and
    :func:`impep.analysis.load.load_dataset` reads one layout.

    Parameters
    ----------
    protocol : impep.experiments.protocol.Protocol
        Its ``timing`` and ``response`` tables.
    trial : impep.experiments.trials.Trial
        The planned trial (number, run, block, onset, condition, factors, seed).
    attempt : int
        1 for the first attempt, 2 after an interrupted one, ...
    timeline : impep.experiments.responses.ResponseTimeline
        The recorded response intervals, their summary and the backend's measurements.
    backend : str
        The backend that presented it.
    stimulus : impep.experiments.trials.TrialStimulus
        What was shown (orientation pair, visual generator).

    Returns
    -------
    (list of dict, dict)
        The events rows and the beh row (dicts keyed by column name).
    """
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


def task_sidecars(protocol: Any, backend: str) -> tuple[dict, dict]:
    """The task-level JSON sidecars of ``_events.tsv`` and ``_beh.tsv`` (BIDS): column
    descriptions and levels, task name, description, instructions, and how it was presented.
    """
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


def response_intervals(events_rows: Iterable[Mapping[str, Any]], trial: int,
                       stimulus_onset: float, stimulus_duration: float,
                       tolerance: float = 5e-6) -> list[tuple[float, float, str]]:
    """A trial's response time line from its ``_events.tsv`` rows.

    Response rows of ``trial`` become ``(start_s, end_s, state)`` from stimulus onset, sorted,
    then :func:`snap_intervals` undoes the microsecond rounding of the TSV.
    """
    items = sorted((float(r["onset"]) - stimulus_onset,
                    float(r["onset"]) - stimulus_onset + float(r["duration"]), r["response"])
                   for r in events_rows
                   if r["trial_type"] == "response" and int(r["trial"]) == int(trial))
    return snap_intervals(items, stimulus_duration, tolerance)


def snap_intervals(items: Sequence[tuple[float, float, str]], stimulus_duration: float,
                   tolerance: float = 5e-6) -> list[tuple[float, float, str]]:
    """Undo the microsecond rounding of recorded interval times: the one rebuild of a time line.

    ``items`` are one trial's ``(start_s, end_s, state)`` in time order. A start closer than
    ``tolerance`` to the previous end is joined to it, a first start that close to 0 becomes
    0, and a last end that close to ``stimulus_duration`` becomes it; every reader of recorded
    intervals (the replay backend, the analysis tables, the fits) goes through here.

    Examples
    --------
    >>> snap_intervals([(0.000001, 10.000002, "A"), (10.000003, 29.999999, "B")], 30.0)
    [(0.0, 10.000002, 'A'), (10.000002, 30.0, 'B')]
    """
    out: list[tuple[float, float, str]] = []
    for start, end, state in items:
        if out and abs(start - out[-1][1]) < tolerance:
            start = out[-1][1]
        elif not out and abs(start) < tolerance:
            start = 0.0
        out.append((start, end, state))
    if out and abs(out[-1][1] - stimulus_duration) < tolerance:
        out[-1] = (out[-1][0], float(stimulus_duration), out[-1][2])
    return out
