"""Register-level emulator of the Garmin LIDAR-Lite v3.

What it "sees" comes from an injected ``range_at()`` callable returning the true distance
in metres (None for no target within range); it knows nothing of worlds. It keeps the v3
register map, a busy period per acquisition, the sensor's noise and range limits, and the
v3's refusal of repeated starts: a combined write+read returns zeros, as on a Raspberry Pi.

Faults: ``stuck_busy`` (the busy bit never clears), ``unhealthy`` (health bit clear), ``process_error`` (STATUS bit 6),
``power_up_delay_s`` (NACKs until powered up), and ``present`` (False: NACK everything,
like an unplugged sensor). Bus-level NACK/EIO come from :class:`BusFaults` on the bus.
"""

from __future__ import annotations

import random
from collections import deque
from collections.abc import Callable

from drivers.emulated.smbus import I2CDevice, nack
from drivers.lidar_lite import (
    ACQ_COMMAND,
    CMD_MEASURE_BIAS,
    CMD_MEASURE_NO_BIAS,
    CMD_RESET,
    FULL_DELAY_HIGH,
    RESET_SETTLE_S,
    SIGNAL_STRENGTH,
    STATUS,
    STATUS_BUSY,
    STATUS_HEALTHY,
    STATUS_INVALID_SIGNAL,
    STATUS_PROCESS_ERROR,
    UNIT_ID_HIGH,
)
from drivers.timing import SYSTEM, Timing

_DEFAULTS = {0x02: 0x80, 0x04: 0x08, 0x11: 0x01, 0x12: 0x05, 0x1C: 0x00, 0x45: 0x14}
_VELOCITY = 0x09
_LAST_DELAY_HIGH = 0x14

#: Longest range the v3 reports (70 % reflective target), metres.
MAX_RANGE_M = 40.0


def lidar_noise_sd_m(true_m: float) -> float:
    """Standard deviation of the v3's range noise at a true distance, metres.

    Garmin specifies ±2.5 cm typical below 5 m and ±10 cm at 5 m and beyond; read as
    two standard deviations, with the "nonlinearity below 1 m" folded into the near tier.
    """
    return 0.0125 if true_m < 5.0 else 0.05


class LidarLiteEmulator(I2CDevice):
    """A LIDAR-Lite v3 behind an :class:`~drivers.emulated.smbus.EmulatedSMBus`.

    :param range_at: true range in metres right now, or None for nothing within range.
    :param noise: whether to add the sensor's range noise (:func:`lidar_noise_sd_m`) and an
        occasional outlier; off gives exact whole-centimetre readings.
    :param outlier_probability: chance of a wild reading (a multipath or edge return).
    :param acquisition_time_s: how long the busy bit stays set after a measure command, in
        the time of ``timing``. 1/270 s is the v3's typical rate; 0 for the fastest tests.
    :param busy_polls: the busy bit is also set for at least this many STATUS reads.
    """

    auto_increment_bit = 0x80
    always_auto_increment = False
    supports_repeated_start = False

    def __init__(
        self,
        range_at: Callable[[], float | None],
        *,
        noise: bool = True,
        outlier_probability: float = 0.0,
        acquisition_time_s: float = 0.0,
        busy_polls: int = 1,
        stuck_busy: bool = False,
        unhealthy: bool = False,
        process_error: bool = False,
        power_up_delay_s: float = 0.0,
        present: bool = True,
        unit_id: int = 0x4C33,
        timing: Timing = SYSTEM,
        seed: int = 0,
    ) -> None:
        super().__init__()
        self.range_at = range_at
        self.noise = noise
        self.outlier_probability = outlier_probability
        self.acquisition_time_s = acquisition_time_s
        self.busy_polls = busy_polls
        self.stuck_busy = stuck_busy
        self.unhealthy = unhealthy
        self.process_error = process_error
        self.present = present
        self.unit_id = unit_id
        self._clock = timing.monotonic
        self._rng = random.Random(seed)
        self._ready_at = timing.monotonic() + power_up_delay_s
        self._busy_until = 0.0
        self._polls_left = 0
        self._last_cm = 0
        #: The latest measure commands received, in order (0x03 or 0x04): the bias cadence.
        #: Bounded, so an emulator running for hours does not grow without end.
        self.commands: deque[int] = deque(maxlen=10_000)
        self._reset_registers()

    def _reset_registers(self) -> None:
        self.registers[:] = bytes(256)
        for register, value in _DEFAULTS.items():
            self.registers[register] = value
        self.registers[STATUS] = self._idle_status()
        self.registers[UNIT_ID_HIGH] = (self.unit_id >> 8) & 0xFF
        self.registers[UNIT_ID_HIGH + 1] = self.unit_id & 0xFF

    def _idle_status(self) -> int:
        status = 0 if self.unhealthy else STATUS_HEALTHY
        return status | STATUS_PROCESS_ERROR if self.process_error else status

    def check_ready(self) -> None:
        if not self.present:
            raise nack()
        if self._ready_at:  # powering up or resetting: NACK until the time comes
            if self._clock() < self._ready_at:
                raise nack()
            self._ready_at = 0.0

    def on_register_write(self, register: int, value: int) -> None:
        if register != ACQ_COMMAND:
            self.registers[register] = value
            return
        if value == CMD_RESET:
            self._reset_registers()
            self._ready_at = self._clock() + RESET_SETTLE_S
            # The unit reboots mid-transfer and does not acknowledge (dotnet/iot, every Pi).
            raise nack()
        if value in (CMD_MEASURE_NO_BIAS, CMD_MEASURE_BIAS):
            self._start_measurement(value)

    def _start_measurement(self, command: int) -> None:
        self.commands.append(command)
        true_m = self.range_at()
        status = self._idle_status()
        if true_m is None or true_m > MAX_RANGE_M or true_m <= 0.0:
            status |= STATUS_INVALID_SIGNAL
            centimetres = 1  # the v3HP manual: no peak above the noise floor reports 1 cm
            strength = 0
        else:
            measured = true_m
            if self.noise:
                measured += self._rng.gauss(0.0, lidar_noise_sd_m(true_m))
                if self.outlier_probability and self._rng.random() < self.outlier_probability:
                    measured = true_m * self._rng.uniform(0.3, 1.7)
            centimetres = max(1, min(0xFFFF, round(measured * 100.0)))
            strength = max(8, min(255, int(255.0 / (1.0 + true_m / 8.0))))
        old = self._last_cm
        self.registers[_LAST_DELAY_HIGH] = (old >> 8) & 0xFF
        self.registers[_LAST_DELAY_HIGH + 1] = old & 0xFF
        self.registers[FULL_DELAY_HIGH] = (centimetres >> 8) & 0xFF
        self.registers[FULL_DELAY_HIGH + 1] = centimetres & 0xFF
        self.registers[_VELOCITY] = (centimetres - old) & 0xFF
        self.registers[SIGNAL_STRENGTH] = strength
        self._last_cm = centimetres
        self.registers[STATUS] = status
        self._busy_until = (
            self._clock() + self.acquisition_time_s if self.acquisition_time_s else 0.0
        )
        self._polls_left = self.busy_polls

    def on_register_read(self, register: int) -> int:
        if register == STATUS:
            busy = self.stuck_busy and bool(self.commands)
            if self._polls_left > 0:
                self._polls_left -= 1
                busy = True
            if self._busy_until and self._clock() < self._busy_until:
                busy = True
            return self.registers[STATUS] | (STATUS_BUSY if busy else 0)
        return self.registers[register]
