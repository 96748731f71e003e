"""Routing one leg around keep-out boxes: `nx.astar_path` on a 26-connected lattice with the blocked
nodes and edges removed, then string pulling to an any-angle path.

A leg whose straight line is clear is not routed at all. The lattice is built once per (boxes, bounds,
profile, step, clearance) and cached, so routing per leg in flight is cheap.
"""

from __future__ import annotations

import functools
from typing import Any

import networkx as nx
import numpy as np

from collector.grid import Box, Vec3
from collector.planner.speed import SpeedProfile, as_speed_profile

_EPS = 1e-9


def segments_hit_box(p: np.ndarray, q: np.ndarray, box: Box, pad: np.ndarray | float) -> np.ndarray:
    """Slab test: does the open segment p->q pass through the interior of the padded box? (vectorised)"""
    pad = np.asarray(pad, float)[..., None]
    lo, hi = np.asarray(box.min) - pad, np.asarray(box.max) + pad
    d = q - p
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - p) / d, (hi - p) / d
    flat = np.abs(d) < _EPS
    inside_slab = (p > lo) & (p < hi)
    tmin = np.where(flat, np.where(inside_slab, -np.inf, np.inf), np.minimum(t1, t2)).max(axis=-1)
    tmax = np.where(flat, np.where(inside_slab, np.inf, -np.inf), np.maximum(t1, t2)).min(axis=-1)
    return (tmin < tmax) & (tmin < 1.0) & (tmax > 0.0)


def _hugs(p: np.ndarray, box: Box, clearance: float) -> np.ndarray:
    """Is p within the clearance shell of the box? (A target may sit closer to a box than the clearance.)"""
    return np.all((p >= np.asarray(box.min) - clearance) & (p <= np.asarray(box.max) + clearance), axis=-1)


def clearance_for(p: np.ndarray, q: np.ndarray, box: Box, clearance: float) -> np.ndarray:
    """Clearance used for segment p-q: none if an end hugs the box (else every leg from it would 'cross')."""
    return np.where(_hugs(p, box, clearance) | _hugs(q, box, clearance), 0.0, clearance)


def crosses(p: np.ndarray, q: np.ndarray, boxes: tuple[Box, ...], clearance: float) -> bool:
    """Does the straight segment p->q come closer than the clearance to any keep-out box?"""
    return any(bool(segments_hit_box(p, q, box, clearance_for(p, q, box, clearance))) for box in boxes)


class LatticeRouter:
    """A* on a 26-connected lattice over `bounds`, nodes and edges inside padded keep-out boxes removed."""

    def __init__(self, boxes: tuple[Box, ...], bounds: Box, profile: SpeedProfile, step: float, clearance: float):
        self.boxes, self.profile, self.clearance = boxes, profile, clearance
        axes = [np.arange(bounds.min[k], bounds.max[k] + _EPS, step) for k in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        shape = grid.shape[:3]
        xyz = grid.reshape(-1, 3)
        free = np.ones(len(xyz), bool)
        for b in boxes:
            free &= ~_hugs(xyz, b, clearance)
        idx = np.arange(len(xyz)).reshape(shape)
        g = nx.Graph()
        g.add_nodes_from(np.flatnonzero(free).tolist())
        offsets = [(i, j, k) for i in (0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) > (0, 0, 0)]
        for off in offsets:
            src = idx[tuple(slice(max(0, -o), s - max(0, o)) for o, s in zip(off, shape, strict=True))]
            dst = idx[tuple(slice(max(0, o), s - max(0, -o)) for o, s in zip(off, shape, strict=True))]
            u, v = src.ravel(), dst.ravel()
            ok = free[u] & free[v]
            for b in boxes:
                ok &= ~segments_hit_box(xyz[u], xyz[v], b, clearance)
            u, v = u[ok], v[ok]
            w = self._metric(xyz[u], xyz[v])
            g.add_weighted_edges_from(zip(u.tolist(), v.tolist(), w.tolist(), strict=True))
        self.graph, self.xyz, self.free_ids = g, xyz, np.flatnonzero(free)

    def _metric(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        # Constant-speed time: a norm, so it is a consistent A* heuristic for the same edge weights.
        d = np.asarray(b, float) - np.asarray(a, float)
        return np.maximum(np.hypot(d[..., 0], d[..., 1]) / self.profile.horizontal_mps,
                          np.abs(d[..., 2]) / self.profile.vertical_mps)

    def _clear(self, a: np.ndarray, b: np.ndarray) -> bool:
        return not crosses(a, b, self.boxes, self.clearance)

    def _attach(self, p: np.ndarray) -> int:
        """Nearest free lattice node reachable from p in a straight line."""
        ids = self.free_ids[np.argsort(np.linalg.norm(self.xyz[self.free_ids] - p, axis=1))[:64]]
        for i in ids:
            if self._clear(p, self.xyz[i]):
                return int(i)
        raise ValueError(f"planner: point {tuple(p)} cannot reach the routing lattice (boxed in by keep-out)")

    def route(self, a: Vec3, b: Vec3) -> list[Vec3]:
        """The whole path a..b (both ends included), rounded to the micrometre."""
        pa, pb = np.asarray(a, float), np.asarray(b, float)
        na, nb = self._attach(pa), self._attach(pb)
        try:
            nodes = nx.astar_path(self.graph, na, nb, heuristic=lambda u, v: float(self._metric(
                self.xyz[u], self.xyz[v])), weight="weight")
        except nx.NetworkXNoPath:
            raise ValueError(f"planner: no path from {a} to {b} around the keep-out boxes") from None
        pts = [pa] + [self.xyz[n] for n in nodes] + [pb]
        # String pulling: jump to the farthest waypoint in clear line of sight (any-angle path).
        out, i = [pts[0]], 0
        while i < len(pts) - 1:
            j = len(pts) - 1
            while j > i + 1 and not self._clear(pts[i], pts[j]):
                j -= 1
            out.append(pts[j])
            i = j
        return [tuple(round(float(c), 6) for c in p) for p in out]


@functools.lru_cache(maxsize=8)
def lattice_router(boxes: tuple[Box, ...], bounds: Box, profile: SpeedProfile, step: float,
                   clearance: float) -> LatticeRouter:
    """The cached router for these boxes and settings (building the lattice is the slow part)."""
    return LatticeRouter(boxes, bounds, profile, step, clearance)


def default_bounds(boxes: tuple[Box, ...], pts: np.ndarray | None = None, grow: float = 0.5) -> Box:
    """The box around all keep-out boxes (and points), grown by `grow`, never lower than 0.2 m."""
    corners = [np.array([b.min, b.max]) for b in boxes] + ([pts] if pts is not None else [])
    allp = np.vstack(corners)
    lo, hi = allp.min(0) - grow, allp.max(0) + grow
    lo[2] = max(lo[2], 0.2)  # never route along the floor
    return Box(tuple(float(v) for v in lo), tuple(float(v) for v in hi))


def route_leg(a: Vec3, b: Vec3, keep_out: tuple[Box, ...] = (), profile: Any = None, bounds: Box | None = None,
              lattice_m: float = 0.25, clearance_m: float = 0.15) -> list[Vec3]:
    """Waypoints to fly from a to b (a itself left out, b last): [b] when the straight line is clear.

    Pass the grid's geofence as `bounds` (the default, keep-out boxes grown by 1 m, is not a
    fence). The routing lattice is cached, so calling this per leg in flight is cheap.
    """
    pa, pb = np.asarray(a, float), np.asarray(b, float)
    keep_out = tuple(keep_out)
    if not crosses(pa, pb, keep_out, clearance_m):
        return [tuple(float(v) for v in b)]
    prof = as_speed_profile(profile) if profile is not None else SpeedProfile()
    router = lattice_router(keep_out, bounds or default_bounds(keep_out, grow=1.0), prof, lattice_m, clearance_m)
    return [tuple(float(v) for v in p) for p in router.route(tuple(pa), tuple(pb))[1:]]
