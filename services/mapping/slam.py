"""Pose-graph SLAM under the mapper: keyframes, submaps, loop closures, optimised by GTSAM.

The front end is ``robotd map``'s :class:`~services.mapping.mapper.Mapper`, every scan
matched to one growing map. A scan ``keyframe_m`` / ``keyframe_deg`` from the last keyframe
becomes a node, joined to the previous one by the matched motion. Keyframes also go into
submaps (grids in their first keyframe's frame, rigid, as in Cartographer), frozen when full.

Every ``loop_every`` keyframes the finished submaps near the robot are searched for the
newest keyframe's scan: refined from the estimate, and when that does not fit, a correlative
search (every heading and offset in a window, on the coarsest, max-pooled level); accepted
above ``loop_score_share`` of the keyframe's score against its own submap. A closure is an
edge under a Cauchy kernel, so one false closure cannot fold the map; iSAM2 (Kaess et al.
2012) updates the graph. A closure that moves the robot far rebuilds the front end's map
from the optimised keyframes. Every scan's pose is kept relative to its keyframe. When a
log ends, :meth:`SlamMapper.finish` solves every factor at once.

Why one module: the graph, the submaps, the loop search's bookkeeping and the rebuild all
share one keyframe list and one iSAM2; the parts that stand alone are their own modules.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from services.history import Thinned
from services.mapping.grid import GridSettings, OccupancyGrid
from services.mapping.loops import FrozenField, LoopSearch, Submap, nearest_submaps, share_inside
from services.mapping.mapper import Mapper, Pose, Scan, base_points, compose, insert_scan, relative
from services.mapping.matcher import Match, MatchField, MatchSettings, ScanMatcher
from services.mapping.rebuild import KeyframeScans, MapRebuild
from services.mapping.wheels import WheelSettings

Array = np.ndarray[Any, Any]


@dataclass(frozen=True)
class SlamSettings:
    keyframe_m: float = 0.2
    keyframe_deg: float = 5.0
    #: Keyframes per submap; a new submap starts halfway through the last one.
    submap_keyframes: int = 40
    #: Scan-match edge between keyframes, sigmas (metres, degrees).
    match_sigma: tuple[float, float] = (0.02, 0.5)
    #: Odometry edges between keyframes (off: measured, they made both logs worse, docs/mapping.md;
    #: the odometry seeds every front-end match instead, where the scan can overrule it).
    odometry_edges: bool = False
    #: Odometry edge sigmas: floor plus a fraction of the distance driven (m, m/m, deg, deg/m).
    odometry_sigma: tuple[float, float, float, float] = (0.02, 0.1, 1.0, 5.0)
    #: The odometry edge's Cauchy scale (whitened): wheels that report the wrong way
    #: (fr079's, backing up) are outliers, not evidence.
    odometry_kernel: float = 1.0
    loop_every: int = 3
    #: The nearest this many finished submaps are searched.
    loop_candidates: int = 2
    #: Finished submaps whose keyframes came within this of the robot are searched.
    loop_radius_m: float = 6.0
    loop_window_m: float = 1.5
    loop_window_deg: float = 20.0
    loop_step_deg: float = 1.0
    #: A closure is accepted when its score reaches this share of the keyframe's against
    #: its own submap (scores depend on the sensor's noise), and ``loop_min_score``.
    loop_score_share: float = 0.9
    loop_min_score: float = 0.3
    #: A submap is searched only if this share of the scan falls on it at the estimate.
    loop_min_inside: float = 0.5
    #: Loop edge sigmas (m, deg) and the Cauchy kernel's scale (whitened units).
    loop_sigma: tuple[float, float] = (0.05, 1.0)
    loop_kernel: float = 1.0
    #: A front-end match scoring under this share of the recent mean is searched for in the
    #: loop search's window on the front end's map, and moved where it fits this much better.
    recover_below: float = 0.5
    recover_gain: float = 1.2
    #: The front end's map is rebuilt when a closure moves the robot more than this.
    rebuild_m: float = 0.05
    rebuild_deg: float = 0.5
    #: Keyframes put into the rebuilding map per scan (``services/mapping/rebuild.py``).
    rebuild_per_scan: int = 50
    #: Keyframe scans kept for rebuilding the map (:class:`KeyframeScans`: 5,000 are 80 MB).
    max_keyframe_scans: int = 5000
    #: Finished submaps kept for the loop search (a URG's is a few hundred kB); the oldest
    #: beyond are dropped, and places only they mapped are no longer recognised.
    max_submaps: int = 400
    #: Scan poses kept for the trajectory (thinned beyond, :class:`Thinned`).
    max_scan_poses: int = 50_000

    def __post_init__(self) -> None:
        least = {"max_keyframe_scans": 2, "max_submaps": 2, "max_scan_poses": 2}
        for name, low in {**least, "rebuild_per_scan": 1}.items():
            if getattr(self, name) < low:
                raise ValueError(f"{name}: expected at least {low}, got {getattr(self, name)}")
        if not 0.0 <= self.recover_below <= 1.0:  # NaN fails too
            raise ValueError(f"recover_below: expected 0..1, got {self.recover_below}")
        if not 1.0 <= self.recover_gain < math.inf:
            raise ValueError(
                f"recover_gain: expected a finite number >= 1, got {self.recover_gain}"
            )


@dataclass
class SlamStats:
    scans: int = 0
    keyframes: int = 0
    loops_accepted: int = 0
    loops_rejected: int = 0
    rebuilds: int = 0
    seconds: Thinned = field(default_factory=lambda: Thinned(1, 50_000))

    def seconds_array(self) -> Array:
        return self.seconds.array()[:, 0]


class SlamMapper:
    """``add`` one scan at a time (with the odometry increment since the last, if any).

    With ``defer_loops``, the loop search a keyframe is due is left for :meth:`close_loops`
    (the daemon calls it as its own call on the mapping worker, after the scan's).
    """

    def __init__(
        self,
        grid: GridSettings | None = None,
        match: MatchSettings | None = None,
        settings: SlamSettings | None = None,
        *,
        start: Pose = (0.0, 0.0, 0.0),
        sensor_offset: tuple[float, float] = (0.0, 0.0),
        wheels: WheelSettings | None = None,
        defer_loops: bool = False,
    ) -> None:
        self.grid_settings = grid or GridSettings()
        self.settings = settings or SlamSettings()
        #: The front end: robotd map's own mapper, every scan against one growing map.
        self.front = Mapper(
            self.grid_settings, match, start=start, sensor_offset=sensor_offset, wheels=wheels
        )
        self.refiner = ScanMatcher(
            MatchSettings(search_deg=0.0)
            if match is None
            else dataclasses.replace(match, search_deg=0.0)
        )
        self.loop_search = LoopSearch(
            self.refiner,
            window_m=self.settings.loop_window_m,
            window_deg=self.settings.loop_window_deg,
            step_deg=self.settings.loop_step_deg,
        )
        self.sensor_offset = sensor_offset
        self.stats = SlamStats()
        self.front.recover = self._recover
        self.isam = gtsam.ISAM2(gtsam.ISAM2Params())
        #: Keyframe poses: optimised (the graph's frame), and as the front end had them.
        self.estimates: list[Pose] = []
        self.front_poses: list[Pose] = []
        #: Keyframe scans, for submaps, loop searches and rebuilding the map.
        self.keyframe_scans = KeyframeScans(
            self.grid_settings, sensor_offset, self.settings.max_keyframe_scans
        )
        #: Each keyframe's score against its own submap (for judging a closure's).
        self.keyframe_scores: list[float] = []
        self.submaps: list[Submap] = []
        #: Per scan: time, its keyframe and its pose in that keyframe's frame.
        self.scan_poses = Thinned(5, self.settings.max_scan_poses)
        self._odometry_since: Pose = (0.0, 0.0, 0.0)
        self._newest: Pose = (0.0, 0.0, 0.0)  # the newest scan in its keyframe's frame
        self.defer_loops = defer_loops
        #: The keyframe whose loop search is due (deferred), if any.
        self.loop_due: int | None = None
        #: The map being rebuilt after a closure, and the first keyframe it does not have.
        self._rebuild: tuple[MapRebuild, int] | None = None
        self._shown: OccupancyGrid | None = None  # the map shown while one is rebuilt

    @property
    def pose(self) -> Pose:
        """The newest scan's pose in the optimised frame."""
        if not self.estimates:
            return self.front.pose
        return compose(self.estimates[-1], self._newest)

    def points(self, scan: Scan) -> tuple[Array, Array]:
        return base_points(scan, self.sensor_offset)

    @property
    def grid(self) -> OccupancyGrid:
        """The map: the front end's, rebuilt from the optimised keyframes after a closure
        that moved the robot (while a rebuild is under way, the whole map from before it)."""
        return self.front.grid if self._shown is None else self._shown

    def add(
        self,
        scan: Scan,
        odometry: Pose | None = None,
        *,
        insert: bool = True,
        heading: float | None = None,
    ) -> Pose:
        """Map ``scan`` (``odometry``: the increment since the last scan; ``insert`` False:
        matched, not put into the map, as :meth:`Mapper.add`); the scan's optimised pose."""
        started = time.perf_counter()
        front = self.front.add(scan, odometry, insert=insert, heading=heading)
        st = self.settings
        if odometry is not None and st.odometry_edges:
            corrected = self.front.wheels.correct(odometry)
            self._odometry_since = compose(self._odometry_since, corrected)
        if not self.front_poses:
            self._new_keyframe(scan, front, odometry_edge=False)
        elif insert:  # a scan kept out of the map (smeared while turning) is no keyframe
            moved = relative(self.front_poses[-1], front)
            if (
                math.hypot(moved[0], moved[1]) >= st.keyframe_m
                or abs(math.degrees(moved[2])) >= st.keyframe_deg
            ):
                self._new_keyframe(
                    scan, front, odometry_edge=odometry is not None and st.odometry_edges
                )
        k = len(self.estimates) - 1
        self._newest = relative(self.front_poses[k], self.front.pose)
        self.scan_poses.append(scan.time_s, k, *self._newest)
        self._rebuild_step()
        self.stats.scans += 1
        self.stats.seconds.append(time.perf_counter() - started)
        return self.pose

    # ------------------------------------------------------------------ graph

    def _new_keyframe(self, scan: Scan, front: Pose, *, odometry_edge: bool) -> None:
        st = self.settings
        pts, ranges = self.points(scan)
        k = len(self.estimates)
        new = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        if k == 0:
            estimate = front
            prior = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 1e-4]))
            new.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(*front), prior))
        else:
            between = relative(self.front_poses[k - 1], front)
            estimate = compose(self.estimates[k - 1], between)
            sm, sdeg = st.match_sigma
            noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([sm, sm, math.radians(sdeg)]))
            new.add(gtsam.BetweenFactorPose2(k - 1, k, gtsam.Pose2(*between), noise))
            if odometry_edge:
                odo = self._odometry_since
                d = math.hypot(odo[0], odo[1])
                a0, a1, r0, r1 = st.odometry_sigma
                s_xy = a0 + a1 * d
                s_th = math.radians(r0 + r1 * d) + 0.1 * abs(odo[2])
                robust = gtsam.noiseModel.Robust.Create(
                    gtsam.noiseModel.mEstimator.Cauchy.Create(st.odometry_kernel),
                    gtsam.noiseModel.Diagonal.Sigmas(np.array([s_xy, s_xy, s_th])),
                )
                new.add(gtsam.BetweenFactorPose2(k - 1, k, gtsam.Pose2(*odo), robust))
        values.insert(k, gtsam.Pose2(*estimate))
        self._odometry_since = (0.0, 0.0, 0.0)
        self.isam.update(new, values)
        self.estimates.append(self._estimate(k))
        self.front_poses.append(front)
        self.keyframe_scans.append(pts, ranges, self.estimates)
        self.stats.keyframes += 1
        # Submaps: a new one every half submap; each keyframe goes into the two newest.
        if not self.submaps or len(self.submaps[-1].keyframes) >= st.submap_keyframes // 2:
            bare = dataclasses.replace(self.grid_settings, endpoint_means=False)  # the field only
            self.submaps.append(Submap(k, OccupancyGrid(bare)))
            if len(self.submaps) > st.max_submaps:
                del self.submaps[0]
        own = self.submaps[-2] if len(self.submaps) > 1 else self.submaps[-1]
        score = 0.0
        if own.keyframes and len(pts) >= 10:
            local = relative(self.estimates[own.anchor], self.estimates[k])
            score = self.refiner.match(own.grid, pts, local).score
        self.keyframe_scores.append(score)
        for submap in self.submaps[-3:]:
            if len(submap.keyframes) < st.submap_keyframes:
                self._insert(submap, k)
            elif isinstance(submap.grid, OccupancyGrid):
                submap.grid = FrozenField.of(submap.grid)
        if k % st.loop_every == 0 and k > 0:
            if self.defer_loops:
                self.loop_due = k
            else:
                self._close_loops(k)

    def close_loops(self) -> int:
        """Run the deferred loop search, if one is due; the closures it accepted."""
        if self.loop_due is None:
            return 0
        k, self.loop_due = self.loop_due, None
        before = self.stats.loops_accepted
        self._close_loops(k)
        self._rebuild_step()
        return self.stats.loops_accepted - before

    def _estimate(self, k: int) -> Pose:
        p = self.isam.calculateEstimatePose2(k)
        return (p.x(), p.y(), p.theta())

    def _insert(self, submap: Submap, k: int) -> None:
        assert isinstance(submap.grid, OccupancyGrid)  # only unfinished submaps grow
        pts, ranges = self.keyframe_scans[k]
        local = relative(self.estimates[submap.anchor], self.estimates[k])
        insert_scan(submap.grid, pts, ranges, local, self.sensor_offset)
        submap.keyframes.append(k)

    # ------------------------------------------------------------------ loop closure

    def _close_loops(self, k: int) -> None:
        st = self.settings
        here = self.estimates[k]
        pts, _ = self.keyframe_scans[k]
        if len(pts) < 20:
            return
        added = False
        near = nearest_submaps(
            self.submaps,
            self.estimates,
            k,
            full=st.submap_keyframes,
            radius_m=st.loop_radius_m,
            count=st.loop_candidates,
        )
        for submap in near:
            anchor = self.estimates[submap.anchor]
            guess = relative(anchor, here)
            if share_inside(submap.grid, pts, guess) < st.loop_min_inside:
                continue  # the scan sees mostly what this submap never saw: not a candidate
            found = self._search(submap.grid, pts, guess, self.keyframe_scores[k])
            if found is None:
                self.stats.loops_rejected += 1
                continue
            sm, sdeg = st.loop_sigma
            noise = gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Cauchy.Create(st.loop_kernel),
                gtsam.noiseModel.Diagonal.Sigmas(np.array([sm, sm, math.radians(sdeg)])),
            )
            factor = gtsam.BetweenFactorPose2(submap.anchor, k, gtsam.Pose2(*found), noise)
            graph = gtsam.NonlinearFactorGraph()
            graph.add(factor)
            self.isam.update(graph, gtsam.Values())
            self.stats.loops_accepted += 1
            added = True
        if added:
            for _ in range(3):
                self.isam.update()
            self.estimates = self._poses(self.isam.calculateEstimate())
            self._follow(k)

    def _follow(self, k: int) -> None:
        """After a closure that moves the robot more than ``rebuild_m`` / ``rebuild_deg``, the
        front end's map is rebuilt at the optimised poses and its robot put at the corrected
        pose, so the place it came back to is matched as mapped. A long rebuild runs on over
        the next scans, the front end meanwhile on a map of the nearest keyframes."""
        st = self.settings
        offset = relative(self.front_poses[k], self.front.pose)
        corrected = compose(self.estimates[k], offset)
        jump = relative(self.front.pose, corrected)
        if (
            math.hypot(jump[0], jump[1]) > st.rebuild_m
            or abs(math.degrees(jump[2])) > st.rebuild_deg
        ):
            self.stats.rebuilds += 1
            self.front_poses = list(self.estimates)
            scans = self.keyframe_scans
            rebuild = scans.rebuild(self.estimates)
            if len(scans) - scans.kept_from <= st.rebuild_per_scan:
                self._rebuild = self._shown = None
                self.front.relocate(corrected, rebuild.finish())
                return
            self._shown = self.front.grid if self._rebuild is None else self._shown
            self._rebuild = (rebuild, k + 1)
            near = scans.rebuild_near(self.estimates, k, 2 * st.submap_keyframes)
            self.front.relocate(corrected, near.finish())

    def _rebuild_step(self) -> None:
        """The rebuild's next keyframes; once all are in, with those made meanwhile, its map."""
        if self._rebuild is None:
            return
        rebuild, since = self._rebuild
        if not rebuild.step(self.settings.rebuild_per_scan):
            return
        self._rebuild = self._shown = None
        scans = self.keyframe_scans
        rebuild.extend((*scans[j], self.front_poses[j]) for j in range(since, len(scans)))
        self.front.relocate(self.front.pose, rebuild.finish())

    def _recover(
        self, grid: MatchField, pts: Array, pose: Pose, score: float, typical: float
    ) -> Match | None:
        """Where a scan that fits poorly at ``pose`` fits ``recover_gain`` times better in the
        loop search's window on the front end's map, and as well as scans fit of late
        (``recover_below`` of their mean ``typical``), if anywhere."""
        st = self.settings
        if score >= st.recover_below * typical:
            return None
        needed = max(st.recover_gain * score, st.recover_below * typical)
        found = self.loop_search.find(grid, pts, pose, needed)
        return None if found is None else self.refiner.match(grid, pts, found)

    def _search(
        self, grid: MatchField, pts: Array, guess: Pose, own_score: float = 0.0
    ) -> Pose | None:
        """``pts`` matched around ``guess`` (submap frame) by :class:`LoopSearch`: the pose if
        it scores ``loop_score_share`` of ``own_score`` and at least ``loop_min_score``."""
        st = self.settings
        return self.loop_search.find(
            grid, pts, guess, max(st.loop_min_score, st.loop_score_share * own_score)
        )

    # ------------------------------------------------------------------ results

    def finish(self) -> float:
        """The final optimisation when a log ends (Cartographer runs one when a trajectory
        finishes): every factor at once by Levenberg-Marquardt from iSAM2's estimate, which
        relinearises only what moved past its thresholds and on Intel ends up to 0.24 m and
        6 degrees from the optimum (docs/mapping.md). The keyframes move there, so
        :meth:`trajectory` and :meth:`build_map` are the optimum's; the seconds it took."""
        started = time.perf_counter()
        if len(self.estimates) > 1:
            try:
                result = gtsam.LevenbergMarquardtOptimizer(
                    self.isam.getFactorsUnsafe(), self.isam.calculateEstimate()
                ).optimize()
                self.estimates = self._poses(result)
            except RuntimeError:  # an indeterminate system: iSAM2's estimate stands
                pass
        return time.perf_counter() - started

    def _poses(self, values: Any) -> list[Pose]:
        return [(p.x(), p.y(), p.theta())
                for p in (values.atPose2(j) for j in range(len(self.estimates)))]  # fmt: skip

    def trajectory(self) -> Array:
        """(time_s, x, y, yaw) of every scan, on the optimised keyframes."""
        rows = [(t, *compose(self.estimates[int(k)], (x, y, th)))
                for t, k, x, y, th in self.scan_poses.rows()]  # fmt: skip
        return np.array(rows, dtype=np.float64).reshape(-1, 4)

    def build_map(self) -> OccupancyGrid:
        """The whole map from every keyframe at its optimised pose (Eq. 1 in the update)."""
        return self.keyframe_scans.rebuild(self.estimates).finish()
