"""What several test files share: the command line of the real daemon process."""

from __future__ import annotations

import sys
from pathlib import Path


def robotd(config: Path, *args: str) -> list[str]:
    """``python -m robot.cli --config CONFIG ARGS...``: robotd as a separate process."""
    return [sys.executable, "-m", "robot.cli", "--config", str(config), *args]
