"""Does a static lidar's pose creep in any room? Toda's static experiment over random worlds.

``bench/drift.py`` runs the simulator's own room and trees. This draws many worlds from a
seed: rectangular rooms, L-shaped corridors, halls with pillars, rooms with clutter, some
with a person walking through; sizes, the world's rotation and the lidar's pose drawn
too, and the start shifted by a random fraction of a cell, so the result cannot depend on
where the grid happens to sit. A static URG-04LX model (682 beams, 1 cm / 0.75 % noise,
12 scans/s) is matched scan by scan through each entry point robotd has:

* ``map``: what ``robotd map`` uses (``Mapper`` with its defaults), which is also what
  ``bench/drift.py``'s ``robotd`` variant uses (one constructor, ``bench.drift.make_mapper``);
* ``live``: the daemon's live URG mapping (``RobotScanMapper``, the odometry + compass pose
  given, here the true, constant one).

For each entry point it reports the distribution over worlds (median, 95th percentile,
worst) of the final |dxy| and |dtheta| and of the largest excursion during the run. Prints
a table and a JSON line. ``--worlds`` and ``--scans`` set the size (an hour is 43,200).

    python bench/drift_worlds.py --worlds 20 --scans 43200 --jobs 2
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import random
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.drift import SCANS_PER_S, make_mapper
from robot.sim.scanner import SimScanner, urg_angles
from robot.sim.world import Trunk, Walker, Wall, World, box
from services.mapping.grid import GridSettings
from services.mapping.mapper import Scan
from services.mapping.onboard import RobotScanMapper

ENTRY_POINTS = ("map", "live")
KINDS = ("room", "corridor", "hall", "clutter")


@dataclass(frozen=True)
class Drawn:
    """One world as drawn: its kind, size, rotation, the lidar's pose and the grid shift."""

    index: int
    kind: str
    size_m: tuple[float, float]
    rotation_deg: float
    pose: tuple[float, float, float]
    grid_shift_m: tuple[float, float]
    walker: bool


def _rotate(walls: list[Wall], angle: float) -> list[Wall]:
    c, s = math.cos(angle), math.sin(angle)
    return [
        Wall(c * w.x0 - s * w.y0, s * w.x0 + c * w.y0, c * w.x1 - s * w.y1, s * w.x1 + c * w.y1,
             w.z0, w.z1)
        for w in walls
    ]  # fmt: skip


def _rectangle(x0: float, y0: float, x1: float, y1: float) -> list[Wall]:
    return [Wall(x0, y0, x1, y0), Wall(x1, y0, x1, y1), Wall(x1, y1, x0, y1), Wall(x0, y1, x0, y0)]


def draw(index: int, seed: int) -> tuple[Drawn, World]:
    """World ``index`` of the series ``seed``, and where the lidar stands in it."""
    rng = random.Random(seed * 1_000_003 + index)
    kind = KINDS[index % len(KINDS)]
    trunks: list[Trunk] = []
    if kind == "corridor":  # an L: a 1.4-2 m wide corridor turning once, a box in it
        w, a, b = rng.uniform(1.4, 2.0), rng.uniform(6.0, 12.0), rng.uniform(4.0, 8.0)
        walls = [Wall(0, 0, a, 0), Wall(a, 0, a, b), Wall(a, b, a - w, b), Wall(a - w, b, a - w, w),
                 Wall(a - w, w, 0, w), Wall(0, w, 0, 0)]  # fmt: skip
        size = (a, b)
        pose = (rng.uniform(1.0, a - w - 1.0), w / 2 + rng.uniform(-0.2, 0.2))
        bx = rng.uniform(0.5, a - w - 1.5)
        walls += box(bx, 0.0, bx + 0.5, 0.4, 1.0)[0]
    elif kind == "hall":  # a big hall with pillars, many beams past 5.6 m
        size = (rng.uniform(12.0, 20.0), rng.uniform(8.0, 14.0))
        walls = _rectangle(0, 0, *size)
        for _ in range(rng.randint(4, 10)):
            px, py = rng.uniform(1.0, size[0] - 1.0), rng.uniform(1.0, size[1] - 1.0)
            trunks.append(Trunk(px, py, rng.uniform(0.15, 0.3), 3.0))
        pose = (rng.uniform(2.0, size[0] - 2.0), rng.uniform(2.0, size[1] - 2.0))
    else:  # a room, bare or cluttered with boxes
        size = (rng.uniform(3.5, 8.0), rng.uniform(3.0, 6.0))
        walls = _rectangle(0, 0, *size)
        if kind == "clutter":
            for _ in range(rng.randint(3, 7)):
                bx, by = rng.uniform(0.3, size[0] - 1.0), rng.uniform(0.3, size[1] - 1.0)
                walls += box(bx, by, bx + rng.uniform(0.3, 0.9), by + rng.uniform(0.3, 0.9), 1.0)[0]
        pose = (rng.uniform(1.0, size[0] - 1.0), rng.uniform(1.0, size[1] - 1.0))
    rotation = math.radians(rng.uniform(-45.0, 45.0))
    walls = _rotate(walls, rotation)
    c, s = math.cos(rotation), math.sin(rotation)
    x, y = c * pose[0] - s * pose[1], s * pose[0] + c * pose[1]
    trunks = [Trunk(c * t.x - s * t.y, s * t.x + c * t.y, t.radius, t.height) for t in trunks]
    walker = rng.random() < 0.3
    walkers = []
    if walker:  # someone crosses 1.5 m in front of the lidar, a minute in, and back
        heading = rotation + rng.uniform(-1.0, 1.0)
        ax, ay = x + 1.5 * math.cos(heading), y + 1.5 * math.sin(heading)
        across = (-math.sin(heading), math.cos(heading))
        walkers.append(
            Walker(
                ((ax - across[0], ay - across[1]), (ax + across[0], ay + across[1]),
                 (ax - across[0], ay - across[1])),
                speed_m_s=0.8,
                start_s=60.0,
            )
        )  # fmt: skip
    shift = (rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02))  # up to half a 4 cm cell
    drawn = Drawn(
        index,
        kind,
        (round(size[0], 2), round(size[1], 2)),
        round(math.degrees(rotation), 2),
        (x + shift[0], y + shift[1], rotation + rng.uniform(-math.pi, math.pi)),
        shift,
        walker,
    )
    return drawn, World(walls=walls, trunks=trunks, walkers=walkers, seed=index)


@dataclass
class Outcome:
    index: int
    kind: str
    entry: str
    final_dxy_m: float
    final_dtheta_deg: float
    max_dxy_m: float
    max_dtheta_deg: float


def run(drawn: Drawn, world: World, entry: str, scans: int, seed: int) -> Outcome:
    pose = drawn.pose
    scanner = SimScanner(world, pose, 0.8, seed=seed + drawn.index)
    angles = urg_angles()
    live = RobotScanMapper()
    mapper = make_mapper("robotd", pose, GridSettings())
    worst_xy = worst_th = 0.0
    x, y, th = pose
    for k in range(scans):
        t = k / SCANS_PER_S
        scan = Scan(scanner.scan_mm(t) / 1000.0, angles, t)
        x, y, th = live.add(scan, pose) if entry == "live" else mapper.add(scan)
        worst_xy = max(worst_xy, math.hypot(x - pose[0], y - pose[1]))
        worst_th = max(worst_th, abs(math.degrees(math.remainder(th - pose[2], 2 * math.pi))))
    return Outcome(
        drawn.index,
        drawn.kind,
        entry,
        math.hypot(x - pose[0], y - pose[1]),
        abs(math.degrees(math.remainder(th - pose[2], 2 * math.pi))),
        worst_xy,
        worst_th,
    )


def _run(job: tuple[int, int, str, int]) -> Outcome:
    index, seed, entry, scans = job
    drawn, world = draw(index, seed)
    return run(drawn, world, entry, scans, seed)


def distribution(values: list[float]) -> dict[str, float]:
    a = np.asarray(values)
    return {
        "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
        "worst": float(a.max()),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--worlds", type=int, default=20)
    parser.add_argument("--scans", type=int, default=1500, help="scans per run (an hour: 43200)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--entries", nargs="+", choices=ENTRY_POINTS, default=list(ENTRY_POINTS))
    parser.add_argument("--jobs", type=int, default=1, help="worker processes")
    parser.add_argument("--json", type=Path, help="also write every outcome here")
    args = parser.parse_args(argv)
    outcomes: list[Outcome] = []
    worlds = [draw(i, args.seed) for i in range(args.worlds)]
    started = time.perf_counter()
    jobs = [(d.index, args.seed, e, args.scans) for d, _ in worlds for e in args.entries]
    if args.jobs > 1:
        with multiprocessing.Pool(args.jobs) as pool:
            outcomes = pool.map(_run, jobs, chunksize=1)
    else:
        outcomes = [_run(job) for job in jobs]
    summary: dict[str, dict[str, dict[str, float]]] = {}
    print(f"{args.worlds} worlds x {args.scans} scans ({args.scans / SCANS_PER_S / 60:.1f} min), "
          f"{time.perf_counter() - started:.0f} s wall")  # fmt: skip
    print(f"{'entry':6} {'':14} {'median':>9} {'p95':>9} {'worst':>9}")
    for entry in args.entries:
        mine = [o for o in outcomes if o.entry == entry]
        summary[entry] = {}
        for name, unit, scale in (("final_dxy_m", "cm", 100.0), ("final_dtheta_deg", "deg", 1.0),
                                  ("max_dxy_m", "cm", 100.0), ("max_dtheta_deg", "deg", 1.0)):  # fmt: skip
            d = distribution([getattr(o, name) for o in mine])
            summary[entry][name] = d
            label = name.replace("_m", "").replace("_deg", "") + f" {unit}"
            print(f"{entry:6} {label:14} {d['median'] * scale:9.3f} {d['p95'] * scale:9.3f} "
                  f"{d['worst'] * scale:9.3f}")  # fmt: skip
    print(
        json.dumps(
            {"worlds": args.worlds, "scans": args.scans, "seed": args.seed, "summary": summary}
        )
    )
    if args.json:
        args.json.write_text(
            json.dumps({"worlds": [asdict(d) for d, _ in worlds],
                        "outcomes": [asdict(o) for o in outcomes], "summary": summary}, indent=1)
        )  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
