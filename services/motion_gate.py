"""The motion-gate service: camera frames at a fixed rate into :class:`MotionGate`."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable

from drivers.camera import Camera
from drivers.errors import SensorError
from services.motion import GateState, MotionGate
from services.recording import NullRecorder, RawRecorder
from services.workers import DeviceWorker

log = logging.getLogger("robotd.motion")


class MotionGateService:
    """``gate`` is None when the camera is disabled: the sweep then never pauses."""

    def __init__(
        self,
        camera: Camera | None,
        gate: MotionGate | None,
        worker: DeviceWorker,
        *,
        frames_per_s: float,
        robot_moving: Callable[[], bool] = lambda: False,
    ) -> None:
        self.camera = camera
        self.gate = gate if camera is not None else None
        self.worker = worker
        #: True while the drive moves the robot (and so the camera).
        self.robot_moving = robot_moving
        self.period_s = 1.0 / frames_per_s
        self.changed = asyncio.Event()
        self.frames = 0
        self.latest_frame: object | None = None
        self._last_state: GateState | None = None
        self.recorder: RawRecorder = NullRecorder()

    @property
    def allows_measuring(self) -> bool:
        return self.gate is None or self.gate.allows_measuring

    async def wait_open(self) -> None:
        while not self.allows_measuring:
            self.changed.clear()
            await self.changed.wait()

    async def run(self) -> None:
        if self.camera is None or self.gate is None:
            return
        loop = asyncio.get_running_loop()
        camera, gate = self.camera, self.gate
        while True:
            now = loop.time()
            try:
                frame = await self.worker.call(camera.read)
            except SensorError as exc:
                log.warning("camera read failed error=%s", exc)
                frame = None
            if self.robot_moving():
                gate.camera_moved(now)
            elif frame is None:
                gate.no_frame(now)
            else:
                self.frames += 1
                self.latest_frame = frame
                gate.frame(frame.image, now)
                self.recorder.camera(int(now * 1e9), frame.image, now)
            if gate.state is not self._last_state:
                self.recorder.record(
                    "/raw/motion",
                    int(now * 1e9),
                    {
                        "state": gate.state.name.lower(),
                        "boxes": [list(map(int, b)) for b in gate.last_boxes],
                    },
                )
                if gate.state is GateState.UNKNOWN:
                    log.warning("motion gate unknown: no camera frames policy=%s", gate.on_unknown)
                elif gate.state is GateState.PAUSED and self._last_state is GateState.OPEN:
                    log.info("motion pause: sweep paused boxes=%d", len(gate.last_boxes))
                elif gate.state is GateState.OPEN and self._last_state is GateState.PAUSED:
                    log.info("motion still: sweep resumes")
                self._last_state = gate.state
            self.changed.set()
            await asyncio.sleep(self.period_s)
