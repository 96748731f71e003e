import numpy as np
import pytest

from localization.metrics import METRIC_NAMES, cdf, errors, localization_metrics

Y_TRUE = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0]])
OFFSETS = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])  # e = 5, 0, 1, 0


def test_hand_example():
    m = localization_metrics(Y_TRUE, Y_TRUE + OFFSETS)
    assert set(m) == set(METRIC_NAMES)
    assert m["n"] == 4
    assert m["mean_error_m"] == pytest.approx(1.5)
    assert m["median_error_m"] == pytest.approx(0.5)
    assert m["p80_error_m"] == pytest.approx(2.6)  # sorted [0, 0, 1, 5], linear interpolation at 2.4
    assert m["p90_error_m"] == pytest.approx(3.8)
    assert m["mse_m2"] == pytest.approx(6.5)
    assert m["rmse_m"] == pytest.approx(np.sqrt(6.5))
    assert m["mae_axis_m"] == pytest.approx([0.75, 1.0, 0.25])
    # SSE = 26; SST about per-coordinate means = 0.75 + 3 + 6.75 = 10.5
    assert m["r2"] == pytest.approx(1 - 26 / 10.5)


def test_perfect_prediction():
    m = localization_metrics(Y_TRUE, Y_TRUE.copy())
    assert m["r2"] == 1.0 and m["rmse_m"] == 0.0 and m["p90_error_m"] == 0.0


def test_mean_predictor_has_r2_zero_and_mse_is_rmse_squared():
    rng = np.random.default_rng(0)
    y = rng.uniform(0, 5, (100, 3))
    m = localization_metrics(y, np.tile(y.mean(axis=0), (100, 1)))
    assert m["r2"] == pytest.approx(0.0, abs=1e-12)
    noisy = localization_metrics(y, y + rng.normal(0, 0.3, y.shape))
    assert noisy["mse_m2"] == pytest.approx(noisy["rmse_m"] ** 2)
    assert 0 < noisy["r2"] < 1


def test_errors_and_cdf():
    e = errors(Y_TRUE, Y_TRUE + OFFSETS)
    np.testing.assert_allclose(e, [5, 0, 1, 0])
    x, p = cdf(e)
    np.testing.assert_array_equal(x, [0, 0, 1, 5])
    np.testing.assert_allclose(p, [0.25, 0.5, 0.75, 1.0])


def test_bad_input_raises():
    with pytest.raises(ValueError, match="N, 3"):
        errors(np.zeros((4, 3)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="NaN"):
        localization_metrics(np.zeros((2, 3)), np.full((2, 3), np.nan))
    with pytest.raises(ValueError):
        cdf(np.array([]))
