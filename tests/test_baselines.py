import numpy as np
import pytest
import torch

from localization.metrics import localization_metrics
from localization.models.baselines import (
    KnnFingerprint,
    LocLite,
    SensorStandardizer,
    Sslul,
    _drop_sensors,
    limit_threads,
)

F = 12
W = np.random.default_rng(42).normal(size=(3, F, 3)) * 0.8


def make(n: int, seed: int):
    """Positions in a 5 x 5 x 1.4 m room; each sensor's amplitudes a smooth function of the position."""
    rng = np.random.default_rng(seed)
    y = rng.uniform([0, 0, 0.6], [5, 5, 2.0], (n, 3)).astype(np.float32)
    X = np.stack([13 + 5 * np.cos(y @ W[s].T) for s in range(3)], axis=1)
    return (X + rng.normal(0, 0.2, X.shape)).astype(np.float32), np.ones((n, 3), bool), y


TRAIN, VAL, TEST = make(400, 0), make(100, 1), make(200, 2)


def rmse(y, p):
    return localization_metrics(y, p)["rmse_m"]


def mean_rmse(y_train, y):
    return rmse(y, np.tile(y_train.mean(axis=0), (len(y), 1)))


FAST = {
    "knn": lambda **kw: KnnFingerprint(k=3),
    "loclite": lambda **kw: LocLite(epochs=40, max_gp_points=400, gp_hyper_points=200, **kw),
    "sslul": lambda **kw: Sslul(pretrain_epochs=15, finetune_epochs=80, lr=3e-3, encoder_lr=1e-3, **kw),
}


@pytest.fixture(scope="module")
def fitted():
    X, m, y = TRAIN
    return {k: make_model().fit(X, m, y, *VAL, seed=0) for k, make_model in FAST.items()}


@pytest.mark.parametrize("name", list(FAST))
def test_fits_and_beats_the_mean(fitted, name):
    model = fitted[name]
    X, m, y = TRAIN
    Xt, mt, yt = TEST
    baseline = mean_rmse(y, yt)
    assert rmse(y, model.predict(X, m)) < 0.35 * baseline  # fits the training set
    assert rmse(yt, model.predict(Xt, mt)) < 0.6 * baseline  # and generalises to unseen positions
    assert model.predict(Xt, mt).shape == (len(Xt), 3) and model.name


@pytest.mark.parametrize("name", list(FAST))
def test_missing_sensor_is_ignored_and_degrades_gracefully(fitted, name):
    model = fitted[name]
    Xt, mt, yt = TEST
    m1 = mt.copy()
    m1[:, 0] = False
    m1[:5] = False  # a few samples with no sensor at all
    m1[5:10, 1] = False
    garbage = Xt.copy()
    garbage[~m1] = 1e6
    zeros = Xt.copy()
    zeros[~m1] = 0
    p = model.predict(zeros, m1)
    np.testing.assert_allclose(model.predict(garbage, m1), p, rtol=1e-5, atol=1e-5)  # absent X never read
    assert np.isfinite(p).all()
    full = rmse(yt, model.predict(Xt, mt))
    assert full <= rmse(yt, p) < 2.0 * mean_rmse(TRAIN[2], yt)


def test_knn_no_sensor_gets_training_mean_and_uses_present_columns_only(fitted):
    model = fitted["knn"]
    X, m, y = TRAIN
    none = np.zeros((2, 3), bool)
    np.testing.assert_allclose(model.predict(X[:2], none), np.tile(y.mean(axis=0), (2, 1)), rtol=1e-5)
    m1 = m[:20].copy()
    m1[:, 2] = False
    assert rmse(y[:20], model.predict(X[:20], m1)) < 0.1  # training points found again from 2 sensors


def test_sensor_dropout_training_helps_with_missing_sensors():
    X, m, y = TRAIN
    Xt, mt, yt = TEST
    m1 = mt.copy()
    m1[:, 0] = False
    plain = FAST["sslul"]().fit(X, m, y, *VAL, seed=0)
    moddrop = FAST["sslul"](sensor_dropout=0.3).fit(X, m, y, *VAL, seed=0)
    assert rmse(yt, moddrop.predict(Xt, m1)) < rmse(yt, plain.predict(Xt, m1))
    assert rmse(yt, moddrop.predict(Xt, m1)) < 0.8 * mean_rmse(y, yt)


def test_same_seed_same_model_and_threads_restored():
    X, m, y = make(120, 5)
    before = torch.get_num_threads()
    a = Sslul(pretrain_epochs=3, finetune_epochs=3).fit(X, m, y, seed=7).predict(X, m)
    b = Sslul(pretrain_epochs=3, finetune_epochs=3).fit(X, m, y, seed=7).predict(X, m)
    c = Sslul(pretrain_epochs=3, finetune_epochs=3).fit(X, m, y, seed=8).predict(X, m)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert torch.get_num_threads() == before
    with limit_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before


def test_early_stopping_on_validation(fitted):
    h = fitted["sslul"].history["finetune"]
    assert 1 <= h["best_epoch"] <= h["epochs_run"] <= 80 and np.isfinite(h["best_val_loss"])
    assert "best_val_loss" in fitted["loclite"].history


def test_moddrop_keeps_one_present_sensor_and_never_adds_one():
    gen = torch.Generator().manual_seed(0)
    mask = torch.rand((500, 3), generator=gen) > 0.3
    keep = _drop_sensors(mask, 0.9, gen)
    assert not (keep & ~mask).any()
    assert (keep.any(dim=1) == mask.any(dim=1)).all()


def test_standardizer_ignores_missing_sensors_in_statistics():
    X = np.ones((4, 2, 3), np.float32)
    X[:2, 1] = 5.0
    X[2:, 1] = 0.0  # absent: must not pull the mean
    m = np.array([[True, True], [True, True], [True, False], [True, False]])
    s = SensorStandardizer().fit(X, m)
    np.testing.assert_allclose(s.mean[1], 5.0)
    Z = s.transform(X, m)
    assert Z.shape == (4, 6) and np.all(Z[2:, 3:] == 0)


def test_bad_input_raises():
    X, m, y = TRAIN
    with pytest.raises(ValueError, match="N, S, f"):
        KnnFingerprint().fit(X[:, 0], m, y)
    with pytest.raises(ValueError, match="mask"):
        KnnFingerprint().fit(X, m[:, :2], y)
    with pytest.raises(ValueError, match="y"):
        KnnFingerprint().fit(X, m, y[:, :2])
    with pytest.raises(ValueError, match="y_val"):
        Sslul().fit(X, m, y, X_val=X)
