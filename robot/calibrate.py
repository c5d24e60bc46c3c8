"""``robotd calibrate compass``: spin the robot in place, fit hard/soft iron, store the result.

The robot turns on the spot (left side backward, right side forward) while the compass is
sampled; the wheel encoders say when it has turned far enough (``turns`` full turns, a
little over one so the fit sees every heading). Do it where the robot will work, with
the motors, servos and battery in their final places: they are the hard iron being
measured. The result goes to the state directory (``[compass] calibration_file``) and is
loaded by every later run.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

from drivers.compass import CompassCalibration, fit_calibration
from robot.hardware import Robot, calibration_path

log = logging.getLogger("robotd.calibrate")


class CalibrationError(RuntimeError):
    """The calibration could not be done; the message says what is missing."""


def calibrate_compass(
    robot: Robot,
    *,
    turns: float = 1.25,
    speed: float = 0.4,
    timeout_s: float = 60.0,
    sample_interval_s: float = 0.05,
) -> tuple[CompassCalibration, Path, int]:
    """Spin, fit and save; returns the calibration, where it was saved, and samples used."""
    compass, drive = robot.compass, robot.drive
    left, right = robot.left_encoder, robot.right_encoder
    if compass is None:
        raise CalibrationError(f"no compass: {robot.problems.get('compass')}")
    if drive is None:
        raise CalibrationError(f"no drive: {robot.problems.get('motors')}")
    if left is None or right is None:
        raise CalibrationError("the encoders are needed to know when a full turn is done")
    enc = robot.config.encoders
    metres_per_tick = math.pi * enc.wheel_diameter_m / enc.ticks_per_rev
    start_left, start_right = left.ticks, right.ticks
    samples: list[tuple[float, float]] = []
    yaw = 0.0
    deadline = time.monotonic() + timeout_s
    log.info("compass calibration start turns=%g speed=%g", turns, speed)
    drive.drive(-speed, speed)
    try:
        while abs(yaw) < turns * 2 * math.pi:
            if time.monotonic() > deadline:
                raise CalibrationError(
                    f"turned {math.degrees(abs(yaw)):.0f}° in {timeout_s:g} s; "
                    "the wheels may be blocked or the encoders unplugged"
                )
            field = compass.read_field()
            if not field.overflow:
                samples.append((field.x_ut, field.y_ut))
            d_left = (left.ticks - start_left) * metres_per_tick
            d_right = (right.ticks - start_right) * metres_per_tick
            yaw = (d_right - d_left) / enc.track_width_m
            time.sleep(sample_interval_s)
    finally:
        drive.stop()
    try:
        calibration = fit_calibration(samples)
    except ValueError as exc:
        raise CalibrationError(str(exc)) from exc
    path = calibration_path(robot.config)
    calibration.save(path)
    compass.calibration = calibration
    log.info(
        "compass calibration saved path=%s samples=%d offset_x_ut=%.2f offset_y_ut=%.2f scale_x=%.4f scale_y=%.4f",
        path,
        len(samples),
        calibration.offset_x_ut,
        calibration.offset_y_ut,
        calibration.scale_x,
        calibration.scale_y,
    )
    return calibration, path, len(samples)
