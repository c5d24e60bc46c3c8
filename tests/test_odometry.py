"""Differential-drive odometry, compass fusion, pose interpolation."""

from __future__ import annotations

import math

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
