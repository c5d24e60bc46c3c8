"""The pose service: wheel ticks every 20 ms, the compass every 100 ms (its newest sample,
at most 20 ms old at 50 Hz; none when it has nothing new), a pose history.

The local frame: origin at the robot's start position, x east, y north. The start yaw
comes from the first good compass reading, so "east" is the compass's east (true east
when the declination is configured).
"""

from __future__ import annotations

import asyncio
import logging
import math

from drivers.compass import Compass
from drivers.encoder import WheelEncoder
from drivers.errors import SensorError
from drivers.motors import DriveBase
from services.odometry import DiffDriveOdometry, Pose, PoseEstimator, PoseHistory
from services.recording import NullRecorder, RawRecorder
from services.workers import DeviceWorker

log = logging.getLogger("robotd.pose")


class PoseService:
    def __init__(
        self,
        left: WheelEncoder | None,
        right: WheelEncoder | None,
        compass: Compass | None,
        i2c: DeviceWorker,
        *,
        metres_per_tick: float,
        track_width_m: float,
        wheel_period_s: float = 0.02,
        compass_period_s: float = 0.1,
        drive: DriveBase | None = None,
    ) -> None:
        self.left, self.right, self.compass, self.i2c = left, right, compass, i2c
        #: The motors: commanded to move is moving, whether or not a wheel has ticked yet.
        self.drive = drive
        self._moves = 0
        self.estimator = PoseEstimator(DiffDriveOdometry(metres_per_tick, track_width_m))
        self.history = PoseHistory()
        self.wheel_period_s = wheel_period_s
        self.compass_period_s = compass_period_s
        self.compass_errors = 0
        self.compass_overflows = 0
        self.ready = asyncio.Event()
        self.last_update_s = 0.0
        #: Every input of the estimator is recorded, in order, so a replay rebuilds the
        #: same pose history bit for bit (robot/replay.py).
        self.recorder: RawRecorder = NullRecorder()

    def _now_ns(self) -> int:
        return int(asyncio.get_running_loop().time() * 1e9)

    async def read_compass_once(self, *, wait: bool = True) -> None:
        """Take the compass's heading into the estimate. ``wait``: for its next sample
        (bounded by the driver); otherwise only if it has one the estimate has not had."""
        if self.compass is None:
            if self.estimator.yaw_rad is None:
                self.recorder.record("/raw/compass", self._now_ns(), {"absent": True})
                self.estimator.yaw_rad = 0.0
            return
        compass = self.compass
        try:
            field = await self.i2c.call(compass.read_field if wait else compass.poll_field)
        except SensorError as exc:
            self.compass_errors += 1
            log.warning("compass read failed error=%s", exc)
            return
        if field is None:
            return  # no new sample since the last look
        heading = compass.heading(field)
        if heading is None:
            self.compass_overflows += 1
            log.warning("compass overflow: heading skipped")
            return
        now_ns = self._now_ns()
        compass.last_field = field
        self.recorder.record(
            "/raw/compass",
            now_ns,
            {"heading_deg": heading, "field_ut": [field.x_ut, field.y_ut, field.z_ut]},
        )
        self.estimator.compass(math.radians(90.0 - heading), now_ns)

    def reset_yaw(self) -> None:
        """Forget the heading: the next compass reading is taken as the truth."""
        self.recorder.record("/raw/compass", self._now_ns(), {"reset": True})
        self.estimator.yaw_rad = None

    def update_wheels(self) -> Pose:
        now_ns = self._now_ns()
        spinning = False
        if self.left is not None and self.right is not None:
            left, right = self.left.ticks, self.right.ticks
            driving = False
            if self.drive is not None:  # a command since the last update counts too
                driving = self.drive.is_moving or self.drive.moves != self._moves
                self._moves = self.drive.moves
                spinning = self.drive.left_speed * self.drive.right_speed < 0
            self.recorder.record(
                "/raw/wheels", now_ns, {"left": left, "right": right, "driving": driving}
            )
            self.estimator.wheels(left, right, driving=driving)
        else:
            self.recorder.record("/raw/wheels", now_ns, {})
        pose = self.estimator.pose(now_ns, spinning=spinning)
        self.history.append(pose)
        self.last_update_s = asyncio.get_running_loop().time()
        return pose

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        next_compass = loop.time()
        while True:
            if loop.time() >= next_compass:
                await self.read_compass_once(wait=False)
                next_compass += self.compass_period_s
            if self.estimator.yaw_rad is not None:
                self.update_wheels()
                self.ready.set()
            await asyncio.sleep(self.wheel_period_s)

    def pose_at(self, stamp_ns: int) -> Pose:
        return self.history.at(stamp_ns)

    def latest(self) -> Pose:
        pose = self.history.latest()
        return pose if pose is not None else Pose(0, 0.0, 0.0, self.estimator.yaw_rad or 0.0)
