"""Stereo cameras through OpenCV ``VideoCapture``: two devices or one side-by-side stream.

The IMPEP head's stereovision pair (thesis sec. 2.2.1; 640x480 images processed at up to
40 Hz, sec. 4.2.1) delivers :class:`impep.hardware.interfaces.StereoFrame` objects: both images
grabbed at (nearly) the same instant, rectified with the stereo calibration
(:mod:`impep.hardware.calibration`) so that they obey
:class:`impep.models.camera.StereoCameraModel`,
timestamped on the host clock. A camera pair is either two capture devices (``left=0,
right=1``) or one device delivering both views side by side in one image (many USB stereo
cameras), or a video file (replay).

Capture runs on a background thread that calls ``grab`` on both captures back to back (so
the two exposures are as close in time as the backend allows) and then ``retrieve``; frames
wait in a short queue. :meth:`OpenCVStereoCamera.grab` therefore never blocks longer than its
``timeout``, even though OpenCV's own reads have no timeout. When the consumer falls behind,
the oldest frame is dropped and counted (``stats.skipped_packets``): the perception loop wants
the newest view of the world. A device that stops delivering (unplugged) ends the thread; the
frames already queued are still returned, then :meth:`~OpenCVStereoCamera.grab` raises
:class:`impep.models.errors.DeviceError`.

Examples
--------
>>> import numpy as np
>>> frames = [np.full((4, 8, 3), k, np.uint8) for k in range(3)]
>>> cam = OpenCVStereoCamera(0, None, side_by_side=True, width=4, height=4, queue_frames=3,
...                          capture_factory=lambda *a: FrameListCapture(frames))
>>> cam.open()
>>> frame = cam.grab(timeout=1.0)
>>> frame.left.shape, frame.index
((4, 4, 3), 0)
>>> cam.close()
"""

from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Callable, Sequence
from typing import Any

import cv2
import numpy as np

from impep.models.camera import StereoCameraModel
from impep.models.errors import ConfigError, DeviceError, check_range

from .calibration import StereoCalibration
from .interfaces import Clock, DeviceInfo, DeviceStats, StereoFrame
from .timing import MonotonicClock

__all__ = ["FrameListCapture", "OpenCVStereoCamera"]

log = logging.getLogger(__name__)

# Consecutive failed grabs after which a device counts as gone.
_MAX_FAILED_GRABS = 10


class FrameListCapture:
    """A ``cv2.VideoCapture`` stand-in that plays a list of BGR frames (for tests and replay).

    Implements the subset the driver uses: ``isOpened``, ``grab``, ``retrieve``, ``read``,
    ``set``, ``get``, ``release``. After the last frame, ``grab`` returns False (like an
    unplugged device or the end of a file).
    """

    def __init__(self, frames: Sequence[np.ndarray], *, fps: float = 30.0) -> None:
        self._frames = list(frames)
        self._next = 0
        self._current: np.ndarray | None = None
        self._props: dict[int, float] = {cv2.CAP_PROP_FPS: fps}
        if self._frames:
            h, w = self._frames[0].shape[:2]
            self._props[cv2.CAP_PROP_FRAME_WIDTH] = w
            self._props[cv2.CAP_PROP_FRAME_HEIGHT] = h
        self._open = True

    def isOpened(self) -> bool:  # noqa: N802 - OpenCV's name
        return self._open

    def grab(self) -> bool:
        if not self._open or self._next >= len(self._frames):
            return False
        self._current = self._frames[self._next]
        self._next += 1
        return True

    def retrieve(self) -> tuple[bool, np.ndarray | None]:
        if self._current is None:
            return False, None
        return True, self._current.copy()

    def read(self) -> tuple[bool, np.ndarray | None]:
        return self.retrieve() if self.grab() else (False, None)

    def set(self, prop: int, value: float) -> bool:
        if prop in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT):
            return False  # a recording has the size it has
        self._props[prop] = value
        return True

    def get(self, prop: int) -> float:
        return float(self._props.get(prop, 0.0))

    def release(self) -> None:
        self._open = False


class OpenCVStereoCamera:
    """A stereo pair read through OpenCV (implements :class:`StereoCamera`).

    Parameters
    ----------
    left : int or str
        Device index (``/dev/video<left>``) or a URL/file of the left camera, or of the
        side-by-side stream.
    right : int or str or None
        The right camera; None with ``side_by_side=True``.
    side_by_side : bool
        One stream whose images hold the left view in the left half and the right view in
        the right half.
    width, height : int
        Size of *one* view in pixels (a side-by-side stream is requested at ``2 * width``).
    fps : float
        Requested frame rate (the backend may refuse; the applied value is in ``settings``).
    exposure : float or None
        Requested exposure (backend units; for V4L2, 100 us steps with auto-exposure off);
        None keeps the camera's automatic exposure.
    calibration : StereoCalibration or None
        Rectifies each pair and defines ``camera``; without it the images are passed through
        and ``camera`` is a nominal model (uncalibrated; depth from it is approximate).
    grey : bool
        Deliver grey images instead of RGB.
    queue_frames : int
        Frames buffered between the capture thread and :meth:`grab`.
    api_preference : int
        OpenCV backend (``cv2.CAP_V4L2``, ``cv2.CAP_FFMPEG``, ...); any by default.
    capture_factory : callable or None
        ``(source, api_preference) -> VideoCapture``; ``cv2.VideoCapture`` when None.
    clock : Clock or None
        Host clock for frame times.

    Attributes
    ----------
    settings : dict
        What the backend actually applied (width, height, fps, exposure) per capture.
    stats : DeviceStats
        ``samples`` (pairs grabbed), ``skipped_packets`` (pairs dropped because the consumer
        was slower or a retrieve failed), ``timeouts``.
    """

    def __init__(self, left: int | str = 0, right: int | str | None = 1, *,
                 side_by_side: bool = False, width: int = 640, height: int = 480,
                 fps: float = 30.0, exposure: float | None = None,
                 calibration: StereoCalibration | None = None, grey: bool = False,
                 queue_frames: int = 2, api_preference: int = cv2.CAP_ANY,
                 capture_factory: Callable[..., Any] | None = None,
                 clock: Clock | None = None) -> None:
        if side_by_side and right is not None:
            raise ConfigError("side_by_side=True reads one stream; set right=None")
        if not side_by_side and right is None:
            raise ConfigError("give the right camera's index, or side_by_side=True")
        check_range("width", width, low=1)
        check_range("height", height, low=1)
        check_range("fps", fps, low=0.0, low_inclusive=False)
        check_range("queue_frames", queue_frames, low=1)
        if calibration is not None and tuple(calibration.image_size) != (width, height):
            raise ConfigError(f"the calibration is for {calibration.image_size[0]}x"
                              f"{calibration.image_size[1]} images, the cameras are set to "
                              f"{width}x{height}")
        self.sources = (left,) if side_by_side else (left, right)
        self.side_by_side = side_by_side
        self.width, self.height = int(width), int(height)
        self.rate_hz = float(fps)
        self.exposure = exposure
        self.calibration = calibration
        self.camera = (calibration.camera_model() if calibration is not None
                       else StereoCameraModel(width=self.width, height=self.height))
        self.grey = bool(grey)
        self.api_preference = api_preference
        self._factory = capture_factory or cv2.VideoCapture
        self.clock = clock or MonotonicClock()
        self.settings: dict[str, dict[str, float]] = {}
        self.stats = DeviceStats()
        address = "+".join(str(s) for s in self.sources)
        self.info = DeviceInfo(kind="stereo", driver="opencv", address=address,
                               description=("side-by-side " if side_by_side else "")
                               + "stereo pair" + ("" if calibration else " (uncalibrated)"))
        self._captures: list[Any] = []
        self._queue: collections.deque[StereoFrame] = collections.deque(maxlen=int(queue_frames))
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self._running = False
        self._error: DeviceError | None = None
        self._index = 0

    def _name(self) -> str:
        return f"stereo {self.info.address}"

    # -- life cycle
    def open(self) -> None:
        """Open the capture(s), apply the settings, start the capture thread.

        Raises
        ------
        DeviceError
            If a device does not open (no such index, in use, or no permission).
        """
        if self._thread is not None:
            return
        view_width = self.width * (2 if self.side_by_side else 1)
        for source in self.sources:
            cap = self._factory(source, self.api_preference)
            if cap is None or not cap.isOpened():
                self._release()
                kind = "index" if isinstance(source, int) else "source"
                raise DeviceError(
                    f"camera {kind} {source!r} did not open: no such device, in use by another "
                    "program, or no permission (is the user in the 'video' group? "
                    "`v4l2-ctl --list-devices` lists cameras)", device=self._name())
            self._captures.append(cap)
            self.settings[str(source)] = self._apply(cap, view_width)
        self._running = True
        self._error = None
        self._thread = threading.Thread(target=self._run, name="impep-stereo-capture",
                                        daemon=True)
        self._thread.start()

    def _apply(self, cap: Any, width: int) -> dict[str, float]:
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        cap.set(cv2.CAP_PROP_FPS, self.rate_hz)
        if self.exposure is not None:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)  # V4L2: manual exposure mode
            cap.set(cv2.CAP_PROP_EXPOSURE, float(self.exposure))
        applied = {"width": cap.get(cv2.CAP_PROP_FRAME_WIDTH),
                   "height": cap.get(cv2.CAP_PROP_FRAME_HEIGHT),
                   "fps": cap.get(cv2.CAP_PROP_FPS),
                   "exposure": cap.get(cv2.CAP_PROP_EXPOSURE)}
        if applied["fps"] and abs(applied["fps"] - self.rate_hz) > 0.5:
            log.warning("camera runs at %.1f fps, %.1f requested", applied["fps"], self.rate_hz)
        return applied

    def close(self) -> None:
        """Stop the thread and release the devices; safe to call twice."""
        self._running = False
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=2.0)
        self._release()
        with self._cond:
            self._queue.clear()

    def _release(self) -> None:
        for cap in self._captures:
            try:
                cap.release()
            except Exception:  # noqa: BLE001
                pass
        self._captures = []

    # -- capture thread
    def _run(self) -> None:
        failures = 0
        while self._running:
            try:
                ok = all([cap.grab() for cap in self._captures])  # grab all before retrieving
                t = self.clock.now()
                images = [cap.retrieve() for cap in self._captures] if ok else []
            except cv2.error as exc:
                ok, images = False, []
                log.warning("OpenCV capture error: %s", exc)
            if not ok:
                failures += 1
                if failures >= _MAX_FAILED_GRABS:
                    self._fail(DeviceError(
                        f"the camera stopped delivering frames ({failures} failed grabs): "
                        "unplugged, or the stream ended; frames grabbed before are kept",
                        device=self._name()))
                    return
                continue
            failures = 0
            if not all(ok_ for ok_, _ in images):
                with self._cond:
                    self.stats.skipped_packets += 1
                continue
            try:
                frame = self._frame(t, [img for _, img in images])
            except DeviceError as exc:
                self._fail(exc)
                return
            with self._cond:
                if len(self._queue) == self._queue.maxlen:
                    self.stats.skipped_packets += 1  # the oldest frame is dropped
                self._queue.append(frame)
                self._cond.notify_all()

    def _fail(self, error: DeviceError) -> None:
        with self._cond:
            self._error = error
            self._running = False
            self._cond.notify_all()

    def _frame(self, t: float, images: list[np.ndarray]) -> StereoFrame:
        if self.side_by_side:
            full = images[0]
            if full.shape[1] != 2 * self.width or full.shape[0] != self.height:
                raise DeviceError(f"side-by-side stream delivers {full.shape[1]}x"
                                  f"{full.shape[0]} images, expected {2 * self.width}x"
                                  f"{self.height}", device=self._name())
            left, right = full[:, : self.width], full[:, self.width :]
        else:
            left, right = images
            for side, image in (("left", left), ("right", right)):
                if image.shape[:2] != (self.height, self.width):
                    raise DeviceError(f"{side} camera delivers {image.shape[1]}x"
                                      f"{image.shape[0]} images, expected {self.width}x"
                                      f"{self.height}", device=self._name())
        left, right = self._convert(left), self._convert(right)
        if self.calibration is not None:
            left, right = self.calibration.rectify(left, right)
        frame = StereoFrame(t=t, left=left, right=right, index=self._index)
        self._index += 1
        return frame

    def _convert(self, bgr: np.ndarray) -> np.ndarray:
        if bgr.ndim == 2:
            return bgr if self.grey else cv2.cvtColor(bgr, cv2.COLOR_GRAY2RGB)
        code = cv2.COLOR_BGR2GRAY if self.grey else cv2.COLOR_BGR2RGB
        return np.ascontiguousarray(cv2.cvtColor(bgr, code))

    # -- StereoCamera
    def grab(self, timeout: float) -> StereoFrame | None:
        """The next frame, or None when none arrived within ``timeout`` seconds.

        Raises
        ------
        DeviceError
            When the device failed and every frame grabbed before the failure was returned.
        """
        check_range("timeout", timeout, low=0.0)
        with self._cond:
            if not self._queue and self._error is None:
                if self._thread is None:
                    raise DeviceError("the cameras are not open; call open() first",
                                      device=self._name())
                self._cond.wait_for(lambda: self._queue or self._error is not None,
                                    timeout=float(timeout))
            if self._queue:
                self.stats.samples += 1
                return self._queue.popleft()
            if self._error is not None:
                raise self._error
            self.stats.timeouts += 1
            return None
