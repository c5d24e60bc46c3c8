"""The fleet on Eclipse Zenoh, over loopback only: a robot's stream to a base station, and
the base station to a real Foxglove client (``@foxglove/ws-protocol``) and a site MCAP that
``@mcap/core``'s indexed reader opens."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("zenoh")

from robot.base import BaseStation
from services.fleet import QUEUE_MESSAGES, FleetLink, FleetSettings, fleet_topic
from services.odometry import Pose
from services.stream import LiveStream
from tests.helpers import node_check

pytestmark = pytest.mark.xdist_group("fleet")


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def wait_for(condition: Any, timeout_s: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return bool(condition())


def robot(endpoint: str, name: str = "r1") -> tuple[LiveStream, FleetLink]:
    stream = LiveStream(port=0)
    link = FleetLink(FleetSettings(site="test", robot=name, connect=(endpoint,)))
    stream.tap = link.offer
    return stream, link


def test_a_base_station_that_starts_late_catches_up_and_serves_one_foxglove_view(
    tmp_path: Path,
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stream, link = robot(endpoint)
    base: BaseStation | None = None
    try:
        # The robot runs before there is any base station: nothing waits for one.
        for i in range(20):
            stream.publish_pose(Pose(i * 100_000_000, 0.1 * i, 0.0, 0.0))
        stream.publish_status({"station": 1, "steps": 3}, 0)
        assert wait_for(lambda: link.sent == link.offered)
        base = BaseStation("test", listen=(endpoint,), port=0, record=tmp_path / "site.mcap")
        # Its history: every pose sent before it was up, from the robot's cache.
        assert wait_for(lambda: base is not None and base.counts.robots.get("r1", 0) >= 21), (
            base.counts
        )
        assert wait_for(lambda: "r1" in base.counts.alive)
        stop = threading.Event()

        def drive() -> None:
            i = 20
            while not stop.is_set():
                stream.publish_pose(Pose(i * 100_000_000, 0.1 * i, 0.0, 0.0))
                i += 1
                time.sleep(0.05)

        mover = threading.Thread(target=drive, daemon=True)
        mover.start()
        seen = node_check("ws_view.mjs", str(base.port), "3")
        stop.set()
        mover.join()
    finally:
        link.close()
        stream.close()
        if base is not None:
            base.close()
    topics = seen["topics"]
    assert topics["/r1/pose"]["schema"] == "foxglove.PoseInFrame", topics
    assert topics["/r1/pose"]["count"] > 0
    assert not seen.get("errors"), seen
    assert "/r1/tf" in topics
    recorded = node_check("mcap_indexed.mjs", str(tmp_path / "site.mcap"))
    assert recorded["topics"]["/r1/pose"] >= 21, recorded
    assert recorded["topics"]["/r1/status"] == 1
    assert base.counts.undecodable == 0


def test_with_no_base_station_the_robot_never_waits_and_its_queue_is_bounded() -> None:
    link = FleetLink(
        FleetSettings(site="test", robot="r2", connect=(f"tcp/127.0.0.1:{free_port()}",))
    )
    try:
        for i in range(3 * QUEUE_MESSAGES):
            link.offer("/robotd/pose", "foxglove.PoseInFrame", b"x" * 100, i)
        assert link.offered == 3 * QUEUE_MESSAGES
        assert len(link._queue) <= QUEUE_MESSAGES
    finally:
        link.close()


def test_a_message_of_an_unknown_schema_is_counted_not_served() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    base = BaseStation("test", listen=(endpoint,), port=0)
    link = FleetLink(FleetSettings(site="test", robot="r3", connect=(endpoint,)))
    try:
        link.offer("/robotd/odd", "foxglove.NoSuchMessage", b"\x00\x01", 1)
        link.offer("/robotd/odd2", "not a schema!", b"\x00\x01", 1)
        assert wait_for(lambda: base.counts.undecodable == 2), base.counts
    finally:
        link.close()
        base.close()
    assert base.counts.messages == 0


def test_names_and_topics() -> None:
    assert fleet_topic("/robotd/map_path") == "map_path" and fleet_topic("/tf") == "tf"
    with pytest.raises(ValueError, match="fleet robot"):
        FleetSettings(site="s", robot="r1/../r2")
    with pytest.raises(ValueError, match="fleet site"):
        FleetSettings(site="", robot="r1")


def test_a_simulated_robot_with_a_fleet_link_reaches_the_base_station(tmp_path: Path) -> None:
    """The daemon itself (``robotd sim``, the room, short) with ``[fleet]`` on: its stream's
    topics arrive at the base station under its name, and the mission is the same."""
    import dataclasses

    from robot.config import load_config
    from robot.simulate import run_sim

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    base = BaseStation("test", listen=(endpoint,), port=0)
    try:
        config = load_config(None)
        config = dataclasses.replace(
            config,
            stream=dataclasses.replace(config.stream, port=0),
            fleet=dataclasses.replace(
                config.fleet, enabled=True, site="test", robot="sim1", connect=(endpoint,)
            ),
        )
        summary = run_sim(config, "room", out_dir=tmp_path, short=True, stream=True)
        assert wait_for(lambda: base.counts.robots.get("sim1", 0) > 50), base.counts
        topics = set(base._channels)
    finally:
        base.close()
    assert {"/sim1/pose", "/sim1/points", "/sim1/status", "/sim1/map"} <= topics, topics
    assert summary["points"] > 0 and summary["steps_failed"] == 0
