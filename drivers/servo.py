"""Pan and tilt hobby servos (SG90/MG90S class), on gpiozero or a PCA9685.

Wiring (gpiozero backend): signal (orange/yellow) to a GPIO pin, servo power (red) from a
separate 5 V supply with its ground joined to the Pi's. robotd's default pins are GPIO12
(pan) and GPIO13 (tilt), the Pi's hardware-PWM-capable pins.

Units: angles in degrees, pulse widths in microseconds. A command outside the configured
limits raises :class:`~drivers.errors.ServoLimitError` naming the limit; the limits are the
mechanics' end stops, so a servo that buzzes at one is told so rather than driven into it.

Settling: hobby servos report nothing back, so :class:`ServoMotion` models the move: travel
at ``speed_deg_per_s`` plus a fixed ``settle_s`` for the horn to stop ringing
(SG90: about 0.1 s per 60°, its datasheet). :meth:`PanTiltServo.move_to` returns the
time the horn is expected to have arrived. :meth:`release` stops the pulses: a released
servo holds by friction and does not twitch with software-PWM jitter.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from drivers.errors import ServoLimitError
from drivers.pca9685 import PCA9685
from drivers.timing import SYSTEM, Timing


@dataclass(frozen=True)
class ServoLimits:
    """Angle limits (degrees) and the pulse widths (µs) that the two limits map to."""

    min_angle_deg: float = -90.0
    max_angle_deg: float = 90.0
    min_pulse_us: float = 500.0
    max_pulse_us: float = 2500.0

    def __post_init__(self) -> None:
        if not self.min_angle_deg < self.max_angle_deg:
            raise ValueError("servo min_angle_deg must be below max_angle_deg")
        if not 0 < self.min_pulse_us < self.max_pulse_us < 20000:
            raise ValueError("servo pulse widths must satisfy 0 < min < max < 20000 µs")

    def pulse_us(self, angle_deg: float) -> float:
        span = self.max_angle_deg - self.min_angle_deg
        fraction = (angle_deg - self.min_angle_deg) / span
        return self.min_pulse_us + fraction * (self.max_pulse_us - self.min_pulse_us)


@dataclass(frozen=True)
class ServoMotion:
    """Settle-time model: ``|Δangle| / speed + settle`` seconds."""

    speed_deg_per_s: float = 600.0
    settle_s: float = 0.08

    def travel_s(self, from_deg: float | None, to_deg: float) -> float:
        if from_deg is None:  # position unknown (just started): assume the longest swing
            return 180.0 / self.speed_deg_per_s + self.settle_s
        return abs(to_deg - from_deg) / self.speed_deg_per_s + self.settle_s


class _Output(Protocol):
    def set_angle(self, angle_deg: float) -> None: ...

    def release(self) -> None: ...

    def close(self) -> None: ...


class _GpiozeroOutput:
    def __init__(self, pin: int, limits: ServoLimits, pin_factory: Any) -> None:
        from gpiozero import AngularServo

        # initial_angle=None: do not snap to centre on construction (it can hit end stops).
        self.device = AngularServo(
            pin,
            initial_angle=None,
            min_angle=limits.min_angle_deg,
            max_angle=limits.max_angle_deg,
            min_pulse_width=limits.min_pulse_us / 1e6,
            max_pulse_width=limits.max_pulse_us / 1e6,
            frame_width=0.020,
            pin_factory=pin_factory,
        )

    def set_angle(self, angle_deg: float) -> None:
        self.device.angle = angle_deg

    def release(self) -> None:
        self.device.detach()

    def close(self) -> None:
        self.device.close()


class _PCA9685Output:
    def __init__(self, controller: PCA9685, channel: int, limits: ServoLimits) -> None:
        self.controller, self.channel, self.limits = controller, channel, limits

    def set_angle(self, angle_deg: float) -> None:
        self.controller.set_pulse_us(self.channel, self.limits.pulse_us(angle_deg))

    def release(self) -> None:
        self.controller.release(self.channel)

    def close(self) -> None:
        self.release()


class PanTiltServo:
    """One axis of the pan/tilt head.

    Build with :meth:`on_gpio` or :meth:`on_pca9685`. ``name`` ("pan", "tilt") appears in
    errors.
    """

    def __init__(
        self,
        name: str,
        output: _Output,
        limits: ServoLimits,
        motion: ServoMotion,
        timing: Timing = SYSTEM,
    ) -> None:
        self.name = name
        self.limits = limits
        self.motion = motion
        self._output = output
        self._clock = timing.monotonic
        #: Last commanded angle; None until the first move (position unknown).
        self.angle_deg: float | None = None
        self.arrival_s = 0.0
        self.released = True

    @property
    def output(self) -> _Output:
        """What makes the pulses: a gpiozero servo on a pin, or a PCA9685 channel."""
        return self._output

    @classmethod
    def on_gpio(
        cls,
        name: str,
        pin: int,
        limits: ServoLimits,
        motion: ServoMotion,
        *,
        pin_factory: Any = None,
        timing: Timing = SYSTEM,
    ) -> PanTiltServo:
        return cls(name, _GpiozeroOutput(pin, limits, pin_factory), limits, motion, timing)

    @classmethod
    def on_pca9685(
        cls,
        name: str,
        controller: PCA9685,
        channel: int,
        limits: ServoLimits,
        motion: ServoMotion,
        *,
        timing: Timing = SYSTEM,
    ) -> PanTiltServo:
        return cls(name, _PCA9685Output(controller, channel, limits), limits, motion, timing)

    def move_to(self, angle_deg: float) -> float:
        """Command an angle; returns the clock time at which the horn has settled there."""
        lo, hi = self.limits.min_angle_deg, self.limits.max_angle_deg
        if angle_deg < lo:
            raise ServoLimitError(
                f"{self.name} servo: {angle_deg:g}° is below min_angle_deg {lo:g}°", part=self.name
            )
        if angle_deg > hi:
            raise ServoLimitError(
                f"{self.name} servo: {angle_deg:g}° is above max_angle_deg {hi:g}°", part=self.name
            )
        travel = self.motion.travel_s(self.angle_deg, angle_deg)
        self._output.set_angle(angle_deg)
        self.angle_deg = angle_deg
        self.released = False
        self.arrival_s = self._clock() + travel
        return self.arrival_s

    def release(self) -> None:
        """Stop the pulses. The horn stays where it is (held by friction), so the next
        move's travel is still estimated from the last commanded angle."""
        self._output.release()
        self.released = True

    def close(self) -> None:
        self._output.close()
