"""The daemon: one asyncio TaskGroup of named services around the mission.

Services (each a task): ``pose`` (encoders and compass), ``motion`` (camera frames into the
motion gate), ``obstacles`` (ultrasonics while driving), ``gps`` (fixes, the frame's
anchor), ``publish`` (pose, status and camera to the live stream), and ``mission``: calibrate
the compass if no calibration is stored, then for each station drive there (obstacle-aware),
face the scene, sweep, and write the outputs. Blocking I/O runs in one worker per bus
(:mod:`services.workers`), inline in the simulator.

Shutdown (SIGTERM, SIGINT, or the mission done with ``once``): the mission is cancelled,
the drive stopped, the servos released, the outputs written atomically, the stream closed.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from drivers.errors import SensorError
from robot.config import Config, to_toml
from robot.hardware import Robot, state_directory
from robot.mission import Mission, MissionResult
from robot.notify import Notifier, watchdog_period_s
from robot.outputs import SessionOutputs
from robot.status import publish_live, status_line
from robot.wiring import head_geometry, motion_gate, range_filter
from services.fleet import FleetError, open_link
from services.gps_service import GpsService
from services.mapping.live import LiveMapping
from services.motion_gate import MotionGateService
from services.obstacles import ObstacleGuard
from services.points import PointStore
from services.pose import PoseService
from services.recording import NullRecorder, Recorder, RecordingSettings
from services.sweep import SweepService
from services.timebase import TimeBase
from services.workers import DeviceWorker, LoopWatch

log = logging.getLogger("robotd.daemon")

#: A bus worker in one call for longer than this is reported stuck in STATUS.
STUCK_AFTER_S = 2.0


class StartError(RuntimeError):
    """The daemon could not start (the message says what and why): nothing was left open."""


class Daemon:
    """Everything robotd runs, for one robot (real, emulated or simulated): the services
    wired to their buses, the mission, and their life from start to shutdown."""

    def __init__(
        self,
        config: Config,
        robot: Robot,
        out_dir: Path,
        *,
        inline: bool = False,
        stream: bool | None = None,
        epoch_ns: Callable[[], int] | None = None,
    ) -> None:
        self.config = config
        self.robot = robot
        self.out_dir = out_dir
        self.stream_enabled = config.stream.enabled if stream is None else stream
        #: What a user sees is stamped in epoch time (``epoch_ns``: the wall clock, None:
        #: the system's); on the loop's clock once :meth:`run` starts.
        self.time = TimeBase(time.monotonic_ns, epoch_ns)
        # One worker per bus: a wedged bus blocks its own worker, nothing else.
        self.i2c = DeviceWorker("i2c", inline=inline)
        gpio = DeviceWorker("ultrasonic", inline=inline, timeout_s=2.0)
        serial = DeviceWorker("gps", inline=inline, timeout_s=5.0)
        camera = DeviceWorker("camera", inline=inline, timeout_s=15.0)
        self.urg_worker = DeviceWorker("urg", inline=inline, timeout_s=2.0)
        mapping = DeviceWorker("mapping", inline=inline, timeout_s=30.0)
        #: Every worker: the watchdog and STATUS watch them all, shutdown stops them all.
        self.workers = (self.i2c, gpio, serial, camera, self.urg_worker, mapping)
        enc, us, m = config.encoders, config.ultrasonic, config.motion
        self.pose = PoseService(
            robot.left_encoder,
            robot.right_encoder,
            robot.compass,
            self.i2c,
            metres_per_tick=enc.metres_per_tick,
            track_width_m=enc.track_width_m,
            drive=robot.drive,
        )
        self.guard = ObstacleGuard(
            robot.drive,
            robot.ultrasonics,
            {"front": us.stop_front_m, "left": us.stop_left_m, "right": us.stop_right_m},
            gpio,
            max_speed=config.motors.max_speed,
        )
        self.gate = MotionGateService(
            robot.camera if m.enabled else None,
            motion_gate(config),
            camera,
            frames_per_s=m.frames_per_s,
            robot_moving=self._robot_moving,
        )
        self.gps = GpsService(robot.gps, serial, self.pose)
        self.points = PointStore()
        urg = (config.urg.x_m, config.urg.y_m)
        graphs = {"loops": config.urg.loop_closure, "station_graph": config.sweep.station_graph}
        self.maps = LiveMapping(mapping, urg, **graphs)
        sweeper = None
        if robot.lidar is not None and robot.pan is not None and robot.tilt is not None:
            sweeper = SweepService(
                robot.lidar,
                robot.pan,
                robot.tilt,
                self.i2c,
                self.pose,
                self.gate,
                range_filter(config),
                head_geometry(config),
                self.points.emit,
                release_when_idle=config.servos.release_when_idle,
            )
        self.mission = Mission(
            config, robot, self.i2c, self.pose, self.guard, sweeper, self.points, self.maps,
            self.write_outputs,
        )  # fmt: skip
        self.outputs = SessionOutputs(
            out_dir, self.points, self.pose, self.gps, self.mission, self.maps, self.time
        )
        self.stream: Any = None
        self.fleet: Any = None
        self.recorder: Recorder | NullRecorder = NullRecorder()
        self.result = MissionResult()
        self._started_wall = time.monotonic()
        self._moves_seen = 0
        self.loop_watch = LoopWatch()
        #: Set when the mission has ended (done, failed or cancelled).
        self.mission_done = asyncio.Event()

    def _start_recording(self) -> None:
        """Open the recording and hand it to every service that reads a device."""
        r = self.config.recording
        if not r.enabled:
            return
        self.recorder = Recorder(
            RecordingSettings(
                state_directory(self.config) / "recordings",
                flush_s=r.flush_s,
                max_file_mb=r.max_file_mb,
                max_file_minutes=r.max_file_minutes,
                keep_mb=r.keep_mb,
                camera_every_s=r.camera_every_s,
            ),
            config_toml=to_toml(self.config),
            clock_ns=self.time.monotonic_ns,
            epoch_ns=self.time.now_ns,
            opener=self.robot.file_opener,
        )
        services: list[Any] = [self.pose, self.gps, self.gate, self.points, self.maps]
        services += [self.mission, self.mission.sweeper] if self.mission.sweeper else [self.mission]
        for service in services:
            service.recorder = self.recorder

    def _open_stream(self) -> None:
        from services.stream import LiveStream
        from services.stream_gate import ViewerLimits

        s = self.config.stream
        try:
            self.stream = LiveStream(
                s.host,
                s.port,
                allow_remote=s.allow_remote,
                limits=ViewerLimits(
                    max_viewers=s.max_viewers,
                    max_inbound_bytes=s.max_inbound_kb * 1024,
                    stalled_after_s=s.stalled_viewer_s,
                ),
                backlog_messages=s.backlog_messages,
                timebase=self.time,
            )
        except OSError as exc:
            raise StartError(
                f"stream: cannot listen on {s.host}:{s.port}: "
                f"{exc.strerror or exc} (errno {exc.errno}); another robotd running?"
            ) from None
        self.points.stream = self.maps.stream = self.stream
        self.result.stream_port = self.stream.port
        if self.config.fleet.enabled:  # the stream's messages to the base station too
            try:
                self.fleet = open_link(self.config.fleet)
            except FleetError as exc:
                raise StartError(str(exc)) from None
            self.stream.tap = self.fleet.offer

    def _robot_moving(self) -> bool:
        """Whether the robot moves now or has moved since the previous camera frame."""
        drive = self.robot.drive
        if drive is None:
            return False
        moved, self._moves_seen = drive.moves != self._moves_seen, drive.moves
        return moved or drive.is_moving

    async def write_outputs(self) -> list[str]:
        """Write the outputs off the event loop (see :class:`robot.outputs.SessionOutputs`);
        a failure is logged and kept in ``result.output_error``, the daemon goes on."""
        if self.points.released:
            return self.result.outputs
        written = await self.outputs.write()
        self.result.path = self.outputs.path
        self.result.output_error = self.outputs.error
        if not self.outputs.error:
            self.result.outputs = written
        return written

    @property
    def loop_lag_s(self) -> float:
        """The event loop's longest stall so far, in seconds."""
        return self.loop_watch.worst_s

    # ---------------------------------------------------------------- services

    async def _follow_urg(self) -> None:
        if (urg := self.robot.urg) is not None:
            trusted, period = self.mission.heading_trusted, self.config.urg.period_s
            await self.maps.follow_urg(urg, self.urg_worker, self.pose, trusted, period)

    async def _publish(self) -> None:
        await publish_live(
            self.stream, self.pose, self.gps, self.gate, self.points, self.status,
            camera_hz=self.config.stream.camera_hz,
        )  # fmt: skip

    def status_line(self) -> str:
        """One line for ``systemctl status``."""
        elapsed_s = time.monotonic() - self._started_wall
        return status_line(self.status(), elapsed_s)

    def _stuck_workers(self, longer_than_s: float) -> list[str]:
        """The workers in one call for longer than ``longer_than_s``."""
        now = time.monotonic()
        return [w.name for w in self.workers if w.stuck_for(now) > longer_than_s]

    def making_progress(self, period_s: float) -> bool:
        """For the watchdog: the loop runs, and no bus worker is stuck in one call."""
        stuck = self._stuck_workers(2 * period_s)
        if stuck:
            log.error("watchdog withheld: worker stuck workers=%s", ",".join(stuck))
        return not stuck

    async def _supervise(self, notifier: Notifier) -> None:
        period = watchdog_period_s()
        loop = asyncio.get_running_loop()
        next_status = loop.time()
        while True:
            if period is not None and self.making_progress(period):
                notifier.watchdog()
            if loop.time() >= next_status:
                self.time.sync()  # follow the wall clock if it was corrected
                notifier.status(self.status_line())
                next_status = loop.time() + 1.0
            await asyncio.sleep(min(period or 1.0, 1.0))

    def status(self) -> dict[str, Any]:
        station, done, total = self.mission.progress
        sweep = self.mission.sweep_stats
        stuck = self._stuck_workers(STUCK_AFTER_S)
        errors = sum(self.robot.lidar.bus_errors.values()) if self.robot.lidar else 0
        gate = self.gate.gate
        return {
            "station": station,
            "steps_done": done,
            "steps_total": total,
            "points": self.points.points_ok,
            "steps_failed": self.points.steps_failed,
            "lidar": sweep.health,
            "motion_gate": gate.state.value if gate else "off",
            "pauses": len(gate.pauses) if gate else 0,
            "gps_fix": self.gps.has_fix,
            "i2c_errors": errors,
            # Per LIDAR sample taken: a bus going bad shows as a rising rate, not a count.
            "i2c_error_percent": 100.0 * errors / max(1, sweep.samples_taken),
            "blocked": self.guard.blocked.side if self.guard.blocked else "",
            "viewers": self.stream.viewers.count if self.stream is not None else 0,
            "recording": (
                "off" if not self.config.recording.enabled else (self.recorder.error or "ok")
            ),
            "stuck": stuck,
            "health": (
                "degraded" if sweep.health != "ok" or self.recorder.error or stuck else "ok"
            ),
            "worst_loop_lag_ms": round(self.loop_lag_s * 1e3, 1),
        }

    async def run(
        self,
        *,
        once: bool = True,
        stop: asyncio.Event | None = None,
        background: list[Any] | None = None,
    ) -> MissionResult:
        """Run the services and the mission; returns when the mission is done (``once``) or
        when ``stop`` is set or SIGTERM/SIGINT arrives."""
        loop = asyncio.get_running_loop()
        stop = stop or asyncio.Event()
        installed = []
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, stop.set)
                installed.append(sig)
        start_sim = loop.time()
        self.time.use(lambda: int(loop.time() * 1e9))
        if self.stream_enabled:
            self._open_stream()  # first: a port taken fails here, before anything is open
        self._start_recording()
        try:
            async with asyncio.TaskGroup() as group:
                tasks = [
                    group.create_task(self.pose.run(), name="pose"),
                    group.create_task(self.gate.run(), name="motion"),
                    group.create_task(self.guard.run(), name="obstacles"),
                    group.create_task(self.gps.run(), name="gps"),
                    group.create_task(self._follow_urg(), name="urg"),
                    group.create_task(self._publish(), name="publish"),
                ]
                if LoopWatch.needed(loop):
                    tasks.append(group.create_task(self.loop_watch.run(), name="loop-lag"))
                tasks += [group.create_task(coro, name=name) for name, coro in (background or [])]
                notifier = Notifier()
                tasks.append(group.create_task(self._supervise(notifier), name="supervise"))
                # Configuration read, devices open (or known missing), stream listening.
                notifier.ready(self.status_line())
                mission = group.create_task(self.mission.run(), name="mission")
                mission.add_done_callback(lambda _: self.mission_done.set())
                stopper = group.create_task(stop.wait(), name="stop")
                done, _ = await asyncio.wait(
                    {mission, stopper}, return_when=asyncio.FIRST_COMPLETED
                )
                if mission in done and not once and mission.exception() is None:
                    await self.write_outputs()
                    if not self.result.output_error:
                        self.points.release()
                    log.info("mission complete: idle, streaming until stopped")
                    await stopper
                for task in [*tasks, mission, stopper]:
                    task.cancel()
        except* SensorError as group_error:
            for exc in group_error.exceptions:
                log.error("service failed error=%s", exc)
            raise
        finally:
            Notifier().stopping()
            for sig in installed:
                loop.remove_signal_handler(sig)
            try:
                self.guard.stop()
                for servo in (self.robot.pan, self.robot.tilt):
                    if servo is not None:
                        with contextlib.suppress(Exception):
                            servo.release()
                self.points.flush()
                await self.write_outputs()
            finally:
                # Whatever failed above, the recording gets its footer, the stream lets its
                # viewers go, and every worker stops before the CLI closes its device.
                self.recorder.close()
                if self.fleet is not None:
                    self.fleet.close()
                if self.stream is not None:
                    self.stream.close()
                for worker in self.workers:
                    worker.close()
        gate = self.gate.gate
        self.result.pauses = list(gate.pauses) if gate else []
        self.result.anchor, self.result.anchor_source = self.gps.anchor, self.gps.anchor_source
        self.result.sim_time_s = loop.time() - start_sim
        self.result.wall_time_s = time.monotonic() - self._started_wall
        self.result.worst_loop_lag_s = self.loop_lag_s
        stats = self.mission.sweep_stats
        self.result.points = self.points.points
        self.result.points_ok, self.result.steps_failed = (
            self.points.points_ok,
            self.points.steps_failed,
        )
        stations = self.mission.done
        self.result.stations_reached, self.result.station_poses = stations.reached, stations.poses
        self.result.calibrated = stations.calibrated
        # Not dataclasses.asdict: it rebuilds a Counter from (key, value) pairs as keys.
        self.result.stats = {
            "steps_done": stats.steps_done, "steps_failed": stats.steps_failed,
            "steps_remeasured": stats.steps_remeasured, "samples_taken": stats.samples_taken,
            "failures": dict(stats.failures), "lidar_outages": list(stats.lidar_outages),
            "health": stats.health, "obstacle_stops": self.guard.stops,
        }  # fmt: skip
        return self.result
