"""The maps robotd makes on the robot, as it runs: a pan/tilt LIDAR's ring per station
(:class:`StationMapper`) and a 2D lidar's every scan (:class:`RobotScanMapper`), both
seeded by the odometry + compass pose. The daemon runs them live, replay on the recorded
readings, so both give the same maps.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from services.mapping.grid import GridSettings, OccupancyGrid
from services.mapping.mapper import Mapper, Pose, Scan, relative
from services.mapping.matcher import MatchSettings
from services.mapping.wheels import WheelSettings

#: Matching on the robot, where the odometry + compass pose is the first guess and within a
#: degree: no heading search (in a sparse ring, or with a person walking through a scan, it
#: finds false headings), and a pull toward that pose (weights per m^2 and rad^2,
#: Cartographer's 10 and 40 squared).
ROBOT_MATCH = MatchSettings(search_deg=0.0, prior_weight_xy=400.0, prior_weight_theta=6400.0)
#: That pose is the odometry + compass estimate's: its wheels are calibrated where the
#: odometry is computed (services/odometry.py) and the compass holds its heading, so the
#: matcher takes it as it is (a constant-velocity guess cannot beat it).
ROBOT_WHEELS = WheelSettings(scale_limits=(1.0, 1.0), overrule=False)


class StationMapper:
    """The 2D map of a pan/tilt LIDAR's horizontal ring, one scan per station.

    The ring is the sweep's row nearest to tilt 0, if one lies within ``max_tilt_deg``:
    its points' horizontal positions are exact whatever the tilt (the geometry is 3D), and
    within a few degrees of level the beams still meet the walls, not the floor.

    The daemon hands it each station's sweep points (world frame, from odometry + compass);
    the ring becomes a scan in the robot's frame, matched to the map with the odometry
    between stations as its first guess. The matched pose is the map's correction of the
    station pose. Replay runs the same class on the same points.
    """

    def __init__(self, grid: GridSettings | None = None, *, max_tilt_deg: float = 5.0) -> None:
        self.mapper: Mapper | None = None
        #: Why the last station gave no map ("" when it did).
        self.why_not = ""
        self.grid_settings = grid
        self.max_tilt_deg = max_tilt_deg
        self.last_station: Pose | None = None
        self.corrected: list[Pose] = []

    @property
    def grid(self) -> OccupancyGrid | None:
        return None if self.mapper is None else self.mapper.grid

    def add_station(self, points: Any, pose: Pose, time_s: float = 0.0) -> Pose | None:
        """Map the ring of one station's points taken at ``pose`` (x, y, yaw); the matched
        pose, or None (``why_not`` says why) when there is no ring or it has fewer than 10
        returns."""
        tilts = {p.tilt_deg for p in points}
        level = min(tilts, key=abs, default=None)
        if level is None or abs(level) > self.max_tilt_deg:
            self.why_not = f"no sweep row within {self.max_tilt_deg:g} deg of level"
            return None
        ring = [p for p in points if p.ok and p.tilt_deg == level]
        if len(ring) < 10:
            self.why_not = (
                f"the row at tilt {level:g} deg has {len(ring)} returns, fewer than 10 "
                "(open sky, or out of range)"
            )
            return None
        self.why_not = ""
        x, y, yaw = pose
        c, s = math.cos(yaw), math.sin(yaw)
        world = np.array([[p.x_m - x, p.y_m - y] for p in ring])
        base = np.stack([c * world[:, 0] + s * world[:, 1], -s * world[:, 0] + c * world[:, 1]], -1)
        ranges = np.hypot(base[:, 0], base[:, 1])
        if self.mapper is None:
            self.mapper = Mapper(self.grid_settings, ROBOT_MATCH, start=pose, wheels=ROBOT_WHEELS)
            odometry = None
        else:
            assert self.last_station is not None
            odometry = relative(self.last_station, pose)
        self.last_station = pose
        corrected = self.mapper.add_points(base, ranges, odometry, time_s)
        self.corrected.append(corrected)
        return corrected


class RobotScanMapper:
    """A 2D lidar on the moving robot (the URG-04LX): every scan matched to its map with the
    odometry + compass pose as the first guess. The daemon runs it live, replay on the
    recorded scans and poses, so both give the same map."""

    #: Largest turn between two scans (0.1 s apart) that still goes into the map, degrees:
    #: while the robot turns fast a scan smears (the pose lags the body by up to one 20 ms
    #: pose update: 1.2 deg at 60 deg/s), so it is matched but kept out of the map.
    max_turn_deg = 1.5

    def __init__(self, sensor_offset: tuple[float, float] = (0.0, 0.0)) -> None:
        self.sensor_offset = sensor_offset
        self.mapper: Mapper | None = None
        self.last_pose: Pose | None = None

    @property
    def grid(self) -> OccupancyGrid | None:
        return None if self.mapper is None else self.mapper.grid

    def add(self, scan: Scan, pose: Pose) -> Pose:
        """Match ``scan`` taken at the odometry + compass ``pose``; the matched pose."""
        if self.mapper is None or self.last_pose is None:
            self.mapper = Mapper(
                match=ROBOT_MATCH, start=pose, sensor_offset=self.sensor_offset, wheels=ROBOT_WHEELS
            )
            odometry = None
        else:
            odometry = relative(self.last_pose, pose)
        self.last_pose = pose
        turning = odometry is not None and abs(odometry[2]) > math.radians(self.max_turn_deg)
        return self.mapper.add(scan, odometry, insert=not turning)
