"""``robotd check``: probe every configured part and print a table of OK/FAIL with hints.

Each probe does what the daemon will do with the part (address answers, identification,
health bits, a reading, NMEA within a few seconds, a frame), so a row that is OK here
works in the daemon. A failing row carries a hint keyed by what failed, for example errno
121 at the LIDAR's address: wiring, pull-ups, the 5 V supply and the 680 µF capacitor.
"""

from __future__ import annotations

import errno
import time
from collections.abc import Callable
from dataclasses import dataclass

from drivers.errors import BusError, SensorNotFound, SensorTimeout
from drivers.lidar_lite import STATUS_HEALTHY, STATUS_PROCESS_ERROR
from robot.hardware import Robot

HINT_I2C_WIRING = (
    "check SDA (GPIO2, pin 3) and SCL (GPIO3, pin 5), the pull-ups, and that I2C is enabled "
    "(raspi-config: Interface Options, I2C); `i2cdetect -y {bus}` should list {address}"
)
HINT_LIDAR_POWER = (
    "errno 121 at {address}: check the wiring (blue SDA pin 3, green SCL pin 5), the pull-ups, "
    "a solid 5 V supply (up to 500 mA at power-up) and the 680 µF capacitor across 5 V and GND"
)


@dataclass(frozen=True)
class Row:
    part: str
    ok: bool
    detail: str
    hint: str = ""


def run_checks(robot: Robot) -> list[Row]:
    """Every row, in wiring order."""
    config = robot.config
    rows: list[Row] = []
    kind = "emulated" if config.emulated else f"/dev/i2c-{config.i2c.bus}"
    if robot.i2c is None:
        exc = robot.problems.get("i2c")
        rows.append(
            Row(f"i2c bus {config.i2c.bus}", False, _text(exc), _i2c_hint(exc, config.i2c.bus))
        )
    else:
        rows.append(Row(f"i2c bus {config.i2c.bus}", True, kind))
    rows.append(_guard("lidar", lambda: _check_lidar(robot)))
    rows.append(_guard("compass", lambda: _check_compass(robot)))
    for name in ("pan", "tilt"):
        rows.append(_guard(f"{name} servo", lambda n=name: _check_servo(robot, n)))  # type: ignore[misc]
    rows.append(_guard("motors", lambda: _check_motors(robot)))
    for side in ("left", "right"):
        rows.append(_guard(f"{side} encoder", lambda s=side: _check_encoder(robot, s)))  # type: ignore[misc]
    for side in ("front", "left", "right"):
        rows.append(_guard(f"{side} ultrasonic", lambda s=side: _check_ultrasonic(robot, s)))  # type: ignore[misc]
    if config.gps.enabled:
        rows.append(_guard("gps", lambda: _check_gps(robot)))
    if config.urg.enabled:
        rows.append(_guard("urg-04lx", lambda: _check_urg(robot)))
    if config.camera.enabled:
        rows.append(_guard("camera", lambda: _check_camera(robot)))
    return rows


def render(rows: list[Row]) -> str:
    width = max(len(r.part) for r in rows)
    lines = [f"{'PART':<{width}}  STATUS  DETAIL"]
    for r in rows:
        lines.append(f"{r.part:<{width}}  {'OK' if r.ok else 'FAIL':<6}  {r.detail}")
        if r.hint:
            lines.append(f"{'':<{width}}          hint: {r.hint}")
    failed = sum(not r.ok for r in rows)
    lines.append(f"{len(rows) - failed} OK, {failed} FAIL")
    return "\n".join(lines)


def _guard(part: str, probe: Callable[[], Row]) -> Row:
    try:
        return probe()
    except Exception as exc:  # a probe must report, never crash the table
        return Row(
            part, False, _text(exc), "unexpected error; run with --log-level debug and report it"
        )


def _text(exc: BaseException | None) -> str:
    if exc is None:
        return "not built"
    return f"{type(exc).__name__}: {exc}"


def _i2c_hint(exc: BaseException | None, bus: int) -> str:
    if isinstance(exc, FileNotFoundError):
        return f"no /dev/i2c-{bus}: enable I2C (raspi-config: Interface Options, I2C) and reboot"
    if isinstance(exc, PermissionError):
        return "permission denied: add the user to group i2c (`sudo adduser $USER i2c`)"
    return "the I2C bus could not be opened"


def _problem_row(robot: Robot, part: str, key: str, hint: str) -> Row:
    return Row(part, False, _text(robot.problems.get(key)), hint)


def _check_lidar(robot: Robot) -> Row:
    lidar = robot.lidar
    address = f"{robot.config.lidar.address:#04x}"
    part = f"lidar {address}"
    if lidar is None:
        return _problem_row(
            robot,
            part,
            "lidar",
            HINT_I2C_WIRING.format(bus=robot.config.i2c.bus, address=address[2:]),
        )
    try:
        unit = lidar.unit_id()
        status = lidar.read_status()
    except SensorNotFound as exc:
        return Row(part, False, str(exc), HINT_LIDAR_POWER.format(address=address))
    except BusError as exc:
        hint = (
            HINT_LIDAR_POWER.format(address=address)
            if exc.errno == errno.EREMOTEIO
            else (
                "bus errors: shorten the wires, lower the bus speed (dtparam=i2c_arm_baudrate=100000), "
                "check the supply"
            )
        )
        return Row(part, False, str(exc), hint)
    if status & STATUS_PROCESS_ERROR or not status & STATUS_HEALTHY:
        return Row(
            part,
            False,
            f"unit {unit:#06x} reports STATUS {status:#04x} (health bit clear or process error)",
            "the sensor's self-check failed: check the 5 V supply (4.5-5.5 V) and power-cycle it",
        )
    try:
        lidar.configure()
        readings = [lidar.measure() for _ in range(3)]
    except SensorTimeout as exc:
        return Row(
            part,
            False,
            str(exc),
            "busy bit never clears: power-cycle the LIDAR and check its 5 V supply under load",
        )
    good = [r for r in readings if r.distance_m is not None]
    if not good:
        reasons = ", ".join(sorted({r.reason for r in readings}))
        return Row(
            part,
            False,
            f"unit {unit:#06x}: no valid reading ({reasons})",
            "point it at a surface within 40 m; clean the lens",
        )
    r = good[-1]
    return Row(
        part,
        True,
        f"unit {unit:#06x}, {r.distance_m:.2f} m, signal {r.signal_strength}, STATUS {r.status:#04x}",
    )


def _check_compass(robot: Robot) -> Row:
    compass = robot.compass
    if compass is None:
        exc = robot.problems.get("compass")
        hint = (
            "check SDA/SCL/3.3 V wiring; boards sold as HMC5883L usually carry a QMC5883L at 0x0d; "
            f"`i2cdetect -y {robot.config.i2c.bus}` shows which"
        )
        return Row("compass", False, _text(exc), hint)
    field = compass.read_field()
    part = f"compass {compass.chip} {compass.address:#04x}"
    if field.overflow:
        return Row(
            part,
            False,
            "axis overflow: the field is beyond the chip's range",
            "move the board away from motors, magnets and speakers",
        )
    heading = compass.heading(field)
    calibrated = (
        "calibrated"
        if compass.calibration.offset_x_ut or compass.calibration.scale_x != 1.0
        else ("not calibrated: run `robotd calibrate compass`")
    )
    return Row(
        part,
        True,
        f"heading {heading:.1f}°, |B| {_norm(field.x_ut, field.y_ut, field.z_ut):.1f} µT, {calibrated}",
    )


def _norm(*values: float) -> float:
    return float(sum(v * v for v in values) ** 0.5)


def _check_servo(robot: Robot, name: str) -> Row:
    servo = getattr(robot, name)
    if servo is None:
        key = "servos" if robot.config.servos.backend == "pca9685" else name
        hint = (
            "no PCA9685 answers: check its wiring and address (default 0x40)"
            if key == "servos"
            else "the pin could not drive PWM: check the pin number and the GPIO library (lgpio)"
        )
        return _problem_row(robot, f"{name} servo", key, hint)
    lo, hi = servo.limits.min_angle_deg, servo.limits.max_angle_deg
    centre = (lo + hi) / 2
    servo.move_to(centre)
    pulse = servo.limits.pulse_us(centre)
    servo.release()
    backend = robot.config.servos.backend
    where = (
        f"GPIO{getattr(robot.config, name).pin}"
        if backend == "gpio"
        else f"PCA9685 ch {getattr(robot.config, name).channel}"
    )
    return Row(
        f"{name} servo",
        True,
        f"{where}, centred at {centre:g}° ({pulse:.0f} µs), limits {lo:g}..{hi:g}°",
    )


def _check_motors(robot: Robot) -> Row:
    if robot.drive is None:
        return _problem_row(robot, "motors", "motors", "check the motor pins in [motors]")
    robot.drive.stop()
    m = robot.config.motors
    return Row(
        "motors",
        True,
        f"left GPIO{m.left_forward}/{m.left_backward}, right GPIO{m.right_forward}/{m.right_backward}, stopped",
    )


def _check_encoder(robot: Robot, side: str) -> Row:
    encoder = getattr(robot, f"{side}_encoder")
    if encoder is None:
        return _problem_row(
            robot, f"{side} encoder", f"{side} encoder", "check the encoder pins in [encoders]"
        )
    return Row(f"{side} encoder", True, f"{encoder.ticks} ticks")


def _check_ultrasonic(robot: Robot, side: str) -> Row:
    sensor = robot.ultrasonics.get(side)
    if sensor is None:
        return _problem_row(
            robot, f"{side} ultrasonic", f"{side} ultrasonic", "check the pins in [ultrasonic]"
        )
    readings = [sensor.read() for _ in range(3)]
    good = [r for r in readings if r.distance_m is not None]
    if not good:
        reason = readings[-1].reason
        if reason == "echo stuck high":
            hint = (
                "ECHO is stuck high: check the 330 Ω/470 Ω divider; the pin may be damaged by 5 V"
            )
        else:
            hint = (
                f"{reason}: check 5 V power, TRIG/ECHO wiring and the echo divider; "
                "nothing within range also reads like this"
            )
        return Row(f"{side} ultrasonic", False, f"no reading ({reason})", hint)
    return Row(f"{side} ultrasonic", True, f"{good[-1].distance_m:.2f} m")


def _check_urg(robot: Robot) -> Row:
    urg = robot.urg
    port = robot.config.urg.port if not robot.config.emulated else "emulated pty"
    if urg is None:
        return Row(
            "urg-04lx",
            False,
            _text(robot.problems.get("urg")),
            f"nothing answers SCIP 2.0 on {robot.config.urg.port}: USB cable, 5 V 500 mA, "
            "the user in group dialout",
        )
    scan = urg.scan()
    valid = len(scan.values_mm) - scan.error_codes
    return Row(
        "urg-04lx",
        True,
        f"{port}: {len(scan.values_mm)} beams, {valid} returns, "
        f"nearest {min((v for v in scan.values_mm if v >= 20), default=0) / 1000:.2f} m",
    )


def _check_gps(robot: Robot) -> Row:
    gps = robot.gps
    port = robot.config.gps.port if not robot.config.emulated else "emulated pty"
    if gps is None:
        exc = robot.problems.get("gps")
        return Row(
            "gps",
            False,
            _text(exc),
            f"cannot open {robot.config.gps.port}: enable the serial port (raspi-config) and add the user to group dialout",
        )
    deadline = time.monotonic() + robot.config.gps.check_timeout_s
    fixes = 0
    counters = gps.decoder.counters
    # Until a fix, or the receiver's own word that it has none (a position sentence saying
    # "no fix": it talks, which is all a check needs indoors), or the time is up.
    while not fixes and not counters["no_fix"] and time.monotonic() < deadline:
        fixes += len(gps.poll())
    if not gps.last_sentence_ns:
        if counters["garbage_bytes"] or counters["non_ascii"]:
            return Row(
                "gps",
                False,
                f"{port}: bytes but no NMEA sentence",
                "wrong baud rate? try 9600, then 38400 in [gps] baud",
            )
        return Row(
            "gps",
            False,
            f"{port}: nothing within {robot.config.gps.check_timeout_s:g} s",
            "check module TX to the Pi's RXD (GPIO15, pin 10), that the serial login console is off and the port on (raspi-config)",
        )
    state = f"{fixes} fix(es)" if fixes else "no fix yet (normal for a cold start or indoors)"
    return Row("gps", True, f"{port}: {counters['sentences']} sentences, {state}")


def _check_camera(robot: Robot) -> Row:
    camera = robot.camera
    if camera is None:
        return _problem_row(robot, "camera", "camera", "check [camera] device")
    for _ in range(5):
        frame = camera.read()
        if frame is not None:
            h, w = frame.image.shape[:2]
            return Row("camera", True, f"{w}x{h} frame")
        time.sleep(0.05)
    return Row(
        "camera",
        False,
        f"no frame from {robot.config.camera.device}",
        "a CSI camera needs picamera2 (`sudo apt install python3-picamera2`); a USB camera: check /dev/video*, group video",
    )


def check_failed(rows: list[Row]) -> bool:
    return any(not r.ok for r in rows)
