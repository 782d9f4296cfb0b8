"""OpenCV stereo cameras: two captures or one side-by-side stream, a real OpenCV file
capture, rectification with a calibration, timeouts, dropped frames, a vanishing device and a
device index that does not open."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from impep.hardware.calibration import ChessboardSpec, calibrate_stereo_points
from impep.hardware.cameras import FrameListCapture, OpenCVStereoCamera
from impep.hardware.interfaces import StereoCamera, StereoFrame
from impep.models.errors import ConfigError, DeviceError


def bgr_frames(n: int, width: int = 64, height: int = 48, base: int = 0):
    frames = []
    for k in range(n):
        img = np.zeros((height, width, 3), np.uint8)
        img[:, :, 0] = (base + k) % 256  # blue channel carries the frame number
        img[:, :, 2] = 200  # red
        frames.append(img)
    return frames


class Factory:
    """capture_factory stand-in: hands out FrameListCaptures per source."""

    def __init__(self, sources: dict):
        self.sources = sources
        self.calls = []

    def __call__(self, source, api):
        self.calls.append((source, api))
        return self.sources[source]


def _grab_all(cam, n, timeout=2.0):
    frames = []
    deadline = time.monotonic() + timeout
    while len(frames) < n and time.monotonic() < deadline:
        frame = cam.grab(timeout=0.2)
        if frame is not None:
            frames.append(frame)
    return frames


def test_two_cameras_give_synchronised_rgb_pairs():
    left, right = FrameListCapture(bgr_frames(5)), FrameListCapture(bgr_frames(5, base=100))
    cam = OpenCVStereoCamera(0, 1, width=64, height=48, queue_frames=8,
                             capture_factory=Factory({0: left, 1: right}))
    assert isinstance(cam, StereoCamera)
    cam.open()
    frames = _grab_all(cam, 5)
    cam.close()
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    f = frames[2]
    assert isinstance(f, StereoFrame) and f.left.shape == (48, 64, 3)
    # RGB order: red channel first, the BGR blue channel (frame number) last
    assert f.left[0, 0].tolist() == [200, 0, 2] and f.right[0, 0].tolist() == [200, 0, 102]
    assert all(b.t >= a.t for a, b in zip(frames, frames[1:], strict=False))
    assert cam.settings["0"]["width"] == 64  # a recording keeps its size; applied values kept


def test_side_by_side_stream_is_split():
    frames = []
    for k in range(3):
        img = np.zeros((48, 128, 3), np.uint8)
        img[:, :64] = 10 + k
        img[:, 64:] = 50 + k
        frames.append(img)
    cam = OpenCVStereoCamera(0, None, side_by_side=True, width=64, height=48, grey=True,
                             queue_frames=4, capture_factory=Factory({0: FrameListCapture(frames)}))
    cam.open()
    got = _grab_all(cam, 3)
    cam.close()
    assert [(int(f.left[0, 0]), int(f.right[0, 0])) for f in got] == [(10, 50), (11, 51),
                                                                      (12, 52)]
    assert got[0].left.shape == (48, 64)


def test_real_opencv_capture_of_a_side_by_side_video(tmp_path):
    """The actual cv2.VideoCapture path, on a file written with cv2.VideoWriter."""
    path = str(tmp_path / "pair.avi")
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (320, 120))
    assert writer.isOpened()
    for k in range(6):
        img = np.zeros((120, 320, 3), np.uint8)
        img[:, :160] = (40 * k) % 256
        img[:, 160:] = 255 - (40 * k) % 256
        writer.write(img)
    writer.release()
    cam = OpenCVStereoCamera(path, None, side_by_side=True, width=160, height=120, grey=True,
                             queue_frames=8)
    cam.open()
    frames = _grab_all(cam, 6)
    # the file ends: queued frames first, then the end is reported as a device error
    with pytest.raises(DeviceError, match="stopped delivering frames"):
        for _ in range(20):
            if cam.grab(timeout=0.5) is None:
                continue
    cam.close()
    assert len(frames) == 6
    means = [(float(f.left.mean()), float(f.right.mean())) for f in frames]
    for k, (lm, rm) in enumerate(means):
        assert lm == pytest.approx((40 * k) % 256, abs=6)  # MJPEG is lossy
        assert rm == pytest.approx(255 - (40 * k) % 256, abs=6)


def test_device_index_that_does_not_open():
    cam = OpenCVStereoCamera(90, 91)  # the real cv2.VideoCapture; no such devices here
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match="camera index 90 did not open"):
        cam.open()
    assert time.monotonic() - t0 < 10.0


class StalledCapture(FrameListCapture):
    """A camera whose grab blocks (OpenCV reads have no timeout)."""

    def __init__(self):
        super().__init__(bgr_frames(1))
        self.release_event = threading.Event()

    def grab(self):
        self.release_event.wait(5.0)
        return False

    def release(self):
        self.release_event.set()
        super().release()


def test_grab_times_out_even_when_opencv_blocks():
    stalled = StalledCapture()
    cam = OpenCVStereoCamera(0, None, side_by_side=True, width=32, height=48,
                             capture_factory=Factory({0: stalled}))
    cam.open()
    t0 = time.monotonic()
    assert cam.grab(timeout=0.1) is None
    assert 0.09 <= time.monotonic() - t0 < 0.5
    assert cam.stats.timeouts == 1
    stalled.release_event.set()
    cam.close()


def test_slow_consumer_drops_oldest_and_counts():
    cam = OpenCVStereoCamera(0, 1, width=64, height=48, queue_frames=2,
                             capture_factory=Factory({0: FrameListCapture(bgr_frames(10)),
                                                      1: FrameListCapture(bgr_frames(10))}))
    cam.open()
    deadline = time.monotonic() + 5.0
    while cam.stats.skipped_packets < 8 and time.monotonic() < deadline:
        time.sleep(0.01)  # the capture thread runs ahead of a consumer that is not reading
    frames = _grab_all(cam, 2)
    cam.close()
    assert [f.index for f in frames] == [8, 9]  # the newest views of the world
    assert cam.stats.skipped_packets == 8


def test_unplug_keeps_queued_frames_then_raises():
    cam = OpenCVStereoCamera(0, 1, width=64, height=48, queue_frames=8,
                             capture_factory=Factory({0: FrameListCapture(bgr_frames(3)),
                                                      1: FrameListCapture(bgr_frames(3))}))
    cam.open()
    time.sleep(0.2)
    got = [cam.grab(timeout=0.5) for _ in range(3)]
    assert [f.index for f in got] == [0, 1, 2]
    with pytest.raises(DeviceError, match="unplugged"):
        cam.grab(timeout=0.5)
    cam.close()


def test_wrong_frame_size_is_a_device_error():
    cam = OpenCVStereoCamera(0, 1, width=640, height=480,
                             capture_factory=Factory({0: FrameListCapture(bgr_frames(2)),
                                                      1: FrameListCapture(bgr_frames(2))}))
    cam.open()
    with pytest.raises(DeviceError, match="delivers 64x48 images, expected 640x480"):
        cam.grab(timeout=1.0)
    cam.close()


def test_configuration_errors():
    with pytest.raises(ConfigError, match="set right=None"):
        OpenCVStereoCamera(0, 1, side_by_side=True)
    with pytest.raises(ConfigError, match="right camera's index"):
        OpenCVStereoCamera(0, None)
    with pytest.raises(DeviceError, match="not open"):
        OpenCVStereoCamera(0, 1).grab(0.1)


def _synthetic_calibration(width=64, height=48):
    spec = ChessboardSpec(5, 4, 0.02)
    k = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    obj = spec.object_points().astype(np.float64)
    rng = np.random.default_rng(0)
    left, right = [], []
    for _ in range(8):
        rvec = rng.uniform(-0.4, 0.4, 3)
        tvec = np.array([rng.uniform(-0.05, 0.02), rng.uniform(-0.04, 0.0), 0.5])
        left.append(cv2.projectPoints(obj, rvec, tvec, k, None)[0].reshape(-1, 2))
        right.append(cv2.projectPoints(obj, rvec, tvec + [-0.1, 0, 0], k, None)[0]
                     .reshape(-1, 2))
    return calibrate_stereo_points(left, right, spec, (width, height))


def test_calibration_rectifies_and_defines_the_camera_model():
    calib = _synthetic_calibration()
    frames = [np.dstack([np.tile(np.arange(64, dtype=np.uint8) * 4, (48, 1))] * 3)] * 2
    cam = OpenCVStereoCamera(0, 1, width=64, height=48, calibration=calib, queue_frames=4,
                             capture_factory=Factory({0: FrameListCapture(frames),
                                                      1: FrameListCapture(frames)}))
    assert cam.camera == calib.camera_model()
    assert cam.camera.baseline_m == pytest.approx(0.1, rel=1e-3)
    cam.open()
    frame = cam.grab(timeout=1.0)
    cam.close()
    expected_left, expected_right = calib.rectify(cv2.cvtColor(frames[0], cv2.COLOR_BGR2RGB),
                                                  cv2.cvtColor(frames[0], cv2.COLOR_BGR2RGB))
    np.testing.assert_array_equal(frame.left, expected_left)
    np.testing.assert_array_equal(frame.right, expected_right)
    with pytest.raises(ConfigError, match="calibration is for 64x48"):
        OpenCVStereoCamera(0, 1, width=640, height=480, calibration=calib)
