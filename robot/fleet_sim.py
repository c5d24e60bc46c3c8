"""``robotd sim --fleet N``: N simulated robots and a base station on one machine.

Each robot is its own ``robotd sim`` process in its own strip of the hall (``hall@K/N``),
with a URG and its fleet link on; the base station (:class:`robot.base.BaseStation`) runs
in this process, over loopback only (an explicit ``tcp/127.0.0.1`` endpoint, scouting
off). When every robot is done, the robots' maps are merged into one site map. Each robot's
frame is placed by its start pose as a user would configure it (the true one, off by a
drawn 10-20 cm; its heading the compass's, within 0.5 degrees), then registered by matching
against the others' maps
(:mod:`services.mapping.merge`). The summary puts the site frame on the true frame by every
robot's start (least squares), then compares the site map with the hall's true walls and
each placement with its true start (and both again through the first robot's start alone),
and counts each robot's traffic and the latency from a robot's reading to the base
station's viewers.
"""

from __future__ import annotations

import json
import math
import random
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from robot.base import BaseStation
from robot.config import Config
from robot.sim.scenarios import scenario
from services.export import atomic_write, default_out_dir
from services.mapping.corrections import correction
from services.mapping.files import FREE, OCCUPIED, UNKNOWN
from services.mapping.mapper import Pose, compose, relative, transformed
from services.mapping.merge import (
    OCCUPIED_PERCENT,
    RobotMap,
    decode_grid,
    held_together,
    merge,
    occupied_points,
)
from services.mapping.merge import UNKNOWN as UNKNOWN_PERCENT

SITE = "sim"


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def _robot_config(endpoint: str, robot: str) -> str:
    return (
        f'[fleet]\nenabled = true\nsite = "{SITE}"\nrobot = "{robot}"\nconnect = ["{endpoint}"]\n'
        "[stream]\nport = 0\n"
    )


def run_fleet(
    base_config: Config,
    n: int,
    *,
    out_dir: Path | None,
    seed: int,
    short: bool,
    realtime: bool = False,
    on_station: Callable[[BaseStation], None] | None = None,
) -> dict[str, Any]:
    """Run the fleet to completion; the summary (also ``summary.json`` in ``out_dir``).

    ``realtime``: the robots run on the system clock (``robotd sim --realtime``), so their
    messages carry the time of the reading and a viewer can measure its latency;
    ``on_station``: called with the base station once it listens, before the robots start."""
    del base_config  # each robot reads its own configuration file
    out = out_dir or default_out_dir(f"fleet{n}")
    out.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    robots = [f"r{k + 1}" for k in range(n)]
    truth, configured = _starts(robots, n, seed)
    # Merging every 10 s while the robots drive, as ``robotd base --start`` does.
    station = BaseStation(SITE, listen=(endpoint,), port=0, record=out / "site.mcap",
                          starts=configured, merge_every_s=10.0)  # fmt: skip
    if on_station is not None:
        on_station(station)
    started = time.monotonic()
    processes = []
    try:
        for k, robot in enumerate(robots):
            config = out / f"{robot}.toml"
            config.write_text(_robot_config(endpoint, robot))
            command = [sys.executable, "-m", "robot.cli", "--config", str(config),
                       "--log-format", "plain", "sim", "--scenario", f"hall@{k}/{n}",
                       "--seed", str(seed + k), "--out", str(out / robot)]  # fmt: skip
            if short:
                command.append("--short")
            if realtime:
                command.append("--realtime")
            log = (out / f"{robot}.log").open("w")
            processes.append(subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT))
        codes = [p.wait(timeout=1800) for p in processes]
        time.sleep(1.0)  # the last messages in flight
        wall_s = time.monotonic() - started
        merging = time.perf_counter()
        site = station.publish_site_map()  # into the site recording too
        merge_s = time.perf_counter() - merging
        summary = _summarise(station, site, robots, truth, configured, seed, codes, wall_s, out)
        summary["site_merge_s"] = round(merge_s, 2)  # registering and merging, the last time
    finally:
        for p in processes:
            if p.poll() is None:
                p.kill()
        station.close()
    atomic_write(out / "summary.json", (json.dumps(summary, indent=1) + "\n").encode())
    return summary


def _starts(robots: list[str], n: int, seed: int) -> tuple[dict[str, Pose], dict[str, Pose]]:
    """Each robot's true start (its daemon's frame: the start, axes east and north) and the
    start a user would configure: measured with a tape (10-20 cm off), the compass's heading
    (within 0.5 degrees)."""
    rng = random.Random(seed)
    truth: dict[str, Pose] = {}
    configured: dict[str, Pose] = {}
    for k, robot in enumerate(robots):
        x, y = scenario(f"hall@{k}/{n}", seed + k).stations[0]
        truth[robot] = (x, y, 0.0)
        r, bearing = rng.uniform(0.1, 0.2), rng.uniform(-math.pi, math.pi)
        dth = math.radians(rng.uniform(-0.5, 0.5))
        configured[robot] = (x + r * math.cos(bearing), y + r * math.sin(bearing), dth)
    return truth, configured


def _summarise(
    station: BaseStation,
    site: RobotMap | None,
    robots: list[str],
    truth: dict[str, Pose],
    configured: dict[str, Pose],
    seed: int,
    codes: list[int],
    wall_s: float,
    out: Path,
) -> dict[str, Any]:
    placed = {**configured, **station.placements}
    scores = station.match_scores
    world = scenario("hall", seed).world
    maps = {r: decode_grid(p) for r, p in station.maps.items() if r in truth}
    summary: dict[str, Any] = {"robots": len(robots), "exit_codes": codes,
                               "wall_time_s": round(wall_s, 1)}  # fmt: skip
    # The site frame onto the true frame by the starts of the robots registered together
    # (least squares), as trajectory benchmarks align an estimate before scoring it; the
    # first robot's start alone would count that one robot's compass (its map turns with
    # it) as every robot's error. Both are reported. A robot left at its configured start
    # (its match not trusted) is not one body with the others: it is scored, not aligned on.
    anchor = robots[0]
    held = held_together(robots, scores)
    to_truth = _aligned({r: placed[r] for r in held}, truth)
    first = correction(placed[anchor], truth[anchor])

    def off(poses: dict[str, Pose], robot: str, move: Pose) -> list[float]:
        """How far ``robot``'s pose, moved into the true frame, is from its true start."""
        d = relative(truth[robot], compose(move, poses[robot]))
        return [round(math.hypot(d[0], d[1]), 4), round(abs(math.degrees(d[2])), 4)]

    def near_walls(xy: np.ndarray[Any, Any]) -> float:
        near = world.distance_to_surfaces(np.c_[xy, np.full(len(xy), 0.3)]) <= 0.06
        return round(float(near.mean()), 4) if len(xy) else 0.0

    if site is not None:
        cells = occupied_points(site)
        walls = transformed(cells, to_truth)
        centre = np.mean([placed[r][:2] for r in held], axis=0)
        summary["site_map"] = {
            "occupied_cells": len(cells),
            "within_6_cm_of_a_wall": near_walls(walls),
            # The site frame's own error (the configured starts', on average): how far and
            # how much the alignment moves the robots' starts' centroid.
            "site_frame_off_m": round(math.dist(centre, transformed(centre[None], to_truth)[0]), 4),
            "site_frame_turn_deg": round(math.degrees(to_truth[2]), 3),
            "anchored_on_first_within_6_cm": near_walls(transformed(cells, first)),
        }  # fmt: skip
        # Moved as a whole onto the walls (the best rigid move): how well the robots' maps
        # fit each other, whatever frame they are in.
        fit = _fitted(world, walls)
        summary["site_map"]["fitted_within_6_cm"] = near_walls(transformed(walls, fit))
        summary["site_map"]["fitted_turn_deg"] = round(math.degrees(fit[2]), 3)
        # The same maps placed at their true starts: what registration could reach with
        # these maps (each robot's own frame is where its map started, a centimetre or two
        # off its true start).
        if maps:
            summary["site_map"]["at_true_starts_within_6_cm"] = near_walls(
                occupied_points(merge(maps, {r: truth[r] for r in maps}, site.resolution))
            )
        atomic_write(out / "site_map.png", _picture(site))
    summary["alignment"] = {
        r: {"configured_m_deg": off(configured, r, (0.0, 0.0, 0.0)),
            "registered_m_deg": off(placed, r, to_truth),
            "registered_from_first_m_deg": off(placed, r, first),
            "score": round(scores.get(r, 0.0), 3)}
        for r in robots if r == anchor or r in station.placements
    }  # fmt: skip
    # Per second of the robot's simulated mission (the simulator runs faster than that).
    traffic = {}
    own: dict[str, float] = {}
    for robot in robots:
        robot_summary = out / robot / "summary.json"
        read = json.loads(robot_summary.read_text()) if robot_summary.exists() else {}
        sim_s = read.get("sim_time_s", 0)
        sent = station.counts.bytes.get(robot)
        if sent is not None:
            traffic[robot] = round(sent / 1024 / sim_s, 1) if sim_s else None
        if "occupancy_map" in read:  # the robot's own map, scored by its own simulator
            own[robot] = read["occupancy_map"]["within_tolerance"]
    summary["traffic_kb_per_simulated_s"] = traffic
    summary["robot_maps_within_6_cm"] = own
    summary["messages"] = dict(station.counts.robots)
    return summary


def _aligned(placed: dict[str, Pose], truth: dict[str, Pose]) -> Pose:
    """The rigid move (about the origin) that brings the ``placed`` starts' positions
    nearest the ``truth``'s in the least-squares sense (Horn's closed form in the plane);
    with one robot, the move that puts its placement on its true start."""
    robots = [r for r in placed if r in truth]
    if len(robots) < 2:
        return correction(placed[robots[0]], truth[robots[0]]) if robots else (0.0, 0.0, 0.0)
    p = np.array([placed[r][:2] for r in robots])
    q = np.array([truth[r][:2] for r in robots])
    pc, qc = p.mean(axis=0), q.mean(axis=0)
    h = (p - pc).T @ (q - qc)
    turn = math.atan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
    c, s = math.cos(turn), math.sin(turn)
    t = qc - np.array([[c, -s], [s, c]]) @ pc
    return (float(t[0]), float(t[1]), turn)


def _fitted(world: Any, pts: np.ndarray[Any, Any]) -> Pose:
    """The rigid move (x, y metres, yaw rad, about the world's origin) that brings ``pts``
    (N, 2) nearest the world's walls: Gauss-Newton on their distances, those past 6 cm left
    out, differences of 0.1 mm and 0.1 mrad for the Jacobian."""
    centre = pts.mean(axis=0) if len(pts) else np.zeros(2)

    def distances(p: np.ndarray[Any, Any]) -> np.ndarray[Any, Any]:
        xy = transformed(pts - centre, (p[0], p[1], p[2])) + centre
        d: np.ndarray[Any, Any] = world.distance_to_surfaces(np.c_[xy, np.full(len(xy), 0.3)])
        return d

    p = np.zeros(3)
    for _ in range(15 if len(pts) >= 3 else 0):
        d = distances(p)
        keep = d < 0.06
        jac = np.stack([(distances(p + e)[keep] - d[keep]) / 1e-4 for e in np.eye(3) * 1e-4], 1)
        step = np.linalg.lstsq(jac, -d[keep], rcond=None)[0]
        p += step
        if np.abs(step).max() < 1e-5:
            break
    # About the centre, as a move about the origin: x -> R (x - c) + c + t.
    about = (float(centre[0] + p[0]), float(centre[1] + p[1]), float(p[2]))
    return compose(about, (-float(centre[0]), -float(centre[1]), 0.0))


def _picture(site: RobotMap) -> bytes:
    """The site map as a PNG: walls black, free white, unknown grey, north up."""
    cells, seen = site.cells, site.cells != UNKNOWN_PERCENT
    image = np.full(cells.shape, UNKNOWN, dtype=np.uint8)
    image[seen & (cells >= OCCUPIED_PERCENT)] = OCCUPIED
    image[seen & (cells <= 25)] = FREE
    ok, png = cv2.imencode(".png", image[::-1])
    if not ok:  # pragma: no cover
        raise ValueError("the site map could not be encoded")
    return bytes(png.tobytes())
