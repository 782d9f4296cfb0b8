"""Held-key responses on the presentation clock: key down/up, key repeat and focus loss.

The ch. 3 experiments record a *continuous* report: Q held while answer A holds, P while
answer B holds, nothing when unsure (thesis sec. 3.2.2, Fig. 3.3). Both presentation backends
turn what the keyboard did into :class:`impep.hardware.interfaces.KeyEvent` objects on the same
clock as their frame timestamps and build the trial's
:class:`~impep.experiments.responses.ResponseTimeline` from them here, so the window and the browser
backends (and their tests) share one definition of the time line:

* **key repeat** -- the operating system's auto-repeat sends further key-downs while a key is
  held (X11 with detectable auto-repeat, a browser's ``event.repeat``). They are kept in the
  event log, counted (``key_repeats`` in the trial row) and change nothing: a key is down from
  its first key-down to its key-up;
* **focus loss** -- while the window (or page) does not have the keyboard focus its key-ups are
  never delivered, so a key held when the focus goes would stay "down" for ever. The recorder
  releases every held key at the moment the focus is lost (logged as a synthetic key-up and
  counted in ``focus_losses``); keys pressed while unfocused are not seen. A key still held
  when the focus comes back starts again at its next key-down (auto-repeat sends one within
  the repeat delay, typically 0.5 s);
* **both keys** -- held together they give the ``"both"`` state of the time line, recorded as
  such;
* **keys held across trials** -- a key held when a trial starts counts from the stimulus onset
  (the recorder carries the held state from one trial to the next).

Examples
--------
>>> recorder = KeyRecorder(("q", "p"))
>>> _ = recorder.key(1.0, "q", True); _ = recorder.key(1.5, "q", True)  # 2nd: auto-repeat
>>> recorder.focus(2.0, False)                                         # q released here
>>> recorder.focus(2.4, True)
>>> _ = recorder.key(2.5, "p", True); _ = recorder.key(3.0, "p", True)
>>> _ = recorder.key(4.0, "p", False)
>>> timeline, meta = recorder.timeline(onset=0.5, duration_s=4.0, key_a="q", key_b="p")
>>> [(round(i.start_s, 2), round(i.end_s, 2), i.state) for i in timeline.intervals]
[(0.0, 0.5, 'none'), (0.5, 1.5, 'A'), (1.5, 2.0, 'none'), (2.0, 3.5, 'B'), (3.5, 4.0, 'none')]
>>> meta["key_repeats"], meta["focus_losses"]
(2, 1)
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from impep.experiments.responses import ResponseTimeline
from impep.hardware.interfaces import KeyEvent
from impep.models.errors import ConfigError

__all__ = ["FocusChange", "KeyRecorder", "normalise_key_name"]

_ALIASES = {" ": "space", "spacebar": "space", "esc": "escape", "return": "enter",
            "arrowleft": "left", "arrowright": "right", "arrowup": "up", "arrowdown": "down",
            "shiftleft": "lshift", "shiftright": "rshift", "controlleft": "lctrl",
            "controlright": "rctrl", "lcontrol": "lctrl", "rcontrol": "rctrl"}


def normalise_key_name(name: str) -> str:
    """A key name as the protocols write it: lower case, ``space``, ``escape``, ``left`` ...

    Accepts the names of pyglet (``Q``, ``SPACE``, ``LSHIFT``), of the browser's
    ``KeyboardEvent.code`` (``KeyQ``, ``Space``, ``ArrowLeft``, ``ShiftLeft``) and of X11.

    Examples
    --------
    >>> [normalise_key_name(k) for k in ("Q", "KeyP", "Space", "ArrowLeft", "ESCAPE", "Digit1")]
    ['q', 'p', 'space', 'left', 'escape', '1']
    """
    text = str(name)
    text = text.strip() or text  # " " (a browser's event.key for the space bar) stays " "
    lower = text.lower()
    if len(text) == 4 and lower.startswith("key") and text[3].isalpha():
        return lower[3]
    if lower.startswith("digit") and len(lower) == 6:
        return lower[5]
    if lower.startswith("_") and len(lower) == 2 and lower[1].isdigit():  # pyglet's _1
        return lower[1]
    return _ALIASES.get(lower, lower)


@dataclass(frozen=True)
class FocusChange:
    """The window (or page) lost or regained the keyboard focus at ``t`` (s)."""

    t: float
    focused: bool


class KeyRecorder:
    """Collects key events and focus changes on one clock, across trials.

    Parameters
    ----------
    keys : iterable of str
        The keys whose held state matters (the protocol's ``key_a``, ``key_b``); other keys
        are logged but never "held".

    Attributes
    ----------
    events : list of KeyEvent
        Every key event of the current trial, synthetic releases at focus loss included.
    focus_changes : list of FocusChange
        Focus changes of the current trial.
    """

    def __init__(self, keys: Iterable[str]):
        self.keys = tuple(normalise_key_name(k) for k in keys)
        if len(set(self.keys)) != len(self.keys) or not self.keys:
            raise ConfigError(f"response keys must be distinct and not empty, got {self.keys}")
        self.held: dict[str, bool] = {k: False for k in self.keys}
        self.events: list[KeyEvent] = []
        self.focus_changes: list[FocusChange] = []
        self._last_t = -math.inf

    def key(self, t: float, key: str, down: bool) -> KeyEvent:
        """Record a key going down (``down=True``) or up at ``t``; returns the event.

        Events are kept in time order: one stamped before the previous (a clock of coarser
        resolution) is moved to the previous time.
        """
        t = max(float(t), self._last_t)
        self._last_t = t
        event = KeyEvent(t, normalise_key_name(key), bool(down))
        self.events.append(event)
        if event.key in self.held:
            self.held[event.key] = event.down
        return event

    def focus(self, t: float, focused: bool) -> None:
        """Record a focus change; on a loss every held response key is released at ``t``."""
        t = max(float(t), self._last_t)
        self.focus_changes.append(FocusChange(t, bool(focused)))
        if not focused:
            for key, down in self.held.items():
                if down:
                    self.key(t, key, False)

    def begin_trial(self, t: float) -> None:
        """Start a new trial's log at ``t``: keys still held get a key-down at ``t``."""
        self.events, self.focus_changes = [], []
        self._last_t = -math.inf
        for key, down in list(self.held.items()):
            if down:
                self.key(t, key, True)

    def timeline(self, *, onset: float, duration_s: float, key_a: str, key_b: str,
                 meta: dict[str, Any] | None = None) -> tuple[ResponseTimeline, dict[str, Any]]:
        """The trial's response time line (s from ``onset``) and its key measures.

        Returns
        -------
        timeline : ResponseTimeline
            With ``key_repeats``, ``unmatched_releases`` and ``focus_losses`` in its meta.
        meta : dict
            The same meta (for the trial row).
        """
        info = dict(meta or {})
        info["focus_losses"] = sum(not f.focused for f in self.focus_changes)
        timeline = ResponseTimeline.from_key_events(self.events, duration_s, key_a=key_a,
                                                    key_b=key_b, onset_s=onset, meta=info)
        return timeline, dict(timeline.meta)

    def log(self, onset: float) -> dict[str, list]:
        """JSON-able event log relative to ``onset`` (for the session journal), s."""
        return {"keys": [[round(e.t - onset, 6), e.key, int(e.down)] for e in self.events],
                "focus": [[round(f.t - onset, 6), int(f.focused)] for f in self.focus_changes]}
