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
from the optimised keyframes. Every scan's pose is kept relative to its keyframe.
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
from services.mapping.mapper import Mapper, Pose, Scan, base_points, compose, insert_scan, relative
from services.mapping.matcher import MatchField, MatchSettings, ScanMatcher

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
    #: The odometry edge's Cauchy kernel scale (whitened units): wheels that report the
    #: wrong way (fr079's, backing up) are outliers, not evidence.
    odometry_kernel: float = 1.0
    loop_every: int = 3
    #: The nearest this many finished submaps are searched.
    loop_candidates: int = 2
    #: Finished submaps whose keyframes came within this of the robot are searched.
    loop_radius_m: float = 6.0
    loop_window_m: float = 1.5
    loop_window_deg: float = 15.0
    loop_step_deg: float = 1.0
    #: A closure is accepted when its score reaches this share of the score the keyframe
    #: had against its own submap (scores depend on the sensor's noise), and at least
    #: ``loop_min_score``.
    loop_score_share: float = 0.9
    loop_min_score: float = 0.3
    #: A submap is searched only if this share of the scan falls on it at the estimate.
    loop_min_inside: float = 0.5
    #: Loop edge sigmas (m, deg) and the Cauchy kernel's scale (whitened units).
    loop_sigma: tuple[float, float] = (0.05, 1.0)
    loop_kernel: float = 1.0
    #: The front end's map is rebuilt when a closure moves the robot more than this.
    rebuild_m: float = 0.05
    rebuild_deg: float = 0.5


@dataclass
class FrozenField:
    """A finished submap's matching pyramid, cropped to what it saw, in float16: the grid's
    other layers (evidence, the inhibited map, the endpoint counts) are no longer needed, and
    a SICK's 40 m beams make a submap's grid tens of megabytes."""

    levels: int
    pyramid: list[Array]
    resolution: float
    origin: tuple[float, float]

    @classmethod
    def of(cls, grid: OccupancyGrid) -> FrozenField:
        step = 1 << (grid.levels - 1)
        rows, cols = np.nonzero(grid.pyramid[0])
        if not len(rows):
            return cls(grid.levels, [p.astype(np.float16) for p in grid.pyramid],
                       grid.resolution, grid.origin)  # fmt: skip
        # Crop on whole coarsest cells, one of margin, so every level stays aligned.
        r0 = max(0, (int(rows.min()) // step - 1) * step)
        c0 = max(0, (int(cols.min()) // step - 1) * step)
        r1 = (int(rows.max()) // step + 2) * step
        c1 = (int(cols.max()) // step + 2) * step
        pyramid = [
            np.ascontiguousarray(p[r0 >> k : r1 >> k, c0 >> k : c1 >> k], dtype=np.float16)
            for k, p in enumerate(grid.pyramid)
        ]
        origin = (grid.origin[0] + c0 * grid.resolution, grid.origin[1] + r0 * grid.resolution)
        return cls(grid.levels, pyramid, grid.resolution, origin)


@dataclass
class Submap:
    anchor: int  # the keyframe whose frame the grid is in
    grid: OccupancyGrid | FrozenField
    keyframes: list[int] = field(default_factory=list)


@dataclass
class SlamStats:
    scans: int = 0
    keyframes: int = 0
    loops_accepted: int = 0
    loops_rejected: int = 0
    rebuilds: int = 0
    seconds: Thinned = field(default_factory=lambda: Thinned(1, 50_000))


class SlamMapper:
    """``add`` one scan at a time (with the odometry increment since the last, if any)."""

    def __init__(
        self,
        grid: GridSettings | None = None,
        match: MatchSettings | None = None,
        settings: SlamSettings | None = None,
        *,
        start: Pose = (0.0, 0.0, 0.0),
        sensor_offset: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        self.grid_settings = grid or GridSettings()
        self.settings = settings or SlamSettings()
        #: The front end: robotd map's own mapper, every scan against one growing map.
        self.front = Mapper(self.grid_settings, match, start=start, sensor_offset=sensor_offset)
        self.refiner = ScanMatcher(
            MatchSettings(search_deg=0.0)
            if match is None
            else dataclasses.replace(match, search_deg=0.0)
        )
        self.sensor_offset = sensor_offset
        self.stats = SlamStats()
        self.isam = gtsam.ISAM2(gtsam.ISAM2Params())
        #: Keyframe poses: optimised (the graph's frame), and as the front end had them.
        self.estimates: list[Pose] = []
        self.front_poses: list[Pose] = []
        #: Keyframe scans (base-frame points and ranges), for submaps and the final map.
        self.keyframe_points: list[tuple[Array, Array]] = []
        #: Each keyframe's score against its own submap (for judging a closure's).
        self.keyframe_scores: list[float] = []
        self.submaps: list[Submap] = []
        #: Per scan: time, its keyframe and its pose in that keyframe's frame.
        self.scan_poses: list[tuple[float, int, Pose]] = []
        self._odometry_since: Pose = (0.0, 0.0, 0.0)

    @property
    def pose(self) -> Pose:
        """The newest scan's pose in the optimised frame."""
        if not self.scan_poses:
            return self.front.pose
        _, k, rel = self.scan_poses[-1]
        return compose(self.estimates[k], rel)

    def points(self, scan: Scan) -> tuple[Array, Array]:
        return base_points(scan, self.sensor_offset)

    def add(self, scan: Scan, odometry: Pose | None = None) -> Pose:
        started = time.perf_counter()
        front = self.front.add(scan, odometry)
        st = self.settings
        if odometry is not None and st.odometry_edges:
            corrected = self.front.wheels.correct(odometry)
            self._odometry_since = compose(self._odometry_since, corrected)
        if not self.front_poses:
            self._new_keyframe(scan, front, odometry_edge=False)
        else:
            moved = relative(self.front_poses[-1], front)
            if (
                math.hypot(moved[0], moved[1]) >= st.keyframe_m
                or abs(math.degrees(moved[2])) >= st.keyframe_deg
            ):
                self._new_keyframe(
                    scan, front, odometry_edge=odometry is not None and st.odometry_edges
                )
        k = len(self.estimates) - 1
        self.scan_poses.append((scan.time_s, k, relative(self.front_poses[k], self.front.pose)))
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
        self.keyframe_points.append((pts, ranges))
        self.stats.keyframes += 1
        # Submaps: a new one every half submap; each keyframe goes into the two newest.
        if not self.submaps or len(self.submaps[-1].keyframes) >= st.submap_keyframes // 2:
            self.submaps.append(Submap(k, OccupancyGrid(self.grid_settings)))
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
            self._close_loops(k)

    def _estimate(self, k: int) -> Pose:
        p = self.isam.calculateEstimatePose2(k)
        return (p.x(), p.y(), p.theta())

    def _insert(self, submap: Submap, k: int) -> None:
        assert isinstance(submap.grid, OccupancyGrid)  # only unfinished submaps grow
        pts, ranges = self.keyframe_points[k]
        local = relative(self.estimates[submap.anchor], self.estimates[k])
        insert_scan(submap.grid, pts, ranges, local, self.sensor_offset)
        submap.keyframes.append(k)

    # ------------------------------------------------------------------ loop closure

    def _close_loops(self, k: int) -> None:
        st = self.settings
        here = self.estimates[k]
        pts, _ = self.keyframe_points[k]
        if len(pts) < 20:
            return
        candidates = []
        for submap in self.submaps[:-2]:
            if len(submap.keyframes) < st.submap_keyframes:
                continue
            if k - submap.keyframes[-1] < st.submap_keyframes:
                continue  # still the robot's recent past: the front end's edges cover it
            xy = np.array([self.estimates[j][:2] for j in submap.keyframes])
            near = float(np.min(np.hypot(xy[:, 0] - here[0], xy[:, 1] - here[1])))
            if near <= st.loop_radius_m:
                candidates.append((near, submap))
        candidates.sort(key=lambda c: c[0])
        added = False
        for _, submap in candidates[: st.loop_candidates]:
            anchor = self.estimates[submap.anchor]
            guess = relative(anchor, here)
            if self._inside(submap.grid, pts, guess) < st.loop_min_inside:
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
            result = self.isam.calculateEstimate()
            self.estimates = [
                (p.x(), p.y(), p.theta())
                for p in (result.atPose2(j) for j in range(len(self.estimates)))
            ]
            self._follow(k)

    def _follow(self, k: int) -> None:
        """After a closure that moves the robot more than ``rebuild_m`` / ``rebuild_deg``:
        the front end's map is rebuilt from the keyframes at their optimised poses and its
        robot put at the corrected pose (so the place it came back to is matched as mapped).
        A smaller correction stays in the graph alone."""
        st = self.settings
        offset = relative(self.front_poses[k], self.front.pose)
        corrected = compose(self.estimates[k], offset)
        jump = relative(self.front.pose, corrected)
        if (
            math.hypot(jump[0], jump[1]) > st.rebuild_m
            or abs(math.degrees(jump[2])) > st.rebuild_deg
        ):
            self.stats.rebuilds += 1
            # Every keyframe is now where the graph has it, in the front end's frame too.
            self.front_poses = list(self.estimates)
            self.front.relocate(corrected, self.build_map())

    @staticmethod
    def _inside(grid: MatchField, pts: Array, guess: Pose) -> float:
        """The share of ``pts`` at ``guess`` (submap frame) that fall on the submap's field."""
        c, s = math.cos(guess[2]), math.sin(guess[2])
        wx = c * pts[:, 0] - s * pts[:, 1] + guess[0] - grid.origin[0]
        wy = s * pts[:, 0] + c * pts[:, 1] + guess[1] - grid.origin[1]
        rows, cols = grid.pyramid[0].shape
        inside = (wx >= 0) & (wy >= 0) & (wx < cols * grid.resolution)
        inside &= wy < rows * grid.resolution
        return float(inside.mean()) if len(pts) else 0.0

    def _search(
        self, grid: MatchField, pts: Array, guess: Pose, own_score: float = 0.0
    ) -> Pose | None:
        """``pts`` matched around ``guess`` (submap frame): refined from the guess, and when
        that does not fit, by a correlative search; the pose if it scores
        ``loop_score_share`` of ``own_score`` and at least ``loop_min_score``."""
        st = self.settings
        needed = max(st.loop_min_score, st.loop_score_share * own_score)
        # Most revisits are small corrections (the front end matched the old map already):
        # one refinement settles them, and the search is for the robot that drifted.
        direct = self.refiner.match(grid, pts, guess)
        if direct.score >= needed:
            return direct.pose
        level = grid.levels - 1
        cell = grid.resolution * (1 << level)
        field_ = grid.pyramid[level]
        sub = pts[:: max(1, len(pts) // 120)]
        n = int(st.loop_window_m / cell)
        offsets = np.arange(-n, n + 1) * cell
        ox, oy = np.meshgrid(offsets, offsets)
        ox, oy = ox.ravel(), oy.ravel()
        best: list[tuple[float, Pose]] = []
        rows, cols = field_.shape
        headings = np.radians(
            np.arange(-st.loop_window_deg, st.loop_window_deg + 1e-9, st.loop_step_deg)
        )
        for dth in headings:
            th = guess[2] + dth
            c, s = math.cos(th), math.sin(th)
            wx = c * sub[:, 0] - s * sub[:, 1] + guess[0]
            wy = s * sub[:, 0] + c * sub[:, 1] + guess[1]
            # Nearest cell of the max-pooled level: one lookup per beam and offset.
            u = np.floor((wx[None, :] + ox[:, None] - grid.origin[0]) / cell).astype(np.intp)
            v = np.floor((wy[None, :] + oy[:, None] - grid.origin[1]) / cell).astype(np.intp)
            np.clip(u, 0, cols - 1, out=u)
            np.clip(v, 0, rows - 1, out=v)
            scores = field_[v, u].mean(axis=1)
            i = int(np.argmax(scores))
            best.append((float(scores[i]), (guess[0] + ox[i], guess[1] + oy[i], th)))
        best.sort(key=lambda b: -b[0])
        winner: tuple[float, Pose] | None = None
        for _, candidate in best[:3]:
            refined = self.refiner.match(grid, pts, candidate)
            if winner is None or refined.score > winner[0]:
                winner = (refined.score, refined.pose)
        if winner is None or winner[0] < needed:
            return None
        return winner[1]

    # ------------------------------------------------------------------ results

    def trajectory(self) -> Array:
        """(time_s, x, y, yaw) of every scan, on the optimised keyframes."""
        rows = [(t, *compose(self.estimates[k], rel)) for t, k, rel in self.scan_poses]
        return np.array(rows, dtype=np.float64).reshape(-1, 4)

    def build_map(self) -> OccupancyGrid:
        """The whole map from every keyframe at its optimised pose (Eq. 1 in the update)."""
        grid = OccupancyGrid(self.grid_settings)
        for k, (pts, ranges) in enumerate(self.keyframe_points):
            insert_scan(grid, pts, ranges, self.estimates[k], self.sensor_offset)
        return grid
