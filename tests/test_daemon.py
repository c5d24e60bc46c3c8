"""The daemon end to end: `robotd run` on the emulated robot, and a real viewer on its stream."""

from __future__ import annotations

import asyncio
import math
import struct
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from robot.config import load_config
from robot.daemon import Daemon
from robot.sim.scenarios import scenario
from robot.simulate import run_sim
from services.export import read_ply
from tests.helpers import robotd, run_config, run_robotd
from tests.viewer import protobuf_decoder, view

ROOT = Path(__file__).resolve().parents[1]


def test_robotd_run_on_the_emulated_robot_puts_every_point_on_the_true_surfaces(
    tmp_path: Path,
) -> None:
    """The threaded, wall-clock path: drivers in worker threads, the body moved by a thread."""
    config = tmp_path / "robotd.toml"
    config.write_text(
        f'[robot]\nstate_dir = "{tmp_path / "state"}"\n'
        "[sweep]\npan_from_deg = -40\npan_to_deg = 40\npan_step_deg = 20\n"
        "tilt_from_deg = -10\ntilt_to_deg = 10\ntilt_step_deg = 10\nsamples = 5\n"
        "[stream]\nenabled = false\n"
    )
    out = tmp_path / "out"
    done = run_robotd(robotd(config, "run", "--once", "--out", str(out)))
    assert done.returncode == 0, done.stderr[-2000:]
    assert "15 points, 0 failed steps" in done.stdout
    cloud = read_ply((out / "cloud.ply").read_bytes())
    assert len(cloud) == 15  # every step of the sweep yields a point
    # The emulated robot stands at the room scenario's first station, facing its centre.
    room = scenario("room")
    x0, y0 = room.stations[0]
    xyz = np.column_stack([cloud["x"] + x0, cloud["y"] + y0, cloud["z"]]).astype(np.float64)
    distance = room.world.distance_to_surfaces(xyz)
    assert float(distance.max()) < 0.03, distance


def _view_points(
    port: int, done: threading.Event, subscribed: threading.Event
) -> list[tuple[float, float, float]]:
    """A real viewer: subscribe to /robotd/points and decode every PointCloud."""
    points: list[tuple[float, float, float]] = []
    decoders: dict[str, Any] = {}

    def on_message(_log_time: int, payload: bytes, channel: dict[str, Any]) -> None:
        assert channel["schemaName"] == "foxglove.PointCloud"
        if "cloud" not in decoders:
            decoders["cloud"] = protobuf_decoder(channel["schema"], "foxglove.PointCloud")
        cloud = decoders["cloud"].FromString(payload)
        for i in range(0, len(cloud.data), cloud.point_stride):
            points.append(struct.unpack_from("<fff", cloud.data, i))

    asyncio.run(view(port, "/robotd/points", on_message, done, subscribed))
    return points


def test_a_viewer_decodes_the_points_written_to_cloud_ply(tmp_path: Path) -> None:
    base = load_config(None)
    ports: list[int] = []
    ready = threading.Event()
    subscribed = threading.Event()
    finished = threading.Event()

    def hold_until_viewer(daemon: Daemon) -> None:
        # Start the mission only once the viewer is subscribed.
        original = daemon.mission.run

        async def mission() -> None:
            while daemon.stream is None:
                await asyncio.sleep(0.01)
            ports.append(daemon.stream.port)
            ready.set()
            # Simulated time would race ahead of the viewer: wait in real time.
            await asyncio.to_thread(subscribed.wait, 20)
            # Until the server has applied the subscription (the status counts subscribed
            # viewers); pytest-timeout bounds the wait.
            while daemon.status()["viewers"] < 1:
                await asyncio.to_thread(time.sleep, 0.01)
            result["viewers"] = daemon.status()["viewers"]
            await original()

        daemon.mission.run = mission  # type: ignore[method-assign]

    import dataclasses

    base = dataclasses.replace(base, stream=dataclasses.replace(base.stream, port=0))
    result: dict[str, Any] = {}

    def run() -> None:
        try:
            result["summary"] = run_sim(
                base, "room", out_dir=tmp_path, short=True, on_daemon=hold_until_viewer
            )
        finally:
            finished.set()

    worker = threading.Thread(target=run)
    worker.start()
    assert ready.wait(30)
    received = _view_points(ports[0], finished, subscribed)
    worker.join(60)
    cloud = read_ply((tmp_path / "cloud.ply").read_bytes())
    written = {
        (float(x), float(y), float(z))
        for x, y, z in zip(cloud["x"], cloud["y"], cloud["z"], strict=True)
    }
    assert len(received) == len(cloud) == result["summary"]["points"]
    assert set(received) == written
    assert result["viewers"] == 1  # the status line counts the subscribed viewer


def test_stream_refuses_a_non_loopback_bind_unless_configured(tmp_path: Path) -> None:
    from robot.config import ConfigError

    config = tmp_path / "robotd.toml"
    config.write_text('[stream]\nhost = "0.0.0.0"\n')
    with pytest.raises(ConfigError, match="not loopback"):
        load_config(config)
    config.write_text('[stream]\nhost = "0.0.0.0"\nallow_remote = true\n')
    assert load_config(config).stream.allow_remote
    from services.stream import LiveStream

    with pytest.raises(ValueError, match="not loopback"):
        LiveStream("0.0.0.0", 0)  # noqa: S104 - the refusal is what is tested


def test_pose_message_orientation_is_the_yaw() -> None:
    from services.foxglove_messages import yaw_quaternion

    assert yaw_quaternion(math.pi / 2) == pytest.approx((0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)))


def test_sigterm_mid_sweep_stops_cleanly_with_outputs_written(tmp_path: Path) -> None:
    import signal

    config = run_config(
        tmp_path,
        "[sweep]\npan_step_deg = 5\ntilt_from_deg = 0\ntilt_to_deg = 20\ntilt_step_deg = 5\nsamples = 10\n"
        "[stream]\nenabled = false\n",
    )
    out = tmp_path / "out"
    process = subprocess.Popen(
        robotd(config, "run", "--out", str(out)),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    assert process.stderr is not None
    deadline = time.monotonic() + 60
    for line in process.stderr:  # wait until it is sweeping
        if "sweep start" in line or time.monotonic() > deadline:
            break
    time.sleep(1.0)
    process.send_signal(signal.SIGTERM)
    # The bound is systemd's TimeoutStopSec (10 s); how fast it stops is bench/soak.py's.
    stdout, stderr = process.communicate(timeout=10)
    assert process.returncode == 0, stderr[-2000:]
    cloud = read_ply((out / "cloud.ply").read_bytes())
    assert 0 < len(cloud) < 37 * 5  # measured up to the signal, not the whole sweep
    assert "points" in stdout
