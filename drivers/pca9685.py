"""NXP PCA9685 16-channel, 12-bit PWM controller over I2C: a jitter-free servo backend.

Wiring: VCC to 3.3 V, GND, SDA to GPIO2 (pin 3), SCL to GPIO3 (pin 5); servo power (V+) from
a separate 5-6 V supply, never the Pi's 5 V pin (servo brown-outs reset the Pi and corrupt
I2C). Default address 0x40.

The pulses are timed by the chip's 25 MHz oscillator, so CPU load (OpenCV, Python) cannot
make the servos twitch as software PWM does. At 50 Hz one count is 20 ms / 4096 ≈ 4.9 µs.
"""

from __future__ import annotations

import threading

from drivers.bus import I2CBus
from drivers.errors import BusError
from drivers.timing import SYSTEM, Timing

DEFAULT_ADDRESS = 0x40
MODE1 = 0x00
MODE1_RESTART = 0x80
MODE1_AUTO_INCREMENT = 0x20
MODE1_SLEEP = 0x10
LED0_ON_L = 0x06
PRE_SCALE = 0xFE
OSCILLATOR_HZ = 25_000_000
FULL_OFF = 0x1000


class PCA9685:
    """The controller; :meth:`set_pulse_us` drives one channel, :meth:`release` stops it."""

    def __init__(
        self,
        bus: I2CBus,
        address: int = DEFAULT_ADDRESS,
        *,
        frequency_hz: float = 50.0,
        lock: threading.Lock | threading.RLock | None = None,
        timing: Timing = SYSTEM,
    ) -> None:
        self._bus = bus
        self.address = address
        self._lock = lock if lock is not None else threading.RLock()
        self._timing = timing
        prescale = round(OSCILLATOR_HZ / (4096 * frequency_hz)) - 1
        if not 3 <= prescale <= 255:
            raise ValueError(f"PCA9685 frequency {frequency_hz} Hz outside 24..1526 Hz")
        self.prescale = prescale
        self.frequency_hz = OSCILLATOR_HZ / (4096 * (prescale + 1))
        self._configure()

    def _configure(self) -> None:
        with self._lock:
            try:
                old = self._bus.read_byte_data(self.address, MODE1)
                # PRE_SCALE can only be written while the oscillator sleeps.
                self._bus.write_byte_data(self.address, MODE1, (old & 0x7F) | MODE1_SLEEP)
                self._bus.write_byte_data(self.address, PRE_SCALE, self.prescale)
                self._bus.write_byte_data(self.address, MODE1, old & ~MODE1_SLEEP & 0x7F)
                self._timing.sleep(0.005)  # oscillator start-up, 500 µs max; Adafruit waits 5 ms
                self._bus.write_byte_data(
                    self.address,
                    MODE1,
                    (old & ~MODE1_SLEEP & 0x7F) | MODE1_RESTART | MODE1_AUTO_INCREMENT,
                )
            except OSError as exc:
                raise BusError.from_oserror(
                    exc, f"PCA9685 at {self.address:#04x}: configure failed", part="servo"
                ) from exc

    def _write_channel(self, channel: int, on: int, off: int) -> None:
        if not 0 <= channel <= 15:
            raise ValueError(f"PCA9685 channel {channel} outside 0..15")
        data = [on & 0xFF, on >> 8, off & 0xFF, off >> 8]
        with self._lock:
            try:
                self._bus.write_i2c_block_data(self.address, LED0_ON_L + 4 * channel, data)
            except OSError as exc:
                raise BusError.from_oserror(
                    exc, f"PCA9685 channel {channel}: write failed", part="servo"
                ) from exc

    def set_pulse_us(self, channel: int, pulse_us: float) -> None:
        """High time of each frame on ``channel``, microseconds."""
        counts = round(pulse_us * self.frequency_hz * 4096 / 1e6)
        self._write_channel(channel, 0, max(0, min(4095, counts)))

    def release(self, channel: int) -> None:
        """Fully off: no pulses, the servo goes limp and stops jittering."""
        self._write_channel(channel, 0, FULL_OFF)
