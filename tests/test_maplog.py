"""``robotd map`` on real and broken logs: the summary, the trajectory, bad input.

Broken logs are made from the head of fr079 (real scans and real raw odometry), so a scan
that is skipped or repaired is the only difference from the clean run.
"""

from __future__ import annotations

import gzip
import json
import math
import random
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from robot.maplog import map_log
from services.mapping.logs import LogChecks, LogFormatError, checked, read_log
from services.mapping.onboard import graph_available

DATA = Path(__file__).parent / "data"
SCANS = 300  # fr079's first 300 scans: 64 s, about 20 m of driving


def head_lines(count: int = SCANS) -> list[str]:
    """The first ``count`` ODOM + FLASER pairs of fr079, as lines."""
    out: list[str] = []
    flasers = 0
    with gzip.open(DATA / "fr079-raw.log.gz", "rt") as lines:
        for line in lines:
            if line.startswith(("ODOM", "FLASER")):
                out.append(line)
                flasers += line.startswith("FLASER")
                if flasers == count:
                    break
    return out


def write(tmp_path: Path, lines: list[str], name: str = "head.log") -> Path:
    path = tmp_path / name
    path.write_text("".join(lines))
    return path


def flaser_fields(line: str) -> tuple[list[str], int]:
    tokens = line.split()
    return tokens, int(tokens[1])


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], np.ndarray]:
    tmp = tmp_path_factory.mktemp("clean")
    summary = map_log(write(tmp, head_lines()), tmp / "out", loops=False)
    rows = np.loadtxt(tmp / "out" / "trajectory.csv", delimiter=",", skiprows=1)
    return summary, rows


def test_the_summary_and_the_trajectory_keep_the_logs_own_timestamps(
    clean: tuple[dict[str, Any], np.ndarray],
) -> None:
    summary, rows = clean
    stamps = [s.scan.time_s for s in list(read_log(DATA / "fr079-raw.log.gz"))[:SCANS]]
    assert summary["scans_mapped"] == SCANS and len(rows) == SCANS
    assert np.array_equal(np.round(rows[:, 0], 6), np.round(stamps, 6))
    on_disk = json.loads(Path(str(summary["files"][-1])).read_text())
    assert on_disk["scans_read"] == SCANS
    assert on_disk["skipped"] == {"few_returns": 0, "time_backwards": 0,
                                  "odometry_jumps_dropped": 0}  # fmt: skip
    for key in ("ms_per_scan_median", "ms_per_scan_p99", "ms_per_scan_max"):
        assert on_disk[key] > 0.0


def test_garbage_lines_are_refused_with_the_file_and_line(tmp_path: Path) -> None:
    rng = random.Random(7)
    lines = head_lines(40)
    for _ in range(5):
        k = rng.randrange(len(lines))
        bad = lines.copy()
        tokens = bad[k].split()
        # A field the reader uses: a range or the stamp of a FLASER, the pose of an ODOM
        # (CARMEN's other fields, and message types it does not know, are not read).
        if tokens[0] == "FLASER":
            n = int(tokens[1])
            field = rng.choice([rng.randrange(2, 2 + n), 8 + n])
        else:
            field = rng.randrange(1, 4)
        tokens[field] = rng.choice(["x", "1e", "--", "0x1g"])
        bad[k] = " ".join(tokens) + "\n"
        with pytest.raises(LogFormatError, match=rf"bad\.log:{k + 1}: bad"):
            map_log(write(tmp_path, bad, "bad.log"), tmp_path / "out", loops=False)


def test_nan_ranges_and_a_scan_of_zero_beams_are_counted_and_skipped(
    tmp_path: Path, clean: tuple[dict[str, Any], np.ndarray]
) -> None:
    lines = head_lines()
    flasers = [i for i, line in enumerate(lines) if line.startswith("FLASER")]
    for k in flasers[100:103]:  # three scans of nothing but NaN
        tokens, n = flaser_fields(lines[k])
        tokens[2 : 2 + n] = ["nan"] * n
        lines[k] = " ".join(tokens) + "\n"
    tokens, n = flaser_fields(lines[flasers[150]])  # one scan of zero beams
    lines[flasers[150]] = " ".join(["FLASER", "0", *tokens[2 + n :]]) + "\n"
    summary = map_log(write(tmp_path, lines), tmp_path / "out", loops=False)
    assert summary["skipped"]["few_returns"] == 4
    assert summary["scans_mapped"] == SCANS - 4
    # Their odometry was carried to the next scan: the robot ends where it did.
    end, clean_end = summary["final_pose"], clean[0]["final_pose"]
    assert math.dist(end[:2], clean_end[:2]) < 0.05, (end, clean_end)


def test_a_log_of_only_empty_scans_is_a_clear_error(tmp_path: Path) -> None:
    lines = [line for line in head_lines(5) if line.startswith("FLASER")]
    empty = [" ".join(["FLASER", "0", *flaser_fields(x)[0][2 + 360 :]]) + "\n" for x in lines]
    with pytest.raises(ValueError, match=r"no scans to map \(5 read, 5 with fewer than 10"):
        map_log(write(tmp_path, empty), tmp_path / "out")


def test_timestamps_going_backwards_and_kilometre_odometry_jumps_are_counted(
    tmp_path: Path, clean: tuple[dict[str, Any], np.ndarray]
) -> None:
    lines = head_lines()
    flasers = [i for i, line in enumerate(lines) if line.startswith("FLASER")]
    tokens, n = flaser_fields(lines[flasers[120]])
    tokens[8 + n] = f"{float(tokens[8 + n]) - 60.0:.6f}"  # a minute back
    lines[flasers[120]] = " ".join(tokens) + "\n"
    odom = flasers[200] - 1  # the ODOM line before scan 200 teleports 3 km, and back after
    assert lines[odom].startswith("ODOM")
    parts = lines[odom].split()
    parts[1] = f"{float(parts[1]) + 3000.0:.6f}"
    lines[odom] = " ".join(parts) + "\n"
    summary = map_log(write(tmp_path, lines), tmp_path / "out", loops=False)
    skipped = summary["skipped"]
    assert skipped["time_backwards"] == 1
    assert skipped["odometry_jumps_dropped"] == 2  # there and back
    end, clean_end = summary["final_pose"], clean[0]["final_pose"]
    assert math.dist(end[:2], clean_end[:2]) < 0.1, (end, clean_end)


def test_checked_carries_a_skipped_scans_odometry_to_the_next() -> None:
    from services.mapping.logs import LoggedScan
    from services.mapping.mapper import Scan

    angles = np.linspace(-1.5, 1.5, 50)
    good = Scan(np.full(50, 2.0), angles, 0.0)
    empty = Scan(np.full(50, np.nan), angles, 0.1)
    step = (0.1, 0.0, 0.1)
    logs = [LoggedScan(good, None), LoggedScan(empty, step), LoggedScan(good, step)]
    checks = LogChecks()
    out = list(checked(logs, checks))
    assert checks.few_returns == 1 and len(out) == 2
    moved = out[1].odometry
    assert moved is not None
    assert moved[0] == pytest.approx(0.1 + 0.1 * math.cos(0.1)) and moved[2] == pytest.approx(0.2)


def test_a_short_step_stamped_milliseconds_after_the_last_is_no_jump() -> None:
    """A merged log's stamps can be milliseconds off (Intel's put 3 cm steps 3 ms apart,
    10 m/s): a step under half a metre is kept however close the stamps; a kilometre is
    dropped however far apart. The scan's other fields go through."""
    from services.mapping.logs import LoggedScan
    from services.mapping.mapper import Scan

    angles = np.linspace(-1.5, 1.5, 50)
    scans = [Scan(np.full(50, 2.0), angles, t) for t in (0.0, 0.003, 0.006, 100.0)]
    steps = [None, (0.04, 0.0, 0.0), (0.6, 0.0, 0.0), (3000.0, 0.0, 0.0)]
    logs = [LoggedScan(s, o, None, "keyframe", 1.0) for s, o in zip(scans, steps, strict=True)]
    checks = LogChecks()
    out = list(checked(logs, checks))
    assert [o.odometry for o in out] == [None, (0.04, 0.0, 0.0), None, None]
    assert checks.odometry_jumps == 2
    assert all(o.host == "keyframe" and o.logger_s == 1.0 for o in out)


@pytest.mark.skipif(not graph_available(), reason="GTSAM (the slam extra) is not installed")
def test_the_pose_graph_maps_the_same_head_and_reports_its_closures(tmp_path: Path) -> None:
    summary = map_log(write(tmp_path, head_lines()), tmp_path / "out")
    assert summary["mapper"] == "pose graph"
    assert summary["keyframes"] > 50
    for key in ("loop_closures_accepted", "loop_closures_rejected", "map_rebuilds"):
        assert isinstance(summary[key], int)
    assert summary["final_optimisation_s"] >= 0.0
    assert isinstance(summary["scans_found_again"], int)
    rows = np.loadtxt(tmp_path / "out" / "trajectory.csv", delimiter=",", skiprows=1)
    assert len(rows) == SCANS and np.all(np.isfinite(rows))
