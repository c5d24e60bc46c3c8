"""Typed messages between services: frozen dataclasses, units in the names."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SweepPoint:
    """One sweep step: everything needed to re-derive its point.

    ``range_m`` is the filtered range (None when the step failed: ``failed`` says why);
    ``x_m, y_m, z_m`` the point in the local world frame (x east, y north, z up);
    ``pose_*`` the robot's pose at the middle of the step's samples.
    """

    stamp_ns: int
    station: int
    step: int
    pan_deg: float
    tilt_deg: float
    samples_m: tuple[float, ...]
    range_m: float | None
    x_m: float
    y_m: float
    z_m: float
    pose_x_m: float
    pose_y_m: float
    pose_yaw_rad: float
    first_sample_ns: int = 0
    last_sample_ns: int = 0
    failed: str = ""
    #: Which measurement of this step it is (a motion rewind measures a step again).
    attempt: int = 1

    @property
    def ok(self) -> bool:
        return self.range_m is not None
