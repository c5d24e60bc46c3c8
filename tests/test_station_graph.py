"""The stations' pose graph (services/mapping/stations.py) and the corrections it makes to
the outputs (services/mapping/corrections.py), on sweeps cast in the simulated hall."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot.sim.scenarios import scenario
from robot.sim.world import directions
from services.mapping.corrections import corrected_path, corrected_points, correction
from services.mapping.mapper import Pose, compose, relative
from services.messages import SweepPoint

HEIGHT_M = 0.3  # the head's scan plane


def sweep(station: int, truth: Pose, believed: Pose) -> list[SweepPoint]:
    """A level sweep (pan -90..90 deg in 2 deg steps) of the hall from ``truth``, its
    points placed in the world as the robot computes them: from the pose it ``believed``."""
    world = scenario("hall").world
    pans = np.radians(np.arange(-90.0, 90.1, 2.0))
    origins = np.repeat([[truth[0], truth[1], HEIGHT_M]], len(pans), axis=0)
    ranges = world.cast(origins, directions(truth[2] + pans), 0.0)
    points = []
    for step, (pan, r) in enumerate(zip(pans, ranges, strict=True)):
        if not math.isfinite(r) or r > 40.0:
            continue
        x, y, _ = compose(believed, (r * math.cos(pan), r * math.sin(pan), 0.0))
        points.append(
            SweepPoint(
                stamp_ns=0,
                station=station,
                step=step,
                pan_deg=math.degrees(pan),
                tilt_deg=0.0,
                samples_m=(float(r),),
                range_m=float(r),
                x_m=x,
                y_m=y,
                z_m=HEIGHT_M,
                pose_x_m=believed[0],
                pose_y_m=believed[1],
                pose_yaw_rad=believed[2],
            )
        )
    return points


def test_a_return_to_the_first_station_closes_the_loop_and_undoes_the_drift() -> None:
    pytest.importorskip("gtsam")
    from services.mapping.stations import StationGraph

    start = (2.5, 2.5, math.radians(35.0))
    away = (6.0, 2.2, math.radians(90.0))
    back = (2.55, 2.45, math.radians(34.0))
    drift = (0.25, -0.15, 0.0)  # the odometry's error on the way back (the compass is right)
    believed_back = (back[0] + drift[0], back[1] + drift[1], back[2])
    graph = StationGraph()
    graph.add(sweep(1, start, start), start)
    graph.add(sweep(2, away, away), away)
    third = sweep(3, back, believed_back)
    optimised = graph.add(third, believed_back)
    assert graph.stats.loops_accepted == 1, graph.stats
    # The odometry's 29 cm, down to the graph's compromise with the wheels (5.3 cm).
    assert math.hypot(optimised[0] - back[0], optimised[1] - back[1]) < 0.07, optimised
    # The station's points move with it, back onto the walls they were cast from.
    moved = corrected_points(third, graph.corrections())
    true_points = sweep(3, back, back)
    error = [
        math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) for a, b in zip(moved, true_points, strict=True)
    ]
    assert float(np.median(error)) < 0.08, np.median(error)


def test_a_scan_of_another_place_is_no_loop() -> None:
    pytest.importorskip("gtsam")
    from services.mapping.stations import StationGraph

    graph = StationGraph()
    start = (2.5, 2.5, 0.0)
    graph.add(sweep(1, start, start), start)
    graph.add(sweep(2, (4.0, 2.5, 0.0), (4.0, 2.5, 0.0)), (4.0, 2.5, 0.0))
    # Truly in the hall's far corner, believed back at the start.
    graph.add(sweep(3, (22.5, 17.5, 1.0), (2.6, 2.5, 1.0)), (2.6, 2.5, 1.0))
    assert graph.stats.loops_accepted == 0 and graph.stats.loops_rejected == 1


def test_corrections_move_points_and_interpolate_the_path_between_stations() -> None:
    odometry, optimised = (1.0, 0.0, 0.0), (1.0, 0.2, math.radians(2.0))
    t = correction(odometry, optimised)
    assert compose(t, odometry) == pytest.approx(optimised)
    corrections = {1: (0.0, 0.0, 0.0), 2: t}
    path = [
        (0.0, 0.0, 0.0, 0.0),
        (5.0, 0.5, 0.0, 0.0),
        (10.0, 1.0, 0.0, 0.0),
        (20.0, 1.0, 0.0, 0.0),
    ]
    out = corrected_path(path, [0.0, 10.0], corrections)
    assert out[0] == pytest.approx(path[0])
    assert out[2][1:] == pytest.approx(optimised)  # at station 2's time: its optimised pose
    assert out[3][1:] == pytest.approx(optimised)  # after the last station: its correction
    half = relative((0.5, 0.0, 0.0), out[1][1:])
    assert 0.0 < half[1] < 0.2 and 0.0 < half[2] < math.radians(2.0)  # part way
    assert corrected_path(path, [0.0, 10.0], {}) == path
