"""An emulated I2C bus with smbus2's ``SMBus`` methods, and a register-device base.

Each smbus2 call is mapped onto the I2C transactions it really makes on a Linux host, so a
device emulator can tell a plain read (START, addr+R, ..., STOP) from one that follows a
repeated start (what ``read_byte_data``, ``read_i2c_block_data`` and a multi-message
``i2c_rdwr`` send). Devices that do not support repeated starts, such as the LIDAR-Lite
v3, can then answer the way the real part does on a Raspberry Pi: with zeros.

Faults are injected per transaction, before the device sees anything (the address byte is
not acknowledged): ``nack_probability`` raises errno 121 (EREMOTEIO), ``eio_probability``
errno 5 (EIO). An address with no device attached always NACKs. ``injected`` counts what
was injected, so a test can compare it with what a driver counted.
"""

from __future__ import annotations

import ctypes
import errno
import random
import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Self

from smbus2.smbus2 import I2C_M_RD

#: Every one-byte write's payload, made once (the LIDAR's pointer writes are most of them).
_BYTE = [bytes([value]) for value in range(256)]


def nack() -> OSError:
    """The error the kernel raises when an address or byte is not acknowledged."""
    return OSError(errno.EREMOTEIO, "Remote I/O error")


class I2CDevice:
    """Base for an emulated I2C target with a register pointer and 256 one-byte registers.

    Subclasses override :meth:`on_register_write`, :meth:`on_register_read` and may
    refuse transactions (raise :func:`nack`) by overriding :meth:`check_ready`.
    """

    #: Bit 7 of the register byte asks for auto-increment (LIDAR-Lite convention);
    #: devices that always auto-increment set ``always_auto_increment``.
    auto_increment_bit: int | None = None
    always_auto_increment = True
    #: Whether a read after a repeated start works (most chips: yes; the LIDAR-Lite v3: no).
    supports_repeated_start = True

    def __init__(self) -> None:
        self.registers = bytearray(256)
        self.pointer = 0
        self._increment = self.always_auto_increment
        #: Reads that came after a repeated start (a driver that should not use them did).
        self.repeated_start_reads = 0

    # -- hooks
    def check_ready(self) -> None:
        """Raise :func:`nack` if the device cannot answer right now."""

    def on_register_write(self, register: int, value: int) -> None:
        self.registers[register] = value

    def on_register_read(self, register: int) -> int:
        return self.registers[register]

    def next_register(self, register: int) -> int:
        return (register + 1) & 0xFF

    # -- transactions
    def write(self, data: bytes) -> None:
        """One write transaction: the first byte sets the pointer, the rest are data."""
        self.check_ready()
        if not data:
            return
        pointer = data[0]
        if self.auto_increment_bit is not None:
            self._increment = self.always_auto_increment or bool(pointer & self.auto_increment_bit)
            pointer &= ~self.auto_increment_bit & 0xFF
        self.pointer = pointer
        for value in data[1:]:
            self.on_register_write(self.pointer, value)
            if self._increment:
                self.pointer = self.next_register(self.pointer)

    def read(self, length: int, *, repeated_start: bool = False) -> bytes:
        """One read transaction of ``length`` bytes from the pointer."""
        self.check_ready()
        if repeated_start and not self.supports_repeated_start:
            self.repeated_start_reads += 1
            return bytes(length)
        out = bytearray()
        for _ in range(length):
            out.append(self.on_register_read(self.pointer) & 0xFF)
            if self._increment:
                self.pointer = self.next_register(self.pointer)
        return bytes(out)


@dataclass
class BusFaults:
    """Fault injection for an :class:`EmulatedSMBus`.

    :param nack_probability: chance that a transaction is not acknowledged (errno 121).
    :param eio_probability: chance that a transaction fails with a bus error (errno 5).
    :param addresses: only these addresses get faults; None means every address.
    :param seed: seed of the fault generator, so a test is repeatable.
    """

    nack_probability: float = 0.0
    eio_probability: float = 0.0
    addresses: frozenset[int] | None = None
    seed: int = 0


class EmulatedSMBus:
    """A stand-in for ``smbus2.SMBus`` that routes transactions to :class:`I2CDevice` objects.

    Thread-safe in the way a kernel bus is: one transaction at a time.
    """

    def __init__(self, faults: BusFaults | None = None, *, bus_number: int = 1) -> None:
        self.bus_number = bus_number
        self.devices: dict[int, I2CDevice] = {}
        self.faults = faults or BusFaults()
        self._rng = random.Random(self.faults.seed)
        self._faulty = bool(self.faults.nack_probability or self.faults.eio_probability)
        self._lock = threading.Lock()
        #: Faults injected so far, by errno.
        self.injected: Counter[int] = Counter()
        #: Transactions by address (including failed ones).
        self.transactions: Counter[int] = Counter()
        #: Called before each transaction; a test can block here to wedge the bus.
        self.before_transaction: Callable[[int], None] | None = None
        self.closed = False

    def attach(self, address: int, device: I2CDevice) -> None:
        self.devices[address] = device

    def detach(self, address: int) -> I2CDevice | None:
        return self.devices.pop(address, None)

    def set_faults(self, faults: BusFaults) -> None:
        self.faults = faults
        self._rng = random.Random(faults.seed)
        self._faulty = bool(faults.nack_probability or faults.eio_probability)

    # -- context manager, as smbus2's SMBus
    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.closed = True

    def _device(self, address: int) -> I2CDevice:
        if self.closed:
            raise OSError(errno.EBADF, "Bad file descriptor")
        hook = self.before_transaction
        if hook is not None:
            hook(address)
        self.transactions[address] += 1
        faults = self.faults
        if self._faulty and (faults.addresses is None or address in faults.addresses):
            roll = self._rng.random()
            if roll < faults.nack_probability:
                self.injected[errno.EREMOTEIO] += 1
                raise nack()
            if roll < faults.nack_probability + faults.eio_probability:
                self.injected[errno.EIO] += 1
                raise OSError(errno.EIO, "Input/output error")
        device = self.devices.get(address)
        if device is None:
            raise nack()
        return device

    # -- smbus2 methods, each mapped onto the transactions it makes
    def write_quick(self, i2c_addr: int, force: bool | None = None) -> None:
        with self._lock:
            self._device(i2c_addr).write(b"")

    def write_byte(self, i2c_addr: int, value: int, force: bool | None = None) -> None:
        with self._lock:
            self._device(i2c_addr).write(_BYTE[value & 0xFF])

    def read_byte(self, i2c_addr: int, force: bool | None = None) -> int:
        with self._lock:
            return self._device(i2c_addr).read(1)[0]

    def write_byte_data(
        self, i2c_addr: int, register: int, value: int, force: bool | None = None
    ) -> None:
        with self._lock:
            self._device(i2c_addr).write(bytes([register & 0xFF, value & 0xFF]))

    def read_byte_data(self, i2c_addr: int, register: int, force: bool | None = None) -> int:
        with self._lock:
            device = self._device(i2c_addr)
            device.write(bytes([register & 0xFF]))
            return device.read(1, repeated_start=True)[0]

    def read_word_data(self, i2c_addr: int, register: int, force: bool | None = None) -> int:
        with self._lock:
            device = self._device(i2c_addr)
            device.write(bytes([register & 0xFF]))
            low, high = device.read(2, repeated_start=True)
            return low | (high << 8)

    def read_i2c_block_data(
        self, i2c_addr: int, register: int, length: int, force: bool | None = None
    ) -> list[int]:
        if length > 32:
            raise ValueError("Desired block length over 32 bytes")
        with self._lock:
            device = self._device(i2c_addr)
            device.write(bytes([register & 0xFF]))
            return list(device.read(length, repeated_start=True))

    def write_i2c_block_data(
        self, i2c_addr: int, register: int, data: list[int], force: bool | None = None
    ) -> None:
        if len(data) > 32:
            raise ValueError("Data length cannot exceed 32 bytes")
        with self._lock:
            self._device(i2c_addr).write(bytes([register & 0xFF, *[d & 0xFF for d in data]]))

    def i2c_rdwr(self, *i2c_msgs: Any) -> None:
        """Messages in one call are joined by repeated starts, as the kernel does."""
        with self._lock:
            for index, msg in enumerate(i2c_msgs):
                device = self._device(msg.addr)
                if msg.flags & I2C_M_RD:
                    data = device.read(msg.len, repeated_start=index > 0)
                    ctypes.memmove(msg.buf, data, msg.len)
                else:
                    device.write(bytes(msg))
