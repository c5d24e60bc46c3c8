"""Encoders and motors on gpiozero with mock pins."""

from __future__ import annotations

import pytest
from gpiozero.pins.mock import MockFactory

from drivers.emulated.gpio import QuadratureEncoderEmulator
from drivers.encoder import WheelEncoder
from drivers.motors import DriveBase


def test_encoder_counts_beyond_gpiozero_default_limit_in_both_directions(
    pin_factory: MockFactory,
) -> None:
    encoder = WheelEncoder(5, 6)
    wheel = QuadratureEncoderEmulator(pin_factory, 5, 6)
    wheel.step(250)  # gpiozero's default max_steps=16 would clamp this
    assert encoder.ticks == 250
    wheel.step(-300)
    assert encoder.ticks == -50
    encoder.close()


def test_encoder_invert_for_the_mirror_side(pin_factory: MockFactory) -> None:
    encoder = WheelEncoder(19, 26, invert=True)
    QuadratureEncoderEmulator(pin_factory, 19, 26).step(40)
    assert encoder.ticks == -40
    encoder.close()


def test_drive_sets_pwm_and_stops_on_close(pin_factory: MockFactory) -> None:
    drive = DriveBase(17, 27, 22, 23)
    drive.drive(0.5, -0.25)
    assert pin_factory.pin(17).state == pytest.approx(0.5)
    assert pin_factory.pin(27).state == 0
    assert pin_factory.pin(23).state == pytest.approx(0.25)
    with pytest.raises(ValueError, match=r"left motor speed 1\.5"):
        drive.drive(1.5, 0.0)
    drive.close()
    for pin in (17, 27, 22, 23):
        assert pin_factory.pin(pin).state == 0
