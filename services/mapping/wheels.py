"""Wheel odometry as the matcher's first guess: its scale learnt online, its heading trusted.

Two things make raw wheel odometry a poor guess for a scan matcher, and both are measured on
the Freiburg logs (bench/slam.py):

* **Scale.** Wheels that are worn, under-inflated or on carpet report a distance a few per
  cent off, always the same way: the systematic error of Borenstein and Feng's UMBmark. On
  fr079 the matched motion is 0.93-0.94 of the wheels' over the whole log; left as it is, the
  guess is 7 cm off every metre, and on fr079 that alone took ``robotd map`` from 0.041 m to
  0.090 m on the benchmark metric. :class:`WheelCalibration` learns the ratio by least
  squares of the matched translation on the wheels' (sum d.o / sum o.o), forgetting over
  ``horizon_m`` of driving so a change of floor is followed, and clamps it to
  ``scale_limits``. Until ``settle_m`` has been driven the wheels are taken as they are.
* **Heading.** Over one scan period a wheel's heading is good to a small fraction of the turn,
  where the scan matcher's coarse heading search (+-10 degrees, for odometry-free mapping)
  can jump to another wall's alignment in a corridor. With odometry the search is held to
  ``search_floor_deg`` + ``search_per_turn`` x the turn the wheels report, so the match can
  take no heading jump that the odometry and the scan do not both support (issue 13).

Rotation is not rescaled: on fr079 and Intel a learnt rotation scale made the maps worse
(docs/mapping.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

Pose = tuple[float, float, float]


@dataclass(frozen=True)
class WheelSettings:
    """How odometry seeds a match (see the module docstring); distances in metres."""

    horizon_m: float = 20.0
    settle_m: float = 1.0
    scale_limits: tuple[float, float] = (0.8, 1.25)
    search_floor_deg: float = 3.0
    search_per_turn: float = 0.5

    def __post_init__(self) -> None:
        low, high = self.scale_limits
        if not (0.0 < low <= 1.0 <= high and math.isfinite(high)):
            raise ValueError(f"scale_limits must be 0 < low <= 1 <= high, got {self.scale_limits}")
        for name in ("horizon_m", "settle_m", "search_floor_deg", "search_per_turn"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


class WheelCalibration:
    """The wheels' distance scale, learnt from matched motion (``learn``), applied to each
    odometry increment (``correct``); ``search_deg`` bounds the heading search."""

    def __init__(self, settings: WheelSettings | None = None) -> None:
        self.settings = settings or WheelSettings()
        self._matched_dot_wheels = 0.0  # sum of d.o (m^2), forgotten over horizon_m
        self._wheels_squared = 0.0  # sum of o.o (m^2)
        self._driven_m = 0.0

    @property
    def scale(self) -> float:
        """Matched distance per wheel distance (1.0 until ``settle_m`` has been driven)."""
        if self._driven_m < self.settings.settle_m or self._wheels_squared <= 0.0:
            return 1.0
        low, high = self.settings.scale_limits
        return min(high, max(low, self._matched_dot_wheels / self._wheels_squared))

    def correct(self, odometry: Pose) -> Pose:
        """The increment with its translation rescaled (base frame, metres and radians)."""
        s = self.scale
        return (odometry[0] * s, odometry[1] * s, odometry[2])

    def search_deg(self, odometry: Pose) -> float:
        """Half-width (degrees) of the heading search around an odometry-seeded guess."""
        st = self.settings
        return st.search_floor_deg + st.search_per_turn * abs(math.degrees(odometry[2]))

    def learn(self, odometry: Pose, matched: Pose) -> None:
        """Add one scan: the raw increment and the motion the match found (same frame)."""
        d = math.hypot(odometry[0], odometry[1])
        if not (math.isfinite(d) and all(math.isfinite(v) for v in matched)):
            return
        horizon = self.settings.horizon_m
        keep = math.exp(-d / horizon) if horizon > 0.0 else 0.0
        self._matched_dot_wheels = keep * self._matched_dot_wheels + (
            matched[0] * odometry[0] + matched[1] * odometry[1]
        )
        self._wheels_squared = keep * self._wheels_squared + d * d
        self._driven_m += d
