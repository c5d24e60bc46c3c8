"""The wheels' distance scale, learnt from the scan-matched motion (services/mapping/wheels.py)."""

from __future__ import annotations

import math
import random
from pathlib import Path

import numpy as np
import pytest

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


def test_a_step_the_other_way_from_the_wheels_is_a_fault_not_scale() -> None:
    cal = WheelCalibration()
    rng = random.Random(4)
    drive(cal, 0.95, 10.0, rng)
    before = cal.scale
    for _ in range(30):  # backing up while the wheels say forward (fr079, scans 1373-1401)
        cal.learn((0.1, 0.0, 0.0), (-0.1, 0.0, 0.0))
    assert cal.scale == before


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("horizon_m", math.nan),
        ("settle_m", -1.0),
        ("horizon_m", math.inf),
        ("scale_limits", (1.1, 1.2)),
        ("scale_limits", (0.9, math.nan)),
    ],
)
def test_bad_settings_name_the_setting(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        WheelSettings(**{field: value})  # type: ignore[arg-type]


def test_intels_wheels_read_long_and_the_learnt_scale_brings_the_guess_nearer() -> None:
    """Intel's first 1,000 scans: the scan-matched motion is 0.8-0.95 of the wheels' (0.8,
    the limit, over the whole log), and the odometry guess lands nearer the matched pose
    with the learnt scale than with the wheels as they are (95th percentile of the miss:
    6.8 cm against 7.2 cm)."""
    path = DATA / "intel-raw.log.gz"
    scans = list(read_log(path))[:1000]
    misses = {}
    for name, wheels in (("learnt", WheelSettings()), ("raw", WheelSettings(scale_limits=(1, 1)))):
        mapper = Mapper(sensor_offset=detect(path).sensor_offset, wheels=wheels)
        miss = []
        for s in scans:
            guess = None
            if s.odometry is not None:
                guess = compose(mapper.pose, mapper.wheels.correct(s.odometry))
            pose = mapper.add(s.scan, s.odometry)
            if guess is not None:
                miss.append(math.dist(guess[:2], pose[:2]))
        misses[name] = float(np.percentile(miss, 95))
        if name == "learnt":
            assert 0.8 <= mapper.wheels.scale <= 0.95, mapper.wheels.scale
    assert misses["learnt"] < 0.97 * misses["raw"], misses
