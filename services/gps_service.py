"""The GPS service: fixes from the receiver, and the anchor of the local frame.

The first valid fix (or a configured origin) anchors the local frame: the anchor is the
geodetic position of the local origin (the robot's start position), found by stepping back
from the fix by the robot's local position at the time of the fix. Without a fix the
outputs stay in local coordinates and say so; never 0, 0.
"""

from __future__ import annotations

import asyncio
import logging
from collections import deque

import numpy as np

from drivers.errors import SensorError
from drivers.gps import GpsFix, GpsReceiver
from services.geo import GeoAnchor, enu_to_geodetic
from services.pose import PoseService
from services.recording import NullRecorder, RawRecorder
from services.workers import DeviceWorker

#: Fixes kept in memory (one a second from a usual receiver: the last hour).
RECENT_FIXES = 3600

log = logging.getLogger("robotd.gps")


class GpsService:
    def __init__(
        self,
        receiver: GpsReceiver | None,
        worker: DeviceWorker,
        pose: PoseService,
        *,
        origin: GeoAnchor | None = None,
        poll_s: float = 0.1,
    ) -> None:
        self.receiver = receiver
        self.worker = worker
        self.pose = pose
        self.anchor = origin
        self.anchor_source = "configured origin" if origin else ""
        #: The latest fixes (one a second: the last hour); ``fix_count`` counts them all.
        self.fixes: deque[GpsFix] = deque(maxlen=RECENT_FIXES)
        self.fix_count = 0
        self.poll_s = poll_s
        self.recorder: RawRecorder = NullRecorder()

    @property
    def has_fix(self) -> bool:
        return bool(self.fixes)

    def fixes_since(self, count: int) -> list[GpsFix]:
        """The fixes after the first ``count`` (those still kept)."""
        new = min(self.fix_count - count, len(self.fixes))
        return list(self.fixes)[len(self.fixes) - new :] if new > 0 else []

    def _anchor_from(self, fix: GpsFix) -> GeoAnchor:
        here = self.pose.latest()
        lat, lon, alt = enu_to_geodetic(
            GeoAnchor(fix.latitude_deg, fix.longitude_deg, fix.altitude_m or 0.0),
            np.array([[-here.x_m, -here.y_m, 0.0]]),
        )
        return GeoAnchor(float(lat[0]), float(lon[0]), float(alt[0]))

    async def run(self) -> None:
        if self.receiver is None:
            return
        receiver = self.receiver
        while True:
            try:
                fixes = await self.worker.call(receiver.poll)
            except SensorError as exc:
                log.warning("gps read failed error=%s", exc)
                fixes = []
            except OSError as exc:
                log.error("gps port failed error=%s", exc)
                return
            if receiver.last_chunk:
                stamp = int(asyncio.get_running_loop().time() * 1e9)
                # latin-1 keeps every byte, garbage included, as one character.
                self.recorder.record(
                    "/raw/nmea", stamp, {"data": receiver.last_chunk.decode("latin-1")}
                )
            for fix in fixes:
                self.fixes.append(fix)
                self.fix_count += 1
                if self.anchor is None:
                    self.anchor = self._anchor_from(fix)
                    self.anchor_source = "first fix"
                    self.recorder.record(
                        "/gps/anchor",
                        int(asyncio.get_running_loop().time() * 1e9),
                        {
                            "latitude_deg": self.anchor.latitude_deg,
                            "longitude_deg": self.anchor.longitude_deg,
                            "altitude_m": self.anchor.altitude_m,
                            "source": self.anchor_source,
                        },
                    )
                    log.info(
                        "gps anchor lat=%.7f lon=%.7f sats=%s hdop=%s",
                        self.anchor.latitude_deg,
                        self.anchor.longitude_deg,
                        fix.satellites,
                        fix.hdop,
                    )
            await asyncio.sleep(self.poll_s)
