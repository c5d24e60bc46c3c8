"""HC-SR04 with bounded edge timing, on mock pins that echo like the sensor."""

from __future__ import annotations

import asyncio
import statistics
import threading

import pytest
from gpiozero.pins.mock import MockFactory

from drivers.emulated.gpio import EchoTriggerPin
from drivers.emulated.timing import ManualTiming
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
    """On the wall clock and real threads, as on the robot. The echo thread's scheduling
    adds to the pulse (a millisecond of a loaded machine is 17 cm), so this checks the range
    roughly, by the median of five readings (one read behind a busy moment was 1.70 m, in
    a CI run beside two other simulations); the next test checks it exactly on simulated
    time."""
    us = sensor(pin_factory, 1.20)
    readings = [us.read().distance_m for _ in range(5)]
    assert all(r is not None for r in readings), readings
    assert statistics.median(r for r in readings if r is not None) == pytest.approx(1.20, abs=0.3)
    us.close()


def test_ultrasonic_distance_is_exact_on_simulated_time() -> None:
    """The same driver on the simulator's pins (edges stamped by its clock): no scheduling
    in the way, so the range is the echo's to the micrometre."""
    from robot.sim.robot import SimPinFactory

    timing = ManualTiming()
    factory = SimPinFactory(timing)
    echo = factory.pin(25)
    factory.pin(24, pin_class=EchoTriggerPin, echo_pin=echo, range_at=lambda: 1.2, synchronous=True)
    us = Ultrasonic(
        "front", 24, 25, timeout_s=0.06, cycle_s=0.0, timing=timing, pin_factory=factory
    )
    reading = us.read()
    assert reading.distance_m == pytest.approx(1.20, abs=1e-6)
    us.close()
    factory.reset()


def unplugged(pin_factory: MockFactory, timing: ManualTiming) -> Ultrasonic:
    """A sensor whose echo wire is not connected, on ``timing``."""
    pin_factory.pin(25)
    pin_factory.pin(24, pin_class=EchoTriggerPin, echo_pin=None, range_at=lambda: 1.0)
    return Ultrasonic("front", 24, 25, timeout_s=0.06, cycle_s=0.0, timing=timing)


def test_ultrasonic_unplugged_gives_no_reading_within_its_bound(
    pin_factory: MockFactory,
) -> None:
    timing = ManualTiming()
    us = unplugged(pin_factory, timing)
    reading = us.read()
    assert reading.reason == "no echo"
    assert timing.now_s <= 0.06 + 1e-9  # the rising edge's wait is the whole bound
    us.close()


class _HeldTiming(ManualTiming):
    """Edge waits that return (with no edge) only when the test lets them."""

    def __init__(self) -> None:
        super().__init__()
        self.waiting = threading.Event()
        self.release = threading.Event()

    def wait(self, event: threading.Event, timeout: float) -> bool:
        self.waiting.set()
        self.release.wait(10.0)
        return super().wait(event, timeout)


def test_a_read_in_its_worker_thread_leaves_the_event_loop_running(
    pin_factory: MockFactory,
) -> None:
    timing = _HeldTiming()
    us = unplugged(pin_factory, timing)

    async def scenario() -> tuple[int, str]:
        read = asyncio.ensure_future(asyncio.to_thread(us.read))
        await asyncio.to_thread(timing.waiting.wait, 10.0)
        ticks = 0
        for _ in range(5):  # the loop runs while the sensor waits for its echo
            await asyncio.sleep(0)
            ticks += 1
        assert not read.done()
        timing.release.set()
        return ticks, (await read).reason

    ticks, reason = asyncio.run(scenario())
    assert (ticks, reason) == (5, "no echo")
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
