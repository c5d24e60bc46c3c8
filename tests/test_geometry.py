"""Açıkel & Gökçen Eq. 5-10 with known geometry, round trips, and the local tangent plane."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.geo import (
    WGS84_A,
    WGS84_E2,
    GeoAnchor,
    enu_to_geodetic,
    geodetic_to_ecef,
    geodetic_to_enu,
)
from services.geometry import (
    HeadGeometry,
    cartesian_to_spherical,
    heading_to_yaw_rad,
    robot_frame_points,
    robot_to_world,
    spherical_to_cartesian,
    world_to_robot,
    yaw_to_heading_deg,
)


def test_equations_5_to_8_known_points() -> None:
    points = spherical_to_cartesian(
        [2.0, 2.0, 2.0, 3.0], [0.0, 90.0, 0.0, 45.0], [0.0, 0.0, 90.0, 30.0]
    )
    c = 3.0 * math.cos(math.radians(30))
    expected = [
        [2, 0, 0],
        [0, 2, 0],
        [0, 0, 2],
        [c * math.cos(math.radians(45)), c * math.sin(math.radians(45)), 1.5],
    ]
    assert points == pytest.approx(np.array(expected), abs=1e-12)


def test_spherical_round_trip() -> None:
    rng = np.random.default_rng(1)
    d = rng.uniform(0.1, 40, 500)
    pan = rng.uniform(-179, 179, 500)
    tilt = rng.uniform(-89, 89, 500)
    back = cartesian_to_spherical(spherical_to_cartesian(d, pan, tilt))
    for got, want in zip(back, (d, pan, tilt), strict=True):
        assert got == pytest.approx(want, abs=1e-9)


def test_mounting_offsets() -> None:
    head = HeadGeometry(pan_axis_m=(0.10, 0.0, 0.30), tilt_axis_m=(0.0, 0.05), lidar_m=(0.02, 0.01))
    # Level, straight ahead: the beam starts 2 cm ahead of the tilt axis and 1 cm above it.
    assert robot_frame_points([1.0], [0.0], [0.0], head)[0] == pytest.approx(
        [0.10 + 1.02, 0.0, 0.36]
    )
    # Panned left 90°: forward offsets turn to +y.
    assert robot_frame_points([1.0], [90.0], [0.0], head)[0] == pytest.approx([0.10, 1.02, 0.36])
    # Tilted straight up: the lidar's 1 cm "up" offset now points backwards.
    assert robot_frame_points([1.0], [0.0], [90.0], head)[0] == pytest.approx(
        [0.10 - 0.01, 0.0, 0.35 + 1.02]
    )
    # Zero offsets are exactly Eq. 5-8.
    d, pan, tilt = [1.5, 2.5], [10.0, -30.0], [5.0, 20.0]
    assert robot_frame_points(d, pan, tilt) == pytest.approx(spherical_to_cartesian(d, pan, tilt))


def test_equations_9_and_10_pose_transform_and_inverse() -> None:
    p = np.array([[1.0, 0.0, 0.5]])
    world = robot_to_world(p, 2.0, 3.0, math.pi / 2)
    assert world[0] == pytest.approx([2.0, 4.0, 0.5])
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(100, 3))
    yaw = 0.7
    assert world_to_robot(robot_to_world(pts, -1.0, 5.0, yaw), -1.0, 5.0, yaw) == pytest.approx(pts)
    # Per-point poses, vectorised.
    many = robot_to_world(np.tile(p, (3, 1)), [0, 1, 2], [0, 0, 0], [0, math.pi, math.pi / 2])
    assert many == pytest.approx(np.array([[1, 0, 0.5], [0, 0, 0.5], [2, 1, 0.5]]), abs=1e-12)


def test_heading_and_yaw_conventions() -> None:
    assert heading_to_yaw_rad(90.0) == pytest.approx(0.0)  # facing east
    assert heading_to_yaw_rad(0.0) == pytest.approx(math.pi / 2)  # facing north
    assert yaw_to_heading_deg(math.pi) == pytest.approx(270.0)


def test_ecef_known_points() -> None:
    assert geodetic_to_ecef(0.0, 0.0, 0.0) == pytest.approx([WGS84_A, 0.0, 0.0])
    b = WGS84_A * math.sqrt(1 - WGS84_E2)
    assert geodetic_to_ecef(90.0, 0.0, 0.0) == pytest.approx([0.0, 0.0, b], abs=1e-6)


def test_local_tangent_plane_against_radii_of_curvature() -> None:
    anchor = GeoAnchor(39.8910, 32.7820, 938.0)
    lat = math.radians(anchor.latitude_deg)
    meridian = WGS84_A * (1 - WGS84_E2) / (1 - WGS84_E2 * math.sin(lat) ** 2) ** 1.5
    normal = WGS84_A / math.sqrt(1 - WGS84_E2 * math.sin(lat) ** 2)
    d = 1e-4  # degrees: about 11 m
    north = geodetic_to_enu(
        anchor, anchor.latitude_deg + d, anchor.longitude_deg, anchor.altitude_m
    )
    east = geodetic_to_enu(anchor, anchor.latitude_deg, anchor.longitude_deg + d, anchor.altitude_m)
    assert north[1] == pytest.approx((meridian + 938.0) * math.radians(d), rel=1e-6)
    assert abs(north[0]) < 1e-6
    assert east[0] == pytest.approx((normal + 938.0) * math.cos(lat) * math.radians(d), rel=1e-6)
    up = geodetic_to_enu(anchor, anchor.latitude_deg, anchor.longitude_deg, 948.0)
    assert up == pytest.approx([0.0, 0.0, 10.0], abs=1e-6)


def test_local_tangent_plane_round_trip_over_the_40_m_yard() -> None:
    anchor = GeoAnchor(-33.8568, 151.2153, 5.0)
    enu = np.array([[20.0, -20.0, 1.0], [-20.0, 20.0, 0.0], [0.3, 0.4, -0.2]])
    lat, lon, alt = enu_to_geodetic(anchor, enu)
    assert geodetic_to_enu(anchor, lat, lon, alt) == pytest.approx(enu, abs=1e-6)
    assert lat[0] < anchor.latitude_deg and lon[0] > anchor.longitude_deg


def test_the_single_point_path_equals_the_vectorised_one() -> None:
    from services.geometry import world_point

    head = HeadGeometry(
        pan_axis_m=(0.05, 0.01, 0.25), tilt_axis_m=(0.01, 0.04), lidar_m=(0.02, 0.015)
    )
    rng = np.random.default_rng(4)
    for d, pan, tilt, x, y, yaw in zip(
        rng.uniform(0.1, 40, 50), rng.uniform(-90, 90, 50), rng.uniform(-45, 45, 50),
        rng.normal(size=50), rng.normal(size=50), rng.uniform(-3, 3, 50), strict=True,
    ):  # fmt: skip
        vectorised = robot_to_world(robot_frame_points([d], [pan], [tilt], head), x, y, yaw)[0]
        assert world_point(d, pan, tilt, head, x, y, yaw) == pytest.approx(
            tuple(vectorised), abs=1e-12
        )
