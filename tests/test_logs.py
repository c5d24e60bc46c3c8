"""Logs: journald priorities, plain and JSON lines, rate-limited repeats."""

from __future__ import annotations

import io
import json
import logging
from collections.abc import Iterator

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
    monkeypatch: pytest.MonkeyPatch, root_restored: None
) -> None:
    monkeypatch.setenv("JOURNAL_STREAM", "8:12345")
    out = io.StringIO()
    setup_logging("debug", "auto", out)
    log = logging.getLogger("robotd.lidar")
    log.warning("retry errno=%d attempt=%d", 121, 2)
    log.error("gone")
    log.info("ready points=%d", 3)
    log.debug("poll")
    assert out.getvalue().splitlines() == [
        "<4>lidar: retry errno=121 attempt=2",
        "<3>lidar: gone",
        "<6>lidar: ready points=3",
        "<7>lidar: poll",
    ]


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
