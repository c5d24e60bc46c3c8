"""HMC5883L and QMC5883L drivers against their register-level emulators."""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import pytest

from drivers.compass import (
    HMC5883L,
    QMC5883L,
    CompassCalibration,
    fit_calibration,
    heading_deg,
    probe_compass,
)
from drivers.emulated.compass import HMC5883LEmulator, QMC5883LEmulator
from drivers.emulated.smbus import EmulatedSMBus
from drivers.emulated.timing import ManualTiming
from drivers.errors import SensorNotFound, SensorTimeout
from services.export import atomic_write

EARTH_UT = 22.0  # horizontal component
HARD_IRON_UT = (30.0, -18.0)  # 30 µT and more: larger than the Earth's field itself
SOFT_IRON = (1.08, 0.93)
#: The chips' sample clock and the drivers' waits, on manual time: a wait for data-ready
#: moves it, no test sleeps.
CLOCK = ManualTiming()


class Turntable:
    """The field a board on a turning robot measures: Earth + soft iron + hard iron."""

    def __init__(self) -> None:
        self.heading_deg = 0.0

    def field(self) -> tuple[float, float, float]:
        h = math.radians(self.heading_deg)
        x = EARTH_UT * math.cos(h) * SOFT_IRON[0] + HARD_IRON_UT[0]
        y = EARTH_UT * math.sin(h) * SOFT_IRON[1] + HARD_IRON_UT[1]
        return x, y, -40.0


def angle_error(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


@pytest.mark.parametrize("chip", ["hmc5883l", "qmc5883l"])
def test_compass_heading_within_1_degree_after_calibration(chip: str) -> None:
    table = Turntable()
    bus = EmulatedSMBus()
    if chip == "hmc5883l":
        bus.attach(0x1E, HMC5883LEmulator(table.field, noise_ut=0.2, seed=1))
    else:
        bus.attach(0x0D, QMC5883LEmulator(table.field, noise_ut=0.2, seed=1, timing=CLOCK))
    compass = probe_compass(bus, timing=CLOCK)
    assert compass.chip.lower() == chip
    samples = []
    for step in range(0, 450, 5):  # a turn and a quarter, as `robotd calibrate compass` does
        table.heading_deg = step % 360
        reading = compass.read_field()
        samples.append((reading.x_ut, reading.y_ut))
    uncalibrated = []
    compass.calibration = fit_calibration(samples)
    assert compass.calibration.offset_x_ut == pytest.approx(HARD_IRON_UT[0], abs=0.5)
    assert compass.calibration.offset_y_ut == pytest.approx(HARD_IRON_UT[1], abs=0.5)
    worst = 0.0
    for step in range(0, 360, 7):
        table.heading_deg = step + 0.5
        heading = compass.read_heading(samples=8)
        assert heading is not None
        reading = compass.read_field()
        worst = max(worst, angle_error(heading, table.heading_deg))
        uncalibrated.append(angle_error(heading_deg(reading.x_ut, reading.y_ut), table.heading_deg))
    assert worst < 1.0
    assert max(uncalibrated) > 30.0  # the offset matters: without calibration it is useless


def test_hmc5883l_axis_order_and_big_endian() -> None:
    bus = EmulatedSMBus()
    bus.attach(0x1E, HMC5883LEmulator(lambda: (10.0, -20.0, 30.0)))
    compass = HMC5883L(bus)
    compass.configure()
    field = compass.read_field()
    # gain 1: 1090 LSb/gauss, 10.9 per µT; counts are whole numbers
    assert field.x_ut == pytest.approx(10.0, abs=0.1)
    assert field.y_ut == pytest.approx(-20.0, abs=0.1)
    assert field.z_ut == pytest.approx(30.0, abs=0.1)
    raw = bus.read_i2c_block_data(0x1E, 0x03, 6)
    assert raw[2:4] == list((round(30.0 * 10.9) & 0xFFFF).to_bytes(2, "big"))  # Z second


def test_qmc5883l_axis_order_little_endian() -> None:
    bus = EmulatedSMBus()
    bus.attach(0x0D, QMC5883LEmulator(lambda: (10.0, -20.0, 30.0), timing=CLOCK))
    compass = QMC5883L(bus, timing=CLOCK)
    compass.configure()
    field = compass.read_field()
    assert (field.x_ut, field.y_ut, field.z_ut) == pytest.approx((10.0, -20.0, 30.0), abs=0.05)
    raw = bus.read_i2c_block_data(0x0D, 0x00, 6)
    assert raw[0:2] == list(round(10.0 * 30).to_bytes(2, "little"))


@pytest.mark.parametrize(
    ("emulator", "address", "field"),
    [(HMC5883LEmulator, 0x1E, (300.0, 0.0, 0.0)), (QMC5883LEmulator, 0x0D, (0.0, 1200.0, 0.0))],
)
def test_compass_overflow_is_reported_not_turned_into_a_heading(
    emulator: type[HMC5883LEmulator] | type[QMC5883LEmulator],
    address: int,
    field: tuple[float, float, float],
) -> None:
    bus = EmulatedSMBus()
    bus.attach(address, emulator(lambda: field))
    compass = probe_compass(bus)
    reading = compass.read_field()
    assert reading.overflow
    assert compass.heading(reading) is None
    assert compass.overflows == 1


def test_probe_prefers_hmc_and_fails_clearly_when_nothing_answers() -> None:
    bus = EmulatedSMBus()
    with pytest.raises(SensorNotFound, match="no compass found"):
        probe_compass(bus)
    bus.attach(0x1E, HMC5883LEmulator(lambda: (1.0, 2.0, 3.0)))
    bus.attach(0x0D, QMC5883LEmulator(lambda: (1.0, 2.0, 3.0)))
    assert probe_compass(bus).chip == "HMC5883L"
    assert probe_compass(bus, chip="qmc5883l").chip == "QMC5883L"


def test_declination_and_heading_convention() -> None:
    # X forward, Y left: field along +X is north, along +Y is 90° (east of the nose).
    assert heading_deg(20.0, 0.0) == pytest.approx(0.0)
    assert heading_deg(0.0, 20.0) == pytest.approx(90.0)
    assert heading_deg(20.0, 0.0, declination_deg=-5.0) == pytest.approx(355.0)


def test_calibration_round_trips_through_a_file(tmp_path: Path) -> None:
    calibration = CompassCalibration(1.5, -2.5, 1.01, 0.99)
    path = tmp_path / "state" / "compass.json"
    atomic_write(path, json.dumps(asdict(calibration)).encode())
    assert CompassCalibration.load(path) == calibration


def test_calibration_rejects_a_partial_turn() -> None:
    samples = [
        (20 * math.cos(math.radians(a)), 20 * math.sin(math.radians(a))) for a in range(0, 180, 5)
    ]
    with pytest.raises(ValueError, match="need 270"):
        fit_calibration(samples)


def _qmc() -> tuple[QMC5883L, QMC5883LEmulator, ManualTiming, EmulatedSMBus]:
    timing = ManualTiming()
    bus = EmulatedSMBus()
    chip = QMC5883LEmulator(lambda: (10.0, -20.0, 30.0), timing=timing)
    bus.attach(0x0D, chip)
    compass = probe_compass(bus, timing=timing)
    assert isinstance(compass, QMC5883L)
    return compass, chip, timing, bus


def test_a_qmc_sample_is_read_once_and_the_next_comes_a_period_later() -> None:
    compass, chip, timing, _bus = _qmc()
    assert compass.identify() == b"\xff"  # bytes, as the HMC's b"H43"
    assert compass.poll_field() is None  # configured just now: no sample yet
    timing.sleep(0.02)  # one period at 50 Hz
    first = compass.poll_field()
    assert first is not None and chip.samples == 1
    assert compass.poll_field() is None  # the same sample is not new again
    timing.sleep(0.019)
    assert compass.poll_field() is None
    timing.sleep(0.002)
    assert compass.poll_field() is not None and chip.samples == 2


def test_read_field_waits_for_data_ready_within_its_bound() -> None:
    compass, chip, timing, _bus = _qmc()
    start = timing.now_s
    compass.read_field()
    assert 0.02 <= timing.now_s - start <= 0.02 + compass.poll_s + 1e-9
    heading_start = timing.now_s
    compass.read_heading(samples=8)  # eight new samples: eight periods
    assert chip.samples == 9
    assert timing.now_s - heading_start == pytest.approx(8 * 0.02, abs=compass.poll_s)


def test_a_skipped_qmc_sample_sets_dor_and_reading_clears_it() -> None:
    compass, _chip, timing, bus = _qmc()
    timing.sleep(0.05)  # two samples made, none read
    status = bus.read_byte_data(0x0D, 0x06)
    assert status & 0x01 and status & 0x04  # DRDY and DOR
    assert compass.poll_field() is not None
    assert bus.read_byte_data(0x0D, 0x06) & 0x05 == 0


def test_a_qmc_in_standby_times_out_instead_of_repeating_its_last_sample() -> None:
    compass, _chip, timing, bus = _qmc()
    timing.sleep(0.02)
    assert compass.poll_field() is not None
    bus.write_byte_data(0x0D, 0x09, 0x00)  # control 1: standby
    start = timing.now_s
    with pytest.raises(SensorTimeout, match="data-ready never set"):
        compass.read_field()
    assert timing.now_s - start <= compass.ready_timeout_s + compass.poll_s + 1e-9


def test_the_default_spin_reads_enough_for_a_tenth_of_a_degree() -> None:
    """The hard-iron fit is good to the noise over the root of the readings. 2.25 turns at
    the QMC5883L's 50 Hz (about 440 readings, ``robot/calibrate.py``'s default) against
    1.25 turns at 20 Hz (100, the old one), 0.3 µT of noise on a 25 µT field, 100 spins
    each (fixed seed): the offset's rms error 0.069 -> 0.040 µT (0.09° of heading at
    worst)."""
    import numpy as np

    from robot.calibrate import SAMPLE_INTERVAL_S, TURNS

    rng = np.random.default_rng(3)

    def rms_offset_error(turns: float, readings: int) -> float:
        errors = []
        for _ in range(100):
            a = rng.uniform(0, 2 * math.pi) + np.linspace(0, turns * 2 * math.pi, readings)
            x = 30 + 25 * np.cos(a) + rng.normal(0, 0.3, readings)
            y = -12 + 25 * np.sin(a) + rng.normal(0, 0.3, readings)
            c = fit_calibration(list(zip(x.tolist(), y.tolist(), strict=True)))
            errors.append(math.hypot(c.offset_x_ut - 30, c.offset_y_ut + 12))
        return float(np.sqrt(np.mean(np.square(errors))))

    # The simulated robots' spins read 100 then, 439 now (their daemons' logs).
    assert TURNS == 2.25 and SAMPLE_INTERVAL_S == 0.02
    old = rms_offset_error(1.25, 100)
    new = rms_offset_error(TURNS, 440)
    assert new < 0.05 < old, (old, new)
    assert new < 0.6 * old
