"""``robotd replay FILE.mcap``: the same services on recorded raw readings, the same outputs.

The recording holds every input the pose estimator saw, in order (wheel ticks at each pose
update, compass headings, the yaw reset after a calibration spin), and every LIDAR sample
with the step it belongs to. Replay feeds them, in the recorded order, into a fresh
:class:`~services.odometry.PoseEstimator` and :class:`~services.odometry.PoseHistory`; at
each recorded step it runs the configured range filter on the step's samples, takes the pose
from the history as it stood at that moment (as the live sweep did), and computes the point
with the head geometry. ``/sweep/emit`` says which measurement of a step became final.
The outputs go through the same writer as the live daemon's, so with the recorded
configuration the cloud is the live one bit for bit; a truncated recording (power cut)
replays up to its last flush.

``robotd export`` writes the cloud (PLY, PCD) and the horizontal ring's occupancy map
(PGM + YAML) from a recording (by replaying it) or from a session directory.
"""

from __future__ import annotations

import logging
import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from drivers.urg import UrgParameters, UrgScan
from robot.config import Config, ConfigError, load_config
from robot.outputs import write_files
from robot.wiring import head_geometry, range_filter
from services.geo import GeoAnchor
from services.mapping.corrections import corrected_session
from services.mapping.mapper import Scan
from services.mapping.onboard import RobotScanMapper, StationMapper, trajectory_rows
from services.messages import FailureKind, StepFailure, SweepPoint
from services.odometry import DiffDriveOdometry, PoseEstimator, PoseHistory
from services.recording import NotARecording, read_recording
from services.sweep import step_point

log = logging.getLogger("robotd.replay")


class ReplayError(ValueError):
    """The file is not a robotd recording (no configuration, unreadable)."""


#: What a recorded message with a missing, renamed or mistyped field raises when read.
_BAD_MESSAGE = (LookupError, TypeError, ValueError, AttributeError, ArithmeticError)


def _config(toml: str, name: str) -> Config:
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as handle:
        handle.write(toml)
    try:
        return load_config(handle.name)
    finally:
        Path(handle.name).unlink(missing_ok=True)


def replay(path: Path, out_dir: Path, *, config: Config | None = None) -> dict[str, Any]:
    """Rebuild the session in ``path`` into ``out_dir``; returns what it found."""
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such recording")
    try:
        readback = read_recording(path)
    except NotARecording as exc:
        raise ReplayError(str(exc)) from None
    except OSError as exc:
        raise ReplayError(f"{path}: {exc}") from None
    messages = readback.messages
    if not messages or messages[0].topic != "/robotd/config":
        raise ReplayError(f"{path}: not a robotd recording (no /robotd/config first)")
    try:
        cfg = config or _config(str(messages[0].message["toml"]), str(path))
    except (KeyError, ConfigError) as exc:
        raise ReplayError(f"{path}: its recorded configuration is unusable: {exc}") from None
    enc = cfg.encoders
    estimator = PoseEstimator(DiffDriveOdometry(enc.metres_per_tick, enc.track_width_m))
    history = PoseHistory()
    filter_ = range_filter(cfg)
    head = head_geometry(cfg)
    measured: dict[tuple[int, int, int], SweepPoint] = {}
    points: list[SweepPoint] = []
    index: dict[tuple[int, int], int] = {}
    station_poses: list[tuple[float, float, float, int]] = []
    anchor: GeoAnchor | None = None
    samples = 0
    skipped = 0
    urg_map = RobotScanMapper((cfg.urg.x_m, cfg.urg.y_m), loops=cfg.urg.loop_closure)
    for item in messages[1:]:
        m = item.message
        topic = item.topic
        try:  # one damaged message (a renamed key, a flipped bit) costs that message only
            if topic == "/raw/wheels":
                if "left" in m:
                    driving = bool(m.get("driving", False))  # older recordings: none
                    estimator.wheels(int(m["left"]), int(m["right"]), driving=driving)
                history.append(estimator.pose(int(m["stamp_ns"])))
            elif topic == "/raw/compass":
                if m.get("reset"):
                    estimator.yaw_rad = None
                elif m.get("absent"):
                    if estimator.yaw_rad is None:
                        estimator.yaw_rad = 0.0
                else:
                    estimator.compass(
                        math.radians(90.0 - float(m["heading_deg"])), int(m["stamp_ns"])
                    )
            elif topic == "/raw/lidar":
                samples += 1
            elif topic == "/raw/urg":
                amin, amax, ares, afrt = (int(v) for v in m["steps"])
                angles = UrgParameters(ares=ares, amin=amin, amax=amax, afrt=afrt).angles()
                urg = UrgScan(np.asarray(m["values_mm"], dtype=np.int64), m["timestamp_ms"], angles)
                px, py, pyaw = (float(v) for v in m["odometry_pose"])
                taken_ns = int(m.get("taken_ns", m["stamp_ns"]))  # older recordings: arrival
                spinning = bool(m.get("spinning", False))  # older recordings: none
                urg_map.add(Scan(urg.ranges_m, angles, taken_ns / 1e9), (px, py, pyaw), spinning)
                urg_map.close_loops()  # as the daemon does, after each scan's match
            elif topic == "/sweep/step":
                point = _point(m, history, filter_, head)
                measured[(point.station, point.step, point.attempt)] = point
            elif topic == "/sweep/emit":
                key = (int(m["station"]), int(m["step"]), int(m["attempt"]))
                emitted = measured.get(key)
                if emitted is None:
                    continue
                slot = (emitted.station, emitted.step)
                if slot in index:
                    points[index[slot]] = emitted
                else:
                    index[slot] = len(points)
                    points.append(emitted)
            elif topic == "/mission/station":
                station_poses.append(
                    (float(m["x_m"]), float(m["y_m"]), float(m["yaw_rad"]), int(m["stamp_ns"]))
                )
            elif topic == "/gps/anchor":
                anchor = GeoAnchor(m["latitude_deg"], m["longitude_deg"], m["altitude_m"])
        except _BAD_MESSAGE:
            skipped += 1
    # The outputs' times are Unix epoch seconds. The configuration, first in every file, is
    # stamped on both clocks at once: its log time (epoch) less its stamp (the daemon's
    # monotonic clock) is the offset the daemon had.
    first = messages[0]
    offset_s = (first.log_time_ns - int(first.message.get("stamp_ns", first.log_time_ns))) / 1e9
    station_map = StationMapper(graph=cfg.sweep.station_graph)
    for number, (x, y, yaw, stamp_ns) in enumerate(station_poses, 1):
        station_points = sorted((p for p in points if p.station == number), key=lambda p: p.step)
        station_map.add_station(station_points, (x, y, yaw), stamp_ns / 1e9)
    mapper = urg_map.mapper or station_map.mapper
    done = [(x, y, yaw, stamp_ns / 1e9) for x, y, yaw, stamp_ns in station_poses]
    # With the stations' pose graph, the cloud and path as it optimised them, as the daemon.
    cloud, path_rows, stations_xy = corrected_session(
        points, history.path(), done, station_map.corrections()
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    written = write_files(
        out_dir,
        cloud,
        path_rows,
        anchor,
        stations_xy,
        mapper.grid if mapper is not None else None,
        trajectory_rows(mapper) if mapper is not None else [],
        offset_s,
    )
    if readback.truncated:
        log.warning("recording ends early (%s): replayed up to its last record", readback.error)
    if skipped or readback.corrupt:
        log.warning(
            "recording has damaged messages skipped=%d undecodable=%d", skipped, readback.corrupt
        )
    return {
        "recording": str(path),
        "messages": len(messages),
        "lidar_samples": samples,
        "points": sum(p.ok for p in points),
        "steps": len(points),
        "truncated": readback.truncated,
        "skipped_messages": skipped + readback.corrupt,
        "outputs": sorted(written),
    }


def _point(m: dict[str, Any], history: PoseHistory, range_filter: Any, head: Any) -> SweepPoint:
    station, step, attempt = int(m["station"]), int(m["step"]), int(m["attempt"])
    mid_ns = int(m["mid_ns"])
    pose = history.at(mid_ns)
    pan, tilt = float(m["pan_deg"]), float(m["tilt_deg"])
    good = [float(s) for s in m["samples_m"]]
    first_ns, last_ns = int(m["first_ns"]), int(m["last_ns"])
    failure = None
    if m.get("failed") or not good:
        kind = FailureKind.LIDAR_SILENT if m.get("lidar_silent") else FailureKind.NOTHING_SEEN
        failure = StepFailure(kind, str(m.get("failed") or "no sample"))
    return step_point(
        station=station,
        step=step,
        attempt=attempt,
        pan_deg=pan,
        tilt_deg=tilt,
        times_ns=(first_ns, mid_ns, last_ns),
        pose=pose,
        head=head,
        samples_m=tuple(good) if failure is None else (),
        range_m=range_filter.estimate(good) if failure is None else None,
        failure=failure,
    )


def export(source: Path, out_dir: Path) -> dict[str, Any]:
    """PLY, PCD and PGM + YAML from a recording, or from a session directory's cloud.ply."""
    if source.is_dir():
        from services.export import atomic_write, pcd_bytes, read_ply

        ply = source / "cloud.ply"
        if not ply.exists():
            raise FileNotFoundError(f"{source}: no cloud.ply (not a robotd session directory)")
        try:
            cloud = read_ply(ply.read_bytes())
        except (ValueError, LookupError, TypeError) as exc:
            raise ReplayError(f"{ply}: not a readable PLY cloud: {exc}") from None
        xyz = np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=-1).astype(np.float64)
        rgb = np.stack([cloud["red"], cloud["green"], cloud["blue"]], axis=-1)
        out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write(out_dir / "cloud.ply", ply.read_bytes())
        atomic_write(out_dir / "cloud.pcd", pcd_bytes(xyz, rgb, cloud["station"]))
        written = ["cloud.ply", "cloud.pcd"]
        for name in ("map.pgm", "map.yaml"):
            if (source / name).exists():
                atomic_write(out_dir / name, (source / name).read_bytes())
                written.append(name)
        return {"source": str(source), "points": len(cloud), "outputs": written}
    summary = replay(source, out_dir)
    return summary
