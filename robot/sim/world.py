"""The simulated world: surfaces, vectorised ray casting, and ground truth.

Everything is in the world frame: x east, y north, z up, metres. Surfaces:

* **walls**: vertical rectangles standing on a floor segment, with a bottom and top height
  (room walls, box sides, pillars);
* **slabs**: horizontal rectangles (floor, ceiling, box tops);
* **trunks**: vertical cylinders that sway: the centre at height z moves by
  ``amplitude (z / height)² sin(2π f t + phase)`` along the wind (Toda experiment 3);
* **leaves**: a noisy annulus around a trunk: a ray crossing it is stopped with a
  probability per metre of canopy, at a random depth (drawn from the world's seeded RNG);
* **person**: a cylinder 0.22 m in radius and 1.7 m tall walking a path.

:meth:`World.cast` takes (N, 3) origins and unit directions and returns the range to the
first surface (inf when none). :meth:`World.distance_to_surfaces` gives each point's
distance to the nearest static surface, for the cloud's RMS error.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

Array = np.ndarray[Any, np.dtype[np.float64]]
_EPS = 1e-9


@dataclass(frozen=True)
class Wall:
    x0: float
    y0: float
    x1: float
    y1: float
    z0: float = 0.0
    z1: float = 2.5


@dataclass(frozen=True)
class Slab:
    x0: float
    x1: float
    y0: float
    y1: float
    z: float


@dataclass(frozen=True)
class Trunk:
    x: float
    y: float
    radius: float
    height: float
    sway_amplitude_m: float = 0.0
    sway_hz: float = 0.5
    phase: float = 0.0
    wind_deg: float = 0.0  # direction the wind blows toward, counter-clockwise from east
    canopy_inner_m: float = 0.0
    canopy_outer_m: float = 0.0
    canopy_z0: float = 0.0
    canopy_density_per_m: float = 0.0


@dataclass(frozen=True)
class Walker:
    """A person walking waypoints at ``speed_m_s``, starting at ``start_s``."""

    waypoints: tuple[tuple[float, float], ...]
    speed_m_s: float = 1.0
    start_s: float | None = None  # None: not yet triggered
    radius: float = 0.22
    height: float = 1.7

    def position(self, t: float) -> tuple[float, float] | None:
        """Where the person is at time ``t``; None before the start or after the last point."""
        if self.start_s is None or t < self.start_s:
            return None
        travelled = (t - self.start_s) * self.speed_m_s
        for (ax, ay), (bx, by) in zip(self.waypoints, self.waypoints[1:], strict=False):
            leg = math.hypot(bx - ax, by - ay)
            if travelled <= leg:
                f = travelled / leg if leg else 0.0
                return ax + f * (bx - ax), ay + f * (by - ay)
            travelled -= leg
        return None

    def moving(self, t: float) -> bool:
        return self.position(t) is not None

    @property
    def duration_s(self) -> float:
        return (
            sum(
                math.hypot(bx - ax, by - ay)
                for (ax, ay), (bx, by) in zip(self.waypoints, self.waypoints[1:], strict=False)
            )
            / self.speed_m_s
        )


def box(x0: float, y0: float, x1: float, y1: float, height: float) -> tuple[list[Wall], list[Slab]]:
    """An axis-aligned box standing on the floor: four walls and a top."""
    walls = [
        Wall(x0, y0, x1, y0, 0.0, height),
        Wall(x1, y0, x1, y1, 0.0, height),
        Wall(x1, y1, x0, y1, 0.0, height),
        Wall(x0, y1, x0, y0, 0.0, height),
    ]
    return walls, [Slab(x0, x1, y0, y1, height)]


@dataclass
class World:
    """Surfaces plus the walkers; ``seed`` drives the leaves' randomness."""

    walls: list[Wall] = field(default_factory=list)
    slabs: list[Slab] = field(default_factory=list)
    trunks: list[Trunk] = field(default_factory=list)
    walkers: list[Walker] = field(default_factory=list)
    seed: int = 0

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._compile()

    def _compile(self) -> None:
        w = np.array(
            [[s.x0, s.y0, s.x1, s.y1, s.z0, s.z1] for s in self.walls], dtype=np.float64
        ).reshape(-1, 6)
        self._w = w
        s = np.array([[b.x0, b.x1, b.y0, b.y1, b.z] for b in self.slabs], dtype=np.float64).reshape(
            -1, 5
        )
        self._s = s

    def add(self, walls: Sequence[Wall] = (), slabs: Sequence[Slab] = ()) -> None:
        self.walls.extend(walls)
        self.slabs.extend(slabs)
        self._compile()

    def walls_at(self, z: float) -> Array:
        """Wall footprints (N, 4: x0 y0 x1 y1, metres) that a horizontal ray at ``z`` meets."""
        w = self._w
        segments: Array = w[(w[:, 4] <= z) & (w[:, 5] >= z)][:, :4].copy()
        return segments

    def is_static(self, t: float) -> bool:
        """True when nothing in the world can change its shape at time ``t``."""
        if any(trunk.sway_amplitude_m or trunk.canopy_density_per_m for trunk in self.trunks):
            return False
        return not any(walker.position(t) is not None for walker in self.walkers)

    # ------------------------------------------------------------------ ray casting

    def cast(
        self,
        origins: Any,
        directions: Any,
        t: float = 0.0,
        *,
        dynamic: bool = True,
        walls: bool = True,
    ) -> Array:
        """Range (metres) along each unit direction to the first surface; inf for none.

        ``dynamic=False`` leaves out the person and the leaves (the static scene);
        ``walls=False`` leaves out the walls (a caller casting them itself, displaced).
        """
        o = np.atleast_2d(np.asarray(origins, dtype=np.float64))
        d = np.atleast_2d(np.asarray(directions, dtype=np.float64))
        best = np.full(max(len(o), len(d)), np.inf)
        if walls and len(self._w):
            best = np.minimum(best, self._cast_walls(o, d))
        if len(self._s):
            best = np.minimum(best, self._cast_slabs(o, d))
        for trunk in self.trunks:
            cx, cy = self._trunk_centre(trunk, t, o[:, 2])
            best = np.minimum(best, cast_cylinder(o, d, cx, cy, trunk.radius, 0.0, trunk.height))
            if dynamic and trunk.canopy_density_per_m > 0:
                best = np.minimum(best, self._cast_leaves(o, d, trunk, cx, cy))
        if dynamic:
            for walker in self.walkers:
                where = walker.position(t)
                if where is not None:
                    best = np.minimum(
                        best,
                        cast_cylinder(o, d, where[0], where[1], walker.radius, 0.0, walker.height),
                    )
        return best

    def _cast_walls(self, o: Array, d: Array) -> Array:
        x0, y0, x1, y1, z0, z1 = (self._w[:, i][None, :] for i in range(6))
        ox, oy, oz = o[:, 0:1], o[:, 1:2], o[:, 2:3]
        dx, dy, dz = d[:, 0:1], d[:, 1:2], d[:, 2:3]
        ex, ey = x1 - x0, y1 - y0
        denom = dx * ey - dy * ex
        # A beam parallel to a wall divides by zero, and a level beam then meets it at
        # inf * 0 in z: NaN, which ``ok`` leaves out.
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((x0 - ox) * ey - (y0 - oy) * ex) / denom
            s = ((x0 - ox) * dy - (y0 - oy) * dx) / denom
            z = oz + t * dz
        ok = (np.abs(denom) > _EPS) & (t > _EPS) & (s >= 0) & (s <= 1) & (z >= z0) & (z <= z1)
        result: Array = np.where(ok, t, np.inf).min(axis=1)
        return result

    def _cast_slabs(self, o: Array, d: Array) -> Array:
        xa, xb, ya, yb, zs = (self._s[:, i][None, :] for i in range(5))
        # A level beam (a URG's) never meets a slab: t is inf or NaN, and so x and y.
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (zs - o[:, 2:3]) / d[:, 2:3]
            x = o[:, 0:1] + t * d[:, 0:1]
            y = o[:, 1:2] + t * d[:, 1:2]
        ok = (t > _EPS) & (x >= xa) & (x <= xb) & (y >= ya) & (y <= yb)
        result: Array = np.where(ok, t, np.inf).min(axis=1)
        return result

    def _trunk_centre(self, trunk: Trunk, t: float, z: Array) -> tuple[Array, Array]:
        if not trunk.sway_amplitude_m:
            return np.full_like(z, trunk.x), np.full_like(z, trunk.y)
        bend = trunk.sway_amplitude_m * np.clip(z / trunk.height, 0.0, 1.0) ** 2
        offset = bend * math.sin(2 * math.pi * trunk.sway_hz * t + trunk.phase)
        wind = math.radians(trunk.wind_deg)
        return trunk.x + offset * math.cos(wind), trunk.y + offset * math.sin(wind)

    def _cast_leaves(self, o: Array, d: Array, trunk: Trunk, cx: Array, cy: Array) -> Array:
        outer = cast_cylinder(o, d, cx, cy, trunk.canopy_outer_m, trunk.canopy_z0, trunk.height)
        inner = cast_cylinder(o, d, cx, cy, trunk.canopy_inner_m, trunk.canopy_z0, trunk.height)
        crossing = np.isfinite(outer)
        entry = np.where(crossing, outer, 0.0)
        path = np.where(
            crossing,
            np.where(np.isfinite(inner), inner, entry + 2 * trunk.canopy_outer_m) - entry,
            0.0,
        )
        p_hit = 1.0 - np.exp(-trunk.canopy_density_per_m * np.clip(path, 0.0, None))
        rolls = self._rng.random(len(o))
        depth = self._rng.random(len(o))
        hit = crossing & (rolls < p_hit)
        result: Array = np.where(hit, entry + depth * np.clip(path, 0.0, None), np.inf)
        return result

    # ------------------------------------------------------------------ ground truth

    def distance_to_surfaces(self, points: Any) -> Array:
        """Each point's distance to the nearest static surface (walls, slabs, trunks at rest)."""
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        best = np.full(len(p), np.inf)
        px, py, pz = p[:, 0:1], p[:, 1:2], p[:, 2:3]
        if len(self._w):
            x0, y0, x1, y1, z0, z1 = (self._w[:, i][None, :] for i in range(6))
            ex, ey = x1 - x0, y1 - y0
            length2 = np.maximum(ex * ex + ey * ey, _EPS)
            s = np.clip(((px - x0) * ex + (py - y0) * ey) / length2, 0.0, 1.0)
            horizontal = np.hypot(px - (x0 + s * ex), py - (y0 + s * ey))
            vertical = np.maximum(np.maximum(z0 - pz, pz - z1), 0.0)
            best = np.minimum(best, np.hypot(horizontal, vertical).min(axis=1))
        if len(self._s):
            xa, xb, ya, yb, zs = (self._s[:, i][None, :] for i in range(5))
            ex = np.maximum(np.maximum(xa - px, px - xb), 0.0)
            ey = np.maximum(np.maximum(ya - py, py - yb), 0.0)
            best = np.minimum(best, np.sqrt(ex * ex + ey * ey + (pz - zs) ** 2).min(axis=1))
        for trunk in self.trunks:
            radial = np.abs(np.hypot(p[:, 0] - trunk.x, p[:, 1] - trunk.y) - trunk.radius)
            above = np.maximum(p[:, 2] - trunk.height, 0.0)
            best = np.minimum(best, np.hypot(radial, above))
        return best


def cast_cylinder(
    o: Array, d: Array, cx: Any, cy: Any, radius: float, z0: float, z1: float
) -> Array:
    """Entry range of rays into a vertical cylinder (inf if they miss it)."""
    fx, fy = o[:, 0] - cx, o[:, 1] - cy
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2.0 * (d[:, 0] * fx + d[:, 1] * fy)
    c = fx * fx + fy * fy - radius * radius
    disc = b * b - 4 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        root = np.sqrt(np.where(disc >= 0, disc, np.nan))
        t = (-b - root) / (2 * a)
    z = o[:, 2] + t * d[:, 2]
    ok = (disc >= 0) & (a > _EPS) & (t > _EPS) & (z >= z0) & (z <= z1)
    result: Array = np.where(ok, t, np.inf)
    return result


def directions(bearing_rad: Any, elevation_rad: Any = 0.0) -> Array:
    """Unit vectors for bearings (counter-clockwise from east) and elevations."""
    b = np.asarray(bearing_rad, dtype=np.float64)
    e = np.asarray(elevation_rad, dtype=np.float64)
    b, e = np.broadcast_arrays(b, e)
    return np.stack([np.cos(e) * np.cos(b), np.cos(e) * np.sin(b), np.sin(e)], axis=-1)
