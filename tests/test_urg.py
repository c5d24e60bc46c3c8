"""The URG-04LX driver against its SCIP 2.0 emulator on a pty, through pyserial."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
import serial

from drivers.emulated.urg import UrgEmulator
from drivers.errors import SensorFault, SensorNotFound, SensorTimeout
from drivers.urg import Urg04lx, check_character, decode, encode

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
