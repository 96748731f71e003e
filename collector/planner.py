"""Flight planner: a short open tour over the grid's point-heights, routed around keep-out boxes.

Pure (no I/O). The cost of flying from a to b is the expected *time*, because time (battery) is
what a collection run spends. The position controller runs one PID per axis at the same time and
limits the horizontal command as a vector, so a leg is a straight line: the horizontal and the
vertical parts are flown together and the leg takes the longer of the two,

    t(a, b) = max(T(|dxy|, v_h, acc), T(|dz|, v_v, acc)) + settle_s,

where T is the time of a trapezoidal speed profile that starts and ends at rest (the drone stops
at every target to capture). The settle time is paid once per target reached.

Tour = networkx `greedy_tsp` (and, as extra seeds, layer-wise and column-wise serpentines, which
are near optimal on a regular grid) improved with vectorised 2-opt and or-opt for an *open* path
with a fixed first node (the drone's position). Legs that cross a keep-out box are routed with
`nx.astar_path` on a lattice with the blocked nodes removed; those detour costs are computed lazily
(only for legs the tour actually uses, then the tour is improved again) so planning stays fast.
The lower bound is the minimum spanning tree (scipy) of the straight-line graph including the start: a
Hamiltonian path from the start is a spanning tree and detours only add time, so MST <= optimum.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from typing import Any

import networkx as nx
import numpy as np
from scipy.sparse.csgraph import minimum_spanning_tree

from collector.control import ControlLimits
from collector.grid import Box, Target, Vec3

DEFAULT_LIMITS = ControlLimits()

_EPS = 1e-9


@dataclass(frozen=True)
class SpeedProfile:
    """How the drone flies between targets (defaults: a cautious indoor Tello)."""

    horizontal_mps: float = 0.5
    vertical_mps: float = 0.4
    accel_mps2: float = 0.5
    settle_s: float = 2.0  # time to stop oscillating within tolerance before a capture starts

    def __post_init__(self) -> None:
        for name in ("horizontal_mps", "vertical_mps", "accel_mps2"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"SpeedProfile.{name} must be a finite number > 0, got {v!r}")
        if not (isinstance(self.settle_s, (int, float)) and math.isfinite(self.settle_s) and self.settle_s >= 0):
            raise ValueError(f"SpeedProfile.settle_s must be a finite number >= 0, got {self.settle_s!r}")

    @classmethod
    def for_drone(cls, profile: Any, xy_rc: int = DEFAULT_LIMITS.xy_rc, z_rc: int = DEFAULT_LIMITS.z_rc,
                  accel_mps2: float = 0.5, settle_s: float = 2.0) -> SpeedProfile:
        """Cruise speeds the position controller flies a `DroneProfile` at (its rc limits x speed at rc 100)."""
        return cls(profile.max_horizontal_speed * xy_rc / 100.0, profile.max_vertical_speed * z_rc / 100.0,
                   accel_mps2, settle_s)

    def flight_time(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Flight time (no settle) between points a and b, (..., 3) arrays broadcast together."""
        d = np.asarray(b, float) - np.asarray(a, float)
        th = _trapezoid_time(np.hypot(d[..., 0], d[..., 1]), self.horizontal_mps, self.accel_mps2)
        tv = _trapezoid_time(np.abs(d[..., 2]), self.vertical_mps, self.accel_mps2)
        return np.maximum(th, tv)

    def path_time(self, waypoints: list[Vec3]) -> float:
        """Flight time along a waypoint list, stopping at each waypoint (conservative)."""
        w = np.asarray(waypoints, float)
        return float(self.flight_time(w[:-1], w[1:]).sum()) if len(w) > 1 else 0.0


def _trapezoid_time(dist: np.ndarray, vmax: float, acc: float) -> np.ndarray:
    """Rest-to-rest time over `dist`: accelerate, cruise at vmax if reached, brake."""
    dist = np.asarray(dist, float)
    full = dist / vmax + vmax / acc
    short = 2.0 * np.sqrt(dist / acc)
    return np.where(dist >= vmax * vmax / acc, full, short)


def _segments_hit_box(p: np.ndarray, q: np.ndarray, box: Box, pad: np.ndarray | float) -> np.ndarray:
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


def _pad(p: np.ndarray, q: np.ndarray, box: Box, clearance: float) -> np.ndarray:
    """Clearance used for segment p-q: none if an end hugs the box (else every leg from it would 'cross')."""
    return np.where(_hugs(p, box, clearance) | _hugs(q, box, clearance), 0.0, clearance)


class _Router:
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
                ok &= ~_segments_hit_box(xyz[u], xyz[v], b, clearance)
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
        return not any(bool(_segments_hit_box(a, b, box, _pad(a, b, box, self.clearance))) for box in self.boxes)

    def _attach(self, p: np.ndarray) -> int:
        """Nearest free lattice node reachable from p in a straight line."""
        ids = self.free_ids[np.argsort(np.linalg.norm(self.xyz[self.free_ids] - p, axis=1))[:64]]
        for i in ids:
            if self._clear(p, self.xyz[i]):
                return int(i)
        raise ValueError(f"planner: point {tuple(p)} cannot reach the routing lattice (boxed in by keep-out)")

    def route(self, a: Vec3, b: Vec3) -> list[Vec3]:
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


def as_speed_profile(profile: Any) -> SpeedProfile:
    """A SpeedProfile as is; a `DroneProfile` (max_horizontal_speed, ...) via `SpeedProfile.for_drone`."""
    if isinstance(profile, SpeedProfile):
        return profile
    if hasattr(profile, "max_horizontal_speed") and hasattr(profile, "max_vertical_speed"):
        return SpeedProfile.for_drone(profile)
    raise TypeError(f"planner: profile must be a SpeedProfile or a DroneProfile, got {profile!r}")


@functools.lru_cache(maxsize=8)
def _router(boxes: tuple[Box, ...], bounds: Box, profile: SpeedProfile, step: float, clearance: float) -> _Router:
    return _Router(boxes, bounds, profile, step, clearance)


def _default_bounds(boxes: tuple[Box, ...], pts: np.ndarray | None = None, grow: float = 0.5) -> Box:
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
    if not any(bool(_segments_hit_box(pa, pb, box, _pad(pa, pb, box, clearance_m))) for box in keep_out):
        return [tuple(float(v) for v in b)]
    prof = as_speed_profile(profile) if profile is not None else SpeedProfile()
    router = _router(keep_out, bounds or _default_bounds(keep_out, grow=1.0), prof, lattice_m, clearance_m)
    return [tuple(float(v) for v in p) for p in router.route(tuple(pa), tuple(pb))[1:]]


def _apply_reversals(path: np.ndarray, i: np.ndarray, j: np.ndarray, delta: np.ndarray) -> bool:
    """Apply the improving reversals path[i..j], best first, skipping any that overlap one taken."""
    good = np.flatnonzero(delta < -_EPS)
    if good.size == 0:
        return False
    taken: list[tuple[int, int]] = []
    for g in good[np.argsort(delta[good])][:256]:
        lo, hi = int(i[g]) - 1, int(j[g]) + 1  # the two removed edges lie within [lo, hi]
        if all(hi < a or lo > b for a, b in taken):
            path[lo + 1:hi] = path[lo + 1:hi][::-1].copy()
            taken.append((lo, hi))
    return True


def _two_opt(path: np.ndarray, c: np.ndarray, k: int = 12) -> bool:
    """Open-path 2-opt, path[0] fixed, virtual free end node = len(c) - 1 (cost 0 to all).

    Reversing path[i..j] swaps edges (i-1, i), (j, j+1) for (i-1, j), (i, j+1). Candidate moves come
    from each node's k nearest neighbours (cheap); once those are exhausted one full O(n^2) pass
    confirms a true 2-opt optimum.
    """
    end = len(c) - 1
    m = len(path)
    real = c[:end, :end]
    nbrs = np.argpartition(real + np.diag(np.full(end, np.inf)), min(k, end - 1) - 1, axis=1)[:, :k]
    improved = False
    while True:
        ext = np.append(path, end)
        pos = np.empty(len(c), int)
        pos[ext] = np.arange(m + 1)
        x = np.repeat(pos[path], nbrs.shape[1])
        y = pos[nbrs[path].ravel()]
        x, y = np.minimum(x, y), np.maximum(x, y)  # new edge joins positions x < y
        i = np.concatenate([x + 1, x])
        j = np.concatenate([y, y - 1])
        ok = (i >= 1) & (j > i) & (j <= m - 1)
        i, j = i[ok], j[ok]
        if _apply_reversals(path, i, j, _reversal_delta(ext, i, j, c)):
            improved = True
            continue
        ii, jj = np.triu_indices(m, 1)
        keep = ii >= 1
        ii, jj = ii[keep], jj[keep]
        if not _apply_reversals(path, ii, jj, _reversal_delta(ext, ii, jj, c)):
            return improved
        improved = True


def _reversal_delta(ext: np.ndarray, i: np.ndarray, j: np.ndarray, c: np.ndarray) -> np.ndarray:
    a, b, e, d = ext[i - 1], ext[i], ext[j], ext[j + 1]
    return c[a, e] + c[b, d] - c[a, b] - c[e, d]


def _or_opt(path: np.ndarray, c: np.ndarray, max_len: int = 3) -> bool:
    """Move segments of 1..max_len nodes (maybe reversed) to better places; True if any moved.

    Each segment's best insertion is found in one vectorised pass; improving moves that touch
    disjoint positions are independent, so all of them are applied at once.
    """
    end = len(c) - 1
    ext = np.append(path, end)
    m = len(path)
    moves = []  # (delta, s, L, k, reverse)
    for L in range(1, min(max_len, m - 1) + 1):
        s = np.arange(1, m - L + 1)                      # segment ext[s .. s+L-1]
        first, last, prev, nxt = ext[s], ext[s + L - 1], ext[s - 1], ext[s + L]
        removal = c[prev, first] + c[last, nxt] - c[prev, nxt]
        k = np.arange(0, m)                              # insert into edge ext[k] -> ext[k+1]
        u, v = ext[k], ext[k + 1]
        base = -c[u, v][None, :] - removal[:, None]
        bad = (k[None, :] >= (s - 1)[:, None]) & (k[None, :] <= (s + L - 1)[:, None])
        fwd = np.where(bad, np.inf, base + c[np.ix_(first, u)] + c[np.ix_(last, v)])  # u -> first..last -> v
        rev = np.where(bad, np.inf, base + c[np.ix_(last, u)] + c[np.ix_(first, v)])  # u -> last..first -> v
        for reverse, delta in ((False, fwd), (True, rev)):
            col = np.argmin(delta, axis=1)
            val = delta[np.arange(len(s)), col]
            for r in np.flatnonzero(val < -_EPS):
                moves.append((float(val[r]), int(s[r]), L, int(col[r]), reverse))
    if not moves:
        return False
    moves.sort()
    pos = np.arange(m, dtype=float)
    used: set[int] = set()
    for _, s0, L, k0, reverse in moves:
        touched = set(range(s0 - 1, s0 + L + 1)) | {k0, k0 + 1}
        if touched & used:
            continue
        used |= touched
        offs = (np.arange(L) + 1) / (L + 1)
        pos[s0:s0 + L] = k0 + (offs[::-1] if reverse else offs)  # lands strictly between k0 and k0 + 1
    path[:] = path[np.argsort(pos, kind="stable")]
    return True


def _improve(path: np.ndarray, c: np.ndarray) -> np.ndarray:
    path = path.copy()
    while True:
        _two_opt(path, c)
        if not _or_opt(path, c):
            return path


def _path_cost(path: np.ndarray, c: np.ndarray) -> float:
    return float(c[path[:-1], path[1:]].sum())


def _serpentine(p: np.ndarray, outer: str) -> np.ndarray:
    """Boustrophedon order of targets 1..n (start = 0 excluded); outer 'z' = layer by layer, 'xy' = columns."""
    key = np.round(p[1:], 3)
    zs, ys, xs = (np.unique(key[:, k], return_inverse=True)[1] for k in (2, 1, 0))
    if outer == "z":
        row_snake = np.where(zs % 2 == 0, ys, -ys)
        x_snake = np.where((zs * 1000 + row_snake) % 2 == 0, xs, -xs)
        order = np.lexsort((x_snake, row_snake, zs))
    else:
        x_snake = np.where(ys % 2 == 0, xs, -xs)
        col = np.unique(ys * 100000 + x_snake + 50000, return_inverse=True)[1]
        order = np.lexsort((np.where(col % 2 == 0, zs, -zs), x_snake, ys))
    return np.concatenate([[0], order + 1])


@dataclass
class Tour:
    """An open tour: fly legs[i] (waypoints from the previous position) to reach order[i]."""

    start: Vec3
    order: list[Target]
    legs: list[list[Vec3]]
    leg_s: list[float]  # flight + settle time of each leg
    cost_s: float
    lower_bound_s: float
    plan_s: float = 0.0
    seed_method: str = ""
    detours: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def length_m(self) -> float:
        return float(sum(np.linalg.norm(np.diff(np.asarray(leg), axis=0), axis=1).sum() for leg in self.legs))

    @property
    def ratio(self) -> float:
        return self.cost_s / self.lower_bound_s if self.lower_bound_s > 0 else 1.0

    def report(self) -> str:
        lines = [f"tour: {len(self.order)} targets from {self.start}, {self.length_m:.1f} m, "
                 f"{self.cost_s:.1f} s (flight + settle), lower bound {self.lower_bound_s:.1f} s "
                 f"(MST), ratio {self.ratio:.3f}",
                 f"  planned in {self.plan_s:.2f} s, best seed: {self.seed_method}, "
                 f"{self.detours} legs routed around keep-out boxes"]
        lines += [f"  {n}" for n in self.notes]
        return "\n".join(lines)


def plan_tour(targets: list[Target], start_xyz: Vec3, profile: SpeedProfile | Any, keep_out: tuple[Box, ...] = (),
              seed: int = 0, bounds: Box | None = None, lattice_m: float = 0.25,
              clearance_m: float = 0.15) -> Tour:
    """Plan a short open tour over `targets` starting at `start_xyz` (also used on resume).

    `profile`: a SpeedProfile, or a `DroneProfile` (flown at the controller's default rc limits).
    `bounds` limits the detour lattice (pass the grid's geofence); by default the box around all
    points and keep-out boxes, grown by 0.5 m. `seed` only orders the seeds (ties between equal tours).
    """
    t0 = time.perf_counter()
    profile = as_speed_profile(profile)
    start = tuple(float(v) for v in start_xyz)
    if len(start) != 3 or not all(math.isfinite(v) for v in start):
        raise ValueError(f"plan_tour: start_xyz must be 3 finite numbers, got {start_xyz!r}")
    for b in keep_out:
        if b.contains(start):
            raise ValueError(f"plan_tour: start {start} lies inside keep-out box {b}")
        for t in targets:
            if b.contains(t.xyz):
                raise ValueError(f"plan_tour: target {t.point_id} at {t.xyz} lies inside keep-out box {b}")
    if not targets:
        return Tour(start, [], [], [], 0.0, 0.0, time.perf_counter() - t0, "none")
    pts = np.array([start] + [t.xyz for t in targets], float)
    n = len(pts)
    # Every edge of an open path from the start reaches exactly one new target: settle once per edge.
    c = profile.flight_time(pts[:, None, :], pts[None, :, :]) + profile.settle_s
    np.fill_diagonal(c, 0.0)
    straight = c.copy()

    crossing = np.zeros((n, n), bool)
    router = None
    if keep_out:
        ii, jj = np.triu_indices(n, 1)
        for b in keep_out:
            hit = _segments_hit_box(pts[ii], pts[jj], b, _pad(pts[ii], pts[jj], b, clearance_m))
            crossing[ii[hit], jj[hit]] = crossing[jj[hit], ii[hit]] = True
        router = _router(tuple(keep_out), bounds or _default_bounds(tuple(keep_out), pts), profile, lattice_m,
                         clearance_m)

    c_ext = np.zeros((n + 1, n + 1))
    c_ext[:n, :n] = c
    seeds = {"greedy (networkx)": _nx_greedy(c), "serpentine by layer": _serpentine(pts, "z"),
             "serpentine by column": _serpentine(pts, "xy")}
    rng = np.random.default_rng(seed)
    routes: dict[tuple[int, int], list[Vec3]] = {}
    best_name, best_path, notes = "", None, []
    for name in sorted(seeds, key=lambda _: rng.random()):
        path = _improve(seeds[name], c_ext)
        for _ in range(10 if router else 0):   # lazy detours: exact cost for used crossing legs, re-improve
            new = [(int(u), int(v)) for u, v in zip(path[:-1], path[1:], strict=True)
                   if crossing[u, v] and (min(u, v), max(u, v)) not in routes]
            if not new:
                break
            for u, v in new:
                key = (min(u, v), max(u, v))
                routes[key] = router.route(tuple(pts[key[0]]), tuple(pts[key[1]]))
                c_ext[u, v] = c_ext[v, u] = profile.path_time(routes[key]) + profile.settle_s
            path = _improve(path, c_ext)
        notes.append(f"seed {name}: {_path_cost(seeds[name], c):.1f} s -> improved {_path_cost(path, c_ext):.1f} s")
        if best_path is None or _path_cost(path, c_ext) < _path_cost(best_path, c_ext) - _EPS:
            best_name, best_path = name, path

    legs, leg_s, detours = [], [], 0
    for u, v in zip(best_path[:-1], best_path[1:], strict=True):
        u, v = int(u), int(v)
        key = (min(u, v), max(u, v))
        if crossing[u, v]:
            if key not in routes:
                routes[key] = router.route(tuple(pts[key[0]]), tuple(pts[key[1]]))
            way = routes[key] if u == key[0] else routes[key][::-1]
            detours += 1
        else:
            way = [tuple(pts[u]), tuple(pts[v])]
        legs.append([tuple(float(x) for x in p) for p in way])
        leg_s.append(profile.path_time(way) + profile.settle_s)
    bound = _mst_cost(straight)
    order = [targets[int(i) - 1] for i in best_path[1:]]
    return Tour(start, order, legs, leg_s, float(sum(leg_s)), bound, time.perf_counter() - t0, best_name, detours,
                notes)


def _nx_greedy(c: np.ndarray) -> np.ndarray:
    """networkx nearest-neighbour tour from the start (node 0), closing edge dropped: an open path."""
    rows = c.tolist()  # dict-of-dicts builds the complete graph ~2x faster than from_numpy_array
    g = nx.Graph({i: {j: {"weight": w} for j, w in enumerate(r) if j != i} for i, r in enumerate(rows)})
    cycle = nx.approximation.greedy_tsp(g, source=0)
    return np.array(cycle[:-1], dtype=int)


def _mst_cost(c: np.ndarray) -> float:
    """Minimum spanning tree weight of the complete graph (scipy: ~30x faster than networkx here)."""
    w = np.where(c > 0, c, _EPS)  # csgraph reads 0 as "no edge"; equal points still are connected
    np.fill_diagonal(w, 0.0)
    return float(minimum_spanning_tree(w).sum())


@dataclass
class BatterySection:
    """Targets flown on one battery: take off (or go on), fly, capture, land where the last one is."""

    order: list[Target]
    legs: list[list[Vec3]]
    duration_s: float  # takeoff climb + legs + captures + landing descent
    drain_pct: float
    start_pct: float


def split_by_battery(tour: Tour, battery_pct: float, profile: SpeedProfile, reserve_pct: float,
                     capture_s_per_point: float, drain_pct_per_s: float) -> list[BatterySection]:
    """Cut the tour where the charge (less the reserve) runs out: land there, swap, take off, go on.

    The first section uses `battery_pct`; later ones a full (100 %) battery. If the current charge
    cannot fly even the first target, the first section has start_pct 100: swap before starting.
    """
    for name, v, lo, hi in (("battery_pct", battery_pct, 0, 100), ("reserve_pct", reserve_pct, 0, 100),
                            ("capture_s_per_point", capture_s_per_point, 0, math.inf),
                            ("drain_pct_per_s", drain_pct_per_s, _EPS, math.inf)):
        if not (isinstance(v, (int, float)) and lo <= v <= hi):
            raise ValueError(f"split_by_battery: {name} must be in [{lo}, {hi}], got {v!r}")
    if reserve_pct >= 100:
        raise ValueError(f"split_by_battery: reserve_pct {reserve_pct} leaves no usable charge")
    land = [float(_trapezoid_time(t.z, profile.vertical_mps, profile.accel_mps2)) for t in tour.order]
    sections: list[BatterySection] = []
    i, charge, climb = 0, float(battery_pct), 0.0  # climb: takeoff time before the first leg after a swap
    while i < len(tour.order):
        used, j = climb, i
        while j < len(tour.order):
            step = tour.leg_s[j] + capture_s_per_point
            if (used + step + land[j]) * drain_pct_per_s > charge - reserve_pct:
                break
            used, j = used + step, j + 1
        if j == i:
            if charge >= 100.0:
                raise ValueError(f"split_by_battery: target {tour.order[i].point_id} does not fit one full "
                                 f"battery ({(used + tour.leg_s[i] + capture_s_per_point + land[i]):.0f} s needed)")
            charge = 100.0
            continue
        dur = used + land[j - 1]
        sections.append(BatterySection(tour.order[i:j], tour.legs[i:j], dur, dur * drain_pct_per_s, charge))
        climb = land[j - 1]  # after the swap it takes off at the same spot and climbs back
        i, charge = j, 100.0
    return sections
