"""Gaze-contingent free viewing of virtual rooms, on screen: the display of sec. 6.2.1.

The protocol of thesis Fig. 6.2: "Different virtual room stimuli are presented in N trials,
with each presentation ended by the subject (by key press) whenever he/she decides that a
faithful description of the surroundings can be produced, after which the next stimulus
presentation takes place. During the course of each presentation, outputs from the tracking
systems are recorded in a log file." The subjects' "tracked head-eye gaze shifts control the
virtual ... point of view, and hence the progression of each stimulus movie" (Fig. 6.1), under
an exploratory task ("Look at the following scene; you must be able to describe it in detail
when you're finished", or counting objects, people and animals).

A trial here: a fixation point for ``timing.fixation_s`` (a gaze check), then the room of
:mod:`impep.stimuli.vr` rendered from the subject's virtual head, frame after frame at
``display.render_rate_hz``, in the ``window`` backend's full-screen window, until the end key
(not before ``timing.min_trial_s``) or ``timing.max_trial_s``. The virtual camera has the
display's own geometry (its focal length is the viewing distance in pixels), so the rendered
view covers exactly the visual angle the screen subtends and a gaze position on the screen is
a direction in the head frame (:class:`impep.analysis.gaze.ScreenGeometry`).

How the viewpoint follows gaze (a choice: the thesis's HMD had a head tracker; a monitor and
a mouse or desktop eye tracker do not). ``head.mode = "gaze-follow"``: the virtual head turns
toward where the subject looks when the gaze is more than ``dead_zone_deg`` off the screen's
centre, at ``gain_per_s`` times the excess angle per second (capped at ``max_speed_deg_s``),
like the head movements that accompany large gaze shifts; looking back inside the dead zone
stops it. So the subject explores the whole room with the eyes alone, and what is seen at
each instant follows the gaze history. ``"fixed"``: the head stays at the scene's head pose.
The eye-in-head gaze is recorded, never used to rotate the image (that would make the image
chase the gaze).

Output (:mod:`impep.experiments.presentation.eyetracking`): BIDS eye-tracking physio files (the gaze
samples, fixations and trial markers), the head trajectory of every frame (a physio recording),
the scene files under ``/stimuli``, events and a per-trial summary -- everything
:mod:`impep.analysis.gaze` needs to re-render the same stimuli along the same head trajectory and
fit
the gaze hierarchy offline. Sessions are crash-safe and resumable like the ch. 3 ones; each
room presentation is its own BIDS run (run ``n`` is trial ``n``, its clock starting at its
fixation point), so a resumed session simply goes on with the first trial not yet recorded.

The protocol file and its trial list are :mod:`impep.experiments.free_viewing`'s (re-exported
here), the session (plan, resume, results) :mod:`impep.experiments.free_viewing_session`'s; this
module is the presentation only: one room in the window (:class:`RoomPresentation`), the
gaze-following head (:func:`follow_gaze`), the eye tracker (:func:`room_tracker`).

Examples
--------
>>> pan, tilt = follow_gaze(0.0, 0.0, gaze_azimuth=0.5, gaze_elevation=0.0, dt=0.1,
...                         dead_zone=0.2, gain_per_s=2.0, max_speed=2.0)
>>> round(pan, 9), tilt          # 2/s x (0.5 - 0.2) rad x 0.1 s, toward the gaze (left)
(0.06, 0.0)
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from impep.experiments.free_viewing import (
    FreeViewingProtocol,
    VRTrial,
    is_free_viewing_protocol,
    load_free_viewing_protocol,
    make_vr_trials,
    protocol_relative_path,
    resolve_scene,
)
from impep.experiments.presentation.eyetracking import FreeViewingRecorder, ScreenInfo, TrialRecord

__all__ = [
    "FreeViewingProtocol",
    "VRTrial",
    "load_free_viewing_protocol",
    "is_free_viewing_protocol",
    "make_vr_trials",
    "resolve_scene",
    "follow_gaze",
    "RoomPresentation",
    "room_tracker",
]


def follow_gaze(pan: float, tilt: float, *, gaze_azimuth: float, gaze_elevation: float,
                dt: float, dead_zone: float, gain_per_s: float, max_speed: float,
                pan_limit: float = math.pi, tilt_limit: float = math.pi / 4
                ) -> tuple[float, float]:
    """One step of the gaze-following head (module docstring); angles in rad, ``dt`` in s.

    Each axis turns toward the gaze by ``gain_per_s * (|gaze| - dead_zone)`` rad/s when the
    eye-in-head angle exceeds the dead zone (capped at ``max_speed``), clipped to the limits.
    Gaze azimuth is positive to the left (DESIGN sec. 3), as is pan.
    """
    def rate(angle: float) -> float:
        excess = abs(angle) - dead_zone
        if not math.isfinite(angle) or excess <= 0:
            return 0.0
        return math.copysign(min(gain_per_s * excess, max_speed), angle)

    pan = min(max(pan + rate(gaze_azimuth) * dt, -pan_limit), pan_limit)
    tilt = min(max(tilt + rate(gaze_elevation) * dt, -tilt_limit), tilt_limit)
    return pan, tilt


# --------------------------------------------------------------------------------------------
# The session


def room_tracker(protocol: FreeViewingProtocol, screen_px: tuple[int, int], clock):
    """The eye tracker the protocol names: the mouse (the default) or a replayed gaze log."""
    from impep.hardware.eyetrackers import MouseEyeTracker, ReplayEyeTracker

    spec = protocol.eye_tracker
    if spec.kind == "mouse":
        return MouseEyeTracker(rate_hz=spec.rate_hz, screen_px=screen_px, clock=clock)
    return ReplayEyeTracker(protocol_relative_path(protocol, spec.file), realtime=True, clock=clock,
                            loop=True)


class RoomPresentation:
    """The rooms of one free-viewing session in the window: fixation check, the room rendered
    from the gaze-following head, the end key (the display loop of
    :func:`impep.experiments.free_viewing_session.run_free_viewing`)."""

    def __init__(self, protocol: FreeViewingProtocol, recorder: FreeViewingRecorder,
                 screen, tracker, display, emit: Callable):
        from impep.analysis.gaze import ScreenGeometry
        from impep.experiments.presentation.keys import normalise_key_name
        from impep.models.camera import StereoCameraModel

        self.protocol = protocol
        self.recorder = recorder
        self.screen = screen
        self.tracker = tracker
        self.display = display
        self.emit = emit
        self.end_key = normalise_key_name(protocol.response.end_key)
        self.info = ScreenInfo.from_display(display)
        self.geometry = ScreenGeometry(self.info.width_m, self.info.height_m, display.width_px,
                                       display.height_px, self.info.distance_m)
        width = protocol.display.render_width_px
        height = max(16, round(width * display.height_px / display.width_px))
        focal = display.distance_cm * width / display.width_cm  # the screen's own geometry
        self.camera = StereoCameraModel(width=width, height=height, focal_px=focal,
                                        baseline_m=0.063)
        self.keys: list[tuple[float, str, bool]] = []
        self.pause_at: float | None = None
        self.gaze: list[tuple[float, float, float, float]] = []

    # keys and gaze ----------------------------------------------------------------------

    def on_key(self, t: float, name: str, down: bool) -> None:
        if name == "escape":
            if down and self.pause_at is None:
                self.pause_at = t
            return
        self.keys.append((t, name, down))

    def on_focus(self, t: float, focused: bool) -> None:
        self.keys.append((t, "focus", focused))

    def read_gaze(self) -> None:
        for sample in self.tracker.read(0.0):
            self.gaze.append((sample.t, sample.x if sample.valid else math.nan,
                              sample.y if sample.valid else math.nan, sample.pupil))

    def latest_gaze(self) -> tuple[float, float] | None:
        for _t, x, y, _ in reversed(self.gaze[-8:]):
            if math.isfinite(x) and math.isfinite(y):
                return x, y
        return None

    def wait_key(self, keys: tuple[str, ...]) -> str:
        from impep.experiments.presentation.window import Paused

        seen = len(self.keys)
        while True:
            self.screen.flip()
            self.screen.poll()
            self.read_gaze()
            if self.pause_at is not None:
                t, self.pause_at = self.pause_at, None
                raise Paused(t)
            for _t, name, down in self.keys[seen:]:
                if down and name in keys:
                    return name
            seen = len(self.keys)

    def text(self, text: str, key: str = "space") -> None:
        self.screen.show_text(f"{text}\n\nPress {key.upper()} to continue.")
        self._guarded(lambda: self.wait_key((key,)))

    def pause_dialog(self) -> str:
        """The confirm-to-quit screen: ``"quit"`` (Escape again) or ``"continue"`` (Space)."""
        from impep.experiments.presentation.window import _PAUSE_TEXT

        self.screen.show_text(_PAUSE_TEXT)
        self.pause_at = None
        start = self.screen.clock()
        seen = len(self.keys)
        while True:
            self.screen.flip()
            self.screen.poll()
            self.read_gaze()
            if self.pause_at is not None and self.pause_at > start:
                self.pause_at = None
                return "quit"
            if any(down and name == "space" for _, name, down in self.keys[seen:]):
                return "continue"
            seen = len(self.keys)

    def _quit(self) -> None:
        from impep.experiments.presentation.window import QuitRequested

        raise QuitRequested("the experimenter quit with Escape; finished trials are saved "
                            "(continue with impep run ... --resume)")

    def _guarded(self, action: Callable[[], Any]) -> Any:
        from impep.experiments.presentation.window import Paused

        while True:
            try:
                return action()
            except Paused:
                if self.pause_dialog() == "quit":
                    self._quit()

    # a trial --------------------------------------------------------------------------

    def present(self, trial: VRTrial, attempt: int) -> TrialRecord:
        """Present one room (again from its fixation after a pause)."""
        from impep.experiments.presentation.window import Paused

        while True:
            try:
                return self._present_once(trial, attempt)
            except Paused as paused:
                self.recorder.session.note({"event": "presentation-aborted",
                                            "trial": trial.number, "t": paused.t,
                                            "reason": "paused with Escape"})
                if self.pause_dialog() == "quit":
                    self._quit()

    def _present_once(self, trial: VRTrial, attempt: int) -> TrialRecord:
        from impep.experiments.presentation.timing import frame_statistics
        from impep.experiments.presentation.window import Paused, fixation_image
        from impep.stimuli.vr import HeadPose, World, camera_frames, render_view

        p = self.protocol
        scene = resolve_scene(p, trial.scene)
        stim_file = self.recorder.save_scene(trial.scene, scene.model_dump(mode="json"))
        world = World(scene)
        screen = self.screen
        base = HeadPose(position=scene.head.position, pan=math.radians(scene.head.pan_deg),
                        tilt=math.radians(scene.head.tilt_deg))
        # warm the renderer (compiles once per scene size) before the clock starts
        first = render_view(world, camera_frames(base, self.camera)["cyclopean"], self.camera,
                            0.0).image
        texture = screen.texture(first, smooth=True)
        fixation = screen.texture(fixation_image(None, self.display))
        try:
            self.screen.show(fixation)
            gaze_start = len(self.gaze)
            fixation_onset = None
            start = screen.clock()
            while screen.clock() - start < p.timing.fixation_s or fixation_onset is None:
                t = screen.flip()
                if fixation_onset is None:
                    fixation_onset = t
                    self.recorder.session.note({"event": "fixation-onset",
                                                "trial": trial.number, "t": t})
                screen.poll()
                self.read_gaze()
                if self.pause_at is not None:
                    t, self.pause_at = self.pause_at, None
                    raise Paused(t)
            keys_seen = len(self.keys)
            period = 1.0 / p.display.render_rate_hz
            pan, tilt = base.pan, base.tilt
            flips: list[float] = []
            head_rows: list[list[float]] = []
            onset = None
            ended_by, key = "time-limit", None
            image = first
            last = None
            while True:
                scene_time = 0.0 if onset is None else screen.clock() - onset
                gaze = self.latest_gaze()
                azimuth = elevation = math.nan
                if gaze is not None:
                    az, el = self.geometry.eye_directions(gaze[0], gaze[1])
                    azimuth, elevation = float(az), float(el)
                if onset is not None and p.head.mode == "gaze-follow" and last is not None:
                    pan, tilt = follow_gaze(
                        pan, tilt, gaze_azimuth=azimuth, gaze_elevation=elevation,
                        dt=screen.clock() - last, dead_zone=math.radians(p.head.dead_zone_deg),
                        gain_per_s=p.head.gain_per_s,
                        max_speed=math.radians(p.head.max_speed_deg_s),
                        pan_limit=math.radians(p.head.pan_limit_deg),
                        tilt_limit=math.radians(p.head.tilt_limit_deg))
                last = screen.clock()
                pose = base.replace(pan=pan, tilt=tilt)
                if onset is not None:
                    image = render_view(world, camera_frames(pose, self.camera)["cyclopean"],
                                        self.camera, scene_time).image
                    screen.update_texture(texture, image)
                screen.show(texture, size=(self.display.width_px, self.display.height_px))
                if flips:  # hold the render rate
                    wait = flips[-1] + period - screen.clock() - 0.002
                    if wait > 0:
                        time.sleep(wait)
                t = screen.flip()
                if onset is None:
                    onset = t
                flips.append(t)
                head_rows.append([t - fixation_onset, t - onset,
                                  trial.number, pan, tilt, pose.roll, *pose.position,
                                  azimuth, elevation])
                screen.poll()
                self.read_gaze()
                if self.pause_at is not None:
                    t, self.pause_at = self.pause_at, None
                    raise Paused(t)
                pressed = [(tk, name) for tk, name, down in self.keys[keys_seen:]
                           if down and name == self.end_key and tk - onset >= p.timing.min_trial_s]
                keys_seen = len(self.keys)
                if pressed:
                    end, key, ended_by = pressed[0][0], self.end_key, "key"
                    break
                if t - onset >= p.timing.max_trial_s:
                    end = t
                    break
            screen.show(fixation)
            screen.flip()
            self.read_gaze()
        finally:
            screen.release(texture)
            screen.release(fixation)
        t0 = fixation_onset  # the run's clock: 0 at the fixation point
        gaze = np.asarray(self.gaze[gaze_start:], dtype=float).reshape(-1, 4)
        gaze = gaze[gaze[:, 0] >= t0]
        gaze[:, 0] -= t0
        scene_onset, scene_end = onset - t0, end - t0
        inside = gaze[(gaze[:, 0] >= scene_onset) & (gaze[:, 0] <= scene_end)]
        from impep.experiments.presentation.eyetracking import detect_trial_fixations

        fixations = detect_trial_fixations(inside, self.info.pixels_per_degree)
        stats = frame_statistics(flips, period)
        head = np.asarray(head_rows, dtype=float)
        return TrialRecord(
            trial=trial.number, attempt=attempt, run=trial.number, scene=trial.scene,
            stim_file=stim_file, fixation_onset=fixation_onset - t0, scene_onset=scene_onset,
            scene_end=scene_end, ended_by=ended_by, key=key, gaze=gaze, head=head,
            fixations=fixations,
            frame_stats={"frames": len(flips),
                         "frame_interval_mean": None if math.isnan(stats.mean_s)
                         else stats.mean_s,
                         "frame_interval_sd": None if math.isnan(stats.sd_s) else stats.sd_s,
                         "dropped_frames": stats.dropped},
            task_text=trial.task_text, seed=trial.seed)
