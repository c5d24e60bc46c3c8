"""The ``robotd`` command line.

Exit status: 0 success; 1 a check or task failed; 2 bad configuration or usage (the
daemon's unit lists 2 in ``RestartPreventExitStatus=`` so systemd does not restart-loop
on a typo). Expected failures print one line on stderr, never a traceback.

Why one module: every command's arguments and its handler, side by side, so ``--help``,
the README's commands table and the code are checked against one file.
"""

from __future__ import annotations

import argparse
import datetime as dt
import importlib.metadata
import logging
import math
import os
import sys
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from robot.config import FAULTS, Config, ConfigError, load_config, to_toml
from robot.sim.scenarios import SCENARIOS

EXIT_OK, EXIT_FAILED, EXIT_CONFIG = 0, 1, 2
#: Faults that act on what only the running daemon does (a wedge after 3 s of sweeping, the
#: recording's disk): `robotd check` refuses them rather than show 13 OK.
RUN_ONLY_FAULTS = ("i2c.wedged", "recording.disk_full")
log = logging.getLogger("robotd")


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (usage errors are exit 2, like a bad configuration)."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(EXIT_CONFIG, f"{self.prog}: {message} (see {self.prog.split()[0]} --help)\n")


def _number(lo: float, hi: float, kind: type = float) -> Callable[[str], Any]:
    """An argparse type: a finite number in [lo, hi]."""

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not (math.isfinite(value) and lo <= value <= hi):
            raise argparse.ArgumentTypeError(f"expected {lo:g}..{hi:g}, got {text!r}")
        return value

    return parse


def _version() -> str:
    try:
        return importlib.metadata.version("robotd")
    except importlib.metadata.PackageNotFoundError:  # run from a checkout, not installed
        return "unknown"


def _start(text: str) -> tuple[str, tuple[float, float, float]]:
    robot, _, pose = text.partition("=")
    try:
        x, y, yaw = (float(v) for v in pose.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ROBOT=X,Y,YAW_DEG, got {text!r}") from None
    if not all(math.isfinite(v) for v in (x, y, yaw)) or not robot:
        raise argparse.ArgumentTypeError(f"expected a robot and finite numbers, got {text!r}")
    return robot, (x, y, math.radians(yaw))


def _scenario_name(text: str) -> str:
    from robot.sim.scenarios import scenario

    try:
        scenario(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _global_options(parser: argparse.ArgumentParser, *, top: bool) -> None:
    """--config, --log-level, --log-format: accepted before the subcommand or after it (on a
    subcommand the defaults are suppressed, so a value given before is kept)."""
    default: Any = (lambda value: value) if top else (lambda value: argparse.SUPPRESS)
    parser.add_argument(
        "--config",
        metavar="FILE",
        default=default(None),
        help="TOML configuration (default: built-in, emulated robot)",
    )
    parser.add_argument(
        "--log-level", default=default("info"), choices=["debug", "info", "warning", "error"]
    )
    parser.add_argument(
        "--log-format",
        default=default("auto"),
        choices=["auto", "plain", "journal", "json"],
        help="auto: journal priorities under systemd, plain otherwise",
    )


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="robotd",
        description="Daemon of a Raspberry Pi mapping robot. Without --config it runs the emulated robot.",
    )
    parser.add_argument("--version", action="version", version=f"robotd {_version()}")
    _global_options(parser, top=True)
    commands = parser.add_subparsers(
        dest="command", required=True, metavar="COMMAND", parser_class=_Parser
    )

    check = commands.add_parser(
        "check", help="probe every part and print a table of OK/FAIL with hints"
    )
    check.add_argument(
        "--fault",
        action="append",
        default=[],
        choices=FAULTS,
        metavar="FAULT",
        help="emulated robot only: inject a fault (repeatable): " + ", ".join(FAULTS),
    )

    run = commands.add_parser(
        "run", help="the daemon: sweep the configured stations, stream, write outputs"
    )
    run.add_argument(
        "--out",
        metavar="DIR",
        help="output directory (default: the state directory's session-<time>)",
    )
    run.add_argument(
        "--once", action="store_true", help="exit after the mission instead of idling until stopped"
    )

    sim = commands.add_parser(
        "sim", help="run the daemon against the simulated robot in a simulated world"
    )
    sim.add_argument("--scenario", default="room", type=_scenario_name,
                     help=f"one of {', '.join(SCENARIOS)} (default room)")  # fmt: skip
    sim.add_argument("--fleet", type=_number(1, 16, int), metavar="N",
                     help="N simulated robots (each its own process) and a base station")  # fmt: skip
    sim.add_argument(
        "--out", metavar="DIR", help="output directory (default: ./robotd-out/<scenario>-<time>/)"
    )
    sim.add_argument(
        "--realtime",
        action="store_true",
        help="pace simulated time to the wall clock, for watching live",
    )
    sim.add_argument(
        "--seed",
        type=_number(0, 2**31 - 1, int),
        default=0,
        help="noise seed; the same seed gives the same cloud, bit for bit",
    )
    sim.add_argument("--short", action="store_true", help="coarse sweep pattern (what CI runs)")
    sim.add_argument("--no-stream", action="store_true", help="do not start the live stream")

    base = commands.add_parser(
        "base", help="the fleet's base station: every robot of a site on one live stream"
    )
    base.add_argument("--site", default="site", help="the robots' [fleet] site (default: site)")
    base.add_argument(
        "--listen", action="append", metavar="ENDPOINT",
        help="zenoh endpoint for the robots (default tcp/127.0.0.1:7447; repeatable)",
    )  # fmt: skip
    base.add_argument("--port", type=_number(0, 65535, int), default=8765,
                      help="the viewers' WebSocket port on 127.0.0.1 (default 8765)")  # fmt: skip
    base.add_argument("--record", metavar="FILE.mcap", help="record the whole site into one MCAP")
    base.add_argument("--users", metavar="FILE",
                      help="robot:password lines (chmod 600): robots log in, each on its own keys")  # fmt: skip
    base.add_argument("--start", action="append", metavar="ROBOT=X,Y,YAW_DEG", type=_start,
                      help="a robot's start in the site frame (metres, degrees); the site map "
                      "merges the robots given one, every 10 s (repeatable)")  # fmt: skip

    mapper = commands.add_parser(
        "map",
        help="map a recorded 2D lidar log: map.pgm + map.yaml, map.png, trajectory.csv, "
        "summary.json",
    )
    mapper.add_argument("log", help="BreezySLAM .dat or CARMEN .log / .log.gz")
    mapper.add_argument("--out", metavar="DIR", help=_OUT_HELP)
    mapper.add_argument(
        "--no-odometry", action="store_true", help="ignore the log's odometry (scan matching only)"
    )
    mapper.add_argument(
        "--no-loops",
        action="store_true",
        help="the scan matcher alone, no pose graph (what 32-bit Pi OS, without GTSAM, runs)",
    )
    mapper.add_argument(
        "--resolution",
        type=_number(0.005, 1.0),
        default=0.04,
        help="cell size in metres, 0.005..1 (default 0.04)",
    )

    replay = commands.add_parser(
        "replay", help="run the services on a recording's raw readings and write the outputs"
    )
    replay.add_argument("recording", help="an .mcap file from the state directory's recordings/")
    replay.add_argument("--out", metavar="DIR", help=_OUT_HELP)
    export = commands.add_parser(
        "export", help="a recording (.mcap) or a session directory to PLY, PCD and PGM+YAML"
    )
    export.add_argument("source", help="an .mcap recording or a session directory")
    export.add_argument("--out", metavar="DIR", help=_OUT_HELP)

    recover = commands.add_parser(
        "recover", help="rewrite a torn recording (power cut, SIGKILL) into an indexed one"
    )
    recover.add_argument("recording", help="an .mcap file")
    recover.add_argument("--out", metavar="FILE", help="write here (default: replace it)")

    config = commands.add_parser("config", help="show or validate configuration")
    config_commands = config.add_subparsers(
        dest="config_command", required=True, metavar="ACTION", parser_class=_Parser
    )
    config_show = config_commands.add_parser(
        "show", help="print the effective configuration as TOML"
    )
    config_check = config_commands.add_parser("check", help="validate a configuration file")
    config_check.add_argument("file")

    calibrate = commands.add_parser("calibrate", help="calibrate a sensor")
    calibrate_commands = calibrate.add_subparsers(
        dest="part", required=True, metavar="PART", parser_class=_Parser
    )
    compass = calibrate_commands.add_parser(
        "compass", help="spin in place, fit hard/soft iron, store it"
    )
    compass.add_argument(
        "--turns",
        type=_number(0.5, 10.0),
        default=None,
        help="full turns to make, 0.5..10 (default: robot/calibrate.py's TURNS, a little over two)",
    )
    compass.add_argument(
        "--speed",
        type=_number(0.05, 1.0),
        default=0.4,
        help="motor PWM fraction while turning, 0.05..1 (default 0.4)",
    )
    for sub in (check, run, sim, mapper, replay, export, config_show, config_check, compass):
        _global_options(sub, top=False)
    return parser


_OUT_HELP = "output directory (default: a new ./robotd-out/<command>-<time>/)"


def _out_dir(args: argparse.Namespace) -> Path:
    """--out, or a new timestamped directory under ./robotd-out/ (never into . itself)."""
    from services.export import default_out_dir

    return Path(args.out) if args.out else default_out_dir(args.command)


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from robot.logs import setup_logging

    setup_logging(args.log_level, args.log_format)
    from robot.daemon import StartError

    try:
        return _dispatch(args)
    except ConfigError as exc:
        print(f"robotd: config error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except StartError as exc:  # worth a restart later (the port may free), unlike a config
        print(f"robotd: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        return 130


def _load(args: argparse.Namespace) -> Config:
    overrides = {}
    if getattr(args, "fault", None):
        overrides["emulation"] = {"faults": list(args.fault)}
    config = load_config(args.config, overrides=overrides)
    if args.command == "check":
        idle = [f for f in config.emulation.faults if f in RUN_ONLY_FAULTS]
        if idle:
            raise ConfigError(
                args.config or "<built-in default>",
                "emulation.faults",
                f"{', '.join(idle)} act only in run and sim (check makes no such calls)",
            )
    if config.emulation.faults and not config.emulated:
        raise ConfigError(
            args.config or "<built-in default>",
            "emulation.faults",
            'faults apply only with robot.hardware = "emulated"',
        )
    return config


def _dispatch(args: argparse.Namespace) -> int:
    if args.command == "map":
        import json

        from robot.maplog import map_log, progress_stream
        from services.mapping.logs import LogFormatError

        try:
            summary = map_log(
                Path(args.log),
                _out_dir(args),
                odometry=not args.no_odometry,
                loops=not args.no_loops,
                resolution_m=args.resolution,
                progress=progress_stream(),
            )
        except (LogFormatError, OSError, EOFError, ValueError) as exc:
            # OSError: unreadable or not gzip; EOFError: a .gz cut short.
            print(f"robotd: map: {exc}", file=sys.stderr)
            return EXIT_CONFIG
        print(json.dumps(summary))
        return EXIT_OK
    if args.command in ("replay", "export"):
        return _replay(args)
    if args.command == "base":
        from robot.base import serve

        listen = tuple(args.listen or ["tcp/127.0.0.1:7447"])
        record = Path(args.record) if args.record else None
        users = Path(args.users) if args.users else None
        starts = dict(args.start or [])
        return serve(args.site, listen=listen, port=args.port, record=record, users_file=users,
                     starts=starts)  # fmt: skip
    if args.command == "recover":
        return _recover(args)
    if args.command == "config":
        if args.config_command == "show":
            print(to_toml(_load(args)), end="")
            return EXIT_OK
        load_config(args.file)
        print(f"{args.file}: OK")
        return EXIT_OK
    config = _load(args)
    if args.command == "sim" and args.fleet:
        import json

        from robot.fleet_sim import run_fleet

        out = Path(args.out) if args.out else None
        fleet = run_fleet(config, args.fleet, out_dir=out, seed=args.seed, short=args.short)
        print(json.dumps(fleet))
        return EXIT_OK
    if args.command == "sim":
        from robot.simulate import run_sim

        summary = run_sim(
            config,
            args.scenario,
            out_dir=Path(args.out) if args.out else None,
            realtime=args.realtime,
            seed=args.seed,
            short=args.short,
            stream=not args.no_stream,
        )
        print(_summary_text(summary))
        return EXIT_OK
    if (
        args.command == "run"
        and config.robot.hardware == "pi"
        and os.geteuid() == 0
        and not config.robot.allow_root
    ):
        print(
            "robotd: refusing to run as root on the robot: run it as the robotd user "
            "(groups i2c gpio dialout video), or set [robot] allow_root = true",
            file=sys.stderr,
        )
        return EXIT_CONFIG
    from robot.hardware import build_robot

    emulator = None
    if config.emulated:  # the composition root builds the emulated robot and hands it down
        from robot.sim.robot import emulated_robot

        emulator = emulated_robot(config)
    robot = build_robot(config, emulator=emulator)
    try:
        if args.command == "check":
            from robot.check import check_failed, render, run_checks

            rows = run_checks(robot)
            print(render(rows))
            return EXIT_FAILED if check_failed(rows) else EXIT_OK
        if args.command == "run":
            return _run_daemon(config, robot, args)
        if args.command == "calibrate":
            from robot.calibrate import TURNS, CalibrationError, calibrate_compass

            try:
                calibration, path, samples = calibrate_compass(
                    robot, turns=TURNS if args.turns is None else args.turns, speed=args.speed
                )
            except CalibrationError as exc:
                print(f"robotd: compass calibration failed: {exc}", file=sys.stderr)
                return EXIT_FAILED
            print(
                f"compass calibrated from {samples} readings: offset x {calibration.offset_x_ut:+.2f} µT, "
                f"y {calibration.offset_y_ut:+.2f} µT; scale x {calibration.scale_x:.4f}, y {calibration.scale_y:.4f}\n"
                f"saved to {path}"
            )
            return EXIT_OK
    finally:
        robot.close()
    raise AssertionError(f"unhandled command {args.command}")  # pragma: no cover


def _recover(args: argparse.Namespace) -> int:
    from services.recording import NotARecording, recover

    source = Path(args.recording)
    target = Path(args.out) if args.out else source
    try:
        done = recover(source, target)
    except (NotARecording, OSError) as exc:
        print(f"robotd: recover: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    state = f"torn, read up to: {done.error}" if done.truncated else "whole"
    print(f"{target}: {done.messages} messages, indexed ({source.name} was {state})")
    return EXIT_OK


def _replay(args: argparse.Namespace) -> int:
    import json

    from robot.replay import ReplayError, export, replay

    try:
        if args.command == "replay":
            summary = replay(Path(args.recording), _out_dir(args))
        else:
            summary = export(Path(args.source), _out_dir(args))
    except (ReplayError, OSError) as exc:
        print(f"robotd: {args.command}: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    print(json.dumps(summary))
    return EXIT_OK


def _run_daemon(config: Config, robot: Any, args: argparse.Namespace) -> int:
    import asyncio

    from robot.daemon import Daemon
    from robot.hardware import state_directory

    out = (
        Path(args.out)
        if args.out
        else state_directory(config) / f"session-{dt.datetime.now().strftime('%Y%m%d-%H%M%S')}"
    )
    daemon = Daemon(config, robot, out)
    background = []
    if sys.stderr.isatty():  # under systemd STATUS= says the same; by hand, a line
        from robot.progress import Progress

        progress = Progress(daemon, len(config.sweep.stations))
        background.append(("progress", progress.run()))
    result = asyncio.run(daemon.run(once=args.once, background=background))
    if background:
        progress.show(final=True)
    if result.output_error:
        print(f"robotd: outputs not written: {result.output_error}", file=sys.stderr)
        return EXIT_FAILED
    print(f"{result.points_ok} points, {result.steps_failed} failed steps, outputs in {out}")
    return EXIT_OK


def _summary_text(summary: dict[str, Any]) -> str:
    rms = summary["cloud_rms_to_true_surfaces_m"]["under_5_m"]
    lines = [
        f"scenario {summary['scenario']}: {summary['points']} points, {summary['steps_failed']} failed steps, "
        f"{len(summary['pauses'])} motion pause(s), {summary['sim_time_s']:.0f} s simulated in {summary['wall_time_s']:.1f} s",
        f"cloud RMS to true surfaces (ranges < 5 m): {rms * 100:.2f} cm"
        if rms is not None
        else "cloud: no points under 5 m",
    ]
    for s in summary["stations"]:
        lines.append(
            f"station {s['station']}: pose error {s['position_error_m'] * 100:.1f} cm, {s['yaw_error_deg']:.2f}°"
        )
    lines.append(
        f"points taken while the person moved in view: {summary['points_taken_while_person_moved_in_view']}"
    )
    lines.append(f"event loop: longest stall {summary['worst_loop_lag_ms']:.0f} ms")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
