"""Compass calibration: spin the robot in place, fit hard/soft iron, store the result.

The robot turns on the spot (left side backward, right side forward) while the compass is
sampled; the wheel encoders say when it has turned far enough (``turns`` full turns, a
little over two: every heading, each seen twice, :data:`TURNS`). Do it where the robot
will work, with the motors, servos and battery in their final places: they are the hard
iron being measured. The result goes to the state directory (``[compass]
calibration_file``) and is loaded by every later run.

:class:`CalibrationSpin` is the procedure without the waiting, so the ``robotd calibrate
compass`` command (blocking) and the daemon (asyncio, before its first sweep) share it.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from dataclasses import asdict
from pathlib import Path

from drivers.compass import CompassCalibration, fit_calibration
from robot.hardware import Robot, calibration_path
from services.export import atomic_write
from services.workers import DeviceWorker

log = logging.getLogger("robotd.calibrate")

#: Full turns of the spin, and the pause between readings (s). The fit's hard-iron offset is
#: good to the compass's noise over the square root of the readings, and a tenth of a
#: microtesla off a 25 µT field is 0.23° of heading at the worst heading. With 1.25 turns
#: read at 20 Hz (100 readings) the simulated robots' offsets were 0.066 / 0.055 µT off
#: (rms, 40 robots; 0.19 µT the worst), and a robot's map turned with its compass's error
#: at its start heading (0.28° at worst: its map 80 % within 6 cm, docs/fleet.md). 2.25
#: turns at the QMC5883L's 50 Hz take about twice as long and read 439: 0.037 / 0.021 µT
#: (0.08 µT the worst).
TURNS = 2.25
SAMPLE_INTERVAL_S = 0.02


class CalibrationError(RuntimeError):
    """The calibration could not be done; the message says what is missing."""


class CalibrationSpin:
    """One calibration: :meth:`start`, then :meth:`sample` until it says done, :meth:`finish`."""

    def __init__(
        self, robot: Robot, *, turns: float = TURNS, speed: float = 0.4, timeout_s: float = 60.0
    ) -> None:
        if robot.compass is None:
            raise CalibrationError(f"no compass: {robot.problems.get('compass')}")
        if robot.drive is None:
            raise CalibrationError(f"no drive: {robot.problems.get('motors')}")
        if robot.left_encoder is None or robot.right_encoder is None:
            raise CalibrationError("the encoders are needed to know when a full turn is done")
        self.robot, self.turns, self.speed, self.timeout_s = robot, turns, speed, timeout_s
        self.compass, self.drive = robot.compass, robot.drive
        self.left, self.right = robot.left_encoder, robot.right_encoder
        enc = robot.config.encoders
        self._metres_per_tick = enc.metres_per_tick
        self._track = enc.track_width_m
        self.samples: list[tuple[float, float]] = []
        self.yaw = 0.0

    def start(self) -> None:
        self._start_ticks = (self.left.ticks, self.right.ticks)
        self._deadline = self.robot.timing.monotonic() + self.timeout_s
        log.info("compass calibration start turns=%g speed=%g", self.turns, self.speed)
        self.drive.drive(-self.speed, self.speed)

    def sample(self) -> bool:
        """Take one reading; True when the turn is complete."""
        if self.robot.timing.monotonic() > self._deadline:
            self.drive.stop()
            raise CalibrationError(
                f"turned {math.degrees(abs(self.yaw)):.0f}° in {self.timeout_s:g} s; "
                "the wheels may be blocked or the encoders unplugged"
            )
        field = self.compass.read_field()
        if not field.overflow:
            self.samples.append((field.x_ut, field.y_ut))
        d_left = (self.left.ticks - self._start_ticks[0]) * self._metres_per_tick
        d_right = (self.right.ticks - self._start_ticks[1]) * self._metres_per_tick
        self.yaw = (d_right - d_left) / self._track
        return abs(self.yaw) >= self.turns * 2 * math.pi

    def finish(self) -> tuple[CompassCalibration, Path]:
        self.drive.stop()
        try:
            calibration = fit_calibration(self.samples)
        except ValueError as exc:
            raise CalibrationError(str(exc)) from exc
        path = calibration_path(self.robot.config)
        atomic_write(path, (json.dumps(asdict(calibration), indent=2) + "\n").encode())
        self.compass.calibration = calibration
        log.info(
            "compass calibration saved path=%s samples=%d offset_x_ut=%.2f offset_y_ut=%.2f scale_x=%.4f scale_y=%.4f",
            path,
            len(self.samples),
            calibration.offset_x_ut,
            calibration.offset_y_ut,
            calibration.scale_x,
            calibration.scale_y,
        )
        return calibration, path


def calibrate_compass(
    robot: Robot,
    *,
    turns: float = TURNS,
    speed: float = 0.4,
    timeout_s: float = 60.0,
    sample_interval_s: float = SAMPLE_INTERVAL_S,
) -> tuple[CompassCalibration, Path, int]:
    """Blocking: spin, fit and save; returns the calibration, where it went, and readings used."""
    spin = CalibrationSpin(robot, turns=turns, speed=speed, timeout_s=timeout_s)
    spin.start()
    try:
        while not spin.sample():
            time.sleep(sample_interval_s)
    finally:
        if robot.drive is not None:
            robot.drive.stop()
    calibration, path = spin.finish()
    return calibration, path, len(spin.samples)


async def calibrate_compass_async(
    robot: Robot,
    i2c: DeviceWorker,
    *,
    turns: float = TURNS,
    speed: float = 0.4,
    sample_interval_s: float = SAMPLE_INTERVAL_S,
) -> CompassCalibration:
    """The same spin inside the daemon: each reading on the I2C worker, never on the loop."""
    spin = CalibrationSpin(robot, turns=turns, speed=speed)
    spin.start()
    try:
        while not await i2c.call(spin.sample):
            await asyncio.sleep(sample_interval_s)
    finally:
        if robot.drive is not None:
            robot.drive.stop()
    calibration, _ = spin.finish()
    return calibration
