"""What several test files share: the real daemon process (its command line, under a
notify socket the test owns) and raw-socket viewers that misbehave on purpose."""

from __future__ import annotations

import base64
import contextlib
import json
import os
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def run_robotd(args: list[str], timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    """Run a robotd command line (:func:`robotd` or ``[sys.executable, "-c", ...]``) to its
    end from the checkout, output captured as text; bounded by ``timeout_s``."""
    return subprocess.run(
        args, capture_output=True, text=True, timeout=timeout_s, check=False, cwd=ROOT
    )


def cli(args: list[str], capsys: Any) -> tuple[int, str, str]:
    """``robot.cli.main(args)`` in this process: (exit status, stdout, stderr).

    main() installs its log handler on this test's captured stderr, which closes with the
    test: the handler is taken off again here."""
    import logging

    from robot.cli import main

    try:
        code = main(args)
    except SystemExit as exc:  # argparse: --help, --version, usage errors
        code = int(exc.code or 0)
    finally:
        root = logging.getLogger()
        for handler in list(root.handlers):
            if getattr(handler, "_robotd", False):
                root.removeHandler(handler)
    out = capsys.readouterr()
    return code, out.out, out.err


def seed_calibration(state_dir: Path) -> None:
    """A compass calibration in ``state_dir``, as a robot calibrated before has one (the
    emulated compass's hard iron, (30, -12) µT): the daemon starts sweeping at once
    instead of spinning 5 s to calibrate. The calibration itself is tested elsewhere."""
    state_dir.mkdir(parents=True, exist_ok=True)
    (state_dir / "compass-calibration.json").write_text(
        '{"offset_x_ut": 30.0, "offset_y_ut": -12.0, "scale_x": 1.0, "scale_y": 1.0}\n'
    )


def run_config(tmp_path: Path, text: str, *, calibrated: bool = True) -> Path:
    """``tmp_path/robotd.toml``: ``text`` with the state directory in ``tmp_path/state``
    (calibrated unless told otherwise)."""
    config = tmp_path / "robotd.toml"
    config.write_text(f'[robot]\nstate_dir = "{tmp_path / "state"}"\n' + text)
    if calibrated:
        seed_calibration(tmp_path / "state")
    return config


def robotd(config: Path, *args: str) -> list[str]:
    """``python -m robot.cli --config CONFIG ARGS...``: robotd as a separate process."""
    return [sys.executable, "-m", "robot.cli", "--config", str(config), *args]


@contextlib.contextmanager
def daemon_under_systemd(
    tmp_path: Path, config_text: str
) -> Iterator[tuple[subprocess.Popen[bytes], socket.socket]]:
    """The real daemon process as systemd starts it: NOTIFY_SOCKET on a datagram socket the
    test owns, WATCHDOG_USEC = 1 s (pings every 0.5 s)."""
    config = run_config(tmp_path, config_text)
    path = tmp_path / "notify.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(str(path))
    server.settimeout(0.2)
    env = dict(os.environ, NOTIFY_SOCKET=str(path), WATCHDOG_USEC="1000000")
    env.pop("WATCHDOG_PID", None)
    process = subprocess.Popen(
        robotd(config, "run", "--out", str(tmp_path / "out")),
        env=env,
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        yield process, server
    finally:
        if process.poll() is None:
            process.kill()
        server.close()


def ws_frame(payload: bytes, opcode: int = 0x1, fin: bool = True) -> bytes:
    """One masked client-to-server WebSocket frame (RFC 6455 5.2)."""
    mask = os.urandom(4)
    n = len(payload)
    head = bytes([(0x80 if fin else 0) | opcode])
    if n < 126:
        head += bytes([0x80 | n])
    elif n < 65536:
        head += bytes([0x80 | 126]) + struct.pack(">H", n)
    else:
        head += bytes([0x80 | 127]) + struct.pack(">Q", n)
    masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
    return head + mask + masked


def raw_viewer(
    port: int, topics: list[str] | None = None, *, subscribe: bool = True
) -> tuple[socket.socket, str]:
    """A viewer on a plain socket with a 4 kB receive buffer: handshake with the
    ``foxglove.sdk.v1`` subprotocol, read the advertisements, subscribe to ``topics`` (every
    channel when None), then leave reading to the caller (a stalled viewer never does).

    Returns the socket and the status line of the handshake's answer (with the body of a
    refusal)."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.settimeout(5.0)
    sock.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
        f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
        "Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n".encode()
    )
    buffer = b""
    while b"\r\n\r\n" not in buffer:
        chunk = sock.recv(4096)
        if not chunk:
            break
        buffer += chunk
    head, _, buffer = buffer.partition(b"\r\n\r\n")
    status = head.split(b"\r\n")[0].decode(errors="replace")
    if " 101 " not in status:
        with contextlib.suppress(OSError):
            sock.settimeout(1.0)
            buffer += sock.recv(4096)  # the refusal's reason
        return sock, status + "\n" + buffer.decode(errors="replace")
    if not subscribe:
        return sock, status
    channels: list[dict[str, object]] = []
    sock.settimeout(0.2)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and not channels:
        while len(buffer) >= 2:
            n, offset = buffer[1] & 0x7F, 2
            if n == 126:
                n, offset = struct.unpack(">H", buffer[2:4])[0], 4
            elif n == 127:
                n, offset = struct.unpack(">Q", buffer[2:10])[0], 10
            if len(buffer) < offset + n:
                break
            payload, buffer = buffer[offset : offset + n], buffer[offset + n :]
            with contextlib.suppress(ValueError, UnicodeDecodeError):
                message = json.loads(payload)
                if isinstance(message, dict) and message.get("op") == "advertise":
                    channels += message["channels"]
        if channels:
            break
        with contextlib.suppress(TimeoutError):
            buffer += sock.recv(65536)
    wanted = [c for c in channels if topics is None or c["topic"] in topics]
    request = {
        "op": "subscribe",
        "subscriptions": [{"id": i + 1, "channelId": c["id"]} for i, c in enumerate(wanted)],
    }
    sock.sendall(ws_frame(json.dumps(request).encode()))
    sock.settimeout(5.0)
    return sock, f"{status}; subscribed to {len(wanted)}"


NODE_DIR = ROOT / "tests" / "node"


def node_check(script: str, *args: str, timeout_s: float = 60.0) -> dict[str, Any]:
    """Run one of tests/node's scripts (Foxglove's own libraries) and return its JSON; skips
    without node (fails under CI, where ``make test`` installs it)."""
    import shutil

    import pytest

    node = shutil.which("node")
    if node is None or not (NODE_DIR / "node_modules").is_dir():
        reason = "node or tests/node/node_modules missing (make test runs npm ci)"
        if os.environ.get("CI"):
            pytest.fail(reason)
        pytest.skip(reason)
    done = subprocess.run(
        [node, script, *args],
        cwd=NODE_DIR,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    result: dict[str, Any] = json.loads(done.stdout)
    return result


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def wait_for(condition: Any, timeout_s: float = 20.0) -> bool:
    """Poll ``condition`` every 50 ms until it holds or ``timeout_s`` passes; its value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return bool(condition())


def fleet_robot(endpoint: str, name: str = "r1") -> tuple[Any, Any]:
    """A robot's live stream (its own port) with its fleet link to ``endpoint``, site test."""
    from services.fleet import FleetLink, FleetSettings
    from services.stream import LiveStream

    stream = LiveStream(port=0)
    link = FleetLink(FleetSettings(site="test", robot=name, connect=(endpoint,)))
    stream.tap = link.offer
    return stream, link
