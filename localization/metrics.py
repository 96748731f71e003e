"""Localization metrics with fixed names (docs/paper.md#metrics), so every result compares.

e_i is the 3-D Euclidean error in metres. The paper's "LMSE" is `mse_m2` and its "MAE" behaves as
`rmse_m` (section 1); we report both under unambiguous names.
"""

from __future__ import annotations

import numpy as np

METRIC_NAMES = ("n", "mean_error_m", "median_error_m", "p80_error_m", "p90_error_m",
                "rmse_m", "mse_m2", "mae_axis_m", "r2")


def _check(y_true: np.ndarray, y_pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(y_true, dtype=np.float64)
    p = np.asarray(y_pred, dtype=np.float64)
    if t.ndim != 2 or t.shape[1] != 3 or t.shape != p.shape:
        raise ValueError(f"metrics: y_true and y_pred must both be (N, 3), got {t.shape} and {p.shape}")
    if t.shape[0] == 0:
        raise ValueError("metrics: no samples (N = 0)")
    if not (np.isfinite(t).all() and np.isfinite(p).all()):
        raise ValueError("metrics: y_true / y_pred contain NaN or inf")
    return t, p


def errors(y_true: np.ndarray, y_pred: np.ndarray) -> np.ndarray:
    """Per-sample 3-D Euclidean error e (N,) in metres."""
    t, p = _check(y_true, y_pred)
    return np.linalg.norm(p - t, axis=1)


def r2_score_pooled(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """1 - SSE/SST pooled over x, y, z, with SST about each coordinate's own mean.

    Equals sklearn's r2 on the flattened residuals only when all means are equal; this form is the
    share of positional variance explained, weighting each coordinate by its spread (z, which varies
    less, counts less than in an average of per-coordinate r2). NaN if the positions do not vary.
    """
    t, p = _check(y_true, y_pred)
    sse = float(((t - p) ** 2).sum())
    sst = float(((t - t.mean(axis=0)) ** 2).sum())
    return 1.0 - sse / sst if sst > 0 else float("nan")


def localization_metrics(y_true: np.ndarray, y_pred: np.ndarray) -> dict[str, float | int | list[float]]:
    """All metrics of METRIC_NAMES as plain Python numbers (JSON-ready)."""
    t, p = _check(y_true, y_pred)
    e = np.linalg.norm(p - t, axis=1)
    mse = float(np.mean(e**2))
    return {
        "n": int(e.size),
        "mean_error_m": float(e.mean()),
        "median_error_m": float(np.median(e)),
        "p80_error_m": float(np.percentile(e, 80)),
        "p90_error_m": float(np.percentile(e, 90)),
        "rmse_m": float(np.sqrt(mse)),
        "mse_m2": mse,
        "mae_axis_m": [float(v) for v in np.abs(p - t).mean(axis=0)],
        "r2": r2_score_pooled(t, p),
    }


def cdf(e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Empirical CDF of errors: x sorted ascending, p[i] = (i + 1) / n = share of errors <= x[i]."""
    x = np.sort(np.asarray(e, dtype=np.float64).ravel())
    if x.size == 0:
        raise ValueError("cdf: no errors given")
    return x, np.arange(1, x.size + 1) / x.size
