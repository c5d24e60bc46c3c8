"""HC-SR04 with bounded edge timing, on mock pins that echo like the sensor."""

from __future__ import annotations

import asyncio
import time

import pytest
from gpiozero.pins.mock import MockFactory

from drivers.emulated.gpio import EchoTriggerPin
from drivers.ultrasonic import Ultrasonic


def sensor(
    pin_factory: MockFactory, distance: float | None, *, plugged: bool = True, stuck: bool = False
) -> Ultrasonic:
    echo = pin_factory.pin(25)
    pin_factory.pin(
        24,
        pin_class=EchoTriggerPin,
        echo_pin=echo if plugged else None,
        range_at=lambda: distance,
        stuck_high=stuck,
    )
    return Ultrasonic("front", 24, 25, timeout_s=0.06, cycle_s=0.0)


def test_ultrasonic_measures_the_echo(pin_factory: MockFactory) -> None:
    us = sensor(pin_factory, 1.20)
    reading = us.read()
    assert reading.distance_m is not None
    # Thread scheduling adds a little to the echo pulse of the mock pin.
    assert reading.distance_m == pytest.approx(1.20, abs=0.08)
    us.close()


def test_ultrasonic_unplugged_gives_no_reading_within_bound_without_blocking_the_loop(
    pin_factory: MockFactory,
) -> None:
    us = sensor(pin_factory, 1.0, plugged=False)

    async def scenario() -> tuple[float, int, str]:
        ticks = 0
        stop = asyncio.Event()

        async def ticker() -> None:
            nonlocal ticks
            while not stop.is_set():
                ticks += 1
                await asyncio.sleep(0.005)

        task = asyncio.create_task(ticker())
        start = time.monotonic()
        reading = await asyncio.to_thread(us.read)
        elapsed = time.monotonic() - start
        stop.set()
        await task
        return elapsed, ticks, reading.reason

    elapsed, ticks, reason = asyncio.run(scenario())
    assert reason == "no echo"
    assert elapsed < 0.06 + 0.05
    assert ticks >= 5  # the loop kept running while the sensor waited
    us.close()


def test_ultrasonic_out_of_range_and_stuck_echo(pin_factory: MockFactory) -> None:
    far = sensor(pin_factory, 6.0)
    assert far.read().reason in ("out of range", "echo too long")
    far.close()
    pin_factory.reset()
    stuck = sensor(pin_factory, 1.0, stuck=True)
    stuck.read()
    assert stuck.read().reason == "echo stuck high"
    stuck.close()
