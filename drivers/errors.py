"""The driver error tree.

Every error a driver raises is a :class:`SensorError`, and each subclass also inherits the
builtin it corresponds to (the gpiozero pattern), so ``except TimeoutError`` and
``except SensorError`` both work. ``retryable`` says whether trying the same operation
again can succeed without anybody touching the robot.
"""

from __future__ import annotations

import errno as _errno

#: errno values that a flaky I2C bus produces and that a retry can cure:
#: 121 EREMOTEIO (no ACK: noise, a device still busy), 5 EIO (bus error, clock-stretch
#: timeout on the BCM2835), 110 ETIMEDOUT (transfer timeout).
RETRYABLE_ERRNOS = frozenset({_errno.EREMOTEIO, _errno.EIO, _errno.ETIMEDOUT})


class SensorError(Exception):
    """Base of every driver error. ``part`` names the part, for example ``"lidar"``."""

    retryable: bool = False

    def __init__(self, message: str, *, part: str = "") -> None:
        super().__init__(message)
        self.part = part


class SensorTimeout(SensorError, TimeoutError):
    """A bounded wait ran out (busy bit never cleared, no echo, no data)."""

    retryable = True


class SensorNotFound(SensorError, LookupError):
    """Nothing answers where the part should be (wrong address, unplugged, no device node)."""


class SensorFault(SensorError, RuntimeError):
    """The part answers but reports that it is broken (health bit clear, overflow)."""


class ServoLimitError(SensorError, ValueError):
    """A servo was commanded outside its configured angle limits."""


class BusError(SensorError, OSError):
    """A bus transfer failed; ``errno`` is the kernel's (121, 5, 110, ...)."""

    def __init__(self, message: str, *, errno: int | None, part: str = "") -> None:
        SensorError.__init__(self, message, part=part)
        self.errno = errno
        self.retryable = errno in RETRYABLE_ERRNOS

    @classmethod
    def from_oserror(cls, exc: OSError, doing: str, *, part: str) -> BusError:
        """``doing`` (for example "LIDAR-Lite at 0x62: configure failed") with the kernel's
        errno and its name appended; raise it ``from exc``."""
        name = _errno.errorcode.get(exc.errno or 0, "unknown")
        return cls(f"{doing} (errno {exc.errno} {name})", errno=exc.errno, part=part)
