"""Pan/tilt servos: gpiozero AngularServo on MockPWMPin, and the PCA9685 backend."""

from __future__ import annotations

import pytest
from gpiozero.pins.mock import MockFactory, MockPWMPin

from drivers.emulated.pca9685 import PCA9685Emulator
from drivers.emulated.smbus import EmulatedSMBus
from drivers.emulated.timing import ManualTiming
from drivers.errors import ServoLimitError
from drivers.pca9685 import PCA9685
from drivers.servo import PanTiltServo, ServoLimits, ServoMotion

LIMITS = ServoLimits(
    min_angle_deg=-80.0, max_angle_deg=70.0, min_pulse_us=600.0, max_pulse_us=2400.0
)


def pulse_us(pin: MockPWMPin) -> float:
    return float(pin.state) / float(pin.frequency) * 1e6


def test_servo_pulse_widths_at_min_centre_and_max(pin_factory: MockFactory) -> None:
    servo = PanTiltServo.on_gpio("pan", 12, LIMITS, ServoMotion())
    pin = pin_factory.pin(12)
    assert pin.frequency is None  # no snap to centre on construction
    servo.move_to(-80.0)
    assert pin.frequency == 50
    assert pulse_us(pin) == pytest.approx(600.0)
    servo.move_to(-5.0)  # the middle of -80..70
    assert pulse_us(pin) == pytest.approx(1500.0)
    servo.move_to(70.0)
    assert pulse_us(pin) == pytest.approx(2400.0)
    servo.close()


def test_servo_out_of_limit_command_is_rejected_naming_the_limit(pin_factory: MockFactory) -> None:
    servo = PanTiltServo.on_gpio("tilt", 13, LIMITS, ServoMotion())
    servo.move_to(10.0)
    with pytest.raises(ServoLimitError, match="above max_angle_deg 70"):
        servo.move_to(71.0)
    with pytest.raises(ServoLimitError, match="below min_angle_deg -80") as caught:
        servo.move_to(-90.0)
    assert isinstance(caught.value, ValueError)
    assert pulse_us(pin_factory.pin(13)) == pytest.approx(LIMITS.pulse_us(10.0))  # unchanged
    servo.close()


def test_servo_settle_model_and_release(pin_factory: MockFactory) -> None:
    servo = PanTiltServo.on_gpio(
        "pan",
        12,
        LIMITS,
        ServoMotion(speed_deg_per_s=300.0, settle_s=0.05),
        timing=ManualTiming(100.0),
    )
    servo.move_to(0.0)
    assert servo.move_to(30.0) == pytest.approx(100.0 + 30.0 / 300.0 + 0.05)
    servo.release()
    pin = pin_factory.pin(12)
    assert pin.frequency is None
    assert pin.state == 0
    assert servo.move_to(60.0) == pytest.approx(100.0 + 0.1 + 0.05)  # still known to be at 30
    servo.close()


def test_pca9685_servo_pulses_and_release() -> None:
    bus = EmulatedSMBus()
    chip = PCA9685Emulator()
    bus.attach(0x40, chip)
    controller = PCA9685(bus, timing=ManualTiming())
    assert chip.frequency_hz == pytest.approx(50.0, rel=0.01)
    servo = PanTiltServo.on_pca9685("pan", controller, 3, LIMITS, ServoMotion())
    for angle, expected in ((-80.0, 600.0), (-5.0, 1500.0), (70.0, 2400.0)):
        servo.move_to(angle)
        got = chip.pulse_us(3)
        assert got is not None
        assert got == pytest.approx(expected, abs=5.0)  # one count ≈ 4.9 µs
    with pytest.raises(ServoLimitError):
        servo.move_to(75.0)
    servo.release()
    assert chip.pulse_us(3) is None
