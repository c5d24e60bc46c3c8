"""The mission: calibrate the compass if no calibration is stored, then for each station
drive there (through the obstacle guard), face the scene, let the heading settle, sweep,
map the station's ring, and write the outputs.

:class:`Navigator` drives between stations on the pose estimate; :class:`Mission` runs the
stations in order. Both only command services: the buses are the services' business.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from drivers.errors import SensorError
from robot.config import Config
from robot.hardware import Robot, calibration_path
from services.geo import GeoAnchor
from services.mapping.live import LiveMapping
from services.messages import SweepPoint
from services.obstacles import ObstacleGuard
from services.odometry import wrap
from services.points import PointStore
from services.pose import PoseService
from services.recording import NullRecorder, RawRecorder
from services.sweep import SweepPattern, SweepService, SweepStats
from services.workers import DeviceWorker

log = logging.getLogger("robotd.daemon")

#: Wait at a station before sweeping: five stationary compass time constants.
HEADING_SETTLE_S = 1.5


class Navigator:
    """Drives between stations on the pose estimate, through the obstacle guard."""

    def __init__(
        self,
        pose: PoseService,
        guard: ObstacleGuard,
        *,
        drive_speed: float = 0.5,
        turn_speed: float = 0.35,
        period_s: float = 0.05,
    ) -> None:
        self.pose, self.guard = pose, guard
        self.drive_speed, self.turn_speed, self.period_s = drive_speed, turn_speed, period_s

    async def turn_to(
        self, yaw: float, tolerance_rad: float = math.radians(3.0), timeout_s: float = 30.0
    ) -> bool:
        """Turn in place to ``yaw``; False only if an obstacle blocks the turn.

        The wheels' yaw is coarse (one encoder tick is several degrees on a small robot), so
        after each turn the robot stands a moment for the compass to settle the estimate,
        then corrects, up to three times.
        """
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        for _ in range(3):
            while loop.time() < deadline:
                error = wrap(yaw - self.pose.latest().yaw_rad)
                if abs(error) <= tolerance_rad:
                    break
                speed = self.turn_speed * min(1.0, max(0.3, abs(error) / math.radians(30)))
                direction = 1.0 if error > 0 else -1.0
                if await self.guard.drive(-direction * speed, direction * speed) is not None:
                    return False
                await asyncio.sleep(self.period_s)
            self.guard.stop()
            await asyncio.sleep(0.6)  # standing still: the compass settles the heading
            if abs(wrap(yaw - self.pose.latest().yaw_rad)) <= tolerance_rad:
                break
        return True

    async def go_to(
        self, x: float, y: float, tolerance_m: float = 0.02, stall_s: float = 60.0
    ) -> bool:
        """Turn toward the goal, then drive to it steering on the heading; False if blocked,
        or if the robot came no 5 cm nearer in ``stall_s`` (a fixed time limit would stop a
        slow robot on a long leg, and never stop a stuck one early)."""
        here = self.pose.latest()
        if math.hypot(x - here.x_m, y - here.y_m) <= tolerance_m:
            return True
        if not await self.turn_to(math.atan2(y - here.y_m, x - here.x_m)):
            return False
        loop = asyncio.get_running_loop()
        nearest, progress_at = math.inf, loop.time()
        while loop.time() - progress_at < stall_s:
            here = self.pose.latest()
            dx, dy = x - here.x_m, y - here.y_m
            distance = math.hypot(dx, dy)
            if distance < nearest - 0.05:
                nearest, progress_at = distance, loop.time()
            # Along-track distance: stop when the goal is reached or passed.
            along = dx * math.cos(here.yaw_rad) + dy * math.sin(here.yaw_rad)
            if distance <= tolerance_m or along <= 0:
                break
            heading_error = wrap(math.atan2(dy, dx) - here.yaw_rad) if distance > 0.1 else 0.0
            speed = self.drive_speed * min(1.0, max(0.2, distance / 0.3))
            steer = max(-0.3, min(0.3, 1.5 * heading_error)) * speed
            if (blocked := await self.guard.drive(speed - steer, speed + steer)) is not None:
                log.warning(
                    "station not reached: blocked side=%s distance_m=%.2f",
                    blocked.side,
                    blocked.distance_m,
                )
                return False
            await asyncio.sleep(self.period_s)
        self.guard.stop()
        await asyncio.sleep(0.5)
        here = self.pose.latest()
        return math.hypot(x - here.x_m, y - here.y_m) <= max(tolerance_m, 0.05)


@dataclass
class MissionResult:
    points: list[SweepPoint] = field(default_factory=list)
    stations_reached: list[bool] = field(default_factory=list)
    station_poses: list[tuple[float, float, float, float]] = field(default_factory=list)
    path: list[tuple[float, float, float, float]] = field(default_factory=list)
    pauses: list[tuple[float, float]] = field(default_factory=list)
    anchor: GeoAnchor | None = None
    anchor_source: str = ""
    outputs: list[str] = field(default_factory=list)
    calibrated: bool = False
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    stats: dict[str, Any] = field(default_factory=dict)
    stream_port: int | None = None
    #: Why the outputs could not be written ("" when they were): the exit status says failure.
    output_error: str = ""
    #: The event loop's longest stall seen, in seconds.
    worst_loop_lag_s: float = 0.0
    #: Points and failed steps of the mission (kept when the cloud itself is released).
    points_ok: int = 0
    steps_failed: int = 0


@dataclass
class StationsDone:
    """What the mission did: which stations it reached, where it stood, and whether it
    calibrated the compass first."""

    reached: list[bool] = field(default_factory=list)
    #: (x m, y m, yaw rad, time s) at the start of each sweep.
    poses: list[tuple[float, float, float, float]] = field(default_factory=list)
    calibrated: bool = False


class Mission:
    """The stations of ``[sweep]``, in order.

    ``sweeper`` is None when the LIDAR or a servo is missing: the mission still drives to
    the first station, then fails with a :class:`SensorError` saying so (the other
    services have run, and ``check`` names the part). ``write_outputs`` is called after
    each station.
    """

    def __init__(
        self,
        config: Config,
        robot: Robot,
        i2c: DeviceWorker,
        pose: PoseService,
        guard: ObstacleGuard,
        sweeper: SweepService | None,
        points: PointStore,
        maps: LiveMapping,
        write_outputs: Callable[[], Awaitable[object]],
    ) -> None:
        sw = config.sweep
        self.config, self.robot, self.i2c = config, robot, i2c
        self.pose, self.guard, self.sweeper = pose, guard, sweeper
        self.points, self.maps = points, maps
        self.write_outputs = write_outputs
        self.pattern = SweepPattern(
            sw.pan_from_deg,
            sw.pan_to_deg,
            sw.pan_step_deg,
            sw.tilt_from_deg,
            sw.tilt_to_deg,
            sw.tilt_step_deg,
            sw.samples,
        )
        self.navigator = Navigator(
            pose, guard, drive_speed=sw.drive_speed, turn_speed=sw.turn_speed
        )
        self.done = StationsDone()
        self.recorder: RawRecorder = NullRecorder()
        #: Set once the compass is calibrated (or needs no calibration): before that the
        #: heading can be tens of degrees off, and scans put into a map would stay there.
        self.heading_trusted = asyncio.Event()

    @property
    def sweep_stats(self) -> SweepStats:
        return self.sweeper.stats if self.sweeper is not None else SweepStats()

    @property
    def progress(self) -> tuple[int, int, int]:
        """(station, steps done, steps in the sweep) of the sweep under way."""
        if self.sweeper is None:
            return 0, 0, 0
        done, total = self.sweeper.progress
        return self.sweeper.station, done, total

    async def _calibrate_if_missing(self) -> None:
        if (
            self.config.sweep.calibrate_compass != "if-missing"
            or self.robot.compass is None
            or calibration_path(self.config).exists()
        ):
            return
        from robot.calibrate import CalibrationError, calibrate_compass_async

        log.info("no compass calibration stored: spinning to calibrate")
        try:
            await calibrate_compass_async(self.robot, self.i2c)
            self.done.calibrated = True
        except (CalibrationError, SensorError) as exc:
            log.error("compass calibration failed error=%s: headings uncorrected", exc)
        self.pose.reset_yaw()  # take the first calibrated reading as truth
        await self.pose.read_compass_once()

    async def run(self) -> None:
        cfg = self.config.sweep
        async with asyncio.timeout(30.0):
            await self.pose.ready.wait()
        await self._calibrate_if_missing()
        self.heading_trusted.set()
        for index, (x, y) in enumerate(cfg.stations):
            station = index + 1
            reached = True
            here = self.pose.latest()
            if index > 0 or math.hypot(x - here.x_m, y - here.y_m) > 0.05:
                log.info("driving to station=%d x=%.2f y=%.2f", station, x, y)
                reached = await self.navigator.go_to(x, y)
            if cfg.face is not None:
                here = self.pose.latest()
                await self.navigator.turn_to(
                    math.atan2(cfg.face[1] - here.y_m, cfg.face[0] - here.x_m)
                )
            self.guard.stop()
            # Let the heading settle on the compass before measuring from here.
            await asyncio.sleep(HEADING_SETTLE_S)
            points = await self._sweep_station(station, reached)
            log.info(
                "sweep done station=%d points=%d failed=%d",
                station,
                sum(p.ok for p in points),
                sum(not p.ok for p in points),
            )
            await self.write_outputs()

    async def _sweep_station(self, station: int, reached: bool) -> list[SweepPoint]:
        here = self.pose.latest()
        self.done.reached.append(reached)
        self.done.poses.append((here.x_m, here.y_m, here.yaw_rad, here.stamp_ns / 1e9))
        self.recorder.record(
            "/mission/station",
            here.stamp_ns,
            {"station": station, "x_m": here.x_m, "y_m": here.y_m, "yaw_rad": here.yaw_rad,
             "reached": reached},
        )  # fmt: skip
        log.info(
            "sweep start station=%d x=%.3f y=%.3f yaw_deg=%.2f steps=%d",
            station,
            here.x_m,
            here.y_m,
            math.degrees(here.yaw_rad),
            len(self.pattern.steps()),
        )
        if self.sweeper is None:
            raise SensorError("the sweep needs the LIDAR and both servos", part="sweep")
        points = await self.sweeper.sweep(self.pattern, station)
        self.points.flush()
        await self.maps.add_station(points, (here.x_m, here.y_m, here.yaw_rad), here.stamp_ns)
        return points
