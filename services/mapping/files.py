"""The 2D map's files, each written atomically:

* ``map.pgm`` + ``map.yaml``: ROS map_server format, as ``map_saver`` writes it: binary P5,
  top row first (highest y), 254 free, 0 occupied, 205 unknown; the YAML gives ``image``,
  ``resolution`` (m/pixel), ``origin`` (x, y, yaw of the lower-left pixel), ``negate: 0``,
  ``occupied_thresh: 0.65``, ``free_thresh: 0.196``, ``mode: trinary``.
* ``map.png``: the same map in grey levels (dark = occupied) with the path in red.
* ``trajectory.csv``: ``time_s,x_m,y_m,theta_rad`` per scan, the mapper's poses.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services import pictures
from services.export import atomic_write
from services.mapping.grid import OccupancyGrid

Array = np.ndarray[Any, Any]

OCCUPIED_THRESH = 0.65
FREE_THRESH = 0.196
FREE, OCCUPIED, UNKNOWN = 254, 0, 205


def trinary(grid: OccupancyGrid) -> Array:
    """Pixels as map_saver writes them (rows bottom-up, like the grid; flip for the file)."""
    p = grid.probability()
    image = np.full(grid.shape, UNKNOWN, dtype=np.uint8)
    seen = grid.known()
    image[seen & (p < FREE_THRESH)] = FREE
    image[seen & (p > OCCUPIED_THRESH)] = OCCUPIED
    return image


def occupancy_percent(grid: OccupancyGrid) -> Array:
    """Occupancy in percent per cell (uint8 0-100, 255 unknown), rows bottom-up: the
    values a ROS OccupancyGrid or a foxglove.Grid in "map" colour mode expects."""
    percent = np.round(grid.probability() * 100.0).astype(np.uint8)
    percent[~grid.known()] = 255
    return percent


def pgm_bytes(grid: OccupancyGrid) -> bytes:
    rows, cols = grid.shape
    header = f"P5\n# CREATOR: robotd {grid.resolution:.3f} m/pix\n{cols} {rows}\n255\n".encode()
    return header + np.ascontiguousarray(trinary(grid)[::-1]).tobytes()


def yaml_text(grid: OccupancyGrid, image: str = "map.pgm") -> str:
    ox, oy = grid.origin
    return (
        f"image: {image}\n"
        f"resolution: {grid.resolution:.6f}\n"
        f"origin: [{ox:.6f}, {oy:.6f}, 0.0]\n"
        "negate: 0\n"
        f"occupied_thresh: {OCCUPIED_THRESH}\n"
        f"free_thresh: {FREE_THRESH}\n"
        "mode: trinary\n"
    )


#: The map picture's long side at least this many pixels (cells drawn as squares).
PICTURE_MIN_PX = 800


def png_bytes(grid: OccupancyGrid, path_xy: Sequence[tuple[float, float]]) -> bytes:
    """The map as map.pgm classes it (white free, black occupied, grey unknown) with the
    path in red, north up,
    each cell a square of whole pixels so the long side is at least 800 px, with a scale bar
    and the axes."""
    # The PGM's classes exactly (free, occupied, unknown), so the picture shows what a
    # navigation stack reading map.pgm will believe; the path in red on top.
    grey = trinary(grid)
    zoom = max(1, math.ceil(PICTURE_MIN_PX / max(grey.shape)))
    # North up (row 0 at the top), each cell a zoom x zoom square.
    big: Array = np.repeat(np.repeat(grey[::-1], zoom, axis=0), zoom, axis=1).astype(np.uint8)
    image = cv2.cvtColor(big, cv2.COLOR_GRAY2BGR)
    if len(path_xy) >= 2:
        cells = grid.to_cells(np.asarray(path_xy, dtype=np.float64))
        u = cells[:, 0] * zoom
        v = (grey.shape[0] - cells[:, 1]) * zoom
        pts = np.round(np.stack([u, v], axis=1) * 16).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(image, [pts], False, (0, 0, 255), 2, cv2.LINE_AA, 4)
    pictures.scale_bar(image, zoom / grid.resolution)
    pictures.axes(image)
    ok, encoded = cv2.imencode(".png", np.ascontiguousarray(image))
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise RuntimeError("PNG encoding failed")
    return bytes(encoded.tobytes())


def trajectory_csv(trajectory: Sequence[tuple[float, ...]]) -> bytes:
    lines = ["unix_time_s,x_m,y_m,theta_rad"]
    lines += [f"{t:.6f},{x:.5f},{y:.5f},{th:.6f}" for t, x, y, th in trajectory]
    return ("\n".join(lines) + "\n").encode()


def write_map(
    out_dir: Path, grid: OccupancyGrid, trajectory: Sequence[tuple[float, ...]]
) -> list[Path]:
    """Write map.pgm, map.yaml, map.png and trajectory.csv into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {
        "map.pgm": pgm_bytes(grid),
        "map.yaml": yaml_text(grid).encode(),
        "map.png": png_bytes(grid, [(x, y) for _, x, y, _ in trajectory]),
        "trajectory.csv": trajectory_csv(trajectory),
    }
    written = []
    for name, data in files.items():
        atomic_write(out_dir / name, data)
        written.append(out_dir / name)
    return written


def wall_agreement(
    grid: OccupancyGrid, distance_to_walls: Any, *, tolerance_m: float | None = None
) -> dict[str, float]:
    """How well the occupied cells match true surfaces: the fraction of occupied cells
    within ``tolerance_m`` (default 1.5 cells) of a true surface, and their RMS distance."""
    tol = 1.5 * grid.resolution if tolerance_m is None else tolerance_m
    rows, cols = np.nonzero(trinary(grid) == OCCUPIED)
    if not len(rows):
        return {"occupied_cells": 0, "within_tolerance": 0.0, "rms_m": math.nan}
    centres = grid.cell_centres(rows, cols)
    d = np.asarray(distance_to_walls(centres), dtype=np.float64)
    return {
        "occupied_cells": len(d),
        "within_tolerance": float(np.mean(d <= tol)),
        "tolerance_m": tol,
        "rms_m": float(np.sqrt(np.mean(d * d))),
    }
