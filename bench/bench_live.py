"""Live localization: end-to-end latency (anchor frame received -> JSON line written) and sustained positions/s
with 3 simulated UDP sensors, at 50 Hz and 200 Hz.

Usage: .venv/bin/python bench/bench_live.py [--seconds 10] [--rates 50 200] [--drone kinematic|sim]

A small SiS (resnet backbone, f_h 32) is trained first on samples made straight from the simulated world
(CsiWorld.frames, densely along the flight path). The simulated sensors (their CSI computation included) run on
the same machine, so on a shared 2-core box the numbers are a lower bound for real sensors.
"""

from __future__ import annotations

import argparse
import io
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from collector.grid_file import load_grid
from collector.sim.direct import world_samples
from localization.checkpoint import save_checkpoint
from localization.live import run_live
from localization.signal import preprocess_stream
from localization.train import TrainConfig, train_model

GRID = Path(__file__).resolve().parent.parent / "grids" / "quick.yaml"
SQUARE = np.array([[3.0, 3.0, 1.2], [3.6, 3.0, 1.2], [3.6, 3.6, 1.2], [3.0, 3.6, 1.2]])


def along(points: np.ndarray, step: float) -> np.ndarray:
    closed = np.vstack([points, points[:1]])
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))]
    s = np.arange(0.0, cum[-1], step)
    return np.stack([np.interp(s, cum, closed[:, k]) for k in range(3)], axis=1)


def small_model(grid, path: Path) -> Path:
    torch.set_num_threads(1)
    X, m, y = world_samples(grid, along(SQUARE, 0.03), preprocess_stream, 12)
    Xv, mv, yv = world_samples(grid, along(SQUARE, 0.09) + [0.015, 0.0, 0.0], preprocess_stream, 6)
    config = TrainConfig(epochs=12, lr=1e-2, batch_size=32, f_h=32, hidden=32, moddrop_prob=0.2,
                         share_levels=(1.0,), progress=False, patience_steps=None, min_steps=0)
    return save_checkpoint(train_model("sis-resnet", X, m, y, Xv, mv, yv, config), path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rates", type=float, nargs="+", default=[50.0, 200.0])
    parser.add_argument("--drone", choices=("kinematic", "sim"), default="kinematic")
    args = parser.parse_args()
    grid = load_grid(GRID)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        model = small_model(grid, Path(tmp) / "small.pt")
        print(f"trained a small sis-resnet in {time.perf_counter() - start:.1f} s; {args.seconds:g} s per rate, "
              f"3 sensors, drone {args.drone}")
        print(f"{'rate Hz':>7s} {'pos/s':>7s} {'expected':>8s} {'p50 ms':>7s} {'p99 ms':>7s} {'max ms':>7s} "
              f"{'3-sensor':>8s} {'lines':>6s} {'anchors':>7s} {'median err m':>12s}")
        for rate in args.rates:
            stats = run_live(model, duration_s=args.seconds, rate_hz=rate, grid=grid, out=io.StringIO(),
                             path=SQUARE, drone=args.drone, speed=0.3)
            s = stats.summary()
            three = stats.by_sensor_count.get(3, 0) / max(stats.positions, 1)
            print(f"{rate:7.0f} {s['positions_per_s']:7.1f} {rate:8.0f} {s['latency_p50_ms']:7.2f} "
                  f"{s['latency_p99_ms']:7.2f} {max(stats.latency_ms):7.1f} {100 * three:7.0f}% "
                  f"{stats.positions:6d} {stats.anchor_frames:7d} {s['error_median_m']:12.3f}")


if __name__ == "__main__":
    main()
