"""The fleet on Eclipse Zenoh, over loopback only: a robot's stream to a base station, and
the base station to a real Foxglove client (``@foxglove/ws-protocol``) and a site MCAP that
``@mcap/core``'s indexed reader opens."""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

pytest.importorskip("zenoh")

from robot.base import BaseStation
from services.fleet import QUEUE_MESSAGES, FleetLink, FleetSettings, fleet_topic
from services.odometry import Pose
from tests.helpers import fleet_robot as robot
from tests.helpers import free_port, node_check, wait_for
from tests.viewer import protobuf_class

pytestmark = pytest.mark.xdist_group("fleet")


def recorded_scans(path: Path) -> list[tuple[int, float, float]]:
    """Each /r1/scan in a site MCAP, decoded with the schema recorded beside it: the
    number of ranges and where the scan was taken (x, y)."""
    out = []
    with path.open("rb") as f:
        for schema, _channel, message in make_reader(f).iter_messages(topics=["/r1/scan"]):
            assert schema is not None and schema.name == "foxglove.LaserScan"
            scan = protobuf_class(schema.data, schema.name).FromString(message.data)
            out.append((len(scan.ranges), scan.pose.position.x, scan.pose.position.y))
    return out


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
        stream.publish_scan([1.0, float("nan"), 2.0], -0.5, 0.5, (1.0, 2.0, 0.3), 0)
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
    # The base station re-serves each message at the robot's reading time on the Unix
    # epoch (its log time), which the viewer's latency (bench/fleet.py --latency) is
    # measured from: here the stream's epoch for the pose's reading, after 2020.
    assert int(topics["/r1/pose"]["logTimeNs"]) > 1_577_836_800 * 10**9, topics
    assert seen["latency"]["count"] == sum(t["count"] for t in topics.values()), seen
    assert not seen.get("errors"), seen
    assert "/r1/tf" in topics
    assert topics["/r1/scan"]["schema"] == "foxglove.LaserScan", topics
    assert recorded_scans(tmp_path / "site.mcap") == [(3, 1.0, 2.0)]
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


class CuttableProxy:
    """A loopback TCP proxy whose link can be cut: every connection closed, new ones refused
    (the listening socket closed too), until :meth:`restore`."""

    def __init__(self, target_port: int) -> None:
        self.target = target_port
        self.port = free_port()
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()
        self._server: socket.socket | None = None
        self.restore()

    def restore(self) -> None:
        server = socket.create_server(("127.0.0.1", self.port), reuse_port=False)
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._server = server
        threading.Thread(target=self._accept, args=(server,), daemon=True).start()

    def _accept(self, server: socket.socket) -> None:
        while True:
            try:
                client, _ = server.accept()
            except OSError:
                return
            upstream = socket.create_connection(("127.0.0.1", self.target))
            with self._lock:
                self._conns += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(a: socket.socket, b: socket.socket) -> None:
        try:
            while data := a.recv(65536):
                b.sendall(data)
        except OSError:
            pass
        finally:
            for s in (a, b):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)

    def cut(self) -> None:
        assert self._server is not None
        # shutdown first: close() alone leaves a thread blocked in accept() accepting.
        with contextlib.suppress(OSError):
            self._server.shutdown(socket.SHUT_RDWR)
        self._server.close()
        with self._lock:
            for s in self._conns:
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)
                s.close()
            self._conns.clear()


def _link_cut(tmp_path: Path, cut_s: float) -> None:
    base_port = free_port()
    record = tmp_path / "site.mcap"
    base = BaseStation("test", listen=(f"tcp/127.0.0.1:{base_port}",), port=0, record=record)
    proxy = CuttableProxy(base_port)
    link = FleetLink(
        FleetSettings(site="test", robot="r1", connect=(f"tcp/127.0.0.1:{proxy.port}",))
    )
    sent = 0
    try:
        assert wait_for(lambda: len(list(link.session.info.routers_zid())) == 1)

        def send(n: int) -> None:
            nonlocal sent
            for _ in range(n):
                link.offer(
                    "/robotd/status", "robotd.Status", json.dumps({"seq": sent}).encode(), sent
                )
                sent += 1
                time.sleep(0.1)  # 10 Hz, the stream's status pace

        send(10)
        proxy.cut()
        # The link is down: the robot's session has lost its router, and stays without.
        assert wait_for(lambda: not list(link.session.info.routers_zid()), cut_s)
        send(int(cut_s * 10))
        assert not list(link.session.info.routers_zid())
        proxy.restore()
        restored = time.monotonic()
        assert wait_for(lambda: len(list(link.session.info.routers_zid())) == 1, 10.0)
        reconnect_s = time.monotonic() - restored
        send(10)
        assert wait_for(lambda: base.counts.robots.get("r1", 0) >= sent, 20.0), (base.counts, sent)
    finally:
        link.close()
        proxy.cut()
        base.close()
    seqs = [
        json.loads(message.data)["seq"]
        for _, _, message in make_reader(record.open("rb")).iter_messages(topics=["/r1/status"])
    ]
    assert sorted(seqs) == list(range(sent)), seqs  # 0 lost after recovery
    print(f"reconnected {reconnect_s:.2f} s after the link returned")  # a figure, not a bound


def test_a_link_cut_for_5_s_loses_nothing_and_reconnects(tmp_path: Path) -> None:
    _link_cut(tmp_path, 5.0)


@pytest.mark.soak
def test_a_link_cut_for_30_s_loses_nothing_and_reconnects(tmp_path: Path) -> None:
    _link_cut(tmp_path, 30.0)


def test_the_base_station_measures_each_robots_clock_offset() -> None:
    """r1's clock runs 1.5 s ahead, r2's is the machine's: the NTP-style exchange finds both
    (loopback: the round trip is a millisecond or so, the offset good to half of it)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    base = BaseStation("test", listen=(endpoint,), port=0)
    ahead = FleetLink(
        FleetSettings(site="test", robot="r1", connect=(endpoint,)),
        clock_ns=lambda: time.time_ns() + 1_500_000_000,
    )
    same = FleetLink(FleetSettings(site="test", robot="r2", connect=(endpoint,)))
    try:
        assert wait_for(lambda: len(base.measure_clocks(exchanges=1)) == 2)
        clocks = base.measure_clocks()
        print("clocks (offset ns, round trip ns):", clocks)
    finally:
        ahead.close()
        same.close()
        base.close()
    offset, rtt = clocks["r1"]
    assert abs(offset - 1_500_000_000) <= max(rtt, 2_000_000), clocks
    offset, rtt = clocks["r2"]
    assert abs(offset) <= max(rtt, 2_000_000), clocks


@pytest.mark.parametrize("bad", ["r1=nan,0,0", "oops", "=1,2,3", "r1=1,2"])
def test_a_bad_start_pose_for_the_base_station_is_one_line_and_exit_2(
    bad: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from robot.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(["base", "--start", bad])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "argument --start" in err and bad in err, err


def test_the_base_station_keeps_each_robots_newest_scans_for_its_heading(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Scans (foxglove.LaserScan) are kept as their beams' ends, at most ``SCANS_KEPT`` a
    robot, the newest; one that does not decode is logged and skipped."""
    from foxglove.messages import LaserScan

    import robot.base

    monkeypatch.setattr(robot.base, "SCANS_KEPT", 3)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    base = BaseStation("test", listen=(endpoint,), port=0)
    link = FleetLink(FleetSettings(site="test", robot="r4", connect=(endpoint,)))
    try:
        assert wait_for(lambda: len(list(link.session.info.routers_zid())) == 1)
        # A robot sends a scan a second (THROTTLE_S): these are 2 s apart.
        link.offer("/robotd/scan", "foxglove.LaserScan", b"\xff\xff\xff", 1)
        for k in range(5):
            scan = LaserScan(frame_id="world", start_angle=0.0, end_angle=1.0,
                             ranges=[1.0 + k, float("nan"), 2.0])  # fmt: skip
            link.offer("/robotd/scan", "foxglove.LaserScan", scan.encode(), (k + 1) * 2_000_000_000)
        assert wait_for(lambda: base.counts.robots.get("r4", 0) == 6), base.counts
    finally:
        link.close()
        base.close()
    kept = list(base.scans["r4"])
    assert len(kept) == 3 and all(ends.shape == (2, 2) for ends in kept)
    assert [float(ends[0, 0]) for ends in kept] == pytest.approx([3.0, 4.0, 5.0])
