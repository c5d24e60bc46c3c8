"""systemd's notify protocol, spoken directly (as systemd's own documentation now advises).

One datagram per message over an AF_UNIX socket to ``$NOTIFY_SOCKET``: a path, or an
abstract socket written ``@name``. Without ``$NOTIFY_SOCKET`` (not under systemd) every call
does nothing. Send errors are logged, never raised: a daemon must not die of its
notifications (sd_notify(3)).

``watchdog_period_s()`` reads ``$WATCHDOG_USEC`` (and ``$WATCHDOG_PID``, which must be ours if
set) and returns half the timeout: the cadence systemd recommends.
"""

from __future__ import annotations

import logging
import os
import socket
from collections import deque

log = logging.getLogger("robotd.notify")


class Notifier:
    def __init__(self, address: str | None = None) -> None:
        self.address = address if address is not None else os.environ.get("NOTIFY_SOCKET", "")
        #: The last datagrams sent (for tests and ``robotd check``), bounded.
        self.sent: deque[str] = deque(maxlen=256)
        self.dropped = 0

    @property
    def enabled(self) -> bool:
        return bool(self.address)

    def notify(self, *assignments: str) -> bool:
        """Send ``KEY=VALUE`` lines as one datagram; True if it went."""
        if not self.address:
            return False
        target = "\0" + self.address[1:] if self.address.startswith("@") else self.address
        payload = "\n".join(assignments).encode("utf-8")
        try:
            # Non-blocking: a notify socket nobody reads (its queue holds ~10 datagrams) must
            # drop a status line, never stall the daemon's loop.
            kind = socket.SOCK_DGRAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK
            with socket.socket(socket.AF_UNIX, kind) as sock:
                sock.connect(target)
                sock.send(payload)
        except BlockingIOError:
            self.dropped += 1  # the manager is not reading; it will see the next one
            return False
        except OSError as exc:
            log.warning("notify failed socket=%s error=%s", self.address, exc.strerror)
            return False
        self.sent.append(payload.decode("utf-8"))
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def status(self, status: str) -> bool:
        return self.notify(f"STATUS={status}")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")


def watchdog_period_s() -> float | None:
    """Half of ``$WATCHDOG_USEC`` in seconds, or None when no watchdog is asked for us."""
    usec = os.environ.get("WATCHDOG_USEC", "")
    pid = os.environ.get("WATCHDOG_PID", "")
    if not usec.isdigit() or int(usec) == 0:
        return None
    if pid and pid != str(os.getpid()):
        return None
    return int(usec) / 2e6
