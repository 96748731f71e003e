"""Fingerprint memory: SiS keeps its training fingerprints and retrieves them where a query matches one.

Why (docs/small-data.md has the measurements): where positions repeat between training and test and the
fingerprints are stable, a 1-NN lookup is exact at every seen position, and a regressor trained on ~2 samples
per position cannot match it; on positions never seen, or across sessions whose fingerprints drift, the
regressor interpolates where retrieval cannot. So SiS predicts

    pred(q) = w(q) * retrieved(q) + (1 - w(q)) * regressed(q),    w(q) = 1 / (1 + (d(q) / t)^4)

d(q) is the distance from q to its nearest memory fingerprint, in units of the memory's own typical spacing
d_ref (median distance from a memory row to its nearest other row), so one threshold t means the same for
any feature scale. retrieved(q) is the inverse-distance mean of the k nearest memory labels. t = 0 is plain
regression; a large t retrieves every query that has a near twin. k and t are chosen on validation
predictions (`choose`), never on the test set. Fingerprints are compared in a chosen space: "embedding" (the
fused head's input, i.e. SiS's own learned features) or "input" (its standardised amplitudes).
"""

from __future__ import annotations

import math

import numpy as np
from sklearn.neighbors import NearestNeighbors

# No t = inf: a query far from every training fingerprint (an unseen position) always falls back to the
# regression, even when the validation rows, all near some fingerprint, cannot tell t = 8 from t = inf.
THRESHOLDS = (0.0, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 5.0, 8.0)
NEIGHBOURS = (1, 3)
SPACES = ("off", "embedding", "input")
UNSEEN_RADIUS_M = 0.25  # half the grid pitch: rows labelled closer belong to the query's own position
CANDIDATES = 256  # neighbours searched when rows near the query's own position are skipped
_EPS = 1e-9


def gate(d: np.ndarray, t: float) -> np.ndarray:
    """Retrieval weight w in [0, 1] for distances d (units of d_ref) and threshold t."""
    if t == 0:
        return np.zeros_like(d)
    if math.isinf(t):
        return np.ones_like(d)
    return 1.0 / (1.0 + (d / t) ** 4)


def blend(regressed: np.ndarray, retrieved: np.ndarray, d: np.ndarray, t: float) -> np.ndarray:
    w = gate(d, t)[:, None]
    return (w * retrieved + (1.0 - w) * regressed).astype(np.float32)


class FingerprintMemory:
    """Feature rows F (N, D) with labels y (N, 3) and optional groups (N,) (e.g. sessions)."""

    def __init__(self, F: np.ndarray, y: np.ndarray, groups: np.ndarray | None = None):
        if len(F) < 2 or len(F) != len(y):
            raise ValueError(f"FingerprintMemory: need >= 2 rows with labels, got {len(F)} rows, {len(y)} labels")
        self.F, self.y = np.asarray(F, np.float32), np.asarray(y, np.float64)
        self.groups = None if groups is None else np.asarray(groups)
        self._index: dict = {}
        d, _ = self._nn(None).kneighbors(self.F, 2)
        spacing = d[:, 1][d[:, 1] > _EPS]
        self.d_ref = float(np.median(spacing)) if len(spacing) else 1.0

    def _nn(self, exclude) -> NearestNeighbors:
        if exclude not in self._index:
            rows = np.arange(len(self.F)) if exclude is None else np.flatnonzero(self.groups != exclude)
            if len(rows) == 0:
                raise ValueError(f"FingerprintMemory: no rows outside group {exclude!r}")
            self._index[exclude] = (NearestNeighbors().fit(self.F[rows]), rows)
        return self._index[exclude][0]

    def query(self, F: np.ndarray, k: int = 1, groups: np.ndarray | None = None, away_from: np.ndarray | None = None,
              radius_m: float = UNSEEN_RADIUS_M) -> tuple[np.ndarray, np.ndarray]:
        """(retrieved positions (N, 3), nearest distance / d_ref (N,)). With `groups`, a query never retrieves
        memory rows of its own group (validation that mimics a new session); with `away_from` (N, 3), never a
        row labelled within radius_m of that position (validation that mimics a position never trained on)."""
        F = np.asarray(F, np.float32)
        out, dist = np.zeros((len(F), 3)), np.zeros(len(F))
        keys = [None] if groups is None or self.groups is None else list(np.unique(groups))
        for key in keys:
            q = np.arange(len(F)) if key is None else np.flatnonzero(groups == key)
            rows = self._index_rows(key)
            n = min(len(rows), k if away_from is None else CANDIDATES)
            d, i = self._nn(key).kneighbors(F[q], n)
            if away_from is not None:  # keep the k nearest candidates far enough from the query's own position
                far = np.linalg.norm(self.y[rows[i]] - away_from[q][:, None, :], axis=2) >= radius_m
                far[~far.any(axis=1), -1] = True  # none far enough among the candidates: the farthest one
                pick = np.argsort(~far, axis=1, kind="stable")[:, :k]
                d, i = np.take_along_axis(d, pick, 1), np.take_along_axis(i, pick, 1)
                keep = np.take_along_axis(far, pick, 1)
            else:
                keep = np.ones(d.shape, bool)
            w = keep / (d + _EPS * self.d_ref)
            out[q] = (w[:, :, None] * self.y[rows[i]]).sum(axis=1) / w.sum(axis=1, keepdims=True)
            dist[q] = d[:, 0] / self.d_ref
        return out.astype(np.float32), dist

    def _index_rows(self, key) -> np.ndarray:
        self._nn(key)
        return self._index[key][1]


def choose(regressed: np.ndarray, retrieved: dict[int, tuple[np.ndarray, np.ndarray]], y: np.ndarray
           ) -> dict:
    """The (k, t) of lowest mean validation error; ties go to the plainer model (smaller t, then k).

    `retrieved[k]` = (retrieved positions, distances) of the validation rows. Returns k, t, the validation
    mean error of the choice and of plain regression, and every candidate's score."""
    scores = {}
    for k, (ret, d) in retrieved.items():
        for t in THRESHOLDS:
            scores[(k, t)] = float(np.linalg.norm(blend(regressed, ret, d, t) - y, axis=1).mean())
    plain = scores[(min(retrieved), 0.0)]
    best = min(scores, key=lambda kt: (round(scores[kt], 4), kt[1], kt[0]))
    return {"k": best[0], "t": best[1], "val_mean_error_m": scores[best], "val_regression_only_m": plain,
            "scores": {f"k={k},t={t}": v for (k, t), v in scores.items()}}
