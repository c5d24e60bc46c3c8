"""The sweep pipeline's speed: measurements per second, CPU share at 270 Hz, viewer latency.

Runs the work of a sweep step as the daemon does it: ``LidarLiteV3.measure()`` over the
emulated SMBus against the LIDAR-Lite emulator (acquisition time zero: the sensor never
makes the pipeline wait), the configured filter over the step's samples, the geometry of
Açıkel & Gökçen Eq. 5-10 with the head's mounting offsets, a :class:`SweepPoint`, and the
daemon's point store batching it to the live stream (foxglove-sdk) with a real WebSocket
viewer subscribed over loopback; recording off.

Figures (JSON, then a table):

* measurements/s at full speed, and that rate as a multiple of the LIDAR-Lite v3's 500 Hz
  maximum (goal: 40x, so a Raspberry Pi, several times slower, keeps up with headroom);
* the share of one core used when paced at the sensor's real 270 Hz;
* measurement-to-viewer latency at 270 Hz, p50 and p99 (goal: p99 under 20 ms): from the
  last sample of the oldest step in each message to the viewer having received it.

    .venv/bin/python bench/pipeline.py [--seconds S] [--samples N]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import statistics
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests.viewer, from a checkout

from drivers.emulated.lidar_lite import LidarLiteEmulator
from drivers.emulated.smbus import EmulatedSMBus
from drivers.lidar_lite import LidarLiteV3
from robot.config import Config
from robot.wiring import head_geometry
from services.filters import make_filter
from services.odometry import Pose
from services.points import PointStore
from services.stream import LiveStream
from services.sweep import step_point
from tests.viewer import view

LIDAR_MAX_HZ = 500.0
LIDAR_TYPICAL_HZ = 270.0


class Pipeline:
    def __init__(self, samples: int, stream: LiveStream) -> None:
        bus = EmulatedSMBus()
        self.angle = 0.0
        bus.attach(
            0x62,
            LidarLiteEmulator(
                lambda: 2.0 + math.sin(self.angle), acquisition_time_s=0.0, busy_polls=0
            ),
        )
        # The daemon's driver settings; no 1 ms write pause (the emulator needs none).
        self.lidar = LidarLiteV3(bus, write_settle_s=0.0, poll_interval_s=0.0)
        self.filter = make_filter("median")
        self.head = head_geometry(Config())
        self.samples = samples
        self.points = PointStore()
        self.points.stream = stream
        self.step = 0

    def run_step(self) -> int:
        """One step; returns the measurements taken."""
        self.angle += 0.01
        readings = [self.lidar.measure() for _ in range(self.samples)]
        good = [r.distance_m for r in readings if r.distance_m is not None]
        distance = self.filter.estimate(good)
        pan, tilt = (self.step % 181) - 90.0, 10.0
        stamp = time.monotonic_ns()
        point = step_point(
            station=1,
            step=self.step,
            attempt=1,
            pan_deg=pan,
            tilt_deg=tilt,
            times_ns=(stamp, stamp, stamp),
            pose=Pose(stamp, 0.5, 0.2, 0.3),
            head=self.head,
            samples_m=tuple(good),
            range_m=distance,
        )
        self.step += 1
        # As the sweep hands a step to the daemon's point store: batched to the stream.
        self.points.add(point)
        return len(readings)


def _viewer(
    port: int, latencies: list[float], stop: threading.Event, subscribed: threading.Event
) -> None:
    def on_message(log_time: int, _payload: bytes, _channel: dict[str, object]) -> None:
        # The log time is epoch time (the oldest point's), so is the receipt.
        latencies.append((time.time_ns() - log_time) / 1e6)

    asyncio.run(view(port, "/robotd/points", on_message, stop, subscribed))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="length of each run")
    parser.add_argument(
        "--samples", type=int, default=10, help="samples per step (Açıkel & Gökçen: 10)"
    )
    args = parser.parse_args()
    stream = LiveStream("127.0.0.1", 0)
    latencies: list[float] = []
    stop, subscribed = threading.Event(), threading.Event()
    viewer = threading.Thread(
        target=_viewer, args=(stream.port, latencies, stop, subscribed), daemon=True
    )
    viewer.start()
    subscribed.wait(10)
    time.sleep(0.3)
    pipeline = Pipeline(args.samples, stream)

    # Full speed.
    measurements, start = 0, time.perf_counter()
    cpu0 = time.process_time()
    while time.perf_counter() - start < args.seconds:
        measurements += pipeline.run_step()
    wall = time.perf_counter() - start
    full_rate = measurements / wall
    full_cpu = (time.process_time() - cpu0) / wall

    # Paced at the sensor's typical rate, once the viewer has drained the full-speed backlog.
    time.sleep(1.0)
    latencies.clear()
    step_period = args.samples / LIDAR_TYPICAL_HZ
    start = time.perf_counter()
    cpu0 = time.process_time()
    next_step = start
    paced = 0
    while time.perf_counter() - start < args.seconds:
        paced += pipeline.run_step()
        next_step += step_period
        delay = next_step - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    paced_wall = time.perf_counter() - start
    cpu_share = (time.process_time() - cpu0) / paced_wall
    time.sleep(0.3)
    stop.set()
    viewer.join(2)
    stream.close()
    ordered = sorted(latencies)
    p99 = ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))] if ordered else float("nan")
    result = {
        "samples_per_step": args.samples,
        "full_speed": {
            "measurements_per_s": round(full_rate),
            "ratio_to_500_hz": round(full_rate / LIDAR_MAX_HZ, 1),
            "goal_ratio": 40,
            "cpu_share_of_all_cores": round(full_cpu, 2),
        },
        "paced_270_hz": {
            "measurements_per_s": round(paced / paced_wall),
            "cpu_share_of_one_core": round(cpu_share, 3),
            "viewer_latency_ms": {
                "batches": len(latencies),
                "p50": round(statistics.median(latencies), 2) if latencies else None,
                "p99": round(p99, 2),
                "goal_p99": 20,
            },
        },
    }
    print(json.dumps(result, indent=2))
    print("\nfigure                                   value      goal")
    print(f"measurements/s, full speed          {full_rate:10.0f}")
    print(f"  ratio to the v3's 500 Hz           {full_rate / LIDAR_MAX_HZ:9.1f}x   40x")
    print(f"CPU share of one core at 270 Hz      {cpu_share * 100:9.1f}%")
    if latencies:
        print(
            f"viewer latency p50 / p99 (ms)        {statistics.median(latencies):5.2f} / {p99:5.2f}   p99 < 20"
        )


if __name__ == "__main__":
    main()
