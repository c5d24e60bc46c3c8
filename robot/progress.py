"""Progress of a mission, for whoever runs robotd by hand (``robotd run`` and ``robotd sim``).

On a terminal: one line redrawn in place, a bar and the counts; otherwise (journald, a
pipe) a log line every ``every_s`` seconds, so a service's journal is not flooded.
"""

from __future__ import annotations

import asyncio
import logging
import sys
import time

from robot.daemon import Daemon

log = logging.getLogger("robotd.progress")


class Progress:
    """A progress bar on a terminal; a log line every ``every_s`` seconds otherwise."""

    def __init__(self, daemon: Daemon, stations: int, *, every_s: float = 10.0) -> None:
        self.daemon, self.stations, self.every_s = daemon, stations, every_s
        self.tty = sys.stderr.isatty()
        self._last = time.monotonic()

    async def run(self) -> None:
        while True:
            self.show()
            await asyncio.sleep(0.5)

    def show(self, final: bool = False) -> None:
        status = self.daemon.status()
        done, total = status["steps_done"], max(status["steps_total"], 1)
        station = max(status["station"], 1)
        fraction = ((station - 1) + done / total) / self.stations
        text = (
            f"station {station}/{self.stations} step {done}/{total} points {status['points']} "
            f"pauses {status['pauses']} gate {status['motion_gate']}"
        )
        if self.tty:
            bar = "#" * int(fraction * 30)
            sys.stderr.write(f"\r[{bar:<30}] {fraction * 100:5.1f}% {text}   ")
            if final:
                sys.stderr.write("\n")
            sys.stderr.flush()
        elif final or time.monotonic() - self._last >= self.every_s:
            self._last = time.monotonic()
            log.info("progress %.0f%% %s", fraction * 100, text.replace(" ", "_", 0))
