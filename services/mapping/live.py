"""Live mapping on the robot: the sweep's horizontal ring station by station, and a
URG-04LX (when there is one) scan by scan, each matched to its own 2D map.

Every call into a mapper runs on the ``mapping`` worker: a match takes milliseconds (more
when the grid grows or a station's ring is matched), so it never runs on the event loop, and
one thread owns the maps (the pictures and the published grid are taken from them there
too). The maps go to the live stream: the ring's after each station, the URG's once a
second and at once after a loop closure, each with its path (the graph's optimised one).

With the pose graph, a keyframe's loop search (and the map's rebuild after a closure that
moved the robot) is a call of its own on the worker, after the scan's match: the event
loop never waits for it, and the URG's next scan is read when it returns. A rebuild of
more than 50 keyframes goes on a slice at a time with the next scans
(``services/mapping/rebuild.py``); until it is done the viewers get the map from before
the closure with the corrected path, and the corrected map at the next second's publish
after it is.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from drivers.errors import SensorError
from drivers.urg import SensorClock, Urg04lx
from services.mapping import matcher
from services.mapping.files import occupancy_percent
from services.mapping.grid import OccupancyGrid
from services.mapping.mapper import Pose, Scan, compose
from services.mapping.onboard import RobotScanMapper, StationMapper, trajectory_rows
from services.messages import SweepPoint
from services.pose import PoseService
from services.recording import NullRecorder, RawRecorder
from services.workers import DeviceWorker

log = logging.getLogger("robotd.daemon")

#: How often the URG's map goes to the viewers, seconds.
URG_MAP_PUBLISH_S = 1.0
#: The most poses of the map's path sent with it (evenly thinned, newest kept).
PATH_POSES = 2000


class MapSink(Protocol):
    """Where maps go live (:class:`services.stream.LiveStream`)."""

    def publish_map(
        self,
        cells: Any,
        origin: tuple[float, float],
        resolution: float,
        pose: Pose | None,
        stamp_ns: int,
    ) -> None: ...

    def publish_map_path(self, poses: Sequence[Pose], stamp_ns: int) -> None: ...

    def publish_scan(
        self,
        ranges_m: Sequence[float],
        first_rad: float,
        last_rad: float,
        sensor: Pose,
        stamp_ns: int,
    ) -> None: ...


class LiveMapping:
    """The robot's two 2D maps and the worker they live on.

    :param mapping: the worker every mapper call runs on (inline in the simulator).
    :param urg_offset_m: the URG's position on the robot, (x forward, y left), metres.
    :param loops: map the URG with the pose graph, if GTSAM is installed.
    :param station_graph: optimise the station poses with a pose graph, likewise.
    """

    def __init__(
        self,
        mapping: DeviceWorker,
        urg_offset_m: tuple[float, float],
        *,
        loops: bool = False,
        station_graph: bool = False,
    ) -> None:
        self.worker = mapping
        #: The 2D map of the sweep's horizontal ring, matched station by station (and the
        #: stations' pose graph, with ``station_graph``).
        self.stations = StationMapper(graph=station_graph)
        #: The 2D map of the URG-04LX, matched with every scan (when there is one).
        self.urg = RobotScanMapper(urg_offset_m, loops=loops)
        if not matcher.compiled():
            log.warning(
                "mapping: the scan matcher runs in numpy, about three times slower: its C sums "
                "were not built at install (sudo apt install build-essential python3-dev, "
                "then install robotd again)"
            )
        self.urg_failures = 0
        self.recorder: RawRecorder = NullRecorder()
        self.stream: MapSink | None = None
        self._next_publish_ns = 0

    @property
    def mapper(self) -> Any:
        """The map the outputs show: the URG's when there is one, else the ring's."""
        return self.urg.mapper or self.stations.mapper

    async def snapshot(self) -> tuple[OccupancyGrid | None, list[tuple[float, ...]]]:
        """A copy of the output map's grid and its trajectory, taken on the worker."""
        mapper = self.mapper
        if mapper is None:
            return None, []
        return await self.worker.call(lambda: (mapper.grid.snapshot(), trajectory_rows(mapper)))

    async def station_corrections(self) -> dict[int, Pose]:
        """Per station, the pose graph's correction of its pose (taken on the worker)."""
        return await self.worker.call(self.stations.corrections)

    async def _publish(
        self, grid: OccupancyGrid, pose: Pose, stamp_ns: int, mapper: Any = None
    ) -> None:
        """The map and ``mapper``'s path (read on their worker) and the matched pose to the
        viewers, if any."""
        if self.stream is not None:
            cells = await self.worker.call(occupancy_percent, grid)
            self.stream.publish_map(cells, grid.origin, grid.resolution, pose, stamp_ns)
            if mapper is not None:
                path = await self.worker.call(_thinned_path, mapper)
                self.stream.publish_map_path(path, stamp_ns)

    async def add_station(self, points: Sequence[SweepPoint], pose: Pose, stamp_ns: int) -> None:
        """Match a station's ring into the map; log the correction, stream the map."""
        corrected = await self.worker.call(self.stations.add_station, points, pose, stamp_ns / 1e9)
        grid = self.stations.grid
        if corrected is None:
            log.warning("map station not mapped: %s", self.stations.why_not)
            return
        if grid is None:
            return
        log.info(
            "map station=%d ring matched dx_m=%.3f dy_m=%.3f dyaw_deg=%.2f",
            len(self.stations.corrected),
            corrected[0] - pose[0],
            corrected[1] - pose[1],
            math.degrees(math.remainder(corrected[2] - pose[2], 2 * math.pi)),
        )
        # Stamped when sent: the map as it stands now (the station's time is in the log).
        # With a URG its map is the one on the stream: two maps on one topic would alternate.
        if self.urg.mapper is None:
            await self._publish(grid, corrected, int(asyncio.get_running_loop().time() * 1e9))

    def _close_loops(self) -> tuple[int, int, int, int] | None:
        """The URG map's due loop search (on the worker): (closures now, accepted in all,
        rejected in all, map rebuilds) when it closed a loop, else None."""
        closed = self.urg.close_loops()
        mapper = self.urg.mapper
        if not closed or mapper is None:
            return None
        st: Any = mapper.stats  # the pose graph's (only it closes loops)
        return closed, st.loops_accepted, st.loops_rejected, st.rebuilds

    async def map_urg_scan(
        self, scan: Scan, odometry: Pose, stamp_ns: int, *, spinning: bool = False
    ) -> Pose:
        """One URG scan, taken at the odometry + compass pose ``odometry``, into its map (on
        the worker), then the due loop search as a call of its own; the map and its path
        to the viewers once a second, and at once after a closure. The scan's map pose.
        ``spinning``: the motors were spinning the robot on the spot when it was taken."""
        corrected = await self.worker.call(self.urg.add, scan, odometry, spinning)
        if self.stream is not None and self.urg.mapped:
            # What the map took in, where it put it: a viewer sees the scan on the map, and
            # a base station the walls it is made of (services/fleet.py sends it at 1 Hz).
            ranges = np.where(scan.valid(), scan.ranges_m, np.nan)
            sensor = compose(corrected, (*self.urg.sensor_offset, 0.0))
            first, last = float(scan.angles_rad[0]), float(scan.angles_rad[-1])
            self.stream.publish_scan(ranges.tolist(), first, last, sensor, round(scan.time_s * 1e9))
        if self.urg.loop_due:
            stats = await self.worker.call(self._close_loops)
            if stats is not None:
                corrected = self.urg.pose or corrected
                log.info("map loop closed closures=%d total=%d rejected=%d rebuilds=%d", *stats)
                self._next_publish_ns = stamp_ns  # the corrected map and path, at once
        grid = self.urg.grid
        if grid is not None and stamp_ns >= self._next_publish_ns:
            await self._publish(grid, corrected, stamp_ns, self.urg.mapper)
            self._next_publish_ns = stamp_ns + int(URG_MAP_PUBLISH_S * 1e9)
        return corrected

    async def follow_urg(
        self,
        urg: Urg04lx,
        bus: DeviceWorker,
        pose: PoseService,
        heading_trusted: asyncio.Event,
        period_s: float,
    ) -> None:
        """Every URG-04LX scan matched to its map (odometry + compass as the first guess),
        recorded, and the map streamed once a second. Starts once ``heading_trusted`` is
        set: scans before the compass is calibrated would leave ghost walls."""
        loop = asyncio.get_running_loop()
        await heading_trusted.wait()
        params = urg.parameters
        clock = SensorClock()
        while True:
            try:
                scan = await bus.call(urg.scan)
            except SensorError as exc:
                self.urg_failures += 1
                log.warning("urg scan failed error=%s", exc)
                await asyncio.sleep(period_s)
                continue
            stamp_ns = int(loop.time() * 1e9)
            # The pose when the scan was taken, not when its reply came in.
            taken_ns = clock.host_ns(scan.timestamp_ms, stamp_ns)
            here = pose.pose_at(taken_ns)
            odometry = (here.x_m, here.y_m, here.yaw_rad)
            spinning = here.spinning  # the body turns before the first tick shows it
            self.recorder.record(
                "/raw/urg",
                stamp_ns,
                {
                    "values_mm": scan.values_mm.tolist(),
                    "timestamp_ms": scan.timestamp_ms,
                    "taken_ns": taken_ns,
                    "steps": [params.amin, params.amax, params.ares, params.afrt],
                    "odometry_pose": list(odometry),
                    "spinning": spinning,
                },
            )
            await self.map_urg_scan(
                Scan(scan.ranges_m, scan.angles_rad, taken_ns / 1e9),
                odometry,
                stamp_ns,
                spinning=spinning,
            )
            await asyncio.sleep(period_s)


def _thinned_path(mapper: Any) -> list[Pose]:
    """``mapper``'s path as (x, y, yaw), at most :data:`PATH_POSES` of them, the newest last."""
    rows = trajectory_rows(mapper)
    step = max(1, -(-len(rows) // PATH_POSES))
    kept = rows[::-1][::step][::-1]
    return [(float(r[1]), float(r[2]), float(r[3])) for r in kept]
