"""The stream's front door: a loopback relay that holds every viewer to its limits.

foxglove-sdk (0.30) serves the Foxglove WebSocket protocol well, but it has no cap on the
number of viewers, no limit on the size of a message a viewer sends (a viewer can hold an
unfinished fragmented message of any size in the server's memory), and its ``stop()`` waits
for every connection to finish, so one stalled viewer hangs a shutdown. It offers a bounded
per-viewer outbox (``message_backlog_size``: the oldest data message is dropped when it is
full), and that is used as it is meant to be.

The rest is done here, in front of it. Viewers connect to this relay (the configured host
and port); for each one it opens its own connection to the SDK's server, which listens on
127.0.0.1 on a port of its own, and copies bytes both ways unchanged. On the way in it reads
the WebSocket frame headers (RFC 6455 section 5.2) to measure each message; on the way out
it stops reading from the SDK while a viewer is not reading, so the SDK's outbox does the
dropping and nothing piles up here. It refuses:

- a viewer past ``max_viewers`` (an HTTP 503 with the reason, and a log line);
- a message larger than ``max_inbound_bytes``, fragmented or not, and a handshake larger
  than 16 kB (the connection is closed);
- more than ``max_inbound_per_s`` messages a second, sustained (a subscribe flood);
- a viewer that has taken no byte for ``stalled_after_s`` (a laptop asleep at the end of an
  ssh tunnel): dropped, so its buffers are freed and its place is open again.

:meth:`StreamGate.close` aborts every connection at once, so the SDK's ``stop()`` that
follows has nothing to wait for. The relay runs its own event loop in its own thread: a
flood of viewers costs that thread, never the daemon's loop (which in the simulator runs on
virtual time and could not time a network peer anyway).
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import logging
import socket
import sys
import termios
import threading
import time
from collections import Counter
from dataclasses import dataclass

log = logging.getLogger("robotd.stream")

#: The HTTP upgrade request a viewer sends first; a real one is well under 1 kB.
MAX_HANDSHAKE_BYTES = 16 * 1024
#: What the relay reads at a time, either way.
CHUNK_BYTES = 64 * 1024
#: A masked client close frame, status 1001 "going away" (RFC 6455 5.5.1, 7.4.1).
_GOING_AWAY = bytes([0x88, 0x82, 0, 0, 0, 0]) + (1001).to_bytes(2, "big")
#: Kernel receive buffer of each connection to the SDK: what a stalled viewer can leave in
#: the kernel on the SDK's side before the SDK's own outbox starts dropping.
UPSTREAM_RCVBUF_BYTES = 64 * 1024


@dataclass(frozen=True)
class ViewerLimits:
    """What one viewer may cost the robot."""

    max_viewers: int = 8
    #: The largest message (all fragments together) a viewer may send, in bytes.
    max_inbound_bytes: int = 64 * 1024
    #: Messages per second a viewer may send, sustained (bursts of twice this pass).
    max_inbound_per_s: float = 100.0
    #: Bytes waiting here for one viewer before the relay stops reading from the SDK.
    max_buffered_bytes: int = 256 * 1024
    #: A viewer that takes no byte for this long is dropped.
    stalled_after_s: float = 30.0


class _Refused(Exception):
    """A viewer broke a limit: ``kind`` names it (a counter), the message says how."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


class _InboundMeter:
    """Follows the frames a viewer sends (RFC 6455 5.2) without changing a byte.

    Raises :class:`_Refused` when a message grows past the limit or messages come too fast.
    """

    def __init__(self, limits: ViewerLimits) -> None:
        self.limits = limits
        self.handshake_done = False
        self._head = bytearray()
        self._skip = 0  # payload bytes of the current frame still to pass
        self._message_bytes = 0
        #: The viewer sent a close frame (said goodbye itself).
        self.closed = False
        self._tokens = 2.0 * limits.max_inbound_per_s
        self._refilled_s = time.monotonic()

    def feed(self, data: bytes) -> None:
        view = memoryview(data)
        if not self.handshake_done:
            self._head += view
            end = self._head.find(b"\r\n\r\n")
            if end < 0:
                if len(self._head) > MAX_HANDSHAKE_BYTES:
                    raise _Refused(
                        "handshake", f"handshake larger than {MAX_HANDSHAKE_BYTES} bytes"
                    )
                return
            self.handshake_done = True
            rest = bytes(self._head[end + 4 :])
            self._head.clear()
            view = memoryview(rest)
        while len(view):
            if self._skip:
                n = min(self._skip, len(view))
                self._skip -= n
                view = view[n:]
                continue
            self._head += view
            view = memoryview(b"")
            header = self._frame_header()
            if header is None:
                return  # the rest of the header comes with the next read
            size, length = header
            view = memoryview(bytes(self._head[size:]))
            self._head.clear()
            self._skip = length

    def _frame_header(self) -> tuple[int, int] | None:
        """(header size, payload length) of the frame at the start of ``_head``."""
        head = self._head
        if len(head) < 2:
            return None
        fin, opcode = head[0] & 0x80, head[0] & 0x0F
        masked, length = head[1] & 0x80, head[1] & 0x7F
        size = 2 + (2 if length == 126 else 8 if length == 127 else 0) + (4 if masked else 0)
        if len(head) < size:
            return None
        if length == 126:
            length = int.from_bytes(head[2:4], "big")
        elif length == 127:
            length = int.from_bytes(head[2:10], "big")
        if opcode >= 0x8:  # close, ping, pong: at most 125 bytes, never fragmented
            if length > 125:
                raise _Refused("oversize", f"control frame of {length} bytes")
            self.closed = self.closed or opcode == 0x8
            return size, length
        self._message_bytes = length if opcode != 0 else self._message_bytes + length
        if self._message_bytes > self.limits.max_inbound_bytes:
            raise _Refused(
                "oversize",
                f"message of more than {self.limits.max_inbound_bytes} bytes "
                f"(max_inbound_kb = {self.limits.max_inbound_bytes // 1024})",
            )
        if fin:
            self._count_message()
        return size, length

    def _count_message(self) -> None:
        rate = self.limits.max_inbound_per_s
        now = time.monotonic()
        self._tokens = min(2.0 * rate, self._tokens + (now - self._refilled_s) * rate)
        self._refilled_s = now
        if self._tokens < 1.0:
            raise _Refused("flood", f"more than {rate:g} messages a second")
        self._tokens -= 1.0


class StreamGate:
    """Listens on ``host:port`` for viewers and relays each to the SDK on ``upstream_port``.

    ``port`` 0 picks a free port; :attr:`port` is the one bound. Counters in :attr:`counts`:
    ``accepted``, ``refused``, and one per reason a viewer was dropped.
    """

    def __init__(
        self, host: str, port: int, upstream_port: int, limits: ViewerLimits | None = None
    ) -> None:
        self.limits = limits or ViewerLimits()
        self.upstream_port = upstream_port
        self.counts: Counter[str] = Counter()
        self._connections: set[asyncio.StreamWriter] = set()
        self._loop = asyncio.new_event_loop()
        self._server: asyncio.Server | None = None
        self._closed = threading.Event()
        started = threading.Event()
        failure: list[BaseException] = []

        def serve() -> None:
            asyncio.set_event_loop(self._loop)
            try:
                self._server = self._loop.run_until_complete(
                    asyncio.start_server(self._viewer, host, port, limit=CHUNK_BYTES)
                )
            except BaseException as exc:  # handed to the constructor's caller
                failure.append(exc)
                # Closed here, in its thread: left to the garbage collector, the loop's
                # __del__ runs at exit and prints a traceback after the one-line error.
                self._loop.close()
                started.set()
                return
            started.set()
            try:
                self._loop.run_forever()
            finally:
                self._loop.close()
                self._closed.set()

        self._thread = threading.Thread(target=serve, name="robotd-stream-gate", daemon=True)
        self._thread.start()
        started.wait()
        if failure:
            raise failure[0]
        assert self._server is not None
        self.port: int = self._server.sockets[0].getsockname()[1]

    @property
    def viewers(self) -> int:
        """Viewers connected now."""
        return len(self._connections)

    async def _viewer(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        # Cancelled only by close(): the connection's end, not an error to report (asyncio's
        # start_server would log a cancelled handler as one).
        with contextlib.suppress(asyncio.CancelledError):
            await self._serve_viewer(reader, writer)

    async def _serve_viewer(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        peer = _peer(writer)
        if len(self._connections) >= self.limits.max_viewers:
            self.counts["refused"] += 1
            log.warning(
                "viewer refused peer=%s viewers=%d max_viewers=%d",
                peer,
                len(self._connections),
                self.limits.max_viewers,
            )
            body = f"robotd: {self.limits.max_viewers} viewers already connected (stream.max_viewers)\n"
            writer.write(
                b"HTTP/1.1 503 Service Unavailable\r\nConnection: close\r\n"
                b"Content-Type: text/plain\r\nContent-Length: "
                + str(len(body)).encode()
                + b"\r\n\r\n"
                + body.encode()
            )
            with contextlib.suppress(Exception):
                async with asyncio.timeout(1.0):
                    await writer.drain()
                writer.close()  # a FIN after the answer, so the viewer reads the reason
                async with asyncio.timeout(1.0):
                    await writer.wait_closed()
            writer.transport.abort()
            return
        self._connections.add(writer)
        self.counts["accepted"] += 1
        upstream: asyncio.StreamWriter | None = None
        try:
            up_reader, upstream = await self._connect_upstream()
            writer.transport.set_write_buffer_limits(high=self.limits.max_buffered_bytes)
            sock = writer.get_extra_info("socket")
            if sock is not None:  # the kernel's share of a stalled viewer, bounded too
                with contextlib.suppress(OSError):
                    sock.setsockopt(
                        socket.SOL_SOCKET, socket.SO_SNDBUF, self.limits.max_buffered_bytes
                    )
            meter = _InboundMeter(self.limits)
            inbound = asyncio.ensure_future(self._inbound(reader, upstream, meter))
            outbound = asyncio.ensure_future(self._outbound(up_reader, writer))
            done, pending = await asyncio.wait(
                {inbound, outbound}, return_when=asyncio.FIRST_COMPLETED
            )
            for task in pending:
                task.cancel()
            for task in done:
                reason = task.exception()
                if isinstance(reason, _Refused):
                    self.counts[reason.kind] += 1
                    log.warning("viewer dropped peer=%s reason=%s", peer, reason)
            if meter.handshake_done and not meter.closed:
                # The viewer vanished without a close frame: say goodbye to the SDK on its
                # behalf (1001 going away), or the SDK logs every such end as an error.
                with contextlib.suppress(OSError):
                    upstream.write(_GOING_AWAY)
                    async with asyncio.timeout(0.5):
                        await upstream.drain()
        except (OSError, TimeoutError) as exc:
            log.warning("viewer relay failed peer=%s error=%s", peer, exc)
        finally:
            self._connections.discard(writer)
            writer.transport.abort()
            if upstream is not None:
                upstream.close()  # a FIN after what was written, not a reset

    async def _connect_upstream(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UPSTREAM_RCVBUF_BYTES)
        sock.setblocking(False)
        try:
            async with asyncio.timeout(5.0):
                await self._loop.sock_connect(sock, ("127.0.0.1", self.upstream_port))
        except BaseException:
            sock.close()
            raise
        return await asyncio.open_connection(sock=sock, limit=CHUNK_BYTES)

    async def _inbound(
        self, reader: asyncio.StreamReader, upstream: asyncio.StreamWriter, meter: _InboundMeter
    ) -> None:
        while data := await reader.read(CHUNK_BYTES):
            meter.feed(data)
            upstream.write(data)
            await upstream.drain()

    async def _outbound(self, upstream: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        while data := await upstream.read(CHUNK_BYTES):
            writer.write(data)
            # Wait while the viewer does not read (the SDK's outbox drops meanwhile); give up
            # on it only when it has taken nothing for stalled_after_s.
            last_size, last_progress = _queued(writer), time.monotonic()
            while True:
                try:
                    async with asyncio.timeout(0.5):
                        await writer.drain()
                    break
                except TimeoutError:
                    size = _queued(writer)
                    now = time.monotonic()
                    if size < last_size:
                        last_size, last_progress = size, now
                    elif now - last_progress > self.limits.stalled_after_s:
                        raise _Refused(
                            "stalled",
                            f"stalled: took nothing for {self.limits.stalled_after_s:g} s",
                        ) from None

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop listening and cut every viewer; returns within about ``timeout_s``."""
        if self._closed.is_set():
            return

        def stop() -> None:
            if self._server is not None:
                self._server.close()
            for writer in list(self._connections):
                writer.transport.abort()
            for task in asyncio.all_tasks(self._loop):
                task.cancel()
            self._loop.call_later(0.05, self._loop.stop)

        with contextlib.suppress(RuntimeError):  # the loop has already stopped
            self._loop.call_soon_threadsafe(stop)
        self._thread.join(timeout_s)


def _queued(writer: asyncio.StreamWriter) -> int:
    """Bytes on their way to a viewer: in the transport's buffer and, on Linux, in the
    kernel's send queue not yet acknowledged (SIOCOUTQ). A viewer that reads makes this
    shrink even while the transport's own buffer waits for room in the kernel's."""
    queued = writer.transport.get_write_buffer_size()
    sock = writer.get_extra_info("socket")
    if sock is not None:
        with contextlib.suppress(OSError, ValueError):
            out = fcntl.ioctl(sock.fileno(), termios.TIOCOUTQ, b"\0\0\0\0")
            queued += int.from_bytes(out, sys.byteorder, signed=True)
    return queued


def _peer(writer: asyncio.StreamWriter) -> str:
    name = writer.get_extra_info("peername")
    if isinstance(name, tuple) and len(name) >= 2:
        return f"{name[0]}:{name[1]}"
    return str(name)
