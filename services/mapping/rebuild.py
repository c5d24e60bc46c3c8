"""A map rebuilt from keyframe scans at their optimised poses, a slice at a time.

After a loop closure the pose graph rebuilds the front end's map from every keyframe at its
corrected pose. On Intel's lab that is 2,000 keyframes, 1-2.5 s on this machine (0.5-1 ms
a keyframe, most of it per-call overhead), and a robot's mapping cannot stop that long: the
URG sends a scan every 100 ms. So the keyframes go in a few per scan, while the front end
matches against a map of the keyframes nearest the robot (its old map has the place it came
back to twice: ``SlamMapper``); the new map replaces it when complete. Eq. 1 and the
matching pyramid are computed once, at the end (:meth:`OccupancyGrid.deferred_filter`:
the same map as filtering after every scan).
"""

from __future__ import annotations

import contextlib
import copy
from collections import deque
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from services.mapping.grid import GridSettings, OccupancyGrid
from services.mapping.mapper import Pose, insert_scan

Array = np.ndarray[Any, Any]

#: One keyframe: its base-frame points, their ranges (metres) and the base's pose.
Keyframe = tuple[Array, Array, Pose]


class MapRebuild:
    """``extend`` with keyframes, ``step`` a few at a time, ``finish`` for the map.

    ``base`` (copied) holds what is already in, e.g. the retired keyframes' evidence.
    """

    def __init__(
        self,
        settings: GridSettings,
        sensor_offset: tuple[float, float],
        base: OccupancyGrid | None = None,
    ) -> None:
        self.grid = OccupancyGrid(settings) if base is None else copy.deepcopy(base)
        self.sensor_offset = sensor_offset
        self._pending: deque[Keyframe] = deque()
        self._filter = contextlib.ExitStack()
        self._filter.enter_context(self.grid.deferred_filter())

    def extend(self, keyframes: Iterable[Keyframe]) -> None:
        self._pending.extend(keyframes)

    def step(self, count: int) -> bool:
        """Put up to ``count`` keyframes in; True when none is left."""
        for _ in range(min(count, len(self._pending))):
            pts, ranges, pose = self._pending.popleft()
            insert_scan(self.grid, pts, ranges, pose, self.sensor_offset)
        return not self._pending

    def finish(self) -> OccupancyGrid:
        """The rest put in, then Eq. 1 and the pyramid over the whole map: the map."""
        self.step(len(self._pending))
        self._filter.close()
        return self.grid


class KeyframeScans:
    """The keyframes' scans (base-frame points and ranges), kept for rebuilding the map.

    Beyond ``limit`` the oldest goes into a retired map at its pose of then, and only newer
    keyframes move with later closures: memory stays bounded on a robot that drives for
    days (5,000 URG scans are 80 MB).
    """

    def __init__(
        self, settings: GridSettings, sensor_offset: tuple[float, float], limit: int
    ) -> None:
        self.settings = settings
        self.sensor_offset = sensor_offset
        self.limit = limit
        self._scans: list[tuple[Array, Array] | None] = []  # None: retired
        self.retired: OccupancyGrid | None = None
        self.kept_from = 0  # the oldest keyframe whose scan is kept

    def __len__(self) -> int:
        return len(self._scans)

    def __getitem__(self, k: int) -> tuple[Array, Array]:
        kept = self._scans[k]
        if kept is None:
            raise LookupError(f"keyframe {k}'s scan is retired (max_keyframe_scans)")
        return kept

    def append(self, pts: Array, ranges: Array, poses: Sequence[Pose]) -> None:
        """Keep keyframe ``len(self)``'s scan; ``poses``: every keyframe's, optimised."""
        self._scans.append((pts, ranges))
        if len(self._scans) - self.kept_from > self.limit:
            k = self.kept_from
            if self.retired is None:
                self.retired = OccupancyGrid(self.settings)
            insert_scan(self.retired, *self[k], poses[k], self.sensor_offset)
            self._scans[k] = None
            self.kept_from += 1

    def rebuild(self, poses: Sequence[Pose]) -> MapRebuild:
        """A rebuild of the map, every kept keyframe at ``poses``, to step."""
        rebuild = MapRebuild(self.settings, self.sensor_offset, self.retired)
        rebuild.extend((*self[k], poses[k]) for k in range(self.kept_from, len(self._scans)))
        return rebuild

    def rebuild_near(self, poses: Sequence[Pose], k: int, count: int) -> MapRebuild:
        """A map of the ``count`` kept keyframes nearest keyframe ``k`` (in their order)."""
        kept = np.arange(self.kept_from, len(self._scans))
        xy = np.array(poses)[kept, :2]
        distance = np.hypot(*(xy - poses[k][:2]).T)
        near = np.sort(kept[np.argsort(distance, kind="stable")[:count]])
        rebuild = MapRebuild(self.settings, self.sensor_offset)
        rebuild.extend((*self[j], poses[j]) for j in near)
        return rebuild
