"""SiS (Sensor-in-Sample) multi-task model and the single-task baseline (docs/paper.md#the-sis-model, #baselines).

Both models take raw amplitudes x (B, S, f) and a presence mask (B, S) and standardise inside (buffers, so the
statistics travel in the state dict / checkpoint). A missing sensor's input is zeroed after standardisation and,
in SiS, also excluded by the mask, so its (meaningless) amplitudes can never leak into a prediction.

SiS forward, per sample:
    h_s     = F_e(x_s) + e_s                       shared extractor, learned sensor embedding e_s (added)
    Yhat_s  = F_r(h_s)                             per-sensor task: a position from that sensor alone (B, S, 3)
    z       = [g_1, ..., g_S],  g_s = w_s m_s h_s + (1 - m_s) z_0     (fusion="concat", the default)
    fused   = F_f(z)                               final position (B, 3); w_s = softplus(a_s) > 0

    The first formulation, kept as fusion="mean", pooled a weighted mean instead:
    alpha_0 = 1 / (1 + sum_t w_t m_t) (a fixed-weight "null" slot), alpha_s = w_s m_s / (1 + sum_t w_t m_t),
    z = alpha_0 z_0 + sum_s alpha_s h_s. Measured on simulated sessions it lost badly (mean error 1.85 m
    against 0.94 m for "concat" and 1.13 m for the single-task model, 5k training samples, 8 epochs): a mean
    over sensors throws away which sensor saw what, i.e. the joint three-sensor pattern that locates the
    drone. With "concat" each sensor keeps its slot, a missing sensor shows the learned null feature z_0,
    and w_s scales the slot; the L1 term and the head's weight decay together pin its scale (the
    argument below is for "mean").

Why this fusion, and why w_s is identifiable (the L1 term must mean something):
    * sum_s w_s m_s h_s / sum_s w_s m_s is invariant to w -> c w, so an L1 penalty would only shrink every w_s
      together and "importance" would be arbitrary. Here the null slot has a FIXED weight 1, so w_s is measured
      against a fixed reference: w_s -> 0 means "replace sensor s by the learned null feature z_0", w_s >> 1 means
      "sensor s dominates". Rescaling all w changes alpha_0, i.e. the prediction.
    * Could the fused head undo a global rescaling of w by rescaling its first layer? Only for one fixed mask: the
      denominator 1 + sum w m depends non-linearly on which sensors are present, and training uses random subsets
      (ModDrop), so no single head compensates on all subsets. The per-sensor heads read h_s un-gated, which pins
      the scale of the features themselves.
    * The fusion is over features, not over the per-sensor positions, so the fused head can still reason jointly
      (one sensor alone is an ambiguous fingerprint; three together are not) while the per-sensor tasks regularise
      F_e and give a fix from any single sensor.
    Sensor importance is reported as w_s. Under lambda_s * ||w||_1 a sensor that does not lower the prediction loss
    (pure noise) loses weight, while informative sensors keep theirs.

Loss (sis_loss), per training row i with the sensors m_i it was shown:
    l_i   = ||fused_i - y_i||^2 + beta * mean_{s: m_is} ||Yhat_is - y_i||^2          squared metres
    L     = mean_i l_i + lambda_s * ||w||_1 + lambda_v * L_sam,   L_sam = mean_i v_i l_i
    v     = B * softmax(-l / (tau * mean(l)))   (detached; lambda_s = 0.01, lambda_v = 0.1)
The sample weights v are well posed by construction: they are positive and average exactly 1 over the batch, so
they can never collapse to 0 (a learned, unconstrained v would: v = 0 minimises v * l). They lean towards the
rows the model currently fits well (self-paced flavour, robust to label outliers), and scaling tau by the batch's
mean loss keeps the softness independent of the loss units and of how far training has progressed.

The single-task baseline stacks the S sensors as input channels of the same backbone, one head, no masking,
no per-sensor tasks, no sensor weights.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from localization.models.backbones import make_backbone

_STD_FLOOR = 1e-6
# "mean": w-weighted mean of the sensor features (the formulation above); "concat": each sensor keeps its
# own slot of the fused head's input, gated by w_s m_s (a missing sensor shows the null feature), so the
# head sees the joint three-sensor pattern. w_s is then pinned only by the L1 term and weight decay.
FUSIONS = ("mean", "concat")


def _mlp(f_in: int, hidden: int, f_out: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Linear(f_in, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, f_out))


def _inverse_softplus(value: float) -> float:
    return float(torch.log(torch.expm1(torch.tensor(value))))


class _Normalised(nn.Module):
    """Holds input/target standardisation statistics as buffers (saved in the state dict)."""

    def __init__(self, n_sensors: int, f: int):
        super().__init__()
        self.n_sensors, self.f = n_sensors, f
        self.register_buffer("x_mean", torch.zeros(n_sensors, f))
        self.register_buffer("x_std", torch.ones(n_sensors, f))
        self.register_buffer("y_mean", torch.zeros(3))
        self.register_buffer("y_std", torch.ones(3))

    def set_normalisation(self, x_mean, x_std, y_mean, y_std) -> None:
        """Store statistics computed on the training split (per sensor and subcarrier for x, per axis for y)."""
        for name, value in (("x_mean", x_mean), ("x_std", x_std), ("y_mean", y_mean), ("y_std", y_std)):
            tensor = torch.as_tensor(value, dtype=torch.float32)
            target = getattr(self, name)
            if tensor.shape != target.shape:
                raise ValueError(f"{name}: expected shape {tuple(target.shape)}, got {tuple(tensor.shape)}")
            if name.endswith("std"):
                tensor = tensor.clamp_min(_STD_FLOOR)
            target.copy_(tensor)

    def _standardise(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if x.ndim != 3 or x.shape[1:] != (self.n_sensors, self.f):
            raise ValueError(f"x: expected (B, {self.n_sensors}, {self.f}), got {tuple(x.shape)}")
        if mask.shape != x.shape[:2]:
            raise ValueError(f"mask: expected {tuple(x.shape[:2])}, got {tuple(mask.shape)}")
        z = (x - self.x_mean) / self.x_std
        return z * mask.unsqueeze(-1).to(z.dtype)

    def _to_metres(self, raw: torch.Tensor) -> torch.Tensor:
        return self.y_mean + self.y_std * raw


class SisModel(_Normalised):
    """SiS: shared F_e over sensors, per-sensor position heads and a w_s-weighted fused head."""

    def __init__(
        self,
        backbone: str = "mobilenet",
        n_sensors: int = 3,
        f: int = 52,
        f_h: int = 128,
        hidden: int = 128,
        init_weight: float = 1.0,
        fusion: str = "concat",
    ):
        super().__init__(n_sensors, f)
        if fusion not in FUSIONS:
            raise ValueError(f"SisModel: fusion must be one of {FUSIONS}, got {fusion!r}")
        self.settings = {"backbone": backbone, "n_sensors": n_sensors, "f": f, "f_h": f_h, "hidden": hidden,
                         "init_weight": init_weight, "fusion": fusion}
        self.fusion = fusion
        self.extractor = make_backbone(backbone, f_h=f_h, in_channels=1)
        self.sensor_embedding = nn.Parameter(0.02 * torch.randn(n_sensors, f_h))
        self.sensor_head = _mlp(f_h, hidden)
        self.null_feature = nn.Parameter(torch.zeros(f_h))
        self.fused_head = _mlp(f_h if fusion == "mean" else n_sensors * f_h, hidden)
        # softplus keeps w_s > 0 and smooth; the raw parameter is unconstrained.
        self.raw_sensor_weight = nn.Parameter(torch.full((n_sensors,), _inverse_softplus(init_weight)))

    def sensor_weights(self) -> torch.Tensor:
        """w_s >= 0, the learned sensor importance (S,)."""
        return F.softplus(self.raw_sensor_weight)

    def features(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """h_s = F_e(x_s) + e_s for every sensor slot, (B, S, f_h) (missing slots are computed but masked later)."""
        z = self._standardise(x, mask)
        b, s, f = z.shape
        h = self.extractor(z.reshape(b * s, 1, f)).reshape(b, s, -1)
        return h + self.sensor_embedding

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Return (fused (B, 3), per_sensor (B, S, 3)) in metres."""
        h = self.features(x, mask)
        per_sensor = self._to_metres(self.sensor_head(h))
        return self._to_metres(self.fused_head(self._pool(h, mask))), per_sensor

    def embedding(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The fused head's input (B, S * f_h or f_h): the learned fingerprint that retrieval compares."""
        return self._pool(self.features(x, mask), mask)

    def _pool(self, h: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        gate = self.sensor_weights() * mask.to(h.dtype)  # (B, S)
        if self.fusion == "concat":  # keep each sensor's slot: a missing one shows the learned null feature
            present = mask.to(h.dtype)[:, :, None]
            slots = gate[:, :, None] * h + (1.0 - present) * self.null_feature
            pooled = slots.reshape(h.shape[0], -1)
        else:
            denominator = 1.0 + gate.sum(dim=1, keepdim=True)  # the null slot has fixed weight 1
            pooled = (self.null_feature + torch.einsum("bs,bsh->bh", gate, h)) / denominator
        return pooled


class SingleTaskModel(_Normalised):
    """Single-task baseline: the sensors stacked as channels of one backbone, one position head."""

    def __init__(self, backbone: str = "mobilenet", n_sensors: int = 3, f: int = 52, f_h: int = 128, hidden: int = 128):
        super().__init__(n_sensors, f)
        self.settings = {"backbone": backbone, "n_sensors": n_sensors, "f": f, "f_h": f_h, "hidden": hidden}
        self.extractor = make_backbone(backbone, f_h=f_h, in_channels=n_sensors)
        self.head = _mlp(f_h, hidden)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, None]:
        """Return (prediction (B, 3) in metres, None): there are no per-sensor tasks."""
        return self._to_metres(self.head(self.extractor(self._standardise(x, mask)))), None


def sample_weights(losses: torch.Tensor, tau: float = 1.0) -> torch.Tensor:
    """v = N * softmax(-l / (tau * mean l)): positive, mean exactly 1, never all zero (detached from the graph)."""
    if tau <= 0:
        raise ValueError(f"tau must be positive, got {tau}")
    l = losses.detach()
    scale = tau * l.mean().clamp_min(1e-12)
    return l.numel() * torch.softmax(-l / scale, dim=0)


def sis_loss(
    fused: torch.Tensor,
    per_sensor: torch.Tensor,
    y: torch.Tensor,
    mask: torch.Tensor,
    sensor_weights: torch.Tensor,
    lambda_s: float = 0.01,
    lambda_v: float = 0.1,
    per_sensor_weight: float = 1.0,
    tau: float = 1.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """L = L_pred + lambda_s * ||w||_1 + lambda_v * L_sam (see the module docstring); returns (loss, parts)."""
    m = mask.to(fused.dtype)
    fused_sq = ((fused - y) ** 2).sum(dim=1)
    sensor_sq = ((per_sensor - y.unsqueeze(1)) ** 2).sum(dim=2)
    per_sensor_sq = (sensor_sq * m).sum(dim=1) / m.sum(dim=1).clamp_min(1.0)
    row_loss = fused_sq + per_sensor_weight * per_sensor_sq
    pred = row_loss.mean()
    sam = (sample_weights(row_loss, tau) * row_loss).mean()
    l1 = sensor_weights.abs().sum()
    loss = pred + lambda_s * l1 + lambda_v * sam
    parts = {"pred": pred.item(), "fused_mse": fused_sq.mean().item(), "l1": l1.item(), "sam": sam.item()}
    return loss, parts
