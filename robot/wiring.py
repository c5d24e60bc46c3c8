"""The services' settings from the configuration: one place for what the daemon and
replay build alike, so a recording replays with exactly the daemon's filter and geometry."""

from __future__ import annotations

from robot.config import Config
from services.filters import RangeFilter, make_filter
from services.geometry import HeadGeometry
from services.motion import MotionDetector, MotionGate


def range_filter(config: Config) -> RangeFilter:
    """The configured filter of a step's samples (live and in replay alike)."""
    sw = config.sweep
    return make_filter(sw.filter, window=sw.samples, alpha=sw.ema_alpha)


def motion_gate(config: Config) -> MotionGate | None:
    m = config.motion
    if not m.enabled:
        return None
    return MotionGate(
        MotionDetector(threshold=m.threshold, min_area_px=m.min_area_px),
        pause_after_frames=m.pause_after_frames,
        resume_after_s=m.resume_after_s,
        on_unknown=m.on_camera_failure,
    )


def head_geometry(config: Config) -> HeadGeometry:
    h = config.head
    return HeadGeometry(
        (h.pan_axis_x_m, h.pan_axis_y_m, h.pan_axis_z_m),
        (h.tilt_axis_forward_m, h.tilt_axis_up_m),
        (h.lidar_forward_m, h.lidar_up_m),
    )
