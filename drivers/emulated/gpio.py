"""gpiozero ``MockFactory`` pins driven like the robot's parts.

* :func:`mock_factory` gives a factory whose pins support PWM (servos, motors need it).
* :class:`QuadratureEncoderEmulator` drives an encoder's A/B inputs through full quadrature
  cycles, one gpiozero step each.
* :class:`EchoTriggerPin` is an HC-SR04 behind a trigger pin: driven high, it answers with
  an echo pulse whose length is the round trip to ``range_at()`` metres, or no echo at all
  when ``range_at()`` is None (unplugged, nothing in range), or an echo stuck high. With
  ``synchronous=True`` the pulse is played at once on the factory's ``timing`` (the
  simulator's virtual clock) instead of on a thread sleeping in real time.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from gpiozero.pins.mock import MockFactory, MockPin, MockPWMPin

from drivers.ultrasonic import SPEED_OF_SOUND_M_S


def mock_factory() -> MockFactory:
    """A MockFactory whose pins do PWM."""
    return MockFactory(pin_class=MockPWMPin)


class QuadratureEncoderEmulator:
    """Drives the A and B pins of one encoder: :meth:`step` moves whole quadrature cycles."""

    # One clockwise cycle from idle (both high, pulled up): A low, B low, A high, B high.
    _FORWARD = (("a", False), ("b", False), ("a", True), ("b", True))
    _BACKWARD = (("b", False), ("a", False), ("b", True), ("a", True))

    def __init__(self, factory: MockFactory, pin_a: int, pin_b: int) -> None:
        self._pins = {"a": factory.pin(pin_a), "b": factory.pin(pin_b)}
        self._lock = threading.Lock()
        self.position = 0

    def step(self, cycles: int) -> None:
        sequence = self._FORWARD if cycles > 0 else self._BACKWARD
        with self._lock:
            for _ in range(abs(cycles)):
                for name, level in sequence:
                    pin = self._pins[name]
                    if level:
                        pin.drive_high()
                    else:
                        pin.drive_low()
                self.position += 1 if cycles > 0 else -1


class EchoTriggerPin(MockPWMPin):  # type: ignore[misc]
    """A trigger pin that answers like an HC-SR04 wired to ``echo_pin``.

    Create it with ``factory.pin(n, pin_class=EchoTriggerPin, echo_pin=..., range_at=...)``.
    It derives from ``MockPWMPin`` only so that it can live in a :func:`mock_factory`
    (gpiozero refuses to mix PWM and non-PWM pin classes in one factory).
    """

    def __init__(
        self,
        factory: Any,
        info: Any,
        echo_pin: MockPin | None = None,
        range_at: Callable[[], float | None] | None = None,
        stuck_high: bool = False,
        synchronous: bool = False,
    ) -> None:
        super().__init__(factory, info)
        self.echo_pin = echo_pin
        self.range_at = range_at or (lambda: None)
        self.stuck_high = stuck_high
        self.synchronous = synchronous
        self._echo_thread: threading.Thread | None = None
        self.pings = 0

    def _set_state(self, value: bool) -> None:
        super()._set_state(value)
        if not value or self.echo_pin is None:
            return
        self.pings += 1
        if self.stuck_high:
            self.echo_pin.drive_high()
            return
        distance = self.range_at()
        if distance is None:
            return  # nothing comes back: no edges at all
        echo_time_s = 2.0 * distance / SPEED_OF_SOUND_M_S
        if self.synchronous:
            # Simulated time (the factory's timing): the whole pulse happens now, in order.
            timing = self._factory.timing
            timing.sleep(0.0005)
            self.echo_pin.drive_high()
            timing.sleep(echo_time_s)
            self.echo_pin.drive_low()
            return
        if self._echo_thread is not None:
            self._echo_thread.join()
        self._echo_thread = threading.Thread(target=self._echo, args=(echo_time_s,), daemon=True)
        self._echo_thread.start()

    def _echo(self, echo_time_s: float) -> None:
        assert self.echo_pin is not None
        time.sleep(0.0005)  # the 8-cycle 40 kHz burst before ECHO rises
        self.echo_pin.drive_high()
        time.sleep(echo_time_s)
        self.echo_pin.drive_low()
