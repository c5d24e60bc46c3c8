"""Shared fixtures: a fresh gpiozero MockFactory per test, restored afterwards."""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from pathlib import Path

import pytest
from gpiozero import Device
from gpiozero.pins.mock import MockFactory

from drivers.emulated.gpio import mock_factory


@pytest.fixture
def pin_factory() -> Iterator[MockFactory]:
    """A PWM-capable MockFactory installed as gpiozero's default, as gpiozero's own tests do."""
    saved = Device.pin_factory
    factory = mock_factory()
    Device.pin_factory = factory
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # PWMSoftwareFallback and friends: expected off a Pi
        try:
            yield factory
        finally:
            factory.reset()
            Device.pin_factory = saved


@pytest.fixture
def state_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Keep calibration files of the emulated robot out of the user's home; returns the
    emulated robot's state directory."""
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    monkeypatch.delenv("STATE_DIRECTORY", raising=False)
    return tmp_path / "state" / "robotd" / "emulated"
