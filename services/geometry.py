"""From a range and two servo angles to a point in the world (Açıkel & Gökçen Eq. 5-10).

Frames (all right-handed, metres, z up):

* **sensor** (Açıkel & Gökçen Fig. 3): origin at the head, Eq. 5-8:
  ``x = d cos φ cos θ, y = d cos φ sin θ, z = d sin φ`` with θ the azimuth (pan, positive to
  the left) and φ the elevation (tilt, positive up).
* **robot**: origin on the floor under the robot's turning centre, x forward, y left.
  The real head is not a point: the pan axis stands at ``pan_axis_m`` in the robot frame,
  the tilt axis sits ``tilt_axis_m`` (forward, up) from it in the panned frame, and the
  LIDAR's optical centre ``lidar_m`` (forward, up) from the tilt axis in the tilted frame.
  With all offsets zero this reduces to Eq. 5-8.
* **world** (local): the robot's start position, x east, y north (a local tangent plane,
  see :mod:`services.geo`). Eq. 9 (translation) and Eq. 10 (rotation about z by the yaw ψ,
  counter-clockwise from east) take robot-frame points there.

Everything is vectorised over arrays of steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

Array = np.ndarray[Any, np.dtype[np.float64]]


@dataclass(frozen=True)
class HeadGeometry:
    """Where the LIDAR sits on the pan/tilt head (metres)."""

    pan_axis_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tilt_axis_m: tuple[float, float] = (0.0, 0.0)
    lidar_m: tuple[float, float] = (0.0, 0.0)


def spherical_to_cartesian(range_m: Any, pan_deg: Any, tilt_deg: Any) -> Array:
    """Açıkel & Gökçen Eq. 5-8: (N,) ranges and angles to (N, 3) points in the sensor frame."""
    d = np.asarray(range_m, dtype=np.float64)
    theta = np.radians(np.asarray(pan_deg, dtype=np.float64))
    phi = np.radians(np.asarray(tilt_deg, dtype=np.float64))
    return np.stack(
        [d * np.cos(phi) * np.cos(theta), d * np.cos(phi) * np.sin(theta), d * np.sin(phi)], axis=-1
    )


def cartesian_to_spherical(points: Any) -> tuple[Array, Array, Array]:
    """Inverse of :func:`spherical_to_cartesian`: (range, pan_deg, tilt_deg)."""
    p = np.asarray(points, dtype=np.float64)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    d = np.sqrt(x * x + y * y + z * z)
    return d, np.degrees(np.arctan2(y, x)), np.degrees(np.arctan2(z, np.hypot(x, y)))


def robot_frame_points(
    range_m: Any, pan_deg: Any, tilt_deg: Any, head: HeadGeometry = HeadGeometry()
) -> Array:
    """(N,) measurements to (N, 3) points in the robot frame, mounting offsets included."""
    d = np.asarray(range_m, dtype=np.float64)
    theta = np.radians(np.asarray(pan_deg, dtype=np.float64))
    phi = np.radians(np.asarray(tilt_deg, dtype=np.float64))
    lidar_forward, lidar_up = head.lidar_m
    tilt_forward, tilt_up = head.tilt_axis_m
    # In the tilted frame the beam leaves along +x from the optical centre.
    reach = lidar_forward + d
    cos_phi, sin_phi = np.cos(phi), np.sin(phi)
    # Tilt about the panned frame's y axis (elevation up), then shift by the tilt axis.
    forward = tilt_forward + reach * cos_phi - lidar_up * sin_phi
    up = tilt_up + reach * sin_phi + lidar_up * cos_phi
    # Pan about z.
    px, py, pz = head.pan_axis_m
    return np.stack([px + forward * np.cos(theta), py + forward * np.sin(theta), pz + up], axis=-1)


def world_point(
    range_m: float,
    pan_deg: float,
    tilt_deg: float,
    head: HeadGeometry,
    x_m: float,
    y_m: float,
    yaw_rad: float,
) -> tuple[float, float, float]:
    """One step's point in the world frame: :func:`robot_frame_points` then
    :func:`robot_to_world` for a single measurement, without numpy's per-call overhead
    (the sweep makes one point per step; the test suite checks both give the same)."""
    theta, phi = math.radians(pan_deg), math.radians(tilt_deg)
    lidar_forward, lidar_up = head.lidar_m
    tilt_forward, tilt_up = head.tilt_axis_m
    reach = lidar_forward + range_m
    cos_phi, sin_phi = math.cos(phi), math.sin(phi)
    forward = tilt_forward + reach * cos_phi - lidar_up * sin_phi
    up = tilt_up + reach * sin_phi + lidar_up * cos_phi
    px, py, pz = head.pan_axis_m
    rx, ry, rz = px + forward * math.cos(theta), py + forward * math.sin(theta), pz + up
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return c * rx - s * ry + x_m, s * rx + c * ry + y_m, rz


def robot_to_world(points: Any, x_m: Any, y_m: Any, yaw_rad: Any, z_m: Any = 0.0) -> Array:
    """Açıkel & Gökçen Eq. 9-10: rotate by the yaw about z, then translate.

    ``points`` is (N, 3); the pose arguments are scalars or (N,) arrays (each point with the
    pose at the time its samples were taken).
    """
    p = np.asarray(points, dtype=np.float64)
    yaw = np.asarray(yaw_rad, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    wx = c * p[..., 0] - s * p[..., 1] + np.asarray(x_m, dtype=np.float64)
    wy = s * p[..., 0] + c * p[..., 1] + np.asarray(y_m, dtype=np.float64)
    wz = p[..., 2] + np.asarray(z_m, dtype=np.float64)
    return np.stack([wx, wy, wz], axis=-1)


def world_to_robot(points: Any, x_m: float, y_m: float, yaw_rad: float, z_m: float = 0.0) -> Array:
    """Inverse of :func:`robot_to_world` for one pose."""
    p = np.asarray(points, dtype=np.float64)
    dx, dy = p[..., 0] - x_m, p[..., 1] - y_m
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.stack([c * dx + s * dy, -s * dx + c * dy, p[..., 2] - z_m], axis=-1)


def heading_to_yaw_rad(heading_deg: Any) -> Any:
    """Compass heading (clockwise from north) to yaw (counter-clockwise from east), radians."""
    return np.radians(90.0 - np.asarray(heading_deg, dtype=np.float64))


def yaw_to_heading_deg(yaw_rad: Any) -> Any:
    return (90.0 - np.degrees(np.asarray(yaw_rad, dtype=np.float64))) % 360.0
