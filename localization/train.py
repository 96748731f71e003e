"""Training loop and presets for SiS and the single-task baseline (checkpoints: localization.checkpoint).

Kinds: "sis-<backbone>" and "single-task-<backbone>", backbone in {mobilenet, resnet, inception}.

How the SiS multi-task training is realised (the single-task baseline gets none of it):
    * sensor-subset tasks (ModDrop): each row, with probability `moddrop_prob`, is shown only a random non-empty
      subset of its present sensors (a Bernoulli(1/2) draw per sensor; an empty draw keeps one present sensor at
      random), so one model serves any sensor subset at inference.
    * training-set-size tasks: every training row gets a fixed random rank u_i in [0, 1); each batch draws a share
      q from `share_levels` and trains only on its rows with u_i < q. The subsets are nested (25 % within 50 %
      within ...), so the same weights are fitted on the 25 % set, the 50 % set, ... jointly, and rows in the small
      shares are seen more often (expected weight P(q > u_i)). Only a `share_task_prob` share of the batches is a
      sample-size task (the rest use every row): measured on simulated sessions, a size task in every batch left
      the top quarter of the data seen 4x less and cost 0.09 m of mean error. share_levels=(1.0,) switches it off.
    * sample weights v and the sensor L1 penalty: see localization.models.sis.

Training sized to the data: a run is `epochs` epochs or at least `min_steps` optimiser steps, whichever is
longer (so the epochs grow as the data shrinks), with early-stopping patience counted in steps. The validation
split always comes from the caller's training data; the best step is chosen on it (val RMSE). Small sets then
refit on training + validation for the chosen number of steps (`refit`), or choose the length by k-fold
cross-validation and refit on everything (`train_model_cv`). The test set never enters this module.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from localization.models.factory import make_model, parse_kind
from localization.models.memory import SPACES, UNSEEN_SHARE
from localization.models.sis import sis_loss
from localization.trained import Trained, check_arrays

SCHEDULES = ("none", "onecycle", "cosine")


@dataclass
class TrainConfig:
    """Training settings; the defaults are the `fast` preset (minutes on 2 cores)."""

    # The run is `epochs` epochs, or longer when that is under `min_steps` optimiser steps: on 700 samples
    # 16 epochs were 175 steps and stopped long before the model fitted (R² 0.15-0.34 on a real small set).
    epochs: int = 30
    min_steps: int = 1000
    max_epochs: int = 1000
    batch_size: int = 64  # more optimiser steps per epoch: at 10k samples, 256 left SiS under-fitted
    lr: float = 3e-3
    schedule: str = "onecycle"
    weight_decay: float = 1e-4
    patience_steps: int | None = 1000  # early stopping: optimiser steps without a better validation RMSE
    refit: bool = False  # after choosing the length on validation, retrain on training + validation
    # SiS's fingerprint memory (localization.models.memory): its space, or "auto" (chosen on validation), or "off"
    memory: str = "auto"
    # The share of queries at positions never trained on that the memory's choice plans for where the training
    # data repeats every position (models.memory.view_weights). 0 trusts the data alone: best where a test only
    # revisits the trained positions (docs/small-data.md has both figures).
    memory_unseen_share: float = UNSEEN_SHARE
    lambda_s: float = 0.01
    lambda_v: float = 0.1
    tau: float = 1.0
    per_sensor_weight: float = 0.3  # beta, the per-sensor tasks' share of the loss (1.0 cost 0.03 m, simulated)
    moddrop_prob: float = 0.2  # 0.5 cost accuracy with all sensors present (simulated sessions)
    share_levels: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0)
    share_task_prob: float = 0.25  # share of batches that are sample-size tasks
    f_h: int = 128
    hidden: int = 1024  # head width: the fused head maps 3 x 128 features to a position; 128 under-fitted
    fusion: str = "concat"  # SiS fused head: "mean" or "concat" (localization.models.sis.FUSIONS)
    # Session-to-session receive gain drift (re-seated antenna, temperature): each training row's sensors are
    # scaled by an independent random gain of this rms in dB, so a model cannot lean on one session's level.
    gain_jitter_db: float = 0.5
    seed: int = 0
    progress: bool = True
    eval_batch_size: int = 4096

    @classmethod
    def paper(cls, **overrides) -> TrainConfig:
        """The paper's settings: Adam 1e-4, batch 32, 400 epochs, constant LR, no early stopping."""
        base = {"epochs": 400, "batch_size": 32, "lr": 1e-4, "schedule": "none", "weight_decay": 0.0,
                "patience_steps": None, "min_steps": 0}
        return cls(**{**base, **overrides})

    @classmethod
    def fast(cls, **overrides) -> TrainConfig:
        return cls(**overrides)

    def __post_init__(self) -> None:
        self.share_levels = tuple(float(q) for q in self.share_levels)
        if self.schedule not in SCHEDULES:
            raise ValueError(f"TrainConfig.schedule: {self.schedule!r} not in {SCHEDULES}")
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0 or self.max_epochs < 1:
            raise ValueError(f"TrainConfig: epochs, max_epochs, batch_size, lr must be positive ({self.epochs}, "
                             f"{self.max_epochs}, {self.batch_size}, {self.lr})")
        if self.min_steps < 0 or (self.patience_steps is not None and self.patience_steps < 1):
            raise ValueError(f"TrainConfig: min_steps must be >= 0 and patience_steps >= 1 or None "
                             f"({self.min_steps}, {self.patience_steps})")
        if not self.share_levels or any(not 0 < q <= 1 for q in self.share_levels):
            raise ValueError(f"TrainConfig.share_levels: each share must be in (0, 1], got {self.share_levels}")
        if self.gain_jitter_db < 0:
            raise ValueError(f"TrainConfig.gain_jitter_db: must be >= 0, got {self.gain_jitter_db}")
        if not 0 <= self.share_task_prob <= 1:
            raise ValueError(f"TrainConfig.share_task_prob: must be in [0, 1], got {self.share_task_prob}")
        if self.memory not in (*SPACES, "auto"):
            raise ValueError(f"TrainConfig.memory: {self.memory!r} not in {(*SPACES, 'auto')}")
        if not 0 <= self.memory_unseen_share <= 1:
            raise ValueError(f"TrainConfig.memory_unseen_share: must be in [0, 1], got {self.memory_unseen_share}")
        if not 0 <= self.moddrop_prob <= 1:
            raise ValueError(f"TrainConfig.moddrop_prob: must be in [0, 1], got {self.moddrop_prob}")


def _normalisation(X: np.ndarray, mask: np.ndarray, y: np.ndarray):
    """Per-sensor, per-subcarrier mean/std over the rows where that sensor is present."""
    m = mask[..., None].astype(np.float64)
    count = m.sum(axis=0)
    mean = (X * m).sum(axis=0) / np.maximum(count, 1)
    var = (((X - mean) ** 2) * m).sum(axis=0) / np.maximum(count, 1)
    std = np.where(count > 1, np.sqrt(var), 1.0)
    return mean, std, y.mean(axis=0), np.maximum(y.std(axis=0), 1e-3)


def moddrop(mask: np.ndarray, rng: np.random.Generator, prob: float) -> np.ndarray:
    """Hide a random non-empty subset of the present sensors in a `prob` share of rows (never all of them)."""
    out = mask.copy()
    rows = np.flatnonzero(rng.random(len(mask)) < prob)
    if len(rows) == 0:
        return out
    keep = mask[rows] & (rng.random(mask[rows].shape) < 0.5)
    empty = ~keep.any(axis=1)
    for r in np.flatnonzero(empty):  # fall back to one present sensor chosen at random
        keep[r, rng.choice(np.flatnonzero(mask[rows[r]]))] = True
    out[rows] = keep
    return out


def share_task(idx: np.ndarray, share_rank: np.ndarray, rng: np.random.Generator, config: TrainConfig) -> np.ndarray:
    """The rows of one batch a sample-size task trains on: with probability share_task_prob, only those whose fixed
    rank u_i is below a share q drawn from share_levels (nested subsets); otherwise (or if < 2 rows remain) all."""
    if rng.random() >= config.share_task_prob:
        return idx
    in_share = idx[share_rank[idx] < rng.choice(config.share_levels)]
    return in_share if len(in_share) > 1 else idx


def _param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """Decay conv/linear weights only: not biases, norms, sensor weights/embeddings or the null feature."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (decay if p.ndim > 1 and "embedding" not in name else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def _scheduler(optimizer, config: TrainConfig, total_steps: int):
    if config.schedule == "onecycle":
        return torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=config.lr, total_steps=total_steps)
    if config.schedule == "cosine":
        return torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=total_steps)
    return None


def _val_errors(trained: Trained, X_val, mask_val, y_val) -> tuple[float, float]:
    e = np.linalg.norm(trained.predict(X_val, mask_val) - y_val, axis=1)
    return float(np.sqrt(np.mean(e**2))), float(np.mean(e))


def run_length(n: int, config: TrainConfig) -> tuple[int, int]:
    """(steps per epoch, epochs) for n training rows: `epochs`, or more when that is under `min_steps` steps."""
    per_epoch = max(1, math.ceil(n / config.batch_size))
    epochs = max(config.epochs, math.ceil(config.min_steps / per_epoch))
    return per_epoch, min(epochs, config.max_epochs)


def _fit(kind: str, X, mask, y, val: tuple | None, config: TrainConfig, total_steps: int | None = None) -> Trained:
    """One training run. With `val`, the best evaluation (val RMSE) is kept and early stopping watches it;
    without, exactly `total_steps` optimiser steps (a refit of a length chosen on validation)."""
    family, _ = parse_kind(kind)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    model = make_model(kind, X.shape[1], X.shape[2], config.f_h, config.hidden, config.fusion)
    model.set_normalisation(*_normalisation(X, mask, y))
    is_sis = family == "sis"
    trained = Trained(kind=kind, model=model, config=config, n_train=len(X))

    optimizer = torch.optim.AdamW(_param_groups(model, config.weight_decay), lr=config.lr)
    steps_per_epoch, epochs = run_length(len(X), config)
    if total_steps is not None:
        epochs = math.ceil(total_steps / steps_per_epoch)
    total = total_steps or steps_per_epoch * epochs
    scheduler = _scheduler(optimizer, config, total)
    share_rank = rng.random(len(X))
    X_t, y_t = torch.from_numpy(X), torch.from_numpy(y)
    # At most ~40 validations per run (each epoch on large sets; every few epochs on small ones).
    eval_every = max(1, round(epochs / 40))

    best_rmse, best_state, best_step = math.inf, copy.deepcopy(model.state_dict()), 0
    # One-cycle peaks at 30 % of the run; while the rate is high the validation error wanders (a seed stopped at
    # 7 of 16 epochs and lost 0.4 m), so early stopping only acts from 60 % of the run on, in the annealing phase.
    min_step = math.ceil(0.6 * total) if config.schedule == "onecycle" else 0
    start, step = time.perf_counter(), 0
    bar = tqdm(range(epochs), desc=kind, disable=not config.progress, leave=False)
    for epoch in bar:
        model.train()
        order, loss_sum, rows = rng.permutation(len(X)), 0.0, 0
        for b in range(steps_per_epoch):
            if step >= total:
                break
            idx = order[b * config.batch_size:(b + 1) * config.batch_size]
            batch_mask = mask[idx]
            if is_sis:
                idx = share_task(idx, share_rank, rng, config)
                batch_mask = moddrop(mask[idx], rng, config.moddrop_prob)
            step += 1
            if len(idx) < 2:  # BatchNorm needs two rows; a lone trailing row is simply skipped
                continue
            xb, mb, yb = X_t[idx], torch.from_numpy(batch_mask), y_t[idx]
            if config.gain_jitter_db > 0:
                gain_db = rng.normal(0.0, config.gain_jitter_db, size=(len(idx), X.shape[1], 1))
                xb = xb * torch.from_numpy((10.0 ** (gain_db / 20.0)).astype(np.float32))
            if is_sis:
                fused, per_sensor = model(xb, mb)
                loss, _ = sis_loss(fused, per_sensor, yb, mb, model.sensor_weights(), config.lambda_s,
                                   config.lambda_v, config.per_sensor_weight, config.tau)
            else:
                loss = ((model(xb, mb)[0] - yb) ** 2).sum(dim=1).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if scheduler is not None:
                scheduler.step()
            loss_sum, rows = loss_sum + loss.item() * len(idx), rows + len(idx)
        if val is None or ((epoch + 1) % eval_every and epoch != epochs - 1):
            continue
        val_rmse, val_mean = _val_errors(trained, *val)
        weights = trained.sensor_weights()
        trained.history.append({
            "epoch": epoch, "step": step, "train_loss": loss_sum / max(rows, 1), "val_rmse_m": val_rmse,
            "val_mean_error_m": val_mean, "lr": optimizer.param_groups[0]["lr"],
            "seconds": time.perf_counter() - start,
            "sensor_weights": None if weights is None else [float(w) for w in weights],
        })
        bar.set_postfix(loss=f"{loss_sum / max(rows, 1):.4f}", val_rmse=f"{val_rmse:.3f}")
        if val_rmse < best_rmse:
            best_rmse, best_state, best_step, trained.best_epoch = val_rmse, copy.deepcopy(model.state_dict()), \
                step, epoch
        elif (config.patience_steps is not None and step > min_step
              and step - best_step >= config.patience_steps):
            break
    bar.close()
    if val is not None:
        model.load_state_dict(best_state)
    else:
        trained.best_epoch, best_step = epochs - 1, step
    model.eval()
    trained.best_step, trained.steps_run = best_step, step
    trained.wall_time_s = time.perf_counter() - start
    return trained


def train_model(kind: str, X, mask, y, X_val, mask_val, y_val, config: TrainConfig | None = None) -> Trained:
    """Train `kind` on (X, mask, y); choose the best step on the caller's validation split (from training data).

    With `config.refit`, a fresh model then trains on training + validation for the chosen number of steps
    (small sets cannot spare the validation samples); its history is the choosing run's."""
    config = config or TrainConfig()
    X, mask, y = check_arrays(X, mask, y, "train")
    X_val, mask_val, y_val = check_arrays(X_val, mask_val, y_val, "validation", X.shape[1], X.shape[2])
    if len(X) == 0 or len(X_val) == 0:
        raise ValueError(f"train_model: empty split (train {len(X)}, validation {len(X_val)})")
    chosen = _fit(kind, X, mask, y, (X_val, mask_val, y_val), config)
    if not config.refit:
        return chosen
    return refit(chosen, np.concatenate([X, X_val]), np.concatenate([mask, mask_val]),
                 np.concatenate([y, y_val]), chosen.best_step)


def refit(chosen: Trained, X, mask, y, steps: int) -> Trained:
    """A fresh model of chosen's kind and settings trained on (X, mask, y) for `steps` optimiser steps."""
    final = _fit(chosen.kind, X, mask, y, None, chosen.config, max(1, steps))
    final.history, final.best_epoch = chosen.history, chosen.best_epoch
    final.meta["refit"] = {"steps": final.steps_run, "n_train": len(X), "chosen_on_n": chosen.n_train}
    return final


def train_model_cv(kind: str, X, mask, y, folds: list[np.ndarray], config: TrainConfig | None = None
                   ) -> tuple[Trained, list[Trained]]:
    """k-fold choice of the training length, then a refit on every row: (final model, fold models).

    Fold j trains on the rows outside folds[j] and is validated on folds[j] (cut by the caller by capture or
    time block); the chosen length is the step with the lowest mean validation RMSE over the folds (each
    fold's curve held constant between its evaluations). The fold models (each at its own best step) let the
    caller choose further settings on out-of-fold predictions."""
    config = config or TrainConfig()
    X, mask, y = check_arrays(X, mask, y, "train")
    models = []
    for held in folds:
        inside = np.setdiff1d(np.arange(len(X)), held)
        if len(inside) == 0 or len(held) == 0:
            raise ValueError(f"train_model_cv: empty fold ({len(inside)} train, {len(held)} validation rows)")
        models.append(_fit(kind, X[inside], mask[inside], y[inside], (X[held], mask[held], y[held]),
                           replace(config, patience_steps=None)))
    grid = np.unique(np.concatenate([[h["step"] for h in m.history] for m in models]))
    curves = []
    for m in models:
        steps, rmse = np.array([h["step"] for h in m.history]), np.array([h["val_rmse_m"] for h in m.history])
        curves.append(rmse[np.clip(np.searchsorted(steps, grid, side="right") - 1, 0, len(steps) - 1)])
    mean_curve = np.mean(curves, axis=0)
    best = int(grid[int(np.argmin(mean_curve))])
    final = refit(models[0], X, mask, y, best)
    final.history = [{"step": int(s), "val_rmse_m": float(v)} for s, v in zip(grid, mean_curve, strict=True)]
    final.meta["refit"].update(folds=len(folds), chosen_steps=best)
    return final, models
