"""The ``window`` backend: a native, vsync'ed full-screen window for lab subjects (pyglet).

Why pyglet (rather than pygame-ce): it is pure Python over ctypes (no SDL wheel to match the
platform), already a dependency, gives direct OpenGL -- textures, ``glFinish`` after the swap
for an honest flip timestamp, the swap interval (vsync) -- and on X11 the raw ``XKeyEvent``,
whose server timestamp puts key presses on the flip clock to the millisecond however rarely
the event queue is polled.

What a trial looks like (thesis Fig. 3.3): the fixation screen (the stimulus's background and
fixation point) for ``timing.fixation_s``, then the stimulus for ``timing.stimulus_s``, one
flip per display refresh, each stimulus frame held ``refreshes_per_frame`` refreshes
(:func:`impep.stimuli.display.frame_schedule`: 4 at 125 Hz, 2 at 62.5 Hz for 31.25 frames/s), the
sound started by :mod:`impep.experiments.presentation.audio` at the predicted time of the first
stimulus flip. Then the post-stimulus screen (the fixation screen again) is flipped, which ends
the stimulus after exactly its number of refreshes.

Clocks. Every flip is stamped with ``time.monotonic()`` right after ``flip()`` and
``glFinish()`` return, i.e. when the swap has completed. Key events are stamped on the same
clock: on X11 from the X server's event time (milliseconds; its offset to the monotonic clock
is measured at start from ``PropertyNotify`` round trips, and is about 0 on Linux where both
are ``CLOCK_MONOTONIC``), elsewhere at the moment pyglet dispatches them. Key repeats, focus
loss and both keys are handled by :class:`impep.experiments.presentation.keys.KeyRecorder`.

Pacing. When the driver paces the swaps (vsync), flips land on refreshes. When it does not --
a virtual X server (Xvfb) or vsync disabled in the driver -- the calibration sees flips far
shorter than a refresh, logs it, and a :class:`~impep.experiments.presentation.timing.SoftwarePacer`
holds each flip to the nominal refresh grid instead (``pacing = "auto"``). With vsync effective
the measured refresh must match the display preset's ``refresh_hz`` within 1 % (else the frame
schedule would be wrong): a mismatch is refused unless ``allow_refresh_mismatch`` is set.

Per trial the backend writes into the trial row the refresh-interval statistics, the dropped
frames (intervals > 1.5 nominal periods) and the flag against the protocol's
``presentation.max_dropped_frames``, the measured audio start offset, the key repeats and the
focus losses; the session journal gets every flip time, key event and focus change of the
trial (``"event": "presentation"``), so the whole time line can be audited afterwards.

Escape pauses: the current trial is abandoned (its partial data are logged, never written as a
trial), and a confirm screen asks for Escape again to quit (finished trials are already safe;
``impep run ... --resume`` continues) or Space to repeat the trial from its fixation.

Options (``impep run ... --backend window --backend-option NAME=VALUE``): ``fullscreen``
(true), ``screen`` (index), ``pacing`` (``auto``/``vsync``/``software``),
``allow_refresh_mismatch`` (false), ``calibration_flips`` (120), ``require_audio`` (false),
``audio_device``, ``start_key`` (``space``), ``width``/``height`` (window size when not full
screen; default the display preset's).
"""

from __future__ import annotations

import ctypes
import logging
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from impep.experiments.backends import BackendBase, SessionContext
from impep.experiments.presentation.audio import open_audio_output
from impep.experiments.presentation.keys import KeyRecorder, normalise_key_name
from impep.experiments.presentation.timing import (
    SoftwarePacer,
    frame_statistics,
    measured_refresh_period,
    n_refreshes,
    refresh_frame_indices,
)
from impep.models.errors import ConfigError, DeviceError, ImpepError, check_range

if TYPE_CHECKING:
    from impep.experiments.responses import ResponseTimeline
    from impep.experiments.trials import Trial, TrialStimulus
    from impep.stimuli.display import Display

__all__ = [
    "WindowOptions",
    "Screen",
    "WindowBackend",
    "QuitRequested",
    "window_factory",
    "parse_options",
    "fixation_image",
    "max_dropped_frames",
]

log = logging.getLogger(__name__)

_PAUSE_TEXT = ("Paused.\n\nPress ESCAPE again to quit (finished trials are saved; "
               "continue later with impep run ... --resume).\nPress SPACE to repeat this trial "
               "from its fixation point.")


class QuitRequested(ImpepError):
    """The experimenter confirmed quitting with Escape (finished trials are saved).

    Not bad input: the CLI reports it as a stop and exits with 130, like Ctrl-C.
    """

    exit_status = 130


class Paused(Exception):
    """Escape was pressed: abandon what is on screen and ask."""

    def __init__(self, t: float):
        super().__init__("paused")
        self.t = t


# --------------------------------------------------------------------------------------------
# Options


@dataclass(frozen=True)
class WindowOptions:
    """Options of the ``window`` backend (module docstring)."""

    fullscreen: bool = True
    screen: int | None = None
    width: int | None = None
    height: int | None = None
    pacing: str = "auto"
    allow_refresh_mismatch: bool = False
    calibration_flips: int = 120
    require_audio: bool = False
    audio_device: str | None = None
    start_key: str = "space"

    def __post_init__(self) -> None:
        if self.pacing not in ("auto", "vsync", "software"):
            raise ConfigError(f"pacing must be 'auto', 'vsync' or 'software', got "
                              f"{self.pacing!r}")
        check_range("calibration_flips", self.calibration_flips, low=10, high=10000)
        for name in ("width", "height"):
            value = getattr(self, name)
            if value is not None:
                check_range(name, value, low=64, high=16384)
        object.__setattr__(self, "start_key", normalise_key_name(self.start_key))


def _coerce(kind: type, name: str, value: Any) -> Any:
    if value is None or not isinstance(value, str):
        return value
    text = value.strip().lower()
    if kind is bool:
        if text in ("1", "true", "yes", "on"):
            return True
        if text in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"backend option {name} must be true or false, got {value!r}")
    if kind is int:
        try:
            return int(text)
        except ValueError:
            raise ConfigError(f"backend option {name} must be an integer, got {value!r}") from None
    if kind is float:
        try:
            return float(text)
        except ValueError:
            raise ConfigError(f"backend option {name} must be a number, got {value!r}") from None
    return value


def parse_options(cls: type, options: Mapping[str, Any], backend: str):
    """Build an options dataclass from ``impep run`` key=value strings (or Python values).

    Raises
    ------
    ConfigError
        For an unknown option (the message lists the known ones) or a malformed value.
    """
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise ConfigError(f"the {backend} backend has no option(s) {unknown} (known: "
                          f"{', '.join(known)})")
    types = {"bool": bool, "int": int, "float": float, "int | None": int,
             "str | None": str, "float | None": float}
    values = {}
    for name, value in options.items():
        annotation = str(known[name].type)
        values[name] = _coerce(types.get(annotation, str), name, value)
    return cls(**values)


# --------------------------------------------------------------------------------------------
# Images


def fixation_image(movie, display: Display) -> np.ndarray:
    """The fixation/cue screen (Fig. 3.3) of a trial as frame-buffer grey levels.

    With a visual stimulus (``movie``, a :class:`impep.stimuli.gratings.GratingFrames`): its
    background and fixation point (:meth:`~impep.stimuli.gratings.GratingFrames.fixation_frame`);
    without (None: the "no visual stimulus" control): the mid-grey of the display's calibrated
    range with a 0.2 deg fixation point at the top of the range.
    """
    if movie is not None:
        return movie.fixation_frame("grey")
    low, high = display.calibration.range_cd_m2
    image = np.full((display.height_px, display.width_px),
                    display.luminance_to_grey((low + high) / 2), dtype=np.uint8)
    cols, rows = np.meshgrid(np.arange(display.width_px), np.arange(display.height_px))
    x_deg, y_deg = display.px_to_deg(cols, rows)
    image[np.hypot(x_deg, y_deg) <= 0.1] = display.luminance_to_grey(high)
    return image


# --------------------------------------------------------------------------------------------
# The screen


_WINDOW_CLASS = None


def _window_class():
    """A pyglet window class that also reports the X server time of each key event."""
    global _WINDOW_CLASS
    if _WINDOW_CLASS is not None:
        return _WINDOW_CLASS
    import pyglet

    base = pyglet.window.Window
    try:
        from pyglet.window.xlib import XlibWindow
    except ImportError:  # not X11: pyglet's own key events, stamped at dispatch
        XlibWindow = None  # noqa: N806

    if XlibWindow is not None and issubclass(base, XlibWindow):
        class _Window(base):
            def _event_key_view(self, ev):  # noqa: ANN001 - pyglet's XEvent
                hook = getattr(self, "impep_key_hook", None)
                if hook is not None:
                    hook(ev)
                    return None
                return XlibWindow._event_key_view(self, ev)

            _event_key_view._platform_event_data = (  # type: ignore[attr-defined]
                XlibWindow._event_key_view._platform_event_data)
            _event_key_view._view = True  # type: ignore[attr-defined]
    else:
        class _Window(base):  # type: ignore[no-redef]
            pass

    _WINDOW_CLASS = _Window
    return _Window


class Screen:
    """A full-screen OpenGL window: grey or RGB images as textures, timed flips, key events.

    Parameters
    ----------
    display : stimuli.display.Display
        The display the protocol was designed for (pixel size, refresh rate).
    options : WindowOptions
        How to open it.
    on_key : callable
        ``on_key(t, name, down)``: every key event, ``t`` on the flip clock (s).
    on_focus : callable
        ``on_focus(t, focused)``.
    clock : callable
        The flip clock (``time.monotonic``).

    Raises
    ------
    DeviceError
        When no window can be opened (no X display, no OpenGL).
    """

    def __init__(self, display: Display, options: WindowOptions,
                 on_key: Callable[[float, str, bool], None],
                 on_focus: Callable[[float, bool], None], *,
                 clock: Callable[[], float] = time.monotonic,
                 caption: str = "impep"):
        self.display = display
        self.options = options
        self.clock = clock
        self._on_key = on_key
        self._on_focus = on_focus
        try:
            import pyglet

            pyglet.options["shadow_window"] = False
            pyglet.options["vsync"] = True
            from pyglet import gl

            self._gl = gl
            screens = pyglet.display.get_display().get_screens()
            screen = screens[options.screen or 0] if screens else None
            kwargs: dict[str, Any] = {"caption": caption, "vsync": True}
            if options.fullscreen:
                kwargs.update(fullscreen=True, screen=screen)
            else:
                kwargs.update(width=options.width or display.width_px,
                              height=options.height or display.height_px)
            self.window = _window_class()(**kwargs)
        except IndexError:
            raise ConfigError(f"screen {options.screen} does not exist") from None
        except Exception as exc:  # noqa: BLE001 - pyglet raises many kinds; all mean "no window"
            where = os.environ.get("DISPLAY")
            hint = (" (DISPLAY is not set: run in the lab's X session, or under xvfb-run for a "
                    "test)" if not where else f" (DISPLAY={where})")
            raise DeviceError(f"cannot open the presentation window: {exc}{hint}",
                              device="window") from exc
        self.window.set_mouse_visible(False)
        self.renderer = gl.gl_info.get_renderer()
        self.key_clock = "event-dispatch"
        self._x_offset: float | None = None
        if hasattr(self.window, "_x_display") and hasattr(self.window, "_event_key_view"):
            self._x_offset = self._measure_x_clock()
            if self._x_offset is not None:
                self.key_clock = "x-server"
                self.window.impep_key_hook = self._x_key_event
        if self.key_clock != "x-server":
            self.window.push_handlers(on_key_press=self._pyglet_press,
                                      on_key_release=self._pyglet_release)
        self.window.push_handlers(on_activate=lambda: self._on_focus(self.clock(), True),
                                  on_deactivate=lambda: self._on_focus(self.clock(), False),
                                  on_close=self._closed)
        self.closed = False
        self.width, self.height = self.window.get_framebuffer_size()
        self._texture = None
        self._texture_rect = (0, 0, 0, 0)
        self._labels: list = []
        self._background = (0.0, 0.0, 0.0)
        self._dirty = 2
        self.pacer: SoftwarePacer | None = None
        software = any(name in self.renderer.lower() for name in ("llvmpipe", "softpipe",
                                                                  "swrast", "software"))
        self.redraw_on_change = software
        self.window.activate()
        self.poll()

    # -- clocks and events -----------------------------------------------------------------

    def _measure_x_clock(self, rounds: int = 12) -> float | None:
        """Offset (s) from X server time to the flip clock, from PropertyNotify round trips."""
        from pyglet.libs.x11 import xlib

        win = self.window
        atom = xlib.XInternAtom(win._x_display, b"IMPEP_CLOCK", False)
        event = xlib.XEvent()
        best: tuple[float, float] | None = None
        for _ in range(rounds):
            t0 = self.clock()
            xlib.XChangeProperty(win._x_display, win._window, atom, 31, 8,
                                 xlib.PropModeAppend, None, 0)
            xlib.XSync(win._x_display, False)
            t1 = self.clock()
            if not xlib.XCheckTypedWindowEvent(win._x_display, win._window,
                                               xlib.PropertyNotify, ctypes.byref(event)):
                continue
            # the server time is truncated to whole milliseconds: + 0.5 ms is its midpoint
            offset = (t0 + t1) / 2 - (event.xproperty.time + 0.5) / 1000.0
            if best is None or t1 - t0 < best[1]:
                best = (offset, t1 - t0)
        if best is None:
            return None
        self.x_clock_uncertainty_s = best[1] / 2 + 0.0005
        return best[0]

    def _x_time(self, server_ms: int) -> float:
        # the server's millisecond counter wraps every 2**32 ms (49.7 days): unwrap near now
        now = self.clock()
        t = (server_ms + 0.5) / 1000.0 + self._x_offset
        wrap = 2**32 / 1000.0
        return t + wrap * round((now - t) / wrap)

    def _x_key_event(self, ev) -> None:  # noqa: ANN001 - pyglet's XEvent
        import pyglet
        from pyglet.libs.x11 import xlib

        _, symbol = self.window._event_text_symbol(ev)
        if not symbol:
            return
        name = normalise_key_name(pyglet.window.key.symbol_string(symbol))
        self._on_key(self._x_time(int(ev.xkey.time)), name, ev.type == xlib.KeyPress)

    def _pyglet_press(self, symbol: int, modifiers: int) -> None:
        import pyglet

        self._on_key(self.clock(), normalise_key_name(pyglet.window.key.symbol_string(symbol)),
                     True)

    def _pyglet_release(self, symbol: int, modifiers: int) -> None:
        import pyglet

        self._on_key(self.clock(), normalise_key_name(pyglet.window.key.symbol_string(symbol)),
                     False)

    def _closed(self) -> bool:
        self.closed = True
        return True  # keep the window: quitting is the experimenter's Escape

    def poll(self) -> None:
        """Dispatch the window's pending events (keys, focus)."""
        self.window.dispatch_events()

    # -- images -----------------------------------------------------------------------------

    def texture(self, image: np.ndarray, *, smooth: bool = False):
        """Upload a ``(H, W)`` grey or ``(H, W, 3)`` RGB uint8 image as a new texture.

        The texture is drawn by a framebuffer blit (``glBlitFramebuffer``), an exact copy of
        its texels at 1:1 size (grey levels reach the frame buffer unchanged); ``smooth``
        interpolates linearly when it is drawn scaled.
        """
        import pyglet

        gl = self._gl
        rgba = self._rgba(image)
        height, width = rgba.shape[:2]
        texture = pyglet.image.ImageData(width, height, "RGBA", rgba.tobytes()).get_texture()
        framebuffer = gl.GLuint()
        gl.glGenFramebuffers(1, framebuffer)
        gl.glBindFramebuffer(gl.GL_READ_FRAMEBUFFER, framebuffer)
        gl.glFramebufferTexture2D(gl.GL_READ_FRAMEBUFFER, gl.GL_COLOR_ATTACHMENT0,
                                  gl.GL_TEXTURE_2D, texture.id, 0)
        complete = (gl.glCheckFramebufferStatus(gl.GL_READ_FRAMEBUFFER)
                    == gl.GL_FRAMEBUFFER_COMPLETE)
        gl.glBindFramebuffer(gl.GL_READ_FRAMEBUFFER, 0)
        if not complete:
            raise DeviceError("the OpenGL driver cannot use an RGBA texture as a framebuffer "
                              "(needed to draw frames exactly)", device="window")
        texture.impep_framebuffer = framebuffer
        texture.impep_smooth = bool(smooth)
        return texture

    @staticmethod
    def _rgba(image: np.ndarray) -> np.ndarray:
        # RGBA texels: the frame buffer's own layout, so a blit is a plain copy
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim not in (2, 3):
            raise ConfigError(f"images must be (H, W) or (H, W, 3) uint8, got {image.shape} "
                              f"{image.dtype}")
        out = np.empty((*image.shape[:2], 4), dtype=np.uint8)
        out[..., :3] = image[::-1, :, None] if image.ndim == 2 else image[::-1, :, :3]
        out[..., 3] = 255
        return out  # OpenGL rows go up

    def update_texture(self, texture, image: np.ndarray) -> None:
        """Replace a texture's pixels (same size)."""
        import pyglet

        rgba = self._rgba(image)
        height, width = rgba.shape[:2]
        texture.blit_into(pyglet.image.ImageData(width, height, "RGBA", rgba.tobytes()), 0, 0,
                          0)
        if texture is self._texture:
            self._dirty = 1

    def release(self, texture) -> None:
        """Free a texture made by :meth:`texture`."""
        gl = self._gl
        gl.glDeleteFramebuffers(1, texture.impep_framebuffer)
        texture.delete()

    def show(self, texture, *, size: tuple[int, int] | None = None,
             background_grey: int | None = None) -> None:
        """Show ``texture`` (centred, 1:1 pixels unless ``size`` scales it) from the next flip."""
        width, height = size or (texture.width, texture.height)
        x = (self.width - width) // 2
        y = (self.height - height) // 2
        if texture is self._texture and (x, y, width, height) == self._texture_rect and \
                not self._labels:
            return
        self._texture, self._texture_rect = texture, (x, y, width, height)
        if background_grey is not None:
            self._background = (background_grey / 255.0,) * 3
        self._labels = []
        self._dirty = 1

    def show_text(self, text: str, *, background_grey: int = 0, colour=(230, 230, 230)) -> None:
        """Show centred text from the next flip (instructions, rest, pause)."""
        import pyglet

        self._texture = None
        self._background = (background_grey / 255.0,) * 3
        size = max(12, round(self.height / 40))
        self._labels = [pyglet.text.Label(text, x=self.width // 2, y=self.height // 2,
                                          width=int(self.width * 0.8), multiline=True,
                                          anchor_x="center", anchor_y="center",
                                          align="center", font_size=size,
                                          color=(*colour, 255))]
        self._dirty = 1

    def draw(self, *, force: bool = False) -> None:
        """Draw the current content into the back buffer.

        With ``redraw_on_change`` (software rasterisers, whose swap copies the back buffer to
        the screen and keeps it) a picture is drawn once, when it changes; otherwise every
        flip redraws.
        """
        if not (force or self._dirty > 0 or not self.redraw_on_change):
            return
        self._dirty = max(0, self._dirty - 1)
        gl = self._gl
        covered = (self._texture is not None and self._texture_rect[:2] == (0, 0)
                   and self._texture_rect[2:] == (self.width, self.height))
        if not covered:
            gl.glClearColor(*self._background, 1.0)
            self.window.clear()
        if self._texture is not None:
            x, y, width, height = self._texture_rect
            texture = self._texture
            gl.glBindFramebuffer(gl.GL_READ_FRAMEBUFFER, texture.impep_framebuffer)
            gl.glBindFramebuffer(gl.GL_DRAW_FRAMEBUFFER, 0)
            gl.glBlitFramebuffer(0, 0, texture.width, texture.height, x, y, x + width,
                                 y + height, gl.GL_COLOR_BUFFER_BIT,
                                 gl.GL_LINEAR if texture.impep_smooth else gl.GL_NEAREST)
            gl.glBindFramebuffer(gl.GL_READ_FRAMEBUFFER, 0)
        for label in self._labels:
            label.draw()

    def flip(self) -> float:
        """Draw, swap at the next refresh, wait for the swap; return its time (flip clock)."""
        self.draw()
        if self.pacer is not None:
            self.pacer.wait()
        self.window.flip()
        self._gl.glFinish()
        return self.clock()

    def read_pixels(self) -> np.ndarray:
        """The back buffer as drawn now, ``(H, W, 3)`` uint8, top row first (for checks)."""
        gl = self._gl
        self.draw(force=True)
        buffer = (ctypes.c_ubyte * (self.width * self.height * 4))()
        gl.glReadPixels(0, 0, self.width, self.height, gl.GL_RGBA, gl.GL_UNSIGNED_BYTE, buffer)
        pixels = np.frombuffer(buffer, np.uint8).reshape(self.height, self.width, 4)
        return pixels[::-1, :, :3].copy()

    def check_grey_levels(self) -> bool:
        """Whether all 256 grey levels of a texture reach the frame buffer unchanged (a ramp
        is drawn and read back; a colour-managed or dithering driver fails)."""
        ramp = np.tile(np.arange(256, dtype=np.uint8), (8, 1))
        texture = self.texture(ramp)
        saved = (self._texture, self._texture_rect, self._labels)
        try:
            self.show(texture)
            pixels = self.read_pixels()
            x, y = (self.width - 256) // 2, (self.height - 8) // 2
            drawn = pixels[self.height - y - 8:self.height - y, x:x + 256]
            return bool(np.array_equal(drawn, np.repeat(ramp[:, :, None], 3, axis=2)))
        finally:
            self._texture, self._texture_rect, self._labels = saved
            self._dirty = 2
            self.release(texture)

    def calibrate(self, n_flips: int, nominal_period_s: float) -> dict[str, Any]:
        """Flip ``n_flips`` times on a blank screen and decide how flips are paced.

        Returns
        -------
        dict
            ``vsync_effective``, ``measured_period_s``, ``pacing``, and, when software pacing
            was chosen, the reason.
        """
        self.pacer = None
        self._texture, self._labels, self._dirty = None, [], 2
        times = [self.flip() for _ in range(n_flips)]
        period = measured_refresh_period(times)
        effective = period > 0.6 * nominal_period_s
        result: dict[str, Any] = {"vsync_effective": bool(effective),
                                  "measured_period_s": period,
                                  "unpaced_interval_sd_s": float(np.std(np.diff(times)))}
        pacing = self.options.pacing
        if pacing == "auto":
            pacing = "vsync" if effective else "software"
        if pacing == "software":
            self.pacer = SoftwarePacer(nominal_period_s, clock=self.clock)
            if not effective:
                result["reason"] = (f"flips took {period * 1e3:.2f} ms, not a refresh period "
                                    f"({nominal_period_s * 1e3:.2f} ms): the driver does not "
                                    "pace swaps (no vsync, e.g. Xvfb); flips are held to the "
                                    "nominal refresh grid in software")
                log.warning("window: %s", result["reason"])
        result["pacing"] = pacing
        result["grey_levels_exact"] = self.check_grey_levels()
        result["redraw"] = "on change (software rasteriser)" if self.redraw_on_change \
            else "every flip"
        return result

    def close(self) -> None:
        """Close the window."""
        try:
            self.window.close()
        except Exception as exc:  # noqa: BLE001 - closing must not hide an earlier error
            log.warning("closing the window: %s", exc)


# --------------------------------------------------------------------------------------------
# The backend


class WindowBackend(BackendBase):
    """Presents the trials in a native full-screen window (module docstring).

    Parameters
    ----------
    options : WindowOptions
        How to open the window.
    screen_factory : callable, optional
        ``screen_factory(display, options, on_key, on_focus) -> Screen`` (tests).
    """

    name = "window"

    def __init__(self, options: WindowOptions = WindowOptions(), *,
                 screen_factory: Callable[..., Screen] | None = None):
        super().__init__()
        self.options = options
        self._screen_factory = screen_factory or Screen
        self.screen: Screen | None = None
        self.audio = None
        self.keys: KeyRecorder | None = None
        self._pause_at: float | None = None
        self._textures: dict[Any, list] = {}
        self._journal = None
        self.calibration: dict[str, Any] = {}

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self, context: SessionContext) -> None:
        from impep.experiments.data import DatasetWriter, SessionRecorder
        from impep.stimuli.display import Display

        super().start(context)
        protocol = context.protocol
        self.display = Display.preset(protocol.stimulus.display)
        self.keys = KeyRecorder((protocol.response.key_a, protocol.response.key_b))
        self._journal = SessionRecorder(DatasetWriter(context.dataset_root), context.participant,
                                        context.session, protocol.task)
        self.screen = self._screen_factory(self.display, self.options, self._key, self._focus)
        fs = (protocol.stimulus.audio.params.get("sample_rate_hz", 44100)
              if protocol.stimulus.audio is not None else 44100)
        self.audio = (open_audio_output(float(fs), device=self.options.audio_device,
                                        require=self.options.require_audio)
                      if protocol.stimulus.audio is not None else None)

    def calibrate(self) -> Mapping[str, Any]:
        screen = self._need_screen()
        nominal = 1.0 / self.display.refresh_hz
        result = screen.calibrate(self.options.calibration_flips, nominal)
        refresh_hz = self.display.refresh_hz
        if result["vsync_effective"] and result["pacing"] == "vsync":
            measured_hz = 1.0 / result["measured_period_s"]
            if abs(measured_hz - refresh_hz) > 0.01 * refresh_hz:
                if not self.options.allow_refresh_mismatch:
                    raise ConfigError(
                        f"the screen refreshes at {measured_hz:.2f} Hz but display preset "
                        f"{self.display.name!r} says {refresh_hz:g} Hz: set the monitor to "
                        f"{refresh_hz:g} Hz, choose the matching preset, or pass "
                        "--backend-option allow_refresh_mismatch=true")
                refresh_hz = measured_hz
        self.refresh_hz = refresh_hz
        geometry_ok = (screen.width, screen.height) == (self.display.width_px,
                                                        self.display.height_px)
        if not geometry_ok:
            log.warning("window: the screen is %dx%d px but the display preset %r is %dx%d: "
                        "the stimulus is drawn 1:1 in the centre; its visual angles assume the "
                        "preset's pixel size", screen.width, screen.height, self.display.name,
                        self.display.width_px, self.display.height_px)
        self.calibration = {
            "backend": self.name, "renderer": screen.renderer,
            "screen_px": [screen.width, screen.height],
            "display_preset": self.display.name, "geometry_matches_preset": geometry_ok,
            "refresh_hz_used": refresh_hz, "key_clock": screen.key_clock,
            "x_clock_offset_s": screen._x_offset,
            "audio": None if self.audio is None else self.audio.status.to_dict(),
            **result,
        }
        return {"backend": self.name, "measured": self.calibration}

    def stop(self) -> None:
        if self.audio is not None:
            self.audio.close()
            self.audio = None
        if self.screen is not None:
            self.screen.close()
            self.screen = None
        self._textures.clear()  # the window's context, and its textures, are gone
        super().stop()

    # -- events ------------------------------------------------------------------------------

    def _key(self, t: float, name: str, down: bool) -> None:
        if name == "escape":
            if down and self._pause_at is None:
                self._pause_at = t
            return
        self.keys.key(t, name, down)

    def _focus(self, t: float, focused: bool) -> None:
        self.keys.focus(t, focused)

    def _need_screen(self) -> Screen:
        if self.screen is None:
            raise ConfigError("the window backend was not started")
        return self.screen

    def _check_pause(self) -> None:
        if self._pause_at is not None:
            t, self._pause_at = self._pause_at, None
            raise Paused(t)

    def _wait_for(self, keys: tuple[str, ...], *, min_s: float = 0.0) -> str:
        """Flip the current screen until one of ``keys`` goes down (after ``min_s``)."""
        screen = self._need_screen()
        start = screen.clock()
        seen = len(self.keys.events)
        while True:
            screen.flip()
            screen.poll()
            self._check_pause()
            if screen.clock() - start < min_s:
                seen = len(self.keys.events)
                continue
            for event in self.keys.events[seen:]:
                if event.down and event.key in keys:
                    return event.key
            seen = len(self.keys.events)

    def _with_pause(self, action: Callable[[], Any]) -> Any:
        """Run a screen action; Escape opens the confirm-to-quit screen."""
        while True:
            try:
                return action()
            except Paused:
                if self._pause_dialog() == "quit":
                    raise QuitRequested("the experimenter quit with Escape; finished trials "
                                        "are saved (continue with impep run ... --resume)"
                                        ) from None

    def _pause_dialog(self) -> str:
        screen = self._need_screen()
        screen.show_text(_PAUSE_TEXT)
        self._pause_at = None
        start = screen.clock()
        seen = len(self.keys.events)
        while True:
            screen.flip()
            screen.poll()
            if self._pause_at is not None and self._pause_at > start:
                self._pause_at = None
                return "quit"
            for event in self.keys.events[seen:]:
                if event.down and event.key == "space":
                    return "continue"
            seen = len(self.keys.events)

    # -- screens -----------------------------------------------------------------------------

    def instruct(self, text: str) -> None:
        super().instruct(text)
        screen = self._need_screen()
        key = self.options.start_key.upper()

        def show():
            screen.show_text(f"{text}\n\nPress {key} to continue.")
            self._wait_for((self.options.start_key,))

        self._with_pause(show)

    def rest(self, seconds: float, text: str) -> None:
        super().rest(seconds, text)
        screen = self._need_screen()

        def show():
            end = screen.clock() + seconds
            while (left := end - screen.clock()) > 0:
                screen.show_text(f"{text}\n\n{math.ceil(left):d} s")
                screen.flip()
                screen.poll()
                self._check_pause()
            screen.show_text(f"{text}\n\nPress {self.options.start_key.upper()} to continue.")
            self._wait_for((self.options.start_key,))

        self._with_pause(show)

    # -- trials ------------------------------------------------------------------------------

    def _stimulus_textures(self, stimulus: TrialStimulus, movie):
        """Textures of the stimulus frames: the whole cycle (uploaded once, cached), or two
        textures that the frame loop refills ahead of time (a stimulus without a cycle)."""
        screen = self._need_screen()
        key = (stimulus.visual_generator, tuple(sorted(
            (k, tuple(v) if isinstance(v, list | tuple) else v)
            for k, v in stimulus.visual_params.items())))
        if movie.cycle_frames is not None and movie.cycle_frames <= 256:
            if key not in self._textures:
                if len(self._textures) >= 4:  # keep GPU memory bounded across conditions
                    for texture in self._textures.pop(next(iter(self._textures))):
                        screen.release(texture)
                self._textures[key] = [screen.texture(movie.frame(k, "grey"))
                                       for k in range(movie.cycle_frames)]
            return self._textures[key], False
        ring = [screen.texture(movie.frame(0, "grey")),
                screen.texture(movie.frame(min(1, movie.n_frames - 1), "grey"))]
        return ring, True

    def present(self, trial: Trial, stimulus: TrialStimulus) -> ResponseTimeline:
        while True:
            try:
                return self._present_once(trial, stimulus)
            except Paused as paused:
                self._note({"event": "presentation-aborted", "trial": trial.number,
                            "reason": "paused with Escape", "t": paused.t})
                if self.audio is not None:
                    self.audio.stop_sound()
                if self._pause_dialog() == "quit":
                    raise QuitRequested(f"the experimenter quit with Escape during trial "
                                        f"{trial.number}; finished trials are saved (continue "
                                        "with impep run ... --resume)") from None

    def _present_once(self, trial: Trial, stimulus: TrialStimulus) -> ResponseTimeline:
        screen = self._need_screen()
        made: list = []
        try:
            return self._run_trial(trial, stimulus, made)
        finally:
            for texture in made:
                screen.release(texture)

    def _run_trial(self, trial: Trial, stimulus: TrialStimulus, made: list) -> ResponseTimeline:
        from impep.stimuli.display import frame_schedule

        screen = self._need_screen()
        protocol = self.context.protocol
        period = 1.0 / self.refresh_hz
        movie = stimulus.visual_frames() if stimulus.has_visual else None
        fixation_grey = fixation_image(movie, self.display)
        fixation = screen.texture(fixation_grey)
        made.append(fixation)
        background = int(fixation_grey[0, 0])
        textures = None
        streamed = False
        rpf = 1
        if movie is not None:
            textures, streamed = self._stimulus_textures(stimulus, movie)
            if streamed:
                made.extend(textures)
            rpf = frame_schedule(self.display.replace(refresh_hz=self.refresh_hz),
                                 movie.fps).refreshes_per_frame
        sound = stimulus.audio_signal() if stimulus.has_audio else None
        n_fix = round(stimulus.fixation_s * self.refresh_hz)
        n_stim = n_refreshes(stimulus.duration_s, self.refresh_hz)
        indices = (refresh_frame_indices(n_stim, refreshes_per_frame=rpf,
                                         n_frames=movie.n_frames) if movie is not None
                   else np.zeros(n_stim, dtype=int))
        self._pause_at = None
        screen.poll()
        self.keys.begin_trial(screen.clock())
        screen.show(fixation, background_grey=background)
        flips: list[float] = []
        fixation_onset = None
        predicted_onset = None
        for r in range(n_fix):
            t = screen.flip()
            if r == 0:
                fixation_onset = t
                predicted_onset = t + n_fix * period
                if sound is not None and self.audio is not None:
                    self.audio.play_at(sound.signal, sound.fs, predicted_onset)
                # a live marker (the fixation screen is static, a late refresh there is harmless)
                self._note({"event": "fixation-onset", "trial": trial.number, "t": t})
            screen.poll()
            self._check_pause()
        shown = -1
        r = 0
        onset = None
        while r < n_stim:  # refresh r of the stimulus; a late flip skips the refreshes it missed
            k = int(indices[r])
            if movie is not None and k != shown:
                if streamed:
                    texture = textures[k % 2]
                else:
                    texture = textures[k % movie.cycle_frames if movie.cycle_frames else k]
                screen.show(texture, background_grey=background)
            t = screen.flip()
            flips.append(t)
            if onset is None:
                onset = t
            if movie is not None and k != shown:
                shown = k
                if streamed and k + 1 < movie.n_frames:  # refill the other texture ahead
                    screen.update_texture(textures[(k + 1) % 2], movie.frame(k + 1, "grey"))
            r = max(r, round((t - onset) * self.refresh_hz)) + 1
            screen.poll()
            self._check_pause()
        screen.show(fixation, background_grey=background)
        end = screen.flip()
        flips.append(end)
        screen.poll()
        stats = frame_statistics(flips, 1.0 / self.refresh_hz)
        meta: dict[str, Any] = stats.meta(max_dropped_frames(protocol))
        audio_info: dict[str, Any] | None = None
        if sound is not None:
            audio_onset = self.audio.onset(timeout=0.5) if self.audio is not None else None
            meta["audio_onset_offset"] = None if audio_onset is None else audio_onset - onset
            audio_info = {"status": self.audio.status.to_dict() if self.audio else None,
                          "onset_offset_s": meta["audio_onset_offset"],
                          "predicted_onset_error_s": onset - predicted_onset}
            if audio_onset is None:
                log.warning("trial %d: its sound was not played (%s)", trial.number,
                            self.audio.status.reason if self.audio else "no audio output")
        key_a, key_b = protocol.response.key_a, protocol.response.key_b
        timeline, meta = self.keys.timeline(onset=onset, duration_s=stimulus.duration_s,
                                            key_a=key_a, key_b=key_b, meta=meta)
        self._note({
            "event": "presentation", "trial": trial.number, "backend": self.name,
            "clock": "time.monotonic (CLOCK_MONOTONIC), s", "key_clock": screen.key_clock,
            "fixation_onset": fixation_onset, "stimulus_onset": onset,
            "stimulus_end": end, "refresh_hz": self.refresh_hz,
            "refreshes_per_frame": rpf, "n_refreshes": n_stim,
            "flips_us": [round((f - onset) * 1e6) for f in flips],
            **self.keys.log(onset), "audio": audio_info,
            "frame_stats": {"mean_s": stats.mean_s, "sd_s": stats.sd_s, "max_s": stats.max_s,
                            "dropped": stats.dropped},
        })
        return timeline

    def _note(self, record: Mapping[str, Any]) -> None:
        if self._journal is not None:
            self._journal.note(dict(record))


def max_dropped_frames(protocol) -> int:
    """The protocol's ``presentation.max_dropped_frames`` (0 when the protocol has none)."""
    presentation = getattr(protocol, "presentation", None)
    return int(getattr(presentation, "max_dropped_frames", 0))


def window_factory(context: SessionContext, options: Mapping[str, Any]) -> WindowBackend:
    """``window`` backend factory for :func:`impep.experiments.backends.register_backend`."""
    return WindowBackend(parse_options(WindowOptions, options, "window"))
