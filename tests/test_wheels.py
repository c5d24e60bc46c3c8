"""Wheel odometry as the matcher's guess: the learnt scale and the bounded heading search."""

from __future__ import annotations

import math
import random
from pathlib import Path

import numpy as np
import pytest

from services.mapping.benchmark import read_relations, score
from services.mapping.logs import detect, read_log
from services.mapping.mapper import Mapper, compose
from services.mapping.wheels import WheelCalibration, WheelSettings

DATA = Path(__file__).parent / "data"


def drive(cal: WheelCalibration, ratio: float, metres: float, rng: random.Random) -> None:
    """Scans 10 cm apart with some sideways and turning jitter; the match finds ``ratio``
    of the wheels' distance, plus 5 mm of matching noise."""
    for _ in range(int(metres / 0.1)):
        turn = rng.uniform(-0.05, 0.05)
        wheels = (0.1 * math.cos(turn / 2), 0.1 * math.sin(turn / 2), turn)
        matched = (
            ratio * wheels[0] + rng.gauss(0.0, 0.005),
            ratio * wheels[1] + rng.gauss(0.0, 0.005),
            turn,
        )
        cal.learn(wheels, matched)


def test_the_scale_is_learnt_by_least_squares_after_the_first_metre() -> None:
    cal = WheelCalibration()
    rng = random.Random(1)
    assert cal.scale == 1.0
    drive(cal, 0.93, 0.8, rng)
    assert cal.scale == 1.0  # less than settle_m driven: the wheels as they are
    drive(cal, 0.93, 20.0, rng)
    assert cal.scale == pytest.approx(0.93, abs=0.01)
    corrected = cal.correct((0.1, 0.02, 0.3))
    assert corrected[0] == pytest.approx(0.1 * cal.scale) and corrected[2] == 0.3


def test_a_new_floor_is_followed_within_the_horizon_and_the_scale_is_clamped() -> None:
    rng = random.Random(2)
    cal = WheelCalibration(WheelSettings(horizon_m=20.0))
    drive(cal, 0.93, 40.0, rng)
    drive(cal, 1.08, 60.0, rng)  # three horizons on the new floor: e^-3 of the old is left
    assert cal.scale == pytest.approx(1.08 - 0.15 * math.exp(-3.0), abs=0.005)
    drive(cal, 3.0, 200.0, rng)  # a wheel spinning on ice: held at the limit
    assert cal.scale == 1.25


def test_nan_motion_is_ignored_and_standing_still_teaches_nothing() -> None:
    cal = WheelCalibration()
    rng = random.Random(3)
    drive(cal, 0.95, 10.0, rng)
    before = cal.scale
    cal.learn((math.nan, 0.0, 0.0), (0.1, 0.0, 0.0))
    cal.learn((0.1, 0.0, 0.0), (math.inf, 0.0, 0.0))
    for _ in range(1000):
        cal.learn((0.0, 0.0, 0.0), (0.001, -0.001, 0.0))
    assert cal.scale == before


def test_the_heading_search_is_the_floor_plus_half_the_wheels_turn() -> None:
    cal = WheelCalibration()
    assert cal.search_deg((0.1, 0.0, 0.0)) == pytest.approx(3.0)
    assert cal.search_deg((0.1, 0.0, math.radians(-8.0))) == pytest.approx(7.0)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("horizon_m", math.nan),
        ("settle_m", -1.0),
        ("search_floor_deg", math.inf),
        ("scale_limits", (1.1, 1.2)),
        ("scale_limits", (0.9, math.nan)),
    ],
)
def test_bad_settings_name_the_setting(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        WheelSettings(**{field: value})  # type: ignore[arg-type]


def test_fr079s_wheels_read_long_and_the_learnt_scale_maps_it_better() -> None:
    """The first 1,200 scans of fr079 (4.3 minutes, about 100 m): the match finds about
    0.85-0.97 of the wheels' distance (0.94 over the whole log), and the map with the learnt scale scores better on
    the benchmark relations among those scans than with the wheels taken as they are."""
    path = DATA / "fr079-raw.log.gz"
    scans = list(read_log(path))[:1200]
    relations = read_relations(DATA / "fr079.relations")
    offset = detect(path).sensor_offset
    errors = {}
    for name, wheels in (("learnt", WheelSettings()), ("raw", WheelSettings(scale_limits=(1, 1)))):
        mapper = Mapper(sensor_offset=offset, wheels=wheels)
        poses = [mapper.add(s.scan, s.odometry) for s in scans]
        times = [s.scan.time_s for s in scans]
        result = score(np.array(times), np.array(poses), relations, tolerance_s=1e-4)
        assert result.all.relations > 250
        errors[name] = result.all.trans_m[0]
        if name == "learnt":
            assert 0.85 <= mapper.wheels.scale <= 0.97, mapper.wheels.scale
    assert errors["learnt"] < errors["raw"], errors


def test_a_mapper_with_odometry_reading_seven_percent_long_still_follows_the_room() -> None:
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
    assert mapper.wheels.scale == pytest.approx(1 / 1.07, abs=0.02)
