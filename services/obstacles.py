"""Obstacles: the three ultrasonics stop the drive, and a blocked direction cannot be commanded.

While the drive moves, the sensor that looks where the robot is going is polled; a range
under its threshold stops the drive at once and is reported (which sensor, how near).
:meth:`ObstacleGuard.drive` refuses a command into a blocked direction: forward when the
front is blocked, a left turn when the left is, a right turn when the right is. Reversing is
always allowed (there is no rear sensor, and backing away is how the robot gets free).
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass

from drivers.motors import DriveBase
from drivers.ultrasonic import Ultrasonic
from services.workers import DeviceWorker

log = logging.getLogger("robotd.obstacles")


@dataclass(frozen=True)
class Blocked:
    side: str
    distance_m: float


class ObstacleGuard:
    def __init__(
        self,
        drive: DriveBase | None,
        sensors: dict[str, Ultrasonic],
        thresholds_m: dict[str, float],
        worker: DeviceWorker,
        *,
        max_speed: float = 1.0,
    ) -> None:
        self.drive_base = drive
        self.sensors = sensors
        self.thresholds_m = thresholds_m
        self.worker = worker
        self.max_speed = max_speed
        self.latest: dict[str, float | None] = dict.fromkeys(sensors)
        self.blocked: Blocked | None = None
        self.stops = 0
        self._moving = asyncio.Event()
        self._command = (0.0, 0.0)

    @staticmethod
    def directions(left: float, right: float) -> set[str]:
        """Which sensors guard a command: its forward part and its turn."""
        sides: set[str] = set()
        if left + right > 0:
            sides.add("front")
        if right > left:
            sides.add("left")
        elif left > right:
            sides.add("right")
        return sides

    async def check(self, side: str) -> float | None:
        sensor = self.sensors.get(side)
        if sensor is None:
            return None
        reading = await self.worker.call(sensor.read)
        self.latest[side] = reading.distance_m
        return reading.distance_m

    async def drive(self, left: float, right: float) -> Blocked | None:
        """Command the drive, unless a guarding sensor is blocked; returns what blocks it."""
        if self.drive_base is None:
            return Blocked("drive", 0.0)
        left, right = left * self.max_speed, right * self.max_speed
        for side in sorted(self.directions(left, right)):
            distance = await self.check(side)
            if distance is not None and distance < self.thresholds_m.get(side, 0.0):
                self.blocked = Blocked(side, distance)
                self.stop()
                log.warning("obstacle blocks drive side=%s distance_m=%.2f", side, distance)
                return self.blocked
        self.blocked = None
        self._command = (left, right)
        self.drive_base.drive(left, right)
        self._moving.set()
        return None

    @property
    def moving(self) -> bool:
        """True while a drive command other than stop is in force."""
        return self._command != (0.0, 0.0)

    def stop(self) -> None:
        self._command = (0.0, 0.0)
        self._moving.clear()
        if self.drive_base is not None:
            self.drive_base.stop()

    async def run(self) -> None:
        """While moving, poll the guarding sensors; stop at the first one too near."""
        while True:
            await self._moving.wait()
            for side in sorted(self.directions(*self._command)):
                if not self._moving.is_set():
                    break
                distance = await self.check(side)
                if (
                    distance is not None
                    and distance < self.thresholds_m.get(side, 0.0)
                    and self._moving.is_set()
                ):
                    self.blocked = Blocked(side, distance)
                    self.stops += 1
                    self.stop()
                    log.warning("obstacle stop side=%s distance_m=%.2f", side, distance)
                # The ping cycle (echoes must die away) is waited here, not in the driver,
                # so the other services run meanwhile.
                await asyncio.sleep(self.sensors[side].cycle_s if side in self.sensors else 0.06)
            await asyncio.sleep(0)
