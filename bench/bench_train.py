"""Training throughput and inference latency of SiS (each backbone) and the single-task baseline on the CPU.

Usage: .venv/bin/python bench/bench_train.py [--threads 1] [--n 2048] [--kinds sis-mobilenet ...]

Training samples/s is measured through train_model (the real loop: ModDrop, share tasks, loss, optimiser, one
small validation pass per epoch) at batch 32 (the paper's) and at the fast preset's batch. The authors' reference
loop runs at about 900 samples/s on one core with their per-batch preprocessing, batch 32. Latency is one fix
(one sample, 3 sensors, batch 1) through the model in inference mode; the target is under 2 ms on one core.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch

from localization.train import TrainConfig, train_model

REFERENCE_TRAIN_SAMPLES_PER_S = 900
KINDS = ("sis-mobilenet", "sis-resnet", "sis-inception", "single-task-mobilenet")


def synthetic(n: int, f: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    y = rng.uniform([0, 0, 0.6], [5, 5, 2.0], (n, 3)).astype(np.float32)
    proj = np.random.default_rng(1234).normal(size=(3, f, 3))  # one fixed "room" for every split
    X = np.stack([10 + 3 * np.tanh(0.4 * (y - 2.5) @ proj[s].T) for s in range(3)], axis=1)
    return X.astype(np.float32), np.ones((n, 3), bool), y


def train_rate(kind: str, data, val, config: TrainConfig) -> float:
    trained = train_model(kind, *data, *val, config)
    return len(data[0]) * len(trained.history) / trained.wall_time_s


def latency_ms(model: torch.nn.Module, f: int, repeats: int) -> tuple[float, float]:
    x, mask = torch.rand(1, 3, f) * 30, torch.ones(1, 3, dtype=torch.bool)
    times = []
    with torch.inference_mode():
        for _ in range(20):
            model(x, mask)
        for _ in range(repeats):
            start = time.perf_counter()
            model(x, mask)
            times.append(time.perf_counter() - start)
    ms = 1e3 * np.array(times)
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--n", type=int, default=2048, help="training rows per timed epoch")
    parser.add_argument("--f", type=int, default=52)
    parser.add_argument("--repeats", type=int, default=500, help="batch-1 forward passes for the latency")
    parser.add_argument("--kinds", nargs="+", default=list(KINDS))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    data, val = synthetic(args.n, args.f), synthetic(256, args.f, seed=1)
    fast = TrainConfig.fast(epochs=2, patience_steps=None, min_steps=0, progress=False)
    paper_batch = dataclasses.replace(fast, batch_size=32, schedule="none", lr=1e-4)
    batched = synthetic(8192, args.f, seed=2)

    print(f"torch {torch.__version__}, {args.threads} thread(s), f={args.f}, {args.n} rows/epoch; "
          f"authors' reference loop ~{REFERENCE_TRAIN_SAMPLES_PER_S} samples/s (1 core, batch 32)")
    header = (f"{'kind':24s} {'train/s b32':>11s} {f'train/s b{fast.batch_size}':>12s} {'p50 ms':>7s} {'p99 ms':>7s} "
              f"{'infer/s b4096':>13s} {'params':>7s}")
    print(header)
    for kind in args.kinds:
        rate_32 = train_rate(kind, data, val, paper_batch)
        trained = train_model(kind, *data, *val, fast)
        rate_fast = args.n * len(trained.history) / trained.wall_time_s
        p50, p99 = latency_ms(trained.model, args.f, args.repeats)
        start = time.perf_counter()
        trained.predict(batched[0], batched[1])
        infer = len(batched[0]) / (time.perf_counter() - start)
        params = sum(p.numel() for p in trained.model.parameters())
        print(f"{kind:24s} {rate_32:11.0f} {rate_fast:12.0f} {p50:7.2f} {p99:7.2f} {infer:13.0f} {params:7d}")


if __name__ == "__main__":
    main()
