"""Obstacles: the ultrasonics stop the drive and refuse a blocked direction, naming the sensor."""

from __future__ import annotations

import asyncio

from drivers.emulated.gpio import EchoTriggerPin
from drivers.emulated.timing import ManualTiming
from drivers.motors import DriveBase
from drivers.ultrasonic import Ultrasonic
from robot.sim.robot import SimPinFactory
from services.obstacles import ObstacleGuard
from services.workers import DeviceWorker

PINS = {"front": (24, 25), "left": (20, 21), "right": (7, 8)}


def guard_with(ranges: dict[str, float | None]) -> tuple[ObstacleGuard, DriveBase, SimPinFactory]:
    timing = ManualTiming()
    factory = SimPinFactory(timing)
    sensors = {}
    for side, (trigger, echo) in PINS.items():
        echo_pin = factory.pin(echo)
        factory.pin(
            trigger,
            pin_class=EchoTriggerPin,
            echo_pin=echo_pin,
            range_at=lambda s=side: ranges[s],
            synchronous=True,
        )
        sensors[side] = Ultrasonic(side, trigger, echo, pin_factory=factory, timing=timing)
    drive = DriveBase(17, 27, 22, 23, pin_factory=factory)
    thresholds = {"front": 0.25, "left": 0.12, "right": 0.12}
    return (
        ObstacleGuard(drive, sensors, thresholds, DeviceWorker("ultrasonic", inline=True)),
        drive,
        factory,
    )


def test_a_blocked_direction_cannot_be_commanded_and_the_sensor_is_named() -> None:
    ranges: dict[str, float | None] = {"front": 0.20, "left": 1.0, "right": 0.08}

    async def scenario() -> None:
        guard, drive, factory = guard_with(ranges)
        blocked = await guard.drive(0.5, 0.5)
        assert (
            blocked is not None
            and blocked.side == "front"
            and abs(blocked.distance_m - 0.20) < 0.01
        )
        assert not drive.is_moving and factory.pin(17).state == 0
        assert await guard.drive(-0.5, -0.5) is None  # reversing away is always allowed
        assert drive.is_moving
        assert await guard.drive(-0.3, 0.3) is None  # turning left: the left is clear
        right_turn = await guard.drive(0.3, -0.3)  # turning right: 8 cm on the right
        assert right_turn is not None and right_turn.side == "right"
        assert not drive.is_moving

    asyncio.run(scenario())


def test_an_obstacle_appearing_while_driving_stops_the_drive() -> None:
    ranges: dict[str, float | None] = {"front": 2.0, "left": None, "right": None}

    async def scenario() -> None:
        guard, drive, _ = guard_with(ranges)
        watcher = asyncio.create_task(guard.run())
        assert await guard.drive(0.5, 0.5) is None
        await asyncio.sleep(0.05)
        assert drive.is_moving
        ranges["front"] = 0.15  # someone steps in front of the robot
        for _ in range(50):
            await asyncio.sleep(0.01)
            if not drive.is_moving:
                break
        watcher.cancel()
        assert not drive.is_moving
        assert guard.stops == 1 and guard.blocked is not None and guard.blocked.side == "front"

    asyncio.run(scenario())
