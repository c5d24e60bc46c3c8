"""Moving a mission's outputs with its optimised station poses (:mod:`.stations`).

A station's correction is the rigid move, in the world frame, from the pose the odometry and
compass gave the station to the pose graph's: every point swept there moves with it, and the
path between two stations with their corrections interpolated in time. Without GTSAM there
are no corrections and everything is as the odometry had it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from services.mapping.mapper import Pose, compose, relative
from services.messages import SweepPoint


def correction(odometry: Pose, optimised: Pose) -> Pose:
    """The world-frame transform T with T o odometry = optimised."""
    return compose(optimised, inverse(odometry))


def inverse(p: Pose) -> Pose:
    return relative(p, (0.0, 0.0, 0.0))


def corrected_points(
    points: Sequence[SweepPoint], corrections: dict[int, Pose]
) -> list[SweepPoint]:
    """Each point, and the pose it was taken from, moved with its station's correction."""
    if not corrections:
        return list(points)
    out = []
    for p in points:
        t = corrections.get(p.station)
        if t is None:
            out.append(p)
            continue
        x, y, _ = compose(t, (p.x_m, p.y_m, 0.0))
        px, py, pyaw = compose(t, (p.pose_x_m, p.pose_y_m, p.pose_yaw_rad))
        out.append(
            dataclasses.replace(p, x_m=x, y_m=y, pose_x_m=px, pose_y_m=py, pose_yaw_rad=pyaw)
        )
    return out


def corrected_path(
    path: Sequence[tuple[float, float, float, float]],
    station_times_s: Sequence[float],
    corrections: dict[int, Pose],
) -> list[tuple[float, float, float, float]]:
    """The path (t s, x, y, yaw) with the correction of the stations either side of each
    row, interpolated in time (before the first station: its correction; after the last:
    the last's)."""
    n = min(len(station_times_s), len(corrections))
    if n == 0:
        return list(path)
    times = np.asarray(station_times_s[:n], dtype=np.float64)
    table = np.array([corrections[i + 1] for i in range(n)], dtype=np.float64)
    table[:, 2] = np.unwrap(table[:, 2])
    rows = np.asarray(path, dtype=np.float64).reshape(-1, 4)
    if not len(rows):
        return []
    t = np.column_stack([np.interp(rows[:, 0], times, table[:, k]) for k in range(3)])
    c, s = np.cos(t[:, 2]), np.sin(t[:, 2])
    x = c * rows[:, 1] - s * rows[:, 2] + t[:, 0]
    y = s * rows[:, 1] + c * rows[:, 2] + t[:, 1]
    yaw = np.arctan2(np.sin(rows[:, 3] + t[:, 2]), np.cos(rows[:, 3] + t[:, 2]))
    return [
        (float(a), float(b), float(c_), float(d))
        for a, b, c_, d in zip(rows[:, 0], x, y, yaw, strict=True)
    ]


def corrected_stations(
    done: Sequence[tuple[float, float, float, float]], corrections: dict[int, Pose]
) -> list[Pose]:
    """The station poses (x, y, yaw, t rows, in order) moved by their corrections."""
    identity = (0.0, 0.0, 0.0)
    return [
        compose(corrections.get(i + 1, identity), (x, y, yaw))
        for i, (x, y, yaw, _) in enumerate(done)
    ]


def corrected_session(
    points: Sequence[SweepPoint],
    path: Sequence[tuple[float, float, float, float]],
    done: Sequence[tuple[float, float, float, float]],
    corrections: dict[int, Pose],
) -> tuple[list[SweepPoint], list[tuple[float, float, float, float]], list[tuple[float, float]]]:
    """What a session's files are written from (the daemon's and replay's alike): the
    points, the path and the stations' (x, y), moved by the stations' corrections; ``done``
    is the stations' (x, y, yaw, t s) in order."""
    stations = [(x, y) for x, y, _ in corrected_stations(done, corrections)]
    times_s = [t for *_, t in done]
    return (
        corrected_points(points, corrections),
        corrected_path(path, times_s, corrections),
        stations,
    )
