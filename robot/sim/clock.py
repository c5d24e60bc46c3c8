"""Simulated time: an asyncio event loop whose clock jumps to the next timer.

``VirtualTimeLoop.time()`` is simulated seconds. When no callback is ready, the loop would
normally sleep in ``select()`` until the next timer; here the selector checks for real
events without waiting and, if there are none, advances simulated time to that timer at
once. Every ``asyncio.sleep`` of every task therefore runs in simulated time, in the order
the timers fall, and the run is deterministic for a given seed: nothing waits for the wall
clock. Real events (a signal, a thread finishing) still wake the loop.

Drivers called inline on the loop see the same clock through :class:`VirtualTiming`, whose
``sleep`` advances simulated time: a driver busy-polling for 4 ms occupies 4 ms of
simulated time, as a blocking call occupies the real one.
"""

from __future__ import annotations

import asyncio
import selectors
from typing import Any

from drivers.emulated.timing import ManualTiming


class _JumpingSelector(selectors.DefaultSelector):
    def __init__(self) -> None:
        super().__init__()
        self.loop: VirtualTimeLoop | None = None

    def select(self, timeout: float | None = None) -> list[Any]:
        ready: list[Any] = super().select(0)
        if ready or timeout == 0:
            return ready
        if timeout is None or self.loop is None:
            # Nothing scheduled: only a real event (signal, thread) can make progress.
            return list(super().select(timeout))
        self.loop.advance(timeout)
        return []


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    def __init__(self, start_s: float = 0.0) -> None:
        selector = _JumpingSelector()
        super().__init__(selector)
        selector.loop = self
        self._now = start_s

    def time(self) -> float:
        return self._now

    def advance(self, seconds: float) -> None:
        if seconds > 0:
            self._now += seconds


class VirtualTiming(ManualTiming):
    """:class:`drivers.timing.Timing` on a :class:`VirtualTimeLoop`'s clock (``wait`` as
    :class:`ManualTiming`'s: an unset event costs its whole timeout)."""

    def __init__(self, loop: VirtualTimeLoop) -> None:
        self.loop = loop

    def monotonic(self) -> float:
        return self.loop.time()

    def sleep(self, seconds: float) -> None:
        self.loop.advance(seconds)
