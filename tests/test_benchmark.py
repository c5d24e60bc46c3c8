"""The Freiburg benchmark's metric (Kümmerle et al. 2009) on hand-built trajectories."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from services.mapping.benchmark import Relation, RelationsError, read_relations, score
from services.mapping.mapper import compose, relative

DATA = Path(__file__).resolve().parent / "data"


def square(n: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """A robot driving a 4 m square, 10 poses a side, one a second."""
    poses, pose = [], (0.0, 0.0, 0.0)
    for k in range(n):
        poses.append(pose)
        pose = compose(pose, (0.4, 0.0, math.pi / 2 if k % 10 == 9 else 0.0))
    return np.arange(n, dtype=float), np.array(poses)


def relations_of(
    times: np.ndarray, poses: np.ndarray, pairs: list[tuple[int, int]]
) -> list[Relation]:
    return [
        Relation(times[a], times[b], relative(tuple(poses[a]), tuple(poses[b]))) for a, b in pairs
    ]


def test_the_truth_scores_zero_and_so_does_the_truth_moved_and_turned() -> None:
    times, truth = square()
    pairs = [(k, k + 1) for k in range(39)] + [(0, 39), (5, 25)]
    relations = relations_of(times, truth, pairs)
    moved = np.array([compose((3.0, -2.0, 0.7), tuple(p)) for p in truth])
    for trajectory in (truth, moved):
        s = score(times, trajectory, relations)
        assert s.all.relations == 41 and s.unmatched == 0
        assert s.all.trans_m[0] == pytest.approx(0.0, abs=1e-12)
        assert s.all.rot_deg[0] == pytest.approx(0.0, abs=1e-9)


def test_one_pose_off_by_ten_centimetres_gives_the_hand_computed_errors() -> None:
    times, truth = square()
    relations = relations_of(times, truth, [(k, k + 1) for k in range(39)])
    estimate = truth.copy()
    estimate[20, 0] += 0.1  # pose 20 (heading pi: on the third side) 10 cm east
    s = score(times, estimate, relations)
    # Two relations (19-20 and 20-21) are off by 0.1 m each, the other 37 by nothing.
    assert s.all.trans_m[0] == pytest.approx(0.2 / 39)
    assert s.all.trans_sq_m2[0] == pytest.approx(0.02 / 39)
    expected_std = math.sqrt(2 / 39 * 0.01 - (0.2 / 39) ** 2)
    assert s.all.trans_m[1] == pytest.approx(expected_std)
    assert s.all.rot_deg[0] == pytest.approx(0.0, abs=1e-9)


def test_a_heading_error_shows_in_rotation_and_moves_the_next_pose() -> None:
    times, truth = square()
    relations = relations_of(times, truth, [(0, 1), (1, 2)])
    estimate = truth.copy()
    estimate[1, 2] += math.radians(1.0)  # pose 1 turned 1 deg, its position right
    s = score(times, estimate, relations)
    # 0-1: 1 deg, no translation error; 1-2: -1 deg, and pose 2 seen from a frame turned
    # 1 deg: 0.4 m x 2 sin(0.5 deg) off.
    assert s.all.rot_deg[0] == pytest.approx(1.0)
    assert s.all.trans_m[0] == pytest.approx(0.4 * 2 * math.sin(math.radians(0.5)) / 2)


def test_revisits_are_relations_more_than_ten_seconds_apart_and_unmatched_are_counted() -> None:
    times, truth = square()
    relations = [*relations_of(times, truth, [(0, 1), (0, 39)]), Relation(100.0, 101.0, (0, 0, 0))]
    s = score(times, truth, relations)
    assert s.local.relations == 1 and s.revisit.relations == 1 and s.unmatched == 1


def test_stamps_match_the_nearest_pose_within_the_tolerance_only() -> None:
    times, truth = square()
    relations = relations_of(times + 5e-5, truth, [(0, 1)])
    assert score(times, truth, relations).all.relations == 1
    assert score(times, truth, relations, tolerance_s=1e-5).unmatched == 1


def test_a_coarse_stamp_matches_within_its_own_tolerance_where_a_precise_one_does_not() -> None:
    """Intel's keyframes carry stamps rounded to 10 ms beside scans stamped to the
    microsecond: a relation 3 ms from a coarse stamp and 1 ms from a precise one is the
    coarse one's (the precise one would have matched to 0.1 ms)."""
    times, truth = square()
    times = times.copy()
    times[2] = times[1] + 0.004  # a precise scan 4 ms after the coarse-stamped scan 1
    tolerance = np.full(len(times), 1e-4)
    tolerance[1] = 0.005
    relations = [Relation(times[0], times[1] + 0.003, relative(tuple(truth[0]), tuple(truth[1])))]
    matched = score(times, truth, relations, tolerance_s=tolerance)
    assert matched.all.relations == 1 and matched.all.trans_m[0] < 1e-9
    assert score(times, truth, relations, tolerance_s=0.005).all.trans_m[0] > 0.1  # scan 2's
    assert score(times, truth, relations).unmatched == 1


def test_the_real_relation_files_read_and_bad_lines_are_named(tmp_path: Path) -> None:
    assert len(read_relations(DATA / "fr079.relations")) == 1685
    bad = tmp_path / "bad.relations"
    bad.write_text("1 2 0 0 0 0 0 0\n1 2 nan 0 0 0 0 0\n")
    with pytest.raises(RelationsError, match=r"bad.relations:2: a value is not finite"):
        read_relations(bad)
    bad.write_text("1 2 0 0\n")
    with pytest.raises(RelationsError, match=r":1: 4 columns, not 8"):
        read_relations(bad)


def test_intel_relations_match_within_each_scans_stamp_precision() -> None:
    """Intel's merged log: its "keyframe" scans carry stamps rebuilt from 6-digit logger
    stamps (tests/data/README.md), so they match within half their last digit; the rest
    within 0.1 ms. That finds the README's 437 relations but one."""
    from bench.slam import EXACT_S, stamp_tolerances
    from services.mapping.logs import read_carmen

    scans = list(read_carmen(DATA / "intel-raw.log.gz"))
    assert sum(s.host == "keyframe" for s in scans) == 689
    times = np.array([s.scan.time_s for s in scans])
    poses = np.array([s.reference for s in scans])
    relations = read_relations(DATA / "intel.relations")
    tolerance = stamp_tolerances([(s.scan.time_s, s.host, s.logger_s) for s in scans], times)
    assert score(times, poses, relations, tolerance_s=tolerance).all.relations == 436
    assert score(times, poses, relations, tolerance_s=EXACT_S).all.relations == 307


def test_fr079_mapped_at_its_robots_centre_scores_as_the_benchmark_measures_it() -> None:
    """fr079's laser sits 4 cm behind the robot's centre (its ``PARAM
    robot_frontlaser_offset -0.04``), and the relations are the centre's: the first 2,000
    scans mapped with the log's own offset score 0.0275 m (revisits 0.037 m) over the 612
    relations among them, as if the laser sat at the centre 0.0341 m (0.0525 m): the error
    such an offset makes grows with each relation's turn."""
    from services.mapping.logs import detect, read_log
    from services.mapping.mapper import Mapper

    path = DATA / "fr079-raw.log.gz"
    assert detect(path).sensor_offset == (-0.04, 0.0)
    scans = list(read_log(path))[:2000]
    times = np.array([s.scan.time_s for s in scans])
    relations = read_relations(DATA / "fr079.relations")

    def mapped(offset: tuple[float, float]) -> tuple[float, float]:
        mapper = Mapper(sensor_offset=offset)
        poses = np.array([mapper.add(s.scan, s.odometry) for s in scans])
        s = score(times, poses, relations)
        assert s.all.relations == 612
        return s.all.trans_m[0], s.revisit.trans_m[0]

    at_centre, at_laser = mapped((-0.04, 0.0)), mapped((0.0, 0.0))
    assert at_centre[0] < 0.030 and at_centre[1] < 0.045, at_centre
    assert at_laser[0] > at_centre[0] + 0.004 and at_laser[1] > at_centre[1] + 0.01, at_laser
