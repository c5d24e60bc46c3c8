"""Toda experiments 2 and 3 in the simulator: does a static lidar's pose creep?

A URG-04LX model (682 beams, 240 deg, 12 scans/s as in the paper) stands still in the
``room`` scenario (walls vibrating by about the sensor's noise) or among the swaying,
leafy ``trees``. The pose error dx, dy, dtheta against the true, constant pose is printed
over time and at the end, for each variant:

* ``paper``: Toda's loop as the paper measures it, every scan matched and then added to the
  map at its matched pose; Eq. 1 lateral inhibition, free space carved to the range;
* ``paper-no-li``: the same without lateral inhibition (the paper's control);
* ``robotd``: robotd's mapper as ``robotd map`` runs it (Eq. 1, free space stopped
  ``free_stop_m`` short of the range, keyframes and the standing hold of
  ``services.mapping.mapper.StillSettings``);
* ``robotd-no-li``: the same without lateral inhibition.

Defaults are the paper's durations: one hour (43,200 scans) in the room, 38 minutes
(27,360) among the trees. ``--scans`` sets a shorter run (CI runs a short form through
tests/test_drift.py). Prints a table and, with ``--json``, the figures as JSON.

    python bench/drift.py                       # both scenarios, all variants, full length
    python bench/drift.py --scenario room --scans 3000 --variants robotd paper
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from robot.sim.scanner import SimScanner, urg_angles
from robot.sim.scenarios import scenario
from services.mapping.grid import GridSettings
from services.mapping.mapper import EVERY_SCAN, Mapper, Pose, Scan
from services.mapping.matcher import MatchSettings

SCANS_PER_S = 12.0
FULL_SCANS = {"room": 43_200, "trees": 27_360}

#: Where the lidar stands: off-centre and turned, so that nothing cancels by symmetry.
STANDS = {
    "room": ((1.6, 1.2, math.radians(15.0)), 0.8),  # pose, height (metres)
    "trees": ((5.0, 3.0, math.radians(10.0)), 0.6),  # below the 0.8 m fence top
}

VARIANTS: dict[str, GridSettings] = {
    "paper": GridSettings(field="occupancy", inhibition="eq1", free_stop_m=0.0),
    "paper-no-li": GridSettings(field="occupancy", inhibition="none", free_stop_m=0.0),
    "robotd": GridSettings(field="endpoints", inhibition="eq1"),
    "robotd-no-li": GridSettings(field="endpoints", inhibition="none"),
}
#: The ``paper`` variants measure Toda's loop itself: every scan into the map at its matched
#: pose (``EVERY_SCAN``), each match pulled toward the prediction (weights per m^2 and rad^2:
#: 20 and 80 squared), the prediction's velocity smoothed (gain 0.1), ten seconds of start-up
#: scans at the origin and two final bicubic iterations, as this bench ran it before robotd's
#: mapper learnt to stand still. The ``robotd`` variants use the mapper exactly as ``robotd
#: map`` does (its defaults: keyframes and the hold of ``StillSettings``), so the figures
#: here are the figures of the command.
PAPER_MATCH = MatchSettings(prior_weight_xy=400.0, prior_weight_theta=6400.0, bicubic_iterations=2)
PAPER_VELOCITY_GAIN = 0.1
PAPER_SETTLE_SCANS = 120


def make_mapper(variant: str, start: Pose, grid: GridSettings | None = None) -> Mapper:
    """The mapper of one variant, standing at ``start``."""
    settings = grid or VARIANTS[variant]
    if variant.startswith("paper"):
        return Mapper(
            settings, PAPER_MATCH, start=start, settle_scans=PAPER_SETTLE_SCANS,
            velocity_gain=PAPER_VELOCITY_GAIN, still=EVERY_SCAN,
        )  # fmt: skip
    return Mapper(settings, start=start)


@dataclass
class DriftRun:
    scenario: str
    variant: str
    scans: int
    minutes: float
    inhibition: str
    free_stop_m: float
    #: (scan, dx m, dy m, dtheta deg) at each report point.
    series: list[tuple[int, float, float, float]] = field(default_factory=list)
    dx_m: float = 0.0
    dy_m: float = 0.0
    dtheta_deg: float = 0.0
    max_abs_dxy_m: float = 0.0
    max_abs_dtheta_deg: float = 0.0
    ms_per_scan_median: float = 0.0
    #: Mean error over the last 120 scans (10 s): the drift without one scan's jitter.
    mean_last_10s: tuple[float, float, float] = (0.0, 0.0, 0.0)


def run(
    name: str,
    variant: str,
    scans: int,
    *,
    seed: int = 0,
    reports: int = 12,
    settings: GridSettings | None = None,
    start_shift_m: tuple[float, float] = (0.0, 0.0),
) -> DriftRun:
    """One static-lidar run; returns the pose error series and the final error.

    ``start_shift_m`` moves the mapper's start (and so the grid) against the world: the
    error is then measured from the moved start, where the mapper believes it stands."""
    grid = settings or VARIANTS[variant]
    scene = scenario(name, seed)
    truth, height = STANDS[name]
    pose = (truth[0] + start_shift_m[0], truth[1] + start_shift_m[1], truth[2])
    # Each wall's measured position moves by an independent 5 mm (sd) every scan, on top of
    # the per-beam noise of 10 mm or 0.75 % of the range: "about the sensor's noise".
    vibration = 0.005 if name == "room" else 0.0
    scanner = SimScanner(scene.world, truth, height, wall_vibration_m=vibration, seed=seed)
    mapper = make_mapper(variant, pose, grid)
    angles = urg_angles()
    result = DriftRun(
        name, variant, scans, scans / SCANS_PER_S / 60.0, grid.inhibition, grid.free_stop_m
    )
    every = max(1, scans // reports)
    tail: list[tuple[float, float, float]] = []
    worst_xy = worst_th = 0.0
    for k in range(scans):
        t = k / SCANS_PER_S
        ranges = scanner.scan_mm(t) / 1000.0
        x, y, th = mapper.add(Scan(ranges, angles, t))
        dx, dy = x - pose[0], y - pose[1]
        dth = math.degrees(math.atan2(math.sin(th - pose[2]), math.cos(th - pose[2])))
        if k >= scans - 120:
            tail.append((dx, dy, dth))
        worst_xy = max(worst_xy, abs(dx), abs(dy))
        worst_th = max(worst_th, abs(dth))
        if (k + 1) % every == 0 or k + 1 == scans:
            result.series.append((k + 1, dx, dy, dth))
    result.dx_m, result.dy_m, result.dtheta_deg = result.series[-1][1:]
    result.max_abs_dxy_m, result.max_abs_dtheta_deg = worst_xy, worst_th
    result.ms_per_scan_median = float(np.median(mapper.stats.seconds_array()) * 1e3)
    mean = np.mean(np.array(tail), axis=0)
    result.mean_last_10s = (float(mean[0]), float(mean[1]), float(mean[2]))
    return result


def table(runs: list[DriftRun]) -> str:
    lines = [
        f"{'scenario':8} {'variant':13} {'scans':>6} {'min':>5} {'dx cm':>8} {'dy cm':>8}"
        f" {'dth deg':>8} {'max|dxy| cm':>11} {'max|dth|':>8} {'ms/scan':>7}"
        f"  {'last 10 s mean: dx cm, dy cm, dth deg':>38}"
    ]
    for r in runs:
        lines.append(
            f"{r.scenario:8} {r.variant:13} {r.scans:6d} {r.minutes:5.1f} {r.dx_m * 100:8.2f}"
            f" {r.dy_m * 100:8.2f} {r.dtheta_deg:8.3f} {r.max_abs_dxy_m * 100:11.2f}"
            f" {r.max_abs_dtheta_deg:8.3f} {r.ms_per_scan_median:7.2f}"
            f"  {r.mean_last_10s[0] * 100:12.2f} {r.mean_last_10s[1] * 100:8.2f}"
            f" {r.mean_last_10s[2]:8.3f}"
        )
    return "\n".join(lines)


def series_table(r: DriftRun) -> str:
    lines = [f"{r.scenario} / {r.variant}:  scan   time s    dx cm    dy cm   dth deg"]
    for k, dx, dy, dth in r.series:
        lines.append(
            f"{'':>22}{k:6d} {k / SCANS_PER_S:8.0f} {dx * 100:8.2f} {dy * 100:8.2f} {dth:9.3f}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", choices=("room", "trees", "both"), default="both")
    parser.add_argument("--scans", type=int, help="scans per run (default: the paper's length)")
    parser.add_argument("--variants", nargs="+", choices=sorted(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--shift-cm", type=float, nargs=2, default=(0.0, 0.0), metavar=("DX", "DY"),
        help="move the mapper's start (and grid) by this much against the world",
    )  # fmt: skip
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args(argv)
    names = ("room", "trees") if args.scenario == "both" else (args.scenario,)
    runs: list[DriftRun] = []
    for name in names:
        for variant in args.variants:
            started = time.perf_counter()
            shift = (args.shift_cm[0] / 100.0, args.shift_cm[1] / 100.0)
            r = run(name, variant, args.scans or FULL_SCANS[name], seed=args.seed,
                    start_shift_m=shift)  # fmt: skip
            runs.append(r)
            print(series_table(r), flush=True)
            print(f"  ({time.perf_counter() - started:.0f} s wall)\n", flush=True)
    print(table(runs))
    figures: dict[str, Any] = {"runs": [asdict(r) for r in runs]}
    print(
        json.dumps({"runs": [{k: v for k, v in asdict(r).items() if k != "series"} for r in runs]})
    )
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
