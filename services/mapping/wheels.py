"""Wheel odometry as the matcher's first guess: its distance scale, learnt online.

Wheels that are worn, under-inflated or on carpet report a distance a few per cent off,
always the same way: the systematic error of Borenstein and Feng's UMBmark. The scan-matched
motion is 0.94 of the wheels' over fr079, and at most 0.8 of them over Intel (their guess
misses the match by 19 cm at the 95th percentile, 16 cm with the learnt scale).
:class:`WheelCalibration` learns the ratio by least squares of the matched translation on
the wheels' (sum d.o / sum o.o), forgetting over ``horizon_m`` of driving so a change of
floor is followed, and clamps it to ``scale_limits``. Until ``settle_m`` has been driven the
wheels are taken as they are. Steps where the scan found the robot going another way than
the wheels say (fr079's report forward while it backs up) are wheel faults, not scale, and
are left out. Rotation is not rescaled: a learnt rotation scale made both logs worse.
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
    #: Whether the scan may overrule the wheels: matched from the last motion too when the
    #: two guesses are more than ``overrule_apart_m`` or ``overrule_apart_deg`` apart, the
    #: better fit kept (``Mapper.add_points``).
    overrule: bool = True
    overrule_apart_m: float = 0.05
    overrule_apart_deg: float = 2.0
    #: ... but only when the scan follows the last within this (seconds): the last motion
    #: predicts the next only over a short gap. Intel's log opens with scans 3.6 s and 1 m
    #: apart, after turns on the spot, where "the last motion" is a turn with no travel.
    overrule_max_gap_s: float = 1.0

    def __post_init__(self) -> None:
        low, high = self.scale_limits
        if not (0.0 < low <= 1.0 <= high and math.isfinite(high)):
            raise ValueError(f"scale_limits must be 0 < low <= 1 <= high, got {self.scale_limits}")
        for name in (
            "horizon_m",
            "settle_m",
            "overrule_apart_m",
            "overrule_apart_deg",
            "overrule_max_gap_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


class WheelCalibration:
    """The wheels' distance scale, learnt from matched motion (``learn``), applied to each
    odometry increment (``correct``)."""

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

    def learn(self, odometry: Pose, matched: Pose) -> None:
        """Add one scan: the raw increment and the motion the match found (same frame)."""
        d = math.hypot(odometry[0], odometry[1])
        if not (math.isfinite(d) and all(math.isfinite(v) for v in matched)):
            return
        m = math.hypot(matched[0], matched[1])
        if d > 0.01 and matched[0] * odometry[0] + matched[1] * odometry[1] < 0.5 * d * m:
            return  # the other way from the wheels: a wheel fault, not their scale
        horizon = self.settings.horizon_m
        keep = math.exp(-d / horizon) if horizon > 0.0 else 0.0
        self._matched_dot_wheels = keep * self._matched_dot_wheels + (
            matched[0] * odometry[0] + matched[1] * odometry[1]
        )
        self._wheels_squared = keep * self._wheels_squared + d * d
        self._driven_m += d
