"""Crash-safe MCAP recording of every raw reading, and reading it back.

Files: ``<state dir>/recordings/robotd-<UTC time>.mcap``, one per run, rotated when a file
reaches ``max_file_mb`` or ``max_file_minutes``; the oldest are deleted once all of them
together pass ``keep_mb``. Each message is JSON with a declared JSON schema (MCAP
``jsonschema`` encoding), so Foxglove and Lichtblick open the files and so does
:func:`read_recording` (the ``mcap`` package).

Times: each message's ``log_time`` and ``publish_time`` are Unix epoch nanoseconds (UTC),
never decreasing within a file, which is what a viewer's timeline shows; ``stamp_ns`` inside
it is the daemon's monotonic clock at the reading, which replay runs on; ``seq`` orders
everything.

Topics:

* ``/robotd/config``: the configuration as TOML, first in every file;
* ``/raw/lidar``: every LIDAR-Lite sample: station, step, attempt, distance (None on a
  failure), signal strength, status/reason;
* ``/raw/servo``: every pan/tilt command; ``/raw/wheels``: encoder ticks at every pose update
  (and whether the motors were commanded since the last);
  ``/raw/compass``: every heading read (degrees) with its raw field (uT) when there is one;
* ``/raw/nmea``: every chunk read from the GPS port, as received;
* ``/raw/urg``: every URG-04LX scan (values in mm, under 20 = error code) with the
  odometry + compass pose it was matched from;
* ``/raw/motion``: motion-gate state changes; ``/raw/camera``: one JPEG frame every
  ``camera_every_s`` (foxglove.CompressedImage);
* ``/sweep/step``: each step measured (samples, filtered range, pose used);
  ``/sweep/emit``: which attempt of a step became final; ``/mission/station``: station poses;
  ``/gps/anchor``: the anchor of the local frame.

Crash safety and indexing: the file is chunked (zstd) with a message index per chunk and,
when closed cleanly, a summary, so viewers seek in it. A chunk is closed, flushed and
fsynced at least every ``flush_s``: after a power cut the file reads back, by
:func:`read_recording` or any streaming MCAP reader, up to its last closed chunk (at most
``flush_s`` lost), and :func:`recover` rewrites it into an indexed file (the next
:class:`Recorder` does so for every torn file it finds).
A full disk (or any write error) stops recording with an error-level log; the daemon keeps
sweeping and streaming and reports itself degraded.

Why one module: the writer and the reader of one file format; a change to one must be
read beside the other.
"""

from __future__ import annotations

import base64
import contextlib
import datetime as dt
import errno
import json
import logging
import os
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Protocol

from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer

from services.schemas import SCHEMAS as SCHEMAS

log = logging.getLogger("robotd.recording")

#: A chunk is closed at every flush (once a second); this bounds one in a busy second.
CHUNK_BYTES = 4 * 1024 * 1024


@dataclass(frozen=True)
class RecordingSettings:
    directory: Path
    flush_s: float = 1.0
    max_file_mb: float = 256.0
    max_file_minutes: float = 60.0
    keep_mb: float = 4096.0
    camera_every_s: float = 1.0


class Recorder:
    """Writes raw readings to rotating MCAP files; :meth:`record` never raises.

    ``opener`` opens a file for binary writing (tests inject one that fills up).
    """

    def __init__(
        self,
        settings: RecordingSettings,
        *,
        config_toml: str = "",
        clock_ns: Any = time.monotonic_ns,
        epoch_ns: Any = time.time_ns,
        opener: Any = None,
    ) -> None:
        self.settings = settings
        self.config_toml = config_toml
        self.clock_ns = clock_ns
        #: Unix epoch ns for each message's log and publish time (never decreasing).
        self.epoch_ns = epoch_ns
        self._last_log_ns = 0
        self._opener = opener or (lambda path: open(path, "xb"))  # noqa: SIM115
        self.error = ""
        self.messages = 0
        self.dropped = 0
        self.files: list[Path] = []
        self.counts: Counter[str] = Counter()
        self._seq = 0
        self._file: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self._opened_s = 0.0
        self._last_flush_s = 0.0
        self._last_camera_s = -1e18
        # fsync can take a second on an SD card: it runs in a thread of its own, never on the
        # event loop. The lock keeps a file from being closed under a running fsync.
        self._sync_lock = threading.RLock()
        self._sync_wanted = threading.Event()
        self._sync_error: OSError | None = None
        self._stopping = False
        self._syncer = threading.Thread(
            target=self._sync_loop, name="robotd-recording-sync", daemon=True
        )
        self._syncer.start()
        self._open()
        #: Earlier files a power cut or SIGKILL left without a footer are rewritten into
        #: indexed ones, in a thread of their own (a 256 MB file takes seconds).
        self.recovering = threading.Thread(
            target=self._recover_torn, name="robotd-recording-recover", daemon=True
        )
        self.recovering.start()

    def _now_s(self) -> float:
        """The recording's clock (the daemon's: simulated time in the simulator, so a
        simulated run's chunks fall the same way every time)."""
        return float(self.clock_ns()) / 1e9

    @property
    def path(self) -> Path | None:
        return self.files[-1] if self.files else None

    @property
    def healthy(self) -> bool:
        return not self.error

    # ------------------------------------------------------------------ files

    def _open(self) -> None:
        directory = self.settings.directory
        try:
            directory.mkdir(parents=True, exist_ok=True)
            name = dt.datetime.now(dt.UTC).strftime("robotd-%Y%m%d-%H%M%S-%f.mcap")
            path = directory / name
            self._file = self._opener(path)
            # Chunked, zstd, a chunk closed at every flush (<= flush_s): indexed for viewers
            # that seek, and after a power cut readable up to the last closed chunk.
            writer = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=CHUNK_BYTES)
            writer.start(profile="", library="robotd")
            self._writer = writer
            self._channels = {}
            for topic, schema in SCHEMAS.items():
                schema_id = writer.register_schema(
                    name=str(schema["title"]),
                    encoding="jsonschema",
                    data=json.dumps(schema).encode(),
                )
                self._channels[topic] = writer.register_channel(
                    topic=topic, message_encoding="json", schema_id=schema_id
                )
            self.files.append(path)
            self._opened_s = self._now_s()
            self._write("/robotd/config", self.clock_ns(), {"toml": self.config_toml})
            self._flush()
            log.info("recording to %s", path)
        except OSError as exc:
            self._fail(exc)
        self._prune()

    def _recover_torn(self) -> None:
        current = set(self.files)
        for path in sorted(self.settings.directory.glob("robotd-*.mcap")):
            if path in current or not is_torn(path):
                continue
            try:
                done = recover(path, path)
            except (OSError, NotARecording) as exc:
                log.warning("recording %s is torn and could not be recovered: %s", path.name, exc)
                continue
            log.info(
                "recording %s was torn (%s): rewritten indexed, %d messages kept",
                path.name,
                done.error or "no footer",
                done.messages,
            )

    def _rotate_if_due(self) -> None:
        if self._file is None:
            return
        s = self.settings
        size_mb = self._file.tell() / 1e6
        age_min = (self._now_s() - self._opened_s) / 60.0
        if size_mb >= s.max_file_mb or age_min >= s.max_file_minutes:
            self._close_file()
            self._open()

    def _prune(self) -> None:
        """Delete the oldest recordings while all of them together pass ``keep_mb``."""
        try:
            existing = sorted(self.settings.directory.glob("robotd-*.mcap"))
            total = sum(p.stat().st_size for p in existing)
            current = self.path
            for old in existing:
                if total <= self.settings.keep_mb * 1e6 or old == current:
                    break
                total -= old.stat().st_size
                old.unlink()
                log.info("recording deleted to keep %g MB: %s", self.settings.keep_mb, old.name)
        except OSError as exc:
            log.warning("recording: pruning failed error=%s", exc)

    # ------------------------------------------------------------------ writing

    def record(self, topic: str, stamp_ns: int, payload: dict[str, Any]) -> None:
        """Record one message (``seq`` and ``stamp_ns`` added); drops it after a failure."""
        if self._sync_error is not None:
            error, self._sync_error = self._sync_error, None
            self._fail(error)
        if self._writer is None:
            self.dropped += 1
            return
        try:
            self._write(topic, stamp_ns, payload)
            if self._now_s() - self._last_flush_s >= self.settings.flush_s:
                self._flush()
                self._rotate_if_due()
        except OSError as exc:
            self._fail(exc)

    def camera(self, stamp_ns: int, image: Any, now_s: float) -> None:
        """One camera frame as JPEG, at most every ``camera_every_s``."""
        if self._writer is None or now_s - self._last_camera_s < self.settings.camera_every_s:
            return
        import cv2

        ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 80])
        if not ok:
            return
        self._last_camera_s = now_s
        # foxglove.CompressedImage's timestamp is what a viewer shows: epoch time.
        epoch_ns = max(self._last_log_ns, int(self.epoch_ns()))
        self.record(
            "/raw/camera",
            stamp_ns,
            {
                "timestamp": {"sec": epoch_ns // 1_000_000_000, "nsec": epoch_ns % 1_000_000_000},
                "frame_id": "camera",
                "data": base64.b64encode(jpeg.tobytes()).decode(),
                "format": "jpeg",
            },
        )

    def _write(self, topic: str, stamp_ns: int, payload: dict[str, Any]) -> None:
        assert self._writer is not None
        self._seq += 1
        # stamp_ns: the reading's monotonic time, what replay runs on; log_time: when it was
        # recorded, in epoch time, what a viewer's timeline shows.
        body = {"seq": self._seq, "stamp_ns": stamp_ns, **payload}
        log_ns = self._last_log_ns = max(self._last_log_ns, int(self.epoch_ns()))
        self._writer.add_message(
            channel_id=self._channels[topic],
            log_time=log_ns,
            publish_time=log_ns,
            sequence=self._seq & 0xFFFFFFFF,
            data=json.dumps(body, separators=(",", ":")).encode(),
        )
        self.messages += 1
        self.counts[topic] += 1

    def _flush(self) -> None:
        """Hand the buffered bytes to the kernel here; the syncer thread fsyncs them."""
        if self._file is None:
            return
        if self._writer is not None:
            # Closes the chunk: its messages and their index are in the file from here on.
            self._writer.flush()  # type: ignore[no-untyped-call]
        self._file.flush()
        self._sync_wanted.set()
        self._last_flush_s = self._now_s()

    def _sync_loop(self) -> None:
        while True:
            self._sync_wanted.wait()
            self._sync_wanted.clear()
            if self._stopping:
                return
            with self._sync_lock:
                file = self._file
                if file is None:
                    continue
                try:
                    os.fsync(file.fileno())
                except OSError as exc:
                    self._sync_error = exc
                except ValueError:  # closed meanwhile: nothing left to sync
                    pass

    def flush(self) -> None:
        try:
            self._flush()
        except OSError as exc:
            self._fail(exc)

    def _fail(self, exc: OSError) -> None:
        what = "disk full" if exc.errno == errno.ENOSPC else "write failed"
        self.error = f"{what}: {exc.strerror or exc} (errno {exc.errno})"
        log.error(
            "recording stopped: %s file=%s messages=%d; sweeping and streaming go on",
            self.error,
            self.path,
            self.messages,
        )
        self._writer = None
        with self._sync_lock:
            if self._file is not None:
                with contextlib.suppress(OSError):
                    self._file.close()
                self._file = None

    def _close_file(self) -> None:
        if self._writer is not None and self._file is not None:
            try:
                self._writer.finish()  # type: ignore[no-untyped-call]
                self._file.flush()
                with self._sync_lock:
                    os.fsync(self._file.fileno())
                    self._file.close()
            except OSError as exc:
                self._fail(exc)
        self._writer = None
        self._file = None

    def close(self) -> None:
        """Finish the file (summary and footer), fsync, close; stop the syncer."""
        self._close_file()
        self._stopping = True
        self._sync_wanted.set()
        self._syncer.join(2.0)


class RawRecorder(Protocol):
    """What the services record through (a :class:`Recorder` or a :class:`NullRecorder`)."""

    def record(self, topic: str, stamp_ns: int, payload: dict[str, Any]) -> None: ...

    def camera(self, stamp_ns: int, image: Any, now_s: float) -> None: ...


class NullRecorder:
    """Recording switched off: same interface, records nothing."""

    error = ""
    messages = 0
    dropped = 0
    healthy = True
    path: Path | None = None

    def record(self, topic: str, stamp_ns: int, payload: dict[str, Any]) -> None:
        return None

    def camera(self, stamp_ns: int, image: Any, now_s: float) -> None:
        return None

    def flush(self) -> None:
        return None

    def close(self) -> None:
        return None


@dataclass(frozen=True)
class Recorded:
    topic: str
    log_time_ns: int
    message: dict[str, Any]


@dataclass
class Readback:
    messages: list[Recorded]
    #: True when the file ended before its footer (a power cut, SIGKILL, a full disk) or a
    #: record could not be read; ``messages`` holds everything before that point.
    truncated: bool
    error: str = ""
    #: Messages whose payload was not a JSON object (a flipped bit): skipped.
    corrupt: int = 0


class NotARecording(ValueError):
    """The path is not a file a recording can be read from (the message says why)."""


def read_recording(path: Path) -> Readback:
    """Every message of a recording in file order.

    Never raises for what is inside the file: a truncated or damaged file reads up to the
    first record that cannot be read (``truncated``, ``error``), and a message whose payload
    does not decode is skipped and counted (``corrupt``). Raises :class:`NotARecording` for
    a path that is not a regular file, before opening it (a FIFO would block).
    """
    if path.exists() and not path.is_file():
        raise NotARecording(f"{path}: not a regular file")
    messages: list[Recorded] = []
    truncated = False
    error = ""
    corrupt = 0
    with path.open("rb") as stream:
        reader = NonSeekingReader(stream, validate_crcs=True)
        try:
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                try:
                    payload = json.loads(message.data)
                except (ValueError, UnicodeDecodeError, RecursionError):
                    corrupt += 1
                    continue
                if not isinstance(payload, dict):
                    corrupt += 1
                    continue
                messages.append(Recorded(channel.topic, message.log_time, payload))
        except Exception as exc:  # the mcap reader raises struct.error, McapError, EOFError...
            truncated = True
            error = f"{type(exc).__name__}: {exc}"
    return Readback(messages, truncated, error, corrupt)


#: An MCAP file ends with its magic; one that does not was cut off.
MCAP_MAGIC = b"\x89MCAP0\r\n"


def is_torn(path: Path) -> bool:
    """Whether the file lacks the magic a cleanly closed MCAP file ends with."""
    try:
        with path.open("rb") as stream:
            stream.seek(0, os.SEEK_END)
            if stream.tell() < len(MCAP_MAGIC):
                return True
            stream.seek(-len(MCAP_MAGIC), os.SEEK_END)
            return stream.read() != MCAP_MAGIC
    except OSError:
        return False


@dataclass(frozen=True)
class Recovered:
    """What :func:`recover` wrote: the messages kept, and why the source ended early."""

    messages: int
    truncated: bool
    error: str = ""


def recover(source: Path, target: Path) -> Recovered:
    """Rewrite a recording (torn by a power cut, or whole) into an indexed, chunked file
    with a summary, as ``mcap recover`` does: every message up to the first record that
    cannot be read, with its channel, schema, times and sequence. ``target`` may be
    ``source``: it is replaced atomically once the new file is complete and fsynced."""
    if not source.is_file():
        raise NotARecording(f"{source}: not a regular file")
    temporary = target.with_name(f".{target.name}.recovering")
    count, truncated, error = 0, False, ""
    with source.open("rb") as stream, temporary.open("wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD, chunk_size=CHUNK_BYTES)
        writer.start(profile="", library="robotd recover")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        reader = NonSeekingReader(stream, validate_crcs=True)
        try:
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                if channel.id not in channels:
                    schema_id = 0
                    if schema is not None:
                        if schema.id not in schemas:
                            schemas[schema.id] = writer.register_schema(
                                schema.name, schema.encoding, schema.data
                            )
                        schema_id = schemas[schema.id]
                    channels[channel.id] = writer.register_channel(
                        channel.topic, channel.message_encoding, schema_id, channel.metadata
                    )
                writer.add_message(
                    channels[channel.id],
                    message.log_time,
                    message.data,
                    message.publish_time,
                    message.sequence,
                )
                count += 1
        except Exception as exc:  # the mcap reader raises struct.error, McapError, EOFError...
            truncated, error = True, f"{type(exc).__name__}: {exc}"
        writer.finish()  # type: ignore[no-untyped-call]
        out.flush()
        os.fsync(out.fileno())
    os.replace(temporary, target)
    return Recovered(count, truncated, error)
