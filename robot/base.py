"""``robotd base``: the fleet's base station, one live view of every robot of a site.

A zenoh router (a Python session in ``router`` mode: ``zenohd`` is needed by nothing)
listening on ``listen`` (loopback unless configured) takes every robot's fleet link
(:mod:`services.fleet`). It subscribes to ``robotd/<site>/*/**`` with an advanced
subscriber: history from each robot's cache when either side (re)joins, and recovery of
missed samples. It re-serves every message, as the bytes it came in, through foxglove-sdk
on one WebSocket server: ``robotd/<site>/r1/pose`` is the topic ``/r1/pose``, its schema
the robot's (the foxglove message named by the zenoh encoding, or robotd's status schema).
A viewer opens one connection for the whole site; ``record`` also writes it all into one
site MCAP. Robots coming and going (their liveliness tokens) are logged and counted.

With ``users`` (robot name -> password), a robot must log in with its name and password
(zenoh's user/password authentication) and may then put only under its own keys,
``robotd/<site>/<robot>/**`` and its liveliness token (zenoh's access control, deny by
default): a robot with wrong credentials is not connected, and r1 cannot publish as r2.

Messages keep their robot's epoch time as their log time (the attachment); the SDK's own
threads carry them to the viewers, so nothing here needs an event loop.
"""

from __future__ import annotations

import json
import logging
import sys
import tempfile
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import foxglove
import foxglove.messages
import numpy as np
from foxglove.channels import GridChannel
from google.protobuf.message import DecodeError

from services.fleet import NAME, session_config
from services.foxglove_messages import occupancy_grid
from services.mapping.mapper import Pose
from services.mapping.merge import RobotMap, decode_grid, merge, on_walls, place
from services.mapping.scan_walls import scan_endpoints
from services.schemas import STATUS_SCHEMA

log = logging.getLogger("robotd.base")
#: The scans kept per robot for its heading (robots send one a second: 30 minutes, 5.5 kB
#: each at most, 10 MB a robot). A robot's walls over its newest half hour give its heading.
SCANS_KEPT = 1800


@dataclass
class BaseCounts:
    messages: int = 0
    #: Per robot: messages received.
    robots: dict[str, int] = field(default_factory=dict)
    alive: set[str] = field(default_factory=set)
    undecodable: int = 0
    #: Per robot: payload bytes received.
    bytes: dict[str, int] = field(default_factory=dict)
    #: Per robot: (clock offset, robot minus base, ns; round trip, ns) of the best of the
    #: last exchange (the one with the shortest round trip).
    clocks: dict[str, tuple[int, int]] = field(default_factory=dict)


class BaseStation:
    """The base station of ``site``: router on ``listen``, viewers on ``port``."""

    def __init__(
        self,
        site: str,
        *,
        listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",),
        port: int = 8765,
        record: Path | None = None,
        users: dict[str, str] | None = None,
        starts: dict[str, Pose] | None = None,
        merge_every_s: float | None = None,
    ) -> None:
        import zenoh
        import zenoh.ext as ze

        if not NAME.match(site):
            raise ValueError(f"site {site!r} must be 1-64 letters, digits, _ or -")
        self.site = site
        self.counts = BaseCounts()
        self._lock = threading.Lock()
        self._merge_lock = threading.Lock()
        self._channels: dict[str, Any] = {}
        #: Each robot's newest map (foxglove.Grid bytes).
        self.maps: dict[str, bytes] = {}
        #: Each robot's newest scans' beam ends (its frame), for its heading: bounded.
        self.scans: dict[str, deque[Any]] = {}
        self.context = foxglove.Context()
        self.server = foxglove.start_server(
            name=f"robotd base {site}", host="127.0.0.1", port=port, context=self.context
        )
        self.port = self.server.port
        self.mcap: Any = None
        if record is not None:
            self.mcap = foxglove.open_mcap(str(record), allow_overwrite=True, context=self.context)
        config = session_config("router", listen=listen)
        if users:
            self._users_dir = tempfile.TemporaryDirectory(prefix="robotd-base-")
            _restrict(config, site, users, Path(self._users_dir.name))
        self.session: Any = zenoh.open(config)
        self.subscriber: Any = ze.declare_advanced_subscriber(
            self.session,
            f"robotd/{site}/*/**",
            self._on_sample,
            history=ze.HistoryConfig(detect_late_publishers=True, max_age=60.0),
            recovery=ze.RecoveryConfig(periodic_queries=None, heartbeat=True),
            subscriber_detection=True,
        )
        self.alive: Any = self.session.liveliness().declare_subscriber(
            f"robotd/{site}/alive/*", self._on_alive, history=True
        )
        #: Each robot's frame in the site frame as configured (x, y metres, yaw rad).
        self.starts = dict(starts or {})
        #: As registered by the last merge, and the score of each robot's last match.
        self.placements: dict[str, Pose] = {}
        self.match_scores: dict[str, float] = {}
        self.site_channel = GridChannel("/site/map", context=self.context)
        self.placement_channel = foxglove.Channel("/site/placements", context=self.context)
        self._merging = threading.Event()
        if merge_every_s:
            threading.Thread(target=self._merge_loop, args=(merge_every_s,), daemon=True,
                             name="robotd-base-merge").start()  # fmt: skip
        log.info("base station up site=%s listen=%s port=%d", site, ",".join(listen), self.port)

    def _on_sample(self, sample: Any) -> None:
        parts = str(sample.key_expr).split("/", 3)  # robotd, site, robot, topic
        if len(parts) != 4 or parts[2] == "alive":
            return
        robot, topic = parts[2], parts[3]
        schema = str(sample.encoding).partition(";")[2]  # "application/protobuf;<schema>"
        attachment = sample.attachment
        stamp_ns = int.from_bytes(attachment.to_bytes(), "little") if attachment else None
        try:
            channel = self._channel(f"/{robot}/{topic}", schema)
        except (AttributeError, ValueError) as exc:
            self.counts.undecodable += 1
            log.warning("base: unknown schema topic=/%s/%s schema=%s error=%s", robot, topic,
                        schema, exc)  # fmt: skip
            return
        payload = sample.payload.to_bytes()
        channel.log(payload, log_time=stamp_ns)
        with self._lock:
            self.counts.messages += 1
            self.counts.robots[robot] = self.counts.robots.get(robot, 0) + 1
            self.counts.bytes[robot] = self.counts.bytes.get(robot, 0) + len(payload)
            if topic == "map":  # the newest of each robot's maps, for the site map
                self.maps[robot] = payload
        if topic == "scan":
            try:
                ends = scan_endpoints(payload)
            except (DecodeError, ValueError) as exc:
                log.warning("base: undecodable scan robot=%s error=%s", robot, exc)
                return
            with self._lock:
                self.scans.setdefault(robot, deque(maxlen=SCANS_KEPT)).append(ends)

    def _channel(self, topic: str, schema_name: str) -> Any:
        with self._lock:
            channel = self._channels.get(topic)
            if channel is None:
                if schema_name == "robotd.Status":
                    channel = foxglove.Channel(topic, schema=STATUS_SCHEMA, context=self.context)
                else:
                    kind = schema_name.removeprefix("foxglove.")
                    if not kind.isidentifier():
                        raise ValueError(f"not a foxglove schema: {schema_name!r}")
                    schema = getattr(foxglove.messages, kind).get_schema()
                    channel = foxglove.Channel(
                        topic, message_encoding="protobuf", schema=schema, context=self.context
                    )
                self._channels[topic] = channel
            return channel

    def _on_alive(self, sample: Any) -> None:
        robot = str(sample.key_expr).rsplit("/", 1)[-1]
        import zenoh

        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.counts.alive.add(robot)
                log.info("base: robot up robot=%s alive=%d", robot, len(self.counts.alive))
            else:
                self.counts.alive.discard(robot)
                log.warning("base: robot gone robot=%s alive=%d", robot, len(self.counts.alive))

    def measure_clocks(
        self, exchanges: int = 5, timeout_s: float = 1.0
    ) -> dict[str, tuple[int, int]]:
        """Each live robot's clock offset, NTP's way: the base's time before and after a
        query of the robot's clock; the offset is the robot's reading less the midpoint, from
        the exchange with the shortest round trip (the least queueing). Kept in ``counts``."""
        import time

        best: dict[str, tuple[int, int]] = {}
        for _ in range(exchanges):
            sent = time.time_ns()
            for reply in self.session.get(f"robotd/{self.site}/*/clock", timeout=timeout_s):
                came = time.time_ns()
                if reply.ok is None:
                    continue
                robot = str(reply.ok.key_expr).split("/")[2]
                robot_ns = int.from_bytes(reply.ok.payload.to_bytes(), "little")
                rtt = came - sent
                offset = robot_ns - (sent + came) // 2
                if robot not in best or rtt < best[robot][1]:
                    best[robot] = (offset, rtt)
        with self._lock:
            self.counts.clocks.update(best)
        for robot, (offset, rtt) in sorted(best.items()):
            level = logging.WARNING if abs(offset) > 50_000_000 else logging.INFO
            log.log(level, "base: clock robot=%s offset_ms=%.1f rtt_ms=%.1f%s", robot,
                    offset / 1e6, rtt / 1e6, " (run chrony on robots and base)" if
                    level == logging.WARNING else "")  # fmt: skip
        return best

    def site_map(self) -> RobotMap | None:
        """The robots' newest maps, registered from their configured starts and merged
        (:mod:`services.mapping.merge`); robots with no configured start are left out."""
        with self._lock:
            payloads = dict(self.maps)
            scans = {r: list(s) for r, s in self.scans.items()}
        maps = {r: decode_grid(p) for r, p in payloads.items() if r in self.starts}
        if not maps:
            return None
        order = sorted(maps, key=lambda r: (len(r), r))  # r2 before r10
        walls = {r: on_walls(maps[r], np.concatenate(scans[r])) for r in maps if scans.get(r)}
        self.placements, self.match_scores = place(maps, self.starts, order, walls)
        return merge(maps, self.placements, maps[order[0]].resolution)

    def publish_site_map(self) -> RobotMap | None:
        """Merge now; the site map to the viewers (``/site/map``, ``/site/placements``) and
        to the robots (``robotd/<site>/map``, foxglove.Grid bytes, and ``.../placements``)."""
        with self._merge_lock:  # the merge thread's and a caller's, one at a time
            return self._publish_site_map()

    def _publish_site_map(self) -> RobotMap | None:
        site = self.site_map()
        if site is None:
            return None
        now = time.time_ns()
        grid = occupancy_grid(site.cells, site.origin[:2], site.resolution, now, frame_id="site")
        placements = {r: list(p) for r, p in self.placements.items()}
        self.site_channel.log(grid, log_time=now)
        self.placement_channel.log(placements, log_time=now)
        self.session.put(f"robotd/{self.site}/map", grid.encode())
        self.session.put(f"robotd/{self.site}/placements", json.dumps(placements).encode())
        return site

    def _merge_loop(self, every_s: float) -> None:
        while not self._merging.wait(every_s):
            try:
                self.publish_site_map()
            except Exception as exc:  # a bad map from one robot must not stop the base
                log.warning("base: site map not merged error=%s", exc)

    def close(self) -> None:
        """Stop taking robots, close the site recording (its summary written), stop serving."""
        self._merging.set()
        for closeable in (self.alive, self.subscriber):
            closeable.undeclare()
        self.session.close()
        if self.mcap is not None:
            self.mcap.close()
        self.server.stop()
        log.info("base station closed messages=%d robots=%s", self.counts.messages,
                 dict(self.counts.robots))  # fmt: skip


#: What a robot may send the base station (ingress), on its own keys only: samples, replies
#: from its cache and its clock, its liveliness token.
_ROBOT_SENDS = ["put", "delete", "declare_queryable", "reply", "liveliness_token"]
#: What the base station's side may send a robot (egress), on the site's keys: its
#: subscriptions (with wildcards, robotd/<site>/*/**), queries for history and clocks.
_BASE_SENDS = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query",
               "put", "reply", "liveliness_token", "declare_queryable"]  # fmt: skip


def _restrict(config: Any, site: str, users: dict[str, str], folder: Path) -> None:
    """User/password login from ``users``, and each robot allowed its own keys only."""
    for robot, password in users.items():
        if not NAME.match(robot) or ":" in password or "\n" in password or not password:
            raise ValueError(f"users: robot {robot!r} needs a name (letters, digits, _ -) "
                             "and a non-empty password without ':' or newlines")  # fmt: skip
    dictionary = folder / "users"
    dictionary.touch(mode=0o600)
    dictionary.write_text("".join(f"{r}:{p}\n" for r, p in users.items()))
    config.insert_json5("transport/auth/usrpwd", json.dumps({"dictionary_file": str(dictionary)}))
    rules = [
        {"id": f"sends-{robot}", "messages": _ROBOT_SENDS, "flows": ["ingress"],
         "permission": "allow",
         "key_exprs": [f"robotd/{site}/{robot}/**", f"robotd/{site}/alive/{robot}", "@adv/**"]}
        for robot in users
    ]  # fmt: skip
    rules.append({"id": "base", "messages": _BASE_SENDS, "flows": ["egress"],
                  "permission": "allow", "key_exprs": [f"robotd/{site}/**", "@adv/**"]})  # fmt: skip
    subjects = [{"id": robot, "usernames": [robot]} for robot in users]
    policies = [{"rules": [f"sends-{robot}", "base"], "subjects": [robot]} for robot in users]
    access = {"enabled": True, "default_permission": "deny", "rules": rules,
              "subjects": subjects, "policies": policies}  # fmt: skip
    config.insert_json5("access_control", json.dumps(access))


def read_users(path: Path) -> dict[str, str]:
    """``robot:password`` lines (# comments); refused if others may read the file."""
    if path.stat().st_mode & 0o077:
        raise ValueError(f"{path}: readable by others; chmod 600 it")
    users = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        robot, sep, password = line.strip().partition(":")
        if not sep:
            raise ValueError(f"{path}:{number}: expected robot:password")
        users[robot] = password
    return users


def serve(
    site: str,
    *,
    listen: tuple[str, ...],
    port: int,
    record: Path | None,
    users_file: Path | None = None,
    starts: dict[str, Pose] | None = None,
) -> int:
    """``robotd base``: serve until SIGTERM or SIGINT; the exit status."""
    import signal

    try:
        users = read_users(users_file) if users_file is not None else None
        station = BaseStation(site, listen=listen, port=port, record=record, users=users,
                              starts=starts, merge_every_s=10.0 if starts else None)  # fmt: skip
    except (ValueError, OSError) as exc:
        print(f"robotd: base: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # zenoh.ZError: the endpoint cannot be listened on
        print(f"robotd: base: cannot listen on {', '.join(listen)}: {exc}", file=sys.stderr)
        return 1
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    print(f"base station for site {site}: viewers on ws://127.0.0.1:{station.port}", flush=True)
    while not stop.wait(10.0):
        station.measure_clocks()
        c = station.counts
        log.info("base: alive=%s messages=%d", ",".join(sorted(c.alive)) or "none", c.messages)
    station.close()
    return 0
