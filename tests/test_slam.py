"""The pose graph's loop-closure search (services/mapping/slam.py) on simulated scans.

Figures on the real logs: bench/slam.py (docs/mapping.md).
"""

from __future__ import annotations

import dataclasses
import math

import pytest

pytest.importorskip("gtsam")

from bench import drift_worlds
from robot.sim.scanner import SimScanner, urg_angles
from services.mapping.grid import OccupancyGrid
from services.mapping.mapper import Scan, compose, insert_scan, relative
from services.mapping.slam import SlamMapper


def scan_at(index: int, pose: tuple[float, float, float], seed: int = 0) -> Scan:
    _, world = drift_worlds.draw(index, 0)
    scanner = SimScanner(world, pose, 0.8, seed=seed)
    return Scan(scanner.scan_mm(0.0) / 1000.0, urg_angles(), 0.0)


def submap_of(index: int, pose: tuple[float, float, float]) -> tuple[SlamMapper, OccupancyGrid]:
    slam = SlamMapper()
    grid = OccupancyGrid(slam.grid_settings)
    for k in range(10):
        pts, ranges = slam.points(scan_at(index, pose, seed=k))
        insert_scan(grid, pts, ranges, (0.0, 0.0, 0.0), slam.sensor_offset)
    return slam, grid


def test_a_revisit_off_by_most_of_the_window_is_found_to_the_centimetre() -> None:
    drawn, _ = drift_worlds.draw(3, 0)  # the cluttered room
    slam, grid = submap_of(3, drawn.pose)
    # The robot is back 30 cm and 5 degrees from where it mapped (its truth, in the submap's
    # frame), but its drifted estimate says another 0.9 m and 9 degrees off.
    truth_local = (0.3, -0.1, math.radians(5.0))
    truth = compose(drawn.pose, truth_local)
    pts, _ = slam.points(scan_at(3, truth, seed=99))
    guess = compose(truth_local, (0.6, -0.7, math.radians(-9.0)))
    own = slam.refiner.match(grid, pts, truth_local).score  # as the front end scored it
    found = slam._search(grid, pts, guess, own)
    assert found is not None
    error = relative(truth_local, found)
    assert math.hypot(error[0], error[1]) < 0.02 and abs(math.degrees(error[2])) < 0.3, error


def test_a_scan_of_another_place_is_not_a_loop() -> None:
    drawn, _ = drift_worlds.draw(3, 0)
    slam, grid = submap_of(3, drawn.pose)
    other, _ = drift_worlds.draw(1, 0)  # a corridor, not this room
    pts, _ = slam.points(scan_at(1, other.pose))
    own = slam.refiner.match(grid, pts, (0.0, 0.0, 0.0)).score
    assert slam._search(grid, pts, (0.0, 0.0, 0.0), 0.5) is None, own


def test_a_fit_on_the_search_windows_edge_is_no_loop() -> None:
    """The robot is back 1.45 m from where its estimate says, within a coarse cell (16 cm)
    of the +-1.5 m window's edge. A fit there is a maximum the search has not seen round,
    and in a place that repeats itself a false one (round a pillar, one was 2 m off and
    moved the robot 0.4 m), so it is not taken, not even this true one: the next search,
    from a better estimate, finds it. (Intel with the rule: 0.049 -> 0.044 m.)"""
    drawn, _ = drift_worlds.draw(3, 0)
    slam, grid = submap_of(3, drawn.pose)
    truth_local = (0.3, -0.1, math.radians(5.0))
    pts, _ = slam.points(scan_at(3, compose(drawn.pose, truth_local), seed=99))
    own = slam.refiner.match(grid, pts, truth_local).score
    x, y, th = truth_local
    assert slam._search(grid, pts, (x - 1.45, y + 0.2, th), own) is None
    found = slam._search(grid, pts, (x - 1.0, y + 0.2, th), own)
    assert found is not None and math.hypot(found[0] - x, found[1] - y) < 0.02, found


@pytest.mark.parametrize("recover", [True, False])
def test_a_scan_that_fits_nowhere_near_its_guess_is_searched_for(recover: bool) -> None:
    """Wheels that report 0.85 m and 8 degrees the robot never drove (and may not be
    overruled): the match from their guess fits poorly, the loop search's window on the
    front end's map finds the scan where it fits, and the robot is not lost. Without the
    search the pose keeps the wheels' error and later scans follow it."""
    from robot.sim.scanner import SimScanner
    from robot.sim.scenarios import scenario
    from services.mapping.slam import SlamSettings
    from services.mapping.wheels import WheelSettings

    world = scenario("hall").world
    path = [(3.0 + 0.03 * i, 3.0 + 0.01 * i, 0.2) for i in range(40)]
    settings = SlamSettings() if recover else SlamSettings(recover_below=0.0)
    slam = SlamMapper(settings=settings, start=path[0], wheels=WheelSettings(overrule=False))
    for i, pose in enumerate(path):
        ranges = SimScanner(world, pose, 0.3, seed=i).scan_mm(0.0) / 1000.0
        odometry = relative(path[i - 1], pose) if i else (0.0, 0.0, 0.0)
        if i == 30:
            odometry = compose(odometry, (0.3, 0.8, math.radians(8.0)))
        slam.add(Scan(ranges, urg_angles(), 0.1 * i), odometry)
    x, y, yaw = slam.pose
    off_m = math.hypot(x - path[-1][0], y - path[-1][1])
    off_deg = abs(math.degrees(math.remainder(yaw - path[-1][2], math.tau)))
    if recover:
        assert slam.front.stats.recovered >= 1
        assert off_m < 0.03 and off_deg < 0.5, (off_m, off_deg)
    else:
        assert slam.front.stats.recovered == 0
        assert off_m > 0.2 or off_deg > 5.0, (off_m, off_deg)


@pytest.mark.parametrize(
    ("field", "value"), [("recover_below", math.nan), ("recover_below", 1.5), ("recover_gain", 0.5)]
)
def test_search_settings_out_of_range_are_refused_by_name(field: str, value: float) -> None:
    from services.mapping.slam import SlamSettings

    with pytest.raises(ValueError, match=field):
        dataclasses.replace(SlamSettings(), **{field: value})  # type: ignore[arg-type]
