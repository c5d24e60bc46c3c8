"""Every input boundary under fuzz, with fixed seeds: the configuration file, GPS sentences
with valid checksums and impossible values, recordings cut and bit-flipped.

What must hold: a bad configuration exits 2 with exactly one line on stderr and no
traceback; the GPS decoder raises nothing and lets no impossible fix through; replay and
export of a damaged recording exit 0 or 2, never with a traceback.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import random
import tomllib
from pathlib import Path
from typing import Any

import pytest

from drivers.gps import NmeaDecoder, implausible
from robot.config import Config, ConfigError, load_config
from services.recording import Recorder, RecordingSettings, read_recording
from tests.helpers import cli

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "systemd" / "robotd.toml"


def _run_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    code, _, err = cli(args, capsys)
    return code, err


# ------------------------------------------------------------------ configuration


def _float_keys() -> list[tuple[str, str]]:
    config = Config()
    keys = []
    for section in dataclasses.fields(config):
        values = getattr(config, section.name)
        for f in dataclasses.fields(values):
            if isinstance(getattr(values, f.name), float):
                keys.append((section.name, f.name))
    return keys


def _toml_value(value: Any) -> str:
    if isinstance(value, str) and value in ("nan", "inf", "-inf", "+inf"):
        return value  # TOML's own special floats
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value) if isinstance(value, float) else str(value)


def test_every_float_key_refuses_nan_infinity_and_huge_numbers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    keys = _float_keys()
    assert len(keys) >= 50
    path = tmp_path / "robotd.toml"
    for section, key in keys:
        for bad in ("nan", "inf", "-inf", "1e400", "9" * 400):
            path.write_text(f"[{section}]\n{key} = {bad}\n")
            code, err = _run_cli(["config", "check", str(path)], capsys)
            assert code == 2, (section, key, bad)
            assert err.count("\n") == 1 and "Traceback" not in err, err
            assert f"{section}.{key}" in err, err


def test_a_nan_stop_distance_is_refused() -> None:
    """Accepted before: the robot drove into an obstacle at 5 cm."""
    with pytest.raises(ConfigError, match=r"ultrasonic\.stop_front_m: expected a finite"):
        load_config(_written("[ultrasonic]\nstop_front_m = nan\n"))


def _written(text: str) -> Path:
    import tempfile

    handle = tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False)  # noqa: SIM115
    with handle:
        handle.write(text)
    return Path(handle.name)


@functools.cache
def _example_table() -> dict[str, dict[str, Any]]:
    return tomllib.loads(EXAMPLE.read_text())


_WILD: list[Any] = [
    "nan", "inf", "-inf", 0, -1, 1, 2**63, -(2**63), 10**300, 1e-300, 1e308, 0.5, -0.0,
    True, False, "", "x", "a\nb", "\x00", "é" * 50, [], [1, 2], [[0, 0]], [["a", "b"]],
    [[1.0, "nan"]], ["lidar.nack"], ["nope"], 3.5, 255, 65536, 0x62,
]  # fmt: skip


def _mutate_text(text: str, rng: random.Random) -> str:
    lines = text.splitlines()
    kind = rng.randrange(6)
    i = rng.randrange(len(lines))
    if kind == 0:
        del lines[i]
    elif kind == 1:
        lines.insert(i, lines[rng.randrange(len(lines))])  # a duplicate key or section
    elif kind == 2:
        pos = rng.randrange(len(lines[i]) + 1)
        lines[i] = (
            lines[i][:pos] + rng.choice(["=", "[", "]", '"', "\\", "\x7f", "#"]) + lines[i][pos:]
        )
    elif kind == 3:
        lines.insert(i, f"unknown_{rng.randrange(100)} = 1")
    elif kind == 4:
        lines.insert(i, f"[{rng.choice(['nope', 'robot', 'sweep.x', 'a b'])}]")
    else:
        lines.insert(i, f'"key\\nwith newline" = {rng.choice(["1", "nan", "[1]"])}')
    return "\n".join(lines) + "\n"


def test_a_thousand_config_mutations_exit_0_or_2_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rng = random.Random(20261215)
    table = _example_table()
    path = tmp_path / "robotd.toml"
    outcomes = {0: 0, 2: 0}
    for n in range(1200):
        if n % 3 == 0:
            text = _mutate_text(EXAMPLE.read_text(), rng)
        else:
            section = rng.choice(sorted(table))
            key = rng.choice(sorted(table[section]) or ["x"])
            value = rng.choice(_WILD)
            text = f"[{section}]\n{key} = {_toml_value(value)}\n"
        path.write_text(text)
        code, err = _run_cli(["config", "check", str(path)], capsys)
        assert code in (0, 2), (text, err)
        assert "Traceback" not in err, err
        assert err.count("\n") == (1 if code == 2 else 0), (text, err)
        outcomes[code] += 1
    assert outcomes[0] > 50 and outcomes[2] > 500, outcomes  # both kinds were exercised


@pytest.mark.parametrize(
    ("make", "expected"),
    [
        (lambda p: p.mkdir(), "not a regular file"),
        (lambda p: p.write_bytes(b""), None),  # empty: the defaults
        (lambda p: p.write_bytes(b"\xff\xfe"), "not UTF-8"),
        (lambda p: p.write_text(f"[lidar]\nretries = {'9' * 4500}\n"), "not a usable TOML value"),
        (lambda p: p.write_bytes(b"x" * 1_000_001), "larger than 1 MB"),
    ],
)
def test_odd_files_as_config_get_one_clear_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], make: Any, expected: str | None
) -> None:
    path = tmp_path / "robotd.toml"
    make(path)
    code, err = _run_cli(["config", "check", str(path)], capsys)
    if expected is None:
        assert code == 0
        return
    assert code == 2 and expected in err and err.count("\n") == 1, err


def test_special_files_as_config_are_refused_before_reading(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import os

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)  # opening it for reading would wait for a writer forever
    for special in (fifo, Path("/dev/zero"), Path("/dev/null")):
        code, err = _run_cli(["config", "check", str(special)], capsys)
        assert code == 2 and "not a regular file" in err and err.count("\n") == 1, err


def test_a_key_with_a_newline_stays_on_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "robotd.toml"
    path.write_text('[robot]\n"evil\\nkey" = 1\n')
    code, err = _run_cli(["config", "check", str(path)], capsys)
    assert code == 2 and err.count("\n") == 1 and "evil\\nkey" in err, err


# ------------------------------------------------------------------ GPS


def _sentence(body: str) -> bytes:
    checksum = 0
    for c in body.encode("ascii"):
        checksum ^= c
    return f"${body}*{checksum:02X}\r\n".encode("ascii")


_NUMBERS = ["inf", "-inf", "nan", "1e400", "-1e400", "-5", "0", "999", "99.99", "1e9", "", "12"]
_LATS = ["4807.038", "9500.000", "-100.0", "nan", "inf", "", "0000.000", "8959.999", "1e400"]
_LONS = ["01131.000", "20000.000", "18000.001", "nan", "", "-0.0", "1e400", "17959.999"]
_DATES = ["230394", "231394", "320194", "000000", "999999", "", "2303", "23039x"]


def test_structured_gps_fuzz_raises_nothing_and_lets_no_impossible_fix_through() -> None:
    rng = random.Random(7)
    decoder = NmeaDecoder()
    fixes = []
    for n in range(4000):
        hhmmss = f"{rng.randrange(24):02d}{rng.randrange(60):02d}{rng.randrange(60):02d}.00"
        lat, lon = rng.choice(_LATS), rng.choice(_LONS)
        ns, ew = rng.choice("NS"), rng.choice("EW")
        if n % 2:
            quality = rng.choice(["1", "2", "0", "6", "9", "x"])
            body = (
                f"GPGGA,{hhmmss},{lat},{ns},{lon},{ew},{quality},{rng.choice(_NUMBERS)},"
                f"{rng.choice(_NUMBERS)},{rng.choice(_NUMBERS)},M,{rng.choice(_NUMBERS)},M,,"
            )
        else:
            body = (
                f"GPRMC,{hhmmss},{rng.choice('AAV')},{lat},{ns},{lon},{ew},"
                f"{rng.choice(_NUMBERS)},{rng.choice(_NUMBERS)},{rng.choice(_DATES)},,,A"
            )
        fixes += decoder.feed(_sentence(body))
    fixes += decoder.flush()
    assert fixes, "the fuzz produced no plausible fix at all"
    assert all(implausible(f) == "" for f in fixes)
    for f in fixes:
        assert math.isfinite(f.latitude_deg) and -90 <= f.latitude_deg <= 90
        assert math.isfinite(f.longitude_deg) and -180 <= f.longitude_deg <= 180
        assert f.hdop is None or 0 <= f.hdop <= 99.99
        assert f.satellites is None or 0 <= f.satellites <= 99
    rejected = {k: v for k, v in decoder.counters.items() if k.startswith("implausible_")}
    assert len(rejected) >= 4, decoder.counters  # counted by reason


@pytest.mark.parametrize("satellites", ["inf", "1e400", "nan"])
def test_a_gga_with_infinite_satellites_is_a_bad_field_not_a_crash(satellites: str) -> None:
    """Raised OverflowError out of the decoder before, killing the daemon."""
    decoder = NmeaDecoder()
    body = f"GPGGA,120000.00,4807.038,N,01131.000,E,1,{satellites},0.9,545.4,M,46.9,M,,"
    assert decoder.feed(_sentence(body)) == []
    assert decoder.counters["bad_field"] == 1


# ------------------------------------------------------------------ recordings


@functools.cache
def _small_recording(directory: Path) -> Path:
    """A recording of a one-station sweep of three steps, as the daemon writes one."""
    rec = Recorder(RecordingSettings(directory), config_toml="[robot]\n")
    stamp = 1_000_000_000
    rec.record("/mission/station", stamp, {"station": 1, "x_m": 0.0, "y_m": 0.0, "yaw_rad": 0.1, "reached": True})  # fmt: skip
    for i in range(6):
        rec.record("/raw/wheels", stamp + i * 20_000_000, {"left": i, "right": i + 1})
        rec.record("/raw/compass", stamp + i * 20_000_000, {"heading_deg": 80.0 + i})
    for step in range(3):
        t = stamp + 150_000_000 + step * 10_000_000
        rec.record(
            "/sweep/step",
            t,
            {"station": 1, "step": step, "attempt": 1, "pan_deg": 10.0 * step, "tilt_deg": 0.0,
             "samples_m": [2.0, 2.01, 1.99], "mid_ns": t, "first_ns": t - 1000, "last_ns": t + 1000},
        )  # fmt: skip
        rec.record("/sweep/emit", t, {"station": 1, "step": step, "attempt": 1})
    rec.record("/gps/anchor", stamp, {"latitude_deg": 39.9, "longitude_deg": 32.8, "altitude_m": 900.0})  # fmt: skip
    rec.close()
    assert rec.path is not None
    return rec.path


def _no_traceback(
    args: list[str], capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> int:
    code, err = _run_cli(args, capsys)
    assert code in (0, 2), err
    assert "Traceback" not in err and "Traceback" not in caplog.text, err
    return code


def test_every_cut_of_a_recording_replays_or_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    source = _small_recording(tmp_path / "rec")
    whole = source.read_bytes()
    assert len(whole) < 20_000
    topics = [m.topic for m in read_recording(source).messages]
    cut = tmp_path / "cut.mcap"
    seen: dict[tuple[int, bool], int] = {}
    for size in range(len(whole) + 1):
        cut.write_bytes(whole[:size])
        back = read_recording(cut)  # never raises for what is inside the file
        assert [m.topic for m in back.messages] == topics[: len(back.messages)]
        seen.setdefault((len(back.messages), back.truncated), size)
    # Replay depends only on what reads back: one cut per distinct readback, through the CLI.
    codes = []
    for size in sorted(seen.values()):
        cut.write_bytes(whole[:size])
        codes.append(
            _no_traceback(["replay", str(cut), "--out", str(tmp_path / "o")], capsys, caplog)
        )
        codes.append(
            _no_traceback(["export", str(cut), "--out", str(tmp_path / "e")], capsys, caplog)
        )
    assert 0 in codes and 2 in codes  # cuts after the config replay; before it, refused


def test_two_hundred_bit_flips_replay_or_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    whole = bytearray(_small_recording(tmp_path / "rec").read_bytes())
    rng = random.Random(1215)
    flipped = tmp_path / "flipped.mcap"
    for _ in range(200):
        damaged = bytearray(whole)
        for _ in range(rng.choice([1, 1, 2, 8])):
            damaged[rng.randrange(len(damaged))] ^= 1 << rng.randrange(8)
        flipped.write_bytes(bytes(damaged))
        _no_traceback(["replay", str(flipped), "--out", str(tmp_path / "o")], capsys, caplog)
    caplog.clear()


def test_odd_files_for_replay_and_export_get_one_clear_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    import os

    odd = {
        "empty": b"",
        "one-byte": b"\x89",
        "magic-only": b"\x89MCAP0\r\n",
        "text": b"hello\n",
    }
    for name, data in odd.items():
        (tmp_path / name).write_bytes(data)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    paths = [tmp_path / n for n in odd] + [fifo, Path("/dev/null"), tmp_path / "missing"]
    for command in ("replay", "export"):
        for path in paths:
            code = _no_traceback([command, str(path), "--out", str(tmp_path / "o")], capsys, caplog)
            assert code == 2, (command, path)
