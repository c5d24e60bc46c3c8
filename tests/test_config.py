"""Configuration: every class of bad config exits 2 with one line naming the key."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from robot.cli import main
from robot.config import Config, ConfigError, load_config, to_toml
from tests.helpers import robotd

ROOT = Path(__file__).resolve().parents[1]


def test_default_config_is_the_emulated_robot() -> None:
    config = load_config(None)
    assert config == Config()
    assert config.emulated
    assert config.lidar.address == 0x62


def test_effective_config_round_trips_through_toml(tmp_path: Path) -> None:
    path = tmp_path / "robotd.toml"
    path.write_text(
        '[lidar]\npreset = "max_range"\n[pan]\nmin_angle_deg = -60\n[sweep]\npan_from_deg = -60\n'
        'stations = [[0, 0], [1.5, -2]]\n[emulation]\nfaults = ["gps.silent"]\n'
    )
    config = load_config(path)
    assert config.pan.min_angle_deg == -60.0
    assert config.sweep.stations == ((0.0, 0.0), (1.5, -2.0))
    assert config.pan.pin == 12
    again = tmp_path / "again.toml"
    again.write_text(to_toml(config))
    assert load_config(again) == config


def test_example_robot_config_is_valid_and_complete() -> None:
    import dataclasses
    import tomllib

    config = load_config(ROOT / "systemd" / "robotd.toml")
    assert config.robot.hardware == "pi"
    text = (ROOT / "systemd" / "robotd.toml").read_text()
    written = tomllib.loads(text)
    for section in dataclasses.fields(config):  # every section and key is shown
        assert section.name in written, section.name
        values = getattr(config, section.name)
        for key in (f.name for f in dataclasses.fields(values)):
            # TOML has no null: a key that defaults to None is shown commented out.
            shown = key in written[section.name] or (
                getattr(values, key) is None and f"# {key} =" in text
            )
            assert shown, f"{section.name}.{key} missing from systemd/robotd.toml"


@pytest.mark.parametrize(
    ("text", "key", "words"),
    [
        ("[lidr]\n", "lidr", "unknown section"),
        ("[lidar]\nadress = 0x62\n", "lidar.adress", "unknown key"),
        ('[gps]\nbaud = "fast"\n', "gps.baud", "expected an integer"),
        ("[gps]\nenabled = 1\n", "gps.enabled", "expected true or false"),
        ("[lidar]\naddress = 0x90\n", "lidar.address", "0x03..0x77"),
        ("[pan]\npin = 40\n", "pan.pin", "GPIO number 0..27"),
        (
            "[tilt]\nmin_angle_deg = 50\nmax_angle_deg = 10\n",
            "tilt.min_angle_deg",
            "below tilt.max_angle_deg",
        ),
        ('[lidar]\npreset = "turbo"\n', "lidar.preset", "expected one of"),
        ('[robot]\nhardware = "arduino"\n', "robot.hardware", "expected one of 'emulated', 'pi'"),
        (
            "[motors]\nleft_forward = 25\n",
            "ultrasonic.front_echo",
            "GPIO25 is already used by motors.left_forward",
        ),
        ("[encoders]\nleft_a = 2\n", "encoders.left_a", "GPIO2 is already used by i2c (SDA)"),
        (
            "[ultrasonic]\nright_echo = 15\n",
            "ultrasonic.right_echo",
            "GPIO15 is already used by gps",
        ),
        ('[emulation]\nfaults = ["lidar.melted"]\n', "emulation.faults", "unknown fault"),
        ("lidar = 3\n", "lidar", "expected a table"),
    ],
)
def test_bad_config_exits_2_naming_the_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, key: str, words: str
) -> None:
    path = tmp_path / "robotd.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    assert caught.value.key == key
    assert words in caught.value.message
    assert main(["--config", str(path), "config", "show"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith(f"robotd: config error: {path}: {key}: ")


def test_not_toml_and_missing_file_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    broken = tmp_path / "broken.toml"
    broken.write_text("[lidar\n")
    assert main(["config", "check", str(broken)]) == 2
    assert "not valid TOML" in capsys.readouterr().err
    assert main(["config", "check", str(tmp_path / "nope.toml")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_robotd_process_prints_one_line_and_no_traceback(tmp_path: Path) -> None:
    path = tmp_path / "robotd.toml"
    path.write_text("[i2c]\nbus = -1\n")
    done = subprocess.run(
        robotd(path, "check"),
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2
    assert (
        done.stderr.strip()
        == f"robotd: config error: {path}: i2c.bus: expected a value in 0..31, got -1"
    )
    assert "Traceback" not in done.stderr


def test_config_show_prints_toml(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "show"]) == 0
    out = capsys.readouterr().out
    assert '[robot]\nhardware = "emulated"' in out
    assert "address = 0x62" in out


def test_the_emulated_robot_keeps_its_state_apart_from_a_configured_robot(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`robotd calibrate compass` without --config must not store the emulator's offsets
    where a later `--config ... run` on the real robot loads them."""
    import dataclasses

    from robot.config import RobotSection
    from robot.hardware import calibration_path, state_directory

    monkeypatch.delenv("STATE_DIRECTORY", raising=False)
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path))
    emulated = load_config(None)
    real = dataclasses.replace(emulated, robot=RobotSection(hardware="pi"))
    assert state_directory(real) == tmp_path / "robotd"
    assert state_directory(emulated) == tmp_path / "robotd" / "emulated"
    assert calibration_path(emulated) != calibration_path(real)
