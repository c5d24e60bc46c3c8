"""A pseudo-terminal pair standing in for a serial device (a UART, a USB CDC-ACM port).

Open :attr:`PtyDevice.port_name` with pyserial as the driver would open ``/dev/serial0`` or
``/dev/ttyACM0``; the emulator reads and writes the other end (``master_fd``).
"""

from __future__ import annotations

import contextlib
import os
import termios
import tty
from typing import Self


class PtyDevice:
    """The device's end of a pty, in raw mode from the start (nothing is mangled)."""

    def __init__(self, *, blocking: bool = True) -> None:
        self.master_fd, self.slave_fd = os.openpty()
        os.set_blocking(self.master_fd, blocking)
        tty.setraw(self.slave_fd, termios.TCSANOW)
        self.port_name = os.ttyname(self.slave_fd)

    def close(self) -> None:
        for fd in (self.master_fd, self.slave_fd):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
