"""The matcher's last step below a cell (services/mapping/means.py) and the grid's endpoint
moments it reads."""

from __future__ import annotations

import math

import numpy as np

from robot.sim.scanner import SimScanner, urg_angles
from robot.sim.scenarios import scenario
from services.mapping import means
from services.mapping.grid import GridSettings, OccupancyGrid
from services.mapping.mapper import Scan
from services.mapping.onboard import RobotScanMapper

WALLS = (
    (0, 3.013),
    (0, -3.013),
    (1, 1.991),
    (1, -2.007),
)  # x = +-3.013 m, y = ...; off the lattice


def _room_scan(
    pose: tuple[float, float, float], rng: np.random.Generator, noise_m: float = 0.01
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 6 x 4 m room's walls seen from ``pose``: world endpoints, base-frame points, ranges."""
    x, y, th = pose
    bearings = np.linspace(-2.1, 2.1, 682) + th
    d = np.stack((np.cos(bearings), np.sin(bearings)), 1)
    with np.errstate(divide="ignore"):
        hits = [(v - (x, y)[k]) / d[:, k] for k, v in WALLS]
    ranges = np.min([np.where(t > 0, t, np.inf) for t in hits], axis=0)
    ranges = ranges + rng.normal(0.0, noise_m, len(ranges))
    world = np.array((x, y)) + d * ranges[:, None]
    c, s = math.cos(th), math.sin(th)
    local = (world - (x, y)) @ np.array(((c, -s), (s, c)))
    return world, local, ranges


def test_the_moments_are_each_cells_endpoints_and_survive_the_grid_growing() -> None:
    grid = OccupancyGrid(GridSettings(endpoint_means=True))
    ends = np.array([[0.013, 0.021], [0.017, 0.035], [7.5, -6.2]])  # the last grows the grid
    grid.update((0.0, 0.0), ends, np.hypot(ends[:, 0], ends[:, 1]))
    assert grid.moments is not None
    cells = grid.to_cells(ends)
    first = grid.moments[int(cells[0, 1]), int(cells[0, 0])]
    offsets = cells[:2] - cells[:2].astype(int) - 0.5
    assert first[0] == 2.0
    np.testing.assert_allclose(first[1:3], offsets.sum(axis=0))
    np.testing.assert_allclose(first[3], (offsets[:, 0] ** 2).sum())
    far = grid.moments[int(cells[2, 1]), int(cells[2, 0])]
    assert far[0] == 1.0 and grid.moments[..., 0].sum() == 3.0
    assert OccupancyGrid(GridSettings()).moments is None  # only where asked for


def test_a_wall_off_the_lattice_gives_its_own_line_not_a_cell_centre() -> None:
    rng = np.random.default_rng(3)
    grid = OccupancyGrid(GridSettings(endpoint_means=True))
    for _ in range(20):
        world, _, ranges = _room_scan((0.0, 0.0, 0.0), rng)
        grid.update((0.0, 0.0), world, ranges)
    assert grid.moments is not None
    probe = grid.to_cells(np.array([[0.5, 1.99], [3.0, 0.4]]))
    mu, normal, ok = means.lines(grid.moments, probe)
    assert ok.all()
    got_y = grid.origin[1] + (probe[0, 1].astype(int) + 0.5 + mu[0, 1]) * grid.resolution
    got_x = grid.origin[0] + (probe[1, 0].astype(int) + 0.5 + mu[1, 0]) * grid.resolution
    assert abs(got_y - 1.991) < 0.003 and abs(got_x - 3.013) < 0.003, (got_x, got_y)
    assert abs(abs(normal[0, 1]) - 1.0) < 0.01 and abs(abs(normal[1, 0]) - 1.0) < 0.01
    # From a pose a third of a cell off, the lines bring the scan back to within 3 mm.
    truth = (0.1, 0.05, math.radians(2.0))
    _, local, _ = _room_scan(truth, rng)
    x, y, th = means.refine(grid.moments, grid.origin, grid.resolution, local,
                            (0.113, 0.04, truth[2]), prior=None, weights=(0.0, 0.0),
                            iterations=10)  # fmt: skip
    assert math.hypot(x - truth[0], y - truth[1]) < 0.003, (x, y)
    assert th == truth[2]  # the heading is the field's, kept


def test_random_moments_and_points_give_a_finite_pose_within_the_step_limit() -> None:
    rng = np.random.default_rng(11)
    for _ in range(100):
        moments = np.abs(rng.normal(0.0, 3.0, (40, 40, 6)))
        moments[..., 1:3] -= 1.5
        pts = rng.uniform(-0.6, 0.6, (int(rng.integers(0, 300)), 2))
        guess = (float(rng.uniform(0.6, 0.9)), float(rng.uniform(0.6, 0.9)), 0.3)
        weights = (float(rng.uniform(0, 1e4)), 0.0)
        x, y, th = means.refine(moments, (0.0, 0.0), 0.04, pts, guess, prior=guess,
                                weights=weights, iterations=5)  # fmt: skip
        assert all(map(math.isfinite, (x, y, th)))
        assert math.hypot(x - guess[0], y - guess[1]) <= means.MAX_MOVE_CELLS * 0.04 + 1e-12
        assert th == guess[2]


def test_a_robot_driving_up_the_hall_stays_with_its_map_where_the_end_wall_comes_into_range() -> (
    None
):
    # The URG's mapper, given the true pose as odometry, driven north up strip 0 of the
    # hall at 1 cm a scan with no range noise. The north wall (y = 20 m) enters the URG's
    # 5.6 m at y = 14.4 m; on the field's peaks alone the map fell 2.0 cm behind the robot
    # there, for good (docs/fleet.md). With the lines below a cell: within 0.5 cm.
    world = scenario("hall", 0).world
    angles = urg_angles()
    robot = RobotScanMapper()
    lags = []
    for k in range(-10, 401):
        north = 0.01 * max(k, 0)
        scanner = SimScanner(world, (2.5, 13.0 + north, math.pi / 2), 0.8, noise_floor_m=0.0,
                             noise_fraction=0.0, seed=100 + k)  # fmt: skip
        got = robot.add(Scan(scanner.scan_mm(0.0) / 1000.0, angles, 0.1 * k),
                        (0.0, north, math.pi / 2))  # fmt: skip
        if k >= 10:  # past the first steps (the first lags a scan, leaving the stand)
            lags.append(got[1] - north)
    assert max(abs(v) for v in lags) < 0.005, max(lags, key=abs)
