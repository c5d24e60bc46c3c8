"""Odometry as the matcher's guess: a heading search it bounds, and a scan that overrules it
when it is wrong outright (issue 13, item 3), on fr079's real raw odometry."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from services.mapping.benchmark import read_relations, score
from services.mapping.logs import detect, read_log
from services.mapping.mapper import Mapper, compose, relative
from services.mapping.matcher import MatchSettings, ScanMatcher

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def fr079_head() -> tuple[list, np.ndarray, Mapper]:  # type: ignore[type-arg]
    """fr079's first 1,420 scans (5 minutes), mapped with its raw odometry."""
    path = DATA / "fr079-raw.log.gz"
    scans = list(read_log(path))[:1420]
    mapper = Mapper(sensor_offset=detect(path).sensor_offset)
    poses = np.array([mapper.add(s.scan, s.odometry) for s in scans])
    return scans, poses, mapper


def test_wheels_that_say_forward_while_the_robot_backs_up_are_overruled(
    fr079_head: tuple[list, np.ndarray, Mapper],  # type: ignore[type-arg]
) -> None:
    """Scans 1373-1401: the benchmark's relations say the robot backed up half a metre
    every five scans; its wheels say it drove forward as far. The map follows the scans."""
    scans, poses, mapper = fr079_head
    relations = read_relations(DATA / "fr079.relations")
    index = {round(s.scan.time_s, 4): i for i, s in enumerate(scans)}
    checked = 0
    for r in relations:
        a, b = index.get(round(r.t1, 4)), index.get(round(r.t2, 4))
        if a is None or b is None or not 1373 <= a < b <= 1401:
            continue
        assert r.pose[0] < -0.3  # backing up (the relation's own figure)
        wheels = (0.0, 0.0, 0.0)
        for s in scans[a + 1 : b + 1]:
            wheels = compose(wheels, s.odometry)
        assert wheels[0] > 0.3  # the wheels: forward
        found = relative(tuple(poses[a]), tuple(poses[b]))
        assert math.dist(found[:2], r.pose[:2]) < 0.08, (a, b, found, r.pose)
        checked += 1
    assert checked >= 5
    assert mapper.stats.overruled > 20


def test_the_head_of_fr079_scores_like_the_whole_log(
    fr079_head: tuple[list, np.ndarray, Mapper],  # type: ignore[type-arg]
) -> None:
    scans, poses, _ = fr079_head
    relations = read_relations(DATA / "fr079.relations")
    times = np.array([s.scan.time_s for s in scans])
    result = score(times, poses, relations, tolerance_s=1e-4)
    assert result.all.relations > 300
    assert result.all.trans_m[0] < 0.04 and result.all.rot_deg[0] < 0.45, result.all


def test_with_odometry_the_heading_search_is_held_to_the_wheels_turn() -> None:
    """A matcher asked for +-3 degrees looks at no heading beyond: on a map of one wall
    seen from a pose 8 degrees off, it keeps the guess rather than jumping (its refinement
    cannot reach 8 degrees alone), where +-10 degrees finds the wall's true alignment."""
    from services.mapping.grid import OccupancyGrid
    from services.mapping.mapper import base_points, insert_scan
    from tests.test_standing import scans_along

    truth = (1.6, 1.2, math.radians(15.0))
    grid = OccupancyGrid()
    for scan in scans_along([truth] * 5):
        pts, ranges = base_points(scan, (0.0, 0.0))
        insert_scan(grid, pts, ranges, truth, (0.0, 0.0))
    pts, _ = base_points(scans_along([truth], seed=3)[0], (0.0, 0.0))
    guess = (truth[0], truth[1], truth[2] + math.radians(8.0))
    matcher = ScanMatcher(MatchSettings(iterations=(1, 1, 1)))
    wide = matcher.match(grid, pts, guess)
    held = matcher.match(grid, pts, guess, search_deg=3.0)
    assert abs(math.degrees(wide.theta - truth[2])) < 1.0
    assert abs(math.degrees(held.theta - truth[2])) > 4.0
    settings = MatchSettings()
    assert settings.odometry_search_deg + settings.search_per_turn * 8.0 == pytest.approx(7.0)


def test_odometry_reading_seven_percent_long_still_follows_the_room() -> None:
    from tests.test_standing import scans_along

    start = (1.0, 1.0, math.radians(10.0))
    # 4 cm a scan forward, turning 1 degree a scan, for 80 scans; the wheels say 7 % more.
    step = (0.04, 0.0, math.radians(1.0))
    poses = [start]
    for _ in range(79):
        poses.append(compose(poses[-1], step))
    mapper = Mapper(start=start)
    for k, scan in enumerate(scans_along(poses, seed=4)):
        mapper.add(scan, (0.0428, 0.0, step[2]) if k else None)
    x, y, _ = mapper.pose
    assert math.hypot(x - poses[-1][0], y - poses[-1][1]) < 0.03


@pytest.mark.parametrize("gap_s", [1.0, 1e9])
def test_after_a_long_gap_the_last_motion_does_not_overrule_the_wheels(gap_s: float) -> None:
    """Intel's log opens with the robot turning on the spot (scans 1-11), then driving 1 m
    between scans 3.6 s apart. "The last motion" is then a turn without travel, and where
    the corridor looks alike 1 m on, that guess fits as well as the wheels': taken, the
    map loses the metre. The corrected log (the same scans, the reference poses) says
    each step; the wheels' guess, kept, follows it."""
    from services.mapping.logs import read_carmen
    from services.mapping.wheels import WheelSettings

    raw = list(read_log(DATA / "intel-raw.log.gz"))[:40]
    corrected = list(read_carmen(DATA / "intel-corrected.log.gz"))[:40]
    same = zip(raw, corrected, strict=True)
    assert all(np.array_equal(a.scan.ranges_m, b.scan.ranges_m) for a, b in same)
    mapper = Mapper(
        sensor_offset=detect(DATA / "intel-raw.log.gz").sensor_offset,
        wheels=WheelSettings(overrule_max_gap_s=gap_s),
    )
    poses = [mapper.add(s.scan, s.odometry) for s in raw]
    misses = []
    for k in range(11, 39):
        truth = corrected[k].reference, corrected[k + 1].reference
        assert truth[0] is not None and truth[1] is not None
        step = relative(truth[0], truth[1])
        found = relative(poses[k], poses[k + 1])
        misses.append(math.dist(found[:2], step[:2]))
    if gap_s == 1.0:
        assert max(misses) < 0.15, [round(m, 2) for m in misses]
    else:  # as it was: a metre lost
        assert max(misses) > 0.5, [round(m, 2) for m in misses]
