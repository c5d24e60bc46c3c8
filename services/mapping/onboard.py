"""The maps robotd makes on the robot, as it runs: a pan/tilt LIDAR's ring per station
(:class:`StationMapper`) and a 2D lidar's every scan (:class:`RobotScanMapper`), both
seeded by the odometry + compass pose. The daemon runs them live, replay on the recorded
readings, so both give the same maps.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from services.mapping.grid import GridSettings, OccupancyGrid
from services.mapping.mapper import Mapper, Pose, Scan, StillSettings, relative
from services.mapping.matcher import MatchSettings, ScanMatcher
from services.mapping.wheels import WheelSettings

if TYPE_CHECKING:
    from services.mapping.slam import SlamMapper
    from services.mapping.stations import StationGraph

#: Matching on the robot, where the odometry + compass pose is the first guess and within a
#: degree: no heading search (in a sparse ring, or with a person walking through a scan, it
#: finds false headings), and a pull toward that pose (weights per m^2 and rad^2,
#: Cartographer's 10 and 40 squared).
ROBOT_MATCH = MatchSettings(search_deg=0.0, prior_weight_xy=400.0, prior_weight_theta=6400.0)
#: That pose is the odometry + compass estimate's: its wheels are calibrated where the
#: odometry is computed (services/odometry.py) and the compass holds its heading, so the
#: matcher takes it as it is (a constant-velocity guess cannot beat it).
ROBOT_WHEELS = WheelSettings(scale_limits=(1.0, 1.0), overrule=False)
#: The URG-04LX's scans hold the heading far better than the odometry does scan to scan:
#: one tick of a 20-slot encoder turns the odometry's heading by 3.9 degrees until the
#: other wheel ticks too (p95 3.5 degrees off in the simulated hall). With ROBOT_MATCH's
#: pull toward it (6,400 per rad^2) a match kept that error and smeared every wall: 44-52 %
#: of a hall strip's wall cells within 6 cm of the true walls, 51 % in the room. So once
#: the map holds the heading, the match is not pulled toward the compass's at all. Only
#: while the map is young (its first ``RobotScanMapper.young_scans``, and as many after a
#: stretch that saw nothing) does the compass hold it (URG_YOUNG_MATCH): a map of a few
#: scans, matched through the first turn, let its frame settle 1.3 degrees off the
#: compass's, and nothing brought it back. The pull toward
#: the guessed position is strong (a sigma of 1.8 cm per scan): along a corridor wall the
#: scan cannot place the robot, the wheels can. Short pattern, seed 0, share of wall cells
#: within 6 cm before and after: room 51 -> 70 %, hall strips 1 and 5 of 5 44-52 -> 81 % and
#: 50 -> 79 %, hall-loop 29 -> 61 % (docs/mapping.md).
#: Each match ends with five iterations on its walls' lines below a cell
#: (services/mapping/means.py): the field's maxima sit on cell centres, and a robot driving
#: up a hall strip fell 2.0 cm behind its map for good where the strip's end wall came
#: into range (0.3 cm now; 0.78 -> 0.15 cm with the URG's range noise).
URG_MATCH = MatchSettings(
    search_deg=0.0, prior_weight_xy=3200.0, prior_weight_theta=0.0, line_iterations=5
)
URG_YOUNG_MATCH = dataclasses.replace(URG_MATCH, prior_weight_theta=6400.0)
#: The URG's map publishes its walls where its beams end most (``wall_peak``, see
#: services/mapping/grid.py): the room's URG map 70 -> 97 % of wall cells within 6 cm. It
#: keeps its endpoints' moments for the matches' lines (above).
URG_GRID = GridSettings(wall_peak=0.2, endpoint_means=True)
#: A robot that creeps is not taken for one standing (``StillSettings.creep``): the
#: simulated hall's strips, five robots at seeds 0-3, their own maps within 6 cm 88.2-99.9 %
#: -> 96.4-100 %, and placed at their true starts 92.4-97.4 % -> 95.5-97.9 % (docs/fleet.md).
URG_STILL = StillSettings(creep=True)


def graph_available() -> bool:
    """Whether GTSAM (the ``slam`` extra) is installed: it has no wheel for 32-bit Pi OS."""
    return importlib.util.find_spec("gtsam") is not None


def trajectory_rows(mapper: Mapper | SlamMapper) -> list[tuple[float, ...]]:
    """(time_s, x, y, yaw) of every scan mapped (the graph's: on its optimised keyframes)."""
    if isinstance(mapper, Mapper):
        return mapper.trajectory.rows()
    return [tuple(row) for row in mapper.trajectory().tolist()]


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

    def __init__(
        self, grid: GridSettings | None = None, *, max_tilt_deg: float = 5.0, graph: bool = False
    ) -> None:
        self.mapper: Mapper | None = None
        #: The stations' pose graph (with ``graph`` and GTSAM installed).
        self.graph: StationGraph | None = None
        if graph and graph_available():
            from services.mapping.stations import StationGraph

            self.graph = StationGraph()
        #: Why the last station gave no map ("" when it did).
        self.why_not = ""
        self.grid_settings = grid
        self.max_tilt_deg = max_tilt_deg
        self.last_station: Pose | None = None
        self.corrected: list[Pose] = []

    @property
    def grid(self) -> OccupancyGrid | None:
        return None if self.mapper is None else self.mapper.grid

    def corrections(self) -> dict[int, Pose]:
        """Per station (1-based): the move from its odometry pose to the graph's optimised
        one; empty without the graph."""
        return {} if self.graph is None else self.graph.corrections()

    def add_station(self, points: Any, pose: Pose, time_s: float = 0.0) -> Pose | None:
        """Map the ring of one station's points taken at ``pose`` (x, y, yaw); the matched
        pose, or None (``why_not`` says why) when there is no ring or it has fewer than 10
        returns. With the graph, the station joins it first, ring or not."""
        if self.graph is not None:
            self.graph.add(points, pose)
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
    recorded scans and poses, so both give the same map.

    With ``loops`` (and GTSAM installed), the map is the pose graph's
    (:class:`~services.mapping.slam.SlamMapper`): its loop search is left for
    :meth:`close_loops`, which the daemon runs as a call of its own on the mapping worker.
    """

    #: Largest turn between two scans (0.1 s apart) that still goes into the map, degrees.
    #: While the robot turns, the wheels' heading is off by up to one encoder tick (3.9
    #: degrees until the other wheel ticks too) and the pose lags the body by up to one
    #: 20 ms pose update, so a scan is matched but kept out of the map. At 1.5 (15 deg/s)
    #: the walls seen while the robot steered smeared: hall strips' maps 76-86 % within
    #: 6 cm; at 0.75, 82-96 % (docs/mapping.md).
    max_turn_deg = 0.75
    #: Scans in a row the turn must stay under ``max_turn_deg`` before one goes into the
    #: map (or starts it): after a turn the wheels' heading has stopped but the compass is
    #: still pulling it round (the fusion's time constant), 1-8 degrees off the body for
    #: a few tenths of a second, and a scan seen then, taken as still, laid its walls that
    #: far round (docs/mapping.md).
    steady_scans = 5
    #: Most scans in a row kept out of the map while the robot drives (2 s, and at least
    #: ``unmapped_drive_m`` driven). Driving straight, one encoder tick swings the odometry
    #: + compass heading by up to 3.9 degrees for a scan, which breaks the steady run: in
    #: the simulated hall's fourth strip (seed 3) one scan in 200 went into the map over
    #: the last 2.5 m to the north wall, the walls coming into view were never mapped, the
    #: scans stopped fitting the map (its score under the true pose fell from 0.2 to 0.01)
    #: and the match swung 13 degrees. Past both, a scan whose own turn is under
    #: ``max_turn_deg`` goes in. Not after a turn on the spot: there the steady run waits
    #: out the compass.
    max_unmapped_scans = 20
    unmapped_drive_m = 0.2
    #: Scans (10 s) the map is young for: matched with the compass holding the heading.
    young_scans = 100
    #: A scan with fewer returns than this sees nothing to match (the hall's middle, beyond
    #: the URG's 5.6 m); after ``blind_scans`` of them in a row (5 s of dead reckoning) the
    #: map is young again for ``young_scans`` from where the returns come back.
    blind_returns = 20
    blind_scans = 50

    def __init__(
        self, sensor_offset: tuple[float, float] = (0.0, 0.0), *, loops: bool = False
    ) -> None:
        self.sensor_offset = sensor_offset
        self.loops = loops and graph_available()
        self.mapper: Mapper | SlamMapper | None = None
        self.last_pose: Pose | None = None
        self._blind = 0
        self._steady = 0
        self._unmapped = 0
        self._unmapped_m = 0.0
        #: The map is young (the compass holds the heading) until its front end's scan
        #: count reaches this.
        self._young_until = self.young_scans
        self._young = ScanMatcher(URG_YOUNG_MATCH)
        self._mapped = ScanMatcher(URG_MATCH)
        #: Whether the last scan given to :meth:`add` went into the map (not while turning).
        self.mapped = False

    @property
    def pose(self) -> Pose | None:
        """The newest scan's matched (with the graph: optimised) pose; None before one."""
        return None if self.mapper is None else self.mapper.pose

    @property
    def loop_due(self) -> bool:
        """Whether a loop search is waiting for :meth:`close_loops`."""
        return getattr(self.mapper, "loop_due", None) is not None

    def close_loops(self) -> int:
        """The due loop search (pose graph only); the closures accepted."""
        if self.mapper is None or isinstance(self.mapper, Mapper):
            return 0
        return self.mapper.close_loops()

    @property
    def grid(self) -> OccupancyGrid | None:
        return None if self.mapper is None else self.mapper.grid

    def add(self, scan: Scan, pose: Pose, spinning: bool = False) -> Pose:
        """Match ``scan`` taken at the odometry + compass ``pose``; the matched pose.

        ``spinning``: the motors were spinning the robot on the spot. The body then turns
        before the first encoder tick moves the pose (a tick is 4 degrees of yaw on the
        default robot): a scan at the start of a turn, its pose unmoved, would count as
        still and go into the map that far round."""
        self.mapped = False
        still = (
            not spinning
            and self.last_pose is not None
            and abs(math.remainder(pose[2] - self.last_pose[2], math.tau))
            <= math.radians(self.max_turn_deg)
        )
        self._steady = self._steady + 1 if still else 0
        if self.mapper is None and self._steady < self.steady_scans:
            # The map starts only once the robot holds its heading: the first scan fixes
            # the map's frame, and one taken while turning (the pose lagging the body by up
            # to 16 degrees at the simulated mission's 50 deg/s) would tilt every wall after.
            self.last_pose = pose
            return pose
        if self.mapper is None or self.last_pose is None:
            if self.loops:
                from services.mapping.slam import SlamMapper

                self.mapper = SlamMapper(
                    URG_GRID, match=URG_YOUNG_MATCH, start=pose, sensor_offset=self.sensor_offset,
                    wheels=ROBOT_WHEELS, defer_loops=True,
                )  # fmt: skip
                self.mapper.front.still = URG_STILL  # before its first scan, as Mapper's
            else:
                self.mapper = Mapper(
                    URG_GRID, match=URG_YOUNG_MATCH, start=pose, sensor_offset=self.sensor_offset,
                    wheels=ROBOT_WHEELS, still=URG_STILL,
                )  # fmt: skip
            odometry = None
        else:
            odometry = relative(self.last_pose, pose)
        self.last_pose = pose
        turning = self._steady < self.steady_scans
        if odometry is not None:
            self._unmapped_m += math.hypot(odometry[0], odometry[1])
        if (
            turning
            and still
            and self._unmapped >= self.max_unmapped_scans
            and self._unmapped_m >= self.unmapped_drive_m
        ):
            turning = False
        if turning:
            self._unmapped += 1
        else:
            self._unmapped, self._unmapped_m = 0, 0.0
        front = self.mapper if isinstance(self.mapper, Mapper) else self.mapper.front
        scans = front.stats.scans
        if int(np.count_nonzero(scan.valid())) < self.blind_returns:
            self._blind += 1
        else:
            if self._blind >= self.blind_scans:
                # Back from a stretch that saw nothing: the walls now in view are new to the
                # map, and a match there is free to turn them, which every match after
                # follows. In the hall's middle strip (seed 0) the URG sees nothing for 35 s;
                # the first walls after were mapped 1.2 deg off, and the robot ended 14 cm
                # off; with the compass holding them, 0.05 deg and 2 cm (docs/mapping.md).
                self._young_until = scans + self.young_scans
            self._blind = 0
        front.matcher = self._young if scans < self._young_until else self._mapped
        # The guess's heading is the compass's, not the last match's plus the wheels' turn:
        # the scan then refines it from where the compass holds it, and a match that went
        # wrong is not carried on. The odometry stays the wheels' and compass's own motion,
        # which says whether the robot stands (given as the compass's heading less the
        # last match's, it summed that difference while the robot stood, and a robot
        # standing in a cluttered room left its hold after four scans and matched 0.6
        # degrees off).
        heading = None if odometry is None else pose[2]
        self.mapped = not turning and bool(np.any(scan.valid()))
        return self.mapper.add(scan, odometry, insert=not turning, heading=heading)
