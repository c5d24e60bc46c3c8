"""Sweep pace with misbehaving viewers, side by side with a run without them.

Each run is ``robotd run --once`` on the emulated robot as its own process (wall clock,
worker threads), the stream on, one station. The pace is the sweep's steps divided by the
time from its "sweep start" to its "sweep done" log line. The viewers: ``--stalled N``
subscribe to every topic and never read; one more reads 1 kB/s (``--slow``). The first
run has none, the second has them, in the same process; the ratio is printed.

    python bench/viewers.py --stalled 100 --slow
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.helpers import raw_viewer  # noqa: E402

PATTERN = (
    "[sweep]\npan_from_deg = -90\npan_to_deg = 90\npan_step_deg = 3\n"
    "tilt_from_deg = 0\ntilt_to_deg = 20\ntilt_step_deg = 4\n"
)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
        return port


def _stamp(line: str) -> float:
    return dt.datetime.fromisoformat(line.split()[0]).timestamp()


def one_run(stalled: int, slow: bool) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        port = _free_port()
        config = Path(tmp) / "robotd.toml"
        config.write_text(
            f'[robot]\nstate_dir = "{tmp}/state"\n{PATTERN}'
            f"[stream]\nport = {port}\nmax_viewers = {stalled + 2}\n"
        )
        process = subprocess.Popen(
            [sys.executable, "-m", "robot.cli", "--config", str(config), "--log-format", "plain",
             "run", "--once", "--out", f"{tmp}/out"],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        assert process.stderr is not None
        lines: list[str] = []
        viewers: list[socket.socket] = []
        stop = threading.Event()
        received = [0]
        for line in process.stderr:
            lines.append(line)
            if "stream listening" in line:
                viewers = [raw_viewer(port)[0] for _ in range(stalled)]
                if slow:
                    reader, _ = raw_viewer(port)

                    def read_slowly(sock: socket.socket = reader) -> None:
                        while not stop.is_set():
                            try:
                                received[0] += len(sock.recv(100))
                            except OSError:
                                return
                            time.sleep(0.1)

                    threading.Thread(target=read_slowly, daemon=True).start()
            if "sweep done" in line:
                break
        _, rest = process.communicate(timeout=120)
        stop.set()
        for viewer in viewers:
            viewer.close()
        lines += rest.splitlines()
    start = next(_stamp(x) for x in lines if "sweep start" in x)
    done = next(_stamp(x) for x in lines if "sweep done" in x)
    steps = int(next(x for x in lines if "sweep start" in x).rsplit("steps=", 1)[1].split()[0])
    return {
        "stalled_viewers": stalled,
        "slow_viewer": slow,
        "steps": steps,
        "sweep_s": round(done - start, 2),
        "steps_per_s": round(steps / (done - start), 2),
        "slow_viewer_bytes": received[0],
        "exit": process.returncode,
        "stall_lines": sum("event loop stalled" in x for x in lines),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stalled", type=int, default=100)
    parser.add_argument("--slow", action="store_true")
    args = parser.parse_args()
    alone = one_run(0, False)
    crowded = one_run(args.stalled, args.slow)
    ratio = crowded["steps_per_s"] / alone["steps_per_s"]
    print(json.dumps({"without": alone, "with": crowded, "pace_ratio": round(ratio, 3)}, indent=2))
    print(f"\n{'run':34} {'steps':>6} {'sweep s':>8} {'steps/s':>8}")
    for name, r in (("no viewers", alone), (f"{args.stalled} stalled + slow", crowded)):
        print(f"{name:34} {r['steps']:6d} {r['sweep_s']:8.2f} {r['steps_per_s']:8.2f}")
    print(f"pace with them: {ratio * 100:.1f} % of the pace without")


if __name__ == "__main__":
    main()
