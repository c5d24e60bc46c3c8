"""The pose graph live in the daemon: a loop closure runs on the mapping worker, never on
the event loop, and the corrected map and path go to the viewers at once.

The robot drives twice round a pillar of the simulated hall with a URG-04LX (scans cast in
the simulator's world); each scan goes through :meth:`LiveMapping.map_urg_scan`, as the
daemon's URG task sends it. The first loop search is held inside its worker call until the
event loop has gone round 50 times, publishing to a real stream each time: a closure that
blocked the loop would hang this test (it fails at the timeout instead).
"""

from __future__ import annotations

import asyncio
import functools
import math
import threading
from typing import Any

import numpy as np
import pytest

pytest.importorskip("gtsam")

from robot.sim.scanner import SimScanner, urg_angles
from robot.sim.scenarios import scenario
from services.mapping.live import LiveMapping
from services.mapping.mapper import Pose, Scan, relative
from services.stream import LiveStream
from services.workers import DeviceWorker

#: Round the pillar at (5, 5) m, 3 m out, in 3 cm steps (0.57 degrees of turn a scan,
#: under RobotScanMapper.max_turn_deg, so every scan goes into the map), twice.
RADIUS_M, STEP_M, LAPS = 3.0, 0.03, 2


def loop_scans() -> list[tuple[Scan, Pose]]:
    world = scenario("hall").world
    per_lap = round(2 * math.pi * RADIUS_M / STEP_M)
    scans = []
    for i in range(per_lap * LAPS + 1):
        a = 2 * math.pi * i / per_lap - math.pi / 2
        pose = (5.0 + RADIUS_M * math.cos(a), 5.0 + RADIUS_M * math.sin(a), a + math.pi / 2)
        ranges = SimScanner(world, pose, 0.3, seed=i).scan_mm(0.0) / 1000.0
        scans.append((Scan(ranges, urg_angles(), 0.1 * i), pose))
    return scans


class Sink:
    """What the viewers were sent of the map, in order."""

    def __init__(self, stream: LiveStream) -> None:
        self.stream = stream
        self.sent: list[tuple[str, int]] = []
        self.scans: list[tuple[int, Any]] = []

    def publish_map(
        self, cells: Any, origin: Any, resolution: float, pose: Any, stamp: int
    ) -> None:
        self.stream.publish_map(cells, origin, resolution, pose, stamp)
        self.sent.append(("map", stamp))

    def publish_map_path(self, poses: Any, stamp_ns: int) -> None:
        self.stream.publish_map_path(poses, stamp_ns)
        self.sent.append(("path", len(poses)))

    def publish_scan(
        self, ranges: Any, first: float, last: float, sensor: Any, stamp_ns: int
    ) -> None:
        self.stream.publish_scan(ranges, first, last, sensor, stamp_ns)
        self.scans.append((stamp_ns, sensor))


def test_a_loop_closure_runs_on_the_mapping_worker_while_the_loop_keeps_publishing(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from services.mapping import slam as slam_module

    # The poses given are the truth: a closure moves the robot millimetres, under the 5 cm
    # that rebuilds the map, so the threshold is lowered here and the rebuild runs too.
    monkeypatch.setattr(
        slam_module, "SlamSettings", functools.partial(slam_module.SlamSettings, rebuild_m=0.0)
    )
    scans = loop_scans()
    held, release = threading.Event(), threading.Event()
    ticks_while_held: list[bool] = []
    stream = LiveStream(port=0)
    sink = Sink(stream)

    async def run() -> LiveMapping:
        worker = DeviceWorker("mapping", timeout_s=60.0)  # a thread, as on the robot
        maps = LiveMapping(worker, (0.0, 0.0), loops=True)
        maps.stream = sink

        def hold_first_search() -> None:
            """Hold the graph's first loop search inside its worker call until released."""
            slam: Any = maps.urg.mapper
            original = slam._close_loops

            def hold(k: int) -> None:
                slam._close_loops = original
                held.set()
                release.wait(60.0)
                original(k)

            slam._close_loops = hold

        hooked: list[bool] = []

        async def drive() -> None:
            for scan, pose in scans:
                await maps.map_urg_scan(scan, pose, int(scan.time_s * 1e9))
                if maps.urg.mapper is not None and not hooked:  # the graph exists now
                    hooked.append(True)
                    hold_first_search()

        async def watch() -> None:
            while not held.is_set():
                await asyncio.sleep(0.001)
            for i in range(50):  # the loop goes round, and the stream is fed, while held
                stream.publish_status({"tick": i}, i)
                ticks_while_held.append(worker.busy and not release.is_set())
                await asyncio.sleep(0.002)
            release.set()

        async with asyncio.timeout(120):
            await asyncio.gather(drive(), watch())
        worker.close()
        return maps

    try:
        maps = asyncio.run(run())
    finally:
        stream.close()
    assert len(ticks_while_held) == 50 and all(ticks_while_held)
    slam: Any = maps.urg.mapper
    assert slam.stats.loops_accepted >= 1, (slam.stats.loops_accepted, slam.stats.loops_rejected)
    assert slam.stats.rebuilds >= 1
    # The map and its path went out with the closure, the path the graph's (every scan):
    # once a second the path has 1, 11, 21, ... poses (from the map's first scan),
    # at once after a closure whatever it has then (and the cadence restarts from there).
    paths = [n for what, n in sink.sent if what == "path"]
    assert paths == sorted(paths) and paths[-1] <= len(scans) - 1, paths
    assert any(n % 10 != 1 for n in paths), paths
    # Every scan the map took in went to the viewers, at the scan's time and where the map
    # put the URG (the poses given are the truth: within centimetres of it); the first
    # scans, before the heading held, did not.
    taken = {round(scan.time_s * 1e9): pose for scan, pose in scans}
    assert len(scans) - 10 <= len(sink.scans) < len(scans), (len(sink.scans), len(scans))
    for stamp, sensor in sink.scans:
        truth = taken[stamp]
        assert math.hypot(sensor[0] - truth[0], sensor[1] - truth[1]) < 0.05, (stamp, sensor)
    x, y, yaw = slam.pose
    end = scans[-1][1]
    assert math.hypot(x - end[0], y - end[1]) < 0.05
    assert abs(math.degrees(math.remainder(yaw - end[2], 2 * math.pi))) < 1.0


def test_a_long_rebuild_runs_over_the_next_scans_on_a_map_of_the_keyframes_near_the_robot() -> None:
    """A rebuild of more keyframes than ``rebuild_per_scan`` is stepped over the next scans
    (no scan waits for the whole map); meanwhile the front end matches on a map of the
    keyframes nearest the robot, the viewers are shown the whole map from before, and the
    robot is never lost."""
    from services.mapping.slam import SlamMapper, SlamSettings

    settings = SlamSettings(rebuild_m=0.0, rebuild_per_scan=20)
    scans = loop_scans()
    slam = SlamMapper(settings=settings, start=scans[0][1])
    stepping: list[int] = []  # scans during which a rebuild was under way
    shown_whole: list[bool] = []
    errors: list[float] = []  # metres from the truth, each scan
    before = scans[0][1]
    for i, (scan, pose) in enumerate(scans):
        slam.add(scan, relative(before, pose))
        before = pose
        if slam._rebuild is not None:
            stepping.append(i)
            shown_whole.append(slam.grid is not slam.front.grid)
        errors.append(math.hypot(slam.pose[0] - pose[0], slam.pose[1] - pose[1]))
    assert slam.stats.rebuilds >= 1 and len(stepping) >= 3, (slam.stats.rebuilds, stepping)
    assert all(shown_whole)
    assert max(errors) < 0.25  # never lost (the first lap drifts 0.2 m before its closure)
    full = slam.build_map()
    known = int(np.count_nonzero(full.known()))
    assert int(np.count_nonzero(slam.grid.known())) > 0.9 * known
    x, y, yaw = slam.pose
    end = scans[-1][1]
    assert math.hypot(x - end[0], y - end[1]) < 0.05
    assert abs(math.degrees(math.remainder(yaw - end[2], 2 * math.pi))) < 1.0

    # The final optimisation (robotd map's, at the log's end) moves the keyframes to the
    # graph's optimum, which iSAM2's incremental estimate is not quite: a fresh solve from
    # iSAM2's estimate lowers the cost, from the finished one it finds nothing to gain.
    import gtsam

    graph = slam.isam.getFactorsUnsafe()

    def values(poses: list[Pose]) -> Any:
        out = gtsam.Values()
        for k, p in enumerate(poses):
            out.insert(k, gtsam.Pose2(*p))
        return out

    def gain(poses: list[Pose]) -> float:
        start = values(poses)
        solved = gtsam.LevenbergMarquardtOptimizer(graph, start).optimize()
        return float(graph.error(start) - graph.error(solved))

    incremental = float(graph.error(values(slam.estimates)))
    to_gain = gain(slam.estimates)  # 3 % of the cost, on this drive
    assert to_gain > 0.01 * incremental
    assert slam.finish() >= 0.0
    final = float(graph.error(values(slam.estimates)))
    assert final < incremental
    assert gain(slam.estimates) < 1e-3 * to_gain
    x, y, _ = slam.trajectory()[-1, 1:]
    assert math.hypot(x - end[0], y - end[1]) < 0.05
