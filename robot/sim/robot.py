"""The simulated robot: a body in a :class:`~robot.sim.world.World` that drives every emulator.

The drivers cannot tell it from the real robot. The LIDAR-Lite emulator on the emulated
SMBus sees ranges ray-cast from the pan/tilt head's true pose; the QMC5883L emulator the
Earth's field at the true heading plus a hard-iron offset and noise; the servos' PWM
pins set where the head turns to (at the servo's speed); the motors' PWM pins drive the
wheels, whose slip and size errors move the true pose while their turning drives quadrature
edges onto the encoder pins; trigger pins answer with echoes ray-cast in a narrow cone; the
GPS writes NMEA at 1 Hz into a pty after a cold start; the camera renders the scene from
the body with the person as a moving figure.

Time comes from a :class:`~drivers.timing.Timing`: the virtual clock of
:class:`~robot.sim.clock.VirtualTimeLoop` for ``robotd sim`` (deterministic, faster than real
time), or the system clock for ``robotd run``/``check`` on the emulated robot, where a
background thread moves the body.

Why one module: the body and its emulated parts share one pose, one clock and one random
stream; split, every part would need the others' internals to stay deterministic.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import heapq
import math
import random
import threading
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from gpiozero.pins.mock import MockFactory, MockPWMPin

from drivers.emulated.compass import QMC5883LEmulator
from drivers.emulated.disk import enospc_opener
from drivers.emulated.frames import FrameSourceEmulator
from drivers.emulated.gpio import EchoTriggerPin, QuadratureEncoderEmulator
from drivers.emulated.lidar_lite import MAX_RANGE_M, LidarLiteEmulator
from drivers.emulated.nmea import NmeaPty, boot_garbage, gga, rmc
from drivers.emulated.pca9685 import PCA9685Emulator
from drivers.emulated.smbus import BusFaults, EmulatedSMBus
from drivers.timing import SYSTEM, Timing
from robot.config import Config, ServoAxisSection
from robot.sim.scenarios import Scenario
from robot.sim.world import cast_cylinder, directions
from services.geo import GeoAnchor, enu_to_geodetic
from services.geometry import HeadGeometry, robot_frame_points
from services.history import Thinned

#: The LIDAR-Lite v3's typical measurement rate: an acquisition takes 1/270 s.
LIDAR_ACQUISITION_S = 1.0 / 270.0
SIM_EPOCH = dt.datetime(2026, 6, 1, 9, 0, 0, tzinfo=dt.UTC)


@dataclass(frozen=True)
class SimParams:
    """The physical truths the robot's software does not know."""

    earth_horizontal_ut: float = 25.0
    earth_down_ut: float = 40.0
    hard_iron_ut: tuple[float, float] = (30.0, -12.0)
    compass_noise_ut: float = 0.3
    max_wheel_speed_m_s: float = 0.3
    #: Real wheel diameters relative to the configured one (left, right).
    wheel_scale: tuple[float, float] = (1.003, 0.997)
    #: Ground travel per wheel travel: random slip per metre (standard deviation).
    slip_sd_per_m: float = 0.004
    #: Skid steering turns a little less than the track width predicts.
    effective_track_scale: float = 1.01
    camera_fov_deg: float = 62.2  # Raspberry Pi camera v2
    camera_mount_m: tuple[float, float] = (0.10, 0.30)  # forward, up
    ultrasonic_height_m: float = 0.12
    ultrasonic_cone_deg: float = 15.0
    gps_noise_m: float = 1.2
    gps_noise_tau_s: float = 30.0


@dataclass
class TruePose:
    x_m: float
    y_m: float
    yaw_rad: float


class TimedPWMPin(MockPWMPin):  # type: ignore[misc]
    """A mock pin whose edges are stamped by the factory's timing (virtual in the simulator)."""

    _state: bool | float
    _last_change: float

    def _change_state(self, value: bool) -> bool:
        # MockPin stamps edges with time.monotonic(); the simulator's edges need its clock.
        if self._state != value:
            t = self._factory.timing.monotonic()
            self._state = value
            self.states.append(type(self.states[0])(t - self._last_change, value))
            if len(self.states) > 2000:  # gpiozero's mock pins keep every edge: bounded here
                del self.states[1:1001]
            self._last_change = t
            return True
        return False


class SimPinFactory(MockFactory):  # type: ignore[misc]
    """gpiozero's MockFactory on simulated time; every pin can do PWM."""

    def __init__(self, timing: Timing) -> None:
        self.timing = timing
        super().__init__(pin_class=TimedPWMPin)

    def ticks(self) -> float:
        return self.timing.monotonic()

    @staticmethod
    def ticks_diff(later: float, earlier: float) -> float:
        return later - earlier


class SimRobot:
    """All emulated buses, wired to a scenario's world.

    :param timing: the clock everything runs on.
    :param threaded: True when drivers run in worker threads on the wall clock
        (``robotd run``/``check``); echoes then come from a thread, as gpiozero's mock does.
    """

    def __init__(
        self,
        config: Config,
        scenario: Scenario,
        *,
        timing: Timing = SYSTEM,
        threaded: bool = True,
        params: SimParams | None = None,
    ) -> None:
        self.config = config
        self.scenario = scenario
        self.world = scenario.world
        self.params = params or SimParams()
        self.timing = timing
        self.threaded = threaded
        seed = config.emulation.seed
        faults = set(config.emulation.faults)
        self._rng = random.Random(seed)
        x, y = scenario.stations[0]
        self.pose = TruePose(x, y, scenario.station_yaw(0))
        self.start_pose = replace(self.pose)
        self._lock = threading.RLock()
        self._last_step = timing.monotonic()
        self._last_moved = timing.monotonic()
        #: (time_s, x_m, y_m, yaw_rad) every 50 ms of simulated time: the ground truth.
        self.truth = Thinned(4, 50_000)
        self.head_deg = [0.0, 0.0]
        self.head = HeadGeometry(
            pan_axis_m=(
                config.head.pan_axis_x_m,
                config.head.pan_axis_y_m,
                config.head.pan_axis_z_m,
            ),
            tilt_axis_m=(config.head.tilt_axis_forward_m, config.head.tilt_axis_up_m),
            lidar_m=(config.head.lidar_forward_m, config.head.lidar_up_m),
        )

        bus_faults = BusFaults(seed=seed)
        if "lidar.nack" in faults:
            bus_faults = BusFaults(0.05, 0.02, frozenset({config.lidar.address}), seed)
        self.bus = EmulatedSMBus(bus_faults, bus_number=config.i2c.bus)
        self.lidar = LidarLiteEmulator(
            self._lidar_range,
            acquisition_time_s=LIDAR_ACQUISITION_S,
            stuck_busy="lidar.stuck_busy" in faults,
            unhealthy="lidar.unhealthy" in faults,
            timing=timing,
            seed=seed,
        )
        if "lidar.absent" not in faults:
            self.bus.attach(config.lidar.address, self.lidar)
        if "i2c.wedged" in faults:
            # 3 s after start every I2C transfer hangs, as a bus held low does.
            wedge_at = timing.monotonic() + 3.0
            forever = threading.Event()

            def hang(_address: int) -> None:
                if timing.monotonic() >= wedge_at:
                    forever.wait()

            self.bus.before_transaction = hang
        self.compass = QMC5883LEmulator(
            self._field, noise_ut=self.params.compass_noise_ut, seed=seed + 1, timing=timing
        )
        self._compass_overflow = "compass.overflow" in faults
        if "compass.absent" not in faults:
            self.bus.attach(0x0D, self.compass)
        self.pca9685 = PCA9685Emulator()
        if config.servos.backend == "pca9685" and "servos.absent" not in faults:
            self.bus.attach(config.servos.pca9685_address, self.pca9685)

        self.pin_factory = SimPinFactory(timing)
        us = config.ultrasonic
        self.echo_triggers: dict[str, EchoTriggerPin] = {}
        for side, bearing in (("front", 0.0), ("left", 90.0), ("right", -90.0)):
            trigger, echo = getattr(us, f"{side}_trigger"), getattr(us, f"{side}_echo")
            if trigger is None or echo is None:
                continue
            echo_pin = self.pin_factory.pin(echo)
            unplugged = f"ultrasonic.{side}.unplugged" in faults
            self.echo_triggers[side] = self.pin_factory.pin(
                trigger,
                pin_class=EchoTriggerPin,
                echo_pin=None if unplugged else echo_pin,
                range_at=lambda b=bearing: self._echo_range(b),
                synchronous=not threaded,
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
        self.urg: Any = None
        self.urg_port = ""
        if config.urg.enabled:
            from drivers.emulated.urg import UrgEmulator
            from robot.sim.scanner import SimScanner

            self._urg_scanner = SimScanner(
                self.world, (0.0, 0.0, 0.0), config.urg.height_m, seed=seed + 11
            )
            self.urg = UrgEmulator(self._urg_scan, clock=self.timing.monotonic)
            self.urg_port = self.urg.port_name
        #: Opens the recording's files: this one fills up after 32 kB (``recording.disk_full``).
        self.file_opener = enospc_opener(32 * 1024) if "recording.disk_full" in faults else None
        self._gps_mode = (
            "silent" if "gps.silent" in faults else "garbage" if "gps.garbage" in faults else "ok"
        )
        # Threaded (``run``, ``check``): the receiver has been talking for a while, so the
        # first sentence is there as soon as the port opens. Simulated: one a second from 1 s.
        self._next_nmea = timing.monotonic() + (0.0 if threaded else 1.0)
        self._gps_start = timing.monotonic()
        self._gps_error = [0.0, 0.0]
        self._camera_dead = "camera.dead" in faults
        self._texture = np.random.default_rng(seed + 7).integers(
            -10, 11, size=(config.camera.height, config.camera.width)
        )
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.person_pixels = Thinned(2, 50_000)
        self._events: list[tuple[float, int, Callable[[], None]]] = []
        self._range_key: tuple[float, ...] = ()
        self._range_value = math.inf
        self._scene_key: tuple[float, ...] = ()
        self._scene: tuple[Any, ...] = ()
        # Sensor noise: a fixed cycle of noise frames, picked by the frame number.
        noise_rng = np.random.default_rng(seed + 11)
        self._noise = noise_rng.integers(-3, 4, size=(8, config.camera.height, config.camera.width))

    # ---------------------------------------------------------------- what sensors see

    def _servo_pulse_us(self, axis: ServoAxisSection) -> float | None:
        if self.config.servos.backend == "pca9685":
            return self.pca9685.pulse_us(axis.channel)
        if axis.pin is None:
            return None
        pin = self.pin_factory.pin(axis.pin)
        if not pin.frequency:
            return None  # released: the horn stays where it is
        return float(pin.state) / float(pin.frequency) * 1e6

    def _lidar_ray(self) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]:
        pan, tilt = self.head_deg
        ends = robot_frame_points([0.0, 1.0], [pan, pan], [tilt, tilt], self.head)
        c, s = math.cos(self.pose.yaw_rad), math.sin(self.pose.yaw_rad)
        world = np.empty_like(ends)
        world[:, 0] = self.pose.x_m + c * ends[:, 0] - s * ends[:, 1]
        world[:, 1] = self.pose.y_m + s * ends[:, 0] + c * ends[:, 1]
        world[:, 2] = ends[:, 2]
        return world[0], world[1] - world[0]

    def _urg_scan(self) -> np.ndarray[Any, Any]:
        """The URG-04LX's scan from where the body is now (called by the emulator's thread)."""
        with self._lock:
            now = self.timing.monotonic()
            self._advance(now)
            u = self.config.urg
            c, s = math.cos(self.pose.yaw_rad), math.sin(self.pose.yaw_rad)
            self._urg_scanner.pose = (
                self.pose.x_m + c * u.x_m - s * u.y_m,
                self.pose.y_m + s * u.x_m + c * u.y_m,
                self.pose.yaw_rad,
            )
            return self._urg_scanner.scan_mm(now)

    def _lidar_range(self) -> float | None:
        with self._lock:
            now = self.timing.monotonic()
            self._advance(now)
            # The ten samples of a step see the same ray: cast it once while nothing moves.
            key = (
                self.head_deg[0],
                self.head_deg[1],
                self.pose.x_m,
                self.pose.y_m,
                self.pose.yaw_rad,
            )
            if key == self._range_key and self.world.is_static(now):
                distance = self._range_value
            else:
                origin, direction = self._lidar_ray()
                distance = float(self.world.cast(origin, direction, now)[0])
                self._range_key, self._range_value = key, distance
        return distance if distance <= MAX_RANGE_M else None

    def _echo_range(self, relative_bearing_deg: float) -> float | None:
        """The nearest return within the sensor's cone (five rays across it)."""
        with self._lock:
            p = self.pose
            half = math.radians(self.params.ultrasonic_cone_deg / 2)
            bearings = p.yaw_rad + math.radians(relative_bearing_deg) + np.linspace(-half, half, 5)
            origins = np.array([[p.x_m, p.y_m, self.params.ultrasonic_height_m]])
            distance = float(
                self.world.cast(
                    np.repeat(origins, 5, axis=0), directions(bearings), self.timing.monotonic()
                ).min()
            )
        max_range = self.config.ultrasonic.max_distance_m
        return distance if distance <= max_range else None

    def _field(self) -> tuple[float, float, float]:
        if self._compass_overflow:
            return (2000.0, 2000.0, 2000.0)  # beyond ±8 G (800 µT): a magnet on the chip
        with self._lock:
            heading = math.pi / 2 - self.pose.yaw_rad  # clockwise from north (world +y)
        b = self.params.earth_horizontal_ut
        hx, hy = self.params.hard_iron_ut
        # X forward, Y left: the horizontal field reads (B cos h, B sin h).
        return b * math.cos(heading) + hx, b * math.sin(heading) + hy, -self.params.earth_down_ut

    def open_camera(self) -> FrameSourceEmulator:
        return FrameSourceEmulator(
            lambda sequence: self.render(sequence), opened=not self._camera_dead
        )

    def render(self, sequence: int) -> np.ndarray[Any, Any]:
        """What the forward camera sees now: textured walls, floor, and the person."""
        width, height = self.config.camera.width, self.config.camera.height
        t = self.timing.monotonic()
        with self._lock:
            p = self.pose
            fwd, up = self.params.camera_mount_m
            cx = p.x_m + fwd * math.cos(p.yaw_rad)
            cy = p.y_m + fwd * math.sin(p.yaw_rad)
        focal = (width / 2) / math.tan(math.radians(self.params.camera_fov_deg / 2))
        rows = np.arange(height)[:, None]
        horizon = height / 2
        key = (cx, cy, p.yaw_rad)
        if key != self._scene_key:  # the static scene changes only when the body moves
            offsets = np.arctan((width / 2 - np.arange(width) - 0.5) / focal)
            rays = directions(p.yaw_rad + offsets)
            origins = np.repeat([[cx, cy, up]], width, axis=0)
            static = self.world.cast(origins, rays, t, dynamic=False)
            hit_x = cx + rays[:, 0] * np.where(np.isfinite(static), static, 50.0)
            hit_y = cy + rays[:, 1] * np.where(np.isfinite(static), static, 50.0)
            shade = (
                120 + 35 * np.sin((hit_x + hit_y) * 9.0) + 20 * np.cos(hit_x * 3.1 - hit_y * 2.3)
            )
            background = np.clip(shade[None, :] + 0.25 * (rows - horizon) + self._texture, 0, 255)
            self._scene_key, self._scene = key, (origins, rays, static, background)
        origins, rays, static, image = self._scene
        for walker in self.world.walkers:
            where = walker.position(t)
            if where is None:
                continue
            person = cast_cylinder(
                origins, rays, where[0], where[1], walker.radius, 0.0, walker.height
            )
            visible = np.isfinite(person) & (person < static)
            area = 0
            if visible.any():
                d = np.where(visible, person, np.inf)
                top = horizon - focal * (walker.height - up) / d
                bottom = horizon + focal * up / d
                figure = (rows >= top[None, :]) & (rows <= bottom[None, :]) & visible[None, :]
                image = np.where(figure, 35.0, image)
                area = int(figure.sum())
            #: (time, pixels of the person in the frame): the ground truth of "in view".
            self.person_pixels.append(t, area)
        grey = np.clip(image + self._noise[sequence % len(self._noise)], 0, 255).astype(np.uint8)
        return np.repeat(grey[:, :, None], 3, axis=2)

    # ---------------------------------------------------------------- physics

    def _side_speed(self, forward: int | None, backward: int | None) -> float:
        if forward is None or backward is None:
            return 0.0
        fwd = float(self.pin_factory.pin(forward).state)
        back = float(self.pin_factory.pin(backward).state)
        return (fwd - back) * self.params.max_wheel_speed_m_s

    def step(self, now: float | None = None) -> None:
        """Advance the body, the head, the GPS and the walkers to ``now``."""
        with self._lock:
            self._advance(self.timing.monotonic() if now is None else now)

    def at(self, when_s: float, action: Callable[[], None]) -> None:
        """Run ``action`` once simulated time reaches ``when_s`` (fault and scene injection)."""
        heapq.heappush(self._events, (when_s, len(self._events), action))

    def _advance(self, now: float) -> None:
        while self._events and self._events[0][0] <= now:
            heapq.heappop(self._events)[2]()
        dt_s = now - self._last_step
        if dt_s <= 0:
            return
        self._last_step = now
        self._move_head(dt_s)
        self._move_body(now, dt_s)
        self._trigger_walkers(now)
        self._emit_nmea(now)

    def _move_head(self, dt_s: float) -> None:
        for i, axis in enumerate((self.config.pan, self.config.tilt)):
            pulse = self._servo_pulse_us(axis)
            if pulse is None:
                continue
            span = axis.max_pulse_us - axis.min_pulse_us
            target = axis.min_angle_deg + (pulse - axis.min_pulse_us) / span * (
                axis.max_angle_deg - axis.min_angle_deg
            )
            step = axis.speed_deg_per_s * dt_s
            delta = target - self.head_deg[i]
            self.head_deg[i] = (
                target if abs(delta) <= step else self.head_deg[i] + math.copysign(step, delta)
            )

    def _move_body(self, now: float, dt_s: float) -> None:
        m, enc, p = self.config.motors, self.config.encoders, self.params
        wheel_left = self._side_speed(m.left_forward, m.left_backward) * dt_s * p.wheel_scale[0]
        wheel_right = self._side_speed(m.right_forward, m.right_backward) * dt_s * p.wheel_scale[1]
        if wheel_left or wheel_right:
            self._last_moved = now
            # Slip: a random walk in ground travel, slip_sd_per_m after one metre.
            ground_left = wheel_left + self._rng.gauss(
                0.0, p.slip_sd_per_m * math.sqrt(abs(wheel_left))
            )
            ground_right = wheel_right + self._rng.gauss(
                0.0, p.slip_sd_per_m * math.sqrt(abs(wheel_right))
            )
            turn = (ground_right - ground_left) / (enc.track_width_m * p.effective_track_scale)
            forward = (ground_left + ground_right) / 2
            mid = self.pose.yaw_rad + turn / 2
            self.pose.x_m += forward * math.cos(mid)
            self.pose.y_m += forward * math.sin(mid)
            self.pose.yaw_rad = math.remainder(self.pose.yaw_rad + turn, 2 * math.pi)
            metres_per_tick = enc.metres_per_tick
            # Encoders count wheel turns; a real wheel's turn is its own (scaled) size.
            for side, travel, scale in (
                ("left", wheel_left, p.wheel_scale[0]),
                ("right", wheel_right, p.wheel_scale[1]),
            ):
                if side not in self.encoders:
                    continue
                self._wheel_travel[side] += travel / scale
                ticks = int(self._wheel_travel[side] / metres_per_tick)
                if ticks:
                    sign = -1 if getattr(enc, f"invert_{side}") else 1
                    self.encoders[side].step(sign * ticks)
                    self._wheel_travel[side] -= ticks * metres_per_tick
        if not self.truth or now - self.truth[-1][0] >= 0.05:
            self.truth.append(now, self.pose.x_m, self.pose.y_m, self.pose.yaw_rad)

    def _trigger_walkers(self, now: float) -> None:
        k = self.scenario.walker_station
        if k is None:
            return
        sx, sy = self.scenario.stations[k - 1]
        at_station = math.hypot(self.pose.x_m - sx, self.pose.y_m - sy) < 0.25
        still_for = now - self._last_moved
        for i, walker in enumerate(self.world.walkers):
            if walker.start_s is None and at_station and still_for >= self.scenario.walker_delay_s:
                self.world.walkers[i] = replace(walker, start_s=now)

    def _emit_nmea(self, now: float) -> None:
        if now < self._next_nmea:
            return
        self._next_nmea += 1.0
        if self._gps_mode == "silent":
            return
        if self._gps_mode == "garbage":
            self.gps_pty.write(boot_garbage(120, seed=int(now)))
            return
        when = SIM_EPOCH + dt.timedelta(seconds=now)
        origin = self.scenario.gps_origin
        if origin is None or now - self._gps_start < self.scenario.gps_cold_start_s:
            lat = lon = None  # indoors, or a cold start: no fix
            alt = 0.0
        else:
            # First-order Gauss-Markov position error: slow wander of a few metres.
            decay = math.exp(-1.0 / self.params.gps_noise_tau_s)
            sd = self.params.gps_noise_m * math.sqrt(1 - decay * decay)
            self._gps_error = [e * decay + self._rng.gauss(0.0, sd) for e in self._gps_error]
            enu = [[self.pose.x_m + self._gps_error[0], self.pose.y_m + self._gps_error[1], 0.0]]
            la, lo, al = enu_to_geodetic(GeoAnchor(*origin), enu)
            lat, lon, alt = float(la[0]), float(lo[0]), float(al[0])
        with contextlib.suppress(OSError):
            self.gps_pty.write(rmc(when, lat, lon))
            self.gps_pty.write(gga(when, lat, lon, alt))

    # ---------------------------------------------------------------- running

    def start_thread(self, period_s: float = 0.005) -> None:
        """Move the body on the wall clock, for the threaded (real-time) modes."""

        def run() -> None:
            while not self._stop.wait(period_s):
                self.step()

        self._thread = threading.Thread(target=run, name="sim-body", daemon=True)
        self._thread.start()

    async def run_async(self, period_s: float = 0.01) -> None:
        """Move the body on the event loop's clock (the simulator's virtual time)."""
        while True:
            self.step()
            await asyncio.sleep(period_s)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.gps_pty.close()
        if self.urg is not None:
            self.urg.close()


def emulated_robot(config: Config) -> SimRobot:
    """The emulated robot ``robotd run``, ``check`` and ``calibrate`` use without hardware:
    the ``room`` scenario on the wall clock, a thread moving the body."""
    from robot.sim.scenarios import scenario

    sim = SimRobot(config, scenario("room", config.emulation.seed), threaded=True)
    sim.start_thread()
    return sim
