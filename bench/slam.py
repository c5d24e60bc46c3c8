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

Speed against BreezySLAM (``--speed``): BreezySLAM's own log, exp2 (641 URG-04LX scans,
tests/data), through its RMHC_SLAM as its example ``log2pgm.py`` runs it (800 px over 32 m,
seed 9999, its Rover's odometry), and through both robotd mappers with the same odometry:
ms per scan, median and p99, each in its own process. BreezySLAM is not on PyPI; build it
from its repository (``pip install ./python`` in a BreezySLAM checkout), or its row is
left out with the reason.

    python bench/slam.py                  # both logs, both modes, both mappers (~5 min)
    python bench/slam.py --logs fr079 --mappers graph --modes odometry
    python bench/slam.py --logs intel --modes odometry --pictures docs/pictures
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import resource
import sys
import time
from collections.abc import Callable, Iterable, Iterator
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
Array = np.ndarray[Any, Any]
#: A relation's stamp matches a scan within the precision of the scan's stamp (s): fr079's
#: are exact. Intel's merged log carries two kinds (tests/data/README.md): the flirtlib
#: scans' ipc stamps, to the microsecond, and the keyframes' (host ``keyframe``), rebuilt
#: from the corrected log's logger stamps of six significant digits (10 ms past 1,000 s).
#: Each is matched within half its last digit, and 0.1 ms: 436 of Intel's relations (the
#: data README counts 437). A flat 6 ms took 661: its stamps do not order the scans at that
#: scale (the log's own odometry moves 3.3 cm between scans 2-6 ms apart), and a relation
#: was scored against a neighbour of the scan it names. Each run also reports the relations
#: whose stamps match exactly.
EXACT_S = 1e-4


#: What the stamp rule needs of a scan: its stamp (s), CARMEN host and logger stamp.
Stamp = tuple[float, str, float | None]


def stamped(scans: Iterable[LoggedScan], stamps: list[Stamp]) -> Iterator[LoggedScan]:
    """``scans`` passed through as they stream by, each one's :data:`Stamp` kept in
    ``stamps`` (the scans themselves are not kept: a whole log in memory is 36 MB for fr079,
    which would count in the run's RSS)."""
    for s in scans:
        stamps.append((s.scan.time_s, s.host, s.logger_s))
        yield s


def stamp_tolerances(stamps: Iterable[Stamp], times: Array) -> float | Array:
    """Per scan of ``times`` (its stamps, s), how far a relation's stamp may be from it:
    a scan whose stamp was rebuilt from a logger stamp of 6 significant digits (Intel's
    "keyframe" scans, tests/data/README.md) within half its last digit, any other within
    ``EXACT_S``."""
    coarse: dict[float, float] = {}
    for time_s, host, logger_s in stamps:
        if host == "keyframe" and logger_s:
            digit = 10.0 ** (math.floor(math.log10(abs(logger_s))) - 5)
            coarse[time_s] = 0.5 * digit + EXACT_S
    if not coarse:
        return EXACT_S
    return np.array([coarse.get(float(x), EXACT_S) for x in times])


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
    extra: dict[str, float]
    #: The map (the graph's is built from its optimised keyframes only when asked).
    grid: Callable[[], OccupancyGrid]


def map_scans(
    scans: Iterable[LoggedScan],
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
        final_s = slam.finish()
        extra = {"final_optimisation_s": round(final_s, 2),
                 "loops_accepted": slam.stats.loops_accepted,
                 "loops_rejected": slam.stats.loops_rejected,
                 "keyframes": slam.stats.keyframes,
                 "recovered": slam.front.stats.recovered}  # fmt: skip
        return Mapped(slam.trajectory(), slam.stats.seconds.array()[:, 0], extra, slam.build_map)
    plain = Mapper(sensor_offset=sensor_offset, start=start)
    rows = [(s.scan.time_s, *plain.add(s.scan, s.odometry if odometry else None)) for s in scans]
    trajectory = np.array(rows, dtype=np.float64).reshape(-1, 4)
    return Mapped(trajectory, plain.stats.seconds_array(), {}, lambda: plain.grid)


def run(log: str, mode: str, mapper: str, pictures: Path | None = None) -> dict[str, Any]:
    path = DATA / f"{log}-raw.log.gz"
    relations = read_relations(DATA / f"{log}.relations")
    info = detect(path)
    stamps: list[Stamp] = []
    started = time.perf_counter()  # the log read as it is mapped, as robotd map reads it
    scans = stamped(read_log(path), stamps)
    mapped = map_scans(scans, info.sensor_offset, odometry=mode == "odometry", mapper=mapper)
    wall = time.perf_counter() - started
    trajectory, seconds, extra = mapped.trajectory, mapped.seconds, mapped.extra
    if pictures is not None:
        from services.mapping.files import png_bytes

        pictures.mkdir(parents=True, exist_ok=True)
        path_xy = [(float(x), float(y)) for x, y in trajectory[:, 1:3]]
        (pictures / f"{log}-{mode}-{mapper}.png").write_bytes(png_bytes(mapped.grid(), path_xy))
    tolerance = stamp_tolerances(stamps, trajectory[:, 0])
    result = score(trajectory[:, 0], trajectory[:, 1:], relations, tolerance_s=tolerance)
    exact = score(trajectory[:, 0], trajectory[:, 1:], relations, tolerance_s=EXACT_S)

    def errors(e: Errors) -> dict[str, Any]:
        return {"relations": e.relations, "trans_m": e.trans_m, "rot_deg": e.rot_deg,
                "trans_sq_m2": e.trans_sq_m2, "rot_sq_deg2": e.rot_sq_deg2}  # fmt: skip

    return {
        "log": log,
        "mode": mode,
        "mapper": mapper,
        **timings(seconds, wall),
        "all": errors(result.all),
        "local": errors(result.local),
        "revisit": errors(result.revisit),
        "exact_stamps": {"all": errors(exact.all), "revisit": errors(exact.revisit)},
        **extra,
    }


def _job(job: tuple[str, str, str, Path | None]) -> dict[str, Any]:
    if job[0] == "exp2":
        return speed_exp2(job[2])
    return run(*job)


def speed_exp2(mapper: str) -> dict[str, Any]:
    """ms per scan on exp2 for ``mapper`` ("rmhc": BreezySLAM's RMHC_SLAM, or robotd's)."""
    path = DATA / "breezyslam_exp2.dat"
    if mapper != "rmhc":
        info = detect(path)
        scans = list(read_log(path))
        started = time.perf_counter()
        mapped = map_scans(scans, info.sensor_offset, odometry=True, mapper=mapper)
        wall, seconds = time.perf_counter() - started, mapped.seconds
    else:
        try:
            from breezyslam.algorithms import RMHC_SLAM
            from breezyslam.sensors import URG04LX
            from breezyslam.vehicles import WheeledVehicle
        except ImportError:
            return {"log": "exp2", "mapper": mapper, "skipped": "breezyslam is not installed"}

        class Rover(WheeledVehicle):  # type: ignore[misc]
            """BreezySLAM's examples/mines.py rover: 77 mm wheels, 165 mm half axle."""

            def __init__(self) -> None:
                WheeledVehicle.__init__(self, 77, 165)

            def extractOdometry(self, stamp: int, left: int, right: int) -> Any:
                return stamp / 1e6, left * 180.0 / 2000, right * 180.0 / 2000

        # As examples/mines.py reads it: the last token of a line is not a range.
        rows = [line.split()[:-1] for line in path.read_text().splitlines() if line.strip()]
        slam = RMHC_SLAM(URG04LX(70, 145), 800, 32, random_seed=9999)
        rover = Rover()
        times = []
        started = time.perf_counter()
        for toks in rows:
            odo = rover.computePoseChange(int(toks[0]), int(toks[2]), int(toks[3]))
            lidar = [int(t) for t in toks[24:]]
            t0 = time.perf_counter()
            slam.update(lidar, odo)
            times.append(time.perf_counter() - t0)
        wall, seconds = time.perf_counter() - started, np.array(times)
    return {"log": "exp2", "mapper": mapper, **timings(seconds, wall)}


def timings(seconds: np.ndarray[Any, Any], wall: float) -> dict[str, Any]:
    """One run's speed: scans, wall time, ms per scan (median, p99), this process's peak RSS."""
    return {
        "scans": len(seconds),
        "wall_s": wall,
        "ms_median": float(np.median(seconds) * 1e3),
        "ms_p99": float(np.percentile(seconds, 99) * 1e3),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }


def speed_table(results: list[dict[str, Any]]) -> str:
    lines = [f"{'exp2 speed':18} {'scans':>5} {'ms med':>7} {'ms p99':>7} {'x RMHC':>7}"]
    rmhc = next((r for r in results if r["mapper"] == "rmhc" and "skipped" not in r), None)
    for r in results:
        if "skipped" in r:
            lines.append(f"{r['mapper']:18} skipped: {r['skipped']}")
            continue
        ratio = r["ms_median"] / rmhc["ms_median"] if rmhc else float("nan")
        lines.append(f"{r['mapper']:18} {r['scans']:5d} {r['ms_median']:7.2f} "
                     f"{r['ms_p99']:7.1f} {ratio:7.2f}")  # fmt: skip
    return "\n".join(lines)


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
    for r in results:
        e = r["exact_stamps"]["all"]
        if e["relations"] != r["all"]["relations"]:
            lines.append(f"{r['log']:6} {r['mode']:11} {r['mapper']:8} {e['relations']:5d}"
                         f" {e['trans_m'][0]:7.4f} +- {e['trans_m'][1]:6.4f} {e['rot_deg'][0]:6.3f}"
                         f" +- {e['rot_deg'][1]:6.3f} (relations whose stamps match exactly)")  # fmt: skip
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
    parser.add_argument("--speed", action="store_true",
                        help="also time BreezySLAM's RMHC and both mappers on exp2")  # fmt: skip
    args = parser.parse_args(argv)
    jobs: list[tuple[str, str, str, Path | None]] = [
        (log, mode, m, args.pictures)
        for log in args.logs
        for mode in args.modes
        for m in args.mappers
    ]
    if args.speed:
        jobs += [("exp2", "odometry", m, None) for m in ("rmhc", *args.mappers)]
    # One process per run (maxtasksperchild=1): each peak RSS is that run's alone.
    with multiprocessing.Pool(args.jobs, maxtasksperchild=1) as pool:
        results = pool.map(_job, jobs, chunksize=1)
    runs = [r for r in results if r["log"] != "exp2"]
    speed = [r for r in results if r["log"] == "exp2"]
    if runs:
        print(table(runs))
    if speed:
        print(speed_table(speed))
    print(json.dumps({"runs": runs, "speed": speed}))
    if args.json:
        args.json.write_text(json.dumps({"runs": runs, "speed": speed}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
