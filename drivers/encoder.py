"""Quadrature wheel encoders on gpiozero's ``RotaryEncoder``.

Wiring: channel A and B of each wheel's encoder to two GPIO inputs (internal pull-ups on),
encoder VCC to 3.3 V (a 5 V encoder needs level shifting). robotd's defaults: left A/B on
GPIO5/GPIO6, right A/B on GPIO19/GPIO26.

gpiozero counts one step per full quadrature cycle (four edges) and tolerates contact
wiggle; ``max_steps=0`` makes the count unbounded, as odometry needs (the default of 16
would clamp it). Direction comes from the phase order, so reversing a wheel counts down.
``invert`` flips the sign for the wheel mounted mirror-image.

At speed a Pi misses edges of a high-count shaft encoder (gpiozero#1062): keep the
encoder on the wheel side of the gearbox, or count in hardware.
"""

from __future__ import annotations

from typing import Any


class WheelEncoder:
    """One wheel's tick counter. ``ticks`` is signed and unbounded; forward is positive."""

    def __init__(
        self, pin_a: int, pin_b: int, *, invert: bool = False, pin_factory: Any = None
    ) -> None:
        from gpiozero import RotaryEncoder

        self._device = RotaryEncoder(pin_a, pin_b, max_steps=0, pin_factory=pin_factory)
        self._sign = -1 if invert else 1

    @property
    def device(self) -> Any:
        """The gpiozero ``RotaryEncoder`` counting the edges (its ``pin_factory`` says whose
        pins)."""
        return self._device

    @property
    def ticks(self) -> int:
        # gpiozero updates steps from its callback thread with a single int store.
        return self._sign * int(self._device.steps)

    def reset(self) -> None:
        self._device.steps = 0

    def close(self) -> None:
        self._device.close()
