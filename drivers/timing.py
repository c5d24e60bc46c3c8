"""The one seam through which drivers see time: monotonic seconds, sleeping, waiting.

On the robot this is the system clock (:data:`SYSTEM`). The simulator passes a virtual
timing whose ``sleep`` advances simulated time instead of waiting, so a driver that polls a
busy bit or waits for an echo behaves exactly as on the robot, deterministically and
faster than real time.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Timing(Protocol):
    def monotonic(self) -> float:
        """Seconds on a clock that never goes back."""
        ...

    def sleep(self, seconds: float) -> None: ...

    def wait(self, event: threading.Event, timeout: float) -> bool:
        """Wait for ``event`` at most ``timeout`` seconds; True if it is set."""
        ...


class SystemTiming:
    def monotonic(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)

    def wait(self, event: threading.Event, timeout: float) -> bool:
        return event.wait(max(0.0, timeout))


SYSTEM: Timing = SystemTiming()


def monotonic_ns(timing: Timing) -> int:
    return int(timing.monotonic() * 1e9)
