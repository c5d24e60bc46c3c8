"""GPS: NMEA through a real pty opened by pyserial, down to exactly the valid fixes."""

from __future__ import annotations

import datetime as dt
import time

import pytest
import serial

from drivers.emulated.nmea import NmeaPty, boot_garbage, corrupt_checksum, gga, rmc, ubx_packet
from drivers.gps import GpsFix, GpsReceiver, NmeaDecoder, decode_fixes

T0 = dt.datetime(2026, 12, 13, 6, 0, 0, tzinfo=dt.UTC)
ORIGIN = (39.891000, 32.782000)


def second(n: int) -> dt.datetime:
    return T0 + dt.timedelta(seconds=n)


def assert_positions(fixes: list[GpsFix], expected: list[tuple[float, float]]) -> None:
    got = [(f.latitude_deg, f.longitude_deg) for f in fixes]
    assert len(got) == len(expected), got
    for (lat, lon), (elat, elon) in zip(got, expected, strict=True):
        assert lat == pytest.approx(elat, abs=1e-7)
        assert lon == pytest.approx(elon, abs=1e-7)


def fixture_stream() -> tuple[bytes, list[tuple[float, float]]]:
    """A receiver's first seconds after power-up, and the fixes it really reported."""
    good: list[tuple[float, float]] = []
    out = bytearray()
    out += boot_garbage(200, seed=3)  # misframed bytes at power-up
    out += b"$GPTXT,01,01,02,u-blox ag - www.u-blox.com*50\r\n"
    out += b"$GPGGA,,,,,,0,00,99.99,,,,,,*48\r\n"  # u-blox no-fix GGA: empty fields
    out += b"$GPRMC,,V,,,,,,,,,,N*53\r\n"
    out += gga(second(1), None, None)  # no fix, our formatter
    out += ubx_packet()  # binary UBX mixed in
    for n in range(2, 8):
        lat, lon = ORIGIN[0] + n * 1e-5, ORIGIN[1] - n * 1e-5
        r = rmc(second(n), lat, lon, speed_knots=1.0, course_deg=45.0, nav_status="V")  # NMEA 4.1
        g = gga(second(n), lat, lon, 938.0 + n)
        if n == 3:
            g = corrupt_checksum(g)  # bad checksum: dropped
        elif n == 4:
            out += r
            out += g[:30]  # truncated, then the next sentence glued on
            out += gga(second(n), lat, lon, 938.0 + n)
            good.append((lat, lon))
            continue
        elif n == 5:
            g = g[: g.index(b"*")] + b"\r\n"  # position sentence without checksum: dropped
        elif n == 6:
            g = g.replace(b"$", b"$\xff", 1)  # a non-ASCII byte from noise: dropped
        else:
            good.append((lat, lon))
        out += r + g
    out += b"$GNGGA,120000.00,0000.00000,N,00000.00000,E,0,00,99.99,,,,,,*" + b"7A\r\n"
    return bytes(out), good


def test_decoder_gives_exactly_the_valid_fixes_and_counts_the_rest() -> None:
    stream, good = fixture_stream()
    decoder = NmeaDecoder()
    fixes: list[GpsFix] = []
    for i in range(0, len(stream), 37):  # arbitrary chunking, as a UART delivers
        fixes += decoder.feed(stream[i : i + 37])
    assert_positions(fixes, good)
    c = decoder.counters
    assert c["fixes"] == len(good) == 3
    assert c["bad_checksum"] >= 2  # the corrupted GGA, and the hand-typed last line
    assert c["no_checksum"] == 1
    assert c["non_ascii"] == 1
    assert c["truncated"] >= 1
    assert c["garbage_bytes"] >= 200
    assert c["no_fix"] >= 3
    first = fixes[0]
    assert first.altitude_m == pytest.approx(940.0)
    assert first.date_utc == dt.date(2026, 12, 13)  # from the RMC of the same second
    assert first.speed_m_s == pytest.approx(1852.0 / 3600.0, rel=1e-3)
    assert first.course_deg == pytest.approx(45.0)
    assert first.quality == 1
    assert first.satellites == 8


def test_no_fix_never_becomes_zero_zero() -> None:
    lines = [
        b"$GPGGA,,,,,,0,00,99.99,,,,,,*48\r\n",
        b"$GPRMC,,V,,,,,,,,,,N*53\r\n",
        gga(second(1), None, None, quality=1),
    ]
    assert list(decode_fixes(lines)) == []


def test_rmc_only_receiver_still_gives_fixes() -> None:
    fixes = list(decode_fixes([rmc(second(n), 48.1173, 11.5167, speed_knots=22.4) for n in (1, 2)]))
    assert len(fixes) == 2
    assert fixes[0].latitude_deg == pytest.approx(48.1173)
    assert fixes[0].altitude_m is None


def test_gpsd_example_sentences_decode() -> None:
    fixes = list(
        decode_fixes(
            [
                b"$GNRMC,001031.00,A,4404.13993,N,12118.86023,W,0.146,,100117,,,A*7B\r\n",
                b"$GNGGA,001043.00,4404.14036,N,12118.85961,W,1,12,0.98,1113.0,M,-21.3,M*47\r\n",
            ]
        )
    )
    assert len(fixes) == 1
    fix = fixes[0]
    assert fix.latitude_deg == pytest.approx(44.0690060)
    assert fix.longitude_deg == pytest.approx(-121.3143268)
    assert fix.altitude_m == pytest.approx(1113.0)
    assert fix.satellites == 12
    assert fix.hdop == pytest.approx(0.98)


def test_fixture_through_a_real_pty_with_pyserial() -> None:
    stream, good = fixture_stream()
    with NmeaPty() as pty:
        port = serial.Serial(pty.port_name, 9600, timeout=0.05)
        receiver = GpsReceiver(port)
        pty.write(stream)
        fixes: list[GpsFix] = []
        deadline = time.monotonic() + 5.0
        while len(fixes) < len(good) and time.monotonic() < deadline:
            fixes += receiver.poll()
        # Drain what is left, so the counters see the whole stream.
        for _ in range(5):
            fixes += receiver.poll()
        receiver.close()
    assert_positions(fixes, good)
    assert receiver.last_sentence_ns > 0
    assert receiver.decoder.counters["bad_checksum"] >= 2


@pytest.mark.timeout(10)  # a poll that blocked on the silent port would hang here
def test_silent_port_poll_returns_within_its_timeout() -> None:
    with NmeaPty() as pty:
        port = serial.Serial(pty.port_name, 9600, timeout=0.1)
        receiver = GpsReceiver(port)
        assert receiver.poll() == []
        receiver.close()
