"""The grid: where the drone flies, where the sensors hang, what the floor shows.

All coordinates are in the room frame: metres, origin at a floor corner, x and y along the walls, z up. A grid
comes from a YAML file (`collector.grid_file.load_grid`, which checks every field) and is written back into
every recording (`Grid.to_dict`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from collector.yaml_strict import shorten

SCHEMA_VERSION = 1


class GridError(ValueError):
    """A grid file is wrong: the message names the file, the key path and the value."""

    def __init__(self, source: str, path: str, problem: str, value: Any = None):
        self.source, self.key_path, self.problem, self.value = source, path, problem, value
        shown = "" if value is None else f" (got {shorten(value)})"
        super().__init__(f"{source}: {path or '<top>'}: {problem}{shown}")


Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Marker:
    id: int
    x: float
    y: float
    yaw_deg: float = 0.0


@dataclass(frozen=True)
class ArucoFloor:
    dictionary: str
    marker_size: float  # side of the black square, metres
    markers: tuple[Marker, ...]

    def by_id(self) -> dict[int, Marker]:
        return {m.id: m for m in self.markers}


@dataclass(frozen=True)
class Sensor:
    id: int
    position: Vec3
    # Boresight of the antenna (unit vector, room frame); ceiling sensors look down.
    facing: Vec3 = (0.0, 0.0, -1.0)


@dataclass(frozen=True)
class Box:
    min: Vec3
    max: Vec3

    def contains(self, p: Any, pad: float = 0.0) -> bool:
        return all(self.min[i] - pad <= p[i] <= self.max[i] + pad for i in range(3))


@dataclass(frozen=True)
class Room:
    size: Vec2
    ceiling: float
    sensors: tuple[Sensor, ...]


@dataclass(frozen=True)
class Capture:
    frames: int
    rate_hz: float


@dataclass(frozen=True)
class Target:
    """One point-height of the grid: the unit of capture and of resume."""

    point_id: int
    ix: int
    iy: int
    iz: int
    x: float
    y: float
    z: float

    @property
    def xyz(self) -> Vec3:
        return (self.x, self.y, self.z)


@dataclass(frozen=True)
class Grid:
    name: str
    origin: Vec2  # room position of grid point (0, 0)
    size: Vec2
    points: tuple[int, int]  # (nx, ny)
    heights: tuple[float, ...]
    capture: Capture
    aruco: ArucoFloor
    geofence: Box
    margin: float  # every target lies at least this far inside the geofence
    keep_out: tuple[Box, ...]
    room: Room
    channel: int
    source: str = "<memory>"

    def targets(self) -> list[Target]:
        """All point-heights, in file order; points inside a keep-out box are left out."""
        nx, ny = self.points
        xs = [self.origin[0] + (self.size[0] * i / (nx - 1) if nx > 1 else 0.0) for i in range(nx)]
        ys = [self.origin[1] + (self.size[1] * j / (ny - 1) if ny > 1 else 0.0) for j in range(ny)]
        out = []
        for iz, z in enumerate(self.heights):
            for iy, y in enumerate(ys):
                for ix, x in enumerate(xs):
                    if any(b.contains((x, y, z)) for b in self.keep_out):
                        continue
                    out.append(Target(iz * nx * ny + iy * nx + ix, ix, iy, iz, round(x, 6), round(y, 6), z))
        return out

    def sensor_positions(self) -> np.ndarray:
        return np.array([s.position for s in self.room.sensors], dtype=float)

    def to_dict(self) -> dict[str, Any]:
        """The grid as plain data, loadable again by `collector.grid_file.parse_grid` (kept in every recording)."""
        return {
            "schema": SCHEMA_VERSION,
            "name": self.name,
            "area": {"origin": list(self.origin), "size": list(self.size), "points": list(self.points)},
            "heights": list(self.heights),
            "capture": {"frames": self.capture.frames, "rate_hz": self.capture.rate_hz},
            "aruco": {
                "dictionary": self.aruco.dictionary,
                "marker_size": self.aruco.marker_size,
                "markers": [{"id": m.id, "x": m.x, "y": m.y, "yaw_deg": m.yaw_deg} for m in self.aruco.markers],
            },
            "geofence": {"min": list(self.geofence.min), "max": list(self.geofence.max), "margin": self.margin},
            "keep_out": [{"min": list(b.min), "max": list(b.max)} for b in self.keep_out],
            "room": {
                "size": list(self.room.size),
                "ceiling": self.room.ceiling,
                "sensors": [
                    {"id": s.id, "position": list(s.position), "facing": list(s.facing)} for s in self.room.sensors
                ],
            },
            "radio": {"channel": self.channel},
        }
