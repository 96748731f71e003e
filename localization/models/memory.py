"""Fingerprint memory: SiS keeps its training fingerprints and retrieves them where a query matches one.

Why (docs/small-data.md has the measurements): where positions repeat between training and test and the
fingerprints are stable, a 1-NN lookup is exact at every seen position, and a regressor trained on ~2 samples
per position cannot match it; on positions never seen, or across sessions whose fingerprints drift, the
regressor interpolates where retrieval cannot. So SiS predicts

    pred(q) = w(q) * retrieved(q) + (1 - w(q)) * regressed(q),
    w(q) = 1 / (1 + (d(q) / t)^4) * 1 / (1 + (r(q) / rho)^8)

d(q) is the distance from q to its nearest memory fingerprint, in units of the memory's own typical spacing
d_ref (median distance from a memory row to its nearest other row), so one threshold t means the same for
any feature scale. r(q) = d(q) / d_other(q) is a distinctiveness (Lowe's ratio) test: d_other is the distance
to the nearest row labelled at least UNSEEN_RADIUS_M away from the nearest row's label; a repeat visit to a
stable fingerprint has r << 1, a query between positions r ~ 1. retrieved(q) is the inverse-distance mean of
the k nearest memory labels. t = 0 is plain regression, rho = inf switches the ratio test off. k, t and rho
are chosen on validation predictions (`choose`), never on the test set, with each validation row scored as it
comes and as a position never trained on (`view_weights` weighs the two by the data's own share of unseen
positions, or by a prior where it has none). Fingerprints are compared in a chosen space: "embedding" (the fused
head's input, SiS's own learned features) or "input" (its standardised amplitudes).
"""

from __future__ import annotations

import math

import numpy as np
from sklearn.neighbors import NearestNeighbors

# No t = inf: a query far from every training fingerprint (an unseen position) always falls back to the
# regression, even when the validation rows, all near some fingerprint, cannot tell t = 8 from t = inf.
THRESHOLDS = (0.0, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 5.0, 8.0, 13.0)
# Ratio thresholds rho of the distinctiveness test (inf: off, the distance gate alone).
RATIOS = (math.inf, 1.0, 0.8, 0.6, 0.5, 0.4, 0.3, 0.2)
RATIO_POWER = 8  # the ratio gate's steepness: r ~ 1 (between positions) and r << 1 (a repeat) lie close
NEIGHBOURS = (1, 3)
SPACES = ("off", "embedding", "input")
UNSEEN_RADIUS_M = 0.25  # half the grid pitch: rows labelled closer belong to the query's own position
# The share of test queries at positions never trained on that the choice plans for where the training data
# repeats every one of its positions, so that it cannot tell (docs/small-data.md): live flight passes between the
# grid points, and experiment 5 tests at positions never trained on only.
UNSEEN_SHARE = 2 / 3
# Where at least this share of the validation rows has no twin in the memory, the data brings unseen positions
# of its own, and its rows as they come decide alone; below it the weight of the unseen view ramps up to
# UNSEEN_SHARE at none.
OWN_UNSEEN_SHARE = 0.1
SPACING_PROBE = 2000  # rows whose nearest neighbours measure the memory's spacing d_ref (a median: a sample will do)
CANDIDATES = 256  # neighbours searched when rows near the query's own position are skipped
RATIO_CANDIDATES = 64  # neighbours searched for a row at another position (the ratio test) otherwise
_EPS = 1e-9


def gate(d: np.ndarray, t: float, r: np.ndarray | None = None, rho: float = math.inf) -> np.ndarray:
    """Retrieval weight w in [0, 1] for distances d (units of d_ref) and threshold t, times the ratio test's
    weight for distinctiveness ratios r and ratio threshold rho (inf: no ratio test)."""
    if t == 0:
        return np.zeros_like(d)
    w = np.ones_like(d) if math.isinf(t) else 1.0 / (1.0 + (d / t) ** 4)
    w = np.where(np.isinf(d), 0.0, w)  # nothing to compare with (models.sensor_memory): the regression
    if r is not None and not math.isinf(rho):
        w = w / (1.0 + (r / rho) ** RATIO_POWER)
    return w


def blend(regressed: np.ndarray, retrieved: np.ndarray, d: np.ndarray, t: float, r: np.ndarray | None = None,
          rho: float = math.inf) -> np.ndarray:
    w = gate(d, t, r, rho)[:, None]
    return (w * retrieved + (1.0 - w) * regressed).astype(np.float32)


def _ratio(d: np.ndarray, labels: np.ndarray, keep: np.ndarray, radius_m: float) -> np.ndarray:
    """d1 / d_other per query from its candidates (sorted by distance, `keep` marks those it may retrieve).
    With no other position among the candidates, d_other is taken as the farthest candidate's distance
    (a lower bound: the ratio comes out no smaller than the true one, i.e. the test errs towards regression)."""
    other = keep & (np.linalg.norm(labels - labels[:, :1], axis=2) >= radius_m)
    first = np.where(other.any(axis=1), np.argmax(other, axis=1), d.shape[1] - 1)
    d_other = np.take_along_axis(d, first[:, None], 1)[:, 0]
    return (d[:, 0] + _EPS) / (d_other + _EPS)


class FingerprintMemory:
    """Feature rows F (N, D) with labels y (N, 3) and optional groups (N,) (e.g. sessions)."""

    def __init__(self, F: np.ndarray, y: np.ndarray, groups: np.ndarray | None = None):
        if len(F) < 2 or len(F) != len(y):
            raise ValueError(f"FingerprintMemory: need >= 2 rows with labels, got {len(F)} rows, {len(y)} labels")
        self.F, self.y = np.asarray(F, np.float32), np.asarray(y, np.float64)
        self.groups = None if groups is None else np.asarray(groups)
        self._index: dict = {}
        # d_ref: the median distance from a row to its nearest other, non-identical row (exact duplicates, which
        # float32 rounding leaves ~1e-7 apart, are not a spacing: the tolerance is relative to the rows' norm).
        probe = self.F
        if len(probe) > SPACING_PROBE:  # a fixed sample: the same memory always gets the same d_ref
            probe = probe[np.sort(np.random.default_rng(0).choice(len(probe), SPACING_PROBE, replace=False))]
        d, _ = self._nn(None).kneighbors(probe, min(len(self.F), 8))
        tol = 1e-5 * (float(np.sqrt((self.F.astype(np.float64) ** 2).sum(axis=1).mean())) + _EPS)
        apart = d[:, 1:] > tol
        spacing = d[:, 1:][np.arange(len(d)), np.argmax(apart, axis=1)][apart.any(axis=1)]
        self.d_ref = float(np.median(spacing)) if len(spacing) else 1.0

    def _nn(self, exclude) -> NearestNeighbors:
        if exclude not in self._index:
            rows = np.arange(len(self.F)) if exclude is None else np.flatnonzero(self.groups != exclude)
            if len(rows) == 0:
                raise ValueError(f"FingerprintMemory: no rows outside group {exclude!r}")
            self._index[exclude] = (NearestNeighbors().fit(self.F[rows]), rows)
        return self._index[exclude][0]

    def query(self, F: np.ndarray, k: int = 1, groups: np.ndarray | None = None, away_from: np.ndarray | None = None,
              radius_m: float = UNSEEN_RADIUS_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(retrieved positions (N, 3), nearest distance / d_ref (N,), distinctiveness ratio (N,)).

        The ratio is d1 / d_other: d1 the distance to the nearest row, d_other to the nearest row labelled at
        least radius_m away from that row's label (Lowe's ratio test across positions). A repeat visit to a
        stable fingerprint has r << 1; a query between positions has neighbours at several positions, r ~ 1.
        With `groups`, a query never retrieves memory rows of its own group (validation that mimics a new
        session); with `away_from` (N, 3), never a row labelled within radius_m of that position (validation
        that mimics a position never trained on)."""
        F = np.asarray(F, np.float32)
        out, dist, ratio = np.zeros((len(F), 3)), np.zeros(len(F)), np.ones(len(F))
        keys = [None] if groups is None or self.groups is None else list(np.unique(groups))
        for key in keys:
            q = np.arange(len(F)) if key is None else np.flatnonzero(groups == key)
            rows = self._index_rows(key)
            d, i = self._nn(key).kneighbors(F[q], min(len(rows), CANDIDATES if away_from is not None else
                                                       RATIO_CANDIDATES))
            labels = self.y[rows[i]]  # (n, c, 3)
            if away_from is not None:  # keep the candidates far enough from the query's own position
                far = np.linalg.norm(labels - away_from[q][:, None, :], axis=2) >= radius_m
                far[~far.any(axis=1), -1] = True  # none far enough among the candidates: the farthest one
                pick = np.argsort(~far, axis=1, kind="stable")
                d, labels, keep = (np.take_along_axis(d, pick, 1), np.take_along_axis(labels, pick[..., None], 1),
                                   np.take_along_axis(far, pick, 1))
            else:
                keep = np.ones(d.shape, bool)
            w = keep[:, :k] / (d[:, :k] + _EPS * self.d_ref)
            out[q] = (w[:, :, None] * labels[:, :k]).sum(axis=1) / w.sum(axis=1, keepdims=True)
            dist[q] = d[:, 0] / self.d_ref
            ratio[q] = _ratio(d, labels, keep, radius_m)
        return out.astype(np.float32), dist, ratio

    def has_twin(self, y: np.ndarray, groups: np.ndarray | None = None, radius_m: float = UNSEEN_RADIUS_M
                 ) -> np.ndarray:
        """Per query label (N, 3): does the memory hold a row labelled within radius_m (of another group, with
        `groups`)? The share without one is how often the data itself brings a position not in the memory."""
        y = np.asarray(y, np.float64)
        out = np.zeros(len(y), bool)
        keys = [None] if groups is None or self.groups is None else list(np.unique(groups))
        for key in keys:
            q = np.arange(len(y)) if key is None else np.flatnonzero(groups == key)
            rows = self._index_rows(key)
            d, _ = NearestNeighbors(n_neighbors=1).fit(self.y[rows]).kneighbors(y[q])
            out[q] = d[:, 0] < radius_m
        return out

    def _index_rows(self, key) -> np.ndarray:
        self._nn(key)
        return self._index[key][1]


def view_weights(no_twin_share: float, unseen_share: float = UNSEEN_SHARE) -> tuple[float, float]:
    """Weights of the (repeat-visit, unseen-position) views of the validation rows.

    The repeat view is the data as it comes: a share `no_twin_share` of its rows has no twin in the memory
    (positions sampled once, e.g.). From OWN_UNSEEN_SHARE up, those rows already show how the blend does at
    positions it never saw, at the rate the data brings them, and the repeat view alone decides. A data set that
    repeats every position (complete sessions of a grid) cannot tell how often a test leaves its positions: the
    unseen view then gets `unseen_share`, a prior, ramping down to 0 as the data's own share grows."""
    if not 0.0 <= unseen_share <= 1.0:
        raise ValueError(f"view_weights: unseen_share must be in [0, 1], got {unseen_share}")
    p = min(max(float(no_twin_share), 0.0), 1.0)
    u = unseen_share * max(0.0, 1.0 - p / OWN_UNSEEN_SHARE)
    return 1.0 - u, u


def choose(regressed: np.ndarray, retrieved: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]], y: np.ndarray,
           weights: np.ndarray | None = None, ratios: tuple[float, ...] = RATIOS) -> dict:
    """The (k, t, rho) of lowest mean validation error; ties go to the plainer model (smaller t, then k, then
    no ratio test).

    `retrieved[k]` = (retrieved positions, distances, ratios) of the validation rows (`FingerprintMemory.query`).
    Returns k, t, rho, the validation mean error of the choice and of plain regression, and every candidate's
    score."""
    weights = np.ones(len(y)) if weights is None else np.asarray(weights, np.float64)
    scores = {}
    for k, (ret, d, r) in retrieved.items():
        for t in THRESHOLDS:
            for rho in ratios if t > 0 else (math.inf,):
                pred = blend(regressed, ret, d, t, r, rho)
                scores[(k, t, rho)] = float(np.average(np.linalg.norm(pred - y, axis=1), weights=weights))
    plain = scores[(min(retrieved), 0.0, math.inf)]
    best = min(scores, key=lambda c: (round(scores[c], 4), c[1], c[0], -c[2]))
    return {"k": best[0], "t": best[1], "rho": best[2], "val_mean_error_m": scores[best],
            "val_regression_only_m": plain,
            "scores": {f"k={k},t={t},rho={rho}": v for (k, t, rho), v in scores.items()}}
