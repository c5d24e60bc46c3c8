"""The simulated robot: every scenario against its truth, determinism, the same code paths."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from gpiozero import AngularServo, RotaryEncoder

from drivers.emulated.smbus import EmulatedSMBus
from drivers.emulated.timing import ManualTiming
from drivers.lidar_lite import LidarLiteV3
from robot.config import load_config
from robot.daemon import Daemon
from robot.hardware import build_robot
from robot.sim.robot import SimPinFactory, SimRobot
from robot.sim.scenarios import scenario
from robot.sim.world import Walker
from robot.simulate import run_sim, sim_config
from services.export import read_ply


def short_run(out: Path, name: str = "room", seed: int = 0, **kw: Any) -> dict[str, Any]:
    return run_sim(load_config(None), name, out_dir=out, short=True, seed=seed, stream=False, **kw)


@pytest.fixture(scope="module")
def room(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("room")
    return short_run(out), out


def test_room_summary_meets_its_truth(room: tuple[dict[str, Any], Path]) -> None:
    summary, out = room
    assert summary["steps_failed"] == 0
    assert summary["points"] == summary["steps"] == 3 * 217  # every step yields a point
    assert summary["cloud_rms_to_true_surfaces_m"]["under_5_m"] <= 0.03
    for station in summary["stations"]:
        assert station["reached"]
        assert station["position_error_m"] <= 0.05
        assert station["yaw_error_deg"] <= 1.0
    assert len(summary["pauses"]) >= 1  # the person walked by during station 2
    assert summary["person_moving_in_view"]
    assert summary["points_taken_while_person_moved_in_view"] == 0
    assert summary["gps"]["anchor"] is None  # indoors: no fix, local coordinates only
    for name in (
        "cloud.ply",
        "cloud.pcd",
        "path.csv",
        "cloud_top.png",
        "cloud_perspective.png",
        "summary.json",
    ):
        assert (out / name).stat().st_size > 0
    assert json.loads((out / "summary.json").read_text())["points"] == summary["points"]


def test_room_outputs_parse(room: tuple[dict[str, Any], Path]) -> None:
    summary, out = room
    cloud = read_ply((out / "cloud.ply").read_bytes())
    assert len(cloud) == summary["points"]
    assert set(np.unique(cloud["station"])) == {1, 2, 3}
    pcd = (out / "cloud.pcd").read_bytes()
    assert pcd.startswith(b"# .PCD v0.7") and f"POINTS {summary['points']}\n".encode() in pcd
    assert (out / "path.csv").read_text().startswith("unix_time_s,x_m,y_m,yaw_deg\n")
    assert (out / "cloud_top.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_same_seed_same_cloud_bit_for_bit(
    room: tuple[dict[str, Any], Path], tmp_path: Path
) -> None:
    _, out = room
    short_run(tmp_path)
    assert (tmp_path / "cloud.ply").read_bytes() == (out / "cloud.ply").read_bytes()


@pytest.mark.parametrize("name", ["trees", "hall", "yard"])
def test_every_scenario_runs_to_completion_against_its_truth(name: str, tmp_path: Path) -> None:
    summary = short_run(tmp_path, name)
    # Outdoors about a third of the steps have a target within 40 m (yard: 93-105 of 285
    # over seeds 0-2, depending on where the robot ends up facing).
    assert summary["points"] >= 90
    # The only failures are steps that see nothing within 40 m (the sky outdoors).
    assert set(summary["failures"]) <= {"no valid sample: invalid signal"}
    if name == "hall":
        assert summary["steps_failed"] == 0
    for station in summary["stations"]:
        assert station["position_error_m"] <= 0.05
        assert station["yaw_error_deg"] <= 1.0
    if name in ("hall", "yard"):  # static worlds: the cloud lies on their surfaces
        assert summary["cloud_rms_to_true_surfaces_m"]["under_5_m"] <= 0.03
    if name in ("yard", "trees"):  # outdoors: geo-referenced by the first fix
        anchor = summary["gps"]["anchor"]
        origin = scenario(name).gps_origin
        assert anchor is not None and origin is not None
        # GPS noise is about a metre: the anchor lies within a few metres of the truth.
        assert abs(anchor["latitude_deg"] - origin[0]) * 111_000 < 6
        assert (tmp_path / "path.geojson").exists()


def test_the_hall_loop_comes_back_to_its_start_on_a_map_that_holds(tmp_path: Path) -> None:
    """Round two pillars of the hall (35 m) with a URG and back to the first station. The
    pose graph searches for the loop where the robot comes back; its scan matching alone
    now holds the map (1.4 cm and 0.14 degrees off at the end, 91 % of the map's cells
    within 6 cm of a wall, seed 0), and the candidates, a few centimetres from where the
    robot already is, score under the threshold (docs/mapping.md). The closure itself, and
    the rebuild after it, are tests/test_live_loops.py's."""
    pytest.importorskip("gtsam")
    summary = short_run(tmp_path, "hall-loop")
    stations = summary["stations"]
    assert len(stations) == 5 and all(s["reached"] for s in stations)
    first, last = stations[0]["truth"], stations[-1]["truth"]
    # Back where it started, to its odometry's drift over the loop (6 cm).
    assert abs(first["x_m"] - last["x_m"]) < 0.15 and abs(first["y_m"] - last["y_m"]) < 0.15
    urg = summary["occupancy_map"]
    assert urg["mapper"] == "pose graph", urg
    assert urg["loop_closures_accepted"] + urg["loop_closures_rejected"] >= 1, urg
    assert urg["final_pose_error_m"] < 0.04 and urg["final_yaw_error_deg"] < 0.5, urg
    assert urg["within_tolerance"] >= 0.85, urg


def test_after_a_stretch_that_sees_nothing_the_compass_holds_the_new_walls(
    tmp_path: Path,
) -> None:
    """The hall's middle strip: the URG sees nothing within its range for 35 s. The first
    walls after were matched 1.2 degrees off, every match after followed them, and the robot
    ended 14 cm and 1.2 degrees off with 69 % of its wall cells within 6 cm (seed 0); with
    the compass holding the heading where the returns come back, 1.8 cm, 0.05 degrees and
    82 % (and with the scans taken while steering kept out of the map too, 1.6 cm, 0.24
    degrees and 89 %; with a scan mapped only after five steady ones, 1.4 cm, 0.03 degrees
    and 99.9 %; docs/mapping.md)."""
    urg = short_run(tmp_path, "hall@2/5")["occupancy_map"]
    assert urg["source"] == "urg"
    assert urg["final_yaw_error_deg"] < 0.2 and urg["final_pose_error_m"] < 0.04, urg
    assert urg["within_tolerance"] >= 0.95, urg


def test_a_busy_machine_maps_the_same_as_an_idle_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Simulated time does not depend on how fast the machine is: with every URG scan
    20 ms late in real time (a fleet of five on two cores), the URG's map is the same."""
    import time

    base = load_config(None)
    config = dataclasses.replace(base, urg=dataclasses.replace(base.urg, enabled=True))

    def urg_map(out: Path) -> dict[str, Any]:
        summary = run_sim(config, "room", out_dir=out, short=True, stream=False)
        return {k: v for k, v in summary["occupancy_map"].items() if k != "ms_per_scan_median"}

    idle = urg_map(tmp_path / "idle")
    scan = SimRobot._urg_scan

    def late_scan(self: SimRobot) -> Any:
        time.sleep(0.02)
        return scan(self)

    monkeypatch.setattr(SimRobot, "_urg_scan", late_scan)
    assert urg_map(tmp_path / "busy") == idle


def test_simulated_sensors_run_the_real_drivers(tmp_path: Path) -> None:
    chosen = scenario("room")
    config = sim_config(load_config(None), chosen, out_dir=tmp_path, short=True, seed=0)
    timing = ManualTiming()
    sim = SimRobot(config, chosen, timing=timing, threaded=False)
    robot = build_robot(config, emulator=sim, timing=timing, inline=True)
    try:
        assert isinstance(robot.lidar, LidarLiteV3)
        assert isinstance(robot.i2c, EmulatedSMBus) and robot.i2c is sim.bus
        reading = robot.lidar.measure()
        assert reading.ok and sim.bus.transactions[0x62] >= 4 and sim.lidar.commands
        assert sim.lidar.repeated_start_reads == 0
        assert robot.gps is not None and sim.gps_port.startswith("/dev/pts/")
        assert robot.gps.port.port == sim.gps_port  # type: ignore[attr-defined]
        assert robot.left_encoder is not None
        assert isinstance(robot.left_encoder.device, RotaryEncoder)
        assert isinstance(robot.left_encoder.device.pin_factory, SimPinFactory)
        assert robot.pan is not None and isinstance(robot.pan.output.device, AngularServo)  # type: ignore[attr-defined]
        robot.pan.move_to(30.0)
        assert sim.pin_factory.pin(config.pan.pin).frequency == 50
    finally:
        robot.close()


def test_motion_burst_mid_sweep_pauses_and_remeasures(tmp_path: Path) -> None:
    def walk_in_front(daemon: Daemon) -> None:
        sim = daemon.robot.emulator
        assert isinstance(sim, SimRobot)

        def start() -> None:
            # A person crosses in front of station 1, in the camera's view, mid-sweep.
            sim.world.walkers[0] = Walker(
                ((4.3, 0.4), (3.0, 3.1)), speed_m_s=1.0, start_s=sim.timing.monotonic()
            )

        sim.at(25.0, start)

    summary = short_run(tmp_path, on_daemon=walk_in_front)
    first = [p for p in summary["pauses"] if p["start_s"] < 40]
    assert first, summary["pauses"]
    assert summary["steps_remeasured"] >= 1
    assert summary["points"] == summary["steps"]  # no step lost
    assert summary["points_taken_while_person_moved_in_view"] == 0


def test_five_percent_nack_completes_with_every_step_measured_or_marked(tmp_path: Path) -> None:
    base = load_config(None)
    base = dataclasses.replace(
        base, emulation=dataclasses.replace(base.emulation, faults=("lidar.nack",))
    )
    summary = run_sim(base, "room", out_dir=tmp_path, short=True, stream=False)
    assert summary["steps"] == 3 * 217
    assert summary["points"] + summary["steps_failed"] == summary["steps"]
    assert summary["cloud_rms_to_true_surfaces_m"]["under_5_m"] <= 0.03


def test_lidar_gone_for_5_s_degrades_and_resumes(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    def unplug(daemon: Daemon) -> None:
        sim = daemon.robot.emulator
        assert isinstance(sim, SimRobot)

        def unplug_now() -> None:
            sim.bus.detach(0x62)

        sim.at(20.0, unplug_now)
        sim.at(25.0, lambda: sim.bus.attach(0x62, sim.lidar))

    caplog.set_level("INFO")
    summary = short_run(tmp_path, on_daemon=unplug)
    assert summary["lidar_outages"] == 1
    assert summary["points"] == summary["steps"]  # the steps it missed were measured again
    messages = [r.getMessage() for r in caplog.records]
    assert any(m.startswith("lidar gone") for m in messages)
    assert any(m.startswith("lidar back") for m in messages)


def test_a_run_without_a_map_says_why_in_its_summary(tmp_path: Path) -> None:
    """The yard's level row sees mostly sky: no map can be made, and summary.json says so
    (the hall's pattern has no tilt-0 row; its row at 5 degrees is mapped instead)."""
    summary = short_run(tmp_path, "yard")
    assert summary["occupancy_map"]["written"] is False
    assert "fewer than 10" in summary["occupancy_map"]["why"]
    assert not (tmp_path / "map.pgm").exists()
