"""The sweep: pan/tilt steps, N LIDAR samples each, filtered into world-frame points.

One step: command both servos, wait until the settle-time model
says the horn has arrived, take N samples, filter them into one range, turn it into a point
with the robot's pose at the middle of the samples, and hand it on. Steps are visited in
serpentine order, so the pan servo never flies back across its range.

Motion (Açıkel & Gökçen): the sweep waits while the motion gate is closed. The camera sees motion
only a frame or two after it starts, so a step is not final when its samples are in: it is
held until the gate has seen two still frames taken after the step's last sample (a person
entering can show as a sliver too small for the detector in the first frame). If instead
a motion pause comes whose motion began (``motion_since_s``: the last still frame before
it) before a held step's last sample, that step and every later one are dropped, and the
sweep goes back and measures them again once the scene is still. No sample taken during
motion is used, and no step is lost.

Failures: a step with no valid sample is marked failed (with the reason), counted, logged
and passed on; the sweep goes on. A step that sees nothing (the sky: "invalid signal") is a
failed step, not a fault. After ``degraded_after`` steps in a row in which the LIDAR did not
answer at all (bus errors, timeouts) it counts as gone: health goes to "degraded", the sweep probes it every second, and when it
answers again the failed run of steps is measured again.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections import Counter, deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

from drivers.errors import SensorError, SensorTimeout
from drivers.lidar_lite import LidarLiteV3, LidarReading
from drivers.servo import PanTiltServo
from services.filters import RangeFilter
from services.geometry import HeadGeometry, world_point
from services.messages import SweepPoint
from services.motion import GateState
from services.motion_gate import MotionGateService
from services.obstacles import ObstacleGuard
from services.odometry import wrap
from services.pose import PoseService
from services.recording import NullRecorder, RawRecorder
from services.workers import DeviceWorker

log = logging.getLogger("robotd.sweep")


@dataclass(frozen=True)
class SweepPattern:
    pan_from_deg: float
    pan_to_deg: float
    pan_step_deg: float
    tilt_from_deg: float
    tilt_to_deg: float
    tilt_step_deg: float
    samples: int

    def steps(self) -> list[tuple[float, float]]:
        """(pan, tilt) in serpentine order: pan sweeps alternate direction per tilt row."""
        pans = _axis(self.pan_from_deg, self.pan_to_deg, self.pan_step_deg)
        tilts = _axis(self.tilt_from_deg, self.tilt_to_deg, self.tilt_step_deg)
        out: list[tuple[float, float]] = []
        for row, tilt in enumerate(tilts):
            for pan in pans if row % 2 == 0 else reversed(pans):
                out.append((pan, tilt))
        return out


def _axis(start: float, stop: float, step: float) -> list[float]:
    count = math.floor(abs(stop - start) / step + 1e-9) + 1
    direction = 1.0 if stop >= start else -1.0
    return [round(start + direction * i * step, 6) for i in range(count)]


@dataclass
class SweepStats:
    steps_done: int = 0
    steps_failed: int = 0
    steps_remeasured: int = 0
    samples_taken: int = 0
    failures: Counter[str] = field(default_factory=Counter)
    lidar_outages: list[tuple[float, float]] = field(default_factory=list)
    health: str = "ok"


@dataclass
class _Held:
    index: int
    point: SweepPoint
    last_sample_s: float


class SweepService:
    """Runs sweeps; every final step goes to ``emit`` (points and failed steps alike)."""

    def __init__(
        self,
        lidar: LidarLiteV3 | None,
        pan: PanTiltServo | None,
        tilt: PanTiltServo | None,
        i2c: DeviceWorker,
        pose: PoseService,
        gate: MotionGateService,
        range_filter: RangeFilter,
        head: HeadGeometry,
        emit: Callable[[SweepPoint], Awaitable[None]],
        *,
        release_when_idle: bool = True,
        degraded_after: int = 5,
        probe_period_s: float = 1.0,
    ) -> None:
        self.lidar, self.pan, self.tilt, self.i2c = lidar, pan, tilt, i2c
        self.pose, self.gate = pose, gate
        self.filter = range_filter
        self.head = head
        self.emit = emit
        self.release_when_idle = release_when_idle
        self.degraded_after = degraded_after
        self.probe_period_s = probe_period_s
        self.stats = SweepStats()
        self.progress = (0, 0)  # steps done in this sweep, steps in it
        self.station = 0
        self.last_progress_s = 0.0
        self.recorder: RawRecorder = NullRecorder()
        #: Measurements made of each (station, step): a motion rewind measures a step again.
        self.attempts: Counter[tuple[int, int]] = Counter()

    def _now(self) -> float:
        return asyncio.get_running_loop().time()

    async def sweep(self, pattern: SweepPattern, station: int) -> list[SweepPoint]:
        """One full sweep from where the robot stands; returns its final steps in order."""
        if self.lidar is None or self.pan is None or self.tilt is None:
            raise SensorError("the sweep needs the LIDAR and both servos", part="sweep")
        self.station = station
        steps = pattern.steps()
        final: dict[int, SweepPoint] = {}
        held: deque[_Held] = deque()
        seen_pause = self.gate.gate.pause_serial if self.gate.gate else 0
        failed_run: list[int] = []
        i = 0
        self.progress = (0, len(steps))
        while i < len(steps) or held:
            # Commit what the camera has seen to be still after it; drop what motion spoiled.
            gate = self.gate.gate
            if gate is not None and gate.pause_serial != seen_pause:
                seen_pause = gate.pause_serial
                spoiled = [h for h in held if h.last_sample_s >= gate.motion_since_s]
                if spoiled:
                    first = spoiled[0].index
                    for h in spoiled:
                        held.remove(h)
                    self.stats.steps_remeasured += len(spoiled)
                    log.info(
                        "motion spoiled steps count=%d from_step=%d: measuring again",
                        len(spoiled),
                        first,
                    )
                    i = min(i, first)
            while held and self._seen_still_after(held[0]):
                h = held.popleft()
                final[h.index] = h.point
                await self.emit(h.point)
            if i >= len(steps):
                if held:
                    await self._wait_for_next_frame()
                continue
            await self.gate.wait_open()
            pan, tilt = steps[i]
            point, last_sample_s = await self._measure(i, pan, tilt, pattern.samples, station)
            if point.failed and _lidar_silent(point.failed):
                failed_run.append(i)
                if len(failed_run) >= self.degraded_after:
                    await self._wait_for_lidar()
                    # The LIDAR was gone, not the target: measure that run again.
                    i = failed_run[0]
                    failed_run.clear()
                    continue
            else:
                failed_run.clear()
            held.append(_Held(i, point, last_sample_s))
            self.progress = (len(final) + len(held), len(steps))
            self.last_progress_s = self._now()
            i += 1
        if self.release_when_idle:
            self.pan.release()
            self.tilt.release()
        ordered = [final[k] for k in sorted(final)]
        self.stats.steps_done += sum(p.ok for p in ordered)
        self.stats.steps_failed += sum(not p.ok for p in ordered)
        for p in ordered:
            if p.failed:
                self.stats.failures[p.failed] += 1
        return ordered

    def _seen_still_after(self, held: _Held) -> bool:
        """True when the camera has shown the scene still after the step's last sample."""
        gate = self.gate.gate
        if gate is None:
            return True
        if gate.state is GateState.UNKNOWN:
            # No camera to ask: the policy decides (pause keeps the step until it returns).
            return gate.on_unknown == "continue"
        # Two still frames after the step: one could be a sliver the detector missed.
        return gate.confirmed_still_s > held.last_sample_s

    async def _wait_for_next_frame(self) -> None:
        self.gate.changed.clear()
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(2.0):
                await self.gate.changed.wait()

    async def _measure(
        self, index: int, pan: float, tilt: float, samples: int, station: int
    ) -> tuple[SweepPoint, float]:
        assert self.lidar is not None
        assert self.pan is not None
        assert self.tilt is not None
        lidar = self.lidar
        self.attempts[(station, index)] += 1
        attempt = self.attempts[(station, index)]
        rec = self.recorder
        arrival = max(self.pan.move_to(pan), self.tilt.move_to(tilt))
        rec.record(
            "/raw/servo",
            int(self._now() * 1e9),
            {"pan_deg": pan, "tilt_deg": tilt, "arrival_s": arrival},
        )
        wait = arrival - self._now()
        if wait > 0:
            await asyncio.sleep(wait)
        readings: list[LidarReading] = []
        first_s = self._now()
        problem = ""
        for _ in range(samples):
            try:
                reading = await self.i2c.call(lidar.measure)
            except SensorError as exc:
                kind = "timeout" if isinstance(exc, SensorTimeout) else "error"
                problem = f"{kind}: {exc}"
                rec.record(
                    "/raw/lidar",
                    int(self._now() * 1e9),
                    _sample(station, index, attempt, None, problem),
                )
                break
            readings.append(reading)
            rec.record(
                "/raw/lidar", reading.stamp_ns, _sample(station, index, attempt, reading, "")
            )
        last_s = self._now()
        self.stats.samples_taken += len(readings)
        good = [r.distance_m for r in readings if r.distance_m is not None]
        mid_ns = int((first_s + last_s) / 2 * 1e9)
        pose = self.pose.pose_at(mid_ns)
        step_record = {
            "station": station,
            "step": index,
            "attempt": attempt,
            "pan_deg": pan,
            "tilt_deg": tilt,
            "samples_m": good,
            "first_ns": int(first_s * 1e9),
            "last_ns": int(last_s * 1e9),
            "mid_ns": mid_ns,
            "pose": [pose.x_m, pose.y_m, pose.yaw_rad],
        }
        if not good:
            reasons = sorted({r.reason for r in readings}) or [problem or "no reading"]
            failed = "no valid sample: " + ", ".join(reasons)
            rec.record("/sweep/step", mid_ns, {**step_record, "failed": failed, "range_m": None})
            return (
                SweepPoint(
                    mid_ns,
                    station,
                    index,
                    pan,
                    tilt,
                    (),
                    None,
                    math.nan,
                    math.nan,
                    math.nan,
                    pose.x_m,
                    pose.y_m,
                    pose.yaw_rad,
                    int(first_s * 1e9),
                    int(last_s * 1e9),
                    failed,
                    attempt,
                ),
                last_s,
            )
        distance = self.filter.estimate(good)
        rec.record("/sweep/step", mid_ns, {**step_record, "failed": "", "range_m": distance})
        world = world_point(distance, pan, tilt, self.head, pose.x_m, pose.y_m, pose.yaw_rad)
        point = SweepPoint(
            mid_ns, station, index, pan, tilt, tuple(good), distance,
            float(world[0]), float(world[1]), float(world[2]),
            pose.x_m, pose.y_m, pose.yaw_rad, int(first_s * 1e9), int(last_s * 1e9),
            attempt=attempt,
        )  # fmt: skip
        return point, last_s

    async def _wait_for_lidar(self) -> None:
        assert self.lidar is not None
        lidar = self.lidar
        start = self._now()
        self.stats.health = "degraded"
        log.error(
            "lidar gone: %d failed steps in a row; probing every %g s",
            self.degraded_after,
            self.probe_period_s,
        )
        while True:
            await asyncio.sleep(self.probe_period_s)
            try:
                await self.i2c.call(lidar.unit_id)
                reading = await self.i2c.call(lidar.measure)
            except SensorError:
                continue
            # Answering at all is enough: "invalid signal" is the sky, not a dead sensor.
            if not reading.reason.startswith("bus error"):
                break
        self.stats.lidar_outages.append((start, self._now()))
        self.stats.health = "ok"
        log.warning("lidar back after %.1f s: resuming", self._now() - start)


def _sample(
    station: int, step: int, attempt: int, reading: LidarReading | None, problem: str
) -> dict[str, object]:
    """A LIDAR sample as recorded: the reading, or the exception that replaced it."""
    if reading is None:
        return {"station": station, "step": step, "attempt": attempt, "distance_m": None,
                "strength": None, "status": None, "reason": problem}  # fmt: skip
    return {
        "station": station,
        "step": step,
        "attempt": attempt,
        "distance_m": reading.distance_m,
        "strength": reading.signal_strength,
        "status": reading.status,
        "bias_corrected": reading.bias_corrected,
        "reason": reading.reason,
    }


def _lidar_silent(failed: str) -> bool:
    """A failure that means the LIDAR did not answer (not: it saw nothing to measure)."""
    return "bus error" in failed or "timeout" in failed or "error:" in failed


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
        self, x: float, y: float, tolerance_m: float = 0.02, timeout_s: float = 120.0
    ) -> bool:
        """Turn toward the goal, then drive to it steering on the heading; False if blocked."""
        here = self.pose.latest()
        if math.hypot(x - here.x_m, y - here.y_m) <= tolerance_m:
            return True
        if not await self.turn_to(math.atan2(y - here.y_m, x - here.x_m)):
            return False
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while loop.time() < deadline:
            here = self.pose.latest()
            dx, dy = x - here.x_m, y - here.y_m
            distance = math.hypot(dx, dy)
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
