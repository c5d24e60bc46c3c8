"""The walls a robot's scans hit, below a cell: the ends of a foxglove.LaserScan's beams,
and the direction of the walls under them (the fleet's base station, for each robot's
heading in the site frame: :func:`services.mapping.merge.place`)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from services.foxglove_messages import message_class, quaternion_yaw
from services.mapping.mapper import transformed

Array = np.ndarray[Any, Any]
#: Fewer scan endpoints on walls than this: no heading from them; more than the most are
#: thinned to it.
MIN_WALL_POINTS, MOST_WALL_POINTS = 500, 20_000


def scan_endpoints(payload: bytes) -> Array:
    """Where a foxglove.LaserScan's beams ended (N, 2; float32, its frame: the robot's map
    frame, where robotd sends its URG's scans from), beams without a return left out."""
    scan = message_class("LaserScan").FromString(payload)
    ranges = np.asarray(scan.ranges, dtype=np.float64)
    if len(ranges) < 2:
        return np.zeros((0, 2), dtype=np.float32)
    angles = scan.start_angle + np.arange(len(ranges)) * (
        (scan.end_angle - scan.start_angle) / (len(ranges) - 1)
    )
    ok = np.isfinite(ranges) & (ranges > 0.0)
    yaw = quaternion_yaw(scan.pose.orientation)
    beams = np.stack((ranges[ok] * np.cos(angles[ok]), ranges[ok] * np.sin(angles[ok])), -1)
    ends = transformed(beams, (scan.pose.position.x, scan.pose.position.y, yaw))
    return ends.astype(np.float32)


def _sharpness(pts: Array, theta: float, bin_m: float) -> float:
    c, s = math.cos(theta), math.sin(theta)
    total = 0.0
    for along in (pts[:, 0] * c + pts[:, 1] * s, pts[:, 1] * c - pts[:, 0] * s):
        counts = np.bincount(np.floor((along - along.min()) / bin_m).astype(np.intp))
        total += float((counts.astype(np.float64) ** 2).sum())
    return total


def wall_direction(pts: Array) -> float | None:
    """The direction of the walls under ``pts`` (scan endpoints on walls, one robot's
    frame), rad in [-pi/4, pi/4): where the points' projections along it and across it
    are sharpest (the sum of squared counts, 1 cm bins, 0.01° steps, the peak interpolated).
    None with fewer than :data:`MIN_WALL_POINTS`.

    Below a cell: a map's 4 cm cells put a wall 0.4° off their rows into the rows, and its
    own direction is the lattice's. Scan endpoints are not quantised, and a turn of them by
    0.37° is found to 0.001°. Two robots in one building see walls of the same directions;
    the difference of theirs is their relative heading, modulo a quarter turn."""
    if len(pts) < MIN_WALL_POINTS:
        return None
    # Thinned evenly: half an hour of scans is a million points, and 20,000 say the same.
    pts = pts[:: max(1, -(-len(pts) // MOST_WALL_POINTS))].astype(np.float64)
    coarse = np.radians(np.arange(-45.0, 45.0, 0.25))
    best = float(coarse[int(np.argmax([_sharpness(pts, t, 0.04) for t in coarse]))])
    fine = best + np.radians(np.arange(-0.5, 0.50001, 0.01))
    sharp = np.array([_sharpness(pts, t, 0.01) for t in fine])
    k = int(np.argmax(sharp))
    shift = 0.0
    if 0 < k < len(sharp) - 1:
        a, b, c = sharp[k - 1], sharp[k], sharp[k + 1]
        shift = 0.5 * (a - c) / (a - 2 * b + c) if a - 2 * b + c else 0.0
    return math.remainder(float(fine[k]) + shift * math.radians(0.01), math.pi / 2)
