"""The drive base: two motor sides (four wheels, two per side) on gpiozero ``Motor``/``Robot``.

Wiring: an H-bridge (L298N, TB6612, DRV8833) with each side's forward and backward inputs
on GPIO pins; robotd's defaults are left GPIO17/GPIO27, right GPIO22/GPIO23, with PWM on the
direction pins so speed is variable. Enable pins, if the bridge has them and they are not
jumpered high, are optional. Motor power from the battery, never from the Pi.

Speeds are fractions of full PWM, -1 (full reverse) .. 1 (full forward). The drive stops
when it is closed, so a daemon that exits never leaves the robot running.
"""

from __future__ import annotations

import threading
from typing import Any


class DriveBase:
    """Differential drive: :meth:`drive` sets both sides, :meth:`stop` stops them."""

    def __init__(
        self,
        left_forward: int,
        left_backward: int,
        right_forward: int,
        right_backward: int,
        *,
        left_enable: int | None = None,
        right_enable: int | None = None,
        pin_factory: Any = None,
    ) -> None:
        from gpiozero import Motor, Robot

        left = Motor(
            left_forward, left_backward, enable=left_enable, pwm=True, pin_factory=pin_factory
        )
        right = Motor(
            right_forward, right_backward, enable=right_enable, pwm=True, pin_factory=pin_factory
        )
        self._robot = Robot(left=left, right=right, pin_factory=pin_factory)
        self._lock = threading.Lock()
        self.left_speed = 0.0
        self.right_speed = 0.0
        #: Counts commands that set the robot moving: a command shorter than a camera frame
        #: still shows up as a change of this count.
        self.moves = 0

    def drive(self, left: float, right: float) -> None:
        """Set both sides' speeds, each -1..1."""
        for name, value in (("left", left), ("right", right)):
            if not -1.0 <= value <= 1.0:
                raise ValueError(f"{name} motor speed {value} outside -1..1")
        with self._lock:
            self._robot.value = (left, right)
            self.left_speed, self.right_speed = left, right
            if left or right:
                self.moves += 1

    @property
    def is_moving(self) -> bool:
        return self.left_speed != 0.0 or self.right_speed != 0.0

    def stop(self) -> None:
        with self._lock:
            self._robot.stop()
            self.left_speed = self.right_speed = 0.0

    def close(self) -> None:
        self.stop()
        self._robot.close()
