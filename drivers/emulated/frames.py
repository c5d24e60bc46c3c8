"""A frame source with the ``cv2.VideoCapture`` interface, fed by an injected renderer.

``render(sequence) -> BGR uint8 image`` decides what the camera sees; faults: drop a share
of frames (read fails), fail for good after ``fail_after`` frames (camera unplugged), stall
each read by ``stall_s`` seconds (a wedged V4L2 device), or return frames of a wrong size.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from typing import Any

import numpy as np

Image = np.ndarray[Any, np.dtype[np.uint8]]


def static_scene(width: int = 320, height: int = 240, seed: int = 0) -> Image:
    """A textured still scene: smooth gradient plus fixed noise, so differencing sees texture."""
    rng = np.random.default_rng(seed)
    gradient = np.linspace(40, 200, width, dtype=np.float32)[None, :].repeat(height, axis=0)
    texture = rng.normal(0.0, 12.0, size=(height, width)).astype(np.float32)
    grey = np.clip(gradient + texture, 0, 255).astype(np.uint8)
    return np.stack([grey, grey, grey], axis=-1)


class FrameSourceEmulator:
    """Looks like an opened ``cv2.VideoCapture``."""

    def __init__(
        self,
        render: Callable[[int], Image],
        *,
        drop_probability: float = 0.0,
        fail_after: int | None = None,
        stall_s: float = 0.0,
        wrong_size: bool = False,
        opened: bool = True,
        seed: int = 0,
    ) -> None:
        self.render = render
        self.drop_probability = drop_probability
        self.fail_after = fail_after
        self.stall_s = stall_s
        self.wrong_size = wrong_size
        self.opened = opened
        self._rng = random.Random(seed)
        self.reads = 0
        self.released = False

    def isOpened(self) -> bool:
        return self.opened and not self.released

    def read(self) -> tuple[bool, Image | None]:
        self.reads += 1
        if self.stall_s:
            time.sleep(self.stall_s)
        if not self.isOpened():
            return False, None
        if self.fail_after is not None and self.reads > self.fail_after:
            return False, None
        if self._rng.random() < self.drop_probability:
            return False, None
        image = self.render(self.reads)
        if self.wrong_size:
            image = image[: image.shape[0] // 2]
        return True, image

    def release(self) -> None:
        self.released = True
