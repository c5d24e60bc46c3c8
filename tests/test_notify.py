"""systemd integration: the notify protocol from the real daemon process, and the unit file."""

from __future__ import annotations

import configparser
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from robot.notify import Notifier, watchdog_period_s
from tests.helpers import daemon_under_systemd, robotd

ROOT = Path(__file__).resolve().parents[1]


def test_notify_reaches_a_path_socket_and_an_abstract_socket(tmp_path: Path) -> None:
    path = tmp_path / "notify.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as server:
        server.bind(str(path))
        assert Notifier(str(path)).ready("warming up")
        assert server.recv(4096) == b"READY=1\nSTATUS=warming up"
    name = f"robotd-test-{os.getpid()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as server:
        server.bind("\0" + name)
        assert Notifier("@" + name).stopping()
        assert server.recv(4096) == b"STOPPING=1"


def test_without_notify_socket_nothing_happens_and_errors_do_not_raise(tmp_path: Path) -> None:
    assert not Notifier("").watchdog()
    assert not Notifier(str(tmp_path / "nobody-listens.sock")).watchdog()


def test_watchdog_period_is_half_the_timeout_and_only_for_us(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "20000000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    assert watchdog_period_s() == 10.0
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert watchdog_period_s() == 10.0
    monkeypatch.setenv("WATCHDOG_PID", "1")
    assert watchdog_period_s() is None
    monkeypatch.delenv("WATCHDOG_USEC")
    assert watchdog_period_s() is None


def test_the_daemon_process_speaks_ready_status_watchdog_and_stopping(tmp_path: Path) -> None:
    config = "[sweep]\npan_step_deg = 5\ntilt_from_deg = 0\ntilt_to_deg = 30\ntilt_step_deg = 5\n[stream]\nport = 0\n"
    messages: list[str] = []
    with daemon_under_systemd(tmp_path, config) as (process, server):
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and sum(m == "WATCHDOG=1" for m in messages) < 4:
            try:
                messages.append(server.recv(4096).decode())
            except TimeoutError:
                continue
        assert any(m.startswith("READY=1") for m in messages), messages
        assert any(m.startswith("STATUS=station") for m in messages), messages
        status = next(m for m in messages if m.startswith("STATUS=station"))
        for part in (
            "points (",
            "/s)",
            "pauses",
            "gps",
            "i2c errors",
            "%)",
            "recording ok",
            "viewers",
        ):
            assert part in status, (part, status)
        assert sum(m == "WATCHDOG=1" for m in messages) >= 4
        process.send_signal(signal.SIGTERM)
        process.wait(timeout=10)  # systemd's TimeoutStopSec
        while True:
            try:
                messages.append(server.recv(4096).decode())
            except TimeoutError:
                break
    assert process.returncode == 0
    assert "STOPPING=1" in messages
    assert (tmp_path / "out" / "cloud.ply").exists()


def test_unit_file_has_the_directives_an_operator_relies_on() -> None:
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str  # type: ignore[assignment,method-assign]
    text = (ROOT / "systemd" / "robotd.service").read_text()
    unit.read_string(text)
    service = unit["Service"]
    assert service["Type"] == "notify"
    assert int(service["WatchdogSec"]) > 0
    assert service["Restart"] == "on-failure" and int(service["RestartSec"]) >= 1
    assert service["RestartPreventExitStatus"] == "2"  # bad config: do not restart-loop
    assert unit["Unit"]["StartLimitBurst"]
    assert set(service["SupplementaryGroups"].split()) == {"i2c", "gpio", "dialout", "video"}
    assert service["StateDirectory"] == service["ConfigurationDirectory"] == "robotd"
    assert service["User"] == "robotd"
    assert service["DevicePolicy"] == "closed" and service["ProtectSystem"] == "strict"
    assert service["NoNewPrivileges"] == "yes" and service["PrivateTmp"] == "yes"
    assert "PrivateDevices" not in service  # it would hide /dev/i2c-1, /dev/gpiochip*, ...
    allowed = [
        line.split("=", 1)[1] for line in text.splitlines() if line.startswith("DeviceAllow=")
    ]
    for device in ("/dev/i2c-1", "char-gpiochip", "/dev/serial0", "char-video4linux"):
        assert any(entry.startswith(device) for entry in allowed), device
    assert service["RestrictAddressFamilies"].split() == ["AF_UNIX", "AF_INET", "AF_INET6"]


def test_systemd_analyze_verify_is_clean_where_it_exists() -> None:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip(
            "systemd-analyze is not installed here: unit checked by the directive test only"
        )
    done = subprocess.run(
        [tool, "verify", str(ROOT / "systemd" / "robotd.service")],
        capture_output=True,
        text=True,
        check=False,
    )
    problems = [
        line
        for line in done.stderr.splitlines()
        if "robotd.service" in line and "Command" not in line
    ]
    assert not problems, done.stderr


def test_the_unit_is_hardened_to_exposure_2_5_or_better_where_systemd_analyze_exists(
    tmp_path: Path,
) -> None:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed here")
    unit = tmp_path / "robotd.service"
    # The venv path substituted, so that verify also checks the executable exists.
    unit.write_text(
        (ROOT / "systemd" / "robotd.service")
        .read_text()
        .replace("/opt/robotd/venv/bin/robotd", str(Path(sys.executable).parent / "robotd"))
    )
    done = subprocess.run(
        [tool, "security", "--offline=yes", str(unit)],
        capture_output=True,
        text=True,
        check=False,
        timeout=60,
    )
    match = re.search(r"Overall exposure level for robotd.service: ([0-9.]+)", done.stdout)
    assert match, done.stdout[-2000:] + done.stderr[-2000:]
    assert float(match.group(1)) <= 2.5, done.stdout[-4000:]
    verified = subprocess.run(
        [tool, "verify", str(unit)], capture_output=True, text=True, check=False, timeout=60
    )
    assert not verified.stderr.strip(), verified.stderr


@pytest.mark.skipif(os.geteuid() != 0, reason="checks the refusal, which applies to root only")
def test_the_daemon_refuses_to_run_the_real_robot_as_root(tmp_path: Path) -> None:
    config = tmp_path / "robotd.toml"
    config.write_text('[robot]\nhardware = "pi"\n')
    done = subprocess.run(
        robotd(config, "run", "--once"),
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        check=False,
    )
    assert done.returncode == 2
    assert "refusing to run as root" in done.stderr


def test_a_wedged_i2c_bus_stops_the_watchdog_and_sigterm_still_exits(tmp_path: Path) -> None:
    messages: list[str] = []  # in the order the daemon sent them
    config = '[stream]\nenabled = false\n[emulation]\nfaults = ["i2c.wedged"]\n'
    stuck = "STATUS=DEGRADED: i2c bus stuck"
    with daemon_under_systemd(tmp_path, config) as (process, server):
        # The bus wedges 3 s in. Until STATUS has said so three times (three seconds of the
        # supervisor running on), or 30 s; pytest-timeout bounds the rest.
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and sum(m.startswith(stuck) for m in messages) < 3:
            try:
                messages.append(server.recv(4096).decode())
            except TimeoutError:
                continue
        process.send_signal(signal.SIGTERM)
        process.wait(timeout=10)
    first_stuck = next(i for i, m in enumerate(messages) if m.startswith(stuck))
    # Pings before the wedge, none once the worker is stuck: withheld (after two periods)
    # before STATUS calls the bus stuck (after 2 s), and never again.
    assert "WATCHDOG=1" in messages[:first_stuck], messages[:first_stuck]
    assert "WATCHDOG=1" not in messages[first_stuck:], messages[first_stuck:]
    assert process.returncode == 0


def test_install_script_puts_every_file_in_place_and_keeps_an_edited_config(
    tmp_path: Path,
) -> None:
    env = dict(os.environ, DESTDIR=str(tmp_path), SKIP_USER="1", SKIP_VENV="1", SKIP_SYSTEMCTL="1")
    script = ROOT / "systemd" / "install.sh"
    subprocess.run(["/bin/sh", str(script)], env=env, check=True, capture_output=True)
    config = tmp_path / "etc" / "robotd" / "robotd.toml"
    unit = tmp_path / "etc" / "systemd" / "system" / "robotd.service"
    assert config.read_bytes() == (ROOT / "systemd" / "robotd.toml").read_bytes()
    assert unit.read_bytes() == (ROOT / "systemd" / "robotd.service").read_bytes()
    assert "ExecStart=/opt/robotd/venv/bin/robotd" in unit.read_text()
    config.write_text("# edited by the operator\n")
    done = subprocess.run(
        ["/bin/sh", str(script)], env=env, check=True, capture_output=True, text=True
    )
    assert config.read_text() == "# edited by the operator\n"  # never overwritten
    assert "keeping the existing" in done.stdout
    assert (tmp_path / "etc" / "robotd" / "robotd.toml.example").exists()
