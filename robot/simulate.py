"""``robotd sim``: the whole daemon against the simulated robot, and what only a simulator knows.

The daemon is the one ``robotd run`` starts on the Pi, with the same drivers; only the
buses are emulated and time is virtual (unless ``--realtime``). After the run,
``summary.json`` records what happened (points, failed steps, pauses, stations, simulated and
wall time) and the truth comparison: the pose error at each station (the daemon's estimate
against the body's true pose), the cloud's RMS distance to the true surfaces, and whether
any point was measured while the person was moving in the camera's view.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from drivers.timing import SYSTEM, Timing
from robot.config import Config, EmulationSection, RobotSection, validate
from robot.daemon import Daemon
from robot.hardware import build_robot
from robot.mission import MissionResult
from robot.progress import Progress
from robot.sim.clock import VirtualTimeLoop, VirtualTiming
from robot.sim.robot import SIM_EPOCH, SimRobot
from robot.sim.scenarios import Scenario, scenario
from services.export import atomic_write, default_out_dir
from services.mapping.corrections import corrected_points, corrected_stations
from services.mapping.files import wall_agreement

log = logging.getLogger("robotd.sim")

SIM_EPOCH_NS = int(SIM_EPOCH.timestamp()) * 1_000_000_000


def sim_config(base: Config, chosen: Scenario, *, out_dir: Path, short: bool, seed: int) -> Config:
    """The configuration the simulated robot runs: the scenario's stations and pattern."""
    x0, y0 = chosen.stations[0]
    pattern = chosen.short_pattern if short else chosen.pattern
    sweep = dataclasses.replace(
        base.sweep,
        pan_from_deg=pattern.pan_from_deg,
        pan_to_deg=pattern.pan_to_deg,
        pan_step_deg=pattern.pan_step_deg,
        tilt_from_deg=pattern.tilt_from_deg,
        tilt_to_deg=pattern.tilt_to_deg,
        tilt_step_deg=pattern.tilt_step_deg,
        samples=pattern.samples,
        # The daemon's local frame starts where the robot stands: shift the scenario's.
        stations=tuple((x - x0, y - y0) for x, y in chosen.stations),
        face=(chosen.centre[0] - x0, chosen.centre[1] - y0),
    )
    urg = dataclasses.replace(base.urg, enabled=True) if chosen.urg else base.urg
    return validate(
        dataclasses.replace(
            base,
            robot=RobotSection(hardware="emulated", state_dir=str(out_dir / "state")),
            sweep=sweep,
            urg=urg,
            emulation=EmulationSection(faults=base.emulation.faults, seed=seed),
        ),
        f"scenario {chosen.name}",
    )


def run_sim(
    base: Config,
    name: str = "room",
    *,
    out_dir: Path | None = None,
    realtime: bool = False,
    seed: int = 0,
    short: bool = False,
    stream: bool = True,
    max_sim_s: float = 6 * 3600.0,
    on_daemon: Any = None,
    idle_s: float = 0.0,
    background: list[tuple[str, Any]] | None = None,
) -> dict[str, Any]:
    """Run a scenario to completion; returns the summary (also written to summary.json).

    ``idle_s``: after the mission the daemon stays up this many simulated seconds, idle and
    streaming as on the robot (soak runs); ``background``: more (name, coroutine) tasks."""
    chosen = scenario(name, seed)
    out = out_dir or default_out_dir(name)
    out.mkdir(parents=True, exist_ok=True)
    config = sim_config(base, chosen, out_dir=out, short=short, seed=seed)
    if not stream:
        config = dataclasses.replace(
            config, stream=dataclasses.replace(config.stream, enabled=False)
        )
    loop: asyncio.AbstractEventLoop = asyncio.new_event_loop() if realtime else VirtualTimeLoop()
    timing: Timing = SYSTEM if realtime else VirtualTiming(loop)  # type: ignore[arg-type]
    wall_start = time.monotonic()
    sim = SimRobot(config, chosen, timing=timing, threaded=realtime)
    robot = build_robot(config, emulator=sim, timing=timing, inline=not realtime)
    # Virtual time starts at a fixed epoch, so a run's recording is the same every time;
    # a real-time run is on the system clock like the robot.
    epoch = None if realtime else lambda: SIM_EPOCH_NS + int(loop.time() * 1e9)
    daemon = Daemon(config, robot, out, inline=not realtime, epoch_ns=epoch)
    progress = Progress(daemon, len(config.sweep.stations))
    if on_daemon is not None:
        on_daemon(daemon)  # tests reach the running daemon (its stream port, its services)
    log.info(
        "sim start scenario=%s seed=%d out=%s realtime=%s short=%s",
        name,
        seed,
        out,
        realtime,
        short,
    )
    try:
        stop = asyncio.Event()

        async def time_limit() -> None:
            # A simulated run must end: a mission stuck in simulated time would otherwise
            # spin the CPU forever at thousands of simulated seconds per second.
            await asyncio.sleep(max_sim_s)
            log.error(
                "sim stopped at its time limit sim_s=%.0f: the mission did not finish", max_sim_s
            )
            stop.set()

        async def idle_then_stop() -> None:
            await daemon.mission_done.wait()
            await asyncio.sleep(idle_s)
            stop.set()

        tasks: list[tuple[str, Any]] = [
            ("progress", progress.run()),
            ("time-limit", time_limit()),
            *(background or []),
        ]
        if idle_s > 0:
            tasks.append(("idle", idle_then_stop()))
        if realtime:
            sim.start_thread()
        else:
            tasks.append(("sim-body", sim.run_async()))
        result = loop.run_until_complete(daemon.run(once=idle_s <= 0, stop=stop, background=tasks))
    finally:
        progress.show(final=True)
        robot.close()
        loop.close()
    summary = summarise(
        chosen, sim, daemon, result, seed=seed, short=short, wall_s=time.monotonic() - wall_start
    )
    summary["worst_loop_lag_where"] = getattr(loop, "longest_stall_what", "")
    summary["occupancy_map"] = map_agreement(chosen, sim, daemon)
    atomic_write(out / "summary.json", (json.dumps(summary, indent=2) + "\n").encode())
    log.info(
        "sim done scenario=%s points=%d wall_s=%.1f out=%s",
        name,
        summary["points"],
        summary["wall_time_s"],
        out,
    )
    return summary


def _true_pose_at(sim: SimRobot, t: float) -> tuple[float, float, float]:
    times = sim.truth.array()[:, 0]
    i = int(np.clip(np.searchsorted(times, t), 0, len(times) - 1))
    _, x, y, yaw = sim.truth[i]
    return x, y, yaw


def _moving_in_view_intervals(
    chosen: Scenario, sim: SimRobot, min_area_px: int
) -> list[tuple[float, float]]:
    """When a walking person was discernible in the camera's frames.

    From the renderer's own record of each frame: the person counts as in view when their
    figure covers at least the motion detector's ``min_area_px`` (a smaller sliver is below
    what any detector tuned to ignore noise can see). Each interval runs from the frame
    before the first such frame (the person entered between the two) to its last frame.
    """
    intervals: list[tuple[float, float]] = []
    previous_t: float | None = None
    start: float | None = None
    for t, area in sim.person_pixels.rows():
        moving = any(w.moving(t) for w in chosen.world.walkers)
        inside = moving and area >= min_area_px
        if inside and start is None:
            start = previous_t if previous_t is not None else t
        elif not inside and start is not None:
            intervals.append((start, t))
            start = None
        previous_t = t
    if start is not None and previous_t is not None:
        intervals.append((start, previous_t))
    return intervals


def map_agreement(chosen: Scenario, sim: SimRobot, daemon: Daemon) -> dict[str, Any]:
    """How the daemon's 2D map agrees with the true walls: the share of occupied cells
    within 1.5 cells of a true surface, and their RMS distance. The map is the URG-04LX's
    when there is one, else the sweep's horizontal ring, matched station by station."""
    urg = daemon.maps.urg.mapper
    grid = urg.grid if urg is not None else daemon.maps.stations.grid
    if grid is None:
        why = daemon.maps.stations.why_not or "no station was mapped"
        return {"written": False, "why": why, "occupied_cells": 0}
    x0, y0 = chosen.stations[0]
    config = daemon.config
    height = (
        config.urg.height_m
        if urg is not None
        else config.head.pan_axis_z_m + config.head.tilt_axis_up_m
    )

    def distance(cells: Any) -> Any:
        xy = np.asarray(cells, dtype=np.float64) + np.array([x0, y0])
        return chosen.world.distance_to_surfaces(np.c_[xy, np.full(len(xy), height)])

    agreement = wall_agreement(grid, distance)
    summary: dict[str, Any] = {
        "source": "urg" if urg is not None else "sweep ring",
        "resolution_m": grid.resolution,
        **{k: (round(v, 4) if isinstance(v, float) else v) for k, v in agreement.items()},
    }
    if urg is not None:
        x, y, yaw = urg.pose
        true = sim.pose
        summary["scans"] = urg.stats.scans
        summary["final_pose_error_m"] = round(math.hypot(x + x0 - true.x_m, y + y0 - true.y_m), 4)
        summary["final_yaw_error_deg"] = round(
            abs(math.degrees(math.remainder(yaw - true.yaw_rad, 2 * math.pi))), 3
        )
        summary["ms_per_scan_median"] = round(float(np.median(urg.stats.seconds_array())) * 1e3, 3)
        stats: Any = urg.stats
        graph = hasattr(stats, "loops_accepted")
        summary["mapper"] = "pose graph" if graph else "scan matcher"
        if graph:
            summary["keyframes"] = stats.keyframes
            summary["loop_closures_accepted"] = stats.loops_accepted
            summary["loop_closures_rejected"] = stats.loops_rejected
            summary["map_rebuilds"] = stats.rebuilds
    else:
        summary["stations_matched"] = len(daemon.maps.stations.corrected)
    return summary


def _station_graph(daemon: Daemon) -> dict[str, Any]:
    """What the stations' pose graph did (``used`` false without GTSAM or when off)."""
    graph = daemon.maps.stations.graph
    if graph is None:
        return {"used": False}
    return {"used": True, **dataclasses.asdict(graph.stats)}


def summarise(
    chosen: Scenario,
    sim: SimRobot,
    daemon: Daemon,
    result: MissionResult,
    *,
    seed: int,
    short: bool,
    wall_s: float,
) -> dict[str, Any]:
    x0, y0 = chosen.stations[0]
    # The cloud and station poses as written: with the stations' pose graph, optimised.
    corrections = daemon.maps.stations.corrections()
    good = [p for p in corrected_points(result.points, corrections) if p.ok]
    optimised = corrected_stations(result.station_poses, corrections)
    xyz = np.array([[p.x_m + x0, p.y_m + y0, p.z_m] for p in good]).reshape(-1, 3)
    ranges = np.array([p.range_m for p in good], dtype=np.float64)
    distances = chosen.world.distance_to_surfaces(xyz) if len(xyz) else np.zeros(0)
    near = ranges < 5.0
    stations = []
    for index, ((ox, oy, oyaw, t), (x, y, yaw)) in enumerate(
        zip(result.station_poses, optimised, strict=True)
    ):
        tx, ty, tyaw = _true_pose_at(sim, t)
        stations.append(
            {
                "station": index + 1,
                "reached": result.stations_reached[index]
                if index < len(result.stations_reached)
                else False,
                "estimate": {
                    "x_m": round(x + x0, 4),
                    "y_m": round(y + y0, 4),
                    "yaw_deg": round(math.degrees(yaw), 3),
                },
                "truth": {
                    "x_m": round(tx, 4),
                    "y_m": round(ty, 4),
                    "yaw_deg": round(math.degrees(tyaw), 3),
                },
                "position_error_m": round(math.hypot(x + x0 - tx, y + y0 - ty), 4),
                "yaw_error_deg": round(
                    abs(math.degrees(math.remainder(yaw - tyaw, 2 * math.pi))), 3
                ),
                # The odometry + compass pose's errors, before the graph.
                "odometry_position_error_m": round(math.hypot(ox + x0 - tx, oy + y0 - ty), 4),
                "odometry_yaw_error_deg": round(
                    abs(math.degrees(math.remainder(oyaw - tyaw, 2 * math.pi))), 3
                ),
            }
        )
    moving = _moving_in_view_intervals(chosen, sim, daemon.config.motion.min_area_px)
    spoiled = [
        p.step
        for p in good
        if any(p.first_sample_ns / 1e9 <= b and p.last_sample_ns / 1e9 >= a for a, b in moving)
    ]
    stats = result.stats
    return {
        "scenario": chosen.name,
        "description": chosen.description,
        "seed": seed,
        "short": short,
        "points": len(good),
        "steps": len(result.points),
        "steps_failed": len(result.points) - len(good),
        "steps_remeasured": stats.get("steps_remeasured", 0),
        "failures": dict(stats.get("failures", {})),
        "lidar_outages": len(stats.get("lidar_outages", [])),
        "obstacle_stops": stats.get("obstacle_stops", 0),
        "compass_calibrated_at_start": result.calibrated,
        "stations": stations,
        "station_graph": _station_graph(daemon),
        "pauses": [
            {"start_s": round(a, 3), "end_s": round(b, 3), "duration_s": round(b - a, 3)}
            for a, b in result.pauses
        ],
        "person_moving_in_view": [
            {"start_s": round(a, 3), "end_s": round(b, 3)} for a, b in moving
        ],
        "points_taken_while_person_moved_in_view": len(spoiled),
        "cloud_rms_to_true_surfaces_m": {
            "under_5_m": round(float(np.sqrt(np.mean(distances[near] ** 2))), 5)
            if near.any()
            else None,
            "all": round(float(np.sqrt(np.mean(distances**2))), 5) if len(distances) else None,
            "points_under_5_m": int(near.sum()),
        },
        "gps": {
            "anchor": dataclasses.asdict(result.anchor) if result.anchor else None,
            "anchor_source": result.anchor_source or "none: local coordinates only",
            "fixes": daemon.gps.fix_count,
        },
        "sim_time_s": round(result.sim_time_s, 3),
        "wall_time_s": round(wall_s, 3),
        "worst_loop_lag_ms": round(result.worst_loop_lag_s * 1e3, 1),
        "outputs": sorted([*result.outputs, "summary.json"]),
    }
