"""On-screen presentation for real subjects: the ``window`` and ``browser`` backends and the
free-viewing VR trials (thesis ch. 3, Fig. 3.3; sec. 6.2.1, Figs 6.1-6.2).

Its two backend factories are registered through the ``impep.backends`` entry points of
``pyproject.toml`` (loaded by :mod:`impep.experiments.backends` the first time a backend is
looked up); neither imports its window or server library until a session starts, so ``impep``
works without a display:

``window``
    :mod:`impep.experiments.presentation.window` -- a vsync'ed full-screen pyglet window: frames as
    textures, one flip per refresh with a timestamp each, the frame schedule of
    :func:`impep.stimuli.display.frame_schedule`, sound started with the first stimulus frame, held
    Q/P keys on the flip clock, dropped frames per trial, instruction/fixation/rest screens,
    Escape to pause and confirm quitting.
``browser``
    :mod:`impep.experiments.presentation.browser` -- a page served on 127.0.0.1 (free port, random
    per-session token), the same frames pre-rendered by :mod:`impep.stimuli.gratings`, WebAudio on
    the AudioContext clock, keydown/keyup with ``performance.now()``, the rAF interval log,
    each finished trial posted back at once and written by the runner; a closed tab resumes.

Modules: :mod:`~impep.experiments.presentation.timing` (flip statistics, dropped frames, software
pacing), :mod:`~impep.experiments.presentation.keys` (held keys, key repeat, focus loss ->
response time line), :mod:`~impep.experiments.presentation.audio` (scheduled PortAudio output, or a
logged "no audio device"), :mod:`~impep.experiments.presentation.eyetracking` (BIDS eye-tracking
files), :mod:`~impep.experiments.presentation.vr_trials` (the rooms of the ``free-viewing-vr``
protocol of sec. 6.2.1 on screen), :mod:`~impep.experiments.presentation.measure`
(frame-interval and key-timestamp measurements of both backends, run by
``impep bench presentation``). The eye trackers
themselves (``mouse``, log replay) are in :mod:`impep.hardware.eyetrackers`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from impep.experiments.backends import Backend, SessionContext

__all__ = ["window_backend", "browser_backend"]


def window_backend(context: SessionContext, options: Mapping[str, Any]) -> Backend:
    """Factory of the ``window`` backend (imports pyglet only now)."""
    from impep.experiments.presentation.window import window_factory

    return window_factory(context, options)


def browser_backend(context: SessionContext, options: Mapping[str, Any]) -> Backend:
    """Factory of the ``browser`` backend."""
    from impep.experiments.presentation.browser import browser_factory

    return browser_factory(context, options)


window_backend.description = ("native vsync'ed full-screen window (pyglet): flip timestamps, "
                              "held keys on the flip clock, dropped frames")
browser_backend.description = ("local page on 127.0.0.1 with a session token (any browser): "
                               "pre-rendered frames, WebAudio, performance.now() keys")
