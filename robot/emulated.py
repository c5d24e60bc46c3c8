"""The emulated robot: every part's register-level emulator, wired to a small physical model.

This is what ``[robot] hardware = "emulated"`` (the default) runs against: the same drivers
as on the Pi, talking to :mod:`drivers.emulated` through an emulated SMBus, gpiozero mock
pins and a pty. The physical model is deliberately small: a robot standing in a box room
(6.0 x 3.5 m, seed 000's experiment 1) that turns and drives when its motor pins are
driven, with wheel encoders, a compass field with a hard-iron offset, ultrasonic echoes
from the walls, a GPS talking NMEA at 1 Hz and a textured camera scene.

Faults named in ``[emulation] faults`` (see :data:`robot.config.FAULTS`) are applied to
the matching emulator, so ``robotd check`` can be seen to fail the way real hardware does.
"""

from __future__ import annotations

import datetime as dt
import math
import threading
import time
from dataclasses import dataclass

from drivers.emulated.compass import QMC5883LEmulator
from drivers.emulated.frames import FrameSourceEmulator, static_scene
from drivers.emulated.gpio import EchoTriggerPin, QuadratureEncoderEmulator, mock_factory
from drivers.emulated.lidar_lite import LidarLiteEmulator
from drivers.emulated.nmea import NmeaPty, boot_garbage, gga, rmc
from drivers.emulated.pca9685 import PCA9685Emulator
from drivers.emulated.smbus import BusFaults, EmulatedSMBus
from robot.config import Config, ServoAxisSection

#: Room the emulated robot stands in: x from 0 to 6.0 m, y from 0 to 3.5 m.
ROOM_X_M, ROOM_Y_M = 6.0, 3.5
ROOM_HEIGHT_M = 2.5
#: Earth's field at the emulated site (about Ankara): horizontal and downward, µT.
EARTH_HORIZONTAL_UT, EARTH_DOWN_UT = 25.0, 40.0
#: Hard-iron offset of the robot's own steel and magnets, in the compass's X/Y axes, µT.
HARD_IRON_UT = (30.0, -12.0)
#: Wheel speed at full PWM, m/s.
MAX_WHEEL_SPEED_M_S = 0.3
#: Where the emulated GPS says the robot is.
GPS_ORIGIN = (39.8910, 32.7820, 938.0)


@dataclass
class BodyState:
    """True pose: position in metres in the room, heading in degrees clockwise from north.

    The room's +y axis points north, so a heading of 90° faces +x (east).
    """

    x_m: float = 2.5
    y_m: float = 1.75
    heading_deg: float = 90.0
    height_m: float = 0.25


def range_in_room(x: float, y: float, z: float, dx: float, dy: float, dz: float) -> float | None:
    """Distance from (x, y, z) along the unit vector (dx, dy, dz) to the room's walls,
    floor or ceiling, metres."""
    best = math.inf
    for origin, direction, planes in (
        (x, dx, (0.0, ROOM_X_M)),
        (y, dy, (0.0, ROOM_Y_M)),
        (z, dz, (0.0, ROOM_HEIGHT_M)),
    ):
        if abs(direction) < 1e-12:
            continue
        for plane in planes:
            t = (plane - origin) / direction
            if 0 < t < best:
                best = t
    return None if math.isinf(best) else best


class EmulatedRobot:
    """All emulated buses and a background thread that moves the body.

    Attributes used by :mod:`robot.hardware`: ``bus`` (SMBus), ``pin_factory``,
    ``gps_port`` (pty path), ``open_camera()``.
    """

    def __init__(self, config: Config, *, step_s: float = 0.01) -> None:
        self.config = config
        faults = set(config.emulation.faults)
        seed = config.emulation.seed
        self.state = BodyState()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._step_s = step_s
        self._last_head = [0.0, 0.0]

        bus_faults = BusFaults(seed=seed)
        if "lidar.nack" in faults:
            bus_faults = BusFaults(0.05, 0.02, frozenset({config.lidar.address}), seed)
        self.bus = EmulatedSMBus(bus_faults, bus_number=config.i2c.bus)
        self.lidar = LidarLiteEmulator(
            self._lidar_range,
            stuck_busy="lidar.stuck_busy" in faults,
            unhealthy="lidar.unhealthy" in faults,
            acquisition_time_s=0.0,
            seed=seed,
        )
        if "lidar.absent" not in faults:
            self.bus.attach(config.lidar.address, self.lidar)
        self.compass = QMC5883LEmulator(self._field, noise_ut=0.3, seed=seed + 1)
        self._compass_overflow = "compass.overflow" in faults
        if "compass.absent" not in faults:
            self.bus.attach(0x0D, self.compass)
        self.pca9685 = PCA9685Emulator()
        if config.servos.backend == "pca9685" and "servos.absent" not in faults:
            self.bus.attach(config.servos.pca9685_address, self.pca9685)

        self.pin_factory = mock_factory()
        us = config.ultrasonic
        self.echo_triggers: dict[str, EchoTriggerPin] = {}
        for side, bearing in (("front", 0.0), ("left", -90.0), ("right", 90.0)):
            trigger, echo = getattr(us, f"{side}_trigger"), getattr(us, f"{side}_echo")
            if trigger is None or echo is None:
                continue
            echo_pin = self.pin_factory.pin(echo)
            unplugged = f"ultrasonic.{side}.unplugged" in faults
            self.echo_triggers[side] = self.pin_factory.pin(
                trigger,
                pin_class=EchoTriggerPin,
                echo_pin=None if unplugged else echo_pin,
                range_at=lambda b=bearing: self._horizontal_range(b),
            )
        enc = config.encoders
        self.encoders: dict[str, QuadratureEncoderEmulator] = {}
        for side in ("left", "right"):
            a, b = getattr(enc, f"{side}_a"), getattr(enc, f"{side}_b")
            if a is not None and b is not None:
                self.encoders[side] = QuadratureEncoderEmulator(self.pin_factory, a, b)
        self._wheel_travel = {"left": 0.0, "right": 0.0}

        self.gps_pty = NmeaPty(blocking=False)  # nobody may be reading: never block
        self.gps_port = self.gps_pty.port_name
        self._gps_mode = (
            "silent" if "gps.silent" in faults else "garbage" if "gps.garbage" in faults else "ok"
        )
        self._camera_dead = "camera.dead" in faults
        self._scene = static_scene(config.camera.width, config.camera.height, seed)
        self._threads = [
            threading.Thread(target=self._run_body, name="emulated-body", daemon=True),
            threading.Thread(target=self._run_gps, name="emulated-gps", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    # -------------------------------------------------------------- what sensors see

    def _head_angles(self) -> tuple[float, float]:
        """Pan and tilt of the head in degrees, from the servo signals actually sent."""
        cfg = self.config
        if cfg.servos.backend == "pca9685":
            pan_us = self.pca9685.pulse_us(cfg.pan.channel)
            tilt_us = self.pca9685.pulse_us(cfg.tilt.channel)
        else:
            pan_us = self._pwm_pulse_us(cfg.pan.pin)
            tilt_us = self._pwm_pulse_us(cfg.tilt.pin)
        # A released servo (no pulses) stays where it was: keep the last angle.
        if pan_us is not None:
            self._last_head[0] = _angle(pan_us, cfg.pan)
        if tilt_us is not None:
            self._last_head[1] = _angle(tilt_us, cfg.tilt)
        return self._last_head[0], self._last_head[1]

    def _pwm_pulse_us(self, pin: int | None) -> float | None:
        if pin is None:
            return None
        p = self.pin_factory.pin(pin)  # the same pin object the servo drives
        if not p.frequency:
            return None
        return float(p.state) / float(p.frequency) * 1e6

    def _lidar_range(self) -> float | None:
        pan, tilt = self._head_angles()
        with self._lock:
            s = self.state
            # Pan is positive to the left (counter-clockwise seen from above).
            bearing = math.radians(s.heading_deg - pan)
            elevation = math.radians(tilt)
            return range_in_room(
                s.x_m,
                s.y_m,
                s.height_m,
                math.sin(bearing) * math.cos(elevation),
                math.cos(bearing) * math.cos(elevation),
                math.sin(elevation),
            )

    def _horizontal_range(self, relative_bearing_deg: float) -> float | None:
        with self._lock:
            s = self.state
            bearing = math.radians(s.heading_deg + relative_bearing_deg)
            distance = range_in_room(s.x_m, s.y_m, 0.1, math.sin(bearing), math.cos(bearing), 0.0)
        if distance is None or distance > 4.0:
            return None
        return distance

    def _field(self) -> tuple[float, float, float]:
        if self._compass_overflow:
            return (2000.0, 2000.0, 2000.0)  # beyond ±8 G (800 µT): a magnet on the chip
        with self._lock:
            h = math.radians(self.state.heading_deg)
        # X forward, Y left, Z up: the horizontal field reads (B cos h, B sin h).
        return (
            EARTH_HORIZONTAL_UT * math.cos(h) + HARD_IRON_UT[0],
            EARTH_HORIZONTAL_UT * math.sin(h) + HARD_IRON_UT[1],
            -EARTH_DOWN_UT,
        )

    def open_camera(self) -> FrameSourceEmulator:
        return FrameSourceEmulator(lambda _seq: self._scene, opened=not self._camera_dead)

    # -------------------------------------------------------------- background motion

    def _side_speed(self, forward: int | None, backward: int | None) -> float:
        if forward is None or backward is None:
            return 0.0
        fwd = float(self.pin_factory.pin(forward).state)
        back = float(self.pin_factory.pin(backward).state)
        return (fwd - back) * MAX_WHEEL_SPEED_M_S

    def _run_body(self) -> None:
        m, enc = self.config.motors, self.config.encoders
        metres_per_tick = math.pi * enc.wheel_diameter_m / enc.ticks_per_rev
        last = time.monotonic()
        while not self._stop.wait(self._step_s):
            now = time.monotonic()
            dt_s, last = now - last, now
            left = self._side_speed(m.left_forward, m.left_backward) * dt_s
            right = self._side_speed(m.right_forward, m.right_backward) * dt_s
            if not left and not right:
                continue
            with self._lock:
                s = self.state
                turn = (right - left) / enc.track_width_m  # radians, counter-clockwise
                mid = math.radians(s.heading_deg) - turn / 2
                forward = (left + right) / 2
                s.x_m += forward * math.sin(mid)
                s.y_m += forward * math.cos(mid)
                s.heading_deg = (s.heading_deg - math.degrees(turn)) % 360.0
            for side, travel in (("left", left), ("right", right)):
                if side not in self.encoders:
                    continue
                self._wheel_travel[side] += travel
                ticks = int(self._wheel_travel[side] / metres_per_tick)
                if ticks:
                    sign = -1 if getattr(enc, f"invert_{side}") else 1
                    self.encoders[side].step(sign * ticks)
                    self._wheel_travel[side] -= ticks * metres_per_tick

    def _run_gps(self) -> None:
        start = time.monotonic()
        while not self._stop.wait(1.0):
            if self._gps_mode == "silent":
                continue
            if self._gps_mode == "garbage":
                self.gps_pty.write(boot_garbage(120, seed=int(time.monotonic())))
                continue
            now = dt.datetime.now(dt.UTC)
            lat, lon, alt = GPS_ORIGIN
            with self._lock:
                # Metres to degrees near the origin (the local tangent plane, small offsets).
                lat += (self.state.y_m - 1.75) / 111_320.0
                lon += (self.state.x_m - 2.5) / (111_320.0 * math.cos(math.radians(GPS_ORIGIN[0])))
            fix = time.monotonic() - start > 2.0  # a short cold start without a fix
            try:
                self.gps_pty.write(rmc(now, lat if fix else None, lon if fix else None))
                self.gps_pty.write(gga(now, lat if fix else None, lon if fix else None, alt))
            except OSError:
                return  # pty closed

    def close(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self.gps_pty.close()


def _angle(pulse_us: float, axis: ServoAxisSection) -> float:
    """Servo angle (degrees) for a pulse width, from the axis's limits."""
    lo, hi = axis.min_angle_deg, axis.max_angle_deg
    plo, phi = axis.min_pulse_us, axis.max_pulse_us
    return lo + (pulse_us - plo) / (phi - plo) * (hi - lo)
