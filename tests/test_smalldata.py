"""A 1,000-sample set in the authors' npy format: made from the simulated world, imported, evaluated."""

import json

import numpy as np
import pytest

from localization import cli
from localization.smalldata import SmallSetSpec, samples_per_position, simulate_small_set, write_small_set


@pytest.fixture(scope="module")
def npy(tmp_path_factory):
    return write_small_set(tmp_path_factory.mktemp("small") / "npy")


def test_the_set_has_the_statistics_of_the_real_one(npy):
    data, label = np.load(npy["train_data"]), np.load(npy["train_label"])
    assert data.shape == (1000, 3, 51) and label.shape == (1000, 3, 3) and 0 <= data.min() and data.max() < 40
    assert (label == label[:, :1]).all()  # one position repeated per sensor, as the authors store it
    positions, counts = np.unique(label[:, 0], axis=0, return_counts=True)
    assert len(positions) == 462 and counts.min() == 1 and counts.max() <= 10 and np.median(counts) == 2
    test = np.load(npy["test_label"])[:, 0]
    seen = [(np.abs(positions - p).sum(axis=1) < 1e-9).any() for p in test]
    assert len(test) == 100 and sum(seen) == 82
    rng = np.random.default_rng(1)
    assert samples_per_position(50, 120, 10, rng).sum() == 120
    with pytest.raises(ValueError, match="n_train"):
        SmallSetSpec(n_train=5000)


def test_same_seed_same_set_and_fingerprints_repeat_across_captures():
    a, b = simulate_small_set(), simulate_small_set()
    np.testing.assert_array_equal(a["test_data"], b["test_data"])
    X, Y = a["train_data"].reshape(1000, -1), a["train_label"][:, 0]
    Xt, Yt = a["test_data"].reshape(100, -1), a["test_label"][:, 0]
    Z, Zt = (X - X.mean(0)) / X.std(0), (Xt - X.mean(0)) / X.std(0)
    nearest = np.argmin(((Zt[:, None] - Z[None]) ** 2).sum(axis=2), axis=1)
    hit = np.linalg.norm(Y[nearest] - Yt, axis=1) < 1e-9
    assert hit.mean() > 0.5  # most test samples find their own position in the other capture


def test_import_and_evaluate_like_a_user(npy, tmp_path, capsys):
    for part in ("train", "test"):
        assert cli.main(["import", "npy", "--data", str(npy[f"{part}_data"]), "--labels", str(npy[f"{part}_label"]),
                         "--out", str(tmp_path / part), "--session", str(int(part == "test"))]) == 0
    out = capsys.readouterr().out
    assert "imported 1000 samples at 462 points" in out and "imported 100 samples at 100 points" in out
    assert cli.main(["evaluate", "--train", str(tmp_path / "train"), "--test", str(tmp_path / "test"),
                     "--models", "knn,knn1", "--experiments", "models", "--seeds", "1", "--jobs", "1",
                     "--out", str(tmp_path / "rep")]) == 0
    m = json.loads((tmp_path / "rep" / "metrics.json").read_text())["experiments"]["models"]
    knn, knn1 = m["knn"]["mean"]["mean_error_m"], m["knn1"]["mean"]["mean_error_m"]
    assert m["knn"]["n"] == 100 and knn <= knn1 + 0.05 and knn1 < 1.2  # the reference finds seen positions
    assert "k=" in m["knn"]["chosen"][0]
    report = (tmp_path / "rep" / "report.md").read_text()
    assert "test runs" in report or "tested on" in report
