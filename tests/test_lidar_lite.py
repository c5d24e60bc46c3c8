"""LIDAR-Lite v3 driver against its register-level emulator, faults included."""

from __future__ import annotations

import errno
from typing import Any

import pytest

from drivers.emulated.lidar_lite import LidarLiteEmulator
from drivers.emulated.smbus import BusFaults, EmulatedSMBus
from drivers.emulated.timing import ManualTiming
from drivers.errors import SensorError, SensorNotFound, SensorTimeout
from drivers.lidar_lite import (
    ACQ_CONFIG_REG,
    CMD_MEASURE_BIAS,
    CMD_MEASURE_NO_BIAS,
    PRESETS,
    SIG_COUNT_VAL,
    THRESHOLD_BYPASS,
    LidarLiteV3,
    ReadingProblem,
)


def make(
    range_m: float | None = 2.5, faults: BusFaults | None = None, **emulator: Any
) -> tuple[LidarLiteV3, LidarLiteEmulator, EmulatedSMBus]:
    bus = EmulatedSMBus(faults)
    device = LidarLiteEmulator(lambda: range_m, **emulator)
    bus.attach(0x62, device)
    driver = LidarLiteV3(bus, write_settle_s=0.0, poll_interval_s=0.0, backoff_s=0.0)
    return driver, device, bus


def test_lidar_distance_in_metres_exact_without_noise() -> None:
    driver, _, _ = make(3.47, noise=False)
    reading = driver.measure()
    assert reading.ok
    assert reading.distance_m == pytest.approx(3.47)
    assert reading.status & 0x20  # healthy
    assert reading.signal_strength > 0


def test_lidar_distances_follow_the_target_with_sensor_noise() -> None:
    distances = iter([0.5, 1.0, 4.9, 12.0, 35.0])
    bus = EmulatedSMBus()
    device = LidarLiteEmulator(lambda: next(distances), seed=7)
    bus.attach(0x62, device)
    driver = LidarLiteV3(bus, write_settle_s=0.0, poll_interval_s=0.0)
    for truth in (0.5, 1.0, 4.9, 12.0, 35.0):
        got = driver.measure().distance_m
        assert got is not None
        # 4 sigma of the v3's noise (1.25 cm below 5 m, 5 cm beyond) plus the 1 cm step.
        assert abs(got - truth) <= (0.06 if truth < 5 else 0.21)


def test_lidar_bias_correction_on_measurements_1_101_201() -> None:
    driver, device, _ = make()
    for _ in range(250):
        driver.measure()
    biased = [i + 1 for i, cmd in enumerate(device.commands) if cmd == CMD_MEASURE_BIAS]
    assert biased == [1, 101, 201]
    assert device.commands.count(CMD_MEASURE_NO_BIAS) == 247


def test_lidar_never_uses_a_combined_read_and_a_combined_read_gets_zeros() -> None:
    driver, device, bus = make(2.0, noise=False)
    assert driver.measure().distance_m == pytest.approx(2.0)
    assert device.repeated_start_reads == 0
    # What a driver using read_i2c_block_data / read_byte_data would get on a Pi:
    assert bus.read_i2c_block_data(0x62, 0x8F, 2) == [0, 0]
    assert bus.read_byte_data(0x62, 0x01) == 0
    assert device.repeated_start_reads == 2


def test_lidar_with_5_percent_nack_and_2_percent_eio_never_raises_and_counts_match() -> None:
    faults = BusFaults(nack_probability=0.05, eio_probability=0.02, seed=11)
    driver, _, bus = make(4.0, faults)
    readings = [driver.measure() for _ in range(1000)]
    assert len(readings) == 1000
    for r in readings:
        assert r.ok or r.reason.startswith("bus error")
    assert sum(r.ok for r in readings) >= 990
    assert bus.injected[errno.EREMOTEIO] > 0
    assert bus.injected[errno.EIO] > 0
    assert driver.bus_errors == bus.injected
    failed = sum(not r.ok for r in readings)
    assert sum(driver.failures.values()) == failed


def test_lidar_gives_up_after_bounded_retries_and_counts_consecutive_failures() -> None:
    faults = BusFaults(nack_probability=1.0)
    driver, _, bus = make(1.0, faults)
    for expected in (1, 2, 3):
        reading = driver.measure()
        assert not reading.ok
        assert reading.reason == "bus error errno=121"
        assert driver.consecutive_failures == expected
    assert bus.injected[errno.EREMOTEIO] == 3 * (driver.retries + 1)
    bus.set_faults(BusFaults())
    assert driver.measure().ok
    assert driver.consecutive_failures == 0


def _on_manual_time(**emulator: Any) -> tuple[LidarLiteV3, LidarLiteEmulator, ManualTiming]:
    """Driver and emulator on one manual clock: the driver's polls and sleeps move it."""
    timing = ManualTiming()
    bus = EmulatedSMBus()
    device = LidarLiteEmulator(lambda: 2.5, timing=timing, **emulator)
    bus.attach(0x62, device)
    driver = LidarLiteV3(bus, write_settle_s=0.0, backoff_s=0.0, timing=timing)
    return driver, device, timing


def test_lidar_stuck_busy_bit_raises_sensor_timeout_within_its_bound() -> None:
    driver, _, timing = _on_manual_time(stuck_busy=True)
    driver.busy_timeout_s = 0.05
    with pytest.raises(SensorTimeout) as caught:
        driver.measure()
    # It gave up once the bound had passed, one poll interval later at most.
    assert 0.05 <= timing.now_s <= 0.05 + driver.poll_interval_s + 1e-9
    assert isinstance(caught.value, TimeoutError)
    assert isinstance(caught.value, SensorError)
    assert caught.value.retryable


def test_lidar_waits_for_the_acquisition_busy_period() -> None:
    driver, _, timing = _on_manual_time(acquisition_time_s=0.01)
    assert driver.measure().ok
    assert 0.01 <= timing.now_s <= 0.01 + driver.poll_interval_s + 1e-9


def test_lidar_health_bit_clear_gives_no_distance_with_reason() -> None:
    driver, _, _ = make(unhealthy=True)
    reading = driver.measure()
    assert reading.distance_m is None
    assert reading.reason == "not healthy"


def test_lidar_no_target_reports_invalid_signal() -> None:
    driver, _, _ = make(None)
    reading = driver.measure()
    assert reading.distance_m is None
    assert reading.reason == "invalid signal"
    assert reading.status & 0x08


def test_lidar_process_error_bit_is_reported() -> None:
    driver, _, _ = make(process_error=True)
    reading = driver.measure()
    assert reading.problem is ReadingProblem.PROCESS_ERROR
    assert reading.reason == "process error"


def test_lidar_presets_are_written_by_name() -> None:
    driver, device, _ = make()
    driver.configure("short_range_high_speed")
    preset = PRESETS["short_range_high_speed"]
    assert device.registers[SIG_COUNT_VAL] == preset.sig_count_val == 0x1D
    assert device.registers[ACQ_CONFIG_REG] == preset.acq_config
    driver.configure("low_sensitivity")
    assert device.registers[THRESHOLD_BYPASS] == 0xB0
    with pytest.raises(ValueError, match="unknown LIDAR-Lite preset"):
        driver.configure("turbo")


def test_lidar_reset_tolerates_its_own_nack_and_waits_22_ms() -> None:
    timing = ManualTiming()
    driver, device, _ = make(timing=timing)
    driver.timing = timing
    driver.configure("max_range")
    driver.reset()
    assert timing.now_s == pytest.approx(0.022)
    assert device.registers[SIG_COUNT_VAL] == 0x80  # defaults restored
    assert driver.measure().ok  # answering again after the 22 ms


def test_lidar_absent_is_sensor_not_found_and_power_up_delay_recovers() -> None:
    timing = ManualTiming()
    bus = EmulatedSMBus()
    driver = LidarLiteV3(bus, write_settle_s=0.0, backoff_s=0.0, timing=timing)
    with pytest.raises(SensorNotFound) as caught:
        driver.unit_id()
    assert isinstance(caught.value, LookupError)
    device = LidarLiteEmulator(lambda: 1.0, power_up_delay_s=0.05, timing=timing)
    bus.attach(0x62, device)
    assert not driver.measure().ok
    timing.sleep(0.06)
    assert driver.unit_id() == device.unit_id
    assert driver.measure().ok


def test_lidar_rejects_bad_arguments() -> None:
    bus = EmulatedSMBus()
    with pytest.raises(ValueError, match="address"):
        LidarLiteV3(bus, 0x90)
    with pytest.raises(ValueError, match="preset"):
        LidarLiteV3(bus, preset="fast")
