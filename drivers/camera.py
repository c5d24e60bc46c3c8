"""Camera frames for the motion gate: OpenCV ``VideoCapture``, or Picamera2 when present.

Which to use: a USB (UVC) webcam works through OpenCV's V4L2 backend on any Linux; a CSI
camera module on Raspberry Pi OS Bullseye/Bookworm is driven by libcamera, which OpenCV's
wheel cannot use (``isOpened()`` is true but every read fails), so robotd uses Picamera2
for it when ``picamera2`` can be imported (``sudo apt install python3-picamera2``; a venv
needs ``--system-site-packages`` to see it). Neither is required off the Pi.

Blocking: a stalled V4L2 device blocks each ``read()`` for ``OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT``
seconds (10 by default), which OpenCV reads when ``cv2`` is first imported: this module sets
it (to :data:`READ_TIMEOUT_S`) before importing cv2, unless the environment already does.
Reads still belong on a worker thread, never on the event loop.

Failures: a failed read, or a frame of the wrong shape, counts; after ``reopen_after``
failures in a row the device is released and reopened with exponential backoff (a USB
camera re-plugged may come back), capped at ``max_backoff_s``.

Frames are BGR ``uint8`` arrays (height, width, 3), as OpenCV delivers them.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

#: Longest a blocked V4L2 read may take, seconds (OpenCV wants whole seconds).
READ_TIMEOUT_S = 2
os.environ.setdefault("OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT", str(READ_TIMEOUT_S))

import cv2  # noqa: E402 - after the timeout variable, on purpose
import numpy as np  # noqa: E402

from drivers.timing import SYSTEM, Timing, monotonic_ns  # noqa: E402

log = logging.getLogger("robotd.camera")


class FrameSource(Protocol):
    """What :class:`Camera` reads from: the ``cv2.VideoCapture`` interface."""

    def isOpened(self) -> bool: ...

    def read(self) -> tuple[bool, Any]: ...

    def release(self) -> None: ...


@dataclass(frozen=True)
class Frame:
    stamp_ns: int
    image: np.ndarray[Any, np.dtype[np.uint8]]
    sequence: int


class _Picamera2Source:
    """Picamera2 behind the VideoCapture interface (BGR frames of the requested size)."""

    def __init__(self, width: int, height: int) -> None:
        from picamera2 import Picamera2  # type: ignore[import-not-found]

        self._camera = Picamera2()
        config = self._camera.create_video_configuration(
            main={"size": (width, height), "format": "RGB888"}  # BGR order in memory
        )
        self._camera.configure(config)
        self._camera.start()

    def isOpened(self) -> bool:
        return True

    def read(self) -> tuple[bool, Any]:
        return True, self._camera.capture_array("main")

    def release(self) -> None:
        self._camera.stop()
        self._camera.close()


def open_capture(device: int | str, width: int, height: int, backend: str = "auto") -> FrameSource:
    """Open the real camera.

    :param device: V4L2 index (0) or a path (``/dev/v4l/by-id/...`` survives re-plugging).
    :param backend: ``"opencv"``, ``"picamera2"``, or ``"auto"`` (Picamera2 if importable).
    """
    if backend in ("auto", "picamera2"):
        try:
            return _Picamera2Source(width, height)
        except ImportError:
            if backend == "picamera2":
                raise
    capture = cv2.VideoCapture(device, cv2.CAP_V4L2)
    capture.set(cv2.CAP_PROP_FRAME_WIDTH, width)
    capture.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
    return capture


class Camera:
    """Frames with bounded failure handling.

    :param opener: returns a fresh :class:`FrameSource` (the real camera, or an emulator).
    :param shape: expected ``(height, width)``; frames of another size are rejected
        (a timed-out read may still report success with a stale or empty buffer).
    """

    def __init__(
        self,
        opener: Callable[[], FrameSource],
        *,
        shape: tuple[int, int] | None = None,
        reopen_after: int = 3,
        backoff_s: float = 0.5,
        max_backoff_s: float = 30.0,
        timing: Timing = SYSTEM,
    ) -> None:
        self._opener = opener
        self.shape = shape
        self.reopen_after = reopen_after
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self._clock = timing.monotonic
        self.timing = timing
        self._source: FrameSource | None = None
        self._failures_in_row = 0
        self._next_open = 0.0
        self._current_backoff = backoff_s
        self.sequence = 0
        #: Failed reads, reopen attempts and rejected frames, counted.
        self.failed_reads = 0
        self.reopens = 0

    def _ensure_open(self) -> FrameSource | None:
        if self._source is not None:
            return self._source
        if self._clock() < self._next_open:
            return None
        self.reopens += 1
        try:
            source = self._opener()
        except Exception as exc:  # an opener may raise anything its library raises
            log.warning("camera open failed error=%s", type(exc).__name__)
            source = None
        if source is None or not source.isOpened():
            self._next_open = self._clock() + self._current_backoff
            self._current_backoff = min(self.max_backoff_s, self._current_backoff * 2)
            return None
        self._source = source
        return source

    def read(self) -> Frame | None:
        """One frame, or None if none could be had right now (never raises)."""
        source = self._ensure_open()
        if source is None:
            return None
        try:
            ok, image = source.read()
        except cv2.error:
            ok, image = False, None
        if ok and image is not None and self._shape_ok(image):
            self._failures_in_row = 0
            self._current_backoff = self.backoff_s
            self.sequence += 1
            return Frame(monotonic_ns(self.timing), image, self.sequence)
        self.failed_reads += 1
        self._failures_in_row += 1
        if self._failures_in_row >= self.reopen_after:
            log.warning("camera reads failing count=%d action=reopen", self._failures_in_row)
            self.close()
            self._failures_in_row = 0
            self._next_open = self._clock() + self._current_backoff
        return None

    def _shape_ok(self, image: Any) -> bool:
        if not isinstance(image, np.ndarray) or image.ndim != 3 or image.size == 0:
            return False
        return self.shape is None or tuple(image.shape[:2]) == self.shape

    def close(self) -> None:
        if self._source is not None:
            try:
                self._source.release()
            finally:
                self._source = None
