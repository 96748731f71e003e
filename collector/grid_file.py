"""Grid files: read and validate (the format: `grids/5x5.yaml`; the types: `collector.grid`).

Loading checks every field and fails with one `GridError` that names the file, the key path and the
offending value, so a typo never turns into a silent default or a crash mid-flight.

A grid file cannot exhaust the machine: it is read only up to `MAX_FILE_BYTES`; YAML anchors and aliases
(the "billion laughs" bomb), nesting deeper than `MAX_DEPTH` and duplicate keys (silently last-wins in
PyYAML) are refused before anything is built; the number of point-heights is bounded by what the tour
planner handles (`MAX_TARGETS`); values shown in errors are cut to a readable length.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import yaml

from collector.grid import (
    SCHEMA_VERSION,
    ArucoFloor,
    Box,
    Capture,
    Grid,
    GridError,
    Marker,
    Room,
    Sensor,
)
from collector.yaml_strict import YamlRefused, load_yaml_strict, shorten

ARUCO_DICTIONARIES = {
    "DICT_4X4_50": 50, "DICT_4X4_100": 100, "DICT_4X4_250": 250, "DICT_4X4_1000": 1000,
    "DICT_5X5_50": 50, "DICT_5X5_100": 100, "DICT_5X5_250": 250, "DICT_5X5_1000": 1000,
    "DICT_6X6_50": 50, "DICT_6X6_100": 100, "DICT_6X6_250": 250, "DICT_6X6_1000": 1000,
    "DICT_ARUCO_ORIGINAL": 1024,
}
WIFI_24_CHANNELS = range(1, 14)
MAX_FILE_BYTES = 1 << 20  # the 605-point paper grid is ~2 KB; 1000 markers are ~60 KB
MAX_DEPTH = 12  # the deepest real structure is 4 (room.sensors[i].position)
# The tour planner is quadratic in the targets: 980 point-heights took 48 s and 0.5 GB (2 shared cores);
# 10^4 ran out of memory at 4.9 GB. The paper grid has 605.
MAX_TARGETS = 1000
MAX_CAPTURE_S = 300.0  # frames / rate_hz of one capture; the battery check before take-off is stricter
MIN_RATE_HZ = 1.0
MAX_NAME_CHARS = 80
LIST_LIMITS = {"heights": 50, "room.sensors": 64, "aruco.markers": 1024, "keep_out": 64}


class _Reader:
    """Walks the parsed YAML, checking types and ranges, and remembers the key path for errors."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, path: str, problem: str, value: Any = None) -> GridError:
        return GridError(self.source, path, problem, value)

    def mapping(self, data: Any, path: str, required: set[str], optional: set[str] = frozenset()) -> dict:
        if not isinstance(data, dict):
            raise self.fail(path, "must be a mapping", data)
        for key in data:
            if key not in required and key not in optional:
                allowed = ", ".join(sorted(required | set(optional)))
                raise self.fail(f"{path}.{key}".lstrip("."), f"unknown key (allowed: {allowed})", key)
        for key in sorted(required):
            if key not in data:
                raise self.fail(f"{path}.{key}".lstrip("."), "missing")
        return data

    def number(self, v: Any, path: str, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.fail(path, "must be a finite number", v)
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise self.fail(path, f"must be {'>' if lo_open else '>='} {lo}", v)
        if hi is not None and v > hi:
            raise self.fail(path, f"must be <= {hi}", v)
        return float(v)

    def integer(self, v: Any, path: str, lo: int | None = None, hi: int | None = None) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(path, "must be an integer", v)
        if lo is not None and v < lo:
            raise self.fail(path, f"must be >= {lo}", v)
        if hi is not None and v > hi:
            raise self.fail(path, f"must be <= {hi}", v)
        return v

    def string(self, v: Any, path: str) -> str:
        if not isinstance(v, str) or not v.strip():
            raise self.fail(path, "must be a non-empty string", v)
        return v

    def vector(self, v: Any, path: str, n: int, lo: float | None = None) -> tuple[float, ...]:
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise self.fail(path, f"must be a list of {n} numbers", v)
        return tuple(self.number(x, f"{path}[{i}]", lo) for i, x in enumerate(v))

    def seq(self, v: Any, path: str, min_len: int = 0) -> list:
        if not isinstance(v, list):
            raise self.fail(path, "must be a list", v)
        if len(v) < min_len:
            raise self.fail(path, f"must have at least {min_len} entries", v)
        if path in LIST_LIMITS and len(v) > LIST_LIMITS[path]:
            raise self.fail(path, f"must have at most {LIST_LIMITS[path]} entries (has {len(v)})")
        return v


def _box(r: _Reader, d: Any, path: str, extra: set[str] = frozenset()) -> tuple[Box, dict]:
    d = r.mapping(d, path, {"min", "max"}, extra)
    lo, hi = r.vector(d["min"], f"{path}.min", 3), r.vector(d["max"], f"{path}.max", 3)
    for i, axis in enumerate("xyz"):
        if lo[i] >= hi[i]:
            raise r.fail(f"{path}.max[{i}]", f"max {axis} must be greater than min {axis} {lo[i]}", hi[i])
    return Box(lo, hi), d


def parse_grid(data: Any, source: str = "<memory>") -> Grid:
    """Validate plain data (as read from YAML) into a Grid, or raise GridError."""
    r = _Reader(source)
    top = r.mapping(data, "", {"schema", "name", "area", "heights", "capture", "aruco", "geofence", "room"},
                    {"keep_out", "radio"})
    if isinstance(top["schema"], bool) or top["schema"] != SCHEMA_VERSION:
        raise r.fail("schema", f"unsupported schema version (this software reads {SCHEMA_VERSION})", top["schema"])
    name = r.string(top["name"], "name")
    if len(name) > MAX_NAME_CHARS or not name.isprintable():
        raise r.fail("name", f"must be at most {MAX_NAME_CHARS} printable characters (no newline or tab)", name)

    room_d = r.mapping(top["room"], "room", {"size", "ceiling", "sensors"})
    room_size = r.vector(room_d["size"], "room.size", 2)
    for i in range(2):
        r.number(room_size[i], f"room.size[{i}]", 0.5, 100.0)
    ceiling = r.number(room_d["ceiling"], "room.ceiling", 1.0, 10.0)
    sensors = []
    seen_sensors: set[int] = set()
    for i, s in enumerate(r.seq(room_d["sensors"], "room.sensors", 1)):
        p = f"room.sensors[{i}]"
        s = r.mapping(s, p, {"id", "position"}, {"facing"})
        sid = r.integer(s["id"], f"{p}.id", 0, 255)
        if sid in seen_sensors:
            raise r.fail(f"{p}.id", "duplicate sensor id", sid)
        seen_sensors.add(sid)
        pos = r.vector(s["position"], f"{p}.position", 3)
        for k, lim in enumerate((room_size[0], room_size[1], ceiling)):
            if not 0.0 <= pos[k] <= lim:
                raise r.fail(f"{p}.position[{k}]", f"must lie inside the room (0..{lim})", pos[k])
        facing = r.vector(s.get("facing", [0.0, 0.0, -1.0]), f"{p}.facing", 3)
        norm = math.sqrt(sum(f * f for f in facing))
        if norm < 1e-6:
            raise r.fail(f"{p}.facing", "must not be the zero vector", list(facing))
        sensors.append(Sensor(sid, pos, tuple(f / norm for f in facing)))
    room = Room(room_size, ceiling, tuple(sensors))

    area = r.mapping(top["area"], "area", {"origin", "size", "points"})
    origin = r.vector(area["origin"], "area.origin", 2)
    size = r.vector(area["size"], "area.size", 2, lo=0.0)
    pts = area["points"]
    if not isinstance(pts, list) or len(pts) != 2:
        raise r.fail("area.points", "must be a list of 2 integers [nx, ny]", pts)
    points = (r.integer(pts[0], "area.points[0]", 1, 1000), r.integer(pts[1], "area.points[1]", 1, 1000))
    for i in range(2):
        if points[i] == 1 and size[i] != 0.0:
            raise r.fail(f"area.size[{i}]", "must be 0 when there is only one point along this axis", size[i])
        if points[i] > 1 and size[i] <= 0.0:
            raise r.fail(f"area.size[{i}]", "must be > 0 with more than one point along this axis", size[i])

    heights = tuple(r.number(h, f"heights[{i}]", 0.0, lo_open=True)
                    for i, h in enumerate(r.seq(top["heights"], "heights", 1)))
    for i, h in enumerate(heights):
        if h >= ceiling:
            raise r.fail(f"heights[{i}]", f"must be below the ceiling ({ceiling} m)", h)
        if h in heights[:i]:
            raise r.fail(f"heights[{i}]", "duplicate height", h)

    n_targets = points[0] * points[1] * len(heights)
    if n_targets > MAX_TARGETS:
        raise r.fail("area.points", f"{points[0]} x {points[1]} points at {len(heights)} heights make {n_targets} "
                                    f"point-heights; at most {MAX_TARGETS} per grid (split the area into runs)",
                     list(points))

    cap = r.mapping(top["capture"], "capture", {"frames", "rate_hz"})
    capture = Capture(r.integer(cap["frames"], "capture.frames", 1, 1_000_000),
                      r.number(cap["rate_hz"], "capture.rate_hz", MIN_RATE_HZ, 1000.0))
    if capture.frames / capture.rate_hz > MAX_CAPTURE_S:
        raise r.fail("capture", f"{capture.frames} frames at {capture.rate_hz:g} Hz take "
                                f"{capture.frames / capture.rate_hz:.0f} s per point; at most {MAX_CAPTURE_S:.0f} s")

    ar = r.mapping(top["aruco"], "aruco", {"dictionary", "marker_size", "markers"})
    dictionary = r.string(ar["dictionary"], "aruco.dictionary")
    if dictionary not in ARUCO_DICTIONARIES:
        raise r.fail("aruco.dictionary", f"unknown dictionary (one of {', '.join(ARUCO_DICTIONARIES)})", dictionary)
    marker_size = r.number(ar["marker_size"], "aruco.marker_size", 0.01, 2.0)
    markers = []
    seen_ids: set[int] = set()
    for i, m in enumerate(r.seq(ar["markers"], "aruco.markers", 1)):
        p = f"aruco.markers[{i}]"
        m = r.mapping(m, p, {"id", "x", "y"}, {"yaw_deg"})
        mid = r.integer(m["id"], f"{p}.id", 0, ARUCO_DICTIONARIES[dictionary] - 1)
        if mid in seen_ids:
            raise r.fail(f"{p}.id", "duplicate marker id", mid)
        seen_ids.add(mid)
        x = r.number(m["x"], f"{p}.x", 0.0, room_size[0])
        y = r.number(m["y"], f"{p}.y", 0.0, room_size[1])
        markers.append(Marker(mid, x, y, r.number(m.get("yaw_deg", 0.0), f"{p}.yaw_deg", -360.0, 360.0)))
    aruco = ArucoFloor(dictionary, marker_size, tuple(markers))

    fence, fence_d = _box(r, top["geofence"], "geofence", {"margin"})
    margin = r.number(fence_d.get("margin", 0.25), "geofence.margin", 0.0, 5.0)
    for k, lim in enumerate((room_size[0], room_size[1], ceiling)):
        if fence.min[k] < 0.0:
            raise r.fail(f"geofence.min[{k}]", "must lie inside the room", fence.min[k])
        if fence.max[k] > lim:
            raise r.fail(f"geofence.max[{k}]", f"must lie inside the room (<= {lim})", fence.max[k])

    keep_out = tuple(_box(r, b, f"keep_out[{i}]")[0]
                     for i, b in enumerate(r.seq(top.get("keep_out", []), "keep_out")))

    radio = r.mapping(top.get("radio", {"channel": 6}), "radio", {"channel"})
    channel = r.integer(radio["channel"], "radio.channel", WIFI_24_CHANNELS.start, WIFI_24_CHANNELS.stop - 1)

    grid = Grid(name, origin, size, points, heights, capture, aruco, fence, margin, keep_out, room, channel, source)
    targets = grid.targets()
    if not targets:
        raise r.fail("keep_out", "every grid point lies inside a keep-out box")
    for t in targets:
        for k, axis in enumerate("xyz"):
            if not fence.min[k] + margin <= t.xyz[k] <= fence.max[k] - margin:
                key = ("area", "area", "heights")[k]
                raise r.fail(key, f"grid point {t.xyz} lies outside the geofence less its margin "
                                  f"({axis} in [{fence.min[k] + margin}, {fence.max[k] - margin}])", t.xyz[k])
    return grid


def load_grid(path: str | Path) -> Grid:
    """Read and validate a grid YAML file."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise GridError(str(path), "", "file not found") from None
    except OSError as e:
        raise GridError(str(path), "", f"cannot read: {e}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise GridError(str(path), "", f"larger than {MAX_FILE_BYTES // 1024} KiB: not a grid file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise GridError(str(path), "", f"cannot read: {e}") from None
    try:
        data = load_yaml_strict(text, MAX_DEPTH)
    except YamlRefused as e:
        raise GridError(str(path), f"line {e.line}", e.problem) from None
    except yaml.YAMLError as e:
        raise GridError(str(path), "", f"not valid YAML: {shorten(str(e), 300)}") from None
    except RecursionError:  # belt and braces: the prescan bounds the depth
        raise GridError(str(path), "", f"nested deeper than {MAX_DEPTH} levels") from None
    return parse_grid(data, str(path))
