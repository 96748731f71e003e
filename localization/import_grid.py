"""The Grid an import synthesizes from the positions it is given, and what importers share.

A regular x/y lattice whose step is the greatest common divisor of the position differences (positions
quantised to 0.1 mm), the unique heights, a geofence 0.25 m around the data (clipped at the room's origin
corner), a room 0.5 m beyond it, sensors at ceiling corners (their true positions are unknown:
`positions_known: false`) and one placeholder ArUco marker. Every number comes from the quantised positions
rounded to 0.1 mm, so a target and the fence around it are computed from the same values whatever order the
positions came in.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from collector.grid import Grid, GridError, Target
from collector.grid_file import MAX_CAPTURE_S, parse_grid

QUANTUM = 1e-4  # metres: positions closer than this are the same point
DECIMALS = 4  # QUANTUM in decimals
DEFAULT_RATE_HZ = 50.0  # capture rate assumed when an import's input gives none
MAX_TARGETS = 100_000
FENCE_SLACK = 1e-6  # metres: lattice points computed as origin + i * step may land a float ulp outside


class ImporterError(ValueError):
    """Input that cannot be imported: the message names the file, what is wrong and the value."""


def check_sensor(sensor: object, source: str) -> int:
    if isinstance(sensor, bool) or not isinstance(sensor, int) or not 1 <= sensor <= 255:
        raise ImporterError(f"{source}: sensor id must be an integer 1..255 (got {sensor!r})")
    return sensor


def check_position(position: Sequence[float], source: str) -> tuple[float, float, float]:
    p = tuple(float(v) for v in position)
    if len(p) != 3 or not all(math.isfinite(v) for v in p):
        raise ImporterError(f"{source}: position must be 3 finite numbers X,Y,Z in metres (got {position!r})")
    if p[0] < 0 or p[1] < 0 or p[2] <= 0 or max(map(abs, p)) > 1000:
        raise ImporterError(f"{source}: position {list(p)} outside the room frame (origin at a floor corner: "
                            "0 <= x, y and 0 < z, metres, within 1 km)")
    return p


def _axis(q: np.ndarray, axis: str, source: str) -> tuple[float, float, int]:
    """(origin, size, points) of the regular lattice through the quantised values `q`."""
    u = np.unique(q)
    if len(u) == 1:
        return round(float(u[0]) * QUANTUM, DECIMALS), 0.0, 1
    step = int(np.gcd.reduce(np.diff(u)))
    n = int((u[-1] - u[0]) // step) + 1
    if n > 1000:
        raise ImporterError(f"{source}: {axis} positions need a lattice of {n} points (step {step * QUANTUM:g} m, "
                            "at most 1000): round the positions to a coarser step")
    return round(float(u[0]) * QUANTUM, DECIMALS), round(float(u[-1] - u[0]) * QUANTUM, DECIMALS), n


def synthesize_grid(positions: np.ndarray, name: str, sensor_ids: Sequence[int], rate_hz: float, frames: int,
                    source: str, channel: int = 6) -> Grid:
    """A Grid whose targets include every position (P, 3); see the module docstring for the choices."""
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(p).all():
        raise ImporterError(f"{source}: positions must be finite numbers (got {p[~np.isfinite(p).all(1)][0]})")
    if (p[:, :2] < 0).any() or (p[:, 2] <= 0).any():
        bad = p[(p[:, :2] < 0).any(1) | (p[:, 2] <= 0)][0].tolist()
        raise ImporterError(f"{source}: position {bad} outside the room frame (origin at a floor corner: x, y >= 0, "
                            "z > 0): shift the positions")
    if (np.abs(p) > 1000).any():
        bad = p[(np.abs(p) > 1000).any(1)][0].tolist()
        raise ImporterError(f"{source}: position {bad} is more than 1 km from the room's origin: metres expected")
    q = np.round(p / QUANTUM).astype(np.int64)
    (x0, sx, nx), (y0, sy, ny) = _axis(q[:, 0], "x", source), _axis(q[:, 1], "y", source)
    heights = [round(float(h) * QUANTUM, DECIMALS) for h in np.unique(q[:, 2])]
    if nx * ny * len(heights) > MAX_TARGETS:
        raise ImporterError(f"{source}: the positions need {nx * ny * len(heights)} grid targets (at most "
                            f"{MAX_TARGETS}): round them to a coarser step")
    pq = np.round(q * QUANTUM, DECIMALS)
    lo, hi = np.maximum(pq.min(0) - 0.25, 0.0).round(6), (pq.max(0) + 0.25).round(6)
    margin = max(0.0, round(float(np.min(pq.min(0) - lo)), 6) - FENCE_SLACK)
    room = (round(float(hi[0]) + 0.5, 4), round(float(hi[1]) + 0.5, 4))
    ceiling = max(2.5, round(float(hi[2]) + 0.3, 4))
    corners = [(0.0, 0.0), (room[0], 0.0), (0.0, room[1]), (room[0], room[1])]
    sensors = [{"id": int(s), "position": [*corners[i % 4], ceiling]} for i, s in enumerate(sorted(set(sensor_ids)))]
    data = {
        "schema": 1, "name": name,
        "area": {"origin": [x0, y0], "size": [sx, sy], "points": [nx, ny]}, "heights": heights,
        # frames: what a flight would capture per point; a log longer than a grid allows is still imported whole
        "capture": {"frames": max(1, min(int(frames), int(MAX_CAPTURE_S * rate_hz))), "rate_hz": float(rate_hz)},
        "aruco": {"dictionary": "DICT_4X4_50", "marker_size": 0.2, "markers": [{"id": 0, "x": x0, "y": y0}]},
        "geofence": {"min": lo.tolist(), "max": hi.tolist(), "margin": margin},
        "room": {"size": list(room), "ceiling": ceiling, "sensors": sensors},
        "radio": {"channel": channel if 1 <= channel <= 13 else 6},
    }
    try:
        return parse_grid(data, f"{source}: synthesized grid")
    except GridError as e:
        raise ImporterError(str(e)) from None


def position_key(xyz: Sequence[float]) -> tuple[int, int, int]:
    return tuple(int(v) for v in np.round(np.asarray(xyz, dtype=np.float64) / QUANTUM))


def targets_by_position(grid: Grid) -> dict[tuple[int, int, int], Target]:
    return {position_key(t.xyz): t for t in grid.targets()}


def sensors_meta(grid: Grid) -> list[dict]:
    return [{"id": s.id, "position": list(s.position), "simulated": False, "positions_known": False}
            for s in grid.room.sensors]


def pose_labels(xyz: np.ndarray) -> dict[str, Any]:
    """Labels of frames recorded at known positions (n, 3): valid and in tolerance by construction."""
    n = len(xyz)
    return {"pose_x": xyz[:, 0], "pose_y": xyz[:, 1], "pose_z": xyz[:, 2], "pose_valid": np.ones(n, bool),
            "in_tolerance": np.ones(n, bool)}
