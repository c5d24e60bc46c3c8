"""The Foxglove messages robotd builds from its own values, for the live stream (and, as
the same bytes, the fleet link): timestamps, planar poses, packed point clouds."""

from __future__ import annotations

import math

from foxglove.messages import (
    PackedElementField,
    PackedElementFieldNumericType,
    PointCloud,
    Pose,
    Quaternion,
    Timestamp,
    Vector3,
)

from services.points import CLOUD_POINT


def timestamp(ns: int) -> Timestamp:
    """A foxglove Timestamp of ``ns`` (Unix epoch nanoseconds)."""
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` radians about z."""
    return 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)


def planar_pose(x_m: float, y_m: float, yaw_rad: float) -> Pose:
    """A foxglove Pose on the floor: (x, y) metres, turned ``yaw_rad`` about z."""
    return Pose(position=Vector3(x=x_m, y=y_m, z=0.0), orientation=yaw_rotation(yaw_rad))


def yaw_rotation(yaw: float) -> Quaternion:
    """The foxglove Quaternion of :func:`yaw_quaternion`."""
    x, y, z, w = yaw_quaternion(yaw)
    return Quaternion(x=x, y=y, z=z, w=w)


def packed_cloud(data: bytes, stamp_ns: int) -> PointCloud:
    """A foxglove.PointCloud of points packed as :data:`services.points.CLOUD_POINT`."""
    u8, f32 = PackedElementFieldNumericType.Uint8, PackedElementFieldNumericType.Float32
    fields = [
        PackedElementField(name="x", offset=0, type=f32),
        PackedElementField(name="y", offset=4, type=f32),
        PackedElementField(name="z", offset=8, type=f32),
        PackedElementField(name="red", offset=12, type=u8),
        PackedElementField(name="green", offset=13, type=u8),
        PackedElementField(name="blue", offset=14, type=u8),
        PackedElementField(name="alpha", offset=15, type=u8),
    ]
    return PointCloud(
        timestamp=timestamp(stamp_ns),
        frame_id="world",
        pose=Pose(position=Vector3(x=0, y=0, z=0), orientation=Quaternion(x=0, y=0, z=0, w=1)),
        point_stride=CLOUD_POINT.size,
        fields=fields,
        data=data,
    )
