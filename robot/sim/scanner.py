"""A simulated Hokuyo URG-04LX: one horizontal scan of the simulated world at a time.

The sensor model is the URG-04LX's SCIP 2.0 ``PP`` reply: 1024 steps per turn
(0.3516 deg), steps 44-725 measured (682 beams, 239.77 deg), step 384 straight ahead,
600 rpm (10 scans/s; Toda ran at 12), 20-5600 mm. Ranges are whole millimetres;
a beam that meets nothing within 5.6 m reads 0 (the URG's "no return" error code).

Range noise is Gaussian with sigma = max(10 mm, 0.75 % of the range): the data sheet's
+-10 mm up to 1 m and Toda's "about 3 cm at 4 m". ``wall_vibration_m`` moves every wall
along its normal by an independent Gaussian amount on every scan: the "measured position
vibrates" of Toda's experiment 2, the source of the creep it measures. Trunks sway
and leaves scatter as the world defines them (experiment 3).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.urg import UrgParameters
from robot.sim.world import World, directions

Array = np.ndarray[Any, Any]

#: The URG-04LX's geometry and range limits, as its SCIP 2.0 PP reply gives them.
URG = UrgParameters()


def urg_angles() -> Array:
    """Beam angles (radians, counter-clockwise, 0 ahead) of the URG-04LX's 682 steps."""
    return URG.angles()


@dataclass
class SimScanner:
    """A URG-04LX standing at ``pose`` (x, y metres, yaw rad) ``height_m`` above the floor."""

    world: World
    pose: tuple[float, float, float]
    height_m: float = 0.8
    wall_vibration_m: float = 0.0
    noise_floor_m: float = 0.010
    noise_fraction: float = 0.0075
    seed: int = 0

    def __post_init__(self) -> None:
        self.angles = urg_angles()
        self._rng = np.random.default_rng(self.seed)
        self._walls = self.world.walls_at(self.height_m)

    def scan_mm(self, t: float) -> Array:
        """One scan at simulated time ``t``: 682 ranges in whole millimetres (0 = no return)."""
        x, y, yaw = self.pose
        bearings = yaw + self.angles
        d = directions(bearings)
        o = np.broadcast_to(np.array([x, y, self.height_m]), d.shape)
        ranges = self.world.cast(o, d, t, walls=False)
        if len(self._walls):
            ranges = np.minimum(ranges, self._cast_walls(x, y, d[:, :2]))
        finite = np.isfinite(ranges)
        sigma = np.maximum(self.noise_floor_m, self.noise_fraction * np.where(finite, ranges, 0.0))
        noisy = ranges + self._rng.normal(0.0, 1.0, len(ranges)) * np.where(finite, sigma, 0.0)
        mm = np.where(
            np.isfinite(noisy) & (noisy * 1000 >= URG.dmin_mm) & (noisy * 1000 <= URG.dmax_mm),
            np.round(noisy * 1000.0),
            0.0,
        )
        return mm.astype(np.int64)

    def _cast_walls(self, x: float, y: float, d: Array) -> Array:
        w = self._walls
        x0, y0, x1, y1 = (w[:, i][None, :] for i in range(4))
        ex, ey = x1 - x0, y1 - y0
        if self.wall_vibration_m:
            length = np.hypot(ex, ey)
            shift = self._rng.normal(0.0, self.wall_vibration_m, ex.shape)
            nx, ny = -ey / length * shift, ex / length * shift
            x0, y0 = x0 + nx, y0 + ny
        dx, dy = d[:, 0:1], d[:, 1:2]
        denom = dx * ey - dy * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((x0 - x) * ey - (y0 - y) * ex) / denom
            s = ((x0 - x) * dy - (y0 - y) * dx) / denom
        ok = (np.abs(denom) > 1e-12) & (t > 1e-9) & (s >= 0) & (s <= 1)
        hits: Array = np.where(ok, t, np.inf).min(axis=1)
        return hits
