"""Register-level emulator of the NXP PCA9685 16-channel PWM controller."""

from __future__ import annotations

from drivers.emulated.smbus import I2CDevice
from drivers.pca9685 import (
    LED0_ON_L,
    MODE1,
    MODE1_AUTO_INCREMENT,
    MODE1_SLEEP,
    OSCILLATOR_HZ,
    PRE_SCALE,
)


class PCA9685Emulator(I2CDevice):
    """PCA9685 at 0x40. :meth:`pulse_us` reads back what a servo on a channel receives."""

    def __init__(self) -> None:
        super().__init__()
        self.registers[MODE1] = MODE1_SLEEP | 0x01  # power-up: sleeping, ALLCALL
        self.registers[0x01] = 0x04
        self.registers[PRE_SCALE] = 0x1E  # 200 Hz power-up default

    @property
    def auto_increment(self) -> bool:
        return bool(self.registers[MODE1] & MODE1_AUTO_INCREMENT)

    def write(self, data: bytes) -> None:
        # The pointer auto-increments only with MODE1.AI set.
        self._increment = self.auto_increment
        self.check_ready()
        if not data:
            return
        self.pointer = data[0]
        for value in data[1:]:
            self.on_register_write(self.pointer, value)
            if self.auto_increment:
                self.pointer = (self.pointer + 1) & 0xFF

    def on_register_write(self, register: int, value: int) -> None:
        if register == PRE_SCALE and not self.registers[MODE1] & MODE1_SLEEP:
            return  # PRE_SCALE is writable only while sleeping (datasheet)
        self.registers[register] = value

    @property
    def frequency_hz(self) -> float:
        return OSCILLATOR_HZ / (4096 * (self.registers[PRE_SCALE] + 1))

    def pulse_us(self, channel: int) -> float | None:
        """The high time of one PWM frame on ``channel``, or None when it is fully off."""
        base = LED0_ON_L + 4 * channel
        on = self.registers[base] | (self.registers[base + 1] << 8)
        off = self.registers[base + 2] | (self.registers[base + 3] << 8)
        if off & 0x1000 or self.registers[MODE1] & MODE1_SLEEP:
            return None
        if on & 0x1000:
            return 1e6 / self.frequency_hz
        counts = ((off & 0x0FFF) - (on & 0x0FFF)) % 4096
        return counts * 1e6 / (self.frequency_hz * 4096)
