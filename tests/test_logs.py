"""Logs: journald priorities, plain and JSON lines, rate-limited repeats."""

from __future__ import annotations

import io
import json
import logging
import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from robot.logs import setup_logging


@pytest.fixture
def root_restored() -> Iterator[None]:
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


def test_journal_format_has_priority_prefix_and_no_timestamp(
    monkeypatch: pytest.MonkeyPatch, root_restored: None, tmp_path: Path
) -> None:
    journal = (tmp_path / "journal").open("w+")  # what systemd connected: its dev:inode
    info = os.fstat(journal.fileno())
    monkeypatch.setenv("JOURNAL_STREAM", f"{info.st_dev}:{info.st_ino}")
    setup_logging("debug", "auto", journal)
    log = logging.getLogger("robotd.lidar")
    log.warning("retry errno=%d attempt=%d", 121, 2)
    log.error("gone")
    log.info("ready points=%d", 3)
    log.debug("poll")
    journal.seek(0)
    assert journal.read().splitlines() == [
        "<4>lidar: retry errno=121 attempt=2",
        "<3>lidar: gone",
        "<6>lidar: ready points=3",
        "<7>lidar: poll",
    ]


def test_an_inherited_journal_stream_that_is_not_ours_gives_plain_lines(
    monkeypatch: pytest.MonkeyPatch, root_restored: None, tmp_path: Path
) -> None:
    other = (tmp_path / "elsewhere").open("w+")
    info = os.fstat(other.fileno())
    monkeypatch.setenv("JOURNAL_STREAM", f"{info.st_dev}:{info.st_ino}")
    mine = (tmp_path / "redirected").open("w+")  # stderr redirected by a parent
    setup_logging("info", "auto", mine)
    logging.getLogger("robotd.lidar").warning("retry")
    mine.seek(0)
    assert not mine.read().startswith("<")


def test_plain_format_without_journal(monkeypatch: pytest.MonkeyPatch, root_restored: None) -> None:
    monkeypatch.delenv("JOURNAL_STREAM", raising=False)
    out = io.StringIO()
    setup_logging("info", "auto", out)
    logging.getLogger("robotd.gps").info("fix lat=39.89")
    line = out.getvalue().strip()
    assert line.endswith("INFO    gps: fix lat=39.89")
    assert line[:4].isdigit()


def test_json_format_turns_tokens_into_fields(root_restored: None) -> None:
    out = io.StringIO()
    setup_logging("info", "json", out)
    logging.getLogger("robotd.lidar").warning('retry errno=121 part="lidar lite" delay_s=0.002')
    entry = json.loads(out.getvalue())
    assert entry["level"] == "warning"
    assert entry["logger"] == "lidar"
    assert entry["errno"] == 121
    assert entry["delay_s"] == 0.002
    assert entry["part"] == "lidar lite"


def test_identical_warnings_are_rate_limited_with_a_count(root_restored: None) -> None:
    out = io.StringIO()
    setup_logging("info", "plain", out, rate_limit_s=10.0)
    log = logging.getLogger("robotd.ultrasonic")
    clock = [1000.0]

    def emit(message: str) -> None:
        record = log.makeRecord(log.name, logging.WARNING, __file__, 1, message, (), None)
        record.created = clock[0]
        log.handle(record)

    for _ in range(50):
        emit("no echo sensor=left")
        clock[0] += 0.1
    emit("no echo sensor=front")  # a different message is not held back
    clock[0] += 10.0
    emit("no echo sensor=left")
    lines = out.getvalue().splitlines()
    assert len(lines) == 3
    assert lines[0].endswith("no echo sensor=left")
    assert lines[1].endswith("no echo sensor=front")
    assert lines[2].endswith("no echo sensor=left repeated=49")


def test_info_is_never_rate_limited(root_restored: None) -> None:
    out = io.StringIO()
    setup_logging("info", "plain", out)
    for _ in range(5):
        logging.getLogger("robotd.sweep").info("step")
    assert len(out.getvalue().splitlines()) == 5


def _record(
    name: str, level: int, msg: str, *args: object, created: float = 0.0
) -> logging.LogRecord:
    record = logging.LogRecord(name, level, __file__, 1, msg, args, None)
    record.created = created
    return record


def test_records_that_differ_only_in_numbers_fold_and_different_words_do_not() -> None:
    from robot.logs import RateLimitFilter

    limit = RateLimitFilter(interval_s=10.0)
    w = logging.WARNING
    passed = [
        limit.filter(
            _record("robotd.daemon", w, "step failed station=%d reason=%s", n, "no return")
        )
        for n in range(100)
    ]
    assert sum(passed) == 1  # one line for a hundred steps that failed alike
    assert limit.filter(
        _record("robotd.daemon", w, "step failed station=%d reason=%s", 1, "bus error")
    )
    # Numbers inside a rendered f-string message fold too (client ports, addresses, ids).
    assert limit.filter(_record("robotd.stream", w, "viewer dropped peer=127.0.0.1:40001"))
    assert not limit.filter(_record("robotd.stream", w, "viewer dropped peer=127.0.0.1:40002"))
    later = _record(
        "robotd.daemon", w, "step failed station=%d reason=%s", 7, "no return", created=11.0
    )
    assert limit.filter(later) and "repeated=99" in later.getMessage()


def test_third_party_lines_fold_per_logger_at_every_level() -> None:
    """The stream's SDK logs one INFO line per dropped message and one ERROR per bad
    request, each with its own text: folded per logger and level."""
    from robot.logs import RateLimitFilter

    limit = RateLimitFilter(interval_s=10.0)
    infos = [
        limit.filter(
            _record(
                "foxglove.websocket.connected_client.send_lossy",
                logging.INFO,
                f"outbox for client 127.0.0.1:{p} full",
            )
        )
        for p in range(1000)
    ]
    errors = [
        limit.filter(
            _record(
                "foxglove.websocket.connected_client.poller",
                logging.ERROR,
                f"Invalid message: {'x' * (p % 50)}",
            )
        )
        for p in range(1000)
    ]
    assert sum(infos) == 1 and sum(errors) == 1
    assert limit.filter(_record("robotd.daemon", logging.INFO, "sweep start station=1"))
    assert limit.filter(_record("robotd.daemon", logging.INFO, "sweep start station=1"))


def test_the_rate_limit_keeps_a_bounded_store_for_any_number_of_distinct_lines() -> None:
    from robot.logs import RateLimitFilter

    limit = RateLimitFilter(interval_s=10.0, max_keys=64)
    words = ["alpha", "bravo", "charlie", "delta", "echo", "golf", "hotel", "india"]
    for n in range(20_000):  # distinct words, not numbers: each its own key
        limit.filter(
            _record(
                "robotd.x", logging.WARNING, "%s %s %s", words[n % 8], words[(n // 8) % 8], str(n)
            )
        )
        assert len(limit) <= 64
