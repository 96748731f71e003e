"""The tour: a short open path over the targets from the drone's position, each leg already routed.

Seeds: networkx `greedy_tsp` and layer-wise and column-wise serpentines; each improved by the open-path
local search (`search.improve`). Legs that cross a keep-out box are routed by the lattice router; those
detour costs are computed lazily (only for legs the tour actually uses, then the tour is improved
again) so planning stays fast. The mission flies `tour.legs` as they are: each leg holds the waypoints
to its target, so nothing is routed twice.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from collector.grid import Box, Target, Vec3
from collector.planner import search
from collector.planner.router import clearance_for, default_bounds, lattice_router, segments_hit_box
from collector.planner.speed import SpeedProfile, as_speed_profile

_EPS = 1e-9


@dataclass(frozen=True)
class Leg:
    """One leg of a tour: from `start` (the previous target, or the tour's start) through `waypoints`.

    `waypoints` ends at `target.xyz` and leaves `start` out, like `route_leg`: one element when the
    straight line is clear, more when the leg is routed around a keep-out box (`detour`).
    """

    target: Target
    start: Vec3
    waypoints: tuple[Vec3, ...]
    time_s: float  # flight + settle
    detour: bool = False

    @property
    def path(self) -> tuple[Vec3, ...]:
        """Every point of the leg, `start` first."""
        return (self.start, *self.waypoints)

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(np.asarray(self.path), axis=0), axis=1).sum())


@dataclass
class Tour:
    """An open tour from `start`: fly legs[0], capture at its target, fly legs[1], ..."""

    start: Vec3
    legs: list[Leg]
    cost_s: float  # sum of the legs' time_s
    lower_bound_s: float
    plan_s: float = 0.0
    seed_method: str = ""
    notes: list[str] = field(default_factory=list)

    @property
    def order(self) -> list[Target]:
        return [leg.target for leg in self.legs]

    @property
    def detours(self) -> int:
        return sum(leg.detour for leg in self.legs)

    @property
    def length_m(self) -> float:
        return float(sum(leg.length_m for leg in self.legs))

    @property
    def ratio(self) -> float:
        return self.cost_s / self.lower_bound_s if self.lower_bound_s > 0 else 1.0

    def report(self) -> str:
        start = ", ".join(f"{c:.2f}" for c in self.start)
        lines = [f"tour: {len(self.legs)} targets from ({start}), {self.length_m:.1f} m, "
                 f"{self.cost_s:.1f} s (flight + settle), lower bound {self.lower_bound_s:.1f} s "
                 f"(MST), ratio {self.ratio:.3f}",
                 f"  planned in {self.plan_s:.2f} s, best seed: {self.seed_method}, "
                 f"{self.detours} legs routed around keep-out boxes"]
        lines += [f"  {n}" for n in self.notes]
        return "\n".join(lines)


def _check_inputs(targets: list[Target], start_xyz: Vec3, keep_out: tuple[Box, ...]) -> Vec3:
    start = tuple(float(v) for v in start_xyz)
    if len(start) != 3 or not all(math.isfinite(v) for v in start):
        raise ValueError(f"plan_tour: start_xyz must be 3 finite numbers, got {start_xyz!r}")
    for b in keep_out:
        if b.contains(start):
            raise ValueError(f"plan_tour: start {start} lies inside keep-out box {b}")
        for t in targets:
            if b.contains(t.xyz):
                raise ValueError(f"plan_tour: target {t.point_id} at {t.xyz} lies inside keep-out box {b}")
    return start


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
    start = _check_inputs(targets, start_xyz, keep_out)
    if not targets:
        return Tour(start, [], 0.0, 0.0, time.perf_counter() - t0, "none")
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
            hit = segments_hit_box(pts[ii], pts[jj], b, clearance_for(pts[ii], pts[jj], b, clearance_m))
            crossing[ii[hit], jj[hit]] = crossing[jj[hit], ii[hit]] = True
        router = lattice_router(tuple(keep_out), bounds or default_bounds(tuple(keep_out), pts), profile, lattice_m,
                                clearance_m)

    c_ext = np.zeros((n + 1, n + 1))
    c_ext[:n, :n] = c
    seeds = {"greedy (networkx)": search.greedy(c), "serpentine by layer": search.serpentine(pts, "z"),
             "serpentine by column": search.serpentine(pts, "xy")}
    rng = np.random.default_rng(seed)
    routes: dict[tuple[int, int], list[Vec3]] = {}
    best_name, best_path, notes = "", None, []
    for name in sorted(seeds, key=lambda _: rng.random()):
        path = search.improve(seeds[name], c_ext)
        for _ in range(10 if router else 0):   # lazy detours: exact cost for used crossing legs, re-improve
            new = [(int(u), int(v)) for u, v in zip(path[:-1], path[1:], strict=True)
                   if crossing[u, v] and (min(u, v), max(u, v)) not in routes]
            if not new:
                break
            for u, v in new:
                key = (min(u, v), max(u, v))
                routes[key] = router.route(tuple(pts[key[0]]), tuple(pts[key[1]]))
                c_ext[u, v] = c_ext[v, u] = profile.path_time(routes[key]) + profile.settle_s
            path = search.improve(path, c_ext)
        notes.append(f"seed {name}: {search.path_cost(seeds[name], c):.1f} s -> improved "
                     f"{search.path_cost(path, c_ext):.1f} s")
        if best_path is None or search.path_cost(path, c_ext) < search.path_cost(best_path, c_ext) - _EPS:
            best_name, best_path = name, path

    legs = []
    for u, v in zip(best_path[:-1], best_path[1:], strict=True):
        u, v = int(u), int(v)
        key = (min(u, v), max(u, v))
        if crossing[u, v]:
            if key not in routes:
                routes[key] = router.route(tuple(pts[key[0]]), tuple(pts[key[1]]))
            way = routes[key] if u == key[0] else routes[key][::-1]
        else:
            way = [tuple(pts[u]), tuple(pts[v])]
        way = [tuple(float(x) for x in p) for p in way]
        legs.append(Leg(targets[v - 1], way[0], tuple(way[1:]), profile.path_time(way) + profile.settle_s,
                        bool(crossing[u, v])))
    return Tour(start, legs, float(sum(leg.time_s for leg in legs)), search.mst_cost(straight),
                time.perf_counter() - t0, best_name, notes)
