"""The ``robotd`` command line.

Exit status: 0 success; 1 a check or task failed; 2 bad configuration or usage (the
daemon's unit lists 2 in ``RestartPreventExitStatus=`` so systemd does not restart-loop
on a typo). Expected failures print one line on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from robot.config import FAULTS, Config, ConfigError, load_config, to_toml

EXIT_OK, EXIT_FAILED, EXIT_CONFIG = 0, 1, 2
log = logging.getLogger("robotd")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="robotd",
        description="Daemon of a Raspberry Pi mapping robot. Without --config it runs the emulated robot.",
    )
    parser.add_argument(
        "--config", metavar="FILE", help="TOML configuration (default: built-in, emulated robot)"
    )
    parser.add_argument(
        "--log-level", default="info", choices=["debug", "info", "warning", "error"]
    )
    parser.add_argument(
        "--log-format",
        default="auto",
        choices=["auto", "plain", "journal", "json"],
        help="auto: journal priorities under systemd, plain otherwise",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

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

    config = commands.add_parser("config", help="show or validate configuration")
    config_commands = config.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    config_commands.add_parser("show", help="print the effective configuration as TOML")
    config_check = config_commands.add_parser("check", help="validate a configuration file")
    config_check.add_argument("file")

    calibrate = commands.add_parser("calibrate", help="calibrate a sensor")
    calibrate_commands = calibrate.add_subparsers(dest="part", required=True, metavar="PART")
    compass = calibrate_commands.add_parser(
        "compass", help="spin in place, fit hard/soft iron, store it"
    )
    compass.add_argument(
        "--turns", type=float, default=1.25, help="full turns to make (default 1.25)"
    )
    compass.add_argument(
        "--speed", type=float, default=0.4, help="motor PWM fraction while turning (default 0.4)"
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from robot.logs import setup_logging

    setup_logging(args.log_level, args.log_format)
    try:
        return _dispatch(args)
    except ConfigError as exc:
        print(f"robotd: config error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except KeyboardInterrupt:
        return 130


def _load(args: argparse.Namespace) -> Config:
    overrides = {}
    if getattr(args, "fault", None):
        overrides["emulation"] = {"faults": list(args.fault)}
    config = load_config(args.config, overrides=overrides)
    if config.emulation.faults and not config.emulated:
        raise ConfigError(
            args.config or "<built-in default>",
            "emulation.faults",
            'faults apply only with robot.hardware = "emulated"',
        )
    return config


def _dispatch(args: argparse.Namespace) -> int:
    if args.command == "config":
        if args.config_command == "show":
            print(to_toml(_load(args)), end="")
            return EXIT_OK
        load_config(args.file)
        print(f"{args.file}: OK")
        return EXIT_OK
    config = _load(args)
    from robot.hardware import build_robot

    robot = build_robot(config)
    try:
        if args.command == "check":
            from robot.check import check_failed, render, run_checks

            rows = run_checks(robot)
            print(render(rows))
            return EXIT_FAILED if check_failed(rows) else EXIT_OK
        if args.command == "calibrate":
            from robot.calibrate import CalibrationError, calibrate_compass

            try:
                calibration, path, samples = calibrate_compass(
                    robot, turns=args.turns, speed=args.speed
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


if __name__ == "__main__":
    sys.exit(main())
