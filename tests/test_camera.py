"""Camera: frames through the VideoCapture interface, failures, reopening with backoff."""

from __future__ import annotations

import os

from drivers.camera import Camera
from drivers.emulated.frames import FrameSourceEmulator, static_scene
from drivers.emulated.timing import ManualTiming


def test_camera_module_sets_the_v4l2_read_timeout_before_cv2() -> None:
    assert os.environ["OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT"].isdigit()


def test_camera_reads_frames_of_the_expected_shape() -> None:
    scene = static_scene(320, 240)
    camera = Camera(lambda: FrameSourceEmulator(lambda _n: scene), shape=(240, 320))
    frames = [camera.read() for _ in range(3)]
    assert all(f is not None for f in frames)
    assert [f.sequence for f in frames if f] == [1, 2, 3]


def test_camera_rejects_wrong_sizes_and_reopens_with_backoff_after_failures() -> None:
    scene = static_scene(320, 240)
    opened: list[FrameSourceEmulator] = []

    def opener() -> FrameSourceEmulator:
        source = FrameSourceEmulator(lambda _n: scene, fail_after=2 if not opened else None)
        opened.append(source)
        return source

    timing = ManualTiming()
    camera = Camera(opener, shape=(240, 320), reopen_after=3, backoff_s=1.0, timing=timing)
    assert camera.read() is not None
    assert camera.read() is not None
    assert [camera.read() for _ in range(3)] == [None, None, None]  # unplugged
    assert opened[0].released
    assert camera.read() is None  # backing off: no reopen yet
    assert len(opened) == 1
    timing.now_s = 1.5
    assert camera.read() is not None  # reopened after the backoff
    assert len(opened) == 2
    assert camera.failed_reads == 3


def test_camera_that_never_opens_backs_off_exponentially() -> None:
    timing = ManualTiming()
    attempts: list[float] = []

    def opener() -> FrameSourceEmulator:
        attempts.append(timing.now_s)
        return FrameSourceEmulator(lambda _n: static_scene(), opened=False)

    camera = Camera(opener, backoff_s=0.5, max_backoff_s=2.0, timing=timing)
    for t in range(0, 80):
        timing.now_s = t / 10
        assert camera.read() is None
    assert attempts[:5] == [0.0, 0.5, 1.5, 3.5, 5.5]


def test_camera_wrong_size_frames_count_as_failures() -> None:
    camera = Camera(
        lambda: FrameSourceEmulator(lambda _n: static_scene(), wrong_size=True), shape=(240, 320)
    )
    assert camera.read() is None
    assert camera.failed_reads == 1
