"""Readers for recorded 2D lidar logs: BreezySLAM ``.dat`` and CARMEN ``.log`` / ``.log.gz``.

Both yield :class:`LoggedScan`: the scan, the odometry increment since the previous scan
(base frame, metres and radians) and, where the log has one, a reference pose.

BreezySLAM ``.dat`` (Paris Mines Tech URG-04LX logs, ``examples/mines.py``): one scan per
line, 707 integer tokens: 0 timestamp (us); 2, 3 cumulative left and right wheel ticks (2000
ticks per half turn, wheel radius 77 mm, half axle 165 mm); 24-705 the 682 ranges in mm,
beam k at -120 + k * 240/681 degrees counter-clockwise; 0 is no return. The laser sits
145 mm ahead of the wheel axis.

CARMEN: ``FLASER n r_0 .. r_{n-1} x y theta odom_x odom_y odom_theta ts host ts`` (beam i
at -90 + i * 180/n degrees, metres) and ``ODOM x y theta tv rv accel ts host ts``. The
FLASER pose is the corrected (reference) pose; the odometry of a scan is the ODOM line just
before it in the file (timestamps are not monotonic in the Intel log). ``PARAM
robot_frontlaser_offset`` places the laser on the robot (:func:`detect`).
"""

from __future__ import annotations

import dataclasses
import gzip
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.mapping.mapper import Pose, Scan, compose, relative

Array = np.ndarray[Any, Any]

#: The BreezySLAM rover (``examples/mines.py``: Rover and MinesLaser).
BREEZY_WHEEL_RADIUS_M = 0.077
BREEZY_HALF_AXLE_M = 0.165
BREEZY_TICKS_PER_HALF_TURN = 2000
BREEZY_LASER_OFFSET_M = 0.145
BREEZY_BEAMS = 682
_BREEZY_TOKENS = 707
_BREEZY_ANGLES = np.radians(-120.0 + np.arange(BREEZY_BEAMS) * 240.0 / (BREEZY_BEAMS - 1))


class LogFormatError(ValueError):
    """A line of a log is not what its format says; the message names file and line."""


@dataclass(frozen=True)
class LoggedScan:
    scan: Scan
    #: Odometry increment since the previous scan in the previous base frame (None: first).
    odometry: Pose | None
    #: Reference (corrected) pose of the scan, when the log carries one.
    reference: Pose | None = None
    #: CARMEN's host field and logger stamp (s), when the log carries them: they tell a
    #: merged log's sources apart (tests/data/README.md, Intel's "keyframe" scans).
    host: str = ""
    logger_s: float | None = None


@dataclass(frozen=True)
class LogInfo:
    kind: str  # "breezyslam" or "carmen"
    sensor_offset: tuple[float, float]


def detect(path: Path) -> LogInfo:
    """Which format ``path`` is, from its name, and where its lidar sits on the robot;
    raises LogFormatError."""
    if _kind(path) == "carmen":
        return LogInfo("carmen", (_carmen_laser_offset(path), 0.0))
    return LogInfo("breezyslam", (BREEZY_LASER_OFFSET_M, 0.0))


def _kind(path: Path) -> str:
    """The format of ``path``, "carmen" or "breezyslam", from its name; raises LogFormatError."""
    name = path.name
    if name.endswith((".log", ".log.gz", ".clf", ".clf.gz")):
        return "carmen"
    if name.endswith(".dat"):
        return "breezyslam"
    raise LogFormatError(f"{path}: unknown log format (expected .dat, .log or .log.gz)")


def read_log(path: Path) -> Iterator[LoggedScan]:
    """Scans of a BreezySLAM or CARMEN log, in file order."""
    kind = _kind(path)  # the name alone: the lidar's place is detect()'s, read once
    if path.exists() and not path.is_file():  # a FIFO would block, a directory cannot be read
        raise LogFormatError(f"{path}: not a regular file")
    if kind == "carmen":
        return read_carmen(path)
    return read_breezyslam(path)


def read_breezyslam(path: Path) -> Iterator[LoggedScan]:
    """Scans of a BreezySLAM ``.dat`` log with wheel odometry increments."""
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such log")
    # BreezySLAM's WheeledVehicle takes dxy = r (dL + dR) and dtheta = r / half_axle
    # (dR - dL) with 180 degrees per 2000 ticks: the usual mean-of-wheels formulas with a
    # full wheel turn per 2000 ticks. That reading gives exp2's path of 44.5 m and +79 deg.
    rad_per_tick = 2.0 * math.pi / BREEZY_TICKS_PER_HALF_TURN
    previous: tuple[int, int] | None = None
    with path.open("r", encoding="ascii", errors="replace") as lines:
        for number, line in enumerate(lines, 1):
            tokens = line.split()
            if not tokens:
                continue
            if len(tokens) != _BREEZY_TOKENS:
                raise LogFormatError(
                    f"{path}:{number}: expected {_BREEZY_TOKENS} tokens, got {len(tokens)}"
                )
            try:
                values = np.array(tokens, dtype=np.float64)
            except ValueError as error:
                raise LogFormatError(f"{path}:{number}: not a number: {error}") from None
            ticks = (int(values[2]), int(values[3]))
            odometry: Pose | None = None
            if previous is not None:
                left = (ticks[0] - previous[0]) * rad_per_tick * BREEZY_WHEEL_RADIUS_M
                right = (ticks[1] - previous[1]) * rad_per_tick * BREEZY_WHEEL_RADIUS_M
                forward = (left + right) / 2.0
                turn = (right - left) / (2.0 * BREEZY_HALF_AXLE_M)
                # Arc: the chord points along the mean heading.
                odometry = (forward * math.cos(turn / 2), forward * math.sin(turn / 2), turn)
            previous = ticks
            ranges = values[24 : 24 + BREEZY_BEAMS] / 1000.0
            scan = Scan(ranges, _BREEZY_ANGLES, values[0] / 1e6, 0.02, 5.6)
            yield LoggedScan(scan, odometry)


#: Lines read for a CARMEN log's parameters: they come before its first scan.
_PARAM_LINES = 10_000
#: The largest lidar offset believed (metres): a robot is not metres long.
_MAX_LASER_OFFSET_M = 2.0


def _carmen_laser_offset(path: Path) -> float:
    """How far the front laser sits ahead of the robot's centre (metres), from the log's
    ``PARAM robot_frontlaser_offset`` (CARMEN's robot module); 0 if the log has none.

    A FLASER scan is taken at the laser, its odometry is the robot's centre's, and the
    benchmark's relations are the centre's: fr079's laser sits 4 cm behind its centre, and
    mapping it as if at the centre cost 0.009 m of its mean error (docs/mapping.md)."""
    if not path.is_file():
        return 0.0  # the reader names what is wrong with it
    for number, tokens in _carmen_lines(path):
        if tokens[0] in ("FLASER", "ROBOTLASER1") or number > _PARAM_LINES:
            break
        if tokens[0] == "PARAM" and len(tokens) > 2 and tokens[1] == "robot_frontlaser_offset":
            try:
                offset = float(tokens[2])
            except ValueError:
                offset = math.nan
            if not abs(offset) <= _MAX_LASER_OFFSET_M:
                raise LogFormatError(
                    f"{path}:{number}: robot_frontlaser_offset: expected metres within "
                    f"+-{_MAX_LASER_OFFSET_M:g}, got {tokens[2]!r}"
                )
            return offset
    return 0.0


def _carmen_lines(path: Path) -> Iterator[tuple[int, list[str]]]:
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such log")
    opener = gzip.open if path.name.endswith(".gz") else open
    with opener(path, "rt", encoding="ascii", errors="replace") as lines:
        for number, line in enumerate(lines, 1):
            if line.startswith("#"):
                continue
            tokens = line.split()
            if tokens:
                yield number, tokens


def read_carmen(path: Path, *, max_range_m: float = 40.0) -> Iterator[LoggedScan]:
    """FLASER scans of a CARMEN log; odometry from the ODOM line before each scan."""
    last_odom: Pose | None = None
    odom_at_previous_scan: Pose | None = None
    for number, tokens in _carmen_lines(path):
        kind = tokens[0]
        try:
            if kind == "ODOM":
                last_odom = (float(tokens[1]), float(tokens[2]), float(tokens[3]))
            elif kind == "FLASER":
                n = int(tokens[1])
                if len(tokens) < 2 + n + 6:
                    raise LogFormatError(
                        f"{path}:{number}: FLASER with {n} beams has {len(tokens)} tokens"
                    )
                ranges = np.array(tokens[2 : 2 + n], dtype=np.float64)
                x, y, th = (float(t) for t in tokens[2 + n : 5 + n])
                angles = np.radians(-90.0 + np.arange(n) * 180.0 / n)
                odom_now = (
                    last_odom
                    if last_odom is not None
                    else (
                        float(tokens[5 + n]),
                        float(tokens[6 + n]),
                        float(tokens[7 + n]),
                    )
                )
                increment = (
                    None
                    if odom_at_previous_scan is None
                    else relative(odom_at_previous_scan, odom_now)
                )
                odom_at_previous_scan = odom_now
                time_s = float(tokens[8 + n]) if len(tokens) > 8 + n else 0.0
                scan = Scan(ranges, angles, time_s, 0.02, max_range_m)
                host = tokens[9 + n] if len(tokens) > 9 + n else ""
                logger = _stamp(tokens[10 + n]) if len(tokens) > 10 + n else None
                yield LoggedScan(scan, increment, (x, y, th), host, logger)
        except (ValueError, IndexError, ArithmeticError) as error:
            if isinstance(error, LogFormatError):
                raise
            raise LogFormatError(f"{path}:{number}: bad {kind} line: {error}") from None


def _stamp(text: str) -> float | None:
    """A logger stamp (s), or None where it is no number: it only tells a merged log's
    sources apart, so a garbled one does not stop the scan being mapped."""
    try:
        return float(text)
    except ValueError:
        return None


@dataclass
class LogChecks:
    """What :func:`checked` skipped or repaired in a log, counted (``robotd map``'s
    summary reports them): nothing in a log may fold the map silently."""

    #: Scans read from the log, skipped or not.
    read: int = 0
    #: Scans with fewer than ``min_returns`` valid ranges (NaN, zero, out of range): not
    #: matched, not mapped; their odometry is carried to the next scan.
    few_returns: int = 0
    #: Scans stamped more than ``max_back_s`` before the newest scan so far: skipped.
    time_backwards: int = 0
    #: Odometry increments that are not finite, or faster than ``max_speed_m_s`` over their
    #: interval and longer than ``min_jump_m`` (or longer than ``max_step_m`` when there are
    #: no timestamps): dropped, so that scan is matched from the last motion alone. (A merged
    #: log's stamps can be milliseconds off: Intel's put 3 cm steps 3 ms apart.)
    odometry_jumps: int = 0


def checked(
    scans: Iterator[LoggedScan] | list[LoggedScan],
    checks: LogChecks,
    *,
    min_returns: int = 10,
    max_back_s: float = 1.0,
    max_speed_m_s: float = 10.0,
    max_step_m: float = 5.0,
    min_jump_m: float = 0.5,
) -> Iterator[LoggedScan]:
    """The scans worth mapping, in order, counted into ``checks``: see :class:`LogChecks`."""
    newest = -math.inf
    carried: Pose | None = None  # odometry of scans skipped since the last one yielded
    last_time: float | None = None
    for logged in scans:
        checks.read += 1
        scan, odometry = logged.scan, logged.odometry
        if odometry is not None:
            dt = None if last_time is None else abs(scan.time_s - last_time)
            step = math.hypot(odometry[0], odometry[1])
            limit = max_step_m if not dt else max(max_speed_m_s * dt, min_jump_m)
            if not all(math.isfinite(v) for v in odometry) or step > limit:
                checks.odometry_jumps += 1
                odometry = None
                carried = None
            elif carried is not None:
                odometry = compose(carried, odometry)
                carried = None
        if scan.time_s < newest - max_back_s:
            checks.time_backwards += 1
            carried = odometry
            continue
        if int(scan.valid().sum()) < min_returns:
            checks.few_returns += 1
            carried = odometry
            continue
        newest = max(newest, scan.time_s)
        last_time = scan.time_s
        yield dataclasses.replace(logged, odometry=odometry)
