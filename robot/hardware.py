"""Build the robot's drivers from the configuration: on real buses, or on the emulated robot.

This is the only place that opens ``/dev/i2c-N``, the serial port, GPIO and the camera.
Each part is built independently: a part that cannot be built is recorded in
``Robot.problems`` with the exception, so ``robotd check`` can report every part, and the
daemon can run degraded, instead of the first missing device stopping everything.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Protocol

from drivers.bus import I2CBus
from drivers.camera import Camera, FrameSource, open_capture
from drivers.compass import Compass, CompassCalibration, probe_compass
from drivers.encoder import WheelEncoder
from drivers.gps import GpsReceiver
from drivers.lidar_lite import LidarLiteV3
from drivers.motors import DriveBase
from drivers.pca9685 import PCA9685
from drivers.servo import PanTiltServo, ServoLimits, ServoMotion
from drivers.timing import SYSTEM, Timing
from drivers.ultrasonic import Ultrasonic
from robot.config import Config, ServoAxisSection

log = logging.getLogger("robotd.hardware")


def state_directory(config: Config) -> Path:
    """Where calibration and recordings live (see ``[robot] state_dir``).

    Unless ``state_dir`` names one, the emulated robot keeps its own ``emulated/``
    subdirectory: its compass calibration (the emulator's offsets) must never be the one a
    real robot's ``run`` later loads from the same place.
    """
    if config.robot.state_dir:
        return Path(config.robot.state_dir).expanduser()
    if os.environ.get("STATE_DIRECTORY"):
        base = Path(os.environ["STATE_DIRECTORY"].split(":")[0])
    else:
        home = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
        base = Path(home) / "robotd"
    return base / "emulated" if config.emulated else base


def calibration_path(config: Config) -> Path:
    path = Path(config.compass.calibration_file).expanduser()
    return path if path.is_absolute() else state_directory(config) / path


class Emulator(Protocol):
    """What the emulated robot hands the hardware layer in place of real buses: an SMBus
    with the emulated chips on it, a gpiozero pin factory, the names of the ptys its GPS and
    URG emulators write to, a frame source, and the opener of the recording's files (None:
    the real file system; the disk-full fault gives one that fills up). :class:`robot.sim.robot.SimRobot` is one;
    the layer above (the CLI, the simulation runner) builds it and passes it in, so this
    layer never imports the simulator."""

    bus: Any
    pin_factory: Any
    gps_port: str
    urg_port: str
    file_opener: Callable[[Path], Any] | None

    def open_camera(self) -> FrameSource: ...

    def close(self) -> None: ...


@dataclass
class Robot:
    """Every driver that could be built, and why the others could not."""

    config: Config
    timing: Timing = SYSTEM
    i2c: I2CBus | None = None
    i2c_lock: threading.RLock = field(default_factory=threading.RLock)
    lidar: LidarLiteV3 | None = None
    compass: Compass | None = None
    pan: PanTiltServo | None = None
    tilt: PanTiltServo | None = None
    drive: DriveBase | None = None
    left_encoder: WheelEncoder | None = None
    right_encoder: WheelEncoder | None = None
    ultrasonics: dict[str, Ultrasonic] = field(default_factory=dict)
    gps: GpsReceiver | None = None
    urg: Any = None  # drivers.urg.Urg04lx when [urg] is enabled
    camera: Camera | None = None
    problems: dict[str, BaseException] = field(default_factory=dict)
    emulator: Emulator | None = None
    #: Opens the recording's files (None: the built-in ``open``); the emulator's may fail.
    file_opener: Callable[[Path], Any] | None = None
    _closers: list[Callable[[], None]] = field(default_factory=list)

    def close(self) -> None:
        """Stop the drive first, release the servos, then close everything else."""
        for closer in reversed(self._closers):
            try:
                closer()
            except Exception as exc:  # closing must go on whatever one part does
                log.warning(
                    "close failed part=%s error=%r", getattr(closer, "__qualname__", "?"), exc
                )
        self._closers.clear()


def build_robot(
    config: Config,
    *,
    emulator: Emulator | None = None,
    timing: Timing = SYSTEM,
    inline: bool = False,
) -> Robot:
    """Open every configured part. Never raises for a missing or broken part.

    With ``hardware = "emulated"`` the parts are ``emulator``'s (required then: the layer
    above builds it, see :func:`robot.sim.robot.emulated_robot`). ``inline``: the simulator
    calls drivers on the event loop, so the GPS port is opened non-blocking and the URG's
    reply is waited for on the system clock (see :func:`_open_urg`).
    """
    robot = Robot(config, timing=timing)
    pin_factory: Any = None
    gps_port = config.gps.port
    urg_port = config.urg.port
    camera_opener: Callable[[], FrameSource]
    if config.emulated:
        if emulator is None:
            raise ValueError('robot.hardware = "emulated" needs an emulator to build on')
        robot.emulator = emulator
        robot._closers.append(emulator.close)
        robot.i2c = emulator.bus
        pin_factory = emulator.pin_factory
        gps_port = emulator.gps_port
        urg_port = emulator.urg_port
        camera_opener = emulator.open_camera
        robot.file_opener = emulator.file_opener
    else:
        _attempt(robot, "i2c", lambda: _open_i2c(robot, config))
        pin_factory = _attempt(robot, "gpio", _default_pin_factory)
        camera = config.camera
        device: int | str = int(camera.device) if camera.device.isdigit() else camera.device
        camera_opener = lambda: open_capture(device, camera.width, camera.height, camera.backend)  # noqa: E731
    _build_i2c_parts(robot, config)
    if pin_factory is not None or config.emulated:
        _build_gpio_parts(robot, config, pin_factory)
    if config.gps.enabled:
        _attempt(
            robot,
            "gps",
            lambda: _open_gps(robot, gps_port, 0.0 if inline else config.gps.read_timeout_s),
        )
    if config.urg.enabled:
        _attempt(robot, "urg", lambda: _open_urg(robot, urg_port, SYSTEM if inline else timing))
    if config.camera.enabled:
        cam = Camera(
            camera_opener, shape=(config.camera.height, config.camera.width), timing=timing
        )
        robot.camera = cam
        robot._closers.append(cam.close)
    return robot


def _attempt(robot: Robot, part: str, build: Callable[[], Any]) -> Any:
    try:
        return build()
    except Exception as exc:  # recorded per part; check and the daemon report it
        robot.problems[part] = exc
        log.warning("part unavailable part=%s error=%s", part, _describe(exc))
        return None


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def _open_i2c(robot: Robot, config: Config) -> None:
    from smbus2 import SMBus

    bus = SMBus(config.i2c.bus)
    robot.i2c = bus
    robot._closers.append(bus.close)


def _default_pin_factory() -> Any:
    from gpiozero import Device

    # Picks lgpio, rpigpio, pigpio or native, or raises BadPinFactory off a Pi.
    factory = Device._default_pin_factory()
    Device.pin_factory = factory
    return factory


def _build_i2c_parts(robot: Robot, config: Config) -> None:
    bus = robot.i2c
    if bus is None:
        for part in ("lidar", "compass"):
            robot.problems[part] = robot.problems.get("i2c", RuntimeError("no I2C bus"))
        return
    lidar = LidarLiteV3(
        bus,
        config.lidar.address,
        preset=config.lidar.preset,
        busy_timeout_s=config.lidar.busy_timeout_s,
        retries=config.lidar.retries,
        bias_every=config.lidar.bias_every,
        lock=robot.i2c_lock,
        timing=robot.timing,
    )
    robot.lidar = lidar

    def compass() -> Compass:
        calibration = None
        path = calibration_path(config)
        if path.exists():
            calibration = CompassCalibration.load(path)
        return probe_compass(
            bus,
            chip=config.compass.chip,
            declination_deg=config.compass.declination_deg,
            calibration=calibration,
            lock=robot.i2c_lock,
            timing=robot.timing,
        )

    robot.compass = _attempt(robot, "compass", compass)
    if config.servos.backend == "pca9685":
        controller = _attempt(
            robot,
            "servos",
            lambda: PCA9685(
                bus, config.servos.pca9685_address, lock=robot.i2c_lock, timing=robot.timing
            ),
        )
        if controller is not None:
            robot.pan = PanTiltServo.on_pca9685(
                "pan", controller, config.pan.channel, *_servo(config.pan), timing=robot.timing
            )
            robot.tilt = PanTiltServo.on_pca9685(
                "tilt", controller, config.tilt.channel, *_servo(config.tilt), timing=robot.timing
            )
            robot._closers.append(robot.pan.close)
            robot._closers.append(robot.tilt.close)


def _servo(axis: ServoAxisSection) -> tuple[ServoLimits, ServoMotion]:
    return (
        ServoLimits(axis.min_angle_deg, axis.max_angle_deg, axis.min_pulse_us, axis.max_pulse_us),
        ServoMotion(axis.speed_deg_per_s, axis.settle_s),
    )


def _build_gpio_parts(robot: Robot, config: Config, pin_factory: Any) -> None:
    if config.servos.backend == "gpio":
        for name in ("pan", "tilt"):
            axis: ServoAxisSection = getattr(config, name)
            assert axis.pin is not None  # config validation guarantees it for gpio
            build = partial(
                PanTiltServo.on_gpio,
                name,
                axis.pin,
                *_servo(axis),
                pin_factory=pin_factory,
                timing=robot.timing,
            )
            servo = _attempt(robot, name, build)
            if servo is not None:
                setattr(robot, name, servo)
                robot._closers.append(servo.close)
    m = config.motors
    if (
        m.left_forward is not None
        and m.left_backward is not None
        and m.right_forward is not None
        and m.right_backward is not None
    ):
        build_drive = partial(
            DriveBase,
            m.left_forward,
            m.left_backward,
            m.right_forward,
            m.right_backward,
            left_enable=m.left_enable,
            right_enable=m.right_enable,
            pin_factory=pin_factory,
        )
        robot.drive = _attempt(robot, "motors", build_drive)
        if robot.drive is not None:
            robot._closers.append(robot.drive.close)
    e = config.encoders
    for side in ("left", "right"):
        a, b = getattr(e, f"{side}_a"), getattr(e, f"{side}_b")
        if a is None or b is None:
            continue
        invert = getattr(e, f"invert_{side}")
        encoder = _attempt(
            robot,
            f"{side} encoder",
            partial(WheelEncoder, a, b, invert=invert, pin_factory=pin_factory),
        )
        setattr(robot, f"{side}_encoder", encoder)
        if encoder is not None:
            robot._closers.append(encoder.close)
    us = config.ultrasonic
    for side in ("front", "left", "right"):
        trigger, echo = getattr(us, f"{side}_trigger"), getattr(us, f"{side}_echo")
        if trigger is None or echo is None:
            continue
        build_sensor = partial(
            Ultrasonic,
            side,
            trigger,
            echo,
            max_distance_m=us.max_distance_m,
            timeout_s=us.timeout_s,
            pin_factory=pin_factory,
            timing=robot.timing,
        )
        sensor = _attempt(robot, f"{side} ultrasonic", build_sensor)
        if sensor is not None:
            robot.ultrasonics[side] = sensor
            robot._closers.append(sensor.close)
    if robot.drive is not None:
        # Closers run in reverse: putting the drive's stop last here makes it run first.
        robot._closers.append(robot.drive.stop)


def _open_urg(robot: Robot, port: str, timing: Timing) -> None:
    """``timing``: the clock the driver waits for a reply on. In the simulator it is the
    system's: on the virtual clock every empty poll of the emulator's pty would advance
    simulated time by a millisecond, so a scan would land later, and the robot be elsewhere,
    the busier the machine (a fleet of five on two cores mapped worse than one alone)."""
    import serial

    from drivers.urg import Urg04lx

    config = robot.config.urg
    handle = serial.Serial(port, config.baud, timeout=0.01, exclusive=True)
    urg = Urg04lx(handle, timeout_s=config.read_timeout_s, timing=timing)
    try:
        urg.open()
    except BaseException:
        handle.close()
        raise
    robot.urg = urg
    robot._closers.append(urg.close)


def _open_gps(robot: Robot, port: str, timeout_s: float) -> None:
    import serial

    config = robot.config.gps
    handle = serial.Serial(port, config.baud, timeout=timeout_s, exclusive=True)
    robot.gps = GpsReceiver(handle)
    robot._closers.append(robot.gps.close)
