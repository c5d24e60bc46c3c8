"""Registering one robot's map against the others' (services/mapping/merge.py), on maps
built cell by cell, where the truth is known exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.mapping import merge
from services.mapping.merge import UNKNOWN, LikelihoodField, RobotMap, register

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


GUESSES = [(0.06, -0.05, 0.0), (-0.08, 0.04, 0.0), (0.1, 0.06, 0.005), (-0.1, -0.08, -0.005),
           (0.15, 0.0, 0.0)]  # fmt: skip


def _errors() -> list[float]:
    west, east = corridor_map("west"), corridor_map("east")
    return [math.hypot(*register(east, west, guess)[0][:2]) for guess in GUESSES]


def test_a_pillar_seen_from_its_two_sides_does_not_pull_the_maps_together(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Each robot saw the pillars' other face, which lies in the other's unknown: matched,
    the field pulls each face onto the other, 0.2 m apart. Only the cells that land where
    the others' map knows something are matched: from 8-15 cm off, east is placed within
    7 cm (0-6.4 cm, 3.4 cm on average); matching every cell, 13-18 cm off, all of it
    toward the west."""
    errors = _errors()
    assert max(errors) < 0.07 and sum(errors) / len(errors) < 0.04, errors
    monkeypatch.setattr(merge, "_known_at", lambda site, pts, pose: np.ones(len(pts), bool))
    assert min(_errors()) > 0.12  # the test can tell


def test_a_site_field_is_free_beyond_its_walls_up_to_its_edge() -> None:
    """The matching field is padded to whole coarse cells. The padding is free space: a
    wall there (as a zero in the distance transform reads) made every cell near the grid's
    edge fit, and inflated a match's score by the share of cells beyond the others' map."""
    cells = np.full((45, 61), 0, dtype=np.uint8)  # neither a multiple of 4
    cells[20, 10:50] = 100
    field = LikelihoodField.of(RobotMap(cells, (0.0, 0.0, 0.0), RES))
    finest = field.pyramid[0]
    assert finest.shape == (48, 64)
    assert finest[20, 30] == pytest.approx(1.0)
    assert float(finest[45:, :].max()) < 1e-3 and float(finest[:, 61:].max()) < 1e-3


def test_where_the_maps_say_nothing_the_configured_start_decides() -> None:
    """Two maps of a plain corridor say where the robot is across it, not along it. From a
    guess 0.3 m along it (where a run-away chain of matches leaves a robot), the match
    snaps across the corridor and stays decimetres off along it; with the configured start
    it also comes back along it."""
    west, east = corridor_map("west"), corridor_map("east")
    for m in (west, east):  # no recess, no pillars: nothing fixes x
        m.cells[m.cells == 100] = 0
        m.cells[_c(0.4), :] = np.where(m.cells[_c(0.4) + 1, :] == 0, 100, UNKNOWN)
        m.cells[_c(4.4) - 1, :] = np.where(m.cells[_c(0.4) + 1, :] == 0, 100, UNKNOWN)
    guess = (0.3, -0.05, 0.0)
    alone, _ = register(east, west, guess)
    started, score = register(east, west, guess, start=(0.0, 0.0, 0.0))
    assert abs(alone[1]) < 0.01 and abs(started[1]) < 0.01  # across: the walls
    assert abs(alone[0]) > 0.1, alone  # along: only the walls' ends, and not to the truth
    assert abs(started[0]) < 0.05 and score > 0.9, (started, score)
