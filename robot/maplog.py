"""``robotd map LOG``: map a recorded 2D lidar log and write the map files.

BreezySLAM ``.dat`` and CARMEN ``.log`` / ``.log.gz`` are read (services/mapping/logs.py).
Odometry in the log is the first guess of each scan's pose unless ``--no-odometry`` (for
exp2, whose wheels slip: its odometry turns 79 degrees where the map turns about half).

The mapper is the pose graph (services/mapping/slam.py: the scan matcher's map, loop
closures, GTSAM) where GTSAM is installed (the ``slam`` extra: 64-bit Linux), else the scan
matcher alone; ``--no-loops`` asks for the latter. The files: map.pgm + map.yaml, map.png,
trajectory.csv (the log's own timestamps, the optimised poses) and summary.json.
"""

from __future__ import annotations

import itertools
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from services.export import atomic_write
from services.mapping.files import write_map
from services.mapping.grid import GridSettings
from services.mapping.logs import LogChecks, checked, detect, read_log
from services.mapping.mapper import Mapper
from services.mapping.onboard import graph_available, trajectory_rows


def map_log(
    log: Path,
    out_dir: Path,
    *,
    odometry: bool = True,
    loops: bool = True,
    resolution_m: float = 0.04,
    field: str = "endpoints",
    progress: TextIO | None = None,
) -> dict[str, Any]:
    """Map ``log`` into ``out_dir``; returns the summary it writes to summary.json."""
    info = detect(log)
    checks = LogChecks()
    # Streamed, scan by scan: a log of hours is never held in memory (fr079's 17 minutes
    # would be 36 MB of arrays).
    scans = checked(read_log(log), checks)
    head = next(scans, None)
    if head is None:
        raise ValueError(
            f"{log}: no scans to map ({checks.read} read, {checks.few_returns} with fewer "
            f"than 10 returns, {checks.time_backwards} stamped before earlier scans)"
        )
    first = head.reference or (0.0, 0.0, 0.0)
    grid = GridSettings(resolution_m=resolution_m, field=field)  # type: ignore[arg-type]
    use_graph = loops and graph_available()
    if use_graph:
        from services.mapping.slam import SlamMapper

        mapper: Any = SlamMapper(grid, start=first, sensor_offset=info.sensor_offset)
    else:
        mapper = Mapper(grid, start=first, sensor_offset=info.sensor_offset)
    shown = 0.0
    started = time.perf_counter()
    mapped = 0
    for mapped, logged in enumerate(itertools.chain([head], scans), 1):
        mapper.add(logged.scan, logged.odometry if odometry else None)
        now = time.monotonic()
        if progress is not None and now - shown > 0.2:
            shown = now
            _progress(progress, log, mapped, mapper.pose)
    if progress is not None:
        _progress(progress, log, mapped, mapper.pose)
        progress.write("\n")
    final_s = mapper.finish() if use_graph else 0.0
    wall = time.perf_counter() - started
    if use_graph:
        final_grid = mapper.build_map()
        trajectory = trajectory_rows(mapper)
        seconds = mapper.stats.seconds.array()[:, 0]
        front = mapper.front
        graph = {
            "keyframes": mapper.stats.keyframes,
            "loop_closures_accepted": mapper.stats.loops_accepted,
            "loop_closures_rejected": mapper.stats.loops_rejected,
            "map_rebuilds": mapper.stats.rebuilds,
            "final_optimisation_s": round(final_s, 3),
        }
    else:
        final_grid = mapper.grid
        trajectory = trajectory_rows(mapper)
        seconds = mapper.stats.seconds_array()
        front = mapper
        graph = {}
    written = write_map(out_dir, final_grid, trajectory)
    x, y, th = trajectory[-1][1:]
    summary = {
        "log": str(log),
        "mapper": "pose graph" if use_graph else "scan matcher",
        "odometry": odometry,
        "laser_offset_m": list(info.sensor_offset),
        "scans_read": checks.read,
        "scans_mapped": mapped,
        "skipped": {
            "few_returns": checks.few_returns,
            "time_backwards": checks.time_backwards,
            "odometry_jumps_dropped": checks.odometry_jumps,
        },
        "odometry_overruled_by_scan": front.stats.overruled,
        "scans_found_again": front.stats.recovered,
        "wheel_scale": front.wheels.scale,
        **graph,
        "wall_time_s": wall,
        "ms_per_scan_median": float(np.median(seconds) * 1e3),
        "ms_per_scan_p95": float(np.percentile(seconds, 95) * 1e3),
        "ms_per_scan_p99": float(np.percentile(seconds, 99) * 1e3),
        "ms_per_scan_max": float(np.max(seconds) * 1e3),
        "final_pose": [x, y, math.degrees(th)],
        "grid_cells": list(final_grid.shape),
    }
    summary_path = out_dir / "summary.json"
    summary["files"] = [str(p) for p in [*written, summary_path]]
    atomic_write(summary_path, (json.dumps(summary, indent=1) + "\n").encode())
    return summary


def _progress(out: TextIO, log: Path, mapped: int, pose: tuple[float, float, float]) -> None:
    x, y, th = pose
    out.write(
        f"\r{log.name}: scan {mapped}  x {x:7.2f} m  y {y:7.2f} m  heading {math.degrees(th):7.1f} deg"
    )
    out.flush()


def progress_stream() -> TextIO | None:
    """Progress goes to a terminal only (journald and pipes get the summary alone)."""
    return sys.stderr if sys.stderr.isatty() else None
