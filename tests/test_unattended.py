"""Unattended for days: no viewer can freeze, hang or bloat the daemon.

The stream's regressions each come with the scenario that broke it: the SDK logging "outbox
for client ... full" from inside a publish call while a log handler published that line
back into the SDK (a deadlock with the GIL held); a stalled viewer making ``stop()`` wait
forever; viewers without number or size limits.
"""

from __future__ import annotations

import itertools
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from services.stream import LiveStream
from services.stream_gate import ViewerLimits
from tests.helpers import ROOT, daemon_under_systemd, raw_viewer, run_config, run_robotd, ws_frame

#: The publishing scenario, in a child process so that a deadlock is a failed test (the
#: child is killed at the timeout) rather than a hung suite.
_FLOOD = """
import logging, sys
from services.stream import LiveStream
from tests.helpers import raw_viewer
logging.basicConfig(level=logging.INFO, stream=sys.stderr)
stream = LiveStream(port=0, backlog_messages=16)
viewers = [raw_viewer(stream.port, ["/robotd/log"])[0] for _ in range(2)]
line = "x" * 2000
log = logging.getLogger("robotd.test")
for i in range(20000):
    log.info("line %d %s", i, line)
    if i % 50 == 0:
        stream.publish_logs()
    stream.publish_status({"i": i, "pad": line}, i)
stream.close()
print("published", flush=True)
"""


def test_a_stalled_log_viewer_cannot_deadlock_publishing() -> None:
    """Failed before the fix: the process hung at the first "outbox ... full" line."""
    done = run_robotd([sys.executable, "-c", _FLOOD])
    assert done.returncode == 0, done.stderr[-2000:]
    assert "published" in done.stdout
    assert "full" in done.stderr  # the SDK did drop for the stalled viewers


def _publish(stream: LiveStream, stop: threading.Event) -> None:
    payload = {"pad": "y" * 4000}
    i = 0
    while not stop.is_set():
        stream.publish_status({**payload, "i": i}, i)
        i += 1
        time.sleep(0.001)


def test_close_returns_with_stalled_viewers_on_every_topic() -> None:
    """Failed before the fix: ``server.stop()`` waited on the stalled connections."""
    stream = LiveStream(port=0, backlog_messages=16)
    stop = threading.Event()
    publisher = threading.Thread(target=_publish, args=(stream, stop), daemon=True)
    publisher.start()
    viewers = [raw_viewer(stream.port)[0] for _ in range(5)]
    time.sleep(1.0)  # their buffers fill
    closer = threading.Thread(target=stream.close, daemon=True)
    closer.start()
    closer.join(15.0)
    stop.set()
    assert not closer.is_alive(), "close() is still waiting for stalled viewers"
    for viewer in viewers:
        viewer.close()


def test_a_viewer_past_the_cap_is_refused_with_the_reason(caplog: pytest.LogCaptureFixture) -> None:
    stream = LiveStream(port=0, limits=ViewerLimits(max_viewers=2))
    try:
        kept = [raw_viewer(stream.port, subscribe=False) for _ in range(2)]
        assert all(" 101 " in status for _, status in kept)
        _, status = raw_viewer(stream.port, subscribe=False)
        assert " 503 " in status
        assert "stream.max_viewers" in status
        assert stream.gate.counts["refused"] == 1
        assert any("viewer refused" in r.getMessage() for r in caplog.records)
        kept[0][0].close()  # a place frees up
        deadline = time.monotonic() + 5
        while stream.gate.viewers > 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        _, status = raw_viewer(stream.port, subscribe=False)
        assert " 101 " in status
    finally:
        stream.close()


def _closed_by_server(sock: socket.socket, within_s: float = 5.0) -> bool:
    sock.settimeout(0.2)
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            if not sock.recv(65536):
                return True
        except TimeoutError:
            continue
        except OSError:
            return True
    return False


def test_an_oversized_fragmented_message_drops_only_that_viewer() -> None:
    stream = LiveStream(port=0, limits=ViewerLimits(max_inbound_bytes=4096))
    try:
        good, _ = raw_viewer(stream.port, ["/robotd/status"])
        bad, _ = raw_viewer(stream.port, subscribe=False)
        bad.sendall(ws_frame(b"{" + b" " * 3000, fin=False))  # a message begun...
        bad.sendall(ws_frame(b" " * 3000, opcode=0x0, fin=False))  # ... and never finished
        assert _closed_by_server(bad)
        assert stream.gate.counts["oversize"] == 1
        stream.publish_status({"still": "here"}, 1)
        good.settimeout(5)
        assert b"still" in good.recv(65536) or b"still" in good.recv(65536)
    finally:
        stream.close()


def test_a_subscribe_flood_is_cut_off() -> None:
    stream = LiveStream(port=0, limits=ViewerLimits(max_inbound_per_s=50))
    try:
        sock, _ = raw_viewer(stream.port, subscribe=False)
        bad = json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": 999}]})
        frame = ws_frame(bad.encode())
        sent = 0
        try:
            while sent < 5000:
                sock.sendall(frame)
                sent += 1
        except OSError:  # the server cut it mid-flood
            pass
        assert sent < 5000 or _closed_by_server(sock)
        assert stream.gate.counts["flood"] == 1
    finally:
        stream.close()


def test_a_viewer_that_stops_reading_is_dropped_and_its_place_freed() -> None:
    stream = LiveStream(
        port=0, backlog_messages=16, limits=ViewerLimits(max_viewers=1, stalled_after_s=1.0)
    )
    stop = threading.Event()
    publisher = threading.Thread(target=_publish, args=(stream, stop), daemon=True)
    publisher.start()
    try:
        stalled, _ = raw_viewer(stream.port)
        deadline = time.monotonic() + 30
        while stream.gate.counts["stalled"] == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert stream.gate.counts["stalled"] == 1
        _, status = raw_viewer(stream.port, subscribe=False)
        assert " 101 " in status
        stalled.close()
    finally:
        stop.set()
        stream.close()


def test_a_slow_viewer_stays_connected_and_gets_whole_messages() -> None:
    """Reading 1 kB/s (robotd sends tens of kB/s): the SDK drops for it, the frames it gets
    are whole, and it is not taken for stalled."""
    stream = LiveStream(port=0, backlog_messages=16, limits=ViewerLimits(stalled_after_s=2.0))
    stop = threading.Event()
    publisher = threading.Thread(target=_publish, args=(stream, stop), daemon=True)
    publisher.start()
    try:
        slow, _ = raw_viewer(stream.port, ["/robotd/status"])
        received = b""
        for _ in range(40):  # 4 s at 1 kB/s
            received += slow.recv(100)
            time.sleep(0.1)
        assert stream.gate.counts["stalled"] == 0
        assert stream.gate.viewers == 1
        assert len(received) == 4000
    finally:
        stop.set()
        stream.close()


def test_the_daemon_keeps_its_watchdog_with_a_hundred_stalled_viewers(tmp_path: Path) -> None:
    """The real daemon process under a notify socket, the stream capped at 100 viewers, 100
    stalled viewers on every topic: WATCHDOG keeps coming at its period, SIGTERM exits 0.
    (``make soak`` holds them for 5 minutes; here 5 s.)"""
    _hundred_stalled_viewers(tmp_path, hold_s=5.0)


@pytest.mark.soak
def test_the_daemon_keeps_its_watchdog_with_a_hundred_stalled_viewers_for_five_minutes(
    tmp_path: Path,
) -> None:
    _hundred_stalled_viewers(tmp_path, hold_s=300.0)


def _hundred_stalled_viewers(tmp_path: Path, hold_s: float) -> None:
    with socket.socket() as probe:  # a free port for the stream
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    config = (
        "[sweep]\npan_step_deg = 2\ntilt_from_deg = 0\ntilt_to_deg = 30\ntilt_step_deg = 2\n"
        f"[stream]\nport = {port}\nmax_viewers = 100\nbacklog_messages = 64\n"
    )
    order: list[str] = []  # what the daemon sent during the hold, in order
    statuses: list[str] = []
    with daemon_under_systemd(tmp_path, config) as (process, server):
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not any(s.startswith("READY") for s in statuses):
            try:
                statuses.append(server.recv(4096).decode())
            except TimeoutError:
                continue
        assert any(s.startswith("READY") for s in statuses), "the daemon never got ready"
        viewers = [raw_viewer(port)[0] for _ in range(100)]
        start = time.monotonic()
        while time.monotonic() - start < hold_s:
            try:
                message = server.recv(4096).decode()
            except TimeoutError:
                continue
            order.append(message)
            if message != "WATCHDOG=1":
                statuses.append(message)
        process.send_signal(signal.SIGTERM)
        returncode = process.wait(timeout=30)
        for viewer in viewers:
            viewer.close()
    assert returncode == 0
    # The supervisor sends STATUS every second and WATCHDOG every half second unless a bus
    # worker is stuck: a ping between every two status lines means none was withheld. How
    # long the loop was away is the daemon's own measurement, in the last status line.
    status_lines = [i for i, m in enumerate(order) if m.startswith("STATUS=")]
    assert len(status_lines) >= 3, order
    for a, b in itertools.pairwise(status_lines):
        assert "WATCHDOG=1" in order[a:b], order[a : b + 1]
    assert any("viewers 100" in s for s in statuses), statuses[-2:]
    lag_ms = int(statuses[-1].rsplit("loop lag max ", 1)[1].split(" ms")[0])
    assert lag_ms < 1000, statuses[-1]


def _small_run_config(tmp_path: Path, extra: str = "") -> Path:
    return run_config(
        tmp_path,
        "[sweep]\npan_from_deg = -20\npan_to_deg = 20\npan_step_deg = 20\n"
        "tilt_from_deg = 0\ntilt_to_deg = 0\ntilt_step_deg = 10\nsamples = 3\n"
        "[stream]\nenabled = false\n" + extra,
    )


def test_a_failed_output_write_is_an_error_line_and_the_recording_keeps_its_footer(
    tmp_path: Path,
) -> None:
    """Raised out of the daemon before, skipping recorder.close() (no footer)."""
    from services.recording import read_recording
    from tests.helpers import robotd

    blocker = tmp_path / "not-a-directory"
    blocker.write_text("a file where the output directory should be\n")
    done = run_robotd(
        robotd(_small_run_config(tmp_path), "run", "--once", "--out", str(blocker / "out"))
    )
    assert done.returncode == 1, done.stderr[-2000:]
    assert "Traceback" not in done.stderr, done.stderr[-3000:]
    error_lines = [line for line in done.stderr.splitlines() if "outputs not written" in line]
    assert error_lines and "errno" in error_lines[0] and str(blocker) in error_lines[0]
    (recording,) = sorted((tmp_path / "state" / "recordings").glob("*.mcap"))
    back = read_recording(recording)
    assert not back.truncated, back.error  # closed with its summary and footer


def test_sigterm_leaves_no_thread_tracebacks(tmp_path: Path) -> None:
    """ "Exception in thread robotd-gps" on 14 of 20 SIGTERMs before: the port was closed
    under the worker's read, which then posted to a closed loop."""
    from tests.helpers import robotd

    config = _small_run_config(tmp_path)
    for attempt in range(3):
        process = subprocess.Popen(
            robotd(config, "run", "--out", str(tmp_path / f"out{attempt}")),
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert process.stderr is not None
        lines: list[str] = []
        for line in process.stderr:  # bounded: the daemon logs its sweep within seconds
            lines.append(line)
            if "sweep start" in line:
                break
        time.sleep(0.5 * attempt)  # at different moments of the GPS worker's read
        process.send_signal(signal.SIGTERM)
        try:
            _, rest = process.communicate(timeout=30)
        finally:
            process.kill()
        text = "".join(lines) + rest
        assert process.returncode == 0, text[-2000:]
        assert "Exception in thread" not in text and "Traceback" not in text, text[-3000:]


def test_a_stream_port_already_taken_is_one_line_and_exit_1(tmp_path: Path) -> None:
    """A traceback before. Exit 1, not 2: unlike a bad configuration, a later restart can
    succeed (another robotd holding the port has stopped)."""
    from tests.helpers import robotd

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        config = tmp_path / "robotd.toml"
        config.write_text(f'[robot]\nstate_dir = "{tmp_path / "state"}"\n[stream]\nport = {port}\n')
        done = run_robotd(robotd(config, "run", "--once"))
    assert done.returncode == 1, done.stderr[-2000:]
    assert "Traceback" not in done.stderr
    (line,) = [x for x in done.stderr.splitlines() if x.startswith("robotd:")]
    assert f"cannot listen on 127.0.0.1:{port}" in line and "errno 98" in line
    assert not (tmp_path / "state" / "recordings").exists()  # nothing was opened
