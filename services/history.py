"""Bounded histories for a daemon that runs for days.

A per-reading history that only grows fills a 1 GB Pi within a day. What robotd keeps for
the whole run (the mapper's trajectory, its timings) is a :class:`Thinned` series: a fixed
number of rows that always spans the whole run, its resolution halving each time it fills.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np


class Thinned:
    """Rows of ``width`` floats, at most ``capacity`` of them, covering the whole run.

    Every row is kept until ``capacity`` is reached; then every other row is dropped and
    from then on only every 2nd row appended is kept (every 4th after the next time, ...).
    Rows read back as Python floats, exactly as appended.
    """

    def __init__(self, width: int, capacity: int = 100_000) -> None:
        if capacity < 2:
            raise ValueError("capacity must be at least 2")
        self.width = width
        self.capacity = capacity
        # Written through at once: the bound is paid when the series is made, not page by
        # page over the hours it takes to fill (which a soak would read as growth).
        self._rows = np.zeros((capacity, width), dtype=np.float64)
        self._rows.fill(0.0)
        self._count = 0
        self._stride = 1
        self._offered = 0

    def __len__(self) -> int:
        return self._count

    @property
    def stride(self) -> int:
        """1 while every row is kept; 2, 4, ... after each thinning."""
        return self._stride

    def append(self, *row: float) -> None:
        keep = self._offered % self._stride == 0
        self._offered += 1
        if not keep:
            return
        if self._count == self.capacity:
            half = self._rows[::2].copy()
            self._count = len(half)
            self._rows[: self._count] = half
            self._stride *= 2
            if (self._offered - 1) % self._stride != 0:
                return
        self._rows[self._count] = row
        self._count += 1

    def array(self) -> np.ndarray[Any, np.dtype[np.float64]]:
        """A copy of the rows kept, (N, width)."""
        return self._rows[: self._count].copy()

    def rows(self) -> list[tuple[float, ...]]:
        return [tuple(r) for r in self._rows[: self._count].tolist()]

    def __iter__(self) -> Iterator[tuple[float, ...]]:
        return iter(self.rows())

    def __getitem__(self, index: int) -> tuple[float, ...]:
        if not -self._count <= index < self._count:
            raise IndexError(index)
        return tuple(self._rows[index % self._count].tolist())
