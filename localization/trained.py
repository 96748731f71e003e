"""A trained SiS / single-task model with its provenance and SiS's fingerprint memory; predictions in metres.

Made by localization.train, saved and loaded by localization.checkpoint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import partial
from typing import TYPE_CHECKING

import numpy as np
import torch

from localization.models.memory import SPACES, blend
from localization.models.sensor_memory import SensorMemory
from localization.models.sis import SingleTaskModel, SisModel

if TYPE_CHECKING:
    from localization.train import TrainConfig


@dataclass
class Trained:
    """A trained model with its provenance; predictions are in metres."""

    kind: str
    model: SisModel | SingleTaskModel
    config: TrainConfig
    history: list[dict] = field(default_factory=list)
    best_epoch: int = 0
    best_step: int = 0  # optimiser steps up to the kept weights
    steps_run: int = 0
    wall_time_s: float = 0.0
    n_train: int = 0
    meta: dict = field(default_factory=dict)  # plain types: preprocessing, sensor ids, subcarriers, data
    # SiS's fingerprint memory (localization.models.memory): {"space", "k", "t", "rho", "X", "mask", "y"} or None
    memory: dict | None = None
    _memory_index: SensorMemory | None = field(default=None, repr=False, compare=False)

    def _batches(self, X: np.ndarray, mask: np.ndarray):
        X, mask = check_arrays(X, mask, None, "X", self.model.n_sensors, self.model.f)
        self.model.eval()
        step = self.config.eval_batch_size
        with torch.no_grad():
            for start in range(0, len(X), step):
                yield self.model(torch.from_numpy(X[start:start + step]), torch.from_numpy(mask[start:start + step]))

    def predict(self, X: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Positions (N, 3) for any non-empty sensor subset given by mask (with the memory's blend, if any)."""
        regressed = self.regress(X, mask)
        if not self.memory or self.memory["t"] == 0 or len(regressed) == 0:
            return regressed
        retrieved, d, r = self.memory_index().query(self.parts(X, mask, self.memory["space"]), mask,
                                                    self.memory["k"])
        return blend(regressed, retrieved, d, self.memory["t"], r, self.memory.get("rho", math.inf))

    def regress(self, X: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """The network's own fused positions (N, 3), without the fingerprint memory."""
        out = [fused.numpy() for fused, _ in self._batches(X, mask)]
        return np.concatenate(out) if out else np.zeros((0, 3), np.float32)

    def features(self, X: np.ndarray, mask: np.ndarray, space: str) -> np.ndarray:
        """Fingerprints (N, D) in `space`: "embedding" (the fused head's input) or "input" (standardised)."""
        return self.pool(self.parts(X, mask, space), mask, space)

    def parts(self, X: np.ndarray, mask: np.ndarray, space: str) -> np.ndarray:
        """Per-sensor parts (N, S, d) of the fingerprints: SiS's per-sensor features, or the standardised input.
        A sensor's part does not depend on the others, so `pool` can leave any of them out afterwards."""
        if not isinstance(self.model, SisModel) or space not in SPACES[1:]:
            raise ValueError(f"{self.kind}: no fingerprint space {space!r} (SiS only; one of {SPACES[1:]})")
        X, mask = check_arrays(X, mask, None, "X", self.model.n_sensors, self.model.f)
        out, step = [], self.config.eval_batch_size
        self.model.eval()
        with torch.no_grad():
            for a in range(0, len(X), step):
                x, m = torch.from_numpy(X[a:a + step]), torch.from_numpy(mask[a:a + step])
                out.append((self.model.features(x, m) if space == "embedding" else self.model._standardise(x, m)
                            ).numpy())
        width = self.model.f if space == "input" else self.model.settings["f_h"]
        return np.concatenate(out) if out else np.zeros((0, self.model.n_sensors, width), np.float32)

    def pool(self, parts: np.ndarray, mask: np.ndarray, space: str) -> np.ndarray:
        """Fingerprints (N, D) from per-sensor parts with only the sensors in `mask` (N, S) present."""
        mask = np.asarray(mask, bool)
        if space == "input":  # the standardised amplitudes of the present sensors, zeros elsewhere
            return (parts * mask[:, :, None]).reshape(len(parts), -1).astype(np.float32)
        with torch.no_grad():
            return self.model._pool(torch.from_numpy(parts), torch.from_numpy(mask)).numpy()

    def memory_index(self) -> SensorMemory:
        """The memory, taken with each query's own sensors (models.sensor_memory)."""
        if self._memory_index is None:
            m, space = self.memory, self.memory["space"]
            self._memory_index = SensorMemory(self.parts(m["X"], m["mask"], space), m["mask"], m["y"],
                                              partial(self.pool, space=space))
        return self._memory_index

    def attach_memory(self, X: np.ndarray, mask: np.ndarray, y: np.ndarray, space: str, k: int, t: float,
                      rho: float = math.inf) -> None:
        """Keep (X, mask, y) as the fingerprint memory, blended with distance threshold t (0: regression only)
        and ratio threshold rho (inf: no distinctiveness test; models.memory)."""
        X, mask, y = check_arrays(X, mask, y, "memory", self.model.n_sensors, self.model.f)
        self.memory = {"space": space, "k": int(k), "t": float(t), "rho": float(rho), "X": X, "mask": mask, "y": y}
        self._memory_index = None

    def predict_per_sensor(self, X: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """SiS per-sensor positions (N, S, 3) (rows of absent sensors are meaningless)."""
        if not isinstance(self.model, SisModel):
            raise ValueError(f"{self.kind}: the single-task baseline has no per-sensor predictions")
        return np.concatenate([per.numpy() for _, per in self._batches(X, mask)])

    def sensor_weights(self) -> np.ndarray | None:
        """Learned sensor importance w_s (S,) for SiS, None for the single-task baseline."""
        if not isinstance(self.model, SisModel):
            return None
        return self.model.sensor_weights().detach().numpy().copy()


def check_arrays(X, mask, y, name: str, n_sensors: int | None = None, f: int | None = None):
    X = np.ascontiguousarray(X, dtype=np.float32)
    mask = np.ascontiguousarray(mask, dtype=bool)
    if X.ndim != 3 or (n_sensors is not None and X.shape[1:] != (n_sensors, f)):
        raise ValueError(f"{name}: expected (N, S, f){'' if f is None else f' = (N, {n_sensors}, {f})'}, "
                         f"got {X.shape}")
    if mask.shape != X.shape[:2]:
        raise ValueError(f"{name} mask: expected {X.shape[:2]}, got {mask.shape}")
    if len(X) and not mask.any(axis=1).all():
        raise ValueError(f"{name} mask: row {int(np.argmin(mask.any(axis=1)))} has no sensor present")
    if not np.isfinite(X[mask]).all():
        raise ValueError(f"{name}: non-finite amplitudes in present sensors")
    X = np.where(mask[..., None], X, 0.0).astype(np.float32)
    if y is None:
        return X, mask
    y = np.ascontiguousarray(y, dtype=np.float32)
    if y.shape != (len(X), 3) or not np.isfinite(y).all():
        raise ValueError(f"{name} labels: expected finite ({len(X)}, 3), got {y.shape}")
    return X, mask, y
