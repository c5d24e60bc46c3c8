"""MCAP recording: what is in it, power cuts, a full disk, rotation, and replay."""

from __future__ import annotations

import os
import random
import re
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import SeekingReader

from drivers.emulated.disk import enospc_opener
from robot.cli import main
from robot.config import load_config
from robot.replay import ReplayError, export, replay
from robot.simulate import run_sim
from services.recording import (
    SCHEMAS,
    Recorder,
    RecordingSettings,
    is_torn,
    read_recording,
)
from tests.helpers import robotd, run_config

ROOT = Path(__file__).resolve().parents[1]
SMALL_SWEEP = (
    "[sweep]\npan_from_deg = -20\npan_to_deg = 20\npan_step_deg = 10\n"
    "tilt_from_deg = 0\ntilt_to_deg = 20\ntilt_step_deg = 10\nsamples = 10\n"
)
SWEEP = "[sweep]\npan_step_deg = 5\ntilt_from_deg = 0\ntilt_to_deg = 20\ntilt_step_deg = 5\nsamples = 10\n"


def _recorder(tmp_path: Path, **kwargs: float) -> Recorder:
    return Recorder(RecordingSettings(tmp_path / "rec", **kwargs), config_toml="[robot]\n")


def test_every_topic_has_a_schema_and_reads_back_in_order(tmp_path: Path) -> None:
    rec = _recorder(tmp_path)
    for i in range(100):
        rec.record("/raw/lidar", i, {"station": 1, "step": i, "attempt": 1, "distance_m": 1.5})
        rec.record("/raw/nmea", i, {"data": "$GPRMC,garbage\xff\r\n"})
    rec.close()
    assert rec.path is not None
    back = read_recording(rec.path)
    assert not back.truncated, back.error
    topics = [m.topic for m in back.messages]
    assert topics[0] == "/robotd/config"
    assert topics.count("/raw/lidar") == 100
    seqs = [m.message["seq"] for m in back.messages]
    assert seqs == sorted(seqs) == list(range(1, len(seqs) + 1))
    assert back.messages[2].message["data"] == "$GPRMC,garbage\xff\r\n"  # every byte kept
    from mcap.reader import make_reader

    with rec.path.open("rb") as f:  # a standard reader sees the schemas too
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert {c.topic for c in summary.channels.values()} == set(SCHEMAS)
    assert all(s.encoding == "jsonschema" for s in summary.schemas.values())


def test_a_file_cut_short_reads_back_up_to_the_cut(tmp_path: Path) -> None:
    rec = _recorder(tmp_path)
    for i in range(500):
        rec.record("/raw/wheels", i, {"left": i, "right": i})
    rec.flush()
    assert rec.path is not None
    data = rec.path.read_bytes()  # as a power cut leaves it: no footer
    rec.close()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) - 37])
    back = read_recording(cut)
    assert back.truncated
    wheels = [m.message["left"] for m in back.messages if m.topic == "/raw/wheels"]
    assert wheels == list(range(len(wheels)))
    assert len(wheels) >= 498


def test_a_full_disk_stops_recording_and_keeps_what_was_written(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    rec = Recorder(
        RecordingSettings(tmp_path / "rec", flush_s=0.05),
        config_toml="[robot]\n",
        opener=enospc_opener(20_000),
    )
    noise = random.Random(0)  # incompressible: the chunks are zstd
    for i in range(2000):
        rec.record(
            "/raw/lidar",
            i,
            {
                "station": 1,
                "step": i,
                "attempt": 1,
                "distance_m": 2.0,
                "n": noise.randbytes(32).hex(),
            },
        )
        if i % 100 == 99:
            rec.flush()  # as the daemon's flush every flush_s closes a chunk
    assert not rec.healthy
    assert "disk full" in rec.error and "errno 28" in rec.error
    assert rec.dropped > 0
    assert any("recording stopped: disk full" in r.message for r in caplog.records)
    assert rec.path is not None
    back = read_recording(rec.path)
    steps = [m.message["step"] for m in back.messages if m.topic == "/raw/lidar"]
    assert steps == list(range(len(steps))) and len(steps) > 50


def test_recordings_rotate_by_size_and_the_oldest_are_deleted(tmp_path: Path) -> None:
    rec = _recorder(tmp_path, flush_s=0.05, max_file_mb=0.02, keep_mb=0.05)
    noise = random.Random(0)  # incompressible: the chunks are zstd
    for i in range(400):
        rec.record("/raw/nmea", i, {"data": noise.randbytes(250).hex()})
        if i % 20 == 0:
            time.sleep(0.06)
    rec.close()
    files = sorted((tmp_path / "rec").glob("robotd-*.mcap"))
    assert len(rec.files) > 3  # it rotated
    assert len(files) < len(rec.files)  # and pruned
    assert sum(f.stat().st_size for f in files) <= 0.05e6 + 0.03e6
    for f in files:
        assert read_recording(f).messages[0].topic == "/robotd/config"  # each file stands alone


def test_replay_of_a_sim_run_gives_the_same_cloud_bit_for_bit(tmp_path: Path) -> None:
    out = tmp_path / "live"
    summary = run_sim(load_config(), "room", out_dir=out, short=True, stream=False)
    recordings = sorted((out / "state" / "recordings").glob("*.mcap"))
    assert len(recordings) == 1
    replayed = replay(recordings[0], tmp_path / "replayed")
    assert replayed["points"] == summary["points"]
    for name in ("cloud.ply", "cloud.pcd", "path.csv"):
        assert (tmp_path / "replayed" / name).read_bytes() == (out / name).read_bytes(), name
    exported = export(recordings[0], tmp_path / "exported")  # a recording ...
    assert {"cloud.ply", "cloud.pcd", "map.pgm", "map.yaml"} <= set(exported["outputs"])
    from_session = export(out, tmp_path / "from-session")  # ... or a session directory
    assert from_session["points"] == summary["points"]
    assert (tmp_path / "from-session" / "cloud.pcd").read_bytes() == (
        out / "cloud.pcd"
    ).read_bytes()
    assert (tmp_path / "from-session" / "map.pgm").read_bytes() == (out / "map.pgm").read_bytes()
    counts = {m.topic for m in read_recording(recordings[0]).messages}
    for topic in ("/raw/lidar", "/raw/servo", "/raw/wheels", "/raw/compass", "/raw/motion"):
        assert topic in counts, topic
    assert "/raw/camera" in counts


def _start(tmp_path: Path, extra: str) -> subprocess.Popen[str]:
    config = run_config(tmp_path, SWEEP + extra)
    return subprocess.Popen(
        robotd(config, "run", "--out", str(tmp_path / "out")),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )


def _wait_for(process: subprocess.Popen[str], text: str, timeout_s: float = 60.0) -> list[str]:
    assert process.stderr is not None
    seen = []
    deadline = time.monotonic() + timeout_s
    for line in process.stderr:
        seen.append(line)
        if text in line or time.monotonic() > deadline:
            break
    return seen


def test_sigkill_mid_sweep_leaves_a_readable_recording_up_to_the_last_flush(
    tmp_path: Path,
) -> None:
    process = _start(tmp_path, "[stream]\nenabled = false\n")
    try:
        _wait_for(process, "sweep start")
        time.sleep(2.5)
        killed_s = time.monotonic()
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=10)
    finally:
        if process.poll() is None:
            process.kill()
    files = sorted((tmp_path / "state" / "recordings").glob("*.mcap"))
    assert len(files) == 1
    back = read_recording(files[0])
    seqs = [m.message["seq"] for m in back.messages]
    assert seqs == list(range(1, len(seqs) + 1))  # nothing missing up to the end
    samples = [m for m in back.messages if m.topic == "/raw/lidar"]
    assert samples
    # The daemon's clock is CLOCK_MONOTONIC, like ours: everything older than the flush
    # interval (1 s) before the kill is in the file.
    last_s = max(m.message["stamp_ns"] for m in back.messages) / 1e9
    assert last_s > killed_s - 1.0 - 0.5  # a flush interval, and a loaded machine's slack
    emitted = sum(m.topic == "/sweep/emit" for m in back.messages)
    replayed = replay(files[0], tmp_path / "replayed")
    assert replayed["steps"] == emitted > 0
    assert replayed["points"] > 0
    # `robotd recover` makes the torn file an indexed one: a seeking reader (the summary,
    # the chunk and message indexes) reads every message, and replay gives the same cloud.
    recovered = tmp_path / "recovered.mcap"
    assert main(["recover", str(files[0]), "--out", str(recovered)]) == 0
    with recovered.open("rb") as stream:
        reader = SeekingReader(stream)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        assert summary.statistics is not None
        assert summary.statistics.message_count == len(back.messages)
        indexed = [m for _, _, m in reader.iter_messages()]
    assert len(indexed) == len(back.messages)
    again = replay(recovered, tmp_path / "replayed-recovered")
    assert again["steps"] == replayed["steps"]
    # The same files (a map only once a station's ring was in), byte for byte.
    assert again["outputs"] == replayed["outputs"]
    for name in replayed["outputs"]:
        assert (tmp_path / "replayed-recovered" / name).read_bytes() == (
            tmp_path / "replayed" / name
        ).read_bytes(), name


def test_a_full_disk_leaves_the_daemon_sweeping_and_degraded(tmp_path: Path) -> None:
    notify = tmp_path / "notify.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(str(notify))
    server.settimeout(0.2)
    config = run_config(
        tmp_path,
        SMALL_SWEEP + '[stream]\nenabled = false\n[emulation]\nfaults = ["recording.disk_full"]\n',
    )
    statuses: list[str] = []
    done = threading.Event()

    def listen() -> None:  # as systemd does, all the time
        while not done.is_set():
            try:
                statuses.append(server.recv(4096).decode())
            except TimeoutError:
                continue

    listener = threading.Thread(target=listen, daemon=True)
    listener.start()
    try:
        process = subprocess.run(
            robotd(config, "run", "--once", "--out", str(tmp_path / "out")),
            capture_output=True,
            text=True,
            cwd=ROOT,
            env=dict(os.environ, NOTIFY_SOCKET=str(notify)),
            timeout=120,
        )
    finally:
        done.set()
        listener.join(timeout=2)
        server.close()
    assert process.returncode == 0, process.stderr[-2000:]
    assert "recording stopped: disk full" in process.stderr
    assert any("DEGRADED" in s and "recording disk full" in s for s in statuses), statuses[-3:]
    cloud = (tmp_path / "out" / "cloud.ply").read_bytes()
    assert b"element vertex" in cloud
    vertices = int(re.search(rb"element vertex (\d+)", cloud).group(1))  # type: ignore[union-attr]
    assert vertices == 15  # the whole sweep, recording or not
    files = sorted((tmp_path / "state" / "recordings").glob("*.mcap"))
    back = read_recording(files[0])  # readable up to the failure
    seqs = [m.message["seq"] for m in back.messages]
    assert seqs == list(range(1, len(seqs) + 1))
    # Up to the last chunk written whole (a chunk is at most a second).
    assert len(seqs) > 50 and back.messages[0].topic == "/robotd/config"


def _listening_inodes() -> dict[int, tuple[str, int]]:
    """inode -> (hex address, port) of every TCP socket in LISTEN state on this machine."""
    found = {}
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            next(f)
            for line in f:
                fields = line.split()
                if fields[3] == "0A":  # TCP_LISTEN
                    address, port = fields[1].rsplit(":", 1)
                    found[int(fields[9])] = (address, int(port, 16))
    return found


def test_the_daemon_listens_on_the_stream_port_and_nothing_else(tmp_path: Path) -> None:
    process = _start(tmp_path, "[stream]\nport = 0\n")
    try:
        _wait_for(process, "sweep start")
        time.sleep(0.5)
        inodes = set()
        for fd in Path(f"/proc/{process.pid}/fd").iterdir():
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(int(target[8:-1]))
        listening = {i: p for i, p in _listening_inodes().items() if i in inodes}
        # The stream's front door, and the SDK's server behind it: both on 127.0.0.1.
        assert len(listening) == 2, listening
        assert all(address == "0100007F" for address, _ in listening.values()), listening
        for _, port in listening.values():
            with socket.create_connection(("127.0.0.1", port), timeout=2):
                pass
        udp = [line for line in Path("/proc/net/udp").read_text().splitlines()[1:]]
        assert not any(int(line.split()[9]) in inodes for line in udp)
    finally:
        process.send_signal(signal.SIGTERM)
        process.wait(timeout=10)


def test_recordings_rotate_by_age(tmp_path: Path) -> None:
    rec = _recorder(tmp_path, flush_s=0.05, max_file_minutes=0.002)  # 120 ms
    for i in range(6):
        rec.record("/raw/wheels", i, {"left": i, "right": i})
        time.sleep(0.07)
    rec.close()
    assert len(rec.files) >= 2
    wheels = [
        m.message["left"]
        for f in rec.files
        for m in read_recording(f).messages
        if m.topic == "/raw/wheels"
    ]
    assert wheels == list(range(6))  # nothing lost across the rotation


def test_replay_refuses_what_is_not_a_robotd_recording(tmp_path: Path) -> None:
    from robot.cli import main

    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an MCAP file\n" * 10)
    with pytest.raises(ReplayError, match="not a robotd recording"):
        replay(junk, tmp_path / "out")
    assert main(["replay", str(junk), "--out", str(tmp_path / "out")]) == 2
    assert main(["replay", str(tmp_path / "missing.mcap")]) == 2


def test_a_urg_on_the_robot_is_mapped_live_recorded_and_replayed(tmp_path: Path) -> None:
    import dataclasses

    base = load_config()
    config = dataclasses.replace(base, urg=dataclasses.replace(base.urg, enabled=True))
    out = tmp_path / "live"
    summary = run_sim(config, "room", out_dir=out, short=True, stream=False)
    live_map = summary["occupancy_map"]
    assert live_map["source"] == "urg"
    assert live_map["scans"] > 500  # 10 scans/s through SCIP 2.0 on a pty, while sweeping
    assert live_map["final_pose_error_m"] < 0.05 and live_map["final_yaw_error_deg"] < 1.0
    # Walls come out 1-3 cells thick from a moving robot, and the walking person leaves a
    # trail: about half the occupied cells lie within 1.5 cells of a true wall (measured 52 %).
    assert live_map["within_tolerance"] > 0.45 and live_map["rms_m"] < 0.15
    (recording,) = sorted((out / "state" / "recordings").glob("*.mcap"))
    assert any(m.topic == "/raw/urg" for m in read_recording(recording).messages)
    replay(recording, tmp_path / "replayed")
    for name in ("map.pgm", "map.yaml", "trajectory.csv", "cloud.ply"):
        assert (tmp_path / "replayed" / name).read_bytes() == (out / name).read_bytes(), name


def test_the_next_start_rewrites_a_torn_recording_into_an_indexed_one(tmp_path: Path) -> None:
    rec = _recorder(tmp_path, flush_s=0.05)
    for i in range(300):
        rec.record("/raw/nmea", i, {"data": f"$GPGGA,{i}"})
        if i % 50 == 49:
            rec.flush()
    rec.close()
    (first,) = sorted((tmp_path / "rec").glob("robotd-*.mcap"))
    whole = first.read_bytes()
    first.write_bytes(whole[: len(whole) * 2 // 3])  # a power cut two thirds in
    assert is_torn(first)
    readable = len(read_recording(first).messages)
    again = _recorder(tmp_path)  # the daemon starting again
    again.recovering.join(30)
    again.close()
    assert not is_torn(first)
    with first.open("rb") as stream:
        summary = SeekingReader(stream).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == readable > 100
