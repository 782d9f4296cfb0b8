"""The one form every eye-tracker log is read into (issue 19): samples per eye, the tracker's
own events and what the file says about the tracker and the screen.

:mod:`impep.analysis.eyetrackers` and :mod:`impep.analysis.eyelink_asc` read vendors' exports
into a :class:`TrackerLog`; :mod:`impep.experiments.eyetracking_import` writes it as BIDS.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["FORMATS", "EVENT_TYPES", "EyeSamples", "TrackerEvent", "TrackerLog"]

#: The ``--format`` values of ``impep import eyetracking``.
FORMATS = ("eyelink-edf", "eyelink-asc", "tobii-tsv", "pupil-csv")

#: ``trial_type`` of the physioevents rows, and what each is.
EVENT_TYPES: Mapping[str, str] = {
    "fixation": "a fixation detected by the tracker's own software (x_coordinate, "
                "y_coordinate: its mean position when the tracker gives one)",
    "saccade": "a saccade detected by the tracker's own software (message: start and end "
               "positions, amplitude, peak velocity as the tracker gives them)",
    "blink": "a blink detected by the tracker's own software",
    "message": "a message in the tracker's log (message: its text)",
    "input": "a change of the tracker's digital input port (message: the port value)",
    "button": "a button-box event recorded by the tracker (message: button and state)",
    "eyes-not-found": "an interval the tracker's classifier labelled 'EyesNotFound' (Tobii)",
    "unclassified": "an interval the tracker's classifier left 'Unclassified' (Tobii)",
}


@dataclass(eq=False)
class EyeSamples:
    """The samples of one eye (or of the tracker's combined gaze), in file order.

    Attributes
    ----------
    eye : {"left", "right", "cyclopean"}
        BIDS ``RecordedEye`` of this recording.
    timestamp : ndarray
        Tracker timestamps in :attr:`TrackerLog.timestamp_unit` (int64 for integer clocks,
        float64 otherwise), strictly increasing.
    x, y : ndarray of float
        Gaze position in the log's coordinate system (NaN: invalid sample).
    pupil : ndarray of float or None
        Pupil size in the tracker's units (NaN where the file has none).
    extra : dict of str to ndarray
        Further per-sample columns the file has (``x_velocity``, ``confidence``, ...).
    """

    eye: str
    timestamp: np.ndarray
    x: np.ndarray
    y: np.ndarray
    pupil: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def n_samples(self) -> int:
        """Number of samples."""
        return int(len(self.timestamp))

    @property
    def n_invalid(self) -> int:
        """Samples without a gaze position."""
        return int(np.sum(~(np.isfinite(self.x) & np.isfinite(self.y))))


@dataclass(frozen=True)
class TrackerEvent:
    """One physioevents row, on the samples' clock.

    Attributes
    ----------
    onset : int or float
        Start, in the log's timestamp unit.
    duration : int or float or None
        Length in the same unit (None: a point event).
    trial_type : str
        One of :data:`EVENT_TYPES`.
    eye : str or None
        The eye it belongs to (None: every recording, as messages).
    message : str or None
    x, y : float or None
        Mean gaze position of a fixation.
    """

    onset: int | float
    duration: int | float | None
    trial_type: str
    eye: str | None = None
    message: str | None = None
    x: float | None = None
    y: float | None = None


@dataclass(eq=False)
class TrackerLog:
    """A tracker's log as read from its export (see the module docstring).

    Attributes
    ----------
    path : Path
        The file (or the export folder).
    fmt : str
        One of :data:`FORMATS`.
    timestamp_unit : {"s", "ms", "us", "ns"}
    sampling_frequency_hz : float
    recordings : list of EyeSamples
        One per eye (left before right), or a single combined one.
    events : list of TrackerEvent
        In file order.
    manufacturer, model, software_versions : str
        BIDS ``Manufacturer``, ``ManufacturersModelName``, ``SoftwareVersions``.
    serial_number : str or None
    screen_resolution : tuple of int or None
        ``(width, height)`` pixels, when the file gives it.
    screen_resolution_source : str or None
        Where (``"rec.asc line 12 (DISPLAY_COORDS)"``), for messages.
    coordinate_system, coordinate_units, environment_coordinates : str
        BIDS ``SampleCoordinateSystem``, ``SampleCoordinateUnits``,
        ``EnvironmentCoordinates``.
    needs_screen : bool
        Whether the samples are on a screen (so its size and distance are required).
    pupil_description : str
    method : str
        BIDS ``EyeTrackingMethod``.
    unknown_lines : dict of str to int
        Lines the parser does not know, counted by their first word.
    unknown_first_line : dict of str to int
        The first line number of each.
    extra_columns : dict of str to tuple
        ``name -> (description, unit)`` of the :attr:`EyeSamples.extra` columns.
    notes : dict
        What else the file said (blocks, prescalers, filters, the rate's source, ...).
    """

    path: Path
    fmt: str
    timestamp_unit: str
    sampling_frequency_hz: float
    recordings: list[EyeSamples]
    events: list[TrackerEvent]
    manufacturer: str
    model: str = ""
    software_versions: str = ""
    serial_number: str | None = None
    screen_resolution: tuple[int, int] | None = None
    screen_resolution_source: str | None = None
    coordinate_system: str = "gaze-on-screen"
    coordinate_units: str = "pixel"
    environment_coordinates: str = "top-left"
    needs_screen: bool = True
    pupil_description: str = "Pupil size in the tracker's units."
    pupil_unit: str = "arbitrary"
    method: str = ""
    unknown_lines: dict[str, int] = field(default_factory=dict)
    unknown_first_line: dict[str, int] = field(default_factory=dict)
    extra_columns: dict[str, tuple[str, str | None]] = field(default_factory=dict)
    notes: dict[str, Any] = field(default_factory=dict)

    def event_counts(self) -> dict[str, int]:
        """Number of events of each ``trial_type`` (messages counted once, not per eye)."""
        counts: dict[str, int] = {}
        for event in self.events:
            counts[event.trial_type] = counts.get(event.trial_type, 0) + 1
        return counts
