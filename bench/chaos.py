"""Is the mapper chaotic? The same log mapped from starts moved by 1e-9 .. 1e-3 m.

A mapper whose trajectory moves by metres when its start moves by a nanometre cannot be
tuned (no two settings can be compared) and cannot be trusted (the next log may be the one
that folds). Issue 13 asks for five runs with the start moved by 1e-9, 1e-6 and 1e-3 m to
agree with the unmoved run within 2 cm and 0.1 deg at every pose. For each log and mapper,
this maps the log from the unmoved start and from the five moved ones (each its own
process, two at a time), and prints the worst disagreement at any scan, and the benchmark
error of each run (the Freiburg metric, ``services/mapping/benchmark.py``). Prints a table
and a JSON line.

    python bench/chaos.py                          # fr079 and Intel, raw odometry, Mapper
    python bench/chaos.py --logs intel --mappers graph --modes no-odometry
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.slam import DATA, Stamp, map_scans, stamp_tolerances, stamped  # noqa: E402
from services.mapping.benchmark import read_relations, score  # noqa: E402
from services.mapping.logs import detect, read_log  # noqa: E402

#: The moved starts (metres in x and y): the issue's three sizes, two directions.
SHIFTS: tuple[tuple[float, float], ...] = (
    (0.0, 0.0),
    (1e-9, 0.0),
    (1e-6, 0.0),
    (1e-3, 0.0),
    (0.0, 1e-6),
    (0.0, 1e-3),
)


def run(job: tuple[str, str, str, tuple[float, float]]) -> dict[str, Any]:
    log, mode, mapper, (dx, dy) = job
    path = DATA / f"{log}-raw.log.gz"
    stamps: list[Stamp] = []
    mapped = map_scans(stamped(read_log(path), stamps), detect(path).sensor_offset, odometry=mode == "odometry",
                       mapper=mapper, start=(dx, dy, 0.0))  # fmt: skip
    trajectory = mapped.trajectory
    relations = read_relations(DATA / f"{log}.relations")
    tolerance = stamp_tolerances(stamps, trajectory[:, 0])
    result = score(trajectory[:, 0], trajectory[:, 1:], relations, tolerance_s=tolerance)
    return {"log": log, "mode": mode, "mapper": mapper, "shift_m": [dx, dy],
            "trajectory": trajectory, "trans_m": result.all.trans_m[0],
            "rot_deg": result.all.rot_deg[0]}  # fmt: skip


def disagreement(a: np.ndarray[Any, Any], b: np.ndarray[Any, Any]) -> tuple[float, float, int]:
    """Worst position (m) and heading (deg) difference at any scan, and at which scan."""
    d = np.hypot(a[:, 1] - b[:, 1], a[:, 2] - b[:, 2])
    dth = np.degrees(np.abs(np.angle(np.exp(1j * (a[:, 3] - b[:, 3])))))
    worst = int(np.argmax(d))
    return float(d[worst]), float(dth.max()), worst


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--logs", nargs="+", choices=("fr079", "intel"), default=["fr079", "intel"])
    parser.add_argument("--modes", nargs="+", choices=("odometry", "no-odometry"),
                        default=["odometry"])  # fmt: skip
    parser.add_argument("--mappers", nargs="+", choices=("mapper", "graph"), default=["mapper"])
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args(argv)
    groups = [(log, mode, m) for log in args.logs for mode in args.modes for m in args.mappers]
    jobs = [(*g, shift) for g in groups for shift in SHIFTS]
    with multiprocessing.Pool(args.jobs, maxtasksperchild=1) as pool:
        results = pool.map(run, jobs, chunksize=1)
    rows = []
    print(f"{'log':6} {'mode':11} {'mapper':7} {'shift m':>16} {'worst m':>9} {'worst deg':>9}"
          f" {'at scan':>7} {'trans m':>8} {'rot deg':>7}")  # fmt: skip
    for i in range(0, len(results), len(SHIFTS)):
        base = results[i]
        for r in results[i : i + len(SHIFTS)]:
            dm, ddeg, at = disagreement(base["trajectory"], r["trajectory"])
            row = {k: v for k, v in r.items() if k != "trajectory"}
            row.update(worst_m=dm, worst_deg=ddeg, worst_scan=at)
            rows.append(row)
            shift = f"{r['shift_m'][0]:.0e},{r['shift_m'][1]:.0e}"
            print(f"{r['log']:6} {r['mode']:11} {r['mapper']:7} {shift:>16} {dm:9.4f}"
                  f" {ddeg:9.3f} {at:7d} {r['trans_m']:8.4f} {r['rot_deg']:7.3f}")  # fmt: skip
        worst = rows[-len(SHIFTS) :]
        print(f"  worst of the moved starts: {max(w['worst_m'] for w in worst):.4f} m, "
              f"{max(w['worst_deg'] for w in worst):.3f} deg (bound 0.02 m, 0.1 deg)")  # fmt: skip
    print(json.dumps({"runs": rows}, default=lambda v: None if math.isnan(v) else v))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
