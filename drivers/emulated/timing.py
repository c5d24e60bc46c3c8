"""Manual time for tests and the simulator: ``sleep`` advances the clock instead of waiting."""

from __future__ import annotations

import threading


class ManualTiming:
    """A clock that moves only when told: ``sleep(s)`` and ``wait(event, s)`` add time.

    A wait on an event that is not set advances the clock by the whole timeout, as a real
    wait that runs out would take it.
    """

    def __init__(self, start_s: float = 0.0) -> None:
        self.now_s = start_s

    def monotonic(self) -> float:
        return self.now_s

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            self.now_s += seconds

    def wait(self, event: threading.Event, timeout: float) -> bool:
        if event.is_set():
            return True
        self.sleep(timeout)
        return event.is_set()
