"""The URG on the moving robot: which of its scans go into its map (RobotScanMapper), as the
robot turns, stops and drives, against the simulated room."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot.sim.scanner import SimScanner, urg_angles
from robot.sim.scenarios import scenario
from services.mapping.mapper import Mapper, Pose, Scan
from tests.test_mapping import POSE


def urg_mapped(
    monkeypatch: pytest.MonkeyPatch,
    poses: list[Pose],
    guesses_deg: list[float],
    spinning: list[bool] | None = None,
) -> list[int]:
    """Which scans a URG in the room puts into its map: scan k taken at ``poses[k]`` (the
    body, the simulator's truth), with the odometry + compass pose's heading
    ``guesses_deg[k]`` (and the motors spinning the robot, ``spinning[k]``)."""
    from services.mapping.onboard import RobotScanMapper

    world, angles = scenario("room").world, urg_angles()
    mapped: list[int] = []
    current = [0]
    insert = Mapper.insert

    def spy(self: Mapper, *args: object, **kwargs: object) -> None:
        mapped.append(current[0])
        insert(self, *args, **kwargs)  # type: ignore[arg-type]

    with monkeypatch.context() as patch:
        patch.setattr(Mapper, "insert", spy)
        urg = RobotScanMapper()
        spins = spinning or [False] * len(poses)
        for k, (at, guess) in enumerate(zip(poses, guesses_deg, strict=True)):
            current[0] = k
            ranges = SimScanner(world, at, 0.3, seed=k).scan_mm(0.0) / 1000.0
            pose = (at[0], at[1], math.radians(guess))
            urg.add(Scan(ranges, angles, 0.1 * k), pose, spins[k])
    return mapped


def test_the_urg_map_takes_a_scan_only_once_the_heading_has_held_for_five_scans(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """After a turn the fused heading creeps on (the compass pulling it round) by under
    0.75 degrees a scan, while the body has stopped: those scans are matched, not mapped,
    until the heading has held for ``steady_scans`` in a row; the map also starts only then
    (the old rule, one scan under the limit, mapped scan 11 and started at scan 1)."""
    from services.mapping.onboard import RobotScanMapper

    headings = [0.0] * 8 + [10.0, 20.0, 27.0, 27.5, 28.0, 28.5, 29.0, 29.5, 30.0, 30.0, 30.0]
    true = [0.0] * 8 + [10.0, 20.0] + [30.0] * 9
    assert RobotScanMapper.steady_scans == 5
    poses = [(POSE[0], POSE[1], math.radians(body)) for body in true]
    assert urg_mapped(monkeypatch, poses, headings) == [5, 6, 7, 15, 16, 17, 18]


def test_a_scan_at_the_start_of_a_spin_stays_out_of_the_map_before_a_wheel_ticks(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The motors start a spin between scans 7 and 8: the body has turned 8 degrees by
    scan 8, but no encoder has ticked (a tick is 4 degrees of yaw), so the pose has not
    moved and the scan looked still. Steady heading estimates (the compass's standing mean,
    services/odometry.py) mapped it 8 degrees round: ghost walls (the hall's first strip,
    seed 0: its map 91.6 % within 6 cm, 100 % with the motors' command)."""
    true = [0.0] * 8 + [8.0, 20.0, 30.0] + [30.0] * 7
    headings = [0.0] * 9 + [16.0, 30.0] + [30.0] * 7
    spinning = [False] * 8 + [True, True, True] + [False] * 7
    poses = [(POSE[0], POSE[1], math.radians(body)) for body in true]
    assert 8 in urg_mapped(monkeypatch, poses, headings)  # the pose alone: mapped, 8 deg off
    assert urg_mapped(monkeypatch, poses, headings, spinning) == [5, 6, 7, 15, 16, 17]


def test_a_driving_urg_maps_a_scan_at_least_every_two_seconds(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Driving straight, a tick of one wheel swings the fused heading by 3.9 degrees for a
    scan every fourth scan, so five steady scans never come; after ``max_unmapped_scans``
    kept out (and 0.2 m driven), the next scan whose own turn is under the limit goes in
    (never a swung one), and the walls coming into view are mapped. Without the rule,
    nothing after the start. A long turn on the spot still waits for five steady scans."""
    from services.mapping.onboard import RobotScanMapper

    assert RobotScanMapper.max_unmapped_scans == 20
    drive = [(POSE[0] - 1.0 + 0.02 * k, POSE[1], 0.0) for k in range(70)]
    swings = [3.9 if k >= 6 and k % 4 == 0 else 0.0 for k in range(70)]
    mapped = urg_mapped(monkeypatch, drive, swings)
    assert mapped[:3] == [5, 6, 7]  # five steady scans start the map; scan 8 swings
    driving = [k for k in mapped if k > 8]
    assert len(driving) >= 2, mapped
    assert all(k % 4 not in (0, 1) for k in driving)  # neither a swung scan nor the one after
    # 20 kept out, then the next still scan: at most three more (a swing and its return).
    assert np.diff([7, *driving]).max() <= 20 + 4, mapped
    with monkeypatch.context() as patch:
        patch.setattr(RobotScanMapper, "max_unmapped_scans", 10_000)
        assert [k for k in urg_mapped(monkeypatch, drive, swings) if k > 8] == []

    # On the spot: 30 scans turning 5 degrees a scan, then the compass creeping 0.5 a scan.
    turn = [0.0] * 8 + [5.0 * k for k in range(1, 31)] + [150.0 + 0.5 * k for k in range(1, 5)]
    turn += [152.0] * 8
    spot = [(POSE[0], POSE[1], math.radians(min(t, 150.0))) for t in turn]
    after = [k for k in urg_mapped(monkeypatch, spot, turn) if k > 8]
    assert after[:1] == [42], after  # the fifth still scan (the creep's are under 0.75)
    monkeypatch.setattr(RobotScanMapper, "unmapped_drive_m", 0.0)
    assert [k for k in urg_mapped(monkeypatch, spot, turn) if k > 8][:1] == [38]  # scans alone
