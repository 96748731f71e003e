"""Planner benchmark: wall time, tour cost against the MST lower bound, tour length, for a grid.

    .venv/bin/python bench/bench_planner.py [--grid grids/5x5.yaml] [--pillar] [--resume 300]

Cases: the full grid from the take-off pad; optionally with a pillar keep-out box in the middle
(detours); optionally a resume with only the last N targets, from mid-room. The ratio is
cost / MST bound (MST <= optimum, so the true gap to the optimum is at most ratio - 1).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

from collector.grid import Box
from collector.grid_file import load_grid
from collector.planner import SpeedProfile, plan_tour


def run(name: str, targets, start, profile, keep_out, bounds) -> None:
    t0 = time.perf_counter()
    tour = plan_tour(targets, start, profile, keep_out=keep_out, bounds=bounds)
    wall = time.perf_counter() - t0
    print(f"{name:<28} {len(targets):>5} pts  plan {wall:6.2f} s  cost {tour.cost_s:8.1f} s  "
          f"bound {tour.lower_bound_s:8.1f} s  ratio {tour.ratio:.4f}  length {tour.length_m:6.1f} m  "
          f"detours {tour.detours:>2}  seed: {tour.seed_method}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grid", default="grids/5x5.yaml")
    ap.add_argument("--pillar", action="store_true", help="also plan around a 1 m pillar in the middle")
    ap.add_argument("--resume", type=int, default=300, help="also plan the last N targets from mid-room (0: skip)")
    args = ap.parse_args()
    grid = load_grid(args.grid)
    start = (grid.origin[0], grid.origin[1], 0.0)
    cx, cy = grid.origin[0] + grid.size[0] / 2, grid.origin[1] + grid.size[1] / 2
    profiles = {"default": SpeedProfile(), "slow vertical": SpeedProfile(vertical_mps=0.15)}
    for label, profile in profiles.items():
        print(f"-- profile {label}: {profile}")
        run("full grid", grid.targets(), start, profile, (), grid.geofence)
        if args.pillar:
            pillar = Box((cx - 0.6, cy - 0.6, 0.0), (cx + 0.6, cy + 0.6, grid.geofence.max[2]))
            g2 = dataclasses.replace(grid, keep_out=(pillar,))
            run("full grid, pillar", g2.targets(), start, profile, (pillar,), grid.geofence)
        if args.resume:
            run(f"resume last {args.resume}", grid.targets()[-args.resume:], (cx, cy, 1.2), profile, (),
                grid.geofence)


if __name__ == "__main__":
    main()
