"""The non-SiS baselines (docs/paper.md#baselines): fingerprint kNN, LocLite, SSLUL.

Shared conventions: X float32 (N, S, f) amplitudes, mask bool (N, S) (True = sensor present; X of a
missing sensor is ignored), y float32 (N, 3) metres. Every model has `name`, `fit(X, mask, y, X_val,
mask_val, y_val, seed)` and `predict(X, mask) -> (N, 3)`. The validation split only drives early
stopping; the test set is never seen in `fit`.

Missing sensors: features are standardised per (sensor, subcarrier) with training statistics over
the samples where that sensor is present, and a missing sensor's features are set to 0, the
training mean. The neural models see that as "average CSI" and mask it out of their reconstruction
loss; the kNN leaves those features out of the distance altogether. `sensor_dropout` (default 0,
the faithful baselines) trains the neural models with ModDrop-style random sensor masking so they
also learn to work with fewer sensors.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np
import torch
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel
from sklearn.neighbors import NearestNeighbors
from threadpoolctl import threadpool_limits
from torch import nn


def check_inputs(X: np.ndarray, mask: np.ndarray | None, y: np.ndarray | None = None, what: str = "X"
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Validate shapes; mask None means every sensor present. Returns float32 X, bool mask, float32 y."""
    X = np.asarray(X, dtype=np.float32)
    if X.ndim != 3:
        raise ValueError(f"{what}: must be (N, S, f), got shape {X.shape}")
    m = np.ones(X.shape[:2], dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    if m.shape != X.shape[:2]:
        raise ValueError(f"{what}: mask must be (N, S) = {X.shape[:2]}, got {m.shape}")
    if not np.isfinite(X[m]).all():
        raise ValueError(f"{what}: present sensors' amplitudes contain NaN/inf")
    if y is not None:
        y = np.asarray(y, dtype=np.float32)
        if y.shape != (X.shape[0], 3) or not np.isfinite(y).all():
            raise ValueError(f"{what}: y must be finite (N, 3) = ({X.shape[0]}, 3), got shape {y.shape}")
    return X, m, y


class SensorStandardizer:
    """Per (sensor, subcarrier) standardisation over present samples; missing sensors -> 0 (the mean)."""

    def fit(self, X: np.ndarray, mask: np.ndarray) -> SensorStandardizer:
        present = mask[:, :, None].astype(np.float64)
        count = np.maximum(present.sum(axis=0), 1.0)
        self.mean = (X * present).sum(axis=0) / count
        var = (((X - self.mean) ** 2) * present).sum(axis=0) / count
        self.std = np.where(var > 1e-12, np.sqrt(var), 1.0)
        self.n_sensors, self.n_sub = X.shape[1], X.shape[2]
        return self

    def transform(self, X: np.ndarray, mask: np.ndarray) -> np.ndarray:
        if X.shape[1:] != (self.n_sensors, self.n_sub):
            raise ValueError(f"X: expected (N, {self.n_sensors}, {self.n_sub}) as in fit, got {X.shape}")
        Z = (X - self.mean) / self.std
        Z[~mask] = 0.0
        return Z.reshape(len(X), -1).astype(np.float32)


DISTANCES = ("amplitude", "db")


class KnnFingerprint:
    """Weighted kNN fingerprinting on standardised amplitudes (inverse-distance weights).

    distance "amplitude" compares standardised amplitudes, "db" standardised 20 log10(1 + amplitude) (gentler
    on the strong subcarriers). A query's distance uses only the sensors it has: for each mask pattern in the
    query batch, a neighbour index over those columns (cached). A query with no sensor gets the training mean.
    """

    def __init__(self, k: int = 5, eps: float = 1e-6, distance: str = "amplitude"):
        if k < 1:
            raise ValueError(f"KnnFingerprint: k must be >= 1, got {k}")
        if distance not in DISTANCES:
            raise ValueError(f"KnnFingerprint: distance must be one of {DISTANCES}, got {distance!r}")
        self.k, self.eps, self.distance, self.name = k, eps, distance, f"knn{k}"

    def _features(self, X: np.ndarray) -> np.ndarray:
        return 20.0 * np.log10(1.0 + np.maximum(X, 0.0)) if self.distance == "db" else X

    def fit(self, X, mask, y, X_val=None, mask_val=None, y_val=None, seed: int = 0) -> KnnFingerprint:
        X, mask, y = check_inputs(X, mask, y)
        X = self._features(X)
        self.scaler = SensorStandardizer().fit(X, mask)
        self.Z, self.y, self._index = self.scaler.transform(X, mask), y.astype(np.float64), {}
        return self

    def _neighbours(self, pattern: tuple[bool, ...]) -> tuple[NearestNeighbors, np.ndarray]:
        if pattern not in self._index:
            cols = np.repeat(np.asarray(pattern), self.scaler.n_sub)
            nn_index = NearestNeighbors(n_neighbors=min(self.k, len(self.Z))).fit(self.Z[:, cols])
            self._index[pattern] = (nn_index, cols)
        return self._index[pattern]

    def predict(self, X, mask=None) -> np.ndarray:
        return self.predict_each_k(X, mask, (self.k,))[self.k]

    def predict_each_k(self, X, mask, ks: tuple[int, ...]) -> dict[int, np.ndarray]:
        """Predictions for several k <= self.k from one neighbour search (for choosing k)."""
        X, mask, _ = check_inputs(X, mask)
        Z = self.scaler.transform(self._features(X), mask)
        out = {k: np.tile(self.y.mean(axis=0), (len(X), 1)) for k in ks}
        patterns, inverse = np.unique(mask, axis=0, return_inverse=True)
        for p, pattern in enumerate(patterns):  # at most 2^S patterns
            if not pattern.any():
                continue
            rows = np.flatnonzero(inverse.ravel() == p)
            index, cols = self._neighbours(tuple(bool(v) for v in pattern))
            dist, idx = index.kneighbors(Z[rows][:, cols])
            w = 1.0 / (dist + self.eps)
            for k in ks:
                wk = w[:, :k]
                out[k][rows] = (wk[:, :, None] * self.y[idx[:, :k]]).sum(axis=1) / wk.sum(axis=1, keepdims=True)
        return {k: v.astype(np.float32) for k, v in out.items()}


@contextmanager
def limit_threads(n: int | None) -> Iterator[None]:
    """Temporarily limit torch and BLAS threads (restored after); None leaves them alone. On a shared
    2-core machine small MLP steps ran ~20x and GP fits ~7x slower with 2 oversubscribed threads than
    with 1 (measured), so the models default to 1."""
    if n is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        with threadpool_limits(limits=n):
            yield
    finally:
        torch.set_num_threads(before)


def _mlp(sizes: list[int], last_activation: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or last_activation:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _drop_sensors(mask: torch.Tensor, p: float, gen: torch.Generator) -> torch.Tensor:
    """ModDrop: drop each present sensor with probability p, keeping at least one present sensor."""
    if p <= 0:
        return mask
    keep = mask & (torch.rand(mask.shape, generator=gen) >= p)
    empty = ~keep.any(dim=1) & mask.any(dim=1)
    if empty.any():  # restore one random present sensor in rows that lost all
        scores = torch.rand(mask[empty].shape, generator=gen) * mask[empty]
        keep[empty] = torch.nn.functional.one_hot(scores.argmax(dim=1), mask.shape[1]).bool()
    return keep


def _train(
    params: list[dict], batch_loss: Callable[[torch.Tensor], torch.Tensor], n: int,
    val_loss: Callable[[], float] | None, modules: nn.Module, epochs: int, batch_size: int,
    patience: int, gen: torch.Generator,
) -> dict[str, float | int]:
    """Adam over shuffled mini-batches; with a validation loss, early stopping and best-epoch weights."""
    opt = torch.optim.Adam(params)
    best, best_state, best_epoch, epoch = float("inf"), None, -1, -1
    for epoch in range(epochs):
        modules.train()
        for idx in torch.randperm(n, generator=gen).split(batch_size):
            opt.zero_grad()
            batch_loss(idx).backward()
            opt.step()
        if val_loss is None:
            continue
        modules.eval()
        with torch.no_grad():
            v = val_loss()
        if v < best - 1e-6:
            best, best_state, best_epoch = v, copy.deepcopy(modules.state_dict()), epoch
        elif epoch - best_epoch >= patience:
            break
    if best_state is not None:
        modules.load_state_dict(best_state)
    modules.eval()
    return {"epochs_run": epoch + 1, "best_epoch": best_epoch + 1, "best_val_loss": best}


class _NeuralBase:
    """Standardisation of X and y, tensors, seeding, the masked reconstruction loss."""

    sensor_dropout: float
    num_threads: int | None
    name: str

    def fit(self, X, mask, y, X_val=None, mask_val=None, y_val=None, seed: int = 0):
        with limit_threads(self.num_threads):
            self._fit(X, mask, y, X_val, mask_val, y_val, seed)
        return self

    def predict(self, X, mask=None) -> np.ndarray:
        with limit_threads(self.num_threads):
            return self._predict(X, mask)

    def _prepare(self, X, mask, y, X_val, mask_val, y_val, seed):
        X, mask, y = check_inputs(X, mask, y)
        torch.manual_seed(seed)
        self._gen = torch.Generator().manual_seed(seed)
        self.scaler = SensorStandardizer().fit(X, mask)
        self.y_mean, self.y_std = y.mean(axis=0), np.maximum(y.std(axis=0), 1e-6)
        train = self._tensors(X, mask, y)
        val = None
        if X_val is not None:
            if y_val is None:
                raise ValueError(f"{self.name}: X_val given without y_val")
            val = self._tensors(*check_inputs(X_val, mask_val, y_val, what="X_val"))
        return train, val

    def _tensors(self, X, mask, y=None):
        Z = torch.from_numpy(self.scaler.transform(X, mask))
        m = torch.from_numpy(mask)
        t = None if y is None else torch.from_numpy(((y - self.y_mean) / self.y_std).astype(np.float32))
        return Z, m, t

    def _masked_input(self, Z: torch.Tensor, m: torch.Tensor, training: bool) -> torch.Tensor:
        if not training or self.sensor_dropout <= 0:
            return Z
        keep = _drop_sensors(m, self.sensor_dropout, self._gen)
        return Z * keep.repeat_interleave(self.scaler.n_sub, dim=1)

    def _recon_loss(self, recon: torch.Tensor, Z: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        w = m.repeat_interleave(self.scaler.n_sub, dim=1).float()  # missing sensors carry no loss
        return (((recon - Z) ** 2) * w).sum() / w.sum().clamp(min=1.0)

    def _encode(self, encoder: nn.Module, X, mask, batch: int = 4096) -> torch.Tensor:
        Z, _, _ = self._tensors(*check_inputs(X, mask))
        encoder.eval()
        with torch.no_grad():
            return torch.cat([encoder(z) for z in Z.split(batch)]) if len(Z) else torch.zeros((0, self.code_dim))


class LocLite(_NeuralBase):
    """Fully connected autoencoder to a 16-dim code, then one GP per coordinate (Matern 3/2) on the code.

    GP cost grows as n^3: kernel hyperparameters (amplitude, length scale, noise) are fitted by
    marginal likelihood on `gp_hyper_points` random samples, then each GP is conditioned, with those
    fixed, on at most `max_gp_points` random (seeded) training samples. LocLite targets small training
    sets, where the cap is no loss. Codes are standardised first so one isotropic length scale fits.
    """

    def __init__(self, code_dim: int = 16, hidden: tuple[int, ...] = (128, 64), epochs: int = 150,
                 lr: float = 1e-3, batch_size: int = 256, patience: int = 15, max_gp_points: int = 2000,
                 gp_hyper_points: int = 400, sensor_dropout: float = 0.0, num_threads: int | None = 1):
        self.code_dim, self.hidden, self.epochs, self.lr = code_dim, hidden, epochs, lr
        self.batch_size, self.patience, self.max_gp_points = batch_size, patience, max_gp_points
        self.gp_hyper_points = gp_hyper_points
        self.sensor_dropout, self.num_threads, self.name = sensor_dropout, num_threads, "loclite"

    def _fit(self, X, mask, y, X_val, mask_val, y_val, seed: int) -> None:
        (Z, m, _), val = self._prepare(X, mask, y, X_val, mask_val, y_val, seed)
        d = Z.shape[1]
        self.encoder = _mlp([d, *self.hidden, self.code_dim])
        self.decoder = _mlp([self.code_dim, *self.hidden[::-1], d])
        ae = nn.ModuleDict({"encoder": self.encoder, "decoder": self.decoder})

        def batch_loss(idx):
            return self._recon_loss(self.decoder(self.encoder(self._masked_input(Z[idx], m[idx], True))),
                                    Z[idx], m[idx])

        val_loss = None if val is None else (lambda: float(self._recon_loss(
            self.decoder(self.encoder(val[0])), val[0], val[1])))
        self.history = _train([{"params": ae.parameters(), "lr": self.lr}], batch_loss, len(Z), val_loss, ae,
                              self.epochs, self.batch_size, self.patience, self._gen)
        with torch.no_grad():
            codes = self.encoder(Z).numpy().astype(np.float64)
        self.code_mean, self.code_std = codes.mean(axis=0), np.maximum(codes.std(axis=0), 1e-6)
        C = (codes - self.code_mean) / self.code_std
        Y = np.asarray(y, dtype=np.float64)
        order = np.random.default_rng(seed).permutation(len(C))  # nested subsets: hyper points within GP points
        hyper, pick = order[: self.gp_hyper_points], order[: self.max_gp_points]
        self.gps = []
        for j in range(3):
            kernel = ConstantKernel(1.0) * Matern(length_scale=1.0, nu=1.5) + WhiteKernel(1e-2, (1e-8, 1e2))
            with warnings.catch_warnings():
                # A noise level at its lower bound only says the codes interpolate the training labels exactly;
                # sklearn warns about it once per axis and seed, which floods `localize evaluate`'s output.
                warnings.filterwarnings("ignore", category=ConvergenceWarning)
                tuned = GaussianProcessRegressor(kernel, normalize_y=True, random_state=seed).fit(C[hyper],
                                                                                                  Y[hyper, j])
            gp = GaussianProcessRegressor(tuned.kernel_, normalize_y=True, optimizer=None)
            self.gps.append(gp.fit(C[pick], Y[pick, j]))

    def _predict(self, X, mask) -> np.ndarray:
        codes = self._encode(self.encoder, X, mask).numpy().astype(np.float64)
        C = (codes - self.code_mean) / self.code_std
        return np.stack([gp.predict(C) for gp in self.gps], axis=1).astype(np.float32)


class Sslul(_NeuralBase):
    """Self-supervised: MLP autoencoder pretrained by reconstruction on the TRAINING X only (never
    test-time X), then the encoder plus an MLP head fine-tuned to the position (encoder at lower lr)."""

    def __init__(self, code_dim: int = 64, hidden: tuple[int, ...] = (256, 128), head_hidden: int = 64,
                 pretrain_epochs: int = 60, finetune_epochs: int = 150, lr: float = 1e-3,
                 encoder_lr: float = 1e-4, batch_size: int = 256, patience: int = 15,
                 sensor_dropout: float = 0.0, num_threads: int | None = 1):
        self.code_dim, self.hidden, self.head_hidden = code_dim, hidden, head_hidden
        self.pretrain_epochs, self.finetune_epochs, self.lr, self.encoder_lr = (
            pretrain_epochs, finetune_epochs, lr, encoder_lr)
        self.batch_size, self.patience, self.sensor_dropout = batch_size, patience, sensor_dropout
        self.num_threads, self.name = num_threads, "sslul"

    def _fit(self, X, mask, y, X_val, mask_val, y_val, seed: int) -> None:
        (Z, m, t), val = self._prepare(X, mask, y, X_val, mask_val, y_val, seed)
        d = Z.shape[1]
        self.encoder = _mlp([d, *self.hidden, self.code_dim], last_activation=True)
        decoder = _mlp([self.code_dim, *self.hidden[::-1], d])
        ae = nn.ModuleDict({"encoder": self.encoder, "decoder": decoder})

        def recon_loss(idx):
            return self._recon_loss(decoder(self.encoder(self._masked_input(Z[idx], m[idx], True))), Z[idx], m[idx])

        val_recon = None if val is None else (lambda: float(self._recon_loss(
            decoder(self.encoder(val[0])), val[0], val[1])))
        self.history = {"pretrain": _train([{"params": ae.parameters(), "lr": self.lr}], recon_loss, len(Z),
                                           val_recon, ae, self.pretrain_epochs, self.batch_size, self.patience,
                                           self._gen)}
        self.head = _mlp([self.code_dim, self.head_hidden, 3])
        net = nn.Sequential(self.encoder, self.head)
        y_std = torch.from_numpy(self.y_std.astype(np.float32))

        def pos_loss(idx):
            return ((net(self._masked_input(Z[idx], m[idx], True)) - t[idx]) ** 2).mean()

        val_pos = None if val is None else (lambda: float((((net(val[0]) - val[2]) * y_std) ** 2).sum(dim=1).mean()))
        params = [{"params": self.encoder.parameters(), "lr": self.encoder_lr},
                  {"params": self.head.parameters(), "lr": self.lr}]
        self.history["finetune"] = _train(params, pos_loss, len(Z), val_pos, net, self.finetune_epochs,
                                          self.batch_size, self.patience, self._gen)

    def _predict(self, X, mask) -> np.ndarray:
        codes = self._encode(self.encoder, X, mask)
        self.head.eval()
        with torch.no_grad():
            out = self.head(codes).numpy() if len(codes) else np.zeros((0, 3), dtype=np.float32)
        return (out * self.y_std + self.y_mean).astype(np.float32)


BASELINES: dict[str, Callable[[], KnnFingerprint | LocLite | Sslul]] = {
    "knn": KnnFingerprint, "loclite": LocLite, "sslul": Sslul,
}
