"""Every model by the name reports use, behind one fit / predict interface, with its choices made on validation.

Names: `sis-<backbone>` (mobilenet, resnet, inception), `single-task` (= single-task-mobilenet),
`single-task-<backbone>`, `loclite`, `sslul`, `knn`, and `knn1` (plain 1-NN on standardised amplitudes, a
reference, nothing chosen).

`fit(X, mask, y, X_val, mask_val, y_val, seed, groups=None, val_groups=None, folds=None)`:
* `groups` / `val_groups`: the capture session of each row. Where the training data holds several sessions,
  retrieval-style choices are validated across sessions (a validation row never retrieves a row of its own
  session), because the test is a new session.
* `folds`: small sets: X holds every training row (no X_val) and the choices are made by k-fold
  cross-validation over these folds (cut by session or time block: localization.splits.cv_folds), then the
  model is refitted on every row.
After fit, `chosen` says in one line what was chosen and its validation score. The test set never enters.
"""

from __future__ import annotations

from dataclasses import replace
from functools import partial

import numpy as np

from localization.models.baselines import DISTANCES, KnnFingerprint, LocLite, Sslul
from localization.models.memory import NEIGHBOURS, SPACES, choose, view_weights
from localization.models.sensor_memory import SensorMemory
from localization.train import TrainConfig, Trained, refit, train_model, train_model_cv

NEURAL = ("sis-mobilenet", "sis-resnet", "sis-inception", "single-task-mobilenet", "single-task-resnet",
          "single-task-inception")
ALIASES = {"single-task": "single-task-mobilenet", "sis": "sis-mobilenet"}
BASELINES = {"loclite": LocLite, "sslul": Sslul}
ALL_MODELS = ("sis-mobilenet", "sis-resnet", "sis-inception", "single-task", "loclite", "sslul", "knn")
KNN_K = (1, 2, 3, 5, 10)


def _multi(groups) -> bool:
    return groups is not None and len(np.unique(groups)) > 1


def _error(pred: np.ndarray, y: np.ndarray) -> float:
    return float(np.linalg.norm(pred - y, axis=1).mean())


class NeuralModel:
    """SiS or single-task through `localization.train`; SiS adds its fingerprint memory (models.memory)."""

    def __init__(self, kind: str, config: TrainConfig | None = None, name: str | None = None):
        self.kind, self.name = kind, name or kind
        self.config = config or TrainConfig()
        self.trained: Trained | None = None
        self.chosen = ""

    def fit(self, X, mask, y, X_val=None, mask_val=None, y_val=None, seed: int = 0, groups=None, val_groups=None,
            folds=None) -> NeuralModel:
        trained = self.train(X, mask, y, X_val, mask_val, y_val, seed, groups, val_groups, folds)
        return self.attach(trained)

    def train(self, X, mask, y, X_val=None, mask_val=None, y_val=None, seed: int = 0, groups=None, val_groups=None,
              folds=None) -> dict:
        """The network part of `fit`: the final model, the out-of-sample parts that choose the memory, and the
        memory's rows. Kept apart so a benchmark can keep the (slow) training and rerun the (fast) choice."""
        config = replace(self.config, seed=seed)
        if folds is not None:
            final, fold_models = train_model_cv(self.kind, X, mask, y, folds, config)
            parts = [(m, np.setdiff1d(np.arange(len(X)), held), held) for m, held in zip(fold_models, folds,
                                                                                         strict=True)]
            chosen = f"{final.steps_run} steps ({len(folds)}-fold CV)"
            X_all, mask_all, y_all, g_all = X, mask, y, groups
        else:
            first = train_model(self.kind, X, mask, y, X_val, mask_val, y_val, replace(config, refit=False))
            X_all, mask_all = np.concatenate([X, X_val]), np.concatenate([mask, mask_val])
            y_all = np.concatenate([y, y_val])
            g_all = None if groups is None or val_groups is None else np.concatenate([groups, val_groups])
            final = refit(first, X_all, mask_all, y_all, first.best_step) if config.refit else first
            parts = [(first, np.arange(len(X)), len(X) + np.arange(len(X_val)))]
            chosen = f"{first.best_step} steps" + (", refit on train + validation" if config.refit else "")
        return {"final": final, "parts": parts, "rows": (X_all, mask_all, y_all, g_all), "chosen": chosen}

    def attach(self, trained: dict) -> NeuralModel:
        """Choose and attach SiS's memory (the rest of `fit`) to the output of `train`."""
        final, parts, (X_all, mask_all, y_all, g_all) = trained["final"], trained["parts"], trained["rows"]
        self.chosen = trained["chosen"]
        space = self.config.memory if self.kind.startswith("sis-") else "off"
        if space != "off":
            spaces = SPACES[1:] if space == "auto" else (space,)
            choices = [self._choose_memory(parts, X_all, mask_all, y_all, g_all, sp, self.config.memory_unseen_share)
                       for sp in spaces]
            choice = min(choices, key=lambda c: round(c["val_mean_error_m"], 4))  # ties: the first space
            final.attach_memory(X_all, mask_all, y_all, choice["space"], choice["k"], choice["t"], choice["rho"])
            final.meta["memory_choice"] = choice
            self.chosen += (f"; memory {choice['space']} k={choice['k']} t={choice['t']:g} "
                            f"ratio<{choice['rho']:g} (val {choice['val_mean_error_m']:.3f} m, regression alone "
                            f"{choice['val_regression_only_m']:.3f}; unseen view weight "
                            f"{choice['unseen_weight']:.2f})")
        self.trained = final
        return self

    @staticmethod
    def _choose_memory(parts, X, mask, y, groups, space: str, unseen_share: float) -> dict:
        """k, t and rho of the memory blend on out-of-sample rows: each (model, memory rows, validation rows)."""
        regressed, truth, views, twins = [], [], [], []
        retrieved = {k: ([], [], []) for k in NEIGHBOURS}
        for model, inside, held in parts:
            g_in = groups[inside] if _multi(groups) else None
            g_held = groups[held] if g_in is not None else None
            memory = SensorMemory(model.parts(X[inside], mask[inside], space), mask[inside], y[inside],
                                  partial(model.pool, space=space), g_in)
            P, reg = model.parts(X[held], mask[held], space), model.regress(X[held], mask[held])
            twins.append(memory.has_twin(y[held], g_held))
            # Each validation row twice: as it comes (a repeat visit where its position is in the memory, from
            # another session where there are several) and as a position never trained on (rows near its own
            # position skipped); memory.view_weights weighs the two.
            for view, away in ((0, None), (1, y[held])):
                regressed.append(reg)
                truth.append(y[held])
                views.append(np.full(len(held), view))
                for k in NEIGHBOURS:
                    for into, part in zip(retrieved[k], memory.query(P, mask[held], k, g_held, away_from=away),
                                          strict=True):
                        into.append(part)
        cat = {k: tuple(np.concatenate(p) for p in parts) for k, parts in retrieved.items()}
        no_twin = 1.0 - float(np.concatenate(twins).mean())
        w_repeat, w_unseen = view_weights(no_twin, unseen_share)
        weights = np.where(np.concatenate(views) == 1, w_unseen, w_repeat)
        return {"space": space, "no_twin_share": no_twin, "unseen_weight": w_unseen,
                **choose(np.concatenate(regressed), cat, np.concatenate(truth), weights)}

    def predict(self, X: np.ndarray, mask: np.ndarray) -> np.ndarray:
        if self.trained is None:
            raise RuntimeError(f"{self.name}: predict before fit")
        return self.trained.predict(X, mask)

    def sensor_weights(self) -> np.ndarray | None:
        return self.trained.sensor_weights() if self.trained else None


class KnnChosen:
    """Fingerprint kNN whose k and distance (standardised amplitude or dB) are chosen on validation."""

    name = "knn"

    def __init__(self, ks: tuple[int, ...] = KNN_K, distances: tuple[str, ...] = DISTANCES):
        self.ks, self.distances, self.chosen = ks, distances, ""

    def fit(self, X, mask, y, X_val=None, mask_val=None, y_val=None, seed: int = 0, groups=None, val_groups=None,
            folds=None) -> KnnChosen:
        if folds is None:
            X_all, mask_all = np.concatenate([X, X_val]), np.concatenate([mask, mask_val])
            y_all = np.concatenate([y, y_val])
            g_all = None if groups is None or val_groups is None else np.concatenate([groups, val_groups])
            if _multi(g_all):  # leave one session out: the test is a new session
                folds = [np.flatnonzero(g_all == g) for g in np.unique(g_all)]
                how = "leave-one-session-out"
            else:
                folds, how = [len(X) + np.arange(len(X_val))], "validation split"
        else:
            X_all, mask_all, y_all, how = X, mask, y, f"{len(folds)}-fold CV"
        scores = {}
        for distance in self.distances:
            preds = {k: [] for k in self.ks}
            for held in folds:
                inside = np.setdiff1d(np.arange(len(X_all)), held)
                knn = KnnFingerprint(max(self.ks), distance=distance).fit(X_all[inside], mask_all[inside],
                                                                         y_all[inside])
                for k, p in knn.predict_each_k(X_all[held], mask_all[held], self.ks).items():
                    preds[k].append(p)
            truth = np.concatenate([y_all[h] for h in folds])
            for k in self.ks:
                scores[(k, distance)] = _error(np.concatenate(preds[k]), truth)
        k, distance = min(scores, key=lambda c: (round(scores[c], 4), c[0]))
        self.model = KnnFingerprint(k, distance=distance).fit(X_all, mask_all, y_all)
        self.choice = {"k": k, "distance": distance, "how": how,
                       "scores": {f"k={kk},{dd}": v for (kk, dd), v in scores.items()}}
        self.chosen = f"k={k}, {distance}: {how} {scores[(k, distance)]:.3f} m"
        return self

    def predict(self, X: np.ndarray, mask: np.ndarray) -> np.ndarray:
        return self.model.predict(X, mask)


class Knn1(KnnFingerprint):
    """1-NN on standardised amplitudes: the reference the small-data experiment is measured against."""

    def __init__(self):
        super().__init__(k=1)
        self.chosen = "k=1 (fixed reference)"

    def fit(self, X, mask, y, X_val=None, mask_val=None, y_val=None, seed: int = 0, **_) -> Knn1:
        if X_val is not None:  # a reference uses every training row, validation included
            X, mask, y = np.concatenate([X, X_val]), np.concatenate([mask, mask_val]), np.concatenate([y, y_val])
        return super().fit(X, mask, y)


def names() -> str:
    return (", ".join((*ALL_MODELS, "knn1")) + " (and sis-<backbone>, single-task-<backbone> for backbones "
            "mobilenet, resnet, inception)")


def make(name: str, config: TrainConfig | None = None, **baseline_kwargs):
    """A fresh, unfitted model by report name (`baseline_kwargs` go to LocLite / SSLUL / kNN)."""
    kind = ALIASES.get(name, name)
    if kind in NEURAL:
        return NeuralModel(kind, config, name)
    if kind == "knn":
        return KnnChosen(**baseline_kwargs)
    if kind == "knn1":
        return Knn1()
    if kind in BASELINES:
        return BASELINES[kind](**baseline_kwargs)
    raise ValueError(f"unknown model {name!r}; known: {names()}")
