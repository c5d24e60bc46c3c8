"""What the daemon tells its operator: the one-line status for ``systemctl status``, and
the live stream's regular messages (pose, GPS fixes, log lines, camera, status)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

from services.gps_service import GpsService
from services.motion_gate import MotionGateService
from services.points import PointStore
from services.pose import PoseService

#: How often the live stream gets the pose and the log lines, the whole cloud (when it has
#: grown), and the status, seconds.
PUBLISH_S = 0.1
CLOUD_S = 0.5
STATUS_S = 1.0
#: The whole cloud is sent no faster than this many bytes a second: a large cloud goes out
#: less often, so what a stalled viewer's backlog holds stays a few MB (the gate drops such
#: a viewer after stalled_viewer_s).
CLOUD_BYTES_PER_S = 200_000


def status_line(s: dict[str, Any], elapsed_s: float) -> str:
    """One line from :meth:`robot.daemon.Daemon.status`; ``elapsed_s`` since the start
    gives the point rate."""
    rate = s["points"] / max(1e-9, elapsed_s)
    health = "DEGRADED: " if s["health"] != "ok" else ""
    if s["stuck"]:
        # A wedged bus first: the counters below stop moving and would read as all well.
        health += ", ".join(f"{name} bus stuck" for name in s["stuck"]) + ", "
    return (
        f"{health}station {s['station']} step {s['steps_done']}/{s['steps_total']}, {s['points']} points ({rate:.1f}/s), "
        f"{s['steps_failed']} failed, lidar {s['lidar']}, gate {s['motion_gate']}, pauses {s['pauses']}, "
        f"gps {'fix' if s['gps_fix'] else 'no fix'}, i2c errors {s['i2c_errors']} ({s['i2c_error_percent']:.1f} %), "
        f"recording {s['recording']}, viewers {s['viewers']}, loop lag max {s['worst_loop_lag_ms']:.0f} ms"
    )


async def publish_live(
    stream: Any,
    pose: PoseService,
    gps: GpsService,
    gate: MotionGateService,
    points: PointStore,
    status: Callable[[], dict[str, Any]],
    *,
    camera_hz: float,
) -> None:
    """Forever: the pose and queued log lines every 0.1 s, each new GPS fix, the mission's
    whole cloud twice a second while it grows, less often once it passes 100 kB (a 3D panel
    then shows every station's sweep, not only the latest batch), a camera frame at ``camera_hz`` (with the motion boxes), the
    status once a second.
    ``stream`` is a :class:`services.stream.LiveStream`, or None (nobody to tell)."""
    loop = asyncio.get_running_loop()
    next_camera = next_status = next_cloud = loop.time()
    fixes_published = 0
    cloud_published = 0
    while True:
        # Without a stream the task still wakes on the same schedule: a simulated run's
        # order of events (and so its outputs) does not depend on whether anyone watches.
        if stream is not None:
            now = loop.time()
            latest = pose.history.latest()
            if latest is not None:
                stream.publish_pose(latest)
            for fix in gps.fixes_since(fixes_published):
                stream.publish_fix(fix, int(now * 1e9))
            fixes_published = gps.fix_count
            stream.publish_logs()
            if now >= next_camera and gate.latest_frame is not None:
                frame: Any = gate.latest_frame
                boxes = gate.gate.last_boxes if gate.gate else ()
                stream.publish_camera(frame.image, boxes, int(now * 1e9))
                next_camera = now + 1.0 / camera_hz
            if now >= next_cloud and points.cloud_version != cloud_published:
                data = bytes(points.cloud)
                stream.publish_cloud(data, int(now * 1e9))
                cloud_published = points.cloud_version
                next_cloud = now + max(CLOUD_S, len(data) / CLOUD_BYTES_PER_S)
            if now >= next_status:
                stream.publish_status(status(), int(now * 1e9))
                next_status = now + STATUS_S
        await asyncio.sleep(PUBLISH_S)
