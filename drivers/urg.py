"""Hokuyo URG-04LX 2D lidar over SCIP 2.0 (pyserial), Toda's sensor.

Wiring: the URG-04LX-UG01 is a USB CDC-ACM device (``/dev/ttyACM0``, any baud rate; give the
robotd user the ``dialout`` group); the serial URG-04LX takes 5 V at 500 mA and RS-232
levels at 19,200-750,000 baud. 682 beams (steps 44-725 of 1024 per turn, 0.3516 deg each,
step 384 straight ahead, counter-clockwise), 10 scans/s, 20-5600 mm.

SCIP 2.0: a command is ASCII ending in LF; the reply echoes it, then a status line (two
characters and a check character), then data lines, then an empty line. Every line's last
character checks the others: ``(sum of bytes & 0x3F) + 0x30``. ``GD`` (latest scan, three
characters per range) replies a 4-character timestamp line, then the ranges in lines of up to
64 characters; a value may straddle two lines, so the data is joined before decoding. Each
character carries six bits: ``c - 0x30``. Ranges under 20 are error codes (0: no return
or out of range, others: strong reflection, ambient light, ...), never distances.

Each read is bounded by ``timeout_s``; a check-character or framing error raises
:class:`~drivers.errors.SensorFault` naming the line, after which the driver resynchronises
by draining the port, so the next scan starts clean.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.bus import SerialPort
from drivers.errors import SensorFault, SensorNotFound, SensorTimeout
from drivers.timing import SYSTEM, Timing

Array = np.ndarray[Any, Any]

MIN_VALID_MM = 20


def check_character(data: bytes) -> int:
    """SCIP's check character of a line's bytes (without the check character itself)."""
    return (sum(data) & 0x3F) + 0x30


def encode(value: int, chars: int) -> bytes:
    """SCIP n-character encoding: six bits per character, most significant first, + 0x30."""
    return bytes(((value >> (6 * (chars - 1 - i))) & 0x3F) + 0x30 for i in range(chars))


def decode(data: bytes, chars: int) -> Array:
    """Decode a run of n-character values (the data lines joined, checks removed)."""
    raw = np.frombuffer(data, dtype=np.uint8).astype(np.int64) - 0x30
    if len(raw) % chars:
        raise SensorFault(
            f"urg: {len(raw)} data characters is not a multiple of {chars}", part="urg"
        )
    groups = raw.reshape(-1, chars)
    weights = 1 << (6 * np.arange(chars - 1, -1, -1))
    values: Array = groups @ weights
    return values


@dataclass(frozen=True)
class UrgParameters:
    """The ``PP`` reply: range limits (mm), steps, steps per turn, front step, rpm."""

    dmin_mm: int = 20
    dmax_mm: int = 5600
    ares: int = 1024
    amin: int = 44
    amax: int = 725
    afrt: int = 384
    scan_rpm: int = 600

    @property
    def beams(self) -> int:
        return self.amax - self.amin + 1

    def angles(self) -> Array:
        """Beam angles in radians, counter-clockwise, 0 straight ahead."""
        steps = np.arange(self.amin, self.amax + 1) - self.afrt
        angles: Array = steps * (2.0 * math.pi / self.ares)
        return angles


@dataclass(frozen=True)
class UrgScan:
    """One scan: raw values in mm (under 20 = error code), the sensor's timestamp (ms)."""

    values_mm: Array
    timestamp_ms: int
    angles_rad: Array

    @property
    def ranges_m(self) -> Array:
        """Ranges in metres; error codes become 0 (no return)."""
        v = self.values_mm
        ranges: Array = np.where(v >= MIN_VALID_MM, v / 1000.0, 0.0)
        return ranges

    @property
    def error_codes(self) -> int:
        return int(np.count_nonzero(self.values_mm < MIN_VALID_MM))


class SensorClock:
    """When a scan was taken, on the host's clock, from the sensor's own timestamp.

    The reply comes after the scan, by the time the sensor waited for the turn to finish
    and the transfer took; the pose the scan is matched from is the pose at the scan's own
    time, or a robot turning at 15 deg/s would have every scan a degree or more off. The
    sensor's timestamp is a 24-bit millisecond counter (it wraps after 4.7 hours) on a clock
    of its own. The host time of a timestamp is the timestamp plus the smallest delay from
    it to a reply's arrival over the last ``window`` scans (so it is late by the quickest
    reply's delay, a transfer's few ms), never later than the reply's arrival. Over a
    window the two crystals drift apart by microseconds, so the minimum follows them; a
    delay more than ``jump_s`` off the others is a clock that jumped (a sensor that
    restarted), and the window starts over."""

    WRAP_MS = 1 << 24

    def __init__(self, window: int = 50, jump_s: float = 1.0) -> None:
        self._delays: deque[int] = deque(maxlen=window)
        self.jump_ns = int(jump_s * 1e9)
        self._last_ms: int | None = None
        self._turns = 0

    def host_ns(self, timestamp_ms: int, received_ns: int) -> int:
        """The host time (ns) of a scan stamped ``timestamp_ms`` whose reply arrived at
        ``received_ns``."""
        if self._last_ms is not None and timestamp_ms < self._last_ms - self.WRAP_MS // 2:
            self._turns += 1  # the counter wrapped
        self._last_ms = timestamp_ms
        sensor_ns = (timestamp_ms + self._turns * self.WRAP_MS) * 1_000_000
        delay = received_ns - sensor_ns
        if self._delays and abs(delay - min(self._delays)) > self.jump_ns:
            self._delays.clear()
        self._delays.append(delay)
        return sensor_ns + min(self._delays)  # at most sensor_ns + delay: the arrival


class Urg04lx:
    """A URG-04LX on an open pyserial port (or anything with its read/write/in_waiting)."""

    def __init__(
        self, port: SerialPort, *, timeout_s: float = 0.5, timing: Timing = SYSTEM
    ) -> None:
        self.port = port
        self.timeout_s = timeout_s
        self.timing = timing
        self.parameters = UrgParameters()
        self.check_errors = 0
        self._buffer = bytearray()

    # ------------------------------------------------------------------ protocol

    def _read_reply(self, command: bytes) -> list[bytes]:
        """Lines of the reply to ``command`` (echo and final empty line removed)."""
        deadline = self.timing.monotonic() + self.timeout_s
        while b"\n\n" not in self._buffer:
            if self.timing.monotonic() > deadline:
                self._buffer.clear()
                raise SensorTimeout(
                    f"urg: no complete reply to {command.decode(errors='replace').strip()!r}"
                    f" within {self.timeout_s * 1000:.0f} ms (USB cable, power 5 V 500 mA?)",
                    part="urg",
                )
            chunk = self.port.read(max(1, self.port.in_waiting))
            if chunk:
                self._buffer += chunk
            else:
                self.timing.sleep(0.001)
        end = self._buffer.index(b"\n\n")
        block = bytes(self._buffer[:end])
        del self._buffer[: end + 2]
        lines = block.split(b"\n")
        echo = command.rstrip(b"\n")
        # Anything before the echo is left over from an earlier, abandoned reply or noise.
        starts = [i for i, line in enumerate(lines) if line.endswith(echo)]
        if starts:
            lines = lines[starts[0] + 1 :]
        else:
            raise SensorFault(
                f"urg: reply does not echo {echo.decode(errors='replace')!r}", part="urg"
            )
        return lines

    def command(self, command: bytes, *, ok: tuple[bytes, ...] = (b"00",)) -> list[bytes]:
        """Send one SCIP command; return its data lines after checking the status line."""
        if not command.endswith(b"\n"):
            command += b"\n"
        self.port.write(command)
        lines = self._read_reply(command)
        if not lines:
            raise SensorFault(f"urg: empty reply to {command!r}", part="urg")
        status = lines[0]
        self._check(status, "status")
        if status[:2] not in ok:
            raise SensorFault(
                f"urg: {command.decode().strip()} answered status {status[:2].decode(errors='replace')}",
                part="urg",
            )
        return lines[1:]

    def _check(self, line: bytes, what: str) -> bytes:
        if len(line) < 2 or check_character(line[:-1]) != line[-1]:
            self.check_errors += 1
            self._drain()
            raise SensorFault(
                f"urg: check character wrong on the {what} line {line[:16]!r}", part="urg"
            )
        return line[:-1]

    def _drain(self) -> None:
        self._buffer.clear()
        waiting = self.port.in_waiting
        if waiting:
            self.port.read(waiting)

    # ------------------------------------------------------------------ public

    def open(self) -> UrgParameters:
        """Switch to SCIP 2.0, read the ``PP`` parameters, switch the laser on."""
        try:
            # A URG already in SCIP 2.0 answers "0E" (unknown command); both are fine.
            self.command(b"SCIP2.0", ok=(b"00", b"0E"))
        except SensorTimeout as error:
            raise SensorNotFound(f"urg: nothing answers SCIP2.0: {error}", part="urg") from None
        values: dict[str, int] = {}
        for line in self.command(b"PP"):
            body = line[:-1]
            key, _, rest = body.partition(b":")
            value = rest.rstrip(b";")
            # The check character covers the "KEY:value" text, not the ';'.
            if check_character(key + b":" + value) != line[-1]:
                self.check_errors += 1
                raise SensorFault(f"urg: check character wrong on PP line {line!r}", part="urg")
            if value.isdigit():
                values[key.decode()] = int(value)
        self.parameters = UrgParameters(
            values.get("DMIN", 20),
            values.get("DMAX", 5600),
            values.get("ARES", 1024),
            values.get("AMIN", 44),
            values.get("AMAX", 725),
            values.get("AFRT", 384),
            values.get("SCAN", 600),
        )
        self.command(b"BM", ok=(b"00", b"02"))  # 02: the laser was already on
        return self.parameters

    def scan(self) -> UrgScan:
        """The latest scan (``GD``), every line's check character verified."""
        p = self.parameters
        command = b"GD" + f"{p.amin:04d}{p.amax:04d}01".encode()
        lines = self.command(command)
        if not lines:
            raise SensorFault("urg: GD reply has no timestamp line", part="urg")
        stamp = self._check(lines[0], "timestamp")
        data = b"".join(self._check(line, f"data {i + 1}") for i, line in enumerate(lines[1:]))
        values = decode(data, 3)
        if len(values) != p.beams:
            raise SensorFault(f"urg: GD gave {len(values)} ranges, expected {p.beams}", part="urg")
        return UrgScan(values, int(decode(stamp, 4)[0]), p.angles())

    def close(self) -> None:
        """Laser off (``QT``), then close the port; a dead sensor does not stop shutdown."""
        try:
            self.command(b"QT")
        except (SensorFault, SensorTimeout, OSError):
            pass
        finally:
            self.port.close()
