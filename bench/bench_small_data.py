"""The small-data experiment on its own: a 1,000-sample authors'-format set from the simulated world
(localization.smalldata, docs/small-data.md), imported as a user would, every model fitted as
`localize evaluate` fits it (k-fold CV by time block, choices on validation, refit on all), scored on the
separate test capture, split into test samples at positions seen / not seen in training.

Usage: .venv/bin/python bench/bench_small_data.py [--models sis-resnet,knn,knn1] [--seeds 1] [--min-steps 1500]
Done when (issue 11): the best model is at or below knn1, and SiS within 10 % of the best.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from localization.evaluate import EvalSettings, fit_and_score, small_data
from localization.train import TrainConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", default="sis-resnet,single-task,loclite,sslul,knn,knn1")
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--min-steps", type=int, default=TrainConfig().min_steps)
    args = parser.parse_args()
    torch.set_num_threads(1)
    s = EvalSettings(jobs=1)
    s.train_config = TrainConfig(epochs=16, min_steps=args.min_steps, patience_steps=800, progress=False)
    with tempfile.TemporaryDirectory() as tmp:
        data = small_data(s, Path(tmp))
    print(data.note)
    seen = np.array([(np.abs(data.train.y - p).sum(axis=1) < 1e-3).any() for p in data.test.y])
    print(f"{'model':14s} {'mean m':>7s} {'seen':>6s} {'unseen':>7s} {'train s':>8s}  chosen on validation")
    for name in args.models.split(","):
        for seed in range(args.seeds):
            t0 = time.perf_counter()
            m = fit_and_score(name, data, seed, s)
            e = m["_errors"]
            print(f"{name:14s} {e.mean():7.3f} {e[seen].mean():6.3f} {e[~seen].mean():7.3f} "
                  f"{time.perf_counter() - t0:8.0f}  {m.get('chosen', '')}", flush=True)


if __name__ == "__main__":
    main()
