"""Outputs a user expects, each written atomically (temporary file, fsync, rename, fsync dir).

* ``cloud.ply``: binary little-endian PLY: x y z float32, red green blue uint8 coloured by
  distance from the measuring station (Açıkel & Gökçen Fig. 5), station uint8.
* ``cloud.pcd``: PCD v0.7, binary: x y z float32, rgb packed as PCL does, station uint8.
* ``path.csv``: the robot's path, time, x, y, yaw (and lat/lon when geo-referenced).
* ``path.geojson``: the path and the stations as WGS84 coordinates, when a GPS anchor exists.
* ``cloud_top.png``, ``cloud_perspective.png``: pictures of the cloud coloured by distance
  with the robot's path in red (Açıkel & Gökçen Fig. 8-9).

A power cut while writing leaves the previous file whole, never a torn one.
"""

from __future__ import annotations

import datetime as dt
import io
import json
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services import pictures as pictures_module
from services.geo import GeoAnchor, enu_to_geodetic

Array = np.ndarray[Any, Any]


#: One vertex of cloud.ply.
PLY_RECORD = np.dtype(
    [
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("red", "u1"),
        ("green", "u1"),
        ("blue", "u1"),
        ("station", "u1"),
    ]
)


def default_out_dir(name: str) -> Path:
    """Where outputs go without ``--out``: a new ``./robotd-out/<name>-<time>/``."""
    return Path("robotd-out") / f"{name}-{dt.datetime.now().strftime('%Y%m%d-%H%M%S')}"


def _process_umask() -> int:
    """The process's umask, read without changing it where Linux says it (os.umask can
    only be read by setting it, which races with threads that create files)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


#: Outputs get the mode any new file of this process gets (0644 under the usual umask 022),
#: like the recordings; mkstemp alone would make them 0600, unreadable to another account.
OUTPUT_MODE = 0o666 & ~_process_umask()


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the new, never half.
    The file gets :data:`OUTPUT_MODE`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, OUTPUT_MODE)
        with os.fdopen(fd, "wb") as out:
            out.write(data)
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


#: OpenCV's JET colour map as an RGB lookup table (applyColorMap rebuilds it every call).
_JET_RGB = (
    cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(-1, 1), cv2.COLORMAP_JET)
    .reshape(256, 3)[:, ::-1]
    .copy()
)


def distance_colours(distances: Any, max_m: float | None = None) -> Array:
    """RGB uint8 (N, 3): near blue through green to far red (OpenCV's JET map)."""
    d = np.asarray(distances, dtype=np.float64)
    top = max_m if max_m is not None else (float(np.percentile(d, 98)) if len(d) else 1.0)
    scaled = np.clip(d / max(top, 1e-6) * 255.0, 0, 255).astype(np.uint8)
    result: Array = _JET_RGB[scaled]
    return result


def ply_bytes(xyz: Any, rgb: Any, station: Any) -> bytes:
    p = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    c = np.asarray(rgb, dtype=np.uint8).reshape(-1, 3)
    s = np.asarray(station, dtype=np.uint8).reshape(-1)
    record = PLY_RECORD
    table = np.empty(len(p), dtype=record)
    table["x"], table["y"], table["z"] = p[:, 0], p[:, 1], p[:, 2]
    table["red"], table["green"], table["blue"] = c[:, 0], c[:, 1], c[:, 2]
    table["station"] = s
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment robotd point cloud, metres, local frame x east y north z up\n"
        f"element vertex {len(p)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar station\nend_header\n"
    )
    return header.encode("ascii") + table.tobytes()


def read_ply(data: bytes) -> Array:
    """Parse what :func:`ply_bytes` writes (structured array with x y z red green blue station)."""
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii")
    count = int(
        next(line.split()[2] for line in header.splitlines() if line.startswith("element vertex"))
    )
    record = PLY_RECORD
    return np.frombuffer(data[end:], dtype=record, count=count)


def pcd_bytes(xyz: Any, rgb: Any, station: Any) -> bytes:
    p = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    c = np.asarray(rgb, dtype=np.uint32).reshape(-1, 3)
    packed = ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype(np.uint32)
    record = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4"), ("station", "u1")])
    table = np.empty(len(p), dtype=record)
    table["x"], table["y"], table["z"] = p[:, 0], p[:, 1], p[:, 2]
    table["rgb"] = packed  # PCL reads this float-typed field's bits as packed 0x00RRGGBB
    table["station"] = np.asarray(station, dtype=np.uint8).reshape(-1)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        "FIELDS x y z rgb station\nSIZE 4 4 4 4 1\nTYPE F F F F U\nCOUNT 1 1 1 1 1\n"
        f"WIDTH {len(p)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(p)}\nDATA binary\n"
    )
    return header.encode("ascii") + table.tobytes()


def path_csv(path: Sequence[tuple[float, float, float, float]], anchor: GeoAnchor | None) -> bytes:
    """Rows of (Unix time s, x_m, y_m, yaw_rad), with latitude/longitude when geo-referenced."""
    out = io.StringIO()
    if anchor is None:
        out.write("unix_time_s,x_m,y_m,yaw_deg\n")
        for t, x, y, yaw in path:
            out.write(f"{t:.3f},{x:.4f},{y:.4f},{np.degrees(yaw):.3f}\n")
    else:
        enu = np.array([[x, y, 0.0] for _, x, y, _ in path]) if path else np.zeros((0, 3))
        lat, lon, _ = (
            enu_to_geodetic(anchor, enu) if len(enu) else (np.zeros(0), np.zeros(0), np.zeros(0))
        )
        out.write("unix_time_s,x_m,y_m,yaw_deg,latitude_deg,longitude_deg\n")
        for (t, x, y, yaw), la, lo in zip(path, lat, lon, strict=True):
            out.write(f"{t:.3f},{x:.4f},{y:.4f},{np.degrees(yaw):.3f},{la:.8f},{lo:.8f}\n")
    return out.getvalue().encode("ascii")


def path_geojson(
    path: Sequence[tuple[float, float, float, float]],
    stations: Sequence[tuple[float, float]],
    anchor: GeoAnchor,
) -> bytes:
    def coords(points: Sequence[tuple[float, float]]) -> list[list[float]]:
        if not points:
            return []
        lat, lon, _ = enu_to_geodetic(anchor, np.array([[x, y, 0.0] for x, y in points]))
        return [[round(float(b), 8), round(float(a), 8)] for a, b in zip(lat, lon, strict=True)]

    features: list[dict[str, Any]] = [
        {
            "type": "Feature",
            "properties": {"name": "path"},
            "geometry": {
                "type": "LineString",
                "coordinates": coords([(x, y) for _, x, y, _ in path]),
            },
        },
    ]
    for index, position in enumerate(coords(list(stations)), start=1):
        features.append(
            {
                "type": "Feature",
                "properties": {"name": f"station {index}"},
                "geometry": {"type": "Point", "coordinates": position},
            }
        )
    return json.dumps({"type": "FeatureCollection", "features": features}, indent=1).encode("utf-8")


def cloud_pictures(
    xyz: Any,
    rgb: Any,
    path_xy: Sequence[tuple[float, float]],
    *,
    stations_xy: Sequence[tuple[float, float]] = (),
    colour_range_m: float | None = None,
    size: int = 900,
) -> tuple[bytes, bytes]:
    """(top view PNG, perspective PNG): points in their colours, the path in red, the
    stations numbered, a colour legend for distance; the top view with a scale bar and the
    axes (it is to scale; the perspective is not)."""
    p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    colours = np.asarray(rgb, dtype=np.uint8).reshape(-1, 3)[:, ::-1]  # to BGR
    finite = np.isfinite(p).all(axis=1)
    p, colours = p[finite], colours[finite]
    route = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
    marks = np.asarray(stations_xy, dtype=np.float64).reshape(-1, 2)
    pictures = []
    for view in ("top", "perspective"):
        image = _render(p, colours, route, marks, size, view=view)
        if colour_range_m is not None:
            pictures_module.colour_legend(image, colour_range_m, _JET_RGB)
        pictures.append(_png(image))
    return pictures[0], pictures[1]


def _png(image: Array) -> bytes:
    ok, encoded = cv2.imencode(".png", image)
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise RuntimeError("PNG encoding failed")
    return bytes(encoded.tobytes())


def _render(
    points: Array, colours: Array, route: Array, marks: Array, size: int, *, view: str
) -> Array:
    image = np.full((size, size, 3), 255, np.uint8)
    yaw, pitch = np.radians(-35.0), np.radians(55.0)
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    rx = np.array(
        [[1, 0, 0], [0, np.cos(pitch), -np.sin(pitch)], [0, np.sin(pitch), np.cos(pitch)]]
    )
    rotation = rx @ rz

    def project(q: Array) -> Array:
        flat: Array = q[:, :2] if view == "top" else (q @ rotation.T)[:, :2]
        return flat

    cloud2 = project(points) if len(points) else np.zeros((0, 2))
    route3 = np.column_stack([route, np.zeros(len(route))]) if len(route) else np.zeros((0, 3))
    route2 = project(route3) if len(route3) else np.zeros((0, 2))
    every = np.vstack([cloud2, route2]) if len(route2) else cloud2
    if not len(every):
        return image
    lo, hi = np.percentile(every, 1, axis=0), np.percentile(every, 99, axis=0)
    scale = (size * 0.9) / max(float(np.max(hi - lo)), 1e-6)
    centre = (lo + hi) / 2

    def pixels(q: Array) -> Array:
        u = (q[:, 0] - centre[0]) * scale + size / 2
        v = size / 2 - (q[:, 1] - centre[1]) * scale
        return np.stack([u, v], axis=1).round().astype(np.int32)

    if len(cloud2):
        order = np.argsort(points[:, 2]) if view == "top" else np.arange(len(points))
        px = pixels(cloud2[order])
        keep = (px[:, 0] >= 0) & (px[:, 0] < size) & (px[:, 1] >= 0) & (px[:, 1] < size)
        for (u, v), colour in zip(px[keep], colours[order][keep], strict=True):
            cv2.circle(image, (int(u), int(v)), 2, tuple(int(c) for c in colour), -1)
    if len(route2) > 1:
        cv2.polylines(image, [pixels(route2).reshape(-1, 1, 2)], False, (0, 0, 255), 3, cv2.LINE_AA)
    if len(marks):
        marks2 = project(np.column_stack([marks, np.zeros(len(marks))]))
        pictures_module.stations(image, [(int(u), int(v)) for u, v in pixels(marks2)])
    label = "top view (x east, y north)" if view == "top" else "perspective (not to scale)"
    cv2.putText(image, label, (12, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (40, 40, 40), 2, cv2.LINE_AA)
    if view == "top":
        pictures_module.scale_bar(image, scale)
        pictures_module.axes(image)
    return image


def write_session(
    out: Path,
    points: Sequence[Any],
    path: Sequence[tuple[float, float, float, float]],
    anchor: GeoAnchor | None,
    stations_xy: Sequence[tuple[float, float]],
    colour_range_m: float,
) -> list[str]:
    """The daemon's outputs for a list of SweepPoints (failed ones are skipped): cloud.ply,
    cloud.pcd, path.csv, path.geojson (with an anchor), two pictures. Live and replayed
    sessions both come through here, so the same points give the same bytes."""
    good = [p for p in points if p.ok]
    xyz = np.array([[p.x_m, p.y_m, p.z_m] for p in good], dtype=np.float64).reshape(-1, 3)
    colours = distance_colours([p.range_m for p in good], colour_range_m)
    stations = np.array([p.station for p in good], dtype=np.uint8)
    written = []
    for name, data in (
        ("cloud.ply", ply_bytes(xyz, colours, stations)),
        ("cloud.pcd", pcd_bytes(xyz, colours, stations)),
        ("path.csv", path_csv(path, anchor)),
    ):
        atomic_write(out / name, data)
        written.append(name)
    if anchor is not None:
        atomic_write(out / "path.geojson", path_geojson(path, stations_xy, anchor))
        written.append("path.geojson")
    top, perspective = cloud_pictures(
        xyz,
        colours,
        [(x, y) for _, x, y, _ in path],
        stations_xy=stations_xy,
        colour_range_m=colour_range_m,
    )
    atomic_write(out / "cloud_top.png", top)
    atomic_write(out / "cloud_perspective.png", perspective)
    written += ["cloud_top.png", "cloud_perspective.png"]
    return written
