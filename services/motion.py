"""Motion detection by frame differencing, and the gate that pauses a sweep (Açıkel & Gökçen §2.2.3).

Açıkel & Gökçen take the first image of the scene as the background and marks the pixels that
differ in later frames; when something moves the measurement pauses "until the environment
is restored". :class:`MotionDetector` does that with OpenCV: greyscale,
Gaussian blur, absolute difference against the background, threshold, dilate, external
contours, and keeps the contours above a minimum area (their bounding boxes are what the
live stream draws).

:class:`MotionGate` adds the hysteresis a robot needs: the sweep pauses after motion in
``pause_after_frames`` consecutive frames (one noisy frame does not stop it), and resumes
only after the scene has been still for ``resume_after_s`` seconds. While the gate is open
and the scene still, the background is refreshed every ``background_refresh_s``, so slow
light changes do not read as motion; it is never refreshed while something moves, so a
person who stops in view is not absorbed into the background until the scene has settled.

When the robot itself drives or turns, every frame differs from the background although
nothing in the scene moves: the daemon tells the gate (:meth:`MotionGate.camera_moved`),
which closes without counting a motion pause and takes a new background once the robot
stands still again.

A camera that fails puts the gate in an explicit UNKNOWN state; the ``on_unknown`` policy
says whether the sweep then pauses (safe: no sample is taken unseen) or continues.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Literal

import cv2
import numpy as np

# OpenCV's stubs type images loosely; uint8 BGR or grey arrays throughout.
Image = np.ndarray[Any, Any]
_DILATE_KERNEL = np.ones((3, 3), np.uint8)
Box = tuple[int, int, int, int]


@dataclass(frozen=True)
class MotionResult:
    moving: bool
    boxes: tuple[Box, ...]
    changed_fraction: float


class MotionDetector:
    """Frame differencing against a background frame.

    :param blur_px: odd Gaussian kernel size.
    :param threshold: grey-level difference (0-255) that counts as changed.
    :param min_area_px: smallest contour that counts as motion (at 320×240).
    """

    def __init__(
        self,
        *,
        blur_px: int = 21,
        threshold: int = 25,
        min_area_px: int = 150,
        dilate_iterations: int = 2,
    ) -> None:
        if blur_px % 2 == 0 or blur_px < 1:
            raise ValueError("blur_px must be a positive odd number")
        self.blur_px = blur_px
        self.threshold = threshold
        self.min_area_px = min_area_px
        self.dilate_iterations = dilate_iterations
        self.background: Image | None = None

    def prepare(self, frame: Image) -> Image:
        grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
        blurred: Image = cv2.GaussianBlur(grey, (self.blur_px, self.blur_px), 0)
        return blurred

    def set_background(self, frame: Image) -> None:
        self.background = self.prepare(frame)

    def detect(self, frame: Image) -> MotionResult:
        """Compare a frame with the background; the first frame becomes the background."""
        grey = self.prepare(frame)
        if self.background is None or self.background.shape != grey.shape:
            self.background = grey
            return MotionResult(False, (), 0.0)
        diff = cv2.absdiff(self.background, grey)
        _, mask = cv2.threshold(diff, self.threshold, 255, cv2.THRESH_BINARY)
        mask = cv2.dilate(mask, _DILATE_KERNEL, iterations=self.dilate_iterations)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        boxes = tuple(
            tuple(int(v) for v in cv2.boundingRect(c))
            for c in contours
            if cv2.contourArea(c) >= self.min_area_px
        )
        fraction = float(np.count_nonzero(mask)) / mask.size
        return MotionResult(bool(boxes), boxes, fraction)  # type: ignore[arg-type]


class GateState(enum.Enum):
    OPEN = "open"  # scene still: the sweep may measure
    PAUSED = "paused"  # something moves, or moved less than resume_after_s ago
    UNKNOWN = "unknown"  # the camera is not delivering frames


@dataclass
class MotionGate:
    """Hysteresis between motion detections and the sweep (times in seconds)."""

    detector: MotionDetector = field(default_factory=MotionDetector)
    pause_after_frames: int = 2
    resume_after_s: float = 1.0
    background_refresh_s: float = 5.0
    camera_timeout_s: float = 2.0
    on_unknown: Literal["pause", "continue"] = "pause"
    state: GateState = GateState.UNKNOWN
    last_boxes: tuple[Box, ...] = ()
    _moving_frames: int = 0
    _last_motion_s: float = -1e9
    _last_frame_s: float | None = None
    _last_refresh_s: float = -1e9
    #: Completed pauses as (start, end) times, and the start of the current one.
    pauses: list[tuple[float, float]] = field(default_factory=list)
    _pause_started_s: float | None = None
    #: Time of the latest frame that showed no motion.
    last_still_s: float = -1e9
    #: Counts motion pauses; with ``motion_since_s`` the sweep finds the samples to drop:
    #: the scene was last known still at ``motion_since_s``, the still frame before the last
    #: one preceding the run of moving frames that caused the latest pause.
    pause_serial: int = 0
    motion_since_s: float = -1e9
    _still_before_run_s: float = -1e9
    _previous_still_s: float = -1e9
    _rewarm: bool = False
    _candidate: bool = False

    @property
    def confirmed_still_s(self) -> float:
        """The latest time the scene is known still: the earlier of the last two still
        frames (the later one alone could be a sliver of an entering person)."""
        return self._previous_still_s

    @property
    def allows_measuring(self) -> bool:
        if self.state is GateState.UNKNOWN:
            return self.on_unknown == "continue"
        return self.state is GateState.OPEN

    def frame(self, image: Image, now_s: float) -> GateState:
        """Feed one camera frame taken at ``now_s``."""
        self._last_frame_s = now_s
        result = self.detector.detect(image)
        self.last_boxes = result.boxes
        if result.moving:
            if self._moving_frames == 0:
                # A person entering shows first as a sliver the detector may not pass: the
                # scene counts as last known still one still frame earlier.
                self._still_before_run_s = self._previous_still_s
            self._moving_frames += 1
            self._last_motion_s = now_s
        else:
            self._moving_frames = 0
            self._previous_still_s = self.last_still_s
            self.last_still_s = now_s
        if self.state is GateState.UNKNOWN or self._rewarm:
            # The first frames after (re)start, or after the camera itself moved: each frame
            # is the candidate background until two in a row agree (a robot rocks a moment
            # after it stops); then the wait for stillness starts.
            if self._rewarm and self._candidate and not result.moving:
                self._rewarm = False
            else:
                self._rewarm = True
            self._candidate = True
            # Warming up is not a motion pause: not recorded in ``pauses``.
            self.detector.set_background(image)
            self._last_refresh_s = now_s
            self._set(GateState.PAUSED, now_s, motion=False)
            self._last_motion_s = now_s
        elif self._moving_frames >= self.pause_after_frames:
            self._set(GateState.PAUSED, now_s, motion=True)
        elif self.state is GateState.PAUSED and now_s - self._last_motion_s >= self.resume_after_s:
            # Still long enough: what the camera sees now is the scene.
            self.detector.set_background(image)
            self._last_refresh_s = now_s
            self._set(GateState.OPEN, now_s)
        elif (
            self.state is GateState.OPEN
            and not result.moving
            and now_s - self._last_refresh_s >= self.background_refresh_s
        ):
            self.detector.set_background(image)
            self._last_refresh_s = now_s
        return self.state

    def camera_moved(self, now_s: float) -> GateState:
        """The camera itself moved (the robot drove or turned): the background no longer
        matches the view. The gate closes without counting a motion pause, and the first
        frame after the robot stops becomes the new background."""
        self._moving_frames = 0
        self._rewarm = True
        self._candidate = False
        self._last_frame_s = now_s
        self._set(GateState.PAUSED, now_s, motion=False)
        return self.state

    def no_frame(self, now_s: float) -> GateState:
        """The camera gave nothing; after ``camera_timeout_s`` without frames, UNKNOWN."""
        if self._last_frame_s is None or now_s - self._last_frame_s >= self.camera_timeout_s:
            self._set(GateState.UNKNOWN, now_s)
        return self.state

    def _set(self, state: GateState, now_s: float, *, motion: bool = False) -> None:
        if state is GateState.PAUSED and motion and self._pause_started_s is None:
            self._pause_started_s = now_s
            self.pause_serial += 1
            self.motion_since_s = self._still_before_run_s
        if state is self.state:
            return
        if state is GateState.OPEN and self._pause_started_s is not None:
            self.pauses.append((self._pause_started_s, now_s))
            self._pause_started_s = None
        self.state = state
