"""The live stream: a Foxglove WebSocket server (foxglove-sdk) with robotd's channels.

The Foxglove app and the open-source Lichtblick viewer both speak this protocol
(subprotocol ``foxglove.sdk.v1``, the same wire format as ``foxglove.websocket.v1``).
Channels:

==========================  ======================  =========================================
topic                       schema                  what
==========================  ======================  =========================================
``/robotd/points``          foxglove.PointCloud     new points, frame ``world``, stamped by the oldest
``/robotd/pose``            foxglove.PoseInFrame    the robot's pose
``/tf``                     foxglove.FrameTransforms  world -> base_link
``/robotd/gps``             foxglove.LocationFix    each GPS fix
``/robotd/camera``          foxglove.CompressedImage  JPEG with motion boxes, throttled
``/robotd/status``          JSON                    sweep progress, health, pauses
``/robotd/log``             foxglove.Log            robotd's log lines
``/robotd/cloud``           foxglove.PointCloud     the whole cloud, after each station
``/robotd/map``             foxglove.Grid           the 2D occupancy map (0-100, 255 unknown)
``/robotd/map_pose``        foxglove.PoseInFrame    the robot's pose on that map
``/robotd/map_path``        foxglove.PosesInFrame   the map's path (the pose graph's, optimised)
``/robotd/scan``            foxglove.LaserScan      each URG scan the map takes in, at its map pose
==========================  ======================  =========================================

The SDK copies each message into a bounded per-viewer outbox (``[stream] backlog_messages``)
and drops the oldest when a viewer falls behind, so a slow or stalled viewer never slows the
sweep. Viewers reach the SDK through :mod:`services.stream_gate`, which caps their number,
the size and rate of what they send, and drops a viewer that has stopped reading. The
stream binds 127.0.0.1 unless ``[stream] allow_remote`` says otherwise; reach it over ssh
with ``ssh -L 8765:localhost:8765 pi@robot``.

robotd's own log lines (loggers ``robotd.*``) go out on ``/robotd/log``: a logging handler
queues them (bounded) and the publish task sends them from the event loop. Nothing is sent
from inside a logging call: the SDK logs through Python's logging while it holds its own
locks ("outbox full"), and a handler that published that line back into the SDK deadlocked
the daemon with the GIL held.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import cv2
import foxglove
import numpy as np
from foxglove.channels import (
    CompressedImageChannel,
    FrameTransformsChannel,
    GridChannel,
    LaserScanChannel,
    LocationFixChannel,
    LogChannel,
    PointCloudChannel,
    PoseInFrameChannel,
    PosesInFrameChannel,
)
from foxglove.messages import (
    CompressedImage,
    FrameTransform,
    FrameTransforms,
    LaserScan,
    LocationFix,
    Log,
    LogLevel,
    Pose,
    PoseInFrame,
    PosesInFrame,
    Vector3,
)
from foxglove.websocket import Client, ServerListener

from drivers.gps import GpsFix
from services.foxglove_messages import occupancy_grid, packed_cloud
from services.foxglove_messages import planar_pose as _planar_pose
from services.foxglove_messages import timestamp as _stamp
from services.foxglove_messages import yaw_rotation as _yaw_quaternion
from services.odometry import Pose as RobotPose
from services.schemas import STATUS_SCHEMA
from services.stream_gate import StreamGate, ViewerLimits
from services.timebase import TimeBase

log = logging.getLogger("robotd.stream")

LOOPBACK = ("127.0.0.1", "localhost", "::1")
#: Log lines waiting for the publish task; past this the oldest are dropped (and counted).
LOG_QUEUE_LINES = 1000
#: How long close() waits for the SDK's server to stop before leaving it to process exit.
STOP_TIMEOUT_S = 2.0


class _Viewers(ServerListener):
    """Counts the viewers subscribed to at least one channel (for the status line)."""

    def __init__(self) -> None:
        self.subscriptions: dict[int, int] = {}

    def on_subscribe(self, client: Client, channel: Any) -> None:
        self.subscriptions[client.id] = self.subscriptions.get(client.id, 0) + 1

    def on_unsubscribe(self, client: Client, channel: Any) -> None:
        left = self.subscriptions.get(client.id, 0) - 1
        if left > 0:
            self.subscriptions[client.id] = left
        else:
            self.subscriptions.pop(client.id, None)

    @property
    def count(self) -> int:
        return len(self.subscriptions)


class LiveStream:
    """The server and its channels. ``port`` is the bound port (0 in tests picks a free one)."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8765,
        *,
        allow_remote: bool = False,
        name: str = "robotd",
        limits: ViewerLimits | None = None,
        backlog_messages: int = 256,
        timebase: TimeBase | None = None,
    ) -> None:
        if host not in LOOPBACK:
            if not allow_remote:
                raise ValueError(
                    f"stream host {host!r} is not loopback; set [stream] allow_remote = true to expose it"
                )
            log.warning(
                "stream exposed beyond this machine host=%s port=%d: anyone who can reach it sees the robot",
                host,
                port,
            )
        #: Every message is stamped in Unix epoch time; the publish calls take monotonic ns.
        self.time = timebase or TimeBase(time.monotonic_ns)
        self.context = foxglove.Context()
        self.viewers = _Viewers()
        # The SDK listens on loopback only, on a port of its own; viewers come through the gate.
        self.server = foxglove.start_server(
            name=name,
            host="127.0.0.1",
            port=0,
            context=self.context,
            server_listener=self.viewers,
            message_backlog_size=backlog_messages,
        )
        try:
            self.gate = StreamGate(host, port, self.server.port, limits)
        except BaseException:
            self._stop_server()
            raise
        self.host = host
        self.port = self.gate.port
        ctx = self.context
        self.points = PointCloudChannel("/robotd/points", context=ctx)
        self.cloud = PointCloudChannel("/robotd/cloud", context=ctx)
        self.pose = PoseInFrameChannel("/robotd/pose", context=ctx)
        self.tf = FrameTransformsChannel("/tf", context=ctx)
        self.gps = LocationFixChannel("/robotd/gps", context=ctx)
        self.camera = CompressedImageChannel("/robotd/camera", context=ctx)
        self.logs = LogChannel("/robotd/log", context=ctx)
        self.map = GridChannel("/robotd/map", context=ctx)
        self.map_pose = PoseInFrameChannel("/robotd/map_pose", context=ctx)
        self.map_path = PosesInFrameChannel("/robotd/map_path", context=ctx)
        self.scan = LaserScanChannel("/robotd/scan", context=ctx)
        self.status = foxglove.Channel("/robotd/status", schema=STATUS_SCHEMA, context=ctx)
        self.handler = _LogQueue()
        logging.getLogger().addHandler(self.handler)
        #: Also handed every message (topic, schema name, encoded bytes, epoch ns): the
        #: fleet link (:mod:`services.fleet`) sends the same bytes to a base station.
        self.tap: Callable[[str, str, bytes, int], None] | None = None
        log.info("stream listening host=%s port=%d", host, self.port)

    def _send(self, channel: Any, message: Any, log_time: int) -> None:
        """``message`` on ``channel`` to the viewers, and to the tap if there is one."""
        channel.log(message, log_time=log_time)
        if self.tap is not None:
            # The status is a JSON channel's dict; every other message is a foxglove one.
            data = json.dumps(message).encode() if isinstance(message, dict) else message.encode()
            self.tap(channel.topic(), channel.schema_name(), data, log_time)

    def publish_points(self, data: bytes, stamp_ns: int) -> None:
        """New points (packed as :data:`services.points.CLOUD_POINT`), stamped with the
        oldest one's time."""
        if not data:
            return
        epoch = self.time.epoch_ns(stamp_ns)
        self._send(self.points, packed_cloud(data, epoch), log_time=epoch)

    def publish_cloud(self, data: bytes, stamp_ns: int) -> None:
        """Every point of the mission so far (packed), for a 3D panel to show whole."""
        epoch = self.time.epoch_ns(stamp_ns)
        self._send(self.cloud, packed_cloud(data, epoch), log_time=epoch)

    def publish_pose(self, pose: RobotPose) -> None:
        epoch = self.time.epoch_ns(pose.stamp_ns)
        stamp = _stamp(epoch)
        orientation = _yaw_quaternion(pose.yaw_rad)
        position = Vector3(x=pose.x_m, y=pose.y_m, z=0.0)
        self._send(
            self.pose,
            PoseInFrame(
                timestamp=stamp,
                frame_id="world",
                pose=Pose(position=position, orientation=orientation),
            ),
            log_time=epoch,
        )
        transform = FrameTransform(
            timestamp=stamp,
            parent_frame_id="world",
            child_frame_id="base_link",
            translation=position,
            rotation=orientation,
        )
        self._send(self.tf, FrameTransforms(transforms=[transform]), log_time=epoch)

    def publish_map(
        self,
        occupancy: Any,
        origin: tuple[float, float],
        resolution_m: float,
        pose: tuple[float, float, float],
        stamp_ns: int,
    ) -> None:
        """The occupancy map as foxglove.Grid (uint8 0-100, 255 unknown; row 0 south) and the
        scan-matched pose on ``/robotd/map_pose``."""
        stamp_ns = self.time.epoch_ns(stamp_ns)
        stamp = _stamp(stamp_ns)
        grid = occupancy_grid(occupancy, origin, resolution_m, stamp_ns)
        self._send(self.map, grid, log_time=stamp_ns)
        self._send(
            self.map_pose,
            PoseInFrame(timestamp=stamp, frame_id="world", pose=_planar_pose(*pose)),
            log_time=stamp_ns,
        )

    def publish_map_path(self, poses: Sequence[tuple[float, float, float]], stamp_ns: int) -> None:
        """The map's path (x, y, yaw per scan, oldest first; with the pose graph, as optimised
        now: a loop closure moves the old part too) as foxglove.PosesInFrame."""
        stamp_ns = self.time.epoch_ns(stamp_ns)
        self._send(
            self.map_path,
            PosesInFrame(
                timestamp=_stamp(stamp_ns),
                frame_id="world",
                poses=[_planar_pose(*p) for p in poses],
            ),
            log_time=stamp_ns,
        )

    def publish_scan(
        self,
        ranges_m: Sequence[float],
        first_rad: float,
        last_rad: float,
        sensor: tuple[float, float, float],
        stamp_ns: int,
    ) -> None:
        """A URG scan as foxglove.LaserScan in frame ``world``: ``ranges_m`` (NaN where a
        beam had no return) at equal steps from ``first_rad`` to ``last_rad``, from the
        URG at ``sensor`` (x, y metres, yaw rad: where the map placed it when the scan was
        taken), stamped at ``stamp_ns`` (monotonic, the scan's time)."""
        stamp_ns = self.time.epoch_ns(stamp_ns)
        self._send(
            self.scan,
            LaserScan(
                timestamp=_stamp(stamp_ns),
                frame_id="world",
                pose=_planar_pose(*sensor),
                start_angle=first_rad,
                end_angle=last_rad,
                ranges=list(ranges_m),
            ),
            log_time=stamp_ns,
        )

    def publish_fix(self, fix: GpsFix, stamp_ns: int) -> None:
        stamp_ns = self.time.epoch_ns(stamp_ns)
        self._send(
            self.gps,
            LocationFix(
                timestamp=_stamp(stamp_ns),
                frame_id="gps",
                latitude=fix.latitude_deg,
                longitude=fix.longitude_deg,
                altitude=fix.altitude_m or 0.0,
            ),
            log_time=stamp_ns,
        )

    def publish_camera(
        self, image: np.ndarray[Any, Any], boxes: Sequence[tuple[int, int, int, int]], stamp_ns: int
    ) -> None:
        frame = image.copy()
        for x, y, w, h in boxes:
            cv2.rectangle(frame, (x, y), (x + w, y + h), (0, 0, 255), 2)
        ok, jpeg = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 70])
        stamp_ns = self.time.epoch_ns(stamp_ns)
        if ok:
            self._send(
                self.camera,
                CompressedImage(
                    timestamp=_stamp(stamp_ns),
                    frame_id="camera",
                    data=jpeg.tobytes(),
                    format="jpeg",
                ),
                log_time=stamp_ns,
            )

    def publish_status(self, status: dict[str, Any], stamp_ns: int) -> None:
        self._send(self.status, status, log_time=self.time.epoch_ns(stamp_ns))

    def publish_logs(self) -> None:
        """Send the queued log lines (call from the event loop)."""
        pending = self.handler.pending
        while pending:
            record = pending.popleft()  # the loop is the only consumer: never empty here
            # When it is sent (at most 0.1 s after the line): the simulator's log lines
            # then sit on its fixed epoch with everything else.
            ns = self.time.now_ns()
            self._send(
                self.logs,
                Log(
                    timestamp=_stamp(ns),
                    level=_LogQueue.LEVELS.get(record.levelno, LogLevel.Info),
                    message=record.getMessage(),
                    name=record.name,
                    file=record.pathname,
                    line=record.lineno,
                ),
                log_time=ns,
            )

    def close(self) -> None:
        """Cut every viewer and stop the server; returns within a few seconds whatever the
        viewers do."""
        logging.getLogger().removeHandler(self.handler)
        self.gate.close()
        self._stop_server()

    def _stop_server(self) -> None:
        # With every viewer cut at the gate the SDK has nothing to wait for; should it wait
        # anyway, the daemon does not: the thread is left to the process's exit.
        stopper = threading.Thread(target=self.server.stop, name="robotd-stream-stop", daemon=True)
        stopper.start()
        stopper.join(STOP_TIMEOUT_S)
        if stopper.is_alive():
            log.error("stream server did not stop within %g s: left to exit", STOP_TIMEOUT_S)


class _LogQueue(logging.Handler):
    """Keeps robotd's own INFO-or-worse records for :meth:`LiveStream.publish_logs`.

    Never calls the SDK (see the module's docstring); third-party records (the SDK's own
    among them) stay out of the stream, so the stream cannot feed on its own complaints.
    """

    LEVELS: ClassVar[dict[int, LogLevel]] = {
        logging.DEBUG: LogLevel.Debug,
        logging.INFO: LogLevel.Info,
        logging.WARNING: LogLevel.Warning,
        logging.ERROR: LogLevel.Error,
        logging.CRITICAL: LogLevel.Fatal,
    }

    def __init__(self, capacity: int = LOG_QUEUE_LINES) -> None:
        super().__init__(logging.INFO)
        self.pending: deque[logging.LogRecord] = deque(maxlen=capacity)

    def emit(self, record: logging.LogRecord) -> None:
        if record.name == "robotd" or record.name.startswith("robotd."):
            self.pending.append(record)  # deque.append is atomic; maxlen drops the oldest
