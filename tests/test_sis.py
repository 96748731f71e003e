"""Backbones, the SiS model and its loss terms (shapes, masking, identifiable sensor weights, sample weights)."""

import numpy as np
import pytest
import torch

from localization.models.backbones import BACKBONES, make_backbone
from localization.models.sis import SingleTaskModel, SisModel, sample_weights, sis_loss

torch.set_num_threads(1)


@pytest.mark.parametrize("name", BACKBONES)
@pytest.mark.parametrize("channels,f", [(1, 52), (3, 51), (1, 16)])
def test_backbone_maps_batch_to_f_h(name, channels, f):
    net = make_backbone(name, f_h=32, in_channels=channels)
    out = net(torch.randn(5, channels, f))
    assert out.shape == (5, 32)
    assert torch.isfinite(out).all()


def test_unknown_backbone_is_named_in_error():
    with pytest.raises(ValueError, match="vgg"):
        make_backbone("vgg")


@pytest.mark.parametrize("name", BACKBONES)
def test_sis_forward_shapes_and_single_task(name):
    x, mask = torch.randn(4, 3, 20), torch.ones(4, 3, dtype=torch.bool)
    fused, per_sensor = SisModel(name, n_sensors=3, f=20, f_h=16, hidden=16)(x, mask)
    assert fused.shape == (4, 3) and per_sensor.shape == (4, 3, 3)
    pred, none = SingleTaskModel(name, n_sensors=3, f=20, f_h=16, hidden=16)(x, mask)
    assert pred.shape == (4, 3) and none is None


def test_missing_sensor_amplitudes_are_ignored():
    model = SisModel("resnet", f=20, f_h=16, hidden=16).eval()
    x = torch.randn(6, 3, 20)
    mask = torch.tensor([[True, False, True]] * 6)
    garbage = x.clone()
    garbage[:, 1] = 1e6 * torch.randn(6, 20)
    with torch.no_grad():
        assert torch.allclose(model(x, mask)[0], model(garbage, mask)[0])


def test_every_nonempty_subset_gives_a_distinct_finite_prediction():
    model = SisModel("mobilenet", f=20, f_h=16, hidden=16).eval()
    x = torch.randn(1, 3, 20)
    outputs = []
    with torch.no_grad():
        for bits in range(1, 8):
            mask = torch.tensor([[bool(bits >> s & 1) for s in range(3)]])
            fused, _ = model(x, mask)
            assert torch.isfinite(fused).all()
            outputs.append(fused)
    assert len({tuple(np.round(o.numpy().ravel(), 6)) for o in outputs}) == 7


def test_rescaling_all_sensor_weights_changes_the_fused_output():
    """The null slot makes w_s identifiable: w -> 3w is not a symmetry (it would be for a plain weighted mean)."""
    model = SisModel("resnet", f=20, f_h=16, hidden=16).eval()
    x, mask = torch.randn(8, 3, 20), torch.ones(8, 3, dtype=torch.bool)
    with torch.no_grad():
        before = model(x, mask)[0]
        model.raw_sensor_weight.copy_(torch.log(torch.expm1(3 * model.sensor_weights())))
        after = model(x, mask)[0]
    assert (before - after).abs().max() > 1e-4


def test_sensor_weights_positive_and_get_l1_gradient():
    model = SisModel("inception", f=20, f_h=16, hidden=16)
    x, mask, y = torch.randn(8, 3, 20), torch.ones(8, 3, dtype=torch.bool), torch.randn(8, 3)
    fused, per = model(x, mask)
    loss, parts = sis_loss(fused, per, y, mask, model.sensor_weights(), lambda_s=0.01, lambda_v=0.1)
    loss.backward()
    assert (model.sensor_weights() > 0).all()
    assert model.raw_sensor_weight.grad is not None and torch.isfinite(model.raw_sensor_weight.grad).all()
    assert parts["l1"] == pytest.approx(model.sensor_weights().sum().item(), rel=1e-5)


def test_sis_loss_ignores_per_sensor_error_of_absent_sensors():
    y = torch.zeros(2, 3)
    per = torch.zeros(2, 3, 3)
    per[:, 2] = 100.0  # absent sensor predicts nonsense
    mask = torch.tensor([[True, True, False]] * 2)
    loss, parts = sis_loss(torch.zeros(2, 3), per, y, mask, torch.zeros(3), lambda_s=0.0, lambda_v=0.0)
    assert float(loss) == pytest.approx(0.0) and parts["pred"] == pytest.approx(0.0)


@pytest.mark.parametrize("scale", [1e-6, 1.0, 1e4])
def test_sample_weights_mean_one_never_collapse(scale):
    losses = scale * torch.tensor([0.0, 0.1, 1.0, 5.0, 50.0, 1e3])
    v = sample_weights(losses)
    assert v.mean().item() == pytest.approx(1.0, rel=1e-5)
    assert (v >= 0).all() and v.max() > 0 and torch.isfinite(v).all()
    assert v[0] > v[-1]  # easy rows weigh more than the outlier


def test_sample_weights_uniform_when_losses_equal_and_detached():
    losses = torch.full((5,), 2.0, requires_grad=True)
    v = sample_weights(losses)
    assert torch.allclose(v, torch.ones(5)) and not v.requires_grad
    with pytest.raises(ValueError):
        sample_weights(losses, tau=0.0)


def test_standardisation_shape_checked():
    model = SisModel("resnet", f=20, f_h=16, hidden=16)
    with pytest.raises(ValueError, match="x_mean"):
        model.set_normalisation(np.zeros((3, 21)), np.ones((3, 20)), np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="expected"):
        model(torch.randn(2, 3, 21), torch.ones(2, 3, dtype=torch.bool))
