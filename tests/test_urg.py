"""The URG-04LX driver against its SCIP 2.0 emulator on a pty, through pyserial."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
import serial

from drivers.emulated.urg import UrgEmulator
from drivers.errors import SensorFault, SensorNotFound, SensorTimeout
from drivers.urg import SensorClock, Urg04lx, check_character, decode, encode

VALUES = (np.arange(682) * 7) % 5600 + 20


@pytest.fixture
def urg() -> Iterator[tuple[UrgEmulator, Urg04lx]]:
    with UrgEmulator(lambda: VALUES) as emulator:
        port = serial.Serial(emulator.port_name, 115200, timeout=0.02)
        driver = Urg04lx(port, timeout_s=0.3)
        yield emulator, driver
        port.close()


def test_encoding_round_trips_and_matches_the_manual() -> None:
    # SCIP 2.0 manual's example: 5432 mm as three characters is "1Dh".
    assert encode(5432, 3) == b"1Dh"
    assert list(decode(encode(5432, 3) + encode(20, 3), 3)) == [5432, 20]
    assert check_character(b"00") == ord("P")


def test_open_reads_the_parameters_and_a_scan_is_exact(
    urg: tuple[UrgEmulator, Urg04lx],
) -> None:
    emulator, driver = urg
    params = driver.open()
    assert (params.amin, params.amax, params.ares, params.afrt) == (44, 725, 1024, 384)
    assert (params.dmin_mm, params.dmax_mm, params.beams) == (20, 5600, 682)
    assert emulator.laser_on
    scan = driver.scan()
    np.testing.assert_array_equal(scan.values_mm, VALUES)
    assert math.degrees(scan.angles_rad[0]) == pytest.approx(-119.53, abs=0.01)
    assert math.degrees(scan.angles_rad[-1]) == pytest.approx(119.88, abs=0.01)
    assert driver.scan().timestamp_ms == scan.timestamp_ms + 100
    driver.close()
    assert not emulator.laser_on


def test_error_codes_are_not_distances(urg: tuple[UrgEmulator, Urg04lx]) -> None:
    emulator, driver = urg
    values = VALUES.copy()
    values[:10] = 0  # no return
    values[10:15] = 7  # an error code (strong reflection / ambient light)
    emulator.source = lambda: values
    driver.open()
    scan = driver.scan()
    assert scan.error_codes == 15
    assert np.all(scan.ranges_m[:15] == 0.0)
    assert scan.ranges_m[15] == pytest.approx(values[15] / 1000)


def test_check_character_failure_is_reported_and_the_next_scan_is_clean(
    urg: tuple[UrgEmulator, Urg04lx],
) -> None:
    emulator, driver = urg
    driver.open()
    emulator.corrupt_next = True
    with pytest.raises(SensorFault, match="check character wrong on the data"):
        driver.scan()
    assert driver.check_errors == 1
    np.testing.assert_array_equal(driver.scan().values_mm, VALUES)


def test_line_noise_before_a_reply_is_skipped(urg: tuple[UrgEmulator, Urg04lx]) -> None:
    emulator, driver = urg
    driver.open()
    emulator.garbage = b"\x00\xff\x13noise"
    np.testing.assert_array_equal(driver.scan().values_mm, VALUES)


def test_laser_off_status_is_named(urg: tuple[UrgEmulator, Urg04lx]) -> None:
    emulator, driver = urg
    driver.open()
    emulator.laser_on = False
    with pytest.raises(SensorFault, match="status 10"):
        driver.scan()


def test_unplugged_sensor_times_out_within_the_bound(urg: tuple[UrgEmulator, Urg04lx]) -> None:
    emulator, driver = urg
    driver.open()
    emulator.silent = True
    with pytest.raises(SensorTimeout, match="no complete reply"):
        driver.scan()
    emulator.silent = False
    np.testing.assert_array_equal(driver.scan().values_mm, VALUES)


def test_nothing_answering_at_open_is_not_found() -> None:
    with UrgEmulator() as emulator:
        emulator.silent = True
        port = serial.Serial(emulator.port_name, 115200, timeout=0.02)
        with pytest.raises(SensorNotFound, match=r"nothing answers SCIP2\.0"):
            Urg04lx(port, timeout_s=0.1).open()
        port.close()


def test_the_scan_stamp_is_the_emulated_sensors_clock() -> None:
    """With a clock, the emulator stamps each scan with the sensor's time when it took it
    (24-bit milliseconds, wrapping as the sensor's counter does)."""
    now = [16_777.0]  # 1 ms short of the wrap
    with UrgEmulator(lambda: VALUES, clock=lambda: now[0]) as emulator:
        port = serial.Serial(emulator.port_name, 115200, timeout=0.02)
        driver = Urg04lx(port, timeout_s=0.3)
        driver.open()
        assert driver.scan().timestamp_ms == 16_777_000
        now[0] = 16_777.3
        assert driver.scan().timestamp_ms == 84  # 16,777,300 on a 24-bit counter
        port.close()


def test_a_scan_is_placed_at_its_own_time_not_at_its_replys() -> None:
    """The sensor's clock runs 1,000 s behind the host's; replies come 5-60 ms after their
    scans (the turn to finish, the transfer). Once the window holds the quickest reply,
    each scan is placed when it was taken, late by that reply's 5 ms only (where its reply
    was up to 60 ms), never after its reply, and the 24-bit counter's wrap (every 4.7
    hours) does not move it."""
    rng = np.random.default_rng(0)
    clock = SensorClock(window=50)
    offset_ns = 1_000 * 1_000_000_000
    errors = []
    taken_ms = SensorClock.WRAP_MS - 3_000  # the counter wraps 3 s in
    for i in range(200):
        taken_ms += 100
        delay_ns = 5_000_000 if i % 20 == 0 else int(rng.uniform(5e6, 60e6))
        received_ns = taken_ms * 1_000_000 + offset_ns + delay_ns
        host = clock.host_ns(taken_ms % SensorClock.WRAP_MS, received_ns)
        assert host <= received_ns
        if i >= 1:
            errors.append(abs(host - (taken_ms * 1_000_000 + offset_ns)))
    assert max(errors[20:]) == 5_000_000, max(errors[20:])


@pytest.mark.parametrize("last_ms", [5_000_000, 12_000_000])
def test_a_restarted_sensor_starts_its_clock_over(last_ms: int) -> None:
    """The counter goes back to 0 (the sensor restarted): from 83 minutes or from 3.3 hours
    (which reads like a wrap), the old delays no longer hold, and are dropped."""
    clock = SensorClock()
    clock.host_ns(last_ms, 9_000_000_000_000)
    assert clock.host_ns(last_ms + 100, 9_000_100_000_000) == 9_000_100_000_000
    assert clock.host_ns(200, 9_000_200_000_000) == 9_000_200_000_000
