"""The point store: every final sweep step of the mission, in order, one per (station, step).

The sweep hands each step here once it is final (:meth:`PointStore.emit`). A step measured
again after a LIDAR outage replaces its failed first try; failed steps are kept (the outputs
skip them, the counts say how many). Measured points go to the live stream in small
batches. Once a finished mission's outputs are written the cloud can be let go
(:meth:`release`): the counts stay, the memory does not.
"""

from __future__ import annotations

import logging
import struct
from typing import Protocol

from services.export import distance_colours
from services.messages import SweepPoint
from services.recording import NullRecorder, RawRecorder

log = logging.getLogger("robotd.daemon")

#: Colour scale of the cloud: 0 m blue .. this many metres red.
COLOUR_RANGE_M = 8.0
#: A batch goes to the viewers at this many points or this long after the last one.
BATCH_POINTS = 20
BATCH_NS = 10_000_000


#: One point of the live cloud: x, y, z float32 (m), red, green, blue, alpha uint8.
CLOUD_POINT = struct.Struct("<fffBBBB")


def packed(point: SweepPoint) -> bytes:
    """A measured point as the live stream carries it, coloured by its distance."""
    ((r, g, b),) = distance_colours([point.range_m], COLOUR_RANGE_M)
    return CLOUD_POINT.pack(point.x_m, point.y_m, point.z_m, int(r), int(g), int(b), 255)


class PointSink(Protocol):
    """Where batches of points go live (:class:`services.stream.LiveStream`)."""

    def publish_points(self, data: bytes, stamp_ns: int) -> None: ...


class PointStore:
    """The mission's steps, deduplicated, counted, and streamed in batches."""

    def __init__(self) -> None:
        self.points: list[SweepPoint] = []
        #: Steps with a range, and steps without (kept when the cloud itself is released).
        self.points_ok = 0
        self.steps_failed = 0
        self.recorder: RawRecorder = NullRecorder()
        self.stream: PointSink | None = None
        #: Set once the cloud is released: nothing more to write.
        self.released = False
        self._index: dict[tuple[int, int], int] = {}
        #: The points not yet streamed, and the same packed.
        self._batch: list[SweepPoint] = []
        self._batch_data = bytearray()
        self._last_flush_ns = 0
        #: The measured points so far, packed as the live cloud carries them (x, y, z
        #: float32, red, green, blue, alpha uint8), and a counter that moves when it grows.
        self.cloud = bytearray()
        self.cloud_version = 0

    async def emit(self, point: SweepPoint) -> None:
        """A final step from the sweep (async: the sweep awaits its sink)."""
        self.add(point)

    def add(self, point: SweepPoint) -> None:
        """Keep a final step: counted, logged if it failed, streamed in a batch if not."""
        self.recorder.record(
            "/sweep/emit",
            point.stamp_ns,
            {"station": point.station, "step": point.step, "attempt": point.attempt},
        )
        # A step measured again (after a LIDAR outage) replaces its failed first try.
        key = (point.station, point.step)
        if key in self._index:
            replaced = self.points[self._index[key]]
            self._count(replaced, -1)
            self.points[self._index[key]] = point
            if replaced.ok:  # rare: a measured step measured again; the cloud is rebuilt
                self.cloud = bytearray(b"".join(packed(p) for p in self.points if p.ok))
                self.cloud_version += 1
        else:
            self._index[key] = len(self.points)
            self.points.append(point)
        self._count(point, +1)
        if not point.ok:
            log.warning(
                "step failed station=%d step=%d pan=%g tilt=%g reason=%s",
                point.station,
                point.step,
                point.pan_deg,
                point.tilt_deg,
                point.failed,
            )
            return
        data = packed(point)
        self.cloud += data
        self.cloud_version += 1
        self._batch.append(point)
        self._batch_data += data
        # Batches keep the viewer's load low at high rates; at a sweep's usual pace every
        # point goes out at once.
        if len(self._batch) >= BATCH_POINTS or point.stamp_ns - self._last_flush_ns >= BATCH_NS:
            self.flush()

    def _count(self, point: SweepPoint, sign: int) -> None:
        if point.ok:
            self.points_ok += sign
        else:
            self.steps_failed += sign

    def flush(self) -> None:
        """Send the points not yet streamed."""
        if self.stream is not None and self._batch:
            # Stamped with the oldest point: a viewer's latency counts from it.
            self.stream.publish_points(bytes(self._batch_data), self._batch[0].stamp_ns)
        if self._batch:
            self._last_flush_ns = self._batch[-1].stamp_ns
        self._batch = []
        self._batch_data = bytearray()

    def release(self) -> None:
        """The mission is done and written: let its points go (the counts stay)."""
        self.released = True
        self.points = []
        self._index.clear()
        self.cloud = bytearray()
