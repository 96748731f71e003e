"""Collection benchmark: the whole 5x5 mission in the simulator, vision in the loop.

Prints wall time, simulated flight time and the ratio (target: >= 40x real time, under 3 minutes),
the share of flight time spent capturing (target >= 0.75), tour cost against its lower bound
(target within 5 %), the pose-estimate (label) error against the simulator's truth, and frames lost.

    python bench/bench_collect.py [--grid grids/5x5.yaml] [--no-rerun]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from collector.collect import CollectOptions, collect

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--grid", type=Path, default=ROOT / "grids" / "5x5.yaml")
    ap.add_argument("--no-rerun", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        r = collect(CollectOptions(grid=args.grid, out=Path(tmp), progress=False, rerun=not args.no_rerun))
        wall = time.perf_counter() - t0
        s = r.summary
        frames = sum(s["frames_per_sensor"].values())
        lost = sum(s["lost_per_sensor"].values())
        print(f"collect {args.grid.name}: {s['points_done']} point-heights, {frames} frames")
        print(f"  wall time                 {wall:8.1f} s   (target < 180 s for 5x5)")
        flight, share = s["flight_time_s"], s["capture_time_s"] / max(s["flight_time_s"], 1e-9)
        ratio = s["tour_cost_s"] / max(s["tour_lower_bound_s"], 1e-9)
        print(f"  simulated flight time     {flight:8.1f} s   -> {flight / wall:.1f}x real time (target >= 40x)")
        print(f"  share capturing           {share:8.3f}     (target >= 0.75)")
        print(f"  tour cost / lower bound   {s['tour_cost_s']:.0f} s / {s['tour_lower_bound_s']:.0f} s = "
              f"{ratio:.4f} (target <= 1.05); length {s['tour_length_m']} m")
        print(f"  label error x-y           median {100 * s['label_error_xy_median_m']:.2f} cm, "
              f"p95 {100 * s['label_error_xy_p95_m']:.2f} cm; z median {100 * s['label_error_z_median_m']:.2f} cm")
        print(f"  frames lost               {lost} of {frames + lost} ({100 * lost / max(frames + lost, 1):.2f} %), "
              f"re-captures {s['recaptures']}, missing sensor-points {s['missing_sensor_points']}")


if __name__ == "__main__":
    main()
