"""k-fold cross-validation folds for small sets: by session, else by time block within each capture."""

import numpy as np

from localization.dataset import Dataset
from localization.splits import cv_folds


def dataset(counts: list[int], sessions: list[int] | None = None) -> Dataset:
    point = np.repeat(np.arange(len(counts)), counts)
    n = len(point)
    t = np.concatenate([np.arange(c) * 0.02 for c in counts])
    session = np.zeros(n, int) if sessions is None else np.repeat(sessions, counts)
    return Dataset(np.zeros((n, 3, 4), np.float32), np.ones((n, 3), bool), np.zeros((n, 3), np.float32),
                   session, point, np.zeros(n, int), t, np.zeros((n, 3)), np.zeros((n, 3)))


def test_time_blocks_keep_neighbouring_frames_together_and_cover_every_row():
    ds = dataset([30, 1, 2, 1, 1, 2, 12])
    folds = cv_folds(ds, np.arange(len(ds)), k=3)
    assert len(folds) == 3 and sorted(np.concatenate(folds).tolist()) == list(range(len(ds)))
    long = np.flatnonzero(ds.point_id == 0)
    for f in folds:
        rows = np.intersect1d(f, long)
        assert len(rows) == 10 and (np.diff(np.sort(rows)) == 1).all()  # one contiguous block of 10 frames
    two = np.flatnonzero(ds.point_id == 2)
    assert len({j for j, f in enumerate(folds) for r in two if r in f}) == 2  # a 2-sample capture spans 2 folds


def test_several_sessions_fold_by_session():
    ds = dataset([5, 5, 5, 5], sessions=[0, 0, 1, 2])
    folds = cv_folds(ds, np.arange(len(ds)), k=5)
    assert [len(f) for f in folds] == [10, 5, 5]
    assert all(len(np.unique(ds.session[f])) == 1 for f in folds)
