"""The command line without surprises: every subcommand, bad values and odd files.

Each must exit 2 (usage or input) or 1 (a task failed) with one line on stderr, and never
print a traceback. Odd files: empty, 1 byte, a directory, /dev/null, a FIFO (which would
block a reader that opens it naively: those cases run in a child process with a timeout).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import ROOT, cli


def _cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    return cli(args, capsys)


def test_version_prints_the_package_version(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _cli(["--version"], capsys)
    assert code == 0 and out.startswith("robotd ")


def test_global_options_go_before_or_after_the_subcommand(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "robotd.toml"
    config.write_text("[lidar]\nretries = 5\n")
    for args in (
        ["--config", str(config), "config", "show"],
        ["config", "show", "--config", str(config)],
        ["--log-level", "debug", "config", "show", "--config", str(config)],
    ):
        code, out, err = _cli(args, capsys)
        assert code == 0, err
        assert "retries = 5" in out
    code, _, err = _cli(
        ["check", "--log-level", "debug", "--config", str(tmp_path / "missing.toml")], capsys
    )
    assert code == 2 and "no such file" in err  # --config after the subcommand was used


@pytest.mark.parametrize(
    "args",
    [
        ["calibrate", "compass", "--speed", "5"],
        ["calibrate", "compass", "--turns", "0"],
        ["calibrate", "compass", "--turns", "nan"],
        ["calibrate", "compass", "--speed", "inf"],
        ["sim", "--seed", "-1"],
        ["sim", "--seed", "x"],
        ["sim", "--scenario", "moon"],
        ["map", "x.dat", "--resolution", "0"],
        ["map", "x.dat", "--resolution", "nan"],
        ["check", "--fault", "nope"],
        ["check", "--fault", "i2c.wedged"],
        ["check", "--fault", "recording.disk_full"],
        ["run", "--bogus"],
        ["bogus"],
        [],
        ["config"],
        ["calibrate"],
        ["--log-level", "loud", "check"],
    ],
)
def test_a_bad_argument_is_one_line_and_exit_2(
    args: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    code, _, err = _cli(args, capsys)
    assert code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err, err


def _odd_files(tmp_path: Path) -> dict[str, Path]:
    files = {"empty": b"", "one-byte": b"\x00", "garbage": os.urandom(300)}
    paths = {}
    for name, data in files.items():
        for suffix in (".mcap", ".dat", ".log", ".log.gz", ".toml"):
            path = tmp_path / f"{name}{suffix}"
            path.write_bytes(data)
            paths[f"{name}{suffix}"] = path
    directory = tmp_path / "a-directory.log"
    directory.mkdir()
    paths["directory"] = directory
    paths["dev-null"] = Path("/dev/null")
    paths["missing"] = tmp_path / "missing.mcap"
    return paths


def test_every_file_taking_command_turns_odd_files_into_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    tracebacks = 0
    for name, path in _odd_files(tmp_path).items():
        for args in (
            ["map", str(path), "--out", str(out)],
            ["replay", str(path), "--out", str(out)],
            ["export", str(path), "--out", str(out)],
            ["config", "check", str(path)],
            ["--config", str(path), "check"],
        ):
            code, _, err = _cli(args, capsys)
            tracebacks += "Traceback" in err
            if code == 0:  # an empty TOML is the default configuration: fine
                assert args[0] in ("config", "--config") and name.startswith("empty"), (args, err)
                continue
            assert code == 2, (args, err)
            assert err.count("\n") == 1, (args, err)
    assert tracebacks == 0


def test_a_fifo_is_refused_by_every_command_without_blocking(tmp_path: Path) -> None:
    fifo = tmp_path / "pipe.log"
    os.mkfifo(fifo)
    mcap = tmp_path / "pipe.mcap"
    os.mkfifo(mcap)
    for args in (
        ["map", str(fifo), "--out", str(tmp_path / "o")],
        ["replay", str(mcap), "--out", str(tmp_path / "o")],
        ["export", str(mcap), "--out", str(tmp_path / "o")],
        ["config", "check", str(fifo)],
    ):
        done = subprocess.run(
            [sys.executable, "-m", "robot.cli", *args],
            capture_output=True,
            text=True,
            timeout=30,  # a reader blocked on the FIFO fails here rather than hang the suite
            check=False,
            cwd=ROOT,
        )
        assert done.returncode == 2, (args, done.stderr)
        assert "Traceback" not in done.stderr and done.stderr.count("\n") == 1, done.stderr


def test_map_replay_and_export_write_a_new_directory_by_default(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    log = ROOT / "tests" / "data" / "breezyslam_exp2.dat"
    head = tmp_path / "short.dat"
    head.write_text("".join(log.read_text().splitlines(keepends=True)[:20]))
    code, _, err = _cli(["map", str(head)], capsys)
    assert code == 0, err
    (made,) = (tmp_path / "robotd-out").iterdir()
    assert made.name.startswith("map-") and (made / "map.pgm").exists()
    assert not (tmp_path / "map.pgm").exists()  # never into . itself


def test_outputs_get_the_process_umask_like_the_recordings(tmp_path: Path) -> None:
    """0600 before (mkstemp): another account copying a session off the robot could not
    read it."""
    import stat

    from services.export import atomic_write

    mask = os.umask(0o022)
    os.umask(mask)
    atomic_write(tmp_path / "cloud.ply", b"ply\n")
    assert stat.S_IMODE((tmp_path / "cloud.ply").stat().st_mode) == 0o666 & ~mask
