"""SiS's fingerprint memory on the three splits that pull it different ways (docs/small-data.md):

* small: experiment 6's 1,000-sample authors'-format set (positions repeat, ~2 samples each);
* session: four simulated 5x5 sessions, sessions 0-2 train, 3 tests (every test position seen, drift between);
* points: experiment 5's held-out points over the same four sessions (121 point-heights never trained on).

For each it trains SiS-ResNet once as `localize evaluate` does (the network part of zoo.NeuralModel.fit) and
keeps that training under --cache, so the memory's choice on validation (the fast part) can be rerun on the
same networks after a change to localization/models/memory.py. It prints SiS with its memory, its regression
alone (a diagnostic), kNN (k and distance chosen on validation) and 1-NN, split into test samples at
positions seen / not seen in training, and what the memory chose. Nothing is chosen on the test set.

The sessions are simulated into --data once (`localize simulate --grid grids/5x5.yaml --session N --frames 60`
for N = 0..3, the same run as `collector.rig.simulate_session`) and reused.

Usage: OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python bench/bench_memory.py [--splits small,session,points]
       [--data /tmp/gate_data] [--cache /tmp/gate_data/cache] [--seed 0] [--retrain] [--unseen-share 0.5]
Done when (issue 11): small: SiS within 10 % of the best model, the best at or below 1-NN; session and points:
SiS at or below 0.548 m / 0.961 m and at least 15 % ahead of kNN.
"""

from __future__ import annotations

import argparse
import pickle
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from localization import zoo
from localization.dataset import load_dataset
from localization.evaluate import Data, EvalSettings, _cap, prepare
from localization.signal import Preprocess
from localization.smalldata import import_small_set
from localization.splits import cv_folds

SESSIONS = 4


def small(s: EvalSettings, root: Path) -> Data:
    folder = root / "small"
    if not (folder / "test").exists():
        import_small_set(folder, s.small_spec)
    tr, te = load_dataset([folder / "train"]), load_dataset([folder / "test"])
    return Data(tr, tr.subset(np.arange(0)), te, "small set", folds=cv_folds(tr, np.arange(len(tr)), s.cv_folds))


def sessions(root: Path) -> list[Path]:
    runs = [root / "sessions" / f"s{i}" for i in range(SESSIONS)]
    for i, run in enumerate(runs):
        if not (run / "meta.json").exists():
            from collector.grid_file import load_grid
            from collector.rig import simulate_session

            grid = Path(__file__).resolve().parents[1] / "grids" / "5x5.yaml"
            simulate_session(load_grid(grid), run.parent, session=i, seed=0, frames=60, name=run.name)
    return runs


def split_data(name: str, s: EvalSettings, root: Path) -> Data:
    if name == "small":
        return small(s, root)
    runs = sessions(root)
    if name == "session":
        return prepare(runs[:3], [runs[3]], Preprocess(), s)
    data = prepare(runs, None, Preprocess(), s, split="points")  # as experiment 5: side_max_train samples
    idx = _cap(np.arange(len(data.train)), s.side_max_train, 1)
    return Data(data.train.subset(idx), data.val, data.test, data.note)


def train(model: zoo.NeuralModel, data: Data, seed: int) -> dict:
    """The network part of the fit, with the arguments localization.evaluate._fit gives it."""
    tr = data.train
    if data.folds is not None:
        return model.train(tr.X, tr.mask, tr.y, seed=seed, groups=tr.session, folds=data.folds)
    return model.train(tr.X, tr.mask, tr.y, data.val.X, data.val.mask, data.val.y, seed=seed, groups=tr.session,
                       val_groups=data.val.session)


def seen_positions(train_y: np.ndarray, test_y: np.ndarray, radius_m: float = 0.15) -> np.ndarray:
    """Test rows within radius_m of some training label (simulated sessions label where the drone hovered,
    a few cm from the grid point; the small set labels the grid point itself)."""
    from sklearn.neighbors import NearestNeighbors

    d, _ = NearestNeighbors(n_neighbors=1).fit(train_y).kneighbors(test_y)
    return d[:, 0] < radius_m


def report(label: str, pred: np.ndarray, data: Data, seen: np.ndarray, note: str = "") -> float:
    e = np.linalg.norm(pred - data.test.y, axis=1)
    def part(rows: np.ndarray) -> str:
        return f"{e[rows].mean():7.3f}" if rows.any() else "      -"
    print(f"  {label:22s} {e.mean():7.3f} {np.median(e):7.3f} {part(seen)} {part(~seen)}  {note}", flush=True)
    return float(e.mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--splits", default="small,session,points")
    parser.add_argument("--data", type=Path, default=Path("/tmp/gate_data"))
    parser.add_argument("--cache", type=Path, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--model", default="sis-resnet")
    parser.add_argument("--retrain", action="store_true", help="ignore a cached training")
    parser.add_argument("--unseen-share", type=float, default=None,
                        help="another prior for memory.view_weights than TrainConfig's memory_unseen_share")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cache = args.cache or args.data / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    s = EvalSettings(jobs=1)
    if args.unseen_share is not None:
        s.train_config = replace(s.train_config, memory_unseen_share=args.unseen_share)
    for name in args.splits.split(","):
        data = split_data(name, s, args.data)
        pool_y = data.train.y if data.folds is not None else np.concatenate([data.train.y, data.val.y])
        seen = seen_positions(pool_y, data.test.y)
        print(f"{name}: {len(data.train)} train, {len(data.val)} validation, {len(data.test)} test "
              f"({seen.mean():.0%} at seen positions)", flush=True)
        print(f"  {'model':22s} {'mean m':>7s} {'median':>7s} {'seen':>7s} {'unseen':>7s}  chosen on validation")
        for ref in ("knn1", "knn"):
            m = zoo.make(ref)
            if data.folds is not None:
                m.fit(data.train.X, data.train.mask, data.train.y, groups=data.train.session, folds=data.folds)
            else:
                m.fit(data.train.X, data.train.mask, data.train.y, data.val.X, data.val.mask, data.val.y,
                      groups=data.train.session, val_groups=data.val.session)
            report(ref, m.predict(data.test.X, data.test.mask), data, seen, m.chosen)
        path = cache / f"{name}-{args.model}-seed{args.seed}.pkl"
        model = zoo.make(args.model, s.train_config)
        if path.exists() and not args.retrain:
            trained = pickle.loads(path.read_bytes())
        else:
            t0 = time.perf_counter()
            trained = train(model, data, args.seed)
            trained["train_s"] = time.perf_counter() - t0
            path.write_bytes(pickle.dumps(trained))
        t0 = time.perf_counter()
        model.attach(trained)
        choose_s = time.perf_counter() - t0
        report(f"{args.model} regression", model.trained.regress(data.test.X, data.test.mask), data, seen,
               "(diagnostic: the network alone)")
        report(args.model, model.predict(data.test.X, data.test.mask), data, seen,
               f"{model.chosen} [train {trained['train_s']:.0f} s, memory choice {choose_s:.0f} s]")


if __name__ == "__main__":
    main()
