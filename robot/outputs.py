"""The session's outputs: the cloud (PLY, PCD), the path, the pictures and the map, written
after each station and at shutdown, each file replaced atomically.

The parts are copied on the loop (the maps on their worker), then written in a thread: a
slow SD card never stalls the loop, and the simulator's clock stands still meanwhile.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path

from robot.mission import Mission
from services.export import write_session
from services.geo import GeoAnchor
from services.gps_service import GpsService
from services.mapping.corrections import corrected_session
from services.mapping.files import write_map
from services.mapping.grid import OccupancyGrid
from services.mapping.live import LiveMapping
from services.messages import SweepPoint
from services.points import COLOUR_RANGE_M, PointStore
from services.pose import PoseService
from services.timebase import TimeBase
from services.workers import off_loop

log = logging.getLogger("robotd.daemon")


def write_files(
    out_dir: Path,
    points: Sequence[SweepPoint],
    path: Sequence[tuple[float, float, float, float]],
    anchor: GeoAnchor | None,
    stations_xy: Sequence[tuple[float, float]],
    grid: OccupancyGrid | None,
    trajectory: Sequence[tuple[float, ...]],
    offset_s: float,
) -> list[str]:
    """Every output file of a session (the daemon's and replay's alike): the cloud, path and
    pictures, and the map when there is one. ``path`` and ``trajectory`` rows start with
    the daemon's monotonic seconds; the files carry Unix time, ``offset_s`` later."""
    unix_path = [(t + offset_s, x, y, yaw) for t, x, y, yaw in path]
    written = write_session(out_dir, points, unix_path, anchor, stations_xy, COLOUR_RANGE_M)
    if grid is not None:
        unix_trajectory = [(t + offset_s, *rest) for t, *rest in trajectory]
        written += [f.name for f in write_map(out_dir, grid, unix_trajectory)]
    return written


class SessionOutputs:
    """Writes the outputs of one session into ``out_dir``."""

    def __init__(
        self,
        out_dir: Path,
        points: PointStore,
        pose: PoseService,
        gps: GpsService,
        mission: Mission,
        maps: LiveMapping,
        timebase: TimeBase,
    ) -> None:
        self.out_dir = out_dir
        #: Times in the files are Unix epoch seconds: the loop's clock plus its offset.
        self.time = timebase
        self.points, self.pose, self.gps, self.mission, self.maps = points, pose, gps, mission, maps
        #: Why the last write failed ("" when it did not): the daemon's exit status says so.
        self.error = ""
        #: The robot's path as last written: (time s, x m, y m, yaw rad) rows.
        self.path: list[tuple[float, float, float, float]] = []

    async def _job(self) -> Callable[[], list[str]]:
        """A snapshot of what the outputs are made of; the job it returns writes them from
        any thread."""
        corrections = await self.maps.station_corrections()
        # With the stations' pose graph, the cloud and path as it optimised them.
        points, path, stations = corrected_session(
            self.points.points, self.pose.history.path(), self.mission.done.poses, corrections
        )
        self.path = path
        anchor = self.gps.anchor
        grid, trajectory = await self.maps.snapshot()
        out_dir = self.out_dir
        offset_s = self.time.offset_ns / 1e9

        def job() -> list[str]:
            return write_files(out_dir, points, path, anchor, stations, grid, trajectory, offset_s)

        return job

    async def write(self) -> list[str]:
        """Write them all; returns the names written. A failure (the directory gone, the
        card read-only or full) is logged with the path and errno, kept in :attr:`error`,
        and returns []."""
        try:
            written = await off_loop(await self._job())
        except OSError as exc:
            error, where = exc.strerror or exc, exc.filename or self.out_dir
            self.error = f"{error} (errno {exc.errno}) path={where}"
            log.error(
                "outputs not written dir=%s error=%s errno=%s path=%s",
                self.out_dir,
                error,
                exc.errno,
                where,
            )
            return []
        self.error = ""
        log.info(
            "outputs written dir=%s points=%d failed=%d",
            self.out_dir,
            self.points.points_ok,
            self.points.steps_failed,
        )
        return written
