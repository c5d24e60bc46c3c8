"""Digital compass: Honeywell HMC5883L or QST QMC5883L, found by probing the bus.

Most "HMC5883L" GY-271/GY-273 boards sold since about 2016 carry the register-incompatible
QMC5883L at 0x0D, so robotd probes both: 0x1E answering 'H43' in
registers 0x0A-0x0C is an HMC5883L; 0x0D answering 0xFF in register 0x0D is a QMC5883L.

Wiring: VCC to 3.3 V (pin 1), GND, SDA to GPIO2 (pin 3), SCL to GPIO3 (pin 5); the board's
pull-ups share the bus with the LIDAR-Lite. Mount it flat, away from the motors, with the
board's X arrow pointing forward (Y then points left, Z up).

Units: field in microtesla (1 gauss = 100 µT); heading in degrees clockwise from north,
0 <= heading < 360. With X forward and Y left the level heading is atan2(Y, X); the
declination (east positive) turns it from magnetic to true north.

Calibration: hard iron (magnets, magnetised steel on the robot) shifts the circle of
readings traced in a full turn; soft iron stretches it into an ellipse. :func:`fit_calibration`
fits an axis-aligned ellipse to samples from a full turn by least squares and gives
per-axis offsets and scales; ``robotd calibrate compass`` runs that turn and stores the result.

Datasheets: HMC5883L (Honeywell, 3-axis digital compass IC); QMC5883L datasheet 1.0 (QST, 2016).

Why one module: one module per part. The two chips are sold as one part ("HMC5883L"
boards mostly carry a QMC5883L), so one module probes for either and drives both.
"""

from __future__ import annotations

import json
import logging
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from drivers.bus import I2CBus
from drivers.errors import BusError, SensorNotFound, SensorTimeout
from drivers.timing import SYSTEM, Timing, monotonic_ns

log = logging.getLogger("robotd.compass")

HMC5883L_ADDRESS = 0x1E
QMC5883L_ADDRESS = 0x0D
QMC5883P_ADDRESS = 0x2C  # newer clone with yet another map; logged, not driven

# HMC5883L registers and values (datasheet).
HMC_CRA, HMC_CRB, HMC_MR, HMC_DATA, HMC_SR, HMC_ID = 0x00, 0x01, 0x02, 0x03, 0x09, 0x0A
HMC_IDENTIFICATION = b"H43"
#: Status register: RDY, set when all six data registers hold a new sample.
HMC_SR_RDY = 0x01
HMC_OVERFLOW = -4096
#: Gain code (CRB bits 7-5) to LSb per gauss.
HMC_GAIN_LSB_PER_GAUSS = {0: 1370, 1: 1090, 2: 820, 3: 660, 4: 440, 5: 390, 6: 330, 7: 230}

# QMC5883L registers and values (datasheet 1.0).
QMC_DATA, QMC_STATUS, QMC_CONTROL1, QMC_CONTROL2, QMC_SET_RESET, QMC_CHIP_ID = (
    0x00,
    0x06,
    0x09,
    0x0A,
    0x0B,
    0x0D,
)
#: Status: DRDY (a new sample; cleared by reading the data), OVL (an axis overflowed),
#: DOR (a sample was skipped: the previous one was never read).
QMC_STATUS_DRDY, QMC_STATUS_OVL, QMC_STATUS_DOR = 0x01, 0x02, 0x04
#: Chip ID register's value.
QMC_IDENTIFICATION = b"\xff"
QMC_SOFT_RESET = 0x80
QMC_INT_DISABLE = 0x01
#: control 1: OSR 512 (00), RNG ±8 G (01) so motors do not saturate it, ODR 50 Hz (01)
#: (QST suggests 10 Hz for a still compass; on a turning robot a 10 Hz sample is up to
#: 100 ms, several degrees, old when read), MODE continuous (01).
QMC_CONTROL1_VALUE = (0b00 << 6) | (0b01 << 4) | (0b01 << 2) | 0b01
QMC_LSB_PER_GAUSS = 3000


@dataclass(frozen=True)
class MagneticField:
    """One raw reading in microtesla, sensor axes. ``overflow`` means do not use it."""

    stamp_ns: int
    x_ut: float
    y_ut: float
    z_ut: float
    overflow: bool = False


@dataclass(frozen=True)
class CompassCalibration:
    """Hard-iron offsets (µT) and soft-iron axis scales from a full turn."""

    offset_x_ut: float = 0.0
    offset_y_ut: float = 0.0
    scale_x: float = 1.0
    scale_y: float = 1.0

    def apply(self, x_ut: float, y_ut: float) -> tuple[float, float]:
        return (x_ut - self.offset_x_ut) * self.scale_x, (y_ut - self.offset_y_ut) * self.scale_y

    @classmethod
    def load(cls, path: Path) -> CompassCalibration:
        data = json.loads(path.read_text(encoding="utf-8"))
        try:
            return cls(**{key: float(value) for key, value in data.items()})
        except TypeError as exc:
            raise ValueError(f"{path}: not a compass calibration: {exc}") from exc


def fit_calibration(samples: Sequence[tuple[float, float]]) -> CompassCalibration:
    """Fit hard- and soft-iron correction to horizontal readings (µT) from a full turn.

    Least squares on an axis-aligned ellipse ``A x² + C y² + D x + E y = 1``; the centre
    is the hard-iron offset, the semi-axes give the scales (both mapped to their mean
    radius). Needs readings spread all round: fewer than 3/4 of a turn is rejected.
    """
    import numpy as np

    points = np.asarray(samples, dtype=float)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) < 8:
        raise ValueError("compass calibration needs at least 8 (x, y) readings")
    x, y = points[:, 0], points[:, 1]
    centre_guess = points.mean(axis=0)
    angles = np.arctan2(y - centre_guess[1], x - centre_guess[0])
    covered = np.unique(np.floor((angles + math.pi) / (2 * math.pi) * 36).astype(int)).size
    if covered < 27:
        raise ValueError(
            f"compass calibration readings cover {covered * 10} degrees of the turn; need 270 "
            "(turn slower, or more turns: a reading every 10 degrees is needed)"
        )
    design = np.column_stack([x * x, y * y, x, y])
    (a, c, d, e), *_ = np.linalg.lstsq(design, np.ones_like(x), rcond=None)
    # With the right-hand side fixed at 1, a hard-iron offset larger than the field (the
    # origin outside the ellipse) flips the signs of A and C together: still an ellipse.
    x0, y0 = -d / (2 * a), -e / (2 * c)
    g = 1 + a * x0 * x0 + c * y0 * y0
    if a * c <= 0 or g / a <= 0:
        raise ValueError("compass calibration readings do not trace an ellipse")
    rx, ry = math.sqrt(g / a), math.sqrt(g / c)
    mean_r = (rx + ry) / 2
    return CompassCalibration(float(x0), float(y0), mean_r / rx, mean_r / ry)


def heading_deg(
    x_ut: float,
    y_ut: float,
    calibration: CompassCalibration | None = None,
    declination_deg: float = 0.0,
) -> float:
    """Level heading in degrees clockwise from north (X forward, Y left), 0 <= h < 360."""
    if calibration is not None:
        x_ut, y_ut = calibration.apply(x_ut, y_ut)
    return (math.degrees(math.atan2(y_ut, x_ut)) + declination_deg) % 360.0


class Compass:
    """Common interface of the two chips.

    Both run in continuous mode and say when a new sample is in their data registers (the
    data-ready bit): :meth:`poll_field` looks once and returns None when there is nothing
    new, :meth:`read_field` waits for the next sample, at most ``ready_timeout_s`` (three
    sample periods unless given), polling every fifth of a period. Reading the same
    registers again without data-ready would give the previous sample as if it were new.
    """

    chip = ""
    default_address = QMC5883L_ADDRESS
    #: The output data rate this driver configures, samples per second.
    output_rate_hz = 50.0

    def __init__(
        self,
        bus: I2CBus,
        address: int | None = None,
        *,
        declination_deg: float = 0.0,
        calibration: CompassCalibration | None = None,
        ready_timeout_s: float | None = None,
        lock: threading.Lock | threading.RLock | None = None,
        timing: Timing = SYSTEM,
    ) -> None:
        self._bus = bus
        self.address = self.default_address if address is None else address
        self.declination_deg = declination_deg
        self.calibration = calibration or CompassCalibration()
        period_s = 1.0 / self.output_rate_hz
        self.ready_timeout_s = 3 * period_s if ready_timeout_s is None else ready_timeout_s
        self.poll_s = period_s / 5
        self._lock = lock if lock is not None else threading.RLock()
        self.timing = timing
        #: Readings refused because an axis overflowed.
        self.overflows = 0
        #: The raw field of the last reading :meth:`read_heading` used (for the recording).
        self.last_field: MagneticField | None = None

    def identify(self) -> bytes:
        """The chip's identification register(s), as bytes."""
        raise NotImplementedError

    def configure(self) -> None:
        raise NotImplementedError

    def _poll(self) -> MagneticField | None:
        """One data-ready check and, when set, the sample (the bus lock held)."""
        raise NotImplementedError

    def poll_field(self) -> MagneticField | None:
        """The new sample if the chip has one, else None (one status read, no waiting)."""
        with self._lock:
            field = self._poll()
        if field is not None and field.overflow:
            self.overflows += 1
        return field

    def read_field(self) -> MagneticField:
        """The next new sample; raises :class:`SensorTimeout` if data-ready does not come
        within ``ready_timeout_s`` (the chip is not in continuous mode, or has stopped)."""
        deadline = self.timing.monotonic() + self.ready_timeout_s
        while True:
            field = self.poll_field()
            if field is not None:
                return field
            if self.timing.monotonic() >= deadline:
                raise SensorTimeout(
                    f"{self.chip} at {self.address:#04x}: no new sample within "
                    f"{self.ready_timeout_s * 1000:.0f} ms (data-ready never set)",
                    part="compass",
                )
            self.timing.sleep(self.poll_s)

    def read_heading(self, samples: int = 8) -> float | None:
        """Heading from the mean of the next ``samples`` readings, degrees; None if all
        overflowed.

        One reading carries the chip's noise (about 0.2 µT RMS, 0.5° on a 25 µT horizontal
        field); a stationary robot averages eight (0.16 s at the QMC's 50 Hz), each a new
        sample.
        """
        xs, ys = [], []
        for _ in range(samples):
            field = self.read_field()
            if not field.overflow:
                self.last_field = field
                xs.append(field.x_ut)
                ys.append(field.y_ut)
        if not xs:
            return None
        return heading_deg(
            sum(xs) / len(xs), sum(ys) / len(ys), self.calibration, self.declination_deg
        )

    def heading(self, field: MagneticField) -> float | None:
        """Heading of a reading in degrees, None if it overflowed."""
        if field.overflow:
            return None
        return heading_deg(field.x_ut, field.y_ut, self.calibration, self.declination_deg)

    def _bus_error(self, exc: OSError, doing: str) -> BusError:
        return BusError.from_oserror(
            exc, f"{self.chip} at {self.address:#04x}: {doing} failed", part="compass"
        )


class HMC5883L(Compass):
    """Honeywell HMC5883L: X, Z, Y order, big-endian, 12-bit, -4096 on overflow."""

    chip = "HMC5883L"
    default_address = HMC5883L_ADDRESS
    output_rate_hz = 15.0  # CRA 0x70

    def __init__(
        self,
        bus: I2CBus,
        address: int = HMC5883L_ADDRESS,
        *,
        gain: int = 1,
        declination_deg: float = 0.0,
        calibration: CompassCalibration | None = None,
        lock: threading.Lock | threading.RLock | None = None,
        timing: Timing = SYSTEM,
    ) -> None:
        super().__init__(
            bus,
            address,
            declination_deg=declination_deg,
            calibration=calibration,
            lock=lock,
            timing=timing,
        )
        if gain not in HMC_GAIN_LSB_PER_GAUSS:
            raise ValueError(f"HMC5883L gain code {gain} outside 0..7")
        self.gain = gain

    def identify(self) -> bytes:
        with self._lock:
            return bytes(self._bus.read_i2c_block_data(self.address, HMC_ID, 3))

    def configure(self) -> None:
        """8-sample averaging, 15 Hz, normal measurement; the gain; continuous mode."""
        with self._lock:
            try:
                self._bus.write_byte_data(self.address, HMC_CRA, 0x70)
                self._bus.write_byte_data(self.address, HMC_CRB, self.gain << 5)
                self._bus.write_byte_data(self.address, HMC_MR, 0x00)
            except OSError as exc:
                raise self._bus_error(exc, "configure") from exc

    def _poll(self) -> MagneticField | None:
        try:
            ready = self._bus.read_byte_data(self.address, HMC_SR) & HMC_SR_RDY
            if not ready:
                return None
            # All six data registers in one burst: a partial read sets LOCK.
            raw = self._bus.read_i2c_block_data(self.address, HMC_DATA, 6)
        except OSError as exc:
            raise self._bus_error(exc, "data read") from exc
        x, z, y = (_int16_be(raw[i], raw[i + 1]) for i in (0, 2, 4))
        overflow = HMC_OVERFLOW in (x, y, z)
        scale = 100.0 / HMC_GAIN_LSB_PER_GAUSS[self.gain]
        return MagneticField(monotonic_ns(self.timing), x * scale, y * scale, z * scale, overflow)


class QMC5883L(Compass):
    """QST QMC5883L: X, Y, Z order, little-endian, 16-bit, OVL flag in status."""

    chip = "QMC5883L"
    output_rate_hz = 50.0  # control 1's ODR

    def identify(self) -> bytes:
        with self._lock:
            return bytes([self._bus.read_byte_data(self.address, QMC_CHIP_ID)])

    def configure(self) -> None:
        """Soft reset, interrupt pin off, SET/RESET period 0x01 (QST), then continuous mode."""
        with self._lock:
            try:
                self._bus.write_byte_data(self.address, QMC_CONTROL2, QMC_SOFT_RESET)
                self._bus.write_byte_data(self.address, QMC_CONTROL2, QMC_INT_DISABLE)
                self._bus.write_byte_data(self.address, QMC_SET_RESET, 0x01)
                self._bus.write_byte_data(self.address, QMC_CONTROL1, QMC_CONTROL1_VALUE)
            except OSError as exc:
                raise self._bus_error(exc, "configure") from exc

    def _poll(self) -> MagneticField | None:
        try:
            status = self._bus.read_byte_data(self.address, QMC_STATUS)
            if not status & QMC_STATUS_DRDY:
                return None
            raw = self._bus.read_i2c_block_data(self.address, QMC_DATA, 6)
        except OSError as exc:
            raise self._bus_error(exc, "data read") from exc
        x, y, z = (_int16_le(raw[i], raw[i + 1]) for i in (0, 2, 4))
        overflow = bool(status & QMC_STATUS_OVL) or any(abs(v) >= 32767 for v in (x, y, z))
        scale = 100.0 / QMC_LSB_PER_GAUSS
        return MagneticField(monotonic_ns(self.timing), x * scale, y * scale, z * scale, overflow)


def probe_compass(
    bus: I2CBus,
    *,
    chip: str = "auto",
    declination_deg: float = 0.0,
    calibration: CompassCalibration | None = None,
    lock: threading.Lock | threading.RLock | None = None,
    timing: Timing = SYSTEM,
) -> Compass:
    """Find the compass on the bus, configure it and return its driver.

    :param chip: ``"auto"`` probes HMC5883L then QMC5883L; ``"hmc5883l"`` or
        ``"qmc5883l"`` insists on one.
    :raises SensorNotFound: neither chip answers with its identification.
    """
    found: list[str] = []
    candidates: list[tuple[str, type[HMC5883L] | type[QMC5883L], bytes]] = [
        ("hmc5883l", HMC5883L, HMC_IDENTIFICATION),
        ("qmc5883l", QMC5883L, QMC_IDENTIFICATION),
    ]
    for name, cls, expected in candidates:
        if chip not in ("auto", name):
            continue
        driver = cls(
            bus, declination_deg=declination_deg, calibration=calibration, lock=lock, timing=timing
        )
        try:
            ident = driver.identify()
        except OSError as exc:
            found.append(f"{driver.address:#04x}: errno {exc.errno}")
            continue
        if ident == expected:
            driver.configure()
            return driver
        found.append(f"{driver.address:#04x} answers id {ident!r}, not {expected!r} ({cls.chip})")
    try:
        bus.read_byte_data(QMC5883P_ADDRESS, 0x00)
    except OSError:
        pass
    else:
        log.warning("compass: a device answers at 0x2c (QMC5883P?), which robotd does not drive")
        found.append("0x2c answers (QMC5883P is not supported)")
    raise SensorNotFound("no compass found: " + "; ".join(found), part="compass")


def _int16_be(high: int, low: int) -> int:
    value = (high << 8) | low
    return value - 0x10000 if value & 0x8000 else value


def _int16_le(low: int, high: int) -> int:
    return _int16_be(high, low)
