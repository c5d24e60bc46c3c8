"""The fleet link: a robot's live stream, published on Eclipse Zenoh for a base station.

Every message the live stream sends (:mod:`services.stream`) is also put, as the same bytes
(the SDK's own protobuf encoding, ``message.encode()``; the status as its JSON), under
``robotd/<site>/<robot>/<topic>``: ``/robotd/pose`` is ``robotd/<site>/<robot>/pose``,
``/tf`` is ``.../tf``. The zenoh encoding names the schema (``application/protobuf`` with
schema ``foxglove.PoseInFrame``, or ``application/json`` with ``robotd.Status``); the
attachment is the message's Unix epoch time in nanoseconds (8 bytes, little-endian), the
robot's clock.

Each topic has an advanced publisher (zenoh-ext, marked unstable by its authors) with a
cache of ``history_samples`` and sample-miss detection, so a base station that was away or
lost samples asks for them again; the liveliness token ``robotd/<site>/alive/<robot>`` says
the robot is up. The session is a peer that connects to the configured endpoints (the base
station, a router), retrying in the background: the robot starts, sweeps and maps with no
base station at all. Nothing is put from the event loop: :meth:`FleetLink.offer` appends to
a bounded queue (the oldest dropped, and counted, when the link is slower than the robot)
and one thread puts, so a dead or slow base station cannot freeze a robot. Zenoh has no
asyncio API; this needs none.

``robotd/<site>/<robot>/clock`` answers a query with the robot's Unix epoch time in ns (8
bytes): the base station's clock exchange, NTP's, to measure each robot's offset.
"""

from __future__ import annotations

import json
import logging
import re
import threading
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger("robotd.fleet")

#: What a site or robot name may be: one key-expression chunk.
NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
#: Messages waiting for the fleet thread at most (about 10 s of every topic).
QUEUE_MESSAGES = 2000
#: The most often each of these goes to the base station, seconds of the robot's clock. The
#: stream sends a URG's map every second: 100 kB/s for a 24 x 13 m map at 4 cm, where a
#: base station merging maps needs one every few seconds (measured in bench/fleet.py). A
#: URG scan is 5.5 kB (682 ranges as doubles): every one, at 10 Hz, would be 55 kB/s.
THROTTLE_S = {
    "/robotd/map": 5.0, "/robotd/map_path": 5.0, "/robotd/camera": 1.0, "/robotd/scan": 1.0
}  # fmt: skip


@dataclass(frozen=True)
class FleetSettings:
    site: str
    robot: str
    #: Zenoh endpoints to connect to, e.g. ``tcp/127.0.0.1:7447`` (the base station).
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    #: Messages kept per topic for a base station that catches up (about 60 s at 10 Hz).
    history_samples: int = 600
    user: str = ""
    password: str = ""

    def __post_init__(self) -> None:
        for name in ("site", "robot"):
            if not NAME.match(getattr(self, name)):
                raise ValueError(
                    f"fleet {name}: {getattr(self, name)!r} must be 1-64 letters, digits, _ or -"
                )
        if self.history_samples < 1:
            raise ValueError(f"fleet history_samples: expected >= 1, got {self.history_samples}")


def session_config(
    mode: str,
    *,
    connect: tuple[str, ...] = (),
    listen: tuple[str, ...] = (),
    user: str = "",
    password: str = "",
) -> Any:
    """A zenoh session's configuration: no multicast scouting (nothing is found or reached
    but the endpoints named), timestamps on, and user/password when given."""
    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("timestamping/enabled", "true")
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if connect:
        # Keep trying in the background: a robot starts whether or not its base is up.
        config.insert_json5("connect/exit_on_failure", "false")
        config.insert_json5(
            "connect/retry", "{period_init_ms: 200, period_max_ms: 2000, period_increase_factor: 2}"
        )
    if user:
        config.insert_json5(
            "transport/auth/usrpwd", json.dumps({"user": user, "password": password})
        )
    return config


def fleet_topic(stream_topic: str) -> str:
    """The fleet key's last part for a stream topic: ``/robotd/map`` -> ``map``."""
    return stream_topic.removeprefix("/robotd/").strip("/").replace("/", "_")


class FleetLink:
    """A robot's side of the fleet; :meth:`offer` is the live stream's tap."""

    def __init__(self, settings: FleetSettings, *, clock_ns: Any = None) -> None:
        import time

        import zenoh

        self.settings = settings
        self.prefix = f"robotd/{settings.site}/{settings.robot}"
        self.session: Any = zenoh.open(
            session_config(
                "peer", connect=settings.connect, user=settings.user, password=settings.password
            )
        )
        self.token: Any = self.session.liveliness().declare_token(
            f"robotd/{settings.site}/alive/{settings.robot}"
        )
        #: The robot's epoch clock (the daemon's: wall time, corrected as the TimeBase is).
        self.clock_ns = clock_ns or time.time_ns
        self.clock: Any = self.session.declare_queryable(f"{self.prefix}/clock", self._on_clock)
        self._publishers: dict[str, Any] = {}
        self._queue: deque[tuple[str, str, bytes, int]] = deque(maxlen=QUEUE_MESSAGES)
        self._wake = threading.Condition()
        self._closed = False
        self.offered = self.sent = self.dropped = self.failed = self.thinned = 0
        self._last_ns: dict[str, int] = {}
        self._thread = threading.Thread(target=self._serve, name="robotd-fleet", daemon=True)
        self._thread.start()
        log.info("fleet link up key=%s connect=%s", self.prefix, ",".join(settings.connect))

    def _on_clock(self, query: Any) -> None:
        query.reply(f"{self.prefix}/clock", int(self.clock_ns()).to_bytes(8, "little"))

    def offer(self, topic: str, schema: str, payload: bytes, stamp_ns: int) -> None:
        """Queue one stream message (never blocks; the oldest is dropped when full), unless
        its topic is throttled (:data:`THROTTLE_S`) and it came too soon after the last."""
        every = THROTTLE_S.get(topic)
        if every is not None:
            last = self._last_ns.get(topic)
            if last is not None and 0 <= stamp_ns - last < every * 1e9:
                self.thinned += 1
                return
            self._last_ns[topic] = stamp_ns
        with self._wake:
            if len(self._queue) == self._queue.maxlen:
                self.dropped += 1
            self._queue.append((topic, schema, payload, stamp_ns))
            self.offered += 1
            self._wake.notify()

    def _serve(self) -> None:
        while True:
            with self._wake:
                while not self._queue and not self._closed:
                    self._wake.wait()
                if self._closed and not self._queue:
                    return
                topic, schema, payload, stamp_ns = self._queue.popleft()
            try:
                self._put(topic, schema, payload, stamp_ns)
                self.sent += 1
            except Exception as exc:  # the link's trouble is the link's, not the robot's
                self.failed += 1
                if self.failed in (1, 10, 100) or self.failed % 1000 == 0:
                    log.warning(
                        "fleet put failed topic=%s count=%d error=%s", topic, self.failed, exc
                    )

    def _put(self, topic: str, schema: str, payload: bytes, stamp_ns: int) -> None:
        import zenoh
        import zenoh.ext as ze

        publisher = self._publishers.get(topic)
        if publisher is None:
            kind = "application/json" if schema.startswith("robotd.") else "application/protobuf"
            publisher = ze.declare_advanced_publisher(
                self.session,
                f"{self.prefix}/{fleet_topic(topic)}",
                encoding=zenoh.Encoding(kind).with_schema(schema),
                cache=ze.CacheConfig(self.settings.history_samples),
                sample_miss_detection=ze.MissDetectionConfig(
                    heartbeat=0.5, sporadic_heartbeat=None
                ),
                publisher_detection=True,
            )
            self._publishers[topic] = publisher
        publisher.put(payload, attachment=stamp_ns.to_bytes(8, "little"))

    def close(self, timeout_s: float = 2.0) -> None:
        """Send what is queued (up to ``timeout_s``), withdraw the token, close the session."""
        with self._wake:
            self._closed = True
            self._wake.notify()
        self._thread.join(timeout_s)
        try:
            self.clock.undeclare()
            self.token.undeclare()
            for publisher in self._publishers.values():
                publisher.undeclare()
        finally:
            self.session.close()
        log.info(
            "fleet link closed offered=%d sent=%d dropped=%d failed=%d",
            self.offered, self.sent, self.dropped, self.failed,
        )  # fmt: skip


class FleetError(RuntimeError):
    """The fleet link cannot start (the message says why)."""


def open_link(section: Any) -> FleetLink:
    """The link a ``[fleet]`` section describes; :class:`FleetError` without the extra."""
    import importlib.util

    if importlib.util.find_spec("zenoh") is None:
        raise FleetError(
            "fleet: eclipse-zenoh is not installed (pip install 'robotd[fleet]'), "
            "or set fleet.enabled = false"
        )
    password = ""
    if section.password_file:
        try:
            password = Path(section.password_file).read_text().strip()
        except OSError as exc:
            why = exc.strerror or exc
            raise FleetError(f"fleet.password_file: {why}: {section.password_file}") from None
    return FleetLink(
        FleetSettings(
            site=section.site,
            robot=section.robot,
            connect=tuple(section.connect),
            history_samples=section.history_samples,
            user=section.robot if password else "",
            password=password,
        )
    )
