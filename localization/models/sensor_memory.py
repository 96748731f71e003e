"""The fingerprint memory seen with the query's own sensors: one FingerprintMemory per sensor pattern.

Why: a query whose frame lacks a sensor (a lost frame, a sensor that dropped out, a subset deployed) has a
fingerprint without that sensor's part, so its nearest rows in a memory of every-sensor rows are the wrong
ones, or none are near. Taken with the same sensor missing, the memory rows hold the same parts as the query:
on the simulated session split, sensors {1, 3} alone go from 0.99 to 0.79 m (docs/small-data.md).

Fingerprints are built from per-sensor parts (N, S, d) by a `pool(parts, mask)` function the model supplies
(SiS pools its per-sensor features into its embedding; the input space concatenates the standardised
amplitudes), so a pattern's memory costs one pooling and one index, not a pass through the network.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from localization.models.memory import UNSEEN_RADIUS_M, FingerprintMemory

Pool = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (parts (N, S, d), mask (N, S)) -> fingerprints (N, D)


class SensorMemory:
    """Memory rows as per-sensor parts (N, S, d) with their sensor masks (N, S), labels (N, 3), optional groups."""

    def __init__(self, parts: np.ndarray, mask: np.ndarray, y: np.ndarray, pool: Pool,
                 groups: np.ndarray | None = None):
        if not (len(parts) == len(mask) == len(y)) or parts.shape[:2] != mask.shape:
            raise ValueError(f"SensorMemory: parts {parts.shape}, mask {mask.shape} and labels {len(y)} disagree")
        self.parts, self.mask, self.y, self.pool = parts, np.asarray(mask, bool), np.asarray(y), pool
        self.groups = None if groups is None else np.asarray(groups)
        self._by_pattern: dict[tuple[bool, ...], FingerprintMemory | None] = {}

    def index(self, pattern: np.ndarray) -> FingerprintMemory | None:
        """The memory with only the sensors in `pattern` (S,) present; None when fewer than two rows keep one."""
        key = tuple(bool(v) for v in pattern)
        if key not in self._by_pattern:
            mask = self.mask & np.asarray(key)[None, :]
            keep = np.flatnonzero(mask.any(axis=1))
            self._by_pattern[key] = None if len(keep) < 2 else FingerprintMemory(
                self.pool(self.parts[keep], mask[keep]), self.y[keep],
                None if self.groups is None else self.groups[keep])
        return self._by_pattern[key]

    def query(self, parts: np.ndarray, mask: np.ndarray, k: int = 1, groups: np.ndarray | None = None,
              away_from: np.ndarray | None = None, radius_m: float = UNSEEN_RADIUS_M
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """FingerprintMemory.query for query parts (n, S, d) with masks (n, S), each against the memory taken
        with its own sensors. A query with nothing to compare with (no row keeps its sensors, or none outside
        its group) gets distance inf, so every gate falls back to the regression."""
        mask = np.asarray(mask, bool)
        out, dist, ratio = np.zeros((len(parts), 3), np.float32), np.full(len(parts), np.inf), np.ones(len(parts))
        patterns, which = np.unique(mask, axis=0, return_inverse=True)
        for i, pattern in enumerate(patterns):
            rows = np.flatnonzero(which.ravel() == i)
            index = self.index(pattern)
            if index is None:
                continue
            g = None if groups is None or index.groups is None else np.asarray(groups)[rows]
            if g is not None:  # only queries with some memory row outside their own group
                alone = [v for v in np.unique(g) if not np.any(index.groups != v)]
                keep = ~np.isin(g, alone)
                rows, g = rows[keep], g[keep]
                if len(rows) == 0:
                    continue
            out[rows], dist[rows], ratio[rows] = index.query(
                self.pool(parts[rows], mask[rows]), k, g, None if away_from is None else away_from[rows], radius_m)
        return out, dist, ratio

    def has_twin(self, y: np.ndarray, groups: np.ndarray | None = None, radius_m: float = UNSEEN_RADIUS_M
                 ) -> np.ndarray:
        """FingerprintMemory.has_twin over every memory row (labels do not depend on the sensors)."""
        index = self.index(np.ones(self.mask.shape[1], bool))
        if index is None:
            return np.zeros(len(y), bool)
        return index.has_twin(y, groups, radius_m)
