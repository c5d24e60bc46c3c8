"""The bus seams the drivers depend on, as structural types.

A real ``smbus2.SMBus`` satisfies :class:`I2CBus`; so does
:class:`drivers.emulated.smbus.EmulatedSMBus`. A real ``serial.Serial`` satisfies
:class:`SerialPort`; so does a pty opened with pyserial in the tests.
"""

from __future__ import annotations

from typing import Any, Protocol


class I2CBus(Protocol):
    """The subset of smbus2's ``SMBus`` that robotd's drivers use."""

    def write_byte(self, i2c_addr: int, value: int) -> None: ...

    def read_byte(self, i2c_addr: int) -> int: ...

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None: ...

    def read_byte_data(self, i2c_addr: int, register: int) -> int: ...

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]: ...

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: list[int]) -> None: ...

    def i2c_rdwr(self, *i2c_msgs: Any) -> None: ...


class SerialPort(Protocol):
    """The subset of pyserial's ``Serial`` that robotd's drivers use."""

    @property
    def in_waiting(self) -> int: ...

    def read(self, size: int = 1) -> bytes: ...

    def write(self, data: bytes) -> int | None: ...

    def close(self) -> None: ...
