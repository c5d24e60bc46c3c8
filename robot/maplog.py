"""``robotd map LOG``: map a recorded 2D lidar log and write the map files.

BreezySLAM ``.dat`` and CARMEN ``.log`` / ``.log.gz`` are read (services/mapping/logs.py).
Odometry in the log is the first guess of each scan's pose unless ``--no-odometry`` (for
exp2, whose wheels slip: its odometry turns 79 degrees where the map turns about half).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from services.mapping.files import write_map
from services.mapping.grid import GridSettings
from services.mapping.logs import detect, read_log
from services.mapping.mapper import Mapper


def map_log(
    log: Path,
    out_dir: Path,
    *,
    odometry: bool = True,
    resolution_m: float = 0.04,
    field: str = "endpoints",
    progress: TextIO | None = None,
) -> dict[str, Any]:
    """Map ``log`` into ``out_dir``; returns a summary (scans, time per scan, final pose)."""
    info = detect(log)
    scans = list(read_log(log))
    if not scans:
        raise ValueError(f"{log}: no scans in the log")
    first = scans[0].reference or (0.0, 0.0, 0.0)
    mapper = Mapper(
        GridSettings(resolution_m=resolution_m, field=field),  # type: ignore[arg-type]
        start=first,
        sensor_offset=info.sensor_offset,
    )
    shown = 0.0
    for i, logged in enumerate(scans, 1):
        mapper.add(logged.scan, logged.odometry if odometry else None)
        now = time.monotonic()
        if progress is not None and (now - shown > 0.2 or i == len(scans)):
            shown = now
            x, y, th = mapper.pose
            progress.write(
                f"\r{log.name}: scan {i}/{len(scans)}  x {x:7.2f} m  y {y:7.2f} m"
                f"  heading {math.degrees(th):7.1f} deg"
            )
            progress.flush()
    if progress is not None:
        progress.write("\n")
    written = write_map(out_dir, mapper.grid, mapper.trajectory.rows())
    seconds = mapper.stats.seconds_array()
    x, y, th = mapper.pose
    return {
        "log": str(log),
        "scans": len(scans),
        "ms_per_scan_median": float(np.median(seconds) * 1e3),
        "ms_per_scan_p95": float(np.percentile(seconds, 95) * 1e3),
        "final_pose": [x, y, math.degrees(th)],
        "grid_cells": list(mapper.grid.shape),
        "files": [str(p) for p in written],
    }


def progress_stream() -> TextIO | None:
    """Progress goes to a terminal only (journald and pipes get the summary alone)."""
    return sys.stderr if sys.stderr.isatty() else None
