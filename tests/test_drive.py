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


def test_the_motors_command_reaches_the_pose_before_a_wheel_ticks(
    pin_factory: MockFactory,
) -> None:
    """The pose service asks the drive base at every update: a command since the last one
    ends the compass's standing mean, and a spin on the spot marks the pose, so the URG map
    keeps the scan out (the body turns before the first tick). Both go into the recording
    for replay."""
    import asyncio
    from typing import Any

    from services.pose import PoseService
    from services.workers import DeviceWorker

    left, right = WheelEncoder(5, 6), WheelEncoder(19, 26, invert=True)
    drive = DriveBase(17, 27, 22, 23)
    recorded: list[dict[str, Any]] = []

    class Recorder:
        def record(self, topic: str, stamp_ns: int, message: dict[str, Any]) -> None:
            if topic == "/raw/wheels":
                recorded.append(message)

    async def updates() -> list[tuple[bool, bool]]:
        pose = PoseService(left, right, None, DeviceWorker("i2c", inline=True),
                           metres_per_tick=0.01, track_width_m=0.15, drive=drive)  # fmt: skip
        pose.recorder = Recorder()  # type: ignore[assignment]
        pose.estimator.yaw_rad = 0.0
        seen = []
        for command in ("stand", "spin", "pulse", "stand"):
            if command == "spin":
                drive.drive(-0.3, 0.3)
            elif command == "pulse":  # forward, stopped again before the next update
                drive.drive(0.3, 0.3)
                drive.stop()
            update = pose.update_wheels()
            seen.append((recorded[-1]["driving"], update.spinning))
        return seen

    try:
        assert asyncio.run(updates()) == [(False, False), (True, True), (True, False),
                                          (False, False)]  # fmt: skip
    finally:
        drive.close()
        left.close()
        right.close()
