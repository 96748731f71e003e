"""Train / validation / test splits that never leak.

- `by_session`: the paper's protocol: some sessions train, a separate session tests.
- `by_points`: held-out positions: point-heights never seen in training (all sessions).
- `by_time`: one run only: within each point, the first part of the capture trains and the last
  part tests, with a gap between them so neighbouring, correlated frames never straddle the split.
A validation split always comes out of the training part (`validation_split`), never the test set.
Small training sets are validated by k-fold cross-validation instead (`cv_folds`): folds cut by session,
or by time block within each capture, never by single neighbouring frames of a long capture.
All functions return index arrays into the dataset.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from localization.dataset import Dataset


@dataclass
class Split:
    train: np.ndarray
    val: np.ndarray
    test: np.ndarray
    kind: str
    note: str = ""


def _time_rank(ds: Dataset, idx: np.ndarray) -> np.ndarray:
    """Position (0..1) of each sample in time within its (run, point) group."""
    rank = np.zeros(len(idx))
    key = ds.run[idx].astype(np.int64) * 10_000_000 + ds.point_id[idx]
    order = np.lexsort((ds.t[idx], key))
    k_sorted = key[order]
    bounds = np.flatnonzero(np.r_[True, k_sorted[1:] != k_sorted[:-1], True])
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        rank[order[a:b]] = np.arange(b - a) / max(b - a - 1, 1)
    return rank


def time_blocks(ds: Dataset, idx: np.ndarray, tail: float, gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Split idx per point: the first (1 - tail - gap) of each point's samples, and the last `tail`."""
    rank = _time_rank(ds, idx)
    return idx[rank < 1.0 - tail - gap], idx[rank >= 1.0 - tail]


def validation_split(ds: Dataset, train: np.ndarray, share: float = 0.15, gap: float = 0.05) -> tuple:
    """Validation from training data only: the last `share` of every training point's samples."""
    return time_blocks(ds, train, share, gap)


def cv_folds(ds: Dataset, idx: np.ndarray, k: int = 3, seed: int = 0) -> list[np.ndarray]:
    """k folds of positions into idx (the rows ds[idx]): one per session when idx spans several sessions
    (the test is a new session), else contiguous time blocks of each capture (run, point): a capture's
    samples in time order are cut into k blocks and block j goes to fold (j + offset) mod k, with a random
    offset per capture so that captures shorter than k samples spread over every fold."""
    sessions = np.unique(ds.session[idx])
    if len(sessions) > 1:
        return [np.flatnonzero(ds.session[idx] == s) for s in sessions]
    if k < 2:
        raise ValueError(f"cv_folds: k must be >= 2, got {k}")
    key = ds.run[idx].astype(np.int64) * 10_000_000 + ds.point_id[idx]
    order = np.lexsort((ds.t[idx], key))
    k_sorted = key[order]
    bounds = np.flatnonzero(np.r_[True, k_sorted[1:] != k_sorted[:-1], True])
    rng = np.random.default_rng(seed)
    fold = np.zeros(len(idx), dtype=int)
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        block = (np.arange(b - a) * k) // (b - a)
        fold[order[a:b]] = (block + rng.integers(k)) % k
    return [np.flatnonzero(fold == j) for j in range(k) if (fold == j).any()]


def by_session(ds: Dataset, test_sessions: tuple[int, ...] | None = None, val_share: float = 0.15) -> Split:
    sessions = sorted(int(s) for s in np.unique(ds.session))
    if len(sessions) < 2:
        raise ValueError(f"a session split needs at least two sessions, the data has {sessions}")
    test_sessions = tuple(test_sessions) if test_sessions is not None else (sessions[-1],)
    missing = [s for s in test_sessions if s not in sessions]
    if missing:
        raise ValueError(f"test sessions {missing} not in the data (sessions: {sessions})")
    is_test = np.isin(ds.session, test_sessions)
    train, val = validation_split(ds, np.flatnonzero(~is_test), val_share)
    train_sessions = [s for s in sessions if s not in test_sessions]
    return Split(train, val, np.flatnonzero(is_test), "session",
                 f"train sessions {train_sessions}, test sessions {list(test_sessions)}")


def by_points(ds: Dataset, test_share: float = 0.2, seed: int = 0, val_share: float = 0.15) -> Split:
    points = np.unique(ds.point_id)
    rng = np.random.default_rng(seed)
    n_test = max(1, int(round(test_share * len(points))))
    if n_test >= len(points):
        raise ValueError(f"held-out points: {len(points)} points are too few to hold out {test_share:.0%}")
    test_points = rng.choice(points, n_test, replace=False)
    is_test = np.isin(ds.point_id, test_points)
    train, val = validation_split(ds, np.flatnonzero(~is_test), val_share)
    return Split(train, val, np.flatnonzero(is_test), "points",
                 f"{n_test} of {len(points)} point-heights held out (seed {seed})")


def by_time(ds: Dataset, test_share: float = 0.3, gap: float = 0.05, val_share: float = 0.15) -> Split:
    rest, test = time_blocks(ds, np.arange(len(ds)), test_share, gap)
    train, val = validation_split(ds, rest, val_share, gap)
    return Split(train, val, test, "time", f"last {test_share:.0%} of each point tests, gap {gap:.0%}")


def default_split(ds: Dataset) -> Split:
    """Session split when there are several sessions, else the time split within points."""
    return by_session(ds) if len(np.unique(ds.session)) > 1 else by_time(ds)


def subsample(idx: np.ndarray, share: float, seed: int) -> np.ndarray:
    """A random `share` of idx (the training-share experiment), sorted, at least one."""
    if not 0.0 < share <= 1.0:
        raise ValueError(f"share must be in (0, 1], got {share}")
    if share == 1.0:
        return idx
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(idx, max(1, int(round(share * len(idx)))), replace=False))
