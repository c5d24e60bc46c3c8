"""Logs an operator can tail over ssh: one line per event, ``key=value`` tokens.

Messages are written as an event name followed by ``key=value`` tokens
(``lidar retry errno=121 attempt=2``), so ``journalctl -u robotd -g errno=121`` and
``grep`` find them. Three renderings of the same record:

* under journald (``$JOURNAL_STREAM`` set: systemd connected stdout to the journal): a
  syslog ``<N>`` priority prefix and nothing else, because the journal records time, pid
  and unit itself, and ``journalctl -p warning`` then works;
* on a terminal or a pipe: ``time level logger: message``;
* ``--log-format json``: one JSON object per line, the ``key=value`` tokens as fields.

Repeated identical warnings (a dead I2C device failing 50 times a second) are rate-limited:
the first passes, repeats within ``interval_s`` are counted, and the next one after the
interval passes with ``repeated=N``. Without this, journald's own rate limit would
silence every message of the unit for a while.
"""

from __future__ import annotations

import json
import logging
import os
import re
import sys
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import IO, Literal

#: logging level -> syslog priority (sd-daemon(3)).
SYSLOG_PRIORITY = {
    logging.CRITICAL: 2,
    logging.ERROR: 3,
    logging.WARNING: 4,
    logging.INFO: 6,
    logging.DEBUG: 7,
}
_TOKEN = re.compile(r"(?P<key>[A-Za-z_][A-Za-z0-9_.]*)=(?P<value>\"[^\"]*\"|\S+)")


def syslog_priority(levelno: int) -> int:
    for level in (logging.CRITICAL, logging.ERROR, logging.WARNING, logging.INFO):
        if levelno >= level:
            return SYSLOG_PRIORITY[level]
    return SYSLOG_PRIORITY[logging.DEBUG]


def _short_name(name: str) -> str:
    return name.removeprefix("robotd.")


class JournalFormatter(logging.Formatter):
    """``<N>logger: message`` for journald."""

    def format(self, record: logging.LogRecord) -> str:
        text = (
            f"<{syslog_priority(record.levelno)}>{_short_name(record.name)}: {record.getMessage()}"
        )
        if record.exc_info:
            text += " exception=" + json.dumps(self.formatException(record.exc_info))
        return text


class PlainFormatter(logging.Formatter):
    """``2026-12-13T05:44:45.123 WARNING lidar: message`` for a terminal or a file."""

    def format(self, record: logging.LogRecord) -> str:
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(record.created))
        text = (
            f"{stamp}.{int(record.msecs):03d} {record.levelname:<7} "
            f"{_short_name(record.name)}: {record.getMessage()}"
        )
        if record.exc_info:
            text += "\n" + self.formatException(record.exc_info)
        return text


class JsonFormatter(logging.Formatter):
    """One JSON object per line; ``key=value`` tokens of the message become fields."""

    def format(self, record: logging.LogRecord) -> str:
        message = record.getMessage()
        entry: dict[str, object] = {
            "ts": round(record.created, 6),
            "level": record.levelname.lower(),
            "logger": _short_name(record.name),
            "msg": message,
        }
        for match in _TOKEN.finditer(message):
            value = match.group("value").strip('"')
            entry.setdefault(match.group("key"), _typed(value))
        if record.exc_info:
            entry["exception"] = self.formatException(record.exc_info)
        return json.dumps(entry, ensure_ascii=False)


def _typed(value: str) -> object:
    for kind in (int, float):
        try:
            return kind(value)
        except ValueError:
            pass
    return value


@dataclass(slots=True)
class _Seen:
    """When the first of alike records passed, and how many were held back since."""

    first_s: float
    held: int = 0


class RateLimitFilter(logging.Filter):
    """Lets the first of alike records through per interval, counts the rest.

    Alike: same logger and level, and for robotd's own loggers the same message template
    with the same words, numbers aside (``step failed station=1 ...`` and ``station=2`` are
    alike; ``reason=no return`` and ``reason=bus error`` are not). Third-party loggers (the
    stream's SDK logs one line per dropped message and per bad request) are folded per
    logger and level, at every level. After ``interval_s`` the next alike record passes
    again carrying ``repeated=N``: how many were held back.

    O(1) per record: the keys live in a bounded LRU (``max_keys``); a key pushed out loses
    its count, never its first line.
    """

    def __init__(self, interval_s: float = 10.0, max_keys: int = 1024) -> None:
        super().__init__()
        self.interval_s = interval_s
        self.max_keys = max_keys
        self._seen: OrderedDict[tuple[object, ...], _Seen] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        """How many kinds of line it remembers now (at most ``max_keys``)."""
        return len(self._seen)

    @staticmethod
    def key(record: logging.LogRecord) -> tuple[object, ...] | None:
        """What alike records share, or None for a record never held back."""
        own = record.name == "robotd" or record.name.startswith("robotd.")
        if not own:
            return (record.name, record.levelno)
        if record.levelno < logging.WARNING:
            return None
        template = record.msg if isinstance(record.msg, str) else repr(record.msg)
        args = record.args if isinstance(record.args, tuple) else ()
        words = tuple(
            _DIGITS.sub("#", a) if isinstance(a, str) else None
            for a in args
            if not isinstance(a, int | float)
        )
        return (record.name, record.levelno, _DIGITS.sub("#", template), words)

    def filter(self, record: logging.LogRecord) -> bool:
        key = self.key(record)
        if key is None:
            return True
        now = record.created
        with self._lock:
            entry = self._seen.get(key)
            if entry is None:
                self._seen[key] = _Seen(now)
                if len(self._seen) > self.max_keys:
                    self._seen.popitem(last=False)
                return True
            self._seen.move_to_end(key)
            if now - entry.first_s < self.interval_s:
                entry.held += 1
                return False
            held, entry.first_s, entry.held = entry.held, now, 0
        if held:
            record.msg = f"{record.getMessage()} repeated={held}"
            record.args = None
        return True


#: Runs of digits (and hex ids such as 0x62 or a client's port) fold to one symbol.
_DIGITS = re.compile(r"(0x)?[0-9a-fA-F]*[0-9][0-9a-fA-F]*")


def is_journal(stream: IO[str]) -> bool:
    """Whether ``stream`` is the journal: ``$JOURNAL_STREAM`` holds the device and inode of
    what systemd connected, and it is ours only if the stream is still that (a child with
    stderr redirected inherits the variable; systemd.exec(5) says to compare)."""
    value = os.environ.get("JOURNAL_STREAM", "")
    device, _, inode = value.partition(":")
    if not (device.isdigit() and inode.isdigit()):
        return False
    try:
        info = os.fstat(stream.fileno())
    except (OSError, ValueError, AttributeError):  # a stream without a file (StringIO)
        return False
    return info.st_dev == int(device) and info.st_ino == int(inode)


def setup_logging(
    level: str = "info",
    fmt: Literal["auto", "plain", "journal", "json"] = "auto",
    stream: IO[str] | None = None,
    rate_limit_s: float = 10.0,
) -> logging.Handler:
    """Install robotd's handler on the root logger; returns it.

    ``fmt="auto"`` picks journal when the stream is the journal (:func:`is_journal`),
    plain otherwise.
    """
    target = stream if stream is not None else sys.stderr
    if fmt == "auto":
        fmt = "journal" if is_journal(target) else "plain"
    formatter: logging.Formatter = {
        "plain": PlainFormatter(),
        "journal": JournalFormatter(),
        "json": JsonFormatter(),
    }[fmt]
    handler = logging.StreamHandler(target)
    handler.setFormatter(formatter)
    handler.addFilter(RateLimitFilter(rate_limit_s))
    root = logging.getLogger()
    for old in list(root.handlers):
        if getattr(old, "_robotd", False):
            root.removeHandler(old)
    handler._robotd = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    numeric = logging.getLevelName(level.upper())
    if not isinstance(numeric, int):
        raise ValueError(f"unknown log level {level!r}; expected debug, info, warning or error")
    root.setLevel(numeric)
    return handler
