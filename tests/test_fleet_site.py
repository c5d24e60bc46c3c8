"""The fleet's site: simulated robots reaching a base station, logins and access rules,
the site map merged from the robots' maps, and a base station restarted mid-mission
(robot/base.py, robot/fleet_sim.py, services/mapping/merge.py), over loopback only."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

pytest.importorskip("zenoh")

from mcap.reader import make_reader

from robot.base import BaseStation
from services.fleet import FleetLink, FleetSettings
from services.odometry import Pose
from tests.helpers import fleet_robot as robot
from tests.helpers import free_port, wait_for

pytestmark = pytest.mark.xdist_group("fleet")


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


def test_robots_log_in_and_each_publishes_under_its_own_name_only(tmp_path: Path) -> None:
    """A base station with users: the right password gets through; a wrong one is not
    connected; r1 putting under r2's keys, or posing as r2, is denied."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    base = BaseStation("test", listen=(endpoint,), port=0, users={"r1": "s3cret", "r2": "other"})

    def link(robot: str, user: str, password: str) -> FleetLink:
        return FleetLink(
            FleetSettings(
                site="test", robot=robot, connect=(endpoint,), user=user, password=password
            )
        )

    good, wrong, impostor = (
        link("r1", "r1", "s3cret"),
        link("r1", "r1", "guess"),
        link("r2", "r1", "s3cret"),
    )
    try:
        assert wait_for(lambda: len(list(good.session.info.routers_zid())) == 1)
        i = 0

        def streaming() -> bool:  # all three stream at 20 Hz, as robots do
            nonlocal i
            for each in (good, wrong, impostor):
                each.offer("/robotd/pose", "foxglove.PoseInFrame", b"", i)
            good.session.put("robotd/test/r2/pose", b"spoofed")  # r1's session, r2's key
            i += 1
            return base.counts.robots.get("r1", 0) >= 20

        assert wait_for(streaming), base.counts
        for _ in range(20):  # a second more for anything that should not arrive to arrive
            streaming()
            time.sleep(0.05)
        assert not list(wrong.session.info.routers_zid())  # refused at login
    finally:
        for each in (good, wrong, impostor):
            each.close()
        base.close()
    assert "r2" not in base.counts.robots, base.counts
    assert base.counts.alive <= {"r1"}


def test_a_users_file_readable_by_others_is_refused(tmp_path: Path) -> None:
    from robot.base import read_users

    users = tmp_path / "users"
    users.write_text("r1:pw\n# comment\n\nr2:pw2\n")
    users.chmod(0o644)
    with pytest.raises(ValueError, match="readable by others"):
        read_users(users)
    users.chmod(0o600)
    assert read_users(users) == {"r1": "pw", "r2": "pw2"}
    users.write_text("r1 pw\n")
    with pytest.raises(ValueError, match="expected robot:password"):
        read_users(users)


@pytest.mark.parametrize("robots", [3, 5])
def test_a_simulated_fleet_maps_the_hall_into_one_site_map(tmp_path: Path, robots: int) -> None:
    """``robotd sim --fleet N``: N robot processes, one base station, loopback only.
    Every robot finishes and reaches the base station within the traffic bound, and
    registration brings the robots' placements nearer the truth, on average, than the start
    poses they were configured with (bench/fleet.py has the figures)."""
    from robot.config import load_config
    from robot.fleet_sim import run_fleet

    summary = run_fleet(load_config(None), robots, out_dir=tmp_path, seed=0, short=True)
    assert summary["exit_codes"] == [0] * robots
    assert set(summary["messages"]) == {f"r{k + 1}" for k in range(robots)}
    assert all(0 < kb <= 100 for kb in summary["traffic_kb_per_simulated_s"].values()), summary
    # Registration, trusted matches only, brings the robots nearer their true places.
    alignments = list(summary["alignment"].values())
    configured = sum(a["configured_m_deg"][0] for a in alignments) / len(alignments)
    registered = sum(a["registered_m_deg"][0] for a in alignments) / len(alignments)
    assert registered < configured, summary
    assert all(a["registered_m_deg"][1] < 1.0 for a in alignments), summary
    assert summary["site_map"]["occupied_cells"] > 1000
    # The site map went to the viewers, into the site recording, with the placements.
    with (tmp_path / "site.mcap").open("rb") as f:
        seen = [c.topic for _, c, _ in make_reader(f).iter_messages()]
    topics = set(seen)
    assert {"/site/map", "/site/placements", "/r1/map", "/r3/pose"} <= topics, topics
    # Merged while the robots drove (every 10 s of a run of about a minute), not only once
    # they were done: that would be one site map.
    assert seen.count("/site/map") >= 3, seen.count("/site/map")
    assert (tmp_path / "site_map.png").stat().st_size > 0


def test_a_base_station_restarted_mid_mission_has_the_site_map_back_from_the_robots_caches() -> (
    None
):
    """The base station goes down while a robot maps and comes back on the same endpoint:
    the robot's cache gives it the newest map again (not the robot re-sending it), and the
    site map is merged from it (within the wait below's 10 s)."""
    import numpy as np

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stream, link = robot(endpoint)
    starts = {"r1": (0.0, 0.0, 0.0)}
    first = BaseStation("test", listen=(endpoint,), port=0, starts=starts)
    second: BaseStation | None = None
    cells = np.full((50, 80), 255, dtype=np.uint8)
    cells[10, 5:75] = 100  # a wall
    cells[11:40, 5:75] = 5  # free space before it
    try:
        stream.publish_map(cells, (-1.0, -1.0), 0.04, (0.0, 0.0, 0.0), 1_000_000_000)
        assert wait_for(lambda: "r1" in first.maps)
        first.close()
        # While it is down the robot goes on, but its map does not change (no new map sent).
        for i in range(10):
            stream.publish_pose(Pose(2_000_000_000 + i, 0.0, 0.0, 0.0))
        second = BaseStation("test", listen=(endpoint,), port=0, starts=starts)
        up = time.monotonic()
        assert wait_for(lambda: second is not None and "r1" in second.maps, 10.0), second.counts
        site = second.publish_site_map()
        print(f"site map back {time.monotonic() - up:.2f} s after the restart")  # a figure
    finally:
        link.close()
        stream.close()
        if second is not None:
            second.close()
    assert site is not None
    occupied = (site.cells >= 65) & (site.cells != 255)
    assert int(occupied.sum()) >= 60  # the wall is in the site map


def test_the_site_frame_is_put_on_the_truth_by_every_robots_start() -> None:
    """The fleet's score aligns the site frame on all the robots' starts at once (least
    squares over their positions): a site frame moved by 0.39 m and 0.5° is found again
    exactly; with 2 cm of scatter on the five starts and every heading 0.3° off (the
    compasses', which the maps turn with), to 0.05° and 1 cm, the headings not counted. One
    robot: its own start."""
    import math
    import random

    from robot.fleet_sim import _aligned
    from services.mapping.corrections import inverse
    from services.mapping.mapper import compose

    rng = random.Random(7)
    truth = {f"r{k}": (2.5 + 5.0 * k, 3.0 + rng.uniform(-1, 1), 0.0) for k in range(5)}
    move = (0.3, -0.25, math.radians(0.5))  # the site frame onto the true one
    placed = {r: compose(inverse(move), p) for r, p in truth.items()}
    found = _aligned(placed, truth)
    assert math.hypot(found[0] - move[0], found[1] - move[1]) < 1e-9
    assert abs(found[2] - move[2]) < 1e-12
    scattered = {r: (x + rng.gauss(0, 0.02), y + rng.gauss(0, 0.02), th + math.radians(0.3))
                 for r, (x, y, th) in placed.items()}  # fmt: skip
    found = _aligned(scattered, truth)
    assert abs(math.degrees(found[2] - move[2])) < 0.05  # 0.017°: not the headings' 0.3°
    assert math.hypot(found[0] - move[0], found[1] - move[1]) < 0.01
    one = _aligned({"r1": placed["r0"]}, {"r1": truth["r0"]})
    assert compose(one, placed["r0"]) == pytest.approx(truth["r0"])
