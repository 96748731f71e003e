"""Training loop, ModDrop masking, sensor importance under L1, checkpoints (tiny models, a few epochs)."""

import dataclasses

import numpy as np
import pytest
import torch

from localization.checkpoint import CheckpointError, load_checkpoint, read_payload, save_checkpoint, write_payload
from localization.models.factory import parse_kind
from localization.train import (
    TrainConfig,
    moddrop,
    share_task,
    train_model,
    train_model_cv,
)

torch.set_num_threads(1)
F = 12
NOISE_SENSOR = 2


def synthetic(n: int, seed: int, noise_sensor: int | None = NOISE_SENSOR):
    """Amplitudes a smooth, invertible function of the position; one sensor may be pure noise."""
    rng = np.random.default_rng(seed)
    y = rng.uniform([0, 0, 0.6], [5, 5, 2.0], (n, 3)).astype(np.float32)
    proj = np.random.default_rng(123).normal(size=(3, F, 3))
    X = np.stack([10 + 3 * np.tanh(0.4 * (y - 2.5) @ proj[s].T) for s in range(3)], axis=1)
    X += 0.02 * rng.normal(size=X.shape)
    if noise_sensor is not None:
        X[:, noise_sensor] = 10 + 3 * rng.normal(size=(n, F))
    return X.astype(np.float32), np.ones((n, 3), bool), y


TINY = TrainConfig(epochs=25, batch_size=32, lr=1e-2, f_h=16, hidden=32, patience_steps=None, min_steps=0,
                   progress=False, moddrop_prob=0.5, gain_jitter_db=0.0,  # many subsets: the noise sensor's w moves
                   memory="off")


@pytest.fixture(scope="module")
def data():
    return synthetic(256, 0), synthetic(96, 1)


@pytest.fixture(scope="module")
def trained_sis(data):
    (X, m, y), (Xv, mv, yv) = data
    return train_model("sis-resnet", X, m, y, Xv, mv, yv, TINY)


def rmse(pred, y):
    return float(np.sqrt(np.mean(np.sum((pred - y) ** 2, axis=1))))


def test_sis_fits_training_set_far_better_than_the_mean(trained_sis, data):
    (X, m, y), _ = data
    baseline = rmse(np.broadcast_to(y.mean(axis=0), y.shape), y)
    assert rmse(trained_sis.predict(X, m), y) < 0.35 * baseline
    history = trained_sis.history
    assert len(history) == TINY.epochs and history[-1]["train_loss"] < history[0]["train_loss"]
    assert history[trained_sis.best_epoch]["val_rmse_m"] == min(h["val_rmse_m"] for h in history)
    assert trained_sis.wall_time_s > 0 and trained_sis.n_train == 256


def test_noise_sensor_loses_weight_and_weights_stay_well_posed(trained_sis):
    w = trained_sis.sensor_weights()
    assert np.isfinite(w).all() and (w > 0).all()
    informative = [s for s in range(3) if s != NOISE_SENSOR]
    assert w[NOISE_SENSOR] < 0.8 * w[informative].min()
    assert w[NOISE_SENSOR] < 1.0


def test_predicts_with_any_nonempty_subset(trained_sis, data):
    _, (Xv, _, yv) = data
    for bits in range(1, 8):
        mask = np.tile([bool(bits >> s & 1) for s in range(3)], (len(Xv), 1))
        pred = trained_sis.predict(Xv, mask)
        assert pred.shape == (len(Xv), 3) and np.isfinite(pred).all()
    per = trained_sis.predict_per_sensor(Xv, np.ones((len(Xv), 3), bool))
    assert per.shape == (len(Xv), 3, 3)
    with pytest.raises(ValueError, match="no sensor"):
        trained_sis.predict(Xv, np.zeros((len(Xv), 3), bool))


def test_moddrop_keeps_at_least_one_present_sensor():
    rng = np.random.default_rng(0)
    mask = rng.random((2000, 3)) < 0.7
    mask[~mask.any(axis=1), 0] = True
    out = moddrop(mask, rng, prob=1.0)
    assert out.any(axis=1).all()
    assert not (out & ~mask).any()  # never switches on an absent sensor
    assert (out.sum(axis=1) < mask.sum(axis=1)).mean() > 0.3  # it really drops sensors
    assert (moddrop(mask, rng, prob=0.0) == mask).all()


def test_share_tasks_train_on_nested_subsets_in_some_batches():
    rng = np.random.default_rng(0)
    rank = rng.random(10_000)
    idx = np.arange(256)
    always = TrainConfig(share_task_prob=1.0, share_levels=(0.25,))
    assert (rank[share_task(idx, rank, rng, always)] < 0.25).all()
    assert len(share_task(idx, rank, rng, always)) < 100
    never = TrainConfig(share_task_prob=0.0)
    assert (share_task(idx, rank, rng, never) == idx).all()
    some = TrainConfig(share_task_prob=0.25, share_levels=(0.5,))
    full = sum(len(share_task(idx, rank, rng, some)) == len(idx) for _ in range(400))
    assert 240 < full < 360  # about 75 % of the batches use every row
    with pytest.raises(ValueError, match="share_task_prob"):
        TrainConfig(share_task_prob=1.5)
    with pytest.raises(ValueError, match="gain_jitter_db"):
        TrainConfig(gain_jitter_db=-1.0)


def test_checkpoint_round_trip_identical_predictions(trained_sis, data, tmp_path):
    _, (Xv, mv, _) = data
    path = save_checkpoint(trained_sis, tmp_path / "sub" / "sis.pt")
    loaded = load_checkpoint(path)
    assert loaded.kind == "sis-resnet" and loaded.best_epoch == trained_sis.best_epoch
    assert loaded.config == trained_sis.config
    np.testing.assert_array_equal(loaded.predict(Xv, mv), trained_sis.predict(Xv, mv))
    np.testing.assert_array_equal(loaded.sensor_weights(), trained_sis.sensor_weights())
    assert not list((tmp_path / "sub").glob("*.tmp"))  # atomic write leaves no temp file


def test_corrupt_truncated_and_mismatched_checkpoints(trained_sis, tmp_path):
    good = save_checkpoint(trained_sis, tmp_path / "good.pt")
    raw = good.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(raw[: len(raw) // 2])
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    for bad in (truncated, garbage, tmp_path / "missing.pt"):
        with pytest.raises(CheckpointError, match=bad.name):
            load_checkpoint(bad)

    payload = read_payload(good)

    def write_variant(name: str, **changes):
        return write_payload({**payload, **changes}, tmp_path / name)  # a valid hash: the settings are checked

    state = dict(payload["state_dict"])
    wrong_shape = {**state, "raw_sensor_weight": torch.zeros(4)}
    missing_key = {k: v for k, v in state.items() if k != "null_feature"}
    cases = {
        "shape.pt": {"state_dict": wrong_shape},
        "keys.pt": {"state_dict": missing_key},
        "kind.pt": {"kind": "sis-vgg"},
        "other_kind.pt": {"kind": "single-task-resnet"},
        "config.pt": {"config": {**payload["config"], "bogus_field": 1}},
        "preprocess.pt": {"meta": {"preprocess": {"dac": "sideways"}}},
        "preprocess_key.pt": {"meta": {"preprocess": {"hampel_window": 3}}},
        "preprocess_type.pt": {"meta": {"preprocess": [1, 2]}},
        "rate.pt": {"meta": {"rate_hz": -5}},
        "sensors.pt": {"meta": {"sensor_ids": "123"}},
    }
    for name, change in cases.items():
        with pytest.raises(CheckpointError, match=name):
            load_checkpoint(write_variant(name, **change))


def test_damaged_checkpoint_is_refused_and_files_are_world_readable(trained_sis, tmp_path):
    good = save_checkpoint(trained_sis, tmp_path / "good.pt")
    assert good.stat().st_mode & 0o777 == 0o644
    raw = bytearray(good.read_bytes())
    mid = len(raw) // 2
    raw[mid:mid + 5000] = np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes()
    bad = tmp_path / "five_kb.pt"
    bad.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="five_kb.pt: damaged checkpoint"):
        load_checkpoint(bad)
    flipped = bytearray(good.read_bytes())
    flipped[-10] ^= 0x01  # one bit
    (tmp_path / "bit.pt").write_bytes(bytes(flipped))
    with pytest.raises(CheckpointError, match="damaged"):
        load_checkpoint(tmp_path / "bit.pt")
    old = tmp_path / "v1.pt"
    torch.save({"format": "ciuav-localization-checkpoint", "version": 1}, old)  # the hash-less format
    with pytest.raises(CheckpointError, match="retrained"):
        load_checkpoint(old)


def test_single_task_trains_and_round_trips(data, tmp_path):
    (X, m, y), (Xv, mv, yv) = data
    config = dataclasses.replace(TINY, epochs=4)
    trained = train_model("single-task-mobilenet", X, m, y, Xv, mv, yv, config)
    assert trained.sensor_weights() is None
    pred = trained.predict(Xv, mv)
    assert pred.shape == (len(Xv), 3)
    loaded = load_checkpoint(save_checkpoint(trained, tmp_path / "st.pt"))
    np.testing.assert_array_equal(loaded.predict(Xv, mv), pred)


def test_early_stopping_and_seeded_reproducibility(data):
    (X, m, y), (Xv, mv, yv) = data
    config = dataclasses.replace(TINY, epochs=40, patience_steps=2, lr=0.3, schedule="none")  # 2 steps = 1 epoch
    a = train_model("sis-inception", X[:64], m[:64], y[:64], Xv, mv, yv, config)
    assert len(a.history) < 40 and a.best_epoch == len(a.history) - 2
    # One-cycle: no stop while the rate is high (before 60 % of the epochs), however bad validation looks.
    cycle = dataclasses.replace(TINY, epochs=10, patience_steps=2, lr=0.3, schedule="onecycle")
    c = train_model("sis-inception", X[:64], m[:64], y[:64], Xv, mv, yv, cycle)
    vals = [h["val_rmse_m"] for h in c.history]
    assert any(vals[e] >= min(vals[:e]) for e in range(1, 5))  # patience 1 alone would have stopped early
    assert len(c.history) >= 7  # patience counts from epoch 6 on: the earliest stop is after epoch 7
    short = dataclasses.replace(TINY, epochs=2)
    b1 = train_model("sis-mobilenet", X[:64], m[:64], y[:64], Xv, mv, yv, short)
    b2 = train_model("sis-mobilenet", X[:64], m[:64], y[:64], Xv, mv, yv, short)
    np.testing.assert_array_equal(b1.predict(Xv, mv), b2.predict(Xv, mv))


def test_presets_and_bad_input():
    paper = TrainConfig.paper()
    assert (paper.lr, paper.batch_size, paper.epochs, paper.patience_steps) == (1e-4, 32, 400, None)
    fast = TrainConfig.fast()
    assert fast.schedule in ("onecycle", "cosine") and fast.patience_steps is not None and fast.batch_size > 32
    assert parse_kind("single-task-inception") == ("single-task", "inception")
    with pytest.raises(ValueError, match="sis-vgg"):
        parse_kind("sis-vgg")
    with pytest.raises(ValueError, match="schedule"):
        TrainConfig(schedule="linear")
    X, m, y = synthetic(8, 0)
    with pytest.raises(ValueError, match="labels"):
        train_model("sis-resnet", X, m, y[:, :2], X, m, y, TINY)
    m_bad = m.copy()
    m_bad[3] = False
    with pytest.raises(ValueError, match="row 3"):
        train_model("sis-resnet", X, m_bad, y, X, m, y, TINY)


def test_small_sets_train_for_a_minimum_number_of_steps_and_refit(data):
    """The run is sized in optimiser steps (the epochs grow as the data shrinks); refit keeps the chosen length."""
    (X, m, y), (Xv, mv, yv) = data
    config = dataclasses.replace(TINY, epochs=2, min_steps=40, patience_steps=None)
    small = train_model("sis-resnet", X[:64], m[:64], y[:64], Xv, mv, yv, config)
    assert small.steps_run == 40 and len(small.history) >= 2  # 2 steps per epoch: 20 epochs, not 2
    large = train_model("sis-resnet", X, m, y, Xv, mv, yv, config)
    assert large.steps_run == 40  # 8 steps per epoch: min_steps still rules (5 epochs, not 2)
    refitted = train_model("sis-resnet", X[:64], m[:64], y[:64], Xv, mv, yv, dataclasses.replace(config, refit=True))
    assert refitted.n_train == 64 + len(Xv) and refitted.meta["refit"]["steps"] == small.best_step
    assert [h["val_rmse_m"] for h in refitted.history] == [h["val_rmse_m"] for h in small.history]
    with pytest.raises(ValueError, match="min_steps"):
        TrainConfig(min_steps=-1)


def test_cross_validation_chooses_the_length_and_refits_on_everything(data):
    (X, m, y), _ = data
    folds = [np.arange(0, 96), np.arange(96, 192), np.arange(192, 256)]
    config = dataclasses.replace(TINY, epochs=3, min_steps=0)
    final, models = train_model_cv("sis-resnet", X, m, y, folds, config)
    assert len(models) == 3 and all(mm.n_train == 256 - len(f) for mm, f in zip(models, folds, strict=True))
    chosen = final.meta["refit"]["chosen_steps"]
    curve = {h["step"]: h["val_rmse_m"] for h in final.history}
    assert curve[chosen] == min(curve.values()) and final.n_train == 256
    assert final.steps_run == chosen


def test_fingerprint_memory_predicts_and_round_trips(trained_sis, data, tmp_path):
    """SiS with its memory: exact training twins are retrieved; the memory travels in the checkpoint."""
    import copy

    (X, m, y), (Xv, mv, _) = data
    sis = copy.deepcopy(trained_sis)
    regressed = sis.predict(X[:32], m[:32])
    sis.attach_memory(X, m, y, "embedding", k=1, t=2.0)
    assert np.abs(sis.predict(X[:32], m[:32]) - y[:32]).max() < 1e-4  # each row is its own nearest twin
    np.testing.assert_array_equal(sis.regress(X[:32], m[:32]), regressed)
    loaded = load_checkpoint(save_checkpoint(sis, tmp_path / "mem.pt"))
    assert loaded.memory["space"] == "embedding" and loaded.memory["k"] == 1
    np.testing.assert_allclose(loaded.predict(Xv, mv), sis.predict(Xv, mv), atol=1e-6)
    sis.attach_memory(X, m, y, "embedding", k=1, t=2.0, rho=0.5)  # with the distinctiveness test
    loaded = load_checkpoint(save_checkpoint(sis, tmp_path / "mem-ratio.pt"))
    assert loaded.memory["rho"] == 0.5
    np.testing.assert_allclose(loaded.predict(Xv, mv), sis.predict(Xv, mv), atol=1e-6)
    sis.attach_memory(X, m, y, "input", k=3, t=0.0)  # t = 0: the network alone
    np.testing.assert_array_equal(sis.predict(Xv, mv), sis.regress(Xv, mv))


@pytest.mark.parametrize("space", ["embedding", "input"])
def test_memory_compares_a_query_missing_a_sensor_with_rows_missing_it_too(trained_sis, data, space):
    """A sensor that drops out: the twin is still found, among memory rows taken without that sensor."""
    import copy

    (X, m, y), _ = data
    sis = copy.deepcopy(trained_sis)
    sis.attach_memory(X, m, y, space, k=1, t=2.0)
    drop = m[:32].copy()
    drop[:, 1] = False
    assert np.abs(sis.predict(X[:32], drop) - y[:32]).max() < 1e-4
    mixed = m[:32].copy()
    mixed[::2, 0] = False  # two sensor patterns in one call
    mixed[1::4, 2] = False
    assert np.abs(sis.predict(X[:32], mixed) - y[:32]).max() < 1e-4
    from localization.live import warm_up

    warm_up(sis, 3)  # `localize live` builds every pattern's index before its stream starts
    assert len(sis.memory_index()._by_pattern) == 7
