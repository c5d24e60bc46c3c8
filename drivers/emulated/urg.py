"""A Hokuyo URG-04LX speaking SCIP 2.0 on a pty, for tests and the simulator.

Open :attr:`UrgEmulator.port_name` with pyserial as if it were ``/dev/ttyACM0``. A thread
answers ``SCIP2.0``, ``VV``, ``PP``, ``BM``, ``QT``, ``RS`` and ``GD``; ranges come from
``source()`` (682 values in mm, under 20 = error code). Faults for tests: ``corrupt_next``
spoils the check character of one data line of the next ``GD`` reply; ``silent`` stops
answering (unplugged); ``garbage`` is written before the next reply.
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from drivers.emulated.pty import PtyDevice
from drivers.urg import UrgParameters, check_character, encode

Array = np.ndarray[Any, Any]

_PARAMETERS = UrgParameters()


def _line(body: bytes) -> bytes:
    return body + bytes([check_character(body)]) + b"\n"


def _item(text: bytes) -> bytes:
    """A VV/PP line: ``KEY:value;`` and the check character of ``KEY:value``."""
    return text + b";" + bytes([check_character(text)]) + b"\n"


class UrgEmulator(PtyDevice):
    """The sensor end of a pty; ``source`` gives each scan's 682 values in mm, ``clock`` the
    sensor's time in seconds when it takes one (its timestamp, in ms; without a clock the
    timestamp steps 100 ms a scan)."""

    def __init__(
        self, source: Callable[[], Array] | None = None, clock: Callable[[], float] | None = None
    ) -> None:
        super().__init__()
        self.clock = clock
        self.source = source or (lambda: np.full(_PARAMETERS.beams, 1000, dtype=np.int64))
        self.laser_on = False
        self.scip2 = False
        self.corrupt_next = False
        self.silent = False
        self.garbage = b""
        #: The latest commands received, in order (bounded: a daemon polls for days).
        self.commands: deque[bytes] = deque(maxlen=1_000)
        self.time_ms = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="urg-emulator", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ replies

    def reply(self, command: bytes) -> bytes:
        """The bytes a URG-04LX sends in answer to one command line (without its LF)."""
        self.commands.append(command)
        echo = command + b"\n"

        def answer(status: bytes, *lines: bytes) -> bytes:
            return echo + _line(status) + b"".join(lines) + b"\n"

        if command == b"SCIP2.0":
            status = b"0E" if self.scip2 else b"00"
            self.scip2 = True
            return answer(status)
        if command == b"VV":
            items: tuple[bytes, ...] = (
                b"VEND:Hokuyo Automatic Co.,Ltd.",
                b"PROD:URG-04LX",
                b"FIRM:3.3.00",
            )
            return answer(b"00", *(_item(text) for text in items))
        if command == b"PP":
            p = _PARAMETERS
            items = (
                b"MODL:URG-04LX(Hokuyo Automatic Co.,Ltd.)",
                f"DMIN:{p.dmin_mm}".encode(),
                f"DMAX:{p.dmax_mm}".encode(),
                f"ARES:{p.ares}".encode(),
                f"AMIN:{p.amin}".encode(),
                f"AMAX:{p.amax}".encode(),
                f"AFRT:{p.afrt}".encode(),
                f"SCAN:{p.scan_rpm}".encode(),
            )
            return answer(b"00", *(_item(text) for text in items))
        if command == b"BM":
            status = b"02" if self.laser_on else b"00"
            self.laser_on = True
            return answer(status)
        if command in (b"QT", b"RS"):
            self.laser_on = False
            return answer(b"00")
        if command.startswith(b"GD") and len(command) == 12:
            if not self.laser_on:
                return answer(b"10")  # laser is off
            start, end = int(command[2:6]), int(command[6:10])
            taken = None if self.clock is None else self.clock()
            values = np.asarray(self.source(), dtype=np.int64)
            values = values[start - _PARAMETERS.amin : end - _PARAMETERS.amin + 1]
            data = b"".join(encode(int(v), 3) for v in values)
            lines = [_line(data[i : i + 64]) for i in range(0, len(data), 64)]
            if self.corrupt_next and lines:
                self.corrupt_next = False
                broken = bytearray(lines[len(lines) // 2])
                broken[-2] = 0x30 + ((broken[-2] - 0x30 + 1) & 0x3F)
                lines[len(lines) // 2] = bytes(broken)
            step = self.time_ms + 100 if taken is None else round(taken * 1000)
            self.time_ms = step & 0xFFFFFF  # the sensor's 24-bit millisecond counter
            return answer(b"00", _line(encode(self.time_ms, 4)), *lines)
        return answer(b"0E")  # unknown command

    # ------------------------------------------------------------------ the thread

    def _serve(self) -> None:
        pending = b""
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master_fd], [], [], 0.05)
            if not ready:
                continue
            try:
                chunk = os.read(self.master_fd, 4096)
            except OSError:
                return
            pending += chunk
            while b"\n" in pending:
                line, pending = pending.split(b"\n", 1)
                line = line.rstrip(b"\r")
                if self.silent or not line:
                    continue
                out = self.garbage + self.reply(line)
                self.garbage = b""
                with contextlib.suppress(OSError):
                    os.write(self.master_fd, out)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        super().close()
