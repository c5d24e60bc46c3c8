"""One site map from several robots' 2D maps (the fleet's base station).

Each robot sends its map as foxglove.Grid (uint8 occupancy percent, 255 unknown, row 0
south, its origin pose in the robot's own frame). A robot's frame sits in the site frame at
its start pose: configured, or from GPS and the compass, good to decimetres and degrees.
Its heading is measured from its scans (the base station keeps their endpoints): the
direction of the walls they hit, below a cell (:mod:`services.mapping.scan_walls`),
against the first robot's. :func:`register` then searches its position: its walls on the
other robots' walls and theirs on its own, each map on its own cell lattice. The maps are
then summed as log-odds on one site grid: evidence from two robots adds, where one saw a
wall and the other free space the stronger wins, and unknown stays unknown.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from services.foxglove_messages import message_class, quaternion_yaw
from services.mapping.corrections import inverse
from services.mapping.files import FREE_THRESH, OCCUPIED_THRESH
from services.mapping.mapper import Pose, compose, transformed
from services.mapping.scan_walls import wall_direction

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


def decode_grid(payload: bytes) -> RobotMap:
    """A foxglove.Grid as robotd's stream sends it (one uint8 field per cell)."""
    grid = message_class("Grid").FromString(payload)
    cols = grid.column_count
    if cols <= 0 or grid.cell_stride != 1 or len(grid.data) % cols:
        raise ValueError(f"not a one-byte-per-cell grid: {cols} columns, {len(grid.data)} bytes")
    cells = np.frombuffer(grid.data, dtype=np.uint8).reshape(-1, cols)
    yaw = quaternion_yaw(grid.pose.orientation)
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


#: The walls' field width. Matched with a field 10 cm wide (robotd's URG match settings,
#: Gauss-Newton from the configured start), no robot moved east-west from where it was
#: configured: only the pillars' faces' ends say where a strip of the hall lies east-west,
#: and a wide field blurs them away (docs/fleet.md). 2-3 cm is the maps' own scatter.
WALL_SIGMA_M = 0.03
#: How far from the configured start registration searches (each way, east and north): the
#: configured starts are a tape's measurement, 10-20 cm off, and the site frame's own (the
#: first robot's) is as far off again.
SEARCH_M = 0.44
#: How far the second pass (each robot against all the others) searches about its placement.
REFINE_M = 0.12
#: The search's steps: (half-width, step) in metres, each about the best of the one before.
#: The same placements at seeds 0-3 as 2 cm then 5 mm, in 1.7 s for five robots, not 5.9 s.
STEPS = ((SEARCH_M, 0.04), (0.03, 0.01), (0.01, 0.005))
#: A robot's map bends as it drives away from its start (its north end in the hall is 2-5 cm
#: short after 14 m): a wall at distance d from the configured start weighs 1 / (1 + (d/L)^2).
#: Over bench/fleet.py's seeds 0-3, the site map: L 3 or 5 m 89.9 %, 10 m 79.6 %, every wall
#: alike 74.0 % (docs/fleet.md).
BEND_M = 5.0


#: A wall of one map on ground the other map saw through (free, and more than
#: :data:`FREE_MARGIN_M` from its walls: the maps' own scatter is 2-5 cm) scores this much
#: against the match. With walls scoring only where they met walls, a strip slid along the
#: hall's long walls onto its neighbour's ground scored more the more it overlapped: three
#: robots at seed 0, r2 was placed 22 cm west of its true place (score 0.74; 0.98 at the
#: truth). Offline on the same inputs (docs/fleet.md): 0.25 (margin 6 or 10 cm) gives
#: five robots' placements at seeds 0-7 unchanged and three robots' site map 53.0 -> 71.5 %;
#: 0.5 or 1.0 lose up to two points at five robots (seeds 0 and 4), a 4 cm margin one.
FREE_PENALTY = 0.25
FREE_MARGIN_M = 0.10
#: A known cell under this (percent) is free: map_server's free threshold, as map.pgm's.
FREE_PERCENT = round(FREE_THRESH * 100)


@dataclass
class WallField:
    """How near each point of a map is to its walls: exp(-d^2 / 2 sigma^2) of the distance d
    to the nearest cell at :data:`MATCHED_PERCENT` or more; -:data:`FREE_PENALTY` on free
    ground more than :data:`FREE_MARGIN_M` from them, 0 on unknown ground; sampled between
    cell centres bilinearly, so it is smooth below a cell."""

    values: Array
    origin: Pose
    resolution: float

    @classmethod
    def of(cls, robot: RobotMap, sigma_m: float | None = None) -> WallField:
        sigma_m = sigma_m or WALL_SIGMA_M
        walls = (robot.cells >= MATCHED_PERCENT) & (robot.cells != UNKNOWN)
        distance = cv2.distanceTransform((~walls).astype(np.uint8), cv2.DIST_L2, 5)
        distance_m = distance * robot.resolution
        values = np.exp(-(distance_m**2) / (2 * sigma_m**2))
        values[(robot.cells < FREE_PERCENT) & (distance_m > FREE_MARGIN_M)] = -FREE_PENALTY
        return cls(values.astype(np.float32), robot.origin, robot.resolution)

    def sample(self, pts: Array, shifts: Array) -> Array:
        """The field under ``pts`` (N, 2; the site frame) moved by each of ``shifts`` (K, 2):
        (K, N), 0 outside the map."""
        local = transformed(pts, inverse(self.origin))
        c, s = math.cos(self.origin[2]), math.sin(self.origin[2])
        turned = shifts @ np.array([[c, -s], [s, c]])  # the shifts in the map's axes
        at = (local[None, :, :] + turned[:, None, :]) / self.resolution - 0.5
        corner = np.floor(at).astype(np.intp)
        t = (at - corner).astype(np.float32)
        rows, cols = self.values.shape
        inside = ((corner[..., 0] >= 0) & (corner[..., 1] >= 0)
                  & (corner[..., 0] < cols - 1) & (corner[..., 1] < rows - 1))  # fmt: skip
        u = np.where(inside, corner[..., 0], 0)
        v = np.where(inside, corner[..., 1], 0)
        f, tx, ty = self.values, t[..., 0], t[..., 1]
        out: Array = (f[v, u] * (1 - tx) * (1 - ty) + f[v, u + 1] * tx * (1 - ty)
                      + f[v + 1, u] * (1 - tx) * ty + f[v + 1, u + 1] * tx * ty)  # fmt: skip
        return np.where(inside, out, np.float32(0.0))


def register(
    robot: RobotMap,
    others: RobotMap | list[RobotMap],
    guess: Pose,
    *,
    heading: float | None = None,
    search_m: float = SEARCH_M,
) -> tuple[Pose, float]:
    """``robot``'s placement in the site frame, searched about ``guess`` by how well its walls
    and the walls of ``others`` (the site map without it) lie on each other, with its
    heading held at ``heading`` (from its scans' walls, :func:`wall_direction`; else the
    guess's); with the match's score (the mean field under the walls matched, 0-1; 0: too
    little to match).

    Both ways round: the robot's walls on the others' field, and theirs on the robot's. A
    wall that lands on unknown ground scores nothing either way, so a pillar's face the
    others never saw does not pull (it would pull onto the face they saw, 0.6 m away). The
    search is exhaustive on a 4 cm grid over +-``search_m``, then 1 cm and 5 mm about
    the best (:data:`STEPS`): where the maps say little (east-west between two strips), a
    gradient from the guess does not move at all. Ties go to the offset nearest the guess
    (:data:`START_WEIGHT`)."""
    theta = guess[2] if heading is None else heading
    at = (guess[0], guess[1], theta)
    me = _placed(robot, at)
    mine_every = occupied_points(me, MATCHED_PERCENT)  # in the site frame, at the guess
    mine = _thinned(mine_every)
    if len(mine) < 20:
        return guess, 0.0
    # Each other map on its own lattice, not resampled onto the site's: nearest-cell
    # resampling moves a wall by up to half a cell, and the chain of robots drifted by that
    # (1.5 cm a robot, north-south). Both terms in the site frame: the robot's field moves
    # with it, so its field under the others' walls moved by -shift is the robot moved by
    # +shift.
    walls_of = [(k, occupied_points(k, MATCHED_PERCENT))
                for k in ([others] if isinstance(others, RobotMap) else others)]  # fmt: skip
    theirs = [(WallField.of(k), k, pts, _bend_weights(pts, guess))
              for k, every in walls_of if len(pts := _thinned(every)) >= 20]  # fmt: skip
    mine_field, w_mine = WallField.of(me), _bend_weights(mine, guess)

    def overlap(shift: Array) -> float:
        """The weight of the walls, both ways, on the other map's known ground."""
        return sum(float(w_mine @ _known_at(k, mine + shift) + w @ _known_at(me, pts - shift))
                   for _, k, pts, w in theirs)  # fmt: skip

    # Counted on every wall cell, not the thinned ones (a strip's map has 9,000).
    shared = sum(int(_known_at(k, mine_every).sum()) + int(_known_at(me, every).sum())
                 for k, every in walls_of if len(every) >= 20)  # fmt: skip
    if shared < MIN_MATCHED_CELLS:
        return guess, 0.0
    total = float(w_mine.sum()) * len(theirs) + sum(float(w.sum()) for *_, w in theirs)

    def scores(shifts: Array) -> Array:
        s: Array = np.zeros(len(shifts), dtype=np.float64)
        for field, _, pts, w in theirs:
            s += field.sample(mine, shifts) @ w_mine
            s += mine_field.sample(pts, -shifts) @ w
        pull: Array = START_WEIGHT * total * (shifts**2).sum(1)
        return s - pull

    best = np.zeros(2)
    for half, step in ((search_m, STEPS[0][1]), *STEPS[1:]):
        n = round(half / step)
        axis = np.arange(-n, n + 1) * step
        grid = best + np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
        found = scores(grid)
        best = grid[int(np.argmax(found))]
    score = float(found.max()) / (overlap(best) or 1.0)
    return (at[0] + float(best[0]), at[1] + float(best[1]), theta), min(1.0, score)


def _thinned(pts: Array, most: int = 3000) -> Array:
    return pts[:: max(1, -(-len(pts) // most))]


def _placed(robot: RobotMap, at: Pose) -> RobotMap:
    """``robot``'s map with its origin in the site frame, its frame at ``at``."""
    return RobotMap(robot.cells, compose(at, robot.origin), robot.resolution)


def _bend_weights(pts: Array, start: Pose) -> Array:
    d2 = ((pts - np.asarray(start[:2])) ** 2).sum(axis=1)
    weights: Array = (1.0 / (1.0 + d2 / BEND_M**2)).astype(np.float32)
    return weights


#: The pull toward the configured start (per m^2 of offset, per unit of wall weight): only a
#: tie-break, 0.3 m costs 0.27 % of a perfect match. Two maps of a plain corridor say nothing
#: along it, and the guess is kept there.
START_WEIGHT = 0.03


#: Fewer of the robots' walls than this where the other map knows something: nothing to
#: register the robot by.
MIN_MATCHED_CELLS = 50


def _cell_values(robot: RobotMap, pts: Array) -> Array:
    """The cells of ``robot``'s map under ``pts`` (its origin's frame); unknown off the map."""
    local = transformed(pts.astype(np.float64), inverse(robot.origin))
    cells = np.floor(local / robot.resolution).astype(np.intp)
    rows, cols = robot.cells.shape
    inside = (cells[:, 0] >= 0) & (cells[:, 1] >= 0) & (cells[:, 0] < cols) & (cells[:, 1] < rows)
    values = np.full(len(pts), UNKNOWN, dtype=np.uint8)
    values[inside] = robot.cells[cells[inside, 1], cells[inside, 0]]
    return values


def _known_at(site: RobotMap, pts: Array) -> Array:
    """Which of ``pts`` (the site frame) land on a cell of ``site`` that is not unknown."""
    known: Array = _cell_values(site, pts) != UNKNOWN
    return known


#: A match scoring less than this (the mean wall field under the walls matched, their bend
#: weights counted) is not trusted: the robot keeps its configured placement.
MIN_MATCH_SCORE = 0.3


def place(
    maps: dict[str, RobotMap],
    configured: dict[str, Pose],
    order: list[str],
    walls_seen: dict[str, Array] | None = None,
) -> tuple[dict[str, Pose], dict[str, float]]:
    """Every robot's placement in the site frame, and its match's score. Each robot in turn
    is registered against those placed before it (the first in ``order`` as configured; one
    not yet registered is still decimetres off and would pull the match away), then once
    against all the others, within :data:`REFINE_M`. Those registered, and the first, are
    then moved together onto their configured starts on average (:func:`_on_every_start`);
    a robot whose match is not trusted keeps its configured start.

    ``walls_seen``: each robot's scan endpoints on its own map's walls (its frame), from
    which its heading relative to the first robot's is measured (:func:`wall_direction`);
    a robot without them, or whose walls say a heading :data:`HEADING_TRUST_DEG` or more
    from the compass's, keeps its configured heading (the compass's, to about 0.5°, which
    over a 17 m strip is 15 cm)."""
    placed = dict(configured)
    scores: dict[str, float] = {}
    directions = {r: wall_direction(p) for r, p in (walls_seen or {}).items()}
    done = [r for r in order[:1] if r in maps]
    for robot in order[1:]:
        if robot not in maps or robot not in configured or not done:
            continue
        guess, first = configured[robot], done[0]
        heading = None
        mine, theirs = directions.get(robot), directions.get(first)
        if mine is not None and theirs is not None:
            # Walls at direction a in the site frame appear at a - heading in the robot's;
            # the compass says which quarter turn.
            seen = configured[first][2] + theirs - mine
            seen += round((guess[2] - seen) / (math.pi / 2)) * (math.pi / 2)
            if abs(math.remainder(seen - guess[2], math.tau)) <= math.radians(HEADING_TRUST_DEG):
                heading = seen
        rest = [_placed(maps[r], placed[r]) for r in done]
        pose, scores[robot] = register(maps[robot], rest, guess, heading=heading)
        if scores[robot] >= MIN_MATCH_SCORE:
            placed[robot] = pose
        done.append(robot)
    # Then each against all the others, near where it was placed: a robot placed against
    # its western neighbours alone is now held by its eastern ones too.
    for robot in done[1:]:
        if scores.get(robot, 0.0) < MIN_MATCH_SCORE:
            continue
        rest = [_placed(maps[r], placed[r]) for r in done if r != robot]
        pose, score = register(maps[robot], rest, placed[robot], heading=placed[robot][2],
                               search_m=REFINE_M)  # fmt: skip
        if score >= MIN_MATCH_SCORE:
            placed[robot], scores[robot] = pose, score
    return _on_every_start(placed, configured, held_together(done, scores)), scores


def held_together(order: list[str], scores: dict[str, float]) -> list[str]:
    """The robots that :func:`place` holds as one rigid body: the first in ``order`` and
    every other whose match scored :data:`MIN_MATCH_SCORE` or more (the rest stay at their
    configured starts)."""
    return order[:1] + [r for r in order[1:] if scores.get(r, 0.0) >= MIN_MATCH_SCORE]


def _on_every_start(placed: dict[str, Pose], configured: dict[str, Pose],
                    held: list[str]) -> dict[str, Pose]:  # fmt: skip
    """The placements of the robots ``held`` together by their maps moved as one so that,
    on average, they lie on their configured starts: the site frame is where every start
    says (each a tape's 10-20 cm, each heading a compass's few tenths of a degree), not the
    first robot's alone. Turned by the mean of the headings' differences (the starts'
    positions, 5 m apart with 15 cm errors, would say the turn to half a degree), about
    the placements' centroid, then moved onto the configured starts' centroid."""
    if len(held) < 2:
        return placed
    turn = math.atan2(sum(math.sin(configured[r][2] - placed[r][2]) for r in held),
                      sum(math.cos(configured[r][2] - placed[r][2]) for r in held))  # fmt: skip
    centre = np.mean([placed[r][:2] for r in held], axis=0)
    target = np.mean([configured[r][:2] for r in held], axis=0)
    about = (float(target[0]), float(target[1]), turn)
    move = compose(about, (-float(centre[0]), -float(centre[1]), 0.0))
    return {r: compose(move, p) if r in held else p for r, p in placed.items()}


#: A heading from the scans' walls this far or farther from the compass's is not taken: the
#: two robots' walls are not the same walls (a building whose wings meet at an angle), and
#: a compass is good to a degree or two.
HEADING_TRUST_DEG = 3.0


def on_walls(robot: RobotMap, pts: Array) -> Array:
    """Those of ``pts`` (the robot's frame) that land on its own map's walls (cells at
    :data:`MATCHED_PERCENT` or more): a scan's returns from people and clutter left out."""
    value = _cell_values(robot, pts)
    kept: Array = pts[(value >= MATCHED_PERCENT) & (value != UNKNOWN)]
    return kept
