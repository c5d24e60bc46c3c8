"""Soak: does the daemon hold its memory, descriptors, threads and loop over hours?

Two runs, each printing samples and the slope after warm-up (JSON, then a table):

- ``--sim-hours H`` (default 6): the simulated robot in the room, URG-04LX on, recording
  on, the stream on with a viewer subscribed; one short sweep, then idle and streaming for
  H simulated hours in virtual time (the pose, the URG mapping, GPS, camera and publishing
  all keep running, as on the robot after a mission).
- ``--wall-minutes M`` (default 0: skipped): ``robotd run`` on the emulated robot as its own
  process, the same parts on, a viewer subscribed, sampled from /proc for M wall minutes.

RSS is the process's resident memory (VmRSS); the slope is a least-squares line over the
samples after the first third (warm-up: caches, the map's first growth, the pose ring
filling), in MB per hour of operation (simulated hours for the first run, wall hours for
the second). The limit in the issue this answers: <= 1 MB/h, fds and threads flat, worst
loop lag <= 50 ms.

    python bench/soak.py --sim-hours 6 --wall-minutes 30
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from robot.config import load_config  # noqa: E402
from robot.simulate import run_sim  # noqa: E402


def proc_sample(pid: int | str = "self") -> dict[str, float]:
    """RSS (MB), open descriptors and threads of a process, from /proc."""
    status = Path(f"/proc/{pid}/status").read_text()
    fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    return {
        "rss_mb": int(fields["VmRSS"].split()[0]) / 1024.0,
        "fds": float(len(os.listdir(f"/proc/{pid}/fd"))),
        "threads": float(fields["Threads"].strip()),
    }


def slope_per_hour(samples: list[dict[str, float]], key: str, clock: str) -> float:
    """Least-squares slope of ``key`` per hour of ``clock`` after the first third."""
    kept = samples[len(samples) // 3 :]
    if len(kept) < 3:
        return float("nan")
    t = np.array([s[clock] for s in kept]) / 3600.0
    y = np.array([s[key] for s in kept])
    return float(np.polyfit(t, y, 1)[0])


def _viewer(port: int, stop: threading.Event, counts: dict[str, int]) -> None:
    from tests.viewer import view

    def on_message(_t: int, payload: bytes, _channel: dict[str, Any]) -> None:
        counts["messages"] += 1
        counts["bytes"] += len(payload)

    with contextlib.suppress(OSError):  # the daemon went away first
        asyncio.run(view(port, "/robotd/points", on_message, stop))


def sim_soak(hours: float, sample_every_s: float = 300.0) -> dict[str, Any]:
    base = load_config(None)
    config = dataclasses.replace(
        base,
        urg=dataclasses.replace(base.urg, enabled=True),
        stream=dataclasses.replace(base.stream, port=0),
    )
    samples: list[dict[str, float]] = []
    counts = {"messages": 0, "bytes": 0}
    stop_viewer = threading.Event()
    holder: dict[str, Any] = {}
    wall0 = time.monotonic()

    def on_daemon(daemon: Any) -> None:
        holder["daemon"] = daemon

    async def sampler() -> None:
        loop = asyncio.get_running_loop()
        start = loop.time()
        while True:
            daemon = holder["daemon"]
            if "viewer" not in holder and daemon.stream is not None:
                holder["viewer"] = threading.Thread(
                    target=_viewer, args=(daemon.stream.port, stop_viewer, counts), daemon=True
                )
                holder["viewer"].start()
            sample = proc_sample()
            sample["sim_s"] = loop.time() - start
            sample["wall_s"] = time.monotonic() - wall0
            sample["loop_lag_ms"] = daemon.loop_lag_s * 1e3
            holder["lag_where"] = getattr(loop, "longest_stall_what", "")
            sample["viewer_messages"] = float(counts["messages"])
            samples.append(sample)
            print(
                f"  sim {sample['sim_s'] / 3600:5.2f} h  wall {sample['wall_s']:7.0f} s  "
                f"rss {sample['rss_mb']:7.1f} MB  fds {sample['fds']:3.0f}  "
                f"threads {sample['threads']:3.0f}  lag {sample['loop_lag_ms']:5.1f} ms",
                flush=True,
            )
            await asyncio.sleep(sample_every_s)

    with tempfile.TemporaryDirectory() as tmp:
        run_sim(
            config,
            "room",
            out_dir=Path(tmp),
            short=True,
            idle_s=hours * 3600.0,
            max_sim_s=hours * 3600.0 + 3600.0,
            on_daemon=on_daemon,
            background=[("soak-sampler", sampler())],
        )
    stop_viewer.set()
    return {
        "run": f"simulated, {hours:g} h",
        "samples": samples,
        "rss_slope_mb_per_h": slope_per_hour(samples, "rss_mb", "sim_s"),
        "fds_slope_per_h": slope_per_hour(samples, "fds", "sim_s"),
        "threads_slope_per_h": slope_per_hour(samples, "threads", "sim_s"),
        "worst_loop_lag_ms": max(s["loop_lag_ms"] for s in samples),
        "worst_loop_lag_where": holder.get("lag_where", ""),
        "viewer_messages": counts["messages"],
        "wall_s": round(time.monotonic() - wall0, 1),
        "mission_points": holder["daemon"].result.points_ok,
    }


def wall_soak(minutes: float, sample_every_s: float = 30.0) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "robotd.toml"
        with socket_port() as port:
            pass
        # A short sweep (259 steps, under a minute): what is measured after the warm-up is
        # the daemon idle after its mission, mapping, streaming and recording.
        config.write_text(
            f'[robot]\nstate_dir = "{tmp}/state"\n[urg]\nenabled = true\n'
            "[sweep]\npan_from_deg = -90\npan_to_deg = 90\npan_step_deg = 5\n"
            "tilt_from_deg = 0\ntilt_to_deg = 30\ntilt_step_deg = 5\n"
            f"[stream]\nport = {port}\n"
        )
        process = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "robot.cli",
                "--config",
                str(config),
                "run",
                "--out",
                f"{tmp}/out",
            ],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=open(Path(tmp) / "stderr.log", "w"),  # noqa: SIM115
        )
        stop_viewer = threading.Event()
        counts = {"messages": 0, "bytes": 0}
        time.sleep(5.0)
        viewer = threading.Thread(target=_viewer, args=(port, stop_viewer, counts), daemon=True)
        viewer.start()
        samples: list[dict[str, float]] = []
        start = time.monotonic()
        try:
            while time.monotonic() - start < minutes * 60.0 and process.poll() is None:
                sample = proc_sample(process.pid)
                sample["wall_s"] = time.monotonic() - start
                sample["viewer_messages"] = float(counts["messages"])
                samples.append(sample)
                print(
                    f"  wall {sample['wall_s']:7.0f} s  rss {sample['rss_mb']:7.1f} MB  "
                    f"fds {sample['fds']:3.0f}  threads {sample['threads']:3.0f}",
                    flush=True,
                )
                time.sleep(sample_every_s)
        finally:
            sent = time.monotonic()
            process.terminate()
            code = process.wait(timeout=60)
            stop_s = time.monotonic() - sent
            stop_viewer.set()
        lags = [
            float(line.rsplit("lag_ms=", 1)[1].split()[0])
            for line in (Path(tmp) / "stderr.log").read_text().splitlines()
            if "event loop stalled" in line
        ]
    return {
        "run": f"robotd run, {minutes:g} wall minutes",
        "samples": samples,
        "rss_slope_mb_per_h": slope_per_hour(samples, "rss_mb", "wall_s"),
        "fds_slope_per_h": slope_per_hour(samples, "fds", "wall_s"),
        "threads_slope_per_h": slope_per_hour(samples, "threads", "wall_s"),
        "stalls_over_100_ms": len(lags),
        "worst_logged_stall_ms": max(lags, default=0.0),
        "viewer_messages": counts["messages"],
        "sigterm_exit": code,
        "sigterm_seconds": round(stop_s, 2),
    }


class socket_port:
    """A free loopback port (bound, read, released)."""

    def __enter__(self) -> int:
        import socket

        self._sock = socket.socket()
        self._sock.bind(("127.0.0.1", 0))
        port: int = self._sock.getsockname()[1]
        return port

    def __exit__(self, *exc: object) -> None:
        self._sock.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sim-hours", type=float, default=6.0)
    parser.add_argument("--wall-minutes", type=float, default=0.0)
    parser.add_argument("--json", metavar="FILE", help="also write the figures here")
    args = parser.parse_args()
    results = []
    if args.sim_hours > 0:
        print(f"simulated soak, {args.sim_hours:g} h:", flush=True)
        results.append(sim_soak(args.sim_hours))
    if args.wall_minutes > 0:
        print(f"wall-clock soak, {args.wall_minutes:g} min:", flush=True)
        results.append(wall_soak(args.wall_minutes))
    figures = [{k: v for k, v in r.items() if k != "samples"} for r in results]
    print(json.dumps(figures, indent=2))
    print(f"\n{'run':32} {'RSS MB/h':>9} {'fds/h':>7} {'threads/h':>10}")
    for r in figures:
        print(
            f"{r['run']:32} {r['rss_slope_mb_per_h']:9.3f} {r['fds_slope_per_h']:7.2f} "
            f"{r['threads_slope_per_h']:10.2f}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
