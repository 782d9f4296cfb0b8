"""BIDS eye-tracking output of the free-viewing VR trials (thesis sec. 6.2.1, Figs 6.1-6.2).

"During the course of each presentation, outputs from the tracking systems are recorded in a
log file" (Fig. 6.2), so that "the Bayesian model for saccade generation ... is then fed
offline with the same stimuli as the subject". A free-viewing session writes, in BIDS 1.11
(the eye-tracking extension, BEP020) and in the session's ``beh`` folder, one *run* per room
presentation (run ``n`` is trial ``n``: each presentation is its own continuous recording,
from its fixation point to the key press):

``..._run-<n>_recording-eye1_physio.tsv.gz``
    One row per gaze sample, no header: ``timestamp`` (s on the run clock, 0 at the trial's
    fixation point), ``x_coordinate``
    and ``y_coordinate`` (screen pixels, origin top-left: ``gaze-on-screen``), ``pupil_size``
    (tracker units; n/a when the tracker has none). Invalid samples (blinks, track loss, the
    pointer off the screen) have n/a coordinates.
``..._run-<n>_recording-eye1_physioevents.tsv.gz``
    ``onset`` (the same clock, ``OnsetSource: timestamp``), ``duration``, ``trial_type``
    (``fixation``, ``trial``) and ``message`` (``trial 2 start scene office``, ``trial 2 end
    by key``, fixation position): the fixations of each trial, detected by
    :func:`impep.analysis.gaze.detect_fixations` (I-VT) when the trial ends, and the trial markers.
``..._run-<n>_recording-head_physio.tsv.gz``
    The head trajectory that drove the viewpoint (Fig. 6.1), one row per rendered frame:
    ``timestamp``, ``scene_time`` (s since the room appeared), ``trial``, ``head_pan``,
    ``head_tilt``, ``head_roll`` (rad, DESIGN sec. 3 frame), ``head_x``, ``head_y``,
    ``head_z`` (m, the room's world frame), ``gaze_azimuth``, ``gaze_elevation`` (rad,
    eye-in-head, from the gaze sample the frame used; n/a without a valid one).
``..._run-<n>_events.tsv`` and ``..._run-<n>_beh.tsv``
    The fixation period, the room presentation (``stim_file``: the scene file under
    ``/stimuli``) and the ending key press; the trial's summary row.

The task-level sidecars (``..._recording-eye1_physio.json`` and the others, without the run
entity: they apply to every run by inheritance) hold ``SamplingFrequency``, ``StartTime`` (0:
the run clock starts with the recording, at the fixation point), ``Columns``, ``PhysioType:
eyetrack``, ``RecordedEye``, ``SampleCoordinateSystem``, the column units, and the screen
geometry (``ScreenSize`` and ``ScreenDistance`` in metres, ``ScreenResolution``,
``ScreenRefreshRate``, ``ScreenOrigin``), also in the events sidecar's
``StimulusPresentation``. Each scene is saved once, as JSON, under
``<dataset>/stimuli/free-viewing-vr/``.

Crash safety follows :mod:`impep.experiments.data`: when a trial ends, its raw recording (the
gaze samples, head trajectory, fixations and times, exactly as recorded) is first kept in the
session folder as ``..._trial-<n>_attempt-<k>_rawrecording.npz`` (atomically, fsync'ed, and
named with its SHA-256 in a ``recorded`` journal record); then each of the trial's files is
written whole and atomically (a temporary file, fsync, rename, fsync of the folder), and only
then is the trial committed by a ``done`` journal record holding the files' sizes and SHA-256
digests, and the raw recording removed. :meth:`FreeViewingRecorder.recover` (``impep run ...
--resume``) deletes the files of a trial that was never committed, so its next attempt starts
clean, writes every kept recording whose trial was never committed (formatting or writing
failed, or the process died in between) byte for byte as the trial would have, and refuses,
deleting nothing, when a committed file was changed or when files are there that no
journalled attempt wrote (a lost journal).
(One run per trial also keeps every ``.tsv.gz`` a single gzip member: the official
validator's gzip reader refuses the multi-member files that appending per trial would make.)
"""

from __future__ import annotations

import gzip
import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from impep.analysis.schema import (
    VIEWING_BEH_COLUMNS,
    VIEWING_EVENTS_COLUMNS,
    Column,
    format_row,
    header,
    sidecar,
)
from impep.experiments.data import DatasetWriter, SessionRecorder, atomic_write_text
from impep.models.errors import DataError
from impep.models.files import atomic_write_bytes

__all__ = [
    "EVENTS_COLUMNS",
    "BEH_COLUMNS",
    "EYE_COLUMNS",
    "HEAD_COLUMNS",
    "PHYSIOEVENTS_COLUMNS",
    "ScreenInfo",
    "TrialRecord",
    "FreeViewingRecorder",
    "gzip_rows",
    "detect_trial_fixations",
    "format_trial",
    "raw_recording_bytes",
    "load_raw_recording",
]

#: The free-viewing ``_events.tsv`` and ``_beh.tsv`` columns (owned by
#: :mod:`impep.analysis.schema`, which also reads them back).
EVENTS_COLUMNS: tuple[Column, ...] = VIEWING_EVENTS_COLUMNS
BEH_COLUMNS: tuple[Column, ...] = VIEWING_BEH_COLUMNS

EYE_COLUMNS: tuple[Column, ...] = (
    Column("timestamp", "float", "Sample time on the run clock (0 = the trial's fixation "
           "point).", unit="s", nullable=False),
    Column("x_coordinate", "float", "Gaze position on the screen, pixels from the left edge "
           "(n/a: invalid sample).", unit="pixel"),
    Column("y_coordinate", "float", "Gaze position on the screen, pixels from the top edge "
           "(n/a: invalid sample).", unit="pixel"),
    Column("pupil_size", "float", "Pupil diameter in the tracker's units (n/a when the tracker "
           "gives none, as the mouse does).", unit="arbitrary"),
)

PHYSIOEVENTS_COLUMNS: tuple[Column, ...] = (
    Column("onset", "float", "Event time on the eye-tracking timestamps' clock.", unit="s",
           nullable=False),
    Column("duration", "float", "Event length.", unit="s"),
    Column("trial_type", "str", "Kind of event.", levels={
        "fixation": "a fixation (I-VT; message: mean position and dispersion)",
        "trial": "a trial marker (message: start or end, scene, what ended it)",
    }),
    Column("message", "str", "Details of the event."),
)

HEAD_COLUMNS: tuple[Column, ...] = (
    Column("timestamp", "float", "Time of the frame's flip on the run clock.", unit="s",
           nullable=False),
    Column("scene_time", "float", "Time in the scene (since the room appeared).", unit="s"),
    Column("trial", "int", "Trial number."),
    Column("head_pan", "float", "Head pan, positive to the left (stimuli.vr.pose).", unit="rad"),
    Column("head_tilt", "float", "Head tilt, positive up.", unit="rad"),
    Column("head_roll", "float", "Head roll about the line of sight.", unit="rad"),
    Column("head_x", "float", "Cyclopean point, room X (to the left).", unit="m"),
    Column("head_y", "float", "Cyclopean point, room Y (up).", unit="m"),
    Column("head_z", "float", "Cyclopean point, room Z (forward).", unit="m"),
    Column("gaze_azimuth", "float", "Eye-in-head gaze azimuth the frame used (positive left).",
           unit="rad"),
    Column("gaze_elevation", "float", "Eye-in-head gaze elevation (positive up).", unit="rad"),
)


@dataclass(frozen=True)
class ScreenInfo:
    """The screen the gaze is measured on (BIDS ``ScreenSize``, ``ScreenResolution``, ...).

    Attributes
    ----------
    width_m, height_m : float
        Visible size, m.
    width_px, height_px : int
        Resolution.
    distance_m : float
        Eye to screen centre, m.
    refresh_hz : float
        Refresh rate.
    """

    width_m: float
    height_m: float
    width_px: int
    height_px: int
    distance_m: float
    refresh_hz: float

    @classmethod
    def from_display(cls, display) -> ScreenInfo:
        """From a :class:`impep.stimuli.display.Display`."""
        return cls(display.width_cm / 100.0, display.height_cm / 100.0, display.width_px,
                   display.height_px, display.distance_cm / 100.0, display.refresh_hz)

    def bids(self) -> dict[str, Any]:
        """The BIDS screen fields."""
        return {"ScreenSize": [self.width_m, self.height_m],
                "ScreenResolution": [self.width_px, self.height_px],
                "ScreenDistance": self.distance_m, "ScreenRefreshRate": self.refresh_hz,
                "ScreenOrigin": ["top", "left"]}

    @property
    def pixels_per_degree(self) -> float:
        """Pixels per degree at the screen centre."""
        return self.width_px / self.width_m * self.distance_m * math.tan(math.radians(1.0))


@dataclass
class TrialRecord:
    """Everything one finished free-viewing trial writes (times on the run clock, s).

    Attributes
    ----------
    trial, attempt, run : int
    scene : str
    stim_file : str
        Relative to the stimuli folder.
    fixation_onset, scene_onset, scene_end : float
    ended_by : str
        ``key`` or ``time-limit``.
    key : str or None
    gaze : ndarray, shape (n, 4)
        ``timestamp, x, y, pupil`` (NaN: invalid).
    head : ndarray, shape (m, 11)
        The :data:`HEAD_COLUMNS` values per frame.
    fixations : sequence of dict
        ``onset``, ``duration``, ``x``, ``y``, ``dispersion_deg``.
    frame_stats : mapping
        ``frames``, ``frame_interval_mean``, ``frame_interval_sd``, ``dropped_frames``.
    task_text : str
    seed : int
    """

    trial: int
    attempt: int
    run: int
    scene: str
    stim_file: str
    fixation_onset: float
    scene_onset: float
    scene_end: float
    ended_by: str
    key: str | None
    gaze: np.ndarray
    head: np.ndarray
    fixations: Sequence[Mapping[str, float]]
    frame_stats: Mapping[str, Any]
    task_text: str
    seed: int


def gzip_rows(columns: Sequence[Column], rows: Sequence[Mapping[str, Any]]) -> bytes:
    """One gzip member of header-less TSV rows (BIDS physio files have no header line)."""
    text = "".join(format_row(columns, row) for row in rows)
    return gzip.compress(text.encode("utf-8"), compresslevel=6, mtime=0)


def detect_trial_fixations(gaze: np.ndarray, pixels_per_degree: float) -> list[dict[str, float]]:
    """Fixations of a trial's samples (``timestamp, x, y, ...`` rows, NaN when invalid) by
    :func:`impep.analysis.gaze.detect_fixations` (I-VT, 30 deg/s, its defaults)."""
    from impep.analysis.gaze import detect_fixations

    gaze = np.asarray(gaze, dtype=float)
    if gaze.shape[0] < 3:
        return []
    t = gaze[:, 0]
    keep = np.concatenate([[True], np.diff(t) > 0])  # strictly increasing for the detector
    table = detect_fixations(t[keep], gaze[keep, 1], gaze[keep, 2],
                             pixels_per_degree=pixels_per_degree)
    return [{"onset": float(r.onset), "duration": float(r.duration), "x": float(r.x),
             "y": float(r.y), "dispersion_deg": float(r.dispersion_deg)}
            for r in table.itertuples()]


def _atomic_write_bytes(path: Path, data: bytes) -> int:
    """Replace ``path`` by ``data`` atomically and durably; return its size, B."""
    atomic_write_bytes(path, data, overwrite=True)
    return len(data)


class FreeViewingRecorder:
    """Writes a free-viewing session (module docstring), trial by trial, crash-safely.

    Wraps the :class:`impep.experiments.data.SessionRecorder` of the session (plan, protocol copy,
    journal, lock) and adds the eye-tracking, head and scene files.

    Parameters
    ----------
    dataset : DatasetWriter
    participant, session, task : str
    """

    def __init__(self, dataset: DatasetWriter, participant: str, session: str, task: str):
        self.dataset = dataset
        self.session = SessionRecorder(dataset, participant, session, task)
        self.stem = f"sub-{participant}_ses-{session}_task-{task}"
        self.beh_folder = self.session.beh_folder

    # -- paths -------------------------------------------------------------------------------

    def run_file(self, run: int, suffix: str) -> Path:
        """``<stem>_run-<n>_<suffix>`` in the beh folder (``events.tsv``,
        ``recording-eye1_physio.tsv.gz`` ...)."""
        return self.beh_folder / f"{self.stem}_run-{int(run)}_{suffix}"

    def task_file(self, suffix: str) -> Path:
        """A task-level sidecar (applies to every run)."""
        return self.beh_folder / f"{self.stem}_{suffix}"

    def _files(self, run: int) -> dict[str, Path]:
        return {"events": self.run_file(run, "events.tsv"),
                "beh": self.run_file(run, "beh.tsv"),
                "eye": self.run_file(run, "recording-eye1_physio.tsv.gz"),
                "eyeevents": self.run_file(run, "recording-eye1_physioevents.tsv.gz"),
                "head": self.run_file(run, "recording-head_physio.tsv.gz")}

    # -- the session ---------------------------------------------------------------------------

    def write_sidecars(self, *, screen: ScreenInfo, tracker: Mapping[str, Any],
                       render_rate_hz: float, task: Mapping[str, Any]) -> None:
        """Write the task-level sidecars (atomically; again at every start: same content)."""
        self.beh_folder.mkdir(parents=True, exist_ok=True)
        presentation = {"OperatingSystem": task.get("OperatingSystem", ""),
                        "SoftwareName": "impep", "SoftwareVersion": task.get("version", ""),
                        "Code": "impep.experiments.presentation.vr_trials (window backend)",
                        **screen.bids(), "HeadStabilization": task.get("head_stabilization",
                                                                       "none")}
        common = {"TaskName": task["task"], "TaskDescription": task.get("title", ""),
                  "Instructions": task.get("instructions", "")}
        eye = sidecar(EYE_COLUMNS, extra={
            "TaskName": task["task"], "SamplingFrequency": float(tracker["rate_hz"]),
            "StartTime": 0.0,
            "Columns": [c.name for c in EYE_COLUMNS], "PhysioType": "eyetrack",
            "RecordedEye": tracker.get("recorded_eye", "cyclopean"),
            "SampleCoordinateSystem": "gaze-on-screen", "SampleCoordinateUnits": "pixel",
            "EnvironmentCoordinates": "top-left", "Manufacturer": tracker.get("manufacturer",
                                                                             "impep"),
            "ManufacturersModelName": tracker.get("model", ""),
            "EyeTrackingMethod": tracker.get("method", ""),
            **screen.bids()})
        eye["pupil_size"]["Description"] = EYE_COLUMNS[3].description
        events = sidecar(PHYSIOEVENTS_COLUMNS, extra={
            "TaskName": task["task"], "Columns": [c.name for c in PHYSIOEVENTS_COLUMNS],
            "OnsetSource": "timestamp",
            "Description": "Fixations (I-VT, analysis.gaze.detect_fixations) and trial "
                           "markers of the gaze recording."})
        head = sidecar(HEAD_COLUMNS, extra={
            "TaskName": task["task"], "SamplingFrequency": float(render_rate_hz), "StartTime": 0.0,
            "Columns": [c.name for c in HEAD_COLUMNS], "PhysioType": "generic",
            "Description": "The virtual head pose that set the viewpoint of every rendered "
                           "frame (thesis Fig. 6.1), with the eye-in-head gaze it used; "
                           "frames are irregular, see the timestamp column."})
        for suffix, content in (
                ("recording-eye1_physio.json", eye),
                ("recording-eye1_physioevents.json", events),
                ("recording-head_physio.json", head),
                ("events.json", sidecar(EVENTS_COLUMNS, extra={
                    **common, "StimulusPresentation": presentation})),
                ("beh.json", sidecar(BEH_COLUMNS, extra=common))):
            atomic_write_text(self.task_file(suffix), json.dumps(content, indent=2) + "\n")

    def save_scene(self, name: str, scene_json: Mapping[str, Any]) -> str:
        """Save a scene under ``stimuli/free-viewing-vr/`` (once per content); return its path
        relative to the stimuli folder."""
        text = json.dumps(scene_json, indent=1, sort_keys=True) + "\n"
        digest = hashlib.sha256(text.encode()).hexdigest()[:10]
        relative = f"free-viewing-vr/{name}-{digest}.json"
        path = self.dataset.root / "stimuli" / relative
        if not path.exists():
            atomic_write_text(path, text)
        return relative

    def raw_recording_path(self, trial: int, attempt: int) -> Path:
        """The raw recording of an attempt, kept until its formatted files are committed:
        ``<session folder>/<stem>_trial-<n>_attempt-<k>_rawrecording.npz`` (in
        ``.bidsignore``)."""
        return self.session.folder / (f"{self.stem}_trial-{int(trial)}_attempt-{int(attempt)}"
                                      "_rawrecording.npz")

    def recover(self):
        """Repair what an interrupted trial left, finish writing kept recordings, and return
        the session's state.

        The ``.tsv`` files go through :meth:`SessionRecorder.recover`; the ``.tsv.gz`` files of
        a trial that was never committed are deleted here -- only when an attempt of their run
        started after the last commit (so impep wrote them), and after journalling their
        names. Then every raw recording that the journal names (a ``recorded`` record) and
        whose trial was never committed -- the formatting or writing failed, or the process
        died after the trial ended -- is written and committed as that attempt (its ``done``
        record says ``from``) and removed. Every check runs before anything is changed.

        Raises
        ------
        DataError
            When a committed file has another size or content than the journal says, a
            ``.tsv.gz`` file no attempt wrote is there (a missing journal included), or a raw
            recording the journal names is missing or changed: nothing is deleted then.
        """
        from impep.experiments.data import read_journal, run_number, sha256_prefix

        state = self.session.read_state()
        stray = []
        for path in self.session.run_files("*.tsv.gz"):
            name = self.session.relative(path)
            if name not in state.sizes:
                if not state.begun or not state.written_by_pending_attempt(run_number(path)):
                    raise DataError(
                        "no committed trial of this session wrote this file, and no unfinished "
                        "attempt of its run was journalled: impep did not write it (or the "
                        "session journal is missing or incomplete) and leaves it alone. Move "
                        "it out of the session folder, or restore the journal from a backup",
                        path=str(path))
                stray.append((path, name))
            elif path.stat().st_size != state.sizes[name]:
                raise DataError(f"file is {path.stat().st_size} bytes but the journal committed "
                                f"{state.sizes[name]}: data were changed outside impep",
                                path=str(path))
            elif (name in state.sha256
                  and sha256_prefix(path, state.sizes[name]) != state.sha256[name]):
                raise DataError("the file's content is not what impep committed: data were "
                                "changed outside impep; restore it from a backup",
                                path=str(path))
        kept = self._kept_recordings(read_journal(self.session.journal_path)[0], state)
        state = self.session.recover()
        for path, name in stray:
            self.session.note({"event": "recovered", "file": name,
                               "reason": "written by a trial that was never committed"})
            path.unlink()
        for path, pending in kept:
            if pending:
                record = load_raw_recording(path)
                sizes, digests = self._write_run(record, origin=self.session.relative(path))
                state.done[record.trial] = record.attempt
                state.sizes.update(sizes)
                state.sha256.update(digests)
            path.unlink()  # committed: its trial's files hold what it recorded
        return state

    def _kept_recordings(self, records, state) -> list[tuple[Path, bool]]:
        """The journalled raw recordings still on disk, each with whether its trial still has
        to be written (checked: the file has its journalled digest)."""
        kept: list[tuple[Path, bool]] = []
        for record in records:
            if record.get("event") != "recorded":
                continue
            path = self.dataset.root / str(record["file"])
            pending = state.done.get(int(record["trial"])) is None
            if not path.exists():
                if pending:
                    raise DataError(
                        f"the journal says trial {record['trial']} (attempt "
                        f"{record['attempt']}) was recorded and kept in this file, but it is "
                        "missing and the trial was never written: it was removed outside "
                        "impep; impep changes nothing. Restore it from a backup, then resume",
                        path=str(path))
                continue
            if pending and hashlib.sha256(path.read_bytes()).hexdigest() != record["sha256"]:
                raise DataError("this raw recording is not what impep kept (changed outside "
                                "impep); impep changes nothing. Restore it from a backup, "
                                "then resume", path=str(path))
            kept.append((path, pending))
        return kept

    def write_trial(self, record: TrialRecord) -> None:
        """Keep the raw recording, write the trial's run (every file atomically), commit it in
        the journal, then remove the raw recording.

        The raw recording (:func:`raw_recording_bytes`) is written atomically and fsync'ed
        and named in the journal (a ``recorded`` record with its SHA-256) before anything is
        formatted, so a failure while formatting or writing loses nothing: :meth:`recover`
        (``impep run ... --resume``) writes it.

        Raises
        ------
        DataError
            When formatting or writing the run failed; the message names the kept recording.
        """
        raw = self.raw_recording_path(record.trial, record.attempt)
        data = raw_recording_bytes(record)
        atomic_write_bytes(raw, data)
        self.session.note({"event": "recorded", "trial": record.trial,
                           "attempt": record.attempt, "run": record.run,
                           "file": self.session.relative(raw), "size": len(data),
                           "sha256": hashlib.sha256(data).hexdigest()})
        try:
            self._write_run(record)
        except Exception as exc:
            raise DataError(f"writing trial {record.trial} failed ({type(exc).__name__}: "
                            f"{exc}); what it recorded is kept in {raw.name}, and "
                            "`impep run ... --resume` writes it", path=str(raw)) from exc
        raw.unlink()

    def _write_run(self, record: TrialRecord, origin: str | None = None
                   ) -> tuple[dict[str, int], dict[str, str]]:
        """Format and write the trial's run files atomically, then journal its ``done``
        record (``from``: the raw recording it was written from, on recovery)."""
        files = self._files(record.run)
        payloads = format_trial(record)
        self.beh_folder.mkdir(parents=True, exist_ok=True)
        sizes, digests = {}, {}
        for key, data in payloads.items():
            name = self.session.relative(files[key])
            sizes[name] = _atomic_write_bytes(files[key], data)
            digests[name] = hashlib.sha256(data).hexdigest()
        done = {"event": "done", "trial": record.trial, "attempt": record.attempt,
                "run": record.run, "sizes": sizes, "sha256": digests}
        if origin is not None:
            done["from"] = origin
        self.session.note(done)
        return sizes, digests


def format_trial(record: TrialRecord) -> dict[str, bytes]:
    """The content of each run file of a finished trial (keys of the recorder's run files:
    ``events``, ``beh`` with their header lines, ``eye``, ``eyeevents``, ``head`` gzip'ed).

    Raises
    ------
    ConfigError
        When a value does not fit its column (:func:`impep.analysis.schema.format_row`).
    """
    events_rows = [
        {"onset": record.fixation_onset, "duration": record.scene_onset
         - record.fixation_onset, "trial_type": "fixation", "trial": record.trial},
        {"onset": record.scene_onset, "duration": record.scene_end - record.scene_onset,
         "trial_type": "scene", "trial": record.trial, "scene": record.scene,
         "stim_file": record.stim_file},
    ]
    if record.key is not None:
        events_rows.append({"onset": record.scene_end, "duration": 0.0,
                            "trial_type": "response", "trial": record.trial,
                            "key": record.key})
    gaze = np.asarray(record.gaze, dtype=float).reshape(-1, 4)
    inside = (gaze[:, 0] >= record.scene_onset) & (gaze[:, 0] <= record.scene_end)
    valid = np.isfinite(gaze[inside, 1]) & np.isfinite(gaze[inside, 2])
    beh = {"trial": record.trial, "run": record.run, "attempt": record.attempt,
           "scene": record.scene, "stim_file": record.stim_file,
           "scene_onset": record.scene_onset,
           "scene_duration": record.scene_end - record.scene_onset,
           "ended_by": record.ended_by, "gaze_samples": int(inside.sum()),
           "gaze_valid_fraction": float(valid.mean()) if valid.size else None,
           "fixations": len(record.fixations), "task_text": record.task_text,
           "trial_seed": record.seed, **dict(record.frame_stats)}
    eye_rows = [{"timestamp": t, "x_coordinate": x, "y_coordinate": y, "pupil_size": p}
                for t, x, y, p in gaze]
    marks = [{"onset": record.scene_onset, "duration": record.scene_end
              - record.scene_onset, "trial_type": "trial",
              "message": f"trial {record.trial} start scene {record.scene}"}]
    marks += [{"onset": f["onset"], "duration": f["duration"], "trial_type": "fixation",
               "message": f"x={f['x']:.1f} y={f['y']:.1f} dispersion_deg="
                          f"{f['dispersion_deg']:.2f}"} for f in record.fixations]
    marks.append({"onset": record.scene_end, "duration": 0.0, "trial_type": "trial",
                  "message": f"trial {record.trial} end by {record.ended_by}"})
    marks.sort(key=lambda m: m["onset"])
    head_rows = [dict(zip([c.name for c in HEAD_COLUMNS], row, strict=True))
                 for row in np.asarray(record.head, dtype=float).reshape(-1, 11)]
    for row in head_rows:
        row["trial"] = int(row["trial"])
    payloads = {
        "events": (EVENTS_COLUMNS, "".join(format_row(EVENTS_COLUMNS, r)
                                           for r in events_rows).encode()),
        "beh": (BEH_COLUMNS, format_row(BEH_COLUMNS, beh).encode()),
        "eye": (None, gzip_rows(EYE_COLUMNS, eye_rows)),
        "eyeevents": (None, gzip_rows(PHYSIOEVENTS_COLUMNS, marks)),
        "head": (None, gzip_rows(HEAD_COLUMNS, head_rows)),
    }
    out = {}
    for key, (columns, data) in payloads.items():
        out[key] = data if columns is None else header(columns).encode() + data
    return out


def raw_recording_bytes(record: TrialRecord) -> bytes:
    """A trial's recording as an ``.npz`` archive: ``gaze`` and ``head`` (float64, exactly as
    recorded) and ``meta`` (every other field, JSON; floats written exactly).

    :func:`load_raw_recording` gives back an equal :class:`TrialRecord`, so the files written
    from it are byte for byte those the trial would have written.
    """
    import io

    meta = {name: getattr(record, name) for name in (
        "trial", "attempt", "run", "scene", "stim_file", "fixation_onset", "scene_onset",
        "scene_end", "ended_by", "key", "task_text", "seed")}
    meta["fixations"] = [dict(f) for f in record.fixations]
    meta["frame_stats"] = dict(record.frame_stats)
    buffer = io.BytesIO()
    np.savez(buffer, gaze=np.asarray(record.gaze, dtype=float),
             head=np.asarray(record.head, dtype=float),
             meta=np.array(json.dumps(meta, default=_plain)))
    return buffer.getvalue()


def load_raw_recording(path: str | Path) -> TrialRecord:
    """The :class:`TrialRecord` kept in ``path`` by :func:`raw_recording_bytes`.

    Raises
    ------
    DataError
        When the file is not such an archive.
    """
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as archive:
            gaze, head = archive["gaze"], archive["head"]
            meta = json.loads(str(archive["meta"]))
        return TrialRecord(gaze=gaze, head=head, **meta)
    except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile) as exc:
        raise DataError(f"not a raw trial recording ({type(exc).__name__}: {exc})",
                        path=str(path)) from None


def _plain(value: Any) -> Any:
    """JSON form of the NumPy scalars a recording holds."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")
