"""Garmin LIDAR-Lite v3 laser rangefinder over I2C.

Wiring (Garmin's Raspberry Pi README): blue SDA to pin 3 (GPIO2), green SCL to pin 5
(GPIO3), red 5 V to pin 4, black GND to pin 6. Put a 680 µF capacitor across 5 V and GND
at the sensor: it draws up to about 500 mA while it initialises, and a sagging supply shows
up as registers that read 0 and as errno 121.

Units: distances in metres (the sensor reports whole centimetres, 16 bits big-endian),
signal strength as the raw 0..255 register value. Range about 40 m at a 70 % reflective
target; accuracy about ±2.5 cm below 5 m, ±10 cm beyond.

Protocol, as Garmin documents it for the v3:

* A register write is one transaction: START, address+W, register, value, STOP
  (``write_byte_data``).
* A register read is two transactions with a STOP between them: a pointer write
  (``write_byte``), then a separate plain read (``read_byte``, or a single-message
  ``i2c_rdwr`` for two bytes). The v3 does not support a repeated start, and a
  Raspberry Pi's combined SMBus reads (``read_byte_data``, ``read_i2c_block_data``)
  send one, so they read zeros. This driver never uses them.
* A measurement: write 0x04 (with receiver bias correction) or 0x03 (without) to
  ACQ_COMMAND, poll STATUS until the busy bit clears (bounded in time), then read the
  signal strength and the two distance bytes in one auto-increment read from 0x8e
  (registers 0x0e, 0x0f, 0x10). Garmin recommends bias correction
  at the start of every 100 measurements: this driver uses it on measurements
  1, 101, 201, ...

Transient bus errors (errno 121, 5, 110) are retried a bounded number of times with
exponential backoff. A measurement whose retries run out comes back as a reading with no
distance and the reason, never as an exception, and is counted; a busy bit that never
clears raises :class:`~drivers.errors.SensorTimeout`, because it means the sensor is
wedged, not that one reading was unlucky.

Datasheet and libraries: Garmin LIDAR-Lite v3 Operation Manual; garmin/LIDARLite_Arduino_Library
``src/LIDARLite.cpp`` and ``doc/LLv3-I2C-Guidelines.pdf``; garmin/LIDARLite_RaspberryPi_Library.

Why one module: one module per part. The register map, the presets, the bus protocol and
the measurement's failure handling are one driver's, and are read together.
"""

from __future__ import annotations

import errno as errno_codes
import threading
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from enum import Enum
from typing import Any, TypeVar

from smbus2 import i2c_msg

from drivers.bus import I2CBus
from drivers.errors import RETRYABLE_ERRNOS, BusError, SensorNotFound, SensorTimeout
from drivers.timing import SYSTEM, Timing, monotonic_ns

DEFAULT_ADDRESS = 0x62

# Register map (v3). Bit 7 of a register address asks for auto-increment.
ACQ_COMMAND = 0x00
STATUS = 0x01
SIG_COUNT_VAL = 0x02
ACQ_CONFIG_REG = 0x04
SIGNAL_STRENGTH = 0x0E
FULL_DELAY_HIGH = 0x0F
REF_COUNT_VAL = 0x12
UNIT_ID_HIGH = 0x16
THRESHOLD_BYPASS = 0x1C
AUTO_INCREMENT = 0x80

# ACQ_COMMAND values.
CMD_RESET = 0x00
CMD_MEASURE_NO_BIAS = 0x03
CMD_MEASURE_BIAS = 0x04

# STATUS bits.
STATUS_BUSY = 0x01
STATUS_REFERENCE_OVERFLOW = 0x02
STATUS_SIGNAL_OVERFLOW = 0x04
STATUS_INVALID_SIGNAL = 0x08
STATUS_SECONDARY_RETURN = 0x10
STATUS_HEALTHY = 0x20
STATUS_PROCESS_ERROR = 0x40

#: How long the v3 needs after a reset before it answers again (LIDARLite.cpp ``reset()``).
RESET_SETTLE_S = 0.022

_T = TypeVar("_T")


@dataclass(frozen=True)
class Preset:
    """One of Garmin's named acquisition configurations (``LIDARLite::configure``)."""

    sig_count_val: int
    acq_config: int
    threshold_bypass: int
    ref_count_val: int


#: Garmin's presets by name: register values from the Arduino library's ``configure()``,
#: REF_COUNT_VAL and the seventh preset from the Raspberry Pi library.
PRESETS: dict[str, Preset] = {
    "default": Preset(0x80, 0x08, 0x00, 0x05),
    "short_range_high_speed": Preset(0x1D, 0x08, 0x00, 0x03),
    "default_range_higher_speed": Preset(0x80, 0x00, 0x00, 0x03),
    "max_range": Preset(0xFF, 0x08, 0x00, 0x05),
    "high_sensitivity": Preset(0x80, 0x08, 0x80, 0x05),
    "low_sensitivity": Preset(0x80, 0x08, 0xB0, 0x05),
    "short_range_highest_speed": Preset(0x04, 0x01, 0x00, 0x03),
}


class ReadingProblem(Enum):
    """Why a measurement has no distance."""

    #: STATUS says no usable return: nothing in range, or too dark a target (the sky).
    INVALID_SIGNAL = "invalid signal"
    #: STATUS reports a processing error in the sensor.
    PROCESS_ERROR = "process error"
    #: STATUS's health bit is clear (the self-check failed, or the supply sags).
    NOT_HEALTHY = "not healthy"
    #: The bus transfers failed after every retry: the sensor did not answer.
    BUS_ERROR = "bus error"


@dataclass(frozen=True, slots=True)
class LidarReading:
    """One measurement.

    ``distance_m`` is None when the measurement is not usable; ``problem`` then says why
    (with ``errno`` for a bus error), and ``reason`` says it in words (``"invalid signal"``,
    ``"bus error errno=121"``). ``status`` is the raw STATUS byte (-1 when it could not be
    read).
    """

    stamp_ns: int
    distance_m: float | None
    signal_strength: int
    status: int
    bias_corrected: bool
    problem: ReadingProblem | None = None
    errno: int | None = None

    @property
    def ok(self) -> bool:
        return self.distance_m is not None

    @property
    def answered(self) -> bool:
        """Whether the sensor answered at all (a reading of the sky did; a bus error not)."""
        return self.problem is not ReadingProblem.BUS_ERROR

    @property
    def reason(self) -> str:
        if self.problem is ReadingProblem.BUS_ERROR:
            return f"bus error errno={self.errno}"
        return self.problem.value if self.problem is not None else ""


def _preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(
            f"unknown LIDAR-Lite preset {name!r}; expected one of {sorted(PRESETS)}"
        ) from None


class _RetriesExhausted(Exception):
    def __init__(self, errno: int | None) -> None:
        super().__init__(errno)
        self.errno = errno


class LidarLiteV3:
    """Driver for one LIDAR-Lite v3 on an I2C bus.

    :param bus: an object with smbus2's ``SMBus`` methods (``write_byte``, ``read_byte``,
        ``write_byte_data``, ``i2c_rdwr``).
    :param address: 7-bit I2C address, 0x62 unless re-addressed.
    :param preset: one of :data:`PRESETS`, written by :meth:`configure`.
    :param busy_timeout_s: longest wait for the busy bit to clear after a measure command.
        A default-preset acquisition takes about 4 ms (270 Hz typical), max range longer.
    :param retries: how many times a transfer is retried after errno 121/5/110.
    :param backoff_s: first retry delay; doubles on each further retry.
    :param bias_every: receiver bias correction once every this many measurements.
    :param write_settle_s: pause after each register write; Garmin's library waits 1 ms
        "for robustness".
    :param poll_interval_s: pause between STATUS polls.
    :param timing: clock and sleep (the simulator's virtual time, or the system's).
    :param lock: the lock that serialises this bus. Share one lock between every driver on
        the same bus: a pointer write and its read must not be split by another transfer.
    """

    def __init__(
        self,
        bus: I2CBus,
        address: int = DEFAULT_ADDRESS,
        *,
        preset: str = "default",
        busy_timeout_s: float = 0.1,
        retries: int = 3,
        backoff_s: float = 0.001,
        bias_every: int = 100,
        write_settle_s: float = 0.001,
        poll_interval_s: float = 0.0005,
        lock: threading.Lock | threading.RLock | None = None,
        timing: Timing = SYSTEM,
    ) -> None:
        _preset(preset)
        if not 0x03 <= address <= 0x77:
            raise ValueError(f"I2C address {address:#04x} outside 0x03..0x77")
        if bias_every < 1:
            raise ValueError("bias_every must be at least 1")
        self._bus = bus
        self.address = address
        self.preset = preset
        self.busy_timeout_s = busy_timeout_s
        self.retries = retries
        self.backoff_s = backoff_s
        self.bias_every = bias_every
        self.write_settle_s = write_settle_s
        self.poll_interval_s = poll_interval_s
        self._lock = lock if lock is not None else threading.RLock()
        self.timing = timing
        self._messages: dict[int, Any] = {}
        #: Measurements attempted so far (the bias-correction cadence counts these).
        self.measurements = 0
        #: Measurements that gave no distance, in a row; reset by a good one.
        self.consecutive_failures = 0
        #: Bus errors seen, by errno (every one, retried or not).
        self.bus_errors: Counter[int] = Counter()
        #: Retries performed after a transient error.
        self.retried = 0
        #: Readings that came back without a distance, by reason.
        self.failures: Counter[str] = Counter()

    # ----------------------------------------------------------------- bus primitives

    def _transfer(self, operation: Callable[..., _T], *args: int) -> _T:
        """Run one bus operation, retrying transient errno with backoff."""
        try:
            return operation(*args)  # the common case, kept cheap: five of these per measurement
        except OSError as exc:
            return self._retry(operation, args, exc)

    def _retry(self, operation: Callable[..., _T], args: tuple[int, ...], first: OSError) -> _T:
        """After a failed transfer: count it, and retry transient errno with backoff."""
        error = first
        for attempt in range(self.retries + 1):
            if attempt:
                try:
                    return operation(*args)
                except OSError as again:
                    error = again
            self.bus_errors[error.errno if error.errno is not None else -1] += 1
            if error.errno not in RETRYABLE_ERRNOS or attempt == self.retries:
                raise _RetriesExhausted(error.errno) from error
            self.retried += 1
            self.timing.sleep(self.backoff_s * (2**attempt))
        raise _RetriesExhausted(error.errno)  # pragma: no cover - the loop returns or raises

    def _write(self, register: int, value: int) -> None:
        self._transfer(self._bus.write_byte_data, self.address, register, value)
        if self.write_settle_s:
            self.timing.sleep(self.write_settle_s)

    def _pointer_then_read_byte(self, register: int) -> int:
        # Two transactions, STOP between: never read_byte_data (repeated start).
        self._bus.write_byte(self.address, register)
        return self._bus.read_byte(self.address)

    def _read_byte(self, register: int) -> int:
        return self._transfer(self._pointer_then_read_byte, register)

    def _pointer_then_read_block(self, register: int, length: int) -> bytes:
        self._bus.write_byte(self.address, register | AUTO_INCREMENT)
        msg = self._messages.get(length)
        if msg is None:
            # One message: START, addr+R, bytes, STOP. Reused: the lock serialises its use.
            msg = self._messages[length] = i2c_msg.read(self.address, length)
        self._bus.i2c_rdwr(msg)
        return bytes(msg)

    def _read_block(self, register: int, length: int) -> bytes:
        return self._transfer(self._pointer_then_read_block, register, length)

    def _read_two(self, register: int) -> tuple[int, int]:
        high, low = self._read_block(register, 2)
        return high, low

    @contextmanager
    def _transaction(self, doing: str, *, absent: bool = False) -> Iterator[None]:
        """Hold the bus for a sequence of transfers; retries run out -> :class:`BusError`
        saying what was being done (or :class:`SensorNotFound` for ``absent`` lookups when
        nothing acknowledged at all)."""
        with self._lock:
            try:
                yield
            except _RetriesExhausted as exc:
                cause = (
                    exc.__cause__ if isinstance(exc.__cause__, OSError) else OSError(exc.errno, "")
                )
                if absent and exc.errno == errno_codes.EREMOTEIO:
                    raise SensorNotFound(
                        f"no LIDAR-Lite answers at {self.address:#04x} (errno 121)", part="lidar"
                    ) from exc
                raise BusError.from_oserror(
                    cause,
                    f"LIDAR-Lite at {self.address:#04x}: {doing} failed after "
                    f"{self.retries + 1} attempts",
                    part="lidar",
                ) from exc

    # ----------------------------------------------------------------- public API

    def reset(self) -> None:
        """Reset every register to its default and wait for the sensor to come back.

        The reset write itself is usually not acknowledged (the sensor reboots mid
        transfer; dotnet/iot sees errno 121 on every Pi), so a NACK here is expected.
        """
        with self._lock:
            try:
                self._bus.write_byte_data(self.address, ACQ_COMMAND, CMD_RESET)
            except OSError as exc:
                if exc.errno not in RETRYABLE_ERRNOS:
                    raise BusError.from_oserror(
                        exc, f"LIDAR-Lite at {self.address:#04x}: reset failed", part="lidar"
                    ) from exc
            self.timing.sleep(RESET_SETTLE_S)
            self.measurements = 0

    def configure(self, preset: str | None = None) -> None:
        """Write a named preset (:data:`PRESETS`) to the acquisition registers."""
        name = preset or self.preset
        values = _preset(name)
        with self._transaction(f"configure {name}"):
            self._write(SIG_COUNT_VAL, values.sig_count_val)
            self._write(ACQ_CONFIG_REG, values.acq_config)
            self._write(THRESHOLD_BYPASS, values.threshold_bypass)
            self._write(REF_COUNT_VAL, values.ref_count_val)
        self.preset = name

    def read_status(self) -> int:
        """The raw STATUS byte."""
        with self._transaction("STATUS read"):
            return self._read_byte(STATUS)

    def unit_id(self) -> int:
        """The unit's 16-bit serial number; raises :class:`SensorNotFound` if nothing answers."""
        with self._transaction("unit id read", absent=True):
            high, low = self._read_two(UNIT_ID_HIGH)
        return (high << 8) | low

    def measure(self) -> LidarReading:
        """Take one measurement.

        Returns a :class:`LidarReading`; a reading without a distance says why. Raises
        :class:`SensorTimeout` only if the busy bit does not clear within
        ``busy_timeout_s``.
        """
        bias = self.measurements % self.bias_every == 0
        self.measurements += 1
        command = CMD_MEASURE_BIAS if bias else CMD_MEASURE_NO_BIAS
        with self._lock:
            try:
                self._write(ACQ_COMMAND, command)
                status = self._wait_not_busy()
                problem = _status_problem(status)
                if problem is not None:
                    return self._failed(bias, problem, status)
                # SIGNAL_STRENGTH (0x0e) and the distance (0x0f, 0x10) are contiguous: one
                # pointer write and one 3-byte auto-increment read fetch all three.
                strength, high, low = self._read_block(SIGNAL_STRENGTH, 3)
            except _RetriesExhausted as exc:
                return self._failed(bias, ReadingProblem.BUS_ERROR, -1, exc.errno)
        self.consecutive_failures = 0
        return LidarReading(
            stamp_ns=monotonic_ns(self.timing),
            distance_m=((high << 8) | low) / 100.0,
            signal_strength=strength,
            status=status,
            bias_corrected=bias,
        )

    def _wait_not_busy(self) -> int:
        status = self._read_byte(STATUS)
        if not status & STATUS_BUSY:
            return status
        deadline = self.timing.monotonic() + self.busy_timeout_s
        while True:
            status = self._read_byte(STATUS)
            if not status & STATUS_BUSY:
                return status
            if self.timing.monotonic() >= deadline:
                self.consecutive_failures += 1
                self.failures["busy timeout"] += 1
                raise SensorTimeout(
                    f"LIDAR-Lite at {self.address:#04x} still busy after "
                    f"{self.busy_timeout_s * 1000:.0f} ms (STATUS {status:#04x})",
                    part="lidar",
                )
            if self.poll_interval_s:
                self.timing.sleep(self.poll_interval_s)

    def _failed(
        self, bias: bool, problem: ReadingProblem, status: int, errno: int | None = None
    ) -> LidarReading:
        reading = LidarReading(
            stamp_ns=monotonic_ns(self.timing),
            distance_m=None,
            signal_strength=0,
            status=status,
            bias_corrected=bias,
            problem=problem,
            errno=errno,
        )
        self.consecutive_failures += 1
        self.failures[reading.reason] += 1
        return reading


def _status_problem(status: int) -> ReadingProblem | None:
    """Why a STATUS byte makes the measurement unusable, or None if it is fine."""
    if status & STATUS_PROCESS_ERROR:
        return ReadingProblem.PROCESS_ERROR
    if status & STATUS_INVALID_SIGNAL:
        return ReadingProblem.INVALID_SIGNAL
    if not status & STATUS_HEALTHY:
        return ReadingProblem.NOT_HEALTHY
    return None
