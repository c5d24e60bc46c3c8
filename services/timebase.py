"""One time base for everything a user sees: Unix epoch nanoseconds (UTC).

Inside, the daemon runs on the event loop's monotonic clock: intervals, deadlines, and the
``stamp_ns`` inside each recorded reading, which replay relies on. What leaves the daemon
(stream messages, MCAP ``log_time``/``publish_time``) carries epoch time: a reading's
monotonic stamp plus the offset between the two clocks. The offset is read again by
:meth:`TimeBase.sync` (once a second), so robotd follows the system clock when NTP or a
GPS-disciplined chrony corrects it after boot (a Pi has no real-time clock); a step is
logged. The simulator gives a fixed epoch for its virtual clock, so its runs stay
bit-identical.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

log = logging.getLogger("robotd.daemon")

#: A change of the offset larger than this is a clock step (logged), not a slew.
STEP_NS = 500_000_000


class TimeBase:
    """Monotonic nanoseconds to epoch nanoseconds.

    :param monotonic_ns: the clock the daemon runs on (the event loop's, in ns).
    :param epoch_ns: the wall clock; None: the system's (``time.time_ns``). The simulator
        passes its fixed epoch plus virtual time.
    """

    def __init__(
        self, monotonic_ns: Callable[[], int], epoch_ns: Callable[[], int] | None = None
    ) -> None:
        self._monotonic_ns = monotonic_ns
        self._epoch_ns = epoch_ns or time.time_ns
        self.offset_ns = self._epoch_ns() - monotonic_ns()

    def use(self, monotonic_ns: Callable[[], int]) -> None:
        """Run on another monotonic clock from now on (the event loop's, once it runs)."""
        self._monotonic_ns = monotonic_ns
        self.offset_ns = self._epoch_ns() - monotonic_ns()

    def sync(self) -> None:
        """Read the offset again (the wall clock may have been corrected)."""
        offset = self._epoch_ns() - self._monotonic_ns()
        if abs(offset - self.offset_ns) > STEP_NS:
            log.warning("system clock stepped by %+.3f s", (offset - self.offset_ns) / 1e9)
        self.offset_ns = offset

    def monotonic_ns(self) -> int:
        """Now on the daemon's clock."""
        return self._monotonic_ns()

    def epoch_ns(self, monotonic_ns: int) -> int:
        """The epoch time of a monotonic stamp."""
        return monotonic_ns + self.offset_ns

    def now_ns(self) -> int:
        return self.epoch_ns(self.monotonic_ns())
