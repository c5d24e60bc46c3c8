"""The 2D mapper: match each scan to the map, then add it to the map (Toda's loop).

A :class:`Scan` is one revolution of a 2D lidar: ranges in metres with their beam angles
(radians, counter-clockwise, 0 = the lidar's forward axis). The mapper tracks the pose of the
robot's base (x east, y north, metres; theta counter-clockwise from east, radians); the lidar
sits ``sensor_offset`` (x forward, y left, metres) from the base, as on the BreezySLAM rover
(145 mm ahead of the wheel axis).

Odometry is optional: with it, each scan's first guess is the last pose moved by the
odometry increment (its scale learnt, ``wheels.py``), with the heading search bounded by the
wheels' turn and the scan able to overrule wheels that are wrong outright; without it, the
last pose moved by the last scan's matched motion (constant velocity). The first scan is put
into the map at the starting pose. A robot standing still is mapped by the rules of
:class:`StillSettings`, so that its pose cannot creep. A scan that fits poorly where it
was matched can be searched for round it (``Mapper.recover``, set by the pose graph).

Why one module: the first guess, the overrule, the standing hold, the keyframes and the
search for a lost scan all act on one match, between its guess and the map's update.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.history import Thinned
from services.mapping.grid import GridSettings, OccupancyGrid
from services.mapping.matcher import Match, MatchSettings, ScanMatcher
from services.mapping.wheels import WheelCalibration, WheelSettings

Array = np.ndarray[Any, Any]
Pose = tuple[float, float, float]
Recover = Callable[[OccupancyGrid, Array, Pose, float, float], Match | None]


@dataclass(frozen=True)
class Scan:
    """One 2D scan: ranges (metres; 0, nan or out of limits = no return) and angles (rad)."""

    ranges_m: Array
    angles_rad: Array
    time_s: float = 0.0
    min_range_m: float = 0.02
    max_range_m: float = 5.6

    def valid(self) -> Array:
        r = self.ranges_m
        ok: Array = np.isfinite(r) & (r >= self.min_range_m) & (r <= self.max_range_m)
        return ok


def compose(a: Pose, b: Pose) -> Pose:
    """``a`` then ``b`` (b expressed in a's frame)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap(a[2] + b[2]))


def relative(a: Pose, b: Pose) -> Pose:
    """``b`` expressed in ``a``'s frame (the inverse of :func:`compose`)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return (c * dx + s * dy, -s * dx + c * dy, wrap(b[2] - a[2]))


def wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


def transformed(pts: Array, pose: Pose) -> Array:
    """(N, 2) points of a frame at ``pose``, in the frame ``pose`` is given in."""
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    u, v = pts[:, 0], pts[:, 1]
    out: Array = np.stack((c * u - s * v + x, s * u + c * v + y), axis=-1)
    return out


@dataclass
class MapperStats:
    scans: int = 0
    #: Scans whose odometry the scan overruled (matched better from the last motion).
    overruled: int = 0
    #: Scans that fitted poorly where the tracked pose put them and were found elsewhere.
    recovered: int = 0
    #: Seconds per scan for the whole update (match + ray update + Eq. 1), thinned past
    #: 50,000 scans (:class:`~services.history.Thinned`: the distribution is kept).
    seconds: Thinned = field(default_factory=lambda: Thinned(1, 50_000))

    def seconds_array(self) -> Array:
        return self.seconds.array()[:, 0]


@dataclass(frozen=True)
class StillSettings:
    """How a robot standing still is mapped, so that its pose cannot creep.

    Adding every scan at its matched pose feeds each match's small bias back into the map
    that the next scan is matched against, and a static pose walks (Toda's experiments
    measure that loop). Two rules break it (docs/mapping.md has the figures), and a third
    keeps a creeping robot from being taken for a standing one:

    * **Keyframes.** While the matched pose stays within ``still_m`` / ``still_deg`` of the
      last keyframe, a scan goes into the map at the keyframe's pose (it sharpens the map;
      no match's error reaches it); beyond, it goes in at its own pose as a new keyframe
      (sparser keyframes, as GMapping inserts, made the moving robot's map worse).
    * **Hold.** A scan within the sensor's noise of the scan ``window_s`` earlier (fewer than
      ``changed_fraction`` of the returns seen in both differ by more than three sigma,
      sigma = max(``noise_m``, ``noise_fraction`` x range)) was taken standing still; the
      robot stands while its scans match the one it stopped at and, with odometry, the
      wheels' summed motion since it stopped stays within the still limits. Standing, the
      prediction is no motion, each match is pulled toward it (``hold_weight_*``, per m^2
      and rad^2 per beam: 40 and 160 squared), and the pose is the average of the last
      ``average_scans`` matches. A person walking past in a sparse hall changes about a
      fifth of the returns.
    * **Creeping** (``creep``). Along a corridor most ranges stay the same a second apart
      while the robot drives, and the wheels' sum since the stop restarts each time the
      hold ends: a robot creeping at 1 cm a scan was taken as standing every other scan,
      and its map moved half as far (0.18 m short after 1.5 m; tests/test_standing.py).
      With ``creep``, the wheels' motion over the last ``window_s`` must stay within the
      still limits too, a scan goes in at the keyframe's pose only while the robot stands
      (at 1 cm a scan every other scan went in 1 cm behind), and the prediction leaving a
      stand is the wheels' whole motion since the stop, not the last scan's step. On for
      the URG on the robot (``URG_STILL``, services/mapping/onboard.py); off for logs,
      where it changes nothing on fr079 but Intel's merged log, mapped from six starts,
      folded at three of them instead of one (docs/mapping.md).
    """

    still_m: float = 0.01
    still_deg: float = 0.2
    hold_weight_xy: float = 1600.0
    hold_weight_theta: float = 25600.0
    noise_m: float = 0.01
    noise_fraction: float = 0.01
    changed_fraction: float = 0.3
    window_s: float = 1.0
    average_scans: int = 100
    creep: bool = False


#: Toda's update, which the paper measures: every scan into the map at its matched pose, no
#: hold (bench/drift.py's ``paper`` variants).
EVERY_SCAN = StillSettings(
    still_m=0.0, still_deg=0.0, hold_weight_xy=0.0, hold_weight_theta=0.0, changed_fraction=0.0
)


class Mapper:
    """Occupancy grid + scan matcher + trajectory; ``add`` one scan at a time."""

    def __init__(
        self,
        grid: GridSettings | None = None,
        match: MatchSettings | None = None,
        *,
        start: Pose = (0.0, 0.0, 0.0),
        sensor_offset: tuple[float, float] = (0.0, 0.0),
        settle_scans: int = 1,
        velocity_gain: float = 1.0,
        still: StillSettings | None = None,
        wheels: WheelSettings | None = None,
    ) -> None:
        self.grid = OccupancyGrid(grid)
        self.wheels = WheelCalibration(wheels)
        self.matcher = ScanMatcher(match)
        self.pose: Pose = start
        self.sensor_offset = sensor_offset
        #: The first scans go into the map at the start pose unmatched: the map frame is
        #: their average, not one noisy scan (a robot stands still while it starts up).
        self.settle_scans = max(1, settle_scans)
        self.velocity: Pose = (0.0, 0.0, 0.0)
        #: Weight of the newest matched motion in the predicted velocity (1: no smoothing).
        self.velocity_gain = velocity_gain
        self.still = still or StillSettings()
        #: Where the last keyframe went into the map (None: none yet).
        self.keyframe: Pose | None = None
        #: Whether the last scan was taken standing still.
        self.standing = False
        #: The last second's scans (time, ranges), for telling standing from moving, and
        #: the scan a standing robot is compared with.
        self._recent: deque[tuple[float, Array]] = deque(maxlen=32)
        self._reference: Array | None = None
        self._standing_scans = 0
        self._odometry_standing: Pose = (0.0, 0.0, 0.0)
        #: The wheels' increments of the last ``window_s`` (time_s, increment; creep only).
        self._odometry_recent: deque[tuple[float, Pose]] = deque(maxlen=32)
        #: (time_s, x_m, y_m, yaw_rad) of every scan; bounded (thinned past 50,000 scans,
        #: 83 minutes at 10 scans a second: 1.6 MB, then every other row, and so on).
        self.trajectory = Thinned(4, 50_000)
        self._last_time_s = -math.inf  # the previous scan's stamp (s)
        self._typical_score: float | None = None  # the recent matches' mean score
        #: Given (map, points, matched pose, its score, the recent mean score), a better
        #: fit for a scan that fits poorly, if any (the pose graph's loop search, if set).
        self.recover: Recover | None = None
        self.stats = MapperStats()

    def points(self, scan: Scan) -> tuple[Array, Array]:
        """Valid beams as (N, 2) points in the base frame, and their ranges."""
        return base_points(scan, self.sensor_offset)

    def add(
        self,
        scan: Scan,
        odometry: Pose | None = None,
        *,
        insert: bool = True,
        heading: float | None = None,
    ) -> Pose:
        """Localise ``scan`` (given the odometry increment since the last scan), then map it
        (unless ``insert`` is False: matched only). ``heading``: the guess's heading, where
        a sensor gives one outright (a compass); the odometry still says whether the robot
        moved."""
        pts, ranges = self.points(scan)
        unchanged, reference = self._unchanged(scan)
        wheels_still = True
        if odometry is not None:
            # With odometry, standing also needs the wheels' motion since the robot stopped
            # (summed: a slow creep adds up) to stay within the still limits.
            moved = compose(self._odometry_standing, odometry) if self.standing else odometry
            wheels_still = self._within(moved, self.still.still_m, self.still.still_deg)
            if self.still.creep:  # the window is kept up every scan, so no short cut
                wheels_still &= self._wheels_still_over_window(scan.time_s, odometry)
            self._odometry_standing = moved if wheels_still else (0.0, 0.0, 0.0)
        still = unchanged and wheels_still
        if self.still.creep and self.standing and not still and odometry is not None:
            # Leaving: the wheels' motion since the robot stopped, not only this scan's. The
            # pose was held at the stop while they crept up to the still limits, and the
            # guess from the last scan's step alone left that creep out of the map.
            odometry = moved
        # A robot that stands is compared with the scan it stopped at until it moves.
        self._reference = reference if still else None
        return self.add_points(
            pts, ranges, odometry, scan.time_s, insert=insert, still=still, heading=heading
        )

    def _wheels_still_over_window(self, time_s: float, odometry: Pose) -> bool:
        """Whether the wheels' motion over the last ``window_s``, this scan's ``odometry``
        increment included, stays within the still limits (``StillSettings.creep``)."""
        recent = self._odometry_recent
        recent.append((time_s, odometry))
        while recent and recent[0][0] <= time_s - self.still.window_s:
            recent.popleft()
        window: Pose = (0.0, 0.0, 0.0)
        for _, step in recent:
            window = compose(window, step)
        return self._within(window, self.still.still_m, self.still.still_deg)

    @staticmethod
    def _within(motion: Pose, metres: float, degrees: float) -> bool:
        return (
            math.hypot(motion[0], motion[1]) <= metres and abs(math.degrees(motion[2])) <= degrees
        )

    def _unchanged(self, scan: Scan) -> tuple[bool, Array | None]:
        """Whether ``scan`` differs by no more than the sensor's noise from the scan taken
        ``window_s`` before it (standing: from the scan the robot stopped at), and that
        scan's ranges."""
        st = self.still
        recent = self._recent
        reference = self._reference
        if reference is None:
            older = [r for t, r in recent if t <= scan.time_s - st.window_s]
            # The first second, or no timestamps: the oldest scan kept (up to 32 back).
            reference = older[-1] if older else recent[0][1] if recent else None
        recent.append((scan.time_s, scan.ranges_m))
        if reference is None or reference.shape != scan.ranges_m.shape:
            return False, reference
        if st.changed_fraction <= 0.0:
            return False, reference
        now = scan.ranges_m
        both = scan.valid() & np.isfinite(reference) & (reference >= scan.min_range_m)
        both &= reference <= scan.max_range_m
        if int(both.sum()) < 10:
            return False, reference
        sigma = np.maximum(st.noise_m, st.noise_fraction * now[both])
        changed = np.abs(now[both] - reference[both]) > 3.0 * sigma
        return float(changed.mean()) < st.changed_fraction, reference

    def add_points(
        self,
        pts: Array,
        ranges: Array,
        odometry: Pose | None = None,
        time_s: float = 0.0,
        *,
        insert: bool = True,
        still: bool = False,
        heading: float | None = None,
    ) -> Pose:
        """:meth:`add` for a scan already turned into base-frame points (N, 2) and ranges
        (``still``: the scan and the odometry say the robot stood still, see
        :class:`StillSettings`)."""
        started = time.perf_counter()
        ms = self.matcher.settings
        weights = (ms.prior_weight_xy, ms.prior_weight_theta)
        search = None
        if odometry is not None:
            search = ms.odometry_search_deg + ms.search_per_turn * abs(math.degrees(odometry[2]))
        if still:
            guess = self.pose
            weights = (weights[0] + self.still.hold_weight_xy,
                       weights[1] + self.still.hold_weight_theta)  # fmt: skip
        else:
            # Without odometry the guess is a constant-velocity prediction: the last scan's
            # matched motion again.
            motion = self.velocity if odometry is None else self.wheels.correct(odometry)
            guess = compose(self.pose, motion)
            if heading is not None:
                guess = (guess[0], guess[1], heading)
        if self.stats.scans >= self.settle_scans and len(pts) >= 3:
            result = self.matcher.match(
                self.grid, pts, guess, prior=guess, weights=weights, search_deg=search
            )
            wheels = self.wheels.settings
            gap = time_s - self._last_time_s
            if (
                odometry is not None
                and not still
                and wheels.overrule
                and gap <= wheels.overrule_max_gap_s
            ):
                # Wheels can be wrong outright, not only a little: fr079's report forward
                # while the robot backs up (scans 1373-1401, 10 cm a scan). The scan, matched
                # from the robot's last motion too, overrules them when it fits better.
                other = compose(self.pose, self.velocity)
                apart = relative(guess, other)
                if (
                    math.hypot(apart[0], apart[1]) > wheels.overrule_apart_m
                    or abs(math.degrees(apart[2])) > wheels.overrule_apart_deg
                ):
                    alt = self.matcher.match(
                        self.grid, pts, other, prior=other, weights=weights, search_deg=search
                    )
                    if alt.score > result.score:
                        result = alt
                        self.stats.overruled += 1
            typical = self._typical_score
            # Only with odometry, whose guess the fit left (without, a poor fit is the
            # constant-velocity guess's, and Intel's searched fits folded it 6.7 m where it
            # folds 3 m), and not for a scan kept out of the map (smeared in a turn) nor
            # for a heading given outright (a compass).
            may_search = odometry is not None and not still and insert and heading is None
            if self.recover is not None and typical is not None and may_search:
                found = self.recover(self.grid, pts, result.pose, result.score, typical)
                if found is not None:
                    result = found
                    self.stats.recovered += 1
            b = 0.05  # the recent scores' mean, over about 20 scans
            self._typical_score = (
                result.score if typical is None else (1.0 - b) * typical + b * result.score
            )
            moved = relative(self.pose, result.pose)
            if odometry is not None and not still:
                self.wheels.learn(odometry, moved)
            if still:
                # Standing: the pose is the average of the matches since the robot stopped
                # (the last ``average_scans`` of them), not the last one.
                self._standing_scans = min(self._standing_scans + 1, self.still.average_scans)
                k = self._standing_scans + 1
                self.pose = compose(self.pose, (moved[0] / k, moved[1] / k, moved[2] / k))
                self.velocity = (0.0, 0.0, 0.0)
            else:
                self._standing_scans = 0
                self.pose = result.pose
                # The prediction's velocity is smoothed: raw, a sensor's jitter would be
                # predicted back doubled (the last error again, plus its difference).
                b = self.velocity_gain
                self.velocity = tuple(  # type: ignore[assignment]
                    (1.0 - b) * v + b * m for v, m in zip(self.velocity, moved, strict=True)
                )
            self.standing = still
        else:
            self.pose = guess
        if insert and len(pts):
            self.insert(pts, ranges, self._insertion_pose())
        self.stats.scans += 1
        self.stats.seconds.append(time.perf_counter() - started)
        self.trajectory.append(time_s, *self.pose)
        self._last_time_s = time_s
        return self.pose

    def _insertion_pose(self) -> Pose:
        """Where this scan goes into the map: the last keyframe's pose, or its own."""
        if self.keyframe is None or self.stats.scans < self.settle_scans:
            self.keyframe = self.pose
            return self.pose
        moved, st = relative(self.keyframe, self.pose), self.still
        if (self.standing or not st.creep) and self._within(moved, st.still_m, st.still_deg):
            return self.keyframe
        self.keyframe = self.pose
        return self.pose

    def relocate(self, pose: Pose, grid: OccupancyGrid) -> None:
        """Put the robot at ``pose`` on ``grid``: a loop closure moved it, and the map was
        rebuilt from the corrected poses."""
        self.pose = pose
        self.keyframe = None
        self.grid = grid

    def insert(self, pts: Array, ranges: Array, pose: Pose | None = None) -> None:
        """Add base-frame points to the map at ``pose`` (default: the current pose)."""
        insert_scan(self.grid, pts, ranges, self.pose if pose is None else pose, self.sensor_offset)


def base_points(scan: Scan, sensor_offset: tuple[float, float]) -> tuple[Array, Array]:
    """A scan's valid beams as (N, 2) points in the base frame (the lidar ``sensor_offset``
    ahead and to the left of the base, metres), and their ranges."""
    ok = scan.valid()
    r = scan.ranges_m[ok]
    a = scan.angles_rad[ok]
    pts = np.stack([sensor_offset[0] + r * np.cos(a), sensor_offset[1] + r * np.sin(a)], axis=-1)
    return pts, r


def insert_scan(
    grid: OccupancyGrid, pts: Array, ranges: Array, pose: Pose, sensor_offset: tuple[float, float]
) -> None:
    """Add base-frame points (and their ranges) to ``grid`` with the base at ``pose``."""
    sensor = compose(pose, (*sensor_offset, 0.0))[:2]
    grid.update(sensor, transformed(pts, pose), ranges)
