"""Toda's drift experiments, short form (the full hour: bench/drift.py, marker `soak`)."""

from __future__ import annotations

import pytest

from bench import drift


def test_room_with_robotd_update_holds_the_hour_figures_over_a_short_run() -> None:
    # Toda exp. 2: after one hour |dx|, |dy| <= 1 cm and |dtheta| <= 0.05 deg. A run that
    # holds them for an hour holds them at any point of it: 2 minutes must be inside.
    r = drift.run("room", "robotd", 1500)
    dx, dy, dth = r.mean_last_10s
    assert abs(dx) <= 0.01 and abs(dy) <= 0.01, (dx, dy)
    assert abs(dth) <= 0.05, dth


def test_trees_with_robotd_update_holds_the_38_minute_figures_over_a_short_run() -> None:
    r = drift.run("trees", "robotd", 1500)
    dx, dy, dth = r.mean_last_10s
    assert abs(dx) <= 0.02 and abs(dy) <= 0.02, (dx, dy)
    assert abs(dth) <= 0.1, dth


def test_the_paper_update_creeps_along_the_optical_axis() -> None:
    # Matching the lateral-inhibited occupancy map itself (free space carved to each
    # measured range) walks away from the static lidar at about a millimetre per scan.
    r = drift.run("room", "paper", 600)
    assert r.dx_m > 0.2, r.series
    assert abs(r.dy_m) < r.dx_m / 5  # mostly along the axis (yaw 15 deg: x)


@pytest.mark.soak
def test_the_full_hour_in_the_room() -> None:
    r = drift.run("room", "robotd", drift.FULL_SCANS["room"])
    dx, dy, dth = r.mean_last_10s
    assert abs(dx) <= 0.01 and abs(dy) <= 0.01 and abs(dth) <= 0.05
