"""One worker per bus or device: blocking calls never run on the event loop.

On the robot each bus (I2C, the GPS serial port, the camera, the ultrasonics' GPIO timing)
gets one worker thread, which also serialises that bus, and every call is awaited under a
timeout so a wedged device cannot stop the loop. In the simulator the emulated devices
never block and time is virtual, so the same calls run inline, in order: that is what makes
a simulated run deterministic.

Each worker remembers when its last call finished (``last_progress_s``), which the systemd
watchdog uses to tell a working daemon from one whose I2C worker hangs.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

from drivers.errors import SensorTimeout

log = logging.getLogger("robotd.daemon")

_T = TypeVar("_T")


class DeviceWorker:
    """One daemon thread that runs one device's blocking calls in order (or inline).

    A daemon thread, not a ThreadPoolExecutor: the executor's threads are joined at
    interpreter exit, so one wedged ioctl would hang even a SIGTERM shutdown.
    """

    def __init__(self, name: str, *, inline: bool = False, timeout_s: float = 5.0) -> None:
        self.name = name
        self.inline = inline
        self.timeout_s = timeout_s
        self.calls = 0
        self.busy = False
        #: time.monotonic() when the current call started, and when the last one returned.
        self.call_started_s = 0.0
        self.last_progress_s = time.monotonic()
        self._queue: queue.SimpleQueue[
            tuple[Callable[..., Any], tuple[Any, ...], asyncio.Future[Any]] | None
        ] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        if not inline:
            self._thread = threading.Thread(target=self._serve, name=f"robotd-{name}", daemon=True)
            self._thread.start()

    def _serve(self) -> None:
        while (job := self._queue.get()) is not None:
            fn, args, future = job
            loop = future.get_loop()
            # The thread keeps the books: a call that outlives its caller's timeout is
            # still stuck here, and the watchdog must see that.
            self.call_started_s = time.monotonic()
            self.busy = True
            try:
                result: Any = fn(*args)
                error: BaseException | None = None
            except BaseException as exc:  # handed to the awaiting task, whatever it is
                result, error = None, exc
            finally:
                self.busy = False
                self.last_progress_s = time.monotonic()
            # The loop may be gone (shutdown while this call ran): nobody waits any more.
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(_settle, future, result, error)

    def stuck_for(self, now: float | None = None) -> float:
        """How long the current call has been running (0 when idle)."""
        if not self.busy:
            return 0.0
        return (time.monotonic() if now is None else now) - self.call_started_s

    async def call(self, fn: Callable[..., _T], *args: Any) -> _T:
        self.calls += 1
        if self._thread is None:
            self.call_started_s = time.monotonic()
            self.busy = True
            try:
                return fn(*args)
            finally:
                self.busy = False
                self.last_progress_s = time.monotonic()
        future: asyncio.Future[_T] = asyncio.get_running_loop().create_future()
        self._queue.put((fn, args, future))
        try:
            # Not asyncio.wait_for: on 3.11 it can swallow a cancellation that arrives as the
            # call completes (gh-86296), and a task that ignores its cancel hangs shutdown.
            async with asyncio.timeout(self.timeout_s):
                return await future
        except TimeoutError:
            raise SensorTimeout(
                f"{self.name} worker: call did not return within {self.timeout_s:g} s",
                part=self.name,
            ) from None

    def close(self, timeout_s: float = 1.0) -> None:
        """Stop the thread after its current call; waits up to ``timeout_s`` for it, so the
        device can be closed after this without pulling it from under a running call (a
        wedged call is left to the process's exit: the thread is a daemon)."""
        if self._thread is not None:
            self._queue.put(None)
            if self._thread is not threading.current_thread():
                self._thread.join(timeout_s)


async def off_loop(fn: Callable[..., _T], *args: Any) -> _T:
    """``fn(*args)`` in a thread, awaited: for long pure work (writing outputs, rendering
    pictures) that must not stall the loop. On a simulated clock (a loop with
    ``hold_clock``, :mod:`robot.sim.clock`) simulated time stands still until it returns,
    so the run stays deterministic."""
    loop = asyncio.get_running_loop()
    hold = getattr(loop, "hold_clock", None)
    with hold() if hold is not None else contextlib.nullcontext():
        return await asyncio.to_thread(fn, *args)


def _settle(future: asyncio.Future[Any], result: Any, error: BaseException | None) -> None:
    if future.done():  # the awaiting task was cancelled or timed out meanwhile
        return
    if error is not None:
        future.set_exception(error)
    else:
        future.set_result(result)


class LoopWatch:
    """The loop-lag monitor: a probe that should wake after ``probe_s`` wakes late by as
    long as something held the loop; stalls over ``log_s`` are logged.

    The simulator's loop times each of its callbacks itself (``longest_stall_s``, see
    :mod:`robot.sim.clock`): a probe task there would reorder a simulated run, so
    :meth:`needed` says whether to run :meth:`run` at all.
    """

    def __init__(self, *, probe_s: float = 0.05, log_s: float = 0.1) -> None:
        self.probe_s, self.log_s = probe_s, log_s
        self._worst_s = 0.0

    @staticmethod
    def needed(loop: asyncio.AbstractEventLoop) -> bool:
        return not hasattr(loop, "longest_stall_s")

    @property
    def worst_s(self) -> float:
        """The event loop's longest stall so far, in seconds."""
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            return self._worst_s
        return max(self._worst_s, float(getattr(loop, "longest_stall_s", 0.0)))

    async def run(self) -> None:
        last = time.monotonic()
        while True:
            await asyncio.sleep(self.probe_s)
            now = time.monotonic()
            lag = max(0.0, now - last - self.probe_s)
            last = now
            self._worst_s = max(self._worst_s, lag)
            if lag > self.log_s:
                log.warning("event loop stalled lag_ms=%.0f", lag * 1e3)
