"""Differential-drive odometry, compass fusion, pose interpolation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.odometry import DiffDriveOdometry, Pose, PoseEstimator, PoseHistory, wrap

TICK = math.pi * 0.065 / 20  # metres per tick of the default wheel
TRACK = 0.15


def test_straight_line_and_spin_in_place() -> None:
    est = PoseEstimator(DiffDriveOdometry(TICK, TRACK), yaw_rad=0.0)
    est.wheels(0, 0)
    est.wheels(100, 100)
    assert est.x_m == pytest.approx(100 * TICK)
    assert est.y_m == pytest.approx(0.0)
    quarter = round((math.pi / 2) * TRACK / 2 / TICK)  # each wheel's arc for a 90° spin
    est.wheels(100 - quarter, 100 + quarter)
    assert est.yaw_rad == pytest.approx(math.pi / 2, abs=TICK / TRACK * 2)
    assert est.x_m == pytest.approx(100 * TICK)  # spinning does not move the centre


def test_arc_uses_the_midpoint_heading() -> None:
    est = PoseEstimator(DiffDriveOdometry(0.001, 0.2), yaw_rad=0.0)
    est.wheels(0, 0)
    # Many small steps around a quarter circle of radius 1 m: left radius 0.9, right 1.1.
    for k in range(1, 1001):
        est.wheels(round(k * 0.9 * math.pi / 2), round(k * 1.1 * math.pi / 2))
    assert est.x_m == pytest.approx(1.0, abs=0.01)
    assert est.y_m == pytest.approx(1.0, abs=0.01)
    assert est.yaw_rad == pytest.approx(math.pi / 2, abs=0.01)


def test_compass_corrects_wheel_drift_and_wheels_carry_a_fast_turn() -> None:
    est = PoseEstimator(DiffDriveOdometry(TICK, TRACK), compass_time_constant_s=2.0, yaw_rad=0.0)
    est.wheels(0, 0)
    # The wheels think the robot turned 0.2 rad; the compass keeps saying 0.
    drift = round(0.2 * TRACK / 2 / TICK)
    est.wheels(-drift, drift)
    for k in range(1, 200):  # 20 s of compass at 10 Hz
        est.compass(0.0, int(k * 0.1e9))
    assert est.yaw_rad is not None
    assert abs(est.yaw_rad) < 0.001
    # A fast 90° turn within 0.1 s: carried by the wheels at once.
    quarter = round((math.pi / 2) * TRACK / 2 / TICK)
    est.wheels(-drift - quarter, drift + quarter)
    turned = 2 * quarter * TICK / TRACK  # π/2 to the nearest tick
    assert est.yaw_rad == pytest.approx(turned, abs=0.002)
    est.compass(math.pi / 2, int(200 * 0.1e9))  # the compass agrees within a tick
    assert est.yaw_rad == pytest.approx(turned, abs=0.01)


def test_pose_history_interpolates_including_across_pi() -> None:
    history = PoseHistory()
    history.append(Pose(0, 0.0, 0.0, math.radians(170)))
    history.append(Pose(1_000_000_000, 1.0, 2.0, math.radians(-170)))
    mid = history.at(500_000_000)
    assert (mid.x_m, mid.y_m) == pytest.approx((0.5, 1.0))
    assert abs(wrap(mid.yaw_rad - math.pi)) < 1e-9  # through 180°, not through 0°
    assert history.at(-5).x_m == 0.0 and history.at(5_000_000_000).x_m == 1.0
    with pytest.raises(ValueError, match="time order"):
        history.append(Pose(10, 0, 0, 0))


def test_pose_history_is_bounded() -> None:
    history = PoseHistory(capacity=10, path_capacity=8)
    for k in range(1000):
        history.append(Pose(k, float(k), 0.0, 0.0))
        assert len(history) <= 11  # trimmed a tenth at a time
        assert len(history.path()) <= 8
    assert history.at(0).x_m >= 989.0  # the oldest kept
    path = [row[1] for row in history.path()]
    assert path[0] == 0.0 and path[-1] >= 1000 - 5 * 128  # the whole run, thinned
    assert path == sorted(path)


def test_pose_history_path_is_every_fifth_pose_until_it_fills() -> None:
    history = PoseHistory(capacity=10, path_capacity=1000)
    for k in range(100):
        history.append(Pose(k, float(k), 0.0, 0.0))
    assert [row[1] for row in history.path()] == [float(k) for k in range(0, 100, 5)]


def _stand(est: PoseEstimator, readings: list[float], start_ns: int) -> None:
    """The robot standing: a wheel update every 20 ms, a compass reading every 100 ms."""
    left, right = est.odometry._last or (0, 0)
    for k, yaw in enumerate(readings):
        for _ in range(5):
            est.wheels(left, right)
        est.compass(yaw, start_ns + int(k * 0.1e9))


def test_standing_the_yaw_is_the_compass_mean_since_the_robot_stopped() -> None:
    """After a turn the wheels leave the yaw a tick off (4 deg); standing, the estimate comes
    to the mean of the readings (0.7 deg each), not a 0.3 s average of the last few."""
    rng = np.random.default_rng(5)
    truth = 0.5
    errors_mean, errors_old = [], []
    for _ in range(200):
        est = PoseEstimator(DiffDriveOdometry(TICK, TRACK), yaw_rad=truth + math.radians(4))
        est.wheels(0, 0)
        est.wheels(3, -3)  # the last ticks of a turn
        readings = (truth + np.radians(0.7) * rng.standard_normal(18)).tolist()
        _stand(est, readings, 0)
        assert est.yaw_rad is not None
        errors_mean.append(math.degrees(wrap(est.yaw_rad - truth)))
        # What a 0.3 s time constant alone gives from the same readings.
        yaw = truth + math.radians(4)
        for r in readings:
            yaw += 0.1 / 0.3 * (r - yaw)
        errors_old.append(math.degrees(yaw - truth))
    rms = float(np.sqrt(np.mean(np.square(errors_mean))))
    # 15 readings averaged (the first three are the robot counting as stopped): 0.7/sqrt(15).
    assert rms == pytest.approx(0.7 / math.sqrt(15), rel=0.2)
    assert rms < 0.65 * float(np.sqrt(np.mean(np.square(errors_old))))


def test_a_standing_robot_follows_a_compass_that_changes_within_its_time_constant() -> None:
    est = PoseEstimator(DiffDriveOdometry(TICK, TRACK), yaw_rad=0.0)
    est.wheels(0, 0)
    _stand(est, [0.0] * 600, 0)  # a minute: the mean's gain is down to its floor
    _stand(est, [0.1] * 300, int(60e9))  # the field moves 0.1 rad (a motor nearby)
    assert est.yaw_rad == pytest.approx(0.1 * (1 - math.exp(-3)), abs=0.01)  # 30 s = 3 tau


def test_a_tick_ends_the_standing_mean_and_a_reset_starts_one_at_the_next_reading() -> None:
    est = PoseEstimator(DiffDriveOdometry(TICK, TRACK), compass_time_constant_s=2.0, yaw_rad=0.0)
    est.wheels(0, 0)
    _stand(est, [0.0] * 100, 0)
    est.wheels(10, 10)  # driving: the compass pulls by dt / 2 s again
    est.compass(0.2, int(10.0e9))
    assert est.yaw_rad == pytest.approx(0.2 * 0.1 / 2.0)
    _stand(est, [0.2] * 5, int(10.1e9))  # stopped
    est.yaw_rad = None  # PoseService.reset_yaw after a calibration, then a reading at once
    est.compass(0.3, int(20e9))
    _stand(est, [0.1], int(20.1e9))
    assert est.yaw_rad == pytest.approx(0.2)  # the mean of the two


def test_a_drive_command_without_a_tick_still_ends_the_standing_mean() -> None:
    """A 2 deg correction turns the robot by less than a tick: the mean must start again,
    not average the old heading with the new one."""
    est = PoseEstimator(DiffDriveOdometry(TICK, TRACK), yaw_rad=0.0)
    est.wheels(0, 0)
    _stand(est, [0.0] * 50, 0)
    est.wheels(0, 0, driving=True)
    est.compass(0.035, int(5.0e9))
    _stand(est, [0.035] * 5, int(5.1e9))  # stood 0.5 s at the new heading
    assert est.yaw_rad == pytest.approx(0.035, abs=0.002)
