"""The simulated drone's true-pose history: rows (t, x, y, z, yaw, pitch, roll) at the physics rate.

The simulated sensors (in this process, or in their own: collector/sim/sensorproc.py, from shipped rows)
and the camera ask where the drone was at a time; both interpolate with `pose_at`, so both process layouts
see the same bits.
"""

from __future__ import annotations

import numpy as np

COLUMNS = ("t", "x", "y", "z", "yaw", "pitch", "roll")


class PoseHistory:
    """The newest `span_s` of rows, in one buffer of twice that: when it is full, one copy drops the oldest."""

    def __init__(self, span_s: float, dt: float):
        self._cap = int(span_s / dt) + 2
        self._rows = np.zeros((2 * self._cap, len(COLUMNS)))
        self._n = 0

    def record(self, row: tuple[float, ...]) -> None:
        if self._n == len(self._rows):  # keep the newest `span_s`, drop the rest in one copy
            keep = self._cap
            self._rows[:keep] = self._rows[self._n - keep: self._n]
            self._n = keep
        self._rows[self._n] = row
        self._n += 1

    @property
    def first_t(self) -> float:
        return float(self._rows[0, 0])

    def at(self, t: float) -> np.ndarray:
        """The pose row (no time column) at time t; raises ValueError before the kept history."""
        h = self._rows[: self._n]
        if t < h[0, 0] - 1e-9:
            raise ValueError(f"true_pose: t={t:.3f} is before the kept history ({h[0, 0]:.3f}..{h[-1, 0]:.3f})")
        return pose_at(h, t)

    def rows_after(self, t: float) -> np.ndarray:
        """A copy of the rows newer than t."""
        h = self._rows[: self._n]
        return h[int(np.searchsorted(h[:, 0], t, side="right")):].copy()


def pose_at(history: np.ndarray, t: float) -> np.ndarray:
    """The pose row (everything after the time column) of a time-sorted history at time t: linear between
    samples, the first or newest row outside them."""
    i = int(np.searchsorted(history[:, 0], t))
    if i >= len(history):
        return history[-1, 1:]
    if i == 0:
        return history[0, 1:]
    w = (t - history[i - 1, 0]) / (history[i, 0] - history[i - 1, 0])
    return history[i - 1, 1:] + w * (history[i, 1:] - history[i - 1, 1:])


def poses_at(history: np.ndarray, times: np.ndarray) -> np.ndarray:
    """`pose_at` of many times at once, (N, 6): the same arithmetic element by element, so the same bits (the
    simulated sensors' process asks for a step's frames in one call)."""
    times = np.asarray(times, dtype=np.float64)
    ts = history[:, 0]
    i = np.searchsorted(ts, times)
    out = np.empty((len(times), history.shape[1] - 1))
    after, before = i >= len(history), i == 0
    out[after] = history[-1, 1:]
    out[before] = history[0, 1:]
    inside = ~(after | before)
    j = i[inside]
    w = (times[inside] - ts[j - 1]) / (ts[j] - ts[j - 1])
    out[inside] = history[j - 1, 1:] + w[:, None] * (history[j, 1:] - history[j - 1, 1:])
    return out
