"""One site map from several robots' 2D maps (the fleet's base station).

Each robot sends its map as foxglove.Grid (uint8 occupancy percent, 255 unknown, row 0
south, its origin pose in the robot's own frame). A robot's frame sits in the site frame at
its start pose: configured, or from GPS and the compass, good to decimetres and degrees.
:func:`register` refines it by matching the robot's occupied cells, as a scan, against the
map the others make, with robotd's own matcher (coarse to fine, a heading search). The maps
are then summed as log-odds on one site grid: evidence from two robots adds, where one saw
a wall and the other free space the stronger wins, and unknown stays unknown.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from typing import Any

import cv2
import numpy as np

from services.mapping.files import OCCUPIED_THRESH
from services.mapping.mapper import Pose, compose, transformed
from services.mapping.matcher import MatchSettings, ScanMatcher

Array = np.ndarray[Any, Any]
UNKNOWN = 255
#: A cell this occupied (percent) or more is a wall: map_server's threshold, as map.pgm's.
OCCUPIED_PERCENT = round(OCCUPIED_THRESH * 100)
#: What registration matches: the walls, and the cells a robot's map holds at 50 % beside
#: them (its evidence says occupied, its beams end elsewhere: ``GridSettings.wall_peak``).
#: With the walls alone, one or two cells thin, five robots registered 26-28 cm off.
MATCHED_PERCENT = 50


@dataclass(frozen=True)
class RobotMap:
    """A robot's map: occupancy percent (rows south to north), the pose of cell (0, 0)'s
    corner in the robot's frame, and the cell size in metres."""

    cells: Array
    origin: Pose
    resolution: float


@cache
def _grid_class() -> Any:
    import foxglove.messages
    from google.protobuf import descriptor_pb2, message_factory

    schema = foxglove.messages.Grid.get_schema()
    files = descriptor_pb2.FileDescriptorSet.FromString(schema.data).file
    return message_factory.GetMessages(files)[schema.name]


def decode_grid(payload: bytes) -> RobotMap:
    """A foxglove.Grid as robotd's stream sends it (one uint8 field per cell)."""
    grid = _grid_class().FromString(payload)
    cols = grid.column_count
    if cols <= 0 or grid.cell_stride != 1 or len(grid.data) % cols:
        raise ValueError(f"not a one-byte-per-cell grid: {cols} columns, {len(grid.data)} bytes")
    cells = np.frombuffer(grid.data, dtype=np.uint8).reshape(-1, cols)
    q = grid.pose.orientation
    yaw = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
    return RobotMap(cells, (grid.pose.position.x, grid.pose.position.y, yaw), grid.cell_size.x)


def _log_odds(cells: Array) -> Array:
    p = np.clip(cells.astype(np.float32) / 100.0, 0.02, 0.98)
    odds: Array = np.where(cells == UNKNOWN, 0.0, np.log(p / (1 - p))).astype(np.float32)
    return odds


def occupied_points(robot: RobotMap, threshold: int = OCCUPIED_PERCENT) -> Array:
    """Centres of the cells at or above ``threshold`` percent, in the robot's frame."""
    rows, cols = np.nonzero((robot.cells >= threshold) & (robot.cells != UNKNOWN))
    centres = np.stack(((cols + 0.5) * robot.resolution, (rows + 0.5) * robot.resolution), -1)
    return transformed(centres, robot.origin)


def merge(maps: dict[str, RobotMap], placements: dict[str, Pose], resolution: float) -> RobotMap:
    """The robots' maps summed on one site grid, each at its placement (its frame's pose in
    the site frame); cells no robot knows are unknown."""
    corners = []
    for name, robot in maps.items():
        h, w = robot.cells.shape
        for u, v in ((0, 0), (w, 0), (0, h), (w, h)):
            at = compose(placements[name], compose(robot.origin, (u * robot.resolution,
                                                                  v * robot.resolution, 0.0)))  # fmt: skip
            corners.append(at[:2])
    lo = np.floor(np.min(corners, axis=0) / resolution) * resolution
    hi = np.max(corners, axis=0)
    shape = (math.ceil((hi[1] - lo[1]) / resolution) + 1,
             math.ceil((hi[0] - lo[0]) / resolution) + 1)  # fmt: skip
    total = np.zeros(shape, dtype=np.float32)
    known = np.zeros(shape, dtype=bool)
    for name, robot in maps.items():
        # Site cell (col, row) <- robot cell: the affine from robot cells to site cells.
        x0, y0, th = compose(placements[name], robot.origin)
        k = robot.resolution / resolution
        c, s = math.cos(th) * k, math.sin(th) * k
        tx, ty = (x0 - lo[0]) / resolution, (y0 - lo[1]) / resolution
        affine = np.array([[c, -s, tx], [s, c, ty]], dtype=np.float64)
        size = (shape[1], shape[0])
        total += cv2.warpAffine(_log_odds(robot.cells), affine, size, flags=cv2.INTER_NEAREST)
        seen = (robot.cells != UNKNOWN).astype(np.uint8)
        known |= cv2.warpAffine(seen, affine, size, flags=cv2.INTER_NEAREST).astype(bool)
    percent = np.round(100.0 / (1.0 + np.exp(-total))).astype(np.uint8)
    percent[~known] = UNKNOWN
    return RobotMap(percent, (float(lo[0]), float(lo[1]), 0.0), resolution)


@dataclass
class LikelihoodField:
    """A matching field from occupied cells: exp(-d^2 / 2 sigma^2) of the distance d to the
    nearest, max-pooled into coarser levels (:class:`~services.mapping.matcher.MatchField`).
    Smoother than a map's own endpoint field, so a placement decimetres off still converges
    (Thrun's likelihood field, as Karto's and Cartographer's coarse matching use)."""

    levels: int
    pyramid: list[Array]
    resolution: float
    origin: tuple[float, float]

    @classmethod
    def of(cls, robot: RobotMap, sigma_m: float = 0.1, levels: int = 3) -> LikelihoodField:
        occupied = (robot.cells >= MATCHED_PERCENT) & (robot.cells != UNKNOWN)
        step = 1 << (levels - 1)
        rows, cols = occupied.shape
        # Padded to whole coarse cells with free space: a zero is a wall to the distance
        # transform, and a padding of walls drew every cell near the edge onto it.
        padded = np.ones((-(-rows // step) * step, -(-cols // step) * step), dtype=np.uint8)
        padded[:rows, :cols] = ~occupied
        distance = cv2.distanceTransform(padded, cv2.DIST_L2, 5) * robot.resolution
        field = np.exp(-(distance**2) / (2 * sigma_m**2)).astype(np.float32)
        pyramid = [field]
        for _ in range(1, levels):
            f = pyramid[-1]
            pyramid.append(np.maximum(np.maximum(f[0::2, 0::2], f[0::2, 1::2]),
                                      np.maximum(f[1::2, 0::2], f[1::2, 1::2])))  # fmt: skip
        return cls(levels, pyramid, robot.resolution, (robot.origin[0], robot.origin[1]))


def register(
    robot: RobotMap,
    others: RobotMap,
    guess: Pose,
    *,
    search_deg: float = 0.0,
    heading_sigma_deg: float = 0.5,
    start: Pose | None = None,
) -> tuple[Pose, float]:
    """``robot``'s placement in the site frame, refined from ``guess`` by matching its
    occupied cells to the walls of ``others`` (the site map without it, unrotated); with the
    match's score (the mean likelihood under the cells matched, 0-1; 0: too little to match).

    Only the cells that land, at ``guess``, where the others' map knows something (free or
    occupied) are matched: a wall the others never saw is no evidence of where the robot is.
    Two robots see a pillar from its two sides, each face in the other's unknown, and the
    field would pull each face onto the other (five robots: 15-20 cm off across the hall).
    The robot's frame is the compass's: its heading is held to the guess's within about
    ``heading_sigma_deg`` (a prior), where a chain of matches would let it wander. With
    ``start`` (where the robot was configured to start, a user's measurement), the position
    is pulled toward it by :data:`START_WEIGHT`: where the maps say little (east-west between
    two strips of the hall), the measurement decides."""
    pts = occupied_points(robot, MATCHED_PERCENT)
    if len(pts) < 20 or not np.any(others.cells[others.cells != UNKNOWN] >= MATCHED_PERCENT):
        return guess, 0.0
    pts = pts[:: max(1, len(pts) // 3000)]
    pts = pts[_known_at(others, pts, guess)]
    if len(pts) < MIN_MATCHED_CELLS:
        return guess, 0.0
    field = LikelihoodField.of(others)
    # A heading off by sigma costs as much as a misfit of 0.1 under every cell.
    theta_weight = 0.01 / math.radians(heading_sigma_deg) ** 2
    matcher = ScanMatcher(MatchSettings(iterations=(10, 10, 20), search_deg=search_deg,
                                        prior_weight_theta=theta_weight,
                                        prior_weight_xy=0.0 if start is None else START_WEIGHT))  # fmt: skip
    prior = guess if start is None else (start[0], start[1], guess[2])
    found = matcher.match(field, pts, guess, prior=prior)
    return found.pose, found.score


#: The pull toward the configured start (cost per m^2, per cell matched). Over eleven sets
#: of five simulated robots' maps (bench/fleet.py's seeds 0-3 and seven captured before),
#: the site map within 6 cm: none 71.6 %, 0.01 73.1 %, 0.03 73.9 % (7 sets better by up to
#: 9 points, 4 worse by up to 1.6), 0.05 71.8 % (docs/fleet.md).
START_WEIGHT = 0.03


#: Fewer of a robot's cells than this where the others' map knows something: nothing to
#: register it by.
MIN_MATCHED_CELLS = 50


def _known_at(site: RobotMap, pts: Array, pose: Pose) -> Array:
    """Which of ``pts`` (a robot's frame) land on a cell of ``site`` that is not unknown
    when the robot's frame is at ``pose``."""
    cells = np.floor((transformed(pts, pose) - site.origin[:2]) / site.resolution).astype(np.intp)
    rows, cols = site.cells.shape
    inside = (cells[:, 0] >= 0) & (cells[:, 1] >= 0) & (cells[:, 0] < cols) & (cells[:, 1] < rows)
    known = np.zeros(len(pts), dtype=bool)
    known[inside] = site.cells[cells[inside, 1], cells[inside, 0]] != UNKNOWN
    return known


#: A match scoring less than this (mean likelihood under the robot's walls matched) is not
#: trusted: the robot keeps the placement it had. The simulated fleet's matches score
#: 0.91-0.99 (before only the cells on the others' known ground were matched, every cell
#: counted and r2 of three matched at 0.25, 37 cm off).
MIN_MATCH_SCORE = 0.5


def place(
    maps: dict[str, RobotMap], configured: dict[str, Pose], order: list[str]
) -> tuple[dict[str, Pose], dict[str, float]]:
    """Every robot's placement in the site frame (the first in ``order`` stays as
    configured), and its last match's score. Each robot in turn is registered against those
    placed before it (one not yet registered is still decimetres off and would pull the match
    away), then twice against all the others."""
    placed = dict(configured)
    scores: dict[str, float] = {}

    def registered(robot: str, among: list[str], guess: Pose) -> None:
        rest = merge({r: maps[r] for r in among}, placed, maps[robot].resolution)
        pose, scores[robot] = register(maps[robot], rest, guess, start=configured[robot])
        if scores[robot] >= MIN_MATCH_SCORE:
            placed[robot] = pose

    done = [r for r in order[:1] if r in maps]
    for robot in order[1:]:
        if robot in maps and robot in configured and done:
            registered(robot, done, configured[robot])
            done.append(robot)
    for _ in range(2):
        for robot in done[1:]:
            registered(robot, [r for r in done if r != robot], placed[robot])
    return placed, scores
