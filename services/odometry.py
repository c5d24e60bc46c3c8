"""Differential-drive odometry, compass/wheel heading fusion, and a pose for any time.

Wheel odometry: per update ``d = (d_R + d_L) / 2``,
``Δψ = (d_R - d_L) / b`` (b the track width), integrated at the midpoint heading. It is
good over a few metres and fast turns, and drifts without bound: a 1 % error in one wheel's
size bends every straight line.

The compass has no drift but is noisy and disturbed near steel and motors. The fusion is a
complementary filter on the yaw: wheel yaw carries every change, and each compass reading
pulls the estimate toward itself by ``dt / τ`` (τ = ``compass_time_constant_s``), so the
compass corrects long-term drift while a fast turn is carried by the wheels. Standing still
the wheels say nothing about the yaw, and a coarse encoder (20 slots: one tick of one wheel
is 4° of yaw on the default robot) leaves the last turn a few degrees off, so τ drops to
``stationary_time_constant_s`` and the compass takes over within a second.

Once the robot has stood for ``STANDING_READINGS`` compass readings with no tick and no
drive command between them, the yaw is the compass's mean since then: a one-state Kalman
filter whose prior is the yaw it stopped with (``stopped_heading_sigma_deg``, a tick or so)
and whose readings are ``compass_noise_deg`` each, so after n readings the estimate is off by about
``compass_noise_deg / √n`` (0.7° / √15 = 0.18° after the mission's 1.5 s settle, against
0.31° rms with τ = 0.3 s). Its gain never falls below ``dt / standing_time_constant_s``, so a
compass that changes while the robot stands (a disturbance that comes and goes) is followed
within that time. A station's sweep stands minutes, and a 1.6 cm error at 3 m on every point
of it is 0.31° of yaw: this is where the cloud's accuracy is won.

:class:`PoseHistory` keeps timestamped poses and interpolates between them, so each point
uses the robot's pose at the time its samples were taken.

Angles: yaw in radians, counter-clockwise from the world x axis (east); poses in metres.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

from services.history import Thinned


@dataclass(frozen=True)
class Pose:
    """Where the robot is at ``stamp_ns`` (on the daemon's clock)."""

    stamp_ns: int
    x_m: float
    y_m: float
    yaw_rad: float
    #: The motors commanded to spin on the spot (wheels opposite): the body turns before the
    #: first encoder tick says so, 4 degrees of yaw on the default robot.
    spinning: bool = False


def wrap(rad: float) -> float:
    """Wrap an angle to (-π, π]."""
    wrapped = math.remainder(rad, 2 * math.pi)
    return math.pi if wrapped == -math.pi else wrapped


class DiffDriveOdometry:
    """Integrates encoder ticks into a pose.

    :param metres_per_tick: π × wheel diameter / ticks per revolution.
    :param track_width_m: distance between the two wheel contact lines.
    """

    def __init__(self, metres_per_tick: float, track_width_m: float) -> None:
        if metres_per_tick <= 0 or track_width_m <= 0:
            raise ValueError("metres_per_tick and track_width_m must be positive")
        self.metres_per_tick = metres_per_tick
        self.track_width_m = track_width_m
        self._last: tuple[int, int] | None = None

    def step(self, left_ticks: int, right_ticks: int) -> tuple[float, float]:
        """New total tick counts -> (distance travelled, yaw change) since the last call."""
        if self._last is None:
            self._last = (left_ticks, right_ticks)
            return 0.0, 0.0
        d_left = (left_ticks - self._last[0]) * self.metres_per_tick
        d_right = (right_ticks - self._last[1]) * self.metres_per_tick
        self._last = (left_ticks, right_ticks)
        return (d_left + d_right) / 2.0, (d_right - d_left) / self.track_width_m


class PoseEstimator:
    """Wheel odometry with its yaw fused with the compass (complementary filter; the
    compass's mean while standing).

    :param compass_time_constant_s: τ while the wheels turn.
    :param stationary_time_constant_s: τ in the first readings after the wheels stop.
    :param compass_noise_deg: one compass reading's heading noise, 1 σ (0.2-0.3 µT RMS on a
        25 µT horizontal field is 0.5-0.7°).
    :param stopped_heading_sigma_deg: how far off the yaw may be when the robot stops, 1 σ
        (the wheels' last turn: one encoder tick is 4° of yaw on the default robot).
    :param standing_time_constant_s: the longest the standing mean remembers.
    """

    #: Compass readings in a row with no wheel tick and no drive command between them before
    #: the robot counts as standing (0.3 s at 10 Hz). Driving slowly, a 20 ms wheel update often sees no tick;
    #: a 0.1 s compass interval always sees one while the robot moves at all.
    STANDING_READINGS = 3

    def __init__(
        self,
        odometry: DiffDriveOdometry,
        *,
        compass_time_constant_s: float = 2.0,
        stationary_time_constant_s: float = 0.3,
        compass_noise_deg: float = 0.7,
        stopped_heading_sigma_deg: float = 3.0,
        standing_time_constant_s: float = 10.0,
        x_m: float = 0.0,
        y_m: float = 0.0,
        yaw_rad: float | None = None,
    ) -> None:
        self.odometry = odometry
        self.tau_s = compass_time_constant_s
        self.stationary_tau_s = stationary_time_constant_s
        self.standing_tau_s = standing_time_constant_s
        self._reading_var = math.radians(compass_noise_deg) ** 2
        self._stopped_var = math.radians(stopped_heading_sigma_deg) ** 2
        #: True while the last wheel update saw no tick: the wheels say nothing about yaw.
        self.stationary = True
        self.x_m, self.y_m = x_m, y_m
        #: None until the first compass reading (or a given start yaw) sets it.
        self.yaw_rad = yaw_rad
        self._last_compass_ns: int | None = None
        self._ticked = False  # a wheel tick or a drive command since the last compass reading
        self._quiet = 0  # compass readings in a row with neither between them
        #: The standing mean's variance (rad²); None while the robot moves.
        self._variance: float | None = None

    def wheels(self, left_ticks: int, right_ticks: int, *, driving: bool = False) -> None:
        """New total tick counts. ``driving``: the motors were commanded since the last
        update; a correction of a degree or two turns the robot by less than a tick, and
        the standing mean must not average the headings before and after it."""
        distance, turn = self.odometry.step(left_ticks, right_ticks)
        self.stationary = distance == 0.0 and turn == 0.0
        self._ticked = self._ticked or not self.stationary or driving
        yaw = self.yaw_rad or 0.0
        mid = yaw + turn / 2.0
        self.x_m += distance * math.cos(mid)
        self.y_m += distance * math.sin(mid)
        self.yaw_rad = wrap(yaw + turn)

    def compass(self, yaw_rad: float, stamp_ns: int) -> None:
        """A compass yaw (already converted from heading and declination)."""
        moved, self._ticked = self._ticked, False
        self._quiet = 0 if moved else self._quiet + 1
        if moved:
            self._variance = None
        if self.yaw_rad is None:
            # The first reading (or the first after reset_yaw) is the heading; standing,
            # the readings after it are averaged with it.
            self.yaw_rad = wrap(yaw_rad)
            self._last_compass_ns = stamp_ns
            if not moved:
                self._variance = self._reading_var
            return
        dt = 0.0 if self._last_compass_ns is None else (stamp_ns - self._last_compass_ns) / 1e9
        self._last_compass_ns = stamp_ns
        if self._variance is None and self._quiet >= self.STANDING_READINGS:
            self._variance = self._stopped_var
        if self._variance is not None:
            # Standing: the mean of the readings since the robot stopped (Kalman gain).
            gain = self._variance / (self._variance + self._reading_var)
            self._variance *= 1.0 - gain
            weight = min(1.0, max(gain, max(0.0, dt) / self.standing_tau_s))
        else:
            # Standing still, the wheels carry no heading information (and a coarse encoder
            # leaves its last turn a few degrees off): the compass takes over quickly.
            tau = self.stationary_tau_s if self.stationary else self.tau_s
            weight = min(1.0, max(0.0, dt) / tau)
        self.yaw_rad = wrap(self.yaw_rad + weight * wrap(yaw_rad - self.yaw_rad))

    def pose(self, stamp_ns: int, *, spinning: bool = False) -> Pose:
        return Pose(stamp_ns, self.x_m, self.y_m, self.yaw_rad or 0.0, spinning)


class PoseHistory:
    """Timestamped poses; :meth:`at` interpolates (yaw along the shorter way round).

    Bounded twice over, so a daemon that runs for days holds a fixed amount:

    - the last ``capacity`` poses (at 50 updates a second the default is 2 minutes) for
      :meth:`at`, which is asked only about the last seconds (a sweep step's middle);
    - :meth:`path`: every 5th pose since the start as ``(t_s, x_m, y_m, yaw_rad)`` rows, in
      a :class:`~services.history.Thinned` array (every other row dropped, the stride
      doubled, each time it reaches ``path_capacity``), so the whole run stays in the path
      at a resolution that coarsens slowly (one pose a second after about 14 h).
    """

    PATH_STRIDE = 5

    def __init__(self, capacity: int = 6_000, path_capacity: int = 50_000) -> None:
        self.capacity = capacity
        self.path_capacity = path_capacity
        self._stamps: list[int] = []
        self._poses: list[Pose] = []
        self._path = Thinned(4, path_capacity)
        self._appended = 0

    def __len__(self) -> int:
        return len(self._poses)

    def append(self, pose: Pose) -> None:
        if self._stamps and pose.stamp_ns < self._stamps[-1]:
            raise ValueError("poses must be appended in time order")
        self._stamps.append(pose.stamp_ns)
        self._poses.append(pose)
        if self._appended % self.PATH_STRIDE == 0:
            self._path.append(pose.stamp_ns / 1e9, pose.x_m, pose.y_m, pose.yaw_rad)
        self._appended += 1
        # Dropped a tenth at a time: deleting from a list's front is O(n), so not per append.
        if len(self._poses) > self.capacity + self.capacity // 10:
            drop = len(self._poses) - self.capacity
            del self._stamps[:drop], self._poses[:drop]

    def latest(self) -> Pose | None:
        return self._poses[-1] if self._poses else None

    def all(self) -> list[Pose]:
        """The poses :meth:`at` can interpolate between (the last ``capacity`` or so)."""
        return list(self._poses)

    def path(self) -> list[tuple[float, float, float, float]]:
        """The whole run's path, ``(t_s, x_m, y_m, yaw_rad)`` rows: every 5th pose, thinned
        as described above."""
        return [(t, x, y, yaw) for t, x, y, yaw in self._path.array().tolist()]

    def at(self, stamp_ns: int) -> Pose:
        """The pose at ``stamp_ns``; clamped to the first/last pose outside their span."""
        if not self._poses:
            return Pose(stamp_ns, 0.0, 0.0, 0.0)
        i = bisect.bisect_left(self._stamps, stamp_ns)
        if i == 0:
            return self._poses[0]
        if i == len(self._poses):
            return self._poses[-1]
        a, b = self._poses[i - 1], self._poses[i]
        if b.stamp_ns == a.stamp_ns:
            return b
        f = (stamp_ns - a.stamp_ns) / (b.stamp_ns - a.stamp_ns)
        return Pose(
            stamp_ns,
            a.x_m + f * (b.x_m - a.x_m),
            a.y_m + f * (b.y_m - a.y_m),
            wrap(a.yaw_rad + f * wrap(b.yaw_rad - a.yaw_rad)),
            a.spinning or b.spinning,
        )
