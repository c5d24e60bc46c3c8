"""`robotd check` against the emulated robot: every row OK; each fault fails its row with a hint."""

from __future__ import annotations

from pathlib import Path

import pytest

from robot.check import render, run_checks
from robot.cli import main
from robot.config import Config, EmulationSection, GpsSection
from robot.hardware import build_robot
from robot.sim.robot import emulated_robot


def check(*faults: str) -> dict[str, tuple[bool, str, str]]:
    config = Config(emulation=EmulationSection(faults=faults), gps=GpsSection(check_timeout_s=1.5))
    robot = build_robot(config, emulator=emulated_robot(config))
    try:
        rows = run_checks(robot)
    finally:
        robot.close()
    return {
        r.part.split(" 0x")[0].split(" QMC")[0].split(" HMC")[0]: (r.ok, r.detail, r.hint)
        for r in rows
    }


def test_every_row_ok_on_the_emulated_robot(
    state_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["check"]) == 0
    out = capsys.readouterr().out
    assert "13 OK, 0 FAIL" in out
    for part in (
        "lidar 0x62",
        "compass",
        "pan servo",
        "tilt servo",
        "motors",
        "front ultrasonic",
        "gps",
        "camera",
    ):
        assert part in out


@pytest.mark.parametrize(
    ("fault", "row", "hint"),
    [
        ("lidar.absent", "lidar", "680 µF capacitor"),
        ("lidar.stuck_busy", "lidar", "busy bit never clears"),
        ("lidar.unhealthy", "lidar", "self-check failed"),
        ("compass.absent", "compass", "QMC5883L at 0x0d"),
        ("compass.overflow", "compass", "away from motors"),
        ("ultrasonic.left.unplugged", "left ultrasonic", "echo divider"),
        ("gps.silent", "gps", "serial login console"),
        ("gps.garbage", "gps", "wrong baud rate"),
        ("camera.dead", "camera", "picamera2"),
    ],
)
def test_an_injected_fault_fails_its_row_with_a_hint(
    state_dir: Path, fault: str, row: str, hint: str
) -> None:
    rows = check(fault)
    ok, detail, got_hint = rows[row]
    assert not ok, detail
    assert hint in got_hint
    others = [name for name, (good, _, _) in rows.items() if not good and name != row]
    assert others == []


def test_lidar_with_nack_faults_still_passes(state_dir: Path) -> None:
    assert check("lidar.nack")["lidar"][0]


def test_render_shows_hint_lines() -> None:
    from robot.check import Row

    text = render([Row("lidar 0x62", False, "no answer", "check wiring"), Row("gps", True, "ok")])
    assert "FAIL    no answer" in text
    assert "hint: check wiring" in text
    assert "1 OK, 1 FAIL" in text


def test_calibrate_compass_on_the_emulated_robot_recovers_the_hard_iron(
    state_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from robot.sim.robot import SimParams

    hard_iron = SimParams().hard_iron_ut

    assert main(["calibrate", "compass", "--speed", "0.8", "--turns", "1.1"]) == 0
    out = capsys.readouterr().out
    assert f"saved to {state_dir / 'compass-calibration.json'}" in out
    from drivers.compass import CompassCalibration

    calibration = CompassCalibration.load(state_dir / "compass-calibration.json")
    assert calibration.offset_x_ut == pytest.approx(hard_iron[0], abs=1.0)
    assert calibration.offset_y_ut == pytest.approx(hard_iron[1], abs=1.0)
