"""Loop closure: whether a keyframe's scan is a place an earlier submap has mapped, and where.

A finished submap keeps only its matching pyramid (:class:`FrozenField`). The candidates
for a keyframe are the nearest finished submaps it came back to (:func:`nearest_submaps`),
and a scan is searched against one only if half of it falls on that field at the estimate
(:func:`share_inside`).
:class:`LoopSearch` first refines from the estimate: most revisits are small corrections,
because the front end has matched the old map already. When that does not fit, it runs a
correlative search, as Karto and Cartographer verify closures: every heading in the window,
every whole-cell offset on the coarsest, max-pooled level, nearest-cell lookups. The best
offset of the three best headings is refined, and the best refinement is the answer if it
scores enough.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.mapping.grid import OccupancyGrid
from services.mapping.mapper import Pose, transformed
from services.mapping.matcher import MatchField, ScanMatcher

Array = np.ndarray[Any, Any]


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
    """Keyframes' scans in their first keyframe's frame (rigid, as in Cartographer); the
    grid is frozen to a :class:`FrozenField` when the submap is full."""

    anchor: int  # the keyframe whose frame the grid is in
    grid: OccupancyGrid | FrozenField
    keyframes: list[int] = field(default_factory=list)


def nearest_submaps(
    submaps: list[Submap], poses: list[Pose], k: int, *, full: int, radius_m: float, count: int
) -> list[Submap]:
    """The loop candidates for keyframe ``k`` (``poses``: every keyframe's, optimised): up to
    ``count`` finished submaps (``full`` keyframes) with a keyframe within ``radius_m`` of
    it, nearest first. Not the two newest (still growing), nor one whose last keyframe is
    fewer than ``full`` back: that is the robot's recent past, which the front end's edges
    already hold."""
    here = poses[k]
    found: list[tuple[float, Submap]] = []
    for submap in submaps[:-2]:
        if len(submap.keyframes) < full or k - submap.keyframes[-1] < full:
            continue
        xy = np.array([poses[j][:2] for j in submap.keyframes])
        near = float(np.min(np.hypot(xy[:, 0] - here[0], xy[:, 1] - here[1])))
        if near <= radius_m:
            found.append((near, submap))
    found.sort(key=lambda c: c[0])
    return [submap for _, submap in found[:count]]


def share_inside(field: MatchField, pts: Array, guess: Pose) -> float:
    """The share of ``pts`` (base frame, metres) at ``guess`` (the field's frame) that fall
    on ``field``."""
    if not len(pts):
        return 0.0
    at = transformed(pts, guess)
    wx, wy = at[:, 0] - field.origin[0], at[:, 1] - field.origin[1]
    rows, cols = field.pyramid[0].shape
    inside = (wx >= 0) & (wy >= 0) & (wx < cols * field.resolution)
    inside &= wy < rows * field.resolution
    return float(inside.mean())


class LoopSearch:
    """Finds where a scan fits a submap, within +-``window_m`` and +-``window_deg`` of the
    estimate (headings every ``step_deg``), using ``refiner`` (no heading search of its own)
    for the refinements; ``beams`` is how many of the scan's points the search scores."""

    def __init__(
        self,
        refiner: ScanMatcher,
        *,
        window_m: float,
        window_deg: float,
        step_deg: float,
        beams: int = 120,
    ) -> None:
        self.refiner = refiner
        self.window_m, self.window_deg, self.step_deg = window_m, window_deg, step_deg
        self.beams = beams

    def find(self, field: MatchField, pts: Array, guess: Pose, needed: float) -> Pose | None:
        """``pts`` matched around ``guess`` (the field's frame): the pose if its refined
        score reaches ``needed``, else None."""
        direct = self.refiner.match(field, pts, guess)
        if direct.score >= needed:
            return direct.pose
        winner: tuple[float, Pose] | None = None
        for candidate in self.candidates(field, pts, guess)[:3]:
            refined = self.refiner.match(field, pts, candidate)
            if winner is None or refined.score > winner[0]:
                winner = (refined.score, refined.pose)
        if winner is None or winner[0] < needed or self._at_edge(field, guess, winner[1]):
            return None
        return winner[1]

    def _at_edge(self, field: MatchField, guess: Pose, found: Pose) -> bool:
        """Whether ``found`` lies on the search window's edge or beyond it (within one
        coarse cell of it): there the best fit is no maximum the search has seen round, and
        in a place that repeats itself it is a false one. Round a pillar, one lap's first
        closure was taken 2 m off, at the window's corner. (A direct match from the guess
        that fits is taken as it is: it is the nearest fit, not the window's best.)"""
        margin = field.resolution * (1 << (field.levels - 1))
        dth = abs(math.degrees(math.remainder(found[2] - guess[2], math.tau)))
        return (
            max(abs(found[0] - guess[0]), abs(found[1] - guess[1])) > self.window_m - margin
            or dth > self.window_deg - self.step_deg / 2
        )

    def candidates(self, field: MatchField, pts: Array, guess: Pose) -> list[Pose]:
        """Each heading's best whole-cell offset on the coarsest level, best heading first."""
        level = field.levels - 1
        cell = field.resolution * (1 << level)
        sub = pts[:: max(1, len(pts) // self.beams)]
        n = int(self.window_m / cell)
        offsets = np.arange(-n, n + 1)
        headings = np.radians(np.arange(-self.window_deg, self.window_deg + 1e-9, self.step_deg))
        # Every heading's beams at their nearest cell, then every offset of the window as one
        # gather from the field padded by its edge values: the same as clamping each shifted
        # cell to the field, with a cell clamped to n + 1 outside and shifted n further.
        pad = 2 * n + 1
        padded = np.pad(np.asarray(field.pyramid[level], dtype=np.float32), pad, mode="edge")
        width = padded.shape[1]
        rows, cols = field.pyramid[level].shape
        th = guess[2] + headings[:, None]
        c, s = np.cos(th), np.sin(th)
        wx = c * sub[:, 0] - s * sub[:, 1] + guess[0]
        wy = s * sub[:, 0] + c * sub[:, 1] + guess[1]
        u = np.clip(np.floor((wx - field.origin[0]) / cell), -n - 1, cols + n).astype(np.intp)
        v = np.clip(np.floor((wy - field.origin[1]) / cell), -n - 1, rows + n).astype(np.intp)
        base = (v + pad) * width + (u + pad)  # (headings, beams)
        shifts = (offsets[:, None] * width + offsets[None, :]).ravel()  # row-major: (dy, dx)
        # The mean as numpy takes it of a float16 field (summed in float32, rounded back to
        # float16), so ties between offsets fall the same way, in a third of the time.
        total = np.add.reduce(padded.ravel()[base[:, None, :] + shifts[None, :, None]], axis=2)
        scores = (total / np.float32(len(sub))).astype(field.pyramid[level].dtype)
        picks = np.argmax(scores, axis=1)
        found = [
            (
                float(scores[h, i]),
                (
                    guess[0] + offsets[i % len(offsets)] * cell,
                    guess[1] + offsets[i // len(offsets)] * cell,
                    guess[2] + float(headings[h]),
                ),
            )
            for h, i in enumerate(picks)
        ]
        found.sort(key=lambda b: -b[0])
        return [pose for _, pose in found]
