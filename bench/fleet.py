"""``robotd sim --fleet N`` measured: the merged site map against the hall's true walls, each
robot's placement against the truth (configured start vs registered), traffic per robot per
second of its mission, and the run's wall time. Prints a table and a JSON line.

The site frame is put on the true frame by every robot's start at once (least squares over
their positions), as trajectory benchmarks align an estimate before scoring it. The figures
on the first robot's start alone ("on r1") are printed beside them: they count that robot's
compass, which its map turns with, as every other robot's error.

With ``--latency S`` the robots run in real time (``robotd sim --realtime``: their messages
carry the time of the reading) and a viewer built on Foxglove's own client library
(tests/node/ws_view.mjs, ``@foxglove/ws-protocol``; ``make test`` installs it) watches the
base station's WebSocket for S seconds: the latency from each robot's reading to the viewer.

    python bench/fleet.py            # five robots, the short pattern (about 60 s)
    python bench/fleet.py --seeds 4  # seeds 0-3 (other starts), and a table across them
    python bench/fleet.py --robots 3 --full
    python bench/fleet.py --latency 60   # real time: about 4 minutes
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from robot.base import BaseStation  # noqa: E402
from robot.config import load_config  # noqa: E402
from robot.fleet_sim import run_fleet  # noqa: E402

NODE_DIR = ROOT / "tests" / "node"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seeds", type=int, default=0, metavar="N",
                        help="run seeds 0 .. N-1 (other starts) and compare them")  # fmt: skip
    parser.add_argument("--full", action="store_true", help="the full sweep pattern")
    parser.add_argument("--latency", type=float, default=0.0, metavar="S",
                        help="real-time robots, a viewer on the base station for S seconds")  # fmt: skip
    args = parser.parse_args(argv)
    if args.seeds and args.latency:
        parser.error("--latency measures one run: give --seed, not --seeds")
    runs = [one(args, seed) for seed in (range(args.seeds) if args.seeds else [args.seed])]
    if len(runs) > 1:
        print(f"{'seed':>4} {'site map %':>10} {'on r1 %':>8} {'fitted %':>8} "
              f"{'at true starts %':>16} {'worst robot m':>13} {'deg':>5} {'on r1 m':>8}")  # fmt: skip
        for seed, s in enumerate(runs):
            site, found = s.get("site_map", {}), s["alignment"].values()
            worst = max((a["registered_m_deg"][0] for a in found), default=0.0)
            worst_deg = max((a["registered_m_deg"][1] for a in found), default=0.0)
            on_first = max((a["registered_from_first_m_deg"][0] for a in found), default=0.0)
            print(f"{seed:4} {100 * site.get('within_6_cm_of_a_wall', 0):10.2f} "
                  f"{100 * site.get('anchored_on_first_within_6_cm', 0):8.1f} "
                  f"{100 * site.get('fitted_within_6_cm', 0):8.1f} "
                  f"{100 * site.get('at_true_starts_within_6_cm', 0):16.1f} "
                  f"{worst:13.3f} {worst_deg:5.2f} {on_first:8.3f}")  # fmt: skip
        print(json.dumps({"seeds": runs}))
    return 0


def one(args: argparse.Namespace, seed: int) -> dict[str, Any]:
    """One fleet run at ``seed``: prints its figures, returns its summary."""
    viewer: list[subprocess.Popen[str]] = []

    def watch(station: BaseStation) -> None:
        node = shutil.which("node")
        if node is None or not (NODE_DIR / "node_modules").is_dir():
            raise SystemExit("--latency needs node and tests/node/node_modules (make test)")
        command = [node, "ws_view.mjs", str(station.port), str(args.latency)]
        viewer.append(subprocess.Popen(command, cwd=NODE_DIR, stdout=subprocess.PIPE, text=True))

    with tempfile.TemporaryDirectory() as out:
        s = run_fleet(load_config(None), args.robots, out_dir=Path(out), seed=seed,
                      short=not args.full, realtime=args.latency > 0,
                      on_station=watch if args.latency > 0 else None)  # fmt: skip
    if viewer:
        seen: dict[str, Any] = json.loads(viewer[0].communicate(timeout=args.latency + 60)[0])
        s["viewer_latency_ms"] = seen["latency"]
        s["viewer_topics"] = len(seen["topics"])
    site = s.get("site_map", {})
    print(f"{args.robots} robots, seed {seed}, {s['wall_time_s']} s wall; site map: "
          f"{site.get('occupied_cells', 0)} occupied cells, "
          f"{100 * site.get('within_6_cm_of_a_wall', 0):.2f} % within 6 cm of a true wall, the "
          f"site frame aligned on every robot's start (turned "
          f"{site.get('site_frame_turn_deg', 0):.2f} deg; on the first robot's start alone "
          f"{100 * site.get('anchored_on_first_within_6_cm', 0):.1f} %; moved as a whole onto "
          f"the walls {100 * site.get('fitted_within_6_cm', 0):.1f} %; the maps at their true "
          f"starts {100 * site.get('at_true_starts_within_6_cm', 0):.1f} %); registered and "
          f"merged in {s.get('site_merge_s', 0):.2f} s")  # fmt: skip
    own = s.get("robot_maps_within_6_cm", {})
    print("each robot's own map within 6 cm: "
          + ", ".join(f"{r} {100 * v:.1f} %" for r, v in own.items()))  # fmt: skip
    print(f"{'robot':6} {'configured m':>12} {'deg':>6} {'registered m':>12} {'deg':>6} "
          f"{'on r1 m':>8} {'deg':>6} {'score':>6} {'kB/s':>6}")  # fmt: skip
    for robot, a in s["alignment"].items():
        (cm, cd), (rm, rd) = a["configured_m_deg"], a["registered_m_deg"]
        fm, fd = a["registered_from_first_m_deg"]
        kb = s["traffic_kb_per_simulated_s"].get(robot)
        print(f"{robot:6} {cm:12.3f} {cd:6.2f} {rm:12.3f} {rd:6.2f} {fm:8.3f} {fd:6.2f} "
              f"{a['score']:6.2f} {kb:6.1f}")  # fmt: skip
    if "viewer_latency_ms" in s:
        lat = s["viewer_latency_ms"]
        print(f"viewer latency over {lat['count']} messages on {s['viewer_topics']} topics: "
              f"median {lat['p50Ms']} ms, p95 {lat['p95Ms']} ms, max {lat['maxMs']} ms")  # fmt: skip
    print(json.dumps(s))
    return s


if __name__ == "__main__":
    raise SystemExit(main())
