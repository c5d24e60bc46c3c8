"""GPS receiver over a serial port: NMEA 0183 sentences to validated fixes.

Wiring (u-blox NEO-6M class module): VCC 3.3-5 V, GND, module TX to the Pi's RXD (GPIO15,
pin 10), module RX to TXD (GPIO14, pin 8). Use ``/dev/serial0``, disable the serial login
console (raspi-config: Interface Options, Serial Port: login shell No, hardware Yes) and,
on a Pi 3/4, move Bluetooth off the PL011 (``dtoverlay=disable-bt``) so the port's baud
rate does not follow the core clock. Default 9600 8N1, one fix per second.

:class:`NmeaDecoder` is pure: raw byte chunks in, :class:`GpsFix` out, and counters of
what was rejected and why. It handles what real ports deliver: boot garbage before ``$``,
non-ASCII bytes from a wrong baud rate, u-blox UBX binary mixed in, sentences truncated or
glued together, bad checksums, and
NMEA 4.1 RMC sentences whose nav-status field makes pynmea2 call a good fix invalid.
Nothing is raised to the caller.

A fix is output only when the receiver says it is valid: GGA fix quality 1-5 (GPS, DGPS,
PPS, RTK fixed/float) with latitude and longitude present, and only when every field is
possible on this planet (:func:`implausible`): a sentence with a valid checksum can still
carry satellites ``inf``, latitude 95 or HDOP -5, and each such fix is dropped and counted
as ``implausible_<field>``. Empty position fields never
become 0, 0 (pynmea2 returns 0.0 for them). Sentences that carry a position must have a
checksum. RMC contributes date, speed and course to the GGA fix of the same second; a
receiver that sends RMC but no GGA gets fixes from RMC (status A, mode not N), each one
second late, because only the next RMC shows that no GGA was coming.
"""

from __future__ import annotations

import datetime as dt
import logging
import math
import time
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import pynmea2

from drivers.bus import SerialPort

log = logging.getLogger("robotd.gps")

KNOTS_TO_M_S = 1852.0 / 3600.0
#: NMEA's limit is 82 bytes; some receivers exceed it, none doubles it.
MAX_SENTENCE_BYTES = 164
POSITION_SENTENCES = frozenset({"GGA", "RMC", "GLL", "GNS"})
GOOD_GGA_QUALITY = frozenset({1, 2, 3, 4, 5})


@dataclass(frozen=True)
class GpsFix:
    """A valid position fix. Angles in degrees (south and west negative), altitude in
    metres above mean sea level, speed in m/s, course in degrees from true north."""

    time_utc: dt.time
    date_utc: dt.date | None
    latitude_deg: float
    longitude_deg: float
    altitude_m: float | None
    quality: int
    satellites: int | None
    hdop: float | None
    speed_m_s: float | None
    course_deg: float | None
    talker: str
    received_ns: int = 0


class NmeaDecoder:
    """Incremental NMEA framer and validator.

    Feed it raw chunks with :meth:`feed`; it returns the fixes completed by that chunk.
    ``counters`` counts sentences by outcome: ``sentences`` (framed), ``fixes``,
    ``garbage_bytes``, ``non_ascii``, ``truncated``, ``too_long``, ``bad_checksum``,
    ``no_checksum``, ``parse_error``, ``unknown_type``, ``no_fix``, ``bad_field``, and
    ``implausible_<field>`` for a fix with an impossible value.
    """

    def __init__(self) -> None:
        self._buffer = bytearray()
        self._in_sentence = False
        self.counters: Counter[str] = Counter()
        self._rmc: pynmea2.RMC | None = None
        self._gga_seen = False
        self._held_rmc_fix: GpsFix | None = None

    def feed(self, chunk: bytes, received_ns: int = 0) -> list[GpsFix]:
        fixes: list[GpsFix] = []
        for byte in chunk:
            if byte == 0x24:  # '$' starts a sentence, even in the middle of another
                if self._in_sentence and self._buffer:
                    self.counters["truncated"] += 1
                self._buffer = bytearray(b"$")
                self._in_sentence = True
            elif not self._in_sentence:
                if byte not in (0x0D, 0x0A):
                    self.counters["garbage_bytes"] += 1
            elif byte in (0x0D, 0x0A):
                line = bytes(self._buffer)
                self._buffer.clear()
                self._in_sentence = False
                fix = self._sentence(line, received_ns)
                if fix is not None:
                    fixes.append(fix)
            elif len(self._buffer) >= MAX_SENTENCE_BYTES:
                self.counters["too_long"] += 1
                self._buffer.clear()
                self._in_sentence = False
            else:
                self._buffer.append(byte)
        return fixes

    def _sentence(self, line: bytes, received_ns: int) -> GpsFix | None:
        self.counters["sentences"] += 1
        if any(b > 0x7E or b < 0x20 for b in line):
            self.counters["non_ascii"] += 1
            return None
        text = line.decode("ascii")
        kind = text[3:6] if len(text) >= 6 else ""
        has_checksum = len(text) > 3 and text[-3] == "*"
        if kind in POSITION_SENTENCES and not has_checksum:
            self.counters["no_checksum"] += 1
            return None
        try:
            sentence = pynmea2.parse(text, check=has_checksum)
        except pynmea2.ChecksumError:
            self.counters["bad_checksum"] += 1
            return None
        except pynmea2.SentenceTypeError:
            self.counters["unknown_type"] += 1
            return None
        except Exception:  # any other class a third-party parser raises on a bad line
            self.counters["parse_error"] += 1
            return None
        try:
            if isinstance(sentence, pynmea2.GGA):
                self._gga_seen = True
                fix = self._from_gga(sentence, received_ns)
            elif isinstance(sentence, pynmea2.RMC):
                fix = self._from_rmc(sentence, received_ns)
            else:
                return None
        except Exception:
            # pynmea2 converts lazily: a malformed field fails here, as ValueError ("4807"
            # for ddmm.mmmm), OverflowError (satellites "1e400"), TypeError or others.
            self.counters["bad_field"] += 1
            return None
        return self._accepted(fix)

    def _accepted(self, fix: GpsFix | None) -> GpsFix | None:
        """``fix`` if every field is possible (counted as a fix), else None (counted by the
        field that is not)."""
        if fix is None:
            return None
        problem = implausible(fix)
        if problem:
            self.counters[f"implausible_{problem}"] += 1
            return None
        self.counters["fixes"] += 1
        return fix

    def _from_gga(self, gga: pynmea2.GGA, received_ns: int) -> GpsFix | None:
        quality = gga.gps_qual if isinstance(gga.gps_qual, int) else 0
        if quality not in GOOD_GGA_QUALITY or not gga.lat or not gga.lon or gga.timestamp is None:
            self.counters["no_fix"] += 1
            return None
        rmc = self._rmc
        same_second = rmc is not None and _same_time(rmc.timestamp, gga.timestamp)
        fix = GpsFix(
            time_utc=_naive_time(gga.timestamp),
            date_utc=rmc.datestamp if same_second and rmc is not None else None,
            latitude_deg=float(gga.latitude),
            longitude_deg=float(gga.longitude),
            altitude_m=_float(gga.altitude),
            quality=quality,
            satellites=_int(gga.num_sats),
            hdop=_float(gga.horizontal_dil),
            speed_m_s=_speed(rmc) if same_second else None,
            course_deg=_float(rmc.true_course) if same_second and rmc is not None else None,
            talker=gga.talker,
            received_ns=received_ns,
        )
        return fix

    def _from_rmc(self, rmc: pynmea2.RMC, received_ns: int) -> GpsFix | None:
        # An RMC-only fix is held until the next RMC: if a GGA of the same second arrives
        # meanwhile, that GGA carries the fix (with altitude) and the held one is dropped.
        held, self._held_rmc_fix = self._held_rmc_fix, None
        # pynmea2's RMC.is_valid also demands nav_status S/C/U, which u-blox NMEA 4.1
        # receivers never send (pynmea2#162): judge status and FAA mode ourselves.
        mode = getattr(rmc, "mode_indicator", "") or ""
        valid = rmc.status == "A" and mode != "N" and bool(rmc.lat) and bool(rmc.lon)
        if not valid or rmc.timestamp is None:
            self._rmc = None
            self.counters["no_fix"] += 1
            return self._release(held)
        self._rmc = rmc
        if not self._gga_seen:
            self._held_rmc_fix = GpsFix(
                time_utc=_naive_time(rmc.timestamp),
                date_utc=rmc.datestamp,
                latitude_deg=float(rmc.latitude),
                longitude_deg=float(rmc.longitude),
                altitude_m=None,
                quality=1,
                satellites=None,
                hdop=None,
                speed_m_s=_speed(rmc),
                course_deg=_float(rmc.true_course),
                talker=rmc.talker,
                received_ns=received_ns,
            )
        return self._release(held)

    def _release(self, held: GpsFix | None) -> GpsFix | None:
        if held is not None and not self._gga_seen:
            return held
        return None

    def flush(self) -> list[GpsFix]:
        """End of stream: the fix held back from an RMC-only receiver, if any."""
        held, self._held_rmc_fix = self._held_rmc_fix, None
        fix = self._accepted(self._release(held))
        return [fix] if fix is not None else []


def decode_fixes(chunks: Iterable[bytes]) -> Iterator[GpsFix]:
    """The valid fixes in a stream of raw byte chunks (see :class:`NmeaDecoder`)."""
    decoder = NmeaDecoder()
    for chunk in chunks:
        yield from decoder.feed(chunk)
    yield from decoder.flush()


class GpsReceiver:
    """Reads a serial port (a pyserial ``Serial`` opened with a finite ``timeout``).

    :meth:`poll` blocks for at most the port's timeout and returns the fixes completed.
    ``last_sentence_ns`` tells whether the receiver talks at all, fix or not.
    """

    def __init__(self, port: SerialPort) -> None:
        self._port = port
        self.decoder = NmeaDecoder()
        self.last_sentence_ns = 0
        #: The raw bytes of the last poll, as received (for the recording).
        self.last_chunk = b""

    @property
    def port(self) -> SerialPort:
        """The serial port read (``port.port`` is its device name)."""
        return self._port

    def poll(self) -> list[GpsFix]:
        waiting = self._port.in_waiting
        chunk = self._port.read(max(1, min(waiting, 4096)))
        self.last_chunk = chunk
        if not chunk:
            return []
        now = time.monotonic_ns()
        before = self.decoder.counters["sentences"]
        fixes = self.decoder.feed(chunk, now)
        if self.decoder.counters["sentences"] != before:
            self.last_sentence_ns = now
        return fixes

    def close(self) -> None:
        self._port.close()


def _same_time(a: dt.time | None, b: dt.time | None) -> bool:
    return a is not None and b is not None and _naive_time(a) == _naive_time(b)


def _naive_time(value: dt.time) -> dt.time:
    # pynmea2 1.19 returns tz-aware UTC times; comparing them with naive ones raises.
    return value.replace(tzinfo=None)


#: What a fix may hold. Altitude: the Dead Sea shore to a high-altitude balloon's ceiling;
#: HDOP: NMEA's field holds up to 99.99; satellites: a two-digit field (multi-constellation
#: receivers report up to about 40); speed: faster than any ground robot can be is a
#: glitch; dates: the years a two-digit NMEA year maps to that GPS has existed in.
LIMITS = {
    "latitude": (-90.0, 90.0),
    "longitude": (-180.0, 180.0),
    "altitude": (-500.0, 50_000.0),
    "hdop": (0.0, 99.99),
    "satellites": (0, 99),
    "speed": (0.0, 100.0),
    "course": (0.0, 360.0),
}
FIRST_YEAR, LAST_YEAR = 1980, 2079


def implausible(fix: GpsFix) -> str:
    """The first field of ``fix`` that no real fix can hold ("" when all are possible)."""
    for name, value in (
        ("latitude", fix.latitude_deg),
        ("longitude", fix.longitude_deg),
        ("altitude", fix.altitude_m),
        ("hdop", fix.hdop),
        ("satellites", fix.satellites),
        ("speed", fix.speed_m_s),
        ("course", fix.course_deg),
    ):
        lo, hi = LIMITS[name]
        # "not inside" so that NaN, which compares false with everything, is caught (and
        # infinity is outside every range).
        if value is not None and not (lo <= value <= hi):
            return name
    if fix.date_utc is not None and not FIRST_YEAR <= fix.date_utc.year <= LAST_YEAR:
        return "date"
    return ""


def _float(value: object) -> float | None:
    if value in (None, ""):
        return None
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None


def _int(value: object) -> int | None:
    """A count field; NaN and infinity are kept out by raising (the fix is a bad field)."""
    number = _float(value)
    if number is None:
        return None
    if not math.isfinite(number) or number != int(number):
        raise ValueError(f"not a whole number: {value!r}")
    return int(number)


def _speed(rmc: pynmea2.RMC | None) -> float | None:
    if rmc is None:
        return None
    knots = _float(rmc.spd_over_grnd)
    return None if knots is None else knots * KNOTS_TO_M_S
