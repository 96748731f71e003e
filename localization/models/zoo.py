"""Every model by the name reports use, behind one fit / predict interface.

Names: `sis-<backbone>` (mobilenet, resnet, inception), `single-task` (= single-task-mobilenet),
`single-task-<backbone>`, `loclite`, `sslul`, `knn`.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from localization.models.baselines import KnnFingerprint, LocLite, Sslul
from localization.train import TrainConfig, Trained, train_model

NEURAL = ("sis-mobilenet", "sis-resnet", "sis-inception", "single-task-mobilenet", "single-task-resnet",
          "single-task-inception")
ALIASES = {"single-task": "single-task-mobilenet", "sis": "sis-mobilenet"}
BASELINES = {"knn": KnnFingerprint, "loclite": LocLite, "sslul": Sslul}
ALL_MODELS = ("sis-mobilenet", "sis-resnet", "sis-inception", "single-task", "loclite", "sslul", "knn")


class NeuralModel:
    """SiS or single-task through `localization.train`."""

    def __init__(self, kind: str, config: TrainConfig | None = None, name: str | None = None):
        self.kind, self.name = kind, name or kind
        self.config = config or TrainConfig()
        self.trained: Trained | None = None

    def fit(self, X, mask, y, X_val=None, mask_val=None, y_val=None, seed: int = 0) -> NeuralModel:
        self.trained = train_model(self.kind, X, mask, y, X_val, mask_val, y_val, replace(self.config, seed=seed))
        return self

    def predict(self, X: np.ndarray, mask: np.ndarray) -> np.ndarray:
        if self.trained is None:
            raise RuntimeError(f"{self.name}: predict before fit")
        return self.trained.predict(X, mask)

    def sensor_weights(self) -> np.ndarray | None:
        return self.trained.sensor_weights() if self.trained else None


def make(name: str, config: TrainConfig | None = None, **baseline_kwargs):
    """A fresh, unfitted model by report name (`baseline_kwargs` go to LocLite / SSLUL / kNN)."""
    kind = ALIASES.get(name, name)
    if kind in NEURAL:
        return NeuralModel(kind, config, name)
    if kind in BASELINES:
        return BASELINES[kind](**baseline_kwargs)
    raise ValueError(f"unknown model {name!r}; known: {', '.join(ALL_MODELS)} (and sis-<backbone>, "
                     "single-task-<backbone> for backbones mobilenet, resnet, inception)")
