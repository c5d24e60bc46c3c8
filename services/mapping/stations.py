"""The 3D mission's pose graph: each station a node, optimised by GTSAM.

A station's cloud, seen from where the robot stood, is a rich 2D scan once its wall hits are
projected to the floor: every point between ``min_height_m`` and ``max_height_m`` (walls,
pillars, furniture sides; the floor and ceiling are left out), in the station's frame. Each
station gets a small grid of its own projection. Edges:

* **odometry** between consecutive stations (the odometry + compass poses), its sigma
  growing with the distance driven (``odometry_sigma``);
* **cloud match** between consecutive stations: the new projection matched to the last
  station's grid from the odometry guess, kept when it scores ``match_min_score``;
* **loop closure** to every earlier station within ``loop_radius_m`` (not the last): a
  correlative search (:class:`~services.mapping.loops.LoopSearch`) around the estimate,
  accepted at ``loop_score_share`` of the score the earlier station's own projection has on
  its grid, under a Cauchy kernel so that one false closure cannot fold the mission.

Station 1 is held where the odometry put it (the frame's origin). The graph is small (one node
per station), so it is solved whole by Levenberg-Marquardt after every station. The
optimised poses correct the cloud (each point moved with its station,
:func:`corrected_points`) and the path (:func:`corrected_path`).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np

from services.mapping.corrections import correction
from services.mapping.grid import GridSettings, OccupancyGrid
from services.mapping.loops import LoopSearch
from services.mapping.mapper import Pose, compose, insert_scan, relative
from services.mapping.matcher import MatchSettings, ScanMatcher
from services.messages import SweepPoint

Array = np.ndarray[Any, Any]


@dataclass(frozen=True)
class StationGraphSettings:
    #: Wall hits between these heights (metres above the floor) make a station's projection.
    min_height_m: float = 0.15
    max_height_m: float = 3.0
    #: Only hits this close (horizontally): far ones are sparse, and a degree of heading
    #: moves a hit 20 m away by 35 cm.
    max_range_m: float = 10.0
    #: The projections' grids: coarser than a 2D lidar's, as a sweep's hits are sparse.
    resolution_m: float = 0.1
    #: A station's grid joins neighbouring hits of a sweep row (pan steps apart) with a
    #: line when they are this close: at 4 degree steps, hits 5 m out are 35 cm apart,
    #: and another station's hits would fall in the gaps of a dotted wall.
    join_m: float = 0.8
    #: Fewer projected points than this: the station joins the graph by odometry only.
    min_points: int = 20
    #: Odometry edge sigmas: floor plus a share of the distance driven (m, m/m, deg, deg/m).
    odometry_sigma: tuple[float, float, float, float] = (0.02, 0.05, 0.5, 0.1)
    #: The compass holds the heading absolutely: each station's heading as the odometry +
    #: compass pose has it, this sigma (degrees; None: no compass, no such prior).
    compass_sigma_deg: float | None = 0.5
    #: Cloud match edge between consecutive stations: sigmas (m, deg), least score.
    match_sigma: tuple[float, float] = (0.05, 1.0)
    match_min_score: float = 0.3
    loop_radius_m: float = 3.0
    loop_window_m: float = 1.0
    loop_window_deg: float = 10.0
    loop_step_deg: float = 1.0
    loop_score_share: float = 0.6
    loop_min_score: float = 0.3
    #: A sweep's few hits match to 5-15 cm (the hall loop), not to a 2D lidar's 2 cm.
    loop_sigma: tuple[float, float] = (0.05, 1.0)
    #: Cauchy kernel scale (whitened units) of the match and loop edges: wide enough that a
    #: true closure of several sigmas still pulls while the graph converges.
    loop_kernel: float = 3.0


@dataclass
class StationGraphStats:
    stations: int = 0
    cloud_matches: int = 0
    loops_accepted: int = 0
    loops_rejected: int = 0


@dataclass
class _Station:
    odometry: Pose
    points: Array  # projected wall hits, station frame (N, 2) metres
    grid: OccupancyGrid | None
    own_score: float


class StationGraph:
    """``add`` each station's points and odometry pose; ``poses`` are the optimised ones."""

    def __init__(self, settings: StationGraphSettings | None = None) -> None:
        self.settings = settings or StationGraphSettings()
        st = self.settings
        self.grid_settings = GridSettings(resolution_m=st.resolution_m)
        self.refiner = ScanMatcher(MatchSettings(search_deg=0.0))
        self.search = LoopSearch(
            self.refiner,
            window_m=st.loop_window_m,
            window_deg=st.loop_window_deg,
            step_deg=st.loop_step_deg,
        )
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.stations: list[_Station] = []
        #: The optimised pose of every station, in the odometry frame of station 1.
        self.poses: list[Pose] = []
        self.stats = StationGraphStats()

    def project(self, points: Sequence[SweepPoint], pose: Pose) -> tuple[Array, Array]:
        """The station's wall hits, projected to the floor, in the frame of ``pose``; and
        the same with neighbouring hits of each sweep row joined (``join_m``), for its grid."""
        st = self.settings
        c, s = math.cos(pose[2]), math.sin(pose[2])
        rows: dict[float, list[tuple[float, float, float]]] = {}
        # In step order: the daemon and replay hand the same points in different orders.
        for p in sorted(points, key=lambda p: p.step):
            if p.ok and st.min_height_m <= p.z_m <= st.max_height_m:
                dx, dy = p.x_m - pose[0], p.y_m - pose[1]
                x, y = c * dx + s * dy, -s * dx + c * dy
                if math.hypot(x, y) <= st.max_range_m:
                    rows.setdefault(p.tilt_deg, []).append((p.pan_deg, x, y))
        hits: list[tuple[float, float]] = []
        joined: list[Array] = []
        for row in rows.values():
            row.sort()
            xy = np.array([(x, y) for _, x, y in row])
            hits.extend(map(tuple, xy))
            joined.append(xy)
            for a, b in itertools.pairwise(xy):
                gap = float(np.hypot(*(b - a)))
                if gap <= st.join_m:
                    n = int(gap / (st.resolution_m / 2))
                    joined.append(a + (b - a) * (np.arange(1, n + 1)[:, None] / (n + 1)))
        local = np.array(hits, dtype=np.float64).reshape(-1, 2)
        dense = np.concatenate(joined) if joined else local
        return local, dense

    def add(self, points: Sequence[SweepPoint], pose: Pose) -> Pose:
        """Station ``points`` (world frame, from the odometry + compass ``pose`` it stood at)
        into the graph; its optimised pose (all of :attr:`poses` are re-solved)."""
        st = self.settings
        local, dense = self.project(points, pose)
        grid = None
        own = 0.0
        if len(local) >= st.min_points:
            grid = OccupancyGrid(self.grid_settings)
            insert_scan(grid, dense, np.hypot(dense[:, 0], dense[:, 1]), (0.0, 0.0, 0.0), (0, 0))
            own = self.refiner.match(grid, local, (0.0, 0.0, 0.0)).score
        i = len(self.stations)
        self.stations.append(_Station(pose, local, grid, own))
        self.stats.stations += 1
        if i == 0:
            prior = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-4, 1e-4, 1e-5]))
            self.graph.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(*pose), prior))
            self.values.insert(0, gtsam.Pose2(*pose))
            self.poses = [pose]
            return pose
        last = self.stations[i - 1]
        driven = relative(last.odometry, pose)
        d = math.hypot(driven[0], driven[1])
        a0, a1, r0, r1 = st.odometry_sigma
        self._between(i - 1, i, driven, (a0 + a1 * d, math.radians(r0 + r1 * d)))
        guess = compose(self.poses[-1], driven)
        self.values.insert(i, gtsam.Pose2(*guess))
        if st.compass_sigma_deg is not None:
            heading = gtsam.noiseModel.Diagonal.Sigmas(
                np.array([1e3, 1e3, math.radians(st.compass_sigma_deg)])
            )
            self.graph.add(gtsam.PriorFactorPose2(i, gtsam.Pose2(*pose), heading))
        if grid is not None and last.grid is not None:
            found = self.refiner.match(last.grid, local, driven)
            if found.score >= st.match_min_score:
                sm, sdeg = st.match_sigma
                self._between(i - 1, i, found.pose, (sm, math.radians(sdeg)), st.loop_kernel)
                self.stats.cloud_matches += 1
        if grid is not None:
            self._close_loops(i, guess)
        result = gtsam.LevenbergMarquardtOptimizer(self.graph, self.values).optimize()
        self.values = result
        self.poses = [_pose(result.atPose2(j)) for j in range(i + 1)]
        return self.poses[-1]

    def _between(
        self, a: int, b: int, measured: Pose, sigma: tuple[float, float], kernel: float = 0.0
    ) -> None:
        noise: Any = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma[0], sigma[0], sigma[1]]))
        if kernel:
            noise = gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Cauchy.Create(kernel), noise
            )
        self.graph.add(gtsam.BetweenFactorPose2(a, b, gtsam.Pose2(*measured), noise))

    def _close_loops(self, i: int, here: Pose) -> None:
        st = self.settings
        new = self.stations[i]
        for j, old in enumerate(self.stations[: i - 1]):
            there = self.poses[j]
            if old.grid is None or math.hypot(here[0] - there[0], here[1] - there[1]) > (
                st.loop_radius_m
            ):
                continue
            needed = max(st.loop_min_score, st.loop_score_share * old.own_score)
            found = self.search.find(old.grid, new.points, relative(there, here), needed)
            if found is None:
                self.stats.loops_rejected += 1
                continue
            sm, sdeg = st.loop_sigma
            self._between(j, i, found, (sm, math.radians(sdeg)), st.loop_kernel)
            self.stats.loops_accepted += 1

    def corrections(self) -> dict[int, Pose]:
        """Per station (1-based, as :attr:`SweepPoint.station`): the rigid move from its
        odometry pose to its optimised one, in the world frame (x, y, yaw)."""
        return {
            i + 1: correction(s.odometry, opt)
            for i, (s, opt) in enumerate(zip(self.stations, self.poses, strict=True))
        }


def _pose(p: Any) -> Pose:
    return (float(p.x()), float(p.y()), float(p.theta()))
