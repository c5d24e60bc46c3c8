"""The Freiburg SLAM benchmark on the real logs in tests/data: today's mapper and the pose graph.

For fr079 (4,791 SICK scans, raw wheel odometry) and Intel (3,361 scans), with the raw
odometry and without it, each mapper maps the whole log and is scored with Kümmerle et al.'s
relative-displacement metric (``services/mapping/benchmark.py``): mean +- std of the
translational and rotational errors, absolute and squared, over all relations and over the
local (<= 10 s apart) and revisit (> 10 s) subsets. The mappers:

* ``mapper``: ``services.mapping.mapper.Mapper`` (scan to one growing map, no pose revised);
* ``graph``: ``services.mapping.slam.SlamMapper`` (submaps, loop closures, GTSAM iSAM2).

Each run is its own process, so its peak RSS is its own. Printed next to the published
figures on the same metric (tests/data/README.md). Prints a table and a JSON line.

    python bench/slam.py                  # both logs, both modes, both mappers (~5 min)
    python bench/slam.py --logs fr079 --mappers graph --modes odometry
    python bench/slam.py --logs intel --modes odometry --pictures docs/pictures
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import resource
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from services.mapping.benchmark import Errors, read_relations, score  # noqa: E402
from services.mapping.grid import OccupancyGrid  # noqa: E402
from services.mapping.logs import LoggedScan, detect, read_log  # noqa: E402
from services.mapping.mapper import Mapper  # noqa: E402

DATA = ROOT / "tests" / "data"
#: Relation stamps match a scan within this (s): fr079's stamps are exact, Intel's have
#: fewer digits (tests/data/README.md).
TOLERANCE_S = {"fr079": 1e-4, "intel": 0.006}
#: Published on the same metric: (translation m, +- std, rotation deg, +- std).
REFERENCES = {
    "fr079": {
        "Cartographer (Hess et al. 2016)": (0.0452, 0.0354, 0.538, 0.718),
        "graph mapping (Kummerle et al. 2009)": (0.056, 0.042, 0.6, 0.6),
    },
    "intel": {
        "Cartographer (Hess et al. 2016)": (0.0229, 0.0239, 0.453, 1.335),
        "graph mapping (Kummerle et al. 2009)": (0.031, 0.026, 1.3, 4.7),
    },
}


@dataclass
class Mapped:
    """One log mapped: (time_s, x, y, yaw) per scan, seconds per scan, the mapper's counts."""

    trajectory: np.ndarray[Any, Any]
    seconds: np.ndarray[Any, Any]
    extra: dict[str, int]
    #: The map (the graph's is built from its optimised keyframes only when asked).
    grid: Callable[[], OccupancyGrid]


def map_scans(
    scans: list[LoggedScan],
    sensor_offset: tuple[float, float],
    *,
    odometry: bool,
    mapper: str,
    start: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> Mapped:
    """Map ``scans`` with ``mapper`` ("mapper" or "graph") from ``start``."""
    if mapper == "graph":
        from services.mapping.slam import SlamMapper

        slam = SlamMapper(sensor_offset=sensor_offset, start=start)
        for s in scans:
            slam.add(s.scan, s.odometry if odometry else None)
        extra = {"loops_accepted": slam.stats.loops_accepted,
                 "loops_rejected": slam.stats.loops_rejected,
                 "keyframes": slam.stats.keyframes}  # fmt: skip
        return Mapped(slam.trajectory(), slam.stats.seconds.array()[:, 0], extra, slam.build_map)
    plain = Mapper(sensor_offset=sensor_offset, start=start)
    poses = [plain.add(s.scan, s.odometry if odometry else None) for s in scans]
    trajectory = np.column_stack([[s.scan.time_s for s in scans], np.array(poses)])
    return Mapped(trajectory, plain.stats.seconds_array(), {}, lambda: plain.grid)


def run(log: str, mode: str, mapper: str, pictures: Path | None = None) -> dict[str, Any]:
    path = DATA / f"{log}-raw.log.gz"
    relations = read_relations(DATA / f"{log}.relations")
    info = detect(path)
    scans = list(read_log(path))
    started = time.perf_counter()
    mapped = map_scans(scans, info.sensor_offset, odometry=mode == "odometry", mapper=mapper)
    wall = time.perf_counter() - started
    trajectory, seconds, extra = mapped.trajectory, mapped.seconds, mapped.extra
    if pictures is not None:
        from services.mapping.files import png_bytes

        pictures.mkdir(parents=True, exist_ok=True)
        path_xy = [(float(x), float(y)) for x, y in trajectory[:, 1:3]]
        (pictures / f"{log}-{mode}-{mapper}.png").write_bytes(png_bytes(mapped.grid(), path_xy))
    result = score(trajectory[:, 0], trajectory[:, 1:], relations, tolerance_s=TOLERANCE_S[log])

    def errors(e: Errors) -> dict[str, Any]:
        return {"relations": e.relations, "trans_m": e.trans_m, "rot_deg": e.rot_deg,
                "trans_sq_m2": e.trans_sq_m2, "rot_sq_deg2": e.rot_sq_deg2}  # fmt: skip

    return {
        "log": log,
        "mode": mode,
        "mapper": mapper,
        "scans": len(scans),
        "wall_s": wall,
        "ms_median": float(np.median(seconds) * 1e3),
        "ms_p99": float(np.percentile(seconds, 99) * 1e3),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "all": errors(result.all),
        "local": errors(result.local),
        "revisit": errors(result.revisit),
        **extra,
    }


def _job(job: tuple[str, str, str, Path | None]) -> dict[str, Any]:
    return run(*job)


def table(results: list[dict[str, Any]]) -> str:
    lines = [
        f"{'log':6} {'mode':11} {'mapper':8} {'rel':>5} {'trans m':>16} {'rot deg':>15}"
        f" {'revisit m':>9} {'local m':>8} {'ms med':>6} {'ms p99':>6} {'wall s':>6} {'RSS MB':>6}"
    ]
    for r in results:
        a = r["all"]
        lines.append(
            f"{r['log']:6} {r['mode']:11} {r['mapper']:8} {a['relations']:5d}"
            f" {a['trans_m'][0]:7.4f} +- {a['trans_m'][1]:6.4f} {a['rot_deg'][0]:6.3f} +- "
            f"{a['rot_deg'][1]:6.3f} {r['revisit']['trans_m'][0]:9.3f}"
            f" {r['local']['trans_m'][0]:8.4f} {r['ms_median']:6.2f} {r['ms_p99']:6.1f}"
            f" {r['wall_s']:6.0f} {r['peak_rss_mb']:6.0f}"
        )
    for log in sorted({r["log"] for r in results}):
        for name, (t, ts, rot, rs) in REFERENCES[log].items():
            lines.append(f"{log:6} {'published':11} {name}: {t:.4f} +- {ts:.4f} m, "
                         f"{rot:.3f} +- {rs:.3f} deg")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--logs", nargs="+", choices=("fr079", "intel"), default=["fr079", "intel"])
    parser.add_argument("--modes", nargs="+", choices=("odometry", "no-odometry"),
                        default=["odometry", "no-odometry"])  # fmt: skip
    parser.add_argument("--mappers", nargs="+", choices=("mapper", "graph"),
                        default=["mapper", "graph"])  # fmt: skip
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--json", type=Path, help="also write the figures here")
    parser.add_argument("--pictures", type=Path, help="write each run's map.png into this folder")
    args = parser.parse_args(argv)
    jobs = [
        (log, mode, m, args.pictures)
        for log in args.logs
        for mode in args.modes
        for m in args.mappers
    ]
    # One process per run (maxtasksperchild=1): each peak RSS is that run's alone.
    with multiprocessing.Pool(args.jobs, maxtasksperchild=1) as pool:
        results = pool.map(_job, jobs, chunksize=1)
    print(table(results))
    print(json.dumps({"runs": results}))
    if args.json:
        args.json.write_text(json.dumps({"runs": results}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
