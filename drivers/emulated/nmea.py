"""An NMEA 0183 source on a pseudo-terminal that pyserial opens like a real GPS port.

``NmeaPty`` opens a pty pair; ``port_name`` (``/dev/pts/N``) is what the code under test
gives to ``serial.Serial``. Sentences written to the master side arrive on the port with
the same framing, buffering and timeouts as a UART. Open the serial
side before writing: pyserial puts the terminal in raw mode when it opens it.

:func:`gga` and :func:`rmc` format sentences with correct checksums from a position, so the
simulator can talk like a receiver; the fault helpers make what real ports deliver.
"""

from __future__ import annotations

import datetime as dt
import os
import random

from pynmea2 import NMEASentence

from drivers.emulated.pty import PtyDevice


def checksum(body: str) -> str:
    """Two hex digits: XOR of every character between '$' and '*'."""
    return f"{NMEASentence.checksum(body):02X}"


def sentence(body: str) -> bytes:
    """``$body*CS\\r\\n`` as bytes."""
    return f"${body}*{checksum(body)}\r\n".encode("ascii")


def _lat(value: float) -> tuple[str, str]:
    hemisphere = "N" if value >= 0 else "S"
    value = abs(value)
    degrees = int(value)
    return f"{degrees:02d}{(value - degrees) * 60:08.5f}", hemisphere


def _lon(value: float) -> tuple[str, str]:
    hemisphere = "E" if value >= 0 else "W"
    value = abs(value)
    degrees = int(value)
    return f"{degrees:03d}{(value - degrees) * 60:08.5f}", hemisphere


def gga(
    when: dt.datetime,
    latitude_deg: float | None,
    longitude_deg: float | None,
    altitude_m: float = 0.0,
    *,
    quality: int = 1,
    satellites: int = 8,
    hdop: float = 0.9,
    talker: str = "GN",
) -> bytes:
    """A GGA sentence; no position (``None``) gives the empty-field no-fix form."""
    hhmmss = when.strftime("%H%M%S") + f".{when.microsecond // 10000:02d}"
    if latitude_deg is None or longitude_deg is None:
        return sentence(f"{talker}GGA,{hhmmss},,,,,0,00,99.99,,,,,,")
    lat, ns = _lat(latitude_deg)
    lon, ew = _lon(longitude_deg)
    return sentence(
        f"{talker}GGA,{hhmmss},{lat},{ns},{lon},{ew},{quality},{satellites:02d},{hdop:.2f},"
        f"{altitude_m:.1f},M,0.0,M,,"
    )


def rmc(
    when: dt.datetime,
    latitude_deg: float | None,
    longitude_deg: float | None,
    *,
    speed_knots: float = 0.0,
    course_deg: float | None = None,
    nav_status: str | None = None,
    talker: str = "GN",
) -> bytes:
    """An RMC sentence; ``nav_status`` adds the NMEA 4.1 field 13 (u-blox sends 'V')."""
    hhmmss = when.strftime("%H%M%S") + f".{when.microsecond // 10000:02d}"
    date = when.strftime("%d%m%y")
    tail = "" if nav_status is None else f",{nav_status}"
    if latitude_deg is None or longitude_deg is None:
        return sentence(f"{talker}RMC,{hhmmss},V,,,,,,,{date},,,N{tail}")
    lat, ns = _lat(latitude_deg)
    lon, ew = _lon(longitude_deg)
    course = "" if course_deg is None else f"{course_deg:.1f}"
    return sentence(
        f"{talker}RMC,{hhmmss},A,{lat},{ns},{lon},{ew},{speed_knots:.3f},{course},{date},,,A{tail}"
    )


def corrupt_checksum(line: bytes) -> bytes:
    """The same sentence with a wrong checksum."""
    body, _, _ = line.rstrip(b"\r\n").rpartition(b"*")
    good = int(line.rstrip(b"\r\n")[-2:], 16)
    return body + b"*" + f"{good ^ 0x5A:02X}".encode() + b"\r\n"


def boot_garbage(length: int = 64, seed: int = 0) -> bytes:
    """Misframed bytes like a UART right after power-up (no '$' in them)."""
    rng = random.Random(seed)
    return bytes(rng.choice([b for b in range(256) if b != 0x24]) for _ in range(length))


def ubx_packet(class_id: int = 0x01, message_id: int = 0x07, payload: bytes = b"\x00" * 8) -> bytes:
    """A u-blox UBX binary frame (sync 0xB5 0x62, class, id, length, payload, Fletcher CRC)."""
    body = bytes([class_id, message_id]) + len(payload).to_bytes(2, "little") + payload
    a = b = 0
    for byte in body:
        a = (a + byte) & 0xFF
        b = (b + a) & 0xFF
    return b"\xb5\x62" + body + bytes([a, b])


class NmeaPty(PtyDevice):
    """A pty pair; write to it with :meth:`write`, open :attr:`port_name` with pyserial."""

    def __init__(self, *, blocking: bool = True) -> None:
        #: With blocking=False a write that finds the pty full drops the data (counted in
        #: ``dropped``), like a UART whose reader is not keeping up.
        super().__init__(blocking=blocking)
        self.dropped = 0
        self.written = 0

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                sent = os.write(self.master_fd, view)
            except BlockingIOError:
                self.dropped += len(view)
                return
            view = view[sent:]
            self.written += sent
