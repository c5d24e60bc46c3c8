"""The Foxglove messages robotd builds from its own values, for the live stream (and, as
the same bytes, the fleet link): timestamps, planar poses, packed point clouds."""

from __future__ import annotations

import math
from functools import cache
from typing import Any

import numpy as np
from foxglove.messages import (
    Grid,
    PackedElementField,
    PackedElementFieldNumericType,
    PointCloud,
    Pose,
    Quaternion,
    Timestamp,
    Vector2,
    Vector3,
)

from services.points import CLOUD_POINT


def timestamp(ns: int) -> Timestamp:
    """A foxglove Timestamp of ``ns`` (Unix epoch nanoseconds)."""
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` radians about z."""
    return 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)


def quaternion_yaw(q: Any) -> float:
    """The yaw (radians about z) of a quaternion with fields x, y, z, w: the inverse of
    :func:`yaw_quaternion` for a rotation about z."""
    return math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))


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


def occupancy_grid(
    cells: np.ndarray,
    origin: tuple[float, float],
    resolution_m: float,
    stamp_ns: int,
    frame_id: str = "world",
) -> Grid:
    """A foxglove.Grid of occupancy percent (uint8 0-100, 255 unknown; row 0 south), its
    cell (0, 0) corner at ``origin`` (metres, in ``frame_id``)."""
    data = np.ascontiguousarray(cells, dtype=np.uint8)
    cols = data.shape[1]
    return Grid(
        timestamp=timestamp(stamp_ns),
        frame_id=frame_id,
        pose=planar_pose(origin[0], origin[1], 0.0),
        column_count=cols,
        cell_size=Vector2(x=resolution_m, y=resolution_m),
        row_stride=cols,
        cell_stride=1,
        fields=[
            PackedElementField(name="occupancy", offset=0, type=PackedElementFieldNumericType.Uint8)
        ],
        data=data.tobytes(),
    )


@cache
def message_class(kind: str) -> Any:
    """The protobuf class of ``foxglove.<kind>`` (e.g. ``"Grid"``), from the schema that
    foxglove-sdk ships: for decoding what robotd itself encoded."""
    import foxglove.messages
    from google.protobuf import descriptor_pb2, message_factory

    schema = getattr(foxglove.messages, kind).get_schema()
    files = descriptor_pb2.FileDescriptorSet.FromString(schema.data).file
    return message_factory.GetMessages(files)[schema.name]
