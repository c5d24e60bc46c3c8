"""Drivers: one module per part on the robot, each thin, synchronous and given its bus.

Nothing here opens ``/dev/...`` by itself: :mod:`robot.hardware` builds the real buses
(smbus2 ``SMBus``, pyserial ``Serial``, a gpiozero pin factory, an OpenCV capture) or the
emulated ones in :mod:`drivers.emulated` and hands them in.
"""

from drivers.errors import (
    BusError,
    SensorError,
    SensorFault,
    SensorNotFound,
    SensorTimeout,
    ServoLimitError,
)

__all__ = [
    "BusError",
    "SensorError",
    "SensorFault",
    "SensorNotFound",
    "SensorTimeout",
    "ServoLimitError",
]
