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
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

from drivers.errors import SensorTimeout

_T = TypeVar("_T")


class DeviceWorker:
    def __init__(self, name: str, *, inline: bool = False, timeout_s: float = 5.0) -> None:
        self.name = name
        self.inline = inline
        self.timeout_s = timeout_s
        self._executor = (
            None
            if inline
            else ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"robotd-{name}")
        )
        self.calls = 0
        self.busy = False
        #: time.monotonic() when the last call returned (or raised).
        self.last_progress_s = time.monotonic()

    async def call(self, fn: Callable[..., _T], *args: Any) -> _T:
        self.calls += 1
        self.busy = True
        try:
            if self._executor is None:
                return fn(*args)
            loop = asyncio.get_running_loop()
            future = loop.run_in_executor(self._executor, fn, *args)
            try:
                # Not asyncio.wait_for: on 3.11 it can swallow a cancellation that arrives as
                # the call completes (gh-86296), and a task that ignores its cancel hangs the
                # daemon's shutdown.
                async with asyncio.timeout(self.timeout_s):
                    return await future
            except TimeoutError:
                raise SensorTimeout(
                    f"{self.name} worker: call did not return within {self.timeout_s:g} s",
                    part=self.name,
                ) from None
        finally:
            self.busy = False
            self.last_progress_s = time.monotonic()

    def close(self) -> None:
        if self._executor is not None:
            # Never wait for a wedged call at shutdown: cancel what is queued and go.
            self._executor.shutdown(wait=False, cancel_futures=True)
