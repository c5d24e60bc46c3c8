"""What recording costs: the simulated room with recording on and off, in the same process.

    python bench/recording.py [--full]      # default: the short pattern (CI's), --full: make run's

For each: the process CPU time of the run, its wall time, and with recording on the file's
bytes per simulated minute, the messages, and the compression ratio (the JSON payloads'
bytes against the file's: chunks are zstd). Prints a table and a JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mcap.reader import make_reader  # noqa: E402

from robot.config import load_config  # noqa: E402
from robot.simulate import run_sim  # noqa: E402


def _run(recording: bool, short: bool, out: Path) -> dict[str, float]:
    base = load_config(None)
    config = dataclasses.replace(
        base, recording=dataclasses.replace(base.recording, enabled=recording)
    )
    cpu, wall = time.process_time(), time.perf_counter()
    summary = run_sim(config, "room", out_dir=out, short=short, stream=False)
    figures = {
        "cpu_s": time.process_time() - cpu,
        "wall_s": time.perf_counter() - wall,
        "sim_s": float(summary["sim_time_s"]),
    }
    files = sorted((out / "state" / "recordings").glob("*.mcap"))
    if files:
        size = sum(f.stat().st_size for f in files)
        payload = messages = 0
        for path in files:
            with path.open("rb") as stream:
                for _, _, message in make_reader(stream).iter_messages():
                    payload += len(message.data)
                    messages += 1
        figures.update(
            bytes=size,
            messages=messages,
            mb_per_sim_minute=size / 1e6 / (figures["sim_s"] / 60.0),
            compression_ratio=payload / size,
        )
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--full", action="store_true", help="make run's pattern, not the short one")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="robotd-bench-") as tmp:
        off = _run(False, not args.full, Path(tmp) / "off")
        on = _run(True, not args.full, Path(tmp) / "on")
    print(f"{'':14}{'cpu s':>8}{'wall s':>8}{'sim s':>8}{'MB/sim min':>12}{'ratio':>8}")
    for name, f in (("recording off", off), ("recording on", on)):
        mb = f"{f['mb_per_sim_minute']:.2f}" if "bytes" in f else "-"
        ratio = f"{f['compression_ratio']:.2f}" if "bytes" in f else "-"
        print(f"{name:14}{f['cpu_s']:8.2f}{f['wall_s']:8.2f}{f['sim_s']:8.1f}{mb:>12}{ratio:>8}")
    extra = on["cpu_s"] - off["cpu_s"]
    print(f"recording costs {extra:.2f} s CPU ({100 * extra / off['cpu_s']:.0f} %)")
    print(json.dumps({"pattern": "full" if args.full else "short", "off": off, "on": on}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
