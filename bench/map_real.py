"""Map the two real logs in tests/data and print time per scan and accuracy.

* ``breezyslam_exp2.dat``: 641 URG-04LX scans (Paris Mines Tech), scan matching only, as
  BreezySLAM's demo runs it (its wheel odometry turns 79 degrees where the map turns about
  half); per-scan time of the whole update (match + ray update + Eq. 1), median and p95.
  BreezySLAM's C core takes about 5.8 ms per scan median on this log on this kind of machine.
* ``intel-corrected.log.gz``: 910 scans with reference poses, started from the odometry;
  the relative pose error of each consecutive pair against the reference (translation and
  rotation, median and p95), next to the odometry's own error.

Prints a table and a JSON line; ``--out DIR`` also writes each log's map files there.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from services.mapping.files import write_map  # noqa: E402
from services.mapping.grid import GridSettings  # noqa: E402
from services.mapping.logs import detect, read_log  # noqa: E402
from services.mapping.mapper import Mapper, relative  # noqa: E402

DATA = ROOT / "tests" / "data"


def run_log(path: Path, *, odometry: bool, field: str, out: Path | None) -> dict[str, Any]:
    if not path.exists():
        raise SystemExit(f"map_real: missing {path} (see tests/data/README.md)")
    info = detect(path)
    scans = list(read_log(path))
    start = scans[0].reference or (0.0, 0.0, 0.0)
    mapper = Mapper(GridSettings(field=field), start=start, sensor_offset=info.sensor_offset)  # type: ignore[arg-type]
    poses = [mapper.add(s.scan, s.odometry if odometry else None) for s in scans]
    seconds = mapper.stats.seconds_array()[1:]  # the first scan is not matched
    result: dict[str, Any] = {
        "log": path.name,
        "scans": len(scans),
        "odometry": odometry,
        "field": field,
        "ms_median": float(np.median(seconds) * 1e3),
        "ms_p95": float(np.percentile(seconds, 95) * 1e3),
    }
    if all(s.reference is not None for s in scans):
        est_t, est_r, odo_t, odo_r = [], [], [], []
        for i in range(len(scans) - 1):
            a, b = scans[i].reference, scans[i + 1].reference
            if a is None or b is None:
                continue
            truth = relative(a, b)
            e = relative(truth, relative(poses[i], poses[i + 1]))
            est_t.append(math.hypot(e[0], e[1]))
            est_r.append(abs(math.degrees(e[2])))
            if scans[i + 1].odometry is not None:
                o = relative(truth, scans[i + 1].odometry)  # type: ignore[arg-type]
                odo_t.append(math.hypot(o[0], o[1]))
                odo_r.append(abs(math.degrees(o[2])))
        result.update(
            rpe_cm_median=float(np.median(est_t) * 100),
            rpe_cm_p95=float(np.percentile(est_t, 95) * 100),
            rpe_deg_median=float(np.median(est_r)),
            rpe_deg_p95=float(np.percentile(est_r, 95)),
            odometry_cm_median=float(np.median(odo_t) * 100),
            odometry_deg_median=float(np.median(odo_r)),
        )
    if out is not None:
        write_map(out / path.name.split(".")[0], mapper.grid, mapper.trajectory.rows())
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, help="write each log's map files under this directory")
    parser.add_argument("--field", default="endpoints", choices=("endpoints", "occupancy"))
    args = parser.parse_args(argv)
    runs = [
        run_log(DATA / "breezyslam_exp2.dat", odometry=False, field=args.field, out=args.out),
        run_log(DATA / "intel-corrected.log.gz", odometry=True, field=args.field, out=args.out),
    ]
    print(f"{'log':24} {'scans':>5} {'odo':>4} {'ms median':>9} {'ms p95':>7}  relative pose error")
    for r in runs:
        rpe = (
            f"{r['rpe_cm_median']:.2f} cm / {r['rpe_deg_median']:.3f} deg median,"
            f" {r['rpe_cm_p95']:.1f} cm / {r['rpe_deg_p95']:.2f} deg p95"
            f" (odometry {r['odometry_cm_median']:.2f} cm / {r['odometry_deg_median']:.2f} deg)"
            if "rpe_cm_median" in r
            else "(no reference)"
        )
        print(
            f"{r['log']:24} {r['scans']:5d} {'yes' if r['odometry'] else 'no':>4}"
            f" {r['ms_median']:9.2f} {r['ms_p95']:7.2f}  {rpe}"
        )
    print(json.dumps({"runs": runs}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
