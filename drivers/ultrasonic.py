"""HC-SR04 ultrasonic rangers (front, left, right), with robotd's own bounded edge timing.

Wiring: VCC to 5 V, GND, TRIG straight to a GPIO output, ECHO through a divider to a GPIO
input: the echo is a 5 V pulse and the Pi's pins take 3.3 V. gpiozero's docs: 330 Ω in
series from ECHO, 470 Ω from the GPIO to GND (about 3 V); any 2:3 ratio does. The 3.3 V
HC-SR04P needs no divider. robotd's defaults: front TRIG/ECHO GPIO24/GPIO25, left
GPIO20/GPIO21, right GPIO7/GPIO8.

Why not gpiozero's ``DistanceSensor``: its ``distance`` waits, without a time bound, for
its smoothing queue to fill, so an unplugged sensor blocks the caller forever
(gpiozero #903, #1071). Here each :meth:`Ultrasonic.read` triggers one ping and waits for
the echo's two edges with deadlines, so it returns within ``timeout_s`` whatever is
connected; an unplugged or out-of-range sensor reads "no reading". Edge times come from
the pin factory's ``ticks`` (the GPIO library's timestamps), not from when Python wakes.

Units: metres. Range 2 cm - 4 m; echo pulse up to ~38 ms with no target. All three share one
lock so only one pings at a time (no crosstalk), and a ping cycle is at least 60 ms
(the datasheet's advice, so the next ping does not hear the last one's echo).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

from drivers.timing import SYSTEM, Timing, monotonic_ns

#: Speed of sound in dry air at 20 °C, m/s (gpiozero uses 343.26).
SPEED_OF_SOUND_M_S = 343.26
#: One ping at a time across every sensor on the robot.
_PING_LOCK = threading.Lock()


@dataclass(frozen=True)
class UltrasonicReading:
    """``distance_m`` is None for no reading; ``reason`` then says why."""

    stamp_ns: int
    distance_m: float | None
    reason: str = ""


class Ultrasonic:
    """One HC-SR04.

    :param name: "front", "left", "right": appears in logs and readings.
    :param max_distance_m: echoes beyond this are "out of range".
    :param timeout_s: the longest a :meth:`read` takes (rising plus falling edge waits).
    :param cycle_s: minimum time between pings of any sensor.
    """

    def __init__(
        self,
        name: str,
        trigger: int,
        echo: int,
        *,
        max_distance_m: float = 4.0,
        timeout_s: float = 0.06,
        cycle_s: float = 0.06,
        speed_of_sound_m_s: float = SPEED_OF_SOUND_M_S,
        pin_factory: Any = None,
        timing: Timing = SYSTEM,
    ) -> None:
        from gpiozero import DigitalInputDevice, DigitalOutputDevice

        self.name = name
        self.max_distance_m = max_distance_m
        self.timeout_s = timeout_s
        self.cycle_s = cycle_s
        self.speed_of_sound_m_s = speed_of_sound_m_s
        self.timing = timing
        self._trigger = DigitalOutputDevice(trigger, pin_factory=pin_factory)
        self._echo = DigitalInputDevice(echo, pull_up=False, pin_factory=pin_factory)
        self._factory = self._echo.pin_factory
        self._rise = threading.Event()
        self._fall = threading.Event()
        self._rise_ticks: Any = None
        self._fall_ticks: Any = None
        self._echo.pin.when_changed = self._on_edge
        self._last_ping = 0.0
        #: Reads that gave no distance, by reason.
        self.misses: dict[str, int] = {}

    def _on_edge(self, ticks: Any, state: bool) -> None:
        # Runs on the GPIO library's thread: only record and signal.
        if state:
            self._rise_ticks = ticks
            self._rise.set()
        elif self._rise.is_set():
            self._fall_ticks = ticks
            self._fall.set()

    def read(self) -> UltrasonicReading:
        """One ping. Returns within ``timeout_s`` (plus the ping-cycle wait)."""
        with _PING_LOCK:
            t = self.timing
            wait = self._last_ping + self.cycle_s - t.monotonic()
            if wait > 0:
                t.sleep(wait)
            if self._echo.value:
                return self._miss("echo stuck high")
            self._rise.clear()
            self._fall.clear()
            deadline = t.monotonic() + self.timeout_s
            self._trigger.on()
            t.sleep(0.00001)  # ≥10 µs trigger pulse
            self._trigger.off()
            self._last_ping = t.monotonic()
            if not t.wait(self._rise, deadline - t.monotonic()):
                return self._miss("no echo")
            if not t.wait(self._fall, deadline - t.monotonic()):
                return self._miss("echo too long")
            seconds = self._factory.ticks_diff(self._fall_ticks, self._rise_ticks)
        distance = seconds * self.speed_of_sound_m_s / 2.0
        if distance > self.max_distance_m:
            return self._miss("out of range")
        return UltrasonicReading(monotonic_ns(self.timing), distance)

    def _miss(self, reason: str) -> UltrasonicReading:
        self.misses[reason] = self.misses.get(reason, 0) + 1
        return UltrasonicReading(monotonic_ns(self.timing), None, reason)

    def close(self) -> None:
        self._trigger.close()
        self._echo.close()
