"""An emulated SD card that fills up: the ``recording.disk_full`` fault."""

from __future__ import annotations

import errno
import os
from pathlib import Path
from typing import Any


def enospc_opener(limit_bytes: int) -> Any:
    """A file opener whose files fail with ENOSPC after ``limit_bytes`` (tests, faults)."""

    class _Full:
        def __init__(self, path: Path) -> None:
            self._f = open(path, "xb")  # noqa: SIM115
            self._written = 0

        def write(self, data: bytes) -> int:
            if self._written + len(data) > limit_bytes:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            self._written += len(data)
            return self._f.write(data)

        def tell(self) -> int:
            return self._f.tell()

        def flush(self) -> None:
            self._f.flush()

        def fileno(self) -> int:
            return self._f.fileno()

        def close(self) -> None:
            self._f.close()

    return _Full
