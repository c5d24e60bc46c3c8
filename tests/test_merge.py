"""Registering one robot's map against the others' (services/mapping/merge.py), on maps
built cell by cell and scans drawn on known walls, where the truth is known exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.mapping import merge
from services.mapping.mapper import relative, transformed
from services.mapping.merge import UNKNOWN, RobotMap, place, register
from services.mapping.scan_walls import scan_endpoints, wall_direction

RES = 0.04


def _c(metres: float) -> int:
    return round(metres / RES)


def corridor_map(side: str) -> RobotMap:
    """One robot's map of a corridor 6 m long, in the site frame (its placement at the
    truth is the identity): the south wall with a recess 0.3 m deep at x 2.5-3.5 m, the north
    wall, and three pillars 0.2 m square at x 2.9-3.1 m. Robot "west" drove west of the
    pillars and saw x 0-4 m: the walls, the recess, the pillars' south and west faces.
    Robot "east" saw x 2-6 m: the same walls and recess, the south and east faces. Inside a
    pillar and behind it is unknown to each."""
    cells = np.full((_c(4.4), _c(6.0)), UNKNOWN, dtype=np.uint8)
    x0, x1 = (0.0, 4.0) if side == "west" else (2.0, 6.0)
    south = _c(0.4)
    cells[south + 1 : _c(4.4) - 1, _c(x0) : _c(x1)] = 0
    cells[south, _c(x0) : _c(x1)] = 100
    cells[_c(4.4) - 1, _c(x0) : _c(x1)] = 100
    cells[south - _c(0.3) + 1 : south + 1, _c(2.5) : _c(3.5)] = 0
    cells[south - _c(0.3), _c(2.5) : _c(3.5)] = 100
    cells[south - _c(0.3) : south + 1, _c(2.5) - 1] = 100
    cells[south - _c(0.3) : south + 1, _c(3.5)] = 100
    for y in (1.3, 2.3, 3.3):
        rows = slice(_c(y), _c(y + 0.2))
        cells[rows, _c(2.9) : _c(3.1)] = UNKNOWN
        cells[_c(y) - 1, _c(2.9) : _c(3.1)] = 100  # the south face: both saw it
        if side == "west":
            cells[rows, _c(2.9) - 1] = 100
            cells[rows, _c(3.1) : _c(4.0)] = UNKNOWN
        else:
            cells[rows, _c(3.1)] = 100
            cells[rows, _c(2.0) : _c(2.9)] = UNKNOWN
    return RobotMap(cells, (0.0, 0.0, 0.0), RES)


GUESSES = [(0.06, -0.05, 0.0), (-0.08, 0.04, 0.0), (0.1, 0.06, 0.0), (-0.1, -0.08, 0.0),
           (0.15, 0.0, 0.0), (-0.3, 0.2, 0.0)]  # fmt: skip


def _errors() -> list[float]:
    west, east = corridor_map("west"), corridor_map("east")
    return [math.hypot(*register(east, west, guess)[0][:2]) for guess in GUESSES]


def test_a_pillar_seen_from_its_two_sides_does_not_pull_the_maps_together(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Each robot saw the pillars' other face, which lies in the other's unknown. A wall on
    unknown ground scores nothing, so the faces do not pull each other: from 8-36 cm off,
    east is placed within 1 cm. Matched with a field 10 cm wide instead, the faces' ends
    are blurred and it is placed centimetres off."""
    errors = _errors()
    assert max(errors) < 0.01, errors
    monkeypatch.setattr(merge, "WALL_SIGMA_M", 0.10)
    assert max(_errors()) > 0.02  # the test can tell


def test_the_wall_field_is_smooth_below_a_cell_and_nothing_off_the_map() -> None:
    """The field is 1 on a wall cell's centre and falls as exp(-d^2/2 sigma^2) between
    centres (bilinear), so a match can end between cells; beyond the map it is 0."""
    cells = np.full((45, 61), 0, dtype=np.uint8)
    cells[20, 10:50] = 100
    field = merge.WallField.of(RobotMap(cells, (0.0, 0.0, 0.0), RES))
    on_wall = np.array([[30.5 * RES, 20.5 * RES]])
    shifts = np.array([[0.0, 0.0], [0.0, 0.01], [0.0, 0.02], [0.0, 0.04], [0.0, -3.0]])
    values = field.sample(on_wall, shifts)[:, 0]
    assert values[0] == pytest.approx(1.0)
    assert values[0] > values[1] > values[2] > values[3] > 0.0
    assert values[4] == 0.0


def test_where_the_maps_say_nothing_along_a_corridor_the_match_says_so() -> None:
    """Two maps of a plain corridor say where the robot is across it, not along it. From a
    guess 0.3 m along it, the match snaps across the corridor. Along it, it is drawn toward
    more overlap of the two maps' walls (more walls on walls), to the search's edge: a
    limit of scoring walls on walls (docs/fleet.md), which the hall's pillars overrule."""
    west, east = corridor_map("west"), corridor_map("east")
    for m in (west, east):  # no recess, no pillars: nothing fixes x
        m.cells[m.cells == 100] = 0
        m.cells[_c(0.4), :] = np.where(m.cells[_c(0.4) + 1, :] == 0, 100, UNKNOWN)
        m.cells[_c(4.4) - 1, :] = np.where(m.cells[_c(0.4) + 1, :] == 0, 100, UNKNOWN)
    found, score = register(east, west, (0.3, -0.05, 0.0))
    assert abs(found[1]) < 0.01  # across: the walls
    assert abs(found[0]) > 0.1 and abs(found[0] - 0.3) <= merge.SEARCH_M + 0.05, found
    assert score >= merge.MIN_MATCH_SCORE


def test_a_wall_on_ground_the_other_map_saw_through_counts_against_the_match(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A plain corridor with one short wall across it (a door's frame at x 3 m, 0.24 m of
    it), seen by both robots. Slid along the corridor, more of the long walls meet: scored
    on walls meeting walls alone, that outweighs losing the frame, and the match slides
    18 cm off. The frame landing on ground the other robot saw through (free) counts
    against the slide, so the match stays on it (three robots in the hall: site map 53.0
    -> 71.5 %). It does not undo the pull of more overlap: from 0.3 m the other way, the
    match still slides to the search's edge."""
    west, east = corridor_map("west"), corridor_map("east")
    for m, (x0, x1) in ((west, (0.0, 4.0)), (east, (2.0, 6.0))):
        m.cells[:, :] = UNKNOWN
        m.cells[_c(0.4) : _c(4.4), _c(x0) : _c(x1)] = 0
        m.cells[_c(0.4), _c(x0) : _c(x1)] = 100
        m.cells[_c(4.4) - 1, _c(x0) : _c(x1)] = 100
        m.cells[_c(4.4) - 1 - _c(0.24) : _c(4.4) - 1, _c(3.0)] = 100  # the frame
    guess = (0.3, -0.05, 0.0)
    found, _ = register(east, west, guess)
    assert math.hypot(*found[:2]) < 0.01, found
    monkeypatch.setattr(merge, "FREE_PENALTY", 0.0)
    slid, _ = register(east, west, guess)
    assert slid[0] < -0.1, slid  # the test can tell


def _room_scans(turn_deg: float, seed: int) -> np.ndarray:
    """Scan endpoints on the walls of a 10 x 6 m room and a pillar, 1 cm of range noise,
    seen from a frame turned ``turn_deg`` from the room's axes."""
    rng = np.random.default_rng(seed)
    sides = [((0, 0), (10, 0)), ((10, 0), (10, 6)), ((10, 6), (0, 6)), ((0, 6), (0, 0)),
             ((4, 2), (4.6, 2)), ((4.6, 2), (4.6, 2.6))]  # fmt: skip
    pts = []
    for (x0, y0), (x1, y1) in sides:
        t = rng.uniform(0, 1, 400)
        p = np.c_[x0 + t * (x1 - x0), y0 + t * (y1 - y0)]
        pts.append(p + rng.normal(0, 0.01, p.shape))
    th = -math.radians(turn_deg)  # the room as the turned frame sees it
    return transformed(np.concatenate(pts), (0.0, 0.0, th))


@pytest.mark.parametrize("turn_deg", [0.0, 0.37, -0.68, 12.3, 44.0])
def test_the_walls_direction_is_found_below_a_cell(turn_deg: float) -> None:
    """Scan endpoints are not quantised: a frame turned 0.37° from the walls is measured
    to 0.02° (a 4 cm map cell is 0.4° across 6 m), and a turn near 45° stays on its side."""
    found = wall_direction(_room_scans(turn_deg, seed=1))
    assert found is not None
    want = math.remainder(math.radians(-turn_deg), math.pi / 2)
    assert abs(math.degrees(math.remainder(found - want, math.pi / 2))) < 0.02, found
    assert wall_direction(_room_scans(0.0, seed=2)[:100]) is None  # too few to say


def test_the_scans_walls_correct_a_compass_half_a_degree_off() -> None:
    """Two robots' maps of one corridor; the second's configured heading 0.6° off (a
    compass's error). Its scans' walls give its heading relative to the first back to within
    0.05°, and its placement with it; with no scans it keeps the compass's."""
    west, east = corridor_map("west"), corridor_map("east")
    walls = {"west": _room_scans(0.0, seed=3), "east": _room_scans(0.0, seed=4)}
    configured = {"west": (0.0, 0.0, 0.0), "east": (0.05, -0.04, math.radians(0.6))}
    placed, scores = place({"west": west, "east": east}, configured, ["west", "east"], walls)
    between = relative(placed["west"], placed["east"])  # truly the same frame
    assert abs(math.degrees(between[2])) < 0.05, placed
    assert math.hypot(*between[:2]) < 0.02 and scores["east"] > 0.8, placed
    # Both moved as one onto their configured starts on average: the site frame is where
    # both starts say (0.3° and 2.5 / -2 cm here), not the first robot's alone.
    assert math.degrees(placed["west"][2]) == pytest.approx(0.3, abs=0.03), placed
    assert placed["west"][:2] == pytest.approx((0.025, -0.02), abs=0.01), placed
    kept, _ = place({"west": west, "east": east}, configured, ["west", "east"])
    assert kept["east"][2] == configured["east"][2]
    # Walls turned 20° from the first robot's are other walls, not a compass 20° off.
    walls["east"] = _room_scans(20.0, seed=4)
    turned, _ = place({"west": west, "east": east}, configured, ["west", "east"], walls)
    assert turned["east"][2] == configured["east"][2]


def test_a_scan_decodes_to_its_beams_ends_and_garbage_is_refused() -> None:
    """foxglove.LaserScan as robotd sends it (the URG's pose in the robot's map frame):
    each return's end in that frame, beams without one left out. Random bytes (fixed seeds)
    give a protobuf decode error or an array, never anything else."""
    from foxglove.messages import LaserScan, Pose, Quaternion, Vector3
    from google.protobuf.message import DecodeError

    yaw = math.radians(90)
    facing = Quaternion(x=0, y=0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
    pose = Pose(position=Vector3(x=1.0, y=2.0, z=0.0), orientation=facing)
    scan = LaserScan(frame_id="world", pose=pose, start_angle=0.0, end_angle=math.pi / 2,
                     ranges=[1.0, float("nan"), 2.0])  # fmt: skip
    ends = scan_endpoints(scan.encode())
    assert ends.shape == (2, 2)
    assert ends[0] == pytest.approx([1.0, 3.0], abs=1e-6)  # 1 m ahead, the robot facing north
    assert ends[1] == pytest.approx([-1.0, 2.0], abs=1e-6)  # 2 m to its left
    rng = np.random.default_rng(0)
    for n in range(200):
        junk = rng.integers(0, 256, int(rng.integers(0, 64)), dtype=np.uint8).tobytes()
        try:
            out = scan_endpoints(junk)
        except DecodeError:
            continue
        assert out.ndim == 2 and out.shape[1] == 2, n
