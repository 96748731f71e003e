"""Downward camera benchmark: render and detect+pose time per 320 x 240 frame, pose error per height.

    .venv/bin/python bench/bench_vision.py [--grid grids/5x5.yaml] [--poses 200]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from collector.frames import camera_position  # noqa: E402
from collector.grid_file import load_grid  # noqa: E402
from collector.sim.camera import FloorCamera  # noqa: E402
from collector.vision import EstimatorConfig, MarkerDetector, PoseEstimator  # noqa: E402

OFFSET = np.array([0.03, 0.0, -0.01])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", default=str(Path(__file__).resolve().parents[1] / "grids" / "5x5.yaml"))
    ap.add_argument("--poses", type=int, default=200, help="random poses per height")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    grid = load_grid(args.grid)
    camera, detector = FloorCamera(grid.aruco, seed=args.seed), MarkerDetector(grid.aruco, camera_offset=OFFSET)
    config = EstimatorConfig()
    rng = np.random.default_rng(args.seed)
    (x0, y0), (sx, sy) = grid.origin, grid.size
    render_s = detect_s = 0.0
    frames = 0
    print(f"grid {grid.name}: {len(grid.aruco.markers)} markers, {args.poses} poses per height, "
          f"tilt ~N(0, 2 deg), any yaw, ToF noise 0.5 cm")
    print(f"{'height m':>8} {'found':>6} {'markers':>7} {'xy med cm':>9} {'xy p95 cm':>9} {'xy max cm':>9} "
          f"{'z med cm':>8} {'yaw p95 deg':>11}")
    for height in grid.heights:
        xy, z, yaw_err, markers, found = [], [], [], [], 0
        for _ in range(args.poses):
            body = np.array([x0 + rng.uniform(0, sx), y0 + rng.uniform(0, sy), height])
            yaw = rng.uniform(-180.0, 180.0)
            pitch, roll = np.clip(rng.normal(0.0, 2.0, 2), -6.0, 6.0)
            tof = height / (math.cos(math.radians(pitch)) * math.cos(math.radians(roll))) * 100 + rng.normal(0, 0.5)
            t0 = time.perf_counter()
            image = camera.render(camera_position(body, yaw, pitch, roll, OFFSET), yaw, pitch, roll)
            t1 = time.perf_counter()
            pose = PoseEstimator(detector, config).update(0.0, image, tof, pitch, roll)
            t2 = time.perf_counter()
            render_s, detect_s, frames = render_s + t1 - t0, detect_s + t2 - t1, frames + 1
            if not pose.valid:
                continue
            found += 1
            xy.append(math.hypot(pose.x - body[0], pose.y - body[1]) * 100)
            z.append(abs(pose.z - height) * 100)
            yaw_err.append(abs((pose.yaw_deg - yaw + 180.0) % 360.0 - 180.0))
            markers.append(pose.n_markers)
        if not xy:
            print(f"{height:8.2f} {0:6d}  no pose found")
            continue
        print(f"{height:8.2f} {found:6d} {np.median(markers):7.0f} {np.median(xy):9.2f} {np.percentile(xy, 95):9.2f} "
              f"{max(xy):9.2f} {np.median(z):8.2f} {np.percentile(yaw_err, 95):11.2f}")
    print(f"render {render_s / frames * 1e3:.2f} ms/frame, detect+pose {detect_s / frames * 1e3:.2f} ms/frame "
          f"({camera.intrinsics.width} x {camera.intrinsics.height}, {frames} frames)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
