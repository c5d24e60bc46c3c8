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
import contextlib
import contextvars
import selectors
import time
from collections.abc import Callable, Iterator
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
        if self.loop is not None and self.loop.holds:
            # Work is running in a thread (see hold_clock): wait for it in real time, and
            # let no simulated time pass meanwhile.
            real = 0.05 if timeout is None else min(timeout, 0.05)
            return list(super().select(real))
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
        #: Jobs running in threads while simulated time stands still (see hold_clock).
        self.holds = 0
        #: The longest real time one callback (a task's step, a timer) held the loop: the
        #: loop's worst stall, measured here rather than by a probe task of the daemon's,
        #: which would change the order of a simulated run's callbacks.
        self.longest_stall_s = 0.0
        #: What that callback was (a task's name and where its coroutine stood).
        self.longest_stall_what = ""

    def time(self) -> float:
        return self._now

    # Every callback runs through _timed (call_later goes through call_at). One Python call
    # more per callback; the order of callbacks is unchanged.
    def call_soon(  # type: ignore[override]
        self,
        callback: Callable[..., object],
        *args: Any,
        context: contextvars.Context | None = None,
    ) -> asyncio.Handle:
        return super().call_soon(self._timed, callback, *args, context=context)

    def call_at(  # type: ignore[override]
        self,
        when: float,
        callback: Callable[..., object],
        *args: Any,
        context: contextvars.Context | None = None,
    ) -> asyncio.TimerHandle:
        return super().call_at(when, self._timed, callback, *args, context=context)

    def _timed(self, callback: Callable[..., object], *args: Any) -> None:
        started = time.perf_counter()
        try:
            callback(*args)
        finally:
            held = time.perf_counter() - started
            if held > self.longest_stall_s:
                self.longest_stall_s = held
                self.longest_stall_what = _describe(callback)

    @contextlib.contextmanager
    def hold_clock(self) -> Iterator[None]:
        """Simulated time stands still inside: a job handed to a thread (writing the outputs)
        takes no simulated time, however long it takes in real time, so a run stays the same
        for a seed while the loop keeps serving real events."""
        self.holds += 1
        try:
            yield
        finally:
            self.holds -= 1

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


def _describe(callback: Callable[..., object]) -> str:
    """A task step as its task's name and the line its coroutine stopped at; else the
    callback's own name."""
    task = getattr(callback, "__self__", None)
    if isinstance(task, asyncio.Task):
        frame = task.get_coro().cr_frame  # type: ignore[union-attr]
        where = (
            f" at {frame.f_code.co_filename.rsplit('/', 1)[-1]}:{frame.f_lineno}" if frame else ""
        )
        return f"task {task.get_name()}{where}"
    return getattr(callback, "__qualname__", repr(callback))
