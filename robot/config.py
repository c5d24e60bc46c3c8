"""Configuration: one TOML file read with tomllib into frozen dataclasses.

No file is needed to start: the built-in default is the emulated robot (``[robot]
hardware = "emulated"``). On the Pi the file is ``/etc/robotd/robotd.toml``;
``systemd/robotd.toml`` is a complete, commented example.

Every section and key is declared here with its type and its allowed range (the rules
are in each field's metadata; :mod:`robot.settings` is the machinery that applies them). Unknown
sections and keys, wrong types, out-of-range values and a GPIO pin used twice are errors
that name the file, the key and what was expected (:class:`ConfigError`), so a typo in a
robot's config fails at start-up instead of silently running with a default.

Why one module: the schema, every section and the rules between them, in the order an
operator reads ``systemd/robotd.toml``; the machinery is in :mod:`robot.settings`.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from drivers.lidar_lite import PRESETS
from robot.settings import ConfigError as ConfigError
from robot.settings import build, choice, choices, pair, pairs, read_small_file
from robot.settings import number as _num
from robot.settings import pin as _pin
from robot.settings import to_toml as to_toml

#: Pins taken by buses robotd uses: I2C1 SDA/SCL, and the UART when the GPS is on serial0.
I2C1_PINS = {2: "i2c (SDA)", 3: "i2c (SCL)"}
UART_PINS = {14: "gps (UART TXD)", 15: "gps (UART RXD)"}
UART_PORTS = {"/dev/serial0", "/dev/ttyAMA0", "/dev/ttyS0"}

FAULTS = (
    "lidar.absent",
    "lidar.nack",
    "lidar.stuck_busy",
    "lidar.unhealthy",
    "i2c.wedged",
    "compass.absent",
    "compass.overflow",
    "servos.absent",
    "ultrasonic.front.unplugged",
    "ultrasonic.left.unplugged",
    "ultrasonic.right.unplugged",
    "gps.silent",
    "gps.garbage",
    "camera.dead",
    "recording.disk_full",
)


@dataclass(frozen=True)
class RobotSection:
    """What robotd runs on and where it keeps state."""

    #: "emulated": every part is a register-level emulator (no hardware needed);
    #: "pi": the real buses (/dev/i2c-N, GPIO, serial, camera).
    hardware: Literal["emulated", "pi"] = "emulated"
    #: Calibration and recordings. Empty: $STATE_DIRECTORY (systemd), else
    #: $XDG_STATE_HOME/robotd, else ~/.local/state/robotd.
    state_dir: str = ""
    #: The daemon on real hardware refuses to run as root unless this is true (it needs
    #: only the groups i2c, gpio, dialout and video).
    allow_root: bool = False


@dataclass(frozen=True)
class I2CSection:
    #: /dev/i2c-N; 1 on every Pi since the model B rev 2 (header pins 3 and 5).
    bus: int = _num(1, 0, 31)


@dataclass(frozen=True)
class LidarSection:
    """Garmin LIDAR-Lite v3 on I2C."""

    address: int = _num(0x62, 0x03, 0x77, hex=True)
    preset: str = choice("default", PRESETS)
    busy_timeout_s: float = _num(0.1, 0.005, 5.0, "s")
    retries: int = _num(3, 0, 20)
    bias_every: int = _num(100, 1, 10000)


@dataclass(frozen=True)
class CompassSection:
    """HMC5883L (0x1E) or QMC5883L (0x0D) on the same I2C bus."""

    chip: Literal["auto", "hmc5883l", "qmc5883l"] = "auto"
    #: Magnetic declination at the robot's site, degrees, east positive.
    declination_deg: float = _num(0.0, -180.0, 180.0, "°")
    #: Calibration file, relative to the state directory unless absolute.
    calibration_file: str = "compass-calibration.json"


@dataclass(frozen=True)
class ServosSection:
    #: "gpio": gpiozero AngularServo on two GPIO pins; "pca9685": channels of a PCA9685.
    backend: Literal["gpio", "pca9685"] = "gpio"
    pca9685_address: int = _num(0x40, 0x03, 0x77, hex=True)
    #: Stop the pulses while holding still, so software PWM jitter cannot twitch the head.
    release_when_idle: bool = True


@dataclass(frozen=True)
class ServoAxisSection:
    """One pan/tilt servo. The pulse widths are those at the two angle limits."""

    pin: int | None = _pin(None)
    channel: int = _num(0, 0, 15)
    min_angle_deg: float = _num(-90.0, -180.0, 180.0, "°")
    max_angle_deg: float = _num(90.0, -180.0, 180.0, "°")
    min_pulse_us: float = _num(500.0, 100.0, 3000.0, "µs")
    max_pulse_us: float = _num(2500.0, 100.0, 3000.0, "µs")
    speed_deg_per_s: float = _num(600.0, 1.0, 5000.0, "°/s")
    settle_s: float = _num(0.08, 0.0, 2.0, "s")


@dataclass(frozen=True)
class HeadSection:
    """Where the LIDAR sits on the pan/tilt head (see services.geometry), metres.

    The pan axis stands at (pan_axis_x_m, pan_axis_y_m, pan_axis_z_m) in the robot frame
    (x forward, y left, z up from the floor under the turning centre); the tilt axis is
    tilt_axis_forward_m ahead of and tilt_axis_up_m above it; the LIDAR's optical centre
    lidar_forward_m ahead of and lidar_up_m above the tilt axis.
    """

    pan_axis_x_m: float = _num(0.05, -1.0, 1.0, "m")
    pan_axis_y_m: float = _num(0.0, -1.0, 1.0, "m")
    pan_axis_z_m: float = _num(0.25, 0.0, 2.0, "m")
    tilt_axis_forward_m: float = _num(0.0, -0.5, 0.5, "m")
    tilt_axis_up_m: float = _num(0.04, -0.5, 0.5, "m")
    lidar_forward_m: float = _num(0.02, -0.5, 0.5, "m")
    lidar_up_m: float = _num(0.015, -0.5, 0.5, "m")


@dataclass(frozen=True)
class MotorsSection:
    """H-bridge inputs of the two drive sides (PWM on the direction pins)."""

    left_forward: int | None = _pin(17)
    left_backward: int | None = _pin(27)
    right_forward: int | None = _pin(22)
    right_backward: int | None = _pin(23)
    left_enable: int | None = _pin(None)
    right_enable: int | None = _pin(None)
    #: Highest PWM fraction robotd commands, 0..1.
    max_speed: float = _num(0.6, 0.0, 1.0)


@dataclass(frozen=True)
class EncodersSection:
    """Quadrature encoders, one per drive side."""

    left_a: int | None = _pin(5)
    left_b: int | None = _pin(6)
    right_a: int | None = _pin(19)
    right_b: int | None = _pin(26)
    #: Quadrature cycles per wheel revolution (gpiozero counts one step per cycle).
    ticks_per_rev: int = _num(20, 1, 100000)
    wheel_diameter_m: float = _num(0.065, 0.01, 1.0, "m")
    #: Distance between the left and right wheels' contact lines.
    track_width_m: float = _num(0.15, 0.02, 2.0, "m")
    invert_left: bool = False
    invert_right: bool = False

    @property
    def metres_per_tick(self) -> float:
        """Ground travelled per tick by a wheel of ``wheel_diameter_m``."""
        return math.pi * self.wheel_diameter_m / self.ticks_per_rev


@dataclass(frozen=True)
class UltrasonicSection:
    """Three HC-SR04: TRIG straight, ECHO through a 330 Ω / 470 Ω divider."""

    front_trigger: int | None = _pin(24)
    front_echo: int | None = _pin(25)
    left_trigger: int | None = _pin(20)
    left_echo: int | None = _pin(21)
    right_trigger: int | None = _pin(7)
    right_echo: int | None = _pin(8)
    max_distance_m: float = _num(4.0, 0.1, 4.5, "m")
    timeout_s: float = _num(0.06, 0.01, 1.0, "s")
    #: The drive stops when an obstacle is nearer than these.
    stop_front_m: float = _num(0.25, 0.02, 4.0, "m")
    stop_left_m: float = _num(0.12, 0.02, 4.0, "m")
    stop_right_m: float = _num(0.12, 0.02, 4.0, "m")


@dataclass(frozen=True)
class GpsSection:
    enabled: bool = True
    port: str = "/dev/serial0"
    baud: int = _num(9600, 1200, 921600)
    read_timeout_s: float = _num(0.2, 0.01, 5.0, "s")
    #: Seconds within which `robotd check` expects NMEA sentences.
    check_timeout_s: float = _num(3.0, 0.5, 60.0, "s")


@dataclass(frozen=True)
class UrgSection:
    """A Hokuyo URG-04LX 2D lidar (Toda's sensor), mapped live with every scan."""

    enabled: bool = False
    port: str = "/dev/ttyACM0"
    baud: int = _num(115200, 19200, 1_000_000, "baud")
    #: Where the lidar sits on the robot: metres ahead of and left of the wheel axis centre.
    x_m: float = _num(0.0, -1.0, 1.0, "m")
    y_m: float = _num(0.0, -1.0, 1.0, "m")
    #: Height of its scan plane above the floor (the simulator casts it there).
    height_m: float = _num(0.3, 0.05, 2.0, "m")
    #: Seconds between scans (the sensor turns at 10 scans/s).
    period_s: float = _num(0.1, 0.05, 10.0, "s")
    read_timeout_s: float = _num(0.5, 0.05, 5.0, "s")
    #: Map with the pose graph (loop closures, the map rebuilt when one moves the robot)
    #: when GTSAM is installed (the ``slam`` extra; 32-bit Pi OS has none): else, and when
    #: false, every scan is matched to one growing map.
    loop_closure: bool = True


@dataclass(frozen=True)
class CameraSection:
    enabled: bool = True
    #: V4L2 index ("0") or a device path (/dev/v4l/by-id/... survives re-plugging).
    device: str = "0"
    backend: Literal["auto", "opencv", "picamera2"] = "auto"
    width: int = _num(320, 32, 4096, "px")
    height: int = _num(240, 32, 4096, "px")


@dataclass(frozen=True)
class SweepSection:
    """The scan: pattern, samples per step, the range filter, and the stations.

    Steps are visited in serpentine order (pan back and forth while tilt steps), so the
    servos never fly back across the whole range. Defaults are Açıkel & Gökçen's: 1° steps and
    10 samples per step.
    """

    pan_from_deg: float = _num(-90.0, -180.0, 180.0, "°")
    pan_to_deg: float = _num(90.0, -180.0, 180.0, "°")
    pan_step_deg: float = _num(1.0, 0.1, 90.0, "°")
    tilt_from_deg: float = _num(-10.0, -90.0, 90.0, "°")
    tilt_to_deg: float = _num(40.0, -90.0, 90.0, "°")
    tilt_step_deg: float = _num(1.0, 0.1, 90.0, "°")
    samples: int = _num(10, 1, 1000)
    #: median, mean (Açıkel & Gökçen Eq. 3), ema (what Açıkel & Gökçen tabulate), kalman.
    filter: Literal["median", "mean", "ema", "kalman"] = "median"
    ema_alpha: float = _num(5.0 / 14.0, 0.01, 1.0)
    #: Stations to sweep from, [x, y] metres in the local frame (x east, y north from the
    #: start position). The robot drives between them, obstacle-aware.
    stations: tuple[tuple[float, float], ...] = pairs(((0.0, 0.0),), "station")
    #: Where the robot faces at each station: [x, y] of the scene's centre; None keeps the
    #: heading it arrives with.
    face: tuple[float, float] | None = pair(None)
    #: Spin and calibrate the compass at start when no calibration is stored.
    calibrate_compass: Literal["if-missing", "never"] = "if-missing"
    drive_speed: float = _num(0.5, 0.05, 1.0)
    turn_speed: float = _num(0.35, 0.05, 1.0)
    #: Optimise the station poses with a pose graph (odometry, the compass's heading, cloud
    #: matches between stations, loop closures on a return; GTSAM needed) and write the
    #: cloud and path from them. Off by default: a sweep's few hits match to 5-15 cm, and the
    #: simulated compass-aided odometry is better than that (docs/mapping.md).
    station_graph: bool = False


@dataclass(frozen=True)
class MotionSection:
    """The camera's motion gate (Açıkel & Gökçen §2.2.3)."""

    enabled: bool = True
    frames_per_s: float = _num(10.0, 0.5, 60.0, "Hz")
    pause_after_frames: int = _num(2, 1, 100)
    resume_after_s: float = _num(1.0, 0.0, 60.0, "s")
    threshold: int = _num(25, 1, 254)
    min_area_px: int = _num(150, 1, 1_000_000, "px")
    #: What the sweep does while the camera gives no frames.
    on_camera_failure: Literal["pause", "continue"] = "pause"


@dataclass(frozen=True)
class StreamSection:
    """The live Foxglove WebSocket stream."""

    enabled: bool = True
    host: str = "127.0.0.1"
    port: int = _num(8765, 0, 65535)
    #: Binding anything but loopback needs this, and logs a warning.
    allow_remote: bool = False
    camera_hz: float = _num(2.0, 0.1, 30.0, "Hz")
    #: Viewers connected at once; one more is refused with a log line.
    max_viewers: int = _num(8, 1, 256)
    #: Messages the SDK keeps for a viewer that falls behind; past this the oldest go.
    backlog_messages: int = _num(256, 16, 16384)
    #: The largest message a viewer may send (subscribe requests are well under 1 kB).
    max_inbound_kb: int = _num(64, 1, 16384, "kB")
    #: A viewer that takes no byte for this long is dropped (its place is free again).
    stalled_viewer_s: float = _num(30.0, 1.0, 3600.0, "s")


@dataclass(frozen=True)
class RecordingSection:
    """MCAP recording of every raw reading, in the state directory's recordings/."""

    enabled: bool = True
    #: The file is flushed and fsynced at least this often (what a power cut can lose).
    flush_s: float = _num(1.0, 0.05, 1.0, "s")
    max_file_mb: float = _num(256.0, 1.0, 1e6, "MB")
    max_file_minutes: float = _num(60.0, 1.0, 1440.0, "min")
    #: The oldest recordings are deleted while all of them together are larger than this.
    keep_mb: float = _num(4096.0, 1.0, 1e9, "MB")
    #: One camera frame (JPEG) is kept every this many seconds.
    camera_every_s: float = _num(1.0, 0.1, 3600.0, "s")


@dataclass(frozen=True)
class FleetSection:
    """The fleet link (services/fleet.py): the live stream also published on Eclipse Zenoh
    under robotd/<site>/<robot>/..., for a base station (``robotd base``). Needs the
    ``fleet`` extra and the stream on; the robot connects out, and listens on nothing."""

    enabled: bool = False
    site: str = "site"
    robot: str = "robot"
    #: Zenoh endpoints of the base station (tried again in the background until it is up).
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    #: Messages kept per topic for a base station that was away (about 60 s at 10 Hz).
    history_samples: int = _num(600, 1, 100_000)
    #: A file holding this robot's password for a base station with ``--users`` (the user
    #: is the robot's name); "" logs in with none.
    password_file: str = ""


@dataclass(frozen=True)
class EmulationSection:
    """Only for `hardware = "emulated"`: faults to inject, and the noise seed."""

    faults: tuple[str, ...] = choices((), FAULTS, "fault")
    seed: int = _num(0, 0, 2**31 - 1)


@dataclass(frozen=True)
class Config:
    robot: RobotSection = field(default_factory=RobotSection)
    i2c: I2CSection = field(default_factory=I2CSection)
    lidar: LidarSection = field(default_factory=LidarSection)
    compass: CompassSection = field(default_factory=CompassSection)
    servos: ServosSection = field(default_factory=ServosSection)
    pan: ServoAxisSection = field(default_factory=lambda: ServoAxisSection(pin=12, channel=0))
    tilt: ServoAxisSection = field(
        default_factory=lambda: ServoAxisSection(
            pin=13,
            channel=1,
            min_angle_deg=-45.0,
            max_angle_deg=45.0,
            min_pulse_us=1000.0,
            max_pulse_us=2000.0,
        )
    )
    head: HeadSection = field(default_factory=HeadSection)
    motors: MotorsSection = field(default_factory=MotorsSection)
    encoders: EncodersSection = field(default_factory=EncodersSection)
    ultrasonic: UltrasonicSection = field(default_factory=UltrasonicSection)
    gps: GpsSection = field(default_factory=GpsSection)
    urg: UrgSection = field(default_factory=UrgSection)
    camera: CameraSection = field(default_factory=CameraSection)
    sweep: SweepSection = field(default_factory=SweepSection)
    motion: MotionSection = field(default_factory=MotionSection)
    stream: StreamSection = field(default_factory=StreamSection)
    recording: RecordingSection = field(default_factory=RecordingSection)
    fleet: FleetSection = field(default_factory=FleetSection)
    emulation: EmulationSection = field(default_factory=EmulationSection)

    @property
    def emulated(self) -> bool:
        return self.robot.hardware == "emulated"


# ------------------------------------------------------------------------ loading


def load_config(
    path: str | Path | None = None, *, overrides: dict[str, Any] | None = None
) -> Config:
    """Read and validate a configuration file; None gives the built-in default.

    :param overrides: nested ``{section: {key: value}}`` applied on top (command-line flags).
    :raises ConfigError: naming the file, the key and what was expected.
    """
    name = str(path) if path is not None else "<built-in default>"
    data: dict[str, Any] = {}
    if path is not None:
        raw = read_small_file(Path(path), name)
        try:
            data = tomllib.loads(raw.decode("utf-8"))
        except UnicodeDecodeError:
            raise ConfigError(name, "", "not UTF-8 text") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(name, "", f"not valid TOML: {exc}") from None
        except ValueError as exc:  # an integer of more than 4,300 digits, for one
            raise ConfigError(name, "", f"not a usable TOML value: {exc}") from None
    for section, values in (overrides or {}).items():
        data.setdefault(section, {}).update(values)
    config: Config = build(Config, data, name)
    _check_consistency(config, name)
    return config


def validate(config: Config, file: str = "<derived configuration>") -> Config:
    """Check a configuration built in code (the simulator's) as a file would be checked."""
    _check_consistency(config, file)
    return config


def _check_consistency(config: Config, file: str) -> None:
    for name in ("pan", "tilt"):
        axis: ServoAxisSection = getattr(config, name)
        if axis.min_angle_deg >= axis.max_angle_deg:
            raise ConfigError(
                file,
                f"{name}.min_angle_deg",
                f"must be below {name}.max_angle_deg ({axis.max_angle_deg:g})",
            )
        if axis.min_pulse_us >= axis.max_pulse_us:
            raise ConfigError(
                file,
                f"{name}.min_pulse_us",
                f"must be below {name}.max_pulse_us ({axis.max_pulse_us:g})",
            )
        if config.servos.backend == "gpio" and axis.pin is None:
            raise ConfigError(
                file, f"{name}.pin", 'expected a GPIO number with servos.backend = "gpio"'
            )
    sw = config.sweep
    for axis_name in ("pan", "tilt"):
        lo, hi = getattr(sw, f"{axis_name}_from_deg"), getattr(sw, f"{axis_name}_to_deg")
        limits: ServoAxisSection = getattr(config, axis_name)
        for name, angle in ((f"sweep.{axis_name}_from_deg", lo), (f"sweep.{axis_name}_to_deg", hi)):
            if not limits.min_angle_deg <= angle <= limits.max_angle_deg:
                raise ConfigError(
                    file,
                    name,
                    f"{angle:g}° is outside the {axis_name} servo's limits {limits.min_angle_deg:g}..{limits.max_angle_deg:g}°",
                )
    if (
        config.stream.host not in ("127.0.0.1", "localhost", "::1")
        and not config.stream.allow_remote
    ):
        raise ConfigError(
            file,
            "stream.host",
            f"{config.stream.host!r} is not loopback; set stream.allow_remote = true to expose the stream",
        )
    fleet = config.fleet
    for key in ("site", "robot"):
        if not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", getattr(fleet, key)):
            raise ConfigError(
                file,
                f"fleet.{key}",
                f"expected 1-64 letters, digits, _ or -, got {getattr(fleet, key)!r}",
            )
    for endpoint in fleet.connect:
        if not re.fullmatch(r"(tcp|udp|tls|quic)/\S+:\d{1,5}", endpoint):
            raise ConfigError(
                file, "fleet.connect", f"expected endpoints like tcp/HOST:PORT, got {endpoint!r}"
            )
    if fleet.enabled and not config.stream.enabled:
        raise ConfigError(
            file,
            "fleet.enabled",
            "the fleet link sends the live stream's messages: needs stream.enabled",
        )
    us = config.ultrasonic
    for side in ("front", "left", "right"):
        stop = getattr(us, f"stop_{side}_m")
        if stop >= us.max_distance_m:
            raise ConfigError(
                file,
                f"ultrasonic.stop_{side}_m",
                f"must be below ultrasonic.max_distance_m ({us.max_distance_m:g})",
            )
    _check_pins(config, file)


def _check_pins(config: Config, file: str) -> None:
    """Each GPIO is used once; the I2C and (with a UART GPS) serial pins are taken."""
    used: dict[int, str] = dict(I2C1_PINS)
    if config.gps.enabled and config.gps.port in UART_PORTS:
        used.update(UART_PINS)
    sections: list[tuple[str, Any]] = [
        ("motors", config.motors),
        ("encoders", config.encoders),
        ("ultrasonic", config.ultrasonic),
    ]
    if config.servos.backend == "gpio":
        sections[:0] = [("pan", config.pan), ("tilt", config.tilt)]
    for section_name, section in sections:
        for f in dataclasses.fields(section):
            if not f.metadata.get("pin"):
                continue
            pin = getattr(section, f.name)
            if pin is None:
                continue
            key = f"{section_name}.{f.name}"
            if pin in used:
                raise ConfigError(file, key, f"GPIO{pin} is already used by {used[pin]}")
            used[pin] = key
