"""``robotd sim --fleet N`` measured: the merged site map against the hall's true walls, each
robot's placement against the truth (configured start vs registered), traffic per robot per
second of its mission, and the run's wall time. Prints a table and a JSON line.

    python bench/fleet.py            # five robots, the short pattern (about 45 s)
    python bench/fleet.py --robots 3 --full
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from robot.config import load_config  # noqa: E402
from robot.fleet_sim import run_fleet  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--full", action="store_true", help="the full sweep pattern")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as out:
        s = run_fleet(load_config(None), args.robots, out_dir=Path(out), seed=args.seed,
                      short=not args.full)  # fmt: skip
    site = s.get("site_map", {})
    print(f"{args.robots} robots, {s['wall_time_s']} s wall; site map: "
          f"{site.get('occupied_cells', 0)} occupied cells, "
          f"{100 * site.get('within_6_cm_of_a_wall', 0):.1f} % within 6 cm of a true wall")  # fmt: skip
    print(
        f"{'robot':6} {'configured m':>12} {'deg':>6} {'registered m':>12} {'deg':>6} {'score':>6} {'kB/s':>6}"
    )
    for robot, a in s["alignment"].items():
        (cm, cd), (rm, rd) = a["configured_m_deg"], a["registered_m_deg"]
        kb = s["traffic_kb_per_simulated_s"].get(robot)
        print(f"{robot:6} {cm:12.3f} {cd:6.2f} {rm:12.3f} {rd:6.2f} {a['score']:6.2f} {kb:6.1f}")
    print(json.dumps(s))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
