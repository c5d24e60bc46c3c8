"""The 2D mapper: Eq. 1, window == whole grid, scan matching, the log readers, the map files."""

from __future__ import annotations

import copy
import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from robot.sim.scanner import SimScanner, urg_angles
from robot.sim.scenarios import scenario
from services.mapping.grid import GridSettings, OccupancyGrid, inhibition_kernel, lateral_inhibition
from services.mapping.logs import LogFormatError, detect, read_breezyslam, read_carmen
from services.mapping.mapper import Mapper, Scan, compose, insert_scan, relative
from services.mapping.rebuild import KeyframeScans

#: The real recordings carried with the project (tests/data/README.md: origins, licences).
DATA = Path(__file__).resolve().parent / "data"
POSE = (1.6, 1.2, math.radians(15.0))


def data_file(name: str) -> Path:
    path = DATA / name
    if not path.exists():
        pytest.fail(f"test data file missing: {path} (see tests/data/README.md)")
    return path


def room_scans(count: int, seed: int = 0) -> list[Scan]:
    scanner = SimScanner(scenario("room", seed).world, POSE, 0.8, seed=seed)
    angles = urg_angles()
    return [Scan(scanner.scan_mm(k / 12) / 1000.0, angles, k / 12) for k in range(count)]


# ---------------------------------------------------------------------- Eq. 1


def test_kernel_is_todas_eq_1() -> None:
    k = inhibition_kernel()
    assert k[1, 1] == 1.0
    assert np.all(k[[0, 0, 0, 1, 1, 2, 2, 2], [0, 1, 2, 0, 2, 0, 1, 2]] == np.float32(-1 / 20))


def test_lateral_inhibition_hand_computed() -> None:
    impulse = np.zeros((5, 5), dtype=np.float32)
    impulse[2, 2] = 1.0
    out = lateral_inhibition(impulse)
    assert out[2, 2] == pytest.approx(1.0)
    assert out[1, 1] == pytest.approx(-0.05) and out[2, 3] == pytest.approx(-0.05)
    assert out[0, 0] == 0.0
    uniform = np.full((4, 4), 2.0, dtype=np.float32)
    out = lateral_inhibition(uniform)
    assert out[1, 1] == pytest.approx(2.0 - 8 * 0.1)  # interior: gain 0.6
    assert out[0, 0] == pytest.approx(2.0 - 3 * 0.1)  # corner: three neighbours, 0 beyond
    assert out[0, 1] == pytest.approx(2.0 - 5 * 0.1)  # edge: five neighbours
    # A wall one cell thick beside free space keeps its value; its free side is pushed down.
    wall = np.array([[-2, 3.5, 0]] * 3, dtype=np.float32)
    out = lateral_inhibition(wall)
    assert out[1, 1] == pytest.approx(3.5 - (2 * 3.5 + 3 * -2 + 3 * 0) / 20)
    assert out[1, 0] == pytest.approx(-2 - (2 * -2 + 3 * 3.5) / 20)


@pytest.mark.parametrize("field", ["endpoints", "occupancy"])
def test_window_update_equals_whole_grid(field: str) -> None:
    mapper = Mapper(GridSettings(field=field), start=POSE)  # type: ignore[arg-type]
    for scan in room_scans(6):
        mapper.add(scan)
    grid = mapper.grid
    # Eq. 1 kept only on the windows scans touched == Eq. 1 over the whole grid.
    np.testing.assert_allclose(grid.inhibited, lateral_inhibition(grid.evidence), atol=1e-6)
    whole = copy.deepcopy(grid)
    whole.refilter()
    for level, (windowed, full) in enumerate(zip(grid.pyramid, whole.pyramid, strict=True)):
        np.testing.assert_allclose(windowed, full, atol=1e-6, err_msg=f"level {level}")


@pytest.mark.parametrize("field", ["endpoints", "occupancy"])
def test_a_deferred_filter_gives_the_map_that_filtering_every_update_gives(field: str) -> None:
    """What the pose graph's map rebuild relies on: the filter once at the end, the same map."""
    settings = GridSettings(field=field)  # type: ignore[arg-type]
    mapper = Mapper(settings, start=POSE)
    scans = [(mapper.points(s), mapper.add(s)) for s in room_scans(6)]
    every, once = OccupancyGrid(settings), OccupancyGrid(settings)
    with once.deferred_filter():
        for (pts, ranges), pose in scans:
            insert_scan(once, pts, ranges, pose, (0.0, 0.0))
            assert not once.pyramid[0].any()  # nothing filtered yet
    for (pts, ranges), pose in scans:
        insert_scan(every, pts, ranges, pose, (0.0, 0.0))
    np.testing.assert_array_equal(once.evidence, every.evidence)
    np.testing.assert_allclose(once.inhibited, every.inhibited, atol=1e-6)
    for level, (a, b) in enumerate(zip(once.pyramid, every.pyramid, strict=True)):
        np.testing.assert_allclose(a, b, atol=1e-6, err_msg=f"level {level}")


def test_a_map_rebuilt_a_few_keyframes_a_scan_with_the_oldest_retired_is_the_same_map() -> None:
    """The pose graph's rebuild, stepped over scans, with keyframes beyond the kept ones
    retired into a map of their own: the map of every scan put in at once."""
    mapper = Mapper(start=POSE)
    scans = [(mapper.points(s), mapper.add(s)) for s in room_scans(7)]
    poses = [pose for _, pose in scans]
    at_once = OccupancyGrid()
    with at_once.deferred_filter():
        for (pts, ranges), pose in scans:
            insert_scan(at_once, pts, ranges, pose, (0.0, 0.0))
    kept = KeyframeScans(GridSettings(), (0.0, 0.0), limit=3)
    for k, ((pts, ranges), _) in enumerate(scans):
        kept.append(pts, ranges, poses[: k + 1])
    assert kept.kept_from == 4 and kept.retired is not None
    with pytest.raises(LookupError, match="keyframe 3's scan is retired"):
        kept[3]
    rebuild = kept.rebuild(poses)
    steps = 1
    while not rebuild.step(2):
        steps += 1
    assert steps == 2
    stepped = rebuild.finish()
    np.testing.assert_array_equal(stepped.evidence, at_once.evidence)
    np.testing.assert_array_equal(stepped.hits, at_once.hits)
    for level, (a, b) in enumerate(zip(stepped.pyramid, at_once.pyramid, strict=True)):
        np.testing.assert_allclose(a, b, atol=1e-6, err_msg=f"level {level}")
    # The kept one nearest keyframe 6 (itself), from nothing: what a map of it alone has.
    part = kept.rebuild_near(poses, 6, 1).finish()
    alone = OccupancyGrid()
    insert_scan(alone, *scans[6][0], poses[6], (0.0, 0.0))
    np.testing.assert_array_equal(part.evidence, alone.evidence)


def test_grid_grows_and_keeps_what_it_had() -> None:
    grid = OccupancyGrid()
    grid.update((0.0, 0.0), np.array([[1.0, 0.0]]), np.array([1.0]))
    grid.update((0.0, 0.0), np.array([[20.0, -15.0]]), np.array([25.0]))
    assert grid.shape[1] * grid.resolution > 20.0
    col, row = (grid.to_cells(np.array([[1.0, 0.0]]))[0]).astype(int)
    assert grid.evidence[row, col] == pytest.approx(0.85)  # the first scan's hit, moved


def test_fixed_extent_drops_and_counts() -> None:
    grid = OccupancyGrid(GridSettings(extent=(-1.0, -1.0, 1.0, 1.0)))
    grid.update((0.0, 0.0), np.array([[0.5, 0.0], [5.0, 0.0]]), np.array([0.5, 5.0]))
    assert grid.dropped_beams == 1


def test_bad_settings_name_the_setting() -> None:
    with pytest.raises(ValueError, match="resolution_m"):
        OccupancyGrid(GridSettings(resolution_m=0.0))


# ---------------------------------------------------------------------- matching


def test_matcher_recovers_a_known_offset() -> None:
    scans = room_scans(14, seed=3)
    mapper = Mapper(start=POSE, settle_scans=12)
    for scan in scans[:12]:
        mapper.add(scan)
    pts, _ = mapper.points(scans[13])
    guess = compose(POSE, (0.05, 0.03, math.radians(1.1)))
    found = mapper.matcher.match(mapper.grid, pts, guess)
    error = relative(POSE, found.pose)
    assert math.hypot(error[0], error[1]) < 0.005
    assert abs(math.degrees(error[2])) < 0.1


def test_pose_algebra_round_trips() -> None:
    a, b = (1.0, -2.0, 0.7), (0.3, 0.1, -0.2)
    c = compose(a, b)
    np.testing.assert_allclose(relative(a, c), b, atol=1e-12)


# ---------------------------------------------------------------------- logs


def test_breezyslam_reader_on_exp2() -> None:
    scans = list(read_breezyslam(data_file("breezyslam_exp2.dat")))
    assert len(scans) == 641
    first = scans[0].scan
    assert len(first.ranges_m) == 682
    assert math.degrees(first.angles_rad[0]) == pytest.approx(-120.0)
    assert math.degrees(first.angles_rad[-1]) == pytest.approx(120.0)
    assert scans[-1].scan.time_s - first.time_s == pytest.approx(63.2, abs=0.1)
    zeros = np.mean([np.mean(s.scan.ranges_m == 0) for s in scans])
    assert 0.5 < zeros < 0.56  # README: 52-55 % of readings are 0
    # Integrated odometry: README's +79 degrees over exp2.
    pose = (0.0, 0.0, 0.0)
    for s in scans[1:]:
        assert s.odometry is not None
        pose = compose(pose, s.odometry)
    assert math.degrees(pose[2]) == pytest.approx(79.2, abs=0.5)


def test_carmen_reader_on_intel() -> None:
    scans = list(read_carmen(data_file("intel-corrected.log.gz")))
    assert len(scans) == 910
    assert all(len(s.scan.ranges_m) == 180 for s in scans)
    assert math.degrees(scans[0].scan.angles_rad[0]) == pytest.approx(-90.0)
    assert all(s.reference is not None for s in scans)
    # README: odometry disagrees with the corrected relative pose by 7.1 cm / 1.9 deg median.
    t, r = [], []
    for a, b in itertools.pairwise(scans):
        assert a.reference and b.reference and b.odometry
        e = relative(relative(a.reference, b.reference), b.odometry)
        t.append(math.hypot(e[0], e[1]))
        r.append(abs(math.degrees(e[2])))
    assert float(np.median(t)) == pytest.approx(0.071, abs=0.005)
    assert float(np.median(r)) == pytest.approx(1.9, abs=0.1)


def test_bad_log_lines_are_named(tmp_path: Path) -> None:
    bad = tmp_path / "short.dat"
    bad.write_text("1 2 3\n")
    with pytest.raises(LogFormatError, match=r"short\.dat:1: expected 707 tokens, got 3"):
        list(read_breezyslam(bad))
    carmen = tmp_path / "bad.log"
    carmen.write_text("# comment\nFLASER 3 1.0 2.0\n")
    with pytest.raises(LogFormatError, match=r"bad\.log:2"):
        list(read_carmen(carmen))
    with pytest.raises(FileNotFoundError, match="no such log"):
        list(read_carmen(tmp_path / "missing.log"))
    # A garbled logger stamp (provenance only, never mapped) leaves the scan to be mapped.
    carmen.write_text("FLASER 3 1.0 2.0 3.0 0 0 0 0 0 0 12.5 host garbled\n")
    (scan,) = read_carmen(carmen)
    assert scan.host == "host" and scan.logger_s is None and scan.scan.time_s == 12.5


def test_a_carmen_logs_laser_offset_places_the_laser_and_a_bad_one_is_named(
    tmp_path: Path,
) -> None:
    log = tmp_path / "robot.log"
    scan = "FLASER 3 1.0 2.0 3.0 0 0 0 0 0 0 12.5 host 0.1\n"
    log.write_text("PARAM robot_frontlaser_offset 0.25 1.0 host 1.0\n" + scan)
    assert detect(log).sensor_offset == (0.25, 0.0)
    log.write_text(scan + "PARAM robot_frontlaser_offset 0.25 1.0 host 1.0\n")
    assert detect(log).sensor_offset == (0.0, 0.0)  # parameters come before the scans
    assert detect(tmp_path / "missing.log").sensor_offset == (0.0, 0.0)  # the reader names it
    for value in ("nan", "inf", "-3.5", "0.2.5"):
        log.write_text(f"# head\nPARAM robot_frontlaser_offset {value} 1.0 host 1.0\n" + scan)
        with pytest.raises(
            LogFormatError, match=rf"robot\.log:2: robot_frontlaser_offset: .*'{value}'"
        ):
            detect(log)


def test_map_png_shows_exactly_the_pgm_classes(tmp_path: Path) -> None:
    """map.png must not draw free space where map.pgm (what a navigation stack reads) has
    unknown: every picture pixel of a cell has that cell's PGM value (path aside)."""
    import cv2

    from services.mapping.files import pgm_bytes, png_bytes

    mapper = Mapper(GridSettings(), start=POSE)
    for scan in room_scans(3):
        mapper.add(scan)
    grid = mapper.grid
    _, pixels = pgm_bytes(grid).split(b"255\n", 1)
    rows, cols = grid.shape
    pgm = np.frombuffer(pixels, np.uint8).reshape(rows, cols)
    png = cv2.imdecode(np.frombuffer(png_bytes(grid, []), np.uint8), cv2.IMREAD_COLOR)
    assert png is not None
    zoom = png.shape[0] // rows
    assert zoom >= 1 and max(png.shape[:2]) >= 800
    sampled = png[zoom // 2 :: zoom, zoom // 2 :: zoom, 0][:rows, :cols]
    # Scale bar and axes are drawn in the bottom corners: compare the rest.
    keep = np.ones_like(pgm, dtype=bool)
    keep[-max(1, 100 // zoom) :, :] = False
    assert (pgm == 254).sum() > 100 and (pgm == 0).sum() > 20
    np.testing.assert_array_equal(sampled[keep], pgm[keep])


def test_walls_are_published_where_the_beams_end_and_not_behind_them() -> None:
    """A wall 3 m ahead seen 300 times through the URG's noise (sigma 2.25 cm there): cells
    behind it collect stray hits that no beam ever clears. With ``wall_peak`` only the cells
    where the beams end most are walls: all within 1.5 cells of it, its whole width still."""
    rng = np.random.default_rng(0)
    angles = np.radians(np.linspace(-30.0, 30.0, 121))
    wall_x = 3.0
    along = wall_x * np.tan(angles)

    def occupied_x(settings: GridSettings) -> tuple[np.ndarray, int]:
        grid = OccupancyGrid(settings)
        for _ in range(300):
            depth = wall_x + rng.normal(0.0, 0.0225, len(angles))
            hits = np.stack((depth, along * depth / wall_x), axis=-1)
            grid.update((0.0, 0.0), hits, np.hypot(hits[:, 0], hits[:, 1]))
        rows, cols = np.nonzero(grid.probability() > 0.65)
        centres = grid.cell_centres(rows, cols)
        return centres[:, 0], len(np.unique(rows))

    evidence_x, _ = occupied_x(GridSettings())
    peak_x, peak_rows = occupied_x(GridSettings(wall_peak=0.2))
    assert np.max(np.abs(evidence_x - wall_x)) > 0.06  # stray cells behind the wall
    assert np.max(np.abs(peak_x - wall_x)) <= 0.06
    wall_rows = int(np.ptp(along) / 0.04)
    assert peak_rows >= 0.95 * wall_rows, (peak_rows, wall_rows)


def test_the_damped_step_solves_what_numpy_solves() -> None:
    """The matcher's 3 x 3 Levenberg-Marquardt step (Cramer's rule on Python floats) against
    numpy's solver on the same damped system, for random symmetric positive systems."""
    from services.mapping.matcher import _solve3

    rng = np.random.default_rng(7)
    for _ in range(200):
        a = rng.normal(size=(3, 5)) * rng.uniform(0.1, 100.0, size=(3, 1))
        h, g = a @ a.T, rng.normal(size=3)
        damping = float(rng.choice([0.0, 1e-6, 1e-3, 1.0, 1e3]))
        lhs = h + np.diag(damping * (np.diag(h) + 1e-9))
        upper = (h[0, 0], h[0, 1], h[0, 2], h[1, 1], h[1, 2], h[2, 2])
        got = _solve3(upper, (g[0], g[1], g[2]), damping)
        assert got is not None
        np.testing.assert_allclose(got, np.linalg.solve(lhs, g), rtol=1e-7, atol=1e-12)
    assert _solve3((0.0,) * 6, (1.0, 1.0, 1.0)) is None
