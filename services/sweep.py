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
from services.messages import FailureKind, StepFailure, SweepPoint
from services.motion import GateState
from services.motion_gate import MotionGateService
from services.odometry import Pose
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
        lidar: LidarLiteV3,
        pan: PanTiltServo,
        tilt: PanTiltServo,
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
            if point.failure is not None and point.failure.lidar_silent:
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
        problem = ""  # the exception that ended the samples, if one did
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
        failure: StepFailure | None = None
        distance: float | None = None
        if not good:
            reasons = sorted({r.reason for r in readings}) or [problem or "no reading"]
            # Silent: the LIDAR raised, or a transfer's retries ran out. Anything else (the
            # sky, a dark target) is the scene's doing, not the sensor's.
            silent = bool(problem) or not all(r.answered for r in readings)
            failure = StepFailure(
                FailureKind.LIDAR_SILENT if silent else FailureKind.NOTHING_SEEN,
                "no valid sample: " + ", ".join(reasons),
            )
            rec.record(
                "/sweep/step",
                mid_ns,
                {**step_record, "failed": failure.text, "lidar_silent": silent, "range_m": None},
            )
        else:
            distance = self.filter.estimate(good)
            rec.record("/sweep/step", mid_ns, {**step_record, "failed": "", "range_m": distance})
        point = step_point(
            station=station,
            step=index,
            attempt=attempt,
            pan_deg=pan,
            tilt_deg=tilt,
            times_ns=(int(first_s * 1e9), mid_ns, int(last_s * 1e9)),
            pose=pose,
            head=self.head,
            samples_m=tuple(good),
            range_m=distance,
            failure=failure,
        )
        return point, last_s

    async def _wait_for_lidar(self) -> None:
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
            if reading.answered:
                break
        self.stats.lidar_outages.append((start, self._now()))
        self.stats.health = "ok"
        log.warning("lidar back after %.1f s: resuming", self._now() - start)


def step_point(
    *,
    station: int,
    step: int,
    attempt: int,
    pan_deg: float,
    tilt_deg: float,
    times_ns: tuple[int, int, int],
    pose: Pose,
    head: HeadGeometry,
    samples_m: tuple[float, ...],
    range_m: float | None,
    failure: StepFailure | None = None,
) -> SweepPoint:
    """A step as the sweep hands it on (and replay rebuilds it): its point in the world
    frame from the filtered range, the head's geometry and the robot's pose at the middle of
    the samples; or, without a range, the failed step. ``times_ns``: first sample, middle,
    last sample."""
    first_ns, mid_ns, last_ns = times_ns
    if range_m is None:
        x = y = z = math.nan
        failure = failure or StepFailure(FailureKind.NOTHING_SEEN, "no sample")
    else:
        x, y, z = (float(v) for v in world_point(
            range_m, pan_deg, tilt_deg, head, pose.x_m, pose.y_m, pose.yaw_rad
        ))  # fmt: skip
        failure = None
    return SweepPoint(
        stamp_ns=mid_ns,
        station=station,
        step=step,
        pan_deg=pan_deg,
        tilt_deg=tilt_deg,
        samples_m=samples_m,
        range_m=range_m,
        x_m=x,
        y_m=y,
        z_m=z,
        pose_x_m=pose.x_m,
        pose_y_m=pose.y_m,
        pose_yaw_rad=pose.yaw_rad,
        first_sample_ns=first_ns,
        last_sample_ns=last_ns,
        failure=failure,
        attempt=attempt,
    )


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
