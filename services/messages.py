"""Typed messages between services: frozen dataclasses, units in the names."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class FailureKind(Enum):
    """Why a sweep step has no range: the two cases the sweep treats differently."""

    #: The LIDAR answered but measured nothing usable (the sky, a black or glancing
    #: target, an unhealthy return): a fact about the scene, the sweep goes on.
    NOTHING_SEEN = "nothing seen"
    #: The LIDAR did not answer (bus errors, a busy bit that never cleared): after a run of
    #: these the sweep counts it gone and probes it until it answers.
    LIDAR_SILENT = "lidar silent"


@dataclass(frozen=True, slots=True)
class StepFailure:
    """A failed step: what kind of failure, and the text logged and recorded for it."""

    kind: FailureKind
    text: str

    @property
    def lidar_silent(self) -> bool:
        return self.kind is FailureKind.LIDAR_SILENT


@dataclass(frozen=True, kw_only=True)
class SweepPoint:
    """One sweep step: everything needed to re-derive its point.

    ``range_m`` is the filtered range (None when the step failed: ``failure`` says why);
    ``x_m, y_m, z_m`` the point in the local world frame (x east, y north, z up);
    ``pose_*`` the robot's pose at the middle of the step's samples. Built by keyword
    (:func:`services.sweep.step_point` builds the sweep's and replay's).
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
    failure: StepFailure | None = None
    #: Which measurement of this step it is (a motion rewind measures a step again).
    attempt: int = 1

    @property
    def ok(self) -> bool:
        return self.range_m is not None

    @property
    def failed(self) -> str:
        """Why the step failed, as logged and recorded ("" for a measured step)."""
        return self.failure.text if self.failure is not None else ""
