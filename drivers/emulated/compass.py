"""Register-level emulators of the HMC5883L and QMC5883L compass chips.

What they measure comes from an injected ``field_at()`` returning the field in the chip's
axes, microtesla ``(x, y, z)``. Both scale, clip and lay out the counts exactly as the
chips do: HMC5883L X, Z, Y big-endian with -4096 on overflow; QMC5883L X, Y, Z
little-endian, saturated at ±32767 with the OVL status bit.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from typing import ClassVar

from drivers.compass import (
    HMC_CRB,
    HMC_DATA,
    HMC_GAIN_LSB_PER_GAUSS,
    HMC_ID,
    HMC_IDENTIFICATION,
    HMC_MR,
    HMC_OVERFLOW,
    HMC_SR,
    QMC_CHIP_ID,
    QMC_CONTROL1,
    QMC_CONTROL2,
    QMC_DATA,
    QMC_SOFT_RESET,
    QMC_STATUS,
    QMC_STATUS_DOR,
    QMC_STATUS_DRDY,
    QMC_STATUS_OVL,
)
from drivers.emulated.smbus import I2CDevice, nack
from drivers.timing import SYSTEM, Timing

Field = tuple[float, float, float]


class _CompassEmulator(I2CDevice):
    def __init__(
        self,
        field_at: Callable[[], Field],
        *,
        noise_ut: float = 0.0,
        present: bool = True,
        seed: int = 0,
        timing: Timing = SYSTEM,
    ) -> None:
        super().__init__()
        #: The chip's own clock: when its samples are made (the QMC's, see below).
        self._clock = timing.monotonic
        self._mode_since_s = 0.0
        self._made = 0
        self.field_at = field_at
        self.noise_ut = noise_ut
        self.present = present
        self._rng = random.Random(seed)
        self.samples = 0
        self.power_on()

    def power_on(self) -> None:
        """The chip's register contents at power-up."""

    def check_ready(self) -> None:
        if not self.present:
            raise nack()

    def _sample(self) -> Field:
        self.samples += 1
        x, y, z = self.field_at()
        if self.noise_ut:
            x, y, z = (v + self._rng.gauss(0.0, self.noise_ut) for v in (x, y, z))
        return x, y, z


class HMC5883LEmulator(_CompassEmulator):
    """HMC5883L at 0x1E. A new sample is latched when the pointer is set to the data start."""

    def power_on(self) -> None:
        self.registers[0x00], self.registers[HMC_CRB], self.registers[HMC_MR] = 0x10, 0x20, 0x01
        self.registers[HMC_ID : HMC_ID + 3] = HMC_IDENTIFICATION
        self.registers[HMC_SR] = 0x01

    def next_register(self, register: int) -> int:
        # After the six data bytes the pointer returns to register 3 (datasheet).
        return HMC_DATA if register == 0x08 else (register + 1) & 0xFF

    def write(self, data: bytes) -> None:
        super().write(data)
        if data and data[0] == HMC_DATA:
            self._latch()

    def _latch(self) -> None:
        lsb_per_ut = HMC_GAIN_LSB_PER_GAUSS[self.registers[HMC_CRB] >> 5] / 100.0
        x, y, z = self._sample()
        counts = []
        for value in (x, z, y):
            c = round(value * lsb_per_ut)
            counts.append(HMC_OVERFLOW if not -2048 <= c <= 2047 else c)
        for i, c in enumerate(counts):
            c &= 0xFFFF
            self.registers[HMC_DATA + 2 * i] = c >> 8
            self.registers[HMC_DATA + 2 * i + 1] = c & 0xFF


class QMC5883LEmulator(_CompassEmulator):
    """QMC5883L at 0x0D, as strict as the chip about time.

    In continuous mode it makes a sample every output period (10, 50, 100 or 200 Hz from
    control 1's ODR bits), counted from the moment the mode was set, on ``timing``'s
    clock. A new sample sets DRDY; reading a data register clears DRDY and DOR; a sample
    made while the previous one was unread sets DOR. Between samples the data registers
    keep the old one and DRDY stays clear, however often the status is read.
    """

    #: Control 1's ODR bits (3-2) to samples per second.
    RATES_HZ: ClassVar[dict[int, float]] = {0: 10.0, 1: 50.0, 2: 100.0, 3: 200.0}

    def power_on(self) -> None:
        self.registers[QMC_CHIP_ID] = 0xFF

    def next_register(self, register: int) -> int:
        return (register + 1) & 0xFF

    def on_register_write(self, register: int, value: int) -> None:
        if register == QMC_CONTROL2 and value & QMC_SOFT_RESET:
            self.registers[0x00:0x0D] = bytes(13)
            self.registers[QMC_CHIP_ID] = 0xFF
            return
        self.registers[register] = value
        if register == QMC_CONTROL1:
            self._mode_since_s, self._made = self._clock(), 0

    def on_register_read(self, register: int) -> int:
        if register in (QMC_STATUS, QMC_DATA):  # the chip writes new samples meanwhile
            self._catch_up()
        value = self.registers[register]
        if QMC_DATA <= register < QMC_DATA + 6:
            self.registers[QMC_STATUS] &= ~(QMC_STATUS_DRDY | QMC_STATUS_DOR) & 0xFF
        return value

    def _catch_up(self) -> None:
        """Make the samples the chip would have made by now (only the last one is kept)."""
        control = self.registers[QMC_CONTROL1]
        if control & 0x03 != 0x01:  # standby: nothing new
            return
        period_s = 1.0 / self.RATES_HZ[(control >> 2) & 0x03]
        due = int((self._clock() - self._mode_since_s) / period_s)
        if due <= self._made:
            return
        skipped = due - self._made > 1 or self.registers[QMC_STATUS] & QMC_STATUS_DRDY
        self._made = due
        self._latch(dor=bool(skipped))

    def _latch(self, *, dor: bool) -> None:
        lsb_per_ut = (12000 if (self.registers[QMC_CONTROL1] >> 4) & 0x03 == 0 else 3000) / 100.0
        status = QMC_STATUS_DRDY | (QMC_STATUS_DOR if dor else 0)
        for i, value in enumerate(self._sample()):
            c = round(value * lsb_per_ut)
            if not -32768 < c < 32767:
                status |= QMC_STATUS_OVL
                c = max(-32768, min(32767, c))
            c &= 0xFFFF
            self.registers[QMC_DATA + 2 * i] = c & 0xFF
            self.registers[QMC_DATA + 2 * i + 1] = c >> 8
        self.registers[QMC_STATUS] = status
