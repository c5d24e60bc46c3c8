"""A robot standing still stays put (issue 16): keyframes, the standing hold, random worlds.

The full hour over 20 worlds is ``bench/drift_worlds.py --scans 43200`` (figures in
docs/mapping.md); here a short form of it, plus the rules one at a time.
"""

from __future__ import annotations

import math

import pytest

from bench import drift, drift_worlds
from robot.sim.scanner import SimScanner, urg_angles
from robot.sim.scenarios import scenario
from services.mapping.mapper import EVERY_SCAN, Mapper, Scan, compose, relative
from services.mapping.onboard import RobotScanMapper

POSE = (1.6, 1.2, math.radians(15.0))


def scans_along(poses: list[tuple[float, float, float]], seed: int = 0) -> list[Scan]:
    """One URG scan of the ``room`` from each pose, 12 a second."""
    world = scenario("room", seed).world
    angles = urg_angles()
    out = []
    for k, pose in enumerate(poses):
        scanner = SimScanner(world, pose, 0.8, seed=seed * 1000 + k)
        out.append(Scan(scanner.scan_mm(k / 12) / 1000.0, angles, k / 12))
    return out


def test_a_static_robot_is_standing_after_its_first_second_and_keeps_one_keyframe() -> None:
    mapper = Mapper(start=POSE)
    keyframes = set()
    for k, scan in enumerate(scans_along([POSE] * 60)):
        mapper.add(scan)
        assert mapper.keyframe is not None
        keyframes.add(mapper.keyframe)
        if k >= 1:  # the oldest kept scan is the reference until a second has passed
            assert mapper.standing, k
    assert keyframes == {POSE}  # every scan went in at the start pose, none at its match
    error = relative(POSE, mapper.pose)
    assert math.hypot(error[0], error[1]) < 0.002 and abs(math.degrees(error[2])) < 0.02


def test_a_moving_robot_is_never_standing_and_makes_keyframes_as_it_moves() -> None:
    # 2 cm per scan (24 cm/s) forward along the lidar's axis, 60 scans.
    poses = [compose(POSE, (0.02 * k, 0.0, 0.0)) for k in range(60)]
    mapper = Mapper(start=POSE)
    keyframes: list[tuple[float, float, float]] = []
    for k, scan in enumerate(scans_along(poses)):
        mapper.add(scan, (0.02, 0.0, 0.0) if k else None)
        if k >= 2:
            assert not mapper.standing, k
        if mapper.keyframe is not None and (not keyframes or keyframes[-1] != mapper.keyframe):
            keyframes.append(mapper.keyframe)
    # Every scan moved 2 cm, beyond the still limits (1 cm): each is a keyframe.
    assert len(keyframes) == 60, len(keyframes)
    error = relative(poses[-1], mapper.pose)
    assert math.hypot(error[0], error[1]) < 0.02


def test_odometry_that_creeps_ends_standing_although_each_step_is_small() -> None:
    # The wheels report 1 mm per scan: each step is inside the still limits (1 cm), their
    # sum leaves them after 10 scans. The scans (taken standing, truly) do not change.
    mapper = Mapper(start=POSE)
    standing = []
    for k, scan in enumerate(scans_along([POSE] * 30)):
        mapper.add(scan, (0.001, 0.0, 0.0) if k else None)
        standing.append(mapper.standing)
    assert standing[5]
    assert not all(standing[15:])


def test_every_scan_is_todas_loop_each_scan_at_its_own_matched_pose() -> None:
    mapper = Mapper(start=POSE, still=EVERY_SCAN)
    seen = set()
    for scan in scans_along([POSE] * 20):
        mapper.add(scan)
        assert not mapper.standing
        seen.add(mapper.keyframe)
    assert len(seen) > 10  # a new keyframe (the matched pose) for nearly every scan


def test_a_person_walking_past_a_standing_robot_does_not_move_it() -> None:
    # The randomised worlds' hall 6 (a hall with pillars, most beams past 5.6 m) has a
    # walker crossing 1.5 m in front of the lidar a minute in: a fifth of the returns change.
    drawn, world = drift_worlds.draw(6, 0)
    assert drawn.kind == "hall" and drawn.walker
    out = drift_worlds.run(drawn, world, "map", 800, 0)
    assert out.max_dxy_m < 0.01 and out.max_dtheta_deg < 0.05, out


#: The randomised worlds' short form: the worst world of the first look (clutter 3), a
#: corridor, and the hall with a walker; 900 scans (75 s: the walker crosses at 60-65 s).
SHORT_WORLDS = (1, 3, 6)


@pytest.mark.parametrize("entry", drift_worlds.ENTRY_POINTS)
def test_random_worlds_short_form_stay_within_the_hour_bounds(entry: str) -> None:
    outcomes = []
    for index in SHORT_WORLDS:
        drawn, world = drift_worlds.draw(index, 0)
        outcomes.append(drift_worlds.run(drawn, world, entry, 900, 0))
    # The bounds for the hour: 95th percentile final 1 cm / 0.05 deg, worst
    # excursion 2 cm / 0.1 deg. A run that holds them for an hour holds them at 75 s.
    assert max(o.final_dxy_m for o in outcomes) <= 0.01, outcomes
    assert max(o.final_dtheta_deg for o in outcomes) <= 0.05, outcomes
    assert max(o.max_dxy_m for o in outcomes) <= 0.02, outcomes
    assert max(o.max_dtheta_deg for o in outcomes) <= 0.1, outcomes


def test_the_room_with_its_start_moved_a_quarter_cell_holds_too() -> None:
    # Issue 16: the start moved by (1 cm, 1 cm) gave 0.76, 1.14 cm, 0.035 deg after the
    # hour with the old update; the grid's alignment must not matter.
    r = drift.run("room", "robotd", 1500, start_shift_m=(0.01, 0.01))
    assert r.max_abs_dxy_m <= 0.01 and r.max_abs_dtheta_deg <= 0.05, r.series
    dx, dy, dth = r.mean_last_10s
    assert math.hypot(dx, dy) <= 0.005 and abs(dth) <= 0.02


def test_a_robot_creeping_along_a_corridor_moves_with_its_map() -> None:
    # 1 cm a scan (10 cm/s) north up a strip of the hall, whose side walls run the same
    # way: most ranges are the same a second apart, so the scans alone would call the
    # robot standing. The wheels' motion over that second says it moves. It was taken as
    # standing every other scan (75 of 149), and its map moved half as far (0.7 m short).
    world = scenario("hall", 0).world
    angles = urg_angles()
    robot = RobotScanMapper()  # the daemon's URG mapper, given the odometry + compass pose
    standing = 0
    for k in range(-10, 150):
        north = 0.01 * max(k, 0)
        scan = Scan(SimScanner(world, (2.5, 10.0 + north, math.pi / 2), 0.8,
                               seed=100 + k).scan_mm(0.0) / 1000.0, angles, 0.1 * k)  # fmt: skip
        got = robot.add(scan, (0.0, north, math.pi / 2))
        assert isinstance(robot.mapper, Mapper) or k < 0  # no loop closing asked for
        standing += k > 0 and isinstance(robot.mapper, Mapper) and robot.mapper.standing
    assert abs(got[1] - north) < 0.005 and abs(got[0]) < 0.005, got
    assert standing <= 2, standing
